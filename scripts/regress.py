#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Regression renders: render rigs, compare with references in the repo, write an HTML report.

    python scripts/regress.py                       # the sample rigs, a few frames each
    python scripts/regress.py --config my.toml      # your own .blend files (see regress_config.example.toml)
    python scripts/regress.py --update              # bless failing or new checks (or DQSKIN_TEST_UPDATE=1)

One check is one rig (or configured .blend), method and frame. It has two parts:

- image: the render is compared with ``<references>/<name>_<frame>.png`` on decoded pixels
  (PNG metadata differs between runs). A pixel fails when any channel differs by more than
  ``--fail-threshold`` (default 0.016, on a 0..1 scale); the image fails when more than
  ``--fail-percent`` (default 1) per cent of its pixels fail. These are the numbers of Blender's
  own render tests (``tests/python/modules/render_report.py``, which calls ``idiff -fail 0.016
  -failpercent 1``).
- geometry: the deformed vertex positions of each rendered mesh, in its local space, are
  compared with ``<references>/<name>_<frame>.npz`` (compressed numpy); the check fails when a
  coordinate differs by more than ``--geometry-tolerance`` (default 1e-4 scene units). This
  catches skinning changes that pixels hide.

The report (``<output>/report.html``, default ``out/regress/``) shows per check the new image,
the reference and their difference amplified 16 times, failures first. ``--update`` rewrites
only the parts that fail or have no reference; passing references are left untouched.

Image references depend on the Blender version that drew them (the committed ones: Blender 5.0,
the venv's bpy); geometry does not (Debian's Blender 3.4 matches it to 2e-7). With another
Blender, run ``blender -b --python scripts/regress.py -- --geometry-only``.

On a farm (``scripts/farm.py bundle-regress``) the checks are split into tasks: each task runs
with ``--verdicts FILE`` (its results as JSON: per check key the state passed/failed/updated,
the notes and the image paths; exit 0 whenever its checks ran, failed or not, so the job goes
on), and a last task runs ``--merge DIR [--expect N]``: it reads every verdicts file under DIR
(``*.json``), writes the one ``report.html`` into ``--output`` and prints and exits as a single
run does. ``--expect N`` makes a missing task's file an error. On SIGTERM (a farm's cancel) the
script stops within a few seconds, removes the file in progress, prints one line and exits 143 (Ctrl+C,
SIGINT: the same, 130).

The default references of the sample rigs live in ``tests/references/<rig>/<method>_<frame>.png``
and ``.npz``; their names are ``<rig>/<method>``. Exit status: 0 when every check passes,
1 when one fails, 2 for bad arguments or configuration (and, with ``--merge``, for a missing or
unreadable verdicts file), 143 when cancelled (SIGTERM), 130 for Ctrl+C. The last line reads "N passed, M failed".

A config's check that names no ``method`` checks the one its file's modifier stacks hold (DQ Skin's Apply
to Stack: what the file renders by itself; a line says so), else dqs.

A config is checked field by field by ``dqskin.validate`` before anything renders: a misspelt key
(with the nearest allowed one), a value of the wrong type or out of range is one line naming the
file, the check, the value and what is allowed (exit 2). What only running shows (an unknown rig,
a .blend that does not open, a mesh that cannot be skinned, any error inside one check) fails that
check alone, in one line naming the config file and the check; the others run and the report is
written. Paths the run writes (``--output``, ``--verdicts``) are checked before the first render.
"""
import argparse
import html
import json
import os
import shlex
import shutil
import sys
import tempfile
import time

if os.path.dirname(os.path.abspath(__file__)) not in sys.path:    # under a Blender binary,
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # sys.path[0] is not here
import _script_support  # noqa: E402

_script_support.use_checkout_package()
_REPO = _script_support.REPO

import numpy as np  # noqa: E402

from batch import cancel  # noqa: E402
from batch.frames import compact, parse_frames  # noqa: E402      the scripts' one frame parser
from batch.methods import ENGINE_ONLY, METHODS  # noqa: E402
from dqskin import validate  # noqa: E402
from dqskin.errors import DqskinError, RenderSetupError  # noqa: E402

PROG = "regress.py"
REFERENCES = os.path.join(_REPO, "tests", "references")
DEFAULT_METHODS = ("lbs", "dqs", "cor")
DEFAULT_FRAMES_PER_RIG = 3
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
VERDICTS_FORMAT = "dqskin-regress-verdicts-1"
CANCEL_GRACE = 2.0          # seconds the frame being rendered gets after SIGTERM or Ctrl+C
_SCRATCH = set()            # scratch folders in use: removed on a forced stop too
_DONE = {"checks": 0}       # frames checked by this run, for the cancellation line


class ConfigError(Exception):
    """Bad arguments or configuration (exit status 2)."""


class CheckError(Exception):
    """One check cannot run (unreadable file, nothing skinned, frames outside the range): the
    check fails with this message and the others still run."""


# --------------------------------------------------------------------------------------------
# What to check

class Check:
    """One source (sample rig or .blend), one method, some frames; references under ``name``."""

    def __init__(self, name, method, frames=None, rig=None, file=None, objects=None,
                 skinner="dqskin", blend_group=None):
        self.name, self.method, self.frames = name, method, frames
        self.rig, self.file, self.objects, self.skinner = rig, file, objects, skinner
        self.blend_group = blend_group      # vertex group of method "blend" (None: the mesh's setting)
        self.where = None                   # "<config>: check <i> (<name>)" for a config's check

    def describe(self):
        source = self.rig or os.path.basename(self.file)
        method = (self.method or "the file's method") + (f" of group {self.blend_group}" if self.blend_group else "")
        return f"{self.name} ({source}, {method}, {self.skinner})"


def default_checks(methods=DEFAULT_METHODS, rigs=None, frames_per_rig=DEFAULT_FRAMES_PER_RIG,
                   skinner="dqskin"):
    """Every sample rig of ``sample_rigs.available()`` (or ``rigs``) with each method."""
    from dqskin.blender import sample_rigs

    names = list(sample_rigs.available())
    if rigs:
        unknown = [r for r in rigs if r not in names]
        if unknown:
            raise ConfigError(f"--rigs: unknown rig {', '.join(unknown)}; rigs: {', '.join(names)}")
        names = list(rigs)
    return [Check(f"{rig}/{method}", method, frames=frames_per_rig, rig=rig, skinner=skinner)
            for rig in names for method in methods]


def _validated(check, *args):
    """``dqskin.validate`` with its error as a ConfigError (one line: file or option, value, range)."""
    try:
        return check(*args)
    except ValueError as error:
        raise ConfigError(str(error)) from None


#: The keys a config may have, at its top and in each [[check]] table.
CONFIG_KEYS = ("references", "output", "resolution", "fail_threshold", "fail_percent", "geometry_tolerance", "check")
CHECK_KEYS = ("name", "file", "rig", "objects", "frames", "method", "skinner", "blend_group")


def load_config(path):
    """Read a TOML config: ``{"checks": [Check], "settings": {...}}`` (paths relative to it).

    Every field is checked by the add-on's one validation layer (``dqskin.validate``), so a mistake
    is one line naming the file, the check, the value and what is allowed; a ConfigError (exit 2)
    before anything renders. A rig that is not a sample rig is not such a mistake of the file's
    form: that one check fails when it runs, naming the file, the check and the known rigs.
    """
    data = _validated(validate.toml_file, path)
    _validated(validate.keys, data, CONFIG_KEYS, path)
    base = os.path.dirname(os.path.abspath(path))
    settings = {}
    for key in ("references", "output"):
        if key in data:
            folder = _validated(validate.string, data[key], f"{path}: {key}")
            settings[key] = os.path.normpath(os.path.join(base, folder))
    # The add-on's one validation layer (dqskin.validate): render.py checks the same bounds.
    for key, bound in (("fail_threshold", "threshold"), ("fail_percent", "percent"),
                       ("geometry_tolerance", "tolerance")):
        if key in data:
            settings[key] = _validated(validate.check, bound, data[key], f"{path}: {key}")
    if "resolution" in data:
        settings["resolution"] = _validated(validate.resolution, data["resolution"], f"{path}: resolution")
    if "check" not in data:
        raise ConfigError(f"{path}: no [[check]] tables; add one, e.g. [[check]] name = \"elbow\" rig = \"elbow\" "
                          f"(see scripts/regress_config.example.toml)")
    entries = _validated(validate.tables, data["check"], f"{path}: check", "check")
    if not entries:
        raise ConfigError(f"{path}: no [[check]] tables")
    checks, seen = [], {}
    for i, entry in enumerate(entries, 1):
        where = f"{path}: check {i}"
        _validated(validate.keys, entry, CHECK_KEYS, where)
        if "name" not in entry:
            raise ConfigError(f"{where}: needs a unique 'name' (it names the reference files)")
        name = _validated(validate.relative_name, entry["name"], f"{where}: name")
        if name in seen:
            raise ConfigError(f"{where}: name '{name}' is also check {seen[name]}'s; give each check a unique "
                              f"'name' (it names the reference files)")
        seen[name] = i
        where = f"{where} ({name})"
        if ("file" in entry) == ("rig" in entry):
            raise ConfigError(f"{where}: give exactly one of 'file' or 'rig'")
        method = entry.get("method")  # None: the file's (what its modifier stacks hold), else dqs
        if method is not None or "file" not in entry:
            method = _validated(validate.choice, method or "dqs", f"{where}: method", METHODS)
        skinner = _validated(validate.choice, entry.get("skinner", "dqskin"), f"{where}: skinner",
                             ("dqskin", "modifier"))
        if skinner == "modifier" and method in ENGINE_ONLY:  # a mistake of the config, not a failed check
            raise ConfigError(f"{where}: method '{method}' needs skinner 'dqskin'; Blender's Armature modifier "
                              f"has no {ENGINE_ONLY[method]}")
        blend_group = entry.get("blend_group")
        if blend_group is not None:
            blend_group = _validated(validate.string, blend_group, f"{where}: blend_group")
            if method != "blend":
                raise ConfigError(f"{where}: blend_group (a vertex group name) is for method 'blend' only")
        objects = entry.get("objects")
        if objects is not None:
            objects = _validated(validate.strings, objects, f"{where}: objects")
            if "file" not in entry:
                raise ConfigError(f"{where}: objects (mesh names) is for a check of a 'file'; a sample rig has "
                                  "one mesh")
        frames = _config_frames(entry.get("frames", DEFAULT_FRAMES_PER_RIG), where)
        file = rig = None
        if "file" in entry:
            file = os.path.normpath(os.path.join(base, _validated(validate.string, entry["file"], f"{where}: file")))
            if os.path.isdir(file):
                raise ConfigError(f"{where}: file: {file} is a folder; give a .blend file")
            if not os.path.isfile(file):
                raise ConfigError(f"{where}: {file}: no such file")
        else:
            rig = _validated(validate.string, entry["rig"], f"{where}: rig")
            if rig.endswith(".toml") or "/" in rig or os.sep in rig:
                rig = os.path.normpath(os.path.join(base, rig))      # a definition file, beside the config
        check = Check(name, method, frames=frames, rig=rig, file=file, objects=objects, skinner=skinner,
                      blend_group=blend_group)
        check.where = where
        checks.append(check)
    return {"checks": checks, "settings": settings}


def _config_frames(frames, where):
    """A check's ``frames``: a list of frame numbers, a string like ``"1-10,20"`` (parsed by
    ``batch.frames.parse_frames``, as render.py's --frames) or a count >= 1 of frames spread over the range.
    Anything that selects no frame is a ConfigError; every frame number is in ``validate``'s frame bound."""
    if isinstance(frames, bool):
        pass
    elif isinstance(frames, int):
        if frames < 1:
            raise ConfigError(f"{where}: frames = {frames}: a frame count must be at least 1")
        return frames
    elif isinstance(frames, str):
        try:
            return parse_frames(frames, option=f"{where}: frames")
        except RenderSetupError as error:
            raise ConfigError(str(error))
    elif isinstance(frames, list):
        if not frames:
            raise ConfigError(f"{where}: frames = []: names no frame")
        if all(isinstance(f, int) and not isinstance(f, bool) for f in frames):
            return sorted({_validated(validate.check, "frame", f, f"{where}: frames") for f in frames})
    raise ConfigError(f"{where}: frames = {frames!r} is not a list of frame numbers, a string "
                      f"like '1-10,20' or a count")


def _file_method(check, meshes):
    """The method of a check of a .blend that names none: the one its meshes' modifier stacks hold (DQ Skin's
    Apply to Stack: what the file renders by itself), else dqs; said in one line."""
    from batch import scene as setup

    try:
        held = setup.stacked_method(meshes, "choose one with 'method'")
    except setup.RenderSetupError as error:
        raise CheckError(f"{check.file}: {error}") from None
    if held is not None and check.skinner == "modifier" and held in ENGINE_ONLY:
        raise CheckError(f"{check.file}: its modifier stacks hold {held}, which Blender's Armature modifier "
                         f"does not have ({ENGINE_ONLY[held]}); set 'method', or skinner 'dqskin'")
    print(f"  method {held or 'dqs'}: " + ("the one in the file's modifier stacks (Apply to Stack)" if held
                                            else "no modifier stack of DQ Skin's in the file"), flush=True)
    return held or "dqs"


def pick_frames(scene, wanted, measure_frames=None):
    """The frames of a check: a list as given, or ``wanted`` frames spread over the range."""
    first, last = scene.frame_start, scene.frame_end
    if isinstance(wanted, list):
        outside = [f for f in wanted if not first <= f <= last]
        if outside:
            raise CheckError(f"frames: {compact(outside)} outside the scene's range {first}-{last}")
        return wanted
    pool = list(measure_frames) if measure_frames else list(range(first, last + 1))
    if len(pool) <= wanted:
        return pool
    picks = np.linspace(0, len(pool) - 1, wanted).round().astype(int)
    return sorted({pool[i] for i in picks})


# --------------------------------------------------------------------------------------------
# Comparisons

def compare_images(new, ref, fail_threshold=0.016, fail_percent=1.0):
    """Pixel test of two (H, W, 3) uint8 images; returns ``(ok, failed_percent, diff (H, W, 3) uint8)``.

    A pixel fails when one channel differs by more than ``fail_threshold`` (0..1 scale); the
    image fails when the failed pixels are more than ``fail_percent`` per cent. ``diff`` is the
    absolute difference amplified 16 times (as ``idiff -abs -scale 16``).
    """
    if new.shape != ref.shape:
        return False, 100.0, None
    delta = np.abs(new.astype(np.int16) - ref.astype(np.int16))
    failed = (delta.max(axis=2) / 255.0) > fail_threshold
    percent = 100.0 * float(failed.mean())
    diff = np.clip(delta * 16, 0, 255).astype(np.uint8)
    return percent <= fail_percent, percent, diff


def compare_geometry(new, ref, tolerance=1e-4):
    """Compare ``{key: (N, 3)}`` position sets; returns ``(ok, worst deviation, message)``."""
    if set(new) != set(ref):
        return False, float("inf"), (f"meshes differ: now {', '.join(sorted(new))}, "
                                     f"reference {', '.join(sorted(ref))}")
    worst, where = 0.0, ""
    for key in sorted(new):
        a, b = new[key], ref[key]
        if a.shape != b.shape:
            return False, float("inf"), f"{key}: {a.shape[0]} vertices, reference {b.shape[0]}"
        if a.size:
            deviation = np.abs(a.astype(np.float64) - b.astype(np.float64)).max(axis=1)
            index = int(deviation.argmax())
            if deviation[index] > worst:
                worst, where = float(deviation[index]), f"{key} vertex {index}"
    if worst > tolerance:
        return False, worst, f"vertex moved by {worst:.3g} (> {tolerance:g}) at {where}"
    return True, worst, ""


def read_geometry(path):
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def geometry_bytes(positions):
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **{k: np.asarray(v, np.float32) for k, v in positions.items()})
    return buffer.getvalue()


# --------------------------------------------------------------------------------------------
# Running

class Result:
    def __init__(self, check, frame):
        self.check, self.frame = check, frame
        self.key = check.name if frame is None else f"{check.name}_{frame:04d}"
        self.image_ok = self.geometry_ok = False
        self.image_note = self.geometry_note = ""
        self.updated = []
        self.new_png = self.ref_png = self.diff_png = None

    @property
    def ok(self):
        return self.image_ok and self.geometry_ok


def run_check(check, options, log=print):
    """Render one check's frames, compare each with its references; returns a list of Result."""
    import bpy
    from batch import camera, scene as setup
    from batch import frames as bf

    measure = None
    if check.rig:
        from dqskin.blender import sample_rigs

        try:
            sample_rigs.find_definition(check.rig)
        except DqskinError as error:                      # not a sample rig: this one check fails
            if os.path.isabs(check.rig):
                raise CheckError(f"rig: {error}") from None        # "no such definition file", "is a folder"
            raise CheckError(f"rig '{check.rig}' is not a sample rig; known rigs: "
                             f"{', '.join(sample_rigs.available()) or 'none'} (or a path to a .toml definition)"
                             ) from None
        bpy.ops.wm.read_factory_settings(use_empty=True)
        with _script_support.quiet():                        # the glTF importer's INFO lines
            rig = sample_rigs.build(check.rig)
        scene, meshes = bpy.context.scene, [rig["mesh"]]
        measure = rig.get("measure_frames")
    else:
        if not os.path.isfile(check.file):
            raise CheckError(f"{check.file}: no such file")
        try:
            with _script_support.quiet():              # Blender's own "Read blend" / "Error: ..." lines
                bpy.ops.wm.open_mainfile(filepath=check.file, load_ui=False)
        except RuntimeError as error:
            raise CheckError(f"{check.file}: cannot be opened as a .blend file "
                             f"({_script_support.open_error_text(check.file, error)})")
        _script_support.warn_if_newer(PROG, check.file)
        scene = bpy.context.scene
        meshes = setup.skinned_meshes(scene, check.objects)
        if not meshes:
            raise CheckError(f"{check.file}: no mesh with an Armature modifier")
        if check.method is None:  # what the file renders by itself (Apply to Stack), else dqs
            check.method = _file_method(check, meshes)
    frames = pick_frames(scene, check.frames, measure)
    if not frames:
        raise CheckError("the check selects no frame")
    setup.configure(scene, "workbench", options.resolution, meshes=meshes)
    stage = setup.prepare(scene, meshes, check.method, check.skinner, check.blend_group)
    camera.frame_camera(scene, stage.objects, range(scene.frame_start, scene.frame_end + 1),
                        set_frame=stage.pose)

    results = []
    os.makedirs(options.output, exist_ok=True)
    scratch = tempfile.mkdtemp(prefix=".dqskin_regress_", dir=options.output)  # not TMPDIR: it may be full
    _SCRATCH.add(scratch)
    try:
        for frame in frames:
            cancel.check()  # a signal that came while Blender's handlers ran stops here, between frames
            stage.set_frame(frame)
            result = Result(check, frame)
            result.new_png = os.path.join(options.output, result.key + ".new.png")
            os.makedirs(os.path.dirname(result.new_png), exist_ok=True)
            with _script_support.quiet():
                new = bf.render_frame(scene, result.new_png)     # decoded before it is named
            judge(result, new, stage.positions(), options, scratch)
            results.append(result)
            _DONE["checks"] += 1
            log(_status_line(result))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        _SCRATCH.discard(scratch)
    return results


def _read_reference(result, kind, read, path):
    """``read(path)``, or None after marking that one check failed, naming the file (a corrupt or
    truncated reference fails its check; the run goes on, and ``--update`` rewrites it)."""
    try:
        return read(path)
    except Exception as error:  # noqa: BLE001 (PIL and numpy raise OSError, ValueError, EOFError, BadZipFile ...)
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        note = f"cannot read the reference {path}: {reason}; check it or rewrite it with --update"
        setattr(result, f"{kind}_ok", False)
        setattr(result, f"{kind}_note", note)
        return None


def judge(result, new, positions, options, scratch):
    """Compare one frame (``new``: its decoded pixels (H, W, 3) uint8, already written to
    ``result.new_png``) with its references, write report images, bless when updating."""
    from batch import frames as bf

    ref_png = os.path.join(options.references, result.key + ".png")
    ref_npz = os.path.join(options.references, result.key + ".npz")
    out_base = os.path.join(options.output, result.key)

    if options.geometry_only:
        result.image_ok, result.image_note = True, "not compared (--geometry-only)"
    elif os.path.isfile(ref_png) and (ref := _read_reference(result, "image", bf.read_rgb, ref_png)) is not None:
        result.ref_png = out_base + ".ref.png"
        shutil.copyfile(ref_png, result.ref_png)
        ok, percent, diff = compare_images(new, ref, options.fail_threshold, options.fail_percent)
        result.image_ok = ok
        if diff is None:
            result.image_note = f"size {new.shape[1]}x{new.shape[0]}, reference {ref.shape[1]}x{ref.shape[0]}"
        else:
            result.diff_png = out_base + ".diff.png"
            bf.write_atomic(result.diff_png, bf.png_bytes(diff, scratch))
            result.image_note = f"{percent:.2f}% pixels differ (limit {options.fail_percent:g}%)"
    elif not os.path.isfile(ref_png):
        result.image_note = _NO_IMAGE
    geometry = _read_reference(result, "geometry", read_geometry, ref_npz) if os.path.isfile(ref_npz) else None
    if geometry is not None:
        ok, worst, message = compare_geometry(positions, geometry, options.geometry_tolerance)
        result.geometry_ok = ok
        result.geometry_note = message or f"max deviation {worst:.2g}"
    elif not os.path.isfile(ref_npz):
        result.geometry_note = _NO_GEOMETRY

    if options.update:
        os.makedirs(os.path.dirname(ref_png), exist_ok=True)
        if not result.image_ok:
            bf.write_atomic(ref_png, bf.png_bytes(new, scratch))
            result.updated.append(os.path.relpath(ref_png, options.references))
        if not result.geometry_ok:
            bf.write_atomic(ref_npz, geometry_bytes(positions))
            result.updated.append(os.path.relpath(ref_npz, options.references))
    return result


def _status_line(result):
    state = "OK    " if result.ok else ("UPDATED" if result.updated else "FAILED")
    if result.image_note == result.geometry_note and result.image_note.startswith("not run: "):
        return f"[{state:^8}] {result.key}: {result.image_note}"      # one reason, said once
    line = f"[{state:^8}] {result.key}: image {result.image_note}; geometry {result.geometry_note}"
    if result.updated:
        line += f"; wrote {', '.join(result.updated)}"
    return line


# --------------------------------------------------------------------------------------------
# Report

_CSS = """
body { font-family: sans-serif; margin: 1.5em; background: #fafafa; color: #222; }
table { border-collapse: collapse; }
td, th { border-bottom: 1px solid #ccc; padding: 6px 10px; text-align: left; vertical-align: top; }
th { background: #333; color: #fff; }
tr.failed { background: #fbe3e3; }
tr.updated { background: #fff4d6; }
img { width: 320px; image-rendering: pixelated; background: #000; }
.note { font-size: 90%; color: #555; }
.banner { padding: 0.7em 1em; margin-bottom: 1em; border-radius: 4px; }
.bad { background: #f5c6cb; } .good { background: #c3e6cb; }
"""


def _blender_version():
    import bpy

    return bpy.app.version_string


def record(result):
    """One check's result as a plain dict (what the report and a verdicts file hold); image paths absolute."""
    state = "passed" if result.ok else ("updated" if result.updated else "failed")
    return {"key": result.key, "state": state, "describe": result.check.describe(),
            "image_note": result.image_note, "geometry_note": result.geometry_note,
            "updated": list(result.updated),
            "images": {"new": result.new_png, "ref": result.ref_png, "diff": result.diff_png}}


def counts(records):
    """``(passed, failed, updated)`` of records."""
    states = [r["state"] for r in records]
    return states.count("passed"), states.count("failed"), states.count("updated")


def write_report(records, options, elapsed, blender=None):
    """``<output>/report.html``: per check new / reference / amplified diff, failures first."""
    from batch import frames as bf

    path = os.path.join(options.output, "report.html")
    ordered = sorted(records, key=lambda r: (r["state"] != "failed", r["key"]))
    failed = counts(records)[1]
    rows = []
    for r in ordered:
        state = r["state"]

        def cell(p):
            if not p:
                return "<td class='note'>none</td>"
            rel = os.path.relpath(p, options.output).replace(os.sep, "/")
            return f"<td><img src='{html.escape(rel)}' alt='{html.escape(rel)}'></td>"

        notes = (f"image: {html.escape(r['image_note'])}<br>geometry: {html.escape(r['geometry_note'])}")
        if r["updated"]:
            notes += "<br>updated: " + html.escape(", ".join(r["updated"]))
        images = r["images"]
        rows.append(f"<tr class='{state}'><td><b>{html.escape(r['key'])}</b><br>{state}<br>"
                    f"<span class='note'>{html.escape(r['describe'])}<br>{notes}</span></td>"
                    f"{cell(images['new'])}{cell(images['ref'])}{cell(images['diff'])}</tr>")
    if failed:
        bless = "python scripts/regress.py" + (f" --config {shlex.quote(options.config)}"
                                               if getattr(options, "config", None) else "") + " --update"
        banner = (f"<div class='banner bad'>{failed} of {len(records)} checks failed. If the change "
                  f"is intended, bless it: <code>{html.escape(bless)}</code> (or "
                  f"<code>DQSKIN_TEST_UPDATE=1</code>) rewrites only failing or new references.</div>")
    else:
        banner = f"<div class='banner good'>All {len(records)} checks passed.</div>"
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>dqskin regression report"
            f"</title><style>{_CSS}</style></head><body><h1>dqskin regression report</h1>{banner}"
            f"<p class='note'>pixel fails above {options.fail_threshold:g} per channel; image fails "
            f"above {options.fail_percent:g}% failed pixels; geometry tolerance "
            f"{options.geometry_tolerance:g}; diff amplified 16x; {elapsed:.1f} s; "
            f"Blender {html.escape(blender or _blender_version())}</p>"
            f"<table><tr><th>Check</th><th>New</th><th>Reference</th><th>Diff</th></tr>"
            f"{''.join(rows)}</table></body></html>")
    os.makedirs(options.output, exist_ok=True)
    bf.write_atomic(path, page.encode("utf-8"))
    return path


# --------------------------------------------------------------------------------------------
# Farm tasks: verdicts files and their merge

def write_verdicts(path, records, options, elapsed):
    """The task's results as JSON at ``path`` (written atomically); image paths relative to its folder,
    so the file stays right when the folder is mapped to another path on the merging machine."""
    from batch import frames as bf

    folder = os.path.dirname(path)

    def rel(p):
        return None if not p else os.path.relpath(p, folder).replace(os.sep, "/")
    checks = {r["key"]: {**{k: v for k, v in r.items() if k not in ("key", "images")},
                         "images": {k: rel(v) for k, v in r["images"].items()}} for r in records}
    document = {"format": VERDICTS_FORMAT, "blender": _blender_version(), "elapsed": elapsed,
                "settings": {"fail_threshold": options.fail_threshold, "fail_percent": options.fail_percent,
                             "geometry_tolerance": options.geometry_tolerance},
                "checks": checks}
    os.makedirs(folder, exist_ok=True)
    bf.write_atomic(path, json.dumps(document, indent=1).encode("utf-8"))
    return path


def read_verdicts(folder, expect=None):
    """Every verdicts file under ``folder`` -> ``(records, documents)``; ConfigError when one is
    unreadable, a check appears twice, or (``expect``) the number of files is not ``expect``."""
    if os.path.isfile(folder):
        raise ConfigError(f"--merge: {folder}: is a file; give the folder holding the tasks' verdicts files")
    if not os.path.isdir(folder):
        raise ConfigError(f"--merge: {folder}: no such folder")
    if expect is not None and expect < 1:
        raise ConfigError(f"--expect {expect}: the number of verdicts files must be at least 1")
    paths = sorted(os.path.join(root, name) for root, _, names in os.walk(folder)
                   for name in names if name.endswith(".json"))
    if expect is not None and len(paths) != expect:
        raise ConfigError(f"--merge: {len(paths)} verdicts files in {folder}, --expect {expect}: "
                          f"a task did not finish; rerun it")
    if not paths:
        raise ConfigError(f"--merge: no verdicts file (*.json) in {folder}; run the checks with --verdicts first")
    records, documents, seen = [], [], {}
    for path in paths:
        try:
            with open(path, encoding="utf-8") as stream:
                document = json.load(stream)
            if document.get("format") != VERDICTS_FORMAT:
                raise ValueError(f"format is not {VERDICTS_FORMAT}")
            base = os.path.dirname(path)
            for key, check in document["checks"].items():
                if key in seen:
                    raise ValueError(f"check {key} is also in {seen[key]}")
                seen[key] = path
                if check["state"] not in ("passed", "failed", "updated"):
                    raise ValueError(f"check {key}: state {check['state']!r}")
                images = {k: (os.path.normpath(os.path.join(base, v)) if v else None)
                          for k, v in check["images"].items()}
                records.append({**check, "key": key, "images": images})
            documents.append(document)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise ConfigError(f"--merge: {path}: unreadable verdicts file ({error}); rerun its task")
    return records, documents


def merge(args):
    """``--merge DIR``: one report and the exit status of a single run, from the tasks' verdicts."""
    records, documents = read_verdicts(os.path.abspath(args.merge), args.expect)
    settings = documents[0]["settings"]
    options = argparse.Namespace(output=os.path.abspath(args.output or os.path.join("out", "regress")),
                                 **settings)
    elapsed = sum(float(d.get("elapsed", 0.0)) for d in documents)
    blenders = sorted({str(d.get("blender", "?")) for d in documents})
    report = write_report(records, options, elapsed, ", ".join(blenders))
    print(f"merged {len(documents)} verdicts files of {os.path.abspath(args.merge)} ({len(records)} checks)")
    return _finish(records, report, elapsed)


_NO_IMAGE, _NO_GEOMETRY = "no reference image", "no reference geometry"


def _finish(records, report, elapsed, references=None):
    passed, failed, updated = counts(records)
    print(f"report: {report}")
    lacking = [r for r in records if r["state"] == "failed" and r["geometry_note"] == _NO_GEOMETRY
               and r["image_note"] in (_NO_IMAGE, "not compared (--geometry-only)")]
    if references is not None and failed and len(lacking) == failed:  # (a first run, or a misspelt folder)
        which = "the failed check" if failed == 1 else f"any of the {failed} failed checks"
        print(f"note: {references} holds no reference for {which}: make them with --update, or check --references")
    tail = f", {updated} updated" if updated else ""
    print(f"{passed} passed, {failed} failed{tail} in {elapsed:.1f} s")
    return EXIT_FAILED if failed else EXIT_OK


# --------------------------------------------------------------------------------------------

def build_parser():
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Regression renders of the sample rigs (or your .blend files): images and "
                    "deformed geometry against references, with an HTML report.")
    parser.add_argument("--config", help="TOML file of checks on your own .blend files "
                                         "(see scripts/regress_config.example.toml)")
    parser.add_argument("--references", help=f"reference folder (default {os.path.relpath(REFERENCES, _REPO)}, "
                                             "or the config's 'references')")
    parser.add_argument("--output", help="report folder (default out/regress)")
    parser.add_argument("--rigs", help="sample rigs to check, comma separated (default: all)")
    parser.add_argument("--methods", default=None,
                        help="methods checked per sample rig (default lbs,dqs,cor; lbs,dqs with --skinner modifier)")
    parser.add_argument("--skinner", default="dqskin", choices=("dqskin", "modifier"),
                        help="skinning of the sample-rig checks: dqskin's engine (default) or "
                             "Blender's Armature modifier")
    parser.add_argument("--frames-per-rig", type=int, default=DEFAULT_FRAMES_PER_RIG,
                        help="frames per sample rig, spread over its measure frames (default 3)")
    parser.add_argument("--resolution", default=None, metavar="WxH", help="default 320x240")
    parser.add_argument("--fail-threshold", type=float, default=None,
                        help="per-channel difference (0..1) above which a pixel fails (default 0.016)")
    parser.add_argument("--fail-percent", type=float, default=None,
                        help="per cent of failed pixels above which an image fails (default 1)")
    parser.add_argument("--geometry-tolerance", type=float, default=None,
                        help="largest allowed vertex coordinate change (default 1e-4)")
    parser.add_argument("--geometry-only", action="store_true",
                        help="compare vertex positions only: for another Blender version, whose "
                             "Workbench draws slightly different pixels (references: Blender 5.0)")
    parser.add_argument("--update", action="store_true",
                        help="write references for failing or new checks (also DQSKIN_TEST_UPDATE=1)")
    parser.add_argument("--verdicts", metavar="FILE",
                        help="also write the results as JSON to FILE and exit 0 whenever the checks ran, "
                             "failed or not (a farm task; --merge gives the verdict)")
    parser.add_argument("--merge", metavar="DIR",
                        help="render nothing: read every verdicts file (*.json) under DIR, write the one "
                             "report into --output, print and exit as a single run")
    parser.add_argument("--expect", type=int, metavar="N",
                        help="with --merge: the number of verdicts files there must be (one per task)")
    return parser


def options_from(args):
    settings = {}
    checks = None
    if args.config:
        config = load_config(args.config)
        checks, settings = config["checks"], config["settings"]
    else:
        given = args.methods
        if given is None:  # the default: what the chosen skinner has
            given = ",".join(m for m in DEFAULT_METHODS if args.skinner == "dqskin" or m not in ENGINE_ONLY)
        methods = [m.strip() for m in given.split(",") if m.strip()]
        if not methods:
            raise ConfigError("--methods: no method given; e.g. --methods lbs,dqs")
        bad = [m for m in methods if m not in METHODS]
        if bad:
            raise ConfigError(f"--methods: {', '.join(bad)} is not lbs, dqs, cor, blend or compare")
        twice = sorted({m for m in methods if methods.count(m) > 1})
        if twice:
            raise ConfigError(f"--methods {given}: {', '.join(twice)} given twice; name each method once")
        lacking = [m for m in methods if m in ENGINE_ONLY] if args.skinner == "modifier" else []
        if lacking:  # a mistake of the command, not a failed check (as a config's check says)
            raise ConfigError(f"--skinner modifier: Blender's Armature modifier has no {', '.join(lacking)}; "
                              "leave it out of --methods or use --skinner dqskin")
        rigs = [r.strip() for r in args.rigs.split(",") if r.strip()] if args.rigs is not None else None
        if rigs is not None and not rigs:
            raise ConfigError(f"--rigs '{args.rigs}': names no rig; e.g. --rigs elbow,chain, or leave it out for all")
        if args.frames_per_rig < 1:
            raise ConfigError(f"--frames-per-rig: {args.frames_per_rig}; it must be at least 1")
        checks = default_checks(methods, rigs, args.frames_per_rig, args.skinner)
    # Folders and files a run writes, checked before anything renders (a file named like the output
    # folder was found only after every check had rendered).
    output = _validated(validate.output_folder, args.output or settings.get("output", os.path.join("out", "regress")),
                        "--output" if args.output or not args.config else f"{args.config}: output")
    references = os.path.abspath(args.references or settings.get("references", REFERENCES))
    where = "--references" if args.references or not args.config else f"{args.config}: references"
    if os.path.exists(references) and not os.path.isdir(references):
        raise ConfigError(f"{where}: '{references}' is a file, not a folder of reference images")
    update = args.update or os.environ.get("DQSKIN_TEST_UPDATE", "") not in ("", "0")
    if update:  # it writes there: refused before anything renders, as --output is
        _validated(validate.output_folder, references, where)
    if args.verdicts:
        _validated(validate.output_file, args.verdicts, "--verdicts", ".json")
    resolution = settings.get("resolution", (320, 240))
    if args.resolution:
        resolution = _validated(validate.resolution, args.resolution, "--resolution")
    for flag, value, bound in (("--fail-threshold", args.fail_threshold, "threshold"),
                               ("--fail-percent", args.fail_percent, "percent"),
                               ("--geometry-tolerance", args.geometry_tolerance, "tolerance")):
        if value is not None:
            _validated(validate.check, bound, value, flag)
    options = argparse.Namespace(
        references=references,
        output=output,
        resolution=resolution,
        fail_threshold=_pick(args.fail_threshold, settings, "fail_threshold", 0.016),
        fail_percent=_pick(args.fail_percent, settings, "fail_percent", 1.0),
        geometry_tolerance=_pick(args.geometry_tolerance, settings, "geometry_tolerance", 1e-4),
        update=update,
        geometry_only=args.geometry_only,
        config=args.config,
    )
    return checks, options


def _pick(value, settings, key, default):
    return value if value is not None else settings.get(key, default)


def main(argv=None):
    try:
        args = build_parser().parse_args(_script_support.script_argv(argv))   # after "--" in Blender
    except SystemExit as done:          # --help, or argparse's own usage error (status 2)
        return int(done.code or 0)
    from batch.frames import remove_partials

    def cleanup():
        remove_partials()
        for folder in list(_SCRATCH):
            shutil.rmtree(folder, ignore_errors=True)

    return cancel.run(lambda: _main(args), CANCEL_GRACE, cleanup=cleanup, line=_cancelled_line)


def _cancelled_line():
    return (f"{PROG}: cancelled ({cancel.received()}) after {_DONE['checks']} checked frames; the frame in progress "
            f"was removed, no report or verdicts written; run it again")


def _main(args):
    started = time.monotonic()
    results = []
    if args.merge:
        if args.verdicts or args.update or args.config:
            print(f"{PROG}: error: --merge renders nothing: it takes --output and --expect only", file=sys.stderr)
            return EXIT_USAGE
        try:
            return merge(args)
        except ConfigError as error:
            print(f"{PROG}: error: {error}", file=sys.stderr)
            return EXIT_USAGE
        except OSError as error:
            print(f"{PROG}: error: cannot write: {_script_support.os_error_text(error)}", file=sys.stderr)
            return EXIT_FAILED
    if args.expect is not None:
        print(f"{PROG}: error: --expect is for --merge", file=sys.stderr)
        return EXIT_USAGE
    try:
        checks, options = options_from(args)          # a bad config fails before bpy loads
    except ConfigError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except ImportError as error:
        print(f"{PROG}: error: {error}; run with the venv's Python (bpy module)", file=sys.stderr)
        return EXIT_USAGE
    try:
        import bpy  # noqa: F401
    except ImportError:
        print(f"{PROG}: error: no bpy here; run with the venv's Python", file=sys.stderr)
        return EXIT_USAGE
    try:
        os.makedirs(options.output, exist_ok=True)
        for check in checks:
            cancel.check()
            print(f"{check.describe()}", flush=True)
            try:
                results.extend(run_check(check, options))
            except (CheckError, ValueError, OverflowError, MemoryError, RuntimeError) as error:
                # DqskinError (a ValueError), a ValueError no check caught (e.g. a metric of a zero-scale
                # bone), Blender refusing an operation, no memory: that one check fails, in one line.
                failed = Result(check, None)
                where = getattr(check, "where", None)      # a config's check: name its file and number
                if isinstance(error, MemoryError):
                    error = "out of memory; use fewer frames or a smaller mesh"
                elif isinstance(error, RuntimeError):
                    error = f"Blender: {_script_support.blender_error_text(error)}"
                else:
                    error = _script_support.error_text(error)
                text = f"{where}: {error}" if where and not error.startswith(where) else error
                failed.image_note = failed.geometry_note = f"not run: {text}"
                results.append(failed)
                print(_status_line(failed), flush=True)
        elapsed = time.monotonic() - started
        records = [record(r) for r in results]
        report = write_report(records, options, elapsed)
        if args.verdicts:
            write_verdicts(os.path.abspath(args.verdicts), records, options, elapsed)
    except ConfigError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as error:            # a full disk, an unwritable folder, Blender cannot write
        print(f"{PROG}: error: cannot write: {_script_support.os_error_text(error)}", file=sys.stderr)
        return EXIT_FAILED
    except RuntimeError as error:       # any other Blender operator failure
        print(f"{PROG}: error: Blender: {_script_support.blender_error_text(error)}", file=sys.stderr)
        return EXIT_FAILED
    if args.verdicts:
        print(f"verdicts: {os.path.abspath(args.verdicts)} (exit 0: the checks ran; --merge gives the verdict)")
    status = _finish(records, report, elapsed, options.references)
    return EXIT_OK if args.verdicts else status


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
