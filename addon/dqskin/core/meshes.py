# SPDX-License-Identifier: GPL-3.0-or-later
"""Procedural meshes and weight rules for the sample rigs (numpy only).

A sample rig's mesh is either read from a file (glTF, by Blender's importer) or made here:
a capped cylinder with rings of vertices along an axis. The weight rules turn a vertex's
position along the bone chain into bone weights. Nothing here imports bpy or trimesh, so the
add-on's rig builder runs inside any Blender; trimesh (tests, scripts) reads the same arrays.

Shapes: vertices ``(N, 3)`` float64, triangles ``(T, 3)`` int64, quads ``(Q, 4)`` int64,
weights ``(N, B)`` float64 (a dense table, one column per bone, rows sum to 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CylinderMesh",
    "cylinder",
    "chain_coordinate",
    "band_weights",
    "nearest_bone_weights",
]


@dataclass(frozen=True)
class CylinderMesh:
    """A capped cylinder with ``rings`` rings of ``segments`` vertices each, plus two cap centres.

    Vertex order: ring 0 (at ``start``) to ring ``rings - 1`` (at ``end``), each ring's vertices
    counter-clockwise about the axis; then the start cap centre, then the end cap centre.

    Attributes
    ----------
    vertices : (N, 3) float64, N = rings * segments + 2
    quads : (Q, 4) int64, the side faces, Q = (rings - 1) * segments, outward winding
    cap_triangles : (2 * segments, 3) int64, the two triangle fans, outward winding
    ring_of_vertex : (N,) int64, the ring of each vertex; the cap centres belong to the end rings
    radius, start, end : the defining values
    """

    vertices: np.ndarray
    quads: np.ndarray
    cap_triangles: np.ndarray
    ring_of_vertex: np.ndarray
    radius: float
    start: np.ndarray
    end: np.ndarray

    @property
    def rings(self) -> int:
        return int(self.ring_of_vertex.max()) + 1

    @property
    def segments(self) -> int:
        return len(self.cap_triangles) // 2

    @property
    def triangles(self) -> np.ndarray:
        """(T, 3) int64: every quad split into two triangles, then the caps. A closed surface."""
        q = self.quads
        sides = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        return np.concatenate([sides, self.cap_triangles])

    @property
    def polygons(self) -> list:
        """Faces as a list of vertex-index lists (quads and cap triangles), for ``Mesh.from_pydata``."""
        return self.quads.tolist() + self.cap_triangles.tolist()

    def ring(self, index: int) -> np.ndarray:
        """(segments,) int64 vertex indices of ring ``index`` (cap centres excluded)."""
        if not -self.rings <= index < self.rings:
            raise ValueError(f"ring {index} out of range for {self.rings} rings")
        index %= self.rings
        return np.arange(index * self.segments, (index + 1) * self.segments, dtype=np.int64)


def _unit_frame(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors u, v with (u, v, direction) right-handed and orthonormal."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, direction)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    return u, v


def cylinder(radius=0.5, start=(0.0, 0.0, 0.0), end=(2.0, 0.0, 0.0), rings=21, segments=32) -> CylinderMesh:
    """A closed cylinder of ``radius`` from ``start`` to ``end`` with evenly spaced rings.

    ``rings`` >= 2 counts both end rings, so ring ``i`` lies at ``start + i / (rings - 1) * (end - start)``;
    an odd count puts a ring exactly half-way (the candy wrapper's joint ring). ``segments`` >= 3.
    Raises ValueError on a non-positive or non-finite radius, a zero-length axis or too few rings/segments.
    """
    start = np.asarray(start, dtype=np.float64).reshape(3)
    end = np.asarray(end, dtype=np.float64).reshape(3)
    radius = float(radius)
    if not (np.isfinite(radius) and radius > 0.0):
        raise ValueError(f"cylinder radius must be a positive number, got {radius}")
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(end))):
        raise ValueError("cylinder start and end must be finite")
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length <= 0.0:
        raise ValueError("cylinder start and end must differ")
    rings, segments = int(rings), int(segments)
    if rings < 2 or segments < 3:
        raise ValueError(f"cylinder needs rings >= 2 and segments >= 3, got {rings} and {segments}")

    direction = axis / length
    u, v = _unit_frame(direction)
    angle = 2.0 * np.pi * np.arange(segments) / segments
    circle = radius * (np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v)      # (S, 3)
    centres = start + np.linspace(0.0, 1.0, rings)[:, None] * axis                     # (R, 3)
    ring_vertices = (centres[:, None, :] + circle[None, :, :]).reshape(-1, 3)
    vertices = np.concatenate([ring_vertices, start[None], end[None]])

    ring_start = np.arange(rings - 1)[:, None] * segments
    j = np.arange(segments)[None, :]
    jn = (j + 1) % segments
    # Counter-clockwise about +direction, so (a, a_next, b_next, b) faces outward.
    quads = np.stack(
        [ring_start + j, ring_start + jn, ring_start + segments + jn, ring_start + segments + j], axis=-1
    ).reshape(-1, 4)
    start_centre, end_centre = rings * segments, rings * segments + 1
    last = (rings - 1) * segments
    jj, jjn = np.arange(segments), (np.arange(segments) + 1) % segments
    start_cap = np.stack([np.full(segments, start_centre), jjn, jj], axis=-1)          # faces -direction
    end_cap = np.stack([np.full(segments, end_centre), last + jj, last + jjn], axis=-1)  # faces +direction
    ring_of_vertex = np.concatenate([np.repeat(np.arange(rings), segments), [0, rings - 1]])
    return CylinderMesh(
        vertices=vertices,
        quads=quads.astype(np.int64),
        cap_triangles=np.concatenate([start_cap, end_cap]).astype(np.int64),
        ring_of_vertex=ring_of_vertex.astype(np.int64),
        radius=radius,
        start=start,
        end=end,
    )


def chain_coordinate(points, heads, tails) -> tuple[np.ndarray, np.ndarray]:
    """Position of each point along a straight chain of bones, and the chain's joint coordinates.

    points : (N, 3); heads, tails : (B, 3), bones in chain order, tail of one = head of the next
    (not checked beyond collinearity). Returns ``(s, joints)``: s (N,) the distance along the chain
    from the first head, measured along the chain's direction; joints (B + 1,) the coordinates of
    each head and of the last tail. Raises ValueError when the bones are not collinear.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    heads = np.asarray(heads, dtype=np.float64).reshape(-1, 3)
    tails = np.asarray(tails, dtype=np.float64).reshape(-1, 3)
    if len(heads) != len(tails) or len(heads) == 0:
        raise ValueError("chain needs as many heads as tails, at least one bone")
    origin = heads[0]
    direction = tails[-1] - origin
    length = np.linalg.norm(direction)
    if length <= 0.0:
        raise ValueError("chain has zero length")
    direction /= length
    ends = np.concatenate([heads, tails[-1:]]) - origin
    off_axis = np.linalg.norm(ends - np.outer(ends @ direction, direction), axis=1)
    if np.any(off_axis > 1e-6 * max(1.0, length)):
        raise ValueError("the 'band' weight rule needs the bones on one straight line in rest pose")
    return (points - origin) @ direction, ends @ direction


def band_weights(s, joints, width) -> np.ndarray:
    """Weights (N, B) for points at chain coordinates ``s`` over bones ``[joints[i], joints[i + 1]]``.

    A point belongs fully to the bone it lies on, except within ``width / 2`` of an inner joint,
    where its weight moves linearly from the parent bone to the child: exactly 0.5 / 0.5 at the
    joint. Points before the first head or past the last tail belong to the end bones.
    ``width`` must be positive and at most the shortest bone's length (bands may not overlap).
    """
    s = np.asarray(s, dtype=np.float64).reshape(-1)
    joints = np.asarray(joints, dtype=np.float64).reshape(-1)
    bone_count = len(joints) - 1
    if bone_count < 1 or np.any(np.diff(joints) <= 0.0):
        raise ValueError("joints must be strictly increasing, at least two values")
    width = float(width)
    if not (width > 0.0 and width <= np.diff(joints).min() + 1e-12):
        raise ValueError(f"band width {width} must be in (0, shortest bone length {np.diff(joints).min():.6g}]")
    weights = np.zeros((len(s), bone_count))
    bone = np.clip(np.searchsorted(joints, s, side="right") - 1, 0, bone_count - 1)
    weights[np.arange(len(s)), bone] = 1.0
    for j in range(1, bone_count):                     # inner joint j between bones j - 1 and j
        t = (s - joints[j]) / width + 0.5
        inside = (t > 0.0) & (t < 1.0)
        weights[inside, :] = 0.0
        weights[inside, j - 1] = 1.0 - t[inside]
        weights[inside, j] = t[inside]
    return weights


def nearest_bone_weights(points, heads, tails) -> np.ndarray:
    """Weights (N, B): 1 for the bone whose segment is nearest to the point, 0 elsewhere (ties: first)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    heads = np.asarray(heads, dtype=np.float64).reshape(-1, 3)
    tails = np.asarray(tails, dtype=np.float64).reshape(-1, 3)
    seg = tails - heads                                                    # (B, 3)
    seg_len2 = np.maximum(np.einsum("bi,bi->b", seg, seg), 1e-30)
    rel = points[:, None, :] - heads[None, :, :]                           # (N, B, 3)
    t = np.clip(np.einsum("nbi,bi->nb", rel, seg) / seg_len2, 0.0, 1.0)
    nearest = heads[None] + t[..., None] * seg[None]
    distance = np.linalg.norm(points[:, None, :] - nearest, axis=-1)
    weights = np.zeros((len(points), len(heads)))
    weights[np.arange(len(points)), np.argmin(distance, axis=1)] = 1.0
    return weights
