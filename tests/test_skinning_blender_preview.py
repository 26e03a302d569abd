# SPDX-License-Identifier: GPL-3.0-or-later
"""Preview objects: own mesh copies showing a method's result; the source is never touched."""
import numpy as np
import pytest

from skinning_rigs import (
    TOLERANCE,
    axis_angle,
    blender_result,
    max_error,
    rest_diagonal,
    set_pose,
    two_bone_cylinder,
)


def co_of(mesh_data):
    points = mesh_data.vertices if hasattr(mesh_data, "vertices") else mesh_data.data
    co = np.empty(len(points) * 3, dtype=np.float32)
    points.foreach_get("co", co)
    return co.reshape(-1, 3)


def snapshot(mesh_obj):
    """Everything of the user's mesh a preview could disturb."""
    mesh = mesh_obj.data
    keys = mesh.shape_keys
    return {
        "co": co_of(mesh),
        "keys": None if keys is None else [co_of(kb) for kb in keys.key_blocks],
        "name": mesh.name,
        "modifiers": [(m.name, m.type, m.show_viewport) for m in mesh_obj.modifiers],
        "groups": [g.name for g in mesh_obj.vertex_groups],
        "matrix": np.array(mesh_obj.matrix_world),
    }


def assert_same(before, after):
    np.testing.assert_array_equal(before["co"], after["co"])
    if before["keys"] is None:
        assert after["keys"] is None
    else:
        for a, b in zip(before["keys"], after["keys"]):
            np.testing.assert_array_equal(a, b)
    for key in ("name", "modifiers", "groups"):
        assert before[key] == after[key]
    np.testing.assert_array_equal(before["matrix"], after["matrix"])


@pytest.mark.parametrize("method", ["lbs", "dqs"])
def test_preview_shows_the_result_and_never_touches_the_source(bpy, method):
    from dqskin.blender import preview

    arm, mesh = two_bone_cylinder(bpy)
    mesh.parent = arm  # previews follow the same parent
    mesh.shape_key_add(name="Basis")
    set_pose(arm, "b1", quaternion=axis_angle((0, 1, 0), 120))
    bpy.context.view_layer.update()
    before = snapshot(mesh)

    shown = preview.create_preview(mesh, method)
    assert shown.data != mesh.data and shown.data.users == 1
    assert shown.data.shape_keys is None and len(shown.modifiers) == 0
    assert shown.parent == arm
    bpy.context.view_layer.update()
    np.testing.assert_allclose(np.array(shown.matrix_world), np.array(mesh.matrix_world), atol=1e-6)
    diag = rest_diagonal(mesh)
    assert max_error(co_of(shown.data), blender_result(bpy, mesh, method), diag) <= TOLERANCE

    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 80))
    bpy.context.view_layer.update()
    preview.update_preview(shown)
    assert max_error(co_of(shown.data), blender_result(bpy, mesh, method), diag) <= TOLERANCE
    assert_same(before, snapshot(mesh))

    preview.remove_preview(shown)
    assert_same(before, snapshot(mesh))
    assert preview.find_previews(mesh) == []


def test_preview_offset_moves_it_beside_the_source(bpy):
    from dqskin.blender import preview

    arm, mesh = two_bone_cylinder(bpy)
    shown = preview.create_preview(mesh, "dqs", name="Beside", location_offset=(3.0, 0.0, 0.0))
    bpy.context.view_layer.update()
    assert shown.name == "Beside"
    delta = np.array(shown.matrix_world.translation) - np.array(mesh.matrix_world.translation)
    np.testing.assert_allclose(delta, (3.0, 0.0, 0.0), atol=1e-6)
    preview.update_preview(shown)  # the offset is kept
    bpy.context.view_layer.update()
    delta = np.array(shown.matrix_world.translation) - np.array(mesh.matrix_world.translation)
    np.testing.assert_allclose(delta, (3.0, 0.0, 0.0), atol=1e-6)


def test_previews_are_found_again_after_save_and_reload(bpy, tmp_path):
    from dqskin.blender import preview

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 45))
    made = {preview.create_preview(mesh, m).name for m in ("lbs", "dqs")}
    assert {p.name for p in preview.find_previews(mesh)} == made
    path = tmp_path / "previews.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert bpy.data.objects.get("Mesh") is None
    bpy.ops.wm.open_mainfile(filepath=str(path))
    mesh = bpy.data.objects["Mesh"]
    mesh.name = "Renamed"  # the tag is an ID pointer: renames do not lose it
    found = preview.find_previews(mesh)
    assert {p.name for p in found} == made
    assert {p["dqskin_preview_method"] for p in found} == {"lbs", "dqs"}
    for p in found:
        preview.update_preview(p)
        err = max_error(co_of(p.data), blender_result(bpy, mesh, p["dqskin_preview_method"]), rest_diagonal(mesh))
        assert err <= TOLERANCE


def test_preview_follows_a_changed_vertex_count(bpy):
    from dqskin.blender import preview

    arm, mesh = two_bone_cylinder(bpy)
    shown = preview.create_preview(mesh, "lbs")
    mesh.data.vertices.add(2)
    for v in mesh.data.vertices[-2:]:
        mesh.vertex_groups["b0"].add([v.index], 1.0, "REPLACE")
    mesh.data.update()
    preview.update_preview(shown)
    assert len(shown.data.vertices) == len(mesh.data.vertices)


def test_preview_refuses_what_is_not_a_preview(bpy):
    from dqskin.blender import preview, skinning

    arm, mesh = two_bone_cylinder(bpy)
    assert not preview.is_preview(mesh)
    with pytest.raises(skinning.SkinningError, match="Mesh: not a dqskin preview"):
        preview.remove_preview(mesh)
    with pytest.raises(skinning.SkinningError, match="Mesh: not a dqskin preview"):
        preview.update_preview(mesh)
    assert bpy.data.objects.get("Mesh") is not None


def test_write_positions_checks_its_input(bpy):
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    n = len(mesh.data.vertices)
    target = mesh.data.copy()
    with pytest.raises(ValueError, match="shape"):
        skinning.write_positions(target, np.zeros((n - 1, 3)))
    bad = np.zeros((n, 3))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        skinning.write_positions(target, bad)
    skinning.write_positions(target, np.ones((n, 3)))
    np.testing.assert_array_equal(co_of(target), 1.0)


def test_preview_of_a_deleted_source_says_so_and_can_be_removed(bpy):
    from dqskin.blender import preview, skinning

    arm, mesh = two_bone_cylinder(bpy)
    shown = preview.create_preview(mesh, "dqs", name="Orphan")
    bpy.data.objects.remove(mesh)
    with pytest.raises(skinning.SkinningError, match="Orphan: the mesh this preview showed no longer exists"):
        preview.update_preview(shown)
    preview.remove_preview(shown)
    assert bpy.data.objects.get("Orphan") is None


def _count_weight_reads(monkeypatch):
    from dqskin.blender import bind

    reads = []
    original = bind.read_raw_weights
    monkeypatch.setattr(bind, "read_raw_weights", lambda obj: reads.append(obj.name) or original(obj))
    return reads


def test_a_preview_reads_the_weights_once_or_not_at_all(bpy, monkeypatch):
    """create_preview binds once (its own Skinner, no separate skin()); a Bind passed in or
    handed over by share_bind (the Bind operator's read) is used without a read."""
    from dqskin.blender import bind, preview

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    bpy.context.view_layer.update()
    reads = _count_weight_reads(monkeypatch)
    first = preview.create_preview(mesh, "dqs")
    preview.update_preview(first)
    assert len(reads) == 1  # the bind; the update reads nothing (no edit since)
    assert max_error(co_of(first.data), blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE

    read = bind.read_bind(mesh)
    reads.clear()
    second = preview.create_preview(mesh, "lbs", bind=read)
    assert reads == []
    assert max_error(co_of(second.data), blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh)) <= TOLERANCE

    preview.share_bind(mesh, read)  # what the Bind operator does with its read
    assert preview.preview_skinner(first).bind is read
    preview.update_preview(first)
    assert reads == []
    third = preview.create_preview(mesh, "lbs")  # e.g. the live preview turned on later
    assert preview.preview_skinner(third).bind is read
    assert preview.preview_skinner(third).rebind_count == 0
    assert len(reads) == 1  # a bind read a while ago: its weights checked once


def test_a_shared_bind_that_no_longer_fits_is_read_again(bpy):
    from dqskin.blender import bind, preview

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    preview.share_bind(mesh, bind.read_bind(mesh))
    mesh.vertex_groups["b1"].add(list(range(12)), 1.0, "REPLACE")  # weights changed since
    shown = preview.create_preview(mesh, "dqs")
    assert preview.preview_skinner(shown).rebind_count == 1
    assert max_error(co_of(shown.data), blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE
