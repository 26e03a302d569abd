# SPDX-License-Identifier: GPL-3.0-or-later
"""Registration of the ui: properties, operators, panels, menus, handlers come and go."""
from test_ui_support import addon  # noqa: F401  (fixture)

OPERATORS = ("bind", "preview_toggle", "compare", "compare_clear", "bake", "add_sample_rig")
PANELS = (
    "VIEW3D_PT_dqskin",
    "VIEW3D_PT_dqskin_bind",
    "VIEW3D_PT_dqskin_method",
    "VIEW3D_PT_dqskin_preview",
    "VIEW3D_PT_dqskin_compare",
    "VIEW3D_PT_dqskin_metrics",
    "VIEW3D_PT_dqskin_bake",
)


def test_register_adds_settings_operators_and_panels(addon):
    bpy = addon
    assert "dqskin" in bpy.types.Object.bl_rna.properties
    settings = bpy.types.Object.bl_rna.properties["dqskin"].fixed_type
    assert [i.identifier for i in settings.properties["method"].enum_items] == ["LBS", "DQS", "BLEND", "COR"]
    for name in OPERATORS:
        op = getattr(bpy.ops.dqskin, name)
        rna = op.get_rna_type()
        assert rna.description, f"dqskin.{name} has no tooltip"
        cls = getattr(bpy.types, op.idname())
        assert {'REGISTER', 'UNDO'} <= set(cls.bl_options), f"dqskin.{name} is not undoable"
    for name in PANELS:
        panel = getattr(bpy.types, name)
        assert panel.bl_category == "DQ Skin"
    assert bpy.types.VIEW3D_PT_dqskin_bind.bl_parent_id == "VIEW3D_PT_dqskin"


def test_unregister_leaves_nothing(bpy):
    import dqskin
    from dqskin.blender import live

    handler_counts = {n: len(getattr(bpy.app.handlers, n))
                      for n in ("frame_change_post", "depsgraph_update_post", "load_post")}
    menu_draws = len(bpy.types.VIEW3D_MT_object._dyn_ui_initialize())
    dqskin.register()
    assert live._on_frame_change in bpy.app.handlers.frame_change_post
    assert len(bpy.types.VIEW3D_MT_object._dyn_ui_initialize()) == menu_draws + 1
    dqskin.unregister()
    assert "dqskin" not in bpy.types.Object.bl_rna.properties
    assert not hasattr(bpy.types, "VIEW3D_PT_dqskin")
    assert {n: len(getattr(bpy.app.handlers, n)) for n in handler_counts} == handler_counts
    assert len(bpy.types.VIEW3D_MT_object._dyn_ui_initialize()) == menu_draws
