# SPDX-License-Identifier: GPL-3.0-or-later
"""Tests of dqskin.core.skinning: pure numpy, no bpy.

The reference below is written independently of the kernels, straight from the formulas in
``/work/shared/notes/formulas.md`` (Blender's Armature modifier): one vertex at a time, float64,
plain matrices and quaternion products. The vectorised float32 kernels must agree with it to
1e-5 of the mesh's bounding-box diagonal, Blender's own tolerance in the bpy reference tests.
"""
import numpy as np
import pytest
import trimesh

from dqskin.core import kernels, motor
from dqskin.core import skinning as sk
from dqskin.core.dquat import bone_dual_quats
from dqskin.core.threads import ThreadChooser

TOL = 1e-5  # × bounding-box diagonal


# ------------------------------------------------------------------------------------------------
# Independent reference (slow, per vertex)
# ------------------------------------------------------------------------------------------------


def qmul(a, b):
    w1, v1 = a[0], a[1:]
    w2, v2 = b[0], b[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def qconj(q):
    return np.concatenate([[q[0]], -q[1:]])


def rotate(q, x):
    """Rotate x by the unit quaternion q: vec(q (0, x) q*)."""
    return qmul(qmul(q, np.concatenate([[0.0], x])), qconj(q))[1:]


def unit_or_zero(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-17 else np.zeros_like(v)


def quat_of_rotation(r):
    """Shepperd's method on the largest of 4w², 4x², 4y², 4z²; then w ≥ 0. Degenerate -> identity."""
    r = np.column_stack([unit_or_zero(r[:, c]) for c in range(3)])
    if abs(np.linalg.det(r)) < 1e-9:
        return np.array([1.0, 0, 0, 0])
    tr = np.trace(r)
    cands = [1 + tr, 1 + 2 * r[0, 0] - tr, 1 + 2 * r[1, 1] - tr, 1 + 2 * r[2, 2] - tr]
    i = int(np.argmax(cands))
    s = np.sqrt(cands[i]) * 2
    if i == 0:
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif i == 1:
        q = [(r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif i == 2:
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s]
    else:
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rot_of_quat(q):
    m = np.empty((3, 3))
    for c in range(3):
        m[:, c] = rotate(q, np.eye(3)[c])
    return m


def ref_bone(chan, basemat):
    """formulas.md, 'DQS, per bone': (q, dual, scale matrix or None)."""
    base_rs = chan @ basemat
    m3 = chan[:3, :3]
    cols = np.linalg.norm(base_rs[:3, :3], axis=0)
    orthonormal = np.all(np.abs(m3.T @ m3 - np.eye(3)) <= 1e-5)
    scale = None
    if not orthonormal or np.linalg.det(chan) < 0 or np.sum((cols - 1) ** 2) > 1e-8:
        x, y = base_rs[:3, 0], base_rs[:3, 1]
        y = unit_or_zero(y)
        z = unit_or_zero(np.cross(x, y))
        x = np.cross(y, z)
        base_r = np.eye(4)
        base_r[:3, :3] = rot_of_quat(quat_of_rotation(np.column_stack([x, y, z])))
        base_r[:3, 3] = base_rs[:3, 3]
        r = base_r @ np.linalg.inv(basemat)
        s = np.linalg.inv(base_r) @ base_rs
        scale = basemat @ s @ np.linalg.inv(basemat)
    else:
        r = chan
    q = quat_of_rotation(r[:3, :3])
    dual = 0.5 * qmul(np.concatenate([[0.0], r[:3, 3]]), q)
    return q, dual, scale


def ref_skin(indices, weights, points, deform, rest, normals=None):
    """(lbs_points, dqs_points, lbs_normals, dqs_normals), one vertex at a time."""
    bones = [ref_bone(deform[b], rest[b]) for b in range(len(deform))]
    n = len(points)
    out_l, out_d = points.astype(float).copy(), points.astype(float).copy()
    nrm_l = None if normals is None else normals.astype(float).copy()
    nrm_d = None if normals is None else normals.astype(float).copy()
    for i in range(n):
        p = points[i].astype(float)
        total = float(np.sum(weights[i].astype(float)))
        if total <= 1e-4:
            continue
        # LBS
        acc = np.zeros(3)
        amat = np.zeros((3, 3))
        for b, w in zip(indices[i], weights[i].astype(float)):
            if w == 0:
                continue
            acc += w * ((deform[b] @ np.append(p, 1.0))[:3] - p)
            amat += w * deform[b][:3, :3]
        out_l[i] = p + acc / total
        # DQS
        sq, sd, ss = np.zeros(4), np.zeros(4), np.zeros((3, 3))
        for b, w in zip(indices[i], weights[i].astype(float)):
            if w == 0:
                continue
            q, d, scale = bones[b]
            if scale is not None:
                dst = (scale @ np.append(p, 1.0))[:3] - p
                d = d + 0.5 * qmul(q, np.concatenate([[0.0], dst]))
                ss += w * scale[:3, :3]
            else:
                ss += w * np.eye(3)
            sign = -1.0 if q @ sq < 0 else 1.0
            sq += sign * w * q
            sd += sign * w * d
        sq, sd = sq / total, sd / total
        qn, dn = sq / np.linalg.norm(sq), sd / np.linalg.norm(sq)
        out_d[i] = rotate(qn, p) + 2 * qmul(dn, qconj(qn))[1:]
        if normals is not None:
            # Inverse transpose, oriented like the deformed faces' winding (det · A⁻ᵀ = cofactor).
            a = amat / total
            nl = np.sign(np.linalg.det(a)) * np.linalg.inv(a).T @ normals[i]
            nrm_l[i] = nl / np.linalg.norm(nl)
            s_blend = ss / total
            nd = rotate(qn, np.sign(np.linalg.det(s_blend)) * np.linalg.inv(s_blend).T @ normals[i])
            nrm_d[i] = nd / np.linalg.norm(nd)
    return out_l, out_d, nrm_l, nrm_d


# ------------------------------------------------------------------------------------------------
# Rigs
# ------------------------------------------------------------------------------------------------


def random_rotation(rng):
    q = rng.normal(size=4)
    return rot_of_quat(q / np.linalg.norm(q))


def rigid(rot, t):
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


def random_rig(rng, bones=12, n=300, k=11, scaled=(), zero_scaled=(), sheared=(), mirrored=()):
    """Rest matrices rigid (like bone.matrix_local); deform = pose · rest⁻¹ with pose = rigid · local scale."""
    rest = np.stack([rigid(random_rotation(rng), rng.uniform(-1, 1, 3)) for _ in range(bones)])
    deform = np.empty_like(rest)
    for b in range(bones):
        pose = rigid(random_rotation(rng), rng.uniform(-1, 1, 3))
        local = np.eye(4)
        if b in scaled:
            local[:3, :3] = np.diag(rng.uniform(0.4, 2.0, 3))
        if b in sheared:
            local[0, 1] = 0.3
            local[2, 0] = -0.2
        if b in zero_scaled:
            local[:3, :3] = 0.0
        if b in mirrored:
            local[0, :3] *= -1.0  # negative scale along X: det < 0 takes the scale branch
        deform[b] = pose @ local @ np.linalg.inv(rest[b])
    points = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3))
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    indices = np.stack([rng.choice(bones, size=k, replace=False) for _ in range(n)]).astype(np.int32)
    weights = rng.uniform(0, 1, (n, k)).astype(np.float32)
    weights[rng.uniform(size=(n, k)) < 0.4] = 0.0  # unused slots anywhere, not only at the end
    weights[:5] = 0.0  # unweighted vertices stay put
    weights[5] = [3e-5] + [0.0] * (k - 1)  # total weight ≤ 1e-4 stays put too
    if k >= 3:
        weights[6, 0] = 0.0
        weights[6, 1:3] = [0.2, 0.9]  # first slot unused: the first used one enters positive
    return indices, weights, points, normals, deform, rest


def diagonal(points):
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def assert_close_positions(ours, ref, points, label):
    err = np.abs(ours.astype(float) - ref).max()
    assert err <= TOL * diagonal(points), f"{label}: max error {err:.3g} > {TOL} × diagonal"


# ------------------------------------------------------------------------------------------------
# Agreement with the reference on random rigs
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "seed, options",
    [
        (1, dict()),
        (2, dict(scaled=(0, 3, 7))),
        (3, dict(scaled=(1, 2), sheared=(4,))),
        (4, dict(k=4, bones=6, scaled=(5,))),
        (5, dict(k=1, bones=3, scaled=(1,), sheared=(2,))),
        (6, dict(k=5, scaled=(1,), mirrored=(3, 8))),
    ],
    ids=["rigid-k11", "scaled-k11", "scaled-sheared-k11", "scaled-k4", "one-influence-scaled", "mirrored-k5"],
)
def test_random_rigs_match_reference(seed, options):
    rng = np.random.default_rng(seed)
    indices, weights, points, normals, deform, rest = random_rig(rng, **options)
    layout = sk.SkinLayout.from_weights(indices, weights, len(deform))
    ref_l, ref_d, ref_nl, ref_nd = ref_skin(indices, weights, points, deform, rest, normals)

    pl, nl = sk.lbs(layout, points, deform, normals)
    pd, nd = sk.dqs(layout, points, deform, rest, normals)
    assert pl.dtype == pd.dtype == nl.dtype == nd.dtype == np.float32
    assert_close_positions(pl, ref_l, points, "LBS")
    assert_close_positions(pd, ref_d, points, "DQS")
    assert np.abs(nl - ref_nl).max() < 1e-4
    assert np.abs(nd - ref_nd).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(nd, axis=1), 1.0, atol=1e-5)
    # Unweighted (and ≤ 1e-4) vertices are exactly at rest.
    assert np.array_equal(pd[:6], points[:6]) and np.array_equal(pl[:6], points[:6])
    assert np.array_equal(nd[:6], normals[:6])
    # The skin really moved the others (the comparison is not trivially passing).
    assert np.abs(pd[6:] - points[6:]).max() > 0.1


def test_scale_branch_is_taken_and_not_dropped():
    rng = np.random.default_rng(7)
    indices, weights, points, normals, deform, rest = random_rig(rng, bones=4, k=3, scaled=(0, 1, 2, 3))
    bones = bone_dual_quats(deform, rest)
    assert bones.scaled.all()
    layout = sk.SkinLayout.from_weights(indices, weights, 4)
    pd, _ = sk.dqs(layout, points, deform, rest)
    _, ref_d, _, _ = ref_skin(indices, weights, points, deform, rest)
    assert_close_positions(pd, ref_d, points, "DQS with scale")
    # Dropping the scale (rigid parts only) would be far off.
    rigid_only = np.stack([bones.rigid[b] for b in range(4)])
    p_rigid, _ = sk.dqs(layout, points, rigid_only, rest)
    assert np.abs(p_rigid - pd).max() > 0.05


def test_single_scaled_bone_is_exactly_its_matrix():
    """One bone with non-uniform scale and rotation: DQS reproduces the matrix itself (pivot fix)."""
    rng = np.random.default_rng(8)
    rest = rigid(random_rotation(rng), [0.3, -0.2, 0.5])[None]
    pose = rigid(random_rotation(rng), [1.0, 2.0, -1.0]) @ np.diag([1.7, 0.5, 2.2, 1.0])
    deform = (pose @ np.linalg.inv(rest[0]))[None]
    points = rng.uniform(-2, 2, (50, 3)).astype(np.float32)
    layout = sk.SkinLayout.from_weights(np.zeros((50, 1), int), np.ones((50, 1)), 1)
    pd, _ = sk.dqs(layout, points, deform, rest)
    expected = points @ deform[0][:3, :3].T + deform[0][:3, 3]
    assert_close_positions(pd, expected, points, "single scaled bone")


def test_zero_scale_bones_give_no_nan():
    rng = np.random.default_rng(9)
    indices, weights, points, normals, deform, rest = random_rig(rng, bones=6, k=4, zero_scaled=(2, 4))
    layout = sk.SkinLayout.from_weights(indices, weights, 6)
    _, ref_d, _, _ = ref_skin(indices, weights, points, deform, rest)
    for method in ("lbs", "dqs", "blend"):
        if method == "lbs":
            p, n = sk.lbs(layout, points, deform, normals)
        elif method == "dqs":
            p, n = sk.dqs(layout, points, deform, rest, normals)
        else:
            p, n = sk.blend(layout, points, deform, rest, np.full(len(points), 0.5), normals)
        assert np.isfinite(p).all() and np.isfinite(n).all(), method
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    pd, _ = sk.dqs(layout, points, deform, rest)
    assert_close_positions(pd, ref_d, points, "DQS zero scale")
    # A vertex bound only to a zero-scaled bone collapses to that bone's origin image.
    only = sk.SkinLayout.from_weights([[2]] * 3, [[1.0]] * 3, 6)
    p, _ = sk.dqs(only, points[:3], deform, rest)
    np.testing.assert_allclose(p, np.repeat(deform[2][None, :3, 3], 3, axis=0), atol=1e-5)


def test_many_chunks_and_threads_agree_with_one():
    rng = np.random.default_rng(10)
    indices, weights, points, normals, deform, rest = random_rig(rng, n=1000, k=6, scaled=(1,))
    one = sk.SkinLayout.from_weights(indices, weights, len(deform))
    many = sk.SkinLayout(one.indices, one.weights, one.bone_count, chunk=64, threads=3)
    factor = rng.uniform(size=len(points))
    factor[:300] = 0.0
    factor[300:600] = 1.0
    for run in (
        lambda lay: sk.lbs(lay, points, deform, normals),
        lambda lay: sk.dqs(lay, points, deform, rest, normals),
        lambda lay: sk.blend(lay, points, deform, rest, factor, normals),
    ):
        (p1, n1), (p2, n2) = run(one), run(many)
        np.testing.assert_allclose(p1, p2, atol=1e-6)
        np.testing.assert_allclose(n1, n2, atol=1e-6)


def test_adaptive_threads_try_both_and_agree():
    rng = np.random.default_rng(16)
    indices, weights, points, normals, deform, rest = random_rig(rng, n=600, k=4)
    layout = sk.SkinLayout.from_weights(indices, weights, len(deform))
    layout = sk.SkinLayout(layout.indices, layout.weights, layout.bone_count, chunk=100, threads=2)
    first, _ = sk.dqs(layout, points, deform, rest)
    for _ in range(20):
        again, _ = sk.dqs(layout, points, deform, rest)
        np.testing.assert_array_equal(again, first)
    stats = layout._thread_stats["dqs"]
    assert stats[1][0] >= 2 and stats[2][0] >= 2  # both options were timed


def test_hemisphere_signs_replace_the_running_sum_test_where_they_can():
    """Bones turned by nearly the same rotation on either side of the w >= 0 boundary (a twist
    chain past 180°) have canonical quaternions with a negative product, so the running-sum
    test would flip them; signing the bones (+, -, ...) puts them in one hemisphere and such
    chunks then need no test. Same skin as the tested path and as the reference, also with a
    scaled bone; a chunk whose bones cannot all be signed consistently keeps the test."""
    rng = np.random.default_rng(23)
    bones, n = 6, 800
    axis = np.array([0.0, 1.0, 0.0])
    angles = np.radians([150.0, 170.0, 190.0, 210.0, 230.0, 60.0])  # 190°+ wrap: w < 0 before canonicalising
    rest = np.stack([rigid(np.eye(3), (0.0, float(b), 0.0)) for b in range(bones)])
    deform = np.stack([
        rest[b] @ rigid(rot_of_quat(np.r_[np.cos(a / 2), np.sin(a / 2) * axis]), rng.uniform(-0.1, 0.1, 3))
        @ np.linalg.inv(rest[b])
        for b, a in enumerate(angles)
    ])
    deform[2] = deform[2] @ rest[2] @ np.diag([1.2, 0.9, 1.1, 1.0]) @ np.linalg.inv(rest[2])
    points = rng.uniform(-1, 5, (n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    first = np.clip((points[:, 1] + 1).astype(int) // 1, 0, 3)
    indices = np.stack([first, first + 1], axis=1).astype(np.int32)
    indices[n // 2 :] = indices[n // 2 :, ::-1]  # either bone may come first
    weights = rng.uniform(0.1, 1.0, (n, 2)).astype(np.float32)
    weights[-40:, 1] = 0.0
    indices[-40:, 0] = 5  # bone 5 alone (60°) shares no vertex with the others
    layout = sk.SkinLayout.from_weights(indices, weights, bones)
    quat = bone_dual_quats(deform, rest).quat
    assert (np.einsum("i,i", quat[1], quat[2])) < 0  # the canonical quaternions do lie apart
    assert not layout._flip_chunks(quat).any()
    assert set(layout._hemispheres(quat)[:5]) == {1.0, -1.0}
    factor = rng.uniform(size=n)
    signed = sk.dqs(layout, points, deform, rest, normals) + sk.blend(layout, points, deform, rest, factor, normals)
    layout._flip_chunks = lambda q: np.ones(len(layout._chunks), dtype=bool)
    tested = sk.dqs(layout, points, deform, rest, normals) + sk.blend(layout, points, deform, rest, factor, normals)
    for a, b in zip(signed, tested):
        np.testing.assert_allclose(a, b, atol=2e-6)
    _, ref_d, _, ref_nd = ref_skin(indices, weights, points, deform, rest, normals)
    assert_close_positions(signed[0], ref_d, points, "DQS signed")
    assert np.abs(signed[1] - ref_nd).max() < 1e-4

    # Three bones at 0°, 120° and 240° about one axis pairwise sharing vertices: no signs put
    # all three pairs in one hemisphere, so the test stays on.
    tri = np.stack([rigid(rot_of_quat(np.r_[np.cos(a / 2), np.sin(a / 2) * axis]), (0, 0, 0))
                    for a in np.radians([0.0, 120.0, 240.0])])
    idx3 = np.array([[0, 1], [1, 2], [0, 2]] * 10, dtype=np.int32)
    lay3 = sk.SkinLayout.from_weights(idx3, np.ones((30, 2), np.float32), 3)
    assert lay3._flip_chunks(bone_dual_quats(tri, np.tile(np.eye(4), (3, 1, 1))).quat).all()


def test_thread_choice_follows_the_machine_load():
    """The chooser settles on the faster option and, when the machine changes (the other core
    turns idle), switches within one retry interval instead of several."""
    chooser = ThreadChooser(2, retry=16)
    cost = {1: 4.0, 2: 6.0}  # the other core busy: two threads are slower
    picks = []
    for call in range(120):
        if call == 60:
            cost[2] = 2.0  # the other core became idle
        choice = chooser.choose()
        chooser.record(choice, cost[choice])
        picks.append(choice)
    assert picks[20:60].count(1) >= 36  # one thread while busy, with rare retries of two
    switched = picks.index(2, 60) if 2 in picks[60:] else None
    assert switched is not None and switched <= 60 + 16
    assert picks[switched + 1 : switched + 15] == [2] * 14  # and it stays there


def test_processing_order_and_shortcuts_do_not_change_results():
    """Sorting by influence count, the relative weights and skipping the hemisphere test in
    chunks that cannot flip are speed-ups only."""
    rng = np.random.default_rng(15)
    indices, weights, points, normals, deform, rest = random_rig(rng, n=700, k=7, scaled=(2,))
    weights[10, 0] = 1e-9  # a first weight far below the others: divided by the total instead
    weights[10, 1] = 0.8
    base = sk.SkinLayout.from_weights(indices, weights, len(deform))
    assert base._order is not None  # counts vary: sorted
    plain = sk.SkinLayout(base.indices, base.weights, base.bone_count, chunk=128, sort=False)
    sorted_ = sk.SkinLayout(base.indices, base.weights, base.bone_count, chunk=128, sort=True)
    assert not all(plain._first_is_one)
    factor = rng.uniform(size=len(points))
    results = []
    for layout in (plain, sorted_):
        results.append(
            sk.lbs(layout, points, deform, normals)
            + sk.dqs(layout, points, deform, rest, normals)
            + sk.blend(layout, points, deform, rest, factor, normals)
        )
    for a, b in zip(*results):
        np.testing.assert_allclose(a, b, atol=2e-6)
    _, ref_d, _, _ = ref_skin(indices, weights, points, deform, rest)
    assert_close_positions(results[1][2], ref_d, points, "DQS sorted")

    # A calm pose: no bone pair can flip, so the hemisphere test is skipped everywhere...
    def small_turn():
        q = np.r_[1.0, 0.2 * rng.normal(size=3)]
        return rigid(rot_of_quat(q / np.linalg.norm(q)), rng.uniform(-0.2, 0.2, 3))

    calm = np.stack([r @ small_turn() @ np.linalg.inv(r) for r in rest])
    assert not plain._flip_chunks(bone_dual_quats(calm, rest).quat).any()
    skipped, _ = sk.dqs(plain, points, calm, rest)
    # ...and forcing it gives the same skin.
    plain._flip_chunks = lambda quat: np.ones(len(plain._chunks), dtype=bool)
    tested, _ = sk.dqs(plain, points, calm, rest)
    np.testing.assert_allclose(skipped, tested, atol=1e-6)


@pytest.mark.parametrize("bones", [10, 6])  # OpenBLAS's product; einsum (<= kernels._EINSUM_BONES)
def test_dense_weight_products_agree_with_the_gathers(bones):
    """Chunks using few bones sum their bone rows as one matrix product over a dense weight
    matrix (a speed-up only): the same skins as the per-slot gathers, for LBS, DQS with scaled
    bones (no flips in a calm pose) and blend, with normals; a bone named in two slots of one
    vertex adds both weights; chunks using many bones keep the gathers."""
    rng = np.random.default_rng(21)
    indices, weights, points, normals, deform, rest = random_rig(rng, bones=bones, n=900, k=4, scaled=(3,))
    indices[20, 1] = indices[20, 0]  # one bone in two slots
    weights[20, :2] = [0.3, 0.4]

    def small_turn():
        q = np.r_[1.0, 0.2 * rng.normal(size=3)]
        return rigid(rot_of_quat(q / np.linalg.norm(q)), rng.uniform(-0.2, 0.2, 3))

    calm = np.stack([r @ small_turn() @ np.linalg.inv(r) for r in rest])
    calm[3] = calm[3] @ rest[3] @ np.diag([1.3, 0.8, 1.1, 1.0]) @ np.linalg.inv(rest[3])
    dense = sk.SkinLayout.from_weights(indices, weights, len(deform))
    gathers = sk.SkinLayout.from_weights(indices, weights, len(deform))
    gathers._dense = [None] * len(gathers._chunks)
    assert all(d is not None for d in dense._dense)
    assert {len(d[0]) <= kernels._EINSUM_BONES for d in dense._dense} == {bones <= kernels._EINSUM_BONES}
    assert not dense._flip_chunks(bone_dual_quats(calm, rest).quat).any()
    factor = rng.uniform(size=len(points))
    results = [
        sk.lbs(layout, points, calm, normals)
        + sk.dqs(layout, points, calm, rest, normals)
        + sk.blend(layout, points, calm, rest, factor, normals)
        for layout in (dense, gathers)
    ]
    for a, b in zip(*results):
        np.testing.assert_allclose(a, b, atol=2e-6)
    ref_l, ref_d, _, _ = ref_skin(indices, weights, points, calm, rest)
    assert_close_positions(results[0][0], ref_l, points, "LBS dense")
    assert_close_positions(results[0][2], ref_d, points, "DQS dense")

    many = random_rig(np.random.default_rng(22), bones=40, n=400, k=4)
    assert all(d is None for d in sk.SkinLayout.from_weights(many[0], many[1], 40)._dense)


def ref_rotations(indices, weights, deform, rest):
    """formulas.md, 'DQS, per vertex', rotation part only: normalize(Σ ± w q), identity at rest."""
    quats = [ref_bone(deform[b], rest[b])[0] for b in range(len(deform))]
    out = np.tile([1.0, 0.0, 0.0, 0.0], (len(indices), 1))
    for i in range(len(indices)):
        if float(np.sum(weights[i].astype(float))) <= 1e-4:
            continue
        sq = np.zeros(4)
        for b, w in zip(indices[i], weights[i].astype(float)):
            if w:
                sq += (-1.0 if quats[b] @ sq < 0 else 1.0) * w * quats[b]
        out[i] = sq / np.linalg.norm(sq)
    return out


@pytest.mark.parametrize("calm", [False, True], ids=["flipping", "calm"])
@pytest.mark.parametrize("sort", [False, True])
def test_rotations_are_dqs_blended_quaternions(calm, sort):
    """rotations(): each vertex's normalize(Σ ± w q) with Blender's slot-order sign test, for a
    pose that flips (sign test) and a calm one (hemisphere-signed table, dense products), sorted
    or not; rest vertices get the identity. It is the rotation DQS applies: R(q) n = DQS's normal
    where no bone is scaled."""
    rng = np.random.default_rng(31 + calm)
    indices, weights, points, normals, deform, rest = random_rig(rng, bones=10, n=600, k=4, scaled=(3,))
    if calm:

        def small_turn():
            q = np.r_[1.0, 0.2 * rng.normal(size=3)]
            return rigid(rot_of_quat(q / np.linalg.norm(q)), rng.uniform(-0.2, 0.2, 3))

        deform = np.stack([r @ small_turn() @ np.linalg.inv(r) for r in rest])
    base = sk.SkinLayout.from_weights(indices, weights, 10)
    layout = sk.SkinLayout(base.indices, base.weights, 10, chunk=128, sort=sort)
    if calm:
        assert not layout._flip_chunks(bone_dual_quats(deform, rest).quat).any()
    else:
        assert layout._flip_chunks(bone_dual_quats(deform, rest).quat).any()
    q = sk.rotations(layout, deform, rest)
    assert q.shape == (600, 4) and q.dtype == np.float32
    expected = ref_rotations(indices, weights, deform, rest)
    np.testing.assert_allclose(np.abs(np.sum(q * expected, axis=1)), 1.0, atol=1e-5)  # q = ±expected
    np.testing.assert_array_equal(q[:6], np.tile([1, 0, 0, 0], (6, 1)))
    out = np.empty((600, 4), np.float32)
    assert sk.rotations(layout, deform, rest, out=out) is out
    np.testing.assert_array_equal(out, q)
    with pytest.raises(ValueError, match=r"shape \(600, 4\)"):
        sk.rotations(layout, deform, rest, out=np.empty((600, 3), np.float32))


def test_motors_follow_the_motor_module_convention():
    rng = np.random.default_rng(11)
    _, _, points, _, deform, rest = random_rig(rng, bones=5, n=20, k=3, scaled=(2,))
    bones = bone_dual_quats(deform, rest)
    assert bones.motors.shape == (5, 8)
    for b in range(5):
        moved = motor.apply_points(bones.motors[b], points.astype(float))
        expected = points @ bones.rigid[b][:3, :3].T + bones.rigid[b][:3, 3]
        np.testing.assert_allclose(moved, expected, atol=1e-9)
    # q = (s, −a), and Blender's dual part is (−p, −b).
    np.testing.assert_allclose(bones.motors[:, 0], bones.quat[:, 0])
    np.testing.assert_allclose(bones.motors[:, 1:4], -bones.quat[:, 1:])
    np.testing.assert_allclose(bones.motors[:, 4:7], -bones.dual[:, 1:], atol=1e-12)
    np.testing.assert_allclose(bones.motors[:, 7], -bones.dual[:, 0], atol=1e-12)
    assert (bones.quat[:, 0] >= 0).all()


# ------------------------------------------------------------------------------------------------
# DQS sign flips: against the running sum, in the vertex's own order
# ------------------------------------------------------------------------------------------------


def z_rotation_matrix(angle):
    c, s = np.cos(angle), np.sin(angle)
    return rigid([[c, -s, 0], [s, c, 0], [0, 0, 1]], [0, 0, 0])


def test_sign_flip_uses_running_sum_in_slot_order():
    # a = identity, b = 170° about z, c = −157° about z: dot(c, a) > 0 but dot(c, a + b) < 0,
    # so c is flipped when it comes after a and b, but not when compared with a alone.
    deform = np.stack([np.eye(4), z_rotation_matrix(np.radians(170)), z_rotation_matrix(np.radians(-157))])
    rest = np.broadcast_to(np.eye(4), deform.shape).copy()
    q = bone_dual_quats(deform, rest).quat
    assert q[2] @ q[0] > 0 and q[2] @ (q[0] + q[1]) < 0
    points = np.array([[1.0, 0.0, 0.0]] * 3, dtype=np.float32)
    orders = np.array([[0, 1, 2], [2, 0, 1], [1, 2, 0]])
    weights = np.full((3, 3), 1 / 3, dtype=np.float32)
    layout = sk.SkinLayout.from_weights(orders, weights, 3)
    pd, _ = sk.dqs(layout, points, deform, rest)
    _, ref_d, _, _ = ref_skin(orders, weights, points, deform, rest)
    np.testing.assert_allclose(pd, ref_d, atol=1e-5)
    # The order matters (as in Blender).
    assert np.abs(pd[0] - pd[1]).max() > 0.1
    # ...and differs from flipping against the first bone only.
    s1 = 1.0 if q[1] @ q[0] >= 0 else -1.0
    s2 = 1.0 if q[2] @ q[0] >= 0 else -1.0
    naive = q[0] + s1 * q[1] + s2 * q[2]
    naive /= np.linalg.norm(naive)
    assert np.abs(rotate(naive, points[0].astype(float)) - pd[0]).max() > 0.1


def test_compacted_zero_slots_do_not_change_the_order():
    deform = np.stack([np.eye(4), z_rotation_matrix(np.radians(170)), z_rotation_matrix(np.radians(-157))])
    rest = np.broadcast_to(np.eye(4), deform.shape).copy()
    points = np.array([[1.0, 0.0, 0.0]] * 2, dtype=np.float32)
    dense = sk.SkinLayout.from_weights([[0, 1, 2, 0]] * 2, [[1, 1, 1, 0]] * 2, 3)
    sparse = sk.SkinLayout.from_weights([[1, 0, 1, 2], [0, 1, 1, 2]], [[0, 1, 1, 1], [1, 0, 1, 1]], 3)
    p1, _ = sk.dqs(dense, points, deform, rest)
    p2, _ = sk.dqs(sparse, points, deform, rest)
    np.testing.assert_allclose(p2[0], p1[0], atol=1e-6)
    np.testing.assert_allclose(p2[1], p1[0], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Candy wrapper: a twisted cylinder
# ------------------------------------------------------------------------------------------------

RADIUS, LENGTH, RINGS, SEGMENTS = 0.5, 2.0, 81, 48


def cylinder():
    """Closed cylinder along +Y, r = 0.5, from y = 0 to 2; bone 1's weight rises smoothly from
    y = 0.5 to 1.5 and is exactly 0.5 on the middle ring (y = 1)."""
    ys = np.linspace(0, LENGTH, RINGS)
    angles = np.linspace(0, 2 * np.pi, SEGMENTS, endpoint=False)
    ring = np.stack([RADIUS * np.cos(angles), np.zeros(SEGMENTS), -RADIUS * np.sin(angles)], axis=1)
    verts = np.concatenate([ring + [0, y, 0] for y in ys] + [[[0, 0, 0]], [[0, LENGTH, 0]]])
    faces = []
    for r in range(RINGS - 1):
        for s in range(SEGMENTS):
            a, b = r * SEGMENTS + s, r * SEGMENTS + (s + 1) % SEGMENTS
            c, d = a + SEGMENTS, b + SEGMENTS
            faces += [[a, b, d], [a, d, c]]
    bottom, top = RINGS * SEGMENTS, RINGS * SEGMENTS + 1
    for s in range(SEGMENTS):
        faces.append([bottom, (s + 1) % SEGMENTS, s])
        o = (RINGS - 1) * SEGMENTS
        faces.append([top, o + s, o + (s + 1) % SEGMENTS])
    t = np.clip((verts[:, 1] - 0.5) / 1.0, 0, 1)
    w1 = t * t * (3 - 2 * t)
    weights = np.stack([1 - w1, w1], axis=1).astype(np.float32)
    indices = np.tile([0, 1], (len(verts), 1))
    middle = np.arange(SEGMENTS) + (RINGS // 2) * SEGMENTS
    assert np.allclose(verts[middle, 1], 1.0) and np.allclose(weights[middle], 0.5)
    return verts.astype(np.float32), np.array(faces), indices, weights, middle


def twist(angle_deg):
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    deform = np.stack([np.eye(4), rigid([[c, 0, s], [0, 1, 0], [-s, 0, c]], [0, 0, 0])])
    rest = np.stack([np.eye(4), rigid(np.eye(3), [0, 1, 0])])
    return deform, rest


def ring_radius(points, middle):
    return np.linalg.norm(points[middle][:, [0, 2]], axis=1)


@pytest.mark.parametrize("angle, lbs_radius", [(90, 0.3536), (170, 0.0436), (180, 0.0)])
def test_candy_wrapper(angle, lbs_radius):
    verts, faces, indices, weights, middle = cylinder()
    layout = sk.SkinLayout.from_weights(indices, weights, 2)
    deform, rest = twist(angle)
    pl, _ = sk.lbs(layout, verts, deform)
    pd, _ = sk.dqs(layout, verts, deform, rest)
    np.testing.assert_allclose(ring_radius(pl, middle), lbs_radius, atol=1e-4)
    np.testing.assert_allclose(ring_radius(pd, middle), RADIUS, atol=1e-4)
    rest_volume = trimesh.Trimesh(verts, faces, process=False).volume
    dqs_volume = trimesh.Trimesh(pd, faces, process=False).volume
    lbs_volume = trimesh.Trimesh(pl, faces, process=False).volume
    assert abs(dqs_volume / rest_volume - 1) < 0.01
    if angle >= 170:
        assert lbs_volume / rest_volume < 0.9  # LBS loses volume: the test can tell them apart


def test_candy_wrapper_gap_just_past_180():
    """Blender's discontinuity: the middle ring's DQS twist jumps from +90° to about −90°."""
    verts, faces, indices, weights, middle = cylinder()
    layout = sk.SkinLayout.from_weights(indices, weights, 2)

    def middle_twist(angle):
        pd, _ = sk.dqs(layout, verts, *twist(angle))
        a0 = np.arctan2(-verts[middle[0], 2], verts[middle[0], 0])
        a1 = np.arctan2(-pd[middle[0], 2], pd[middle[0], 0])
        return np.degrees(np.angle(np.exp(1j * (a1 - a0))))

    assert middle_twist(179.9) == pytest.approx(89.95, abs=0.01)
    assert middle_twist(180.1) == pytest.approx(-89.95, abs=0.01)


# ------------------------------------------------------------------------------------------------
# Blend and normals
# ------------------------------------------------------------------------------------------------


def test_blend_endpoints_and_middle():
    rng = np.random.default_rng(12)
    indices, weights, points, normals, deform, rest = random_rig(rng, k=5, scaled=(3,))
    layout = sk.SkinLayout.from_weights(indices, weights, len(deform))
    pl, nl = sk.lbs(layout, points, deform, normals)
    pd, nd = sk.dqs(layout, points, deform, rest, normals)
    n = len(points)
    p0, n0 = sk.blend(layout, points, deform, rest, np.zeros(n), normals)
    p1, n1 = sk.blend(layout, points, deform, rest, np.ones(n), normals)
    np.testing.assert_array_equal(p0, pl)
    np.testing.assert_array_equal(p1, pd)
    np.testing.assert_array_equal(n1, nd)
    f = rng.uniform(size=n)
    pf, nf = sk.blend(layout, points, deform, rest, f, normals)
    np.testing.assert_allclose(pf, pl + f[:, None] * (pd - pl), atol=1e-5)
    mix = nl + f[:, None] * (nd - nl)
    np.testing.assert_allclose(nf, mix / np.linalg.norm(mix, axis=1, keepdims=True), atol=1e-5)
    pn, nn = sk.blend(layout, points, deform, rest, f)
    assert nn is None and np.array_equal(pn, pf)


def test_outputs_are_written_in_place():
    rng = np.random.default_rng(13)
    indices, weights, points, normals, deform, rest = random_rig(rng, n=50, k=3)
    layout = sk.SkinLayout.from_weights(indices, weights, len(deform))
    out = np.empty((50, 3), np.float32)
    nout = np.empty((50, 3), np.float32)
    p, n = sk.dqs(layout, points, deform, rest, normals, out=out, normals_out=nout)
    assert p is out and n is nout
    p, n = sk.lbs(layout, points, deform)
    assert n is None
    with pytest.raises(ValueError, match="out"):
        sk.lbs(layout, points, deform, out=np.empty((50, 3)))


@pytest.mark.parametrize("sort", [False, True])
def test_in_place_skinning(sort):
    """out=points works: every chunk reads its own rows before writing them."""
    rng = np.random.default_rng(17)
    indices, weights, points, normals, deform, rest = random_rig(rng, n=500, k=5)
    base = sk.SkinLayout.from_weights(indices, weights, len(deform))
    layout = sk.SkinLayout(base.indices, base.weights, base.bone_count, chunk=64, sort=sort)
    expected, expected_n = sk.dqs(layout, points, deform, rest, normals)
    p, n = points.copy(), normals.copy()
    sk.dqs(layout, p, deform, rest, n, out=p, normals_out=n)
    np.testing.assert_array_equal(p, expected)
    np.testing.assert_array_equal(n, expected_n)


def test_lbs_normals_inverse_transpose_under_shear():
    """A sheared plane: its normal follows the inverse transpose, not the matrix."""
    shear = np.eye(4)
    shear[0, 1] = 1.0  # x += y
    layout = sk.SkinLayout.from_weights([[0]], [[1.0]], 1)
    _, n = sk.lbs(layout, np.zeros((1, 3), np.float32), shear[None], np.array([[1.0, 0, 0]], np.float32))
    expected = np.linalg.inv(shear[:3, :3]).T @ [1, 0, 0]
    np.testing.assert_allclose(n[0], expected / np.linalg.norm(expected), atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Bad input through the core API
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def small_rig():
    rng = np.random.default_rng(14)
    indices, weights, points, normals, deform, rest = random_rig(rng, bones=4, n=10, k=3)
    return indices, weights, points, normals, deform, rest, sk.SkinLayout.from_weights(indices, weights, 4)


@pytest.mark.parametrize(
    "indices, weights, bones, message",
    [
        ([[0, 1]], [[0.5, np.nan]], 2, "NaN"),
        ([[0, 1]], [[0.5, np.inf]], 2, "NaN or Inf"),
        ([[0, 1]], [[0.5, -0.1]], 2, "negative"),
        ([[0, 2]], [[0.5, 0.5]], 2, r"outside \[0, 2\)"),
        ([[-1, 0]], [[0.5, 0.5]], 2, "outside"),
        ([0, 1], [0.5, 0.5], 2, "shape"),
        ([[0, 1]], [[0.5, 0.5, 0.0]], 2, "shape"),
        ([[0.0, 1.0]], [[0.5, 0.5]], 2, "integers"),
        ([[0, 1]], [[0.5, 0.5]], 0, "bone_count"),
        ([[0, 1]], [["a", "b"]], 2, "numbers"),
    ],
    ids=["nan", "inf", "negative", "index-too-big", "index-negative", "1-d", "shape-mismatch",
         "float-indices", "no-bones", "text-weights"],
)
def test_bad_weights(indices, weights, bones, message):
    with pytest.raises(ValueError, match=message):
        sk.SkinLayout.from_weights(np.asarray(indices), np.asarray(weights), bones)


def test_empty_meshes_and_meshes_without_influences():
    eye = np.tile(np.eye(4), (2, 1, 1))
    empty = sk.SkinLayout.from_weights(np.zeros((0, 3), int), np.zeros((0, 3)), 2)
    none = np.zeros((0, 3), np.float32)
    assert sk.lbs(empty, none, eye)[0].shape == (0, 3)
    assert sk.dqs(empty, none, eye, eye)[0].shape == (0, 3)
    assert sk.blend(empty, none, eye, eye, np.zeros(0))[0].shape == (0, 3)
    unweighted = sk.SkinLayout.from_weights(np.zeros((5, 0), int), np.zeros((5, 0)), 2)
    points = np.arange(15, dtype=np.float32).reshape(5, 3)
    assert np.array_equal(sk.dqs(unweighted, points, 2 * eye, eye)[0], points)
    assert np.array_equal(sk.lbs(unweighted, points, 2 * eye)[0], points)


def test_unused_slots_may_hold_any_index():
    layout = sk.SkinLayout.from_weights([[0, -1, 99]], [[1.0, 0.0, 0.0]], 1)
    p, _ = sk.lbs(layout, np.ones((1, 3), np.float32), 2 * np.eye(4)[None])
    np.testing.assert_allclose(p, [[2, 2, 2]])


def test_bad_matrices(small_rig):
    indices, weights, points, normals, deform, rest, layout = small_rig
    bad = deform.copy()
    bad[2, 0, 1] = np.nan
    for call in (
        lambda d, r: sk.lbs(layout, points, d),
        lambda d, r: sk.dqs(layout, points, d, r),
        lambda d, r: sk.blend(layout, points, d, r, np.zeros(10)),
    ):
        with pytest.raises(ValueError, match="deform.*bones 2.*NaN"):
            call(bad, rest)
        with pytest.raises(ValueError, match=r"\(B, 4, 4\)"):
            call(deform[:, :3], rest)
        with pytest.raises(ValueError, match="3 matrices but the skin layout has 4 bones"):
            call(deform[:3], rest[:3])
    bad_rest = rest.copy()
    bad_rest[1, 2, 3] = np.inf
    with pytest.raises(ValueError, match="rest.*bones 1"):
        sk.dqs(layout, points, deform, bad_rest)
    with pytest.raises(ValueError, match="singular"):
        sk.dqs(layout, points, deform, np.zeros_like(rest))
    with pytest.raises(ValueError, match="rest has 3 matrices"):
        bone_dual_quats(deform, rest[:3])


def test_bad_points_normals_factor(small_rig):
    indices, weights, points, normals, deform, rest, layout = small_rig
    with pytest.raises(ValueError, match=r"points must have shape \(10, 3\)"):
        sk.dqs(layout, points[:9], deform, rest)
    with pytest.raises(ValueError, match=r"normals must have shape \(10, 3\)"):
        sk.lbs(layout, points, deform, normals[:, :2])
    with pytest.raises(ValueError, match="SkinLayout"):
        sk.lbs((indices, weights), points, deform)
    for factor in (np.full(10, 1.5), np.full(10, -0.1), np.full(10, np.nan)):
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            sk.blend(layout, points, deform, rest, factor)
    with pytest.raises(ValueError, match=r"factor must have shape \(10,\)"):
        sk.blend(layout, points, deform, rest, np.zeros(9))


# ------------------------------------------------------------------------------------------------
# limit_influences
# ------------------------------------------------------------------------------------------------


def test_limit_influences_keeps_heaviest_in_order():
    indices = np.array([[5, 6, 7, 8], [1, 2, 3, 4], [0, 1, 2, 3]])
    weights = np.array([[0.1, 0.4, 0.2, 0.3], [0.0, 0.0, 0.0, 0.0], [0.25, 0.25, 0.25, 0.25]])
    idx, w = sk.limit_influences(indices, weights, 2)
    assert idx.shape == w.shape == (3, 2) and idx.dtype == np.int32 and w.dtype == np.float32
    np.testing.assert_array_equal(idx[0], [6, 8])  # the two heaviest, in their slot order
    np.testing.assert_allclose(w[0], [0.4 / 0.7, 0.3 / 0.7], rtol=1e-6)
    np.testing.assert_array_equal(w[1], [0, 0])
    np.testing.assert_array_equal(idx[2], [0, 1])  # ties keep the earlier slots
    np.testing.assert_allclose(w[2], [0.5, 0.5])
    idx, w = sk.limit_influences(indices, weights, 10)
    assert idx.shape == (3, 4)
    np.testing.assert_allclose(w.sum(axis=1), [1, 0, 1], rtol=1e-6)
    for k in (0, 1.5, True):
        with pytest.raises(ValueError, match="positive integer"):
            sk.limit_influences(indices, weights, k)
    with pytest.raises(ValueError, match="negative"):
        sk.limit_influences(indices, -weights, 2)
    with pytest.raises(ValueError, match="NaN"):
        sk.limit_influences(indices, weights * np.nan, 2)
