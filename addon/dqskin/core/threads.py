# SPDX-License-Identifier: GPL-3.0-or-later
"""The thread pool of the per-frame kernels, and the per-call choice of 1 thread or several.

numpy releases the GIL inside its loops, so chunks of vertices run in parallel on a shared
:class:`~concurrent.futures.ThreadPoolExecutor`. :func:`run` calls ``task(worker, i)`` for every
item ``i`` in ``range(count)``, item i on worker ``i % threads`` (so a worker may own buffers);
with a ``choosers`` dict it lets a :class:`ThreadChooser` per ``kind`` pick 1 thread or
``threads`` from the measured call times (threads only help when cores are free).
"""

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

__all__ = ["THREADS", "ThreadChooser", "submit", "run"]

#: Worker threads for the per-frame kernels.
THREADS = max(1, min(4, os.cpu_count() or 1))


class ThreadChooser:
    """Picks 1 thread or ``threads`` per call from their measured call times.

    Keeps, per option, ``[calls, average seconds]`` (a moving average, weight 0.3 for the
    newest call; each option's first call only warms up). It runs the faster option and, every
    ``retry`` calls, the other one once. That retry's time replaces the other option's average
    outright instead of entering it with weight 0.3: the old average is at least ``retry`` calls
    old, so it says little about the machine now (the other core turned busy or idle), and one
    retry is enough to switch back. ``self[option]`` gives the record (the benchmark reads it).
    """

    def __init__(self, threads, retry=16):
        self.threads = threads
        self.retry = retry
        self.calls = 0
        self.records = {1: [0, 0.0], threads: [0, 0.0]}
        self._retrying = False

    def __getitem__(self, option):
        return self.records[option]

    def items(self):
        return self.records.items()

    def choose(self):
        one, many = self.records[1], self.records[self.threads]
        call, self.calls = self.calls, self.calls + 1
        self._retrying = False
        if one[0] < 2 or many[0] < 2:  # try each option until it has a timed call
            return self.threads if many[0] <= one[0] else 1
        faster = 1 if one[1] <= many[1] else self.threads
        if call % self.retry == 0:
            self._retrying = True
            return self.threads if faster == 1 else 1
        return faster

    def record(self, option, elapsed):
        rec = self.records[option]
        if rec[0] == 1 or self._retrying:
            rec[1] = elapsed
        elif rec[0] > 1:
            rec[1] = 0.7 * rec[1] + 0.3 * elapsed
        rec[0] += 1


_POOL = None
_POOL_LOCK = threading.Lock()


def submit(work, threads):
    """Futures of ``work(t)`` for t in range(threads), on the shared pool (grown if needed)."""
    global _POOL
    with _POOL_LOCK:  # submit under the lock: the pool is never replaced mid-submission
        if _POOL is None or _POOL._max_workers < threads:
            if _POOL is not None:
                _POOL.shutdown(wait=False)  # its idle workers exit; submitted work finishes
            _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="dqskin")
        return [_POOL.submit(work, t) for t in range(threads)]


def run(count, task, threads, choosers=None, kind=None):
    """Call ``task(worker, i)`` for i in ``range(count)``, item i on worker ``i % n``.

    ``n`` is ``min(threads, count)``, or, when ``choosers`` (a dict) is given and n > 1, what
    ``choosers[kind]`` (a :class:`ThreadChooser`, made on first use) picks: 1 or n. On a busy
    machine handing the GIL between threads costs more than it gains, so the choice is timed.
    """
    threads = min(threads, count)
    if threads > 1 and choosers is not None:
        chooser = choosers.get(kind)
        if chooser is None or chooser.threads != threads:
            chooser = choosers[kind] = ThreadChooser(threads)
        choice = chooser.choose()
        t0 = time.perf_counter()
        _run_with(count, task, choice)
        chooser.record(choice, time.perf_counter() - t0)
        return
    _run_with(count, task, threads)


def _run_with(count, task, threads):
    def work(worker):
        for i in range(worker, count, threads):
            task(worker, i)

    if threads <= 1:
        if count:
            work(0)
        return
    for future in submit(work, threads):
        future.result()
