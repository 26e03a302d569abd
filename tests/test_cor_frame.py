# SPDX-License-Identifier: GPL-3.0-or-later
"""The per-frame CoR kernel (issue 11 §1 "Per frame"): every path of kernels.cor_chunk against a
one-vertex-at-a-time float64 reference, the prepared centres (core.cor.prepare_centers) and what
cor() keeps between frames (the centres, p - p*) never going stale.

The paths: chunks with dense weights that cannot flip (one matrix product), dense chunks that can
flip (quaternions slot by slot), chunks with too many bones for dense weights, with and without
scaled bones, in the layout's own order and sorted by influence count.
"""

import numpy as np
import pytest

from dqskin.core import cor as cm
from dqskin.core import kernels
from dqskin.core import skinning as sk
from dqskin.core.dquat import bone_dual_quats
from test_cor_core import reference_cor as reference  # the float64 one-vertex-at-a-time reference


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def rig(bones, rng, spread, scale=False):
    """(deform, rest) (B, 4, 4): random rotations of up to ``spread`` rad and translations; with
    ``spread`` > 3 bone b turns by 2.2 b rad about one axis (plus a little noise), so that bones two
    apart are more than 180 degrees from each other and no choice of signs puts every pair sharing
    a vertex in one hemisphere: DQS's running-sum test must run."""
    rest = np.tile(np.eye(4), (bones, 1, 1))
    rest[:, :3, 3] = rng.normal(size=(bones, 3))
    deform = np.tile(np.eye(4), (bones, 1, 1))
    for b in range(bones):
        if spread > 3:
            deform[b, :3, :3] = rotation(np.array([0.3, 1.0, 0.2]) + 0.1 * rng.normal(size=3), 2.2 * b)
        else:
            deform[b, :3, :3] = rotation(rng.normal(size=3), rng.uniform(-spread, spread))
        deform[b, :3, 3] = rng.normal(size=3) * 0.3
    if scale:
        deform[1] = deform[1] @ np.diag([1.4, 0.6, 1.1, 1.0])
        deform[2] = deform[2] @ np.diag([0.0, 0.0, 0.0, 1.0])  # zero scale
    return deform, rest


def mesh(n, bones, k, rng, local):
    """Points, centres, (indices, weights) with 1..k influences; ``local``: each vertex's bones
    are neighbours (few bones per chunk: dense weights), else any bones (too many: not dense)."""
    points = rng.normal(size=(n, 3)).astype(np.float32)
    counts = rng.integers(1, k + 1, size=n)
    if local:
        first = rng.integers(0, bones - k + 1, size=n)
        indices = first[:, None] + np.arange(k)[None, :]
    else:
        indices = np.stack([rng.permutation(bones)[:k] for _ in range(n)])
    weights = rng.uniform(0.05, 1.0, size=(n, k))
    weights[np.arange(k)[None, :] >= counts[:, None]] = 0.0
    weights[:5] = 0.0  # unweighted: they stay
    centers = points + rng.normal(size=(n, 3)).astype(np.float32) * 0.2
    single = (weights > 0).sum(axis=1) == 1
    centers[single] = points[single]  # as the bind gives them
    return points, centers.astype(np.float32), indices.astype(np.int32), weights.astype(np.float32)


def layout_of(indices, weights, bones, sort):
    base = sk.SkinLayout.from_weights(indices, weights, bones)
    return sk.SkinLayout(base.indices, base.weights, bones, chunk=64, sort=sort)


CASES = [
    # local, bones, k, rotation spread, scaled, sorted; dense chunks of 8 bones take OpenBLAS's
    # product, of at most kernels._EINSUM_BONES (7) bones einsum
    (True, 8, 3, 0.6, False, False),  # dense, no flips: one product
    (True, 6, 3, 0.6, False, False),  # ... by einsum
    (True, 8, 5, 3.1, False, True),  # dense, flips, sorted by influence count
    (False, 40, 6, 0.6, False, False),  # too many bones per chunk for dense weights
    (False, 40, 6, 3.1, True, True),  # ... with flips, scale and zero scale
    (True, 8, 5, 3.1, True, False),  # dense, flips, scale
    (True, 6, 4, 3.1, True, True),  # ... by einsum, sorted
]


@pytest.mark.parametrize("local, bones, k, spread, scaled, sort", CASES)
def test_every_path_matches_the_reference_and_one_bone_vertices_are_lbs(local, bones, k, spread, scaled, sort):
    rng = np.random.default_rng(bones * 10 + k)
    points, centers, idx, w = mesh(600, bones, k, rng, local)
    deform, rest = rig(bones, rng, spread, scaled)
    layout = layout_of(idx, w, bones, sort)
    dense = [d is not None for d in layout._dense]
    assert all(dense) if local else not any(dense)
    if local:  # the product path the case is for runs (in one chunk at least)
        einsum = {len(d[0]) <= kernels._EINSUM_BONES for d in layout._dense}
        assert (bones <= kernels._EINSUM_BONES) in einsum
    assert (layout._order is not None) == sort
    flips = layout._flip_chunks(bone_dual_quats(deform, rest).quat)
    assert flips.any() == (spread > 3)  # the sign-test paths really run
    prepared = cm.prepare_centers(layout, centers)
    normals = np.tile(np.float32([0, 0, 1]), (len(points), 1))
    got, nrm = cm.cor(layout, points, prepared, deform, rest, normals)
    want = reference(points.astype(np.float64), centers.astype(np.float64), idx, w, deform, rest)
    scale = np.abs(want).max()
    assert np.abs(got - want).max() <= 2e-6 * scale
    assert np.isfinite(nrm).all()
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    one = (w > 0).sum(axis=1) == 1
    assert one.sum() > 50
    lbs, _ = sk.lbs(layout, points, deform)
    np.testing.assert_array_equal(got[one], lbs[one])
    np.testing.assert_array_equal(got[:5], points[:5])
    # the array path gives the same bits as the prepared one
    again, _ = cm.cor(layout, points, centers.astype(np.float64), deform, rest, normals)
    np.testing.assert_array_equal(again, got)


def test_kept_centres_and_offsets_follow_in_place_edits():
    rng = np.random.default_rng(5)
    points, centers, idx, w = mesh(300, 8, 4, rng, True)
    deform, rest = rig(8, rng, 0.8)
    layout = layout_of(idx, w, 8, False)

    def want(p, c):
        return reference(p.astype(np.float64), c.astype(np.float64), idx, w, deform, rest)

    first, _ = cm.cor(layout, points, centers, deform, rest)
    assert np.abs(first - want(points, centers)).max() < 1e-5
    centers[10:20] += 0.5  # the same array, changed in place: never skinned with the old centres
    moved, _ = cm.cor(layout, points, centers, deform, rest)
    assert np.abs(moved - want(points, centers)).max() < 1e-5
    assert np.abs(moved[10:20] - first[10:20]).max() > 1e-2
    prepared = cm.prepare_centers(layout, centers)
    cm.cor(layout, points, prepared, deform, rest)
    points[30:40] *= 1.5  # rest positions edited in place (a shape key): p - p* is made again
    got, _ = cm.cor(layout, points, prepared, deform, rest)
    assert np.abs(got - want(points, centers)).max() < 1e-5
    # in place (out=points) twice: the second call sees the first one's output as its input
    pts = points.copy()
    expected = want(pts, centers)
    cm.cor(layout, pts, prepared, deform, rest, out=pts)
    assert np.abs(pts - expected).max() < 1e-5
    cm.cor(layout, pts, prepared, deform, rest, out=pts)
    assert np.abs(pts - want(expected.astype(np.float32), centers)).max() < 1e-4


def test_prepared_centres_belong_to_their_layout_and_are_checked():
    rng = np.random.default_rng(6)
    points, centers, idx, w = mesh(100, 8, 3, rng, True)
    deform, rest = rig(8, rng, 0.5)
    layout = layout_of(idx, w, 8, False)
    other = layout_of(idx, w, 8, False)
    prepared = cm.prepare_centers(layout, centers)
    assert isinstance(prepared, kernels.CorCenters)
    with pytest.raises(ValueError, match="another layout"):
        cm.cor(other, points, prepared, deform, rest)
    with pytest.raises(ValueError, match="centers"):
        cm.prepare_centers(layout, centers[:-1])
    bad = centers.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or Inf"):
        cm.prepare_centers(layout, bad)
    with pytest.raises(ValueError, match="NaN or Inf"):
        cm.cor(layout, points, bad, deform, rest)  # also after a good array was kept
    with pytest.raises(ValueError, match="layout"):
        cm.prepare_centers(None, centers)
