# SPDX-License-Identifier: GPL-3.0-or-later
"""Mesh I/O for skinning: positions in and out of Blender meshes, the shape-key mix, rest normals.

- :func:`read_positions` / :func:`write_positions`: a mesh's stored positions (N, 3) float32, one
  ``foreach_get`` / ``foreach_set`` (through the ``position`` attribute where there is one);
- :func:`rest_positions`: the Armature modifier's input, the mesh after its relative shape keys,
  with :class:`ShapeKeyCache` keeping the key blocks' positions between frames;
- :func:`rest_normals`: Blender's vertex normals of a rest shape (a reused scratch mesh for
  shape-keyed meshes, :func:`release_normals_scratch` removes it);
- :func:`evaluated_positions`: an object's evaluated mesh (its whole stack).

Nothing here skins (that is ``dqskin.blender.skinning``); the only arithmetic is the shape-key
mix Blender itself applies and the renormalisation of normals.
"""
import numpy as np

from ..errors import SkinningError
from . import bind as _bind
from . import caches

__all__ = (
    "read_positions",
    "write_positions",
    "rest_positions",
    "rest_normals",
    "finite_positions",
    "ShapeKeyCache",
    "evaluated_positions",
    "release_normals_scratch",
    "NORMALS_SCRATCH_NAME",
)


def _read_co(collection, n):
    co = np.empty(n * 3, dtype=np.float32)
    collection.foreach_get("co", co)
    return co.reshape(n, 3)


def _position_attribute(mesh):
    attributes = getattr(mesh, "attributes", None)
    position = attributes.get("position") if attributes is not None else None
    if position is not None and position.data_type == "FLOAT_VECTOR" and position.domain == "POINT":
        return position
    return None


def read_positions(mesh):
    """A mesh's stored vertex positions (N, 3) float32.

    Through the ``position`` attribute when there is one (Blender >= 3.5: one memcpy, 40x
    faster than ``vertices.foreach_get("co")``), else through the vertices.
    """
    n = len(mesh.vertices)
    position = _position_attribute(mesh)
    if position is None:
        return _read_co(mesh.vertices, n)
    co = np.empty(n * 3, dtype=np.float32)
    position.data.foreach_get("vector", co)
    return co.reshape(n, 3)


def _read_key(block, n):
    """A shape key's positions (N, 3) float32 (``points`` is the fast path of Blender 4+)."""
    points = getattr(block, "points", None)
    return _read_co(points if points is not None else block.data, n)


class ShapeKeyCache:
    """Shape-key positions kept between frames (for :func:`rest_positions`).

    Holds each key block's positions as read (float64), for one layout of the mesh's keys
    (block names, relative keys, vertex groups, vertex count); a different layout drops
    them by itself. Edits of a key's positions are not seen: :meth:`clear` after them (the
    :class:`Skinner` does, on the same occasions as it re-checks the weights).
    """

    def __init__(self):
        self.layout = None
        self.positions = {}

    def clear(self):
        self.layout = None
        self.positions = {}

    def get(self, layout, block, n):
        if layout != self.layout:
            self.layout, self.positions = layout, {}
        co = self.positions.get(block.name)
        if co is None:
            co = self.positions[block.name] = _read_key(block, n).astype(np.float64)
        return co


def _key_layout(key, n):
    return (n, key.reference_key.name, tuple(
        (b.name, b.relative_key.name if b.relative_key is not None else None, b.vertex_group)
        for b in key.key_blocks
    ))


def shape_key_refusal(mesh_object):
    """Why dqskin cannot skin the shape-key mix ``mesh_object`` hands its modifiers (a reason, without the
    mesh's name), or None: absolute keys, or the Shape Key Lock (pin), which shows one key instead of the mix."""
    key = mesh_object.data.shape_keys
    if key is None or not key.key_blocks:
        return None
    if not key.use_relative:
        return "absolute shape keys are not supported; turn on 'Relative'"
    if mesh_object.show_only_shape_key:
        return "'Shape Key Lock' (pin) is on; turn it off to skin the mix"
    return None


def rest_positions(mesh_object, bind=None, cache=None):
    """The Armature modifier's input (N, 3) float32: the mesh after its relative shape keys.

    Relative keys mix as ``ref + Σ value · w_group · (key − relative_key)`` over unmuted keys
    other than the reference key, ``w_group`` being the key's vertex group (1 without one).
    ``bind`` supplies the group weights (else they are read); ``cache`` (a
    :class:`ShapeKeyCache`) keeps the key blocks' positions between calls (else they are read).
    """
    mesh = mesh_object.data
    n = len(mesh.vertices)
    key = mesh.shape_keys
    if key is None or not key.key_blocks:
        return read_positions(mesh)
    refused = shape_key_refusal(mesh_object)
    if refused:
        raise SkinningError(f"{mesh_object.name}: {refused}")
    reference = key.reference_key
    if cache is None:
        cache = ShapeKeyCache()
    layout = _key_layout(key, n)

    def co(block):
        return cache.get(layout, block, n)

    out = co(reference).copy()
    raw = None
    for block in key.key_blocks:
        if block == reference or block.mute or block.value == 0.0:
            continue
        relative = block.relative_key if block.relative_key is not None else reference
        factor = block.value
        offset = co(block) - co(relative)
        if block.vertex_group and block.vertex_group in mesh_object.vertex_groups:
            if bind is not None:
                w = bind.group_weight(block.vertex_group)
            else:
                raw = raw or _bind.read_raw_weights(mesh_object)
                w = raw.group_weight(mesh_object.vertex_groups[block.vertex_group].index, n)
            out += (factor * w.astype(np.float64))[:, None] * offset
        else:
            out += factor * offset
    return out.astype(np.float32)


#: Blender keeps an infinite float32 coordinate as this (FLT_MAX); no real vertex is there.
_FLT_MAX = float(np.finfo(np.float32).max)


def non_finite_rows(positions):
    """Indices of the rows of ``positions`` (N, 3) that are NaN, infinite or at Blender's stand-in for
    infinity (FLT_MAX): no vertex can be measured, bound or framed there."""
    return np.flatnonzero(~(np.abs(positions) < _FLT_MAX).all(axis=1))  # NaN compares False: bad too


def position_text(position):
    """``("(x, y, z)", note)`` of one such position: the note says when it is Blender's stand-in for infinity."""
    x, y, z = (float(v) for v in position)
    note = "" if np.isnan(position).any() else " (Blender keeps an infinite coordinate as 3.4e+38)"
    return f"({x:.6g}, {y:.6g}, {z:.6g})", note


def finite_positions(mesh_object, positions, again, shape_keys=True):
    """``positions`` (N, 3) of ``mesh_object``; SkinningError naming the mesh and its first vertex that
    is NaN, infinite or at Blender's stand-in for infinity (FLT_MAX): nothing can be measured or bound
    on such a mesh. ``again``: what the user does after the fix ("compare again"); ``shape_keys``: the
    positions are the mix of the shape keys (the message then says so), else the stored ones."""
    rows = non_finite_rows(positions)
    if not len(rows):
        return positions
    at, inf = position_text(positions[rows[0]])
    keys = mesh_object.data.shape_keys
    after = " after its shape keys" if shape_keys and keys is not None and len(keys.key_blocks) > 1 else ""
    where = "its shape keys or " if after else ""
    raise SkinningError(
        f"{mesh_object.name}: vertex {rows[0]} is at {at}{after}, not a finite "
        f"position{inf}; {len(rows)} such in all; fix {where}that vertex (Edit Mode) and {again}")


def _stored_normals(mesh):
    n = len(mesh.vertices)
    normals = np.empty(n * 3, dtype=np.float32)
    if hasattr(mesh, "vertex_normals"):
        mesh.vertex_normals.foreach_get("vector", normals)
    else:  # Blender < 3.5
        mesh.vertices.foreach_get("normal", normals)
    return normals.reshape(n, 3)


# One mesh data-block, reused, in which Blender computes the normals of shape-keyed rest
# shapes (a copy of the last such mesh's topology, without keys; no users, so never saved).
_NORMALS_SCRATCH = {"mesh": None, "source": None, "topology": None}
NORMALS_SCRATCH_NAME = "dqskin normals scratch"


def _topology(mesh):
    return (mesh.session_uid if hasattr(mesh, "session_uid") else id(mesh),
            len(mesh.vertices), len(mesh.edges), len(mesh.polygons), len(mesh.loops))


def _scratch_for(mesh):
    """The scratch mesh, holding ``mesh``'s faces (copied again when they may differ)."""
    import bpy

    scratch = _NORMALS_SCRATCH["mesh"]
    try:
        alive = scratch is not None and scratch.name in bpy.data.meshes
    except ReferenceError:  # a file was loaded meanwhile
        alive = False
    topology = _topology(mesh)
    if alive and _NORMALS_SCRATCH["topology"] == topology:
        return scratch
    if alive:
        bpy.data.meshes.remove(scratch)
    scratch = mesh.copy()
    scratch.name = NORMALS_SCRATCH_NAME
    if scratch.shape_keys is not None:
        # A copied mesh's key is its own; drop it so the positions written are what counts.
        holder = bpy.data.objects.new(NORMALS_SCRATCH_NAME, scratch)
        try:
            holder.shape_key_clear()
        finally:
            bpy.data.objects.remove(holder)
    _NORMALS_SCRATCH.update(mesh=scratch, topology=topology)
    return scratch


@caches.register
def release_normals_scratch():
    """Remove the scratch mesh :func:`rest_normals` keeps for shape-keyed meshes (if any).

    Registered with :mod:`dqskin.blender.caches`: runs on file load and on unregister."""
    import bpy

    scratch, _NORMALS_SCRATCH["mesh"], _NORMALS_SCRATCH["topology"] = _NORMALS_SCRATCH["mesh"], None, None
    try:
        if scratch is not None and scratch.name in bpy.data.meshes:
            bpy.data.meshes.remove(scratch)
    except ReferenceError:
        pass


def rest_normals(mesh_object, positions, fresh_topology=False):
    """Vertex normals (N, 3) float32 of the rest shape ``positions``.

    Blender's stored normals when the shape keys leave the mesh as stored; else Blender's
    normals of ``positions``, computed in one reused scratch mesh (written, updated, read:
    no mesh created per frame). ``fresh_topology``: copy the faces again (after a rebind).
    """
    mesh = mesh_object.data
    if mesh.shape_keys is None or np.array_equal(read_positions(mesh), positions):
        return _stored_normals(mesh)
    if fresh_topology:
        _NORMALS_SCRATCH["topology"] = None
    scratch = _scratch_for(mesh)
    write_positions(scratch, positions)
    return _stored_normals(scratch)


def write_positions(mesh_data, positions):
    """Write (N, 3) ``positions`` into ``mesh_data``'s vertices (one foreach_set) and update it.

    Pass a mesh you own (a preview's copy); this writes whatever mesh it is given.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    n = len(mesh_data.vertices)
    if positions.shape != (n, 3):
        raise ValueError(f"{mesh_data.name}: expected positions of shape ({n}, 3), got {positions.shape}")
    # The sum is finite exactly when no value is NaN or Inf, unless it overflows (then look at
    # every value): one pass at ~2x the speed of isfinite().all() (1M vertices: 0.6 vs 1.2 ms).
    with np.errstate(over="ignore", invalid="ignore"):
        total = positions.sum()
    if not np.isfinite(total) and not np.isfinite(positions).all():
        raise ValueError(f"{mesh_data.name}: positions contain NaN or Inf")
    position = _position_attribute(mesh_data)
    if position is not None:
        position.data.foreach_set("vector", positions.ravel())
    else:
        mesh_data.vertices.foreach_set("co", positions.ravel())
    mesh_data.update()


def evaluated_positions(obj, depsgraph=None):
    """Vertex positions (N, 3) float32 of ``obj``'s evaluated mesh (its whole modifier stack,
    shape keys, Mesh Cache, ...), in its local space. ``depsgraph`` defaults to the context's."""
    if depsgraph is None:
        import bpy

        depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        return read_positions(mesh)
    finally:
        evaluated.to_mesh_clear()
