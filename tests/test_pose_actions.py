# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.blender.actions and dqskin.pose.sclerp_action in real Blender (bpy 5.0.1).

The seed example end to end: Blender's channel-wise interpolation sends the bone's head
through the pivot, the baked screw interpolation keeps it on the arc.
"""
import math

import numpy as np
import pytest

from dqskin.core import motor
from dqskin.core.interpolation import interpolate_motors

TOL = 1e-5  # Blender stores F-curves and pose channels in float32


# --------------------------------------------------------------------------------------------
# rig helpers (also used by test_pose_operators.py)
# --------------------------------------------------------------------------------------------
def make_armature(bpy, bones, name="Rig"):
    """Armature object with ``bones`` = [(name, head, tail, roll, parent name or None)]."""
    armature = bpy.data.armatures.new(name)
    rig = bpy.data.objects.new(name, armature)
    bpy.context.scene.collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    for bone_name, head, tail, roll, parent in bones:
        eb = armature.edit_bones.new(bone_name)
        eb.head, eb.tail, eb.roll = head, tail, roll
        if parent is not None:
            eb.parent = armature.edit_bones[parent]
    bpy.ops.object.mode_set(mode="OBJECT")
    return rig


def seed_rig(bpy, rotation_mode="QUATERNION"):
    """The seed example's rig (sample rig ``seed_orbit``: keys at 1 and 11), armature active."""
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build("seed_orbit", rotation_mode=rotation_mode)["armature"]
    bpy.context.view_layer.objects.active = rig
    return rig


SEED = "seed_orbit_armature"   # the seed rig's armature object
SEED_BONE = "root"              # and its one bone


def key_pose(pose_bone, frame, location, quaternion, scale=None):
    """Key location, rotation (given as a quaternion, keyed in the bone's mode) and optionally scale."""
    import mathutils

    q = mathutils.Quaternion(quaternion)
    mode = pose_bone.rotation_mode
    pose_bone.location = location
    if mode == "QUATERNION":
        pose_bone.rotation_quaternion = q
        path = "rotation_quaternion"
    elif mode == "AXIS_ANGLE":
        axis, angle = q.to_axis_angle()
        pose_bone.rotation_axis_angle = (angle, *axis)
        path = "rotation_axis_angle"
    else:
        pose_bone.rotation_euler = q.to_euler(mode, pose_bone.rotation_euler)
        path = "rotation_euler"
    pose_bone.keyframe_insert("location", frame=frame)
    pose_bone.keyframe_insert(path, frame=frame)
    if scale is not None:
        pose_bone.scale = scale
        pose_bone.keyframe_insert("scale", frame=frame)


def quat(axis, degrees):
    """(w, x, y, z) of a rotation, via the motor core (q = (s, −a))."""
    q, _ = motor.to_quat_translation(motor.rotor(axis, math.radians(degrees)))
    return tuple(q)


def pose_matrices(bpy, rig, frames, attr="matrix"):
    """{bone name: (F, 4, 4)} of pose-bone ``attr`` at each frame."""
    out = {pb.name: [] for pb in rig.pose.bones}
    for f in frames:
        bpy.context.scene.frame_set(int(math.floor(f)), subframe=f - math.floor(f))
        for pb in rig.pose.bones:
            out[pb.name].append(np.array(getattr(pb, attr)))
    return {k: np.array(v) for k, v in out.items()}


def screw_steps(motors):
    rel = motor.mul(motors[1:], motor.reverse(motors[:-1]))
    bv = motor.log(rel)
    half = np.linalg.norm(bv[:, :3], axis=-1)
    along = -2.0 * np.einsum("fi,fi->f", bv[:, 3:], bv[:, :3] / half[:, None])
    return 2.0 * half, along


# --------------------------------------------------------------------------------------------
# the seed example
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rotation_mode", ["QUATERNION", "XYZ", "ZYX", "AXIS_ANGLE"])
def test_seed_rig_screw_path_versus_blender_channel_path(bpy, rotation_mode):
    import dqskin.pose

    rig = seed_rig(bpy, rotation_mode)
    original = rig.animation_data.action
    bone = rig.pose.bones[SEED_BONE]

    # Blender's own channel-wise evaluation: the head passes through the pivot halfway
    bpy.context.scene.frame_set(6)
    np.testing.assert_allclose(bone.head, (0.0, 0.0, 0.0), atol=TOL)
    blender_direction = np.array(bone.tail) - np.array(bone.head)
    np.testing.assert_allclose(blender_direction, (-1.0, 0.0, 0.0), atol=TOL)  # +90° about z

    baked = dqskin.pose.sclerp_action(rig, original, range(1, 12), assign=True)
    assert baked != original and rig.animation_data.action == baked
    heads = pose_matrices(bpy, rig, range(1, 12))[SEED_BONE][:, :3, 3]
    np.testing.assert_allclose(heads[0], (2.0, 0.0, 0.0), atol=TOL)
    np.testing.assert_allclose(heads[5], (0.0, 2.0, 0.0), atol=TOL)    # frame 6: on the arc
    np.testing.assert_allclose(heads[10], (-2.0, 0.0, 0.0), atol=TOL)
    # the origin of the bone's space stays at distance 2 from the pivot at every baked frame
    np.testing.assert_allclose(np.linalg.norm(heads, axis=1), 2.0, atol=TOL)
    # ... and turns 18° a frame about z
    angles = np.degrees(np.unwrap(np.arctan2(heads[:, 1], heads[:, 0])))
    np.testing.assert_allclose(angles, np.arange(11) * 18.0, atol=1e-3)
    # the half turn goes the way it was keyed (as Blender's own interpolation turns): +90° at frame 6
    bpy.context.scene.frame_set(6)
    np.testing.assert_allclose(np.array(bone.tail) - np.array(bone.head), blender_direction, atol=TOL)

    # back on the original action, Blender still cuts through the pivot
    rig.animation_data.action = original
    bpy.context.scene.frame_set(6)
    np.testing.assert_allclose(bone.head, (0.0, 0.0, 0.0), atol=TOL)


def test_seed_rig_fcurves_evaluate_to_the_pivot_at_frame_6(bpy):
    from dqskin.blender import actions

    rig = seed_rig(bpy)
    action = rig.animation_data.action
    channels = actions.bone_channels(actions.action_fcurves(action, actions.action_slot(rig, action)))[SEED_BONE]
    location = [channels["location"][i].evaluate(6.0) for i in range(3)]
    np.testing.assert_allclose(location, (0.0, 0.0, 0.0), atol=TOL)
    keys = actions.read_bone_keys(rig, action)[SEED_BONE]
    np.testing.assert_array_equal(keys.frames, [1.0, 11.0])
    np.testing.assert_allclose(motor.apply_points(keys.motors, np.zeros((2, 3))), [[2, 0, 0], [-2, 0, 0]], atol=TOL)


# --------------------------------------------------------------------------------------------
# through the keys, constant speed
# --------------------------------------------------------------------------------------------
MOTION = (  # frame, location, (axis, degrees): a screw-ish motion with uneven key spacing
    (1, (0.0, 0.0, 0.0), ((0, 0, 1), 0.0)),
    (5, (1.0, 0.5, 0.0), ((0, 0, 1), 60.0)),
    (13, (1.5, 2.0, 1.0), ((1, 1, 0), 100.0)),
    (17, (0.0, 2.5, 1.0), ((0, 1, 1), -40.0)),
)


def one_bone_rig(bpy, rotation_mode="QUATERNION", name="Rig", motion=MOTION):
    rig = make_armature(bpy, [("Bone", (0, 0, 0), (0, 1, 0), 0.0, None)], name=name)
    pb = rig.pose.bones["Bone"]
    pb.rotation_mode = rotation_mode
    for frame, location, (axis, degrees) in motion:
        key_pose(pb, frame, location, quat(axis, degrees))
    return rig


@pytest.mark.parametrize("mode", ["linear", "smooth"])
def test_bake_passes_through_every_key(bpy, mode):
    import dqskin.pose

    rig = one_bone_rig(bpy)
    original = rig.animation_data.action
    key_frames = [m[0] for m in MOTION]
    keyed = pose_matrices(bpy, rig, key_frames, "matrix_basis")["Bone"]
    dqskin.pose.sclerp_action(rig, original, range(1, 18), mode=mode, assign=True)
    baked = pose_matrices(bpy, rig, key_frames, "matrix_basis")["Bone"]
    np.testing.assert_allclose(baked, keyed, atol=TOL)


def test_bake_has_constant_screw_speed_in_each_segment(bpy):
    import dqskin.pose

    rig = one_bone_rig(bpy)
    dqskin.pose.sclerp_action(rig, None, np.arange(1.0, 17.01, 0.5), assign=True)
    for (f0, *_), (f1, *_) in zip(MOTION[:-1], MOTION[1:]):
        frames = np.arange(f0, f1 + 0.01, 0.5)
        mats = pose_matrices(bpy, rig, frames, "matrix_basis")["Bone"]
        angle, along = screw_steps(motor.from_matrix(mats))
        assert np.ptp(angle) < 2e-5 and np.ptp(along) < 2e-5, (f0, f1, np.ptp(angle), np.ptp(along))
        assert angle.mean() > 1e-3


# --------------------------------------------------------------------------------------------
# rotation modes, double cover
# --------------------------------------------------------------------------------------------
def test_rotation_modes_bake_to_the_same_world_pose(bpy):
    import dqskin.pose

    motion = MOTION + ((25, (0.5, 1.0, -1.0), ((0, 0, 1), 250.0)),)  # an Euler beyond 180°
    frames = np.arange(1.0, 25.01, 0.5)
    results = {}
    modes = ("QUATERNION", "XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX", "AXIS_ANGLE")
    for mode in modes:
        rig = one_bone_rig(bpy, mode, name="Rig" + mode, motion=motion)
        rig.location = (3.0, -1.0, 0.5)  # a world offset, the same for all
        dqskin.pose.sclerp_action(rig, None, frames, assign=True)
        mats = pose_matrices(bpy, rig, frames)["Bone"]
        results[mode] = np.array([np.array(rig.matrix_world) @ m for m in mats])
    for mode in modes[1:]:
        np.testing.assert_allclose(results[mode], results["QUATERNION"], atol=TOL, err_msg=mode)
    # and they are the core's screw interpolation of the keys (not the same wrong thing four times)
    keys = np.stack([motor.mul(motor.translator(loc), motor.rotor(axis, math.radians(deg))) for _, loc, (axis, deg)
                     in motion])
    expected = motor.to_matrix(interpolate_motors(keys[None], [m[0] for m in motion], frames)[0])
    np.testing.assert_allclose(results["QUATERNION"][:, :3, :3], expected[:, :3, :3], atol=TOL)


def test_keys_q_and_minus_q_give_no_spin(bpy):
    import dqskin.pose

    rig = make_armature(bpy, [("Bone", (0, 0, 0), (0, 1, 0), 0.0, None)])
    pb = rig.pose.bones["Bone"]
    q = np.array(quat((1, 2, 3), 70.0))
    key_pose(pb, 1, (1.0, 0.0, 0.0), q)
    key_pose(pb, 11, (1.0, 0.0, 0.0), -q)
    dqskin.pose.sclerp_action(rig, None, range(1, 12), assign=True)
    mats = pose_matrices(bpy, rig, range(1, 12), "matrix_basis")["Bone"]
    np.testing.assert_allclose(mats, np.broadcast_to(mats[0], mats.shape), atol=TOL)


def test_350_degree_euler_turn_in_10_degree_steps_follows_the_steps(bpy):
    import dqskin.pose
    from dqskin.blender import actions

    rig = make_armature(bpy, [("Bone", (0, 0, 0), (0, 1, 0), 0.0, None)])
    pb = rig.pose.bones["Bone"]
    pb.rotation_mode = "XYZ"
    for k in range(36):
        pb.rotation_euler = (0.0, 0.0, math.radians(10.0 * k))
        pb.keyframe_insert("rotation_euler", frame=1 + k)
    frames = np.arange(1.0, 36.01, 0.5)
    original = rig.animation_data.action
    baked = dqskin.pose.sclerp_action(rig, original, frames, assign=True)
    mats = pose_matrices(bpy, rig, frames, "matrix_basis")["Bone"]
    angle = np.degrees(np.unwrap(np.arctan2(mats[:, 1, 0], mats[:, 0, 0])))
    np.testing.assert_allclose(angle, 10.0 * (frames - 1.0), atol=1e-3)
    # the baked Euler channel continues the user's range: 0° .. 350°, no wrap
    channel = actions.bone_channels(actions.action_fcurves(baked, actions.action_slot(rig, baked)))["Bone"]
    z = np.degrees([channel["rotation_euler"][2].evaluate(f) for f in frames])
    np.testing.assert_allclose(z, 10.0 * (frames - 1.0), atol=1e-3)
    # a bake of the last frames only still continues the user's range: 290° .. 350°, not -70° .. -10°
    tail = dqskin.pose.sclerp_action(rig, original, np.arange(30.0, 36.01))
    channel = actions.bone_channels(actions.action_fcurves(tail, actions.action_slot(rig, tail)))["Bone"]
    z = np.degrees([channel["rotation_euler"][2].evaluate(f) for f in np.arange(30.0, 36.01)])
    np.testing.assert_allclose(z, 10.0 * (np.arange(30.0, 36.01) - 1.0), atol=1e-3)


# --------------------------------------------------------------------------------------------
# hierarchies, scale, the original action
# --------------------------------------------------------------------------------------------
CHAIN = (
    ("Root", (0, 0, 0), (0, 0, 1), 0.0, None),
    ("Mid", (0, 0, 1), (0.5, 0.5, 2), 0.3, "Root"),
    ("Tip", (0.5, 0.5, 2), (0.5, 1.5, 2.5), -0.7, "Mid"),
)


def chain_rig(bpy):
    rig = make_armature(bpy, CHAIN, name="Chain")
    rng = np.random.default_rng(7)
    for pb in rig.pose.bones:
        for frame in (1, 7, 15):
            axis = rng.normal(size=3)
            key_pose(pb, frame, tuple(rng.uniform(-0.5, 0.5, 3)), quat(axis, rng.uniform(-120, 120)))
    return rig


def test_three_bone_chain_interpolates_each_bone_in_its_local_space(bpy):
    import dqskin.pose
    from dqskin.blender import actions

    rig = chain_rig(bpy)
    original = rig.animation_data.action
    keyed = pose_matrices(bpy, rig, (1, 7, 15))
    local_keys = actions.read_bone_keys(rig, original)
    frames = np.arange(1.0, 15.01)
    dqskin.pose.sclerp_action(rig, original, frames, assign=True)
    at_keys = pose_matrices(bpy, rig, (1, 7, 15))
    basis = pose_matrices(bpy, rig, frames, "matrix_basis")
    world = pose_matrices(bpy, rig, frames)
    for name in ("Root", "Mid", "Tip"):
        # the whole hierarchy passes through the keyed poses
        np.testing.assert_allclose(at_keys[name], keyed[name], atol=TOL, err_msg=name)
        # each bone's basis (relative to parent and rest) is the screw interpolation of its own keys
        expected = interpolate_motors(local_keys[name].motors[None], local_keys[name].frames, frames)[0]
        np.testing.assert_allclose(basis[name], motor.to_matrix(expected), atol=TOL, err_msg=name)
    # the children ride on their parents: Blender's hierarchy evaluation is intact
    bones = rig.data.bones
    for child, parent in (("Mid", "Root"), ("Tip", "Mid")):
        offset = np.linalg.inv(np.array(bones[parent].matrix_local)) @ np.array(bones[child].matrix_local)
        np.testing.assert_allclose(world[child], world[parent] @ offset @ basis[child], atol=TOL)


def test_original_action_is_unchanged_and_unbaked_bones_keep_their_curves(bpy):
    import dqskin.pose
    from dqskin.blender import actions

    rig = chain_rig(bpy)
    original = rig.animation_data.action
    before = actions.fcurve_points(original)
    baked = dqskin.pose.sclerp_action(rig, original, np.arange(1.0, 15.01, 2.0), bone_names=["Mid"])
    after = actions.fcurve_points(original)
    assert before.keys() == after.keys() and len(before) == 3 * 7
    for key in before:
        for a, b in zip(before[key][:3], after[key][:3]):
            np.testing.assert_array_equal(a, b, err_msg=str(key))
        assert before[key][3] == after[key][3]
    assert rig.animation_data.action == original  # assign=False leaves the armature alone
    new = actions.fcurve_points(baked)
    for key, value in before.items():
        if '"Mid"' not in key[1]:
            np.testing.assert_array_equal(new[key][0], value[0], err_msg=str(key))
        else:
            assert new[key][0].shape == (8, 2), key  # frames 1, 3, ..., 15
            assert set(new[key][3]) == {"LINEAR"}


def test_scale_is_interpolated_log_linearly(bpy):
    import dqskin.pose

    rig = make_armature(bpy, [("Bone", (0, 0, 0), (0, 1, 0), 0.0, None)])
    pb = rig.pose.bones["Bone"]
    key_pose(pb, 1, (0, 0, 0), quat((0, 0, 1), 0.0), scale=(1.0, 1.0, 0.5))
    key_pose(pb, 11, (0, 0, 0), quat((0, 0, 1), 90.0), scale=(4.0, 1.0, 2.0))
    dqskin.pose.sclerp_action(rig, None, range(1, 12), assign=True)
    bpy.context.scene.frame_set(6)
    np.testing.assert_allclose(pb.scale, (2.0, 1.0, 1.0), atol=TOL)


def test_progress_callback_runs_to_one(bpy):
    import dqskin.pose

    rig = chain_rig(bpy)
    seen = []
    dqskin.pose.sclerp_action(rig, None, range(1, 16), progress=seen.append)
    assert seen[0] == 0.0 and seen[-1] == pytest.approx(1.0) and seen == sorted(seen) and len(seen) >= 4


def test_default_frames_are_the_action_range(bpy):
    import dqskin.pose
    from dqskin.blender import actions

    rig = chain_rig(bpy)
    baked = dqskin.pose.sclerp_action(rig, None)
    points = {key[1:]: value for key, value in actions.fcurve_points(baked).items()}  # no slot before 4.4
    np.testing.assert_array_equal(points[('pose.bones["Tip"].location', 0)][0][:, 0], np.arange(1, 16))


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------
def test_errors_name_the_object_and_the_fix(bpy):
    import dqskin.pose
    from dqskin.blender.actions import ActionError

    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None), ("B", (0, 1, 0), (0, 2, 0), 0.0, "A")])
    with pytest.raises(ActionError, match="Rig: has no active action"):
        dqskin.pose.sclerp_action(rig)
    pb = rig.pose.bones["A"]
    key_pose(pb, 1, (0, 0, 0), quat((0, 0, 1), 0.0))
    with pytest.raises(ActionError, match="Rig: bone 'A' has only one key; key a second pose"):
        dqskin.pose.sclerp_action(rig, None, range(1, 5))
    key_pose(pb, 5, (1, 0, 0), quat((0, 0, 1), 30.0))
    with pytest.raises(ActionError, match="Rig: bone 'B' has no keyed location, rotation or scale"):
        dqskin.pose.sclerp_action(rig, None, range(1, 5), bone_names=["A", "B"])
    with pytest.raises(ActionError, match="mode must be one of"):
        dqskin.pose.sclerp_action(rig, None, range(1, 5), mode="cubic")
    empty = bpy.data.actions.new("Empty")
    with pytest.raises(ActionError, match="no keyed bone transforms"):
        dqskin.pose.sclerp_action(rig, empty, range(1, 5))
    # A probe's frames the operator refuses, a nested list silently flattened, numpy's own words, None:
    for frames, needle in (([-1e9, 1e9], "leaves Blender's frame range 0 to 1048574"),
                           ([[1, 2], [3, 4]], r"a flat list of frame numbers, got shape \(2, 2\)"),
                           ("abc", "must be frame numbers, got 'abc'")):
        with pytest.raises(ActionError, match=needle):
            dqskin.pose.sclerp_action(rig, None, frames)
    with pytest.raises(ActionError, match="armature_object must be an armature object, got None"):
        dqskin.pose.sclerp_action(None)


def test_bone_names_with_quotes_and_backslashes(bpy):
    import dqskin.pose
    from dqskin.blender import actions

    name = 'Arm "L" \\ 1'
    rig = make_armature(bpy, [(name, (0, 0, 0), (0, 1, 0), 0.0, None)])
    pb = rig.pose.bones[name]
    key_pose(pb, 1, (2, 0, 0), quat((0, 0, 1), 0.0))
    key_pose(pb, 11, (0, 2, 0), quat((0, 0, 1), 90.0))
    baked = dqskin.pose.sclerp_action(rig, None, range(1, 12), assign=True)
    assert list(actions.read_bone_keys(rig, baked)) == [name]
    assert len(actions.read_bone_keys(rig, baked)[name].frames) == 11
    bpy.context.scene.frame_set(6)
    # (2, 0, 0) unturned -> (0, 2, 0) turned 90°: a quarter turn about the origin, halfway at 45°
    np.testing.assert_allclose(pb.head, (math.sqrt(2.0), math.sqrt(2.0), 0.0), atol=TOL)
