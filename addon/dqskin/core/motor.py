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

Implementation note: every kernel reads the eight components as separate arrays and writes the
result with one ``np.stack``; products, exp and log are closed forms (no matrices, no loops).
"""

import numpy as np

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


# --------------------------------------------------------------------------------------------
# boundary checks
# --------------------------------------------------------------------------------------------
def _as_array(x, width, name, what):
    """``x`` as a float array whose last axis has ``width`` entries, finite; else ValueError."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiub":
        raise ValueError(f"{name}: expected a numeric array of shape (..., {width}) {what}, got dtype {arr.dtype}")
    if arr.ndim == 0 or arr.shape[-1] != width:
        raise ValueError(f"{name}: expected shape (..., {width}) {what}, got {arr.shape}")
    if arr.dtype.kind != "f":
        arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: input contains NaN or Inf")
    return arr


def _motor(m, name="motor"):
    return _as_array(m, 8, name, "(motor: 1, e23, e31, e12, e01, e02, e03, e0123)")


def _unpack(m):
    return (m[..., 0], m[..., 1], m[..., 2], m[..., 3], m[..., 4], m[..., 5], m[..., 6], m[..., 7])


def _pack(*components):
    return np.stack(np.broadcast_arrays(*components), axis=-1)


def _rotation_norm2(s, a1, a2, a3, name):
    n2 = s * s + a1 * a1 + a2 * a2 + a3 * a3
    if np.any(n2 < _ZERO_NORM2):
        raise ValueError(f"{name}: a motor has a zero rotation part (s = e23 = e31 = e12 = 0); it describes no rigid motion")
    return n2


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
    a = _motor(a, "mul(a, b): a")
    b = _motor(b, "mul(a, b): b")
    s1, x1, y1, z1, u1, v1, w1, p1 = _unpack(a)
    s2, x2, y2, z2, u2, v2, w2, p2 = _unpack(b)
    # Rotation part: a quaternion product in the (s, a) components.
    s = s1 * s2 - x1 * x2 - y1 * y2 - z1 * z2
    x = s1 * x2 + s2 * x1 - (y1 * z2 - z1 * y2)
    y = s1 * y2 + s2 * y1 - (z1 * x2 - x1 * z2)
    z = s1 * z2 + s2 * z1 - (x1 * y2 - y1 * x2)
    # Translation part: e0123 and e0i terms.
    p = s1 * p2 + p1 * s2 + x1 * u2 + y1 * v2 + z1 * w2 + u1 * x2 + v1 * y2 + w1 * z2
    u = s1 * u2 + s2 * u1 - p2 * x1 - p1 * x2 - (y1 * w2 - z1 * v2) - (v1 * z2 - w1 * y2)
    v = s1 * v2 + s2 * v1 - p2 * y1 - p1 * y2 - (z1 * u2 - x1 * w2) - (w1 * x2 - u1 * z2)
    w = s1 * w2 + s2 * w1 - p2 * z1 - p1 * z2 - (x1 * v2 - y1 * u2) - (u1 * y2 - v1 * x2)
    return _pack(s, x, y, z, u, v, w, p)


def reverse(m):
    """Reverse ``~m``: negates the six bivector components, keeps s and e0123."""
    m = _motor(m, "reverse(m)")
    out = m.copy()
    out[..., 1:7] *= -1.0
    return out


def normalize(m):
    """Study normalisation of motors ``(..., 8)``.

    The result satisfies both ``s² + |a|² = 1`` and ``s p − a·b = 0``, so it is an exact
    rigid motion (not only a unit rotation part). Raises ValueError for a zero rotation part.
    """
    m = _motor(m, "normalize(m)")
    s, a1, a2, a3, b1, b2, b3, p = _unpack(m)
    n2 = _rotation_norm2(s, a1, a2, a3, "normalize(m)")
    k = s * p - (a1 * b1 + a2 * b2 + a3 * b3)
    inv = 1.0 / np.sqrt(n2)
    c = k / n2
    return _pack(
        s * inv, a1 * inv, a2 * inv, a3 * inv,
        (b1 + c * a1) * inv, (b2 + c * a2) * inv, (b3 + c * a3) * inv,
        (p - c * s) * inv,
    )


def exp(bivector):
    """Exponential of bivectors ``(..., 6)`` (e23, e31, e12, e01, e02, e03): a unit motor ``(..., 8)``.

    Closed form with Taylor series below a rotation angle of 1e-2, so that tiny angles keep
    full precision. A pure e0i bivector b gives the translator ``1 + b``.
    """
    bv = _as_array(bivector, 6, "exp(bivector)", "(bivector: e23, e31, e12, e01, e02, e03)")
    a1, a2, a3, b1, b2, b3 = (bv[..., i] for i in range(6))
    u2 = a1 * a1 + a2 * a2 + a3 * a3
    u = np.sqrt(u2)
    ab = a1 * b1 + a2 * b2 + a3 * b3
    small = u < _SERIES_ANGLE
    safe_u = np.where(small, 1.0, u)
    c = np.cos(u)
    sigma = np.where(small, 1.0 - u2 / 6.0 + u2 * u2 / 120.0, np.sin(safe_u) / safe_u)
    # tau = (c - sigma) / u², the coefficient that keeps the result a rigid motion.
    tau = np.where(small, -1.0 / 3.0 + u2 / 30.0 - u2 * u2 / 840.0, (c - sigma) / (safe_u * safe_u)) * ab
    return _pack(
        c, sigma * a1, sigma * a2, sigma * a3,
        sigma * b1 + tau * a1, sigma * b2 + tau * a2, sigma * b3 + tau * a3,
        ab * sigma,
    )


def log(m):
    """Logarithm of motors ``(..., 8)``: bivectors ``(..., 6)`` (e23, e31, e12, e01, e02, e03).

    The input is Study-normalised first, and ``M`` and ``−M`` (the same rigid motion) give the
    same logarithm: the rotation angle lies in [0, π]. At exactly 180° (s = 0) the axis is kept.
    ``exp(log(M))`` equals M up to the sign of the double cover.
    """
    m = normalize(m)
    sign = np.where(m[..., 0] < 0.0, -1.0, 1.0)
    m = m * sign[..., None]
    s, a1, a2, a3, b1, b2, b3, p = _unpack(m)
    r2 = a1 * a1 + a2 * a2 + a3 * a3  # sin² of the half angle
    r = np.sqrt(r2)
    u = np.arctan2(r, s)  # the half angle, in [0, π/2]
    small = u < _SERIES_ANGLE
    safe_r = np.where(small, 1.0, r)
    u2 = u * u
    f = np.where(small, 1.0 + u2 / 6.0 + 7.0 * u2 * u2 / 360.0, u / safe_r)
    g = np.where(small, 1.0 / 3.0 + 2.0 * u2 / 15.0 + 2.0 * u2 * u2 / 63.0, (1.0 - s * f) / (safe_r * safe_r))
    gp = g * p
    return np.stack(
        [f * a1, f * a2, f * a3, f * b1 + gp * a1, f * b2 + gp * a2, f * b3 + gp * a3], axis=-1
    )


def sclerp(start, end, t):
    """Screw-linear interpolation ``exp(t log(end ~start)) start`` of motors ``(..., 8)``.

    ``t`` is a scalar or an array broadcasting against the motors' leading axes. The shortest
    path is taken: ``end ~start`` is flipped when its scalar part is negative, so
    ``sclerp(a, b, t)`` and ``sclerp(a, −b, t)`` describe the same motion. t = 0 gives start
    and t = 1 gives end (as rigid motions; both are normalised).
    """
    start = normalize(_motor(start, "sclerp: start"))
    end = normalize(_motor(end, "sclerp: end"))
    t = np.asarray(t, dtype=np.float64)
    if not np.isfinite(t).all():
        raise ValueError("sclerp: t contains NaN or Inf")
    delta = mul(end, reverse(start))
    delta = np.where(delta[..., :1] < 0.0, -delta, delta)
    return mul(exp(t[..., None] * log(delta)), start)


# --------------------------------------------------------------------------------------------
# constructors
# --------------------------------------------------------------------------------------------
def translator(v):
    """Translators ``1 − ½ (dx e01 + dy e02 + dz e03)`` for displacements ``v`` of shape ``(..., 3)``."""
    v = _as_array(v, 3, "translator(v)", "(displacement x, y, z)")
    one = np.ones(v.shape[:-1])
    zero = np.zeros(v.shape[:-1])
    return _pack(one, zero, zero, zero, -0.5 * v[..., 0], -0.5 * v[..., 1], -0.5 * v[..., 2], zero)


def rotor(axis, angle):
    """Rotors ``cos(θ/2) − sin(θ/2) n·(e23, e31, e12)`` about unit(axis) through the origin.

    ``axis`` is ``(..., 3)`` (normalised here; a zero axis raises ValueError), ``angle`` in
    radians broadcasts against the leading axes. Right-handed: +90° about z takes x to y.
    """
    axis = _as_array(axis, 3, "rotor(axis, angle)", "(axis x, y, z)")
    angle = np.asarray(angle, dtype=np.float64)
    if not np.isfinite(angle).all():
        raise ValueError("rotor(axis, angle): angle contains NaN or Inf")
    length = np.linalg.norm(axis, axis=-1)
    if np.any(length == 0.0):
        raise ValueError("rotor(axis, angle): the axis has zero length")
    n = axis / length[..., None]
    half = 0.5 * angle
    c = np.cos(half)
    sn = -np.sin(half)
    zero = np.zeros(np.broadcast(c, n[..., 0]).shape)
    return _pack(c, sn * n[..., 0], sn * n[..., 1], sn * n[..., 2], zero, zero, zero, zero)


def from_quat_translation(q, t):
    """Motors ``(..., 8)`` from rotation quaternions ``q (..., 4)`` = (w, x, y, z) and translations ``t (..., 3)``.

    The motor rotates by q, then translates by t. ``q`` is normalised; a zero quaternion raises.
    """
    q = _as_array(q, 4, "from_quat_translation: q", "(quaternion w, x, y, z)")
    t = _as_array(t, 3, "from_quat_translation: t", "(translation x, y, z)")
    n2 = _rotation_norm2(q[..., 0], q[..., 1], q[..., 2], q[..., 3], "from_quat_translation: q")
    inv = 1.0 / np.sqrt(n2)
    s = q[..., 0] * inv
    a1, a2, a3 = -q[..., 1] * inv, -q[..., 2] * inv, -q[..., 3] * inv
    t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
    # b = −½ (s t + a × t),  p = −½ (t · a)
    b1 = -0.5 * (s * t1 + (a2 * t3 - a3 * t2))
    b2 = -0.5 * (s * t2 + (a3 * t1 - a1 * t3))
    b3 = -0.5 * (s * t3 + (a1 * t2 - a2 * t1))
    p = -0.5 * (t1 * a1 + t2 * a2 + t3 * a3)
    return _pack(s, a1, a2, a3, b1, b2, b3, p)


def _quat_translation(m, name):
    """Unnormalised quaternion components and the exact translation of (possibly non-unit) motors.

    Study normalisation leaves the translation ``2 (−p a − s b + a × b) / n²`` unchanged in form,
    so no explicit normalisation pass is needed.
    """
    s, a1, a2, a3, b1, b2, b3, p = _unpack(m)
    n2 = _rotation_norm2(s, a1, a2, a3, name)
    k = 2.0 / n2
    t1 = k * (-p * a1 - s * b1 + (a2 * b3 - a3 * b2))
    t2 = k * (-p * a2 - s * b2 + (a3 * b1 - a1 * b3))
    t3 = k * (-p * a3 - s * b3 + (a1 * b2 - a2 * b1))
    return s, -a1, -a2, -a3, n2, t1, t2, t3


def to_quat_translation(m):
    """Unit quaternions ``(..., 4)`` (w, x, y, z), with w ≥ 0, and translations ``(..., 3)`` of motors."""
    m = _motor(m, "to_quat_translation(m)")
    w, x, y, z, n2, t1, t2, t3 = _quat_translation(m, "to_quat_translation(m)")
    inv = np.where(w < 0.0, -1.0, 1.0) / np.sqrt(n2)
    return _pack(w * inv, x * inv, y * inv, z * inv), _pack(t1, t2, t3)


def _rotation_entries(w, x, y, z, n2):
    """The nine entries of the rotation matrix of the quaternion (w, x, y, z) / sqrt(n2)."""
    k = 2.0 / n2
    xx, yy, zz = k * x * x, k * y * y, k * z * z
    xy, xz, yz = k * x * y, k * x * z, k * y * z
    wx, wy, wz = k * w * x, k * w * y, k * w * z
    return (
        (1.0 - yy - zz, xy - wz, xz + wy),
        (xy + wz, 1.0 - xx - zz, yz - wx),
        (xz - wy, yz + wx, 1.0 - xx - yy),
    )


def to_matrix(m):
    """4×4 rigid matrices ``(..., 4, 4)`` of motors ``(..., 8)`` (column vectors: ``X' = A X``)."""
    m = _motor(m, "to_matrix(m)")
    w, x, y, z, n2, t1, t2, t3 = _quat_translation(m, "to_matrix(m)")
    rows = _rotation_entries(w, x, y, z, n2)
    out = np.zeros(m.shape[:-1] + (4, 4))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = rows[i][j]
    out[..., 0, 3], out[..., 1, 3], out[..., 2, 3] = t1, t2, t3
    out[..., 3, 3] = 1.0
    return out


def from_matrix(matrix):
    """Motors ``(..., 8)`` of 4×4 rigid matrices ``(..., 4, 4)`` (rotation and translation only).

    Raises ValueError for matrices that are not rigid within 1e-4 (scale, shear, reflection,
    a bottom row other than (0, 0, 0, 1)). The rotation quaternion is canonical (w ≥ 0).
    """
    mat = np.asarray(matrix)
    if mat.ndim < 2 or mat.shape[-2:] != (4, 4):
        raise ValueError(f"from_matrix: expected shape (..., 4, 4), got {mat.shape}")
    mat = mat.astype(np.float64, copy=False)
    if not np.isfinite(mat).all():
        raise ValueError("from_matrix: input contains NaN or Inf")
    rot = mat[..., :3, :3]
    gram = np.einsum("...ki,...kj->...ij", rot, rot)
    if (
        np.any(np.abs(gram - np.eye(3)) > _RIGID_TOL)
        or np.any(np.linalg.det(rot) <= 0.0)
        or np.any(np.abs(mat[..., 3, :] - (0.0, 0.0, 0.0, 1.0)) > _RIGID_TOL)
    ):
        raise ValueError(
            "from_matrix: expected rigid matrices (orthonormal rotation, det +1, bottom row 0 0 0 1); "
            "decompose scale and shear first"
        )
    q = _quat_from_rotation(rot)
    return from_quat_translation(q, mat[..., :3, 3])


def _quat_from_rotation(r):
    """Quaternions (w, x, y, z) with w ≥ 0 of rotation matrices ``(..., 3, 3)``.

    Each of the four standard solutions is computed and, per matrix, the numerically best
    (largest pivot) one is taken, so that no branch divides by a small number.
    """
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    pivots = np.stack(
        [1.0 + r00 + r11 + r22, 1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22], axis=-1
    )
    best = np.argmax(pivots, axis=-1)
    root = 2.0 * np.sqrt(np.maximum(np.take_along_axis(pivots, best[..., None], -1)[..., 0], 1e-300))
    candidates = np.stack(
        [
            np.stack([0.25 * root, (r21 - r12) / root, (r02 - r20) / root, (r10 - r01) / root], -1),
            np.stack([(r21 - r12) / root, 0.25 * root, (r01 + r10) / root, (r02 + r20) / root], -1),
            np.stack([(r02 - r20) / root, (r01 + r10) / root, 0.25 * root, (r12 + r21) / root], -1),
            np.stack([(r10 - r01) / root, (r02 + r20) / root, (r12 + r21) / root, 0.25 * root], -1),
        ],
        axis=-2,
    )
    q = np.take_along_axis(candidates, best[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


# --------------------------------------------------------------------------------------------
# action on points and directions
# --------------------------------------------------------------------------------------------
def _rotate(w, x, y, z, n2, px, py, pz):
    """Rotate (px, py, pz) by the quaternion (w, x, y, z)/sqrt(n2): v + 2w (q×v) + 2 q×(q×v), scaled."""
    cx = y * pz - z * py
    cy = z * px - x * pz
    cz = x * py - y * px
    k = 2.0 / n2
    dx = w * cx + (y * cz - z * cy)
    dy = w * cy + (z * cx - x * cz)
    dz = w * cz + (x * cy - y * cx)
    return px + k * dx, py + k * dy, pz + k * dz


def apply_points(m, points):
    """Move points ``(N, 3)`` by motors ``(..., 8)``: the sandwich ``M X ~M`` on ``e123 + x e032 + …``.

    Shapes broadcast: one motor ``(8,)`` moves all points; motors ``(N, 8)`` move their own point;
    motors ``(B, 1, 8)`` with points ``(N, 3)`` give ``(B, N, 3)``. Non-unit motors are treated
    as their Study normalisation.
    """
    m = _motor(m, "apply_points(m, points)")
    pts = _as_array(points, 3, "apply_points(m, points): points", "(points x, y, z)")
    if m.ndim == 1:
        # One motor: a 3×3 matrix product through BLAS is the fastest route.
        mat = to_matrix(m)
        return pts @ mat[:3, :3].T + mat[:3, 3]
    w, x, y, z, n2, t1, t2, t3 = _quat_translation(m, "apply_points(m, points)")
    rx, ry, rz = _rotate(w, x, y, z, n2, pts[..., 0], pts[..., 1], pts[..., 2])
    return _pack(rx + t1, ry + t2, rz + t3)


def apply_directions(m, directions):
    """Rotate directions ``(N, 3)`` (ideal points ``x e032 + y e013 + z e021``) by motors ``(..., 8)``.

    Translation does not act on directions. Shapes broadcast as in :func:`apply_points`.
    """
    m = _motor(m, "apply_directions(m, directions)")
    d = _as_array(directions, 3, "apply_directions(m, directions): directions", "(directions x, y, z)")
    if m.ndim == 1:
        return d @ to_matrix(m)[:3, :3].T
    s, a1, a2, a3 = m[..., 0], m[..., 1], m[..., 2], m[..., 3]
    n2 = _rotation_norm2(s, a1, a2, a3, "apply_directions(m, directions)")
    return _pack(*_rotate(s, -a1, -a2, -a3, n2, d[..., 0], d[..., 1], d[..., 2]))
