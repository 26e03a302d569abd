# SPDX-License-Identifier: GPL-3.0-or-later
"""Input checks at the core's boundary: shape, dtype, finiteness (numpy only).

Every public core function checks its arrays here once, so that the inner code can assume clean
arrays. Each check raises ``ValueError`` with one line naming the argument (``name``, as the
caller spells it, e.g. ``"deform"`` or ``"mul(a, b): a"``), what was expected and what came.

- :func:`numeric`    ``np.asarray`` of the input, refusing non-numeric dtypes;
- :func:`all_finite` / :func:`finite`   no NaN or Inf (one fast pass when nothing overflows);
- :func:`vectors`    ``(N, 3)`` points or directions, optionally with a fixed N;
- :func:`last_axis`  ``(..., width)`` float64 (motors, bivectors, quaternions);
- :func:`matrices`   ``(B, 4, 4)`` float64 bone matrices, naming the bones that hold NaN or Inf;
- :func:`some`       a short list of offending indices for a message.
"""

import numpy as np

__all__ = ["some", "numeric", "all_finite", "finite", "vectors", "last_axis", "matrices"]


def some(items, limit=8):
    """``"1, 4, 9"``, or the first ``limit`` items and ``"… (n in all)"``, for an error message."""
    items = [int(i) for i in items]
    text = ", ".join(str(i) for i in items[:limit])
    return text + (f", … ({len(items)} in all)" if len(items) > limit else "")


def numeric(x, name, expected="an array", bools=False):
    """``np.asarray(x)``; ValueError unless its dtype is a number (integer or float; bool if ``bools``)."""
    arr = np.asarray(x)
    if arr.dtype.kind not in ("fiub" if bools else "fiu"):
        raise ValueError(f"{name} must be {expected} of numbers, got dtype {arr.dtype}")
    return arr


def all_finite(arr):
    """True when ``arr`` holds no NaN or Inf.

    A sum is finite exactly when no entry is NaN or Inf, unless it overflows; only then is the
    exact (slower, allocating) test needed.
    """
    return bool(np.isfinite(np.add.reduce(arr, axis=None))) or bool(np.isfinite(arr).all())


def finite(arr, name):
    """``arr`` itself; ValueError when it holds NaN or Inf."""
    if not all_finite(arr):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def vectors(x, name, count=None, dtype=np.float64, check_finite=True):
    """``(N, 3)`` C-contiguous array of ``dtype`` (a view when nothing changes).

    ``count`` fixes N; ``check_finite=False`` skips the finiteness pass (the skinning kernels'
    per-frame points, where a full scan would cost as much as the kernel's first step).
    """
    arr = np.asarray(x)
    if arr.ndim != 2 or arr.shape[1] != 3 or (count is not None and arr.shape[0] != count):
        raise ValueError(f"{name} must have shape ({'N' if count is None else count}, 3), got {arr.shape}")
    arr = numeric(arr, name, "an (N, 3) array")
    arr = np.ascontiguousarray(arr, dtype=dtype)
    return finite(arr, name) if check_finite else arr


def last_axis(x, width, name, what=""):
    """``(..., width)`` float64 array, finite (``what`` describes the components)."""
    what = f" {what}" if what else ""
    arr = numeric(x, name, f"an array of shape (..., {width}){what}", bools=True)
    if arr.ndim == 0 or arr.shape[-1] != width:
        raise ValueError(f"{name} must have shape (..., {width}){what}, got {arr.shape}")
    if arr.dtype != np.float64:
        arr = arr.astype(np.float64)
    return finite(arr, name)


def matrices(m, name, count=None, count_owner="the skin layout"):
    """``(B, 4, 4)`` float64 copy of ``m``, finite; ``count`` fixes B (``count_owner`` has that many bones)."""
    try:
        m = np.array(m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a (B, 4, 4) array of numbers: {exc}") from None
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (B, 4, 4), got {m.shape}")
    if count is not None and m.shape[0] != count:
        raise ValueError(f"{name} has {m.shape[0]} matrices but {count_owner} has {count} bones")
    if not all_finite(m):
        bad = ~np.isfinite(m).all(axis=(1, 2))
        raise ValueError(f"{name}: the matrices of bones {some(np.flatnonzero(bad))} contain NaN or Inf")
    return m
