# SPDX-License-Identifier: GPL-3.0-or-later
"""The mesh's Armature modifier as dqskin reads it: which armature, mask group and flags.

One lookup for the whole add-on. It refuses, with a :class:`SkinningError` saying what to do,
the set-ups whose deformation dqskin does not reproduce.
"""
from dataclasses import dataclass

from ..errors import SkinningError

__all__ = ("ModifierSettings", "modifier_settings", "armature_modifiers", "driving_armatures")


def armature_modifiers(mesh_object):
    """The mesh object's Armature modifiers, in stack order (no checks; a list)."""
    return [m for m in getattr(mesh_object, "modifiers", ()) if m.type == "ARMATURE"]


def driving_armatures(mesh_object):
    """The armature objects the mesh's Armature modifiers name (no checks; a list, may be empty).

    For "which meshes follow this armature" questions (the panel's active-armature lookup, the
    live preview's "did its armature move"), where a set-up :func:`modifier_settings` refuses must
    still be found, so that skinning it reports why.
    """
    return [m.object for m in armature_modifiers(mesh_object) if m.object is not None]


@dataclass(frozen=True)
class ModifierSettings:
    """What the mesh's Armature modifier tells us.

    modifier_name : str
    armature_object : bpy.types.Object (an armature)
    mask_group : str, vertex group limiting the modifier ("" for none)
    invert_mask : bool
    use_envelopes : bool
    """

    modifier_name: str
    armature_object: object
    mask_group: str
    invert_mask: bool
    use_envelopes: bool


def modifier_settings(mesh_object):
    """Read and check ``mesh_object``'s Armature modifier; SkinningError when unusable."""
    if mesh_object is None or getattr(mesh_object, "type", None) != "MESH":
        name = getattr(mesh_object, "name", repr(mesh_object))
        raise SkinningError(f"{name}: not a mesh object; select the skinned mesh")
    modifiers = list(mesh_object.modifiers)
    armature_mods = armature_modifiers(mesh_object)
    parent = mesh_object.parent
    if parent is not None and parent.type == "ARMATURE" and mesh_object.parent_type == "ARMATURE":
        # Blender adds a hidden ("virtual") Armature modifier for this parent type.
        raise SkinningError(
            f"{mesh_object.name}: deformed through the legacy 'Armature' parent type (a hidden "
            f"modifier); parent it as 'Object' and use an Armature modifier with '{parent.name}'"
        )
    if not armature_mods:
        raise SkinningError(
            f"{mesh_object.name}: no armature: the mesh has no Armature modifier; add one "
            "(or Parent > With Automatic Weights)"
        )
    if len(armature_mods) > 1:
        names = ", ".join(f"'{m.name}'" for m in armature_mods)
        raise SkinningError(
            f"{mesh_object.name}: has {len(armature_mods)} Armature modifiers ({names}); "
            "dqskin reproduces exactly one: apply or remove the others"
        )
    mod = armature_mods[0]
    arm = mod.object
    if arm is None or arm.type != "ARMATURE":
        raise SkinningError(
            f"{mesh_object.name}: no armature: its Armature modifier '{mod.name}' has no "
            "armature object; set its Object"
        )
    if mod.use_multi_modifier:
        raise SkinningError(
            f"{mesh_object.name}: Armature modifier '{mod.name}' uses 'Multi Modifier', "
            "which is not supported; turn it off"
        )
    if not mod.use_vertex_groups:
        raise SkinningError(
            f"{mesh_object.name}: Armature modifier '{mod.name}' does not use vertex groups; "
            "turn on its 'Vertex Groups' option"
        )
    before = [m for m in modifiers[: modifiers.index(mod)] if m.show_viewport]
    if before:
        names = ", ".join(f"'{m.name}'" for m in before)
        raise SkinningError(
            f"{mesh_object.name}: modifiers above the Armature modifier ({names}) change its "
            "input, which dqskin does not reproduce; move them below it or apply them"
        )
    return ModifierSettings(
        modifier_name=mod.name,
        armature_object=arm,
        mask_group=mod.vertex_group,
        invert_mask=mod.invert_vertex_group,
        use_envelopes=mod.use_bone_envelopes,
    )
