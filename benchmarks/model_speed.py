"""HumanModel forward+backward cost: full mesh vs raw Anny, and landmarks only.

    .venv/bin/python benchmarks/model_speed.py [--repeats 5] [--frames 1 16 100]

For each frame count F it times one forward pass and one backward pass of a scalar loss,
with every parameter requiring gradients:
  * raw Anny: ``anny.Anny.forward`` on the same rig, as Anny is called (pose as 4x4 deltas,
    phenotypes, local changes and facial actions batched per frame), float32;
  * HumanModel, full mesh (13,718 vertices);
  * HumanModel, landmarks only (the 22 benchmark body joints plus a 553-point set of the
    size and layout of MediaPipe Holistic's: 33 body, 478 head, 2 x 21 hand points, each on
    4 random vertices of that part).
Reports the best of the repeats, in milliseconds, and the ratios the foundation issue asks for.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import roma
import torch

os.environ.setdefault("HOLOCAP_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".cache"))

from holocap.model import HumanModel, LandmarkSet  # noqa: E402
from holocap.model.body_joints import body_joint_set  # noqa: E402
from holocap.model.human_model import build_anny_model  # noqa: E402
from holocap.model.sampling import random_params  # noqa: E402

def mediapipe_sized_set(model: HumanModel, seed: int = 0) -> LandmarkSet:
    """A stand-in of MediaPipe Holistic's size and layout: 33 points on the body, 478 on the
    head, 21 on each hand (random vertices of those parts, random convex weights)."""
    rng = np.random.default_rng(seed)
    main_bone = model.vertex_bone_indices.gather(1, model.vertex_bone_weights.argmax(dim=1, keepdim=True))[:, 0]
    part = np.array([model._bone_part(int(bone)) for bone in main_bone])
    rows = []
    for name, count in (("body", 33), ("head", 478), ("left_hand", 21), ("right_hand", 21)):
        rows.append(rng.choice(np.flatnonzero(part == name), size=(count, 4)))
    indices = np.concatenate(rows)
    weights = rng.dirichlet(np.ones(4), size=len(indices))
    return LandmarkSet("mediapipe_sized", tuple(f"p{i}" for i in range(len(indices))), indices, weights,
                       model.num_vertices)


def best_ms(step, repeats: int) -> float:
    """Best of ``repeats`` timings: as timeit advises, the minimum is the figure least disturbed
    by other work on the machine (this 2-core machine is often shared)."""
    step()  # warm-up: kernel compilation, caches
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def raw_anny_step(anny_model, frames: int):
    generator = torch.Generator().manual_seed(0)
    rotvecs = (0.2 * torch.randn(frames, len(anny_model.bone_labels), 3, generator=generator)).requires_grad_(True)
    phenotypes = torch.full((frames, len(anny_model.phenotype_labels)), 0.5, requires_grad=True)
    local = torch.zeros(frames, len(anny_model.local_change_labels), requires_grad=True)
    facial = torch.zeros(frames, len(anny_model.facial_action_labels), requires_grad=True)

    def step():
        deltas = roma.Rigid(roma.rotvec_to_rotmat(rotvecs), torch.zeros(frames, rotvecs.shape[1], 3))
        output = anny_model(deltas.to_homogeneous(), phenotype_kwargs=phenotypes, local_changes_kwargs=local,
                            facial_actions=facial)
        output["vertices"].square().sum().backward()

    return step


def holocap_step(model: HumanModel, frames: int, landmark_sets, vertices: bool):
    params = random_params(model, frames, torch.Generator().manual_seed(0)).map(
        lambda t: t.clone().requires_grad_(True))

    def step():
        output = model(params, landmark_sets=landmark_sets, vertices=vertices, validate=False)
        loss = sum(points.square().sum() for points in output.landmarks.values())
        if vertices:
            loss = loss + output.vertices.square().sum()
        loss.backward()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--frames", type=int, nargs="+", default=[1, 16, 100])
    arguments = parser.parse_args()
    torch.manual_seed(0)
    model = HumanModel()
    raw_anny = build_anny_model().to(torch.float32)  # its own copy: .to() converts in place
    landmark_sets = [body_joint_set(), mediapipe_sized_set(model)]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("| frames | raw Anny full mesh (ms) | HumanModel full mesh (ms) | overhead | "
          "landmarks only (ms) | full / landmarks |")
    print("|---:|---:|---:|---:|---:|---:|")
    for frames in arguments.frames:
        raw = best_ms(raw_anny_step(raw_anny, frames), arguments.repeats)
        full = best_ms(holocap_step(model, frames, landmark_sets, vertices=True), arguments.repeats)
        sparse = best_ms(holocap_step(model, frames, landmark_sets, vertices=False), arguments.repeats)
        print(f"| {frames} | {raw:.1f} | {full:.1f} | {full / raw:.2f}x | {sparse:.1f} | {full / sparse:.1f}x |")


if __name__ == "__main__":
    main()
