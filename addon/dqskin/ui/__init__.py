# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators, panels and properties of the add-on, registered as one ordered list of modules.

Each module named in :data:`MODULE_NAMES` exposes

- ``classes``: a tuple of Blender classes, in registration order;
- optionally ``register()`` / ``unregister()`` for extras that are not classes
  (``PointerProperty`` on ``bpy.types.Object``, handlers, menu entries, keymaps).
  ``register()`` runs after the module's classes are registered, ``unregister()`` before
  they are unregistered, so the extras may refer to the classes.

Modules register in list order and unregister in reverse. A module named here that does
not exist is an ``ImportError``, never a silent skip; a ``.py`` file in this folder that is
not named here fails ``tests/test_addon_install.py``.

If any step of :func:`register` fails, what was already registered is taken down again and
the error says which module and class failed, in which Blender version, so an API missing in
an older Blender (the add-on registers in 3.4 too) is reported clearly instead of leaving a
half-registered add-on.
"""
import importlib

import bpy

# Order matters: properties before the panels that draw them, the main panel
# (``VIEW3D_PT_dqskin``) before sub-panels that name it in ``bl_parent_id``.
MODULE_NAMES = (
    "preferences",   # AddonPreferences; METHOD_ITEMS used by properties
    "properties",    # Object.dqskin settings (PropertyGroups + PointerProperty)
    "ops_skin",      # bind, live preview
    "ops_compare",   # LBS vs DQS side by side
    "ops_bake",      # bake to .pc2 / shape keys
    "ops_sample",    # add sample rig
    "ops_stack",     # apply to / remove from the modifier stack
    "panels",        # VIEW3D_PT_dqskin and its sub-panels, menus
    "ops_pose",      # keyed-pose sclerp operators + sub-panel under VIEW3D_PT_dqskin
)

# What is registered now, in registration order: ("class", cls) for each class,
# ("module", module) for a module whose register() ran. Used to take down exactly what went up.
_registered = []


def modules():
    """The ui modules, imported, in registration order."""
    return [importlib.import_module("." + name, __package__) for name in MODULE_NAMES]


def _other_copy(classes):
    """The package of another enabled copy of DQ Skin (the legacy add-on beside the extension, or two
    extension repositories), from a class of ours that Blender already has from elsewhere; else None."""
    root = __package__.rpartition(".")[0]
    for cls in classes:
        there = getattr(bpy.types, cls.__name__, None)
        module = getattr(there, "__module__", "") or ""
        if there is not None and there is not cls and ".ui." in module and not module.startswith(root + "."):
            return module.split(".ui.")[0]
    return None


def register():
    if _registered:
        # Registered twice without unregister (a script calling register() again):
        # start clean instead of failing on "already registered".
        unregister()
    loaded = modules()
    other = _other_copy([cls for module in loaded for cls in module.classes])
    if other is not None:
        # Two copies would take each other's operators and properties over, and disabling one would
        # take Object.dqskin away from the other (its Bind then failed with an internal error).
        raise RuntimeError(f"DQ Skin is already enabled as '{other}' (the legacy add-on or another "
                           "extension): disable and remove that copy in Preferences > Add-ons, then "
                           "enable this one")
    for module in loaded:
        step = "classes"
        try:
            for cls in module.classes:
                step = cls.__name__
                bpy.utils.register_class(cls)
                _registered.append(("class", cls))
            step = "register()"
            register_extras = getattr(module, "register", None)
            if register_extras is not None:
                # Marked first: if the extras fail half-way, the module's unregister()
                # still runs on roll-back (so it must cope with a partial register).
                _registered.append(("module", module))
                register_extras()
        except Exception as ex:
            _unregister_all()
            raise RuntimeError(
                "DQ Skin could not register {:s} ({:s}) in Blender {:s}: {:s}".format(
                    module.__name__, step, bpy.app.version_string, str(ex),
                )
            ) from ex


def unregister():
    from ..blender import caches, freshness

    errors = _unregister_all()
    freshness.unwatch()
    caches.clear_caches()
    if errors:
        raise RuntimeError("DQ Skin: unregister left errors: " + "; ".join(errors))


def _unregister_all():
    """Take down everything in ``_registered``, newest first; keep going past errors.

    Returns the error messages, so that one failing step never leaves the rest behind.
    """
    errors = []
    while _registered:
        kind, item = _registered.pop()
        try:
            if kind == "class":
                bpy.utils.unregister_class(item)
            else:
                unregister_extras = getattr(item, "unregister", None)
                if unregister_extras is not None:
                    unregister_extras()
        except Exception as ex:
            name = item.__name__
            errors.append("{:s}: {:s}".format(name, str(ex)))
            print("DQ Skin: error unregistering {:s}: {:s}".format(name, str(ex)))
    return errors
