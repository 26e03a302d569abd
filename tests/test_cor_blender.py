# SPDX-License-Identifier: GPL-3.0-or-later
"""Centers of Rotation in Blender (issue 11 §2): method "cor" in skin(), the Skinner, the live preview
and the bake; the centres kept with the .blend and never recomputed after reopening; the Bind operator.

Real bpy throughout; Blender's own Armature modifier is the reference where CoR must equal LBS.
"""
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from skinning_rigs import (
    add_armature_modifier,
    assign_weights,
    axis_angle,
    blender_result,
    cylinder,
    make_armature,
    make_mesh,
    rest_diagonal,
    set_pose,
    two_bone_cylinder,
)
from test_ui_support import activate, addon  # noqa: F401  (fixture)

REPO = pathlib.Path(__file__).resolve().parents[1]


def _core_reference(bpy, mesh, centers=None):
    """core.cor.cor on arrays read independently of the Skinner: (positions, centres used)."""
    from dqskin.blender import armature as _armature
    from dqskin.blender import bind as _bind
    from dqskin.blender import cor
    from dqskin.core import cor as core_cor
    from dqskin.core.skinning import SkinLayout

    bind = _bind.read_bind(mesh)
    data = mesh.data
    co = np.empty(len(data.vertices) * 3, dtype=np.float32)
    data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    if centers is None:
        starts = np.array([p.loop_start for p in data.polygons])
        totals = np.array([p.loop_total for p in data.polygons])
        loops = np.array([lp.vertex_index for lp in data.loops])
        tris = core_cor.triangulate(starts, totals, loops)
        # The defaults as the add-on's float32 properties hold them.
        sigma, step = (float(np.float32(v)) for v in (cor.DEFAULT_SIGMA, cor.DEFAULT_MAX_WEIGHT_DISTANCE))
        centers = core_cor.rotation_centers(co.astype(np.float64), tris, bind.indices, bind.weights, sigma, step)
    centers = np.asarray(centers, dtype=np.float32)
    layout = SkinLayout.from_weights(bind.indices, bind.weights, len(bind.bone_names))
    depsgraph = bpy.context.evaluated_depsgraph_get()
    deform, rest = _armature.deform_matrices(bind.armature_object, mesh, bind.bone_names, depsgraph, "mesh")
    out, _ = core_cor.cor(layout, co, centers, deform, rest)
    return out, centers, bind


def _attribute(mesh):
    from dqskin.blender.cor import CENTER_ATTRIBUTE

    attr = mesh.data.attributes.get(CENTER_ATTRIBUTE)
    if attr is None:
        return None
    out = np.empty(len(mesh.data.vertices) * 3, dtype=np.float32)
    attr.data.foreach_get("vector", out)
    return out.reshape(-1, 3)


def _mesh_state(mesh):
    """Positions, faces, vertex groups and every weight entry: what CoR must never change."""
    data = mesh.data
    co = np.empty(len(data.vertices) * 3, dtype=np.float32)
    data.vertices.foreach_get("co", co)
    loops = np.empty(len(data.loops), dtype=np.int32)
    data.loops.foreach_get("vertex_index", loops)
    entries = [tuple((g.group, round(g.weight, 9)) for g in v.groups) for v in data.vertices]
    return co.tobytes(), loops.tobytes(), tuple(mesh.vertex_groups.keys()), tuple(entries)


# --- skin(method="cor") -----------------------------------------------------------------------

def test_skin_cor_equals_the_core_kernel_and_is_lbs_on_single_bone_vertices(bpy):
    from dqskin.blender import cor, skinning

    arm, mesh = two_bone_cylinder(bpy, segments=16, rings=17)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 100))
    set_pose(arm, "b0", quaternion=axis_angle((0, 1, 1), 25))
    bpy.context.view_layer.update()
    ours = skinning.skin(mesh, "cor")
    reference, centers, bind = _core_reference(bpy, mesh)
    np.testing.assert_array_equal(_attribute(mesh), centers)  # the kept centres are the core's
    assert np.abs(ours - reference).max() <= 1e-6
    # Not trivially equal to DQS or LBS: the centres move the blended vertices.
    assert np.abs(ours - skinning.skin(mesh, "dqs")).max() > 1e-3
    single = (bind.weights > 0).sum(axis=1) == 1
    assert 0 < single.sum() < len(single)
    lbs = blender_result(bpy, mesh, "lbs")
    assert np.abs(ours[single] - lbs[single]).max() <= 1e-5 * rest_diagonal(mesh)
    assert np.abs(ours[~single] - lbs[~single]).max() > 1e-2  # the blended ring is not LBS
    assert cor.status(mesh)["where"] == "file"


def test_skin_cor_with_a_scaled_mesh_object_takes_the_centres_into_armature_space(bpy):
    from dqskin.blender import skinning
    from mathutils import Matrix

    arm, mesh = two_bone_cylinder(bpy, mesh_matrix=Matrix.Diagonal((1.0, 2.0, 0.5, 1.0)))
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 70))
    bpy.context.view_layer.update()
    ours = skinning.skin(mesh, "cor")
    assert np.isfinite(ours).all()
    bind_weights = np.array([[g.weight for g in v.groups] for v in mesh.data.vertices], dtype=object)
    single = np.array([len(w) == 1 or min(w) == 0 for w in bind_weights])
    lbs = blender_result(bpy, mesh, "lbs")
    assert np.abs(ours[single] - lbs[single]).max() <= 1e-5 * rest_diagonal(mesh)


def test_the_user_mesh_keeps_geometry_groups_and_weights(bpy):
    from dqskin.blender import cor, skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    before = _mesh_state(mesh)
    attributes = set(mesh.data.attributes.keys())
    skinning.skin(mesh, "cor")
    assert _mesh_state(mesh) == before
    assert set(mesh.data.attributes.keys()) - attributes == {cor.CENTER_ATTRIBUTE}
    assert set(mesh.data.keys()) == {cor.RECORD}
    cor.remove(mesh)
    assert set(mesh.data.attributes.keys()) == attributes and cor.RECORD not in mesh.data


def test_elbow_cor_bulges_less_than_dqs_and_does_not_collapse(bpy):
    from dqskin.blender import sample_rigs, skinning

    rig = sample_rigs.build("elbow")
    mesh, arm = rig["mesh"], rig["armature"]
    radius = rig["definition"]["mesh"]["radius"]
    figures = {}

    def distances(points):  # to the posed bone segments (the armature sits at the origin)
        segments = [(np.array(pb.head), np.array(pb.tail)) for pb in arm.pose.bones]
        return np.min([_segment_distance(points, a, b) for a, b in segments], axis=0)

    bpy.context.scene.frame_set(1)
    at_rest = skinning.skin(mesh, "lbs").astype(np.float64)
    rest = distances(at_rest)
    wall = rest > 0.5 * radius  # the tube, not its end caps' middles
    joint = np.array(arm.pose.bones["lower"].head)
    ring = np.abs(at_rest[:, 0] - joint[0]) < 1e-6  # the joint ring (weights 0.5 / 0.5)
    assert ring.sum() >= 8
    for frame, degrees in ((19, 90), (28, 135)):
        bpy.context.scene.frame_set(frame)
        for method in ("lbs", "dqs", "cor"):
            points = skinning.skin(mesh, method).astype(np.float64)
            ratio = distances(points)[wall] / rest[wall]  # d'/d: its maximum is the outer side's bulge
            ring_radius = np.linalg.norm(points[ring] - joint, axis=1).min() / radius  # LBS collapses it
            figures[degrees, method] = (ratio.max(), ring_radius)
    print("elbow: (bulge d'/d max, joint ring radius min / rest):",
          {k: tuple(round(float(x), 3) for x in v) for k, v in figures.items()})
    for degrees in (90, 135):
        lbs, dqs, cor = figures[degrees, "lbs"], figures[degrees, "dqs"], figures[degrees, "cor"]
        assert cor[0] < dqs[0] - 0.02, (degrees, cor, dqs)   # less bulge than DQS
        assert dqs[0] > 1.05                                  # and DQS does bulge here
        assert lbs[1] < 0.75 and cor[1] > lbs[1] + 0.2, (degrees, cor, lbs)  # no LBS collapse
        assert cor[1] > 0.9


def _segment_distance(points, a, b):
    ab = b - a
    t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def test_zero_scale_bone_gives_no_nan(bpy):
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 30), scale=(0.0, 0.0, 0.0))
    bpy.context.view_layer.update()
    ours = skinning.skin(mesh, "cor")
    normals = skinning.skin_normals(mesh, "cor")
    assert np.isfinite(ours).all() and np.isfinite(normals).all()
    reference, _, bind = _core_reference(bpy, mesh)
    assert np.abs(ours - reference).max() <= 1e-6
    only_b1 = (bind.weights[:, 1] == 0) & (bind.indices[:, 0] == 1) | (bind.weights[:, 0] == 0)
    lbs = blender_result(bpy, mesh, "lbs")  # collapsed onto b1's head, as the modifier does
    assert np.abs(ours[only_b1] - lbs[only_b1]).max() <= 1e-5


def test_a_vertex_at_nan_is_named_and_no_centres_are_kept(bpy):
    from dqskin.blender import cor, skinning
    from dqskin.errors import SkinningError

    arm, mesh = two_bone_cylinder(bpy)
    mesh.data.vertices[7].co = (float("nan"), 0.0, 0.0)
    with pytest.raises(SkinningError, match=r"vertex 7 is at \(nan, 0, 0\), not a finite position; 1 such in all"):
        skinning.skin(mesh, "cor")
    assert cor.status(mesh) is None


def test_more_than_four_influences(bpy):
    from dqskin.blender import skinning

    bones = [(f"c{i}", (0, 0.4 * i, 0), (0, 0.4 * (i + 1), 0), 0.0, f"c{i - 1}" if i else None, bool(i))
             for i in range(6)]
    arm = make_armature(bpy, bones)
    verts, faces = cylinder(segments=12, rings=13, length=2.4)
    mesh = make_mesh(bpy, verts, faces)
    centres = 0.4 * np.arange(6) + 0.2
    w = np.exp(-((verts[:, 1:2] - centres[None, :]) / 0.5) ** 2)
    w[w < 0.02] = 0.0
    order = np.argsort(-w, axis=1)  # heaviest first, a vertex order of Blender's own kind
    indices = order
    weights = np.take_along_axis(w, order, axis=1)
    assign_weights(mesh, [b[0] for b in bones], indices, weights)
    add_armature_modifier(mesh, arm)
    assert (weights > 0).sum(axis=1).max() >= 5
    for i in range(1, 6):
        set_pose(arm, f"c{i}", quaternion=axis_angle((1, 0, 0.3 * i), 25))
    bpy.context.view_layer.update()
    ours = skinning.skin(mesh, "cor")
    reference, _, _ = _core_reference(bpy, mesh)
    assert np.isfinite(ours).all()
    assert np.abs(ours - reference).max() <= 1e-6


@pytest.mark.parametrize("filename", ["RiggedSimple.gltf", "RiggedFigure.gltf"])
def test_real_characters_bind_and_skin_finite(bpy, gltf_character, filename):
    import time

    from dqskin.blender import cor, skinning

    assert bpy.ops.wm.open_mainfile(filepath=str(gltf_character(filename))) == {"FINISHED"}
    skinned = [o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    assert skinned
    scene = bpy.context.scene
    for mesh in skinned:
        before = _mesh_state(mesh)
        count = cor.STATS["computed"]
        start = time.perf_counter()
        skinning.skin(mesh, "cor")
        print(f"{filename} {mesh.name}: {len(mesh.data.vertices)} vertices, bind + centres "
              f"{time.perf_counter() - start:.2f} s (centres {cor.status(mesh)['seconds']:.2f} s)")
        assert cor.STATS["computed"] == count + 1
        moved = 0.0
        for frame in range(scene.frame_start, scene.frame_end + 1, max(1, (scene.frame_end - scene.frame_start) // 6)):
            scene.frame_set(frame)
            ours = skinning.skin(mesh, "cor")
            normals = skinning.skin_normals(mesh, "cor")
            assert np.isfinite(ours).all() and np.isfinite(normals).all()
            lbs = blender_result(bpy, mesh, "lbs")
            # CoR differs from LBS only where weights blend; it stays close to the modifier's mesh.
            assert np.abs(ours - lbs).max() <= 0.2 * rest_diagonal(mesh)
            moved = max(moved, float(np.abs(lbs - np.frombuffer(before[0], np.float32).reshape(-1, 3)).max()))
        assert moved > 1e-3 * rest_diagonal(mesh)
        assert cor.STATS["computed"] == count + 1  # no recomputation per frame
        assert _mesh_state(mesh) == before


# --- kept with the file --------------------------------------------------------------------------

_FRESH_PROCESS = textwrap.dedent("""
    import json, sys
    import numpy as np
    import bpy
    from dqskin.blender import cor, skinning
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    mesh = bpy.data.objects[sys.argv[2]]
    out = []
    for frame in (1, 10, 19, 28):
        bpy.context.scene.frame_set(frame)
        out.append(skinning.skin(mesh, "cor").tolist())
    print("RESULT" + json.dumps({"computed": cor.STATS["computed"], "positions": out}))
""")


@pytest.mark.parametrize("registered", [False, True], ids=["api", "add-on"])
def test_save_reopen_and_render_elsewhere_without_recomputation(bpy, tmp_path, registered):
    """Also when the file was made with the add-on registered (its Sigma is a float32 property, 0.1 read
    back as 0.10000000149011612) and is rendered where it is not (render.py, a farm worker, which read
    the default 0.1): the centres' signature is the same."""
    import dqskin

    if registered:
        dqskin.register()
        try:
            _bind_elbow_and_save(bpy, tmp_path, registered)
        finally:
            dqskin.unregister()
    else:
        _bind_elbow_and_save(bpy, tmp_path, registered)


def _bind_elbow_and_save(bpy, tmp_path, registered):
    from dqskin.blender import cor, sample_rigs, skinning

    rig = sample_rigs.build("elbow")
    mesh = rig["mesh"]
    name = mesh.name
    if registered:
        mesh.dqskin.cor_sigma = 0.1  # stored, as a user's edit would
    count = cor.STATS["computed"]
    expected = []
    for frame in (1, 10, 19, 28):
        bpy.context.scene.frame_set(frame)
        expected.append(skinning.skin(mesh, "cor"))
    assert cor.STATS["computed"] == count + 1
    record = json.loads(mesh.data[cor.RECORD])
    path = str(tmp_path / "elbow_cor.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    mesh = bpy.data.objects[name]
    assert json.loads(mesh.data[cor.RECORD]) == record  # same computation time: not redone
    for frame, positions in zip((1, 10, 19, 28), expected):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_array_equal(skinning.skin(mesh, "cor"), positions)
    assert cor.STATS["computed"] == count + 1
    assert json.loads(mesh.data[cor.RECORD]) == record

    # Another process (another machine): it reads the centres, computes none, renders the same.
    env = dict(os.environ, PYTHONPATH=str(REPO / "addon"))
    done = subprocess.run([sys.executable, "-c", _FRESH_PROCESS, path, name], capture_output=True, text=True,
                          env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT"))
    result = json.loads(line[len("RESULT"):])
    assert result["computed"] == 0
    np.testing.assert_array_equal(np.array(result["positions"], dtype=np.float32), np.array(expected))


def test_weight_and_rest_edits_recompute_a_pose_change_does_not(bpy):
    from dqskin.blender import cor, skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 80))
    bpy.context.view_layer.update()
    count = cor.STATS["computed"]
    first = skinning.skin(mesh, "cor")
    centres = _attribute(mesh)
    for degrees in (10, 40, 90):  # poses and frames: nothing recomputed
        set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), degrees))
        skinning.skin(mesh, "cor")
    assert cor.STATS["computed"] == count + 1
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 80))

    mesh.vertex_groups["b1"].add([40, 41, 42], 0.9, "REPLACE")  # a weight edit
    edited = skinning.skin(mesh, "cor")
    assert cor.STATS["computed"] == count + 2
    assert not np.array_equal(_attribute(mesh), centres)
    reference, _, _ = _core_reference(bpy, mesh)
    assert np.abs(edited - reference).max() <= 1e-6 and np.abs(edited - first).max() > 1e-4

    centres = _attribute(mesh)
    mesh.data.vertices[50].co.x += 0.05  # a rest-mesh edit
    mesh.data.update()
    skinning.skin(mesh, "cor")
    assert cor.STATS["computed"] == count + 3
    assert not np.array_equal(_attribute(mesh), centres)


def test_shape_key_values_do_not_recompute(bpy):
    from dqskin.blender import cor, skinning

    arm, mesh = two_bone_cylinder(bpy)
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="bulge")
    key.data[30].co.z += 0.2
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    bpy.context.view_layer.update()
    count = cor.STATS["computed"]
    skinning.skin(mesh, "cor")
    for value in (0.3, 0.7, 1.0):
        key.value = value
        assert np.isfinite(skinning.skin(mesh, "cor")).all()
    assert cor.STATS["computed"] == count + 1


def test_cancel_through_the_progress_callback_keeps_nothing(bpy):
    from dqskin.blender import bind as _bind
    from dqskin.blender import cor

    arm, mesh = two_bone_cylinder(bpy, segments=24, rings=25)
    before = _mesh_state(mesh), set(mesh.data.attributes.keys()), set(mesh.data.keys())
    job = cor.prepare(mesh, _bind.read_bind(mesh))
    calls = []

    class Stop(Exception):
        pass

    def progress(fraction):
        calls.append(fraction)
        raise Stop()

    count = cor.STATS["computed"]
    with pytest.raises(Stop):
        job.run(progress=progress)
    assert calls and job.centers is None and cor.STATS["computed"] == count
    assert (_mesh_state(mesh), set(mesh.data.attributes.keys()), set(mesh.data.keys())) == before
    assert cor.status(mesh) is None


def test_the_bind_operators_worker_cancels_and_keeps_nothing(bpy):
    import time

    from dqskin.blender import bind as _bind
    from dqskin.blender import cor
    from dqskin.blender.cor import CenterWorker

    arm, mesh = two_bone_cylinder(bpy, segments=48, rings=49)
    job = cor.prepare(mesh, _bind.read_bind(mesh))
    count = cor.STATS["computed"]
    worker = CenterWorker(job)
    worker.cancel()  # Esc before the first progress call
    worker.start().join(60)
    assert worker.done and worker.cancelled and job.centers is None
    assert cor.status(mesh) is None and _attribute(mesh) is None and cor.STATS["computed"] == count

    worker = CenterWorker(job).start()
    worker.join(60)
    assert worker.done and worker.error is None and worker.fraction == 1.0
    assert job.centers is not None and _attribute(mesh) is None  # stored by the operator, on the main thread
    np.testing.assert_array_equal(job.centers, cor.prepare(mesh, _bind.read_bind(mesh)).run())  # as in-thread

    # A cancel during the computation: seen at the core's next progress call, nothing kept.
    _, big_mesh = two_bone_cylinder(bpy, segments=256, rings=400)
    big = cor.prepare(big_mesh, _bind.read_bind(big_mesh))
    worker = CenterWorker(big).start()
    while worker.fraction == 0.0 and not worker.done:
        time.sleep(0.01)
    start = time.perf_counter()
    worker.cancel()
    worker.join(60)
    assert worker.done and worker.cancelled and big.centers is None
    assert worker.fraction < 1.0  # stopped part-way, not after the end
    print(f"cancel took {time.perf_counter() - start:.3f} s")


# --- operator, panel, preview, bake ---------------------------------------------------------------

def test_bind_operator_with_cor_runs_headless(addon, tmp_path):
    bpy = addon
    from dqskin.blender import cor, sample_rigs, skinning

    rig = sample_rigs.build("elbow")
    mesh = rig["mesh"]
    activate(bpy, mesh)
    mesh.dqskin.method = 'COR'
    mesh.dqskin.is_bound = True  # keep the chosen method (a first bind takes the preferences')
    count = cor.STATS["computed"]
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    assert cor.STATS["computed"] == count + 1
    status = cor.status(mesh, mesh.dqskin.bind_signature)
    assert status["current"] and status["where"] == "file" and status["seconds"] > 0
    assert bpy.ops.dqskin.bind() == {'FINISHED'}  # a rebind of an unchanged mesh reuses them
    assert bpy.ops.dqskin.bind('INVOKE_DEFAULT') == {'FINISHED'}  # no window: synchronous, not modal
    assert cor.STATS["computed"] == count + 1
    bpy.context.scene.frame_set(28)
    skinning.skin(mesh, "cor")
    assert cor.STATS["computed"] == count + 1
    mesh.dqskin.cor_sigma = 0.05
    assert not cor.status(mesh, mesh.dqskin.bind_signature)["current"]  # the panel: rebind to apply
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    assert cor.STATS["computed"] == count + 2
    assert json.loads(mesh.data[cor.RECORD])["sigma"] == pytest.approx(0.05)
    # The panels draw with the method CoR (no exception in their draw code).
    from dqskin.ui import panels

    for panel in (panels.VIEW3D_PT_dqskin_bind, panels.VIEW3D_PT_dqskin_method):
        assert panel.poll(bpy.context)


def test_method_items_are_short_with_full_tooltips(addon):
    bpy = addon
    items = bpy.types.Object.bl_rna.properties["dqskin"].fixed_type.properties["method"].enum_items
    assert [i.identifier for i in items][-1] == "COR"
    assert all(len(i.name) <= 9 for i in items), [i.name for i in items]
    assert "Centers of Rotation" in items["COR"].description


def test_live_preview_and_bake_with_cor_match_skin(addon, tmp_path):
    bpy = addon
    from dqskin.blender import cor, live, sample_rigs, skinning
    from dqskin.core import pc2

    rig = sample_rigs.build("elbow")
    mesh = rig["mesh"]
    activate(bpy, mesh)
    mesh.dqskin.method = 'COR'
    mesh.dqskin.preview_copy = True        # the copy is what this test checks
    assert live.enable(mesh) is None
    preview = mesh.dqskin.preview_object
    count = cor.STATS["computed"]
    for frame in (10, 28):
        bpy.context.scene.frame_set(frame)
        shown = np.empty(len(preview.data.vertices) * 3, dtype=np.float32)
        preview.data.vertices.foreach_get("co", shown)
        np.testing.assert_allclose(shown.reshape(-1, 3), skinning.skin(mesh, "cor"), atol=1e-6)
    live.disable(mesh)
    path = tmp_path / "elbow_cor.pc2"
    assert bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=28, filepath=str(path)) == {'FINISHED'}
    samples = pc2.read(path)[0]
    for frame in (1, 19, 28):
        bpy.context.scene.frame_set(frame)
        expected = skinning.skin(mesh, "cor")
        np.testing.assert_allclose(samples[frame - 1], expected, atol=1e-6)
        assert np.abs(expected - skinning.skin(mesh, "dqs")).max() > 1e-3 or frame == 1
    assert cor.STATS["computed"] == count  # the bake reads the centres the preview kept


def test_a_linked_mesh_keeps_its_centres_in_memory(bpy, tmp_path):
    from dqskin.blender import cor, skinning

    arm, mesh = two_bone_cylinder(bpy)
    names = [arm.name, mesh.name]
    library = str(tmp_path / "character.blend")
    bpy.ops.wm.save_as_mainfile(filepath=library)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with bpy.data.libraries.load(library, link=True) as (data_from, data_to):
        data_to.objects = names
    for obj in data_to.objects:
        bpy.context.scene.collection.objects.link(obj)
    arm, mesh = data_to.objects
    assert mesh.data.library is not None
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 70))  # a linked armature's pose is editable
    bpy.context.view_layer.update()
    count = cor.STATS["computed"]
    ours = skinning.skin(mesh, "cor")
    assert cor.STATS["computed"] == count + 1
    assert cor.CENTER_ATTRIBUTE not in mesh.data.attributes and cor.RECORD not in mesh.data
    assert cor.status(mesh)["where"] == "memory"
    reference, _, _ = _core_reference(bpy, mesh)
    assert np.abs(ours - reference).max() <= 1e-6
    skinning.skin(mesh, "cor")
    skinning.skin(mesh, "dqs")
    from dqskin.blender.skinning import Skinner

    Skinner(mesh, "cor").evaluate()  # another Skinner finds them in memory
    assert cor.STATS["computed"] == count + 1
