# SPDX-License-Identifier: GPL-3.0-or-later
"""The batch-render toolkit of ``scripts/render.py`` and ``scripts/regress.py`` (not part of the add-on).

One module per concern, read as the passes of a render:

- :mod:`batch.scene`: which meshes, engine and output settings, and the :class:`~batch.scene.Stage`
  that shows a method (Blender's Armature modifier, or dqskin's engine through preview objects and
  ``dqskin.blender.compare``) and brings it to a frame;
- :mod:`batch.camera`: an orthographic camera that sees the objects over the whole range (the
  math is ``dqskin.core.framing``);
- :mod:`batch.frames`: frame specs and shards, frame file names, rendering one frame to a file
  (``.partial`` beside it, decoded, then renamed), atomic writes, full-disk detection, PNG;
- :mod:`batch.encoders`: the contact sheet and the animation (GIF with PIL, else MP4 through
  Blender's FFMPEG output).

The scripts put their own folder on ``sys.path`` (a Blender binary does not) and call
``_script_support.use_checkout_package()`` before importing this package, so ``dqskin`` is the
checkout's. ``batch.frames`` imports without bpy (argument parsing runs before bpy is checked);
the other modules import bpy.
"""
