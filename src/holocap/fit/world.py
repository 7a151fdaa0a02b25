"""World space: y up, the floor at y = 0, found from where the feet touch it over time.

Calibration-free capture reconstructs everything in the reference camera's frame. To hand
animators a usable world, the floor plane is estimated from foot contacts — the lowest sole
points of each frame, kept where the foot is nearly still — and the scene is turned so its
normal is +y and moved so it sits at y = 0. Cameras move with the scene.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import roma
import torch

from holocap.camera import Cameras
from holocap.model import HumanParams

logger = logging.getLogger(__name__)

# A floor normal further than this from the body's own up direction is not trusted (the
# contacts were too few or too collinear to define a plane).
MAX_FLOOR_TILT_DEG = 30.0
# Foot points moving slower than this (m per frame, relative to the fastest) count as contacts.
CONTACT_SPEED_QUANTILE = 0.5


@dataclass
class WorldAlignment:
    """X_new = rotation @ X + translation; ``source`` says what fixed the up direction."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    source: str  # "floor contacts" or "body up axis"
    contacts: int


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(np.dot(a, b))
    if sine < 1e-12:
        if cosine > 0:
            return np.eye(3)
        perpendicular = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return roma.rotvec_to_rotmat(torch.as_tensor(np.pi * perpendicular / np.linalg.norm(perpendicular))).numpy()
    return roma.rotvec_to_rotmat(torch.as_tensor(axis / sine * np.arctan2(sine, cosine))).numpy()


def floor_alignment(sole_points: np.ndarray, head: np.ndarray, pelvis: np.ndarray) -> WorldAlignment:
    """The rigid change of world that puts the floor at y = 0 with y up.

    Args:
        sole_points: (F, P, 3) points under the feet (heels, balls, toes) per frame.
        head: (F, 3) and pelvis: (F, 3) positions giving the body's up direction.
    """
    up = (head - pelvis).mean(axis=0)
    up = up / np.linalg.norm(up)
    heights = sole_points @ up  # (F, P)
    # Per frame, the lowest points touch the floor; keep the frames where they are still.
    lowest = np.argsort(heights, axis=1)[:, :2]
    contacts = np.take_along_axis(sole_points, lowest[..., None], axis=1)  # (F, 2, 3)
    if len(contacts) > 2:
        speed = np.linalg.norm(np.gradient(contacts, axis=0), axis=-1)
        still = speed <= np.quantile(speed, CONTACT_SPEED_QUANTILE)
        points = contacts[still]
    else:
        points = contacts.reshape(-1, 3)
    normal, source = up, "body up axis"
    if len(points) >= 3:
        centred = points - points.mean(axis=0)
        _, singular, vectors = np.linalg.svd(centred, full_matrices=False)
        candidate = vectors[-1] * np.sign(vectors[-1] @ up)
        spread_ok = singular[1] > 1e-3 * max(singular[0], 1e-12) and singular[1] > 0.02 * np.sqrt(len(points))
        tilt = np.degrees(np.arccos(np.clip(candidate @ up, -1.0, 1.0)))
        if spread_ok and tilt < MAX_FLOOR_TILT_DEG:
            normal, source = candidate, "floor contacts"
    rotation = _rotation_between(normal, np.array([0.0, 1.0, 0.0]))
    floor_height = np.median((points @ rotation.T)[:, 1]) if len(points) else float((sole_points @ rotation.T)[..., 1].min())
    translation = np.array([0.0, -floor_height, 0.0])
    return WorldAlignment(rotation, translation, source, len(points))


def apply_alignment(alignment: WorldAlignment, params: HumanParams, cameras: Cameras) -> tuple[HumanParams, Cameras]:
    """Parameters and cameras expressed in the aligned world."""
    rotation = torch.as_tensor(alignment.rotation, dtype=params.transl.dtype)
    translation = torch.as_tensor(alignment.translation, dtype=params.transl.dtype)
    global_rotation = rotation @ roma.rotvec_to_rotmat(params.global_orient)
    aligned = params.replace(global_orient=roma.rotmat_to_rotvec(global_rotation),
                             transl=params.transl @ rotation.T + translation)
    return aligned, cameras.transform_world(rotation.double(), translation.double())
