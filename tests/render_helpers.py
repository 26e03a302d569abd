# SPDX-License-Identifier: GPL-3.0-or-later
"""Helpers of tests/test_render.py and tests/test_regress.py: a tiny rig saved as .blend, script runs.

The rig is built in a subprocess (real bpy, nothing mocked) so that the test process's own bpy
state is left alone: two bones along +X, a 9-ring cylinder weighted across the joint, an Armature
modifier (Preserve Volume off) and an action twisting the second bone 0 -> 162 degrees over
frames 1-12.
"""
import os
import pathlib
import shutil
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
PYTHON = sys.executable
RENDER = REPO / "scripts" / "render.py"
REGRESS = REPO / "scripts" / "regress.py"

_BUILD = r'''
import math, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.frame_start, scene.frame_end = 1, 12
kind, path, moved = sys.argv[-3], sys.argv[-2], float(sys.argv[-1])
if kind == "cube":                          # a .blend without any armature-skinned mesh
    me = bpy.data.meshes.new("Cube")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    scene.collection.objects.link(bpy.data.objects.new("Cube", me))
    bpy.ops.wm.save_as_mainfile(filepath=path)
    raise SystemExit(0)
arm_data = bpy.data.armatures.new("TinyArm")
arm = bpy.data.objects.new("TinyArm", arm_data)
scene.collection.objects.link(arm)
bpy.context.view_layer.objects.active = arm
bpy.ops.object.mode_set(mode="EDIT")
b1 = arm_data.edit_bones.new("b1"); b1.head = (0, 0, 0); b1.tail = (1, 0, 0)
b2 = arm_data.edit_bones.new("b2"); b2.head = (1, 0, 0); b2.tail = (2, 0, 0); b2.parent = b1
bpy.ops.object.mode_set(mode="OBJECT")
rings, seg = 9, 12
verts = [(2.0 * i / (rings - 1), 0.3 * math.cos(2 * math.pi * j / seg), 0.3 * math.sin(2 * math.pi * j / seg))
         for i in range(rings) for j in range(seg)]
faces = [(i * seg + j, i * seg + (j + 1) % seg, (i + 1) * seg + (j + 1) % seg, (i + 1) * seg + j)
         for i in range(rings - 1) for j in range(seg)]
faces += [tuple(reversed(range(seg))), tuple((rings - 1) * seg + j for j in range(seg))]
me = bpy.data.meshes.new("TinyMesh"); me.from_pydata(verts, [], faces); me.update()
me.vertices[5 * seg].co.z += moved           # "move a vertex" for the geometry regression
obj = bpy.data.objects.new("TinyMesh", me); scene.collection.objects.link(obj)
g1 = obj.vertex_groups.new(name="b1"); g2 = obj.vertex_groups.new(name="b2")
for v in me.vertices:
    w = min(max(v.co.x - 0.5, 0.0), 1.0)
    g1.add([v.index], 1.0 - w, "REPLACE"); g2.add([v.index], w, "REPLACE")
mod = obj.modifiers.new("Armature", "ARMATURE"); mod.object = arm
pb = arm.pose.bones["b2"]; pb.rotation_mode = "XYZ"
pb.rotation_euler = (0, 0, 0); pb.keyframe_insert("rotation_euler", frame=1)
pb.rotation_euler = (0, math.pi * 0.9, 0); pb.keyframe_insert("rotation_euler", frame=12)
bpy.ops.wm.save_as_mainfile(filepath=path)
'''


def load_script(path):
    """Import a script of scripts/ as a module (its functions, without running main)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(pathlib.Path(path).stem + "_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_SET_BLEND_GROUP = """
import os, sys
import bpy
import dqskin
dqskin.register()
bpy.ops.wm.open_mainfile(filepath=sys.argv[-3])
bpy.data.objects["TinyMesh"].dqskin.blend_group = sys.argv[-1]
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-2])
sys.stdout.flush()
os._exit(0)  # bpy 4.2 crashes at exit after a property with an update callback was registered
"""


def save_with_blend_group(source, path, group="b2"):
    """The tiny rig of ``source`` saved to ``path`` with the add-on's Blend Group of TinyMesh set (by
    the registered add-on, as a user saves it)."""
    subprocess.run([PYTHON, "-c", _SET_BLEND_GROUP, str(source), str(path), group], check=True,
                   capture_output=True, timeout=120)
    return pathlib.Path(path)


_APPLY_TO_STACK = """
import os, sys
import bpy
import dqskin
from dqskin.blender import stack
dqskin.register()
bpy.ops.wm.open_mainfile(filepath=sys.argv[-3])
stack.apply_to_stack(bpy.data.objects["TinyMesh"], sys.argv[-1])
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-2])
sys.stdout.flush()
os._exit(0)  # bpy 4.2 crashes at exit after a property with an update callback was registered
"""


def save_with_stack(source, path, method="cor"):
    """The tiny rig of ``source`` saved to ``path`` with ``method`` in TinyMesh's modifier stack
    (``dqskin.blender.stack.apply_to_stack``, as Apply to Stack leaves it)."""
    subprocess.run([PYTHON, "-c", _APPLY_TO_STACK, str(source), str(path), method], check=True,
                   capture_output=True, timeout=300)
    return pathlib.Path(path)


def build_blend(path, kind="tiny", moved=0.0):
    """Save the tiny rig (``kind="tiny"``) or a skin-less scene (``"cube"``) to ``path``."""
    subprocess.run([PYTHON, "-c", _BUILD, kind, str(path), repr(float(moved))], check=True,
                   capture_output=True, timeout=120)
    return pathlib.Path(path)


def run_script(script, *args, env=None, timeout=300):
    """Run a script with the test's Python; returns the CompletedProcess (text output).

    ``DQSKIN_TEST_UPDATE`` is cleared unless ``env`` sets it: a test decides itself whether
    its run blesses references, whatever the outer environment says.
    """
    full_env = {**os.environ, "DQSKIN_TEST_UPDATE": "", **(env or {})}
    return subprocess.run([PYTHON, str(script), *map(str, args)], capture_output=True, text=True,
                          env=full_env, timeout=timeout, cwd=REPO)


def bridge_available():
    """True when dqskin's preview bridge (skinner "dqskin") can be imported."""
    try:
        import dqskin.blender.preview  # noqa: F401
    except ImportError:
        return False
    return True


def tiny_tmpfs(folder, size, read_only=False):
    """Mount a tmpfs of ``size`` (e.g. ``"24k"``) on the new ``folder`` (``read_only``: mounted read-only,
    which root cannot write either, unlike a chmod); returns a callable that unmounts it. Skips the test
    without root or mount rights."""
    import pytest

    folder.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("a tiny tmpfs needs root")
    options = f"size={size}" + (",ro" if read_only else "")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)],
                          capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    return lambda: subprocess.run(["umount", str(folder)], check=False)


def png_with_note(source, target, note):
    """Copy the PNG ``source`` to ``target`` with its metadata note ("Note" tEXt chunk) replaced by
    ``note``, or removed when ``note`` is None: a frame as another run, or another program, left it."""
    import struct
    import zlib

    data = pathlib.Path(source).read_bytes()
    out, pos = [data[:8]], 8
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        chunk = data[pos:pos + 12 + length]
        pos += 12 + length
        if kind == b"tEXt" and data[pos - 4 - length:pos - 4].startswith(b"Note\0"):
            if note is None:
                continue
            body = b"tEXt" + b"Note\0" + note.encode("latin-1")
            chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body))
        out.append(chunk)
    pathlib.Path(target).write_bytes(b"".join(out))
