# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.compare / dqskin.compare_clear on the candy-wrapper rig: LBS pinches, DQS keeps the radius."""
import math

import pytest

from test_ui_support import activate, addon, candy_wrapper  # noqa: F401  (fixture)


def _names(bpy):
    return sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes), \
        sorted(c.name for c in bpy.data.curves)


def test_compare_shows_candy_wrapper_numbers_and_clear_removes_all(addon):
    bpy = addon
    rig = candy_wrapper(bpy)
    mesh = rig["mesh"]
    activate(bpy, mesh)
    before = _names(bpy)
    bpy.context.scene.frame_set(37)  # 180 degrees of twist
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    c = mesh.dqskin.comparison
    assert c.active and c.frame == 37
    assert c.lbs_object.name == mesh.name + "_LBS" and c.dqs_object.name == mesh.name + "_DQS"
    assert c.rest_min_radius == pytest.approx(0.5, abs=1e-3)
    assert c.dqs_min_radius == pytest.approx(0.5, abs=1e-3)         # DQS keeps the radius
    assert c.lbs_min_radius < 0.01                                   # LBS collapses the joint
    assert c.dqs_volume_ratio == pytest.approx(1.0, abs=0.02)
    assert c.lbs_volume_ratio < 0.9
    assert c.max_difference == pytest.approx(0.5, abs=0.01)
    assert (c.heat_min, c.heat_max) == (0.0, pytest.approx(c.max_difference))
    assert c.heat_attribute in c.lbs_object.data.color_attributes
    assert c.lbs_max_displacement > 0.5 and c.dqs_max_displacement > 0.5
    labels = [o for o in bpy.data.objects if o.type == 'FONT']
    assert sorted(o.data.body.splitlines()[0] for o in labels) == [
        "Centers of rot. (CoR)", "Dual quaternion (DQS)", "Linear (LBS)"]
    # CoR keeps the candy wrapper's middle ring within 1% of rest at 180 degrees, as DQS does
    assert c.shown == "lbs,dqs,cor" and c.shown_reference == "dqs" and c.cor_object.name == mesh.name + "_COR"
    assert c.cor_min_radius == pytest.approx(0.5, rel=0.01)
    assert c.cor_volume_ratio == pytest.approx(1.0, abs=0.02)
    assert c.lbs_difference == pytest.approx(c.max_difference) and c.dqs_difference == 0.0
    assert not c.heat_same and not c.volume_capped

    # 90 degrees: LBS ring radius 0.5 cos 45 = 0.3536 (formulas.md)
    bpy.context.scene.frame_set(19)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    assert c.lbs_min_radius == pytest.approx(0.3536, abs=2e-3)
    assert c.dqs_min_radius == pytest.approx(0.5, abs=1e-3)
    assert len([o for o in bpy.data.objects if o.type == 'FONT']) == 3   # replaced, not added

    # two of them, against LBS: the panel's toggles and reference
    c.methods = {'LBS', 'COR'}
    c.reference = 'LBS'
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    assert c.shown == "lbs,cor" and c.shown_reference == "lbs" and c.dqs_object is None
    assert math.isnan(c.dqs_volume_ratio) and c.cor_difference == pytest.approx(c.max_difference)
    assert len([o for o in bpy.data.objects if o.type == 'FONT']) == 2
    c.methods = {'COR'}
    with pytest.raises(RuntimeError, match="choose two or three methods"):
        bpy.ops.dqskin.compare()
    c.methods = {'LBS', 'DQS', 'COR'}

    # frame 1: LBS, DQS and CoR agree to float noise: the legend says "same", not a stretched scale
    bpy.context.scene.frame_set(1)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    assert c.heat_same and c.heat_max == 0.0 and 0.0 < c.heat_tolerance < 1e-4

    assert bpy.ops.dqskin.compare_clear() == {'FINISHED'}
    assert _names(bpy) == before
    assert not c.active
    assert bpy.context.view_layer.objects.active == mesh


def test_compare_clear_without_comparison_is_reported(addon):
    bpy = addon
    activate(bpy, candy_wrapper(bpy)["mesh"])
    with pytest.raises(RuntimeError, match="candy_wrapper_mesh: has no comparison to remove; run Compare first"):
        bpy.ops.dqskin.compare_clear()


def test_compare_errors_are_reported(addon):
    bpy = addon
    with pytest.raises(RuntimeError, match="No active object: select a mesh"):
        bpy.ops.dqskin.compare()
    bpy.ops.object.camera_add()
    with pytest.raises(RuntimeError, match="Camera: is a camera object, not a mesh"):
        bpy.ops.dqskin.compare()
    bpy.ops.mesh.primitive_cube_add()
    before = _names(bpy)
    with pytest.raises(RuntimeError, match="Cube: no armature"):
        bpy.ops.dqskin.compare()
    assert _names(bpy) == before


def test_a_reference_asked_for_must_be_among_the_methods(addon):
    """An explicit reference outside the methods compared is refused (it used to be replaced by DQS in
    silence); the panel's stored reference still falls back when the methods change."""
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    before = _names(bpy)
    with pytest.raises(RuntimeError, match=r"candy_wrapper_mesh: the reference CoR is not among the methods "
                                           r"compared \(LBS, DQS\); add it or choose one of them"):
        bpy.ops.dqskin.compare(methods={'LBS', 'DQS'}, reference='COR')
    assert _names(bpy) == before
    mesh.dqskin.comparison.reference = 'COR'
    assert bpy.ops.dqskin.compare(methods={'LBS', 'DQS'}) == {'FINISHED'}


def test_compare_from_a_copy_acts_on_its_source(addon):
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    bpy.ops.dqskin.compare()
    activate(bpy, mesh.dqskin.comparison.dqs_object)
    assert bpy.ops.dqskin.compare_clear() == {'FINISHED'}
    assert mesh.name + "_DQS" not in bpy.data.objects
    assert not math.isnan(mesh.dqskin.comparison.lbs_volume_ratio)


def test_the_tools_act_on_the_mesh_when_a_copy_label_or_preview_is_active(addon):
    bpy = addon
    from dqskin.ui.properties import skinned_mesh

    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    mesh.dqskin.preview_copy = True        # the copy is what this test checks
    mesh.dqskin.preview = True
    c = mesh.dqskin.comparison
    labels = [o for o in bpy.data.objects if o.type == 'FONT']
    for obj in [c.lbs_object, c.dqs_object, mesh.dqskin.preview_object] + labels:
        activate(bpy, obj)
        assert skinned_mesh(bpy.context) == mesh, obj.name


def test_compare_with_a_zero_scale_bone_finishes_and_the_radius_is_undefined(addon):
    """Issue 10 §2's example through the operator: it used to end in "child_direction must be a finite
    non-zero vector"; now it finishes, the volume measured, the radius shown '-' (NaN) and the labels say why."""
    bpy = addon
    rig = candy_wrapper(bpy)
    mesh = rig["mesh"]
    rig["armature"].pose.bones["lower"].scale = (0.0, 0.0, 0.0)
    activate(bpy, mesh)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    c = mesh.dqskin.comparison
    assert c.active and 0.3 < c.lbs_volume_ratio < 0.6
    assert math.isnan(c.lbs_min_radius) and math.isnan(c.dqs_bulge)
    labels = [o for o in bpy.data.objects if o.type == 'FONT']
    assert len(labels) == 3 and all("min radius undefined" in o.data.body for o in labels)
    # The Metrics panel says why its '-' cells are empty, one line a reason.
    assert "Bulge, Min radius: " in c.undefined and "scaled to zero" in c.undefined, c.undefined
    from test_ui_support import panel_labels

    from dqskin.ui.panels import VIEW3D_PT_dqskin_metrics

    drawn = " ".join(panel_labels(VIEW3D_PT_dqskin_metrics, bpy.context))  # (long lines drawn in parts)
    assert "Bulge, Min radius: " in drawn and "scaled to zero" in drawn, drawn


def test_compare_with_a_vertex_at_inf_names_the_vertex_and_leaves_nothing(addon):
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    mesh.data.vertices[3].co = (0.0, 0.0, float("inf"))
    activate(bpy, mesh)
    before = _names(bpy)
    with pytest.raises(RuntimeError, match=r"candy_wrapper_mesh: vertex 3 is at \(0, 0, 3\.40282e\+38\)"):
        bpy.ops.dqskin.compare()
    assert _names(bpy) == before and not mesh.dqskin.comparison.active


def test_the_panels_text_fits_the_sidebar_at_its_default_width(addon):
    """What Blender 3.4's sidebar cut at its default width under Xvfb ("Not in the st…ture modifier",
    "Centers 2026-12-1…", "Weight St…", "35.4…"): every note is drawn in lines of at most
    ``LINE_WIDTH`` characters and every cell of the metrics table in at most 6 (names of the user's
    objects excepted), with CoR bound, compared and in the stack's panel."""
    from test_ui_support import panel_labels

    from dqskin.ui import panels

    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    mesh.dqskin.method = 'COR'
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    bpy.context.scene.frame_set(28)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    names = {o.name for o in bpy.data.objects}
    drawn, buttons = {}, {}
    for panel in (panels.VIEW3D_PT_dqskin_bind, panels.VIEW3D_PT_dqskin_method, panels.VIEW3D_PT_dqskin_preview,
                  panels.VIEW3D_PT_dqskin_stack, panels.VIEW3D_PT_dqskin_compare):
        pressed = buttons[panel.__name__] = []
        drawn[panel.__name__] = [t for t in panel_labels(panel, bpy.context, pressed) if t not in names]
    assert panels.LINE_WIDTH <= 24  # what fit beside an icon in Blender 3.4's screenshot
    too_long = {p: [t for t in texts if len(t) > 24] for p, texts in drawn.items()}
    assert not any(too_long.values()), too_long
    # A property's name sits in the left part of a split row ("Weight St..." was cut there), a button's
    # text beside Remove or alone ("Apply to ..." was cut beside Remove).
    assert ("prop", "Step") in buttons["VIEW3D_PT_dqskin_method"]
    assert ("operator", "Apply") in buttons["VIEW3D_PT_dqskin_stack"]
    too_long = {p: [(call, t) for call, t in given if len(t) > (16 if call == "operator" else 12)]
                for p, given in buttons.items()}
    assert not any(too_long.values()), too_long
    cells = panel_labels(panels.VIEW3D_PT_dqskin_metrics, bpy.context)
    end = next(i for i, text in enumerate(cells) if text.startswith("Rest radius"))
    table = cells[cells.index("Volume"):end]  # the rows' names and cells
    assert len(table) == 5 * 4 and all(len(t) <= 6 for t in table), table


def test_the_metrics_panel_names_the_joints_of_a_character(addon):
    """On a character with many joints the table's radius and bulge say nothing without their joints: the
    panel names the most collapsed joint (with its method and ratio) and the joint of the largest bulge; the
    radius is that joint's, not the thinnest joint's (a finger's, the same for every method)."""
    bpy = addon
    from test_ui_support import panel_labels

    from dqskin.blender import compare, measuring, preview, sample_rigs
    from dqskin.ui.panels import VIEW3D_PT_dqskin_metrics

    rig = sample_rigs.build("rigged_figure")
    mesh = rig["mesh"]
    bpy.context.scene.frame_set(0)
    activate(bpy, mesh)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    c = compare.update_comparison(mesh)  # (what the operator measured, again, with every field)
    static = measuring.rest_data(mesh, preview.preview_skinner(c.objects["lbs"]).bind)
    rest = {j.child: j.rest_radius for j in static.joints}
    for m in c.metrics.values():  # the radius, its ratio and its joint are one joint's
        assert m.min_joint_radius == pytest.approx(m.min_joint_radius_ratio * rest[m.min_joint], rel=1e-9)
    assert len({m.min_joint for m in c.metrics.values()}) >= 1 and len(rest) > 5
    drawn = " ".join(panel_labels(VIEW3D_PT_dqskin_metrics, bpy.context))
    worst = min(c.metrics, key=lambda k: c.metrics[k].min_joint_radius_ratio)
    bulgiest = max(c.metrics, key=lambda k: c.metrics[k].bulge)
    assert f"Radius: {c.metrics[worst].min_joint}," in drawn, drawn
    assert c.rest_min_joint_radius == pytest.approx(rest[c.metrics[worst].min_joint])  # "Rest radius": its
    assert f"Bulge: {c.metrics[bulgiest].bulge_joint}," in drawn, drawn
