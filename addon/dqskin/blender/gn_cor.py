# SPDX-License-Identifier: GPL-3.0-or-later
"""The Centers of Rotation deformer as a Geometry Nodes group, built for one rig.

The group is what ``dqskin.blender.stack`` installs in the Armature modifier's place (one modifier:
:func:`build_cor_slot_group`). It needs nothing of dqskin at render time: a stock
Blender (4.2 or later: Matrix sockets, Object Info's Transform, Separate Transform, Rotation to
Quaternion, Index Switch) evaluates it from the saved .blend.

Per frame, for every vertex i (float32, as Geometry Nodes computes):

* bone j's deform matrix in mesh space, from its helper object ``H_j`` (an Empty that copies the
  bone's world transform) and the armature object ``A``, both read with Object Info in
  Relative space (``S^-1 X`` for the modified object ``S``)::

      M_j = (S^-1 H_j) · R_j^-1 · (S^-1 A)^-1      (R_j = bone.matrix_local, a constant)

  which is the Armature modifier's ``S^-1 A · P_j R_j^-1 · A^-1 S``;
* per bone (fields over the bone table: a hidden mesh with a point per bone holding R_j and R_j^-1,
  evaluated on its few points once a frame), Blender's ``mat4_to_dquat`` as ``dqskin.core.dquat.bone_dual_quats``
  computes it, in the armature's space: ``baseRS_j = (S^-1 A)^-1 (S^-1 H_j)`` (the pose bone's matrix)
  orthonormalised keeping its Y axis (``y = unit(Y)``, ``z = unit(X x y)``, ``x = y x z``; the identity
  where that gives no frame, a bone scaled to zero) is ``baseR_j``; ``q_j`` is the rotation of
  ``baseR_j B_j^-1`` (B_j = R_j, the rest matrix) with w >= 0 (Blender's canonical sign), and
  ``S_j = B_j baseR_j^-1 baseRS_j B_j^-1`` its scale matrix (the identity, to float32 rounding, for a
  bone without scale: the tree takes this branch for every bone, Blender only for scaled ones);
* the weights ``w_ij``: the bind's influence slots, copied into point attributes (below);
* ``q_i = normalize(sum_j s_ij w_ij q_j)`` with ``s_ij = -1`` when ``q_j`` points away from the
  running sum (dot < 0), in slot order (see the hemisphere note below);
* ``v' = T R(q_i) S_i T^-1 (v - p*_i) + sum_j w_ij M_j p*_i / sum_j w_ij``, ``S_i = sum_j w_ij S_j /
  sum_j w_ij``, T the 3x3 part of ``S^-1 A`` (mesh space from armature space), p*_i the rest centre read
  from the point attribute ``dqskin_cor_stack_center`` (of the mesh itself, or of a helper mesh when the
  character's mesh is linked and cannot hold attributes; the stack's own copy, not the centres that
  ``dqskin.blender.cor`` keeps for the bind, which other tools rewrite; a tree made before read those,
  ``LEGACY_CENTER_ATTRIBUTE``, and keeps reading them): ``dqskin.core.cor.cor``'s formula, which
  dqskin's Skinner evaluates in the armature's space where the mesh object is not rigid relative to
  it (and in mesh space otherwise, the same result);
* vertices whose weights sum to <= 1e-4 keep their position (as the Armature modifier).

:func:`build_cor_slot_group` reads the bind's k influence slots as point attributes
``dqskin_cor_bone_s`` / ``dqskin_cor_weight_s`` and picks each slot's bone quaternion and matrix with an
Sample Index from the bone table, whose points carry the per-bone terms of the frame (stored there by the
tree). Building a tree costs in proportion to its size per change, so no tree grows with the bones: the
per-bone computation is fields over the table (not forty nodes a bone), and the helpers' Object Info nodes
sit in bone groups of at most :data:`BONE_GROUP_SIZE` (node groups named after the tree, removed with it).
Rigify's human (668 joints, 10 slots) is a tree of 365 nodes over 11 bone groups and applies in about 2 s
(12 s with the Object Infos in the tree itself, minutes with the per-bone nodes):

* **Influences:** k slots, k = the bind's largest number of influences per vertex (any number, no
  top-4 truncation); O(vertices x k) per frame. The centres' LBS is in the tree (Transform Point per
  slot), so it is one modifier.
* **Hemisphere sign:** Blender's and dqskin's numpy rule exactly: per vertex, in slot order, a bone
  quaternion (w >= 0) whose dot with the running sum is negative is negated.
* **Weights:** a copy made at Apply; while dqskin is installed, ``dqskin.blender.stack`` rewrites it
  after every weight edit (:func:`dqskin.blender.stack_refresh.refresh_weights`). Without the add-on the copy
  saved with the .blend is used: it renders what was last painted with dqskin installed.
* **Bone scale:** as the numpy core (uniform, non-uniform, shear, zero): per slot the offset
  ``v - p*`` goes through the bone's ``S_j T^-1`` (sampled from the bone table, and a Transform
  Direction) into the weighted sum ``S_i T^-1 (v - p*)``; a bone scaled to zero has ``S_j = 0`` and the
  identity ``baseR_j``, so the vertices it owns alone collapse onto its head as in LBS, and nothing is
  NaN. That sum costs k matrix products per vertex, so it is lazy: a single boolean "some bone's S_j is
  not the identity this frame" (over the bone table's points, ``sum_a |S_j e_a - e_a|`` per point, Attribute
  Statistic's max > ``SCALE_EPSILON``) drives a Switch, which evaluates only the branch it picks;
  on a frame without scale the offset is just ``T^-1 (v - p*)``. Not reproduced: a bone whose
  orthonormalisation degenerates while its Y axis survives (its X axis scaled to zero or sheared onto
  Y): the core takes Blender's quaternion of the degenerate frame there, the tree the identity.
* **B-Bone segments:** virtual bones (``dqskin.blender.stack``): one "bone" per B-Bone segment joint,
  read from a helper that follows the joint (Copy Transforms with Follow B-Bone at head/tail = joint / S
  gives exactly ``PoseBone.bbone_segment_matrix``), with ``R_j = matrix_local @ rest joint`` (inverted
  as a general affine: a rest B-Bone may carry scale); the weight split between the two joints around a
  vertex is made at Apply, so the tree does not change shape.
"""
__all__ = ("CENTER_ATTRIBUTE", "LEGACY_CENTER_ATTRIBUTE", "build_cor_slot_group", "refill_cor_slot_group",
           "retarget_centers",
           "slot_attributes", "MIN_VERSION", "group_inputs", "bone_groups", "missing_bone_groups", "remove_tree",
           "BONE_GROUP_SIZE")

CENTER_ATTRIBUTE = "dqskin_cor_stack_center"  # the rest centres the tree reads (the stack's copy)
LEGACY_CENTER_ATTRIBUTE = "dqskin_cor_center"  # what trees read before: the bind's kept centres (dqskin.blender.cor)
SLOT_BONE_ATTRIBUTE = "dqskin_cor_bone"  # + "_s": the per-slot bone index (int)
SLOT_WEIGHT_ATTRIBUTE = "dqskin_cor_weight"  # + "_s": and weight (float), both point attributes
MIN_VERSION = (4, 2, 0)
SCALE_EPSILON = 2e-6  # a bone whose scale matrix is this near the identity (sum of column errors) is unscaled
WEIGHT_EPSILON = 1e-4  # total weight at or below which a vertex keeps its position (armature_deform.cc)


class _Builder:
    """Small helpers around node creation; every link made by socket, never by position guesses."""

    # Every change to a node tree through the API (a node, a link, a property, a location) costs time
    # in proportion to the tree's size, so building costs O(size^2): no cosmetic locations (the tree is
    # generated, not read), and links without the socket-limit check (each goes to a fresh input).

    def __init__(self, tree):
        self.tree = tree

    def node(self, kind, **props):
        node = self.tree.nodes.new(kind)
        for key, value in props.items():
            setattr(node, key, value)
        return node

    def link(self, out_socket, in_socket):
        self.tree.links.new(out_socket, in_socket, verify_limits=False)

    def math(self, operation, a, b=None, c=None):
        node = self.node("ShaderNodeMath", operation=operation)
        self._feed(node.inputs[0], a)
        if b is not None:
            self._feed(node.inputs[1], b)
        if c is not None:
            self._feed(node.inputs[2], c)
        return node.outputs[0]

    def vmath(self, operation, a, b=None, c=None, scale=None):
        node = self.node("ShaderNodeVectorMath", operation=operation)
        self._feed(node.inputs[0], a)
        if b is not None:
            self._feed(node.inputs[1], b)
        if c is not None:
            self._feed(node.inputs[2], c)
        if scale is not None:
            self._feed(node.inputs["Scale"], scale)
        return node.outputs["Value" if operation in ("DOT_PRODUCT", "LENGTH") else "Vector"]

    def _feed(self, socket, value):
        if hasattr(value, "links") and hasattr(value, "node"):  # an output socket
            self.link(value, socket)
        else:
            socket.default_value = value

    def matmul(self, a, b):
        node = self.node("FunctionNodeMatrixMultiply")
        self.link(a, node.inputs[0])
        self.link(b, node.inputs[1])
        return node.outputs[0]

    def constant_matrix(self, matrix):
        """A Combine Matrix node holding ``matrix`` (4x4 nested rows)."""
        node = self.node("FunctionNodeCombineMatrix")
        for col in range(4):
            for row in range(4):
                node.inputs[col * 4 + row].default_value = float(matrix[row][col])
        return node.outputs[0]

    def transform_direction(self, matrix, direction):
        node = self.node("FunctionNodeTransformDirection")
        self._feed(node.inputs["Direction"], direction)
        self.link(matrix, node.inputs["Transform"])
        return node.outputs[0]

    def object_transform(self, obj):
        node = self.node("GeometryNodeObjectInfo", transform_space="RELATIVE")
        node.inputs["Object"].default_value = obj
        return node.outputs["Transform"]


def _new_socket(tree, name, in_out, socket_type):
    return tree.interface.new_socket(name=name, in_out=in_out, socket_type=socket_type)


def group_inputs(tree):
    """{name: identifier} of the group's inputs (for setting a modifier's inputs)."""
    return {item.name: item.identifier for item in tree.interface.items_tree
            if getattr(item, "in_out", None) == "INPUT"}


def _interface(tree):
    _new_socket(tree, "Geometry", "INPUT", "NodeSocketGeometry")
    _new_socket(tree, "Centers From Object", "INPUT", "NodeSocketBool")
    _new_socket(tree, "Centers", "INPUT", "NodeSocketObject")
    _new_socket(tree, "Geometry", "OUTPUT", "NodeSocketGeometry")
    b = _Builder(tree)
    return b, b.node("NodeGroupInput"), b.node("NodeGroupOutput")


def _point_field(b, group_in, name, data_type):
    """The point attribute ``name`` of the mesh, or of the "Centers" object when "Centers From Object"
    is on (a linked mesh cannot hold attributes; its helper mesh holds them, read by index)."""
    own = b.node("GeometryNodeInputNamedAttribute", data_type=data_type)
    own.inputs["Name"].default_value = name
    info = b.node("GeometryNodeObjectInfo", transform_space="ORIGINAL")
    b.link(group_in.outputs["Centers"], info.inputs["Object"])
    other = b.node("GeometryNodeInputNamedAttribute", data_type=data_type)
    other.inputs["Name"].default_value = name
    sample = b.node("GeometryNodeSampleIndex", data_type=data_type, domain="POINT")
    b.link(info.outputs["Geometry"], sample.inputs["Geometry"])
    b.link(other.outputs["Attribute"], sample.inputs["Value"])
    b.link(b.node("GeometryNodeInputIndex").outputs[0], sample.inputs["Index"])
    pick = b.node("GeometryNodeSwitch", input_type={"FLOAT_VECTOR": "VECTOR", "INT": "INT"}.get(data_type, data_type))
    b.link(group_in.outputs["Centers From Object"], pick.inputs["Switch"])
    b.link(own.outputs["Attribute"], pick.inputs["False"])
    b.link(sample.outputs["Value"], pick.inputs["True"])
    return pick.outputs["Output"]


#: Per-bone point attributes of the bone table (a mesh with a point per bone, ``dqskin.blender.stack``):
#: the rest matrix R_j and its inverse, written at Apply (4x4, column-major as Blender stores them) ...
REST_ATTRIBUTE = "dqskin_rest"
REST_BACK_ATTRIBUTE = "dqskin_rest_back"
#: ... and what the tree stores on its evaluated copy each frame (the per-bone terms, below).
_TERMS = (("dqskin_m", "FLOAT4X4"), ("dqskin_qv", "FLOAT_VECTOR"), ("dqskin_qw", "FLOAT"),
          ("dqskin_scale", "FLOAT4X4"), ("dqskin_to_arm", "FLOAT4X4"))


def _fill_bone_table(mesh, bones):
    """Make ``mesh`` the bone table of ``bones``: a point per bone with the point attributes R_j
    (``dqskin_rest``) and R_j^-1 (``dqskin_rest_back``)."""
    import numpy as np

    rests = np.array([rest for _name, rest in bones], dtype=np.float64).reshape(-1, 4, 4)
    if len(mesh.vertices) != len(rests):
        mesh.clear_geometry()
        mesh.vertices.add(len(rests))
    for name, values in ((REST_ATTRIBUTE, rests), (REST_BACK_ATTRIBUTE, np.linalg.inv(rests))):
        attr = mesh.attributes.get(name) or mesh.attributes.new(name, "FLOAT4X4", "POINT")
        attr.data.foreach_set("value", np.ascontiguousarray(values.transpose(0, 2, 1), dtype=np.float32).ravel())
    mesh.update()


def _named(b, name, data_type):
    node = b.node("GeometryNodeInputNamedAttribute", data_type=data_type)
    node.inputs["Name"].default_value = name
    return node.outputs["Attribute"]


def _bone_terms(b, armature_object, helpers, table, reuse=()):
    """Per deforming bone, as Blender's ``mat4_to_dquat`` (``dqskin.core.dquat``) makes them, as fields over
    the points of the bone table ``table`` (one a bone; its R_j and R_j^-1 are its attributes):

    * ``m``: the mesh-space deform matrix M_j (for the LBS of the centre);
    * the rotation quaternion (vector part, w), w >= 0, of the bone's rigid part in armature space:
      ``baseR · B_j^-1`` with ``baseRS = A^-1 H_j`` (the pose bone's matrix, = D_j B_j) orthonormalised
      keeping its Y axis (the bone's axis), ``baseR`` the identity where that axis has no direction
      (a bone scaled to zero);
    * ``scale``: the bone's scale matrix ``S_j = B_j baseR^-1 baseRS B_j^-1`` (armature space);
    * ``to_arm``: ``S_j · (S^-1 A)^-1``, which takes a mesh-space offset to the armature's space and
      scales it there (the 3x3 part is what Transform Direction applies).

    The scale branch is taken for every bone: for an unscaled bone it gives ``baseR = D_j B_j``, so the
    rigid part is D_j and S_j the identity, to float32 rounding (Blender takes the other branch there).
    Everything per bone is computed once a frame on the table's points and stored there (``_TERMS``);
    a slot reads its bone's with Sample Index. The helpers' transforms come from bone groups
    (:func:`_helper_transforms`; ``reuse``: a rebuilt tree's, filled again in place).
    Returns (table geometry with the terms, arm_rel, arm_back): the armature's Relative transform and
    its inverse.
    """
    arm_rel = b.object_transform(armature_object)
    inverse_arm = b.node("FunctionNodeInvertMatrix")
    b.link(arm_rel, inverse_arm.inputs[0])
    arm_back = inverse_arm.outputs["Matrix"]
    identity = b.constant_matrix([[1.0 if r == c else 0.0 for c in range(4)] for r in range(4)])
    info = b.node("GeometryNodeObjectInfo", transform_space="ORIGINAL")
    info.inputs["Object"].default_value = table
    rest, rest_back = _named(b, REST_ATTRIBUTE, "FLOAT4X4"), _named(b, REST_BACK_ATTRIBUTE, "FLOAT4X4")
    h = _helper_transforms(b, helpers, b.node("GeometryNodeInputIndex").outputs[0], reuse)
    m = b.matmul(b.matmul(h, rest_back), arm_back)
    base_rs = b.matmul(arm_back, h)
    x = b.transform_direction(base_rs, (1.0, 0.0, 0.0))
    y = b.vmath("NORMALIZE", b.transform_direction(base_rs, (0.0, 1.0, 0.0)))
    z = b.vmath("NORMALIZE", b.vmath("CROSS_PRODUCT", x, y))
    x = b.vmath("CROSS_PRODUCT", y, z)
    frame = b.node("FunctionNodeCombineMatrix")
    for col, axis in enumerate((x, y, z)):
        sep = b.node("ShaderNodeSeparateXYZ")
        b.link(axis, sep.inputs[0])
        for row, name in enumerate("XYZ"):
            b.link(sep.outputs[name], frame.inputs[col * 4 + row])
    degenerate = b.math("LESS_THAN", b.vmath("LENGTH", z), 0.5)  # z is a unit vector or zero
    base_r = _index_switch(b, "MATRIX", b.math("SUBTRACT", 1.0, degenerate), [identity, frame.outputs[0]])
    sep = b.node("FunctionNodeSeparateTransform")
    b.link(b.matmul(base_r, rest_back), sep.inputs[0])
    quat = b.node("FunctionNodeRotationToQuaternion")
    b.link(sep.outputs["Rotation"], quat.inputs[0])
    xyz = b.node("ShaderNodeCombineXYZ")
    for axis in "XYZ":
        b.link(quat.outputs[axis], xyz.inputs[axis])
    sign = b.math("SUBTRACT", 1.0, b.math("MULTIPLY", b.math("LESS_THAN", quat.outputs["W"], 0.0), 2.0))
    base_back = b.node("FunctionNodeInvertMatrix")
    b.link(base_r, base_back.inputs[0])
    scale = b.matmul(b.matmul(b.matmul(rest, base_back.outputs["Matrix"]), base_rs), rest_back)
    values = (m, b.vmath("SCALE", xyz.outputs[0], scale=sign), b.math("MULTIPLY", quat.outputs["W"], sign),
              scale, b.matmul(scale, arm_back))
    geometry = info.outputs["Geometry"]
    for (name, data_type), value in zip(_TERMS, values):
        store = b.node("GeometryNodeStoreNamedAttribute", data_type=data_type, domain="POINT")
        b.link(geometry, store.inputs["Geometry"])
        store.inputs["Name"].default_value = name
        b.link(value, store.inputs["Value"])
        geometry = store.outputs["Geometry"]
    return geometry, arm_rel, arm_back


#: Helpers per bone group: the helpers' Object Info nodes sit in node groups of at most this many, each
#: picking its helper's transform with its own Index Switch, so no tree grows with the bones (a change to a
#: tree costs in proportion to its size: 669 Object Info nodes in one tree took 4.5 s to add, in groups of
#: 64 0.3 s).
BONE_GROUP_SIZE = 64


def bone_groups(tree):
    """The bone groups (node groups of helper transforms, :func:`_helper_transforms`) that ``tree`` uses,
    in bone order: they belong to the tree, and go with it."""
    nodes = sorted((n for n in tree.nodes if n.bl_idname == "GeometryNodeGroup" and n.get(_BONE_GROUP_TAG) is not None),
                   key=lambda n: n[_BONE_GROUP_TAG])
    return [n.node_tree for n in nodes if n.node_tree is not None]


def missing_bone_groups(tree, helper_count):
    """What is gone of ``tree``'s bone groups ("bone group N", a node group deleted by hand) for its
    ``helper_count`` helpers; [] for a tree that reads its helpers itself (made before bone groups)."""
    bases = {n[_BONE_GROUP_TAG] for n in tree.nodes if n.bl_idname == "GeometryNodeGroup"
             and n.get(_BONE_GROUP_TAG) is not None and n.node_tree is not None}
    if not bases and any(n.bl_idname == "GeometryNodeObjectInfo" and n.inputs["Object"].default_value is not None
                         and n.inputs["Object"].default_value.type == "EMPTY" for n in tree.nodes):
        return []
    return [f"bone group {base // BONE_GROUP_SIZE}" for base in range(0, helper_count, BONE_GROUP_SIZE)
            if base not in bases]


_BONE_GROUP_TAG = "dqskin_bone_group"  # on a tree's group node of a bone group: the first bone's position


def _fill_bone_group(group, helpers, base):
    """Make ``group`` output the Relative transform of ``helpers[Index - base]`` (Index: an int field)."""
    group.nodes.clear()
    group.interface.clear()
    _new_socket(group, "Index", "INPUT", "NodeSocketInt")
    _new_socket(group, "Transform", "OUTPUT", "NodeSocketMatrix")
    b = _Builder(group)
    group_in, group_out = b.node("NodeGroupInput"), b.node("NodeGroupOutput")
    transforms = [b.object_transform(helper) for helper in helpers]
    if len(transforms) == 1:  # an Index Switch needs two items: repeat the only bone
        transforms *= 2
    local = b.math("SUBTRACT", group_in.outputs["Index"], float(base)) if base else group_in.outputs["Index"]
    b.link(_index_switch(b, "MATRIX", local, transforms), group_out.inputs["Transform"])


def _helper_transforms(b, helpers, index, reuse=()):
    """The Relative transform of ``helpers[index]`` (``index`` an int field) in the tree of ``b``: one group
    node per :data:`BONE_GROUP_SIZE` helpers (bone groups, named after the tree), and an Index Switch on
    ``floor(index / BONE_GROUP_SIZE)`` when there are several. ``reuse``: bone groups to fill again in
    place (a rebuilt tree's), in order (:func:`refill_cor_slot_group` removes those left over)."""
    import bpy

    outputs, reuse = [], list(reuse)
    for number, base in enumerate(range(0, len(helpers), BONE_GROUP_SIZE)):
        group = reuse.pop(0) if reuse else bpy.data.node_groups.new(f"{b.tree.name} bones {number}", "GeometryNodeTree")
        _fill_bone_group(group, helpers[base : base + BONE_GROUP_SIZE], base)
        node = b.node("GeometryNodeGroup")
        node.node_tree = group
        node[_BONE_GROUP_TAG] = base
        b.link(index, node.inputs["Index"])
        outputs.append(node.outputs["Transform"])
    if len(outputs) == 1:
        return outputs[0]
    return _index_switch(b, "MATRIX", b.math("FLOOR", b.math("DIVIDE", index, float(BONE_GROUP_SIZE))), outputs)


def retarget_centers(tree, old, new):
    """Make ``tree`` (a CoR tree of :func:`build_cor_slot_group`) read its centres from the point attribute
    ``new`` where it read ``old``; returns how many Named Attribute nodes changed (0: it did not read ``old``)."""
    changed = 0
    for node in tree.nodes:
        if node.bl_idname == "GeometryNodeInputNamedAttribute" and node.inputs["Name"].default_value == old:
            node.inputs["Name"].default_value = new
            changed += 1
    return changed


def remove_tree(tree):
    """Remove ``tree`` (a CoR tree nothing uses) and its bone groups that nothing else uses."""
    import bpy

    groups = bone_groups(tree)
    bpy.data.node_groups.remove(tree)
    _remove_unused(groups)


def _remove_unused(groups):
    """Remove the local node groups of ``groups`` that nothing uses."""
    import bpy

    for group in groups:
        if group.users == 0 and group.library is None:
            bpy.data.node_groups.remove(group)


def _term(b, table, name, index):
    """The bone term ``name`` (of ``_TERMS``) of the bone at ``index`` (a field on the mesh)."""
    data_type = dict(_TERMS)[name]
    sample = b.node("GeometryNodeSampleIndex", data_type=data_type, domain="POINT")
    b.link(table, sample.inputs["Geometry"])
    b.link(_named(b, name, data_type), sample.inputs["Value"])
    b.link(index, sample.inputs["Index"])
    return sample.outputs["Value"]


def _any_scaled(b, table):
    """A single boolean: some bone's scale matrix is not the identity (max over the bones of
    sum_a |S_j e_a - e_a| > SCALE_EPSILON), over the bone table's points with Attribute Statistic."""
    per_point = _named(b, "dqskin_scale", "FLOAT4X4")
    deviation = None
    for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
        off = b.vmath("LENGTH", b.vmath("SUBTRACT", b.transform_direction(per_point, axis), axis))
        deviation = off if deviation is None else b.math("ADD", deviation, off)
    stat = b.node("GeometryNodeAttributeStatistic", data_type="FLOAT", domain="POINT")
    b.link(table, stat.inputs["Geometry"])
    b.link(deviation, stat.inputs["Attribute"])
    return b.math("GREATER_THAN", stat.outputs["Max"], SCALE_EPSILON)


def _index_switch(b, data_type, index, values):
    node = b.node("GeometryNodeIndexSwitch", data_type=data_type)
    while len(node.index_switch_items) < len(values):
        node.index_switch_items.new()
    b.link(index, node.inputs["Index"])
    for i, value in enumerate(values):
        b.link(value, node.inputs[i + 1])
    return node.outputs[0]


def slot_attributes(k):
    """Names of the per-slot point attributes: (bone index, weight) per slot."""
    return [(f"{SLOT_BONE_ATTRIBUTE}_{s}", f"{SLOT_WEIGHT_ATTRIBUTE}_{s}") for s in range(k)]


def build_cor_slot_group(name, armature_object, bones, helpers, k, from_object=False, table=None,
                         center_attribute=CENTER_ATTRIBUTE):
    """A new GeometryNodeTree ``name``: CoR over ``k`` influence slots, in one tree.

    Per vertex and slot s it reads the point attributes ``dqskin_cor_bone_s`` (int: the bone's position
    in ``bones``) and ``dqskin_cor_weight_s``; the bone's quaternion and matrices are sampled from the bone
    table by that index, so the cost per frame is O(vertices x k), not O(vertices x bones).
    Hemisphere: Blender's rule, per vertex in slot order (a quaternion pointing away from the running
    sum is negated). ``bones``: sequence of (vertex group name, rest matrix R_j 4x4 nested rows in armature space,
    name of the nearest deforming ancestor or None), in the armature's order; ``helpers``: the helper
    object of each bone (world transform = the pose bone's), same order. Inputs: Geometry, "Centers
    From Object" (bool), "Centers" (object holding the attributes, used when the bool is on).
    ``from_object``: the attributes are read from the "Centers" object only (a linked mesh), else
    from the mesh only (fewer nodes per evaluation than a switch between both). ``table``: the bone table,
    a mesh object (its mesh is made a point per bone with R_j and R_j^-1 here; it must stay in the file).
    ``center_attribute``: the point attribute of the rest centres.
    """
    import bpy

    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    try:
        _fill_slots(tree, armature_object, bones, helpers, k, from_object, table, center_attribute)
    except Exception:
        remove_tree(tree)
        raise
    return tree


def refill_cor_slot_group(tree, armature_object, bones, helpers, k, from_object=False, table=None,
                          center_attribute=CENTER_ATTRIBUTE):
    """Rebuild ``tree`` (made by :func:`build_cor_slot_group`) in place for ``k`` slots: the modifiers
    using it keep it (a weight edit that gave a vertex more influences than the tree has slots).
    ``center_attribute``: the one the tree read (an older tree's is ``LEGACY_CENTER_ATTRIBUTE``)."""
    groups = bone_groups(tree)  # (filled again in place: their helpers are the tree's)
    tree.nodes.clear()
    tree.interface.clear()
    try:
        _fill_slots(tree, armature_object, bones, helpers, k, from_object, table, center_attribute, reuse=groups)
    finally:  # (fewer groups, a tree without bones, or a failed rebuild, leaves none of them unused)
        _remove_unused(groups)


def _fill_slots(tree, armature_object, bones, helpers, k, from_object, table, center_attribute, reuse=()):
    b, group_in, group_out = _interface(tree)
    if not bones or k < 1:
        b.link(group_in.outputs["Geometry"], group_out.inputs["Geometry"])
        return
    if table is None or table.type != "MESH" or len(helpers) != len(bones):
        raise ValueError("the CoR tree needs its bone table (a mesh object) and a helper per bone")
    _fill_bone_table(table.data, bones)  # (the tree and its table are made together)
    terms, arm_rel, arm_back = _bone_terms(b, armature_object, helpers, table, reuse)

    def field(name, data_type):
        if from_object:
            return _point_field(b, group_in, name, data_type)
        node = b.node("GeometryNodeInputNamedAttribute", data_type=data_type)
        node.inputs["Name"].default_value = name
        return node.outputs["Attribute"]

    center = field(center_attribute, "FLOAT_VECTOR")
    offset = b.vmath("SUBTRACT", b.node("GeometryNodeInputPosition").outputs[0], center)
    sum_v = sum_w = trans = total = scaled = None
    for bone_name, weight_name in slot_attributes(k):
        index = field(bone_name, "INT")
        w = field(weight_name, "FLOAT")
        part = b.vmath("SCALE", b.transform_direction(_term(b, terms, "dqskin_to_arm", index), offset), scale=w)
        scaled = part if scaled is None else b.vmath("ADD", scaled, part)
        qv = _term(b, terms, "dqskin_qv", index)
        qw = _term(b, terms, "dqskin_qw", index)
        moved = b.node("FunctionNodeTransformPoint")
        b.link(center, moved.inputs["Vector"])
        b.link(_term(b, terms, "dqskin_m", index), moved.inputs["Transform"])
        weighted_centre = b.vmath("SCALE", moved.outputs[0], scale=w)
        if sum_v is None:
            sum_v, sum_w, trans, total = b.vmath("SCALE", qv, scale=w), b.math("MULTIPLY", qw, w), weighted_centre, w
            continue
        trans = b.vmath("ADD", trans, weighted_centre)
        total = b.math("ADD", total, w)
        dot = b.math("ADD", b.vmath("DOT_PRODUCT", sum_v, qv), b.math("MULTIPLY", sum_w, qw))
        signed = b.math("MULTIPLY", w, b.math("SUBTRACT", 1.0, b.math("MULTIPLY", b.math("LESS_THAN", dot, 0.0), 2.0)))
        sum_v = b.vmath("ADD", sum_v, b.vmath("SCALE", qv, scale=signed))
        sum_w = b.math("ADD", sum_w, b.math("MULTIPLY", qw, signed))
    length = b.math("SQRT", b.math("ADD", b.vmath("DOT_PRODUCT", sum_v, sum_v), b.math("MULTIPLY", sum_w, sum_w)))
    inv_len = b.math("DIVIDE", 1.0, b.math("MAXIMUM", length, 1e-30))
    to_rot = b.node("FunctionNodeQuaternionToRotation")
    b.link(b.math("MULTIPLY", sum_w, inv_len), to_rot.inputs["W"])
    sep_v = b.node("ShaderNodeSeparateXYZ")
    b.link(b.vmath("SCALE", sum_v, scale=inv_len), sep_v.inputs[0])
    for axis in "XYZ":
        b.link(sep_v.outputs[axis], to_rot.inputs[axis])
    inv_total = b.math("DIVIDE", 1.0, b.math("MAXIMUM", total, WEIGHT_EPSILON))
    # S_i (v - p*) in the armature's space: the weighted sum over the slots only when a bone is scaled
    # this frame (a Switch on a single value evaluates only the branch it picks), else just the offset.
    lazy = b.node("GeometryNodeSwitch", input_type="VECTOR")
    b.link(_any_scaled(b, terms), lazy.inputs["Switch"])
    b.link(b.transform_direction(arm_back, offset), lazy.inputs["False"])
    b.link(b.vmath("SCALE", scaled, scale=inv_total), lazy.inputs["True"])
    rotate = b.node("FunctionNodeRotateVector")
    b.link(lazy.outputs["Output"], rotate.inputs["Vector"])
    b.link(to_rot.outputs[0], rotate.inputs["Rotation"])
    lbs_center = b.vmath("SCALE", trans, scale=inv_total)
    set_pos = b.node("GeometryNodeSetPosition")
    b.link(group_in.outputs["Geometry"], set_pos.inputs["Geometry"])
    b.link(b.math("GREATER_THAN", total, WEIGHT_EPSILON), set_pos.inputs["Selection"])
    b.link(b.vmath("ADD", b.transform_direction(arm_rel, rotate.outputs[0]), lbs_center), set_pos.inputs["Position"])
    b.link(set_pos.outputs[0], group_out.inputs["Geometry"])
