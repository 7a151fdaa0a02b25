"""World alignment from foot contacts, and time offsets between cameras from 2D motion."""

from __future__ import annotations

import numpy as np
import roma
import torch

from holocap.fit.sync import apply_time_offsets, estimate_offset_frames, estimate_time_offsets
from holocap.fit.world import floor_alignment
from holocap.observe import Observations


def walking_feet(frames=60, rng=None):
    """Sole points of two alternating feet on the plane y = 0, and head/pelvis above them."""
    rng = rng or np.random.default_rng(0)
    time = np.arange(frames)
    soles = []
    for phase in (0.0, np.pi):
        lift = np.clip(np.sin(time / 6.0 + phase), 0, None) * 0.12  # each foot rests half the time
        x = 0.1 * np.cos(phase) + np.zeros(frames)
        z = 0.02 * time + 0.3 * np.clip(np.sin(time / 6.0 + phase), 0, None)
        for heel_to_toe in (0.0, 0.2):
            soles.append(np.stack([x, lift + rng.normal(0, 0.002, frames), z + heel_to_toe], axis=1))
    soles = np.stack(soles, axis=1)  # (F, 4, 3)
    pelvis = np.stack([np.zeros(frames), np.full(frames, 0.95), 0.02 * time], axis=1)
    head = pelvis + np.array([0.0, 0.7, 0.05])
    return soles, head, pelvis


def test_floor_is_found_from_contacts_under_a_tilted_camera_frame():
    soles, head, pelvis = walking_feet()
    tilt = roma.rotvec_to_rotmat(torch.tensor([0.4, 0.2, -0.3], dtype=torch.float64)).numpy()
    shift = np.array([0.5, -1.2, 3.0])
    move = lambda x: x @ tilt.T + shift  # noqa: E731 — the capture's arbitrary camera frame
    alignment = floor_alignment(move(soles), move(head), move(pelvis))
    assert alignment.source == "floor contacts"
    aligned = move(soles) @ alignment.rotation.T + alignment.translation
    resting = soles[..., 1] < 0.01
    assert np.abs(aligned[..., 1][resting]).max() < 0.01  # resting feet on y = 0
    up = (move(head) - move(pelvis))[0] @ alignment.rotation.T
    assert up[1] > 0.99 * np.linalg.norm(up)


def test_floor_falls_back_to_the_body_axis_for_a_single_frame():
    soles, head, pelvis = walking_feet(frames=1)
    alignment = floor_alignment(soles[:, :2] * np.array([0, 1, 1]), head, pelvis)  # two collinear points
    assert alignment.source == "body up axis"


def test_offsets_between_cameras_are_recovered_to_a_subframe():
    rng = np.random.default_rng(1)
    fps, frames, landmarks = 60.0, 240, 12
    time = np.arange(frames + 40) / fps
    # A person moving in bursts: speed has sharp, irregular peaks every camera sees.
    bursts = np.cumsum(rng.gamma(0.3, 1.0, len(time)) * (rng.random(len(time)) < 0.2))
    base = np.stack([np.sin(bursts[:, None] + np.arange(landmarks)[None]), np.cos(0.7 * bursts[:, None]
                     + np.arange(landmarks)[None])], axis=-1) * 100 + 500
    shifts = [0, 7, -4]  # frames each camera started late
    mean = np.stack([base[20 + s: 20 + s + frames] * (1 + 0.3 * c) for c, s in enumerate(shifts)], axis=1)
    mean = mean + rng.normal(0, 0.3, mean.shape)
    observations = Observations(camera_names=["a", "b", "c"], landmark_sets=[("body", landmarks)], mean=mean,
                                sigma=np.ones(mean.shape[:3]), visible=np.ones(mean.shape[:3], dtype=bool),
                                timestamps=np.tile(np.arange(frames)[:, None] / fps, (1, 3)))
    offsets, scores = estimate_time_offsets(observations, "body", fps)
    np.testing.assert_allclose(offsets * fps, shifts, atol=0.3)  # a late start adds its delay
    assert (scores[1:] > 0.8).all()
    # Applied, every camera's frame f shows the reference's instant f; what a camera did not record is not seen.
    synced = apply_time_offsets(observations, np.array(shifts) / fps, fps)
    for c, s in enumerate(shifts):
        seen = synced.visible[:, c, 0]
        expected_seen = (np.arange(frames) - s >= 0) & (np.arange(frames) - s < frames)
        np.testing.assert_array_equal(seen, expected_seen)
        np.testing.assert_allclose(synced.mean[seen, c], base[20:20 + frames][seen] * (1 + 0.3 * c), atol=1.5)
        np.testing.assert_allclose(synced.timestamps[seen, c], np.arange(frames)[seen] / fps, atol=1e-9)


def test_a_subframe_offset_interpolates_between_frames():
    fps, frames = 30.0, 20
    track = np.stack([np.linspace(0, 190, frames), np.full(frames, 50.0)], axis=-1)  # 10 px per frame
    mean = np.stack([track, track], axis=1)[:, :, None]                            # (F, 2, 1, 2)
    sigma = np.ones((frames, 2, 1))
    sigma[5, 1] = 4.0
    observations = Observations(camera_names=["a", "b"], landmark_sets=[("body", 1)], mean=mean, sigma=sigma,
                                visible=np.ones((frames, 2, 1), dtype=bool),
                                timestamps=np.tile(np.arange(frames)[:, None] / fps, (1, 2)))
    synced = apply_time_offsets(observations, np.array([0.0, -0.5 / fps]), fps)   # b started half a frame early
    np.testing.assert_allclose(synced.mean[:-1, 1, 0, 0], track[:-1, 0] + 5.0)   # read at f + 0.5
    assert not synced.visible[-1, 1, 0] and synced.visible[:-1, 1, 0].all()
    assert synced.sigma[4, 1, 0] == 4.0 and synced.sigma[5, 1, 0] == 4.0          # the larger σ of the two
    np.testing.assert_array_equal(synced.mean[:, 0], mean[:, 0])


def test_subframe_refinement():
    signal = np.exp(-0.5 * ((np.arange(200) - 100.0) / 4.0) ** 2)
    shifted = np.exp(-0.5 * ((np.arange(200) - 102.5) / 4.0) ** 2)
    lag, score = estimate_offset_frames(signal, shifted, 10)
    assert abs(lag - 2.5) < 0.2 and score > 0.9
