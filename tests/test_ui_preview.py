# SPDX-License-Identifier: GPL-3.0-or-later
"""Live preview: follows frames and bone moves, restores exactly, survives save/reload and undo.

Two places (``dqskin.blender.live``): the modifier stack wherever it can host the method (the tests at the
end, ``stack_rig``), and the preview copy where it cannot (CoR with B-Bones, below) or when the mesh's
"Preview Copy" option asks for dqskin's own engine. Most tests here check the copy's machinery (hide,
restore, renames, reload, undo): their ``rig`` turns "Preview Copy" on, the copy being what they test.
"""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from test_ui_support import activate, addon, candy_wrapper, panel_labels  # noqa: F401  (fixture)


def _co(mesh_data):
    co = np.empty(len(mesh_data.vertices) * 3, dtype=np.float32)
    mesh_data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _state(bpy):
    """Everything the preview could touch, per object and data-block."""
    view_layer = bpy.context.view_layer
    objects = {}
    for o in bpy.data.objects:
        objects[o.name] = dict(
            hide_viewport=o.hide_viewport,
            hidden=o.hide_get(),
            selected=o.select_get(),
            hide_render=o.hide_render,
            modifiers=[(m.name, m.type, m.show_viewport, m.show_render) for m in o.modifiers],
            matrix=[tuple(r) for r in o.matrix_world],
            props=sorted(k for k in o.keys() if k != "dqskin"),  # 4.x lists the add-on's RNA group here
        )
    return dict(
        objects=objects,
        active=view_layer.objects.active.name if view_layer.objects.active else None,
        meshes=sorted(m.name for m in bpy.data.meshes),
        co={m.name: _co(m).tobytes() for m in bpy.data.meshes},
    )


@pytest.fixture
def stack_rig(addon):
    bpy = addon
    result = candy_wrapper(bpy)
    activate(bpy, result["mesh"])
    return result


@pytest.fixture
def rig(stack_rig):
    """The rig with "Preview Copy" on: the preview is dqskin's skinned copy (the machinery under test)."""
    stack_rig["mesh"].dqskin.preview_copy = True
    return stack_rig


def _preview(mesh):
    return mesh.dqskin.preview_object


def test_preview_toggle_restores_everything(addon, rig):
    bpy = addon
    mesh = rig["mesh"]
    bpy.context.scene.frame_set(19)
    before = _state(bpy)
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    preview = _preview(mesh)
    assert mesh.dqskin.preview and preview is not None
    assert mesh.hide_get() and not mesh.modifiers[0].show_viewport
    assert _state(bpy) != before
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert not mesh.dqskin.preview and mesh.dqskin.saved_state == ""
    assert _state(bpy) == before


def test_preview_property_restores_a_hidden_unselected_mesh(addon, rig):
    bpy = addon
    mesh = rig["mesh"]
    mesh.select_set(False)
    mesh.modifiers[0].show_viewport = True
    mesh.hide_viewport = True  # odd but legal: restored as it was
    before = _state(bpy)
    mesh.dqskin.preview = True
    assert _preview(mesh) is not None and mesh.hide_get()
    mesh.dqskin.preview = False
    assert _state(bpy) == before


def test_preview_follows_frames_and_method(addon, rig):
    bpy = addon
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.dqskin.method = 'DQS'
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    objects = len(bpy.data.objects)
    for frame in (37, 19, 28):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(_co(preview.data), skin(mesh, "dqs"), atol=1e-6)
    lbs = skin(mesh, "lbs")
    assert np.abs(lbs - skin(mesh, "dqs")).max() > 0.05
    assert len(live.frame_times(mesh)) >= 4
    mesh.dqskin.method = 'LBS'  # started again: a new copy, skinned by the new method
    assert live.is_active(mesh) and mesh.hide_get() and len(bpy.data.objects) == objects
    np.testing.assert_allclose(_co(_preview(mesh).data), lbs, atol=1e-6)


def test_preview_follows_a_bone_moved_by_hand(addon, rig):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh, armature = rig["mesh"], rig["armature"]
    armature.animation_data.action = None  # so the frame does not override the pose
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    rest = _co(preview.data).copy()
    bone = armature.pose.bones["lower"]
    bone.rotation_mode = 'XYZ'
    bone.rotation_euler = (0.0, 2.0, 0.0)
    bpy.context.view_layer.update()  # what the UI does after a bone moves: depsgraph_update_post
    moved = _co(preview.data)
    assert np.abs(moved - rest).max() > 0.1
    np.testing.assert_allclose(moved, skin(mesh, "dqs"), atol=1e-6)


def test_preview_on_a_mesh_without_armature_is_reported(addon):
    bpy = addon
    bpy.ops.mesh.primitive_cube_add()
    before = _state(bpy)
    with pytest.raises(RuntimeError, match=r"Cube: no armature: the mesh has no Armature modifier; add one"):
        bpy.ops.dqskin.preview_toggle()
    cube = bpy.data.objects["Cube"]
    assert not cube.dqskin.preview and "no armature" in cube.dqskin.preview_error
    assert _state(bpy) == before


def test_preview_toggle_is_undone_and_redone(addon, rig):
    bpy = addon
    from dqskin.blender import live

    mesh_name = rig["mesh"].name
    before = _state(bpy)
    bpy.ops.ed.undo_push(message="before preview")
    # undo=True: push an undo step as a click in the UI does (a plain script call does not).
    assert bpy.ops.dqskin.preview_toggle('EXEC_DEFAULT', True) == {'FINISHED'}
    assert bpy.data.objects[mesh_name].dqskin.preview
    bpy.ops.ed.undo()
    mesh = bpy.data.objects[mesh_name]
    assert not mesh.dqskin.preview and not live.is_active(mesh)
    assert _state(bpy) == before
    bpy.ops.ed.redo()
    mesh = bpy.data.objects[mesh_name]
    assert mesh.dqskin.preview and live.is_active(mesh)  # re-attached by undo/redo_post
    bpy.context.scene.frame_set(37)
    from dqskin.blender.skinning import skin

    np.testing.assert_allclose(_co(_preview(mesh).data), skin(mesh, "dqs"), atol=1e-6)


def test_preview_survives_save_and_reload(addon, rig, tmp_path):
    bpy = addon
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    name = mesh.name
    mesh.dqskin.preview = True
    path = str(tmp_path / "preview.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert not live._sessions
    bpy.ops.wm.open_mainfile(filepath=path)  # load_post re-attaches
    mesh = bpy.data.objects[name]
    assert live.is_active(mesh)
    assert _preview(mesh).name == f"{name} (DQ Skin live preview)"
    assert "turn Live Preview off" in _preview(mesh)["dqskin_how_to_restore"]
    bpy.context.scene.frame_set(37)
    np.testing.assert_allclose(_co(_preview(mesh).data), skin(mesh, "dqs"), atol=1e-6)
    mesh.dqskin.preview = False
    assert not mesh.hide_get() and mesh.modifiers[0].show_viewport
    assert not any(o.name.endswith("(DQ Skin live preview)") for o in bpy.data.objects)


def test_saved_preview_opens_cleanly_without_the_addon(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    from dqskin.blender.skinning import skin

    bpy.context.scene.frame_set(1)
    at_frame_1 = skin(mesh, "dqs")
    bpy.context.scene.frame_set(37)
    saved = skin(mesh, "dqs")  # what the preview shows when the file is saved
    assert np.abs(saved - at_frame_1).max() > 0.1
    mesh.dqskin.preview = True
    path = str(tmp_path / "preview.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    script = textwrap.dedent(f"""
        import json, bpy
        bpy.ops.wm.open_mainfile(filepath={path!r})
        mesh = bpy.data.objects[{mesh.name!r}]
        preview = bpy.data.objects[{mesh.name + " (DQ Skin live preview)"!r}]
        bpy.context.scene.frame_set(1)  # nothing follows: the preview is static
        co = [tuple(v.co) for v in preview.data.vertices]
        print("RESULT", json.dumps(dict(
            registered=hasattr(bpy.types.Object, "dqskin"),
            hidden=mesh.hide_get(), preview_visible=not preview.hide_get(),
            handlers=[h.__name__ for h in bpy.app.handlers.frame_change_post],
            hint=preview.get("dqskin_how_to_restore", ""),
            co=co, count=len(co))))
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": ""})
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr + run.stdout
    line = [x for x in run.stdout.splitlines() if x.startswith("RESULT ")][-1]
    result = json.loads(line[len("RESULT "):])
    assert result["registered"] is False and result["handlers"] == []
    assert result["hidden"] and result["preview_visible"]
    assert result["count"] == len(mesh.data.vertices)
    # A static mesh as saved: still the DQS result at frame 37 after moving to frame 1.
    np.testing.assert_allclose(np.array(result["co"]), saved, atol=1e-6)
    hint = result["hint"]
    assert "DQ Skin" in hint and f"unhide '{mesh.name}'" in hint and "Armature modifier" in hint


def test_preview_pauses_with_a_reason_and_resumes(addon, rig):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh, armature = rig["mesh"], rig["armature"]
    mesh.dqskin.preview = True
    mesh.modifiers[0].object = None
    bpy.context.scene.frame_set(37)
    assert "no armature" in mesh.dqskin.preview_error and mesh.dqskin.preview
    mesh.modifiers[0].object = armature
    bpy.context.scene.frame_set(28)
    assert mesh.dqskin.preview_error == ""
    np.testing.assert_allclose(_co(_preview(mesh).data), skin(mesh, "dqs"), atol=1e-6)


def test_deleting_the_preview_object_gives_the_mesh_back(addon, rig):
    bpy = addon
    mesh = rig["mesh"]
    before = _state(bpy)
    mesh.dqskin.preview = True
    bpy.data.objects.remove(_preview(mesh))
    bpy.context.scene.frame_set(3)
    assert not mesh.dqskin.preview
    assert _state(bpy) == before


def test_blend_preview_uses_the_blend_group(addon, rig):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.dqskin.method = 'BLEND'
    mesh.dqskin.preview = True  # no group chosen yet: refused with the bridge's reason
    assert not mesh.dqskin.preview and "blend" in mesh.dqskin.preview_error.lower()
    group = mesh.vertex_groups.new(name="dqs_factor")
    group.add(range(len(mesh.data.vertices)), 0.25, 'REPLACE')
    mesh.dqskin.blend_group = "dqs_factor"
    mesh.dqskin.preview = True
    bpy.context.scene.frame_set(37)
    blended = _co(_preview(mesh).data)
    np.testing.assert_allclose(blended, skin(mesh, "blend", blend_group="dqs_factor"), atol=1e-6)
    assert np.abs(blended - skin(mesh, "dqs")).max() > 0.01
    assert np.abs(blended - skin(mesh, "lbs")).max() > 0.01


def test_enabling_the_addon_reattaches_a_running_preview(addon, rig):
    bpy = addon
    import dqskin
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.dqskin.preview = True
    dqskin.unregister()   # disabled: nothing follows, the preview stays as it is
    assert not live._sessions and live._on_frame_change not in bpy.app.handlers.frame_change_post
    dqskin.register()     # enabled again: picks the preview up from the file state
    assert live.is_active(mesh)
    bpy.context.scene.frame_set(37)
    np.testing.assert_allclose(_co(_preview(mesh).data), skin(mesh, "dqs"), atol=1e-6)


def test_a_duplicate_of_a_previewed_mesh_does_not_take_its_preview(addon, rig):
    bpy = addon
    mesh = rig["mesh"]
    mesh.dqskin.preview = True
    twin = mesh.copy()  # what Shift+D / the outliner's duplicate copies: the settings too
    bpy.context.scene.collection.objects.link(twin)
    twin.dqskin.preview = False
    assert mesh.dqskin.preview_object is not None and mesh.dqskin.preview_object.name in bpy.data.objects
    mesh.dqskin.preview = False
    assert not any(o.name.endswith("(DQ Skin live preview)") for o in bpy.data.objects)


@pytest.mark.parametrize("renamed", ["source", "preview", "both"])
def test_preview_follows_a_renamed_mesh_or_preview(addon, rig, renamed):
    bpy = addon
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    if renamed in ("source", "both"):
        mesh.name = "renamed_mesh"
    if renamed in ("preview", "both"):
        preview.name = "renamed_preview"
    for frame in (37, 19):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(_co(preview.data), skin(mesh, "dqs"), atol=1e-6)
    assert live.is_active(mesh) and mesh.dqskin.preview and mesh.dqskin.preview_error == ""
    assert len(live.frame_times(mesh)) >= 3
    assert f"unhide '{mesh.name}'" in preview["dqskin_how_to_restore"]
    mesh.dqskin.preview = False
    assert not mesh.hide_get() and mesh.modifiers[0].show_viewport
    assert "renamed_preview" not in bpy.data.objects and not live._sessions


def test_preview_follows_a_shape_key_value(addon, rig):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="Swell")
    co = _co(mesh.data)
    co[:, 0] *= 1.6
    key.data.foreach_set("co", co.ravel())
    key.value = 0.0
    bpy.context.scene.frame_set(19)
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    before = _co(preview.data).copy()
    key.value = 1.0
    bpy.context.view_layer.update()  # what the UI does after the slider moved
    after = _co(preview.data)
    assert np.abs(after - before).max() > 0.1
    np.testing.assert_allclose(after, skin(mesh, "dqs"), atol=1e-6)


@pytest.mark.parametrize("vertex_count", ["small", "large"])
def test_preview_follows_a_weight_change(addon, rig, vertex_count, monkeypatch):
    bpy = addon
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    if vertex_count == "large":  # above the old 5000-vertex limit of the per-evaluate check
        mesh.modifiers.new("Subdivide", 'SUBSURF').levels = 2
        bpy.ops.object.select_all(action='DESELECT')
        bpy.context.view_layer.objects.active = mesh
        bpy.ops.object.modifier_apply(modifier="Subdivide")
        assert len(mesh.data.vertices) > 5000
    bpy.context.scene.frame_set(37)
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    before = _co(preview.data).copy()
    everything = range(len(mesh.data.vertices))
    mesh.vertex_groups["upper"].add(everything, 1.0, 'REPLACE')
    mesh.vertex_groups["lower"].add(everything, 0.0, 'REPLACE')
    bpy.context.view_layer.update()  # a script's edit (no mesh.update()), then the next frame's update
    after = _co(preview.data)
    assert np.abs(after - before).max() > 0.1
    np.testing.assert_allclose(after, skin(mesh, "dqs"), atol=1e-6)


def _render_pixels(bpy, path):
    scene = bpy.context.scene
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(path)
    try:
        return np.array(image.pixels[:])
    finally:
        bpy.data.images.remove(image)


def test_a_render_shows_the_original_once_and_the_preview_not(addon, rig, tmp_path):
    bpy = addon
    mesh = rig["mesh"]
    scene = bpy.context.scene
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.render.resolution_x, scene.render.resolution_y = 48, 32
    scene.render.image_settings.file_format = 'PNG'
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = (1.6, -9.0, 0.0)
    camera.rotation_euler = (1.5708, 0.0, 0.0)
    scene.camera = camera
    scene.frame_set(19)
    without = _render_pixels(bpy, str(tmp_path / "without.png"))
    before = _state(bpy)
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    # Exactly one of the two renders: the original, with its Armature modifier on for render.
    assert [o.name for o in (mesh, preview) if not o.hide_render] == [mesh.name]
    assert all(m.show_render for m in mesh.modifiers if m.type == 'ARMATURE')
    with_preview = _render_pixels(bpy, str(tmp_path / "with.png"))
    assert without.std() > 0.01  # the mesh is in the picture
    np.testing.assert_array_equal(with_preview, without)
    mesh.dqskin.preview = False
    assert _state(bpy) == before


def test_dragging_a_shape_key_is_exact_and_reads_weights_once_per_step(addon, rig, monkeypatch):
    """A key value tags the Mesh like a weight edit would (Blender cannot tell them apart), so
    each step of a drag re-checks the weights once: exact, at a read per step; the pose alone none."""
    bpy = addon
    from dqskin.blender import bind as bridge_bind
    from dqskin.blender.skinning import skin

    mesh = rig["mesh"]
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="Swell")
    key.value = 0.0
    mesh.dqskin.preview = True
    preview = _preview(mesh)
    bpy.context.scene.frame_set(5)  # the preview's start switched the modifier off: that tags the Mesh
    reads = []
    real = bridge_bind.read_raw_weights
    monkeypatch.setattr(bridge_bind, "read_raw_weights", lambda *a, **k: reads.append(1) or real(*a, **k))
    for frame in (10, 20):
        bpy.context.scene.frame_set(frame)  # pose changes only
    assert reads == []
    for value in (0.2, 0.4, 0.6):  # the steps of a slider drag
        key.value = value
        bpy.context.view_layer.update()
    assert len(reads) == 3
    np.testing.assert_allclose(_co(preview.data), skin(mesh, "dqs"), atol=1e-6)


# --------------------------------------------------------------------------------------------
# In the modifier stack (no "Preview Copy"): Blender evaluates dqskin's method in the mesh's own stack


def _evaluated(bpy, mesh):
    dg = bpy.context.evaluated_depsgraph_get()
    return _co(mesh.evaluated_get(dg).data)


def test_preview_goes_into_the_stack_and_restores_everything(addon, stack_rig):
    bpy = addon
    from dqskin.blender import live, stack
    from dqskin.blender.skinning import skin

    mesh = stack_rig["mesh"]
    mesh.dqskin.method = 'DQS'
    mesh.modifiers[0].use_deform_preserve_volume = False  # so that the stack's DQS is a change
    bpy.context.scene.frame_set(19)
    before = _state(bpy)
    assert live.where(mesh) == ("stack", None)
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert mesh.dqskin.preview and live.in_stack(mesh) and live.is_active(mesh)
    assert mesh.dqskin.preview_object is None and not mesh.hide_get()  # no copy, nothing hidden
    assert stack.stack_state(mesh)["preview"] and mesh.modifiers[0].use_deform_preserve_volume
    for frame in (37, 28):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(_evaluated(bpy, mesh), skin(mesh, "dqs"), atol=1e-5)
    mesh.dqskin.method = 'LBS'  # applied again
    assert stack.stack_state(mesh)["method"] == "lbs"
    np.testing.assert_allclose(_evaluated(bpy, mesh), skin(mesh, "lbs"), atol=1e-5)
    bpy.context.scene.frame_set(19)
    assert bpy.ops.dqskin.preview_toggle() == {'FINISHED'}
    assert not mesh.dqskin.preview and stack.stack_state(mesh) is None
    assert _state(bpy) == before


def test_preview_in_the_stack_lets_weight_paint_mode_in(addon, stack_rig):
    bpy = addon
    mesh = stack_rig["mesh"]
    mesh.dqskin.preview = True
    assert bpy.ops.object.mode_set(mode='WEIGHT_PAINT') == {'FINISHED'}
    assert mesh.mode == 'WEIGHT_PAINT'
    bpy.ops.object.mode_set(mode='OBJECT')


def test_cor_preview_in_the_stack_and_as_a_copy_with_a_mask_group(addon, stack_rig):
    """CoR goes into the stack (Blender >= 4.2, B-Bones included); with a mask group on the Armature modifier
    the CoR deformer refuses, so the same toggle shows a preview copy, saying why; both show dqskin's CoR."""
    bpy = addon
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    mesh, armature = stack_rig["mesh"], stack_rig["armature"]
    armature.data.bones[-1].bbone_segments = 3
    mesh.dqskin.method = 'COR'
    bpy.context.scene.frame_set(37)
    mesh.dqskin.preview = True
    assert live.in_stack(mesh) and mesh.dqskin.preview_error == ""
    diagonal = float(np.linalg.norm(np.ptp(_co(mesh.data), axis=0)))
    assert np.abs(_evaluated(bpy, mesh) - skin(mesh, "cor")).max() <= 1e-5 * diagonal
    mesh.dqskin.preview = False
    mask = mesh.vertex_groups.new(name="mask")
    mask.add(range(len(mesh.data.vertices)), 1.0, 'REPLACE')
    mesh.modifiers[0].vertex_group = "mask"
    place, why = live.where(mesh)
    assert place == "copy" and "mask group" in why
    mesh.dqskin.preview = True
    assert not live.in_stack(mesh) and mesh.dqskin.preview_object is not None and mesh.hide_get()
    assert [m.name for m in mesh.modifiers] == ["Armature"] and mesh.modifiers[0].vertex_group == "mask"
    np.testing.assert_allclose(_co(mesh.dqskin.preview_object.data), skin(mesh, "cor"), atol=1e-5)
    mesh.modifiers[0].vertex_group = ""  # the mask goes: a settings change moves it into the stack
    mesh.dqskin.method = 'COR'
    assert live.in_stack(mesh) and mesh.dqskin.preview_object is None and not mesh.hide_get()
    mesh.dqskin.preview = False
    assert not live.is_active(mesh)


def test_apply_to_stack_keeps_the_preview_for_good(addon, stack_rig):
    bpy = addon
    from dqskin.blender import live, stack

    mesh = stack_rig["mesh"]
    mesh.dqskin.preview = True
    assert bpy.ops.dqskin.apply_to_stack() == {'FINISHED'}
    assert not mesh.dqskin.preview and not live.is_active(mesh)
    state = stack.stack_state(mesh)
    assert state is not None and not state["preview"]
    mesh.dqskin.preview = True  # the user's own stack is not taken over by the preview
    assert not mesh.dqskin.preview and "Remove from Stack" in mesh.dqskin.preview_error
    assert stack.stack_state(mesh) == state


def test_preview_in_the_stack_survives_save_and_reload(addon, stack_rig, tmp_path):
    bpy = addon
    from dqskin.blender import live
    from dqskin.blender.skinning import skin

    mesh = stack_rig["mesh"]
    name = mesh.name
    mesh.dqskin.preview = True
    path = str(tmp_path / "stack_preview.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    mesh = bpy.data.objects[name]
    assert mesh.dqskin.preview and live.in_stack(mesh)
    bpy.context.scene.frame_set(37)
    np.testing.assert_allclose(_evaluated(bpy, mesh), skin(mesh, "dqs"), atol=1e-5)
    mesh.dqskin.preview = False
    assert not live.is_active(mesh) and mesh.modifiers[0].show_viewport and len(mesh.modifiers) == 1


def _panel_labels(bpy):
    from dqskin.ui.panels import VIEW3D_PT_dqskin_preview

    return " ".join(panel_labels(VIEW3D_PT_dqskin_preview, bpy.context))  # (a long label is drawn in lines)


def test_the_panel_says_where_the_preview_goes_and_why(addon, stack_rig):
    bpy = addon
    mesh = stack_rig["mesh"]
    assert "Goes into the modifier stack" in _panel_labels(bpy)
    mesh.dqskin.preview = True
    assert "In the stack: renders and exports get it" in _panel_labels(bpy)
    mesh.dqskin.preview = False
    mask = mesh.vertex_groups.new(name="mask")
    mask.add(range(len(mesh.data.vertices)), 1.0, 'REPLACE')
    mesh.modifiers[0].vertex_group = "mask"
    mesh.dqskin.method = 'COR'
    from dqskin.blender import live

    why = "Preview copy: " + live.where(mesh)[1]
    assert "mask group" in why and why in _panel_labels(bpy)
    mesh.dqskin.preview = True
    labels = _panel_labels(bpy)
    assert why in labels and "Viewport only: bake to render" in labels
    mesh.dqskin.preview = False


def test_preview_in_the_stack_is_undone_and_redone(addon, stack_rig):
    bpy = addon
    from dqskin.blender import live, stack

    mesh_name = stack_rig["mesh"].name
    before = _state(bpy)
    bpy.ops.ed.undo_push(message="before preview")
    assert bpy.ops.dqskin.preview_toggle('EXEC_DEFAULT', True) == {'FINISHED'}
    assert live.in_stack(bpy.data.objects[mesh_name])
    bpy.ops.ed.undo()
    mesh = bpy.data.objects[mesh_name]
    assert not mesh.dqskin.preview and not live.is_active(mesh) and stack.stack_state(mesh) is None
    assert _state(bpy) == before
    bpy.ops.ed.redo()
    mesh = bpy.data.objects[mesh_name]
    assert mesh.dqskin.preview and live.in_stack(mesh) and stack.stack_state(mesh)["preview"]
    mesh.dqskin.preview = False
    assert _state(bpy) == before
