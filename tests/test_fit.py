"""The staged fit recovers a known person and known cameras from exact synthetic projections."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch

from holocap.camera import Cameras, default_intrinsics
from holocap.fit.energies import detector_pose_energy, landmark_energy, landmark_spread, temporal_energy
from holocap.fit.solver import FitWeights, SequenceFit, Stage, default_stages
from holocap.model import LandmarkSet
from holocap.model.body_joints import body_joint_set
from holocap.model.sampling import random_params
from holocap.observe import Observations


def look_at_cameras(centers: list[list[float]], target=(0.0, 0.0, 0.0), size=(640, 960)) -> Cameras:
    """OpenCV cameras at ``centers`` looking at ``target`` with the world's y axis up in the image."""
    rotations, translations = [], []
    for center in centers:
        center = torch.tensor(center, dtype=torch.float64)
        forward = torch.tensor(target, dtype=torch.float64) - center
        forward = forward / forward.norm()
        right = torch.linalg.cross(forward, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
        right = right / right.norm()
        down = torch.linalg.cross(forward, right)
        rotation = torch.stack([right, down, forward])
        rotations.append(rotation)
        translations.append(-rotation @ center)
    count = len(centers)
    K = default_intrinsics(*size).expand(count, 3, 3).clone()
    return Cameras(names=[f"cam{i}" for i in range(count)], K=K, dist=torch.zeros(count, 4, dtype=torch.float64),
                   R=torch.stack(rotations), t=torch.stack(translations),
                   image_size=torch.tensor([size] * count))


def surface_set(model, count=80, seed=0) -> LandmarkSet:
    rng = np.random.default_rng(seed)
    indices = rng.choice(model.num_vertices, size=(count, 1), replace=False)
    return LandmarkSet("surface", tuple(f"s{i}" for i in range(count)), indices, np.ones((count, 1)),
                       model.num_vertices)


def synthetic_observations(model, truth, cameras, landmark_sets, noise_px, generator) -> Observations:
    with torch.no_grad():
        output = model(truth, landmark_sets=landmark_sets, vertices=False)
        points = torch.cat([output.landmarks[s.name] for s in landmark_sets], dim=1)
        projection = cameras.to(dtype=points.dtype).project(points[:, None].expand(-1, len(cameras), -1, -1))
    pixels = projection.pixels + noise_px * torch.randn(projection.pixels.shape, generator=generator)
    frames, count = points.shape[0], len(cameras)
    return Observations(camera_names=cameras.names, landmark_sets=[(s.name, len(s)) for s in landmark_sets],
                        mean=pixels.numpy(), sigma=np.full(projection.depth.shape, max(noise_px, 0.5)),
                        visible=np.ones(projection.depth.shape, dtype=bool),
                        timestamps=np.tile(np.arange(frames)[:, None] / 30.0, (1, count)))


def body_joint_error(model, estimate, truth) -> float:
    joints = body_joint_set()
    with torch.no_grad():
        a = model(estimate, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
        b = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
    return float((a - b).norm(dim=-1).mean())


def small_pose_prior(params):
    return 1e-2 * (params.body_pose.square().sum() + params.left_hand_pose.square().sum()
                   + params.right_hand_pose.square().sum() + params.tongue.square().sum()
                   + params.eye_pose.square().sum())


def test_landmark_energy_is_zero_at_the_truth_and_ignores_invisible(model, generator):
    cameras = look_at_cameras([[0.0, 0.3, 3.0], [2.5, 0.5, 1.5]])
    truth = random_params(model, 2, generator, pose_std=0.1).replace(
        transl=torch.zeros(2, 3), global_orient=torch.zeros(2, 3))
    sets = [body_joint_set()]
    observations = synthetic_observations(model, truth, cameras, sets, 0.0, generator)
    K, R, t, dist = (getattr(cameras, name).float() for name in ("K", "R", "t", "dist"))
    points = model(truth, landmark_sets=sets, vertices=False).landmarks["body_joints"]
    mean, sigma = torch.as_tensor(observations.mean), torch.as_tensor(observations.sigma)
    visible = torch.as_tensor(observations.visible)
    assert landmark_energy(points, K, R, t, dist, mean, sigma, visible) < 1e-3
    shifted = mean + 10.0
    full = landmark_energy(points, K, R, t, dist, shifted, sigma, visible)
    assert full == pytest.approx(0.5 * (10.0 * 2 ** 0.5 / 0.5) ** 2 * visible.sum().item(), rel=1e-3)
    hidden = visible.clone()
    hidden[:, 1] = False
    assert landmark_energy(points, K, R, t, dist, shifted, sigma, hidden) == pytest.approx(full.item() / 2, rel=1e-3)
    # Unseen landmarks may hold NaN (as Observations allow): energy and gradients stay finite.
    blurred = shifted.clone()
    blurred[~hidden] = float("nan")
    sigma_nan = sigma.clone()
    sigma_nan[~hidden] = float("nan")
    moving = points.detach().clone().requires_grad_(True)
    energy = landmark_energy(moving, K, R, t, dist, blurred, sigma_nan, hidden)
    energy.backward()
    assert torch.isfinite(energy) and torch.isfinite(moving.grad).all() and moving.grad.abs().sum() > 0


def test_multiview_fit_recovers_pose_and_shape(model, generator):
    cameras = look_at_cameras([[0.0, 0.2, 3.0], [2.6, 0.4, 1.5], [-2.6, 0.3, 1.5]])
    # Body pose and shape differ from the start; the groups this test does not fit are neutral.
    neutral = model.neutral_params(2)
    drawn = random_params(model, 2, generator, pose_std=0.12)
    truth = neutral.replace(body_shape=drawn.body_shape, body_pose=drawn.body_pose,
                            transl=torch.tensor([[0.0, 0.0, 0.0], [0.02, 0.0, 0.01]]),
                            global_orient=torch.tensor([[0.0, 0.3, 0.0], [0.0, 0.32, 0.0]]))
    sets = [body_joint_set(), surface_set(model)]
    observations = synthetic_observations(model, truth, cameras, sets, 0.5, generator)
    start = neutral.replace(
        global_orient=truth.global_orient + 0.1, transl=truth.transl + torch.tensor([0.05, -0.03, 0.04]),
        body_pose=truth.body_pose + 0.05 * torch.randn(truth.body_pose.shape, generator=generator))
    fit = SequenceFit(model, sets, observations, cameras, start, priors={"pose": small_pose_prior},
                      weights=FitWeights(temporal=0.0))
    before = body_joint_error(model, start, truth)
    reports = fit.run([Stage("placement", ("global_orient", "transl"), 20),
                       Stage("body", ("global_orient", "transl", "body_pose", "body_shape"), 150)])
    after = body_joint_error(model, fit.params(), truth)
    assert reports[-1].energy_after < reports[0].energy_before
    assert after < 0.25 * before and after < 0.015, (before, after)


def test_single_view_focal_refinement_recovers_a_wrong_focal(model, generator):
    truth_cameras = look_at_cameras([[0.6, 0.2, 1.8]])  # near enough for perspective to fix the focal
    truth = model.neutral_params(1)
    sets = [body_joint_set(), surface_set(model, 150)]
    observations = synthetic_observations(model, truth, truth_cameras, sets, 0.0, generator)
    wrong_K = truth_cameras.K.clone()
    wrong_K[:, 0, 0] *= 1.1
    wrong_K[:, 1, 1] *= 1.1
    wrong = Cameras(names=truth_cameras.names, K=wrong_K,
                    dist=truth_cameras.dist, R=truth_cameras.R, t=truth_cameras.t,
                    image_size=truth_cameras.image_size)
    fit = SequenceFit(model, sets, observations, wrong, truth, weights=FitWeights(temporal=0.0, camera_drift=0.0))
    stages = default_stages(1, iterations=20)
    fit.run([stages[0], Stage("cameras", ("camera_log_focal",) + stages[0].variables, 150)])
    focal = float(fit.cameras().K[0, 0, 0])
    assert focal == pytest.approx(float(truth_cameras.K[0, 0, 0]), rel=0.01)


def test_mismatched_inputs_are_refused(model, generator):
    cameras = look_at_cameras([[0.0, 0.2, 3.0]])
    truth = model.neutral_params(1)
    observations = synthetic_observations(model, truth, cameras, [body_joint_set()], 0.0, generator)
    with pytest.raises(ValueError, match="has 80 points"):
        SequenceFit(model, [surface_set(model)], observations, cameras, truth)
    renamed = Cameras(names=["other"], K=cameras.K, dist=cameras.dist, R=cameras.R, t=cameras.t,
                      image_size=cameras.image_size)
    with pytest.raises(ValueError, match="do not match"):
        SequenceFit(model, [body_joint_set()], observations, renamed, truth)


def test_the_temporal_energy_leaves_steady_motion_free_and_charges_jitter():
    generator = torch.Generator().manual_seed(1)
    start, velocity = torch.randn(1, 30, 3, generator=generator, dtype=torch.float64), torch.randn(30, 3, dtype=torch.float64)
    steady = start + torch.arange(6, dtype=torch.float64)[:, None, None] * velocity  # a walk at constant speed
    assert temporal_energy(steady) == pytest.approx(0.0, abs=1e-20)
    jitter = 0.01 * torch.randn(steady.shape, generator=generator, dtype=torch.float64)
    # Independent noise of σ per frame: each second difference has variance 6σ² per axis.
    expected = 6 * 0.01 ** 2 * 4 * 30 * 3
    assert temporal_energy(steady + jitter) == pytest.approx(expected, rel=0.25)
    assert temporal_energy(steady[:2] + jitter[:2]) == 0  # two frames have no acceleration


def test_the_size_relative_temporal_energy_cannot_be_lowered_by_shrinking_the_body():
    points = torch.randn(5, 30, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    reference = landmark_spread(points)
    shrunk = 0.4 * points  # the same motion, by a body 0.4 times the size
    assert temporal_energy(shrunk) == pytest.approx(0.16 * temporal_energy(points).item())  # plain: it falls
    assert temporal_energy(shrunk, reference) == pytest.approx(temporal_energy(points, reference).item())
    assert temporal_energy(points, reference) == pytest.approx(temporal_energy(points).item())  # at the start
    assert temporal_energy(points[:1], reference) == 0


def test_the_detector_pose_energy_sees_articulation_only():
    generator = torch.Generator().manual_seed(1)
    points = torch.randn(3, 12, 3, dtype=torch.float64, generator=generator)
    # Two views' targets: the same pose turned, moved and scaled differently (camera axes, wrong size).
    turns = roma.random_rotmat(2, dtype=torch.float64)
    targets = torch.stack([0.8 * points @ turns[0].T + 1.0, 1.3 * points @ turns[1].T - 2.0], dim=1)
    weights = torch.ones(3, 2, 12, dtype=torch.float64)
    assert detector_pose_energy(points, targets, weights) == pytest.approx(0.0, abs=1e-12)
    bent = points.clone()
    bent[:, :3] += 0.3  # three points move: the articulation changes
    energy = detector_pose_energy(bent, targets, weights)
    assert energy > 0.01
    # Shrinking, turning or moving the model changes nothing: it is aligned onto the targets.
    moved = 0.5 * bent @ roma.random_rotmat(dtype=torch.float64).T + 3.0
    assert detector_pose_energy(moved, targets, weights) == pytest.approx(energy.item())
    # A view with fewer than 4 weighted points in a frame is skipped; the energy is differentiable.
    weights[0, 0, 3:] = 0.0
    bent.requires_grad_(True)
    partial = detector_pose_energy(bent, targets, weights)
    partial.backward()
    assert partial < energy and torch.isfinite(bent.grad).all()


def test_the_eyelid_energy_pushes_a_lid_out_of_the_eyeball(model):
    from holocap.fit.energies import eyelid_energy
    from holocap.model.eyes import eye_contact

    contact = eye_contact(model)
    start = torch.zeros(1, len(model.expression_labels))
    start[0, [model.expression_labels.index(name) for name in
              ("eyeBlinkLeft", "eyeSquintLeft", "cheekSquintLeft", "browDownLeft")]] = 1.0
    expression = start.clone().requires_grad_(True)
    allowance = torch.as_tensor(contact.allowance)
    params = model.neutral_params(1)

    def energy():
        output = model(params.replace(expression=expression), landmark_sets=[contact.eyeballs, contact.eyelids],
                       vertices=False, validate=False)  # the fit's expression barrier is left out here
        return 1e6 * eyelid_energy(contact.penetration(output.landmarks["eyeballs"], output.landmarks["eyelids"]),
                                   allowance)

    before = float(energy())
    assert before > 1e-2  # 49 lid vertices up to 0.4 mm beyond their allowance
    optimizer = torch.optim.LBFGS([expression], max_iter=20, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        value = energy()
        value.backward()
        return value

    optimizer.step(closure)
    assert float(energy()) < 0.01 * before
    # It moves the expressions that push the lid in, by a little: the lid leaves the eyeball, the
    # face keeps its expression.
    assert (expression.detach() - start).abs().max() < 0.5


def test_a_misreading_moves_one_views_crop_rigidly_in_its_camera_axes():
    from holocap.fit.energies import misread_energy, misread_points

    generator = torch.Generator().manual_seed(3)
    points = torch.randn(2, 10, 3, dtype=torch.float64, generator=generator)
    R = roma.random_rotmat(3, dtype=torch.float64, generator=generator)
    crop = slice(4, 9)
    misread = torch.zeros(2, 3, 6, dtype=torch.float64)
    assert torch.allclose(misread_points(points, crop, misread, R), points[:, None].expand(2, 3, 10, 3))
    assert misread_energy(misread, 0.1, 0.02) == 0
    misread[1, 2] = torch.tensor([0.0, 0.0, 0.3, 0.01, -0.02, 0.05], dtype=torch.float64)
    seen = misread_points(points, crop, misread, R)
    untouched = torch.ones(2, 3, 10, dtype=torch.bool)
    untouched[1, 2, crop] = False
    assert torch.allclose(seen[untouched], points[:, None].expand(2, 3, 10, 3)[untouched])
    # In view 2's axes the crop turned 0.3 rad about the camera's z axis about its centroid, then moved by τ.
    before = (points[1, crop] - points[1, crop].mean(0)) @ R[2].T
    after = (seen[1, 2, crop] - points[1, crop].mean(0)) @ R[2].T
    expected = before @ roma.rotvec_to_rotmat(misread[1, 2, :3]).T + misread[1, 2, 3:]
    assert torch.allclose(after, expected, atol=1e-12)
    assert misread_energy(misread, 0.1, 0.02) == pytest.approx(0.5 * (0.3 ** 2 / 0.1 ** 2 + 0.003 / 0.02 ** 2))


def test_the_face_crops_misreading_is_taken_up_instead_of_turning_the_head(model, generator):
    """One view's face points, read 8° turned as a crop detector misreads a head, with σ as small as
    the face mesh's: counted independently they drag the head after them; the misreading nuisance
    takes the turn up and leaves the head where the body's points put it."""
    cameras = look_at_cameras([[0.0, 0.3, 3.0], [2.6, 0.4, 1.5]])
    truth = model.neutral_params(1)
    joints = body_joint_set()
    with torch.no_grad():
        rest = model(truth, landmark_sets=[joints]).vertices[0]
        head = model(truth, landmark_sets=[joints]).landmarks["body_joints"][0, joints.index("head")]
    front = torch.nonzero((rest[:, 1] > head[1] - 0.05) & (rest[:, 2] > head[2] + 0.05))[:, 0]
    rows = front[torch.randperm(len(front), generator=generator)[:60]].numpy()[:, None]
    face = LandmarkSet("test_face", tuple(f"f{i}" for i in range(60)), rows, np.ones((60, 1)), model.num_vertices)
    observations = synthetic_observations(model, truth, cameras, [joints, face], 0.0, generator)
    with torch.no_grad():  # view 0 reads the face turned 8° about the camera's vertical axis
        points = model(truth, landmark_sets=[face], vertices=False).landmarks["test_face"][0].double()
        R, t = cameras.R[0], cameras.t[0]
        camera_points = points @ R.T + t
        centre = camera_points.mean(0)
        turned = (camera_points - centre) @ roma.rotvec_to_rotmat(torch.tensor([0.0, 0.14, 0.0])).double().T + centre
        pixels = turned @ cameras.K[0].T
    mean, sigma = observations.mean.copy(), observations.sigma.copy()
    mean[0, 0, len(joints):] = (pixels[:, :2] / pixels[:, 2:]).numpy()
    sigma[:, :, : len(joints)] = 3.0  # the body's points are coarse, the face mesh's fine
    observations = Observations(camera_names=observations.camera_names, landmark_sets=observations.landmark_sets,
                                mean=mean, sigma=sigma, visible=observations.visible, timestamps=observations.timestamps)
    errors = {}
    for name, degrees in (("independent", None), ("misread", 5.0)):
        fit = SequenceFit(model, [joints, face], observations, cameras, truth, priors={"pose": small_pose_prior},
                          weights=FitWeights(temporal=0.0, face_sigma_scale=1.0, face_misread_deg=degrees,
                                             robust_scale=None))
        fit.run([Stage("body", ("global_orient", "transl", "body_pose", "face_misread"), 60)])
        with torch.no_grad():
            fitted = model(fit.params(), landmark_sets=[joints], vertices=False).landmarks["body_joints"]
        errors[name] = float((fitted[0, joints.index("head")] - head).norm())
    assert errors["misread"] < 0.4 * errors["independent"], errors  # 2.9 against 0.84 mm when written
