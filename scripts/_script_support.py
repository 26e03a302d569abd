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
import re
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


# A .blend's header: "BLENDER-v402" (before 5.0: pointer size, endianness, 3 digits) or
# "BLENDER17-01v0500" (5.0: header size, format, 4 digits). Zstandard-compressed files (Blender's
# default compression) hold it in their first block's literals, so it is searched for, not parsed.
_BLEND_HEADER = re.compile(rb"BLENDER(?:[-_][vV](\d)(\d\d)|\d\d-\d\d[vV](\d\d)(\d\d))")


def blend_saved_by(path):
    """(major, minor) of the Blender that saved the .blend ``path``, read from its header, or None."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
        if head[:2] == b"\x1f\x8b":  # gzip (Blender before 3.0)
            import gzip

            with gzip.open(path, "rb") as f:
                head = f.read(64)
    except OSError:
        return None
    found = _BLEND_HEADER.search(head)
    if found is None:
        return None
    major, minor = (found.group(1), found.group(2)) if found.group(1) else (found.group(3), found.group(4))
    return int(major), int(minor)


def open_error_text(path, error):
    """:func:`blender_error_text` of a failed ``open_mainfile``, and, when the file was saved by a newer
    Blender than this one (which reads it as "not a blend file"), which one."""
    text = blender_error_text(error)
    try:
        import bpy
    except ImportError:
        return text
    saved = blend_saved_by(path)
    if saved is not None and saved > tuple(bpy.app.version[:2]):
        text += (f"; it was saved by Blender {saved[0]}.{saved[1]}, newer than this Blender "
                 f"{bpy.app.version_string}: open it with {saved[0]}.{saved[1]} or later")
    return text


def warn_if_newer(prog, path):
    """After a successful ``open_mainfile``: one warning line on stderr when the file was saved by a
    newer Blender than this one (Blender's own warning, "expect loss of data", is among the output that
    :class:`quiet` hides). Returns the line or None."""
    import bpy

    saved = tuple(bpy.data.version[:2])
    if saved <= tuple(bpy.app.version[:2]):
        return None
    line = (f"{prog}: warning: {os.path.basename(path)} was saved by Blender {saved[0]}.{saved[1]}, newer than "
            f"this Blender {bpy.app.version_string}: what it adds may be lost or shown differently")
    print(line, file=sys.stderr, flush=True)
    return line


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
