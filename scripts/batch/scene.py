# SPDX-License-Identifier: GPL-3.0-or-later
"""The batch renders' scene set-up: which meshes, engine and output settings, and what is shown.

The passes, as ``scripts/render.py`` runs them::

    meshes = skinned_meshes(scene, names)                 # the Armature-skinned meshes
    configure(scene, engine, resolution, meshes=meshes)   # engine, PNG, colour management
    stage = prepare(scene, meshes, method, skinner)       # previews / comparison / modifier flags
    camera.frame_camera(scene, stage.objects, scene_range, set_frame=stage.pose)
    for frame in frames:
        stage.set_frame(frame)                            # pose, re-skin, refresh labels
        frames.render_frame(scene, final_png)             # .partial, decoded, then renamed

Positions come from Blender's Armature modifier (``skinner="modifier"``) or from dqskin's
engine through preview objects (``skinner="dqskin"``, ``dqskin.blender.preview``). The
LBS/DQS comparison and its numbers are ``dqskin.blender.compare``'s, for both skinners: with
the modifier, the DQS side is a copy of mesh and armature with Preserve Volume on, measured
and labelled by ``measuring.measure`` and ``compare.add_label``. The Armature modifier is found
by ``dqskin.blender.modifier.modifier_settings``. Works with Blender 5.0 (bpy module) and
Debian's Blender 3.4.
"""
import math

import bpy
from mathutils import Matrix, Vector

from dqskin.blender.modifier import modifier_settings
from dqskin.blender.stack import stack_state
from dqskin.errors import DqskinError, RenderSetupError, SkinningError

from . import camera
from .methods import METHODS

__all__ = ("ENGINES", "METHODS", "SKINNERS", "skinned_meshes", "configure", "Stage", "prepare", "compare_methods")

ENGINES = {"workbench": "BLENDER_WORKBENCH", "cycles": "CYCLES"}
#: What ``compare`` shows by default: all three with dqskin's engine; Blender's modifier has no CoR.
COMPARE_METHODS = {"dqskin": ("lbs", "dqs", "cor"), "modifier": ("lbs", "dqs")}
SKINNERS = ("dqskin", "modifier")

# The modifier comparison: the DQS copy stands right of the mesh, with this gap between them.
_COMPARE_GAP = 0.35          # as a fraction of the meshes' width


# --------------------------------------------------------------------------------------------
# Which meshes

def _armature_modifier(obj):
    """``obj``'s Armature modifier as dqskin reads it, or None when ``obj`` is not skinned at all.

    A mesh that is skinned in a way dqskin does not reproduce (two Armature modifiers, the
    legacy armature parent, no armature set, ...) raises RenderSetupError with the bridge's line.
    """
    try:
        settings = modifier_settings(obj)
    except SkinningError as error:
        skinned = any(m.type == 'ARMATURE' for m in obj.modifiers) or (
            obj.parent is not None and obj.parent.type == 'ARMATURE' and obj.parent_type == 'ARMATURE')
        if not skinned:
            return None
        raise RenderSetupError(f"{error}; or leave it out with --objects")
    return obj.modifiers[settings.modifier_name]


def _stacked_cor(obj):
    """Whether DQ Skin's Centers of Rotation is in ``obj``'s modifier stack (its Geometry Nodes deformer
    then deforms, and the Armature modifier is off for viewport and render on purpose)."""
    try:
        return bool((stack_state(obj) or {}).get("cor"))
    except SkinningError as error:  # a record edited by hand
        raise RenderSetupError(str(error))


def stack_methods(meshes):
    """``{mesh name: method}`` of the meshes whose modifier stack holds DQ Skin's method (Apply to Stack):
    what the file renders by itself (RenderSetupError for a record edited by hand)."""
    found = {}
    for obj in meshes:
        try:
            state = stack_state(obj)
        except SkinningError as error:
            raise RenderSetupError(str(error))
        if state is not None:
            found[obj.name] = state["method"]
    return found


def stacked_method(meshes, choose="choose one"):
    """The one method the meshes' modifier stacks hold (what the file renders by itself), or None when no
    stack holds one; RenderSetupError naming each mesh's when they hold different ones (ending in ``choose``,
    how the caller's user picks one)."""
    stacked = stack_methods(meshes)
    held = sorted(set(stacked.values()))
    if len(held) > 1:
        listed = ", ".join(f"{name} {m}" for name, m in sorted(stacked.items()))
        raise RenderSetupError(f"its modifier stacks hold different methods ({listed}); {choose}")
    return held[0] if held else None


def other_method_note(meshes, method):
    """One line when ``method`` is not what the meshes' modifier stacks hold (None when it is, or when
    no stack holds one): the render shows ``method``, by dqskin's engine or the Armature modifier."""
    stacked = stack_methods(meshes)
    if method == "compare" or all(m == method for m in stacked.values()):
        return None
    held = ", ".join(f"{name} {m}" for name, m in sorted(stacked.items()))
    methods = set(stacked.values())
    hint = (f"--method {methods.pop()} renders what the file shows" if len(methods) == 1 else
            "no one --method renders them all as the file shows")
    return f"note: the modifier stacks (Apply to Stack) hold {held}; rendering {method} as asked ({hint})"


def skinned_meshes(scene, names=None):
    """Mesh objects of ``scene`` deformed by an (enabled for render) Armature modifier, by name; also
    those whose Armature modifier DQ Skin's CoR in the stack turned off (the deformer stands in for it).

    ``names`` (iterable of str) limits the result to those objects; an unknown name, or a named
    object that is not armature-skinned, raises RenderSetupError.
    """
    found = sorted((o for o in scene.objects if o.type == 'MESH' and (names is None or o.name in names)),
                   key=lambda o: o.name)
    skinned = {}
    for obj in found:
        modifier = _armature_modifier(obj)
        if modifier is not None and (modifier.show_render or _stacked_cor(obj)):
            skinned[obj.name] = obj
    if names is None:
        return list(skinned.values())
    chosen = []
    for name in names:
        if name not in skinned:
            if name in scene.objects:
                raise RenderSetupError(f"{name}: not a mesh with an Armature modifier")
            raise RenderSetupError(f"{name}: no such object in scene '{scene.name}'")
        chosen.append(skinned[name])
    return chosen


# --------------------------------------------------------------------------------------------
# Engine and output settings

def configure(scene, engine="workbench", resolution=(320, 240), samples=16, seed=0, meshes=(), note=None):
    """Set the render engine, resolution, PNG output and neutral colour management; with ``note``
    (``batch.frames.settings_note``), every frame written records it in its metadata (not drawn).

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
    if note is not None:
        r.use_stamp_note = True
        r.stamp_note_text = note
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
# What is rendered: Blender's modifier, or dqskin's engine through previews

class Stage:
    """The objects shown for one method, and how to bring them to a frame.

    ``objects`` are what the camera frames; ``measured`` maps a label ("lbs", "dqs", ...) to the
    objects whose deformed positions a geometry check reads, in the order of ``sources`` (the
    user's meshes). ``update(depsgraph, measure=True)`` re-skins and measures after the scene is
    posed; it returns ``{label: volume ratio}`` (compare only), kept in ``volumes`` for the progress
    line. With ``measure=False`` (:meth:`pose`) it only re-skins and keeps the labels under the copies.
    """

    def __init__(self, scene, objects, measured, update=None):
        self.scene = scene
        self.objects = list(objects)
        self.measured = measured
        self.sources = []
        self._update = update
        self.volumes = {}

    def set_frame(self, frame):
        """Pose the scene at ``frame``, re-skin previews, refresh the labels and volumes."""
        self.scene.frame_set(frame)
        self.volumes = {}
        if self._update is not None:
            self.volumes = self._update(bpy.context.evaluated_depsgraph_get()) or {}
            bpy.context.view_layer.update()

    def pose(self, frame):
        """Pose the scene at ``frame`` and re-skin previews, without measuring (labels keep their text,
        volumes are not read): what the camera's sweep over the frames needs (``set_frame=stage.pose``).
        A comparison of a character measured at each of its 34 sweep frames took 46 s of a 48 s render."""
        self.scene.frame_set(frame)
        if self._update is not None:
            self._update(bpy.context.evaluated_depsgraph_get(), measure=False)
            bpy.context.view_layer.update()

    def positions(self):
        """``{key: (N, 3) float32 local positions}`` of the shown meshes at the current frame.

        The key is the source mesh's name (``"lbs:<name>"`` and ``"dqs:<name>"`` for compare),
        so it does not change with the method: a check whose method changes still compares
        vertex by vertex.
        """
        from dqskin.blender.skinning import evaluated_positions

        depsgraph = bpy.context.evaluated_depsgraph_get()
        single = len(self.measured) == 1
        return {(source.name if single else f"{label}:{source.name}"):
                evaluated_positions(shown, depsgraph)
                for label, objs in self.measured.items()
                for source, shown in zip(self.sources, objs)}


def prepare(scene, meshes, method="dqs", skinner="dqskin", blend_group=None, methods=None):
    """Set ``scene`` up to render ``meshes`` with ``method``; returns a :class:`Stage`.

    ``skinner="dqskin"`` shows dqskin's engine: a preview object per mesh (own mesh copy, the
    user's mesh is hidden from the render, never changed). ``skinner="modifier"`` shows Blender's
    Armature modifier with Preserve Volume off (lbs) or on (dqs); it has no per-vertex blend.
    ``compare`` is ``dqskin.blender.compare``'s (copies, labels with volume ratio and minimum
    joint radius; with dqskin's engine also the displacement heat map). ``blend_group`` names
    the vertex group of the LBS/DQS mix (default: the mesh's ``dqskin.blend_group`` setting).
    ``methods`` (compare only): two or three of lbs, dqs, cor, side by side in that order (default
    :data:`COMPARE_METHODS` of the skinner). Input the bridge refuses raises RenderSetupError with its line.
    """
    if method not in METHODS:
        raise RenderSetupError(f"unknown method '{method}'; choose one of {', '.join(METHODS)}")
    if skinner not in SKINNERS:
        raise RenderSetupError(f"unknown skinner '{skinner}'; choose one of {', '.join(SKINNERS)}")
    if not meshes:
        raise RenderSetupError("no mesh with an Armature modifier to render")
    methods = compare_methods(methods, skinner)
    try:
        if skinner == "modifier":
            stage = _prepare_modifier(scene, meshes, method, methods)
        else:
            stage = _prepare_dqskin(scene, meshes, method, blend_group, methods)
    except RenderSetupError:
        raise
    except DqskinError as error:
        raise RenderSetupError(str(error))
    stage.sources = list(meshes)
    return stage


def compare_methods(methods, skinner):
    """The compared methods, checked: a tuple in lbs, dqs, cor order."""
    if methods is None:
        return COMPARE_METHODS[skinner]
    from dqskin.blender.compare import check_methods

    methods = [m.strip() for m in methods.split(",") if m.strip()] if isinstance(methods, str) else list(methods)
    given = ",".join(map(str, methods))
    try:
        methods, _ = check_methods(methods)
    except SkinningError:
        raise RenderSetupError(f"--methods {given}: give two or three of lbs,dqs,cor, each once") from None
    if skinner == "modifier" and "cor" in methods:
        raise RenderSetupError("--methods with cor needs dqskin's engine (--skinner dqskin); "
                               "Blender's Armature modifier has no Centers of Rotation")
    return methods


def _set_preserve_volume(obj, on):
    _armature_modifier(obj).use_deform_preserve_volume = on


def _prepare_modifier(scene, meshes, method, methods=("lbs", "dqs")):
    if method == "blend":
        raise RenderSetupError("method 'blend' needs dqskin's engine (--skinner dqskin); "
                               "Blender's Armature modifier has no per-vertex LBS/DQS blend")
    if method == "cor":
        raise RenderSetupError("method 'cor' needs dqskin's engine (--skinner dqskin); "
                               "Blender's Armature modifier has no Centers of Rotation")
    stacked = [obj.name for obj in meshes if _stacked_cor(obj)]
    if stacked:
        raise RenderSetupError(f"{', '.join(stacked)}: DQ Skin's Centers of Rotation is in the modifier stack, "
                               "so Blender's Armature modifier is off there; render with dqskin's engine "
                               "(--skinner dqskin), or Remove from Stack in the file")
    if method in ("lbs", "dqs"):
        for obj in meshes:
            _set_preserve_volume(obj, method == "dqs")
        return Stage(scene, meshes, {method: list(meshes)})
    return _prepare_modifier_comparison(scene, meshes, methods)


def _prepare_modifier_comparison(scene, meshes, methods=("lbs", "dqs")):
    """Blender's modifier, compared: the original shows LBS; a copy of mesh and armature, shifted
    right, shows DQS (Preserve Volume on). Labels and volumes are ``dqskin.blender.compare``'s.

    (An armature whose object transform is animated would lose the shift: use dqskin's engine.)
    """
    from dqskin.blender import compare, measuring
    from dqskin.blender.bind import read_bind
    from dqskin.blender.skinning import evaluated_positions

    offset = _compare_shift(scene, meshes)
    shift = Matrix.Translation(offset)
    moved = {}
    copies = []
    for obj in meshes:
        _set_preserve_volume(obj, False)
        copy = obj.copy()
        copy.name = obj.name + ".dqs"
        scene.collection.objects.link(copy)
        modifier = _armature_modifier(copy)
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
    bpy.context.view_layer.update()
    shown = {"lbs": list(meshes), "dqs": copies}      # methods is ("lbs", "dqs"): see compare_methods
    binds = [read_bind(obj) for obj in meshes]
    labels = {key: [compare.add_label(o, key, tuple(offset), scene) for o in objs] for key, objs in shown.items()}

    def update(depsgraph, measure=True):
        volumes = {}
        for key, objs in shown.items():
            for source, bind, obj, label in zip(meshes, binds, objs, labels[key]):
                if not measure:  # Blender's modifiers deform by themselves: the labels only follow them
                    compare.show_metrics(label, key, None, obj)
                    continue
                measured = measuring.measure(source, evaluated_positions(obj, depsgraph), depsgraph, bind=bind)
                compare.show_metrics(label, key, measured, obj)
                if measured.volume_ratio is not None:           # None: a flat mesh, no volume
                    volumes.setdefault(key, measured.volume_ratio)
        return volumes

    update(bpy.context.evaluated_depsgraph_get())      # refuses an unmeasurable mesh here, once
    objects = [o for objs in shown.values() for o in objs] + [t for ts in labels.values() for t in ts]
    return Stage(scene, objects, shown, update=update)


def _prepare_dqskin(scene, meshes, method, blend_group=None, methods=("lbs", "dqs", "cor")):
    try:
        from dqskin.blender import compare
    except ImportError as error:
        raise RenderSetupError(f"dqskin's skinning bridge is not available ({error}); "
                               f"use --skinner modifier to render Blender's own Armature modifier")
    if method == "compare":
        return _prepare_comparison(scene, meshes, methods)
    # a preview copy per mesh (compare's helpers, which are dqskin.blender.preview's)
    shown = {method: [compare.create_method_preview(obj, method, blend_group=blend_group) for obj in meshes]}
    for obj in meshes:
        obj.hide_render = True

    def update(depsgraph, measure=True):
        for obj in shown[method]:
            compare.update_method_preview(obj, method, depsgraph)

    return Stage(scene, shown[method], shown, update=update)


def _prepare_comparison(scene, meshes, methods=("lbs", "dqs", "cor")):
    """dqskin's comparison (``dqskin.blender.compare``): a copy per method, labels, heat map."""
    from dqskin.blender import compare

    comparisons = compare.create_comparisons(meshes, methods=methods)   # one offset per method for all
    for obj in meshes:
        obj.hide_render = True
    shown = {m: [c.objects[m] for c in comparisons] for m in methods}
    labels = [comparisons[0].labels[m] for m in methods]                # shared by the meshes

    def update(depsgraph, measure=True):
        volumes = {}
        for comparison in compare.update_comparisons(comparisons, depsgraph, measure=measure):
            if not measure:
                continue
            for m in methods:
                if comparison.metrics[m].volume_ratio is not None:   # None: a flat mesh, no volume
                    volumes.setdefault(m, comparison.metrics[m].volume_ratio)
        return volumes

    objects = [o for objs in shown.values() for o in objs] + labels
    return Stage(scene, objects, shown, update=update)


def _compare_shift(scene, meshes):
    """World offset of the DQS copy: the meshes' width along X plus a gap (rest pose, frame 1)."""
    lo, hi = camera.world_bounds(scene, meshes, [scene.frame_start, scene.frame_end])
    width = float(hi[0] - lo[0])
    return Vector((width * (1.0 + _COMPARE_GAP) + 1e-3, 0.0, 0.0))
