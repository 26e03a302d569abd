# SPDX-License-Identifier: GPL-3.0-or-later
"""The errors dqskin raises for input it refuses: one base class, one ``except``.

Every message names the object, bone, file or option at fault and says what to do. They are
``ValueError`` subclasses, so code written against the first releases (``except ValueError``)
still catches them. Nothing here imports bpy: the core, the bridge, the ui and the scripts
all raise and catch these.
"""

__all__ = ("DqskinError", "SkinningError", "ActionError", "SampleRigError", "RenderSetupError")


class DqskinError(ValueError):
    """dqskin refused this input; the message names it and says what to do."""


class SkinningError(DqskinError):
    """Bad input for skinning; the message names the object and what to do."""


class ActionError(DqskinError):
    """An action or its keys cannot be interpolated; the message names the bone and what to do."""


class SampleRigError(DqskinError):
    """A sample-rig definition is unusable; the message names the file and the field."""


class RenderSetupError(DqskinError):
    """A scene cannot be rendered as asked (no skinned mesh, a bad frame range, ...)."""
