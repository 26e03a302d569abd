#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Batch and regression renders as Open Job Description (OpenJD) job bundles.

    python scripts/farm.py bundle SOURCE --method M --frames A-B --chunk N --output OUTDIR --bundle BUNDLEDIR
    python scripts/farm.py bundle SOURCE ... --bake          # workers need Blender only, no add-on
    python scripts/farm.py bundle-regress --output OUTDIR --bundle BUNDLEDIR [--rigs R,..] [--methods M,..]
    python scripts/farm.py run BUNDLEDIR [--map FROM=TO ...]

A bundle is a folder with ``template.yaml`` (an OpenJD job template, ``jobtemplate-2023-09``),
``parameter_values.yaml`` and ``asset_references.yaml``: the job bundle of AWS Deadline Cloud
(``deadline bundle submit BUNDLEDIR``). ``run`` runs it on this machine through ``openjd run``
(openjd-cli), one step after the other in dependency order, each task as its own process.

Steps of ``bundle``: [Bake] (with ``--bake``: the skinning to a .pc2 beside a copy of the .blend),
Render (the frames in chunks of ``--chunk``: a ``CHUNK[INT]`` task parameter, the
``TASK_CHUNKING`` extension), Assemble (contact sheet and animation from the frames on disk).
Steps of ``bundle-regress``: Check (one task per rig and method), Merge (one report, one verdict).

Bad parameters fail here, at bundle time, with one line and exit status 2, before anything is
written. ``run`` exits 1 naming the failed step and task, 2 for a bundle it cannot run.
"""
import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import tempfile
import time

SCRIPTS = os.path.dirname(os.path.abspath(__file__))
if SCRIPTS not in sys.path:
    sys.path.insert(0, SCRIPTS)
import _script_support  # noqa: E402
from batch.methods import METHODS  # noqa: E402  (render.py's)

_script_support.use_checkout_package()
REPO = _script_support.REPO
PROG = "farm.py"
SPEC = "jobtemplate-2023-09"
BAKE_METHODS = tuple(m for m in METHODS if m != "compare")
REGRESS_METHODS = "lbs,dqs,cor"  # regress.py's default checks
WORKER = os.path.join(SCRIPTS, "farm_templates", "render_baked.py")
BUNDLE_FILES = ("template.yaml", "parameter_values.yaml", "asset_references.yaml")
CANCEL = {"mode": "NOTIFY_THEN_TERMINATE", "notifyPeriodInSeconds": 10}
CANCEL_GRACE = 2.0      # seconds a Blender call in progress gets after SIGTERM (as render.py)
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
EXIT_CANCELLED = 128 + int(signal.SIGTERM)  # 143, as the tasks
MERGE_STEP = "Merge"  # the regression bundle's last step: its task states the run's verdict


class FarmError(Exception):
    """Bad parameters or a bundle that cannot be run (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, as every other refusal (no usage block): --help has the options
        raise FarmError(f"{message} (--help lists the options)")


def _yaml():
    try:
        import yaml
    except ImportError:
        raise FarmError("PyYAML is missing (it comes with openjd-cli): pip install -r requirements.txt")
    return yaml


def _load_script(name):
    """scripts/<name>.py as a module (its parser and helpers; main is not run)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_{name}_for_farm", os.path.join(SCRIPTS, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------------------------------------
# Checks at bundle time

def parse_frame_range(spec):
    """``"A-B"`` or ``"A"`` -> ``(A, B)``; frames are whole numbers, A <= B."""
    text = (spec or "").strip()
    first, sep, last = text.partition("-") if not text.startswith("-") else (text, "", "")
    try:
        a, b = int(first), int(last if sep else first)
    except ValueError:
        raise FarmError(f"--frames: '{spec}' is not a frame range A-B (e.g. 1-48) or one frame A")
    if b < a:
        raise FarmError(f"--frames: range '{spec}' ends before it starts")
    if a < 0:
        raise FarmError(f"--frames: '{spec}': frames start at 0")
    return a, b


def rig_definitions():
    """``{rig name: definition .toml}`` of the sample rigs (no Blender needed)."""
    folders = [os.path.join(REPO, "addon", "dqskin", "sample_rigs"), os.path.join(REPO, "sample_rigs")]
    found = {}
    for folder in folders:
        if os.path.isdir(folder):
            for name in sorted(os.listdir(folder)):
                if name.endswith(".toml"):
                    found.setdefault(name[:-5], os.path.join(folder, name))
    return found


# The per-vertex factor of method "blend" is a vertex group the user chooses (its Blend Group).
_BLEND_GROUP_NEEDED = "--method blend needs a Blend Group (a vertex group with the per-vertex factor, 0 = LBS, 1 = DQS)"


def check_source(source, method=None):
    """``(kind, absolute path or rig name, definition file or None, (first, last) or None, method)``.

    ``method`` None: the one the .blend's modifier stacks hold (DQ Skin's Apply to Stack: what the
    file renders by itself, read where bpy is here), else "dqs". With ``method="blend"`` every
    skinned mesh of a .blend must have its Blend Group saved (the render and bake tasks blend by it;
    checked where bpy is here, as the frame range); a sample rig has none."""
    if source.lower().endswith(".blend") or os.sep in source or os.path.exists(source):
        path = os.path.abspath(source)
        if not os.path.isfile(path):
            raise FarmError(f"{source}: no such .blend file")
        return ("blend", path, path) + blend_range_and_method(path, method)
    method = method or "dqs"
    rigs = rig_definitions()
    if source not in rigs:
        raise FarmError(f"{source}: not a .blend file nor a sample rig; rigs: {', '.join(rigs)}")
    if method == "blend":
        raise FarmError(f"{source}: {_BLEND_GROUP_NEEDED}; the sample rigs have none: bundle a .blend whose "
                        f"skinned meshes have one")
    import tomllib

    try:
        with open(rigs[source], "rb") as stream:
            data = tomllib.load(stream)
        scene_range = (int(data["frame_start"]), int(data["frame_end"]))
    except (OSError, KeyError, ValueError, tomllib.TOMLDecodeError):
        scene_range = None
    return "rig", source, rigs[source], scene_range, method


def blend_range_and_method(path, method=None):
    """``(the scene's frame range, method)`` of the .blend (opened with bpy); ``(None, method or "dqs")``
    without bpy here. ``method`` None: the one its modifier stacks hold, else "dqs" (FarmError when the
    stacks hold different ones). With ``method="blend"``, FarmError unless each skinned mesh names an
    existing Blend Group; a method other than the stacks' is said on the console."""
    try:
        import bpy
    except ImportError:
        if method is None:
            print(f"{PROG}: note: no bpy here to read the modifier stacks of {path}; its method is dqs "
                  "(--method for another: the one its stacks hold renders what the file shows)")
        return None, method or "dqs"
    try:
        with _script_support.quiet(True):
            bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    except RuntimeError as error:
        raise FarmError(f"{path}: cannot be opened as a .blend file "
                        f"({_script_support.open_error_text(path, error)})")
    _script_support.warn_if_newer(PROG, path)
    from batch import scene as setup

    scene = bpy.context.scene
    meshes = setup.skinned_meshes(scene)
    if not meshes:
        raise FarmError(f"{path}: no mesh with an Armature modifier in scene '{scene.name}'; nothing to skin")
    try:
        held = setup.stacked_method(meshes, "choose one with --method") if method is None else None
        note = setup.other_method_note(meshes, method) if method else None
    except setup.RenderSetupError as error:
        raise FarmError(f"{path}: {error}")
    if method is None:
        method = held or "dqs"
        if held:
            print(f"{PROG}: method {method}, the one in the file's modifier stacks (Apply to Stack); "
                  "--method renders another")
    elif note:
        print(f"{PROG}: {note}")
    if method == "blend":
        from dqskin.blender import settings

        for mesh in meshes:
            group = settings.value(mesh, "blend_group", "")  # as saved: the add-on is not registered here
            if not group:
                raise FarmError(f"{path}: mesh {mesh.name}: {_BLEND_GROUP_NEEDED}; choose it in DQ Skin's "
                                f"Method panel and save the file")
            if mesh.vertex_groups.get(group) is None:
                raise FarmError(f"{path}: mesh {mesh.name}: its Blend Group '{group}' is not one of its vertex "
                                f"groups")
    return (scene.frame_start, scene.frame_end), method


def check_writable_folder(folder, option):
    """``folder`` exists and is writable, or can be made: a probe file in its nearest existing
    ancestor is created and removed (also right as root, where os.access says yes to all)."""
    folder = os.path.abspath(folder)
    probe = folder
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise FarmError(f"{option}: {folder}: {probe} is not a folder; choose another path")
    try:
        fd, name = tempfile.mkstemp(prefix=".dqskin_farm_probe_", dir=probe)
        os.close(fd)
        os.remove(name)
    except OSError as error:
        raise FarmError(f"{option}: {folder} is not writable ({error.strerror}); choose another folder")
    return folder


def check_bundle_folder(bundle):
    bundle = os.path.abspath(bundle)
    if os.path.isfile(bundle):
        raise FarmError(f"--bundle: {bundle} is a file; give a folder")
    if os.path.isdir(bundle) and os.listdir(bundle) and \
            not os.path.isfile(os.path.join(bundle, "template.yaml")):
        raise FarmError(f"--bundle: {bundle} holds other files and is not a job bundle; give a new or empty folder")
    check_writable_folder(os.path.dirname(bundle), "--bundle")
    return bundle


# --------------------------------------------------------------------------------------------
# Templates

def check_output_and_bundle(args):
    """``(output, bundle)`` folders of a bundle command: writable, and neither inside the other."""
    output = check_writable_folder(args.output, "--output")
    bundle = check_bundle_folder(args.bundle)
    if os.path.commonpath([output, bundle]) in (output, bundle):
        raise FarmError(f"--bundle {bundle} and --output {output} must not contain one another")
    return output, bundle


def _param(name, kind, description, **extra):
    return {"name": name, "type": kind, "description": description, **extra}


def _common_parameters():
    return [
        _param("OutputDir", "PATH", "folder of the frames, contact sheet and animation",
               objectType="DIRECTORY", dataFlow="OUT"),
        _param("ScriptsDir", "PATH", "the dqskin checkout's scripts folder on the worker",
               objectType="DIRECTORY", dataFlow="IN"),
        _param("Python", "STRING", "the Python with bpy (Blender as a module) on the worker", default="python"),
    ]


def _action(command, args):
    if command == "{{Param.Python}}":       # unbuffered: each progress line reaches the farm's log at once
        args = ["-u", *args]
    return {"command": command, "args": args, "cancelation": dict(CANCEL)}


def render_template(kind, bake, worker, skip_existing):
    """The job template of ``bundle`` (a dict): [Bake], Render in chunks, Assemble."""
    params = [
        _param("Source", "PATH", "the .blend file", objectType="FILE", dataFlow="IN") if kind == "blend"
        else _param("Source", "STRING", "the sample rig's name"),
        _param("Method", "STRING", "skinning shown", allowedValues=list(BAKE_METHODS if bake else METHODS)),
        _param("Frames", "STRING", "frame range A-B", minLength=1),
        _param("ChunkSize", "INT", "frames per render task", minValue=1),
        _param("Resolution", "STRING", "image size WxH", default="320x240"),
        _param("Engine", "STRING", "render engine", allowedValues=["workbench", "cycles"], default="workbench"),
        *_common_parameters(),
    ]
    render_py = "{{Param.ScriptsDir}}/render.py"
    look = ["--resolution", "{{Param.Resolution}}", "--engine", "{{Param.Engine}}"]
    chunked = {"taskParameterDefinitions": [{
        "name": "Frame", "type": "CHUNK[INT]", "range": "{{Param.Frames}}",
        "chunks": {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "CONTIGUOUS"}}]}
    steps = []
    if bake:
        baked = "{{Param.OutputDir}}/baked/baked.blend"
        steps.append({"name": "Bake", "script": {"actions": {"onRun": _action("{{Param.Python}}", [
            "{{Param.ScriptsDir}}/farm.py", "bake-task", "{{Param.Source}}", "--method", "{{Param.Method}}",
            "--frames", "{{Param.Frames}}", "--output", "{{Param.OutputDir}}", *look])}}})
        worker_args = ["--blend", baked, "--frames", "{{Task.Param.Frame}}", "--output", "{{Param.OutputDir}}",
                       "--skip-existing"]
        if worker == "blender":
            params.append(_param("Blender", "STRING", "the Blender binary on the worker", default="blender"))
            command, args = "{{Param.Blender}}", ["-b", "--factory-startup", "--python", "{{Task.File.Worker}}",
                                                  "--", *worker_args]
        else:
            command, args = "{{Param.Python}}", ["{{Task.File.Worker}}", *worker_args]
        with open(WORKER, encoding="utf-8") as stream:
            worker_text = stream.read()
        steps.append({"name": "Render", "dependencies": [{"dependsOn": "Bake"}], "parameterSpace": chunked,
                      "script": {"embeddedFiles": [{"name": "Worker", "type": "TEXT", "filename": "render_baked.py",
                                                    "data": worker_text}],
                                 "actions": {"onRun": _action(command, args)}}})
        assemble_source = baked
    else:
        retry = ["--skip-existing"] if skip_existing else []
        steps.append({"name": "Render", "parameterSpace": chunked, "script": {"actions": {"onRun": _action(
            "{{Param.Python}}", [render_py, "{{Param.Source}}", "--method", "{{Param.Method}}",
                                 "--frames", "{{Task.Param.Frame}}", "--output", "{{Param.OutputDir}}",
                                 "--no-sheet", "--no-animation", *retry, *look])}}})
        assemble_source = "{{Param.Source}}"
    steps.append({"name": "Assemble", "dependencies": [{"dependsOn": "Render"}],
                  "script": {"actions": {"onRun": _action("{{Param.Python}}", [
                      render_py, assemble_source, "--method", "{{Param.Method}}", "--frames", "{{Param.Frames}}",
                      "--output", "{{Param.OutputDir}}", "--assemble", *look])}}})
    return {"specificationVersion": SPEC, "extensions": ["TASK_CHUNKING"],
            "name": "dqskin render {{Param.Method}} frames {{Param.Frames}}",
            "description": "Render a skinned rig in chunks of frames, then assemble the contact sheet and animation "
                           "(written by scripts/farm.py).",
            "parameterDefinitions": params, "steps": steps}


def regress_template(rigs, methods):
    """The job template of ``bundle-regress``: Check (rig x method), Merge."""
    params = [
        _param("References", "PATH", "reference folder", objectType="DIRECTORY", dataFlow="IN"),
        _param("FramesPerRig", "INT", "frames per rig", minValue=1, default=3),
        _param("Resolution", "STRING", "image size WxH", default="320x240"),
        *_common_parameters(),
    ]
    regress_py = "{{Param.ScriptsDir}}/regress.py"
    verdicts = "{{Param.OutputDir}}/tasks/{{Task.Param.Rig}}_{{Task.Param.Method}}"
    check = {"name": "Check", "parameterSpace": {"taskParameterDefinitions": [
        {"name": "Rig", "type": "STRING", "range": list(rigs)},
        {"name": "Method", "type": "STRING", "range": list(methods)}], "combination": "Rig * Method"},
        "script": {"actions": {"onRun": _action("{{Param.Python}}", [
            regress_py, "--rigs", "{{Task.Param.Rig}}", "--methods", "{{Task.Param.Method}}",
            "--references", "{{Param.References}}", "--frames-per-rig", "{{Param.FramesPerRig}}",
            "--resolution", "{{Param.Resolution}}", "--output", verdicts,
            "--verdicts", verdicts + "/verdicts.json"])}}}
    merge = {"name": MERGE_STEP, "dependencies": [{"dependsOn": "Check"}],
             "script": {"actions": {"onRun": _action("{{Param.Python}}", [
                 regress_py, "--merge", "{{Param.OutputDir}}/tasks", "--expect", str(len(rigs) * len(methods)),
                 "--output", "{{Param.OutputDir}}"])}}}
    return {"specificationVersion": SPEC, "name": "dqskin regression renders",
            "description": "regress.py split by rig and method; Merge writes the one report and verdict "
                           "(written by scripts/farm.py).",
            "parameterDefinitions": params, "steps": [check, merge]}


# --------------------------------------------------------------------------------------------
# Writing a bundle

def _openjd():
    """The openjd executable: beside this Python (the venv), else on PATH; None when missing."""
    here = os.path.join(os.path.dirname(sys.executable), "openjd")
    return here if os.path.isfile(here) else shutil.which("openjd")


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bundle(bundle, template, values, assets):
    """Write the three files into a hidden sibling folder, ``openjd check`` the template there,
    then put the folder in place: nothing half-made is ever left under ``bundle``. Returns what the
    "wrote" line adds: "" for a new folder, a note when an earlier bundle there (its logs too) was replaced."""
    yaml = _yaml()
    parent = os.path.dirname(bundle)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix="." + os.path.basename(bundle) + ".partial-", dir=parent)
    os.chmod(staging, 0o777 & ~_umask())
    try:
        documents = {"template.yaml": template,
                     "parameter_values.yaml": {"parameterValues": [{"name": k, "value": v} for k, v in values.items()]},
                     "asset_references.yaml": {"assetReferences": assets}}
        for name, document in documents.items():
            with open(os.path.join(staging, name), "w", encoding="utf-8") as stream:
                yaml.safe_dump(document, stream, sort_keys=False, width=1000)
        openjd = _openjd()
        if openjd:
            checked = subprocess.run([openjd, "check", os.path.join(staging, "template.yaml")],
                                     check=False, capture_output=True, text=True)
            if checked.returncode != 0:
                lines = (checked.stdout + checked.stderr).strip().splitlines() or ["no output"]
                raise FarmError(f"internal error: openjd check refused the template: {lines[-1]}")
        replaced = ""
        if os.path.isdir(bundle) and os.listdir(bundle):
            replaced = " (it replaced the bundle that was there" + (
                ", and its run logs)" if os.path.isdir(os.path.join(bundle, "logs")) else ")")
        if os.path.isdir(bundle):                 # a previous bundle (check_bundle_folder): replaced whole
            old = bundle + ".old-" + str(os.getpid())
            os.replace(bundle, old)
            os.replace(staging, bundle)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, bundle)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return replaced


def _note_python(python):
    """A line when the workers' Python (``--python``) is not an executable here: the bundle is still
    written (a farm's workers may have it where this machine has not), but a local ``run`` fails."""
    if shutil.which(python) is None:  # (a bare name, "python3", is looked up on the PATH, as openjd does)
        print(f"note: --python {python} is not an executable on this machine; the workers must have it "
              "(a local 'farm.py run' of this bundle fails)")


def command_bundle(args):
    if args.chunk < 1:
        raise FarmError(f"--chunk: {args.chunk}; a chunk holds at least 1 frame")
    first, last = parse_frame_range(args.frames)
    if args.bake and args.method is not None and args.method not in BAKE_METHODS:
        raise FarmError(f"--bake --method {args.method}: a bake plays one method; choose {', '.join(BAKE_METHODS)}")
    if args.worker != "bpy" and not args.bake:
        raise FarmError(f"--worker {args.worker}: only with --bake (without it every task runs render.py on bpy)")
    render_script = _load_script("render")
    options = set(render_script.build_parser()._option_string_actions)
    engines = render_script.build_parser()._option_string_actions["--engine"].choices
    if args.engine not in engines:
        raise FarmError(f"--engine: '{args.engine}' is not one of {', '.join(engines)}")
    try:
        render_script.parse_resolution(args.resolution)
    except render_script.UsageError as error:
        raise FarmError(str(error))
    kind, source, definition, scene_range, args.method = check_source(args.source, args.method)
    if scene_range and not (scene_range[0] <= first and last <= scene_range[1]):
        raise FarmError(f"--frames: {first}-{last} is outside the scene's frame range "
                        f"{scene_range[0]}-{scene_range[1]} of {args.source}")
    output, bundle = check_output_and_bundle(args)
    tasks = math.ceil((last - first + 1) / args.chunk)
    if tasks > 150 and not args.many_tasks:
        raise FarmError(f"--chunk {args.chunk}: {tasks} render tasks; AWS Deadline Cloud takes at most 150 "
                        f"chunks a step: choose a chunk of at least {math.ceil((last - first + 1) / 150)}")
    template = render_template(kind, args.bake, args.worker, "--skip-existing" in options)
    values = {"Source": source, "Method": args.method, "Frames": f"{first}-{last}", "ChunkSize": args.chunk,
              "Resolution": args.resolution, "Engine": args.engine, "OutputDir": output,
              "ScriptsDir": SCRIPTS, "Python": args.python}
    if args.bake and args.worker == "blender":
        values["Blender"] = args.blender
    inputs = [SCRIPTS, os.path.join(REPO, "addon")] + ([os.path.dirname(definition)] if kind == "rig" else [])
    assets = {"inputs": {"filenames": [definition], "directories": inputs},   # a rig's .toml may name a glTF
              "outputs": {"directories": [output]}}
    replaced = write_bundle(bundle, template, values, assets)
    _note_python(args.python)
    # OpenJD cuts the range into this many contiguous chunks of at most --chunk frames, as even as it can
    # (openjd-cli: 1-37 by 10 is 1-10, 11-19, 20-28, 29-37).
    base, extra = divmod(last - first + 1, tasks)
    sizes = f"{base}-{base + 1}" if extra else f"{base}"
    print(f"wrote {bundle}: {len(template['steps'])} steps ({', '.join(s['name'] for s in template['steps'])}), "
          f"{tasks} render task{'s' if tasks != 1 else ''} of {sizes} frame{'s' if sizes != '1' else ''}{replaced}")
    return EXIT_OK


def command_bundle_regress(args):
    rigs = [r for r in (args.rigs or "").split(",") if r] or list(rig_definitions())
    unknown = [r for r in rigs if r not in rig_definitions()]
    if unknown:
        raise FarmError(f"--rigs: unknown rig {', '.join(unknown)}; rigs: {', '.join(rig_definitions())}")
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if not methods or bad:
        raise FarmError(f"--methods: '{args.methods}': give some of {', '.join(METHODS)}, comma separated")
    if args.frames_per_rig < 1:
        raise FarmError(f"--frames-per-rig: {args.frames_per_rig}; it must be at least 1")
    references = os.path.abspath(args.references or os.path.join(REPO, "tests", "references"))
    if not os.path.isdir(references):
        raise FarmError(f"--references: {references}: no such folder")
    output, bundle = check_output_and_bundle(args)
    template = regress_template(rigs, methods)
    values = {"References": references, "FramesPerRig": args.frames_per_rig, "Resolution": args.resolution,
              "OutputDir": output, "ScriptsDir": SCRIPTS, "Python": args.python}
    assets = {"inputs": {"filenames": [rig_definitions()[r] for r in rigs],
                         "directories": [references, SCRIPTS, os.path.join(REPO, "addon")]},
              "outputs": {"directories": [output]}}
    replaced = write_bundle(bundle, template, values, assets)
    _note_python(args.python)
    print(f"wrote {bundle}: {len(rigs) * len(methods)} check tasks ({len(rigs)} rigs x {len(methods)} methods), "
          f"then Merge{replaced}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# The Bake step (runs where dqskin is: the add-on's bake, then a .blend that needs none)

def command_bake_task(args):
    """Bake each skinned mesh to ``OUTDIR/baked/<mesh>.pc2`` beside ``OUTDIR/baked/baked.blend``.

    The scene is set up as render.py sets it up (engine, resolution, the camera framed on the
    method's own result over the whole scene range); the meshes are hidden from the render and
    their baked copies, played by Blender's Mesh Cache modifier, shown instead. Written in a
    hidden sibling folder, renamed when complete. On SIGTERM (a farm's cancel) it stops within
    a few seconds (``batch.cancel``, as render.py), removes the hidden folder and exits 143 (Ctrl+C: 130).
    """
    from batch import cancel

    staging = []                            # the hidden folder, once made: the watchdog removes it

    def cleanup():
        for folder in staging:
            shutil.rmtree(folder, ignore_errors=True)

    def line():
        return f"{PROG}: bake-task cancelled ({cancel.received()}): nothing was written under {args.output}/baked"
    return cancel.run(lambda: _bake(args, staging), CANCEL_GRACE, cleanup=cleanup, line=line)


def _bake(args, staging_folders):
    import bpy
    from batch import camera, cancel
    from batch import frames as bf
    from batch import scene as setup
    from dqskin.blender import bake as bake_module

    render_script = _load_script("render")
    first, last = parse_frame_range(args.frames)
    label, scene, meshes = render_script.open_source(args.source)
    blend = bf.file_digest(bpy.data.filepath) if meshes is None else None  # (as render.py records it)
    meshes = meshes or setup.skinned_meshes(scene)
    if not meshes:
        raise FarmError(f"{label}: no mesh with an Armature modifier; nothing to bake")
    resolution = render_script.parse_resolution(args.resolution)
    keep_camera = render_script.keeps_camera(scene, args.method, None)
    # As render.py, through batch.scene; the note is what the worker's frames record of their settings
    # (render.py's --assemble and the worker's --skip-existing read it back).
    setup.configure(scene, args.engine, resolution, meshes=meshes,
                    note=render_script.frame_note(label, args.method, engine=args.engine,
                                                  camera="scene" if keep_camera else "auto", blend=blend))
    stage = setup.prepare(scene, meshes, args.method, "dqskin")
    if not keep_camera:                    # as render.py: framed on what is shown, whole range
        camera.frame_camera(scene, stage.objects, range(scene.frame_start, scene.frame_end + 1),
                            set_frame=stage.pose)
    shown = [o.name for o in stage.objects]
    scene.frame_set(scene.frame_start)
    for name in shown:
        obj = bpy.data.objects[name]
        mesh = obj.data if obj.type == 'MESH' else None
        bpy.data.objects.remove(obj)
        if mesh is not None and mesh.users == 0:
            bpy.data.meshes.remove(mesh)
    target = os.path.join(os.path.abspath(args.output), "baked")
    os.makedirs(os.path.dirname(target), exist_ok=True)
    staging = tempfile.mkdtemp(prefix=".baked.partial-", dir=os.path.dirname(target))
    staging_folders.append(staging)
    os.chmod(staging, 0o777 & ~_umask())
    try:
        blend = os.path.join(staging, "baked.blend")
        with _script_support.quiet(True):
            bpy.ops.wm.save_as_mainfile(filepath=blend, relative_remap=True)
        for mesh in [bpy.data.objects[m.name] for m in meshes]:
            started = time.monotonic()
            copy, path = bake_module.bake(scene, mesh, first, last, "PC2",
                                          filepath=f"//{bpy.path.clean_name(mesh.name)}.pc2", method=args.method,
                                          between=cancel.check)  # a signal deferred in a handler stops here
            copy.hide_render = False
            mesh.hide_render = True
            print(f"baked {mesh.name}: frames {first}-{last}, {args.method} -> {os.path.basename(path)} "
                  f"({time.monotonic() - started:.1f} s)", flush=True)
        with _script_support.quiet(True):
            bpy.ops.wm.save_as_mainfile(filepath=blend, relative_remap=True, compress=False)
        for leftover in os.listdir(staging):
            if leftover.endswith(".blend1"):
                os.remove(os.path.join(staging, leftover))
        if os.path.isdir(target):
            shutil.rmtree(target)
        os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    print(f"wrote {os.path.join(target, 'baked.blend')}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# Running a bundle locally

def read_bundle(bundle):
    yaml = _yaml()
    missing = [n for n in BUNDLE_FILES[:2] if not os.path.isfile(os.path.join(bundle, n))]
    if missing:
        raise FarmError(f"{bundle}: not a job bundle (no {', '.join(missing)}); write one with farm.py bundle")
    try:
        with open(os.path.join(bundle, "template.yaml"), encoding="utf-8") as stream:
            template = yaml.safe_load(stream)
        with open(os.path.join(bundle, "parameter_values.yaml"), encoding="utf-8") as stream:
            values = {p["name"]: p["value"] for p in yaml.safe_load(stream)["parameterValues"]}
    except (OSError, yaml.YAMLError, KeyError, TypeError) as error:
        raise FarmError(f"{bundle}: unreadable bundle ({error})")
    return template, values


def step_order(template):
    """Step names, each after the steps it depends on (the template's order among equals)."""
    steps = {s["name"]: [d["dependsOn"] for d in s.get("dependencies", [])] for s in template["steps"]}
    order, seen = [], set()

    def visit(name, path=()):
        if name in path:
            raise FarmError(f"steps depend on each other in a circle: {' -> '.join(path + (name,))}")
        if name not in seen:
            for dep in steps[name]:
                visit(dep, path + (name,))
            seen.add(name)
            order.append(name)
    for name in steps:
        visit(name)
    return order


def task_count(step, values):
    """How many tasks ``step`` has with ``values`` (None when it cannot tell)."""
    space = step.get("parameterSpace")
    if not space:
        return 1
    count = 1
    for p in space["taskParameterDefinitions"]:
        rng = p["range"]
        if isinstance(rng, list):
            count *= len(rng)
        elif p["type"] == "CHUNK[INT]" and rng == "{{Param.Frames}}":
            first, last = parse_frame_range(str(values["Frames"]))
            count *= math.ceil((last - first + 1) / int(values["ChunkSize"]))
        else:
            return None
    return count


def mapping_rules(values, maps):
    """pathmapping-1.0 rules: each ``--map FROM=TO``, and the bundle's checkout to this one when
    the bundle was written in another checkout that is not here."""
    rules = []
    for spec in maps:
        source, sep, destination = spec.partition("=")
        if not sep or not source or not destination:
            raise FarmError(f"--map: '{spec}' is not FROM=TO")
        rules.append((source, destination))
    scripts = str(values.get("ScriptsDir", ""))
    if scripts and not os.path.isdir(scripts) and not any(scripts.startswith(s) for s, _ in rules):
        rules.append((os.path.dirname(scripts), REPO))
    return {"version": "pathmapping-1.0", "path_mapping_rules": [
        {"source_path_format": "POSIX", "source_path": s, "destination_path": d} for s, d in rules]}


# A task's reason for failing, as render.py and regress.py print it ("render.py: error: ...").
_ERROR_LINE = re.compile(r"^\S+\.py: error: ")
# regress.py's verdict (its last two lines): a regression bundle's Merge task states the run's outcome
_VERDICT_LINE = re.compile(r"^(report: \S|\d+ passed, \d+ failed)")


def run_step(openjd, bundle, name, values, rules, total, log_path, echo):
    """``openjd run --step NAME``; prints a line per task; returns (status, failed task or None,
    cancelled). A SIGTERM to this process is passed on to openjd, which cancels its task as a farm would
    (the task's own cancel: one line, exit 143); the log is written to the end."""
    command = [openjd, "run", os.path.join(bundle, "template.yaml"), "--step", name, "--no-run-dependencies"]
    for key, value in values.items():
        command += ["-p", f"{key}={value}"]
    if rules["path_mapping_rules"]:
        command += ["--path-mapping-rules", json.dumps(rules)]
    task, params, started, failed, said = 0, None, None, None, None
    with open(log_path, "a", encoding="utf-8") as log:
        log.write("$ " + " ".join(command) + "\n")
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                   bufsize=1)
        cancelled = []

        def forward(_signum, _frame):
            cancelled.append(True)
            try:
                process.send_signal(signal.SIGTERM)  # openjd cancels its session on SIGTERM, as on Ctrl-C
            except OSError:
                pass

        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, forward) if main else None
        try:
            for raw in process.stdout:
                log.write(raw)
                line = raw.rstrip("\n").split("\t", 1)[-1]
                if line.startswith("--------- Running Task"):
                    task, params, said = task + 1, [], None
                elif said is None and _ERROR_LINE.match(line):
                    said = line.strip()  # the task's own one-line reason (render.py / regress.py)
                elif params is not None and "(" in line and ") = " in line:
                    params.append(line.split("(", 1)[0] + "=" + line.split(") = ", 1)[1])
                elif line.startswith("Command started as pid:"):
                    started = time.monotonic()
                    label = ", ".join(params or []) or "no parameters"
                    print(f"[{name}] task {task}/{total or '?'} ({label}) started, pid {line.split(':')[1].strip()}",
                          flush=True)
                    params = None
                elif line.startswith("Process pid") and "exited with code" in line:
                    code = line.split("exited with code:")[1].split()[0]
                    elapsed = time.monotonic() - (started or time.monotonic())
                    state = ("done" if code == "0" else "cancelled" if code == str(EXIT_CANCELLED)
                             else f"FAILED (exit {code})")
                    if code == str(EXIT_CANCELLED):
                        cancelled.append(True)
                    print(f"[{name}] task {task}/{total or '?'} {state} in {elapsed:.1f} s", flush=True)
                    if code != "0":
                        failed = f"task {task} ({label})" + (f": {said}" if said else "")
                elif "ERROR executing action" in line and failed is None:
                    failed = f"task {task}"
                elif echo and line.strip() and params is None and not line.startswith(("---", "===", "Phase:")):
                    print(f"    {line}", flush=True)
                elif name == MERGE_STEP and _VERDICT_LINE.match(line):  # the run's outcome, failed or not
                    print(f"[{name}] {line.strip()}", flush=True)
        finally:
            status = process.wait()
            if main:
                signal.signal(signal.SIGTERM, previous)
    return status, failed, bool(cancelled)


def command_run(args):
    bundle = os.path.abspath(args.bundle)
    if os.path.isfile(bundle):
        raise FarmError(f"{args.bundle} is a file; give the bundle folder (the one holding template.yaml)")
    if not os.path.isdir(bundle):
        raise FarmError(f"{args.bundle}: no such bundle folder")
    template, values = read_bundle(bundle)
    openjd = _openjd()
    if openjd is None:
        raise FarmError("openjd-cli is not installed: pip install -r requirements.txt (it pins openjd-cli)")
    rules = mapping_rules(values, args.map)
    logs = check_writable_folder(args.logs or os.path.join(bundle, "logs"), "--logs")
    try:
        os.makedirs(logs, exist_ok=True)
    except OSError as error:  # (checked just now; a race or a special file system)
        raise FarmError(f"--logs: {logs} cannot be made ({error.strerror}); choose another folder")
    steps = {s["name"]: s for s in template["steps"]}
    started = time.monotonic()
    for name in step_order(template):
        total = task_count(steps[name], values)
        log_path = os.path.join(logs, f"{name}.log")
        if os.path.exists(log_path):
            os.remove(log_path)
        print(f"[{name}] {total or '?'} task(s); log {log_path}", flush=True)
        step_started = time.monotonic()
        status, failed, cancelled = run_step(openjd, bundle, name, values, rules, total, log_path, args.verbose)
        if cancelled:
            print(f"{PROG}: cancelled during step {name}; finished frames are kept; see {log_path}", file=sys.stderr)
            return EXIT_CANCELLED
        if status != 0:
            print(f"{PROG}: error: step {name} failed at {failed or 'its start'}; see {log_path}", file=sys.stderr)
            return EXIT_FAILED
        print(f"[{name}] done in {time.monotonic() - step_started:.1f} s", flush=True)
    print(f"all {len(steps)} steps done in {time.monotonic() - started:.1f} s")
    return EXIT_OK


# --------------------------------------------------------------------------------------------

def build_parser():
    parser = _Parser(prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
                     description="Write OpenJD job bundles of render.py / regress.py and run them with openjd-cli.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    b = sub.add_parser("bundle", help="a job bundle of render.py: [Bake], Render in chunks, Assemble")
    b.add_argument("source", help="a .blend file or a sample rig name")
    b.add_argument("--method", choices=METHODS,
                   help="default: the method the .blend's modifier stacks hold (DQ Skin's Apply to Stack: what "
                        "the file renders by itself), else dqs")
    b.add_argument("--frames", required=True, help="frame range A-B")
    b.add_argument("--chunk", type=int, required=True, help="frames per render task (>= 1)")
    b.add_argument("--output", required=True, help="output folder on the workers")
    b.add_argument("--bundle", required=True, help="the bundle folder to write")
    b.add_argument("--resolution", default="320x240", help="WxH (default 320x240)")
    b.add_argument("--engine", default="workbench")
    b.add_argument("--bake", action="store_true",
                   help="first bake the skinning to a .pc2 + .blend copy; render tasks then need Blender only")
    b.add_argument("--worker", choices=("bpy", "blender"), default="bpy",
                   help="with --bake: render tasks run the bpy module (default) or a Blender binary")
    b.add_argument("--blender", default="blender", help="with --worker blender: the Blender binary")
    b.add_argument("--python", default=sys.executable, help="the Python with bpy on the workers (default: this one)")
    b.add_argument("--many-tasks", action="store_true", help="allow more than 150 render tasks")
    r = sub.add_parser("bundle-regress", help="a job bundle of regress.py: Check per rig and method, Merge")
    r.add_argument("--output", required=True, help="report folder")
    r.add_argument("--bundle", required=True)
    r.add_argument("--rigs", help="sample rigs, comma separated (default: all)")
    r.add_argument("--methods", default=REGRESS_METHODS, help=f"methods checked per rig (default {REGRESS_METHODS})")
    r.add_argument("--references", help="reference folder (default tests/references)")
    r.add_argument("--frames-per-rig", type=int, default=3)
    r.add_argument("--resolution", default="320x240")
    r.add_argument("--python", default=sys.executable)
    k = sub.add_parser("bake-task", help="(the Bake step of a --bake bundle)")
    k.add_argument("source")
    k.add_argument("--method", default="dqs", choices=BAKE_METHODS)
    k.add_argument("--frames", required=True)
    k.add_argument("--output", required=True)
    k.add_argument("--resolution", default="320x240")
    k.add_argument("--engine", default="workbench")
    u = sub.add_parser("run", help="run a bundle here through openjd run, step by step")
    u.add_argument("bundle")
    u.add_argument("--map", action="append", default=[], metavar="FROM=TO",
                   help="path mapping rule (repeatable): the bundle's path FROM is TO here")
    u.add_argument("--logs", help="folder of the per-step openjd logs (default BUNDLE/logs)")
    u.add_argument("--verbose", action="store_true", help="echo the tasks' own output")
    return parser


def _cancellable(command, args):
    """``command(args)`` stopped by SIGTERM or Ctrl+C with one line and 143 or 130, even while a .blend's
    handlers run (Python's own KeyboardInterrupt raised in one was swallowed by Blender, and the bundle was
    written, status 0). A bundle is put in place only when complete (write_bundle), so nothing needs removing."""
    from batch import cancel

    def line():
        return f"{PROG}: {args.command} cancelled ({cancel.received()}); a bundle is only ever put in place whole"
    return cancel.run(lambda: command(args), CANCEL_GRACE, line=line)


def main(argv=None):
    try:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        command = {"bundle": command_bundle, "bundle-regress": command_bundle_regress,
                   "bake-task": command_bake_task, "run": command_run}[args.command]
        if args.command.startswith("bundle"):
            return _cancellable(command, args)
        return command(args)   # (bake-task guards its bake; run passes SIGTERM on to openjd, and a terminal's
        #                        Ctrl+C reaches openjd itself, in the same process group)
    except SystemExit as done:                  # --help
        return int(done.code or 0)
    except FarmError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as error:
        from dqskin.errors import DqskinError

        render_usage = type(error).__name__ == "UsageError"
        if isinstance(error, DqskinError) or render_usage:
            print(f"{PROG}: error: {error}", file=sys.stderr)
            return EXIT_USAGE
        if isinstance(error, OSError):
            print(f"{PROG}: error: {_script_support.os_error_text(error)}", file=sys.stderr)
            return EXIT_FAILED
        raise


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
