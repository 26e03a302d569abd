# SPDX-License-Identifier: GPL-3.0-or-later
"""Bake dqskin's skinning over a frame range, so any engine and machine plays it without dqskin.

Two targets:

- ``'PC2'``: a ``.pc2`` point cache (:mod:`dqskin.core.pc2`) that Blender's own Mesh Cache
  modifier reads back. Optionally a copy of the mesh is added, its Armature modifier replaced
  by a Mesh Cache modifier on that file.
- ``'SHAPE_KEYS'``: a copy of the mesh with one shape key a frame, each keyed to 1 on its
  frame and 0 on the neighbouring frames.

A :class:`Baker` does one frame per :meth:`Baker.step`, so the modal operator can show
progress and cancel between frames; :meth:`Baker.cancel` removes everything it made (the
partial file and the folders made for it, the copy) and puts the scene's frame back; a
cache already at the path is only replaced when a bake finishes. :func:`bake` runs it to the end.
"""
import os

import bpy

from .. import validate
from ..core import pc2
from . import transaction
from .modifier import move_modifier

TARGETS = ("PC2", "SHAPE_KEYS")


def _error(message):
    from ..errors import SkinningError

    return SkinningError(message)


def _unsaved_error(mesh_object):
    # Not Blender's temporary folder: Blender deletes it on quit, and the Mesh Cache
    # modifier would keep pointing there.
    return _error(f"{mesh_object.name}: save the .blend first, or give a File Path")


def default_cache_path(mesh_object, folder):
    """``<folder>/<blend file stem>_<object name>.pc2`` (absolute); folder may start with //.

    An unsaved file has no folder for ``//``: SkinningError (save the file or give a path).
    """
    stem = bpy.path.display_name_from_filepath(bpy.data.filepath) or "untitled"
    name = bpy.path.clean_name(f"{stem}_{mesh_object.name}") + ".pc2"
    folder = folder or "//"
    if folder.startswith("//") and not bpy.data.filepath:
        raise _unsaved_error(mesh_object)
    return os.path.join(bpy.path.abspath(folder), name)


def _local(copy):
    """``copy`` as a plain local ID. The copy of a library override is an override of the same linked
    ID, and a reload gives an override back what its library has: the baked copy of an overridden mesh
    got its Armature modifier again after a save and reopen, and deformed the cached positions twice."""
    if copy.override_library is not None:
        copy = copy.make_local(clear_liboverride=True)
    return copy


def _copy_object(mesh_object, suffix):
    """A linked-in-place copy of ``mesh_object`` with its own mesh, no Armature modifier and
    no shape keys.

    The baked positions already include the mesh's own shape keys (the skinning starts from
    their mix), so the copy must not have them again. Returns (copy, index the first
    Armature modifier had).
    """
    copy = _local(mesh_object.copy())
    copy.data = _local(mesh_object.data.copy())
    copy.name = f"{mesh_object.name} {suffix}"
    copy.data.name = copy.name
    copied_key = copy.data.shape_keys
    if copied_key is not None:
        copy.shape_key_clear()  # the copy's own Key; the original's keys are untouched
        # ID.copy() gives the copied Key two users (Blender 3.4 to 5.0), so clearing leaves it
        # in bpy.data with a 'from' pointer that dangles once the copy goes (saving then
        # reports an error): remove it outright.
        try:
            if any(k == copied_key for k in bpy.data.shape_keys):
                bpy.data.batch_remove([copied_key])
        except ReferenceError:
            pass  # already freed
    copy.show_only_shape_key = False  # a pinned key on the original would hide the baked mix
    if getattr(copy, "dqskin", None) is not None:
        # The copy carries the original's live-preview state. Clear that state before
        # ``preview``: its update callback would otherwise run ``live.disable`` on the copy
        # with the original's saved state and preview object.
        copy.dqskin.saved_state = ""
        copy.dqskin.preview_object = None
        copy.dqskin.preview = False
        copy.dqskin.comparison.active = False
    for key in ("dqskin_source", "dqskin_hidden_by_bake"):
        if key in copy:
            del copy[key]
    # The cache replaces every deformer of the skinning: the Armature modifiers, and what dqskin put
    # into the stack (the blend's second Armature modifier, the CoR deformer, named in its record),
    # which would otherwise deform the baked positions a second time.
    from . import stack

    record = stack.stack_state(copy) or {}
    added = set(record.get("added", ())) | {stack.COR_MODIFIER}
    if stack.PROPERTY in copy:
        del copy[stack.PROPERTY]
    index = None
    for i, m in enumerate(list(copy.modifiers)):
        if m.type == 'ARMATURE' or (m.type == 'NODES' and m.name in added):
            if index is None:
                index = i
            copy.modifiers.remove(m)
    from . import owned

    owned.link(copy)  # dqskin's own collection: the source's may be linked or overridden
    copy.hide_viewport = False
    # An original hidden from renders by an earlier bake renders as its copy: the copy shows.
    copy.hide_render = mesh_object.hide_render and not mesh_object.get("dqskin_hidden_by_bake")
    return copy, index or 0


# Keyframe.interpolation 'LINEAR' as foreach_set wants it (the enum's integer value).
_LINEAR = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value


def _new_key_fcurves(key, name):
    """Give shape-key datablock ``key`` a new action; returns the F-curve collection to fill.

    Blender 4.4+: slotted actions, F-curves in the channelbag of a 'KEY' slot. Older: the
    action's own ``fcurves``.
    """
    action = bpy.data.actions.new(name)
    animation_data = key.animation_data or key.animation_data_create()
    if getattr(action, "slots", None) is None or getattr(action, "layers", None) is None:
        animation_data.action = action
        return action.fcurves
    slot = action.slots.new(id_type='KEY', name=key.name)
    animation_data.action = action
    animation_data.action_slot = slot
    strip = action.layers.new("Layer").strips.new(type='KEYFRAME')
    return strip.channelbag(slot, ensure=True).fcurves


def _missing_folders(folder):
    """The folders ``os.makedirs(folder)`` would create, deepest first."""
    missing = []
    folder = os.path.abspath(folder)
    while folder and not os.path.isdir(folder):
        missing.append(folder)
        parent = os.path.dirname(folder)
        if parent == folder:
            break
        folder = parent
    return missing


#: Custom properties of a baked copy: its source mesh, its target, its version; HIDES: it hides
#: the source from renders; HIDDEN_BY_BAKE on the source: hidden by a bake, shown again with
#: :func:`restore_originals` when its last hiding copy is gone.
SOURCE = "dqskin_bake_source"
TARGET = "dqskin_bake_target"
VERSION = "dqskin_bake_version"
HIDES = "dqskin_bake_hides_original"
HIDDEN_BY_BAKE = "dqskin_hidden_by_bake"


def baked_copies(mesh_object, target=None):
    """The baked copies of ``mesh_object`` (of ``target`` when given), oldest version first."""
    found = [o for o in bpy.data.objects
             if o.get(SOURCE) == mesh_object and (target is None or o.get(TARGET) == target)]
    return sorted(found, key=lambda o: (_version_of(o), o.name))


def _version_of(copy):
    value = copy.get(VERSION, 1)
    return value if isinstance(value, int) else 1


def _versioned_path(path, version):
    stem, ext = os.path.splitext(path)
    candidate = f"{stem}_v{version}{ext}"
    while os.path.exists(candidate):
        version += 1
        candidate = f"{stem}_v{version}{ext}"
    return candidate


def _remove_copy(copy):
    mesh = copy.data
    key = getattr(mesh, "shape_keys", None)
    action = key.animation_data.action if key is not None and key.animation_data else None
    bpy.data.objects.remove(copy)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)
    if action is not None and action.users == 0:
        bpy.data.actions.remove(action)


def restore_originals():
    """Show again in renders every original a bake hid whose hiding copies are all gone.

    Returns the names shown again. Run by a ``depsgraph_update_post`` handler (``ops_bake``)
    when objects were removed.
    """
    shown = []
    hidden = [o for o in bpy.data.objects if o.get(HIDDEN_BY_BAKE)]
    if not hidden:
        return shown
    sources = [o.get(SOURCE) for o in bpy.data.objects if o.get(HIDES)]
    for obj in hidden:
        if any(src == obj for src in sources):
            continue
        obj.hide_render = False
        del obj[HIDDEN_BY_BAKE]
        shown.append(obj.name)
    return shown


class Baker:
    """Bake ``mesh_object`` over frames ``frame_start``..``frame_end`` (inclusive).

    target : ``'PC2'`` or ``'SHAPE_KEYS'``
    filepath : the .pc2 file (PC2 only; absolute, or relative to the .blend with //, which
        needs a saved .blend)
    add_copy : PC2 only: also add a copy of the mesh that plays the cache (Mesh Cache modifier)
    method : ``"dqs"`` (default: the object's ``dqskin.method``), ``"lbs"``, ``"blend"`` or ``"cor"``
    new_version : False (default): re-bake in place: the mesh's earlier baked copy of this target
        (found by its ``dqskin_bake_source`` property) is replaced by the new one, which takes its
        name, and the cache file at the path is replaced. True: keep the earlier copies and files;
        the new copy is "... v2" (v3, ...) and an existing cache file gets a ``_v2`` sibling.
    hide_original : hide the original mesh from renders while a baked copy of it exists (the
        copy renders instead; :func:`restore_originals` shows it again once its copies are gone)

    Raises SkinningError (a ValueError) for a bad frame range, path or mesh, before anything
    is written. After the last :meth:`step`, :meth:`finish` returns the copy (or None).
    """

    def __init__(self, scene, mesh_object, frame_start, frame_end, target="PC2", filepath="",
                 add_copy=True, method=None, new_version=False, hide_original=False):
        from .skinning import Skinner, method_from_settings

        if target not in TARGETS:
            raise ValueError(f"bake target must be one of {TARGETS}, not {target!r}")
        name = mesh_object.name
        if mesh_object.type != 'MESH':
            raise _error(f"{name}: not a mesh object; select the skinned mesh")
        frame_start = validate.check("frame", frame_start, f"{name}: bake Start frame")
        frame_end = validate.check("frame", frame_end, f"{name}: bake End frame")
        if frame_end < frame_start:
            raise _error(
                f"{name}: bad frame range {frame_start}-{frame_end}: the end frame is before "
                "the start frame; set End to at least Start"
            )
        if len(mesh_object.data.vertices) == 0:
            raise _error(f"{name}: the mesh has no vertices to bake")
        if target == "PC2":
            if not filepath:
                raise _error(f"{name}: no file path for the point cache; give one")
            if filepath.startswith("//") and not bpy.data.filepath:
                raise _unsaved_error(mesh_object)
            filepath = bpy.path.abspath(filepath)
            if not filepath.lower().endswith(".pc2"):
                # A folder named without its slash is that folder (it wrote "<folder>.pc2" beside it)
                validate.output_file(filepath, f"{name}: point cache")
                filepath += ".pc2"  # the Mesh Cache modifier's format
            # A folder of that name, a parent that is a file, a folder that cannot be written:
            # refused now, before a frame is skinned (the missing folders are made below).
            validate.output_file(filepath, f"{name}: point cache", ".pc2")
        self.scene = scene
        self.mesh_name = mesh_object.name_full
        self.mesh_name_short = mesh_object.name
        # bpy.data.objects[name_full] finds no linked object ("name [lib.blend]"): (name, library path) does.
        self._key = (mesh_object.name, mesh_object.library.filepath if mesh_object.library else None)
        self.frame_start, self.frame_end = int(frame_start), int(frame_end)
        self.target = target
        self.add_copy = add_copy
        self.new_version = bool(new_version)
        self.hide_original = bool(hide_original)
        self._version = 1
        if self.new_version:
            self._version = 1 + max((_version_of(c) for c in baked_copies(mesh_object, target)), default=0)
            if target == "PC2" and os.path.exists(filepath):
                filepath = _versioned_path(filepath, max(self._version, 2))
        self._file_existed = target == "PC2" and os.path.exists(filepath)
        chosen, blend_group = method_from_settings(mesh_object)
        self.method = method or chosen
        self.skinner = Skinner(mesh_object, self.method, blend_group=blend_group)
        self.frame = self.frame_start
        self._saved_frame = (scene.frame_current, scene.frame_subframe)
        self.copy = None
        self.writer = None
        self._new_folders = []  # folders made for the cache, deepest first (removed on cancel)
        self._key_frames = []  # (shape key name, frame) of the keys baked so far
        self.filepath = ""
        self._modifier_index = 0

        # Skin the first frame now: bad data fails here, before any file or object exists.
        scene.frame_set(self.frame_start)
        try:
            self._first = self._checked(self.skinner.evaluate(bpy.context.evaluated_depsgraph_get()))
        except BaseException:
            self._restore_frame()
            raise
        # An error anywhere later in the open transaction (an operator's, a script's) removes
        # the partial file, the folders made for it and the copy, and restores the frame.
        transaction.on_rollback(self.cancel)

        if target == "PC2":
            self.filepath = filepath
            folder = os.path.dirname(self.filepath)
            try:
                self._new_folders = _missing_folders(folder)
                os.makedirs(folder, exist_ok=True)
                self.writer = pc2.Writer(self.filepath, len(self._first), start=self.frame_start)
            except OSError as exc:
                self._restore_frame()
                raise _error(f"{name}: cannot write the point cache '{self.filepath}': {exc.strerror}; "
                             "choose another folder") from exc
        else:
            self.copy, _ = _copy_object(mesh_object, self._suffix("shape keys"))
            self.copy.shape_key_add(name="Basis", from_mix=False)
            # Out of the depsgraph until finish(): each frame change would re-evaluate the
            # copy over all the keys baked so far (quadratic in the frame count).
            self.copy.hide_viewport = True

    @property
    def total(self):
        return self.frame_end - self.frame_start + 1

    @property
    def done(self):
        return self.frame - self.frame_start

    def step(self):
        """Bake the next frame. Returns True while frames remain."""
        if self.frame > self.frame_end:
            return False
        if self._first is not None:
            positions, self._first = self._first, None
        else:
            self.scene.frame_set(self.frame)
            positions = self._checked(self.skinner.evaluate(bpy.context.evaluated_depsgraph_get()))
        if self.writer is not None:
            try:
                self.writer.add(positions)
            except OSError as exc:  # a full disk: name the cache, not its .partial
                raise OSError(exc.errno, exc.strerror, self.filepath) from exc
        else:
            self._add_shape_key(self.frame, positions)
        self.frame += 1
        return self.frame <= self.frame_end

    def _checked(self, positions):
        """``positions`` when finite; else SkinningError naming the mesh, the frame and the first
        bad vertex (finite inputs can still overflow: the result itself is checked)."""
        try:
            return validate.finite_array(positions, f"{self.mesh_name_short}, frame {self.frame}")
        except ValueError as exc:
            raise _error(str(exc)) from None

    def _add_shape_key(self, frame, positions):
        key_block = self.copy.shape_key_add(name=f"frame {frame:04d}", from_mix=False)
        key_block.data.foreach_set("co", positions.ravel())
        self._key_frames.append((key_block.name, frame))

    def _key_shape_keys(self):
        """Key each baked shape key 0 -> 1 -> 0 around its frame, linear (exact on frames, a
        linear blend in between): one F-curve each, its points set in one go.

        Done once at the end, not per frame: while the copy has an action, every frame change
        evaluates all its F-curves and keys, so keying as it went made each baked frame
        slower than the one before (quadratic in the frame count).
        """
        key = self.copy.data.shape_keys
        fcurves = _new_key_fcurves(key, f"{self.copy.name} Action")
        interpolation = (_LINEAR,) * 3
        for name, frame in self._key_frames:
            fcurve = fcurves.new(key.key_blocks[name].path_from_id("value"), index=0)
            points = fcurve.keyframe_points
            points.add(3)
            points.foreach_set("co", (frame - 1.0, 0.0, float(frame), 1.0, frame + 1.0, 0.0))
            points.foreach_set("interpolation", interpolation)
            fcurve.update()

    def mesh_object(self):
        """The mesh object being baked (local or linked), or None when it was deleted."""
        return bpy.data.objects.get(self._key)

    def finish(self):
        """Close the file, add the playing copy; returns the copy (or None)."""
        while self.step():
            pass
        self._restore_frame()
        mesh_object = self.mesh_object()
        if self.writer is not None:
            self.writer.close()
            self.writer = None
            if self.add_copy:
                self.copy, index = _copy_object(mesh_object, self._suffix("cache"))
                modifier = self.copy.modifiers.new("DQ Skin Cache", 'MESH_CACHE')
                move_modifier(self.copy, modifier, index)  # before it has a file to read
                modifier.cache_format = 'PC2'
                modifier.filepath = bpy.path.relpath(self.filepath) if bpy.data.filepath else self.filepath
                modifier.frame_start = self.frame_start
                modifier.frame_scale = 1.0
                modifier.play_mode = 'SCENE'
                modifier.time_mode = 'FRAME'
                modifier.deform_mode = 'OVERWRITE'
                modifier.interpolation = 'LINEAR'
                modifier.forward_axis = 'POS_Y'
                modifier.up_axis = 'POS_Z'
        elif self.copy is not None:
            self.copy.data.shape_keys.use_relative = True
            self._key_shape_keys()
            self.copy.hide_viewport = False
        copy, self.copy = self.copy, None
        if copy is not None:
            self._settle(mesh_object, copy)
        self._finished = True
        return copy

    def _suffix(self, what):
        version = f" v{self._version}" if self._version > 1 else ""
        return f"{self.method.upper()} {what}{version}"

    def _settle(self, mesh_object, copy):
        """Tag the new copy; re-bake in place: it replaces the earlier copy (and takes its name)."""
        earlier = [] if self.new_version else baked_copies(mesh_object, self.target)
        name = copy.name
        wanted = earlier[0].name if earlier else name
        for old in earlier:
            _remove_copy(old)
        if copy.name != wanted:
            copy.name = wanted
            if copy.data is not None and copy.data.users == 1:
                copy.data.name = wanted
        copy[SOURCE] = mesh_object
        copy[TARGET] = self.target
        copy[VERSION] = self._version
        if self.hide_original:
            copy[HIDES] = True
            copy.hide_render = False
            if not mesh_object.hide_render and mesh_object.library is None:
                mesh_object.hide_render = True
                mesh_object[HIDDEN_BY_BAKE] = True

    def cancel(self):
        """Stop: delete the partial file and the copy, restore the scene's frame.

        Also after :meth:`finish` (an enclosing transaction rolled back): a cache file that this
        bake created is deleted (one it replaced stays, with the new frames).
        """
        if getattr(self, "_finished", False) and self.filepath and not self._file_existed:
            try:
                os.remove(self.filepath)
            except OSError:
                pass
        if self.writer is not None:
            self.writer.discard()
            self.writer = None
        for folder in self._new_folders:  # the ones this bake made, if still empty
            try:
                os.rmdir(folder)
            except OSError:
                break
        self._new_folders = []
        if self.copy is not None:
            mesh = self.copy.data
            key = mesh.shape_keys
            action = key.animation_data.action if key and key.animation_data else None
            bpy.data.objects.remove(self.copy)
            if mesh.users == 0:
                bpy.data.meshes.remove(mesh)
            if action is not None and action.users == 0:
                bpy.data.actions.remove(action)
            self.copy = None
        self._restore_frame()

    def _restore_frame(self):
        frame, subframe = self._saved_frame
        if (self.scene.frame_current, self.scene.frame_subframe) != (frame, subframe):
            self.scene.frame_set(frame, subframe=subframe)


def bake(scene, mesh_object, frame_start, frame_end, target="PC2", filepath="", add_copy=True,
         method=None, new_version=False, hide_original=False, between=None):
    """Run a :class:`Baker` to the end; returns (copy or None, filepath or "").

    A transaction (:mod:`dqskin.blender.transaction`): on any error nothing of the bake is left
    (no partial file, no copy) and the scene's frame, selection and modifiers are as before.
    ``between``: called after each frame but the last, e.g. to raise a cancellation; whatever it
    raises, a ``KeyboardInterrupt`` or another BaseException too, leaves nothing of the bake.
    """
    with transaction.Transaction(scene):  # its rollback cancels the Baker
        baker = Baker(scene, mesh_object, frame_start, frame_end, target, filepath, add_copy, method,
                      new_version=new_version, hide_original=hide_original)
        while between is not None and baker.step():
            between()
        copy = baker.finish()
    return copy, baker.filepath
