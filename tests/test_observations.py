"""Observations: validation and the versioned file format."""

from __future__ import annotations

import numpy as np
import pytest

from holocap.observe import Observations, ObservationsError


def make_observations(frames=3, cameras=2, rng=None) -> Observations:
    rng = rng or np.random.default_rng(0)
    landmarks = 5 + 7
    visible = rng.random((frames, cameras, landmarks)) > 0.2
    return Observations(
        camera_names=[f"cam{c}" for c in range(cameras)], landmark_sets=[("body", 5), ("face", 7)],
        mean=rng.uniform(0, 1000, (frames, cameras, landmarks, 2)),
        sigma=np.where(visible, rng.uniform(1, 5, (frames, cameras, landmarks)), np.nan), visible=visible,
        timestamps=np.arange(frames)[:, None] / 60.0 + 0.013 * np.arange(cameras), detector="test/1")


def test_round_trip_keeps_every_field(tmp_path):
    observations = make_observations()
    observations.save(tmp_path / "obs.npz")
    loaded = Observations.load(tmp_path / "obs.npz")
    assert loaded.camera_names == observations.camera_names
    assert loaded.landmark_sets == observations.landmark_sets
    assert loaded.detector == "test/1"
    for name in ("mean", "visible", "timestamps"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(observations, name))
    np.testing.assert_array_equal(loaded.sigma[loaded.visible], observations.sigma[observations.visible])
    assert loaded.set_slice("face") == slice(5, 12)


def test_invisible_landmarks_may_hold_anything_visible_ones_may_not():
    observations = make_observations()
    sigma = observations.sigma.copy()
    sigma[observations.visible.nonzero()[0][0], observations.visible.nonzero()[1][0],
          observations.visible.nonzero()[2][0]] = 0.0
    with pytest.raises(ObservationsError, match="'sigma'"):
        Observations(observations.camera_names, observations.landmark_sets, observations.mean, sigma,
                     observations.visible, observations.timestamps)


def test_malformed_fields_are_named(tmp_path):
    observations = make_observations()
    with pytest.raises(ObservationsError, match="'landmark_sets'"):
        Observations(observations.camera_names, [("body", 5)], observations.mean, observations.sigma,
                     observations.visible, observations.timestamps)
    with pytest.raises(ObservationsError, match="'timestamps'"):
        Observations(observations.camera_names, observations.landmark_sets, observations.mean,
                     observations.sigma, observations.visible, observations.timestamps[:, :1])
    path = tmp_path / "obs.npz"
    observations.save(path)
    arrays = dict(np.load(path))
    arrays["version"] = np.array(99)
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(ObservationsError, match="future.npz.*'version'"):
        Observations.load(tmp_path / "future.npz")
    with pytest.raises(ObservationsError, match="does not exist"):
        Observations.load(tmp_path / "absent.npz")


def test_selecting_cameras_keeps_their_data_in_order():
    observations = make_observations(cameras=3)
    chosen = observations.select_cameras([2, 0])
    assert chosen.camera_names == ["cam2", "cam0"]
    np.testing.assert_array_equal(chosen.mean[:, 0], observations.mean[:, 2])
    np.testing.assert_array_equal(chosen.timestamps[:, 1], observations.timestamps[:, 0])


def test_selecting_frames_keeps_their_data_in_order():
    observations = make_observations(cameras=2)
    chosen = observations.select_frames([2, 0])
    assert chosen.shape == (2, 2, observations.shape[2])
    np.testing.assert_array_equal(chosen.mean[0], observations.mean[2])
    np.testing.assert_array_equal(chosen.visible[1], observations.visible[0])
    np.testing.assert_array_equal(chosen.timestamps[:, 0], observations.timestamps[[2, 0], 0])
