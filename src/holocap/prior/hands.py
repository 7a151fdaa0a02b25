"""A hand-pose library from anatomically constrained sampling (there is no hand mocap here).

Each sample is built from a few anatomical controls rather than from independent joint angles:

* per finger (index..little): MCP flexion, PIP flexion, DIP flexion coupled to PIP
  (DIP ≈ 2/3 PIP, the tendon coupling), MCP abduction (spread) shrinking as the finger curls;
  neighbouring fingers' curls are tied (the ring finger cannot curl far from its neighbours);
* thumb: CMC palmar abduction and opposition (across the palm), MCP and IP flexion;
* palm arch: the ring and little metacarpals fold a little as the hand closes;
* the curl levels come from a set of common grasps and gestures (open, relaxed, fist, point,
  peace, thumbs-up, OK, pinch, tripod, cylinder, sphere, hook, claw, ...) jittered, or from a
  "free" coupled curl (one base level plus an index-to-little ramp) for the in-between poses.

Angles are about axes read off the neutral model's rest hand (flexion: perpendicular to the
bone and the palm normal, towards the palm; abduction: about the palm normal). Ranges are
anatomical textbook values (e.g. MCP 0..90°, PIP 0..100°, DIP 0..70°, spread ±20°) trimmed to
what looks natural on this mesh. Left hands only; right hands are their mirror images.
Limits: no self-collision check, the grasps are not conditioned on an object, the joint
ranges are generic (no person-specific laxity), and no data says how often each pose occurs.
"""

from __future__ import annotations

import numpy as np
import roma
import torch

from holocap.prior.representation import _rest_geometry

# (curls of index, middle, ring, little as (MCP, PIP) in [0, 1]; thumb (abduction, opposition, MCP, IP) in [0, 1])
GESTURES: dict[str, tuple[tuple[tuple[float, float], ...], tuple[float, float, float, float]]] = {
    "open": (((0.0, 0.0),) * 4, (0.3, 0.0, 0.0, 0.0)),
    "flat_spread": (((-0.1, 0.0),) * 4, (0.5, 0.0, 0.0, 0.0)),
    "relaxed": (((0.2, 0.25), (0.25, 0.3), (0.3, 0.35), (0.35, 0.4)), (0.3, 0.3, 0.2, 0.2)),
    "fist": (((0.9, 0.9),) * 4, (0.3, 0.7, 0.6, 0.6)),
    "point": (((0.0, 0.0), (0.9, 0.9), (0.9, 0.9), (0.9, 0.9)), (0.3, 0.7, 0.6, 0.5)),
    "peace": (((0.0, 0.0), (0.0, 0.0), (0.9, 0.9), (0.9, 0.9)), (0.3, 0.8, 0.6, 0.5)),
    "thumbs_up": (((0.9, 0.9),) * 4, (0.2, -0.1, 0.0, 0.0)),
    "ok": (((0.5, 0.5), (0.1, 0.1), (0.05, 0.05), (0.0, 0.05)), (0.7, 0.7, 0.4, 0.4)),
    "pinch": (((0.5, 0.5), (0.6, 0.6), (0.7, 0.7), (0.75, 0.75)), (0.7, 0.7, 0.4, 0.4)),
    "tripod": (((0.5, 0.5), (0.5, 0.5), (0.8, 0.8), (0.85, 0.85)), (0.7, 0.7, 0.4, 0.3)),
    "cylinder": (((0.55, 0.6), (0.6, 0.65), (0.65, 0.7), (0.7, 0.75)), (0.8, 0.6, 0.3, 0.3)),
    "sphere": (((0.35, 0.4), (0.4, 0.45), (0.45, 0.5), (0.5, 0.55)), (0.9, 0.5, 0.2, 0.2)),
    "hook": (((0.1, 0.8), (0.1, 0.8), (0.1, 0.8), (0.1, 0.8)), (0.2, 0.1, 0.1, 0.1)),
    "claw": (((0.0, 0.7), (0.0, 0.7), (0.0, 0.7), (0.0, 0.7)), (0.5, 0.3, 0.3, 0.5)),
    "rock": (((0.0, 0.0), (0.9, 0.9), (0.9, 0.9), (0.0, 0.0)), (0.3, 0.7, 0.6, 0.5)),
    "three": (((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.9, 0.9)), (0.3, 0.8, 0.6, 0.5)),
    "call_me": (((0.9, 0.9), (0.9, 0.9), (0.9, 0.9), (0.0, 0.0)), (0.6, -0.1, 0.0, 0.0)),
}
# Anatomical maxima (radians): finger MCP, PIP flexion; DIP = DIP_COUPLING * PIP.
MCP_MAX, PIP_MAX, DIP_COUPLING, HYPEREXTENSION = 1.45, 1.65, 0.67, 0.25
SPREAD_MAX = 0.3
THUMB_MAX = {"abduction": 0.8, "opposition": 0.9, "mcp": 0.8, "ip": 1.2}
METACARPAL_FOLD = (0.0, 0.05, 0.15, 0.3)  # metacarpal1..4 (index..little) fold at full curl


def _unit(vector: torch.Tensor) -> torch.Tensor:
    return vector / vector.norm(dim=-1, keepdim=True)


class HandAxes:
    """Flexion and abduction axes of every left-hand joint, from the neutral model's rest hand."""

    def __init__(self, model) -> None:
        heads, tails = _rest_geometry(model)
        labels = model.bone_labels
        self.joint_labels = list(model.left_hand_joint_labels)

        def head(b):
            return heads[labels.index(b)]

        def tail(b):
            return tails[labels.index(b)]

        middle = _unit(tail("finger3-1.L") - head("finger3-1.L"))
        across = _unit(head("finger5-1.L") - head("finger2-1.L"))  # index -> little
        # cross(direction, index->little) points to the back of the left hand; the fingers curl
        # (and the thumb sits) on the other side, checked on the rest pose's slight curl.
        self.palmar = -_unit(torch.linalg.cross(middle, across))
        self.across = across
        self.flexion, self.abduction = {}, {}
        for label in self.joint_labels:
            direction = _unit(tail(label) - head(label))
            self.flexion[label] = _unit(torch.linalg.cross(direction, self.palmar))
            self.abduction[label] = _unit(torch.linalg.cross(torch.linalg.cross(direction, self.palmar), direction))
        thumb = _unit(tail("finger1-1.L") - head("finger1-1.L"))
        self.thumb_abduction_axis = _unit(torch.linalg.cross(thumb, self.palmar))  # thumb towards the palm side
        self.thumb_opposition_axis = _unit(torch.linalg.cross(thumb, across))     # thumb across the palm
        for label in ("finger1-2.L", "finger1-3.L"):
            direction = _unit(tail(label) - head(label))
            target = _unit(self.palmar + across)
            self.flexion[label] = _unit(torch.linalg.cross(direction, target))
        # Spread: rotation about the palm normal; the sign that moves each finger away from the middle.
        self.spread_axis = {}
        for finger, away in ((2, -1.0), (3, 0.0), (4, 1.0), (5, 1.0)):
            label = f"finger{finger}-1.L"
            direction = _unit(tail(label) - head(label))
            moves = torch.linalg.cross(self.palmar, direction)
            sign = 1.0 if away == 0.0 else float(np.sign(float(moves @ across) * away))
            self.spread_axis[label] = sign * self.palmar


def _rotvec(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    return angle[:, None] * axis[None].to(angle)


def sample_hand_poses(model, count: int, seed: int = 0, gesture_fraction: float = 0.6) -> torch.Tensor:
    """(count, 19, 3) left-hand poses (axis-angle, local-ref), see the module docstring."""
    rng = np.random.default_rng(seed)
    axes = HandAxes(model)
    names = list(GESTURES)
    curls = np.zeros((count, 4, 2))
    thumb = np.zeros((count, 4))
    use_gesture = rng.random(count) < gesture_fraction
    choice = rng.integers(len(names), size=count)
    for i in range(count):
        if use_gesture[i]:
            finger_curls, thumb_controls = GESTURES[names[choice[i]]]
            curls[i] = np.asarray(finger_curls) + rng.normal(0, 0.08, (4, 2))
            thumb[i] = np.asarray(thumb_controls) + rng.normal(0, 0.1, 4)
        else:
            base = rng.uniform(-0.05, 1.0)
            ramp = rng.uniform(-0.1, 0.3)
            level = base + ramp * np.linspace(-0.5, 0.5, 4) + rng.normal(0, 0.12, 4)
            hook = rng.normal(0, 0.12, 4)  # MCP vs PIP split
            curls[i] = np.stack([level - hook, level + hook], axis=1)
            thumb[i] = [rng.uniform(0, 1), rng.uniform(-0.1, 0.5 + 0.5 * max(base, 0)),
                        rng.uniform(0, 0.8), rng.uniform(-0.1, 0.9)]
    # Ring finger tied to its neighbours (shared flexor tendons).
    neighbours = 0.5 * (curls[:, 1] + curls[:, 3])
    curls[:, 2] = np.clip(curls[:, 2], neighbours - 0.3, neighbours + 0.3)
    hyper = HYPEREXTENSION / MCP_MAX
    curls[..., 0] = np.clip(curls[..., 0], -hyper, 1.0)
    curls[..., 1] = np.clip(curls[..., 1], -0.03, 1.0)
    thumb = np.clip(thumb, [0.0, -0.2, -0.1, -0.2], [1.0, 1.0, 1.0, 1.0])
    spread = np.clip(rng.normal(0.0, 0.35, (count, 4)), -0.6, 1.0) * SPREAD_MAX
    return controls_to_pose(axes, curls, thumb, spread, rng.normal(0, 0.05, (count, 4))).to(model.dtype)


def gesture_poses(model, names: list[str] | None = None) -> torch.Tensor:
    """(G, 19, 3) the noise-free left-hand poses of the named ``GESTURES`` (all by default)."""
    names = list(GESTURES) if names is None else names
    curls = np.array([GESTURES[n][0] for n in names], dtype=float)
    thumb = np.array([GESTURES[n][1] for n in names], dtype=float)
    return controls_to_pose(HandAxes(model), curls, thumb, np.zeros((len(names), 4)),
                            np.zeros((len(names), 4))).to(model.dtype)


def controls_to_pose(axes: HandAxes, curls: np.ndarray, thumb: np.ndarray, spread: np.ndarray,
                     dip_noise: np.ndarray) -> torch.Tensor:
    """Anatomical controls to (N, 19, 3) poses: curls (N, 4, 2) MCP/PIP levels, thumb (N, 4)
    (abduction, opposition, MCP, IP) levels, spread (N, 4) radians, dip_noise (N, 4) radians."""
    count = curls.shape[0]
    curls_t = torch.as_tensor(curls, dtype=torch.float64)
    thumb_t = torch.as_tensor(thumb, dtype=torch.float64)
    spread = torch.as_tensor(spread, dtype=torch.float64)
    dip_noise = torch.as_tensor(dip_noise, dtype=torch.float64)
    spread = spread * (1.0 - curls_t[..., 0].clamp(0, 1)) ** 2  # fingers close up as they flex
    pose = torch.zeros(count, len(axes.joint_labels), 3, dtype=torch.float64)
    index = {label: i for i, label in enumerate(axes.joint_labels)}
    for finger in range(4):
        k = finger + 2
        mcp, pip = curls_t[:, finger, 0] * MCP_MAX, curls_t[:, finger, 1] * PIP_MAX
        dip = DIP_COUPLING * pip + dip_noise[:, finger]
        base = f"finger{k}-1.L"
        flex = _rotvec(axes.flexion[base], mcp)
        pose[:, index[base]] = roma.rotvec_composition([_rotvec(axes.spread_axis[base], spread[:, finger]), flex])
        pose[:, index[f"finger{k}-2.L"]] = _rotvec(axes.flexion[f"finger{k}-2.L"], pip)
        pose[:, index[f"finger{k}-3.L"]] = _rotvec(axes.flexion[f"finger{k}-3.L"], dip.clamp(-0.05, 1.2))
        fold = METACARPAL_FOLD[finger] * curls_t[:, finger].mean(dim=1).clamp(0, 1)
        pose[:, index[f"metacarpal{finger + 1}.L"]] = _rotvec(axes.flexion[f"finger{k}-1.L"], fold)
    abduction = thumb_t[:, 0] * THUMB_MAX["abduction"]
    opposition = thumb_t[:, 1] * THUMB_MAX["opposition"]
    pose[:, index["finger1-1.L"]] = roma.rotvec_composition(
        [_rotvec(axes.thumb_opposition_axis, opposition), _rotvec(axes.thumb_abduction_axis, abduction)])
    pose[:, index["finger1-2.L"]] = _rotvec(axes.flexion["finger1-2.L"], thumb_t[:, 2] * THUMB_MAX["mcp"])
    pose[:, index["finger1-3.L"]] = _rotvec(axes.flexion["finger1-3.L"], thumb_t[:, 3] * THUMB_MAX["ip"])
    return pose
