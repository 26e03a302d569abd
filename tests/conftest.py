# SPDX-License-Identifier: GPL-3.0-or-later
"""Shared test fixtures.

Tests that need Blender import the real bpy (Blender 5.0 as a module) through the
``bpy`` fixture; nothing is mocked. Each such test starts from an empty scene.
"""
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture
def bpy():
    """The real bpy module, with an empty factory scene.

    A plain import, not importorskip: bpy is a pinned requirement, and a bpy that fails to
    import must fail the suite rather than let it pass with everything skipped.
    """
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


# --------------------------------------------------------------------------------------------
# Real glTF characters, imported once a session by Blender's own importer in a child process
# --------------------------------------------------------------------------------------------
#: The glTF characters in git (CC BY 4.0, Cesium): the figure is a sample rig, the simple one test data.
GLTF_CHARACTERS = {"RiggedFigure.gltf": REPO / "sample_rigs", "RiggedSimple.gltf": REPO / "tests" / "data"}

_IMPORT_GLTF = """
import os, sys
import bpy
source, target = sys.argv[-2:]
bpy.ops.wm.read_factory_settings(use_empty=True)
ok = bpy.ops.import_scene.gltf(filepath=source) == {"FINISHED"}
ok = ok and bpy.ops.wm.save_as_mainfile(filepath=target) == {"FINISHED"}
sys.stdout.flush()
os._exit(0 if ok else 3)
"""


@pytest.fixture(scope="session")
def gltf_character(tmp_path_factory):
    """``gltf_character(filename)``: a .blend of that glTF character as Blender's importer makes it,
    for the bpy under test; a test opens it with ``bpy.ops.wm.open_mainfile``.

    The import runs once a session, in a child process of the same Python. bpy 4.2.23's importer
    crashed once (SIGSEGV at ``context.window.scene = ...`` in its ``create_bones``) late in a
    long test process, and 450 imports in a fresh process did not; a crash there took the whole
    suite with it. In a child a crash is that child's: it is retried once, and a second failure
    fails the test with the child's output.
    """
    folder = tmp_path_factory.mktemp("gltf_characters")
    made = {}

    def get(filename):
        if filename not in made:
            source, target = GLTF_CHARACTERS[filename] / filename, folder / (filename + ".blend")
            for _ in range(2):
                proc = subprocess.run([sys.executable, "-c", _IMPORT_GLTF, str(source), str(target)],
                                      capture_output=True, text=True, timeout=600, env=os.environ.copy())
                if proc.returncode == 0 and target.is_file():
                    break
            else:
                pytest.fail(f"Blender's glTF importer failed on {filename} twice (status {proc.returncode}):\n"
                            + proc.stdout[-2000:] + proc.stderr[-2000:])
            made[filename] = target
        return made[filename]

    return get


# --------------------------------------------------------------------------------------------
# Blender versions: the suite runs under bpy 5.0 (`make test`) and 4.2 / 4.5 (`make test-compat`).
# --------------------------------------------------------------------------------------------
# A test marked ``fresh_process`` (blender_compat.GLTF_IMPORT) runs alone in a fresh pytest process under the
# versions the mark names.
_FRESH_CHILD = "DQSKIN_FRESH_PROCESS_CHILD"


def _fresh_process_wanted(item):
    mark = item.get_closest_marker("fresh_process")
    return (mark is not None and not os.environ.get(_FRESH_CHILD)
            and blender_version() in {tuple(v) for v in mark.kwargs.get("versions", ())})


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """A ``fresh_process`` test under a version it names: run that one test in a child pytest of the
    same Python (the repository's pytest configuration; the parent's own command-line options are not
    passed on), and pass, skip or fail with it. A child killed by a signal (the importer's crash) is
    retried once; a second failure fails with the child's output. (The parent has set up the test's
    fixtures already: keep the mark to tests whose fixtures are cheap.)"""
    if not _fresh_process_wanted(pyfuncitem):
        return None
    env = dict(os.environ, **{_FRESH_CHILD: "1"})
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", pyfuncitem.nodeid]
    for _ in range(2):
        proc = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        if proc.returncode >= 0 and proc.returncode != 139:  # not killed by a signal (139: SIGSEGV via a shell)
            break
    if proc.returncode != 0:
        pytest.fail(f"in a fresh process (status {proc.returncode}):\n" + proc.stdout[-4000:] + proc.stderr[-2000:],
                    pytrace=False)
    summary = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    if " skipped" in summary and " passed" not in summary:
        pytest.skip(f"skipped in a fresh process: {summary}")
    return True


def blender_version():
    """(major, minor) of the bpy that the suite runs under."""
    import bpy

    return tuple(bpy.app.version[:2])


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "blender(min=None, max=None, reason=''): the test needs a Blender version in [min, max] "
        "((major, minor) tuples, both inclusive); skipped with the reason under other versions")
    config.addinivalue_line("markers", "slow: a long real run (OpenJD jobs, many frames); deselect with -m 'not slow'")
    config.addinivalue_line(
        "markers",
        "fresh_process(versions=(), reason=''): under the Blender versions listed ((major, minor) tuples) the test "
        "runs alone in a fresh pytest process (see blender_compat.GLTF_IMPORT)")
    _give_children_a_temp_folder(config)


def _give_children_a_temp_folder(config):
    """The suite's child processes (bpy scripts, Blender binaries) get a TMPDIR of the session's own,
    removed at its end: a child that a test kills (SIGTERM, a timeout) or that leaves with
    ``os._exit`` cannot leave Blender's session folder (``blender_XXXXXX``) in the system's temp folder.
    This process keeps its own temp folder (pytest's ``tmp_path`` stays where pytest keeps it)."""
    import shutil
    import tempfile

    tempfile.gettempdir()  # fixed for this process before TMPDIR changes
    folder = tempfile.mkdtemp(prefix="dqskin-tests-")
    previous = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = folder

    def restore():
        if previous is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = previous
        shutil.rmtree(folder, ignore_errors=True)

    config._dqskin_restore_tmpdir = restore


def pytest_collection_modifyitems(config, items):
    marked = [item for item in items if item.get_closest_marker("blender") is not None]
    if not marked:
        return
    version = blender_version()
    for item in marked:
        mark = item.get_closest_marker("blender")
        low, high = mark.kwargs.get("min"), mark.kwargs.get("max")
        if (low is None or version >= tuple(low)) and (high is None or version <= tuple(high)):
            continue
        low_text, high_text = (".".join(map(str, bound)) if bound else None for bound in (low, high))
        span = (f"{low_text} to {high_text}" if low and high else f"{low_text} or newer" if low
                else f"{high_text} or older")
        why = mark.kwargs.get("reason", "")
        item.add_marker(pytest.mark.skip(
            reason=f"needs Blender {span}, this is {version[0]}.{version[1]}" + (f": {why}" if why else "")))


def _load_exit_helper():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_dqskin_scripts_exit", REPO / "scripts" / "_exit.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """bpy 4.2 crashes (SIGSEGV, status 139) in the interpreter's teardown once the add-on was
    registered, and bpy 4.5 hangs there once Rigify generated a rig, after every test has passed.
    Under those versions only, leave with pytest's own status once the report is written and
    flushed, skipping that teardown (see scripts/_exit.py)."""
    restore = getattr(config, "_dqskin_restore_tmpdir", None)
    if restore is not None:
        restore()
    session = getattr(config, "_dqskin_session", None)
    if session is None:
        return
    helper = _load_exit_helper()
    if helper.skips_teardown():
        helper.exit(int(session.exitstatus))


def pytest_sessionstart(session):
    session.config._dqskin_session = session
