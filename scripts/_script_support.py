# SPDX-License-Identifier: GPL-3.0-or-later
"""What scripts/render.py and scripts/regress.py share: the checkout's package, their own
arguments under a Blender binary, and silencing Blender's chatter on stdout.

A script imports it after putting its own folder on ``sys.path``: under
``blender -b --python scripts/x.py`` ``sys.path[0]`` is not the script's folder. The lines are

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import _script_support

(``__file__`` is set both by ``python scripts/x.py`` and by Blender's ``--python``.)
"""
import os
import sys

SCRIPTS = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(SCRIPTS)


def use_checkout_package():
    """Import dqskin from this checkout's ``addon/`` (the one place the path is set).

    The venv has the package installed in editable mode from the same folder; a Blender binary
    runs its own Python, which does not know the venv, so the folder is put first on sys.path.
    """
    addon = os.path.join(REPO, "addon")
    if os.path.isdir(os.path.join(addon, "dqskin")) and addon not in sys.path:
        sys.path.insert(0, addon)


def running_in_blender_binary():
    """True under ``blender ... --python script.py``: sys.argv then holds Blender's own options."""
    return any(a in ("--python", "-P") for a in sys.argv[1:])


def script_argv(argv=None):
    """The script's own arguments: ``argv`` when given; after ``--`` under a Blender binary
    (none without ``--``); else ``sys.argv[1:]``."""
    if argv is not None:
        return list(argv)
    if "--" in sys.argv:
        return sys.argv[sys.argv.index("--") + 1:]
    if running_in_blender_binary():
        return []
    return sys.argv[1:]


def os_error_text(error):
    """One line for an OSError: the full text when it names a file, else just the reason."""
    return str(error) if error.filename or not error.strerror else error.strerror


def blender_error_text(error):
    """One line for a RuntimeError raised by a Blender operator: the last line, without 'Error: '."""
    reason = (str(error).strip().splitlines() or ["unknown error"])[-1]
    return reason.removeprefix("Error: ")


class quiet:
    """Silence Blender's own output on stdout (file descriptor 1) inside the block.

    ``quiet(False)`` does nothing (a ``--verbose`` switch). Python's ``sys.stdout`` is flushed
    on the way in and out, so lines printed before and after keep their order.
    """

    def __init__(self, active=True):
        self.active = active
        self.saved = None

    def __enter__(self):
        if self.active:
            sys.stdout.flush()
            self.saved = os.dup(1)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.close(devnull)
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            sys.stdout.flush()
            os.dup2(self.saved, 1)
            os.close(self.saved)
            self.saved = None
