# SPDX-License-Identifier: GPL-3.0-or-later
"""LBS, DQS and CoR side by side: result copies, labels, a displacement heat map and metrics.

:func:`create_comparison` makes, for one skinned mesh, a copy per method (any two or all of
"lbs", "dqs", "cor"; preview objects of :mod:`dqskin.blender.preview`, skinned by dqskin's
engine; the user's mesh is never touched), a text label under each, and a colour attribute on
each copy that maps the per-vertex distance of its result from the reference method's (chosen,
DQS by default) from blue (0) to red (the legend's top); the reference copy shows the largest
distance of any other copy from it, so with two methods both show the same map. Distances below
``dqskin.core.heatmap.same_tolerance`` (1e-5 of the rest bounding-box diagonal) are "the same":
when no vertex differs by more, every copy is blue and the legend says "same".
:func:`update_comparison` re-skins and re-measures for the current frame; :func:`remove_comparison`
removes exactly what was made. Both return a :class:`Comparison`.

Several meshes of one character (body, bracelet, eyes): :func:`create_comparisons` compares them
together. Each method's copies of all of them move by one shared offset, so each method's copy of
the whole character stands together, beside the other methods'; one label per method lists a line
per mesh; heat maps and metrics stay per mesh (a :class:`Comparison` each, sharing ``group`` and
the labels). :func:`update_comparisons` re-measures them all; :func:`remove_comparison` of any of
them removes the whole comparison; :func:`find_comparisons` rebuilds it.

Each result is measured by :mod:`dqskin.blender.measuring` (volume, the most collapsed joint's
radius, the joint bulge; what a mesh or pose does not define is "undefined", with the reason), and
each copy also by its largest displacement from the reference method's result and from rest. An
open mesh's volume is that of the mesh with its holes capped: the labels and the panel mark it
"(capped)", an approximation. A vertex that is NaN, infinite or at Blender's stand-in for infinity
(FLT_MAX) is refused, naming the mesh and the first such vertex, before anything is made.

Everything is in the mesh object's local space, where the Armature modifier writes its result.
The colour ramp is ``dqskin.core.heatmap``.
"""
from __future__ import annotations

import math
import uuid
from dataclasses import asdict, dataclass, field

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..core import metrics
from ..core.heatmap import heat_colours, heat_top
from ..errors import SkinningError
from . import measuring, owned

__all__ = [
    "LABELS",
    "SHORT_LABELS",
    "NAMES",
    "METHODS",
    "DEFAULT_METHODS",
    "HEAT_ATTRIBUTE",
    "skin_positions",
    "create_method_preview",
    "update_method_preview",
    "Comparison",
    "add_label",
    "show_metrics",
    "create_comparison",
    "create_comparisons",
    "update_comparison",
    "update_comparisons",
    "remove_comparison",
    "find_comparison",
    "find_comparisons",
    "source_of",
    "check_methods",
]

#: What the 3D labels under the copies say.
LABELS = {"lbs": "Linear (LBS)", "dqs": "Dual quaternion (DQS)", "cor": "Centers of rot. (CoR)"}
#: Column heads of the sidebar (its default width fits about 3 x 5 characters beside a name).
SHORT_LABELS = {"lbs": "LBS", "dqs": "DQS", "cor": "CoR"}
#: The full names, for tooltips.
NAMES = {"lbs": "Linear blend skinning", "dqs": "Dual quaternion skinning (Preserve Volume)",
         "cor": "Centers of Rotation skinning (Le & Hodgins 2016)"}
METHODS = ("lbs", "dqs", "cor")
DEFAULT_METHODS = METHODS
HEAT_ATTRIBUTE = "dqskin_displacement"
_ROLE = "dqskin_compare_role"          # custom property on every object a comparison makes
_SOURCE = "dqskin_compare_source"      # ... naming the compared mesh object
_REFERENCE = "dqskin_compare_reference"  # on every copy: the method the heat map measures from
_GROUP = "dqskin_compare_group"        # on every copy and label: the comparison's id (one for meshes compared together)
_ORDER = "dqskin_compare_order"        # on every copy: its mesh's place in that comparison (the labels' line order)


def check_methods(methods, reference=None):
    """``(methods tuple in METHODS order, reference)``, checked (SkinningError): two or three of
    METHODS, each once, as a sequence or one string "lbs,cor"; ``reference`` defaults to DQS (else
    the first)."""
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    given = [str(m) for m in methods]
    methods = tuple(m for m in METHODS if m in set(given))
    if set(given) - set(METHODS) or len(methods) < 2 or len(given) > len(methods):
        raise SkinningError(f"compare needs two or three of {', '.join(METHODS)}, each once; "
                            f"got {', '.join(given) or 'none'}")
    if reference is None:
        reference = "dqs" if "dqs" in methods else methods[0]
    if reference not in methods:
        raise SkinningError(f"the heat map's reference '{reference}' is not one of the compared methods "
                            f"({', '.join(methods)})")
    return methods, reference


# --- skinning one method ----------------------------------------------------------------------------

def skin_positions(mesh_object, method, depsgraph=None) -> np.ndarray:
    """(N, 3) float32: ``mesh_object`` skinned by ``method`` ("lbs", "dqs", "cor", "blend"), mesh-local:
    ``dqskin.skin(mesh_object, method=method)``."""
    from . import skinning

    return skinning.skin(mesh_object, method=method, depsgraph=depsgraph)


def create_method_preview(mesh_object, method, name=None, location_offset=(0.0, 0.0, 0.0), bind=None,
                          depsgraph=None, blend_group=None):
    """``dqskin.blender.preview.create_preview`` of ``method``; keep it up to date with
    :func:`update_method_preview`."""
    from . import preview

    return preview.create_preview(mesh_object, method, name=name, location_offset=location_offset,
                                  blend_group=blend_group, bind=bind, depsgraph=depsgraph)


def update_method_preview(obj, method, depsgraph=None) -> np.ndarray:
    """Re-skin a preview made by :func:`create_method_preview`; (N, 3) float32 written into it."""
    from . import preview

    return preview.update_preview_positions(obj, depsgraph=depsgraph)


@dataclass
class Comparison:
    """One mesh's side-by-side comparison, as :func:`create_comparison` and :func:`update_comparison`
    leave it (the objects live in the file; :func:`find_comparison` rebuilds this from them).

    source : the compared mesh object
    objects, labels : ``{method: object}``, the result copies and their text labels, per compared
        method ("lbs", "dqs", "cor")
    metrics : ``{method: Metrics}`` at the last update
    reference : the method the heat map measures from
    max_displacement : the largest distance of a vertex from the reference's (over the copies)
    differences : ``{method: largest distance from the reference}`` (0 for the reference itself)
    rest_min_joint_radius : the rest radius of the most collapsed joint (of the method whose radius ratio
        is smallest: the joint the Metrics panel names), else the smallest at rest (None without joints)
    heat_range : ``(0.0, top)`` of the heat map's scale; top 0: every copy agrees with the
        reference to within ``tolerance`` ("same")
    tolerance : the "same" tolerance (``heatmap.same_tolerance`` of the rest mesh)
    positions : ``{method: (N, 3) float32}`` results; rest : (N, 3) float64, after shape keys;
    joints : the :class:`~dqskin.blender.measuring.JointSet` list (these three: None when rebuilt by
        :func:`find_comparison`)
    group : the id shared by the meshes compared together (:func:`create_comparisons`); their
        labels are shared: one per method, a line per mesh
    """

    source: object
    objects: dict
    labels: dict
    metrics: dict = field(default_factory=dict)
    reference: str = "dqs"
    differences: dict = field(default_factory=dict)
    tolerance: float = 0.0
    max_displacement: float | None = None
    rest_min_joint_radius: float | None = None
    heat_range: tuple | None = None
    positions: dict | None = field(default=None, repr=False)
    rest: np.ndarray | None = field(default=None, repr=False)
    joints: list | None = field(default=None, repr=False)
    group: str = ""


# --- the heat map ------------------------------------------------------------------------------------

def _set_heat(obj, colours):
    attributes = obj.data.color_attributes
    attribute = attributes.get(HEAT_ATTRIBUTE)
    if attribute is None or attribute.domain != "POINT" or attribute.data_type != "FLOAT_COLOR":
        if attribute is not None:
            attributes.remove(attribute)
        attribute = attributes.new(HEAT_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    attribute.data.foreach_set("color", colours.ravel())
    attributes.active_color = attribute
    if hasattr(attributes, "render_color_index"):
        attributes.render_color_index = attributes.active_color_index
    obj.data.update()


# --- the comparison ----------------------------------------------------------------------------------

def _view_matrix(view_rotation):
    """(3, 3) rotation: the labels' axes (reading direction, up, towards the viewer), world space.

    ``view_rotation``: a 3D view's ``region_data.view_rotation`` (quaternion or 3x3), or None for
    the front view (looking along +Y, Z up), which is what a batch render's camera shows.
    """
    if view_rotation is None:
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    if hasattr(view_rotation, "to_matrix"):
        view_rotation = view_rotation.to_matrix()
    return np.array(view_rotation, dtype=np.float64).reshape(3, 3)


def _corners(objects):
    """(8 K, 3) world corners of the bounding boxes of ``objects`` (one object or several)."""
    objects = [objects] if isinstance(objects, bpy.types.Object) else list(objects)
    corners = [(_world_matrix(o) @ Vector(c))[:] for o in objects for c in o.bound_box]
    return np.array(corners, dtype=np.float64).reshape(-1, 3)


def _default_offset(mesh_objects, axes):
    """Side by side along the view's right (world X in the front view): one bounding-box
    width (of all ``mesh_objects`` together: a character's body, bracelet and eyes move as one)
    along it and a third apart."""
    right = axes[:, 0]
    corners = _corners(mesh_objects)
    if not len(corners):
        return tuple(1.35 * right)
    width = float(np.ptp(corners @ right))
    size = float(np.ptp(corners, axis=0).max())
    return tuple(max(width, 0.25 * size, 1e-3) * 1.35 * right)


#: Label lines, longest first line included (see :func:`_label_text`): what the size must fit.
_LABEL_CHARACTERS = max(len(t) for t in LABELS.values())
#: Width of a character of Blender's built-in font, as a fraction of the text size (measured ~0.5).
_CHARACTER_WIDTH = 0.55


def _label_size(mesh_objects, offset, characters=_LABEL_CHARACTERS):
    """Text height: a fifth of the meshes' largest dimension (world), but narrow enough that the
    longest line (``characters``) stays inside one step between the copies (so neighbouring
    labels never overlap)."""
    step = max(math.hypot(*offset), 1e-3)
    corners = _corners(mesh_objects)
    largest = max(float(np.ptp(corners, axis=0).max()) if len(corners) else 0.0, 1e-3)
    return min(0.2 * largest, 0.9 * step / (_CHARACTER_WIDTH * characters))


#: How far a copy may be moved (``dqskin.validate``'s coordinate bound, which the preview checks).
_MAX_OFFSET = 1e6


def _local_offset(mesh_object, offset):
    """The world step ``offset`` in the axes ``mesh_object.location`` moves in (its parent's,
    parent inverse and bone included): a mesh parented to an armature scaled 0.01 (an FBX import)
    still moves its copies one world step. World axes without a parent, or when that frame is singular."""
    frame = np.array(mesh_object.matrix_world @ mesh_object.matrix_basis.inverted_safe())[:3, :3]
    if not np.isfinite(frame).all() or abs(np.linalg.det(frame)) < 1e-12:
        return tuple(offset)
    return tuple(float(x) for x in np.linalg.solve(frame, np.asarray(offset, dtype=np.float64)))


def _new_label(name, text, size, scene, axes):
    """A text object reading ``text``, facing the viewer of ``axes`` (see :func:`_view_matrix`)."""
    fonts_before = set(bpy.data.fonts)
    curve = bpy.data.curves.new(name, type="FONT")
    curve.body = text
    curve.align_x = "CENTER"
    curve.align_y = "TOP"
    curve.size = size
    label = bpy.data.objects.new(name, curve)
    label["dqskin_loaded_font"] = curve.font is not None and curve.font not in fonts_before
    owned.link(label, scene)  # dqskin's own collection, never an overridden or linked one
    label.rotation_mode = "QUATERNION"
    label.rotation_quaternion = Matrix(axes.tolist()).to_quaternion()
    return label


def _world_matrix(obj):
    """``obj``'s world matrix from its own channels (``matrix_world`` waits for a depsgraph update)."""
    basis = obj.matrix_basis
    if obj.parent is None:
        return basis
    return obj.parent.matrix_world @ obj.matrix_parent_inverse @ basis


def _place_label(label, obj):
    """Centre the label under the object (or the objects, together) as the label's viewer sees it,
    on the viewer's side."""
    corners = _corners(obj)
    if len(corners) == 0:
        return
    axes = np.array(label.rotation_quaternion.to_matrix())
    along = corners @ axes                      # columns: right, up, towards the viewer
    centre = 0.5 * (along.min(axis=0) + along.max(axis=0))
    local = np.array([centre[0], along[:, 1].min() - 0.4 * label.data.size, along[:, 2].max()])
    label.location = tuple(axes @ local)


def _number_text(value, sign=""):
    """A metric for a label: 3 decimals, or 4 significant digits when that would be unreadable."""
    value = 0.0 if abs(value) < 5e-4 else value          # no "-0.000"
    return f"{value:{sign}.3f}" if abs(value) < 1e4 else f"{value:{sign}.4g}"


def _volume_text(m):
    capped = "" if m.volume_closed else " (capped)"
    return "undefined" if m.volume_ratio is None else _number_text(m.volume_ratio) + capped


def _joint_texts(m, radius_name):
    """The smallest joint radius and the joint bulge as label parts (``*``: measured over the other
    joints; "undefined" where neither could be measured); those it has."""
    parts = []
    for key, value, text in (("min_joint_radius", m.min_joint_radius, radius_name), ("bulge", m.bulge, "bulge")):
        if value is not None:
            parts.append(f"{text} {_number_text(value, '+' if key == 'bulge' else '')}"
                         + ("*" if key in m.undefined else ""))
        elif key in m.undefined:
            parts.append(f"{text} undefined")
    return parts


def _label_text(method, m):
    lines = [LABELS[method], f"volume {_volume_text(m)}"] + _joint_texts(m, "min radius")
    return "\n".join(lines)  # short lines: the text can be large without overlapping


#: The longest usual lines of a shared label (see :func:`_group_label_text`), with a little room:
#: after the mesh's name, and the second line.
_NAME_LINE_CHARACTERS = len(": volume 0.000") + 1
_ROW_CHARACTERS = len("radius 0.000, bulge +0.000") + 2


def _group_label_text(method, rows):
    """A shared label (several meshes compared together): the method, then per mesh ``(name, Metrics
    or None)`` a line "name: volume ratio" and one of its smallest joint radius and joint bulge
    (those it has; "undefined" where they cannot be measured). Short lines keep the text large."""
    lines = [LABELS[method]]
    for name, m in rows:
        if m is None:
            lines.append(f"{name}: -")
            continue
        lines.append(f"{name}: volume {_volume_text(m)}")
        parts = _joint_texts(m, "radius")
        if parts:
            lines.append(", ".join(parts))
    return "\n".join(lines)


def add_label(shown, method, offset, scene=None):
    """A label like a comparison's own, for ``shown`` (an object showing ``method``'s result):
    the method's name under it, facing the front view, sized for copies ``offset`` apart.

    For results dqskin does not make itself (a batch render of Blender's Armature modifier);
    it is not part of any comparison (:func:`find_comparison` does not see it). Set its numbers
    with :func:`show_metrics`.
    """
    axes = _view_matrix(None)
    size = _label_size(shown, offset)
    label = _new_label(f"{shown.name}_label", LABELS[method], size, scene or bpy.context.scene, axes)
    _place_label(label, shown)
    return label


def show_metrics(label, method, measured, shown):
    """Write ``measured`` (from :func:`dqskin.blender.measuring.measure`) into ``label`` and keep it
    under ``shown``; with ``measured`` None, only keep it there (its text as it was)."""
    if measured is not None:
        label.data.body = _label_text(method, measured)
    _place_label(label, shown)


def source_of(obj):
    """The mesh object that ``obj`` (a comparison copy or label) was made for, else None."""
    source = obj.get(_SOURCE) if obj is not None else None
    return source if isinstance(source, bpy.types.Object) else None


def _number_or_none(value):
    """A stored metric back: NaN (how a custom property holds None) is None."""
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else value


def _stored_metrics(obj):
    """``(Metrics, {stored key: value})`` from a copy's ``obj["dqskin_metrics"]``; ``(None, {})`` before
    its first update."""
    if obj is None or "dqskin_metrics" not in obj:
        return None, {}
    stored = {k: _number_or_none(obj["dqskin_metrics"][k]) for k in obj["dqskin_metrics"].keys()}
    values = {k: v for k, v in stored.items() if k in measuring.METRIC_FIELDS}
    if "volume_closed" in values:
        values["volume_closed"] = bool(values["volume_closed"])
    undefined = values.get("undefined")
    values["undefined"] = {str(k): str(v) for k, v in undefined.items()} if undefined is not None else {}
    values.setdefault("volume_ratio", None)
    return measuring.Metrics(**values), stored


def _made_for(group):
    """Every object of the comparison ``group``: ``(copies by (order, source name), labels by method)``."""
    copies, labels = [], {}
    for obj in bpy.data.objects:
        if obj.get(_GROUP) != group or not obj.get(_ROLE):
            continue
        role = obj[_ROLE]
        if role.startswith("label_"):
            labels[role[len("label_"):]] = obj
        else:
            copies.append(obj)
    return copies, labels


def find_comparison(mesh_object) -> Comparison | None:
    """The :class:`Comparison` made for ``mesh_object`` in this file, rebuilt from its objects; or None.

    Its metrics and heat range are those stored on the copies at their last update (no
    ``min_joint``, ``positions``, ``rest`` or ``joints``: :func:`update_comparison` makes them).
    When the mesh was compared together with others (:func:`create_comparisons`), its labels are
    the shared ones; :func:`find_comparisons` gives all of them.
    """
    made = [o for o in bpy.data.objects if o.get(_SOURCE) == mesh_object and o.get(_ROLE)]
    if not made:
        return None
    group = next((o[_GROUP] for o in made if o.get(_GROUP) and not o[_ROLE].startswith("label_")), "")
    roles = {o[_ROLE]: o for o in made}
    if group:
        roles.update({f"label_{m}": label for m, label in _made_for(group)[1].items()})
    methods = tuple(m for m in METHODS if m in roles or f"label_{m}" in roles)
    comparison = Comparison(source=mesh_object, objects={m: roles.get(m) for m in methods},
                            labels={m: roles.get(f"label_{m}") for m in methods}, group=group)
    for m in methods:
        obj = comparison.objects[m]
        if obj is None:
            continue
        comparison.reference = obj.get(_REFERENCE, comparison.reference)
        if "dqskin_heat_range" in obj:
            comparison.heat_range = tuple(obj["dqskin_heat_range"])
        measured, stored = _stored_metrics(obj)
        if measured is None:
            continue
        comparison.metrics[m] = measured
        comparison.max_displacement = stored.get("max_displacement")
        comparison.rest_min_joint_radius = stored.get("rest_min_joint_radius")
        if stored.get("difference") is not None:
            comparison.differences[m] = stored["difference"]
        comparison.tolerance = stored.get("tolerance") or 0.0
    return comparison


def _members(group):
    """The meshes compared together in ``group``, in their order."""
    order = {}
    for obj in _made_for(group)[0]:
        source = source_of(obj)
        if source is not None:
            order.setdefault(source, obj.get(_ORDER, 0))
    return sorted(order, key=lambda m: (order[m], m.name))


def find_comparisons(mesh_object) -> list:
    """Every :class:`Comparison` of the meshes compared together with ``mesh_object`` (itself
    included, in their order); [] when it has none."""
    comparison = find_comparison(mesh_object)
    if comparison is None:
        return []
    if not comparison.group:
        return [comparison]
    return [c for c in (find_comparison(m) for m in _members(comparison.group)) if c is not None]


def create_comparison(mesh_object, offset=None, heat_range=None, depsgraph=None,
                      view_rotation=None, methods=DEFAULT_METHODS, reference=None) -> Comparison:
    """Make the side-by-side comparison of ``mesh_object`` (an Armature-skinned mesh) and measure it.

    methods : two or three of "lbs", "dqs", "cor" (or one string "lbs,cor"), shown in that order
        left to right; reference : the method the heat map measures from (default "dqs" when
        compared, else the first).
    offset : (3,) world step from the mesh to the first copy and from each copy to the next
        (taken into the mesh's parent's axes, so a scaled or turned parent does not shrink or
        turn it); default one bounding-box width and a third along the view's right.
    heat_range : fixed top of the heat map's scale (scene units); None uses each frame's largest
        distance from the reference ("same", all blue, when it is below the tolerance).
    view_rotation : the 3D view's ``region_data.view_rotation`` when made from the UI: the labels
        face that view and the default offset runs along its right; None: the front view (-Y).
    Returns the :class:`Comparison`, measured at the current frame. Metrics and legend are also
    stored on the copies (``obj["dqskin_metrics"]``, ``obj["dqskin_heat_range"]``). An existing
    comparison of the same mesh is replaced (with the meshes compared together with it). CoR
    computes its rotation centres here (the bind). :func:`create_comparisons` does several meshes.
    """
    return create_comparisons([mesh_object], offset=offset, heat_range=heat_range, depsgraph=depsgraph,
                              view_rotation=view_rotation, methods=methods, reference=reference)[0]


def create_comparisons(mesh_objects, offset=None, heat_range=None, depsgraph=None,
                       view_rotation=None, methods=DEFAULT_METHODS, reference=None) -> list:
    """Compare several meshes of one character together (body, bracelet, eyes); a :class:`Comparison`
    per mesh, in their order.

    Each method's copies of all the meshes share one offset (the default: from the bounding box of
    all of them), so each method's copy of the whole character stands together, beside the others.
    One label per method under its copies, with a line per mesh (its volume ratio, smallest joint
    radius and bulge); heat maps per mesh against the reference; metrics per mesh. The arguments
    are :func:`create_comparison`'s. Every mesh is checked (weights, rest data) before an existing
    comparison of any of them is replaced or anything is made; on a failure nothing is left.
    """
    from . import preview
    from .bind import read_bind

    meshes = list(dict.fromkeys(mesh_objects))                # each once, in the given order
    if not meshes:
        raise SkinningError("compare: no mesh given; select a skinned mesh or its armature")
    methods, reference = check_methods(methods, reference)
    binds = [read_bind(mesh_object) for mesh_object in meshes]  # once, for every copy and the joints
    for mesh_object, bind in zip(meshes, binds):
        measuring.rest_data(mesh_object, bind)                  # refuses bad meshes before anything changes
    axes = _view_matrix(view_rotation)
    if offset is None:
        bpy.context.evaluated_depsgraph_get()                     # bounding boxes after the latest edits
        offset = _default_offset(meshes, axes)
    offset = tuple(float(x) for x in offset)
    steps = [_local_offset(mesh_object, offset) for mesh_object in meshes]
    for mesh_object, local in zip(meshes, steps):
        far = len(methods) * max(abs(x) for x in local)
        if not far <= _MAX_OFFSET:
            raise SkinningError(f"{mesh_object.name}: its last copy would stand {far:.3g} from it (in its "
                                f"parent's units), beyond the {_MAX_OFFSET:.0e} a copy may be moved; the mesh is "
                                "that large: scale it down to compare it, or give a smaller offset")
    for mesh_object in meshes:
        if find_comparison(mesh_object) is not None:
            remove_comparison(mesh_object)
    scene = bpy.context.scene
    group = uuid.uuid4().hex
    made = []
    try:
        comparisons = []
        for order, (mesh_object, bind, local) in enumerate(zip(meshes, binds, steps)):
            objects = {}
            for step, method in enumerate(methods, start=1):
                obj = create_method_preview(
                    mesh_object, method, name=f"{mesh_object.name}_{method.upper()}",
                    location_offset=tuple(step * x for x in local), bind=bind, depsgraph=depsgraph)
                made.append(obj)
                obj[_SOURCE], obj[_ROLE], obj[_REFERENCE] = mesh_object, method, reference
                obj[_GROUP], obj[_ORDER] = group, order
                obj["dqskin_fixed_heat_range"] = -1.0 if heat_range is None else float(heat_range)
                objects[method] = obj
            comparisons.append(Comparison(source=mesh_object, objects=objects, labels={}, reference=reference,
                                          group=group))
        several = len(meshes) > 1
        characters = max([_LABEL_CHARACTERS, _ROW_CHARACTERS if several else 0]
                         + [len(m.name) + _NAME_LINE_CHARACTERS for m in meshes if several])
        size = _label_size(meshes, offset, characters)
        labels = {}
        for method in methods:
            label = _new_label(f"{meshes[0].name}_{method.upper()}_label", LABELS[method], size, scene, axes)
            made.append(label)
            label[_SOURCE], label[_ROLE], label[_GROUP] = meshes[0], f"label_{method}", group
            labels[method] = label
        for comparison in comparisons:
            comparison.labels = labels
        return update_comparisons(comparisons, depsgraph=depsgraph)
    except Exception:
        fonts = []
        for obj in made:
            if not _alive(obj):
                continue
            if preview.is_preview(obj):
                fonts += preview.remove_preview(obj) or []
            else:
                fonts += _remove_object(obj)
        _remove_unused_fonts(fonts)
        raise


def _comparison_of(comparison_or_mesh):
    if isinstance(comparison_or_mesh, Comparison):
        return comparison_or_mesh
    return find_comparison(comparison_or_mesh)


def update_comparisons(comparisons, depsgraph=None, measure=True) -> list:
    """:func:`update_comparison` of each (Comparisons or meshes), the shared labels written once.

    ``measure=False``: only re-skin the copies and put the labels under them again, with their last
    text (no metrics, no heat map): what a camera needs to see where the copies go over the frames,
    at a fraction of the cost (a character's bulge measure is most of an update)."""
    depsgraph = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    if measure:
        updated = [update_comparison(c, depsgraph=depsgraph, relabel=False) for c in comparisons]
    else:
        updated = [_comparison_of(c) for c in comparisons]
        for given, comparison in zip(comparisons, updated):
            if comparison is None or not all(_alive(o) for o in comparison.objects.values()):
                raise SkinningError(f"{getattr(given, 'name', given)}: its comparison or a copy of it is gone; "
                                    "remove the comparison and compare again")
            for method, obj in comparison.objects.items():
                update_method_preview(obj, method, depsgraph)
    relabelled = set()
    for comparison in updated:
        if not comparison.group or comparison.group not in relabelled:
            relabelled.add(comparison.group)
            _relabel(comparison, text=measure)
    return updated


def _relabel(comparison, text=True):
    """Write the labels of ``comparison``: its own numbers, or with meshes compared together, a
    line per mesh from each one's last stored metrics; each label under its method's copies
    (``text=False``: only put them there)."""
    if comparison.group:
        copies, labels = _made_for(comparison.group)
        labels = {m: labels.get(m) or comparison.labels.get(m) for m in set(labels) | set(comparison.labels)}
    else:
        copies, labels = list(comparison.objects.values()), dict(comparison.labels)
    members = _members(comparison.group) if comparison.group else [comparison.source]
    for method, label in labels.items():
        if label is None or not _alive(label):
            continue
        shown = [o for o in copies if o.get(_ROLE) == method and _alive(o)]
        if text:
            body = _label_body(comparison, method, members, shown)
            if body is None:  # (nothing measured yet)
                continue
            label.data.body = body
        if shown:
            _place_label(label, shown)


def _label_body(comparison, method, members, shown):
    """The text of ``method``'s label: this comparison's numbers, or with several ``members`` (meshes
    compared together) a line per mesh from each one's stored metrics; None when nothing is measured."""
    if len(members) == 1:
        measured = comparison.metrics.get(method) if members[0] == comparison.source else None
        measured = measured or _stored_metrics(shown[0] if shown else None)[0]
        return None if measured is None else _label_text(method, measured)
    by_source = {source_of(o): o for o in shown}
    return _group_label_text(method, [(m.name, _stored_metrics(by_source.get(m))[0]) for m in members])


def _collapsed_rest_radius(static, measured):
    """The rest radius of ``measuring.most_collapsed``'s joint, else the smallest rest radius of ``static``'s
    joints (None without joints)."""
    rest = {j.child: j.rest_radius for j in static.joints}
    collapsed = measuring.most_collapsed(measured)
    if collapsed is not None and collapsed[2] in rest:
        return rest[collapsed[2]]
    return min(rest.values(), default=None)


def update_comparison(comparison_or_mesh, depsgraph=None, relabel=True) -> Comparison:
    """Re-skin every copy for the current frame, recolour the heat map, re-measure, relabel.

    Takes the :class:`Comparison` :func:`create_comparison` returned, or the compared mesh
    object. Returns the comparison with every field fresh. With meshes compared together, only
    this mesh's copies are re-skinned; the shared labels show each mesh's last numbers
    (:func:`update_comparisons` updates them all). ``relabel=False`` leaves the labels alone.
    """
    from . import preview

    comparison = _comparison_of(comparison_or_mesh)
    if comparison is None:
        raise SkinningError(f"{comparison_or_mesh.name}: no comparison to update; create one first")
    mesh_object = comparison.source
    objects = comparison.objects
    methods = tuple(m for m in METHODS if m in objects)
    for method in methods:
        if not _alive(objects.get(method)):
            raise SkinningError(f"{mesh_object.name}: the comparison's {LABELS[method]} copy is gone; "
                                "remove the comparison and compare again")
    reference = comparison.reference if comparison.reference in methods else methods[0]
    depsgraph = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    results = {m: update_method_preview(objects[m], m, depsgraph) for m in methods}
    bind = preview.preview_skinner(objects[methods[0]]).bind  # current: the update checked it
    static = measuring.rest_data(mesh_object, bind)
    measured = {m: measuring.measure(mesh_object, results[m], depsgraph, bind=bind) for m in methods}
    for m in methods:
        moved = metrics.displacement(results[m], static.rest)
        measured[m].max_displacement_from_rest = float(moved.max()) if len(moved) else 0.0
    distance = {m: metrics.displacement(results[m], results[reference]) for m in methods if m != reference}
    distance[reference] = np.max(np.stack(list(distance.values())), axis=0)
    differences = {m: (float(d.max()) if len(d) else 0.0) for m, d in distance.items()}
    differences[reference] = 0.0
    max_displacement = max(differences.values())
    rest_radius = _collapsed_rest_radius(static, measured)
    fixed = float(objects[methods[0]].get("dqskin_fixed_heat_range", -1.0))
    top = heat_top(max_displacement, static.tolerance, fixed if fixed > 0.0 else None)
    for method in methods:
        obj = objects[method]
        _set_heat(obj, heat_colours(distance[method], top, floor=static.tolerance))
        stored = {k: (float("nan") if v is None else v) for k, v in asdict(measured[method]).items()
                  if k not in ("min_joint", "bulge_joint")}
        stored["volume_closed"] = float(measured[method].volume_closed)
        stored["max_displacement"] = max_displacement
        stored["difference"] = differences[method]
        stored["tolerance"] = static.tolerance
        stored["rest_min_joint_radius"] = float("nan") if rest_radius is None else float(rest_radius)
        obj["dqskin_metrics"] = stored
        obj["dqskin_heat_range"] = (0.0, top)
        obj[_REFERENCE] = reference
    comparison.metrics = measured
    comparison.reference = reference
    comparison.differences = differences
    comparison.tolerance = static.tolerance
    comparison.max_displacement = max_displacement
    comparison.rest_min_joint_radius = rest_radius
    comparison.heat_range = (0.0, top)
    comparison.positions = results
    comparison.rest = static.rest
    comparison.joints = static.joints
    if relabel:
        _relabel(comparison)
    return comparison


def _alive(obj):
    """True while ``obj`` still exists (a removed object's Python wrapper raises ReferenceError)."""
    try:
        return obj is not None and obj.name in bpy.data.objects and bpy.data.objects[obj.name] == obj
    except ReferenceError:
        return False


def _font_in_use(font):
    """True when some data-block still uses ``font``, by ``bpy.data.user_map`` (``font.users`` is not
    reliable for the built-in font: Blender 3.4 keeps a stale user on it after its last text goes)."""
    return bool(bpy.data.user_map(subset=[font]).get(font))


def _remove_object(obj):
    """Remove ``obj`` and its data when nothing else uses it; returns the built-in fonts it loaded
    (the first text in a file loads one), for :func:`_remove_unused_fonts` once all labels are gone."""
    data = obj.data
    fonts = []
    if isinstance(data, bpy.types.TextCurve) and obj.get("dqskin_loaded_font"):
        fonts = [f for f in (data.font, data.font_bold, data.font_italic, data.font_bold_italic)
                 if f is not None]
    bpy.data.objects.remove(obj, do_unlink=True)
    if data is not None and data.users == 0:
        if isinstance(data, bpy.types.Curve):
            bpy.data.curves.remove(data)
        elif isinstance(data, bpy.types.Mesh):
            bpy.data.meshes.remove(data)
    return [f for f in fonts if f.filepath == "<builtin>"]


def _remove_unused_fonts(fonts):
    for font in set(fonts):
        if not _font_in_use(font):
            font.user_clear()                      # only the stale count is left; see _font_in_use
            bpy.data.fonts.remove(font)


def remove_comparison(comparison_or_mesh) -> list:
    """Remove the copies, labels and heat maps a comparison made; nothing else. No comparison: no-op.

    With meshes compared together (:func:`create_comparisons`), the whole comparison goes: every
    mesh's copies and the shared labels. Returns the compared meshes whose copies were removed.
    """
    from . import preview

    comparison = _comparison_of(comparison_or_mesh)
    if comparison is None:
        return []
    copies = list(comparison.objects.values())
    labels = list(comparison.labels.values())
    if comparison.group:
        group_copies, group_labels = _made_for(comparison.group)
        copies += group_copies
        labels += list(group_labels.values())
    sources = list(dict.fromkeys(s for s in (source_of(o) for o in copies if _alive(o)) if s is not None))
    fonts = []
    for label in dict.fromkeys(o for o in labels if o is not None):
        if _alive(label):
            fonts += _remove_object(label)
    _remove_unused_fonts(fonts)
    for obj in dict.fromkeys(o for o in copies if o is not None):
        if _alive(obj):
            preview.remove_preview(obj)
    owned.tidy()
    return sources or [comparison.source]
