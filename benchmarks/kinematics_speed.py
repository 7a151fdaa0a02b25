"""Forward kinematics: holocap's 3x3 chain vs Anny's 4x4 ``forward_kinematic``, forward + backward.

    .venv/bin/python benchmarks/kinematics_speed.py [--frames 1 16 100] [--repeats 20]

Both compute the same skinning transforms (tests/test_model.py checks the model against Anny's
own forward pass); this times only the kinematic chain of the 115-bone rig, best of the repeats.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import roma
import torch

os.environ.setdefault("HOLOCAP_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".cache"))

import anny.utils.kinematics as kinematics  # noqa: E402

from holocap.model import HumanModel  # noqa: E402
from model_speed import best_ms  # noqa: E402  (this folder is on sys.path when a script here runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[1, 16, 100])
    parser.add_argument("--repeats", type=int, default=20)
    arguments = parser.parse_args()
    model = HumanModel()
    params = model.neutral_params(1)
    heads, rest = model._rest_skeleton(model.identity_coefficients(params), params.expression)
    print("| frames | Anny forward_kinematic, 4x4 (ms) | holocap chain, 3x3 (ms) | speed-up |")
    print("|---:|---:|---:|---:|")
    for frames in arguments.frames:
        rotvecs = (0.3 * torch.randn(frames, len(model.bone_labels), 3)).requires_grad_(True)
        frame_heads, frame_rest = heads.expand(frames, -1, -1), rest.expand(frames, -1, -1, -1)
        rest_poses = roma.Rigid(frame_rest, frame_heads).to_homogeneous()
        chain = (model.kinematic_chain_levels, model.kinematic_chain_indices)

        def anny_step():
            rotations = roma.rotvec_to_rotmat(rotvecs)
            deltas = roma.Rigid(rotations, torch.zeros_like(rotations[..., 0])).to_homogeneous()
            transforms, _ = kinematics.forward_kinematic(chain, rest_poses, deltas, "local-ref", None)
            transforms.square().sum().backward()

        def holocap_step():
            rotations, positions = model._forward_kinematics(roma.rotvec_to_rotmat(rotvecs), frame_heads)
            translations = positions - (rotations @ frame_heads[..., None])[..., 0]
            (rotations.square().sum() + translations.square().sum()).backward()

        reference, ours = best_ms(anny_step, arguments.repeats), best_ms(holocap_step, arguments.repeats)
        print(f"| {frames} | {reference:.2f} | {ours:.2f} | {reference / ours:.1f}x |")


if __name__ == "__main__":
    main()
