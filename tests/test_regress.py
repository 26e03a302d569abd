# SPDX-License-Identifier: GPL-3.0-or-later
"""scripts/regress.py: passes on the committed references, and provably fails on a change.

The sample-rig run uses the references in tests/references at their size (320x240). The
failure proofs use the two-bone rig of render_helpers through a config file at 64x48: change
the skinning method of a check, or move one vertex of the mesh, and the check must fail.
"""
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

from render_helpers import (REGRESS, REPO, bridge_available, build_blend, load_script, run_script, save_with_stack,
                            tiny_tmpfs)

REFERENCES = REPO / "tests" / "references"
SKINNER = "dqskin" if bridge_available() else "modifier"
NO_UPDATE = {"DQSKIN_TEST_UPDATE": ""}
# `DQSKIN_TEST_UPDATE=1 make test` blesses intended changes of the committed references (README);
# every other run here sets or clears the variable itself (render_helpers.run_script).
UPDATING = os.environ.get("DQSKIN_TEST_UPDATE", "") not in ("", "0")


def _load_regress_script():
    return load_script(REGRESS)


@pytest.fixture(scope="module")
def blends(tmp_path_factory):
    folder = tmp_path_factory.mktemp("regress_blends")
    return {"tiny": build_blend(folder / "tiny.blend"),
            "moved": build_blend(folder / "moved.blend", moved=0.01)}


def _config(path, checks, references):
    lines = [f'references = "{references}"', "resolution = [64, 48]", ""]
    for check in checks:
        lines.append("[[check]]")
        lines.extend(f"{key} = {value!r}".replace("'", '"') for key, value in check.items())
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def _summary(stdout, updated=False):
    """``(passed, failed)`` of the last line, ``(passed, failed, updated)`` with ``updated``."""
    match = re.search(r"(\d+) passed, (\d+) failed(?:, (\d+) updated)?", stdout)
    assert match, stdout
    counts = int(match[1]), int(match[2])
    return counts + (int(match[3] or 0),) if updated else counts


def _check(name, blend, method="dqs", frames=(12,)):
    return {"name": name, "file": str(blend), "method": method, "skinner": SKINNER,
            "frames": list(frames)}


# --- comparisons (no Blender) ---------------------------------------------------------------

def test_image_comparison_uses_both_thresholds():
    regress = _load_regress_script()
    ref = np.full((100, 100, 3), 128, np.uint8)
    ok, percent, diff = regress.compare_images(ref.copy(), ref)
    assert ok and percent == 0.0 and not diff.any()
    new = ref.copy()
    new[:2, :, 0] += 4                         # 4/255 = 0.0157: below the 0.016 pixel threshold
    assert regress.compare_images(new, ref)[0]
    new[:2, :, 0] += 1                         # 5/255 = 0.0196 on 2% of the pixels
    ok, percent, diff = regress.compare_images(new, ref)
    assert not ok and percent == pytest.approx(2.0)
    assert diff[0, 0, 0] == 5 * 16             # amplified 16 times
    assert regress.compare_images(new, ref, fail_percent=2.5)[0]
    assert regress.compare_images(new, ref, fail_threshold=0.02)[0]
    assert not regress.compare_images(new[:50], ref)[0]            # size change fails


def test_geometry_comparison_reports_the_worst_vertex():
    regress = _load_regress_script()
    ref = {"Mesh": np.zeros((10, 3), np.float32)}
    assert regress.compare_geometry({"Mesh": ref["Mesh"].copy()}, ref)[0]
    moved = ref["Mesh"].copy()
    moved[7, 2] = 2e-4
    ok, worst, message = regress.compare_geometry({"Mesh": moved}, ref, tolerance=1e-4)
    assert not ok and worst == pytest.approx(2e-4) and "vertex 7" in message
    assert regress.compare_geometry({"Mesh": moved}, ref, tolerance=1e-3)[0]
    assert not regress.compare_geometry({"Other": moved}, ref)[0]
    assert not regress.compare_geometry({"Mesh": moved[:5]}, ref)[0]


# --- the sample rigs against the committed references ---------------------------------------

@pytest.mark.skipif(not bridge_available(), reason="the references are of dqskin's engine")
def test_regress_passes_on_the_committed_references(tmp_path):
    checks = len(list(REFERENCES.glob("*/*.png")))
    assert checks, "no committed references in tests/references"
    # Under DQSKIN_TEST_UPDATE=1 failing references are blessed (rewritten) instead of failing.
    result = run_script(REGRESS, "--output", tmp_path,
                        env={"DQSKIN_TEST_UPDATE": "1" if UPDATING else ""})
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    passed, failed, updated = _summary(result.stdout, updated=True)
    assert failed == 0 and passed + updated == checks, result.stdout[-3000:]
    assert updated == 0 or UPDATING, result.stdout[-3000:]
    assert (tmp_path / "report.html").is_file()


@pytest.mark.skipif(not bridge_available(), reason="the references are of dqskin's engine")
@pytest.mark.blender(min=(4, 5), reason="compares pixels exactly with the references; 4.2 draws them 1/255 off")
def test_update_mode_on_the_sample_rigs_rewrites_only_what_fails(tmp_path):
    # The README's route, DQSKIN_TEST_UPDATE=1, on a copy of the elbow's references with one
    # image changed and one geometry file missing: those two are written, nothing else is.
    references = tmp_path / "references"
    shutil.copytree(REFERENCES / "elbow", references / "elbow")
    changed, missing = references / "elbow" / "dqs_0001.png", references / "elbow" / "lbs_0001.npz"
    shutil.copyfile(REFERENCES / "candy_wrapper" / "dqs_0001.png", changed)
    missing.unlink()
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in references.rglob("*.*")}
    result = run_script(REGRESS, "--rigs", "elbow", "--references", references,
                        "--output", tmp_path / "out", env={"DQSKIN_TEST_UPDATE": "1"})
    assert result.returncode == 0, result.stdout + result.stderr
    assert _summary(result.stdout, updated=True) == (7, 0, 2), result.stdout        # lbs, dqs, cor
    for path, (mtime, data) in before.items():
        if path != changed:
            assert path.stat().st_mtime_ns == mtime and path.read_bytes() == data, path
    assert changed.read_bytes() != before[changed][1] and missing.is_file()
    for name in ("dqs_0001.png", "lbs_0001.npz"):            # blessed as the committed ones
        ref = REFERENCES / "elbow" / name
        if name.endswith(".png"):
            assert np.array_equal(_rgb(references / "elbow" / name), _rgb(ref))
        else:
            with np.load(references / "elbow" / name) as new, np.load(ref) as old:
                assert new.files == old.files
                for key in new.files:                      # within the check's tolerance
                    np.testing.assert_allclose(new[key], old[key], rtol=0, atol=1e-4)
    again = run_script(REGRESS, "--rigs", "elbow", "--references", references,
                       "--output", tmp_path / "out")
    assert again.returncode == 0 and _summary(again.stdout) == (9, 0), again.stdout


def _rgb(path):
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


@pytest.mark.skipif(not bridge_available(), reason="the references are of dqskin's engine")
def test_regress_fails_on_a_sample_rig_rendered_with_the_other_method(tmp_path):
    # The committed DQS references of the candy wrapper, rendered with LBS: both parts fail.
    references = tmp_path / "references"
    shutil.copytree(REFERENCES / "candy_wrapper", references / "candy_wrapper")
    config = tmp_path / "swap.toml"
    config.write_text(f'references = "{references}"\n[[check]]\nname = "candy_wrapper/dqs"\n'
                      f'rig = "candy_wrapper"\nmethod = "lbs"\nframes = [37]\n')
    result = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 1, result.stdout + result.stderr
    assert _summary(result.stdout) == (0, 1)
    line = next(row for row in result.stdout.splitlines() if "candy_wrapper/dqs_0037" in row)
    assert "FAILED" in line and "vertex moved" in line


# --- failure proofs on a config of the user's own .blend files ------------------------------

def test_regress_fails_when_the_skinning_method_changes(blends, tmp_path):
    refs = tmp_path / "refs"
    first = _config(tmp_path / "a.toml", [_check("tiny/steady", blends["tiny"]),
                                          _check("tiny/switched", blends["tiny"], "dqs")], refs)
    blessed = run_script(REGRESS, "--config", first, "--output", tmp_path / "out", "--update")
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    again = run_script(REGRESS, "--config", first, "--output", tmp_path / "out", env=NO_UPDATE)
    assert again.returncode == 0 and _summary(again.stdout) == (2, 0), again.stdout

    switched = _config(tmp_path / "b.toml", [_check("tiny/steady", blends["tiny"]),
                                             _check("tiny/switched", blends["tiny"], "lbs")], refs)
    result = run_script(REGRESS, "--config", switched, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 1, result.stdout + result.stderr
    assert _summary(result.stdout) == (1, 1)
    line = next(row for row in result.stdout.splitlines() if "tiny/switched_0012" in row)
    assert "FAILED" in line and "vertex moved" in line
    percent = float(re.search(r"image ([\d.]+)% pixels differ", line)[1])
    assert percent > 1.0                                   # the image fails too
    report = (tmp_path / "out" / "report.html").read_text()
    assert report.index("tiny/switched_0012") < report.index("tiny/steady_0012")   # failures first
    assert (tmp_path / "out" / "tiny" / "switched_0012.diff.png").is_file()


def test_a_check_of_a_file_without_a_method_checks_what_its_modifier_stack_holds(blends, tmp_path):
    """A config check naming no method of a shot whose stack holds LBS checked DQS (the old default), not
    what the file renders. Now the stack's method, said on the console; a file without a stack: dqs."""
    shot = save_with_stack(blends["tiny"], tmp_path / "shot.blend", "lbs")
    refs = tmp_path / "refs"
    checks = [{"name": n, "file": str(f), "frames": [12]} for n, f in (("shot", shot), ("plain", blends["tiny"]))]
    checks += [{"name": f"as_{m}", "file": str(shot), "method": m, "frames": [12]} for m in ("lbs", "dqs")]
    config = _config(tmp_path / "a.toml", checks, refs)
    blessed = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", "--update")
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    assert "method lbs: the one in the file's modifier stacks" in blessed.stdout
    assert "method dqs: no modifier stack of DQ Skin's in the file" in blessed.stdout
    geometry = {name: np.load(refs / f"{name}_0012.npz") for name in ("shot", "plain", "as_lbs", "as_dqs")}
    for key in geometry["shot"].files:
        assert np.array_equal(geometry["shot"][key], geometry["as_lbs"][key])  # the stack's method
        assert np.abs(geometry["shot"][key] - geometry["as_dqs"][key]).max() > 1e-3
        assert np.array_equal(geometry["plain"][key], geometry["as_dqs"][key])  # (the same rig, no stack)


def test_regress_fails_when_a_vertex_moves(blends, tmp_path):
    refs = tmp_path / "refs"
    original = _config(tmp_path / "a.toml", [_check("tiny/mesh", blends["tiny"])], refs)
    blessed = run_script(REGRESS, "--config", original, "--output", tmp_path / "out", "--update")
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    moved = _config(tmp_path / "b.toml", [_check("tiny/mesh", blends["moved"])], refs)
    result = run_script(REGRESS, "--config", moved, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 1, result.stdout + result.stderr
    line = next(row for row in result.stdout.splitlines() if "tiny/mesh_0012" in row)
    # A 0.01 move hides in the pixels (under 1% of them change) but not in the geometry.
    assert "FAILED" in line and "vertex moved" in line, line


def test_update_rewrites_only_failing_or_new_references(blends, tmp_path):
    refs = tmp_path / "refs"
    first = _config(tmp_path / "a.toml", [_check("tiny/keep", blends["tiny"]),
                                          _check("tiny/change", blends["tiny"], "dqs")], refs)
    assert run_script(REGRESS, "--config", first, "--output", tmp_path / "out",
                      "--update").returncode == 0
    names = ("keep_0012.png", "keep_0012.npz", "change_0012.png", "change_0012.npz")
    before = {n: ((refs / "tiny" / n).stat().st_mtime_ns, (refs / "tiny" / n).read_bytes())
              for n in names}

    second = _config(tmp_path / "b.toml", [_check("tiny/keep", blends["tiny"]),
                                           _check("tiny/change", blends["tiny"], "lbs"),
                                           _check("tiny/new", blends["tiny"])], refs)
    result = run_script(REGRESS, "--config", second, "--output", tmp_path / "out",
                        env={"DQSKIN_TEST_UPDATE": "1"})
    assert result.returncode == 0, result.stdout + result.stderr
    assert re.search(r"1 passed, 0 failed, 2 updated", result.stdout), result.stdout
    for name in ("keep_0012.png", "keep_0012.npz"):
        assert (refs / "tiny" / name).stat().st_mtime_ns == before[name][0], name
    for name in ("change_0012.png", "change_0012.npz"):
        assert (refs / "tiny" / name).read_bytes() != before[name][1], name
    assert (refs / "tiny" / "new_0012.png").is_file() and (refs / "tiny" / "new_0012.npz").is_file()
    final = run_script(REGRESS, "--config", second, "--output", tmp_path / "out", env=NO_UPDATE)
    assert final.returncode == 0 and _summary(final.stdout) == (3, 0), final.stdout
    assert "holds no reference" not in final.stdout
    # A folder with no references (a first run, or --references misspelt): every check fails, and one line
    # says why and what to do (a probe: nothing hinted at --update).
    empty = _config(tmp_path / "c.toml", [_check("tiny/keep", blends["tiny"])], tmp_path / "refz")
    first_run = run_script(REGRESS, "--config", empty, "--output", tmp_path / "out2", env=NO_UPDATE)
    assert first_run.returncode == 1 and _summary(first_run.stdout) == (0, 1), first_run.stdout
    assert f"note: {tmp_path / 'refz'} holds no reference for the failed check: make them with --update" \
        in first_run.stdout, first_run.stdout
    assert first_run.stdout.splitlines()[-1].startswith("0 passed, 1 failed in ")


@pytest.mark.skipif(not bridge_available(), reason="method blend needs dqskin's engine")
def test_a_blend_check_uses_its_blend_group(blends, tmp_path):
    refs = tmp_path / "refs"
    blend = dict(_check("tiny/blend", blends["tiny"], "blend"), blend_group="b2")
    blessed = run_script(REGRESS, "--config", _config(tmp_path / "a.toml", [blend], refs),
                         "--output", tmp_path / "out", "--update")
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    assert "blend of group b2" in blessed.stdout
    # Re-rendered: passes. Without a group (the tiny mesh has no DQ Skin setting): not run.
    no_group = _check("tiny/no_group", blends["tiny"], "blend")
    again = run_script(REGRESS, "--config", _config(tmp_path / "b.toml", [blend, no_group], refs),
                       "--output", tmp_path / "out", env=NO_UPDATE)
    assert again.returncode == 1 and _summary(again.stdout) == (1, 1), again.stdout
    line = next(row for row in again.stdout.splitlines() if "tiny/no_group" in row and "FAILED" in row)
    assert "not run" in line and "vertex group" in line, line
    # The blend's references are not DQS's or LBS's: the same check with either method fails.
    for method in ("dqs", "lbs"):
        other = dict(blend, method=method)
        del other["blend_group"]
        result = run_script(REGRESS, "--config", _config(tmp_path / f"{method}.toml", [other], refs),
                            "--output", tmp_path / "out", env=NO_UPDATE)
        assert result.returncode == 1, result.stdout + result.stderr
        line = next(row for row in result.stdout.splitlines() if "tiny/blend_0012" in row)
        assert "FAILED" in line and "vertex moved" in line, line


def test_a_full_temporary_folder_does_not_change_the_verdicts(blends, tmp_path):
    # Frames used to be rendered into one reused TMPDIR file: on a full TMPDIR a cut-off or the
    # previous frame's PNG was judged. Now they are rendered next to the report and decoded.
    refs = tmp_path / "refs"
    checks = [_check("tiny/dqs", blends["tiny"], frames=(1, 12)),
              _check("tiny/lbs", blends["tiny"], "lbs", frames=(1, 12))]
    config = _config(tmp_path / "a.toml", checks, refs)
    size = ("--resolution", "320x240")                  # a frame (~60 KB) does not fit in 24 KiB
    blessed = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", "--update", *size)
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    unmount = tiny_tmpfs(tmp_path / "tmpdir", "24k")
    try:
        result = run_script(REGRESS, "--config", config, "--output", tmp_path / "out2", *size,
                            env={"TMPDIR": str(tmp_path / "tmpdir")})
    finally:
        unmount()
    assert result.returncode == 0, result.stdout + result.stderr
    assert _summary(result.stdout) == (4, 0), result.stdout
    assert not list((tmp_path / "out2").rglob("*.partial"))


def test_update_into_a_read_only_reference_folder_is_refused_before_rendering(blends, tmp_path):
    """--update writes the references: a folder that cannot be written was found only after every check
    had rendered (exit 1, a render left, no report). Now it is one line and exit 2 before any render."""
    refs = tmp_path / "refs"
    unmount = tiny_tmpfs(refs, "64k", read_only=True)
    try:
        result = run_script(REGRESS, "--config", _config(tmp_path / "a.toml", [_check("tiny/dqs", blends["tiny"])],
                                                         refs),
                            "--output", tmp_path / "out", "--update", "--resolution", "32x24")
    finally:
        unmount()
    assert result.returncode == 2, result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "references" in lines[0] and "cannot write" in lines[0], result.stderr
    assert not (tmp_path / "out").exists()


def test_a_check_that_cannot_run_fails_and_the_others_still_run(blends, tmp_path):
    refs = tmp_path / "refs"
    good = _check("tiny/good", blends["tiny"])
    blessed = run_script(REGRESS, "--config", _config(tmp_path / "a.toml", [good], refs),
                         "--output", tmp_path / "out", "--update")
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    both = _config(tmp_path / "b.toml", [_check("tiny/late", blends["tiny"], frames=(30,)), good], refs)
    result = run_script(REGRESS, "--config", both, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 1 and _summary(result.stdout) == (1, 1), result.stdout
    assert "check 1 (tiny/late): frames: 30 outside the scene's range 1-12" in result.stdout
    report = (tmp_path / "out" / "report.html").read_text()
    assert "tiny/late" in report
    assert f"python scripts/regress.py --config {both} --update" in report  # the bless for this config's checks


@pytest.mark.parametrize("text, needle", [
    ('[[check]]\nfile = "x.blend"\n', "unique 'name'"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\ncolour = 1\n', "unknown key 'colour'"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nmethod = "slerp"\n', "method: 'slerp' is not known; allowed: lbs"),
    ('[[check]]\nname = "a"\nfile = "missing.blend"\n', "no such file"),
    ('name = [\n', "not valid TOML"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nmethod = "dqs"\nblend_group = "g"\n',
     "blend_group (a vertex group name) is for method 'blend' only"),
    # It was ignored: the rig's mesh was rendered whatever the names.
    ('[[check]]\nname = "a"\nrig = "candy_wrapper"\nobjects = ["nope"]\n',
     "objects (mesh names) is for a check of a 'file'"),
    # A check that selects no frame must not pass as "0 passed, 0 failed".
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = "10-5"\n', "range '10-5' ends before it starts"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = 0\n', "frame count must be at least 1"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = -2\n', "frame count must be at least 1"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = []\n', "names no frame"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = ","\n', "names no frame"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = "1-x"\n', "'1-x' is not a frame number"),
    ('[[check]]\nname = "a"\nfile = "x.blend"\nframes = [1.5]\n', "not a list of frame numbers"),
])
def test_config_errors_are_one_clear_line(tmp_path, text, needle):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    result = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and needle in result.stderr, result.stderr
    assert "passed" not in result.stdout


# Issue 10 §3: config mistakes a user really makes. Each is one line on stderr naming the file, the
# check, the value and what is allowed (exit 2, nothing rendered); all but the TOML error gave a
# traceback, a silent pass or a line that was not what happened before.
_RIG = '[[check]]\nname = "a"\nrig = "elbow"\n'


@pytest.mark.parametrize("text, needle", [
    # issue 10's examples
    ('[[check]]\nname = "a"\nrig = ["candy_wrapper"]\n',
     "bad.toml: check 1 (a): rig: expected a string, got a list (['candy_wrapper'])"),
    ('check = "x"\n', "bad.toml: check: 'check' must be [[check]] tables, got a string ('x')"),
    ('resolution = "abc"\n' + _RIG, "bad.toml: resolution: 'abc' is not of the form WxH"),
    ("resolution = 320\n" + _RIG, "bad.toml: resolution: 320 is not of the form WxH"),
    ('fail_threshold = "x"\n' + _RIG, "bad.toml: fail_threshold: expected a number, got 'x'"),
    ("fail_threshold = 2\n" + _RIG, "bad.toml: fail_threshold: 2 is out of range; allowed: 0..1"),
    # more of our own
    ("fail_treshold = 0.1\n" + _RIG, "bad.toml: unknown key 'fail_treshold'; did you mean 'fail_threshold'?"),
    (_RIG + 'mehtod = "lbs"\n', "bad.toml: check 1: unknown key 'mehtod'; did you mean 'method'?"),
    ('[check]\nname = "a"\nrig = "elbow"\n', "'[check]' is one table; write each entry as '[[check]]'"),
    (_RIG + "frames = [-5, 1]\n", "bad.toml: check 1 (a): frames: -5 is out of range; allowed: 0..1048574"),
    (_RIG + 'frames = "1-99999999999"\n', "bad.toml: check 1 (a): frames: 99999999999 is out of range"),
    (_RIG + _RIG, "bad.toml: check 2: name 'a' is also check 1's; give each check a unique 'name'"),
    ("", "bad.toml: no [[check]] tables"),
    ("resolution = [64, 48\n" + _RIG, "bad.toml: not valid TOML (Unclosed array (at line 2, column 1))"),
    (_RIG + 'method = "DQS"\n', "method: 'DQS' is not known; did you mean 'dqs'?"),
    (_RIG + 'objects = "Body"\n', "objects: expected a list of names (e.g. [\"Body\"]), got a string ('Body')"),
    ("references = 5\n" + _RIG, "bad.toml: references: expected a string, got a number (5)"),
    ('[[check]]\nname = ""\nrig = "elbow"\n', "bad.toml: check 1: name: is empty"),
    # a name is a path below the references and output folders
    ('[[check]]\nname = "../../escape"\nrig = "elbow"\n', "check 1: name: '../../escape' is not a name below"),
    ('[[check]]\nname = "/tmp/x"\nrig = "elbow"\n', "check 1: name: '/tmp/x' is not a name below"),
    ('[[check]]\nname = "a/./b"\nrig = "elbow"\n', "check 1: name: 'a/./b' is not a name below"),
    ('[[check]]\nname = "C:x"\nrig = "elbow"\n', "check 1: name: 'C:x' is not a name below"),
    ('[[check]]\nname = "a"\nrig = "elbow"\nskinner = 1\n', "skinner: expected one of dqskin, modifier"),
    (_RIG + 'method = "cor"\nskinner = "modifier"\n',
     "check 1 (a): method 'cor' needs skinner 'dqskin'; Blender's Armature modifier has no Centers of Rotation"),
])
def test_config_mistakes_are_one_line_naming_file_check_value_and_allowed(tmp_path, text, needle):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    result = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert "Traceback" not in result.stderr and len(lines) == 1 and needle in lines[0], result.stderr
    assert lines[0].startswith(f"regress.py: error: {config}") and "passed" not in result.stdout


def test_config_that_is_not_utf8_or_is_a_folder_is_one_line(tmp_path):
    regress = _load_regress_script()
    (tmp_path / "bad.toml").write_bytes(b'name = "\xff"\n')
    with pytest.raises(regress.ConfigError, match=r"bad.toml: not valid TOML: not UTF-8"):
        regress.load_config(os.fspath(tmp_path / "bad.toml"))
    with pytest.raises(regress.ConfigError, match=r": is a folder, not a TOML file"):
        regress.load_config(os.fspath(tmp_path))


def test_an_unknown_rig_fails_its_check_and_the_run_writes_the_full_report(tmp_path):
    # Issue 10: an unknown rig aborted the whole run. Now that one check fails with one line naming
    # the config file, the check and the known rigs, and the other check still runs.
    config = tmp_path / "rigs.toml"
    config.write_text('resolution = [64, 48]\n[[check]]\nname = "typo"\nrig = "candy_wraper"\nframes = [1]\n'
                      '[[check]]\nname = "good"\nrig = "elbow"\nmethod = "lbs"\nframes = [1]\n')
    result = run_script(REGRESS, "--config", config, "--output", tmp_path / "out", "--geometry-only",
                        "--references", tmp_path / "refs", env=NO_UPDATE)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stdout + result.stderr
    line = next(ln for ln in result.stdout.splitlines() if "] typo:" in ln)
    assert (f"not run: {config}: check 1 (typo): rig 'candy_wraper' is not a sample rig; known rigs: "
            "candy_wrapper, chain, elbow") in line and line.count("candy_wraper") == 1, line
    assert "good_0001" in result.stdout and _summary(result.stdout) == (0, 2), result.stdout
    report = (tmp_path / "out" / "report.html").read_text()
    assert "typo" in report and "good_0001" in report and "known rigs" in report


@pytest.mark.parametrize("args, needle", [
    (("--frames-per-rig", "0"), "--frames-per-rig: 0"),
    (("--methods", ","), "--methods: no method"),
    (("--methods", "cor,cor"), "cor given twice"),
    (("--rigs", "elbow", "--methods", "cor", "--skinner", "modifier"), "Armature modifier has no cor"),
])
def test_sample_rig_runs_that_select_nothing_are_refused(tmp_path, args, needle):
    result = run_script(REGRESS, *args, "--output", tmp_path / "out", env=NO_UPDATE)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and needle in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_methods_are_read_as_render_py_reads_them():
    """Spaces around a name are dropped, and the default follows the skinner: Blender's modifier has no
    cor, so ``--skinner modifier`` alone checks lbs and dqs (it used to add a "not run" check per rig)."""
    regress = _load_regress_script()
    parser = regress.build_parser()
    checks, _ = regress.options_from(parser.parse_args(["--rigs", "elbow", "--methods", " cor , lbs"]))
    assert [c.method for c in checks] == ["cor", "lbs"]
    checks, _ = regress.options_from(parser.parse_args(["--rigs", "elbow", "--skinner", "modifier"]))
    assert [c.method for c in checks] == ["lbs", "dqs"]
    checks, _ = regress.options_from(parser.parse_args(["--rigs", "elbow"]))
    assert [c.method for c in checks] == ["lbs", "dqs", "cor"]


def test_config_frames_use_the_render_script_parser():
    regress = _load_regress_script()
    assert regress._config_frames("1-3,7,5-6,3", "c") == [1, 2, 3, 5, 6, 7]
    assert regress._config_frames([12, 1, 12], "c") == [1, 12]
    assert regress._config_frames(3, "c") == 3
    assert not hasattr(regress, "_parse_frames")              # one frame parser, render.py's


def test_example_config_parses(tmp_path):
    regress = _load_regress_script()
    (tmp_path / "scripts").mkdir()
    (tmp_path / "shots").mkdir()
    (tmp_path / "shots" / "hero.blend").write_bytes(b"")           # the file it names
    example = tmp_path / "scripts" / "regress_config.example.toml"
    shutil.copyfile(REPO / "scripts" / "regress_config.example.toml", example)
    config = regress.load_config(os.fspath(example))
    assert [c.name for c in config["checks"]] == ["hero/arm_dqs", "hero/arm_blend",
                                                  "hero/arm_lbs_blender", "rigs/elbow_compare"]
    assert [c.blend_group for c in config["checks"]] == [None, "dq_mix", None, None]
    assert config["settings"]["fail_threshold"] == 0.016


@pytest.mark.skipif(shutil.which("blender") is None, reason="no 'blender' binary on PATH")
def test_geometry_matches_the_references_under_a_blender_binary(tmp_path):
    # Another Blender draws other pixels, but dqskin's engine must deform identically.
    result = subprocess.run([shutil.which("blender"), "-b", "--factory-startup", "--python",
                             str(REGRESS), "--", "--geometry-only", "--rigs", "candy_wrapper,elbow",
                             "--output", str(tmp_path)], capture_output=True, text=True,
                            timeout=300, cwd=REPO, env=dict(os.environ, **NO_UPDATE))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert _summary(result.stdout) == (18, 0)


# --- farm tasks: --verdicts, --merge, --expect, SIGTERM --------------------------------------

def _paint(path):
    """Paint over a quarter of the image at ``path``: its check must fail."""
    from PIL import Image

    with Image.open(path) as image:
        image = image.convert("RGB")
    image.paste((255, 0, 255), (0, 0, image.width // 2, image.height // 2))
    image.save(path)


def _rows(report):
    """``[(state, key)]`` of a report, in its order."""
    return re.findall(r"<tr class='(\w+)'><td><b>([^<]+)</b>", report.read_text())


@pytest.fixture(scope="module")
def split_run(blends, tmp_path_factory):
    """Two checks of the tiny rig, blessed, then one reference altered: run alone, and as two
    farm tasks (one check each, ``--verdicts``)."""
    root = tmp_path_factory.mktemp("split")
    refs = root / "refs"
    checks = [_check("tiny/good", blends["tiny"]), _check("tiny/bad", blends["tiny"], method="lbs")]
    both = _config(root / "both.toml", checks, refs)
    blessed = run_script(REGRESS, "--config", both, "--output", root / "bless", "--update")
    assert blessed.returncode == 0, blessed.stdout + blessed.stderr
    _paint(refs / "tiny" / "bad_0012.png")
    alone = run_script(REGRESS, "--config", both, "--output", root / "alone", env=NO_UPDATE)
    tasks = {}
    for check in checks:
        name = check["name"].split("/")[1]
        folder = root / "tasks" / name
        tasks[name] = run_script(REGRESS, "--config", _config(root / f"{name}.toml", [check], refs),
                                 "--output", folder, "--verdicts", folder / "verdicts.json", env=NO_UPDATE)
    return root, alone, tasks


def test_a_task_with_verdicts_writes_its_results_and_exits_0_even_when_a_check_fails(split_run):
    import json

    root, _, tasks = split_run
    for name, state in (("good", "passed"), ("bad", "failed")):
        result = tasks[name]
        assert result.returncode == 0, result.stdout + result.stderr          # so the job goes on to Merge
        assert _summary(result.stdout) == ((1, 0) if state == "passed" else (0, 1)), result.stdout
        path = root / "tasks" / name / "verdicts.json"
        document = json.loads(path.read_text())
        assert list(document["checks"]) == [f"tiny/{name}_0012"]
        check = document["checks"][f"tiny/{name}_0012"]
        assert check["state"] == state and check["updated"] == []
        assert "pixels differ" in check["image_note"] and "deviation" in check["geometry_note"]
        for kind in ("new", "ref", "diff"):                   # relative to the verdicts file's folder
            assert not os.path.isabs(check["images"][kind]) and (path.parent / check["images"][kind]).is_file()
        assert document["settings"]["fail_percent"] == 1.0
    assert not list(root.rglob("*.partial"))


def test_merge_gives_the_verdict_report_and_status_of_a_single_run(split_run):
    root, alone, _ = split_run
    assert alone.returncode == 1 and _summary(alone.stdout) == (1, 1), alone.stdout
    merged = run_script(REGRESS, "--merge", root / "tasks", "--expect", "2", "--output", root / "merged")
    assert merged.returncode == alone.returncode == 1, merged.stdout + merged.stderr
    assert _summary(merged.stdout) == _summary(alone.stdout)
    assert re.fullmatch(r"1 passed, 1 failed in \d+\.\d s", merged.stdout.splitlines()[-1]), merged.stdout
    report = root / "merged" / "report.html"
    assert _rows(report) == _rows(root / "alone" / "report.html") == [("failed", "tiny/bad_0012"),
                                                                       ("passed", "tiny/good_0012")]
    sources = re.findall(r"<img src='([^']+)'", report.read_text())
    assert len(sources) == 6 and all((report.parent / s).is_file() for s in sources), sources
    # only the passing task: the merged verdict passes too
    good = run_script(REGRESS, "--merge", root / "tasks" / "good", "--output", root / "merged_good")
    assert good.returncode == 0 and _summary(good.stdout) == (1, 0), good.stdout + good.stderr


@pytest.mark.parametrize("case", ["missing_task", "unreadable", "not_verdicts", "twice", "empty", "no_folder"])
def test_merge_refuses_a_missing_or_unreadable_verdicts_file(split_run, tmp_path, case):
    root, _, _ = split_run
    tasks = tmp_path / "tasks"
    shutil.copytree(root / "tasks", tasks)
    expect, needle = "2", None
    if case == "missing_task":
        expect, needle = "3", "2 verdicts files in"
    elif case == "unreadable":
        (tasks / "bad" / "verdicts.json").write_text('{"format": ')       # a task cut off while writing
        needle = "unreadable verdicts file"
    elif case == "not_verdicts":
        (tasks / "bad" / "verdicts.json").write_text('{"checks": {}}')
        needle = "unreadable verdicts file (format is not"
    elif case == "twice":
        (tasks / "again").mkdir()
        shutil.copy(tasks / "good" / "verdicts.json", tasks / "again" / "verdicts.json")
        expect, needle = "3", "check tiny/good_0012 is also in"
    elif case == "empty":
        shutil.rmtree(tasks)
        tasks.mkdir()
        expect, needle = None, "no verdicts file"                     # (--expect 0 is refused itself)
    else:
        shutil.rmtree(tasks)
        needle = "no such folder"
    result = run_script(REGRESS, "--merge", tasks, *(("--expect", expect) if expect else ()), "--output",
                        tmp_path / "out")
    assert result.returncode == 2, result.stdout + result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("regress.py: error:")]
    assert len(errors) == 1 and needle in errors[0] and "Traceback" not in result.stderr, result.stderr
    assert "passed" not in result.stdout and not (tmp_path / "out" / "report.html").exists()


def test_a_sigterm_deferred_inside_a_blender_handler_stops_the_check_before_its_next_frame(bpy, blends, tmp_path,
                                                                                           monkeypatch):
    """A SIGTERM that lands while one of Blender's handlers runs is deferred (Blender would swallow
    it); the check's frame loop raises it before the next frame (``cancel.check``), not only at the
    watchdog's re-sent signal. Re-sending is switched off here, so without the check every frame
    renders and the check returns."""
    import signal
    import time

    script = _load_regress_script()                  # puts scripts/ on sys.path
    from batch import cancel

    monkeypatch.setattr(cancel, "_RESIGNAL", 3600.0)
    sent = []

    @bpy.app.handlers.persistent                    # survives the check's opening of its .blend
    def handler(scene, depsgraph=None):
        if not sent:
            sent.append(scene.frame_current)
            os.kill(os.getpid(), signal.SIGTERM)    # handled at the next bytecode: inside this handler
            time.sleep(0.01)

    config = _config(tmp_path / "c.toml", [_check("tiny/dqs", blends["tiny"], frames=(1, 2, 3))], tmp_path / "refs")
    (check,), options = script.options_from(script.build_parser().parse_args(
        ["--config", str(config), "--output", str(tmp_path / "out")]))
    bpy.app.handlers.frame_change_post.append(handler)
    try:
        with pytest.raises(cancel.Cancelled):
            with cancel.OnCancel(grace=3600):
                script.run_check(check, options, log=lambda line: None)
    finally:
        bpy.app.handlers.frame_change_post.remove(handler)
    assert sent
    rendered = list((tmp_path / "out").rglob("*.new.png"))
    assert len(rendered) <= 1, rendered                 # stopped before its next frame, not after all 3
    assert not list((tmp_path / "out").glob(".dqskin_regress_*"))   # its scratch folder went


def test_sigterm_stops_a_run_cleanly(tmp_path):
    import signal
    import time

    from render_helpers import PYTHON

    config = tmp_path / "long.toml"
    config.write_text(f'references = "{tmp_path / "refs"}"\nresolution = [320, 240]\n\n[[check]]\n'
                      f'name = "cw/dqs"\nrig = "candy_wrapper"\nmethod = "dqs"\nskinner = "{SKINNER}"\n'
                      f'frames = "1-37"\n')
    out = tmp_path / "out"
    process = subprocess.Popen([PYTHON, "-u", str(REGRESS), "--config", str(config), "--output", str(out),
                                "--verdicts", str(out / "verdicts.json")], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, **NO_UPDATE})
    lines = []
    for line in process.stdout:
        lines.append(line)
        if "] cw/dqs_" in line:                       # the first frame is checked: cancel mid-run
            sent = time.monotonic()
            process.send_signal(signal.SIGTERM)
            break
    try:
        rest, stderr = process.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError("regress.py did not stop within 20 s of SIGTERM")
    assert time.monotonic() - sent < 10
    assert process.returncode == 143, "".join(lines) + rest + stderr
    ours = [line for line in stderr.splitlines() if line.startswith("regress.py:")]
    assert len(ours) == 1 and "cancelled (SIGTERM)" in ours[0] and "Traceback" not in stderr, stderr
    assert "passed" not in rest                                   # no verdict from a cut-off run
    names = [p.name for p in out.rglob("*")]
    assert not [n for n in names if "partial" in n or n.startswith(".dqskin_regress_")], names
    assert "report.html" not in names and "verdicts.json" not in names
    assert 1 <= len([n for n in names if n.endswith(".new.png")]) < 37
