# SPDX-License-Identifier: GPL-3.0-or-later
"""What is made of the rendered frames: a contact sheet, and the animation (GIF or MP4).

The GIF needs PIL (the venv has it); a Python without PIL (a Blender binary on the system
Python) gets an H.264 MP4 through Blender's sequencer and FFMPEG output instead. Every file is
written atomically (``batch.frames.write_atomic``).
"""
import io
import os

import numpy as np

from . import frames as bf

__all__ = ("contact_sheet", "gif_bytes", "encode_movie", "write_animation")


def contact_sheet(images, frames, max_columns=6, thumb_width=160, max_thumbs=36):
    """A grid of thumbnails (H, W, 3) uint8, each labelled with its frame number when PIL exists.

    Long sequences show ``max_thumbs`` evenly spaced frames (always the first and the last).
    """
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


def gif_bytes(images, fps):
    """An animated GIF (bytes) of (H, W, 3) uint8 ``images`` at ``fps``, looping; None without PIL."""
    try:
        from PIL import Image
    except ImportError:
        return None
    pictures = [Image.fromarray(im).convert("P", palette=Image.ADAPTIVE, colors=255) for im in images]
    buffer = io.BytesIO()
    pictures[0].save(buffer, format="GIF", save_all=True, append_images=pictures[1:],
                     duration=max(1, int(round(1000.0 / fps))), loop=0)
    return buffer.getvalue()


def encode_movie(frame_paths, fps, scratch_dir):
    """Encode PNG frames as an H.264 MP4 with Blender's sequencer and FFMPEG output.

    For a Python without PIL (a Blender binary on the system Python). Returns the path of the
    movie in ``scratch_dir``, or None when this Blender has no FFMPEG output.
    """
    import bpy

    if not frame_paths:
        return None
    scene = bpy.data.scenes.new("dqskin_movie")
    try:
        first = bpy.data.images.load(frame_paths[0], check_existing=False)
        width, height = first.size
        bpy.data.images.remove(first)
        editor = scene.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences
        folder = os.path.dirname(frame_paths[0])
        strip = strips.new_image("frames", frame_paths[0], 1, 1)
        for path in frame_paths[1:]:
            strip.elements.append(os.path.relpath(path, folder))
        scene.frame_start, scene.frame_end = 1, len(frame_paths)
        r = scene.render
        r.resolution_x, r.resolution_y = width - width % 2, height - height % 2
        r.resolution_percentage = 100
        r.fps = max(1, int(round(fps)))
        r.fps_base = r.fps / float(fps)
        settings = r.image_settings
        try:
            if hasattr(settings, "media_type"):      # Blender >= 5.0
                settings.media_type = 'VIDEO'
            settings.file_format = 'FFMPEG'
        except TypeError:
            return None
        r.ffmpeg.format = 'MPEG4'
        r.ffmpeg.codec = 'H264'
        r.ffmpeg.constant_rate_factor = 'HIGH'
        r.filepath = os.path.join(scratch_dir, "movie_")
        r.use_file_extension = True
        bpy.ops.render.render(animation=True, scene=scene.name)
        movies = sorted(n for n in os.listdir(scratch_dir) if n.startswith("movie_"))
        return os.path.join(scratch_dir, movies[0]) if movies else None
    finally:
        bpy.data.scenes.remove(scene)


def write_animation(out_dir, images, paths, fps, scratch, quiet=None):
    """Write ``animation.gif`` (PIL), else ``animation.mp4`` (Blender's FFMPEG output) to ``out_dir``.

    ``images`` are the decoded frames, ``paths`` their files (the MP4 reads them), ``scratch`` a
    folder for Blender's movie output. ``quiet`` (a context manager) silences Blender's "Append
    frame" lines. Returns the written path, or None when neither encoder exists here.
    """
    data = gif_bytes(images, fps)
    if data is not None:
        target = os.path.join(out_dir, "animation.gif")
        bf.write_atomic(target, data)
        return target
    if quiet is None:
        movie = encode_movie(paths, fps, scratch)
    else:
        with quiet:
            movie = encode_movie(paths, fps, scratch)
    if movie is None:
        return None
    target = os.path.join(out_dir, "animation.mp4")
    with open(movie, "rb") as stream:
        bf.write_atomic(target, stream.read())
    return target
