# SPDX-License-Identifier: GPL-3.0-or-later
"""The mesh's Armature modifiers as dqskin reads them: which armature, mask groups and flags.

One lookup for the whole add-on. It refuses, with a :class:`SkinningError` naming the modifier
and what to do, the set-ups whose deformation dqskin does not reproduce (:func:`refusal` returns
that message without raising, for the panel).

Several Armature modifiers (the stack)
--------------------------------------
Blender runs the modifiers in order. A plain Armature modifier deforms the coordinates it
receives. One with **Multi Modifier** on, directly after another Armature modifier (only Armature
modifiers with Multi Modifier in between, shown or not: ``MOD_previous_vcos_store``), deforms the
*input of the first modifier of that run* instead, and its mask group blends its result with the
coordinates it receives: ``out = lerp(own, received, p)``, ``p = 1 − mask`` (``mask`` with Invert),
``p = 0`` without a mask group (``armature_deform.cc``). A plain modifier's mask scales its
displacement: ``out = co + mask·(own − co)``.

dqskin reproduces a stack of Armature modifiers that all deform the mesh's rest input with one
armature: the first modifier plain, every later one with Multi Modifier on, in one run. For such a
stack every modifier skins the same points with the same bones and weights (the mesh's vertex
groups); only their kernels (Preserve Volume) and masks differ, so ``out`` is a per-vertex affine
combination of the rest position and of at most two skins (LBS and DQS). ``method="modifier"``
evaluates it as set; any other method puts its own skin in place of every modifier's and keeps the
masks' combination: for the blend stack (a plain modifier, then one with Preserve Volume and Multi
Modifier over a group) that is exactly the method's skin.

Which modifiers count: those shown in the viewport or in renders (the live preview turns the
viewport toggle off while it runs, so that toggle alone cannot say); when none is, all of them (a
single Armature modifier always counts, as before stacks were read). Refused, naming the modifier:
modifiers shown above or between the Armature modifiers (they change the input), a later modifier
without Multi Modifier (it deforms the first one's output again) or whose run is broken by another
modifier, Armature modifiers naming different armatures, and per modifier: no armature object,
Vertex Groups off, the legacy Armature parent (a hidden modifier).
"""
from dataclasses import dataclass

from ..errors import SkinningError

__all__ = ("ModifierSettings", "modifier_settings", "modifier_stack", "refusal", "above_refusal", "armature_modifiers",
           "driving_armatures")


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
    """What one Armature modifier of the stack tells us.

    modifier_name : str
    armature_object : bpy.types.Object (an armature; the same for every modifier of a stack)
    mask_group : str, vertex group limiting the modifier ("" for none)
    invert_mask : bool
    use_envelopes : bool
    preserve_volume : bool, Preserve Volume (the kernel of ``method="modifier"``)
    multi : bool, deforms the stack's input and blends with what it receives (Multi Modifier in
        effect: False for the first modifier of a stack)
    stack : tuple of ModifierSettings, every counted Armature modifier in order (this one first
        when it is the stack's first; empty on the later ones)
    """

    modifier_name: str
    armature_object: object
    mask_group: str
    invert_mask: bool
    use_envelopes: bool
    preserve_volume: bool = False
    multi: bool = False
    stack: tuple = ()


def _counted(mesh_object, armature_mods):
    shown = [m for m in armature_mods if m.show_viewport or m.show_render]
    return shown or list(armature_mods)


def _check_mesh(mesh_object):
    if mesh_object is None or getattr(mesh_object, "type", None) != "MESH":
        name = getattr(mesh_object, "name", repr(mesh_object))
        raise SkinningError(f"{name}: not a mesh object; select the skinned mesh")
    parent = mesh_object.parent
    if parent is not None and parent.type == "ARMATURE" and mesh_object.parent_type == "ARMATURE":
        # Blender adds a hidden ("virtual") Armature modifier for this parent type.
        raise SkinningError(
            f"{mesh_object.name}: deformed through the legacy 'Armature' parent type (a hidden "
            f"modifier); parent it as 'Object' and use an Armature modifier with '{parent.name}'"
        )


def _check_one(mesh_object, mod):
    arm = mod.object
    if arm is None or arm.type != "ARMATURE":
        raise SkinningError(
            f"{mesh_object.name}: no armature: its Armature modifier '{mod.name}' has no "
            "armature object; set its Object"
        )
    if not mod.use_vertex_groups:
        raise SkinningError(
            f"{mesh_object.name}: Armature modifier '{mod.name}' does not use vertex groups; "
            "turn on its 'Vertex Groups' option"
        )


def _in_one_run(modifiers, before, mod):
    """True when Blender hands ``mod`` the input of ``before``'s run: only Armature modifiers
    with Multi Modifier between them (``MOD_previous_vcos_store`` walks the raw list)."""
    i, j = modifiers.index(before), modifiers.index(mod)
    return all(m.type == "ARMATURE" and m.use_multi_modifier for m in modifiers[i + 1:j + 1])


def above_refusal(mesh_object, first, ignore=()):
    """Why the modifiers shown above the Armature modifier ``first`` (other than those named in
    ``ignore``) cannot stay there (they change its input), or None."""
    modifiers = list(mesh_object.modifiers)
    before = [m for m in modifiers[: modifiers.index(first)] if m.show_viewport and m.name not in ignore]
    if not before:
        return None
    names = ", ".join(f"'{m.name}'" for m in before)
    return (f"{mesh_object.name}: modifiers above the Armature modifier ({names}) change its "
            "input, which dqskin does not reproduce; move them below it or apply them")


def modifier_stack(mesh_object):
    """Read and check ``mesh_object``'s Armature modifiers: a tuple of :class:`ModifierSettings`
    in stack order (see the module docstring); SkinningError naming the modifier when unusable."""
    _check_mesh(mesh_object)
    modifiers = list(mesh_object.modifiers)
    armature_mods = armature_modifiers(mesh_object)
    if not armature_mods:
        raise SkinningError(
            f"{mesh_object.name}: no armature: the mesh has no Armature modifier; add one "
            "(or Parent > With Automatic Weights)"
        )
    counted = _counted(mesh_object, armature_mods)
    for mod in counted:
        _check_one(mesh_object, mod)
    first, last = counted[0], counted[-1]
    above = above_refusal(mesh_object, first)
    if above:
        raise SkinningError(above)
    between = [m for m in modifiers[modifiers.index(first):modifiers.index(last)]
               if m.type != "ARMATURE" and (m.show_viewport or m.show_render)]
    if between:
        names = ", ".join(f"'{m.name}'" for m in between)
        raise SkinningError(
            f"{mesh_object.name}: modifiers between the Armature modifiers ({names}) change the input of "
            f"'{last.name}', which dqskin does not reproduce; move them below '{last.name}' or apply them"
        )
    arm = first.object
    for mod in counted[1:]:
        if mod.object != arm:
            raise SkinningError(
                f"{mesh_object.name}: Armature modifiers '{first.name}' and '{mod.name}' use different "
                f"armatures ('{arm.name}', '{mod.object.name}'); dqskin skins a mesh with one armature: "
                "apply one of them or give both the same Object"
            )
        if not mod.use_multi_modifier:
            raise SkinningError(
                f"{mesh_object.name}: Armature modifier '{mod.name}' deforms the result of '{first.name}' "
                "a second time (its Multi Modifier is off), which dqskin does not reproduce; turn on its "
                "Multi Modifier or remove one of them"
            )
        if not _in_one_run(modifiers, first, mod):
            raise SkinningError(
                f"{mesh_object.name}: Armature modifier '{mod.name}' uses Multi Modifier, but a modifier "
                f"between it and '{first.name}' breaks the run, so Blender deforms '{first.name}''s result "
                "again; move the two together"
            )
    settings = [ModifierSettings(
        modifier_name=mod.name,
        armature_object=arm,
        mask_group=mod.vertex_group,
        invert_mask=mod.invert_vertex_group,
        use_envelopes=mod.use_bone_envelopes,
        preserve_volume=mod.use_deform_preserve_volume,
        multi=index > 0,
    ) for index, mod in enumerate(counted)]
    head = ModifierSettings(**{**settings[0].__dict__, "stack": ()})
    stack = (head,) + tuple(settings[1:])
    return (ModifierSettings(**{**head.__dict__, "stack": stack}),) + stack[1:]


def modifier_settings(mesh_object):
    """The first Armature modifier of ``mesh_object``'s checked stack (:func:`modifier_stack`); its
    ``stack`` field holds all of them. SkinningError when dqskin does not reproduce the stack."""
    return modifier_stack(mesh_object)[0]


def refusal(mesh_object):
    """Why dqskin refuses ``mesh_object``'s modifier set-up (the SkinningError's message), or None.

    Never raises (for the panel, on every redraw). Only the stack's checks: weights, envelopes
    and B-Bone data are checked when skinning.
    """
    try:
        modifier_stack(mesh_object)
    except SkinningError as exc:
        return str(exc)
    except (ReferenceError, AttributeError, TypeError, ValueError) as exc:  # a removed object
        return f"{getattr(mesh_object, 'name', '?')}: cannot read its modifiers ({exc})"
    return None


def move_modifier(obj, modifier, index):
    """Put ``modifier`` of ``obj`` at position ``index`` of its stack: ``ObjectModifiers.move`` (Blender 4.0
    and later), else the operator Blender 3.x has for it."""
    current = list(obj.modifiers).index(modifier)
    if current == index:
        return
    if hasattr(obj.modifiers, "move"):
        obj.modifiers.move(current, index)
        return
    import bpy

    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.modifier_move_to_index(modifier=modifier.name, index=index)
