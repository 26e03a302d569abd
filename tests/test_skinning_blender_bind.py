# SPDX-License-Identifier: GPL-3.0-or-later
"""The bridge's reading of Blender data: bone matrices and binds, checked against Blender.

These tests need no skinning kernel: a four-line LBS (the formula of Blender's modifier)
applied to the bridge's matrices and bind must reproduce Blender's modifier with Preserve
Volume off, which checks the spaces and the weight mapping on their own.
"""

import numpy as np
import pytest

from skinning_rigs import (
    TOLERANCE,
    add_armature_modifier,
    assign_weights,
    axis_angle,
    blender_result,
    make_armature,
    make_mesh,
    max_error,
    rest_diagonal,
    set_pose,
    two_bone_cylinder,
    cylinder,
)


def tiny_lbs(points, indices, weights, deform):
    """Blender's LBS: p + Σ w (M p − p) / Σ w, vertices with Σ w <= 1e-4 unchanged."""
    hom = np.c_[points.astype(np.float64), np.ones(len(points))]
    moved = np.einsum("nkij,nj->nki", deform[indices], hom)[..., :3] - points[:, None, :]
    total = weights.sum(axis=1)
    delta = (weights[..., None] * moved).sum(axis=1) / np.where(total > 1e-4, total, 1.0)[:, None]
    return np.where((total > 1e-4)[:, None], points + delta, points)


def rest_co(mesh_obj):
    co = np.empty(len(mesh_obj.data.vertices) * 3, dtype=np.float32)
    mesh_obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _matrix(bpy, loc, rot_deg, scale):
    from mathutils import Euler, Matrix

    rot = Euler([np.radians(a) for a in rot_deg]).to_matrix().to_4x4()
    return Matrix.Translation(loc) @ rot @ Matrix.Diagonal((*scale, 1.0))


@pytest.mark.parametrize(
    "mesh_tf, arm_tf",
    [
        (None, None),
        (((1, 2, 3), (20, 30, 40), (1, 1, 1)), ((-2, 0.5, 1), (-35, 10, 80), (1, 1, 1))),
        (((1, 2, 3), (20, 30, 40), (1.5, 0.5, 2.0)), ((-2, 0.5, 1), (-35, 10, 80), (0.7, 1.3, 1.1))),
    ],
    ids=["identity", "rigid-transforms", "scaled-transforms"],
)
@pytest.mark.parametrize("space", ["mesh", "armature"])
def test_deform_matrices_reproduce_blender_lbs(bpy, mesh_tf, arm_tf, space):
    from dqskin.blender import armature, bind

    mesh_m = _matrix(bpy, *mesh_tf) if mesh_tf else None
    arm_m = _matrix(bpy, *arm_tf) if arm_tf else None
    arm, mesh = two_bone_cylinder(bpy, mesh_matrix=mesh_m, arm_matrix=arm_m)
    set_pose(arm, "b0", quaternion=axis_angle((1, 0, 0.3), 25), location=(0.1, 0, 0.2))
    set_pose(arm, "b1", quaternion=axis_angle((0.2, 1, 0), 70), scale=(1.2, 0.8, 1.1))
    bpy.context.view_layer.update()

    b = bind.read_bind(mesh)
    deform, rest = armature.deform_matrices(arm, mesh, b.bone_names, space=space)
    assert deform.shape == rest.shape == (2, 4, 4)
    points = rest_co(mesh)
    if space == "armature":
        premat = armature.target_to_armature(arm, mesh)
        arm_pts = points @ premat[:3, :3].T + premat[:3, 3]
        moved = tiny_lbs(arm_pts, b.indices, b.weights, deform)
        post = np.linalg.inv(premat)
        ours = moved @ post[:3, :3].T + post[:3, 3]
    else:
        ours = tiny_lbs(points, b.indices, b.weights, deform)
    err = max_error(ours.astype(np.float32), blender_result(bpy, mesh, "lbs"), rest_diagonal(mesh))
    assert err <= TOLERANCE, err


def test_rest_matrices_are_bone_matrix_local(bpy):
    from dqskin.blender import armature

    arm, mesh = two_bone_cylinder(bpy)
    _, rest = armature.deform_matrices(arm, mesh, ["b1", "b0"], space="armature")
    for i, name in enumerate(["b1", "b0"]):
        np.testing.assert_allclose(rest[i], np.array(arm.data.bones[name].matrix_local), atol=1e-6)


def test_non_deforming_bones_are_ignored(bpy):
    from dqskin.blender import armature, bind

    arm, mesh = two_bone_cylinder(bpy)
    arm.data.bones["b1"].use_deform = False
    assert armature.deforming_bone_names(arm) == ("b0",)
    b = bind.read_bind(mesh)
    assert b.bone_names == ("b0",)
    # Vertices weighted only to b1 now have no influence at all.
    top = rest_co(mesh)[:, 1] >= 1.5
    assert (b.weights[top] == 0).all()


def test_bind_keeps_each_vertex_group_order(bpy):
    """Slot j of a vertex is its j-th non-zero bone entry, whatever the group order."""
    from dqskin.blender import bind

    arm = make_armature(
        bpy, [(f"b{i}", (i, 0, 0), (i, 1, 0), 0.0, None) for i in range(4)]
    )
    verts, faces = cylinder(segments=4, rings=3)
    mesh = make_mesh(bpy, verts, faces)
    mesh.vertex_groups.new(name="mask")  # names no bone: ignored
    rng = np.random.default_rng(3)
    n = len(verts)
    order = np.argsort(rng.random((n, 4)), axis=1)
    w = rng.uniform(0.1, 0.9, (n, 4)).astype(np.float32)
    w[::3, 2] = 0.0  # zero weights leave no slot
    assign_weights(mesh, [f"b{i}" for i in range(4)], order, w)
    mesh.vertex_groups["mask"].add(list(range(n)), 0.5, "REPLACE")
    add_armature_modifier(mesh, arm)
    b = bind.read_bind(mesh)
    assert b.indices.dtype == np.int32 and b.weights.dtype == np.float32
    assert b.bone_names == ("b0", "b1", "b2", "b3")
    assert b.indices.shape == (n, 4)
    for v in range(n):
        keep = w[v] > 0
        expect_i, expect_w = order[v][keep], w[v][keep]
        assert list(b.indices[v, : len(expect_i)]) == list(expect_i)
        np.testing.assert_allclose(b.weights[v, : len(expect_w)], expect_w, rtol=1e-6)
        assert (b.weights[v, len(expect_w):] == 0).all()
    np.testing.assert_allclose(b.group_weight("mask"), 0.5)
    assert b.group_weight("no such group") is None


def test_signature_sees_each_kind_of_change(bpy):
    """The bind's signature: the cheap part sees bone groups, deforming bones and the vertex
    count; the CRC sees a weight; a group naming no bone changes neither."""
    from dqskin.blender import bind

    arm, mesh = two_bone_cylinder(bpy)
    b = bind.read_bind(mesh)
    assert bind.signature(mesh, arm) == b.signature
    mesh.vertex_groups["b0"].add([0], 0.25, "REPLACE")  # one weight
    assert bind.signature(mesh, arm) != b.signature
    assert bind.cheap_signature(mesh, arm) == b.signature[:-1]  # the cheap check cannot see it
    b = bind.read_bind(mesh)
    extra = mesh.vertex_groups.new(name="extra")  # names no bone
    extra.add([0, 1], 1.0, "REPLACE")
    assert bind.signature(mesh, arm) == b.signature
    mesh.vertex_groups["b0"].name = "b0 renamed"  # a bone's group
    assert bind.cheap_signature(mesh, arm) != b.signature[:-1]
    mesh.vertex_groups["b0 renamed"].name = "b0"
    arm.data.bones["b1"].use_deform = False  # the armature's deforming bones
    assert bind.cheap_signature(mesh, arm) != b.signature[:-1]
    arm.data.bones["b1"].use_deform = True
    mesh.data.vertices.add(1)  # the vertex count
    assert bind.cheap_signature(mesh, arm) != b.signature[:-1]


def test_bind_of_a_large_grid_with_four_influences(bpy):
    """A 40k-vertex grid, 4 influences each: the dense arrays have the right shape and weights.
    (How long binds take is measured by scripts/bench_skinning.py, not asserted here.)"""
    from dqskin.blender import bind

    arm = make_armature(bpy, [(f"b{i}", (i, 0, 0), (i, 1, 0), 0.0, None) for i in range(8)])
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=200, y_subdivisions=200, size=2)
    mesh = bpy.context.object
    n = len(mesh.data.vertices)
    assert n >= 40000
    for i in range(8):
        g = mesh.vertex_groups.new(name=f"b{i}")
        for slot in range(4):
            g.add(list(range((i + slot) % 8, n, 8)), 0.25, "REPLACE")
    add_armature_modifier(mesh, arm)
    b = bind.read_bind(mesh)
    assert b.indices.shape == (n, 4)
    np.testing.assert_allclose(b.weights.sum(axis=1), 1.0)
    # vertex v is in groups (v - slot) % 8 for slot 0..3, i.e. bones v%8, v%8-1, ... (mod 8)
    v = np.arange(n)
    expected = {frozenset(((v_ - s) % 8) for s in range(4)) for v_ in v[:16]}
    assert {frozenset(row) for row in b.indices[:16].tolist()} == expected


def test_read_bind_reports_progress_per_chunk(bpy, monkeypatch):
    from dqskin.blender import bind as bind_mod

    arm, mesh = two_bone_cylinder(bpy)  # 12 x 9 = 108 vertices
    monkeypatch.setattr(bind_mod, "CHUNK_VERTICES", 25)  # 5 chunks
    fractions = []
    bind = bind_mod.read_bind(mesh, progress=fractions.append)
    assert len(fractions) >= 1 + 5 + 1  # after from_mesh, per chunk, done
    assert all(0.0 <= f <= 1.0 for f in fractions)
    assert all(a < b for a, b in zip(fractions, fractions[1:]))
    assert fractions[-1] == 1.0
    # Chunked or not, the same bind.
    monkeypatch.setattr(bind_mod, "CHUNK_VERTICES", 1 << 16)
    whole = bind_mod.read_bind(mesh)
    assert bind.signature == whole.signature
    np.testing.assert_array_equal(bind.indices, whole.indices)
    np.testing.assert_array_equal(bind.weights, whole.weights)
