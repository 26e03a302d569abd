# SPDX-License-Identifier: GPL-3.0-or-later
"""The parts of a mesh's CoR deformer in the file (:mod:`dqskin.blender.stack` assembles them).

- The rig's collection ``dqskin <rig>`` (tag ``RIG_TAG``), kept in the file but in no scene
  (:func:`keep_out_of_scenes`): its helper Empties (``HELPER_TAG``, one per virtual bone, Copy Transforms
  of the bone or of a B-Bone's segment joint), a bone table per tree (``TABLE_TAG``, a point per virtual
  bone) and, for linked mesh data, a holder of the centres. What dqskin made is found by these tags,
  never by name (:func:`own_collection`, :func:`own_helper`, :func:`own_table`).
- The mesh's point attributes: the centres ``dqskin_cor_stack_center`` (:func:`write_centers`; removed
  by :func:`restore_centers`) and the bind's influence slots (:func:`bind_slots`, :func:`write_slots`).
  The stack keeps its own copy of the centres: those ``dqskin.blender.cor`` keeps with the bind
  (``dqskin_cor_center``) are rewritten by Compare, Bake or the Skinner whenever a setting or the bind
  differs, and what renders must stay what was applied. (A stack applied before wrote the bind's
  attribute, an earlier one kept as ``SAVED_CENTER_ATTRIBUTE``: :func:`upgrade_centres` gives such a
  stack its own copy; :func:`center_attribute` and :func:`restore_centers` still read a record it could
  not upgrade.)
- The virtual bones of a rig (:func:`virtual_bones`, :func:`rest_rows`): what a tree is built from.

Nothing here reads or writes the stack's record.
"""
import numpy as np

from ..errors import SkinningError
from . import gn_cor

SAVED_CENTER_ATTRIBUTE = "dqskin_cor_center_before"  # older stacks: an earlier dqskin_cor_center, kept for removal
STACK_CENTRES = "stack"  # the stack record's "attribute" when the centres are its own copy
LEGACY_OUTCOMES = (True, "added", "kept", "replaced")  # the record's "attribute" of a stack reading the bind's
# What dqskin made for a rig's CoR deformer carries these custom properties; a collection or Empty that
# merely has the name (a user's, or another rig's whose names run together) is never used nor removed.
RIG_TAG = "dqskin_rig"        # on the rig's collection: the armature object's name
HELPER_TAG = "dqskin_helper"  # on a helper Empty: "<bone name>/<joint>", its bone and segment joint
TABLE_TAG = "dqskin_bone_table"  # on a CoR tree's bone table (a point per bone): the mesh object's name
COLLECTION_KEY = "dqskin_collection"  # on a CoR tree: its rig's collection (an ID pointer, which keeps it)


def rig_names(arm):
    return f"dqskin {arm.name}", f"dqskin CoR {arm.name}"


def own_table(name):
    """The bone table object ``name`` if it is one dqskin made (local, tagged, a mesh), else None."""
    import bpy

    table = bpy.data.objects.get(name or "")
    if table is None or table.library is not None or table.type != "MESH" or TABLE_TAG not in table:
        return None
    return table


def bone_table(mesh_object, collection, name=None):
    """The bone table object of a CoR tree (hidden, in the rig's collection; ``gn_cor`` fills its mesh with
    a point per virtual bone): the one named ``name`` (the record's), or a new one. A table is its tree's
    alone (each Apply makes a new one): a duplicate of the mesh keeps reading the one its copy of the
    tree names."""
    import bpy

    table = own_table(name)
    if table is None:
        label = f"dqskin bones {mesh_object.name}"
        table = bpy.data.objects.new(label, bpy.data.meshes.new(label))
        table[TABLE_TAG] = mesh_object.name
        table.hide_render = True
        table.hide_viewport = True
        table.hide_select = True
        collection.objects.link(table)
    return table


def remove_mesh_object(obj):
    """Remove ``obj`` (a table or a centres holder dqskin made) and its mesh when nothing else uses it."""
    import bpy

    data = obj.data
    bpy.data.objects.remove(obj)
    if data.users == 0:
        bpy.data.meshes.remove(data)


def table_in_use(table):
    """Whether a node group (a tree dqskin has not removed: a duplicate's) still reads ``table``."""
    import bpy

    return any(isinstance(user, bpy.types.NodeTree) for user in bpy.data.user_map(subset=[table])[table])


def keep_out_of_scenes(collection, trees=()):
    """Keep the rig's collection in the file but in no scene: its helpers, bone tables and centre holders
    are evaluated because the CoR tree reads them (Object Info), yet an exporter (glTF, FBX), the scene's
    object list and the viewport see only the user's objects. What keeps it across a save is each CoR
    tree's pointer to it (:data:`COLLECTION_KEY`): it lives while a tree does, and goes with the last one
    (a mesh deleted without Remove leaves nothing of dqskin's after a purge). A collection linked into a
    scene by an earlier dqskin, or dqskin's objects put in a scene by an append, are taken out of it."""
    import bpy

    for tree in trees:  # the rig's other CoR trees point to it too (an earlier dqskin's did not)
        if tree.library is None:
            tree[COLLECTION_KEY] = collection
    made = set(collection.objects)
    for parent in [s.collection for s in bpy.data.scenes] + list(bpy.data.collections):
        if parent.library is not None or parent == collection:
            continue
        if any(child == collection for child in parent.children):
            parent.children.unlink(collection)
        for obj in [o for o in parent.objects if o in made]:
            parent.objects.unlink(obj)


def own_collection(collection, arm):
    """Whether ``collection`` is the one dqskin made for ``arm``'s helpers (local, tagged with its name)."""
    return collection.library is None and collection.get(RIG_TAG) == arm.name


def own_helper(obj, arm=None):
    """Whether ``obj`` is a helper Empty dqskin made (of ``arm``, when given): local, tagged, one Copy
    Transforms constraint from the rig (a user's object of the same name is none of dqskin's)."""
    if obj.library is not None or obj.type != "EMPTY" or not isinstance(obj.get(HELPER_TAG), str):
        return False
    cons = obj.constraints
    if len(cons) != 1 or cons[0].type != "COPY_TRANSFORMS":
        return False
    return arm is None or (cons[0].target == arm and obj[HELPER_TAG].rpartition("/")[0] == cons[0].subtarget)


def bbone_rig(arm, bones):
    """``core.bbone.BBoneRig`` of ``bones`` (virtual bones: a plain bone is one, a B-Bone its S + 1 joints)."""
    from . import bbone as _bbone

    return _bbone.read_rig(arm, [b.name for b in bones])


def virtual_bones(arm, bones):
    """Per virtual bone of ``bones``, in ``bbone_rig``'s order: (bone name, joint, segments, rest matrix R in
    armature space: ``matrix_local`` for a plain bone, ``matrix_local @ rest joint`` for a B-Bone joint)."""
    rig = bbone_rig(arm, bones)
    out = []
    for v in range(rig.virtual_count):
        b = int(rig.owner[v])
        out.append((bones[b].name, int(rig.joint[v]), int(rig.segments[b]), rig.matrix_local[b] @ rig.rest_joints[v]))
    return out


def rest_rows(virtual):
    """(name, rest matrix as nested rows) per virtual bone of ``virtual_bones``: what the slot tree is built from."""
    return [(name, [list(map(float, r)) for r in matrix]) for name, _joint, _s, matrix in virtual]


def rest_of(arm, bones):
    return rest_rows(virtual_bones(arm, bones))


def bind_slots(mesh_object, arm, bones):
    """The bind's (virtual bone positions, weights), (N, k) int32 / float32, and its signature, for the "nodes"
    engine. A B-Bone's weight is split between the two joints around the vertex's rest position
    (``core.bbone.expand_bind``, as Blender and dqskin's Skinner do), so k may be up to twice the bind's."""
    from ..core import bbone as _core_bbone
    from . import armature as _armature
    from . import bind as _bind
    from .mesh_io import read_positions

    bind = _bind.read_bind(mesh_object, arm)
    order = {bone.name: i for i, bone in enumerate(bones)}
    missing = [name for name in bind.bone_names if name not in order]
    if missing:
        raise SkinningError(f"{mesh_object.name}: weights name bones that do not deform ({', '.join(missing[:3])}); "
                            "turn their Deform option on or remove those groups")
    remap = np.array([order[name] for name in bind.bone_names] or [0], dtype=np.int32)
    indices = remap[bind.indices] if bind.indices.size else np.zeros((len(bind.weights), 0), np.int32)
    weights = bind.weights
    rig = bbone_rig(arm, bones)
    if len(rig.bbones) and indices.size:
        m = _armature.target_to_armature(arm, mesh_object)
        points = read_positions(mesh_object.data).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        try:
            indices, weights = _core_bbone.expand_bind(rig, indices, weights, points)
        except ValueError as exc:
            raise SkinningError(f"{mesh_object.name}: cannot split the weights over B-Bone segments: {exc}") from None
    return (np.ascontiguousarray(indices, dtype=np.int32), np.ascontiguousarray(weights, dtype=np.float32),
            bind.signature)


def write_slots(mesh, indices, weights):
    """Per slot s the point attributes ``dqskin_cor_bone_s`` (int) and ``dqskin_cor_weight_s``; their names."""
    names = []
    for s, (bone_name, weight_name) in enumerate(gn_cor.slot_attributes(indices.shape[1])):
        for name, kind, key, values in ((bone_name, "INT", "value", indices[:, s]),
                                        (weight_name, "FLOAT", "value", weights[:, s])):
            old = mesh.attributes.get(name)
            if old is not None:
                mesh.attributes.remove(old)
            attr = mesh.attributes.new(name, kind, "POINT")
            attr.data.foreach_set(key, np.ascontiguousarray(values))
            names.append(name)
    return names


def read_vectors(attr):
    values = np.empty(len(attr.data) * 3, dtype=np.float32)
    attr.data.foreach_get("vector", values)
    return values


def center_attribute(outcome):
    """The centre attribute a stack's tree reads, from its record's "attribute" (``STACK_CENTRES``, or
    what a stack applied before wrote into the bind's attribute: True, "added", "kept", "replaced")."""
    return gn_cor.CENTER_ATTRIBUTE if outcome == STACK_CENTRES else gn_cor.LEGACY_CENTER_ATTRIBUTE


def check_center_attribute(mesh, outcome=STACK_CENTRES):
    """The stack's centre attribute on ``mesh`` (None when there is none yet); SkinningError when an
    attribute of its name is of another kind than dqskin writes (float vectors on points): not dqskin's."""
    name = center_attribute(outcome)
    attr = mesh.attributes.get(name)
    if attr is not None and (attr.domain != "POINT" or attr.data_type != "FLOAT_VECTOR"):
        raise SkinningError(f"{mesh.name}: its attribute '{name}' has the name of DQ Skin's CoR centres; rename "
                            "it, then apply again")
    return attr


def write_centers(mesh, centers, outcome=STACK_CENTRES):
    """Write ``centers`` into the point attribute the stack's tree reads (:func:`center_attribute` of
    ``outcome``, the record's "attribute"); returns the record's "attribute" (``STACK_CENTRES`` for a new
    stack). The stack's attribute is dqskin's: a user's of that name is refused before
    (``stack.attribute_clash``)."""
    attr = check_center_attribute(mesh, outcome)
    name = center_attribute(outcome)
    if attr is None:
        attr = mesh.attributes.new(name, "FLOAT_VECTOR", "POINT")
    attr.data.foreach_set("vector", np.ascontiguousarray(centers, dtype=np.float32).ravel())
    return outcome


def restore_centers(mesh, outcome):
    """Remove the centres a stack wrote (``outcome``: its record's "attribute"); an older stack's record
    puts back the bind's attribute it replaced."""
    if outcome == STACK_CENTRES:
        attr = mesh.attributes.get(gn_cor.CENTER_ATTRIBUTE)
        if attr is not None:
            mesh.attributes.remove(attr)
        return
    legacy = gn_cor.LEGACY_CENTER_ATTRIBUTE
    if outcome in (True, "added", "replaced"):
        attr = mesh.attributes.get(legacy)
        if attr is not None:
            mesh.attributes.remove(attr)
    saved = mesh.attributes.get(SAVED_CENTER_ATTRIBUTE)
    if outcome == "replaced" and saved is not None:
        attr = mesh.attributes.new(legacy, "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", read_vectors(mesh.attributes[SAVED_CENTER_ATTRIBUTE]))
        mesh.attributes.remove(mesh.attributes[SAVED_CENTER_ATTRIBUTE])



def can_upgrade_centres(mesh):
    """Whether :func:`upgrade_centres` can give ``mesh``'s stacks their own copy: dqskin may write it (local,
    not in Edit Mode, where attributes read as zeros), its old attribute is there, float vectors on points
    for every vertex, and an attribute of the new name, if any, holds the same values."""
    if mesh.library is not None or mesh.override_library is not None or mesh.is_editmode:
        return False
    legacy = mesh.attributes.get(gn_cor.LEGACY_CENTER_ATTRIBUTE)
    if (legacy is None or legacy.domain != "POINT" or legacy.data_type != "FLOAT_VECTOR"
            or len(legacy.data) != len(mesh.vertices)):
        return False
    own = mesh.attributes.get(gn_cor.CENTER_ATTRIBUTE)
    return own is None or (own.domain == "POINT" and own.data_type == "FLOAT_VECTOR"
                           and np.array_equal(read_vectors(own), read_vectors(legacy)))


def upgrade_centres(mesh, outcomes, bind_owns_legacy, holder=False):
    """Copy the centres that trees of an earlier dqskin read from the bind's ``dqskin_cor_center`` of ``mesh``
    (the object's mesh, or with ``holder`` its holder's) into ``gn_cor.CENTER_ATTRIBUTE`` (the caller then makes
    every tree reading it read the copy: ``gn_cor.retarget_centers``), and put the bind's attribute back as it
    is without those stacks: kept where the bind keeps its own there (``bind_owns_legacy``: its record is on the
    mesh), the one a stack replaced put back (``outcomes``: the stacks' records' "attribute"), else removed (it
    was only the stacks'; left, with no record, the engine would take it for the user's). A holder's is only
    the stack's. Call it only where :func:`can_upgrade_centres` says so."""
    legacy_name = gn_cor.LEGACY_CENTER_ATTRIBUTE
    values = read_vectors(mesh.attributes[legacy_name])
    if mesh.attributes.get(gn_cor.CENTER_ATTRIBUTE) is None:
        mesh.attributes.new(gn_cor.CENTER_ATTRIBUTE, "FLOAT_VECTOR", "POINT").data.foreach_set("vector", values)
    if not holder and bind_owns_legacy and "replaced" in outcomes:
        restore_centers(mesh, "replaced")  # (the bind's attribute from before the stack, saved aside)
    elif holder or not bind_owns_legacy:
        mesh.attributes.remove(mesh.attributes[legacy_name])
        saved = mesh.attributes.get(SAVED_CENTER_ATTRIBUTE)
        if saved is not None:
            mesh.attributes.remove(saved)
