"""Embedding detector landmarks on the HumanModel mesh, from multi-view renders with known cameras.

The paper's own mapping method (its mesh → H36M joints), applied to every detector landmark:

1. triangulate each landmark from the views that saw it (``holocap.camera.triangulate_tracks``:
   σ-weighted linear DLT on undistorted points, with the known cameras);
2. ``embed_landmarks`` fits, across all frames (different bodies, poses, expressions), the ≤ 4
   vertex convex combination of the ground-truth mesh that follows the triangulated point
   (``holocap.model.embedding.fit_vertex_combination``), choosing among the vertices nearest to
   it. The result is a ``LandmarkSet`` the fitter evaluates like any other.
"""

from __future__ import annotations

import numpy as np

from holocap.camera import triangulate_tracks
from holocap.model import LandmarkSet
from holocap.model.embedding import fit_vertex_combination


def embed_landmarks(name: str, labels, vertices: np.ndarray, targets: np.ndarray, valid: np.ndarray,
                    candidates: int = 32, min_samples: int = 3) -> tuple[LandmarkSet, np.ndarray]:
    """Fit each target point as a ≤ 4-vertex convex combination of mesh vertices over S samples.

    Args:
        vertices: (S, V, 3) ground-truth mesh vertices of each sample (frame).
        targets: (S, L, 3) the points to embed (e.g. triangulated detections).
        valid: (S, L) bool, samples where the target is known.
        candidates: how many vertices nearest to the target (mean distance over samples) to choose from.
        min_samples: a landmark with fewer valid samples is embedded at its nearest vertex only.
    Returns:
        the ``LandmarkSet`` and (L,) median 3D residual per landmark over its valid samples (metres;
        NaN where no sample was valid — those landmarks sit on vertex 0 with weight 1).
    """
    vertices = np.asarray(vertices, np.float64)
    targets = np.asarray(targets, np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(targets).all(-1)
    num_landmarks = targets.shape[1]
    indices = np.zeros((num_landmarks, 4), np.int64)
    weights = np.zeros((num_landmarks, 4))
    weights[:, 0] = 1.0
    residuals = np.full(num_landmarks, np.nan)
    for l in range(num_landmarks):
        use = valid[:, l]
        if not use.any():
            continue
        verts, target = vertices[use], targets[use, l]
        distance = np.linalg.norm(verts - target[:, None], axis=-1).mean(0)
        if use.sum() < min_samples:
            indices[l] = int(np.argmin(distance))
        else:
            pool = np.argsort(distance)[:candidates]
            chosen, w, _ = fit_vertex_combination(verts, target, pool)
            indices[l], weights[l] = chosen, w
        fitted = (verts[:, indices[l]] * weights[l][None, :, None]).sum(1)
        residuals[l] = float(np.median(np.linalg.norm(fitted - target, axis=-1)))
    return LandmarkSet(name, tuple(labels), indices, weights, vertices.shape[1]), residuals


def embed_detector(detector, samples, sigma_model=None, min_views: int = 2, candidates: int = 32,
                   ) -> tuple[dict[str, LandmarkSet], dict[str, np.ndarray]]:
    """Embed every landmark of a detector on the mesh, from multi-view renders with ground truth.

    Args:
        detector: a ``LandmarkDetector`` (run in image mode: renders are independent).
        samples: iterable of ``(images, cameras, vertices)`` per rendered frame: C (H, W, 3) uint8
            RGB images, their ``Cameras`` (C cameras, exact), and the (V, 3) ground-truth vertices.
        sigma_model: weights the triangulation by 1/σ (default: the detector's packaged model).
        min_views: views that must see a landmark for it to be triangulated in a frame.
    Returns:
        one ``LandmarkSet`` per detector set (named like it), and each set's (L,) median 3D
        residual in metres (NaN for landmarks never triangulated).
    """
    from holocap.observe.sigma import packaged_sigma_model

    if sigma_model is None:
        sigma_model = packaged_sigma_model(detector.sigma_name, detector.landmark_sets)
    all_vertices, all_targets, all_valid = [], [], []
    trackers: list = []
    try:
        for images, cameras, vertices in samples:
            while len(trackers) < len(images):
                trackers.append(detector.open_track(video=False))
            detections = [tracker(image) for tracker, image in zip(trackers, images)]
            pixels = np.stack([d.mean for d in detections])
            visible = np.stack([d.visible for d in detections])
            sigma = np.stack([sigma_model(d.confidence, d.region_scale, d.spread) for d in detections])
            # Every view kept (no outlier rejection): the embedding fit is robust across frames itself.
            points, _, used = triangulate_tracks(cameras, pixels.swapaxes(0, 1), visible.T,
                                                 np.maximum(np.nan_to_num(sigma, nan=1.0), 1e-3).T,
                                                 max_normalised_error=np.inf)
            views = used.sum(1)
            all_vertices.append(np.asarray(vertices, np.float64))
            all_targets.append(points)
            all_valid.append(views >= min_views)
    finally:
        for tracker in trackers:
            tracker.close()
    vertices, targets, valid = np.stack(all_vertices), np.stack(all_targets), np.stack(all_valid)
    sets, residuals = {}, {}
    for (name, _), part in zip(detector.landmark_sets, detector.region_slices):
        labels = getattr(detector, "set_labels", None)
        labels = labels(name) if callable(labels) else [f"{name}_{i}" for i in range(part.stop - part.start)]
        sets[name], residuals[name] = embed_landmarks(name, labels, vertices, targets[:, part], valid[:, part],
                                                      candidates=candidates)
    return sets, residuals
