"""The bridge between Blender data and dqskin's arrays. Every module here imports bpy."""
