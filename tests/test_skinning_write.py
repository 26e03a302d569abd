# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.blender.skinning.write_positions / read_positions: the per-frame write and read path."""
import numpy as np
import pytest


def small_mesh(bpy, n=50):
    mesh = bpy.data.meshes.new("WriteTarget")
    mesh.vertices.add(n)
    mesh.update()
    return mesh


def test_write_checks_finiteness_by_the_sum_and_exactly_when_it_overflows(bpy):
    from dqskin.blender import skinning

    mesh = small_mesh(bpy)
    n = len(mesh.vertices)
    huge = np.full((n, 3), 3e38, dtype=np.float32)  # finite, but the float32 sum overflows
    skinning.write_positions(mesh, huge)
    np.testing.assert_array_equal(skinning.read_positions(mesh), huge)
    for value in (np.inf, -np.inf, np.nan):
        bad = np.zeros((n, 3), dtype=np.float32)
        bad[n - 1, 2] = value
        with pytest.raises(ValueError, match="WriteTarget: positions contain NaN or Inf"):
            skinning.write_positions(mesh, bad)
    both = np.zeros((n, 3), dtype=np.float32)
    both[0, 0], both[1, 1] = np.inf, -np.inf  # the sum is NaN, not Inf: still caught
    with pytest.raises(ValueError, match="NaN or Inf"):
        skinning.write_positions(mesh, both)
    np.testing.assert_array_equal(skinning.read_positions(mesh), huge)  # nothing written


def test_written_positions_reach_the_evaluated_mesh(bpy):
    from dqskin.blender import skinning

    mesh = small_mesh(bpy)
    obj = bpy.data.objects.new("WriteTarget", mesh)
    bpy.context.scene.collection.objects.link(obj)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for step in (1.0, 2.0):
        positions = np.arange(3 * len(mesh.vertices), dtype=np.float32).reshape(-1, 3) * step
        skinning.write_positions(mesh, positions)
        depsgraph.update()
        np.testing.assert_array_equal(skinning.evaluated_positions(obj, depsgraph), positions)
