# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.blender.freshness: every weight edit route is seen by the next skin(), a pose change reads nothing.

Each route edits a mesh above the old 5000-vertex limit of the per-evaluate weight check; the
next default ``skin()`` must match Blender's own modifier, and must have read the weights
exactly when the route could have changed them.
"""
import numpy as np
import pytest

from skinning_rigs import (
    TOLERANCE,
    add_armature_modifier,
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
def big(bpy, monkeypatch):
    """(arm, mesh, top vertex indices, reads): a 6000+ vertex two-bone tube, reads counted."""
    from dqskin.blender import bind

    arm, _ = two_bone_cylinder(bpy)
    verts, faces = cylinder(segments=64, rings=5000 // 64 + 16)
    verts[:, 1] *= 2.0 / verts[:, 1].max()
    mesh = make_mesh(bpy, verts, faces, name="Big")
    assert len(mesh.data.vertices) > 5000
    for name in ("b0", "b1"):
        mesh.vertex_groups.new(name=name)
    mesh.vertex_groups["b0"].add(list(range(len(verts))), 1.0, "REPLACE")
    top = np.nonzero(verts[:, 1] > 1.0)[0].tolist()
    mesh.vertex_groups["b1"].add(top, 0.5, "REPLACE")
    add_armature_modifier(mesh, arm)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    reads = []
    original = bind.read_raw_weights
    monkeypatch.setattr(bind, "read_raw_weights", lambda obj, **k: reads.append(obj.name) or original(obj, **k))
    bpy.context.view_layer.objects.active = mesh
    mesh.select_set(True)
    return arm, mesh, top, reads


def _matches_blender(bpy, mesh, method="dqs"):
    from dqskin.blender import skinning

    ours = skinning.skin(mesh, method)
    return max_error(ours, blender_result(bpy, mesh, method), rest_diagonal(mesh)) <= TOLERANCE


def _edit_mode_weight(bpy, mesh, top):
    import bmesh

    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(mesh.data)
    layer = bm.verts.layers.deform.active
    b1 = mesh.vertex_groups["b1"].index
    for v in bm.verts:
        if v.index in set(top[::2]):
            v[layer][b1] = 1.0
    bmesh.update_edit_mesh(mesh.data)
    bpy.ops.object.mode_set(mode="OBJECT")


def _data_transfer_applied(bpy, mesh, top):
    verts = np.array([v.co for v in mesh.data.vertices])
    source = make_mesh(bpy, verts, [], name="Source")
    group = source.vertex_groups.new(name="b1")
    group.add(top, 0.8, "REPLACE")
    modifier = mesh.modifiers.new("Transfer", "DATA_TRANSFER")
    modifier.object = source
    modifier.use_vert_data = True
    modifier.data_types_verts = {"VGROUP_WEIGHTS"}
    modifier.layers_vgroup_select_src = "ALL"
    modifier.layers_vgroup_select_dst = "NAME"
    bpy.ops.object.modifier_move_to_index(modifier="Transfer", index=0)
    bpy.ops.object.modifier_apply(modifier="Transfer")


def _weight_paint(bpy, mesh, top):
    bpy.ops.object.mode_set(mode="WEIGHT_PAINT")
    try:
        mesh.vertex_groups.active_index = mesh.vertex_groups["b1"].index
        assert bpy.ops.paint.weight_set() == {"FINISHED"}  # the brush weight into the active group, everywhere
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


ROUTES = {
    "VertexGroup.add": lambda bpy, mesh, top: mesh.vertex_groups["b1"].add(top, 1.0, "REPLACE"),
    "VertexGroup.remove": lambda bpy, mesh, top: mesh.vertex_groups["b0"].remove(top),
    "vertex.groups[i].weight": lambda bpy, mesh, top: setattr(mesh.data.vertices[top[0]].groups[1], "weight", 0.1),
    "Edit Mode round trip": _edit_mode_weight,
    "Weight Paint": _weight_paint,
    "Data Transfer applied": _data_transfer_applied,
    "vertex_group_normalize_all": lambda bpy, mesh, top: (
        mesh.vertex_groups["b1"].add(top, 1.0, "REPLACE"), bpy.ops.object.vertex_group_normalize_all()),
    "vertex_group_clean": lambda bpy, mesh, top: bpy.ops.object.vertex_group_clean(
        group_select_mode="ALL", limit=0.75),
    "vertex_group_levels": lambda bpy, mesh, top: bpy.ops.object.vertex_group_levels(
        group_select_mode="ALL", offset=-0.4),
    "vertex_group_limit_total": lambda bpy, mesh, top: bpy.ops.object.vertex_group_limit_total(limit=1),
    "vertex_group_invert": lambda bpy, mesh, top: (
        setattr(mesh.vertex_groups, "active_index", mesh.vertex_groups["b1"].index),
        bpy.ops.object.vertex_group_invert()),
    "bone group renamed": lambda bpy, mesh, top: setattr(mesh.vertex_groups["b0"], "name", "b1x"),
    "bone group removed": lambda bpy, mesh, top: mesh.vertex_groups.remove(mesh.vertex_groups["b0"]),
}


@pytest.mark.parametrize("route", list(ROUTES))
def test_each_weight_edit_route_is_seen_by_the_next_skin(bpy, big, route):
    from dqskin.blender import skinning

    arm, mesh, top, reads = big
    before = skinning.skin(mesh, "dqs")
    assert _matches_blender(bpy, mesh)
    skinning.skin(mesh, "dqs")  # the reference toggled modifier settings: that tags the Mesh too
    n = len(reads)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 70))  # a pose change reads no weights
    skinning.skin(mesh, "dqs")
    assert len(reads) == n
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    ROUTES[route](bpy, mesh, top)
    if route == "bone group removed":
        mesh.vertex_groups["b1"].add(list(range(len(mesh.data.vertices))), 1.0, "REPLACE")
    after = skinning.skin(mesh, "dqs")
    assert len(reads) > n
    assert np.abs(after - before).max() > 1e-4  # the edit changed the deformation ...
    assert _matches_blender(bpy, mesh)  # ... and skin() follows it


def test_a_group_naming_no_bone_does_not_rebind(bpy, big):
    """The Blend method's own factor group: created, filled, blended with; no new bind."""
    from dqskin.blender import skinning

    arm, mesh, top, reads = big
    skinner = skinning.Skinner(mesh, "blend", blend_group="factor")
    factor = mesh.vertex_groups.new(name="factor")
    factor.add(list(range(len(mesh.data.vertices))), 0.0, "REPLACE")  # all LBS
    lbs = skinner.evaluate()
    np.testing.assert_allclose(lbs, skinning.skin(mesh, "lbs"), atol=1e-5)
    factor.add(list(range(len(mesh.data.vertices))), 1.0, "REPLACE")  # all DQS: read, no rebind
    dqs = skinner.evaluate()
    assert skinner.rebind_count == 1
    np.testing.assert_allclose(dqs, skinning.skin(mesh, "dqs"), atol=1e-5)
    mesh.vertex_groups.new(name="another")  # appended, empty: nothing read
    n = len(reads)
    skinner.evaluate()
    assert len(reads) == n and skinner.rebind_count == 1


def test_an_edit_before_frame_set_is_seen(bpy, big):
    """frame_set evaluates the edit without depsgraph_update_post: frame_change_post sees it."""
    from dqskin.blender import skinning

    arm, mesh, top, reads = big
    skinning.skin(mesh, "lbs")
    mesh.vertex_groups["b1"].add(top, 1.0, "REPLACE")
    bpy.context.scene.frame_set(2)
    assert _matches_blender(bpy, mesh, "lbs")


def test_handlers_install_on_first_use_and_go_on_unwatch(bpy, big):
    from dqskin.blender import freshness, skinning

    arm, mesh, top, reads = big
    freshness.unwatch()
    assert not freshness.is_watching()
    skinning.skin(mesh, "lbs")  # a plain script, no dqskin.register()
    assert freshness.is_watching()
    n = len(reads)
    freshness.unwatch()
    freshness.watch()  # edits made meanwhile are unknown: the next call re-reads
    skinning.skin(mesh, "lbs")
    assert len(reads) == n + 1
