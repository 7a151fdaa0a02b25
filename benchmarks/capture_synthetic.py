"""Capture on synthetic renders with exact ground truth: body joint errors for 4, 3, 2 and 1 views.

    .venv/bin/holocap synth --out out/synth_capture --scenes 2 --views 4 --frames 12 --res 384 \\
        --samples 4 --seed 20260101
    .venv/bin/python benchmarks/capture_synthetic.py out/synth_capture [--iterations 30]

For every scene of a ``holocap synth`` dataset (the full benchmark set of
``benchmarks/synthetic/make_benchmark_set.py`` works too), MediaPipe Holistic observes each
view's rendered frames, then ``fit_observations`` captures the person from the first 4, 3, 2 and
1 views, without the cameras. Errors on the 22 benchmark body joints against the renders' ground
truth, in mm:

* multi-view: the capture's world is only defined up to a similarity (no calibration), so one
  similarity per sequence — fitted on the estimated camera centres onto the true ones — maps
  it onto the ground truth, and the MPJPE is measured without any per-frame alignment;
* every view count: PA-MPJPE (per-frame Procrustes) and the pelvis-aligned MPJPE, the latter in
  the reference camera's frame.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO / ".cache"))

from holocap.camera import load_cameras_json, umeyama  # noqa: E402
from holocap.fit.capture import CaptureOptions, default_priors, fit_observations  # noqa: E402
from holocap.model import HumanModel  # noqa: E402
from holocap.model.body_joints import body_joint_set  # noqa: E402
from holocap.observe import observe  # noqa: E402


def view_folders(scene: Path, cameras: list[str], scratch: Path) -> list[Path]:
    """One folder of frames per camera (links to the renders), as ``holocap.io`` reads them."""
    folders = []
    for index, name in enumerate(cameras):
        folder = scratch / scene.name / name
        folder.mkdir(parents=True, exist_ok=True)
        for image in sorted((scene / "frames").glob(f"*_cam{index}.png")):
            link = folder / image.name
            if not link.exists():
                link.symlink_to(image.resolve())
        folders.append(folder)
    return folders


def in_camera(points: np.ndarray, cameras, name: str) -> np.ndarray:
    """(F, L, 3) world points in the coordinates of camera ``name``."""
    index = cameras.names.index(name)
    R, t = cameras.R[index].double().numpy(), cameras.t[index].double().numpy()
    return points @ R.T + t


def errors(estimate: np.ndarray, truth: np.ndarray, world: tuple | None, estimate_in_camera: np.ndarray,
           truth_in_camera: np.ndarray) -> dict[str, float]:
    """Joint errors (mm) of (F, 22, 3) estimates against the truth.

    The pelvis-aligned error compares both in the reference camera's frame (the only frame the
    two worlds share without calibration)."""
    result = {}
    if world is not None:
        scale, rotation, translation = world
        mapped = scale * estimate @ rotation.T + translation
        result["mpjpe_camera_aligned"] = float(np.linalg.norm(mapped - truth, axis=-1).mean() * 1000)
    pa = []
    for a, b in zip(estimate, truth):
        s, r, t = umeyama(torch.as_tensor(a), torch.as_tensor(b))
        pa.append(np.linalg.norm((s * torch.as_tensor(a) @ r.T + t).numpy() - b, axis=-1).mean())
    result["pa_mpjpe"] = float(np.mean(pa) * 1000)
    offset = estimate_in_camera[:, :1] - truth_in_camera[:, :1]
    result["pelvis_aligned_mpjpe"] = float(np.linalg.norm(estimate_in_camera - offset - truth_in_camera,
                                                          axis=-1).mean() * 1000)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--iterations", type=int, default=30)
    arguments = parser.parse_args()
    model = HumanModel()
    joints = body_joint_set()
    priors = default_priors()
    table: dict[int, list[dict]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        for scene in sorted(arguments.dataset.glob("scene_*")):
            info = json.loads((scene / "scene.json").read_text())
            cameras = load_cameras_json(scene / "cameras.json")
            names = list(info["camera_names"])
            frames = sorted((scene / "frames").glob("[0-9][0-9][0-9][0-9][0-9][0-9].npz"))
            truth = np.stack([np.load(frame)["body_joints"] for frame in frames]).astype(np.float64)
            observations, _ = observe(view_folders(scene, names, Path(scratch)), progress=False)
            for count in range(len(names), 0, -1):
                chosen = list(range(count))
                subset = observations.select_cameras(chosen)
                sizes = cameras.image_size.numpy()[chosen]
                try:
                    capture = fit_observations(model, subset, sizes, priors=priors,
                                               options=CaptureOptions(iterations=arguments.iterations,
                                                                      estimate_time_offsets=False))
                except Exception as error:  # a failed capture is a result, not a crash of the benchmark
                    print(f"{scene.name}, {count} views: capture failed: {error}")
                    continue
                with torch.no_grad():
                    estimate = model(capture.params, landmark_sets=[joints], vertices=False).landmarks["body_joints"]
                estimate = estimate.double().numpy()
                world = None
                if len(capture.cameras) >= 3:
                    true_centres = cameras.select(list(capture.cameras.names)).centers.double()
                    world = tuple(x.numpy() for x in umeyama(capture.cameras.centers.double(), true_centres))
                reference = capture.summary["reference_camera"]
                result = errors(estimate, truth[: len(estimate)], world,
                                in_camera(estimate, capture.cameras, reference),
                                in_camera(truth[: len(estimate)], cameras, reference))
                table.setdefault(count, []).append(result)
                print(f"{scene.name}, {count} views: " + ", ".join(f"{k} {v:.1f}" for k, v in result.items()),
                      flush=True)
    print("| views | MPJPE, camera-aligned (mm) | PA-MPJPE (mm) | pelvis-aligned MPJPE (mm) | sequences |")
    print("|---:|---:|---:|---:|---:|")
    for count in sorted(table, reverse=True):
        rows = table[count]

        def mean(key):
            values = [row[key] for row in rows if key in row]
            return f"{np.mean(values):.1f}" if values else "—"

        print(f"| {count} | {mean('mpjpe_camera_aligned')} | {mean('pa_mpjpe')} | {mean('pelvis_aligned_mpjpe')} "
              f"| {len(rows)} |")


if __name__ == "__main__":
    main()
