# SPDX-License-Identifier: GPL-3.0-or-later
"""Per-frame cost of dqskin's skinning against Blender's own Armature modifier, in one process.

For tubes of 10k, 100k and 1M vertices, 4 influences each, on a 16-bone chain:

- ours, kernel:      ``dqskin.core.skinning`` alone (pose already read, result in numpy);
- ours, end to end:  from reading the pose to the positions written into Blender: a
                     ``dqskin.blender.skinning.Skinner`` reads the pose and runs the kernel,
                     ``write_positions`` writes the preview mesh, ``depsgraph.update()`` makes
                     Blender take it (what a live preview costs per frame);
- Blender:           the mesh's Armature modifier (Preserve Volume off for LBS, on for DQS
                     and for our blend) evaluated through the depsgraph after the same pose
                     change (``depsgraph.update()`` then ``obj.evaluated_get(depsgraph)``).

Then, at 200k vertices (``--skin-sizes``), the public call a script makes per frame:
``dqskin.skin(obj)`` with its default weight check (exact: weights re-read only after the depsgraph
reported an edit of the mesh, ``dqskin.blender.freshness``) plus writing the result into a mesh,
against Blender's modifier after the same pose change; and ``weight_check="always"`` (a re-read
per call) for comparison. The issue's goal: default ``skin()`` <= 1.5x Blender at 200k x 4.

Each repetition alternates between two poses so that every frame really re-evaluates, and
times Blender's frame and ours back to back, so that both see the same machine load. The
pose change and the armature's evaluation fall in Blender's column (a 16-bone pose costs
little). Times are medians in ms; ratio = the median over repetitions of ours / Blender
measured back to back. The machine's cores may be shared, so compare ratios from one run, not
numbers across runs.

    .venv/bin/python scripts/bench_skinning.py [--sizes 10000 100000 1000000] [--skin-sizes 200000]
        [--repeat N] [--rigify [VERTICES]]

``--cor SIZES`` (default 100000 1000000; a bare ``--cor`` skips it): the per-frame cost of CoR
against our DQS, kernels alone (``dqskin.core.cor.cor`` on its prepared centres vs
``dqskin.core.skinning.dqs``, float32 as Blender stores positions), on this benchmark's tube with
two weight sets, ``varied`` (8 influences, each bone's falloff modulated around the ring, so no two
vertices share a weight row) and ``auto`` (up to 5 influences, the falloff only, as Blender's
automatic weights give a round tube), each in two poses (``calm``: this benchmark's pose; ``bent``:
0.5 rad at every joint, where bones 4 or more apart turn past 180 degrees relative to each other
and DQS's hemisphere test runs). Calls alternate (cor, dqs, cor, ...) so both see the same load;
ms = median wall time, cpu = median CPU seconds of all threads; the issue's goal: CoR/DQS <= 1.2
at 100k and 1M. The centres are a stand-in (the cost does not depend on their values; one-bone
vertices get p* = p, as the bind gives them): the weighted mean of the vertex's bones' closest
axis points, pulled 30% towards the vertex.

``--rigify`` (a section of its own; ``--sizes`` and ``--skin-sizes`` may be left empty): Rigify's
human rig generated here (706 bones, 160 deforming, 52 B-Bones; 15-50 s) and a body of tubes
around its deforming bones (about VERTICES vertices, default 50000) with envelope weights limited
to 4 per vertex: per frame, ``dqskin.skin(body, method)`` for LBS, DQS and the two-modifier blend stack ("modifier")
against Blender's modifier after the same pose change (tweak bones, which are B-Bone handles,
and B-Bone ease/curve values), plus what the B-Bones add to ours: the joints read per frame and
one re-expansion of the bind (only when the modifier's input changed, e.g. a shape key).
"""
import argparse
import math
import os
import statistics
import sys
import time

import numpy as np

BONES = 16
INFLUENCES = 4
SEGMENTS = 100  # vertices around the tube
LENGTH = 8.0


def build_scene(bpy, n_vertices):
    """A tube of about ``n_vertices`` vertices skinned to a 16-bone chain (4 weights each)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    rings = max(2, n_vertices // SEGMENTS)
    n = rings * SEGMENTS

    # Armature: a chain along +Y.
    arm_data = bpy.data.armatures.new("BenchRig")
    arm = bpy.data.objects.new("BenchRig", arm_data)
    scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    step = LENGTH / BONES
    parent = None
    for b in range(BONES):
        bone = arm_data.edit_bones.new(f"B{b:02d}")
        bone.head = (0.0, b * step, 0.0)
        bone.tail = (0.0, (b + 1) * step, 0.0)
        if parent is not None:
            bone.parent = parent
            bone.use_connect = True
        parent = bone
    bpy.ops.object.mode_set(mode="OBJECT")

    # Mesh: rings of SEGMENTS vertices, quads between rings.
    angles = np.linspace(0.0, 2.0 * np.pi, SEGMENTS, endpoint=False)
    ys = np.linspace(0.0, LENGTH, rings)
    co = np.empty((rings, SEGMENTS, 3), np.float32)
    co[:, :, 0] = 0.3 * np.cos(angles)[None, :]
    co[:, :, 1] = ys[:, None]
    co[:, :, 2] = 0.3 * np.sin(angles)[None, :]
    r, s = np.meshgrid(np.arange(rings - 1), np.arange(SEGMENTS), indexing="ij")
    a = (r * SEGMENTS + s).ravel()
    b_ = (r * SEGMENTS + (s + 1) % SEGMENTS).ravel()
    quads = np.stack([a, b_, b_ + SEGMENTS, a + SEGMENTS], axis=1).astype(np.int32)
    mesh = bpy.data.meshes.new("BenchTube")
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", co.ravel())
    mesh.loops.add(quads.size)
    mesh.loops.foreach_set("vertex_index", quads.ravel())
    mesh.polygons.add(len(quads))
    mesh.polygons.foreach_set("loop_start", np.arange(0, quads.size, 4, dtype=np.int32))
    mesh.update()
    obj = bpy.data.objects.new("BenchTube", mesh)
    scene.collection.objects.link(obj)

    # Weights: 4 consecutive bones around each ring, smooth falloff, not summing to 1.
    y = co[:, 0, 1]
    centre = y / step - 0.5
    first = np.clip(np.floor(centre).astype(int) - 1, 0, BONES - INFLUENCES)
    ring_bones = first[:, None] + np.arange(INFLUENCES)[None, :]
    ring_weights = np.exp(-((ring_bones - centre[:, None]) ** 2) / 0.8)
    levels = 256  # vertex_groups.add takes one weight per call: quantise
    q = np.clip(np.round(ring_weights * (levels - 1)), 1, levels - 1).astype(int)
    vertex_ids = np.arange(n).reshape(rings, SEGMENTS)
    groups = [obj.vertex_groups.new(name=f"B{b:02d}") for b in range(BONES)]
    for slot in range(INFLUENCES):
        for b in range(BONES):
            ring_mask = ring_bones[:, slot] == b
            if not ring_mask.any():
                continue
            for level in np.unique(q[ring_mask, slot]):
                rows = np.flatnonzero(ring_mask & (q[:, slot] == level))
                groups[b].add(vertex_ids[rows].ravel().tolist(), float(level) / (levels - 1), "REPLACE")
    blend_group = obj.vertex_groups.new(name="blend_factor")  # names no bone: ignored by the bind
    for level in range(11):
        rows = np.flatnonzero(np.round(10 * y / LENGTH) == level)
        if len(rows):
            blend_group.add(vertex_ids[rows].ravel().tolist(), level / 10.0, "REPLACE")

    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    for pb in arm.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return scene, arm, obj, mod


def set_pose(arm, phase):
    """A calm pose (bend and twist per bone), slightly different for phase 0 and 1."""
    for i, pb in enumerate(arm.pose.bones):
        bend = math.radians(12.0 + 3.0 * phase) * math.sin(0.7 * i + 0.3)
        twist = math.radians(20.0 + 5.0 * phase)
        # q = bend about X, then twist about the bone's Y axis.
        qb = (math.cos(bend / 2), math.sin(bend / 2), 0.0, 0.0)
        qt = (math.cos(twist / 2), 0.0, math.sin(twist / 2), 0.0)
        w1, x1, y1, z1 = qb
        w2, x2, y2, z2 = qt
        pb.rotation_quaternion = (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        )


def median_ms(samples):
    return 1e3 * statistics.median(samples)


def bench_size(bpy, n_vertices, repeat):
    """Rows (vertices, method, kernel ms, ours ms, Blender ms, ratio, threads) for one mesh size.

    Each timed repetition changes the pose, then times Blender's frame (depsgraph update:
    the armature and the mesh's modifier) and right after it our frame (Skinner.evaluate,
    write_positions into the preview, depsgraph update for the preview), so both see the same
    machine load.
    """
    from dqskin.blender import armature as bridge_armature
    from dqskin.blender import cor as bridge_cor
    from dqskin.blender import skinning as bridge
    from dqskin.core import cor as core_cor
    from dqskin.core import skinning as core

    from dqskin.blender import bind as bridge_bind

    scene, arm, obj, mod = build_scene(bpy, n_vertices)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    n = len(obj.data.vertices)
    # The bind, once per mesh: reading the weights, then the kernels' layout (best of 3).
    read_s, layout_s = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        bound = bridge_bind.read_bind(obj)
        t1 = time.perf_counter()
        core.SkinLayout.from_weights(bound.indices, bound.weights, len(bound.bone_names))
        layout_s.append(time.perf_counter() - t1)
        read_s.append(t1 - t0)
    bind_row = (n, 1e3 * min(read_s), 1e3 * min(layout_s))
    preview = bpy.data.objects.new("BenchPreview", obj.data.copy())  # our result goes here
    scene.collection.objects.link(preview)
    rows = []
    for method in ("lbs", "dqs", "blend", "cor"):
        mod.use_deform_preserve_volume = method != "lbs"  # CoR is timed against Blender's DQS
        skinner = bridge.Skinner(obj, method, blend_group="blend_factor" if method == "blend" else None)
        ours, blender = [], []
        for i in range(repeat + 2):
            set_pose(arm, i % 2)
            t0 = time.perf_counter()
            depsgraph.update()
            obj.evaluated_get(depsgraph)
            t1 = time.perf_counter()
            positions = skinner.evaluate(depsgraph)
            bridge.write_positions(preview.data, positions)
            depsgraph.update()
            preview.evaluated_get(depsgraph)
            t2 = time.perf_counter()
            if i >= 2:  # warm-up frames (first bind, first evaluation) are not counted
                blender.append(t1 - t0)
                ours.append(t2 - t1)

        # Kernel alone, same pose, same layout.
        layout = skinner.layout
        points = bridge.rest_positions(obj, skinner.bind)
        deform, rest = bridge_armature.deform_matrices(arm, obj, skinner.bind.bone_names, depsgraph)
        factor = skinner.bind.group_weight("blend_factor") if method == "blend" else None
        # The centres the Skinner bound (kept in the mesh's dqskin_cor_center: no recomputation here).
        centers = bridge_cor.centers(obj, skinner.bind) if method == "cor" else None
        out = np.empty((n, 3), np.float32)
        kernel = {
            "lbs": lambda: core.lbs(layout, points, deform, out=out),
            "dqs": lambda: core.dqs(layout, points, deform, rest, out=out),
            "blend": lambda: core.blend(layout, points, deform, rest, factor, out=out),
            "cor": lambda: core_cor.cor(layout, points, centers, deform, rest, out=out),
        }[method]
        samples = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            kernel()
            samples.append(time.perf_counter() - t0)
        stats = layout._thread_stats.get(method, {})
        timed = {t: rec for t, rec in stats.items() if t != "calls" and rec[0] > 1}
        threads = min(timed, key=lambda t: timed[t][1]) if timed else 1
        pair_ratio = statistics.median(x / y for x, y in zip(ours, blender))
        rows.append((n, method, median_ms(samples), median_ms(ours), median_ms(blender), pair_ratio, threads))
    return rows, bind_row


def bench_skin_call(bpy, n_vertices, repeat):
    """Rows (vertices, check, ours ms, Blender ms, ratio, reads) for the public ``dqskin.skin()``.

    Per repetition: a pose change; Blender's frame (depsgraph update, the modifier's result);
    then ``dqskin.skin(obj)`` and ``write_positions`` into a copy of the mesh, timed back to
    back. ``reads``: weight reads during the timed frames (0 is the point of the default).
    """
    import dqskin
    from dqskin.blender import bind as bridge_bind
    from dqskin.blender import mesh_io

    scene, arm, obj, mod = build_scene(bpy, n_vertices)
    mod.use_deform_preserve_volume = True
    depsgraph = bpy.context.evaluated_depsgraph_get()
    target = bpy.data.meshes.new("BenchTarget")
    target.vertices.add(len(obj.data.vertices))
    rows = []
    original = bridge_bind.read_raw_weights
    for check in ("auto", "always"):
        reads = []

        def counting(*args, **kwargs):
            reads.append(1)
            return original(*args, **kwargs)

        ours, blender = [], []
        for i in range(repeat + 2):
            if i == 2:
                bridge_bind.read_raw_weights = counting  # count in the timed frames only
            set_pose(arm, i % 2)
            t0 = time.perf_counter()
            depsgraph.update()
            obj.evaluated_get(depsgraph)
            t1 = time.perf_counter()
            positions = dqskin.skin(obj, weight_check=check)
            mesh_io.write_positions(target, positions)
            t2 = time.perf_counter()
            if i >= 2:
                blender.append(t1 - t0)
                ours.append(t2 - t1)
        bridge_bind.read_raw_weights = original
        ratio = statistics.median(x / y for x, y in zip(ours, blender))
        rows.append((len(obj.data.vertices), check, median_ms(ours), median_ms(blender), ratio, len(reads)))
    return rows


def build_rigify(bpy, n_vertices):
    """Rigify's human and a body of tubes around its deforming bones with envelope weights, 4 per
    vertex (fast for a large body; the tests use automatic weights on a small one). Returns (rig, body)."""
    import addon_utils
    import bmesh
    from mathutils import Matrix

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("rigify", default_set=True)
    bpy.ops.object.armature_human_metarig_add()
    if bpy.ops.pose.rigify_generate() != {"FINISHED"}:
        raise SystemExit("bench_skinning.py: Rigify could not generate its rig")
    rig = bpy.context.object
    bones = [b for b in rig.data.bones if b.use_deform and b.length >= 0.03]
    around = 24
    total = sum(b.length for b in bones)
    bm = bmesh.new()
    for bone in bones:
        rings = max(2, round(n_vertices / around * bone.length / total))
        r = max(0.02, min(0.08, bone.length * 0.3))
        for k in range(rings):  # one ring of vertices per step along the bone
            y = bone.length * (k / (rings - 1))
            ring = Matrix.Translation((0, y, 0)) @ Matrix.Rotation(-math.pi / 2, 4, "X")
            bmesh.ops.create_circle(bm, segments=around, radius=r, matrix=rig.matrix_world @ bone.matrix_local @ ring)
    data = bpy.data.meshes.new("BenchBody")
    bm.to_mesh(data)
    bm.free()
    body = bpy.data.objects.new("BenchBody", data)
    bpy.context.scene.collection.objects.link(body)
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.object.select_all(action="DESELECT")
    body.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.parent_set(type="ARMATURE_ENVELOPE")
    # Envelope weights reach up to ~100 bones per vertex; keep the 4 largest, as a production
    # export would (the per-frame cost scales with the influences, here as in Blender).
    bpy.context.view_layer.objects.active = body
    bpy.ops.object.select_all(action="DESELECT")
    body.select_set(True)
    bpy.ops.object.vertex_group_limit_total(group_select_mode="ALL", limit=INFLUENCES)
    bpy.ops.object.vertex_group_normalize_all(lock_active=False)
    return rig, body


def pose_rigify(rig, seed):
    rng = np.random.default_rng(seed)
    for pb in rig.pose.bones:
        if pb.name.startswith("tweak_") or pb.name.endswith("_fk") or "_fk." in pb.name:
            pb.rotation_mode = "QUATERNION"
            axis = rng.normal(size=3)
            angle = math.radians(30) * rng.uniform(0.3, 1.0)
            pb.rotation_quaternion = (math.cos(angle / 2), *(math.sin(angle / 2) * axis / np.linalg.norm(axis)))
        if pb.name.startswith("DEF-") and pb.bone.bbone_segments > 1:
            pb.bbone_easein, pb.bbone_easeout = rng.uniform(-0.5, 1.0, size=2)
            pb.bbone_curveinx = rng.uniform(-0.05, 0.05)


def bench_rigify(bpy, n_vertices, repeat):
    """Rows (vertices, method, ours ms, Blender ms, ratio) and (joints ms, expansion ms, virtual bones)."""
    import dqskin
    from dqskin.blender import armature as bridge_armature
    from dqskin.blender import bbone as bridge_bbone
    from dqskin.blender import mesh_io
    from dqskin.blender import skinning as bridge

    rig, body = build_rigify(bpy, n_vertices)
    first = next(m for m in body.modifiers if m.type == "ARMATURE")
    group = body.vertex_groups.new(name="blend")
    z = bridge.read_positions(body.data)[:, 2]
    group.add(np.flatnonzero(z > np.median(z)).tolist(), 1.0, "REPLACE")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    target = bpy.data.meshes.new("BenchTarget")
    target.vertices.add(len(body.data.vertices))
    rows = []
    for method in ("lbs", "dqs", "modifier"):
        if method == "modifier":  # the blend stack: plain LBS + Preserve Volume, Multi Modifier over 'blend'
            first.use_deform_preserve_volume = False
            stack = body.modifiers.new("DQS", "ARMATURE")
            stack.object, stack.use_deform_preserve_volume = rig, True
            stack.use_multi_modifier, stack.vertex_group = True, "blend"
        else:
            first.use_deform_preserve_volume = method == "dqs"
        ours, blender = [], []
        for i in range(repeat + 2):
            pose_rigify(rig, i % 2)
            t0 = time.perf_counter()
            depsgraph.update()
            body.evaluated_get(depsgraph)
            t1 = time.perf_counter()
            mesh_io.write_positions(target, dqskin.skin(body, method))
            t2 = time.perf_counter()
            if i >= 2:
                blender.append(t1 - t0)
                ours.append(t2 - t1)
        ratio = statistics.median(x / y for x, y in zip(ours, blender))
        rows.append((len(body.data.vertices), method, median_ms(ours), median_ms(blender), ratio))
    skinner = bridge._cached_skinner(body, "dqs", None, "auto")
    virtual = skinner._virtual
    names = skinner.bind.bone_names
    joints, expand = [], []
    rest = bridge.rest_positions(body, skinner.bind)
    premat = bridge_armature.target_to_armature(rig, body, depsgraph)
    for _ in range(3):
        t0 = time.perf_counter()
        bridge_bbone.pose_joints(rig, virtual.rig, names, depsgraph)
        t1 = time.perf_counter()
        virtual._key = None  # force the re-expansion a shape-key change would cause
        virtual.expand(skinner.bind.indices, skinner.bind.weights, rest, premat)
        expand.append(time.perf_counter() - t1)
        joints.append(t1 - t0)
    extra = (1e3 * min(joints), 1e3 * min(expand), virtual.rig.virtual_count, len(virtual.rig.bbones))
    return rows, extra


def print_rigify(bpy, n_vertices, repeat):
    print()
    header = f"{'vertices':>9} {'Rigify human':>22} {'ours ms':>9} {'Blender ms':>11} {'ours/Blender':>13}"
    print(header)
    print("-" * len(header))
    rows, (joints_ms, expand_ms, virtual, bbones) = bench_rigify(bpy, n_vertices, repeat)
    labels = {"lbs": "LBS", "dqs": "DQS", "modifier": "blend stack (modifier)"}
    for n, method, ours, blender, ratio in rows:
        print(f"{n:>9} {labels[method]:>22} {ours:>9.2f} {blender:>11.2f} {ratio:>13.2f}")
    print(f"B-Bones: {bbones} B-Bones as {virtual} virtual bones; joints read per frame {joints_ms:.2f} ms; "
          f"one re-expansion of the bind (a changed input) {expand_ms:.1f} ms (best of 3).")
    print("ours = dqskin.skin(body, method) + write_positions; Blender = depsgraph update after the same pose "
          "change (Rigify's 706-bone pose evaluation included); ratio = median of back-to-back ours/Blender.")


def cor_weights(points, mode):
    """(indices, weights) (N, k) of the tube ``points`` on the 16-bone chain along +Y: each bone's
    influence exp(-(distance to its segment - radius) / f), f = 1.2 and times 1 + 0.3 cos(angle + 0.7 b)
    around the ring for ``mode="varied"``, f = 0.3 for ``auto``; the 8 (``varied``) or 5 (``auto``) largest kept, those
    below 0.025 dropped (Blender's heat weighting drops them too), normalised."""
    step = LENGTH / BONES
    heads = np.arange(BONES) * step
    y = points[:, 1].astype(np.float64)
    radial = np.hypot(points[:, 0], points[:, 2]).astype(np.float64)
    influences, falloff = (8, 1.2) if mode == "varied" else (5, 0.3)
    dense = np.empty((len(points), BONES))
    for b in range(BONES):  # one bone at a time: (N, B) float64 only once
        along = y - np.clip(y, heads[b], heads[b] + step)
        dense[:, b] = np.exp(-(np.hypot(along, radial) - radial) / falloff)
    if mode == "varied":
        angle = np.arctan2(points[:, 2], points[:, 0]).astype(np.float64)
        dense *= 1.0 + 0.3 * np.cos(angle[:, None] + 0.7 * np.arange(BONES)[None, :])
    dense /= dense.sum(axis=1, keepdims=True)
    order = np.argsort(-dense, axis=1, kind="stable")[:, :influences]
    w = np.take_along_axis(dense, order, axis=1)
    w[w < 0.025] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    return order.astype(np.int32), w.astype(np.float32)


def chain_pose(pose):
    """(deform, rest) (16, 4, 4) of the chain along +Y: ``calm`` as :func:`set_pose` (phase 0),
    ``bent`` 0.5 rad about Z at every joint."""
    step = LENGTH / BONES
    rest = np.zeros((BONES, 4, 4))
    rest[:, :3, :3] = np.eye(3)
    rest[:, 1, 3] = np.arange(BONES) * step
    rest[:, 3, 3] = 1.0
    deform = np.empty((BONES, 4, 4))
    world = np.eye(4)
    for i in range(BONES):
        if pose == "calm":
            bend, twist = math.radians(12.0) * math.sin(0.7 * i + 0.3), math.radians(20.0)
            cb, sb, ct, st = math.cos(bend), math.sin(bend), math.cos(twist), math.sin(twist)
            rot = np.array([[1, 0, 0], [0, cb, -sb], [0, sb, cb]]) @ np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
        else:
            c, s_ = math.cos(0.5), math.sin(0.5)
            rot = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
        joint = rest[i, :3, 3]
        local = np.eye(4)
        local[:3, :3] = rot
        local[:3, 3] = joint - rot @ joint
        world = world @ local
        deform[i] = world
    return deform, rest


def bench_cor(sizes, repeat, out=print):
    """Print CoR against our DQS per frame, kernels alone (see the module docstring); returns the rows
    (vertices, weights, influences, pose, dqs ms, cor ms, ratio, cpu ratio)."""
    from dqskin.core import cor as core_cor
    from dqskin.core import skinning as core
    from dqskin.core.dquat import bone_dual_quats

    out(f"CoR vs our DQS per frame, kernels alone, float32; calls interleaved; load average {os.getloadavg()[0]:.1f}")
    header = (f"{'vertices':>9} {'weights':>8} {'infl':>5} {'pose':>5} {'DQS ms':>8} {'CoR ms':>8} {'CoR/DQS':>8} "
              f"{'cpu DQS s':>10} {'cpu CoR s':>10} {'cpu ratio':>10} {'flip chunks':>12}")
    out(header)
    out("-" * len(header))
    rows = []
    for size in sizes:
        rings = max(2, size // SEGMENTS)
        angles = np.linspace(0.0, 2.0 * np.pi, SEGMENTS, endpoint=False)
        co = np.empty((rings, SEGMENTS, 3), np.float32)
        co[:, :, 0] = 0.3 * np.cos(angles)[None, :]
        co[:, :, 1] = np.linspace(0.0, LENGTH, rings)[:, None]
        co[:, :, 2] = 0.3 * np.sin(angles)[None, :]
        points = co.reshape(-1, 3)
        n = len(points)
        for mode in ("varied", "auto"):
            idx, w = cor_weights(points, mode)
            layout = core.SkinLayout.from_weights(idx, w, BONES)
            step = LENGTH / BONES
            axis = np.clip(points[:, 1][:, None], np.arange(BONES) * step, np.arange(BONES) * step + step)
            mean_y = (np.take_along_axis(axis, idx, axis=1) * w).sum(axis=1)
            centers = 0.3 * points
            centers[:, 1] += 0.7 * mean_y
            single = (w > 0).sum(axis=1) == 1
            centers[single] = points[single]
            prepared = core_cor.prepare_centers(layout, centers.astype(np.float32))
            out_pts = np.empty((n, 3), np.float32)
            for pose in ("calm", "bent"):
                deform, rest = chain_pose(pose)
                calls = {
                    "dqs": lambda: core.dqs(layout, points, deform, rest, out=out_pts),
                    "cor": lambda: core_cor.cor(layout, points, prepared, deform, rest, out=out_pts),
                }
                for fn in calls.values():  # warm-up: workspaces, the thread chooser's trials
                    for _ in range(3):
                        fn()
                wall = {k: [] for k in calls}
                cpu = {k: [] for k in calls}
                for _ in range(repeat):
                    for key, fn in calls.items():
                        t0, c0 = time.perf_counter(), time.process_time()
                        fn()
                        wall[key].append(time.perf_counter() - t0)
                        cpu[key].append(time.process_time() - c0)
                dqs_ms, cor_ms = median_ms(wall["dqs"]), median_ms(wall["cor"])
                cpu_dqs, cpu_cor = statistics.median(cpu["dqs"]), statistics.median(cpu["cor"])
                flips = int(layout._flip_chunks(bone_dual_quats(deform, rest).quat).sum())
                infl = int((w > 0).sum(axis=1).max())
                row = (n, mode, infl, pose, dqs_ms, cor_ms, cor_ms / dqs_ms, cpu_cor / cpu_dqs)
                rows.append(row)
                out(f"{n:>9} {mode:>8} {infl:>5} {pose:>5} {dqs_ms:>8.2f} {cor_ms:>8.2f} {cor_ms / dqs_ms:>8.2f} "
                    f"{cpu_dqs:>10.4f} {cpu_cor:>10.4f} {cpu_cor / cpu_dqs:>10.2f} {flips:>5}/{len(layout._chunks):<6}")
                sys.stdout.flush()
    out("ms: median wall time per frame; cpu: median CPU seconds of all threads per frame (steadier on a shared "
        "machine); CoR on core.cor.prepare_centers(layout, centres), as the Skinner passes them.")
    return rows


def _frame_seconds(arm, set_pose, depsgraph, obj, repeat, start):
    """Per-frame evaluation times of ``obj`` (two warm-up frames dropped), alternating poses."""
    samples = []
    for i in range(repeat + 2):
        set_pose(arm, (start + i) % 2)
        t0 = time.perf_counter()
        depsgraph.update()
        obj.evaluated_get(depsgraph)
        if i >= 2:
            samples.append(time.perf_counter() - t0)
    return samples


def _stack_poses():
    """The two poses of the stack table: ``set_pose`` with every bone at scale 1 ("rotations"), and the
    same with every fourth bone stretched along its length, 1.1 / 1.15 by phase ("+ scale", as Rigify's
    stretch does): the CoR deformer's scale term runs only on frames where a bone is scaled."""

    def rotations(arm, phase):
        set_pose(arm, phase)
        for pb in arm.pose.bones:
            pb.scale = (1.0, 1.0, 1.0)

    def stretched(arm, phase):
        set_pose(arm, phase)
        for i, pb in enumerate(arm.pose.bones):
            pb.scale = (1.0, 1.1 + 0.05 * phase, 1.0) if i % 4 == 0 else (1.0, 1.0, 1.0)

    return {"rotations": rotations, "+ scale": stretched}


def bench_stack(bpy, sizes, repeat, out=print, rounds=3):
    """Print the CoR deformer's cost per frame in the stack against Blender's own DQS (Armature modifier,
    Preserve Volume) and dqskin's numpy CoR (``dqskin.core.cor.cor``); returns the rows.

    The tube is this benchmark's (``build_scene``, ``set_pose``), as in every table, in two poses
    (:func:`_stack_poses`: rotations only, and with every fourth bone stretched). Columns per pose:
    Blender DQS ms, the CoR deformer's ms and its ratio to that DQS; then numpy CoR ms (rotations pose).
    Medians of ``rounds`` x ``repeat`` frames; the deformer and Blender's DQS take turns ``rounds`` times,
    so a load change on a shared machine shows in every column. The centres are a cheap stand-in (the cost
    does not depend on their values): the weighted mean of each vertex's bones' heads, pulled towards the
    vertex.
    """
    from dqskin.blender import bind as _bind
    from dqskin.blender.armature import deform_matrices
    from dqskin.blender.mesh_io import read_positions
    from dqskin.blender.stack import apply_to_stack, remove_from_stack
    from dqskin.core.cor import cor as numpy_cor
    from dqskin.core.layout import SkinLayout

    poses = _stack_poses()
    out(f"CoR in the modifier stack vs Blender DQS, bpy {bpy.app.version_string}, "
        f"median of {rounds} x {repeat} frames (ms per frame; ratio = CoR deformer / Blender DQS)")
    out(f"{'':>9}" + "".join(f" {name:^30}" for name in poses))
    out(f"{'vertices':>9}" + f" {'Blender DQS':>12} {'CoR':>9} {'ratio':>7}" * len(poses) + f" {'numpy CoR':>10}")
    rows = []
    for size in sizes:
        _scene, arm, obj, mod = build_scene(bpy, size)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        mod.use_deform_preserve_volume = True
        bind = _bind.read_bind(obj, arm)
        points = read_positions(obj.data)
        heads = np.array([arm.data.bones[n].head_local for n in bind.bone_names], dtype=np.float64)
        share = bind.weights / np.maximum(bind.weights.sum(1, keepdims=True), 1e-12)
        centers = (0.7 * np.einsum("nk,nkc->nc", share, heads[bind.indices]) + 0.3 * points).astype(np.float32)
        dqs = {name: [] for name in poses}
        stack = {name: [] for name in poses}
        for _round in range(rounds):  # in turn, so a load spike does not hit one column only
            for name, pose in poses.items():
                dqs[name] += _frame_seconds(arm, pose, depsgraph, obj, repeat, 0)
                apply_to_stack(obj, "cor", centers=centers)
                stack[name] += _frame_seconds(arm, pose, depsgraph, obj, repeat, 1)
                remove_from_stack(obj)
        poses["rotations"](arm, 0)
        depsgraph.update()
        layout = SkinLayout.from_weights(bind.indices, bind.weights, len(bind.bone_names))
        deform, rest = deform_matrices(arm, obj, bind.bone_names)
        samples = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            numpy_cor(layout, points, centers, deform, rest)
            samples.append(time.perf_counter() - t0)
        row = [len(points)]
        for name in poses:
            row += [1e3 * statistics.median(dqs[name]), 1e3 * statistics.median(stack[name])]
        row.append(1e3 * statistics.median(samples))
        rows.append(tuple(row))
        line = f"{row[0]:>9}"
        for i in range(len(poses)):
            dqs_ms, cor_ms = row[1 + 2 * i], row[2 + 2 * i]
            line += f" {dqs_ms:>12.2f} {cor_ms:>9.2f} {cor_ms / dqs_ms:>7.2f}"
        out(line + f" {row[-1]:>10.2f}")
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--skin-sizes", type=int, nargs="*", default=[200_000],
                        help="sizes for the public dqskin.skin() against Blender (default 200000)")
    parser.add_argument("--repeat", type=int, default=0,
                        help="timed frames per case (default: by size; at least 10, so that the thread "
                             "chooser's trial frames do not dominate)")
    parser.add_argument("--rigify", type=int, nargs="?", const=50_000, default=None, metavar="VERTICES",
                        help="also time Rigify's human with a body of about VERTICES vertices (default 50000)")
    parser.add_argument("--cor", type=int, nargs="*", default=[100_000, 1_000_000], metavar="VERTICES",
                        help="sizes for CoR against our DQS, kernels alone (default 100000 1000000; bare: skip)")
    parser.add_argument("--stack", type=int, nargs="*", default=None, metavar="VERTICES",
                        help="also time Centers of Rotation in the modifier stack (the Geometry Nodes "
                             "deformer of dqskin.blender.stack) against Blender's DQS, with and without "
                             "scaled bones, e.g. --stack 10000 100000")
    args = parser.parse_args(argv)
    for flag in ("sizes", "skin_sizes", "cor", "stack", "rigify"):
        values = getattr(args, flag)
        values = [values] if isinstance(values, int) else values or []
        if any(v < 1 for v in values):
            parser.error(f"--{flag.replace('_', '-')}: {' '.join(map(str, values))}; vertex counts are at least 1")

    import bpy

    print(f"dqskin skinning benchmark: {INFLUENCES} influences, {BONES} bones, bpy {bpy.app.version_string}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    if args.sizes:  # empty with a bare --sizes, e.g. for --rigify alone
        header = (f"{'vertices':>9} {'method':>6} {'kernel ms':>10} {'ours ms':>9} {'Blender ms':>11} "
                  f"{'ours/Blender':>13} {'threads':>8}")
        print(header)
        print("-" * len(header))
        binds = []
        for size in args.sizes:
            repeat = max(10, args.repeat or (40 if size <= 20_000 else 25 if size <= 200_000 else 11))
            rows, bind_row = bench_size(bpy, size, repeat)
            binds.append(bind_row)
            for n, method, kernel_ms, ours, blender, ratio, threads in rows:
                label = {"lbs": "LBS", "dqs": "DQS", "blend": "blend", "cor": "CoR"}[method]
                print(f"{n:>9} {label:>6} {kernel_ms:>10.2f} {ours:>9.2f} {blender:>11.2f} {ratio:>13.2f} {threads:>8}")
                sys.stdout.flush()
            kernel = {method: kernel_ms for _, method, kernel_ms, *_ in rows}
            frame = {method: ours for _, method, _k, ours, *_ in rows}
            print(f"{'':>9} {'CoR/DQS kernel':>17} {kernel['cor'] / kernel['dqs']:.2f}, per frame (ours) "
                  f"{frame['cor'] / frame['dqs']:.2f}  (medians of separate loops; the --cor table interleaves the "
                  "kernels)")
        print("Blender column: Preserve Volume off for LBS, on for DQS, blend and CoR (CoR's first frame binds "
              "its centres and is not timed). "
              "ours = pose read + kernel + write + depsgraph update; ratio = median of back-to-back "
              "ours/Blender. threads: what our layout chose (1 when the other core is busy).")
        print()
        print(f"{'vertices':>9} {'read weights ms':>16} {'layout ms':>10}   (the bind, once per mesh; best of 3)")
        for n, read_ms, layout_ms in binds:
            print(f"{n:>9} {read_ms:>16.1f} {layout_ms:>10.1f}")
    if args.cor:
        print()
        bench_cor(args.cor, max(9, args.repeat or 15))
    if args.stack:
        print()
        bench_stack(bpy, args.stack, max(5, args.repeat or 9))
    if not args.skin_sizes:
        if args.rigify:
            print_rigify(bpy, args.rigify, max(9, args.repeat or 15))
        return
    print()
    header = (f"{'vertices':>9} {'dqskin.skin()':>22} {'ours ms':>9} {'Blender ms':>11} {'ours/Blender':>13} "
              f"{'weight reads':>13}")
    print(header)
    print("-" * len(header))
    for size in args.skin_sizes:
        repeat = max(9, args.repeat or 15)
        for n, check, ours, blender, ratio, reads in bench_skin_call(bpy, size, repeat):
            label = "default" if check == "auto" else f'weight_check="{check}"'
            print(f"{n:>9} {label:>22} {ours:>9.2f} {blender:>11.2f} {ratio:>13.2f} {reads:>13}")
            sys.stdout.flush()
    print("DQS (Preserve Volume on); ours = dqskin.skin(obj) + write_positions into a mesh, after the same "
          "pose change; medians, ratio = median of back-to-back ours/Blender; the goal is <= 1.5 for the default.")
    if args.rigify:
        print_rigify(bpy, args.rigify, max(9, args.repeat or 15))


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
