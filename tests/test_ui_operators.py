# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.bind and dqskin.add_sample_rig; the error paths and undo of every operator."""
import pytest

from test_ui_support import activate, addon, candy_wrapper  # noqa: F401  (fixture)


def _objects(bpy):
    return sorted(o.name for o in bpy.data.objects)


# --- bind -------------------------------------------------------------------------------------

def test_bind_reads_the_weights(addon):
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    s = mesh.dqskin
    assert s.is_bound and s.bind_armature == mesh.modifiers[0].object.name
    assert (s.bind_vertex_count, s.bind_bone_count, s.bind_max_influences) == (len(mesh.data.vertices), 2, 2)
    assert s.method == 'DQS'  # never chosen: the preferences' method, given on the first bind
    s.method = 'LBS'
    bpy.ops.dqskin.bind()
    assert s.method == 'LBS'  # a rebind keeps the user's choice


@pytest.mark.parametrize("unweighted", ["some", "all"])
def test_bind_says_how_many_vertices_have_no_weight(addon, capfd, unweighted):
    """Vertices without a weight for a deforming bone stay at rest: the bind says how many, and warns
    when that is every vertex (a probe's Rigify body, whose automatic weights had failed, bound silently)."""
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    idle = list(range(10)) if unweighted == "some" else list(range(len(mesh.data.vertices)))
    for group in mesh.vertex_groups:
        group.remove(idle)
    activate(bpy, mesh)
    mesh.dqskin.method = 'COR'
    capfd.readouterr()
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    out = capfd.readouterr().out
    if unweighted == "some":
        assert "10 of them have no weight for a deforming bone and stay at rest" in out, out
    else:
        assert "Warning:" in out and "no vertex has a weight for a deforming bone, so nothing will move" in out, out


@pytest.mark.parametrize("method", ['DQS', 'LBS'])
def test_bind_refuses_a_vertex_no_method_can_move(addon, method):
    """A probe's NaN vertex: Bind (DQS) said "bound 674 vertices", then Compare and Apply refused with "fix
    that vertex ... and bind again". Now Bind says it first, and binds nothing."""
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    mesh.data.vertices[7].co = (float("nan"), 0.0, 0.0)
    activate(bpy, mesh)
    mesh.dqskin.method = method
    with pytest.raises(RuntimeError, match=r"vertex 7 is at \(nan, 0, 0\), not a finite position.*bind again"):
        bpy.ops.dqskin.bind()  # (an operator's ERROR report, called from Python)
    assert not mesh.dqskin.is_bound


@pytest.mark.parametrize("case", ["no_weights", "no_groups"])
def test_apply_to_stack_warns_when_nothing_will_move(addon, capfd, case):
    """A probe applied LBS or DQS to a mesh with no vertex group (or none weighted): Blender's modifier takes
    it, and Apply said "in the modifier stack (lbs)" while nothing moved. Bind, Compare and Bake say so; now
    Apply warns too (it still applies: the modifier is the user's to fill)."""
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    if case == "no_groups":
        mesh.vertex_groups.clear()
    else:
        for group in mesh.vertex_groups:
            group.remove(list(range(len(mesh.data.vertices))))
    activate(bpy, mesh)
    capfd.readouterr()
    assert bpy.ops.dqskin.apply_to_stack(method='LBS') == {'FINISHED'}
    out = capfd.readouterr().out
    assert "Warning:" in out and "in the modifier stack (lbs), but" in out and "nothing will move" in out, out
    from dqskin.blender import stack

    assert stack.stack_state(mesh)["method"] == "lbs"
    enveloped = candy_wrapper(bpy)["mesh"]  # envelopes move it without groups (a review's case): no warning
    enveloped.vertex_groups.clear()
    enveloped.modifiers[0].use_bone_envelopes = True
    activate(bpy, enveloped)
    capfd.readouterr()
    assert bpy.ops.dqskin.apply_to_stack(method='LBS') == {'FINISHED'}
    assert "nothing will move" not in capfd.readouterr().out
    weighted = candy_wrapper(bpy)["mesh"]  # (a fresh rig: a mesh that moves gets no warning)
    activate(bpy, weighted)
    capfd.readouterr()
    assert bpy.ops.dqskin.apply_to_stack(method='LBS') == {'FINISHED'}
    assert "nothing will move" not in capfd.readouterr().out


@pytest.mark.parametrize("method", ['DQS', 'COR'])
def test_apply_to_stack_warns_of_a_nan_pose(addon, capfd, method):
    """A probe gave a bone a NaN pose quaternion: Bind and Compare refuse it, and Apply to Stack said
    "in the modifier stack" while the evaluated mesh was NaN. It still applies (the pose is the user's to
    fix), and warns, naming the bone."""
    bpy = addon
    rig = candy_wrapper(bpy)
    mesh, arm = rig["mesh"], rig["armature"]
    bone = next(b.name for b in arm.data.bones if b.use_deform)
    arm.pose.bones[bone].rotation_mode = 'QUATERNION'
    arm.pose.bones[bone].rotation_quaternion = (float("nan"), 0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    activate(bpy, mesh)
    capfd.readouterr()
    assert bpy.ops.dqskin.apply_to_stack(method=method) == {'FINISHED'}
    out = capfd.readouterr().out
    assert f"in the modifier stack ({method.lower()}), but bone '{bone}'" in out and "non-finite pose" in out, out
    arm.pose.bones[bone].rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    capfd.readouterr()
    assert bpy.ops.dqskin.apply_to_stack(method=method) == {'FINISHED'}
    assert "non-finite pose" not in capfd.readouterr().out


@pytest.mark.parametrize("method", ['LBS', 'COR'])
def test_first_bind_keeps_a_method_chosen_before_it(addon, method):
    """A method picked before the first bind is the user's choice: Bind keeps it (and, for CoR,
    computes the centres), rather than giving the preferences' method."""
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    mesh.dqskin.method = method
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    assert mesh.dqskin.is_bound and mesh.dqskin.method == method
    from dqskin.blender import cor

    assert (cor.status(mesh) is not None) == (method == 'COR')


def test_choosing_the_default_method_is_a_choice_the_first_bind_keeps(addon):
    """Set Method to the value a mesh already has by default (DQS) still records it as chosen: with
    other preferences, the first bind must not replace it."""
    bpy = addon
    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    assert not mesh.dqskin.is_property_set("method") and mesh.dqskin.method == 'DQS'
    assert bpy.ops.dqskin.method_set(method='DQS') == {'FINISHED'}
    assert mesh.dqskin.is_property_set("method")


def test_bind_from_the_armature_binds_its_mesh(addon):
    bpy = addon
    rig = candy_wrapper(bpy)
    activate(bpy, rig["armature"])
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    assert rig["mesh"].dqskin.is_bound


def test_bind_notices_a_changed_mesh(addon):
    bpy = addon
    from dqskin.blender.freshness import bind_is_stale

    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    bpy.ops.dqskin.bind()
    assert not bind_is_stale(mesh)
    mesh.vertex_groups.new(name="extra")  # names no bone (e.g. the Blend method's factor group)
    assert not bind_is_stale(mesh)
    mesh.vertex_groups["lower"].name = "lower renamed"  # a bone's group
    assert bind_is_stale(mesh)


def test_bind_notices_a_weight_only_change_after_reopening(addon, tmp_path):
    bpy = addon
    from dqskin.blender.freshness import bind_is_stale

    mesh = candy_wrapper(bpy)["mesh"]
    name = mesh.name
    activate(bpy, mesh)
    bpy.ops.dqskin.bind()
    path = str(tmp_path / "bound.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    mesh = bpy.data.objects[name]
    assert mesh.dqskin.is_bound and not bind_is_stale(mesh)
    mesh.vertex_groups["lower"].add([0, 1, 2], 0.5, 'REPLACE')  # same groups, other weights
    bpy.context.view_layer.update()  # the panel draws after the depsgraph update
    assert bind_is_stale(mesh)
    assert bind_is_stale(mesh)  # the verdict holds without another read
    bpy.ops.dqskin.bind()
    assert not bind_is_stale(mesh)
    mesh.vertex_groups.new(name="extra")
    assert not bind_is_stale(mesh)


@pytest.mark.parametrize(
    "setup, message",
    [
        ("nothing", r"^Error: No active object: select a mesh that has an Armature modifier"),
        ("camera", r"Camera: is a camera object, not a mesh; select a mesh"),
        ("cube", r"Cube: no armature: the mesh has no Armature modifier; add one"),
        ("cube_empty_modifier", r"Cube: no armature: its Armature modifier 'Armature' has no armature object"),
        ("no_weights", r"Cube: the mesh has no vertex groups; weight it to 'Armature'"),
        ("lonely_armature", r"Armature: no mesh in the scene is deformed by this armature"),
    ],
)
def test_bind_errors_are_reported(addon, setup, message):
    bpy = addon
    if setup == "camera":
        bpy.ops.object.camera_add()
    elif setup != "nothing":
        if setup != "lonely_armature":
            bpy.ops.mesh.primitive_cube_add()
            cube = bpy.context.object
        if setup in ("no_weights", "lonely_armature"):
            bpy.ops.object.armature_add()
            arm = bpy.context.object
        if setup in ("cube_empty_modifier", "no_weights"):
            modifier = cube.modifiers.new("Armature", 'ARMATURE')
            if setup == "no_weights":
                modifier.object = arm
            activate(bpy, cube)
    before = _objects(bpy)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.dqskin.bind()
    assert _objects(bpy) == before
    if bpy.context.object is not None and bpy.context.object.type == 'MESH':
        assert not bpy.context.object.dqskin.is_bound


@pytest.mark.parametrize("op", ["bind", "compare", "compare_clear", "bake", "add_sample_rig"])
def test_operators_refuse_edit_mode_with_a_reason(addon, op):
    bpy = addon
    bpy.ops.mesh.primitive_cube_add()
    bpy.ops.object.mode_set(mode='EDIT')
    with pytest.raises(RuntimeError, match="Switch to Object Mode first"):
        getattr(bpy.ops.dqskin, op)()
    bpy.ops.object.mode_set(mode='OBJECT')


def test_preview_toggle_refuses_edit_mode_with_a_reason(addon):
    bpy = addon
    bpy.ops.mesh.primitive_cube_add()
    bpy.ops.object.mode_set(mode='EDIT')
    with pytest.raises(RuntimeError, match="Switch to Object or Pose Mode first"):
        bpy.ops.dqskin.preview_toggle()
    bpy.ops.object.mode_set(mode='OBJECT')


# --- sample rig -------------------------------------------------------------------------------

def test_add_sample_rig_adds_the_bound_candy_wrapper(addon):
    bpy = addon
    items = bpy.ops.dqskin.add_sample_rig.get_rna_type().properties["rig"].enum_items
    # Dynamic enum items are only listed through an instance; the default is the candy wrapper.
    assert bpy.ops.dqskin.add_sample_rig() == {'FINISHED'}
    mesh = bpy.context.object
    assert mesh.type == 'MESH' and mesh.get("dqskin_sample_rig") == "candy_wrapper"
    assert mesh.dqskin.is_bound and mesh.dqskin.method == 'DQS'
    from dqskin.blender.freshness import bind_is_stale

    assert mesh.dqskin.bind_signature and not bind_is_stale(mesh)  # recorded like dqskin.bind
    mesh.vertex_groups["lower"].add([0], 0.5, 'REPLACE')
    bpy.context.view_layer.update()
    assert bind_is_stale(mesh)
    mesh.vertex_groups["lower"].add([0], 1.0, 'REPLACE')
    assert mesh.select_get() and len(bpy.context.selected_objects) == 1
    assert bpy.context.scene.frame_end == 37
    del items


def test_add_sample_rig_offers_the_other_rigs(addon):
    bpy = addon
    from dqskin.blender import sample_rigs
    from dqskin.ui.ops_sample import _rig_enum_items

    names = [item[0] for item in _rig_enum_items(None, bpy.context)]
    assert names[0] == "candy_wrapper" and set(names) == set(sample_rigs.available())
    assert bpy.ops.dqskin.add_sample_rig(rig="elbow") == {'FINISHED'}
    assert bpy.context.object.get("dqskin_sample_rig") == "elbow"


# --- undo ---------------------------------------------------------------------------------------
# A click in the UI pushes an undo step after the operator; a script call does so only with
# the undo argument: bpy.ops.dqskin.x('EXEC_DEFAULT', True). ed.undo works headless.

def _undo_call(bpy, op, **kw):
    bpy.ops.ed.undo_push(message="before")
    assert getattr(bpy.ops.dqskin, op)('EXEC_DEFAULT', True, **kw) == {'FINISHED'}
    bpy.ops.ed.undo()


def test_undo_add_sample_rig(addon):
    bpy = addon
    before = _objects(bpy)
    _undo_call(bpy, "add_sample_rig")
    assert _objects(bpy) == before


def test_undo_bind(addon):
    bpy = addon
    name = candy_wrapper(bpy)["mesh"].name
    activate(bpy, bpy.data.objects[name])
    _undo_call(bpy, "bind")
    assert not bpy.data.objects[name].dqskin.is_bound


def test_undo_compare(addon):
    bpy = addon
    name = candy_wrapper(bpy)["mesh"].name
    activate(bpy, bpy.data.objects[name])
    before = _objects(bpy)
    _undo_call(bpy, "compare")
    assert _objects(bpy) == before and not bpy.data.objects[name].dqskin.comparison.active


def test_undo_compare_clear(addon):
    bpy = addon
    name = candy_wrapper(bpy)["mesh"].name
    activate(bpy, bpy.data.objects[name])
    bpy.ops.dqskin.compare()
    with_comparison = _objects(bpy)
    _undo_call(bpy, "compare_clear")
    assert _objects(bpy) == with_comparison and bpy.data.objects[name].dqskin.comparison.active


def test_undo_bake_shape_keys(addon):
    bpy = addon
    name = candy_wrapper(bpy)["mesh"].name
    activate(bpy, bpy.data.objects[name])
    before = _objects(bpy), len(bpy.data.meshes), len(bpy.data.shape_keys)
    _undo_call(bpy, "bake", target='SHAPE_KEYS', frame_start=1, frame_end=3)
    assert (_objects(bpy), len(bpy.data.meshes), len(bpy.data.shape_keys)) == before


def test_bind_drives_the_progress_bar_from_the_read(addon, monkeypatch):
    bpy = addon
    from dqskin.blender import bind as bridge_bind

    mesh = candy_wrapper(bpy)["mesh"]
    activate(bpy, mesh)
    monkeypatch.setattr(bridge_bind, "CHUNK_VERTICES", max(1, len(mesh.data.vertices) // 4))
    calls = []
    real = bridge_bind.read_bind

    def spy(*args, progress=None, **kwargs):
        def recorded(fraction):
            calls.append(fraction)
            progress(fraction)  # the window manager's progress_update: must accept it
        return real(*args, progress=recorded, **kwargs)

    monkeypatch.setattr(bridge_bind, "read_bind", spy)
    assert bpy.ops.dqskin.bind() == {'FINISHED'}
    assert len(calls) >= 6 and calls[-1] == 1.0
    assert all(a < b for a, b in zip(calls, calls[1:]))
