# SPDX-License-Identifier: GPL-3.0-or-later
"""Dual quaternions as motors of 3D projective geometric algebra, vectorised with numpy.

The algebra is R(3,0,1) with basis vectors e0 (e0² = 0) and e1, e2, e3 (ei² = 1). A motor
(a rigid motion) lives in the even subalgebra and is stored as an array of shape ``(..., 8)``::

    M = s + a1 e23 + a2 e31 + a3 e12 + b1 e01 + b2 e02 + b3 e03 + p e0123
        (s,  a1,      a2,      a3,      b1,      b2,      b3,      p)

A bivector (the logarithm of a motor) is ``(..., 6)``: ``(e23, e31, e12, e01, e02, e03)``.

Conventions (those of the seed text ``dual_quaternion_slerp``):

- rotor      ``R = cos(θ/2) − sin(θ/2) (n1 e23 + n2 e31 + n3 e12)``, right-handed about n;
- translator ``T = 1 − ½ (dx e01 + dy e02 + dz e03)``;
- sandwich   ``X' = M X ~M``, so ``mul(A, B)`` applies B first, then A;
- the point (x, y, z) is ``e123 + x e032 + y e013 + z e021``.

In terms of a classical dual quaternion: the rotation quaternion is ``q = (w, x, y, z) =
(s, −a1, −a2, −a3)``, written as Blender and mathutils write it, and a unit motor moves a
point ``x`` to ``R(q) x + t`` with ``t = 2 (−p a − s b + a × b)``.

Every function broadcasts like numpy over the leading axes. Inputs are checked at the
boundary: a wrong shape, NaN or Inf raises ``ValueError``. Functions whose meaning needs a
unit motor (``log``, ``sclerp``, ``apply_*``, ``to_*``) normalise their input first (Study
normalisation, see :func:`normalize`); a motor with a zero rotation part has no meaning and
raises ``ValueError``. ``mul`` and ``reverse`` are algebraic and never normalise.

Implementation note: the public functions check their inputs once, then run a closed-form
kernel over blocks of 4096 motors. Within a block each component is a contiguous array small
enough for the CPU cache, which makes the long chains of element-wise numpy operations several
times faster than on whole arrays of structures (measured by ``scripts/bench_motor.py``).
Results are float64.
"""

import numpy as np

from . import checks

__all__ = [
    "identity",
    "mul",
    "reverse",
    "normalize",
    "log",
    "exp",
    "sclerp",
    "translator",
    "rotor",
    "apply_points",
    "apply_directions",
    "from_matrix",
    "to_matrix",
    "from_quat_translation",
    "to_quat_translation",
]

# Below this rotation angle (radians) exp and log switch from closed forms to Taylor series.
_SERIES_ANGLE = 1e-2
# Squared norm of the rotation part below which a motor is treated as zero (no rigid motion).
_ZERO_NORM2 = 1e-24
# How far a matrix may be from a rotation before from_matrix refuses it.
_RIGID_TOL = 1e-4
# Rows per kernel call: small enough that a block's temporaries stay in the CPU cache.
_BLOCK = 4096


# --------------------------------------------------------------------------------------------
# the blocked executor (input checks: dqskin.core.checks)
# --------------------------------------------------------------------------------------------
def _motor(m, name="motor"):
    return checks.last_axis(m, 8, name, "(motor: 1, e23, e31, e12, e01, e02, e03, e0123)")


def _run(kernel, width, *arrays):
    """Apply ``kernel`` block by block over the broadcast leading axes of ``arrays``.

    Each array is ``(..., w_i)``; the kernel receives one ``(w_i, block)`` contiguous array per
    input and returns ``width`` component arrays of length ``block``. Result: ``(..., width)``.
    """
    try:
        lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    except ValueError:
        shapes = ", ".join(str(a.shape) for a in arrays)
        raise ValueError(f"{kernel.__name__.removeprefix('_k_')}: the inputs' leading axes do not broadcast "
                         f"(shapes {shapes}); give one motor or matching counts") from None
    flat = [np.broadcast_to(a, lead + a.shape[-1:]).reshape(-1, a.shape[-1]) for a in arrays]
    n = flat[0].shape[0]
    out = np.empty((n, width))
    for i in range(0, n, _BLOCK):
        cols = [np.ascontiguousarray(f[i : i + _BLOCK].T) for f in flat]
        np.stack(kernel(*cols), axis=1, out=out[i : i + _BLOCK])
    return out.reshape(lead + (width,))


def _check_rotation_norm2(n2, name):
    if np.any(n2 < _ZERO_NORM2):
        raise ValueError(
            f"{name}: a motor has a zero rotation part (s = e23 = e31 = e12 = 0); it describes no rigid motion"
        )


# --------------------------------------------------------------------------------------------
# kernels: component arrays in, component arrays out
# --------------------------------------------------------------------------------------------
def _k_mul(A, B):
    s1, x1, y1, z1, u1, v1, w1, p1 = A
    s2, x2, y2, z2, u2, v2, w2, p2 = B
    # Rotation part: a quaternion product in the (s, a) components.
    s = s1 * s2 - x1 * x2 - y1 * y2 - z1 * z2
    x = s1 * x2 + s2 * x1 - (y1 * z2 - z1 * y2)
    y = s1 * y2 + s2 * y1 - (z1 * x2 - x1 * z2)
    z = s1 * z2 + s2 * z1 - (x1 * y2 - y1 * x2)
    # Translation part: the e0i and e0123 terms.
    u = s1 * u2 + s2 * u1 - p2 * x1 - p1 * x2 - (y1 * w2 - z1 * v2) - (v1 * z2 - w1 * y2)
    v = s1 * v2 + s2 * v1 - p2 * y1 - p1 * y2 - (z1 * u2 - x1 * w2) - (w1 * x2 - u1 * z2)
    w = s1 * w2 + s2 * w1 - p2 * z1 - p1 * z2 - (x1 * v2 - y1 * u2) - (u1 * y2 - v1 * x2)
    p = s1 * p2 + p1 * s2 + x1 * u2 + y1 * v2 + z1 * w2 + u1 * x2 + v1 * y2 + w1 * z2
    return s, x, y, z, u, v, w, p


def _k_normalize(A, name="normalize(m)"):
    s, a1, a2, a3, b1, b2, b3, p = A
    n2 = s * s + a1 * a1 + a2 * a2 + a3 * a3
    _check_rotation_norm2(n2, name)
    inv = 1.0 / np.sqrt(n2)
    c = (s * p - (a1 * b1 + a2 * b2 + a3 * b3)) / n2
    return (
        s * inv, a1 * inv, a2 * inv, a3 * inv,
        (b1 + c * a1) * inv, (b2 + c * a2) * inv, (b3 + c * a3) * inv,
        (p - c * s) * inv,
    )


def _k_exp(V):
    a1, a2, a3, b1, b2, b3 = V
    u2 = a1 * a1 + a2 * a2 + a3 * a3
    u = np.sqrt(u2)
    ab = a1 * b1 + a2 * b2 + a3 * b3
    small = u < _SERIES_ANGLE
    safe_u = np.where(small, 1.0, u)
    c = np.cos(u)
    sigma = np.where(small, 1.0 - u2 / 6.0 + u2 * u2 / 120.0, np.sin(safe_u) / safe_u)
    # tau = (cos u − sin u / u) / u², the coefficient that keeps the result a rigid motion.
    tau = np.where(small, -1.0 / 3.0 + u2 / 30.0 - u2 * u2 / 840.0, (c - sigma) / (safe_u * safe_u)) * ab
    return (
        c, sigma * a1, sigma * a2, sigma * a3,
        sigma * b1 + tau * a1, sigma * b2 + tau * a2, sigma * b3 + tau * a3,
        ab * sigma,
    )


def _k_log(A, name="log(m)"):
    s, a1, a2, a3, b1, b2, b3, p = _k_normalize(A, name)
    # M and −M are the same motion: take the representative with s ≥ 0.
    sign = np.where(s < 0.0, -1.0, 1.0)
    s = s * sign
    r2 = a1 * a1 + a2 * a2 + a3 * a3  # sin² of the half angle
    r = np.sqrt(r2)
    u = np.arctan2(r, s)  # the half angle in [0, π/2]; atan2 keeps the axis at exactly 180°
    small = u < _SERIES_ANGLE
    safe_r = np.where(small, 1.0, r)
    u2 = u * u
    f = np.where(small, 1.0 + u2 / 6.0 + 7.0 * u2 * u2 / 360.0, u / safe_r) * sign
    g = np.where(small, 1.0 / 3.0 + 2.0 * u2 / 15.0 + 2.0 * u2 * u2 / 63.0, (1.0 - s * np.abs(f)) / (safe_r * safe_r))
    gp = g * p
    return f * a1, f * a2, f * a3, f * b1 + gp * a1, f * b2 + gp * a2, f * b3 + gp * a3


def _k_sclerp(A, B, T):
    start = _k_normalize(A, "sclerp: start")
    end = _k_normalize(B, "sclerp: end")
    rev = (start[0], -start[1], -start[2], -start[3], -start[4], -start[5], -start[6], start[7])
    delta = _k_mul(end, rev)
    # The shortest path: log takes the representative with a non-negative scalar part.
    t = T[0]
    step = [t * c for c in _k_log(delta, "sclerp")]
    return _k_mul(_k_exp(step), start)


def _k_translation(A, name):
    """Unnormalised quaternion (w, x, y, z), its squared norm, and the exact translation.

    Study normalisation leaves the translation ``2 (−p a − s b + a × b) / n²`` unchanged in
    form, so no explicit normalisation pass is needed.
    """
    s, a1, a2, a3, b1, b2, b3, p = A
    n2 = s * s + a1 * a1 + a2 * a2 + a3 * a3
    _check_rotation_norm2(n2, name)
    k = 2.0 / n2
    t1 = k * (-p * a1 - s * b1 + (a2 * b3 - a3 * b2))
    t2 = k * (-p * a2 - s * b2 + (a3 * b1 - a1 * b3))
    t3 = k * (-p * a3 - s * b3 + (a1 * b2 - a2 * b1))
    return s, -a1, -a2, -a3, n2, t1, t2, t3


def _rotate(w, x, y, z, n2, px, py, pz):
    """Rotate (px, py, pz) by the quaternion (w, x, y, z)/sqrt(n2): v + 2w (q×v) + 2 q×(q×v)."""
    cx = y * pz - z * py
    cy = z * px - x * pz
    cz = x * py - y * px
    k = 2.0 / n2
    return (
        px + k * (w * cx + (y * cz - z * cy)),
        py + k * (w * cy + (z * cx - x * cz)),
        pz + k * (w * cz + (x * cy - y * cx)),
    )


def _k_apply_points(A, P):
    w, x, y, z, n2, t1, t2, t3 = _k_translation(A, "apply_points(m, points)")
    rx, ry, rz = _rotate(w, x, y, z, n2, P[0], P[1], P[2])
    return rx + t1, ry + t2, rz + t3


def _k_apply_directions(A, D):
    s, a1, a2, a3 = A[0], A[1], A[2], A[3]
    n2 = s * s + a1 * a1 + a2 * a2 + a3 * a3
    _check_rotation_norm2(n2, "apply_directions(m, directions)")
    return _rotate(s, -a1, -a2, -a3, n2, D[0], D[1], D[2])


def _k_to_quat_translation(A):
    w, x, y, z, n2, t1, t2, t3 = _k_translation(A, "to_quat_translation(m)")
    inv = np.where(w < 0.0, -1.0, 1.0) / np.sqrt(n2)
    return w * inv, x * inv, y * inv, z * inv, t1, t2, t3


def _k_to_matrix(A):
    w, x, y, z, n2, t1, t2, t3 = _k_translation(A, "to_matrix(m)")
    k = 2.0 / n2
    xx, yy, zz = k * x * x, k * y * y, k * z * z
    xy, xz, yz = k * x * y, k * x * z, k * y * z
    wx, wy, wz = k * w * x, k * w * y, k * w * z
    zero = np.zeros_like(w)
    one = np.ones_like(w)
    return (
        1.0 - yy - zz, xy - wz, xz + wy, t1,
        xy + wz, 1.0 - xx - zz, yz - wx, t2,
        xz - wy, yz + wx, 1.0 - xx - yy, t3,
        zero, zero, zero, one,
    )


def _k_from_quat_translation(Q, T, name="from_quat_translation: q"):
    w, qx, qy, qz = Q
    t1, t2, t3 = T
    n2 = w * w + qx * qx + qy * qy + qz * qz
    _check_rotation_norm2(n2, name)
    inv = 1.0 / np.sqrt(n2)
    s, a1, a2, a3 = w * inv, -qx * inv, -qy * inv, -qz * inv
    # b = −½ (s t + a × t),  p = −½ (t · a)
    b1 = -0.5 * (s * t1 + (a2 * t3 - a3 * t2))
    b2 = -0.5 * (s * t2 + (a3 * t1 - a1 * t3))
    b3 = -0.5 * (s * t3 + (a1 * t2 - a2 * t1))
    p = -0.5 * (t1 * a1 + t2 * a2 + t3 * a3)
    return s, a1, a2, a3, b1, b2, b3, p


def _k_from_matrix(X):
    r00, r01, r02, t1, r10, r11, r12, t2, r20, r21, r22, t3, h0, h1, h2, h3 = X
    # Rigidity: orthonormal columns, det +1, bottom row (0, 0, 0, 1).
    gram_error = np.maximum.reduce([
        np.abs(r00 * r00 + r10 * r10 + r20 * r20 - 1.0),
        np.abs(r01 * r01 + r11 * r11 + r21 * r21 - 1.0),
        np.abs(r02 * r02 + r12 * r12 + r22 * r22 - 1.0),
        np.abs(r00 * r01 + r10 * r11 + r20 * r21),
        np.abs(r00 * r02 + r10 * r12 + r20 * r22),
        np.abs(r01 * r02 + r11 * r12 + r21 * r22),
        np.abs(h0), np.abs(h1), np.abs(h2), np.abs(h3 - 1.0),
    ])
    det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20)
    if np.any(gram_error > _RIGID_TOL) or np.any(det <= 0.0):
        raise ValueError(
            "from_matrix: expected rigid matrices (orthonormal rotation, det +1, bottom row 0 0 0 1); "
            "decompose scale and shear first"
        )
    # The quaternion from whichever of the four standard solutions has the largest pivot, so
    # that no branch divides by a small number.
    pivots = np.stack([1.0 + r00 + r11 + r22, 1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22])
    best = np.argmax(pivots, axis=0)
    root = 2.0 * np.sqrt(np.maximum(np.take_along_axis(pivots, best[None], 0)[0], 1e-300))
    quarter = 0.25 * root
    d0, d1, d2 = (r21 - r12) / root, (r02 - r20) / root, (r10 - r01) / root
    e0, e1, e2 = (r01 + r10) / root, (r02 + r20) / root, (r12 + r21) / root
    w = np.choose(best, [quarter, d0, d1, d2])
    x = np.choose(best, [d0, quarter, e0, e1])
    y = np.choose(best, [d1, e0, quarter, e2])
    z = np.choose(best, [d2, e1, e2, quarter])
    sign = np.where(w < 0.0, -1.0, 1.0)  # canonical: w ≥ 0
    return _k_from_quat_translation((w * sign, x * sign, y * sign, z * sign), (t1, t2, t3))


# --------------------------------------------------------------------------------------------
# algebra
# --------------------------------------------------------------------------------------------
def identity(shape=()):
    """The identity motor ``1``, as an array of shape ``shape + (8,)``."""
    shape = (int(shape),) if np.isscalar(shape) else tuple(shape)
    out = np.zeros(shape + (8,))
    out[..., 0] = 1.0
    return out


def mul(a, b):
    """Geometric product ``a b`` of motors ``(..., 8)``: the motion b, then a."""
    return _run(_k_mul, 8, _motor(a, "mul(a, b): a"), _motor(b, "mul(a, b): b"))


def reverse(m):
    """Reverse ``~m``: negates the six bivector components, keeps s and e0123."""
    out = _motor(m, "reverse(m)").copy()
    out[..., 1:7] *= -1.0
    return out


def normalize(m):
    """Study normalisation of motors ``(..., 8)``.

    The result satisfies both ``s² + |a|² = 1`` and ``s p − a·b = 0``, so it is an exact
    rigid motion (not only a unit rotation part). Raises ValueError for a zero rotation part.
    """
    return _run(_k_normalize, 8, _motor(m, "normalize(m)"))


def exp(bivector):
    """Exponential of bivectors ``(..., 6)`` (e23, e31, e12, e01, e02, e03): unit motors ``(..., 8)``.

    Closed form, with Taylor series below a rotation half-angle of 1e-2 so that tiny angles
    keep full precision. A pure e0i bivector b gives the translator ``1 + b``.
    """
    bv = checks.last_axis(bivector, 6, "exp(bivector)", "(bivector: e23, e31, e12, e01, e02, e03)")
    return _run(_k_exp, 8, bv)


def log(m):
    """Logarithm of motors ``(..., 8)``: bivectors ``(..., 6)`` (e23, e31, e12, e01, e02, e03).

    The input is Study-normalised first, and ``M`` and ``−M`` (the same rigid motion) give the
    same logarithm: the rotation angle lies in [0, π]. At exactly 180° (s = 0) the axis is kept.
    ``exp(log(M))`` equals M up to the sign of the double cover.
    """
    return _run(_k_log, 6, _motor(m, "log(m)"))


def sclerp(start, end, t):
    """Screw-linear interpolation ``exp(t log(end ~start)) start`` of motors ``(..., 8)``.

    ``t`` is a scalar or an array broadcasting against the motors' leading axes. The shortest
    path is taken (``end ~start`` is flipped when its scalar part is negative), so
    ``sclerp(a, b, t)`` and ``sclerp(a, −b, t)`` describe the same motion. t = 0 gives start
    and t = 1 gives end (as rigid motions; both are normalised). The speed is constant:
    equal steps in t give equal angles and equal distances along the screw axis.
    """
    start = _power_of_two_scaled(_motor(start, "sclerp: start"))
    end = _power_of_two_scaled(_motor(end, "sclerp: end"))
    t = checks.finite(np.asarray(t, dtype=np.float64), "sclerp: t")
    return _run(_k_sclerp, 8, start, end, t[..., None])


def _power_of_two_scaled(m):
    """``m`` (..., 8) times a power of two per motor that brings its largest component into [0.5, 1): exact,
    the same rigid motion, and no norm that overflows (a motor times 1e200) or underflows (times 1e-200)."""
    _mantissa, exponent = np.frexp(np.max(np.abs(m), axis=-1, keepdims=True))
    return np.ldexp(m, -exponent)


# --------------------------------------------------------------------------------------------
# constructors and conversions
# --------------------------------------------------------------------------------------------
def translator(v):
    """Translators ``1 − ½ (dx e01 + dy e02 + dz e03)`` for displacements ``v`` of shape ``(..., 3)``."""
    v = checks.last_axis(v, 3, "translator(v)", "(displacement x, y, z)")
    out = np.zeros(v.shape[:-1] + (8,))
    out[..., 0] = 1.0
    out[..., 4:7] = -0.5 * v
    return out


def rotor(axis, angle):
    """Rotors ``cos(θ/2) − sin(θ/2) n·(e23, e31, e12)`` about unit(axis) through the origin.

    ``axis`` is ``(..., 3)`` (normalised here; a zero axis raises ValueError), ``angle`` in
    radians broadcasts against the leading axes. Right-handed: +90° about z takes x to y.
    """
    axis = checks.last_axis(axis, 3, "rotor(axis, angle)", "(axis x, y, z)")
    angle = checks.finite(np.asarray(angle, dtype=np.float64), "rotor(axis, angle): angle")
    length = np.linalg.norm(axis, axis=-1)
    if np.any(length == 0.0):
        raise ValueError("rotor(axis, angle): the axis has zero length")
    n = axis / length[..., None]
    half = 0.5 * angle[..., None]
    lead = np.broadcast_shapes(n.shape[:-1], angle.shape)
    out = np.zeros(lead + (8,))
    out[..., 0] = np.cos(half[..., 0])
    out[..., 1:4] = -np.sin(half) * n
    return out


def from_quat_translation(q, t):
    """Motors ``(..., 8)`` from rotation quaternions ``q (..., 4)`` = (w, x, y, z) and translations ``t (..., 3)``.

    The motor rotates by q, then translates by t. ``q`` is normalised; a zero quaternion raises.
    """
    q = checks.last_axis(q, 4, "from_quat_translation: q", "(quaternion w, x, y, z)")
    t = checks.last_axis(t, 3, "from_quat_translation: t", "(translation x, y, z)")
    return _run(_k_from_quat_translation, 8, q, t)


def to_quat_translation(m):
    """Unit quaternions ``(..., 4)`` (w, x, y, z), with w ≥ 0, and translations ``(..., 3)`` of motors."""
    qt = _run(_k_to_quat_translation, 7, _motor(m, "to_quat_translation(m)"))
    return qt[..., :4], qt[..., 4:]


def to_matrix(m):
    """4×4 rigid matrices ``(..., 4, 4)`` of motors ``(..., 8)`` (column vectors: ``X' = A X``)."""
    m = _motor(m, "to_matrix(m)")
    return _run(_k_to_matrix, 16, m).reshape(m.shape[:-1] + (4, 4))


def from_matrix(matrix):
    """Motors ``(..., 8)`` of 4×4 rigid matrices ``(..., 4, 4)`` (rotation and translation only).

    Raises ValueError for matrices that are not rigid within 1e-4 (scale, shear, reflection,
    a bottom row other than (0, 0, 0, 1)). The rotation quaternion is canonical (w ≥ 0).
    """
    mat = np.asarray(matrix)
    if mat.ndim < 2 or mat.shape[-2:] != (4, 4):
        raise ValueError(f"from_matrix: expected shape (..., 4, 4), got {mat.shape}")
    flat = checks.last_axis(mat.reshape(mat.shape[:-2] + (16,)), 16, "from_matrix", "(4x4 matrix)")
    return _run(_k_from_matrix, 8, flat)


# --------------------------------------------------------------------------------------------
# action on points and directions
# --------------------------------------------------------------------------------------------
def apply_points(m, points):
    """Move points ``(N, 3)`` by motors ``(..., 8)``: the sandwich ``M X ~M`` on ``e123 + x e032 + …``.

    Shapes broadcast: one motor ``(8,)`` moves all points; motors ``(N, 8)`` move their own point;
    motors ``(B, 1, 8)`` with points ``(N, 3)`` give ``(B, N, 3)``. Non-unit motors act as their
    Study normalisation.
    """
    m = _motor(m, "apply_points(m, points)")
    pts = checks.last_axis(points, 3, "apply_points(m, points): points", "(points x, y, z)")
    if m.ndim == 1:
        # One motor: a 3×3 matrix product through BLAS is the fastest route.
        mat = to_matrix(m)
        return pts @ mat[:3, :3].T + mat[:3, 3]
    return _run(_k_apply_points, 3, m, pts)


def apply_directions(m, directions):
    """Rotate directions ``(N, 3)`` (ideal points ``x e032 + y e013 + z e021``) by motors ``(..., 8)``.

    Translation does not act on directions. Shapes broadcast as in :func:`apply_points`.
    """
    m = _motor(m, "apply_directions(m, directions)")
    d = checks.last_axis(directions, 3, "apply_directions(m, directions): directions", "(directions x, y, z)")
    if m.ndim == 1:
        return d @ to_matrix(m)[:3, :3].T
    return _run(_k_apply_directions, 3, m, d)
