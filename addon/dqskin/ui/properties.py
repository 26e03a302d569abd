# SPDX-License-Identifier: GPL-3.0-or-later
"""The add-on's settings: ``bpy.types.Object.dqskin`` and ``bpy.types.Scene.dqskin_bake``.

Every object gets a :class:`DQSkinObjectSettings` group. On a skinned mesh it holds what the
user chooses (``method``, ``blend_group``, ``preview``) and what the add-on measured and must
remember across save and reopen (the bind summary, the live preview's saved state, the
comparison's metrics). Values the user must not edit are drawn as labels by the panels.

``Scene.dqskin_bake`` (:class:`DQSkinBakeSettings`) is the Bake panel's frame range.

Property names are a contract with the bridge, which reads ``Object.dqskin`` where it exists and
works without it (a plain script without ``dqskin.register()``, where ``blender.settings.value``
reads what was saved): ``skinning.method_from_settings`` and the Blend method read ``method`` and
``blend_group``, ``blender.cor.settings_of`` the ``cor_*`` values; ``freshness.bind_is_stale`` reads
``bind_signature``; ``live`` reads and writes ``preview``, ``preview_copy``, ``preview_object``, ``saved_state`` and
``preview_error``. Keep those names. (The definition stays here, with the other PropertyGroups,
because Blender's registration of them is ui business; the bridge only reads.)
"""
import json

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from .preferences import METHOD_ITEMS

# Object.dqskin.method -> the bridge's method argument.
def record_bind(mesh_object, bind):
    """Record a bind just read by ``dqskin.blender.bind.read_bind`` for ``mesh_object``.

    Writes its summary and signature to ``mesh_object.dqskin`` (the panel's numbers and its
    stale-bind check, saved with the file) and hands it to the live preview
    (``preview.share_bind``), which then skins with it instead of reading the weights again.
    """
    from ..blender import preview

    settings = mesh_object.dqskin
    weights = bind.weights
    settings.is_bound = True
    settings.bind_armature = bind.armature_object.name if bind.armature_object else ""
    settings.bind_vertex_count = int(weights.shape[0])
    settings.bind_bone_count = len(bind.bone_names)
    settings.bind_max_influences = int((weights > 0).sum(axis=1).max()) if weights.size else 0
    settings.bind_signature = json.dumps(bind.signature)
    preview.share_bind(mesh_object, bind)


def _live():
    # Imported lazily: the property module must import without the bridge present.
    from ..blender import live

    return live


def _update_preview(self, context):
    """Toggle the live preview when the checkbox changes (errors go to ``preview_error``)."""
    obj = self.id_data
    live = _live()
    if self.preview:
        if not live.is_active(obj):
            live.enable(obj)
    elif live.is_active(obj) or self.saved_state:
        live.disable(obj)


def _update_method(self, context):
    """Re-skin the live preview with the new method or blend group."""
    obj = self.id_data
    live = _live()
    if live.is_active(obj):
        live.refresh_session(obj)


# Which object the tools act on. The user may have the mesh itself active, its live-preview
# object, one of its comparison copies, or the armature driving it (while posing); all of
# these resolve to the skinned mesh whose settings are shown and used.


def _drives(armature_object, mesh_object):
    """True when one of ``mesh_object``'s Armature modifiers uses it (``blender.modifier``'s lookup;
    also for a set-up the bridge refuses, so that the tools report why)."""
    from ..blender.modifier import driving_armatures

    return armature_object in driving_armatures(mesh_object)


def _source_of(obj):
    """The mesh a dqskin preview, comparison copy or label was made from, else None."""
    from ..blender import compare, preview

    source = obj.get(preview.SOURCE)
    if not isinstance(source, bpy.types.Object):
        source = compare.source_of(obj)
    return source if source is not None and source.type == 'MESH' else None


def skinned_mesh(context):
    """The mesh object the DQ Skin tools act on, or None."""
    obj = context.object
    if obj is None:
        return None
    source = _source_of(obj)
    if source is not None:
        return source
    if obj.type == 'MESH':
        return obj
    if obj.type == 'ARMATURE':
        driven = [o for o in context.scene.objects if o.type == 'MESH' and _drives(obj, o)]
        driven = [o for o in driven if _source_of(o) is None]
        # Prefer a mesh with a live preview, then a bound one, then any.
        driven.sort(key=lambda o: (not o.dqskin.preview, not o.dqskin.is_bound, o.name))
        return driven[0] if driven else None
    return None


def target_meshes(context):
    """Every mesh the DQ Skin tools act on, in a stable order, each once.

    The selected meshes (a preview, comparison copy or label stands for its source), and every
    mesh that a selected armature deforms (``blender.modifier.driving_armatures``); the active
    object counts as selected, and comes first. Empty when none applies. Bind, Method, Preview, Compare and Bake
    act on all of them and report each by name.
    """
    objects = list(getattr(context, "selected_objects", None) or ())
    active = context.object
    if active is not None and active not in objects:
        objects.insert(0, active)
    elif active is not None:
        objects.remove(active)
        objects.insert(0, active)
    found = []
    for obj in objects:
        source = _source_of(obj)
        if source is not None:
            candidates = [source]
        elif obj.type == 'MESH':
            candidates = [obj]
        elif obj.type == 'ARMATURE':
            candidates = sorted((o for o in context.scene.objects
                                 if o.type == 'MESH' and _drives(obj, o) and _source_of(o) is None),
                                key=lambda o: o.name)
        else:
            candidates = []
        found.extend(c for c in candidates if c not in found)
    # A selected mesh that nothing deforms (a baked copy, a prop) is left out when others are
    # skinned; alone, the first is returned so that the tool says why it cannot skin it.
    from ..blender.modifier import driving_armatures

    skinned = [m for m in found if driving_armatures(m)]
    return skinned or found[:1]


def for_each_target(operator, meshes, act, stop_on_error=False, report_each=False):
    """Run ``act(mesh_object, index)`` for each mesh of ``meshes``, the loop every multi-mesh operator shares.

    ``act`` returns a short text of what it did (or None: nothing done). A ``DqskinError`` it raises is
    reported as one ERROR line (naming the mesh, as the bridge's messages do); with ``stop_on_error`` the
    meshes after it are left alone. Each text is reported as INFO (naming the mesh) when there are several
    meshes, or always with ``report_each``.
    Returns ``(done, failed)``: the meshes ``act`` did something for, and the messages of the failures.
    """
    from ..errors import DqskinError

    done, failed = [], []
    for index, mesh_object in enumerate(meshes):
        try:
            text = act(mesh_object, index)
        except DqskinError as exc:
            failed.append(str(exc))
            operator.report({'ERROR'}, str(exc))
            if stop_on_error:
                break
            continue
        if text:
            done.append(mesh_object)
            if report_each or len(meshes) > 1:
                operator.report({'INFO'}, f"{mesh_object.name}: {text}")
    return done, failed


def require_meshes(operator, context):
    """:func:`target_meshes`, or [] after reporting what the user should select."""
    meshes = target_meshes(context)
    if not meshes:
        require_mesh(operator, context)  # reports why
    return meshes


def require_mesh(operator, context):
    """:func:`skinned_mesh`, or None after reporting what the user should select."""
    mesh_object = skinned_mesh(context)
    if mesh_object is not None:
        return mesh_object
    active = context.object
    if active is None:
        operator.report({'ERROR'}, "No active object: select a mesh that has an Armature modifier")
    elif active.type == 'ARMATURE':
        operator.report(
            {'ERROR'},
            f"{active.name}: no mesh in the scene is deformed by this armature; "
            "give a mesh an Armature modifier using it",
        )
    else:
        operator.report(
            {'ERROR'},
            f"{active.name}: is a {active.type.lower()} object, not a mesh; "
            "select a mesh that has an Armature modifier",
        )
    return None


def poll_mode(operator_class, context, modes=('OBJECT',)):
    """An operator's poll: True in ``modes``; otherwise says why (Blender 3.0+ shows it)."""
    if context.mode in modes:
        return True
    if hasattr(operator_class, "poll_message_set"):
        names = " or ".join(m.replace("_", " ").title() for m in modes)
        operator_class.poll_message_set(f"Switch to {names} Mode first")
    return False


def _poll_mesh_object(self, obj):
    return obj.type == 'MESH'


#: Compare's methods (cor-show): short names fit the sidebar, the full names are the tooltips.
COMPARE_METHOD_ITEMS = (
    ('LBS', "LBS", "Linear blend skinning"),
    ('DQS', "DQS", "Dual quaternion skinning (Blender's Preserve Volume)"),
    ('COR', "CoR", "Centers of Rotation skinning (Le & Hodgins 2016)"),
)


# Blender 4.2 and 4.5 keep an add-on's settings on a library override when they are marked overridable;
# 5.0 records the override on the group's pointer instead, cannot apply it at the next load ("RNA_property_
# pointer_set: expected ID type") and says so on the console at every load: left unmarked there.
OVERRIDABLE = tuple(bpy.app.version) < (5, 0, 0)
_OVERRIDE = {"override": {"LIBRARY_OVERRIDABLE"}} if OVERRIDABLE else {}


def _overridable(cls):
    """Every property of ``cls`` marked library-overridable (where :data:`OVERRIDABLE`): on a library
    override (a linked character's mesh in a shot) a setting not so marked reads the library's value again
    after each reload, so the method, Sigma or Blend Group chosen in the shot were lost."""
    for prop in cls.__annotations__.values() if OVERRIDABLE else ():
        prop.keywords["override"] = set(prop.keywords.get("override", ())) | {"LIBRARY_OVERRIDABLE"}
    return cls


@_overridable
class DQSkinComparison(bpy.types.PropertyGroup):
    """The last LBS vs DQS comparison of this mesh (display data, written by ``dqskin.compare``)."""

    active: BoolProperty(name="Comparison Active", default=False)
    frame: IntProperty(name="Frame", description="Scene frame the metrics were measured at")
    lbs_object: PointerProperty(name="LBS Copy", type=bpy.types.Object, poll=_poll_mesh_object)
    dqs_object: PointerProperty(name="DQS Copy", type=bpy.types.Object, poll=_poll_mesh_object)
    lbs_volume_ratio: FloatProperty(
        name="LBS Volume Ratio", description="Volume of the LBS result divided by the rest volume"
    )
    dqs_volume_ratio: FloatProperty(
        name="DQS Volume Ratio", description="Volume of the DQS result divided by the rest volume"
    )
    lbs_min_radius: FloatProperty(
        name="LBS Minimum Radius",
        description="Smallest joint radius (or thickness) of the LBS result",
        subtype='DISTANCE',
        unit='LENGTH',
    )
    dqs_min_radius: FloatProperty(
        name="DQS Minimum Radius",
        description="Smallest joint radius (or thickness) of the DQS result",
        subtype='DISTANCE',
        unit='LENGTH',
    )
    rest_min_radius: FloatProperty(
        name="Rest Minimum Radius",
        description="Smallest joint radius (or thickness) in the rest pose",
        subtype='DISTANCE',
        unit='LENGTH',
    )
    lbs_max_displacement: FloatProperty(
        name="LBS Maximum Displacement",
        description="Largest distance of an LBS vertex from its rest position",
        subtype='DISTANCE',
        unit='LENGTH',
    )
    dqs_max_displacement: FloatProperty(
        name="DQS Maximum Displacement",
        description="Largest distance of a DQS vertex from its rest position",
        subtype='DISTANCE',
        unit='LENGTH',
    )
    max_difference: FloatProperty(
        name="Maximum LBS-DQS Distance",
        description="Largest distance between a vertex skinned by LBS and by DQS",
        subtype='DISTANCE',
        unit='LENGTH',
    )
    heat_min: FloatProperty(name="Heat Map Minimum", subtype='DISTANCE', unit='LENGTH')
    heat_max: FloatProperty(name="Heat Map Maximum", subtype='DISTANCE', unit='LENGTH')
    heat_attribute: StringProperty(name="Heat Map Attribute")

    # --- three methods (cor-show): what to compare, against what; CoR's numbers; the bulge ---
    methods: EnumProperty(
        name="Methods",
        description="The methods Compare shows side by side (two or three)",
        items=COMPARE_METHOD_ITEMS,
        options={'ENUM_FLAG'},
        default={'LBS', 'DQS', 'COR'},
    )
    reference: EnumProperty(
        name="Reference",
        description="The heat map shows each copy's distance from this method's result",
        items=COMPARE_METHOD_ITEMS,
        default='DQS',
    )
    shown: StringProperty(name="Compared", description="The methods of the last comparison (lbs,dqs,cor)")
    shown_reference: StringProperty(name="Compared Reference", description="The reference of the last comparison")
    heat_same: BoolProperty(name="Same", description="Every copy agrees with the reference to the tolerance")
    heat_tolerance: FloatProperty(
        name="Same Within", description="Distances below this (1e-5 of the mesh's diagonal) count as the same",
        subtype='DISTANCE', unit='LENGTH')
    volume_capped: BoolProperty(
        name="Volume Capped", description="The mesh is open: its volume is measured with the holes capped")
    undefined: StringProperty(
        name="Undefined", description="Why a measure shown as '-' is undefined (one reason a line)")
    joints: StringProperty(
        name="Joints", description="Where the smallest radius and the largest bulge were measured (one a line)")
    cor_object: PointerProperty(name="CoR Copy", type=bpy.types.Object, poll=_poll_mesh_object)
    cor_volume_ratio: FloatProperty(
        name="CoR Volume Ratio", description="Volume of the CoR result divided by the rest volume")
    cor_min_radius: FloatProperty(
        name="CoR Minimum Radius", description="Smallest joint radius of the CoR result",
        subtype='DISTANCE', unit='LENGTH')
    cor_max_displacement: FloatProperty(
        name="CoR Maximum Displacement", description="Largest distance of a CoR vertex from its rest position",
        subtype='DISTANCE', unit='LENGTH')
    lbs_bulge: FloatProperty(name="LBS Bulge", description="Joint bulge of the LBS result (d'/d - 1)")
    dqs_bulge: FloatProperty(name="DQS Bulge", description="Joint bulge of the DQS result (d'/d - 1)")
    cor_bulge: FloatProperty(name="CoR Bulge", description="Joint bulge of the CoR result (d'/d - 1)")
    lbs_difference: FloatProperty(
        name="LBS Difference", description="Largest distance of an LBS vertex from the reference's",
        subtype='DISTANCE', unit='LENGTH')
    dqs_difference: FloatProperty(
        name="DQS Difference", description="Largest distance of a DQS vertex from the reference's",
        subtype='DISTANCE', unit='LENGTH')
    cor_difference: FloatProperty(
        name="CoR Difference", description="Largest distance of a CoR vertex from the reference's",
        subtype='DISTANCE', unit='LENGTH')


@_overridable
class DQSkinObjectSettings(bpy.types.PropertyGroup):
    """dqskin settings of one object (``Object.dqskin``)."""

    method: EnumProperty(
        name="Method",
        description="How this mesh follows its armature in the preview, the comparison and the bake",
        items=METHOD_ITEMS,
        default='DQS',
        update=_update_method,
    )
    blend_group: StringProperty(
        name="Blend Group",
        description=(
            "Vertex group giving each vertex's share of dual quaternion skinning "
            "(0 = linear, 1 = dual quaternion)"
        ),
        default="",
        update=_update_method,
    )
    preview: BoolProperty(
        name="Live Preview",
        description=(
            "Show this mesh skinned by its DQ Skin method, following the pose. In the modifier stack "
            "wherever Blender can host the method (renders and exports get it, weight painting works); "
            "else (CoR before Blender 4.2 or with a mask group) a preview copy for the viewport "
            "only. Turning it off restores the mesh as it was"
        ),
        default=False,
        update=_update_preview,
    )
    preview_copy: BoolProperty(
        name="Preview Copy",
        description=(
            "Show the live preview as a copy skinned by DQ Skin's own engine, even where the modifier "
            "stack could host the method (to check one against the other); viewport only"
        ),
        default=False,
        update=_update_method,
    )

    # Bind summary (written by record_bind, for dqskin.bind and dqskin.add_sample_rig).
    is_bound: BoolProperty(name="Bound", default=False)
    bind_armature: StringProperty(name="Armature", description="Armature the weights were read for")
    bind_vertex_count: IntProperty(name="Vertices")
    bind_bone_count: IntProperty(name="Deforming Bones")
    bind_max_influences: IntProperty(name="Influences", description="Most bones acting on one vertex")
    bind_seconds: FloatProperty(name="Bind Time", description="Seconds reading and caching the weights")
    # Centers of Rotation (method 'COR'): read by dqskin.blender.cor.settings_of. No update callback:
    # a slider drag must not recompute the centres (seconds) per step; the next bind or frame does.
    cor_sigma: FloatProperty(
        name="Sigma",
        description="Width of the weight similarity of Centers of Rotation (the paper's 0.1); smaller keeps "
        "each centre closer to vertices weighted alike. Changing it recomputes the centres",
        default=0.1, min=0.005, soft_max=0.5, precision=3,
    )
    cor_subdivide: BoolProperty(
        name="Subdivide",
        description="Subdivide the mesh (for the computation only) where the weights change quickly across "
        "an edge, so coarse meshes get smooth centres",
        default=True,
    )
    cor_max_weight_distance: FloatProperty(
        name="Max Weight Step",
        description="Subdivide until no edge's weights differ by more than this (the paper's 0.1)",
        default=0.1, min=0.02, soft_max=0.5, precision=3,
    )
    bind_signature: StringProperty(
        name="Bind Signature",
        description="The bind's signature (vertex count, groups, armature, bones, weight checksum; JSON), "
        "compared with the mesh to say when it changed since the bind",
        default="",
    )

    # Live preview state (written by dqskin.blender.live; survives save and reopen).
    preview_object: PointerProperty(
        name="Preview Object",
        description="The object showing the live preview of this mesh",
        type=bpy.types.Object,
        poll=_poll_mesh_object,
    )
    saved_state: StringProperty(
        name="Saved State",
        description="What the live preview changed on this object, restored when it is turned off (JSON)",
        default="",
    )
    preview_error: StringProperty(name="Preview Error", default="")

    comparison: PointerProperty(type=DQSkinComparison)


def _update_use_scene_range(self, context):
    # Like the timeline's preview range: the first time the bake gets its own range, it
    # starts as the scene's.
    if not self.use_scene_range and not self.range_set:
        scene = self.id_data
        self.frame_start, self.frame_end = scene.frame_start, scene.frame_end
        self.range_set = True


def _update_frame_start(self, context):
    self.range_set = True
    if self.frame_end < self.frame_start:
        self.frame_end = self.frame_start


def _update_frame_end(self, context):
    self.range_set = True
    if self.frame_start > self.frame_end:
        self.frame_start = self.frame_end


class DQSkinBakeSettings(bpy.types.PropertyGroup):
    """The Bake panel's frame range (``Scene.dqskin_bake``); the scene's own range is never written."""

    use_scene_range: BoolProperty(
        name="Use Scene Range",
        description="Bake the scene's frame range; turn off to give the bake its own Start and End",
        default=True,
        update=_update_use_scene_range,
    )
    frame_start: IntProperty(name="Start", description="First frame to bake", default=1, min=0,
                             update=_update_frame_start)
    frame_end: IntProperty(name="End", description="Last frame to bake", default=250, min=0,
                           update=_update_frame_end)
    range_set: BoolProperty(name="Range Set", default=False, options={'HIDDEN'})


def bake_range(scene):
    """(start, end) the Bake panel shows: the scene's range or the bake's own."""
    settings = getattr(scene, "dqskin_bake", None)
    if settings is None or settings.use_scene_range:
        return scene.frame_start, scene.frame_end
    return settings.frame_start, settings.frame_end


classes = (
    DQSkinComparison,
    DQSkinObjectSettings,
    DQSkinBakeSettings,
)


def register():
    bpy.types.Object.dqskin = PointerProperty(type=DQSkinObjectSettings, **_OVERRIDE)
    bpy.types.Scene.dqskin_bake = PointerProperty(type=DQSkinBakeSettings)


def unregister():
    # Also called after a register() that failed half-way.
    if hasattr(bpy.types.Scene, "dqskin_bake"):
        del bpy.types.Scene.dqskin_bake
    if hasattr(bpy.types.Object, "dqskin"):
        del bpy.types.Object.dqskin
