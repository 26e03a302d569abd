"""Operator: bake the DQS result over a frame range to a .pc2 point cache or to shape keys."""
from bpy.props import EnumProperty
from bpy.types import Operator

from . import properties


class DQSKIN_OT_bake(Operator):
    """Bake this mesh skinned by dual quaternions over a frame range, so that it plays without dqskin"""

    bl_idname = "dqskin.bake"
    bl_label = "Bake DQ Skinning"
    bl_options = {'REGISTER', 'UNDO'}

    target: EnumProperty(
        name="Target",
        items=(
            ('PC2', "Point Cache", "A .pc2 file read back by a Mesh Cache modifier"),
            ('SHAPE_KEYS', "Shape Keys", "One shape key a frame on a copy of the mesh"),
        ),
        default='PC2',
    )

    @classmethod
    def poll(cls, context):
        return context.mode == 'OBJECT'

    def execute(self, context):
        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        self.report({'ERROR'}, f"{mesh_object.name}: bake not wired yet")
        return {'CANCELLED'}


classes = (
    DQSKIN_OT_bake,
)
