"""Overlay videos: the fitted mesh drawn over each camera's footage, with the detections.

Per frame and view: the posed mesh is projected with the capture's cameras (distortion
included), back faces culled, the front faces drawn far to near in depth-sorted chunks (a
painter's algorithm, one ``cv2.fillPoly`` call per chunk and shade level) with Lambert shading
from the camera, blended at ``alpha`` over the image; the detected 2D landmarks the fit used are
dots (green: body, orange: hands, grey: face, every 4th point); a caption gives frame, time,
confidence and this view's reprojection error. Output: one MP4 (``mp4v``) per camera.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from holocap.camera import project_points

from .capture_files import ExportError, load_capture

SHADE_LEVELS = 8
CHUNKS = 12
MESH_COLOUR = np.array([235.0, 190.0, 120.0])  # BGR, a light blue
SET_COLOURS = {"body": (60, 220, 60), "hand": (0, 160, 255), "face": (200, 200, 200)}


@dataclass
class OverlayTimings:
    frames: int = 0
    decode_s: float = 0.0
    draw_s: float = 0.0
    encode_s: float = 0.0

    @property
    def draw_fps(self) -> float:
        return self.frames / self.draw_s if self.draw_s else float("nan")

    @property
    def total_fps(self) -> float:
        total = self.decode_s + self.draw_s + self.encode_s
        return self.frames / total if total else float("nan")


def outward_sign(vertices: np.ndarray, faces: np.ndarray) -> float:
    """+1 if the faces wind counter-clockwise seen from outside (positive signed volume), else -1."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return 1.0 if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0 else -1.0


def draw_mesh(image: np.ndarray, pixels: np.ndarray, camera_points: np.ndarray, faces: np.ndarray,
              sign: float = 1.0, alpha: float = 0.55) -> np.ndarray:
    """Blend the shaded mesh over ``image`` (BGR uint8, modified and returned).

    pixels (V, 2) in the image's pixel grid, camera_points (V, 3) camera coordinates (z forward).
    """
    a, b, c = (camera_points[faces[:, k]] for k in range(3))
    normals = sign * np.cross(b - a, c - a)
    centres = (a + b + c) / 3.0
    facing = np.einsum("ij,ij->i", normals, centres) < 0
    facing &= (a[:, 2] > 0.05) & (b[:, 2] > 0.05) & (c[:, 2] > 0.05)
    if not facing.any():
        return image
    normals, centres, kept = normals[facing], centres[facing], faces[facing]
    lambert = -np.einsum("ij,ij->i", normals, centres) / (
        np.linalg.norm(normals, axis=1) * np.linalg.norm(centres, axis=1) + 1e-12)
    level = np.clip((0.25 + 0.75 * lambert) * SHADE_LEVELS, 0, SHADE_LEVELS - 1).astype(np.int64)
    order = np.argsort(-centres[:, 2])  # far first
    polygons = np.round(pixels[kept[order]] * 16).astype(np.int32)  # 4 fractional bits
    level = level[order]
    layer = image.copy()
    for chunk in np.array_split(np.arange(len(order)), CHUNKS):
        for shade in np.unique(level[chunk]):
            rows = chunk[level[chunk] == shade]
            colour = (MESH_COLOUR * (0.35 + 0.65 * (shade + 0.5) / SHADE_LEVELS)).tolist()
            cv2.fillPoly(layer, list(polygons[rows]), colour, lineType=cv2.LINE_8, shift=4)
    mask = np.any(layer != image, axis=2)
    image[mask] = (alpha * layer[mask] + (1.0 - alpha) * image[mask]).astype(np.uint8)
    return image


def draw_detections(image: np.ndarray, points: np.ndarray, visible: np.ndarray, kinds: list[str], scale: float) -> None:
    radius = max(2, int(round(3 * scale * 1.5)))
    for index in np.flatnonzero(visible):
        kind = kinds[index]
        if kind == "face" and index % 4:
            continue
        x, y = points[index] * scale
        cv2.circle(image, (int(round(x)), int(round(y))), radius if kind != "face" else 1, SET_COLOURS[kind], -1,
                   cv2.LINE_AA)


def _kinds(landmark_sets) -> list[str]:
    kinds = []
    for name, count in landmark_sets:
        kind = "hand" if "hand" in name else "face" if "face" in name else "body"
        kinds += [kind] * count
    return kinds


def _sources(capture, inputs: list[Path] | None) -> dict[str, Path]:
    """Camera name → video or image folder: from ``inputs`` or the capture's ``summary['inputs']``."""
    from holocap.io import open_source

    inputs = [Path(p) for p in (inputs or capture.summary.get("inputs") or [])]
    found = {}
    for path in inputs:
        if path.exists():
            found[open_source(path).name] = path
    return found


def write_overlay_videos(folder: str | os.PathLike, out_dir: str | os.PathLike, model=None,
                         inputs: list[Path] | None = None, cameras: list[str] | None = None,
                         max_side: int = 1280, frames: int | None = None,
                         timings: OverlayTimings | None = None) -> list[Path]:
    """One overlay MP4 per camera of the capture in ``folder``, written to ``out_dir/<camera>.mp4``.

    inputs: the footage, one per camera (default: the paths in summary.json, matched to cameras
    by name); max_side: frames are scaled so the longer side is at most this (1280: 720p);
    frames: only the first N frames.
    """
    import time

    from holocap.io import open_source
    from holocap.observe import Observations

    folder = Path(folder)
    capture = load_capture(folder)
    observations = None
    if (folder / "observations.npz").exists():
        observations = Observations.load(folder / "observations.npz")
    sources = _sources(capture, inputs)
    names = cameras or capture.cameras.names
    missing = [name for name in names if name not in sources]
    if missing:
        raise ExportError(f"{folder / 'summary.json'}: no footage found for camera(s) {', '.join(missing)}; "
                          f"pass the videos with --inputs")
    if model is None:
        from holocap.model import HumanModel

        model = HumanModel()
    count = capture.params.num_frames if frames is None else min(frames, capture.params.num_frames)
    params = capture.params.frames(slice(0, count)).map(lambda v: v.detach().to(model.dtype))
    with torch.no_grad():
        vertices = model(params).vertices.double()
    faces = np.asarray(model.faces, dtype=np.int64)
    sign = outward_sign(vertices[0].numpy(), faces)
    cams = capture.cameras.to(dtype=torch.float64)
    timings = timings if timings is not None else OverlayTimings()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names:
        c = cams.names.index(name)
        projection = project_points(vertices, cams.K[c], cams.R[c], cams.t[c], cams.dist[c])
        camera_points = (vertices @ cams.R[c].T + cams.t[c]).numpy()
        source = open_source(sources[name])
        width, height = source.size
        scale = min(1.0, max_side / max(width, height))
        size = (int(round(width * scale)), int(round(height * scale)))
        obs_c = observations.camera_names.index(name) if observations and name in observations.camera_names else None
        kinds = _kinds(observations.landmark_sets) if obs_c is not None else []
        path = out_dir / f"{name}.mp4"
        temporary = out_dir / f".{name}.tmp.mp4"
        writer = cv2.VideoWriter(str(temporary), cv2.VideoWriter_fourcc(*"mp4v"), source.fps, size)
        if not writer.isOpened():
            raise ExportError(f"{path}: OpenCV cannot open an mp4v video writer")
        try:
            wanted = {}
            for f in range(count):
                stamp = observations.timestamps[f, obs_c] if obs_c is not None else f / source.fps
                wanted.setdefault(int(round(stamp * source.fps)), f)
            clock = time.perf_counter()
            for frame in source.frames(0, max(wanted) + 1):
                f = wanted.get(frame.index)
                if f is None:
                    continue
                image = cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
                if scale != 1.0:
                    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
                start = time.perf_counter()
                timings.decode_s += start - clock
                overlay_frame(image, projection.pixels[f].numpy() * scale, camera_points[f], faces, sign,
                              observations, obs_c, f, kinds, scale, capture, c)
                clock = time.perf_counter()
                timings.draw_s += clock - start
                writer.write(image)
                timings.encode_s += time.perf_counter() - clock
                timings.frames += 1
                clock = time.perf_counter()
        finally:
            writer.release()
        os.replace(temporary, path)
        written.append(path)
    return written


def overlay_frame(image, pixels, camera_points, faces, sign, observations, obs_c, f, kinds, scale, capture, c):
    """Draw one overlay frame in place (mesh, detections, caption)."""
    draw_mesh(image, pixels, camera_points, faces, sign)
    if obs_c is not None:
        draw_detections(image, observations.mean[f, obs_c], observations.visible[f, obs_c], kinds, scale)
    error = capture.reprojection_error_px[f, c]
    caption = (f"frame {f}  t {capture.timestamps[f] - capture.timestamps[0]:.2f}s  "
               f"conf {capture.frame_confidence[f]:.2f}  err {error:.1f}px" if np.isfinite(error)
               else f"frame {f}  conf {capture.frame_confidence[f]:.2f}  unseen")
    cv2.putText(image, caption, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(image, caption, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1, cv2.LINE_AA)
