"""Real-data benchmark: calibration-free capture of the Pose2Sim demo vs its Qualisys calibration.

    .venv/bin/python benchmarks/capture_pose2sim.py [--out out/pose2sim] [--reuse] [--no-time-offsets] [--temporal W]
        [--same-lens] [--single-reading]

Runs ``holocap capture`` on the 4 demo videos without their calibration (``--reuse`` reads an
existing OUT/ instead; ``--same-lens`` tells it the four cameras are one model, as they are:
their focal lengths agree within 0.5%), then compares with the Qualisys calibration
(``../shared/data/pose2sim_demo/Calib.qca.txt``, or the embedded copy):

* cameras after a similarity alignment of the estimated camera centres onto the true ones:
  rotation error (deg), camera-centre error (% of the mean camera distance to the volume
  centre), focal error (%);
* 3D body: the fitted MediaPipe body landmarks vs the triangulation of the same detections
  with the Qualisys cameras, after a similarity alignment (MPJPE, mm);
* time per stage, from summary.json.
Goals (issue 5): rotation ≤ 2°, centre ≤ 3 %, focal ≤ 3 %, whole capture ≤ 60 s.
"""

from __future__ import annotations

import argparse
import json
import os
from importlib import resources
from pathlib import Path

import numpy as np
import roma
import torch

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO / ".cache"))

from detector_options import add_reading_options  # noqa: E402
from holocap.camera import load_qualisys_calibration, triangulate_tracks, umeyama  # noqa: E402
from holocap.fit.capture import Capture, CaptureOptions, capture_inputs  # noqa: E402
from holocap.fit.solver import FitWeights  # noqa: E402
from holocap.model import HumanModel, packaged_landmark_set  # noqa: E402
from holocap.observe import MediaPipeHolistic, Observations  # noqa: E402

SAMPLE = Path(str(resources.files("holocap") / "data" / "samples" / "pose2sim_demo"))


def camera_errors(estimated, reference) -> dict:
    """Similarity-align estimated camera centres onto the reference ones, then compare."""
    scale, rotation, translation = umeyama(estimated.centers.double(), reference.centers.double())
    aligned = estimated.transform_world(rotation, translation, scale)
    rotation_error = np.degrees(roma.rotmat_geodesic_distance(aligned.R.double(), reference.R.double()).numpy())
    volume_centre = reference.centers.double().mean(0)  # cameras surround the volume
    distance = (reference.centers.double() - volume_centre).norm(dim=-1).mean()
    centre_error = ((aligned.centers.double() - reference.centers.double()).norm(dim=-1) / distance * 100).numpy()
    focal_error = ((estimated.focal.double() / reference.focal.double() - 1) * 100).numpy()
    return {"rotation_deg": rotation_error.tolist(), "centre_percent": centre_error.tolist(),
            "focal_percent": focal_error.tolist(), "similarity_scale": float(scale)}


def body_error(model, capture: Capture, observations: Observations, reference_cameras) -> float:
    """MPJPE (mm) of the fitted body landmarks vs triangulation with the reference calibration."""
    body = packaged_landmark_set("mediapipe_body")
    rows = observations.set_slice("mediapipe_body")
    order = [observations.camera_names.index(name) for name in capture.cameras.names]
    cameras = reference_cameras.select([reference_cameras.names.index(name) for name in capture.cameras.names])
    pixels = observations.mean[:, order][:, :, rows]
    visible = observations.visible[:, order][:, :, rows]
    frames, count, landmarks = visible.shape
    # Views must agree within 10 px (4σ of 2.5 px): the triangulation of the detections themselves.
    points, _, _ = triangulate_tracks(cameras, np.swapaxes(pixels, 1, 2).reshape(-1, count, 2),
                                      np.swapaxes(visible, 1, 2).reshape(-1, count), np.full((frames * landmarks, count), 2.5))
    points = points.reshape(frames, landmarks, 3)
    with torch.no_grad():
        fitted = model(capture.params, landmark_sets=[body], vertices=False).landmarks["mediapipe_body"]
    fitted = fitted.double().numpy()
    mask = np.isfinite(points).all(-1)
    target = torch.as_tensor(points[mask])
    scale, rotation, translation = umeyama(torch.as_tensor(fitted[mask]), target)
    aligned = scale * torch.as_tensor(fitted[mask]) @ rotation.T + translation
    return float((aligned - target).norm(dim=-1).mean() * 1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "out" / "pose2sim")
    parser.add_argument("--reuse", action="store_true", help="read OUT/ instead of capturing again")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--no-time-offsets", action="store_true", help="assume synchronised cameras")
    parser.add_argument("--temporal", type=float, default=None, help="FitWeights.temporal (default: the shipped one)")
    parser.add_argument("--same-lens", action="store_true", help="the four cameras are one model: one field of view")
    add_reading_options(parser)
    arguments = parser.parse_args()
    videos = sorted((SAMPLE / "videos").glob("*.mp4"))
    model = HumanModel()
    if not arguments.reuse:
        weights = FitWeights() if arguments.temporal is None else FitWeights(temporal=arguments.temporal)
        capture_inputs(videos, arguments.out, CaptureOptions(iterations=arguments.iterations,
                                                                 estimate_time_offsets=not arguments.no_time_offsets,
                                                                 weights=weights, same_lens=arguments.same_lens),
                       model=model, detector=MediaPipeHolistic(mirror_average=arguments.mirror_average))
    capture = Capture.load(arguments.out)
    observations = Observations.load(arguments.out / "observations.npz")
    # The videos are named cam01..cam04; the calibration's cameras are in the same order.
    reference = load_qualisys_calibration(SAMPLE / "Calib.qca.txt")
    reference = type(reference)([path.stem for path in videos], reference.K, reference.dist, reference.R,
                                reference.t, reference.image_size, reference.time_offset)
    selected = reference.select([reference.names.index(name) for name in capture.cameras.names])
    result = {"cameras": camera_errors(capture.cameras, selected),
              "body_mpjpe_mm": body_error(model, capture, observations, reference),
              "timings_s": capture.summary["timings_s"],
              "reprojection_error_px": capture.summary["reprojection_error_px"],
              "time_offsets_s": capture.summary["time_offsets_s"]}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
