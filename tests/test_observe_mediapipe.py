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


def test_the_face_mirror_pairs_the_sides_and_keeps_the_midline():
    from holocap.observe.mediapipe_holistic import face_mirror

    mirror = face_mirror()
    np.testing.assert_array_equal(mirror[mirror], np.arange(478))
    # MediaPipe's well-known pairs: eye corners, mouth corners, cheeks, iris centres.
    for a, b in ((33, 263), (133, 362), (61, 291), (234, 454), (468, 473)):
        assert mirror[a] == b and mirror[b] == a
    for midline in (1, 4, 10, 152, 168):   # nose tip, nose, forehead, chin, between the eyes
        assert mirror[midline] == midline


def test_a_mirrored_reading_comes_back_to_the_frame_and_the_subjects_sides():
    from holocap.observe.mediapipe_holistic import (FACE, face_mirror, mirror_averaged, read_back_mirrored,
                                                     swap_sides)

    rng = np.random.default_rng(0)
    detector = MediaPipeHolistic()
    width = 640
    truth = detector.empty()
    truth.mean[:] = rng.uniform(0, width - 1, (553, 2))
    truth.visible[:], truth.confidence[:] = True, 0.9
    truth.region_scale[:] = (500, 100, 40, 30)
    truth.world[:] = rng.normal(size=(33, 3))
    # What MediaPipe would report on image[:, ::-1]: mirrored pixels, the sides exchanged.
    mirrored = swap_sides(truth)
    mirrored.mean[FACE] = mirrored.mean[FACE][face_mirror()]
    mirrored.mean[:, 0] = width - 1 - mirrored.mean[:, 0]
    mirrored.world[:, 0] *= -1
    back = read_back_mirrored(mirrored, width)
    np.testing.assert_allclose(back.mean, truth.mean, atol=1e-3)
    np.testing.assert_allclose(back.world, truth.world, atol=1e-6)
    np.testing.assert_array_equal(back.region_scale, truth.region_scale)
    # Averaged: where they agree the spread is 0; a reading 30 px off shows as a spread of 30;
    # a landmark one reading missed keeps the other's, with no spread.
    back.mean[100] += (30, 0)
    back.visible[200] = False
    truth.visible[300] = False
    averaged = mirror_averaged(truth, back)
    assert averaged.spread[0] == 0 and abs(averaged.spread[100] - 30) < 1e-3 and np.isnan(averaged.spread[200])
    np.testing.assert_allclose(averaged.mean[100], truth.mean[100] + (15, 0), atol=1e-3)
    np.testing.assert_array_equal(averaged.mean[200], truth.mean[200])
    assert averaged.visible[200] and averaged.visible[300] and np.isnan(averaged.spread[300])
    np.testing.assert_array_equal(averaged.mean[300], back.mean[300])
    # A second reading labelled the other way round is turned to the first's sides before averaging.
    np.testing.assert_allclose(mirror_averaged(truth, swap_sides(back)).mean, averaged.mean, atol=1e-3)


def test_mirror_averaging_on_the_demo_agrees_with_the_plain_reading(tmp_path):
    videos = shared_path("data", "pose2sim_demo", "videos")
    plain, _ = observe([videos / "cam01.mp4"], MediaPipeHolistic(), stop=3, cache_dir=tmp_path / "cache")
    averaged, report = observe([videos / "cam01.mp4"], MediaPipeHolistic(mirror_average=True), stop=3,
                               cache_dir=tmp_path / "cache")
    spread = report.raw["spread"][:, 0, BODY]
    seen = plain.visible[:, 0, BODY] & averaged.visible[:, 0, BODY]
    height = np.ptp(plain.mean[:, 0, BODY, 1][seen])
    # The mirrored reading lands on the same body: its spread and its pull on the mean are a small
    # part of the body's size (a wrong permutation or a missed side exchange would be ~30 %).
    assert np.nanmedian(spread[seen]) < 0.02 * height
    shift = np.linalg.norm(averaged.mean[:, 0, BODY] - plain.mean[:, 0, BODY], axis=-1)[seen]
    assert np.median(shift) < 0.01 * height
    assert "mirror_average" in averaged.detector
