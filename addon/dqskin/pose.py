"""Screw interpolation of keyed poses, for pipelines: ``dqskin.pose.sclerp_action``.

Blender interpolates a pose one F-curve channel at a time (location x, y, z; quaternion w, x,
y, z, normalised afterwards). A bone that moves and turns at once therefore cuts the corner:
in the seed example (Start = translation (2, 0, 0), End = Start then 180° about z) the bone's
head passes through the pivot (0, 0, 0) halfway. Screw-linear interpolation (sclerp,
``exp(t log(End ~Start)) Start``) keeps it on the arc, at (0, 2, 0)::

    import dqskin.pose
    rig = dqskin.pose.build_seed_rig()
    baked = dqskin.pose.sclerp_action(rig, rig.animation_data.action, range(1, 12), assign=True)

Each pair of neighbouring keys is joined by the shorter screw: keys more than 180° apart turn
the short way (key a long turn in steps; a 350° turn keyed every 10° follows the steps), and a
key q followed by −q does not spin. Keys exactly a half turn apart turn the way they are keyed.

This module imports bpy only inside its functions, so ``import dqskin.pose`` works without
Blender. The math is :mod:`dqskin.core.interpolation`; the Blender side is
:mod:`dqskin.blender.actions`. Constraints are not baked (the result holds the interpolated
channels; constraints keep acting on top of them).
"""

__all__ = ["sclerp_action", "build_seed_rig"]


def sclerp_action(armature_object, action=None, frames=None, mode="linear", *, bone_names=None, name=None,
                  assign=False, progress=None):
    """A new action with the screw interpolation of ``action``'s keys baked at ``frames``.

    Parameters
    ----------
    armature_object : bpy.types.Object
        The armature whose pose bones the action animates.
    action : bpy.types.Action, optional
        The keyed action (default: the armature's active action). It is never modified.
    frames : iterable of float, optional
        The frames to key (default: every frame of the action's frame range).
    mode : {"linear", "smooth"}
        ``"linear"``: piecewise sclerp, constant screw speed between keys. ``"smooth"``: a C1
        curve through the keys (geodesic cubic Bézier with Catmull-Rom tangents).
    bone_names : iterable of str, optional
        Bones to bake (default: all with keyed transform channels). Other bones keep their
        original F-curves in the new action.
    name : str, optional
        Name of the new action (default: ``<action>_sclerp``).
    assign : bool
        Make the new action the armature's active action (in its slot, Blender 4.4+).
    progress : callable(float), optional
        Called with the fraction done; default: Blender's progress cursor when there is a window.

    Returns
    -------
    bpy.types.Action
        The new action. Each baked bone has location, scale and the rotation channels of its
        own rotation mode keyed at every frame (linear interpolation between frames).

    Raises
    ------
    dqskin.blender.actions.ActionError (a ValueError)
        No action, no keyed bones, a named bone without keys, a bone with one key.
    """
    import numpy as np

    from .blender import actions

    if action is None:
        adt = armature_object.animation_data
        action = adt.action if adt is not None else None
        if action is None:
            raise actions.ActionError(f"{armature_object.name}: has no active action; key the poses first")
    if frames is None:
        start, end = action.frame_range
        frames = actions.bake_frames(int(np.floor(start)), int(np.ceil(end)), 1)
    return actions.bake_action(
        armature_object, action, list(frames), mode=mode,
        bone_names=None if bone_names is None else list(bone_names),
        name=name, assign=assign, progress=progress,
    )


def build_seed_rig(name="DQ Seed", scene=None, rotation_mode="QUATERNION"):
    """The seed example as a rig: a one-bone armature keyed at Start (frame 1) and End (frame 11).

    The bone rests at the origin along +Y with no roll, so its local space is the armature's.
    Start is the translation (2, 0, 0); End is Start followed by 180° about z (End = R·T), i.e.
    location (−2, 0, 0) and a half turn about z, keyed in ``rotation_mode`` (any of Blender's).
    Keys use Blender's default interpolation. Returns the armature object (in object mode,
    active, linked to ``scene``'s collection; default the context scene).
    """
    import math

    import bpy
    import mathutils

    from .core import motor

    scene = scene or bpy.context.scene
    armature = bpy.data.armatures.new(name)
    rig = bpy.data.objects.new(name, armature)
    scene.collection.objects.link(rig)
    view_layer = bpy.context.view_layer
    if bpy.context.object is not None and bpy.context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    bone = armature.edit_bones.new("Bone")
    bone.head, bone.tail, bone.roll = (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0
    bpy.ops.object.mode_set(mode="OBJECT")

    pose_bone = rig.pose.bones["Bone"]
    pose_bone.rotation_mode = rotation_mode
    start = motor.translator([2.0, 0.0, 0.0])                       # 1 − e01
    end = motor.mul(motor.rotor([0.0, 0.0, 1.0], math.pi), start)   # R·T = −e12 − e02
    poses = []
    for frame, m in ((1, start), (11, end)):
        q, t = motor.to_quat_translation(m)   # End: q = (0, 0, 0, 1), t = (−2, 0, 0)
        poses.append((frame, tuple(t), mathutils.Quaternion(q)))
    for frame, location, rotation in poses:
        pose_bone.location = location
        if rotation_mode == "QUATERNION":
            pose_bone.rotation_quaternion = rotation
            path = "rotation_quaternion"
        elif rotation_mode == "AXIS_ANGLE":
            axis, angle = rotation.to_axis_angle()
            pose_bone.rotation_axis_angle = (angle, *axis) if angle else (0.0, 0.0, 0.0, 1.0)
            path = "rotation_axis_angle"
        else:
            pose_bone.rotation_euler = rotation.to_euler(rotation_mode)
            path = "rotation_euler"
        pose_bone.keyframe_insert("location", frame=frame, group="Bone")
        pose_bone.keyframe_insert(path, frame=frame, group="Bone")
    scene.frame_start, scene.frame_end = 1, 11
    scene.frame_set(1)
    return rig
