# SPDX-License-Identifier: GPL-3.0-or-later
"""The modal bake in a real Blender window (Debian's Blender 3.4 under Xvfb): progress, Esc cancels.

Headless bpy has no event loop, so ``dqskin.bake('INVOKE_DEFAULT')`` cannot run modally
there. This test starts a real Blender GUI with ``--enable-event-simulate``, invokes the bake
from a timer (the window's event loop then drives its own timer), presses Esc with
``Window.event_simulate`` half-way, and checks that nothing is left (and that Esc on a
re-bake over a finished cache keeps that cache as it was). Skipped, with the reason,
when ``blender`` or ``xvfb-run`` is not on the PATH.
"""
import json
import pathlib
import shutil
import subprocess
import textwrap

import pytest

ADDON = pathlib.Path(__file__).resolve().parents[1] / "addon"
MARKER = "DQSKIN_MODAL "

DRIVER = textwrap.dedent('''
    import json, os, sys
    import bpy
    sys.path.insert(0, {addon!r})
    import dqskin
    dqskin.register()
    from dqskin.blender import sample_rigs
    from dqskin.core import pc2

    OUT = {out!r}
    state = {{"step": 0, "seen": {{}}}}

    def emit(event, **data):
        print({marker!r} + json.dumps(dict(event=event, **data)), flush=True)

    def window_area():
        window = bpy.context.window_manager.windows[0]
        area = max((a for a in window.screen.areas), key=lambda a: a.width * a.height)
        region = next(r for r in area.regions if r.type == 'WINDOW')
        return window, area, region

    def invoke(**kw):
        window, area, region = window_area()
        with bpy.context.temp_override(window=window, area=area, region=region):
            return sorted(bpy.ops.dqskin.bake('INVOKE_DEFAULT', **kw))

    def copies():
        return sorted(o.name for o in bpy.data.objects if " DQS " in o.name)

    def esc():
        window, _, _ = window_area()
        window.event_simulate(type='ESC', value='PRESS')
        window.event_simulate(type='ESC', value='RELEASE')

    def run():
        step = state["step"]
        state["step"] += 1
        scene = bpy.context.scene
        if step == 0:
            for obj in list(bpy.data.objects):
                bpy.data.objects.remove(obj)
            rig = sample_rigs.build("candy_wrapper")
            bpy.context.view_layer.objects.active = rig["mesh"]
            scene.frame_set(5)
            emit("invoked", target="SHAPE_KEYS", meshes=len(bpy.data.meshes), actions=len(bpy.data.actions),
                 result=invoke(target='SHAPE_KEYS', frame_start=1, frame_end=3000))
            return 0.4
        if step == 1:
            copy = [o for o in bpy.data.objects if o.name.endswith("DQS shape keys")]
            keys = len(copy[0].data.shape_keys.key_blocks) if copy else 0
            emit("running", keys=keys)
            esc()
            return 0.5
        if step == 2:
            emit("cancelled", copies=copies(), frame=scene.frame_current,
                 meshes=len(bpy.data.meshes), actions=len(bpy.data.actions))
            emit("invoked", target="PC2", result=invoke(target='PC2', frame_start=1, frame_end=20000,
                 filepath=os.path.join(OUT, "cancel.pc2")))
            return 0.3
        if step == 3:
            emit("running", file=os.path.exists(os.path.join(OUT, "cancel.pc2.partial")))
            esc()
            return 0.5
        if step == 4:
            emit("cancelled", copies=copies(), files=sorted(os.listdir(OUT)), frame=scene.frame_current)
            emit("invoked", target="PC2", result=invoke(target='PC2', frame_start=1, frame_end=37,
                 filepath=os.path.join(OUT, "done.pc2")))
            return 0.2
        if "finished" not in state["seen"]:
            if step < 60 and not copies():
                return 0.2
            samples = pc2.read(os.path.join(OUT, "done.pc2"))[0].shape if copies() else None
            emit("finished", copies=copies(), samples=list(samples) if samples else None,
                 frame=scene.frame_current)
            state["seen"]["finished"] = step
            # Re-bake over the finished cache and press Esc: the first cache must survive.
            with open(os.path.join(OUT, "done.pc2"), "rb") as f:
                state["done"] = f.read()
            emit("invoked", target="PC2", result=invoke(target='PC2', frame_start=1, frame_end=20000,
                 filepath=os.path.join(OUT, "done.pc2")))
            return 0.3
        if step == state["seen"]["finished"] + 1:
            esc()
            return 0.5
        with open(os.path.join(OUT, "done.pc2"), "rb") as f:
            same = f.read() == state["done"]
        emit("cancelled", copies=copies(), same=same, files=sorted(os.listdir(OUT)))
        bpy.ops.wm.quit_blender()
        return None

    bpy.app.timers.register(run, first_interval=1.0)
''')


@pytest.mark.skipif(shutil.which("blender") is None or shutil.which("xvfb-run") is None,
                    reason="needs Blender (apt-get install blender) and xvfb-run (apt-get install xvfb)")
def test_modal_bake_shows_progress_and_esc_cancels(tmp_path):
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER.format(addon=str(ADDON), out=str(tmp_path), marker=MARKER))
    run = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 1280x800x24", "blender", "--factory-startup",
         "--enable-event-simulate", "--python", str(driver)],
        capture_output=True, text=True, timeout=240,
    )
    events = [json.loads(line[len(MARKER):]) for line in run.stdout.splitlines() if line.startswith(MARKER)]
    log = run.stdout[-3000:] + run.stderr[-3000:]
    assert "Traceback" not in log, log
    assert [e["event"] for e in events] == [
        "invoked", "running", "cancelled", "invoked", "running", "cancelled", "invoked", "finished",
        "invoked", "cancelled",
    ], log
    inv1, run1, can1, inv2, run2, can2, inv3, fin, inv4, can4 = events
    assert inv1["result"] == inv2["result"] == inv3["result"] == inv4["result"] == ["RUNNING_MODAL"]
    assert 1 < run1["keys"] < 3001            # part-way: some shape keys made, not all
    assert can1 == dict(event="cancelled", copies=[], frame=5, meshes=inv1["meshes"], actions=inv1["actions"])
    assert run2["file"] is True               # the cache file is being written ...
    assert can2["files"] == ["driver.py"] and can2["copies"] == [] and can2["frame"] == 5   # ... and removed
    assert fin["copies"] == ["candy_wrapper_mesh DQS cache"] and fin["samples"] == [37, 674, 3]
    assert fin["frame"] == 5
    # Esc on a re-bake over done.pc2: the finished cache is byte-identical and its copy is kept.
    assert can4 == dict(event="cancelled", copies=["candy_wrapper_mesh DQS cache"], same=True,
                        files=["done.pc2", "driver.py"])
