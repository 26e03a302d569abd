# SPDX-License-Identifier: GPL-3.0-or-later
"""The method names the batch tools take (render.py, regress.py, farm.py), in one place (no bpy)."""

METHODS = ("lbs", "dqs", "cor", "blend", "compare")
#: The methods only dqskin's engine has, by what Blender's Armature modifier lacks for them.
ENGINE_ONLY = {"cor": "Centers of Rotation", "blend": "per-vertex LBS/DQS blend"}
