# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.core.interpolation: keyed-pose sclerp and the smooth (C1) variant. numpy only, no bpy."""
import subprocess
import sys

import numpy as np
import pytest

from dqskin.core import motor
from dqskin.core.interpolation import align_signs, interpolate_motors, interpolate_scales

C = np.sqrt(0.5)
Z = np.array([0.0, 0.0, 1.0])


def seed_keys():
    """The seed's Start = T(2, 0, 0) and End = R(z, 180°)·T, as keys (1, 2, 8)."""
    start = motor.translator([2.0, 0.0, 0.0])
    end = motor.mul(motor.rotor(Z, np.pi), start)
    return np.stack([start, end])[None]


def random_keys(rng, bones, keys, max_angle=2.0, max_shift=1.5):
    """Motors (bones, keys, 8): random screws whose consecutive keys differ by < max_angle."""
    out = np.empty((bones, keys, 8))
    current = np.broadcast_to(motor.identity(), (bones, 8))
    for k in range(keys):
        axis = rng.normal(size=(bones, 3))
        step = motor.mul(
            motor.translator(rng.uniform(-max_shift, max_shift, size=(bones, 3))),
            motor.rotor(axis, rng.uniform(0.2, max_angle, size=bones)),
        )
        current = motor.mul(step, current)
        out[:, k] = current
    return out


def same_motion(a, b):
    """Largest matrix difference between motors a and b (sign-blind)."""
    return np.abs(motor.to_matrix(a) - motor.to_matrix(b)).max()


def screw_steps(motors):
    """Rotation angle and displacement along the screw axis between consecutive motors (..., F, 8)."""
    rel = motor.mul(motors[..., 1:, :], motor.reverse(motors[..., :-1, :]))
    bv = motor.log(rel)
    half = np.linalg.norm(bv[..., :3], axis=-1)
    axis = bv[..., :3] / half[..., None]
    along = -2.0 * np.einsum("...i,...i->...", bv[..., 3:], axis)  # log T(d) = −½ d
    return 2.0 * half, along


# --------------------------------------------------------------------------------------------
# the seed
# --------------------------------------------------------------------------------------------
def test_seed_motor_at_half_and_origin_on_the_arc():
    out = interpolate_motors(seed_keys(), [1.0, 11.0], [1.0, 6.0, 11.0])
    # 0.7071 (1 − e01 − e12 − e02) in (1, e23, e31, e12, e01, e02, e03, e0123)
    np.testing.assert_allclose(out[0, 1], [C, 0, 0, -C, -C, -C, 0, 0], atol=1e-11)
    heads = motor.apply_points(out[0], np.zeros((3, 3)))
    np.testing.assert_allclose(heads, [[2, 0, 0], [0, 2, 0], [-2, 0, 0]], atol=1e-11)


def test_seed_origin_stays_on_circle_of_radius_2():
    times = np.linspace(1.0, 11.0, 41)
    out = interpolate_motors(seed_keys(), [1.0, 11.0], times)
    heads = motor.apply_points(out[0], np.zeros((41, 3)))
    np.testing.assert_allclose(np.linalg.norm(heads, axis=-1), 2.0, atol=1e-12)
    # and it turns at constant speed: the angle of the head grows linearly from 0 to 180°
    angles = np.unwrap(np.arctan2(heads[:, 1], heads[:, 0]))
    np.testing.assert_allclose(angles, np.linspace(0.0, np.pi, 41), atol=1e-12)


# --------------------------------------------------------------------------------------------
# linear: keys, constant speed, clamping
# --------------------------------------------------------------------------------------------
def test_linear_passes_through_every_key():
    rng = np.random.default_rng(1)
    keys = random_keys(rng, 4, 6)
    times = np.array([0.0, 1.0, 2.5, 3.0, 7.0, 8.0])
    out = interpolate_motors(keys, times, times)
    assert same_motion(out, keys) < 1e-12


def test_linear_constant_angular_and_axial_speed_in_each_segment():
    rng = np.random.default_rng(2)
    keys = random_keys(rng, 3, 4)
    key_times = np.array([0.0, 2.0, 2.5, 6.0])
    for k in range(3):
        times = np.linspace(key_times[k], key_times[k + 1], 33)
        out = interpolate_motors(keys, key_times, times)
        angle, along = screw_steps(out)
        total_angle, total_along = screw_steps(np.stack([keys[:, k], keys[:, k + 1]], axis=1))
        np.testing.assert_allclose(angle, np.broadcast_to(total_angle / 32, angle.shape), atol=1e-11)
        np.testing.assert_allclose(along, np.broadcast_to(total_along / 32, along.shape), atol=1e-11)
        assert np.all(np.abs(total_along) > 1e-3), "the random screws should slide along their axes"


def test_clamps_outside_the_keys():
    keys = seed_keys()
    out = interpolate_motors(keys, [1.0, 11.0], [-5.0, 1.0, 11.0, 30.0])
    assert same_motion(out[0, 0], keys[0, 0]) < 1e-15 and same_motion(out[0, 1], keys[0, 0]) < 1e-15
    assert same_motion(out[0, 2], keys[0, 1]) < 1e-11 and same_motion(out[0, 3], keys[0, 1]) < 1e-11


def test_one_key_is_constant():
    out = interpolate_motors(seed_keys()[:, :1], [3.0], [0.0, 3.0, 9.0], mode="smooth")
    assert out.shape == (1, 3, 8) and same_motion(out[0], seed_keys()[0, :1]) < 1e-15


def test_per_bone_key_times():
    keys = np.concatenate([seed_keys(), seed_keys()])
    out = interpolate_motors(keys, [[1.0, 11.0], [0.0, 2.0]], [1.0, 6.0])
    heads = motor.apply_points(out, np.zeros((2, 3)))
    np.testing.assert_allclose(heads[0], [[2, 0, 0], [0, 2, 0]], atol=1e-11)
    np.testing.assert_allclose(heads[1, 0], [0, 2, 0], atol=1e-11)   # halfway at t = 1
    np.testing.assert_allclose(heads[1, 1], [-2, 0, 0], atol=1e-11)  # clamped


# --------------------------------------------------------------------------------------------
# double cover
# --------------------------------------------------------------------------------------------
def test_keys_q_then_minus_q_give_no_spin():
    q = motor.mul(motor.translator([0.3, -1.0, 2.0]), motor.rotor([1.0, 2.0, 0.5], 2.5))
    keys = np.stack([q, -q, q, -q])[None]
    for mode in ("linear", "smooth"):
        out = interpolate_motors(keys, [0.0, 1.0, 2.0, 3.0], np.linspace(0.0, 3.0, 31), mode=mode)
        assert same_motion(out[0], np.broadcast_to(q, (31, 8))) < 1e-12, mode
        # the output is continuous in sign (ready for quaternion F-curves)
        assert np.all(np.einsum("fi,fi->f", out[0, 1:, :4], out[0, :-1, :4]) > 0.99)


@pytest.mark.parametrize("mode", ["linear", "smooth"])
def test_350_degree_turn_keyed_in_10_degree_steps_follows_the_steps(mode):
    steps = np.arange(36)
    keys = motor.rotor(Z, np.radians(10.0 * steps))[None]           # 0°, 10°, ..., 350°
    times = np.linspace(0.0, 35.0, 351)
    out = interpolate_motors(keys, steps.astype(float), times, mode=mode)
    x_axis = motor.apply_directions(out[0], np.tile([1.0, 0.0, 0.0], (351, 1)))
    angle = np.degrees(np.unwrap(np.arctan2(x_axis[:, 1], x_axis[:, 0])))
    np.testing.assert_allclose(angle, 10.0 * times, atol=1e-9)
    # the direct two-key interpolation 0° -> 350° goes the short way (-10°): it is the chain that counts
    short = interpolate_motors(keys[:, [0, 35]], [0.0, 1.0], [0.5])
    x_half = motor.apply_directions(short[0], np.array([[1.0, 0.0, 0.0]]))
    assert np.degrees(np.arctan2(x_half[0, 1], x_half[0, 0])) == pytest.approx(-5.0)


@pytest.mark.parametrize("mode", ["linear", "smooth"])
@pytest.mark.parametrize("z_sign", [1.0, -1.0])
def test_a_half_turn_turns_the_way_it_is_keyed(mode, z_sign):
    # float32 keys: an Euler z of pi is stored as 3.1415927, whose quaternion has w = -4.37e-8.
    # The shortest path would flip on that rounding; the keyed direction (about +-z) is kept.
    w = np.float32(np.cos(np.float32(np.pi) / 2))
    assert -1e-7 < w < 0.0
    start = motor.translator([0.5, 0.0, 0.0])
    end = motor.from_quat_translation([w, 0.0, 0.0, z_sign], [0.5, 0.0, 0.0])
    for first in (start, motor.mul(motor.rotor([1, 2, 3], 0.7), start)):   # also from a turned key
        keys = np.stack([first, motor.mul(end, motor.mul(motor.reverse(start), first))])[None]
        out = interpolate_motors(keys, [0.0, 1.0], [0.25, 0.5], mode=mode)
        rel = motor.mul(out[0], motor.reverse(first))
        x_axis = motor.apply_directions(rel, np.tile([1.0, 0.0, 0.0], (2, 1)))
        np.testing.assert_allclose(x_axis[1], [0.0, z_sign, 0.0], atol=1e-6)         # 90° the keyed way
        np.testing.assert_allclose(x_axis[0], [C, z_sign * C, 0.0], atol=1e-6)       # 45°
    # an honest 179° turn the other way is not a half turn: it keeps the shortest path
    near = motor.rotor([0.0, 0.0, -z_sign], np.radians(179.0))
    out = interpolate_motors(np.stack([motor.identity(), near])[None], [0.0, 1.0], [0.5], mode=mode)
    x_half = motor.apply_directions(out[0], np.array([[1.0, 0.0, 0.0]]))[0]
    assert np.sign(x_half[1]) == -z_sign


def test_align_signs_keeps_the_motions():
    rng = np.random.default_rng(3)
    keys = random_keys(rng, 2, 5) * rng.choice([-1.0, 1.0], size=(2, 5, 1))
    aligned = align_signs(keys)
    assert same_motion(aligned, keys) < 1e-15
    assert np.all(np.einsum("bki,bki->bk", aligned[:, 1:, :4], aligned[:, :-1, :4]) >= 0.0)


# --------------------------------------------------------------------------------------------
# smooth: through the keys, C1
# --------------------------------------------------------------------------------------------
def one_sided_derivatives(keys, key_times, t, h, mode):
    """Second-order one-sided derivatives dM/dt (B, 8) just left and right of t."""
    left = interpolate_motors(keys, key_times, [t, t - h, t - 2 * h], mode=mode)
    right = interpolate_motors(keys, key_times, [t, t + h, t + 2 * h], mode=mode)
    d_left = (3 * left[:, 0] - 4 * left[:, 1] + left[:, 2]) / (2 * h)
    d_right = (-3 * right[:, 0] + 4 * right[:, 1] - right[:, 2]) / (2 * h)
    return d_left, d_right


def test_smooth_passes_through_every_key():
    rng = np.random.default_rng(4)
    keys = random_keys(rng, 3, 5)
    key_times = np.array([0.0, 1.0, 3.0, 3.5, 6.0])
    out = interpolate_motors(keys, key_times, key_times, mode="smooth")
    assert same_motion(out, keys) < 1e-12


def test_smooth_has_continuous_velocity_at_keys_and_linear_does_not():
    rng = np.random.default_rng(5)
    keys = random_keys(rng, 3, 5, max_angle=1.5)
    key_times = np.array([0.0, 1.0, 3.0, 3.5, 6.0])   # non-uniform on purpose
    h = 1e-4
    for t in key_times[1:-1]:
        left, right = one_sided_derivatives(keys, key_times, t, h, "smooth")
        scale = np.abs(right).max()
        assert np.abs(left - right).max() < 1e-6 * max(scale, 1.0), t
        lin_left, lin_right = one_sided_derivatives(keys, key_times, t, h, "linear")
        assert np.abs(lin_left - lin_right).max() > 1e-2, t  # the check can see a jump


def test_smooth_with_very_uneven_key_spacing_stays_c1_and_through_keys():
    # a short segment with a big turn next to a long one: the tangent is shortened (both sides alike)
    keys = np.stack([
        motor.identity(),
        motor.rotor([0.0, 0.0, 1.0], np.radians(150.0)),
        motor.mul(motor.translator([1.0, 0.0, 0.0]), motor.rotor([0.0, 0.0, 1.0], np.radians(200.0))),
        motor.mul(motor.translator([2.0, 1.0, 0.0]), motor.rotor([1.0, 0.0, 1.0], np.radians(120.0))),
    ])[None]
    key_times = np.array([0.0, 0.2, 10.0, 10.5])
    out = interpolate_motors(keys, key_times, np.linspace(0.0, 10.5, 211), mode="smooth")
    assert np.isfinite(out).all()
    assert same_motion(interpolate_motors(keys, key_times, key_times, mode="smooth"), keys) < 1e-11
    for t in key_times[1:-1]:
        left, right = one_sided_derivatives(keys, key_times, t, 1e-5, "smooth")
        assert np.abs(left - right).max() < 1e-5 * max(np.abs(right).max(), 1.0), t


def test_smooth_with_two_keys_is_the_linear_screw():
    times = np.linspace(1.0, 11.0, 21)
    smooth = interpolate_motors(seed_keys(), [1.0, 11.0], times, mode="smooth")
    linear = interpolate_motors(seed_keys(), [1.0, 11.0], times)
    assert same_motion(smooth, linear) < 1e-12


def test_smooth_on_a_single_screw_keeps_constant_speed():
    # keys along one screw at uniform times: the Catmull-Rom tangents equal the segment velocity
    screw = np.array([0.0, 0.0, 0.4, -0.3, 0.1, -0.5])
    keys = motor.exp(np.arange(5)[:, None] * screw)[None]
    times = np.linspace(0.0, 4.0, 41)
    out = interpolate_motors(keys, np.arange(5.0), times, mode="smooth")
    assert same_motion(out[0], motor.exp(times[:, None] * screw)) < 1e-12


# --------------------------------------------------------------------------------------------
# scale
# --------------------------------------------------------------------------------------------
def test_scale_is_log_linear():
    keys = np.array([[[1.0, 2.0, 0.5], [4.0, 2.0, 2.0]]])
    out = interpolate_scales(keys, [0.0, 2.0], [0.0, 1.0, 2.0])
    np.testing.assert_allclose(out[0, 1], [2.0, 2.0, 1.0], atol=1e-14)
    np.testing.assert_allclose(out[0, [0, 2]], keys[0], atol=1e-14)


def test_scale_with_a_nonpositive_key_falls_back_to_linear():
    keys = np.array([[[1.0, 0.0, -1.0], [3.0, 2.0, 1.0]]])
    out = interpolate_scales(keys, [0.0, 2.0], [1.0])
    np.testing.assert_allclose(out[0, 0], [np.sqrt(3.0), 1.0, 0.0], atol=1e-14)


def test_smooth_scale_is_c1_and_passes_through_keys():
    keys = np.array([[[1.0, 1.0, 1.0], [2.0, 0.5, 1.0], [1.5, 3.0, 2.0], [1.0, 1.0, 1.0]]])
    key_times = np.array([0.0, 1.0, 4.0, 5.0])
    np.testing.assert_allclose(interpolate_scales(keys, key_times, key_times, "smooth"), keys, atol=1e-13)
    h = 1e-5
    for t in key_times[1:-1]:
        v = interpolate_scales(keys, key_times, [t - h, t, t + h], "smooth")[0]
        assert np.abs((v[2] - v[1]) - (v[1] - v[0])).max() / h < 1e-3


# --------------------------------------------------------------------------------------------
# boundary
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "keys, key_times, times, mode",
    [
        (np.zeros((2, 8)), [0.0, 1.0], [0.5], "linear"),                  # not (B, K, 8)
        (seed_keys(), [1.0, 1.0], [0.5], "linear"),                        # not increasing
        (seed_keys(), [1.0, 2.0, 3.0], [0.5], "linear"),                   # wrong count
        (seed_keys(), [1.0, 2.0], [np.nan], "linear"),                     # NaN time
        (seed_keys(), [1.0, 2.0], [0.5], "cubic"),                         # unknown mode
        (np.full((1, 2, 8), np.inf), [1.0, 2.0], [0.5], "linear"),         # Inf motor
    ],
)
def test_bad_input_raises_value_error(keys, key_times, times, mode):
    with pytest.raises(ValueError):
        interpolate_motors(keys, key_times, times, mode=mode)


def test_core_imports_without_blender():
    code = (
        "import sys; sys.modules['bpy'] = None; sys.modules['mathutils'] = None\n"
        "import dqskin.core.interpolation, dqskin.pose\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
