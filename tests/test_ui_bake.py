# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.bake: .pc2 point cache read back by Blender's Mesh Cache modifier, shape keys, errors, cancel."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from test_ui_support import activate, addon, candy_wrapper, save_character_library  # noqa: F401  (fixture)


def _evaluated_positions(bpy, obj):
    from dqskin.blender.skinning import evaluated_positions

    return evaluated_positions(obj)  # what the copy's Mesh Cache modifier plays


@pytest.fixture
def rig(addon):
    bpy = addon
    result = candy_wrapper(bpy)
    activate(bpy, result["mesh"])
    result["mesh"].dqskin.method = 'DQS'
    return result


def test_bake_pc2_is_played_by_mesh_cache_modifier_like_dqs(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender.skinning import skin
    from dqskin.core import pc2

    mesh = rig["mesh"]
    path = tmp_path / "candy.pc2"
    result = bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=37, filepath=str(path))
    assert result == {'FINISHED'}
    samples, start, sampling = pc2.read(path)
    assert samples.shape == (37, len(mesh.data.vertices), 3) and (start, sampling) == (1.0, 1.0)
    copy = bpy.data.objects[f"{mesh.name} DQS cache"]
    assert [m.type for m in copy.modifiers] == ['MESH_CACHE']
    assert not any(m.type == 'ARMATURE' for m in copy.modifiers)
    for frame in (1, 19, 28, 37):
        bpy.context.scene.frame_set(frame)
        expected = skin(mesh, "dqs")
        np.testing.assert_allclose(samples[frame - 1], expected, atol=1e-6)
        np.testing.assert_allclose(_evaluated_positions(bpy, copy), expected, atol=1e-5)
    # Not trivially equal: the twist moved the far end.
    assert np.abs(samples[-1] - samples[0]).max() > 0.5
    assert bpy.context.scene.frame_current == 37


def test_bake_restores_the_current_frame(addon, rig, tmp_path):
    bpy = addon
    bpy.context.scene.frame_set(7)
    bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=4, filepath=str(tmp_path / "a.pc2"))
    assert bpy.context.scene.frame_current == 7


def test_bake_shape_keys_play_dqs(addon, rig):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    assert bpy.ops.dqskin.bake(target='SHAPE_KEYS', frame_start=17, frame_end=21) == {'FINISHED'}
    copy = bpy.data.objects[f"{mesh.name} DQS shape keys"]
    keys = copy.data.shape_keys.key_blocks
    assert [k.name for k in keys] == ["Basis"] + [f"frame {f:04d}" for f in range(17, 22)]
    for frame in (17, 19, 21):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(_evaluated_positions(bpy, copy), skin(mesh, "dqs"), atol=1e-5)
    # One F-curve a key, 0 -> 1 -> 0 linear around its frame: between frames a linear blend.
    key = copy.data.shape_keys
    from dqskin.blender import actions
    fcurves = actions.action_fcurves(key.animation_data.action, getattr(key.animation_data, "action_slot", None))
    assert sorted(fc.data_path for fc in fcurves) == [f'key_blocks["frame {f:04d}"].value' for f in range(17, 22)]
    for fc in fcurves:
        frame = int(fc.data_path[len('key_blocks["frame '):][:4])
        assert [tuple(p.co) for p in fc.keyframe_points] == [(frame - 1, 0), (frame, 1), (frame + 1, 0)]
        assert {p.interpolation for p in fc.keyframe_points} == {'LINEAR'}
        assert fc.evaluate(frame + 0.25) == pytest.approx(0.75)
    assert not copy.hide_viewport
    assert bpy.context.preferences.edit.keyframe_new_interpolation_type == 'BEZIER'  # never touched
    bpy.context.scene.frame_set(19)
    at_19 = _evaluated_positions(bpy, copy)
    bpy.context.scene.frame_set(20)
    at_20 = _evaluated_positions(bpy, copy)
    bpy.context.scene.frame_set(19, subframe=0.25)
    np.testing.assert_allclose(_evaluated_positions(bpy, copy), 0.75 * at_19 + 0.25 * at_20, atol=1e-5)


@pytest.mark.parametrize("target", ["PC2", "SHAPE_KEYS"])
def test_bake_of_a_mesh_with_shape_keys_applies_them_once(addon, rig, tmp_path, target):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.shape_key_add(name="Basis", from_mix=False)
    bulge = mesh.shape_key_add(name="Bulge", from_mix=False)
    co = np.empty(len(mesh.data.vertices) * 3, dtype=np.float32)
    bulge.data.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[:, :2] *= 1.4  # fatter around the bone axis (z)
    bulge.data.foreach_set("co", co.ravel())
    bulge.value = 1.0
    mesh.active_shape_key_index = 1
    assert bpy.ops.dqskin.bake(target=target, frame_start=1, frame_end=37,
                               filepath=str(tmp_path / "keys.pc2")) == {'FINISHED'}
    suffix = "cache" if target == "PC2" else "shape keys"
    copy = bpy.data.objects[f"{mesh.name} DQS {suffix}"]
    names = [k.name for k in copy.data.shape_keys.key_blocks] if copy.data.shape_keys else []
    assert names == ([] if target == "PC2" else ["Basis"] + [f"frame {f:04d}" for f in range(1, 38)])
    assert [k.name for k in mesh.data.shape_keys.key_blocks] == ["Basis", "Bulge"]  # the original's stay
    for frame in (1, 19, 37):
        bpy.context.scene.frame_set(frame)
        expected = skin(mesh, "dqs")
        np.testing.assert_allclose(_evaluated_positions(bpy, copy), expected, atol=1e-5)
    rest = np.empty_like(co)
    mesh.data.vertices.foreach_get("co", rest.ravel())
    assert np.abs(co - rest).max() > 0.3  # the key matters: applied twice, the copy would be off


def test_bake_bad_frame_range_is_reported(addon, rig, tmp_path):
    bpy = addon
    path = tmp_path / "bad.pc2"
    with pytest.raises(RuntimeError, match=r"candy_wrapper_mesh: bad frame range 10-5.*set End"):
        bpy.ops.dqskin.bake(target='PC2', frame_start=10, frame_end=5, filepath=str(path))
    assert not path.exists()


def test_bake_without_armature_is_reported(addon, tmp_path):
    bpy = addon
    bpy.ops.mesh.primitive_cube_add()
    with pytest.raises(RuntimeError, match=r"Cube: no armature.*add one"):
        bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=2, filepath=str(tmp_path / "c.pc2"))
    assert list(tmp_path.iterdir()) == []
    assert [o.name for o in bpy.data.objects] == ["Cube"]


def test_bake_without_active_object_is_reported(addon):
    bpy = addon
    with pytest.raises(RuntimeError, match="No active object: select a mesh"):
        bpy.ops.dqskin.bake(target='SHAPE_KEYS')


def _data_counts(bpy):
    data = bpy.data
    return dict(objects=len(data.objects), meshes=len(data.meshes), shape_keys=len(data.shape_keys),
                actions=len(data.actions))


@pytest.mark.parametrize("own_keys", [False, True], ids=["plain", "with_shape_keys"])
@pytest.mark.parametrize("target", ["PC2", "SHAPE_KEYS"])
def test_cancelled_bake_leaves_nothing(addon, rig, tmp_path, target, own_keys):
    bpy = addon
    from dqskin.blender.bake import Baker

    scene = bpy.context.scene
    if own_keys:
        rig["mesh"].shape_key_add(name="Basis")
        rig["mesh"].shape_key_add(name="Bulge").value = 1.0
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    scene.frame_set(5)
    before = _data_counts(bpy)
    path = tmp_path / "new" / "folders" / "partial.pc2"
    baker = Baker(scene, rig["mesh"], 1, 37, target=target, filepath=str(path))
    for _ in range(3):
        assert baker.step()
    assert baker.done == 3
    assert path.with_name(path.name + ".partial").exists() == (target == "PC2")
    baker.cancel()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.blend"]  # no file, no folder made for it
    assert _data_counts(bpy) == before
    assert scene.frame_current == 5
    # Nothing half-removed either: the file saves without complaint (a leaked shape-key
    # datablock of the copy made Blender report an invalid 'from' pointer here).
    assert bpy.ops.wm.save_mainfile() == {'FINISHED'}


@pytest.mark.parametrize("stop", [KeyboardInterrupt, RuntimeError], ids=["base_exception", "exception"])
def test_bake_stopped_between_frames_leaves_nothing(addon, rig, tmp_path, stop):
    """``bake(between=...)`` (the farm's bake task passes its cancellation check): whatever it raises,
    a BaseException such as a cancellation too (the transaction rolls back on any of them),
    leaves no file, no copy and the frame as it was."""
    bpy = addon
    from dqskin.blender.bake import bake

    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    scene.frame_set(5)
    before = _data_counts(bpy)
    calls = []

    def between():
        calls.append(scene.frame_current)
        if len(calls) == 3:
            raise stop("stop")

    with pytest.raises(stop):
        bake(scene, rig["mesh"], 1, 37, "PC2", filepath=str(tmp_path / "new" / "stopped.pc2"), between=between)
    assert len(calls) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.blend"]
    assert _data_counts(bpy) == before
    assert scene.frame_current == 5
    copy, path = bake(scene, rig["mesh"], 1, 4, "PC2", filepath=str(tmp_path / "done.pc2"), between=lambda: None)
    assert copy is not None and os.path.isfile(path)


def test_finished_bakes_add_only_the_copy(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    mesh.shape_key_add(name="Basis")
    mesh.shape_key_add(name="Bulge").value = 1.0
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    before = _data_counts(bpy)
    bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=3)
    after_pc2 = dict(before, objects=before["objects"] + 1, meshes=before["meshes"] + 1)
    assert _data_counts(bpy) == after_pc2
    bpy.ops.dqskin.bake(target='SHAPE_KEYS', frame_start=1, frame_end=3)
    assert _data_counts(bpy) == dict(after_pc2, objects=after_pc2["objects"] + 1, meshes=after_pc2["meshes"] + 1,
                                     shape_keys=before["shape_keys"] + 1, actions=before["actions"] + 1)
    assert bpy.ops.wm.save_mainfile() == {'FINISHED'}


def test_cancelled_rebake_keeps_the_earlier_cache_and_its_copy_playing(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender.bake import Baker
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    scene = bpy.context.scene
    path = tmp_path / "shot.pc2"
    assert bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=37, filepath=str(path)) == {'FINISHED'}
    first = path.read_bytes()
    copy = bpy.data.objects[f"{mesh.name} DQS cache"]
    mesh.dqskin.method = 'LBS'  # the re-bake would write different positions
    baker = Baker(scene, mesh, 1, 37, target="PC2", filepath=str(path))
    for _ in range(5):
        assert baker.step()
    assert path.read_bytes() == first  # the new bake goes to shot.pc2.partial until it is done
    baker.cancel()
    assert path.read_bytes() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.pc2"]
    mesh.dqskin.method = 'DQS'
    for frame in (1, 28, 37):
        scene.frame_set(frame)
        np.testing.assert_allclose(_evaluated_positions(bpy, copy), skin(mesh, "dqs"), atol=1e-5)


def test_rebake_replaces_the_cache_when_it_finishes(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender.skinning import skin
    from dqskin.core import pc2

    mesh = rig["mesh"]
    path = tmp_path / "shot.pc2"
    bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=37, filepath=str(path))
    mesh.dqskin.method = 'LBS'
    bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=37, filepath=str(path), add_copy=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.pc2"]
    bpy.context.scene.frame_set(37)
    np.testing.assert_allclose(pc2.read(path)[0][-1], skin(mesh, "lbs"), atol=1e-6)


def test_bake_default_path_is_the_cache_folder_next_to_the_blend(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    assert bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=3) == {'FINISHED'}
    expected = tmp_path / "dqskin_cache" / f"shot_{mesh.name}.pc2"
    assert expected.is_file()
    modifier = bpy.data.objects[f"{mesh.name} DQS cache"].modifiers[0]
    assert modifier.filepath == f"//dqskin_cache/shot_{mesh.name}.pc2"   # moves with the .blend


def test_pc2_bake_of_an_unsaved_file_needs_a_saved_file_or_a_path(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender.bake import default_cache_path
    from dqskin.blender.skinning import SkinningError

    mesh = rig["mesh"]
    scene = bpy.context.scene
    scene.frame_set(5)
    before = sorted(o.name for o in bpy.data.objects)
    tempdir = sorted(os.listdir(bpy.app.tempdir)) if bpy.app.tempdir else []
    message = r"candy_wrapper_mesh: save the \.blend first, or give a File Path"
    with pytest.raises(SkinningError, match=message):
        default_cache_path(mesh, "//dqskin_cache/")
    # Not Blender's temporary folder, which it deletes on quit while the copy keeps the path.
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=2)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=2, filepath="//mine.pc2")
    assert sorted(o.name for o in bpy.data.objects) == before and scene.frame_current == 5
    assert (sorted(os.listdir(bpy.app.tempdir)) if bpy.app.tempdir else []) == tempdir
    # An absolute path (given, or as the cache folder) works; shape keys need no file at all.
    assert bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=2,
                               filepath=str(tmp_path / "given.pc2")) == {'FINISHED'}
    assert (tmp_path / "given.pc2").is_file()
    assert default_cache_path(mesh, str(tmp_path)) == str(tmp_path / "untitled_candy_wrapper_mesh.pc2")
    assert bpy.ops.dqskin.bake(target='SHAPE_KEYS', frame_start=1, frame_end=2) == {'FINISHED'}
    assert scene.frame_current == 5


MOVED_PLAYER = """
import json, sys
import bpy
import numpy as np
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
scene = bpy.context.scene
out = {"addons": sorted(a.module for a in bpy.context.preferences.addons)}
for name in sys.argv[2:]:
    positions = []
    for frame in (1, 19, 37):
        scene.frame_set(frame)
        evaluated = bpy.data.objects[name].evaluated_get(bpy.context.evaluated_depsgraph_get())
        mesh = evaluated.to_mesh()
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        positions.append(co.reshape(-1, 3).tolist())
        evaluated.to_mesh_clear()
    out[name] = positions
print("PLAYED " + json.dumps(out))
"""


def test_baked_file_moved_elsewhere_plays_without_the_add_on(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    shot = tmp_path / "shot"
    shot.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(shot / "shot.blend"))
    bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=37)
    bpy.ops.dqskin.bake(target='SHAPE_KEYS', frame_start=1, frame_end=37)
    expected = []
    for frame in (1, 19, 37):
        bpy.context.scene.frame_set(frame)
        expected.append(skin(mesh, "dqs"))
    bpy.ops.wm.save_mainfile()
    # "Another machine": the folder moved, the original gone, a fresh Blender without dqskin.
    moved = tmp_path / "elsewhere" / "shot"
    shutil.copytree(shot, moved)
    shutil.rmtree(shot)
    names = [f"{mesh.name} DQS cache", f"{mesh.name} DQS shape keys"]
    run = subprocess.run([sys.executable, "-c", MOVED_PLAYER, str(moved / "shot.blend")] + names,
                         capture_output=True, text=True, timeout=120)
    line = next((ln for ln in run.stdout.splitlines() if ln.startswith("PLAYED ")), None)
    assert line is not None, run.stdout[-2000:] + run.stderr[-2000:]
    played = json.loads(line[len("PLAYED "):])
    assert not any("dqskin" in module for module in played["addons"])
    for name in names:
        np.testing.assert_allclose(np.array(played[name], dtype=np.float32), np.array(expected), atol=1e-5,
                                   err_msg=name)


def test_bake_follows_the_mesh_method(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender.skinning import skin
    from dqskin.core import pc2

    mesh = rig["mesh"]
    mesh.dqskin.method = 'LBS'
    bpy.ops.dqskin.bake(target='PC2', frame_start=37, frame_end=37, filepath=str(tmp_path / "lbs.pc2"))
    assert f"{mesh.name} LBS cache" in bpy.data.objects
    bpy.context.scene.frame_set(37)
    np.testing.assert_allclose(pc2.read(tmp_path / "lbs.pc2")[0][0], skin(mesh, "lbs"), atol=1e-6)


def test_bake_panel_range_is_its_own_and_never_changes_the_scene_range(addon, rig, tmp_path):
    bpy = addon
    from dqskin.core import pc2

    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 37
    settings = scene.dqskin_bake
    assert settings.use_scene_range
    bpy.ops.dqskin.bake(target='PC2', filepath=str(tmp_path / "scene.pc2"), add_copy=False)
    assert pc2.read(tmp_path / "scene.pc2")[0].shape[0] == 37          # default: the scene's range
    settings.use_scene_range = False
    assert (settings.frame_start, settings.frame_end) == (1, 37)         # starts as the scene's
    settings.frame_start, settings.frame_end = 5, 8
    settings.frame_start = 12                                            # End follows, like the scene's
    assert (settings.frame_start, settings.frame_end) == (12, 12)
    settings.frame_start, settings.frame_end = 5, 8
    bpy.ops.dqskin.bake(target='PC2', filepath=str(tmp_path / "own.pc2"), add_copy=False)
    samples, start, _ = pc2.read(tmp_path / "own.pc2")
    assert samples.shape[0] == 4 and start == 5.0
    assert bpy.ops.dqskin.bake(target='SHAPE_KEYS') == {'FINISHED'}
    keys = bpy.data.objects[f"{rig['mesh'].name} DQS shape keys"].data.shape_keys.key_blocks
    assert [k.name for k in keys][1:] == [f"frame {f:04d}" for f in range(5, 9)]
    assert (scene.frame_start, scene.frame_end) == (1, 37)              # the timeline is untouched
    settings.use_scene_range = True
    settings.use_scene_range = False
    assert (settings.frame_start, settings.frame_end) == (5, 8)          # the bake's range is kept


@pytest.mark.parametrize("target", ["PC2", "SHAPE_KEYS"])
def test_bake_of_a_mesh_in_live_preview_leaves_the_preview_alone(addon, rig, tmp_path, target, monkeypatch):
    bpy = addon
    from dqskin.blender import live

    mesh = rig["mesh"]
    mesh.dqskin.preview_copy = True        # the copy is what this test checks
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'} and live.is_active(mesh)
    disabled = []
    disable = live.disable
    monkeypatch.setattr(live, "disable", lambda obj: (disabled.append(obj.name), disable(obj)))
    preview_object = mesh.dqskin.preview_object
    preview_name = preview_object.name

    def state():
        return (mesh.hide_get(), mesh.hide_viewport, mesh.select_get(), mesh.dqskin.preview,
                mesh.dqskin.saved_state, [(m.name, m.show_viewport) for m in mesh.modifiers])

    before = state()
    assert before[0] and before[4]  # hidden, with a saved state to restore
    assert bpy.ops.dqskin.bake(target=target, frame_start=1, frame_end=3,
                               filepath=str(tmp_path / "p.pc2")) == {'FINISHED'}
    assert state() == before and live.is_active(mesh) and mesh.dqskin.preview_object == preview_object
    assert disabled == []  # the copy's preview flag was cleared without running live.disable on it
    suffix = "cache" if target == "PC2" else "shape keys"
    copy = bpy.data.objects[f"{mesh.name} DQS {suffix}"]
    settings = copy.dqskin
    assert (settings.preview, settings.saved_state, settings.preview_object) == (False, "", None)
    assert not copy.hide_get() and not copy.hide_viewport
    # Turning the preview off still restores the original exactly.
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert not mesh.hide_get() and all(m.show_viewport for m in mesh.modifiers)
    assert preview_name not in bpy.data.objects


def test_bake_range_and_path_are_not_remembered_between_clicks(addon):
    bpy = addon
    # Remembered values would replace the -1 / "" placeholders from the second click on.
    properties = bpy.ops.dqskin.bake.get_rna_type().properties
    for name in ("frame_start", "frame_end", "filepath"):
        assert properties[name].is_skip_save, name


def test_pc2_round_trip_and_checks(tmp_path):
    from dqskin.core import pc2

    samples = np.random.default_rng(1).normal(size=(4, 10, 3)).astype(np.float32)
    pc2.write(tmp_path / "a.pc2", samples, start=3.0, sampling=0.5)
    data, start, sampling = pc2.read(tmp_path / "a.pc2")
    np.testing.assert_array_equal(data, samples)
    assert (start, sampling) == (3.0, 0.5)
    assert (tmp_path / "a.pc2").stat().st_size == 32 + 4 * 10 * 12
    with pytest.raises(ValueError, match="NaN"):
        pc2.write(tmp_path / "b.pc2", np.full((1, 2, 3), np.nan))
    assert not (tmp_path / "b.pc2").exists() and not (tmp_path / "b.pc2.partial").exists()
    # A failed write over an existing cache leaves that cache as it was.
    with pytest.raises(ValueError, match="NaN"):
        pc2.write(tmp_path / "a.pc2", np.full((1, 10, 3), np.nan))
    np.testing.assert_array_equal(pc2.read(tmp_path / "a.pc2")[0], samples)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pc2"]
    (tmp_path / "c.pc2").write_bytes(b"POINTCACHE2\0" + b"\0" * 8)
    with pytest.raises(ValueError, match="too short"):
        pc2.read(tmp_path / "c.pc2")


def test_bake_cache_takes_the_armature_modifier_place(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    mesh.modifiers.new("Subdivision", 'SUBSURF')
    bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=2, filepath=str(tmp_path / "s.pc2"))
    copy = bpy.data.objects[f"{mesh.name} DQS cache"]
    assert [m.type for m in copy.modifiers] == ['MESH_CACHE', 'SUBSURF']
    assert [m.type for m in mesh.modifiers] == ['ARMATURE', 'SUBSURF']  # the original is untouched


@pytest.mark.parametrize("method", ['COR', 'BLEND'])
def test_bake_of_a_mesh_with_dqskin_in_its_stack_plays_the_cache_once(addon, rig, tmp_path, method):
    """The baked copy of a mesh whose method is in the modifier stack keeps none of that stack: a
    CoR deformer (Geometry Nodes) left below the Mesh Cache would deform the baked positions again."""
    bpy = addon
    from dqskin.blender import stack
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.dqskin.method = method
    if method == 'BLEND':
        group = mesh.vertex_groups.new(name="dqs_amount")
        group.add(range(len(mesh.data.vertices)), 0.5, 'REPLACE')
        mesh.dqskin.blend_group = group.name
    assert bpy.ops.dqskin.apply_to_stack() == {'FINISHED'} and stack.stack_state(mesh) is not None
    path = tmp_path / "stacked.pc2"
    assert bpy.ops.dqskin.bake(target='PC2', frame_start=19, frame_end=19, filepath=str(path)) == {'FINISHED'}
    copy = next(o for o in bpy.data.objects if o.name.startswith(f"{mesh.name} ") and o.name.endswith(" cache"))
    assert [m.type for m in copy.modifiers] == ['MESH_CACHE'], [m.name for m in copy.modifiers]
    assert stack.stack_state(copy) is None
    bpy.context.scene.frame_set(19)
    expected = skin(mesh, method.lower())
    np.testing.assert_allclose(_evaluated_positions(bpy, copy), expected, atol=1e-5)
    assert stack.stack_state(mesh) is not None            # the original keeps its stack


def _link_character(bpy, tmp_path):
    """The candy wrapper saved as a library (collection "Character") and linked into a fresh file: the
    Character collection is then in bpy.data, in no scene yet."""
    import dqskin

    rig = candy_wrapper(bpy)
    save_character_library(bpy, tmp_path / "character.blend", rig["objects"])
    dqskin.unregister()
    dqskin.register()
    with bpy.data.libraries.load(str(tmp_path / "character.blend"), link=True) as (_src, dst):
        dst.collections = ["Character"]


@pytest.mark.parametrize("method", ['DQS', 'COR'])
def test_the_baked_copy_of_an_overridden_mesh_plays_the_cache_alone_after_a_reopen(addon, tmp_path, method):
    """The copy of a library override was an override too: reopened, it had its library's Armature
    modifier back after the Mesh Cache, and deformed the baked positions a second time (the farm's
    --bake path renders such a copy). The copy is a plain local object: only the cache, after a reopen."""
    bpy = addon
    from dqskin.blender.skinning import skin

    _link_character(bpy, tmp_path)
    bpy.data.collections["Character"].override_hierarchy_create(bpy.context.scene, bpy.context.view_layer,
                                                                do_fully_editable=True)
    mesh = next(o for o in bpy.data.objects if o.type == 'MESH' and o.override_library is not None)
    mesh.dqskin.method = method
    bpy.context.scene.frame_set(19)
    expected = skin(mesh, method.lower())
    shot = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(shot))
    activate(bpy, mesh)
    assert bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=37) == {'FINISHED'}
    name = f"{mesh.name} {method} cache"
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(shot))
    copy = bpy.data.objects[name]
    assert copy.override_library is None and copy.library is None
    assert [m.type for m in copy.modifiers] == ['MESH_CACHE'], [m.name for m in copy.modifiers]
    bpy.context.scene.frame_set(19)
    np.testing.assert_allclose(_evaluated_positions(bpy, copy), expected, atol=1e-5)


@pytest.mark.parametrize("target", ['SHAPE_KEYS', 'PC2'])
def test_a_linked_character_bakes_to_a_local_copy(addon, tmp_path, target):
    """A mesh linked from a library (no override) baked, then its last step looked the mesh up by
    ``name_full`` ("name [character.blend]"), which ``bpy.data.objects`` cannot find: "an internal error",
    a traceback, and the bake thrown away (a probe). The bake's copy is local and plays the frames."""
    bpy = addon
    from dqskin.blender.skinning import skin

    _link_character(bpy, tmp_path)
    bpy.context.scene.collection.children.link(bpy.data.collections["Character"])
    mesh = next(o for o in bpy.data.objects if o.type == 'MESH' and o.library is not None)
    bpy.context.scene.frame_set(19)
    expected = skin(mesh, "dqs")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    activate(bpy, mesh)
    assert bpy.ops.dqskin.bake(target=target, frame_start=1, frame_end=37) == {'FINISHED'}
    copy = next(o for o in bpy.data.objects if o.type == 'MESH' and o.library is None and o.name.startswith(mesh.name))
    bpy.context.scene.frame_set(19)
    np.testing.assert_allclose(_evaluated_positions(bpy, copy), expected, atol=1e-5)
