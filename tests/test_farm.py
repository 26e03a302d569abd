# SPDX-License-Identifier: GPL-3.0-or-later
"""scripts/farm.py: OpenJD job bundles of render.py / regress.py, checked and run with the real openjd-cli.

Everything runs for real: farm.py and openjd in subprocesses, Blender (the bpy module) in each
task's own process, Workbench at 64x48 (the sample rig) or 32x24 (the tiny rig of render_helpers).
The long runs are marked ``slow``.
"""
import os
import re
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
from render_helpers import (PYTHON, RENDER, REPO, build_blend, load_script, png_with_note, run_script,
                            save_with_blend_group, save_with_stack)

FARM = REPO / "scripts" / "farm.py"
WORKER = REPO / "scripts" / "farm_templates" / "render_baked.py"
OPENJD = os.path.join(os.path.dirname(PYTHON), "openjd")
SMALL = ("--resolution", "64x48")
FRAMES = list(range(1, 13))

needs_openjd = pytest.mark.skipif(not os.path.isfile(OPENJD), reason="openjd-cli is not installed in this venv")


def _render_options():
    return set(load_script(RENDER).build_parser()._option_string_actions)


def _pixels(path):
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def _yaml(path):
    import yaml

    with open(path, encoding="utf-8") as stream:
        return yaml.safe_load(stream)


def _check(template):
    return subprocess.run([OPENJD, "check", str(template)], check=False, capture_output=True, text=True, timeout=120)


def _bundle(*args, env=None):
    return run_script(FARM, *args, env=env, timeout=300)


def _assert_one_line_error(result, *needles):
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("farm.py: error:")]
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], result.stderr


@pytest.fixture(scope="module")
def tiny_blend(tmp_path_factory):
    return build_blend(tmp_path_factory.mktemp("blend") / "tiny.blend")


@pytest.fixture(scope="module")
def single_render(tmp_path_factory):
    """One render.py run of the candy wrapper's frames 1-12 (dqs): what the farm must reproduce."""
    out = tmp_path_factory.mktemp("single")
    result = run_script(RENDER, "candy_wrapper", "--method", "dqs", "--frames", "1-12", "--output", out, *SMALL)
    assert result.returncode == 0, result.stderr
    return out


def _poison(folder):
    """A ``dqskin`` package that records being imported and refuses: first on PYTHONPATH, it stands
    in for the add-on in any process that does not put the checkout's own addon/ first."""
    package = folder / "dqskin"
    package.mkdir(parents=True)
    marker = folder / "imported"
    (package / "__init__.py").write_text(
        f"open({str(marker)!r}, 'a').write(__import__('sys').argv[0] + '\\n')\n"
        "raise ImportError('dqskin must not be imported on this worker')\n")
    return marker


# --- bundles and openjd check -----------------------------------------------------------------

@needs_openjd
@pytest.mark.parametrize("variant", ["rig", "blend", "bake", "bake_blender_binary", "regress", "cor"])
def test_every_bundle_we_write_passes_openjd_check(tmp_path, tiny_blend, variant):
    out, bundle = tmp_path / "out", tmp_path / "bundle"
    common = ("--output", out, "--bundle", bundle)
    if variant == "regress":
        result = _bundle("bundle-regress", "--rigs", "candy_wrapper,elbow", "--methods", "lbs,dqs", *common)
    else:
        source = tiny_blend if variant == "blend" else "candy_wrapper"
        extra = {"bake": ("--bake",), "bake_blender_binary": ("--bake", "--worker", "blender")}.get(variant, ())
        method = "cor" if variant == "cor" else "dqs"  # every method of render.py, Centers of Rotation too
        result = _bundle("bundle", source, "--method", method, "--frames", "1-12", "--chunk", "4", *common, *extra)
    assert result.returncode == 0, result.stderr
    assert sorted(os.listdir(bundle)) == ["asset_references.yaml", "parameter_values.yaml", "template.yaml"]
    assert not out.exists()                         # the bundle names the output; the job makes it
    checked = _check(bundle / "template.yaml")
    assert checked.returncode == 0, checked.stdout + checked.stderr

    template = _yaml(bundle / "template.yaml")
    assert template["specificationVersion"] == "jobtemplate-2023-09"
    steps = {s["name"]: s for s in template["steps"]}
    for step in steps.values():
        assert step["script"]["actions"]["onRun"]["cancelation"]["mode"] == "NOTIFY_THEN_TERMINATE"
    values = {p["name"]: p["value"] for p in _yaml(bundle / "parameter_values.yaml")["parameterValues"]}
    assets = _yaml(bundle / "asset_references.yaml")["assetReferences"]
    assert assets["outputs"]["directories"] == [str(out)]
    if variant == "regress":
        assert list(steps) == ["Check", "Merge"]
        assert steps["Merge"]["dependencies"] == [{"dependsOn": "Check"}]
        ranges = {p["name"]: p["range"] for p in steps["Check"]["parameterSpace"]["taskParameterDefinitions"]}
        assert ranges == {"Rig": ["candy_wrapper", "elbow"], "Method": ["lbs", "dqs"]}
        return
    assert "TASK_CHUNKING" in template["extensions"]
    frame = steps["Render"]["parameterSpace"]["taskParameterDefinitions"][0]
    assert frame["type"] == "CHUNK[INT]" and frame["chunks"]["rangeConstraint"] == "CONTIGUOUS"
    assert values["Frames"] == "1-12" and values["ChunkSize"] == 4 and values["OutputDir"] == str(out)
    assert steps["Assemble"]["dependencies"] == [{"dependsOn": "Render"}]
    assert "--assemble" in steps["Assemble"]["script"]["actions"]["onRun"]["args"]
    if variant.startswith("bake"):
        assert list(steps) == ["Bake", "Render", "Assemble"]
        assert steps["Render"]["dependencies"] == [{"dependsOn": "Bake"}]
        assert steps["Render"]["script"]["embeddedFiles"][0]["data"] == WORKER.read_text()
    else:
        assert list(steps) == ["Render", "Assemble"]
        expected = str(tiny_blend) if variant == "blend" else "candy_wrapper"
        assert values["Source"] == expected
        assert expected in assets["inputs"]["filenames"][0] or variant == "rig"
        assert ("--skip-existing" in steps["Render"]["script"]["actions"]["onRun"]["args"]) == \
            ("--skip-existing" in _render_options())


@pytest.fixture(scope="module")
def rig_bundle(tmp_path_factory):
    root = tmp_path_factory.mktemp("rig_bundle")
    result = _bundle("bundle", "candy_wrapper", "--frames", "1-12", "--chunk", "4", "--output", root / "out",
                     "--bundle", root / "bundle")
    assert result.returncode == 0, result.stderr
    return root / "bundle"


@needs_openjd
@pytest.mark.parametrize("breakage", ["unknown_field", "bad_cancel_mode", "chunk_without_extension", "spec"])
def test_a_template_with_a_wrong_field_fails_openjd_check(tmp_path, rig_bundle, breakage):
    import yaml

    bundle = rig_bundle
    template = _yaml(bundle / "template.yaml")
    render = template["steps"][0]
    if breakage == "unknown_field":
        render["dependsOn"] = "Assemble"                        # belongs under dependencies:
    elif breakage == "bad_cancel_mode":
        render["script"]["actions"]["onRun"]["cancelation"]["mode"] = "SIGTERM"
    elif breakage == "chunk_without_extension":
        del template["extensions"]
    else:
        template["specificationVersion"] = "jobtemplate-2024-01"
    broken = tmp_path / "broken.yaml"
    broken.write_text(yaml.safe_dump(template, sort_keys=False))
    checked = _check(broken)
    assert checked.returncode != 0, checked.stdout
    assert _check(bundle / "template.yaml").returncode == 0        # the one we wrote still passes


# --- bad parameters fail at bundle time ---------------------------------------------------------

@pytest.mark.parametrize("case", ["missing_blend", "not_blend", "unknown_rig", "backwards", "not_a_range",
                                  "outside_scene", "chunk_0", "output_under_a_file", "output_unwritable",
                                  "bake_compare", "worker_without_bake", "bundle_not_empty", "blend_of_a_rig",
                                  "blend_without_group", "baked_blend_without_group", "method_typo"])
def test_bad_parameters_fail_at_bundle_time_with_one_line(tmp_path, tiny_blend, case):
    source, frames, chunk = "candy_wrapper", "1-12", "4"
    out, bundle, extra = tmp_path / "out", tmp_path / "bundle", ()
    needle = None
    if case == "missing_blend":
        source, needle = str(tmp_path / "nowhere.blend"), "no such .blend file"
    elif case == "not_blend":
        (tmp_path / "text.blend").write_text("not a blend file")
        source, needle = str(tmp_path / "text.blend"), "cannot be opened as a .blend file"
    elif case == "unknown_rig":
        source, needle = "candy_wraper", "not a .blend file nor a sample rig"
    elif case == "backwards":
        frames, needle = "12-1", "ends before it starts"
    elif case == "not_a_range":
        frames, needle = "1-x", "is not a frame range"
    elif case == "outside_scene":
        frames, needle = "30-40", "outside the scene's frame range 1-37"
    elif case == "chunk_0":
        chunk, needle = "0", "--chunk"
    elif case == "output_under_a_file":
        (tmp_path / "file").write_text("")
        out, needle = tmp_path / "file" / "out", "is not a folder"
    elif case == "output_unwritable":
        out, needle = "/proc/dqskin_farm_out", "is not writable"
    elif case == "bake_compare":
        extra, needle = ("--bake", "--method", "compare"), "--bake --method compare"
    elif case == "worker_without_bake":
        extra, needle = ("--worker", "blender"), "--worker blender: only with --bake"
    elif case == "method_typo":  # argparse's own refusal: one line too, no usage block
        extra, needle = ("--method", "corr"), "invalid choice: 'corr'"
    elif case == "blend_of_a_rig":  # the tasks would fail: a sample rig has no Blend Group
        extra, needle = ("--method", "blend"), "the sample rigs have none"
    elif case in ("blend_without_group", "baked_blend_without_group"):
        source, needle = str(tiny_blend), "mesh TinyMesh: --method blend needs a Blend Group"
        extra = ("--method", "blend") + (("--bake",) if case.startswith("baked") else ())
    else:
        bundle.mkdir()
        (bundle / "notes.txt").write_text("mine")
        needle = "is not a job bundle"
    result = _bundle("bundle", source, "--frames", frames, "--chunk", chunk, "--output", out, "--bundle", bundle,
                     *extra)
    _assert_one_line_error(result, needle)
    if case == "bundle_not_empty":
        assert os.listdir(bundle) == ["notes.txt"]
    else:
        assert not bundle.exists()
    assert not [p for p in os.listdir(tmp_path) if ".partial" in p]     # no half-made bundle beside it
    assert not os.path.exists(out)


def test_a_new_bundle_replaces_the_old_one_whole(tmp_path):
    bundle = tmp_path / "bundle"
    for frames in ("1-12", "3-8"):
        result = _bundle("bundle", "candy_wrapper", "--frames", frames, "--chunk", "4",
                         "--output", tmp_path / "out", "--bundle", bundle)
        assert result.returncode == 0, result.stderr
        assert ("replaced the bundle that was there" in result.stdout) == (frames == "3-8"), result.stdout
    values = {p["name"]: p["value"] for p in _yaml(bundle / "parameter_values.yaml")["parameterValues"]}
    assert values["Frames"] == "3-8"
    assert sorted(os.listdir(tmp_path)) == ["bundle"]


def test_run_refuses_a_folder_that_is_not_a_bundle(tmp_path):
    _assert_one_line_error(_bundle("run", tmp_path), "not a job bundle")
    _assert_one_line_error(_bundle("run", tmp_path / "missing"), "no such bundle folder")
    (tmp_path / "template.yaml").write_text("")
    _assert_one_line_error(_bundle("run", tmp_path / "template.yaml"), "is a file; give the bundle folder")


def test_run_refuses_a_logs_folder_it_cannot_write_with_one_line(rig_bundle, tmp_path):
    """It printed "[Errno 2] No such file or directory: '/proc/nope'" and exited 1."""
    _assert_one_line_error(_bundle("run", rig_bundle, "--logs", "/proc/nope"), "--logs: /proc/nope is not writable")
    (tmp_path / "file").write_text("")
    _assert_one_line_error(_bundle("run", rig_bundle, "--logs", tmp_path / "file" / "logs"), "is not a folder")


def test_steps_run_after_what_they_depend_on_and_tasks_are_counted():
    farm = load_script(FARM)
    template = farm.render_template("rig", bake=True, worker="bpy", skip_existing=True)
    template["steps"].reverse()                                  # order in the file does not matter
    assert farm.step_order(template) == ["Bake", "Render", "Assemble"]
    render = next(s for s in template["steps"] if s["name"] == "Render")
    assert farm.task_count(render, {"Frames": "1-12", "ChunkSize": 4}) == 3
    assert farm.task_count(render, {"Frames": "1-13", "ChunkSize": 4}) == 4
    assert farm.task_count(render, {"Frames": "5", "ChunkSize": 4}) == 1
    check = farm.regress_template(["a", "b", "c"], ["lbs", "dqs"])["steps"][0]
    assert farm.task_count(check, {}) == 6
    # a bundle written in another checkout: its scripts folder is mapped to this one
    rules = farm.mapping_rules({"ScriptsDir": "/elsewhere/dqskin/scripts"}, ["/data/shots=/mnt/shots"])
    assert [(r["source_path"], r["destination_path"]) for r in rules["path_mapping_rules"]] == \
        [("/data/shots", "/mnt/shots"), ("/elsewhere/dqskin", str(REPO))]
    assert farm.mapping_rules({"ScriptsDir": str(REPO / "scripts")}, [])["path_mapping_rules"] == []


# --- runs ------------------------------------------------------------------------------------

@pytest.mark.slow
@needs_openjd
def test_chunked_farm_run_matches_a_single_render(tmp_path, single_render):
    out, bundle = tmp_path / "out", tmp_path / "bundle"
    made = _bundle("bundle", "candy_wrapper", "--method", "dqs", "--frames", "1-12", "--chunk", "4",
                   "--output", out, "--bundle", bundle, *SMALL)
    assert made.returncode == 0, made.stderr
    result = _bundle("run", bundle)
    assert result.returncode == 0, result.stdout + result.stderr
    for task in (1, 2, 3):
        assert re.search(rf"\[Render\] task {task}/3 \(Frame=\S+\) started, pid \d+", result.stdout), result.stdout
    log = (bundle / "logs" / "Render.log").read_text()
    assert re.findall(r"Frame\(CHUNK\[INT\]\) = (\S+)", log) == ["1-4", "5-8", "9-12"]
    pids = re.findall(r"Command started as pid: (\d+)", log)
    assert len(set(pids)) == 3                                      # each task its own process
    assert len(re.findall(r"\(scene frame \d+\)", log)) == 12       # render.py's progress, 4 a task
    for frame in FRAMES:
        name = f"frame_{frame:04d}.png"
        assert np.array_equal(_pixels(out / name), _pixels(single_render / name)), name
    assert _pixels(out / "contact_sheet.png").shape[0] > 0
    assert (out / "animation.gif").stat().st_size > 0 or (out / "animation.mp4").stat().st_size > 0
    assert not [p for p in os.listdir(out) if "partial" in p]


@needs_openjd
def test_a_failed_task_fails_the_run_and_is_named(tmp_path, tiny_blend):
    blend = tmp_path / "shot.blend"
    shutil.copy(tiny_blend, blend)
    bundle, out = tmp_path / "bundle", tmp_path / "out"
    made = _bundle("bundle", blend, "--frames", "1-12", "--chunk", "6", "--output", out, "--bundle", bundle,
                   "--method", "lbs", "--resolution", "32x24")
    assert made.returncode == 0, made.stderr
    blend.unlink()                                              # the worker's input is gone
    result = _bundle("run", bundle)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "farm.py: error: step Render failed at task 1 (Frame=1-6)" in result.stderr, result.stderr
    # the task's own reason, not only the log's path
    assert f"render.py: error: {blend}: no such file" in result.stderr, result.stderr
    assert "[Assemble]" not in result.stdout                    # nothing after the failed step


@needs_openjd
def test_a_bundle_for_a_python_this_machine_has_not_says_so(tmp_path, tiny_blend):
    """--python names the workers' Python, which need not exist here: the bundle is written, with a note."""
    made = _bundle("bundle", tiny_blend, "--frames", "1-2", "--chunk", "2", "--output", tmp_path / "out", "--bundle",
                   tmp_path / "bundle", "--method", "lbs", "--python", "/opt/farm/bin/python")
    assert made.returncode == 0, made.stderr
    assert "note: --python /opt/farm/bin/python is not an executable on this machine" in made.stdout
    assert (tmp_path / "bundle" / "template.yaml").is_file()


@pytest.mark.slow
@needs_openjd
def test_a_blend_bundle_bakes_by_the_blend_group_saved_with_the_file(tmp_path, tiny_blend):
    """--method blend on a .blend whose mesh has its Blend Group saved: the bundle is accepted and
    its Bake task (the add-on's bake, without the add-on registered) blends by that group."""
    shot = save_with_blend_group(tiny_blend, tmp_path / "shot.blend")
    bundle, out = tmp_path / "bundle", tmp_path / "out"
    made = _bundle("bundle", shot, "--method", "blend", "--bake", "--frames", "1-4", "--chunk", "4",
                   "--output", out, "--bundle", bundle, "--resolution", "32x24")
    assert made.returncode == 0, made.stderr
    result = _bundle("run", bundle)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "baked TinyMesh: frames 1-4, blend" in (bundle / "logs" / "Bake.log").read_text()
    assert sorted(p.name for p in out.glob("frame_*.png")) == [f"frame_{f:04d}.png" for f in range(1, 5)]


@needs_openjd
def test_path_mapping_finds_the_blend_where_it_is_on_this_machine(tmp_path, tiny_blend):
    submitted = tmp_path / "studio" / "shots"
    submitted.mkdir(parents=True)
    shutil.copy(tiny_blend, submitted / "shot.blend")
    bundle, out = tmp_path / "bundle", tmp_path / "out"
    made = _bundle("bundle", submitted / "shot.blend", "--frames", "1-12", "--chunk", "12", "--output", out,
                   "--bundle", bundle, "--method", "lbs", "--resolution", "32x24")
    assert made.returncode == 0, made.stderr
    here = tmp_path / "mnt" / "shots"
    shutil.move(str(submitted), str(here))                       # this worker mounts it elsewhere
    values = bundle / "parameter_values.yaml"                    # and was written in another checkout
    values.write_text(values.read_text().replace(str(REPO / "scripts"), "/elsewhere/dqskin/scripts"))
    result = _bundle("run", bundle, "--map", f"{submitted}={here}")
    assert result.returncode == 0, result.stdout + result.stderr
    log = (bundle / "logs" / "Render.log").read_text()
    assert f"shot ({here}/shot.blend): " in log                 # Blender opened the mapped path (render.py says)
    assert "-p ScriptsDir=/elsewhere/dqskin/scripts" in log     # given unmapped, yet render.py ran
    assert sorted(p.name for p in out.glob("frame_*.png")) == [f"frame_{f:04d}.png" for f in FRAMES]
    assert (out / "contact_sheet.png").is_file()


@pytest.fixture(scope="module")
def baked_run(tmp_path_factory):
    """A --bake bundle of the candy wrapper run with a poisoned ``dqskin`` first on PYTHONPATH."""
    root = tmp_path_factory.mktemp("baked")
    out, bundle = root / "out", root / "bundle"
    made = _bundle("bundle", "candy_wrapper", "--method", "dqs", "--frames", "1-12", "--chunk", "4", "--bake",
                   "--output", out, "--bundle", bundle, *SMALL)
    assert made.returncode == 0, made.stderr
    marker = _poison(root / "poison")
    result = _bundle("run", bundle, env={"PYTHONPATH": str(root / "poison")})
    return out, bundle, marker, result


@pytest.mark.slow
@needs_openjd
def test_baked_bundle_renders_without_dqskin_on_the_workers(baked_run, single_render):
    out, bundle, marker, result = baked_run
    assert result.returncode == 0, result.stdout + result.stderr
    assert not marker.exists(), marker.read_text()              # no render task imported dqskin
    assert sorted(os.listdir(out / "baked")) == ["baked.blend", "candy_wrapper_mesh.pc2"]
    log = (bundle / "logs" / "Render.log").read_text()
    assert len(set(re.findall(r"Command started as pid: (\d+)", log))) == 3
    assert "render.py" not in log and "farm.py" not in log       # the embedded worker, nothing of ours
    for frame in FRAMES:
        name = f"frame_{frame:04d}.png"
        assert np.array_equal(_pixels(out / name), _pixels(single_render / name)), name
    assert (out / "contact_sheet.png").is_file()


def _start_and_kill(command, after_lines, env=None):
    """Start ``command``, send SIGTERM once ``after_lines`` progress lines are out; returns
    (exit status, output), the process given 20 s to stop."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, **(env or {})}, cwd=REPO)
    seen, output = 0, []
    for line in process.stdout:
        output.append(line)
        if re.search(r"\(scene frame \d+\)", line):
            seen += 1
            if seen == after_lines:
                process.send_signal(signal.SIGTERM)
                break
    try:
        rest, _ = process.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError("the task did not stop within 20 s of SIGTERM")
    return process.returncode, "".join(output) + rest


@pytest.mark.slow
def test_a_cancelled_baked_task_leaves_no_partial_frame_and_a_retry_renders_only_the_rest(baked_run, tmp_path,
                                                                                          single_render):
    out, _, marker, _ = baked_run
    blend = out / "baked" / "baked.blend"
    target = tmp_path / "frames"
    system_tmp = tmp_path / "system_tmp"  # where Blender makes its session folder (blender_XXXXXX)
    system_tmp.mkdir()
    env = {"PYTHONPATH": str(marker.parent), "TMPDIR": str(system_tmp)}
    command = [PYTHON, str(WORKER), "--blend", str(blend), "--frames", "1-12", "--output", str(target),
               "--skip-existing"]
    status, output = _start_and_kill(command, 1, env)
    assert status == 143, output
    kept = sorted(p.name for p in target.iterdir())
    assert not [p for p in kept if "partial" in p], kept
    assert 1 <= len(kept) < 12, output
    rerun = subprocess.run(command, check=False, capture_output=True, text=True, env={**os.environ, **env})
    assert rerun.returncode == 0, rerun.stderr
    kept_again = [int(f) for f in re.findall(r"\(scene frame (\d+)\) kept", rerun.stdout)]
    rendered = [int(f) for f in re.findall(r"\(scene frame (\d+)\) rendered", rerun.stdout)]
    assert [f"frame_{f:04d}.png" for f in kept_again] == kept                  # what was there stays
    assert sorted(kept_again + rendered) == FRAMES                           # only the rest is rendered
    assert not marker.exists()
    # The worker skips Blender's exit, which would remove Blender's session folder: it removes it itself.
    assert not list(system_tmp.glob("blender_*")), "the worker left Blender's temp folder behind"
    for frame in FRAMES:
        name = f"frame_{frame:04d}.png"
        assert np.array_equal(_pixels(target / name), _pixels(single_render / name)), name


@pytest.mark.slow
@needs_openjd
def test_the_worker_keeps_only_frames_that_record_the_baked_settings(baked_run, tmp_path):
    """The worker's --skip-existing kept any frame that decoded: a frame a job of another method left in the
    folder passed for this job's. The bake records its settings in the baked file (Blender's metadata note),
    every frame the worker writes carries them, and a frame of other settings or none is rendered again."""
    load_script(RENDER)                         # puts scripts/ (the batch package) on sys.path
    from batch import frames as bf

    out, _, marker, _ = baked_run
    note = bf.png_note(out / "frame_0001.png")
    assert bf.note_settings(note) == {"source": "candy_wrapper", "method": "dqs", "skinner": "dqskin",
                                      "engine": "workbench", "camera": "auto"}, note
    target = tmp_path / "frames"
    target.mkdir()
    for frame in (1, 2, 3):
        shutil.copy(out / f"frame_{frame:04d}.png", target)
    png_with_note(target / "frame_0002.png", target / "frame_0002.png", note.replace('"dqs"', '"lbs"'))
    png_with_note(target / "frame_0003.png", target / "frame_0003.png", None)
    command = [PYTHON, str(WORKER), "--blend", str(out / "baked" / "baked.blend"), "--frames", "1-3",
               "--output", str(target), "--skip-existing"]
    rerun = subprocess.run(command, check=False, capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(marker.parent)})
    assert rerun.returncode == 0, rerun.stderr
    assert [int(f) for f in re.findall(r"\(scene frame (\d+)\) kept", rerun.stdout)] == [1], rerun.stdout
    assert [int(f) for f in re.findall(r"\(scene frame (\d+)\) rendered", rerun.stdout)] == [2, 3], rerun.stdout
    assert all(bf.png_note(target / f"frame_{f:04d}.png") == note for f in (1, 2, 3))
    assert not marker.exists()


def _values(bundle):
    return {p["name"]: p["value"] for p in _yaml(bundle / "parameter_values.yaml")["parameterValues"]}


@pytest.mark.slow
@needs_openjd
def test_a_cancelled_render_task_leaves_no_partial_frame_and_a_retry_renders_only_the_rest(tmp_path,
                                                                                           single_render):
    """The bundle's own Render task (render.py), cancelled by OpenJD (Ctrl-C of ``openjd run``:
    NOTIFY_THEN_TERMINATE sends SIGTERM), then the job run again: only the missing frames are rendered."""
    out, bundle = tmp_path / "out", tmp_path / "bundle"
    made = _bundle("bundle", "candy_wrapper", "--method", "dqs", "--frames", "1-12", "--chunk", "12",
                   "--output", out, "--bundle", bundle, *SMALL)
    assert made.returncode == 0, made.stderr
    render_args = _yaml(bundle / "template.yaml")["steps"][0]["script"]["actions"]["onRun"]["args"]
    assert "--skip-existing" in render_args and "{{Param.ScriptsDir}}/render.py" in render_args
    command = [OPENJD, "run", str(bundle / "template.yaml"), "--step", "Render", "--no-run-dependencies"]
    for key, value in _values(bundle).items():
        command += ["-p", f"{key}={value}"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output, seen = [], 0
    for line in process.stdout:
        output.append(line)
        if re.search(r"\(scene frame \d+\)", line):
            seen += 1
            if seen == 2:
                process.send_signal(signal.SIGINT)
    process.wait(timeout=60)
    text = "".join(output)
    assert seen >= 2 and process.returncode != 0, text
    assert "exited with code: 143" in text and "render.py: cancelled (SIGTERM)" in text, text
    done = sorted(p.name for p in out.iterdir())
    assert not [p for p in done if "partial" in p], done
    assert 2 <= len(done) < 12, text

    rerun = _bundle("run", bundle)                                 # the job again: Render, Assemble
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    log = (bundle / "logs" / "Render.log").read_text()
    kept = re.search(r"--skip-existing: (\d+) of 12 frames already complete, kept; (\d+) to render", log)
    assert kept and (int(kept[1]), int(kept[2])) == (len(done), 12 - len(done)), log
    rendered = [int(f) for f in re.findall(r"\(scene frame (\d+)\)", log)]
    assert sorted(rendered) == [f for f in FRAMES if f"frame_{f:04d}.png" not in done], log
    for frame in FRAMES:
        name = f"frame_{frame:04d}.png"
        assert np.array_equal(_pixels(out / name), _pixels(single_render / name)), name
    assert (out / "contact_sheet.png").is_file()


def _verdict(stdout):
    found = re.findall(r"(\d+) passed, (\d+) failed", stdout)
    return tuple(map(int, found[-1])) if found else None


@pytest.mark.slow
@needs_openjd
def test_regression_bundle_gives_the_verdicts_of_regress_alone(tmp_path):
    references = tmp_path / "references"
    shutil.copytree(REPO / "tests" / "references", references)
    args = ("--rigs", "candy_wrapper", "--methods", "lbs,dqs", "--references", references)
    for altered in (False, True):
        if altered:                                   # paint over one reference: both must fail
            from PIL import Image

            ref = min((references / "candy_wrapper").glob("dqs_*.png"))
            image = Image.open(ref).convert("RGB")
            image.paste((255, 0, 255), (0, 0, image.width // 2, image.height // 2))
            image.save(ref)
        alone = run_script(REPO / "scripts" / "regress.py", *args, "--output", tmp_path / f"alone{altered}")
        bundle = tmp_path / f"bundle{altered}"
        made = _bundle("bundle-regress", *args, "--output", tmp_path / f"farm{altered}", "--bundle", bundle)
        assert made.returncode == 0, made.stderr
        farmed = _bundle("run", bundle)  # not --verbose: the verdict is stated anyway
        assert (alone.returncode != 0) == altered, alone.stdout
        assert (farmed.returncode != 0) == altered, farmed.stdout + farmed.stderr
        assert _verdict(alone.stdout) == ((5, 1) if altered else (6, 0)), alone.stdout
        assert _verdict(farmed.stdout) == _verdict(alone.stdout), farmed.stdout
        assert re.search(r"^\[Merge\] \d+ passed, \d+ failed", farmed.stdout, re.M), farmed.stdout
        assert not re.search(r"^\[Check\] (\d+ passed|report:)", farmed.stdout, re.M), farmed.stdout  # tasks' own
        assert f"[Merge] report: {tmp_path / f'farm{altered}' / 'report.html'}" in farmed.stdout, farmed.stdout
        assert len(re.findall(r"\[Check\] task \d/2 done", farmed.stdout)) == 2     # failed checks, yet exit 0
        report = (tmp_path / f"farm{altered}" / "report.html").read_text()
        if altered:
            assert "step Merge failed" in farmed.stderr
            key = f"candy_wrapper/{ref.stem}"
            assert f"<tr class='failed'><td><b>{key}</b>" in report
            assert f"<tr class='failed'><td><b>{key}</b>" in (tmp_path / "aloneTrue" / "report.html").read_text()
        else:
            assert "class='failed'" not in report
        for src in re.findall(r"<img src='([^']+)'", report):          # the images the merged report shows
            assert (tmp_path / f"farm{altered}" / src).is_file(), src


def test_the_farm_offers_the_methods_of_the_scripts_it_runs():
    """farm.py's choices are render.py's and regress.py's: a job can farm Centers of Rotation, and a
    farmed regression checks what regress.py checks by default."""
    farm, render = load_script(REPO / "scripts" / "farm.py"), load_script(RENDER)
    regress = load_script(REPO / "scripts" / "regress.py")
    assert set(farm.METHODS) == set(render.build_parser()._option_string_actions["--method"].choices)
    assert farm.REGRESS_METHODS.split(",") == list(regress.DEFAULT_METHODS)
    assert "cor" in farm.BAKE_METHODS


def test_farm_script_has_no_import_of_dqskin_at_module_level():
    """bundle and run work on a submitting machine without Blender: dqskin and bpy are imported
    only inside the steps that need them."""
    code = (f"import runpy, sys; runpy.run_path({str(FARM)!r}, run_name='not_main');"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('bpy', 'dqskin')))")
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("[]"), result.stdout


@pytest.mark.slow
@needs_openjd
def test_openjd_cancel_sends_sigterm_and_the_baked_task_stops_cleanly(baked_run, tmp_path):
    """OpenJD's own cancel (Ctrl-C of ``openjd run``: NOTIFY_THEN_TERMINATE) reaches the task as
    SIGTERM; it stops well inside the 10 s notify period, keeps its finished frames, no partial."""
    import time

    out, bundle, marker, _ = baked_run
    target = tmp_path / "out"
    shutil.copytree(out / "baked", target / "baked")
    values = {p["name"]: p["value"] for p in _yaml(bundle / "parameter_values.yaml")["parameterValues"]}
    values["OutputDir"] = str(target)
    command = [OPENJD, "run", str(bundle / "template.yaml"), "--step", "Render", "--no-run-dependencies"]
    for key, value in values.items():
        command += ["-p", f"{key}={value}"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, "PYTHONPATH": str(marker.parent)})
    output, cancelled = [], None
    for line in process.stdout:
        output.append(line)
        if cancelled is None and re.search(r"frame 1/4 \(scene frame 1\) rendered", line):
            cancelled = time.monotonic()
            process.send_signal(signal.SIGINT)
    process.wait(timeout=60)
    text = "".join(output)
    assert cancelled is not None, text
    assert process.returncode != 0, text
    assert "notify then terminate" in text and "exited with code: 143" in text, text
    assert time.monotonic() - cancelled < 10, text                  # before openjd would kill it
    names = sorted(os.listdir(target))
    assert "frame_0001.png" in names and not [n for n in names if "partial" in n], names
    assert len([n for n in names if n.startswith("frame_")]) < 12


@pytest.mark.parametrize("frames, chunk, summary", [
    ("1-4", "2", "2 render tasks of 2 frames"),
    ("5-5", "4", "1 render task of 1 frame"),            # said "1 render tasks of 4 frames"
    ("1-8", "100", "1 render task of 8 frames"),         # said "of 100 frames"
    ("1-12", "5", "3 render tasks of 4 frames"),          # said "of 5 frames (the last of 2)": OpenJD evens them
    ("1-37", "10", "4 render tasks of 9-10 frames"),      # 1-10, 11-19, 20-28, 29-37
])
def test_the_bundle_summary_counts_what_the_tasks_render(tmp_path, frames, chunk, summary):
    result = _bundle("bundle", "candy_wrapper", "--method", "lbs", "--frames", frames, "--chunk", chunk,
                     "--output", tmp_path / "out", "--bundle", tmp_path / "bundle")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith(summary), result.stdout


def test_a_bundle_of_a_shot_with_a_method_in_its_stack_renders_that_method_by_default(tiny_blend, tmp_path):
    """A shot whose mesh has CoR in its modifier stack, bundled without --method: the bundle rendered
    DQS (the option's default), not what the file shows. Now the stack's method, said on the console;
    a --method other than the stack's is rendered as asked, with a note."""
    shot = save_with_stack(tiny_blend, tmp_path / "shot.blend", "cor")
    common = ("--frames", "1-2", "--chunk", "2", "--output", tmp_path / "out")
    made = _bundle("bundle", shot, *common, "--bundle", tmp_path / "b1")
    assert made.returncode == 0, made.stdout + made.stderr
    assert "method cor, the one in the file's modifier stacks" in made.stdout
    values = {p["name"]: p["value"] for p in _yaml(tmp_path / "b1" / "parameter_values.yaml")["parameterValues"]}
    assert values["Method"] == "cor"
    asked = _bundle("bundle", shot, *common, "--bundle", tmp_path / "b2", "--method", "dqs")
    assert asked.returncode == 0, asked.stdout + asked.stderr
    assert "hold TinyMesh cor; rendering dqs as asked" in asked.stdout
    values = {p["name"]: p["value"] for p in _yaml(tmp_path / "b2" / "parameter_values.yaml")["parameterValues"]}
    assert values["Method"] == "dqs"
    plain = _bundle("bundle", tiny_blend, *common, "--bundle", tmp_path / "b3")  # no stack: DQS, as before
    assert plain.returncode == 0, plain.stdout + plain.stderr
    values = {p["name"]: p["value"] for p in _yaml(tmp_path / "b3" / "parameter_values.yaml")["parameterValues"]}
    assert values["Method"] == "dqs" and "modifier stacks" not in plain.stdout


def test_ctrl_c_inside_a_blender_handler_stops_a_bundle_with_one_line_and_130(bpy, capsys):
    """Ctrl+C while ``bundle`` loaded the .blend sometimes wrote the bundle anyway, status 0 (a probe): the
    KeyboardInterrupt landed in a handler of the file, where Blender swallowed it. The bundle commands
    run under the scripts' cancel guard: a SIGINT raised inside a handler is deferred, then stops the
    command with one line and 130."""
    import time

    farm = load_script(FARM)

    def handler(scene, depsgraph=None):
        os.kill(os.getpid(), signal.SIGINT)    # handled at the next bytecode: inside this handler
        time.sleep(0.01)

    def command(args):
        bpy.context.scene.frame_set(2)         # returns with the signal deferred
        time.sleep(2.0)                        # the watchdog's next SIGINT lands here
        return 0

    class Args:
        command = "bundle"

    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # (a suite in a shell's background ignores it)
    bpy.app.handlers.frame_change_post.append(handler)
    try:
        status = farm._cancellable(command, Args())
    finally:
        bpy.app.handlers.frame_change_post.remove(handler)
        signal.signal(signal.SIGINT, before)
    assert status == 130
    err = capsys.readouterr().err
    assert "farm.py: bundle cancelled (SIGINT); a bundle is only ever put in place whole" in err, err
    assert "KeyboardInterrupt" not in err
