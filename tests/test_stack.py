# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin in the real modifier stack (dqskin.blender.stack, dqskin.blender.gn_cor), with real bpy.

References: dqskin's numpy engine (lbs, dqs, blend) and, for CoR, its numpy per-frame kernel
``dqskin.core.cor.cor`` with the same centres: q_i = normalize(sum_j w_ij q_j), each q_j (w >= 0, the rigid
part of Blender's mat4_to_dquat) brought into the running sum's hemisphere in slot order;
v' = R(q_i) S_i (v - p*_i) + sum_j w_ij M_j p*_i / sum_j w_ij, S_i the bones' blended scale matrices.

The per-frame cost table is ``scripts/bench_skinning.py --stack``.
"""
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import bpy  # noqa: F401  (real Blender, never mocked)

import blender_compat
import skinning_rigs as rigs
from dqskin.blender import cor_parts, stack, stack_refresh
from dqskin.blender.armature import deform_matrices
from dqskin.blender.bind import read_bind
from dqskin.blender.skinning import evaluated_positions, skin

TOL = 1e-5


@pytest.fixture(autouse=True)
def empty_file():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield


def stand_in_centers(mesh_obj, bind):
    """A stand-in for the optimised centres: per vertex, the weighted mean of its bones' rest heads
    pulled a little towards the vertex (any finite centres will do for the formula)."""
    arm = bind.armature_object
    heads = np.array([arm.data.bones[n].head_local for n in bind.bone_names])
    w = bind.weights / np.maximum(bind.weights.sum(1, keepdims=True), 1e-12)
    co = _rest(mesh_obj)
    return (0.7 * np.einsum("nk,nkc->nc", w, heads[bind.indices]) + 0.3 * co).astype(np.float32)


def _rest(mesh_obj):
    co = np.empty(len(mesh_obj.data.vertices) * 3, dtype=np.float32)
    mesh_obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def three_bone_rig():
    """Cylinder over a 3-bone chain, up to 3 influences per vertex, posed with a bend and a twist."""
    arm = rigs.make_armature(bpy, [
        ("b0", (0, 0, 0), (0, 1, 0), 0.0, None),
        ("b1", (0, 1, 0), (0, 2, 0), 0.0, "b0", True),
        ("b2", (0, 2, 0), (0, 3, 0), 0.0, "b1", True),
    ])
    verts, faces = rigs.cylinder(segments=12, rings=13, length=3.0)
    mesh = rigs.make_mesh(bpy, verts, faces)
    y = verts[:, 1]
    w = np.stack([np.exp(-((y - c) ** 2) / 0.6) for c in (0.5, 1.5, 2.5)], axis=1)
    rigs.assign_weights(mesh, ["b0", "b1", "b2"], np.tile([[0, 1, 2]], (len(verts), 1)), w)
    blend = mesh.vertex_groups.new(name="blend")
    for v in range(len(verts)):
        blend.add([v], float(np.clip(y[v] / 3.0, 0, 1)), "REPLACE")
    rigs.add_armature_modifier(mesh, arm)
    pose(arm, 1.0)
    return arm, mesh


def pose(arm, phase):
    rigs.set_pose(arm, "b0", quaternion=rigs.axis_angle((0, 0, 1), 20 * phase), location=(0.1 * phase, 0, 0))
    rigs.set_pose(arm, "b1", quaternion=rigs.axis_angle((1, 0, 0.3), 70 * phase))
    rigs.set_pose(arm, "b2", quaternion=rigs.axis_angle((0, 1, 0), 120 * phase), scale=(1, 1 + 0.2 * phase, 1))
    bpy.context.view_layer.update()


def modifier_dump(obj):
    return [(m.name, m.type, stack._scalar_settings(m), getattr(m, "object", None) and m.object.name)
            for m in obj.modifiers], (obj.modifiers.active.name if obj.modifiers.active else None)


def diag(mesh):
    return rigs.rest_diagonal(mesh)


# --- 1. LBS, DQS and the blend on Blender's own modifiers -----------------------------------
@pytest.mark.parametrize("method", ["lbs", "dqs", "blend"])
def test_armature_methods_equal_engine(method):
    arm, mesh = three_bone_rig()
    mesh.modifiers["Armature"].use_deform_preserve_volume = method == "lbs"  # the opposite of what's applied
    ours = skin(mesh, method, blend_group="blend" if method == "blend" else None)
    stack.apply_to_stack(mesh, method, blend_group="blend")
    got = evaluated_positions(mesh)
    err = rigs.max_error(got, ours.astype(np.float64), diag(mesh))
    assert err <= 1.3e-6, err
    moved = np.linalg.norm(got - _rest(mesh), axis=1).max()
    assert moved > 0.1  # it really is posed


def test_blend_group_is_the_dqs_factor():
    """Factor 1 everywhere equals DQS, factor 0 equals LBS (the direction of Blender's mix)."""
    arm, mesh = three_bone_rig()
    group = mesh.vertex_groups.new(name="all")
    group.add(list(range(len(mesh.data.vertices))), 1.0, "REPLACE")
    dqs = skin(mesh, "dqs")
    lbs = skin(mesh, "lbs")
    assert np.abs(dqs - lbs).max() > 1e-3
    stack.apply_to_stack(mesh, "blend", blend_group="all")
    assert rigs.max_error(evaluated_positions(mesh), dqs.astype(np.float64), diag(mesh)) <= 1.3e-6


# --- 2. CoR as Geometry Nodes ------------------------------------------------------------------
def _cor_setup(rig=three_bone_rig):
    arm, mesh = rig()
    bind = read_bind(mesh, arm)
    centers = stand_in_centers(mesh, bind)
    return arm, mesh, bind, centers


def _cor_expected(arm, mesh, bind, centers):
    """dqskin's numpy CoR (``dqskin.core.cor.cor``) of the bind with these centres, in mesh space (the
    tests' objects have rigid transforms, where the core's mesh and armature spaces agree)."""
    from dqskin.core.cor import cor
    from dqskin.core.skinning import SkinLayout

    deform, rest = deform_matrices(arm, mesh, bind.bone_names)
    layout = SkinLayout.from_weights(bind.indices, bind.weights, len(bind.bone_names))
    out, _ = cor(layout, _rest(mesh), centers, deform, rest)
    return out.astype(np.float64)


@pytest.mark.parametrize("phase", [0.0, 0.5, 1.0, 2.5])
def test_cor_matches_formula(phase):
    """b2 is stretched along its length by 1 + 0.2 phase, so the scale term is on for phase > 0."""
    arm, mesh, bind, centers = _cor_setup()
    stack.apply_to_stack(mesh, "cor", centers=centers)
    pose(arm, phase)
    got = evaluated_positions(mesh)
    expected = _cor_expected(arm, mesh, bind, centers)
    err = rigs.max_error(got, expected, diag(mesh))
    assert err <= TOL, err
    if phase:
        assert np.linalg.norm(got - _rest(mesh), axis=1).max() > 0.1


def test_cor_differs_from_dqs_and_uses_centres():
    arm, mesh, bind, centers = _cor_setup()
    dqs = skin(mesh, "dqs")
    stack.apply_to_stack(mesh, "cor", centers=centers)
    got = evaluated_positions(mesh)
    assert np.abs(got - dqs).max() > 1e-3
    # centres at the vertices themselves give LBS (v' = sum w M v)
    stack.apply_to_stack(mesh, "cor", centers=_rest(mesh))
    stack.remove_from_stack(mesh)
    lbs = skin(mesh, "lbs")
    stack.apply_to_stack(mesh, "cor", centers=_rest(mesh))
    assert rigs.max_error(evaluated_positions(mesh), lbs.astype(np.float64), diag(mesh)) <= TOL


def test_cor_moved_objects_and_five_influences():
    """Mesh and armature with their own transforms; a chain with up to 5 influences per vertex."""
    import mathutils

    arm = rigs.make_armature(bpy, [(f"c{i}", (0, i * 0.5, 0), (0, (i + 1) * 0.5, 0), 0.0,
                                    f"c{i - 1}" if i else None, bool(i)) for i in range(6)],
                             matrix_world=mathutils.Matrix.Translation((0.3, -0.2, 0.1)))
    verts, faces = rigs.cylinder(radius=0.2, length=3.0, segments=10, rings=25)
    mesh = rigs.make_mesh(bpy, verts, faces, matrix_world=mathutils.Matrix.Rotation(0.4, 4, "Z"))
    mesh.matrix_world = mathutils.Matrix.Rotation(0.4, 4, "Z") @ mathutils.Matrix.Translation((0.05, 0, 0))
    pos = verts[:, 1] / 0.5 - 0.5
    idx = np.clip(np.rint(pos).astype(int)[:, None] + np.arange(-2, 3)[None, :], 0, 5)
    w = np.exp(-((idx - pos[:, None]) ** 2) / 1.5)
    w[np.diff(np.sort(idx, 1), axis=1, prepend=-1)[:, :] == 0] = 0  # no duplicate bone per vertex
    rigs.assign_weights(mesh, [f"c{i}" for i in range(6)], idx, w)
    rigs.add_armature_modifier(mesh, arm)
    for i in range(6):
        rigs.set_pose(arm, f"c{i}", quaternion=rigs.axis_angle((1, 0, 0.2 * i), 25))
    bpy.context.view_layer.update()
    bind = read_bind(mesh, arm)
    assert bind.weights.shape[1] >= 5 and ((bind.weights > 0).sum(1) >= 5).any()
    centers = stand_in_centers(mesh, bind)
    stack.apply_to_stack(mesh, "cor", centers=centers)
    err = rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, centers), diag(mesh))
    assert err <= TOL, err


def test_cor_zero_scale_bone_is_finite():
    arm, mesh, bind, centers = _cor_setup()
    stack.apply_to_stack(mesh, "cor", centers=centers)
    rigs.set_pose(arm, "b2", scale=(0, 0, 0))
    bpy.context.view_layer.update()
    got = evaluated_positions(mesh)
    assert np.isfinite(got).all()
    expected = _cor_expected(arm, mesh, bind, centers)
    assert rigs.max_error(got, expected, diag(mesh)) <= TOL


@pytest.mark.parametrize("bone, scale, object_scale", [
    ("b1", (1.2, 1.2, 1.2), (1, 1, 1)), ("b1", (1, 1.5, 1), (1, 1, 1)), ("b2", (0, 0, 0), (1, 1, 1)),
    ("b1", (1.5, 1, 1), (1, 1.3, 0.8))], ids=["uniform", "along-length", "zero", "shear-scaled-object"])
def test_cor_scaled_bone_equals_the_engine(bone, scale, object_scale):
    """A bone scaled uniformly, along its length (Rigify-style stretch), to zero, or across its length
    under a twisted child (shear in the child) on a non-uniformly scaled mesh object (the Skinner then
    works in armature space), on a pose with rotations: the tree computes the core's
    R_i S_i (v - p*_i) + LBS(p*_i) (S_i the blended scale matrices of mat4_to_dquat's scale branch),
    not R_i (v - p*_i) + LBS(p*_i) (off by 3e-2 to 1.7e-1 of the diagonal here)."""
    arm, mesh = three_bone_rig()
    mesh.scale = object_scale
    rigs.set_pose(arm, "b2", scale=(1, 1, 1))
    rigs.set_pose(arm, bone, scale=scale)
    bpy.context.view_layer.update()
    expected = skin(mesh, "cor").astype(np.float64)  # dqskin's own engine, default (bind) centres
    stack.apply_to_stack(mesh, "cor")
    got = evaluated_positions(mesh)
    assert np.isfinite(got).all()
    err = rigs.max_error(got, expected, diag(mesh))
    assert err <= TOL, err
    assert np.linalg.norm(got - _rest(mesh), axis=1).max() > 0.1  # posed


# --- stack bookkeeping ----------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["lbs", "dqs", "blend", "cor"])
def test_removal_restores_exactly_after_reload(method, tmp_path):
    arm, mesh, bind, centers = _cor_setup()
    mesh.modifiers.new("Smooth", "CORRECTIVE_SMOOTH")
    mesh.modifiers.new("Subdivision", "SUBSURF")
    mesh.modifiers["Armature"].show_in_editmode = True
    mesh.modifiers["Armature"].use_deform_preserve_volume = method != "dqs"  # so applying changes it
    mesh.modifiers.active = mesh.modifiers["Smooth"]
    before = modifier_dump(mesh)
    attrs = sorted(a.name for a in mesh.data.attributes)
    counts = (len(bpy.data.objects), len(bpy.data.node_groups), len(bpy.data.collections), len(bpy.data.meshes))
    stack.apply_to_stack(mesh, method, blend_group="blend", centers=centers)
    assert modifier_dump(mesh) != before
    path = str(tmp_path / "stack.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    mesh = bpy.data.objects["Mesh"]
    assert stack.stack_state(mesh)["method"] == method
    assert stack.remove_from_stack(mesh)
    assert modifier_dump(mesh) == before
    assert sorted(a.name for a in mesh.data.attributes) == attrs
    assert (len(bpy.data.objects), len(bpy.data.node_groups), len(bpy.data.collections),
            len(bpy.data.meshes)) == counts
    assert stack.PROPERTY not in mesh
    assert not stack.remove_from_stack(mesh)


def test_cor_sits_in_place_and_modifier_below_applies():
    arm, mesh, bind, centers = _cor_setup()
    mesh.modifiers.new("Subdivision", "SUBSURF").levels = 1
    n = len(mesh.data.vertices)
    stack.apply_to_stack(mesh, "cor", centers=centers)
    names = [m.name for m in mesh.modifiers]
    assert names == ["Armature", stack.COR_MODIFIER, "Subdivision"]
    assert not mesh.modifiers["Armature"].show_viewport and not mesh.modifiers["Armature"].show_render
    got = evaluated_positions(mesh)
    assert len(got) > n  # subdivided
    mesh.modifiers["Subdivision"].show_viewport = False
    bpy.context.view_layer.update()
    expected = _cor_expected(arm, mesh, bind, centers)
    assert rigs.max_error(evaluated_positions(mesh), expected, diag(mesh)) <= TOL


def test_weight_paint_mode_on_the_original():
    arm, mesh, bind, centers = _cor_setup()
    stack.apply_to_stack(mesh, "cor", centers=centers)
    bpy.context.view_layer.objects.active = mesh
    mesh.select_set(True)
    with bpy.context.temp_override(active_object=mesh, object=mesh):
        assert bpy.ops.object.mode_set(mode="WEIGHT_PAINT") == {"FINISHED"}
    assert mesh.mode == "WEIGHT_PAINT"
    # The deformer reads the weights the stack copied per slot: without the add-on's refresh (not registered
    # here: a script using the bridge; test_nodes_engine_keeps_weights_current has it) the change shows as
    # stale centres, and after Apply again
    before = evaluated_positions(mesh)
    mesh.vertex_groups["b2"].add(list(range(len(mesh.data.vertices))), 1.0, "ADD")
    mesh.data.update()
    bpy.context.view_layer.update()
    assert stack.centers_are_stale(mesh)
    assert np.abs(evaluated_positions(mesh) - before).max() == 0.0
    stack.apply_to_stack(mesh, "cor", centers=centers)
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    assert np.abs(evaluated_positions(mesh) - before).max() > 1e-3
    with bpy.context.temp_override(active_object=mesh, object=mesh):
        bpy.ops.object.mode_set(mode="OBJECT")


def test_refusals_leave_the_stack_alone():
    arm, mesh, bind, centers = _cor_setup()
    before = modifier_dump(mesh)
    with pytest.raises(stack.SkinningError, match="Mesh"):
        stack.apply_to_stack(mesh, "blend", blend_group="nope")
    with pytest.raises(stack.SkinningError, match="centres"):
        stack.apply_to_stack(mesh, "cor", centers=np.full((3, 3), np.nan))
    with pytest.raises(stack.SkinningError, match="NaN"):
        stack.apply_to_stack(mesh, "cor", centers=np.full_like(centers, np.nan))
    with pytest.raises(stack.SkinningError, match="method"):
        stack.apply_to_stack(mesh, "pose")
    mesh.modifiers["Armature"].vertex_group = "blend"
    before = modifier_dump(mesh)
    with pytest.raises(stack.SkinningError, match="mask group"):
        stack.apply_to_stack(mesh, "blend", blend_group="blend")
    with pytest.raises(stack.SkinningError, match="mask group"):
        stack.apply_to_stack(mesh, "cor", centers=centers)
    assert modifier_dump(mesh) == before
    assert stack.stack_state(mesh) is None


# --- renders in a fresh process without dqskin --------------------------------------------------
FRESH_RENDER = textwrap.dedent("""
    import sys
    sys.modules["dqskin"] = None  # importing dqskin would fail: this process runs stock Blender only
    import bpy
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    import addon_utils
    assert not any(m.startswith("dqskin") for m in bpy.context.preferences.addons.keys())
    scene = bpy.context.scene
    for frame in (1, 2, 3):
        scene.frame_set(frame)
        scene.render.filepath = f"{sys.argv[2]}/fresh_{frame}.png"
        bpy.ops.render.render(write_still=True)
    print("FRESH_OK", [m for m, v in sys.modules.items() if m.startswith("dqskin") and v is not None])
    sys.stdout.flush()
    import os, shutil
    if os.path.basename(os.path.normpath(bpy.app.tempdir)).startswith("blender_"):
        shutil.rmtree(bpy.app.tempdir, ignore_errors=True)  # Blender's exit would (os._exit skips it)
    os._exit(0)
""")


def _render_scene(mesh):
    import mathutils

    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = 96, 72
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.use_stamp = False
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.location = (6.0, 1.5, 1.0)
    cam.rotation_euler = mathutils.Vector((-6.0, 0.0, -1.0)).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam


def _keyframe_pose(arm):
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 3
    for frame, phase in ((1, 0.0), (2, 0.7), (3, 1.4)):
        scene.frame_set(frame)
        pose(arm, phase)
        for pb in arm.pose.bones:
            pb.keyframe_insert("rotation_quaternion", frame=frame)
            pb.keyframe_insert("location", frame=frame)
            pb.keyframe_insert("scale", frame=frame)


def _pixels(path):
    image = bpy.data.images.load(path)
    try:
        px = np.empty(image.size[0] * image.size[1] * image.channels, dtype=np.float32)
        image.pixels.foreach_get(px)
        return px
    finally:
        bpy.data.images.remove(image)


@pytest.mark.parametrize("method", ["blend", "cor"])
def test_saved_stack_renders_identically_without_dqskin(method, tmp_path):
    arm, mesh, bind, centers = _cor_setup()
    _render_scene(mesh)
    _keyframe_pose(arm)
    stack.apply_to_stack(mesh, method, blend_group="blend", centers=centers)
    scene = bpy.context.scene
    for frame in (1, 2, 3):
        scene.frame_set(frame)
        scene.render.filepath = str(tmp_path / f"ours_{frame}.png")
        bpy.ops.render.render(write_still=True)
    path = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    done = subprocess.run([sys.executable, "-c", FRESH_RENDER, path, str(tmp_path)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert "FRESH_OK []" in done.stdout, done.stdout + done.stderr
    ours = [_pixels(str(tmp_path / f"ours_{f}.png")) for f in (1, 2, 3)]
    fresh = [_pixels(str(tmp_path / f"fresh_{f}.png")) for f in (1, 2, 3)]
    assert np.abs(ours[0] - ours[2]).max() > 0.1  # the animation shows
    for a, b in zip(ours, fresh):
        assert np.array_equal(a, b)


# --- a linked, overridden character ----------------------------------------------------------------
def _save_character_library(tmp_path, arm, mesh):
    """Save ``arm`` and ``mesh`` in a collection "Character" as the library ``character.blend``, then start
    an empty file; returns the library's path."""
    character = bpy.data.collections.new("Character")
    bpy.context.scene.collection.children.link(character)
    for obj in (arm, mesh):
        bpy.context.scene.collection.objects.unlink(obj)
        character.objects.link(obj)
    lib = str(tmp_path / "character.blend")
    bpy.ops.wm.save_as_mainfile(filepath=lib)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return lib


def _overridden_mesh(tmp_path):
    """A three-bone character saved as a library, linked and overridden in an empty file: (arm, mesh)."""
    lib = _save_character_library(tmp_path, *three_bone_rig())
    with bpy.data.libraries.load(lib, link=True) as (_src, dst):
        dst.collections = ["Character"]
    scene = bpy.context.scene
    override = dst.collections[0].override_hierarchy_create(scene, bpy.context.view_layer, do_fully_editable=True)
    if override.name not in scene.collection.children:
        scene.collection.children.link(override)
    mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.override_library is not None)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.override_library is not None)
    return arm, mesh


def test_linked_overridden_character(tmp_path):
    arm, mesh = _overridden_mesh(tmp_path)
    assert mesh.data.library is not None or mesh.data.override_library is not None
    pose(arm, 1.0)  # b2 stretched: the scale term, with the attributes read from the helper mesh
    bind = read_bind(mesh, arm)
    centers = stand_in_centers(mesh, bind)
    record = stack.apply_to_stack(mesh, "cor", centers=centers)
    assert record["cor"]["centers_object"] and stack.gn_cor.CENTER_ATTRIBUTE not in mesh.data.attributes
    holder = bpy.data.objects[record["cor"]["centers_object"]]  # the centres and slots live in the holder
    np.testing.assert_array_equal(cor_parts.read_vectors(holder.data.attributes[stack.gn_cor.CENTER_ATTRIBUTE]),
                                  centers.astype(np.float32).ravel())
    err = rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, centers), diag(mesh))
    assert err <= TOL, err
    shot = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=shot)
    bpy.ops.wm.open_mainfile(filepath=shot)
    mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.override_library is not None
                and stack.stack_state(o) is not None)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.override_library is not None)
    state = stack.stack_state(mesh)
    group = bpy.data.node_groups[state["cor"]["group"]]
    assert group.library is None and mesh.modifiers[stack.COR_MODIFIER].node_group == group
    assert all(bpy.data.objects[h].library is None for h in state["cor"]["helpers"])
    assert bpy.data.collections[state["cor"]["collection"]].library is None
    pose(arm, 0.6)
    err = rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, centers), diag(mesh))
    assert err <= TOL, err
    assert np.linalg.norm(evaluated_positions(mesh) - _rest(mesh), axis=1).max() > 0.1
    stack.remove_from_stack(mesh)
    assert not [o for o in bpy.data.objects if o.name.startswith("dqskin")]
    assert not [g for g in bpy.data.node_groups if g.name.startswith("dqskin")]
    assert not [c for c in bpy.data.collections if c.name.startswith("dqskin")]
    assert not [m for m in bpy.data.meshes if m.name.startswith("dqskin")]
    assert stack.PROPERTY not in bpy.context.scene and stack.stack_state(mesh) is None
    assert mesh.modifiers["Armature"].show_viewport and [m.name for m in mesh.modifiers] == ["Armature"]


@blender_compat.SCENE_SWITCH
@pytest.mark.parametrize("method", ["dqs", "cor"])
def test_an_overridden_mesh_keeps_its_stack_record_when_renamed_or_in_another_scene(tmp_path, method):
    """The record of an overridden mesh lives on a scene: it was keyed by the object's name on the
    current scene, so after a rename, or with a second scene current, Remove said nothing was in the
    stack and Apply refused dqskin's own modifiers. It follows the object (ID pointer) in every scene,
    across a save and reopen too."""
    arm, mesh = _overridden_mesh(tmp_path)
    bind = read_bind(mesh, arm)
    centers = stand_in_centers(mesh, bind) if method == "cor" else None
    stack.apply_to_stack(mesh, method, centers=centers)
    mesh.name = "Body_hero"
    other = bpy.data.scenes.new("Layout")
    bpy.context.window.scene = other
    assert bpy.context.scene == other
    assert stack.stack_state(mesh)["method"] == method
    shot = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=shot)
    bpy.ops.wm.open_mainfile(filepath=shot)
    mesh = bpy.data.objects["Body_hero"]
    assert stack.stack_state(mesh)["method"] == method
    assert stack.remove_from_stack(mesh)
    assert stack.stack_state(mesh) is None
    assert not any(stack.PROPERTY in s or stack.PROPERTY + "_objects" in s for s in bpy.data.scenes)
    assert [m.name for m in mesh.modifiers] == ["Armature"]
    assert not mesh.modifiers["Armature"].use_deform_preserve_volume


def test_an_overridden_meshs_record_from_an_earlier_dqskin_is_found_by_name(tmp_path):
    """Files of an earlier dqskin keyed the scene's records by object name alone: still read, and the
    next save adds the pointer."""
    import json

    arm, mesh = _overridden_mesh(tmp_path)
    stack.apply_to_stack(mesh, "dqs")
    scene = bpy.context.scene
    del scene[stack.PROPERTY + "_objects"]
    assert json.loads(scene[stack.PROPERTY]).keys() == {mesh.name}
    assert stack.stack_state(mesh)["method"] == "dqs"
    stack.save_record(mesh, stack.stack_state(mesh))
    mesh.name = "Renamed"
    assert stack.stack_state(mesh)["method"] == "dqs"
    assert stack.remove_from_stack(mesh) and stack.PROPERTY not in scene


@pytest.mark.parametrize("change", ["weights", "vertices"])
def test_a_library_change_applies_cor_again_to_an_overridden_mesh_at_load(tmp_path, change):
    """The deformer of an overridden mesh reads its copy of the weights and centres from a holder mesh
    of dqskin's, while the override takes the mesh from the library at every load: weights edited in the
    library deformed by the old copy (0.3 off), a changed vertex count tore the mesh apart, with no word.
    With the add-on, opening the shot applies CoR again (a console line says why)."""
    import dqskin

    arm, mesh = _overridden_mesh(tmp_path)
    stack.apply_to_stack(mesh, "cor")
    shot = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=shot)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "character.blend"))
    body = next(o for o in bpy.data.objects if o.type == "MESH")
    count = len(body.data.vertices)
    if change == "weights":
        body.vertex_groups["b1"].add(list(range(count // 2)), 0.9, "REPLACE")
    else:
        import bmesh

        bm = bmesh.new()
        bm.from_mesh(body.data)
        bmesh.ops.subdivide_edges(bm, edges=list(bm.edges)[:40], cuts=1)
        bm.to_mesh(body.data)
        bm.free()
        assert len(body.data.vertices) > count
    bpy.ops.wm.save_mainfile()
    dqskin.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=shot)
        mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.override_library is not None
                    and stack.stack_state(o) is not None)
        arm = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.override_library is not None)
        assert stack_refresh.refresh_override(mesh) is None  # (done at the load: nothing left to do)
        pose(arm, 0.6)
        err = rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh))
        assert err <= TOL, err
    finally:
        dqskin.unregister()


def test_an_overridden_mesh_of_an_earlier_dqskin_gets_its_own_centres_in_its_holder(tmp_path):
    """An overridden mesh's stack reads its centres from a holder mesh of dqskin's; an earlier dqskin wrote
    them there as the bind's attribute. Opening the shot moves them to the stack's name in the holder (the
    holder's old attribute was only the stack's: it goes); the render is the same."""
    import dqskin

    arm, mesh = _overridden_mesh(tmp_path)
    pose(arm, 0.6)
    record = stack.apply_to_stack(mesh, "cor", centers=stand_in_centers(mesh, read_bind(mesh, arm)))
    holder = bpy.data.objects[record["cor"]["centers_object"]]
    legacy, own = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE, stack.gn_cor.CENTER_ATTRIBUTE
    values = cor_parts.read_vectors(holder.data.attributes[own])
    holder.data.attributes.remove(holder.data.attributes[own])
    holder.data.attributes.new(legacy, "FLOAT_VECTOR", "POINT").data.foreach_set("vector", values)
    assert stack.gn_cor.retarget_centers(bpy.data.node_groups[record["cor"]["group"]], own, legacy) == 2
    record["cor"]["attribute"] = "added"
    stack.save_record(mesh, record)
    holder.data.update_tag()
    bpy.context.view_layer.update()
    before = evaluated_positions(mesh).copy()
    shot = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=shot)
    dqskin.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=shot)
        mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.override_library is not None
                    and stack.stack_state(o) is not None)
        record = stack.stack_state(mesh)
        assert record["cor"]["attribute"] == cor_parts.STACK_CENTRES
        holder = bpy.data.objects[record["cor"]["centers_object"]]
        assert legacy not in holder.data.attributes
        assert np.array_equal(cor_parts.read_vectors(holder.data.attributes[own]), values)
        bpy.context.view_layer.update()
        assert np.array_equal(evaluated_positions(mesh), before)
    finally:
        dqskin.unregister()


def test_remove_takes_out_the_record_a_copied_scene_holds_too(tmp_path):
    """A scene copied with its settings copies the scene's records: Remove dropped only the first, so the
    mesh still read as stacked (every helper "missing"), and a later library change put CoR back."""
    arm, mesh = _overridden_mesh(tmp_path)
    stack.apply_to_stack(mesh, "dqs")
    copied = bpy.context.scene.copy()
    assert stack.PROPERTY in copied
    assert stack.remove_from_stack(mesh)
    assert stack.stack_state(mesh) is None
    assert not any(stack.PROPERTY in s or stack.PROPERTY + "_objects" in s for s in bpy.data.scenes)


def test_opening_a_shot_whose_library_did_not_change_applies_nothing_again(tmp_path, capfd):
    """With the add-on, opening a shot runs the override check: an unchanged library, and CoR settings
    changed in the shot since the Apply (the panel's "stale"), are no reason to apply again."""
    import dqskin

    arm, mesh = _overridden_mesh(tmp_path)
    stack.apply_to_stack(mesh, "cor")
    record = stack.stack_state(mesh)
    shot = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=shot)
    capfd.readouterr()
    dqskin.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=shot)
        mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.override_library is not None
                    and stack.stack_state(o) is not None)
        assert "applied again" not in capfd.readouterr().out
        assert stack.stack_state(mesh) == record
        mesh.dqskin.cor_sigma = 0.2
        bpy.ops.wm.save_mainfile()
        bpy.ops.wm.open_mainfile(filepath=shot)
        assert "applied again" not in capfd.readouterr().out
    finally:
        dqskin.unregister()


def test_a_file_of_an_earlier_dqskin_has_its_helpers_taken_out_of_the_scene_when_opened(tmp_path):
    """An earlier dqskin linked the rig's collection into the scene (so exports had the helpers): opened
    with the add-on, the collection goes out of the scene, as Apply would take it (every version)."""
    import dqskin

    arm, mesh, bind, centers = _cor_setup()
    stack.apply_to_stack(mesh, "cor", centers=centers)
    collection = next(c for c in bpy.data.collections if c.get(cor_parts.RIG_TAG))
    bpy.context.scene.collection.children.link(collection)  # as dqskin before 2026-12-18 left it
    path = str(tmp_path / "old.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    dqskin.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=path)
        collection = next(c for c in bpy.data.collections if c.get(cor_parts.RIG_TAG))
        assert not _in_a_scene(collection)
        assert sorted(o.name for o in bpy.context.scene.objects) == ["Armature", "Mesh"]
    finally:
        dqskin.unregister()


def _gltf_node_names(path):
    """The node names of a .glb that Blender's own glTF exporter wrote."""
    import json
    import struct

    with open(path, "rb") as f:
        data = f.read()
    length = struct.unpack("<I", data[12:16])[0]
    return sorted(n.get("name", "") for n in json.loads(data[20 : 20 + length])["nodes"])


def _in_a_scene(collection):
    return any(collection in s.collection.children_recursive for s in bpy.data.scenes)


def test_cor_helpers_stay_out_of_the_scene_and_its_exports(tmp_path):
    """The helpers, the bone table and their collection are in the file but in no scene: the deformer still
    follows the pose after a reload, Blender's glTF exporter writes only the user's objects, and a file in
    which an earlier dqskin linked the collection into the scene has it taken out by the next Apply."""
    arm, mesh, bind, centers = _cor_setup()
    mine = {o.name for o in bpy.context.scene.objects}
    stack.apply_to_stack(mesh, "cor", centers=centers)
    made = [o for o in bpy.data.objects if o.get(cor_parts.HELPER_TAG) or o.get(cor_parts.TABLE_TAG)]
    assert len(made) == 4  # three helpers and the bone table
    assert {o.name for o in bpy.context.scene.objects} == mine
    collection = next(c for c in bpy.data.collections if c.get(cor_parts.RIG_TAG))
    group = bpy.data.node_groups[stack.stack_state(mesh)["cor"]["group"]]
    assert not _in_a_scene(collection) and not collection.use_fake_user
    assert group[cor_parts.COLLECTION_KEY] == collection
    path = str(tmp_path / "out.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    arm, mesh = bpy.data.objects["Armature"], bpy.data.objects["Mesh"]
    assert not stack.missing_parts(mesh)
    for phase in (1.0, 2.5):  # two poses: the helpers are evaluated, not frozen at the saved one
        pose(arm, phase)
        err = rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, centers), diag(mesh))
        assert err <= TOL, (phase, err)
    glb = str(tmp_path / "out.glb")
    bpy.ops.export_scene.gltf(filepath=glb, export_format="GLB")
    bones = {b.name for b in arm.data.bones}
    assert set(_gltf_node_names(glb)) - bones == mine
    collection = next(c for c in bpy.data.collections if c.get(cor_parts.RIG_TAG))
    bpy.context.scene.collection.children.link(collection)  # as dqskin before 2026-12-18 left it
    bpy.context.scene.collection.objects.link(collection.objects[0])  # as an append of the mesh leaves one
    stack.apply_to_stack(mesh, "cor", centers=centers)
    assert not _in_a_scene(collection)
    assert {o.name for o in bpy.context.scene.objects} == mine
    # The collection lives while a tree points to it: a mesh deleted without Remove leaves nothing after a
    # purge (a fake user would keep the helpers for ever, out of sight).
    bpy.data.objects.remove(mesh)
    bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)
    left = [d.name for d in [*bpy.data.objects, *bpy.data.collections, *bpy.data.node_groups, *bpy.data.meshes]
            if d.name.startswith("dqskin")]
    assert not left, left


def test_an_appended_character_brings_no_cor_helpers_into_the_scene(tmp_path):
    """Appending the mesh of a CoR stack put its helpers, its bone table and their collection into the
    scene (Blender instantiates what an append pulls in): the add-on's import handler takes them out
    (4.2, which has none: its update handler, at the update a window makes after the operator), and
    the appended mesh still deforms with the pose."""
    import dqskin

    arm, mesh, bind, centers = _cor_setup()
    stack.apply_to_stack(mesh, "cor", centers=centers)
    path = str(tmp_path / "character.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    dqskin.register()
    try:
        bpy.ops.wm.append(directory=path + "/Object/", filename="Mesh")
        bpy.context.view_layer.update()  # (what Blender's window does after an operator)
    finally:
        dqskin.unregister()
    names = sorted(o.name for o in bpy.context.scene.objects)
    assert names == ["Armature", "Mesh"], names
    collection = next(c for c in bpy.data.collections if c.get(cor_parts.RIG_TAG))
    assert not _in_a_scene(collection) and len(collection.objects) == 4
    arm, mesh = bpy.data.objects["Armature"], bpy.data.objects["Mesh"]
    assert not stack.missing_parts(mesh)
    pose(arm, 1.0)
    err = rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, centers), diag(mesh))
    assert err <= TOL, err


def test_two_meshes_of_one_rig_share_helpers():
    arm, mesh, bind, centers = _cor_setup()
    other = mesh.copy()
    other.data = mesh.data.copy()
    other.name = "Other"
    bpy.context.scene.collection.objects.link(other)
    assert {o.name for o in stack.meshes_of_rig(arm)} == {"Mesh", "Other"}
    stack.apply_to_stack(mesh, "cor", centers=centers)
    stack.apply_to_stack(other, "cor", centers=centers)
    helpers = stack.stack_state(mesh)["cor"]["helpers"]
    assert helpers == stack.stack_state(other)["cor"]["helpers"]
    assert len([o for o in bpy.data.objects if o.get(cor_parts.HELPER_TAG)]) == len(helpers) == 3
    assert len([o for o in bpy.data.objects if o.get(cor_parts.TABLE_TAG)]) == 2  # a bone table per mesh
    del bpy.data.node_groups[stack.stack_state(other)["cor"]["group"]][cor_parts.COLLECTION_KEY]  # an older tree's
    stack.apply_to_stack(mesh, "cor", centers=centers)  # points the rig's other trees to the collection too
    other_tree = bpy.data.node_groups[stack.stack_state(other)["cor"]["group"]]
    assert other_tree[cor_parts.COLLECTION_KEY].get(cor_parts.RIG_TAG)
    stack.remove_from_stack(mesh)
    assert all(h in bpy.data.objects for h in helpers)  # still used by Other
    err = rigs.max_error(evaluated_positions(other), _cor_expected(arm, other, bind, centers), diag(other))
    assert err <= TOL, err
    stack.remove_from_stack(other)
    assert not [o for o in bpy.data.objects if o.name.startswith("dqskin")]
    assert not [g for g in bpy.data.node_groups if g.name.startswith("dqskin")]
    assert not [c for c in bpy.data.collections if c.name.startswith("dqskin")]


# --- default centres and their freshness -----------------------------------------------------------
def _centre_attribute(mesh):
    attr = mesh.data.attributes[stack.gn_cor.CENTER_ATTRIBUTE]
    values = np.empty(len(attr.data) * 3, dtype=np.float32)
    attr.data.foreach_get("vector", values)
    return values.reshape(-1, 3)


def _rotation_centers_of_bind(mesh, arm):
    from dqskin.blender.cor import DEFAULT_MAX_WEIGHT_DISTANCE, DEFAULT_SIGMA
    from dqskin.core.cor import rotation_centers, triangulate

    bind = read_bind(mesh, arm)
    polygons = mesh.data.polygons
    starts = np.empty(len(polygons), dtype=np.int32)
    totals = np.empty(len(polygons), dtype=np.int32)
    polygons.foreach_get("loop_start", starts)
    polygons.foreach_get("loop_total", totals)
    loops = np.empty(len(mesh.data.loops), dtype=np.int32)
    mesh.data.loops.foreach_get("vertex_index", loops)
    tris = triangulate(starts, totals, loops)  # the polygons' fans, as dqskin.blender.cor triangulates
    sigma, step = (float(np.float32(v)) for v in (DEFAULT_SIGMA, DEFAULT_MAX_WEIGHT_DISTANCE))  # (as stored)
    return rotation_centers(_rest(mesh).astype(np.float64), tris, bind.indices, bind.weights, sigma, step), bind


def test_default_centres_are_rotation_centers_of_the_bind():
    arm, mesh = three_bone_rig()
    expected, bind = _rotation_centers_of_bind(mesh, arm)
    assert np.abs(expected - _rest(mesh)).max() > 0.05  # not the vertices themselves
    stack.apply_to_stack(mesh, "cor")
    got = _centre_attribute(mesh)
    np.testing.assert_array_equal(got, expected.astype(np.float32))
    err = rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, got), diag(mesh))
    assert err <= TOL, err


def test_centres_go_stale_when_weights_or_rest_mesh_change():
    """The bridge without the add-on registered (no weight refresh): edits show as stale centres."""
    arm, mesh = three_bone_rig()
    stack.apply_to_stack(mesh, "cor")
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    assert not stack.centers_are_stale(mesh)  # the verdict holds across redraws
    mesh.vertex_groups["b1"].add([0, 1, 2], 0.9, "REPLACE")  # a weight-only change
    bpy.context.view_layer.update()
    assert stack.centers_are_stale(mesh)
    stack.apply_to_stack(mesh, "cor")  # Apply again: centres of the new weights
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    mesh.data.vertices[5].co.x += 0.05  # the rest mesh
    mesh.data.update()
    bpy.context.view_layer.update()
    assert stack.centers_are_stale(mesh)
    stack.apply_to_stack(mesh, "cor")
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    mesh.vertex_groups["b2"].name = "b2 renamed"  # a bone's group: the cheap signature sees it
    assert stack.centers_are_stale(mesh)
    stack.remove_from_stack(mesh)
    assert not stack.centers_are_stale(mesh)  # no CoR in the stack


def test_centres_go_stale_when_the_cor_settings_change(addon):
    """Sigma and the weight step decide the centres: changing one makes the stack's centres out of date
    (the panel's "Apply again"), as it makes dqskin's own engine bind again; Apply again computes them."""
    arm, mesh = three_bone_rig()
    stack.apply_to_stack(mesh, "cor")
    bpy.context.view_layer.update()
    before = np.array(stack.default_centers(mesh, arm))
    assert not stack.centers_are_stale(mesh)
    mesh.dqskin.cor_sigma = 0.3
    assert stack.centers_are_stale(mesh)
    stack.apply_to_stack(mesh, "cor")
    assert not stack.centers_are_stale(mesh)
    assert np.abs(np.array(stack.default_centers(mesh, arm)) - before).max() > 1e-3
    mesh.dqskin.cor_subdivide = False
    assert stack.centers_are_stale(mesh)
    assert stack.remove_from_stack(mesh)


def test_a_pose_change_keeps_centres_fresh_without_reading_the_mesh(monkeypatch):
    arm, mesh = three_bone_rig()
    stack.apply_to_stack(mesh, "cor")
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    reads = []
    real = stack._rest_crc
    monkeypatch.setattr(stack, "_rest_crc", lambda obj: reads.append(obj.name) or real(obj))
    for phase in (2.0, 0.3):
        pose(arm, phase)
        assert not stack.centers_are_stale(mesh)
    assert reads == []  # a pose change never tags the Mesh: the held verdict is used
    mesh.data.vertices[3].co.z += 0.01
    mesh.data.update()
    bpy.context.view_layer.update()
    assert stack.centers_are_stale(mesh) and reads == ["Mesh"]


@pytest.mark.parametrize("same", [True, False])
def test_the_binds_kept_centres_are_left_alone_by_apply_and_removal(same):
    """The centres dqskin keeps with the bind (``dqskin_cor_center``, equal to the stack's or not) are
    neither read by the stack's tree nor changed by Apply and Remove: the stack writes a copy of its own."""
    from dqskin.blender import cor

    arm, mesh, bind, centers = _cor_setup()
    earlier = centers if same else centers + np.float32(0.01)
    attr = mesh.data.attributes.new(cor.CENTER_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
    attr.data.foreach_set("vector", earlier.astype(np.float32).ravel())
    names = sorted(a.name for a in mesh.data.attributes)
    record = stack.apply_to_stack(mesh, "cor", centers=centers)
    assert record["cor"]["attribute"] == cor_parts.STACK_CENTRES
    np.testing.assert_array_equal(_centre_attribute(mesh), centers)
    assert rigs.max_error(evaluated_positions(mesh), _cor_expected(arm, mesh, bind, centers), diag(mesh)) <= TOL
    stack.remove_from_stack(mesh)
    assert sorted(a.name for a in mesh.data.attributes) == names
    np.testing.assert_array_equal(cor_parts.read_vectors(mesh.data.attributes[cor.CENTER_ATTRIBUTE]),
                                  earlier.astype(np.float32).ravel())


def test_the_engine_rewriting_the_binds_centres_leaves_the_stack_as_applied(addon):
    """Compare, a Bake or the Skinner rewrite the bind's kept centres whenever a setting differs (here
    Sigma, changed and set back without Apply): what the stack renders stays what was applied, and it is
    not called out of date once the setting is back (a probe's case: the shared attribute moved the
    render by 7e-4 of the diagonal while the panel said up to date)."""
    from dqskin.blender import cor

    arm, mesh = three_bone_rig()
    pose(arm, 0.6)
    stack.apply_to_stack(mesh, "cor")
    bpy.context.view_layer.update()
    applied, shown = _centre_attribute(mesh).copy(), evaluated_positions(mesh)
    mesh.dqskin.cor_sigma = 0.3
    assert stack.centers_are_stale(mesh)
    other = cor.centers(mesh, read_bind(mesh, arm))  # what Compare's CoR copy computes and keeps
    assert np.abs(other - applied).max() > 1e-3
    mesh.dqskin.cor_sigma = 0.1
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    np.testing.assert_array_equal(_centre_attribute(mesh), applied)
    np.testing.assert_array_equal(evaluated_positions(mesh), shown)
    assert stack.remove_from_stack(mesh)


def test_a_users_attribute_with_a_centre_attributes_name_is_never_overwritten(addon):
    """The stack refuses a user's attribute named like its centres; the engine (Bind) refuses one named like
    the bind's, and its removal leaves such an attribute alone."""
    from dqskin.blender import cor
    from dqskin.errors import SkinningError

    arm, mesh = three_bone_rig()
    mine = mesh.data.attributes.new(stack.gn_cor.CENTER_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
    mine.data.foreach_set("vector", np.ones(3 * len(mesh.data.vertices), np.float32))
    with pytest.raises(SkinningError, match="dqskin_cor_stack_center"):
        stack.apply_to_stack(mesh, "cor")
    assert stack.stack_state(mesh) is None
    mesh.data.attributes.remove(mesh.data.attributes[stack.gn_cor.CENTER_ATTRIBUTE])
    mine = mesh.data.attributes.new(cor.CENTER_ATTRIBUTE, "FLOAT_VECTOR", "POINT")  # of dqskin's kind, not its
    mine.data.foreach_set("vector", np.ones(3 * len(mesh.data.vertices), np.float32))
    with pytest.raises(SkinningError, match="dqskin_cor_center.*did not write it"):
        cor.centers(mesh, read_bind(mesh, arm))
    assert np.array_equal(cor_parts.read_vectors(mesh.data.attributes[cor.CENTER_ATTRIBUTE]),
                          np.ones(3 * len(mesh.data.vertices), np.float32))
    mesh.data.attributes.remove(mesh.data.attributes[cor.CENTER_ATTRIBUTE])
    mine = mesh.data.attributes.new(cor.CENTER_ATTRIBUTE, "FLOAT", "POINT")
    mine.data.foreach_set("value", np.arange(len(mesh.data.vertices), dtype=np.float32))
    with pytest.raises(SkinningError, match="dqskin_cor_center"):
        cor.centers(mesh, read_bind(mesh, arm))
    cor.remove(mesh)
    kept = mesh.data.attributes[cor.CENTER_ATTRIBUTE]
    values = np.empty(len(mesh.data.vertices), np.float32)
    kept.data.foreach_get("value", values)
    assert kept.data_type == "FLOAT" and np.array_equal(values, np.arange(len(values), dtype=np.float32))


def _earlier_dqskins_stack(outcome):
    """A CoR stack as an earlier dqskin left it: its tree reads the bind's ``dqskin_cor_center``, where it
    wrote the centres, and its record says how: "added" (given centres, no record of the engine's: a
    script's ``centers=``) or "kept" (the engine's own). Made here from a new stack, with the add-on's
    handlers off (they would upgrade it): its tree made to read the old name, the attribute renamed.
    Returns (mesh, low vertices, centres, evaluated positions)."""
    from dqskin.blender import cor

    arm, mesh, low = _two_slot_rig()
    bind = read_bind(mesh, arm)
    if outcome == "added":
        record = stack.apply_to_stack(mesh, "cor", centers=stand_in_centers(mesh, bind))
    else:
        record = stack.apply_to_stack(mesh, "cor")
        mesh.data.attributes.remove(mesh.data.attributes[cor.CENTER_ATTRIBUTE])  # (one attribute, as "kept" was)
    assert (cor.RECORD in mesh.data) == (outcome == "kept")
    bpy.context.view_layer.update()
    before = evaluated_positions(mesh).copy()
    legacy = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE
    centres = _centre_attribute(mesh).copy()
    attr = mesh.data.attributes.new(legacy, "FLOAT_VECTOR", "POINT")
    assert attr.name == legacy
    attr.data.foreach_set("vector", centres.ravel())
    mesh.data.attributes.remove(mesh.data.attributes[stack.gn_cor.CENTER_ATTRIBUTE])
    tree = bpy.data.node_groups[record["cor"]["group"]]
    assert stack.gn_cor.retarget_centers(tree, stack.gn_cor.CENTER_ATTRIBUTE, legacy) == 1
    record["cor"]["attribute"] = outcome
    stack.save_record(mesh, record)
    mesh.data.update_tag()
    bpy.context.view_layer.update()
    assert np.array_equal(evaluated_positions(mesh), before)  # it reads the old attribute
    assert stack.stack_state(mesh)["cor"]["attribute"] == outcome  # (not upgraded: no handler)
    return mesh, low, centres, before


def _assert_upgraded(mesh, outcome, centres, before):
    legacy = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE
    assert stack.stack_state(mesh)["cor"]["attribute"] == cor_parts.STACK_CENTRES
    assert np.array_equal(_centre_attribute(mesh), centres)  # (the stack's own copy)
    tree = bpy.data.node_groups[stack.stack_state(mesh)["cor"]["group"]]
    assert stack.gn_cor.retarget_centers(tree, legacy, legacy + "?") == 0  # nothing reads the old name
    assert (legacy in mesh.data.attributes) == (outcome == "kept")  # an added one goes, the bind's stays
    bpy.context.view_layer.update()
    assert np.array_equal(evaluated_positions(mesh), before)  # its tree reads its own copy: the same render


@pytest.mark.parametrize("outcome", ["added", "kept"])
def test_a_stack_of_an_earlier_dqskin_gets_its_own_centres_at_load_and_renders_as_before(tmp_path, outcome):
    """At load, an earlier dqskin's stack (its tree read the bind's attribute, which Compare, a Bake or a
    Bind rewrite) is given its own copy: same render, the record says "stack", the bind's attribute is as
    it was before the stack. Then a Bind with another sigma rewrites the bind's centres, and the stack's
    render stays (before, that Bind rewrote what an "added" stack rendered: a script's own centres)."""
    import dqskin
    from dqskin.blender import cor

    mesh, _low, centres, before = _earlier_dqskins_stack(outcome)
    name, rig = mesh.name, mesh.modifiers["Armature"].object.name
    path = str(tmp_path / "earlier.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    dqskin.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=path)  # (load_post)
        mesh = bpy.data.objects[name]
        _assert_upgraded(mesh, outcome, centres, before)
        mesh.dqskin.cor_sigma = 0.05
        cor.centers(mesh, read_bind(mesh, bpy.data.objects[rig]))  # (what a Bind, Compare or Bake keep)
        assert not np.allclose(cor_parts.read_vectors(mesh.data.attributes[cor.CENTER_ATTRIBUTE]), centres.ravel())
        bpy.context.view_layer.update()
        assert np.array_equal(evaluated_positions(mesh), before)
        assert stack.remove_from_stack(mesh)
        assert stack.gn_cor.CENTER_ATTRIBUTE not in mesh.data.attributes
    finally:
        dqskin.unregister()


def test_enabling_the_addon_with_a_file_open_upgrades_an_earlier_dqskins_stack():
    import dqskin

    mesh, _low, centres, before = _earlier_dqskins_stack("added")
    dqskin.register()
    try:
        _assert_upgraded(mesh, "added", centres, before)
    finally:
        dqskin.unregister()


@pytest.mark.parametrize("outcome", ["added", "kept"])
def test_a_weight_refresh_of_a_stack_of_an_earlier_dqskin_upgrades_it_first(outcome):
    """The first weight refresh gives such a stack its own copy, then writes the new centres there: the
    engine's attribute is never taken for the stack's, no stray attribute is made, and Remove takes away
    what the stack made."""
    mesh, low, centres, _before = _earlier_dqskins_stack(outcome)
    mesh.vertex_groups["b1"].add(low[::2], 0.1, "REPLACE")  # a weight edit
    assert stack_refresh.refresh_weights(mesh) == "weights+centres"  # (called as its handler does)
    assert stack.stack_state(mesh)["cor"]["attribute"] == cor_parts.STACK_CENTRES
    assert not np.array_equal(_centre_attribute(mesh), centres)  # the new weights' centres, in its own copy
    from dqskin.blender import cor

    legacy = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE  # the engine's cache of the centres it computed, with its record
    assert cor.RECORD in mesh.data and np.array_equal(cor_parts.read_vectors(mesh.data.attributes[legacy]),
                                                      _centre_attribute(mesh).ravel())
    assert not [a.name for a in mesh.data.attributes if a.name.startswith(legacy + ".")]
    assert not stack.centers_are_stale(mesh)
    bpy.context.view_layer.update()
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    assert stack.remove_from_stack(mesh)
    assert stack.gn_cor.CENTER_ATTRIBUTE not in mesh.data.attributes


def test_linked_duplicates_of_an_earlier_dqskin_are_upgraded_together():
    """Alt+D twins share the mesh whose attribute both trees read: both move to the stack's own copy at
    once (one left reading the old attribute would lose it), each renders as before."""
    arm, mesh, bind, centers = _cor_setup()
    twin = mesh.copy()  # (Alt+D: the same mesh data)
    bpy.context.scene.collection.objects.link(twin)
    legacy = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE
    records = [stack.apply_to_stack(obj, "cor", centers=centers) for obj in (mesh, twin)]
    for obj, record, outcome in zip((mesh, twin), records, ("added", "kept")):  # (the twin found the attribute)
        tree = bpy.data.node_groups[record["cor"]["group"]]
        stack.gn_cor.retarget_centers(tree, stack.gn_cor.CENTER_ATTRIBUTE, legacy)
        record["cor"]["attribute"] = outcome
        stack.save_record(obj, record)
    values = _centre_attribute(mesh).copy()
    mesh.data.attributes.remove(mesh.data.attributes[stack.gn_cor.CENTER_ATTRIBUTE])
    mesh.data.attributes.new(legacy, "FLOAT_VECTOR", "POINT").data.foreach_set("vector", values.ravel())
    mesh.data.update_tag()
    bpy.context.view_layer.update()
    before = [evaluated_positions(o).copy() for o in (mesh, twin)]
    assert sorted(stack.upgrade_centres([twin])) == sorted([mesh.name, twin.name])
    assert legacy not in mesh.data.attributes  # (added by the first stack; no bind keeps it)
    bpy.context.view_layer.update()
    for obj, shown in zip((mesh, twin), before):
        assert stack.stack_state(obj)["cor"]["attribute"] == cor_parts.STACK_CENTRES
        assert np.array_equal(evaluated_positions(obj), shown)
    assert stack.upgrade_centres() == []  # (nothing left to upgrade)
    assert stack.remove_from_stack(mesh) and stack.remove_from_stack(twin)
    assert stack.gn_cor.CENTER_ATTRIBUTE not in mesh.data.attributes


def test_an_earlier_dqskins_stack_in_edit_mode_is_left_for_later():
    """A review found that enabling the add-on with the mesh in Edit Mode read the old attribute as zeros,
    wrote them as the stack's copy and removed the original. Edit Mode is left alone; leaving it, the next
    upgrade moves the real centres."""
    import dqskin

    mesh, _low, centres, before = _earlier_dqskins_stack("added")
    legacy = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE
    bpy.context.view_layer.objects.active = mesh
    bpy.ops.object.mode_set(mode="EDIT")
    dqskin.register()
    try:
        assert stack.stack_state(mesh)["cor"]["attribute"] == "added"  # not upgraded in Edit Mode
        assert legacy in mesh.data.attributes
        bpy.ops.object.mode_set(mode="OBJECT")
        bpy.context.view_layer.update()  # (the weight refresh after Edit Mode upgrades it, from the real values)
        _assert_upgraded(mesh, "added", centres, before)
    finally:
        dqskin.unregister()


def test_a_copy_sharing_an_earlier_dqskins_tree_is_upgraded_with_it():
    """A Shift+D copy has a mesh of its own and the original's tree: upgrading the original alone pointed the
    shared tree at an attribute the copy's mesh did not have (its render lost its centres, a review found).
    Both move together."""
    mesh, _low, centres, before = _earlier_dqskins_stack("added")
    copy = mesh.copy()
    copy.data = mesh.data.copy()  # (Shift+D: a mesh of its own, the same modifiers and record)
    bpy.context.scene.collection.objects.link(copy)
    bpy.context.view_layer.update()
    shown = evaluated_positions(copy).copy()
    assert sorted(stack.upgrade_centres([mesh])) == sorted([mesh.name, copy.name])
    _assert_upgraded(mesh, "added", centres, before)
    _assert_upgraded(copy, "added", centres, shown)


def test_an_earlier_dqskins_twin_upgraded_alone_leaves_no_attribute_nobody_owns():
    """Alt+D twins of an earlier dqskin, "added" and "kept", the "added" one removed: the upgrade kept the old
    attribute for "kept" although no bind's record was beside it, and then every Bind refused it as the
    user's ("rename it"). Such an attribute is now removed; a Bind works."""
    from dqskin.blender import cor

    arm, mesh, bind, centers = _cor_setup()
    twin = mesh.copy()  # (Alt+D: the same mesh data)
    bpy.context.scene.collection.objects.link(twin)
    legacy = stack.gn_cor.LEGACY_CENTER_ATTRIBUTE
    records = [stack.apply_to_stack(obj, "cor", centers=centers) for obj in (mesh, twin)]
    for obj, record, outcome in zip((mesh, twin), records, ("added", "kept")):
        stack.gn_cor.retarget_centers(bpy.data.node_groups[record["cor"]["group"]], stack.gn_cor.CENTER_ATTRIBUTE,
                                      legacy)
        record["cor"]["attribute"] = outcome
        stack.save_record(obj, record)
    values = _centre_attribute(mesh).copy()
    mesh.data.attributes.remove(mesh.data.attributes[stack.gn_cor.CENTER_ATTRIBUTE])
    mesh.data.attributes.new(legacy, "FLOAT_VECTOR", "POINT").data.foreach_set("vector", values.ravel())
    assert stack.remove_from_stack(mesh)  # (the "added" one: its attribute stays, the twin reads it)
    assert legacy in twin.data.attributes and cor.RECORD not in twin.data
    assert stack.upgrade_centres() == [twin.name]
    assert legacy not in twin.data.attributes
    cor.centers(twin, read_bind(twin, arm))  # a Bind: not refused
    assert stack.remove_from_stack(twin)


def test_removing_a_stack_on_a_linked_mesh_leaves_the_librarys_attributes(tmp_path):
    """A local object using a library's mesh keeps its centres in a holder; its Remove must not touch the
    library mesh's own attributes (there, the library character's CoR stack reads them)."""
    arm, mesh = three_bone_rig()
    stack.apply_to_stack(mesh, "cor")
    mesh_name = mesh.name
    lib = _save_character_library(tmp_path, arm, mesh)
    with bpy.data.libraries.load(lib, link=True) as (_src, dst):
        dst.collections = ["Character"]
    rig = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    linked_mesh = bpy.data.objects[mesh_name].data
    names = sorted(a.name for a in linked_mesh.attributes)
    assert stack.gn_cor.CENTER_ATTRIBUTE in names
    local = bpy.data.objects.new("Local", linked_mesh)
    bpy.context.scene.collection.objects.link(local)
    local.modifiers.new("Armature", "ARMATURE").object = rig
    record = stack.apply_to_stack(local, "cor")
    assert record["cor"]["centers_object"]
    assert stack.remove_from_stack(local)
    assert sorted(a.name for a in linked_mesh.attributes) == names


def test_linked_duplicates_of_an_earlier_and_a_new_stack_leave_nothing_behind():
    """Alt+D twins sharing a mesh, one stack an earlier dqskin's (it reads the old attribute), the other
    new: removing both leaves no copy of the centres (the next Apply would refuse it as a user's)."""
    arm, mesh, bind, centers = _cor_setup()
    twin = mesh.copy()  # (Alt+D: the same mesh data)
    bpy.context.scene.collection.objects.link(twin)
    stack.apply_to_stack(mesh, "cor", centers=centers)
    old = stack.apply_to_stack(twin, "cor", centers=centers)
    old["cor"]["attribute"] = "kept"  # the twin's, as an earlier dqskin recorded it
    stack.save_record(twin, old)
    assert stack.remove_from_stack(mesh)
    assert stack.remove_from_stack(twin)
    assert stack.gn_cor.CENTER_ATTRIBUTE not in mesh.data.attributes
    stack.apply_to_stack(mesh, "cor", centers=centers)  # not refused
    assert stack.remove_from_stack(mesh)


# --- the operators (headless, with the add-on registered) --------------------------------------------
@pytest.fixture
def addon():
    import dqskin

    dqskin.register()
    try:
        yield
    finally:
        dqskin.unregister()


def _activate(obj):
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def _reports(capsys):
    return capsys.readouterr()


@pytest.mark.parametrize("bind_method", [None, 'COR', 'DQS'])
def test_centres_computed_by_apply_leave_with_removal_unless_a_bind_keeps_them(addon, bind_method):
    """Apply with "cor" on a mesh without kept centres computes them (the bind's, kept with the .blend);
    Remove takes them away again when no CoR bind holds them: the mesh ends as it began. A mesh bound
    with CoR keeps its centres (the bind's, computed once, reused by the Skinner, preview and bake); a
    mesh bound with DQS (every sample rig) kept them too, left behind by Remove."""
    from dqskin.blender import cor

    arm, mesh = three_bone_rig()
    _activate(mesh)
    bound = bind_method == 'COR'
    if bind_method:
        mesh.dqskin.method = bind_method
        assert bpy.ops.dqskin.bind() == {'FINISHED'}
    attributes, record = sorted(a.name for a in mesh.data.attributes), sorted(mesh.data.keys())
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}
    assert cor.status(mesh) is not None
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}  # a re-apply uses the same centres
    assert cor.status(mesh) is not None
    assert bpy.ops.dqskin.remove_from_stack() == {'FINISHED'}
    assert sorted(a.name for a in mesh.data.attributes) == attributes
    assert sorted(mesh.data.keys()) == record
    assert (cor.status(mesh) is not None) == bound
    # CoR replaced by another method: the centres it made go with it
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}
    assert bpy.ops.dqskin.apply_to_stack(method='LBS') == {'FINISHED'}
    assert (cor.status(mesh) is not None) == bound
    assert bpy.ops.dqskin.remove_from_stack() == {'FINISHED'}
    assert sorted(a.name for a in mesh.data.attributes) == attributes and sorted(mesh.data.keys()) == record


def test_operator_applies_the_mesh_method_and_removes(addon):
    arm, mesh = three_bone_rig()
    before = modifier_dump(mesh)
    mesh.dqskin.method = 'BLEND'
    mesh.dqskin.blend_group = "blend"
    _activate(mesh)
    ours = skin(mesh, "blend", blend_group="blend")
    assert bpy.ops.dqskin.apply_to_stack() == {'FINISHED'}
    assert stack.stack_state(mesh)["method"] == "blend"
    assert [m.name for m in mesh.modifiers] == ["Armature", stack.BLEND_MODIFIER]
    assert rigs.max_error(evaluated_positions(mesh), ours.astype(np.float64), diag(mesh)) <= 1.3e-6
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}  # replaces what is there
    assert stack.stack_state(mesh)["method"] == "cor"
    assert bpy.ops.dqskin.remove_from_stack() == {'FINISHED'}
    assert modifier_dump(mesh) == before and stack.stack_state(mesh) is None
    assert not [o for o in bpy.data.objects if o.name.startswith("dqskin")]
    assert bpy.ops.dqskin.remove_from_stack() == {'CANCELLED'}  # nothing left to remove


def test_operator_on_the_rig_does_every_mesh(addon):
    arm, mesh = three_bone_rig()
    other = mesh.copy()
    other.data = mesh.data.copy()
    other.name = "Other"
    bpy.context.scene.collection.objects.link(other)
    loose = rigs.make_mesh(bpy, *rigs.cylinder(segments=6, rings=3, length=1.0))  # deformed by nothing
    mesh.dqskin.method = 'LBS'
    other.dqskin.method = 'DQS'
    _activate(arm)
    assert bpy.ops.dqskin.apply_to_stack() == {'FINISHED'}
    assert stack.stack_state(mesh)["method"] == "lbs" and stack.stack_state(other)["method"] == "dqs"
    assert stack.stack_state(loose) is None
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}
    assert {stack.stack_state(o)["method"] for o in (mesh, other)} == {"cor"}
    assert bpy.ops.dqskin.remove_from_stack() == {'FINISHED'}
    assert stack.stack_state(mesh) is None and stack.stack_state(other) is None
    assert [m.name for m in other.modifiers] == ["Armature"]


def test_operator_reports_and_changes_nothing_on_bad_input(addon):
    arm, mesh = three_bone_rig()
    before = modifier_dump(mesh)
    mesh.dqskin.method = 'BLEND'
    mesh.dqskin.blend_group = ""
    _activate(mesh)
    with pytest.raises(RuntimeError, match=r"blend needs its vertex group \(the per-vertex LBS/DQS factor\), "
                                           r"and none is set; set Blend Group"):  # bpy.ops: ERROR reports
        bpy.ops.dqskin.apply_to_stack()
    assert modifier_dump(mesh) == before and stack.stack_state(mesh) is None
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="No active object"):
        bpy.ops.dqskin.apply_to_stack()
    _activate(mesh)
    bpy.ops.object.mode_set(mode="EDIT")
    assert not bpy.ops.dqskin.apply_to_stack.poll()
    bpy.ops.object.mode_set(mode="OBJECT")


def test_operator_refuses_while_the_live_preview_copy_is_on(addon):
    arm, mesh = three_bone_rig()
    _activate(mesh)
    bpy.ops.dqskin.bind()
    mesh.dqskin.preview_copy = True  # the copy hides the original and turns its Armature modifier off
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert mesh.dqskin.preview and mesh.dqskin.preview_object is not None
    with pytest.raises(RuntimeError, match="Live Preview copy is on"):
        bpy.ops.dqskin.apply_to_stack()
    assert stack.stack_state(mesh) is None
    bpy.ops.dqskin.preview_toggle()


def test_operator_keeps_a_live_preview_in_the_stack(addon):
    """The Live Preview's stack (no copy) becomes the user's own on Apply to Stack; Remove takes it out
    and turns the preview off."""
    arm, mesh = three_bone_rig()
    _activate(mesh)
    mesh.dqskin.method = 'BLEND'
    mesh.dqskin.blend_group = "blend"
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert stack.stack_state(mesh)["preview"] and stack.stack_state(mesh)["method"] == "blend"
    assert bpy.ops.dqskin.apply_to_stack(method='DQS') == {'FINISHED'}
    assert not mesh.dqskin.preview
    assert stack.stack_state(mesh)["method"] == "dqs" and not stack.stack_state(mesh)["preview"]
    assert [m.name for m in mesh.modifiers] == ["Armature"]
    mesh.dqskin.method = 'COR'
    mesh.dqskin.preview = False
    assert bpy.ops.dqskin.remove_from_stack() == {'FINISHED'}
    assert stack.stack_state(mesh) is None
    mesh.dqskin.preview = True
    assert stack.stack_state(mesh)["preview"] and stack.stack_state(mesh)["method"] == "cor"
    assert bpy.ops.dqskin.remove_from_stack() == {'FINISHED'}
    assert not mesh.dqskin.preview and stack.stack_state(mesh) is None
    assert [m.name for m in mesh.modifiers] == ["Armature"]


@pytest.mark.parametrize("how", ["deleted", "removed"])
def test_a_cor_stack_whose_rig_is_gone_says_what_mends_it(addon, how):
    """The interface's Delete leaves the rig in no scene (the deformer's tree still uses it, so Blender
    keeps it, and the mesh keeps its pose); a script's removal leaves the Armature modifier without one
    (the helpers follow nothing). Either way the panel says so, not "Apply again" (which cannot mend it),
    and Remove gives the mesh back its rest shape (a probe saw "Centres out of date: Apply again", and
    Apply refused)."""
    from test_ui_support import panel_labels

    from dqskin.ui.panels import VIEW3D_PT_dqskin_stack

    arm, mesh = three_bone_rig()
    pose(arm, 0.6)
    stack.apply_to_stack(mesh, "cor")
    _activate(mesh)
    assert stack.armature_gone(mesh) is None
    name = arm.name
    if how == "deleted":
        mesh.shape_key_add(name="Basis")
        corrective = mesh.shape_key_add(name="corrective")  # driven by the rig: a driver is no use of it
        driver = corrective.driver_add("value").driver
        target = driver.variables.new().targets[0]
        target.id = arm
        target.data_path = 'pose.bones["b1"].rotation_quaternion[1]'
        with bpy.context.temp_override(selected_objects=[arm], active_object=arm, object=arm):
            assert bpy.ops.object.delete() == {"FINISHED"}
        assert name in bpy.data.objects  # (kept: the tree uses it)
        expected = f"Its armature '{name}' was deleted (it is in no collection)"
    else:
        bpy.data.objects.remove(arm)
        expected = "Its Armature modifier 'Armature' has no armature"
    bpy.context.view_layer.update()
    assert stack.armature_gone(mesh) == expected
    labels = " ".join(panel_labels(VIEW3D_PT_dqskin_stack, bpy.context))
    assert f"{expected}: Remove, or put the rig back and Apply Again" in labels, labels
    assert "Apply again" not in labels
    with pytest.raises(RuntimeError, match="was deleted|has no armature"):  # Apply Again refuses, changing nothing
        bpy.ops.dqskin.apply_to_stack()
    assert stack.stack_state(mesh)["method"] == "cor" and (how == "removed" or name in bpy.data.objects)
    assert bpy.ops.dqskin.remove_from_stack() == {"FINISHED"}
    assert name not in bpy.data.objects and mesh.modifiers["Armature"].object is None  # as Blender's Delete
    np.testing.assert_allclose(evaluated_positions(mesh), _rest(mesh), rtol=0, atol=1e-6)


def test_turning_the_live_preview_off_completes_the_delete_of_its_rig(addon):
    """The Live Preview's CoR stack also kept a rig deleted in the interface: turning the preview off takes
    the stack out as Remove does, rig included, and the mesh ends at rest."""
    from dqskin.blender import live

    arm, mesh = three_bone_rig()
    pose(arm, 0.6)
    mesh.dqskin.method = 'COR'
    _activate(mesh)
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    mesh.dqskin.preview = True
    assert live.in_stack(mesh)
    name = arm.name
    with bpy.context.temp_override(selected_objects=[arm], active_object=arm, object=arm):
        assert bpy.ops.object.delete() == {"FINISHED"}
    mesh.dqskin.preview = False
    assert stack.stack_state(mesh) is None and name not in bpy.data.objects
    np.testing.assert_allclose(evaluated_positions(mesh), _rest(mesh), rtol=0, atol=1e-6)


def test_remove_keeps_a_deleted_rig_that_something_else_uses(addon):
    """Remove completes the Delete of a rig only when nothing but the mesh refers to it: another mesh's
    Armature modifier keeps it (and that mesh its deformation), as does a rig in a collection of no scene."""
    arm, mesh = three_bone_rig()
    clothes = bpy.data.objects.new("Clothes", mesh.data.copy())
    bpy.context.scene.collection.objects.link(clothes)
    clothes.modifiers.new("Armature", "ARMATURE").object = arm
    stack.apply_to_stack(mesh, "cor")
    with bpy.context.temp_override(selected_objects=[arm], active_object=arm, object=arm):
        assert bpy.ops.object.delete() == {"FINISHED"}
    assert stack.armature_gone(mesh) == f"Its armature '{arm.name}' was deleted (it is in no collection)"
    with pytest.raises(stack.SkinningError, match="was deleted"):  # a first Apply on it too
        stack.apply_to_stack(clothes, "cor")
    assert stack.stack_state(clothes) is None
    _activate(mesh)
    assert bpy.ops.dqskin.remove_from_stack() == {"FINISHED"}
    assert arm.name in bpy.data.objects and clothes.modifiers["Armature"].object is arm
    kept = bpy.data.collections.new("Stored")  # a rig in a collection of no scene is not deleted
    kept.objects.link(arm)
    stack.apply_to_stack(mesh, "cor")
    assert stack.armature_gone(mesh) is None
    assert stack.remove_from_stack(mesh, finish_delete=True) and arm.name in bpy.data.objects


def test_operator_reapplies_stale_centres(addon, monkeypatch):
    """Where the centres are stale (here: the weight refresh held off, as for a file edited without the
    add-on; test_nodes_engine_keeps_weights_current has the refresh) the operator computes them again."""
    arm, mesh = three_bone_rig()
    _activate(mesh)
    monkeypatch.setattr(stack_refresh, "refresh_weights", lambda mesh_object: None)
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}
    first = _centre_attribute(mesh)
    mesh.vertex_groups["b1"].add(list(range(40)), 1.0, "REPLACE")
    bpy.context.view_layer.update()
    assert stack.centers_are_stale(mesh)
    assert bpy.ops.dqskin.apply_to_stack(method='COR') == {'FINISHED'}
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    expected, _bind = _rotation_centers_of_bind(mesh, arm)
    np.testing.assert_allclose(_centre_attribute(mesh), expected.astype(np.float32), rtol=0, atol=1e-7)
    assert np.abs(_centre_attribute(mesh) - first).max() > 1e-4


@pytest.mark.parametrize("method", ["DQS", "COR"])
def test_operators_are_undoable(addon, method):
    """ed.undo works headless with bpy 5.0 (a script call pushes its step with the undo argument)."""
    arm, mesh = three_bone_rig()
    name = mesh.name
    _activate(mesh)
    mesh.dqskin.method = 'LBS'
    mesh.modifiers["Armature"].use_deform_preserve_volume = False
    before = modifier_dump(mesh)
    counts = (len(bpy.data.objects), len(bpy.data.node_groups), len(bpy.data.collections))
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.dqskin.apply_to_stack('EXEC_DEFAULT', True, method=method) == {'FINISHED'}
    assert stack.stack_state(bpy.data.objects[name]) is not None
    bpy.ops.ed.undo()
    mesh = bpy.data.objects[name]
    assert stack.stack_state(mesh) is None and modifier_dump(mesh) == before
    assert (len(bpy.data.objects), len(bpy.data.node_groups), len(bpy.data.collections)) == counts
    # and Remove is undone back to the stack
    _activate(mesh)
    assert bpy.ops.dqskin.apply_to_stack(method=method) == {'FINISHED'}
    applied = modifier_dump(mesh)
    bpy.ops.ed.undo_push(message="applied")
    assert bpy.ops.dqskin.remove_from_stack('EXEC_DEFAULT', True) == {'FINISHED'}
    bpy.ops.ed.undo()
    mesh = bpy.data.objects[name]
    assert stack.stack_state(mesh)["method"] == method.lower() and modifier_dump(mesh) == applied


def test_cor_tree_uses_the_per_vertex_hemisphere():
    """Two sibling bones turned 100 degrees each way about their axis (200 degrees apart): a vertex
    weighted to both needs the per-vertex, slot-order sign (Blender's and dqskin's rule). The tree has it
    (the removed "groups" engine signed each bone against its parent only and was off by > 1e-2 here)."""
    arm = rigs.make_armature(bpy, [
        ("root", (0, 0, 0), (0, 1, 0), 0.0, None),
        ("left", (0, 1, 0), (0, 2, 0), 0.0, "root", True),
        ("right", (0, 1, 0), (0, 2, 0), 0.0, "root", True),
    ])
    verts, faces = rigs.cylinder(radius=0.3, segments=8, rings=5, length=2.0)
    mesh = rigs.make_mesh(bpy, verts, faces)
    w = np.tile([[0.6, 0.4]], (len(verts), 1))
    rigs.assign_weights(mesh, ["root", "left", "right"], np.tile([[1, 2]], (len(verts), 1)), w)
    rigs.add_armature_modifier(mesh, arm)
    rigs.set_pose(arm, "left", quaternion=rigs.axis_angle((0, 1, 0), 100))
    rigs.set_pose(arm, "right", quaternion=rigs.axis_angle((0, 1, 0), -100))
    bpy.context.view_layer.update()
    bind = read_bind(mesh, arm)
    centers = stand_in_centers(mesh, bind)
    expected = _cor_expected(arm, mesh, bind, centers)
    stack.apply_to_stack(mesh, "cor", centers=centers)
    err = rigs.max_error(evaluated_positions(mesh), expected, diag(mesh))
    assert err <= TOL, err


def test_a_refused_reapply_keeps_the_stack_there():
    arm, mesh, bind, centers = _cor_setup()
    stack.apply_to_stack(mesh, "cor", centers=centers)
    applied = modifier_dump(mesh), stack.stack_state(mesh)
    with pytest.raises(stack.SkinningError, match="blend needs its vertex group .*'nope' is not one of its vertex"):
        stack.apply_to_stack(mesh, "blend", blend_group="nope")
    with pytest.raises(stack.SkinningError, match="NaN"):
        stack.apply_to_stack(mesh, "cor", centers=np.full_like(centers, np.nan))
    assert (modifier_dump(mesh), stack.stack_state(mesh)) == applied
    stack.apply_to_stack(mesh, "blend", blend_group="blend")  # an accepted re-apply replaces it
    assert stack.stack_state(mesh)["method"] == "blend"
    assert not [o for o in bpy.data.objects if o.name.startswith("dqskin")]


def _two_slot_rig():
    """The three-bone rig with at most two influences per vertex (b0+b1 below y=1.5, b1+b2 above)."""
    arm, mesh = three_bone_rig()
    low = [v.index for v in mesh.data.vertices if v.co.y < 1.5]
    high = [v.index for v in mesh.data.vertices if v.co.y >= 1.5]
    mesh.vertex_groups["b2"].remove(low)
    mesh.vertex_groups["b0"].remove(high)
    rigs.set_pose(arm, "b2", scale=(1, 1, 1))  # unscaled: the stack and dqskin's Skinner agree to TOL
    bpy.context.view_layer.update()
    return arm, mesh, low


def test_cor_tree_keeps_weights_current(addon):
    """While dqskin is installed a weight edit (VertexGroup.add) reaches the CoR tree's copied weights
    and its centres: the stack equals dqskin's own CoR with the new weights, also when a vertex gained more
    influences than the tree had slots (rebuilt in place)."""
    arm, mesh, low = _two_slot_rig()
    stack.apply_to_stack(mesh, "cor")
    record = stack.stack_state(mesh)
    assert record["cor"]["slots"] == 2
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    before = evaluated_positions(mesh)
    mesh.vertex_groups["b1"].add(low[::3], 0.05, "REPLACE")  # weight-only edit
    bpy.context.view_layer.update()  # the edit's update: the refresh writes the copy (and the centres)
    got = evaluated_positions(mesh)
    assert np.abs(got - before).max() > 1e-3
    assert rigs.max_error(got, skin(mesh, "cor"), diag(mesh)) <= TOL
    assert not stack.centers_are_stale(mesh)
    mesh.vertex_groups["b2"].add(low[:6], 0.5, "REPLACE")  # three influences now: one slot more
    bpy.context.view_layer.update()
    assert stack.stack_state(mesh)["cor"]["slots"] == 3
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    assert [m.name for m in mesh.modifiers] == ["Armature", stack.COR_MODIFIER]
    assert stack.remove_from_stack(mesh)
    assert not [a.name for a in mesh.data.attributes if a.name.startswith("dqskin_cor_bone")]


def test_a_slot_more_never_writes_over_a_users_attribute(addon, capsys):
    """A weight edit that needs a slot more wrote that slot's copy over a user's attribute of its name
    (``dqskin_cor_bone_2``, made after Apply): now the copy stays as it was, the user's values are kept,
    one line says why, and Apply again refuses with the same names until they are renamed."""
    arm, mesh, low = _two_slot_rig()
    stack.apply_to_stack(mesh, "cor")
    mine = mesh.data.attributes.new("dqskin_cor_bone_2", "INT", "POINT")
    values = np.arange(len(mesh.data.vertices), dtype=np.int32)
    mine.data.foreach_set("value", values)
    before = evaluated_positions(mesh)
    mesh.vertex_groups["b2"].add(low[:6], 0.5, "REPLACE")  # three influences now: a slot more
    bpy.context.view_layer.update()
    mesh.vertex_groups["b2"].add(low[:6], 0.6, "REPLACE")  # and again: said once
    bpy.context.view_layer.update()
    assert stack.stack_state(mesh)["cor"]["slots"] == 2
    kept = np.empty_like(values)
    mesh.data.attributes["dqskin_cor_bone_2"].data.foreach_get("value", kept)
    np.testing.assert_array_equal(kept, values)
    np.testing.assert_array_equal(evaluated_positions(mesh), before)
    said = [line for line in capsys.readouterr().out.splitlines() if "dqskin_cor_bone_2" in line]
    assert len(said) == 1 and "rename them" in said[0], said
    assert stack.centers_are_stale(mesh)
    with pytest.raises(stack.SkinningError, match="dqskin_cor_bone_2"):
        stack.apply_to_stack(mesh, "cor")
    mine.name = "my_bones"
    stack.apply_to_stack(mesh, "cor")
    assert stack.stack_state(mesh)["cor"]["slots"] == 3
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    mesh.data.attributes["my_bones"].data.foreach_get("value", kept)
    np.testing.assert_array_equal(kept, values)


def test_a_linked_duplicate_follows_a_slot_more_with_its_original(addon, capsys):
    """Alt+D shares the mesh: the object refreshed first writes the new slot's attributes, which the other
    must take as dqskin's own, not as a user's (it stayed at the old slots, stale, and Apply refused)."""
    arm, mesh, low = _two_slot_rig()
    stack.apply_to_stack(mesh, "cor")
    twin = mesh.copy()  # Alt+D: the same mesh data, and a copy of the record
    twin.name = "Twin"
    bpy.context.scene.collection.objects.link(twin)
    bpy.context.view_layer.update()
    mesh.vertex_groups["b2"].add(low[:6], 0.5, "REPLACE")  # a slot more, for both
    bpy.context.view_layer.update()
    assert stack.stack_state(mesh)["cor"]["slots"] == stack.stack_state(twin)["cor"]["slots"] == 3
    assert not stack.centers_are_stale(twin)
    assert "rename them" not in capsys.readouterr().out
    stack.apply_to_stack(twin, "cor")  # (refused before, naming the original's slot attributes)
    for obj in (mesh, twin):
        assert rigs.max_error(evaluated_positions(obj), skin(obj, "cor"), diag(obj)) <= TOL, obj.name


def test_a_long_recomputation_after_a_weight_edit_is_said_on_the_console(addon, capsys, monkeypatch):
    """The handler that recomputes the centres after a weight edit freezes Blender while it runs: a second
    or more is said in one line (headless there is no progress cursor to show)."""
    import time

    arm, mesh, low = _two_slot_rig()
    stack.apply_to_stack(mesh, "cor")
    real = stack.default_centers
    monkeypatch.setattr(stack, "default_centers", lambda *a, **k: (time.sleep(1.0), real(*a, **k))[1])
    mesh.vertex_groups["b1"].add(low[::3], 0.05, "REPLACE")
    bpy.context.view_layer.update()
    said = [line for line in capsys.readouterr().out.splitlines() if "recomputed" in line]
    assert len(said) == 1 and said[0].startswith("dqskin: Mesh: CoR centres recomputed"), said
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL


def test_cor_tree_over_several_bone_groups_equals_the_engine(addon):
    """A rig with more bones than a bone group holds (70 in a chain: two groups, 64 + 6): the transform of
    every bone, at both sides of the groups' border, reaches the tree (the stack equals dqskin's CoR
    while every bone turns its own way), a rebuild in place for a slot more fills the same two groups again,
    and removal takes them away."""
    from dqskin.blender import gn_cor

    count, step = 70, 0.1
    arm = rigs.make_armature(bpy, [(f"c{i:02d}", (0, i * step, 0), (0, (i + 1) * step, 0), 0.0,
                                    f"c{i - 1:02d}" if i else None, bool(i)) for i in range(count)])
    verts, faces = rigs.cylinder(radius=0.05, segments=8, rings=4 * count + 1, length=count * step)
    mesh = rigs.make_mesh(bpy, verts, faces)
    centre = verts[:, 1] / step - 0.5
    first = np.clip(np.floor(centre).astype(int), 0, count - 2)
    indices = np.stack([first, first + 1], axis=1)
    weights = np.exp(-((indices - centre[:, None]) ** 2) / 0.5)
    rigs.assign_weights(mesh, [f"c{i:02d}" for i in range(count)], indices, weights)
    rigs.add_armature_modifier(mesh, arm)
    for i, pb in enumerate(arm.pose.bones):
        pb.rotation_mode = "XYZ"
        pb.rotation_euler = (0.04 * np.sin(i), 0.3 * np.cos(0.7 * i), 0.05)
    bpy.context.view_layer.update()
    stack.apply_to_stack(mesh, "cor")
    group = bpy.data.node_groups[stack.stack_state(mesh)["cor"]["group"]]
    groups = gn_cor.bone_groups(group)
    sizes = [len([n for n in g.nodes if n.bl_idname == "GeometryNodeObjectInfo"]) for g in groups]
    assert sizes == [gn_cor.BONE_GROUP_SIZE, count - gn_cor.BONE_GROUP_SIZE]
    read = [n.inputs["Object"].default_value for n in group.nodes if n.bl_idname == "GeometryNodeObjectInfo"]
    assert not [o for o in read if o is not None and o.get(cor_parts.HELPER_TAG)]  # the helpers are the groups'
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    mesh.vertex_groups["c40"].add([v.index for v in mesh.data.vertices if 4.0 <= v.co.y < 4.2], 0.3, "REPLACE")
    bpy.context.view_layer.update()  # three influences there now: the tree is rebuilt for a slot more
    assert stack.stack_state(mesh)["cor"]["slots"] == 3
    assert gn_cor.bone_groups(group) == groups
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    assert not stack.missing_parts(mesh)
    bpy.data.node_groups.remove(groups[1])  # deleted by hand: the bones it read are named gone
    assert stack.missing_parts(mesh) == ["bone group 1"]
    assert stack.remove_from_stack(mesh)
    assert not [g for g in bpy.data.node_groups if g.name.startswith("dqskin")]


def test_cor_tree_weights_in_weight_paint_mode(addon):
    """In Weight Paint mode the copied weights follow at once, the centres once the mode is left."""
    arm, mesh, low = _two_slot_rig()
    stack.apply_to_stack(mesh, "cor")
    bpy.context.view_layer.objects.active = mesh
    mesh.select_set(True)
    with bpy.context.temp_override(active_object=mesh, object=mesh):
        assert bpy.ops.object.mode_set(mode="WEIGHT_PAINT") == {"FINISHED"}
    old_centres = _centre_attribute(mesh).copy()
    mesh.vertex_groups["b1"].add(low[::2], 0.1, "REPLACE")
    bpy.context.view_layer.update()
    bind = read_bind(mesh, arm)
    expected = _cor_expected(arm, mesh, bind, old_centres)  # the new weights, the centres of the old ones
    assert rigs.max_error(evaluated_positions(mesh), expected, diag(mesh)) <= TOL
    assert stack.centers_are_stale(mesh)
    with bpy.context.temp_override(active_object=mesh, object=mesh):
        bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL


@pytest.mark.parametrize("mapping", ["STRAIGHT", "CURVED"])
def test_cor_with_b_bones_equals_the_engine(mapping):
    """B-Bones in the "nodes" deformer: a virtual bone per segment joint (a helper following the joint, the
    weight split between the two joints around the vertex), equal to dqskin's CoR Skinner with B-Bones."""
    arm, mesh = three_bone_rig()
    rigs.set_pose(arm, "b2", scale=(1, 1, 1))  # unscaled: the stack and the Skinner agree to TOL
    bone = arm.data.bones["b1"]
    bone.bbone_segments = 3  # joints at thirds: the rings (every 0.25) fall between them
    if hasattr(bone, "bbone_mapping_mode"):
        bone.bbone_mapping_mode = mapping
    pb = arm.pose.bones["b1"]
    pb.bbone_curveinx, pb.bbone_curveoutz, pb.bbone_rollin = 0.3, -0.2, 0.4
    pb.bbone_easein, pb.bbone_easeout = 0.5, 1.5
    bpy.context.view_layer.update()
    record = stack.apply_to_stack(mesh, "cor")
    assert len(record["cor"]["helpers"]) == 2 + 4  # b0, b2 and b1's four joints
    assert record["cor"]["slots"] > 3  # a B-Bone weight is split over two joints
    for phase in (0.4, 1.0):
        pose(arm, phase)
        rigs.set_pose(arm, "b2", scale=(1, 1, 1))
        bpy.context.view_layer.update()
        got = evaluated_positions(mesh)
        err = rigs.max_error(got, skin(mesh, "cor"), diag(mesh))
        assert err <= TOL, err
    # The same weights as plain bones move differently: the segments do matter.
    assert rigs.max_error(got, _cor_expected(arm, mesh, read_bind(mesh, arm), _centre_attribute(mesh)),
                          diag(mesh)) > 1e-3
    assert stack.remove_from_stack(mesh)
    assert not [o for o in bpy.data.objects if o.name.startswith("dqskin")]


def test_removing_a_duplicates_stack_keeps_the_originals():
    """A duplicate (Shift+D, a bake's copy) carries the record and the modifiers; removing its stack restores
    the duplicate and leaves the original's node group and helpers working."""
    arm, mesh = three_bone_rig()
    rigs.set_pose(arm, "b2", scale=(1, 1, 1))
    bpy.context.view_layer.update()
    stack.apply_to_stack(mesh, "cor")
    expected = evaluated_positions(mesh)
    twin = mesh.copy()
    twin.data = mesh.data.copy()
    bpy.context.scene.collection.objects.link(twin)
    assert stack.remove_from_stack(twin)
    assert [m.name for m in twin.modifiers] == ["Armature"] and twin.modifiers[0].show_viewport
    np.testing.assert_allclose(evaluated_positions(mesh), expected, atol=1e-6)
    assert stack.remove_from_stack(mesh)
    assert not [g for g in bpy.data.node_groups if g.name.startswith("dqskin")]
    assert not [o for o in bpy.data.objects if o.name.startswith("dqskin")]


# --- what dqskin made is found by its tags, never by its name (found by a new-user probe) --------------
def _named_rig(arm_name, bone_names, mesh_name, x):
    """Two bones along +Y at x, a cylinder weighted across their joint, posed with a bend."""
    from mathutils import Matrix

    first, second = bone_names
    arm = rigs.make_armature(bpy, [(first, (0, 0, 0), (0, 1, 0), 0.0, None),
                                   (second, (0, 1, 0), (0, 2, 0), 0.0, first, True)],
                             name=arm_name, matrix_world=Matrix.Translation((x, 0, 0)))
    verts, faces = rigs.cylinder(segments=12, rings=9, length=2.0)
    mesh = rigs.make_mesh(bpy, verts, faces, name=mesh_name, matrix_world=Matrix.Translation((x, 0, 0)))
    w = np.clip(verts[:, 1] - 0.5, 0.0, 1.0)
    rigs.assign_weights(mesh, [first, second], np.tile([[0, 1]], (len(verts), 1)), np.stack([1 - w, w], axis=1))
    rigs.add_armature_modifier(mesh, arm)
    rigs.set_pose(arm, second, quaternion=rigs.axis_angle((1, 0, 0), 80))
    bpy.context.view_layer.update()
    return arm, mesh


def _stack_error(mesh):
    bpy.context.view_layer.update()
    return rigs.max_error(evaluated_positions(mesh), skin(mesh, method="cor").astype(np.float64), diag(mesh))


def test_helpers_of_two_rigs_whose_names_run_together_stay_apart():
    """Armature "Rig" with bone "arm L" and armature "Rig arm" with bone "L" both named their helper
    "dqskin Rig arm L": the second mesh was deformed by the first rig's bone (2.8 off), and removing the
    first stack deleted the helper the second still used."""
    first = _named_rig("Rig", ("root", "arm L"), "Body", 0.0)
    second = _named_rig("Rig arm", ("root", "L"), "Body2", 3.0)
    for _arm, mesh in (first, second):
        stack.apply_to_stack(mesh, "cor")
    for _arm, mesh in (first, second):
        assert _stack_error(mesh) <= TOL
    stack.remove_from_stack(first[1])
    assert _stack_error(second[1]) <= TOL
    helpers = stack.stack_state(second[1])["cor"]["helpers"]
    assert all(bpy.data.objects[h].constraints[0].target == second[0] for h in helpers)


def test_an_object_or_collection_of_the_users_with_a_helpers_name_is_neither_used_nor_removed():
    """A user's Empty, mesh or empty collection named as dqskin names its own: the Empty was adopted as a
    helper and deleted by Remove, the mesh raised IndexError, the collection was deleted."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    empty = bpy.data.objects.new("dqskin Rig arm", None)
    bpy.context.scene.collection.objects.link(empty)
    plain = bpy.data.objects.new("dqskin Rig root", bpy.data.meshes.new("user mesh"))
    bpy.context.scene.collection.objects.link(plain)
    users = bpy.data.collections.new("dqskin Rig")
    bpy.context.scene.collection.children.link(users)
    stack.apply_to_stack(mesh, "cor")
    assert _stack_error(mesh) <= TOL
    assert not empty.constraints and not plain.constraints and not users.objects
    stack.remove_from_stack(mesh)
    assert {"dqskin Rig arm", "dqskin Rig root"} <= set(bpy.data.objects.keys())
    assert "dqskin Rig" in bpy.data.collections
    assert not [o for o in bpy.data.objects if o.get(cor_parts.HELPER_TAG)]


def test_a_users_attribute_with_a_deformer_attributes_name_is_refused_and_kept():
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    mesh.data.attributes.new("dqskin_cor_bone_0", "FLOAT_COLOR", "CORNER")
    before = modifier_dump(mesh)
    with pytest.raises(stack.SkinningError, match="its attributes dqskin_cor_bone_0 have the names"):
        stack.apply_to_stack(mesh, "cor")
    attr = mesh.data.attributes["dqskin_cor_bone_0"]
    assert (attr.data_type, attr.domain) == ("FLOAT_COLOR", "CORNER") and modifier_dump(mesh) == before


@pytest.mark.parametrize("raw, why", [
    ("{not json", "not JSON"),
    ("7", "not the JSON object DQ Skin wrote"),
    ('{"method": "cor"}', "armature_modifier, armature_settings, order, added missing"),
    ('{"method": "xyz", "armature_modifier": "Armature", "armature_settings": {}, "order": [], "added": []}',
     "unknown method 'xyz'"),
])
def test_a_stack_record_edited_by_hand_is_refused_with_what_to_do(raw, why):
    """The record is a custom property a user can edit: JSONDecodeError, TypeError and KeyError reached the
    user from both operators."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    stack.apply_to_stack(mesh, "cor")
    mesh[stack.PROPERTY] = raw
    for act in (lambda: stack.apply_to_stack(mesh, "dqs"), lambda: stack.remove_from_stack(mesh)):
        with pytest.raises(stack.SkinningError, match=f"record of what it changed in the modifier stack .*{why}"):
            act()
    assert stack.quiet_state(mesh) is None and stack.centers_are_stale(mesh) is False
    assert stack.refusal(mesh, "cor") is None


def test_dqskins_modifiers_without_their_record_are_refused():
    """The record deleted by hand: Apply DQS reported success while the CoR deformer still deformed, and
    Apply CoR stacked a second deformer."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    stack.apply_to_stack(mesh, "cor")
    del mesh[stack.PROPERTY]
    before = modifier_dump(mesh)
    for method in ("dqs", "cor"):
        with pytest.raises(stack.SkinningError, match="its modifiers dqskin CoR are DQ Skin's, but its record"):
            stack.apply_to_stack(mesh, method)
    assert modifier_dump(mesh) == before


def test_a_second_armature_modifier_is_refused_by_the_stack():
    """A plain Armature modifier plus a Multi Modifier one: Apply reported success but changed the first
    only (LBS 0.19 off, CoR 0.55). dqskin's engine skins both; the stack refuses, so the Live Preview
    shows the engine's copy."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    second = mesh.modifiers.new("Arm2", "ARMATURE")
    second.object, second.use_multi_modifier, second.use_deform_preserve_volume = arm, True, True
    before = modifier_dump(mesh)
    for method in stack.STACK_METHODS:
        assert "Armature modifier 'Arm2' deforms after 'Armature'" in stack.refusal(mesh, method, "root")
        with pytest.raises(stack.SkinningError, match="Armature modifier 'Arm2' deforms after 'Armature'"):
            stack.apply_to_stack(mesh, method, blend_group="root")
    assert modifier_dump(mesh) == before


@pytest.mark.parametrize("method", stack.STACK_METHODS)
def test_a_renamed_armature_modifier_is_followed_by_remove_and_apply(method):
    """Renamed after Apply ("Armature" -> "Skin"): both operators refused with "its Armature modifier
    'Armature' is gone" while it was there. The stack is restored under the user's new name."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    before = [(kind, settings) for _name, kind, settings, _obj in modifier_dump(mesh)[0]]
    stack.apply_to_stack(mesh, method, blend_group="root")
    mesh.modifiers["Armature"].name = "Skin"
    stack.apply_to_stack(mesh, method, blend_group="root")          # a re-apply restores, then applies
    assert stack.remove_from_stack(mesh)
    after = [(kind, settings) for _name, kind, settings, _obj in modifier_dump(mesh)[0]]
    assert [m.name for m in mesh.modifiers] == ["Skin"] and mesh.modifiers.active.name == "Skin"
    assert [(k, {key: v for key, v in s.items() if key != "name"}) for k, s in after] == \
        [(k, {key: v for key, v in s.items() if key != "name"}) for k, s in before]


@pytest.mark.parametrize("method", ["dqs", "blend", "cor"])
def test_a_modifier_moved_above_after_apply_is_refused_by_a_reapply_and_kept_by_remove(method):
    """A Subdivision moved to the top after Apply: Apply again took the stack out, moved the Subdivision
    back below the Armature modifier (the record's order) and applied, where a fresh mesh with that stack
    is refused; Remove also moved it back. A re-apply now refuses with the fresh mesh's message and
    leaves the stack as it was; Remove takes out only what dqskin added."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    mesh.modifiers.new("Subdivision", "SUBSURF")
    stack.apply_to_stack(mesh, method, blend_group="root")
    from dqskin.blender.modifier import move_modifier

    move_modifier(mesh, mesh.modifiers["Subdivision"], 0)
    before = modifier_dump(mesh)
    with pytest.raises(stack.SkinningError, match=r"modifiers above the Armature modifier \('Subdivision'\)"):
        stack.apply_to_stack(mesh, method, blend_group="root")
    assert modifier_dump(mesh) == before and stack.stack_state(mesh)["method"] == method
    assert stack.refusal(mesh, method, blend_group="root") is None  # (the panel: not the stack's own limit)
    assert stack.remove_from_stack(mesh)
    assert [m.name for m in mesh.modifiers] == ["Subdivision", "Armature"]


@pytest.mark.parametrize("flag", ["show_viewport", "show_render"])
def test_an_armature_modifier_turned_off_is_refused(flag):
    """Off in the viewport or for render: DQS reported success, Blend added an enabled second modifier
    (mixing the rest pose in), CoR turned the deformation back on."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    setattr(mesh.modifiers["Armature"], flag, False)
    before = modifier_dump(mesh)
    for method in stack.STACK_METHODS:
        with pytest.raises(stack.SkinningError, match="its Armature modifier 'Armature' is off for"):
            stack.apply_to_stack(mesh, method, blend_group="root")
    assert modifier_dump(mesh) == before


def test_a_helper_deleted_by_hand_is_named_and_apply_again_mends_it(addon):
    """A helper Empty deleted by hand left the deformation 2.5 off with the panel silent (the centres
    were not stale); the panel now names what is gone, and Apply again makes it anew."""
    from test_ui_support import panel_labels

    from dqskin.ui.panels import VIEW3D_PT_dqskin_stack

    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    _activate(mesh)
    stack.apply_to_stack(mesh, "cor")
    assert stack.missing_parts(mesh) == []
    helper = stack.stack_state(mesh)["cor"]["helpers"][1]
    bpy.data.objects.remove(bpy.data.objects[helper])
    assert stack.missing_parts(mesh) == [helper]
    labels = " ".join(panel_labels(VIEW3D_PT_dqskin_stack, bpy.context))  # (a long label is drawn in lines)
    assert f"{helper} is gone: Apply again" in labels, labels
    stack.apply_to_stack(mesh, "cor")
    assert stack.missing_parts(mesh) == [] and _stack_error(mesh) <= TOL


def _add_bone(arm, name):
    """A deforming bone ``name`` added to ``arm`` in Edit Mode (no vertex group names it); returns its name."""
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bone = arm.data.edit_bones.new(name)
    bone.head, bone.tail = (1.0, 0.0, 0.0), (1.0, 1.0, 0.0)
    bone.use_deform = True
    bpy.ops.object.mode_set(mode="OBJECT")
    return name


def _stack_panel(mesh):
    from test_ui_support import panel_labels

    from dqskin.ui.panels import VIEW3D_PT_dqskin_stack

    _activate(mesh)
    return " ".join(panel_labels(VIEW3D_PT_dqskin_stack, bpy.context))  # (a long label is drawn in lines)


@pytest.mark.parametrize("method", ["dqs", "cor"])
def test_remove_puts_back_what_apply_changed_and_keeps_the_users_changes_since(method):
    """Remove restored every setting of the Armature modifier as it was at Apply, so a mask group or envelopes
    the user set while the method was in the stack (or the panel folded) were silently undone. Only what
    Apply changed goes back: Preserve Volume, and for CoR the viewport and render switches."""
    arm, mesh = three_bone_rig()
    mod = mesh.modifiers["Armature"]
    mod.use_deform_preserve_volume = method != "dqs"  # (so that the dqs Apply changes it)
    stack.apply_to_stack(mesh, method)
    assert mod.use_deform_preserve_volume == (method == "dqs") or method == "cor"
    mod.show_expanded = False
    if method == "dqs":
        mod.vertex_group, mod.use_bone_envelopes = "blend", True
    assert stack.remove_from_stack(mesh)
    assert mod.use_deform_preserve_volume == (method != "dqs")
    assert mod.show_viewport and mod.show_render
    assert not mod.show_expanded
    if method == "dqs":
        assert (mod.vertex_group, mod.use_bone_envelopes) == ("blend", True)


@pytest.mark.parametrize("method, before", [("cor", False), ("lbs", False), ("dqs", True), ("cor", True),
                                            ("dqs", False)])
def test_remove_keeps_a_preserve_volume_the_user_set_after_apply(method, before):
    """Remove wrote the pre-Apply Preserve Volume back whether or not Apply had changed it, so the user's
    own switch, made while the method was in the stack, was silently undone (a probe: CoR or LBS applied
    with it off, the user turns it on, Remove turned it off again). A setting goes back only where Apply
    changed it and the user did not since; a record of an earlier dqskin (no "armature_applied") restores
    as before."""
    arm, mesh = three_bone_rig()
    mod = mesh.modifiers["Armature"]
    mod.use_deform_preserve_volume = before
    stack.apply_to_stack(mesh, method)
    applied = mod.use_deform_preserve_volume
    mod.use_deform_preserve_volume = not applied  # the user's switch, while the method is in the stack
    assert stack.remove_from_stack(mesh)
    assert mod.use_deform_preserve_volume == (not applied), (method, before)
    assert mod.show_viewport and mod.show_render  # (CoR's own switches: Apply changed them, the user did not)
    # Untouched since Apply: Remove puts back what was there before it.
    stack.apply_to_stack(mesh, method)
    assert stack.remove_from_stack(mesh)
    assert mod.use_deform_preserve_volume == (not applied)
    # A record of an earlier dqskin has no "armature_applied": everything Apply changes goes back.
    mod.use_deform_preserve_volume = before
    stack.apply_to_stack(mesh, method)
    record = stack.stack_state(mesh)
    record.pop("armature_applied")
    stack.save_record(mesh, record)
    mod.use_deform_preserve_volume = not mod.use_deform_preserve_volume
    assert stack.remove_from_stack(mesh)
    assert mod.use_deform_preserve_volume == before


@pytest.mark.parametrize("change", ["roll", "bbone_rest_curve", "bbone_moved", "bbone_curved_mapping"])
def test_a_rest_pose_changed_after_a_cor_apply_is_followed_without_apply_again(addon, change):
    """A probe moved a bone in Edit Mode (or rolled one, or applied the pose as rest) after Apply: the CoR
    tree's bone table kept the old rest (0.2 to 0.5 off, up to 21% of the mesh's diagonal). The panel then
    said "Apply again"; now the update that leaves Edit Mode fills the bone table again from the new rest
    (stack_refresh.refresh_rest), and the stack deforms as a fresh Apply would. A B-Bone's
    rest curve (an Edit Mode value, which moves its rest joints but no bone's matrix) too; a moved B-Bone,
    or a curved one with Curved vertex mapping, splits its weights over its joints anew (a review: the
    refilled table alone left them 6% of the diagonal off, and the panel quiet)."""
    arm, mesh = three_bone_rig()
    pose(arm, 0.6)
    if change.startswith("bbone"):
        arm.data.bones["b1"].bbone_segments = 3
        if change == "bbone_curved_mapping":
            arm.data.bones["b1"].bbone_mapping_mode = 'CURVED'
        bpy.context.view_layer.update()
    stack.apply_to_stack(mesh, "cor")
    assert stack.rest_pose_changed(mesh) is None
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.view_layer.update()  # (updates in Edit Mode: its bones are not the rest yet, nothing follows)
    if change == "roll":
        arm.data.edit_bones["b2"].roll = 0.7
    elif change == "bbone_moved":
        arm.data.edit_bones["b1"].head.x += 0.15
    else:
        arm.data.edit_bones["b1"].bbone_curveinx = 0.4
    bpy.context.view_layer.update()
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.update()
    assert stack.rest_pose_changed(mesh) is None
    assert _stack_error(mesh) <= TOL
    assert "Apply again" not in _stack_panel(mesh)
    spare = _add_bone(arm, "spare")  # a bone no vertex names turned to Deform: no rest change (a review's case)
    bpy.context.view_layer.update()
    assert arm.data.bones[spare].use_deform and stack.rest_pose_changed(mesh) is None


def test_the_rest_pose_is_checked_only_after_updates_that_can_change_it(addon, monkeypatch):
    """The rest check (2 ms a stack on Rigify) ran at every update of the Armature datablock: the active
    bone, a display setting, and every frame of Armature data keyed or driven (a review)."""
    from dqskin.blender import stack_refresh

    arm, mesh = three_bone_rig()
    stack.apply_to_stack(mesh, "cor")
    calls = []
    monkeypatch.setattr(stack_refresh, "refresh_rest", lambda obj: calls.append(obj.name))
    arm.data.bones.active = arm.data.bones["b1"]
    arm.data.display_type = 'STICK'
    bpy.context.view_layer.update()
    arm.data.keyframe_insert("pose_position", frame=1)
    for frame in range(1, 6):
        bpy.context.scene.frame_set(frame)
    assert calls == []
    arm.data.bones["b1"].bbone_curveinx = 0.2  # (a B-Bone rest value: checked)
    bpy.context.view_layer.update()
    assert calls == [mesh.name]


def test_a_rest_pose_change_only_apply_can_follow_is_said_and_apply_again_mends_it(addon):
    """More B-Bone segments after Apply need more helpers and slots than the tree has: the bone table is not
    refilled (a refill that failed half-way would empty the tree), and the panel says "Apply again"."""
    arm, mesh = three_bone_rig()
    pose(arm, 0.6)
    stack.apply_to_stack(mesh, "cor")
    arm.data.bones["b1"].bbone_segments = 3
    bpy.context.view_layer.update()
    assert _stack_error(mesh) > 1e-3  # (what the panel must not keep quiet about)
    assert stack.rest_pose_changed(mesh) == arm
    assert f"The rest pose of {arm.name} changed since Apply: Apply again" in _stack_panel(mesh)
    stack.apply_to_stack(mesh, "cor")
    assert stack.rest_pose_changed(mesh) is None and _stack_error(mesh) <= TOL
    assert "Apply again" not in _stack_panel(mesh)


@pytest.mark.parametrize("method", ["cor", "blend"])
def test_the_user_changing_the_modifiers_around_dqskins_is_said(addon, method):
    """A probe deleted 'dqskin CoR' by hand (the Armature modifier stayed off: the mesh stood at rest) or
    dragged a Subdivision modifier between the Armature modifier and dqskin's (the tree deformed the
    subdivided mesh, 2.8% of the diagonal off; the blend's, 43%), and the panel still said "In the stack".
    Now it says what happened and what mends it; Apply again does."""
    arm, mesh = three_bone_rig()
    pose(arm, 0.6)
    if method == "blend":
        group = mesh.vertex_groups.new(name="mix")
        group.add(range(len(mesh.data.vertices)), 0.5, "REPLACE")
    record = stack.apply_to_stack(mesh, method, blend_group="mix" if method == "blend" else None)
    added = record["added"][0]
    subsurf = mesh.modifiers.new("Subdivision", "SUBSURF")  # below dqskin's: fine
    assert stack.modifier_problem(mesh) is None
    bpy.context.view_layer.objects.active = mesh
    while list(mesh.modifiers).index(subsurf) > 1:
        with bpy.context.temp_override(object=mesh, active_object=mesh):
            bpy.ops.object.modifier_move_up(modifier=subsurf.name)
    assert [m.name for m in mesh.modifiers] == ["Armature", "Subdivision", added]
    expected = f"Modifier 'Subdivision' sits between 'Armature' and '{added}'"
    assert stack.modifier_problem(mesh).startswith(expected)
    assert expected in _stack_panel(mesh)
    stack.apply_to_stack(mesh, method, blend_group="mix" if method == "blend" else None)
    assert [m.name for m in mesh.modifiers][-1] == "Subdivision" and stack.modifier_problem(mesh) is None
    # Moved above the Armature modifier (a probe: the panel said nothing, and Apply refuses such a stack).
    while list(mesh.modifiers).index(subsurf) > 0:
        with bpy.context.temp_override(object=mesh, active_object=mesh):
            bpy.ops.object.modifier_move_up(modifier=subsurf.name)
    expected = f"Modifier 'Subdivision' sits above 'Armature' and changes the mesh '{added}' deforms"
    assert stack.modifier_problem(mesh).startswith(expected), stack.modifier_problem(mesh)
    assert expected in _stack_panel(mesh)
    subsurf.show_viewport = False  # (off: it changes nothing)
    assert stack.modifier_problem(mesh) is None
    mesh.modifiers.remove(subsurf)
    mesh.modifiers.remove(mesh.modifiers[added])
    assert f"Its modifier '{added}' was removed: Apply Again, or Remove" in _stack_panel(mesh)
    assert stack.remove_from_stack(mesh)
    assert mesh.modifiers["Armature"].show_viewport and mesh.modifiers["Armature"].show_render


@pytest.mark.parametrize("setting", ["pin", "absolute"])
def test_cor_refuses_shape_keys_it_would_not_deform_as_shown(addon, setting):
    """A probe applied CoR with the Shape Key Lock on (or absolute keys), which dqskin's engine refuses: the
    centres came from another shape than the modifiers got (1.4e-3 of the diagonal off). Now Apply refuses,
    changing nothing, and a stack whose mesh is set so later says it in the panel."""
    from dqskin.errors import SkinningError

    arm, mesh = three_bone_rig()
    mesh.name = "Body: LOD0"  # (the panel's line once cut the name at its ": ")
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="bulge")
    key.data[0].co = (key.data[0].co[0] + 0.3, key.data[0].co[1], key.data[0].co[2])
    key.value = 1.0

    def set_up(on):
        if setting == "pin":
            mesh.show_only_shape_key = on
        else:
            mesh.data.shape_keys.use_relative = not on

    set_up(True)
    needle = "Shape Key Lock" if setting == "pin" else "absolute"
    with pytest.raises(SkinningError, match=needle):
        stack.apply_to_stack(mesh, "cor")
    assert stack.stack_state(mesh) is None and [m.name for m in mesh.modifiers] == ["Armature"]
    assert stack.refusal(mesh, "cor") and not stack.refusal(mesh, "dqs")
    set_up(False)
    stack.apply_to_stack(mesh, "cor")
    set_up(True)
    assert needle in _stack_panel(mesh) and "LOD0" not in _stack_panel(mesh)
    assert stack.remove_from_stack(mesh)


def test_weights_edited_while_the_add_on_was_off_are_copied_when_the_file_opens(tmp_path):
    """The tree deformed by the old copy of the weights (0.88 off) until the first update after opening
    the file with the add-on; now the copy is brought up to the weights as the file opens."""
    import dqskin

    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    dqskin.register()
    try:
        stack.apply_to_stack(mesh, "cor")
    finally:
        dqskin.unregister()
    group = mesh.vertex_groups["arm"]
    group.add(list(range(len(mesh.data.vertices) // 2)), 0.9, "REPLACE")  # edited without the add-on
    path = tmp_path / "edited.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    dqskin.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path))
        mesh = bpy.data.objects["Body"]
        assert _stack_error(mesh) <= TOL
    finally:
        dqskin.unregister()


def test_a_renamed_armature_is_no_change_of_the_cor_stacks_bind():
    """The stack's record named the armature as part of the bind: renaming the rig made the panel say the
    centres were out of date, and weight edits after it never reached the deformer's copy (the refresh
    read the rename as a changed bind and stopped)."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    stack.apply_to_stack(mesh, "cor")
    assert not stack.centers_are_stale(mesh)
    arm.name = "Hero_rig"
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    mesh.vertex_groups["arm"].add(list(range(len(mesh.data.vertices) // 2)), 0.9, "REPLACE")
    bpy.context.view_layer.update()
    assert stack_refresh.refresh_weights(mesh) == "weights+centres"
    assert _stack_error(mesh) <= TOL


def test_a_duplicate_of_the_whole_character_says_its_cor_stack_is_out_of_date_until_applied():
    """Shift+D of rig and mesh retargets the copy's Armature modifier but not the CoR helpers: the copy
    followed the original's pose (0.26 off) with the panel silent once a rename no longer counted. The
    panel says the centres are out of date, and Apply on the copy makes it follow its own rig."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    stack.apply_to_stack(mesh, "cor")
    arm2, mesh2 = arm.copy(), mesh.copy()
    mesh2.data = mesh.data.copy()
    for obj in (arm2, mesh2):
        bpy.context.scene.collection.objects.link(obj)
    mesh2.modifiers["Armature"].object = arm2  # (what Shift+D of both does)
    mesh2.parent = arm2
    arm2.pose.bones["arm"].rotation_mode = "XYZ"
    arm2.pose.bones["arm"].rotation_euler = (0.0, 0.0, 1.0)
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh) and stack.centers_are_stale(mesh2)
    assert _stack_error(mesh2) > 1e-3  # (it follows the original's rig)
    stack.apply_to_stack(mesh2, "cor")
    assert not stack.centers_are_stale(mesh2)
    assert _stack_error(mesh2) <= TOL and _stack_error(mesh) <= TOL


# --- found by a review of the above ---------------------------------------------------------------------
@pytest.mark.parametrize("shared_data", [False, True])
def test_a_duplicate_keeps_its_bone_table_when_the_original_is_applied_again_and_removed(shared_data):
    """Shift+D shares the tree and its bone table; Apply again on the original used to take the same table
    (found by the mesh's name) into its new tree, and Remove then deleted it: the twin collapsed (1.67).
    Alt+D shares the mesh too: Remove took the slot attributes the twin deforms by (1.40 off)."""
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    stack.apply_to_stack(mesh, "cor")
    twin = mesh.copy()
    if shared_data:
        twin.name = "Twin"
    else:
        twin.data = mesh.data.copy()                 # Shift+D; without: Alt+D, the mesh shared
    bpy.context.scene.collection.objects.link(twin)
    bpy.context.view_layer.update()
    expected = evaluated_positions(twin)
    stack.apply_to_stack(mesh, "cor")          # Apply again, as the panel asks after an edit
    assert stack.remove_from_stack(mesh)
    bpy.context.view_layer.update()
    np.testing.assert_allclose(evaluated_positions(twin), expected, atol=1e-6)
    assert stack.missing_parts(twin) == []
    assert stack.remove_from_stack(twin)
    assert not [o for o in bpy.data.objects if o.get(cor_parts.TABLE_TAG) or o.get(cor_parts.HELPER_TAG)]
    assert not [g for g in bpy.data.node_groups if g.name.startswith("dqskin")]
    assert not [c for c in bpy.data.collections if c.name.startswith("dqskin")]


def test_a_renamed_armature_modifier_is_followed_by_the_weight_refresh(addon):
    """After a rename the panel said "Centres out of date" with nothing changed, and a weight edit was no
    longer copied (0.63 off)."""
    arm, mesh, low = _two_slot_rig()
    stack.apply_to_stack(mesh, "cor")
    mesh.modifiers["Armature"].name = "Skin"
    bpy.context.view_layer.update()
    assert not stack.centers_are_stale(mesh)
    mesh.vertex_groups["b1"].add(low[::3], 0.05, "REPLACE")
    bpy.context.view_layer.update()
    assert rigs.max_error(evaluated_positions(mesh), skin(mesh, "cor"), diag(mesh)) <= TOL
    assert stack.stack_state(mesh)["armature_modifier"] == "Skin"
    assert stack.remove_from_stack(mesh) and [m.name for m in mesh.modifiers] == ["Skin"]


def test_record_fields_edited_inside_are_refused_or_left_alone():
    arm, mesh = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    stack.apply_to_stack(mesh, "cor")
    import json

    record = json.loads(mesh[stack.PROPERTY])
    record["order"] = [1, 2]
    mesh[stack.PROPERTY] = json.dumps(record)
    with pytest.raises(stack.SkinningError, match="order not as DQ Skin wrote them"):
        stack.remove_from_stack(mesh)
    record["order"] = ["Armature"]
    record["armature_settings"]["nope"] = True            # a setting this Blender does not have: left alone
    mesh[stack.PROPERTY] = json.dumps(record)
    assert stack.remove_from_stack(mesh)
    assert [m.name for m in mesh.modifiers] == ["Armature"] and mesh.modifiers[0].show_viewport


def test_an_internal_error_on_one_mesh_of_a_rig_is_one_line_and_the_others_stay_whole(addon, monkeypatch, capsys):
    """The operators ran as transactions, whose rollback of new datablocks left a mesh half restored (no
    deformer, no record); now each mesh is put back by the stack itself and the error is reported."""
    first = _named_rig("Rig", ("root", "arm"), "Body", 0.0)
    arm = first[0]
    verts, faces = rigs.cylinder(segments=12, rings=9, length=2.0)
    other = rigs.make_mesh(bpy, verts, faces, name="Body2")
    rigs.assign_weights(other, ["root", "arm"], np.tile([[0, 1]], (len(verts), 1)),
                        np.stack([1 - np.clip(verts[:, 1] - 0.5, 0, 1), np.clip(verts[:, 1] - 0.5, 0, 1)], axis=1))
    rigs.add_armature_modifier(other, arm)
    real = stack._install_cor

    def failing(mesh_object, *args, **kwargs):
        made = real(mesh_object, *args, **kwargs)  # the deformer is in, the Armature modifier off ...
        if mesh_object.name == "Body2":
            raise RuntimeError("boom")  # ... when an unexpected error strikes: the stack must put it back
        return made

    monkeypatch.setattr(stack, "_install_cor", failing)
    _activate(arm)
    before = modifier_dump(other)
    with pytest.raises(RuntimeError, match="Body2: .*boom.*an internal error"):
        bpy.ops.dqskin.apply_to_stack(method="COR")
    body = bpy.data.objects["Body"]
    assert stack.stack_state(body)["method"] == "cor" and _stack_error(body) <= TOL
    assert modifier_dump(other) == before and stack.stack_state(other) is None
