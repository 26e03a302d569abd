# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin's result in the real modifier stack: what the viewport shows is what renders and exports.

``apply_to_stack(mesh_object, method, blend_group=None, centers=None)`` and
``remove_from_stack(mesh_object)`` are what the operators call.

* ``"lbs"`` / ``"dqs"``: the mesh's own Armature modifier, Preserve Volume off / on.
* ``"blend"``: the Armature modifier (Preserve Volume off) followed by a second Armature modifier
  with Preserve Volume and Multi Modifier over the blend group. Blender's Multi Modifier mixes
  ``co = (1 - g) * previous + g * own`` with ``g`` the modifier's vertex-group weight, both
  computed from the same input: exactly ``dqskin.core.skinning.blend`` with factor ``g``.
* ``"cor"``: placed right below the Armature modifier, which is kept but disabled (viewport and
  render) for restore. The rest centres are the point attribute ``dqskin_cor_stack_center`` of the mesh
  (the stack's own copy: the bind's kept centres, ``dqskin_cor_center``, are a cache that Compare, a Bake
  or a changed setting rewrites, and what renders stays what was applied), or, when the mesh data is
  linked from a library (a linked or overridden character, whose mesh cannot keep attributes), of a
  helper mesh in dqskin's collection. One Geometry Nodes modifier
  ``dqskin CoR`` (:func:`dqskin.blender.gn_cor.build_cor_slot_group`). Bone transforms come from helper
  Empties that Copy Transforms each deforming bone (collection ``dqskin <rig>``, kept in the file but in no
  scene, so that exports and the scene's objects hold only the user's: the tree's Object Info nodes make
  Blender evaluate what it reads);
  the bind's influence slots are point attributes ``dqskin_cor_bone_s`` (the bone, int) and
  ``dqskin_cor_weight_s``, s = 0..k-1, k = the bind's most influences per vertex (any number); the bones'
  rest matrices are the points of a bone table (a hidden mesh per tree in that collection, ``cor_parts.TABLE_TAG``),
  on which the tree computes the per-bone terms once a frame, and each slot samples its bone's, so a
  frame costs O(vertices x k). It
  computes ``dqskin.core.cor.cor``'s formula, scaled bones included (Blender's ``mat4_to_dquat`` per
  bone; the blended scale term only on frames where a bone is scaled). The hemisphere is Blender's:
  per vertex, in slot order, a quaternion pointing away from the running sum is negated. The weights
  are copied at Apply, and kept current while dqskin is installed (:mod:`dqskin.blender.stack_refresh`); the
  copy is saved, so the file renders without the add-on. (Two other engines were removed: "groups",
  reading the vertex groups live with one tree step per bone, once this tree kept its copy current:
  4x Blender's DQS at 100k and a per-bone hemisphere sign that differs from Blender's for siblings
  turned more than 180 degrees apart; and "modifiers", ``dqs(v) - dqs(p*) + lbs(p*)`` by three
  Armature modifiers and three small node groups, once this tree followed scaled bones: it was slower
  (2.9x Blender's DQS at 100k against 1.9x), refused B-Bones, kept its centres stale after weight edits
  and left the core's formula by 5e-3 to 3e-2 of the diagonal with a scaled bone. A file saved with it
  still removes cleanly: removal reads the record, not the engine.)

  **Weights kept current** while dqskin is installed: :mod:`dqskin.blender.stack_refresh` (the
  handlers). A change of the bone groups or deforming bones is not followed: Apply again.

  Centres: given, or :func:`default_centers` (``rotation_centers`` of the bind). The stack record
  keeps :func:`centers_signature` (the bind's signature and a CRC of the rest mesh), and
  :func:`centers_are_stale` says when weights, bone groups, deforming bones or the rest mesh
  changed since (the panel's "Centres out of date: Apply again"; the operator recomputes). A stack
  applied by an earlier dqskin wrote the bind's ``dqskin_cor_center`` instead (an earlier one saved as
  ``dqskin_cor_center_before``): :func:`upgrade_centres` gives it its own copy at load, at the add-on's
  register, and before an Apply or a weight refresh; one it cannot upgrade (a library's tree, Edit Mode)
  keeps reading the old attribute, and :func:`remove_from_stack` still puts that back.

  **B-Bones**: virtual bones, as in dqskin's Skinner (``dqskin.core.bbone``): a B-Bone of S
  segments is S + 1 joints, each with its own helper (Copy Transforms with Follow B-Bone at head/tail =
  joint / S, which gives exactly Blender's joint matrix) and rest matrix ``matrix_local @ rest joint``; each
  vertex's B-Bone weight is split between the two joints around its rest position at Apply (and at each
  weight refresh), so the slots may be up to twice the bind's influences. A moved mesh object (relative
  to its armature) or a changed rest B-Bone moves vertices between segments: Apply again.

  Refused (SkinningError, nothing changed): a mask group or envelopes on the Armature modifier, a
  linked (not overridden) object, Blender before 4.2, a user attribute with a slot attribute's name.
  The rig's collection and helpers are found by their tags (``RIG_TAG``, ``HELPER_TAG`` of
  :mod:`dqskin.blender.cor_parts`, which makes and finds the deformer's parts), never by name.

Every method: a second Armature modifier after the first is refused (the stack changes one modifier;
dqskin's engine skins them all), and so is a record edited by hand or dqskin's modifiers without one.

  Everything lives in the current file.

What was changed is recorded on the object as the custom property ``dqskin_stack`` (JSON: the
Armature modifier's every setting, the modifier order, the active modifier, what was added), so
:func:`remove_from_stack` restores what dqskin changed exactly (Preserve Volume, CoR's viewport and render
switches: ``_CHANGED_SETTINGS``; the user's changes since stay), also after save and reload (the user's
modifiers keep their current order: dqskin moves none of them). A library
override does not keep a custom property added to it across a reload, so for an overridden object
the record lives on a scene of the shot file (``Scene["dqskin_stack"]``, naming its object by ID pointer,
so it follows a rename and is found whichever scene is current).
"""
import copy
import json
import zlib

import numpy as np

from ..errors import SkinningError
from . import caches, cor_parts, freshness, gn_cor
from . import settings as _settings
from .modifier import above_refusal, armature_modifiers, modifier_settings, move_modifier

__all__ = ("apply_to_stack", "remove_from_stack", "stack_state", "quiet_state", "meshes_of_rig", "default_centers",
           "refusal", "centers_signature", "centers_are_stale", "rest_changed", "bind_check",
           "helpers_follow_another", "missing_parts", "armature_gone", "rest_pose_changed", "bones_rest",
           "modifier_problem", "upgrade_centres", "STACK_METHODS", "PROPERTY")

STACK_METHODS = ("lbs", "dqs", "blend", "cor")
PROPERTY = "dqskin_stack"
_OBJECTS = PROPERTY + "_objects"  # a scene's override records: {key: the object}
BLEND_MODIFIER = "dqskin DQS blend"
COR_MODIFIER = "dqskin CoR"
_SKIP = {"rna_type", "is_override_data", "execution_time", "persistent_uid", "is_active", "type"}
# What Apply changes on the Armature modifier (Preserve Volume; CoR turns it off for viewport and render), and
# so all that Remove puts back, and only where Apply changed it and the user did not since (the record's
# "armature_applied"): a setting the user changed while the method was in the stack (Preserve Volume, the mask
# group, envelopes, the panel folded) stays the user's. The record keeps every setting (the CoR refusal reads them).
_CHANGED_SETTINGS = frozenset({"use_deform_preserve_volume", "show_viewport", "show_render"})


def _scalar_settings(modifier):
    """Every writable scalar setting of ``modifier`` (booleans, numbers, strings, enums)."""
    out = {}
    for prop in modifier.bl_rna.properties:
        if prop.identifier in _SKIP or prop.is_readonly or prop.type in ("POINTER", "COLLECTION"):
            continue
        if getattr(prop, "is_array", False) or getattr(prop, "array_length", 0):
            continue
        out[prop.identifier] = getattr(modifier, prop.identifier)
    return out


def _is_local(obj):
    return obj.library is None and obj.override_library is None


# A record's keys and their types: what _restore reads (a custom property a user can edit is checked first).
_RECORD_TYPES = {"method": str, "armature_modifier": str, "armature_settings": dict, "order": list, "added": list}


def _damaged(where, why):
    return SkinningError(f"{where}: DQ Skin's record of what it changed in the modifier stack (custom property "
                         f"'{PROPERTY}') is damaged ({why}); take out the modifiers named 'dqskin ...' by hand, "
                         "turn the Armature modifier back on, and delete that property")


def _checked_record(record, where):
    if not isinstance(record, dict):
        raise _damaged(where, "not the JSON object DQ Skin wrote")
    wrong = [key for key, kind in _RECORD_TYPES.items() if not isinstance(record.get(key), kind)]
    if wrong:
        raise _damaged(where, f"{', '.join(wrong)} missing or of the wrong type")
    if record["method"] not in STACK_METHODS:
        raise _damaged(where, f"unknown method {record['method']!r}")
    if record["method"] == "cor" and not isinstance(record.get("cor"), dict):
        raise _damaged(where, "its CoR part is missing")
    names = [("order", record["order"]), ("added", record["added"])]
    cor = record.get("cor") or {}
    names += [(f"cor {key}", cor.get(key, [])) for key in ("helpers", "groups")]
    wrong = [key for key, values in names
             if not isinstance(values, list) or not all(isinstance(v, str) for v in values)]
    settings = record["armature_settings"]
    if not all(isinstance(k, str) and isinstance(v, (bool, int, float, str)) for k, v in settings.items()):
        wrong.append("armature_settings' values")
    if wrong:
        raise _damaged(where, f"{', '.join(wrong)} not as DQ Skin wrote them")
    return record


def _parsed(raw, where):
    try:
        return json.loads(raw) if isinstance(raw, str) else None
    except ValueError:
        raise _damaged(where, "not JSON") from None


def _scene_records(scene):
    """``scene``'s records of library-override objects: ``{key: record}`` (None: it holds none)."""
    raw = scene.get(PROPERTY)
    if raw is None:
        return None
    records = _parsed(raw, f"scene '{scene.name}'")
    if not isinstance(records, dict):
        raise _damaged(f"scene '{scene.name}'", "not the JSON object DQ Skin wrote")
    return records


def _override_records(mesh_object):
    """Every ``(scene, records, key)`` holding the record of the override ``mesh_object`` (first: the one
    read and written; a scene copied with its settings holds a copy of it).

    An override does not keep a custom property added to it across a reload; the shot file's scenes
    do. A scene's records (``Scene["dqskin_stack"]``, JSON ``{key: record}``) name their objects by ID
    pointer (``Scene["dqskin_stack_objects"]``, ``{key: object}``), which follows a renamed object;
    every local scene is searched (a shot file may have several, any of them current). A record with
    no pointer entry at all (a file of an earlier dqskin) is the one whose key is the object's name."""
    import bpy

    found = []
    for scene in bpy.data.scenes:
        if scene.library is not None:
            continue
        records = _scene_records(scene)
        if not records:
            continue
        pointers = scene.get(_OBJECTS)
        pointers = pointers if hasattr(pointers, "items") else {}
        keys = [key for key, obj in pointers.items() if obj == mesh_object and key in records]
        if not keys and mesh_object.name in records and mesh_object.name not in pointers:
            keys = [mesh_object.name]
        found += [(scene, records, key) for key in keys]
    return found


def _override_record(mesh_object):
    """The first of :func:`_override_records`, else ``(None, None, None)``."""
    found = _override_records(mesh_object)
    return found[0] if found else (None, None, None)


def _remove_override_key(scene, records, key):
    records.pop(key, None)
    pointers = scene.get(_OBJECTS)
    if hasattr(pointers, "items") and key in pointers:
        del pointers[key]
    if records:
        scene[PROPERTY] = json.dumps(records)
        return
    del scene[PROPERTY]
    if _OBJECTS in scene:
        del scene[_OBJECTS]


def stack_state(mesh_object):
    """The record of what :func:`apply_to_stack` changed, or None when dqskin is not in the stack.
    SkinningError (saying what to do) for a record that is not one DQ Skin wrote (edited by hand)."""
    if mesh_object.library is not None:  # linked, not overridden: dqskin never changed it here
        return None
    if _is_local(mesh_object):
        raw = mesh_object.get(PROPERTY)
        return None if raw is None else _checked_record(_parsed(raw, mesh_object.name), mesh_object.name)
    _scene, records, key = _override_record(mesh_object)
    return None if key is None else _checked_record(records[key], mesh_object.name)


def quiet_state(mesh_object):
    """:func:`stack_state`, or None for a damaged record: for what only reads it to draw or to keep
    copies current (the operators and batch scripts report the damage)."""
    try:
        return stack_state(mesh_object)
    except SkinningError:
        return None


def save_record(mesh_object, record):
    if _is_local(mesh_object):
        mesh_object[PROPERTY] = json.dumps(record)
        return
    import bpy

    found = _override_records(mesh_object)
    for copied in found[1:]:  # (one record an object: a copied scene's copy goes)
        _remove_override_key(*copied)
    scene, records, key = found[0] if found else (None, None, None)
    if scene is None:  # a new record: on the current scene, under a key no other record has
        scene = bpy.context.scene
        records = _scene_records(scene) or {}
        key, n = mesh_object.name, 1
        while key in records:
            key, n = f"{mesh_object.name}.{n}", n + 1
    records[key] = record
    scene[PROPERTY] = json.dumps(records)
    if not hasattr(scene.get(_OBJECTS), "items"):
        scene[_OBJECTS] = {}
    scene[_OBJECTS][key] = mesh_object


def _drop_record(mesh_object):
    if _is_local(mesh_object):
        del mesh_object[PROPERTY]
        return
    for found in _override_records(mesh_object):  # (a copied scene's copy too)
        _remove_override_key(*found)


def armature_modifier(mesh_object, record):
    """The Armature modifier ``record`` names; renamed since, the one Armature modifier that dqskin did
    not add (the record then follows the new name, so that removal restores it)."""
    name = record["armature_modifier"]
    mod = mesh_object.modifiers.get(name)
    if mod is None or mod.type != "ARMATURE":
        added = set(record.get("added", ()))
        others = [m for m in armature_modifiers(mesh_object) if m.name not in added]
        if mod is not None or len(others) != 1:
            raise SkinningError(f"{mesh_object.name}: its Armature modifier '{name}' is gone; re-add it, then "
                                "remove again")
        mod = others[0]
        record["armature_modifier"] = mod.name
        if "name" in record["armature_settings"]:
            record["armature_settings"]["name"] = mod.name  # (the user's new name stays)
        record["order"] = [mod.name if n == name else n for n in record["order"]]
        if record.get("active") == name:
            record["active"] = mod.name
    return mod


def checked_centers(mesh_object, centers):
    n = len(mesh_object.data.vertices)
    try:
        centers = np.asarray(centers, dtype=np.float32)
    except (TypeError, ValueError):
        raise SkinningError(f"{mesh_object.name}: centres must be an ({n}, 3) array of numbers") from None
    if centers.shape != (n, 3):
        raise SkinningError(f"{mesh_object.name}: centres must be ({n}, 3), got {centers.shape}; rebind")
    if not np.isfinite(centers).all():
        raise SkinningError(f"{mesh_object.name}: the rotation centres contain NaN or Inf; rebind")
    return centers


def default_centers(mesh_object, armature_object, progress=None):
    """The rest centres of ``mesh_object``'s bind: what "cor" uses when no centres are given.

    The centres ``dqskin.blender.cor`` keeps with the .blend (the point attribute
    ``dqskin_cor_center`` and its record), computed now when none are kept for this bind:
    ``rotation_centers`` of the mesh's stored positions, its polygons and the bind's (indices,
    weights), with the mesh's CoR settings. (N, 3) float64. One computation serves the
    Skinner, the live preview, the bake and the stack.
    """
    from . import bind as _bind
    from . import cor as _cor

    bind = _bind.read_bind(mesh_object, armature_object)
    return _cor.centers(mesh_object, bind, progress=progress).astype(np.float64)


def _rest_crc(mesh_object):
    """CRC of what the centres depend on besides the weights: stored positions and face corners."""
    from .mesh_io import read_positions

    mesh = mesh_object.data
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    return zlib.crc32(corners.tobytes(), zlib.crc32(read_positions(mesh).tobytes()))


def centers_signature(mesh_object, armature_object):
    """What the centres were computed from: the bind's signature (weights, groups, bones), the
    rest mesh's CRC and the mesh's CoR settings (Sigma, the weight step). Stored in the stack record;
    :func:`centers_are_stale` compares against it."""
    from . import bind as _bind
    from . import cor as _cor

    return {"bind": list(_bind.signature(mesh_object, armature_object)), "rest": _rest_crc(mesh_object),
            "settings": list(_cor.settings_of(mesh_object)), "bones": bones_rest(armature_object)}


def bones_rest(armature_object, names=None):
    """``[bbone.rest_signature, bone names]`` of the bones ``names`` (default: the deforming ones): what the
    CoR tree's bone table was made from. The check compares the same bones (a changed Deform set is the
    bind's change: :func:`centers_are_stale`)."""
    from . import bbone as _bbone

    if names is None:
        names = [b.name for b in armature_object.data.bones if b.use_deform]
    return [_bbone.rest_signature(armature_object, names), list(names)]


def rest_pose_changed(mesh_object):
    """The rig of ``mesh_object``'s CoR stack when its bones' rest pose changed since Apply (the tree's bone
    table still holds the old one, so the deformation is off), else None. A record from before this check
    has no rest pose of the bones: None. About 2 ms for Rigify's human (52 B-Bones), each panel redraw."""
    record = quiet_state(mesh_object)
    signature = ((record or {}).get("cor") or {}).get("signature") or {}
    if "bones" not in signature:
        return None
    try:
        mod = armature_modifier(mesh_object, copy.deepcopy(record))
    except SkinningError:
        return None
    arm = mod.object
    if arm is None or helpers_follow_another(record, arm):
        return None  # (armature_gone, centers_are_stale say so)
    try:
        crc, names = signature["bones"]
        changed = bones_rest(arm, names)[0] != crc
    except (SkinningError, ValueError, TypeError):  # a bone gone (the bind's change) or no B-Bone joints now
        return None
    return arm if changed else None


def modifier_problem(mesh_object):
    """One line when the user's modifier stack no longer holds what dqskin put there as it put it, else
    None: a modifier dqskin added was removed by hand (CoR: the Armature modifier stays off, so the mesh
    stood still; the blend: it rendered LBS), a modifier now sits between the Armature modifier and the
    one dqskin added after it (the CoR tree or the blend's second Armature modifier then works on another
    mesh than the Armature modifier's input), or above the Armature modifier (shown in the viewport, as
    Apply's ``above_refusal`` counts them: the CoR tree then deforms a subdivided mesh by attributes made
    for the rest mesh, 1.8% of the diagonal off). Cheap: names and order only."""
    record = quiet_state(mesh_object)
    if not record or not record.get("added"):
        return None
    modifiers = list(mesh_object.modifiers)
    names = [m.name for m in modifiers]
    gone = [name for name in record["added"] if name not in names]
    if gone:
        return f"Its modifier '{gone[0]}' was removed: Apply Again, or Remove"
    try:
        mod = armature_modifier(mesh_object, copy.deepcopy(record))
    except SkinningError:
        return None  # (the operators say so)
    first = min(names.index(name) for name in record["added"])
    between = [m.name for m in modifiers[names.index(mod.name) + 1:first] if m.show_viewport or m.show_render]
    if between:
        return (f"Modifier '{between[0]}' sits between '{mod.name}' and '{names[first]}', which then deform "
                f"another mesh: move it below '{names[first]}' (Apply Again does)")
    above = [m.name for m in modifiers[:names.index(mod.name)] if m.show_viewport and m.name not in record["added"]]
    if above:  # (what Apply refuses: above_refusal)
        return (f"Modifier '{above[0]}' sits above '{mod.name}' and changes the mesh '{names[first]}' deforms, "
                f"which dqskin does not reproduce: move it below '{names[first]}', or apply it")
    return None


def bind_check(mesh_object, armature_object, signature, watch, weight_check="auto"):
    """``freshness.check`` of a bind ``signature`` a stack record keeps (``bind.signature``: the
    deformer's copy of the weights, or what the centres were computed from) against ``armature_object``,
    the Armature modifier's now, whatever its name: the record names the armature by its modifier, so a
    rename is no change of the bind (compared by the old name, a renamed rig read as stale centres, and
    weight edits stopped reaching the CoR deformer's copy). Another rig: :func:`helpers_follow_another`."""
    signature = list(signature)
    if len(signature) > 1:
        signature[1] = armature_object.name
    return freshness.check(mesh_object, armature_object, signature, watch, weight_check=weight_check)


def rest_changed(mesh_object, record):
    """Whether the rest mesh (positions after shape keys) differs from the one the CoR centres of
    ``record`` were computed from (False for a record without them)."""
    signature = ((record or {}).get("cor") or {}).get("signature") or {}
    return "rest" in signature and _rest_crc(mesh_object) != signature["rest"]


# Panel verdicts: mesh object session_uid -> [signature JSON, freshness.Watch, stale].
_CENTRES = {}


@caches.register
def _clear_centres():
    _CENTRES.clear()


def missing_parts(mesh_object):
    """Names of what the CoR deformer in ``mesh_object``'s stack reads and is gone from the file (a helper
    Empty, the bone table or the node group deleted by hand): the deformation is then wrong, and Apply
    again makes them anew. [] when nothing is missing or the stack holds no CoR."""
    import bpy

    cor = (quiet_state(mesh_object) or {}).get("cor") or {}
    if cor.get("engine") != "nodes":
        return []
    wanted = [(name, bpy.data.objects) for name in cor.get("helpers", ())]
    wanted += [(cor["table"], bpy.data.objects)] if cor.get("table") else []
    wanted += [(cor["group"], bpy.data.node_groups)] if cor.get("group") else []
    wanted += [(cor["collection"], bpy.data.collections)] if cor.get("collection") else []
    gone = [name for name, where in wanted if where.get(name) is None]
    tree = bpy.data.node_groups.get(cor.get("group") or "")
    if tree is not None:
        gone += gn_cor.missing_bone_groups(tree, len(cor.get("helpers", ())))
    return gone


def _deleted_in_the_interface(obj):
    """Whether ``obj`` was deleted in the interface but is kept by a user of it (a CoR tree): Delete
    takes an object out of every collection. (An object in a collection of no scene, or instanced from
    a library, is in a collection; a linked one is the library's.)"""
    return obj is not None and not obj.users_collection and obj.library is None


def armature_gone(mesh_object):
    """What the panel says when the rig of ``mesh_object``'s CoR stack is gone, else None: its Armature
    modifier has no armature (the rig was removed from the file: the deformer's helpers follow nothing),
    or the armature is in no collection (deleted in the interface: the deformer's tree still uses it, so
    Blender keeps it, and the mesh keeps the pose it had). Apply Again cannot mend either (it refuses);
    Remove, or the rig put back (undo, or the Armature modifier's Object), can."""
    record = quiet_state(mesh_object)
    if not record or record.get("method") != "cor":
        return None
    try:
        mod = armature_modifier(mesh_object, copy.deepcopy(record))
    except SkinningError:
        return None  # (the operators say so)
    if mod.object is None:
        return f"Its Armature modifier '{mod.name}' has no armature"
    if _deleted_in_the_interface(mod.object):
        return f"Its armature '{mod.object.name}' was deleted (it is in no collection)"
    return None


def helpers_follow_another(record, armature_object):
    """Whether the CoR deformer's helpers copy another armature than ``armature_object`` (the Armature
    modifier's): a duplicate of the whole character (Shift+D of rig and mesh) retargets the copy's
    modifier, not the helpers, so the copy followed the original's pose. One helper is read: they share the rig."""
    import bpy

    helpers = ((record or {}).get("cor") or {}).get("helpers") or ()
    first = bpy.data.objects.get(helpers[0]) if helpers else None
    if first is None:
        return False  # (missing_parts names it)
    if not cor_parts.own_helper(first):
        return True  # a user's object took the name: Apply again makes the helper anew
    return getattr(first.constraints[0], "target", None) != armature_object


def centers_are_stale(mesh_object):
    """True when the weights, bones, rest mesh or CoR settings changed since the CoR centres in the stack were
    computed (Apply to Stack again). Cheap enough for a panel redraw: the weights and positions are
    read only after Blender reported a geometry update of the Mesh (``dqskin.blender.freshness``);
    in Edit Mode the last verdict stands. False when the stack holds no CoR."""
    from . import cor as _cor

    record = quiet_state(mesh_object)
    signature = ((record or {}).get("cor") or {}).get("signature")
    if not signature:
        return False
    if "settings" in signature and list(_cor.settings_of(mesh_object)) != signature["settings"]:
        return True  # Sigma or the weight step changed (a record from before them has no "settings")
    try:
        mod = armature_modifier(mesh_object, copy.deepcopy(record))  # (a renamed one followed; nothing saved)
    except SkinningError:
        return True
    if mod.object is None or helpers_follow_another(record, mod.object):
        return True
    key = getattr(mesh_object, "session_uid", None) or mesh_object.as_pointer()
    text = json.dumps(signature)
    held = _CENTRES.get(key)
    if held is None or held[0] != text:
        held = _CENTRES[key] = [text, freshness.Watch(), False]
    watch = held[1]
    try:
        reason, _raw = bind_check(mesh_object, mod.object, signature["bind"], watch, weight_check="never")
        if reason is not None:
            watch.forget()
            held[2] = True
        elif watch.may_have_changed(mesh_object):
            token = watch.token(mesh_object)
            reason, _raw = bind_check(mesh_object, mod.object, signature["bind"], freshness.Watch(),
                                      weight_check="always")
            held[2] = reason is not None or _rest_crc(mesh_object) != signature["rest"]
            watch.verified(mesh_object, token)
    except ValueError:  # Edit Mode: the stored weights and positions lag until it is left
        pass
    return held[2]


def _armature_of(mesh_object, state):
    """(Armature modifier, armature, mask group, envelopes) of ``mesh_object``: the one dqskin's stack
    ``state`` names, else ``modifier_settings``' (SkinningError for a set-up dqskin does not reproduce)."""
    if state is not None:
        mod = armature_modifier(mesh_object, state)
        if mod.object is None:
            raise SkinningError(f"{mesh_object.name}: its Armature modifier '{mod.name}' has no armature; set it")
        _refuse_a_deleted_rig(mesh_object, mod.object)
        above = above_refusal(mesh_object, mod, ignore=state.get("added", ()))  # (moved there since the Apply)
        if above:
            raise SkinningError(above)
        return mod, mod.object, mod.vertex_group, mod.use_bone_envelopes
    settings = modifier_settings(mesh_object)
    mod = mesh_object.modifiers[settings.modifier_name]
    _refuse_a_deleted_rig(mesh_object, settings.armature_object)
    return mod, settings.armature_object, settings.mask_group, settings.use_envelopes


def _refuse_a_deleted_rig(mesh_object, arm):
    if _deleted_in_the_interface(arm):  # (kept alive by a CoR deformer only, or never put in a scene)
        raise SkinningError(f"{mesh_object.name}: its armature '{arm.name}' was deleted (it is in no collection); "
                            "put it back (undo) or set the Armature modifier's Object, or Remove")


def _host_refusal(mesh_object, method, mod, arm, mask_group, use_envelopes, state=None):
    """Why the stack cannot host ``method`` on this set-up (one line), or None. ``state``: the mesh's
    stack record (what dqskin added is not the user's)."""
    import bpy

    added = set((state or {}).get("added", ()))
    others = [m.name for m in armature_modifiers(mesh_object) if m.name != mod.name and m.name not in added
              and (m.show_viewport or m.show_render)]
    if others:  # dqskin's engine skins the whole stack of them; the stack changes one modifier
        return (f"{mesh_object.name}: Armature modifier '{others[0]}' deforms after '{mod.name}'; the modifier stack "
                "can hold a method for one Armature modifier only (dqskin's engine, as the Live Preview's copy, "
                "skins them all)")
    if method == "blend" and mask_group:  # the second modifier's vertex group is the blend factor, not the mask
        return (f"{mesh_object.name}: Armature modifier '{mod.name}' has a mask group, which the "
                "blend in the stack cannot keep; clear its Vertex Group or use 'lbs'/'dqs'")
    if method != "cor":
        return None
    if tuple(bpy.app.version) < gn_cor.MIN_VERSION:
        need = ".".join(map(str, gn_cor.MIN_VERSION[:2]))
        return f"{mesh_object.name}: the CoR deformer needs Blender {need} or later (Matrix sockets)"
    if mask_group or use_envelopes:
        return (f"{mesh_object.name}: Armature modifier '{mod.name}' uses a mask group or "
                "envelopes, which the CoR deformer does not reproduce; turn them off")
    from .mesh_io import shape_key_refusal

    # Its centres come from the relative shape-key mix: it refuses what dqskin's engine refuses.
    keys = shape_key_refusal(mesh_object)
    return f"{mesh_object.name}: {keys}" if keys else None


def refusal(mesh_object, method, blend_group=None):
    """Why the modifier stack cannot host ``method`` for ``mesh_object`` (one line), or None when it can.

    Only the stack's own limits (Blender before 4.2 for CoR, a mask group or envelopes with CoR, a mask
    group with the blend): there dqskin's own engine still can skin the mesh (the live
    preview's copy). A set-up no route reproduces, a missing blend group, a linked object: None here;
    :func:`apply_to_stack` reports those. Never raises for a set-up.
    """
    method = str(method).lower()
    if method not in STACK_METHODS or getattr(mesh_object, "library", None) is not None:
        return None
    try:
        state = stack_state(mesh_object)
        mod, arm, mask_group, use_envelopes = _armature_of(mesh_object, state)
    except (ValueError, ReferenceError):
        return None
    return _host_refusal(mesh_object, method, mod, arm, mask_group, use_envelopes, state)


def apply_to_stack(mesh_object, method, blend_group=None, centers=None, progress=None, preview=False):
    """Put ``method`` ("lbs", "dqs", "blend" or "cor") into ``mesh_object``'s modifier stack.

    ``blend_group``: the vertex group of the blend's DQS factor (method "blend"); ``centers``:
    (N, 3) rest centres for "cor" (default: :func:`default_centers`, with ``progress(fraction)``).
    CoR is one Geometry Nodes tree over the bind's influence slots, bones from helper Empties (see the
    module docstring). ``preview``: recorded (``"preview"``
    in the record) when the Live Preview put it there (``dqskin.blender.live``), so that turning the
    preview off takes out only what the preview put in.
    A stack dqskin already changed is first restored. SkinningError (nothing changed) for a mesh
    dqskin does not reproduce (see ``modifier_settings``) or a bad option.
    """
    method = str(method).lower()
    if method not in STACK_METHODS:
        raise SkinningError(f"{mesh_object.name}: method must be one of {', '.join(STACK_METHODS)}, not {method!r}")
    if getattr(mesh_object, "library", None) is not None:
        raise SkinningError(f"{mesh_object.name}: linked from '{mesh_object.library.filepath}' and not editable; "
                            "make a library override first (Object > Library Override > Make)")
    # Every refusal and the centres come before an earlier dqskin stack is taken out, so that a refused
    # re-apply leaves that stack as it was.
    state = stack_state(mesh_object)
    if state is None:
        unrecorded = [m.name for m in mesh_object.modifiers if _made_by_dqskin(m)]
        if unrecorded:
            raise SkinningError(f"{mesh_object.name}: its modifiers {', '.join(unrecorded)} are DQ Skin's, but its "
                                f"record of them (custom property '{PROPERTY}') is gone; remove them by hand and "
                                "turn the Armature modifier back on, then apply again")
    mod, arm, mask_group, use_envelopes = _armature_of(mesh_object, state)
    if method == "blend" and (not blend_group or blend_group not in mesh_object.vertex_groups):
        named = f"'{blend_group}' is not one of its vertex groups" if blend_group else "none is set"
        raise SkinningError(f"{mesh_object.name}: the blend needs its vertex group (the per-vertex LBS/DQS "
                            f"factor), and {named}; set Blend Group to an existing group")
    refused = _host_refusal(mesh_object, method, mod, arm, mask_group, use_envelopes, state)
    if refused:
        raise SkinningError(refused)
    # Turned off by the user (dqskin's CoR turns it off too, and keeps the user's switches in its record):
    # the stack would turn the deformation on, or mix the rest pose in, against the user's switch. (Not
    # a refusal(): the Live Preview's copy turns it off.)
    flags = state["armature_settings"] if state is not None and state.get("cor") else _scalar_settings(mod)
    off = [where for where, key in (("viewport", "show_viewport"), ("render", "show_render"))
           if not flags.get(key, True)]
    if off:
        raise SkinningError(f"{mesh_object.name}: its Armature modifier '{mod.name}' is off for "
                            f"{' and '.join(off)}; turn it on, then apply")
    if upgrade_centres([mesh_object]):  # (an earlier dqskin's stack here or on a twin: before centres are written)
        state = stack_state(mesh_object)
    clash = attribute_clash(mesh_object, state) if method == "cor" else []
    if clash:
        raise SkinningError(f"{mesh_object.name}: its attributes {', '.join(clash)} have the names DQ Skin's CoR "
                            "deformer writes; rename them, then apply again")
    centres_made = False  # the bind's kept centres were made by this Apply (removal takes them away)
    if method == "cor":
        if centers is None:
            from . import cor as _cor

            earlier = ((state or {}).get("cor") or {}).get("centres_made", False)  # a CoR stack re-applied
            centres_made = earlier or _cor.status(mesh_object) is None
            centers = default_centers(mesh_object, arm, progress)
        centers = checked_centers(mesh_object, centers)
        signature = centers_signature(mesh_object, arm)
    if state is not None:
        remove_from_stack(mesh_object, keep_centres=centres_made)  # (this Apply uses them)
        mod = mesh_object.modifiers[modifier_settings(mesh_object).modifier_name]
    modifiers = mesh_object.modifiers
    record = {
        "version": 1,
        "method": method,
        "armature_modifier": mod.name,
        "armature_settings": _scalar_settings(mod),
        "order": [m.name for m in modifiers],
        "active": modifiers.active.name if modifiers.active is not None else "",
        "added": [],
        "preview": bool(preview),
    }
    index = list(modifiers).index(mod)
    try:
        if method in ("lbs", "dqs"):
            mod.use_deform_preserve_volume = method == "dqs"
        elif method == "blend":
            mod.use_deform_preserve_volume = False
            second = modifiers.new(BLEND_MODIFIER, "ARMATURE")
            record["added"].append(second.name)
            second.object = mod.object
            second.use_vertex_groups = mod.use_vertex_groups
            second.use_bone_envelopes = mod.use_bone_envelopes
            second.use_deform_preserve_volume = True
            second.use_multi_modifier = True
            second.vertex_group = blend_group
            move_modifier(mesh_object, second, index + 1)
        else:
            record["cor"] = _install_cor(mesh_object, mod, index, centers, record)
            record["cor"]["signature"] = signature
            record["cor"]["centres_made"] = centres_made
            record["cor"]["engine"] = "nodes"  # (refresh_weights skips a record of the removed "modifiers")
        # What Apply left these settings at: Remove puts back only a setting that Apply changed and the
        # user has not changed since (an Apply that failed half-way has none: everything goes back).
        record["armature_applied"] = {key: getattr(mod, key) for key in sorted(_CHANGED_SETTINGS) if hasattr(mod, key)}
        save_record(mesh_object, record)
        if record["active"]:
            modifiers.active = modifiers[record["active"]]
    except Exception:
        _restore(mesh_object, record)
        if centres_made:
            _drop_made_centres(mesh_object)
        raise
    mesh_object.update_tag()
    return record


def _made_by_dqskin(modifier):
    """A modifier that Apply to Stack adds: the CoR deformer (its node group's name) or the blend's second
    Armature modifier."""
    if modifier.type == "NODES":
        group = modifier.node_group
        return group is not None and group.name.startswith("dqskin CoR ")
    return modifier.type == "ARMATURE" and modifier.name.startswith(BLEND_MODIFIER)


def attribute_clash(mesh_object, state):
    """Names of the mesh's attributes that have the CoR deformer's names (its centres', its per-slot ones),
    other than those of dqskin's own stacks on this mesh data (``state``, and a linked duplicate's: Alt+D
    shares the mesh, and the one refreshed first writes what both read); none for mesh data dqskin does not
    write to."""
    mesh = mesh_object.data
    if mesh.library is not None or mesh.override_library is not None:
        return []
    records = [cor for obj, cor in _cor_records() if obj.data is mesh]
    records.append(((state or {}).get("cor") or {}))
    ours = set()
    for cor in records:
        ours.update(cor.get("slot_attributes") or ())
        if cor.get("attribute") == cor_parts.STACK_CENTRES:
            ours.add(gn_cor.CENTER_ATTRIBUTE)
    prefixes = (gn_cor.SLOT_BONE_ATTRIBUTE + "_", gn_cor.SLOT_WEIGHT_ATTRIBUTE + "_")
    return sorted(a.name for a in mesh.attributes
                  if (a.name.startswith(prefixes) or a.name == gn_cor.CENTER_ATTRIBUTE) and a.name not in ours)


def _install_cor(mesh_object, mod, index, centers, record):
    import bpy

    arm = mod.object
    info = {"group": "", "groups": [], "collection": "", "helpers": [], "attribute": False, "centers_object": ""}
    collection_name, group_name = cor_parts.rig_names(arm)
    collection = next((c for c in bpy.data.collections if cor_parts.own_collection(c, arm)), None)
    if collection is None:  # (a collection of another's with the name: Blender gives this one a suffix)
        collection = bpy.data.collections.new(collection_name)
        collection[cor_parts.RIG_TAG] = arm.name
    keep_out_of_scenes(collection)
    info["collection"] = collection.name
    record["cor"] = info
    bones = [b for b in arm.data.bones if b.use_deform]
    if not bones:
        raise SkinningError(f"{arm.name}: has no deforming bone; turn on Deform for the bones that move the mesh")
    helpers = []
    virtual = cor_parts.virtual_bones(arm, bones)
    kept = {o[cor_parts.HELPER_TAG]: o for o in collection.objects
            if cor_parts.own_helper(o, arm)}  # the rig's, by bone/joint
    for bone_name, joint, segments, _rest_matrix in virtual:
        # A plain bone's helper copies the bone; a B-Bone has one helper per segment joint, copying the
        # B-Bone's shape at that joint (Follow B-Bone at head/tail = joint / segments: exactly Blender's
        # joint matrix, PoseBone.bbone_segment_matrix, checked to 5e-7 with ease, curve, roll and scale).
        # Found by its tag, never by name: "Rig" + "arm L" and "Rig arm" + "L" make the same name.
        helper = kept.get(f"{bone_name}/{joint}")
        if helper is None:
            name = f"dqskin {arm.name} {bone_name}" + (f" {joint}" if segments > 1 else "")
            helper = bpy.data.objects.new(name, None)  # (Blender suffixes a name in use)
            helper[cor_parts.HELPER_TAG] = f"{bone_name}/{joint}"
            helper.empty_display_size = 0.05
            helper.hide_select = True
            collection.objects.link(helper)
            con = helper.constraints.new("COPY_TRANSFORMS")
            con.target = arm
            con.subtarget = bone_name
        con = helper.constraints[0]  # (a helper kept from an earlier Apply: its bone may have new segments)
        if segments > 1 and (not con.use_bbone_shape or con.head_tail != joint / segments):
            con.use_bbone_shape = True
            con.head_tail = joint / segments
        helpers.append(helper)
        info["helpers"].append(helper.name)
    # Node groups per mesh (built from the rig's current rest pose; removing one mesh's stack
    # never touches another's); the helpers are per rig, shared by its meshes.
    group_name = f"{group_name} {mesh_object.name}"
    slots = cor_parts.bind_slots(mesh_object, arm, bones)
    mesh = mesh_object.data
    linked = mesh.library is not None or mesh.override_library is not None
    table = cor_parts.bone_table(mesh_object, collection)
    info["table"] = table.name  # (before the tree: a failed build takes it away with the rest)
    group = gn_cor.build_cor_slot_group(group_name, arm, cor_parts.rest_rows(virtual), helpers, slots[0].shape[1],
                                        from_object=linked, table=table)
    group[cor_parts.COLLECTION_KEY] = collection  # (the collection's only user: see keep_out_of_scenes)
    info["group"] = group.name
    info["groups"].append(group.name)
    info["slots"] = int(slots[0].shape[1])
    info["weights"] = list(slots[2])
    if not linked:
        info["attribute"] = cor_parts.write_centers(mesh, centers)
        info["slot_attributes"] = cor_parts.write_slots(mesh, *slots[:2])
    else:
        holder_mesh = bpy.data.meshes.new(f"dqskin centres {mesh_object.name}")
        holder_mesh.vertices.add(len(centers))
        holder_mesh.vertices.foreach_set("co", centers.ravel())
        info["attribute"] = cor_parts.write_centers(holder_mesh, centers)  # (the holder's)
        cor_parts.write_slots(holder_mesh, *slots[:2])
        holder = bpy.data.objects.new(holder_mesh.name, holder_mesh)
        holder.hide_render = True
        holder.hide_viewport = True
        holder.hide_select = True
        collection.objects.link(holder)
        info["centers_object"] = holder.name
    modifiers = mesh_object.modifiers
    step = modifiers.new(COR_MODIFIER, "NODES")
    record["added"].append(step.name)
    step.node_group = group
    ids = gn_cor.group_inputs(group)
    if info["centers_object"]:
        step[ids["Centers From Object"]] = True
        step[ids["Centers"]] = bpy.data.objects[info["centers_object"]]
    move_modifier(mesh_object, step, index + 1)
    mod.show_viewport = False
    mod.show_render = False
    return info


def _drop_made_centres(mesh_object):
    """Remove the kept centres an Apply computed, unless a CoR bind holds them since (they are then
    the bind's, kept with the .blend), or a linked duplicate's stack reads them. A mesh bound with another
    method holds no centres."""
    if _mesh_shared_by_cor(mesh_object):  # a linked duplicate's CoR stack reads the same mesh's centres
        return
    if not (_settings.value(mesh_object, "is_bound", False) and _settings.value(mesh_object, "method", "") == "COR"):
        from . import cor as _cor

        _cor.remove(mesh_object)


def _restore(mesh_object, record):
    import bpy

    modifiers = mesh_object.modifiers
    for name in record.get("added", ()):
        added = modifiers.get(name)
        if added is not None:
            modifiers.remove(added)
    mod = modifiers.get(record["armature_modifier"])
    if mod is not None:
        writable = {p.identifier for p in mod.bl_rna.properties if not p.is_readonly}
        applied = record.get("armature_applied")  # (None: an older dqskin's record, or a failed Apply)
        if not isinstance(applied, dict):
            applied = None
        for key, value in record["armature_settings"].items():
            if key not in _CHANGED_SETTINGS or key not in writable or getattr(mod, key) == value:
                continue  # (a setting this Blender does not have: left alone)
            if applied is not None and key in applied and (applied[key] == value or getattr(mod, key) != applied[key]):
                continue  # Apply did not change it, or the user changed it since: the user's
            try:
                setattr(mod, key, value)
            except (TypeError, ValueError, AttributeError):  # a value edited by hand into a wrong one
                pass
    if record.get("active") and record["active"] in modifiers:
        modifiers.active = modifiers[record["active"]]
    cor = record.get("cor")
    if not cor:
        return
    mesh = mesh_object.data
    if cor.get("centers_object") or mesh.library is not None or mesh.override_library is not None:
        pass  # (the attributes are the holder's, below: a linked mesh's are its library's, never touched)
    elif not _mesh_shared_by_cor(mesh_object):  # (a linked duplicate, Alt+D, deforms by the same mesh's attributes)
        cor_parts.restore_centers(mesh, cor.get("attribute"))
        for name in cor.get("slot_attributes") or ():
            attr = mesh.attributes.get(name)
            if attr is not None:
                mesh.attributes.remove(attr)
    elif cor.get("attribute") == cor_parts.STACK_CENTRES and not any(
            other.get("attribute") == cor_parts.STACK_CENTRES for o, other in _cor_records()
            if o is not mesh_object and o.data is mesh):
        cor_parts.restore_centers(mesh, cor_parts.STACK_CENTRES)  # (the twin's stack, an earlier dqskin's, reads
        # the old attribute: nothing else would remove this one)
    holder = bpy.data.objects.get(cor.get("centers_object") or "")
    if holder is not None and holder.library is None and holder.type == "MESH":
        cor_parts.remove_mesh_object(holder)
    for name in cor.get("groups") or ():
        group = bpy.data.node_groups.get(name)
        # Not while another object's modifier uses it: a duplicate of the mesh (Shift+D, a bake's copy)
        # carries the record and the modifiers, and removing its stack must not break the original's.
        if group is not None and group.library is None and group.users == 0:
            gn_cor.remove_tree(group)  # (with its bone groups)
    table = cor_parts.own_table(cor.get("table"))
    if table is not None and not cor_parts.table_in_use(table):  # (after the groups: a duplicate's tree still reads it)
        cor_parts.remove_mesh_object(table)
    if any(o is not mesh_object and other.get("collection") == cor.get("collection") for o, other in _cor_records()):
        return  # another mesh of the rig still uses the helpers
    for name in cor.get("helpers", ()):
        helper = bpy.data.objects.get(name)
        if helper is not None and cor_parts.own_helper(helper):  # (only what dqskin made: never a user's object)
            bpy.data.objects.remove(helper)
    collection = bpy.data.collections.get(cor.get("collection") or "")
    if (collection is not None and collection.library is None and cor_parts.RIG_TAG in collection
            and not collection.all_objects):
        bpy.data.collections.remove(collection)


def keep_out_of_scenes(*collections):
    """:func:`dqskin.blender.cor_parts.keep_out_of_scenes` of each rig collection, with the CoR trees of
    every stack record that names it (an earlier dqskin's tree did not point to it); the file's stack
    records are read once for all of them."""
    import bpy

    records = [cor for _obj, cor in _cor_records()] if collections else []
    for collection in collections:
        trees = [bpy.data.node_groups.get(cor.get("group") or "") for cor in records
                 if cor.get("collection") == collection.name]
        cor_parts.keep_out_of_scenes(collection, [t for t in trees if t is not None])


def _cor_records():
    """(mesh object, the CoR part of its stack record) for every mesh of the file with CoR in its stack."""
    import bpy

    for obj in bpy.data.objects:
        cor = ((quiet_state(obj) or {}).get("cor") or {}) if obj.type == "MESH" else {}
        if cor:
            yield obj, cor


def upgrade_centres(mesh_objects=None):
    """Give the CoR stacks of an earlier dqskin (whose trees read the bind's ``dqskin_cor_center``, which
    Compare, a Bake or a Bind rewrite) their own copy of the centres (:mod:`cor_parts`'s upgrade): the render
    stays the same, the record says "stack", and the bind's attribute is what it was before them. Stacks of
    ``mesh_objects`` (default: every object of the file) and every stack that shares a mesh or a tree with
    one of them (Alt+D twins read one mesh's attribute, a Shift+D copy's tree is the original's): they move
    together or not at all. Not where dqskin cannot write (a library's mesh or tree) nor in Edit Mode (the
    attributes cannot be read there): those keep reading the old attribute until the next load, refresh or
    Apply. Called at load, at the add-on's register, before an Apply and a weight refresh; one console line per
    object upgraded. Returns their names."""
    import bpy

    from . import cor as _cor

    found = []  # (object, its record, the mesh whose attribute its tree reads, holder?, its tree)
    for obj in bpy.data.objects:
        record = quiet_state(obj) if obj.type == "MESH" else None
        cor = (record or {}).get("cor") or {}
        if cor.get("engine") != "nodes" or cor.get("attribute") not in cor_parts.LEGACY_OUTCOMES:
            continue
        holder = bpy.data.objects.get(cor.get("centers_object") or "") if cor.get("centers_object") else None
        if cor.get("centers_object") and (holder is None or holder.type != "MESH"):
            continue
        place = holder.data if holder is not None else obj.data
        found.append((obj, record, place, holder is not None, bpy.data.node_groups.get(cor.get("group") or "")))
    upgraded = []
    for part in _sharing(found, None if mesh_objects is None else {o.data for o in mesh_objects}):
        places = {}  # mesh -> [holder?, the outcomes of the stacks reading it]
        for obj, record, place, held, _tree in part:
            places.setdefault(place, [held, []])[1].append(record["cor"].get("attribute"))
        trees = {t for *_rest, t in part}
        if any(t is None or t.library is not None for t in trees) or not all(
                cor_parts.can_upgrade_centres(mesh) for mesh in places):
            continue
        for mesh, (held, outcomes) in places.items():
            cor_parts.upgrade_centres(mesh, outcomes, _cor.RECORD in mesh, holder=held)
        for tree in trees:
            gn_cor.retarget_centers(tree, gn_cor.LEGACY_CENTER_ATTRIBUTE, gn_cor.CENTER_ATTRIBUTE)
        for obj, record, place, _held, _tree in part:
            record["cor"]["attribute"] = cor_parts.STACK_CENTRES
            save_record(obj, record)
            print(f"dqskin: {obj.name}: its CoR stack (from an earlier DQ Skin) now keeps its own centres "
                  f"('{gn_cor.CENTER_ATTRIBUTE}'); it renders as before")
            upgraded.append(obj.name)
            place.update_tag()
    return upgraded


def _sharing(found, wanted):
    """``found`` (entries whose [2] is a mesh and [4] a tree) in groups that share a mesh or a tree, those
    holding a mesh of ``wanted`` (a set of mesh data; None: every group)."""
    groups = []
    for entry in found:
        joined = [g for g in groups if any(e[2] is entry[2] or e[4] is entry[4] for e in g)]
        merged = [entry] + [e for g in joined for e in g]
        groups = [g for g in groups if not any(g is j for j in joined)] + [merged]
    return [g for g in groups if wanted is None or any(e[0].data in wanted for e in g)]


def _mesh_shared_by_cor(mesh_object):
    """Whether another object (a linked duplicate) has the same mesh data and a CoR stack reading its
    attributes: they must then stay."""
    return any(o is not mesh_object and o.data is mesh_object.data for o, _cor in _cor_records())


def meshes_of_rig(armature_object, objects=None):
    """The mesh objects (of ``objects``, default every object of the file) whose Armature modifier
    deforms by ``armature_object``: what "every mesh of the selected rig" means for the operators."""
    import bpy

    objects = bpy.data.objects if objects is None else objects
    return [o for o in objects if o.type == "MESH" and o.library is None
            and any(m.type == "ARMATURE" and m.object == armature_object for m in o.modifiers)]


def remove_from_stack(mesh_object, keep_centres=False, finish_delete=False):
    """Restore ``mesh_object``'s modifier stack as it was before :func:`apply_to_stack`: the settings of the
    Armature modifier that Apply changed (a setting the user changed since stays), the active modifier; the
    order of the user's modifiers is left as it is now (dqskin moved none of them; a reorder since the Apply
    is the user's); remove what dqskin added (modifiers,
    helpers, node group, collection, centre attribute, and the centres an Apply computed for a mesh that
    no bind holds, unless ``keep_centres``: a re-apply uses them). ``finish_delete`` (the Remove
    operator): a rig deleted in the interface while the CoR deformer used it (which kept it) and that
    nothing else refers to is removed, as Blender's Delete would have (the restored Armature modifier
    then has no object and the mesh is at rest). Returns False when there was nothing to remove."""
    record = stack_state(mesh_object)
    if record is None:
        return False
    mod = armature_modifier(mesh_object, record)
    deleted = finish_delete and record.get("cor") and _deleted_in_the_interface(mod.object)
    _restore(mesh_object, record)
    if (record.get("cor") or {}).get("centres_made") and not keep_centres:
        _drop_made_centres(mesh_object)
    _drop_record(mesh_object)
    if deleted:
        _finish_delete(mod.object, mesh_object)
    mesh_object.update_tag()
    return True


def _finish_delete(rig, mesh_object):
    """Remove ``rig`` (deleted in the interface, kept by the CoR deformer just removed) when nothing but
    ``mesh_object`` refers to it any more (no fake user, collection, other mesh's modifier, constraint,
    parent or driver: ``bpy.data.user_map`` sees them all); else it stays, as it is."""
    import bpy

    if rig.use_fake_user or rig.users_collection:
        return
    referrers = bpy.data.user_map(subset=[rig]).get(rig, set())
    mesh = mesh_object.data
    own = {mesh_object, mesh, getattr(mesh, "shape_keys", None), rig, rig.data}  # (drivers of theirs: no use)
    if referrers - own:
        return
    bpy.data.objects.remove(rig)
