#!/usr/bin/env python3
"""Render a skinned rig headless: the frames as PNG, a contact sheet and an animated GIF.

With the bpy module (Blender 5.0 in the venv):

    python scripts/render.py [SOURCE] [options]

With a Blender binary (for example Debian's Blender 3.4); the arguments after ``--`` are the same:

    blender -b [file.blend] --python scripts/render.py -- [SOURCE] [options]

SOURCE is a .blend file or the name of a sample rig. Without it the file open in Blender is
rendered, or else the sample rig candy_wrapper.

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

Exit status: 0 on success, 2 for bad arguments or a scene that cannot be rendered as asked,
1 when writing fails (for example a full disk). Errors print one line, never a traceback.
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

PROG = "render.py"
DEFAULT_RIG = "candy_wrapper"
EXIT_OK, EXIT_WRITE, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad arguments or a scene that cannot be rendered as asked (exit status 2)."""


# --------------------------------------------------------------------------------------------
# Arguments

class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        raise UsageError(message)


def build_parser():
    parser = _Parser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Render a skinned rig headless: frames as PNG, a contact sheet and an "
                    "animated GIF (or MP4).",
        epilog="examples:\n"
               "  python scripts/render.py candy_wrapper --method compare --frames 1-48\n"
               "  python scripts/render.py shot.blend --method dqs --shard 2/4\n"
               "  blender -b shot.blend --python scripts/render.py -- --method lbs --engine cycles")
    parser.add_argument("source", nargs="?",
                        help="a .blend file or a sample rig name (default: the file open in "
                             f"Blender, else {DEFAULT_RIG})")
    parser.add_argument("--method", default="compare", choices=("lbs", "dqs", "blend", "compare"),
                        help="skinning shown: lbs, dqs, blend (per-vertex mix), or compare (LBS "
                             "and DQS side by side, labelled with volume ratios); default compare")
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
    parser.add_argument("--assemble", action="store_true",
                        help="render nothing; build the contact sheet and animation from the "
                             "frames already in the output folder (after all shards finished)")
    parser.add_argument("--verbose", action="store_true", help="show Blender's own render output")
    return parser


def parse_frames(spec, option="--frames"):
    """``"1-5,8,10-11"`` -> ``[1, 2, 3, 4, 5, 8, 10, 11]`` (sorted, duplicates removed).

    The one frame parser of the scripts (regress.py's configs use it too). A range that ends
    before it starts, a part that is not a number, or a spec naming no frame raises UsageError
    whose message begins with ``option``.
    """
    frames = set()
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                cut = part.index("-", 1)
                start, end = int(part[:cut]), int(part[cut + 1:])
                if end < start:
                    raise UsageError(f"{option}: range '{part}' ends before it starts")
                frames.update(range(start, end + 1))
            else:
                frames.add(int(part))
        except ValueError:
            raise UsageError(f"{option}: '{part}' is not a frame number or a range A-B")
    if not frames:
        raise UsageError(f"{option}: '{spec}' names no frame")
    return sorted(frames)


def parse_shard(spec):
    """``"2/4"`` -> ``(2, 4)``; shard I of N with 1 <= I <= N."""
    try:
        index, count = (int(v) for v in spec.split("/"))
    except ValueError:
        raise UsageError(f"--shard: '{spec}' is not of the form I/N, e.g. 1/4")
    if count < 1 or not 1 <= index <= count:
        raise UsageError(f"--shard: '{spec}' needs 1 <= I <= N")
    return index, count


def shard_frames(frames, index, count):
    """The frames of shard ``index`` (1-based) of ``count``: ``frames[index - 1::count]``."""
    return list(frames)[index - 1::count]


def parse_resolution(spec):
    try:
        width, height = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise UsageError(f"--resolution: '{spec}' is not of the form WxH, e.g. 320x240")
    if not (8 <= width <= 8192 and 8 <= height <= 8192):
        raise UsageError(f"--resolution: {width}x{height} is outside 8..8192 pixels")
    return width, height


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
        if not os.path.isfile(path):
            raise UsageError(f"{source}: no such file")
        try:
            bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
        except RuntimeError as error:
            reason = (str(error).strip().splitlines() or ["unreadable"])[-1]
            reason = reason.removeprefix("Error: ")
            raise UsageError(f"{source}: cannot be opened as a .blend file ({reason})")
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
    frames = parse_frames(args.frames) if args.frames else list(range(first, last + 1))
    outside = [f for f in frames if not first <= f <= last]
    if outside:
        raise UsageError(f"--frames: {_compact(outside)} outside the scene's frame range "
                         f"{first}-{last}")
    mine = shard_frames(frames, *parse_shard(args.shard)) if args.shard else frames
    return frames, mine


def _compact(frames):
    if len(frames) <= 4:
        return ", ".join(map(str, frames))
    return f"{frames[0]}..{frames[-1]} ({len(frames)} frames)"


def frame_name(frame):
    return f"frame_{frame:04d}.png"


def render_frames(scene, stage, frames, out_dir, verbose=False, log=print):
    """Render ``frames`` to ``out_dir`` with progress lines; returns the written paths.

    Each frame is rendered into ``.frame_NNNN.png.partial`` in ``out_dir`` (the output's own
    filesystem, not the temporary folder), decoded, and only then renamed to its final name
    (``dqskin.blender.render.render_frame``).
    """
    from dqskin.blender import render as br

    written = []
    started = time.monotonic()
    for i, frame in enumerate(frames, 1):
        stage.set_frame(frame)
        final = os.path.join(out_dir, frame_name(frame))
        with _script_support.quiet(not verbose):
            br.render_frame(scene, final)
        written.append(final)
        elapsed = time.monotonic() - started
        eta = elapsed / i * (len(frames) - i)
        volumes = "".join(f"  {k} vol {v:.3f}" for k, v in stage.volumes.items())
        log(f"frame {i}/{len(frames)} (scene frame {frame})  elapsed {elapsed:.1f} s  "
            f"eta {eta:.1f} s{volumes}")
    return written


def assemble(out_dir, frames, fps, sheet=True, animation=True, log=print, strict=False):
    """Contact sheet and animation from the frames on disk.

    When frames are missing (other shards still running) this is skipped with a note, or with
    ``strict`` (``--assemble``) refused with an error.
    """
    from dqskin.blender import render as br

    paths = [os.path.join(out_dir, frame_name(f)) for f in frames]
    missing = [f for f, p in zip(frames, paths) if not os.path.isfile(p)]
    if missing and strict:
        raise UsageError(f"--assemble: {len(missing)} of {len(frames)} frames are not in {out_dir} "
                         f"({_compact(missing)}); render them first")
    if missing:
        log(f"note: contact sheet and animation skipped: {len(missing)} of {len(frames)} frames "
            f"not rendered yet ({_compact(missing)}); run with --assemble when all shards are done")
        return []
    images = [br.read_rgb(p) for p in paths]
    scratch = tempfile.mkdtemp(prefix=".dqskin_assemble_", dir=out_dir)   # not TMPDIR: it may be full
    written = []
    try:
        if sheet:
            target = os.path.join(out_dir, "contact_sheet.png")
            br.write_atomic(target, br.png_bytes(contact_sheet(images, frames), scratch))
            written.append(target)
        if animation:
            target = write_animation(out_dir, images, paths, fps, scratch, log)
            if target:
                written.append(target)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    for path in written:
        log(f"wrote {path}")
    return written


def contact_sheet(images, frames, max_columns=6, thumb_width=160, max_thumbs=36):
    """A grid of thumbnails (H, W, 3) uint8, each labelled with its frame number when PIL exists.

    Long sequences show ``max_thumbs`` evenly spaced frames (always the first and the last).
    """
    import numpy as np

    if len(images) > max_thumbs:
        keep = np.linspace(0, len(images) - 1, max_thumbs).round().astype(int)
        images, frames = [images[i] for i in keep], [frames[i] for i in keep]
    height, width = images[0].shape[:2]
    step = max(1, int(np.ceil(width / thumb_width)))
    thumbs = [im[::step, ::step] for im in images]
    th, tw = thumbs[0].shape[:2]
    columns = min(max_columns, len(thumbs))
    rows = -(-len(thumbs) // columns)
    pad = 4
    sheet = np.full((rows * (th + pad) + pad, columns * (tw + pad) + pad, 3), 24, np.uint8)
    for k, thumb in enumerate(thumbs):
        r, c = divmod(k, columns)
        y, x = pad + r * (th + pad), pad + c * (tw + pad)
        sheet[y:y + th, x:x + tw] = thumb
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        return sheet
    picture = Image.fromarray(sheet)
    draw = ImageDraw.Draw(picture)
    for k, frame in enumerate(frames):
        r, c = divmod(k, columns)
        draw.text((pad + c * (tw + pad) + 3, pad + r * (th + pad) + 2), str(frame),
                  fill=(255, 255, 255))
    return np.asarray(picture)


def write_animation(out_dir, images, paths, fps, scratch, log=print):
    """``animation.gif`` with PIL; else ``animation.mp4`` through Blender's FFMPEG output."""
    from dqskin.blender import render as br

    try:
        from PIL import Image
    except ImportError:
        Image = None
    if Image is not None:
        import io
        pictures = [Image.fromarray(im).convert("P", palette=Image.ADAPTIVE, colors=255)
                    for im in images]
        buffer = io.BytesIO()
        pictures[0].save(buffer, format="GIF", save_all=True, append_images=pictures[1:],
                         duration=max(1, int(round(1000.0 / fps))), loop=0)
        target = os.path.join(out_dir, "animation.gif")
        br.write_atomic(target, buffer.getvalue())
        return target
    with _script_support.quiet(True):                    # Blender's "Append frame" lines
        movie = br.encode_movie(paths, fps, scratch)
    if movie is None:
        log("note: animation skipped: this Python has no PIL for a GIF and Blender has no "
            "FFMPEG output for an MP4; the frames and the contact sheet are written")
        return None
    target = os.path.join(out_dir, "animation.mp4")
    with open(movie, "rb") as stream:
        br.write_atomic(target, stream.read())
    return target


# --------------------------------------------------------------------------------------------

def run(args, log=print):
    from dqskin.blender import render as br

    resolution = parse_resolution(args.resolution)
    if args.shard:
        parse_shard(args.shard)
    if args.frames:
        parse_frames(args.frames)
    label, scene, meshes = open_source(args.source)
    out_dir = os.path.abspath(args.output or os.path.join("out", "render", f"{label}_{args.method}"))
    frames, mine = choose_frames(scene, args)
    os.makedirs(out_dir, exist_ok=True)
    if args.assemble:
        assemble(out_dir, frames, args.fps, not args.no_sheet, not args.no_animation, log,
                 strict=True)
        return EXIT_OK

    names = args.objects.split(",") if args.objects else None
    if meshes is None or names:
        meshes = br.skinned_meshes(scene, names)
    if not meshes:
        raise UsageError(f"{label}: no mesh with an Armature modifier in scene '{scene.name}'; "
                         f"nothing to skin")
    # The file's own camera by default, except for compare: its DQS copy stands beside the mesh.
    keep_camera = args.camera == "scene" or (args.camera is None and scene.camera is not None
                                             and args.method != "compare")
    if args.camera == "scene" and scene.camera is None:
        raise UsageError(f"{label}: --camera scene, but scene '{scene.name}' has no camera")
    br.configure(scene, args.engine, resolution, args.samples, args.seed, meshes)
    stage = br.prepare(scene, meshes, args.method, args.skinner, args.blend_group)
    if not keep_camera:
        br.frame_camera(scene, stage.objects, range(scene.frame_start, scene.frame_end + 1),
                        set_frame=stage.set_frame)
    shard = f" (shard {args.shard} of {len(frames)} requested)" if args.shard else ""
    log(f"{label}: {len(mine)} frames{shard}, method {args.method} ({args.skinner}), "
        f"{args.engine} {resolution[0]}x{resolution[1]} -> {out_dir}")
    render_frames(scene, stage, mine, out_dir, args.verbose, log)
    if not (args.no_sheet and args.no_animation):
        assemble(out_dir, frames, args.fps, not args.no_sheet, not args.no_animation, log)
    return EXIT_OK


def main(argv=None):
    """Run the script with ``argv`` (default: the command line); returns the exit status."""
    try:
        args = build_parser().parse_args(_script_support.script_argv(argv))
    except UsageError as error:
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
    from dqskin.blender.render import DiskFullError, RenderSetupError

    try:
        return run(args)
    except (UsageError, RenderSetupError) as error:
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


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
