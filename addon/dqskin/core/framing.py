# SPDX-License-Identifier: GPL-3.0-or-later
"""Camera framing as arrays (numpy only): which frames to sample, where to look from, what to see.

The batch renders (``scripts/batch/camera.py``) pose the scene at :func:`sample_frames`, read the
swept vertices, and turn them into an orthographic camera with :func:`view_direction` and
:func:`ortho_view`. Nothing here knows Blender; the camera object is made by the caller.

Shapes: a sweep is ``(F, M, 3)`` (M vertices over F frames), points ``(K, 3)``, directions ``(3,)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ("DEFAULT_VIEW", "CAMERA_SAMPLES", "sample_frames", "principal_axes", "view_direction",
           "OrthoView", "ortho_view")

#: From the objects towards the camera when the motion shows no better side: front right, above.
DEFAULT_VIEW = (0.45, -1.0, 0.35)
#: Frames posed to frame the camera: posing re-skins the whole scene, so not every frame.
CAMERA_SAMPLES = 32


def sample_frames(frames, count=CAMERA_SAMPLES) -> list:
    """At most ``count`` evenly spaced frames of ``frames`` (sorted), always the first and last.

    Depends only on ``frames`` and ``count``, so every shard of a job picks the same ones.
    """
    frames = sorted(set(int(f) for f in frames))
    if len(frames) <= count:
        return frames
    picks = np.linspace(0, len(frames) - 1, max(2, int(count))).round().astype(int)
    return [frames[i] for i in sorted(set(picks.tolist()))]


def principal_axes(vectors):
    """Principal axes ``(3, 3)`` (columns) and spreads ``(3,)`` of ``vectors`` (K, 3), smallest first."""
    vectors = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    centred = vectors - vectors.mean(axis=0)
    values, axes = np.linalg.eigh(centred.T @ centred / max(len(vectors), 1))
    return axes, np.sqrt(np.maximum(values, 0.0))


def view_direction(sweep, default=DEFAULT_VIEW, flatness=0.35, tilt=0.35) -> np.ndarray:
    """Direction (3,) from the objects to the camera, across the plane of their motion.

    ``sweep`` is (F, M, 3): vertices over frames. The motion is each vertex's displacement from
    the first frame. When it lies in a plane (smallest spread below ``flatness`` times the next)
    whose normal is not the shape's long axis, the camera looks along that normal, tilted towards
    ``default`` by ``tilt``: an elbow bending in XY is seen from above, a figure raising its arms
    from the front. A twist about the long axis (the candy wrapper) and shapeless motion keep
    ``default``.
    """
    sweep = np.asarray(sweep, dtype=np.float64)
    if sweep.ndim != 3 or sweep.shape[2] != 3:
        raise ValueError(f"sweep must be (F, M, 3), got {sweep.shape}")
    default = np.asarray(default, float) / np.linalg.norm(default)
    motion = (sweep - sweep[:1]).reshape(-1, 3)
    if not np.any(motion):
        return default
    axes, spread = principal_axes(motion)
    normal = axes[:, 0]
    shape_axes, _ = principal_axes(sweep.reshape(-1, 3))
    if not spread[0] < flatness * spread[1] or abs(normal @ shape_axes[:, 2]) > 0.7:
        return default
    if normal @ default < 0.0:
        normal = -normal
    direction = normal + tilt * default
    return direction / np.linalg.norm(direction)


@dataclass(frozen=True)
class OrthoView:
    """An orthographic camera that sees a point set.

    rotation : (3, 3) columns = the camera's X (right), Y (up), Z (back, towards the camera)
    location : (3,) camera position, in front of every point along ``back``
    ortho_scale : float, the visible width (Blender's ``Camera.ortho_scale``, horizontal fit)
    clip_end : float, far enough behind the points
    """

    rotation: np.ndarray
    location: np.ndarray
    ortho_scale: float
    clip_end: float


def ortho_view(points, back, aspect, margin=1.12) -> OrthoView:
    """The :class:`OrthoView` looking along ``-back`` that fits ``points`` (K, 3) into an image of
    width/height ``aspect``, with ``margin`` room (a factor) around them. Z stays up unless the
    view is (almost) vertical, then Y is up."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(points):
        raise ValueError("ortho_view needs at least one point")
    back = np.asarray(back, dtype=np.float64)
    back = back / np.linalg.norm(back)
    world_up = np.array((0.0, 0.0, 1.0)) if abs(back[2]) < 0.99 else np.array((0.0, 1.0, 0.0))
    right = np.cross(world_up, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    across, along, depth_along = points @ right, points @ up, points @ back
    width, height = float(np.ptp(across)), float(np.ptp(along))
    centre = (right * (across.max() + across.min()) / 2.0 + up * (along.max() + along.min()) / 2.0
              + back * float(depth_along.mean()))
    extent = max(width, height * float(aspect), 1e-3) * margin
    depth = float(np.ptp(depth_along)) + extent + 1.0
    return OrthoView(rotation=np.stack([right, up, back], axis=1), location=centre + back * 2.0 * depth,
                     ortho_scale=extent, clip_end=4.0 * depth)
