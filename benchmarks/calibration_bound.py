"""How well can the Pose2Sim demo's detections calibrate its cameras at all?

    .venv/bin/python benchmarks/calibration_bound.py [--observations out/pose2sim/observations.npz]
        [--sets mediapipe_body,mediapipe_left_hand,...]

Starts ``holocap.camera.refine_rig`` (the capture's bundle adjustment of the detections) at the
true Qualisys calibration — lens distortion included, so the detections are undistorted with the
true lens model — and lets it converge: extrinsics only, each focal length free, and one factor on
all focal lengths (the demo's four cameras are of one model: their true focal lengths agree within
0.5%). If the detections were unbiased, it would stay at the truth; how far it moves, and whether
it ends at a lower cost than the truth's, bounds what any calibration that minimises the
detections' reprojection error can reach on this clip. Errors as in ``capture_pose2sim.py`` (similarity
alignment of the camera centres). The observations are those ``capture_pose2sim.py`` (or
``holocap capture`` of the embedded sample) wrote; their time offsets are not applied. ``--sets``
keeps only those landmark sets' detections (default: all), to see whether some landmarks are
less biased than others.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO / ".cache"))

from capture_pose2sim import SAMPLE, camera_errors  # noqa: E402
from holocap.camera import load_qualisys_calibration, refine_rig  # noqa: E402
from holocap.observe import Observations  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--observations", type=Path, default=REPO / "out" / "pose2sim" / "observations.npz")
    parser.add_argument("--sets", type=str, default=None, help="comma-separated landmark sets to use (default: all)")
    arguments = parser.parse_args()
    observations = Observations.load(arguments.observations)
    visible = observations.visible.copy()
    if arguments.sets is not None:
        kept = arguments.sets.split(",")
        names = [name for name, _ in observations.landmark_sets]
        if unknown := sorted(set(kept) - set(names)):
            parser.error(f"unknown landmark sets {unknown}; the observations have {names}")
        for name in names:
            if name not in kept:
                visible[:, :, observations.set_slice(name)] = False
    truth = load_qualisys_calibration(SAMPLE / "Calib.qca.txt")
    truth = type(truth)(list(observations.camera_names), truth.K, truth.dist, truth.R, truth.t, truth.image_size,
                        truth.time_offset)  # the calibration's cameras are cam01..cam04 in this order
    frames, count, landmarks = observations.shape

    def tracks(array: np.ndarray) -> np.ndarray:
        return np.swapaxes(array, 1, 2).reshape(frames * landmarks, count, *array.shape[3:])

    results = {}
    variants = {"extrinsics": {"refine_focal": False},
                "extrinsics and focal lengths": {"refine_focal": True},
                "extrinsics and one focal factor for all cameras": {"refine_focal": True, "shared_focal": True}}
    for name, focal in variants.items():
        result = refine_rig(truth, tracks(observations.mean), tracks(visible), tracks(observations.sigma),
                            reference=0, max_evaluations=200, **focal)
        errors = camera_errors(result.cameras, truth)
        results[name] = {"cost_at_truth": result.cost_before, "cost_converged": result.cost_after,
                         "tracks": result.points, "rotation_deg": errors["rotation_deg"],
                         "centre_percent": errors["centre_percent"],
                         "focal_percent": [row[0] for row in errors["focal_percent"]]}
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
