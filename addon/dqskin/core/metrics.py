# SPDX-License-Identifier: GPL-3.0-or-later
"""Measures of a skinned result (numpy only): volume, joint radius, displacement.

These are the numbers that tell the candy-wrapper artefact apart from a good deformation:

- :func:`signed_volume` of a closed triangle mesh (divergence theorem), and the ratio to rest;
- :func:`ring_radius`: the smallest distance of a set of vertices (a ring around a joint)
  from an axis line; :func:`joint_radius` takes the axis through a posed joint along the
  bisector of its two bones, which is the ring's own axis under DQS and under LBS;
- :func:`joint_vertices`: the vertices shared evenly by a bone and its parent, the ones that
  pinch (for meshes without rings, such as a glTF character); where no vertex is shared evenly
  (Blender's automatic weights), the most evenly shared ones, found from the weights;
- :func:`open_boundary` and :func:`capped`: an open mesh (an uncapped sleeve) has no volume of
  its own; each hole is closed by a fan to its boundary's centroid, so its volume is that of
  the capped mesh (an approximation of what the sleeve encloses, and said so by the callers);
- :func:`joint_bulge`: on the outer (convex) side of a bent joint, the largest and smallest
  ``d' / d - 1``, d the rest distance of a vertex from the bones and d' the posed one;
- :func:`distance_to_segments`: each vertex's distance from the skeleton (the bones as line
  segments); its largest value against rest is the bulge (DQS swells on the outside of a bend);
- :func:`displacement`: the per-vertex distance between two results (LBS against DQS).

Shapes: points ``(N, 3)``, triangles ``(T, 3)`` int, weights ``(N, B)``, directions ``(3,)``.

A measure that the input does not define (the volume of a flat mesh or of one without faces, a
joint axis along a bone scaled to zero) raises :class:`Undefined`, a ``ValueError`` whose message
says why, so that a caller can mark that one measure undefined and keep the others. Bad input
(NaN, a wrong shape) stays a plain ``ValueError``.
"""
from __future__ import annotations

import math

import numpy as np

from . import checks

__all__ = [
    "Undefined",
    "signed_volume",
    "enclosed_volume",
    "volume_ratio",
    "distance_to_line",
    "ring_radius",
    "joint_axis",
    "joint_radius",
    "joint_vertices",
    "distance_to_segments",
    "closest_on_segments",
    "open_boundary",
    "capped",
    "bend_direction",
    "outer_side",
    "joint_bulge",
    "displacement",
]


class Undefined(ValueError):
    """This measure is not defined for this input (the message says why); the others may be."""


def _points(points, name="points") -> np.ndarray:
    return checks.vectors(points, name)


# Triangles per block in signed_volume: its few float64 temporaries stay in cache.
_BLOCK = 16384


def _columns(points, name="points"):
    """The x, y and z columns of ``points`` (N, 3) as three contiguous float64 arrays.

    Checks like :func:`_points`, with one pass less: the column sums are finite exactly when
    no coordinate is NaN or Inf, unless they overflow, and only then is every value checked.
    """
    array = checks.vectors(points, name, dtype=None, check_finite=False)
    columns = [np.array(array[:, i], dtype=np.float64) for i in range(3)]
    if not np.isfinite(sum(float(c.sum()) for c in columns)):
        for c in columns:
            checks.finite(c, name)
    return columns


def signed_volume(vertices, triangles) -> float:
    """Volume enclosed by a closed triangle mesh; positive when the triangles wind outward.

    vertices : (N, 3) float; triangles : (T, 3) int. Sums the signed tetrahedra
    ``v0 . (v1 x v2) / 6``, so the result does not depend on the origin when the surface is
    closed (split vertices are fine: only the triangles' corners matter). Computed relative to
    the centroid of the vertices, which keeps float32 input precise far from the origin.
    """
    return _volume(vertices, triangles)[0]


def enclosed_volume(vertices, triangles, relative=1e-9) -> float:
    """:func:`signed_volume`, or :class:`Undefined` when the mesh encloses none.

    "None" is judged against the size of the terms summed (each triangle's tetrahedron), not the
    bounding box: a flat or face-less mesh sums to float noise of them, while a closed mesh with
    one far-out vertex (a spike) encloses a real, if large, volume. Raises :class:`Undefined` when
    ``|volume| <= relative * sum |terms|`` (and for no triangles at all).
    """
    volume, magnitude = _volume(vertices, triangles, magnitude=True)
    if not len(np.asarray(triangles).reshape(-1, 3)):
        raise Undefined("the mesh has no faces, so it encloses no volume")
    if not abs(volume) > relative * magnitude:
        raise Undefined("the mesh encloses no volume (it is flat, or its faces cancel out)")
    return volume


def _volume(vertices, triangles, magnitude=False):
    """``(signed volume, sum of |terms| or 0.0)``; see :func:`signed_volume`."""
    x, y, z = _columns(vertices, "vertices")
    triangles = np.asarray(triangles)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or not np.issubdtype(triangles.dtype, np.integer):
        raise ValueError(f"triangles must be an (T, 3) integer array, got {triangles.shape} {triangles.dtype}")
    # Structure of arrays relative to the centroid (float64). The triangles go in blocks whose
    # temporaries stay in cache: per block, each corner's coordinates are gathered with take
    # (1-D gathers are fast) and the triple products summed, one component at a time.
    n = len(x)
    for column in (x, y, z):
        column -= column.mean() if n else 0.0
    block = min(_BLOCK, len(triangles))
    g = np.empty((9, block))
    total = size = 0.0
    for start in range(0, len(triangles), _BLOCK):
        tri = triangles[start : start + _BLOCK]
        m = len(tri)
        x1, y1, z1, x2, y2, z2, a0, cross, tmp = g[:, :m]
        # Contiguous indices, checked here (in cache); mode="clip" then lets take write into
        # out directly (mode="raise" buffers it).
        indices = np.array(tri.T, dtype=np.intp)
        if indices.min() < 0 or indices.max() >= n:
            raise ValueError("triangles index outside the vertices")
        i0, i1, i2 = indices
        for src, d1, d2 in ((x, x1, x2), (y, y1, y2), (z, z1, z2)):
            np.take(src, i1, out=d1, mode="clip")
            np.take(src, i2, out=d2, mode="clip")
        # v0 . (v1 x v2), one component of the cross product at a time.
        for src, p1, q2, q1, p2 in ((x, y1, z2, z1, y2), (y, z1, x2, x1, z2), (z, x1, y2, y1, x2)):
            np.multiply(p1, q2, out=cross)
            cross -= np.multiply(q1, p2, out=tmp)
            # (not np.dot: BLAS may hand a dot of this size to threads, whose wake-up costs
            # more than the sum; numpy's sum is pairwise, so no less precise)
            cross *= np.take(src, i0, out=a0, mode="clip")
            total += float(cross.sum())
            if magnitude:
                size += float(np.abs(cross, out=cross).sum())
    return total / 6.0, size / 6.0


def volume_ratio(vertices, rest_vertices, triangles) -> float:
    """``signed_volume(vertices) / signed_volume(rest_vertices)`` for one triangle list.

    Raises :class:`Undefined` when the rest mesh encloses no volume (:func:`enclosed_volume`:
    flat, or no faces); an open mesh needs its holes closed first (:func:`capped`).
    """
    try:
        rest = enclosed_volume(rest_vertices, triangles)
    except Undefined as exc:
        raise Undefined(f"the rest mesh: {exc}") from None
    return signed_volume(vertices, triangles) / rest


def _unit(direction, name) -> np.ndarray:
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    length = np.linalg.norm(d)
    if not np.isfinite(length):
        raise ValueError(f"{name} must be a finite vector")
    if not length > 0.0:
        raise Undefined(f"{name} is a zero vector (a bone scaled to zero has no direction)")
    return d / length


def distance_to_line(points, origin, direction) -> np.ndarray:
    """(N,) distances of points from the line through ``origin`` along ``direction``."""
    rel = _points(points) - np.asarray(origin, dtype=np.float64).reshape(3)
    d = _unit(direction, "direction")
    return np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)


def ring_radius(points, origin, direction) -> float:
    """Smallest distance of ``points`` (one ring's vertices) from the axis line: the pinched radius."""
    return float(distance_to_line(points, origin, direction).min())


def joint_axis(parent_direction, child_direction) -> np.ndarray:
    """(3,) unit bisector of the two bone directions: the joint ring's axis for a blend of 0.5 / 0.5.

    For a twist the two directions agree; for a bend of angle a the blended ring turns by a / 2,
    under LBS as under DQS. Opposite directions (a fold of 180 degrees) fall back to the parent's.
    """
    p = _unit(parent_direction, "parent_direction")
    c = _unit(child_direction, "child_direction")
    s = p + c
    n = np.linalg.norm(s)
    return p if n < 1e-9 else s / n


def joint_radius(points, joint_point, parent_direction, child_direction) -> float:
    """Smallest distance of ``points`` from the line through ``joint_point`` along :func:`joint_axis`.

    For the candy wrapper's joint ring (radius r, weights 0.5 / 0.5, twist a): r cos(a / 2) under
    LBS, r under DQS. For the elbow (bend a): r cos(a / 2) under LBS, r under DQS.
    """
    return ring_radius(points, joint_point, joint_axis(parent_direction, child_direction))


def joint_vertices(weights, parents, balance=0.4, share=0.5, ring_width=0.1, least_balance=0.1) -> dict:
    """Vertices shared evenly by each bone and its parent: ``{child index: (M,) int64 indices}``.

    weights : (N, B) float, columns in bone order; parents : (B,) int, -1 for a root.
    A vertex belongs to the joint of child c and parent p when the two carry at least ``share``
    of its total weight and each has at least ``balance`` of their sum (0.4: between 40/60 and
    60/40). These are the vertices LBS pinches most.

    Where no vertex of a joint is that even (Blender's automatic weights: no vertex between
    40/60 and 60/40), the joint ring is found from the weights themselves: the vertices whose
    two bones are closest to even, that is whose smaller share ``min(w_c, w_p) / (w_c + w_p)`` is
    within ``ring_width`` of the joint's largest smaller share, provided that one is at least
    ``least_balance`` (10/90). Joints with no such vertex are left out.
    """
    w = np.asarray(weights, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    if w.ndim != 2 or w.shape[1] != len(parents):
        raise ValueError(f"weights {w.shape} must have one column per bone ({len(parents)})")
    if np.any(parents >= len(parents)):
        raise ValueError("parents index outside the bones")
    total = w.sum(axis=1)
    out = {}
    for child, parent in enumerate(parents):
        if parent < 0:
            continue
        pair = w[:, child] + w[:, parent]
        with np.errstate(invalid="ignore", divide="ignore"):
            smaller = np.where(pair > 0.0, np.minimum(w[:, child], w[:, parent]) / pair, 0.0)
            enough = (pair >= share * total) & (pair > 0.0)
        smaller = np.where(enough, smaller, -1.0)
        ids = np.flatnonzero(smaller >= balance - 1e-9)
        if not len(ids) and len(smaller):
            best = float(smaller.max())
            if best >= least_balance:
                ids = np.flatnonzero(smaller >= best - ring_width - 1e-12)
        if len(ids):
            out[child] = ids
    return out


# Points per block of :func:`_nearest_segment`, times the bones: (block, B, 3) float64 temporaries of at
# most a few MB, whatever the rig (Rigify's 160 deforming bones, or a long mesh on two bones).
_PAIRS_PER_BLOCK = 1 << 17
# Below this many points :func:`distance_to_segments` takes every bone at once (about 26 ns a point and
# bone here), from it one pass per bone (about 20 us a bone, plus 10 ns a point): measured on 200 to
# 100k points and 1 to 160 bones.
_FEW_POINTS = 1024


def _segments(heads, tails):
    heads, tails = _points(heads, "heads"), _points(tails, "tails")
    if heads.shape != tails.shape or len(heads) == 0:
        raise ValueError("heads and tails must be (B, 3) with the same B >= 1")
    return heads, tails


def _nearest_segment(p, heads, tails):
    """``(squared distance (N,), segment (N,) int, t (N,))`` of each point ``p`` (N, 3) float64 to the
    nearest segment ``heads[b] -> tails[b]`` and the parameter of its nearest point there (the first
    segment on a tie): every segment at once, per block of points, in structure of arrays ((n, B) per
    component: no Python loop over the bones, which Rigify has 160 of)."""
    seg = tails - heads
    length2 = np.einsum("bi,bi->b", seg, seg)
    inv = np.divide(1.0, length2, out=np.zeros_like(length2), where=length2 > 0.0)  # a point bone: t = 0
    n = len(p)
    best, which, along = np.empty(n), np.empty(n, np.int64), np.empty(n)
    step = max(1, _PAIRS_PER_BLOCK // len(heads))
    for a in range(0, n, step):
        q = p[a : a + step]
        d = [np.subtract.outer(q[:, c], heads[:, c]) for c in range(3)]  # (n, B) each: p - head
        t = d[0] * seg[:, 0]
        t += d[1] * seg[:, 1]
        t += d[2] * seg[:, 2]
        t *= inv
        np.clip(t, 0.0, 1.0, out=t)
        d2 = np.zeros_like(t)
        for c in range(3):
            d[c] -= t * seg[:, c]
            d2 += d[c] * d[c]
        j = np.argmin(d2, axis=1)
        rows = np.arange(len(j))
        best[a : a + step], which[a : a + step], along[a : a + step] = d2[rows, j], j, t[rows, j]
    return best, which, along


def distance_to_segments(points, heads, tails) -> np.ndarray:
    """(N,) distance of each point from the nearest of the segments ``heads[i] -> tails[i]`` ((B, 3) each).

    With the posed bones, the largest value over the mesh, divided by the same at rest, measures
    the bulge: 1 for a rigid limb, above 1 where the surface swells away from the skeleton.
    """
    heads, tails = _segments(heads, tails)
    if len(heads) > 1 and len(points) < _FEW_POINTS:  # a joint's region of a large rig: all bones at once
        return np.sqrt(_nearest_segment(_points(points), heads, tails)[0])
    x, y, z = _columns(points)
    # Squared distances in structure of arrays (one pass per bone and component, no (N, 3)
    # temporaries), the square root once at the end (it keeps the order: the same minimum).
    n = len(x)
    best = np.full(n, np.inf)
    dx, dy, dz, t, tmp = (np.empty(n) for _ in range(5))
    for head, tail in zip(heads, tails):                      # B is small; N is the long axis
        sx, sy, sz = tail - head
        length2 = sx * sx + sy * sy + sz * sz
        np.subtract(x, head[0], out=dx)
        np.subtract(y, head[1], out=dy)
        np.subtract(z, head[2], out=dz)
        if length2 > 0.0:
            # t = clip((p - head) . segment / |segment|², 0, 1); p - head -= t segment.
            np.multiply(dx, sx, out=t)
            t += np.multiply(dy, sy, out=tmp)
            t += np.multiply(dz, sz, out=tmp)
            t /= length2
            np.clip(t, 0.0, 1.0, out=t)
            dx -= np.multiply(t, sx, out=tmp)
            dy -= np.multiply(t, sy, out=tmp)
            dz -= np.multiply(t, sz, out=tmp)
        np.multiply(dx, dx, out=t)
        t += np.multiply(dy, dy, out=tmp)
        t += np.multiply(dz, dz, out=tmp)
        np.minimum(best, t, out=best)
    return np.sqrt(best, out=best)


def closest_on_segments(points, heads, tails) -> tuple:
    """``(distance (N,), closest (N, 3))``: each point's distance from the nearest segment
    ``heads[i] -> tails[i]`` ((B, 3) each) and the nearest point on it (float64)."""
    heads, tails = _segments(heads, tails)
    d2, which, t = _nearest_segment(_points(points), heads, tails)
    return np.sqrt(d2), heads[which] + t[:, None] * (tails - heads)[which]


def open_boundary(triangles, points=None) -> tuple:
    """The holes of a triangle mesh: ``(edges (E, 2) int64, hole (E,) int64)``.

    ``edges`` are the directed edges (a, b) that no triangle walks as (b, a): the boundary,
    in the winding of the triangles that own them; ``hole`` numbers the connected boundary
    loops 0, 1, ... (by shared vertices). A closed mesh gives two empty arrays.
    ``points`` (N, 3), when given, welds vertices at identical positions first: a UV or normal
    seam (split vertices, as a glTF import makes) is then no hole. The edges name one of the
    welded vertices.
    """
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if points is not None and len(t):
        p = _points(points)
        _, first, welded = np.unique(p, axis=0, return_index=True, return_inverse=True)
        t = first[welded.reshape(-1)][t]
    directed = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    if not len(directed):
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    n = int(directed.max()) + 1
    forward = directed[:, 0] * n + directed[:, 1]
    backward = directed[:, 1] * n + directed[:, 0]
    edges = directed[~np.isin(forward, backward)]
    if not len(edges):
        return edges, np.zeros(0, np.int64)
    # Connected loops by label propagation over the boundary's vertices (few, rest data only).
    vertices, local = np.unique(edges, return_inverse=True)
    local = local.reshape(-1, 2)
    label = np.arange(len(vertices))
    while True:
        low = np.minimum(label[local[:, 0]], label[local[:, 1]])
        new = label.copy()
        np.minimum.at(new, local[:, 0], low)
        np.minimum.at(new, local[:, 1], low)
        new = new[new]                                           # pointer jumping: log steps
        if np.array_equal(new, label):
            break
        label = new
    _, hole = np.unique(label[local[:, 0]], return_inverse=True)
    return edges, hole.reshape(-1).astype(np.int64)


def capped(points, triangles, boundary) -> tuple:
    """``(points (N + H, 3), triangles (T + E, 3))``: the mesh with each hole closed by a fan.

    boundary : :func:`open_boundary`'s ``(edges, hole)``. Each hole gets one new point, the mean
    of its boundary vertices (per boundary edge, so weighted by edge count), and a triangle
    (b, a, centre) per boundary edge (a, b), wound like the mesh. The capped mesh is closed, so
    :func:`signed_volume` of it does not depend on the origin; for an open sleeve it is the
    volume of the sleeve with flat-ish lids: an approximation of what the sleeve encloses.
    """
    p = _points(points)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    edges, hole = boundary
    if not len(edges):
        return p, t
    holes = int(hole.max()) + 1
    centres = np.zeros((holes, 3))
    np.add.at(centres, hole, p[edges[:, 0]])
    centres /= np.bincount(hole, minlength=holes)[:, None]
    lids = np.stack([edges[:, 1], edges[:, 0], len(p) + hole], axis=1)
    return np.concatenate([p, centres]), np.concatenate([t, lids])


def bend_direction(parent_deform, parent_rest_direction, child_direction) -> np.ndarray:
    """(3,) where a joint bends to, in rest space: the posed child direction taken back through
    the parent's deform matrix ``parent_deform`` (4, 4), without its part along the parent's rest
    direction. Its length is the sine of the bend (0 for a straight or twisted joint)."""
    p = _unit(parent_rest_direction, "parent_rest_direction")
    c = _unit(child_direction, "child_direction")
    linear = np.asarray(parent_deform, dtype=np.float64).reshape(4, 4)[:3, :3]
    b = np.linalg.solve(linear, c) if abs(np.linalg.det(linear)) > 1e-12 else c
    n = np.linalg.norm(b)
    b = b / n if n > 0.0 else b
    return b - (b @ p) * p


def outer_side(rest_points, rest_closest, bend, min_bend_degrees=1.0) -> np.ndarray:
    """(N,) bool: the vertices on the outer (convex) side of a joint bending towards ``bend``
    (:func:`bend_direction`, rest space).

    Decided at rest, where it is unambiguous: a vertex is outside when its offset from the
    nearest point of the rest skeleton (``rest_closest``, from :func:`closest_on_segments`) points
    away from the bend, ``(p - closest) . bend < 0``. (Decided on the posed mesh, a deep fold's
    inner vertices that cross a bone would count as outer.) A joint bent by less than
    ``min_bend_degrees`` has no outer side: every vertex counts.
    """
    b = np.asarray(bend, dtype=np.float64).reshape(3)
    rel = _points(rest_points, "rest_points") - _points(rest_closest, "rest_closest")
    if np.linalg.norm(b) < math.sin(math.radians(min_bend_degrees)):
        return np.ones(len(rel), dtype=bool)
    return rel @ b < 0.0


def joint_bulge(points, rest_points, heads, tails, rest_heads, rest_tails, bend, vertices=None,
                floor=1e-6, rest_nearest=None) -> tuple:
    """``(bulge, shrink)`` of a joint: the largest and the smallest ``d' / d - 1`` on its outer side.

    d : each vertex's rest distance from the bones (``rest_heads`` -> ``rest_tails``, (B, 3));
    d' : its posed distance from the posed bones (``heads`` -> ``tails``). ``vertices`` (M,) int
    limits the measure to the joint's vertices (by default all); the outer side is
    :func:`outer_side` of ``bend`` (:func:`bend_direction`). Vertices with ``d <= floor`` times
    the largest d (on a bone) are left out. A positive bulge is the DQS swelling on the outside
    of a bend; a negative shrink is the LBS collapse. ``(None, None)`` when no vertex qualifies.
    ``rest_nearest``: :func:`closest_on_segments` of the measured rest points on the rest bones,
    when the caller keeps it for every frame (it depends on the rest pose only).
    """
    posed = _points(points)
    rest = _points(rest_points, "rest_points")
    if posed.shape != rest.shape:
        raise ValueError(f"points {posed.shape} and rest_points {rest.shape} differ in shape")
    if vertices is not None:
        vertices = np.asarray(vertices, dtype=np.int64).reshape(-1)
        posed, rest = posed[vertices], rest[vertices]
    d_rest, closest = rest_nearest if rest_nearest is not None else closest_on_segments(rest, rest_heads, rest_tails)
    d_posed = distance_to_segments(posed, heads, tails)
    keep = d_rest > floor * (float(d_rest.max()) if len(d_rest) else 0.0)
    keep &= outer_side(rest, closest, bend)
    if not keep.any():
        return None, None
    ratio = d_posed[keep] / d_rest[keep]
    return float(ratio.max() - 1.0), float(ratio.min() - 1.0)


def displacement(a, b) -> np.ndarray:
    """(N,) per-vertex distance between two results of the same mesh, e.g. LBS and DQS."""
    a, b = _points(a, "a"), _points(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"results differ in shape: {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=1)
