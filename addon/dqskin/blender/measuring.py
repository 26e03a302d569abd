# SPDX-License-Identifier: GPL-3.0-or-later
"""Measuring a skinned result of a mesh: the bridge from Blender to :mod:`dqskin.core.metrics`.

:func:`measure` takes any (N, 3) result of a mesh object in its local space (dqskin's skin, or the
Armature modifier's evaluated mesh) and returns :class:`Metrics`; :mod:`dqskin.blender.compare`
shows them beside its copies, ``scripts/batch/scene.py`` beside the modifier's renders. What
depends only on the rest mesh and the bind (triangles, joints, rest volume, the bulge's rest
distances) is :func:`rest_data`, cached per mesh while the bind and the rest shape hold; the cache
empties with ``dqskin.blender.caches.clear_caches``.

- volume ratio to rest (signed volume of the triangulated mesh, ``metrics.volume_ratio``);
- joint radius: over the joints of bone and parent (:func:`joint_sets`), the distance of the
  evenly shared vertices (``metrics.joint_vertices``) from the posed joint's axis
  (``metrics.joint_radius``), as a ratio to the same at rest; the most collapsed joint's is reported;
- the joint bulge: on the outer side of each bent joint, the largest ``d' / d - 1`` of its
  vertices (d, d': distance from the bones at rest and posed, ``metrics.joint_bulge``); the
  largest over the joints. Volume hides the DQS bulge (the inner side loses what the outer
  gains); this does not.

An open mesh (an uncapped sleeve) encloses no volume of its own: its volume is measured with each
hole closed by a fan to its boundary's centroid (``metrics.capped``), and ``Metrics.volume_closed``
is False. A measure the mesh or pose does not define is "undefined", with the reason, and the others
are still measured (``Metrics.undefined``): the volume ratio of a mesh enclosing no volume at rest
(a flat card, no faces), the joint radius and bulge at a bone scaled to zero (riggers hide geometry
so). Everything is in the mesh object's local space, where the Armature modifier writes its result.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import bpy
import numpy as np

from ..core import metrics
from ..errors import SkinningError
from . import caches, mesh_io

__all__ = [
    "JointSet",
    "Metrics",
    "METRIC_FIELDS",
    "mesh_arrays",
    "joint_sets",
    "rest_data",
    "measure",
    "most_collapsed",
]

def _triangles(mesh_data) -> np.ndarray:
    mesh_data.calc_loop_triangles()
    triangles = np.empty(len(mesh_data.loop_triangles) * 3, dtype=np.int32)
    mesh_data.loop_triangles.foreach_get("vertices", triangles)
    return triangles.reshape(-1, 3).astype(np.int64)


def mesh_arrays(mesh_object, bind=None):
    """``(rest (N, 3) float64, triangles (T, 3) int64)`` of the mesh, undeformed.

    ``rest`` is what the Armature modifier deforms: the mesh after its shape keys
    (``dqskin.blender.skinning.rest_positions``; ``bind`` supplies their group weights).
    """
    from .skinning import rest_positions

    return rest_positions(mesh_object, bind).astype(np.float64), _triangles(mesh_object.data)


@dataclass(frozen=True)
class JointSet:
    """One joint of bone ``child`` and its parent, and the vertices that share them evenly.

    vertices : (M,) int64, the joint ring (``metrics.joint_vertices``); rest_radius : the joint
    radius of those vertices at rest; region : (R,) int64, every vertex weighted by both bones
    (which carry at least half of its weight): where :func:`measure` looks for the bulge.
    """

    parent: str
    child: str
    vertices: np.ndarray = field(repr=False)
    rest_radius: float
    region: np.ndarray | None = field(default=None, repr=False)


def _inverted(mesh_object, world):
    """``world.inverted()``; SkinningError naming ``mesh_object`` when it is singular (a zero scale of
    the mesh or of a parent on some axis): its local space, where everything is measured, has no inverse."""
    if not abs(world.to_3x3().determinant()) > 1e-30 or not all(math.isfinite(x) for row in world for x in row):
        parent = f" or of its parent '{mesh_object.parent.name}'" if mesh_object.parent is not None else ""
        raise SkinningError(f"{mesh_object.name}: its world transform is singular (a scale of zero on some axis, "
                            f"its own{parent}) or not finite; give it a non-zero scale to compare it")
    return world.inverted()


def _bone_frames(mesh_object, armature_object, posed, depsgraph=None):
    """{bone name: (head (3,), tail (3,))} in the mesh's local space, posed or at rest."""
    if posed and depsgraph is not None:
        armature_object = armature_object.evaluated_get(depsgraph)
        mesh_world = mesh_object.evaluated_get(depsgraph).matrix_world
    else:
        mesh_world = mesh_object.matrix_world
    to_mesh = np.array(_inverted(mesh_object, mesh_world) @ armature_object.matrix_world)
    out = {}
    if posed:
        items = ((b.name, b.head, b.tail) for b in armature_object.pose.bones)
    else:
        items = ((b.name, b.head_local, b.tail_local) for b in armature_object.data.bones)
    for name, head, tail in items:
        ends = np.array([head[:], tail[:]], dtype=np.float64)
        ends = ends @ to_mesh[:3, :3].T + to_mesh[:3, 3]
        out[name] = (ends[0], ends[1])
    return out


def _joint_radius(points, frames, parent, child):
    p_head, p_tail = frames[parent]
    c_head, c_tail = frames[child]
    return metrics.joint_radius(points, c_head, p_tail - p_head, c_tail - c_head)


def joint_sets(mesh_object, balance=0.4, bind=None, rest=None) -> list:
    """The mesh's joints as :class:`JointSet` (bone pairs sharing vertices evenly), rest radii measured.

    ``bind``: the mesh's :class:`dqskin.blender.bind.Bind` (deforming bones only), read when not
    given. ``rest``: (N, 3) rest positions, by default ``skinning.rest_positions`` (after shape keys).
    """
    from .bind import read_bind
    from .skinning import rest_positions

    if bind is None:
        bind = read_bind(mesh_object)
    armature_object = bind.armature_object
    names = list(bind.bone_names)
    dense = np.zeros((bind.vertex_count, len(names)))
    rows = np.repeat(np.arange(bind.vertex_count), bind.indices.shape[1])
    np.add.at(dense, (rows, bind.indices.ravel()), bind.weights.ravel())
    bones = armature_object.data.bones
    parents = []
    for name in names:
        parent = bones[name].parent
        while parent is not None and parent.name not in names:        # skip non-deforming links
            parent = parent.parent
        parents.append(names.index(parent.name) if parent is not None else -1)
    if rest is None:
        rest = rest_positions(mesh_object, bind)
    rest = np.asarray(rest, dtype=np.float64)
    frames = _bone_frames(mesh_object, armature_object, posed=False)
    out = []
    total = dense.sum(axis=1)
    for child, ids in metrics.joint_vertices(dense, parents, balance=balance).items():
        parent = names[parents[child]]
        radius = _joint_radius(rest[ids], frames, parent, names[child])
        pair = dense[:, child] + dense[:, parents[child]]
        both = (dense[:, child] > 0.0) & (dense[:, parents[child]] > 0.0) & (pair >= 0.5 * total)
        if radius > 1e-9:
            out.append(JointSet(parent, names[child], ids, radius, np.flatnonzero(both)))
    return out


@dataclass(frozen=True)
class _RestData:
    """What :func:`measure` needs of the rest mesh; the same for every frame of one bind."""

    key: tuple = field(repr=False)      # what it was computed from, see :func:`rest_data`
    rest: np.ndarray = field(repr=False)
    triangles: np.ndarray = field(repr=False)
    rest_volume: float | None          # None: the rest mesh encloses no volume (see ``volume_undefined``)
    joints: list
    deforming: tuple
    rest_far: float | None
    boundary: tuple = field(repr=False, default=(np.zeros((0, 2), np.int64), np.zeros(0, np.int64)))
    rest_frames: dict = field(repr=False, default_factory=dict)
    tolerance: float = 0.0
    volume_undefined: str | None = None  # why the volume ratio cannot be measured
    bulge_rest: dict = field(repr=False, default_factory=dict)  # joint index -> its region's rest nearest bones

    @property
    def closed(self) -> bool:
        return not len(self.boundary[0])

    def volume(self, points) -> float:
        """Signed volume of ``points`` on the rest triangles, holes capped (see the module docstring)."""
        if self.closed:
            return metrics.signed_volume(points, self.triangles)
        return metrics.signed_volume(*metrics.capped(points, self.triangles, self.boundary))


# Per compared mesh (session id): its _RestData, kept while the bind and the rest shape hold.
_REST_DATA = {}
caches.register(_REST_DATA.clear)


def _rest_key(mesh_object, bind, rest, rest_frames):
    data = mesh_object.data
    frames = np.array([ends for name in bind.bone_names for ends in rest_frames[name]])
    return (bind.signature, len(data.polygons), len(data.loops), rest.tobytes(), frames.tobytes())


def rest_data(mesh_object, bind, rest=None, joints=None, triangles=None):
    """:class:`_RestData` of ``mesh_object`` for ``bind`` (from the cache while nothing changed).

    Recomputed when the bind's signature (vertex count, groups, bones, weights), the face count,
    the rest shape (shape keys) or the bones' rest frames in mesh space changed.
    """
    from .skinning import rest_positions

    if rest is None:
        rest = rest_positions(mesh_object, bind)
    rest = mesh_io.finite_positions(mesh_object, np.asarray(rest, dtype=np.float64), "compare again")
    armature_object = bind.armature_object
    rest_frames = _bone_frames(mesh_object, armature_object, posed=False)
    key = _rest_key(mesh_object, bind, rest, rest_frames)
    uid = getattr(mesh_object, "session_uid", id(mesh_object))
    own = joints is None and triangles is None  # else the caller's: not cached
    cached = _REST_DATA.get(uid)
    if own and cached is not None and cached.key == key:
        return cached
    if triangles is None:
        triangles = _triangles(mesh_object.data)
    if joints is None:
        joints = joint_sets(mesh_object, bind=bind, rest=rest)
    boundary = metrics.open_boundary(triangles, rest)   # seams (split vertices) are no holes
    closed = not len(boundary[0])
    volume_undefined = None
    try:  # a flat mesh (a card, a plane) or one without faces: no volume ratio, the rest is measured
        rest_volume = metrics.enclosed_volume(*((rest, triangles) if closed else
                                                metrics.capped(rest, triangles, boundary)))
    except metrics.Undefined as exc:
        rest_volume = None
        volume_undefined = f"{exc}{'' if closed else ', even with its holes capped'}"
    deforming = tuple(bind.bone_names)
    rest_far = None
    if deforming and len(rest):
        far = metrics.distance_to_segments(rest, [rest_frames[n][0] for n in deforming],
                                           [rest_frames[n][1] for n in deforming]).max()
        rest_far = float(far) if far > 0.0 else None
    from ..core.heatmap import same_tolerance

    data = _RestData(key, rest, triangles, rest_volume, list(joints), deforming, rest_far, boundary,
                     rest_frames, same_tolerance(rest), volume_undefined)
    if own:
        if len(_REST_DATA) > 32:
            _REST_DATA.clear()
        _REST_DATA[uid] = data
    return data


@dataclass
class Metrics:
    """The measures of one skinned result (:func:`measure`); lengths in the mesh's local units.

    volume_ratio : enclosed volume over the rest volume (after shape keys)
    min_joint_radius : the radius (distance of a joint's evenly shared vertices from the posed joint's
        axis) of the most collapsed joint, the one of the smallest ratio to its rest radius (on a
        character, not its thinnest joint: a finger's, the same for every method); None when no vertex
        is shared evenly by a bone and its parent
    min_joint_radius_ratio : that joint's radius over its radius at rest (None: no joint)
    min_joint : the child bone of that joint (None: no joint)
    bulge_ratio : the largest distance of a vertex from the posed deforming bones (as segments)
        over the same at rest; above 1 where the surface swells (DQS at a bend); None without bones
    max_displacement_from_rest : the largest distance of a vertex from its rest position; set by
        :func:`dqskin.blender.compare.update_comparison` (None from :func:`measure` alone)
    bulge : the joint bulge, the largest ``d' / d - 1`` on the outer side of a bent joint (0.1: a
        vertex there stands 10% further from the bones than at rest); None without a joint
    shrink : the smallest ``d' / d - 1`` there (-0.3: the LBS collapse); bulge_joint : the child
        bone of the joint with the largest bulge
    volume_closed : False for an open mesh, whose volume is that of the mesh with its holes capped
        (an approximation; the labels say "capped")
    undefined : ``{field: why}`` for each measure this result does not define: the volume ratio
        of a mesh that encloses no volume at rest (flat, no faces; then ``volume_ratio`` is None),
        a joint whose bone is scaled to zero (no axis: left out of ``min_joint_radius`` and
        ``bulge``, None when it was the only joint). The labels say "undefined" (a value over the
        other joints is marked "*"), the report why.
    """

    volume_ratio: float | None
    min_joint_radius: float | None = None
    min_joint_radius_ratio: float | None = None
    min_joint: str | None = None
    bulge_ratio: float | None = None
    max_displacement_from_rest: float | None = None
    bulge: float | None = None
    shrink: float | None = None
    bulge_joint: str | None = None
    volume_closed: bool = True
    undefined: dict = field(default_factory=dict)

    def __getitem__(self, key):
        """``m["volume_ratio"]``: the dict access of the first releases, for code written against it."""
        if key not in METRIC_FIELDS:
            raise KeyError(key)
        return getattr(self, key)


METRIC_FIELDS = tuple(f.name for f in fields(Metrics))


def measure(mesh_object, positions, depsgraph=None, joints=None, rest=None, triangles=None,
            bind=None) -> Metrics:
    """:class:`Metrics` of one skinned result of ``mesh_object`` at the current frame.

    positions : (N, 3) in the mesh's local space (e.g. ``dqskin.blender.skinning.skin(...)``, or
    the Armature modifier's evaluated mesh). ``joints`` (from :func:`joint_sets`), ``rest`` and
    ``triangles`` (from :func:`mesh_arrays`) and ``bind`` may be passed to skip re-reading them;
    what depends only on the rest mesh (volume, joints, bulge at rest) is cached per bind.
    """
    from .bind import read_bind

    if bind is None:
        bind = read_bind(mesh_object)
    static = rest_data(mesh_object, bind, rest, joints, triangles)
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape != static.rest.shape:
        raise SkinningError(f"{mesh_object.name}: positions {positions.shape} do not match the mesh "
                            f"{static.rest.shape}; a modifier changing the vertex count cannot be measured")
    result = Metrics(volume_ratio=None, volume_closed=static.closed)
    if static.rest_volume is None:
        result.undefined["volume_ratio"] = static.volume_undefined
    else:
        result.volume_ratio = float(static.volume(positions) / static.rest_volume)
    depsgraph = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    frames = _bone_frames(mesh_object, bind.armature_object, posed=True, depsgraph=depsgraph)
    _measure_bulge(result, mesh_object, bind, static, positions, frames, depsgraph)
    if static.deforming and static.rest_far is not None and len(positions):
        posed_far = metrics.distance_to_segments(positions, [frames[n][0] for n in static.deforming],
                                                 [frames[n][1] for n in static.deforming]).max()
        result.bulge_ratio = float(posed_far / static.rest_far)
    radii, ratios, joints, left_out = [], [], [], []
    for joint in static.joints:
        try:
            radii.append(_joint_radius(positions[joint.vertices], frames, joint.parent, joint.child))
        except metrics.Undefined:
            left_out.append(_zero_bones(frames, joint))
            continue
        ratios.append(radii[-1] / joint.rest_radius)
        joints.append(joint)
    if left_out:
        result.undefined["min_joint_radius"] = _left_out_text(left_out)
    if joints:
        most = int(np.argmin(ratios))  # the most collapsed joint: its radius, ratio and name together
        result.min_joint_radius = float(radii[most])
        result.min_joint_radius_ratio = float(ratios[most])
        result.min_joint = joints[most].child
    return result


def _zero_bones(frames, joint):
    """The bone(s) of ``joint`` posed without length (scaled to zero), for a message."""
    zero = [n for n in (joint.parent, joint.child) if not np.linalg.norm(frames[n][1] - frames[n][0]) > 0.0]
    return zero or [joint.child]


def _left_out_text(bones):
    names = sorted({name for group in bones for name in group})
    listed = ", ".join(f"'{n}'" for n in names)
    return (f"bone{'s' if len(names) > 1 else ''} {listed} scaled to zero at this frame: "
            f"{'their joints have' if len(bones) > 1 else 'its joint has'} no axis")


def _bone_deform(mesh_object, armature_object, name, depsgraph):
    """(4, 4) deform matrix of bone ``name`` in the mesh's local space (posed @ rest inverse)."""
    arm = armature_object.evaluated_get(depsgraph)
    mesh_world = mesh_object.evaluated_get(depsgraph).matrix_world
    to_mesh = _inverted(mesh_object, mesh_world) @ arm.matrix_world
    deform = arm.pose.bones[name].matrix @ arm.data.bones[name].matrix_local.inverted()
    return np.array(to_mesh @ deform @ to_mesh.inverted_safe())


def _measure_bulge(result, mesh_object, bind, static, positions, frames, depsgraph):
    """Fill ``result.bulge`` / ``shrink`` / ``bulge_joint`` from the joints' regions."""
    if not static.deforming:
        return
    rest_heads = [static.rest_frames[n][0] for n in static.deforming]
    rest_tails = [static.rest_frames[n][1] for n in static.deforming]
    heads = [frames[n][0] for n in static.deforming]
    tails = [frames[n][1] for n in static.deforming]
    left_out = []
    for index, joint in enumerate(static.joints):
        if joint.region is None or not len(joint.region):
            continue
        rest_head, rest_tail = static.rest_frames[joint.parent]
        head, tail = frames[joint.child]
        try:
            bend = metrics.bend_direction(_bone_deform(mesh_object, bind.armature_object, joint.parent, depsgraph),
                                          rest_tail - rest_head, tail - head)
        except metrics.Undefined:
            left_out.append(_zero_bones(frames, joint))
            continue
        nearest = static.bulge_rest.get(index)
        if nearest is None:  # the same at every frame of this bind: once
            nearest = static.bulge_rest[index] = metrics.closest_on_segments(static.rest[joint.region], rest_heads,
                                                                             rest_tails)
        bulge, shrink = metrics.joint_bulge(positions, static.rest, heads, tails, rest_heads, rest_tails, bend,
                                            vertices=joint.region, rest_nearest=nearest)
        if bulge is None:
            continue
        if result.bulge is None or bulge > result.bulge:
            result.bulge, result.bulge_joint = bulge, joint.child
        result.shrink = shrink if result.shrink is None else min(result.shrink, shrink)
    if left_out:
        result.undefined["bulge"] = _left_out_text(left_out)


def most_collapsed(measured):
    """``(ratio, method, joint)`` of the most collapsed joint over ``measured`` ({method: Metrics}): the
    method whose radius ratio to rest is the smallest, and its joint; None without a measured joint."""
    found = [(m.min_joint_radius_ratio, key, m.min_joint) for key, m in measured.items()
             if m.min_joint_radius_ratio is not None and m.min_joint]
    return min(found) if found else None
