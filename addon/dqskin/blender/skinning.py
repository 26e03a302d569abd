"""Skin a Blender mesh with dqskin's LBS, DQS or blended kernels, as its Armature modifier would.

One frame is a short list of passes (:meth:`Skinner.evaluate`):

1. ``modifier_settings``  the Armature modifier's object, mask group and flags; refuse what
                          it would compute differently (envelopes, multi-modifier, ...);
2. ``refresh bind``       rebind when the mesh changed since the bind (logged);
3. ``rest_positions``     the modifier's input: the mesh after its shape keys;
4. ``deform_matrices``    the bones' matrices, in mesh space when the object-space change is
                          rigid, else in armature space with the points taken there and back
                          (exactly what the modifier does);
5. the core kernel        ``dqskin.core.skinning.lbs`` / ``dqs`` / ``blend``;
6. the modifier's mask    ``co += w_mask · (deformed − co)``.

Results are (N, 3) float32 in the mesh object's local space, like the modifier's output.
Nothing here writes into the user's mesh; :func:`write_positions` writes positions into a
mesh you pass (a preview's own copy, see ``dqskin.blender.preview``).

What the modifier receives but we refuse, with a :class:`SkinningError` saying what to do:
enabled modifiers above the Armature modifier, absolute or pinned shape keys, more than one
Armature modifier, "Multi Modifier", the legacy "Armature" parent type, B-Bones, "Envelope
Multiply", Edit Mode, and envelopes (accepted when every vertex has a group naming a
deforming bone: then the modifier uses no envelope, see ``armature_deform.cc``).

The pose is read from ``depsgraph`` (default: ``bpy.context.evaluated_depsgraph_get()``, which
evaluates the scene first if needed). Shape-key values are read from the original data,
which Blender keeps in sync with the active depsgraph's animation and drivers.

A bone turned by exactly 180° relative to another sits on Blender's own DQS discontinuity
(the blend of q and −q): the core uses Blender's canonical quaternion (w ≥ 0) and its
running-sum sign rule, so we land on the same side as the modifier (tested at 180°).
"""
import logging

import numpy as np

from ..errors import SkinningError
from . import armature as _armature
from . import bind as _bind
from .modifier import ModifierSettings, modifier_settings

__all__ = (
    "SkinningError",
    "ModifierSettings",
    "modifier_settings",
    "rest_positions",
    "Skinner",
    "skin",
    "skin_normals",
    "rebind",
    "write_positions",
    "read_positions",
    "evaluated_positions",
    "armature_modifier_result",
    "method_from_settings",
    "release_normals_scratch",
    "METHODS",
)

log = logging.getLogger(__name__)

METHODS = ("lbs", "dqs", "blend")

# Meshes up to this many vertices get their weights re-read (CRC) on every evaluate (about
# 6 ms at 5000 vertices x 4 influences); above it only in Weight Paint mode, when the
# object's mode changed since the last evaluate, or on request (Skinner.rebind).
FULL_CHECK_VERTICES = 5000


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
    if not key.use_relative:
        raise SkinningError(
            f"{mesh_object.name}: absolute shape keys are not supported; turn on 'Relative'"
        )
    if mesh_object.show_only_shape_key:
        raise SkinningError(
            f"{mesh_object.name}: 'Shape Key Lock' (pin) is on; turn it off to skin the mix"
        )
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


def _check_method(method):
    method = str(method).lower()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    return method


def method_from_settings(mesh_object, default="dqs"):
    """``(method, blend_group)`` from the add-on's per-object settings ``Object.dqskin``.

    The method in this module's spelling ("lbs", "dqs", "blend") and the blend group's name, or
    None when none is chosen. Without the settings (the add-on not registered): ``(default, None)``.
    """
    settings = getattr(mesh_object, "dqskin", None)
    if settings is None:
        return _check_method(default), None
    return _check_method(settings.method), (settings.blend_group or None)


def _blend_group_name(mesh_object, blend_group):
    if blend_group:
        return blend_group
    settings = getattr(mesh_object, "dqskin", None)
    name = getattr(settings, "blend_group", "") if settings is not None else ""
    if not name:
        raise SkinningError(
            f"{mesh_object.name}: method 'blend' needs a vertex group with the per-vertex "
            "factor (0 = LBS, 1 = DQS); choose the Blend Group"
        )
    return name


def _apply_affine(matrix, points):
    """(4, 4) affine matrix applied to (N, 3) float32 points, in float32."""
    m = np.asarray(matrix, dtype=np.float32)
    return points @ m[:3, :3].T + m[:3, 3]


def _unit(vectors):
    """Rows of ``vectors`` scaled to length 1 (zero rows stay zero), in their own precision."""
    vectors = np.asarray(vectors)
    if vectors.dtype != np.float64:
        vectors = vectors.astype(np.float32)
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.divide(vectors, length, out=np.array(vectors), where=length > 0)


def _apply_normal_matrix(matrix, normals):
    """Normals (N, 3) under the affine ``matrix``: its inverse transpose, renormalised."""
    m = np.linalg.inv(np.asarray(matrix, dtype=np.float64)[:3, :3]).T.astype(np.float32)
    return _unit(normals @ m.T)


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


def release_normals_scratch():
    """Remove the scratch mesh :func:`skin_normals` keeps for shape-keyed meshes (if any)."""
    import bpy

    scratch, _NORMALS_SCRATCH["mesh"], _NORMALS_SCRATCH["topology"] = _NORMALS_SCRATCH["mesh"], None, None
    try:
        if scratch is not None and scratch.name in bpy.data.meshes:
            bpy.data.meshes.remove(scratch)
    except ReferenceError:
        pass


def _rest_normals(mesh_object, positions, fresh_topology=False):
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


def _object_mode(obj):
    return getattr(obj, "mode", "OBJECT")


class Skinner:
    """A mesh bound once and skinned per frame.

    ``Skinner(mesh_object, method="dqs", blend_group=None, weight_check="auto", bind=None)``;
    ``bind`` (from ``dqskin.blender.bind.read_bind``, read just now) saves the first read, see
    :meth:`use_bind`.
    ``evaluate(depsgraph=None)`` -> (N, 3) float32 positions in the mesh's local space;
    ``evaluate_normals(depsgraph=None)`` -> (positions, normals).

    Staleness: every evaluate compares the vertex count, the vertex-group names and the
    armature's deforming bones with the bind. The weights themselves (a CRC over all of
    them, which costs about as much as a bind) are compared on every evaluate when
    ``weight_check="always"``, never with ``"never"``, and with ``"auto"`` when the mesh has at
    most ``FULL_CHECK_VERTICES`` vertices, when the object is in Weight Paint mode, or when
    its mode changed since the last evaluate (attempts that failed, e.g. in Edit Mode, count:
    the live preview tries on every update). A stale bind is re-read (logged at INFO level),
    never used. :meth:`rebind` forces a re-read: call it after a script edits the weights or
    shape keys of a large mesh in Object Mode, or switches modes and back between evaluates.

    Shape keys: their values, mute flags and vertex groups are read on every evaluate; the
    key blocks' positions are kept (:class:`ShapeKeyCache`) and read again whenever the
    weights are checked (above), in Sculpt mode, and when the keys' names or relations change.
    """

    def __init__(self, mesh_object, method="dqs", blend_group=None, weight_check="auto", bind=None):
        if weight_check not in ("auto", "always", "never"):
            raise ValueError(f"weight_check must be 'auto', 'always' or 'never', not {weight_check!r}")
        self.mesh_object = mesh_object
        self.method = _check_method(method)
        self.blend_group = blend_group
        self.weight_check = weight_check
        self.bind = None
        self.layout = None
        self.rebind_count = 0
        self._last_mode = None
        self._mode_changed = False
        self._group_cache = {}
        self._skip_full_check = False
        self._keys = ShapeKeyCache()
        self._topology = None
        self._bone_cache = {}
        if bind is not None:
            self.use_bind(bind)

    # -- bind --------------------------------------------------------------------------------
    def rebind(self, armature_object=None, raw=None, reason="first bind"):
        """Read the weights again and rebuild the gather layout; returns the new :class:`Bind`.

        Evaluate rebinds by itself whenever its checks (see the class docstring) find the
        mesh changed. Call this after a script edited the weights of a mesh above
        ``FULL_CHECK_VERTICES`` vertices in Object Mode, which ``weight_check="auto"`` does not
        re-read. ``armature_object`` defaults to the Armature modifier's object; ``raw`` reuses
        weights just read by ``bind.read_raw_weights``; ``reason`` is logged (INFO) on a rebind.
        """
        mesh = self.mesh_object
        if armature_object is None:
            armature_object = modifier_settings(mesh).armature_object
        bind = _bind.read_bind(mesh, armature_object, raw=raw)
        layout = self._layout_of(bind)
        if self.bind is not None:
            log.info("dqskin: %s: rebinding (%s)", mesh.name, reason)
        self._set_bind(bind, layout)
        self.rebind_count += 1
        return bind

    def use_bind(self, bind, fresh=True):
        """Skin with ``bind`` (a :class:`dqskin.blender.bind.Bind` of this mesh, e.g. the Bind
        operator's) instead of reading the weights again. Not counted in ``rebind_count``.

        ``fresh=True``: it was read just now, so the next evaluate skips the weights' checksum
        (the cheap signature is still compared). ``fresh=False``: the usual checks apply
        (see the class docstring), so a bind whose weights no longer fit is re-read.
        """
        self._set_bind(bind, self._layout_of(bind))
        self._last_mode, self._mode_changed = _object_mode(self.mesh_object), False
        self._skip_full_check = bool(fresh)

    def _layout_of(self, bind):
        from ..core.skinning import SkinLayout

        if not bind.weights.shape[1]:  # no vertex has a weight: all stay at rest
            return None
        try:
            return SkinLayout.from_weights(bind.indices, bind.weights, len(bind.bone_names))
        except ValueError as exc:
            raise SkinningError(f"{self.mesh_object.name}: its weights are unusable: {exc}") from exc

    def _set_bind(self, bind, layout):
        self.bind, self.layout = bind, layout
        self._group_cache = {}
        self._keys.clear()
        self._topology = None
        self._bone_cache = {}

    def _full_check_due(self):
        if self.weight_check == "always":
            return True
        if self.weight_check == "never":
            return False
        mode = self._note_mode()
        due = (
            len(self.mesh_object.data.vertices) <= FULL_CHECK_VERTICES
            or mode == "WEIGHT_PAINT"
            or self._mode_changed
        )
        self._mode_changed = False
        return due

    def _note_mode(self):
        """The object's mode; remembers that it changed since the last full check (also when
        the evaluate in between failed, e.g. in Edit Mode)."""
        mode = _object_mode(self.mesh_object)
        if mode != self._last_mode:
            self._mode_changed = self._last_mode is not None or self._mode_changed
            self._last_mode = mode
        return mode

    def _refresh_bind(self, settings):
        mesh = self.mesh_object
        arm = settings.armature_object
        if self.bind is None:
            self._last_mode, self._mode_changed = _object_mode(mesh), False
            return self.rebind(arm)
        if self.bind.armature_object != arm:
            return self.rebind(arm, reason=f"the Armature modifier now uses '{arm.name}'")
        cheap = _bind.cheap_signature(mesh, arm)
        if cheap != self.bind.signature[: len(cheap)]:
            return self.rebind(arm, reason="vertex count, vertex groups or deforming bones changed")
        skip, self._skip_full_check = self._skip_full_check, False
        if self._full_check_due() and not skip:
            # The occasions weights may have changed are those shape keys may have, too.
            self._keys.clear()
            raw = _bind.read_raw_weights(mesh)
            if cheap + (raw.crc(),) != self.bind.signature:
                return self.rebind(arm, raw=raw, reason="weights changed")
        return self.bind

    def _group(self, name):
        if name not in self._group_cache:
            self._group_cache[name] = self.bind.group_weight(name)
        return self._group_cache[name]

    # -- per frame ---------------------------------------------------------------------------
    def evaluate(self, depsgraph=None):
        """Skinned positions (N, 3) float32 in the mesh's local space."""
        return self._evaluate(depsgraph, want_normals=False)[0]

    def evaluate_normals(self, depsgraph=None):
        """(positions (N, 3) float32, normals (N, 3) float32)."""
        return self._evaluate(depsgraph, want_normals=True)

    def _evaluate(self, depsgraph, want_normals):
        mesh = self.mesh_object
        if self.bind is not None:
            self._note_mode()
        if _object_mode(mesh) == "EDIT":
            raise SkinningError(f"{mesh.name}: the mesh is in Edit Mode; leave Edit Mode first")
        settings = modifier_settings(mesh)
        if _object_mode(mesh) == "SCULPT":  # sculpting edits shape-key positions
            self._keys.clear()
        bind = self._refresh_bind(settings)
        if settings.use_envelopes and not bind.has_bone_group.all():
            missing = int((~bind.has_bone_group).sum())
            raise SkinningError(
                f"{mesh.name}: Armature modifier '{settings.modifier_name}' uses bone envelopes "
                f"for {missing} vertices without a bone's vertex group; envelopes are not "
                "supported: turn off 'Bone Envelopes' or weight those vertices"
            )
        arm = settings.armature_object
        if arm.mode == "EDIT":
            raise SkinningError(f"{arm.name}: the armature is in Edit Mode; leave Edit Mode first")
        if depsgraph is None:
            import bpy

            # Evaluates the scene if needed, so pose matrices are current.
            depsgraph = bpy.context.evaluated_depsgraph_get()

        rest = rest_positions(mesh, bind, self._keys)
        rest_normals = None
        if want_normals:
            rest_normals = _rest_normals(mesh, rest, fresh_topology=self._topology is not bind)
            self._topology = bind
        if bind.weights.shape[1] == 0:
            # Groups name bones but hold no weight: the modifier leaves every vertex at rest.
            return rest, rest_normals

        premat = _armature.target_to_armature(arm, mesh, depsgraph)
        in_mesh_space = _armature.is_rigid(premat)
        space = "mesh" if in_mesh_space else "armature"
        deform, rest_mats = _armature.deform_matrices(
            arm, mesh, bind.bone_names, depsgraph, space, premat=premat, cache=self._bone_cache
        )
        points, normals = rest, rest_normals
        if not in_mesh_space:
            points = _apply_affine(premat, rest)
            if normals is not None:
                normals = _apply_normal_matrix(premat, normals)

        out, out_normals = self._kernel(points, deform, rest_mats, normals)

        if not in_mesh_space:
            postmat = np.linalg.inv(premat)
            out = _apply_affine(postmat, out)
            if out_normals is not None:
                out_normals = _apply_normal_matrix(postmat, out_normals)

        if settings.mask_group:
            mask = self._group(settings.mask_group)
            if mask is not None:  # a mask naming no group masks nothing, as in Blender
                if settings.invert_mask:
                    mask = 1.0 - mask
                out = rest + mask[:, None] * (out - rest)
                if out_normals is not None:
                    out_normals = _unit(rest_normals + mask[:, None] * (out_normals - rest_normals))
        out = np.ascontiguousarray(out, dtype=np.float32)
        if out_normals is not None:
            out_normals = np.ascontiguousarray(out_normals, dtype=np.float32)
        return out, out_normals

    def _kernel(self, points, deform, rest_mats, normals):
        from ..core import skinning as core

        mesh = self.mesh_object
        try:
            if self.method == "lbs":
                return core.lbs(self.layout, points, deform, normals=normals)
            if self.method == "dqs":
                return core.dqs(self.layout, points, deform, rest_mats, normals=normals)
            name = _blend_group_name(mesh, self.blend_group)
            factor = self._group(name)
            if factor is None:
                raise SkinningError(
                    f"{mesh.name}: blend group '{name}' is not one of its vertex groups; "
                    "choose an existing group"
                )
            return core.blend(self.layout, points, deform, rest_mats, factor, normals=normals)
        except SkinningError:
            raise
        except ValueError as exc:
            raise SkinningError(f"{mesh.name}: cannot skin: {exc}") from exc


_SKINNERS = {}


def _same_object(held, obj):
    """``held == obj``, False when ``held`` was deleted (or its file unloaded) meanwhile."""
    try:
        return held == obj and held.name == obj.name
    except ReferenceError:
        return False


def _cached_skinner(mesh_object, method, blend_group, weight_check):
    key = (getattr(mesh_object, "session_uid", id(mesh_object)), _check_method(method), blend_group)
    skinner = _SKINNERS.get(key)
    if skinner is not None and not _same_object(skinner.mesh_object, mesh_object):
        skinner = None
    if skinner is None:
        if len(_SKINNERS) > 32:
            _SKINNERS.clear()
        skinner = _SKINNERS[key] = Skinner(mesh_object, method, blend_group, weight_check=weight_check)
    elif weight_check not in ("auto", "always", "never"):
        raise ValueError(f"weight_check must be 'auto', 'always' or 'never', not {weight_check!r}")
    skinner.weight_check = weight_check
    return skinner


def rebind(mesh_object):
    """Make the next :func:`skin` / :func:`skin_normals` of ``mesh_object`` re-read its weights.

    Needed only after a script edits the weights of a mesh above ``FULL_CHECK_VERTICES``
    vertices without leaving Object Mode (see :class:`Skinner`); smaller meshes and edits in
    Weight Paint mode are detected by themselves.
    """
    uid = getattr(mesh_object, "session_uid", id(mesh_object))
    for key in [k for k in _SKINNERS if k[0] == uid]:
        del _SKINNERS[key]


def skin(mesh_object, method="dqs", depsgraph=None, blend_group=None, weight_check="always"):
    """Positions (N, 3) float32 of ``mesh_object`` skinned by its armature's current pose.

    ``method``: ``"lbs"``, ``"dqs"`` or ``"blend"`` (per-vertex factor from ``blend_group``, or
    the add-on's ``mesh_object.dqskin.blend_group``). Positions are in the mesh object's
    local space, as the Armature modifier outputs them.

    The bind is cached between calls (one :class:`Skinner` per mesh, method and blend group).
    Every call compares the vertex count, the vertex groups and the deforming bones
    (microseconds). With the default ``weight_check="always"`` it also compares a checksum of
    every weight, so a result never comes from stale weights (about 0.2 s at 200k vertices, and
    the weights are re-read only when they changed). A loop over frames that does not edit
    weights passes ``weight_check="auto"``: then the checksum is compared only for meshes up
    to ``FULL_CHECK_VERTICES`` vertices, in Weight Paint mode and after a mode change, and a
    script that edits the weights of a larger mesh in Object Mode calls :func:`rebind`.
    """
    return _cached_skinner(mesh_object, method, blend_group, weight_check).evaluate(depsgraph)


def skin_normals(mesh_object, method="dqs", depsgraph=None, blend_group=None, weight_check="always"):
    """Vertex normals (N, 3) float32 of :func:`skin`'s result: the rest normals rotated by the
    blended rotation (DQS) or the blended matrix's inverse transpose (LBS)."""
    return _cached_skinner(mesh_object, method, blend_group, weight_check).evaluate_normals(depsgraph)[1]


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


def armature_modifier_result(mesh_object, method="dqs", depsgraph=None):
    """Blender's own Armature modifier result (N, 3) float32 for ``method``, mesh-local: the
    reference dqskin's ``"lbs"`` and ``"dqs"`` reproduce.

    Sets the modifier's Preserve Volume (off for ``"lbs"``, on for ``"dqs"``) and shows it in the
    viewport (a live preview hides it), evaluates ``depsgraph`` (default: the context's), reads
    the evaluated mesh and puts both settings back as they were, also when reading fails.
    Settings that already match are not written (writing re-evaluates the object). The result
    is the whole stack's, as :func:`evaluated_positions`: modifiers below the Armature modifier
    count too. SkinningError unless the mesh has exactly one Armature modifier.
    """
    method = str(method).lower()
    if method not in ("lbs", "dqs"):
        raise ValueError(f"method must be 'lbs' or 'dqs' (the modifier has no blend), not {method!r}")
    modifiers = [m for m in getattr(mesh_object, "modifiers", ()) if m.type == "ARMATURE"]
    if len(modifiers) != 1:
        raise SkinningError(
            f"{mesh_object.name}: has {len(modifiers)} Armature modifiers; the reference needs exactly one"
        )
    modifier = modifiers[0]
    wanted = {"use_deform_preserve_volume": method == "dqs", "show_viewport": True}
    saved = {name: getattr(modifier, name) for name in wanted}
    changed = {name: value for name, value in wanted.items() if saved[name] != value}
    try:
        for name, value in changed.items():
            setattr(modifier, name, value)
        if depsgraph is None:
            import bpy

            depsgraph = bpy.context.evaluated_depsgraph_get()
        if changed:
            depsgraph.update()
        return evaluated_positions(mesh_object, depsgraph)
    finally:
        for name in changed:
            setattr(modifier, name, saved[name])
