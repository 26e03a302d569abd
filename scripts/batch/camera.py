# SPDX-License-Identifier: GPL-3.0-or-later
"""The batch renders' camera: an orthographic view that sees the objects over the whole range.

Blender's side only: pose the scene at a few frames, read the evaluated vertices in world
space, and make the camera object. Which frames, which side and how wide is
``dqskin.core.framing`` (numpy).
"""
import bpy
import numpy as np
from mathutils import Matrix, Vector

from dqskin.blender.mesh_io import non_finite_rows, position_text
from dqskin.blender.skinning import evaluated_positions
from dqskin.core import framing
from dqskin.errors import RenderSetupError

__all__ = ("swept_points", "world_bounds", "frame_camera")


def swept_points(scene, objects, frames, set_frame=None, per_object=2000):
    """World positions of the evaluated ``objects``' vertices at each of ``frames``.

    Returns a list with one (F, M_i, 3) array per object that keeps its vertex count over the
    frames (meshes), then one (K, 3) array of every other object's points (text labels, whose
    count follows their text). ``set_frame(frame)`` poses the scene (default
    ``scene.frame_set``; pass ``Stage.set_frame`` so that preview objects are re-skinned).
    At most ``per_object`` evenly spaced vertices of each object are kept. Vertices, not
    ``bound_box``: a preview's box can lag behind positions just written.
    """
    keep = scene.frame_current
    set_frame = set_frame or scene.frame_set
    tracks = [[] for _ in objects]
    for frame in frames:
        set_frame(frame)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        for track, obj in zip(tracks, objects):
            points = evaluated_positions(obj, depsgraph)
            _refuse_non_finite(obj, points, frame)
            points = points[::max(1, len(points) // per_object)].astype(np.float64)
            matrix = np.array(obj.evaluated_get(depsgraph).matrix_world)
            track.append(points @ matrix[:3, :3].T + matrix[:3, 3])
    set_frame(keep)
    steady = [np.stack(t) for t in tracks if t and len({len(p) for p in t}) == 1 and len(t[0])]
    others = [p for t in tracks if t and len({len(p) for p in t}) != 1 for p in t]
    if not steady:
        raise RenderSetupError("nothing to frame: the objects to render have no geometry")
    return steady + ([np.concatenate(others)] if others else [])


def _refuse_non_finite(obj, points, frame):
    """RenderSetupError naming ``obj``'s first vertex that is NaN or infinite at ``frame`` (every vertex is
    checked, not only the sampled ones): numpy's "Eigenvalues did not converge" named nothing (a probe)."""
    rows = non_finite_rows(points)
    if len(rows):
        at, inf = position_text(points[rows[0]])
        stored = len(obj.data.vertices) if obj.type == 'MESH' else None
        # The index is an Edit Mode vertex only where the modifiers keep the vertices (not a Subdivision's).
        which = (f"its vertex {rows[0]}" if stored == len(points) else
                 f"vertex {rows[0]} of what its modifiers make ({len(points)} vertices"
                 + (f", from its {stored})" if stored is not None else ")"))
        raise RenderSetupError(
            f"{obj.name}: {which} is at {at} at frame {frame} (evaluated: "
            f"modifiers and pose applied), not a finite position{inf}; {len(rows)} such in all; fix the "
            "vertex (Edit Mode) or what moves it there, and render again")


def world_bounds(scene, objects, frames, set_frame=None):
    """World-space bounding box ``(lo (3,), hi (3,))`` of ``objects`` over ``frames``."""
    sweeps = swept_points(scene, objects, frames, set_frame)
    points = np.concatenate([p.reshape(-1, 3) for p in sweeps])
    return points.min(axis=0), points.max(axis=0)


def frame_camera(scene, objects, frames, direction=None, margin=1.12,
                 name="dqskin_render_camera", set_frame=None, samples=framing.CAMERA_SAMPLES):
    """Add an orthographic camera that sees ``objects`` over ``frames``; make it active.

    The objects are posed at ``samples`` evenly spaced frames of ``frames`` (all of them when
    there are fewer; ``framing.sample_frames``), not at every one: posing re-skins the whole
    scene. ``margin`` leaves room for what moves between the samples. ``direction`` points from
    the objects towards the camera (default ``framing.view_direction`` of the swept vertices).
    The framing depends only on the objects and on ``frames`` (pass the scene's whole range),
    never on which frames one shard renders, so all shards agree.
    """
    sweeps = swept_points(scene, objects, framing.sample_frames(frames, samples), set_frame)
    points = np.concatenate([p.reshape(-1, 3) for p in sweeps])
    meshes = np.concatenate([p for p in sweeps if p.ndim == 3], axis=1)
    back = framing.view_direction(meshes) if direction is None else np.asarray(direction, float)
    view = framing.ortho_view(points, back, scene.render.resolution_x / scene.render.resolution_y, margin)

    data = bpy.data.cameras.new(name)
    data.type = 'ORTHO'
    data.ortho_scale = view.ortho_scale
    data.sensor_fit = 'HORIZONTAL'
    data.clip_start = 0.01
    data.clip_end = view.clip_end
    camera = bpy.data.objects.new(name, data)
    rotation = Matrix(view.rotation.tolist())                # camera X, Y, Z = right, up, back
    camera.matrix_world = Matrix.Translation(Vector(view.location)) @ rotation.to_4x4()
    scene.collection.objects.link(camera)
    scene.camera = camera
    return camera
