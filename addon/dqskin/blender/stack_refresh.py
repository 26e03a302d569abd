# SPDX-License-Identifier: GPL-3.0-or-later
"""The CoR deformer's copied weights, and its bones' rest pose, kept current while dqskin is installed.

:func:`refresh_weights`, on ``depsgraph_update_post`` and ``frame_change_post``: after Blender reported a
geometry update of the Mesh (:mod:`dqskin.blender.freshness`, the policy the Skinner uses), the weights
are compared with the copy's signature; when they changed, the slot attributes are written again (the
tree is rebuilt in place when a vertex gained more influences than it has slots, never over a user's
attribute of a slot's name), and, outside Weight Paint mode, the centres are computed again for the new
weights. After an update of an Armature datablock (its rest pose edited), :func:`refresh_rest` fills the
deformer's bone table again from the new rest. ``load_post`` gives the CoR stacks of an earlier dqskin their
own centres (``stack.upgrade_centres``; so does the add-on's register, for the open file), brings every CoR
stack of an opened file up to its weights and its rig's rest pose (edited while the add-on was off), and
applies CoR again to an overridden mesh whose library changed its mesh (:func:`refresh_override`);
``blend_import_post`` (Blender 4.5 and later; in 4.2 the first update after an
append) takes the helpers an append put in the scene out of it. :func:`register` installs these handlers
(the add-on's register).
"""
from ..errors import SkinningError
from . import caches, cor_parts, freshness, gn_cor, stack

__all__ = ("refresh_weights", "refresh_rest", "refresh_override", "register", "unregister")

_WATCHES = {}  # mesh object session_uid -> freshness.Watch of its copied weights
_CLASHES = {}  # object key -> the attribute names refresh_weights last said were in the way
_busy = [False]  # re-entry guard: writing the attributes causes the next update
_OBJECT_COUNT = [-1]  # Blender 4.2 (no blend_import_post): the file's object count at the last update
caches.register(_WATCHES.clear)
caches.register(_CLASHES.clear)


def refresh_weights(mesh_object):
    """Bring the CoR deformer's copied weights (and, outside Weight Paint mode, the centres) of
    ``mesh_object`` up to its vertex groups. Returns "weights", "weights+centres", or None when nothing
    was written (no such stack, nothing changed, linked mesh data, Edit Mode, bones or groups changed:
    Apply again). Cheap when nothing changed: the weights are read only after a geometry update of the
    Mesh (``dqskin.blender.freshness``)."""
    record = stack.quiet_state(mesh_object)
    cor = (record or {}).get("cor") or {}
    if cor.get("engine") != "nodes" or cor.get("centers_object") or not cor.get("weights"):
        return None
    if cor.get("attribute") in cor_parts.LEGACY_OUTCOMES and stack.upgrade_centres([mesh_object]):
        record = stack.quiet_state(mesh_object)  # (an earlier dqskin's: the centres written below are its own)
        cor = record["cor"]
    mesh = mesh_object.data
    if mesh.library is not None or mesh.override_library is not None:
        return None
    try:
        mod = stack.armature_modifier(mesh_object, record)  # a renamed one followed (saved with the record below)
    except SkinningError:
        return None
    arm = mod.object
    import bpy

    group = bpy.data.node_groups.get(cor.get("group") or "")
    if arm is None or group is None:
        return None
    key = getattr(mesh_object, "session_uid", None) or mesh_object.as_pointer()
    watch = _WATCHES.setdefault(key, freshness.Watch())
    pending = cor.get("centres_pending", False)
    try:
        reason, _raw = stack.bind_check(mesh_object, arm, cor["weights"], watch)
    except ValueError:  # Edit Mode: the stored weights lag until it is left
        return None
    in_paint = getattr(mesh_object, "mode", "OBJECT") == "WEIGHT_PAINT"
    if reason is None and not (pending and not in_paint):
        return None
    if reason is not None and _raw is None:
        watch.forget()  # bones or bone groups changed: the tree's bones are not these; Apply again
        return None
    bones = [b for b in arm.data.bones if b.use_deform]
    try:
        indices, weights, signature = cor_parts.bind_slots(mesh_object, arm, bones)
    except SkinningError:
        return None
    done = None
    if reason is not None:
        k = indices.shape[1]
        if k != cor.get("slots"):
            helpers = [bpy.data.objects.get(name) for name in cor["helpers"]]
            collection = bpy.data.collections.get(cor.get("collection") or "")
            if collection is None or not all(h is not None and cor_parts.own_helper(h, arm) for h in helpers):
                return None  # a helper or the rig's collection deleted or replaced by hand: Apply again
            clash = stack.attribute_clash(mesh_object, record)  # never over a user's attribute (Apply's rule)
            if clash:
                if _CLASHES.get(key) != clash:  # (said once, not at every update)
                    _CLASHES[key] = clash
                    print(f"dqskin: {mesh_object.name}: the edited weights need {k} CoR slots, and its attributes "
                          f"{', '.join(clash)} have the names of DQ Skin's slot attributes; rename them, then "
                          "apply again (the deformer keeps the old copy of the weights until then)")
                return None
            _CLASHES.pop(key, None)  # (a clash that comes back is said again)
            table = cor_parts.bone_table(mesh_object, collection, cor.get("table"))  # (new for an older tree's file)
            cor["table"] = table.name
            gn_cor.refill_cor_slot_group(group, arm, cor_parts.rest_of(arm, bones), helpers, k, table=table,
                                         center_attribute=cor_parts.center_attribute(cor.get("attribute")))
            for name in cor.get("slot_attributes") or ():
                if mesh.attributes.get(name) is not None:
                    mesh.attributes.remove(mesh.attributes[name])
            cor["slots"] = k
        cor["slot_attributes"] = cor_parts.write_slots(mesh, indices, weights)
        cor["weights"] = list(signature)
        done = "weights"
    if in_paint:
        cor["centres_pending"] = True
    else:
        cor_parts.check_center_attribute(mesh, cor.get("attribute"))  # (before seconds of work, not after)
        centres = stack.checked_centers(mesh_object, _centres_with_progress(mesh_object, arm))
        cor_parts.write_centers(mesh, centres, cor.get("attribute"))  # (deleted by hand: it comes back)
        cor["signature"] = stack.centers_signature(mesh_object, arm)
        cor["centres_pending"] = False
        done = "weights+centres" if done else "centres"
    stack.save_record(mesh_object, record)
    mesh.update_tag()
    return done


def refresh_rest(mesh_object):
    """Fill the CoR deformer's bone table of ``mesh_object`` again from its rig's rest pose when that changed
    since Apply (a bone moved or rolled in Edit Mode, a B-Bone's rest values, the pose applied as rest): the
    tree kept the old rest and deformed 0.2 to 0.5 off until Apply again. The slot weights are split over
    B-Bone joints again (the split follows the B-Bone's rest shape); the centres depend on the mesh and
    its weights only, so they stay. Returns "rest", or None when nothing was written: no such stack, the
    rest unchanged, linked mesh data, or a change only Apply mends (bones, B-Bone segments, slot count or
    weights changed, a helper gone); the panel then keeps saying "Apply again"."""
    arm = stack.rest_pose_changed(mesh_object)
    if arm is None:
        return None
    record = stack.quiet_state(mesh_object)
    cor = record["cor"]
    mesh = mesh_object.data
    if cor.get("engine") != "nodes" or mesh.library is not None or mesh.override_library is not None:
        return None
    import bpy

    group = bpy.data.node_groups.get(cor.get("group") or "")
    collection = bpy.data.collections.get(cor.get("collection") or "")
    helpers = [bpy.data.objects.get(name) for name in cor.get("helpers") or ()]
    if group is None or collection is None or not all(h is not None and cor_parts.own_helper(h, arm) for h in helpers):
        return None
    names = cor["signature"]["bones"][1]
    bones = [arm.data.bones[name] for name in names]
    virtual = cor_parts.virtual_bones(arm, bones)
    # The same virtual bones as the tree's helpers, in order (B-Bone segments unchanged): else only Apply can
    # rebuild it (a refill that failed half-way would leave the tree empty).
    if [h[cor_parts.HELPER_TAG] for h in helpers] != [f"{name}/{joint}" for name, joint, _s, _m in virtual]:
        return None
    try:
        reason, _raw = stack.bind_check(mesh_object, arm, cor["weights"], freshness.Watch())
    except ValueError:  # (Edit Mode of the mesh)
        return None
    if reason is not None:
        return None  # (the weights' refresh, or Apply, comes first)
    # A B-Bone's weight is split between the joints around each vertex's rest position: a moved or curved
    # B-Bone splits it anew (the same slot count, or only Apply can rebuild the tree).
    indices, weights, _signature = cor_parts.bind_slots(mesh_object, arm, bones)
    if indices.shape[1] != cor.get("slots"):
        return None
    table = cor_parts.bone_table(mesh_object, collection, cor.get("table"))
    cor["table"] = table.name
    gn_cor.refill_cor_slot_group(group, arm, cor_parts.rest_rows(virtual), helpers, cor["slots"], table=table,
                                 center_attribute=cor_parts.center_attribute(cor.get("attribute")))
    cor["slot_attributes"] = cor_parts.write_slots(mesh, indices, weights)
    cor["signature"]["bones"] = stack.bones_rest(arm, names)
    stack.save_record(mesh_object, record)
    mesh.update_tag()
    return "rest"


def _centres_with_progress(mesh_object, arm):
    """:func:`stack.default_centers` from a handler (a weight edit, a file opening): the window's progress
    cursor while they are computed, in the interface, and a console line when it took a second or more
    (nothing else says why Blender paused)."""
    import time

    import bpy

    wm = bpy.context.window_manager
    shown = wm is not None and len(wm.windows) > 0
    start = time.perf_counter()
    if shown:
        wm.progress_begin(0.0, 1.0)
    try:
        centres = stack.default_centers(mesh_object, arm, progress=wm.progress_update if shown else None)
    finally:
        if shown:
            wm.progress_end()
    took = time.perf_counter() - start
    if took >= 1.0:
        print(f"dqskin: {mesh_object.name}: CoR centres recomputed for its edited weights in {took:.1f} s")
    return centres


def _on_frame(scene, depsgraph=None):
    """frame_change_post: :func:`_on_update` without the rest pose check (a frame change poses a rig; it
    does not edit its rest, and Armature data keyed or driven would run the check every frame)."""
    _on_update(scene, depsgraph, rest=False)


def _on_update(scene, depsgraph=None, rest=True):
    """depsgraph_update_post: refresh the copied weights of each updated Mesh's CoR stacks (freshness's
    handler, first in line, has counted the update already); with ``rest``, follow the rest pose of each
    Armature whose data had a geometry update (an Edit Mode exit, a B-Bone rest value; not the active
    bone nor a display setting)."""
    import bpy

    if not _busy[0] and not hasattr(bpy.app.handlers, "blend_import_post"):
        count = len(bpy.data.objects)  # 4.2: an append shows as new objects at the next update
        if count != _OBJECT_COUNT[0]:
            _OBJECT_COUNT[0] = count
            _on_import()
    if _busy[0] or depsgraph is None:
        return
    if rest and depsgraph.id_type_updated('ARMATURE'):  # a rest pose edited (a pose updates the object only)
        rigs = {u.id.original for u in depsgraph.updates
                if isinstance(u.id, bpy.types.Armature) and u.is_updated_geometry}
        if rigs:
            _follow_rest(rigs)
    if not depsgraph.id_type_updated('MESH'):
        return
    meshes = {u.id.original for u in depsgraph.updates if isinstance(u.id, bpy.types.Mesh) and u.is_updated_geometry}
    if not meshes:
        return
    _refresh_stacks(meshes)


def _follow_rest(rigs=None):
    """:func:`refresh_rest` of every object with a stack record whose Armature modifier's rig has its data in
    ``rigs`` (all, when None), from a handler (one console line on a failure)."""
    import bpy

    objects = []
    for obj in bpy.data.objects:
        if obj.type != "MESH" or stack.PROPERTY not in obj.keys():
            continue
        if any(m.type == "ARMATURE" and m.object is not None and (rigs is None or m.object.data in rigs)
               and m.object.mode != "EDIT" for m in obj.modifiers):  # (in Edit Mode its bones are not updated)
            objects.append(obj)
    _guarded(objects, refresh_rest, "could not follow its rig's new rest pose")


def _on_load(*_args):
    """load_post: bring every CoR stack of the opened file up to its weights, which may have been edited
    while the add-on was off (the tree would deform by the old copy until the first update), and the
    stacks of overridden meshes up to their library (:func:`refresh_override`); the helpers of a file
    from an earlier dqskin, which had them in a scene, are taken out of it (:func:`_on_import`)."""
    import bpy

    _upgrade()
    _refresh_stacks()
    _follow_rest()
    _on_import()
    _OBJECT_COUNT[0] = len(bpy.data.objects)  # (4.2's update handler need not do it again)
    _guarded([o for o in bpy.data.objects if o.type == "MESH" and o.override_library is not None], refresh_override,
             "its library changed since Apply to Stack, and Centers of Rotation could not be applied again; "
             "apply it again by hand")


def _upgrade():
    """:func:`stack.upgrade_centres` of the whole file, from a handler or the add-on's register: a failure
    is one line on the console, never a traceback (such a stack keeps reading the old attribute)."""
    _busy[0] = True
    try:
        stack.upgrade_centres()
    except Exception as error:  # (a handler must never raise: Blender would print a traceback)
        print(f"dqskin: the CoR stacks of an earlier DQ Skin could not be given their own centres ({error})")
    finally:
        _busy[0] = False


def refresh_override(mesh_object):
    """Apply CoR to the stack of the library-overridden ``mesh_object`` again when its library changed
    the mesh since (vertex count, groups, bones, weights or rest shape: the override takes them from the
    library at every load, while the deformer's copy of them, in a holder mesh of dqskin's, stays as
    it was: a changed vertex count tore the mesh apart, changed weights deformed by the old ones). CoR
    settings changed in the shot since are not a library change: the panel says the centres are stale.
    One console line says so. Returns the reason, or None when nothing changed (or no such stack)."""
    record = stack.quiet_state(mesh_object)
    cor = (record or {}).get("cor") or {}
    if mesh_object.override_library is None or not cor.get("centers_object") or not cor.get("weights"):
        return None
    try:
        mod = stack.armature_modifier(mesh_object, record)
    except SkinningError:
        return None
    if mod.object is None:
        return None
    try:
        reason, _raw = stack.bind_check(mesh_object, mod.object, cor["weights"], freshness.Watch(), "always")
    except ValueError:  # (Edit Mode: not at a load)
        return None
    if reason is None and stack.helpers_follow_another(record, mod.object):
        reason = "armature changed"
    if reason is None and stack.rest_changed(mesh_object, record):  # (not the CoR settings: the user's, in the shot)
        reason = "rest shape changed"
    if reason is None:
        return None
    stack.apply_to_stack(mesh_object, "cor", preview=bool(record.get("preview")))
    print(f"dqskin: {mesh_object.name}: its library changed since Apply to Stack ({reason}); "
          "Centers of Rotation applied again")
    return reason


def _refresh_stacks(meshes=None):
    """:func:`refresh_weights` of every object with a stack record (whose Mesh is in ``meshes``, when
    given), from a handler: re-entry guarded (writing the attributes causes the next update), and a
    failure is one line on the console, never a traceback (the panel then says what is out of date)."""
    import bpy

    objects = [o for o in bpy.data.objects  # (a list: a refresh may add a bone table)
               if o.type == "MESH" and stack.PROPERTY in o.keys() and (meshes is None or o.data in meshes)]
    _guarded(objects, refresh_weights, "could not refresh its CoR weights")


def _guarded(objects, refresh, failure):
    """``refresh(obj)`` of each of ``objects``, from a handler: re-entry guarded, and a failure is one line
    on the console (``dqskin: <object>: <failure> (<error>)``), never a traceback."""
    _busy[0] = True
    try:
        for obj in objects:
            try:
                refresh(obj)
            except Exception as exc:  # noqa: BLE001 (a handler must not raise into Blender)
                print(f"dqskin: {obj.name}: {failure} ({type(exc).__name__}: {exc})")
    finally:
        _busy[0] = False


def _on_import(*_args):
    """blend_import_post (Blender 4.5 and later; 4.2 has no such handler: there :func:`_on_update` calls
    this at the first update after the file's object count changed): an append of a character
    instantiates what it pulls in, dqskin's collection and objects too, into the scene; take them out
    again, as Apply would (a failure is one line on the console)."""
    import bpy

    try:
        stack.keep_out_of_scenes(*[c for c in bpy.data.collections if c.library is None and c.get(cor_parts.RIG_TAG)])
    except Exception as exc:  # noqa: BLE001 (a handler must not raise into Blender)
        print(f"dqskin: could not keep the CoR helpers out of the scene: {type(exc).__name__}: {exc}")


_HANDLERS = None


def _handlers():
    global _HANDLERS
    if _HANDLERS is None:
        import bpy
        from bpy.app.handlers import persistent

        _HANDLERS = (("depsgraph_update_post", persistent(_on_update)), ("frame_change_post", persistent(_on_frame)),
                     ("load_post", persistent(_on_load)))
        if hasattr(bpy.app.handlers, "blend_import_post"):
            _HANDLERS += (("blend_import_post", persistent(_on_import)),)
    return _HANDLERS


def register():
    """Install the weight refresh (the add-on's register); after freshness's handler."""
    import bpy

    freshness.watch()
    if hasattr(bpy.data, "objects"):  # (enabled with a file open; at startup, load_post follows)
        _upgrade()
    _OBJECT_COUNT[0] = -1  # (4.2: the first update scans; a count kept from before could match by chance)
    for name, handler in _handlers():
        handlers = getattr(bpy.app.handlers, name)
        if handler not in handlers:
            handlers.append(handler)


def unregister():
    import bpy

    for name, handler in _handlers():
        handlers = getattr(bpy.app.handlers, name)
        while handler in handlers:
            handlers.remove(handler)

