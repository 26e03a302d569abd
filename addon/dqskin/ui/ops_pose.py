# SPDX-License-Identifier: GPL-3.0-or-later
"""Pose operators: Slerp Pose and Bake Screw Interpolation, and their Pose-menu entries.

- ``dqskin.slerp_pose``: poses the selected bones at factor t between the two keys around the
  current frame, along the screw between them (t is a slider in the redo panel).
- ``dqskin.bake_screw``: writes a new action with the screw interpolation of the keys baked
  over a frame range; the original action is never modified.

Both act on the keyed *channels* (location, rotation, scale) of each pose bone, in its local
space. Constraints are not baked: they keep acting on top of the interpolated channels, as they
did on the keys, and a bone with constraints gets a warning saying so. Their sidebar sub-panel
(``VIEW3D_PT_dqskin_pose``) is in ``panels.py``. The work is done by
:mod:`dqskin.blender.actions`; these operators check the context and report.
"""
import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty
from bpy.types import Operator

from .. import validate
from ..blender import transaction

_MODE_ITEMS = (
    ('LINEAR', "Linear", "Screw-linear (sclerp) between each pair of keys: constant speed, "
               "velocity jumps at the keys"),
    ('SMOOTH', "Smooth", "A smooth screw curve through the keys: no velocity jump at the keys"),
)


def _actions():
    # The bridge is imported when an operator runs, so that registering stays cheap.
    from ..blender import actions

    return actions


def _is_selected(pose_bone):
    """Selected and shown, as Blender's ``selected_pose_bones``: a bone hidden (H) or only in hidden bone
    collections is left alone, whatever its selection flag."""
    # Blender 5.0 moved bone selection (and hiding) to the pose bone; older versions keep them on the bone.
    props = pose_bone.bl_rna.properties
    selected = pose_bone.select if "select" in props else pose_bone.bone.select
    hidden = pose_bone.hide if "hide" in props else pose_bone.bone.hide
    if not selected or hidden:
        return False
    collections = getattr(pose_bone.bone, "collections", ())
    return not len(collections) or any(c.is_visible_effectively for c in collections)


def _pose_context_error(context, what):
    """An error message when there is no armature in Pose Mode with an action, else None."""
    obj = context.object
    if obj is None or obj.type != 'ARMATURE':
        name = obj.name if obj is not None else "No active object"
        return f"{name}: {what} needs an armature in Pose Mode; select an armature and switch to Pose Mode"
    if obj.mode != 'POSE':
        return f"{obj.name}: {what} works in Pose Mode; switch to Pose Mode (Ctrl Tab) and select bones"
    adt = obj.animation_data
    if adt is None or adt.action is None:
        strips = [(track.name, strip.name, strip.action.name) for track in (adt.nla_tracks if adt else ())
                  for strip in track.strips if strip.action is not None]
        if strips:
            # Keys only in NLA strips (after Push Down, or an imported rig): say where they are.
            track, strip, action = strips[0]
            more = f" (and {len(strips) - 1} more strip(s))" if len(strips) > 1 else ""
            return (f"{obj.name}: has no active action; its keys are in the NLA strip '{strip}' of track "
                    f"'{track}' (action '{action}'){more}. In the NLA editor select the strip and enter "
                    "tweak mode (Tab), or make its action the active one, then run again")
        return f"{obj.name}: has no action; key at least two poses of the bones first"
    return None


def _names(names, limit=4):
    return _actions().bone_list_text(names, limit)


def _has(names):
    return "has" if len(names) == 1 else "have"


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_slerp_pose(Operator):
    """Pose the selected bones at a factor between the two keys around the current frame, along the
    screw (rotation and translation together) that joins them instead of channel by channel.
    With Auto Keying on, the pose is keyed at the current frame"""

    bl_idname = "dqskin.slerp_pose"
    bl_label = "Slerp Pose"
    bl_options = {'REGISTER', 'UNDO'}

    factor: FloatProperty(
        name="Factor",
        description="Where to pose between the key before (0) and the key after (1) the current frame",
        default=0.5, min=0.0, max=1.0, subtype='FACTOR',
    )

    @classmethod
    def poll(cls, context):
        # Kept lenient so that a wrong context gets a report saying what to do, not a grey button.
        return context.scene is not None

    def execute(self, context):
        message = _pose_context_error(context, "Slerp Pose")
        if message:
            self.report({'ERROR'}, message)
            return {'CANCELLED'}
        obj = context.object
        names = [pb.name for pb in obj.pose.bones if _is_selected(pb)]
        if not names:
            self.report({'ERROR'}, f"{obj.name}: no bones selected; select the bones to pose")
            return {'CANCELLED'}
        # A script can pass factor=nan (Blender clamps 5 to 1, not NaN): refuse it by name, in the one layer.
        factor = validate.number(self.factor, f"{obj.name}: Slerp Pose Factor", 0.0, 1.0)
        actions = _actions()
        scene = context.scene
        try:
            # with Auto Keying on, key the pose as Blender's own pose tools do (breakdowner, push, relax)
            done = actions.slerp_pose(obj, names, scene.frame_current + scene.frame_subframe, factor,
                                      autokey=scene.tool_settings.use_keyframe_insert_auto)
        except actions.ActionError as ex:
            self.report({'ERROR'}, str(ex))
            return {'CANCELLED'}
        for warning in done.warnings:
            self.report({'WARNING'}, warning)
        between = "; ".join(f"{a:g}-{b:g}" for a, b in done.pairs)
        self.report({'INFO'}, f"{obj.name}: posed {len(done.posed)} bone(s) at {self.factor:.2f} "
                              f"between keys {between}")
        return {'FINISHED'}


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_bake_screw(Operator):
    """Bake the screw interpolation of the keyed poses into a new action (the original action is
    kept as it is), keying each bone's location, scale and rotation in its own rotation mode"""

    bl_idname = "dqskin.bake_screw"
    bl_label = "Bake Screw Interpolation"
    bl_options = {'REGISTER', 'UNDO'}

    bones: EnumProperty(
        name="Bones",
        description="Which bones to bake",
        items=(
            ('SELECTED', "Selected", "The selected bones; the others keep their F-curves"),
            ('ALL', "All", "Every bone with keyed location, rotation or scale"),
        ),
        default='SELECTED',
    )
    use_action_range: BoolProperty(
        name="Action Range",
        description="Bake over the frame range of the action (off: use Start and End)",
        default=True,
    )
    frame_start: IntProperty(name="Start", description="First frame to bake (from the UI: the scene's start)",
                             default=1)
    frame_end: IntProperty(name="End", description="Last frame to bake, always keyed (from the UI: the scene's end)",
                           default=250)
    frame_step: IntProperty(name="Step", description="Key every this many frames", default=1, min=1, max=1000)
    mode: EnumProperty(name="Interpolation", description="The screw interpolation between keys",
                       items=_MODE_ITEMS, default='LINEAR')
    assign: BoolProperty(
        name="Use Baked Action",
        description="Make the baked action the armature's active action (the original stays in the file)",
        default=True,
    )

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "bones", expand=True)
        layout.prop(self, "mode")
        layout.prop(self, "use_action_range")
        col = layout.column(align=True)
        col.enabled = not self.use_action_range
        col.prop(self, "frame_start")
        col.prop(self, "frame_end")
        layout.prop(self, "frame_step")
        layout.prop(self, "assign")

    def _scene_range(self, context):
        # Start and End (used with Action Range off) begin at the scene's range, not at 1-250,
        # unless the caller gave them.
        scene = context.scene
        if not self.properties.is_property_set("frame_start"):
            self.frame_start = scene.frame_start
        if not self.properties.is_property_set("frame_end"):
            self.frame_end = scene.frame_end

    def invoke(self, context, event):
        self._scene_range(context)
        return self.execute(context)

    def execute(self, context):
        self._scene_range(context)  # also for scripts (and Blender runs execute, not invoke, headless)
        message = _pose_context_error(context, "Bake Screw Interpolation")
        if message:
            self.report({'ERROR'}, message)
            return {'CANCELLED'}
        obj = context.object
        action = obj.animation_data.action
        actions = _actions()
        if self.bones == 'SELECTED':
            names = [pb.name for pb in obj.pose.bones if _is_selected(pb)]
            if not names:
                self.report({'ERROR'}, f"{obj.name}: no bones selected; select bones or bake All")
                return {'CANCELLED'}
        else:
            names = [pb.name for pb in obj.pose.bones]
        selection = actions.sort_bones(obj, action, names)
        keys, unkeyed, single, constrained = (selection.keys, selection.unkeyed, selection.single,
                                              selection.constrained)
        if not keys:
            self.report({'ERROR'}, f"{obj.name}: action '{action.name}' has no keyed location, rotation or scale "
                                   f"for {'the selected bones' if self.bones == 'SELECTED' else 'any bone'}; "
                                   "key at least two poses first")
            return {'CANCELLED'}
        if single:
            self.report({'ERROR'}, f"{obj.name}: {_names(single)} {_has(single)} only one key; key a second pose "
                                   "(or leave those bones out)")
            return {'CANCELLED'}
        if self.use_action_range:
            start, end = action.frame_range
            start, end = int(round(start)), int(round(end))
        else:
            # Blender's frame range, as every frame a user types (dqskin.validate): frame_end=1e8 baked
            # 1e8 frames until memory ran out, a negative Start keyed frames no scene can show.
            start = validate.check("frame", self.frame_start, f"{obj.name}: Bake Screw Start frame")
            end = validate.check("frame", self.frame_end, f"{obj.name}: Bake Screw End frame")
        try:
            frames = actions.bake_frames(start, end, self.frame_step)
        except actions.ActionError as ex:
            self.report({'ERROR'}, f"{obj.name}: {ex}")
            return {'CANCELLED'}
        # In NLA tweak mode the active action is the strip's (read-only): bake, and say why it is not made active.
        tweaking = self.assign and actions.in_tweak_mode(obj)
        had_fake_user = action.use_fake_user
        try:
            baked = actions.bake_action(obj, action, frames, mode=self.mode.lower(), bone_keys=keys,
                                        assign=self.assign and not tweaking)
        except ValueError as ex:  # ActionError names the armature; the core's ValueErrors say what is wrong
            self.report({'ERROR'}, str(ex) if isinstance(ex, actions.ActionError) else f"{obj.name}: {ex}")
            return {'CANCELLED'}
        if unkeyed and self.bones == 'SELECTED':
            self.report({'WARNING'}, f"{obj.name}: {_names(unkeyed)} not baked: no keyed location, rotation "
                                     "or scale")
        if constrained:
            self.report({'WARNING'}, f"{obj.name}: {_names(constrained)} {_has(constrained)} constraints; "
                                     "the bake holds the interpolated channels only, constraints still act "
                                     "on top of them")
        if tweaking:
            self.report({'WARNING'}, f"{obj.name}: action '{baked.name}' not made active: the NLA is in tweak "
                                     "mode, where the active action is the strip's; exit tweak mode and pick it "
                                     "in the Action editor")
        kept = (f"; the original '{action.name}', now used by nothing, got a fake user so that saving keeps it"
                if action.use_fake_user and not had_fake_user else "")
        self.report({'INFO'}, f"{obj.name}: baked {len(keys)} bone(s) over frames {start}-{end} into "
                              f"action '{baked.name}'{kept}")
        return {'FINISHED'}


def _draw_pose_menu(self, context):
    layout = self.layout
    layout.separator()
    layout.operator(DQSKIN_OT_slerp_pose.bl_idname, icon='IPO_EASE_IN_OUT')
    layout.operator(DQSKIN_OT_bake_screw.bl_idname, icon='ACTION')


classes = (
    DQSKIN_OT_slerp_pose,
    DQSKIN_OT_bake_screw,
)


def register():
    bpy.types.VIEW3D_MT_pose.append(_draw_pose_menu)


def unregister():
    # Safe after a partial register: removing a draw function that is not there is a no-op.
    bpy.types.VIEW3D_MT_pose.remove(_draw_pose_menu)
