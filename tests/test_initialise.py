"""Initialisation: IK from 3D points, per-view PnP of the body, the camera rig from many frames."""

from __future__ import annotations

import numpy as np
import roma
import torch

from holocap.fit.initialise import (_orientation_onto, body_poses_in_view, placement_from_view_poses,
                                    pose_from_3d_points, rig_from_view_poses)
from holocap.model.body_joints import body_joint_set
from holocap.model.sampling import random_params
from test_fit import look_at_cameras, surface_set


def test_inverse_kinematics_recovers_a_pose_from_centred_3d_points(model, generator):
    joints = body_joint_set()
    neutral = model.neutral_params(2)
    drawn = random_params(model, 2, generator, pose_std=0.15)
    truth = neutral.replace(body_pose=drawn.body_pose, global_orient=torch.tensor([[0.0, 1.0, 0.0], [0.2, 1.1, 0.0]]))
    with torch.no_grad():
        targets = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
    targets = targets + torch.tensor([0.3, -0.2, 1.0])  # a detector's origin is not ours
    estimate = pose_from_3d_points(model, joints, targets, torch.ones(targets.shape[:2]), neutral)
    with torch.no_grad():
        fitted = model(estimate, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
    centred = (fitted - fitted.mean(1, keepdim=True)) - (targets - targets.mean(1, keepdim=True))
    assert centred.norm(dim=-1).mean() < 0.01  # metres
    # Facing: the hip line turns with the body (what 3D joints alone determine).
    hips = [joints.index("left_hip"), joints.index("right_hip")]
    line = [p[:, hips[0]] - p[:, hips[1]] for p in (fitted, targets)]
    cosine = torch.nn.functional.cosine_similarity(*line, dim=-1)
    assert (cosine > np.cos(np.radians(3))).all()


def test_the_start_orientation_is_the_exact_rigid_registration(model, generator):
    # Turns of up to 3 rad (172°), the detector's 3D pose seen from behind.
    joints = body_joint_set()
    posed = random_params(model, 3, generator, pose_std=0.15)
    posed = posed.replace(global_orient=torch.zeros_like(posed.global_orient))
    turns = torch.tensor([[0.0, 3.0, 0.0], [2.5, 0.0, 1.0], [0.3, -2.0, 0.4]])
    with torch.no_grad():
        targets = model(posed.replace(global_orient=turns), landmark_sets=[joints],
                        vertices=False).landmarks["body_joints"] + torch.tensor([1.0, 0.5, 2.0])
    weights = torch.ones(targets.shape[:2])
    weights[2] = 0.0  # a frame with no target keeps its orientation
    start = posed.replace(global_orient=torch.full((3, 3), 0.1))
    found = _orientation_onto(model, joints, start, targets, weights)
    error = roma.rotmat_geodesic_distance(roma.rotvec_to_rotmat(found[:2].double()),
                                          roma.rotvec_to_rotmat(turns[:2].double()))
    assert error.max() < np.radians(0.05)
    assert torch.equal(found[2], start.global_orient[2])


def test_rig_and_placement_from_per_frame_pnp(model, generator):
    cameras = look_at_cameras([[0.0, 0.2, 3.0], [2.7, 0.5, 1.2], [-2.5, 0.1, -1.8]])
    frames = 6
    landmark_set = surface_set(model, 60)
    params = random_params(model, frames, generator, pose_std=0.1)
    body = params.replace(global_orient=torch.zeros_like(params.global_orient),
                          transl=torch.zeros_like(params.transl))
    with torch.no_grad():
        body_points = model(body, landmark_sets=[landmark_set], vertices=False).landmarks["surface"].double()
    # The body turns and walks in front of the rig; camera 0's frame is the reference.
    yaw = torch.linspace(0.0, 1.2, frames)
    R_body = roma.rotvec_to_rotmat(torch.stack([torch.zeros(frames), yaw, torch.zeros(frames)], 1)).double()
    t_body = torch.stack([torch.linspace(-0.3, 0.3, frames), torch.zeros(frames), torch.zeros(frames)], 1).double()
    world = body_points @ R_body.transpose(1, 2) + t_body[:, None]
    projection = cameras.project(world[:, None].expand(-1, 3, -1, -1))
    rng = np.random.default_rng(0)
    views = []
    for camera in range(3):
        pixels = projection.pixels[:, camera].numpy() + rng.normal(0, 0.5, (frames, 60, 2))
        visible = projection.depth[:, camera].numpy() > 0
        views.append(body_poses_in_view(body_points.numpy(), pixels, visible, cameras.K[camera].numpy()))
        assert views[-1].ok.all()
    # Solving some frames only gives the same poses there and none elsewhere.
    some = body_poses_in_view(body_points.numpy(), pixels, visible, cameras.K[2].numpy(), frames=np.array([1, 4]))
    assert np.flatnonzero(some.ok).tolist() == [1, 4]
    np.testing.assert_allclose(some.R[[1, 4]], views[2].R[[1, 4]], atol=1e-9)
    R, t, support = rig_from_view_poses(views, reference=0)
    truth_R = cameras.R @ cameras.R[0].T
    truth_t = cameras.t - (truth_R @ cameras.t[0][:, None])[..., 0]
    angle = roma.rotmat_geodesic_distance(torch.as_tensor(R), truth_R)
    assert (support == frames).all()
    assert angle.max() < np.radians(1.0)
    assert np.abs(t - truth_t.numpy()).max() < 0.03
    global_orient, transl = placement_from_view_poses(views[0])
    expected = cameras.R[0] @ R_body
    assert roma.rotmat_geodesic_distance(roma.rotvec_to_rotmat(global_orient.double()), expected).max() < 0.02


def test_triangulation_drops_a_wrong_view_and_placement_moves_the_body_onto_the_points(model, generator):
    from holocap.camera import triangulate_tracks
    from holocap.fit.initialise import placement_on_points

    cameras = look_at_cameras([[0.0, 0.2, 3.0], [2.7, 0.5, 1.2], [-2.5, 0.1, -1.8], [0.3, 1.5, -3.0]])
    joints = body_joint_set()
    frames = 3
    truth = random_params(model, frames, generator, pose_std=0.1).replace(
        global_orient=torch.tensor([[0.0, 2.5, 0.0]]).repeat(frames, 1),
        transl=torch.tensor([[0.2, 0.0, -0.1]]).repeat(frames, 1))
    with torch.no_grad():
        points = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
    pixels = cameras.project(points[:, None].expand(-1, 4, -1, -1)).pixels.numpy()  # (F, C, L, 2)
    pixels = pixels + np.random.default_rng(0).normal(0, 0.5, pixels.shape)
    pixels[:, 3] += 80.0  # one view found someone else
    tracks = np.swapaxes(pixels, 1, 2).reshape(-1, 4, 2)
    visible, sigma = np.ones(tracks.shape[:2], bool), np.full(tracks.shape[:2], 1.0)
    found, accepted, used = triangulate_tracks(cameras, tracks, visible, sigma)
    assert accepted.all() and not used[:, 3].any() and used[:, :3].all()
    assert np.abs(found - points.reshape(-1, 3).numpy()).max() < 0.01  # metres
    # Kept, the wrong view moves every point (what the fit's start would otherwise inherit).
    kept, _, _ = triangulate_tracks(cameras, tracks, visible, sigma, max_normalised_error=1e6)
    assert np.linalg.norm(kept - points.reshape(-1, 3).numpy(), axis=-1).mean() > 0.02

    # A start turned the wrong way round (a view seen from behind, read as facing it) and 1 m off.
    start = truth.replace(global_orient=torch.tensor([[0.0, 2.5 - np.pi, 0.0]]).repeat(frames, 1),
                          transl=torch.tensor([[1.2, 0.3, -0.1]]).repeat(frames, 1))
    placement = placement_on_points(model, joints, start, found.reshape(frames, -1, 3),
                                    accepted.reshape(frames, -1))
    assert placement.placed.all()
    with torch.no_grad():
        placed = model(placement.params, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
    assert (placed.double() - points).norm(dim=-1).mean() < 0.01
    torch.testing.assert_close(placement.params.body_shape, start.body_shape)
