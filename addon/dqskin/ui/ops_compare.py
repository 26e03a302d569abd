# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: compare LBS, DQS and CoR (any two) side by side, and remove the comparison again.

The comparison itself (copies, labels, heat map, metrics) is made by
``dqskin.blender.compare``; these operators pick the meshes (``properties.require_meshes``: the
selected meshes and every mesh a selected armature deforms, compared together: one offset per
method for all of them), the methods and the reference (from the active mesh's
``Object.dqskin.comparison``, the Compare panel's toggles), the heat-map range from the add-on
preferences, and copy each mesh's metrics into its ``Object.dqskin.comparison`` for the panel.
One report per mesh, naming it; a measure that is undefined says why.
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


# Compare's measures that can be undefined, as the report (and, capitalised, the Metrics panel) names them.
MEASURE_NAMES = {"volume_ratio": "volume", "min_joint_radius": "min radius", "bulge": "bulge"}


def joint_lines(measured):
    """Where the comparison's joint measures were taken, a line each: the most collapsed joint (of the
    method whose radius ratio is smallest) and the joint of the largest bulge, with their method; on a
    character, with many joints, the table's numbers say nothing without them."""
    from ..blender.compare import SHORT_LABELS
    from ..blender.measuring import most_collapsed

    lines = []
    collapsed = most_collapsed(measured)
    if collapsed is not None:
        ratio, key, joint = collapsed
        lines.append(f"Radius: {joint}, {SHORT_LABELS[key]} {ratio:.2f} of rest")
    bulge = [(m.bulge, key, m.bulge_joint) for key, m in measured.items() if m.bulge is not None and m.bulge_joint]
    if bulge:
        value, key, joint = max(bulge)
        lines.append(f"Bulge: {joint}, {SHORT_LABELS[key]} {100.0 * value:+.1f}%")
    return "\n".join(lines)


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
    reasons = {}  # one line a reason, naming the measures it leaves undefined
    for m in comparison.metrics.values():
        for name, why in m.undefined.items():
            if why:
                reasons.setdefault(why, set()).add(MEASURE_NAMES.get(name, name).capitalize())
    stored.undefined = "\n".join(f"{', '.join(sorted(names))}: {why}" for why, names in reasons.items())
    stored.joints = joint_lines(comparison.metrics)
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

        meshes = properties.require_meshes(self, context)
        if not meshes:
            return {'CANCELLED'}
        # Update (a copy or label active, or one mesh of a character compared together) keeps the
        # meshes compared with it together
        for compared in [c.source for m in meshes for c in compare.find_comparisons(m)]:
            if compared not in meshes:
                meshes.append(compared)
        mesh_object = meshes[0]
        prefs = get_preferences(context)
        heat_range = prefs.heatmap_max if prefs.heatmap_range == 'FIXED' else None
        settings = mesh_object.dqskin.comparison
        methods = [m.lower() for m in (self.methods or settings.methods)]
        reference = (settings.reference if self.reference == 'DEFAULT' else self.reference).lower()
        if len(methods) < 2:
            self.report({'ERROR'}, f"{mesh_object.name}: choose two or three methods to compare")
            return {'CANCELLED'}
        if reference not in methods and self.reference != 'DEFAULT':  # asked for by name: not silently another
            label = compare.SHORT_LABELS
            shown = ", ".join(label[m] for m in compare.METHODS if m in methods)
            self.report({'ERROR'}, f"{mesh_object.name}: the reference {label[reference]} is not among the methods "
                                   f"compared ({shown}); add it or choose one of them")
            return {'CANCELLED'}
        if reference not in methods:  # the panel's reference, from an earlier choice of methods
            reference = "dqs" if "dqs" in methods else methods[0]
        try:
            # Labels face the 3D view the user compares in, copies side by side across it.
            region_data = getattr(context, "region_data", None)
            view_rotation = getattr(region_data, "view_rotation", None)
            comparisons = compare.create_comparisons(meshes, heat_range=heat_range,
                                                     view_rotation=view_rotation, methods=methods,
                                                     reference=reference)
            for meshed, comparison in zip(meshes, comparisons):
                store_metrics(meshed, comparison, context.scene.frame_current)
        except ValueError as exc:  # SkinningError and the metrics' ValueError name the problem
            for meshed in meshes:
                compare.remove_comparison(meshed)
                clear_metrics(meshed)
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        for comparison in comparisons:
            self.report({'INFO'}, report_line(comparison, context.scene.frame_current))
        return {'FINISHED'}


def report_line(comparison, frame):
    """One line of a mesh's numbers: ``body: frame 19: volume LBS 0.830, ...; min radius ...; bulge ...``,
    then each undefined measure and why."""
    from ..blender import compare

    shown = [m for m in compare.METHODS if m in comparison.metrics]
    short = compare.SHORT_LABELS
    measured = comparison.metrics

    def column(field):
        return ", ".join(f"{short[m]} {_fmt(_number(getattr(measured[m], field)))}" for m in shown)

    capped = " (capped)" if any(not measured[m].volume_closed for m in shown) else ""
    line = (f"{comparison.source.name}: frame {frame}: volume{capped} {column('volume_ratio')}; "
            f"min radius {column('min_joint_radius')}; bulge {column('bulge')}")
    names = MEASURE_NAMES
    why = {}    # (reason, measured at all, methods) -> the measures it concerns, in the line's order
    for field in names:
        where = tuple(m for m in shown if field in measured[m].undefined)
        for reason in dict.fromkeys(measured[m].undefined[field] for m in where):
            methods = tuple(m for m in where if measured[m].undefined[field] == reason)
            some = any(getattr(measured[m], field) is not None for m in methods)
            why.setdefault((reason, some, methods), []).append(names[field])
    for (reason, some, methods), fields in why.items():
        everywhere = "" if len(methods) == len(shown) else f" ({', '.join(short[m] for m in methods)})"
        verb = "measured over the other joints" if some else "undefined"
        line += f"; {' and '.join(fields)} {verb}{everywhere}: {reason}"
    return line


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

        meshes = properties.require_meshes(self, context)
        if not meshes:
            return {'CANCELLED'}
        compared = [m for m in meshes if compare.find_comparison(m) is not None or m.dqskin.comparison.active]
        if not compared:
            names = ", ".join(m.name for m in meshes)
            self.report({'ERROR'}, f"{names}: {'has' if len(meshes) == 1 else 'have'} no comparison to remove; "
                                   "run Compare first")
            return {'CANCELLED'}
        active = context.view_layer.objects.active
        active_name = active.name_full if active is not None else None
        removed = []
        for mesh_object in compared:
            # the meshes compared together with it go too (their copies and shared labels)
            for source in compare.remove_comparison(mesh_object) + [mesh_object]:
                if source not in removed:
                    clear_metrics(source)
                    removed.append(source)
        if active_name is not None and active_name not in bpy.data.objects:
            context.view_layer.objects.active = meshes[0]  # a removed copy was active
        for source in removed:
            self.report({'INFO'}, f"{source.name}: comparison removed")
        return {'FINISHED'}


classes = (
    DQSKIN_OT_compare,
    DQSKIN_OT_compare_clear,
)
