"""Blender-free core of dqskin: numpy only (no bpy, no mathutils).

Modules: ``motor`` (PGA motors), ``skinning`` (LBS/DQS), ``interpolation``
(keyed-pose sclerp), ``metrics`` (volume, radii, displacement), ``meshes``
(procedural meshes for the sample rigs).
"""
