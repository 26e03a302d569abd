# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: bind a mesh to its armature, turn the live preview on and off.

The operators are thin: they find the mesh (``properties.require_mesh``), call the bridge
(``dqskin.blender.bind``, ``dqskin.blender.live``) and turn its errors into reports.
"""
import time

import bpy
from bpy.types import Operator

from ..blender import transaction
from . import properties
from .preferences import get_preferences


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_bind(Operator):
    """Read this mesh's vertex weights for its armature and cache them for dqskin"""

    bl_idname = "dqskin.bind"
    bl_label = "Bind to Armature"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context)

    def execute(self, context):
        from ..blender import bind as bridge_bind
        from ..blender import live
        from ..errors import SkinningError

        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        settings = mesh_object.dqskin
        first_bind = not settings.is_bound

        wm = context.window_manager
        start = time.perf_counter()
        # The bar follows the read chunk by chunk (0..1); it shows on meshes slow enough to watch.
        wm.progress_begin(0.0, 1.0)
        try:
            bind = bridge_bind.read_bind(mesh_object, progress=wm.progress_update)
            properties.record_bind(mesh_object, bind)
            if first_bind:
                settings.method = get_preferences(context).method
            if live.is_active(mesh_object):
                live.refresh_session(mesh_object)
        except SkinningError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        finally:
            wm.progress_end()
        settings.bind_seconds = time.perf_counter() - start
        self.report(
            {'INFO'},
            f"{mesh_object.name}: bound {settings.bind_vertex_count} vertices to "
            f"{settings.bind_bone_count} bones of {settings.bind_armature}",
        )
        return {'FINISHED'}


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_preview_toggle(Operator):
    """Show this mesh skinned by dqskin, following the pose live; run again to restore the mesh"""

    bl_idname = "dqskin.preview_toggle"
    bl_label = "Toggle Live Preview"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context, ('OBJECT', 'POSE'))

    def execute(self, context):
        from ..blender import live

        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        if live.is_active(mesh_object) or mesh_object.dqskin.saved_state:
            live.disable(mesh_object)
            return {'FINISHED'}
        error = live.enable(mesh_object)
        if error:
            self.report({'ERROR'}, error)
            return {'CANCELLED'}
        return {'FINISHED'}


classes = (
    DQSKIN_OT_bind,
    DQSKIN_OT_preview_toggle,
)


def register():
    from ..blender import live

    live.register()


def unregister():
    from ..blender import live

    live.unregister()
