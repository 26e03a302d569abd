# SPDX-License-Identifier: GPL-3.0-or-later
"""Throughput of dqskin.core.motor on one million float64 motors, as a table.

A benchmark, not a test: numbers depend on the machine and its load. Run with
``make bench`` or ``.venv/bin/python scripts/bench_motor.py [--n N] [--repeat R]``.
"""
import argparse
import time

import numpy as np

from dqskin.core import motor as M


def best_time(fn, repeat):
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000, help="motors per call (default 1e6)")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs per row; the best is kept")
    args = parser.parse_args(argv)
    n = args.n
    rng = np.random.default_rng(0)
    a = M.from_quat_translation(rng.normal(size=(n, 4)), rng.normal(size=(n, 3)))
    b = M.from_quat_translation(rng.normal(size=(n, 4)), rng.normal(size=(n, 3)))
    pts = rng.normal(size=(n, 3))
    bv = M.log(a)
    t = rng.uniform(size=n)

    rows = [
        ("mul", "element-wise product", lambda: M.mul(a, b), None),
        ("apply_points", "element-wise sandwich", lambda: M.apply_points(a, pts), 10e6),
        ("apply_points", "one motor, many points", lambda: M.apply_points(a[0], pts), 50e6),
        ("log", "", lambda: M.log(a), 5e6),
        ("exp", "", lambda: M.exp(bv), 5e6),
        ("sclerp", "element-wise", lambda: M.sclerp(a, b, t), 1e6),
        ("normalize", "", lambda: M.normalize(a), None),
        ("to_matrix", "", lambda: M.to_matrix(a), None),
        ("from_matrix", "", lambda: M.from_matrix(M.to_matrix(a[: n // 10])), None),
    ]
    print(f"dqskin.core.motor throughput, float64, n = {n:,}, best of {args.repeat}")
    print(f"{'function':<14}{'case':<26}{'ms':>9}{'M ops/s':>10}{'target':>9}  ok")
    for name, case, fn, target in rows:
        count = n // 10 if name == "from_matrix" else n
        sec = best_time(fn, args.repeat)
        rate = count / sec
        tgt = f"{target / 1e6:.0f}" if target else "-"
        ok = "" if target is None else ("yes" if rate >= target else "NO")
        print(f"{name:<14}{case:<26}{sec * 1e3:9.1f}{rate / 1e6:10.2f}{tgt:>9}  {ok}")


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
