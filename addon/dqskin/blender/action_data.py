# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender's action data model, across 4.2-5.0: slots, channelbags, F-curves by bone and channel.

Blender 4.4 and newer store F-curves in channelbags of slotted, layered actions (``Action.fcurves``
is gone in 5.0); 4.2 and 4.3 have ``Action.fcurves``. These functions find, create and write
F-curves either way, branching on what exists; ``dqskin.blender.actions`` reads keyed poses and
writes baked actions through them. No interpolation here.
"""
import re

import numpy as np

import bpy

__all__ = [
    "rotation_property",
    "action_slot",
    "action_fcurves",
    "bone_channels",
    "assign_action",
    "fcurve_points",
    "new_fcurve",
    "write_fcurve",
    "target_fcurves",
    "bone_path",
]

# The transform properties of a pose bone and their channel counts.
_CHANNEL_COUNT = {"location": 3, "rotation_quaternion": 4, "rotation_euler": 3, "rotation_axis_angle": 4, "scale": 3}
_BONE_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)$')
_UNESCAPE = re.compile(r"\\(.)")


def rotation_property(rotation_mode):
    """The pose-bone property that holds the rotation in ``rotation_mode``."""
    if rotation_mode == "QUATERNION":
        return "rotation_quaternion"
    if rotation_mode == "AXIS_ANGLE":
        return "rotation_axis_angle"
    return "rotation_euler"


def bone_path(bone_name, prop):
    return 'pose.bones["{:s}"].{:s}'.format(bpy.utils.escape_identifier(bone_name), prop)


# --------------------------------------------------------------------------------------------
# finding the F-curves (slotted actions of 4.4+ and the older Action.fcurves)
# --------------------------------------------------------------------------------------------
def action_slot(armature_object, action):
    """The slot of ``action`` that animates ``armature_object``; None for pre-4.4 actions.

    Prefers the slot assigned to the object, then the slot with the object's identifier
    (``"OB" + name``, or the object's last used identifier), then the first object slot.
    """
    slots = getattr(action, "slots", None)
    if slots is None:
        return None
    adt = armature_object.animation_data
    if adt is not None and adt.action == action and getattr(adt, "action_slot", None) is not None:
        return adt.action_slot
    wanted = {"OB" + armature_object.name}
    if adt is not None and getattr(adt, "last_slot_identifier", ""):
        wanted.add(adt.last_slot_identifier)
    for slot in slots:
        if slot.identifier in wanted:
            return slot
    for slot in slots:
        if slot.target_id_type in {"OBJECT", "UNSPECIFIED"}:
            return slot
    return None


def _channelbag(action, slot, ensure=False):
    """The channelbag of ``slot`` in ``action`` (first layer and strip that have one)."""
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                return bag
    if not ensure:
        return None
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
    return strip.channelbag(slot, ensure=True)


def action_fcurves(action, slot=None):
    """The F-curve collection of ``action`` for ``slot`` (empty tuple when there is none).

    Layered actions (Blender 4.4+): the channelbag of ``slot``. Older actions: ``action.fcurves``.
    """
    if getattr(action, "layers", None) is not None and slot is not None:
        bag = _channelbag(action, slot)
        if bag is not None:
            return bag.fcurves
        if not hasattr(action, "fcurves"):
            return ()
    return getattr(action, "fcurves", ())


def bone_channels(fcurves):
    """``{bone name: {property: {array index: FCurve}}}`` for the transform F-curves of pose bones."""
    out = {}
    for fcurve in fcurves:
        match = _BONE_PATH.match(fcurve.data_path)
        if match is None or match.group(2) not in _CHANNEL_COUNT:
            continue
        name = _UNESCAPE.sub(r"\1", match.group(1))
        out.setdefault(name, {}).setdefault(match.group(2), {})[fcurve.array_index] = fcurve
    return out


def new_fcurve(fcurves, channelbag, data_path, index, group):
    """A new F-curve in group ``group``, in a channelbag (4.4+) or in ``Action.fcurves`` (4.2, 4.3)."""
    if channelbag is None:
        return fcurves.new(data_path, index=index, action_group=group)
    try:
        return fcurves.new(data_path, index=index, group_name=group)  # 5.0
    except TypeError:
        pass
    fcurve = fcurves.new(data_path, index=index)  # 4.4 and 4.5 have no group_name here
    try:
        fcurve.group = channelbag.groups.get(group) or channelbag.groups.new(group)
    except (AttributeError, TypeError, RuntimeError):
        pass  # grouping only sorts the channel list; the animation is the same without it
    return fcurve


def write_fcurve(fcurves, channelbag, data_path, index, group, frames, values):
    fcurve = new_fcurve(fcurves, channelbag, data_path, index, group)
    points = fcurve.keyframe_points
    points.add(len(frames))
    points.foreach_set("co", np.column_stack([frames, values]).astype(np.float32).ravel())
    linear = points[0].bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    points.foreach_set("interpolation", [linear] * len(frames))
    fcurve.update()
    return fcurve


def target_fcurves(new_action, armature_object, source_slot):
    """The channelbag of ``new_action`` for the armature (4.4+) or the action itself, and the slot."""
    if getattr(new_action, "layers", None) is None:
        return new_action, None
    slot = None
    if source_slot is not None:
        slot = next((s for s in new_action.slots if s.identifier == source_slot.identifier), None)
    if slot is None:
        slot = new_action.slots.new(id_type="OBJECT", name=armature_object.name)
    return _channelbag(new_action, slot, ensure=True), slot


def in_tweak_mode(armature_object):
    """Whether the armature's NLA is in tweak mode: its active action is then the tweaked strip's, read-only."""
    adt = armature_object.animation_data
    return adt is not None and bool(getattr(adt, "use_tweak_mode", False))


def assign_action(armature_object, action):
    """Make ``action`` the armature's active action (with its slot for the object in 4.4+). The action it
    replaces, when nothing else uses it, gets a fake user, so that saving the file keeps it (Blender drops
    an action without users). Returns that action, or None. Not in NLA tweak mode (:func:`in_tweak_mode`)."""
    adt = armature_object.animation_data or armature_object.animation_data_create()
    previous = adt.action
    previous_slot = getattr(adt, "action_slot", None)
    identifier = previous_slot.identifier if previous_slot is not None else "OB" + armature_object.name
    adt.action = action
    kept = None
    if previous is not None and previous is not action and previous.users == 0:
        previous.use_fake_user = True
        kept = previous
    if getattr(action, "slots", None) is not None:
        slot = next((s for s in action.slots if s.identifier == identifier), None)
        if slot is None:
            slot = action_slot(armature_object, action)
        if slot is not None:
            adt.action_slot = slot
    return kept


def fcurve_points(action, slot=None):
    """``{(slot identifier, data_path, index): (co (P, 2), handle_left (P, 2), handle_right (P, 2), interpolation)}``.

    A snapshot of every F-curve point of ``action`` (for ``slot``; all slots when None), used
    to prove that an action was not modified.
    """
    if getattr(action, "layers", None) is not None:
        bags = [bag for layer in action.layers for strip in layer.strips for bag in strip.channelbags
                if slot is None or bag.slot == slot]
        collections = [(bag.slot.identifier, bag.fcurves) for bag in bags]
    else:
        collections = [("", action.fcurves)]
    out = {}
    for identifier, fcurves in collections:
        for fc in fcurves:
            n = len(fc.keyframe_points)
            arrays = []
            for attr in ("co", "handle_left", "handle_right"):
                buf = np.empty(2 * n, dtype=np.float32)
                fc.keyframe_points.foreach_get(attr, buf)
                arrays.append(buf.reshape(n, 2))
            interpolations = tuple(p.interpolation for p in fc.keyframe_points)
            out[(identifier, fc.data_path, fc.array_index)] = (*arrays, interpolations)
    return out
