# SPDX-License-Identifier: GPL-3.0-or-later
"""The layering rule: dqskin.core works in a plain Python with numpy alone.

Each core module is imported in a fresh interpreter in which bpy, mathutils, bmesh and trimesh
cannot be imported, so that an accidental dependency fails here and not in a user's pipeline.
"""
import pathlib
import subprocess
import sys

import pytest

CORE = pathlib.Path(__file__).resolve().parents[1] / "addon" / "dqskin" / "core"
MODULES = sorted(p.stem for p in CORE.glob("*.py") if p.stem != "__init__")

BLOCK = """
import sys
for name in ("bpy", "mathutils", "bmesh", "trimesh", "bpy_extras"):
    sys.modules[name] = None  # makes `import name` raise ImportError
import importlib
importlib.import_module(sys.argv[1])
import dqskin
assert "bpy" not in sys.modules or sys.modules["bpy"] is None
"""


def test_core_has_modules():
    assert {"motor", "skinning", "interpolation", "metrics", "meshes"} <= set(MODULES)


@pytest.mark.parametrize("module", ["dqskin"] + [f"dqskin.core.{m}" for m in MODULES])
def test_imports_without_blender_or_trimesh(module):
    result = subprocess.run([sys.executable, "-c", BLOCK, module], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
