# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender's matrix-to-dual-quaternion conversion (``mat4_to_dquat``), vectorised over bones.

numpy only, float64. :func:`bone_dual_quats` turns the bones' deform matrices ``(B, 4, 4)``
(rest point -> posed point) and rest matrices ``(B, 4, 4)`` (``bone.matrix_local``) into
:class:`BoneDualQuats`: per bone a rotation quaternion ``(w, x, y, z)`` with w >= 0, Blender's
dual part ``½ (0, t) ⊗ q``, and, for bones that take the scale branch, the scale matrix.

These are Blender's quaternion-plus-dual layout (``DualQuat`` in ``BLI_math_rotation.h``), not
the PGA motors of :mod:`dqskin.core.motor`; :attr:`BoneDualQuats.motors` converts.

The scale branch: ``baseRS = deform · rest``. When ``deform``'s 3×3 part is not orthonormal
(tolerance 1e-5 on the column dot products), or ``det(deform) < 0``, or the squared distance of
baseRS's column lengths from (1, 1, 1) exceeds 1e-8, baseRS is orthogonalised keeping its Y axis
(the bone's axis), ``R = baseR · rest⁻¹`` is the rigid part and
``scale = rest · (baseR⁻¹ · baseRS) · rest⁻¹`` the scale/shear matrix. Otherwise ``R = deform``
and the bone has no scale. Quaternions follow ``mat3_normalized_to_quat_fast`` branch by branch,
so degenerate (zero-scale) matrices give the same quaternion as in Blender.
"""

import numpy as np

from . import checks

__all__ = ["BoneDualQuats", "affine_inverse", "bone_dual_quats"]

# Blender's tolerances in mat4_to_dquat / is_orthonormal_m3 / normalize_v3.
_ORTHONORMAL_TOL = 1e-5
_SCALE_TOL2 = 1e-8
_NORMALIZE_MIN2 = 1e-35


def _normalize_rows(v):
    """Blender's normalize_v3 on (..., 3): vectors with |v|² ≤ 1e-35 become zero."""
    n2 = np.einsum("...i,...i->...", v, v)
    ok = n2 > _NORMALIZE_MIN2
    inv = np.where(ok, 1.0 / np.sqrt(np.where(ok, n2, 1.0)), 0.0)
    return v * inv[..., None]


def _orthogonalize_keep_y(m):
    """Blender's ``orthogonalize_m4(m, 1)`` on the 3×3 parts ``m`` (B, 3, 3), columns = axes.

    Keeps the direction of the Y column, rebuilds X and Z orthonormal to it and gives each
    column back its original length.
    """
    size = np.linalg.norm(m, axis=1)
    x, y, z = m[:, :, 0], m[:, :, 1], m[:, :, 2]
    y = _normalize_rows(y)
    first = np.einsum("bi,bi->b", y, x) < 1
    second = ~first & (np.einsum("bi,bi->b", x, z) < 1)
    # Generic case: Z from X × Y, then X from Y × Z.
    z1 = _normalize_rows(_cross(x, y))
    x1 = _cross(y, z1)
    # X (nearly) along Y: X from Y × Z, then Z from X × Y.
    x2 = _normalize_rows(_cross(y, z))
    z2 = _cross(x2, y)
    # Both degenerate: a vector made by permuting Y's components.
    x3 = _normalize_rows(_cross(y, y[:, [1, 2, 0]]))
    z3 = _cross(x3, y)
    xo = np.where(first[:, None], x1, np.where(second[:, None], x2, x3))
    zo = np.where(first[:, None], z1, np.where(second[:, None], z2, z3))
    return np.stack([xo, y, zo], axis=2) * size[:, None, :]


def _quat_from_matrix(m):
    """Blender's ``mat4_to_quat`` on 3×3 parts ``m`` (B, 3, 3): unit (w, x, y, z) with w ≥ 0.

    Columns are normalised first; a negative determinant negates the matrix, a non-finite one
    gives the identity; then ``mat3_normalized_to_quat_fast`` (Mike Day's method): the branch
    (w, x, y or z largest) is chosen by Blender's tests on the diagonal, so degenerate
    (zero-scale) matrices map to the same quaternion as in Blender (the identity for zero).
    """
    n2 = np.einsum("bij,bij->bj", m, m)
    inv = np.zeros_like(n2)
    ok = n2 > _NORMALIZE_MIN2
    inv[ok] = 1.0 / np.sqrt(n2[ok])
    m = m * inv[:, None, :]
    det = np.linalg.det(m)
    if not np.isfinite(det).all():
        m[~np.isfinite(det)] = np.eye(3)
    if (det < 0).any():
        m[det < 0] *= -1.0
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    a, b, c = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    d, e, f = m[:, 1, 0] + m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 2, 1] + m[:, 1, 2]
    # Row i: s_i · q in the branch where component i is the largest (s_i = 2 √trace_i); the
    # matrix is symmetric, its diagonal holds the four traces.
    numerators = np.empty((len(m), 4, 4))
    numerators[:, 0, 0] = 1 + m00 + m11 + m22
    numerators[:, 1, 1] = 1 + m00 - m11 - m22
    numerators[:, 2, 2] = 1 - m00 + m11 - m22
    numerators[:, 3, 3] = 1 - m00 - m11 + m22
    for (i, j), value in zip(((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)), (a, b, c, d, e, f)):
        numerators[:, i, j] = numerators[:, j, i] = value
    branch = np.where(m22 < 0, np.where(m00 > m11, 1, 2), np.where(m00 < -m11, 3, 0))
    rows = np.arange(len(m))
    num = numerators[rows, branch]
    trace = num[rows, branch]
    s = 2.0 * np.sqrt(np.maximum(trace, 0.0))
    s = np.where(num[:, 0] < 0, -s, s)  # Blender's sign choice: w ≥ 0
    q = num / np.where(s != 0, s, 1.0)[:, None]
    q[s == 0] = 0.0
    unit_trace = trace == 1.0
    if unit_trace.any():  # degenerate: only the branch's own component is non-zero
        others_zero = np.count_nonzero(q, axis=1) - (q[rows, branch] != 0) == 0
        fix = unit_trace & others_zero
        q[rows[fix], branch[fix]] = 1.0
    n2 = np.einsum("bi,bi->b", q, q)
    renorm = np.abs(n2 - 1.0) >= 0.0006
    if renorm.any():
        q[renorm] /= np.sqrt(n2[renorm])[:, None]
    return q


def _cross(u, v):
    """Cross products of (B, 3) arrays (np.cross is slow on small arrays)."""
    out = np.empty(np.broadcast(u, v).shape)
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def _quat_to_matrix(q):
    """Rotation matrices (B, 3, 3) of unit quaternions (B, 4) (w, x, y, z)."""
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


class BoneDualQuats:
    """Per-bone dual quaternions as Blender's ``mat4_to_dquat`` makes them (float64, B bones).

    - ``quat`` (B, 4): rotation quaternion (w, x, y, z), w ≥ 0, of the rigid part R;
    - ``dual`` (B, 4): Blender's dual part ``½ (0, t) ⊗ q``;
    - ``translation`` (B, 3): t, the translation of R;
    - ``rigid`` (B, 4, 4): R;
    - ``scaled`` (B,) bool: the bone took the scale branch;
    - ``scale`` (B, 4, 4): its scale matrix ``rest · S · rest⁻¹`` (identity when not scaled);
    - ``motors`` (B, 8): the rigid parts as unit motors of :mod:`dqskin.core.motor`
      (layout (s, a1, a2, a3, b1, b2, b3, p), q = (s, −a)).
    """

    def __init__(self, quat, dual, rigid, scaled, scale):
        self.quat = quat
        self.dual = dual
        self.rigid = rigid
        self.translation = rigid[:, :3, 3].copy()
        self.scaled = scaled
        self.scale = scale
        self._motors = None

    def __len__(self):
        return len(self.quat)

    @property
    def motors(self):
        if self._motors is None:
            from . import motor

            self._motors = motor.from_quat_translation(self.quat, self.translation)
        return self._motors

    def __repr__(self):
        return f"BoneDualQuats(bones={len(self)}, scaled={int(self.scaled.sum())})"


def affine_inverse(matrix):
    """Inverse of affine (..., 4, 4) float64 matrices (last row 0 0 0 1), without LAPACK.

    The 3x3 part through its adjugate (rows ``c1 x c2``, ``c2 x c0``, ``c0 x c1`` over the
    determinant, ``c`` its columns). ``np.linalg.inv`` costs 1-20 ms per call for a stack of a few
    matrices when the BLAS threads compete for busy cores (and tens of ms for hundreds of B-Bone
    joints); this costs microseconds. The callers check that the matrices are invertible.
    """
    m = np.asarray(matrix, dtype=np.float64)
    a = m[..., :3, :3]
    c0, c1, c2 = a[..., :, 0], a[..., :, 1], a[..., :, 2]
    rows = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=-2)
    det = np.einsum("...i,...i->...", c0, rows[..., 0, :])
    inv_a = rows / det[..., None, None]
    out = np.zeros(m.shape, dtype=np.float64)
    out[..., :3, :3] = inv_a
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", inv_a, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def bone_dual_quats(deform, rest):
    """Blender's ``mat4_to_dquat(basemat=rest, mat=deform)`` for every bone.

    Parameters
    ----------
    deform : (B, 4, 4) float
        Deform matrices (rest point -> posed point), ``pose_bone.matrix @ bone.matrix_local⁻¹``.
    rest : (B, 4, 4) float
        ``bone.matrix_local`` of each bone, in the same space.

    Returns
    -------
    BoneDualQuats
        Quaternions, dual parts, motors, and the scale matrices of bones with scale or shear.

    Raises
    ------
    ValueError
        Wrong shapes, NaN or Inf, or a singular rest matrix.
    """
    mat = checks.matrices(deform, "deform")
    base = checks.matrices(rest, "rest", len(mat), "deform")
    singular = np.abs(np.linalg.det(base[:, :3, :3])) < 1e-12
    if singular.any():
        raise ValueError(f"rest: the matrices of bones {checks.some(np.flatnonzero(singular))} are singular")
    b = len(mat)
    eye = np.eye(3)
    base_rs = mat @ base
    size = np.linalg.norm(base_rs[:, :3, :3], axis=1)
    m3 = mat[:, :3, :3]
    gram = np.einsum("bji,bjk->bik", m3, m3)
    orthonormal = np.all(np.abs(gram - eye) <= _ORTHONORMAL_TOL, axis=(1, 2))
    scaled = ~orthonormal | (np.linalg.det(mat) < 0) | (np.sum((size - 1.0) ** 2, axis=1) > _SCALE_TOL2)

    rigid = mat.copy()
    scale = np.zeros((b, 4, 4))
    scale[:, [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    if scaled.any():
        rs = base_rs[scaled]
        base_quat = _quat_from_matrix(_orthogonalize_keep_y(rs[:, :3, :3]))
        base_r = np.zeros_like(rs)
        base_r[:, :3, :3] = _quat_to_matrix(base_quat)
        base_r[:, :, 3] = rs[:, :, 3]
        base_inv = affine_inverse(base[scaled])
        rigid[scaled] = base_r @ base_inv
        s = affine_inverse(base_r) @ rs
        scale[scaled] = base[scaled] @ s @ base_inv
    quat = _quat_from_matrix(rigid[:, :3, :3])
    # Dual part ½ (0, t) ⊗ q = ½ (−t·v, w t + t × v).
    dual = np.empty((b, 4))
    t, w, v = rigid[:, :3, 3], quat[:, :1], quat[:, 1:]
    dual[:, 0] = -0.5 * np.einsum("bi,bi->b", t, v)
    dual[:, 1:] = 0.5 * (w * t + _cross(t, v))
    return BoneDualQuats(quat, dual, rigid, scaled, scale)
