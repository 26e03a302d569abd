"""Operators: compare LBS and DQS side by side, and remove the comparison again."""
from bpy.types import Operator

from . import properties


class DQSKIN_OT_compare(Operator):
    """Place an LBS and a DQS copy of this mesh side by side, coloured by how far they differ,
    and measure both (volume ratio, smallest joint radius, largest displacement)"""

    bl_idname = "dqskin.compare"
    bl_label = "Compare LBS vs DQS"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return context.mode == 'OBJECT'

    def execute(self, context):
        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        self.report({'ERROR'}, f"{mesh_object.name}: comparison not wired yet")
        return {'CANCELLED'}


class DQSKIN_OT_compare_clear(Operator):
    """Remove the LBS and DQS comparison copies, their labels and heat map"""

    bl_idname = "dqskin.compare_clear"
    bl_label = "Remove Comparison"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return context.mode == 'OBJECT'

    def execute(self, context):
        mesh_object = properties.require_mesh(self, context)
        if mesh_object is None:
            return {'CANCELLED'}
        self.report({'ERROR'}, f"{mesh_object.name}: comparison not wired yet")
        return {'CANCELLED'}


classes = (
    DQSKIN_OT_compare,
    DQSKIN_OT_compare_clear,
)
