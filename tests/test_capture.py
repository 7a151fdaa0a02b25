"""Calibration-free capture on exact synthetic detections: cameras, body, world, files."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import roma
import torch

from holocap.camera import default_intrinsics, umeyama
from holocap.fit.capture import Capture, CaptureError, CaptureOptions, fit_observations, window_spans
from holocap.fit.solver import FitWeights
from holocap.model.body_joints import body_joint_set
from holocap.model.sampling import random_params
from holocap.observe import Observations
from test_fit import look_at_cameras, surface_set


def synthetic_capture_problem(model, generator, frames=4, noise_px=0.5, focal_scale=1.0):
    """Three cameras around a person on a floor at y = 0, detections with a 3D world pose; lenses
    ``focal_scale`` × the field-of-view prior's focal length."""
    cameras = look_at_cameras([[0.0, 1.0, 3.2], [2.8, 1.2, 1.3], [-2.6, 0.9, 1.6]], target=(0.0, 0.9, 0.0))
    cameras.K[:, :2, :2] *= focal_scale
    neutral = model.neutral_params(frames)
    # A smooth motion: one random pose, drifting a little from frame to frame.
    drawn = random_params(model, 2, generator, pose_std=0.1)
    blend = torch.linspace(0.0, 1.0, frames)[:, None, None] * 0.3
    body_pose = (1 - blend) * drawn.body_pose[0] + blend * drawn.body_pose[1]
    truth = neutral.replace(body_pose=body_pose, global_orient=torch.tensor([[0.0, 0.4, 0.0]]).repeat(frames, 1),
                            transl=torch.stack([torch.linspace(0, 0.1, frames), torch.full((frames,), 0.9),
                                                torch.zeros(frames)], 1))
    joints, surface = body_joint_set(), surface_set(model, 120)
    with torch.no_grad():
        output = model(truth, landmark_sets=[joints, surface], vertices=False)
    points = torch.cat([output.landmarks["body_joints"], output.landmarks["surface"]], 1).double()
    projection = cameras.project(points[:, None].expand(-1, 3, -1, -1))
    rng = np.random.default_rng(0)
    pixels = projection.pixels.numpy() + rng.normal(0, noise_px, projection.pixels.shape)
    body = output.landmarks["body_joints"].double()
    hip_centred = body - body[:, [0]]
    world_pose = torch.einsum("cij,flj->fcli", cameras.R, hip_centred).numpy()  # camera axes, like MediaPipe's
    observations = Observations(
        camera_names=cameras.names, landmark_sets=[("body_joints", 22), ("surface", 120)], mean=pixels,
        sigma=np.full(projection.depth.shape, 1.0), visible=projection.depth.numpy() > 0,
        timestamps=np.tile(np.arange(frames)[:, None] / 30.0, (1, 3)), detector="synthetic",
        world_pose=world_pose, world_pose_labels=list(joints.labels))
    return observations, cameras, truth, [joints, surface]


def test_capture_recovers_cameras_and_body_up_to_similarity(model, generator, tmp_path):
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator)
    sizes = cameras.image_size.numpy()
    capture = fit_observations(model, observations, sizes, landmark_sets=sets,
                               options=CaptureOptions(iterations=25, estimate_time_offsets=False))
    joints = body_joint_set()
    with torch.no_grad():
        estimate = model(capture.params, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
        expected = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
    scale, rotation, translation = umeyama(estimate.reshape(-1, 3).double(), expected.reshape(-1, 3).double())
    aligned = scale * estimate.reshape(-1, 3).double() @ rotation.T + translation
    mpjpe = (aligned - expected.reshape(-1, 3)).norm(dim=-1).mean()
    assert mpjpe < 0.01, mpjpe  # measured 3 mm: exact detections, 0.5 px noise
    # Camera orientations relative to the reference agree with the truth.
    reference = cameras.names.index(capture.summary["reference_camera"])
    found = capture.cameras.R.double() @ capture.cameras.R[reference].double().T
    true = cameras.R @ cameras.R[reference].T
    assert roma.rotmat_geodesic_distance(found, true).max() < np.radians(2.0)
    # World: y up, feet on the floor.
    assert capture.summary["world"]["up_from"] in ("floor contacts", "body up axis")
    with torch.no_grad():
        vertices = model(capture.params).vertices
    assert abs(float(vertices[..., 1].min())) < 0.05
    assert np.nanmedian(capture.reprojection_error_px) < 3.0
    assert (capture.frame_confidence > 0.8).all() and capture.summary["unreliable_frames"] == []
    capture.save(tmp_path / "out")
    loaded = Capture.load(tmp_path / "out")
    torch.testing.assert_close(loaded.params.body_pose, capture.params.body_pose)
    assert loaded.cameras.names == capture.cameras.names
    assert (tmp_path / "out" / "summary.json").exists()


def test_known_intrinsics_are_kept_and_the_ablation_switches(model, generator):
    # Lenses 1.4x longer than the field-of-view prior assumes, given to the capture as known.
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=3, focal_scale=1.4)
    sizes, K = cameras.image_size.numpy(), cameras.K.double().numpy()
    options = CaptureOptions(iterations=15, estimate_time_offsets=False, intrinsics=K)
    capture = fit_observations(model, observations, sizes, landmark_sets=sets, options=options)
    np.testing.assert_allclose(capture.cameras.K.double().numpy(), K, rtol=1e-6)
    reference = cameras.names.index(capture.summary["reference_camera"])
    found = capture.cameras.R.double() @ capture.cameras.R[reference].double().T
    assert roma.rotmat_geodesic_distance(found, cameras.R @ cameras.R[reference].T).max() < np.radians(2.0)
    assert np.nanmedian(capture.reprojection_error_px) < 3.0
    with pytest.raises(CaptureError, match="intrinsics: expected one 3x3 matrix per view"):
        fit_observations(model, observations, sizes, landmark_sets=sets,
                         options=CaptureOptions(intrinsics=K[:2], estimate_time_offsets=False))
    # The ablations: no optimisation keeps the initialisation; without the detector's 3D pose it is neutral.
    initial = fit_observations(model, observations, sizes, landmark_sets=sets,
                               options=CaptureOptions(optimise=False, estimate_time_offsets=False))
    assert initial.summary["stages"] == [] and initial.params.body_pose.abs().max() > 0.05
    neutral = fit_observations(model, observations, sizes, landmark_sets=sets,
                               options=CaptureOptions(optimise=False, initialise_from_detector=False,
                                                      estimate_time_offsets=False))
    assert neutral.params.body_pose.abs().max() == 0.0


def test_same_lens_rigs_get_their_common_field_of_view(model, generator):
    # Three alike lenses, 25% longer than the field-of-view prior assumes.
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=4, focal_scale=1.25)
    sizes = cameras.image_size.numpy()
    prior = default_intrinsics(*sizes[0])[0, 0]
    found = {}
    for same_lens in (False, True):
        options = CaptureOptions(optimise=False, estimate_time_offsets=False, same_lens=same_lens)
        capture = fit_observations(model, observations, sizes, landmark_sets=sets, options=options)
        found[same_lens] = capture.cameras.K[:, 0, 0].double()
    torch.testing.assert_close(found[False], torch.full((3,), float(prior), dtype=torch.float64))
    np.testing.assert_allclose(found[True].numpy(), cameras.K[:, 0, 0].numpy(), rtol=0.03)


def test_known_fields_of_view_give_each_camera_its_lens_and_bad_ones_are_refused(model, generator):
    # Three lenses 1.3x longer than the prior assumes: their true long-side fields of view, given.
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=3, focal_scale=1.3)
    sizes = cameras.image_size.numpy()
    fields = [float(np.degrees(2 * np.arctan(0.5 * max(w, h) / float(cameras.K[c, 0, 0]))))
              for c, (w, h) in enumerate(sizes)]
    options = CaptureOptions(optimise=False, estimate_time_offsets=False, fov_deg=tuple(fields))
    capture = fit_observations(model, observations, sizes, landmark_sets=sets, options=options)
    np.testing.assert_allclose(capture.cameras.K.double().numpy(), cameras.K.double().numpy(), rtol=1e-6)
    one = fit_observations(model, observations, sizes, landmark_sets=sets,
                           options=replace(options, fov_deg=(fields[0],)))
    torch.testing.assert_close(one.cameras.K[:, 0, 0].double(), cameras.K[:, 0, 0].double()[:1].expand(3),
                               rtol=1e-6, atol=0.0)  # the test rig's cameras share one image size and lens
    refusals = (((50.0, 60.0), "one per view \\(3\\), got 2"), ((200.0,), "between 0 and 180 degrees, got 200.0"))
    for fov, message in refusals:
        with pytest.raises(CaptureError, match=message):
            fit_observations(model, observations, sizes, landmark_sets=sets, options=replace(options, fov_deg=fov))
    with pytest.raises(CaptureError, match="only one of them"):
        fit_observations(model, observations, sizes, landmark_sets=sets,
                         options=replace(options, intrinsics=cameras.K.double().numpy()))


def test_a_known_calibration_is_kept_and_gives_the_metric_body(model, generator):
    # Lenses 1.4x off the field-of-view prior: only the calibration can know them.
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=3, focal_scale=1.4)
    sizes = cameras.image_size.numpy()
    capture = fit_observations(model, observations, sizes, landmark_sets=sets,
                               options=CaptureOptions(iterations=15, estimate_time_offsets=False, cameras=cameras))
    assert capture.cameras.names == cameras.names
    np.testing.assert_allclose(capture.cameras.K.double().numpy(), cameras.K.numpy(), rtol=1e-6)
    # The world moved (y up, floor at 0), the rig did not: relative poses and baselines are the calibration's.
    found = capture.cameras.R.double() @ capture.cameras.R[0].double().T
    assert roma.rotmat_geodesic_distance(found, cameras.R @ cameras.R[0].T).max() < np.radians(0.01)
    np.testing.assert_allclose(torch.cdist(capture.cameras.centers.double(), capture.cameras.centers.double()),
                               torch.cdist(cameras.centers, cameras.centers), atol=1e-4)
    # No similarity to fit: the cameras fix the scale, so the body's joints are metric.
    joints = body_joint_set()
    with torch.no_grad():
        estimate = model(capture.params, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
        expected = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
    in_camera = estimate @ capture.cameras.R.double()[0].T + capture.cameras.t.double()[0]
    true_in_camera = expected @ cameras.R[0].T + cameras.t[0]
    assert (in_camera - true_in_camera).norm(dim=-1).mean() < 0.01  # measured 4 mm: exact detections, the true lenses
    with pytest.raises(CaptureError, match="are not named as the views"):
        fit_observations(model, observations, sizes, landmark_sets=sets,
                         options=CaptureOptions(cameras=replace(cameras.select([0, 1]), names=["a", "b"]),
                                                estimate_time_offsets=False))


def test_a_camera_that_never_sees_the_person_is_dropped_and_no_person_is_an_error(model, generator):
    observations, cameras, _, sets = synthetic_capture_problem(model, generator, frames=3)
    visible = observations.visible.copy()
    visible[:, 2] = False
    visible[1] = False  # nobody seen in frame 1: filled from its neighbours, and flagged
    blind = Observations(observations.camera_names, observations.landmark_sets, observations.mean,
                         observations.sigma, visible, observations.timestamps, world_pose=observations.world_pose,
                         world_pose_labels=observations.world_pose_labels)
    with pytest.warns(UserWarning, match="'cam2' never sees the person"):
        capture = fit_observations(model, blind, cameras.image_size.numpy(), landmark_sets=sets,
                                   options=CaptureOptions(iterations=5, estimate_time_offsets=False))
    assert capture.cameras.names == ["cam0", "cam1"]
    assert capture.frame_confidence[1] == 0.0 and 1 in capture.summary["unreliable_frames"]
    assert capture.frame_confidence[0] > 0.5 and np.isnan(capture.reprojection_error_px[1]).all()
    nobody = Observations(observations.camera_names, observations.landmark_sets, observations.mean,
                          observations.sigma, np.zeros_like(visible), observations.timestamps)
    with pytest.raises(CaptureError, match="no person"):
        fit_observations(model, nobody, cameras.image_size.numpy(), landmark_sets=sets)


def test_window_spans_cover_the_sequence_with_the_overlap():
    assert window_spans(10, 6, 2) == [(0, 6), (4, 10)]
    assert window_spans(11, 4, 1) == [(0, 4), (3, 7), (6, 10), (9, 11)]
    assert window_spans(5, 8, 2) == [(0, 5)]
    with pytest.raises(ValueError, match="overlap must be in"):
        window_spans(10, 4, 4)


def test_a_long_capture_in_windows_matches_the_truth_and_joins_smoothly(model, generator):
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=10)
    options = CaptureOptions(iterations=20, estimate_time_offsets=False, window=6, overlap=2)
    capture = fit_observations(model, observations, cameras.image_size.numpy(), landmark_sets=sets, options=options)
    assert [w["frames"] for w in capture.summary["windows"]] == [[0, 6], [4, 10]]
    joints = body_joint_set()
    with torch.no_grad():
        estimate = model(capture.params, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
        expected = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
    scale, rotation, translation = umeyama(estimate.reshape(-1, 3), expected.reshape(-1, 3))
    aligned = (scale * estimate.reshape(-1, 3) @ rotation.T + translation).reshape(estimate.shape)
    per_frame = (aligned - expected).norm(dim=-1).mean(dim=-1)
    assert per_frame.max() < 0.015, per_frame  # every frame, the cross-faded ones (4, 5) included
    # The joins are as smooth as the motion: no jump between frames larger than the truth's.
    assert (aligned[1:] - aligned[:-1]).norm(dim=-1).max() < (expected[1:] - expected[:-1]).norm(dim=-1).max() + 0.01
    assert np.nanmedian(capture.reprojection_error_px) < 3.0
    with pytest.raises(CaptureError, match="window overlap must be in"):
        fit_observations(model, observations, cameras.image_size.numpy(), landmark_sets=sets,
                         options=CaptureOptions(window=4, overlap=4))


def test_time_offsets_are_applied_only_where_the_geometry_agrees(model, generator, monkeypatch):
    import holocap.fit.capture as capture_module

    observations, cameras, _, sets = synthetic_capture_problem(model, generator, frames=12)
    fps, sizes = 30.0, cameras.image_size.numpy()
    # cam1 started 2 frames late: its frame g shows what the others show at g - 2.
    late = observations.mean.copy()
    late[2:, 1], late[:2, 1] = observations.mean[:-2, 1], np.nan
    seen = observations.visible.copy()
    seen[2:, 1], seen[:2, 1] = observations.visible[:-2, 1], False
    lagging = Observations(observations.camera_names, observations.landmark_sets, late, observations.sigma, seen,
                           observations.timestamps, world_pose=observations.world_pose,
                           world_pose_labels=observations.world_pose_labels)
    options = CaptureOptions(iterations=5, fps=fps)
    true_offsets = np.array([0.0, -2.0 / fps, 0.0])
    monkeypatch.setattr(capture_module, "estimate_time_offsets", lambda *args, **kwargs: (true_offsets, np.ones(3)))
    capture = fit_observations(model, lagging, sizes, landmark_sets=sets, options=options)
    assert capture.summary["time_offsets_s"]["cam1"] == pytest.approx(-2.0 / fps)
    np.testing.assert_allclose(capture.cameras.time_offset.numpy(), true_offsets, atol=1e-6)
    # The same offset claimed for the synchronised cameras is refused, with a warning.
    with pytest.warns(UserWarning, match="disagree with the cameras' geometry"):
        capture = fit_observations(model, observations, sizes, landmark_sets=sets, options=options)
    assert set(capture.summary["time_offsets_s"].values()) == {0.0}


def test_the_detector_3d_pose_holds_the_articulation_of_a_single_view_only(model, generator):
    # 6 px of detection noise: one view lets the fit bend the limbs along its rays to follow it,
    # the detector's (here exact) 3D pose holds them. Over three motions, since on one the gap is
    # within reach of the fit's chaos: the held / free error ratio of one motion ranged 0.70-0.91
    # over 7 motions fitted with two PnP solvers (mean 0.80), and the solver alone moved one from
    # 0.87 to 0.91 (a scratch scan).
    joints = body_joint_set()

    def single_view(observations, sizes, expected, weight: float):
        options = CaptureOptions(iterations=15, estimate_time_offsets=False, weights=FitWeights(detector_pose=weight))
        capture = fit_observations(model, observations.select_cameras([0]), sizes[:1], landmark_sets=sets,
                                   options=options)
        with torch.no_grad():
            estimate = model(capture.params, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
        errors = []
        for found, true in zip(estimate, expected):
            scale, rotation, translation = umeyama(found, true)
            errors.append(float((scale * found @ rotation.T + translation - true).norm(dim=-1).mean()))
        return capture, float(np.mean(errors))

    held_errors, free_errors = [], []
    for _ in range(3):
        observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=3, noise_px=6.0)
        sizes = cameras.image_size.numpy()
        with torch.no_grad():
            expected = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
        held, held_error = single_view(observations, sizes, expected, 1.0e3)
        _, free_error = single_view(observations, sizes, expected, 0.0)
        assert all("detector_pose" in stage["terms"] for stage in held.summary["stages"])
        held_errors.append(held_error)
        free_errors.append(free_error)
    assert np.mean(held_errors) < 0.9 * np.mean(free_errors), (held_errors, free_errors)
    multi = fit_observations(model, observations, sizes, landmark_sets=sets,
                             options=CaptureOptions(iterations=15, estimate_time_offsets=False))
    assert all("detector_pose" not in stage["terms"] for stage in multi.summary["stages"])


def test_a_confident_wrong_frame_is_filled_from_its_neighbours(model, generator):
    # One view, 8 frames; in frame 4 the detections of the whole skeleton jump 80 px to the side
    # with their usual σ (1 px). The consistency check flags the frame and leaves it out, so its
    # body stays on its neighbours' track (scratch: 7 mm off it); without the check the fit follows
    # the jump (326 mm). The temporal term is off in both fits: it damps such a spike too (to 5 mm at
    # its default weight, against 2.8 mm with the check; scratch), and what is tested here is the check.
    observations, cameras, truth, sets = synthetic_capture_problem(model, generator, frames=8)
    single = observations.select_cameras([0])
    mean = single.mean.copy()
    mean[4, 0] += [80.0, 0.0]
    glitched = replace(single, mean=mean)
    sizes = cameras.image_size.numpy()[:1]

    def jump_of_frame_4(capture):
        """How far (m, mean over the joints) frame 4's body lies from the midpoint of frames 3 and 5
        (scratch: 1.8 mm fitted on the clean detections)."""
        with torch.no_grad():
            joints = model(capture.params, landmark_sets=[body_joint_set()], vertices=False).landmarks["body_joints"]
        return float((joints[4] - 0.5 * (joints[3] + joints[5])).norm(dim=-1).mean())

    options = CaptureOptions(iterations=15, estimate_time_offsets=False, weights=FitWeights(temporal=0.0))
    checked = fit_observations(model, glitched, sizes, landmark_sets=sets, options=options)
    unchecked = fit_observations(model, glitched, sizes, landmark_sets=sets,
                                 options=replace(options, consistency_check=False))
    assert checked.summary["uncertain_frames"] == {single.camera_names[0]: [4]}
    assert [w for w in checked.summary["warnings"] if "too uncertain" in w] == [
        f"camera '{single.camera_names[0]}': 1 frame(s) too uncertain to trust (most of the body breaking from its "
        "track): left out, filled from the frames around them"]
    assert checked.summary["outlier_detections"][single.camera_names[0]] >= 100
    assert unchecked.summary["uncertain_frames"] == {} and unchecked.summary["outlier_detections"] is None
    assert checked.frame_confidence[4] < 0.5 < checked.frame_confidence[[3, 5]].min()
    assert jump_of_frame_4(checked) < 0.3 * jump_of_frame_4(unchecked), (jump_of_frame_4(checked),
                                                                           jump_of_frame_4(unchecked))


def test_the_temporal_weight_makes_a_motion_cost_the_same_at_any_frame_rate():
    # One second of the same smooth motion filmed at 24, 30 and 60 fps: scaled to each rate, the
    # temporal term charges it alike (the discretised ∫‖a‖² dt), where one per-frame weight would
    # charge the 24 fps frames (60/24)³ ≈ 15.6 times more.
    from holocap.fit.capture import temporal_weight_at
    from holocap.fit.energies import temporal_energy

    def filmed(rate):
        times = torch.arange(int(rate) + 1, dtype=torch.float64)[:, None, None] / rate
        phases = torch.linspace(0.0, 3.0, 12, dtype=torch.float64)[None, :, None]
        return torch.cat([0.3 * torch.sin(4.0 * times + phases), 0.2 * torch.cos(3.0 * times + phases),
                          0.5 * times + 0.0 * phases], dim=-1)  # (F, 12, 3): swinging while walking

    costs = {rate: temporal_weight_at(1000.0, rate) * float(temporal_energy(filmed(rate))) for rate in (24, 30, 60)}
    assert costs[24] == pytest.approx(costs[60], rel=0.1) and costs[30] == pytest.approx(costs[60], rel=0.1)
    assert temporal_weight_at(1000.0, 60.0) == 1000.0  # the rate the weight was swept at
    unscaled = {rate: float(temporal_energy(filmed(rate))) for rate in (24, 60)}
    assert unscaled[24] > 10 * unscaled[60]
