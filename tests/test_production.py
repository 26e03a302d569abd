# SPDX-License-Identifier: GPL-3.0-or-later
"""Production set-ups through ``dqskin.skin()``, against Blender's own Armature modifier.

- B-Bones: a Curved-mapping chain, a B-Bone with scale in/out, a moved object and a changed
  segment count (the layout follows), through the Skinner rather than the core by hand
  (``tests/test_bbone.py`` does that part).
- Stacks of Armature modifiers (``dqskin.blender.modifier``): the two-modifier blend stack (a
  plain modifier plus one with Preserve Volume and Multi Modifier over a group), masks and
  Invert, B-Bones in a stack, and each refusal naming its modifier.
- Rigify's human, generated here (13 s quiet, up to 50 s on a busy machine; one module-scoped
  fixture, its tests last in this file since the ``bpy`` fixture empties the scene) with a body
  under automatic weights: LBS, DQS and "modifier" at several poses with posed handles (Rigify's
  tweak bones), ease, curve, roll and scale values.

Errors are relative to the rest mesh's bounding-box diagonal; ``-s`` prints them.
"""
import math

import numpy as np
import pytest
from skinning_rigs import (
    TOLERANCE,
    add_armature_modifier,
    axis_angle,
    max_error,
    rest_diagonal,
    two_bone_cylinder,
)
from test_bbone import _pose_bbone, _pose_rigify, arc_chain, rigify_human, single_bbone


def _reference(mesh, method):
    from dqskin.blender.skinning import armature_modifier_result

    return armature_modifier_result(mesh, method)


def _match(mesh, methods=("lbs", "dqs", "modifier"), label="", min_motion=0.01, **skin_options):
    """dqskin.skin() against the modifier for each method; returns the errors."""
    import dqskin

    diagonal = rest_diagonal(mesh)
    rest = _rest(mesh)
    errors = {}
    for method in methods:
        reference = _reference(mesh, method)
        motion = float(np.linalg.norm(reference - rest, axis=1).max()) / diagonal
        assert motion > min_motion, f"{label} {method}: the pose barely moves the mesh ({motion:.3g})"
        errors[method] = max_error(dqskin.skin(mesh, method, **skin_options), reference, diagonal)
        print(f"max error {label} {method}: {errors[method]:.2e} (motion {motion:.2f})")
        assert errors[method] <= TOLERANCE, (label, method, errors[method])
    return errors


def _rest(mesh):
    co = np.empty(len(mesh.data.vertices) * 3, dtype=np.float32)
    mesh.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _skinner(mesh, method="dqs"):
    from dqskin.blender import skinning

    return skinning._cached_skinner(mesh, method, None, "auto")


# --- B-Bones through the Skinner ------------------------------------------------------------------
def test_curved_chain_through_skin(bpy):
    arm, mesh = arc_chain(bpy, "CURVED")
    pb = arm.pose.bones
    pb["a0"].rotation_quaternion = axis_angle((0, 0, 1), -25)
    pb["a1"].rotation_quaternion = axis_angle((1, 0, 1), 40)
    pb["a2"].rotation_quaternion = axis_angle((0, 1, 1), -55)
    pb["a1"].bbone_easein, pb["a1"].bbone_curveoutz = 0.6, 0.3
    pb["a2"].bbone_rollin = math.radians(30)
    _match(mesh, label="curved chain", min_motion=0.05)
    skinner = _skinner(mesh)
    assert skinner.layout.bone_count == 3 * 7  # 3 B-Bones of 6 segments: 7 joints each


def test_bbone_scale_in_out_through_skin(bpy):
    arm, mesh = single_bbone(bpy, 8)
    _pose_bbone(arm, bend=True, ease=False, roll=False, curve=False, scale=True)
    b = arm.pose.bones["bb"]
    assert tuple(b.bbone_scalein) != (1, 1, 1) and tuple(b.bbone_scaleout) != (1, 1, 1)
    _match(mesh, label="scale in/out")
    # The control: the B-Bone's segments matter (Blender with one segment is far from it).
    import dqskin

    ours = dqskin.skin(mesh, "dqs")
    arm.data.bones["bb"].bbone_segments = 1
    bpy.context.view_layer.update()
    flat = max_error(ours, _reference(mesh, "dqs"), rest_diagonal(mesh))
    assert flat > 100 * TOLERANCE, flat


def test_layout_follows_segments_mapping_and_object_moves(bpy):
    """A changed segment count or mapping rebinds; a moved object re-picks each vertex's joints."""
    import dqskin
    from mathutils import Matrix

    arm, mesh = arc_chain(bpy, "STRAIGHT")
    arm.pose.bones["a1"].rotation_quaternion = axis_angle((1, 0, 1), 40)
    _match(mesh, ("dqs",), label="chain before")
    skinner = _skinner(mesh)
    binds, layouts = skinner.rebind_count, skinner.layout_changes
    dqskin.skin(mesh, "dqs")
    assert (skinner.rebind_count, skinner.layout_changes) == (binds, layouts)  # nothing changed: no work

    arm.data.bones["a1"].bbone_segments = 4
    _match(mesh, ("dqs",), label="segments 6 -> 4")
    assert skinner.rebind_count == binds + 1 and skinner.layout.bone_count == 7 + 5 + 7
    arm.data.bones["a1"].bbone_mapping_mode = "CURVED"
    _match(mesh, ("dqs",), label="mapping -> curved")
    assert skinner.rebind_count == binds + 2

    layouts = skinner.layout_changes
    mesh.matrix_world = Matrix.Translation((0.0, 0.35, 0.0))  # vertices slide along the bones
    bpy.context.view_layer.update()
    _match(mesh, ("dqs",), label="mesh moved")
    assert skinner.layout_changes == layouts + 1


def test_shape_key_moves_vertices_between_segments(bpy):
    """Blender picks joints from the modifier's input, after shape keys: a key that slides the
    vertices along the B-Bone re-expands the bind (no rebind) and still matches."""
    arm, mesh = single_bbone(bpy, 8)
    _pose_bbone(arm)
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="Slide")
    co = _rest(mesh)
    co[:, 1] += 0.2
    key.data.foreach_set("co", co.ravel())
    key.value = 0.0  # a new key's value is 1 in Blender 5.0
    bpy.context.view_layer.update()
    _match(mesh, ("dqs",), label="key at 0")
    skinner = _skinner(mesh)
    binds, layouts = skinner.rebind_count, skinner.layout_changes
    key.value = 1.0
    bpy.context.view_layer.update()
    _match(mesh, ("lbs", "dqs"), label="key at 1")
    assert skinner.rebind_count == binds, "a shape key is no rebind"
    assert skinner.layout_changes == layouts + 1


def test_bbone_rest_change_without_rebind(bpy):
    """An Edit Mode B-Bone value changes the rest joints: the rig is re-read, the bind kept."""
    arm, mesh = single_bbone(bpy, 6)
    _pose_bbone(arm)
    _match(mesh, ("dqs",), label="before rest change")
    skinner = _skinner(mesh)
    binds = skinner.rebind_count
    arm.data.bones["bb"].bbone_curveinx = 0.3
    bpy.context.view_layer.update()
    _match(mesh, ("dqs",), label="rest curve in")
    assert skinner.rebind_count == binds


# --- stacks of Armature modifiers -----------------------------------------------------------------
def blend_stack(bpy, bbones=False, first_mask=False, invert=False):
    """The two-modifier blend stack: 'Armature' (plain LBS) + 'DQS' (Preserve Volume, Multi
    Modifier, over the 'blend' group graded along the mesh)."""
    if bbones:
        arm, mesh = single_bbone(bpy, 6)
        _pose_bbone(arm)
    else:
        arm, mesh = two_bone_cylinder(bpy, rings=17)
        arm.pose.bones["b1"].rotation_quaternion = axis_angle((0, 1, 0.2), 120)
        arm.pose.bones["b0"].rotation_quaternion = axis_angle((1, 0, 0), 15)
    rest = _rest(mesh)
    y = rest[:, 1]
    factor = np.clip((y - y.min()) / (y.max() - y.min()), 0.0, 1.0)
    group = mesh.vertex_groups.new(name="blend")
    for v, f in enumerate(factor):
        group.add([v], float(f), "REPLACE")
    if first_mask:
        region = mesh.vertex_groups.new(name="region")
        for v, f in enumerate(factor):
            region.add([v], float(0.2 + 0.8 * (1 - f)), "REPLACE")
        first = next(m for m in mesh.modifiers if m.type == "ARMATURE")
        first.vertex_group = "region"
    add_armature_modifier(mesh, arm, use_deform_preserve_volume=True, use_multi_modifier=True,
                          vertex_group="blend", invert_vertex_group=invert)
    mesh.modifiers[-1].name = "DQS"
    bpy.context.view_layer.update()
    return arm, mesh, factor


def test_blend_stack_matches_blender_and_our_blend(bpy):
    import dqskin

    _, mesh, _ = blend_stack(bpy)
    errors = _match(mesh, label="blend stack", min_motion=0.05)
    diagonal = rest_diagonal(mesh)
    ours_stack = dqskin.skin(mesh, "modifier")
    ours_blend = dqskin.skin(mesh, "blend", blend_group="blend")
    same = max_error(ours_stack, ours_blend.astype(np.float64), diagonal)
    print(f"blend stack 'modifier' vs skin(blend): {same:.2e}; vs Blender {errors['modifier']:.2e}")
    assert same <= 2e-6
    # The stack under "blend" is the blend itself (each modifier's skin replaced, masks kept).
    assert max_error(dqskin.skin(mesh, "blend", blend_group="blend"), ours_stack.astype(np.float64),
                     diagonal) <= 2e-6
    # The control: the stack is neither LBS nor DQS.
    lbs = dqskin.skin(mesh, "lbs")
    dqs = dqskin.skin(mesh, "dqs")
    assert max_error(lbs, ours_stack.astype(np.float64), diagonal) > 100 * TOLERANCE
    assert max_error(dqs, ours_stack.astype(np.float64), diagonal) > 100 * TOLERANCE


@pytest.mark.parametrize("bbones, first_mask, invert", [
    (False, True, False), (False, False, True), (True, False, False), (True, True, True),
])
def test_stacks_with_masks_invert_and_bbones(bpy, bbones, first_mask, invert):
    _, mesh, _ = blend_stack(bpy, bbones=bbones, first_mask=first_mask, invert=invert)
    _match(mesh, label=f"stack bbones={bbones} mask={first_mask} invert={invert}")


def test_stack_counts_hidden_modifiers_and_single_multi(bpy):
    """A stack hidden in the viewport only (as the live preview leaves it) still counts; one
    Armature modifier with Multi Modifier on deforms as a plain one (nothing before it stores)."""
    import dqskin

    arm, mesh, _ = blend_stack(bpy)
    for m in mesh.modifiers:
        m.show_viewport = False
    from dqskin.blender.modifier import modifier_stack

    assert [m.modifier_name for m in modifier_stack(mesh)] == ["Armature", "DQS"]
    _match(mesh, ("modifier",), label="hidden stack")

    arm, mesh = two_bone_cylinder(bpy)
    arm.pose.bones["b1"].rotation_quaternion = axis_angle((0, 1, 0), 90)
    mesh.modifiers[0].use_multi_modifier = True
    mesh.modifiers[0].use_deform_preserve_volume = True
    _match(mesh, ("dqs", "modifier"), label="single multi")
    assert dqskin.skin(mesh, "modifier").shape == (len(mesh.data.vertices), 3)


def _refused(mesh, pattern):
    import dqskin
    from dqskin.blender.skinning import refusal
    from dqskin.errors import SkinningError

    message = refusal(mesh)
    assert message is not None
    with pytest.raises(SkinningError, match=pattern) as caught:
        dqskin.skin(mesh, "dqs")
    assert str(caught.value) == message  # the panel's line is the error's message
    return message


def test_stack_refusals_name_the_modifier(bpy):
    from dqskin.blender.modifier import refusal
    from skinning_rigs import make_armature

    arm, mesh, _ = blend_stack(bpy)
    assert refusal(mesh) is None
    dqs = mesh.modifiers["DQS"]
    dqs.use_multi_modifier = False
    _refused(mesh, r"Mesh: Armature modifier 'DQS' deforms the result of 'Armature' a second time")
    dqs.use_multi_modifier = True

    smooth = mesh.modifiers.new("Smooth", "SMOOTH")
    mesh.modifiers.move(len(mesh.modifiers) - 1, 1)
    _refused(mesh, r"modifiers between the Armature modifiers \('Smooth'\)")
    smooth.show_viewport = smooth.show_render = False  # off, yet it breaks Blender's Multi Modifier run
    _refused(mesh, r"Armature modifier 'DQS' uses Multi Modifier, but a modifier between it and 'Armature'")
    mesh.modifiers.remove(smooth)
    assert refusal(mesh) is None

    other = make_armature(bpy, [("b0", (0, 0, 0), (0, 1, 0), 0.0, None)], name="Other")
    dqs.object = other
    _refused(mesh, r"'Armature' and 'DQS' use different armatures \('Armature', 'Other'\)")
    dqs.object = arm

    mesh.modifiers.new("Displace", "DISPLACE")
    mesh.modifiers.move(len(mesh.modifiers) - 1, 0)
    _refused(mesh, r"modifiers above the Armature modifier \('Displace'\)")


def test_refusal_of_envelopes_shape_keys_and_plain_meshes(bpy):
    """The panel's line (skinning.refusal) is skin()'s error, and goes once the set-up is fixed."""
    from dqskin.blender.skinning import refusal

    arm, mesh = two_bone_cylinder(bpy)
    assert refusal(mesh) is None
    assert "not a mesh object" in refusal(arm)
    modifier = mesh.modifiers[0]
    modifier.use_bone_envelopes = True
    assert refusal(mesh) is None  # every vertex has a bone's group: no envelope is used
    mesh.vertex_groups["b0"].remove([0, 1, 2])
    mesh.vertex_groups["b1"].remove([0, 1, 2])
    bpy.context.view_layer.update()
    _refused(mesh, r"Armature modifier 'Armature' uses bone envelopes for 3 vertices")
    modifier.use_bone_envelopes = False
    assert refusal(mesh) is None
    arm.data.bones["b0"].use_envelope_multiply = True
    _refused(mesh, r"bone 'b0' multiplies its vertex group by its envelope")
    arm.data.bones["b0"].use_envelope_multiply = False
    mesh.shape_key_add(name="Basis")
    mesh.show_only_shape_key = True
    _refused(mesh, r"'Shape Key Lock'")
    mesh.show_only_shape_key = False
    assert refusal(mesh) is None
    modifier.object = None
    assert "has no armature object" in refusal(mesh)


# --- Rigify's human (last: the bpy fixture of the tests above empties the scene) ------------------
@pytest.fixture(scope="module")
def rigify():
    import bpy

    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig, body = rigify_human(bpy)
    yield bpy, rig, body
    # Leave the session as the other modules expect it: Rigify off, an empty scene. (Under bpy 4.5 the
    # interpreter still hangs at exit after Rigify generated a rig: Blender's delayed-close thread;
    # the tests have passed by then.)
    addon_utils.disable("rigify", default_set=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)


def test_rigify_lbs_dqs_match_blender(rigify):
    import dqskin

    bpy, rig, body = rigify
    bbones = [b for b in rig.data.bones if b.use_deform and b.bbone_segments > 1]
    assert len(bbones) >= 40 and len(body.data.vertices) < 10000
    dqskin.skin(body, "dqs")  # binds
    skinner = _skinner(body)
    assert skinner.layout.bone_count > len(skinner.bind.bone_names) + 200  # joints, not bones
    for seed, amount in ((1, 20.0), (2, 45.0), (3, 70.0)):
        _pose_rigify(rig, seed, amount)
        bpy.context.view_layer.update()
        _match(body, label=f"rigify seed {seed}", min_motion=0.01)
    handles = [pb for pb in rig.pose.bones if pb.name.startswith("tweak_") and pb.location.length > 0]
    assert handles, "the poses move Rigify's B-Bone handles (tweak bones)"


def test_rigify_blend_stack(rigify):
    """Rigify's body under the blend stack: 'modifier' matches Blender and equals our blend."""
    import dqskin

    bpy, rig, body = rigify
    _pose_rigify(rig, 4, 35.0)
    group = body.vertex_groups.get("blend") or body.vertex_groups.new(name="blend")
    z = _rest(body)[:, 2]
    group.add(list(range(len(z))), 0.0, "REPLACE")
    upper = np.flatnonzero(z > np.median(z))
    group.add(upper.tolist(), 1.0, "REPLACE")
    add_armature_modifier(body, rig, use_deform_preserve_volume=True, use_multi_modifier=True,
                          vertex_group="blend")
    bpy.context.view_layer.update()
    errors = _match(body, ("modifier",), label="rigify blend stack")
    same = max_error(dqskin.skin(body, "modifier"),
                     dqskin.skin(body, "blend", blend_group="blend").astype(np.float64), rest_diagonal(body))
    print(f"rigify blend stack vs skin(blend): {same:.2e} (vs Blender {errors['modifier']:.2e})")
    assert same <= 2e-6


def test_rigify_cor_in_the_stack_equals_the_engine_and_no_tree_grows_with_the_bones(rigify):
    """Rigify's body with CoR in the modifier stack: the deformer equals dqskin's CoR (the same centres),
    B-Bone joints included. Its tree used to grow by some forty nodes a bone, and since every change to a
    node tree costs in proportion to its size, Apply took 30 s at 40 bones and grew with the square of
    the bones (minutes for this rig); the per-bone terms are now fields over a point per bone, and the
    helpers' Object Info nodes sit in bone groups of at most 64 (one tree of 669 took 11 s of a 12 s
    Apply)."""
    from dqskin.blender import gn_cor

    import time

    import dqskin
    from dqskin.blender import stack
    from dqskin.blender.skinning import evaluated_positions

    bpy, rig, body = rigify
    for extra in [m for m in body.modifiers if m.type == "ARMATURE"][1:]:  # the blend stack's, above
        body.modifiers.remove(extra)
    _pose_rigify(rig, 5, 40.0)
    bpy.context.view_layer.update()
    started = time.perf_counter()
    stack.apply_to_stack(body, "cor")
    seconds = time.perf_counter() - started
    try:
        record = stack.stack_state(body)["cor"]
        group = bpy.data.node_groups[record["group"]]
        joints = len(record["helpers"])
        print(f"rigify CoR apply: {seconds:.1f} s, {joints} joints, {record['slots']} slots, "
              f"{len(group.nodes)} nodes, {len(group.links)} links")
        groups = gn_cor.bone_groups(group)
        assert joints > 200 and len(groups) == -(-joints // gn_cor.BONE_GROUP_SIZE)
        assert len(group.nodes) <= 60 * record["slots"] + 2 * len(groups) + 100
        assert max(len(g.nodes) for g in groups) <= gn_cor.BONE_GROUP_SIZE + 4
        bpy.context.view_layer.update()
        got = evaluated_positions(body).astype(np.float64)
        want = dqskin.skin(body, "cor").astype(np.float64)
        diagonal = float(np.linalg.norm(np.ptp(_rest(body), axis=0)))
        moved = float(np.abs(got - _rest(body)).max())
        error = float(np.abs(got - want).max()) / diagonal
        print(f"rigify CoR stack vs skin(cor): {error:.2e} of the diagonal (moved {moved / diagonal:.2f})")
        assert moved > 0.01 * diagonal and error <= 1e-5
    finally:
        stack.remove_from_stack(body)
