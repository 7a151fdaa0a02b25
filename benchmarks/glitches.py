"""Detector glitches injected into observations: the capture's robustness to confident wrong readings.

A chosen share of the view-frames gets one of three failures a frame-by-frame detector makes and
reports with its usual confidence (σ and visibility unchanged), in its 2D landmarks and in its 3D
world pose alike:

* legs exchanged — the left and right legs' landmarks swapped (MediaPipe's common confusion of
  the legs, seen from the side);
* arm swung — one arm (elbow, wrist, fingers and that hand's landmarks) turned 90–150° about its
  shoulder in the image plane (and about the camera's axis in the 3D pose);
* skeleton shifted — every landmark moved by 15–30% of the body's bounding-box diagonal (the
  tracker's region lagging behind fast motion).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from holocap.observe import Observations
from holocap.observe.mediapipe_holistic import set_labels

BODY = "mediapipe_body"
LEG_PARTS = ("hip", "knee", "ankle", "heel", "foot_index")
ARM_PARTS = ("elbow", "wrist", "pinky", "index", "thumb")
KINDS = ("legs exchanged", "arm swung", "skeleton shifted")


def inject_glitches(observations: Observations, share: float, seed: int = 0) -> tuple[Observations, np.ndarray]:
    """The observations with ``share`` of their view-frames glitched, and which (F, C) bool."""
    rng = np.random.default_rng(seed)
    frames, count, _ = observations.shape
    chosen = rng.random((frames, count)) < share
    mean, sigma, visible = observations.mean.copy(), observations.sigma.copy(), observations.visible.copy()
    world = None if observations.world_pose is None else observations.world_pose.copy()
    body = observations.set_slice(BODY)
    labels = set_labels(BODY)
    world_rows = {label: observations.world_pose_labels.index(label) for label in labels
                  if label in observations.world_pose_labels}
    for frame, camera in np.argwhere(chosen):
        kind = KINDS[rng.integers(len(KINDS))]
        if kind == "legs exchanged":
            left = [labels.index(f"left_{part}") for part in LEG_PARTS]
            right = [labels.index(f"right_{part}") for part in LEG_PARTS]
            for array in (mean, sigma, visible):
                view = array[frame, camera, body]
                view[left + right] = view[right + left]
            if world is not None:
                rows = [world_rows[labels[i]] for i in left], [world_rows[labels[i]] for i in right]
                world[frame, camera, rows[0] + rows[1]] = world[frame, camera, rows[1] + rows[0]]
        elif kind == "arm swung":
            side = ("left", "right")[rng.integers(2)]
            angle = np.radians(rng.uniform(90, 150)) * rng.choice([-1, 1])
            rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
            arm = [body.start + labels.index(f"{side}_{part}") for part in ARM_PARTS]
            hand = observations.set_slice(f"mediapipe_{side}_hand")
            rows = np.r_[arm, np.arange(hand.start, hand.stop)]
            shoulder = mean[frame, camera, body.start + labels.index(f"{side}_shoulder")]
            mean[frame, camera, rows] = (mean[frame, camera, rows] - shoulder) @ rotation.T + shoulder
            if world is not None:
                pivot = world[frame, camera, world_rows[f"{side}_shoulder"]]
                points = [world_rows[f"{side}_{part}"] for part in ARM_PARTS]
                turned = world[frame, camera, points].copy()
                turned[:, :2] = (turned[:, :2] - pivot[:2]) @ rotation.T + pivot[:2]
                world[frame, camera, points] = turned
        else:
            seen = visible[frame, camera, body]
            if not seen.any():
                continue
            diagonal = np.linalg.norm(np.ptp(mean[frame, camera, body][seen], axis=0))
            direction = rng.normal(size=2)
            mean[frame, camera] += direction / np.linalg.norm(direction) * rng.uniform(0.15, 0.3) * diagonal
    return replace(observations, mean=mean, sigma=sigma, visible=visible, world_pose=world), chosen
