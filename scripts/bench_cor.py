# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of the CoR bind (dqskin.core.cor.rotation_centers) and of the per-frame kernel.

A tube along x on a chain of bones, with smooth weights that look like Blender's automatic
weights: each bone's influence falls off exponentially with the distance from its segment (length 0.3), those
below 0.025 are dropped (Blender's heat weighting drops weights below 0.025 too), at most
--influences per vertex, normalised. Two weight sets:

- ``axial``: the weights depend on the distance to the bones only, so every ring of the tube has
  one weight row (as automatic weights on a round tube nearly do): deduplication bites;
- ``auto``: the ``axial`` tube with Blender's automatic (heat) weights on the same chain, made once
  with bpy and cached as /tmp/dqskin_cor_auto_N.npz (:func:`auto_rig`);
- ``varied``: the same times a smooth factor that varies around the ring (1 + 0.3 cos(angle +
  phase of the bone)), so no two vertices of a ring share a row: the worst case for dedup.

Prints bind seconds (wall, and CPU seconds of all its threads) and peak memory (the bind runs in
a spawned child: its peak resident set above what it holds with the inputs) per size,
the bind's work counters, and per-frame milliseconds of cor vs dqs (interleaved calls, the fastest of each). Run:
``PYTHONPATH=addon .venv/bin/python scripts/bench_cor.py [--sizes 10000,100000,1000000]``.
The machine is shared: compare the ratios within one run.
"""

import argparse
import math
import os
import sys
import time
import multiprocessing
import resource

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "addon"))

from dqskin.core import cor as cm  # noqa: E402
from dqskin.core import meshes  # noqa: E402
from dqskin.core import skinning as sk  # noqa: E402


def tube_rig(vertices, bones=16, influences=8, mode="axial", falloff=0.3, bone_length=0.4):
    """(points, triangles, indices, weights, rest, heads) of a tube of radius 0.5, about
    ``vertices`` vertices, on a chain of ``bones`` bones of ``bone_length``."""
    segments = 64 if vertices >= 50000 else 32
    rings = max(4, vertices // segments)
    length = float(bones) * bone_length
    m = meshes.cylinder(0.5, (0.0, 0.0, 0.0), (length, 0.0, 0.0), rings=rings, segments=segments)
    p = m.vertices
    heads = np.arange(bones, dtype=float) * bone_length
    t = np.clip(p[:, 0][:, None] - heads[None, :], 0.0, bone_length)
    d = np.hypot(p[:, 0][:, None] - (heads[None, :] + t), np.hypot(p[:, 1], p[:, 2])[:, None])
    dense = np.exp(-(d - 0.5) / falloff)
    if mode == "varied":
        angle = np.arctan2(p[:, 2], p[:, 1])
        dense *= 1.0 + 0.3 * np.cos(angle[:, None] + 0.7 * np.arange(bones)[None, :])
    dense /= dense.sum(axis=1, keepdims=True)
    order = np.argsort(-dense, axis=1, kind="stable")[:, :influences]
    w = np.take_along_axis(dense, order, axis=1)
    w[w < 0.025] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    rest = np.zeros((bones, 4, 4))
    rest[:, :3, :3] = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]  # Y along +x
    rest[:, :3, 3] = np.stack([heads, np.zeros(bones), np.zeros(bones)], axis=1)
    rest[:, 3, 3] = 1.0
    return p, m.triangles, order.astype(np.int32), w.astype(np.float32), rest, heads


AUTO_CACHE = "/tmp/dqskin_cor_auto_{}.npz"


def auto_rig(vertices, bones=16):
    """The ``axial`` tube with Blender's own automatic weights (``parent_set(type='ARMATURE_AUTO')``,
    heat weighting, on a connected chain of ``bones`` bones), cached in /tmp as .npz (made once
    with bpy: run this script with a Python that has bpy, e.g. the project's .venv)."""
    path = AUTO_CACHE.format(vertices)
    if not os.path.exists(path):
        p, tri, _, _, rest, heads = tube_rig(vertices, bones=bones)
        import bpy  # only to make the cache

        bpy.ops.wm.read_factory_settings(use_empty=True)
        me = bpy.data.meshes.new("tube")
        me.from_pydata(p.tolist(), [], tri.tolist())
        ob = bpy.data.objects.new("tube", me)
        arm = bpy.data.armatures.new("rig")
        ao = bpy.data.objects.new("rig", arm)
        for o in (ob, ao):
            bpy.context.scene.collection.objects.link(o)
        bpy.context.view_layer.objects.active = ao
        bpy.ops.object.mode_set(mode="EDIT")
        prev = None
        for i, h in enumerate(heads):
            eb = arm.edit_bones.new(f"b{i}")
            eb.head, eb.tail = (h, 0, 0), (h + heads[1] - heads[0], 0, 0)
            eb.parent, eb.use_connect = prev, prev is not None
            prev = eb
        bpy.ops.object.mode_set(mode="OBJECT")
        ob.select_set(True)
        ao.select_set(True)
        bpy.ops.object.parent_set(type="ARMATURE_AUTO")
        bone_of = {g.index: int(g.name[1:]) for g in ob.vertex_groups}
        rows = [[(bone_of[g.group], g.weight) for g in v.groups if g.weight > 0] for v in me.vertices]
        k = max(1, max(len(r) for r in rows))
        idx, w = np.zeros((len(rows), k), np.int32), np.zeros((len(rows), k), np.float32)
        for i, r in enumerate(rows):
            for j, (b, x) in enumerate(r):
                idx[i, j], w[i, j] = b, x
        np.savez(path, points=p, triangles=tri, indices=idx, weights=w, rest=rest, heads=heads)
    d = np.load(path)
    return d["points"], d["triangles"], d["indices"], d["weights"], d["rest"], d["heads"]


def pose(heads, angle=0.5):
    """A chain bent by ``angle`` at every joint about z, with a twist."""
    b = len(heads)
    deform = np.zeros((b, 4, 4))
    world = np.eye(4)
    for i in range(b):
        local = np.eye(4)
        c, s = math.cos(angle), math.sin(angle)
        local[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        j = np.array([heads[i], 0, 0])
        step = np.eye(4)
        step[:3, :3] = local[:3, :3]
        step[:3, 3] = j - local[:3, :3] @ j
        world = world @ step
        deform[i] = world
    return deform


def _status_kib(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def _reset_peak():
    """Reset this process's peak resident set to its current one (Linux: clear_refs 5), so that
    the peak read after the bind is the bind's own. Returns False where this is not available
    (then ru_maxrss is used)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _bind_child(conn, p, tri, idx, w):
    exact = _reset_peak()
    base = _status_kib("VmRSS") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0, c0 = time.perf_counter(), time.process_time()
    centers, stats = cm._bind(p, tri, idx, w, 0.1, 0.1, None)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    top = _status_kib("VmHWM") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    peak = top - base  # KiB above the inputs
    stats["cpu"] = cpu  # CPU seconds of all the bind's threads: less sensitive to a busy machine
    conn.send((centers, stats, dt, peak * 1024))
    conn.close()


def timed_bind(p, tri, idx, w):
    """(centers, stats, seconds, peak bytes): the bind in a fresh (spawned) child, so that its peak
    resident memory (above what the child holds once it has the inputs) is its own. Not a forked
    one: a fork inherits the parent's heap, whose freed but resident pages the bind then reuses
    without raising the resident set (100k "varied" measured 8 MB that way)."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_bind_child, args=(child, p, tri, idx, w))
    proc.start()
    result = parent.recv()
    proc.join()
    return result


def frame_ms(fns, repeat):
    """Milliseconds per call of each of ``fns``, called in turn (interleaved, so that the load of
    a shared machine falls on all alike) ``repeat`` times after a warm-up; the fastest call of
    each (the least disturbed)."""
    for fn in fns:
        fn()  # warm up (thread chooser, workspaces)
        fn()
    times = [[] for _ in fns]
    for _ in range(repeat):
        for fn, t in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
    return [1000 * min(t) for t in times]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--modes", default="axial,varied,auto")
    ap.add_argument("--varied-max", type=int, default=100000,
                    help="largest size for the varied weights (1M: about 1.3 GB and 40-50 s here)")
    ap.add_argument("--auto-max", type=int, default=100000, help="largest size for Blender's automatic weights")
    ap.add_argument("--influences", type=int, default=8)
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    x = np.random.default_rng(0).random(1 << 24)
    t0 = time.perf_counter()
    np.exp(x, out=x)
    calib = 1000 * (time.perf_counter() - t0)
    print(
        f"cpus {os.cpu_count()}, load {os.getloadavg()[0]:.1f}; calibration: exp of 16M float64 {calib:.0f} ms "
        "(scale times from one run by it); sigma 0.1, max_weight_distance 0.1"
    )
    print(
        f"{'mode':7} {'verts':>8} {'infl':>5} {'bind s':>7} {'cpu s':>6} {'peak MB':>8} {'rows':>8} {'tri rows':>9} "
        f"{'split':>6} {'pairs':>5} {'terms':>11} {'visited':>11} {'cor ms':>7} {'dqs ms':>7} {'cor/dqs':>7}"
    )
    for mode in args.modes.split(","):
        for n in sizes:
            if (mode == "varied" and n > args.varied_max) or (mode == "auto" and n > args.auto_max):
                continue
            if mode == "auto":
                p, tri, idx, w, rest, heads = auto_rig(n)
            else:
                p, tri, idx, w, rest, heads = tube_rig(n, influences=args.influences, mode=mode)
            centers, stats, dt, peak = timed_bind(p, tri, idx, w)
            layout = sk.SkinLayout.from_weights(idx, w, len(heads))
            pts = p.astype(np.float32)
            centers = centers.astype(np.float32)  # as Blender stores them (point attribute)
            deform = pose(heads)
            out = np.empty_like(pts)
            frames = args.frames if n <= 100000 else max(3, args.frames // 3)
            t_cor, t_dqs = frame_ms(
                [
                    lambda: cm.cor(layout, pts, centers, deform, rest, out=out),
                    lambda: sk.dqs(layout, pts, deform, rest, out=out),
                ],
                frames,
            )
            infl = int((w > 0).sum(axis=1).max())
            cpu = stats.get("cpu", float("nan"))
            print(
                f"{mode:7} {len(p):>8} {infl:>5} {dt:>7.2f} {cpu:>6.2f} {peak / 2**20:>8.0f} {stats['rows']:>8} "
                f"{stats['triangle_rows']:>9} {stats['subdivided']:>6} {stats['pairs']:>5} {stats['terms']:>11} "
                f"{stats['visited']:>11} {t_cor:>7.1f} {t_dqs:>7.1f} {t_cor / t_dqs:>7.2f}",
                flush=True,
            )


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
