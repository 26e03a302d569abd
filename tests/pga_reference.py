# SPDX-License-Identifier: GPL-3.0-or-later
"""A slow, literal reference of the geometric algebra R(3,0,1), for tests only.

It multiplies full 16-component multivectors blade by blade from the definitions
(e0² = 0, e1² = e2² = e3² = 1, anticommuting basis vectors), so that dqskin.core.motor
is checked against the algebra itself and not against its own formulas.
"""
import numpy as np

# A blade is a bitmask over (e0, e1, e2, e3): bit i set means e_i is a factor, in increasing order.
METRIC = (0.0, 1.0, 1.0, 1.0)


def _reorder_sign(a, b):
    """Sign of moving the factors of blade b past those of blade a into canonical order."""
    a >>= 1
    swaps = 0
    while a:
        swaps += bin(a & b).count("1")
        a >>= 1
    return -1.0 if swaps & 1 else 1.0


def blade_product(a, b):
    """(sign, blade) of the product of basis blades a and b (sign 0 when it vanishes)."""
    sign = _reorder_sign(a, b)
    common = a & b
    for i in range(4):
        if common & (1 << i):
            sign *= METRIC[i]
    return sign, a ^ b


def gp(x, y):
    """Geometric product of multivectors given as dicts {bitmask: coefficient}."""
    out = {}
    for a, ca in x.items():
        for b, cb in y.items():
            sign, blade = blade_product(a, b)
            if sign:
                out[blade] = out.get(blade, 0.0) + sign * ca * cb
    return out


def reverse(x):
    out = {}
    for a, c in x.items():
        k = bin(a).count("1")
        out[a] = c * (-1.0 if (k * (k - 1) // 2) % 2 else 1.0)
    return out


def _blade(name):
    """(bitmask, sign) of a named element such as 'e31' (= -e13) or 'e032' (= -e023)."""
    if name == "1":
        return 0, 1.0
    idx = [int(ch) for ch in name[1:]]
    mask, sign = 0, 1.0
    for i in idx:
        s, mask = blade_product(mask, 1 << i)
        sign *= s
    return mask, sign


MOTOR_BASIS = ["1", "e23", "e31", "e12", "e01", "e02", "e03", "e0123"]
POINT_BASIS = ["e123", "e032", "e013", "e021"]


def from_named(coeffs, names):
    out = {}
    for c, name in zip(coeffs, names):
        mask, sign = _blade(name)
        out[mask] = out.get(mask, 0.0) + sign * float(c)
    return out


def to_named(x, names):
    vals = []
    for name in names:
        mask, sign = _blade(name)
        vals.append(sign * x.get(mask, 0.0))
    return np.array(vals)


def motor(m):
    return from_named(m, MOTOR_BASIS)


def point(p):
    """The point (x, y, z) as e123 + x e032 + y e013 + z e021."""
    return from_named([1.0, p[0], p[1], p[2]], POINT_BASIS)


def sandwich_point(m, p):
    """M X ~M for a point p, returned as (x, y, z) after dividing by the e123 weight."""
    mv = motor(m)
    x = gp(gp(mv, point(p)), reverse(mv))
    w, px, py, pz = to_named(x, POINT_BASIS)
    return np.array([px, py, pz]) / w
