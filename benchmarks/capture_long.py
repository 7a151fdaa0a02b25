"""Long captures: time and peak memory of the fit, in windows and all at once, as frames grow.

    .venv/bin/python benchmarks/capture_long.py [--frames 100,300] [--window 100] [--overlap 20]

A long video is made from the embedded Pose2Sim sample (4 views × 100 frames, MediaPipe
detections from the observe cache): its detections played forwards, backwards, forwards … so the
motion stays continuous, for F frames. Each (F, mode) runs in a fresh process, which reports the
fit's seconds and the process's peak resident memory (the model's own footprint included; the
baseline line gives that footprint alone). "windows" fits in windows of ``--window`` frames sharing
``--overlap``; "whole" fits every frame at once (``CaptureOptions(window=None)``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO / ".cache"))


def long_observations(frames: int):
    """The sample's detections played back and forth to ``frames`` frames (timestamps regular)."""
    from holocap.cli import embedded_sample_videos
    from holocap.observe import observe

    observations, _ = observe(embedded_sample_videos(), progress=False)
    count = observations.shape[0]
    period = 2 * (count - 1)
    phase = np.arange(frames) % period
    order = np.where(phase < count, phase, period - phase)
    long = observations.select_frames(order)
    step = float(np.median(np.diff(observations.timestamps[:, 0])))
    long.timestamps = np.tile((np.arange(frames) * step)[:, None], (1, observations.shape[1]))
    return long


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def run_one(frames: int, window: int | None, overlap: int) -> dict:
    from holocap.cli import embedded_sample_videos
    from holocap.fit.capture import CaptureOptions, default_priors, fit_observations
    from holocap.io import open_source
    from holocap.model import HumanModel

    model = HumanModel()
    observations = long_observations(frames) if frames else None
    if observations is None:  # the baseline: the model and the detections loaded, nothing fitted
        long_observations(2)
        return {"peak_rss_mb": peak_rss_mb()}
    sizes = np.array([open_source(path).size for path in embedded_sample_videos()])
    start = time.perf_counter()
    capture = fit_observations(model, observations, sizes, priors=default_priors(),
                               options=CaptureOptions(window=window, overlap=overlap))
    return {"seconds": time.perf_counter() - start, "peak_rss_mb": peak_rss_mb(),
            "median_reprojection_px": float(np.nanmedian(capture.reprojection_error_px)),
            "windows": len(capture.summary.get("windows", [])) or 1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="100,300", help="comma-separated sequence lengths")
    parser.add_argument("--window", type=int, default=100)
    parser.add_argument("--overlap", type=int, default=20)
    parser.add_argument("--one", nargs=2, metavar=("FRAMES", "WINDOW"), help=argparse.SUPPRESS)
    arguments = parser.parse_args()
    if arguments.one is not None:
        frames, window = int(arguments.one[0]), int(arguments.one[1])
        print(json.dumps(run_one(frames, window or None, arguments.overlap)))
        return
    runs = [("baseline", 0, 0)]
    for frames in map(int, arguments.frames.split(",")):
        runs += [("windows", frames, arguments.window), ("whole", frames, 0)]
    print("| frames | mode | fit (s) | peak memory (MB) | median reprojection (px) | windows |")
    print("|---:|---|---:|---:|---:|---:|")
    for mode, frames, window in runs:
        command = [sys.executable, __file__, "--one", str(frames), str(window), "--overlap", str(arguments.overlap)]
        result = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
        print(f"| {frames or '—'} | {mode} | {result.get('seconds', float('nan')):.1f} | {result['peak_rss_mb']:.0f} | "
              f"{result.get('median_reprojection_px', float('nan')):.1f} | {result.get('windows', '—')} |", flush=True)


if __name__ == "__main__":
    main()
