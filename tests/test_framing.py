# SPDX-License-Identifier: GPL-3.0-or-later
"""dqskin.core.framing: the batch camera's math on arrays (numpy only, milliseconds)."""
import numpy as np
import pytest

from dqskin.core import framing


def test_sample_frames_are_evenly_spaced_and_keep_the_ends():
    assert framing.sample_frames([3, 1, 2, 2]) == [1, 2, 3]
    picked = framing.sample_frames(range(1, 501))
    assert len(picked) == framing.CAMERA_SAMPLES and picked[0] == 1 and picked[-1] == 500
    assert np.ptp(np.diff(picked)) <= 1
    assert framing.sample_frames(range(1, 501), count=2) == [1, 500]


def _bend_in_xy(steps=8):
    """An arm along +X whose outer half swings about Z: all motion lies in the XY plane."""
    x = np.linspace(0.0, 2.0, 21)
    rest = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    frames = []
    for angle in np.linspace(0.0, np.pi / 2, steps):
        posed = rest.copy()
        outer = rest[:, 0] > 1.0
        d = rest[outer, 0] - 1.0
        posed[outer] = np.stack([1.0 + d * np.cos(angle), d * np.sin(angle), 0.0 * d], axis=1)
        frames.append(posed)
    return np.stack(frames)


def test_view_direction_looks_across_the_plane_of_motion():
    direction = framing.view_direction(_bend_in_xy())
    assert np.linalg.norm(direction) == pytest.approx(1.0)
    assert direction[2] > 0.9                       # from above, tilted towards the default side
    assert direction @ np.asarray(framing.DEFAULT_VIEW) > 0.0


def test_twist_about_the_long_axis_and_no_motion_keep_the_default():
    default = np.asarray(framing.DEFAULT_VIEW) / np.linalg.norm(framing.DEFAULT_VIEW)
    still = np.repeat(_bend_in_xy()[:1], 4, axis=0)
    np.testing.assert_allclose(framing.view_direction(still), default)
    # A tube along X twisting about X: its motion's plane normal is the long axis.
    t = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([np.zeros_like(t), np.cos(t), np.sin(t)], axis=1)
    tube = np.concatenate([ring + [x, 0.0, 0.0] for x in np.linspace(0.0, 4.0, 9)])
    twisted = []
    for angle in np.linspace(0.0, np.pi, 6):
        turn = np.clip(tube[:, 0] / 4.0, 0.0, 1.0) * angle
        c, s = np.cos(turn), np.sin(turn)
        twisted.append(np.stack([tube[:, 0], c * tube[:, 1] - s * tube[:, 2], s * tube[:, 1] + c * tube[:, 2]], 1))
    np.testing.assert_allclose(framing.view_direction(np.stack(twisted)), default)
    with pytest.raises(ValueError, match=r"\(F, M, 3\)"):
        framing.view_direction(tube)


def test_ortho_view_sees_every_point_from_in_front():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(200, 3)) * [3.0, 1.0, 0.5] + [10.0, -2.0, 1.0]
    back = np.array([0.45, -1.0, 0.35])
    view = framing.ortho_view(points, back, aspect=4 / 3, margin=1.1)
    right, up, towards = view.rotation.T
    np.testing.assert_allclose(view.rotation.T @ view.rotation, np.eye(3), atol=1e-12)   # orthonormal
    assert np.linalg.det(view.rotation) == pytest.approx(1.0)                           # right-handed
    np.testing.assert_allclose(towards, back / np.linalg.norm(back))
    assert up[2] > 0.0                                                                   # Z stays up
    local = (points - view.location) @ view.rotation                                     # camera space
    assert (local[:, 2] < 0.0).all() and (-local[:, 2] < view.clip_end).all()           # in front, not clipped
    half_w, half_h = view.ortho_scale / 2, view.ortho_scale / 2 / (4 / 3)
    assert (np.abs(local[:, 0]) <= half_w).all() and (np.abs(local[:, 1]) <= half_h).all()   # all inside
    tight = max(np.ptp(local[:, 0]), np.ptp(local[:, 1]) * 4 / 3)
    assert view.ortho_scale == pytest.approx(1.1 * tight)                                # no wider than asked
    top = framing.ortho_view(points, [0.0, 0.0, 1.0], aspect=1.0)
    assert top.rotation[:, 1] @ [0.0, 1.0, 0.0] > 0.99                                   # looking down: Y up
