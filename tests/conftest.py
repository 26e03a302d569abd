"""Shared test fixtures.

Tests that need Blender import the real bpy (Blender 5.0 as a module) through the
``bpy`` fixture; nothing is mocked. Each such test starts from an empty scene.
"""
import os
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


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a long real run (OpenJD jobs, many frames); deselect with -m 'not slow'")
