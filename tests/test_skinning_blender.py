# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin's skin() against Blender's own Armature modifier, vertex for vertex.

For every rig the same bpy process evaluates the modifier through the depsgraph with
Preserve Volume off (the "lbs" reference) and on (the "dqs" reference). Our result must
agree to 1e-5 of the rest mesh's bounding-box diagonal. Each test also checks that the
reference really moved, so an identity result cannot pass. Run with ``-s`` to see the
measured errors (lines starting with ``max error``).
"""
import numpy as np
import pytest

from skinning_rigs import (
    TOLERANCE,
    add_armature_modifier,
    armature_modifier,
    assign_weights,
    axis_angle,
    blender_result,
    chain,
    cylinder,
    make_armature,
    make_mesh,
    max_error,
    rest_diagonal,
    set_pose,
    two_bone_cylinder,
)


def rest_co(mesh_obj):
    co = np.empty(len(mesh_obj.data.vertices) * 3, dtype=np.float32)
    mesh_obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def check_against_blender(bpy, mesh, label, methods=("lbs", "dqs"), min_motion=0.02):
    """Assert skin(mesh, m) matches the modifier for each method; return the errors."""
    from dqskin.blender import skinning

    bpy.context.view_layer.update()
    diag = rest_diagonal(mesh)
    rest = rest_co(mesh)
    errors = {}
    for method in methods:
        reference = blender_result(bpy, mesh, method)
        motion = float(np.linalg.norm(reference - rest, axis=1).max() / diag)
        assert motion >= min_motion, f"{label}: the reference pose does not move ({motion})"
        ours = skinning.skin(mesh, method)
        errors[method] = max_error(ours, reference, diag)
    print(f"\nmax error / diagonal, {label}: " + ", ".join(f"{m} {e:.2e}" for m, e in errors.items()))
    assert all(e <= TOLERANCE for e in errors.values()), (label, errors)
    return errors


# --- rigs -----------------------------------------------------------------------------------
@pytest.mark.parametrize("degrees", [90, 170, 179])
def test_candy_wrapper_twist(bpy, degrees):
    arm, mesh = two_bone_cylinder(bpy, segments=16, rings=11)
    set_pose(arm, "b1", quaternion=axis_angle((0, 1, 0), degrees))
    check_against_blender(bpy, mesh, f"candy wrapper {degrees} deg")
    # The two methods really differ here: LBS pinches the middle ring, DQS keeps it.
    from dqskin.blender import skinning

    middle = np.isclose(rest_co(mesh)[:, 1], 1.0)
    radius = {m: np.hypot(*skinning.skin(mesh, m)[middle][:, [0, 2]].T).mean() for m in ("lbs", "dqs")}
    assert radius["dqs"] == pytest.approx(0.5, abs=1e-4)
    assert radius["lbs"] < 0.5 * np.cos(np.radians(degrees / 2)) + 1e-3


def test_elbow_bend_90(bpy):
    arm, mesh = two_bone_cylinder(bpy, segments=16, rings=11)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 90))
    check_against_blender(bpy, mesh, "elbow 90 deg")


def test_four_random_influences_not_summing_to_one(bpy):
    """4 influences, random weights (sums 0.3 to 3.2) in random per-vertex order, large
    random rotations so DQS's hemisphere sign flip happens."""
    rng = np.random.default_rng(7)
    bones = [("r0", (0, 0, 0), (0, 0.5, 0), 0.0, None)]
    for i in range(1, 6):
        bones.append((f"r{i}", (0, 0.5 * i, 0), (0, 0.5 * (i + 1), 0), 0.3 * i, f"r{i - 1}", True))
    arm = make_armature(bpy, bones)
    verts, faces = cylinder(radius=0.4, length=3.0, segments=10, rings=13)
    mesh = make_mesh(bpy, verts, faces)
    n = len(verts)
    idx = np.argsort(rng.random((n, 6)), axis=1)[:, :4]
    w = rng.uniform(0.05, 0.8, (n, 4))
    assign_weights(mesh, [b[0] for b in bones], idx, w)
    add_armature_modifier(mesh, arm)
    for i in range(6):
        axis = rng.normal(size=3)
        set_pose(arm, f"r{i}", quaternion=axis_angle(axis, rng.uniform(60, 160)),
                 location=rng.normal(scale=0.1, size=3))
    check_against_blender(bpy, mesh, "4 random influences")
    # The per-vertex order matters here (DQS's sign flip): reversed slots give another result.
    from dqskin.blender import armature, bind
    from dqskin.core import skinning as core

    b = bind.read_bind(mesh)
    layout = core.SkinLayout.from_weights(b.indices[:, ::-1], b.weights[:, ::-1], len(b.bone_names))
    deform, rest = armature.deform_matrices(arm, mesh, b.bone_names)
    reordered, _ = core.dqs(layout, rest_co(mesh), deform, rest)
    assert max_error(reordered, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) > 1e-3


def test_automatic_weights_on_a_24_bone_chain(bpy):
    from dqskin.blender import bind

    arm, mesh = chain(bpy, bone_count=24, segments=8, rings_per_bone=2, auto_weights=True)
    assert mesh.parent == arm
    b = bind.read_bind(mesh)
    assert b.indices.shape[1] > 4, "automatic weights should give many small influences"
    for i in range(24):
        set_pose(arm, f"c{i}", quaternion=axis_angle((1, 0, 0.5 * (i % 3 - 1)), 12 + i))
    check_against_blender(bpy, mesh, f"automatic weights, 24 bones, k={b.indices.shape[1]}")


def test_chain_of_24_bones_curled(bpy):
    arm, mesh = chain(bpy, bone_count=24, segments=8, rings_per_bone=2)
    for i in range(24):
        set_pose(arm, f"c{i}", quaternion=axis_angle((1, 0.2, 0), 15))
    set_pose(arm, "c12", quaternion=axis_angle((0, 1, 0), 150))  # a twist in the middle
    check_against_blender(bpy, mesh, "24-bone chain, curled")


@pytest.mark.parametrize("which", ["parent", "child"])
def test_non_uniform_bone_scale_with_rotation(bpy, which):
    """Scaled bones take DQS's scale branch; a scaled parent shears its rotated child."""
    arm, mesh = two_bone_cylinder(bpy, segments=12, rings=11)
    if which == "parent":
        set_pose(arm, "b0", quaternion=axis_angle((0, 0, 1), 20), scale=(1.6, 0.7, 1.2))
        set_pose(arm, "b1", quaternion=axis_angle((1, 0.3, 0), 75))
    else:
        set_pose(arm, "b1", quaternion=axis_angle((0.3, 1, 0.2), 120), scale=(0.5, 1.4, 2.0))
    check_against_blender(bpy, mesh, f"non-uniform scale on {which} + rotation")


def _matrix(loc, rot_deg, scale):
    from mathutils import Euler, Matrix

    rot = Euler([np.radians(a) for a in rot_deg]).to_matrix().to_4x4()
    return Matrix.Translation(loc) @ rot @ Matrix.Diagonal((*scale, 1.0))


@pytest.mark.parametrize("scaled", [False, True], ids=["rigid", "scaled"])
@pytest.mark.parametrize("parented", [False, True], ids=["unparented", "parented"])
def test_armature_and_mesh_with_their_own_transforms(bpy, scaled, parented):
    s_mesh = (1.5, 0.6, 1.1) if scaled else (1, 1, 1)
    s_arm = (0.8, 1.3, 1.0) if scaled else (1, 1, 1)
    arm, mesh = two_bone_cylinder(
        bpy,
        mesh_matrix=_matrix((1, -2, 0.5), (30, -20, 65), s_mesh),
        arm_matrix=_matrix((-1, 0.5, 2), (-40, 15, 10), s_arm),
    )
    if parented:
        world = mesh.matrix_world.copy()
        mesh.parent = arm
        mesh.matrix_world = world
    set_pose(arm, "b0", quaternion=axis_angle((0, 0, 1), 30))
    set_pose(arm, "b1", quaternion=axis_angle((1, 1, 0), 110), scale=(1.0, 1.2, 0.9))
    check_against_blender(bpy, mesh, f"object transforms ({'scaled' if scaled else 'rigid'}, "
                                     f"{'parented' if parented else 'unparented'})")


@pytest.mark.parametrize(
    "filename, frames",
    [("RiggedSimple.gltf", (1, 15, 28, 40)), ("RiggedFigure.gltf", (1, 8, 16, 24))],
)
def test_real_gltf_characters(bpy, gltf_character, filename, frames):
    assert bpy.ops.wm.open_mainfile(filepath=str(gltf_character(filename))) == {"FINISHED"}
    skinned = [o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    assert skinned, f"{filename}: no skinned mesh imported"
    scene = bpy.context.scene
    moved_somewhere = False
    for frame in frames:
        scene.frame_set(frame)
        for mesh in skinned:
            check_against_blender(bpy, mesh, f"{filename} {mesh.name} frame {frame}", min_motion=0.0)
            from dqskin.blender import skinning  # the same with the depsgraph passed in

            depsgraph = bpy.context.evaluated_depsgraph_get()
            ours = skinning.skin(mesh, "dqs", depsgraph=depsgraph)
            assert max_error(ours, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE
            moved = np.linalg.norm(blender_result(bpy, mesh, "lbs") - rest_co(mesh), axis=1).max()
            moved_somewhere |= moved > 1e-2 * rest_diagonal(mesh)
    assert moved_somewhere, f"{filename}: the animation never moved the mesh"


def test_rest_position_switch_is_respected(bpy):
    """Armature data set to Rest Position: Blender shows the rest shape; so do we."""
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    arm.data.pose_position = "REST"
    bpy.context.view_layer.update()
    for method in ("lbs", "dqs"):
        reference = blender_result(bpy, mesh, method)
        np.testing.assert_allclose(reference, rest_co(mesh), atol=1e-6)
        assert max_error(skinning.skin(mesh, method), reference, rest_diagonal(mesh)) <= TOLERANCE


def test_zero_scale_bone_collapses_like_blender(bpy):
    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 30), scale=(0.0, 0.0, 0.0))
    check_against_blender(bpy, mesh, "zero-scale bone")


def test_unweighted_vertices_stay_at_rest(bpy):
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    top = np.nonzero(rest_co(mesh)[:, 1] > 1.7)[0].tolist()
    for name in ("b0", "b1"):
        mesh.vertex_groups[name].remove(top)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    check_against_blender(bpy, mesh, "unweighted vertices")
    for method in ("lbs", "dqs"):
        np.testing.assert_array_equal(skinning.skin(mesh, method)[top], rest_co(mesh)[top])


def test_blend_factor_zero_is_lbs_and_one_is_dqs(bpy):
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((0, 1, 0), 150))
    group = mesh.vertex_groups.new(name="factor")
    n = len(mesh.data.vertices)
    group.add(list(range(n)), 0.0, "REPLACE")
    lbs = skinning.skin(mesh, "lbs")
    dqs = skinning.skin(mesh, "dqs")
    np.testing.assert_allclose(skinning.skin(mesh, "blend", blend_group="factor"), lbs, atol=1e-6)
    group.add(list(range(n)), 1.0, "REPLACE")
    np.testing.assert_allclose(skinning.skin(mesh, "blend", blend_group="factor"), dqs, atol=1e-6)
    with pytest.raises(skinning.SkinningError, match="Mesh.*blend"):
        skinning.skin(mesh, "blend")  # no group given, no add-on settings with one


@pytest.mark.parametrize("factor_of", ["half", "gradient"])
def test_blend_factor_between_zero_and_one_is_the_core_blend(bpy, factor_of):
    """A per-vertex factor strictly inside (0, 1): the bridge's "blend" is the core's blend of
    the same bind, points and matrices, and lies strictly between LBS and DQS."""
    from dqskin.blender import armature, bind, skinning
    from dqskin.core import skinning as core

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((0, 1, 0), 150))
    bpy.context.view_layer.update()
    rest = rest_co(mesh)
    n = len(rest)
    if factor_of == "half":
        factor = np.full(n, 0.5, dtype=np.float32)
    else:
        factor = (0.1 + 0.8 * rest[:, 1] / rest[:, 1].max()).astype(np.float32)
    group = mesh.vertex_groups.new(name="factor")
    for value in np.unique(factor):
        group.add(np.nonzero(factor == value)[0].tolist(), float(value), "REPLACE")
    ours = skinning.skin(mesh, "blend", blend_group="factor")

    b = bind.read_bind(mesh)
    np.testing.assert_array_equal(b.group_weight("factor"), factor)
    layout = core.SkinLayout.from_weights(b.indices, b.weights, len(b.bone_names))
    depsgraph = bpy.context.evaluated_depsgraph_get()
    deform, rest_mats = armature.deform_matrices(arm, mesh, b.bone_names, depsgraph, "mesh")
    expected, _ = core.blend(layout, rest, deform, rest_mats, factor)
    np.testing.assert_allclose(ours, expected, atol=1e-6)
    lbs, dqs = skinning.skin(mesh, "lbs"), skinning.skin(mesh, "dqs")
    moved = np.linalg.norm(dqs - lbs, axis=1) > 1e-3  # where the methods differ at all
    assert moved.sum() > 10
    assert (np.linalg.norm(ours - lbs, axis=1)[moved] > 1e-4).all()
    assert (np.linalg.norm(ours - dqs, axis=1)[moved] > 1e-4).all()


# --- the modifier's input and settings ------------------------------------------------------
def _add_shape_keys(mesh):
    rest = rest_co(mesh)
    mesh.shape_key_add(name="Basis")
    bulge = mesh.shape_key_add(name="bulge", from_mix=False)
    co = rest.copy()
    co[:, [0, 2]] *= (1.0 + 0.4 * np.sin(np.pi * rest[:, 1] / 2.0))[:, None]
    bulge.data.foreach_set("co", co.ravel())
    bulge.value = 0.8
    shift = mesh.shape_key_add(name="shift", from_mix=False)
    shift.relative_key = bulge
    co2 = co + np.array([0.2, 0.0, 0.1], dtype=np.float32)
    shift.data.foreach_set("co", co2.ravel())
    shift.value = 0.6
    half = mesh.vertex_groups.new(name="half")
    half.add(np.nonzero(rest[:, 1] > 1.0)[0].tolist(), 0.7, "REPLACE")
    shift.vertex_group = "half"
    muted = mesh.shape_key_add(name="muted", from_mix=False)
    muted.data.foreach_set("co", (rest * 3).ravel())
    muted.value = 1.0
    muted.mute = True
    return rest


def test_rest_positions_are_the_shape_key_mix(bpy):
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    rest = _add_shape_keys(mesh)
    mod = armature_modifier(mesh)
    mod.show_viewport = False  # Blender's mesh before the modifier
    expected = skinning.evaluated_positions(mesh)
    ours = skinning.rest_positions(mesh)
    assert np.abs(ours - rest).max() > 0.1  # the keys do move it
    np.testing.assert_allclose(ours, expected, atol=1e-6)


@pytest.mark.parametrize("preserve, shown", [(False, True), (True, True), (True, False), (False, False)])
def test_armature_modifier_result_restores_the_settings(bpy, preserve, shown):
    """The reference sets Preserve Volume per method and shows the modifier, then puts both
    back exactly; LBS and DQS differ, and the viewport result is the user's again after."""
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 120))
    mod = armature_modifier(mesh)
    mod.use_deform_preserve_volume, mod.show_viewport = preserve, shown
    lbs = skinning.armature_modifier_result(mesh, "lbs")
    assert (mod.use_deform_preserve_volume, mod.show_viewport) == (preserve, shown)
    dqs = skinning.armature_modifier_result(mesh, "DQS")
    assert (mod.use_deform_preserve_volume, mod.show_viewport) == (preserve, shown)
    assert np.abs(lbs - dqs).max() > 0.05
    assert max_error(skinning.skin(mesh, "lbs"), lbs, rest_diagonal(mesh)) <= TOLERANCE
    assert max_error(skinning.skin(mesh, "dqs"), dqs, rest_diagonal(mesh)) <= TOLERANCE
    user_view = skinning.evaluated_positions(mesh)
    expected = rest_co(mesh) if not shown else (dqs if preserve else lbs)
    np.testing.assert_allclose(user_view, expected, atol=1e-6)
    with pytest.raises(ValueError, match="blend"):
        skinning.armature_modifier_result(mesh, "blend")


def test_shape_keys_are_skinned_like_blender(bpy):
    arm, mesh = two_bone_cylinder(bpy)
    _add_shape_keys(mesh)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0.4), 80))
    check_against_blender(bpy, mesh, "shape keys")


@pytest.mark.parametrize("invert", [False, True])
def test_modifier_vertex_group_mask(bpy, invert):
    arm, mesh = two_bone_cylinder(bpy)
    rest = rest_co(mesh)
    mask = mesh.vertex_groups.new(name="mask")
    for v, y in enumerate(rest[:, 1]):
        if y > 0.3:
            mask.add([v], float(min(1.0, y / 2.0)), "REPLACE")
    mod = armature_modifier(mesh)
    mod.vertex_group = "mask"
    mod.invert_vertex_group = invert
    set_pose(arm, "b0", quaternion=axis_angle((0, 0, 1), 25))
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 70))
    check_against_blender(bpy, mesh, f"vertex-group mask (invert={invert})")


def test_envelopes_accepted_only_when_every_vertex_has_a_bone_group(bpy):
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    armature_modifier(mesh).use_bone_envelopes = True
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 45))
    check_against_blender(bpy, mesh, "envelopes on, every vertex weighted")
    top = np.nonzero(rest_co(mesh)[:, 1] > 1.7)[0].tolist()
    for name in ("b0", "b1"):
        mesh.vertex_groups[name].remove(top)
    with pytest.raises(skinning.SkinningError, match="Mesh.*envelope"):
        skinning.skin(mesh, "dqs")


def test_normals_follow_a_rigidly_moved_mesh(bpy):
    """All vertices on one bone: the mesh moves rigidly and its normals rotate with it."""
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    n = len(mesh.data.vertices)
    mesh.vertex_groups["b0"].add(list(range(n)), 1.0, "REPLACE")
    mesh.vertex_groups["b1"].remove(list(range(n)))
    q = axis_angle((1, 2, 3), 70)
    set_pose(arm, "b0", quaternion=q)
    bpy.context.view_layer.update()
    from mathutils import Quaternion

    rot = np.array(Quaternion(q).to_matrix())
    normals = np.empty(n * 3, dtype=np.float32)
    mesh.data.vertex_normals.foreach_get("vector", normals)
    expected = normals.reshape(-1, 3) @ rot.T
    for method in ("lbs", "dqs"):
        ours = skinning.skin_normals(mesh, method)
        assert ours.shape == (n, 3) and ours.dtype == np.float32
        np.testing.assert_allclose(ours, expected, atol=1e-5)


def _evaluated_normals(bpy, obj):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        normals = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertex_normals.foreach_get("vector", normals)
    finally:
        evaluated.to_mesh_clear()
    return normals.reshape(-1, 3)


def test_rest_normals_of_the_shape_key_mix_are_blenders(bpy):
    """Keys move the vertices: the rest normals are Blender's for the key mix, computed in one
    reused scratch mesh (not a mesh made and deleted per frame)."""
    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    _add_shape_keys(mesh)
    skinner = skinning.Skinner(mesh, "lbs")
    _, normals = skinner.evaluate_normals()  # rest pose: the rest normals themselves
    meshes = set(bpy.data.meshes)
    assert skinning.NORMALS_SCRATCH_NAME in bpy.data.meshes
    mesh.data.shape_keys.key_blocks["bulge"].value = 0.3
    _, moved = skinner.evaluate_normals()
    assert set(bpy.data.meshes) == meshes  # the same scratch mesh, reused
    armature_modifier(mesh).show_viewport = False  # Blender's mesh before the modifier
    np.testing.assert_allclose(moved, _evaluated_normals(bpy, mesh), atol=1e-6)
    assert np.abs(moved - normals).max() > 1e-3
    skinning.release_normals_scratch()
    assert skinning.NORMALS_SCRATCH_NAME not in bpy.data.meshes


def test_shape_key_positions_are_kept_between_frames(bpy, monkeypatch):
    """Key values are read every frame; the key blocks' positions only when they may have
    changed: after the Mesh was updated (a key value, a key's positions, Edit Mode), never for a
    pose change alone."""
    from dqskin.blender import mesh_io, skinning

    arm, mesh = two_bone_cylinder(bpy)
    _add_shape_keys(mesh)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0.4), 80))
    reads = []
    original = mesh_io._read_key
    monkeypatch.setattr(mesh_io, "_read_key", lambda block, n: reads.append(block.name) or original(block, n))
    skinner = skinning.Skinner(mesh, "dqs")
    skinner.evaluate()
    first = len(reads)
    assert first >= 3
    key = mesh.data.shape_keys
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0.4), 70))  # a pose change: no block re-read
    result = skinner.evaluate()
    assert len(reads) == first
    assert max_error(result, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE
    key.key_blocks["bulge"].value = 0.3  # a value: read every frame
    result = skinner.evaluate()
    assert max_error(result, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE
    bpy.context.view_layer.objects.active = mesh
    bpy.ops.object.mode_set(mode="EDIT")  # where key positions get edited
    with pytest.raises(skinning.SkinningError, match="Edit Mode"):
        skinner.evaluate()  # the live preview tries (and pauses) while in Edit Mode
    bpy.ops.object.mode_set(mode="OBJECT")
    block = key.key_blocks["bulge"]
    co = np.empty(len(block.data) * 3, dtype=np.float32)
    block.data.foreach_get("co", co)
    block.data.foreach_set("co", (co * 1.1).ravel())
    seen = len(reads)
    result = skinner.evaluate()  # the Mesh was updated: keys re-read
    assert len(reads) > seen
    assert max_error(result, blender_result(bpy, mesh, "dqs"), rest_diagonal(mesh)) <= TOLERANCE


def test_skinner_rebinds_when_weights_change_and_logs_it(bpy, caplog):
    import logging

    from dqskin.blender import skinning

    arm, mesh = two_bone_cylinder(bpy)
    set_pose(arm, "b1", quaternion=axis_angle((1, 0, 0), 60))
    bpy.context.view_layer.update()
    skinner = skinning.Skinner(mesh, "dqs")
    before = skinner.evaluate()
    assert skinner.rebind_count == 1
    skinner.evaluate()
    assert skinner.rebind_count == 1  # nothing changed: no rebind
    bottom = np.nonzero(rest_co(mesh)[:, 1] < 0.6)[0].tolist()
    mesh.vertex_groups["b1"].add(bottom, 1.0, "REPLACE")  # weights only, same groups
    with caplog.at_level(logging.INFO, logger="dqskin.blender.skinning"):
        after = skinner.evaluate()
    assert skinner.rebind_count == 2
    assert "rebinding" in caplog.text and "Mesh" in caplog.text
    assert np.abs(after - before).max() > 0.05
    np.testing.assert_allclose(after, blender_result(bpy, mesh, "dqs"), atol=1e-5 * rest_diagonal(mesh))


@pytest.mark.parametrize("scaled", [False, True], ids=["rigid", "scaled"])
def test_mesh_space_matrices_with_the_core_kernels(bpy, scaled):
    """deform_matrices(space="mesh") + the core kernels on mesh-local points: LBS always
    matches the modifier, DQS when the object-space change is rigid (else it must not, which
    is why the Skinner works in armature space then)."""
    from dqskin.blender import armature, bind
    from dqskin.core import skinning as core

    arm, mesh = two_bone_cylinder(
        bpy,
        mesh_matrix=_matrix((1, -2, 0.5), (30, -20, 65), (1.5, 0.6, 1.1) if scaled else (1, 1, 1)),
        arm_matrix=_matrix((-1, 0.5, 2), (-40, 15, 10), (1, 1, 1)),
    )
    set_pose(arm, "b1", quaternion=axis_angle((1, 1, 0), 110))
    bpy.context.view_layer.update()
    assert armature.is_rigid(armature.target_to_armature(arm, mesh)) is not scaled
    b = bind.read_bind(mesh)
    layout = core.SkinLayout.from_weights(b.indices, b.weights, len(b.bone_names))
    deform, rest = armature.deform_matrices(arm, mesh, b.bone_names, space="mesh")
    points = rest_co(mesh)
    diag = rest_diagonal(mesh)
    lbs, _ = core.lbs(layout, points, deform)
    dqs, _ = core.dqs(layout, points, deform, rest)
    assert max_error(lbs, blender_result(bpy, mesh, "lbs"), diag) <= TOLERANCE
    dqs_error = max_error(dqs, blender_result(bpy, mesh, "dqs"), diag)
    if scaled:
        assert dqs_error > 1e-3
    else:
        assert dqs_error <= TOLERANCE


def test_candy_wrapper_numbers_at_180_degrees(bpy):
    """Twist 180°: the LBS middle ring collapses (radius ~0), the DQS one keeps r = 0.5 to
    1e-4, and the closed DQS tube keeps its volume to 1% (measured with trimesh)."""
    trimesh = pytest.importorskip("trimesh")
    from dqskin.blender import skinning

    segments, rings = 32, 41
    verts, quads = cylinder(segments=segments, rings=rings)
    # Close both ends with a centre vertex, so the tube has a volume.
    bottom, top = len(verts), len(verts) + 1
    verts = np.vstack([verts, [(0.0, 0.0, 0.0), (0.0, 2.0, 0.0)]])
    triangles = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    last = (rings - 1) * segments
    for s in range(segments):
        triangles.append((bottom, (s + 1) % segments, s))
        triangles.append((top, last + s, last + (s + 1) % segments))
    triangles = [(a, c, b) for a, b, c in triangles]  # outward normals
    arm = make_armature(
        bpy,
        [("b0", (0, 0, 0), (0, 1, 0), 0.0, None), ("b1", (0, 1, 0), (0, 2, 0), 0.0, "b0", True)],
    )
    mesh = make_mesh(bpy, verts, triangles)
    t = np.clip(verts[:, 1] - 0.5, 0.0, 1.0)
    assign_weights(mesh, ["b0", "b1"], np.tile([[0, 1]], (len(verts), 1)), np.stack([1 - t, t], 1))
    add_armature_modifier(mesh, arm)
    set_pose(arm, "b1", quaternion=axis_angle((0, 1, 0), 180))
    bpy.context.view_layer.update()

    middle = np.isclose(verts[:, 1], 1.0) & (np.arange(len(verts)) < bottom)
    rest_volume = trimesh.Trimesh(verts, triangles, process=False).volume
    assert rest_volume > 1.0
    lbs = skinning.skin(mesh, "lbs")
    dqs = skinning.skin(mesh, "dqs")
    lbs_radius = np.hypot(lbs[middle, 0], lbs[middle, 2]).max()
    dqs_radius = np.hypot(dqs[middle, 0], dqs[middle, 2])
    dqs_volume = trimesh.Trimesh(dqs, triangles, process=False).volume
    lbs_volume = trimesh.Trimesh(lbs, triangles, process=False).volume
    print(f"\ncandy wrapper 180 deg: LBS middle radius {lbs_radius:.2e}, DQS {dqs_radius.min():.6f}"
          f"..{dqs_radius.max():.6f}; volume ratio LBS {lbs_volume / rest_volume:.4f}, "
          f"DQS {dqs_volume / rest_volume:.4f}")
    assert lbs_radius < 1e-4
    np.testing.assert_allclose(dqs_radius, 0.5, atol=1e-4)
    assert abs(dqs_volume / rest_volume - 1.0) < 0.01
    assert lbs_volume / rest_volume < 0.9
    check_against_blender(bpy, mesh, "candy wrapper 180 deg, closed tube")
