"""Throughput of `observe` (MediaPipe Holistic: body + face + hands) on the Pose2Sim demo, and
whether feeding full-resolution frames (face and hand crops cut at full resolution) beats
downscaled frames, judged by cross-view consistency with the Qualisys calibration.

    .venv/bin/python benchmarks/observe_speed.py [--frames 100] [--max-sides none,960] [--workers 1,2] [--save DIR]
        [--mirror off,on]
    .venv/bin/python benchmarks/observe_speed.py --detector-only [--frames 100]

For each path: frames per second per view, end to end (decode + detect, no cache), and the
decode-only rate; then, per landmark group, the leave-one-view-out reprojection error: each
detection is compared with the projection of the point triangulated from the *other* views
(median pixels, and as a fraction of the region's size). ``--mirror off,on`` also runs each path with
``MediaPipeHolistic(mirror_average=True)`` (every frame read mirrored too, the two readings averaged).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from holocap.camera import load_qualisys_calibration, triangulate_tracks
from holocap.io import open_source
from holocap.observe import MediaPipeHolistic, observe

DEMO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pose2sim_demo"
NAMES = ["cam01", "cam02", "cam03", "cam04"]


def leave_one_out(observations, cameras) -> np.ndarray:
    """(F, C, L, 2) detection − projection of the point triangulated from the other views (NaN if unknown)."""
    frames, count, landmarks = observations.shape
    error = np.full((frames, count, landmarks, 2), np.nan)
    sigma = np.maximum(np.nan_to_num(observations.sigma, nan=1.0), 1e-3)
    for c in range(count):
        others = [o for o in range(count) if o != c]
        sub = cameras.select(others)
        for f in range(frames):
            # σ-weighted DLT from every other view (no outlier rejection: this measures the detections).
            points, _, _ = triangulate_tracks(sub, observations.mean[f, others].swapaxes(0, 1),
                                              observations.visible[f, others].T, sigma[f, others].T, np.inf)
            good = np.isfinite(points).all(-1) & observations.visible[f, c]
            if not good.any():
                continue
            projected = cameras.select([c]).project(torch.as_tensor(points[good])[None]).pixels[0].numpy()
            error[f, c, good] = observations.mean[f, c, good] - projected
    return error


def detector_only(videos, frames: int, chunk: int = 20) -> dict:
    """Per view: detection rate on pre-decoded frames, timed in chunks of ``chunk`` frames; the
    best chunk is the figure least disturbed by other jobs on a shared machine."""
    out = {}
    detector = MediaPipeHolistic()
    for video in videos:
        images = [f.image for f in open_source(video).frames(stop=frames)]
        tracker = detector.open_track()
        tracker(images[0])  # graph start-up
        rates, cpu, wall = [], 0.0, 0.0
        for first in range(1, len(images) - chunk + 1, chunk):
            began, began_cpu = time.perf_counter(), time.process_time()
            for image in images[first:first + chunk]:
                tracker(image)
            seconds = time.perf_counter() - began
            rates.append(chunk / seconds)
            cpu, wall = cpu + time.process_time() - began_cpu, wall + seconds
        tracker.close()
        # Cores kept busy by one stream (CPU time of all the process's threads / wall time): what
        # is left of the machine is what a second camera detected at once can use.
        out[video.stem] = {"best_chunk_fps": max(rates), "median_chunk_fps": float(np.median(rates)),
                           "cores_busy": cpu / wall}
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--max-sides", default="none,960")
    parser.add_argument("--workers", default="2", help="cameras detected at once, e.g. 1,2 to compare")
    parser.add_argument("--detector-only", action="store_true",
                        help="only time detection on pre-decoded frames (best and median of 20-frame chunks)")
    parser.add_argument("--save", type=Path, default=None, help="write each path's Observations here")
    parser.add_argument("--mirror", default="off", help="mirror averaging: off, on, or off,on to compare")
    args = parser.parse_args()
    videos = [DEMO / "videos" / f"{n}.mp4" for n in NAMES]
    if args.detector_only:
        print(json.dumps(detector_only(videos, args.frames), indent=1))
        return
    cameras = load_qualisys_calibration(DEMO / "Calib.qca.txt")
    cameras = cameras.select([cameras.names.index(n) for n in NAMES])
    began = time.perf_counter()
    decoded = sum(1 for v in videos for _ in open_source(v).frames(stop=args.frames))
    decode_rate = decoded / (time.perf_counter() - began)
    print(f"decode only: {decode_rate:.1f} frames/s ({decoded} frames)")
    results = {"decode_fps": decode_rate}
    runs = [(side, int(workers), mirror == "on") for side in args.max_sides.split(",")
            for workers in args.workers.split(",") for mirror in args.mirror.split(",")]
    for text, workers, mirror in runs:
        max_side = None if text == "none" else int(text)
        detector = MediaPipeHolistic(max_side=max_side, mirror_average=mirror)
        observations, report = observe(videos, detector, stop=args.frames, cache=False, workers=workers)
        rates = {c.name: c.frames_detected / c.detection_seconds for c in report.cameras}
        total = report.frames_detected / report.detection_seconds
        error = leave_one_out(observations, cameras)
        # fps_overall: view-frames per second of wall time (all cameras); fps_per_view: each camera's
        # own stream, which runs beside another one when workers > 1.
        line = {"workers": workers, "wall_s": report.detection_seconds, "fps_per_view": rates, "fps_overall": total}
        for name, _ in observations.landmark_sets:
            part = observations.set_slice(name)
            e = np.linalg.norm(error[:, :, part], axis=-1)
            seen = observations.visible[:, :, part]
            line[name] = {"detected": int(seen.sum()), "checked": int(np.isfinite(e).sum()),
                          "median_px": float(np.nanmedian(e)) if np.isfinite(e).any() else None}
        line["seen"] = [(c.name, c.frames_with_body, c.frames_with_face, c.frames_with_left_hand,
                         c.frames_with_right_hand) for c in report.cameras]
        run = f"max_side={max_side}, workers={workers}" + (", mirror average" if mirror else "")
        results[run] = line
        print(f"{run}: {report.detection_seconds:.1f} s, {total:.1f} frames/s overall;",
              ", ".join(f"{k} {v:.1f}" for k, v in rates.items()))
        print("  " + json.dumps({k: v for k, v in line.items() if k.startswith("mediapipe") or k == "seen"}))
        if args.save is not None:
            args.save.mkdir(parents=True, exist_ok=True)
            stem = f"demo_max_side_{max_side}_workers_{workers}" + ("_mirror_average" if mirror else "")
            observations.save(args.save / f"{stem}.npz")
            np.save(args.save / f"{stem}_loo_error.npy", error)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
