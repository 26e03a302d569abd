# SPDX-License-Identifier: GPL-3.0-or-later
"""Shared test fixtures.

Tests that need Blender import the real bpy (Blender 5.0 as a module) through the
``bpy`` fixture; nothing is mocked. Each such test starts from an empty scene.
"""
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_RIGS = REPO.parent / "shared" / "rigs"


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
# Blender versions: the suite runs under bpy 5.0 (`make test`) and 4.2 / 4.5 (`make test-compat`).
# --------------------------------------------------------------------------------------------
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
    session = getattr(config, "_dqskin_session", None)
    if session is None:
        return
    helper = _load_exit_helper()
    if helper.skips_teardown():
        helper.exit(int(session.exitstatus))


def pytest_sessionstart(session):
    session.config._dqskin_session = session
