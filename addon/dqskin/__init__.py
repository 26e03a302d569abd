# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin: dual-quaternion skinning for Blender, with motors of 3D projective geometric algebra.

Layers (a folder tells whether a line may touch Blender):

- ``dqskin.core``    numpy only: motors, skinning, interpolation, metrics. No bpy, no mathutils.
- ``dqskin.blender`` the thin bridge between Blender data and arrays (imports bpy).
- ``dqskin.ui``      operators, panels, properties (imports bpy), calling the bridge.

This file imports bpy only inside ``register()``/``unregister()`` and the lazy API
functions, so ``import dqskin.core.motor`` works in a plain Python with numpy alone.
"""

bl_info = {
    "name": "DQ Skin",
    "author": "dqskin developers",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "3D View > Sidebar > DQ Skin",
    "description": "Dual-quaternion skinning: see, measure and fix the candy-wrapper artefact",
    "category": "Rigging",
    "doc_url": "",
}

__version__ = "0.1.0"


def skin(mesh_object, method="dqs", depsgraph=None, blend_group=None, weight_check="auto"):
    """Vertex positions (N, 3) float32 of ``mesh_object`` skinned by its armature's pose.

    ``method`` is ``"dqs"``, ``"lbs"``, ``"blend"`` or ``"cor"``. For ``"blend"``, ``blend_group``
    names the vertex group holding the per-vertex DQS factor (default: the object's DQ Skin
    setting). ``"cor"`` is Centers of Rotation (Le & Hodgins 2016): no DQS bulge, no LBS collapse;
    its per-vertex rest centres are computed on the first call (seconds on a character) and kept
    with the .blend as the mesh's point attribute ``dqskin_cor_center``, then reused until the
    weights or the rest mesh change (``dqskin.blender.cor``).
    Positions are in the mesh object's local space, as Blender's Armature modifier writes them.
    Every weight edit the depsgraph reports (any edit in Object, Edit or Weight Paint mode, by a
    script or an operator) is seen by the next call, at no cost per frame otherwise; see
    ``dqskin.blender.freshness`` for ``weight_check`` ("auto", "always", "never").
    Raises ``dqskin.errors.SkinningError`` (a ``DqskinError``, a ValueError) with a message naming
    the object and what to do when the mesh cannot be skinned.
    """
    from .blender.skinning import skin as _skin

    return _skin(mesh_object, method=method, depsgraph=depsgraph, blend_group=blend_group,
                 weight_check=weight_check)


def skin_normals(mesh_object, method="dqs", depsgraph=None, blend_group=None, weight_check="auto"):
    """Unit vertex normals (N, 3) float32 matching :func:`skin`."""
    from .blender.skinning import skin_normals as _skin_normals

    return _skin_normals(mesh_object, method=method, depsgraph=depsgraph, blend_group=blend_group,
                         weight_check=weight_check)


def register():
    from . import ui

    ui.register()


def unregister():
    from . import ui

    ui.unregister()
