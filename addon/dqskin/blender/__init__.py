# SPDX-License-Identifier: GPL-3.0-or-later
"""The bridge between Blender data and dqskin's arrays. Every module here imports bpy."""
