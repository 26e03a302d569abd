# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.slerp_pose and dqskin.bake_screw in real Blender: results, reports, undo, menu and panel.

An operator's ERROR report reaches Python as a RuntimeError carrying the message; warnings and
infos are printed by Blender (captured here with capfd).
"""
import math

import numpy as np
import pytest

from blender_compat import select_bone
from dqskin.core import motor
from test_pose_actions import SEED, SEED_BONE, TOL, key_pose, make_armature, pose_matrices, quat, seed_rig


@pytest.fixture
def ui(bpy):
    """The add-on's ui registered (the main panel is the sub-panel's parent), plus ops_pose."""
    import dqskin.ui
    from dqskin.ui import ops_pose

    dqskin.ui.register()
    own = "ops_pose" not in dqskin.ui.MODULE_NAMES
    if own:  # until the packaging engineer lists the module
        for cls in ops_pose.classes:
            bpy.utils.register_class(cls)
        ops_pose.register()
    yield bpy
    if own:
        ops_pose.unregister()
        for cls in reversed(ops_pose.classes):
            bpy.utils.unregister_class(cls)
    dqskin.ui.unregister()


def seed_in_pose_mode(bpy, select=True):
    rig = seed_rig(bpy)
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(rig.pose.bones[SEED_BONE], select)
    return rig


def head(bpy, rig, name=SEED_BONE):
    bpy.context.view_layer.update()
    return np.array(rig.pose.bones[name].head)


# --------------------------------------------------------------------------------------------
# Slerp Pose
# --------------------------------------------------------------------------------------------
def test_slerp_pose_puts_the_seed_bone_on_the_arc(ui):
    bpy = ui
    rig = seed_in_pose_mode(bpy)
    bpy.context.scene.frame_set(3)
    assert bpy.ops.dqskin.slerp_pose(factor=0.5) == {"FINISHED"}
    np.testing.assert_allclose(head(bpy, rig), (0.0, 2.0, 0.0), atol=TOL)
    # the redo panel re-runs with another factor: a quarter of the half turn
    assert bpy.ops.dqskin.slerp_pose(factor=0.25) == {"FINISHED"}
    np.testing.assert_allclose(head(bpy, rig), (math.sqrt(2.0), math.sqrt(2.0), 0.0), atol=TOL)
    prop = bpy.ops.dqskin.slerp_pose.get_rna_type().properties["factor"]
    assert (prop.subtype, prop.hard_min, prop.hard_max, prop.default) == ("FACTOR", 0.0, 1.0, 0.5)


def test_slerp_pose_keys_the_pose_with_auto_keying(ui):
    bpy = ui
    from dqskin.blender import actions

    rig = seed_in_pose_mode(bpy)
    bpy.context.scene.frame_set(4)
    bpy.ops.dqskin.slerp_pose(factor=0.5)
    assert list(actions.read_bone_keys(rig, rig.animation_data.action)[SEED_BONE].frames) == [1.0, 11.0]
    bpy.context.scene.tool_settings.use_keyframe_insert_auto = True
    bpy.ops.dqskin.slerp_pose(factor=0.5)
    keys = actions.read_bone_keys(rig, rig.animation_data.action)[SEED_BONE]
    assert list(keys.frames) == [1.0, 4.0, 11.0]
    np.testing.assert_allclose(motor.apply_points(keys.motors[1], np.zeros((1, 3)))[0], (0.0, 2.0, 0.0), atol=TOL)


def test_slerp_pose_uses_each_bones_own_key_pair(ui):
    bpy = ui
    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None), ("B", (2, 0, 0), (2, 1, 0), 0.0, None)])
    a, b = rig.pose.bones
    for frame, degrees in ((1, 0.0), (5, 90.0), (9, 0.0)):
        key_pose(a, frame, (0, 0, 0), quat((0, 0, 1), degrees))
    for frame, degrees in ((1, 0.0), (9, 120.0)):
        key_pose(b, frame, (0, 0, 0), quat((0, 0, 1), degrees))
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(a), select_bone(b)
    bpy.context.scene.frame_set(6)  # A: between 5 and 9; B: between 1 and 9
    bpy.ops.dqskin.slerp_pose(factor=0.5)
    np.testing.assert_allclose(np.array(a.rotation_quaternion), quat((0, 0, 1), 45.0), atol=TOL)
    np.testing.assert_allclose(np.array(b.rotation_quaternion), quat((0, 0, 1), 60.0), atol=TOL)


# --------------------------------------------------------------------------------------------
# Bake Screw Interpolation
# --------------------------------------------------------------------------------------------
def test_bake_screw_makes_a_new_action_with_the_arc(ui, capfd):
    bpy = ui
    from dqskin.blender import actions

    rig = seed_in_pose_mode(bpy)
    original = rig.animation_data.action
    before = actions.fcurve_points(original)
    assert bpy.ops.dqskin.bake_screw(bones="SELECTED", frame_step=2, mode="LINEAR") == {"FINISHED"}
    baked = rig.animation_data.action
    assert baked != original and baked.name.startswith(original.name)
    assert "baked 1 bone(s) over frames 1-11" in capfd.readouterr().out
    points = {key[1:]: value for key, value in actions.fcurve_points(baked).items()}  # no slot before 4.4
    np.testing.assert_array_equal(points[(f'pose.bones["{SEED_BONE}"].location', 0)][0][:, 0], range(1, 12, 2))
    heads = pose_matrices(bpy, rig, (1, 5, 11))[SEED_BONE][:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(heads, axis=1), 2.0, atol=TOL)
    after = actions.fcurve_points(original)
    assert all(np.array_equal(before[k][0], after[k][0]) for k in before) and before.keys() == after.keys()


def test_the_action_a_bake_replaces_survives_saving(ui, capfd, tmp_path):
    """A probe baked with Use Baked Action on (the default) and saved: the keyed action, used by nothing any
    more, was dropped from the file, though the operator says "the original stays in the file". It now gets
    a fake user (said in the report) and is there after reopening."""
    bpy = ui
    rig = seed_in_pose_mode(bpy)
    original = rig.animation_data.action.name
    capfd.readouterr()
    assert bpy.ops.dqskin.bake_screw(bones="ALL") == {"FINISHED"}
    assert f"the original '{original}', now used by nothing, got a fake user" in capfd.readouterr().out
    path = str(tmp_path / "baked.blend")
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    assert original in bpy.data.actions and len(bpy.data.actions[original].fcurves if hasattr(
        bpy.data.actions[original], "fcurves") else bpy.data.actions[original].layers) > 0


def test_bake_screw_in_nla_tweak_mode_bakes_and_says_why_it_is_not_active(ui, capfd):
    """The add-on's own message sends a user with keys only in an NLA strip to tweak mode, where the bake then
    failed with an internal error ("AnimData.action is read-only"). It bakes, leaves the strip's action
    active and says so."""
    bpy = ui
    rig = seed_in_pose_mode(bpy)
    adt = rig.animation_data
    action = adt.action
    track = adt.nla_tracks.new()
    track.strips.new(action.name, 1, action)
    adt.action = None
    track.strips[0].select = True
    adt.use_tweak_mode = True
    assert adt.use_tweak_mode and adt.action == action
    before = set(bpy.data.actions)
    capfd.readouterr()
    assert bpy.ops.dqskin.bake_screw(bones="ALL") == {"FINISHED"}
    out = capfd.readouterr().out
    assert "not made active: the NLA is in tweak mode" in out, out
    assert adt.action == action and len(set(bpy.data.actions) - before) == 1
    from dqskin import pose

    with pytest.raises(ValueError, match="tweak mode"):
        pose.sclerp_action(rig, action, range(1, 12), assign=True)


def test_slerp_pose_at_a_key_an_importer_left_a_hair_off_the_frame(ui):
    """A probe's glTF rig had its last key at 49.9999924 (the Dope Sheet shows 50): at frame 50 Slerp Pose said
    "frame 50 is outside its keys (0.999999 to 50)". A frame within Blender's key threshold of the last key is
    at it; a frame really outside is still refused, its keys named with the digits that tell them apart."""
    bpy = ui
    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None)])
    a = rig.pose.bones[0]
    for frame, degrees in ((0.9999989, 0.0), (49.9999924, 90.0)):
        key_pose(a, frame, (0, 0, 0), quat((0, 0, 1), degrees))
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(a)
    bpy.context.scene.frame_set(50)
    assert bpy.ops.dqskin.slerp_pose(factor=0.5) == {"FINISHED"}  # (the last segment, halfway)
    np.testing.assert_allclose(np.array(a.rotation_quaternion), quat((0, 0, 1), 45.0), atol=TOL)
    bpy.context.scene.frame_set(51)
    with pytest.raises(RuntimeError, match=r"frame 51 is outside its keys \(0.9999989 to 49.99999\)"):
        bpy.ops.dqskin.slerp_pose(factor=0.5)


def test_hidden_bones_are_left_alone_whatever_their_selection(ui):
    """A probe hid a selected bone (in a hidden bone collection): Blender's own pose tools leave it, Slerp
    Pose and Bake (Selected) moved it. Now they act on the bones shown."""
    bpy = ui
    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None), ("B", (2, 0, 0), (2, 1, 0), 0.0, None),
                              ("C", (4, 0, 0), (4, 1, 0), 0.0, None)])
    a, b, c = rig.pose.bones
    for bone in (a, b, c):
        for frame, degrees in ((1, 0.0), (9, 90.0)):
            key_pose(bone, frame, (0, 0, 0), quat((0, 0, 1), degrees))
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(a), select_bone(b), select_bone(c)
    hidden = rig.data.collections.new("hidden")
    hidden.assign(b.bone)
    hidden.is_visible = False  # B: only in a hidden bone collection
    (c if "hide" in c.bl_rna.properties else c.bone).hide = True  # C: hidden itself (H)
    bpy.context.scene.frame_set(5)
    before = {pb.name: np.array(pb.rotation_quaternion) for pb in (b, c)}
    bpy.ops.dqskin.slerp_pose(factor=0.5)
    np.testing.assert_allclose(np.array(a.rotation_quaternion), quat((0, 0, 1), 45.0), atol=TOL)
    for pb in (b, c):
        np.testing.assert_array_equal(np.array(pb.rotation_quaternion), before[pb.name])
    from dqskin.blender import actions

    assert bpy.ops.dqskin.bake_screw(bones="SELECTED") == {"FINISHED"}
    keys = actions.read_bone_keys(rig, rig.animation_data.action)
    assert list(keys["A"].frames) == list(range(1, 10))
    assert list(keys["B"].frames) == list(keys["C"].frames) == [1.0, 9.0]  # their own keys, not baked


def test_bake_screw_smooth_all_bones_over_a_chosen_range(ui):
    bpy = ui
    rig = seed_in_pose_mode(bpy, select=False)
    result = bpy.ops.dqskin.bake_screw(bones="ALL", mode="SMOOTH", use_action_range=False, frame_start=1,
                                       frame_end=11, assign=True)
    assert result == {"FINISHED"}
    bpy.context.scene.frame_set(6)
    np.testing.assert_allclose(head(bpy, rig), (0.0, 2.0, 0.0), atol=TOL)


def test_operators_are_undoable(ui):
    bpy = ui
    rig = seed_in_pose_mode(bpy)
    bpy.ops.ed.undo_push(message="before")
    bpy.ops.dqskin.bake_screw("EXEC_DEFAULT", True, bones="ALL")  # True: push an undo step as the UI does
    assert len(bpy.data.actions) == 2
    bpy.ops.ed.undo()
    assert [a.name for a in bpy.data.actions] == ["seed_orbit_action"]
    assert bpy.data.objects[SEED].animation_data.action.name == "seed_orbit_action"

    rig = bpy.data.objects[SEED]
    bpy.context.scene.frame_set(3)
    location = tuple(rig.pose.bones[SEED_BONE].location)
    bpy.ops.ed.undo_push(message="before slerp")
    bpy.ops.dqskin.slerp_pose("EXEC_DEFAULT", True, factor=0.5)
    assert tuple(bpy.data.objects[SEED].pose.bones[SEED_BONE].location) != location
    bpy.ops.ed.undo()
    np.testing.assert_allclose(bpy.data.objects[SEED].pose.bones[SEED_BONE].location, location, atol=1e-7)


# --------------------------------------------------------------------------------------------
# reports
# --------------------------------------------------------------------------------------------
OPERATORS = ("slerp_pose", "bake_screw")


@pytest.mark.parametrize("op", OPERATORS)
def test_report_without_an_armature(ui, op):
    bpy = ui
    mesh = bpy.data.objects.new("Plane", bpy.data.meshes.new("Plane"))
    bpy.context.scene.collection.objects.link(mesh)
    bpy.context.view_layer.objects.active = mesh
    with pytest.raises(RuntimeError, match="Plane: .* needs an armature in Pose Mode"):
        getattr(bpy.ops.dqskin, op)()
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="No active object: .* needs an armature in Pose Mode"):
        getattr(bpy.ops.dqskin, op)()


@pytest.mark.parametrize("op", OPERATORS)
def test_report_armature_not_in_pose_mode(ui, op):
    bpy = ui
    seed_rig(bpy)
    with pytest.raises(RuntimeError, match=f"{SEED}: .* works in Pose Mode; switch to Pose Mode"):
        getattr(bpy.ops.dqskin, op)()


@pytest.mark.parametrize("op", OPERATORS)
def test_report_no_action_and_no_keys(ui, op):
    bpy = ui
    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None), ("B", (0, 1, 0), (0, 2, 0), 0.0, "A")])
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(rig.pose.bones["B"])
    with pytest.raises(RuntimeError, match="Rig: has no action; key at least two poses"):
        getattr(bpy.ops.dqskin, op)()
    key_pose(rig.pose.bones["A"], 1, (0, 0, 0), quat((0, 0, 1), 0.0))
    key_pose(rig.pose.bones["A"], 5, (0, 0, 0), quat((0, 0, 1), 40.0))
    # the selected bone B has no keyed channels
    with pytest.raises(RuntimeError, match="no keyed location, rotation or scale"):
        getattr(bpy.ops.dqskin, op)()
    select_bone(rig.pose.bones["B"], False)
    with pytest.raises(RuntimeError, match="Rig: no bones selected"):
        getattr(bpy.ops.dqskin, op)()


@pytest.mark.parametrize("op", OPERATORS)
def test_report_one_key(ui, op):
    bpy = ui
    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None)])
    key_pose(rig.pose.bones["A"], 4, (0, 0, 0), quat((0, 0, 1), 10.0))
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(rig.pose.bones["A"])
    bpy.context.scene.frame_set(4)
    with pytest.raises(RuntimeError, match="only one key"):
        getattr(bpy.ops.dqskin, op)()


def test_report_frame_outside_the_keys(ui):
    bpy = ui
    seed_in_pose_mode(bpy)
    bpy.context.scene.frame_set(20)
    with pytest.raises(RuntimeError, match=rf"{SEED}: bone '{SEED_BONE}': frame 20 is outside its keys \(1 to 11\)"):
        bpy.ops.dqskin.slerp_pose()


def test_report_bad_frame_range(ui):
    bpy = ui
    seed_in_pose_mode(bpy)
    with pytest.raises(RuntimeError, match=f"{SEED}: frame range 9 to 2 is empty"):
        bpy.ops.dqskin.bake_screw(use_action_range=False, frame_start=9, frame_end=2)


@pytest.mark.parametrize("op", OPERATORS)
def test_constraints_give_a_warning_and_the_operator_still_runs(ui, op, capfd):
    bpy = ui
    rig = seed_in_pose_mode(bpy)
    rig.pose.bones[SEED_BONE].constraints.new("LIMIT_ROTATION")
    bpy.context.scene.frame_set(3)
    capfd.readouterr()
    assert getattr(bpy.ops.dqskin, op)() == {"FINISHED"}
    assert f"{SEED_BONE} has constraints" in capfd.readouterr().out


def test_unkeyed_selected_bone_is_a_warning_when_others_are_keyed(ui, capfd):
    bpy = ui
    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None), ("B", (0, 1, 0), (0, 2, 0), 0.0, "A")])
    key_pose(rig.pose.bones["A"], 1, (0, 0, 0), quat((0, 0, 1), 0.0))
    key_pose(rig.pose.bones["A"], 5, (0, 0, 0), quat((0, 0, 1), 40.0))
    bpy.ops.object.mode_set(mode="POSE")
    select_bone(rig.pose.bones["A"]), select_bone(rig.pose.bones["B"])
    capfd.readouterr()
    assert bpy.ops.dqskin.bake_screw() == {"FINISHED"}
    assert "B not baked: no keyed location" in capfd.readouterr().out


# --------------------------------------------------------------------------------------------
# menu and panel
# --------------------------------------------------------------------------------------------
def test_pose_menu_entries_and_sub_panel(ui):
    bpy = ui
    from dqskin.ui import ops_pose

    assert ops_pose._draw_pose_menu in bpy.types.VIEW3D_MT_pose.draw._draw_funcs
    panel = bpy.types.VIEW3D_PT_dqskin_pose
    assert (panel.bl_parent_id, panel.bl_category, panel.bl_space_type) == ("VIEW3D_PT_dqskin", "DQ Skin", "VIEW_3D")
    for op in OPERATORS:
        rna = getattr(bpy.ops.dqskin, op).get_rna_type()
        assert rna.description and len(rna.description) > 40
    for cls in ops_pose.classes[:2]:
        assert cls.bl_options == {"REGISTER", "UNDO"}


# --------------------------------------------------------------------------------------------
# the logic behind the operators (dqskin.blender.actions), without an operator
# --------------------------------------------------------------------------------------------
def test_sort_bones_and_slerp_pose_without_an_operator(bpy):
    from dqskin.blender import actions

    rig = make_armature(bpy, [("A", (0, 0, 0), (0, 1, 0), 0.0, None), ("B", (0, 1, 0), (0, 2, 0), 0.0, "A"),
                              ("C", (0, 2, 0), (0, 3, 0), 0.0, "B")])
    for frame, degrees in ((1, 0.0), (9, 80.0)):
        key_pose(rig.pose.bones["A"], frame, (0, 0, 0), quat((0, 0, 1), degrees))
    key_pose(rig.pose.bones["C"], 4, (0, 0, 0), quat((0, 0, 1), 10.0))
    rig.pose.bones["A"].constraints.new("LIMIT_ROTATION")
    selection = actions.sort_bones(rig, rig.animation_data.action, ["A", "B", "C"])
    assert list(selection.keys) == ["A", "C"]
    assert (selection.unkeyed, selection.single, selection.constrained) == (["B"], ["C"], ["A"])

    before = tuple(rig.pose.bones["A"].rotation_quaternion)
    with pytest.raises(actions.ActionError, match="Rig: bone 'C' has only one key"):
        actions.slerp_pose(rig, ["A", "C"], 5, 0.5)
    assert tuple(rig.pose.bones["A"].rotation_quaternion) == before         # an error poses nothing
    with pytest.raises(actions.ActionError, match="Rig: the bones B have no keyed location"):
        actions.slerp_pose(rig, ["B"], 5, 0.5)
    report = actions.slerp_pose(rig, ["A", "B"], 5, 0.25, autokey=True)
    assert report.posed == ["A"] and report.pairs == [(1.0, 9.0)]
    assert report.warnings == ["Rig: B left as they are: no keyed location, rotation or scale",
                               "Rig: A has constraints; they still act on top of the slerped channels"]
    np.testing.assert_allclose(rig.pose.bones["A"].rotation_quaternion, quat((0, 0, 1), 20.0), atol=TOL)
    assert list(actions.read_bone_keys(rig, rig.animation_data.action, ["A"])["A"].frames) == [1.0, 5.0, 9.0]


def test_bake_screw_reads_the_keys_once(ui, monkeypatch):
    bpy = ui
    from dqskin.blender import actions

    calls = []
    read = actions.read_bone_keys
    monkeypatch.setattr(actions, "read_bone_keys", lambda *a, **k: calls.append(a[2:]) or read(*a, **k))
    seed_in_pose_mode(bpy)
    assert bpy.ops.dqskin.bake_screw(bones="ALL") == {"FINISHED"}
    assert len(calls) == 1


def test_bake_screw_from_the_ui_starts_with_the_scenes_range(ui):
    """Start and End are the scene's range, not 1-250, unless given (headless Blender runs execute for
    INVOKE_DEFAULT, so this checks execute; invoke does the same first)."""
    bpy = ui
    rig = seed_in_pose_mode(bpy)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 3, 9
    assert bpy.ops.dqskin.bake_screw("INVOKE_DEFAULT", use_action_range=False) == {"FINISHED"}
    keys = actions_keys(rig)
    assert (keys[0], keys[-1]) == (3.0, 9.0)
    # given values win over the scene's
    assert bpy.ops.dqskin.bake_screw("INVOKE_DEFAULT", use_action_range=False, frame_start=2, frame_end=4,
                                     bones="ALL") == {"FINISHED"}
    keys = actions_keys(rig)
    assert (keys[0], keys[-1]) == (2.0, 4.0)


def actions_keys(rig):
    from dqskin.blender import actions

    return list(actions.read_bone_keys(rig, rig.animation_data.action)[SEED_BONE].frames)
