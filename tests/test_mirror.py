"""Left/right swaps of the detector, found across views and undone (holocap.fit.mirror)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import roma
import torch

from holocap.fit.mirror import (label_mirror, mirror_permutation, reading_switches, relabel_swapped_readings,
                                swapped_world_pose)
from holocap.model.landmarks import packaged_landmark_set
from test_capture import synthetic_capture_problem
from test_fit import look_at_cameras, synthetic_observations


def test_mirror_permutation_pairs_labels_and_trades_the_hands():
    assert list(label_mirror(["nose", "left_eye", "right_eye", "left_hip_left", "right_hip_right"])) == [0, 2, 1, 4, 3]
    sets = [packaged_landmark_set(name) for name in ("mediapipe_body", "mediapipe_left_hand", "mediapipe_right_hand")]
    permutation = mirror_permutation(sets)
    body = list(sets[0].labels)
    assert permutation[body.index("left_wrist")] == body.index("right_wrist")
    assert permutation[body.index("nose")] == body.index("nose")
    assert list(permutation[33:54]) == list(range(54, 75)) and list(permutation[54:75]) == list(range(33, 54))
    assert sorted(permutation) == list(range(75)) and (permutation[permutation] == np.arange(75)).all()


def swap_readings(observations, sets, camera: int, frames):
    """The detector's mistake: in these frames of one view, left and right exchanged, depth turned round."""
    permutation = mirror_permutation(sets)
    mean, sigma, visible, world = (observations.mean.copy(), observations.sigma.copy(), observations.visible.copy(),
                                   observations.world_pose.copy())
    for f in frames:
        mean[f, camera], visible[f, camera] = mean[f, camera][permutation], visible[f, camera][permutation]
        sigma[f, camera] = sigma[f, camera][permutation]
        world[f, camera] = swapped_world_pose(world[f, camera], list(observations.world_pose_labels))
    return replace(observations, mean=mean, sigma=sigma, visible=visible, world_pose=world)


def test_swapped_frames_of_a_view_are_found_and_relabelled(model, generator):
    observations, cameras, _, sets = synthetic_capture_problem(model, generator, frames=8)
    # In cam1's view a swap turns the detector's 3D pose by 117-135° (more than a body turns in a frame).
    wrong = swap_readings(observations, sets, camera=1, frames=range(3, 8))
    labels = list(observations.world_pose_labels)
    assert list(reading_switches(wrong.world_pose[:, 1], labels)) == [False] * 3 + [True] * 5
    assert not reading_switches(observations.world_pose[:, 1], labels).any()
    fixed, swapped = relabel_swapped_readings(wrong, sets, cameras.K.numpy(), reference=0)
    expected = np.zeros((8, 3), dtype=bool)
    expected[3:, 1] = True
    np.testing.assert_array_equal(swapped, expected)
    np.testing.assert_allclose(fixed.mean[fixed.visible], observations.mean[fixed.visible])
    np.testing.assert_allclose(fixed.world_pose, observations.world_pose, atol=1e-12)
    # A view read the other way from its first frame on: only the other views can tell.
    whole = swap_readings(observations, sets, camera=2, frames=range(8))
    _, swapped = relabel_swapped_readings(whole, sets, cameras.K.numpy(), reference=0)
    assert swapped[:, 2].all() and not swapped[:, [0, 1]].any()
    # Correct readings are left alone.
    _, swapped = relabel_swapped_readings(observations, sets, cameras.K.numpy(), reference=0)
    assert not swapped.any()


def test_a_misread_pose_that_neither_reading_explains_is_not_a_switch(model, generator):
    observations, _, _, _ = synthetic_capture_problem(model, generator, frames=8)
    labels = list(observations.world_pose_labels)
    world = observations.world_pose[:, 1].astype(np.float64)
    # From frame 4 on, the detector's pose turned by 165° about a tilted axis: a misreading that
    # its other reading (left and right exchanged, depth turned round) brings down, but not under
    # 90° (as on a synthetic run: 165° against 151°).
    axis = np.array([0.8, 0.26, 0.54]) / np.linalg.norm([0.8, 0.26, 0.54])
    turn = roma.rotvec_to_rotmat(torch.as_tensor(axis * np.radians(165.0))).numpy()
    misread = world.copy()
    misread[4:] = world[4:] @ turn.T

    def degrees_between(a, b):
        rotation, _ = roma.rigid_points_registration(torch.as_tensor(a), torch.as_tensor(b))
        return float(np.degrees(roma.rotmat_geodesic_distance(rotation, torch.eye(3, dtype=torch.float64))))

    kept, other = degrees_between(misread[3], misread[4]), degrees_between(misread[3], swapped_world_pose(misread[4], labels))
    assert 90.0 < other < kept, (other, kept)
    assert not reading_switches(misread, labels).any()


def test_a_view_that_found_the_other_hand_is_not_turned_round(model, generator):
    # A body standing still in its symmetric rest pose, so its own landmarks cannot tell cam2's readings
    # apart. cam2 found only the right hand, the other views only the left: under cam2's mirrored
    # reading its hand pairs with theirs (the mirror image of a symmetric body is the body), which
    # must not win that reading the vote.
    cameras = look_at_cameras([[0.0, 1.0, 3.2], [2.8, 1.2, 1.3], [-2.6, 0.9, 1.6]], target=(0.0, 0.9, 0.0))
    sets = [packaged_landmark_set(name) for name in ("mediapipe_body", "mediapipe_left_hand", "mediapipe_right_hand")]
    frames = 8
    truth = model.neutral_params(frames).replace(transl=torch.tensor([[0.0, 0.9, 0.0]]).repeat(frames, 1))
    observations = synthetic_observations(model, truth, cameras, sets, 1.0, generator)
    with torch.no_grad():  # the detector's 3D pose: hip-centred, in each camera's axes

        body = model(truth, landmark_sets=sets[:1], vertices=False).landmarks["mediapipe_body"].double()
    hip_centred = torch.einsum("cij,flj->fcli", cameras.R, body - body[:, 23:25].mean(1, keepdim=True)).numpy()
    visible = observations.visible.copy()
    visible[:, 2, observations.set_slice("mediapipe_left_hand")] = False
    visible[:, :2, observations.set_slice("mediapipe_right_hand")] = False
    observations = replace(observations, visible=visible, world_pose=hip_centred, world_pose_labels=list(sets[0].labels))
    _, swapped = relabel_swapped_readings(observations, sets, cameras.K.numpy(), reference=0)
    assert not swapped.any()
