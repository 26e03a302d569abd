# SPDX-License-Identifier: GPL-3.0-or-later
"""The demo: LBS pinches a twisted joint and collapses a bent one, DQS bulges the bend, CoR does neither.

    python scripts/demo.py [--out out/demo] [--angles 0 90 135 180] [--bends 0 90 120 135]   (``make demo``)

Two sample rigs, each with dqskin's side-by-side comparison (an LBS, a DQS and a Centers of
Rotation copy skinned by dqskin's engine, see ``dqskin.blender.compare``):

- the candy wrapper (a cylinder on two bones, the second twisting 0 -> 180 degrees about its own
  axis): at each twist angle it measures the copies (volume ratio to rest, smallest radius of
  the joint ring), prints the table with the largest difference from Blender's own Armature
  modifier as a check, renders each copy with Workbench (320 x 240 a panel) and composes
  ``<out>/candy_wrapper_compare.png`` (a row per method and the |LBS - DQS| heat map, a column
  per angle, the numbers under each panel), and plots volume ratio and minimum radius against
  the twist every 5 degrees, ``<out>/volume_vs_twist.png``;
- the elbow (the same cylinder, the second bone bending 0 -> 135 degrees): at each bend angle
  the volume ratio and the joint bulge (on the outer side of the bend, the largest d' / d - 1,
  d and d' a vertex's distance from the bones at rest and posed) and the collapse (the smallest
  d' / d - 1 there), the table, ``<out>/elbow_compare.png`` (seen from above, a row per method)
  and ``<out>/bulge_vs_bend.png`` (bulge, collapse and volume against the bend, every 5 degrees).

Both tables are also written to ``<out>/tables.txt``.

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
METHODS = ("lbs", "dqs", "cor")
TITLES = {"lbs": "Linear (LBS)", "dqs": "Dual quaternion (DQS)", "cor": "Centers of rotation (CoR)"}
COLOURS = {"lbs": "#b22222", "dqs": "#1f4e9a", "cor": "#2e8b3a"}
BENDS = (0.0, 90.0, 120.0, 135.0)
HEAT_TOP = 0.5        # heat-map scale (scene units): the cylinder's radius, the largest possible gap


def _import_dqskin():
    try:
        import dqskin  # noqa: F401
    except ModuleNotFoundError:                      # running from a checkout without the editable install
        sys.path.insert(0, str(REPO / "addon"))


def build_scene(name="candy_wrapper"):
    """An empty scene with the sample rig ``name`` and its LBS/DQS/CoR comparison; returns ``(rig, comparison)``."""
    import bpy

    _import_dqskin()
    from dqskin.blender import compare, sample_rigs

    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig = sample_rigs.build(name)
    comparison = compare.create_comparison(rig["mesh"], heat_range=HEAT_TOP if name == "candy_wrapper" else None,
                                           methods=METHODS, reference="dqs")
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
    for method in METHODS:
        m = comparison.metrics[method]
        row[f"{method}_volume"] = m.volume_ratio
        row[f"{method}_radius"] = m.min_joint_radius
        if method != "cor":                                   # Blender has no CoR to check against
            ours = comparison.positions[method]
            reference = skinning.armature_modifier_result(rig["mesh"], method)  # Blender's own
            gap = max(gap, float(np.abs(ours - reference).max()))
    row["max_displacement"] = comparison.differences["lbs"]           # |LBS - DQS|: the reference is DQS
    row["gap_to_blender"] = gap
    return row


def measure_table(angles=(0, 90, 135, 180)):
    """Rows (dicts) of volume ratio and minimum joint radius for LBS, DQS and CoR at each twist angle.

    Builds the scene afresh (``build_scene``). Keys: twist, lbs_volume, lbs_radius, dqs_volume,
    dqs_radius, cor_volume, cor_radius, max_displacement (largest |LBS - DQS|), gap_to_blender
    (largest |dqskin - Blender modifier| of LBS and DQS).
    """
    rig, comparison = build_scene()
    return [measure_row(rig, comparison, a) for a in angles]


def format_table(rows):
    """The candy wrapper's table as text, one line per angle."""
    lines = ["twist    LBS volume  LBS min radius    DQS volume  DQS min radius    CoR volume  CoR min radius"
             "    max |LBS-DQS|",
             "-----    ----------  --------------    ----------  --------------    ----------  --------------"
             "    -------------"]
    for r in rows:
        lines.append(f"{r['twist']:5.0f}    {r['lbs_volume']:10.4f}  {r['lbs_radius']:14.4f}    "
                     f"{r['dqs_volume']:10.4f}  {r['dqs_radius']:14.4f}    "
                     f"{r['cor_volume']:10.4f}  {r['cor_radius']:14.4f}    {r['max_displacement']:13.4f}")
    return "\n".join(lines)


# --- the elbow -------------------------------------------------------------------------------------

def set_bend(rig, degrees):
    """Go to the elbow's frame of ``degrees`` of bend (5 degrees a frame, subframes allowed) and check it."""
    import bpy

    start, end = rig["frame_start"], rig["frame_end"]
    top = 5.0 * (end - start)
    if not 0.0 <= degrees <= top:
        raise ValueError(f"bend {degrees} is outside the elbow action's 0-{top:g} degrees")
    frame = start + degrees / 5.0
    whole = math.floor(frame)
    bpy.context.scene.frame_set(whole, subframe=frame - whole)
    actual = math.degrees(rig["armature"].pose.bones["lower"].rotation_euler.z)
    if abs(actual - degrees) > 1e-3:
        raise RuntimeError(f"elbow: expected a bend of {degrees} at frame {frame}, the pose has {actual}")


def measure_bend(rig, comparison, degrees):
    """One elbow row at ``degrees`` of bend: per method volume, bulge and collapse (d'/d - 1 on the outer side)."""
    _import_dqskin()
    from dqskin.blender import compare

    set_bend(rig, degrees)
    comparison = compare.update_comparison(comparison)
    row = {"bend": float(degrees)}
    for method in METHODS:
        m = comparison.metrics[method]
        row[f"{method}_volume"] = m.volume_ratio
        row[f"{method}_bulge"] = m.bulge if m.bulge is not None else 0.0
        row[f"{method}_shrink"] = m.shrink if m.shrink is not None else 0.0
    return row


def measure_elbow(bends=BENDS):
    """Rows (dicts) of the elbow at each bend angle (see :func:`measure_bend`); builds the scene afresh."""
    rig, comparison = build_scene("elbow")
    return [measure_bend(rig, comparison, a) for a in bends]


def format_elbow_table(rows):
    """The elbow's table as text: bulge (largest d'/d - 1 on the outer side), collapse (smallest), volume."""
    head = "bend " + "".join(f"   {TITLES[m].split()[-1][1:-1]} bulge  collapse  volume" for m in METHODS)
    lines = [head, "-" * len(head)]
    for r in rows:
        cells = "".join(f"   {100 * r[m + '_bulge']:+8.1f}%  {100 * r[m + '_shrink']:+7.1f}%  {r[m + '_volume']:6.3f}"
                        for m in METHODS)
        lines.append(f"{r['bend']:4.0f} {cells}")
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
    """Put the camera in front of and a little above ``target`` (3,), looking at it (perspective)."""
    from mathutils import Vector

    camera.data.type = "PERSP"
    target = Vector(target)
    direction = Vector((0.35, -1.0, 0.55)).normalized()
    camera.location = target + distance * direction
    camera.rotation_euler = (-direction).to_track_quat("-Z", "Y").to_euler()


def aim_from_above(camera, target, width=3.3):
    """An orthographic camera straight above ``target`` (3,), ``width`` scene units across: the bend's plane."""
    from mathutils import Vector

    camera.data.type = "ORTHO"
    camera.data.ortho_scale = width
    camera.location = Vector(target) + Vector((0.0, 0.0, 5.0))
    camera.rotation_euler = (0.0, 0.0, 0.0)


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


def render_panels(rig, comparison, angles, folder, pose=None, panels=(*METHODS, "heat"), view="front"):
    """Render each method's copy at each angle; returns ``{(panel, angle): (H, W, 3) float image}``.

    ``pose(rig, angle)`` poses the rig (default: the candy wrapper's twist); ``panels`` are methods
    and "heat" (the LBS copy coloured by |LBS - DQS|); ``view`` "front" (perspective, from the front
    and above) or "top" (orthographic, from above, centred on the joint's bend).
    """
    import bpy
    import matplotlib.image

    _import_dqskin()
    from dqskin.blender import compare

    pose = pose or set_twist
    scene = bpy.context.scene
    setup_render(scene)
    camera = add_camera(scene)
    objects = comparison.objects
    for obj in (rig["mesh"], rig["armature"], *comparison.labels.values()):
        obj.hide_render = True                     # the original and the 3D labels: numbers go in the figure
    images = {}
    for degrees in angles:
        pose(rig, degrees)
        comparison = compare.update_comparison(comparison)
        for panel in panels:
            method = "lbs" if panel == "heat" else panel
            for other, obj in objects.items():
                obj.hide_render = other != method
                # the stripes show the twist; the heat row shows LBS coloured by |LBS - DQS|
                obj.data.color_attributes.active_color_name = compare.HEAT_ATTRIBUTE if panel == "heat" else "stripes"
            centre = np.array(objects[method].matrix_world.translation) + np.array([1.0, 0.0, 0.0])
            if view == "top":
                aim_from_above(camera, centre + np.array([0.0, 0.45, 0.0]))
            else:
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
    ("lbs", "Linear\n(LBS)", COLOURS["lbs"]),
    ("dqs", "Dual\nquaternion\n(DQS)", COLOURS["dqs"]),
    ("cor", "Centers of\nrotation\n(CoR)", COLOURS["cor"]),
    ("heat", "|LBS \u2212 DQS|\non the LBS\nshape", "#333333"),
)
ELBOW_ROWS = ROWS[:3]


def _candy_text(panel, row):
    if panel == "heat":
        return f"max |LBS \u2212 DQS| {row['max_displacement']:.3f}"
    return f"volume {row[panel + '_volume']:.3f}   min radius {row[panel + '_radius']:.3f}"


def _elbow_text(panel, row):
    return (f"bulge {100 * row[panel + '_bulge']:+.1f}%  collapse {100 * row[panel + '_shrink']:+.1f}%\n"
            f"volume {row[panel + '_volume']:.3f}")


def compose(images, rows, out_path, panel_rows=ROWS, key="twist", title=None, text=_candy_text, legend=True,
            footer=None):
    """One figure: a row per panel (methods, the heat map), a column per angle, numbers under each panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap, Normalize

    _import_dqskin()
    from dqskin.core.heatmap import heat_colours

    title = title or "Candy wrapper: a cylinder on two bones, the second twisted about its own axis"
    footer = footer or ("volume: ratio to rest.  min radius: smallest distance of the joint ring (weights 0.5 / 0.5) "
                        "from the joint's axis; 0.5 at rest.  Skinned by dqskin's engine.")
    lines = max(t(p, r).count("\n") for t in (text,) for p, _, _ in panel_rows for r in rows[:1]) + 1
    w, h = PANEL[0] / 100.0, PANEL[1] / 100.0
    margin_left, margin_top, gap = 1.35, 0.75, 0.25 + 0.17 * lines
    margin_bottom = 0.95 if legend else 0.45
    fig_w = margin_left + w * len(rows) + 0.2
    fig_h = margin_top + len(panel_rows) * (h + gap) + margin_bottom
    fig = plt.figure(figsize=(fig_w, fig_h), dpi=100)
    fig.text(0.5, 1.0 - 0.32 / fig_h, title, ha="center", va="center", fontsize=13, weight="bold")
    for i, (panel, label, colour) in enumerate(panel_rows):
        y = fig_h - margin_top - (i + 1) * h - i * gap                      # inches from the bottom
        fig.text(0.5 * margin_left / fig_w, (y + 0.5 * h) / fig_h, label, ha="center", va="center",
                 fontsize=11.5, weight="bold", color=colour, linespacing=1.3)
        for j, row in enumerate(rows):
            ax = fig.add_axes([(margin_left + j * w) / fig_w, y / fig_h, w / fig_w, h / fig_h])
            ax.imshow(images[(panel, row[key])], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"{key} {row[key]:g}\u00b0", fontsize=11)
            fig.text((margin_left + (j + 0.5) * w) / fig_w, (y - 0.08) / fig_h, text(panel, row),
                     ha="center", va="top", fontsize=9.5, family="monospace", linespacing=1.25)
    if legend:
        # the heat map's legend, in the colours Workbench shows (linear attribute, sRGB display)
        steps = np.linspace(0.0, 1.0, 256)
        cmap = ListedColormap(_srgb(heat_colours(steps, 1.0)[:, :3].astype(np.float64)))
        bar = fig.add_axes([(margin_left + 0.25 * w) / fig_w, 0.6 / fig_h, (len(rows) - 0.5) * w / fig_w,
                            0.11 / fig_h])
        scale = plt.cm.ScalarMappable(norm=Normalize(0.0, HEAT_TOP), cmap=cmap)
        colorbar = fig.colorbar(scale, cax=bar, orientation="horizontal")
        colorbar.ax.tick_params(labelsize=8)
        fig.text((margin_left + 0.25 * w) / fig_w - 0.01, 0.655 / fig_h, "per-vertex distance", ha="right",
                 va="center", fontsize=8.5)
    fig.text(0.5, 0.06 / fig_h, footer, ha="center", va="bottom", fontsize=8.5, color="#444444")
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def plot_curves(rows, out_path):
    """Volume ratio and minimum radius against twist angle, LBS, DQS and CoR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    twist = [r["twist"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    styles = {"lbs": ("o-", 3), "dqs": ("o-", 5), "cor": ("s--", 3)}       # CoR lies on DQS: keep both visible
    for method in METHODS:
        style, size = styles[method]
        for ax, key in ((ax1, "volume"), (ax2, "radius")):
            ax.plot(twist, [r[f"{method}_{key}"] for r in rows], style, ms=size, color=COLOURS[method],
                    label=TITLES[method])
    theory = np.radians(np.linspace(0.0, 180.0, 181)) / 2
    ax2.plot(np.degrees(2 * theory), 0.5 * np.cos(theory), "-", color="#bbbbbb", lw=5, zorder=0,
             label="0.5 cos(twist / 2)")
    ax1.set(xlabel="twist (degrees)", ylabel="volume / rest volume", title="Volume ratio", ylim=(0.0, 1.1))
    ax2.set(xlabel="twist (degrees)", ylabel="radius", title="Minimum radius of the joint ring", ylim=(0.0, 0.55))
    for ax in (ax1, ax2):
        ax.set_xticks(range(0, 181, 30))
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=9)
    fig.suptitle("Candy wrapper: LBS, DQS and CoR as the second bone twists (dqskin's engine)", fontsize=12)
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)


def plot_bend(rows, out_path):
    """The elbow: bulge and collapse (d'/d - 1 on the outer side) and volume ratio against the bend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bend = [r["bend"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    for method in METHODS:
        c = COLOURS[method]
        ax1.plot(bend, [100 * r[f"{method}_bulge"] for r in rows], "o-", ms=3, color=c,
                 label=f"{TITLES[method]}: bulge")
        ax1.plot(bend, [100 * r[f"{method}_shrink"] for r in rows], "v:", ms=3, color=c,
                 label=f"{TITLES[method]}: collapse")
        ax2.plot(bend, [r[f"{method}_volume"] for r in rows], "o-", ms=3, color=c, label=TITLES[method])
    ax1.axhline(0.0, color="#888888", lw=0.8)
    ax1.set(xlabel="bend (degrees)", ylabel="d' / d \u2212 1 (%)",
            title="Outer side of the bend: largest (bulge) and smallest (collapse)")
    ax2.set(xlabel="bend (degrees)", ylabel="volume / rest volume", title="Volume ratio")
    for ax in (ax1, ax2):
        ax.set_xticks(range(0, 136, 15))
        ax.grid(alpha=0.3)
    ax1.legend(loc="lower left", fontsize=7.5, ncol=1)
    ax2.legend(loc="lower left", fontsize=9)
    fig.suptitle("Elbow: LBS collapses, DQS bulges, CoR does neither (d, d': distance from the bones, "
                 "at rest and posed)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)


def run(out, angles=(0.0, 90.0, 135.0, 180.0), curve_step=5.0, log=print, bends=BENDS):
    """Build, measure, render, compose and plot both rigs; returns a dict.

    Keys: ``rows`` (candy-wrapper table rows at ``angles``), ``curve`` (rows every ``curve_step``
    degrees), ``images`` ({(panel, angle): (H, W, 3) float}, panel "lbs", "dqs", "cor" or "heat"),
    ``image_path``, ``plot_path``; for the elbow ``elbow_rows`` (at ``bends``), ``elbow_curve``,
    ``elbow_images``, ``elbow_image_path``, ``elbow_plot_path``; ``table_path``.
    """
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rig, comparison = build_scene()
    rows = [measure_row(rig, comparison, a) for a in angles]
    candy_text = format_table(rows)
    log("Candy wrapper (cylinder r = 0.5 on two bones, twisted), dqskin's engine:")
    log(candy_text)
    worst = max(r["gap_to_blender"] for r in rows)
    gap = f"largest difference from Blender's Armature modifier (LBS, DQS): {worst:.2e}"
    log(gap)
    with tempfile.TemporaryDirectory(prefix="dqskin_demo_") as scratch:
        images = render_panels(rig, comparison, angles, pathlib.Path(scratch))
    image_path = out / "candy_wrapper_compare.png"
    compose(images, rows, image_path)
    curve = [measure_row(rig, comparison, a) for a in np.arange(0.0, 180.0 + 1e-9, curve_step)]
    plot_path = out / "volume_vs_twist.png"
    plot_curves(curve, plot_path)

    rig, comparison = build_scene("elbow")
    elbow_rows = [measure_bend(rig, comparison, a) for a in bends]
    elbow_text = format_elbow_table(elbow_rows)
    log("")
    log("Elbow (the same cylinder, bent at the joint), outer side of the bend, d' / d - 1:")
    log(elbow_text)
    with tempfile.TemporaryDirectory(prefix="dqskin_demo_") as scratch:
        elbow_images = render_panels(rig, comparison, bends, pathlib.Path(scratch), pose=set_bend,
                                     panels=METHODS, view="top")
    elbow_image_path = out / "elbow_compare.png"
    compose(elbow_images, elbow_rows, elbow_image_path, panel_rows=ELBOW_ROWS, key="bend",
            title="Elbow: the cylinder bent at the joint, seen from above", text=_elbow_text, legend=False,
            footer="bulge / collapse: largest / smallest d'/d \u2212 1 on the outer side of the bend, d and d' a "
                   "vertex's distance from the bones at rest and posed.  Skinned by dqskin's engine.")
    top = 5.0 * (rig["frame_end"] - rig["frame_start"])
    elbow_curve = [measure_bend(rig, comparison, a) for a in np.arange(0.0, top + 1e-9, curve_step)]
    elbow_plot_path = out / "bulge_vs_bend.png"
    plot_bend(elbow_curve, elbow_plot_path)
    table_path = out / "tables.txt"
    table_path.write_text(f"Candy wrapper (twist)\n{candy_text}\n{gap}\n\nElbow (bend), outer side, d'/d - 1\n"
                          f"{elbow_text}\n")
    for path in (image_path, plot_path, elbow_image_path, elbow_plot_path, table_path):
        log(f"wrote {path}")
    return {"rows": rows, "curve": curve, "images": images, "image_path": image_path, "plot_path": plot_path,
            "elbow_rows": elbow_rows, "elbow_curve": elbow_curve, "elbow_images": elbow_images,
            "elbow_image_path": elbow_image_path, "elbow_plot_path": elbow_plot_path, "table_path": table_path}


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
        description="The demo: LBS, DQS and CoR side by side on the candy wrapper (twist) and the elbow (bend), "
                    "with tables and plots.")
    parser.add_argument("--out", default=str(REPO / "out" / "demo"), help="output folder (default out/demo)")
    parser.add_argument("--angles", type=float, nargs="+", default=[0.0, 90.0, 135.0, 180.0],
                        help="twist angles in degrees, 0-180, for the image and the table (default 0 90 135 180)")
    parser.add_argument("--bends", type=float, nargs="+", default=list(BENDS),
                        help="elbow bend angles in degrees, 0-135 (default 0 90 120 135)")
    args = parser.parse_args(argv)
    if not args.angles or any(not 0.0 <= a <= 180.0 for a in args.angles):
        parser.error("--angles must lie between 0 and 180 degrees")
    if not args.bends or any(not 0.0 <= a <= 135.0 for a in args.bends):
        parser.error("--bends must lie between 0 and 135 degrees")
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
    run(args.out, args.angles, bends=args.bends)
    print(f"done in {time.monotonic() - started:.1f} s")
    return 0


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
