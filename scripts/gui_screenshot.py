#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Screenshot the add-on in a real Blender window: Debian's Blender 3.4 under Xvfb.

What it does, as a user would:

1. builds ``dist/dqskin-<version>-legacy.zip`` (or takes ``--zip``);
2. makes an isolated Blender user folder (``BLENDER_USER_RESOURCES``) whose preferences
   only turn the splash screen off;
3. starts ``Xvfb`` and ``blender`` in it, which then (this same file, run inside Blender):
   installs the zip with Preferences > Add-ons > Install (``preferences.addon_install``),
   enables ``dqskin``, adds the sample rig (``dqskin.add_sample_rig``), binds it, compares
   LBS with DQS (``dqskin.compare``) at the middle frame of the twist, opens the
   3D View sidebar on the "DQ Skin" tab (simulated clicks on the tab strip: 3.4 has no API
   for it), and saves a screenshot of the whole window
   (``screen.screenshot``);
4. opens Preferences > Add-ons on DQ Skin and saves a screenshot of that window too
   (``<output>_preferences.png``: the add-on preferences as Blender 3.4 draws them);
5. crops the sidebar into ``<output>_sidebar.png``, stops Blender and Xvfb.

Blender prints one ``DQSKIN_GUI {json}`` line per step; the last lines of this script say
what was written. Needs ``apt-get install -y blender xvfb python3-numpy``.

Usage::

    .venv/bin/python scripts/gui_screenshot.py [--output out/gui/dqskin_gui.png]
        [--zip dist/dqskin-0.1.0-legacy.zip] [--blender blender] [--size 1920x1080]

Exit status 0 when the screenshot was saved with the add-on registered and its tab shown.
"""
import json
import os
import sys

MARKER = "DQSKIN_GUI "


# --------------------------------------------------------------------------------------
# Inside Blender (3.4+): run with ``blender --python gui_screenshot.py -- --driver JSON``
# --------------------------------------------------------------------------------------

def driver_main(settings):
    """Schedule the GUI steps on timers, so that each runs with a live window."""
    import bpy

    state = {"step": 0, "tab_tries": 0, "drawn": False, "settings": settings}

    def emit(event, **data):
        print(MARKER + json.dumps(dict(event=event, **data)), flush=True)

    def window_parts():
        window = bpy.context.window_manager.windows[0]
        area = max((a for a in window.screen.areas if a.type == 'VIEW_3D'),
                   key=lambda a: a.width * a.height)
        region = next(r for r in area.regions if r.type == 'WINDOW')
        sidebar = next(r for r in area.regions if r.type == 'UI')
        return window, area, region, sidebar

    def override():
        window, area, region, _ = window_parts()
        return bpy.context.temp_override(window=window, screen=window.screen, area=area, region=region)

    def install():
        import addon_utils

        with override():
            result = bpy.ops.preferences.addon_install(filepath=settings["zip"])
        emit("installed", result=sorted(result), blender=bpy.app.version_string)
        with override():
            result = bpy.ops.preferences.addon_enable(module="dqskin")
        module = sys.modules.get("dqskin")
        enabled = addon_utils.check("dqskin")[1]
        if not enabled or module is None:
            emit("enable_failed", result=sorted(result))
            return finish(ok=False)
        ui = sys.modules["dqskin.ui"]
        emit("registered", module=module.__name__, file=module.__file__,
             version=getattr(module, "__version__", "?"),
             classes=[item.__name__ for kind, item in ui._registered if kind == "class"])
        return 0.2

    def scene():
        context = bpy.context
        for obj in list(context.scene.objects):
            if obj.type == 'MESH' and obj.name.startswith("Cube"):
                bpy.data.objects.remove(obj)
        if not hasattr(bpy.ops.dqskin, "add_sample_rig"):
            emit("no_sample_rig", message="dqskin.add_sample_rig is not registered: "
                 "the screenshot shows the DQ Skin tab without the sample rig")
            return 0.2
        before = set(bpy.data.objects)
        with override():
            try:
                result = bpy.ops.dqskin.add_sample_rig()
            except RuntimeError as ex:
                emit("sample_rig_failed", message=str(ex).strip())
                return 0.2
        new = [obj for obj in bpy.data.objects if obj not in before]
        emit("sample_rig", result=sorted(result), objects=sorted(obj.name for obj in new))
        meshes = [obj for obj in new if obj.type == 'MESH'
                  and any(m.type == 'ARMATURE' for m in obj.modifiers)]
        if meshes:
            mesh = meshes[0]
            for obj in context.view_layer.objects:
                obj.select_set(obj == mesh)
            context.view_layer.objects.active = mesh
            if hasattr(bpy.ops.dqskin, "bind"):
                with override():
                    try:
                        emit("bind", result=sorted(bpy.ops.dqskin.bind()))
                    except RuntimeError as ex:
                        emit("bind_failed", message=str(ex).strip())
            scene = context.scene
            scene.frame_set((scene.frame_start + scene.frame_end) // 2)
            if hasattr(bpy.ops.dqskin, "compare"):
                # Side by side LBS and DQS with the heat map: what the panel's numbers describe.
                with override():
                    try:
                        emit("compare", result=sorted(bpy.ops.dqskin.compare()))
                    except RuntimeError as ex:
                        emit("compare_failed", message=str(ex).strip())
                # Show colour attributes in Solid mode, as a user would to see the heat map
                # ('VERTEX' is called "Attribute" in the 3.x UI, 'ATTRIBUTE' from 4.x).
                shading = window_parts()[1].spaces.active.shading
                for color_type in ('ATTRIBUTE', 'VERTEX'):
                    try:
                        shading.color_type = color_type
                        break
                    except TypeError:
                        pass
            # Frame what the add-on made (not the default camera and light), keep the mesh active.
            for obj in context.view_layer.objects:
                obj.select_set(obj not in before or obj == mesh)
            with override():
                bpy.ops.view3d.view_selected()
            for obj in context.view_layer.objects:
                obj.select_set(obj == mesh)
            context.view_layer.objects.active = mesh
        return 0.2

    def open_sidebar():
        _, area, _, _ = window_parts()
        area.spaces.active.show_region_ui = True
        area.tag_redraw()
        # Learn when the "DQ Skin" tab is the active one: its main panel only draws then.
        panel = getattr(bpy.types, "VIEW3D_PT_dqskin", None)
        if panel is None:
            emit("no_panel", message="VIEW3D_PT_dqskin is not registered")
            return finish(ok=False)
        panel.append(mark_drawn)
        return 0.5

    def mark_drawn(self, context):
        state["drawn"] = True

    def switch_tab():
        """Click down the sidebar's tab strip until the "DQ Skin" tab is the active one.

        Blender 3.4 has no API to pick a sidebar tab (``Region.active_panel_category`` is
        4.2+), so this does what a user does, with simulated events: a click on each
        position of the vertical tab strip, until the main panel reports that it drew.
        """
        window, area, _, sidebar = window_parts()
        if state["drawn"]:
            emit("tab_active", clicks=state["tab_tries"])
            window.event_simulate(type='MOUSEMOVE', value='NOTHING', x=area.x + 40, y=area.y + 40)
            return 1.0
        if not hasattr(window, "event_simulate"):
            emit("tab_not_found", message="start Blender with --enable-event-simulate")
            return 0.5
        scale = bpy.context.preferences.system.ui_scale
        x = sidebar.x + sidebar.width - int(10 * scale)
        y = sidebar.y + sidebar.height - int((8 + 12 * state["tab_tries"]) * scale)
        if y < sidebar.y:
            emit("tab_not_found", clicks=state["tab_tries"])
            return 0.5
        state["tab_tries"] += 1
        window.event_simulate(type='MOUSEMOVE', value='NOTHING', x=x, y=y)
        window.event_simulate(type='LEFTMOUSE', value='PRESS', x=x, y=y)
        window.event_simulate(type='LEFTMOUSE', value='RELEASE', x=x, y=y)
        state["drawn"] = False
        area.tag_redraw()
        state["step"] -= 1  # run this step again
        return 0.3

    def screenshot():
        window, area, _, sidebar = window_parts()
        panel = getattr(bpy.types, "VIEW3D_PT_dqskin", None)
        if panel is not None:
            panel.remove(mark_drawn)
        with bpy.context.temp_override(window=window, screen=window.screen, area=area):
            bpy.ops.screen.screenshot(filepath=settings["output"])
        emit("screenshot", path=settings["output"], tab_active=state["drawn"],
             window=[window.width, window.height],
             sidebar=[sidebar.x, sidebar.y, sidebar.width, sidebar.height])
        return 0.2

    def open_preferences():
        """Preferences > Add-ons, filtered to DQ Skin and expanded: draws the add-on preferences."""
        prefs = bpy.context.preferences
        prefs.active_section = 'ADDONS'
        bpy.context.window_manager.addon_search = "DQ Skin"
        with override():
            bpy.ops.preferences.addon_expand(module="dqskin")
            bpy.ops.screen.userpref_show()
        return 1.5

    def preferences_screenshot():
        windows = bpy.context.window_manager.windows
        if len(windows) < 2:
            emit("preferences_failed", message="the Preferences window did not open")
            return finish(ok=state["drawn"])
        window = windows[-1]
        area = window.screen.areas[0]
        with bpy.context.temp_override(window=window, screen=window.screen, area=area):
            bpy.ops.screen.screenshot(filepath=settings["preferences_output"])
        emit("preferences_screenshot", path=settings["preferences_output"],
             window=[window.width, window.height])
        return finish(ok=state["drawn"])

    def finish(ok):
        emit("done", ok=ok)
        bpy.app.timers.register(lambda: bpy.ops.wm.quit_blender() and None, first_interval=0.2)
        return None

    steps = (install, scene, open_sidebar, switch_tab, screenshot, open_preferences,
             preferences_screenshot)

    def run_next():
        index = state["step"]
        state["step"] += 1
        try:
            return steps[index]()
        except Exception:
            import traceback

            emit("error", step=steps[index].__name__, traceback=traceback.format_exc())
            return finish(ok=False)

    bpy.app.timers.register(run_next, first_interval=1.0, persistent=True)


# --------------------------------------------------------------------------------------
# Outside Blender: Xvfb, the user folder, Blender, the crop
# --------------------------------------------------------------------------------------

PREPARE_PREFERENCES = """
import bpy, sys
prefs = bpy.context.preferences
prefs.view.show_splash = False
prefs.filepaths.temporary_directory = sys.argv[-1]
bpy.ops.wm.save_userpref()
"""


def start_xvfb(width, height):
    """Start Xvfb on a free display; returns (process, ":N")."""
    import subprocess

    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write_fd), "-screen", "0", "{}x{}x24".format(width, height),
         "-nolisten", "tcp"],
        pass_fds=(write_fd,), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.close(write_fd)
    with os.fdopen(read_fd) as pipe:
        number = pipe.readline().strip()
    if not number:
        proc.kill()
        raise RuntimeError("Xvfb did not start: {}".format(proc.stderr.read().decode(errors="replace")))
    return proc, ":" + number


def crop_sidebar(screenshot, sidebar, window, output):
    """Cut the sidebar out of the window screenshot (Blender's y axis points up)."""
    try:
        from PIL import Image
    except ImportError:
        return None
    x, y, width, height = sidebar
    with Image.open(screenshot) as image:
        scale = image.width / window[0]
        top = image.height - (y + height) * scale
        box = (int(x * scale), int(top), int((x + width) * scale), int(top + height * scale))
        image.crop(box).save(output)
    return output


def host_main(argv):
    import argparse
    import pathlib
    import shutil
    import subprocess
    import tempfile

    repo = pathlib.Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", type=pathlib.Path, default=repo / "out" / "gui" / "dqskin_gui.png")
    parser.add_argument("--zip", type=pathlib.Path, help="legacy zip (default: build it)")
    parser.add_argument("--blender", default="blender", help="Blender executable (default: blender)")
    parser.add_argument("--size", default="1920x1080", help="window size (default: 1920x1080)")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds before giving up")
    args = parser.parse_args(argv)

    blender = shutil.which(args.blender)
    missing = [name for name, path in (("blender", blender), ("Xvfb", shutil.which("Xvfb"))) if not path]
    if missing:
        print("gui_screenshot: error: {} not on PATH; install with "
              "apt-get install -y blender xvfb python3-numpy".format(" and ".join(missing)), file=sys.stderr)
        return 1
    width, height = (int(v) for v in args.size.lower().split("x"))
    output = args.output.resolve()
    output.parent.mkdir(parents=True, exist_ok=True)
    if output.exists():
        output.unlink()

    with tempfile.TemporaryDirectory(prefix="dqskin-gui-") as tmp:
        tmp = pathlib.Path(tmp)
        if args.zip is None:
            sys.path.insert(0, str(repo / "scripts"))
            import build_addon

            try:
                _, legacy_zip, _ = build_addon.build(tmp / "dist")
            except build_addon.BuildError as ex:
                print("gui_screenshot: error: building the add-on: {}".format(ex), file=sys.stderr)
                return 1
        else:
            legacy_zip = args.zip.resolve()
        user_dir = tmp / "user"
        (tmp / "blender_tmp").mkdir()
        env = dict(os.environ, BLENDER_USER_RESOURCES=str(user_dir))
        env.pop("PYTHONPATH", None)
        env.pop("PYTHONHOME", None)
        subprocess.run([blender, "-b", "--factory-startup", "--python-expr", PREPARE_PREFERENCES,
                        "--", str(tmp / "blender_tmp")],
                       env=env, capture_output=True, text=True, timeout=120, check=True)

        xvfb, display = start_xvfb(width, height)
        settings = {"zip": str(legacy_zip), "output": str(output),
                    "preferences_output": str(output.with_name(output.stem + "_preferences.png"))}
        command = [blender, "--window-geometry", "0", "0", str(width), str(height),
                   "--enable-event-simulate", "--python", str(pathlib.Path(__file__).resolve()),
                   "--", "--driver", json.dumps(settings)]
        try:
            proc = subprocess.run(command, env=dict(env, DISPLAY=display), capture_output=True,
                                  text=True, timeout=args.timeout)
            stdout, stderr, code = proc.stdout, proc.stderr, proc.returncode
        except subprocess.TimeoutExpired as ex:
            stdout = (ex.stdout or b"").decode(errors="replace") if isinstance(ex.stdout, bytes) else (ex.stdout or "")
            stderr = (ex.stderr or b"").decode(errors="replace") if isinstance(ex.stderr, bytes) else (ex.stderr or "")
            code = "timeout after {:.0f} s".format(args.timeout)
        finally:
            xvfb.terminate()
            xvfb.wait(timeout=10)

    events = [json.loads(line[len(MARKER):]) for line in stdout.splitlines() if line.startswith(MARKER)]
    log = output.with_suffix(".log")
    log.write_text("$ {}\n--- stdout\n{}\n--- stderr\n{}\n".format(" ".join(command), stdout, stderr))
    for event in events:
        print("blender: {}".format(json.dumps(event)))
    shot = next((e for e in events if e["event"] == "screenshot"), None)
    registered = any(e["event"] == "registered" for e in events)
    if shot is None or not output.is_file():
        print("gui_screenshot: error: no screenshot (blender exit {}); see {}".format(code, log), file=sys.stderr)
        return 1
    crop = crop_sidebar(output, shot["sidebar"], shot["window"], output.with_name(output.stem + "_sidebar.png"))
    print("wrote {}".format(output))
    if crop:
        print("wrote {}".format(crop))
    prefs_shot = next((e for e in events if e["event"] == "preferences_screenshot"), None)
    if prefs_shot and os.path.isfile(prefs_shot["path"]):
        print("wrote {}".format(prefs_shot["path"]))
    print("wrote {}".format(log))
    if not registered or not shot["tab_active"]:
        print("gui_screenshot: error: add-on registered: {}, DQ Skin tab shown: {}".format(
            registered, shot["tab_active"]), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    if "--driver" in sys.argv:
        driver_main(json.loads(sys.argv[sys.argv.index("--driver") + 1]))
    else:
        import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
        _exit.run(host_main, sys.argv[1:])
