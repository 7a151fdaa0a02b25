"""Camera model, projection, PnP, similarity alignment and rotation averaging."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import roma
import torch

from holocap.camera import (
    DEFAULT_LONG_SIDE_FOV_DEG,
    Cameras,
    PnPError,
    average_relative_rotations,
    average_rotations,
    default_intrinsics,
    project_points,
    relative_rotations,
    solve_pnp,
    umeyama,
)


def random_cameras(count: int, generator: torch.Generator, distortion_scale: float = 0.1) -> Cameras:
    """Cameras 3-5 m from the origin, looking roughly at it, with random intrinsics and distortion."""
    centers = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    distances = 3 + 2 * torch.rand(count, 1, generator=generator, dtype=torch.float64)
    centers = centers / centers.norm(dim=-1, keepdim=True) * distances
    forward = -centers / centers.norm(dim=-1, keepdim=True)
    right = torch.linalg.cross(forward, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(forward))
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(forward, right)
    tilt = roma.rotvec_to_rotmat(0.1 * torch.randn(count, 3, generator=generator, dtype=torch.float64))
    R = tilt @ torch.stack([right, down, forward], dim=1)
    t = -torch.einsum("cij,cj->ci", R, centers)
    width = torch.randint(600, 2000, (count,), generator=generator)
    height = torch.randint(600, 2000, (count,), generator=generator)
    focal = (0.8 + 0.6 * torch.rand(count, 2, generator=generator, dtype=torch.float64)) * width.unsqueeze(-1)
    K = torch.zeros(count, 3, 3, dtype=torch.float64)
    K[:, 0, 0], K[:, 1, 1] = focal[:, 0], focal[:, 1]
    K[:, 0, 2] = (width - 1) / 2 + 20 * torch.randn(count, generator=generator, dtype=torch.float64)
    K[:, 1, 2] = (height - 1) / 2 + 20 * torch.randn(count, generator=generator, dtype=torch.float64)
    K[:, 2, 2] = 1
    dist = distortion_scale * torch.randn(count, 4, generator=generator, dtype=torch.float64) * torch.tensor(
        [1.0, 1.0, 0.05, 0.05], dtype=torch.float64
    )
    return Cameras(
        names=[f"cam{index}" for index in range(count)],
        K=K, dist=dist, R=R, t=t, image_size=torch.stack([width, height], dim=-1),
    )


def random_points(count: int, generator: torch.Generator) -> torch.Tensor:
    """(count, 3) points in a 1.6 m cube around the origin."""
    return 1.6 * (torch.rand(count, 3, generator=generator, dtype=torch.float64) - 0.5)


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(7)


# --- projection --------------------------------------------------------------------------


def test_projection_matches_opencv_with_distortion(generator):
    cameras = random_cameras(6, generator)
    points = random_points(200, generator)
    projection = cameras.project(points.expand(len(cameras), -1, -1))
    for index in range(len(cameras)):
        rvec = cv2.Rodrigues(cameras.R[index].numpy())[0]
        expected, _ = cv2.projectPoints(
            points.numpy(), rvec, cameras.t[index].numpy(), cameras.K[index].numpy(), cameras.dist[index].numpy()
        )
        np.testing.assert_allclose(projection.pixels[index].numpy(), expected.reshape(-1, 2), rtol=0, atol=1e-6)
        expected_depth = points @ cameras.R[index, 2] + cameras.t[index, 2]
        torch.testing.assert_close(projection.depth[index], expected_depth, rtol=0, atol=1e-12)


def test_projection_broadcasts_leading_batch_dimensions(generator):
    cameras = random_cameras(3, generator)
    frames = random_points(5 * 3 * 7, generator).reshape(5, 3, 7, 3)
    batched = cameras.project(frames)
    assert batched.pixels.shape == (5, 3, 7, 2) and batched.depth.shape == (5, 3, 7)
    for frame in range(5):
        torch.testing.assert_close(cameras.project(frames[frame]).pixels, batched.pixels[frame])


def test_projection_gradients_match_finite_differences(generator):
    cameras = random_cameras(2, generator)
    points = random_points(4, generator).expand(2, -1, -1).clone().requires_grad_()
    K = cameras.K.clone().requires_grad_()
    dist = cameras.dist.clone().requires_grad_()
    rotvec = roma.rotmat_to_rotvec(cameras.R).clone().requires_grad_()
    t = cameras.t.clone().requires_grad_()

    def pixels(points, K, dist, rotvec, t):
        return project_points(points, K, roma.rotvec_to_rotmat(rotvec), t, dist).pixels

    assert torch.autograd.gradcheck(pixels, (points, K, dist, rotvec, t), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_points_behind_the_camera_have_negative_depth_and_finite_gradients(generator):
    cameras = random_cameras(1, generator)
    center = cameras.centers[0]
    axis = cameras.optical_axes[0]
    points = torch.stack([center + 2 * axis, center - 2 * axis, center]).unsqueeze(0).requires_grad_()
    projection = cameras.project(points)
    assert projection.depth[0, 0] > 0 and projection.depth[0, 1] < 0 and projection.depth[0, 2].abs() < 1e-12
    visible = projection.depth > 0
    loss = torch.where(visible.unsqueeze(-1), projection.pixels, torch.zeros_like(projection.pixels)).sum()
    loss.backward()
    assert torch.isfinite(points.grad).all()


# --- the Cameras type ------------------------------------------------------------------


def test_camera_centres_axes_and_intrinsics_accessors(generator):
    cameras = random_cameras(4, generator)
    for index in range(len(cameras)):
        # The centre projects to camera coordinates zero; the axis is the camera z direction.
        center = cameras.centers[index]
        torch.testing.assert_close(cameras.R[index] @ center + cameras.t[index], torch.zeros(3, dtype=torch.float64))
        camera_z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        torch.testing.assert_close(cameras.R[index] @ cameras.optical_axes[index], camera_z)
    torch.testing.assert_close(cameras.focal, torch.stack([cameras.K[:, 0, 0], cameras.K[:, 1, 1]], -1))
    torch.testing.assert_close(cameras.principal_point, cameras.K[:, :2, 2])
    assert torch.equal(cameras.time_offset, torch.zeros(4, dtype=torch.float64))


def test_select_and_to(generator):
    cameras = random_cameras(4, generator)
    chosen = cameras.select([2, "cam0"])
    assert chosen.names == ["cam2", "cam0"]
    assert torch.equal(chosen.K, cameras.K[[2, 0]]) and torch.equal(chosen.image_size, cameras.image_size[[2, 0]])
    single = cameras.to(dtype=torch.float32)
    assert single.R.dtype == torch.float32 and single.image_size.dtype == cameras.image_size.dtype
    torch.testing.assert_close(single.centers, cameras.centers.float())


def test_transform_world_keeps_every_pixel(generator):
    cameras = random_cameras(3, generator)
    points = random_points(20, generator)
    rotation = roma.random_rotmat(dtype=torch.float64, generator=generator)
    translation = torch.randn(3, generator=generator, dtype=torch.float64)
    scale = 1.7
    moved = cameras.transform_world(rotation, translation, scale)
    moved_points = scale * points @ rotation.T + translation
    torch.testing.assert_close(
        moved.project(moved_points.expand(3, -1, -1)).pixels, cameras.project(points.expand(3, -1, -1)).pixels
    )
    torch.testing.assert_close(moved.centers, scale * cameras.centers @ rotation.T + translation)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("K", torch.eye(3, dtype=torch.float64), r"Cameras\.K: expected shape \(C, 3, 3\)"),
        ("dist", torch.zeros(2, 5, dtype=torch.float64), r"Cameras\.dist: expected shape \(C, 4\)"),
        ("t", torch.zeros(2, 3, dtype=torch.float32), r"Cameras\.t: dtype torch\.float32 differs"),
        ("R", torch.zeros(2, 3, 3, dtype=torch.int64), r"Cameras\.R: expected dtype float32 or float64"),
        ("R", 2 * torch.eye(3, dtype=torch.float64).expand(2, 3, 3), r"Cameras\.R\[0\]: not a rotation"),
        ("image_size", torch.full((2, 2), 100.0), r"Cameras\.image_size: expected an integer dtype"),
        ("time_offset", torch.zeros(3, dtype=torch.float64), r"Cameras\.time_offset: expected shape \(C,\)"),
        ("names", ["a", "a"], r"Cameras\.names: names must be unique"),
        ("K", np.eye(3), r"Cameras\.K: expected a torch\.Tensor"),
    ],
)
def test_cameras_validation_names_field_and_expected_shape(field, value, message):
    fields = dict(
        names=["a", "b"],
        K=default_intrinsics(640, 480).expand(2, 3, 3).clone(),
        dist=torch.zeros(2, 4, dtype=torch.float64),
        R=torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone(),
        t=torch.zeros(2, 3, dtype=torch.float64),
        image_size=torch.tensor([[640, 480], [640, 480]]),
    )
    fields[field] = value
    with pytest.raises(ValueError, match=message):
        Cameras(**fields)


@pytest.mark.parametrize(("width", "height"), [(1920, 1080), (1080, 1920), (640, 640)])
def test_default_intrinsics_follow_the_long_side_fov_rule(width, height):
    K = default_intrinsics(width, height)
    long_side_fov = 2 * math.degrees(math.atan(max(width, height) / 2 / K[0, 0].item()))
    assert long_side_fov == pytest.approx(DEFAULT_LONG_SIDE_FOV_DEG)
    assert K[0, 0] == K[1, 1]
    assert K[0, 2] == (width - 1) / 2 and K[1, 2] == (height - 1) / 2
    narrow = default_intrinsics(width, height, fov_deg=40.0)
    assert 2 * math.degrees(math.atan(max(width, height) / 2 / narrow[0, 0].item())) == pytest.approx(40.0)


# --- PnP -------------------------------------------------------------------------------


def synthetic_correspondences(generator, count=120, noise_px=0.5, outlier_fraction=0.2):
    cameras = random_cameras(1, generator, distortion_scale=0.05)
    points = random_points(count, generator)
    pixels = cameras.project(points.unsqueeze(0)).pixels[0]
    pixels = pixels + noise_px * torch.randn(pixels.shape, generator=generator, dtype=torch.float64)
    outliers = torch.randperm(count, generator=generator)[: int(outlier_fraction * count)]
    pixels[outliers] += 50 + 200 * torch.rand(len(outliers), 2, generator=generator, dtype=torch.float64)
    is_outlier = torch.zeros(count, dtype=torch.bool)
    is_outlier[outliers] = True
    return cameras, points, pixels, is_outlier


def test_pnp_recovers_a_camera_despite_noise_and_outliers(generator):
    cv2.setRNGSeed(3)
    cameras, points, pixels, is_outlier = synthetic_correspondences(generator)
    result = solve_pnp(points.numpy(), pixels.numpy(), cameras.K[0].numpy(), cameras.dist[0].numpy())
    assert isinstance(result.R, np.ndarray) and result.inliers.dtype == bool
    rotation_error = roma.rotmat_geodesic_distance(torch.from_numpy(result.R), cameras.R[0])
    center_error = np.linalg.norm(-result.R.T @ result.t - cameras.centers[0].numpy())
    # 0.5 px noise at ~1000 px focal and 3-5 m: the pose is good to a few millimetres.
    assert math.degrees(rotation_error) < 0.1
    assert center_error < 0.01
    assert np.array_equal(result.inliers, ~is_outlier.numpy())


def test_pnp_without_ransac_returns_tensors_for_tensor_input(generator):
    cameras, points, pixels, _ = synthetic_correspondences(generator, count=30, outlier_fraction=0.0)
    result = solve_pnp(points, pixels, cameras.K[0], cameras.dist[0], ransac=False)
    assert isinstance(result.R, torch.Tensor) and result.R.dtype == torch.float64 and result.inliers.dtype == torch.bool
    assert math.degrees(roma.rotmat_geodesic_distance(result.R, cameras.R[0])) < 0.2
    assert result.inliers.all()


def test_pnp_rejects_too_few_or_collinear_points(generator):
    cameras, points, pixels, _ = synthetic_correspondences(generator, count=10, outlier_fraction=0.0)
    with pytest.raises(PnPError, match="at least 4 correspondences, got 3"):
        solve_pnp(points[:3], pixels[:3], cameras.K[0])
    direction = torch.tensor([1.0, 0.5, 0.2], dtype=torch.float64)
    line = torch.linspace(0, 1, 10, dtype=torch.float64).unsqueeze(-1) * direction
    line_pixels = cameras.project(line.unsqueeze(0)).pixels[0]
    with pytest.raises(PnPError, match="collinear"):
        solve_pnp(line, line_pixels, cameras.K[0])
    with pytest.raises(ValueError, match=r"image_points must be \(N=10, 2\)"):
        solve_pnp(points, pixels[:5], cameras.K[0])


# --- Umeyama ---------------------------------------------------------------------------


def test_umeyama_recovers_a_random_similarity(generator):
    src = random_points(30, generator).numpy()
    rotation = roma.random_rotmat(dtype=torch.float64, generator=generator).numpy()
    translation = np.array([0.3, -1.2, 2.0])
    scale = 0.37
    dst = scale * src @ rotation.T + translation
    s, R, t = umeyama(src, dst)
    assert isinstance(R, np.ndarray)
    np.testing.assert_allclose([float(s)], [scale], rtol=1e-10)
    np.testing.assert_allclose(R, rotation, atol=1e-10)
    np.testing.assert_allclose(t, translation, atol=1e-10)


def test_umeyama_weights_and_rigid_mode(generator):
    src = random_points(40, generator)
    rotation = roma.random_rotmat(dtype=torch.float64, generator=generator)
    dst = src @ rotation.T + 1.0
    corrupted = dst.clone()
    corrupted[:10] += 5.0  # gross errors carrying zero weight must not matter
    weights = torch.ones(40, dtype=torch.float64)
    weights[:10] = 0
    s, R, t = umeyama(src, corrupted, with_scale=False, weights=weights)
    assert s == 1
    torch.testing.assert_close(R, rotation)
    torch.testing.assert_close(t, torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="collinear"):
        umeyama(src[:1] * torch.arange(5.0, dtype=torch.float64).unsqueeze(-1), dst[:5])


# --- rotation averaging ----------------------------------------------------------------


def noisy_rotations(truth, count, noise_deg, generator):
    noise = math.radians(noise_deg) * torch.randn(count, 3, generator=generator, dtype=torch.float64)
    return truth @ roma.rotvec_to_rotmat(noise)


@pytest.mark.parametrize("outlier_kind", ["uniform", "clustered"])
def test_rotation_average_ignores_30_percent_gross_outliers(generator, outlier_kind):
    truth = roma.random_rotmat(dtype=torch.float64, generator=generator)
    inliers = noisy_rotations(truth, 70, 1.0, generator)
    if outlier_kind == "uniform":
        outliers = roma.random_rotmat(30, dtype=torch.float64, generator=generator)
    else:  # all wrong the same way (e.g. a mirrored body-part ambiguity), 60 degrees off
        wrong = truth @ roma.rotvec_to_rotmat(torch.tensor([0.0, math.radians(60), 0.0], dtype=torch.float64))
        outliers = noisy_rotations(wrong, 30, 1.0, generator)
    samples = torch.cat([inliers, outliers])[torch.randperm(100, generator=generator)]
    average = average_rotations(samples)
    # The outliers are ignored outright: the result is what the inliers alone give.
    torch.testing.assert_close(average, average_rotations(inliers), rtol=0, atol=1e-9)
    error = math.degrees(roma.rotmat_geodesic_distance(average, truth))
    chordal_mean_error = math.degrees(roma.rotmat_geodesic_distance(roma.special_procrustes(samples.sum(0)), truth))
    # 1 degree noise per axis on 70 inliers: their mean is good to ~0.3 degrees, while the
    # least-squares mean of all samples is dragged degrees off.
    assert error < 0.5
    assert chordal_mean_error > 4 * error


def test_rotation_average_is_exact_without_noise_and_accepts_numpy(generator):
    truth = roma.random_rotmat(dtype=torch.float64, generator=generator)
    samples = truth.expand(5, 3, 3).numpy()
    average = average_rotations(samples)
    assert isinstance(average, np.ndarray)
    np.testing.assert_allclose(average, truth.numpy(), atol=1e-12)


def test_relative_rotation_average_over_frames_with_missing_estimates(generator):
    frames, count = 40, 3
    relative_truth = roma.random_rotmat(count, dtype=torch.float64, generator=generator)
    relative_truth[0] = torch.eye(3, dtype=torch.float64)
    # Each frame has its own (e.g. body-centred) world; relative rotations do not depend on it.
    frame_worlds = roma.random_rotmat(frames, dtype=torch.float64, generator=generator)
    reference = noisy_rotations(torch.eye(3, dtype=torch.float64), frames, 0.5, generator) @ frame_worlds
    world_to_camera = relative_truth.unsqueeze(0) @ reference.unsqueeze(1)
    world_to_camera = world_to_camera @ roma.rotvec_to_rotmat(
        math.radians(0.5) * torch.randn(frames, count, 3, generator=generator, dtype=torch.float64)
    )
    per_frame = relative_rotations(world_to_camera, reference=0)
    valid = torch.rand(frames, count, generator=generator) > 0.2
    per_frame[~valid] = float("nan")  # missing estimates may hold anything
    per_frame[:12, 2] = roma.random_rotmat(12, dtype=torch.float64, generator=generator)  # 30% gross failures
    averaged = average_relative_rotations(per_frame, valid)
    errors = roma.rotmat_geodesic_distance(averaged, relative_truth)
    assert math.degrees(errors.max()) < 1.0
    with pytest.raises(ValueError, match=r"cameras \[1\] have no valid frame"):
        average_relative_rotations(per_frame, valid & (torch.arange(count) != 1))
