# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: compare LBS and DQS side by side, and remove the comparison again.

The comparison itself (copies, labels, heat map, metrics) is made by
``dqskin.blender.compare``; these operators pick the mesh and the heat-map range from the
add-on preferences, and copy the metrics into ``Object.dqskin.comparison`` for the panel.
"""
import math

import bpy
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
    for method in ("lbs", "dqs"):
        measured = comparison.metrics[method]
        setattr(stored, f"{method}_volume_ratio", _number(measured.volume_ratio))
        setattr(stored, f"{method}_min_radius", _number(measured.min_joint_radius))
        setattr(stored, f"{method}_max_displacement", _number(measured.max_displacement_from_rest))
        setattr(stored, f"{method}_object", comparison.objects[method])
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


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_compare(Operator):
    """Place an LBS and a DQS copy of this mesh side by side, coloured by how far they differ,
    and measure both (volume ratio, smallest joint radius, largest displacement)"""

    bl_idname = "dqskin.compare"
    bl_label = "Compare LBS vs DQS"
    bl_options = {'REGISTER', 'UNDO'}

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
        try:
            # Labels face the 3D view the user compares in, copies side by side across it.
            region_data = getattr(context, "region_data", None)
            view_rotation = getattr(region_data, "view_rotation", None)
            comparison = compare.create_comparison(mesh_object, heat_range=heat_range,
                                                   view_rotation=view_rotation)
            store_metrics(mesh_object, comparison, context.scene.frame_current)
        except ValueError as exc:  # SkinningError and the metrics' ValueError name the problem
            compare.remove_comparison(mesh_object)
            clear_metrics(mesh_object)
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        stored = mesh_object.dqskin.comparison
        self.report(
            {'INFO'},
            f"{mesh_object.name}: frame {stored.frame}: volume LBS {stored.lbs_volume_ratio:.3f}, "
            f"DQS {stored.dqs_volume_ratio:.3f}; min radius LBS {_fmt(stored.lbs_min_radius)}, "
            f"DQS {_fmt(stored.dqs_min_radius)}",
        )
        return {'FINISHED'}


def _fmt(value):
    return "-" if math.isnan(value) else f"{value:.3f}"


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_compare_clear(Operator):
    """Remove the LBS and DQS comparison copies, their labels and heat map"""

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
