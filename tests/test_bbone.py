# SPDX-License-Identifier: GPL-3.0-or-later
"""B-Bones: our virtual-bone expansion plus the unchanged kernels against Blender's own modifier.

Each Blender test builds a real rig (bpy), poses it, and compares ``dqskin.core.skinning.lbs`` /
``dqs`` over the virtual bones of ``dqskin.core.bbone`` (matrices from ``dqskin.blender.bbone``)
with the Armature modifier, Preserve Volume off and on: at most 1e-5 of the rest mesh's
bounding-box diagonal. Each also checks that the B-Bone part matters (the same bind with the
B-Bones treated as plain bones is far off), and that our joint choice equals Blender's own
``PoseBone.bbone_segment_index``. Run with ``-s`` for the measured errors.
"""
import math

import numpy as np
import pytest

from skinning_rigs import (
    TOLERANCE,
    add_armature_modifier,
    assign_weights,
    axis_angle,
    blender_result,
    cylinder,
    make_armature,
    make_mesh,
    max_error,
    rest_diagonal,
)


# --- Blender-free checks of the core ------------------------------------------------------------
def _straight_rig(segments=4, length=2.0, mapping="STRAIGHT"):
    from dqskin.core import bbone

    joints = np.tile(np.eye(4), (segments + 1, 1, 1))
    joints[:, 1, 3] = np.linspace(0.0, length, segments + 1)
    local = np.eye(4)
    return bbone.make_rig([1, segments, 1], np.stack([local] * 3), [1.0, length, 1.0],
                          [None, joints, None], ["STRAIGHT", mapping, "STRAIGHT"])


def test_clamp_segment_index_matches_blenders_rule():
    from dqskin.core.bbone import clamp_segment_index

    index, blend = clamp_segment_index([-0.5, 0.0, 0.3, 0.5, 0.99, 1.0, 2.0], 4)
    assert index.tolist() == [0, 0, 1, 2, 3, 3, 3]
    np.testing.assert_allclose(blend, [0, 0, 0.2, 0, 0.96, 1, 1], atol=1e-6)


def test_curved_equals_straight_on_a_straight_rest_bone():
    from dqskin.core import bbone

    straight = _straight_rig(8)
    curved = _straight_rig(8, mapping="CURVED")
    rng = np.random.default_rng(3)
    points = rng.uniform([-1, -0.5, -1], [1, 2.5, 1], size=(500, 3))
    a = bbone.segment_index(straight, 1, points)
    b = bbone.segment_index(curved, 1, points)
    assert (a[0] == b[0]).all()
    np.testing.assert_allclose(a[1], b[1], atol=1e-5)


def test_expand_bind_splits_in_order_and_keeps_the_total():
    from dqskin.core import bbone

    rig = _straight_rig(4)
    assert rig.virtual_count == 1 + 5 + 1
    indices = np.array([[2, 1, 0], [1, 0, 0], [0, 0, 0]])
    weights = np.array([[0.2, 0.5, 0.3], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    points = np.array([[0, 0.75, 0], [0, 1.0, 0], [0, 0, 0]], float)  # h = 0.375 -> joint 1, blend .5
    vi, vw = bbone.expand_bind(rig, indices, weights, points)
    # vertex 0: bone 2 (virtual 6), then bone 1's joints 1 and 2 (virtual 2, 3), then bone 0
    assert vi[0].tolist() == [6, 2, 3, 0]
    np.testing.assert_allclose(vw[0], [0.2, 0.25, 0.25, 0.3], atol=1e-7)
    # vertex 1 sits on joint 2 exactly: one slot (blend 0 drops the second)
    assert vi[1, 0] == 3 and vw[1].tolist()[1:] == [0.0] * 3
    np.testing.assert_allclose(vw.sum(axis=1), weights.sum(axis=1), atol=1e-6)


def test_expand_bind_equals_a_slot_by_slot_reference():
    """Random binds over plain, Straight and Curved bones against a plain per-slot loop."""
    from dqskin.core import bbone

    rng = np.random.default_rng(7)
    segments = [1, 4, 8, 1, 3]
    local = np.tile(np.eye(4), (5, 1, 1))
    local[:, :3, 3] = rng.normal(size=(5, 3))
    joints = []
    for s in segments:
        j = np.tile(np.eye(4), (s + 1, 1, 1))
        j[:, 1, 3] = np.linspace(0.0, 1.0, s + 1)
        j[:, 0, 3] = 0.2 * np.linspace(0.0, 1.0, s + 1) ** 2  # a curved rest
        joints.append(j if s > 1 else None)
    rig = bbone.make_rig(segments, local, np.ones(5), joints, ["STRAIGHT", "CURVED", "STRAIGHT", "STRAIGHT", "CURVED"])
    n, k = 300, 3
    indices = rng.integers(0, 5, size=(n, k))
    weights = rng.uniform(0, 1, size=(n, k)).astype(np.float32) * (rng.uniform(size=(n, k)) > 0.2)
    points = rng.normal(scale=0.8, size=(n, 3)) + local[indices[:, 0], :3, 3]
    vi, vw = bbone.expand_bind(rig, indices, weights, points)
    for v in range(n):
        want = []
        for b, w in zip(indices[v], weights[v]):
            if w == 0:
                continue
            if segments[b] == 1:
                want.append((rig.first[b], w))
                continue
            i, f = (x[0] for x in bbone.segment_index(rig, b, points[v:v + 1]))
            want += [(rig.first[b] + i, w * (np.float32(1) - f)), (rig.first[b] + i + 1, w * f)]
        want = [(i, w) for i, w in want if w != 0]
        got = [(i, w) for i, w in zip(vi[v], vw[v]) if w != 0]
        assert [i for i, _ in got] == [i for i, _ in want], v
        np.testing.assert_allclose([w for _, w in got], [w for _, w in want], rtol=1e-6)


def test_virtual_matrices_of_a_rest_pose_are_identity():
    from dqskin.core import bbone

    rig = _straight_rig(4)
    deform, rest = bbone.virtual_matrices(rig, np.tile(np.eye(4), (3, 1, 1)), rig.rest_joints)
    np.testing.assert_allclose(deform, np.tile(np.eye(4), (rig.virtual_count, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(rest[1:6, 1, 3], [0.0, 0.5, 1.0, 1.5, 2.0])


# --- against Blender ----------------------------------------------------------------------------
def _rest_co(mesh):
    co = np.empty(len(mesh.data.vertices) * 3, dtype=np.float32)
    mesh.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _affine(m, p):
    return (p.astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)


def ours(bpy, mesh, arm, method, flatten=False, space="armature"):
    """Our skin of ``mesh`` (mesh-local, float32).

    ``space="armature"`` computes as Blender does (points taken to armature space);
    ``"mesh"`` skins in the mesh's own space (valid when the object change is rigid). The joints
    are always chosen from armature-space points. ``flatten``: treat every B-Bone as a plain
    bone (the control: must be far off). Returns (result, rig, armature-space points, bone names).
    """
    from dqskin.blender import armature as _armature
    from dqskin.blender import bbone as bb
    from dqskin.blender.bind import read_bind
    from dqskin.core import bbone as core_bbone
    from dqskin.core import skinning as core

    bpy.context.view_layer.update()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    bind = read_bind(mesh, arm)
    rig = bb.read_rig(arm, bind.bone_names, depsgraph)
    if flatten:
        rig = core_bbone.make_rig(np.ones(rig.bone_count), rig.matrix_local, rig.lengths, [None] * rig.bone_count)
    premat = _armature.target_to_armature(arm, mesh, depsgraph)
    local = _rest_co(mesh)
    points = _affine(premat, local)
    vi, vw = core_bbone.expand_bind(rig, bind.indices, bind.weights, points)
    layout = core.SkinLayout.from_weights(vi, vw, rig.virtual_count)
    deform, rest = bb.deform_matrices(arm, mesh, bind.bone_names, rig, depsgraph, space=space, premat=premat)
    source = points if space == "armature" else local
    if method == "lbs":
        out = core.lbs(layout, source, deform)[0]
    else:
        out = core.dqs(layout, source, deform, rest)[0]
    if space == "armature":
        out = _affine(np.linalg.inv(premat), out)
    return out, rig, points, bind.bone_names


def check(bpy, mesh, arm, label, min_motion=0.05, space="armature"):
    diagonal = rest_diagonal(mesh)
    rest = _rest_co(mesh)
    errors = {}
    for method in ("lbs", "dqs"):
        reference = blender_result(bpy, mesh, method)
        motion = float(np.linalg.norm(reference - rest, axis=1).max()) / diagonal
        assert motion > min_motion, f"{label} {method}: the pose barely moves the mesh ({motion:.3g})"
        result, rig, points, names = ours(bpy, mesh, arm, method, space=space)
        errors[method] = max_error(result, reference, diagonal)
        print(f"max error {label} {method}: {errors[method]:.2e} (motion {motion:.2f})")
        assert errors[method] <= TOLERANCE, (label, method, errors[method])
        flat = max_error(ours(bpy, mesh, arm, method, flatten=True)[0], reference, diagonal)
        assert flat > 100 * TOLERANCE, f"{label} {method}: the B-Bones make no difference ({flat:.2e})"
    check_segment_index(arm, rig, names, points, label)
    return errors


def check_segment_index(arm, rig, names, points, label):
    """Our (index, blend) for every vertex and B-Bone equals PoseBone.bbone_segment_index."""
    from dqskin.core import bbone as core_bbone

    checked = 0
    for b in rig.bbones:
        pb = arm.pose.bones[names[b]]
        index, blend = core_bbone.segment_index(rig, b, points)
        for p, i, f in zip(points, index, blend):
            bi, bf = pb.bbone_segment_index(tuple(map(float, p)))
            # On a joint Blender may pick (i, 1) where we pick (i + 1, 0): the same deformation.
            same = (bi == i and abs(bf - f) < 2e-4) or abs((bi + bf) - (i + f)) < 2e-4
            assert same, (label, names[b], tuple(p), (bi, bf), (int(i), float(f)))
            checked += 1
    assert checked > 0


def _weights_along(verts_u, bone_count, width=0.35):
    """Hat weights over bones 0..n-1 from a vertex's bone coordinate ``u`` (bone i spans [i, i+1])."""
    centres = np.arange(bone_count) + 0.5
    w = np.clip(1.0 - np.abs(verts_u[:, None] - centres[None, :]) / (0.5 + width), 0.0, None)
    w[:, 0] = np.where(verts_u < 0.5, 1.0, w[:, 0])
    w[:, -1] = np.where(verts_u > bone_count - 0.5, 1.0, w[:, -1])
    return w


def _assign_dense(mesh, names, w, shuffle_seed=None):
    order = np.argsort(-w, axis=1, kind="stable")  # heaviest first: DQS's first bone
    if shuffle_seed is not None:
        rng = np.random.default_rng(shuffle_seed)
        order = np.array([rng.permutation(row) for row in order])
    indices = order
    weights = np.take_along_axis(w, order, axis=1)
    assign_weights(mesh, names, indices, weights)


def single_bbone(bpy, segments):
    """Plain root, a B-Bone in the middle (automatic handles: root and tip), plain tip bone."""
    arm = make_armature(bpy, [
        ("root", (0, -1, 0), (0, 0, 0), 0.0, None),
        ("bb", (0, 0, 0), (0, 2, 0), 0.0, "root", True),
        ("tip", (0, 2, 0), (0, 3, 0), 0.0, "bb", True),
    ])
    bone = arm.data.bones["bb"]
    bone.bbone_segments = segments
    bone.bbone_easein, bone.bbone_easeout = 1.3, 0.6  # rest ease: a non-uniform rest curve
    bone.bbone_handle_use_scale_start = (True, False, True)
    verts, faces = cylinder(radius=0.3, length=4.0, segments=10, rings=4 * segments + 9, axis_offset=(0, -1, 0))
    mesh = make_mesh(bpy, verts, faces)
    _assign_dense(mesh, ["root", "bb", "tip"], _weights_along(verts[:, 1] + 1.0, 3), shuffle_seed=5)
    add_armature_modifier(mesh, arm)
    return arm, mesh


def _pose_bbone(arm, *, bend=True, ease=True, roll=True, curve=True, scale=True):
    pb = arm.pose.bones
    if bend:
        pb["root"].rotation_quaternion = axis_angle((0, 0, 1), 25)
        pb["tip"].rotation_quaternion = axis_angle((1, 0, 0.3), 70)
        pb["bb"].rotation_quaternion = axis_angle((0, 1, 0), 30)
    b = pb["bb"]
    if ease:
        b.bbone_easein, b.bbone_easeout = 0.8, -0.4
    if roll:
        b.bbone_rollin, b.bbone_rollout = math.radians(40), math.radians(-75)
    if curve:
        b.bbone_curveinx, b.bbone_curveinz, b.bbone_curveoutx, b.bbone_curveoutz = 0.4, -0.2, -0.3, 0.5
    if scale:
        b.bbone_scalein, b.bbone_scaleout = (1.6, 1.3, 0.7), (0.6, 0.8, 1.4)
        pb["root"].scale = (1.2, 1.0, 0.9)


@pytest.mark.parametrize("segments", [4, 8])
@pytest.mark.parametrize("pose", ["bend", "ease", "roll", "curve", "scale", "all"])
def test_single_bbone(bpy, segments, pose):
    arm, mesh = single_bbone(bpy, segments)
    flags = dict(bend=False, ease=False, roll=False, curve=False, scale=False)
    if pose == "all":
        flags = {}
    else:
        flags[pose] = True
        flags["bend"] = flags["bend"] or pose in ("ease", "roll")  # ease/roll act on a curved bone
    _pose_bbone(arm, **flags)
    check(bpy, mesh, arm, f"single S={segments} {pose}", min_motion=0.01)


def arc_chain(bpy, mapping, bones=3, segments=6, radius=2.0):
    """A connected B-Bone chain on a quarter circle (rest curve from the automatic handles)."""
    angles = np.linspace(0.0, math.pi / 2, bones + 1)
    pts = [(radius * (1 - math.cos(a)), radius * math.sin(a), 0.0) for a in angles]
    spec = []
    for i in range(bones):
        spec.append((f"a{i}", pts[i], pts[i + 1], 0.0, f"a{i - 1}" if i else None, bool(i)))
    arm = make_armature(bpy, spec, name="Arc")
    for i in range(bones):
        bone = arm.data.bones[f"a{i}"]
        bone.bbone_segments = segments
        bone.bbone_mapping_mode = mapping
    bone = arm.data.bones["a0"]
    bone.bbone_curveinx = 0.3  # rest curvature at the free head too
    # A tube around the arc, wider than the bone spacing so Curved and Straight differ.
    rings, around, tube = 12 * bones + 1, 10, 0.45
    verts = []
    us = []
    for r in range(rings):
        a = (math.pi / 2) * r / (rings - 1)
        centre = np.array([radius * (1 - math.cos(a)), radius * math.sin(a), 0.0])
        outward = np.array([-math.cos(a), math.sin(a), 0.0])  # away from the arc's centre (radius, 0)
        outward = -outward
        for k in range(around):
            t = 2 * math.pi * k / around
            verts.append(centre + tube * (math.cos(t) * outward + math.sin(t) * np.array([0, 0, 1.0])))
            us.append(bones * r / (rings - 1))
    verts = np.array(verts)
    faces = []
    for r in range(rings - 1):
        for k in range(around):
            a, b = r * around + k, r * around + (k + 1) % around
            faces.append((a, b, b + around, a + around))
    mesh = make_mesh(bpy, verts, faces, name="ArcMesh")
    _assign_dense(mesh, [f"a{i}" for i in range(bones)], _weights_along(np.array(us), bones, width=0.2))
    add_armature_modifier(mesh, arm)
    return arm, mesh


@pytest.mark.parametrize("mapping", ["STRAIGHT", "CURVED"])
def test_bbone_chain(bpy, mapping):
    arm, mesh = arc_chain(bpy, mapping)
    pb = arm.pose.bones
    pb["a0"].rotation_quaternion = axis_angle((0, 0, 1), -20)
    pb["a1"].rotation_quaternion = axis_angle((1, 0, 1), 35)
    pb["a2"].rotation_quaternion = axis_angle((0, 1, 1), -50)
    pb["a1"].bbone_easein, pb["a1"].bbone_curveoutz = 0.5, 0.3
    pb["a2"].bbone_scaleout = (1.3, 1.2, 0.8)
    check(bpy, mesh, arm, f"arc chain {mapping}")


def test_curved_mapping_differs_from_straight(bpy):
    """The control for the chain test: on a curved rest chain the two modes pick other joints."""
    from dqskin.core import bbone as core_bbone

    results = {}
    for mapping in ("STRAIGHT", "CURVED"):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        arm, mesh = arc_chain(bpy, mapping)
        _, rig, points, _ = ours(bpy, mesh, arm, "lbs")
        results[mapping] = core_bbone.segment_index(rig, 1, points)
    index_s, blend_s = results["STRAIGHT"]
    index_c, blend_c = results["CURVED"]
    assert np.abs((index_s + blend_s) - (index_c + blend_c)).max() > 0.1


@pytest.mark.parametrize("handle_type", ["ABSOLUTE", "RELATIVE", "TANGENT"])
def test_bbone_custom_handles(bpy, handle_type):
    arm = make_armature(bpy, [
        ("bb", (0, 0, 0), (0, 2, 0), 0.0, None),
        ("start", (0.3, -0.6, 0), (0.1, 0.1, 0.2), 0.0, None),
        ("end", (-0.2, 1.8, 0.1), (0.3, 2.7, -0.2), 0.0, None),
    ])
    data = arm.data
    for name in ("start", "end"):
        data.bones[name].use_deform = False
    bone = data.bones["bb"]
    bone.bbone_segments = 8
    bone.bbone_handle_type_start = bone.bbone_handle_type_end = handle_type
    bone.bbone_custom_handle_start = data.bones["start"]
    bone.bbone_custom_handle_end = data.bones["end"]
    bone.bbone_handle_use_scale_start = (True, True, False)
    bone.bbone_handle_use_scale_end = (False, True, True)
    bone.bbone_handle_use_ease_start = bone.bbone_handle_use_ease_end = True
    verts, faces = cylinder(radius=0.3, length=2.6, segments=10, rings=41, axis_offset=(0, -0.3, 0))
    mesh = make_mesh(bpy, verts, faces)
    assign_weights(mesh, ["bb"], np.zeros((len(verts), 1), int), np.ones((len(verts), 1)))
    add_armature_modifier(mesh, arm)
    pb = arm.pose.bones
    pb["start"].location = (0.3, 0.0, 0.4)
    pb["start"].rotation_quaternion = axis_angle((1, 0, 0), 40)
    pb["start"].scale = (1.5, 1.3, 1.0)
    pb["end"].location = (-0.5, 0.2, 0.0)
    pb["end"].rotation_quaternion = axis_angle((0, 0, 1), -60)
    pb["end"].scale = (1.0, 0.7, 1.4)
    pb["bb"].bbone_easeout = 0.5
    check(bpy, mesh, arm, f"handles {handle_type}", min_motion=0.02)


# --- Rigify's human: the rig and its poses for tests/test_production.py, which matches it through
# dqskin.skin() against Blender's modifier in every run (generating the rig takes 13-50 s) -----------


def rigify_human(bpy):
    """Rigify's generated human and a body of capped tubes around its deforming bones, with
    Blender's automatic weights."""
    import addon_utils
    import bmesh
    from mathutils import Matrix

    addon_utils.enable("rigify", default_set=True)  # default_set: registers the rig types' parameters
    bpy.ops.object.armature_human_metarig_add()
    assert bpy.ops.pose.rigify_generate() == {"FINISHED"}
    rig = bpy.context.object
    bm = bmesh.new()
    for bone in rig.data.bones:
        if not bone.use_deform or bone.length < 0.03:
            continue
        r = max(0.02, min(0.08, bone.length * 0.3))
        place = bone.matrix_local @ Matrix.Translation((0, bone.length / 2, 0)) @ Matrix.Rotation(-math.pi / 2, 4, "X")
        bmesh.ops.create_cone(bm, cap_ends=True, segments=6, radius1=r, radius2=r, depth=bone.length * 1.1,
                              matrix=rig.matrix_world @ place)
    data = bpy.data.meshes.new("Body")
    bm.to_mesh(data)
    bm.free()
    body = bpy.data.objects.new("Body", data)
    bpy.context.scene.collection.objects.link(body)
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.object.select_all(action="DESELECT")
    body.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig
    assert bpy.ops.object.parent_set(type="ARMATURE_AUTO") == {"FINISHED"}
    return rig, body


def _pose_rigify(rig, seed, amount):
    rng = np.random.default_rng(seed)
    pbs = rig.pose.bones
    for pb in pbs:
        if pb.name.startswith("tweak_") or pb.name.endswith("_fk") or "_fk." in pb.name:
            pb.rotation_mode = "QUATERNION"
            axis = rng.normal(size=3)
            pb.rotation_quaternion = axis_angle(axis, amount * rng.uniform(0.3, 1.0))
            if pb.name.startswith("tweak_"):
                pb.location = rng.normal(scale=0.01 * amount / 30, size=3)
                pb.scale = rng.uniform(0.8, 1.25, size=3)
    for pb in pbs:  # B-Bone values on the deforming B-Bones themselves
        if pb.name.startswith("DEF-") and pb.bone.bbone_segments > 1:
            pb.bbone_easein, pb.bbone_easeout = rng.uniform(-0.5, 1.0, size=2)
            pb.bbone_curveinx, pb.bbone_curveoutz = rng.uniform(-0.05, 0.05, size=2)
            pb.bbone_rollin = rng.uniform(-0.5, 0.5)
            pb.bbone_scaleout = rng.uniform(0.8, 1.2, size=3)


def test_joint_order_decides_dqs_sign_flips(bpy):
    """Blender adds joint ``index`` before ``index + 1``; with the running-sum sign rule the
    order matters once a B-Bone's adjacent joints are more than 180 degrees apart (roll in/out
    150 / -150 over 2 segments, after the root's twist). Ours matches; swapping each joint pair
    does not."""
    from dqskin.blender import bbone as bb
    from dqskin.blender.bind import read_bind
    from dqskin.core import bbone as core_bbone
    from dqskin.core import skinning as core

    arm, mesh = single_bbone(bpy, 2)
    pb = arm.pose.bones
    pb["root"].rotation_quaternion = axis_angle((0, 1, 0), 100)
    pb["bb"].rotation_quaternion = axis_angle((0, 1, 0), -100)
    pb["bb"].bbone_rollin, pb["bb"].bbone_rollout = math.radians(150), math.radians(-150)
    errors = check(bpy, mesh, arm, "joint order", min_motion=0.01)
    assert errors["dqs"] <= TOLERANCE

    reference = blender_result(bpy, mesh, "dqs")
    _, rig, points, names = ours(bpy, mesh, arm, "dqs")
    bind = read_bind(mesh, arm)
    vi, vw = core_bbone.expand_bind(rig, bind.indices, bind.weights, points)
    pair = (vi[:, 1:] == vi[:, :-1] + 1) & (rig.owner[vi[:, 1:]] == rig.owner[vi[:, :-1]]) & (vw[:, 1:] > 0)
    pair &= rig.segments[rig.owner[vi[:, :-1]]] > 1
    rows, slots = np.nonzero(pair)
    vi[rows, slots], vi[rows, slots + 1] = vi[rows, slots + 1], vi[rows, slots].copy()
    vw[rows, slots], vw[rows, slots + 1] = vw[rows, slots + 1], vw[rows, slots].copy()
    layout = core.SkinLayout.from_weights(vi, vw, rig.virtual_count)
    deform, rest = bb.deform_matrices(arm, mesh, names, rig, space="armature")
    swapped = core.dqs(layout, points, deform, rest)[0]  # mesh and armature share one space here
    assert max_error(swapped, reference, rest_diagonal(mesh)) > 1000 * TOLERANCE


@pytest.mark.parametrize("case", ["rigid objects, mesh space", "scaled armature, armature space"])
def test_object_transforms(bpy, case):
    """Joints are chosen in armature space; the skin runs in the mesh's space when that is rigid."""
    from mathutils import Euler, Matrix

    arm, mesh = single_bbone(bpy, 6)
    if case.startswith("rigid"):
        arm.matrix_world = Matrix.Translation((0.5, -1, 2)) @ Euler((0.3, -0.2, 0.9)).to_matrix().to_4x4()
        mesh.matrix_world = Matrix.Translation((-1, 0.2, 0.1)) @ Euler((-0.5, 0.4, 0.1)).to_matrix().to_4x4()
        space = "mesh"
    else:
        arm.matrix_world = Matrix.Diagonal((1.5, 0.8, 1.2, 1.0)) @ Euler((0.2, 0.1, -0.4)).to_matrix().to_4x4()
        space = "armature"
    _pose_bbone(arm)
    check(bpy, mesh, arm, case, space=space)
