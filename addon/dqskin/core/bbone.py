# SPDX-License-Identifier: GPL-3.0-or-later
"""B-Bones as Blender's Armature modifier deforms them, as "virtual bones" for the kernels.

Numpy only. What Blender computes (read in ``armature.cc`` and ``armature_deform.cc``, checked
against bpy 4.2.23, 4.5.18 and 5.0.1 by ``tests/test_bbone.py``):

Joints, not segments
--------------------
A bone with ``S = bone.bbone_segments > 1`` is evaluated (``BKE_pchan_bbone_segments_cache_compute``)
into ``S + 1`` *joint* matrices along its Bézier curve, one at the head, one between each pair of
segments, one at the tail, each in the bone's local space (origin at the head, Y along the
bone). They are computed twice: for the rest pose (only the Edit-mode B-Bone values of the
``Bone`` and the handles' rest positions) and for the pose (the ``Bone`` values plus, or for the
scales times, the ``PoseBone`` values; the handles' posed positions; ease and curve possibly
scaled by the handles' Y scale). Python reads them with ``PoseBone.bbone_segment_matrix(i,
rest=...)`` for ``i`` in ``0..S``: the joint matrix in bone-local space, the same array the
modifier uses. The joints carry the curve's position and tangent (their Y axis), the
interpolated roll, and the in/out scales on their X and Z axes (lengthwise scale spaces
the joints along the curve instead).

Deform matrices
---------------
The modifier keeps ``S + 2`` matrices per B-Bone: entry 0 is ``bone.matrix_local⁻¹`` (only used to
find a vertex's segment), entry ``a + 1`` deforms with joint ``a``::

    deform[a] = chan · L · P[a] · R[a]⁻¹ · L⁻¹        chan = pose_bone.matrix · L⁻¹,
                                                       L = bone.matrix_local,
                                                       P, R = posed and rest joint matrices

and Preserve Volume takes ``mat4_to_dquat(basemat, deform[a])`` with ``basemat`` the rest
joint in armature space with its three axes normalised to unit length (``normalize_m4(L ·
R[a])``), so the scale branch of DQS (see ``core/skinning.py``) splits scale against the joint's
own rest frame, not against ``L``. A plain bone keeps ``chan`` and ``basemat = L``.

A vertex's two joints
---------------------
Per (vertex, B-Bone) Blender maps the vertex's armature-space position ``co`` (the modifier's
input coordinates, so after shape keys) to a head-to-tail coordinate ``h`` in [0, 1], then
``pre = h · S``, ``index = clamp(floor(pre), 0, S − 1)``, ``blend = clamp(pre − index, 0, 1)``
(``BKE_pchan_bbone_deform_clamp_segment_index``). It accumulates joint ``index`` with weight
``w · (1 − blend)`` and then joint ``index + 1`` with ``w · blend`` (in that order, inside the
bone's turn in the vertex's group order), while the total weight gains ``w`` once. ``h`` comes
from ``bone.bbone_mapping_mode``:

- ``STRAIGHT`` (``find_bbone_segment_index_straight``): ``h = y / bone.length``, ``y`` the
  vertex's coordinate along the bone's rest Y axis (``L⁻¹ · co``).
- ``CURVED`` (``find_bbone_segment_index_curved``, PR #110758): each rest joint defines a plane
  (point = joint origin in armature space, normal = its unit Y axis). A binary search over the
  planes, numbered −1 … S + 1 with the ends virtual, finds the two planes around ``co``
  (``mid = (start + end + bias) // 2``, bias 1 after a step to the left); ``h`` interpolates
  linearly between their signed distances (0 before the head plane, 1 past the tail plane). Then,
  from the deepest plane of the search back to the first, ``h`` is pulled toward the ideal
  ``plane_pos + distance / arc_length`` where that lowers the slope, inside a band whose width
  shrinks with the search depth (``depth_scale``, from the rest curve's straight and arc
  lengths, tuning constants 0.222, 3 and 7). :func:`segment_index_curved` does exactly this for
  all vertices at once.

Versions
--------
The joint layout (S + 1 joints, S + 2 deform matrices), both mapping modes (``bbone_mapping_mode``
with ``STRAIGHT`` and ``CURVED``; Curved came with PR #110758, before 4.2),
``PoseBone.bbone_segment_matrix`` and ``PoseBone.bbone_segment_index`` are the same in 4.2.23,
4.5.18 and 5.0.1 (checked in the three bpy venvs; ``tests/test_bbone.py`` passes unchanged in
each, Rigify's human included). No version branch is needed. (Old Blender, 2.7x, kept one
matrix per segment and no blend; not supported.) A public copy of Blender's newer source
(after 5.0) adds the bones group by group over all vertices (``vertex_groups_to_masks``), so
its accumulation order would be the vertex-group index order rather than each vertex's own
entry order: that would change only DQS's sign rule, in the bind's slot order (``bind.py``), not
here. Re-check when a newer bpy is pinned.

Virtual bones
-------------
Real bone ``b`` with ``S > 1`` becomes ``S + 1`` virtual bones (its joints), a plain bone one.
:func:`expand_bind` turns a bind over real bones into one over virtual bones: slot ``j`` of a
vertex becomes slots (joint ``index``, weight ``w·(1 − blend)``) and (joint ``index + 1``, weight
``w·blend``) in that order, zero-weight slots are dropped and the rest keep their order, so
the kernels' running-sum sign rule sees the same sequence as Blender. :func:`virtual_matrices`
gives the virtual bones' ``(deform, rest)`` for a pose; ``dqskin.core.skinning.lbs`` / ``dqs``
then reproduce the modifier unchanged.
"""
from dataclasses import dataclass

import numpy as np

__all__ = (
    "STRAIGHT",
    "CURVED",
    "BBoneRig",
    "Boundaries",
    "clamp_segment_index",
    "segment_index_straight",
    "segment_boundaries",
    "segment_index_curved",
    "segment_index",
    "make_rig",
    "expand_bind",
    "virtual_matrices",
)

STRAIGHT = "STRAIGHT"
CURVED = "CURVED"

# Blender's MAX_BBONE_SUBDIV.
MAX_SEGMENTS = 32


def clamp_segment_index(head_tail, segments):
    """(index (n,) int32, blend (n,) float32) from head-to-tail coordinates ``h`` (n,).

    ``BKE_pchan_bbone_deform_clamp_segment_index``: ``pre = clamp(h, 0, 1) · S``, ``index =
    clamp(floor(pre), 0, S − 1)``, ``blend = clamp(pre − index, 0, 1)``, in float32 like Blender.
    """
    h = np.clip(np.asarray(head_tail, dtype=np.float32), 0.0, 1.0)
    pre = h * np.float32(segments)
    index = np.clip(np.floor(pre), 0, segments - 1).astype(np.int32)
    blend = np.clip(pre - index.astype(np.float32), 0.0, 1.0).astype(np.float32)
    return index, blend


def segment_index_straight(points, matrix_local, length, segments, inverse=None):
    """Straight mapping: (index, blend) of armature-space ``points`` (n, 3) for one B-Bone.

    ``h = (matrix_local⁻¹ · p).y / length``; ``inverse``: ``matrix_local⁻¹`` when known.
    """
    points = np.asarray(points, dtype=np.float64)
    if inverse is None:
        inverse = np.linalg.inv(np.asarray(matrix_local, dtype=np.float64))
    inv_row = np.asarray(inverse, dtype=np.float64)[1]
    y = points @ inv_row[:3] + inv_row[3]
    return clamp_segment_index(y / float(length), segments)


@dataclass(frozen=True)
class Boundaries:
    """The Curved mapping's rest planes of one B-Bone (``compute_bbone_segment_boundaries``).

    normals : (S + 1, 3) unit Y axes of the rest joints, armature space
    offsets : (S + 1,) ``dot(joint origin, normal)``
    arc_reciprocal : 1 / (length of the polyline through the joints)
    depth_scale : (bsp_depth,) reciprocal smoothing band width per binary-search level
    """

    normals: np.ndarray
    offsets: np.ndarray
    arc_reciprocal: float
    depth_scale: np.ndarray

    @property
    def segments(self):
        return len(self.offsets) - 1


def segment_boundaries(matrix_local, rest_joints):
    """:class:`Boundaries` of one B-Bone from ``matrix_local`` (4, 4) and its rest joints (S + 1, 4, 4).

    ``rest_joints`` are bone-local, as ``PoseBone.bbone_segment_matrix(i, rest=True)`` returns them.
    """
    matrix_local = np.asarray(matrix_local, dtype=np.float64)
    joints = np.asarray(rest_joints, dtype=np.float64)
    segments = len(joints) - 1
    if segments < 2:
        raise ValueError(f"a B-Bone needs at least 2 segments, got {segments}")
    points = joints[:, :3, 3] @ matrix_local[:3, :3].T + matrix_local[:3, 3]
    normals = joints[:, :3, 1] @ matrix_local[:3, :3].T
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", points, normals)
    arc = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
    depth = int(np.ceil(np.log2(segments + 2)))
    straight = float(np.linalg.norm(points[-1] - points[0]))
    max_depth_scale = segments * (straight / arc) * 0.222
    factor = max(max_depth_scale, 1.0) ** (1.0 / (depth - 1))
    depth_scale = (segments / max_depth_scale) * factor ** np.arange(depth)
    return Boundaries(normals, offsets, 1.0 / arc, depth_scale)


def segment_index_curved(points, boundaries):
    """Curved mapping: (index, blend) of armature-space ``points`` (n, 3) for one B-Bone.

    The binary search and its smoothing pass run for all points at once (one step per level
    of the search, at most ``ceil(log2(S + 2))``).
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    segments = boundaries.segments
    dist = points @ boundaries.normals.T - boundaries.offsets  # (n, S + 1) signed plane distances
    rows = np.arange(n)
    start = np.full(n, -1, dtype=np.int64)
    end = np.full(n, segments + 1, dtype=np.int64)
    bias = np.zeros(n, dtype=np.int64)
    stack = []  # per search level: (plane index, active) of every point
    active = end - start > 1
    while active.any():
        mid = np.where(active, (start + end + bias) // 2, 0)
        left = dist[rows, mid] < 0
        end = np.where(active & left, mid, end)
        start = np.where(active & ~left, mid, start)
        bias = np.where(active, left.astype(np.int64), bias)
        stack.append((mid, active))
        active = end - start > 1

    size = 1.0 / segments
    d1 = np.abs(dist[rows, np.clip(start, 0, segments)])
    d2 = np.abs(dist[rows, np.clip(end, 0, segments)])
    total = d1 + d2
    t = np.divide(d1, total, out=np.zeros(n), where=total > 0)
    head_tail = np.where(end <= 0, 0.0, np.where(start >= segments, 1.0, size * (start + t)))

    for level in range(len(stack) - 1, -1, -1):
        mid, act = stack[level]
        plane_pos = mid * size
        point_dist = dist[rows, mid] * boundaries.arc_reciprocal
        point_abs = np.abs(point_dist)
        gap = np.abs(head_tail - plane_pos) - point_abs
        coeff = 1.0 - point_abs * boundaries.depth_scale[level]
        use = act & (gap > 0) & (coeff > 0)
        scaled = gap * 3.0
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = scaled / (scaled + point_abs)
        smooth = coeff * coeff * 8.0 / (7.0 * coeff + 1.0)
        f = np.where(use, slope * smooth, 0.0)
        head_tail = np.where(use, f * (plane_pos + point_dist) + (1.0 - f) * head_tail, head_tail)
    return clamp_segment_index(head_tail, segments)


@dataclass(frozen=True)
class BBoneRig:
    """Rest data of a bind's bones, real (B) and virtual (V).

    segments : (B,) int32, 1 for a plain bone
    first : (B,) int32, each real bone's first virtual bone (its joint 0)
    owner : (V,) int32, real bone of each virtual bone
    joint : (V,) int32, joint index of each virtual bone (0 for a plain bone)
    matrix_local : (B, 4, 4) float64, ``bone.matrix_local``
    lengths : (B,) float64, ``bone.length``
    mapping : tuple of B str, :data:`STRAIGHT` or :data:`CURVED`
    rest_joints : (V, 4, 4) float64, bone-local rest joint of each virtual bone (identity for a
        plain bone)
    boundaries : tuple of B (:class:`Boundaries` or None), for the Curved B-Bones
    inverse_local : (B, 4, 4) float64, ``matrix_local⁻¹``
    joint_inverse : (V, 4, 4) float64, ``(L · R)⁻¹`` per virtual bone (``L⁻¹`` for a plain bone)
    joint_rest : (V, 4, 4) float64, DQS's ``basemat`` per virtual bone: ``normalize_axes(L · R)``
        for a joint, ``L`` for a plain bone
    """

    segments: np.ndarray
    first: np.ndarray
    owner: np.ndarray
    joint: np.ndarray
    matrix_local: np.ndarray
    lengths: np.ndarray
    mapping: tuple
    rest_joints: np.ndarray
    boundaries: tuple
    inverse_local: np.ndarray
    joint_inverse: np.ndarray
    joint_rest: np.ndarray

    @property
    def bone_count(self):
        return len(self.segments)

    @property
    def virtual_count(self):
        return len(self.owner)

    @property
    def bbones(self):
        """Indices (int array) of the real bones that are B-Bones."""
        return np.flatnonzero(self.segments > 1)


def _normalize_axes(m):
    out = m.copy()
    norms = np.linalg.norm(out[:, :3, :3], axis=1, keepdims=True)
    out[:, :3, :3] = np.divide(out[:, :3, :3], norms, out=np.zeros_like(out[:, :3, :3]), where=norms > 0)
    return out


def make_rig(segments, matrix_local, lengths, rest_joints, mapping=None):
    """:class:`BBoneRig` from per-bone rest data.

    Parameters
    ----------
    segments : (B,) int, ``bone.bbone_segments``
    matrix_local : (B, 4, 4), ``bone.matrix_local``
    lengths : (B,), ``bone.length``
    rest_joints : sequence of B entries, ``None`` for a plain bone, else (S + 1, 4, 4)
        ``bbone_segment_matrix(i, rest=True)`` for i in 0..S
    mapping : sequence of B str, ``bone.bbone_mapping_mode`` (default all Straight)
    """
    segments = np.asarray(segments, dtype=np.int32).reshape(-1)
    b = len(segments)
    matrix_local = np.asarray(matrix_local, dtype=np.float64).reshape(b, 4, 4)
    lengths = np.asarray(lengths, dtype=np.float64).reshape(b)
    if mapping is None:
        mapping = (STRAIGHT,) * b
    mapping = tuple(str(m) for m in mapping)
    if len(rest_joints) != b or len(mapping) != b:
        raise ValueError(f"rest_joints and mapping need one entry per bone ({b})")
    if (segments < 1).any() or (segments > MAX_SEGMENTS).any():
        raise ValueError(f"bbone segments must be in 1..{MAX_SEGMENTS}")
    if not (np.isfinite(matrix_local).all() and np.isfinite(lengths).all()) or (lengths <= 0).any():
        raise ValueError("matrix_local and lengths must be finite, lengths positive")
    counts = np.where(segments > 1, segments + 1, 1)
    first = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int32)
    owner = np.repeat(np.arange(b, dtype=np.int32), counts)
    joint = (np.arange(len(owner)) - first[owner]).astype(np.int32)
    joints = np.tile(np.eye(4), (len(owner), 1, 1))
    boundaries = []
    for i in range(b):
        if segments[i] == 1:
            boundaries.append(None)
            continue
        rj = np.asarray(rest_joints[i], dtype=np.float64)
        if rj.shape != (segments[i] + 1, 4, 4) or not np.isfinite(rj).all():
            raise ValueError(f"bone {i}: rest joints must be finite ({segments[i] + 1}, 4, 4), got {rj.shape}")
        joints[first[i]:first[i] + counts[i]] = rj
        if mapping[i] not in (STRAIGHT, CURVED):
            raise ValueError(f"bone {i}: mapping must be {STRAIGHT!r} or {CURVED!r}, not {mapping[i]!r}")
        boundaries.append(segment_boundaries(matrix_local[i], rj) if mapping[i] == CURVED else None)
    joint_frames = matrix_local[owner] @ joints  # armature-space rest joints (L for a plain bone)
    try:
        inverse_local = np.linalg.inv(matrix_local)
        joint_inverse = np.linalg.inv(joint_frames)
    except np.linalg.LinAlgError:
        raise ValueError("a bone's rest matrix or a B-Bone's rest joint is singular (zero scale)") from None
    joint_rest = np.where((segments[owner] > 1)[:, None, None], _normalize_axes(joint_frames), joint_frames)
    return BBoneRig(segments, first, owner, joint, matrix_local, lengths, mapping, joints, tuple(boundaries),
                    inverse_local, joint_inverse, joint_rest)


def segment_index(rig, bone, points):
    """(index (n,) int32, blend (n,) float32) of armature-space ``points`` for B-Bone ``bone``."""
    s = int(rig.segments[bone])
    if rig.boundaries[bone] is not None:
        return segment_index_curved(points, rig.boundaries[bone])
    return segment_index_straight(points, rig.matrix_local[bone], rig.lengths[bone], s, rig.inverse_local[bone])


def expand_bind(rig, indices, weights, points):
    """A bind over real bones as one over the rig's virtual bones.

    Parameters
    ----------
    rig : BBoneRig
    indices : (N, k) int, real bone per slot, in the vertex's own group order
    weights : (N, k) float, 0 in unused slots
    points : (N, 3) rest positions in **armature space** (the modifier's input, after shape
        keys, through ``target_to_armature``); they choose each vertex's joints

    Returns
    -------
    indices : (N, k') int32 virtual bone per slot
    weights : (N, k') float32; a B-Bone slot of weight ``w`` becomes joint ``index`` with
        ``w·(1 − blend)`` then joint ``index + 1`` with ``w·blend``; zero weights dropped, order
        kept, ``k' ≤ 2k`` the largest count left.

    Cost: one vectorised pass per B-Bone over the vertices it weights; no loop over vertices.
    """
    indices = np.asarray(indices)
    weights = np.asarray(weights, dtype=np.float32)
    if indices.ndim != 2 or indices.shape != weights.shape:
        raise ValueError(f"indices and weights must be (N, k) of one shape, got {indices.shape}, {weights.shape}")
    n, k = indices.shape
    points = np.asarray(points, dtype=np.float64)
    if points.shape != (n, 3):
        raise ValueError(f"points must have shape ({n}, 3), got {points.shape}")
    if k and (indices.min() < 0 or indices.max() >= rig.bone_count):
        raise ValueError(f"indices must be in 0..{rig.bone_count - 1}")
    idx = np.zeros((n, 2 * k), dtype=np.int32)
    w = np.zeros((n, 2 * k), dtype=np.float32)
    idx[:, 0::2] = rig.first[indices]
    idx[:, 1::2] = idx[:, 0::2]
    w[:, 0::2] = weights
    # The weighted slots of every B-Bone, grouped by bone (one sort, not a scan per bone).
    flat = np.flatnonzero((rig.segments[indices] > 1).ravel() & (weights.ravel() != 0))
    flat = flat[np.argsort(indices.ravel()[flat], kind="stable")]
    owners = indices.ravel()[flat]
    cuts = np.flatnonzero(np.diff(owners)) + 1
    for group in np.split(flat, cuts) if len(flat) else ():
        bone = int(indices.ravel()[group[0]])
        rows, slots = np.divmod(group, k)
        seg, blend = segment_index(rig, bone, points[rows])
        ws = weights[rows, slots]
        idx[rows, 2 * slots] = rig.first[bone] + seg
        idx[rows, 2 * slots + 1] = rig.first[bone] + seg + 1
        w[rows, 2 * slots] = ws * (np.float32(1.0) - blend)
        w[rows, 2 * slots + 1] = ws * blend
    # Drop the zero slots, keeping order: each kept slot moves to its rank among the kept ones.
    keep = w != 0
    rank = np.cumsum(keep, axis=1) - 1
    width = int(rank[:, -1].max()) + 1 if n and k else 0
    out_idx = np.zeros((n, width), dtype=np.int32)
    out_w = np.zeros((n, width), dtype=np.float32)
    src = np.flatnonzero(keep)
    dst = (src // (2 * k)) * width + rank.ravel()[src]
    out_idx.ravel()[dst] = idx.ravel()[src]
    out_w.ravel()[dst] = w.ravel()[src]
    return out_idx, out_w


def virtual_matrices(rig, deform, pose_joints):
    """The virtual bones' ``(deform, rest)`` (V, 4, 4) float64, in armature space.

    Parameters
    ----------
    rig : BBoneRig
    deform : (B, 4, 4), the real bones' ``chan = pose_bone.matrix · bone.matrix_local⁻¹``
    pose_joints : (V, 4, 4), bone-local posed joint of each virtual bone
        (``bbone_segment_matrix(j, rest=False)``; anything, e.g. identity, for plain bones)

    Returns
    -------
    deform : ``chan · L · P · R⁻¹ · L⁻¹`` per joint, ``chan`` for a plain bone
    rest : ``normalize_axes(L · R)`` per joint, ``L`` for a plain bone (DQS's ``basemat``)
    """
    deform = np.asarray(deform, dtype=np.float64)
    pose_joints = np.asarray(pose_joints, dtype=np.float64)
    v = rig.virtual_count
    if deform.shape != (rig.bone_count, 4, 4) or pose_joints.shape != (v, 4, 4):
        raise ValueError(f"deform must be ({rig.bone_count}, 4, 4) and pose_joints ({v}, 4, 4)")
    # chan · L · P · (L · R)⁻¹; for a plain bone P = identity and (L · R)⁻¹ = L⁻¹, giving chan.
    out = deform[rig.owner] @ rig.matrix_local[rig.owner] @ pose_joints @ rig.joint_inverse
    plain = rig.segments[rig.owner] == 1
    out[plain] = deform[rig.owner[plain]]  # exactly chan, as Blender uses it
    return out, rig.joint_rest.copy()
