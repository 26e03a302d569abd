# SPDX-License-Identifier: GPL-3.0-or-later
"""Tests of dqskin.core.cor (Centers of Rotation skinning): numpy only, no bpy.

The brute force below is written from the formula of issue 11, independently of the fast code:
dense (N, B) weights, one triangle at a time, a recursive per-triangle subdivision following the
rule the module documents, and every ordered bone pair j != k.
"""
import math
import threading

import numpy as np
import pytest

from dqskin.core import cor as cm
from dqskin.core import meshes
from dqskin.core import skinning as sk
from dqskin.core.dquat import bone_dual_quats

EXACT = 1e-9  # × bounding-box diagonal


# ------------------------------------------------------------------------------------------------
# Brute force O(N·T)
# ------------------------------------------------------------------------------------------------


def dense_weights(indices, weights, bones):
    w = np.zeros((len(indices), bones))
    for v in range(len(indices)):
        for i, b in zip(indices[v], weights[v]):
            if b > 0:
                w[v, i] += b
    total = w.sum(axis=1, keepdims=True)
    return np.divide(w, total, out=np.zeros_like(w), where=total > 0)


def subdivide(corners, cw, limit, out):
    """Split the edge of largest weight distance (first on ties, edges 01, 12, 20) until <= limit."""
    if limit is not None:
        d = [np.linalg.norm(cw[a] - cw[b]) for a, b in ((0, 1), (1, 2), (2, 0))]
        e = int(np.argmax(d))
        if d[e] > limit:
            a, b, o = e, (e + 1) % 3, (e + 2) % 3
            pm, wm = (corners[a] + corners[b]) / 2, (cw[a] + cw[b]) / 2
            subdivide([corners[a], pm, corners[o]], [cw[a], wm, cw[o]], limit, out)
            subdivide([pm, corners[b], corners[o]], [wm, cw[b], cw[o]], limit, out)
            return
    out.append((corners, cw))


def similarity(wi, wt, sigma):
    """s(wi, wt) for all rows of wi (N, B) against one wt (B,), ordered pairs j != k."""
    b = wi.shape[1]
    total = np.zeros(len(wi))
    for j in range(b):
        for k in range(b):
            if j != k:
                x = wi[:, j] * wt[k] - wi[:, k] * wt[j]
                total += wi[:, j] * wi[:, k] * wt[j] * wt[k] * np.exp(-(x**2) / sigma**2)
    return total


def brute_centers(points, triangles, indices, weights, sigma=0.1, limit=0.1):
    bones = int(indices.max()) + 1
    w = dense_weights(indices, weights, bones)
    tris = []
    for t in triangles:
        subdivide([points[c] for c in t], [w[c] for c in t], limit, tris)
    num = np.zeros((len(points), 3))
    den = np.zeros(len(points))
    for corners, cw in tris:
        area = 0.5 * np.linalg.norm(np.cross(corners[1] - corners[0], corners[2] - corners[0]))
        centroid = (corners[0] + corners[1] + corners[2]) / 3
        s = similarity(w, (cw[0] + cw[1] + cw[2]) / 3, sigma) * area
        num += s[:, None] * centroid
        den += s
    out = points.copy()
    ok = den > 0
    out[ok] = num[ok] / den[ok, None]
    return out, len(tris)


# ------------------------------------------------------------------------------------------------
# Meshes and poses
# ------------------------------------------------------------------------------------------------


def tube(rings, segments, length=4.0, radius=0.5):
    return meshes.cylinder(radius, (0.0, 0.0, 0.0), (length, 0.0, 0.0), rings=rings, segments=segments)


def noisy_weights(points, bones=4, influences=4, seed=0, noise=0.05):
    """Smooth axial weights plus noise, up to ``influences`` per vertex, slot order shuffled,
    a duplicated bone slot and an empty slot in some rows."""
    rng = np.random.default_rng(seed)
    n = len(points)
    x = points[:, 0] / points[:, 0].max() * (bones - 1)
    dense = np.exp(-((x[:, None] - np.arange(bones)[None]) ** 2) / 0.5) + noise * rng.random((n, bones))
    order = np.argsort(-dense, axis=1)[:, :influences]
    w = np.take_along_axis(dense, order, axis=1)
    perm = np.argsort(rng.random((n, influences)), axis=1)
    idx, w = np.take_along_axis(order, perm, axis=1), np.take_along_axis(w, perm, axis=1)
    idx = np.concatenate([idx, idx[:, :1], np.zeros((n, 1), int)], axis=1)  # dup of slot 0, empty slot
    w = np.concatenate([w, np.where(rng.random(n) < 0.2, 0.3, 0.0)[:, None], np.zeros((n, 1))], axis=1)
    return idx, w


def bone_rest(head, tail):
    """A rigid rest matrix (bone.matrix_local): Y along the bone, at the head."""
    y = np.asarray(tail, float) - head
    y /= np.linalg.norm(y)
    helper = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, head
    return m


def about(axis, angle, pivot, scale=1.0):
    """4x4: rotate by angle about axis through pivot (and scale uniformly about it)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    m = np.eye(4)
    m[:3, :3] = r * scale
    m[:3, 3] = np.asarray(pivot) - m[:3, :3] @ pivot
    return m


def two_bone_rig(bend, axis=(0.0, 0.0, 1.0)):
    joint = np.array([2.0, 0.0, 0.0])
    rest = np.stack([bone_rest(np.zeros(3), joint), bone_rest(joint, [4.0, 0.0, 0.0])])
    deform = np.stack([np.eye(4), about(axis, bend, joint)])
    return rest, deform


# ------------------------------------------------------------------------------------------------
# The bind: exactness
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("limit", [None, 0.1, 0.25])
def test_centers_equal_brute_force(limit):
    m = tube(rings=9, segments=8)
    idx, w = noisy_weights(m.vertices, bones=4, influences=4, seed=3)
    tri = m.triangles
    got = cm.rotation_centers(m.vertices, tri, idx, w, sigma=0.1, max_weight_distance=limit)
    want, count = brute_centers(m.vertices, tri, idx, w, 0.1, limit)
    if limit is not None:
        assert count > len(tri)  # the subdivision really happened
    diag = np.linalg.norm(np.ptp(m.vertices, axis=0))
    err = np.abs(got - want).max() / diag
    assert err <= EXACT, err
    assert not np.allclose(got, m.vertices)  # centres are not trivially the vertices


def test_centers_equal_brute_force_with_more_influences_and_other_sigma():
    m = tube(rings=7, segments=6)
    idx, w = noisy_weights(m.vertices, bones=7, influences=6, seed=5, noise=0.3)
    got = cm.rotation_centers(m.vertices, m.triangles, idx, w, sigma=0.25, max_weight_distance=0.3)
    want, _ = brute_centers(m.vertices, m.triangles, idx, w, 0.25, 0.3)
    diag = np.linalg.norm(np.ptp(m.vertices, axis=0))
    assert np.abs(got - want).max() / diag <= EXACT


def test_single_bone_vertex_keeps_its_position_and_bind_is_deterministic():
    m = tube(rings=21, segments=8)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    dense = meshes.band_weights(s, joints, 1.0)
    idx = np.tile(np.arange(2), (len(s), 1))
    a = cm.rotation_centers(m.vertices, m.triangles, idx, dense)
    b = cm.rotation_centers(m.vertices, m.triangles, idx, dense)
    np.testing.assert_array_equal(a, b)
    one = (dense > 0).sum(axis=1) == 1
    assert one.any() and (~one).any()
    np.testing.assert_array_equal(a[one], m.vertices[one])
    # two-bone vertices of one ring share one centre, near the axis
    ring = m.ring(10)
    assert np.ptp(a[ring], axis=0).max() < 1e-12
    assert np.linalg.norm(a[ring[0], 1:]) < 0.05


def test_triangulate_fans_polygons():
    tris = cm.triangulate([0, 4, 7], [4, 3, 5], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11])
    np.testing.assert_array_equal(
        tris, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]]
    )
    with pytest.raises(ValueError, match="loop_totals"):
        cm.triangulate([0], [2], [0, 1])
    with pytest.raises(ValueError, match="loop_vertices"):
        cm.triangulate([0], [4], [0, 1, 2])


def test_quads_through_triangulate_equal_the_cylinder_triangles():
    m = tube(rings=9, segments=8)
    idx, w = noisy_weights(m.vertices, seed=2)
    q = m.quads
    polys = q.tolist() + m.cap_triangles.tolist()
    starts = np.cumsum([0] + [len(p) for p in polys[:-1]])
    tris = cm.triangulate(starts, [len(p) for p in polys], np.concatenate(polys))
    a = cm.rotation_centers(m.vertices, tris, idx, w)
    b = cm.rotation_centers(m.vertices, m.triangles, idx, w)  # same split of each quad (0-1-2, 0-2-3)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# The pruning bound
# ------------------------------------------------------------------------------------------------


def test_pruning_window_bound():
    sigma = 0.1
    window = sigma * math.sqrt(math.log(1 / cm.PRUNE_EPS))
    # a skipped term has x beyond the window, so its Gaussian factor is below PRUNE_EPS
    assert math.exp(-(window**2) / sigma**2) <= cm.PRUNE_EPS * (1 + 1e-12)
    # the window is in t - u: x = s_a s_b (t - u) with (w_j, w_k) = s (1 - u, u)
    rng = np.random.default_rng(0)
    a, b = rng.random((10000, 2)), rng.random((10000, 2))
    a /= np.maximum(1, a.sum(axis=1))[:, None]
    b /= np.maximum(1, b.sum(axis=1))[:, None]
    x = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    sa, sb = a.sum(axis=1), b.sum(axis=1)
    np.testing.assert_allclose(x, sa * sb * (b[:, 1] / sb - a[:, 1] / sa), atol=1e-15)
    # skipping weight delta moves a convex combination by at most delta / D times the spread
    c = rng.random((50, 3))
    s = rng.random(50)
    s[:5] *= 1e-8  # the "skipped" terms
    full = (s[:, None] * c).sum(0) / s.sum()
    kept = (s[5:, None] * c[5:]).sum(0) / s[5:].sum()
    spread = np.linalg.norm(np.ptp(c, axis=0))
    assert np.linalg.norm(full - kept) <= s[:5].sum() / s[5:].sum() * spread


def test_pruning_changes_centres_by_less_than_the_bound(monkeypatch):
    m = tube(rings=41, segments=12)
    idx, w = noisy_weights(m.vertices, bones=3, influences=2, seed=1, noise=0.0)
    pruned = cm.rotation_centers(m.vertices, m.triangles, idx, w, max_weight_distance=None)
    calls = []
    original = cm._pair_sums

    def counting(pair, inv_sigma2, window, step, visited, sigma=None):
        calls.append(window)
        return original(pair, inv_sigma2, window, step, visited, sigma)

    monkeypatch.setattr(cm, "_pair_sums", counting)
    monkeypatch.setattr(cm, "PRUNE_EPS", 1e-300)  # a window so wide that nothing is skipped
    full = cm.rotation_centers(m.vertices, m.triangles, idx, w, max_weight_distance=None)
    assert calls and all(c is not None for c in calls)
    diag = np.linalg.norm(np.ptp(m.vertices, axis=0))
    assert np.abs(pruned - full).max() <= 1e-10 * diag


def test_pruning_skips_work_on_a_sharp_joint():
    """Two-bone weights spanning 0..1: corner-to-corner terms are skipped (the window bites),
    and the result is still the brute force."""
    m = tube(rings=61, segments=4)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    dense = meshes.band_weights(s, joints, 2.0)
    idx = np.tile(np.arange(2), (len(s), 1))
    got, stats = cm._bind(m.vertices, m.triangles, idx, dense, 0.1, None, None)
    assert stats["visited"] < 0.95 * stats["terms"], stats  # |t - u| > 0.644: about 12% of the terms
    assert stats["rows"] < len(m.vertices) / 3  # ring-constant weights: rows deduplicated
    want, _ = brute_centers(m.vertices, m.triangles, idx, dense, 0.1, None)
    assert np.abs(got - want).max() <= EXACT * np.linalg.norm(np.ptp(m.vertices, axis=0))


def test_chebyshev_node_rule_keeps_the_claimed_error():
    """The node count rule for ``ratio`` interpolates exp(-((x - c) r)^2) on [0, 1] within
    CHEB_EPS (max 1) for every r <= ratio (a pair's coordinate coefficient varies) and every
    centre c, in and far outside the interval."""
    x = np.linspace(0.0, 1.0, 601)
    centres = np.concatenate([np.linspace(-1.0, 2.0, 151), np.linspace(-60.0, 60.0, 241)])
    for ratio in np.concatenate([[0.01, 0.2], np.linspace(0.5, cm._CHEB_MAX_RATIO, 13)]):
        n = cm._cheb_count(ratio)
        nodes = cm._cheb_nodes(0.0, 1.0, n)
        basis = cm._lagrange(nodes, x)
        b, m = cm._basis(0.0, 1.0, n, x)
        used = b.T if m is None else b.T @ m  # the form the bind evaluates (polynomial up to _POLY_MAX nodes)
        for r in (ratio, 0.5 * ratio, 0.1 * ratio):
            at_nodes = np.exp(-(((nodes[None, :] - centres[:, None]) * r) ** 2))
            exact = np.exp(-(((x[None, :] - centres[:, None]) * r) ** 2))
            for form in (basis, used):
                worst = np.abs(at_nodes @ form.T - exact).max()
                assert worst <= cm.CHEB_EPS, (ratio, r, n, worst)
    assert cm._lagrange(nodes, nodes[3:4])[0, 3] == 1.0  # exact at a node


@pytest.mark.parametrize("n", [1, 2, 3, 14, 19, 29, 40, 86])
def test_basis_of_the_bind_is_the_lagrange_basis(n):
    """The bind evaluates the interpolant as B.T @ M (Chebyshev polynomials, no division per
    node, up to _POLY_MAX nodes): the same basis as the barycentric form, at and between the nodes
    (to rounding: the interpolation error itself is checked by the node rule test above)."""
    lo, hi = 0.3, 0.9
    nodes = cm._cheb_nodes(lo, hi, n)
    x = np.concatenate([np.linspace(lo, hi, 301), nodes, [lo, hi]])
    b, m = cm._basis(lo, hi, n, x)
    assert (m is None) == (n > cm._POLY_MAX)
    got = b.T if m is None else b.T @ m
    assert np.abs(got - cm._lagrange(nodes, x)).max() <= 1e-13
    np.testing.assert_allclose(got[301 : 301 + n], np.eye(n), atol=1e-13)


@pytest.fixture
def force_chebyshev(monkeypatch):
    used = []
    original = cm._chebyshev_plan

    def forced(pair, sigma, force=False):
        plan = original(pair, sigma, force=True)
        used.append(plan is not None)
        return plan

    monkeypatch.setattr(cm, "_chebyshev_plan", forced)
    return used


@pytest.mark.parametrize("limit", [None, 0.25])
def test_chebyshev_path_equals_brute_force(force_chebyshev, limit):
    m = tube(rings=15, segments=12)
    idx, w = noisy_weights(m.vertices, bones=4, influences=3, seed=8, noise=0.3)
    got, stats = cm._bind(m.vertices, m.triangles, idx, w, 0.1, limit, None)
    want, _ = brute_centers(m.vertices, m.triangles, idx, w, 0.1, limit)
    assert any(force_chebyshev)
    assert stats["redone"] < 0.1 * stats["rows"], stats  # the interpolated sums are kept, not recomputed
    assert np.abs(got - want).max() <= EXACT * np.linalg.norm(np.ptp(m.vertices, axis=0)), stats


def test_pairs_over_threads_equal_one_thread_and_cancel(monkeypatch):
    m = tube(rings=41, segments=16)
    idx, w = noisy_weights(m.vertices, bones=6, influences=4, seed=4, noise=0.2)
    one = cm.rotation_centers(m.vertices, m.triangles, idx, w)
    monkeypatch.setattr(cm, "_THREADS", 3)
    many = cm.rotation_centers(m.vertices, m.triangles, idx, w)
    assert np.abs(many - one).max() <= 1e-12 * np.linalg.norm(np.ptp(m.vertices, axis=0))

    def cancel(fraction):
        if fraction > 0.3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cm.rotation_centers(m.vertices, m.triangles, idx, w, progress=cancel)
    assert not [t for t in threading.enumerate() if t.name.startswith("dqskin-cor-")]  # helpers stopped


def test_pairs_indexed_in_small_blocks_give_the_same_centres(monkeypatch):
    """The pair index is built over blocks of rows (bounded memory); many tiny blocks, and
    triangles handled in tiny chunks, give the same centres (to rounding: the entries of a pair
    come in another order)."""
    m = tube(rings=21, segments=12)
    idx, w = noisy_weights(m.vertices, bones=6, influences=4, seed=6, noise=0.2)
    one, stats = cm._bind(m.vertices, m.triangles, idx, w, 0.1, 0.25, None)
    monkeypatch.setattr(cm, "_INDEX_ROWS", 7)
    monkeypatch.setattr(cm, "_TRI_CHUNK", 5)
    many, stats_many = cm._bind(m.vertices, m.triangles, idx, w, 0.1, 0.25, None)
    assert np.abs(many - one).max() <= 1e-13 * np.linalg.norm(np.ptp(m.vertices, axis=0))
    assert stats_many == stats and stats["pairs"] > 3


def test_large_bone_indices_take_the_general_paths_with_the_same_centres():
    """Bone indices past 4096 (no dense pair table) and past 32766 (no 16-bit bones) give the
    centres of the same weights on bones 0..5."""
    m = tube(rings=15, segments=8)
    idx, w = noisy_weights(m.vertices, bones=6, influences=4, seed=9, noise=0.2)
    want = cm.rotation_centers(m.vertices, m.triangles, idx, w)
    for offset in (5000, 40000):
        got = cm.rotation_centers(m.vertices, m.triangles, idx + offset, w)
        assert np.abs(got - want).max() <= 1e-13 * np.linalg.norm(np.ptp(m.vertices, axis=0)), offset


@pytest.mark.parametrize("polar", [False, True])
def test_chebyshev_each_coordinate_system_equals_brute_force(monkeypatch, polar):
    """Both interpolation coordinates, (w_j, w_k) and (w_j + w_k, w_k / (w_j + w_k)), forced on
    every pair, on weights that run across whole joints (0..1) and on noisy ones."""
    original = cm._chebyshev_plan
    used = []

    def forced(pair, sigma, force=False):
        plan = original(pair, sigma, force=True, systems=(polar,))
        used.append(plan)
        return plan

    monkeypatch.setattr(cm, "_chebyshev_plan", forced)
    m = tube(rings=15, segments=12)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    band = meshes.band_weights(s, joints, 1.5)
    noisy_idx, noisy_w = noisy_weights(m.vertices, bones=4, influences=3, seed=8, noise=0.3)
    for idx, w in ((np.tile(np.arange(2), (len(s), 1)), band), (noisy_idx, noisy_w)):
        used.clear()
        got, _ = cm._bind(m.vertices, m.triangles, idx, w, 0.1, 0.25, None)
        want, _ = brute_centers(m.vertices, m.triangles, idx, w, 0.1, 0.25)
        assert any(p is not None and p[4] == polar for p in used)
        assert np.abs(got - want).max() <= EXACT * np.linalg.norm(np.ptp(m.vertices, axis=0))


@pytest.mark.parametrize("chebyshev", [False, True])
def test_fallback_recomputes_vertices_whose_partners_are_all_pruned(request, chebyshev):
    """A vertex far (in weight space) from every triangle: every term is pruned, the bound
    sends it to the unpruned pass, and it equals the brute force (not the vertex itself)."""
    m = tube(rings=5, segments=6)
    n = len(m.vertices)
    idx = np.tile([0, 1], (n, 1))
    w = np.tile([0.02, 0.98], (n, 1))
    pts = np.concatenate([m.vertices, [[9.0, 9.0, 9.0]]])
    idx = np.concatenate([idx, [[0, 1]]])
    w = np.concatenate([w, [[0.98, 0.02]]])  # in no triangle: |x| = 0.96 for all terms
    if chebyshev:
        request.getfixturevalue("force_chebyshev")
    got, stats = cm._bind(pts, m.triangles, idx, w, 0.1, None, None)
    assert stats["redone"] >= 1
    want, _ = brute_centers(pts, m.triangles, idx, w, 0.1, None)
    assert not np.allclose(got[-1], pts[-1])
    assert np.abs(got - want).max() <= EXACT * np.linalg.norm(np.ptp(pts, axis=0))


# ------------------------------------------------------------------------------------------------
# Progress and cancel, bad input
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("chebyshev", [False, True])
def test_progress_increases_to_one_and_a_raising_callback_cancels(request, chebyshev):
    m = tube(rings=41, segments=16)
    idx, w = noisy_weights(m.vertices, bones=6, influences=4, seed=4, noise=0.2)
    if chebyshev:
        request.getfixturevalue("force_chebyshev")
    seen = []
    cm.rotation_centers(m.vertices, m.triangles, idx, w, max_weight_distance=None, progress=seen.append)
    assert len(seen) >= 5
    assert all(b > a for a, b in zip(seen, seen[1:]))
    assert seen[-1] == 1.0 and 0 < seen[0] < 1

    class Cancelled(Exception):
        pass

    calls = []

    def cancel(fraction):
        calls.append(fraction)
        if fraction > 0.5:
            raise Cancelled

    with pytest.raises(Cancelled):
        cm.rotation_centers(m.vertices, m.triangles, idx, w, max_weight_distance=None, progress=cancel)
    assert calls[-1] > 0.5 and all(c <= 0.5 for c in calls[:-1])  # not called again after it raised
    assert 1.0 not in calls


def _good():
    m = tube(rings=5, segments=4)
    idx, w = noisy_weights(m.vertices, bones=2, influences=2)
    return dict(points=m.vertices, triangles=m.triangles, indices=idx, weights=w)


@pytest.mark.parametrize(
    "change, name",
    [
        (dict(points=np.zeros((3, 3))), "indices"),
        (dict(points=np.zeros((22, 2))), "points"),
        (dict(points=np.full((22, 3), np.nan)), "points"),
        (dict(triangles=np.array([[0, 1, 99]])), "triangles"),
        (dict(triangles=np.array([[0, 1, -1]])), "triangles"),
        (dict(triangles=np.array([[0.0, 1.0, 2.0]])), "triangles"),
        (dict(triangles=np.array([[0, 1]])), "triangles"),
        (dict(weights=-np.ones((22, 4))), "weights"),
        (dict(weights=np.full((22, 4), np.inf)), "weights"),
        (dict(weights=np.ones((22, 3))), "weights"),
        (dict(indices=np.full((22, 4), -2)), "indices"),
        (dict(sigma=0.0), "sigma"),
        (dict(sigma=float("nan")), "sigma"),
        (dict(sigma="0.1"), "sigma"),
        (dict(max_weight_distance=-1.0), "max_weight_distance"),
        (dict(max_weight_distance=1e-5), "max_weight_distance"),  # would make ~1e10 triangles
        (dict(progress=3), "progress"),
    ],
)
def test_bad_input_names_the_argument(change, name):
    args = _good()
    args.update(change)
    with pytest.raises(ValueError, match=name):
        cm.rotation_centers(**args)


# ------------------------------------------------------------------------------------------------
# Per frame
# ------------------------------------------------------------------------------------------------


def reference_cor(points, centers, indices, weights, deform, rest):
    """One vertex at a time, float64: q-blend with the running-sum hemisphere test, R (v - p*) S
    + LBS(p*), S the blended scale matrices (identity here unless bones are scaled)."""
    bones = bone_dual_quats(deform, rest)
    out = np.empty_like(points, dtype=np.float64)
    for v in range(len(points)):
        q = np.zeros(4)
        lbs = np.zeros(3)
        s3 = np.zeros((3, 3))
        total = 0.0
        for b, wt in zip(indices[v], weights[v]):
            if wt <= 0:
                continue
            qb = bones.quat[b]
            q += (-wt if qb @ q < 0 else wt) * qb
            lbs += wt * (deform[b] @ np.append(centers[v], 1.0))[:3]
            s3 += wt * bones.scale[b, :3, :3]
            total += wt
        if total <= 1e-4:  # unweighted: the vertex stays (as the Armature modifier)
            out[v] = points[v]
            continue
        w_, x, y, z = q / np.linalg.norm(q)
        r = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w_ * z), 2 * (x * z + w_ * y)],
                [2 * (x * y + w_ * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w_ * x)],
                [2 * (x * z - w_ * y), 2 * (y * z + w_ * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        out[v] = r @ (s3 / total) @ (points[v] - centers[v]) + lbs / total
    return out


def test_per_frame_matches_reference_with_more_than_four_influences():
    m = tube(rings=13, segments=8)
    idx, w = noisy_weights(m.vertices, bones=6, influences=6, seed=7, noise=0.3)
    assert ((w > 0).sum(axis=1) > 4).any()
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, w)
    rng = np.random.default_rng(1)
    rest = np.stack([bone_rest([x, 0, 0], [x + 0.8, 0, 0]) for x in np.linspace(0, 4, 6)])
    deform = np.stack([about(rng.normal(size=3), rng.uniform(-2.5, 2.5), rng.normal(size=3)) for _ in range(6)])
    deform[2] = deform[2] @ np.diag([1.3, 0.7, 1.1, 1.0])  # one bone with scale
    layout = sk.SkinLayout.from_weights(idx, w, 6)
    pts = m.vertices.astype(np.float32)
    got, normals = cm.cor(layout, pts, centers, deform, rest, normals=np.tile(np.float32([0, 0, 1]), (len(pts), 1)))
    want = reference_cor(pts.astype(np.float64), centers.astype(np.float32).astype(np.float64), idx, w, deform, rest)
    diag = np.linalg.norm(np.ptp(m.vertices, axis=0))
    assert np.abs(got - want).max() <= 1e-5 * diag
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_rotation_is_dqs_rotation_including_hemisphere_flips():
    """Normals rotate by the blended rotation only, so for unscaled bones cor's normals are
    dqs's: the same quaternion blend, slot order and sign flips (poses far past 180 degrees)."""
    m = tube(rings=13, segments=8)
    idx, w = noisy_weights(m.vertices, bones=4, influences=3, seed=11, noise=0.4)
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, w)
    rest = np.stack([bone_rest([x, 0, 0], [x + 1, 0, 0]) for x in range(4)])
    layout = sk.SkinLayout.from_weights(idx, w, 4)
    pts = m.vertices.astype(np.float32)
    rng = np.random.default_rng(3)
    normals = rng.normal(size=pts.shape)
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    flipped = 0
    for _ in range(6):
        deform = np.stack([about(rng.normal(size=3), rng.uniform(-3.1, 3.1), rng.normal(size=3)) for _ in range(4)])
        quat = bone_dual_quats(deform, rest).quat
        flipped += int(((quat @ quat.T) < 0).any())
        _, n_cor = cm.cor(layout, pts, centers, deform, rest, normals)
        _, n_dqs = sk.dqs(layout, pts, deform, rest, normals)
        np.testing.assert_allclose(n_cor, n_dqs, atol=2e-5)
    assert flipped  # some poses really needed the hemisphere rule


def test_single_bone_vertices_equal_lbs_exactly():
    m = tube(rings=21, segments=8)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    dense = meshes.band_weights(s, joints, 1.0)
    idx = np.tile(np.arange(2), (len(s), 1))
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, dense)
    rest, deform = two_bone_rig(1.1, axis=(0.3, 0.2, 1.0))
    deform[0] = about((1, 1, 0), 0.4, (0.3, 0.1, 0.0)) @ np.diag([1.5, 1.5, 1.5, 1.0])  # rigid + scale
    layout = sk.SkinLayout.from_weights(idx, dense, 2)
    pts = m.vertices.astype(np.float32)
    got, _ = cm.cor(layout, pts, centers, deform, rest)
    lbs, _ = sk.lbs(layout, pts, deform)
    one = (dense > 0).sum(axis=1) == 1
    np.testing.assert_array_equal(got[one], lbs[one])
    assert np.abs(got[~one] - lbs[~one]).max() > 1e-3  # and the blended ones really differ


def test_zero_scale_bone_collapses_like_lbs_without_nan():
    m = tube(rings=21, segments=8)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    dense = meshes.band_weights(s, joints, 1.0)
    idx = np.tile(np.arange(2), (len(s), 1))
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, dense)
    rest, deform = two_bone_rig(0.5)
    deform[1] = deform[1] @ np.diag([0.0, 0.0, 0.0, 1.0])
    layout = sk.SkinLayout.from_weights(idx, dense, 2)
    pts = m.vertices.astype(np.float32)
    normals = np.tile(np.float32([0, 1, 0]), (len(pts), 1))
    got, nrm = cm.cor(layout, pts, centers, deform, rest, normals)
    lbs, _ = sk.lbs(layout, pts, deform)
    assert np.isfinite(got).all() and np.isfinite(nrm).all()
    only1 = dense[:, 1] == 1
    np.testing.assert_array_equal(got[only1], lbs[only1])
    assert np.ptp(got[only1], axis=0).max() == 0  # collapsed to one point


def test_unweighted_vertices_stay_and_bad_frame_input_raises():
    m = tube(rings=5, segments=4)
    idx, w = noisy_weights(m.vertices, bones=2, influences=2)
    w[0] = 0
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, w)
    rest, deform = two_bone_rig(1.0)
    layout = sk.SkinLayout.from_weights(idx, w, 2)
    pts = m.vertices.astype(np.float32)
    got, _ = cm.cor(layout, pts, centers, deform, rest)
    np.testing.assert_array_equal(got[0], pts[0])
    with pytest.raises(ValueError, match="centers"):
        cm.cor(layout, pts, centers[:-1], deform, rest)
    with pytest.raises(ValueError, match="centers"):
        cm.cor(layout, pts, np.full_like(centers, np.nan), deform, rest)
    with pytest.raises(ValueError, match="deform"):
        cm.cor(layout, pts, centers, deform[:1], rest)
    with pytest.raises(ValueError, match="layout"):
        cm.cor(None, pts, centers, deform, rest)


# ------------------------------------------------------------------------------------------------
# Candy wrapper and elbow
# ------------------------------------------------------------------------------------------------


def test_candy_wrapper_at_180_keeps_the_middle_ring():
    m = tube(rings=41, segments=32)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    dense = meshes.band_weights(s, joints, 1.2)
    idx = np.tile(np.arange(2), (len(s), 1))
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, dense)
    rest, deform = two_bone_rig(math.pi, axis=(1.0, 0.0, 0.0))
    layout = sk.SkinLayout.from_weights(idx, dense, 2)
    pts = m.vertices.astype(np.float32)
    ring = m.ring(20)
    radius = np.linalg.norm(cm.cor(layout, pts, centers, deform, rest)[0][ring, 1:], axis=1)
    lbs_radius = np.linalg.norm(sk.lbs(layout, pts, deform)[0][ring, 1:], axis=1)
    assert np.abs(radius / 0.5 - 1).max() < 0.01
    assert lbs_radius.max() < 0.01  # the LBS candy wrapper, for contrast


def elbow_figures(bend):
    """(LBS min, DQS max, CoR max, CoR min) of outer-side distance to the posed bones / rest radius."""
    m = tube(rings=60, segments=32)
    s, joints = meshes.chain_coordinate(m.vertices, [[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [4, 0, 0]])
    dense = meshes.band_weights(s, joints, 1.2)
    idx = np.tile(np.arange(2), (len(s), 1))
    centers = cm.rotation_centers(m.vertices, m.triangles, idx, dense, max_weight_distance=None)
    rest, deform = two_bone_rig(bend)
    layout = sk.SkinLayout.from_weights(idx, dense, 2)
    pts = m.vertices.astype(np.float32)
    joint = np.array([2.0, 0, 0])
    tip = joint + 2 * np.array([math.cos(bend), math.sin(bend), 0])

    def distance(p):
        def seg(a, b):
            t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            return np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1)

        return np.minimum(seg(np.zeros(3), joint), seg(joint, tip))

    outer = (m.vertices[:, 1] < -1e-9) & (np.arange(len(pts)) < 60 * 32)  # the convex side, no caps
    result = []
    skins = (
        sk.lbs(layout, pts, deform)[0],
        sk.dqs(layout, pts, deform, rest)[0],
        cm.cor(layout, pts, centers, deform, rest)[0],
    )
    for skin in skins:
        result.append(distance(skin.astype(np.float64))[outer] / 0.5)
    return result[0].min(), result[1].max(), result[2].max(), result[2].min()


@pytest.mark.parametrize("degrees", [90, 120])
def test_elbow_cor_bulges_less_than_dqs_and_does_not_collapse(degrees):
    lbs_min, dqs_max, cor_max, cor_min = elbow_figures(math.radians(degrees))
    print(f"{degrees} deg: LBS min {lbs_min:.3f} DQS max {dqs_max:.3f} CoR max {cor_max:.3f} CoR min {cor_min:.3f}")
    assert cor_max < dqs_max - 0.02
    assert lbs_min < 0.75  # LBS collapses here...
    assert cor_min > 0.95  # ...CoR does not
