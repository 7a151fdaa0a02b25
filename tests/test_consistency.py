"""Temporal consistency of detections: outliers against their own track, uncertain view-frames."""

from __future__ import annotations

import numpy as np
import pytest

from holocap.observe import Observations
from holocap.observe.consistency import temporal_consistency

SIGMA_PX = 3.0


def moving_person(frames=30, cameras=2, body=12, face=6, speed_px=4.0, seed=0) -> Observations:
    """Landmarks on smooth circular tracks (``speed_px`` a frame) with Gaussian noise of σ."""
    rng = np.random.default_rng(seed)
    landmarks = body + face
    phase = rng.uniform(0, 2 * np.pi, (1, cameras, landmarks))
    radius = rng.uniform(40, 80, (1, cameras, landmarks))
    angle = phase + speed_px / radius * np.arange(frames)[:, None, None]
    centre = rng.uniform(300, 700, (1, cameras, landmarks, 2))
    mean = centre + radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    mean += rng.normal(0, SIGMA_PX, mean.shape)
    return Observations(
        camera_names=[f"cam{c}" for c in range(cameras)], landmark_sets=[("body", body), ("face", face)],
        mean=mean, sigma=np.full((frames, cameras, landmarks), SIGMA_PX), visible=np.ones((frames, cameras, landmarks), bool),
        timestamps=np.tile(np.arange(frames)[:, None] / 30.0, (1, cameras)), detector="test/1")


def with_mean(observations: Observations, mean: np.ndarray) -> Observations:
    return Observations(camera_names=observations.camera_names, landmark_sets=observations.landmark_sets, mean=mean,
                        sigma=observations.sigma, visible=observations.visible, timestamps=observations.timestamps,
                        detector=observations.detector)


@pytest.mark.parametrize("speed_px", [0.0, 4.0, 25.0])
def test_smooth_tracks_are_not_flagged_at_any_speed_nor_at_the_ends(speed_px):
    consistency = temporal_consistency(moving_person(speed_px=speed_px))
    # 4 σ of a 2D Gaussian is exceeded with probability exp(-8) ≈ 3e-4; motion must not add to it.
    assert consistency.outliers.mean() < 0.005
    assert not consistency.uncertain.any()


def test_a_reading_that_jumps_is_left_out_and_its_neighbours_are_not():
    observations = moving_person()
    mean = observations.mean.copy()
    jump = 12 * SIGMA_PX
    mean[10, 0, 3] += [jump, 0.0]  # one landmark, one frame: 12 σ off its track
    consistency = temporal_consistency(with_mean(observations, mean))
    assert consistency.outliers[10, 0, 3]
    assert not consistency.outliers[[8, 9, 11, 12], 0, 3].any()
    assert not consistency.uncertain[10, 0]  # one landmark of twelve does not make the frame uncertain
    applied = consistency.apply(with_mean(observations, mean))
    assert not applied.visible[10, 0, 3]
    assert applied.visible.sum() == observations.visible.sum() - consistency.outliers.sum()
    np.testing.assert_array_equal(applied.sigma, observations.sigma)


def test_a_view_frame_whose_body_breaks_from_its_track_is_uncertain_and_left_out():
    observations = moving_person()
    mean = observations.mean.copy()
    mean[7, 1, :12] += [60.0, -40.0]  # the whole body of one view-frame: a confident wrong reading
    mean[20, 0, :5] += [0.0, 60.0]  # five of twelve body landmarks: they are left out, not the frame
    glitched = with_mean(observations, mean)
    consistency = temporal_consistency(glitched)
    assert set(map(tuple, np.argwhere(consistency.uncertain))) == {(7, 1)}
    assert consistency.outliers[20, 0, :5].all() and not consistency.outliers[20, 0, 5:].any()
    applied = consistency.apply(glitched)
    assert not applied.visible[7, 1].any()  # the face too, consistent on its own
    assert applied.visible[7, 0].all() and applied.visible[20, 0, 5:].all()
    share = consistency.reliable_share(glitched.set_slice("body"))
    assert share[7] == pytest.approx(0.5)  # one view of two trusted in that frame
    assert share[3] == 1.0


def test_the_window_must_be_odd():
    with pytest.raises(ValueError, match="odd"):
        temporal_consistency(moving_person(), window=4)
