# SPDX-License-Identifier: GPL-3.0-or-later
"""scripts/render.py: frames, shards, outputs and errors, run as a real script in subprocesses.

Most renders are tiny (32x24 or 64x48, Workbench) on a two-bone rig made here (render_helpers);
the sample rigs and dqskin's engine are covered where they are available.
"""
import os
import pathlib
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from render_helpers import (PYTHON, RENDER, REPO, bridge_available, build_blend, load_script, png_with_note,
                            run_script, save_with_blend_group, save_with_stack, tiny_tmpfs)

TINY = ("--resolution", "32x24")


def _load_render_script():
    return load_script(RENDER)


@pytest.fixture(scope="module")
def blends(tmp_path_factory):
    folder = tmp_path_factory.mktemp("blends")
    return {"tiny": build_blend(folder / "tiny.blend"),
            "cube": build_blend(folder / "cube.blend", kind="cube")}


def _rendered_frames(stdout):
    return [int(m) for m in re.findall(r"\(scene frame (\d+)\)", stdout)]


def _pixels(path):
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def _assert_clean_error(result, *needles):
    assert result.returncode != 0, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    assert "render.py: error:" in result.stderr, result.stderr
    for needle in needles:
        assert needle in result.stderr, result.stderr


# --- arguments ------------------------------------------------------------------------------

def test_help_works_under_the_bpy_module():
    result = run_script(RENDER, "--help")
    assert result.returncode == 0, result.stderr
    for option in ("--method", "--frames", "--shard", "--engine", "--resolution", "--assemble", "--skip-existing",
                   "--output"):
        assert option in result.stdout


def test_shard_frames_partition_any_frame_list():
    script = _load_render_script()
    for frames in (list(range(1, 13)), list(range(5, 6)), [1, 4, 9, 10, 30]):
        for count in (1, 2, 3, 4, 7):
            parts = [script.shard_frames(frames, i, count) for i in range(1, count + 1)]
            flat = [f for part in parts for f in part]
            assert sorted(flat) == frames and len(flat) == len(set(flat))
    assert script.parse_frames("1-3,7,5-6,3") == [1, 2, 3, 5, 6, 7]
    assert script.parse_shard("2/3") == (2, 3)
    # messages name at most 4 frames one by one (render.py and regress.py say the same)
    assert script.compact([30]) == "30" and script.compact([1, 5, 9, 12]) == "1, 5, 9, 12"
    assert script.compact(range(29, 501)) == "29..500 (472 frames)"


def test_frame_specs_outside_blenders_frame_range_are_refused_before_any_work():
    # "--frames 1-99999999999" built a set of 1e11 frames (memory exhausted) before the scene
    # was even opened; every frame number is now checked against dqskin.validate's frame bound.
    script = _load_render_script()
    from dqskin.errors import RenderSetupError

    with pytest.raises(RenderSetupError, match=r"^--frames: 99999999999 is out of range; allowed: 0\.\.1048574$"):
        script.parse_frames("1-99999999999")
    with pytest.raises(RenderSetupError, match=r"^--frames: 1048575 is out of range"):
        script.parse_frames("0-1048575")
    with pytest.raises(RenderSetupError, match=r"^--frames: -3 is out of range"):
        script.parse_frames("-3")
    assert script.parse_frames("1048574") == [1048574]


def test_script_arguments_come_after_double_dash(monkeypatch):
    _load_render_script()                       # puts scripts/ on sys.path
    import _script_support as script

    monkeypatch.setattr(sys, "argv", ["blender", "-b", "x.blend", "--python", "render.py", "--",
                                      "--method", "lbs"])
    assert script.script_argv() == ["--method", "lbs"]
    monkeypatch.setattr(sys, "argv", ["blender", "-b", "--python", "render.py"])
    assert script.script_argv() == []


# --- camera and volumes (in process) --------------------------------------------------------

def _box(bpy, name, half=1.0):
    import bmesh

    mesh = bpy.data.meshes.new(name)
    built = bmesh.new()
    bmesh.ops.create_cube(built, size=2.0 * half)
    built.to_mesh(mesh)
    built.free()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def test_camera_framing_poses_at_most_32_evenly_spaced_frames(bpy):
    from dqskin.core.framing import sample_frames

    _load_render_script()                       # puts scripts/ (the batch package) on sys.path
    from batch import camera

    assert sample_frames(range(1, 11)) == list(range(1, 11))
    picked = sample_frames(range(1, 501))
    assert len(picked) == 32 and picked[0] == 1 and picked[-1] == 500
    assert np.ptp(np.diff(picked)) <= 1                          # evenly spaced
    assert sample_frames(range(1, 501)) == picked                  # the same in every shard

    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 500
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    box = _box(bpy, "Box")
    posed = []

    def set_frame(frame):
        posed.append(frame)
        box.location.x = frame / 100.0                            # moves 5 units over the range
        scene.frame_set(frame)

    made = camera.frame_camera(scene, [box], range(1, 501), set_frame=set_frame)
    assert len(posed) <= 33 and set(posed[:-1]) <= set(picked)     # + putting the frame back
    assert made.data.ortho_scale > 5.0 + 2.0                      # sees the first and last pose


def _skinned_box(bpy, name, half=0.5):
    """A closed box skinned to one bone by an Armature modifier (rest pose: it does not move)."""
    box = _box(bpy, name, half)
    data = bpy.data.armatures.new(name + "Arm")
    armature = bpy.data.objects.new(name + "Arm", data)
    bpy.context.scene.collection.objects.link(armature)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    bone = data.edit_bones.new("bone")
    bone.head, bone.tail = (0.0, 0.0, -half), (0.0, 0.0, half)
    bpy.ops.object.mode_set(mode="OBJECT")
    box.vertex_groups.new(name="bone").add(list(range(len(box.data.vertices))), 1.0, "REPLACE")
    box.modifiers.new("Armature", "ARMATURE").object = armature
    return box


def test_modifier_comparison_measures_against_the_shape_key_rest(bpy):
    """The modifier comparison's volumes are measuring.measure's: the rest is the mesh after its
    shape keys (a grown key: ratio 1, not 8 as against the basis); a mesh enclosing no volume
    is still compared, its volume marked undefined (issue 10 §2: measure what can be measured)."""
    _load_render_script()
    from batch import scene as setup

    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 2
    box = _skinned_box(bpy, "Keyed")                              # volume 1
    box.shape_key_add(name="Basis")
    grown = box.shape_key_add(name="Grown")
    for point in grown.data:
        point.co = point.co * 2.0                                 # volume 8 at value 1
    grown.value = 1.0
    assert setup.skinned_meshes(scene) == [box]
    stage = setup.prepare(scene, [box], "compare", "modifier")
    stage.set_frame(1)
    assert stage.volumes["lbs"] == pytest.approx(1.0, rel=1e-5)
    assert stage.volumes["dqs"] == pytest.approx(1.0, rel=1e-5)
    labels = [o for o in stage.objects if o.type == 'FONT']
    assert sorted(o.data.body.splitlines()[1] for o in labels) == ["volume 1.000", "volume 1.000"]

    flat = _skinned_box(bpy, "Flat")
    for vertex in flat.data.vertices:
        vertex.co.z = 0.0
    flat_stage = setup.prepare(scene, [flat], "compare", "modifier")   # measured; its volume is undefined
    flat_stage.set_frame(1)
    assert "lbs" not in flat_stage.volumes and "dqs" not in flat_stage.volumes
    flat_labels = [o.data.body for o in flat_stage.objects if o.type == 'FONT']
    assert flat_labels and all("volume undefined" in text for text in flat_labels), flat_labels


def test_a_mesh_dqskin_cannot_read_is_refused_by_name(bpy):
    """The toolkit's Armature-modifier lookup is the bridge's (dqskin.blender.modifier)."""
    _load_render_script()
    from batch import scene as setup

    box = _skinned_box(bpy, "Twice")
    box.modifiers.new("Armature.001", "ARMATURE").object = box.modifiers[0].object
    with pytest.raises(setup.RenderSetupError,
                       match="Twice: Armature modifier 'Armature.001' deforms the result of 'Armature' a second time"):
        setup.skinned_meshes(bpy.context.scene)


# --- shards ---------------------------------------------------------------------------------

def test_shards_render_every_frame_exactly_once(blends, tmp_path):
    out = tmp_path / "job"
    seen = []
    for index in (1, 2, 3):
        result = run_script(RENDER, blends["tiny"], "--skinner", "modifier", "--method", "lbs",
                            "--frames", "1-10", "--shard", f"{index}/3", "-o", out, *TINY)
        assert result.returncode == 0, result.stderr
        frames = _rendered_frames(result.stdout)
        assert frames == list(range(1, 11))[index - 1::3]
        # progress: frame i/n of this shard, with elapsed time and the time left
        progress = re.findall(r"frame (\d+)/(\d+) \(scene frame \d+\)\s+elapsed [\d.]+ s\s+eta [\d.]+ s", result.stdout)
        assert [(int(i), int(n)) for i, n in progress] == [(i, len(frames)) for i in range(1, len(frames) + 1)]
        seen.extend(frames)
        if index == 1:                  # before the last shard: no sheet, and --assemble refuses
            assert "contact sheet and animation skipped" in result.stdout
            early = run_script(RENDER, blends["tiny"], "--frames", "1-10", "--assemble", "-o", out)
            _assert_clean_error(early, "--assemble: 6 of 10 frames are not in")
    assert sorted(seen) == list(range(1, 11)) and len(seen) == len(set(seen))
    assert sorted(p.name for p in out.glob("frame_*.png")) == [f"frame_{f:04d}.png" for f in range(1, 11)]
    assert not list(out.glob(".*partial"))

    # The camera does not depend on the shard: a single-frame job gives the same pixels.
    alone = tmp_path / "alone"
    result = run_script(RENDER, blends["tiny"], "--skinner", "modifier", "--method", "lbs",
                        "--frames", "5", "-o", alone, *TINY)
    assert result.returncode == 0, result.stderr
    assert np.array_equal(_pixels(alone / "frame_0005.png"), _pixels(out / "frame_0005.png"))

    # After all shards: --assemble makes the sheet and the GIF from the frames on disk.
    result = run_script(RENDER, blends["tiny"], "--frames", "1-10", "--assemble", "-o", out, *TINY)
    assert result.returncode == 0, result.stderr
    assert (out / "contact_sheet.png").is_file() and (out / "animation.gif").is_file()


def test_compare_renders_both_sides_with_volumes(blends, tmp_path):
    result = run_script(RENDER, blends["tiny"], "--skinner", "modifier", "--method", "compare",
                        "--frames", "1,12", "-o", tmp_path, "--resolution", "64x48")
    assert result.returncode == 0, result.stderr
    last = result.stdout.strip().splitlines()
    volumes = re.findall(r"scene frame 12\).*lbs vol ([\d.]+)\s+dqs vol ([\d.]+)", result.stdout)
    lbs, dqs = map(float, volumes[0])
    assert lbs < 0.8 < dqs, last                     # the candy wrapper pinches under LBS only
    for name in ("frame_0001.png", "frame_0012.png", "contact_sheet.png", "animation.gif"):
        assert (tmp_path / name).is_file()
    assert _pixels(tmp_path / "frame_0012.png").shape == (48, 64, 3)


def test_cycles_renders_repeatably_with_a_fixed_seed(blends, tmp_path):
    images = []
    for run in ("a", "b"):
        result = run_script(RENDER, blends["tiny"], "--skinner", "modifier", "--method", "dqs",
                            "--engine", "cycles", "--samples", "2", "--frames", "6", "-o",
                            tmp_path / run, "--no-animation", "--no-sheet", *TINY)
        assert result.returncode == 0, result.stderr
        images.append(_pixels(tmp_path / run / "frame_0006.png"))
    assert np.array_equal(images[0], images[1])
    assert images[0].std() > 1.0                       # not a blank frame


# --- errors ---------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["missing", "not_blend", "outside", "no_skin", "shard", "frames", "huge",
                                  "objects", "methods", "assemble"])
def test_errors_are_one_clear_line(blends, tmp_path, case):
    args, needle = {
        "missing": ((tmp_path / "nope.blend",), "no such file"),
        "not_blend": ((REPO / "pyproject.toml",), "cannot be opened as a .blend"),
        "outside": ((blends["tiny"], "--frames", "10-14"), "outside the scene's frame range 1-12"),
        "no_skin": ((blends["cube"],), "no mesh with an Armature modifier"),
        "shard": ((blends["tiny"], "--shard", "0/3"), "--shard"),
        "frames": ((blends["tiny"], "--frames", "3-x"), "--frames"),
        "huge": ((blends["tiny"], "--frames", "1-99999999999"), "--frames: 99999999999 is out of range"),
        "objects": ((blends["tiny"], "--objects", "Nope"), "Nope"),
        "methods": ((blends["tiny"], "--method", "compare", "--methods", "lbs"), "--methods"),
        "assemble": ((blends["tiny"], "--assemble"), "--assemble: 12 of 12 frames are not in"),
    }[case]
    result = run_script(RENDER, *args, "--skinner", "modifier", "-o", tmp_path / "out", *TINY)
    _assert_clean_error(result, needle)
    assert result.returncode == 2
    assert not (tmp_path / "out").exists()  # a refused run makes no output folder


@pytest.mark.parametrize("option, value, needle", [
    ("--fps", "0", "--fps: 0 is out of range; allowed: 0.1..1000"),          # was a ZeroDivisionError
    ("--fps", "nan", "--fps: must be a finite number, got nan"),             # was a ValueError
    ("--fps", "-3", "--fps: -3 is out of range"),                            # was accepted
    ("--samples", "-5", "--samples: -5 is out of range; allowed: 1..65536"),  # was accepted
    ("--seed", "-1", "--seed: -1 is out of range"),
    ("--resolution", "0x0", "--resolution: '0x0'"),                          # regress.py's bounds too
])
def test_numeric_options_are_validated_in_one_line(blends, tmp_path, option, value, needle):
    result = run_script(RENDER, blends["tiny"], "--frames", "1", "-o", tmp_path / "out", *TINY, option, value)
    _assert_clean_error(result, needle)
    assert result.returncode == 2
    assert not (tmp_path / "out").exists()


@pytest.fixture
def full_disk(tmp_path):
    """A 48 KiB tmpfs: room for about one 320x240 frame. Needs root and mount rights."""
    unmount = tiny_tmpfs(tmp_path / "full", "48k")
    try:
        yield tmp_path / "full"
    finally:
        unmount()


@pytest.fixture
def full_tmpdir(tmp_path):
    """A 24 KiB tmpfs, to be the scripts' TMPDIR: less than one 320x240 frame (about 60 KB)."""
    unmount = tiny_tmpfs(tmp_path / "tmpdir", "24k")
    try:
        yield tmp_path / "tmpdir"
    finally:
        unmount()


def _assert_only_whole_frames(folder):
    assert not [p for p in os.listdir(folder) if p.endswith(".partial")]
    for name in sorted(os.listdir(folder)):
        if name.startswith("frame_"):
            assert _pixels(os.path.join(folder, name)).shape == (240, 320, 3)   # decodes whole


def test_full_disk_on_a_real_tiny_filesystem(blends, full_disk):
    result = run_script(RENDER, blends["tiny"], "--skinner", "modifier", "--method", "lbs",
                        "--frames", "1-12", "-o", full_disk)
    _assert_clean_error(result, "no space left")
    assert result.returncode == 1
    _assert_only_whole_frames(full_disk)
    assert len(os.listdir(full_disk)) < 12


def test_a_full_temporary_folder_never_publishes_a_cut_off_or_stale_frame(blends, tmp_path,
                                                                           full_tmpdir):
    # Blender writes a cut-off PNG on a full filesystem without raising; the script used to
    # render into TMPDIR and copy whatever it found (even the previous frame) to frame_N.png.
    args = (blends["tiny"], "--skinner", "modifier", "--method", "lbs", "--frames", "1,6,12",
            "--resolution", "320x240")
    plain = run_script(RENDER, *args, "-o", tmp_path / "plain")
    assert plain.returncode == 0, plain.stderr
    squeezed = run_script(RENDER, *args, "-o", tmp_path / "out", env={"TMPDIR": str(full_tmpdir)})
    # Frames are rendered on the output's filesystem, so a full TMPDIR does not matter.
    assert squeezed.returncode == 0, squeezed.stderr
    out = tmp_path / "out"
    names = sorted(p.name for p in out.glob("frame_*.png"))
    assert names == ["frame_0001.png", "frame_0006.png", "frame_0012.png"], names
    _assert_only_whole_frames(out)
    frames = [_pixels(out / name) for name in names]
    for name, pixels in zip(names, frames):              # each frame is its own, not a stale one
        assert np.array_equal(pixels, _pixels(tmp_path / "plain" / name)), name
    assert all(not np.array_equal(a, b) for a, b in zip(frames, frames[1:]))


_SIMULATED_ENOSPC = r'''
import errno, importlib.util, os, sys
spec = importlib.util.spec_from_file_location("render_script", sys.argv[1])
script = importlib.util.module_from_spec(spec); spec.loader.exec_module(script)
real_fsync, calls = os.fsync, []
def fsync(fd):                      # the second frame's bytes are written, then the disk is "full"
    calls.append(fd)
    if len(calls) == 2:
        raise OSError(errno.ENOSPC, "No space left on device")
    real_fsync(fd)
os.fsync = fsync
import _exit                        # scripts/_exit.py (on sys.path now): bpy 4.5.18 deadlocks in its
_exit.exit(script.main(sys.argv[2:]))  # exit code after render.py's work, a plain sys.exit never ends
'''


def test_full_disk_simulated_keeps_no_partial_frame(blends, tmp_path):
    out = tmp_path / "out"
    result = subprocess.run([PYTHON, "-c", _SIMULATED_ENOSPC, str(RENDER), str(blends["tiny"]),
                             "--skinner", "modifier", "--method", "lbs", "--frames", "1-4",
                             "-o", str(out), "--resolution", "320x240"],
                            capture_output=True, text=True, timeout=300, cwd=REPO)
    _assert_clean_error(result, "no space left")
    assert result.returncode == 1
    assert sorted(os.listdir(out)) == ["frame_0001.png"]
    _assert_only_whole_frames(out)


_BLENDER_CANNOT_WRITE = r'''
import importlib.util, sys
spec = importlib.util.spec_from_file_location("render_script", sys.argv[1])
script = importlib.util.module_from_spec(spec); spec.loader.exec_module(script)
import bpy
from batch import frames as bf

class Render:                       # bpy.ops.render.render as it fails when it cannot write
    def render(self, **kwargs):
        raise RuntimeError("Error: Cannot write image: simulated\n")

class Ops:
    render = Render()

class Bpy:
    ops = Ops()
    def __getattr__(self, name):
        return getattr(bpy, name)

bf.bpy = Bpy()
import _exit                        # scripts/_exit.py (on sys.path now): bpy 4.5.18 deadlocks in its
_exit.exit(script.main(sys.argv[2:]))  # exit code after render.py's work, a plain sys.exit never ends
'''


def test_blender_failing_to_write_is_one_line_and_leaves_no_file(blends, tmp_path):
    out = tmp_path / "out"
    result = subprocess.run([PYTHON, "-c", _BLENDER_CANNOT_WRITE, str(RENDER), str(blends["tiny"]),
                             "--skinner", "modifier", "--method", "lbs", "--frames", "1-2",
                             "-o", str(out), *TINY],
                            capture_output=True, text=True, timeout=300, cwd=REPO)
    _assert_clean_error(result, "Blender could not write", "Cannot write image: simulated")
    assert result.returncode == 1
    assert [p for p in os.listdir(out) if "frame" in p] == []  # no frame, no partial file


# --- retry and cancel (a render farm does both) --------------------------------------------

def _default_sigint():
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(*args):
    """Start render.py as its own process (unbuffered, so progress lines arrive as they are printed), with
    Ctrl+C's SIGINT not ignored (a suite started in a shell's background, as CI may be, ignores it)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "DQSKIN_TEST_UPDATE": ""}
    return subprocess.Popen([PYTHON, str(RENDER), *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO, preexec_fn=_default_sigint)


def _terminate_after(process, pattern, delay=0.0, signum=None):
    """Send SIGTERM (or ``signum``) once a stdout line matches ``pattern`` (plus ``delay`` s); returns
    ``(stdout, stderr, seconds from the signal to exit)``."""
    import signal
    import time

    lines = []
    for line in process.stdout:
        lines.append(line)
        if re.search(pattern, line):
            break
    else:
        raise AssertionError("".join(lines) + process.stderr.read())
    time.sleep(delay)
    sent = time.monotonic()
    process.send_signal(signal.SIGTERM if signum is None else signum)
    rest, stderr = process.communicate(timeout=60)
    return "".join(lines) + rest, stderr, time.monotonic() - sent


def test_a_sigterm_that_lands_inside_a_blender_handler_is_raised_at_the_next_check(bpy):
    """A SIGTERM that arrives while one of Blender's handlers runs is not raised there (Blender would
    swallow it); the loop's next ``cancel.check()`` raises it, not the watchdog's grace (CI saw a
    farm task render all its frames after a cancel whose re-sent signals kept landing in handlers)."""
    import signal
    import time

    _load_render_script()                       # puts scripts/ on sys.path
    from batch import cancel

    def handler(scene, depsgraph=None):
        os.kill(os.getpid(), signal.SIGTERM)   # handled at the next bytecode: inside this handler
        time.sleep(0.01)

    bpy.app.handlers.frame_change_post.append(handler)
    try:
        with pytest.raises(cancel.Cancelled):
            with cancel.OnCancel(grace=30):
                bpy.context.scene.frame_set(2)  # returns with the signal deferred (well before a re-send)
                cancel.check()
                pytest.fail("cancel.check() did not raise the deferred SIGTERM")
    finally:
        bpy.app.handlers.frame_change_post.remove(handler)
    cancel.check()                              # outside a guard: nothing to raise


def test_sigterm_between_frames_then_skip_existing_renders_only_the_missing(blends, tmp_path):
    out = tmp_path / "job"
    args = (blends["tiny"], "--skinner", "modifier", "--method", "lbs", "--frames", "1-12", "-o", out,
            "--resolution", "160x120")
    process = _start(*args)
    stdout, stderr, seconds = _terminate_after(process, r"frame 3/12 ")
    assert process.returncode == 143 and seconds < 10.0, (process.returncode, seconds, stderr)
    lines = _own_lines(stderr)                  # Blender's EGL warnings aside
    assert len(lines) == 1 and lines[0].startswith("render.py: cancelled (SIGTERM)"), stderr
    assert "Traceback" not in stderr
    kept = sorted(p.name for p in out.glob("frame_*.png"))
    assert 3 <= len(kept) < 12, (kept, stdout)
    assert kept == [f"frame_{f:04d}.png" for f in range(1, len(kept) + 1)]
    _assert_no_partial(out, (120, 160, 3))
    assert not (out / "contact_sheet.png").exists()

    # A retry: complete frames are kept (same file, same mtime), a cut-off one is rendered again.
    cut = out / kept[-1]
    cut.write_bytes(cut.read_bytes()[:200])
    before = {name: (out / name).stat().st_mtime_ns for name in kept[:-1]}
    result = run_script(RENDER, *args, "--skip-existing")
    assert result.returncode == 0, result.stderr
    missing = list(range(len(kept), 13))
    assert _rendered_frames(result.stdout) == missing, result.stdout
    assert f"{len(kept) - 1} of 12 frames already complete, kept; {len(missing)} to render" in result.stdout
    assert {name: (out / name).stat().st_mtime_ns for name in kept[:-1]} == before
    _assert_no_partial(out, (120, 160, 3))
    assert len(list(out.glob("frame_*.png"))) == 12
    assert (out / "contact_sheet.png").is_file() and (out / "animation.gif").is_file()
    # Frames are the same pixels as a run that was never interrupted.
    alone = tmp_path / "alone"
    result = run_script(RENDER, *args[:-4], "-o", alone, "--resolution", "160x120", "--no-sheet", "--no-animation")
    assert result.returncode == 0, result.stderr
    for frame in (1, len(kept), 12):
        name = f"frame_{frame:04d}.png"
        assert np.array_equal(_pixels(out / name), _pixels(alone / name)), name
    # Everything there: nothing rendered, the scene is not even set up.
    again = run_script(RENDER, *args, "--skip-existing", "--no-animation")
    assert again.returncode == 0 and _rendered_frames(again.stdout) == [], again.stdout
    assert "12 of 12 frames already complete" in again.stdout


def test_sigterm_during_a_long_frame_stops_within_seconds(blends, tmp_path):
    # One Cycles frame of many samples takes far longer than the grace: the process must not
    # wait for it. Killed 1 s into the frame, it is gone about 2 s later, leaving nothing.
    out = tmp_path / "job"
    process = _start(blends["tiny"], "--skinner", "modifier", "--method", "dqs", "--engine", "cycles",
                     "--samples", "65536", "--frames", "6", "-o", out, "--resolution", "320x240",
                     "--no-sheet", "--no-animation")
    stdout, stderr, seconds = _terminate_after(process, r"1 frames, method dqs", delay=1.0)
    assert process.returncode == 143, stdout + stderr
    assert seconds < 6.0, seconds
    lines = _own_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith("render.py: cancelled (SIGTERM): 0 frames finished"), stderr
    assert "Traceback" not in stderr
    assert list(out.iterdir()) == [], list(out.iterdir())        # no frame, no .partial


def test_sigterm_between_short_cycles_frames_is_one_line_not_a_traceback(blends, tmp_path):
    """Cycles renders each frame inside its engine's Python callback, where Blender catches and prints an
    exception: a SIGTERM raised there printed a traceback, and the run went on (a probe). It is raised at
    the next check instead: one line, 143, no partial frame, not every frame rendered."""
    out = tmp_path / "job"
    process = _start("candy_wrapper", "--method", "compare", "--engine", "cycles", "--samples", "4",
                     "--frames", "1-37", "-o", out, "--resolution", "320x240", "--no-sheet", "--no-animation")
    stdout, stderr, _seconds = _terminate_after(process, r"\(scene frame 3\)", delay=0.2)  # (inside Cycles)
    assert process.returncode == 143, stdout + stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    lines = _own_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith("render.py: cancelled (SIGTERM)"), stderr
    frames = sorted(p.name for p in out.iterdir())
    assert not [p for p in frames if "partial" in p or p.startswith(".")], frames
    assert 3 <= len(frames) < 37, frames


def test_ctrl_c_stops_a_render_as_sigterm_does_with_status_130(blends, tmp_path):
    """Ctrl+C (SIGINT) stopped nothing: Python's KeyboardInterrupt landed in dqskin's frame handler, where
    Blender printed its traceback and went on, so every frame was rendered and the status was 0 (a probe).
    It now stops as SIGTERM does: one line, 130, no partial frame, the finished frames kept."""
    import signal

    out = tmp_path / "job"
    process = _start(blends["tiny"], "--method", "dqs", "--frames", "1-12", "-o", out, "--resolution", "160x120",
                     "--no-animation")
    stdout, stderr, seconds = _terminate_after(process, r"frame 3/12 ", signum=signal.SIGINT)
    assert process.returncode == 130 and seconds < 10.0, (process.returncode, seconds, stdout + stderr)
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    lines = _own_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith("render.py: cancelled (SIGINT)"), stderr
    kept = sorted(p.name for p in out.glob("frame_*.png"))
    assert 3 <= len(kept) < 12, (kept, stdout)
    _assert_no_partial(out, (120, 160, 3))
    assert not (out / "contact_sheet.png").exists()


def test_a_guard_leaves_an_ignored_ctrl_c_ignored(bpy):
    """A job started with SIGINT ignored (a shell's background job) keeps ignoring it inside the guard, and
    every handler is as it was after it."""
    import signal

    _load_render_script()                       # puts scripts/ on sys.path
    from batch import cancel

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        term = signal.getsignal(signal.SIGTERM)
        with cancel.OnCancel(grace=30):
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is not term
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is term
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with cancel.OnCancel(grace=30):
            assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_non_finite_vertex_is_named_when_blenders_modifier_renders_it(bpy, blends, tmp_path, value):
    """With Blender's own modifier (``--skinner modifier``) a NaN or infinite vertex reached the camera's
    framing, and numpy's "Eigenvalues did not converge" was all the user saw (a probe). The framing
    names the mesh, the vertex and the frame, in one line, status 2, and nothing is written."""
    bpy.ops.wm.open_mainfile(filepath=str(blends["tiny"]))
    mesh = next(o for o in bpy.data.objects if o.type == "MESH")
    name = mesh.name
    mesh.data.vertices[3].co = (value, 0.0, 0.0)
    path = tmp_path / "bad.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    out = tmp_path / "job"
    result = run_script(RENDER, path, "--skinner", "modifier", "--method", "lbs", "--frames", "1", "-o", out,
                        "--resolution", "64x48", "--no-sheet", "--no-animation")
    _assert_clean_error(result, f"{name}: its vertex 3 is at (", "at frame 1", "not a finite position")
    assert result.returncode == 2 and "Eigenvalues" not in result.stderr, result.stderr
    assert not out.exists() or not list(out.iterdir())
    # Under a Mirror the evaluated index may be no Edit Mode vertex: the message says whose index it is.
    bpy.ops.wm.open_mainfile(filepath=str(path))
    mesh = bpy.data.objects[name]
    mesh.modifiers.new("Mirror", "MIRROR")
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    result = run_script(RENDER, path, "--skinner", "modifier", "--method", "lbs", "--frames", "1", "-o", out,
                        "--resolution", "64x48", "--no-sheet", "--no-animation")
    _assert_clean_error(result, "of what its modifiers make (", f"from its {len(mesh.data.vertices)})")


def test_a_guard_takes_over_a_handler_python_did_not_install(bpy, monkeypatch):
    """Under the Blender binary (``blender -b --python``) SIGINT has Blender's own C handler, which Python
    reports as None: restoring None raised TypeError at the guard's end, so every run ended in a traceback,
    status 1 (a review). The guard still handles Ctrl+C there, and leaves the default action behind."""
    import signal

    _load_render_script()                       # puts scripts/ on sys.path
    from batch import cancel

    real = signal.getsignal
    monkeypatch.setattr(signal, "getsignal", lambda signum: None if signum == signal.SIGINT else real(signum))
    before = real(signal.SIGINT)
    try:
        with cancel.OnCancel(grace=30):
            assert real(signal.SIGINT) not in (before, signal.SIG_DFL, None)  # the guard's own
        assert real(signal.SIGINT) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGINT, before)


def test_a_file_saved_by_a_newer_blender_renders_with_a_warning(bpy, blends, tmp_path):
    """Blender's own "File written by newer Blender binary, expect loss of data!" is among the output
    render.py hides: it says so itself, in one line, and renders (a probe saw nothing, even with --verbose)."""
    bpy.ops.wm.open_mainfile(filepath=str(blends["tiny"]))
    plain = tmp_path / "plain.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(plain), compress=False, copy=True)
    data = plain.read_bytes()
    found = re.search(rb"v(\d)(\d\d\d?)", data[:24])  # "BLENDER-v405" (4.x) or "BLENDER17-01v0500" (5.0)
    newer = data[:found.start()] + b"v" + b"9" * (found.end() - found.start() - 1) + data[found.end():]
    (tmp_path / "newer.blend").write_bytes(newer)
    result = run_script(RENDER, tmp_path / "newer.blend", "--skinner", "modifier", "--method", "lbs",
                        "--frames", "1", "--resolution", "32x24", "--no-sheet", "--no-animation", "-o", tmp_path / "o")
    assert result.returncode == 0, result.stderr
    lines = _own_lines(result.stderr)
    assert len(lines) == 1 and "newer.blend was saved by Blender 9" in lines[0] and "warning" in lines[0], lines
    assert (tmp_path / "o" / "frame_0001.png").is_file()


def test_assemble_names_a_broken_frame_and_refuses_frames_of_two_sizes(blends, tmp_path):
    """--assemble over a cut-off frame said "cannot write output: image file is truncated" (a read, and
    no file named), and over frames of two resolutions a raw numpy broadcast error (a probe)."""
    base = ("--skinner", "modifier", "--method", "lbs", "--no-sheet", "--no-animation")
    out = tmp_path / "a"
    made = run_script(RENDER, blends["tiny"], *base, "--frames", "1-2", "--resolution", "32x24", "-o", out)
    assert made.returncode == 0, made.stderr
    cut = out / "frame_0002.png"
    cut.write_bytes(cut.read_bytes()[:120])
    result = run_script(RENDER, blends["tiny"], "--frames", "1-2", "--resolution", "32x24", "--assemble", "-o", out)
    lines = _own_lines(result.stderr)
    assert result.returncode == 2 and len(lines) == 1 and "frame_0002.png" in lines[0], result.stderr
    assert "cannot be read" in lines[0] and "Traceback" not in result.stderr
    mixed = tmp_path / "m"
    for frames, size in (("1", "32x24"), ("2", "48x36")):
        made = run_script(RENDER, blends["tiny"], *base, "--frames", frames, "--resolution", size, "-o", mixed)
        assert made.returncode == 0, made.stderr
    result = run_script(RENDER, blends["tiny"], "--frames", "1-2", "--resolution", "48x36", "--assemble", "-o", mixed)
    lines = _own_lines(result.stderr)
    assert result.returncode == 2 and len(lines) == 1 and "not all one size (32x24 and 48x36" in lines[0], result.stderr
    assert not (mixed / "contact_sheet.png").exists()


def test_frames_record_their_settings_so_skip_existing_and_assemble_never_mix_methods(blends, tmp_path):
    """An --output reused across methods: --skip-existing kept the other method's frames as complete, and
    --assemble made one sheet of both, without a word. Each frame now records its settings (the PNG's
    metadata note); a frame of other settings is rendered again, and a mix is refused, naming the frames."""
    _load_render_script()                       # puts scripts/ (the batch package) on sys.path
    from batch import frames as bf

    out = tmp_path / "shot"
    base = (blends["tiny"], "--skinner", "modifier", "--frames", "1-3", "--resolution", "32x24", "-o", out)
    made = run_script(RENDER, *base, "--method", "lbs", "--no-sheet", "--no-animation")
    assert made.returncode == 0, made.stderr
    recorded = bf.note_settings(bf.png_note(out / "frame_0001.png"))
    assert recorded == {"source": "tiny", "file": bf.file_digest(blends["tiny"]), "method": "lbs",
                        "skinner": "modifier", "engine": "workbench", "camera": "auto"}, recorded

    again = run_script(RENDER, *base, "--method", "dqs", "--skip-existing", "--no-sheet", "--no-animation")
    assert again.returncode == 0, again.stderr
    assert _rendered_frames(again.stdout) == [1, 2, 3], again.stdout
    assert ("0 of 3 frames already complete, kept; 3 to render (3 of them there but rendered with other "
            "settings: method lbs; this run: method dqs)") in again.stdout
    assert {bf.note_settings(bf.png_note(p))["method"] for p in out.glob("frame_*.png")} == {"dqs"}

    one = run_script(RENDER, *base[:3], "--frames", "2", *base[5:], "--method", "lbs", "--no-sheet", "--no-animation")
    assert one.returncode == 0, one.stderr
    mixed = run_script(RENDER, *base, "--method", "dqs", "--assemble")
    lines = _own_lines(mixed.stderr)
    assert mixed.returncode == 2 and len(lines) == 1, mixed.stderr
    assert "not all rendered alike (frames 1, 3 method dqs; frame 2 method lbs)" in lines[0], lines
    assert not (out / "contact_sheet.png").exists()

    # A frame with no record (written by another program) is rendered again too; then the sheet is made.
    third = out / "frame_0003.png"
    png_with_note(third, third, None)
    fixed = run_script(RENDER, *base, "--method", "dqs", "--skip-existing", "--no-animation")
    assert fixed.returncode == 0, fixed.stderr
    assert _rendered_frames(fixed.stdout) == [2, 3], fixed.stdout
    assert "no record of its settings" in fixed.stdout and "method lbs" in fixed.stdout, fixed.stdout
    assert (out / "contact_sheet.png").is_file()


def test_a_long_note_fits_what_blender_writes_and_a_retry_keeps_its_frames(blends, tmp_path):
    """Blender writes at most 511 bytes of the note into a PNG: a note of a long non-ASCII file name
    (JSON escapes each such character to 6 bytes) came back cut, and --skip-existing rendered every frame
    again on every retry (a review)."""
    _load_render_script()
    from batch import frames as bf

    for settings in ({"source": "Ж" * 96, "method": "dqs"}, {"objects": ",".join(["arm"] * 400), "method": "lbs"}):
        note = bf.settings_note(settings)
        assert len(note.encode("latin-1")) <= 500 and bf.note_settings(note)["method"] == settings["method"]
    assert bf.settings_note({"source": "Ж" * 96}) != bf.settings_note({"source": "Ж" * 95})
    shot = tmp_path / ("Сцена_" * 16 + ".blend")
    shutil.copy(blends["tiny"], shot)
    args = (shot, "--skinner", "modifier", "--method", "lbs", "--frames", "1", *TINY, "-o", tmp_path / "out",
            "--no-sheet", "--no-animation", "--skip-existing")
    first = run_script(RENDER, *args)
    assert first.returncode == 0 and _rendered_frames(first.stdout) == [1], first.stdout + first.stderr
    again = run_script(RENDER, *args)
    assert again.returncode == 0 and _rendered_frames(again.stdout) == [], again.stdout
    assert "1 of 1 frames already complete, kept" in again.stdout
    # A frame of an older dqskin (no note) beside one of this run's: the text names this run's settings.
    texts = bf.describe_notes([None, bf.png_note(tmp_path / "out" / "frame_0001.png")])
    assert texts == ["no record of its settings", "method lbs, skinner modifier, engine workbench"], texts


def test_the_note_tells_files_of_one_name_apart_and_a_default_spelt_out_from_nothing(blends, tmp_path):
    """A probe's findings on the frame note: it held the file's name only, so another shot.blend (or the
    same one edited) kept the old file's frames; and a default spelt out (--camera auto for compare,
    --methods lbs,dqs,cor) read as other settings. The note records the file's digest and the resolved
    settings."""
    first, second = tmp_path / "a" / "shot.blend", tmp_path / "b" / "shot.blend"
    first.parent.mkdir()
    second.parent.mkdir()
    shutil.copy(blends["tiny"], first)
    build_blend(second, moved=0.3)  # (the tiny rig with a vertex moved)
    common = ("--skinner", "modifier", "--method", "lbs", "--frames", "1", *TINY, "-o", tmp_path / "out",
              "--no-sheet", "--no-animation", "--skip-existing")
    made = run_script(RENDER, first, *common)
    assert made.returncode == 0 and _rendered_frames(made.stdout) == [1], made.stderr
    other = run_script(RENDER, second, *common)
    assert other.returncode == 0 and _rendered_frames(other.stdout) == [1], other.stdout
    assert "file " in other.stdout, other.stdout  # (what differs: the file)
    copied = tmp_path / "c" / "shot.blend"  # the same file at another path (a farm's path mapping): kept
    copied.parent.mkdir()
    shutil.copy(second, copied)
    kept = run_script(RENDER, copied, *common)
    assert kept.returncode == 0 and _rendered_frames(kept.stdout) == [], kept.stdout

    look = ("--skinner", "modifier", "--method", "compare", "--frames", "1", *TINY, "-o", tmp_path / "cmp",
            "--no-sheet", "--no-animation", "--skip-existing")
    made = run_script(RENDER, blends["tiny"], *look)
    assert made.returncode == 0 and _rendered_frames(made.stdout) == [1], made.stderr
    for spelt in (("--camera", "auto"), ("--methods", "dqs,lbs")):
        again = run_script(RENDER, blends["tiny"], *look, *spelt)
        assert again.returncode == 0 and _rendered_frames(again.stdout) == [], (spelt, again.stdout)


def _own_lines(stderr):
    """The script's own lines on stderr (a headless Blender adds EGL warnings of its own)."""
    return [line for line in stderr.splitlines() if line.startswith("render.py")]


def _assert_no_partial(folder, shape):
    assert not [p for p in os.listdir(folder) if p.endswith(".partial") or p.startswith(".")]
    for path in pathlib.Path(folder).glob("frame_*.png"):
        assert _pixels(path).shape == shape, path               # every kept frame decodes whole


# --- sample rigs and dqskin's engine --------------------------------------------------------

@pytest.mark.skipif(not bridge_available(), reason="dqskin.blender.preview not available yet")
@pytest.mark.parametrize("method", ["lbs", "dqs", "cor", "compare"])
def test_sample_rig_with_dqskin_engine(tmp_path, method):
    result = run_script(RENDER, "candy_wrapper", "--method", method, "--frames", "1,37",
                        "-o", tmp_path, "--resolution", "64x48")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "frame_0037.png").is_file() and (tmp_path / "animation.gif").is_file()
    if method == "compare":                                  # all three by default, with their volumes
        assert re.search(r"scene frame 37\).*lbs vol [\d.]+\s+dqs vol [\d.]+\s+cor vol [\d.]+", result.stdout)


@pytest.mark.skipif(not bridge_available(), reason="dqskin.blender.preview not available yet")
@pytest.mark.parametrize("skinner", ["dqskin", "modifier"])
def test_the_cameras_sweep_of_a_comparison_poses_the_copies_without_measuring(bpy, monkeypatch, skinner):
    """The auto camera poses the scene at up to 32 frames to see where the meshes go; for a comparison
    each pose measured every copy (a Rigify character's bulge: 46 s of a 48 s one-frame render). Now
    the sweep only re-skins the copies: no measure, and it still sees the elbow's copies bend."""
    _load_render_script()
    from batch import camera
    from batch import scene as setup
    from dqskin.blender import measuring, sample_rigs

    sample_rigs.build("elbow")
    scene = bpy.context.scene
    meshes = setup.skinned_meshes(scene)
    stage = setup.prepare(scene, meshes, "compare", skinner)
    methods = {"dqskin": {"lbs", "dqs", "cor"}, "modifier": {"lbs", "dqs"}}[skinner]
    measured = []
    real = measuring.measure
    monkeypatch.setattr(measuring, "measure", lambda *a, **k: measured.append(1) or real(*a, **k))
    sweep = camera.swept_points(scene, stage.objects, [1, 28], set_frame=stage.pose)
    assert measured == []
    copies = [o for objs in stage.measured.values() for o in objs]
    assert len(sweep) >= len(copies)
    for track in sweep[:len(copies)]:                       # each copy bends: its two poses differ
        assert np.abs(track[1] - track[0]).max() > 0.3
    labels = [o for o in stage.objects if o.type == 'FONT']
    stage.pose(28)
    placed = [tuple(o.location) for o in labels]
    stage.set_frame(28)                                      # a rendered frame still measures each method
    assert len(measured) == len(methods) and set(stage.volumes) == methods
    assert [tuple(o.location) for o in labels] == pytest.approx(placed)  # the sweep saw them where they go


@pytest.mark.skipif(not bridge_available(), reason="dqskin.blender.preview not available yet")
def test_compare_takes_the_methods_and_cor_differs_from_dqs_on_the_elbow(tmp_path):
    """--methods lbs,cor shows those two; the elbow at 120 degrees: CoR's frame differs from DQS's
    (it bulges less), CoR alone renders, and CoR keeps more volume than LBS."""
    out = {}
    for method, extra in (("compare", ("--methods", "lbs,cor")), ("cor", ()), ("dqs", ())):
        folder = tmp_path / method
        result = run_script(RENDER, "elbow", "--method", method, *extra, "--frames", "25", "-o", folder,
                            "--resolution", "64x48", "--camera", "auto")
        assert result.returncode == 0, result.stderr
        out[method] = (result.stdout, _pixels(folder / "frame_0025.png"))
    line = next(x for x in out["compare"][0].splitlines() if "(scene frame 25)" in x)
    volumes = dict(re.findall(r"(\w+) vol ([\d.]+)", line))
    assert set(volumes) == {"lbs", "cor"} and float(volumes["lbs"]) < float(volumes["cor"]) - 0.05
    assert np.abs(out["cor"][1].astype(float) - out["dqs"][1].astype(float)).max() > 0.1


@pytest.mark.parametrize("args, needles", [
    (("--method", "compare", "--methods", "lbs,xyz"), ("--methods", "lbs,dqs,cor")),
    (("--method", "compare", "--methods", "lbs"), ("--methods", "two or three")),
    (("--method", "dqs", "--methods", "lbs,dqs"), ("--methods", "only for --method compare")),
    (("--method", "cor", "--skinner", "modifier"), ("cor", "--skinner dqskin")),
    (("--method", "compare", "--methods", "lbs,cor", "--skinner", "modifier"), ("cor", "--skinner dqskin")),
    (("--method", "compare", "--methods", "lbs,dqs,cor,lbs"), ("each once",)),
    (("--method", "corr"), ("invalid choice: 'corr'", "--help")),  # argparse's own: one line, no usage block
])
def test_cor_and_methods_errors_are_one_line(blends, tmp_path, args, needles):
    result = run_script(RENDER, blends["tiny"], *args, "--frames", "1", "-o", tmp_path, *TINY)
    _assert_clean_error(result, *needles)
    assert [line for line in result.stderr.splitlines() if line.strip()][-1].startswith("render.py: error:")
    assert "usage:" not in result.stderr, result.stderr


@pytest.mark.skipif(not bridge_available(), reason="dqskin.blender.preview not available yet")
def test_blend_method_needs_and_uses_a_blend_group(blends, tmp_path):
    result = run_script(RENDER, blends["tiny"], "--method", "blend", "--frames", "12", "-o", tmp_path,
                        *TINY)
    _assert_clean_error(result, "TinyMesh", "vertex group")
    result = run_script(RENDER, blends["tiny"], "--method", "blend", "--blend-group", "b2",
                        "--frames", "12", "-o", tmp_path, *TINY)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "frame_0012.png").is_file()


@pytest.mark.skipif(not bridge_available(), reason="dqskin.blender.preview not available yet")
def test_blend_method_takes_the_blend_group_saved_with_the_file(blends, tmp_path):
    """The Blend Group a user chose in the add-on and saved is the group render.py blends by (it runs
    without the add-on registered): the same pixels as naming it with --blend-group. It used to
    refuse the file with "choose the Blend Group"."""
    grouped = save_with_blend_group(blends["tiny"], tmp_path / "grouped.blend")
    saved = run_script(RENDER, grouped, "--method", "blend", "--frames", "12", "-o", tmp_path / "saved", *TINY)
    assert saved.returncode == 0, saved.stderr
    named = run_script(RENDER, blends["tiny"], "--method", "blend", "--blend-group", "b2", "--frames", "12",
                       "-o", tmp_path / "named", *TINY)
    assert named.returncode == 0, named.stderr
    np.testing.assert_array_equal(_pixels(tmp_path / "saved" / "frame_0012.png"),
                                  _pixels(tmp_path / "named" / "frame_0012.png"))


def test_a_file_with_cor_in_its_modifier_stack_renders_as_the_file_without_it(blends, tmp_path):
    """Apply to Stack (CoR) turns the Armature modifier off, the deformer standing in for it: render.py
    (and the farm and regress, which find the meshes the same way) said "no mesh with an Armature
    modifier; nothing to skin". Now the mesh is rendered by dqskin's engine from the same bind, pixel for
    pixel as without the stack; Blender's modifier alone (--skinner modifier) is refused with the reason."""
    stacked = save_with_stack(blends["tiny"], tmp_path / "stacked.blend", "cor")
    for method in ("cor", "dqs"):
        runs = {name: run_script(RENDER, path, "--method", method, "--frames", "12",
                                 "-o", tmp_path / f"{name}_{method}", "--no-sheet", "--no-animation", *TINY)
                for name, path in (("stacked", stacked), ("plain", blends["tiny"]))}
        for run in runs.values():
            assert run.returncode == 0, run.stderr
        said = "the modifier stacks (Apply to Stack) hold TinyMesh cor; rendering dqs as asked"
        assert (said in runs["stacked"].stdout + runs["stacked"].stderr) == (method == "dqs")
        assert "modifier stacks" not in runs["plain"].stdout + runs["plain"].stderr
        np.testing.assert_array_equal(_pixels(tmp_path / f"stacked_{method}" / "frame_0012.png"),
                                      _pixels(tmp_path / f"plain_{method}" / "frame_0012.png"))
    refused = run_script(RENDER, stacked, "--skinner", "modifier", "--method", "lbs", "--frames", "12",
                         "-o", tmp_path / "modifier", *TINY)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "TinyMesh: DQ Skin's Centers of Rotation is in the modifier stack" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr


def test_the_note_on_a_method_other_than_the_stacks_names_one_only_when_one_fits():
    """Two meshes whose stacks hold different methods: the note suggested the first other method, which
    renders the other mesh wrongly; it now says no one --method fits, and names one when one does."""
    _load_render_script()
    import bpy
    from batch import scene as setup
    from dqskin.blender import sample_rigs, stack

    bpy.ops.wm.read_factory_settings(use_empty=True)
    body = sample_rigs.build("candy_wrapper")["mesh"]
    hair = sample_rigs.build("elbow")["mesh"]
    stack.apply_to_stack(body, "cor")
    stack.apply_to_stack(hair, "dqs")
    meshes = [body, hair]
    note = setup.other_method_note(meshes, "dqs")
    assert f"hold {body.name} cor, {hair.name} dqs; rendering dqs as asked" in note
    assert "no one --method renders them all as the file shows" in note
    assert setup.other_method_note(meshes, "compare") is None
    stack.remove_from_stack(hair)
    assert "(--method cor renders what the file shows)" in setup.other_method_note(meshes, "lbs")
    assert setup.other_method_note(meshes, "cor") is None
    bpy.ops.wm.read_factory_settings(use_empty=True)  # (the next tests build their own scene)


# --- Debian's Blender 3.4 binary ------------------------------------------------------------

_BLENDER = shutil.which("blender")
needs_binary = pytest.mark.skipif(_BLENDER is None, reason="no 'blender' binary on PATH "
                                  "(apt-get install -y blender python3-numpy)")


def _blender(*args, timeout=300):
    return subprocess.run([_BLENDER, "-b", "--factory-startup", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO)


@needs_binary
def test_help_works_under_a_blender_binary():
    result = _blender("--python", RENDER, "--", "--help")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "--shard" in result.stdout


@pytest.mark.parametrize("route", ["bpy_module", "blender_binary"])
@pytest.mark.parametrize("script", ["render.py", "regress.py"])
def test_scripts_find_their_shared_helpers_from_any_folder(tmp_path, route, script):
    # scripts/_script_support.py is found through the script's own path, not the working
    # folder or sys.path[0] (a Blender binary puts its own folders there).
    path = REPO / "scripts" / script
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if route == "blender_binary":
        if _BLENDER is None:
            pytest.skip("no 'blender' binary on PATH")
        command = [_BLENDER, "-b", "--factory-startup", "--python", str(path), "--", "--help"]
    else:
        command = [PYTHON, str(path), "--help"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=tmp_path,
                            env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "--output" in result.stdout and "Traceback" not in result.stderr


@needs_binary
def test_errors_exit_non_zero_under_a_blender_binary(tmp_path):
    result = _blender("--python", RENDER, "--", tmp_path / "nope.blend")
    _assert_clean_error(result, "no such file")
    assert result.returncode == 2


@needs_binary
def test_tiny_render_under_a_blender_binary(blends, tmp_path):
    # The .blend is saved by Blender 5.0; an older binary reads its own test file instead.
    made = tmp_path / "tiny34.blend"
    result = _blender("--python-expr", _build_expr(made))
    assert made.is_file(), result.stdout + result.stderr
    result = _blender(made, "--python", RENDER, "--", "--skinner", "modifier", "--method",
                      "compare", "--frames", "1,12", "-o", tmp_path / "out", *TINY)
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "out" / "frame_0012.png").is_file()
    assert (tmp_path / "out" / "contact_sheet.png").is_file()


@needs_binary
def test_sample_rig_with_dqskin_engine_under_a_blender_binary(tmp_path):
    # The binary runs the system Python (3.11, numpy 1.24), usually without PIL: then the
    # animation is an MP4 made by Blender's FFMPEG output instead of a GIF.
    result = _blender("--python", RENDER, "--", "candy_wrapper", "--method", "compare",
                      "--frames", "1,37", "-o", tmp_path, "--resolution", "64x48")
    assert result.returncode == 0, result.stdout + result.stderr
    volumes = re.findall(r"lbs vol ([\d.]+)\s+dqs vol ([\d.]+)", result.stdout)
    lbs, dqs = map(float, volumes[-1])
    assert lbs < 0.8 < dqs
    assert (tmp_path / "frame_0037.png").is_file() and (tmp_path / "contact_sheet.png").is_file()
    assert (tmp_path / "animation.mp4").is_file() or (tmp_path / "animation.gif").is_file()


def _build_expr(path):
    import render_helpers

    body = render_helpers._BUILD.replace("sys.argv[-3], sys.argv[-2], float(sys.argv[-1])",
                                         f"'tiny', {str(path)!r}, 0.0")
    return body


# --- the demo's elbow (scripts/demo.py, `make demo`) ----------------------------------------------

def test_demo_elbow_table_lbs_collapses_dqs_bulges_cor_does_neither(bpy):
    demo = load_script(REPO / "scripts" / "demo.py")
    rows = {r["bend"]: r for r in demo.measure_elbow([0.0, 90.0, 120.0])}
    assert rows[0.0]["dqs_bulge"] == pytest.approx(0.0, abs=1e-5) and rows[0.0]["lbs_volume"] == pytest.approx(1.0)
    for bend in (90.0, 120.0):
        r = rows[bend]
        assert r["dqs_bulge"] > 0.1 and 0.0 < r["cor_bulge"] < 0.7 * r["dqs_bulge"]      # DQS bulges, CoR less
        assert r["lbs_shrink"] < -0.25 and r["cor_shrink"] > -0.05                       # LBS collapses
        assert r["lbs_volume"] < r["cor_volume"] < r["dqs_volume"] + 1e-3
    assert rows[90.0]["lbs_shrink"] == pytest.approx(-(1 - np.cos(np.radians(45))), abs=0.01)   # r cos(a/2)
    text = demo.format_elbow_table(list(rows.values()))
    assert "CoR bulge" in text and len(text.splitlines()) == 5


def test_demo_elbow_figure_has_a_row_per_method_and_the_numbers(tmp_path):
    demo = load_script(REPO / "scripts" / "demo.py")
    rows = [{"bend": b, **{f"{m}_{k}": 0.01 * i for i, k in enumerate(("bulge", "shrink", "volume"))
                           for m in demo.METHODS}} for b in (0.0, 90.0)]
    images = {(m, r["bend"]): np.full((240, 320, 3), 0.5) for m in demo.METHODS for r in rows}
    path = tmp_path / "elbow.png"
    demo.compose(images, rows, path, panel_rows=demo.ELBOW_ROWS, key="bend", title="t", text=demo._elbow_text,
                 legend=False)
    demo.plot_bend(rows, tmp_path / "plot.png")
    import matplotlib.image

    picture = matplotlib.image.imread(str(path))
    assert picture.shape[0] >= 3 * 240 and picture.shape[1] >= 2 * 320
    assert (tmp_path / "plot.png").stat().st_size > 10000
