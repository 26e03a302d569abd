# SPDX-License-Identifier: GPL-3.0-or-later
"""Compare over every mesh of a rig (issue 14 §2): a character's meshes (body, bracelet, eyes) compared
together. Each method's copies of all of them share one offset, so each method's copy of the whole
character stands together beside the others; one label per method with a line per mesh; heat maps and
metrics per mesh; Remove Comparison removes all of it. Through ``dqskin.blender.compare`` and the operators."""
import math

import numpy as np
import pytest

from test_ui_support import activate, addon, candy_wrapper, save_character_library  # noqa: F401  (fixture)

KINDS = ("objects", "meshes", "curves", "materials", "fonts", "collections")


def _snapshot(bpy):
    return {kind: sorted(x.name for x in getattr(bpy.data, kind)) for kind in KINDS}


def _skinned_copy(bpy, mesh, name, location, scale=(1.0, 1.0, 1.0)):
    """Another mesh of the same rig (its own data, the same groups and Armature modifier), at
    ``location``, its vertices scaled about the middle of the candy wrapper (x = 1)."""
    copy = mesh.copy()
    copy.data = mesh.data.copy()
    copy.name = copy.data.name = name
    co = np.empty(len(copy.data.vertices) * 3, np.float32)
    copy.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co = (co - (1.0, 0.0, 0.0)) * np.asarray(scale, np.float32) + (1.0, 0.0, 0.0)
    copy.data.vertices.foreach_set("co", co.astype(np.float32).ravel())
    copy.data.update()
    copy.location = location
    for collection in mesh.users_collection:
        collection.objects.link(copy)
    return copy


def _character(bpy):
    """The candy wrapper as a character's body, a bracelet round its middle (its twisting joint) and
    'eyes' above its upper end, weighted to the upper bone alone (rigid, no joint), at their own location."""
    rig = candy_wrapper(bpy)
    body = rig["mesh"]
    bracelet = _skinned_copy(bpy, body, "bracelet", (0.0, 0.0, 0.0), scale=(0.1, 1.15, 1.15))
    eyes = _skinned_copy(bpy, body, "eyes", (-0.7, 0.0, 0.7), scale=(0.1, 0.15, 0.15))
    everything = list(range(len(eyes.data.vertices)))
    eyes.vertex_groups["lower"].remove(everything)
    eyes.vertex_groups["upper"].add(everything, 1.0, "REPLACE")
    bpy.context.view_layer.update()
    return rig, [body, bracelet, eyes]


def _world_box(bpy, objects):
    from mathutils import Vector

    corners = np.array([(o.matrix_world @ Vector(c))[:] for o in objects for c in o.bound_box])
    return corners.min(axis=0), corners.max(axis=0)


def test_each_methods_copies_of_the_whole_character_share_one_offset(addon):
    from dqskin.blender import compare

    bpy = addon
    _rig, meshes = _character(bpy)
    before = _snapshot(bpy)
    bpy.context.scene.frame_set(19)                                 # 90 degrees of twist
    comparisons = compare.create_comparisons(meshes)
    bpy.context.view_layer.update()
    assert [c.source for c in comparisons] == meshes
    steps = {}
    for c in comparisons:
        for step, method in enumerate(("lbs", "dqs", "cor"), start=1):
            moved = np.array(c.objects[method].matrix_world.translation - c.source.matrix_world.translation)
            steps.setdefault(method, []).append(moved / step)
    offsets = np.array([s for method in steps for s in steps[method]])
    assert np.abs(offsets - offsets[0]).max() < 1e-6                # one offset, every method, every mesh
    # ... wide enough for the whole character: each method's group stands right of the one before
    lo, hi = _world_box(bpy, meshes)
    assert offsets[0][0] > hi[0] - lo[0] and abs(offsets[0][1]) < 1e-9 and abs(offsets[0][2]) < 1e-9
    groups = [_world_box(bpy, [c.objects[m] for c in comparisons]) for m in ("lbs", "dqs", "cor")]
    for (_, left_hi), (right_lo, _) in zip(groups, groups[1:]):
        assert left_hi[0] < right_lo[0]
    # one label per method, a line per mesh, under its method's copies
    labels = [o for o in bpy.data.objects if o.type == 'FONT']
    assert len(labels) == 3 and all(c.labels == comparisons[0].labels for c in comparisons)
    for method, (group_lo, group_hi) in zip(("lbs", "dqs", "cor"), groups):
        lines = comparisons[0].labels[method].data.body.splitlines()
        assert lines[0] == compare.LABELS[method]
        names = [line.split(":")[0] for line in lines if ": volume" in line]
        assert names == ["candy_wrapper_mesh", "bracelet", "eyes"]         # "name: volume ...", then the rest
        label_lo, label_hi = _world_box(bpy, [comparisons[0].labels[method]])
        assert label_hi[2] < group_lo[2] and group_lo[0] - 1e-6 < 0.5 * (label_lo[0] + label_hi[0]) < group_hi[0]
    # metrics and heat maps per mesh: the body's joint ring pinches under LBS (0.5 cos 45), not under DQS
    body = comparisons[0]
    assert body.metrics["lbs"].min_joint_radius == pytest.approx(0.5 * math.cos(math.radians(45)), abs=2e-3)
    assert body.metrics["dqs"].min_joint_radius == pytest.approx(0.5, abs=1e-3)
    assert f"radius {0.5 * math.cos(math.radians(45)):.3f}" in body.labels["lbs"].data.body.splitlines()[2]
    for c in comparisons:
        assert set(c.metrics) == {"lbs", "dqs", "cor"} and c.differences["dqs"] == 0.0
        for obj in c.objects.values():
            assert obj.data.color_attributes.active_color_name == compare.HEAT_ATTRIBUTE
    assert comparisons[0].differences["lbs"] > 0.1 and comparisons[1].differences["lbs"] > 0.1   # twisted
    eyes = comparisons[2]                                           # rigid on the upper bone: no joint
    assert eyes.differences["lbs"] < 1e-5 and eyes.metrics["lbs"].min_joint_radius is None
    assert eyes.metrics["lbs"].undefined == {} and eyes.labels["lbs"].data.body.endswith("\neyes: volume 1.000")
    # a rebuilt comparison knows its companions; an update relabels every line
    assert [c.source for c in compare.find_comparisons(meshes[1])] == meshes
    bpy.context.scene.frame_set(37)                                 # 180 degrees
    comparisons = compare.update_comparisons(comparisons)
    assert comparisons[0].metrics["lbs"].min_joint_radius < 0.01
    assert "radius 0.000" in comparisons[0].labels["lbs"].data.body.splitlines()[2]
    # removing through any of its meshes removes all of it
    assert sorted(m.name for m in compare.remove_comparison(meshes[2])) == sorted(m.name for m in meshes)
    assert _snapshot(bpy) == before
    assert all(compare.find_comparison(m) is None for m in meshes)


def test_one_mesh_api_still_compares_alone_and_replaces_a_rig_comparison(addon):
    from dqskin.blender import compare

    bpy = addon
    _rig, meshes = _character(bpy)
    compare.create_comparisons(meshes)
    alone = compare.create_comparison(meshes[1], methods="lbs,dqs")   # replaces the whole character's
    assert len([o for o in bpy.data.objects if o.type == 'FONT']) == 2
    assert compare.find_comparison(meshes[0]) is None
    assert alone.labels["lbs"].data.body.startswith("Linear (LBS)\nvolume ")   # one mesh: its own label
    assert [c.source for c in compare.find_comparisons(meshes[1])] == [meshes[1]]


def test_a_bad_mesh_of_the_rig_is_refused_before_anything_changes(addon):
    """The eyes have a vertex at inf (Blender keeps FLT_MAX): refused naming them and the vertex; the
    body's earlier comparison is still there, nothing new is made."""
    from dqskin.blender import compare
    from dqskin.errors import SkinningError

    bpy = addon
    _rig, meshes = _character(bpy)
    compare.create_comparison(meshes[0])
    before = _snapshot(bpy)
    meshes[2].data.vertices[7].co = (0.0, float("inf"), 0.0)
    with pytest.raises(SkinningError, match=r"eyes: vertex 7 is at \(0, 3\.40282e\+38, 0\), not a finite"):
        compare.create_comparisons(meshes)
    assert _snapshot(bpy) == before and compare.find_comparison(meshes[0]) is not None


def test_operator_with_the_armature_active_compares_every_mesh_it_deforms_and_clear_removes_all(addon):
    bpy = addon
    rig, meshes = _character(bpy)
    before = _snapshot(bpy)
    activate(bpy, rig["armature"])
    bpy.context.scene.frame_set(19)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    for mesh in meshes:
        c = mesh.dqskin.comparison
        assert c.active and c.frame == 19 and c.shown == "lbs,dqs,cor"
        assert c.lbs_object.name == f"{mesh.name}_LBS" and not math.isnan(c.lbs_volume_ratio)
    offsets = {tuple(np.round(np.array(m.dqskin.comparison.dqs_object.location - m.location), 6)) for m in meshes}
    assert len(offsets) == 1
    assert len([o for o in bpy.data.objects if o.type == 'FONT']) == 3
    # Update from a label (it stands for the first mesh) or one mesh re-compares the whole character
    label = next(o for o in bpy.data.objects if o.type == 'FONT')
    for active in (label, meshes[2]):
        activate(bpy, active)
        bpy.context.scene.frame_set(37)
        assert bpy.ops.dqskin.compare() == {'FINISHED'}
        assert all(m.dqskin.comparison.frame == 37 for m in meshes)
        assert len({o.get("dqskin_compare_group") for o in bpy.data.objects if o.get("dqskin_compare_role")}) == 1
        bpy.context.scene.frame_set(19)
    activate(bpy, rig["armature"])
    assert bpy.ops.dqskin.compare_clear() == {'FINISHED'}
    assert _snapshot(bpy) == before
    assert not any(m.dqskin.comparison.active for m in meshes)


def test_report_names_each_mesh_and_says_what_is_undefined(addon):
    """One report line per mesh (the operator's report_line); a flat card in the rig has no volume
    ratio: "volume undefined: ...", while its radius and the other meshes are measured."""
    from dqskin.blender import compare
    from dqskin.ui.ops_compare import report_line

    bpy = addon
    rig, meshes = _character(bpy)
    card = _skinned_copy(bpy, meshes[0], "card", (0.0, 0.0, -1.5), scale=(1.0, 1.0, 0.0))   # flat
    bpy.context.scene.frame_set(19)
    comparisons = compare.create_comparisons(meshes + [card])
    lines = [report_line(c, 19) for c in comparisons]
    assert [line.split(":")[0] for line in lines] == ["candy_wrapper_mesh", "bracelet", "eyes", "card"]
    assert "undefined" not in lines[0] and "volume LBS 0." in lines[0]
    assert "volume LBS -, DQS -, CoR -" in lines[3] and "volume undefined: the mesh encloses no volume" in lines[3]
    assert comparisons[3].metrics["lbs"].volume_ratio is None
    assert "card: volume undefined\nradius" in comparisons[3].labels["lbs"].data.body
    activate(bpy, rig["armature"])
    assert bpy.ops.dqskin.compare() == {'FINISHED'}          # the card no longer stops the character's
    assert math.isnan(card.dqskin.comparison.lbs_volume_ratio) and card.dqskin.comparison.active


def test_an_empty_mesh_of_the_rig_is_compared_with_nothing_to_measure(addon):
    """A placeholder mesh without vertices under the same Armature modifier: it stopped the comparison
    with numpy's "zero-size array to reduction operation maximum which has no identity"."""
    import bmesh

    from dqskin.blender import compare

    bpy = addon
    _rig, meshes = _character(bpy)
    empty = _skinned_copy(bpy, meshes[0], "placeholder", (0.0, 0.0, 0.0))
    bm = bmesh.new()
    bm.to_mesh(empty.data)
    bm.free()
    bpy.context.scene.frame_set(19)
    comparisons = compare.create_comparisons(meshes + [empty])
    assert comparisons[3].metrics["dqs"].volume_ratio is None and comparisons[3].differences["lbs"] == 0.0
    assert "placeholder: volume undefined" in comparisons[0].labels["dqs"].data.body
    assert comparisons[0].metrics["lbs"].min_joint_radius == pytest.approx(0.5 * math.cos(math.radians(45)), abs=2e-3)


def _write_character_library(bpy, path):
    """A library .blend whose collection 'Character' holds the armature and three meshes."""
    rig, meshes = _character(bpy)
    save_character_library(bpy, path, [rig["armature"]] + meshes)


def test_overridden_character_compares_all_three_meshes_into_dqskins_own_collection(addon, tmp_path):
    import dqskin

    bpy = addon
    library = tmp_path / "character.blend"
    _write_character_library(bpy, library)
    dqskin.unregister()
    dqskin.register()
    library_bytes = library.read_bytes()
    with bpy.data.libraries.load(str(library), link=True) as (_src, dst):
        dst.collections = ["Character"]
    bpy.data.collections["Character"].override_hierarchy_create(bpy.context.scene, bpy.context.view_layer)
    armature = next(o for o in bpy.data.objects if o.type == 'ARMATURE' and o.override_library is not None)
    meshes = [o for o in bpy.data.objects if o.type == 'MESH' and o.override_library is not None]
    assert len(meshes) == 3
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    before = _snapshot(bpy)
    activate(bpy, armature)
    assert bpy.ops.dqskin.compare() == {'FINISHED'}
    owned = next(c for c in bpy.data.collections if c.get("dqskin_owned"))
    made = set(_snapshot(bpy)["objects"]) - set(before["objects"])
    assert len(made) == 3 * 3 + 3                                  # a copy per mesh and method, three labels
    for name in made:
        assert [c.name for c in bpy.data.objects[name].users_collection] == [owned.name]
    assert all(m.dqskin.comparison.active for m in meshes)
    activate(bpy, armature)
    assert bpy.ops.dqskin.compare_clear() == {'FINISHED'}
    assert _snapshot(bpy) == before
    assert bpy.ops.wm.save_mainfile() == {'FINISHED'}
    assert library.read_bytes() == library_bytes                  # nothing written into the library
