# SPDX-License-Identifier: GPL-3.0-or-later
"""Test helpers (not collected: the name has no test_ prefix): small rigs, and Blender's own
Armature modifier as the reference.

Every rig is built with real bpy: an armature object, a mesh object with vertex groups and
an Armature modifier. :func:`blender_result` (``skinning.armature_modifier_result``) evaluates the modifier
through the depsgraph with Preserve Volume off ("lbs") or on ("dqs"); :func:`max_error` compares a result with it
relative to the rest mesh's bounding-box diagonal.
"""
import math

import numpy as np

TOLERANCE = 1e-5  # max error / bounding-box diagonal


def link(bpy, obj):
    bpy.context.scene.collection.objects.link(obj)
    return obj


def make_armature(bpy, bones, name="Armature", matrix_world=None):
    """``bones``: list of (name, head, tail, roll, parent_name or None[, use_connect])."""
    data = bpy.data.armatures.new(name)
    obj = link(bpy, bpy.data.objects.new(name, data))
    if matrix_world is not None:
        obj.matrix_world = matrix_world
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    for entry in bones:
        bone_name, head, tail, roll, parent = entry[:5]
        eb = data.edit_bones.new(bone_name)
        eb.head, eb.tail, eb.roll = head, tail, roll
        if parent is not None:
            eb.parent = data.edit_bones[parent]
            eb.use_connect = bool(entry[5]) if len(entry) > 5 else False
    bpy.ops.object.mode_set(mode="OBJECT")
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return obj


def cylinder(radius=0.5, length=2.0, segments=12, rings=9, axis_offset=(0.0, 0.0, 0.0)):
    """Open cylinder along +Y: vertices (rings*segments, 3), quad faces."""
    ys = np.linspace(0.0, length, rings)
    angles = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    verts = np.array(
        [(radius * math.cos(a), y, radius * math.sin(a)) for y in ys for a in angles]
    ) + np.asarray(axis_offset)
    faces = []
    for r in range(rings - 1):
        for s in range(segments):
            a, b = r * segments + s, r * segments + (s + 1) % segments
            faces.append((a, b, b + segments, a + segments))
    return verts, faces


def make_mesh(bpy, verts, faces, name="Mesh", matrix_world=None):
    data = bpy.data.meshes.new(name)
    data.from_pydata([tuple(map(float, v)) for v in verts], [], faces)
    data.update()
    obj = link(bpy, bpy.data.objects.new(name, data))
    if matrix_world is not None:
        obj.matrix_world = matrix_world
    return obj


def add_armature_modifier(mesh_obj, arm_obj, **settings):
    mod = mesh_obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm_obj
    for key, value in settings.items():
        setattr(mod, key, value)
    return mod


def assign_weights(mesh_obj, bone_names, indices, weights):
    """Vertex groups from dense (N, k) arrays; each vertex's entries keep the slot order."""
    groups = {}
    for name in bone_names:
        groups[name] = mesh_obj.vertex_groups.get(name) or mesh_obj.vertex_groups.new(name=name)
    indices = np.asarray(indices)
    weights = np.asarray(weights)
    for slot in range(indices.shape[1]):  # slot-major: entry order per vertex = slot order
        for v in range(indices.shape[0]):
            w = float(weights[v, slot])
            if w > 0:
                groups[bone_names[int(indices[v, slot])]].add([v], w, "REPLACE")


def set_pose(arm_obj, name, quaternion=None, location=None, scale=None):
    pb = arm_obj.pose.bones[name]
    if quaternion is not None:
        pb.rotation_quaternion = quaternion
    if location is not None:
        pb.location = location
    if scale is not None:
        pb.scale = scale


def axis_angle(axis, degrees):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    half = math.radians(degrees) / 2
    return (math.cos(half), *(math.sin(half) * axis))


def armature_modifier(mesh_obj):
    return next(m for m in mesh_obj.modifiers if m.type == "ARMATURE")


def blender_result(bpy, mesh_obj, method):
    """The Armature modifier's output (N, 3) float32 with Preserve Volume per ``method``."""
    from dqskin.blender.skinning import armature_modifier_result

    return armature_modifier_result(mesh_obj, method)


def rest_diagonal(mesh_obj):
    co = np.empty(len(mesh_obj.data.vertices) * 3, dtype=np.float32)
    mesh_obj.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    return float(np.linalg.norm(co.max(axis=0) - co.min(axis=0)))


def max_error(ours, reference, diagonal):
    """Largest vertex distance between ``ours`` and ``reference``, relative to ``diagonal``."""
    assert ours.shape == reference.shape, (ours.shape, reference.shape)
    assert ours.dtype == np.float32
    assert np.isfinite(ours).all()
    return float(np.linalg.norm(ours.astype(np.float64) - reference, axis=1).max() / diagonal)


# --- rigs ---------------------------------------------------------------------------------
def two_bone_cylinder(bpy, segments=12, rings=9, mesh_matrix=None, arm_matrix=None):
    """Cylinder r=0.5 along Y over two bones; weights fade b0 -> b1 over y in [0.5, 1.5].

    The middle ring (y = 1) has weights 0.5 / 0.5. Returns (armature, mesh).
    """
    arm = make_armature(
        bpy,
        [("b0", (0, 0, 0), (0, 1, 0), 0.0, None), ("b1", (0, 1, 0), (0, 2, 0), 0.0, "b0", True)],
        matrix_world=arm_matrix,
    )
    verts, faces = cylinder(segments=segments, rings=rings)
    mesh = make_mesh(bpy, verts, faces, matrix_world=mesh_matrix)
    t = np.clip(verts[:, 1] - 0.5, 0.0, 1.0)
    indices = np.tile(np.array([[0, 1]]), (len(verts), 1))
    weights = np.stack([1.0 - t, t], axis=1)
    assign_weights(mesh, ["b0", "b1"], indices, weights)
    add_armature_modifier(mesh, arm)
    return arm, mesh


def chain(bpy, bone_count=24, segments=8, rings_per_bone=2, auto_weights=False):
    """A chain of ``bone_count`` bones along Y with a cylinder around it.

    Hand weights (each vertex on its bone and its neighbours, in a shuffled order) unless
    ``auto_weights``, which parents with Blender's automatic weights instead.
    """
    length = 0.25
    bones = []
    for i in range(bone_count):
        parent = f"c{i - 1}" if i else None
        bones.append((f"c{i}", (0, i * length, 0), (0, (i + 1) * length, 0), 0.0, parent, bool(i)))
    arm = make_armature(bpy, bones, name="Chain")
    rings = bone_count * rings_per_bone + 1
    verts, faces = cylinder(radius=0.15, length=bone_count * length, segments=segments, rings=rings)
    mesh = make_mesh(bpy, verts, faces, name="ChainMesh")
    names = [b[0] for b in bones]
    if auto_weights:
        bpy.ops.object.select_all(action="DESELECT")
        mesh.select_set(True)
        arm.select_set(True)
        bpy.context.view_layer.objects.active = arm
        result = bpy.ops.object.parent_set(type="ARMATURE_AUTO")
        assert result == {"FINISHED"}, result
    else:
        rng = np.random.default_rng(24)
        pos = verts[:, 1] / length - 0.5
        centre = np.clip(np.rint(pos).astype(int), 0, bone_count - 1)
        idx = np.stack([centre - 1, centre, centre + 1], axis=1)
        valid = (idx >= 0) & (idx < bone_count)
        w = np.where(valid, np.exp(-((idx - pos[:, None]) ** 2) / 0.5), 0.0)
        idx = np.clip(idx, 0, bone_count - 1)
        order = np.argsort(rng.random(idx.shape), axis=1)
        idx = np.take_along_axis(idx, order, 1)
        w = np.take_along_axis(w, order, 1)
        assign_weights(mesh, names, idx, w)
        add_armature_modifier(mesh, arm)
    return arm, mesh
