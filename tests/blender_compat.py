# SPDX-License-Identifier: GPL-3.0-or-later
"""What tests need to do differently per Blender version (4.2, 4.5, 5.0), in one place."""

import pytest

#: Blender 4.2.23's glTF importer can crash (SIGSEGV in its ``create_bones``, at
#: ``context.window.scene = ...`` or the ``mode_set(mode="EDIT")`` after it) when it runs late in a
#: long test process; 450 imports in a fresh process did not. Tests that run the importer in-process
#: carry this mark: under 4.2 each runs alone in a fresh pytest process (a user's Blender session),
#: so the importer's crash cannot take the rest of the suite with it.
GLTF_IMPORT = pytest.mark.fresh_process(versions=((4, 2),), reason="Blender 4.2's glTF importer crashes late in a "
                                        "long process")

#: The same crash outside the importer: 4.2.23 segfaulted at a test's own ``context.window.scene = ...``
#: late in a CI run (test_stack, after 900 tests; it had passed in the runs before). Tests that switch the
#: window's scene carry this mark.
SCENE_SWITCH = pytest.mark.fresh_process(versions=((4, 2),), reason="Blender 4.2 can crash switching the window's "
                                         "scene late in a long process")


def select_bone(pose_bone, state=True):
    """Select (or deselect) a pose bone: ``PoseBone.select`` from 5.0, ``Bone.select`` before."""
    (pose_bone if hasattr(pose_bone, "select") else pose_bone.bone).select = state
