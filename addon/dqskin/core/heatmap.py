# SPDX-License-Identifier: GPL-3.0-or-later
"""The comparison's colour ramp (numpy only): a per-vertex distance to an RGBA colour.

Blue means no difference, pale grey the middle, red the legend's top; colours are linear RGB,
as Blender stores a ``FLOAT_COLOR`` attribute.
"""
from __future__ import annotations

import numpy as np

__all__ = ("HEAT_STOPS", "heat_colours")

#: Blue (no difference) -> pale grey -> red (the legend's top), linear RGB.
HEAT_STOPS = np.array([[0.05, 0.15, 0.80], [0.80, 0.80, 0.80], [0.85, 0.05, 0.05]])


def heat_colours(values, top) -> np.ndarray:
    """(N, 4) float32 RGBA for ``values`` (N,) on the scale 0 -> ``top`` (clamped).

    ``top <= 0`` (nothing moved): all blue. NaN values count as 0, so no NaN reaches a colour.
    """
    values = np.nan_to_num(np.asarray(values, dtype=np.float64).reshape(-1), nan=0.0)
    t = np.clip(values / top, 0.0, 1.0) if top > 0.0 else np.zeros_like(values)
    x = t * (len(HEAT_STOPS) - 1)
    i = np.minimum(x.astype(np.int64), len(HEAT_STOPS) - 2)
    f = (x - i)[:, None]
    rgb = HEAT_STOPS[i] * (1.0 - f) + HEAT_STOPS[i + 1] * f
    return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1).astype(np.float32)
