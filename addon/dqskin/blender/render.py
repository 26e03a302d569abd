"""Headless rendering: scene set-up, camera framing, engine settings, one frame to a file.

Shared by ``scripts/render.py`` (batch renders) and ``scripts/regress.py`` (regression renders).
It imports bpy and holds no skinning math: positions come from Blender's Armature modifier
(``skinner="modifier"``) or from dqskin's engine through preview objects (``skinner="dqskin"``,
``dqskin.blender.preview``). Works with Blender 5.0 (bpy module) and Debian's Blender 3.4.

The passes, as scripts/render.py runs them:

    configure(scene, engine, resolution, meshes=meshes)   # engine, PNG, colour management
    stage = prepare(scene, meshes, method, skinner)       # previews / comparison / modifier flags
    frame_camera(scene, stage.objects, scene_range,       # one camera for the whole range,
                 set_frame=stage.set_frame)               # so that all shards agree
    for frame in frames:
        stage.set_frame(frame)                            # pose, re-skin, refresh labels
        render_frame(scene, final_png)                    # .partial in the output folder,
                                                          # decoded, then os.replace
"""
import errno
import math
import os

import bpy
import numpy as np
from mathutils import Matrix, Vector

from .skinning import evaluated_positions
from ..errors import RenderSetupError

ENGINES = {"workbench": "BLENDER_WORKBENCH", "cycles": "CYCLES"}
METHODS = ("lbs", "dqs", "blend", "compare")
SKINNERS = ("dqskin", "modifier")

# Screen-space layout of the comparison: LBS left, DQS right, label under each.
_COMPARE_GAP = 0.35          # gap between the two copies, as a fraction of the mesh width
_LABEL_SIZE = 0.2            # label height, as a fraction of the mesh height


class DiskFullError(OSError):
    """Writing an output file failed because its filesystem is full (the partial file is removed)."""


# --------------------------------------------------------------------------------------------
# Scene inspection

def armature_modifiers(obj):
    """The enabled Armature modifiers of ``obj`` that name an armature object."""
    return [m for m in obj.modifiers
            if m.type == 'ARMATURE' and m.object is not None and m.object.type == 'ARMATURE'
            and m.show_render]


def skinned_meshes(scene, names=None):
    """Mesh objects of ``scene`` deformed by an Armature modifier, sorted by name.

    ``names`` (iterable of str) limits the result to those objects; an unknown name, or a named
    object that is not armature-skinned, raises RenderSetupError.
    """
    found = sorted((o for o in scene.objects if o.type == 'MESH' and armature_modifiers(o)),
                   key=lambda o: o.name)
    if names is None:
        return found
    by_name = {o.name: o for o in found}
    chosen = []
    for name in names:
        if name not in by_name:
            if name in scene.objects:
                raise RenderSetupError(f"{name}: not a mesh with an Armature modifier; "
                                       f"skinned meshes here: {', '.join(by_name) or 'none'}")
            raise RenderSetupError(f"{name}: no such object in scene '{scene.name}'")
        chosen.append(by_name[name])
    return chosen


# --------------------------------------------------------------------------------------------
# Engine and output settings

def configure(scene, engine="workbench", resolution=(320, 240), samples=16, seed=0, meshes=()):
    """Set the render engine, resolution, PNG output and neutral colour management.

    Workbench uses studio lighting and is deterministic; it shows the colour attribute of
    ``meshes`` when one of them has one, else material colours. Cycles runs on the CPU with a fixed
    ``seed`` and ``samples`` and no denoiser, so that a re-render gives the same pixels.
    """
    if engine not in ENGINES:
        raise RenderSetupError(f"unknown engine '{engine}'; choose one of {', '.join(ENGINES)}")
    r = scene.render
    r.engine = ENGINES[engine]
    r.resolution_x, r.resolution_y = int(resolution[0]), int(resolution[1])
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = False
    r.use_stamp = False
    r.use_file_extension = True
    settings = r.image_settings
    if hasattr(settings, "media_type"):          # Blender >= 5.0
        settings.media_type = 'IMAGE'
    settings.file_format = 'PNG'
    settings.color_mode = 'RGB'
    settings.color_depth = '8'
    settings.compression = 15
    view = scene.view_settings
    view.view_transform = 'Standard'
    view.look = 'None'
    view.exposure = 0.0
    view.gamma = 1.0
    if scene.world is None:
        scene.world = bpy.data.worlds.new("dqskin_render_world")
    scene.world.color = (0.18, 0.18, 0.2)
    if engine == "workbench":
        shading = scene.display.shading
        shading.light = 'STUDIO'
        # Show a mesh's colour attribute (the sample rigs' stripes make a twist visible).
        colours = any(getattr(m.data, "color_attributes", None) for m in meshes)
        shading.color_type = 'VERTEX' if colours else 'MATERIAL'
        shading.show_shadows = False
        shading.show_cavity = False
        scene.display.render_aa = '8'
    else:
        cycles = scene.cycles
        cycles.device = 'CPU'
        cycles.samples = int(samples)
        cycles.seed = int(seed)
        cycles.use_animated_seed = False
        cycles.use_denoising = False
        if hasattr(cycles, "use_adaptive_sampling"):
            cycles.use_adaptive_sampling = False
        _ensure_light(scene)


def _ensure_light(scene):
    """Cycles needs light: a sun when the scene has no light, and a dim grey world."""
    world = scene.world
    world.use_nodes = True
    background = next((n for n in world.node_tree.nodes if n.type == 'BACKGROUND'), None)
    if background is not None:
        background.inputs[0].default_value = (0.18, 0.18, 0.2, 1.0)
        background.inputs[1].default_value = 1.0
    if any(o.type == 'LIGHT' for o in scene.objects):
        return
    sun = bpy.data.lights.new("dqskin_render_sun", 'SUN')
    sun.energy = 3.0
    obj = bpy.data.objects.new("dqskin_render_sun", sun)
    obj.rotation_euler = (math.radians(50), 0.0, math.radians(30))
    scene.collection.objects.link(obj)


# --------------------------------------------------------------------------------------------
# Camera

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
            points = points[::max(1, len(points) // per_object)].astype(np.float64)
            matrix = np.array(obj.evaluated_get(depsgraph).matrix_world)
            track.append(points @ matrix[:3, :3].T + matrix[:3, 3])
    set_frame(keep)
    steady = [np.stack(t) for t in tracks if t and len({len(p) for p in t}) == 1 and len(t[0])]
    others = [p for t in tracks if t and len({len(p) for p in t}) != 1 for p in t]
    if not steady:
        raise RenderSetupError("nothing to frame: the objects to render have no geometry")
    return steady + ([np.concatenate(others)] if others else [])


def world_bounds(scene, objects, frames, set_frame=None):
    """World-space bounding box ``(lo (3,), hi (3,))`` of ``objects`` over ``frames``."""
    points = np.concatenate([p.reshape(-1, 3) for p in swept_points(scene, objects, frames, set_frame)])
    return points.min(axis=0), points.max(axis=0)


DEFAULT_VIEW = (0.45, -1.0, 0.35)


def _principal(vectors):
    """Principal axes (3, 3) as columns and spreads (3,), smallest first."""
    centred = vectors - vectors.mean(axis=0)
    values, axes = np.linalg.eigh(centred.T @ centred / max(len(vectors), 1))
    return axes, np.sqrt(np.maximum(values, 0.0))


def view_direction(sweep, default=DEFAULT_VIEW, flatness=0.35, tilt=0.35):
    """Direction (3,) from the objects to the camera, across the plane of their motion.

    ``sweep`` is (F, M, 3): vertices over frames (the meshes of :func:`swept_points`). The motion is each vertex's
    displacement from the first frame. When it lies in a plane (smallest spread below
    ``flatness`` times the next) whose normal is not the shape's long axis, the camera looks
    along that normal, tilted towards ``default`` by ``tilt``: an elbow bending in XY is seen
    from above, a figure raising its arms from the front. A twist about the long axis (the
    candy wrapper) and shapeless motion keep ``default``.
    """
    default = np.asarray(default, float) / np.linalg.norm(default)
    motion = (sweep - sweep[:1]).reshape(-1, 3)
    if not np.any(motion):
        return default
    axes, spread = _principal(motion)
    normal = axes[:, 0]
    shape_axes, _ = _principal(sweep.reshape(-1, 3))
    if not spread[0] < flatness * spread[1] or abs(normal @ shape_axes[:, 2]) > 0.7:
        return default
    if normal @ default < 0.0:
        normal = -normal
    direction = normal + tilt * default
    return direction / np.linalg.norm(direction)


CAMERA_SAMPLES = 32


def sample_frames(frames, count=CAMERA_SAMPLES):
    """At most ``count`` evenly spaced frames of ``frames`` (sorted), always the first and last.

    Depends only on ``frames`` and ``count``, so every shard of a job picks the same ones.
    """
    frames = sorted(set(int(f) for f in frames))
    if len(frames) <= count:
        return frames
    picks = np.linspace(0, len(frames) - 1, max(2, int(count))).round().astype(int)
    return [frames[i] for i in sorted(set(picks.tolist()))]


def frame_camera(scene, objects, frames, direction=None, margin=1.12,
                 name="dqskin_render_camera", set_frame=None, samples=CAMERA_SAMPLES):
    """Add an orthographic camera that sees ``objects`` over ``frames``; make it active.

    The objects are posed at ``samples`` evenly spaced frames of ``frames`` (all of them when
    there are fewer; :func:`sample_frames`), not at every one: posing re-skins the whole scene.
    ``margin`` leaves room for what moves between the samples. ``direction`` points from the
    objects towards the camera (default :func:`view_direction` of the swept vertices). The
    framing depends only on the objects and on ``frames`` (pass the scene's whole range), never
    on which frames one shard renders, so all shards agree.
    """
    sweeps = swept_points(scene, objects, sample_frames(frames, samples), set_frame)
    points = np.concatenate([p.reshape(-1, 3) for p in sweeps])
    meshes = np.concatenate([p for p in sweeps if p.ndim == 3], axis=1)
    back = view_direction(meshes) if direction is None else np.asarray(direction, float)
    back = back / np.linalg.norm(back)
    world_up = np.array((0.0, 0.0, 1.0)) if abs(back[2]) < 0.99 else np.array((0.0, 1.0, 0.0))
    right = np.cross(world_up, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    across, along = points @ right, points @ up
    width, height = float(np.ptp(across)), float(np.ptp(along))
    center = (right * (across.max() + across.min()) / 2.0 + up * (along.max() + along.min()) / 2.0
              + back * float((points @ back).mean()))
    aspect = scene.render.resolution_x / scene.render.resolution_y
    extent = max(width, height * aspect, 1e-3) * margin
    depth = float(np.ptp(points @ back)) + extent + 1.0

    data = bpy.data.cameras.new(name)
    data.type = 'ORTHO'
    data.ortho_scale = extent
    data.sensor_fit = 'HORIZONTAL'
    data.clip_start = 0.01
    data.clip_end = 4.0 * depth
    camera = bpy.data.objects.new(name, data)
    rotation = Matrix((right, up, back)).transposed()       # camera X, Y, Z = right, up, back
    camera.matrix_world = Matrix.Translation(Vector(center + back * 2.0 * depth)) @ rotation.to_4x4()
    scene.collection.objects.link(camera)
    scene.camera = camera
    return camera


# --------------------------------------------------------------------------------------------
# What is rendered: Blender's modifier, or dqskin's engine through previews

class Stage:
    """The objects shown for one method, and how to bring them to a frame.

    ``objects`` are what the camera frames; ``measured`` maps a label ("lbs", "dqs", ...) to the
    objects whose deformed positions a geometry check reads; ``labels`` maps a label to a text
    object whose body shows the method and volume ratio each frame (compare only).
    """

    def __init__(self, scene, objects, measured, labels=None, update=None, rest=None):
        self.scene = scene
        self.objects = list(objects)
        self.measured = measured
        self.sources = []                # the user's meshes, in the order of measured's lists
        self.labels = labels or {}
        self._update = update
        self._rest = rest or {}          # label key -> (rest volume, triangles), once per stage
        self.volumes = {}

    def set_frame(self, frame):
        """Pose the scene at ``frame``, re-skin previews, refresh the labels."""
        self.scene.frame_set(frame)
        self.volumes = {}
        if self._update is not None:
            self.volumes = self._update(bpy.context.evaluated_depsgraph_get()) or {}
            bpy.context.view_layer.update()
        if self.labels:
            depsgraph = bpy.context.evaluated_depsgraph_get()
            for key, text in self.labels.items():
                rest, triangles = self._rest[key]
                ratio = mesh_volume(self.measured[key][0], depsgraph, triangles) / rest
                self.volumes[key] = ratio
                text.data.body = f"{key.upper()}  volume {ratio:.3f}"

    def positions(self):
        """``{key: (N, 3) float32 local positions}`` of the shown meshes at the current frame.

        The key is the source mesh's name (``"lbs:<name>"`` and ``"dqs:<name>"`` for compare),
        so it does not change with the method: a check whose method changes still compares
        vertex by vertex.
        """
        depsgraph = bpy.context.evaluated_depsgraph_get()
        single = len(self.measured) == 1
        return {(source.name if single else f"{label}:{source.name}"):
                evaluated_positions(shown, depsgraph)
                for label, objs in self.measured.items()
                for source, shown in zip(self.sources, objs)}


def prepare(scene, meshes, method="dqs", skinner="dqskin", blend_group=None):
    """Set ``scene`` up to render ``meshes`` with ``method``; returns a :class:`Stage`.

    ``skinner="dqskin"`` shows dqskin's engine: a preview object per mesh (own mesh copy, the
    user's mesh is hidden from the render, never changed). ``skinner="modifier"`` shows Blender's
    Armature modifier with Preserve Volume off (lbs) or on (dqs); it has no per-vertex blend.
    ``compare`` with dqskin's engine is ``dqskin.blender.compare`` (copies, labels with volume
    ratio and minimum joint radius, displacement heat map). ``blend_group`` names the vertex
    group of the LBS/DQS mix (default: the mesh's ``dqskin.blend_group`` setting).
    """
    if method not in METHODS:
        raise RenderSetupError(f"unknown method '{method}'; choose one of {', '.join(METHODS)}")
    if skinner not in SKINNERS:
        raise RenderSetupError(f"unknown skinner '{skinner}'; choose one of {', '.join(SKINNERS)}")
    if not meshes:
        raise RenderSetupError("no mesh with an Armature modifier to render")
    if skinner == "modifier":
        stage = _prepare_modifier(scene, meshes, method)
    else:
        stage = _prepare_dqskin(scene, meshes, method, blend_group)
    stage.sources = list(meshes)
    return stage


def _set_preserve_volume(obj, on):
    for modifier in armature_modifiers(obj):
        modifier.use_deform_preserve_volume = on


def _prepare_modifier(scene, meshes, method):
    if method == "blend":
        raise RenderSetupError("method 'blend' needs dqskin's engine (--skinner dqskin); "
                               "Blender's Armature modifier has no per-vertex LBS/DQS blend")
    if method in ("lbs", "dqs"):
        for obj in meshes:
            _set_preserve_volume(obj, method == "dqs")
        return Stage(scene, meshes, {method: list(meshes)})
    # compare: the original shows LBS; a copy of mesh and armature, shifted right, shows DQS.
    # (An armature whose object transform is animated would lose the shift: use dqskin's engine.)
    shift = Matrix.Translation(_compare_shift(scene, meshes))
    moved = {}
    copies = []
    for obj in meshes:
        _set_preserve_volume(obj, False)
        copy = obj.copy()
        copy.name = obj.name + ".dqs"
        scene.collection.objects.link(copy)
        for modifier in armature_modifiers(copy):
            armature = modifier.object
            if armature not in moved:
                twin = armature.copy()
                twin.name = armature.name + ".dqs"
                scene.collection.objects.link(twin)
                twin.matrix_world = shift @ armature.matrix_world
                moved[armature] = twin
            modifier.object = moved[armature]
            modifier.use_deform_preserve_volume = True
        if copy.parent in moved:
            copy.parent = moved[copy.parent]
        else:
            copy.matrix_world = shift @ obj.matrix_world
        copies.append(copy)
    return _with_labels(scene, {"lbs": list(meshes), "dqs": copies}, update=None)


def _prepare_dqskin(scene, meshes, method, blend_group=None):
    try:
        from . import preview
        from .skinning import SkinningError
    except ImportError as error:
        raise RenderSetupError(f"dqskin's skinning bridge is not available ({error}); "
                               f"use --skinner modifier to render Blender's own Armature modifier")
    try:
        if method == "compare":
            return _prepare_comparison(scene, meshes)
        shown = {method: [preview.create_preview(obj, method, blend_group=blend_group)
                          for obj in meshes]}
    except SkinningError as error:
        raise RenderSetupError(str(error))
    for obj in meshes:
        obj.hide_render = True

    def update(depsgraph):
        for obj in shown[method]:
            preview.update_preview(obj, depsgraph)

    return Stage(scene, shown[method], shown, update=update)


def _prepare_comparison(scene, meshes):
    """dqskin's comparison (``dqskin.blender.compare``): LBS and DQS copies, labels, heat map."""
    from . import compare

    comparisons = [compare.create_comparison(obj) for obj in meshes]
    for obj in meshes:
        obj.hide_render = True
    shown = {m: [c["objects"][m] for c in comparisons] for m in ("lbs", "dqs")}
    labels = [c["labels"][m] for c in comparisons for m in ("lbs", "dqs")]

    def update(depsgraph):
        volumes = {}
        for comparison in comparisons:
            measured = compare.update_comparison(comparison, depsgraph)["metrics"]
            for m in ("lbs", "dqs"):
                volumes.setdefault(m, measured[m]["volume_ratio"])
        return volumes

    objects = [o for objs in shown.values() for o in objs] + labels
    return Stage(scene, objects, shown, update=update)


def _compare_shift(scene, meshes):
    """World offset of the DQS copy: the meshes' width along X plus a gap (rest pose, frame 1)."""
    lo, hi = world_bounds(scene, meshes, [scene.frame_start, scene.frame_end])
    width = float(hi[0] - lo[0])
    return Vector((width * (1.0 + _COMPARE_GAP) + 1e-3, 0.0, 0.0))


def _with_labels(scene, shown, update):
    """Labels of the modifier comparison: text under each side, the volume ratio set per frame.

    (dqskin's engine uses ``dqskin.blender.compare`` and its labels instead.)
    """
    rest = {key: rest_volume_triangles(objs[0]) for key, objs in shown.items()}
    lo, hi = world_bounds(scene, [o for objs in shown.values() for o in objs],
                          [scene.frame_current])
    size = max(float(hi[2] - lo[2]), float(hi[0] - lo[0]) / 4.0) * _LABEL_SIZE
    material = bpy.data.materials.new("dqskin_label")
    material.diffuse_color = (1.0, 1.0, 0.85, 1.0)
    labels = {}
    for key, objs in shown.items():
        olo, ohi = world_bounds(scene, objs, [scene.frame_current])
        curve = bpy.data.curves.new(f"dqskin_label_{key}", 'FONT')
        curve.body = key.upper()
        curve.size = size
        curve.align_x = 'CENTER'
        curve.materials.append(material)
        text = bpy.data.objects.new(f"dqskin_label_{key}", curve)
        # Face the default camera direction: text lies in the XZ plane, below the mesh.
        text.rotation_euler = (math.radians(90), 0.0, 0.0)
        text.location = ((olo[0] + ohi[0]) / 2.0, float(lo[1]), float(lo[2]) - 1.6 * size)
        scene.collection.objects.link(text)
        labels[key] = text
    objects = [o for objs in shown.values() for o in objs] + list(labels.values())
    return Stage(scene, objects, shown, labels=labels, update=update, rest=rest)


# --------------------------------------------------------------------------------------------
# Geometry read-back

def rest_volume_triangles(obj):
    """``(rest volume, triangles (T, 3) int64)`` of ``obj``'s undeformed mesh.

    The rest is what the Armature modifier deforms, the mesh after its shape keys
    (``dqskin.blender.compare.mesh_arrays``). A mesh that encloses no volume raises
    RenderSetupError.
    """
    from ..core import metrics
    from .compare import mesh_arrays

    rest, triangles = mesh_arrays(obj)
    volume = metrics.signed_volume(rest, triangles)
    if not abs(volume) > 1e-12:
        raise RenderSetupError(f"{obj.name}: the mesh encloses no volume; volume ratios need a "
                               f"closed mesh")
    return volume, triangles


def mesh_volume(obj, depsgraph, triangles):
    """Enclosed volume of the evaluated (deformed) mesh of ``obj``, in its local units.

    ``triangles`` (T, 3) are the undeformed mesh's (:func:`rest_volume_triangles`, computed once);
    they hold while the evaluated mesh keeps the vertex count (an Armature modifier does).
    """
    from ..core import metrics

    points = evaluated_positions(obj, depsgraph)
    if len(points) != len(obj.data.vertices):
        raise RenderSetupError(f"{obj.name}: a modifier changes the vertex count; volume ratios "
                               f"need the Armature modifier to act alone (or use dqskin's engine)")
    return metrics.signed_volume(points, triangles)


# --------------------------------------------------------------------------------------------
# Files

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

    Blender writes ``<folder>/.<name>.partial`` on the output's own filesystem; the file is
    decoded (every pixel read, the size checked against the scene's resolution) before it is
    renamed to ``path``, so a cut-off or stale image never appears under the final name. On any
    failure the partial file is removed; a full filesystem raises :class:`DiskFullError`, any
    other write or decode failure OSError.
    """
    folder = os.path.dirname(os.path.abspath(path))
    partial = os.path.join(folder, "." + os.path.basename(path) + ".partial")
    r = scene.render
    width = r.resolution_x * r.resolution_percentage // 100
    height = r.resolution_y * r.resolution_percentage // 100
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
        try:
            os.remove(partial)
        except FileNotFoundError:
            pass
        if isinstance(error, OSError) and not isinstance(error, DiskFullError) \
                and error.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(error.errno, f"no space left on the device while writing {path}")
        raise
    return pixels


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


def write_atomic(path, data):
    """Write ``data`` (bytes) to ``path`` through a temporary name in the same folder.

    Readers never see a partial file under the final name. On a full disk the partial file is
    removed and :class:`DiskFullError` is raised.
    """
    folder = os.path.dirname(os.path.abspath(path))
    partial = os.path.join(folder, "." + os.path.basename(path) + ".partial")
    try:
        with open(partial, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(partial, path)
    except OSError as error:
        try:
            os.remove(partial)
        except FileNotFoundError:
            pass
        if error.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(error.errno, f"no space left on the device while writing {path}")
        raise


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
        try:
            os.remove(path)
        except FileNotFoundError:
            pass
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


def encode_movie(frame_paths, fps, scratch_dir):
    """Encode PNG frames as an H.264 MP4 with Blender's sequencer and FFMPEG output.

    For a Python without PIL (a Blender binary on the system Python). Returns the path of the
    movie in ``scratch_dir``, or None when this Blender has no FFMPEG output.
    """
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
