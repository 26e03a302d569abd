# SPDX-License-Identifier: GPL-3.0-or-later
"""Interpolation of keyed bone poses by screws: piecewise sclerp and a smooth (C1) variant.

numpy only. Shapes:

- key motors ``(B, K, 8)``: B bones, K keys each, in :mod:`dqskin.core.motor` layout;
- key times ``(K,)`` shared by all bones, or ``(B, K)`` one row per bone; strictly increasing;
- sample times ``(F,)``;
- results ``(B, F, 8)`` (motors) and ``(B, F, 3)`` (scales).

Outside ``[first key, last key]`` the pose is clamped to the first or last key.

Modes
-----
``"linear"``
    Piecewise screw-linear interpolation: between keys k and k+1 the motor is
    ``exp(u log(M[k+1] ~M[k])) M[k]`` with ``u = (t − t[k]) / (t[k+1] − t[k])``, so the bone
    turns at constant angular speed about one fixed screw axis and slides along it at constant
    speed. Velocity jumps at the keys.

``"smooth"``
    A geodesic cubic Bézier in each segment, evaluated by de Casteljau's construction with
    sclerp in place of the straight line (the dual-quaternion form of Shoemake's spherical
    Bézier curves). Its inner control motors are chosen from Catmull-Rom tangents::

        v[k]  = log(M[k+1] ~M[k]) / Δt[k]                        segment velocity (spatial)
        ω[k]  = (Δt[k] v[k−1] + Δt[k−1] v[k]) / (Δt[k−1] + Δt[k])  (ω[0] = v[0], ω[K−1] = v[K−2])
        A[k]  = exp(+ω[k]   Δt[k] / 3) M[k]
        B[k]  = exp(−ω[k+1] Δt[k] / 3) M[k+1]

    De Casteljau with any interpolant g(x, y, u) that satisfies g(x, y, 0) = x and
    ∂g/∂u(x, y, 0) = log(y ~x) x has the end velocities 3 log(A ~M[k]) M[k] / Δt and
    3 log(M[k+1] ~B) M[k+1] / Δt, so the spatial velocity dM/dt ~M is ω[k] at both sides of
    every key: the curve passes through the keys with continuous velocity (C1), also for
    non-uniform key times (where squad is not C1). The Catmull-Rom tangent is the slope of the
    parabola through three neighbouring keys (in the log space of the velocities). With two
    keys the smooth curve is the linear one.

    The end-velocity identity needs ``log`` to invert ``exp`` on the first and last legs, so a
    tangent is shortened, at its key and for both sides alike (C1 is kept), where a leg
    ``ω Δt / 3`` would turn more than 90°; that only happens next to a much longer or much
    shorter segment with a large turn. A segment that itself turns close to 180° can have a
    middle leg (A to B) beyond 180°, which sclerp then takes the short way: the curve still
    passes through the keys with continuous velocity, but key such turns more finely.

Shortest path and the double cover
----------------------------------
M and −M are the same rigid motion. Before interpolating, the keys of each bone are made
sign-consistent along the chain (:func:`align_signs`): key k is negated when its rotation
quaternion points away from the (already aligned) key k−1 (dot product below
−HALF_TURN_TOLERANCE). Each segment then takes the shorter
of the two screws between its keys, so keys q then −q give no spin, and a 350° turn keyed in
steps of 10° follows the steps instead of turning back by 10°. The results are continuous in
sign as well, so they can be written to quaternion F-curves directly.

A half turn (180° between two keys) has two shortest screws. Keys stored in float32 make the
choice a matter of rounding (an Euler angle of π stored as 3.1415927 is 180.000005°), so a
segment whose quaternion dot product is within ``HALF_TURN_TOLERANCE`` (1e-6, about 0.0001°)
of zero is a half turn, and it turns the way the keys are written: about the axis of
``q[k+1] q[k]*`` of the keyed values, which is also the way Blender's channel-wise
interpolation turns. To make that choice survive later normalisations, key k+1 is moved by
about 1e-12 so that the segment turns 180° − 2e-12 rad that way (far below float32 resolution,
far above float64 rounding).

Scale
-----
Scale is not part of a motor (motors are rigid motions). :func:`interpolate_scales`
interpolates each scale axis separately in log space (log-linear, or the same Catmull-Rom
Bézier for ``"smooth"``), so a scale that doubles every segment grows geometrically. An axis
with a key ≤ 0 (a mirrored or collapsed bone) has no logarithm; that axis of that bone is
interpolated linearly instead.
"""

import numpy as np

from . import motor

__all__ = ["MODES", "HALF_TURN_TOLERANCE", "align_signs", "interpolate_motors", "interpolate_scales"]

MODES = ("linear", "smooth")
# |quaternion dot| of two keys below which their segment is a half turn (see the module docstring).
HALF_TURN_TOLERANCE = 1e-6
# The scalar part given to a half turn's relative motor, so that it keeps its keyed direction.
_HALF_TURN_BIAS = 1e-12


# --------------------------------------------------------------------------------------------
# boundary checks
# --------------------------------------------------------------------------------------------
def _check_mode(mode):
    if mode not in MODES:
        raise ValueError(f"interpolation mode must be one of {MODES}, got {mode!r}")


def _check_keys(values, width, key_times, what):
    """(B, K, width) float values and (B, K) float key times, validated."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 3 or values.shape[-1] != width:
        raise ValueError(f"{what}: expected shape (B, K, {width}), got {values.shape}")
    bones, keys = values.shape[:2]
    if keys < 1:
        raise ValueError(f"{what}: at least one key is needed, got K = 0")
    if not np.isfinite(values).all():
        raise ValueError(f"{what}: contains NaN or Inf")
    key_times = np.asarray(key_times, dtype=np.float64)
    if key_times.ndim == 1:
        key_times = np.broadcast_to(key_times, (bones, key_times.shape[0]))
    if key_times.shape != (bones, keys):
        raise ValueError(f"key times: expected shape ({keys},) or ({bones}, {keys}), got {key_times.shape}")
    if not np.isfinite(key_times).all():
        raise ValueError("key times: contain NaN or Inf")
    if keys > 1 and np.any(np.diff(key_times, axis=-1) <= 0.0):
        raise ValueError("key times: must be strictly increasing for each bone")
    return values, key_times


def _check_times(times):
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise ValueError(f"sample times: expected shape (F,), got {times.shape}")
    if not np.isfinite(times).all():
        raise ValueError("sample times: contain NaN or Inf")
    return times


# --------------------------------------------------------------------------------------------
# shared steps
# --------------------------------------------------------------------------------------------
def align_signs(motors):
    """Negate keys so that consecutive keys lie in the same half of the double cover.

    ``motors`` ``(..., K, 8)``. Key 0 keeps its sign; key k is negated when the 4D dot product
    of its rotation part (s, e23, e31, e12) with key k−1 is below −HALF_TURN_TOLERANCE (keys a
    half turn apart keep their signs as written). The rigid motions are unchanged.
    """
    motors = np.asarray(motors, dtype=np.float64)
    if motors.shape[-2] < 2:
        return motors.copy()
    dots = np.einsum("...ki,...ki->...k", motors[..., 1:, :4], motors[..., :-1, :4])
    step = np.where(dots < -HALF_TURN_TOLERANCE, -1.0, 1.0)
    sign = np.concatenate([np.ones(step.shape[:-1] + (1,)), np.cumprod(step, axis=-1)], axis=-1)
    return motors * sign[..., None]


def _settle_half_turns(keys):
    """Keys (B, K, 8), aligned, with each half-turn segment biased towards its keyed direction.

    Where the relative motor ``M[k+1] ~M[k]`` has |scalar| < HALF_TURN_TOLERANCE, its scalar is
    set to +_HALF_TURN_BIAS (Study-normalised again) and key k+1 is rebuilt from it, so the
    shortest path is the keyed direction whatever rounding later steps do.
    """
    out = keys.copy()
    for k in range(1, keys.shape[1]):
        delta = motor.mul(keys[:, k], motor.reverse(out[:, k - 1]))
        half = np.abs(delta[:, 0]) < HALF_TURN_TOLERANCE
        if half.any():
            delta[half, 0] = _HALF_TURN_BIAS
            out[half, k] = motor.mul(motor.normalize(delta[half]), out[half, k - 1])
        # keys after a moved key are compared with the moved one
    return out


def _segments(key_times, times):
    """Segment index ``(B, F)`` in [0, K−2] and the clamped parameter u ``(B, F)`` in [0, 1]."""
    inner = key_times[:, 1:-1]  # (B, K-2): boundaries between segments
    index = (times[None, :, None] >= inner[:, None, :]).sum(axis=-1)
    t0 = np.take_along_axis(key_times, index, axis=1)
    t1 = np.take_along_axis(key_times, index + 1, axis=1)
    u = np.clip((times[None, :] - t0) / (t1 - t0), 0.0, 1.0)
    return index, u


def _gather(values, index):
    """``values`` (B, K, W) picked at ``index`` (B, F): (B, F, W)."""
    return np.take_along_axis(values, index[..., None], axis=1)


def _catmull_rom_tangents(velocities, dt):
    """Tangents (B, K, W) at the keys from segment velocities (B, K−1, W) and lengths (B, K−1)."""
    first = velocities[:, :1]
    last = velocities[:, -1:]
    if velocities.shape[1] == 1:
        return np.concatenate([first, last], axis=1)
    dt_in = dt[:, :-1, None]   # Δt[k−1] for the inner keys k = 1 .. K−2
    dt_out = dt[:, 1:, None]   # Δt[k]
    inner = (dt_out * velocities[:, :-1] + dt_in * velocities[:, 1:]) / (dt_in + dt_out)
    return np.concatenate([first, inner, last], axis=1)


def _follow_keys(result, start, end, u):
    """Negate results whose rotation part points away from the segment's keys (sign continuity)."""
    guide = (1.0 - u)[..., None] * start[..., :4] + u[..., None] * end[..., :4]
    dots = np.einsum("...i,...i->...", result[..., :4], guide)
    return np.where((dots < 0.0)[..., None], -result, result)


# --------------------------------------------------------------------------------------------
# motors
# --------------------------------------------------------------------------------------------
def interpolate_motors(key_motors, key_times, times, mode="linear"):
    """Motors ``(B, F, 8)`` at ``times`` ``(F,)`` from keys ``(B, K, 8)`` at ``key_times``.

    ``key_times`` is ``(K,)`` or ``(B, K)``, strictly increasing. ``mode`` is ``"linear"``
    (piecewise sclerp: constant screw speed in each segment) or ``"smooth"`` (C1 geodesic
    Bézier through the keys); see the module docstring. Times outside the keys are clamped.
    The keys are Study-normalised; the results are unit motors, continuous in sign.
    """
    _check_mode(mode)
    key_motors, key_times = _check_keys(key_motors, 8, key_times, "key motors")
    times = _check_times(times)
    keys = _settle_half_turns(align_signs(motor.normalize(key_motors)))
    bones, count = keys.shape[:2]
    if count == 1:
        return np.broadcast_to(keys, (bones, times.shape[0], 8)).copy()
    index, u = _segments(key_times, times)
    start = _gather(keys, index)
    end = _gather(keys, index + 1)
    if mode == "linear":
        result = motor.sclerp(start, end, u)
    else:
        first, second = _bezier_controls(keys, key_times)
        result = _de_casteljau(start, _gather(first, index), _gather(second, index), end, u)
    return _follow_keys(result, start, end, u)


def _bezier_controls(keys, key_times):
    """Inner Bézier control motors (B, K−1, 8) ×2 of each segment, from Catmull-Rom tangents."""
    dt = np.diff(key_times, axis=-1)                                 # (B, K-1)
    velocities = motor.log(motor.mul(keys[:, 1:], motor.reverse(keys[:, :-1]))) / dt[..., None]
    tangents = _catmull_rom_tangents(velocities, dt)                 # (B, K, 6)
    tangents = tangents * _leg_limit(tangents, dt)[..., None]
    third = dt[..., None] / 3.0
    first = motor.mul(motor.exp(tangents[:, :-1] * third), keys[:, :-1])
    second = motor.mul(motor.exp(-tangents[:, 1:] * third), keys[:, 1:])
    return _align_to(first, keys[:, :-1]), _align_to(second, keys[:, 1:])


def _leg_limit(tangents, dt):
    """Factors (B, K) in (0, 1] that keep every Bézier leg ``ω Δt / 3`` within 90° of turn.

    A leg's half angle is |ω_rotation| Δt / 3 (the log is a half-angle bivector); each key's
    tangent serves the segments on both sides, so the longer of the two counts.
    """
    half_rate = np.linalg.norm(tangents[..., :3], axis=-1)           # (B, K)
    longest = np.concatenate([dt[:, :1], np.maximum(dt[:, :-1], dt[:, 1:]), dt[:, -1:]], axis=1)
    leg = half_rate * longest / 3.0
    return np.minimum(1.0, (0.25 * np.pi) / np.maximum(leg, 1e-300))


def _align_to(motors, reference):
    """``motors`` negated where their rotation part points away from ``reference`` (same shape)."""
    dots = np.einsum("...i,...i->...", motors[..., :4], reference[..., :4])
    return np.where((dots < 0.0)[..., None], -motors, motors)


def _de_casteljau(m0, m1, m2, m3, u):
    """The geodesic cubic Bézier of control motors (..., 8) at u (...), with sclerp as the lerp."""
    a = motor.sclerp(m0, m1, u)
    b = motor.sclerp(m1, m2, u)
    c = motor.sclerp(m2, m3, u)
    d = motor.sclerp(a, b, u)
    e = motor.sclerp(b, c, u)
    return motor.sclerp(d, e, u)


# --------------------------------------------------------------------------------------------
# scale
# --------------------------------------------------------------------------------------------
def interpolate_scales(key_scales, key_times, times, mode="linear"):
    """Scales ``(B, F, 3)`` at ``times`` ``(F,)`` from keys ``(B, K, 3)`` at ``key_times``.

    Each axis is interpolated in log space: log-linear for ``"linear"``, the Catmull-Rom cubic
    (the Euclidean form of the smooth motor curve) for ``"smooth"``. A bone axis with any key
    ≤ 0 is interpolated without the logarithm. Times outside the keys are clamped.
    """
    _check_mode(mode)
    key_scales, key_times = _check_keys(key_scales, 3, key_times, "key scales")
    times = _check_times(times)
    bones, count = key_scales.shape[:2]
    if count == 1:
        return np.broadcast_to(key_scales, (bones, times.shape[0], 3)).copy()
    positive = np.all(key_scales > 0.0, axis=1, keepdims=True)      # (B, 1, 3)
    values = np.where(positive, np.log(np.where(positive, key_scales, 1.0)), key_scales)
    index, u = _segments(key_times, times)
    start = _gather(values, index)
    end = _gather(values, index + 1)
    if mode == "linear":
        result = start + u[..., None] * (end - start)
    else:
        dt = np.diff(key_times, axis=-1)
        tangents = _catmull_rom_tangents(np.diff(values, axis=1) / dt[..., None], dt)
        third = dt[..., None] / 3.0
        c1 = _gather(values[:, :-1] + tangents[:, :-1] * third, index)
        c2 = _gather(values[:, 1:] - tangents[:, 1:] * third, index)
        w = u[..., None]
        result = ((1 - w) ** 3) * start + 3 * w * (1 - w) ** 2 * c1 + 3 * w * w * (1 - w) * c2 + w ** 3 * end
    return np.where(positive, np.exp(result), result)
