# SPDX-License-Identifier: GPL-3.0-or-later
"""Bone deform matrices read from an armature, as Blender's Armature modifier uses them.

The modifier works in the armature object's space (``armature_deform.cc``):

- ``premat = armature.matrix_world⁻¹ · mesh.matrix_world`` takes a mesh-local point into
  armature space, ``postmat = premat⁻¹`` takes the result back;
- per deforming bone, ``chan = pose_bone.matrix · bone.matrix_local⁻¹`` (both in armature
  space) is the deform matrix, and ``bone.matrix_local`` is the ``basemat`` that Preserve
  Volume's scale branch (``mat4_to_dquat``) splits the scale against.

:func:`deform_matrices` returns those matrices either in armature space (what Blender uses,
``space="armature"``) or expressed in the mesh object's local space (``space="mesh"``):
``deform = postmat · chan · premat`` and ``rest = postmat · basemat``. The two give the same
skin exactly when ``premat`` is rigid (rotation and translation only), because LBS and DQS
both commute with a rigid change of frame. When the objects carry scale, only the armature
space reproduces Blender's DQS; :func:`target_to_armature` and :func:`is_rigid` let the
caller choose (``dqskin.blender.skinning`` does).

Nothing here skins: it only converts Blender data to ``(B, 4, 4)`` float64 arrays.
"""
from itertools import compress

import numpy as np

from ..core.dquat import affine_inverse
from ..errors import SkinningError

__all__ = (
    "deforming_bone_names",
    "non_finite_pose_bone",
    "target_to_armature",
    "is_rigid",
    "deform_matrices",
    "check_bones",
)


_error = SkinningError


def _matrices(collection, prop):
    """All matrices of a bpy collection property as (n, 4, 4) float64, row-major like mathutils."""
    n = len(collection)
    flat = np.empty(n * 16, dtype=np.float32)
    collection.foreach_get(prop, flat)
    # foreach_get yields column-major 4x4 blocks; transpose to mathutils' row-major.
    return flat.reshape(n, 4, 4).transpose(0, 2, 1).astype(np.float64)


def non_finite_pose_bone(armature_object, depsgraph=None):
    """The name of the first deforming bone whose evaluated pose matrix holds NaN or Inf, else None."""
    import bpy

    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    posed = armature_object.evaluated_get(depsgraph)
    if posed.pose is None:
        return None
    bones = armature_object.data.bones
    bad = ~np.isfinite(_matrices(posed.pose.bones, "matrix")).all(axis=(1, 2))
    bad &= np.array([bones[pb.name].use_deform for pb in posed.pose.bones], dtype=bool)  # (one-off, not per frame)
    return posed.pose.bones[int(np.argmax(bad))].name if bad.any() else None


def deforming_bone_names(armature_object):
    """Names of the bones with ``use_deform`` on, in the armature's bone order (tuple of str)."""
    bones = armature_object.data.bones
    flags = np.zeros(len(bones), dtype=bool)
    bones.foreach_get("use_deform", flags)
    return tuple(compress(bones.keys(), flags))  # names in one C call


def _world_matrix(obj, depsgraph):
    if depsgraph is not None:
        obj = obj.evaluated_get(depsgraph)
    return np.array(obj.matrix_world, dtype=np.float64)


def target_to_armature(armature_object, mesh_object, depsgraph=None):
    """``premat`` (4, 4) float64: mesh-local coordinates to armature-object coordinates."""
    arm_world = _world_matrix(armature_object, depsgraph)
    mesh_world = _world_matrix(mesh_object, depsgraph)
    for obj, world in ((mesh_object, mesh_world), (armature_object, arm_world)):
        if not np.isfinite(world).all() or abs(np.linalg.det(world[:3, :3])) < 1e-12:
            raise _error(
                f"{obj.name}: its object transform is singular (zero scale) or not finite; "
                "give it a non-zero scale"
            )
    return affine_inverse(arm_world) @ mesh_world


def is_rigid(matrix, tolerance=1e-6):
    """True when the (4, 4) affine ``matrix`` is a rotation plus translation."""
    m = np.asarray(matrix, dtype=np.float64)[:3, :3]
    return bool(np.abs(m.T @ m - np.eye(3)).max() <= tolerance and np.linalg.det(m) > 0)


def _check_bones(armature_object, bone_names, rest_take):
    """Refuse bone setups whose deformation the Armature modifier computes differently.

    ``rest_take``: the bones' indices in ``armature_object.data.bones``. One ``foreach_get``
    checks every bone; the loop below runs only for a bone that fails. B-Bones are accepted:
    ``dqskin.blender.bbone`` turns them into virtual bones over this module's ``chan``.
    """
    bones = armature_object.data.bones
    multiply = np.zeros(len(bones), dtype=bool)
    bones.foreach_get("use_envelope_multiply", multiply)
    if not multiply[rest_take].any():
        return
    for name in bone_names:
        if bones[name].use_envelope_multiply:
            raise _error(
                f"{armature_object.name}: bone '{name}' multiplies its vertex group by its "
                "envelope ('Envelope Multiply'); envelopes are not supported, turn it off"
            )


def check_bones(armature_object, bone_names):
    """SkinningError when one of ``bone_names`` has a setting dqskin does not reproduce (Envelope
    Multiply); for the panel's refusal line, without reading a pose."""
    index = {name: i for i, name in enumerate(armature_object.data.bones.keys())}
    take = np.fromiter((index[n] for n in bone_names if n in index), dtype=np.intp)
    _check_bones(armature_object, [n for n in bone_names if n in index], take)


def _bone_indices(armature_object, posed, bone_names, cache):
    """(pose_take, rest_take): the bones' indices among the pose channels and the bones.

    ``cache`` (a dict, or None) keeps them while the names of all channels and bones are
    the same (compared through two ``keys()`` calls, no dict rebuilt per frame).
    """
    pose_names = tuple(posed.pose.bones.keys())
    bone_list = tuple(armature_object.data.bones.keys())
    key = (bone_names, pose_names, bone_list)
    if cache is not None and cache.get("key") == key:
        return cache["takes"]
    bone_index = {name: i for i, name in enumerate(bone_list)}
    gone = [n for n in bone_names if n not in bone_index]
    if gone:
        raise _error(f"{armature_object.name}: bone '{gone[0]}' no longer exists; rebind the mesh")
    pose_index = {name: i for i, name in enumerate(pose_names)}
    missing = [n for n in bone_names if n not in pose_index]
    if missing:
        raise _error(
            f"{armature_object.name}: bone '{missing[0]}' has no pose channel yet; "
            "update the scene (leave Edit Mode) and try again"
        )
    takes = (
        np.fromiter((pose_index[n] for n in bone_names), dtype=np.intp, count=len(bone_names)),
        np.fromiter((bone_index[n] for n in bone_names), dtype=np.intp, count=len(bone_names)),
    )
    if cache is not None:
        cache["key"], cache["takes"] = key, takes
    return takes


def deform_matrices(armature_object, mesh_object, bone_names, depsgraph=None, space="mesh", premat=None,
                    cache=None):
    """Deform and rest matrices of ``bone_names``, as the Armature modifier applies them.

    Parameters
    ----------
    armature_object : bpy.types.Object
        The armature (the Armature modifier's object).
    mesh_object : bpy.types.Object
        The deformed mesh; its transform and the armature's give the space change.
    bone_names : sequence of str, length B
        Deforming bones, in the order of the bind's bone indices.
    depsgraph : bpy.types.Depsgraph, optional
        Read the evaluated pose and transforms from it (else the original objects,
        which Blender keeps in sync with the active depsgraph).
    space : {"mesh", "armature"}
        ``"armature"``: ``chan`` and ``bone.matrix_local`` as Blender uses them, for points
        already taken to armature space by :func:`target_to_armature`. ``"mesh"``: the same
        expressed in the mesh's local space. Mesh-space matrices reproduce the modifier's LBS
        always, and its DQS only when ``premat`` is rigid (:func:`is_rigid`); for scaled
        objects DQS must run in armature space (``dqskin.blender.skinning.Skinner`` does).
    premat : (4, 4) array, optional
        :func:`target_to_armature`'s result when the caller already has it.
    cache : dict, optional
        Keeps the bones' indices between calls (one dict per bind; see ``_bone_indices``).

    Returns
    -------
    deform : (B, 4, 4) float64
        Per bone, the matrix that maps a rest point to its posed position.
    rest : (B, 4, 4) float64
        Per bone, the rest matrix (``basemat``) needed by DQS's scale branch.

    Raises
    ------
    SkinningError
        A bone is missing, uses envelope multiply, or its matrix is not finite. B-Bones are
        read as plain bones here (their ``chan``); ``dqskin.blender.bbone`` adds the segments.
    """
    if space not in ("mesh", "armature"):
        raise ValueError(f"space must be 'mesh' or 'armature', not {space!r}")
    bone_names = tuple(bone_names)
    posed = armature_object.evaluated_get(depsgraph) if depsgraph is not None else armature_object
    if posed.pose is None:
        raise _error(f"{armature_object.name}: the armature has no pose; leave Edit Mode")
    pose_take, rest_take = _bone_indices(armature_object, posed, bone_names, cache)
    _check_bones(armature_object, bone_names, rest_take)

    pose_mats = _matrices(posed.pose.bones, "matrix")[pose_take]
    rest_mats = _matrices(armature_object.data.bones, "matrix_local")[rest_take]
    bad = ~np.isfinite(pose_mats).all(axis=(1, 2))
    if bad.any():
        name = bone_names[int(np.argmax(bad))]
        raise _error(
            f"{armature_object.name}: bone '{name}' has a non-finite pose matrix (NaN or Inf); "
            "fix its transform, constraints or drivers"
        )
    # chan = pose · rest⁻¹. A zero-scale pose matrix is fine here (no inverse of it is taken);
    # the rest matrix is invertible for any bone Blender can create.
    deform = pose_mats @ affine_inverse(rest_mats)
    rest = rest_mats
    if space == "mesh":
        if premat is None:
            premat = target_to_armature(armature_object, mesh_object, depsgraph)
        postmat = affine_inverse(premat)
        deform = postmat @ deform @ premat
        rest = postmat @ rest
    if not np.isfinite(deform).all():
        raise _error(
            f"{mesh_object.name}: the deform matrices of '{armature_object.name}' are not finite; "
            "check the armature's and the mesh's object transforms (zero scale?)"
        )
    return deform, rest
