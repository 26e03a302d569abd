# SPDX-License-Identifier: GPL-3.0-or-later
"""Clean cancellation on SIGTERM (how a render farm, OpenJD among them, cancels a task) and on Ctrl+C
(SIGINT, how a user at a terminal does).

    status = cancel.run(work, grace=2.0, cleanup=frames.remove_partials, line=lambda: "...")

runs ``work()`` under an :class:`OnCancel` guard: SIGTERM or SIGINT raises :class:`Cancelled` in the main
thread, ``cleanup()`` runs, the one line (``cancel.received()`` names the signal) is printed, and the
status is 143 for SIGTERM, 130 for SIGINT, as a shell reports them; otherwise it is ``work()``'s.

A signal that arrives while one of Blender's handlers runs (``bpy.app.handlers``, e.g. dqskin's
freshness handler during ``frame_set``) is not raised there: Blender would catch it, print a
traceback and go on (Python's own KeyboardInterrupt did exactly that: Ctrl+C in a render was
swallowed by the handler's traceback, and every frame was rendered, status 0). The watchdog sends
it again every 0.1 s until it lands outside a handler. A process started with SIGINT ignored (a
background job of a shell without job control) keeps ignoring it.

Python runs a signal handler in the main thread between bytecodes only, so while Blender renders
a frame (one long C call, which releases the GIL) the handler waits for the frame. A watchdog
thread, woken at once through ``signal.set_wakeup_fd``, gives the main thread ``grace`` seconds;
if it is still inside Blender then, the watchdog runs ``cleanup`` (removes the partial files in
progress), prints the line and ends the process with ``os._exit`` (128 + the signal's number).
Either way the task stops within about ``grace`` seconds plus one handler run, leaves no partial
file (files get their final names only by ``os.replace``), prints one line and exits with 143
(SIGTERM, ``EXIT_CANCELLED``) or 130 (SIGINT).

The Blender binary (``blender -b --python``) installs its own C handler for SIGINT before Python
starts: Python reports it as None, and cannot put it back. The guard takes the signal over all the
same, and leaves the default action (SIG_DFL) in its place when it ends.
"""
import os
import signal
import sys
import threading

__all__ = ("EXIT_CANCELLED", "Cancelled", "OnCancel", "run", "check", "received")

#: 143 = 128 + SIGTERM, the status a shell reports for a process ended by SIGTERM.
EXIT_CANCELLED = 128 + int(signal.SIGTERM)
#: The signals a guard turns into :class:`Cancelled`.
SIGNALS = (signal.SIGTERM, signal.SIGINT)


#: Seconds between the watchdog's repeated signals while the first one could not be raised.
_RESIGNAL = 0.1


def _inside_blender_handler(frame):
    """True when ``frame`` runs (somewhere below) a function of ``bpy.app.handlers`` or a render engine's
    Python callback (Cycles renders a frame inside ``CyclesRender.render``): an exception raised there is
    caught by Blender, printed as a traceback and the work goes on."""
    bpy = sys.modules.get("bpy")
    handlers = getattr(getattr(bpy, "app", None), "handlers", None)
    if handlers is None:
        return False
    engine = getattr(getattr(bpy, "types", None), "RenderEngine", None)
    codes = set()
    for name in dir(handlers):
        registered = getattr(handlers, name, None)
        if isinstance(registered, list):
            codes.update(getattr(f, "__code__", None) for f in registered)
    codes.discard(None)
    while frame is not None:
        if frame.f_code in codes:
            return True
        if engine is not None and isinstance(frame.f_locals.get("self"), engine):
            return True
        frame = frame.f_back
    return False


class Cancelled(BaseException):
    """SIGTERM or SIGINT arrived. A BaseException, so that no ``except Exception`` on the way swallows it."""

    def __init__(self, signum=signal.SIGTERM):
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def status(self):
        """The exit status a shell reports for a process that this signal ended: 128 + its number."""
        return 128 + self.signum


_ACTIVE = []  # the OnCancel of the main thread while its block runs
_RECEIVED = [signal.SIGTERM]  # the signal a guard last received


def received():
    """The name of the signal a guard last received ("SIGTERM" when none did yet), for a cancel line."""
    return signal.Signals(_RECEIVED[-1]).name


def run(work, grace, cleanup=None, line=None):
    """``work()``'s result, or, when SIGTERM or SIGINT stops it: ``cleanup()`` (what is half-written), the
    line ``line()`` printed once (the watchdog's too) and the signal's status. Other exceptions pass."""
    guard = OnCancel(grace, cleanup=cleanup, line=line)
    try:
        with guard:
            return work()
    except Cancelled as stop:
        if cleanup is not None:
            cleanup()
        guard.report(line() if line is not None else f"cancelled ({received()})")
        return stop.status


def check():
    """Raise :class:`Cancelled` if a signal arrived that was not raised yet. A long loop calls this
    between its steps (render.py: between frames): a signal that kept landing inside Blender's
    handlers (where the skinning of a frame runs, most of a small frame's time) would otherwise wait
    for the watchdog's grace while the loop went on to the end."""
    guard = _ACTIVE[-1] if _ACTIVE else None
    if guard is not None and guard.cancelled and not guard._raised:
        guard._raised = True
        raise Cancelled(guard.signum)


class OnCancel:
    """Context manager: SIGTERM or SIGINT raises :class:`Cancelled` in the main thread; a watchdog ends
    the process after ``grace`` seconds if the main thread is stuck in a C call. Outside the main
    thread it does nothing (Python accepts signal handlers in the main thread only)."""

    def __init__(self, grace=2.0, cleanup=None, line=None):
        self.grace = float(grace)
        self.cleanup = cleanup             # callable: remove what is half-written
        self.line = line                   # callable -> str: the watchdog's line
        self.cancelled = False
        self.signum = None                 # the first signal received
        self._raised = False
        self._finished = threading.Event()
        # Held by the watchdog while it re-sends or ends the process, and by __exit__ while it marks the
        # block finished: no signal is re-sent once the handlers are being restored.
        self._state = threading.Lock()
        self._reported = threading.Lock()
        self._active = False

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._previous = {}
        for signum in SIGNALS:
            previous = signal.getsignal(signum)
            if previous is not signal.SIG_IGN:  # an ignored Ctrl+C stays ignored
                signal.signal(signum, self._raise)
                self._previous[signum] = previous
        self._previous_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        threading.Thread(target=self._watch, daemon=True, name="dqskin-cancel").start()
        self._active = True
        _ACTIVE.append(self)
        return self

    def __exit__(self, exc_type, *exc):
        if self._active:
            self._active = False
            if _ACTIVE and _ACTIVE[-1] is self:
                _ACTIVE.pop()
            with self._state:
                self._finished.set()
            signal.set_wakeup_fd(self._previous_fd)
            for signum, previous in self._previous.items():
                # None: a handler installed outside Python (the Blender binary's SIGINT); Python cannot
                # put it back, so the default action takes its place.
                signal.signal(signum, signal.SIG_DFL if previous is None else previous)
            os.close(self._write)          # the watchdog reads end-of-file and returns
            if exc_type is None and self.cancelled and not self._raised:
                # A signal that kept landing inside Blender until the work ended: still a cancel (143,
                # 130), not a success that the farm (or the user's shell) would take for the task's.
                self._raised = True
                raise Cancelled(self.signum)
        return False

    def report(self, line):
        """Print ``line`` to stderr unless the watchdog (or an earlier call) printed one; True if printed."""
        if not self._reported.acquire(blocking=False):
            return False
        print(line, file=sys.stderr, flush=True)
        return True

    def _raise(self, signum, frame):
        if self.signum is None:
            self.signum = int(signum)
            _RECEIVED.append(self.signum)
        self.cancelled = True
        if self._raised:
            return                         # already on its way out
        if _inside_blender_handler(frame):
            # Blender would print the traceback and carry on with the frame: raise later, at the
            # watchdog's next signal, once the handler has returned.
            return
        self._raised = True
        raise Cancelled(self.signum)

    def _watch(self):
        try:
            while True:
                data = os.read(self._read, 64)
                if not data:               # __exit__ closed the pipe: finished normally
                    os.close(self._read)
                    return
                woke = [signum for signum in self._previous if int(signum) in data]
                if woke:
                    break
        except OSError:
            return
        # The main thread's handler sets self.signum (and the line's received()) once it runs, which a
        # long C call delays: until then, the signal this pipe carried.
        signum = woke[0]
        steps = max(1, int(self.grace / _RESIGNAL))
        for _ in range(steps):
            if self._finished.wait(_RESIGNAL):
                return
            with self._state:
                if self._finished.is_set():
                    return
                if not self._raised:       # the first signal came inside a Blender handler: again
                    try:
                        signal.pthread_kill(threading.main_thread().ident, self.signum or signum)
                    except (OSError, ValueError):
                        pass
        # The main thread is still inside Blender: end the process from here (holding the lock, so that
        # the block cannot finish in between; __exit__ then waits for the exit).
        self._state.acquire()
        if self._finished.is_set():
            self._state.release()
            return
        if self.signum is None:
            _RECEIVED.append(int(signum))
        if self.cleanup is not None:
            try:
                self.cleanup()
            except Exception:
                pass
        self.report(self.line() if self.line is not None else f"cancelled ({received()})")
        try:  # (Blender's exit would remove its session temp folder; nothing may stop the exit below)
            import _exit  # scripts/_exit.py

            _exit.purge_session_tempdir()
        except Exception:
            pass
        os._exit(128 + int(self.signum or signum))
