# SPDX-License-Identifier: GPL-3.0-or-later
"""Preview objects: a skinned result shown beside (or over) the user's mesh, never in it.

A preview is an ordinary mesh object with its own copy of the source mesh (no shape keys,
no modifiers), the source's parent and transform, and custom properties that say what it
shows. The properties are saved with the file, so :func:`find_previews` finds the previews
of a mesh again after a save and reload:

- ``dqskin_preview_source``  the source mesh object (an ID pointer: survives renames);
- ``dqskin_preview_method``  "lbs", "dqs" or "blend";
- ``dqskin_preview_blend_group``  the factor's vertex group for "blend" ("" = the add-on's).
- ``dqskin_preview_offset``  the location offset given at creation.

Positions are written with :func:`dqskin.blender.mesh_io.write_positions` into the
preview's own mesh only. :func:`update_preview` re-copies the mesh when the source's vertex
count changed.
"""
import numpy as np

from .. import validate
from ..errors import SkinningError
from . import caches, owned, transaction
from . import skinning as _skinning
from .mesh_io import write_positions

__all__ = (
    "create_preview",
    "update_preview",
    "update_preview_positions",
    "remove_preview",
    "find_previews",
    "is_preview",
    "share_bind",
    "preview_skinner",
)

SOURCE = "dqskin_preview_source"
METHOD = "dqskin_preview_method"
BLEND_GROUP = "dqskin_preview_blend_group"
OFFSET = "dqskin_preview_offset"

# One Skinner per preview object (keyed by the preview's session id) keeps its bind.
_SKINNERS = {}
# The bind last handed over by share_bind, per source object (session id), for the next
# create_preview of that source.
_SHARED_BINDS = {}
caches.register(_SKINNERS.clear)
caches.register(_SHARED_BINDS.clear)


def _uid(obj):
    return getattr(obj, "session_uid", id(obj))


def share_bind(mesh_object, bind):
    """Let the previews of ``mesh_object`` use ``bind`` (just read by ``bind.read_bind``, e.g.
    by the Bind operator) instead of reading the weights again.

    Existing previews' Skinners take it now (as just read); the next :func:`create_preview`
    of the mesh without a ``bind`` of its own starts from it, with the usual staleness checks.
    """
    _SHARED_BINDS[_uid(mesh_object)] = bind
    for skinner in _SKINNERS.values():
        if _skinning._same_object(skinner.mesh_object, mesh_object):
            skinner.use_bind(bind)


def _shared_bind(mesh_object):
    bind = _SHARED_BINDS.get(_uid(mesh_object))
    if bind is None:
        return None
    try:
        if bind.vertex_count == len(mesh_object.data.vertices) and bind.armature_object.name:
            return bind
    except ReferenceError:  # its armature was deleted
        pass
    del _SHARED_BINDS[_uid(mesh_object)]
    return None


def is_preview(obj):
    """True when ``obj`` is a dqskin preview."""
    return obj is not None and obj.get(SOURCE) is not None and obj.get(METHOD) is not None


def _own_mesh_copy(source, name):
    """A copy of ``source``'s mesh without shape keys (they would override the written
    positions), for the preview's exclusive use."""
    import bpy

    mesh = source.data.copy()
    mesh.name = name
    if mesh.shape_keys is not None:
        holder = bpy.data.objects.new(name + "_keys", mesh)
        try:
            holder.shape_key_clear()
        finally:
            bpy.data.objects.remove(holder)
    return mesh


def _placed(preview, source, offset):
    """True when ``preview`` already has ``source``'s parent and transform plus ``offset``."""
    if (
        preview.parent != source.parent
        or preview.parent_type != source.parent_type
        or (source.parent_type == "BONE" and preview.parent_bone != source.parent_bone)
    ):
        return False
    basis = np.array(source.matrix_basis)
    basis[:3, 3] += np.asarray(offset, dtype=float)
    return bool(
        np.allclose(np.array(preview.matrix_basis), basis, rtol=0, atol=1e-7)
        and np.allclose(np.array(preview.matrix_parent_inverse), np.array(source.matrix_parent_inverse),
                        rtol=0, atol=1e-7)
    )


def _place(preview, source, offset):
    """Same parent and transform as ``source``, moved by ``offset`` in the parent's axes.

    Writes only when something differs, so a per-frame update does not re-tag the object.
    """
    if _placed(preview, source, offset):
        return
    preview.parent = source.parent
    preview.parent_type = source.parent_type
    if source.parent_type == "BONE":
        preview.parent_bone = source.parent_bone
    preview.matrix_parent_inverse = source.matrix_parent_inverse.copy()
    preview.matrix_basis = source.matrix_basis.copy()
    preview.location = tuple(np.asarray(source.location) + np.asarray(offset, dtype=float))


def create_preview(mesh_object, method, name=None, location_offset=(0.0, 0.0, 0.0), blend_group=None,
                   bind=None, depsgraph=None):
    """A new preview object showing ``mesh_object`` skinned by ``method``; returns it.

    The preview is linked to dqskin's own collection (``owned.collection``), has the source's materials (its
    mesh is a copy) and no modifiers. ``location_offset`` (3 floats) shifts it in the
    parent's axes (world axes without a parent) so it can stand beside the original.
    ``bind`` (a ``dqskin.blender.bind.Bind`` of the mesh, read just now) saves reading the
    weights; by default the one last given to :func:`share_bind` is used (its weights are
    checked as usual), else they are read once.
    Raises SkinningError (naming the source) when the source cannot be skinned; then
    nothing is created.
    """
    import bpy

    method = _skinning._check_method(method)
    blend_group = blend_group or None
    skinner = _skinning.Skinner(mesh_object, method, blend_group)
    if bind is not None:
        skinner.use_bind(bind, fresh=True)
    else:
        shared = _shared_bind(mesh_object)
        if shared is not None:  # read a while ago: its weights are checked as usual
            skinner.use_bind(shared, fresh=False)
    offset = validate.vector(location_offset, 3, f"{mesh_object.name}: preview location offset")
    # Fails early, before anything is made: bad data, or a result that is not finite.
    positions = _finite(skinner.evaluate(depsgraph), mesh_object)
    name = name or f"{mesh_object.name}.{method.upper()}"
    with transaction.Transaction():  # a failure below leaves no object or mesh behind
        preview = bpy.data.objects.new(name, _own_mesh_copy(mesh_object, name))
        owned.link(preview)  # dqskin's own collection: the source's may be linked or overridden
        _place(preview, mesh_object, offset)
        preview[SOURCE] = mesh_object
        preview[METHOD] = method
        preview[BLEND_GROUP] = blend_group or ""
        preview[OFFSET] = offset
        write_positions(preview.data, positions)
    _SKINNERS[_uid(preview)] = skinner
    return preview


def _finite(positions, source):
    """``positions`` when finite, else SkinningError naming ``source`` and its first bad vertex."""
    try:
        return validate.finite_array(positions, source.name)
    except ValueError as exc:
        raise SkinningError(str(exc)) from None


def preview_skinner(preview_object):
    """The :class:`~dqskin.blender.skinning.Skinner` that updates ``preview_object`` (its bind,
    ``rebind_count``), made on first use."""
    if not is_preview(preview_object):
        raise SkinningError(f"{preview_object.name}: not a dqskin preview")
    return _skinner(preview_object, preview_object[SOURCE], preview_object[METHOD],
                    preview_object.get(BLEND_GROUP) or None)


def _skinner(preview, source, method, blend_group):
    key = _uid(preview)
    skinner = _SKINNERS.get(key)
    if (
        skinner is None
        or not _skinning._same_object(skinner.mesh_object, source)
        or skinner.method != method
        or skinner.blend_group != blend_group
    ):
        skinner = _SKINNERS[key] = _skinning.Skinner(source, method, blend_group)
    return skinner


def update_preview(preview_object, depsgraph=None):
    """Skin the preview's source for the current pose and write it into the preview's mesh."""
    update_preview_positions(preview_object, depsgraph)
    return preview_object


def update_preview_positions(preview_object, depsgraph=None):
    """:func:`update_preview`, returning the positions written ((N, 3) float32, the preview
    mesh's local space), so callers need not read them back."""
    if not is_preview(preview_object):
        if preview_object.get(METHOD) is not None:
            raise SkinningError(
                f"{preview_object.name}: the mesh this preview showed no longer exists; "
                "remove the preview"
            )
        raise SkinningError(
            f"{preview_object.name}: not a dqskin preview; create one with create_preview"
        )
    source = preview_object[SOURCE]
    method = preview_object[METHOD]
    blend_group = preview_object.get(BLEND_GROUP) or None
    positions = _finite(_skinner(preview_object, source, method, blend_group).evaluate(depsgraph), source)
    if len(preview_object.data.vertices) != len(positions):
        old = preview_object.data
        preview_object.data = _own_mesh_copy(source, old.name)
        if old.users == 0:
            import bpy

            bpy.data.meshes.remove(old)
    _place(preview_object, source, preview_object.get(OFFSET, (0.0, 0.0, 0.0)))
    write_positions(preview_object.data, positions)
    return positions


def remove_preview(preview_object):
    """Delete the preview object and its mesh copy (never the source or its mesh)."""
    import bpy

    if not is_preview(preview_object) and preview_object.get(METHOD) is None:
        raise SkinningError(
            f"{preview_object.name}: not a dqskin preview; refusing to delete it"
        )
    _SKINNERS.pop(_uid(preview_object), None)
    mesh = preview_object.data
    bpy.data.objects.remove(preview_object)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)
    owned.tidy()


def find_previews(mesh_object):
    """The preview objects of ``mesh_object`` (list, in ``bpy.data.objects`` order)."""
    import bpy

    return [obj for obj in bpy.data.objects if is_preview(obj) and obj[SOURCE] == mesh_object]
