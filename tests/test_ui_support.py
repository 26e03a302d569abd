# SPDX-License-Identifier: GPL-3.0-or-later
"""Shared fixtures of the ui tests (imported by tests/test_ui_*.py; holds no tests itself).

``addon`` registers the add-on from source in-process (``dqskin.register()``) on an empty
factory scene and unregisters it afterwards, so every test starts clean.
"""
import pytest


@pytest.fixture
def addon(bpy):
    """The real bpy with dqskin registered (every ui module of ``dqskin.ui.MODULE_NAMES``) on an
    empty scene; unregistered afterwards."""
    import dqskin

    dqskin.register()
    try:
        yield bpy
    finally:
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


def save_character_library(bpy, path, objects):
    """Save ``objects`` in a collection 'Character' as the library .blend ``path`` (each object moved
    out of its other collections), then start an empty file."""
    character = bpy.data.collections.new("Character")
    bpy.context.scene.collection.children.link(character)
    for obj in objects:
        for collection in list(obj.users_collection):
            collection.objects.unlink(obj)
        character.objects.link(obj)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)


class _Layout:
    """Records what a panel draws (label texts); every other layout call returns another recorder."""

    def __init__(self, labels, buttons=None):
        self.labels = labels
        self.buttons = [] if buttons is None else buttons  # (call, text) given to buttons and properties

    def label(self, text="", icon='NONE'):
        self.labels.append(text)

    def __getattr__(self, name):
        def call(*args, **kwargs):
            if name in ("operator", "prop", "prop_search", "operator_menu_enum") and kwargs.get("text"):
                self.buttons.append((name, kwargs["text"]))
            return _Layout(self.labels, self.buttons)

        return call


def panel_labels(panel, context, buttons=None):
    """The label texts ``panel`` (a Panel class of dqskin.ui.panels) draws in ``context``; the texts it
    gives its buttons and properties go into ``buttons`` (a list of (call, text)), when given."""
    from types import SimpleNamespace

    labels = []
    panel.draw(SimpleNamespace(layout=_Layout(labels, buttons)), context)
    return labels

