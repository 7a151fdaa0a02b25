"""Exact labels from the mesh and the renderer's passes: projections, visibility, silhouettes."""

from __future__ import annotations

import cv2
import numpy as np

#: A vertex is visible when its camera depth is at most the rendered depth at its pixel plus this
#: much (metres) plus ``VISIBILITY_RELATIVE_TOLERANCE`` × depth (the depth is sampled at the pixel
#: centre, not at the vertex, so slanted surfaces need some slack).
VISIBILITY_TOLERANCE = 0.01
VISIBILITY_RELATIVE_TOLERANCE = 0.002


def project(vertices: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) (OpenCV, origin at the centre of the top-left pixel) and camera depths (N,)."""
    camera = np.asarray(vertices, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)
    depth = camera[:, 2]
    normalised = camera[:, :2] / np.maximum(depth, 1e-9)[:, None]
    pixels = normalised @ np.asarray(K)[:2, :2].T + np.asarray(K)[:2, 2]
    return pixels, depth


def visibility(pixels: np.ndarray, depth: np.ndarray, rendered_depth: np.ndarray) -> np.ndarray:
    """(N,) bool: in the image, in front of the camera and not behind the rendered surface."""
    height, width = rendered_depth.shape
    ij = np.round(pixels).astype(np.int64)
    inside = (depth > 0) & (ij[:, 0] >= 0) & (ij[:, 0] < width) & (ij[:, 1] >= 0) & (ij[:, 1] < height)
    visible = np.zeros(len(depth), dtype=bool)
    surface = rendered_depth[ij[inside, 1], ij[inside, 0]]
    visible[inside] = depth[inside] <= surface + VISIBILITY_TOLERANCE + VISIBILITY_RELATIVE_TOLERANCE * depth[inside]
    return visible


def silhouette(pixels: np.ndarray, faces: np.ndarray, width: int, height: int, supersample: int = 4) -> np.ndarray:
    """(H, W) float32 coverage of the projected mesh, rasterised at ``supersample``× and box-filtered.

    Pixel centres sit at integer coordinates: at s× the centre of pixel (u, v) is at
    ``((u + 0.5) s - 0.5, (v + 0.5) s - 0.5)``.
    """
    s = int(supersample)
    canvas = np.zeros((height * s, width * s), dtype=np.uint8)
    scaled = (np.asarray(pixels, dtype=np.float64) + 0.5) * s - 0.5
    triangles = np.round(scaled[faces] * 16).astype(np.int32)
    for triangle in triangles:  # one by one: fillPoly on overlapping polygons leaves holes
        cv2.fillConvexPoly(canvas, triangle, 1, lineType=cv2.LINE_8, shift=4)
    return canvas.reshape(height, s, width, s).mean(axis=(1, 3)).astype(np.float32)


def segmentation(part_scores: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """(H, W) uint8 part label (``regions.PART_LABELS``): the part with the largest coverage where the
    subject covers at least ``threshold`` of the pixel, else 0."""
    coverage = part_scores.sum(axis=-1)
    label = part_scores.argmax(axis=-1) + 1
    return np.where(coverage >= threshold, label, 0).astype(np.uint8)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
