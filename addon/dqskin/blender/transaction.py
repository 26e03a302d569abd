# SPDX-License-Identifier: GPL-3.0-or-later
"""Every dqskin operation is a transaction: on failure nothing it made is left, nothing it moved stays moved.

:class:`Transaction` (a context manager) records, on entry,

- the IDs of the ``bpy.data`` collections an operation can create into (:data:`COLLECTIONS`:
  objects, meshes, collections, actions, node groups, materials, curves, fonts, shape keys,
  images, texts, armatures),
- the scene's frame (and subframe), the view layer's selection and active object,
- per object of the scene: its modifiers' ``show_viewport`` / ``show_render`` flags and the
  object's ``hide_viewport`` / ``hide_render`` / ``hide_get()``.

On an exception inside the block, a BaseException too (a cancellation, ``KeyboardInterrupt``), it
removes every ID created since (one ``batch_remove``), puts the recorded state back, and re-raises.
:func:`error_line` turns the exception into the one line
a user sees (it names the object or file and what to do).

:func:`operator` is the one-line class decorator for every dqskin operator: it runs ``execute``,
``invoke`` and ``modal`` inside a Transaction; an exception becomes ``self.report({'ERROR'}, line)``
and ``{'CANCELLED'}``, and a ``{'CANCELLED'}`` return (a refusal) also rolls back, so a refusing
operator leaves nothing behind either. A modal run keeps its transaction open until it ends.

The scripts use the same through ``scripts/_script_support.py`` (``run``).
"""
import errno
import functools
import sys
import traceback

import bpy

__all__ = ("COLLECTIONS", "Transaction", "error_line", "operator", "HANDLED", "on_rollback", "active")

#: The ``bpy.data`` collections a dqskin operation may add to (those this Blender has).
COLLECTIONS = ("objects", "meshes", "collections", "actions", "node_groups", "materials", "curves",
               "fonts", "shape_keys", "images", "texts", "armatures")

#: The exceptions that are the user's input or environment (reported as one line, no traceback).
HANDLED = (ValueError, OSError, MemoryError, RuntimeError, ReferenceError, OverflowError)


#: The open transactions, innermost last (``on_rollback`` registers with the innermost).
_OPEN = []


def active():
    """The innermost open :class:`Transaction`, or None."""
    return _OPEN[-1] if _OPEN else None


def on_rollback(undo):
    """Run ``undo()`` if the innermost open transaction rolls back (files, caches: what
    ``bpy.data`` does not show). Without an open transaction this does nothing."""
    if _OPEN:
        _OPEN[-1].undo.append(undo)


def _pointer(datablock):
    try:
        return datablock.as_pointer()
    except ReferenceError:
        return None


class Transaction:
    """``with Transaction(): ...``: on an exception, remove what was created and restore the state.

    ``scene`` defaults to the context's. Nesting is fine (an inner one rolls back its own part).
    ``created()`` lists the IDs made so far (for tests and for callers that keep them).
    """

    def __init__(self, scene=None, view_layer=None):
        context = bpy.context
        self.scene = scene if scene is not None else getattr(context, "scene", None)
        self.view_layer = view_layer if view_layer is not None else getattr(context, "view_layer", None)
        self._ids = {}
        self._state = None
        self.undo = []  # callables run (last first) on rollback

    # -- recording --------------------------------------------------------------------------
    def __enter__(self):
        data = bpy.data
        self._ids = {name: {_pointer(i) for i in getattr(data, name)} for name in COLLECTIONS
                     if hasattr(data, name)}
        self._state = self._record_state()
        _OPEN.append(self)
        return self

    def close(self):
        """Leave the open-transaction stack (``__exit__`` does it; the operator wrapper too)."""
        if self in _OPEN:
            _OPEN.remove(self)

    def _record_state(self):
        scene, layer = self.scene, self.view_layer
        state = {"frame": None, "selected": None, "active": None, "objects": {}}
        if scene is None:
            return state
        state["frame"] = (scene.frame_current, scene.frame_subframe)
        if layer is not None:
            try:
                state["selected"] = {o.name_full for o in layer.objects
                                     if o is not None and o.select_get(view_layer=layer)}
                active = layer.objects.active
                state["active"] = active.name_full if active is not None else ""
            except (RuntimeError, ReferenceError):
                pass
        for obj in scene.objects:
            if obj is None:  # a base of a removed object, until the view layer resyncs
                continue
            state["objects"][obj.name_full] = (
                obj.hide_viewport, obj.hide_render, _hidden(obj, layer),
                [(m.name, m.show_viewport, m.show_render) for m in obj.modifiers],
            )
        return state

    def created(self):
        """The IDs created since entry, objects first."""
        made = []
        for name, before in self._ids.items():
            made.extend(i for i in getattr(bpy.data, name) if _pointer(i) not in before)
        return made

    # -- rolling back -----------------------------------------------------------------------
    def __exit__(self, exc_type, exc, tb):
        self.close()
        if exc_type is not None:
            self.rollback()
        return False

    def rollback(self):
        """Remove what was created and restore the recorded state (also usable without an error)."""
        undo, self.undo = self.undo, []
        for call in reversed(undo):
            try:
                call()
            except Exception:  # noqa: BLE001 (a clean-up must not hide the error being rolled back)
                traceback.print_exc(file=sys.stderr)
        made = [i for i in self.created() if getattr(i, "library", None) is None]
        if made:
            try:
                bpy.data.batch_remove(made)
            except (RuntimeError, ReferenceError, TypeError):
                for datablock in made:  # one by one, skipping what went with another
                    _remove_one(datablock)
        self._restore_state()

    def _restore_state(self):
        state, scene, layer = self._state, self.scene, self.view_layer
        if not state or scene is None:
            return
        try:
            scene.name  # noqa: B018 (raises ReferenceError when the scene is gone)
        except ReferenceError:
            return
        objects = scene.objects
        for name, (hide_viewport, hide_render, hidden, modifiers) in state["objects"].items():
            obj = objects.get(name)
            if obj is None or obj.library is not None:
                continue
            flags = {m[0]: m[1:] for m in modifiers}
            for m in obj.modifiers:
                if m.name in flags and (m.show_viewport, m.show_render) != flags[m.name]:
                    m.show_viewport, m.show_render = flags[m.name]
            if obj.hide_viewport != hide_viewport:
                obj.hide_viewport = hide_viewport
            if obj.hide_render != hide_render:
                obj.hide_render = hide_render
            if hidden is not None and _hidden(obj, layer) != hidden:
                _quiet(lambda o=obj, h=hidden: o.hide_set(h, view_layer=layer))
        if layer is not None and state["selected"] is not None:
            for obj in layer.objects:
                if obj is None:  # a base of an object just removed, until the view layer resyncs
                    continue
                want = obj.name_full in state["selected"]
                if _quiet(lambda o=obj: o.select_get(view_layer=layer)) != want:
                    _quiet(lambda o=obj, w=want: o.select_set(w, view_layer=layer))
            active = layer.objects.get(state["active"]) if state["active"] else None
            if layer.objects.active != active:
                _quiet(lambda: setattr(layer.objects, "active", active))
        frame = state["frame"]
        if frame is not None and (scene.frame_current, scene.frame_subframe) != frame:
            scene.frame_set(frame[0], subframe=frame[1])


def _hidden(obj, layer):
    try:
        return obj.hide_get(view_layer=layer) if layer is not None else obj.hide_get()
    except RuntimeError:  # not in this view layer
        return None


def _quiet(call):
    try:
        return call()
    except (RuntimeError, ReferenceError):
        return None


def _remove_one(datablock):
    try:
        bpy.data.batch_remove([datablock])
    except (RuntimeError, ReferenceError, TypeError):
        pass


# ------------------------------------------------------------------------------------------------
# The line a user sees


def error_line(exc, subject=""):
    """One line for ``exc``: names ``subject`` (an object or file name) when the text does not,
    and says what to do."""
    if isinstance(exc, OSError):
        where = f"'{exc.filename}'" if exc.filename else (subject or "the file")
        if exc.errno == errno.ENOSPC:
            line = f"cannot write {where}: the disk is full; free some space or choose another folder"
        elif exc.errno in (errno.EFBIG, getattr(errno, "EDQUOT", -1)):
            line = (f"cannot write {where}: {exc.strerror} (a size limit or quota was reached); "
                    "free some space or choose another folder")
        elif isinstance(exc, IsADirectoryError):
            line = f"cannot write {where}: it is a folder; give a file name"
        elif isinstance(exc, PermissionError):
            line = f"cannot write {where}: permission denied; choose another folder"
        else:
            line = f"cannot use {where}: {exc.strerror or exc}; check the path"
    elif isinstance(exc, MemoryError):
        line = "out of memory; use a smaller mesh, fewer frames or close other programs"
    elif isinstance(exc, RuntimeError):
        text = (str(exc).strip().splitlines() or ["Blender refused the operation"])[-1]
        line = text.removeprefix("Error: ")
    elif isinstance(exc, ReferenceError):
        line = "an object was deleted while dqskin used it; run the tool again"
    else:
        line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if subject and subject not in line:
        line = f"{subject}: {line}"
    return line


# ------------------------------------------------------------------------------------------------
# Operators

_TXN = "_dqskin_transaction"


def _subject(context):
    obj = getattr(context, "object", None)
    try:
        return obj.name if obj is not None else ""
    except ReferenceError:
        return ""


def _wrap(method, with_event):
    """``method`` run as a transaction. Blender checks an operator function's argument count, so
    the wrapper has the exact signature: (self, context) or (self, context, event)."""
    if with_event:
        @functools.wraps(method)
        def run_event(self, context, event):
            return _run(self, context, method, (event,))

        return run_event

    @functools.wraps(method)
    def run(self, context):
        return _run(self, context, method, ())

    return run


def _run(self, context, method, args):
    txn = self.__dict__.get(_TXN) if hasattr(self, "__dict__") else None
    fresh = txn is None
    if fresh:
        txn = Transaction(scene=getattr(context, "scene", None),
                          view_layer=getattr(context, "view_layer", None))
        txn.__enter__()
    elif txn not in _OPEN:
        _OPEN.append(txn)  # a modal step: its clean-ups register with the run's transaction
    try:
        result = method(self, context, *args)
    except Exception as exc:  # noqa: BLE001 (everything is rolled back, then reported)
        txn.close()
        txn.rollback()
        _forget(self)
        if not isinstance(exc, HANDLED):
            traceback.print_exc(file=sys.stderr)
            line = f"{error_line(exc, _subject(context))} (an internal error: please report it)"
        else:
            line = error_line(exc, _subject(context))
        self.report({'ERROR'}, line)
        return {'CANCELLED'}
    txn.close()
    if 'RUNNING_MODAL' in result or 'PASS_THROUGH' in result:
        if fresh:
            try:
                self.__dict__[_TXN] = txn  # kept until the modal run ends
            except (AttributeError, TypeError):
                pass
        return result
    if 'CANCELLED' in result:
        txn.rollback()
    _forget(self)
    return result


def _wrap_cancel(method):
    @functools.wraps(method)
    def run(self, context):
        try:
            return method(self, context)
        finally:
            txn = self.__dict__.get(_TXN) if hasattr(self, "__dict__") else None
            if txn is not None:
                txn.rollback()
            _forget(self)

    return run


def _forget(operator_self):
    try:
        operator_self.__dict__.pop(_TXN, None)
    except AttributeError:
        pass


def operator(cls):
    """Class decorator: the operator's ``execute``/``invoke``/``modal`` run as a transaction
    (see the module docstring); ``cancel`` (Blender ending a modal run) rolls back too."""
    for name in ("execute", "invoke", "modal"):
        method = cls.__dict__.get(name)
        if method is not None:
            setattr(cls, name, _wrap(method, name != "execute"))
    if "cancel" in cls.__dict__:
        cls.cancel = _wrap_cancel(cls.__dict__["cancel"])
    return cls
