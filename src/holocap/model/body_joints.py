"""The benchmark joint set: 22 body joints in the paper's (SMPL's) sense, as a LandmarkSet.

Each joint is a rig bone's head (the joint centre), embedded on the mesh as a convex
combination of 4 vertices fitted over random shapes and poses (``embedding``), so benchmarks
can read joints from any mesh in holocap's topology, ground truth and estimates alike.

Regenerate the packaged file with ``python -m holocap.model.body_joints``.
"""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from holocap.model.embedding import fit_vertex_combination
from holocap.model.human_model import HumanModel
from holocap.model.landmarks import LandmarkSet, packaged_landmark_set
from holocap.model.sampling import random_params

SET_NAME = "body_joints"
# SMPL joint name → the MakeHuman bone whose head is that joint.
JOINT_BONES: dict[str, str] = {
    "pelvis": "pelvis.L", "left_hip": "upperleg01.L", "right_hip": "upperleg01.R", "spine1": "spine04",
    "left_knee": "lowerleg01.L", "right_knee": "lowerleg01.R", "spine2": "spine02",
    "left_ankle": "foot.L", "right_ankle": "foot.R", "spine3": "spine01",
    "left_foot": "toe3-1.L", "right_foot": "toe3-1.R", "neck": "neck01",
    "left_collar": "clavicle.L", "right_collar": "clavicle.R", "head": "head",
    "left_shoulder": "upperarm01.L", "right_shoulder": "upperarm01.R",
    "left_elbow": "lowerarm01.L", "right_elbow": "lowerarm01.R",
    "left_wrist": "wrist.L", "right_wrist": "wrist.R",
}
CANDIDATES_PER_JOINT = 300


def body_joint_set() -> LandmarkSet:
    """The packaged benchmark joint set."""
    return packaged_landmark_set(SET_NAME)


def sample_bodies(model: HumanModel, samples: int, generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (S, V, 3) and bone heads (S, J, 3) of random shapes and poses, upright at the origin."""
    vertices, joints = [], []
    with torch.no_grad():
        for _ in range(samples):  # shape is shared by a sequence, so one forward pass per body
            params = random_params(model, 1, generator, pose_std=0.2)
            params = params.replace(global_orient=torch.zeros_like(params.global_orient),
                                    transl=torch.zeros_like(params.transl))
            output = model(params)
            vertices.append(output.vertices[0].double().numpy())
            joints.append(output.joints[0].double().numpy())
    return np.stack(vertices), np.stack(joints)


def fit_body_joint_set(model: HumanModel, samples: int = 64, seed: int = 0) -> tuple[LandmarkSet, dict[str, float]]:
    """Fit the joint set over ``samples`` random bodies.

    Returns the set and each joint's RMS residual (m) on as many held-out bodies.
    """
    generator = torch.Generator().manual_seed(seed)
    vertices, joints = sample_bodies(model, samples, generator)
    held_out_vertices, held_out_joints = sample_bodies(model, samples, generator)
    with torch.no_grad():
        neutral = model(model.neutral_params(1))
    rest, rest_joints = neutral.vertices[0].double().numpy(), neutral.joints[0].double().numpy()
    indices, weights, residuals = [], [], {}
    for name, bone in JOINT_BONES.items():
        bone_index = model.bone_labels.index(bone)
        nearest = np.argsort(np.linalg.norm(rest - rest_joints[bone_index], axis=1))[:CANDIDATES_PER_JOINT]
        chosen, chosen_weights, _ = fit_vertex_combination(vertices, joints[:, bone_index], nearest)
        predicted = (held_out_vertices[:, chosen] * chosen_weights[None, :, None]).sum(axis=1)
        residuals[name] = float(np.sqrt(((predicted - held_out_joints[:, bone_index]) ** 2).sum(axis=1).mean()))
        indices.append(chosen)
        weights.append(chosen_weights)
    landmark_set = LandmarkSet(SET_NAME, tuple(JOINT_BONES), np.stack(indices), np.stack(weights), model.num_vertices)
    return landmark_set, residuals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="default: the packaged data file")
    arguments = parser.parse_args()
    landmark_set, residuals = fit_body_joint_set(HumanModel(), arguments.samples, arguments.seed)
    out = arguments.out or Path(str(resources.files("holocap") / "data" / "landmarks" / f"{SET_NAME}.npz"))
    landmark_set.save(out)
    for name, error in residuals.items():
        print(f"{name:16s} {error * 1000:6.1f} mm RMS (held out)")
    print(f"median {np.median(list(residuals.values())) * 1000:.1f} mm; wrote {out}")


if __name__ == "__main__":
    main()
