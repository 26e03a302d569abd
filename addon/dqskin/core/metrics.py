"""Measures of a skinned result (numpy only): volume, joint radius, displacement.

These are the numbers that tell the candy-wrapper artefact apart from a good deformation:

- :func:`signed_volume` of a closed triangle mesh (divergence theorem), and the ratio to rest;
- :func:`ring_radius`: the smallest distance of a set of vertices (a ring around a joint)
  from an axis line; :func:`joint_radius` takes the axis through a posed joint along the
  bisector of its two bones, which is the ring's own axis under DQS and under LBS;
- :func:`joint_vertices`: the vertices shared evenly by a bone and its parent, the ones that
  pinch (for meshes without rings, such as a glTF character);
- :func:`distance_to_segments`: each vertex's distance from the skeleton (the bones as line
  segments); its largest value against rest is the bulge (DQS swells on the outside of a bend);
- :func:`displacement`: the per-vertex distance between two results (LBS against DQS).

Shapes: points ``(N, 3)``, triangles ``(T, 3)`` int, weights ``(N, B)``, directions ``(3,)``.
"""
from __future__ import annotations

import numpy as np

from . import checks

__all__ = [
    "signed_volume",
    "volume_ratio",
    "distance_to_line",
    "ring_radius",
    "joint_axis",
    "joint_radius",
    "joint_vertices",
    "distance_to_segments",
    "displacement",
]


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
    total = 0.0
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
    return total / 6.0


def volume_ratio(vertices, rest_vertices, triangles) -> float:
    """``signed_volume(vertices) / signed_volume(rest_vertices)`` for one triangle list.

    Raises ValueError when the rest volume is (numerically) zero: an open or flat mesh.
    """
    rest = signed_volume(rest_vertices, triangles)
    scale = float(np.ptp(np.asarray(rest_vertices, dtype=np.float64), axis=0).max()) ** 3
    if abs(rest) <= 1e-12 * max(scale, 1e-30):
        raise ValueError("the rest mesh encloses no volume: is it closed?")
    return signed_volume(vertices, triangles) / rest


def _unit(direction, name) -> np.ndarray:
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    length = np.linalg.norm(d)
    if not (np.isfinite(length) and length > 0.0):
        raise ValueError(f"{name} must be a finite non-zero vector")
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


def joint_vertices(weights, parents, balance=0.4, share=0.5) -> dict:
    """Vertices shared evenly by each bone and its parent: ``{child index: (M,) int64 indices}``.

    weights : (N, B) float, columns in bone order; parents : (B,) int, -1 for a root.
    A vertex belongs to the joint of child c and parent p when the two carry at least ``share``
    of its total weight and each has at least ``balance`` of their sum (0.4: between 40/60 and
    60/40). Joints with no such vertex are left out. These are the vertices LBS pinches most.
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
            even = np.minimum(w[:, child], w[:, parent]) >= balance * pair - 1e-9
            enough = pair >= share * total
        ids = np.flatnonzero(even & enough & (pair > 0.0))
        if len(ids):
            out[child] = ids
    return out


def distance_to_segments(points, heads, tails) -> np.ndarray:
    """(N,) distance of each point from the nearest of the segments ``heads[i] -> tails[i]`` ((B, 3) each).

    With the posed bones, the largest value over the mesh, divided by the same at rest, measures
    the bulge: 1 for a rigid limb, above 1 where the surface swells away from the skeleton.
    """
    x, y, z = _columns(points)
    heads, tails = _points(heads, "heads"), _points(tails, "tails")
    if heads.shape != tails.shape or len(heads) == 0:
        raise ValueError("heads and tails must be (B, 3) with the same B >= 1")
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


def displacement(a, b) -> np.ndarray:
    """(N,) per-vertex distance between two results of the same mesh, e.g. LBS and DQS."""
    a, b = _points(a, "a"), _points(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"results differ in shape: {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=1)
