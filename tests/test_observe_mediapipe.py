"""The MediaPipe Holistic backend on a few frames of the real demo, and its handedness rule."""

from __future__ import annotations

import numpy as np
import torch

from conftest import shared_path
from holocap.observe import MediaPipeHolistic, observe
from holocap.observe.mediapipe_holistic import BODY, LEFT_HAND, RIGHT_HAND, set_labels


def test_handedness_follows_the_body_wrists_not_the_image_labels():
    body = np.zeros((33, 2), np.float32)
    body[15] = (100, 500)   # subject's left wrist
    body[16] = (300, 500)   # subject's right wrist
    near_right = np.full((21, 2), 305, np.float32)
    near_left = np.full((21, 2), 95, np.float32)
    near_left[:, 1] = 505
    near_right[:, 1] = 495
    assert MediaPipeHolistic.resolve_handedness(body, [near_right]) == ["right"]
    assert MediaPipeHolistic.resolve_handedness(body, [near_right, near_left]) == ["right", "left"]
    assert MediaPipeHolistic.resolve_handedness(body, [near_left, near_right]) == ["left", "right"]


def test_labels_match_the_sets():
    for name, count in MediaPipeHolistic.landmark_sets:
        assert len(set_labels(name)) == count


def test_demo_frames_are_detected_and_consistent_across_views(tmp_path):
    videos = shared_path("data", "pose2sim_demo", "videos")
    calibration = shared_path("data", "pose2sim_demo", "Calib.qca.txt")
    from holocap.camera import load_qualisys_calibration, triangulate_tracks

    names = ["cam01", "cam02", "cam03", "cam04"]
    observations, report = observe([videos / f"{n}.mp4" for n in names], MediaPipeHolistic(), stop=3,
                                   cache_dir=tmp_path / "cache")
    assert observations.shape == (3, 4, 553)
    assert observations.world_pose.shape == (3, 4, 33, 3)
    assert all(c.frames_with_body == 3 for c in report.cameras)
    # Body landmarks triangulated from the four calibrated views reproject within a few pixels.
    cameras = load_qualisys_calibration(calibration)
    cameras = cameras.select([cameras.names.index(n) for n in names])
    frame = 2
    core = [11, 12, 23, 24, 13, 14, 25, 26]    # shoulders, hips, elbows, knees
    pixels = observations.mean[frame][:, core]
    seen = observations.visible[frame][:, core]
    # Every view kept (no outlier rejection): the test is whether the views agree.
    points, _, used = triangulate_tracks(cameras, pixels.swapaxes(0, 1), seen.T, np.ones(seen.T.shape), np.inf)
    assert (used.sum(1) >= 3).all()
    projected = cameras.project(torch.as_tensor(points)[None].expand(4, -1, -1)).pixels.numpy()
    error = np.linalg.norm(projected - pixels, axis=-1)[seen]
    assert np.median(error) < 25.0, error   # ~1 % of the 1920 px frame height
    # The two hands are resolved to the subject's sides: each hand's wrist is near that body wrist.
    for c in range(4):
        for hand, wrist in ((LEFT_HAND, 15), (RIGHT_HAND, 16)):
            if observations.visible[frame, c, hand].any():
                gap = np.linalg.norm(observations.mean[frame, c, hand][0] - observations.mean[frame, c, BODY][wrist])
                other = np.linalg.norm(observations.mean[frame, c, hand][0]
                                       - observations.mean[frame, c, BODY][31 - wrist])
                assert gap < other


def test_a_left_right_flip_between_frames_is_detected_and_undone():
    from holocap.observe.mediapipe_holistic import is_side_flip, swap_sides

    rng = np.random.default_rng(0)
    detector = MediaPipeHolistic()
    previous = detector.empty()
    previous.mean[:33] = rng.uniform(0, 1000, (33, 2))
    previous.mean[LEFT_HAND] = 1.0
    previous.region_scale[:] = (900, np.nan, 50, np.nan)
    moved = previous.mean[BODY] + rng.normal(0, 3, (33, 2))
    assert not is_side_flip(previous.mean[BODY], moved)
    flipped = swap_sides(previous)
    assert is_side_flip(previous.mean[BODY], flipped.mean[BODY])
    assert flipped.region_scale[3] == 50 and np.isnan(flipped.region_scale[2])
    np.testing.assert_array_equal(flipped.mean[RIGHT_HAND], previous.mean[LEFT_HAND])
    np.testing.assert_array_equal(swap_sides(flipped).mean, previous.mean)
    np.testing.assert_array_equal(flipped.mean[15], previous.mean[16])


def test_shipped_embedding_matches_the_detector_sets_and_the_mesh(model):
    from holocap.model import packaged_landmark_set

    for name, count in MediaPipeHolistic.landmark_sets:
        landmark_set = packaged_landmark_set(name)
        assert len(landmark_set) == count and landmark_set.labels == set_labels(name)
        assert landmark_set.num_vertices == model.num_vertices
    with torch.no_grad():
        out = model(model.neutral_params(1), vertices=False,
                    landmark_sets=[packaged_landmark_set(n) for n, _ in MediaPipeHolistic.landmark_sets])
    body = out.landmarks["mediapipe_body"][0].numpy()
    # The subject's left is +x in the model frame; the nose is above the shoulders, ankles near the floor.
    assert body[11, 0] > body[12, 0] and body[15, 0] > body[16, 0]
    assert body[0, 1] > body[11, 1] > body[23, 1] > body[27, 1]
