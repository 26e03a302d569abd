# SPDX-License-Identifier: GPL-3.0-or-later
"""The pose bridge on the pre-4.4 action API (``Action.fcurves``), in a real older Blender.

bpy 5.0 has only slotted, layered actions, so the legacy branch of dqskin.blender.actions is
run here in the system Blender binary when it is older than 4.4 (Debian's 3.4 has the same
action API as 4.2 and 4.3). Skipped when there is no such binary.
"""
import shutil
import subprocess

import pytest

ADDON = __import__("pathlib").Path(__file__).resolve().parents[1] / "addon"
BLENDER = shutil.which("blender")

SCRIPT = r"""
import sys
sys.path.insert(0, {addon!r})
import bpy, numpy as np
bpy.ops.wm.read_factory_settings(use_empty=True)
if hasattr(bpy.types.Action, "slots"):
    print("RESULT skip: this Blender has slotted actions")
    raise SystemExit(0)
import dqskin, dqskin.pose as P
from dqskin.blender import actions as A, sample_rigs
def seed(mode="QUATERNION"):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig = sample_rigs.build("seed_orbit", rotation_mode=mode)["armature"]
    bpy.context.view_layer.objects.active = rig
    return rig
for mode in ("QUATERNION", "XYZ", "AXIS_ANGLE"):
    rig = seed(mode)
    act = rig.animation_data.action
    before = A.fcurve_points(act)
    bpy.context.scene.frame_set(6)
    blender6 = np.array(rig.pose.bones["root"].head)
    new = P.sclerp_action(rig, act, range(1, 12), assign=True)
    heads = []
    for f in range(1, 12):
        bpy.context.scene.frame_set(f)
        heads.append(np.array(rig.pose.bones["root"].head))
    after = A.fcurve_points(act)
    same = before.keys() == after.keys() and all(
        np.array_equal(a, b) for k in before for a, b in zip(before[k][:3], after[k][:3]))
    print("RESULT", mode, np.abs(blender6).max() < 1e-5, np.abs(heads[5] - (0, 2, 0)).max() < 1e-5,
          np.abs(np.linalg.norm(heads, axis=1) - 2).max() < 1e-5, same, len(new.fcurves) > 0)
rig = seed()
dqskin.register()
bpy.ops.object.mode_set(mode="POSE")
rig.pose.bones[0].bone.select = True
bpy.context.scene.frame_set(3)
bpy.ops.dqskin.slerp_pose(factor=0.5)
bpy.context.view_layer.update()
print("RESULT slerp_pose", np.abs(np.array(rig.pose.bones[0].head) - (0, 2, 0)).max() < 1e-5)
print("RESULT bake_screw", bpy.ops.dqskin.bake_screw(bones="ALL") == {{"FINISHED"}})
try:
    bpy.ops.dqskin.bake_screw(use_action_range=False, frame_start=5, frame_end=1)
    print("RESULT report False")
except RuntimeError as ex:
    print("RESULT report", "seed_orbit_armature: frame range 5 to 1 is empty" in str(ex))
dqskin.unregister()
"""


@pytest.mark.skipif(BLENDER is None, reason="no system Blender binary")
def test_legacy_action_fcurves_in_an_older_blender(tmp_path):
    script = tmp_path / "legacy.py"
    script.write_text(SCRIPT.format(addon=str(ADDON)))
    run = subprocess.run([BLENDER, "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(script)],
                         capture_output=True, text=True, timeout=300)
    results = [line.split()[1:] for line in run.stdout.splitlines() if line.startswith("RESULT")]
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    if results and results[0][0] == "skip:":
        pytest.skip(" ".join(results[0]))
    assert results == [
        ["QUATERNION", "True", "True", "True", "True", "True"],
        ["XYZ", "True", "True", "True", "True", "True"],
        ["AXIS_ANGLE", "True", "True", "True", "True", "True"],
        ["slerp_pose", "True"],
        ["bake_screw", "True"],
        ["report", "True"],
    ], run.stdout[-3000:]
