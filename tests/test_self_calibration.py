"""Self-calibration of a rig by bundle adjustment of multi-view point tracks."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch

from holocap.camera import Cameras, refine_rig, umeyama
from test_camera import random_cameras, random_points


def tracks_of(cameras: Cameras, points: torch.Tensor, noise_px: float, rng: np.random.Generator):
    """(N, C, 2) noisy projections of (N, 3) points, all visible, σ = the noise."""
    pixels = cameras.project(points[None].expand(len(cameras), -1, -1)).pixels.numpy().transpose(1, 0, 2)
    pixels = pixels + rng.normal(0.0, noise_px, pixels.shape)
    count = len(points)
    return pixels, np.ones((count, len(cameras)), bool), np.full((count, len(cameras)), noise_px)


def perturbed(cameras: Cameras, generator: torch.Generator, reference: int) -> Cameras:
    """The rig 2° / 15 cm / 15% off (all but the reference camera's pose; every focal length)."""
    count = len(cameras)
    rotation = roma.rotvec_to_rotmat(np.radians(2.0) * torch.nn.functional.normalize(
        torch.randn(count, 3, generator=generator, dtype=torch.float64), dim=-1))
    rotation[reference] = torch.eye(3, dtype=torch.float64)
    shift = 0.15 * torch.nn.functional.normalize(torch.randn(count, 3, generator=generator, dtype=torch.float64), dim=-1)
    shift[reference] = 0.0
    R = rotation @ cameras.R
    t = -torch.einsum("cij,cj->ci", R, cameras.centers + shift)
    K = cameras.K.clone()
    K[:, :2, :2] *= torch.tensor([1.15, 0.87, 1.12, 0.9], dtype=torch.float64)[:count, None, None]
    return Cameras(names=cameras.names, K=K, dist=cameras.dist, R=R, t=t, image_size=cameras.image_size)


def test_refine_rig_recovers_extrinsics_and_focal_lengths(generator):
    truth = random_cameras(4, generator, distortion_scale=0.0)
    pixels, visible, sigma = tracks_of(truth, random_points(600, generator), 0.5, np.random.default_rng(0))
    start = perturbed(truth, generator, reference=1)
    result = refine_rig(start, pixels, visible, sigma, reference=1)
    refined = result.cameras
    assert result.cost_after < 0.05 * result.cost_before and result.points == 600
    # Rotations relative to the reference, focal lengths, and the centres up to the gauge's similarity.
    found = refined.R @ refined.R[1].T
    expected = truth.R @ truth.R[1].T
    assert np.degrees(float(roma.rotmat_geodesic_distance(found, expected).max())) < 0.1
    np.testing.assert_allclose(refined.focal.numpy(), truth.focal.numpy(), rtol=5e-3)
    scale, rotation, translation = umeyama(refined.centers, truth.centers)
    aligned = scale * refined.centers @ rotation.T + translation
    assert float((aligned - truth.centers).norm(dim=-1).max()) < 0.01
    # The gauge: the reference camera does not move, and neither does the mean baseline.
    torch.testing.assert_close(refined.R[1], start.R[1])
    torch.testing.assert_close(refined.t[1], start.t[1])
    others = [0, 2, 3]
    torch.testing.assert_close((refined.centers[others] - refined.centers[1]).norm(dim=-1).mean(),
                               (start.centers[others] - start.centers[1]).norm(dim=-1).mean())


def test_refine_rig_shared_focal_scales_every_camera_alike(generator):
    truth = random_cameras(4, generator, distortion_scale=0.0)
    pixels, visible, sigma = tracks_of(truth, random_points(600, generator), 0.5, np.random.default_rng(2))
    start = perturbed(truth, generator, reference=0)
    K = truth.K.clone()
    K[:, :2, :2] *= 0.88  # the field of view 12% off, alike for every camera
    start = Cameras(names=start.names, K=K, dist=start.dist, R=start.R, t=start.t, image_size=start.image_size)
    refined = refine_rig(start, pixels, visible, sigma, reference=0, shared_focal=True).cameras
    np.testing.assert_allclose(refined.focal.numpy(), truth.focal.numpy(), rtol=5e-3)
    # One factor: the ratios between the cameras' focal lengths are the start's, to rounding.
    np.testing.assert_allclose((refined.focal / start.focal).numpy(), float(refined.focal[0, 0] / start.focal[0, 0]),
                               rtol=1e-9)
    found = refined.R @ refined.R[0].T
    assert np.degrees(float(roma.rotmat_geodesic_distance(found, truth.R @ truth.R[0].T).max())) < 0.1


def test_refine_rig_keeps_known_focal_lengths_and_downweights_outliers(generator):
    truth = random_cameras(3, generator, distortion_scale=0.0)
    pixels, visible, sigma = tracks_of(truth, random_points(400, generator), 0.5, np.random.default_rng(1))
    pixels[:40, 2] += 300.0  # a tenth of one view's detections are gross errors (a swapped side)
    start = perturbed(truth, generator, reference=0)
    start = Cameras(names=start.names, K=truth.K, dist=start.dist, R=start.R, t=start.t, image_size=start.image_size)
    refined = refine_rig(start, pixels, visible, sigma, reference=0, refine_focal=False).cameras
    torch.testing.assert_close(refined.K, truth.K)
    found = refined.R @ refined.R[0].T
    assert np.degrees(float(roma.rotmat_geodesic_distance(found, truth.R @ truth.R[0].T).max())) < 0.2


def test_refine_rig_refuses_what_it_cannot_solve(generator):
    truth = random_cameras(2, generator, distortion_scale=0.0)
    pixels, visible, sigma = tracks_of(truth, random_points(20, generator), 0.5, np.random.default_rng(2))
    with pytest.raises(ValueError, match="needs 2 or more cameras"):
        refine_rig(truth.select([0]), pixels[:, :1], visible[:, :1], sigma[:, :1])
    visible[:, 1] = False  # nothing is seen twice
    with pytest.raises(ValueError, match="got 2 cameras and 0 tracks"):
        refine_rig(truth, pixels, visible, sigma)


def test_refine_rig_removes_known_lens_distortion_first(generator):
    truth = random_cameras(3, generator, distortion_scale=0.2)  # the projections below are distorted
    pixels, visible, sigma = tracks_of(truth, random_points(400, generator), 0.5, np.random.default_rng(3))
    start = perturbed(truth, generator, reference=0)
    start = Cameras(names=start.names, K=truth.K, dist=truth.dist, R=start.R, t=start.t, image_size=start.image_size)
    refined = refine_rig(start, pixels, visible, sigma, reference=0, refine_focal=False).cameras
    found = refined.R @ refined.R[0].T
    assert np.degrees(float(roma.rotmat_geodesic_distance(found, truth.R @ truth.R[0].T).max())) < 0.2
    torch.testing.assert_close(refined.dist, truth.dist)
