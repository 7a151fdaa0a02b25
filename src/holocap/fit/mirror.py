"""Frames in which the detector swapped the subject's left and right: found across views, undone.

Seen from behind, MediaPipe's body model often returns the person as if facing the camera: left
and right exchanged, the depth turned round. A single view cannot tell (both readings explain the
image equally; PnP then finds the body turned by ~180°), and the tracker keeps the mistake for as
long as the person stays turned away, so a rig from such views can put a camera on the wrong side
of the subject. Two facts undo it (``swapped_readings``): within a view, a switch of reading
makes the detector's own 3D pose jump by more than a body turns in one frame; across views, the
rig is static, so one epipolar geometry explains every frame's 2D correspondences with the
reference view only under the right labelling.
"""

from __future__ import annotations

import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import roma
import torch

from holocap.camera import essential_matrix
from holocap.model.landmarks import LandmarkSet
from holocap.observe import Observations

# A jump of the detector's 3D pose larger than this between two frames is a switch of reading.
SWITCH_DEGREES = 90.0
# The other answer must explain this many times more correspondences to replace the detector's.
MIN_SUPPORT_RATIO = 1.1
MIN_WORLD_POINTS = 6
_SIDE = re.compile(r"(left|right)")


def _other_side(text: str) -> str:
    return _SIDE.sub(lambda match: "right" if match.group(1) == "left" else "left", text)


def label_mirror(labels: list[str]) -> np.ndarray:
    """(N,) index of each label's left/right partner (itself when it has none)."""
    where = {label: i for i, label in enumerate(labels)}
    return np.array([where.get(_other_side(label), i) for i, label in enumerate(labels)])


def mirror_permutation(landmark_sets: list[LandmarkSet]) -> np.ndarray:
    """(L,) for the observations' concatenated sets: landmark l of the mirrored labelling is
    landmark ``perm[l]`` of the detected one. Sets named left/right (the hands) trade places
    point for point; within a set, labels named left/right (the body's pairs) trade places."""
    starts = np.cumsum([0] + [len(s) for s in landmark_sets])
    names = [s.name for s in landmark_sets]
    permutation = []
    for k, landmark_set in enumerate(landmark_sets):
        partner = _other_side(landmark_set.name)
        if partner != landmark_set.name and partner in names:
            other = names.index(partner)
            permutation.append(starts[other] + np.arange(len(landmark_set)))
        else:
            permutation.append(starts[k] + label_mirror(list(landmark_set.labels)))
    return np.concatenate(permutation)


def swapped_world_pose(world: np.ndarray, labels: list[str]) -> np.ndarray:
    """(..., N, 3) the other reading of a hip-centred 3D pose in camera axes: left and right
    exchanged and the depth turned round (the image positions stay)."""
    return world[..., label_mirror(labels), :] * np.array([1.0, 1.0, -1.0])


def _relative_rotations(source: np.ndarray, target: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """Rotations (F, 3, 3) with target ≈ R source per frame, and where they are defined (F,)."""
    both = np.isfinite(source).all(-1) & np.isfinite(target).all(-1)
    ok = both.sum(-1) >= MIN_WORLD_POINTS
    weights = torch.as_tensor(both, dtype=torch.float64) + 1e-9
    rotation, _ = roma.rigid_points_registration(torch.as_tensor(np.nan_to_num(source), dtype=torch.float64),
                                                 torch.as_tensor(np.nan_to_num(target), dtype=torch.float64),
                                                 weights=weights)
    return rotation, ok


def epipolar_inliers(reference_pixels: np.ndarray, reference_visible: np.ndarray, pixels: np.ndarray,
                     visible: np.ndarray, K_reference: np.ndarray, K: np.ndarray, threshold_px: float = 8.0,
                     max_pairs: int = 2500) -> int:
    """Correspondences, pooled over frames, that one essential matrix explains (its inliers).

    Long sequences use every k-th frame, k the smallest that leaves at most ``max_pairs`` frame ×
    landmark slots: the cost of the robust estimate stays bounded, and since k depends only on the
    array shapes, both readings of a view are compared on the same frames.

    Args:
        reference_pixels, pixels: (F, L, 2); reference_visible, visible: (F, L); K: (3, 3) each.
    """
    frames, landmarks = visible.shape
    step = max(1, -(-frames * landmarks // max_pairs))
    reference_pixels, reference_visible = reference_pixels[::step], reference_visible[::step]
    pixels, visible = pixels[::step], visible[::step]
    both = reference_visible & visible & np.isfinite(reference_pixels).all(-1) & np.isfinite(pixels).all(-1)
    return int(essential_matrix(reference_pixels[both], pixels[both], K_reference, K, threshold_px=threshold_px)
               .inliers.sum())


def reading_switches(world_pose: np.ndarray, labels: list[str]) -> np.ndarray:
    """(F,) one view's reading of each frame relative to its first seen frame (True: the other one).

    The subject cannot turn by more than SWITCH_DEGREES between two frames, so a larger jump of the
    detector's 3D pose that its other reading brings under SWITCH_DEGREES is a switch of reading.
    A jump that neither reading explains is a misread pose, not a switch: on a synthetic run the
    detector's pose turned 165° between two frames, 151° read the other way, and taking that for a
    switch turned the last 35 of 40 frames round (one view's PA-MPJPE 245 mm instead of 95;
    docs/BENCHMARKS.md). world_pose: (F, N, 3).
    """
    relative = np.zeros(len(world_pose), dtype=bool)
    seen = np.flatnonzero(np.isfinite(world_pose).all(-1).sum(-1) >= MIN_WORLD_POINTS)
    if len(seen) < 2:
        return relative
    readings = (world_pose, swapped_world_pose(world_pose, labels))
    # The turn from either reading of each seen frame to either reading of the next seen one, all
    # frames at once: turn[a, b] (frames - 1,) in radians and where it is defined.
    turn, defined = {}, {}
    for a in (0, 1):
        for b in (0, 1):
            rotation, defined[a, b] = _relative_rotations(readings[a][seen[:-1]], readings[b][seen[1:]])
            turn[a, b] = roma.rotmat_geodesic_distance(rotation, torch.eye(3, dtype=torch.float64)[None]).numpy()
    state = False
    for pair, frame in enumerate(seen[1:]):
        kept, other = int(state), int(not state)  # the previous frame was read as the state says
        if (defined[kept, kept][pair] and defined[kept, other][pair] and turn[kept, kept][pair] > np.radians(SWITCH_DEGREES)
                and turn[kept, other][pair] < np.radians(SWITCH_DEGREES)):
            state = not state
        relative[frame] = state
    return relative


def swapped_readings(observations: Observations, landmark_sets: list[LandmarkSet], K: np.ndarray,
                     reference: int) -> np.ndarray:
    """(F, C) True where a view's reading of a frame is left/right swapped.

    Within a view, switches of reading show as impossible jumps of the detector's 3D pose
    (``reading_switches``), which leaves one unknown per view: whether its first reading is right.
    The reference view's is taken as right; for every other view, the answer whose relabelled 2D
    landmarks the epipolar geometries with all the other views explain better, pooled
    (``epipolar_inliers`` summed over the views), wins. Against the reference alone, the evidence
    was too weak: on a synthetic jog it turned a correctly read side view round (inliers 561 vs
    481), where the other two views disagreed (475 vs 479, 478 vs 567). Views without a 3D pose
    keep the detector's reading.
    """
    frames, count, _ = observations.shape
    swapped = np.zeros((frames, count), dtype=bool)
    if observations.world_pose is None:
        return swapped
    labels = list(observations.world_pose_labels)
    for camera in range(count):
        swapped[:, camera] = reading_switches(observations.world_pose[:, camera], labels)
    if count < 2:
        return swapped
    permutation = mirror_permutation(landmark_sets)
    # The body's landmarks only (the first set, as throughout holocap.fit): both readings of a view
    # then rest on the same correspondences. With the hands too, a view that found one hand pairs it
    # with the other views' other hand under one reading only, and that reading won on the count:
    # a correctly read side view of a synthetic sequence turned round (2,651 of 3,053 inliers vs
    # 1,587 of 2,004, a scratch check; docs/BENCHMARKS.md). The face mesh would outnumber the rest.
    used = np.arange(observations.shape[2])[observations.set_slice(landmark_sets[0].name)]

    def relabelled(camera: int, reading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pixels, visible = observations.mean[:, camera].copy(), observations.visible[:, camera].copy()
        pixels[reading], visible[reading] = pixels[reading][:, permutation], visible[reading][:, permutation]
        return pixels[:, used], visible[:, used]

    def support(camera: int, pool: ThreadPoolExecutor) -> np.ndarray:
        """(2,) inliers pooled over the other views, for the view as read and turned round."""
        tasks = [(other, reading) for other in range(count) if other != camera
                 for reading in (swapped[:, camera], ~swapped[:, camera])]
        counts = pool.map(lambda task: epipolar_inliers(*relabelled(task[0], swapped[:, task[0]]),
                                                        *relabelled(camera, task[1]), K[task[0]], K[camera]), tasks)
        return np.array(list(counts)).reshape(-1, 2).sum(0)

    # The robust estimates run in threads: OpenCV releases the GIL and each estimate is
    # deterministic, so the answer is the same (the Pose2Sim demo's 18 took 0.73 s instead of 1.56;
    # a scratch measurement, docs/BENCHMARKS.md).
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        for camera in range(count):
            if camera != reference:
                inliers = support(camera, pool)
                if inliers[1] > MIN_SUPPORT_RATIO * max(inliers[0], 1):
                    swapped[:, camera] = ~swapped[:, camera]
    return swapped


def relabel_swapped_readings(observations: Observations, landmark_sets: list[LandmarkSet], K: np.ndarray,
                             reference: int) -> tuple[Observations, np.ndarray]:
    """Observations with every left/right-swapped (frame, view) relabelled (2D landmarks, σ,
    visibility and 3D pose), and the (F, C) mask of those that were. K: (C, 3, 3)."""
    swapped = swapped_readings(observations, landmark_sets, K, reference)
    return (with_sides_exchanged(observations, landmark_sets, swapped) if swapped.any() else observations), swapped


def with_sides_exchanged(observations: Observations, landmark_sets: list[LandmarkSet],
                         swapped: np.ndarray) -> Observations:
    """The observations with the (F, C) ``swapped`` readings' left and right exchanged (2D landmarks, σ,
    visibility and 3D pose, whose depth turns round)."""
    permutation = mirror_permutation(landmark_sets)
    mean, sigma, visible = observations.mean.copy(), observations.sigma.copy(), observations.visible.copy()
    mean[swapped] = mean[swapped][:, permutation]
    sigma[swapped] = sigma[swapped][:, permutation]
    visible[swapped] = visible[swapped][:, permutation]
    world = observations.world_pose
    if world is not None:
        world = world.copy()
        world[swapped] = swapped_world_pose(world[swapped], list(observations.world_pose_labels))
    return replace(observations, mean=mean, sigma=sigma, visible=visible, world_pose=world)
