# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: bind a mesh to its armature, turn the live preview on and off.

The operators are thin: they find the meshes (``properties.require_meshes``: the selected ones and every
mesh a selected armature deforms, one report each), call the bridge (``dqskin.blender.bind``,
``dqskin.blender.cor``, ``dqskin.blender.live``) and turn its errors into reports. The Bind with method
CoR computes the centres of rotation: for one mesh from the UI (``invoke``) in the bridge's worker
thread (``cor.CenterWorker``) with a progress bar, Esc cancelling (nothing is kept: the bind is recorded
and the centres stored only once they are complete); from a script, headless or for several meshes
(``execute``) synchronously, one mesh after the other.
"""
import time

import bpy
from bpy.types import Operator

from ..blender import transaction
from . import properties
from .preferences import METHOD_ITEMS, get_preferences


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_bind(Operator):
    """Read this mesh's vertex weights for its armature and cache them for dqskin; with Centers of
    Rotation, also compute the rest centres (a progress bar; Esc cancels and changes nothing)"""

    bl_idname = "dqskin.bind"
    bl_label = "Bind to Armature"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context)

    def _begin(self, context, progress, mesh_object=None):
        """Read the weights of ``mesh_object`` (default: the one mesh the context names); the CoR job
        when the centres must be computed. None after a report."""
        from ..blender import bind as bridge_bind
        from ..blender import cor as bridge_cor

        if mesh_object is None:
            mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return None
        settings = mesh_object.dqskin
        first_bind = not settings.is_bound
        # A first bind gives the preferences' method, unless the mesh already has one of the user's choice.
        chosen = not first_bind or settings.is_property_set("method")
        method = settings.method if chosen else get_preferences(context).method
        self._state = dict(mesh=mesh_object, name=mesh_object.name, first=first_bind, method=method,
                           start=time.perf_counter())
        from ..blender import mesh_io

        # Every method skins these positions: a vertex no method can move is said now, not by the next
        # Compare, Apply or Bake ("fix that vertex ... and bind again").
        mesh_io.finite_positions(mesh_object, mesh_io.read_positions(mesh_object.data), "bind again",
                                 shape_keys=False)
        bind = bridge_bind.read_bind(mesh_object, progress=progress)
        job = bridge_cor.job_if_needed(mesh_object, bind) if method == 'COR' else None
        self._state.update(bind=bind, job=job)
        return self._state

    def _finish(self, context):
        """Keep what was computed (main thread) and record the bind."""
        from ..blender import live

        state = self._state
        mesh_object, job = state["mesh"], state["job"]
        settings = mesh_object.dqskin
        where = job.store(mesh_object) if job is not None else None
        properties.record_bind(mesh_object, state["bind"])
        if state["first"]:
            settings.method = state["method"]
        if live.is_active(mesh_object):
            live.refresh_session(mesh_object)
        settings.bind_seconds = time.perf_counter() - state["start"]
        text = (f"{mesh_object.name}: bound {settings.bind_vertex_count} vertices to "
                f"{settings.bind_bone_count} bones of {settings.bind_armature}")
        if job is not None:
            text += f"; centres of rotation in {job.seconds:.2f} s"
            if where == "memory":
                text += " (kept in memory: the mesh is linked; they are computed again after reopening)"
        idle = state["bind"].unweighted_count()
        if idle and idle == settings.bind_vertex_count:
            self.report({'WARNING'}, f"{text}; but no vertex has a weight for a deforming bone, so nothing will "
                                     "move: paint weights (or parent with Automatic Weights), then bind again")
            return {'FINISHED'}
        if idle:
            text += f"; {idle} of them have no weight for a deforming bone and stay at rest"
        self.report({'INFO'}, text)
        return {'FINISHED'}

    def execute(self, context):
        """Synchronous (scripts, headless ``bpy.ops``, several meshes): every mesh the tools act on
        (``properties.require_meshes``: the selected meshes and those a selected armature deforms),
        one report each; the bar follows the reads and the centres."""
        meshes = properties.require_meshes(self, context)
        if not meshes:
            return {'CANCELLED'}
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)
        count = len(meshes)

        def bind(mesh_object, i):
            def bar(f, start=i / count):
                wm.progress_update(start + f / count)

            state = self._begin(context, progress=lambda f: bar(0.1 * f), mesh_object=mesh_object)
            if state["job"] is not None:
                state["job"].run(progress=lambda f: bar(0.1 + 0.9 * f))
            self._finish(context)  # reports the bind itself
            return None

        try:  # an error stops it; the meshes before keep their (complete) binds
            _done, failed = properties.for_each_target(self, meshes, bind, stop_on_error=True)
        finally:
            wm.progress_end()
        return {'CANCELLED'} if failed else {'FINISHED'}

    def invoke(self, context, event):
        """From the UI: the centres are computed in a worker thread, Esc cancels."""
        from ..errors import SkinningError

        if context.window is None or bpy.app.background or len(properties.target_meshes(context)) > 1:
            return self.execute(context)  # several meshes: one after the other, synchronously
        try:
            state = self._begin(context, progress=None)
        except SkinningError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        if state is None:
            return {'CANCELLED'}
        if state["job"] is None:
            return self._finish(context)
        if state["name"] in _COMPUTING:
            self.report({'ERROR'}, f"{state['name']}: its centres of rotation are being computed already; "
                        "wait for that bind or press Esc")
            return {'CANCELLED'}
        _COMPUTING.add(state["name"])
        from ..blender import cor as bridge_cor

        wm = context.window_manager
        self._worker = bridge_cor.CenterWorker(state["job"]).start()
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0.0, 1.0)
        _status(context, f"DQ Skin: computing the centres of rotation of {state['name']} (Esc cancels)")
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        from ..errors import SkinningError

        worker = self._worker
        if event.type == 'ESC' and event.value == 'PRESS':
            worker.cancel()  # seen by the job's next progress call; the timer then ends it
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        context.window_manager.progress_update(worker.fraction)
        if not worker.done:
            return {'RUNNING_MODAL'}
        self._end(context)
        if worker.cancelled:
            self.report({'WARNING'}, f"{self._state['name']}: bind cancelled; nothing was changed")
            return {'CANCELLED'}
        if worker.error is not None:
            message = str(worker.error) if isinstance(worker.error, SkinningError) else (
                f"{self._state['name']}: the centres of rotation failed: {worker.error!r}")
            self.report({'ERROR'}, message)
            return {'CANCELLED'}
        try:
            return self._finish(context)
        except (SkinningError, ReferenceError) as exc:  # the mesh changed or went meanwhile
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}

    def cancel(self, context):
        """Blender ends the operator (file closed, window gone): stop the worker, keep nothing."""
        self._worker.cancel()
        self._worker.join()
        self._end(context)

    def _end(self, context):
        _COMPUTING.discard(self._state["name"])
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        _status(context, None)


# Meshes (by name) whose centres a modal Bind is computing now: one computation per mesh at a time.
_COMPUTING = set()


def _status(context, text):
    workspace = getattr(context, "workspace", None)
    if workspace is not None and hasattr(workspace, "status_text_set"):
        workspace.status_text_set(text)


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_preview_toggle(Operator):
    """Show this mesh skinned by its DQ Skin method, following the pose: in the modifier stack where Blender
    can host the method, else as a preview copy; run again to restore the mesh"""

    bl_idname = "dqskin.preview_toggle"
    bl_label = "Toggle Live Preview"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context, ('OBJECT', 'POSE'))

    def execute(self, context):
        """Every mesh the tools act on (``properties.require_meshes``): when any of them shows its
        preview, all previews go; else each gets one. One report per mesh."""
        from ..blender import live
        from ..errors import SkinningError

        meshes = properties.require_meshes(self, context)
        if not meshes:
            return {'CANCELLED'}
        showing = [m for m in meshes if live.is_active(m) or m.dqskin.saved_state]
        if showing:
            properties.for_each_target(self, showing, lambda m, _i: live.disable(m) or "live preview off")
            return {'FINISHED'}

        def enable(mesh_object, _index):
            error = live.enable(mesh_object)
            if error:
                raise SkinningError(error)
            if live.in_stack(mesh_object):
                return "live preview on, in the modifier stack"
            return f"live preview on, as a preview copy ({live.where(mesh_object)[1]})"

        enabled, failed = properties.for_each_target(self, meshes, enable, stop_on_error=True, report_each=True)
        if failed:  # all or nothing: the meshes before it get their own state back
            for done in reversed(enabled):
                live.disable(done)
            return {'CANCELLED'}
        return {'FINISHED'}


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_method_set(Operator):
    """Set the skinning method of every mesh the tools act on (the selected meshes, and every mesh a selected
    armature deforms); a live preview follows"""

    bl_idname = "dqskin.method_set"
    bl_label = "Set Method"
    bl_options = {'REGISTER', 'UNDO'}

    method: bpy.props.EnumProperty(name="Method", items=METHOD_ITEMS, default='DQS')

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context, ('OBJECT', 'POSE', 'PAINT_WEIGHT'))

    def execute(self, context):
        meshes = properties.require_meshes(self, context)
        if not meshes:
            return {'CANCELLED'}
        from ..blender import live

        name = next(n for key, n, _d in METHOD_ITEMS if key == self.method)

        def set_method(mesh_object, _index):
            if mesh_object.library is not None and mesh_object.override_library is None:
                from ..errors import SkinningError

                raise SkinningError(f"{mesh_object.name}: linked from '{mesh_object.library.filepath}'; "
                                    "make a library override to change its settings")
            if mesh_object.dqskin.method == self.method and mesh_object.dqskin.is_property_set("method"):
                return f"already {name}"  # (a default value is written: it is the user's choice at the first bind)
            showing = live.is_active(mesh_object)
            mesh_object.dqskin.method = self.method  # its update re-skins a live preview
            if showing and not live.is_active(mesh_object):  # the preview could not follow: it is off, say why
                from ..errors import SkinningError

                raise SkinningError(f"method {name} set, live preview stopped: {mesh_object.dqskin.preview_error}")
            return f"method {name}"

        done, failed = properties.for_each_target(self, meshes, set_method)
        return {'FINISHED'} if done or not failed else {'CANCELLED'}


classes = (
    DQSKIN_OT_bind,
    DQSKIN_OT_preview_toggle,
    DQSKIN_OT_method_set,
)


def register():
    from ..blender import live

    live.register()


def unregister():
    from ..blender import live

    live.unregister()
