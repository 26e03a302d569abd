# SPDX-License-Identifier: GPL-3.0-or-later
"""Read keyed bone poses from actions, and write screw-interpolated (baked) actions.

The passes of a bake (:func:`bake_action`)::

    read_bone_keys      F-curves -> per-bone key frames, local motors (K, 8), scales (K, 3)
    interpolate_bones   dqskin.core.interpolation, grouped by shared key frames -> (F, 8), (F, 3)
    write_baked_action  a copy of the action with the bones' transform F-curves replaced

Space. Everything happens in each pose bone's *basis* space (the ``location``, rotation and
``scale`` channels; ``matrix_basis = T(location) · R(rotation) · S(scale)``), which is relative
to the bone's rest pose inside its parent. Interpolating there keeps hierarchies intact: a
child follows its parent however the parent is interpolated. The rigid part ``T · R`` is a
motor (rotate, then translate); scale is interpolated separately (see
:mod:`dqskin.core.interpolation`).

Keys. A bone's keys are the union of the key frames of its location, scale and the rotation
channels of its current rotation mode (the channels of other rotation modes do not move the
bone and are ignored). At each key frame every channel is evaluated with Blender's own
F-curve evaluation (``FCurve.evaluate``, so F-curve modifiers count); a channel without an
F-curve holds the pose bone's current value. A bone that keys location at frames 1 and 11 but
rotation also at 6 therefore gets a key at 6 whose location is Blender's value there.

Actions. Blender 4.4 and newer store F-curves in channelbags of slotted, layered actions
(``Action.fcurves`` is gone in 5.0); 4.2 and 4.3 have ``Action.fcurves``. Both are read and
written, branching on what exists (``dqskin.blender.action_data``, re-exported here). The
action's own F-curves are used, not the NLA stack, and
constraints are not baked: the result contains the interpolated *channels*, and constraints
keep acting on top of them exactly as they did on the original keys.

The original action is never modified: a bake copies it (``Action.copy()``, keeping slots,
layers, other bones' and other channels' animation) and replaces only the transform F-curves
of the baked bones in the copy.
"""
import math
from dataclasses import dataclass, field

import numpy as np

import bpy
import mathutils

from ..core import interpolation, motor
from ..errors import ActionError
from .action_data import (
    action_fcurves,
    action_slot,
    assign_action,
    bone_channels,
    bone_path,
    fcurve_points,
    in_tweak_mode,
    rotation_property,
    target_fcurves,
    write_fcurve,
)

__all__ = [
    "ActionError",
    "BoneKeys",
    "action_slot",
    "action_fcurves",
    "bone_channels",
    "rotation_property",
    "keyed_bone_names",
    "read_bone_keys",
    "interpolate_bones",
    "pose_at_factor",
    "BoneSelection",
    "sort_bones",
    "PoseReport",
    "slerp_pose",
    "bone_list_text",
    "rotation_channels",
    "set_pose_channels",
    "write_baked_action",
    "bake_frames",
    "bake_action",
    "assign_action",
    "in_tweak_mode",
    "fcurve_points",
]

def _keyed_properties(pose_bone):
    return ("location", rotation_property(pose_bone.rotation_mode), "scale")


def _key_frames(channels, pose_bone):
    frames = set()
    for prop in _keyed_properties(pose_bone):
        for fcurve in channels.get(prop, {}).values():
            frames.update(point.co[0] for point in fcurve.keyframe_points)
    return np.array(sorted(frames), dtype=np.float64)


def keyed_bone_names(armature_object, action, bone_names=None, slot=None):
    """Names (of ``bone_names``, default all pose bones) that have keyed transform channels."""
    slot = action_slot(armature_object, action) if slot is None else slot
    channels = bone_channels(action_fcurves(action, slot))
    names = [pb.name for pb in armature_object.pose.bones] if bone_names is None else list(bone_names)
    pose = armature_object.pose.bones
    return [n for n in names if n in pose and len(_key_frames(channels.get(n, {}), pose[n]))]


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------
@dataclass
class BoneKeys:
    """The keyed basis poses of one pose bone.

    ``frames`` (K,) increasing; ``motors`` (K, 8) the rigid part of ``matrix_basis`` (rotate,
    then translate by ``location``); ``scales`` (K, 3); ``rotations`` (K, 3 or 4) the raw
    rotation channel values of ``rotation_mode`` at the keys (Euler angles, (w, x, y, z) or
    (angle, x, y, z)), used to continue the user's Euler and axis-angle ranges when writing.
    """

    name: str
    rotation_mode: str
    frames: np.ndarray
    motors: np.ndarray
    scales: np.ndarray
    rotations: np.ndarray = field(repr=False)


def _quaternion(rotation_mode, values):
    """mathutils.Quaternion of raw rotation channel values, as Blender turns them into a matrix."""
    if rotation_mode == "QUATERNION":
        q = mathutils.Quaternion(values)
        return q.normalized() if q.magnitude > 1e-12 else mathutils.Quaternion()
    if rotation_mode == "AXIS_ANGLE":
        # (cos θ/2, sin θ/2 n) in float64. Not mathutils.Quaternion(axis, angle): it wraps θ into
        # [−π, π], which turns a keyed +180° into −180° and would reverse a half turn.
        angle, axis = float(values[0]), np.asarray(values[1:], dtype=np.float64)
        length = np.linalg.norm(axis)
        if length < 1e-12:
            return mathutils.Quaternion()
        return mathutils.Quaternion((math.cos(0.5 * angle), *(math.sin(0.5 * angle) * axis / length)))
    return mathutils.Euler(values, rotation_mode).to_quaternion()


def _evaluate(channels, pose_bone, prop, frames):
    """Channel values (K, n) of ``prop`` at ``frames``: F-curves where keyed, else the current value."""
    current = np.array(getattr(pose_bone, prop), dtype=np.float64)
    out = np.tile(current, (len(frames), 1))
    for index, fcurve in channels.get(prop, {}).items():
        if index < out.shape[1]:
            out[:, index] = [fcurve.evaluate(f) for f in frames]
    return out


def read_bone_keys(armature_object, action, bone_names=None, slot=None):
    """``{name: BoneKeys}`` for the bones of ``bone_names`` (default all) with keyed transform channels.

    Bones without keyed location/rotation/scale channels are left out (compare the names to
    find them). Raises ActionError when ``armature_object`` is not an armature.
    """
    if armature_object is None or armature_object.type != "ARMATURE":
        name = "<none>" if armature_object is None else armature_object.name
        raise ActionError(f"{name}: not an armature; select an armature object")
    slot = action_slot(armature_object, action) if slot is None else slot
    channels = bone_channels(action_fcurves(action, slot))
    pose = armature_object.pose.bones
    names = [pb.name for pb in pose] if bone_names is None else list(bone_names)
    out = {}
    for name in names:
        pose_bone = pose.get(name)
        if pose_bone is None:
            raise ActionError(f"{armature_object.name}: has no bone named {name!r}")
        bone_channels_ = channels.get(name, {})
        frames = _key_frames(bone_channels_, pose_bone)
        if not len(frames):
            continue
        mode = pose_bone.rotation_mode
        location = _evaluate(bone_channels_, pose_bone, "location", frames)
        rotations = _evaluate(bone_channels_, pose_bone, rotation_property(mode), frames)
        scales = _evaluate(bone_channels_, pose_bone, "scale", frames)
        quats = np.array([tuple(_quaternion(mode, r)) for r in rotations])
        out[name] = BoneKeys(name, mode, frames, motor.from_quat_translation(quats, location), scales, rotations)
    return out


@dataclass
class BoneSelection:
    """Bones of a selection sorted by what the pose tools can do with them (:func:`sort_bones`).

    ``keys`` ``{name: BoneKeys}`` of the bones with keyed transform channels (selection order);
    ``unkeyed`` the names without; ``single`` the keyed names with one key only; ``constrained``
    the keyed names whose pose bone has constraints (which act on top of interpolated channels).
    """

    keys: dict
    unkeyed: list
    single: list
    constrained: list


def sort_bones(armature_object, action, names):
    """Read the keys of the bones ``names`` once and sort them into a :class:`BoneSelection`."""
    names = list(names)
    keys = read_bone_keys(armature_object, action, names)
    pose = armature_object.pose.bones
    return BoneSelection(
        keys=keys,
        unkeyed=[n for n in names if n not in keys],
        single=[n for n, k in keys.items() if len(k.frames) < 2],
        constrained=[n for n in keys if len(pose[n].constraints)],
    )


def bone_list_text(names, limit=4):
    """'A', 'A, B and 3 more': bone names for a message."""
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _has(names):
    return "has" if len(names) == 1 else "have"


@dataclass
class PoseReport:
    """What :func:`slerp_pose` did: the bones posed, the key pairs used, and warnings to show."""

    posed: list
    pairs: list
    warnings: list


def slerp_pose(armature_object, names, frame, factor, autokey=False):
    """Pose the bones ``names`` at ``factor`` in [0, 1] between their keys around ``frame``, along the screw.

    Each bone uses its own key pair (:func:`pose_at_factor`) and keeps its rotation mode and
    continuity (:func:`set_pose_channels`). With ``autokey`` (Blender's Auto Keying, as its own
    pose tools do) location, rotation and scale are keyed at ``frame``. Everything is computed
    before any bone is posed, so an error leaves the pose as it was.

    Returns a :class:`PoseReport`; its warnings name the bones left alone (no keyed channels)
    and the bones with constraints. Raises :class:`ActionError` (message starting with the
    object's name) when the armature has no action, no bone of ``names`` has keys, or a bone
    has one key or ``frame`` is outside its keys.
    """
    obj = armature_object
    adt = obj.animation_data
    action = adt.action if adt is not None else None
    if action is None:
        raise ActionError(f"{obj.name}: has no action; key at least two poses of the bones first")
    selection = sort_bones(obj, action, names)
    if not selection.keys:
        raise ActionError(f"{obj.name}: the bones {bone_list_text(names)} have no keyed location, "
                          f"rotation or scale in action '{action.name}'; key them first")
    posed = []
    try:
        for name, keys in selection.keys.items():
            m, s, pair = pose_at_factor(keys, frame, factor)
            posed.append((obj.pose.bones[name], m, s, pair))
    except ActionError as error:
        raise ActionError(f"{obj.name}: {error}") from None
    for pose_bone, m, s, _ in posed:
        set_pose_channels(pose_bone, m, s)
        if autokey:
            for prop in _keyed_properties(pose_bone):
                pose_bone.keyframe_insert(prop, frame=frame, group=pose_bone.name)
    warnings = []
    if selection.unkeyed:
        warnings.append(f"{obj.name}: {bone_list_text(selection.unkeyed)} left as they are: no keyed location, "
                        "rotation or scale")
    if selection.constrained:
        warnings.append(f"{obj.name}: {bone_list_text(selection.constrained)} {_has(selection.constrained)} "
                        "constraints; they still act on top of the slerped channels")
    return PoseReport([pb.name for pb, *_ in posed], sorted({p for *_, p in posed}), warnings)


# --------------------------------------------------------------------------------------------
# interpolation
# --------------------------------------------------------------------------------------------
def interpolate_bones(bone_keys, frames, mode="linear"):
    """``{name: (motors (F, 8), scales (F, 3))}`` at ``frames`` (F,) for ``{name: BoneKeys}``.

    Bones that share their key frames are interpolated together (one vectorised call).
    """
    frames = np.asarray(frames, dtype=np.float64)
    groups = {}
    for keys in bone_keys.values():
        groups.setdefault(tuple(keys.frames), []).append(keys)
    out = {}
    for key_frames, members in groups.items():
        motors = interpolation.interpolate_motors(
            np.stack([k.motors for k in members]), np.array(key_frames), frames, mode=mode
        )
        scales = interpolation.interpolate_scales(
            np.stack([k.scales for k in members]), np.array(key_frames), frames, mode=mode
        )
        for i, keys in enumerate(members):
            out[keys.name] = (motors[i], scales[i])
    return out


# A frame this close to a bone's first or last key is at that key (Blender's own key matching threshold,
# BEZT_BINARYSEARCH_THRESH): an imported rig's keys land at 0.9999989 or 49.9999924, shown as 1 and 50.
KEY_FRAME_TOLERANCE = 0.01


def _frame_text(frame):
    """A frame as the user reads it: whole frames plainly, others with the digits that tell them apart."""
    return f"{frame:g}" if abs(frame - round(frame)) < 1e-9 else f"{frame:.7g}"


def pose_at_factor(keys, frame, factor):
    """Motor (8,) and scale (3,) at ``factor`` in [0, 1] between the two keys of ``keys`` around ``frame``.

    The segment is the one that starts at the last key ≤ ``frame`` (at the last key: the one
    ending there). Returns ``(motor, scale, (frame_a, frame_b))``; raises ActionError when the
    bone has fewer than two keys or ``frame`` is outside its keys.
    """
    frames = keys.frames
    if len(frames) < 2:
        raise ActionError(
            f"bone '{keys.name}' has only one key (frame {frames[0]:g}); key a second pose to interpolate between"
        )
    if frame < frames[0] - KEY_FRAME_TOLERANCE or frame > frames[-1] + KEY_FRAME_TOLERANCE:
        raise ActionError(
            f"bone '{keys.name}': frame {_frame_text(frame)} is outside its keys ({_frame_text(frames[0])} to "
            f"{_frame_text(frames[-1])}); move to a frame between two keys"
        )
    frame = min(max(frame, frames[0]), frames[-1])  # (a key an importer left at 49.99999 is at frame 50)
    k = min(int(np.searchsorted(frames, frame, side="right")) - 1, len(frames) - 2)
    pair = frames[k : k + 2]
    time = pair[0] + float(factor) * (pair[1] - pair[0])
    m = interpolation.interpolate_motors(keys.motors[None, k : k + 2], pair, [time])[0, 0]
    s = interpolation.interpolate_scales(keys.scales[None, k : k + 2], pair, [time])[0, 0]
    return m, s, (float(pair[0]), float(pair[1]))


# --------------------------------------------------------------------------------------------
# converting motors back to channels
# --------------------------------------------------------------------------------------------
def _continuous_quaternions(quats, first_sign_reference):
    """Quaternions (F, 4) with signs flipped to be continuous, starting on the side of the reference.

    The sign rule is the core's (``interpolation.align_signs``, on the rotation part of a motor,
    whose 4D dot product is the quaternions'): the reference goes first and is dropped after.
    """
    quats = np.asarray(quats, dtype=np.float64)
    chain = np.zeros((len(quats) + 1, 8))
    chain[0, :4] = first_sign_reference
    chain[1:, :4] = quats
    return interpolation.align_signs(chain)[1:, :4]


def rotation_channels(rotation_mode, quats, seed):
    """Channel values (F, 3 or 4) of ``rotation_mode`` for continuous-sign quaternions (F, 4).

    ``seed`` is the raw rotation value the first frame should stay close to (Euler: passed as
    ``compat`` to ``to_euler``; axis-angle: the axis kept through the identity).
    Axis-angle is written with a unit axis and an angle in [0, 2π].
    """
    if rotation_mode == "QUATERNION":
        return np.array(quats)
    if rotation_mode == "AXIS_ANGLE":
        vec = quats[:, 1:]
        length = np.linalg.norm(vec, axis=1)
        angle = 2.0 * np.arctan2(length, quats[:, 0])
        out = np.empty((len(quats), 4))
        axis = np.array(seed[1:], dtype=np.float64)
        axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-12 else np.array([0.0, 1.0, 0.0])
        for f in range(len(quats)):
            if length[f] > 1e-9:
                axis = vec[f] / length[f]
            out[f, 0] = angle[f]
            out[f, 1:] = axis
        return out
    out = np.empty((len(quats), 3))
    previous = mathutils.Euler(seed, rotation_mode)
    for f, q in enumerate(quats):
        previous = mathutils.Quaternion(q).to_euler(rotation_mode, previous)
        out[f] = previous
    return out


def _raw_rotation_at(keys, frame):
    """The raw rotation channels at ``frame``, linear between the keys (the user's value range).

    Used as the Euler ``compat`` seed and the quaternion sign reference of the first baked
    frame, so that a bake that starts in the middle of the keys continues the user's angles.
    """
    values = np.array([np.interp(frame, keys.frames, keys.rotations[:, i]) for i in range(keys.rotations.shape[1])])
    if keys.rotation_mode == "QUATERNION" and np.linalg.norm(values) < 0.5:
        # between keys q and (nearly) −q the straight line passes the origin: take the nearer key
        values = keys.rotations[int(np.argmin(np.abs(keys.frames - frame)))]
    return values


def _channels_from_motors(keys, frames, motors, scales):
    """``{property: (F, n) values}`` for one bone in its rotation mode, at ``frames`` (F,)."""
    quats, location = motor.to_quat_translation(motors)
    seed = _raw_rotation_at(keys, frames[0])
    quats = _continuous_quaternions(quats, np.array(tuple(_quaternion(keys.rotation_mode, seed))))
    rotation = rotation_channels(keys.rotation_mode, quats, seed)
    return {"location": location, rotation_property(keys.rotation_mode): rotation, "scale": scales}


def set_pose_channels(pose_bone, m, scale):
    """Pose ``pose_bone`` (its basis channels, in its own rotation mode) to motor (8,) and scale (3,).

    The rotation stays continuous with the bone's current value (Euler compat, quaternion sign).
    """
    q, t = motor.to_quat_translation(np.asarray(m, dtype=np.float64))
    mode = pose_bone.rotation_mode
    current = np.array(getattr(pose_bone, rotation_property(mode)), dtype=np.float64)
    reference = np.array(tuple(_quaternion(mode, current)))
    q = _continuous_quaternions(q[None], reference)
    rotation = rotation_channels(mode, q, current)[0]
    pose_bone.location = t
    setattr(pose_bone, rotation_property(mode), rotation)
    pose_bone.scale = scale


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
class _Progress:
    """Progress in [0, 1]: a callback if given, else the window manager's cursor progress."""

    def __init__(self, callback=None):
        self.callback = callback
        self.wm = None
        if callback is None:
            wm = getattr(bpy.context, "window_manager", None)
            if wm is not None and len(wm.windows) and not bpy.app.background:
                self.wm = wm

    def __enter__(self):
        if self.wm is not None:
            self.wm.progress_begin(0, 1000)
        return self

    def __call__(self, fraction):
        fraction = min(max(float(fraction), 0.0), 1.0)
        if self.callback is not None:
            self.callback(fraction)
        elif self.wm is not None:
            self.wm.progress_update(int(1000 * fraction))

    def __exit__(self, *exc):
        if self.wm is not None:
            self.wm.progress_end()
        return False


def write_baked_action(armature_object, source_action, bone_keys, frames, baked, name=None, slot=None,
                       progress=None):
    """A copy of ``source_action`` whose baked bones' transform F-curves hold ``baked``.

    ``baked`` is ``{name: (motors (F, 8), scales (F, 3))}`` at ``frames`` (F,) for the bones of
    ``bone_keys``. Each bone gets location, scale and the rotation channels of its own
    rotation mode, keyed at every frame with linear interpolation; its old location, scale
    and current-mode rotation F-curves are removed from the copy. Other F-curves are kept.
    ``progress(fraction)`` is called per bone.
    """
    frames = np.asarray(frames, dtype=np.float64)
    source_slot = action_slot(armature_object, source_action) if slot is None else slot
    new_action = source_action.copy()
    new_action.name = name or (source_action.name + "_sclerp")
    container, new_slot = target_fcurves(new_action, armature_object, source_slot)
    channelbag = container if new_slot is not None else None
    fcurves = container.fcurves
    for n, (bone_name, (motors, scales)) in enumerate(baked.items()):
        keys = bone_keys[bone_name]
        channels = _channels_from_motors(keys, frames, motors, scales)
        paths = {bone_path(bone_name, p) for p in channels}
        old = [fc for fc in fcurves if fc.data_path in paths]
        group = None
        for fcurve in old:
            if fcurve.group is not None:
                group = fcurve.group.name
            fcurves.remove(fcurve)
        group = group or bone_name
        for prop, values in channels.items():
            for index in range(values.shape[1]):
                write_fcurve(fcurves, channelbag, bone_path(bone_name, prop), index, group, frames,
                              values[:, index])
        if progress is not None:
            progress((n + 1) / max(len(baked), 1))
    return new_action


def bake_frames(frame_start, frame_end, frame_step=1):
    """Frames from start to end by step, always including the end frame."""
    if frame_step <= 0:
        raise ActionError(f"frame step must be positive, got {frame_step}")
    if frame_end < frame_start:
        raise ActionError(
            f"frame range {frame_start:g} to {frame_end:g} is empty; the end must not be before the start"
        )
    frames = np.arange(frame_start, frame_end + 1e-9, frame_step, dtype=np.float64)
    if frames[-1] < frame_end - 1e-9:
        frames = np.append(frames, frame_end)
    return frames


def _bones(names):
    """'bone A has' / 'bones A, B have' for messages."""
    if len(names) == 1:
        return f"bone '{names[0]}' has"
    return "bones " + ", ".join(f"'{n}'" for n in names) + " have"


def bake_action(armature_object, action, frames, mode="linear", bone_names=None, name=None, assign=False,
                progress=None, bone_keys=None):
    """Bake the screw interpolation of ``action``'s keys into a new action; the original is untouched.

    ``frames`` (F,) the frames to key; ``mode`` ``"linear"`` or ``"smooth"``; ``bone_names``
    the bones to bake (default all bones with keyed transform channels); ``assign`` makes the
    new action the armature's active one; ``progress(fraction)`` is called as the bake goes on
    (default: the window manager's progress cursor when Blender has a window). ``bone_keys``
    ``{name: BoneKeys}`` already read from ``action`` (:func:`read_bone_keys`, :func:`sort_bones`)
    are used instead of reading the action again (``bone_names`` then defaults to their names).
    Raises ActionError for no keyed bones, a named bone without keys, or a bone with one key.
    """
    if action is None:
        raise ActionError(f"{armature_object.name}: has no action; key the bones' poses first")
    if assign and in_tweak_mode(armature_object):
        raise ActionError(f"{armature_object.name}: its NLA is in tweak mode, where the active action is the "
                          "strip's; bake with assign off, or exit tweak mode first")
    if mode not in interpolation.MODES:
        raise ActionError(f"mode must be one of {interpolation.MODES}, got {mode!r}")
    frames = np.asarray(frames, dtype=np.float64).ravel()
    if frames.size == 0 or not np.isfinite(frames).all():
        raise ActionError(f"{armature_object.name}: no frames to bake (or a frame is NaN/Inf)")
    frames = np.unique(frames)  # keys must be sorted and distinct
    slot = action_slot(armature_object, action)
    if bone_keys is None:
        bone_keys = read_bone_keys(armature_object, action, bone_names, slot=slot)
    elif bone_names is not None:
        bone_keys = {n: bone_keys[n] for n in bone_names if n in bone_keys}
    if bone_names is not None:
        missing = [n for n in bone_names if n not in bone_keys]
        if missing:
            raise ActionError(
                f"{armature_object.name}: {_bones(missing)} no keyed location, rotation or scale "
                f"in action {action.name!r}; key them or leave them out"
            )
    if not bone_keys:
        raise ActionError(f"{armature_object.name}: action {action.name!r} has no keyed bone transforms")
    single = [k.name for k in bone_keys.values() if len(k.frames) < 2]
    if single:
        raise ActionError(
            f"{armature_object.name}: {_bones(single)} only one key; "
            "key a second pose to interpolate between"
        )
    with _Progress(progress) as report:
        report(0.0)
        baked = interpolate_bones(bone_keys, frames, mode=mode)
        report(0.1)
        new_action = write_baked_action(
            armature_object, action, bone_keys, frames, baked, name=name, slot=slot,
            progress=lambda f: report(0.1 + 0.9 * f),
        )
    if assign:
        assign_action(armature_object, new_action)  # (the original, now unused, gets a fake user: kept on save)
    return new_action
