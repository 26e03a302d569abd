# SPDX-License-Identifier: GPL-3.0-or-later
"""The candy-wrapper demo: LBS pinches a twisted joint, DQS does not. In pictures and numbers.

    python scripts/demo.py [--out out/demo] [--angles 0 90 135 180]      (``make demo``)

It builds the ``candy_wrapper`` sample rig (a cylinder on two bones, the second twisting
0 -> 180 degrees about its own axis), makes dqskin's side-by-side comparison (an LBS copy and
a DQS copy skinned by dqskin's engine, see ``dqskin.blender.compare``), and at each twist angle

1. measures both copies (volume ratio to rest, smallest radius of the joint ring) and prints
   the table, with the largest difference from Blender's own Armature modifier as a check;
2. renders each copy with Workbench (320 x 240 a panel) and composes one image,
   ``<out>/candy_wrapper_compare.png``: LBS in the top row, DQS below, one column per angle,
   the numbers under each panel;
3. plots volume ratio and minimum radius against the twist angle, every 5 degrees,
   ``<out>/volume_vs_twist.png``.

Runs with the bpy module in a few seconds (``blender -b --python scripts/demo.py -- --out DIR``
works too where that Blender's Python has matplotlib); nothing is downloaded.
"""
import argparse
import math
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
PANEL = (320, 240)
METHODS = ("lbs", "dqs")
TITLES = {"lbs": "Linear (LBS)", "dqs": "Dual quaternion (DQS)"}
HEAT_TOP = 0.5        # heat-map scale (scene units): the cylinder's radius, the largest possible gap


def _import_dqskin():
    try:
        import dqskin  # noqa: F401
    except ModuleNotFoundError:                      # running from a checkout without the editable install
        sys.path.insert(0, str(REPO / "addon"))


def build_scene():
    """An empty scene with the candy-wrapper rig and its comparison; returns ``(rig, comparison)``."""
    import bpy

    _import_dqskin()
    from dqskin.blender import compare, sample_rigs

    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig = sample_rigs.build("candy_wrapper")
    comparison = compare.create_comparison(rig["mesh"], heat_range=HEAT_TOP)
    return rig, comparison


def twist_frame(rig, degrees):
    """The frame (float) of the candy wrapper's action at which the lower bone has turned ``degrees``.

    The action keys 0 at frame_start and 180 at frame_end with linear interpolation.
    """
    if not 0.0 <= degrees <= 180.0:
        raise ValueError(f"twist {degrees} is outside the action's 0-180 degrees")
    start, end = rig["frame_start"], rig["frame_end"]
    return start + (end - start) * degrees / 180.0


def set_twist(rig, degrees):
    """Go to the frame of ``degrees`` (subframes allowed) and check the pose bone agrees."""
    import bpy

    frame = twist_frame(rig, degrees)
    whole = math.floor(frame)
    bpy.context.scene.frame_set(whole, subframe=frame - whole)
    actual = math.degrees(rig["armature"].pose.bones["lower"].rotation_euler.y)
    if abs(actual - degrees) > 1e-3:
        raise RuntimeError(f"candy_wrapper: expected a twist of {degrees} at frame {frame}, the pose has {actual}")


def measure_row(rig, comparison, degrees):
    """One table row at ``degrees`` of twist: dqskin's numbers, plus the gap to Blender's modifier."""
    _import_dqskin()
    from dqskin.blender import compare, skinning

    set_twist(rig, degrees)
    comparison = compare.update_comparison(comparison)
    row = {"twist": float(degrees)}
    gap = 0.0
    for method in ("lbs", "dqs"):
        m = comparison.metrics[method]
        row[f"{method}_volume"] = m.volume_ratio
        row[f"{method}_radius"] = m.min_joint_radius
        ours = comparison.positions[method]
        reference = skinning.armature_modifier_result(rig["mesh"], method)  # Blender's own
        gap = max(gap, float(np.abs(ours - reference).max()))
    row["max_displacement"] = comparison.max_displacement
    row["gap_to_blender"] = gap
    return row


def measure_table(angles=(0, 90, 135, 180)):
    """Rows (dicts) of volume ratio and minimum joint radius for LBS and DQS at each twist angle.

    Builds the scene afresh (``build_scene``). Keys: twist, lbs_volume, lbs_radius, dqs_volume,
    dqs_radius, max_displacement, gap_to_blender (largest |dqskin - Blender modifier|).
    """
    rig, comparison = build_scene()
    return [measure_row(rig, comparison, a) for a in angles]


def format_table(rows):
    """The table as text, one line per angle."""
    lines = ["twist    LBS volume  LBS min radius    DQS volume  DQS min radius    max |LBS-DQS|",
             "-----    ----------  --------------    ----------  --------------    -------------"]
    for r in rows:
        lines.append(f"{r['twist']:5.0f}    {r['lbs_volume']:10.4f}  {r['lbs_radius']:14.4f}    "
                     f"{r['dqs_volume']:10.4f}  {r['dqs_radius']:14.4f}    {r['max_displacement']:13.4f}")
    return "\n".join(lines)


# --- rendering -------------------------------------------------------------------------------------

def setup_render(scene):
    """Workbench, studio light, the stripes colour attribute, outlines; a light grey world."""
    import bpy

    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = PANEL
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.film_transparent = False
    if hasattr(scene.display_settings, "display_device"):
        scene.view_settings.view_transform = "Standard"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "VERTEX"                  # the mesh's active colour attribute
    shading.show_object_outline = True
    shading.object_outline_color = (0.1, 0.1, 0.1)
    shading.show_cavity = True
    shading.cavity_type = "WORLD"
    if hasattr(shading, "show_specular_highlight"):
        shading.show_specular_highlight = True
    scene.display.render_aa = "8"
    world = bpy.data.worlds.new("demo_world")
    world.color = (0.92, 0.92, 0.92)
    scene.world = world


def add_camera(scene):
    import bpy

    camera = bpy.data.objects.new("demo_camera", bpy.data.cameras.new("demo_camera"))
    scene.collection.objects.link(camera)
    camera.data.lens = 50.0
    scene.camera = camera
    return camera


def aim_camera(camera, target, distance=4.7):
    """Put the camera in front of and a little above ``target`` (3,), looking at it."""
    from mathutils import Vector

    target = Vector(target)
    direction = Vector((0.35, -1.0, 0.55)).normalized()
    camera.location = target + distance * direction
    camera.rotation_euler = (-direction).to_track_quat("-Z", "Y").to_euler()


def render_panel(scene, path):
    """Render one still to ``path``. Blender's per-frame chatter (and the harmless EGL warnings of a
    headless GPU context) goes to a log that is shown only when the render fails."""
    import bpy

    scene.render.filepath = str(path)
    with tempfile.TemporaryFile() as log:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = os.dup(1), os.dup(2)
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        error = None
        try:
            bpy.ops.render.render(write_still=True)
        except Exception as exc:                                    # shown below with Blender's log
            error = exc
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
        if error is not None or not pathlib.Path(path).is_file():
            log.seek(0)
            sys.stderr.write(log.read().decode(errors="replace"))
            raise RuntimeError(f"rendering {path} failed: {error or 'no image written'}")


def render_panels(rig, comparison, angles, folder):
    """Render each method's copy at each angle; returns ``{(method, angle): (H, W, 3) float image}``."""
    import bpy
    import matplotlib.image

    _import_dqskin()
    scene = bpy.context.scene
    setup_render(scene)
    camera = add_camera(scene)
    objects = comparison.objects
    for obj in (rig["mesh"], rig["armature"], *comparison.labels.values()):
        obj.hide_render = True                     # the original and the 3D labels: numbers go in the figure
    for obj in objects.values():
        obj.data.color_attributes.active_color_name = "stripes"
    images = {}
    for degrees in angles:
        set_twist(rig, degrees)
        from dqskin.blender import compare

        comparison = compare.update_comparison(comparison)
        for panel in (*METHODS, "heat"):
            method = "lbs" if panel == "heat" else panel
            for other in METHODS:
                objects[other].hide_render = other != method
                # the stripes show the twist; the heat row shows LBS coloured by |LBS - DQS|
                objects[other].data.color_attributes.active_color_name = (
                    compare.HEAT_ATTRIBUTE if panel == "heat" else "stripes")
            centre = np.array(objects[method].matrix_world.translation) + np.array([1.0, 0.0, 0.0])
            aim_camera(camera, centre)
            path = folder / f"{panel}_{degrees:g}.png"
            render_panel(scene, path)
            images[(panel, degrees)] = matplotlib.image.imread(str(path))[..., :3]
    return images


def _srgb(linear):
    """Linear RGB -> sRGB encoding (what the Standard view transform displays)."""
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


ROWS = (
    ("lbs", "Linear\n(LBS)", "#b22222"),
    ("dqs", "Dual\nquaternion\n(DQS)", "#1f4e9a"),
    ("heat", "|LBS \u2212 DQS|\non the LBS\nshape", "#333333"),
)


def compose(images, rows, out_path):
    """One figure: LBS, DQS and the heat map in rows, a column per angle, numbers under each panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap, Normalize

    _import_dqskin()
    from dqskin.core.heatmap import heat_colours

    w, h = PANEL[0] / 100.0, PANEL[1] / 100.0
    margin_left, margin_top, margin_bottom, gap = 1.35, 0.75, 0.95, 0.42
    fig_w = margin_left + w * len(rows) + 0.2
    fig_h = margin_top + len(ROWS) * (h + gap) + margin_bottom
    fig = plt.figure(figsize=(fig_w, fig_h), dpi=100)
    fig.text(0.5, 1.0 - 0.32 / fig_h,
             "Candy wrapper: a cylinder on two bones, the second twisted about its own axis",
             ha="center", va="center", fontsize=13, weight="bold")
    for i, (panel, title, colour) in enumerate(ROWS):
        y = fig_h - margin_top - (i + 1) * h - i * gap                      # inches from the bottom
        fig.text(0.5 * margin_left / fig_w, (y + 0.5 * h) / fig_h, title, ha="center", va="center",
                 fontsize=11.5, weight="bold", color=colour, linespacing=1.3)
        for j, row in enumerate(rows):
            ax = fig.add_axes([(margin_left + j * w) / fig_w, y / fig_h, w / fig_w, h / fig_h])
            ax.imshow(images[(panel, row["twist"])], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"twist {row['twist']:g}\u00b0", fontsize=11)
            if panel == "heat":
                text = f"max |LBS \u2212 DQS| {row['max_displacement']:.3f}"
            else:
                text = f"volume {row[panel + '_volume']:.3f}   min radius {row[panel + '_radius']:.3f}"
            fig.text((margin_left + (j + 0.5) * w) / fig_w, (y - 0.2) / fig_h, text,
                     ha="center", va="center", fontsize=9.5, family="monospace")
    # the heat map's legend, in the colours Workbench shows (linear attribute, sRGB display)
    steps = np.linspace(0.0, 1.0, 256)
    cmap = ListedColormap(_srgb(heat_colours(steps, 1.0)[:, :3].astype(np.float64)))
    bar = fig.add_axes([(margin_left + 0.25 * w) / fig_w, 0.6 / fig_h, (len(rows) - 0.5) * w / fig_w, 0.11 / fig_h])
    scale = plt.cm.ScalarMappable(norm=Normalize(0.0, HEAT_TOP), cmap=cmap)
    colorbar = fig.colorbar(scale, cax=bar, orientation="horizontal")
    colorbar.ax.tick_params(labelsize=8)
    fig.text((margin_left + 0.25 * w) / fig_w - 0.01, 0.655 / fig_h, "per-vertex distance", ha="right",
             va="center", fontsize=8.5)
    fig.text(0.5, 0.06 / fig_h,
             "volume: ratio to rest.  min radius: smallest distance of the joint ring (weights 0.5 / 0.5) "
             "from the joint's axis; 0.5 at rest.  Skinned by dqskin's engine.",
             ha="center", va="bottom", fontsize=8.5, color="#444444")
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def plot_curves(rows, out_path):
    """Volume ratio and minimum radius against twist angle, LBS and DQS."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    twist = [r["twist"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    for method, colour in (("lbs", "#b22222"), ("dqs", "#1f4e9a")):
        ax1.plot(twist, [r[f"{method}_volume"] for r in rows], "o-", ms=3, color=colour, label=TITLES[method])
        ax2.plot(twist, [r[f"{method}_radius"] for r in rows], "o-", ms=3, color=colour, label=TITLES[method])
    theory = np.radians(np.linspace(0.0, 180.0, 181)) / 2
    ax2.plot(np.degrees(2 * theory), 0.5 * np.cos(theory), "-", color="#bbbbbb", lw=5, zorder=0,
             label="0.5 cos(twist / 2)")
    ax1.set(xlabel="twist (degrees)", ylabel="volume / rest volume", title="Volume ratio", ylim=(0.0, 1.1))
    ax2.set(xlabel="twist (degrees)", ylabel="radius", title="Minimum radius of the joint ring", ylim=(0.0, 0.55))
    for ax in (ax1, ax2):
        ax.set_xticks(range(0, 181, 30))
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=9)
    fig.suptitle("Candy wrapper: LBS against DQS as the second bone twists (dqskin's engine)", fontsize=12)
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)


def run(out, angles=(0.0, 90.0, 135.0, 180.0), curve_step=5.0, log=print):
    """Build, measure, render, compose and plot; returns a dict.

    Keys: ``rows`` (table rows at ``angles``), ``curve`` (rows every ``curve_step`` degrees),
    ``images`` ({(panel, angle): (H, W, 3) float}, panel "lbs", "dqs" or "heat"),
    ``image_path``, ``plot_path``.
    """
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rig, comparison = build_scene()
    rows = [measure_row(rig, comparison, a) for a in angles]
    log("Candy wrapper (cylinder r = 0.5 on two bones), dqskin's engine:")
    log(format_table(rows))
    log(f"largest difference from Blender's Armature modifier: {max(r['gap_to_blender'] for r in rows):.2e}")
    with tempfile.TemporaryDirectory(prefix="dqskin_demo_") as scratch:
        images = render_panels(rig, comparison, angles, pathlib.Path(scratch))
    image_path = out / "candy_wrapper_compare.png"
    compose(images, rows, image_path)
    curve = [measure_row(rig, comparison, a) for a in np.arange(0.0, 180.0 + 1e-9, curve_step)]
    plot_path = out / "volume_vs_twist.png"
    plot_curves(curve, plot_path)
    log(f"wrote {image_path}")
    log(f"wrote {plot_path}")
    return {"rows": rows, "curve": curve, "images": images, "image_path": image_path, "plot_path": plot_path}


def _script_args():
    """The script's own arguments: after ``--`` under a Blender binary (``blender -b --python
    scripts/demo.py -- --out DIR``), else everything after the script name."""
    if "--" in sys.argv:
        return sys.argv[sys.argv.index("--") + 1:]
    if pathlib.Path(sys.argv[0]).name.startswith("blender"):
        return []
    return sys.argv[1:]


def main(argv=None):
    argv = _script_args() if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="demo.py",
        description="Candy-wrapper demo: LBS vs DQS side by side at a few twist angles, a table and a plot.")
    parser.add_argument("--out", default=str(REPO / "out" / "demo"), help="output folder (default out/demo)")
    parser.add_argument("--angles", type=float, nargs="+", default=[0.0, 90.0, 135.0, 180.0],
                        help="twist angles in degrees, 0-180, for the image and the table (default 0 90 135 180)")
    args = parser.parse_args(argv)
    if not args.angles or any(not 0.0 <= a <= 180.0 for a in args.angles):
        parser.error("--angles must lie between 0 and 180 degrees")
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        parser.error("matplotlib composes the picture and draws the plot, and this Python has none: "
                     "run `make demo` (it uses the project's .venv)")
    try:
        pathlib.Path(args.out).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"cannot create the output folder {args.out}: {error}")
    started = time.monotonic()
    run(args.out, args.angles)
    print(f"done in {time.monotonic() - started:.1f} s")
    return 0


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
