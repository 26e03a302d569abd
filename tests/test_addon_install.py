# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the add-on zips and install them the way a Blender user does, both ways.

- as an extension (``bl_ext.user_default.dqskin``) from ``dist/dqskin-<version>.zip``,
- as a legacy add-on (``dqskin``) from ``dist/dqskin-<version>-legacy.zip``,

each in a fresh user folder (``BLENDER_USER_RESOURCES`` set before ``import bpy``, so in a
subprocess). The subprocess is this file run as a script (``--probe``); it prints one JSON
line with what it saw, and the tests assert on that. Each probe:

1. snapshots what is registered (bpy.types names, bpy.app.handlers, RNA properties of the
   ID types, menu/panel/header draw functions, add-on keymap items);
2. installs and enables the zip, checks the module name, where it was loaded from, and the
   add-on preferences under that name;
3. runs every operator the add-on registered, on an empty scene and on the sample rig (mesh
   active, armature active, armature in Pose Mode): each
   must finish, cancel, refuse in ``poll()`` or report an error, and never raise a Python
   traceback (stderr is checked for tracebacks too);
4. disables it and compares with the snapshot, enables it again and runs the operators
   again, then uninstalls it and compares once more.

The operator list is read from what the add-on registered, so new operators are picked up
without editing this file.
"""
import json
import os
import pathlib
import subprocess
import sys
import zipfile

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE_DIR = REPO / "addon" / "dqskin"
PROBE_MARKER = "DQSKIN_PROBE_RESULT "
PROBE_TIMEOUT = 600
# The one Python traceback the probe accepts, and only from Blender's own operator.
BLENDER_REMOVE_REDRAW_BUG = "context.area.tag_redraw()"

# --------------------------------------------------------------------------------------
# The probe (runs inside a subprocess with an isolated Blender user folder)
# --------------------------------------------------------------------------------------

# ID types whose RNA properties the add-on might extend (PointerProperty and the like).
SNAPSHOT_RNA_TYPES = (
    "Object", "Mesh", "Armature", "Scene", "WindowManager", "Action", "Bone", "PoseBone",
    "Collection", "Material", "ViewLayer", "Screen",
)


def _function_name(fn):
    return "{}.{}".format(getattr(fn, "__module__", "?"), getattr(fn, "__qualname__", repr(fn)))


def snapshot(bpy):
    """Everything an add-on can leave behind, as plain JSON-able data."""
    types = sorted(dir(bpy.types))
    handlers = {}
    for name in dir(bpy.app.handlers):
        value = getattr(bpy.app.handlers, name)
        if isinstance(value, list):
            handlers[name] = [_function_name(fn) for fn in value]
    rna = {}
    for name in SNAPSHOT_RNA_TYPES:
        cls = getattr(bpy.types, name)
        rna[name] = sorted(prop.identifier for prop in cls.bl_rna.properties)
        rna[name + " (python attrs)"] = sorted(a for a in vars(cls) if not a.startswith("__"))
    draw_funcs = {}
    for name in types:
        cls = getattr(bpy.types, name, None)
        if not isinstance(cls, type):
            continue
        if not issubclass(cls, (bpy.types.Menu, bpy.types.Panel, bpy.types.Header)):
            continue
        # Menu.append() turns draw into a list that keeps the class's own draw first, and
        # remove() leaves that list behind: only the functions other than that one count.
        funcs = getattr(getattr(cls, "draw", None), "_draw_funcs", None) or ()
        extra = [_function_name(fn) for fn in funcs
                 if getattr(fn, "__qualname__", "") != name + ".draw"]
        if extra:
            draw_funcs[name] = extra
    keymaps = {}
    keyconfig = bpy.context.window_manager.keyconfigs.addon
    if keyconfig is not None:
        for km in keyconfig.keymaps:
            items = [kmi.idname for kmi in km.keymap_items]
            if items:
                keymaps[km.name] = items
    operators = sorted(dir(getattr(bpy.ops, "dqskin")))
    return {"types": types, "handlers": handlers, "rna": rna, "draw_funcs": draw_funcs,
            "keymaps": keymaps, "dqskin_operators": operators}


def snapshot_diff(before, after):
    """Human-readable differences between two snapshots (empty when equal)."""
    problems = []
    for key in before:
        a, b = before[key], after[key]
        if a == b:
            continue
        if isinstance(a, list):
            added = sorted(set(b) - set(a))
            removed = sorted(set(a) - set(b))
            problems.append("{}: added {} removed {}".format(key, added, removed))
        else:
            for sub in sorted(set(a) | set(b)):
                if a.get(sub) != b.get(sub):
                    problems.append("{}[{}]: {} -> {}".format(key, sub, a.get(sub), b.get(sub)))
    return problems


def addon_functions(module_name):
    """(name, function) for every function and method defined in the add-on's modules.

    ``bpy.app.timers`` cannot be listed, only asked about a function: these are the
    candidates a leftover timer would be.
    """
    import inspect

    found = []
    for name, module in sorted(sys.modules.items()):
        if module is None or not (name == module_name or name.startswith(module_name + ".")):
            continue
        for attr, value in vars(module).items():
            if inspect.isfunction(value) and value.__module__ == name:
                found.append(("{}.{}".format(name, attr), value))
            elif inspect.isclass(value) and value.__module__ == name:
                for method_name, method in vars(value).items():
                    if inspect.isfunction(method):
                        found.append(("{}.{}.{}".format(name, attr, method_name), method))
    return found


def build_fallback_rig(bpy):
    """A two-bone armature with a weighted cylinder, when the add-on has no sample rig yet."""
    import bmesh

    scene = bpy.context.scene
    arm_data = bpy.data.armatures.new("ProbeRig")
    arm = bpy.data.objects.new("ProbeRig", arm_data)
    scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode='EDIT')
    lower = arm_data.edit_bones.new("lower")
    lower.head, lower.tail = (0, 0, 0), (0, 0, 1)
    upper = arm_data.edit_bones.new("upper")
    upper.head, upper.tail = (0, 0, 1), (0, 0, 2)
    upper.parent = lower
    upper.use_connect = True
    bpy.ops.object.mode_set(mode='OBJECT')

    mesh = bpy.data.meshes.new("ProbeSkin")
    bm = bmesh.new()
    bmesh.ops.create_cone(bm, cap_ends=True, segments=8, radius1=0.3, radius2=0.3, depth=2.0)
    bmesh.ops.translate(bm, verts=bm.verts, vec=(0, 0, 1))
    bmesh.ops.subdivide_edges(bm, edges=[e for e in bm.edges if abs(e.verts[0].co.z - e.verts[1].co.z) > 0.5],
                              cuts=5, use_grid_fill=True)
    bm.to_mesh(mesh)
    bm.free()
    skin = bpy.data.objects.new("ProbeSkin", mesh)
    scene.collection.objects.link(skin)
    groups = {name: skin.vertex_groups.new(name=name) for name in ("lower", "upper")}
    for v in mesh.vertices:
        w_upper = min(max((v.co.z - 0.5), 0.0), 1.0)
        groups["upper"].add([v.index], w_upper, 'REPLACE')
        groups["lower"].add([v.index], 1.0 - w_upper, 'REPLACE')
    skin.parent = arm
    modifier = skin.modifiers.new("Armature", 'ARMATURE')
    modifier.object = arm
    arm.pose.bones["upper"].rotation_mode = 'XYZ'
    arm.pose.bones["upper"].rotation_euler = (0, 0, 0)
    arm.pose.bones["upper"].keyframe_insert("rotation_euler", frame=1)
    arm.pose.bones["upper"].rotation_euler = (0, 3.14159, 0)
    arm.pose.bones["upper"].keyframe_insert("rotation_euler", frame=3)
    return arm, skin


def add_rig(bpy, ops_names, notes):
    """The sample rig, made the way a user would (``dqskin.add_sample_rig``) when it exists."""
    before = set(bpy.data.objects)
    if "add_sample_rig" in ops_names:
        result = bpy.ops.dqskin.add_sample_rig()
        if result != {'FINISHED'}:
            raise AssertionError("dqskin.add_sample_rig returned {}".format(result))
        new = set(bpy.data.objects) - before
        arms = [o for o in new if o.type == 'ARMATURE']
        meshes = [o for o in new if o.type == 'MESH' and any(m.type == 'ARMATURE' for m in o.modifiers)]
        if not arms or not meshes:
            raise AssertionError("dqskin.add_sample_rig added {} but no armature with a skinned mesh"
                                 .format(sorted(o.name for o in new)))
        return arms[0], meshes[0]
    notes.append("no dqskin.add_sample_rig operator: used the probe's own two-bone rig")
    return build_fallback_rig(bpy)


def operator_classes(bpy, ui_module):
    """The operator classes the add-on registered, in registration order."""
    return [item for kind, item in ui_module._registered
            if kind == "class" and issubclass(item, bpy.types.Operator)]


def op_path(cls):
    """``DQSKIN_OT_bind`` or ``dqskin.bind`` -> ("dqskin", "bind")."""
    idname = cls.bl_idname
    if "_OT_" in idname:
        category, _, name = idname.partition("_OT_")
        return category.lower(), name
    category, _, name = idname.partition(".")
    return category, name


def call_operator(bpy, cls):
    """Run one operator; returns (outcome, detail). outcome 'traceback' is the only failure."""
    category, name = op_path(cls)
    op = getattr(getattr(bpy.ops, category), name)
    # Operators without execute() (modal-only) can only be invoked; in the background there
    # is no window, which Blender refuses cleanly ("Invalid operator call").
    context = 'EXEC_DEFAULT' if hasattr(cls, "execute") else 'INVOKE_DEFAULT'
    try:
        result = op(context)
    except RuntimeError as ex:
        text = str(ex)
        if "Traceback" in text or "Python:" in text:
            return "traceback", text
        if "poll()" in text:
            return "poll refused", text.strip()
        return "reported error", text.strip()
    except Exception as ex:  # a TypeError from bpy.ops itself, say
        return "traceback", "{}: {}".format(type(ex).__name__, ex)
    return "returned " + "|".join(sorted(result)), context


def run_operators(bpy, ui_module, label, notes, workdir):
    """Every add-on operator on an empty scene, then on the sample rig with mesh/armature active."""
    runs = []
    classes = operator_classes(bpy, ui_module)
    names = {op_path(cls)[1] for cls in classes}

    def clear_scene():
        for obj in list(bpy.data.objects):
            bpy.data.objects.remove(obj)

    clear_scene()
    for cls in classes:
        runs.append((label, "empty scene", cls.bl_idname) + call_operator(bpy, cls))
        clear_scene()

    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    # Saved, so that '//' paths (the default cache folder) resolve inside the temp folder.
    bpy.ops.wm.save_as_mainfile(filepath=os.path.join(workdir, "probe_{}.blend".format(label)))
    rig = None
    for cls in classes:
        if op_path(cls)[1] == "add_sample_rig":
            continue
        try:
            alive = rig is not None and all(o.name in bpy.data.objects for o in rig)
        except ReferenceError:
            alive = False
        if not alive:
            rig = add_rig(bpy, names, notes)
        arm, mesh = rig
        for active, mode in ((mesh, 'OBJECT'), (arm, 'OBJECT'), (arm, 'POSE')):
            try:
                if active.name not in bpy.data.objects:
                    continue
            except ReferenceError:
                continue
            if bpy.context.object is not None and bpy.context.object.mode != 'OBJECT':
                bpy.ops.object.mode_set(mode='OBJECT')
            for obj in bpy.context.view_layer.objects:
                obj.select_set(False)
            active.select_set(True)
            bpy.context.view_layer.objects.active = active
            where = "rig, {} active".format(active.type.lower())
            if mode == 'POSE':
                bpy.ops.object.mode_set(mode='POSE')
                bpy.ops.pose.select_all(action='SELECT')
                where = "rig, pose mode"
            runs.append((label, where, cls.bl_idname) + call_operator(bpy, cls))
    if bpy.context.object is not None and bpy.context.object.mode != 'OBJECT':
        bpy.ops.object.mode_set(mode='OBJECT')
    return runs


def stack_round_trips(bpy, notes):
    """Apply to Stack and Remove from Stack with each method on the sample rig (CoR from 4.2, which its
    deformer needs): each must finish and leave the modifier stack as it was. The operator sweep above
    only meets the default method, and a Blender 3.4 without ``ObjectModifiers.move`` failed Blend."""
    problems = []
    methods = ["LBS", "DQS", "BLEND"] + (["COR"] if bpy.app.version >= (4, 2, 0) else [])
    for method in methods:
        for obj in list(bpy.data.objects):
            bpy.data.objects.remove(obj)
        arm, mesh = add_rig(bpy, set(dir(bpy.ops.dqskin)), notes)
        for obj in bpy.context.view_layer.objects:
            obj.select_set(False)
        mesh.select_set(True)
        bpy.context.view_layer.objects.active = mesh
        mesh.dqskin.method = method
        if method == "BLEND":
            group = mesh.vertex_groups.new(name="mix")
            group.add(list(range(len(mesh.data.vertices))), 0.5, 'REPLACE')
            mesh.dqskin.blend_group = "mix"
        before = [(m.name, m.type, m.show_viewport) for m in mesh.modifiers]
        for name in ("apply_to_stack", "remove_from_stack"):
            try:
                result = getattr(bpy.ops.dqskin, name)()
            except RuntimeError as ex:
                result = str(ex).strip()
            if result != {'FINISHED'}:
                problems.append("{} with method {}: {}".format(name, method, result))
        after = [(m.name, m.type, m.show_viewport) for m in mesh.modifiers]
        if after != before:
            problems.append("method {}: the stack after Remove is {}, was {}".format(method, after, before))
    return problems


def probe(mode, zip_path, workdir):
    """Install, exercise, disable, re-enable and uninstall the add-on; print a JSON report."""
    # The checkout is on sys.path through the editable install (.venv); a user's Blender has
    # no such entry, and it would shadow the installed legacy copy. Drop it.
    checkout_addon = str(PACKAGE_DIR.parent)
    sys.path[:] = [p for p in sys.path if os.path.realpath(p or ".") != os.path.realpath(checkout_addon)]
    import bpy
    import addon_utils

    report = {"mode": mode, "problems": [], "notes": [], "operators": [], "runs": []}
    problems = report["problems"]
    prefs = bpy.context.preferences
    user_root = os.environ["BLENDER_USER_RESOURCES"]

    baseline = snapshot(bpy)

    if mode == "extension":
        module_name = "bl_ext.user_default.dqskin"
        result = bpy.ops.extensions.package_install_files(
            filepath=zip_path, repo="user_default", enable_on_install=True)
        report["install"] = sorted(result)
    else:
        module_name = "dqskin"
        result = bpy.ops.preferences.addon_install(filepath=zip_path)
        report["install"] = sorted(result)
        result = bpy.ops.preferences.addon_enable(module=module_name)
        report["enable"] = sorted(result)
    report["module"] = module_name

    enabled = [a.module for a in prefs.addons if a.module.rpartition(".")[2] == "dqskin"]
    report["enabled_modules"] = enabled
    if enabled != [module_name]:
        problems.append("expected enabled module {!r}, found {}".format(module_name, enabled))
        print(PROBE_MARKER + json.dumps(report))
        return
    module = sys.modules[module_name]
    report["module_file"] = module.__file__
    if not os.path.realpath(module.__file__).startswith(os.path.realpath(user_root)):
        problems.append("{} was loaded from {}, not from the user folder {}".format(
            module_name, module.__file__, user_root))
    ui_module = sys.modules[module_name + ".ui"]
    preferences_module = sys.modules[module_name + ".ui.preferences"]

    addon = prefs.addons[module_name]
    if addon.preferences is None:
        problems.append("no add-on preferences under {!r}".format(module_name))
    else:
        report["preferences_idname"] = addon.preferences.bl_rna.identifier
        found = preferences_module.get_preferences(bpy.context)
        if found != addon.preferences:
            problems.append("get_preferences() did not return the registered preferences")
        report["preferences"] = {key: getattr(addon.preferences, key)
                                 for key in ("method", "heatmap_range", "heatmap_max", "cache_folder")}
    if preferences_module.DQSKIN_AP_preferences.bl_idname != module_name:
        problems.append("preferences bl_idname is {!r}".format(preferences_module.DQSKIN_AP_preferences.bl_idname))
    bl_info = addon_utils.module_bl_info(module)
    report["bl_info_version"] = list(bl_info.get("version", ()))

    classes = [item for kind, item in ui_module._registered if kind == "class"]
    report["registered_classes"] = [cls.__name__ for cls in classes]
    op_classes = operator_classes(bpy, ui_module)
    report["operators"] = [cls.bl_idname for cls in op_classes]
    by_rna = sorted(dir(bpy.ops.dqskin))
    listed = sorted(op_path(cls)[1] for cls in op_classes if op_path(cls)[0] == "dqskin")
    if by_rna != listed:
        problems.append("bpy.ops.dqskin has {} but the add-on's ui list registered {}".format(by_rna, listed))
    for cls in op_classes:
        for attr, why in (("poll", "a poll()"), ("bl_description", "a tooltip")):
            if attr == "bl_description":
                if not (getattr(cls, "bl_description", "") or (cls.__doc__ or "").strip()):
                    problems.append("{}: no tooltip (docstring or bl_description)".format(cls.bl_idname))
            elif not hasattr(cls, attr):
                problems.append("{}: no {}".format(cls.bl_idname, why))
        if not {'REGISTER', 'UNDO'} <= set(getattr(cls, "bl_options", set())):
            problems.append("{}: bl_options lacks REGISTER and UNDO".format(cls.bl_idname))

    # The preferences reach the operators under this module name: a new sample rig takes
    # the preferred method (a hard-coded "dqskin" would miss them as an extension).
    if addon.preferences is not None and hasattr(bpy.ops.dqskin, "add_sample_rig"):
        addon.preferences.method = 'LBS'
        before = set(bpy.data.objects)
        bpy.ops.dqskin.add_sample_rig()
        methods = sorted({obj.dqskin.method for obj in set(bpy.data.objects) - before
                          if obj.type == 'MESH' and obj.modifiers})
        report["sample_rig_method_with_lbs_preference"] = methods
        if methods != ['LBS']:
            problems.append("preference method LBS not used by add_sample_rig: {}".format(methods))
        addon.preferences.method = 'DQS'
        for obj in set(bpy.data.objects) - before:
            bpy.data.objects.remove(obj)

    enabled_snapshot = snapshot(bpy)
    report["runs"] += run_operators(bpy, ui_module, "first enable", report["notes"], workdir)
    problems += stack_round_trips(bpy, report["notes"])

    # Disable: nothing may stay behind.
    functions = addon_functions(module_name)
    bpy.ops.preferences.addon_disable(module=module_name)
    still = [cls.__name__ for cls in classes if getattr(cls, "is_registered", False)]
    if still:
        problems.append("still registered after disable: {}".format(still))
    timers = [name for name, fn in functions if bpy.app.timers.is_registered(fn)]
    if timers:
        problems.append("timers still registered after disable: {}".format(timers))
    problems += ["after disable: " + p for p in snapshot_diff(baseline, snapshot(bpy))]

    # Enable again: the same things come back, and the operators still work.
    result = bpy.ops.preferences.addon_enable(module=module_name)
    if result != {'FINISHED'}:
        problems.append("re-enable returned {}".format(result))
    ui_module = sys.modules[module_name + ".ui"]
    problems += ["after re-enable: " + p for p in snapshot_diff(enabled_snapshot, snapshot(bpy))]
    report["runs"] += run_operators(bpy, ui_module, "re-enable", report["notes"], workdir)
    bpy.ops.preferences.addon_disable(module=module_name)
    problems += ["after second disable: " + p for p in snapshot_diff(baseline, snapshot(bpy))]

    # Uninstall: files gone, nothing registered.
    if mode == "extension":
        repo_index = [repo.module for repo in prefs.extensions.repos].index("user_default")
        result = bpy.ops.extensions.package_uninstall(repo_index=repo_index, pkg_id="dqskin")
        install_dir = os.path.join(bpy.utils.user_resource('EXTENSIONS', path="user_default"), "dqskin")
    else:
        try:
            result = bpy.ops.preferences.addon_remove(module=module_name)
        except RuntimeError as ex:
            # Blender 5.0's addon_remove ends with ``context.area.tag_redraw()``, which fails
            # without a window (background mode) *after* the add-on has been removed.
            if BLENDER_REMOVE_REDRAW_BUG not in str(ex):
                raise
            report["notes"].append("addon_remove: Blender's own redraw call failed in background "
                                   "mode after removing the files (known Blender limitation)")
            result = {'FINISHED'}
        install_dir = os.path.join(bpy.utils.user_resource('SCRIPTS', path="addons"), "dqskin")
    report["uninstall"] = sorted(result)
    if os.path.exists(install_dir):
        problems.append("{} still exists after uninstall".format(install_dir))
    if module_name in prefs.addons:
        problems.append("{} still listed in preferences after uninstall".format(module_name))
    problems += ["after uninstall: " + p for p in snapshot_diff(baseline, snapshot(bpy))]

    for run in report["runs"]:
        if run[3] == "traceback":
            problems.append("{} ({}, {}) raised a Python traceback: {}".format(run[2], run[0], run[1], run[4]))
    print(PROBE_MARKER + json.dumps(report))


# --------------------------------------------------------------------------------------
# The tests (run in pytest's own interpreter)
# --------------------------------------------------------------------------------------

if __name__ != "__main__":
    import shutil

    import pytest

    sys.path.insert(0, str(REPO / "scripts"))
    import build_addon  # noqa: E402

    @pytest.fixture(scope="module")
    def built(tmp_path_factory):
        """Both zips, built once for this module: (extension zip, legacy zip, validator text)."""
        return build_addon.build(tmp_path_factory.mktemp("dist"))

    def run_probe(mode, zip_path, tmp_path):
        user_dir = tmp_path / "blender_user"
        user_dir.mkdir()
        env = dict(os.environ, BLENDER_USER_RESOURCES=str(user_dir))
        proc = subprocess.run(
            [sys.executable, __file__, "--probe", mode, str(zip_path), str(tmp_path)],
            env=env, capture_output=True, text=True, timeout=PROBE_TIMEOUT, cwd=str(tmp_path),
        )
        lines = [line for line in proc.stdout.splitlines() if line.startswith(PROBE_MARKER)]
        assert proc.returncode == 0 and lines, (
            "probe failed (exit {}):\nstdout:\n{}\nstderr:\n{}".format(
                proc.returncode, proc.stdout[-4000:], proc.stderr[-4000:]))
        return json.loads(lines[-1][len(PROBE_MARKER):]), proc

    def check_probe(report, proc, module_name):
        runs = "\n".join("  {:<13} {:<22} {:<28} {:<18} {}".format(*run[:4], run[4][:90].replace("\n", " "))
                          for run in report["runs"])
        print("operators: {}\nruns:\n{}\nnotes: {}".format(report["operators"], runs, report["notes"]))
        assert report["module"] == module_name
        assert report["enabled_modules"] == [module_name]
        assert report["problems"] == [], "\n".join(report["problems"])
        assert report.get("preferences_idname") == "DQSKIN_AP_preferences"
        assert report["preferences"]["cache_folder"] == "//dqskin_cache/"
        assert report["uninstall"] == ["FINISHED"]
        tracebacks = [block for block in proc.stderr.split("Traceback (most recent call last):")[1:]
                      if BLENDER_REMOVE_REDRAW_BUG not in block]
        assert not tracebacks, proc.stderr[-4000:]
        # Every operator ran in each context it was meant to.
        for op in report["operators"]:
            assert any(run[2] == op for run in report["runs"]), op

    def test_install_as_extension_runs_every_operator_and_leaves_nothing(built, tmp_path):
        extension_zip, _, _ = built
        report, proc = run_probe("extension", extension_zip, tmp_path)
        assert report["install"] == ["FINISHED"]
        check_probe(report, proc, "bl_ext.user_default.dqskin")

    def test_install_as_legacy_addon_runs_every_operator_and_leaves_nothing(built, tmp_path):
        _, legacy_zip, _ = built
        report, proc = run_probe("legacy", legacy_zip, tmp_path)
        assert report["install"] == ["FINISHED"] and report["enable"] == ["FINISHED"]
        assert report["bl_info_version"] == [0, 1, 0]
        check_probe(report, proc, "dqskin")

    SYSTEM_BLENDER = shutil.which("blender")

    @pytest.mark.skipif(not SYSTEM_BLENDER, reason="needs a Blender executable on PATH, such as "
                        "Debian's 3.4 (apt-get install -y blender python3-numpy)")
    def test_install_as_legacy_addon_in_system_blender(built, tmp_path):
        """The same probe in the system Blender (Debian: 3.4), the oldest the add-on supports."""
        _, legacy_zip, _ = built
        user_dir = tmp_path / "blender_user"
        user_dir.mkdir()
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        env["BLENDER_USER_RESOURCES"] = str(user_dir)
        proc = subprocess.run(
            [SYSTEM_BLENDER, "-b", "--python", __file__, "--",
             "--probe", "legacy", str(legacy_zip), str(tmp_path)],
            env=env, capture_output=True, text=True, timeout=PROBE_TIMEOUT, cwd=str(tmp_path))
        lines = [line for line in proc.stdout.splitlines() if line.startswith(PROBE_MARKER)]
        assert lines, "probe failed (exit {}):\nstdout:\n{}\nstderr:\n{}".format(
            proc.returncode, proc.stdout[-4000:], proc.stderr[-4000:])
        report = json.loads(lines[-1][len(PROBE_MARKER):])
        version = next((line for line in proc.stdout.splitlines() if line.startswith("Blender ")), "?")
        print("system Blender: {}".format(version))
        assert report["install"] == ["FINISHED"] and report["enable"] == ["FINISHED"]
        check_probe(report, proc, "dqskin")

    def test_extension_zip_passes_blender_validator(built):
        extension_zip, _, validation = built
        assert "Success" in validation, validation
        code, text = build_addon.run_extension_cli(["validate", str(extension_zip)])
        assert code == 0, text

    def test_build_twice_gives_identical_zips(tmp_path):
        import shutil

        # Build from a frozen copy: others may be editing the checkout meanwhile.
        sources = tmp_path / "sources"
        shutil.copytree(PACKAGE_DIR, sources / "dqskin", ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copytree(REPO / "sample_rigs", sources / "sample_rigs")
        first_build = build_addon.build(tmp_path / "first", package_dir=sources / "dqskin",
                                        sample_rigs_dir=sources / "sample_rigs")
        second_build = build_addon.build(tmp_path / "second", package_dir=sources / "dqskin",
                                         sample_rigs_dir=sources / "sample_rigs")
        for first, second in zip(first_build[:2], second_build[:2]):
            assert first.name == second.name
            assert first.read_bytes() == second.read_bytes(), first.name

    def test_zips_hold_the_package_and_sample_rigs_and_nothing_else(built):
        extension_zip, legacy_zip, _ = built
        with zipfile.ZipFile(extension_zip) as zf:
            extension_names = sorted(zf.namelist())
        with zipfile.ZipFile(legacy_zip) as zf:
            legacy_names = zf.namelist()
        assert "__init__.py" in extension_names and "blender_manifest.toml" in extension_names
        # The legacy installer refuses __init__.py at the top: everything is under dqskin/.
        assert all(name.startswith("dqskin/") for name in legacy_names)
        assert legacy_names == sorted(legacy_names)
        assert sorted(name[len("dqskin/"):] for name in legacy_names) == extension_names
        for name in extension_names:
            parts = name.split("/")
            assert "__pycache__" not in parts and not name.endswith(".pyc"), name
            assert not any(part.startswith(".") for part in parts), name
            assert "tests" not in parts and not parts[-1].startswith("test_"), name
        sources = sorted(p.relative_to(PACKAGE_DIR).as_posix() for p in PACKAGE_DIR.rglob("*.py")
                         if "__pycache__" not in p.parts)
        assert set(sources) <= set(extension_names), sorted(set(sources) - set(extension_names))
        rigs_dir = REPO / "sample_rigs"
        rigs = sorted("sample_rigs/" + p.name for p in build_addon.sample_rig_files(rigs_dir))
        assert sorted(n for n in extension_names if n.startswith("sample_rigs/")) == rigs
        for definition in rigs_dir.glob("*.toml"):
            assert "sample_rigs/" + definition.name in extension_names

    def test_versions_agree_across_manifest_bl_info_and_dunder_version():
        import tomllib

        import dqskin

        manifest = tomllib.loads((PACKAGE_DIR / "blender_manifest.toml").read_text())
        assert manifest["version"] == dqskin.__version__ == ".".join(map(str, dqskin.bl_info["version"]))
        assert build_addon.check_version(PACKAGE_DIR) == dqskin.__version__

    def test_manifest_uses_blender_tags_and_a_gpl_compatible_licence():
        import tomllib

        import bpy

        scripts = pathlib.Path(bpy.utils.system_resource('SCRIPTS'))
        tags_file = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
        namespace = {}
        exec(tags_file.read_text(), namespace)
        manifest = tomllib.loads((PACKAGE_DIR / "blender_manifest.toml").read_text())
        assert manifest["id"] == "dqskin" and manifest["type"] == "add-on"
        assert manifest["tags"] and set(manifest["tags"]) <= namespace["addons"]
        assert manifest["license"] == ["SPDX:GPL-3.0-or-later"]
        assert manifest["blender_version_min"] == "4.2.0"
        assert len(manifest["tagline"]) <= 64 and manifest["tagline"][-1].isalnum()

    def test_version_mismatch_is_a_clear_build_error(tmp_path):
        import shutil

        package = tmp_path / "dqskin"
        shutil.copytree(PACKAGE_DIR, package, ignore=shutil.ignore_patterns("__pycache__"))
        manifest = package / "blender_manifest.toml"
        manifest.write_text(manifest.read_text().replace('version = "0.1.0"', 'version = "0.2.0"'))
        with pytest.raises(build_addon.BuildError, match="version mismatch.*0.2.0.*0.1.0"):
            build_addon.check_version(package)

    def test_build_script_exits_non_zero_with_a_message_on_bad_sources(tmp_path):
        proc = subprocess.run(
            [sys.executable, "-c",
             "import sys, pathlib; sys.path.insert(0, {!r}); import build_addon as b; "
             "b.PACKAGE_DIR = pathlib.Path({!r}); sys.exit(b.main(['--dist', {!r}]))".format(
                 str(REPO / "scripts"), str(tmp_path / "missing"), str(tmp_path / "dist"))],
            capture_output=True, text=True, timeout=120)
        assert proc.returncode == 1
        assert "build_addon: error:" in proc.stderr and "blender_manifest.toml" in proc.stderr
        assert "Traceback" not in proc.stderr

    def test_every_ui_module_is_listed_and_imports():
        import importlib

        import dqskin.ui as ui

        files = sorted(p.stem for p in (PACKAGE_DIR / "ui").glob("*.py") if p.stem != "__init__")
        assert sorted(ui.MODULE_NAMES) == files, (
            "ui/__init__.py MODULE_NAMES {} must name exactly the ui modules {}".format(
                sorted(ui.MODULE_NAMES), files))
        assert ui.MODULE_NAMES[0] == "preferences"
        for name in ui.MODULE_NAMES:  # a missing module is an ImportError here, not a skip
            module = importlib.import_module("dqskin.ui." + name)
            assert isinstance(module.classes, tuple), name
        # Sub-panels come after the module holding their parent panel.
        position = {}
        for index, module in enumerate(ui.modules()):
            for cls in module.classes:
                position[getattr(cls, "bl_idname", cls.__name__)] = index
        for index, module in enumerate(ui.modules()):
            for cls in module.classes:
                parent = getattr(cls, "bl_parent_id", "")
                if parent:
                    assert parent in position and position[parent] <= index, (cls.__name__, parent)

    def test_snapshot_sees_leftover_handlers_properties_and_menu_entries(bpy):
        """The leak check itself: each kind of leftover shows up in snapshot_diff."""
        before = snapshot(bpy)

        def dqskin_leftover_handler(scene, depsgraph=None):
            pass

        def dqskin_leftover_menu_entry(self, context):
            pass

        bpy.app.handlers.frame_change_post.append(dqskin_leftover_handler)
        bpy.types.Object.dqskin_leftover = bpy.props.FloatProperty()
        bpy.types.VIEW3D_MT_object.append(dqskin_leftover_menu_entry)
        try:
            diff = "\n".join(snapshot_diff(before, snapshot(bpy)))
        finally:
            bpy.app.handlers.frame_change_post.remove(dqskin_leftover_handler)
            del bpy.types.Object.dqskin_leftover
            bpy.types.VIEW3D_MT_object.remove(dqskin_leftover_menu_entry)
        assert "dqskin_leftover_handler" in diff
        assert "rna" in diff and "dqskin_leftover" in diff
        assert "VIEW3D_MT_object" in diff and "dqskin_leftover_menu_entry" in diff
        assert snapshot_diff(before, snapshot(bpy)) == []

    def test_register_failure_rolls_back_and_names_the_module(bpy, monkeypatch):
        import types

        import dqskin.ui as ui

        class DQSKIN_OT_probe_ok(bpy.types.Operator):
            """Probe operator"""
            bl_idname = "dqskin.probe_ok"
            bl_label = "Probe"

            def execute(self, context):
                return {'FINISHED'}

        good = types.ModuleType("dqskin.ui.fake_good")
        good.classes = (DQSKIN_OT_probe_ok,)
        bad = types.ModuleType("dqskin.ui.fake_bad")
        bad.classes = ()

        def failing_register():
            raise AttributeError("bpy.types.Thing has no attribute 'new_in_4_2'")

        bad.register = failing_register
        bad.unregister = lambda: None
        monkeypatch.setattr(ui, "modules", lambda: [good, bad])
        with pytest.raises(RuntimeError, match=r"fake_bad \(register\(\)\) in Blender .*new_in_4_2"):
            ui.register()
        assert not DQSKIN_OT_probe_ok.is_registered
        assert ui._registered == []


    def test_a_second_copy_is_refused_while_one_is_enabled(bpy, tmp_path, monkeypatch):
        """The legacy add-on and the extension both enabled took each other's classes over, and disabling
        one took ``Object.dqskin`` from the other (its Bind then failed with an internal error). The second
        copy now refuses to register, naming the first, and registers once the first is off."""
        import importlib

        import dqskin

        shutil.copytree(PACKAGE_DIR, tmp_path / "dqskin_second", ignore=shutil.ignore_patterns("__pycache__"))
        monkeypatch.syspath_prepend(str(tmp_path))
        second = importlib.import_module("dqskin_second")
        dqskin.register()
        try:
            with pytest.raises(RuntimeError, match="already enabled as 'dqskin'.*disable and remove that copy"):
                second.register()
            assert bpy.types.DQSKIN_OT_bind.__module__.startswith("dqskin.")  # the first copy's, untouched
            assert hasattr(bpy.types.Object, "dqskin")
        finally:
            dqskin.unregister()
        second.register()
        try:
            assert bpy.types.DQSKIN_OT_bind.__module__.startswith("dqskin_second.")
        finally:
            second.unregister()
        assert not hasattr(bpy.types.Object, "dqskin")


if __name__ == "__main__":
    # Run by Python (``test_addon_install.py --probe ...``) or by Blender
    # (``blender -b --python test_addon_install.py -- --probe ...``).
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if len(args) == 4 and args[0] == "--probe":
        sys.path.insert(0, str(REPO / "scripts"))
        import _exit  # scripts/_exit.py: the probe's own status; bpy 4.2's teardown segfaults after enabling

        _exit.run(probe, args[1], args[2], args[3])
    else:
        sys.exit("usage: {} --probe extension|legacy ZIP WORKDIR".format(sys.argv[0]))
