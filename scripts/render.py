#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Render a skinned rig headless: the frames as PNG, a contact sheet and an animated GIF.

With the bpy module (Blender 5.0 in the venv):

    python scripts/render.py [SOURCE] [options]

With a Blender binary (for example Debian's Blender 3.4); the arguments after ``--`` are the same:

    blender -b [file.blend] --python scripts/render.py -- [SOURCE] [options]

SOURCE is a .blend file or the name of a sample rig. Without it the file open in Blender is
rendered, or else the sample rig candy_wrapper.

``--method`` is lbs, dqs, cor (Centers of Rotation, dqskin's engine only), blend, or compare:
``--methods lbs,dqs,cor`` (the default; any two of them also) side by side, labelled.

Outputs go to ``--output`` (default ``out/render/<source>_<method>/``): ``frame_0001.png`` ...,
``contact_sheet.png`` and ``animation.gif`` (``animation.mp4`` through Blender's FFMPEG output when
the running Python has no PIL). Each file is written under a temporary name in the same folder and
renamed when complete (a frame only after it decoded), so a reader never sees a partial frame.

Split a job over machines with ``--shard I/N`` (I = 1..N): shard I renders every N-th frame of
the requested frames, starting at the I-th; the shards' frames are disjoint and together are
the whole range. The camera is framed on the scene's whole frame range (at most 32 evenly
spaced frames of it), so all shards agree.
When the last shard has finished, ``--assemble`` builds the contact sheet and animation from
the frames on disk without rendering.

Safe to retry and to cancel (a render farm does both): a frame is rendered to ``.frame_NNNN.png.partial``
and renamed only once it decodes, so a retry rewrites frames atomically; ``--skip-existing`` keeps the
frames already complete (they exist under their final name, decode at the requested size and record this
run's settings: each frame's PNG metadata note, ``frame_note``) and renders only the others;
``--assemble`` refuses frames that were not all rendered alike. On SIGTERM (or Ctrl+C, SIGINT) the
script stops within a few seconds (the frame being rendered gets 2 s to finish, then the process ends),
removes the partial file, prints one line and exits with status 143 (130 for Ctrl+C).

Exit status: 0 on success, 2 for bad arguments or a scene that cannot be rendered as asked,
1 when writing fails (for example a full disk), 143 when cancelled by SIGTERM, 130 by Ctrl+C. Errors print one
line, never a traceback.
"""
import argparse
import os
import shutil
import sys
import tempfile
import time

if os.path.dirname(os.path.abspath(__file__)) not in sys.path:    # under a Blender binary,
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # sys.path[0] is not here
import _script_support  # noqa: E402

_script_support.use_checkout_package()

from batch import frames as bf  # noqa: E402
from batch.frames import compact, frame_name, parse_frames, parse_shard, shard_frames  # noqa: E402,F401

from batch import cancel  # noqa: E402  (Cancelled.status: 143 for SIGTERM, 130 for Ctrl+C)
from batch.methods import METHODS  # noqa: E402

PROG = "render.py"
DEFAULT_RIG = "candy_wrapper"
EXIT_OK, EXIT_WRITE, EXIT_USAGE = 0, 1, 2
CANCEL_GRACE = 2.0          # seconds the frame being rendered gets after SIGTERM or Ctrl+C
_DONE = {"rendered": 0}     # frames written by this run, for the cancellation line


class UsageError(Exception):
    """Bad arguments or a scene that cannot be rendered as asked (exit status 2)."""


# --------------------------------------------------------------------------------------------
# Arguments

class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, as every other refusal (no usage block): --help has the options
        raise UsageError(f"{message} (--help lists the options)")


def build_parser():
    parser = _Parser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Render a skinned rig headless: frames as PNG, a contact sheet and an "
                    "animated GIF (or MP4).",
        epilog="examples:\n"
               "  python scripts/render.py candy_wrapper --method compare --frames 1-37\n"
               "  python scripts/render.py shot.blend --method dqs --shard 2/4\n"
               "  blender -b shot.blend --python scripts/render.py -- --method lbs --engine cycles")
    parser.add_argument("source", nargs="?",
                        help="a .blend file or a sample rig name (default: the file open in "
                             f"Blender, else {DEFAULT_RIG})")
    parser.add_argument("--method", default="compare", choices=METHODS,
                        help="skinning shown: lbs, dqs, cor (Centers of Rotation), blend (per-vertex "
                             "LBS/DQS mix), or compare (the --methods side by side, labelled with "
                             "volume ratios); default compare")
    parser.add_argument("--methods", metavar="M,M[,M]",
                        help="for --method compare: two or three of lbs,dqs,cor (default lbs,dqs,cor; "
                             "lbs,dqs with --skinner modifier, which has no CoR)")
    parser.add_argument("--skinner", default="dqskin", choices=("dqskin", "modifier"),
                        help="dqskin's engine through preview objects (default), or Blender's "
                             "Armature modifier with Preserve Volume off/on")
    parser.add_argument("--blend-group", metavar="GROUP",
                        help="vertex group of the per-vertex LBS/DQS mix for --method blend "
                             "(0 = LBS, 1 = DQS; default: the mesh's DQ Skin setting)")
    parser.add_argument("--objects", metavar="NAME[,NAME...]",
                        help="skinned mesh objects to render (default: all armature-skinned meshes)")
    parser.add_argument("--frames", metavar="SPEC",
                        help="frames to render: A-B, A, or a comma list of both, e.g. 1-10,20,30-32 "
                             "(default: the scene's range)")
    parser.add_argument("--shard", metavar="I/N",
                        help="render only shard I of N (I = 1..N): every N-th requested frame "
                             "starting at the I-th")
    parser.add_argument("--engine", default="workbench", choices=("workbench", "cycles"),
                        help="workbench (default, fast, deterministic) or cycles on the CPU")
    parser.add_argument("--samples", type=int, default=16, help="Cycles samples (default 16)")
    parser.add_argument("--seed", type=int, default=0, help="Cycles seed (default 0)")
    parser.add_argument("--resolution", default="320x240", metavar="WxH",
                        help="image size in pixels (default 320x240)")
    parser.add_argument("--camera", choices=("auto", "scene"),
                        help="auto: an orthographic camera framing the rig over the whole range; "
                             "scene: the scene's camera (default: scene if the file has one, "
                             "auto for compare)")
    parser.add_argument("--output", "-o", metavar="DIR",
                        help="output folder (default out/render/<source>_<method>)")
    parser.add_argument("--fps", type=float, default=12.0, help="animation frame rate (default 12)")
    parser.add_argument("--no-sheet", action="store_true", help="do not write the contact sheet")
    parser.add_argument("--no-animation", action="store_true", help="do not write the GIF/MP4")
    parser.add_argument("--skip-existing", action="store_true",
                        help="keep frames already complete in the output folder (under their final "
                             "name, decoding at the requested resolution) and render only the "
                             "missing ones: for a retried farm task")
    parser.add_argument("--assemble", action="store_true",
                        help="render nothing; build the contact sheet and animation from the "
                             "frames already in the output folder (after all shards finished)")
    parser.add_argument("--verbose", action="store_true", help="show Blender's own render output")
    return parser


def parse_resolution(spec):
    """``--resolution WxH`` through the add-on's one validation layer (``dqskin.validate``), so
    render.py and regress.py accept exactly the same sizes."""
    _script_support.use_checkout_package()
    from dqskin import validate

    return validate.resolution(spec)


def check_numbers(args):
    """The numeric options, checked where regress.py checks its own (``dqskin.validate.BOUNDS``):
    type, finiteness and range, one line naming the option, the value and the allowed range."""
    for name, flag in (("fps", "--fps"), ("samples", "--samples"), ("seed", "--seed")):
        setattr(args, name, _script_support.option(name, getattr(args, name), flag))


# --------------------------------------------------------------------------------------------
# Passes

def open_source(source):
    """Load the scene to render; returns ``(label, scene, meshes or None)``.

    A .blend path is opened; a rig name is built by ``dqskin.blender.sample_rigs`` into an empty
    scene. ``None`` keeps the file already open in a Blender binary, else builds the default rig.
    """
    import bpy

    if source is None and bpy.data.filepath:
        return _stem(bpy.data.filepath), bpy.context.scene, None
    source = source or DEFAULT_RIG
    if source.lower().endswith(".blend") or os.sep in source or os.path.exists(source):
        path = os.path.abspath(source)
        if os.path.isdir(path):
            raise UsageError(f"{source}: is a folder, not a .blend file")
        if not os.path.isfile(path):
            raise UsageError(f"{source}: no such file")
        try:
            with _script_support.quiet():              # Blender's own "Read blend" / "Error: ..." lines
                bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
        except RuntimeError as error:
            raise UsageError(f"{source}: cannot be opened as a .blend file "
                             f"({_script_support.open_error_text(path, error)})")
        _script_support.warn_if_newer(PROG, path)
        return _stem(path), bpy.context.scene, None
    try:
        from dqskin.blender import sample_rigs
    except ImportError as error:
        raise UsageError(f"{source}: sample rigs are not available ({error}); pass a .blend file")
    names = list(sample_rigs.available())
    if source not in names:
        raise UsageError(f"{source}: not a .blend file nor a sample rig; rigs: {', '.join(names)}")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with _script_support.quiet(True):                    # the glTF importer's INFO lines
        rig = sample_rigs.build(source)
    return source, bpy.context.scene, [rig["mesh"]]


def _stem(path):
    return os.path.splitext(os.path.basename(path))[0]


def choose_frames(scene, args):
    """Requested frames (validated against the scene's range) and this shard's part of them."""
    first, last = scene.frame_start, scene.frame_end
    frames = parse_frames(args.frames) if args.frames is not None else list(range(first, last + 1))
    outside = [f for f in frames if not first <= f <= last]
    if outside:
        raise UsageError(f"--frames: {compact(outside)} outside the scene's frame range "
                         f"{first}-{last}")
    mine = shard_frames(frames, *parse_shard(args.shard)) if args.shard else frames
    return frames, mine


def render_frames(scene, stage, frames, out_dir, verbose=False, log=print):
    """Render ``frames`` to ``out_dir`` with progress lines; returns the written paths.

    Each frame is rendered into ``.frame_NNNN.png.partial`` in ``out_dir`` (the output's own
    filesystem, not the temporary folder), decoded, and only then renamed to its final name
    (``batch.frames.render_frame``).
    """
    written = []
    started = time.monotonic()
    for i, frame in enumerate(frames, 1):
        cancel.check()  # a signal that came while Blender's handlers ran stops here, between frames
        stage.set_frame(frame)
        final = os.path.join(out_dir, frame_name(frame))
        with _script_support.quiet(not verbose):
            bf.render_frame(scene, final)
        written.append(final)
        _DONE["rendered"] += 1
        elapsed = time.monotonic() - started
        eta = elapsed / i * (len(frames) - i)
        volumes = "".join(f"  {k} vol {v:.3f}" for k, v in stage.volumes.items())
        log(f"frame {i}/{len(frames)} (scene frame {frame})  elapsed {elapsed:.1f} s  "
            f"eta {eta:.1f} s{volumes}")
    return written


def assemble(out_dir, frames, fps, sheet=True, animation=True, log=print, strict=False):
    """Contact sheet and animation from the frames on disk.

    When frames are missing (other shards still running) or were not all rendered with the same
    settings (their metadata notes differ: ``frame_note``), this is skipped with a note, or with
    ``strict`` (``--assemble``) refused.
    """
    from batch import encoders

    paths = [os.path.join(out_dir, frame_name(f)) for f in frames]
    missing = [f for f, p in zip(frames, paths) if not os.path.isfile(p)]
    if missing and strict:
        raise UsageError(f"--assemble: {len(missing)} of {len(frames)} frames are not in {out_dir} "
                         f"({compact(missing)}); render them first")
    if missing:
        log(f"note: contact sheet and animation skipped: {len(missing)} of {len(frames)} frames "
            f"not rendered yet ({compact(missing)}); run with --assemble when all shards are done")
        return []
    images = []
    for path in paths:
        try:
            images.append(bf.read_rgb(path))
        except (OSError, RuntimeError, ValueError) as error:  # (PIL: "image file is truncated", ...)
            raise UsageError(f"{os.path.basename(path)} in {out_dir} cannot be read ({error}); render it again "
                             "(--skip-existing renders only what is missing or broken)") from error
    sizes = sorted({image.shape[:2] for image in images})
    if len(sizes) > 1:
        odd = next(f for f, image in zip(frames, images) if image.shape[:2] != images[0].shape[:2])
        raise UsageError(f"the frames in {out_dir} are not all one size ({' and '.join(f'{w}x{h}' for h, w in sizes)}, "
                         f"frame {odd} differs from frame {frames[0]}); render them again at one --resolution")
    mixed = _mixed_frames(out_dir, frames, paths)
    if mixed and strict:
        raise UsageError(f"--assemble: {mixed}")
    if mixed:
        log(f"note: contact sheet and animation skipped: {mixed}")
        return []
    scratch = tempfile.mkdtemp(prefix=".dqskin_assemble_", dir=out_dir)   # not TMPDIR: it may be full
    written = []
    try:
        if sheet:
            target = os.path.join(out_dir, "contact_sheet.png")
            bf.write_atomic(target, bf.png_bytes(encoders.contact_sheet(images, frames), scratch))
            written.append(target)
        if animation:
            target = encoders.write_animation(out_dir, images, paths, fps, scratch,
                                              quiet=_script_support.quiet(True))  # "Append frame"
            if target:
                written.append(target)
            else:
                log("note: animation skipped: this Python has no PIL for a GIF and Blender has no "
                    "FFMPEG output for an MP4; the frames and the contact sheet are written")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    for path in written:
        log(f"wrote {path}")
    return written


# --------------------------------------------------------------------------------------------

def frame_note(label, method, skinner="dqskin", methods=(), blend_group=None, objects=None,
               engine="workbench", samples=16, seed=0, camera="auto", blend=None):
    """What each frame records of how it was rendered (``batch.frames.settings_note``): the settings
    that change what a frame shows, other than its size (a frame of another size is never kept), as
    resolved (``methods`` the compared ones, ``camera`` "scene" or "auto"; a default spelt out is the
    same setting), and ``blend``, the .blend's ``file_digest`` (another file of the same name, or the
    file edited since, is another source). The output folder, the frames and the shard are not among
    them: a job's shards and retries agree. farm.py's bake records the same for its worker's frames."""
    return bf.settings_note({
        "source": label, "file": blend, "method": method, "skinner": skinner,
        "methods": ",".join(methods) if method == "compare" else None,
        "blend_group": blend_group if method == "blend" else None,
        "objects": ",".join(sorted({n.strip() for n in objects.split(",") if n.strip()})) if objects else None,
        "engine": engine,
        "samples": samples if engine == "cycles" else None, "seed": seed if engine == "cycles" else None,
        "camera": camera,
    })


def keeps_camera(scene, method, camera):
    """Whether the render keeps the scene's camera (``--camera``; by default the file's own, except for
    compare: its DQS copy stands beside the mesh), else frames its own."""
    return camera == "scene" or (camera is None and scene.camera is not None and method != "compare")


def missing_frames(out_dir, frames, resolution, note, log=print):
    """The ``frames`` not yet complete in ``out_dir`` (``--skip-existing``); says how many are kept.

    Complete: ``frame_NNNN.png`` exists, decodes as a ``resolution`` image
    (``batch.frames.complete_frame``) and records ``note`` (it was rendered with this run's settings);
    a cut-off or foreign file, or a frame of other settings, is rendered again.
    """
    width, height = resolution
    missing, other = [], []
    for f in frames:
        path = os.path.join(out_dir, frame_name(f))
        if not bf.complete_frame(path, width, height):
            missing.append(f)
        elif (found := bf.png_note(path)) != note:
            other.append((f, found))
    again = ""
    if other:
        found = bf.describe_notes([n for _, n in other] + [note])
        kinds = sorted(set(found[:-1]))
        again = (f" ({len(other)} of them there but rendered with other settings: {'; '.join(kinds)}; "
                 f"this run: {found[-1]})")
    todo = sorted(missing + [f for f, _ in other])
    log(f"--skip-existing: {len(frames) - len(todo)} of {len(frames)} frames already complete, kept; "
        f"{len(todo)} to render{again}")
    return todo


def _mixed_frames(out_dir, frames, paths):
    """Why the frames cannot make one sheet (they record different settings), or None."""
    notes = [bf.png_note(p) for p in paths]
    distinct = list(dict.fromkeys(notes))
    if len(distinct) > 1:
        texts = bf.describe_notes(distinct)
        groups = []
        for note, text in zip(distinct, texts):
            these = [f for f, n in zip(frames, notes) if n == note]
            groups.append(f"frame{'s' if len(these) > 1 else ''} {compact(these)} {text}")
        return (f"the frames in {out_dir} were not all rendered alike ({'; '.join(groups)}); render them again with "
                f"one set of options (--skip-existing renders only those that differ)")
    return None


def run(args, log=print):
    import bpy
    from batch import camera, scene as setup

    resolution = parse_resolution(args.resolution)
    check_numbers(args)
    if args.shard:
        parse_shard(args.shard)
    if args.frames is not None:         # "" (an empty shell variable) names no frame: not "all frames"
        parse_frames(args.frames)
    if args.objects is not None and not [n for n in args.objects.split(",") if n.strip()]:
        raise UsageError(f"--objects '{args.objects}': names no object; give names or leave the option out")
    if args.output is not None:         # a file, or a folder that cannot be made: before any work
        args.output = _script_support.option_folder(args.output, "--output")
    if args.methods and args.method != "compare":
        raise UsageError(f"--methods {args.methods}: only for --method compare (got --method {args.method})")
    label, scene, meshes = open_source(args.source)
    out_dir = os.path.abspath(args.output or os.path.join("out", "render", f"{label}_{args.method}"))
    frames, mine = choose_frames(scene, args)
    # The output folder is made just before the first frame is rendered: a refused run makes none.
    if args.assemble:
        assemble(out_dir, frames, args.fps, not args.no_sheet, not args.no_animation, log,
                 strict=True)
        return EXIT_OK

    if args.camera == "scene" and scene.camera is None:
        raise UsageError(f"{label}: --camera scene, but scene '{scene.name}' has no camera")
    keep_camera = keeps_camera(scene, args.method, args.camera)
    methods = setup.compare_methods(args.methods, args.skinner) if args.method == "compare" else ()
    blend = bpy.data.filepath if meshes is None else None  # (a sample rig is built, not read)
    record = frame_note(label, args.method, args.skinner, methods, args.blend_group, args.objects, args.engine,
                        args.samples, args.seed, "scene" if keep_camera else "auto",
                        bf.file_digest(blend) if blend else None)
    if args.shard and not mine:
        log(f"--shard {args.shard}: no frame of the {len(frames)} requested falls to this shard; nothing to render")
    if args.skip_existing:
        mine = missing_frames(out_dir, mine, resolution, record, log)
    if not mine:
        if not (args.no_sheet and args.no_animation):
            assemble(out_dir, frames, args.fps, not args.no_sheet, not args.no_animation, log)
        return EXIT_OK
    names = [n.strip() for n in args.objects.split(",") if n.strip()] if args.objects else None
    if meshes is None or names:
        meshes = setup.skinned_meshes(scene, names)
    if not meshes:
        raise UsageError(f"{label}: no mesh with an Armature modifier in scene '{scene.name}'; "
                         f"nothing to skin")
    note = setup.other_method_note(meshes, args.method)
    if note:
        log(note)
    setup.configure(scene, args.engine, resolution, args.samples, args.seed, meshes, note=record)
    stage = setup.prepare(scene, meshes, args.method, args.skinner, args.blend_group, methods=args.methods)
    if not keep_camera:
        camera.frame_camera(scene, stage.objects, range(scene.frame_start, scene.frame_end + 1),
                        set_frame=stage.pose)
    shard = f" (shard {args.shard} of {len(frames)} requested)" if args.shard else ""
    opened = f" ({bpy.data.filepath})" if bpy.data.filepath else ""  # the file Blender read (farm path mapping)
    log(f"{label}{opened}: {len(mine)} frames{shard}, method {args.method} ({args.skinner}), "
        f"{args.engine} {resolution[0]}x{resolution[1]} -> {out_dir}")
    os.makedirs(out_dir, exist_ok=True)  # (not removed on a failed frame: farm tasks share the folder)
    render_frames(scene, stage, mine, out_dir, args.verbose, log)
    if not (args.no_sheet and args.no_animation):
        assemble(out_dir, frames, args.fps, not args.no_sheet, not args.no_animation, log)
    return EXIT_OK


def main(argv=None):
    """Run the script with ``argv`` (default: the command line); returns the exit status."""
    from dqskin.errors import RenderSetupError

    try:
        args = build_parser().parse_args(_script_support.script_argv(argv))
    except (UsageError, RenderSetupError) as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except SystemExit as done:          # --help
        return int(done.code or 0)
    try:
        import bpy  # noqa: F401
    except ImportError:
        print(f"{PROG}: error: no bpy here; run with the venv's Python (bpy module) or "
              f"'blender -b --python {PROG} -- ...'", file=sys.stderr)
        return EXIT_USAGE
    from batch.frames import DiskFullError, remove_partials
    from dqskin.errors import DqskinError

    try:
        return cancel.run(lambda: run(args), CANCEL_GRACE, cleanup=remove_partials, line=_cancelled_line)
    except (UsageError, DqskinError) as error:        # RenderSetupError, SkinningError, ...
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except DiskFullError as error:
        print(f"{PROG}: error: {error.strerror}; the partial file was removed, finished frames "
              f"are kept", file=sys.stderr)
        return EXIT_WRITE
    except OSError as error:
        print(f"{PROG}: error: cannot write output: {_script_support.os_error_text(error)}",
              file=sys.stderr)
        return EXIT_WRITE
    except RuntimeError as error:       # any other Blender operator failure
        print(f"{PROG}: error: Blender: {_script_support.blender_error_text(error)}", file=sys.stderr)
        return EXIT_WRITE
    except (ValueError, OverflowError, ZeroDivisionError) as error:   # input no check caught: one line
        print(f"{PROG}: error: {_script_support.error_text(error)}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        print(f"{PROG}: error: out of memory; render fewer or smaller frames, or a smaller mesh", file=sys.stderr)
        return EXIT_WRITE


def _cancelled_line():
    return (f"{PROG}: cancelled ({cancel.received()}): {_DONE['rendered']} frames finished in this run are kept, "
            f"the frame in progress was removed; rerun with --skip-existing to render the rest")


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
