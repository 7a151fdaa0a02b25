"""Training the pose prior: data sets, both flows, the joint limits, held-out evaluation.

    holocap train-prior --data ../shared/data/cmu_bvh_samples -o src/holocap/data/priors/pose_prior.pt

Body data: every BVH of ``data`` retargeted onto the neutral HumanModel with mirrored copies
(``holocap.model.motion.load_pose_library``), split by trial (20 % of trials held out). Hand data:
the anatomically constrained hand library (``holocap.prior.hands``), a separately seeded held-out
set. (pybullet_data's DeepMimic clips are not installed here, so only CMU is used.)
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from holocap.prior.flow import FlowConfig, FlowDensity, train_flow
from holocap.prior.hands import sample_hand_poses
from holocap.prior.limits import JointLimits, body_limits_from_library, hand_limits_from_library
from holocap.prior.pose import PosePrior, save_joint_limits
from holocap.prior.representation import body_features, body_skeleton, hand_features, hand_skeleton


@dataclass
class PriorData:
    body_train: dict[str, torch.Tensor]
    body_held_out: dict[str, torch.Tensor]
    hand_train: torch.Tensor
    hand_held_out: torch.Tensor


def build_data(model, data_dir: str | Path, hand_count: int = 20000, held_out_fraction: float = 0.2,
               seed: int = 0) -> PriorData:
    from holocap.model.motion import load_pose_library, split_by_trial

    library, trials = load_pose_library(model, data_dir, mirror=True)
    train, held_out = split_by_trial(trials, held_out_fraction, seed=seed)

    def pick(index):
        index = torch.as_tensor(index)
        return {"global_orient": library.global_orient[index].float(), "body_pose": library.body_pose[index].float()}

    hands = sample_hand_poses(model, hand_count, seed=seed).float()
    hands_held_out = sample_hand_poses(model, max(hand_count // 5, 1), seed=seed + 1).float()
    return PriorData(pick(train), pick(held_out), hands, hands_held_out)


# Chosen on the held-out split (docs/PRIORS.md): with ~5k body frames in 300 dimensions the body
# flow overfits unless q is noised generously and the conditioners are small.
BODY_CONFIG = FlowConfig(transforms=6, hidden=(64, 64), noise=0.05)
HAND_CONFIG = FlowConfig(transforms=6, hidden=(64, 64), noise=0.05)


def train_pose_prior(model, data: PriorData, epochs_body: int = 20, epochs_hand: int = 10,
                     body_config: FlowConfig | None = None, hand_config: FlowConfig | None = None,
                     progress=None, seed: int = 0) -> tuple[PosePrior, dict]:
    """Both flows and the limits; ``progress(name, step, total, loss)`` after each step."""
    body_config = body_config or BODY_CONFIG
    hand_config = hand_config or HAND_CONFIG
    body_sk, hand_sk = body_skeleton(model), hand_skeleton(model)
    with torch.no_grad():
        q_body = body_features(body_sk, **data.body_train)
        q_body_val = body_features(body_sk, **data.body_held_out) if len(data.body_held_out["body_pose"]) else None
        q_hand = hand_features(hand_sk, data.hand_train)
        q_hand_val = hand_features(hand_sk, data.hand_held_out)
    started = time.time()
    body = FlowDensity(body_sk, body_config)
    body_history = train_flow(body, q_body, epochs_body, seed=seed, q_val=q_body_val,
                              weight_decay=1e-2, progress=(lambda s, t, l: progress("body", s, t, l)) if progress else None)
    hand = FlowDensity(hand_sk, hand_config)
    hand_history = train_flow(hand, q_hand, epochs_hand, seed=seed, q_val=q_hand_val,
                              progress=(lambda s, t, l: progress("hand", s, t, l)) if progress else None)
    driven = set(body_sk.modelled)
    all_body = torch.cat([data.body_train["body_pose"], data.body_held_out["body_pose"]])
    limits = JointLimits(*body_limits_from_library(list(model.body_joint_labels), all_body, driven),
                         *hand_limits_from_library(torch.cat([data.hand_train, data.hand_held_out])))
    metadata = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "body_frames_train": int(len(q_body)), "hand_poses_train": int(len(q_hand)),
                "epochs_body": epochs_body, "epochs_hand": epochs_hand, "seconds": round(time.time() - started, 1)}
    return PosePrior(body, hand, limits, metadata=metadata), {"body": body_history, "hand": hand_history}


def write_prior(prior: PosePrior, path: str | Path, limits_path: str | Path | None = None) -> None:
    prior.save(path)
    if limits_path is not None:
        save_joint_limits(prior.limits, limits_path)
