# SPDX-License-Identifier: GPL-3.0-or-later
"""Measure every sample rig at every frame of its action, LBS, DQS and CoR: a table (``--markdown`` for docs).

    python scripts/measure_rigs.py [rig ...] [--no-every-frame] [--markdown]

``--every-frame`` (the default) measures each frame from the definition's ``frame_start`` to
``frame_end`` (the action's range); ``--no-every-frame`` only the definition's ``measure_frames``
(the short table in ``sample_rigs/README.md``).

Per rig and frame, for dqskin's LBS, DQS and CoR: volume ratio to rest (dqskin.core.metrics,
checked against trimesh's volume; an open mesh's holes capped, marked "*"), the smallest joint
radius as a ratio to rest, the joint bulge (largest d'/d - 1 on the outer side of a bent joint),
and the largest LBS-DQS displacement.
"""
import argparse
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def measure_rig(name, every_frame=True):
    """Rows (dicts) for one rig: frame, then lbs_/dqs_ volume, radius_ratio, bulge; displacement.

    Every frame of the rig's range with ``every_frame``, else its ``measure_frames``.
    """
    import bpy
    import trimesh

    try:
        import dqskin  # noqa: F401
    except ModuleNotFoundError:
        sys.path.insert(0, str(REPO / "addon"))
    from dqskin.blender import compare, measuring, sample_rigs
    from dqskin.core import metrics

    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig = sample_rigs.build(name)
    mesh = rig["mesh"]
    rest, triangles = measuring.mesh_arrays(mesh)
    joints = measuring.joint_sets(mesh)
    boundary = metrics.open_boundary(triangles, rest)

    def trimesh_volume(points):
        return trimesh.Trimesh(*metrics.capped(points, triangles, boundary), process=False).volume

    rest_volume = trimesh_volume(rest)
    rows = []
    frames = range(rig["frame_start"], rig["frame_end"] + 1) if every_frame else rig["measure_frames"]
    for frame in frames:
        bpy.context.scene.frame_set(frame)
        row = {"rig": name, "frame": frame}
        results = {}
        for method in ("lbs", "dqs", "cor"):
            positions = compare.skin_positions(mesh, method).astype(np.float64)
            m = measuring.measure(mesh, positions, joints=joints, rest=rest, triangles=triangles)
            check = trimesh_volume(positions) / rest_volume
            if abs(check - m.volume_ratio) > 1e-9 * max(1.0, abs(check)):
                raise RuntimeError(f"{name} frame {frame}: volume {m.volume_ratio} disagrees with trimesh {check}")
            row[f"{method}_volume"] = m.volume_ratio
            row[f"{method}_radius_ratio"] = m.min_joint_radius_ratio
            row[f"{method}_bulge"] = m.bulge
            row["capped"] = "" if m.volume_closed else "*"
            results[method] = positions
        row["displacement"] = float(np.linalg.norm(results["lbs"] - results["dqs"], axis=1).max())
        rows.append(row)
    return rows


COLUMNS = (("rig", "rig", "{}"), ("frame", "frame", "{}"), ("capped", "open", "{}"),
           ("lbs_volume", "LBS volume", "{:.4f}"), ("dqs_volume", "DQS volume", "{:.4f}"),
           ("cor_volume", "CoR volume", "{:.4f}"),
           ("lbs_radius_ratio", "LBS joint radius", "{:.4f}"), ("dqs_radius_ratio", "DQS joint radius", "{:.4f}"),
           ("cor_radius_ratio", "CoR joint radius", "{:.4f}"),
           ("lbs_bulge", "LBS bulge", "{:+.4f}"), ("dqs_bulge", "DQS bulge", "{:+.4f}"),
           ("cor_bulge", "CoR bulge", "{:+.4f}"),
           ("displacement", "max LBS-DQS distance", "{:.4f}"))


def format_rows(rows, markdown=False):
    cells = [[("-" if r[k] is None else f.format(r[k])) for k, _, f in COLUMNS] for r in rows]
    heads = [h for _, h, _ in COLUMNS]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(lines)
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(c, widths)) for c in cells]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rigs", nargs="*", help="rig names (default: all sample rigs)")
    parser.add_argument("--every-frame", action=argparse.BooleanOptionalAction, default=True,
                        help="measure every frame of each rig's action (default); --no-every-frame: only "
                             "the definition's measure_frames")
    parser.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = parser.parse_args(argv)
    import bpy  # noqa: F401

    try:
        import dqskin  # noqa: F401
    except ModuleNotFoundError:
        sys.path.insert(0, str(REPO / "addon"))
    from dqskin.blender import sample_rigs

    names = args.rigs or sample_rigs.available()
    unknown = sorted(set(names) - set(sample_rigs.available()))
    if unknown:
        parser.error(f"unknown rig(s) {', '.join(unknown)}; available: {', '.join(sample_rigs.available())}")
    rows = [row for name in names for row in measure_rig(name, every_frame=args.every_frame)]
    print(format_rows(rows, markdown=args.markdown))
    return 0


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
