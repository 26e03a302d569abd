# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.core.motor: the seed's worked example, the algebra's definitions, and numerics.

Pure numpy (bpy only for the mathutils cross-check), so this file runs in well under a second.
"""
import numpy as np
import pytest

from dqskin.core import motor as M

import pga_reference as ref

H = np.sqrt(0.5)
# Motor literals in the order (1, e23, e31, e12, e01, e02, e03, e0123).
ONE_MINUS_E01 = np.array([1, 0, 0, 0, -1, 0, 0, 0], float)
MINUS_E12_MINUS_E02 = np.array([0, 0, 0, -1, 0, -1, 0, 0], float)
MINUS_E12 = np.array([0, 0, 0, -1, 0, 0, 0, 0], float)
SEED_HALF = H * np.array([1, 0, 0, -1, -1, -1, 0, 0], float)


def random_unit_motors(rng, n, scale=3.0):
    q = rng.normal(size=(n, 4))
    t = rng.uniform(-scale, scale, size=(n, 3))
    return M.from_quat_translation(q, t)


def same_motion(a, b, atol=1e-10):
    """Motors a and b are the same rigid motion (equal up to the sign of the double cover)."""
    a, b = M.normalize(a), M.normalize(b)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return np.allclose(a, sign * b, atol=atol)


# --------------------------------------------------------------------------------------------
# the seed, step by step
# --------------------------------------------------------------------------------------------
class TestSeedExample:
    def test_step1_start_and_end(self):
        start = M.translator([2.0, 0.0, 0.0])
        assert np.allclose(start, ONE_MINUS_E01, atol=0)
        rot = M.rotor([0, 0, 1], np.pi)
        assert np.allclose(rot, MINUS_E12, atol=1e-15)
        end = M.mul(rot, start)  # translation T, then the rotation R
        assert np.allclose(end, MINUS_E12_MINUS_E02, atol=1e-15)
        # With the exact literal −e12 (scalar part exactly 0) the product is exact too.
        assert np.array_equal(M.mul(MINUS_E12, ONE_MINUS_E01), MINUS_E12_MINUS_E02)

    def test_step2_end_over_start(self):
        delta = M.mul(MINUS_E12_MINUS_E02, M.reverse(ONE_MINUS_E01))
        assert np.array_equal(delta, MINUS_E12)

    def test_step3_axis_angle_translation(self):
        bv = M.log(MINUS_E12)
        assert np.allclose(bv, [0, 0, -np.pi / 2, 0, 0, 0], atol=1e-15)
        q, t = M.to_quat_translation(MINUS_E12)
        angle = 2 * np.arctan2(np.linalg.norm(q[1:]), q[0])
        assert np.isclose(np.degrees(angle), 180.0)
        assert np.allclose(q[1:] / np.linalg.norm(q[1:]), [0, 0, 1])
        assert np.allclose(t, 0.0)

    def test_steps4_to_6_half_way_motor(self):
        # Steps 4-5: half the angle, no translation: 0.7071 − 0.7071 e12.
        half_rot = M.exp(0.5 * M.log(MINUS_E12))
        assert np.allclose(half_rot, [H, 0, 0, -H, 0, 0, 0, 0], atol=1e-15)
        # Step 6: times Start.
        assert np.allclose(M.mul(half_rot, ONE_MINUS_E01), SEED_HALF, atol=1e-15)
        assert np.allclose(M.sclerp(ONE_MINUS_E01, MINUS_E12_MINUS_E02, 0.5), SEED_HALF, atol=1e-15)

    def test_half_way_motor_sends_origin_to_0_2_0(self):
        assert np.allclose(M.apply_points(SEED_HALF, np.zeros((1, 3))), [[0, 2, 0]], atol=1e-15)
        # The literal sandwich M e123 ~M of the seed's equation (10): e123 + 2 e013.
        x = ref.gp(ref.gp(ref.motor(SEED_HALF), ref.point([0, 0, 0])), ref.reverse(ref.motor(SEED_HALF)))
        assert np.allclose(ref.to_named(x, ref.POINT_BASIS), [1, 0, 2, 0], atol=1e-15)

    def test_ends_of_the_slerp(self):
        assert np.allclose(M.sclerp(ONE_MINUS_E01, MINUS_E12_MINUS_E02, 0.0), ONE_MINUS_E01, atol=1e-15)
        assert same_motion(M.sclerp(ONE_MINUS_E01, MINUS_E12_MINUS_E02, 1.0), MINUS_E12_MINUS_E02)


# --------------------------------------------------------------------------------------------
# conventions against the algebra's definitions
# --------------------------------------------------------------------------------------------
class TestAgainstDefinitions:
    def test_mul_is_the_geometric_product(self):
        rng = np.random.default_rng(1)
        for _ in range(50):
            a, b = rng.normal(size=8), rng.normal(size=8)  # general even multivectors
            expected = ref.to_named(ref.gp(ref.motor(a), ref.motor(b)), ref.MOTOR_BASIS)
            assert np.allclose(M.mul(a, b), expected, atol=1e-12)

    def test_reverse_is_the_reverse(self):
        a = np.arange(1.0, 9.0)
        assert np.array_equal(M.reverse(a), ref.to_named(ref.reverse(ref.motor(a)), ref.MOTOR_BASIS))

    def test_apply_points_is_the_sandwich(self):
        rng = np.random.default_rng(2)
        m = random_unit_motors(rng, 40)
        p = rng.normal(size=(40, 3))
        expected = np.array([ref.sandwich_point(mi, pi) for mi, pi in zip(m, p)])
        assert np.allclose(M.apply_points(m, p), expected, atol=1e-12)

    def test_rotor_is_right_handed_and_translator_moves_by_v(self):
        assert np.allclose(M.apply_points(M.rotor([0, 0, 1], np.pi / 2), [[1, 0, 0]]), [[0, 1, 0]])
        assert np.allclose(M.apply_points(M.rotor([1, 0, 0], np.pi / 2), [[0, 1, 0]]), [[0, 0, 1]])
        assert np.allclose(M.apply_points(M.translator([1, -2, 3]), [[0, 0, 0]]), [[1, -2, 3]])

    def test_product_applies_right_factor_first(self):
        t, r = M.translator([1, 0, 0]), M.rotor([0, 0, 1], np.pi / 2)
        # rotate first, then translate: the origin stays at the origin, then moves to (1, 0, 0)
        assert np.allclose(M.apply_points(M.mul(t, r), [[0, 0, 0]]), [[1, 0, 0]])
        # translate first, then rotate: (1, 0, 0) rotates to (0, 1, 0)
        assert np.allclose(M.apply_points(M.mul(r, t), [[0, 0, 0]]), [[0, 1, 0]])


# --------------------------------------------------------------------------------------------
# properties on thousands of random motors
# --------------------------------------------------------------------------------------------
class TestProperties:
    N = 5000

    def test_exp_log_round_trip(self):
        m = random_unit_motors(np.random.default_rng(3), self.N)
        assert same_motion(M.exp(M.log(m)), m, atol=1e-11)

    def test_log_exp_round_trip(self):
        rng = np.random.default_rng(4)
        bv = np.concatenate([rng.uniform(-1, 1, (self.N, 3)), rng.uniform(-3, 3, (self.N, 3))], axis=1)
        # keep the rotation angle 2|a| below π so that the logarithm is unique
        norm = np.linalg.norm(bv[:, :3], axis=1, keepdims=True)
        bv[:, :3] *= np.minimum(1.0, 1.5 / norm)
        assert np.allclose(M.log(M.exp(bv)), bv, atol=1e-11)

    def test_matrix_round_trip(self):
        m = random_unit_motors(np.random.default_rng(5), self.N)
        x = M.to_matrix(m)
        assert np.allclose(M.to_matrix(M.from_matrix(x)), x, atol=1e-12)
        assert same_motion(M.from_matrix(x), m)

    def test_mul_matches_matrix_products(self):
        rng = np.random.default_rng(6)
        a, b = random_unit_motors(rng, self.N), random_unit_motors(rng, self.N)
        assert np.allclose(M.to_matrix(M.mul(a, b)), M.to_matrix(a) @ M.to_matrix(b), atol=1e-11)

    def test_apply_points_matches_matrices(self):
        rng = np.random.default_rng(7)
        m = random_unit_motors(rng, self.N)
        p = rng.normal(size=(self.N, 3))
        x = M.to_matrix(m)
        expected = np.einsum("nij,nj->ni", x[:, :3, :3], p) + x[:, :3, 3]
        assert np.allclose(M.apply_points(m, p), expected, atol=1e-12)
        assert np.allclose(M.apply_directions(m, p), np.einsum("nij,nj->ni", x[:, :3, :3], p), atol=1e-12)
        # one motor over many points, and motors (B, 1, 8) over points (N, 3)
        assert np.allclose(M.apply_points(m[0], p), p @ x[0, :3, :3].T + x[0, :3, 3], atol=1e-12)
        assert M.apply_points(m[:4, None, :], p).shape == (4, self.N, 3)
        assert np.allclose(M.apply_points(m[:4, None, :], p)[2], M.apply_points(m[2], p), atol=1e-12)

    def test_sclerp_has_constant_speed(self):
        rng = np.random.default_rng(8)
        a, b = random_unit_motors(rng, 200), random_unit_motors(rng, 200)
        ts = np.linspace(0.0, 1.0, 11)
        path = M.sclerp(a[None], b[None], ts[:, None])  # (11, 200, 8)
        steps = M.log(M.mul(path[1:], M.reverse(path[:-1])))  # (10, 200, 6)
        angle = 2 * np.linalg.norm(steps[..., :3], axis=-1)
        axis = steps[..., :3] / np.linalg.norm(steps[..., :3], axis=-1, keepdims=True)
        along = -2 * np.sum(steps[..., 3:] * axis, axis=-1)  # distance along the screw axis
        assert np.allclose(angle, angle[:1], atol=1e-9)
        assert np.allclose(along, along[:1], atol=1e-9)
        # every step is the same motion, a tenth of the whole
        assert np.allclose(steps, steps[:1], atol=1e-9)

    def test_sclerp_ignores_the_sign_of_end(self):
        rng = np.random.default_rng(9)
        a, b = random_unit_motors(rng, 500), random_unit_motors(rng, 500)
        t = rng.uniform(0, 1, 500)
        assert same_motion(M.sclerp(a, b, t), M.sclerp(a, -b, t))
        assert same_motion(M.sclerp(a, b, t), M.sclerp(-a, b, t))

    def test_sclerp_of_a_huge_or_tiny_motor_is_its_motion(self):
        """A probe's motor times 1e200 overflowed (a warning, then "a zero rotation part"), times 1e-200 read
        as zero: a motor acts as its normalisation, whatever its scale."""
        a, b = M.rotor([0, 0, 1], 0.3), M.mul(M.translator([1, 2, 3]), M.rotor([1, 0, 0], 1.1))
        expected = M.sclerp(a, b, 0.4)
        for scale in (1e200, 1e-200):
            big_a, other_b = a * scale, b / scale if scale > 1 else b
            with np.errstate(all="raise"):  # (no overflow or underflow inside)
                assert same_motion(M.sclerp(big_a, other_b, 0.4), expected)
        with pytest.raises(ValueError, match="zero rotation"):
            M.sclerp(np.zeros(8), b, 0.5)

    def test_sclerp_of_counts_that_do_not_broadcast_says_so(self):
        rng = np.random.default_rng(3)
        with pytest.raises(ValueError, match=r"sclerp: the inputs' leading axes do not broadcast"):
            M.sclerp(random_unit_motors(rng, 3), random_unit_motors(rng, 3), [0.1, 0.2])

    def test_sclerp_takes_the_short_way(self):
        a = M.identity()
        b = M.rotor([0, 0, 1], np.radians(350.0))  # the same as −10°
        mid = M.sclerp(a, b, 0.5)
        q, _ = M.to_quat_translation(mid)
        assert np.isclose(np.degrees(2 * np.arccos(q[0])), 5.0)


# --------------------------------------------------------------------------------------------
# numerics users will hit
# --------------------------------------------------------------------------------------------
class TestNumerics:
    @pytest.mark.parametrize("angle", [1e-12, 1e-9, 1e-6, 1e-3, 0.0099, 0.0101, 0.5, 2.0, 3.0, np.pi - 1e-9])
    def test_small_to_large_angles_round_trip(self, angle):
        axis = np.array([0.3, -0.5, 0.81])
        axis /= np.linalg.norm(axis)
        m = M.mul(M.translator([0.7, -1.2, 2.5]), M.rotor(axis, angle))
        bv = M.log(m)
        assert np.isclose(2 * np.linalg.norm(bv[:3]), angle, rtol=1e-12, atol=1e-15)
        assert np.allclose(M.exp(bv), m, atol=1e-12)
        assert np.allclose(M.log(M.exp(bv)), bv, atol=1e-12)

    def test_pure_translation_log_is_pure_e0i(self):
        bv = M.log(M.translator([1.0, 2.0, -3.0]))
        assert np.array_equal(bv[:3], [0, 0, 0])
        assert np.allclose(bv[3:], [-0.5, -1.0, 1.5], atol=1e-15)
        assert np.allclose(M.exp(bv), M.translator([1.0, 2.0, -3.0]), atol=1e-15)

    def test_180_degrees_keeps_its_axis(self):
        for n in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, 0, 0.8]):
            n = np.asarray(n, float)
            r = np.concatenate([[0.0], -n, [0, 0, 0, 0]])  # scalar part exactly 0
            screw = M.mul(M.translator(2 * n), r)  # a screw along n
            bv = M.log(screw)
            assert np.allclose(bv[:3], -np.pi / 2 * n, atol=1e-15)
            assert same_motion(M.exp(bv), screw)
            assert np.allclose(M.apply_points(M.exp(bv), [[0, 0, 0]]), [2 * n], atol=1e-12)

    def test_log_of_minus_m_is_the_same_motion(self):
        m = random_unit_motors(np.random.default_rng(10), 1000)
        assert np.allclose(M.to_matrix(M.exp(M.log(-m))), M.to_matrix(m), atol=1e-11)
        assert np.allclose(M.log(-m), M.log(m), atol=1e-11)

    def test_non_unit_input_is_normalised(self):
        rng = np.random.default_rng(11)
        m = random_unit_motors(rng, 100)
        assert np.allclose(M.log(3.0 * m), M.log(m), atol=1e-12)
        # violate the Study condition s p − a·b = 0 too
        bent = m + np.concatenate([np.zeros((100, 4)), rng.normal(scale=0.1, size=(100, 4))], axis=1)
        n = M.normalize(bent)
        s, a, b, p = n[:, 0], n[:, 1:4], n[:, 4:7], n[:, 7]
        assert np.allclose(s**2 + np.sum(a * a, 1), 1.0, atol=1e-14)
        assert np.allclose(s * p - np.sum(a * b, 1), 0.0, atol=1e-14)
        assert np.allclose(M.normalize(n), n, atol=1e-14)
        x = M.to_matrix(bent)
        assert np.allclose(x[:, :3, :3] @ x[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-12)

    @pytest.mark.parametrize(
        "call",
        [
            lambda bad: M.mul(bad, M.identity()),
            lambda bad: M.mul(M.identity(), bad),
            lambda bad: M.reverse(bad),
            lambda bad: M.normalize(bad),
            lambda bad: M.log(bad),
            lambda bad: M.sclerp(bad, M.identity(), 0.5),
            lambda bad: M.sclerp(M.identity(), bad, 0.5),
            lambda bad: M.apply_points(bad, np.zeros((2, 3))),
            lambda bad: M.apply_directions(bad, np.zeros((2, 3))),
            lambda bad: M.to_matrix(bad),
            lambda bad: M.to_quat_translation(bad),
        ],
    )
    def test_nan_inf_and_shapes_raise(self, call):
        for value in (np.nan, np.inf, -np.inf):
            bad = M.identity((3,))
            bad[1, 4] = value
            with pytest.raises(ValueError, match="NaN or Inf"):
                call(bad)
        with pytest.raises(ValueError, match=r"\(\.\.\., 8\)"):
            call(np.zeros((3, 7)))

    def test_other_bad_inputs_raise(self):
        with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
            M.exp(np.zeros(8))
        with pytest.raises(ValueError, match="NaN or Inf"):
            M.exp([np.nan, 0, 0, 0, 0, 0])
        with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
            M.translator([1, 2])
        with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
            M.apply_points(M.identity(), np.zeros((4, 2)))
        with pytest.raises(ValueError, match="zero rotation"):
            M.log(np.zeros(8))
        with pytest.raises(ValueError, match="zero length"):
            M.rotor([0, 0, 0], 1.0)
        with pytest.raises(ValueError, match="NaN or Inf"):
            M.sclerp(M.identity(), M.identity(), np.nan)
        with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
            M.from_matrix(np.eye(3))
        with pytest.raises(ValueError, match="rigid"):
            M.from_matrix(np.diag([2.0, 1.0, 1.0, 1.0]))
        with pytest.raises(ValueError, match="rigid"):
            M.from_matrix(np.diag([-1.0, 1.0, 1.0, 1.0]))  # a reflection
        with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
            M.from_quat_translation([1, 0, 0], [0, 0, 0])


# --------------------------------------------------------------------------------------------
# against Blender's mathutils (the real bpy wheel)
# --------------------------------------------------------------------------------------------
def test_agrees_with_mathutils():
    import bpy  # noqa: F401  (a pinned requirement: mathutils comes with it)
    import mathutils

    rng = np.random.default_rng(12)
    for m in random_unit_motors(rng, 300):
        x = M.to_matrix(m)
        mat = mathutils.Matrix(x.tolist())
        q_ours, t_ours = M.to_quat_translation(M.from_matrix(x))
        q_blender = np.array(mat.to_quaternion())
        sign = 1.0 if np.dot(q_ours, q_blender) >= 0 else -1.0
        assert np.allclose(q_ours, sign * q_blender, atol=1e-6)
        assert np.allclose(t_ours, np.array(mat.to_translation()), atol=1e-6)
        # and back: mathutils' own quaternion and translation give our motor's matrix
        back = M.to_matrix(M.from_quat_translation(q_blender, np.array(mat.to_translation())))
        assert np.allclose(back, x, atol=1e-6)
