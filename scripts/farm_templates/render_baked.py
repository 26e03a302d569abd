# SPDX-License-Identifier: GPL-3.0-or-later
"""Render frames of a baked .blend with Blender alone: no dqskin, no checkout, only bpy and the stdlib.

farm.py embeds this file into the Render step of a ``bundle --bake`` job, so a worker needs
nothing but Blender and the baked .blend with its .pc2 beside it (played by Blender's own Mesh
Cache modifier). It runs under the bpy module or a Blender binary:

    python render_baked.py --blend baked.blend --frames 1-4 --output DIR [--skip-existing]
    blender -b --python render_baked.py -- --blend baked.blend --frames 1-4 --output DIR

Each frame is rendered to ``.frame_NNNN.png.partial`` in DIR, loaded back by Blender (its size
checked) and only then renamed to ``frame_NNNN.png``. ``--skip-existing`` keeps frames already
there that decode and record the baked file's settings (its metadata note, which farm.py's bake
set and every frame written here carries), so a retried task renders only what is missing, and a
frame left by a job of other settings in the same folder is rendered again. On SIGTERM (a farm's
cancel) it stops after the frame being rendered, removes that frame's partial file and exits
143. Exit status 0 on success, 2 for bad arguments, 1 when a frame cannot be written.
"""
import argparse
import os
import signal
import struct
import sys

PROG = "render_baked.py"


class Cancelled(BaseException):
    """SIGTERM arrived (a BaseException: no ``except Exception`` on the way swallows it)."""


_CANCELLED = [False]


def _inside_blender(frame):
    """True inside a render engine's Python callback (Cycles renders a frame in one) or a handler:
    Blender catches what is raised there, prints it and renders on."""
    bpy = sys.modules.get("bpy")
    engine = getattr(getattr(bpy, "types", None), "RenderEngine", None)
    handlers = getattr(getattr(bpy, "app", None), "handlers", None)
    codes = {getattr(f, "__code__", None) for name in dir(handlers or ())
             for f in (getattr(handlers, name, None) if isinstance(getattr(handlers, name, None), list) else ())}
    while frame is not None:
        if frame.f_code in codes or (engine is not None and isinstance(frame.f_locals.get("self"), engine)):
            return True
        frame = frame.f_back
    return False


def _on_sigterm(signum, frame):
    _CANCELLED[0] = True
    if not _inside_blender(frame):
        raise Cancelled()  # (else the frame loop stops once the frame in progress is done)


def parse_range(spec):
    try:
        first, _, last = spec.partition("-")
        first, last = int(first), int(last or first)
    except ValueError:
        raise SystemExit(f"{PROG}: error: --frames: '{spec}' is not A-B or A")
    if last < first:
        raise SystemExit(f"{PROG}: error: --frames: '{spec}' ends before it starts")
    return list(range(first, last + 1))


def png_note(path):
    """The PNG's metadata note (its tEXt chunk "Note"), or None. (A copy of scripts/batch/frames.py's:
    the worker has nothing of ours to import.)"""
    try:
        with open(path, "rb") as stream:
            if stream.read(8) != b"\x89PNG\r\n\x1a\n":
                return None
            while True:
                head = stream.read(8)
                if len(head) < 8:
                    return None
                length, kind = struct.unpack(">I4s", head)
                if kind == b"IEND":
                    return None
                if kind != b"tEXt":
                    stream.seek(length + 4, os.SEEK_CUR)
                    continue
                body = stream.read(length)
                stream.seek(4, os.SEEK_CUR)
                key, _, value = body.partition(b"\0")
                if key == b"Note":
                    return value.decode("latin-1")
    except OSError:
        return None


def decodes(bpy, path, width, height):
    """True when Blender reads ``path`` as an image of ``width`` x ``height`` pixels."""
    try:
        image = bpy.data.images.load(path, check_existing=False)
    except RuntimeError:
        return False
    try:
        if tuple(image.size) != (width, height):
            return False
        return len(image.pixels) == width * height * image.channels   # reads every pixel
    finally:
        bpy.data.images.remove(image)


def main(argv):
    parser = argparse.ArgumentParser(prog=PROG)
    parser.add_argument("--blend", required=True)
    parser.add_argument("--frames", required=True, help="A-B")
    parser.add_argument("--output", required=True)
    parser.add_argument("--skip-existing", action="store_true")
    args = parser.parse_args(argv)
    frames = parse_range(args.frames)
    if not os.path.isfile(args.blend):
        print(f"{PROG}: error: {args.blend}: no such file", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _on_sigterm)
    partial = None
    try:
        import bpy

        if os.path.abspath(bpy.data.filepath or "") != os.path.abspath(args.blend):
            bpy.ops.wm.open_mainfile(filepath=args.blend, load_ui=False)
        scene = bpy.context.scene
        r = scene.render
        width = r.resolution_x * r.resolution_percentage // 100
        height = r.resolution_y * r.resolution_percentage // 100
        note = r.stamp_note_text if r.use_stamp_note else None
        os.makedirs(args.output, exist_ok=True)
        for i, frame in enumerate(frames, 1):
            final = os.path.join(args.output, f"frame_{frame:04d}.png")
            if (args.skip_existing and os.path.isfile(final) and png_note(final) == note
                    and decodes(bpy, final, width, height)):
                print(f"frame {i}/{len(frames)} (scene frame {frame}) kept", flush=True)
                continue
            partial = os.path.join(args.output, f".frame_{frame:04d}.png.partial")
            scene.frame_set(frame)
            r.filepath, r.use_file_extension = partial, False
            bpy.ops.render.render(write_still=True)
            if not decodes(bpy, partial, width, height):
                print(f"{PROG}: error: Blender wrote an unreadable image for {final}", file=sys.stderr)
                return 1
            os.replace(partial, final)
            partial = None
            print(f"frame {i}/{len(frames)} (scene frame {frame}) rendered", flush=True)
            if _CANCELLED[0]:  # (it arrived inside Blender's render: the frame is done and kept)
                raise Cancelled()
    except Cancelled:
        print(f"{PROG}: cancelled (SIGTERM); finished frames are kept", file=sys.stderr, flush=True)
        return 143
    except (OSError, RuntimeError) as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 1
    finally:
        if partial and os.path.exists(partial):
            os.remove(partial)
    return 0


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    status = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    # Blender's own exit path is not needed (and some versions crash there), but it would remove
    # Blender's session temp folder (bpy.app.tempdir, blender_XXXXXX): remove it here.
    tempdir = os.path.normpath(getattr(getattr(sys.modules.get("bpy"), "app", None), "tempdir", "") or ".")
    if os.path.basename(tempdir).startswith("blender_") and os.path.isdir(tempdir):
        import shutil

        shutil.rmtree(tempdir, ignore_errors=True)
    os._exit(status)
