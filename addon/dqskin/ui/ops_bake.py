# SPDX-License-Identifier: GPL-3.0-or-later
"""Operator: bake the skinned mesh over a frame range to a .pc2 point cache or to shape keys.

The frame range is the Bake panel's: the scene's range, or with *Use Scene Range* off the
bake's own Start and End (``Scene.dqskin_bake``, defined in ``properties.py``, saved with the
file). Choosing a bake range
never changes the scene's (the timeline's) range.

From the UI it runs modally: a timer bakes a few frames per tick (about 50 ms of work), the
window's progress bar follows, and Esc (or right-click) cancels, leaving nothing behind.
From a script, or headless, ``execute`` bakes everything at once. The work is done by
``dqskin.blender.bake.Baker``; this operator checks the input and reports.
"""
import os
import time

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy.types import Operator

from ..blender import transaction
from . import properties
from .preferences import get_preferences
from .properties import bake_range

_TICK_SECONDS = 0.05  # work per timer tick, so the UI stays responsive

# Blender 4.5+ warns about a "//" path in a property that does not declare it supports one.
_PATH_OPTIONS = {'SKIP_SAVE'}
if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties:
    _PATH_OPTIONS.add('PATH_SUPPORTS_BLEND_RELATIVE')


@transaction.operator  # rolls back and reports one line on any failure
class DQSKIN_OT_bake(Operator):
    """Bake this mesh skinned by dqskin (dual quaternion by default) over a frame range to a
    .pc2 point cache or to shape keys, so that it plays in any engine without the add-on"""

    bl_idname = "dqskin.bake"
    bl_label = "Bake DQ Skinning"
    bl_options = {'REGISTER', 'UNDO'}

    target: EnumProperty(
        name="Target",
        description="Where the baked vertex positions go",
        items=(
            ('PC2', "Point Cache", "A .pc2 file, played by Blender's Mesh Cache modifier"),
            ('SHAPE_KEYS', "Shape Keys", "A copy of the mesh with one keyed shape key a frame"),
        ),
        default='PC2',
    )
    # SKIP_SAVE: Blender must not remember these between clicks, or the -1 / empty
    # placeholders (the current range, the preferences' cache folder) would work only once.
    frame_start: IntProperty(name="Start",
                             description="First frame to bake (-1: the Bake panel's, by default the scene's)",
                             default=-1, options={'SKIP_SAVE'})
    frame_end: IntProperty(name="End",
                           description="Last frame to bake (-1: the Bake panel's, by default the scene's)",
                           default=-1, options={'SKIP_SAVE'})
    filepath: StringProperty(
        name="File Path",
        description=(
            "The .pc2 file to write (empty: the cache folder of the add-on preferences; "
            "a path starting with // needs a saved .blend)"
        ),
        subtype='FILE_PATH',
        default="",
        options=_PATH_OPTIONS,
    )
    add_copy: BoolProperty(
        name="Add Cached Copy",
        description="Also add a copy of the mesh whose Mesh Cache modifier plays the .pc2 file",
        default=True,
    )
    new_version: BoolProperty(
        name="New Version",
        description=("Keep the earlier baked copy and cache file and add a new version beside them "
                     "(off: a second bake of the same mesh replaces its copy and cache file in place)"),
        default=False,
    )
    hide_original: BoolProperty(
        name="Hide Original in Renders",
        description="Hide the original mesh from renders while a baked copy of it exists (the copy renders)",
        default=False,
    )

    @classmethod
    def poll(cls, context):
        return properties.poll_mode(cls, context)

    # -- shared set-up -------------------------------------------------------------------------
    def _make_bakers(self, context):
        """One Baker per target mesh (``properties.target_meshes``: the selected meshes and those a
        selected armature deforms); [] after reporting. Any error refuses them all: the operator's
        transaction removes what the ones made before had made."""
        from ..blender.bake import Baker, default_cache_path

        meshes = properties.require_meshes(self, context)
        if not meshes:
            return []
        scene = context.scene
        default_start, default_end = bake_range(scene)
        # -1 is the placeholder for the panel's range; any other negative frame is refused (by
        # the Baker's frame check, naming the allowed range), never silently replaced.
        start = default_start if self.frame_start == -1 else self.frame_start
        end = default_end if self.frame_end == -1 else self.frame_end
        bakers = []
        try:
            for mesh_object in meshes:
                filepath = self.filepath
                if self.target == 'PC2' and not filepath:
                    # An unsaved file with the default "//" folder is refused (SkinningError).
                    filepath = default_cache_path(mesh_object, get_preferences(context).cache_folder)
                elif self.target == 'PC2' and len(meshes) > 1:
                    # One file per mesh: <stem>_<mesh>.pc2 beside the given path.
                    stem, ext = os.path.splitext(bpy.path.abspath(filepath))
                    filepath = f"{stem}_{bpy.path.clean_name(mesh_object.name)}{ext or '.pc2'}"
                bakers.append(Baker(scene, mesh_object, start, end, target=self.target, filepath=filepath,
                                    add_copy=self.add_copy, new_version=self.new_version,
                                    hide_original=self.hide_original))
        except BaseException:
            for baker in bakers:
                baker.cancel()
            raise
        return bakers

    def _finished(self, context, baker):
        mesh_name = baker.mesh_name_short
        copy = baker.finish()
        where = baker.filepath if self.target == 'PC2' else "shape keys"
        made = f", played by '{copy.name}'" if copy is not None else ""
        self.report({'INFO'}, f"{mesh_name}: baked {baker.method.upper()} frames "
                              f"{baker.frame_start}-{baker.frame_end} "
                              f"to {where}{made}")

    # -- scripts and headless ---------------------------------------------------------------
    def execute(self, context):
        bakers = self._make_bakers(context)
        if not bakers:
            return {'CANCELLED'}
        wm = context.window_manager
        wm.progress_begin(0, sum(b.total for b in bakers))
        try:
            done = 0
            for baker in bakers:
                while baker.step():
                    wm.progress_update(done + baker.done)
                done += baker.total
                self._finished(context, baker)
            return {'FINISHED'}
        except BaseException:  # any error (a full disk: OSError): nothing kept, then reported
            for baker in bakers:
                baker.cancel()
            raise
        finally:
            wm.progress_end()

    # -- interactive ---------------------------------------------------------------------------
    def invoke(self, context, event):
        # The redo panel shows the range baked, not the -1 placeholders.
        start, end = bake_range(context.scene)
        if self.frame_start == -1:
            self.frame_start = start
        if self.frame_end == -1:
            self.frame_end = end
        if context.window is None:
            return self.execute(context)
        bakers = self._make_bakers(context)
        if not bakers:
            return {'CANCELLED'}
        self._bakers = bakers
        self._baker = bakers[0]
        self._done = 0
        wm = context.window_manager
        wm.progress_begin(0, sum(b.total for b in bakers))
        self._timer = wm.event_timer_add(0.001, window=context.window)
        wm.modal_handler_add(self)
        context.workspace.status_text_set("Baking DQ Skinning: Esc to cancel")
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if event.type in {'ESC', 'RIGHTMOUSE'} and event.value == 'PRESS':
            self._cancel_all()
            self._end(context)
            names = ", ".join(b.mesh_name_short for b in self._bakers if b.mesh_object() is not None)
            self.report({'WARNING'}, f"{names}: bake cancelled, nothing was kept")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'}
        deadline = time.perf_counter() + _TICK_SECONDS
        try:
            more = True
            while more and time.perf_counter() < deadline:
                baker = self._baker
                more = baker.step()
                if not more:
                    self._done += baker.total
                    self._finished(context, baker)
                    index = self._bakers.index(baker) + 1
                    if index < len(self._bakers):
                        self._baker, more = self._bakers[index], True
        except BaseException:  # any error (a full disk: OSError): nothing kept, then reported
            self._cancel_all()
            self._end(context)
            raise
        context.window_manager.progress_update(self._done + (self._baker.done if more else 0))
        if more:
            return {'RUNNING_MODAL'}
        self._end(context)
        return {'FINISHED'}

    def _cancel_all(self):
        for baker in getattr(self, "_bakers", ()):
            baker.cancel()

    def cancel(self, context):
        # Blender ends the operator (window closed, file loaded): leave nothing half-made.
        self._cancel_all()
        self._end(context)

    def _end(self, context):
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)


classes = (
    DQSKIN_OT_bake,
)


@bpy.app.handlers.persistent
def _show_originals(scene, depsgraph=None):
    """Objects were removed: show again in renders an original whose hiding copies are gone."""
    global _object_count
    count = len(bpy.data.objects)
    if count < _object_count:
        from ..blender.bake import restore_originals

        restore_originals()
    _object_count = count


_object_count = 0


def register():
    handlers = bpy.app.handlers.depsgraph_update_post
    if _show_originals not in handlers:
        handlers.append(_show_originals)


def unregister():
    handlers = bpy.app.handlers.depsgraph_update_post
    while _show_originals in handlers:
        handlers.remove(_show_originals)
