# SPDX-License-Identifier: GPL-3.0-or-later
"""The comparison's colour ramp (numpy only): a per-vertex distance to an RGBA colour.

Blue means no difference, pale grey the middle, red the legend's top; colours are linear RGB,
as Blender stores a ``FLOAT_COLOR`` attribute.

The automatic range has a floor (:func:`heat_top`): two results that agree to float noise
(LBS and DQS at rest agree to about 1e-7) are "the same", all blue, instead of a scale stretched
over that noise, which paints red and white streaks a viewer reads as "they differ here".
"""
from __future__ import annotations

import numpy as np

__all__ = ("HEAT_STOPS", "SAME_TOLERANCE", "same_tolerance", "heat_top", "heat_colours")

#: Distances below this fraction of the rest mesh's bounding-box diagonal count as "the same".
#: float32 positions carry about 6e-8 of their magnitude; 1e-5 is far above that noise and far
#: below anything a viewer can see.
SAME_TOLERANCE = 1e-5

#: Blue (no difference) -> pale grey -> red (the legend's top), linear RGB.
HEAT_STOPS = np.array([[0.05, 0.15, 0.80], [0.80, 0.80, 0.80], [0.85, 0.05, 0.05]])


def same_tolerance(rest_points) -> float:
    """:data:`SAME_TOLERANCE` times the bounding-box diagonal of ``rest_points`` (N, 3)."""
    p = np.asarray(rest_points, dtype=np.float64).reshape(-1, 3)
    return SAME_TOLERANCE * float(np.linalg.norm(np.ptp(p, axis=0))) if len(p) else 0.0


def heat_top(largest, tolerance, fixed=None) -> float:
    """The top of the scale: ``fixed`` when given (> 0), else ``largest``; 0 ("the same", all blue)
    when ``largest`` is at most ``tolerance``."""
    if fixed is not None and fixed > 0.0:
        return float(fixed)
    largest = float(largest)
    return largest if largest > tolerance else 0.0


def heat_colours(values, top, floor=0.0) -> np.ndarray:
    """(N, 4) float32 RGBA for ``values`` (N,) on the scale 0 -> ``top`` (clamped).

    ``top <= 0`` (nothing moved): all blue. Values at most ``floor`` (see :func:`same_tolerance`)
    count as 0. NaN values count as 0, so no NaN reaches a colour.
    """
    values = np.nan_to_num(np.asarray(values, dtype=np.float64).reshape(-1), nan=0.0)
    values = np.where(values > floor, values, 0.0)
    t = np.clip(values / top, 0.0, 1.0) if top > 0.0 else np.zeros_like(values)
    x = t * (len(HEAT_STOPS) - 1)
    i = np.minimum(x.astype(np.int64), len(HEAT_STOPS) - 2)
    f = (x - i)[:, None]
    rgb = HEAT_STOPS[i] * (1.0 - f) + HEAT_STOPS[i + 1] * f
    return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1).astype(np.float32)
