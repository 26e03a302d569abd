# SPDX-License-Identifier: GPL-3.0-or-later
"""Every script exits with its own status, 0 and non-zero, under each supported bpy version.

A batch job that enabled the add-on is the hard case: bpy 4.2 crashes (SIGSEGV, status 139) in the
interpreter's teardown once a property with ``update=`` was registered, so each script here runs
after ``dqskin.register()`` in the same process, as a user's job would (scripts/_exit.py avoids it).

Versions: the suite's own bpy always; the others through their venvs (``.venv`` 5.0, ``.venv-4.2``,
``.venv-4.5``, made by ``make test-compat``), skipped with the reason when a venv is absent. Under
``make test-compat`` (``DQSKIN_COMPAT_SUITE=1``) each version's suite checks only its own version,
so no script runs twice.
"""
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
VENVS = {(5, 0): REPO / ".venv", (4, 2): REPO / ".venv-4.2", (4, 5): REPO / ".venv-4.5"}

# Registers the add-on (as an enabled add-on would be), then runs the script as __main__.
LAUNCHER = r"""
import runpy, sys
sys.path[:0] = [{addon!r}, {scripts!r}]
import dqskin
dqskin.register()
sys.argv = [{script!r}] + sys.argv[1:]
runpy.run_path({script!r}, run_name="__main__")
"""

# (script, arguments, expected status); "{tmp}" is the test's folder.
CASES = [
    ("render.py", ["candy_wrapper", "--method", "lbs", "--frames", "1-1", "--resolution", "32x24",
                   "--no-sheet", "--no-animation", "--output", "{tmp}/render"], 0),
    ("render.py", ["{tmp}/missing.blend"], 2),
    ("regress.py", ["--geometry-only", "--rigs", "candy_wrapper", "--methods", "dqs", "--frames-per-rig", "1",
                    "--output", "{tmp}/regress"], 0),
    ("regress.py", ["--geometry-only", "--rigs", "no_such_rig", "--output", "{tmp}/regress"], 2),
    ("demo.py", ["--angles", "90", "--out", "{tmp}/demo"], 0),
    ("demo.py", ["--angles", "270", "--out", "{tmp}/demo"], 2),
    ("build_addon.py", ["--dist", "{tmp}/dist"], 0),
    ("build_addon.py", ["--no-such-option"], 2),
    ("farm.py", ["bundle", "candy_wrapper", "--method", "lbs", "--frames", "1-4", "--chunk", "2",
                 "--output", "{tmp}/farm_out", "--bundle", "{tmp}/bundle"], 0),
    ("farm.py", ["bundle", "candy_wrapper", "--method", "lbs", "--frames", "1-4", "--chunk", "0",
                 "--output", "{tmp}/farm_out", "--bundle", "{tmp}/bundle"], 2),
    ("gui_screenshot.py", ["--output", "{tmp}/gui.png"], 0),
    ("gui_screenshot.py", ["--blender", "{tmp}/no-blender", "--output", "{tmp}/gui.png"], 1),
    ("bench_skinning.py", ["--sizes", "-5"], 2),  # (it ran the whole heavy benchmark: a probe)
]


def _running_version():
    import bpy

    return tuple(bpy.app.version[:2])


def _python_for(version):
    """The interpreter for ``version``, or pytest.skip with the reason."""
    running = _running_version()
    if version == running:
        return sys.executable
    if os.environ.get("DQSKIN_COMPAT_SUITE"):
        pytest.skip(f"make test-compat: bpy {version[0]}.{version[1]} is checked by its own suite")
    python = VENVS[version] / "bin" / "python"
    if not python.exists():
        pytest.skip(f"no {VENVS[version].name} here (make test-compat creates it)")
    return str(python)


def _run(python, args, cwd, timeout=600, **extra_env):
    env = dict(os.environ, PYTHONPATH=str(REPO / "addon"), **extra_env)
    return subprocess.run([python, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


VERSION_IDS = [f"{major}.{minor}" for major, minor in VENVS]


@pytest.mark.parametrize("version", list(VENVS), ids=VERSION_IDS)
@pytest.mark.parametrize("script, args, status", CASES,
                         ids=[f"{case[0]}-{'ok' if case[2] == 0 else 'error'}" for case in CASES])
def test_script_exits_with_its_own_status_after_registering(version, script, args, status, tmp_path):
    if script == "gui_screenshot.py" and status == 0 and not (shutil.which("blender") and shutil.which("Xvfb")):
        pytest.skip("needs Blender and Xvfb on PATH (apt-get install -y blender xvfb python3-numpy)")
    python = _python_for(version)
    launcher = tmp_path / "launch.py"
    launcher.write_text(LAUNCHER.format(addon=str(REPO / "addon"), scripts=str(SCRIPTS), script=str(SCRIPTS / script)))
    system_tmp = tmp_path / "system_tmp"  # where Blender makes its session folder (blender_XXXXXX)
    system_tmp.mkdir()
    result = _run(python, [str(launcher), *(a.format(tmp=tmp_path) for a in args)], tmp_path, TMPDIR=str(system_tmp))
    assert result.returncode == status, f"{script} {args}: status {result.returncode}\n{result.stdout}\n{result.stderr}"
    assert "Traceback" not in result.stderr, result.stderr
    # Blender's exit removes its session folder; where _exit skips that exit (4.2, 4.5) it removes it itself.
    assert not list(system_tmp.glob("blender_*")), f"{script} left Blender's temp folder behind"
    if status == 0 and script == "render.py":
        assert (tmp_path / "render" / "frame_0001.png").stat().st_size > 0
    if status == 0 and script == "regress.py":
        assert result.stdout.strip().splitlines()[-1].startswith("1 passed, 0 failed"), result.stdout
    if status == 0 and script == "build_addon.py":
        assert len(list((tmp_path / "dist").glob("dqskin-*.zip"))) == 2


@pytest.mark.parametrize("version", list(VENVS), ids=VERSION_IDS)
def test_the_teardown_crash_is_real_where_the_helper_avoids_it(version, tmp_path):
    """Without scripts/_exit.py: register + unregister + a plain exit. 4.2's teardown crashes (so the
    tests above would see 139 without the helper); 4.5 and 5.0 exit 0, and the helper leaves them alone."""
    python = _python_for(version)
    plain = "import dqskin; dqskin.register(); dqskin.unregister(); print('done', flush=True)"
    result = _run(python, ["-c", plain], tmp_path, timeout=300)
    sys.path.insert(0, str(SCRIPTS))
    try:
        import _exit
    finally:
        sys.path.remove(str(SCRIPTS))
    assert result.stdout.strip() == "done", result.stderr
    if _exit.teardown_crashes(version):
        assert result.returncode == -11, f"bpy {version}: the teardown no longer crashes: drop the workaround?"
    else:
        assert result.returncode == 0, result.stderr


BINARY_LAUNCHER = r"""
import runpy, sys
sys.path[:0] = [{addon!r}, {scripts!r}]
import dqskin
dqskin.register()
runpy.run_path({script!r}, run_name="__main__")
"""


@pytest.mark.parametrize("script, args, status", [case for case in CASES if case[0] in ("render.py", "regress.py")],
                         ids=[f"{case[0]}-{'ok' if case[2] == 0 else 'error'}" for case in CASES[:4]])
def test_scripts_exit_with_their_own_status_in_a_blender_binary(script, args, status, tmp_path):
    """render.py and regress.py also run as ``blender -b --python script -- ARGS`` (Debian: 3.4)."""
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no 'blender' binary on PATH (apt-get install -y blender python3-numpy)")
    launcher = tmp_path / "launch.py"
    launcher.write_text(BINARY_LAUNCHER.format(addon=str(REPO / "addon"), scripts=str(SCRIPTS),
                                               script=str(SCRIPTS / script)))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    result = subprocess.run([blender, "-b", "--factory-startup", "--python", str(launcher), "--",
                             *(a.format(tmp=tmp_path) for a in args)],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == status, f"{script} {args}: status {result.returncode}\n{result.stdout}\n{result.stderr}"
    assert "Traceback" not in result.stderr, result.stderr


# --- the suite's fresh_process mark (conftest.py, blender_compat.GLTF_IMPORT) ------------------------
@pytest.mark.fresh_process(versions=tuple(VENVS))
def test_a_fresh_process_test_runs_in_a_child_of_its_own():
    """Under every version it names, the marked test runs in a child pytest (the parent only waits)."""
    assert os.environ.get("DQSKIN_FRESH_PROCESS_CHILD") == "1"
    if os.environ.get("DQSKIN_FRESH_PROCESS_PROBE_FAILS"):
        pytest.fail("the probe failed as asked")


def test_a_failure_in_the_fresh_process_fails_the_parent_with_the_childs_output():
    node = "tests/test_versions.py::test_a_fresh_process_test_runs_in_a_child_of_its_own"
    env = dict(os.environ, DQSKIN_FRESH_PROCESS_PROBE_FAILS="1")
    env.pop("DQSKIN_FRESH_PROCESS_CHILD", None)
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", node], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "in a fresh process (status 1)" in proc.stdout and "the probe failed as asked" in proc.stdout, proc.stdout


# --- tests/run_by_file.py: the compat suites' one process per file --------------------------------
_PASSES = "def test_one():\n    pass\n\ndef test_two():\n    pass\n"
_FAILS = "def test_fails():\n    assert False, 'failed as asked'\n"
# Dies of SIGSEGV the first time (as bpy 4.2 does late in a long process), passes when run again.
_CRASHES_ONCE = """import os, pathlib, signal
def test_crashes_once():
    mark = pathlib.Path(__file__).with_suffix('.crashed')
    if not mark.exists():
        mark.write_text('')
        os.kill(os.getpid(), signal.SIGSEGV)
"""
_ALWAYS_CRASHES = "import os, signal\ndef test_crashes():\n    os.kill(os.getpid(), signal.SIGSEGV)\n"


def _run_by_file(folder, files):
    for name, text in files.items():
        (folder / name).write_text(text)
    proc = subprocess.run([sys.executable, str(REPO / "tests" / "run_by_file.py"), "-q"], capture_output=True,
                          text=True, timeout=600, cwd=folder, env=dict(os.environ, DQSKIN_RUN_BY_FILE=str(folder)))
    return proc.returncode, proc.stdout + proc.stderr


def test_run_by_file_runs_each_file_in_its_own_process_and_sums_them_up(tmp_path):
    status, out = _run_by_file(tmp_path, {"test_a.py": _PASSES, "test_b.py": _PASSES.replace("two", "three")})
    assert status == 0, out
    assert "2 files, one process each" in out and "4 passed in the files that passed" in out, out


def test_run_by_file_runs_a_crashed_file_again_once_and_says_so(tmp_path):
    status, out = _run_by_file(tmp_path, {"test_a.py": _PASSES, "test_crash.py": _CRASHES_ONCE})
    assert status == 0, out
    assert "test_crash.py's process died of SIGSEGV; running the file again" in out, out
    assert "run again after a crash: test_crash.py" in out and "3 passed" in out, out


def test_run_by_file_fails_on_a_failure_or_a_second_crash_and_still_runs_every_file(tmp_path):
    status, out = _run_by_file(tmp_path, {"test_a_fails.py": _FAILS, "test_b_crashes.py": _ALWAYS_CRASHES,
                                          "test_c.py": _PASSES})
    assert status == 1, out
    assert out.count("running the file again") == 1, out  # a plain failure is not run again
    assert "did not pass: test_a_fails.py (" in out and "test_b_crashes.py (its process died of SIGSEGV twice)" in out
    assert "2 passed in the files that passed" in out, out


# Fails until its sibling has run; the sibling then dies of SIGSEGV: a second run would pass both.
_FAILS_THEN_CRASHES = """import os, pathlib, signal
MARK = pathlib.Path(__file__).with_suffix('.ran')
def test_a_fails_the_first_time():
    assert MARK.exists(), 'failed before the crash'
def test_b_crashes_the_first_time():
    if not MARK.exists():
        MARK.write_text('')
        os.kill(os.getpid(), signal.SIGSEGV)
"""


def test_run_by_file_keeps_a_failure_that_came_before_a_crash(tmp_path):
    """The run after a crash passed, and a test that had failed before the crash was forgotten (a review):
    each child records its failures as they happen, and the file fails with them."""
    status, out = _run_by_file(tmp_path, {"test_flaky.py": _FAILS_THEN_CRASHES})
    assert status == 1, out
    assert "running the file again" in out and "2 passed" in out, out  # (the second run did pass)
    assert ("did not pass: test_flaky.py (failed before its process died: "
            "test_flaky.py::test_a_fails_the_first_time)") in out, out
