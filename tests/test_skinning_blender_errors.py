# SPDX-License-Identifier: GPL-3.0-or-later
"""Bad input to the bridge: each gives a SkinningError naming the object and what to do."""
import math

import numpy as np
import pytest

from skinning_rigs import (
    TOLERANCE,
    add_armature_modifier,
    armature_modifier,
    axis_angle,
    blender_result,
    cylinder,
    make_mesh,
    max_error,
    rest_diagonal,
    set_pose,
    two_bone_cylinder,
)


@pytest.fixture
def skinning(bpy):
    from dqskin.blender import skinning

    return skinning


def test_error_type_is_a_value_error(skinning):
    assert issubclass(skinning.SkinningError, ValueError)


def test_mesh_without_armature(bpy, skinning):
    verts, faces = cylinder()
    mesh = make_mesh(bpy, verts, faces, name="Lonely")
    with pytest.raises(skinning.SkinningError, match="Lonely: no armature.*Armature modifier"):
        skinning.skin(mesh)
    mod = mesh.modifiers.new("Armature", "ARMATURE")  # a modifier without its object
    with pytest.raises(skinning.SkinningError, match="Lonely: no armature.*set its Object"):
        skinning.skin(mesh)
    assert mod


def test_not_a_mesh(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    with pytest.raises(skinning.SkinningError, match="Armature: not a mesh"):
        skinning.skin(arm)


def test_a_deleted_object_is_a_skinning_error(bpy, skinning):
    """A script kept a reference to an object it then deleted: skin() raised a raw ReferenceError (a probe)."""
    import dqskin

    arm, mesh = two_bone_cylinder(bpy)
    skinning.skin(mesh)  # (a Skinner cached for it)
    bpy.data.objects.remove(mesh)
    for call in (dqskin.skin, dqskin.skin_normals):
        with pytest.raises(skinning.SkinningError, match="the object was deleted"):
            call(mesh)


def test_mesh_without_vertex_groups(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.vertex_groups.clear()
    with pytest.raises(skinning.SkinningError, match="Mesh: the mesh has no vertex groups"):
        skinning.skin(mesh)


def test_no_group_names_a_deforming_bone(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.vertex_groups["b0"].name = "left"
    mesh.vertex_groups["b1"].name = "right"
    with pytest.raises(skinning.SkinningError,
                       match="Mesh: none of its 2 vertex groups names a deforming bone of 'Armature'"):
        skinning.skin(mesh)
    mesh.vertex_groups["left"].name = "b0"  # names a bone, but one that does not deform
    arm.data.bones["b0"].use_deform = False
    with pytest.raises(skinning.SkinningError, match="deforming bone"):
        skinning.skin(mesh)


def test_groups_naming_no_bone_are_ignored(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    pin = mesh.vertex_groups.new(name="pin")
    pin.add(list(range(len(mesh.data.vertices))), 1.0, "REPLACE")
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 50))
    bpy.context.view_layer.update()
    for method in ("lbs", "dqs"):
        err = max_error(skinning.skin(mesh, method), blender_result(bpy, mesh, method), rest_diagonal(mesh))
        assert err <= TOLERANCE


def test_nan_in_a_bone_matrix(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", scale=(math.nan, 1.0, 1.0))  # (Blender itself drops a NaN location)
    bpy.context.view_layer.update()
    with pytest.raises(skinning.SkinningError, match="Armature: bone 'b1' has a non-finite pose matrix"):
        skinning.skin(mesh)


def test_nan_weight(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.vertex_groups["b0"].add([0], math.nan, "REPLACE")
    stored = mesh.data.vertices[0].groups[0].weight
    if not math.isnan(stored):
        pytest.skip(f"Blender stored {stored} for a NaN weight: it cannot reach the bridge")
    with pytest.raises(skinning.SkinningError, match="Mesh: its weights are unusable"):
        skinning.skin(mesh)


def test_zero_object_scale(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.scale = (0.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(skinning.SkinningError, match="Mesh: .*zero scale"):
        skinning.skin(mesh)


def test_changed_mesh_is_rebound_never_deformed_stale(bpy, skinning):
    """A new vertex (and its weight) after the bind: the Skinner rebinds by itself."""
    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    skinner = skinning.Skinner(mesh, "lbs", weight_check="never")
    first = skinner.evaluate()
    mesh.data.vertices.add(1)
    mesh.data.vertices[-1].co = (0.0, 1.8, 0.0)
    mesh.vertex_groups["b1"].add([len(mesh.data.vertices) - 1], 1.0, "REPLACE")
    mesh.data.update()
    second = skinner.evaluate()
    assert skinner.rebind_count == 2
    assert second.shape[0] == first.shape[0] + 1
    err = max_error(second, blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh))
    assert err <= TOLERANCE


def test_several_armature_modifiers(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    add_armature_modifier(mesh, arm)
    # Two plain modifiers: the second deforms the first one's result again (stacks: test_production).
    with pytest.raises(skinning.SkinningError, match="Mesh: Armature modifier 'Armature.001' deforms the result"):
        skinning.skin(mesh)


@pytest.mark.parametrize(
    "setting, value, message",
    [
        ("use_vertex_groups", False, "does not use vertex groups"),
    ],
)
def test_unsupported_modifier_settings(bpy, skinning, setting, value, message):
    arm, mesh = two_bone_cylinder(bpy)
    setattr(armature_modifier(mesh), setting, value)
    with pytest.raises(skinning.SkinningError, match=f"Mesh: .*{message}"):
        skinning.skin(mesh)


def test_modifier_above_the_armature_modifier(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.modifiers.new("Wave", "WAVE")
    bpy.ops.object.select_all(action="DESELECT")
    bpy.context.view_layer.objects.active = mesh
    with bpy.context.temp_override(object=mesh):
        bpy.ops.object.modifier_move_to_index(modifier="Wave", index=0)
    assert mesh.modifiers[0].type == "WAVE"
    with pytest.raises(skinning.SkinningError, match="Mesh: modifiers above the Armature modifier \\('Wave'\\)"):
        skinning.skin(mesh)
    mesh.modifiers["Wave"].show_viewport = False  # a disabled one changes nothing
    assert skinning.skin(mesh).shape == (len(mesh.data.vertices), 3)


def test_envelope_multiply_refused_bbones_skinned(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    arm.data.bones["b1"].bbone_segments = 4  # skinned as Blender does (tests/test_production.py)
    assert np.isfinite(skinning.skin(mesh)).all()
    arm.data.bones["b0"].use_envelope_multiply = True
    with pytest.raises(skinning.SkinningError, match="Armature: bone 'b0' multiplies"):
        skinning.skin(mesh)


def test_absolute_and_pinned_shape_keys(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.shape_key_add(name="Basis")
    mesh.shape_key_add(name="Key 1")
    mesh.show_only_shape_key = True
    with pytest.raises(skinning.SkinningError, match="Mesh: 'Shape Key Lock'"):
        skinning.skin(mesh)
    mesh.show_only_shape_key = False
    mesh.data.shape_keys.use_relative = False
    with pytest.raises(skinning.SkinningError, match="Mesh: absolute shape keys"):
        skinning.skin(mesh)


def test_edit_mode(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    bpy.context.view_layer.objects.active = mesh
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        with pytest.raises(skinning.SkinningError, match="Mesh: .*Edit Mode"):
            skinning.skin(mesh)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_unknown_method(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    with pytest.raises(ValueError, match="method"):
        skinning.skin(mesh, "slerp")


@pytest.mark.parametrize("degrees", [180.0])
def test_half_turn_matches_blender(bpy, skinning, degrees):
    """At exactly 180° of relative rotation Blender's DQS sits on its discontinuity (the
    hemisphere of q = (0, n) is decided by rounding). We compute the same canonical
    quaternion (w >= 0, as mat4_to_dquat) and the same sign rule, so we land on the same
    side as Blender; this test records that it does."""
    arm, mesh = two_bone_cylinder(bpy, segments=16, rings=11)
    set_pose(arm, "b1", quaternion=axis_angle((0, 1, 0), degrees))
    bpy.context.view_layer.update()
    diag = rest_diagonal(mesh)
    for method in ("lbs", "dqs"):
        err = max_error(skinning.skin(mesh, method), blender_result(bpy, mesh, method), diag)
        assert err <= TOLERANCE, (method, err)


def test_legacy_armature_parent_type(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    mesh.parent = arm
    mesh.parent_type = "ARMATURE"
    with pytest.raises(skinning.SkinningError, match="Mesh: deformed through the legacy 'Armature' parent"):
        skinning.skin(mesh)


def test_groups_without_any_weight_leave_the_mesh_at_rest(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    everything = list(range(len(mesh.data.vertices)))
    for name in ("b0", "b1"):
        mesh.vertex_groups[name].remove(everything)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    bpy.context.view_layer.update()
    for method in ("lbs", "dqs"):
        ours = skinning.skin(mesh, method)
        np.testing.assert_array_equal(ours, blender_result(bpy, mesh, method))


# The old per-evaluate weight check stopped at this many vertices; the meshes below are larger.
OLD_FULL_CHECK_VERTICES = 5000


def test_large_mesh_weight_edits_policy(bpy, skinning):
    """Above the old 5000-vertex limit, a script's weight edit in Object Mode is seen by the next
    evaluate (the Mesh was updated), in Weight Paint mode too; a pose change alone reads nothing;
    rebind() still forces a read; weight_check="always" reads on every evaluate."""
    arm, _ = two_bone_cylinder(bpy)
    verts, faces = cylinder(segments=64, rings=OLD_FULL_CHECK_VERTICES // 64 + 2)
    verts[:, 1] *= 2.0 / verts[:, 1].max()
    mesh = make_mesh(bpy, verts, faces, name="Big")
    for name in ("b0", "b1"):
        mesh.vertex_groups.new(name=name)
    top = np.nonzero(verts[:, 1] > 1.0)[0].tolist()
    mesh.vertex_groups["b0"].add(list(range(len(verts))), 1.0, "REPLACE")
    add_armature_modifier(mesh, arm)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    skinner = skinning.Skinner(mesh, "lbs")
    skinner.evaluate()
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 50))
    skinner.evaluate()
    assert skinner.rebind_count == 1  # a pose change is not a weight edit
    mesh.vertex_groups["b1"].add(top[: len(top) // 2], 1.0, "REPLACE")  # weights only
    result = skinner.evaluate()
    assert skinner.rebind_count == 2  # seen, in Object Mode, without rebind()
    assert max_error(result, blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh)) <= TOLERANCE
    skinner.rebind()
    assert skinner.rebind_count == 3
    bpy.context.view_layer.objects.active = mesh
    bpy.ops.object.mode_set(mode="WEIGHT_PAINT")
    try:
        mesh.vertex_groups["b1"].add(top, 1.0, "REPLACE")  # as a paint stroke would
        result = skinner.evaluate()
        assert skinner.rebind_count == 4
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    err = max_error(result, blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh))
    assert err <= TOLERANCE
    always = skinning.Skinner(mesh, "lbs", weight_check="always")
    always.evaluate()
    mesh.vertex_groups["b1"].remove(top)
    always.evaluate()
    assert always.rebind_count == 2


def _big_two_bone_mesh(bpy, skinning, arm):
    verts, faces = cylinder(segments=64, rings=OLD_FULL_CHECK_VERTICES // 64 + 2)
    verts[:, 1] *= 2.0 / verts[:, 1].max()
    mesh = make_mesh(bpy, verts, faces, name="Big")
    for name in ("b0", "b1"):
        mesh.vertex_groups.new(name=name)
    mesh.vertex_groups["b0"].add(list(range(len(verts))), 1.0, "REPLACE")
    add_armature_modifier(mesh, arm)
    return mesh, np.nonzero(verts[:, 1] > 1.0)[0].tolist()


def test_skin_never_uses_stale_weights_by_default(bpy, skinning):
    """On a mesh above the old 5000-vertex limit, weights edited by a script in Object Mode are
    seen by the next skin() call without a rebind() (the default weight_check="auto")."""
    arm, _ = two_bone_cylinder(bpy)
    mesh, top = _big_two_bone_mesh(bpy, skinning, arm)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    before = skinning.skin(mesh, "dqs")
    mesh.vertex_groups["b1"].add(top, 1.0, "REPLACE")  # weights only, Object Mode
    mesh.vertex_groups["b0"].remove(top)
    after = skinning.skin(mesh, "dqs")
    assert np.abs(after - before).max() > 0.05
    assert max_error(after, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE


def test_skin_reads_weights_once_per_change_on_large_meshes(bpy, skinning, monkeypatch):
    """skin(): on a large mesh the weights are read at the first call only, and again after an
    edit of the weights (Object Mode script, Weight Paint) or a bone group's change; a group
    that names no bone (the Blend method's factor group) reads nothing; rebind() re-reads."""
    from dqskin.blender import bind

    arm, _ = two_bone_cylinder(bpy)
    mesh, top = _big_two_bone_mesh(bpy, skinning, arm)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    reads = []
    original = bind.read_raw_weights
    monkeypatch.setattr(bind, "read_raw_weights", lambda obj: reads.append(obj.name) or original(obj))
    auto = dict(weight_check="auto")
    skinning.skin(mesh, "lbs", **auto)
    skinning.skin(mesh, "lbs", **auto)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 40))
    skinning.skin(mesh, "lbs", **auto)
    assert len(reads) == 1
    mesh.vertex_groups.new(name="extra")  # names no bone: cannot change the deformation
    skinning.skin(mesh, "lbs", **auto)
    assert len(reads) == 1
    mesh.vertex_groups["b1"].add(top, 1.0, "REPLACE")  # weights only, Object Mode
    result = skinning.skin(mesh, "lbs", **auto)
    assert len(reads) == 2  # seen: the Mesh was updated
    assert max_error(result, blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh)) <= TOLERANCE
    skinning.rebind(mesh)
    result = skinning.skin(mesh, "lbs", **auto)
    assert len(reads) == 3
    assert max_error(result, blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh)) <= TOLERANCE
    bpy.context.view_layer.objects.active = mesh
    bpy.ops.object.mode_set(mode="WEIGHT_PAINT")
    try:
        mesh.vertex_groups["b1"].remove(top[: len(top) // 2])  # as a paint stroke would
        result = skinning.skin(mesh, "lbs")
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert max_error(result, blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh)) <= TOLERANCE


def test_skin_sees_weight_edits_on_small_meshes(bpy, skinning):
    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    before = skinning.skin(mesh, "dqs")
    mesh.vertex_groups["b1"].add(list(range(12)), 1.0, "REPLACE")  # the bottom ring, via the API
    after = skinning.skin(mesh, "dqs")
    assert np.abs(after - before).max() > 0.05
    assert max_error(after, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE
