"""Held-out likelihoods of the pose prior against implausible poses.

    .venv/bin/python benchmarks/prior_eval.py [--weights FILE] [--data ../shared/data/cmu_bvh_samples]

Body: the held-out CMU trials (the same trial split as training, seed 0), against (a) random
rotations, uniform in every body joint's limit box (the joint-limit prior's own limits), root
upright, and (b) the training poses with one modelled joint (random joint and axis) set 0.3 or 1.0 rad
beyond its limit. Hands: a held-out hand library (another seed) against the same two kinds.
Reports mean and median log p (nats; higher = more plausible), and the cost of E_pose with its
gradient for a batch of frames.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch

os.environ.setdefault("HOLOCAP_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".cache"))

from holocap.model import HumanModel  # noqa: E402
from holocap.prior import JointLimitPrior, load_pose_prior  # noqa: E402
from holocap.prior.train import build_data  # noqa: E402


def beyond_limit(poses: torch.Tensor, low: torch.Tensor, high: torch.Tensor, joints: list[int],
                 generator: torch.Generator, excess: float = 0.3) -> torch.Tensor:
    poses = poses.clone()
    count = poses.shape[0]
    joint = torch.as_tensor(joints)[torch.randint(len(joints), (count,), generator=generator)]
    axis = torch.randint(3, (count,), generator=generator)
    upper = torch.rand(count, generator=generator) < 0.5
    rows = torch.arange(count)
    poses[rows, joint, axis] = torch.where(upper, high[joint, axis] + excess, low[joint, axis] - excess)
    return poses


def summary(values: torch.Tensor) -> str:
    return f"mean {values.mean():9.1f}  median {values.median():9.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--data", type=Path, default=Path("../shared/data/cmu_bvh_samples"))
    parser.add_argument("--hand-poses", type=int, default=5000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = HumanModel()
    prior = load_pose_prior(args.weights, model=model)
    data = build_data(model, args.data, hand_count=args.hand_poses)
    generator = torch.Generator().manual_seed(0)
    simple = JointLimitPrior(prior.limits)
    skeleton = prior.body.skeleton
    driven = [skeleton.bones.index(name) - 1 for name in skeleton.modelled]
    with torch.no_grad():
        held = prior.body_log_prob(**data.body_held_out)
        train = prior.body_log_prob(**data.body_train)
        count = len(held)
        random = simple.sample_body(count, generator)
        rand = prior.body_log_prob(**random)
        base_orient, base_pose = data.body_train["global_orient"][:count], data.body_train["body_pose"][:count]
        flipped = {}
        for excess in (0.3, 1.0):
            pose = beyond_limit(base_pose, prior.limits.body_low, prior.limits.body_high, driven, generator, excess)
            flipped[excess] = prior.body_log_prob(base_orient, pose)
        print(f"body ({count} held-out frames, {len(train)} train)")
        print(f"  train poses                          {summary(train)}")
        print(f"  held-out poses                       {summary(held)}")
        print(f"  random within joint limits           {summary(rand)}")
        for excess, values in flipped.items():
            drop = (train[:count] - values).median()
            print(f"  train poses, one joint {excess} rad beyond its limit {summary(values)}   "
                  f"(median drop from the same pose {drop:.1f})")
        print(f"  held-out frames scoring below the best random one: "
              f"{float((held < rand.max()).float().mean()) * 100:.1f} %; below the median 0.3-rad one: "
              f"{float((held < flipped[0.3].median()).float().mean()) * 100:.1f} %")
        hand_held = prior.hand_log_prob(data.hand_held_out)
        hand_count = len(hand_held)
        hand_rand = prior.hand_log_prob(simple.sample_hand(hand_count, generator))
        hand_flip = prior.hand_log_prob(beyond_limit(data.hand_train[:hand_count], prior.limits.hand_low,
                                                     prior.limits.hand_high, list(range(19)), generator, 0.3))
        print(f"hand ({hand_count} held-out poses)")
        print(f"  held-out poses                     {summary(hand_held)}")
        print(f"  random within joint limits         {summary(hand_rand)}")
        print(f"  train poses, one joint 0.3 rad beyond its limit {summary(hand_flip)}")
    # Fitter-readiness: minimise E_pose alone (L-BFGS, strong Wolfe) from random poses within limits.
    start = simple.sample_body(32, generator)
    body_pose = start["body_pose"].clone().requires_grad_(True)
    orient = start["global_orient"].clone().requires_grad_(True)
    optimiser = torch.optim.LBFGS([body_pose, orient], max_iter=100, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        energy = prior.energy(model.neutral_params(32).replace(global_orient=orient, body_pose=body_pose)).sum()
        energy.backward()
        return energy

    started = time.perf_counter()
    for _ in range(3):
        optimiser.step(closure)
    with torch.no_grad():
        before = prior.body_log_prob(**start)
        after = prior.body_log_prob(orient, body_pose)
    print(f"L-BFGS on E_pose alone, 32 random poses within limits, 3 x 100 iterations "
          f"({time.perf_counter() - started:.1f} s): median log p {before.median():.1f} -> {after.median():.1f} "
          f"(min {after.min():.1f}), finite: {bool(torch.isfinite(body_pose).all())}")
    frames = 100
    params = model.neutral_params(frames).replace(
        global_orient=data.body_held_out["global_orient"][:frames].clone().requires_grad_(True),
        body_pose=data.body_held_out["body_pose"][:frames].clone().requires_grad_(True),
        left_hand_pose=data.hand_held_out[:frames].clone().requires_grad_(True),
        right_hand_pose=data.hand_held_out[frames:2 * frames].clone().requires_grad_(True))
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        prior.energy(params).sum().backward()
        best = min(best, time.perf_counter() - start)
    print(f"E_pose forward+backward, {frames} frames (body + 2 hands): {best * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
