# SPDX-License-Identifier: GPL-3.0-or-later
"""Operator: add one of the built-in sample rigs (default: the candy wrapper) to the scene.

The rig is built by ``dqskin.blender.sample_rigs.build``; this operator only picks the rig,
binds the new mesh, selects it and reports.
"""
from bpy.props import EnumProperty
from bpy.types import Operator

from ..blender import transaction
from . import properties
from .preferences import get_preferences

_DEFAULT_RIG = "candy_wrapper"
_rig_items = []  # Blender keeps pointers into dynamic enum items: hold them here.


def _rig_enum_items(self, context):
    from ..blender import sample_rigs

    names = sample_rigs.available()
    # The candy wrapper first: it is the default and the one a new user should see.
    names.sort(key=lambda n: (n != _DEFAULT_RIG, n))
    _rig_items[:] = [
        (name, name.replace("_", " ").title(), f"Add the '{name}' sample rig", i)
        for i, name in enumerate(names)
    ] or [(_DEFAULT_RIG, "Candy Wrapper", "The built-in candy-wrapper rig", 0)]
    return _rig_items


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_add_sample_rig(Operator):
    """Add a sample rig: by default a cylinder on two bones with a keyed 0 to 180 degree twist,
    where linear skinning pinches and dual quaternion skinning keeps the volume"""

    bl_idname = "dqskin.add_sample_rig"
    bl_label = "Add Sample Rig"
    bl_options = {'REGISTER', 'UNDO'}

    rig: EnumProperty(
        name="Rig",
        description="Which sample rig to add",
        items=_rig_enum_items,
    )

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context)

    def execute(self, context):
        from ..blender import sample_rigs

        name = self.rig or _DEFAULT_RIG
        was = (context.scene.frame_start, context.scene.frame_end)
        try:
            rig = sample_rigs.build(name, scene=context.scene)
        except ValueError as exc:  # SampleRigError, and the bridge's SkinningError
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        mesh_object = rig["mesh"]
        mesh_object.dqskin.method = get_preferences(context).method
        for obj in context.view_layer.objects:
            obj.select_set(False)
        mesh_object.select_set(True)
        context.view_layer.objects.active = mesh_object
        # Bind right away, so the preview and comparison are one click away.
        from ..blender import bind as bridge_bind

        try:
            properties.record_bind(mesh_object, bridge_bind.read_bind(mesh_object))
        except ValueError as exc:  # SkinningError
            self.report({'WARNING'}, f"{mesh_object.name}: added but not bound ({exc})")
        now = (rig["frame_start"], rig["frame_end"])
        # The rig sets the scene's frame range to its own: say so when that changed the user's range.
        changed = f"; the scene's frame range was {was[0]}-{was[1]}" if was != now else ""
        self.report(
            {'INFO'},
            f"{mesh_object.name}: sample rig added, frames {now[0]}-{now[1]}{changed}",
        )
        return {'FINISHED'}


classes = (
    DQSKIN_OT_add_sample_rig,
)
