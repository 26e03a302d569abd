# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: put a mesh's skinning method into its real modifier stack, and take it out again.

Thin: they find the meshes (the active skinned mesh, or every mesh deformed by the active
armature), call ``dqskin.blender.stack`` and turn its errors into reports. What each method
becomes in the stack, and what is refused, is in that module's docstring and the README.
"""
from bpy.props import EnumProperty
from bpy.types import Operator

from ..blender import transaction
from . import properties


def _guarded(mesh_object, act):
    """``act()``, an unexpected error turned into one reported line (its traceback on the console).

    Not a transaction: the stack changes each mesh in steps a rollback of new datablocks cannot undo
    (modifiers added, switches turned, records written); ``dqskin.blender.stack`` puts a mesh back itself
    when its Apply fails, and the meshes done before it stay done."""
    import sys
    import traceback

    from ..errors import DqskinError, SkinningError

    try:
        return act()
    except DqskinError:
        raise
    except Exception as exc:  # noqa: BLE001 (reported, never a traceback in the UI)
        traceback.print_exc(file=sys.stderr)
        raise SkinningError(f"{transaction.error_line(exc, mesh_object.name)} (an internal error: please report it)")

METHOD_ITEMS = (
    ('SETTINGS', "Mesh's Method", "Each mesh's own DQ Skin method (and blend group)"),
    ('LBS', "Linear", "Blender's Armature modifier, Preserve Volume off"),
    ('DQS', "Dual Quaternion", "Blender's Armature modifier, Preserve Volume on"),
    ('BLEND', "Blend", "A plain Armature modifier followed by a Preserve Volume one mixing by the blend group"),
    ('COR', "Centers of Rotation", "A Geometry Nodes deformer generated for the rig (Blender 4.2 or later)"),
)
def _targets(operator, context):
    """The meshes to act on: every mesh the active armature deforms, else the active skinned mesh."""
    from ..blender import stack

    active = context.object
    if active is not None and active.type == 'ARMATURE':
        meshes = [o for o in stack.meshes_of_rig(active, context.scene.objects) if properties._source_of(o) is None]
        if not meshes:
            operator.report({'ERROR'}, f"{active.name}: no mesh in the scene is deformed by this armature; "
                                       "give a mesh an Armature modifier using it")
        return meshes
    mesh_object = properties.require_mesh(operator, context)
    return [] if mesh_object is None else [mesh_object]


def _nothing_moves(mesh_object):
    """Why no vertex of ``mesh_object`` will move (its bind's own words, or that no vertex has a weight for
    a deforming bone), or None when some will: what Bind says of the same mesh."""
    from ..blender import bind as bridge_bind
    from ..errors import DqskinError

    if any(m.type == 'ARMATURE' and m.use_bone_envelopes for m in mesh_object.modifiers):
        return None  # (the bones' envelopes move vertices no group weights)
    try:
        bind = bridge_bind.read_bind(mesh_object)
    except DqskinError as exc:
        reason = str(exc).split(": ", 1)[-1]
        return f"{reason}: nothing will move"
    if len(mesh_object.data.vertices) and bind.unweighted_count() == len(mesh_object.data.vertices):
        return ("no vertex has a weight for a deforming bone, so nothing will move: paint weights (or parent "
                "with Automatic Weights)")
    return None


def _bad_pose(mesh_object):
    """That a deforming bone of ``mesh_object``'s rig has a NaN or Inf pose now (the stack then deforms the
    mesh to NaN, as Blender's own modifier would), else None: what Bind and Compare refuse."""
    from ..blender import armature as bridge_armature

    for mod in mesh_object.modifiers:
        if mod.type == 'ARMATURE' and mod.object is not None and mod.object.type == 'ARMATURE':
            bone = bridge_armature.non_finite_pose_bone(mod.object)
            if bone is not None:
                return (f"bone '{bone}' of {mod.object.name} has a non-finite pose (NaN or Inf), so the mesh "
                        "deforms to nothing you can see: fix its transform, constraints or drivers")
    return None


def _method_of(operator, mesh_object):
    settings = getattr(mesh_object, "dqskin", None)
    if operator.method != 'SETTINGS':
        method = operator.method
    else:
        method = settings.method if settings is not None else 'DQS'
    blend_group = (settings.blend_group or None) if settings is not None else None
    return method.lower(), blend_group


class DQSKIN_OT_apply_to_stack(Operator):
    """Put the DQ Skin method into the mesh's modifier stack (every mesh of an active armature), so renders,
    exports and farms get it without the add-on"""

    bl_idname = "dqskin.apply_to_stack"
    bl_label = "Apply to Stack"
    bl_options = {'REGISTER', 'UNDO'}

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default='SETTINGS')

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context, ('OBJECT', 'POSE'))

    def execute(self, context):
        from ..blender import live, stack
        from ..errors import DqskinError, SkinningError

        meshes = _targets(self, context)
        if not meshes:
            return {'CANCELLED'}
        changed = []
        wm = context.window_manager

        def apply(mesh_object, _index):
            settings = getattr(mesh_object, "dqskin", None)
            if settings is not None and (settings.saved_state or (settings.preview and not live.in_stack(mesh_object))):
                raise SkinningError(f"{mesh_object.name}: its Live Preview copy is on; turn it off first")
            method, blend_group = _method_of(self, mesh_object)
            had_stack = stack.stack_state(mesh_object) is not None
            wm.progress_begin(0.0, 1.0)
            try:
                _guarded(mesh_object, lambda: stack.apply_to_stack(mesh_object, method, blend_group=blend_group,
                                                                   progress=wm.progress_update))
            except DqskinError:
                if had_stack:
                    changed.append(mesh_object)  # a re-apply first took the old stack out
                    if settings is not None and settings.preview and not live.in_stack(mesh_object):
                        settings.preview = False  # it was the Live Preview's stack: the preview is off now
                raise
            finally:
                wm.progress_end()
            changed.append(mesh_object)
            if settings is not None and settings.preview:
                settings.preview = False  # the Live Preview's stack is now kept for good
            idle = _nothing_moves(mesh_object) or _bad_pose(mesh_object)
            if idle:  # (LBS, DQS and the blend are Blender's modifiers: they take such a mesh without a word)
                self.report({'WARNING'}, f"{mesh_object.name}: in the modifier stack ({method}), but {idle}")
                return None
            return f"in the modifier stack ({method})"

        properties.for_each_target(self, meshes, apply, report_each=True)
        # FINISHED whenever something changed, so that the change is one undo step.
        return {'FINISHED'} if changed else {'CANCELLED'}


class DQSKIN_OT_remove_from_stack(Operator):
    """Take DQ Skin out of the mesh's modifier stack (every mesh of an active armature): the stack is
    restored exactly, and every helper, node group and attribute DQ Skin added is removed"""

    bl_idname = "dqskin.remove_from_stack"
    bl_label = "Remove from Stack"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context, ('OBJECT', 'POSE'))

    def execute(self, context):
        from ..blender import stack

        meshes = _targets(self, context)
        if not meshes:
            return {'CANCELLED'}

        def remove(mesh_object, _index):
            if not _guarded(mesh_object, lambda: stack.remove_from_stack(mesh_object, finish_delete=True)):
                return None
            settings = getattr(mesh_object, "dqskin", None)
            if settings is not None and settings.preview:
                settings.preview = False  # it was the Live Preview's stack
            return "modifier stack restored"

        done, failed = properties.for_each_target(self, meshes, remove, report_each=True)
        if not done and not failed:
            self.report({'INFO'}, "Nothing of DQ Skin is in the stack of " + ", ".join(o.name for o in meshes))
        return {'FINISHED'} if done else {'CANCELLED'}


classes = (
    DQSKIN_OT_apply_to_stack,
    DQSKIN_OT_remove_from_stack,
)


def register():
    from ..blender import stack_refresh

    stack_refresh.register()  # keeps the CoR deformer's copied weights current


def unregister():
    from ..blender import stack_refresh

    stack_refresh.unregister()
