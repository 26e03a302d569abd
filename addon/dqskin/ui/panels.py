# SPDX-License-Identifier: GPL-3.0-or-later
"""The "DQ Skin" sidebar tab of the 3D View, and the menu entries.

Every Panel and Menu of the add-on is here. ``VIEW3D_PT_dqskin`` is the main panel; its
sub-panels (``bl_parent_id = "VIEW3D_PT_dqskin"``) follow the user's path: Bind, Method, Live
Preview, Modifier Stack, Compare (with Metrics), Bake, and Screw Interpolation (for an armature). Menus: Object ▸
DQ Skin and Add ▸ Armature ▸ DQ Skin Sample Rig; both make the operators findable with F3.

Panels only draw: every change goes through an operator or a property. Buttons name their
operator by its class's ``bl_idname`` (never a string), so a renamed operator fails at import.
"""
import math

import bpy
from bpy.types import Menu, Panel

from . import properties
from .ops_bake import DQSKIN_OT_bake
from .ops_compare import DQSKIN_OT_compare, DQSKIN_OT_compare_clear
from .ops_pose import DQSKIN_OT_bake_screw, DQSKIN_OT_slerp_pose
from .ops_sample import DQSKIN_OT_add_sample_rig
from .ops_skin import DQSKIN_OT_bind, DQSKIN_OT_method_set, DQSKIN_OT_preview_toggle
from .ops_stack import DQSKIN_OT_apply_to_stack, DQSKIN_OT_remove_from_stack
from .preferences import METHOD_ITEMS

MAIN_PANEL = "VIEW3D_PT_dqskin"


def _length(context, value, precision=3):
    """A length as the scene's unit settings show it ("-" when not measured)."""
    if math.isnan(value):
        return "-"
    units = context.scene.unit_settings
    if units.system == 'NONE':
        return f"{value:.{precision}g}"
    return bpy.utils.units.to_string(units.system, 'LENGTH', value * units.scale_length, precision=precision)


class _DQSkinPanel:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "DQ Skin"


class _DQSkinSubPanel(_DQSkinPanel):
    bl_parent_id = MAIN_PANEL

    @classmethod
    def poll(cls, context):
        return properties.skinned_mesh(context) is not None


class VIEW3D_PT_dqskin(_DQSkinPanel, Panel):
    bl_label = "DQ Skin"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False

        mesh_object = properties.skinned_mesh(context)
        if mesh_object is None:
            col = layout.column(align=True)
            col.label(text="Select a skinned mesh", icon='INFO')
            col.separator()
            col.operator(DQSKIN_OT_add_sample_rig.bl_idname, text="Add Sample Rig", icon='OUTLINER_OB_ARMATURE')
            return
        row = layout.row()
        row.label(text=mesh_object.name, icon='OUTLINER_OB_MESH')
        if context.object != mesh_object:
            row.label(text=f"via {context.object.name}", icon='LINKED')


class VIEW3D_PT_dqskin_bind(_DQSkinSubPanel, Panel):
    bl_label = "Bind"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        from ..blender.freshness import bind_is_stale

        mesh_object = properties.skinned_mesh(context)
        settings = mesh_object.dqskin

        from ..blender.skinning import refusal

        refused = refusal(mesh_object)  # what dqskin refuses in this set-up, or None (never raises)
        if refused:
            _label_lines(layout, refused, icon='CANCEL')
        if settings.is_bound and bind_is_stale(mesh_object):
            _label_lines(layout, "The mesh changed since the bind", icon='ERROR')
        if settings.is_bound:
            col = layout.column(align=True)
            _value_row(col, "Armature", settings.bind_armature, icon='ARMATURE_DATA')
            _value_row(col, "Vertices", f"{settings.bind_vertex_count:,}")
            _value_row(col, "Bones", str(settings.bind_bone_count))
            _value_row(col, "Influences", f"up to {settings.bind_max_influences}")
            if settings.bind_seconds > 0.0:
                _value_row(col, "Read In", f"{settings.bind_seconds:.2f} s")
            if settings.method == 'COR':
                _draw_centers(layout, mesh_object, settings)
            layout.operator(DQSKIN_OT_bind.bl_idname, text="Rebind", icon='FILE_REFRESH')
        else:
            layout.label(text="Weights not read yet", icon='INFO')
            layout.operator(DQSKIN_OT_bind.bl_idname, icon='MOD_ARMATURE')


def _draw_centers(layout, mesh_object, settings):
    """When and how fast the CoR centres were computed, and where they are kept."""
    from ..blender import cor as bridge_cor

    col = layout.column(align=True)
    status = bridge_cor.status(mesh_object, settings.bind_signature)
    if status is None:
        _label_lines(col, "Centers not computed: rebind", icon='INFO')
        return
    _value_row(col, "Centers", _when(status["computed_at"]), icon='PIVOT_INDIVIDUAL')
    _value_row(col, "Took", f"{status['seconds']:.2f} s")
    if status["where"] == "memory":
        _label_lines(col, "In memory only: linked mesh", icon='LIBRARY_DATA_DIRECT')
    if not status["current"]:
        _label_lines(col, "Centers out of date: rebind", icon='ERROR')


class VIEW3D_PT_dqskin_method(_DQSkinSubPanel, Panel):
    bl_label = "Method"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        mesh_object = properties.skinned_mesh(context)
        settings = mesh_object.dqskin

        meshes = properties.target_meshes(context)
        if len(meshes) > 1:  # a rig's meshes: one menu sets them all (Set Method), each keeps its groups
            names = {key: name for key, name, _d in METHOD_ITEMS}
            methods = sorted({m.dqskin.method for m in meshes})
            text = names[methods[0]] if len(methods) == 1 else "Mixed"
            layout.operator_menu_enum(DQSKIN_OT_method_set.bl_idname, "method", text=f"{text} ({len(meshes)} meshes)")
        else:
            layout.prop(settings, "method")
        col = layout.column()
        col.active = settings.method == 'BLEND'
        col.prop_search(settings, "blend_group", mesh_object, "vertex_groups", text="Group")
        if settings.method == 'BLEND' and not settings.blend_group:
            _label_lines(col, "Pick the DQS factor group", icon='ERROR')
        if settings.method == 'COR':
            col = layout.column(align=True)
            col.prop(settings, "cor_sigma")
            col.prop(settings, "cor_subdivide")
            sub = col.column(align=True)
            sub.active = settings.cor_subdivide
            sub.prop(settings, "cor_max_weight_distance", text="Step")  # (its tooltip names it in full)


class VIEW3D_PT_dqskin_preview(_DQSkinSubPanel, Panel):
    bl_label = "Live Preview"

    def draw_header(self, context):
        settings = properties.skinned_mesh(context).dqskin
        self.layout.prop(settings, "preview", text="")

    def draw(self, context):
        from ..blender import live

        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        mesh_object = properties.skinned_mesh(context)
        settings = mesh_object.dqskin

        if settings.preview_error:
            box = layout.box()
            _label_lines(box, settings.preview_error, icon='ERROR')
        col = layout.column(align=True)
        if settings.preview and live.in_stack(mesh_object):
            _label_lines(col, "In the stack: renders and exports get it", icon='MODIFIER')
        elif settings.preview:
            _label_lines(col, "Preview copy: " + (live.where(mesh_object)[1] or "dqskin's engine"), icon='DUPLICATE')
        else:  # says what Start will do, and why
            place, why = live.where(mesh_object)
            _label_lines(col, "Goes into the modifier stack" if place == "stack" else f"Preview copy: {why}",
                         icon='MODIFIER' if place == "stack" else 'DUPLICATE')
        layout.prop(settings, "preview_copy")
        if not settings.preview:
            layout.operator(DQSKIN_OT_preview_toggle.bl_idname, text="Start Preview", icon='PLAY')
            return
        if not live.in_stack(mesh_object):
            col = layout.column(align=True)
            if settings.preview_object is not None:
                _value_row(col, "Object", settings.preview_object.name, icon='OUTLINER_OB_MESH')
            times = live.frame_times(mesh_object)
            if times:
                recent = sorted(times[-30:])
                _value_row(col, "Update", f"{recent[len(recent) // 2] * 1000.0:.1f} ms")
            elif not live.is_active(mesh_object):
                _label_lines(col, "Paused: enable dqskin or rebind", icon='PAUSE')
            # The copy does not render (hide_render): renders show Blender's own modifier.
            _label_lines(layout, "Viewport only: bake to render", icon='INFO')
        layout.operator(DQSKIN_OT_preview_toggle.bl_idname, text="Stop and Restore", icon='LOOP_BACK')


def _stack_problem(stack, mesh_object, state):
    """The Modifier Stack panel's one error line for a mesh with dqskin in its stack (``state``), or None:
    the first of a rig gone, a part of the CoR deformer gone, the user's modifiers changed around dqskin's,
    for CoR a shape-key set-up it does not deform or a changed rest pose, stale centres."""
    gone = stack.armature_gone(mesh_object)
    if gone:
        return f"{gone}: Remove, or put the rig back and Apply Again"
    missing = stack.missing_parts(mesh_object)
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        return f"{missing[0]} is gone{more}: Apply again"
    problem = stack.modifier_problem(mesh_object)
    if problem:
        return problem
    if state["method"] == "cor":
        from ..blender.mesh_io import shape_key_refusal

        keys = shape_key_refusal(mesh_object)
        if keys:
            return keys
        rig = stack.rest_pose_changed(mesh_object)
        if rig is not None:
            return f"The rest pose of {rig.name} changed since Apply: Apply again"
    if stack.centers_are_stale(mesh_object):
        return "Centres out of date: Apply again"
    return None


class VIEW3D_PT_dqskin_stack(_DQSkinSubPanel, Panel):
    bl_label = "Modifier Stack"

    def draw(self, context):
        from ..blender import stack
        from ..errors import SkinningError

        layout = self.layout
        mesh_object = properties.skinned_mesh(context)
        damage = None
        try:
            state = stack.stack_state(mesh_object)
        except SkinningError as error:  # its record was edited by hand: the operators refuse, saying so
            state, damage = None, str(error)
        col = layout.column(align=True)
        if damage:
            _label_lines(col, "DQ Skin's stack record is damaged (see Apply's message)", icon='ERROR')
        elif state is None:
            _label_lines(col, "Not in the stack: renders use the Armature modifier", icon='INFO')
        else:
            text = {key.lower(): name for key, name, _d in METHOD_ITEMS}.get(state["method"], state["method"])
            engine = (state.get("cor") or {}).get("engine", "nodes")
            if state["method"] == "cor":  # a file saved with a removed engine still removes; Apply renews it
                text += " (Geometry Nodes)" if engine == "nodes" else f" (old '{engine}' engine: Apply Again)"
            _label_lines(col, f"In the stack: {text}" + (" (Live Preview)" if state.get("preview") else ""),
                         icon='MODIFIER')
            problem = _stack_problem(stack, mesh_object, state)
            if problem:
                _label_lines(col, problem, icon='ERROR')
        if context.object is not None and context.object.type == 'ARMATURE':
            _label_lines(col, f"Acts on every mesh of {context.object.name}", icon='ARMATURE_DATA')
        row = layout.row(align=True)
        row.operator(DQSKIN_OT_apply_to_stack.bl_idname, text="Apply" if state is None else "Apply Again",
                     icon='MODIFIER')
        sub = row.row(align=True)
        sub.enabled = state is not None
        sub.operator(DQSKIN_OT_remove_from_stack.bl_idname, text="Remove", icon='X')


class VIEW3D_PT_dqskin_compare(_DQSkinSubPanel, Panel):
    bl_label = "Compare"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        comparison = properties.skinned_mesh(context).dqskin.comparison

        # Which methods (toggles "LBS" "DQS" "CoR", full names as tooltips) and the heat map's reference.
        row = layout.row(align=True)
        row.use_property_split = False
        row.prop(comparison, "methods", expand=True)
        layout.prop(comparison, "reference", text="Against")
        row = layout.row(align=True)
        row.operator(DQSKIN_OT_compare.bl_idname, text="Compare" if not comparison.active else "Update",
                     icon='MOD_MESHDEFORM')
        sub = row.row(align=True)
        sub.enabled = comparison.active
        sub.operator(DQSKIN_OT_compare_clear.bl_idname, text="", icon='X')
        if not comparison.active:
            return
        # The legend of the heat map: each copy's distance from the reference's vertex.
        col = layout.column(align=True)
        if comparison.heat_same:
            _value_row(col, "Same", f"< {_length(context, comparison.heat_tolerance)}", icon='COLORSET_04_VEC')
        else:
            _value_row(col, "Same", _length(context, comparison.heat_min), icon='COLORSET_04_VEC')
            _value_row(col, "Apart", _length(context, comparison.heat_max), icon='COLORSET_01_VEC')
        shading = getattr(context.space_data, "shading", None)
        if shading is not None and shading.type == 'SOLID':
            # Solid shading by colour attribute ('VERTEX' is the identifier of "Attribute").
            row = layout.row()
            row.use_property_split = False
            row.prop_enum(shading, "color_type", 'VERTEX', text="Show Heat Map", icon='COLOR')


def _percent(value):
    return "-" if math.isnan(value) else f"{100.0 * value:+.1f}%"


class VIEW3D_PT_dqskin_metrics(_DQSkinPanel, Panel):
    bl_label = "Metrics"
    bl_parent_id = "VIEW3D_PT_dqskin_compare"

    @classmethod
    def poll(cls, context):
        mesh_object = properties.skinned_mesh(context)
        return mesh_object is not None and mesh_object.dqskin.comparison.active

    def draw(self, context):
        layout = self.layout
        c = properties.skinned_mesh(context).dqskin.comparison
        from ..blender.compare import SHORT_LABELS as short

        shown = [m for m in c.shown.split(",") if m in short] or ["lbs", "dqs"]

        def values(name, text):
            return [text(getattr(c, f"{m}_{name}")) for m in shown]

        # Row names of at most 6 characters and cells of at most 5 ("35cm", "+9.4%", "0.993"): what fits
        # three columns at the sidebar's default width ("Frame 28" and "35.4 cm" were cut there; the
        # labels beside the copies and the render sheets give three digits).
        def length(v):
            return _length(context, v, precision=2).replace(" ", "")

        layout.label(text=f"Frame {c.frame}")
        col = layout.column(align=True)
        _metric_row(col, "", [short[m] for m in shown])
        capped = "*" if c.volume_capped else ""
        _metric_row(col, "Volume", values("volume_ratio", lambda v: _ratio(v) + (capped if not math.isnan(v) else "")))
        _metric_row(col, "Radius", values("min_radius", length))
        _metric_row(col, "Bulge", values("bulge", _percent))
        _metric_row(col, "Moved", values("max_displacement", length))
        _metric_row(col, f"To {short.get(c.shown_reference, '-')}", values("difference", length))
        col = layout.column(align=True)
        col.label(text=f"Rest radius {_length(context, c.rest_min_radius)}")
        for line in c.joints.splitlines():  # which joints the radius and the bulge are (a character has many)
            _label_lines(col, line)
        if c.volume_capped:
            col.label(text="*open mesh: holes capped", icon='INFO')
        for line in c.undefined.splitlines():  # why a '-' is there (a bone scaled to zero, no volume)
            _label_lines(col, line, icon='INFO')


def _ratio(value):
    return "-" if math.isnan(value) else f"{value:.3f}"


def _metric_row(layout, name, cells):
    """One row of the metrics table: name, then one value per compared method (two or three)."""
    split = layout.split(factor=0.3 if len(cells) > 2 else 0.34, align=True)
    split.label(text=name)
    row = split.row(align=True)
    for cell in cells:
        row.label(text=cell)


class VIEW3D_PT_dqskin_bake(_DQSkinSubPanel, Panel):
    bl_label = "Bake"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        scene = context.scene

        # The bake's own range (Scene.dqskin_bake), or the scene's shown read-only:
        # choosing what to bake never changes the timeline.
        settings = getattr(scene, "dqskin_bake", None)
        if settings is not None:
            layout.prop(settings, "use_scene_range", text="Scene Range")
        col = layout.column(align=True)
        if settings is None or settings.use_scene_range:
            col.enabled = False
            source = scene
        else:
            source = settings
        col.prop(source, "frame_start", text="Frames")
        col.prop(source, "frame_end", text="End")
        col = layout.column(align=True)
        op = col.operator(DQSKIN_OT_bake.bl_idname, text="Bake Point Cache (.pc2)", icon='FILE_CACHE')
        op.target = 'PC2'
        op = col.operator(DQSKIN_OT_bake.bl_idname, text="Bake Shape Keys", icon='SHAPEKEY_DATA')
        op.target = 'SHAPE_KEYS'


class VIEW3D_PT_dqskin_pose(_DQSkinPanel, Panel):
    bl_parent_id = MAIN_PANEL
    bl_label = "Screw Interpolation"
    bl_options = {'DEFAULT_CLOSED'}

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == 'ARMATURE'

    def draw(self, context):
        layout = self.layout
        obj = context.object
        col = layout.column(align=True)
        col.enabled = obj.mode == 'POSE'
        col.operator(DQSKIN_OT_slerp_pose.bl_idname, icon='IPO_EASE_IN_OUT')
        col.operator(DQSKIN_OT_bake_screw.bl_idname, icon='ACTION')
        if obj.mode != 'POSE':
            layout.label(text="Switch to Pose Mode", icon='INFO')
        elif obj.animation_data is None or obj.animation_data.action is None:
            layout.label(text="Key two poses first", icon='INFO')


#: Characters of a label that fit the sidebar at its default width (Blender 3.4's screenshot cut the
#: 51 of "Not in the stack: renders use the Armature modifier" after 28, with its icon; wider letters
#: cut a line of 26).
LINE_WIDTH = 24


def _label_lines(layout, text, icon='NONE'):
    """``text`` as labels of at most :data:`LINE_WIDTH` characters, broken between words; the lines after
    the first are indented under the icon."""
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > LINE_WIDTH:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    lines.append(line)
    for number, part in enumerate(lines):
        layout.label(text=part, icon=icon if number == 0 or icon == 'NONE' else 'BLANK1')


def _when(seconds):
    """A time short enough for the sidebar: "14:05" today, else "Dec 17"."""
    import time

    moment = time.localtime(seconds)
    same_day = time.strftime("%Y%m%d", moment) == time.strftime("%Y%m%d", time.localtime())
    return time.strftime("%H:%M" if same_day else "%b %d", moment)


def _value_row(layout, label, value, icon='NONE'):
    """A read-only "label: value" row aligned like a property-split row."""
    split = layout.split(factor=0.4, align=True)
    left = split.row()
    left.alignment = 'RIGHT'
    left.label(text=label)
    split.label(text=value, icon=icon)


class VIEW3D_MT_dqskin(Menu):
    bl_label = "DQ Skin"

    def draw(self, context):
        layout = self.layout
        layout.operator(DQSKIN_OT_bind.bl_idname, icon='MOD_ARMATURE')
        layout.operator(DQSKIN_OT_preview_toggle.bl_idname, icon='PLAY')
        layout.separator()
        layout.operator(DQSKIN_OT_apply_to_stack.bl_idname, icon='MODIFIER')
        layout.operator(DQSKIN_OT_remove_from_stack.bl_idname, icon='X')
        layout.separator()
        layout.operator(DQSKIN_OT_compare.bl_idname, icon='MOD_MESHDEFORM')
        layout.operator(DQSKIN_OT_compare_clear.bl_idname, icon='X')
        layout.separator()
        layout.operator(DQSKIN_OT_bake.bl_idname, text="Bake Point Cache", icon='FILE_CACHE').target = 'PC2'
        layout.operator(DQSKIN_OT_bake.bl_idname, text="Bake Shape Keys", icon='SHAPEKEY_DATA').target = 'SHAPE_KEYS'
        layout.separator()
        layout.operator(DQSKIN_OT_add_sample_rig.bl_idname, icon='OUTLINER_OB_ARMATURE')


def _draw_object_menu(self, context):
    self.layout.separator()
    self.layout.menu(VIEW3D_MT_dqskin.__name__, icon='MOD_ARMATURE')


def _draw_armature_add_menu(self, context):
    self.layout.operator(DQSKIN_OT_add_sample_rig.bl_idname, text="DQ Skin Sample Rig", icon='MOD_ARMATURE')


classes = (
    VIEW3D_PT_dqskin,
    VIEW3D_PT_dqskin_bind,
    VIEW3D_PT_dqskin_method,
    VIEW3D_PT_dqskin_preview,
    VIEW3D_PT_dqskin_stack,
    VIEW3D_PT_dqskin_compare,
    VIEW3D_PT_dqskin_metrics,
    VIEW3D_PT_dqskin_bake,
    VIEW3D_PT_dqskin_pose,
    VIEW3D_MT_dqskin,
)

_MENUS = (
    ("VIEW3D_MT_object", _draw_object_menu),
    ("VIEW3D_MT_armature_add", _draw_armature_add_menu),
)


def register():
    for menu_name, draw in _MENUS:
        getattr(bpy.types, menu_name).append(draw)


def unregister():
    for menu_name, draw in reversed(_MENUS):
        getattr(bpy.types, menu_name).remove(draw)
