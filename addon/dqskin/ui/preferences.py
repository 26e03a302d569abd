# SPDX-License-Identifier: GPL-3.0-or-later
"""Add-on preferences: the defaults a new mesh and a new bake start from.

The preferences are registered under the add-on's own module name, which depends on how the
add-on was installed:

- ``bl_ext.user_default.dqskin`` (or another repository) as an extension (Blender 4.2+),
- ``dqskin`` as a legacy add-on (Blender 3.4 to 4.1, or "Install legacy add-on" later).

So the name is derived from this module's package at import time and never hard-coded.
Other ui modules read the values through :func:`get_preferences`.
"""
import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty

# "dqskin.ui" -> "dqskin";  "bl_ext.user_default.dqskin.ui" -> "bl_ext.user_default.dqskin".
ADDON_PACKAGE = __package__.rpartition(".")[0]

# Identifiers shared with the per-object ``Object.dqskin.method`` enum. Names short enough for the
# default sidebar width (Blender 3.4 cut "Dual Quater..."); the full name is in the tooltip.
METHOD_ITEMS = (
    ('LBS', "Linear", "Linear blend skinning, what the Armature modifier does by default"),
    ('DQS', "Dual Quat", "Dual quaternion skinning (the modifier's Preserve Volume): keeps volume at "
     "twisting joints, bulges at bent ones"),
    ('BLEND', "Blend", "Per-vertex mix of linear and dual quaternion, weighted by a vertex group"),
    ('COR', "CoR", "Centers of Rotation (Le & Hodgins 2016): no candy wrapper, no linear collapse, no "
     "dual quaternion bulge; the bind computes a rest centre per vertex, kept with the file"),
)

HEATMAP_RANGE_ITEMS = (
    ('AUTO', "Automatic", "Scale the displacement heat map to the largest displacement found"),
    ('FIXED', "Fixed", "Scale the displacement heat map to a fixed maximum distance"),
)

DEFAULT_CACHE_FOLDER = "//dqskin_cache/"


class DQSKIN_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    method: EnumProperty(
        name="Method",
        description="Skinning method given to a mesh when it is first bound, unless one was chosen for it before",
        items=METHOD_ITEMS,
        default='DQS',
    )
    heatmap_range: EnumProperty(
        name="Heat Map Range",
        description="How the LBS vs DQS displacement heat map maps distance to colour",
        items=HEATMAP_RANGE_ITEMS,
        default='AUTO',
    )
    heatmap_max: FloatProperty(
        name="Maximum",
        description="Displacement shown as full red when the heat map range is fixed",
        default=0.1,
        min=1e-6,
        soft_max=10.0,
        subtype='DISTANCE',
        unit='LENGTH',
    )
    cache_folder: StringProperty(
        name="Cache Folder",
        description=(
            "Folder for baked point caches (.pc2). "
            "A path starting with // is relative to the .blend file"
        ),
        default=DEFAULT_CACHE_FOLDER,
        subtype='DIR_PATH',
    )

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False

        layout.prop(self, "method")

        col = layout.column()
        col.prop(self, "heatmap_range")
        sub = col.column()
        sub.active = self.heatmap_range == 'FIXED'
        sub.prop(self, "heatmap_max")

        layout.prop(self, "cache_folder")


class _Defaults:
    """Stand-in with the preference defaults, when the add-on is not enabled through Blender.

    That happens when the package is registered directly (``dqskin.register()`` from a script
    or a test): the classes exist but ``context.preferences.addons`` has no entry for it.
    """

    method = 'DQS'
    heatmap_range = 'AUTO'
    heatmap_max = 0.1
    cache_folder = DEFAULT_CACHE_FOLDER

    def __repr__(self):
        return "<dqskin preference defaults>"


_DEFAULTS = _Defaults()


def get_preferences(context=None):
    """The add-on preferences (``method``, ``heatmap_range``, ``heatmap_max``, ``cache_folder``).

    Returns the live :class:`DQSKIN_AP_preferences` when the add-on is enabled, else a
    read-only stand-in holding the defaults, so callers never need to test for ``None``.
    """
    if context is None:
        context = bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    if addon is None or addon.preferences is None:
        return _DEFAULTS
    return addon.preferences


classes = (
    DQSKIN_AP_preferences,
)
