# SPDX-License-Identifier: GPL-3.0-or-later
"""Live preview: the mesh following the pose by the chosen method, in one of two places.

**In the modifier stack** (:func:`where` says ``"stack"``) wherever ``dqskin.blender.stack`` can host the
method: LBS, DQS, the blend, and CoR from Blender 4.2 on (its Geometry Nodes deformer). Turning the
preview on is :func:`dqskin.blender.stack.apply_to_stack` with the mesh's method, recorded as the
preview's (``"preview"`` in the stack record); turning it off is ``remove_from_stack``; a method change
applies again. Blender evaluates it: no handler, no copy, nothing hidden. What the viewport shows is
what renders and exports get, modifiers below keep working and weight painting works on the original.
Apply to Stack while it is on keeps it there for good (the record is no longer the preview's).

**A preview copy** (``"copy"``) only where the stack cannot host the method (``stack.refusal``): CoR
before Blender 4.2 (3.4 through the legacy add-on route), CoR with a mask group or envelopes,
the blend with a mask group; and when the mesh's "Preview Copy" option asks for dqskin's own numpy
engine (to check it against the stack). Then:

1. remember what is about to change on the mesh object (``Object.dqskin.saved_state``, JSON),
2. create the bridge's preview object (``dqskin.blender.preview``: its own mesh copy, skinned
   once by a cached :class:`~dqskin.blender.skinning.Skinner`; bad data fails here, before
   anything changed; the user's mesh is never written),
3. hide the original and switch off its Armature modifiers in the viewport (nothing evaluates twice).

The copy is for the viewport only (``hide_render``): a render shows the original exactly as
without the preview, deformed by Blender's own Armature modifier. From then on two handlers keep
it current: ``frame_change_post`` (scrubbing, playback) and ``depsgraph_update_post`` (moving bones,
changing the armature, editing the source mesh: its shape-key values, its weights). Whether the
weights must be read again is the Skinner's question, answered by ``dqskin.blender.freshness``
(whose handler runs before this one, so an edit is seen on the update it causes). Per update the
cost is one ``preview.update_preview``: the Skinner's evaluate (the kernel) and one
``write_positions``; :func:`frame_times` returns the measured seconds. Writing the preview mesh
triggers another depsgraph update, which names only the preview mesh: it is ignored, and a module
flag guards against re-entry.

A mesh linked into two scenes: the copy follows the scene it is shown in, the one it was turned
on in (its "DQ Skin" collection holds the preview object); that scene's frame and pose move it,
another scene's frame changes do not (``_shown_in``).

Turning it off (``disable``) removes the preview object and puts back exactly what step 1 saved.

Sessions hold names, never Blender pointers; a renamed source or preview is found again
through the ID pointers Blender keeps across renames (the preview's ``dqskin_preview_source``,
``Object.dqskin.preview_object``). They are rebuilt from the saved file state after
load, undo and redo (``@persistent`` handlers) and when the add-on is enabled. Without the
add-on a saved file opens as it was saved: the preview object is an ordinary static mesh,
named "<mesh> (DQ Skin live preview)", whose custom property ``dqskin_how_to_restore`` says how
to get the original back (enable DQ Skin and turn the preview off, or unhide the original and
turn its Armature modifier back on).
"""
import collections
import json
import time

import bpy
from bpy.app.handlers import persistent

from . import caches, freshness


class _Session:
    """One live preview: source mesh and preview object, by name (Blender pointers go stale)."""

    __slots__ = ("source_name", "preview_name", "mesh_name", "armature_names", "times")

    def __init__(self, source, preview_object, armature_names):
        self.source_name = source.name_full
        self.preview_name = preview_object.name_full
        self.mesh_name = preview_object.data.name_full
        self.armature_names = armature_names
        self.times = collections.deque(maxlen=240)


# Source object name -> _Session. File state, not a cache: rebuilt by reattach_all on load_post,
# undo and redo; emptied by caches.clear_caches (before a file loads) and on unregister.
_sessions = {}
_busy = False    # True while the handlers write previews (re-entry guard)
caches.register(_sessions.clear)


# --------------------------------------------------------------------------------------------
# Public API (called by Object.dqskin.preview's update callback and the operators)


def is_active(mesh_object):
    """True when the live preview of ``mesh_object`` is on: in its stack, or a copy's session runs."""
    return in_stack(mesh_object) or _session_of(mesh_object) is not None


def in_stack(mesh_object):
    """True when the live preview of ``mesh_object`` is in its modifier stack (put there by :func:`enable`)."""
    from . import stack

    return bool((stack.quiet_state(mesh_object) or {}).get("preview"))


#: Why a copy when the mesh's "Preview Copy" option is on.
FORCED_COPY = "Preview Copy is on: dqskin's own engine, to check it against the stack"


def where(mesh_object):
    """``("stack", None)`` when the preview goes into the modifier stack, else ``("copy", why)`` (one line)."""
    from . import stack

    settings = getattr(mesh_object, "dqskin", None)
    if settings is not None and getattr(settings, "preview_copy", False):
        return "copy", FORCED_COPY
    try:
        method, blend_group = _bridge_method(mesh_object)
    except ValueError:
        return "stack", None  # apply_to_stack reports it
    why = stack.refusal(mesh_object, method, blend_group)
    return ("copy", why) if why else ("stack", None)


def enable(mesh_object):
    """Turn the live preview on. Returns None, or the error message (also in ``preview_error``).

    On error nothing is left changed and ``Object.dqskin.preview`` goes back to False.
    """
    from . import transaction

    settings = mesh_object.dqskin
    settings.preview_error = ""
    try:
        with transaction.Transaction():  # on failure: no preview object left, the mesh as it was
            if where(mesh_object)[0] == "stack":
                _start_in_stack(mesh_object)
            else:
                _start(mesh_object)
    except (ValueError, RuntimeError, OSError, MemoryError) as exc:  # SkinningError is a ValueError
        message = transaction.error_line(exc, mesh_object.name)
        _sessions.pop(mesh_object.name_full, None)
        if in_stack(mesh_object):  # a re-apply (method change) failed: the earlier preview's stack goes too
            from . import stack

            stack.remove_from_stack(mesh_object)
        _stop(mesh_object)
        if settings.preview:
            settings.preview = False  # its update callback finds nothing left to undo
        settings.preview_error = message  # after the callback, which clears it when it undoes a preview
        return message
    if not settings.preview:
        settings.preview = True  # when called directly: keep the checkbox truthful
    return None


def disable(mesh_object):
    """Turn the live preview off and restore the mesh object exactly as it was (a rig deleted while the
    preview's CoR stack kept it goes, as Remove from Stack does it)."""
    if in_stack(mesh_object):
        from . import stack

        stack.remove_from_stack(mesh_object, finish_delete=True)
    _stop(mesh_object)
    settings = mesh_object.dqskin
    settings.preview_error = ""
    if settings.preview:
        settings.preview = False


def refresh_session(mesh_object):
    """Show the current method and blend group (after either changed, or a rebind): the preview is
    stopped and started again, so it lands where :func:`where` now says (the stack applied again, or a
    new copy), by the one path every start takes. Returns None, or the error (the preview is then off)."""
    if not is_active(mesh_object):
        return None
    if in_stack(mesh_object) and where(mesh_object)[0] != "stack":
        from . import stack

        stack.remove_from_stack(mesh_object)  # (else apply_to_stack replaces the preview's stack itself)
    _stop(mesh_object)  # the copy and its session
    return enable(mesh_object)


def update_all(depsgraph=None):
    """Re-skin every live preview now (what the frame-change handler does)."""
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    _update_sessions(list(_sessions.values()), depsgraph)


def frame_times(mesh_object):
    """Seconds spent by each of the last (up to 240) preview updates of ``mesh_object``."""
    session = _session_of(mesh_object)
    return list(session.times) if session else []


def reattach_all():
    """Rebuild the sessions from the file state (after load, undo, redo, add-on enable)."""
    _sessions.clear()
    for obj in bpy.data.objects:
        settings = getattr(obj, "dqskin", None)
        if settings is None or not settings.preview or obj.type != 'MESH' or in_stack(obj):
            continue  # (in the stack: Blender evaluates it, there is no session)
        preview_object = settings.preview_object
        if preview_object is None or preview_object.name_full not in bpy.data.objects:
            # The user deleted the preview object: give the original back.
            _restore_state(obj)
            settings.preview = False
            continue
        _sessions[obj.name_full] = _Session(obj, preview_object, _armature_names(obj))
    if _sessions:
        update_all()  # a session whose mesh cannot be skinned any more pauses, saying why


# --------------------------------------------------------------------------------------------
# Sessions by name, followed through renames


def _session_of(mesh_object):
    """The session of ``mesh_object``, also when it or its preview was renamed since."""
    session = _sessions.get(mesh_object.name_full)
    if session is None and _sessions:
        _follow_renames()
        session = _sessions.get(mesh_object.name_full)
    return session


def _follow_renames():
    """Bring every session's names up to date after a rename of a source or a preview.

    The names are found again through the ID pointers Blender keeps across renames: the
    preview's ``dqskin_preview_source`` (to its source) and ``Object.dqskin.preview_object``
    (to its preview). A session whose source and preview are both gone by any name is left
    as it is: :func:`_update_sessions` treats it as deleted.
    """
    from . import preview as bridge_preview

    objects = bpy.data.objects
    for key, session in list(_sessions.items()):
        source = objects.get(session.source_name)
        preview_object = objects.get(session.preview_name)
        if source is not None and preview_object is not None:
            continue
        if preview_object is None and source is not None:
            preview_object = source.dqskin.preview_object
        elif source is None and preview_object is not None:
            candidate = preview_object.get(bridge_preview.SOURCE)
            source = candidate if isinstance(candidate, bpy.types.Object) else None
        elif source is None and preview_object is None:
            # Both renamed: the preview still owns its mesh copy, found by the mesh's name.
            mesh = bpy.data.meshes.get(session.mesh_name)
            owners = [o for o in objects if o.data == mesh and bridge_preview.is_preview(o)] if mesh else []
            if owners:
                preview_object = owners[0]
                candidate = preview_object[bridge_preview.SOURCE]
                source = candidate if isinstance(candidate, bpy.types.Object) else None
        if source is None or preview_object is None or source.dqskin.preview_object != preview_object:
            continue  # deleted (not renamed): handled by _update_sessions
        session.source_name = source.name_full
        session.preview_name = preview_object.name_full
        if preview_object.get(RESTORE_HINT) != restore_hint(source):
            preview_object[RESTORE_HINT] = restore_hint(source)  # names the source's new name
        if key != source.name_full:
            del _sessions[key]
            _sessions[source.name_full] = session


# --------------------------------------------------------------------------------------------
# Start and stop


def _bridge_method(mesh_object):
    from .skinning import method_from_settings

    return method_from_settings(mesh_object)


def _armature_names(mesh_object):
    """The names of the armatures the source follows (``modifier.driving_armatures``), and its
    armature parent (moving it moves the mesh)."""
    from .modifier import driving_armatures

    names = {arm.name_full for arm in driving_armatures(mesh_object)}
    if mesh_object.parent is not None and mesh_object.parent.type == 'ARMATURE':
        names.add(mesh_object.parent.name_full)
    return names


#: Custom property of the preview object: how to get the original back (read by a user who
#: opens the file without the add-on and finds the original hidden).
RESTORE_HINT = "dqskin_how_to_restore"


def preview_name(mesh_object):
    """The preview object's name: says what it is to a user without the add-on."""
    return f"{mesh_object.name} (DQ Skin live preview)"


def restore_hint(mesh_object):
    """The text stored on the preview object (:data:`RESTORE_HINT`)."""
    return (
        f"Live preview of '{mesh_object.name}' made by the DQ Skin add-on; the original is hidden "
        "and its Armature modifier is off in the viewport. To get it back: enable DQ Skin and turn "
        f"Live Preview off; or, without the add-on, delete this object, unhide '{mesh_object.name}' "
        "and turn its Armature modifier back on in the viewport"
    )


def _start_in_stack(mesh_object):
    from ..errors import SkinningError
    from . import owned, stack

    owned.require_writable(mesh_object, "put its method into its modifier stack")

    state = stack.stack_state(mesh_object)
    if state is not None and not state.get("preview"):
        raise SkinningError(f"{mesh_object.name}: its {state['method'].upper()} is in the modifier stack already "
                            "(Apply to Stack), so the viewport shows it; Remove from Stack to preview another method")
    method, blend_group = _bridge_method(mesh_object)
    stack.apply_to_stack(mesh_object, method, blend_group=blend_group, preview=True)
    try:
        _check_finite(mesh_object)
    except SkinningError:
        stack.remove_from_stack(mesh_object)
        raise


def _check_finite(mesh_object):
    """SkinningError naming the first vertex when what the stack shows is not finite (a NaN in the mesh,
    a pose that overflows), as the copy refuses to write it; the evaluated stack when it keeps the vertex
    count, else the mesh's own positions."""
    from .. import validate
    from ..errors import SkinningError
    from .mesh_io import evaluated_positions, read_positions

    shown = evaluated_positions(mesh_object)
    if len(shown) != len(mesh_object.data.vertices):  # a modifier below changes the topology
        shown = read_positions(mesh_object.data)
    try:
        validate.finite_array(shown, mesh_object.name)
    except ValueError as exc:
        raise SkinningError(str(exc)) from None


def _start(mesh_object):
    from . import preview as bridge_preview

    settings = mesh_object.dqskin
    if bridge_preview.is_preview(mesh_object):
        source = mesh_object[bridge_preview.SOURCE]
        raise ValueError(
            f"{mesh_object.name}: is a dqskin preview; turn the preview on for "
            f"'{getattr(source, 'name', '?')}' instead"
        )
    if is_active(mesh_object):
        return
    from . import owned

    # The preview hides the original and switches its Armature modifier off: linked data
    # cannot take that (an override can), so refuse before anything is made.
    owned.require_writable(mesh_object, "hide it and switch its Armature modifier off for the preview")

    view_layer = bpy.context.view_layer
    active = view_layer.objects.active
    state = {
        "hide_viewport": mesh_object.hide_viewport,
        "hidden": _safe(mesh_object.hide_get, False),
        "selected": _safe(mesh_object.select_get, False),
        "active": active is not None and active.name_full == mesh_object.name_full,
        "modifiers": [
            [m.name, m.show_viewport] for m in mesh_object.modifiers if m.type == 'ARMATURE'
        ],
    }
    method, blend_group = _bridge_method(mesh_object)
    # Skins once and raises SkinningError for bad data before anything is changed.
    preview_object = bridge_preview.create_preview(
        mesh_object, method, name=preview_name(mesh_object), blend_group=blend_group
    )
    preview_object[RESTORE_HINT] = restore_hint(mesh_object)
    # Viewport only: a render (F12) shows the original with its own Armature modifier, as
    # without the preview; for a render of dqskin's result, bake it.
    preview_object.hide_render = True
    settings.saved_state = json.dumps(state)
    settings.preview_object = preview_object

    for m in mesh_object.modifiers:
        if m.type == 'ARMATURE':
            m.show_viewport = False
    _safe(lambda: mesh_object.hide_set(True))

    session = _Session(mesh_object, preview_object, _armature_names(mesh_object))
    _sessions[mesh_object.name_full] = session
    _update_session(session, bpy.context.evaluated_depsgraph_get())


def _stop(mesh_object):
    """Remove the preview object and restore the saved state (safe to call when off)."""
    session = _session_of(mesh_object)
    if session is not None:
        _sessions.pop(session.source_name, None)
    settings = mesh_object.dqskin
    preview_object = settings.preview_object
    if preview_object is not None:
        from . import preview as bridge_preview

        settings.preview_object = None
        # Only this mesh's own preview: a duplicate of the mesh shares the pointer, not the preview.
        if bridge_preview.is_preview(preview_object) and preview_object[bridge_preview.SOURCE] == mesh_object:
            bridge_preview.remove_preview(preview_object)
    _restore_state(mesh_object)


def _restore_state(mesh_object):
    settings = mesh_object.dqskin
    if not settings.saved_state:
        return
    state = json.loads(settings.saved_state)
    settings.saved_state = ""
    shown = dict(state.get("modifiers", ()))
    for m in mesh_object.modifiers:
        if m.name in shown:
            m.show_viewport = shown[m.name]
    mesh_object.hide_viewport = state.get("hide_viewport", False)
    _safe(lambda: mesh_object.hide_set(state.get("hidden", False)))
    _safe(lambda: mesh_object.select_set(state.get("selected", False)))
    view_layer = bpy.context.view_layer
    if state.get("active") and view_layer.objects.active is None:
        _safe(lambda: setattr(view_layer.objects, "active", mesh_object))


def _safe(call, default=None):
    """Run a view-layer call that raises RuntimeError when the object is not in the view layer."""
    try:
        return call()
    except RuntimeError:
        return default


# --------------------------------------------------------------------------------------------
# Per-frame work


def _update_session(session, depsgraph):
    """Skin the source for the current pose into the preview object (the bridge's update)."""
    global _busy
    from . import preview as bridge_preview

    preview_object = bpy.data.objects[session.preview_name]
    start = time.perf_counter()
    _busy = True
    try:
        bridge_preview.update_preview(preview_object, depsgraph)
    finally:
        _busy = False
    session.mesh_name = preview_object.data.name_full  # the bridge re-copies it on a topology change
    session.times.append(time.perf_counter() - start)


def _update_sessions(sessions, depsgraph):
    """Update each session; a failing one keeps its session and shows why until it works again."""
    objects = bpy.data.objects
    if any(s.source_name not in objects or s.preview_name not in objects for s in sessions):
        _follow_renames()
    for session in sessions:
        source = bpy.data.objects.get(session.source_name)
        if source is None:
            # The mesh was deleted: its preview stays as a static mesh.
            _sessions.pop(session.source_name, None)
            continue
        settings = source.dqskin
        if session.preview_name not in bpy.data.objects:
            # The user deleted the preview object: give the mesh back as it was.
            _sessions.pop(session.source_name, None)
            mesh = bpy.data.meshes.get(session.mesh_name)
            if mesh is not None and mesh.users == 0:
                bpy.data.meshes.remove(mesh)  # the preview's own copy, now an orphan
            _restore_state(source)
            settings.preview = False
            continue
        try:
            _update_session(session, depsgraph)
        except (ValueError, ReferenceError) as exc:
            # E.g. the mesh is in Edit Mode, or its armature was removed: say so, retry next time.
            message = str(exc)
            if settings.preview_error != message:
                settings.preview_error = message
                print(f"dqskin: live preview of {session.source_name} paused: {message}")
            continue
        if settings.preview_error:
            settings.preview_error = ""


def _shown_in(session, scene):
    """True when the session's preview object is in ``scene`` (the scene it follows).

    A mesh linked into two scenes has its preview in one of them: the scene it was turned on in
    (dqskin's "DQ Skin" collection of that scene holds it). The preview follows that scene's
    frame and pose; a frame change or an edit in the other scene leaves it as it is.
    """
    if scene is None or session.preview_name not in bpy.data.objects:
        return True  # deleted or renamed: _update_sessions follows or cleans up
    try:
        return scene.objects.get(session.preview_name) is not None
    except (ReferenceError, AttributeError):
        return True


@persistent
def _on_frame_change(scene, depsgraph=None):
    if _busy or not _sessions:
        return
    sessions = [s for s in _sessions.values() if _shown_in(s, scene)]
    if sessions:
        _update_sessions(sessions, depsgraph or bpy.context.evaluated_depsgraph_get())


@persistent
def _on_depsgraph_update(scene, depsgraph):
    if _busy or not _sessions:
        return
    armatures = set()      # names of armature objects that moved or changed
    edited = set()         # names of meshes and shape keys that were edited
    everything = False
    for update in depsgraph.updates:
        datablock = update.id
        if isinstance(datablock, bpy.types.Object):
            if datablock.type == 'ARMATURE':
                armatures.add(datablock.original.name_full)
        elif isinstance(datablock, (bpy.types.Mesh, bpy.types.Key)):
            edited.add(datablock.original.name_full)
        elif isinstance(datablock, (bpy.types.Armature, bpy.types.Action)):
            everything = True
    if not (armatures or edited or everything):
        return
    objects = bpy.data.objects
    if any(s.source_name not in objects or s.preview_name not in objects for s in _sessions.values()):
        _follow_renames()
    todo = []
    shown = getattr(depsgraph, "scene", None)
    shown = getattr(shown, "original", shown)
    for session in _sessions.values():
        if not _shown_in(session, shown):
            continue  # another scene's preview: it follows its own scene (see _shown_in)
        source = objects.get(session.source_name)
        if source is None or session.preview_name not in objects:
            todo.append(session)  # _update_sessions cleans it up
            continue
        if source.type == 'MESH' and _source_edited(source, session, edited):
            todo.append(session)  # the Skinner re-reads the weights if the Mesh was updated
        elif everything or _armature_names(source) & armatures:
            todo.append(session)
    if todo:
        _update_sessions(todo, depsgraph)


def _source_edited(source, session, edited):
    """True when the source's own mesh or its shape keys are among the ``edited`` names.

    The preview's own mesh (written by every update) never counts: that would recurse.
    """
    mesh = source.data
    if mesh is None or mesh.name_full == session.mesh_name:
        return False
    if mesh.name_full in edited:
        return True
    keys = mesh.shape_keys
    return keys is not None and keys.name_full in edited


@persistent
def _on_file_state_change(*_args):
    """load_post, undo_post, redo_post: Blender pointers changed, rebuild the sessions."""
    reattach_all()


_HANDLERS = (
    ("frame_change_post", _on_frame_change),
    ("depsgraph_update_post", _on_depsgraph_update),
    ("load_post", _on_file_state_change),
    ("undo_post", _on_file_state_change),
    ("redo_post", _on_file_state_change),
)


def _reattach_later():
    reattach_all()
    return None  # one-shot timer


def register():
    freshness.watch()  # its handler first, so each update's weight edits are seen by this one's
    for name, handler in _HANDLERS:
        handlers = getattr(bpy.app.handlers, name)
        if handler not in handlers:
            handlers.append(handler)
    try:
        reattach_all()
    except AttributeError:
        # bpy.data is restricted while Blender enables add-ons at start-up: retry from a timer.
        bpy.app.timers.register(_reattach_later, first_interval=0.0)


def unregister():
    for name, handler in _HANDLERS:
        handlers = getattr(bpy.app.handlers, name)
        while handler in handlers:
            handlers.remove(handler)
    if bpy.app.timers.is_registered(_reattach_later):
        bpy.app.timers.unregister(_reattach_later)
    _sessions.clear()
