# SPDX-License-Identifier: GPL-3.0-or-later
"""Skin a Blender mesh with dqskin's LBS, DQS, blended or Centers-of-Rotation kernels, as its Armature
modifier would (CoR: as the modifier's LBS where a vertex has one bone).

One frame is a short list of passes (:meth:`Skinner.evaluate`):

1. ``modifier_settings``  the Armature modifiers' object, masks and flags (one or a stack,
                          ``dqskin.blender.modifier``); refuse what they would compute
                          differently (envelopes, modifiers above, ...);
2. ``refresh bind``       rebind when the mesh changed since the bind (logged; the policy is
                          ``dqskin.blender.freshness``);
3. ``rest_positions``     the modifier's input: the mesh after its shape keys (``mesh_io``);
4. ``deform_matrices``    the bones' matrices, in mesh space when the object-space change is
                          rigid, else in armature space with the points taken there and back
                          (exactly what the modifier does); with B-Bones, each segment's joint
                          is a virtual bone (``dqskin.blender.bbone``) and the layout over
                          them is re-made when the modifier's input moves vertices between
                          segments (a moved object, shape keys);
5. the core kernel        ``dqskin.core.skinning.lbs`` / ``dqs`` / ``blend``, or ``dqskin.core.cor.cor``
                          with the bind's rest centres (``dqskin.blender.cor``: kept with the
                          .blend, computed only when the bind or the rest mesh changed), once
                          per kernel the stack needs;
6. the modifiers' masks   ``co += w_mask · (deformed − co)`` for the first modifier, and for each
                          Multi Modifier one ``lerp(its skin, co, 1 − w_mask)``.

Methods: ``"lbs"``, ``"dqs"``, ``"blend"`` put that skin in place of every Armature modifier of
the stack (the masks' combination is kept; see ``dqskin.blender.modifier``); ``"modifier"``
follows each modifier's own Preserve Volume, so it reproduces the stack as set.

Results are (N, 3) float32 in the mesh object's local space, like the modifier's output.
Nothing here writes into the user's mesh, except that method "cor" keeps its centres there (one
point attribute and its record, ``dqskin.blender.cor``); ``mesh_io.write_positions`` writes positions into a
mesh you pass (a preview's own copy, see ``dqskin.blender.preview``). The mesh I/O names
(``read_positions``, ``write_positions``, ``rest_positions``, ``evaluated_positions``, ...) are
re-exported here for existing callers; they live in ``dqskin.blender.mesh_io``.

What the modifier receives but we refuse, with a :class:`SkinningError` saying what to do:
enabled modifiers above the Armature modifier, absolute or pinned shape keys, a stack of
Armature modifiers other than one plain modifier followed by Multi Modifiers of one armature
(``dqskin.blender.modifier``), the legacy "Armature" parent type, "Envelope Multiply", Edit
Mode, and envelopes (accepted when every vertex has a group naming a
deforming bone: then the modifier uses no envelope, see ``armature_deform.cc``).

The pose is read from ``depsgraph`` (default: ``bpy.context.evaluated_depsgraph_get()``, which
evaluates the scene first if needed). Shape-key values are read from the original data,
which Blender keeps in sync with the active depsgraph's animation and drivers.

A bone turned by exactly 180° relative to another sits on Blender's own DQS discontinuity
(the blend of q and −q): the core uses Blender's canonical quaternion (w ≥ 0) and its
running-sum sign rule, so we land on the same side as the modifier (tested at 180°).
"""
import dataclasses
import logging

import numpy as np

from ..core.dquat import affine_inverse
from ..errors import SkinningError
from . import armature as _armature
from . import bbone as _bbone
from . import bind as _bind
from . import caches, freshness, mesh_io
from . import cor as _cor
from . import settings as _settings
from .mesh_io import (
    NORMALS_SCRATCH_NAME,
    ShapeKeyCache,
    evaluated_positions,
    read_positions,
    release_normals_scratch,
    rest_positions,
    write_positions,
)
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
    "refusal",
    "method_from_settings",
    "release_normals_scratch",
    "NORMALS_SCRATCH_NAME",
    "ShapeKeyCache",
    "METHODS",
)

log = logging.getLogger(__name__)

METHODS = ("lbs", "dqs", "blend", "cor", "modifier")

def _check_method(method, mesh_object=None):
    """``method`` in this module's spelling (lower case), or SkinningError naming the mesh."""
    if isinstance(method, str) and method.lower() in METHODS:
        return method.lower()
    where = f"{mesh_object.name}: " if getattr(mesh_object, "name", None) else ""
    raise SkinningError(f"{where}method {method!r} is not one of {', '.join(METHODS)}")


def method_from_settings(mesh_object, default="dqs"):
    """``(method, blend_group)`` from the add-on's per-object settings ``Object.dqskin``.

    The method in this module's spelling ("lbs", "dqs", "blend", "cor") and the blend group's name, or
    None when none is chosen. Without the add-on registered, the values saved with the file
    (:mod:`dqskin.blender.settings`); ``(default, None)`` where none were saved.
    """
    method = _settings.value(mesh_object, "method", None)
    return _check_method(method if method is not None else default), (
        _settings.value(mesh_object, "blend_group", "") or None)


def _blend_group_name(mesh_object, blend_group):
    if blend_group:
        return blend_group
    name = _settings.value(mesh_object, "blend_group", "")  # also as saved, without the add-on registered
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
    m = affine_inverse(matrix)[:3, :3].T.astype(np.float32)
    return _unit(normals @ m.T)


def _envelope_error(mesh_object, modifier_name, missing):
    return (
        f"{mesh_object.name}: Armature modifier '{modifier_name}' uses bone envelopes for {missing} "
        "vertices without a bone's vertex group; envelopes are not supported: turn off 'Bone "
        "Envelopes' or weight those vertices"
    )


def _object_mode(obj):
    return getattr(obj, "mode", "OBJECT")


class Skinner:
    """A mesh bound once and skinned per frame.

    ``Skinner(mesh_object, method="dqs", blend_group=None, weight_check="auto", bind=None)``;
    ``bind`` (from ``dqskin.blender.bind.read_bind``, read just now) saves the first read, see
    :meth:`use_bind`.
    ``evaluate(depsgraph=None)`` -> (N, 3) float32 positions in the mesh's local space;
    ``layout`` is the one ``SkinLayout`` every method skins with: over the bind's bones, or with
    B-Bones over their virtual bones (then re-made when the modifier's input changes;
    ``layout_changes`` counts that, for anything computed on the layout's weights);
    ``evaluate_normals(depsgraph=None)`` -> (positions, normals).

    Freshness (``dqskin.blender.freshness``): every evaluate compares the vertex count, the
    armature, its deforming bones and the groups naming them with the bind (microseconds), and
    the weights themselves (a read, about a bind's time) only when the mesh's Mesh datablock was
    updated since they were last verified (``weight_check="auto"``, the default: exact for every
    edit that goes through the depsgraph, see that module), on every evaluate (``"always"``),
    or never (``"never"``). A bind whose bone weights changed is re-read (logged at INFO level),
    never used; a change of groups that name no bone only refreshes the mask / blend-factor /
    shape-key group weights, without a new layout. :meth:`rebind` forces a re-read.

    Shape keys: their values, mute flags and vertex groups are read on every evaluate; the
    key blocks' positions are kept (:class:`ShapeKeyCache`) and read again whenever the Mesh
    was updated (the same signal), in Sculpt mode, and when the keys' names or relations change.
    """

    def __init__(self, mesh_object, method="dqs", blend_group=None, weight_check="auto", bind=None):
        _check_weight_check(weight_check, mesh_object)
        self.mesh_object = mesh_object
        self.method = _check_method(method, mesh_object)
        self.blend_group = blend_group
        self.weight_check = weight_check
        self.bind = None
        self.layout = None
        self.layout_changes = 0
        self._virtual = None  # bbone.VirtualBones when the bind has B-Bones
        self.rebind_count = 0
        self._watch = freshness.Watch()
        self._group_cache = {}
        self._keys = ShapeKeyCache()
        self._topology = None
        self._bone_cache = {}
        self._centers = _cor.Centers()  # method "cor": the bind's rest centres
        self._cor_prepared = None  # (layout, centres array, their core.cor.prepare_centers)
        if bind is not None:
            self.use_bind(bind)

    # -- bind --------------------------------------------------------------------------------
    def rebind(self, armature_object=None, raw=None, reason="first bind"):
        """Read the weights again and rebuild the gather layout; returns the new :class:`Bind`.

        Evaluate rebinds by itself whenever its checks (see the class docstring) find the
        mesh changed; call this only for an edit the depsgraph did not report (see
        ``dqskin.blender.freshness``: a depsgraph you pass that was not updated since, a mesh in
        no evaluated view layer). ``armature_object`` defaults to the Armature modifier's object; ``raw`` reuses
        weights just read by ``bind.read_raw_weights``; ``reason`` is logged (INFO) on a rebind.
        """
        mesh = self.mesh_object
        if armature_object is None:
            armature_object = modifier_settings(mesh).armature_object
        token = self._watch.token(mesh)  # before the read: an edit during it is not lost
        bind = _bind.read_bind(mesh, armature_object, raw=raw)
        layout = self._layout_of(bind)
        if self.bind is not None:
            log.info("dqskin: %s: rebinding (%s)", mesh.name, reason)
        self._set_bind(bind, layout)
        self._watch.verified(mesh, token)
        self.rebind_count += 1
        return bind

    def use_bind(self, bind, fresh=True):
        """Skin with ``bind`` (a :class:`dqskin.blender.bind.Bind` of this mesh, e.g. the Bind
        operator's) instead of reading the weights again. Not counted in ``rebind_count``.

        ``fresh=True``: it was read just now, so its weights count as verified (the cheap
        signature is still compared on every evaluate). ``fresh=False``: the next evaluate
        compares the weights, so a bind whose weights no longer fit is re-read.
        """
        self._set_bind(bind, self._layout_of(bind))
        if fresh:
            import bpy

            # Updates still pending were made before that read: flush them before the token.
            bpy.context.evaluated_depsgraph_get()
            self._watch.verified(self.mesh_object)
        else:
            self._watch.forget()

    def _layout_of(self, bind, depsgraph=None):
        """The bind's SkinLayout; with B-Bones over virtual bones for the current input (sets
        ``self._virtual``, which the layout belongs to)."""
        from ..core.skinning import SkinLayout

        virtual = None
        indices, weights, count = bind.indices, bind.weights, len(bind.bone_names)
        arm = bind.armature_object
        if weights.shape[1] and _bbone.has_bbones(arm, bind.bone_names):
            if depsgraph is None:
                import bpy

                depsgraph = bpy.context.evaluated_depsgraph_get()
            virtual = _bbone.VirtualBones(arm, bind.bone_names, depsgraph)
            premat = _armature.target_to_armature(arm, self.mesh_object, depsgraph)
            rest = rest_positions(self.mesh_object, bind, self._keys)
            indices, weights, _ = virtual.expand(bind.indices, bind.weights, rest, premat)
            count = virtual.rig.virtual_count
        self._virtual = virtual
        if not weights.shape[1]:  # no vertex has a weight: all stay at rest
            return None
        try:
            return SkinLayout.from_weights(indices, weights, count)
        except ValueError as exc:
            raise SkinningError(f"{self.mesh_object.name}: its weights are unusable: {exc}") from exc

    def _virtual_layout(self, bind, rest, premat, depsgraph):
        """Keep the B-Bone layout current: a new rig when a rest changed, a new expansion when the
        modifier's input (``premat``, the rest positions) did."""
        from ..core.skinning import SkinLayout

        virtual = self._virtual
        virtual.refresh_rig(bind.armature_object, depsgraph)
        indices, weights, changed = virtual.expand(bind.indices, bind.weights, rest, premat)
        if changed:
            try:
                self.layout = SkinLayout.from_weights(indices, weights, virtual.rig.virtual_count)
            except ValueError as exc:
                raise SkinningError(f"{self.mesh_object.name}: its weights are unusable: {exc}") from exc
            self.layout_changes += 1

    def _set_bind(self, bind, layout):
        self.bind, self.layout = bind, layout
        self._group_cache = {}
        self._keys.clear()
        self._topology = None
        self._bone_cache = {}

    def _refresh_bind(self, settings):
        """The bind to skin with: this one, refreshed, or a new one (see the class docstring)."""
        mesh = self.mesh_object
        arm = settings.armature_object
        if self.bind is None:
            return self.rebind(arm)
        if self.bind.armature_object != arm:
            return self.rebind(arm, reason=f"the Armature modifier now uses '{arm.name}'")
        old_names = self.bind.group_names
        names = tuple(mesh.vertex_groups.keys())  # one C call
        check = self.weight_check
        if names != old_names and names[: len(old_names)] != old_names and check == "auto":
            # A group was removed or renamed (not only appended): its entries went with it and
            # the others' indices moved, and removing a group does not tag the Mesh.
            check = "always"
        reason, raw = freshness.check(mesh, arm, self.bind.signature, self._watch, check, names)
        if reason is not None:
            return self.rebind(arm, raw=raw, reason=reason)
        if raw is not None:
            self._keys.clear()  # the Mesh was updated: shape-key positions may have been edited
            if names != old_names or raw.crc() != self.bind.raw.crc():
                # Only groups naming no bone changed (mask, blend factor, shape-key groups).
                self.bind = dataclasses.replace(self.bind, raw=raw, group_names=names)
                self._group_cache = {}
        elif names != old_names:  # groups appended: they hold no entry until the Mesh is updated
            self.bind = dataclasses.replace(self.bind, group_names=names)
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
        if _object_mode(mesh) == "EDIT":
            raise SkinningError(f"{mesh.name}: the mesh is in Edit Mode; leave Edit Mode first")
        settings = modifier_settings(mesh)
        if _object_mode(mesh) == "SCULPT":  # sculpting edits shape-key positions
            self._keys.clear()
        if depsgraph is None:
            import bpy

            # Evaluates the scene if needed, so pose matrices are current, and runs the
            # freshness handler for edits made since the last update (before the check).
            depsgraph = bpy.context.evaluated_depsgraph_get()
        bind = self._refresh_bind(settings)
        stack = settings.stack or (settings,)
        for modifier in stack:
            if modifier.use_envelopes and not bind.has_bone_group.all():
                missing = int((~bind.has_bone_group).sum())
                raise SkinningError(_envelope_error(mesh, modifier.modifier_name, missing))
        arm = settings.armature_object
        if arm.mode == "EDIT":
            raise SkinningError(f"{arm.name}: the armature is in Edit Mode; leave Edit Mode first")

        rest = rest_positions(mesh, bind, self._keys)
        rest_normals = None
        if want_normals:
            rest_normals = mesh_io.rest_normals(mesh, rest, fresh_topology=self._topology is not bind)
            self._topology = bind
        if bind.weights.shape[1] == 0:
            # Groups name bones but hold no weight: the modifier leaves every vertex at rest.
            return rest, rest_normals

        premat = _armature.target_to_armature(arm, mesh, depsgraph)
        in_mesh_space = _armature.is_rigid(premat)
        space = "mesh" if in_mesh_space else "armature"
        if self._virtual is not None:
            self._virtual_layout(bind, rest, premat, depsgraph)
            deform, rest_mats = _bbone.deform_matrices(
                arm, mesh, bind.bone_names, self._virtual.rig, depsgraph, space, premat=premat,
                cache=self._bone_cache,
            )
        else:
            deform, rest_mats = _armature.deform_matrices(
                arm, mesh, bind.bone_names, depsgraph, space, premat=premat, cache=self._bone_cache
            )
        points, normals = rest, rest_normals
        centers = self._centers.get(mesh, bind) if self.method == "cor" else None
        if not in_mesh_space:
            points = _apply_affine(premat, rest)
            if normals is not None:
                normals = _apply_normal_matrix(premat, normals)
            if centers is not None:  # a new array each frame: core.cor keeps it prepared while it stays equal
                centers = _apply_affine(premat, centers)
        elif centers is not None:
            centers = self._prepared_centers(centers)

        skins = {}  # one skin per kernel the stack needs (the blend stack: LBS and DQS)
        for method in dict.fromkeys(self._modifier_method(m) for m in stack):
            out, out_normals = self._kernel(points, deform, rest_mats, normals, method, centers)
            if not in_mesh_space:
                postmat = affine_inverse(premat)
                out = _apply_affine(postmat, out)
                if out_normals is not None:
                    out_normals = _apply_normal_matrix(postmat, out_normals)
            skins[method] = (out, out_normals)
        out, out_normals = self._combine(stack, skins, rest, rest_normals)
        out = np.ascontiguousarray(out, dtype=np.float32)
        if out_normals is not None:
            out_normals = np.ascontiguousarray(out_normals, dtype=np.float32)
        return out, out_normals

    def _modifier_method(self, modifier):
        """The kernel that stands in for ``modifier`` (a ModifierSettings): the Skinner's method,
        or for ``"modifier"`` the modifier's own Preserve Volume."""
        if self.method != "modifier":
            return self.method
        return "dqs" if modifier.preserve_volume else "lbs"

    def _combine(self, stack, skins, rest, rest_normals):
        """The stack's result from its modifiers' skins, as ``armature_deform.cc`` mixes them:
        the first modifier's mask scales its displacement, each Multi Modifier's result replaces
        what it receives where its mask is 1 (``lerp(own, received, 1 − mask)``)."""
        out, normals = rest, rest_normals
        for modifier in stack:
            own, own_normals = skins[self._modifier_method(modifier)]
            mask = self._group(modifier.mask_group) if modifier.mask_group else None
            if mask is None:  # no mask, or one naming no group: masks nothing, as in Blender
                out, normals = own, own_normals
                continue
            keep = mask if modifier.invert_mask else 1.0 - mask  # the share of what it receives
            take = (1.0 - keep)[:, None]
            out = out + take * (own - out)
            if normals is not None:
                normals = _unit(normals + take * (own_normals - normals))
        return out, normals

    def _prepared_centers(self, centers):
        """``centers`` (the array ``Centers.get`` returns, the same object while they stay fresh) in
        the per-bind form ``core.cor.cor`` reads (``prepare_centers``), made again only when the
        layout or the centres array is another object."""
        from ..core import cor as core_cor

        held = self._cor_prepared
        if held is None or held[0] is not self.layout or held[1] is not centers:
            held = self._cor_prepared = (self.layout, centers, core_cor.prepare_centers(self.layout, centers))
        return held[2]

    def _kernel(self, points, deform, rest_mats, normals, method=None, centers=None):
        from ..core import skinning as core

        mesh = self.mesh_object
        method = self.method if method is None else method
        try:
            if method == "cor":
                from ..core import cor as core_cor

                return core_cor.cor(self.layout, points, centers, deform, rest_mats, normals=normals)
            if method == "lbs":
                return core.lbs(self.layout, points, deform, normals=normals)
            if method == "dqs":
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
caches.register(_SKINNERS.clear)


def _check_weight_check(weight_check, mesh_object=None):
    if not isinstance(weight_check, str) or weight_check not in freshness.WEIGHT_CHECKS:
        where = f"{mesh_object.name}: " if getattr(mesh_object, "name", None) else ""
        raise SkinningError(f"{where}weight_check must be 'auto', 'always' or 'never', not {weight_check!r}")


def _same_object(held, obj):
    """``held == obj``, False when ``held`` was deleted (or its file unloaded) meanwhile."""
    try:
        return held == obj and held.name == obj.name
    except ReferenceError:
        return False


def _cached_skinner(mesh_object, method, blend_group, weight_check):
    try:
        mesh_object.as_pointer()
    except ReferenceError:  # (a Python reference to an object since deleted)
        raise SkinningError("the object was deleted: get it again from bpy.data.objects") from None
    except AttributeError:
        pass  # (not a Blender object: the checks below say what it must be)
    _check_weight_check(weight_check, mesh_object)
    key = (getattr(mesh_object, "session_uid", id(mesh_object)), _check_method(method, mesh_object), blend_group)
    skinner = _SKINNERS.get(key)
    if skinner is not None and not _same_object(skinner.mesh_object, mesh_object):
        skinner = None
    if skinner is None:
        if len(_SKINNERS) > 32:
            _SKINNERS.clear()
        skinner = _SKINNERS[key] = Skinner(mesh_object, method, blend_group, weight_check=weight_check)
    skinner.weight_check = weight_check
    return skinner


def rebind(mesh_object):
    """Make the next :func:`skin` / :func:`skin_normals` of ``mesh_object`` re-read its weights.

    Needed only for an edit the depsgraph did not report (``dqskin.blender.freshness`` lists
    them); every other weight edit is seen by the next call by itself.
    """
    uid = getattr(mesh_object, "session_uid", id(mesh_object))
    for key in [k for k in _SKINNERS if k[0] == uid]:
        del _SKINNERS[key]


def skin(mesh_object, method="dqs", depsgraph=None, blend_group=None, weight_check="auto"):
    """Positions (N, 3) float32 of ``mesh_object`` skinned by its armature's current pose.

    ``method``: ``"lbs"``, ``"dqs"``, ``"blend"`` (per-vertex factor from ``blend_group``, or
    the add-on's ``mesh_object.dqskin.blend_group``) or ``"cor"`` (Centers of Rotation: the rest
    centres are read from the mesh's ``dqskin_cor_center`` attribute when they match the bind,
    else computed once and kept there, see ``dqskin.blender.cor``; sigma and subdivision from
    ``mesh_object.dqskin`` where the add-on is registered), each in place of every Armature
    modifier of the mesh's stack (masks kept), or ``"modifier"``: the stack as set (each
    modifier's Preserve Volume, Multi Modifier and masks; ``dqskin.blender.modifier``). B-Bones
    deform as in Blender (``dqskin.blender.bbone``). Positions are in the mesh object's
    local space, as the Armature modifier outputs them.

    The bind is cached between calls (one :class:`Skinner` per mesh, method and blend group).
    Every call compares the vertex count, the bone groups and the deforming bones
    (microseconds); the weights are read again only when the depsgraph reported an update of
    the mesh's Mesh datablock since (``weight_check="auto"``, the default), which every weight
    edit makes and a pose change does not (``dqskin.blender.freshness``). Without ``depsgraph``
    the call evaluates the context's first, so an edit made just before is always seen; with
    one, update it after editing. ``weight_check="always"`` re-reads the weights on every call
    (about a bind's time), ``"never"`` trusts the bind's weights.
    """
    return _cached_skinner(mesh_object, method, blend_group, weight_check).evaluate(depsgraph)


def skin_normals(mesh_object, method="dqs", depsgraph=None, blend_group=None, weight_check="auto"):
    """Vertex normals (N, 3) float32 of :func:`skin`'s result: the rest normals rotated by the
    blended rotation (DQS, CoR) or the blended matrix's inverse transpose (LBS)."""
    return _cached_skinner(mesh_object, method, blend_group, weight_check).evaluate_normals(depsgraph)[1]


# The panel's envelope verdicts: mesh object session_uid -> (Watch, cheap signature, message).
_REFUSALS = {}
caches.register(_REFUSALS.clear)


def refusal(mesh_object):
    """What dqskin refuses in ``mesh_object``'s set-up, as the SkinningError's one line, or None.

    Never raises; cheap enough for a panel's redraw. Checks, in the order skinning meets them:
    the modifier stack (``dqskin.blender.modifier.refusal``: modifiers above or between, a second
    plain Armature modifier, other armatures, Vertex Groups off, the legacy Armature parent),
    absolute or pinned shape keys, bones with Envelope Multiply, and Bone Envelopes for vertices
    without a bone's group (the weights are read only after the mesh changed, as
    ``dqskin.blender.freshness`` decides). Edit Mode and bad weights are not set-ups: not here.
    """
    from . import modifier as _modifier

    message = _modifier.refusal(mesh_object)
    if message is not None:
        return message
    try:
        return _refusal(mesh_object)
    except SkinningError as exc:
        return str(exc)
    except (ReferenceError, AttributeError, TypeError, ValueError) as exc:
        return f"{getattr(mesh_object, 'name', '?')}: cannot read its set-up ({exc})"


def _refusal(mesh_object):
    settings = modifier_settings(mesh_object)
    refused = mesh_io.shape_key_refusal(mesh_object)
    if refused:
        raise SkinningError(f"{mesh_object.name}: {refused}")
    arm = settings.armature_object
    names = tuple(mesh_object.vertex_groups.keys())
    cheap = _bind.cheap_signature(mesh_object, arm, names)
    _armature.check_bones(arm, cheap[3])  # Envelope Multiply
    enveloped = [m.modifier_name for m in settings.stack if m.use_envelopes]
    if not enveloped or not cheap[3] or mesh_object.mode == "EDIT":
        return None
    uid = getattr(mesh_object, "session_uid", id(mesh_object))
    held = _REFUSALS.get(uid)
    if held is not None and held[1] == cheap and not held[0].may_have_changed(mesh_object):
        return held[2]
    watch = freshness.Watch()
    token = watch.token(mesh_object)
    raw = _bind.read_raw_weights(mesh_object)
    has_bone_group = _bind.dense_slots(raw, names, cheap[3])[2]
    message = None
    if not has_bone_group.all():
        message = _envelope_error(mesh_object, enveloped[0], int((~has_bone_group).sum()))
    watch.verified(mesh_object, token)
    if len(_REFUSALS) > 64:
        _REFUSALS.clear()
    _REFUSALS[uid] = (watch, cheap, message)
    return message


def armature_modifier_result(mesh_object, method="dqs", depsgraph=None):
    """Blender's own Armature modifier result (N, 3) float32 for ``method``, mesh-local: the
    reference dqskin's ``"lbs"``, ``"dqs"`` and ``"modifier"`` reproduce.

    ``"lbs"`` / ``"dqs"``: sets Preserve Volume off / on on every Armature modifier of the stack;
    ``"modifier"``: leaves it as set. Shows the stack's modifiers in the viewport (a live preview
    hides them), evaluates ``depsgraph`` (default: the context's), reads the evaluated mesh and
    puts every setting back as it was, also when reading fails. Settings that already match are
    not written (writing re-evaluates the object). The result is the whole stack's, as
    :func:`evaluated_positions`: modifiers below the Armature modifiers count too. SkinningError
    for a stack dqskin does not reproduce (``dqskin.blender.modifier``).
    """
    method = method.lower() if isinstance(method, str) else method
    if method not in ("lbs", "dqs", "modifier"):
        raise SkinningError(f"{mesh_object.name}: method {method!r} is not 'lbs', 'dqs' or 'modifier' "
                            f"(Blender's modifier has no blend of its own)")
    stack = modifier_settings(mesh_object).stack
    changed = []  # (modifier, attribute, saved value)
    wanted = {"show_viewport": True}
    if method != "modifier":
        wanted["use_deform_preserve_volume"] = method == "dqs"
    try:
        for settings in stack:
            modifier = mesh_object.modifiers[settings.modifier_name]
            for name, value in wanted.items():
                saved = getattr(modifier, name)
                if saved != value:
                    changed.append((modifier, name, saved))
                    setattr(modifier, name, value)
        if depsgraph is None:
            import bpy

            depsgraph = bpy.context.evaluated_depsgraph_get()
        if changed:
            depsgraph.update()
        return evaluated_positions(mesh_object, depsgraph)
    finally:
        for modifier, name, saved in reversed(changed):
            setattr(modifier, name, saved)
