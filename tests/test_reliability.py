# SPDX-License-Identifier: GPL-3.0-or-later
"""Issue 10 (every failure is clean, nothing non-finite is written, every number is validated) and
issue 14 §2 (overridden characters, every mesh of a rig, re-bake in place), on the real bpy.

Each example of issue 10 has a test here named after it, plus more cases per class.
"""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from test_ui_support import activate, addon, candy_wrapper, save_character_library  # noqa: F401  (fixture)

ADDON = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "addon")
DATA = ("objects", "meshes", "collections", "actions", "shape_keys", "materials", "node_groups")


def _data(bpy):
    return {name: sorted(i.name_full for i in getattr(bpy.data, name)) for name in DATA}


def _scene_state(bpy):
    layer = bpy.context.view_layer
    return dict(
        frame=bpy.context.scene.frame_current,
        selected=sorted(o.name for o in layer.objects if o.select_get()),
        active=layer.objects.active.name if layer.objects.active else None,
        flags={o.name: (o.hide_get(), o.hide_render, [(m.name, m.show_viewport, m.show_render) for m in o.modifiers])
               for o in layer.objects},
    )


@pytest.fixture
def rig(addon):
    result = candy_wrapper(addon)
    activate(addon, result["mesh"])
    return result


def _co(mesh_data):
    co = np.empty(len(mesh_data.vertices) * 3, dtype=np.float32)
    mesh_data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


# =====================================================================================================
# 1. A failed operation leaves nothing behind and moves nothing


def test_example_preview_with_nan_vertex_leaves_no_orphan(addon, rig):
    bpy = addon
    mesh = rig["mesh"]
    mesh.data.vertices[5].co = (float("nan"), 0.0, 0.0)
    before, state = _data(bpy), _scene_state(bpy)
    for _ in range(2):  # each try used to leave "... (DQ Skin live preview)", then ".001"
        with pytest.raises(RuntimeError, match=r"candy_wrapper_mesh: .*not finite at vertex 5"):
            bpy.ops.dqskin.preview_toggle()
    assert _data(bpy) == before and _scene_state(bpy) == state
    assert not mesh.dqskin.preview and mesh.dqskin.saved_state == ""


def test_live_enable_api_with_nan_vertex_leaves_nothing(addon, rig):
    from dqskin.blender import live

    bpy = addon
    mesh = rig["mesh"]
    mesh.data.vertices[7].co = (0.0, float("nan"), 0.0)  # (Blender clamps inf to FLT_MAX)
    before, state = _data(bpy), _scene_state(bpy)
    message = live.enable(mesh)
    assert message and "vertex 7" in message and mesh.name in message
    assert _data(bpy) == before and _scene_state(bpy) == state


def test_example_compare_with_nan_vertex_leaves_no_lbs_copy(addon, rig):
    bpy = addon
    rig["mesh"].data.vertices[5].co = (float("nan"), 0.0, 0.0)
    before = _data(bpy)
    with pytest.raises(RuntimeError, match="candy_wrapper_mesh"):
        bpy.ops.dqskin.compare()
    assert _data(bpy) == before  # no "<mesh>_LBS" left behind
    assert not any(o.name.endswith("_LBS") for o in bpy.data.objects)


_FULL_DISK = textwrap.dedent('''
    import json, os, resource, signal, sys
    sys.path.insert(0, {addon!r})
    import bpy, dqskin
    from dqskin.blender import sample_rigs
    bpy.ops.wm.read_factory_settings(use_empty=True)
    dqskin.register()
    rig = sample_rigs.build("candy_wrapper")
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    rig["mesh"].select_set(True)
    bpy.context.view_layer.objects.active = rig["mesh"]
    bpy.context.scene.frame_set(1)
    objects = sorted(o.name for o in bpy.data.objects)
    # A 64 KiB file-size limit: writes past it fail with an OSError, like a full small disk.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (65536, resource.RLIM_INFINITY))
    try:
        result = sorted(bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end={frames},
                                            filepath={path!r}))
        error = ""
    except RuntimeError as exc:
        result, error = ["ERROR"], str(exc)
    print("RESULT " + json.dumps(dict(result=result, error=error, frame=bpy.context.scene.frame_current,
                                      files=sorted(os.listdir(os.path.dirname({path!r}))),
                                      same=sorted(o.name for o in bpy.data.objects) == objects)))
    sys.stdout.flush()
    os._exit(0)
''')


def test_example_pc2_bake_onto_a_full_disk_is_one_line_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    path = str(out / "cache.pc2")
    script = tmp_path / "full.py"
    script.write_text(_FULL_DISK.format(addon=ADDON, path=path, frames=200))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    line = next(x for x in run.stdout.splitlines() if x.startswith("RESULT "))
    result = json.loads(line[len("RESULT "):])
    assert result["result"] == ["ERROR"], result
    assert "Traceback" not in result["error"] and path in result["error"] and "cannot write" in result["error"]
    assert result["files"] == []        # no cache.pc2.partial
    assert result["frame"] == 1         # not left at the frame it died on
    assert result["same"]               # no copy


def test_a_bake_to_a_folder_named_without_pc2_is_refused_not_written_beside_it(addon, rig, tmp_path):
    """A probe gave an existing folder as the File Path: the cache went to "<folder>.pc2" beside it, and the
    folder stayed empty. Refused now, as the folder named x.pc2 is."""
    bpy = addon
    folder = tmp_path / "caches"
    folder.mkdir()
    with pytest.raises(RuntimeError, match=r"caches' is a folder; give a file name inside it"):
        bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=3, filepath=str(folder))
    assert list(tmp_path.iterdir()) == [folder] and list(folder.iterdir()) == []


def test_example_bake_to_a_folder_named_x_pc2_is_refused_before_any_frame(addon, rig, tmp_path):
    bpy = addon
    folder = tmp_path / "x.pc2"
    folder.mkdir()
    frames = []
    handler = lambda scene, *args: frames.append(scene.frame_current)  # noqa: E731
    bpy.app.handlers.frame_change_post.append(handler)
    try:
        before = _data(bpy)
        with pytest.raises(RuntimeError, match=r"x\.pc2' is a folder; give a file name"):
            bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=37, filepath=str(folder))
    finally:
        bpy.app.handlers.frame_change_post.remove(handler)
    assert frames == []                 # refused before a single frame was baked
    assert _data(bpy) == before and list(folder.iterdir()) == []


def test_bake_under_a_parent_that_is_a_file_is_refused_before_work(addon, rig, tmp_path):
    bpy = addon
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file, not a folder")
    before = _data(bpy)
    with pytest.raises(RuntimeError, match=r"notes\.txt' is a file, not a folder"):
        bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=3, filepath=str(blocker / "sub" / "c.pc2"))
    assert _data(bpy) == before and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_bake_without_extension_into_missing_folders_writes_the_pc2(addon, rig, tmp_path):
    bpy = addon
    target = tmp_path / "new" / "deeper" / "cache"
    assert bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=3, filepath=str(target)) == {'FINISHED'}
    assert (tmp_path / "new" / "deeper" / "cache.pc2").is_file()


def test_example_sample_rig_frame_start_1e300_names_the_file_and_leaves_nothing(addon, tmp_path):
    from dqskin.blender import sample_rigs

    bpy = addon
    text = sample_rigs.find_definition("candy_wrapper").read_text()
    bad = tmp_path / "big.toml"
    bad.write_text(text.replace("frame_start = 1", "frame_start = 1e300", 1))
    before = _data(bpy)
    with pytest.raises(sample_rigs.SampleRigError,
                       match=r"^big\.toml: frame_start: 1e\+300 is out of range; allowed: 0\.\.1048574"):
        sample_rigs.build(str(bad))
    assert _data(bpy) == before


@pytest.mark.parametrize("stop", [OSError, KeyboardInterrupt], ids=["error", "base_exception"])
def test_transaction_removes_what_was_created_and_restores_the_state(addon, rig, stop):
    """On an error, and on a BaseException too (a farm's cancellation, Ctrl-C in a batch run)."""
    from dqskin.blender.transaction import Transaction

    bpy = addon
    scene = bpy.context.scene
    mesh, armature = rig["mesh"], rig["armature"]
    scene.frame_set(4)
    before, state = _data(bpy), _scene_state(bpy)
    with pytest.raises(stop):
        with Transaction():
            made = bpy.data.objects.new("made", bpy.data.meshes.new("made"))
            bpy.data.collections.new("made").objects.link(made)
            scene.collection.objects.link(made)
            bpy.data.actions.new("made")
            bpy.data.materials.new("made")
            bpy.data.node_groups.new("made", "GeometryNodeTree")
            scene.frame_set(20)
            mesh.modifiers[0].show_viewport = False
            mesh.hide_render = True
            mesh.select_set(False)
            armature.select_set(True)
            bpy.context.view_layer.objects.active = armature
            raise OSError(28, "No space left on device") if stop is OSError else stop()
    assert _data(bpy) == before and _scene_state(bpy) == state


def test_a_failing_mesh_of_a_rig_bake_leaves_nothing_of_the_others(addon, rig, tmp_path):
    bpy = addon
    second = _duplicate_skinned(bpy, rig["mesh"], "second")
    second.data.vertices[3].co = (float("nan"), 0.0, 0.0)
    activate(bpy, rig["armature"])
    before = _data(bpy)
    with pytest.raises(RuntimeError, match=r"second, frame 1: .*vertex 3"):
        bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=4, filepath=str(tmp_path / "c.pc2"))
    assert _data(bpy) == before and list(tmp_path.iterdir()) == []


# =====================================================================================================
# 2. No non-finite number is ever written


def test_example_shape_key_bake_with_nan_vertex_is_refused_and_writes_nothing(addon, rig):
    bpy = addon
    rig["mesh"].data.vertices[5].co = (float("nan"), 0.0, 0.0)
    before = _data(bpy)
    with pytest.raises(RuntimeError, match=r"candy_wrapper_mesh, frame 1: the result is not finite at vertex 5"):
        bpy.ops.dqskin.bake(target="SHAPE_KEYS", frame_start=1, frame_end=5)
    assert _data(bpy) == before
    for key in bpy.data.shape_keys:
        for block in key.key_blocks:
            assert np.isfinite(_co_of(block)).all()


def _co_of(block):
    co = np.empty(len(block.data) * 3, dtype=np.float32)
    block.data.foreach_get("co", co)
    return co


def test_bake_api_with_nan_vertex_leaves_nothing(addon, rig, tmp_path):
    from dqskin.blender import bake

    bpy = addon
    rig["mesh"].data.vertices[0].co = (0.0, 0.0, float("nan"))
    before = _data(bpy)
    for target in ("PC2", "SHAPE_KEYS"):
        with pytest.raises(ValueError, match="vertex 0"):
            bake.bake(bpy.context.scene, rig["mesh"], 1, 3, target=target, filepath=str(tmp_path / "a.pc2"))
    assert _data(bpy) == before and list(tmp_path.iterdir()) == []


@pytest.mark.filterwarnings("error::RuntimeWarning")  # the kernels' float32 overflow is refused, not warned of
def test_finite_pose_that_overflows_is_refused_not_written(addon, rig, tmp_path):
    bpy = addon
    armature = rig["armature"]
    for bone in armature.pose.bones:
        bone.scale = (1.8e19, 1.8e19, 1.8e19)  # chained: 3.2e38, finite; the result overflows float32
    armature.pose.bones[0].keyframe_insert("scale", frame=1)
    with pytest.raises(RuntimeError, match="not finite at vertex"):
        bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=2, filepath=str(tmp_path / "a.pc2"))
    assert list(tmp_path.iterdir()) == []


def test_live_preview_pauses_rather_than_writing_nan(addon, rig):
    bpy = addon
    mesh = rig["mesh"]
    mesh.dqskin.preview_copy = True        # the copy writes positions: it must pause, not write NaN
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    preview = mesh.dqskin.preview_object
    mesh.data.vertices[9].co = (float("nan"), 0.0, 0.0)
    mesh.data.update()
    bpy.context.scene.frame_set(12)
    assert "vertex 9" in mesh.dqskin.preview_error
    assert np.isfinite(_co(preview.data)).all()


def test_finite_array_names_the_first_bad_row():
    from dqskin import validate

    values = np.zeros((6, 3), dtype=np.float32)
    values[4, 1] = np.inf
    values[2, 0] = np.nan
    with pytest.raises(ValueError, match=r"^Body: the result is not finite at vertex 2 .*2 vertices in all"):
        validate.finite_array(values, "Body")
    assert validate.finite_array(values[:2], "Body") is not None


# =====================================================================================================
# 3. Every number a user can type is validated


@pytest.mark.parametrize("name, value, flag, message", [
    ("fps", 0, "--fps", r"--fps: 0 is out of range; allowed: 0\.1\.\.1000"),
    ("fps", "nan", "--fps", r"--fps: must be a finite number, got nan"),
    ("fps", -3, "--fps", r"--fps: -3 is out of range"),
    ("samples", -5, "--samples", r"--samples: -5 is out of range; allowed: 1\.\.65536"),
    ("samples", 2.5, "--samples", r"--samples: expected an integer, got 2\.5"),
    ("frame", True, "frame_start", r"frame_start: expected an integer, got True"),
    ("threshold", "x", "fail_threshold", r"fail_threshold: expected a number, got 'x'"),
    ("frame", 1e300, "frame_start", r"frame_start: 1e\+300 is out of range"),
])
def test_validate_refuses_with_option_value_and_range(name, value, flag, message):
    from dqskin import validate

    with pytest.raises(ValueError, match="^" + message):
        validate.check(name, value, flag)


@pytest.mark.parametrize("spec, message", [
    ("0x0", r"width and height must be whole numbers in 8\.\.8192"),
    (320, r"not of the form WxH"),
    ("abc", r"not of the form WxH"),
    ("320x240", None),
])
def test_resolution_is_one_rule_for_every_script(spec, message):
    from dqskin import validate

    if message is None:
        assert validate.resolution(spec) == (320, 240)
        return
    with pytest.raises(ValueError, match=r"^--resolution: .*" + message):
        validate.resolution(spec)


@pytest.mark.parametrize("old, new, message", [
    ("rings = 21", "rings = 1e9",
     r"\[mesh\] rings: 1000000000 is out of range; allowed: 2\.\.4096"),
    ("frame_start = 1", "frame_start = -5", r"frame_start: -5 is out of range; allowed: 0\.\.1048574"),
    ("tail = [1.0, 0.0, 0.0]", "tail = [1e300, 0.0, 0.0]",
     r"bone '\w+' tail\[0\]: 1e\+300 is out of range; allowed: -1e\+06\.\.1e\+06"),
    ("segments = 32", 'segments = "5"', r"\[mesh\] segments: expected an integer, got '5'"),
    ("frame = 37", "frame = 90", r"\[\[poses\]\] \d+ frame: 90 is outside the rig's frames 1-37"),
])
def test_sample_rig_toml_values_are_range_checked(addon, tmp_path, old, new, message):
    from dqskin.blender import sample_rigs

    bpy = addon
    text = sample_rigs.find_definition("candy_wrapper").read_text()
    assert old in text, old
    bad = tmp_path / "rig.toml"
    bad.write_text(text.replace(old, new, 1))
    before = _data(bpy)
    with pytest.raises(sample_rigs.SampleRigError, match=r"^rig\.toml: " + message):
        sample_rigs.build(str(bad))
    assert _data(bpy) == before


@pytest.mark.parametrize("start, end, message", [
    (-5, 3, r"bake Start frame: -5 is out of range; allowed: 0\.\.1048574"),
    (1, -7, r"bake End frame: -7 is out of range"),
    (1, 5_000_000, r"bake End frame: 5000000 is out of range"),
])
def test_example_negative_bake_frames_are_refused_not_replaced(addon, rig, tmp_path, start, end, message):
    bpy = addon
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.dqskin.bake(target="PC2", frame_start=start, frame_end=end, filepath=str(tmp_path / "a.pc2"))
    assert list(tmp_path.iterdir()) == []


def test_scripts_share_the_options_and_run_as_a_transaction(addon, capsys):
    sys.path.insert(0, os.path.join(os.path.dirname(ADDON), "scripts"))
    try:
        import _script_support
    finally:
        sys.path.pop(0)
    bpy = addon
    with pytest.raises(ValueError, match=r"^--fps: 0 is out of range"):
        _script_support.option("fps", 0, "--fps")
    before = _data(bpy)

    def work():
        bpy.data.objects.new("half-made", bpy.data.meshes.new("half-made"))
        raise OSError(28, "No space left on device", "/tmp/out/frame_0001.png")

    assert _script_support.run("render.py", work) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["render.py: error: cannot write '/tmp/out/frame_0001.png': the disk is full; "
                   "free some space or choose another folder"]
    assert _data(bpy) == before


# =====================================================================================================
# 5. The preview follows the scene it is shown in


def test_example_screw_bake_with_nla_only_keys_says_where_they_are(addon, rig):
    bpy = addon
    armature = rig["armature"]
    adt = armature.animation_data
    action = adt.action
    track = adt.nla_tracks.new()
    track.strips.new("Walk", int(action.frame_range[0]), action)
    adt.action = None
    activate(bpy, armature)
    bpy.ops.object.mode_set(mode='POSE')
    try:
        with pytest.raises(RuntimeError, match=r"keys are in the NLA strip 'Walk'.*tweak mode"):
            bpy.ops.dqskin.bake_screw()
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')


def test_preview_of_a_mesh_in_two_scenes_follows_the_scene_it_is_shown_in(addon, rig):
    bpy = addon
    mesh, armature = rig["mesh"], rig["armature"]
    first = bpy.context.scene
    second = bpy.data.scenes.new("Second")
    second.collection.objects.link(mesh)
    second.collection.objects.link(armature)
    first.frame_set(1)
    second.frame_set(1)
    mesh.dqskin.preview_copy = True        # the copy follows one scene (the stack: each scene evaluates it)
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    preview = mesh.dqskin.preview_object
    assert first.objects.get(preview.name) is not None and second.objects.get(preview.name) is None
    at_one = _co(preview.data).copy()
    second.frame_set(19)                     # the other scene's frame: the preview stays
    np.testing.assert_array_equal(_co(preview.data), at_one)
    first.frame_set(19)                      # its own scene's frame: it follows
    assert np.abs(_co(preview.data) - at_one).max() > 1e-3


# =====================================================================================================
# Issue 14 §2: an overridden character, every mesh of a rig, re-bake in place


def _duplicate_skinned(bpy, mesh, name):
    copy = mesh.copy()
    copy.data = mesh.data.copy()
    copy.name = copy.data.name = name
    for collection in mesh.users_collection:
        collection.objects.link(copy)
    return copy


def _write_library(bpy, path):
    """A library .blend with a collection 'Character' (armature + mesh), then an empty file with the add-on
    registered again (its handlers, as a user's new file has them); returns ``path``."""
    import dqskin
    from dqskin.blender import sample_rigs

    save_character_library(bpy, path, sample_rigs.build("candy_wrapper", scene=bpy.context.scene)["objects"])
    dqskin.unregister()
    dqskin.register()
    return path


def test_an_overridden_meshs_dq_skin_settings_survive_a_reload(addon, tmp_path):
    """On a library override, DQ Skin's settings (not marked overridable) read the library's values again
    after each reload: the method, Sigma and Blend Group chosen in the shot were lost. Blender 5.0 does not
    keep an add-on's property group on an override (it fails to apply it at the load), so there they are
    left unmarked and the README says so."""
    from dqskin.ui import properties

    bpy = addon
    library = _write_library(bpy, tmp_path / "character.blend")
    with bpy.data.libraries.load(str(library), link=True) as (_src, dst):
        dst.collections = ["Character"]
    bpy.data.collections["Character"].override_hierarchy_create(bpy.context.scene, bpy.context.view_layer,
                                                                do_fully_editable=True)
    mesh = next(o for o in bpy.data.objects if o.type == 'MESH' and o.override_library is not None)
    group = mesh.vertex_groups[0].name
    mesh.dqskin.method, mesh.dqskin.cor_sigma, mesh.dqskin.blend_group = 'COR', 0.2, group
    shot = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(shot))
    bpy.ops.wm.open_mainfile(filepath=str(shot))
    mesh = next(o for o in bpy.data.objects if o.type == 'MESH' and o.override_library is not None)
    kept = (mesh.dqskin.method, round(mesh.dqskin.cor_sigma, 6), mesh.dqskin.blend_group)
    if properties.OVERRIDABLE:
        assert kept == ('COR', 0.2, group)
    else:
        assert kept != ('COR', 0.2, group)  # (5.0: when this fails, Blender keeps them: mark them there too)


def test_overridden_character_every_operator_no_orphans_nothing_written_into_the_library(addon, tmp_path):

    bpy = addon
    library = _write_library(bpy, tmp_path / "character.blend")
    library_bytes = library.read_bytes()
    with bpy.data.libraries.load(str(library), link=True) as (_src, dst):
        dst.collections = ["Character"]
    scene = bpy.context.scene
    bpy.data.collections["Character"].override_hierarchy_create(scene, bpy.context.view_layer)
    mesh = next(o for o in bpy.data.objects if o.type == 'MESH' and o.override_library is not None)
    linked_mesh = next(o for o in bpy.data.objects if o.type == 'MESH' and o.library is not None)
    linked_co = _co(linked_mesh.data).copy()
    character = next(c for c in bpy.data.collections if c.name == "Character" and c.override_library)
    members = sorted(o.name for o in character.objects)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    activate(bpy, mesh)
    start = set(_data(bpy)["objects"])

    def made():
        return set(_data(bpy)["objects"]) - start

    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    mesh.dqskin.preview_copy = True        # the copy is what this test counts
    mesh.dqskin.method = 'LBS'
    mesh.dqskin.method = 'DQS'
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert len(made()) == 1
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert made() == set()
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    assert made()
    assert bpy.ops.dqskin.compare_clear() == {'FINISHED'}
    assert made() == set()
    assert bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=3) == {'FINISHED'}
    assert bpy.ops.dqskin.bake(target="SHAPE_KEYS", frame_start=1, frame_end=3) == {'FINISHED'}
    assert len(made()) == 2
    owned = next(c for c in bpy.data.collections if c.get("dqskin_owned"))
    for name in made():  # dqskin's objects are in its own local collection only
        obj = bpy.data.objects[name]
        assert [c.name for c in obj.users_collection] == [owned.name] and obj.library is None
    assert owned.library is None and owned.override_library is None
    assert sorted(o.name for o in character.objects) == members
    np.testing.assert_array_equal(_co(linked_mesh.data), linked_co)
    assert not any(m.users == 0 for m in bpy.data.meshes)  # no orphans
    assert bpy.ops.wm.save_mainfile() == {'FINISHED'}
    assert library.read_bytes() == library_bytes   # nothing written into the library


def test_linked_character_without_override_is_refused_before_anything_is_made(addon, tmp_path):

    bpy = addon
    library = _write_library(bpy, tmp_path / "character.blend")
    with bpy.data.libraries.load(str(library), link=True) as (_src, dst):
        dst.objects = ["candy_wrapper_mesh", "candy_wrapper_armature"]
    scene = bpy.context.scene
    for obj in bpy.data.objects:
        scene.collection.objects.link(obj)
    mesh = bpy.data.objects["candy_wrapper_mesh"]
    activate(bpy, mesh)
    before = _data(bpy)
    with pytest.raises(RuntimeError, match="linked from the library"):
        bpy.ops.dqskin.preview_toggle()
    assert _data(bpy) == before


def test_a_rig_deforming_three_meshes_bakes_all_three(addon, rig, tmp_path):
    bpy = addon
    body = rig["mesh"]
    bracelet = _duplicate_skinned(bpy, body, "bracelet")
    eyes = _duplicate_skinned(bpy, body, "eyes")
    activate(bpy, rig["armature"])
    assert bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=3,
                               filepath=str(tmp_path / "shot.pc2")) == {'FINISHED'}
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "shot_bracelet.pc2", "shot_candy_wrapper_mesh.pc2", "shot_eyes.pc2"]
    for source in (body, bracelet, eyes):
        copies = [o for o in bpy.data.objects if o.get("dqskin_bake_source") == source]
        assert len(copies) == 1 and copies[0].modifiers["DQ Skin Cache"].filepath.endswith(
            f"shot_{source.name}.pc2")


@pytest.mark.parametrize("route", ["stack", "copy"])
def test_a_rig_deforming_three_meshes_binds_and_previews_all_three(addon, rig, route):
    """Bind and Live Preview with the armature active act on every mesh it deforms, one report each,
    on both preview routes (the modifier stack, and the copy of 'Preview Copy'); toggling again turns
    every preview off and gives each mesh its own state back."""
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    bpy = addon
    body = rig["mesh"]
    meshes = [body, _duplicate_skinned(bpy, body, "bracelet"), _duplicate_skinned(bpy, body, "eyes")]
    for mesh in meshes:
        mesh.dqskin.method = 'DQS'
        mesh.dqskin.preview_copy = route == "copy"
    activate(bpy, rig["armature"])
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    assert all(mesh.dqskin.is_bound for mesh in meshes)
    objects_before = set(bpy.data.objects)
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert all(live.is_active(mesh) for mesh in meshes)
    bpy.context.scene.frame_set(19)
    for mesh in meshes:
        if route == "copy":
            shown = mesh.dqskin.preview_object.data
        else:
            assert mesh.dqskin.preview_object is None and set(bpy.data.objects) == objects_before
            shown = mesh.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
        np.testing.assert_allclose(_co(shown), skin(mesh, "dqs"), atol=1e-5)
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert not any(live.is_active(mesh) for mesh in meshes)
    assert all(not mesh.hide_get() and mesh.modifiers["Armature"].show_viewport for mesh in meshes)
    assert all(not mesh.modifiers["Armature"].use_deform_preserve_volume for mesh in meshes)


class _MenuLayout:
    """Records the texts of ``operator_menu_enum`` calls; every other layout call returns another recorder."""

    def __init__(self, texts):
        self.texts = texts

    def operator_menu_enum(self, _idname, _prop, text=""):
        self.texts.append(text)

    def __getattr__(self, name):
        return lambda *args, **kwargs: _MenuLayout(self.texts)


def test_method_of_a_rig_sets_every_mesh_it_deforms_and_the_preview_follows(addon, rig):
    """Method acts on every mesh of a rig, as Bind, Preview, Compare and Bake do (issue 14 §2): with the
    armature active the panel's menu (dqskin.method_set) sets all three, one report each, and the previews
    follow; a mesh's own property still sets that mesh alone (scripts)."""
    from types import SimpleNamespace

    from dqskin.blender import live
    from dqskin.blender.skinning import skin
    from dqskin.ui.panels import VIEW3D_PT_dqskin_method

    bpy = addon
    body = rig["mesh"]
    meshes = [body, _duplicate_skinned(bpy, body, "bracelet"), _duplicate_skinned(bpy, body, "eyes")]
    for mesh in meshes:
        mesh.dqskin.method = 'DQS'
    activate(bpy, rig["armature"])

    def menu_texts():
        texts = []
        VIEW3D_PT_dqskin_method.draw(SimpleNamespace(layout=_MenuLayout(texts)), bpy.context)
        return texts

    assert menu_texts() == ["Dual Quat (3 meshes)"]
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert bpy.ops.dqskin.method_set(method='LBS') == {'FINISHED'}
    assert [m.dqskin.method for m in meshes] == ['LBS'] * 3
    bpy.context.scene.frame_set(19)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for mesh in meshes:  # the previews (in the stack) show LBS now
        assert live.in_stack(mesh)
        np.testing.assert_allclose(_co(mesh.evaluated_get(depsgraph).data), skin(mesh, "lbs"), atol=1e-5)
    meshes[1].dqskin.method = 'DQS'
    assert [m.dqskin.method for m in meshes] == ['LBS', 'DQS', 'LBS']
    assert menu_texts() == ["Mixed (3 meshes)"]
    activate(bpy, meshes[2])
    assert menu_texts() == []  # one mesh: its own property
    assert bpy.ops.dqskin.method_set(method='COR') == {'FINISHED'}
    assert [m.dqskin.method for m in meshes] == ['LBS', 'DQS', 'COR'] and live.in_stack(meshes[2])
    depsgraph = bpy.context.evaluated_depsgraph_get()
    np.testing.assert_allclose(_co(meshes[2].evaluated_get(depsgraph).data), skin(meshes[2], "cor"), atol=1e-5)


def test_a_method_the_preview_cannot_follow_stops_it_and_says_why(addon, rig):
    """Blend without a blend group while the preview is in the stack: the re-apply fails, so the preview goes
    off (its stack removed, the mesh as before) and the reason stays in preview_error and the operator's
    report; it was a silent FINISHED with the preview off and no message."""
    from dqskin.blender import live, stack

    bpy = addon
    mesh = rig["mesh"]
    mesh.dqskin.method = 'DQS'
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'} and live.in_stack(mesh)
    with pytest.raises(RuntimeError, match="live preview stopped: .*the blend needs its vertex group"):
        bpy.ops.dqskin.method_set(method='BLEND')
    assert mesh.dqskin.method == 'BLEND'
    assert not live.is_active(mesh) and not mesh.dqskin.preview and stack.stack_state(mesh) is None
    assert "the blend needs its vertex group" in mesh.dqskin.preview_error
    assert [m.type for m in mesh.modifiers] == ['ARMATURE'] and not mesh.modifiers[0].use_deform_preserve_volume


def test_target_meshes_resolves_an_armature_to_every_mesh_it_deforms(addon, rig):
    from dqskin.ui import properties

    bpy = addon
    extra = [_duplicate_skinned(bpy, rig["mesh"], n) for n in ("bracelet", "eyes")]
    activate(bpy, rig["armature"])
    assert [m.name for m in properties.target_meshes(bpy.context)] == sorted(
        [rig["mesh"].name] + [e.name for e in extra])
    activate(bpy, extra[1])
    assert properties.target_meshes(bpy.context) == [extra[1]]


def test_rebake_replaces_copy_and_file_in_place_unless_a_new_version_is_asked(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    path = tmp_path / "shot.pc2"
    assert bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=5, filepath=str(path)) == {'FINISHED'}
    first = path.read_bytes()
    mesh.dqskin.method = 'LBS'
    activate(bpy, mesh)
    assert bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=5, filepath=str(path)) == {'FINISHED'}
    copies = [o for o in bpy.data.objects if o.get("dqskin_bake_source") == mesh]
    assert [c.name for c in copies] == [f"{mesh.name} LBS cache"] or len(copies) == 1
    assert path.read_bytes() != first and sorted(p.name for p in tmp_path.iterdir()) == ["shot.pc2"]
    assert not any(m.users == 0 for m in bpy.data.meshes)
    activate(bpy, mesh)
    assert bpy.ops.dqskin.bake(target="PC2", frame_start=1, frame_end=5, filepath=str(path),
                               new_version=True) == {'FINISHED'}
    copies = [o for o in bpy.data.objects if o.get("dqskin_bake_source") == mesh]
    assert len(copies) == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["shot.pc2", "shot_v2.pc2"]


def test_hide_original_in_renders_while_a_baked_copy_exists(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    assert bpy.ops.dqskin.bake(target="SHAPE_KEYS", frame_start=1, frame_end=3, hide_original=True) == {'FINISHED'}
    copy = next(o for o in bpy.data.objects if o.get("dqskin_bake_source") == mesh)
    assert mesh.hide_render and not copy.hide_render
    bpy.data.objects.remove(copy)
    bpy.context.view_layer.update()
    bpy.context.evaluated_depsgraph_get().update()
    assert not mesh.hide_render


@pytest.mark.parametrize("config, args, message", [
    (None, ["--resolution", "0x0"], "--resolution: '0x0': width and height must be whole numbers in 8..8192 pixels"),
    (None, ["--fail-threshold", "nan"], "--fail-threshold: must be a finite number, got nan"),
    ('resolution = "abc"', [], "cfg.toml: resolution: 'abc' is not of the form WxH"),
    ("resolution = 320", [], "cfg.toml: resolution: 320 is not of the form WxH"),
    ('fail_threshold = "x"', [], "cfg.toml: fail_threshold: expected a number, got 'x'"),
])
def test_example_regress_options_and_config_are_validated_in_one_line(tmp_path, config, args, message):
    scripts = os.path.join(os.path.dirname(ADDON), "scripts")
    if config is not None:
        (tmp_path / "cfg.toml").write_text(f'{config}\n[[check]]\nname = "a"\nrig = "candy_wrapper"\n')
        args = args + ["--config", "cfg.toml"]
    run = subprocess.run([sys.executable, os.path.join(scripts, "regress.py"), "--geometry-only", *args],
                         capture_output=True, text=True, timeout=300, cwd=str(tmp_path),
                         env=dict(os.environ, PYTHONPATH=ADDON))
    assert run.returncode != 0 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines()[-1].startswith("regress.py: error: " + message), run.stderr


def test_example_corrupt_reference_fails_its_check_names_the_file_and_update_repairs_it(tmp_path):
    regress = os.path.join(os.path.dirname(ADDON), "scripts", "regress.py")

    def run(*extra):
        return subprocess.run([sys.executable, regress, "--rigs", "candy_wrapper", "--methods", "dqs",
                               "--frames-per-rig", "1", "--references", "ref", "--output", "out", *extra],
                              capture_output=True, text=True, timeout=300, cwd=str(tmp_path),
                              env=dict(os.environ, PYTHONPATH=ADDON))

    assert run("--update").returncode == 0
    png = tmp_path / "ref" / "candy_wrapper" / "dqs_0001.png"
    png.write_bytes(os.urandom(3000))                      # random bytes: not a PNG
    (tmp_path / "out" / "report.html").unlink()
    bad = run()
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert f"cannot read the reference {png}" in bad.stdout and "cannot write" not in bad.stdout + bad.stderr
    assert "0 passed, 1 failed" in bad.stdout and (tmp_path / "out" / "report.html").is_file()
    assert run("--update").returncode == 0                 # --update rewrites it
    assert run().returncode == 0
