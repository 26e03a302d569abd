# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender-free core of dqskin: numpy only (no bpy, no mathutils).

Modules: ``motor`` (PGA motors), ``skinning`` (LBS/DQS/blend, the public skins) with its
parts ``layout`` (the bind), ``dquat`` (Blender's matrix -> dual quaternion), ``kernels``
(per-chunk kernels) and ``threads`` (thread pool), ``checks`` (input checks),
``interpolation`` (keyed-pose sclerp), ``metrics`` (volume, radii, displacement), ``meshes``
(procedural meshes for the sample rigs), ``pc2`` (point caches). See README.md.
"""
