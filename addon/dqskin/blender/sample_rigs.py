# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the sample rigs: a text definition (TOML) becomes a Blender scene.

A definition (``sample_rigs/<name>.toml``, format in ``sample_rigs/README.md``) gives the bones,
the mesh (a procedural cylinder from :mod:`dqskin.core.meshes`, or a glTF file), the weight rule
and the keyed poses. :func:`build` runs these passes:

1. ``find_definition``   the name or path -> a ``.toml`` file;
2. ``load_definition``   TOML -> a checked ``dict`` (no Blender involved);
3. ``_build_armature``   armature object and bones in edit mode;
4. ``_build_mesh``       mesh object, vertex groups from the weight rule, Armature modifier;
5. ``_key_poses``        one keyframe per pose and channel, an action on the armature;
6. ``_set_frame_range``  the scene's frame range from the definition.

A glTF rig replaces 3-5 by Blender's bundled glTF importer. Works in Blender 3.4 to 5.0: bones
are keyed with ``keyframe_insert`` (which makes a slotted action in 4.4+), then every key of the
armature's F-curves gets the definition's interpolation.
"""
from __future__ import annotations

import contextlib
import math
import os
import pathlib

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python < 3.11 (no supported Blender ships one)
    tomllib = None

import bpy
import mathutils
import numpy as np

from .. import validate
from ..core import meshes
from . import actions, transaction
from ..errors import SampleRigError

__all__ = ["available", "find_definition", "load_definition", "build", "definition_dirs", "SampleRigError",
           "ROTATION_MODES"]

#: Where definitions live: inside the package (the add-on zip) first, then the source checkout.
_PACKAGE_DIR = pathlib.Path(__file__).resolve().parents[1] / "sample_rigs"
_CHECKOUT_DIR = pathlib.Path(__file__).resolve().parents[3] / "sample_rigs"

_MESH_TYPES = ("cylinder", "gltf")
_WEIGHT_RULES = ("band", "nearest", "gltf")
_INTERPOLATIONS = ("CONSTANT", "LINEAR", "BEZIER")
_EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
#: Rotation modes :func:`build` can key the poses in (Blender's pose-bone rotation modes).
ROTATION_MODES = ("QUATERNION", *_EULER_ORDERS, "AXIS_ANGLE")


def definition_dirs() -> list[pathlib.Path]:
    """The folders searched for definitions, in order: ``<package>/sample_rigs``, ``<checkout>/sample_rigs``."""
    return [d for d in (_PACKAGE_DIR, _CHECKOUT_DIR) if d.is_dir()]


def available() -> list[str]:
    """Names of the sample rigs that can be built, sorted (first folder wins on a clash)."""
    names = set()
    for folder in definition_dirs():
        names.update(p.stem for p in folder.glob("*.toml"))
    return sorted(names)


def find_definition(name_or_path) -> pathlib.Path:
    """The definition file for a rig name (``"candy_wrapper"``) or a path to a ``.toml`` file."""
    if not isinstance(name_or_path, (str, os.PathLike)) or not os.fspath(name_or_path).strip():
        raise SampleRigError(f"{name_or_path!r} is not a rig name or a path to a .toml definition; "
                             f"available: {', '.join(available()) or 'none'}")
    text = os.fspath(name_or_path)
    candidate = pathlib.Path(text)
    if candidate.suffix == ".toml" or os.sep in text or "/" in text:
        if candidate.is_dir():
            raise SampleRigError(f"{text}: is a folder; give a .toml definition file (or a rig name: "
                                 f"{', '.join(available()) or 'none'})")
        if not candidate.is_file():
            raise SampleRigError(f"{text}: no such definition file")
        return candidate.resolve()
    for folder in definition_dirs():
        path = folder / f"{text}.toml"
        if path.is_file():
            return path
    raise SampleRigError(f"{text}: no sample rig of that name; available: {', '.join(available()) or 'none'}")


# --- pass 2: reading and checking a definition (no bpy) -------------------------------------------

def _fail(where, field, what):
    raise SampleRigError(f"{where}: {field}: {what}")


def _checked(kind, bound, value, where, field):
    """``validate.check`` (the add-on's one validation layer) with a SampleRigError naming the file."""
    if isinstance(value, str):  # TOML: "5" is a string, not a number
        _fail(where, field, f"expected {'an integer' if kind == 'int' else 'a number'}, got {value!r}")
    try:
        value = validate.check(bound, value, f"{where}: {field}")
    except SampleRigError:
        raise
    except ValueError as error:
        raise SampleRigError(str(error)) from None
    return float(value) if kind == "float" else value


def _number(value, where, field, bound="coordinate"):
    """A finite float from a TOML number within the named bound of ``validate.BOUNDS``."""
    return _checked("float", bound, value, where, field)


def _integer(value, where, field, bound="frame"):
    """An int from a TOML integer (or a float with an integral value such as 5.0) within the bound."""
    return _checked("int", bound, value, where, field)


#: The keys a definition may have: at its top, in [mesh] per type, in [weights] per rule.
_TOP_KEYS = ("name", "description", "credit", "licence", "source", "frame_start", "frame_end", "interpolation",
             "measure_frames", "bones", "mesh", "weights", "poses")
_MESH_KEYS = {"cylinder": ("type", "radius", "start", "end", "rings", "segments", "stripes"),
              "gltf": ("type", "file")}
_WEIGHT_KEYS = {"band": ("rule", "width"), "nearest": ("rule",), "gltf": ("rule",)}


def _keys(table, allowed, where, field):
    """``validate.keys`` (unknown key, with the nearest allowed one) as a SampleRigError naming the file."""
    try:
        validate.keys(table, allowed, f"{where}: {field}" if field else where)
    except ValueError as error:
        raise SampleRigError(str(error)) from None


def _string(value, where, field):
    if not isinstance(value, str):
        _fail(where, field, f"expected a string, got {value!r}")
    return value


def _table(value, where, field):
    """A TOML table (dict); ``[[x]]`` entries and inline tables ``{ ... }`` are tables."""
    if not isinstance(value, dict):
        _fail(where, field, f"expected a table, got {value!r}")
    return dict(value)


def _array(value, where, field):
    if not isinstance(value, list):
        _fail(where, field, f"expected an array, got {value!r}")
    return value


def _vector(value, length, where, field, bound="coordinate"):
    if not (isinstance(value, list) and len(value) == length):
        _fail(where, field, f"expected a list of {length} numbers, got {value!r}")
    return [_number(x, where, f"{field}[{i}]", bound) for i, x in enumerate(value)]


def _choice(value, choices, where, field):
    text = _string(value, where, field).upper()
    if text not in choices:
        _fail(where, field, f"must be one of {', '.join(choices)}, got {value!r}")
    return text


def load_definition(path) -> dict:
    """Read and check a definition file; returns a plain ``dict`` with defaults filled in.

    Keys: ``name``, ``description``, ``path``, ``frame_start``, ``frame_end``, ``measure_frames``,
    ``interpolation``, ``bones`` (list of dicts: name, head, tail, parent, roll in degrees),
    ``mesh`` (dict with ``type``), ``weights`` (dict with ``rule``), ``poses`` (list of dicts:
    frame, bones -> {location, rotation_quaternion, rotation_euler (degrees), rotation_mode, scale}),
    ``rotation_modes`` ({bone: mode it is keyed in}).
    Every malformed field raises :class:`SampleRigError` ``"<file>: <field>: <what is wrong>"``.
    """
    path = pathlib.Path(path)
    if tomllib is None:
        raise SampleRigError(f"{path}: reading definitions needs Python 3.11 (tomllib)")
    try:
        with open(path, "rb") as handle:
            data = tomllib.load(handle)
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise SampleRigError(f"{path}: cannot read the definition: {error}") from error
    except UnicodeDecodeError as error:
        raise SampleRigError(f"{path}: cannot read the definition: not UTF-8 text ({error})") from error
    where = path.name
    _keys(data, _TOP_KEYS, where, "")          # a typo ("ringz", "frame_strat") is named, not ignored
    d = {
        "name": _string(data.get("name", path.stem), where, "name"),
        "description": _string(data.get("description", ""), where, "description"),
        "path": path,
        "credit": data.get("credit"),
        "licence": data.get("licence"),
        "interpolation": _choice(data.get("interpolation", "LINEAR"), _INTERPOLATIONS, where, "interpolation"),
    }
    for key in ("frame_start", "frame_end"):
        if key not in data:
            _fail(where, key, "missing; frame_start and frame_end (integers) are required")
        d[key] = _integer(data[key], where, key)
    if d["frame_end"] < d["frame_start"]:
        _fail(where, "frame_end", f"{d['frame_end']} is before frame_start {d['frame_start']}")
    measure = _array(data.get("measure_frames", [d["frame_start"], d["frame_end"]]), where, "measure_frames")
    d["measure_frames"] = [_integer(f, where, f"measure_frames[{i}]") for i, f in enumerate(measure)]
    for i, frame in enumerate(d["measure_frames"]):
        if not d["frame_start"] <= frame <= d["frame_end"]:
            _fail(where, f"measure_frames[{i}]", f"frame {frame} is outside {d['frame_start']}-{d['frame_end']}")

    mesh = _table(data.get("mesh", {}), where, "[mesh]")
    if mesh.get("type") not in _MESH_TYPES:
        _fail(where, "[mesh] type", f"must be one of {', '.join(_MESH_TYPES)}, got {mesh.get('type')!r}")
    _keys(mesh, _MESH_KEYS[mesh["type"]], where, "[mesh]")
    weights = _table(data.get("weights", {}), where, "[weights]")
    rule = weights.get("rule")
    if rule not in _WEIGHT_RULES:
        _fail(where, "[weights] rule", f"must be one of {', '.join(_WEIGHT_RULES)}, got {rule!r}")
    _keys(weights, _WEIGHT_KEYS[rule], where, "[weights]")
    if (mesh["type"] == "gltf") != (rule == "gltf"):
        _fail(where, "[weights] rule", "a glTF mesh goes with the 'gltf' weight rule and only with it")
    if mesh["type"] == "gltf":
        if "file" not in mesh:
            _fail(where, "[mesh] file", "a mesh of type 'gltf' needs a 'file'")
        mesh["file"] = _string(mesh["file"], where, "[mesh] file")
    else:
        mesh["radius"] = _number(mesh.get("radius", 0.5), where, "[mesh] radius", "radius")
        mesh["start"] = _vector(mesh.get("start", [0.0, 0.0, 0.0]), 3, where, "[mesh] start")
        mesh["end"] = _vector(mesh.get("end", [2.0, 0.0, 0.0]), 3, where, "[mesh] end")
        for key, default in (("rings", 21), ("segments", 32), ("stripes", 0)):
            mesh[key] = _integer(mesh.get(key, default), where, f"[mesh] {key}", key)
        vertices = mesh["rings"] * mesh["segments"]
        most = validate.BOUNDS["vertices"][2]
        if vertices > most:
            _fail(where, "[mesh] rings", f"{mesh['rings']} rings x {mesh['segments']} segments = {vertices} "
                                         f"vertices, more than the {most} a sample rig may have")
    if rule == "band":
        width = _number(weights.get("width", 0.0), where, "[weights] width")
        if not width > 0.0:
            _fail(where, "[weights] width", f"the 'band' weight rule needs a positive width, got {width:g}")
        weights["width"] = width
    d["mesh"], d["weights"] = mesh, weights

    bones = []
    names = set()
    for i, bone in enumerate(_array(data.get("bones", []), where, "[[bones]]")):
        field = f"[[bones]] {i}"
        bone = _table(bone, where, field)
        _keys(bone, ("name", "head", "tail", "parent", "roll"), where, field)
        name = bone.get("name")
        if not isinstance(name, str) or not name or name in names:
            _fail(where, f"{field} name", f"needs a unique name (a string), got {name!r}")
        field = f"bone {name!r}"
        parent = bone.get("parent")
        if parent is not None and (not isinstance(parent, str) or parent not in names):
            _fail(where, f"{field} parent", f"{parent!r} must be a bone defined before it")
        head = _vector(bone.get("head"), 3, where, f"{field} head")
        tail = _vector(bone.get("tail"), 3, where, f"{field} tail")
        if head == tail:
            _fail(where, f"{field} tail", "equals the head: the bone has zero length")
        bones.append({"name": name, "head": head, "tail": tail, "parent": parent,
                      "roll": _number(bone.get("roll", 0.0), where, f"{field} roll", "angle")})
        names.add(name)
    if mesh["type"] != "gltf" and not bones:
        _fail(where, "[[bones]]", "a procedural rig needs at least one [[bones]] entry")
    d["bones"] = bones

    poses, keyed = [], {}
    for i, pose in enumerate(_array(data.get("poses", []), where, "[[poses]]")):
        pose = _table(pose, where, f"[[poses]] {i}")
        _keys(pose, ("frame", "bones"), where, f"[[poses]] {i}")
        if "frame" not in pose:
            _fail(where, f"[[poses]] {i} frame", "missing; every pose needs an integer frame")
        frame = _integer(pose["frame"], where, f"[[poses]] {i} frame")
        if frame in keyed:                      # the later one silently replaced the earlier keys
            _fail(where, f"[[poses]] {i} frame", f"{frame} is also the frame of [[poses]] {keyed[frame]}; "
                                                 "give each pose its own frame (or merge their bones)")
        keyed[frame] = i
        if not d["frame_start"] <= frame <= d["frame_end"]:
            _fail(where, f"[[poses]] {i} frame", f"{frame} is outside the rig's frames "
                                                 f"{d['frame_start']}-{d['frame_end']}; key it inside them")
        channels = {}
        for bone_name, values in _table(pose.get("bones", {}), where, f"pose at frame {frame} bones").items():
            field = f"pose at frame {frame}, bone {bone_name!r}"
            if bone_name not in names:
                _fail(where, field, f"unknown bone {bone_name!r}")
            values = _table(values, where, field)
            unknown = set(values) - {"location", "rotation_quaternion", "rotation_euler", "rotation_mode", "scale"}
            if unknown:
                _fail(where, field, f"unknown keys {sorted(unknown)}")
            if "rotation_quaternion" in values and "rotation_euler" in values:
                _fail(where, field, "give one rotation, not both")
            entry = {}
            for key in ("location", "scale"):
                if key in values:
                    entry[key] = _vector(values[key], 3, where, f"{field} {key}", key.replace("location", "coordinate"))
            if "rotation_quaternion" in values:
                q = _vector(values["rotation_quaternion"], 4, where, f"{field} rotation_quaternion")
                if math.sqrt(sum(x * x for x in q)) < 1e-9:
                    _fail(where, f"{field} rotation_quaternion", "is zero")
                entry["rotation_quaternion"] = q
            if "rotation_euler" in values:
                entry["rotation_euler"] = _vector(values["rotation_euler"], 3, where, f"{field} rotation_euler",
                                                  "angle")
                entry["rotation_mode"] = _choice(values.get("rotation_mode", "XYZ"), _EULER_ORDERS, where,
                                                 f"{field} rotation_mode")
            elif "rotation_mode" in values:
                _fail(where, f"{field} rotation_mode", "goes with rotation_euler only")
            channels[bone_name] = entry
        poses.append({"frame": frame, "bones": channels})
    d["poses"] = sorted(poses, key=lambda p: p["frame"])
    _check_rotation_modes(d, where)
    return d


def _check_rotation_modes(d, where):
    """Each bone keeps one rotation mode over the action (Blender has one per pose bone)."""
    modes = {}
    for pose in d["poses"]:
        for bone_name, entry in pose["bones"].items():
            mode = "QUATERNION" if "rotation_quaternion" in entry else entry.get("rotation_mode")
            if mode is None:
                continue
            if modes.setdefault(bone_name, mode) != mode:
                _fail(where, f"bone {bone_name!r} rotation_mode",
                      f"keyed both as {modes[bone_name]} and {mode}; one mode per bone")
    d["rotation_modes"] = modes


# --- passes 3-6: building in Blender ---------------------------------------------------------------

def _context(scene, obj=None):
    """Keyword arguments for ``bpy.context.temp_override`` that make ``obj`` active in ``scene``."""
    view_layer = scene.view_layers[0]
    if bpy.context.scene == scene and bpy.context.view_layer is not None:
        view_layer = bpy.context.view_layer
    override = {"scene": scene, "view_layer": view_layer, "collection": scene.collection}
    if obj is not None:
        override.update(active_object=obj, object=obj, selected_objects=[obj], selected_editable_objects=[obj])
    return override


def _build_armature(d, scene, name):
    """Pass 3: an armature object at the origin with the definition's bones (edit mode, then back)."""
    data = bpy.data.armatures.new(f"{name}_armature")
    armature = bpy.data.objects.new(f"{name}_armature", data)
    scene.collection.objects.link(armature)
    view_layer = _context(scene)["view_layer"]
    view_layer.objects.active = armature
    with bpy.context.temp_override(**_context(scene, armature)):
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            for bone in d["bones"]:
                edit_bone = data.edit_bones.new(bone["name"])
                edit_bone.head = bone["head"]
                edit_bone.tail = bone["tail"]
                edit_bone.roll = math.radians(bone["roll"])
                if bone["parent"] is not None:
                    parent = data.edit_bones[bone["parent"]]
                    edit_bone.parent = parent
                    edit_bone.use_connect = (parent.tail - edit_bone.head).length < 1e-9
        finally:
            bpy.ops.object.mode_set(mode="OBJECT")
    return armature


def _weights(d, vertices):
    """(N, B) weights of the definition's rule, columns in bone order."""
    heads = np.array([b["head"] for b in d["bones"]])
    tails = np.array([b["tail"] for b in d["bones"]])
    rule = d["weights"]["rule"]
    if rule == "nearest":
        return meshes.nearest_bone_weights(vertices, heads, tails)
    # "band": the bones must form one straight chain in definition order
    s, joints = meshes.chain_coordinate(vertices, heads, tails)
    return meshes.band_weights(s, joints, float(d["weights"]["width"]))


def _stripes(cylinder, count):
    """(N, 4) RGBA: ``count`` light/dark stripes along the cylinder, so that a twist shows."""
    colours = np.tile([0.80, 0.80, 0.80, 1.0], (len(cylinder.vertices), 1))
    if count > 0:
        segment = np.arange(len(cylinder.vertices)) % cylinder.segments
        dark = (segment * 2 * count // cylinder.segments) % 2 == 1
        dark[-2:] = False                                                  # cap centres
        colours[dark] = [0.90, 0.45, 0.10, 1.0]
    return colours


def _procedural_mesh(d):
    """The cylinder and its (N, B) weights, computed before any Blender data is made (so that a bad
    definition leaves nothing behind)."""
    spec = d["mesh"]
    try:
        cyl = meshes.cylinder(spec["radius"], spec["start"], spec["end"], spec["rings"], spec["segments"])
        return cyl, _weights(d, cyl.vertices)
    except ValueError as error:
        raise SampleRigError(f"{d['path'].name}: {error}") from error


def _build_mesh(d, scene, name, armature, cyl, weights):
    """Pass 4: the cylinder as a mesh object parented to the armature, with groups and modifier."""
    spec = d["mesh"]
    data = bpy.data.meshes.new(f"{name}_mesh")
    data.from_pydata(cyl.vertices.tolist(), [], cyl.polygons)
    data.validate()
    smooth = np.ones(len(data.polygons), dtype=bool)
    smooth[len(cyl.quads):] = False                                        # flat caps, smooth sides
    data.polygons.foreach_set("use_smooth", smooth)
    colours = data.color_attributes.new("stripes", "FLOAT_COLOR", "POINT")
    colours.data.foreach_set("color", _stripes(cyl, int(spec.get("stripes", 0))).astype(np.float32).ravel())
    data.update()

    mesh = bpy.data.objects.new(f"{name}_mesh", data)
    scene.collection.objects.link(mesh)
    mesh.parent = armature
    for column, bone in enumerate(d["bones"]):
        group = mesh.vertex_groups.new(name=bone["name"])
        values = weights[:, column]
        for value in np.unique(values[values > 0.0]):                      # one call per distinct weight
            group.add(np.flatnonzero(values == value).tolist(), float(value), "REPLACE")
    modifier = mesh.modifiers.new("Armature", "ARMATURE")
    modifier.object = armature
    modifier.use_vertex_groups = True
    modifier.use_bone_envelopes = False
    modifier.use_deform_preserve_volume = False
    return mesh


def _entry_rotation(entry):
    """``(own mode, raw values, mathutils.Quaternion)`` of a pose entry's rotation, or None."""
    if "rotation_quaternion" in entry:
        value = entry["rotation_quaternion"]
        return "QUATERNION", value, mathutils.Quaternion(value).normalized()
    if "rotation_euler" in entry:
        own, value = entry["rotation_mode"], [math.radians(x) for x in entry["rotation_euler"]]
        return own, value, mathutils.Euler(value, own).to_quaternion()
    return None


def _euler_towards(q_prev, e_prev, q, mode):
    """Euler angles of ``q`` (a Quaternion) in ``mode`` for a key after ``(q_prev, e_prev)``.

    Blender interpolates the angles linearly, so of the Euler triples of ``q`` near ``e_prev``
    the one is taken whose halfway rotation is nearest the quaternions' halfway ``q_prev + q``
    (the rotation turns the way the quaternions are keyed, also through a half turn), then the
    one nearest ``e_prev``.
    """
    base = q.to_euler(mode, e_prev)
    candidates = [base, q.to_euler(mode)]
    for axis in range(3):
        for turn in (-2.0 * math.pi, 2.0 * math.pi):
            c = base.copy()
            c[axis] += turn
            candidates.append(c)
    middle = mathutils.Quaternion(tuple(a + b for a, b in zip(q_prev, q)))
    middle = middle.normalized() if middle.magnitude > 1e-9 else q

    def score(c):
        half = mathutils.Euler([(a + b) / 2 for a, b in zip(e_prev, c)], mode).to_quaternion()
        return round(half.rotation_difference(middle).angle, 6), sum(abs(a - b) for a, b in zip(e_prev, c))

    return min(candidates, key=score)


def _rotation_values(entries, mode, current):
    """The values of ``mode``'s rotation channel for the pose entries (in frame order) of one bone.

    The definition's own mode keys the values as written. Another mode gets the same rotations
    converted: quaternions as they are, Euler angles chosen by :func:`_euler_towards`, axis-angle
    with the identity taking the axis of its nearest keyed neighbour (so it does not swing).
    """
    rotations = [_entry_rotation(e) for e in entries]
    out = [None] * len(entries)
    q_prev, e_prev = mathutils.Quaternion(), mathutils.Euler(current, mode) if len(current) == 3 else None
    for i, rotation in enumerate(rotations):
        if rotation is None:
            continue
        own, value, q = rotation
        if own == mode:
            out[i] = list(value)
        elif mode == "QUATERNION":
            out[i] = list(q)
        elif mode == "AXIS_ANGLE":
            axis, angle = q.to_axis_angle()
            out[i] = [angle, *axis] if abs(angle) > 1e-9 else [0.0, None]
        else:
            e_prev = _euler_towards(q_prev, e_prev, q, mode)
            out[i] = list(e_prev)
        q_prev = q
    if mode == "AXIS_ANGLE":
        turning = [i for i, v in enumerate(out) if v is not None and v[1] is not None]
        for i, v in enumerate(out):
            if v is not None and v[1] is None:
                near = min(turning, key=lambda j: abs(j - i), default=None)
                out[i] = [0.0, *(out[near][1:] if near is not None else current[1:])]
    return out


def _key_poses(d, armature, name, rotation_mode=None):
    """Pass 5: one key per pose, bone and given channel; the definition's interpolation on every key.

    ``rotation_mode`` (one of :data:`ROTATION_MODES`) keys every rotation in that mode instead of
    the definition's own (quaternion or Euler), converted by :func:`_rotation_values`.
    """
    if not d["poses"]:
        return None
    pose_bones = armature.pose.bones
    modes = {bone: rotation_mode or mode for bone, mode in d["rotation_modes"].items()}
    for bone_name, mode in modes.items():
        pose_bones[bone_name].rotation_mode = mode
    rotations = {}
    for bone_name, mode in modes.items():
        keyed = [p for p in d["poses"] if bone_name in p["bones"]]
        current = tuple(getattr(pose_bones[bone_name], actions.rotation_property(mode)))
        values = _rotation_values([p["bones"][bone_name] for p in keyed], mode, current)
        rotations[bone_name] = {p["frame"]: v for p, v in zip(keyed, values)}
    for pose in d["poses"]:
        for bone_name, entry in pose["bones"].items():
            pose_bone = pose_bones[bone_name]
            for channel in ("location", "scale"):
                if channel in entry:
                    setattr(pose_bone, channel, entry[channel])
                    pose_bone.keyframe_insert(channel, frame=pose["frame"], group=bone_name)
            value = rotations.get(bone_name, {}).get(pose["frame"])
            if value is not None:
                prop = actions.rotation_property(modes[bone_name])
                setattr(pose_bone, prop, value)
                pose_bone.keyframe_insert(prop, frame=pose["frame"], group=bone_name)
    action = armature.animation_data.action
    for fcurve in actions.action_fcurves(action, actions.action_slot(armature, action)):
        for key in fcurve.keyframe_points:
            key.interpolation = d["interpolation"]
        fcurve.update()
    action.name = f"{name}_action"
    return action


def _set_frame_range(d, scene):
    """Pass 6: the scene plays the definition's frames, starting at the first."""
    scene.frame_start = d["frame_start"]
    scene.frame_end = d["frame_end"]
    scene.frame_set(d["frame_start"])


#: The ``bpy.data`` collections a glTF import can add to; a failed import removes what it added.
_IMPORTED_DATA = ("objects", "meshes", "armatures", "actions", "materials", "images", "textures",
                  "node_groups", "cameras", "lights", "collections")


def _data_snapshot():
    """``{collection name: set of its IDs}`` of :data:`_IMPORTED_DATA` (those this Blender has)."""
    return {attr: set(getattr(bpy.data, attr)) for attr in _IMPORTED_DATA if hasattr(bpy.data, attr)}


def _remove_added(before):
    """Remove every ID added since ``before`` (a :func:`_data_snapshot`), objects first."""
    for attr, old in before.items():
        collection = getattr(bpy.data, attr)
        for item in [i for i in collection if i not in old]:
            collection.remove(item)


@contextlib.contextmanager
def _scene_shown(scene):
    """The window shows ``scene`` for the duration (then the user's scene again).

    The glTF importer reads ``bpy.context.object``, which follows the window's view layer,
    not a ``temp_override``'s: importing into another scene needs the window on that scene.
    The user's scene (its objects, selection, active object and modes) is not touched.
    """
    window = bpy.context.window
    if window is None or window.scene == scene:
        yield
        return
    shown = window.scene
    window.scene = scene
    try:
        yield
    finally:
        window.scene = shown


@contextlib.contextmanager
def _root_collection_active(view_layer):
    """The scene collection is ``view_layer``'s active collection for the duration (then the user's again).

    The importer adds its bone-shape sphere with an operator, into the active collection, and then
    unlinks it from ``context.collection`` (the scene collection of the override): with another
    collection active, as in the default startup file ("Collection"), the unlink failed and so did
    the import.
    """
    active = view_layer.active_layer_collection
    view_layer.active_layer_collection = view_layer.layer_collection
    try:
        yield
    finally:
        view_layer.active_layer_collection = active


def _import_gltf(d, scene):
    """Passes 3-5 for a glTF rig: Blender's importer makes armature, mesh, groups, modifier, action.

    On an importer failure or a file without exactly one armature and one skinned mesh,
    everything the import added to ``bpy.data`` is removed before :class:`SampleRigError`.
    """
    path = pathlib.Path(d["mesh"]["file"])
    if not path.is_absolute():
        candidates = [d["path"].parent / path] + [folder / path for folder in definition_dirs()]
        path = next((c for c in candidates if c.is_file()), candidates[0])
    if not path.is_file():
        raise SampleRigError(f"{d['path'].name}: [mesh] file: glTF file {path} not found")
    before = _data_snapshot()
    # Blender 3.4's bundled importer uses ``np.bool``, gone since numpy 1.24 (which Debian ships
    # with it): lend it the builtin alias for the duration of the import only.
    lend_bool = bpy.app.version < (3, 6, 0) and "bool" not in np.__dict__
    if lend_bool:
        np.bool = bool
    try:
        override = _context(scene)
        with _scene_shown(scene), _root_collection_active(override["view_layer"]), \
                bpy.context.temp_override(**override):
            result = bpy.ops.import_scene.gltf(filepath=str(path))
        if "FINISHED" not in result:
            raise RuntimeError(f"the import ended with {sorted(result)}")
    except RuntimeError as error:
        _remove_added(before)
        # The operator's error holds the importer's traceback, then "Location: .../bpy/ops.py:N".
        lines = [ln.strip() for ln in str(error).splitlines() if ln.strip() and not ln.strip().startswith("Location:")]
        reason = lines[-1] if lines else "unknown error"
        raise SampleRigError(f"{path.name}: Blender's glTF importer failed: {reason}") from error
    finally:
        if lend_bool:
            del np.bool
    objects = [o for o in bpy.data.objects if o not in before["objects"]]
    armatures = [o for o in objects if o.type == "ARMATURE"]
    skinned = [o for o in objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    if len(armatures) != 1 or len(skinned) != 1:
        _remove_added(before)
        raise SampleRigError(f"{path.name}: expected one armature and one skinned mesh, "
                             f"got {len(armatures)} and {len(skinned)}")
    armature, mesh = armatures[0], skinned[0]
    action = armature.animation_data.action if armature.animation_data else None
    return armature, mesh, action, objects


def build(name_or_path="candy_wrapper", scene=None, rotation_mode=None) -> dict:
    """Build a sample rig into ``scene`` (default: the context scene).

    ``name_or_path`` is a name from :func:`available` or a path to a definition file.
    ``rotation_mode`` (one of :data:`ROTATION_MODES`: ``"QUATERNION"``, an Euler order such as
    ``"XYZ"``, or ``"AXIS_ANGLE"``) keys every keyed bone's rotations in that mode, converted
    from the definition's; default: as the definition writes them. Not for glTF rigs.
    Returns a dict: ``armature`` and ``mesh`` (objects; the mesh has one vertex group per bone and
    an Armature modifier, Preserve Volume off), ``action`` (the armature's action), ``objects``
    (every object made), ``definition`` (the checked dict of :func:`load_definition`),
    ``frame_start``, ``frame_end``, ``measure_frames``, and for cylinder rigs ``cylinder``
    (the :class:`dqskin.core.meshes.CylinderMesh`, same vertex order as the mesh).
    The scene's frame range is set to the definition's ``frame_start``-``frame_end`` and its
    current frame to ``frame_start``. Another scene than the context's gets the rig without
    touching the context scene's objects, selection or mode.
    """
    path = find_definition(name_or_path)
    d = load_definition(path)
    # A transaction: any failure below (a Blender error, out of memory) removes the armature,
    # mesh and action made so far and puts the scene's frame and selection back.
    with transaction.Transaction(scene if scene is not None else bpy.context.scene):
        return _build(d, scene, rotation_mode)


def _build(d, scene, rotation_mode):
    if rotation_mode is not None and rotation_mode not in ROTATION_MODES:
        raise SampleRigError(f"{d['name']}: rotation_mode must be one of {', '.join(ROTATION_MODES)}, "
                             f"got {rotation_mode!r}")
    if rotation_mode is not None and d["mesh"]["type"] == "gltf":
        raise SampleRigError(f"{d['name']}: rotation_mode is for procedural rigs; a glTF rig keeps the file's")
    if bpy.context.mode != "OBJECT":
        raise SampleRigError(f"{d['name']}: sample rigs are built in Object Mode; leave "
                             f"{bpy.context.mode.replace('_', ' ').title()} first")
    scene = scene if scene is not None else bpy.context.scene
    name = d["name"]
    result = {"definition": d, "cylinder": None}
    if d["mesh"]["type"] == "gltf":
        armature, mesh, action, objects = _import_gltf(d, scene)
    else:
        cyl, weights = _procedural_mesh(d)
        armature = _build_armature(d, scene, name)
        mesh = _build_mesh(d, scene, name, armature, cyl, weights)
        result["cylinder"] = cyl
        action = _key_poses(d, armature, name, rotation_mode)
        objects = [armature, mesh]
    for obj in (armature, mesh):
        obj["dqskin_sample_rig"] = name
    _set_frame_range(d, scene)
    result.update(armature=armature, mesh=mesh, action=action, objects=objects,
                  frame_start=d["frame_start"], frame_end=d["frame_end"], measure_frames=list(d["measure_frames"]))
    return result
