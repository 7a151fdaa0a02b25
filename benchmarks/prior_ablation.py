"""Single-view capture with the flow pose prior vs the joint-limit prior vs no pose prior.

    .venv/bin/python benchmarks/prior_ablation.py [--sequences 6] [--frames 8] [--iterations 30]

The paper's "No pose prior" ablation, on synthetic detections: held-out CMU motions (trials the
flow never saw: ``split_by_trial(..., 0.2, seed=0)`` as in ``holocap.prior.train``) posed on the
HumanModel, seen by one camera 3 m away; the MediaPipe landmark sets (body, face, hands) are
projected with 2 px Gaussian noise, and the 3D world pose for initialisation is the true body
landmarks with 2 cm noise. Each sequence is captured by ``fit_observations`` three times, with
the same shape and expression priors and E_pose = the flow, the joint limits, or nothing.
Reports PA-MPJPE (per-frame Procrustes) of the 22 benchmark body joints, in mm.

These detections are projections of the model itself (no rendering, no detector error), so the
figure isolates what the prior adds when one view leaves depth ambiguous.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO / ".cache"))
sys.path.insert(0, str(REPO / "tests"))

from holocap.camera import umeyama  # noqa: E402
from holocap.fit.capture import CaptureOptions, default_priors, fit_observations  # noqa: E402
from holocap.model import HumanModel, packaged_landmark_set  # noqa: E402
from holocap.model.body_joints import body_joint_set  # noqa: E402
from holocap.model.motion import load_pose_library, split_by_trial  # noqa: E402
from holocap.observe import Observations  # noqa: E402
from holocap.prior.energies import joint_limit_energy  # noqa: E402
from test_fit import look_at_cameras  # noqa: E402  (the test helper that builds look-at cameras)

SETS = ("mediapipe_body", "mediapipe_face", "mediapipe_left_hand", "mediapipe_right_hand")


def pa_mpjpe(model, estimate, truth) -> float:
    joints = body_joint_set()
    with torch.no_grad():
        a = model(estimate, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
        b = model(truth, landmark_sets=[joints], vertices=False).landmarks["body_joints"].double()
    errors = []
    for frame in range(a.shape[0]):
        scale, rotation, translation = umeyama(a[frame], b[frame])
        errors.append((scale * a[frame] @ rotation.T + translation - b[frame]).norm(dim=-1).mean())
    return float(torch.stack(errors).mean() * 1000)


def observations_of(model, truth, cameras, landmark_sets, rng) -> Observations:
    with torch.no_grad():
        output = model(truth, landmark_sets=landmark_sets, vertices=False)
    points = torch.cat([output.landmarks[s.name] for s in landmark_sets], dim=1).double()
    projection = cameras.project(points[:, None])
    pixels = projection.pixels.numpy() + rng.normal(0.0, 2.0, projection.pixels.shape)
    body = output.landmarks["mediapipe_body"].double()
    hips = body[:, [23, 24]].mean(dim=1, keepdim=True)  # MediaPipe's world origin: the hip centre
    world = torch.einsum("ij,flj->fli", cameras.R[0], body - hips).numpy()[:, None]
    world = world + rng.normal(0.0, 0.02, world.shape)
    return Observations(camera_names=cameras.names, landmark_sets=[(s.name, len(s)) for s in landmark_sets],
                        mean=pixels, sigma=np.full(projection.depth.shape, 2.0),
                        visible=projection.depth.numpy() > 0,
                        timestamps=np.arange(truth.num_frames)[:, None] / 30.0, detector="synthetic projection",
                        world_pose=world, world_pose_labels=list(landmark_sets[0].labels))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=6)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=30)
    arguments = parser.parse_args()
    model = HumanModel()
    library, trials = load_pose_library(model, REPO.parent / "shared" / "data" / "cmu_bvh_samples")
    _, held_out = split_by_trial(trials, 0.2, seed=0)
    rng = np.random.default_rng(0)
    landmark_sets = [packaged_landmark_set(name) for name in SETS]
    cameras = look_at_cameras([[0.0, 1.0, 3.0]], target=(0.0, 0.9, 0.0), size=(1080, 1920))
    base = default_priors()
    variants = {"flow prior": base, "joint-limit prior": {**base, "pose": lambda p: joint_limit_energy(p).sum()},
                "no pose prior": {name: prior for name, prior in base.items() if name != "pose"}}
    results = {name: [] for name in variants}
    starts = rng.choice(len(held_out) - arguments.frames, size=arguments.sequences, replace=False)
    for start in starts:
        frames = held_out[start:start + arguments.frames]
        truth = library.frames(torch.as_tensor(frames))
        # Upright in front of the camera, feet near the floor, turned a little.
        truth = truth.replace(transl=truth.transl - truth.transl[:1] + torch.tensor([0.0, 0.95, 0.0]),
                              global_orient=truth.global_orient)
        observations = observations_of(model, truth, cameras, landmark_sets, rng)
        for name, priors in variants.items():
            capture = fit_observations(model, observations, cameras.image_size.numpy(), landmark_sets, priors,
                                       CaptureOptions(iterations=arguments.iterations, estimate_time_offsets=False))
            results[name].append(pa_mpjpe(model, capture.params, truth))
        print(f"sequence at held-out frame {start}: " + ", ".join(f"{n} {v[-1]:.1f} mm" for n, v in results.items()),
              flush=True)
    print("| pose prior | PA-MPJPE body (mm), mean over sequences | median |")
    print("|---|---:|---:|")
    for name, values in results.items():
        print(f"| {name} | {np.mean(values):.1f} | {np.median(values):.1f} |")


if __name__ == "__main__":
    main()
