# SPDX-License-Identifier: GPL-3.0-or-later
"""B-Bone data read from Blender for ``dqskin.core.bbone``: rest data once per bind, joints per frame.

- :func:`read_rig` (once per bind): each bone's ``bbone_segments``, ``bbone_mapping_mode``,
  ``matrix_local``, ``length`` and, for a B-Bone, its ``S + 1`` rest joints
  (``PoseBone.bbone_segment_matrix(i, rest=True)``, bone-local) as a ``core.bbone.BBoneRig``.
- :func:`pose_joints` (per frame): the posed joints (``rest=False``) of every virtual bone,
  ``(V, 4, 4)``; one Python call per joint (Rigify's human: 52 B-Bones, about 400 calls),
  never per vertex.
- :func:`deform_matrices` (per frame): the virtual bones' ``(deform, rest)`` ``(V, 4, 4)``, in
  armature space or in the mesh's space, with the same conventions as
  ``dqskin.blender.armature.deform_matrices`` (which gives it the real bones' ``chan``).
- :class:`VirtualBones` (one per Skinner bind): the rig, re-read when its rest changes, and the
  bind's expansion over virtual bones, recomputed only when the modifier's input changes.

The joints are read from the evaluated armature (``depsgraph`` given) or from the original,
which Blender keeps in sync with the active depsgraph; both need an evaluated scene, else
Blender reports "out of date B-Bone segment data", raised here as a ``SkinningError``.
"""
import zlib

import numpy as np

from ..core import bbone as _core
from ..core.dquat import affine_inverse
from ..errors import SkinningError
from . import armature as _armature

__all__ = ("read_rig", "rest_joints", "rest_signature", "pose_joints", "has_bbones", "deform_matrices", "VirtualBones")


def _posed(armature_object, depsgraph):
    posed = armature_object.evaluated_get(depsgraph) if depsgraph is not None else armature_object
    if posed.pose is None:
        raise SkinningError(f"{armature_object.name}: the armature has no pose; leave Edit Mode")
    return posed


def _all_matrices(collection, prop):
    flat = np.empty(len(collection) * 16, dtype=np.float32)
    collection.foreach_get(prop, flat)
    return flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)


def _joint(armature_object, pose_bone, index, rest):
    try:
        return np.array(pose_bone.bbone_segment_matrix(index, rest=rest), dtype=np.float64)
    except (RuntimeError, ValueError) as exc:
        raise SkinningError(
            f"{armature_object.name}: cannot read B-Bone '{pose_bone.name}' joint {index} ({exc}); "
            "update the scene (leave Edit Mode) and try again"
        ) from None


def _take(names, wanted, armature_object, what):
    index = {name: i for i, name in enumerate(names)}
    missing = [n for n in wanted if n not in index]
    if missing:
        raise SkinningError(f"{armature_object.name}: bone '{missing[0]}' has no {what}; rebind the mesh")
    return np.fromiter((index[n] for n in wanted), dtype=np.intp, count=len(wanted))


def read_rig(armature_object, bone_names, depsgraph=None):
    """``core.bbone.BBoneRig`` of ``bone_names`` (the bind's bone order)."""
    bone_names = tuple(bone_names)
    bones = armature_object.data.bones
    take = _take(tuple(bones.keys()), bone_names, armature_object, "bone")
    segments = np.zeros(len(bones), dtype=np.int32)
    lengths = np.zeros(len(bones), dtype=np.float32)
    bones.foreach_get("bbone_segments", segments)
    bones.foreach_get("length", lengths)
    segments, lengths = segments[take], lengths[take]
    matrix_local = _all_matrices(bones, "matrix_local")[take]
    posed = _posed(armature_object, depsgraph)
    rest_joints, mapping = [], []
    for name, s in zip(bone_names, segments):
        if s <= 1:
            rest_joints.append(None)
            mapping.append(_core.STRAIGHT)
            continue
        pb = posed.pose.bones.get(name)
        if pb is None:
            raise SkinningError(f"{armature_object.name}: bone '{name}' has no pose channel yet; update the scene")
        rest_joints.append([_joint(armature_object, pb, i, True) for i in range(int(s) + 1)])
        mapping.append(getattr(bones[name], "bbone_mapping_mode", _core.STRAIGHT))
    try:
        return _core.make_rig(segments, matrix_local, lengths, rest_joints, mapping)
    except ValueError as exc:
        raise SkinningError(f"{armature_object.name}: cannot use its B-Bones: {exc}") from None


def rest_joints(armature_object, rig, bone_names, depsgraph=None):
    """(V, 4, 4) float64: each virtual bone's rest joint as Blender has it now (as ``rig.rest_joints``).

    Per frame, to see a rest change (Edit Mode B-Bone values, a handle's rest) without a rebind:
    one call per joint, like :func:`pose_joints`.
    """
    return _joints(armature_object, rig, bone_names, depsgraph, rest=True)


def pose_joints(armature_object, rig, bone_names, depsgraph=None):
    """(V, 4, 4) float64: each virtual bone's posed bone-local joint (identity for a plain bone)."""
    return _joints(armature_object, rig, bone_names, depsgraph, rest=False)


def _joints(armature_object, rig, bone_names, depsgraph, rest):
    posed = _posed(armature_object, depsgraph)
    out = np.tile(np.eye(4), (rig.virtual_count, 1, 1))
    pose_bones = posed.pose.bones
    for b in rig.bbones:
        pb = pose_bones.get(bone_names[b])
        if pb is None:
            raise SkinningError(f"{armature_object.name}: bone '{bone_names[b]}' no longer exists; rebind the mesh")
        s = int(rig.segments[b])
        if pb.bone.bbone_segments != s:
            raise SkinningError(
                f"{armature_object.name}: bone '{pb.name}' now has {pb.bone.bbone_segments} B-Bone segments "
                f"(bound with {s}); rebind the mesh"
            )
        first = int(rig.first[b])
        out[first:first + s + 1] = _bone_joints(armature_object, pb, s, rest)
    return out


def _bone_joints(armature_object, pose_bone, segments, rest):
    """(segments + 1, 4, 4) float64: ``pose_bone``'s B-Bone joints, one numpy conversion of the bone's list
    of Matrices (about 1.5 us a joint); a joint Blender cannot give is a SkinningError naming the bone."""
    joint = pose_bone.bbone_segment_matrix
    try:
        return np.array([joint(i, rest=rest) for i in range(segments + 1)], dtype=np.float64)
    except (RuntimeError, ValueError):
        for i in range(segments + 1):
            _joint(armature_object, pose_bone, i, rest)  # raises the SkinningError naming the bone
        raise


def rest_signature(armature_object, bone_names):
    """CRC-32 of what the virtual bones' rest matrices of ``bone_names`` are made of: their ``matrix_local``,
    ``length`` and B-Bone segments (``foreach_get``), and each B-Bone's rest joints (one call per joint, as
    :func:`rest_joints`). It changes with an Edit Mode move or roll, Apply Pose as Rest Pose, an Edit Mode
    B-Bone value or a handle's rest; equal when nothing of that changed. About 2 ms for Rigify's human
    (160 deforming bones, 52 B-Bones), against 65 ms for the virtual bones themselves."""
    bones = armature_object.data.bones
    take = _take(tuple(bones.keys()), tuple(bone_names), armature_object, "bone")
    segments = np.zeros(len(bones), dtype=np.int32)
    lengths = np.zeros(len(bones), dtype=np.float32)
    local = np.empty(len(bones) * 16, dtype=np.float32)
    bones.foreach_get("bbone_segments", segments)
    bones.foreach_get("length", lengths)
    bones.foreach_get("matrix_local", local)
    crc = zlib.crc32("\0".join(bone_names).encode())
    for part in (segments[take], lengths[take], local.reshape(-1, 16)[take]):
        crc = zlib.crc32(np.ascontiguousarray(part).tobytes(), crc)
    pose_bones = _posed(armature_object, None).pose.bones
    for i in take[segments[take] > 1]:
        pb = pose_bones.get(bones[int(i)].name)
        if pb is None:
            raise SkinningError(f"{armature_object.name}: bone '{bones[int(i)].name}' has no pose channel yet; "
                                "update the scene")
        joints = _bone_joints(armature_object, pb, int(segments[i]), rest=True).astype(np.float32)
        crc = zlib.crc32(joints.tobytes(), crc)
    return crc


def has_bbones(armature_object, bone_names):
    """True when one of ``bone_names`` is a B-Bone (``bbone_segments > 1``): two ``foreach_get`` calls."""
    bones = armature_object.data.bones
    segments = np.zeros(len(bones), dtype=np.int32)
    bones.foreach_get("bbone_segments", segments)
    take = _take(tuple(bones.keys()), tuple(bone_names), armature_object, "bone")
    return bool((segments[take] > 1).any())


def deform_matrices(armature_object, mesh_object, bone_names, rig, depsgraph=None, space="mesh", premat=None,
                    cache=None):
    """The virtual bones' ``(deform, rest)`` (V, 4, 4) float64 for the current pose.

    ``space``, ``premat`` and ``cache`` as in ``dqskin.blender.armature.deform_matrices``, which
    gives the real bones' ``chan`` (and its checks: missing bones, Envelope Multiply, non-finite
    matrices). ``"armature"`` is what Blender uses; ``"mesh"`` is ``deform' = premat⁻¹ · deform ·
    premat``, ``rest' = premat⁻¹ · rest`` (equal results when ``premat`` is rigid).
    """
    if space not in ("mesh", "armature"):
        raise ValueError(f"space must be 'mesh' or 'armature', not {space!r}")
    bone_names = tuple(bone_names)
    chan, _ = _armature.deform_matrices(armature_object, mesh_object, bone_names, depsgraph, "armature",
                                        cache=cache)
    joints = pose_joints(armature_object, rig, bone_names, depsgraph)
    if not np.isfinite(joints).all():
        raise SkinningError(f"{armature_object.name}: a B-Bone joint matrix is not finite; check its B-Bone values")
    deform, rest = _core.virtual_matrices(rig, chan, joints)
    if space == "mesh":
        if premat is None:
            premat = _armature.target_to_armature(armature_object, mesh_object, depsgraph)
        postmat = affine_inverse(premat)
        deform = postmat @ deform @ premat
        rest = postmat @ rest
    return deform, rest


class VirtualBones:
    """A bind's bones as virtual bones, kept as Blender has them (one per :class:`Skinner` bind).

    ``rig`` (``core.bbone.BBoneRig``) is read at the bind and again when a bone's rest or a rest
    joint changed (compared per frame: :func:`rest_joints`, about 1 ms for Rigify's 52 B-Bones).
    :meth:`expand` gives the bind over virtual bones for armature-space rest points; it is
    recomputed only when its key changes (the rig, ``premat`` and a CRC-32 of the mesh-local
    rest positions, which carry the shape keys): Blender picks each vertex's joints from the
    modifier's current input, so a moved object or a shape-key change moves vertices between
    segments. A re-expansion costs about 0.3 s at 48k vertices x 4 with 52 B-Bones.
    """

    def __init__(self, armature_object, bone_names, depsgraph=None):
        self.bone_names = tuple(bone_names)
        self.rig = read_rig(armature_object, self.bone_names, depsgraph)
        self._key = None
        self._expanded = None

    def refresh_rig(self, armature_object, depsgraph=None):
        """Re-read the rig when its rest changed; True when it did."""
        rig = self.rig
        bones = armature_object.data.bones
        take = _take(tuple(bones.keys()), self.bone_names, armature_object, "bone")
        local = _all_matrices(bones, "matrix_local")[take]
        # foreach_get reads float32: compare at that precision.
        same = np.array_equal(local.astype(np.float32), rig.matrix_local.astype(np.float32))
        if same:
            joints = rest_joints(armature_object, rig, self.bone_names, depsgraph)
            same = np.array_equal(joints, rig.rest_joints)
        if same:
            return False
        self.rig = read_rig(armature_object, self.bone_names, depsgraph)
        self._key = None
        return True

    def expand(self, indices, weights, rest, premat):
        """``(indices, weights, changed)`` over virtual bones for mesh-local ``rest`` (N, 3)
        float32 under ``premat`` (4, 4); ``changed`` is False when the cached expansion still holds."""
        rest = np.ascontiguousarray(rest, dtype=np.float32)
        key = (id(self.rig), np.asarray(premat, dtype=np.float64).tobytes(), zlib.crc32(rest.tobytes()),
               id(indices), id(weights))
        if key == self._key:
            return self._expanded + (False,)
        m = np.asarray(premat, dtype=np.float64)
        points = rest.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        try:
            self._expanded = _core.expand_bind(self.rig, indices, weights, points)
        except ValueError as exc:
            raise SkinningError(f"cannot split the weights over B-Bone segments: {exc}") from None
        self._key = key
        return self._expanded + (True,)
