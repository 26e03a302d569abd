# SPDX-License-Identifier: GPL-3.0-or-later
"""Issue 10's last pass: the API, the operators and both scripts probed as a demanding new user
would (the probe list: /work/coord/probe_list.md). One test per defect found, on the real bpy and
the real scripts; each failed before its fix.
"""
import os
import subprocess
import sys

import pytest

from render_helpers import PYTHON, REGRESS, RENDER, build_blend, run_script, tiny_tmpfs
from test_ui_support import activate, addon, candy_wrapper  # noqa: F401  (fixture)

NO_UPDATE = {"DQSKIN_TEST_UPDATE": ""}
TINY = ("--resolution", "64x48", "--no-sheet", "--no-animation")

# A sample rig saved with one bone at zero scale (riggers hide geometry so): the LBS/DQS comparison's
# metrics raised a bare ValueError ("child_direction must be a finite non-zero vector").
_ZERO_SCALE = r'''
import sys
import bpy
from dqskin.blender import sample_rigs
bpy.ops.wm.read_factory_settings(use_empty=True)
rig = sample_rigs.build("candy_wrapper")
rig["armature"].animation_data_clear()
rig["armature"].pose.bones[-1].scale = (0, 0, 0)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-1])
'''


def _one_line(result, needle, status=2):
    lines = result.stderr.strip().splitlines()
    assert result.returncode == status, result.stdout[-2000:] + result.stderr[-2000:]
    assert "Traceback" not in result.stdout + result.stderr, result.stdout[-2000:] + result.stderr[-2000:]
    assert len(lines) == 1 and needle in lines[0], result.stderr


@pytest.fixture(scope="module")
def blends(tmp_path_factory):
    folder = tmp_path_factory.mktemp("probe_blends")
    zero = folder / "zero_scale.blend"
    subprocess.run([PYTHON, "-c", _ZERO_SCALE, str(zero)], check=True, capture_output=True, timeout=120,
                   env={**os.environ, "PYTHONPATH": str(RENDER.parents[1] / "addon")})
    (folder / "random.blend").write_bytes(os.urandom(4000))
    # A file from a Blender to come (9.9): its header, then what no Blender here can read.
    (folder / "future.blend").write_bytes(b"BLENDER17-01v0909" + bytes(4000))
    (folder / "folder.blend").mkdir()
    return {"tiny": build_blend(folder / "tiny.blend"), "zero": zero, "random": folder / "random.blend",
            "folder": folder / "folder.blend", "future": folder / "future.blend"}


# --- API --------------------------------------------------------------------------------------

def test_sample_rig_builder_names_a_list_or_a_folder_instead_of_a_type_error(addon, tmp_path):
    from dqskin.blender import sample_rigs
    from dqskin.errors import SampleRigError

    bpy = addon
    before = len(bpy.data.objects)
    with pytest.raises(SampleRigError, match=r"^\['candy_wrapper'\] is not a rig name or a path .*available: "
                                             r"candy_wrapper"):
        sample_rigs.build(["candy_wrapper"])             # was TypeError: expected str ... not list
    with pytest.raises(SampleRigError, match=r"is a folder; give a \.toml definition file"):
        sample_rigs.build(str(tmp_path))                   # was "no such definition file"
    with pytest.raises(SampleRigError, match=r"^'' is not a rig name"):
        sample_rigs.build("")
    assert len(bpy.data.objects) == before


# --- operators ----------------------------------------------------------------------------------

def _pose_mode(bpy, armature):
    activate(bpy, armature)
    bpy.ops.object.mode_set(mode='POSE')
    bpy.ops.pose.select_all(action='SELECT')


@pytest.mark.parametrize("start, end, message", [
    # 100 000 000 ran out of memory; one past Blender's last frame keeps a regression of this test bounded
    (1, 1_048_575, "Bake Screw End frame: 1048575 is out of range; allowed: 0..1048574"),
    (-30, 5, "Bake Screw Start frame: -30 is out of range; allowed: 0..1048574"),             # was baked silently
])
def test_bake_screw_frames_are_validated(addon, start, end, message):
    bpy = addon
    rig = candy_wrapper(bpy)
    _pose_mode(bpy, rig["armature"])
    actions = sorted(a.name for a in bpy.data.actions)
    with pytest.raises(RuntimeError, match=f"candy_wrapper_armature: {message}"):
        bpy.ops.dqskin.bake_screw(bones='ALL', use_action_range=False, frame_start=start, frame_end=end)
    assert sorted(a.name for a in bpy.data.actions) == actions


def test_slerp_pose_refuses_a_nan_factor_by_name(addon):
    bpy = addon
    rig = candy_wrapper(bpy)
    _pose_mode(bpy, rig["armature"])
    bpy.context.scene.frame_set(10)
    before = [tuple(pb.rotation_quaternion) for pb in rig["armature"].pose.bones]
    # was "candy_wrapper_armature: sample times: contain NaN or Inf": not what the user typed
    with pytest.raises(RuntimeError, match=r"candy_wrapper_armature: Slerp Pose Factor: must be a finite "
                                           r"number, got nan"):
        bpy.ops.dqskin.slerp_pose(factor=float("nan"))
    assert [tuple(pb.rotation_quaternion) for pb in rig["armature"].pose.bones] == before


# --- render.py ----------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["folder", "random", "future", "output_file", "output_under_file",
                                  "frames_empty", "objects_empty"])
def test_render_refuses_in_one_line_before_any_work(blends, tmp_path, case):
    out = tmp_path / "out"
    (tmp_path / "afile").write_text("x")
    args, needle = {
        "folder": ((blends["folder"], "-o", out), "folder.blend: is a folder, not a .blend file"),  # "no such file"
        # Blender's own "Error: File format ..." line came first, on stdout
        "random": ((blends["random"], "-o", out), "random.blend: cannot be opened as a .blend file (File format"),
        # 4.2 reads a 5.0 file as "not a blend file": now it says which Blender saved it
        "future": ((blends["future"], "-o", out), "it was saved by Blender 9.9, newer than this Blender"),
        "output_file": ((blends["tiny"], "-o", tmp_path / "afile"),           # was "[Errno 17] File exists"
                        f"--output: '{tmp_path / 'afile'}' is a file, not a folder; give a folder"),
        "output_under_file": ((blends["tiny"], "-o", tmp_path / "afile" / "x"),
                              f"--output: '{tmp_path / 'afile'}' is a file, so the folder"),
        # an empty shell variable rendered every frame / every mesh
        "frames_empty": ((blends["tiny"], "--frames", "", "-o", out), "--frames: '' names no frame"),
        "objects_empty": ((blends["tiny"], "--objects", "", "-o", out), "--objects '': names no object"),
    }[case]
    result = run_script(RENDER, *args, "--skinner", "modifier", *TINY)
    _one_line(result, needle)
    assert "Read blend" not in result.stdout and "Error:" not in result.stdout, result.stdout
    assert not out.exists() or not list(out.iterdir())


def test_render_error_deep_in_the_work_is_one_line_not_a_traceback(blends, tmp_path):
    # --method compare on a zero-scale bone raised a bare ValueError in the metrics: a traceback.
    result = run_script(RENDER, blends["zero"], "--method", "compare", "--frames", "1", "-o", tmp_path / "out",
                        *TINY)
    if result.returncode == 0:                              # Compare measures it (issue 10 §2 fixed)
        assert (tmp_path / "out" / "frame_0001.png").is_file()
        return
    _one_line(result, "render.py: error: ")
    assert not list((tmp_path / "out").glob("*.partial"))


def test_render_says_when_a_shard_gets_no_frame(blends, tmp_path):
    result = run_script(RENDER, blends["tiny"], "--skinner", "modifier", "--frames", "1", "--shard", "3/4",
                        "-o", tmp_path / "out", *TINY)
    assert result.returncode == 0, result.stderr
    assert "--shard 3/4: no frame of the 1 requested falls to this shard; nothing to render" in result.stdout


# --- regress.py ---------------------------------------------------------------------------------

def test_regress_check_failing_deep_in_the_work_fails_alone(blends, tmp_path):
    # The zero-scale comparison's ValueError ended the whole run with a traceback and no report; a
    # .blend of random bytes gave a two-line note with Blender's "Error: " in it.
    config = tmp_path / "c.toml"
    config.write_text(f'resolution = [64, 48]\n[[check]]\nname = "zero"\nfile = "{blends["zero"]}"\n'
                      f'method = "compare"\nframes = [1]\n[[check]]\nname = "noise"\nfile = "{blends["random"]}"\n'
                      f'frames = [1]\n[[check]]\nname = "good"\nfile = "{blends["tiny"]}"\nmethod = "lbs"\n'
                      f'skinner = "modifier"\nframes = [1]\n')
    result = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", "--references",
                        tmp_path / "refs", "--geometry-only", env=NO_UPDATE)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stdout + result.stderr
    assert "good_0001" in result.stdout and (tmp_path / "out" / "report.html").is_file(), result.stdout
    noise = [ln for ln in result.stdout.splitlines() if "noise" in ln and "not run" in ln]
    assert len(noise) == 1 and "check 2 (noise): " in noise[0] and "(File format is not supported" in noise[0] \
        and "Error: " not in noise[0], result.stdout
    assert "Read blend" not in result.stdout


@pytest.mark.parametrize("args, needle", [
    (("--rigs", ","), "--rigs ',': names no rig"),                          # ran every rig
    (("--output", "{afile}"), "--output: '{afile}' is a file, not a folder"),  # found after all checks rendered
    (("--references", "{afile}"), "--references: '{afile}' is a file, not a folder"),  # "no reference image"
    (("--verdicts", "{tmp}/v.txt"), "--verdicts: '{tmp}/v.txt' does not end with .json"),  # --merge ignores it
    (("--merge", "{afile}"), "--merge: {afile}: is a file; give the folder"),  # "no such folder"
    (("--merge", "{tmp}", "--expect", "-1"), "--expect -1: the number of verdicts files must be at least 1"),
])
def test_regress_paths_and_counts_are_checked_before_any_work(tmp_path, args, needle):
    (tmp_path / "afile").write_text("x")
    fill = {"afile": tmp_path / "afile", "tmp": tmp_path}
    args = [a.format(**fill) for a in args]
    if "--output" not in args:
        args += ["--output", str(tmp_path / "out")]
    result = run_script(REGRESS, "--methods", "lbs", "--frames-per-rig", "1", *args, env=NO_UPDATE)
    _one_line(result, needle.format(**fill))
    assert "passed" not in result.stdout


@pytest.fixture
def read_only_folder(tmp_path):
    """A read-only tmpfs (a mounted disc, a read-only share): root can not write there either."""
    unmount = tiny_tmpfs(tmp_path / "ro", "64k")
    try:
        if subprocess.run(["mount", "-o", "remount,ro", str(tmp_path / "ro")], capture_output=True).returncode:
            pytest.skip("cannot remount the tmpfs read-only")
        yield tmp_path / "ro"
    finally:
        unmount()


def test_a_read_only_file_system_is_named_so_by_every_path_check(addon, read_only_folder):
    # It said "(permission denied)", which sends a user to chmod, not to another disk.
    bpy = addon
    rig = candy_wrapper(bpy)
    activate(bpy, rig["mesh"])
    before = sorted(o.name for o in bpy.data.objects)
    with pytest.raises(RuntimeError, match=rf"candy_wrapper_mesh: point cache: cannot write in '{read_only_folder}' "
                                           r"\(a read-only file system\); choose another folder"):
        bpy.ops.dqskin.bake(target='PC2', frame_start=1, frame_end=2, filepath=str(read_only_folder / "a" / "x.pc2"))
    assert sorted(o.name for o in bpy.data.objects) == before
    for script in (RENDER, REGRESS):
        result = run_script(script, "--output", read_only_folder / "out", "--resolution", "64x48", env=NO_UPDATE)
        _one_line(result, f"--output: cannot write in '{read_only_folder}' (a read-only file system)")


# --- sample-rig definitions ---------------------------------------------------------------------

_CANDY = os.path.join(os.path.dirname(RENDER.parent), "sample_rigs", "candy_wrapper.toml")


@pytest.mark.parametrize("old, new, message", [
    # a typo was silently ignored: the rig was built with the default 21 rings
    ("rings = 21", "ringz = 21", r"\[mesh\]: unknown key 'ringz'; did you mean 'rings'\?"),
    ("frame_start = 1", "frame_strat = 1", r"unknown key 'frame_strat'; did you mean 'frame_start'\?"),
    ("roll = 0.0 ", "rol = 0.0 ", r"\[\[bones\]\] 0: unknown key 'rol'; did you mean 'roll'\?"),
    ("width = 1.0", "widht = 1.0", r"\[weights\]: unknown key 'widht'; did you mean 'width'\?"),
    # two poses at one frame: the second silently replaced the first's keys
    ("frame = 37", "frame = 1", r"\[\[poses\]\] 1 frame: 1 is also the frame of \[\[poses\]\] 0"),
])
def test_sample_rig_definition_mistakes_are_named_not_ignored(addon, tmp_path, old, new, message):
    from dqskin.blender import sample_rigs
    from dqskin.errors import SampleRigError

    bpy = addon
    with open(_CANDY, encoding="utf-8") as stream:
        text = stream.read()
    assert old in text
    path = tmp_path / "mine.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(SampleRigError, match=r"^mine\.toml: " + message):
        sample_rigs.build(str(path))
    assert not bpy.data.objects and not bpy.data.actions


def test_add_sample_rig_says_it_changed_the_scenes_frame_range(addon, capfd):
    # The rig sets the scene's range to its own (1-37): a user's 1-250 changed without a word.
    bpy = addon
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 250
    capfd.readouterr()
    assert bpy.ops.dqskin.add_sample_rig() == {'FINISHED'}
    assert (scene.frame_start, scene.frame_end) == (1, 37)
    assert "sample rig added, frames 1-37; the scene's frame range was 1-250" in capfd.readouterr().out
    assert bpy.ops.dqskin.add_sample_rig() == {'FINISHED'}      # same range again: nothing to say
    assert "the scene's frame range was" not in capfd.readouterr().out


# --------------------------------------------------------------------------------------------
# Found by the probe in files other engineers owned that round; fixed at merge time.

@pytest.fixture
def rig(addon):
    result = candy_wrapper(addon)
    activate(addon, result["mesh"])
    return result


@pytest.mark.parametrize("method", ["slerp", None, 3])
def test_skin_with_an_unknown_method_names_the_mesh_and_the_methods(rig, method):
    from dqskin.blender.skinning import skin
    from dqskin.errors import SkinningError

    with pytest.raises(SkinningError, match=rf"^{rig['mesh'].name}: method .* is not one of lbs, dqs, blend, cor"):
        skin(rig["mesh"], method=method)


@pytest.mark.parametrize("weight_check", ["sometimes", None])
def test_skin_with_an_unknown_weight_check_names_the_mesh(rig, weight_check):
    from dqskin.blender.skinning import skin
    from dqskin.errors import SkinningError

    with pytest.raises(SkinningError, match=rf"^{rig['mesh'].name}: weight_check must be 'auto', 'always' or"):
        skin(rig["mesh"], weight_check=weight_check)


def test_an_armature_without_bones_is_named_as_such(addon, rig):
    bpy = addon
    from dqskin.blender.skinning import skin
    from dqskin.errors import SkinningError

    empty = bpy.data.objects.new("NoBones", bpy.data.armatures.new("NoBones"))
    bpy.context.scene.collection.objects.link(empty)
    rig["mesh"].modifiers["Armature"].object = empty
    with pytest.raises(SkinningError, match="its armature 'NoBones' has no bones; add bones"):
        skin(rig["mesh"], "dqs")


def test_the_blender_that_saved_a_file_is_read_from_its_header(bpy, tmp_path):
    """Saved here (compressed or not, Zstandard in 4.x and 5.0): this Blender's version; not a .blend: None."""
    sys.path.insert(0, str(RENDER.parent))
    import _script_support

    for compress in (False, True):
        path = tmp_path / f"saved_{compress}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=compress)
        assert _script_support.blend_saved_by(str(path)) == tuple(bpy.app.version[:2]), compress
    assert _script_support.blend_saved_by(str(RENDER)) is None
