# SPDX-License-Identifier: GPL-3.0-or-later
"""Screw interpolation of keyed poses, for pipelines: ``dqskin.pose.sclerp_action``.

Blender interpolates a pose one F-curve channel at a time (location x, y, z; quaternion w, x,
y, z, normalised afterwards). A bone that moves and turns at once therefore cuts the corner:
in the seed example (Start = translation (2, 0, 0), End = Start then 180° about z) the bone's
head passes through the pivot (0, 0, 0) halfway. Screw-linear interpolation (sclerp,
``exp(t log(End ~Start)) Start``) keeps it on the arc, at (0, 2, 0)::

    import dqskin.pose
    from dqskin.blender import sample_rigs
    rig = sample_rigs.build("seed_orbit")["armature"]         # keys at frames 1 and 11
    baked = dqskin.pose.sclerp_action(rig, rig.animation_data.action, range(1, 12), assign=True)

Each pair of neighbouring keys is joined by the shorter screw: keys more than 180° apart turn
the short way (key a long turn in steps; a 350° turn keyed every 10° follows the steps), and a
key q followed by −q does not spin. Keys exactly a half turn apart turn the way they are keyed.

This module imports bpy only inside its functions, so ``import dqskin.pose`` works without
Blender. The math is :mod:`dqskin.core.interpolation`; the Blender side is
:mod:`dqskin.blender.actions`. Constraints are not baked (the result holds the interpolated
channels; constraints keep acting on top of them).
"""

__all__ = ["sclerp_action"]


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
        Not an armature object, no action, no keyed bones, a named bone without keys, a bone with one
        key, frames that are not a flat list of numbers in Blender's frame range (0 to 1048574).
    """
    import numpy as np

    from . import validate
    from .blender import actions

    if getattr(armature_object, "type", None) != "ARMATURE":
        raise actions.ActionError(f"sclerp_action: armature_object must be an armature object, got "
                                  f"{armature_object!r}")
    if frames is not None:
        where = f"{armature_object.name}: sclerp_action frames"
        try:
            frames = np.asarray(frames if isinstance(frames, np.ndarray) else list(frames), dtype=np.float64)
        except (TypeError, ValueError):
            raise actions.ActionError(f"{where} must be frame numbers, got {frames!r}") from None
        if frames.ndim != 1:
            raise actions.ActionError(f"{where} must be a flat list of frame numbers, got shape {frames.shape}")
        if frames.size and np.isfinite(frames).all():  # (NaN and an empty list: bake_action's own message)
            low, high = validate.BOUNDS["frame"][1:]
            if frames.min() < low or frames.max() > high:
                raise actions.ActionError(f"{where}: {frames.min():g} to {frames.max():g} leaves Blender's frame "
                                          f"range {low} to {high}")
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
