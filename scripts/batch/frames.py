# SPDX-License-Identifier: GPL-3.0-or-later
"""Frames and files: frame specs and shards, frame names, one frame to a PNG, atomic writes, and
what a frame records of how it was rendered.

Every file is written under ``.<name>.partial`` in its own folder (the output's filesystem, not
TMPDIR) and renamed when complete; a rendered frame is decoded before it gets its final name.
So a reader, a retried farm task or ``--skip-existing`` never sees a partial file under a final
name. A full filesystem raises :class:`DiskFullError`, after the partial file is removed.

A frame carries the settings it was rendered with (:func:`settings_note`) in its PNG, as Blender's
metadata note (``RenderSettings.stamp_note_text``, a ``tEXt`` chunk "Note", not drawn on the image):
``--skip-existing`` keeps only frames of the same settings, and ``--assemble`` refuses frames of
different ones (an output folder reused across methods would otherwise mix them without a word).
It travels in a baked .blend too, so the farm's worker, which has nothing of ours, writes it.

Imports without bpy (the scripts parse their arguments first); rendering and the PIL-less PNG
route use it.
"""
import errno
import hashlib
import json
import os
import struct

try:
    import bpy
except ImportError:                      # argument parsing and PIL decoding need no Blender
    bpy = None
import numpy as np

from dqskin import validate
from dqskin.errors import DqskinError, RenderSetupError

__all__ = ("DiskFullError", "parse_frames", "parse_shard", "shard_frames", "compact", "frame_name", "partial_path",
           "render_to", "render_frame", "write_atomic", "read_rgb", "png_bytes", "complete_frame",
           "remove_partials", "settings_note", "note_settings", "png_note", "describe_notes", "file_digest")

# The partial files being written now: what a cancellation removes (batch.cancel's cleanup).
_IN_PROGRESS = set()


class DiskFullError(OSError):
    """Writing an output file failed because its filesystem is full (the partial file is removed)."""


# --------------------------------------------------------------------------------------------
# Which frames

def parse_frames(spec, option="--frames"):
    """``"1-5,8,10-11"`` -> ``[1, 2, 3, 4, 5, 8, 10, 11]`` (sorted, duplicates removed).

    The one frame parser of the scripts (regress.py's configs use it too). A range that ends
    before it starts, a part that is not a number, or a spec naming no frame raises
    RenderSetupError whose message begins with ``option``.
    """
    if not isinstance(spec, str):
        raise RenderSetupError(f"{option}: {spec!r} is not a frame spec like '1-10,20'")

    def frame(text):
        try:
            return validate.check("frame", int(text), option)     # Blender's frame range, both ends
        except DqskinError as error:
            raise RenderSetupError(str(error)) from None

    frames = set()
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                cut = part.index("-", 1)
                start, end = frame(part[:cut]), frame(part[cut + 1:])
                if end < start:
                    raise RenderSetupError(f"{option}: range '{part}' ends before it starts")
                frames.update(range(start, end + 1))
            else:
                frames.add(frame(part))
        except ValueError as error:
            if isinstance(error, RenderSetupError):
                raise
            raise RenderSetupError(f"{option}: '{part}' is not a frame number or a range A-B")
    if not frames:
        raise RenderSetupError(f"{option}: '{spec}' names no frame")
    return sorted(frames)


def parse_shard(spec):
    """``"2/4"`` -> ``(2, 4)``; shard I of N with 1 <= I <= N (RenderSetupError otherwise)."""
    try:
        index, count = (int(v) for v in spec.split("/"))
    except ValueError:
        raise RenderSetupError(f"--shard: '{spec}' is not of the form I/N, e.g. 1/4")
    if count < 1 or not 1 <= index <= count:
        raise RenderSetupError(f"--shard: '{spec}' needs 1 <= I <= N")
    return index, count


def shard_frames(frames, index, count):
    """The frames of shard ``index`` (1-based) of ``count``: ``frames[index - 1::count]``."""
    return list(frames)[index - 1::count]


def compact(frames):
    """Frames for a message: all of them up to 4 (``"1, 5, 9"``), else ``"38..5000 (4963 frames)"``."""
    frames = list(frames)
    if len(frames) <= 4:
        return ", ".join(map(str, frames))
    return f"{frames[0]}..{frames[-1]} ({len(frames)} frames)"


def frame_name(frame):
    """The file name of a rendered frame: ``frame_0007.png``."""
    return f"frame_{frame:04d}.png"


def partial_path(path):
    """Where ``path`` is written before it is complete: ``.<name>.partial`` in the same folder."""
    folder = os.path.dirname(os.path.abspath(path))
    return os.path.join(folder, "." + os.path.basename(path) + ".partial")


def complete_frame(path, width, height):
    """True when ``path`` is a finished frame: it exists and decodes as a ``width`` x ``height`` image.

    What ``--skip-existing`` keeps. A cut-off, empty or foreign file is not complete.
    """
    if not os.path.isfile(path):
        return False
    try:
        return read_rgb(path).shape[:2] == (height, width)
    except Exception:                    # PIL: OSError/SyntaxError/ValueError; Blender: RuntimeError
        return False


# --------------------------------------------------------------------------------------------
# What a frame records of how it was rendered

NOTE_PREFIX = "dqskin render "
_NOTE_MAX = 500  # bytes: Blender keeps 767 of the note, but writes at most 511 of them into a PNG


def settings_note(settings):
    """The metadata note of frames rendered with ``settings`` (a dict of str/number/None): the prefix
    and the settings as compact, sorted JSON. A long value (many object names) is replaced by its
    SHA-1, so that the note fits Blender's field and still tells settings apart."""
    settings = {k: v for k, v in settings.items() if v is not None}
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    for key in sorted(settings, key=lambda k: -len(str(settings[k]))):
        if len(NOTE_PREFIX) + len(text) <= _NOTE_MAX:
            break
        settings[key] = "sha1:" + hashlib.sha1(str(settings[key]).encode("utf-8")).hexdigest()
        text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return NOTE_PREFIX + text


def file_digest(path):
    """The first 16 hex digits of the SHA-1 of the file ``path`` (read in 1 MiB blocks): what a frame note
    records of a .blend, so that another file of the same name, or the same file edited, is told apart, and
    a copy at another path (a farm's path mapping) is not."""
    digest = hashlib.sha1()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def note_settings(note):
    """The settings dict of a note made by :func:`settings_note`, else None."""
    if not note or not note.startswith(NOTE_PREFIX):
        return None
    try:
        settings = json.loads(note[len(NOTE_PREFIX):])
    except ValueError:
        return None
    return settings if isinstance(settings, dict) else None


def png_note(path):
    """The text of the PNG ``path``'s metadata note (Blender's ``tEXt`` chunk "Note"), or None (no
    note, not a PNG, unreadable). Reads the chunk headers only, skipping the image data."""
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


def describe_notes(notes):
    """Each distinct note of ``notes`` (a list) as a short text naming only the settings in which the
    notes differ (``"method dqs"``), or ``"no record of its settings"`` for a frame without one; where
    the notes differ only by having one, the main settings (method, skinner, engine)."""
    parsed = [note_settings(n) for n in notes]
    keys = sorted({k for p in parsed if p for k in p})
    differing = [k for k in keys if len({json.dumps(p.get(k)) for p in parsed if p}) > 1]
    if not differing:
        differing = [k for k in ("method", "skinner", "engine") if k in keys]
    texts = []
    for p in parsed:
        if p is None:
            texts.append("no record of its settings")
        else:
            texts.append(", ".join(f"{k} {p[k]}" if k in p else f"no {k}" for k in differing) or "the same settings")
    return texts


# --------------------------------------------------------------------------------------------
# Rendering one frame

def remove_partials():
    """Remove the partial files being written now (a forced stop: the process ends next)."""
    for path in list(_IN_PROGRESS):
        _remove(path)
        _IN_PROGRESS.discard(path)


def render_to(scene, path):
    """Render the current frame of ``scene`` to the PNG ``path`` (Blender writes it).

    A file already at ``path`` is removed first, so that a stale image can never pass for this
    frame. ``path`` is used as given (no extension added). Blender's RuntimeError (it cannot
    write the file) becomes an OSError. Blender does not report a short write (a full disk
    leaves a cut-off PNG): use :func:`render_frame`, which decodes the result.
    """
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
    r = scene.render
    saved = r.filepath, r.use_file_extension
    r.filepath, r.use_file_extension = path, False
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
    except RuntimeError as error:
        reason = (str(error).strip().splitlines() or ["unknown reason"])[-1]
        raise OSError(errno.EIO, f"Blender could not write {path} ({reason.removeprefix('Error: ')})")
    finally:
        r.filepath, r.use_file_extension = saved
    if not os.path.isfile(path):
        raise OSError(errno.EIO, f"Blender did not write {path}")


def render_frame(scene, path):
    """Render the current frame of ``scene`` to the PNG ``path``; returns its pixels (H, W, 3) uint8.

    Blender writes :func:`partial_path` on the output's own filesystem; the file is decoded
    (every pixel read, the size checked against the scene's resolution) and synced before it is
    renamed to ``path``, so a cut-off or stale image never appears under the final name, and a
    retried render replaces a frame atomically. On any failure or interruption (a
    ``BaseException`` such as the scripts' cancellation on SIGTERM) the partial file is removed;
    a full filesystem raises :class:`DiskFullError`, any other write or decode failure OSError.
    """
    partial = partial_path(path)
    r = scene.render
    width = r.resolution_x * r.resolution_percentage // 100
    height = r.resolution_y * r.resolution_percentage // 100
    _IN_PROGRESS.add(partial)
    try:
        render_to(scene, partial)
        try:
            pixels = read_rgb(partial)
        except Exception as error:             # PIL: OSError/SyntaxError; Blender: RuntimeError
            raise _unreadable(partial, path, width * height, error)
        if pixels.shape[:2] != (height, width):
            raise _unreadable(partial, path, width * height,
                              f"{pixels.shape[1]}x{pixels.shape[0]} pixels, not {width}x{height}")
        fd = os.open(partial, os.O_RDONLY)
        try:
            os.fsync(fd)                        # on disk before it gets the final name
        finally:
            os.close(fd)
        os.replace(partial, path)
    except BaseException as error:
        _remove(partial)
        if isinstance(error, OSError) and not isinstance(error, DiskFullError) \
                and error.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(error.errno, f"no space left on the device while writing {path}")
        raise
    finally:
        _IN_PROGRESS.discard(partial)
    return pixels


def _remove(path):
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def _unreadable(partial, path, pixel_count, reason):
    """The error for a PNG Blender wrote but that does not decode: a full disk, or else EIO."""
    try:
        stat = os.statvfs(os.path.dirname(partial))
        free = stat.f_bavail * stat.f_frsize
    except OSError:
        free = None
    # A PNG of 8-bit RGB is at most about 3 bytes a pixel plus headers: with less room than
    # that left, the write was cut short by the full filesystem.
    if free is not None and free < pixel_count * 3 + 65536:
        return DiskFullError(errno.ENOSPC, f"no space left on the device while writing {path}")
    return OSError(errno.EIO, f"Blender wrote an unreadable image for {path} ({reason})")


# --------------------------------------------------------------------------------------------
# Other files

def write_atomic(path, data):
    """Write ``data`` (bytes) to ``path`` through :func:`partial_path`.

    Readers never see a partial file under the final name. On a full disk (or an interruption)
    the partial file is removed; a full disk raises :class:`DiskFullError`.
    """
    partial = partial_path(path)
    _IN_PROGRESS.add(partial)
    try:
        with open(partial, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(partial, path)
    except BaseException as error:
        _remove(partial)
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(error.errno, f"no space left on the device while writing {path}")
        raise
    finally:
        _IN_PROGRESS.discard(partial)


def read_rgb(path):
    """Decoded pixels of an image file as (H, W, 3) uint8, top row first.

    Uses PIL when the running Python has it, else Blender's image loader; both decode the pixel
    data only (PNG metadata such as dates is ignored).
    """
    try:
        from PIL import Image
    except ImportError:
        Image = None
    if Image is not None:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB")).copy()
    image = bpy.data.images.load(path, check_existing=False)
    try:
        width, height = image.size
        px = np.empty(width * height * image.channels, dtype=np.float32)
        image.pixels.foreach_get(px)
        px = px.reshape(height, width, image.channels)[::-1, :, :3]
        return np.round(px * 255.0).astype(np.uint8)
    finally:
        bpy.data.images.remove(image)


def png_bytes(rgb, scratch_dir):
    """Encode (H, W, 3) uint8 as PNG bytes (PIL when present, else Blender's image writer).

    Blender's writer goes through a file in ``scratch_dir``, which is removed before and decoded
    after (it does not report a short write); an unreadable result raises OSError
    (DiskFullError when the filesystem is full).
    """
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    try:
        from PIL import Image
    except ImportError:
        Image = None
    if Image is not None:
        import io
        buffer = io.BytesIO()
        Image.fromarray(rgb, "RGB").save(buffer, format="PNG", optimize=True)
        return buffer.getvalue()
    height, width = rgb.shape[:2]
    image = bpy.data.images.new("dqskin_encode", width, height, alpha=False)
    try:
        rgba = np.ones((height, width, 4), dtype=np.float32)
        rgba[:, :, :3] = rgb[::-1] / 255.0
        image.pixels.foreach_set(rgba.ravel())
        path = os.path.join(scratch_dir, "encode.png")
        _remove(path)
        image.filepath_raw = path
        image.file_format = 'PNG'
        try:
            image.save()
        except RuntimeError as error:
            raise OSError(errno.EIO, f"Blender could not write {path} ({error})")
        if read_rgb(path).shape[:2] != (height, width):
            raise _unreadable(path, path, width * height, "does not decode")
        with open(path, "rb") as stream:
            return stream.read()
    finally:
        bpy.data.images.remove(image)
