# SPDX-License-Identifier: GPL-3.0-or-later
"""The bind: a mesh's vertex-group weights as dense per-vertex influence arrays.

Blender stores each vertex's weights as a short list of ``(group index, weight)`` entries, in
an order of their own (``MDeformVert.dw``). The Armature modifier walks that list in order
and DQS's hemisphere sign flip depends on it, so the bind keeps it: slot ``j`` of vertex
``i`` is the ``j``-th entry of that vertex that names a deforming bone and has a non-zero
weight (the modifier skips zero weights and groups that name no deforming bone).

Reading: each ``bmesh`` deform-layer entry (``BMDeformVert``) returns its group indices and
weights, in ``MDeformVert`` order, from one C call each (``keys()``, ``values()``), chained
straight into numpy. That is the fastest honest path from Python we measured: 0.25 s for
200k vertices x 4 influences (0.1 s of it ``from_mesh``), against 0.45 s walking
``mesh.vertices[i].groups`` and 0.55 s with a ``foreach_get`` per vertex.

Signature (what the deformation depends on, see :func:`signature`): the vertex count, the
armature, its deforming bones, the names of the vertex groups that name a deforming bone (in
order), the deforming B-Bones' segment counts and mapping modes, and a CRC-32 of the packed
slots (``indices``, ``weights``, ``has_bone_group``). Groups
that name no bone (a mask, the Blend method's factor group, a cloth pin group) are not in it:
creating, filling or deleting one leaves the bind fresh. :func:`cheap_signature` is all but the
CRC and costs microseconds. When to compare which is ``dqskin.blender.freshness``'s business.

The Geometry Nodes route (a *Named Attribute* -> *Store Named Attribute* pair per group, then
``foreach_get``) reads dense per-group weights faster, but it loses each vertex's entry order,
which Blender's DQS sign rule depends on; binds and weight checks therefore read through bmesh.
"""
import operator
import zlib
from itertools import chain
from dataclasses import dataclass, field

import numpy as np

from ..errors import SkinningError

__all__ = ("Bind", "RawWeights", "read_raw_weights", "read_bind", "signature", "cheap_signature",
           "bone_groups", "slots_crc", "dense_slots")


_error = SkinningError


@dataclass(frozen=True)
class RawWeights:
    """A mesh's vertex-group entries, in each vertex's own order (CSR layout).

    counts : (N,) int32   entries per vertex
    groups : (M,) int32   vertex-group index of each entry
    weights : (M,) float32
    """

    counts: np.ndarray
    groups: np.ndarray
    weights: np.ndarray

    def crc(self):
        crc = zlib.crc32(self.counts.tobytes())
        crc = zlib.crc32(self.groups.tobytes(), crc)
        return zlib.crc32(self.weights.tobytes(), crc)

    def group_weight(self, group_index, vertex_count):
        """Dense (N,) float32 weight of one vertex group; 0 where a vertex is not in it."""
        out = np.zeros(vertex_count, dtype=np.float32)
        hit = self.groups == group_index
        vertex = np.repeat(np.arange(vertex_count, dtype=np.int32), self.counts)
        out[vertex[hit]] = self.weights[hit]
        return out


@dataclass(frozen=True)
class Bind:
    """Dense weights of a mesh bound to an armature.

    armature_object : the armature whose bones ``bone_names`` name
    bone_names : tuple of B str, the deforming bones that some vertex group names,
        in vertex-group order; ``indices`` index into it
    indices : (N, k) int32, bone index per slot (0 in unused slots)
    weights : (N, k) float32, weight per slot (0 in unused slots), not normalised
    has_bone_group : (N,) bool, the vertex has an entry naming a deforming bone (even of
        weight 0); the modifier uses envelopes only for vertices without one
    group_names : tuple of str, all of the mesh's vertex groups, in order
    signature : tuple, see :func:`signature`
    raw : RawWeights, all entries (for mask, blend-factor and shape-key groups); a weight
        check may replace it (``dataclasses.replace``) when only groups naming no bone changed
    """

    armature_object: object
    bone_names: tuple
    indices: np.ndarray
    weights: np.ndarray
    has_bone_group: np.ndarray
    group_names: tuple
    signature: tuple
    raw: RawWeights = field(repr=False)

    @property
    def vertex_count(self):
        return self.indices.shape[0]

    def unweighted_count(self):
        """How many vertices have no weight for a deforming bone (total <= 1e-4): they stay at rest, as
        under Blender's Armature modifier."""
        from ..core.layout import WEIGHT_EPSILON

        return int(np.count_nonzero(self.weights.sum(axis=1, dtype=np.float64) <= WEIGHT_EPSILON))

    def group_weight(self, name):
        """Dense (N,) float32 weight of the vertex group ``name``, or None when there is none."""
        try:
            index = self.group_names.index(name)
        except ValueError:
            return None
        return self.raw.group_weight(index, self.vertex_count)


def _check_mode(mesh_object):
    if mesh_object.mode == "EDIT":
        raise _error(
            f"{mesh_object.name}: the mesh is in Edit Mode, where its stored vertices and "
            "weights are out of date; leave Edit Mode first"
        )


#: Vertices read per step of :func:`read_raw_weights` (one ``progress`` call each).
CHUNK_VERTICES = 65536
#: Share of a bind's time spent before the chunks (``bmesh.from_mesh``), for ``progress``.
_FROM_MESH_SHARE = 0.3
#: Share of a bind's time after the chunks (packing into slots, the signature), for ``progress``.
_PACK_SHARE = 0.1


def _report(progress, fraction):
    if progress is not None:
        progress(min(1.0, max(0.0, float(fraction))))


def read_raw_weights(mesh_object, progress=None):
    """All vertex-group entries of ``mesh_object``'s mesh as :class:`RawWeights`.

    ``progress``: optional callable taking a fraction in [0, 1]: called after ``from_mesh`` and
    after each chunk of :data:`CHUNK_VERTICES` vertices, with increasing fractions ending at 1.
    """
    import bmesh

    _check_mode(mesh_object)
    mesh = mesh_object.data
    n = len(mesh.vertices)

    def empty():
        _report(progress, 1.0)
        empty_i = np.zeros(0, dtype=np.int32)
        return RawWeights(np.zeros(n, dtype=np.int32), empty_i, np.zeros(0, dtype=np.float32))

    if n == 0 or not mesh_object.vertex_groups:
        return empty()
    bm = bmesh.new()
    try:
        bm.from_mesh(mesh)
        layer = bm.verts.layers.deform.active
        if layer is None:
            return empty()
        _report(progress, _FROM_MESH_SHARE)
        # Each BMDeformVert lists its entries in MDeformVert order; keys() and values() are
        # single C calls, chained straight into numpy without per-entry Python objects kept.
        dverts = list(map(operator.itemgetter(layer), bm.verts))
        kind = type(dverts[0])
        counts = np.fromiter(map(len, dverts), dtype=np.int32, count=n)
        groups, weights = [], []
        for start in range(0, n, CHUNK_VERTICES):
            part = dverts[start:start + CHUNK_VERTICES]
            m = int(counts[start:start + CHUNK_VERTICES].sum())
            groups.append(np.fromiter(chain.from_iterable(map(kind.keys, part)), dtype=np.int32, count=m))
            weights.append(np.fromiter(chain.from_iterable(map(kind.values, part)), dtype=np.float32, count=m))
            done = min(n, start + CHUNK_VERTICES) / n
            _report(progress, _FROM_MESH_SHARE + (1.0 - _FROM_MESH_SHARE) * done)
    finally:
        bm.free()
    return RawWeights(counts, np.concatenate(groups), np.concatenate(weights))


def bone_groups(group_names, deforming):
    """The names among ``group_names`` that name a bone in ``deforming`` (a set), in order."""
    return tuple(name for name in group_names if name in deforming)


def cheap_signature(mesh_object, armature_object, group_names=None):
    """(vertex count, armature name, its deforming bones, the groups naming them, its deforming
    B-Bones as (name, segments, mapping mode)): no weight read.

    The B-Bones are in it because their segment count and mapping mode decide how the bind's
    weights split over segments: changing either makes the bind stale (a rebind, not a wrong skin).
    ``group_names``: the mesh's vertex-group names when the caller has them already.
    """
    from .armature import deforming_bone_names

    if group_names is None:
        group_names = tuple(mesh_object.vertex_groups.keys())  # one C call, not an object per group
    if armature_object is None:
        return (len(mesh_object.data.vertices), None, (), (), ())
    deforming = deforming_bone_names(armature_object)
    return (
        len(mesh_object.data.vertices),
        armature_object.name,
        deforming,
        bone_groups(group_names, set(deforming)),
        _bbones(armature_object),
    )


def _bbones(armature_object):
    """((name, segments, mapping mode), ...) of the deforming B-Bones: two ``foreach_get`` calls,
    then one attribute per B-Bone."""
    bones = armature_object.data.bones
    n = len(bones)
    segments = np.zeros(n, dtype=np.int32)
    deform = np.zeros(n, dtype=bool)
    bones.foreach_get("bbone_segments", segments)
    bones.foreach_get("use_deform", deform)
    hits = np.flatnonzero((segments > 1) & deform)
    if not len(hits):
        return ()
    names = bones.keys()
    return tuple((names[i], int(segments[i]), getattr(bones[i], "bbone_mapping_mode", "STRAIGHT")) for i in hits)


def slots_crc(indices, weights, has_bone_group):
    """CRC-32 of a bind's packed slots (what the kernels and the envelope check read)."""
    crc = zlib.crc32(np.ascontiguousarray(indices, dtype=np.int32).tobytes())
    crc = zlib.crc32(np.ascontiguousarray(weights, dtype=np.float32).tobytes(), crc)
    return zlib.crc32(np.ascontiguousarray(has_bone_group, dtype=bool).tobytes(), crc)


def _group_to_bone(group_names, bone_names):
    bone_of = {name: i for i, name in enumerate(bone_names)}
    return np.array([bone_of.get(name, -1) for name in group_names], dtype=np.int32)


def dense_slots(raw, group_names, bone_names):
    """(indices, weights, has_bone_group) of ``raw`` for ``bone_names``, as :func:`read_bind` packs them."""
    return _dense(raw, _group_to_bone(group_names, bone_names))


def signature(mesh_object, armature_object, raw=None):
    """:func:`cheap_signature` plus :func:`slots_crc` of the slots packed from ``raw`` (read if None)."""
    if raw is None:
        raw = read_raw_weights(mesh_object)
    group_names = tuple(mesh_object.vertex_groups.keys())
    cheap = cheap_signature(mesh_object, armature_object, group_names)
    return cheap + (slots_crc(*dense_slots(raw, group_names, cheap[3])),)


def _dense(raw, group_to_bone):
    """Keep entries that name a bone and weigh > 0, in order; pack them into (N, k) slots."""
    n = raw.counts.shape[0]
    vertex = np.repeat(np.arange(n, dtype=np.int32), raw.counts)
    valid = (raw.groups >= 0) & (raw.groups < group_to_bone.shape[0])
    bone = np.full(raw.groups.shape, -1, dtype=np.int32)
    bone[valid] = group_to_bone[raw.groups[valid]]
    names_bone = bone >= 0
    has_bone_group = np.zeros(n, dtype=bool)
    has_bone_group[vertex[names_bone]] = True
    keep = names_bone & (raw.weights != 0)
    kv, kb, kw = vertex[keep], bone[keep], raw.weights[keep]
    per_vertex = np.bincount(kv, minlength=n).astype(np.int32)
    k = int(per_vertex.max()) if n else 0
    starts = np.zeros(n, dtype=np.int64)
    np.cumsum(per_vertex[:-1], out=starts[1:])
    slot = np.arange(kv.shape[0], dtype=np.int64) - starts[kv]
    indices = np.zeros((n, k), dtype=np.int32)
    weights = np.zeros((n, k), dtype=np.float32)
    indices[kv, slot] = kb
    weights[kv, slot] = kw
    return indices, weights, has_bone_group


def read_bind(mesh_object, armature_object=None, raw=None, progress=None):
    """Read ``mesh_object``'s weights for its armature into a :class:`Bind`.

    ``armature_object`` defaults to the object of the mesh's Armature modifier. Vertex groups
    that name no deforming bone (masks, pin groups, the blend-factor group) are ignored, as
    the modifier ignores them. ``k`` is the largest number of influences of any vertex.

    ``raw`` reuses weights just read by :func:`read_raw_weights`.

    ``progress``: optional callable taking a fraction in [0, 1] (e.g. to drive
    ``WindowManager.progress_update``): called per chunk of :data:`CHUNK_VERTICES` vertices
    read, with increasing fractions, and with 1.0 once the bind is complete.

    Raises SkinningError when there is no armature, no vertex group, or no vertex group
    naming a deforming bone.
    """
    from .armature import deforming_bone_names

    if armature_object is None:
        from .modifier import modifier_settings

        armature_object = modifier_settings(mesh_object).armature_object
    if not mesh_object.vertex_groups:
        raise _error(
            f"{mesh_object.name}: the mesh has no vertex groups; weight it to "
            f"'{armature_object.name}' (e.g. Parent > With Automatic Weights)"
        )
    if not armature_object.data.bones:
        raise _error(f"{mesh_object.name}: its armature '{armature_object.name}' has no bones; "
                     "add bones, then weight the mesh to them")
    deforming = set(deforming_bone_names(armature_object))
    if not deforming:
        raise _error(f"{mesh_object.name}: no bone of '{armature_object.name}' deforms; "
                     "turn on the Deform option of the bones that should move the mesh")
    group_names = tuple(mesh_object.vertex_groups.keys())
    bone_names = bone_groups(group_names, deforming)
    if not bone_names:
        raise _error(
            f"{mesh_object.name}: none of its {len(group_names)} vertex groups names a "
            f"deforming bone of '{armature_object.name}'; rename the groups after the bones "
            "or turn on the bones' Deform option"
        )
    group_to_bone = _group_to_bone(group_names, bone_names)
    if raw is None and progress is None:
        raw = read_raw_weights(mesh_object)
    elif raw is None:
        def scaled(fraction):
            progress(fraction * (1.0 - _PACK_SHARE))

        raw = read_raw_weights(mesh_object, progress=scaled)
    indices, weights, has_bone_group = _dense(raw, group_to_bone)
    cheap = cheap_signature(mesh_object, armature_object, group_names)
    bind = Bind(
        armature_object=armature_object,
        bone_names=bone_names,
        indices=indices,
        weights=weights,
        has_bone_group=has_bone_group,
        group_names=group_names,
        signature=cheap + (slots_crc(indices, weights, has_bone_group),),
        raw=raw,
    )
    _report(progress, 1.0)
    return bind
