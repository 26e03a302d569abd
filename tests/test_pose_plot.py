# SPDX-License-Identifier: GPL-3.0-or-later
"""scripts/plot_paths.py runs on the seed rig and reports Blender's and the screw's halfway points;
bad input ends with ``plot_paths: <what is wrong>`` and a non-zero status, never a traceback."""
import importlib.util
import pathlib

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "plot_paths.py"


def load_script():
    spec = importlib.util.spec_from_file_location("plot_paths", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_plot_paths_seed_png(bpy, tmp_path, capsys):
    output = load_script().main(["--output", str(tmp_path / "seed.png"), "--samples", "2"])
    data = output.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
    out = capsys.readouterr().out
    assert "frame 6: Blender [0.0, 0.0, 0.0]  screw [0.0, 2.0, 0.0]" in out.replace("-0.0", "0.0")


def test_plot_paths_seed_keyed_as_euler(bpy, tmp_path, capsys):
    load_script().main(["--output", str(tmp_path / "seed.png"), "--samples", "1", "--rotation-mode", "ZXY"])
    assert "frame 6: Blender [0.0, 0.0, 0.0]  screw [0.0, 2.0, 0.0]" in capsys.readouterr().out.replace("-0.0", "0.0")


@pytest.fixture
def seed_blend(bpy, tmp_path):
    """A .blend with the seed rig, plus a bone 'once' keyed at one frame only."""
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build("seed_orbit")["armature"]
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    bone = rig.data.edit_bones.new("once")
    bone.head, bone.tail = (0.0, 0.0, 1.0), (0.0, 1.0, 1.0)
    bpy.ops.object.mode_set(mode="OBJECT")
    rig.pose.bones["once"].keyframe_insert("location", frame=4)
    path = tmp_path / "seed.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


@pytest.mark.parametrize("arguments, message", [
    (["--bone", "Nope"], "plot_paths: seed_orbit_armature: has no bone named 'Nope'"),
    (["--rotation-mode", "SIDEWAYS"], "plot_paths: seed_orbit: rotation_mode must be one of"),
])
def test_plot_paths_bad_input_on_the_seed(bpy, tmp_path, arguments, message):
    with pytest.raises(SystemExit) as exit_info:
        load_script().main(["--output", str(tmp_path / "x.png"), *arguments])
    assert str(exit_info.value.code).startswith(message)
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("arguments, message", [
    (["--object", "Nope"], "no object named 'Nope'"),
    (["--object", "seed_orbit_mesh"], "seed_orbit_mesh is not an armature"),
    (["--object", "seed_orbit_armature", "--bone", "once"],
     "seed_orbit_armature: bone 'once' has only one key (frame 4)"),
])
def test_plot_paths_bad_input_in_a_blend(bpy, tmp_path, seed_blend, arguments, message):
    with pytest.raises(SystemExit) as exit_info:
        load_script().main(["--blend", str(seed_blend), "--output", str(tmp_path / "x.png"), *arguments])
    code = str(exit_info.value.code)
    assert code.startswith("plot_paths: ") and message in code, code


def test_plot_paths_reports_a_script_run_with_status_1(tmp_path):
    """As a script: the message on stderr, exit status 1, no traceback."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, str(SCRIPT), "--bone", "Nope", "--output", str(tmp_path / "x.png")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 1
    assert "plot_paths: seed_orbit_armature: has no bone named 'Nope'" in run.stderr
    assert "Traceback" not in run.stderr


def test_plot_paths_says_in_one_line_that_it_cannot_write_its_output(bpy, tmp_path):
    """An --output under a file (or on a full disk) ended in matplotlib's traceback (a probe): one line now,
    and no half-written PNG is left where the output was to be."""
    blocker = tmp_path / "afile"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exit_info:
        load_script().main(["--output", str(blocker / "x.png"), "--samples", "1"])
    code = str(exit_info.value.code)
    assert code.startswith(f"plot_paths: cannot write {blocker / 'x.png'}: ") and "File exists" in code, code
    # A failure while the PNG is written leaves nothing either (here: a folder where the file must go).
    (tmp_path / "out.png").mkdir()
    with pytest.raises(SystemExit):
        load_script().main(["--output", str(tmp_path / "out.png"), "--samples", "1"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "out.png"]  # (no .out.png.partial)
    assert not list((tmp_path / "out.png").iterdir())
    # A name without an extension gets ".png", as matplotlib's own savefig gave it.
    assert load_script().main(["--output", str(tmp_path / "plain"), "--samples", "1"]) == tmp_path / "plain.png"
    assert (tmp_path / "plain.png").read_bytes()[:4] == b"\x89PNG"
