"""Calibrate and check the σ model of MediaPipe Holistic on the Pose2Sim demo (real video).

    .venv/bin/python benchmarks/observe_sigma_calibration.py [--frames 100] [--write]

Ground truth here is a proxy: each detection is compared with the projection of the point
triangulated (linear DLT, known Qualisys cameras) from the *other three* views. The proxy's own
error (triangulation from noisy detections, calibration, synchronisation) is part of the measured
error, so σ comes out somewhat pessimistic. The shipped model comes from synthetic renders with exact
ground truth (``observe_synthetic.py --write-sigma``); this script checks it on real video
(``shipped_model_all_frames``).

The model is fitted on alternate blocks of 10 frames and reported on the others (RMS of the
per-coordinate normalised error, 1 = calibrated; goal 0.8-1.25), then refitted on all frames;
``--write`` ships that fit instead, as src/holocap/data/observe/sigma_mediapipe_holistic.npz (the
body's and hands' σ until the seventh session).
Detections are cached (holocap's observe cache), so re-runs only redo the fit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from holocap.camera import load_qualisys_calibration
from holocap.observe import MediaPipeHolistic, SigmaModel, calibration_report, fit_sigma_model, observe
from holocap.observe.sigma import packaged_sigma_model

sys_path = Path(__file__).resolve().parent
import sys  # noqa: E402

sys.path.insert(0, str(sys_path))
from observe_speed import DEMO, NAMES, leave_one_out  # noqa: E402

BLOCK = 10
TARGET = Path(__file__).resolve().parents[1] / "src" / "holocap" / "data" / "observe" / "sigma_mediapipe_holistic.npz"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    detector = MediaPipeHolistic()
    guess = SigmaModel.uniform(detector.landmark_sets)
    observations, report = observe([DEMO / "videos" / f"{n}.mp4" for n in NAMES], detector, guess,
                                   stop=args.frames, progress=True)
    cameras = load_qualisys_calibration(DEMO / "Calib.qca.txt")
    cameras = cameras.select([cameras.names.index(n) for n in NAMES])
    observations.sigma[:] = np.where(observations.visible, 1.0, np.nan)   # unweighted triangulation
    error = leave_one_out(observations, cameras)
    frames, count, landmarks = observations.shape
    confidence = report.raw["confidence"].reshape(frames * count, landmarks)
    scale = report.raw["region_scale"].reshape(frames * count, -1)
    error = error.reshape(frames * count, landmarks, 2)
    mask = observations.visible.reshape(frames * count, landmarks) & np.isfinite(error).all(-1)
    block = (np.arange(frames) // BLOCK) % 2 == 0          # alternating blocks of BLOCK frames
    train, test = np.repeat(block, count), np.repeat(~block, count)
    source = (f"Pose2Sim demo, leave-one-view-out triangulation proxy, {args.frames} frames x 4 views "
              "(benchmarks/observe_sigma_calibration.py)")
    fitted = fit_sigma_model(detector.landmark_sets, confidence[train], scale[train], error[train], mask[train],
                             source=source)
    results = {"held_out_blocks": calibration_report(fitted, confidence[test], scale[test], error[test],
                                                          mask[test]),
               "uncalibrated_guess_held_out": calibration_report(guess, confidence[test], scale[test],
                                                                    error[test], mask[test]),
               # The σ model holocap ships now (docs/BENCHMARKS.md says where it was fitted), on every frame.
               "shipped_model_all_frames": calibration_report(packaged_sigma_model(detector.sigma_name,
                                                                                   detector.landmark_sets),
                                                              confidence, scale, error, mask)}
    final = fit_sigma_model(detector.landmark_sets, confidence, scale, error, mask, source=source)
    results["slopes"] = dict(zip([n for n, _ in detector.landmark_sets], np.round(final.slope, 3).tolist()))
    index = final.set_index
    results["median_relative_sigma"] = {n: float(np.exp(np.median(final.log_scale[index == i])))
                                        for i, (n, _) in enumerate(detector.landmark_sets)}
    # Groups never seen in the demo (the faces are blurred) keep the uncalibrated guess.
    for i, (name, _) in enumerate(detector.landmark_sets):
        if not mask[:, index == i].any():
            final.log_scale[index == i] = guess.log_scale[index == i]
            final.slope[i] = guess.slope[i]
            results.setdefault("uncalibrated_sets", []).append(name)
    print(json.dumps(results, indent=1))
    if args.write:
        final.save(TARGET)
        print(f"wrote {TARGET.relative_to(Path(__file__).resolve().parents[1])}")


if __name__ == "__main__":
    main()
