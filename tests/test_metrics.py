# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.core.metrics and dqskin.core.meshes: numpy only, cross-checked against trimesh."""
import numpy as np
import pytest
import trimesh

from dqskin.core import meshes, metrics


def twisted(cylinder, angle_at_end):
    """The cylinder with each vertex turned about the x axis by angle_at_end * x / length (rigid rings)."""
    v = cylinder.vertices.copy()
    a = angle_at_end * v[:, 0] / cylinder.end[0]
    y, z = v[:, 1].copy(), v[:, 2].copy()
    v[:, 1] = np.cos(a) * y - np.sin(a) * z
    v[:, 2] = np.sin(a) * y + np.cos(a) * z
    return v


# --- meshes -----------------------------------------------------------------------------------------

def test_cylinder_is_closed_outward_and_ring_ordered():
    c = meshes.cylinder(radius=0.5, start=(0, 0, 0), end=(2, 0, 0), rings=21, segments=32)
    mesh = trimesh.Trimesh(c.vertices, c.triangles, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    polygon_area = 0.5 * 32 * 0.25 * np.sin(2 * np.pi / 32)
    assert mesh.volume == pytest.approx(polygon_area * 2.0, rel=1e-12)      # positive: outward
    assert len(c.vertices) == 21 * 32 + 2 and c.rings == 21 and c.segments == 32
    ring = c.vertices[c.ring(10)]
    assert np.allclose(ring[:, 0], 1.0) and np.allclose(np.linalg.norm(ring[:, 1:], axis=1), 0.5)
    assert np.allclose(c.vertices[-2], (0, 0, 0)) and np.allclose(c.vertices[-1], (2, 0, 0))


def test_cylinder_along_any_axis_is_outward():
    c = meshes.cylinder(radius=0.25, start=(1, 2, 3), end=(1, 2, 1), rings=4, segments=8)
    assert metrics.signed_volume(c.vertices, c.triangles) > 0.0
    assert trimesh.Trimesh(c.vertices, c.triangles, process=False).is_watertight


@pytest.mark.parametrize("kwargs", [dict(radius=0.0), dict(radius=float("nan")), dict(rings=1),
                                    dict(segments=2), dict(start=(2, 0, 0))])
def test_cylinder_rejects_bad_input(kwargs):
    with pytest.raises(ValueError):
        meshes.cylinder(**kwargs)


def test_band_weights_blend_linearly_around_the_joint():
    s = np.array([-0.1, 0.0, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.1])
    w = meshes.band_weights(s, [0.0, 1.0, 2.0], width=1.0)
    assert np.allclose(w.sum(axis=1), 1.0)
    assert np.allclose(w[:, 1], [0, 0, 0, 0.25, 0.5, 0.75, 1, 1, 1])


def test_band_weights_many_bones_and_bad_width():
    joints = np.linspace(0.0, 4.0, 21)
    s = np.linspace(0.0, 4.0, 81)
    w = meshes.band_weights(s, joints, width=0.2)
    assert np.allclose(w.sum(axis=1), 1.0)
    assert np.count_nonzero(w > 0, axis=1).max() == 2
    assert np.allclose(w[4, :2], 0.5) and np.allclose(w[4, 2:], 0.0)      # s = 0.2: joint of bones 0, 1
    at_joint = np.isclose(s[:, None], joints[None, 1:-1]).any(axis=1)
    assert np.allclose(np.sort(w[at_joint], axis=1)[:, -2:], 0.5)
    with pytest.raises(ValueError):
        meshes.band_weights(s, joints, width=0.3)       # bands would overlap
    with pytest.raises(ValueError):
        meshes.band_weights(s, [0.0, 0.0, 1.0], width=0.1)


def test_chain_coordinate_needs_a_straight_chain():
    points = np.array([[0.5, 0.3, 0.0], [1.5, -0.2, 0.1]])
    s, joints = meshes.chain_coordinate(points, [[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [2, 0, 0]])
    assert np.allclose(s, [0.5, 1.5]) and np.allclose(joints, [0, 1, 2])
    with pytest.raises(ValueError, match="straight line"):
        meshes.chain_coordinate(points, [[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [1, 1, 0]])


def test_nearest_bone_weights():
    w = meshes.nearest_bone_weights([[0.2, 0.1, 0], [1.9, 0, 0], [5, 0, 0]],
                                    [[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [2, 0, 0]])
    assert np.array_equal(w, [[1, 0], [0, 1], [0, 1]])


# --- volume against trimesh -------------------------------------------------------------------------

@pytest.mark.parametrize("shape", ["cylinder", "twisted", "icosphere", "box", "far_float32"])
def test_signed_volume_matches_trimesh(shape):
    c = meshes.cylinder(rings=11, segments=16)
    if shape == "cylinder":
        v, f = c.vertices, c.triangles
    elif shape == "twisted":
        v, f = twisted(c, np.pi), c.triangles
    elif shape == "icosphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
        v, f = m.vertices, m.faces
    elif shape == "box":
        m = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
        v, f = m.vertices, m.faces
    else:
        v, f = (c.vertices + 1000.0).astype(np.float32), c.triangles
    expected = trimesh.Trimesh(np.asarray(v, dtype=np.float64), f, process=False).volume
    assert metrics.signed_volume(v, f) == pytest.approx(expected, rel=1e-6 if shape == "far_float32" else 1e-12)
    assert metrics.signed_volume(v, f[:, ::-1]) == pytest.approx(-expected, rel=1e-6)


def test_volume_ratio_and_its_errors():
    c = meshes.cylinder(rings=11, segments=16)
    assert metrics.volume_ratio(c.vertices * 2.0, c.vertices, c.triangles) == pytest.approx(8.0)
    flat = c.vertices.copy()
    flat[:, 2] = 0.0
    with pytest.raises(ValueError, match="no volume"):
        metrics.volume_ratio(c.vertices, flat, c.triangles)
    with pytest.raises(ValueError):
        metrics.signed_volume(c.vertices, c.triangles + len(c.vertices))
    bad = c.vertices.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        metrics.signed_volume(bad, c.triangles)


def test_signed_volume_in_blocks_matches_the_plain_sum():
    """More triangles than one block (and not a multiple of it): the blocked sum equals the
    one-line triple-product sum to 1e-12; an index out of range in a later block, an Inf
    vertex, and finite values whose float64 sum overflows are told apart."""
    c = meshes.cylinder(rings=300, segments=50)
    rng = np.random.default_rng(3)
    v = (c.vertices + rng.normal(scale=0.01, size=c.vertices.shape)).astype(np.float32)
    f = c.triangles
    assert len(f) > 1.5 * metrics._BLOCK and len(f) % metrics._BLOCK
    w = np.asarray(v, dtype=np.float64) - np.asarray(v, dtype=np.float64).mean(axis=0)
    plain = np.einsum("ij,ij->", w[f[:, 0]], np.cross(w[f[:, 1]], w[f[:, 2]])) / 6.0
    assert metrics.signed_volume(v, f) == pytest.approx(plain, rel=1e-12)
    assert metrics.signed_volume(v, f.astype(np.int32)) == pytest.approx(plain, rel=1e-12)
    late = f.copy()
    late[-1, 2] = len(v)
    with pytest.raises(ValueError, match="outside"):
        metrics.signed_volume(v, late)
    bad = v.copy()
    bad[-1, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or Inf"):
        metrics.signed_volume(bad, f)
    huge = np.array([[1e308, 0, 0], [1e308, 0, 0], [0, 0, 0]])  # finite, the column sum is not
    with np.errstate(over="ignore"):
        assert np.array_equal(np.stack(metrics._columns(huge), axis=1), huge)


@pytest.mark.parametrize("count, bones", [(3000, 5), (1000, 160), (1500, 1)])  # 1000 x 160: two blocks
def test_distance_to_segments_matches_brute_force(count, bones):
    """Both ways it is computed (one pass per bone for many points, every bone at once for a joint's
    few points on a rig of many bones, in blocks) give the brute force's distance and nearest point."""
    rng = np.random.default_rng(4)
    points = rng.uniform(-2, 2, (count, 3)).astype(np.float32)
    heads = rng.uniform(-1, 1, (bones, 3))
    tails = heads + rng.uniform(-1, 1, (bones, 3))
    tails[bones // 2] = heads[bones // 2]  # a zero-length bone: the distance to its head
    p = points.astype(np.float64)
    best, near = np.full(len(p), np.inf), np.zeros_like(p)
    for h, t in zip(heads, tails):
        s = t - h
        u = np.zeros(len(p)) if s @ s == 0 else np.clip((p - h) @ s / (s @ s), 0, 1)
        on = h + u[:, None] * s
        d = np.linalg.norm(p - on, axis=1)
        near[d < best] = on[d < best]
        best = np.minimum(best, d)
    np.testing.assert_allclose(metrics.distance_to_segments(points, heads, tails), best, rtol=1e-12)
    distance, closest = metrics.closest_on_segments(points, heads, tails)
    np.testing.assert_allclose(distance, best, rtol=1e-12)
    np.testing.assert_allclose(closest, near, atol=1e-12)
    bad = points.copy()
    bad[7, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        metrics.distance_to_segments(bad, heads, tails)


# --- radii ------------------------------------------------------------------------------------------

def lbs_ring(cylinder, ring, rotation, pivot):
    """The ring's vertices blended 0.5 / 0.5 between rest and ``rotation`` about ``pivot``: LBS."""
    p = cylinder.vertices[cylinder.ring(ring)]
    moved = (p - pivot) @ rotation.T + pivot
    return 0.5 * (p + moved)


def rotation_about(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


@pytest.mark.parametrize("degrees", [0.0, 90.0, 135.0, 180.0])
def test_joint_radius_of_a_twist(degrees):
    c = meshes.cylinder(rings=21, segments=32)
    pinched = lbs_ring(c, 10, rotation_about([1, 0, 0], np.radians(degrees)), np.array([1.0, 0, 0]))
    r = metrics.joint_radius(pinched, [1, 0, 0], [1, 0, 0], [1, 0, 0])
    assert r == pytest.approx(0.5 * np.cos(np.radians(degrees) / 2), abs=1e-12)


def test_joint_radius_of_a_bend_uses_the_bisector():
    c = meshes.cylinder(rings=21, segments=64)
    bend = np.radians(135.0)
    R = rotation_about([0, 0, 1], bend)
    pinched = lbs_ring(c, 10, R, np.array([1.0, 0, 0]))
    child_direction = R @ [1.0, 0, 0]
    r = metrics.joint_radius(pinched, [1, 0, 0], [1, 0, 0], child_direction)
    assert r == pytest.approx(0.5 * np.cos(bend / 2), abs=1e-9)
    half = rotation_about([0, 0, 1], bend / 2)                      # DQS: the ring turned by half
    rigid = (c.vertices[c.ring(10)] - [1, 0, 0]) @ half.T + [1, 0, 0]
    assert metrics.joint_radius(rigid, [1, 0, 0], [1, 0, 0], child_direction) == pytest.approx(0.5)
    # against the wrong axis (the parent's), the same ring is not round: the bisector matters
    assert metrics.ring_radius(rigid, [1, 0, 0], [1, 0, 0]) < 0.45


def test_joint_vertices_are_the_evenly_shared_ones():
    c = meshes.cylinder(rings=21, segments=8)
    s, joints = meshes.chain_coordinate(c.vertices, [[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [2, 0, 0]])
    w = meshes.band_weights(s, joints, 1.0)
    found = metrics.joint_vertices(w, [-1, 0])
    assert list(found) == [1]
    assert set(np.round(s[found[1]], 6)) == {0.9, 1.0, 1.1}             # splits 60/40 to 40/60
    only_middle = metrics.joint_vertices(w, [-1, 0], balance=0.5)
    assert np.array_equal(only_middle[1], c.ring(10))
    assert metrics.joint_vertices(w[:, :1], [-1]) == {}
    with pytest.raises(ValueError):
        metrics.joint_vertices(w, [-1])


def test_distance_to_segments():
    heads = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    tails = np.array([[1.0, 0, 0], [1.0, 1, 0]])                 # an L: along x, then up y
    points = np.array([[0.5, 0.3, 0], [-1.0, 0, 0], [1.5, 0.5, 0], [2.0, 2.0, 0.0]])
    assert np.allclose(metrics.distance_to_segments(points, heads, tails), [0.3, 1.0, 0.5, np.sqrt(2.0)])
    with pytest.raises(ValueError):
        metrics.distance_to_segments(points, heads, tails[:1])


def test_displacement():
    a = np.zeros((3, 3))
    b = np.array([[0, 0, 1.0], [3, 4, 0], [0, 0, 0]])
    assert np.allclose(metrics.displacement(a, b), [1, 5, 0])
    with pytest.raises(ValueError):
        metrics.displacement(a, b[:2])


def test_distance_to_line_rejects_zero_direction():
    with pytest.raises(ValueError):
        metrics.distance_to_line(np.zeros((1, 3)), [0, 0, 0], [0, 0, 0])


# --- joint ring from the weights, open meshes, the bulge ----------------------------------------------

def test_joint_vertices_fall_back_to_the_most_even_ring_when_none_is_between_40_and_60():
    # Like Blender's automatic weights on a ring mesh: the rings' shares jump 0.9/0.1 -> 0.7/0.3 ->
    # 0.3/0.7, never between 40/60 and 60/40. The ring is the two rings closest to even.
    w = np.array([[1.0, 0.0], [0.9, 0.1], [0.7, 0.3], [0.3, 0.7], [0.1, 0.9], [0.0, 1.0]])
    assert sorted(metrics.joint_vertices(w, [-1, 0], ring_width=0.0)[1]) == [2, 3]
    assert sorted(metrics.joint_vertices(w, [-1, 0], ring_width=0.25)[1]) == [1, 2, 3, 4]
    assert metrics.joint_vertices(w[[0, 5]], [-1, 0]) == {}                # a hard seam: no joint
    even = np.vstack([w, [[0.5, 0.5]]])
    assert sorted(metrics.joint_vertices(even, [-1, 0])[1]) == [6]         # an even vertex wins


def test_open_boundary_finds_each_hole_and_capping_restores_the_closed_volume():
    c = meshes.cylinder(radius=0.5, start=(0, 0, 0), end=(2, 0, 0), rings=9, segments=16)
    caps = np.any(c.triangles >= len(c.vertices) - 2, axis=1)              # the two end fans
    sleeve = c.triangles[~caps]
    edges, hole = metrics.open_boundary(sleeve)
    assert len(edges) == 32 and sorted(np.bincount(hole)) == [16, 16]
    assert metrics.open_boundary(c.triangles)[0].shape == (0, 2)
    # a seam: split the vertices of one column in the closed mesh; welded by position it is no hole
    seam = np.flatnonzero(np.isclose(c.vertices[:, 1], 0.0) & (c.vertices[:, 2] > 0.4))
    split = np.concatenate([c.vertices, c.vertices[seam]])
    remap = np.arange(len(c.vertices))
    remap[seam] = len(c.vertices) + np.arange(len(seam))
    t = c.triangles.copy()
    one_side = c.vertices[t].mean(axis=1)[:, 1] > 0.0
    t[one_side] = remap[t[one_side]]
    assert len(metrics.open_boundary(t)[0]) > 0                          # without points: a slit
    assert metrics.open_boundary(t, split)[0].shape == (0, 2)             # welded: closed
    points, triangles = metrics.capped(c.vertices, sleeve, (edges, hole))
    assert trimesh.Trimesh(points, triangles, process=False).is_watertight
    assert metrics.signed_volume(points, triangles) == pytest.approx(metrics.signed_volume(c.vertices, c.triangles),
                                                                   rel=1e-12)
    # capped, the volume does not depend on where the sleeve is (the sleeve alone would)
    moved = metrics.capped(c.vertices + (5.0, 3.0, 0.0), sleeve, (edges, hole))
    assert metrics.signed_volume(*moved) == pytest.approx(metrics.signed_volume(points, triangles), rel=1e-9)


def elbow(bend_degrees, rings=41, segments=32):
    """The elbow of the sample rig in the core: a tube on (0,0,0)-(1,0,0)-(2,0,0), band weights of width 1,
    the lower bone bent about +Z at the joint. Returns (cylinder, indices, weights, deform, rest, heads, tails)."""
    from dqskin.core import skinning

    c = meshes.cylinder(radius=0.5, start=(0, 0, 0), end=(2, 0, 0), rings=rings, segments=segments)
    w = meshes.band_weights(c.vertices[:, 0], [0.0, 1.0, 2.0], width=1.0)
    a = np.radians(bend_degrees)
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    lower = np.eye(4)
    lower[:3, :3], lower[:3, 3] = r, np.array([1.0, 0, 0]) - r @ [1.0, 0, 0]
    rest = np.stack([np.eye(4), np.eye(4)])
    rest[1, :3, 3] = (1.0, 0, 0)
    deform = np.stack([np.eye(4), lower])
    heads = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    tails = np.array([[1.0, 0, 0], [1.0 + np.cos(a), np.sin(a), 0]])
    layout = skinning.SkinLayout.from_weights(np.tile([0, 1], (len(w), 1)), w, 2)
    return c, layout, w, deform, rest, heads, tails


def _skinned(method, degrees):
    from dqskin.core import cor, skinning

    c, layout, w, deform, rest, heads, tails = elbow(degrees)
    if method == "lbs":
        out = skinning.lbs(layout, c.vertices, deform)[0]
    elif method == "dqs":
        out = skinning.dqs(layout, c.vertices, deform, rest)[0]
    else:
        centers = cor.rotation_centers(c.vertices, c.triangles, np.tile([0, 1], (len(w), 1)), w)
        out = cor.cor(layout, c.vertices, centers, deform, rest)[0]
    rest_heads, rest_tails = np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.array([[1.0, 0, 0], [2.0, 0, 0]])
    bend = metrics.bend_direction(deform[0], (1, 0, 0), tails[1] - heads[1])
    assert bend == pytest.approx([0.0, np.sin(np.radians(degrees)), 0.0])
    return metrics.joint_bulge(out, c.vertices, heads, tails, rest_heads, rest_tails, bend)


@pytest.mark.parametrize("bend", [90.0, 120.0])
def test_bulge_of_the_elbow_orders_the_methods(bend):
    lbs, dqs, cor = (_skinned(m, bend) for m in ("lbs", "dqs", "cor"))
    assert dqs[0] > 0.05                                   # DQS swells outward
    assert 0.0 <= cor[0] < dqs[0]                          # CoR swells less
    assert lbs[1] < -0.2                                   # LBS collapses ...
    assert cor[1] > -0.05 and dqs[1] > -0.05               # ... the others do not
    assert lbs[0] < 0.5 * dqs[0]                           # LBS hardly swells


def test_bulge_is_zero_when_nothing_bends_and_counts_only_the_outer_side():
    c, layout, w, deform, rest, heads, tails = elbow(0.0)
    rh, rt = heads.copy(), tails.copy()
    assert metrics.joint_bulge(c.vertices, c.vertices, heads, tails, rh, rt, (0, 0, 0)) == \
        pytest.approx((0.0, 0.0), abs=1e-12)
    # push the inner side (+Y, towards the bend to +Y) out: an outer-side bulge must not see it
    pushed = c.vertices.copy()
    inner = (pushed[:, 1] > 0.1) & (np.abs(pushed[:, 0] - 1.0) < 0.3)
    pushed[inner, 1] *= 1.5
    bent = metrics.bend_direction(np.eye(4), (1, 0, 0), (0, 1, 0))         # bends towards +Y
    # posed bones: the lower one turned to +Y; measure the straight mesh against them at the joint band only
    band = np.flatnonzero(np.abs(pushed[:, 0] - 1.0) < 0.3)
    straight = metrics.joint_bulge(pushed, c.vertices, rh, rt, rh, rt, bent, vertices=band)
    assert straight[0] == pytest.approx(0.0, abs=1e-9)
    pushed[inner, 1] /= 1.5
    pushed[(pushed[:, 1] < -0.1) & (np.abs(pushed[:, 0] - 1.0) < 0.3), 1] *= 1.5      # the outer side
    assert metrics.joint_bulge(pushed, c.vertices, rh, rt, rh, rt, bent, vertices=band)[0] == \
        pytest.approx(0.5, rel=1e-9)


# --- issue 10 §2: a measure the input does not define is Undefined (with why), not a crash ------------

def test_a_spike_vertex_far_out_still_encloses_its_volume():
    """One vertex of a closed cylinder moved 1e30 away (finite: a slip of the grab tool) makes a long
    cone: a real, huge volume. The old bounding-box test (|V| <= 1e-12 ptp^3) called it "no volume"."""
    c = meshes.cylinder(rings=11, segments=16)
    spike = c.vertices.copy()
    spike[3] = (0.0, 1e30, 0.0)
    expected = trimesh.Trimesh(spike, c.triangles, process=False).volume
    assert metrics.enclosed_volume(spike, c.triangles) == pytest.approx(expected, rel=1e-6)
    assert metrics.volume_ratio(spike, spike, c.triangles) == pytest.approx(1.0)


@pytest.mark.parametrize("case", ["flat", "no faces", "a plane"])
def test_no_volume_is_undefined_and_says_why(case):
    c = meshes.cylinder(rings=11, segments=16)
    v, t = c.vertices.copy(), c.triangles
    if case == "flat":
        v[:, 2] = 0.0
    elif case == "no faces":
        t = np.zeros((0, 3), np.int64)
    else:  # a card: two triangles, both sides
        v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
        t = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]])
    with pytest.raises(metrics.Undefined, match="no faces" if case == "no faces" else "no volume"):
        metrics.enclosed_volume(v, t)
    with pytest.raises(metrics.Undefined, match="rest mesh"):
        metrics.volume_ratio(v, v, t)
    assert issubclass(metrics.Undefined, ValueError)


def test_a_bone_scaled_to_zero_makes_the_joint_axis_undefined_but_nan_stays_bad_input():
    with pytest.raises(metrics.Undefined, match="child_direction is a zero vector.*scaled to zero"):
        metrics.joint_axis((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(metrics.Undefined):
        metrics.bend_direction(np.eye(4), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite") as caught:
        metrics.joint_axis((1.0, 0.0, 0.0), (np.nan, 0.0, 0.0))
    assert not isinstance(caught.value, metrics.Undefined)
