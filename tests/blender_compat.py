# SPDX-License-Identifier: GPL-3.0-or-later
"""What tests need to do differently per Blender version (4.2, 4.5, 5.0), in one place."""


def select_bone(pose_bone, state=True):
    """Select (or deselect) a pose bone: ``PoseBone.select`` from 5.0, ``Bone.select`` before."""
    (pose_bone if hasattr(pose_bone, "select") else pose_bone.bone).select = state
