"""MediaPipe Holistic on synthetic renders with exact ground truth: landmark embedding on the mesh,
pixel accuracy by visibility, and σ calibration.

    .venv/bin/python benchmarks/observe_synthetic.py DATASET... [--make N_SCENES] [--res 384] [--seed 0] [--write]
        [--write-sigma]

Each DATASET is a holocap.synth dataset (``--make N`` renders N one-frame, 4-view portrait scenes into
the first, resumably: seed ``--seed`` (default 0), Cycles 8 samples, no occluders or distractors, 40 % head-and-shoulders
close-up cameras so faces are large enough for the face model). The first figures in
docs/BENCHMARKS.md are from ``--make 48 --write`` (about 40 s per frame on the 2-core machine), the
sixth session's from ``out/synth_sigma --make 48 --res 384`` (about 20 s per frame). Scenes are split in two: even scenes **fit** (the embedding: each landmark triangulated
from the views that saw it, then ``embed_landmarks`` over frames; and the σ model), odd scenes
**test**: ground-truth 2D landmarks are the embedded points of the true mesh, projected with the
exact cameras; a landmark counts as occluded when the mesh vertex with the largest weight is not
visible in that view, and has no 2D truth when it projects outside the frame (or behind the camera).
σ is fitted and tested on detections whose left/right swaps are undone against the ground truth, as
the capture undoes them before weighing detections (``holocap.fit.mirror``), and on the landmarks
the detector found: a detection more than 30% of its region's size from the truth is a gross
failure, whose rate is reported instead (the capture's robust loss takes those). Figures: RMS e/σ on
the test scenes; the same pooled over 4 folds of scenes, each fold's σ fitted on the other three
(``sigma_cross_validated``: every scene held out once); with the gross failures; on the raw
detections. ``--write`` refits the embedding on every frame and ships it as
src/holocap/data/landmarks/mediapipe_*.npz; ``--write-sigma`` refits the σ model on every frame and
ships it as src/holocap/data/observe/sigma_mediapipe_holistic.npz (replacing the demo-calibrated one
of ``benchmarks/observe_sigma_calibration.py``); with ``--sigma-sets mediapipe_face`` only those sets'
σ are replaced (the shipped model: the demo's body and hands, the renders' face).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from holocap.camera import Cameras, triangulate_tracks
from holocap.observe import MediaPipeHolistic, calibration_report, fit_sigma_model, fit_spread_gain
from holocap.observe.detector import FrameDetection
from holocap.observe.embedding import embed_landmarks
from holocap.observe.mediapipe_holistic import swap_sides
from holocap.observe.sigma import SigmaModel, packaged_sigma_model

ROOT = Path(__file__).resolve().parents[1]


def load_frames(dataset: Path):
    """Yield (name, images, cameras, vertices (V,3), vertex visibility (C,V)) for every rendered frame."""
    for scene in sorted(dataset.glob("scene_*")):
        for frame_file in sorted((scene / "frames").glob("[0-9][0-9][0-9][0-9][0-9][0-9].npz")):
            if not frame_file.with_suffix(".done").exists():   # holocap.synth marks finished frames
                continue
            with np.load(frame_file) as data:
                names = [str(n) for n in data["camera_names"]]
                K, R, t, size = data["K"], data["R"], data["t"], data["image_size"]
                vertices = data["vertices"].astype(np.float64)
                body_joints = data["body_joints"].astype(np.float64)
            images, visible = [], []
            for c in range(len(names)):
                stem = scene / "frames" / f"{frame_file.stem}_cam{c}"
                images.append(cv2.cvtColor(cv2.imread(str(stem.with_suffix(".png"))), cv2.COLOR_BGR2RGB))
                with np.load(stem.with_suffix(".npz")) as view:
                    visible.append(view["visible"].astype(bool))
            cameras = Cameras(names, torch.as_tensor(K), torch.zeros(len(names), 4, dtype=torch.float64),
                              torch.as_tensor(R), torch.as_tensor(t), torch.as_tensor(size))
            yield f"{scene.name}/{frame_file.stem}", images, cameras, vertices, np.stack(visible), body_joints


RAW_FIELDS = ("mean", "confidence", "visible", "region_scale", "spread")


def detect_all(dataset: Path, detector: MediaPipeHolistic) -> list[dict]:
    cache = dataset / ("observe_mediapipe_mirror_average_detections.npz" if detector.mirror_average
                       else "observe_mediapipe_detections.npz")
    samples = []
    tracker = detector.open_track(video=False)
    stored = dict(np.load(cache, allow_pickle=False)) if cache.exists() else {}
    for name, images, cameras, vertices, visible, body_joints in load_frames(dataset):
        key = name.replace("/", "__")
        if f"{key}__mean" in stored:
            arrays = {k: stored[f"{key}__{k}"] for k in RAW_FIELDS if f"{key}__{k}" in stored}
            # Detections cached before the spread existed had one reading only.
            arrays.setdefault("spread", np.full(arrays["confidence"].shape, np.nan, np.float32))
        else:
            detections = [tracker(image) for image in images]
            arrays = {k: np.stack([getattr(d, k) for d in detections]) for k in RAW_FIELDS}
            stored.update({f"{key}__{k}": v for k, v in arrays.items()})
            np.savez(cache, **stored)
        samples.append({"name": name, "cameras": cameras, "vertices": vertices, "vertex_visible": visible,
                        "body_joints": body_joints, **arrays})
    tracker.close()
    return samples


# MediaPipe body landmark → the benchmark joint (holocap.model.body_joints order) it sits near.
MEDIAPIPE_TO_JOINT = {11: "left_shoulder", 12: "right_shoulder", 13: "left_elbow", 14: "right_elbow",
                      15: "left_wrist", 16: "right_wrist", 23: "left_hip", 24: "right_hip", 25: "left_knee",
                      26: "right_knee", 27: "left_ankle", 28: "right_ankle"}


def side_corrected(sample: dict) -> tuple[dict, int]:
    """The sample's detections with each view's left/right labelling chosen to match the ground-truth
    joints (MediaPipe flips sides on single images, mostly in views from behind): for the embedding
    and σ; pixel accuracy is measured on the raw detections."""
    from holocap.model.body_joints import JOINT_BONES

    names = list(JOINT_BONES)
    index = list(MEDIAPIPE_TO_JOINT)
    joints = sample["body_joints"][[names.index(MEDIAPIPE_TO_JOINT[i]) for i in index]]
    cameras = sample["cameras"]
    truth = cameras.project(torch.as_tensor(joints)[None].expand(len(cameras), -1, -1)).pixels.numpy()
    out = {k: v.copy() for k, v in sample.items() if k in RAW_FIELDS}
    flips = 0
    for c in range(len(cameras)):
        detection = FrameDetection(out["mean"][c], out["confidence"][c], out["visible"][c], out["region_scale"][c],
                                   np.zeros((33, 3), np.float32), out["spread"][c])
        swapped = swap_sides(detection)
        straight = np.nansum(np.linalg.norm(detection.mean[index] - truth[c], axis=-1))
        crossed = np.nansum(np.linalg.norm(swapped.mean[index] - truth[c], axis=-1))
        if crossed < straight:
            flips += 1
            for key in out:
                out[key][c] = getattr(swapped, key)
    return {**sample, **out}, flips


# A detection farther than this fraction of its region's size (the body's, face's or hand's extent)
# from the truth is a gross failure, not a localisation error.
GROSS_FRACTION = 0.3
CROSS_VALIDATION_FOLDS = 4


def gross_failures(errors: np.ndarray, region_scale: np.ndarray, sigma_model: SigmaModel) -> np.ndarray:
    """(N, L) True where a detection is more than GROSS_FRACTION of its region's size from the truth.

    errors: (N, L, 2) detection − truth (NaN without either); region_scale: (N, S) pixels."""
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(errors, axis=-1) > GROSS_FRACTION * region_scale[:, sigma_model.set_index]


def gross_failure_rates(detector, errors: np.ndarray, region_scale: np.ndarray, detected: np.ndarray,
                        sigma_model: SigmaModel) -> dict[str, float]:
    """Per set, the percentage of detections with ground truth that are gross failures."""
    gross = gross_failures(errors, region_scale, sigma_model)
    judged = detected & np.isfinite(errors).all(-1)
    return {name: float(100 * (gross[:, part] & judged[:, part]).sum() / max(judged[:, part].sum(), 1))
            for (name, _), part in zip(detector.landmark_sets, detector.region_slices)}


def fitted_sigma(detector, confidence: np.ndarray, region_scale: np.ndarray, spread: np.ndarray, errors: np.ndarray,
                 inliers: np.ndarray, source: str = "fitted") -> SigmaModel:
    """σ fitted on the landmarks found (``inliers``: gross failures left out); where the detections
    carry a spread (two readings of each frame), its gain is then fitted on the same landmarks
    (``fit_spread_gain``).

    Why on the found landmarks, not on every detection: fitted on every detection, the Gaussian
    likelihood covers the gross failures (hundreds of σ off, even where the two readings agree) by
    inflating σ of every found landmark 2-4x (cross-validated RMS e/σ 0.2-0.6 on them; docs/BENCHMARKS.md),
    which weakens the detections against the priors; the capture's robust loss takes the gross
    failures instead.

    confidence, spread, inliers: (N, L); region_scale: (N, S); errors: (N, L, 2)."""
    model = fit_sigma_model(detector.landmark_sets, confidence, region_scale, errors, inliers, source=source)
    if np.isfinite(spread).any():
        model = fit_spread_gain(model, confidence, region_scale, spread, errors, inliers)
    return model


def cross_validated_sigma(detector, confidence: np.ndarray, region_scale: np.ndarray, spread: np.ndarray,
                          errors: np.ndarray, inliers: np.ndarray, detected: np.ndarray, scene: np.ndarray) -> dict:
    """RMS e/σ with every view's σ from a model fitted without its scene: CROSS_VALIDATION_FOLDS folds of
    scenes, each predicted by the model of the others; pooled over the folds, and each fold's; on the
    found landmarks (``inliers``) and on every detection (``detected``, gross failures in).

    confidence, spread, inliers, detected: (N, L); region_scale: (N, S); errors: (N, L, 2); scene: (N,)
    scene of each view."""
    squared = {(name, kind): [] for name, _ in detector.landmark_sets for kind in ("found", "all")}
    for fold in range(CROSS_VALIDATION_FOLDS):
        held = scene % CROSS_VALIDATION_FOLDS == fold
        model = fitted_sigma(detector, confidence[~held], region_scale[~held], spread[~held], errors[~held],
                             inliers[~held])
        normalised = errors[held] / model(confidence[held], region_scale[held], spread[held])[..., None]
        for (name, _), part in zip(detector.landmark_sets, detector.region_slices):
            for kind, mask in (("found", inliers), ("all", detected)):
                use = mask[held][:, part] & np.isfinite(normalised[:, part]).all(-1)
                squared[name, kind].append(normalised[:, part][use] ** 2)

    def summary(folds):
        return {"rms_normalised": float(np.sqrt(np.concatenate(folds).mean())),
                "per_fold": [float(np.sqrt(fold.mean())) if fold.size else None for fold in folds]}

    return {name: {**summary(squared[name, "found"]), "with_gross_failures": summary(squared[name, "all"])}
            for name, _ in detector.landmark_sets}


def merged_sigma(shipped: SigmaModel, fitted: SigmaModel, names: list[str]) -> SigmaModel:
    """``shipped`` with the sets ``names`` taken from ``fitted`` (each set's σ from the data that
    calibrates it best: the Pose2Sim demo shows a face in 1 of 400 views, the renders in 44%)."""
    set_names = [name for name, _ in shipped.landmark_sets]
    if unknown := sorted(set(names) - set(set_names)):
        raise SystemExit(f"--sigma-sets: unknown sets {unknown}; the detector has {set_names}")
    replaced = np.isin(np.array(set_names), names)
    return SigmaModel(shipped.landmark_sets, np.where(replaced[shipped.set_index], fitted.log_scale, shipped.log_scale),
                      np.where(replaced, fitted.slope, shipped.slope), shipped.min_sigma,
                      f"{', '.join(names)}: {fitted.source}; the other sets: {shipped.source}",
                      np.where(replaced, fitted.spread_gain, shipped.spread_gain))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("datasets", type=Path, nargs="+")
    parser.add_argument("--make", type=int, default=0, help="render this many scenes first (holocap.synth)")
    parser.add_argument("--seed", type=int, default=0, help="the rendered dataset's seed (other people, other views)")
    parser.add_argument("--res", type=int, default=384)
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--write-sigma", action="store_true")
    parser.add_argument("--mirror-average", action="store_true",
                        help="read every image mirrored too and average (MediaPipeHolistic(mirror_average=True)); "
                             "σ then grows with the two readings' spread")
    parser.add_argument("--sigma-sets", default=None,
                        help="comma-separated sets whose σ --write-sigma replaces (default: all); the others keep "
                             "the shipped model's")
    args = parser.parse_args()
    if args.make:
        from holocap.synth.dataset import generate
        from holocap.synth.scene import SceneConfig

        config = SceneConfig(num_views=4, num_frames=1, resolution=args.res, samples=8, aspect="portrait",
                             distractor_probability=0.0, max_occluders=0, closeup_probability=0.4)
        print(generate(args.datasets[0], args.make, config, seed=args.seed))
    detector = MediaPipeHolistic(mirror_average=args.mirror_average)
    samples = [{**sample, "name": f"{dataset.name}/{sample['name']}"}
               for dataset in args.datasets for sample in detect_all(dataset, detector)]
    if len(samples) < 4:
        raise SystemExit(f"{', '.join(map(str, args.datasets))}: only {len(samples)} rendered frames; need at least 4")
    # Even scenes fit, odd scenes test: the frames of one sequence are near-identical, so they must
    # not be split between the two sides.
    scene_of = lambda sample: sample["name"].rsplit("/", 1)[0]  # noqa: E731  (dataset/scene)
    scenes = sorted({scene_of(s) for s in samples})
    fit = [s for s in samples if scenes.index(scene_of(s)) % 2 == 0]
    test = [s for s in samples if scenes.index(scene_of(s)) % 2 == 1]
    sigma_guess = packaged_sigma_model(detector.sigma_name, detector.landmark_sets)

    corrected = {id(s): side_corrected(s) for s in samples}
    flips = sum(flipped for _, flipped in corrected.values())
    fit_corrected = [corrected[id(s)][0] for s in fit]
    test_corrected = [corrected[id(s)][0] for s in test]

    def targets(group):
        """Triangulated detections of side-corrected samples."""
        points, valid = [], []
        for s in group:
            # Views must agree to within 8 % of the landmark's region size (at least 4 px): σ is a
            # quarter of that, as triangulate_tracks accepts views within 4σ.
            tolerance = np.maximum(4.0, 0.08 * np.nan_to_num(s["region_scale"], nan=0.0)[:, sigma_guess.set_index])
            p, accepted, _ = triangulate_tracks(s["cameras"], s["mean"].swapaxes(0, 1), s["visible"].T, tolerance.T / 4)
            points.append(p)
            valid.append(accepted)
        return np.stack(points), np.stack(valid)

    fit_points, fit_valid = targets(fit_corrected)
    fit_vertices = np.stack([s["vertices"] for s in fit])
    test_points, test_valid = targets(test_corrected)
    test_vertices = np.stack([s["vertices"] for s in test])
    results = {"frames": {"fit": len(fit), "test": len(test)}, "views_side_corrected": None, "embedding_residual_mm": {}, "pixel_error": {}}
    sets = {}
    for (name, _), part in zip(detector.landmark_sets, detector.region_slices):
        sets[name], residual = embed_landmarks(name, detector.set_labels(name), fit_vertices, fit_points[:, part],
                                               fit_valid[:, part])
        predicted = (test_vertices[:, sets[name].vertex_indices] * sets[name].weights[None, :, :, None]).sum(2)
        held = np.linalg.norm(predicted - test_points[:, part], axis=-1)[test_valid[:, part]]
        results["embedding_residual_mm"][name] = {
            "landmarks_embedded": int(np.isfinite(residual).sum()), "of": int(part.stop - part.start),
            "median_fit_mm": float(np.nanmedian(residual) * 1000) if np.isfinite(residual).any() else None,
            "median_test_mm": float(np.median(held) * 1000) if held.size else None}
    results["views_side_corrected"] = f"{flips} view-frames"
    # Ground-truth 2D of every landmark in every view: the embedded point of the true mesh, projected.
    def ground_truth(group):
        errors, occluded = [], []
        for s in group:
            gt = np.concatenate([(s["vertices"][sets[n].vertex_indices] * sets[n].weights[..., None]).sum(1)
                                 for n, _ in detector.landmark_sets])
            projection = s["cameras"].project(torch.as_tensor(gt)[None].expand(len(s["cameras"]), -1, -1))
            pixels, depth = projection.pixels.numpy(), projection.depth.numpy()
            main = np.concatenate([sets[n].vertex_indices[np.arange(len(sets[n])), sets[n].weights.argmax(1)]
                                   for n, _ in detector.landmark_sets])
            # A landmark outside the frame (or behind the camera: a close-up's feet) has no 2D truth to
            # err from: the detector marks its own guesses outside the frame unseen, and the projection
            # of a point near the camera plane runs to 10⁵ px.
            size = s["cameras"].image_size.numpy()[:, None, :]
            framed = (depth > 0) & (pixels >= -0.5).all(-1) & (pixels <= size - 0.5).all(-1)
            errors.append(np.where((s["visible"] & framed)[..., None], s["mean"] - pixels, np.nan))
            occluded.append(~s["vertex_visible"][:, main])
        return np.concatenate(errors), np.concatenate(occluded)

    test_error, test_occluded = ground_truth(test)
    # The capture undoes the detector's left/right swaps before σ weighs a detection
    # (holocap.fit.mirror), so σ is fitted and tested on the side-corrected detections.
    fit_corrected_error, _ = ground_truth(fit_corrected)
    test_corrected_error, _ = ground_truth(test_corrected)
    confidence = lambda group: np.concatenate([s["confidence"] for s in group])  # noqa: E731
    scale = lambda group: np.concatenate([s["region_scale"] for s in group])  # noqa: E731
    detected = lambda group: np.concatenate([s["visible"] for s in group])  # noqa: E731
    for (name, _), part in zip(detector.landmark_sets, detector.region_slices):
        e = np.linalg.norm(test_error[:, part], axis=-1)
        d = detected(test)[:, part]
        row = {"detected_fraction": float(d.mean())}
        judged = d & np.isfinite(e)   # a landmark outside the frame has no 2D truth
        for label, mask in (("visible", judged & ~test_occluded[:, part]), ("occluded", judged & test_occluded[:, part])):
            row[f"median_px_{label}"] = float(np.median(e[mask])) if mask.any() else None
            row[f"count_{label}"] = int(mask.sum())
        results["pixel_error"][name] = row
    # σ describes where the detector puts a landmark it has found; a gross failure (a hand on the
    # wrong spot, a face fitted askew) is another kind of event, which the detector's confidence does
    # not single out and the capture's robust loss and multi-view consensus absorb. Mixed in, a
    # handful of them decide the whole RMS: held-out RMS e/σ from 0.6 to 11.5 depending on which
    # scenes they fall in (docs/BENCHMARKS.md). So σ is fitted and tested on the found landmarks, and
    # the gross failures' rate is reported beside it.
    inliers = lambda group, errors: detected(group) & ~gross_failures(errors, scale(group), sigma_guess)  # noqa: E731
    spread = lambda group: np.concatenate([s["spread"] for s in group])  # noqa: E731
    sigma = fitted_sigma(detector, confidence(fit_corrected), scale(fit_corrected), spread(fit_corrected),
                         fit_corrected_error, inliers(fit_corrected, fit_corrected_error))
    results["sigma_model_test"] = {"slope": sigma.slope.tolist(), "spread_gain": sigma.spread_gain.tolist()}

    def report(model, group, errors, mask):
        return calibration_report(model, confidence(group), scale(group), errors, mask, spread(group))

    results["sigma_test_side_corrected"] = report(sigma, test_corrected, test_corrected_error,
                                                  inliers(test_corrected, test_corrected_error))
    results["gross_failure_percent_test"] = gross_failure_rates(
        detector, test_corrected_error, scale(test_corrected), detected(test_corrected), sigma_guess)
    results["sigma_test_side_corrected_with_gross_failures"] = report(sigma, test_corrected, test_corrected_error,
                                                                      detected(test_corrected))
    results["sigma_test_raw"] = report(sigma, test, test_error, detected(test))
    results["sigma_shipped_before_on_test_side_corrected"] = report(sigma_guess, test_corrected, test_corrected_error,
                                                                    inliers(test_corrected, test_corrected_error))
    every = fit_corrected + test_corrected  # in the order of the errors below
    every_error = np.concatenate([fit_corrected_error, test_corrected_error])
    every_scene = np.repeat([scenes.index(scene_of(s)) for s in fit + test], [len(s["cameras"]) for s in fit + test])
    results["sigma_cross_validated"] = cross_validated_sigma(
        detector, confidence(every), scale(every), spread(every), every_error, inliers(every, every_error),
        detected(every), every_scene)
    print(json.dumps(results, indent=1))
    if args.write_sigma:  # the shipped σ model uses every frame (fit and test), as the embedding does
        names = ", ".join(dataset.name for dataset in args.datasets)
        shipped_sigma = fitted_sigma(detector, confidence(every), scale(every), spread(every), every_error,
                                     inliers(every, every_error),
                                     source=f"synthetic renders ({names}; {len(every)} frames x 4 views, "
                                            "left/right swaps undone, gross failures left out"
                                            + (", mirror-averaged, with the spread" if detector.mirror_average else "")
                                            + "), benchmarks/observe_synthetic.py --write-sigma"
                                            + (" --mirror-average" if detector.mirror_average else ""))
        target = ROOT / "src" / "holocap" / "data" / "observe" / f"sigma_{detector.sigma_name}.npz"
        if args.sigma_sets is not None:
            shipped_sigma = merged_sigma(sigma_guess, shipped_sigma, args.sigma_sets.split(","))
        shipped_sigma.save(target)
        print(f"wrote {target.relative_to(ROOT)}")
    if args.write:  # the shipped embedding uses every frame (fit and test)
        all_points, all_valid = targets([corrected[id(s)][0] for s in samples])
        all_vertices = np.stack([s["vertices"] for s in samples])
        shipped = {}
        for (name, _), part in zip(detector.landmark_sets, detector.region_slices):
            landmark_set, residual = embed_landmarks(name, detector.set_labels(name), all_vertices,
                                                     all_points[:, part], all_valid[:, part])
            landmark_set.save(ROOT / "src" / "holocap" / "data" / "landmarks" / f"{name}.npz")
            shipped[name] = {"embedded": int(np.isfinite(residual).sum()),
                             "median_mm": float(np.nanmedian(residual) * 1000) if np.isfinite(residual).any() else None}
        print(json.dumps({"shipped_embedding_all_frames": shipped}, indent=1))
        print("wrote src/holocap/data/landmarks/mediapipe_*.npz")


if __name__ == "__main__":
    main()
