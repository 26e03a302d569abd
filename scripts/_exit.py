# SPDX-License-Identifier: GPL-3.0-or-later
"""Exit a script with its own status under every supported Blender version.

Each script's ``if __name__ == "__main__":`` block ends with::

    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)

bpy 4.2 (measured: 4.2.23) crashes with SIGSEGV (status 139) in the interpreter's teardown once a
property with an ``update=`` callback has been registered, even after it was unregistered, so a
script that enabled the add-on is reported as failed although all its work succeeded. Where the
teardown crashes, :func:`exit` runs the ``atexit`` handlers (bpy's own among them; they do not
crash), flushes stdout and stderr, removes Blender's session temp directory (the
``blender_XXXXXX`` folder of ``bpy.app.tempdir``, which Blender's own exit removes: skipped, every
run would leave one behind in the system's temp folder) and leaves with ``os._exit``, skipping
only the teardown.
bpy 4.5.18 does not crash but can deadlock in Blender's exit code; it skips the teardown too (without
the ``atexit`` handlers). bpy 5.0.1 exits cleanly and gets a plain ``sys.exit``.
"""
import atexit
import os
import shutil
import sys
import traceback

# Blender versions whose Python teardown crashes after a property with update= was registered.
# 4.2 is measured; 4.3 and 4.4 are not and are treated like 4.2 (skipping the teardown is harmless).
CRASHING_TEARDOWN = ((4, 2), (4, 5))  # [first, end)
# bpy 4.5 (measured: 4.5.18) exits cleanly after the add-on, but deadlocks in Blender's own exit code
# once Rigify has generated a rig (seen with gdb; disabling Rigify does not help): a test run that
# generated Rigify's human would never end. Its teardown is skipped too. Seen also after render.py failed
# on a (simulated) full disk: exit() waits in bpy's GlobalState destructor (pthread_cond_destroy) on a
# condition variable that bpy's delayed_close thread still waits on, for ever.
HANGING_TEARDOWN = ((4, 5), (5, 0))  # [first, end)


def teardown_crashes(version=None):
    """True under a Blender (``version``, default the imported bpy's) whose teardown crashes."""
    if version is None:
        bpy = sys.modules.get("bpy")
        app = getattr(bpy, "app", None)
        if app is None:
            return False
        version = tuple(app.version)
    first, end = CRASHING_TEARDOWN
    return first <= tuple(version[:2]) < end


def skips_teardown(version=None):
    """True where :func:`exit` skips the interpreter's teardown: it crashes or hangs there."""
    if teardown_crashes(version):
        return True
    if version is None:
        app = getattr(sys.modules.get("bpy"), "app", None)
        if app is None:
            return False
        version = tuple(app.version)
    first, end = HANGING_TEARDOWN
    return first <= tuple(version[:2]) < end


def purge_session_tempdir():
    """Remove the imported bpy's session temp directory (``bpy.app.tempdir``), as Blender's exit
    does; a process that leaves with ``os._exit`` must call it. Only a folder named
    ``blender_*`` (Blender's session folder) is removed: where Blender could not make one,
    ``tempdir`` is the shared temp folder itself, which is left alone."""
    app = getattr(sys.modules.get("bpy"), "app", None)
    path = getattr(app, "tempdir", None)
    if not path:
        return
    path = os.path.normpath(path)
    if os.path.basename(path).startswith("blender_") and os.path.isdir(path):
        shutil.rmtree(path, ignore_errors=True)


def status_code(status):
    """The process status for ``status`` as ``sys.exit`` understands it (a message means 1)."""
    if status is None:
        return 0
    if isinstance(status, int):
        return status
    print(status, file=sys.stderr)
    return 1


def exit(status=0):  # noqa: A001 (the module's one job)
    """Leave the process with ``status``; under bpy 4.2 and 4.5 without the teardown that crashes
    (4.2) or hangs (4.5)."""
    code = status_code(status)
    if not skips_teardown():
        sys.exit(code)
    # bpy 4.2/4.5: the work is done; flush (4.2: run the atexit handlers), then skip the teardown.
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    if teardown_crashes():  # 4.2: bpy's atexit handlers do not crash; 4.5's exit code may be what hangs
        atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    purge_session_tempdir()
    os._exit(code & 0xFF if code >= 0 else 1)


def run(main, *args):
    """Call ``main(*args)`` and exit with its status: its return value, its ``SystemExit``, or 1
    (after the traceback) for an uncaught exception, 130 for Ctrl-C, as Python itself would."""
    try:
        status = main(*args)
    except SystemExit as stop:
        status = stop.code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        status = 130
    except Exception:  # noqa: BLE001 (the traceback is printed, as Python prints it)
        traceback.print_exc()
        status = 1
    exit(status)
