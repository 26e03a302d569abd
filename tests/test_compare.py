# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.blender.compare: side-by-side LBS/DQS copies, labels, heat map, metrics; clean removal."""
import math

import numpy as np
import pytest
from blender_compat import GLTF_IMPORT

from dqskin.core.heatmap import heat_colours


def snapshot(bpy):
    """Everything a comparison could add or change, by name, plus the source mesh's data."""
    ids = {kind: sorted(x.name for x in getattr(bpy.data, kind))
           for kind in ("objects", "meshes", "curves", "materials", "fonts", "collections")}
    return ids


def source_state(mesh_object):
    co = np.empty(len(mesh_object.data.vertices) * 3, dtype=np.float32)
    mesh_object.data.vertices.foreach_get("co", co)
    return co, sorted(a.name for a in mesh_object.data.attributes), mesh_object.data.color_attributes.active_color_name


@pytest.fixture
def candy(bpy):
    from dqskin.blender import sample_rigs

    return sample_rigs.build("candy_wrapper")


def test_create_makes_two_labelled_copies_side_by_side(bpy, candy):
    from dqskin.blender import compare

    mesh = candy["mesh"]
    before = set(bpy.data.objects)
    c = compare.create_comparison(mesh, methods=("lbs", "dqs"))
    made = set(bpy.data.objects) - before
    assert made == {c.objects["lbs"], c.objects["dqs"], c.labels["lbs"], c.labels["dqs"]}
    lbs, dqs = c.objects["lbs"], c.objects["dqs"]
    assert lbs.data != mesh.data and dqs.data != mesh.data
    assert not lbs.modifiers and not dqs.modifiers
    assert c.labels["lbs"].data.body.startswith("Linear (LBS)")
    assert c.labels["dqs"].data.body.startswith("Dual quaternion (DQS)")
    step = np.array(dqs.matrix_world.translation) - np.array(lbs.matrix_world.translation)
    first = np.array(lbs.matrix_world.translation) - np.array(mesh.matrix_world.translation)
    assert np.allclose(step, first) and step[0] > mesh.dimensions.x          # no overlap along x
    for obj in (lbs, dqs):
        assert obj.data.color_attributes.active_color_name == compare.HEAT_ATTRIBUTE
        assert tuple(obj["dqskin_heat_range"]) == c.heat_range
    assert c.metrics["lbs"].volume_ratio == pytest.approx(1.0)         # frame 1: rest
    assert c.max_displacement < 1e-6
    # float noise (LBS and DQS agree to ~1e-7 here) is "the same": no scale stretched over it
    assert c.heat_range == (0.0, 0.0) and 0.0 < c.max_displacement < c.tolerance
    heat = np.empty(len(lbs.data.vertices) * 4, dtype=np.float32)
    lbs.data.color_attributes[compare.HEAT_ATTRIBUTE].data.foreach_get("color", heat)
    assert np.allclose(heat.reshape(-1, 4), heat_colours([0.0], 1.0), atol=1e-6)   # all blue


@pytest.mark.parametrize("frame, degrees", [(19, 90.0), (37, 180.0)])
def test_update_measures_the_current_frame(bpy, candy, frame, degrees):
    from dqskin.blender import compare

    mesh = candy["mesh"]
    compare.create_comparison(mesh, methods="lbs,dqs")
    bpy.context.scene.frame_set(frame)
    c = compare.update_comparison(mesh)
    half = math.radians(degrees) / 2
    assert c.metrics["lbs"].min_joint_radius == pytest.approx(0.5 * math.cos(half), abs=1e-5)
    assert c.metrics["dqs"].min_joint_radius == pytest.approx(0.5, abs=1e-5)
    # the joint ring: LBS's 0.5 (v + R v) lies on DQS's half-turned v, shorter by r (1 - cos(angle / 2))
    assert c.max_displacement == pytest.approx(0.5 * (1.0 - math.cos(half)), abs=1e-5)
    assert c.metrics["lbs"].volume_ratio < 0.84 and c.metrics["dqs"].volume_ratio > 0.99
    assert c.heat_range == (0.0, pytest.approx(c.max_displacement))
    lbs = c.objects["lbs"]
    stored = lbs["dqskin_metrics"]
    assert stored["min_joint_radius"] == pytest.approx(c.metrics["lbs"].min_joint_radius)
    assert stored["max_displacement"] == pytest.approx(c.max_displacement)
    # Displacement from rest and the rest radius come from compare, not the UI.
    from dqskin.core import metrics
    from dqskin.blender.skinning import skin

    for method in ("lbs", "dqs"):
        moved = metrics.displacement(skin(mesh, method), c.rest).max()
        assert c.metrics[method].max_displacement_from_rest == pytest.approx(moved, abs=1e-6)
        assert moved > 0.5
    assert c.rest_min_joint_radius == pytest.approx(0.5, abs=1e-3)
    assert stored["rest_min_joint_radius"] == pytest.approx(c.rest_min_joint_radius)
    assert compare.source_of(lbs) == mesh and compare.source_of(c.labels["dqs"]) == mesh
    assert compare.source_of(mesh) is None
    heat = np.empty(len(lbs.data.vertices) * 4, dtype=np.float32)
    lbs.data.color_attributes[compare.HEAT_ATTRIBUTE].data.foreach_get("color", heat)
    heat = heat.reshape(-1, 4)
    ring = candy["cylinder"].ring(10)
    ends = np.concatenate([candy["cylinder"].ring(0), candy["cylinder"].ring(-1)])
    assert np.allclose(heat[ring], heat_colours([1.0], 1.0), atol=1e-4)    # joint ring: red, the top
    assert np.allclose(heat[ends], heat_colours([0.0], 1.0), atol=1e-4)    # rigid ends: blue
    # the copies show dqskin's result: LBS copy's joint ring pinched, DQS copy's round
    co = np.empty(len(lbs.data.vertices) * 3, dtype=np.float32)
    lbs.data.vertices.foreach_get("co", co)
    assert np.linalg.norm(co.reshape(-1, 3)[ring, 1:], axis=1).min() == pytest.approx(0.5 * math.cos(half), abs=1e-5)
    assert f"min radius {0.5 * math.cos(half):.3f}" in c.labels["lbs"].data.body


def test_fixed_heat_range_and_find(bpy, candy):
    from dqskin.blender import compare

    mesh = candy["mesh"]
    compare.create_comparison(mesh, heat_range=1.0)
    bpy.context.scene.frame_set(19)
    found = compare.find_comparison(mesh)
    assert found is not None and set(found.objects) == {"lbs", "dqs", "cor"} and found.reference == "dqs"
    c = compare.update_comparison(found)
    assert c.heat_range == (0.0, 1.0)


def test_remove_leaves_the_scene_as_before(bpy, candy):
    from dqskin.blender import compare, preview

    mesh = candy["mesh"]
    own_preview = preview.create_preview(mesh, "dqs", name="users_own_preview")   # not ours to remove
    before, state = snapshot(bpy), source_state(mesh)
    compare.create_comparison(mesh)
    compare.create_comparison(mesh)                                     # replaces, never stacks
    assert len(bpy.data.objects) == len(before["objects"]) + 6              # three copies, three labels
    bpy.context.scene.frame_set(28)
    compare.update_comparison(mesh)
    compare.remove_comparison(mesh)
    bpy.context.scene.frame_set(1)
    assert snapshot(bpy) == before
    co, attributes, active = source_state(mesh)
    # CoR keeps its rest centres with the .blend (dqskin.blender.cor): that one attribute is the only
    # addition to the user's mesh, by design; nothing else of it changed.
    assert "dqskin_cor_center" in attributes
    attributes = [name for name in attributes if name != "dqskin_cor_center"]
    assert np.array_equal(co, state[0]) and attributes == state[1] and active == state[2]
    assert own_preview.name in bpy.data.objects
    compare.remove_comparison(mesh)                                     # nothing left: no-op
    assert snapshot(bpy) == before


def test_a_deleted_copy_is_reported_and_the_rest_removed(bpy, candy):
    from dqskin.blender import compare

    mesh = candy["mesh"]
    before = snapshot(bpy)
    c = compare.create_comparison(mesh)
    copy_mesh = c.objects["dqs"].data
    bpy.data.objects.remove(c.objects["dqs"])                        # the user deletes one copy
    bpy.data.meshes.remove(copy_mesh)
    with pytest.raises(ValueError, match="candy_wrapper_mesh: .*Dual quaternion \\(DQS\\) copy is gone"):
        compare.update_comparison(mesh)
    compare.remove_comparison(mesh)
    assert snapshot(bpy) == before


def test_unskinned_mesh_is_refused_and_leaves_nothing(bpy):
    from dqskin.blender import compare

    mesh = bpy.data.objects.new("plain", bpy.data.meshes.new("plain"))
    bpy.context.scene.collection.objects.link(mesh)
    before = snapshot(bpy)
    with pytest.raises(ValueError, match="plain"):
        compare.create_comparison(mesh)
    assert snapshot(bpy) == before


@GLTF_IMPORT
def test_rigged_figure_comparison_has_joints(bpy):
    from dqskin.blender import compare, sample_rigs

    rig = sample_rigs.build("rigged_figure")
    bpy.context.scene.frame_set(10)
    c = compare.create_comparison(rig["mesh"])
    for method in ("lbs", "dqs"):
        m = c.metrics[method]
        assert 0.9 < m.volume_ratio < 1.05
        assert 0.5 < m.min_joint_radius_ratio < 1.0
    assert 0.0 < c.max_displacement < 0.05
    compare.remove_comparison(rig["mesh"])
    assert not any(o.get("dqskin_compare_role") for o in bpy.data.objects)


def test_heat_colours_run_blue_to_red():
    colours = heat_colours([0.0, 0.5, 1.0, 2.0], 1.0)
    assert colours.shape == (4, 4) and colours.dtype == np.float32
    assert colours[0, 2] > colours[0, 0] and colours[2, 0] > colours[2, 2]     # blue, then red
    assert np.allclose(colours[2], colours[3])                                 # clamped at the top
    assert np.allclose(heat_colours([0.3], 0.0), colours[0])           # no range: all blue


def test_update_reuses_the_rest_data_until_the_bind_changes(bpy, candy, monkeypatch):
    """Joints, triangles and the rest volume are computed once per bind, not every frame; a
    weight edit (a new bind signature) recomputes them."""
    from dqskin.blender import bind, compare, measuring

    mesh = candy["mesh"]
    binds = []
    original = bind.read_bind
    monkeypatch.setattr(bind, "read_bind", lambda *a, **k: binds.append(1) or original(*a, **k))
    c = compare.create_comparison(mesh)
    assert len(binds) == 1  # one read for every copy (CoR's too) and the joints
    joints = []
    original_joints = measuring.joint_sets
    monkeypatch.setattr(measuring, "joint_sets", lambda *a, **k: joints.append(1) or original_joints(*a, **k))
    for frame in (10, 19, 28):
        bpy.context.scene.frame_set(frame)
        c = compare.update_comparison(c)
    assert joints == [] and len(binds) == 1
    group = mesh.vertex_groups[0]
    group.add(list(range(len(mesh.data.vertices))), 1.0, "ADD")  # every vertex: weights changed
    c = compare.update_comparison(c)
    assert len(joints) == 1


def test_rest_is_the_shape_key_mix(bpy, candy):
    """With shape keys the Armature modifier deforms the key mix: the comparison measures
    against that rest, so at the rest pose both volume ratios are 1."""
    from dqskin.blender import compare, skinning

    mesh = candy["mesh"]
    mesh.shape_key_add(name="Basis")
    fat = mesh.shape_key_add(name="Fat")
    co = skinning.read_positions(mesh.data)
    scaled = co * np.array([1.3, 1.0, 1.3], dtype=np.float32)
    fat.data.foreach_set("co", scaled.ravel())
    fat.value = 1.0
    bpy.context.scene.frame_set(1)
    c = compare.create_comparison(mesh)
    np.testing.assert_allclose(c.rest, scaled, atol=1e-6)
    for method in ("lbs", "dqs"):
        assert c.metrics[method].volume_ratio == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("view", ["front", "from +X above"])
def test_labels_face_the_view_and_stay_apart(bpy, candy, view):
    """Labels face the viewer (the front view by default, else the 3D view the comparison was
    made in), the copies stand side by side across that view, each label under its copy,
    large enough to read (text height a tenth of the copy's width or more) and not overlapping."""
    from mathutils import Euler, Vector

    from dqskin.blender import compare

    mesh = candy["mesh"]
    rotation = None if view == "front" else Euler((math.radians(60), 0.0, math.radians(100))).to_quaternion()
    c = compare.create_comparison(mesh, view_rotation=rotation)
    bpy.context.view_layer.update()
    axes = np.array(rotation.to_matrix()) if rotation is not None else np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    right, up = axes[:, 0], axes[:, 1]
    boxes = {}
    for method in ("lbs", "dqs"):
        label, copy = c.labels[method], c.objects[method]
        np.testing.assert_allclose(np.array(label.matrix_world.to_3x3()), axes, atol=1e-6)
        corners = np.array([(label.matrix_world @ Vector(x))[:] for x in label.bound_box])
        copy_corners = np.array([(copy.matrix_world @ Vector(x))[:] for x in copy.bound_box])
        assert label.data.size >= 0.1 * np.ptp(copy_corners @ right)   # a tenth of the copy's width
        assert (corners @ up).max() < (copy_corners @ up).min()          # under its copy
        # centred (glyph boxes are not symmetric)
        assert abs((corners @ right).mean() - (copy_corners @ right).mean()) < 0.02 * max(mesh.dimensions)
        boxes[method] = corners @ right
    assert boxes["lbs"].max() < boxes["dqs"].min()                       # side by side, apart
    step = np.array(c.objects["dqs"].matrix_world.translation - c.objects["lbs"].matrix_world.translation)
    np.testing.assert_allclose(step / np.linalg.norm(step), right, atol=1e-6)


def test_comparison_and_metrics_are_dataclasses_rebuilt_by_find(bpy, candy):
    """create/update return a Comparison, measure returns Metrics; find_comparison rebuilds the
    same numbers from the copies (None where the stored value was NaN); the rest-data cache is
    emptied by the bridge's one clear_caches()."""
    from dataclasses import fields

    from dqskin.blender import caches, compare, measuring

    mesh = candy["mesh"]
    bpy.context.scene.frame_set(19)
    c = compare.create_comparison(mesh)
    assert isinstance(c, compare.Comparison) and isinstance(c.metrics["lbs"], measuring.Metrics)
    found = compare.find_comparison(mesh)
    for method in ("lbs", "dqs"):
        for f in fields(measuring.Metrics):
            ours, rebuilt = getattr(c.metrics[method], f.name), getattr(found.metrics[method], f.name)
            if f.name in ("min_joint", "bulge_joint"):
                assert rebuilt is None and ours is not None        # not stored on the copies
            else:
                assert rebuilt == pytest.approx(ours), f.name
    assert found.max_displacement == pytest.approx(c.max_displacement)
    assert found.rest_min_joint_radius == pytest.approx(c.rest_min_joint_radius)
    assert found.positions is None and found.rest is None
    alone = measuring.measure(mesh, c.positions["dqs"])
    assert alone.volume_ratio == pytest.approx(c.metrics["dqs"].volume_ratio)
    assert alone["volume_ratio"] == alone.volume_ratio                 # the old dict access still reads
    assert alone.max_displacement_from_rest is None                    # only update_comparison sets it
    assert measuring._REST_DATA
    caches.clear_caches()
    assert not measuring._REST_DATA


def test_heat_colours_never_carry_nan():
    colours = heat_colours([np.nan, 0.0, np.inf], 1.0)
    assert np.isfinite(colours).all()
    assert np.allclose(colours[0], colours[1]) and np.allclose(colours[2], heat_colours([1.0], 1.0)[0])


# --- three methods, the reference, CoR, the bulge, open meshes ------------------------------------------

@pytest.fixture
def elbow(bpy):
    from dqskin.blender import sample_rigs

    return sample_rigs.build("elbow")


def test_three_methods_side_by_side_with_cor_and_the_bulge_orders_them(bpy, elbow):
    """LBS, DQS and CoR copies in that order; at 120 degrees (frame 25) DQS bulges, CoR less, LBS collapses.
    The CoR copy holds skin_positions(mesh, "cor") (the bridge's CoR once it has it, the stand-in before)."""
    from dqskin.blender import compare

    mesh = elbow["mesh"]
    bpy.context.scene.frame_set(25)
    c = compare.create_comparison(mesh)
    assert list(c.objects) == ["lbs", "dqs", "cor"] and c.reference == "dqs"
    xs = [c.objects[m].matrix_world.translation.x for m in ("lbs", "dqs", "cor")]
    assert xs == sorted(xs)
    assert c.labels["cor"].data.body.startswith("Centers of rot. (CoR)")
    m = c.metrics
    assert m["dqs"].bulge > 0.1 and 0.0 <= m["cor"].bulge < 0.6 * m["dqs"].bulge
    assert m["lbs"].shrink < -0.4 and m["cor"].shrink > -0.05 and m["dqs"].shrink > -0.05
    assert m["cor"].bulge_joint == "lower"
    assert "bulge +" in c.labels["dqs"].data.body
    np.testing.assert_allclose(c.positions["cor"], compare.skin_positions(mesh, "cor"), atol=1e-6)
    co = np.empty(len(mesh.data.vertices) * 3, dtype=np.float32)
    c.objects["cor"].data.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(-1, 3), c.positions["cor"])
    assert np.isfinite(c.positions["cor"]).all()
    # each copy's heat is its distance from DQS; the DQS copy shows the largest of the others'
    assert c.differences["dqs"] == 0.0 and c.differences["lbs"] > c.differences["cor"] > 0.0
    assert c.max_displacement == pytest.approx(c.differences["lbs"])


def test_the_reference_is_chosen_and_any_two_can_be_compared(bpy, elbow):
    from dqskin.blender import compare
    from dqskin.core import metrics

    mesh = elbow["mesh"]
    bpy.context.scene.frame_set(19)
    c = compare.create_comparison(mesh, methods=("dqs", "cor"), reference="cor")
    assert set(c.objects) == {"dqs", "cor"} and c.reference == "cor"
    gap = metrics.displacement(c.positions["dqs"], c.positions["cor"]).max()
    assert c.differences["dqs"] == pytest.approx(gap) and c.heat_range == (0.0, pytest.approx(gap))
    for bad, reference in ((("lbs",), None), (("lbs", "xyz"), None), (("lbs", "dqs"), "cor"), ("lbs,dqs,lbs", None)):
        with pytest.raises(ValueError, match="compare needs|reference"):
            compare.create_comparison(mesh, methods=bad, reference=reference)
    with pytest.raises(ValueError, match="got lbs, xyz"):  # the message names what was given
        compare.create_comparison(mesh, methods="lbs,xyz")
    assert set(compare.find_comparison(mesh).objects) == {"dqs", "cor"}     # a refusal changes nothing


def test_labels_fit_the_sidebar():
    from dqskin.blender import compare

    assert set(compare.SHORT_LABELS) == set(compare.METHODS) == set(compare.NAMES)
    assert max(len(t) for t in compare.SHORT_LABELS.values()) <= 3


def test_an_open_mesh_has_its_volume_capped_and_says_so(bpy, candy):
    """Remove the candy wrapper's end caps (a sleeve): the volume is the capped one, 1 at rest, and marked."""
    import bmesh

    from dqskin.blender import compare

    mesh = candy["mesh"]
    bm = bmesh.new()
    bm.from_mesh(mesh.data)
    caps = [f for f in bm.faces if len(f.verts) > 4 or all(abs(v.co.x - f.verts[0].co.x) < 1e-6 for v in f.verts)]
    assert caps
    bmesh.ops.delete(bm, geom=caps, context="FACES_ONLY")
    bm.to_mesh(mesh.data)
    bm.free()
    bpy.context.scene.frame_set(1)
    c = compare.create_comparison(mesh, methods="lbs,dqs")
    for method in ("lbs", "dqs"):
        assert c.metrics[method].volume_closed is False
        assert c.metrics[method].volume_ratio == pytest.approx(1.0, abs=1e-5)
        assert "(capped)" in c.labels[method].data.body
    bpy.context.scene.frame_set(37)
    c = compare.update_comparison(c)
    assert c.metrics["lbs"].volume_ratio < 0.9 and c.metrics["dqs"].volume_ratio > 0.98


def test_blender_automatic_weights_get_a_joint_ring_and_a_bulge(bpy, elbow):
    """Blender's own automatic weights (Parent > With Automatic Weights) on the elbow with its rings moved
    off the joint: no vertex is between 40/60 and 60/40 (the old rule found no joint: radius "-"); the
    ring is found from the weights, and the radius and bulge are measured."""
    from dqskin.blender import compare, measuring
    from dqskin.core import metrics

    mesh, arm = elbow["mesh"], elbow["armature"]
    for group in list(mesh.vertex_groups):
        mesh.vertex_groups.remove(group)
    mesh.modifiers.clear()
    co = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    inside = (co[:, 0] > 0.01) & (co[:, 0] < 1.99)
    co[inside, 0] = np.interp(co[inside, 0], [0.0, 1.0, 2.0], [0.0, 1.05, 2.0])     # no ring at the joint
    mesh.data.vertices.foreach_set("co", co.ravel())
    mesh.data.update()
    bpy.ops.object.select_all(action="DESELECT")
    mesh.select_set(True)
    arm.select_set(True)
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.object.parent_set(type="ARMATURE_AUTO") == {'FINISHED'}
    from dqskin.blender.bind import read_bind

    b = read_bind(mesh)
    dense = np.zeros((b.vertex_count, len(b.bone_names)))
    np.add.at(dense, (np.repeat(np.arange(b.vertex_count), b.indices.shape[1]), b.indices.ravel()), b.weights.ravel())
    assert metrics.joint_vertices(dense, [-1, 0], least_balance=2.0) == {}          # none 40/60: the old rule
    joints = measuring.joint_sets(mesh)
    assert len(joints) == 1 and len(joints[0].vertices) >= 32
    bpy.context.scene.frame_set(19)                                                   # 90 degrees
    c = compare.create_comparison(mesh)
    assert c.metrics["lbs"].min_joint_radius < 0.8 * c.metrics["dqs"].min_joint_radius
    assert c.metrics["dqs"].bulge > c.metrics["cor"].bulge > 0.0


# --- issue 10 §2: what cannot be measured is "undefined" (with why); non-finite input is refused -------

@pytest.mark.parametrize("scale", [(0.0, 0.0, 0.0), (1.0, 0.0, 1.0)], ids=["zero scale", "zero along the bone"])
def test_a_bone_scaled_to_zero_leaves_its_joint_undefined_and_measures_the_rest(bpy, candy, scale):
    """Riggers hide geometry by scaling a bone to zero (or only its length, Y): the joint has no axis. The
    old comparison died with "child_direction must be a finite non-zero vector", naming nothing."""
    from dqskin.blender import compare
    from dqskin.ui.ops_compare import report_line

    mesh = candy["mesh"]
    candy["armature"].pose.bones["lower"].scale = scale
    before = snapshot(bpy)
    c = compare.create_comparison(mesh)
    for method in ("lbs", "dqs", "cor"):
        m = c.metrics[method]
        assert 0.3 < m.volume_ratio < 0.6                       # half the candy wrapper flattened away
        assert m.min_joint_radius is None and m.bulge is None
        assert "bone 'lower' scaled to zero" in m.undefined["min_joint_radius"]
        assert "bone 'lower' scaled to zero" in m.undefined["bulge"]
        assert "min radius undefined" in c.labels[method].data.body
    line = report_line(c, 1)
    assert line.startswith("candy_wrapper_mesh: frame 1: volume LBS 0.")
    assert line.endswith("; min radius and bulge undefined: bone 'lower' scaled to zero at this frame: "
                         "its joint has no axis")
    found = compare.find_comparison(mesh)                        # kept on the copies
    assert found.metrics["dqs"].undefined == c.metrics["dqs"].undefined
    candy["armature"].pose.bones["lower"].scale = (1.0, 1.0, 1.0)
    c = compare.update_comparison(c)                             # back to a measurable pose
    assert c.metrics["lbs"].undefined == {} and c.metrics["lbs"].min_joint_radius == pytest.approx(0.5, abs=1e-3)
    compare.remove_comparison(mesh)
    assert snapshot(bpy) == before


def test_the_root_bone_scaled_to_zero_collapses_the_mesh_volume_zero_joint_undefined(bpy, candy):
    from dqskin.blender import compare

    candy["armature"].pose.bones["upper"].scale = (0.0, 0.0, 0.0)
    c = compare.create_comparison(candy["mesh"])
    assert c.metrics["dqs"].volume_ratio == pytest.approx(0.0, abs=1e-9)
    assert c.metrics["dqs"].undefined["min_joint_radius"].startswith(
        "bones 'lower', 'upper' scaled to zero at this frame")         # the child inherits the zero scale
    assert "volume 0.000" in c.labels["dqs"].data.body                 # not "-0.000"


@pytest.mark.parametrize("value", [float("inf"), -float("inf"), float(np.finfo(np.float32).max)])
def test_a_vertex_at_inf_is_refused_naming_the_mesh_and_vertex_and_nothing_is_left(bpy, candy, value):
    """Blender keeps inf as FLT_MAX: the old message was "the rest mesh encloses no volume" for a closed mesh."""
    from dqskin.blender import compare

    mesh = candy["mesh"]
    mesh.data.vertices[5].co = (value, 0.0, 0.0)
    before = snapshot(bpy)
    with pytest.raises(ValueError, match=r"candy_wrapper_mesh: vertex 5 is at \(-?3\.40282e\+38, 0, 0\), not a finite "
                                         r"position .*fix that vertex \(Edit Mode\)"):
        compare.create_comparison(mesh)
    assert snapshot(bpy) == before


def test_a_mesh_without_faces_has_an_undefined_volume_and_its_joint_measured(bpy, candy):
    """A skinned mesh of vertices and edges only (a guide curve, a point cloud): the old comparison refused
    it whole ("encloses no volume"); its joint ring still has a radius."""
    import bmesh

    from dqskin.blender import compare

    mesh = candy["mesh"]
    bm = bmesh.new()
    bm.from_mesh(mesh.data)
    bmesh.ops.delete(bm, geom=list(bm.faces), context="FACES_ONLY")
    bm.to_mesh(mesh.data)
    bm.free()
    bpy.context.scene.frame_set(19)
    c = compare.create_comparison(mesh)
    assert c.metrics["lbs"].volume_ratio is None
    assert c.metrics["lbs"].undefined["volume_ratio"] == "the mesh has no faces, so it encloses no volume"
    assert c.metrics["lbs"].min_joint_radius == pytest.approx(0.5 * math.cos(math.radians(45)), abs=2e-3)
    assert c.labels["lbs"].data.body.splitlines()[1] == "volume undefined"


def test_one_far_out_but_finite_vertex_is_measured(bpy, candy):
    """A vertex grabbed 1e30 away (finite) makes a closed spike: its volume is real; the old bounding-box
    test called it "encloses no volume"."""
    from dqskin.blender import compare

    mesh = candy["mesh"]
    mesh.data.vertices[5].co = (1e30, 0.0, 0.0)
    with pytest.raises(ValueError, match="its last copy would stand 4.05e\\+30 from it.*or give a smaller offset"):
        compare.create_comparison(mesh)                       # 1e30 wide: no room beside it by default
    c = compare.create_comparison(mesh, offset=(3.0, 0.0, 0.0))
    assert c.metrics["dqs"].volume_ratio == pytest.approx(1.0, abs=1e-6)     # frame 1: rest
    assert c.metrics["dqs"].undefined == {}


def test_copies_of_a_mesh_parented_to_an_armature_scaled_001_stand_apart(bpy, candy):
    """An FBX character: the mesh parented to an armature object scaled 0.01. The offset used to go into the
    parent's axes unscaled, so the copies stood 1/100 of a step apart, on top of each other."""
    from mathutils import Matrix, Vector

    from dqskin.blender import compare

    mesh, armature = candy["mesh"], candy["armature"]
    mesh.parent = armature
    mesh.matrix_parent_inverse = Matrix.Identity(4)
    armature.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    c = compare.create_comparison(mesh, methods="lbs,dqs")
    bpy.context.view_layer.update()
    boxes = []
    for obj in (mesh, c.objects["lbs"], c.objects["dqs"]):
        xs = [(obj.matrix_world @ Vector(corner)).x for corner in obj.bound_box]
        boxes.append((min(xs), max(xs)))
    width = boxes[0][1] - boxes[0][0]
    assert width == pytest.approx(0.02, rel=0.01)
    for (_, left_hi), (right_lo, _) in zip(boxes, boxes[1:]):
        assert right_lo - left_hi == pytest.approx(0.35 * width, rel=0.01)      # a third of a width apart


def test_an_armature_scaled_to_zero_on_one_axis_is_refused_naming_the_mesh_and_leaves_nothing(bpy, candy):
    """The mesh is parented to the armature: its world transform has no inverse. It was mathutils' bare
    "Matrix.invert(ed): matrix does not have an inverse"."""
    from dqskin.blender import compare
    from dqskin.errors import SkinningError

    candy["armature"].scale = (1.0, 1.0, 0.0)
    bpy.context.view_layer.update()
    before = snapshot(bpy)
    with pytest.raises(SkinningError, match="candy_wrapper_mesh: its world transform is singular .*non-zero scale"):
        compare.create_comparison(candy["mesh"])
    assert snapshot(bpy) == before


def test_a_nan_from_a_shape_key_is_refused_naming_the_vertex_and_the_shape_keys(bpy, candy):
    from dqskin.blender import compare

    mesh = candy["mesh"]
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="Broken")
    key.data[4].co = (float("nan"), 0.0, 0.0)
    key.value = 1.0
    with pytest.raises(ValueError, match=r"candy_wrapper_mesh: vertex 4 is at \(nan, 0, 0\) after its shape keys, "
                                         r"not a finite position; 1 such in all; fix its shape keys"):
        compare.create_comparison(mesh)


def test_a_mesh_too_large_to_place_copies_beside_is_refused_before_anything_changes(bpy, candy):
    """A mesh 1e37 wide (finite): its copies would stand beyond the 1e6 a preview may be moved. It was the
    preview's "preview location offset[0]: ... is out of range", about an offset the user never gave."""
    from dqskin.blender import compare

    mesh = candy["mesh"]
    compare.create_comparison(mesh, methods="lbs,dqs")
    before = snapshot(bpy)
    co = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", co)
    mesh.data.vertices.foreach_set("co", co * np.float32(1e37))
    mesh.data.update()
    with pytest.raises(ValueError, match=r"candy_wrapper_mesh: its last copy would stand .*e\+37 from it.*scale it"):
        compare.create_comparison(mesh)
    assert snapshot(bpy) == before and compare.find_comparison(mesh) is not None   # the old one is kept


@GLTF_IMPORT
def test_one_zero_scale_bone_of_many_leaves_its_joint_out_and_measures_the_others(bpy):
    """The rigged figure (18 joints): a foot scaled to zero; the smallest radius and the bulge are those of
    the other joints, marked * on the label, and the report says which joint they leave out."""
    from dqskin.blender import compare, sample_rigs
    from dqskin.ui.ops_compare import report_line

    rig = sample_rigs.build("rigged_figure")
    bpy.context.scene.frame_set(10)
    whole = compare.create_comparison(rig["mesh"])
    rig["armature"].pose.bones["leg_joint_R_5"].scale = (0.0, 0.0, 0.0)
    c = compare.update_comparison(whole)
    m = c.metrics["dqs"]
    assert m.min_joint_radius is not None and m.bulge is not None
    assert m.min_joint != "leg_joint_R_5" and m.bulge_joint != "leg_joint_R_5"
    assert set(m.undefined) == {"min_joint_radius", "bulge"}
    assert "min radius 0." in c.labels["dqs"].data.body and "*" in c.labels["dqs"].data.body
    assert report_line(c, 10).endswith("; min radius and bulge measured over the other joints: bone "
                                       "'leg_joint_R_5' scaled to zero at this frame: its joint has no axis")
