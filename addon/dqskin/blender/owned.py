# SPDX-License-Identifier: GPL-3.0-or-later
"""Where dqskin puts what it makes: a local collection of the current file that dqskin owns.

Previews, comparison copies, labels and bake copies are linked into the
collection "DQ Skin" (:func:`collection`) (the modifier stack's CoR helpers have a collection per rig,
in no scene: ``dqskin.blender.stack``), a plain local collection of the current file linked to
the scene's master collection; never into the source's own collections, which may be linked from
a library or overridden (Blender refuses to link into those: "collection ... is overridden").

The collection is found again by its custom property ``dqskin_owned`` (a rename keeps it); a
same-named collection the user made, or one from a library, is never used.

:func:`require_writable` is the check an operation runs before it writes into an ID: linked data
(from a library, not overridden) is refused with one line saying what to do.
"""
import bpy

__all__ = ("NAME", "TAG", "collection", "link", "is_linked", "is_override", "require_writable", "owned_collections",
           "tidy")

NAME = "DQ Skin"
TAG = "dqskin_owned"


def is_linked(datablock):
    """True for data linked from a library (read-only here; an override is not linked)."""
    return getattr(datablock, "library", None) is not None


def is_override(datablock):
    """True for a library override (local, but its library data must not be changed at the source)."""
    return getattr(datablock, "override_library", None) is not None


def owned_collections():
    """The collections dqskin owns in this file (normally one)."""
    return [c for c in bpy.data.collections if c.get(TAG) and not is_linked(c) and not is_override(c)]


def collection(scene=None):
    """The owned collection, made and linked to ``scene``'s master collection when missing."""
    scene = scene if scene is not None else bpy.context.scene
    found = owned_collections()
    if found:
        owned = found[0]
    else:
        owned = bpy.data.collections.new(NAME)
        owned[TAG] = True
    master = scene.collection
    if owned not in master.children.values() and not _nested(master, owned):
        master.children.link(owned)
    return owned


def _nested(parent, child):
    return any(c == child or _nested(c, child) for c in parent.children)


def link(obj, scene=None):
    """Put ``obj`` (made by dqskin) into the owned collection only; returns the collection."""
    owned = collection(scene)
    if obj.name not in owned.objects:
        owned.objects.link(obj)
    for other in list(obj.users_collection):
        if other != owned and not is_linked(other):
            other.objects.unlink(obj)
    return owned


def tidy():
    """Remove the owned collections that hold nothing any more (after the last preview, copy or
    label went), so that removing what dqskin made leaves the file as it was."""
    for owned in owned_collections():
        if len(owned.objects) == 0 and len(owned.children) == 0:
            bpy.data.collections.remove(owned)


def require_writable(datablock, what="write to it"):
    """Raise SkinningError when ``datablock`` is linked from a library (not overridden)."""
    if is_linked(datablock):
        from ..errors import SkinningError

        library = datablock.library.filepath or datablock.library.name
        raise SkinningError(
            f"{datablock.name}: is linked from the library '{library}' and cannot be changed here "
            f"(to {what}); make a library override first (Object > Library Override > Make)"
        )
    return datablock
