"""Relative camera poses from 2D tracks alone (essential matrices)."""

from __future__ import annotations

import cv2
import numpy as np
import roma
import torch

from holocap.camera import essential_matrix, rig_from_tracks
from test_camera import random_cameras, random_points
from test_self_calibration import tracks_of


def test_rig_from_tracks_recovers_rotations_and_a_depth_scaled_baseline(generator):
    cv2.setRNGSeed(0)
    truth = random_cameras(3, generator, distortion_scale=0.0)
    points = random_points(400, generator)
    pixels, visible, _ = tracks_of(truth, points, 0.5, np.random.default_rng(0))
    # A fifth of camera 2's detections are gross outliers; camera 1 misses half of its points.
    rng = np.random.default_rng(1)
    wrong = rng.random(len(points)) < 0.2
    pixels[wrong, 2] += rng.uniform(-300, 300, (wrong.sum(), 2))
    visible[rng.random(len(points)) < 0.5, 1] = False
    reference = 0
    in_reference = points.double() @ truth.R[reference].T.double() + truth.t[reference].double()
    depth = float(in_reference[:, 2].median())

    R, t, support = rig_from_tracks(pixels, visible, truth.K.double().numpy(), reference, depth)

    expected_R = (truth.R.double() @ truth.R[reference].double().T).numpy()
    errors = np.degrees(roma.rotmat_geodesic_distance(torch.as_tensor(R), torch.as_tensor(expected_R)).numpy())
    assert errors.max() < 0.5
    # Baselines: the direction exactly, the length from the median depth (right within a few %).
    expected_t = truth.t.double().numpy() - np.einsum("cij,j->ci", expected_R, truth.t[reference].double().numpy())
    for camera in (1, 2):
        cosine = t[camera] @ expected_t[camera] / np.linalg.norm(t[camera]) / np.linalg.norm(expected_t[camera])
        assert cosine > 0.999
        np.testing.assert_allclose(np.linalg.norm(t[camera]), np.linalg.norm(expected_t[camera]), rtol=0.05)
    assert support[2] < 0.85 * len(points) and support[1] < 0.6 * len(points)
    np.testing.assert_array_equal(t[reference], 0.0)


def test_too_few_correspondences_give_no_pose(generator):
    truth = random_cameras(2, generator, distortion_scale=0.0)
    pixels, visible, _ = tracks_of(truth, random_points(10, generator), 0.5, np.random.default_rng(0))
    assert essential_matrix(pixels[:, 0], pixels[:, 1], *truth.K.double().numpy()).E is None
    R, t, support = rig_from_tracks(pixels, visible, truth.K.double().numpy(), 0, 4.0)
    np.testing.assert_array_equal(R[1], np.eye(3))
    np.testing.assert_array_equal(t[1], 0.0)
    assert support[1] == 0
    # A camera that shares no point with the reference gets no pose either.
    visible[:, 1] = False
    assert rig_from_tracks(pixels, visible, truth.K.double().numpy(), 0, 4.0)[2][1] == 0
