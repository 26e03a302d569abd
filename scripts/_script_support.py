# SPDX-License-Identifier: GPL-3.0-or-later
"""What scripts/render.py and scripts/regress.py share: the checkout's package, their own
arguments under a Blender binary, silencing Blender's chatter on stdout, and the two rules every
script follows: ``run`` (the work is a transaction: on failure nothing made is left, one line on
stderr, exit status 1) and ``option`` (shared options checked by ``dqskin.validate``).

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
    if not os.path.isdir(os.path.join(addon, "dqskin")):
        return
    # First, not merely present: the venv's editable install appends the same folder after
    # PYTHONPATH's entries, and an earlier dqskin there (another checkout's) must not win.
    while addon in sys.path:
        sys.path.remove(addon)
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


# --- every script runs as a transaction, and validates its options in the add-on's one layer ------

def option(name, value, flag):
    """``flag``'s value checked against the shared bound ``name`` of ``dqskin.validate.BOUNDS``
    (e.g. ``option("fps", args.fps, "--fps")``); raises ``DqskinError`` naming the option, the value
    and the allowed range. Every script checks a shared option here, so two scripts never disagree."""
    use_checkout_package()
    from dqskin import validate

    return validate.check(name, value, flag)


def option_folder(path, flag):
    """``flag``'s folder checked by ``dqskin.validate.output_folder`` before any work (a file of that
    name, a folder that cannot be made or written): ``DqskinError`` naming the option and the path."""
    use_checkout_package()
    from dqskin import validate

    return validate.output_folder(path, flag)


def error_text(error):
    """One line for an error no check caught (a ValueError deep in the work): its first line."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def run(prog, work, *args, **kwargs):
    """Run ``work(*args, **kwargs)`` as a transaction; returns its result (an exit status, or 0).

    On any exception (bad input, OSError, MemoryError, Blender's RuntimeError) everything it
    created in ``bpy.data`` (and any clean-up registered with ``transaction.on_rollback``, e.g. a
    bake's partial file) is removed, the scene's frame, selection and modifier flags are restored,
    one line ``"<prog>: error: ..."`` goes to stderr, and 1 is returned: never a traceback for bad
    input. Outside Blender (no bpy) it runs plainly with the same one-line errors.
    """
    use_checkout_package()
    try:
        from dqskin.blender import transaction
    except ImportError:
        transaction = None
    from dqskin.errors import DqskinError

    def line(error):
        if transaction is not None:
            return transaction.error_line(error)
        if isinstance(error, OSError):
            return os_error_text(error)
        if isinstance(error, RuntimeError):
            return blender_error_text(error)
        return str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__

    try:
        if transaction is None:
            result = work(*args, **kwargs)
        else:
            with transaction.Transaction():
                result = work(*args, **kwargs)
    except (DqskinError, ValueError, OSError, MemoryError, RuntimeError, OverflowError) as error:
        sys.stdout.flush()
        print(f"{prog}: error: {line(error)}", file=sys.stderr)
        return 1
    return 0 if result is None else result
