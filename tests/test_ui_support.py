"""Shared fixtures of the ui tests (imported by tests/test_ui_*.py; holds no tests itself).

``addon`` registers the add-on from source in-process (``dqskin.register()``) on an empty
factory scene and unregisters it afterwards, so every test starts clean.
"""
import importlib

import pytest

# The ui modules of this engineer, in registration order. The packaging engineer's
# ``dqskin.ui.MODULE_NAMES`` decides the real order; any of these it does not list yet is
# registered here after it, so the tests run against the modules as written.
UI_MODULES = ("properties", "ops_skin", "ops_compare", "ops_bake", "ops_sample", "panels")


def _register_module(module):
    import bpy

    for cls in module.classes:
        bpy.utils.register_class(cls)
    if hasattr(module, "register"):
        module.register()


def _unregister_module(module):
    import bpy

    if hasattr(module, "unregister"):
        module.unregister()
    for cls in reversed(module.classes):
        bpy.utils.unregister_class(cls)


@pytest.fixture
def addon(bpy):
    """The real bpy with dqskin registered on an empty scene."""
    import dqskin
    import dqskin.ui

    dqskin.register()
    extra = []
    for name in UI_MODULES:
        if name in dqskin.ui.MODULE_NAMES:
            continue
        try:
            module = importlib.import_module("dqskin.ui." + name)
        except ImportError:
            continue
        _register_module(module)
        extra.append(module)
    try:
        yield bpy
    finally:
        for module in reversed(extra):
            _unregister_module(module)
        dqskin.unregister()


def candy_wrapper(bpy):
    """Build the candy-wrapper sample rig; returns the builder's dict."""
    from dqskin.blender import sample_rigs

    return sample_rigs.build("candy_wrapper", scene=bpy.context.scene)


def activate(bpy, obj):
    """Make ``obj`` the only selected and the active object."""
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    if obj is not None:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
