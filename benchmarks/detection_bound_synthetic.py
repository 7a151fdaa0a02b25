"""What MediaPipe's detections on the synthetic renders allow at best, with the true cameras.

    .venv/bin/python benchmarks/detection_bound_synthetic.py out/synth_small_v2 [--json F] [--single-reading]

For every scene of a ``holocap.synth`` dataset, the detections that ``capture_synthetic.py``
fits (MediaPipe Holistic) are compared with the renders' exact ground truth, using the true
cameras — what no calibration-free capture has — and the true left/right labels: a view's
reading of a frame counts as swapped where its body landmarks, sides exchanged, lie nearer the
true mesh's projected landmarks (mean pixel distance). The figures are

* **relabelling**: per view, how many frames the detector read swapped, and how many the capture's
  relabelling (``relabel_swapped_readings``, with the true intrinsics) flips, rightly or wrongly;

* **triangulation**: each frame's 33 body landmarks triangulated from all views
  (``triangulate_tracks``, the capture's consensus triangulation) against the true mesh's
  embedded landmarks: PA-MPJPE (per-frame similarity, mm) over all 33 and over the limbs'
  12 (shoulders to wrists, hips to ankles), and the median error per landmark (mm);
* **rig**: the capture's bundle adjustment of the detections (``refine_rig``, the same tracks:
  body and hands, no face mesh) started at the true cameras, extrinsics only and with each focal
  length free: how far from the truth the detections pull it (largest rotation error relative to
  the reference camera, degrees; largest focal error, %).

* **crop correlation**: per landmark set, the intraclass correlation ρ of the detections' errors
  (against the true mesh's embedded landmarks, in units of each detection's σ) within one view's
  reading of a frame, from how much the set's mean error exceeds what independent errors would
  leave (view-frames with 5 or more points seen, errors beyond 6 σ left out); its design effect
  1 + (n − 1) ρ says how many independent readings n correlated points are worth, and the σ factor
  √(design effect / the body's) is what ``FitWeights.face_sigma_scale`` is set from.

Neither the body model nor its priors take part: the figures bound what fitting these
detections' reprojection can reach, scene by scene, and set the capture's errors
(``capture_synthetic.py``) against them.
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

from capture_synthetic import procrustes_error, rig_rotation_error, view_folders  # noqa: E402
from detector_options import add_reading_options  # noqa: E402
from holocap.camera import load_cameras_json, refine_rig, triangulate_tracks  # noqa: E402
from holocap.fit.capture import _as_tracks, _rig_visible  # noqa: E402
from holocap.fit.mirror import mirror_permutation, relabel_swapped_readings, with_sides_exchanged  # noqa: E402
from holocap.model import HumanModel, HumanParams  # noqa: E402
from holocap.model.landmarks import packaged_landmark_set  # noqa: E402
from holocap.observe import MediaPipeHolistic, observe  # noqa: E402

BODY = "mediapipe_body"
# MediaPipe's shoulders, elbows, wrists, hips, knees and ankles.
LIMBS = [11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28]


def true_swaps(observations, cameras, truth: np.ndarray) -> np.ndarray:
    """(F, C) True where a view read the frame's body with left and right exchanged.

    truth: (F, 33, 3) the true mesh's body landmarks in the world."""
    frames, count = observations.shape[:2]
    rows = observations.set_slice(BODY)
    pixels = cameras.project(torch.as_tensor(truth[:frames, None]).expand(frames, count, -1, 3)).pixels.numpy()
    mirror = mirror_permutation([packaged_landmark_set(BODY)])
    detected, visible = observations.mean[:, :, rows], observations.visible[:, :, rows]

    def distance(order: np.ndarray) -> np.ndarray:
        gaps = np.linalg.norm(detected[:, :, order] - pixels, axis=-1)
        return np.nanmean(np.where(visible[:, :, order], gaps, np.nan), axis=-1)

    with np.errstate(invalid="ignore"):  # views that saw no landmark compare as not swapped
        return distance(mirror) < distance(np.arange(rows.stop - rows.start))


def triangulation_errors(observations, cameras, truth: np.ndarray) -> dict:
    """PA-MPJPE (mm) of the body landmarks triangulated with the true cameras, and per-landmark medians.

    truth: (F, 33, 3) the true mesh's body landmarks."""
    rows = observations.set_slice(BODY)
    frames, landmarks = observations.shape[0], rows.stop - rows.start
    points, accepted, _ = triangulate_tracks(cameras, *(_as_tracks(array[:, :, rows]) for array in (
        observations.mean, observations.visible, observations.sigma)))
    points, accepted = points.reshape(frames, landmarks, 3), accepted.reshape(frames, landmarks)
    complete = accepted.all(axis=1)  # a per-frame similarity needs the same points in every frame
    error = np.where(accepted, np.linalg.norm(points - truth[:frames], axis=-1) * 1000, np.nan)
    return {"frames_complete": int(complete.sum()), "frames": frames,
            "pa_mpjpe_landmarks": procrustes_error(points[complete], truth[:frames][complete]),
            "pa_mpjpe_limbs": procrustes_error(points[complete][:, LIMBS], truth[:frames][complete][:, LIMBS]),
            "median_error_per_landmark_mm": np.round(np.nanmedian(error, axis=0), 1).tolist()}


# Normalised errors beyond this many σ are gross failures, which the fit's robust loss caps; they
# would swamp the correlation of ordinary errors.
GROSS_ERROR_SIGMA = 6.0


def crop_error_moments(observations, cameras, truth: dict[str, np.ndarray]) -> dict[str, list[tuple]]:
    """Per set and view-frame with 5 or more points seen: (squared mean of the normalised errors,
    mean squared normalised error, points) — the moments ``crop_correlation`` pools.

    truth: per set, (F, L, 3) the true mesh's embedded landmarks in the world."""
    frames, count = observations.shape[:2]
    moments: dict[str, list[tuple]] = {}
    for name, points in truth.items():
        rows = observations.set_slice(name)
        pixels = cameras.project(torch.as_tensor(points[:frames, None]).expand(frames, count, -1, 3)).pixels.numpy()
        normalised = (observations.mean[:, :, rows] - pixels) / observations.sigma[:, :, rows, None]
        for frame, view in zip(*np.nonzero(observations.visible[:, :, rows].sum(-1) >= 5)):
            errors = normalised[frame, view][observations.visible[frame, view, rows]]
            errors = errors[np.linalg.norm(errors, axis=-1) < GROSS_ERROR_SIGMA]
            if len(errors) >= 5:  # per axis: E[mean²] = σ²(ρ + (1 − ρ) / n) for equicorrelated errors
                moments.setdefault(name, []).append(((errors.mean(0) ** 2).mean(), (errors ** 2).mean(), len(errors)))
    return moments


def crop_correlation(moments: dict[str, list[tuple]]) -> dict[str, dict]:
    """Intraclass correlation, design effect and σ factor relative to the body, per set."""
    result = {}
    for name, rows in moments.items():
        mean_squared, squared, points = np.mean(np.asarray(rows, dtype=float), axis=0)
        rho = (mean_squared / squared - 1 / points) / (1 - 1 / points)
        result[name] = {"view_frames": len(rows), "points": float(points), "rho": float(rho),
                        "design_effect": float(1 + (points - 1) * rho)}
    for row in result.values():
        row["sigma_factor_vs_body"] = float(np.sqrt(row["design_effect"] / result[BODY]["design_effect"]))
    return result


def rig_errors(observations, cameras, reference: int) -> dict:
    """The bundle adjustment started at the true rig: where it ends, extrinsics only and focal lengths free."""
    result = {}
    for name, refine_focal in (("extrinsics", False), ("focal_free", True)):
        refined = refine_rig(cameras, _as_tracks(observations.mean), _as_tracks(_rig_visible(observations)),
                             _as_tracks(observations.sigma), reference=reference, refine_focal=refine_focal,
                             max_evaluations=200)
        focal = (refined.cameras.focal.double() / cameras.focal.double() - 1).abs().max()
        result[name] = {"rotation_max_deg": rig_rotation_error(refined.cameras, cameras, cameras.names[reference]),
                        "focal_max_percent": float(focal * 100),
                        "cost_at_truth": refined.cost_before, "cost_converged": refined.cost_after}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--json", type=Path, default=None, help="write every scene's figures and the crop correlation here")
    add_reading_options(parser)
    arguments = parser.parse_args()
    detector = MediaPipeHolistic(mirror_average=arguments.mirror_average)
    model = HumanModel()
    rows, moments = [], {}
    with tempfile.TemporaryDirectory() as scratch:
        for scene in sorted(arguments.dataset.glob("scene_*")):
            info = json.loads((scene / "scene.json").read_text())
            names = list(info["camera_names"])
            cameras = load_cameras_json(scene / "cameras.json")
            observations, _ = observe(view_folders(scene, names, Path(scratch)), detector, progress=False)
            if len(observations.timestamps) < info["num_frames"]:
                print(f"{scene.name}: not every frame rendered, skipped")
                continue
            sets = [packaged_landmark_set(name) for name, _ in observations.landmark_sets]
            with torch.no_grad():
                true_sets = model(HumanParams.load(scene / "params.npz"), landmark_sets=sets, vertices=False).landmarks
            true_sets = {name: points.double().numpy() for name, points in true_sets.items()}
            truth = true_sets[BODY]
            reference = int(np.argmax(observations.visible.sum(axis=(0, 2))))  # as the capture chooses it
            swapped = true_swaps(observations, cameras, truth)
            _, flipped = relabel_swapped_readings(observations, sets, cameras.K.double().numpy(), reference)
            observations = with_sides_exchanged(observations, sets, swapped)
            row = {"scene": scene.name, "motion": info["info"]["motion_file"],
                   "swapped_frames": swapped.sum(0).tolist(), "relabelled_frames": flipped.sum(0).tolist(),
                   "relabelled_wrongly": (flipped != swapped).sum(0).tolist()}
            row.update(triangulation_errors(observations, cameras, truth))
            row["rig"] = rig_errors(observations, cameras, reference)
            for name, values in crop_error_moments(observations, cameras, true_sets).items():
                moments.setdefault(name, []).extend(values)
            rows.append(row)
            print(f"{scene.name} ({row['motion']}): frames read swapped per view {row['swapped_frames']}, "
                  f"relabelled {row['relabelled_frames']}, wrongly {row['relabelled_wrongly']}; triangulated PA-MPJPE {row['pa_mpjpe_landmarks']:.1f} mm "
                  f"(limbs {row['pa_mpjpe_limbs']:.1f}) over {row['frames_complete']} of {row['frames']} frames; "
                  f"rig from the truth: {row['rig']['extrinsics']['rotation_max_deg']:.1f}° (extrinsics), "
                  f"{row['rig']['focal_free']['rotation_max_deg']:.1f}° and focal "
                  f"{row['rig']['focal_free']['focal_max_percent']:.1f}% (focal lengths free)", flush=True)
    correlation = crop_correlation(moments) if BODY in moments else {}
    if arguments.json is not None:
        arguments.json.write_text(json.dumps({"scenes": rows, "crop_correlation": correlation}, indent=1))
    for name, row in correlation.items():
        print(f"crop correlation, {name}: rho {row['rho']:.3f} over {row['view_frames']} view-frames of "
              f"{row['points']:.0f} points, design effect {row['design_effect']:.1f}, "
              f"σ factor vs the body {row['sigma_factor_vs_body']:.2f}")
    if rows:
        print(f"mean: triangulated PA-MPJPE {np.mean([r['pa_mpjpe_landmarks'] for r in rows]):.1f} mm, limbs "
              f"{np.mean([r['pa_mpjpe_limbs'] for r in rows]):.1f} mm; rig rotation from the truth "
              f"{np.mean([r['rig']['extrinsics']['rotation_max_deg'] for r in rows]):.1f}° (extrinsics), "
              f"{np.mean([r['rig']['focal_free']['rotation_max_deg'] for r in rows]):.1f}° (focal free)")


if __name__ == "__main__":
    main()
