# SPDX-License-Identifier: GPL-3.0-or-later
"""Run the test suite one pytest process per test file, under the Python that runs this script.

``make test-compat`` runs the 4.2 and 4.5 suites with it::

    DQSKIN_COMPAT_SUITE=1 .venv-4.2/bin/python tests/run_by_file.py -m 'not slow'

Why per file: bpy 4.2.23 segfaults inside Blender late in a long process, at calls that pass in a fresh
one (its glTF importer's ``context.window.scene = ...`` after about 450 tests, a test's own scene switch
after 900, a glTF export after 800; each had passed in the runs before and passes alone, hundreds of
times). A crash takes the whole process with it, so one long pytest run under 4.2 loses every test after
the crash and fails CI at random. One process per file keeps each process short (at most about 120
tests), and a file's crash is that file's.

A file whose process dies of a signal is run again once, in a new process, with a line that says so; a
second death fails it, and so does a test that failed before the first death (each child records its
failures as they happen, through this module as a pytest plugin), whatever the second run says. A file
that fails without a crash is not run again. Every file runs even when one
fails. The arguments are passed to each pytest. The status is 0 when every file passed (or had nothing to
run), else 1; the last lines name the files that did not pass.
"""
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import time

TESTS = pathlib.Path(__file__).resolve().parent
REPO = TESTS.parent
#: pytest's status when every test of a file was deselected (``-m 'not slow'`` on a file of slow tests).
NO_TESTS_RAN = 5
_COUNT = re.compile(r"(\d+) (passed|failed|skipped|deselected|errors?|xfailed|xpassed)")
#: Where a child appends the id of each test that fails, as it fails (the driver names the file).
_FAILURES = "DQSKIN_RUN_BY_FILE_FAILURES"


def pytest_runtest_logreport(report):
    """(In each child, loaded with ``-p run_by_file``.) Record a failed test (set-up, call or teardown) at
    once: a process that dies later keeps the verdicts it reached."""
    _record(report)


def pytest_collectreport(report):
    _record(report)


def _record(report):
    path = os.environ.get(_FAILURES)
    if path and report.failed:
        with open(path, "a", encoding="utf-8") as stream:
            stream.write(f"{report.nodeid or '(collection)'}\n")


def _run(path, args, cwd):
    """Run pytest on one file, streaming its output; return (status, its last line, the ids of the tests
    that failed, as the child recorded them)."""
    command = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-p", "run_by_file", *args, str(path)]
    with tempfile.TemporaryDirectory(prefix="run_by_file-") as folder:
        failures = os.path.join(folder, "failed.txt")
        env = dict(os.environ, **{_FAILURES: failures})
        env["PYTHONPATH"] = os.pathsep.join([str(TESTS)] + [p for p in [env.get("PYTHONPATH")] if p])
        proc = subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, errors="replace")
        last = ""
        for line in proc.stdout:
            sys.stdout.write(line)
            if line.strip():
                last = line.strip()
        sys.stdout.flush()
        status = proc.wait()
        try:
            with open(failures, encoding="utf-8") as stream:
                failed = [name for name in dict.fromkeys(stream.read().splitlines()) if name]
        except FileNotFoundError:
            failed = []
    return status, last, failed


def _signal_name(status):
    try:
        return signal.Signals(-status).name
    except ValueError:
        return f"signal {-status}"


def main(args, folder=TESTS, cwd=REPO):
    """Run every ``test_*.py`` of ``folder`` (pytest's working folder: ``cwd``); return the status."""
    files = sorted(pathlib.Path(folder).glob("test_*.py"))
    totals, failed, crashed_once = {}, [], []
    start = time.monotonic()
    for path in files:
        status, last, failed_ids = _run(path, args, cwd)
        if status < 0:  # killed by a signal: Blender's crash, not a test's verdict
            crashed_once.append(path.name)
            print(f"run_by_file: {path.name}'s process died of {_signal_name(status)}; running the file again, "
                  "once, in a new process", flush=True)
            before = failed_ids
            status, last, failed_ids = _run(path, args, cwd)
            if status < 0:
                last = f"its process died of {_signal_name(status)} twice"
            elif before:  # a failure is a failure, whatever the second run says
                status, last = 1, "failed before its process died: " + ", ".join(before)
        if status not in (0, NO_TESTS_RAN):
            failed.append(f"{path.name} ({last})")
            continue
        for number, word in _COUNT.findall(last):
            totals[word] = totals.get(word, 0) + int(number)
    minutes, seconds = divmod(int(time.monotonic() - start), 60)
    order = ["passed", "failed", "errors", "error", "skipped", "deselected", "xfailed", "xpassed"]
    counts = ", ".join(f"{totals[word]} {word}" for word in order if word in totals)
    print(f"run_by_file: {len(files)} files, one process each, in {minutes} min {seconds} s: "
          f"{counts or 'no test ran'} in the files that passed")
    if crashed_once:
        print("run_by_file: run again after a crash: " + ", ".join(crashed_once))
    if failed:
        print("run_by_file: did not pass: " + "; ".join(failed))
        return 1
    return 0


if __name__ == "__main__":
    # DQSKIN_RUN_BY_FILE: another folder of test files, run from that folder (the driver's own tests).
    other = os.environ.get("DQSKIN_RUN_BY_FILE")
    sys.exit(main(sys.argv[1:], folder=other, cwd=other) if other else main(sys.argv[1:]))
