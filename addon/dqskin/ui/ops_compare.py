# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: compare LBS, DQS and CoR (any two) side by side, and remove the comparison again.

The comparison itself (copies, labels, heat map, metrics) is made by
``dqskin.blender.compare``; these operators pick the mesh, the methods and the reference (from
``Object.dqskin.comparison``, the Compare panel's toggles), the heat-map range from the add-on
preferences, and copy the metrics into ``Object.dqskin.comparison`` for the panel.
"""
import math

import bpy
from bpy.props import EnumProperty
from bpy.types import Operator

from ..blender import transaction
from . import properties
from .preferences import get_preferences


def _number(value):
    """A metric for a FloatProperty: None (no joint found) becomes NaN, drawn as '-'."""
    return float("nan") if value is None else float(value)


def store_metrics(mesh_object, comparison, frame):
    """Copy a ``compare.Comparison`` (from create/update_comparison) into ``mesh_object.dqskin.comparison``."""
    from ..blender import compare

    stored = mesh_object.dqskin.comparison
    for method in compare.METHODS:
        measured = comparison.metrics.get(method)
        setattr(stored, f"{method}_object", comparison.objects.get(method))
        setattr(stored, f"{method}_volume_ratio", _number(measured and measured.volume_ratio))
        setattr(stored, f"{method}_min_radius", _number(measured and measured.min_joint_radius))
        setattr(stored, f"{method}_max_displacement", _number(measured and measured.max_displacement_from_rest))
        setattr(stored, f"{method}_bulge", _number(measured and measured.bulge))
        setattr(stored, f"{method}_difference", _number(comparison.differences.get(method)))
    stored.shown = ",".join(m for m in compare.METHODS if m in comparison.objects)
    stored.shown_reference = comparison.reference
    stored.volume_capped = any(not m.volume_closed for m in comparison.metrics.values())
    stored.heat_same = comparison.heat_range[1] <= 0.0
    stored.heat_tolerance = float(comparison.tolerance)
    stored.rest_min_radius = _number(comparison.rest_min_joint_radius)
    stored.max_difference = float(comparison.max_displacement)
    stored.heat_min, stored.heat_max = (float(x) for x in comparison.heat_range)
    stored.heat_attribute = compare.HEAT_ATTRIBUTE
    stored.frame = frame
    stored.active = True


def clear_metrics(mesh_object):
    stored = mesh_object.dqskin.comparison
    stored.active = False
    stored.lbs_object = None
    stored.dqs_object = None
    stored.cor_object = None


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_compare(Operator):
    """Place an LBS, a DQS and a CoR copy of this mesh (or the two chosen) side by side, each coloured
    by how far it is from the reference method, and measure all (volume ratio, smallest joint radius,
    joint bulge, largest displacement)"""

    bl_idname = "dqskin.compare"
    bl_label = "Compare Methods"
    bl_options = {'REGISTER', 'UNDO'}

    methods: EnumProperty(
        name="Methods", description="The methods to show (empty: the Compare panel's choice)",
        items=properties.COMPARE_METHOD_ITEMS, options={'ENUM_FLAG', 'SKIP_SAVE'}, default=set())
    reference: EnumProperty(
        name="Reference", description="The heat map's reference (Default: the Compare panel's choice)",
        items=(('DEFAULT', "Default", "The Compare panel's choice"),) + properties.COMPARE_METHOD_ITEMS,
        options={'SKIP_SAVE'}, default='DEFAULT')

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context)

    def execute(self, context):
        from ..blender import compare

        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        prefs = get_preferences(context)
        heat_range = prefs.heatmap_max if prefs.heatmap_range == 'FIXED' else None
        settings = mesh_object.dqskin.comparison
        methods = [m.lower() for m in (self.methods or settings.methods)]
        reference = (settings.reference if self.reference == 'DEFAULT' else self.reference).lower()
        if len(methods) < 2:
            self.report({'ERROR'}, f"{mesh_object.name}: choose two or three methods to compare")
            return {'CANCELLED'}
        if reference not in methods:
            reference = "dqs" if "dqs" in methods else methods[0]
        try:
            # Labels face the 3D view the user compares in, copies side by side across it.
            region_data = getattr(context, "region_data", None)
            view_rotation = getattr(region_data, "view_rotation", None)
            comparison = compare.create_comparison(mesh_object, heat_range=heat_range,
                                                   view_rotation=view_rotation, methods=methods,
                                                   reference=reference)
            store_metrics(mesh_object, comparison, context.scene.frame_current)
        except ValueError as exc:  # SkinningError and the metrics' ValueError name the problem
            compare.remove_comparison(mesh_object)
            clear_metrics(mesh_object)
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        stored = mesh_object.dqskin.comparison
        shown = stored.shown.split(",")
        short = compare.SHORT_LABELS
        volumes = ", ".join(f"{short[m]} {getattr(stored, m + '_volume_ratio'):.3f}" for m in shown)
        radii = ", ".join(f"{short[m]} {_fmt(getattr(stored, m + '_min_radius'))}" for m in shown)
        bulges = ", ".join(f"{short[m]} {_fmt(getattr(stored, m + '_bulge'))}" for m in shown)
        capped = " (capped)" if stored.volume_capped else ""
        self.report({'INFO'}, f"{mesh_object.name}: frame {stored.frame}: volume{capped} {volumes}; "
                              f"min radius {radii}; bulge {bulges}")
        return {'FINISHED'}


def _fmt(value):
    return "-" if math.isnan(value) else f"{value:.3f}"


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_compare_clear(Operator):
    """Remove the comparison's copies, their labels and heat map"""

    bl_idname = "dqskin.compare_clear"
    bl_label = "Remove Comparison"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context)

    def execute(self, context):
        from ..blender import compare

        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        if compare.find_comparison(mesh_object) is None and not mesh_object.dqskin.comparison.active:
            self.report({'ERROR'}, f"{mesh_object.name}: has no comparison to remove; run Compare first")
            return {'CANCELLED'}
        active = context.view_layer.objects.active
        active_name = active.name_full if active is not None else None
        compare.remove_comparison(mesh_object)
        clear_metrics(mesh_object)
        if active_name is not None and active_name not in bpy.data.objects:
            context.view_layer.objects.active = mesh_object  # a removed copy was active
        self.report({'INFO'}, f"{mesh_object.name}: comparison removed")
        return {'FINISHED'}


classes = (
    DQSKIN_OT_compare,
    DQSKIN_OT_compare_clear,
)
