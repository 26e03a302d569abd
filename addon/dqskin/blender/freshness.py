# SPDX-License-Identifier: GPL-3.0-or-later
"""Are a bind's weights still the mesh's weights? One policy, exact and cheap.

Used by the :class:`~dqskin.blender.skinning.Skinner` (so by ``dqskin.skin()``, the live
preview, the bake and the comparison) and by the Bind panel (:func:`bind_is_stale`).

Two signals, both exact:

1. **The cheap signature** (``bind.cheap_signature``: vertex count, armature, its deforming
   bones, the vertex groups naming them, in order), compared on every call (microseconds).
   It sees groups added, removed or renamed, bones added or their Deform option switched, a
   different armature, a changed vertex count. Groups that name no bone are not in it.
2. **A generation per Mesh datablock**, raised by a handler whenever the depsgraph reports that
   Mesh with ``is_updated_geometry``. A weight edit always tags the Mesh; a pose change never
   does (it updates the mesh *Object* and the armature). So "the weights may have changed" is
   one dict lookup per call, and only then are the weights read and compared
   (``bind.slots_crc``: a read of all weights, about as long as a bind).

Measured with bpy 4.2.23, 4.5.18 and 5.0.1 (most routes are tests in
``tests/test_skinning_blender_fresh.py``): each of these tags the Mesh: a script's
``VertexGroup.add`` / ``remove`` in Object Mode, a direct ``vertex.groups[i].weight = x``, renaming
a group, an Edit Mode round trip (also a bmesh deform layer edit), Weight Paint
(``paint.weight_set``; strokes take the same update path), the ``object.vertex_group_*`` operators
(normalize all, clean, limit total, sort, levels, invert, add, remove), an applied Data Transfer
modifier, shape-key edits. ``VertexGroup.new`` and ``vertex_groups.remove`` do not tag the Mesh: the
cheap signature sees them when they concern a bone's group, and a group naming no bone cannot change
the bones' deformation (the Skinner still re-reads, without rebinding, when a removed group may have
been its mask or blend group). Anything that tags the mesh *Object*'s geometry (a modifier setting,
a shape-key value) reports the Mesh too: a read, never a rebind.

The handler runs on ``depsgraph_update_post`` and on ``frame_change_post`` (``frame_set``
evaluates pending edits without running ``depsgraph_update_post``). A call that evaluates the
depsgraph first therefore sees the flag of any edit made before it: ``skin()`` without a
``depsgraph`` calls ``evaluated_depsgraph_get()`` before it checks. What is *not* seen:

- an edit followed by ``skin(obj, depsgraph=dg)`` with a depsgraph that was not updated since
  (``dg.update()``, ``view_layer.update()`` or ``frame_set`` see it; the pose would be stale too);
- an edit of a mesh that is in no evaluated view layer (its depsgraph never reports it);
- anything while the handlers are not installed: they install themselves on the first check
  (:func:`watch`, also without ``dqskin.register()``), and :func:`unwatch` (the add-on's
  unregister) bumps an epoch so every earlier verdict is void.

For those, ``weight_check="always"`` re-reads the weights on every call. A mesh whose shape-key
values are animated is tagged on every frame (the Key drives the Mesh's geometry), so its weights
are re-read per frame: exact, at a bind's cost per frame. Undo, redo and file load void every
verdict; loading a file runs :func:`dqskin.blender.caches.clear_caches` first (``load_pre``: the
caches describe the file being closed; the live preview rebuilds its sessions on ``load_post``).
"""
import json

from . import bind as _bind
from . import caches

__all__ = ("watch", "unwatch", "is_watching", "Watch", "check", "bind_is_stale", "WEIGHT_CHECKS")

WEIGHT_CHECKS = ("auto", "always", "never")

_generation = {}  # Mesh datablock session_uid -> number of geometry updates seen
_state = {"epoch": 0, "watching": False}


def _uid(idblock):
    return getattr(idblock, "session_uid", None) or idblock.as_pointer()


def _bump(mesh):
    uid = _uid(mesh)
    _generation[uid] = _generation.get(uid, 0) + 1


def _on_update(scene, depsgraph=None):
    """depsgraph_update_post / frame_change_post: note each Mesh whose geometry was updated."""
    if depsgraph is None:
        return
    import bpy

    if not depsgraph.id_type_updated('MESH'):
        return  # a pose change, a frame without mesh edits: nothing to do
    for update in depsgraph.updates:
        datablock = update.id
        if update.is_updated_geometry and isinstance(datablock, bpy.types.Mesh):
            _bump(datablock.original)


def _void_all(*_args):
    """undo_post / redo_post: Blender re-read data; every verdict is void."""
    _state["epoch"] += 1


def _on_load(*_args):
    """load_pre: the caches describe the file being closed; empty them before the next one opens."""
    _state["epoch"] += 1
    _generation.clear()
    caches.clear_caches()


_HANDLERS = None


def _handlers():
    global _HANDLERS
    if _HANDLERS is None:
        from bpy.app.handlers import persistent

        _HANDLERS = (
            ("depsgraph_update_post", persistent(_on_update)),
            ("frame_change_post", persistent(_on_update)),
            ("undo_post", persistent(_void_all)),
            ("redo_post", persistent(_void_all)),
            ("load_pre", persistent(_on_load)),
        )
    return _HANDLERS


def is_watching():
    """True while the handlers are installed."""
    import bpy

    return all(handler in getattr(bpy.app.handlers, name) for name, handler in _handlers())


def watch():
    """Install the handlers (idempotent; cheap when they are in place). Called by every check."""
    if _state["watching"] and is_watching():
        return
    import bpy

    for name, handler in _handlers():
        handlers = getattr(bpy.app.handlers, name)
        if handler not in handlers:
            # First in line: the live preview's own depsgraph handler must see the flag this
            # update raises, not the next one.
            handlers.insert(0, handler)
    _state["watching"] = True
    _state["epoch"] += 1  # edits made while nobody watched are unknown: no earlier verdict holds


def unwatch():
    """Remove the handlers (the add-on's unregister); earlier verdicts become void."""
    import bpy

    for name, handler in _handlers():
        handlers = getattr(bpy.app.handlers, name)
        while handler in handlers:
            handlers.remove(handler)
    _state["watching"] = False
    _state["epoch"] += 1


def _token(mesh_object):
    mesh = mesh_object.data
    uid = _uid(mesh)
    return (_state["epoch"], uid, _generation.get(uid, 0))


class Watch:
    """One consumer's memory of when it last verified a mesh's weights (a token, no data).

    ``may_have_changed(mesh_object)``: True unless the weights were verified since the last
    geometry update of the mesh's Mesh datablock (and the handlers watched all along).
    """

    __slots__ = ("_token",)

    def __init__(self):
        self._token = None

    def forget(self):
        self._token = None

    def verified(self, mesh_object, token=None):
        """Record that the weights were compared (or read) now; ``token`` from :meth:`token`."""
        self._token = token if token is not None else self.token(mesh_object)

    @staticmethod
    def token(mesh_object):
        watch()
        return _token(mesh_object)

    def may_have_changed(self, mesh_object):
        return self.token(mesh_object) != self._token


def check(mesh_object, armature_object, signature, watch_, weight_check="auto", group_names=None):
    """``(reason, raw)``: why a bind with ``signature`` no longer holds, or None when it does.

    ``signature`` is a bind's (``bind.read_bind``), also as JSON lists. The cheap part is always
    compared; the weights' CRC when ``weight_check`` is ``"always"``, or ``"auto"`` and
    ``watch_`` (a :class:`Watch`) says they may have changed. ``raw`` is the
    :class:`~dqskin.blender.bind.RawWeights` read for that (None when not read), to be reused.
    """
    if weight_check not in WEIGHT_CHECKS:
        raise ValueError(f"weight_check must be 'auto', 'always' or 'never', not {weight_check!r}")
    cheap = _bind.cheap_signature(mesh_object, armature_object, group_names)
    if _plain(cheap) != _plain(tuple(signature[: len(cheap)])):
        return "vertex count, bone groups or deforming bones changed", None
    if weight_check == "never":
        return None, None
    token = watch_.token(mesh_object)
    if weight_check == "auto" and token == watch_._token:
        return None, None
    raw = _bind.read_raw_weights(mesh_object)  # SkinningError in Edit Mode
    names = group_names if group_names is not None else tuple(mesh_object.vertex_groups.keys())
    crc = _bind.slots_crc(*_bind.dense_slots(raw, names, cheap[3]))
    watch_.verified(mesh_object, token)
    if len(signature) != len(cheap) + 1 or crc != signature[len(cheap)]:
        return "weights changed", raw
    return None, raw


def _plain(value):
    """Tuples as lists, so a signature compares equal to its JSON round trip."""
    return json.loads(json.dumps(value))


# The Bind panel's verdicts: mesh object session_uid -> (stored signature, Watch, stale).
_PANEL = {}


@caches.register
def _clear_panel():
    _PANEL.clear()


def bind_is_stale(mesh_object, stored_signature=None):
    """True when ``mesh_object``'s deformation weights changed since its recorded bind.

    ``stored_signature``: the bind's signature as JSON (default ``Object.dqskin.bind_signature``,
    which ui defines and ``ui.properties.record_bind`` writes; saved with the file). False when
    none is stored. The weights are read only after the Mesh was updated since the last verdict
    (and once per file), so a panel may call this on every redraw. In Edit Mode the stored
    weights are out of date until it is left: the last verdict stands.
    """
    if stored_signature is None:
        settings = getattr(mesh_object, "dqskin", None)  # Object.dqskin: defined by dqskin.ui
        stored_signature = getattr(settings, "bind_signature", "") if settings is not None else ""
    if not stored_signature:
        return False  # never bound (or by a version that did not store it)
    from .modifier import modifier_settings

    try:
        armature_object = modifier_settings(mesh_object).armature_object
    except (ValueError, ReferenceError):  # no usable Armature modifier any more
        return True
    key = _uid(mesh_object)
    held = _PANEL.get(key)
    if held is None or held[0] != stored_signature:
        held = _PANEL[key] = [stored_signature, Watch(), False]
    if len(_PANEL) > 64:
        _PANEL.clear()
        _PANEL[key] = held
    try:
        reason, raw = check(mesh_object, armature_object, json.loads(stored_signature), held[1])
    except ValueError:  # Edit Mode
        return held[2]
    if reason is None and raw is None:
        return held[2]  # nothing changed since the last verdict
    held[2] = reason is not None
    if reason is not None and raw is None:
        held[1].forget()  # cheap part differs: check again next time
    return held[2]
