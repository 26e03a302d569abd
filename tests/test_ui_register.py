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
    # the order the bridge reads a saved method in without the add-on (dqskin.blender.settings)
    from dqskin.blender.settings import METHOD_IDS

    items = settings.properties["method"].enum_items
    assert tuple(i.identifier for i in items) == METHOD_IDS
    assert [i.value for i in items] == list(range(len(METHOD_IDS)))  # stored as these numbers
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


_SAVE_SETTINGS = """
import os, sys
import bpy
import dqskin
bpy.ops.wm.read_factory_settings(use_empty=True)
dqskin.register()
bpy.ops.mesh.primitive_cube_add()
chosen, default = bpy.context.object, bpy.data.objects.new("Untouched", None)
bpy.context.scene.collection.objects.link(default)
chosen.vertex_groups.new(name="factor")
chosen.dqskin.method = "COR"
chosen.dqskin.blend_group = "factor"
chosen.dqskin.cor_sigma = 0.25
chosen.dqskin.cor_subdivide = False
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-1])
sys.stdout.flush()
os._exit(0)  # bpy 4.2 crashes at exit after a property with an update callback was registered
"""

_READ_SETTINGS = """
import json, os, sys
import bpy
from dqskin.blender import cor, settings, skinning
bpy.ops.wm.open_mainfile(filepath=sys.argv[-1])
chosen, default = bpy.data.objects["Cube"], bpy.data.objects["Untouched"]
print(json.dumps({"registered": hasattr(chosen, "dqskin"),
                  "chosen": [settings.value(chosen, "method", None), settings.value(chosen, "blend_group", ""),
                             skinning.method_from_settings(chosen), cor.settings_of(chosen)],
                  "default": [settings.value(default, "method", None), skinning.method_from_settings(default),
                              cor.settings_of(default)]}))
sys.stdout.flush()
os._exit(0)
"""


def test_saved_settings_are_read_without_the_add_on_registered(tmp_path):
    """A batch script (render.py, the farm's bake task) runs the bridge without dqskin.register():
    the method, Blend Group and CoR settings saved with the file still count (4.x keeps them among
    the object's ID properties, 5.0 apart from them); values never set read as the defaults."""
    import json
    import subprocess
    import sys

    path = tmp_path / "settings.blend"
    subprocess.run([sys.executable, "-c", _SAVE_SETTINGS, str(path)], check=True, capture_output=True, timeout=120)
    done = subprocess.run([sys.executable, "-c", _READ_SETTINGS, str(path)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    read = json.loads(done.stdout.strip().splitlines()[-1])
    assert read["registered"] is False
    assert read["chosen"] == ["COR", "factor", ["cor", "factor"], [0.25, None]]
    import numpy as np

    from dqskin.blender.cor import DEFAULT_MAX_WEIGHT_DISTANCE, DEFAULT_SIGMA

    as_stored = [float(np.float32(v)) for v in (DEFAULT_SIGMA, DEFAULT_MAX_WEIGHT_DISTANCE)]  # float32 properties
    assert read["default"] == [None, ["dqs", None], as_stored]


def test_settings_reader_takes_each_stored_kind_and_falls_back_on_anything_else():
    """dqskin.blender.settings.value on stand-ins for the three ways Blender hands the values over
    (registered attributes; 4.x ID properties on the object; 5.0's system-property group): enums
    stored as numbers, bools as 0/1, wrong types and out-of-range numbers read as the default."""
    from types import SimpleNamespace

    from dqskin.blender.settings import value

    saved = {"method": 3, "blend_group": "factor", "cor_subdivide": 0, "cor_sigma": 1, "preview": True}

    class Legacy(dict):  # 4.x: obj["dqskin"]
        pass

    class System:  # 5.0: obj.bl_system_properties_get()["dqskin"]
        def __init__(self, group):
            self.group = group

        def bl_system_properties_get(self):
            return self.group

    for obj in (Legacy(dqskin=saved), System({"dqskin": saved})):
        assert value(obj, "method", None) == "COR"
        assert value(obj, "blend_group", "") == "factor"
        assert value(obj, "cor_subdivide", True) is False
        assert value(obj, "cor_sigma", 0.1) == 1.0 and isinstance(value(obj, "cor_sigma", 0.1), float)
        assert value(obj, "preview", False) is True
        assert value(obj, "bind_signature", "") == ""  # never set: not stored
    wrong = {"method": 9, "blend_group": 5, "cor_sigma": True, "cor_subdivide": "no"}
    for obj in (Legacy(dqskin=wrong), System({"dqskin": wrong})):
        assert [value(obj, k, d) for k, d in (("method", None), ("blend_group", ""), ("cor_sigma", 0.1),
                                              ("cor_subdivide", True))] == [None, "", 0.1, True]
    for obj in (Legacy(dqskin=3), Legacy(), System(None), System({"dqskin": "x"}), object()):
        assert value(obj, "blend_group", "g") == "g"
    registered = SimpleNamespace(dqskin=SimpleNamespace(method="LBS", blend_group=""))
    assert value(registered, "method", None) == "LBS" and value(registered, "blend_group", "g") == ""
