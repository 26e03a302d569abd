# SPDX-License-Identifier: GPL-3.0-or-later
"""Sample rigs: every definition builds, keys what it says, and measures as the theory says.

Two skinners are measured at every measure frame of every rig: Blender's own Armature modifier
(Preserve Volume off = LBS, on = DQS; the reference) and dqskin's engine
(``dqskin.blender.skinning.skin``; the product). trimesh gives the reference volumes.
"""
import math
import pathlib

import numpy as np
import pytest
import trimesh
from blender_compat import GLTF_IMPORT

REPO = pathlib.Path(__file__).resolve().parents[1]
RIGS = ("candy_wrapper", "elbow", "seed_orbit", "chain", "rigged_figure")
#: RIGS as test parameters: the glTF rig's import runs in a fresh process under Blender 4.2
RIG_PARAMS = [pytest.param(name, marks=GLTF_IMPORT) if name == "rigged_figure" else name for name in RIGS]


def modifier_positions(bpy, mesh_object, preserve_volume):
    """(N, 3) the Armature modifier's result in the mesh's local space, LBS or DQS
    (its Preserve Volume setting is put back afterwards)."""
    from dqskin.blender.skinning import armature_modifier_result

    return armature_modifier_result(mesh_object, "dqs" if preserve_volume else "lbs").astype(np.float64)


def test_available_lists_the_rigs(bpy):
    from dqskin.blender import sample_rigs

    assert set(RIGS) <= set(sample_rigs.available())
    assert (REPO / "sample_rigs" / "RiggedFigure.gltf").is_file()
    assert "Cesium" in (REPO / "sample_rigs" / "README.md").read_text()


@pytest.mark.parametrize("name", RIG_PARAMS)
def test_every_rig_builds(bpy, name):
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build(name)
    scene = bpy.context.scene
    armature, mesh, action = rig["armature"], rig["mesh"], rig["action"]
    assert armature.type == "ARMATURE" and mesh.type == "MESH"
    assert armature.name in scene.objects and mesh.name in scene.objects
    modifiers = [m for m in mesh.modifiers if m.type == "ARMATURE"]
    assert len(modifiers) == 1 and modifiers[0].object == armature
    assert not modifiers[0].use_deform_preserve_volume
    bones = {b.name for b in armature.data.bones if b.use_deform}
    groups = {g.name for g in mesh.vertex_groups}
    assert bones <= groups
    definition = rig["definition"]
    if definition["bones"]:
        assert [b["name"] for b in definition["bones"]] == [b.name for b in armature.data.bones]
    unweighted = [v.index for v in mesh.data.vertices if sum(g.weight for g in v.groups) <= 1e-4]
    assert unweighted == []
    assert action is not None and armature.animation_data.action == action
    assert tuple(action.frame_range) == (rig["frame_start"], rig["frame_end"])
    assert (scene.frame_start, scene.frame_end) == (rig["frame_start"], rig["frame_end"])
    assert scene.frame_current == rig["frame_start"]
    assert set(rig["objects"]) >= {armature, mesh}


def test_build_into_another_scene(bpy):
    from dqskin.blender import sample_rigs

    other = bpy.data.scenes.new("other")
    rig = sample_rigs.build("candy_wrapper", scene=other)
    assert rig["mesh"].name in other.objects and rig["armature"].name in other.objects
    assert rig["mesh"].name not in bpy.context.scene.objects
    assert (other.frame_start, other.frame_end) == (1, 37)


def test_keys_are_linear_and_exact(bpy):
    """Frames 19, 28, 37 of the candy wrapper are 90, 135, 180 degrees; the elbow bends 135 at 28."""
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build("candy_wrapper")
    lower = rig["armature"].pose.bones["lower"]
    for frame, degrees in ((1, 0.0), (10, 45.0), (19, 90.0), (28, 135.0), (37, 180.0)):
        bpy.context.scene.frame_set(frame)
        assert math.degrees(lower.rotation_euler.y) == pytest.approx(degrees, abs=1e-4)
        assert lower.rotation_euler.x == 0.0 and lower.rotation_euler.z == 0.0
    rig = sample_rigs.build("elbow")
    bpy.context.scene.frame_set(28)
    assert math.degrees(rig["armature"].pose.bones["lower"].rotation_euler.z) == pytest.approx(135.0, abs=1e-4)


def test_seed_orbit_keys_the_seed_motors(bpy):
    """Start: translate (2, 0, 0); end: then turn 180 about z. The origin vertex follows."""
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build("seed_orbit")
    mesh = rig["mesh"]
    origin = rig["cylinder"].vertices.shape[0] - 2            # the start-cap centre
    assert np.allclose(rig["cylinder"].vertices[origin], 0.0)
    for frame, expected, direction in ((1, (2, 0, 0), (0, 1, 0)), (11, (-2, 0, 0), (0, -1, 0))):
        bpy.context.scene.frame_set(frame)
        pos = modifier_positions(bpy, mesh, False)
        assert np.allclose(pos[origin], expected, atol=1e-6)
        tip = pos[-1] - pos[origin]                              # end-cap centre: the bone's axis
        assert np.allclose(tip, direction, atol=1e-6)


def test_seed_orbit_sclerp_takes_the_origin_through_0_2_0(bpy):
    """Blender's channel-wise keys cut through (0, 0, 0) at t = 1/2; dqskin's sclerp stays on the arc."""
    import dqskin.pose
    from dqskin.blender import sample_rigs, skinning

    rig = sample_rigs.build("seed_orbit")
    armature, mesh = rig["armature"], rig["mesh"]
    origin = len(rig["cylinder"].vertices) - 2
    bpy.context.scene.frame_set(6)
    assert np.allclose(modifier_positions(bpy, mesh, False)[origin], (0, 0, 0), atol=1e-6)
    dqskin.pose.sclerp_action(armature, armature.animation_data.action, [1, 3.5, 6, 8.5, 11], assign=True)
    for frame, angle in ((3.5, 45.0), (6, 90.0), (8.5, 135.0)):
        bpy.context.scene.frame_set(int(frame), subframe=frame % 1)
        expected = 2.0 * np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle)), 0.0])
        assert np.allclose(skinning.skin(mesh, "dqs")[origin], expected, atol=1e-5)


def test_chain_tip_turns_a_full_turn(bpy):
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build("chain")
    bpy.context.scene.frame_set(25)
    tip = rig["armature"].pose.bones["bone.19"].matrix.to_3x3()
    assert np.allclose(np.array(tip), np.array(rig["armature"].data.bones["bone.19"].matrix_local.to_3x3()),
                       atol=1e-5)                                # 360 degrees: back to rest
    bpy.context.scene.frame_set(13)
    ring = rig["cylinder"].ring(-1)
    pos = modifier_positions(bpy, rig["mesh"], True)
    rest = rig["cylinder"].vertices[ring]
    cos = np.sum(pos[ring, 1:] * rest[:, 1:], axis=1) / 0.25    # half-way: the tip ring turned ~180
    assert np.all(cos < -0.99)


@pytest.mark.parametrize("frame, lbs_radius", [(19, 0.5 * math.cos(math.radians(45.0))), (37, 0.0)])
def test_candy_wrapper_classic_numbers(bpy, frame, lbs_radius):
    """The joint ring (weights 0.5 / 0.5): LBS 0.3536 at 90 degrees and ~0 at 180; DQS 0.5."""
    from dqskin.blender import measuring, sample_rigs, skinning

    rig = sample_rigs.build("candy_wrapper")
    mesh, ring = rig["mesh"], rig["cylinder"].ring(10)
    assert np.allclose(rig["cylinder"].vertices[ring, 0], 1.0)
    bpy.context.scene.frame_set(frame)
    for method, preserve, expected in (("lbs", False, lbs_radius), ("dqs", True, 0.5)):
        reference = modifier_positions(bpy, mesh, preserve)
        engine = skinning.skin(mesh, method).astype(np.float64)
        for positions in (reference, engine):
            radius = np.linalg.norm(positions[ring, 1:], axis=1).min()
            assert radius == pytest.approx(expected, abs=1e-5)
            assert measuring.measure(mesh, positions)["min_joint_radius"] == pytest.approx(expected, abs=1e-5)
    mesh.modifiers["Armature"].use_deform_preserve_volume = False


# Expectations per rig, over every frame of its action (volume ratio and min joint radius ratio).
EXPECT = {
    #                LBS volume      DQS volume     LBS radius ratio   DQS radius ratio
    "candy_wrapper": ((0.66, 1.0001), (0.985, 1.0001), (0.0, 1.0001), (0.9999, 1.0001)),  # DQS 0.9871 at 31
    "elbow":         ((0.85, 1.0001), (0.99, 1.0001), (0.38, 1.0001), (0.9999, 1.0001)),
    "chain":         ((0.97, 1.0001), (0.99, 1.0001), (0.98, 1.0001), (0.9999, 1.0001)),
    "seed_orbit":    ((0.9999, 1.0001), (0.9999, 1.0001), None, None),
    "rigged_figure": ((0.95, 1.0001), (0.95, 1.0001), (0.6, 1.0001), (0.6, 1.0001)),
}


@pytest.mark.parametrize("name", RIG_PARAMS)
def test_measure_every_rig_at_every_frame(bpy, name):
    """Volume ratio (ours against trimesh), joint radius and LBS-DQS displacement, both skinners,
    at every frame of the rig's action (11 to 37 frames; the metrics are cheap: ~0.1 s a rig)."""
    from dqskin.blender import measuring, sample_rigs, skinning

    rig = sample_rigs.build(name)
    mesh = rig["mesh"]
    rest, triangles = measuring.mesh_arrays(mesh)
    joints = measuring.joint_sets(mesh)
    rest_volume = trimesh.Trimesh(rest, triangles, process=False).volume
    lbs_volume, dqs_volume, lbs_radius, dqs_radius = EXPECT[name]
    last = {}
    frames = range(rig["frame_start"], rig["frame_end"] + 1)
    assert tuple(rig["action"].frame_range) == (frames[0], frames[-1])
    assert set(rig["measure_frames"]) <= set(frames)
    for frame in frames:
        bpy.context.scene.frame_set(frame)
        results = {}
        for method, preserve in (("lbs", False), ("dqs", True)):
            reference = modifier_positions(bpy, mesh, preserve)
            engine = skinning.skin(mesh, method).astype(np.float64)
            assert np.abs(engine - reference).max() < 2e-5          # dqskin agrees with Blender
            m = measuring.measure(mesh, engine, joints=joints, rest=rest, triangles=triangles)
            trimesh_ratio = trimesh.Trimesh(engine, triangles, process=False).volume / rest_volume
            assert m["volume_ratio"] == pytest.approx(trimesh_ratio, rel=1e-9)
            low, high = lbs_volume if method == "lbs" else dqs_volume
            assert low <= m["volume_ratio"] <= high, (name, frame, method, m)
            bounds = lbs_radius if method == "lbs" else dqs_radius
            if bounds is None:
                assert m["min_joint_radius"] is None
            else:
                assert bounds[0] <= m["min_joint_radius_ratio"] <= bounds[1], (name, frame, method, m)
            results[method] = (engine, m)
        moved = np.linalg.norm(results["lbs"][0] - results["dqs"][0], axis=1)
        last = {"frame": frame, "displacement": moved.max(), **{k: v[1] for k, v in results.items()}}
        if rig["cylinder"] is not None and frame == rig["frame_start"]:
            assert moved.max() < 1e-5                      # procedural rigs start at rest: methods agree
    # the last frame is the strongest pose of the procedural rigs
    if name == "candy_wrapper":
        assert last["displacement"] == pytest.approx(0.5, abs=1e-4)    # the pinched ring vs the round one
        assert last["lbs"]["min_joint_radius"] < 1e-5 and last["dqs"]["volume_ratio"] > 0.99
    elif name == "seed_orbit":
        assert last["displacement"] < 1e-5                             # one bone: LBS = DQS
    elif name in ("elbow", "chain"):
        assert last["lbs"]["volume_ratio"] < last["dqs"]["volume_ratio"]
        assert last["displacement"] > 1e-3
    if name == "elbow":                                                # DQS's bulge at 135 degrees
        assert last["dqs"]["bulge_ratio"] > 1.15 and last["lbs"]["bulge_ratio"] < 1.01
    elif name in ("candy_wrapper", "chain", "seed_orbit"):            # twists and rigid moves: none
        assert last["dqs"]["bulge_ratio"] == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("mode", ["QUATERNION", "XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX", "AXIS_ANGLE"])
def test_seed_orbit_keyed_in_every_rotation_mode(bpy, mode):
    """The same two keys in each mode; Blender's own channels pass the pivot turned +90 deg at frame 6."""
    from dqskin.blender import actions, sample_rigs

    rig = sample_rigs.build("seed_orbit", rotation_mode=mode)
    armature = rig["armature"]
    bone = armature.pose.bones["root"]
    assert bone.rotation_mode == mode
    paths = {fc.data_path.rsplit(".", 1)[1] for fc in actions.action_fcurves(
        rig["action"], actions.action_slot(armature, rig["action"]))}
    assert paths == {"location", actions.rotation_property(mode)}
    for frame, head, direction in (((1, (2, 0, 0), (0, 1, 0))), (6, (0, 0, 0), (-1, 0, 0)),
                                   (11, (-2, 0, 0), (0, -1, 0))):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(bone.head, head, atol=1e-5)
        np.testing.assert_allclose(np.array(bone.tail) - np.array(bone.head), direction, atol=1e-5)


def test_rotation_mode_is_checked(bpy):
    from dqskin.blender import sample_rigs

    with pytest.raises(sample_rigs.SampleRigError, match="seed_orbit: rotation_mode must be one of"):
        sample_rigs.build("seed_orbit", rotation_mode="EULER")
    with pytest.raises(sample_rigs.SampleRigError, match="rigged_figure: rotation_mode is for procedural rigs"):
        sample_rigs.build("rigged_figure", rotation_mode="XYZ")
    assert len(bpy.data.objects) == 0


@GLTF_IMPORT
def test_build_into_another_scene_leaves_the_context_scene_alone(bpy):
    """Active object, selection, mode, frame range and objects of the user's scene stay as they were."""
    from dqskin.blender import sample_rigs

    scene = bpy.context.scene
    mine = bpy.data.objects.new("Mine", bpy.data.meshes.new("Mine"))
    scene.collection.objects.link(mine)
    bpy.context.view_layer.objects.active = mine
    mine.select_set(True)
    scene.frame_start, scene.frame_end, scene.frame_current = 3, 99, 42
    other = bpy.data.scenes.new("other")
    for name in ("seed_orbit", "rigged_figure"):
        rig = sample_rigs.build(name, scene=other)
        for obj in rig["objects"]:
            assert obj.name in other.objects and obj.name not in scene.objects
            assert obj.users_scene == (other,)
    assert list(scene.objects) == [mine] and bpy.context.view_layer.objects.active == mine
    assert mine.select_get() and bpy.context.mode == "OBJECT" and mine.mode == "OBJECT"
    assert (scene.frame_start, scene.frame_end, scene.frame_current) == (3, 99, 42)
    assert (other.frame_start, other.frame_end) == (0, 30)
    orphans = [i.name for c in (bpy.data.objects, bpy.data.meshes, bpy.data.armatures) for i in c if i.users == 0]
    assert orphans == []


SMALL_RIG = """
name = "small"
frame_start = 1
frame_end = 11
measure_frames = [1, 11]

[[bones]]
name = "upper"
head = [0.0, 0.0, 0.0]
tail = [1.0, 0.0, 0.0]
roll = 0.0

[[bones]]
name = "lower"
head = [1.0, 0.0, 0.0]
tail = [2.0, 0.0, 0.0]
parent = "upper"

[mesh]
type = "cylinder"
rings = 5
segments = 8

[weights]
rule = "band"
width = 1.0

[[poses]]
frame = 1
bones.lower = { rotation_euler = [0.0, 0.0, 0.0] }

[[poses]]
frame = 11
bones.lower = { rotation_euler = [0.0, 90.0, 0.0] }
"""

MALFORMED = [
    # (old text, new text, the message after "bad.toml: ")
    ("roll = 0.0", 'roll = "x"', "bone 'upper' roll: expected a number, got 'x'"),
    ("width = 1.0", 'width = "wide"', r"\[weights\] width: expected a number, got 'wide'"),
    ("width = 1.0", "width = -1", r"\[weights\] width: the 'band' weight rule needs a positive width"),
    ("bones.lower = { rotation_euler = [0.0, 90.0, 0.0] }", "bones.lower = 3",
     "pose at frame 11, bone 'lower': expected a table, got 3"),
    ("bones.lower = { rotation_euler = [0.0, 90.0, 0.0] }", 'bones.lower = { rotation_euler = [0.0, "a", 0.0] }',
     r"pose at frame 11, bone 'lower' rotation_euler\[1\]: expected a number, got 'a'"),
    ("bones.lower = { rotation_euler = [0.0, 90.0, 0.0] }",
     'bones.lower = { rotation_euler = [0.0, 90.0, 0.0], rotation_mode = "QXZ" }',
     "pose at frame 11, bone 'lower' rotation_mode: must be one of XYZ"),
    ("measure_frames = [1, 11]", 'measure_frames = [1, "x"]',
     r"measure_frames\[1\]: expected an integer, got 'x'"),
    ("measure_frames = [1, 11]", "measure_frames = [1, 5.5]", r"measure_frames\[1\]: expected an integer, got 5.5"),
    ("measure_frames = [1, 11]", "measure_frames = 5", "measure_frames: expected an array, got 5"),
    ("measure_frames = [1, 11]", "measure_frames = [1, 12]", r"measure_frames\[1\]: frame 12 is outside 1-11"),
    ("frame_start = 1", 'frame_start = "one"', "frame_start: expected an integer, got 'one'"),
    ("frame_start = 1", "", "frame_start: missing"),
    ('head = [1.0, 0.0, 0.0]', 'head = [1.0, 0.0, true]', r"bone 'lower' head\[2\]: expected a number, got True"),
    ('head = [1.0, 0.0, 0.0]', 'head = [1.0, 0.0]', "bone 'lower' head: expected a list of 3 numbers"),
    ('parent = "upper"', 'parent = "wrist"', "bone 'lower' parent: 'wrist' must be a bone defined before it"),
    ("rings = 5", 'rings = "many"', r"\[mesh\] rings: expected an integer, got 'many'"),
    ("rings = 5", "rings = 5.5", r"\[mesh\] rings: expected an integer, got 5.5"),
    ('type = "cylinder"', 'type = "sphere"', r"\[mesh\] type: must be one of cylinder, gltf"),
    ("frame = 11", 'frame = "last"', r"\[\[poses\]\] 1 frame: expected an integer, got 'last'"),
    ('name = "small"', "name = 3", "name: expected a string, got 3"),
    ('name = "upper"', "name = 3", r"\[\[bones\]\] 0 name: needs a unique name"),
    ('interpolation = "LINEAR"', 'interpolation = "CUBIC"', "interpolation: must be one of CONSTANT"),
    ('rule = "band"', "rule = 3", r"\[weights\] rule: must be one of band, nearest, gltf, got 3"),
]


@pytest.mark.parametrize("old, new, message", MALFORMED)
def test_malformed_field_names_file_and_field(bpy, tmp_path, old, new, message):
    """Each malformed field: SampleRigError "<file>: <field>: <what is wrong>", nothing built."""
    from dqskin.blender import sample_rigs

    text = SMALL_RIG.replace('frame_end = 11', 'frame_end = 11\ninterpolation = "LINEAR"')
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(sample_rigs.SampleRigError, match="^bad\\.toml: " + message):
        sample_rigs.build(str(bad))
    assert len(bpy.data.objects) == 0 and len(bpy.data.armatures) == 0 and len(bpy.data.meshes) == 0
    (tmp_path / "good.toml").write_text(text)
    assert sample_rigs.build(str(tmp_path / "good.toml"))["action"] is not None


def test_non_table_bones_entry(bpy, tmp_path):
    from dqskin.blender import sample_rigs

    start = SMALL_RIG.index("[[bones]]")
    end = SMALL_RIG.index("[mesh]")
    bad = tmp_path / "bad.toml"
    header = SMALL_RIG[:start].replace("measure_frames = [1, 11]", 'measure_frames = [1, 11]\nbones = ["upper", 2]')
    bad.write_text(header + SMALL_RIG[end:])
    with pytest.raises(sample_rigs.SampleRigError, match=r"^bad\.toml: \[\[bones\]\] 0: expected a table, got 'upper'"):
        sample_rigs.load_definition(bad)
    bad.write_text(SMALL_RIG.replace("bones.lower = { rotation_euler = [0.0, 90.0, 0.0] }", "bones = 4"))
    with pytest.raises(sample_rigs.SampleRigError,
                       match=r"^bad\.toml: pose at frame 11 bones: expected a table, got 4"):
        sample_rigs.load_definition(bad)
    bad.write_bytes(b"name = \"\xff\"\n")
    with pytest.raises(sample_rigs.SampleRigError, match="bad.toml: cannot read the definition"):
        sample_rigs.load_definition(bad)


def _gltf_definition(tmp_path, gltf_name):
    path = tmp_path / "figure.toml"
    path.write_text((REPO / "sample_rigs" / "rigged_figure.toml").read_text()
                    .replace('file = "RiggedFigure.gltf"', f'file = "{gltf_name}"'))
    return path


def _data_counts(bpy):
    return {attr: len(getattr(bpy.data, attr)) for attr in
            ("objects", "meshes", "armatures", "actions", "materials", "images", "textures", "collections")}


@GLTF_IMPORT
def test_gltf_with_two_skinned_meshes_leaves_nothing_behind(bpy, tmp_path):
    """A wrong object count removes every datablock the import made (meshes, actions, materials...)."""
    import json

    from dqskin.blender import sample_rigs

    gltf = json.loads((REPO / "sample_rigs" / "RiggedFigure.gltf").read_text())
    gltf["nodes"].append({"name": "Proxy2", "mesh": 0, "skin": 0})
    gltf["nodes"][0]["children"].append(len(gltf["nodes"]) - 1)
    (tmp_path / "two.gltf").write_text(json.dumps(gltf))
    before = _data_counts(bpy)
    with pytest.raises(sample_rigs.SampleRigError, match="two.gltf: expected one armature and one skinned mesh, "
                                                         "got 1 and 2"):
        sample_rigs.build(str(_gltf_definition(tmp_path, "two.gltf")))
    assert _data_counts(bpy) == before


@GLTF_IMPORT
def test_gltf_rig_builds_in_the_default_startup_file(bpy):
    """Blender's startup file has "Collection" active (not the scene collection): the importer added
    its bone-shape sphere there and then failed to unlink it from the scene collection, so the
    rigged figure could not be built in a new file. The user's active collection comes back."""
    from dqskin.blender import sample_rigs

    bpy.ops.wm.read_factory_settings()  # the startup file: Cube, Light, Camera in "Collection"
    view_layer = bpy.context.view_layer
    assert view_layer.active_layer_collection.name == "Collection"
    rig = sample_rigs.build("rigged_figure")
    assert rig["mesh"].type == "MESH" and rig["armature"].type == "ARMATURE"
    assert view_layer.active_layer_collection.name == "Collection"
    assert {"Cube", "Light", "Camera"} <= {o.name for o in bpy.data.objects}


@GLTF_IMPORT
def test_gltf_importer_failure_leaves_nothing_behind(bpy, tmp_path):
    import json

    from dqskin.blender import sample_rigs

    gltf = json.loads((REPO / "sample_rigs" / "RiggedFigure.gltf").read_text())
    gltf["animations"][0]["channels"][0]["sampler"] = 999        # the meshes import, then the action fails
    (tmp_path / "broken.gltf").write_text(json.dumps(gltf))
    (tmp_path / "garbage.gltf").write_text("{ not json")
    before = _data_counts(bpy)
    for name in ("broken.gltf", "garbage.gltf"):
        with pytest.raises(sample_rigs.SampleRigError, match=f"{name}: Blender's glTF importer failed: .") as error:
            sample_rigs.build(str(_gltf_definition(tmp_path, name)))
        assert "Location:" not in str(error.value), str(error.value)  # the importer's error, not where it was
        assert _data_counts(bpy) == before, name


def test_bad_definitions_say_which_file_and_what(bpy, tmp_path):
    from dqskin.blender import sample_rigs

    with pytest.raises(sample_rigs.SampleRigError, match="no sample rig of that name"):
        sample_rigs.build("no_such_rig")
    source = (REPO / "sample_rigs" / "candy_wrapper.toml").read_text()
    broken = tmp_path / "broken.toml"
    broken.write_text(source.replace('bones.lower = { rotation_euler = [0.0, 180.0, 0.0] }',
                                     'bones.wrist = { rotation_euler = [0.0, 180.0, 0.0] }'))
    with pytest.raises(sample_rigs.SampleRigError, match=r"broken\.toml.*unknown bone 'wrist'"):
        sample_rigs.build(str(broken))
    broken.write_text(source.replace('rule = "band"', 'rule = "envelope"'))
    with pytest.raises(sample_rigs.SampleRigError, match=r"broken\.toml: \[weights\] rule: must be one of"):
        sample_rigs.build(str(broken))
    broken.write_text(source.replace("width = 1.0 ", "width = 1.5 "))
    with pytest.raises(sample_rigs.SampleRigError, match=r"broken\.toml: band width 1\.5"):
        sample_rigs.build(str(broken))
    assert len(bpy.data.objects) == 0 and len(bpy.data.armatures) == 0     # nothing half-built


# --- the demo (scripts/demo.py, `make demo`) -------------------------------------------------------

def load_demo():
    import importlib.util

    spec = importlib.util.spec_from_file_location("dqskin_demo", REPO / "scripts" / "demo.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_demo_table_shows_the_pinch(bpy):
    demo = load_demo()
    rows = {r["twist"]: r for r in demo.measure_table([0, 90, 180])}
    assert rows[0]["lbs_radius"] == pytest.approx(0.5, abs=1e-5) and rows[0]["lbs_volume"] == pytest.approx(1.0)
    assert rows[90]["lbs_radius"] == pytest.approx(0.35355, abs=1e-4)
    assert rows[180]["lbs_radius"] < 0.05
    for r in rows.values():
        assert r["dqs_radius"] == pytest.approx(0.5, abs=1e-4)
        assert r["dqs_volume"] > 0.99
        assert r["gap_to_blender"] < 2e-5                     # dqskin's engine against Blender's modifier
    assert rows[180]["lbs_volume"] < 0.7
    text = demo.format_table(list(rows.values()))
    assert "LBS min radius" in text and len(text.splitlines()) == 5


def object_height(image):
    """Rows covered by the object in the panel's middle column (background is flat light grey)."""
    column = image[:, image.shape[1] // 2, :]
    background = image[2, 2, :]
    return int(np.count_nonzero(np.abs(column - background).max(axis=1) > 0.05))


def test_demo_writes_the_picture_and_the_plot_and_lbs_visibly_pinches(bpy, tmp_path):
    demo = load_demo()
    result = demo.run(tmp_path, angles=[0.0, 180.0], curve_step=45.0, log=lambda *a: None)
    import matplotlib.image

    picture = matplotlib.image.imread(str(result["image_path"]))
    plot = matplotlib.image.imread(str(result["plot_path"]))
    assert picture.shape[1] >= 2 * 320 and picture.shape[0] >= 3 * 240 and plot.shape[0] > 100
    images = result["images"]
    assert images[("lbs", 0.0)].shape[:2] == (240, 320)
    rest = object_height(images[("lbs", 0.0)])
    assert rest > 60                                          # the cylinder fills the panel's middle
    assert abs(object_height(images[("dqs", 180.0)]) - rest) <= 0.1 * rest   # DQS: still round
    assert object_height(images[("lbs", 180.0)]) < 0.2 * rest               # LBS: pinched to a point
    assert [r["twist"] for r in result["curve"]] == [0.0, 45.0, 90.0, 135.0, 180.0]


def test_build_refuses_edit_mode(bpy):
    from dqskin.blender import sample_rigs

    rig = sample_rigs.build("candy_wrapper")
    bpy.context.view_layer.objects.active = rig["mesh"]
    bpy.ops.object.mode_set(mode="EDIT")
    count = len(bpy.data.objects)
    with pytest.raises(sample_rigs.SampleRigError, match="Object Mode"):
        sample_rigs.build("elbow")
    bpy.ops.object.mode_set(mode="OBJECT")
    assert len(bpy.data.objects) == count
