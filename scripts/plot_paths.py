# SPDX-License-Identifier: GPL-3.0-or-later
"""Plot the path of a point on a bone: Blender's channel-wise interpolation vs screw interpolation.

Seen from above (the armature's x-y plane, world space), as a PNG. The channel-wise path is
Blender's own evaluation of the action; the screw path is the same action baked by
``dqskin.pose.sclerp_action`` and evaluated by Blender again, so the picture shows the add-on's
real output. The halfway point of every key segment is marked and labelled on both paths.

Default: the seed example (the sample rig ``seed_orbit``): Start = translation (2, 0, 0) at
frame 1, End = Start then 180° about z at frame 11. Halfway, Blender puts the bone's head on the
pivot (0, 0, 0); the screw puts it on the arc at (0, 2, 0).

    .venv/bin/python scripts/plot_paths.py                          # -> out/plot_paths_seed.png
    .venv/bin/python scripts/plot_paths.py --blend rig.blend --object Rig --bone forearm \\
        --point 0 0.5 0 --mode smooth --output out/forearm.png
"""
import argparse
import math
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--blend", help="a .blend file to open (default: build the seed rig, seed_orbit)")
    parser.add_argument("--rotation-mode", default=None,
                        help="key the seed rig's rotations in this mode (QUATERNION, XYZ, ..., AXIS_ANGLE)")
    parser.add_argument("--object", help="the armature object (default: the seed rig / the active object)")
    parser.add_argument("--bone", default=None, help="the pose bone (default: the first keyed bone)")
    parser.add_argument("--point", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                        help="the point in the bone's space (default: its head, the origin)")
    parser.add_argument("--mode", choices=("linear", "smooth"), default="linear", help="screw interpolation mode")
    parser.add_argument("--samples", type=int, default=8, help="samples per frame (default 8)")
    parser.add_argument("--output", default=str(REPO / "out" / "plot_paths_seed.png"), help="the PNG to write")
    args = parser.parse_args(argv)
    if args.samples < 1:
        parser.error(f"--samples must be at least 1, got {args.samples}")
    return args


def load_rig(bpy, args):
    from dqskin.blender import sample_rigs

    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=args.blend)
        if args.object and args.object not in bpy.data.objects:
            raise ValueError(f"{args.blend}: no object named {args.object!r}; name the armature with --object")
        rig = bpy.data.objects[args.object] if args.object else bpy.context.object
        if rig is None or rig.type != "ARMATURE":
            raise ValueError(f"{args.object or 'the active object'} is not an armature; name one with --object")
        return rig
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return sample_rigs.build("seed_orbit", rotation_mode=args.rotation_mode)["armature"]


def world_path(bpy, rig, bone_name, point, frames):
    """World positions (F, 3) of ``point`` (bone space) and of the bone's tail, at ``frames``."""
    pose_bone = rig.pose.bones[bone_name]
    length = pose_bone.bone.length
    points, tails = [], []
    for f in frames:
        whole = math.floor(f)
        bpy.context.scene.frame_set(int(whole), subframe=float(f - whole))
        matrix = np.array(rig.matrix_world) @ np.array(pose_bone.matrix)
        points.append((matrix @ np.append(point, 1.0))[:3])
        tails.append((matrix @ np.array([0.0, length, 0.0, 1.0]))[:3])
    return np.array(points), np.array(tails)


def main(argv=None):
    """Run the script; bad input exits with ``plot_paths: <what is wrong>`` (status 1), no traceback."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from dqskin.blender import actions

    try:
        return plot(args)
    except (actions.ActionError, KeyError, ValueError, RuntimeError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        raise SystemExit(f"plot_paths: {message}") from None


def plot(args):
    """Write the PNG for parsed ``args``; returns its path."""
    import bpy

    import dqskin.pose
    from dqskin.blender import actions

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rig = load_rig(bpy, args)
    original = rig.animation_data.action if rig.animation_data else None
    if original is None:
        raise ValueError(f"{rig.name}: has no action; key two poses of a bone first")
    keys = actions.read_bone_keys(rig, original, None if args.bone is None else [args.bone])
    if not keys:
        what = f"bone {args.bone!r}" if args.bone else "no bone"
        raise ValueError(f"{rig.name}: {what} has no keyed location, rotation or scale in action {original.name!r}")
    bone_name = args.bone or next(iter(keys))
    key_frames = keys[bone_name].frames
    if len(key_frames) < 2:
        raise ValueError(f"{rig.name}: bone {bone_name!r} has only one key (frame {key_frames[0]:g}); "
                         "a path needs two")
    frames = np.linspace(key_frames[0], key_frames[-1], int((key_frames[-1] - key_frames[0]) * args.samples) + 1)
    halfway = 0.5 * (key_frames[1:] + key_frames[:-1])
    point = np.array(args.point, dtype=np.float64)

    blender_path, blender_tails = world_path(bpy, rig, bone_name, point, frames)
    blender_half, blender_half_tails = world_path(bpy, rig, bone_name, point, halfway)
    dqskin.pose.sclerp_action(rig, original, frames, mode=args.mode, bone_names=[bone_name], assign=True)
    screw_path, screw_tails = world_path(bpy, rig, bone_name, point, frames)
    screw_half, screw_half_tails = world_path(bpy, rig, bone_name, point, halfway)
    pivot = np.array(rig.matrix_world.translation)

    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=120)
    ax.plot(blender_path[:, 0], blender_path[:, 1], color="tab:red", lw=2,
            label="Blender: channel by channel")
    ax.plot(screw_path[:, 0], screw_path[:, 1], color="tab:blue", lw=2, label=f"dqskin: screw ({args.mode})")
    # the bone itself (head -> tail) at a few frames along each path, faint
    for path, tails, colour in ((blender_path, blender_tails, "tab:red"), (screw_path, screw_tails, "tab:blue")):
        for i in np.linspace(0, len(frames) - 1, 9).astype(int):
            ax.annotate("", xy=tails[i, :2], xytext=path[i, :2],
                        arrowprops=dict(arrowstyle="-|>", color=colour, alpha=0.35, lw=1))
    ax.plot(*pivot[:2], marker="+", color="black", ms=14, mew=2)
    ax.annotate("pivot", pivot[:2], textcoords="offset points", xytext=(-10, -16), ha="right")
    key_points, _ = world_path(bpy, rig, bone_name, point, key_frames)
    ax.plot(key_points[:, 0], key_points[:, 1], "ks", ms=7, label="keys")
    centre = key_points[:, 0].mean()
    for f, p in zip(key_frames, key_points):
        right = p[0] >= centre
        ax.annotate(f"key, frame {f:g}", p[:2], textcoords="offset points", xytext=(8 if right else -8, -16),
                    ha="left" if right else "right")
    for half, colour, offset in ((blender_half, "tab:red", (10, -22)), (screw_half, "tab:blue", (10, 10))):
        ax.plot(half[:, 0], half[:, 1], "o", color=colour, ms=10, mfc="white", mew=2.5)
        for f, p in zip(halfway, half):
            ax.annotate(f"halfway (frame {f:g})\n({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})", p[:2],
                        textcoords="offset points", xytext=offset, color=colour, fontsize=9)
    ax.set_aspect("equal")
    ax.margins(0.25)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    where = "head" if not point.any() else f"point ({point[0]:g}, {point[1]:g}, {point[2]:g}) in bone space"
    ax.set_title(f"{rig.name} / {bone_name}: path of the {where}, seen from above")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=9, frameon=False)
    output = pathlib.Path(args.output)
    if not output.suffix:  # (as matplotlib names it)
        output = output.with_suffix(".png")
    partial = output.with_name("." + output.name + ".partial")  # renamed when whole: no half-written PNG
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(partial, bbox_inches="tight", format=output.suffix[1:].lower())
        partial.replace(output)
    except OSError as error:  # a file in its path, a full disk: one line
        reason = str(error) if error.filename or not error.strerror else error.strerror
        raise ValueError(f"cannot write {output}: {reason}") from None
    finally:
        try:
            partial.unlink(missing_ok=True)
        except OSError:  # (its folder could not be made)
            pass
    print(f"plot_paths: wrote {output}")
    for f, b, s in zip(halfway, blender_half, screw_half):
        print(f"  frame {f:g}: Blender {np.round(b, 4).tolist()}  screw {np.round(s, 4).tolist()}")
    return output


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
