"""Realism check: how often MediaPipe Holistic (bundled models) finds the body and the face in renders.

    .venv/bin/python benchmarks/synthetic/detector_rates.py DATASET [--max-images 200] [--sheet docs/x.jpg]

For every view image of a dataset made by ``holocap synth`` (take one with ``--closeups 0.3`` so that
some faces are big): body rate = pose found in the frames that frame the whole body; face rate =
face mesh found in the frames whose face is frontal (within 45° of the camera axis, from the ground
truth), at least 100 px tall (projected head vertices) and not hidden (at least 60% of the face's
front vertices visible by the ground-truth flags: an arm or a box in front of the face is not a
frontal face); the rate without the visibility condition is reported too. Optionally writes a
contact sheet.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--max-images", type=int, default=200)
    parser.add_argument("--sheet", type=Path, default=None, help="contact sheet to write (.jpg)")
    parser.add_argument("--sheet-count", type=int, default=24)
    args = parser.parse_args()

    import mediapipe as mp

    from holocap.model import HumanModel
    from holocap.synth.regions import PART_LABELS, mesh_regions
    from holocap.synth.scene import face_forward

    regions = mesh_regions(HumanModel())
    head = regions.vertex_part == PART_LABELS.index("head")
    eye_z = regions.rest_vertices[regions.is_eye, 2].max()
    face_front = head & ~regions.is_eye & (regions.rest_vertices[:, 2] > eye_z - 0.03) \
        & (regions.rest_vertices[:, 1] < regions.rest_vertices[regions.is_eye, 1].mean() + 0.05)
    holistic = mp.solutions.holistic.Holistic(static_image_mode=True, model_complexity=1)
    rows, thumbs = [], []
    for scene_dir in sorted(args.dataset.glob("scene_*")):
        info = json.loads((scene_dir / "scene.json").read_text())
        framing = [c.get("framing", "body") for c in info["info"]["rig"]["cameras"]]
        for frame_file in sorted(scene_dir.glob("frames/??????.npz")):
            frame = np.load(frame_file)
            vertices = frame["vertices"].astype(np.float64)
            forward = face_forward(vertices, regions)
            face_centre = vertices[regions.is_eye].mean(0)
            for cam in range(len(frame["K"])):
                png = frame_file.with_name(f"{frame_file.stem}_cam{cam}.png")
                if not png.exists():
                    continue
                image = cv2.imread(str(png))
                view = np.load(frame_file.with_name(f"{frame_file.stem}_cam{cam}.npz"))
                head_v = view["vertices_2d"][head]
                face_px = float(head_v[:, 1].max() - head_v[:, 1].min())
                centre = -frame["R"][cam].T @ frame["t"][cam]
                to_camera = (centre - face_centre) / np.linalg.norm(centre - face_centre)
                angle = math.degrees(math.acos(np.clip(forward @ to_camera, -1, 1)))
                result = holistic.process(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
                rows.append({"image": str(png.relative_to(args.dataset)), "framing": framing[cam],
                             "face_px": round(face_px, 1), "face_angle_deg": round(angle, 1),
                             "face_visible": round(float(view["visible"][face_front].mean()), 3),
                             "body": result.pose_landmarks is not None, "face": result.face_landmarks is not None})
                if len(thumbs) < args.sheet_count:
                    thumbs.append(image)
                if len(rows) >= args.max_images:
                    break
            if len(rows) >= args.max_images:
                break
        if len(rows) >= args.max_images:
            break
    body_rows = [r for r in rows if r["framing"] == "body"]
    frontal_rows = [r for r in rows if r["face_px"] >= 100 and r["face_angle_deg"] <= 45]
    face_rows = [r for r in frontal_rows if r["face_visible"] >= 0.6]
    summary = {
        "images": len(rows),
        "full_body_images": len(body_rows),
        "body_found_rate": round(float(np.mean([r["body"] for r in body_rows])), 3) if body_rows else None,
        "frontal_unhidden_faces_100px": len(face_rows),
        "face_found_rate": round(float(np.mean([r["face"] for r in face_rows])), 3) if face_rows else None,
        "frontal_faces_100px_incl_hidden": len(frontal_rows),
        "face_found_rate_incl_hidden": round(float(np.mean([r["face"] for r in frontal_rows])), 3)
        if frontal_rows else None,
        "body_found_rate_all_images": round(float(np.mean([r["body"] for r in rows])), 3) if rows else None,
    }
    print(json.dumps(summary, indent=1))
    (args.dataset / "detector_rates.json").write_text(json.dumps({"summary": summary, "images": rows}, indent=1))
    if args.sheet is not None and thumbs:
        size = (150, 200)
        tiles = [cv2.resize(_fit(t, size[0] / size[1]), size, interpolation=cv2.INTER_AREA) for t in thumbs]
        columns = 8
        while len(tiles) % columns:
            tiles.append(np.zeros_like(tiles[0]))
        sheet = np.vstack([np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)])
        args.sheet.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.sheet), sheet, [cv2.IMWRITE_JPEG_QUALITY, 85])
        print(f"wrote {args.sheet}")


def _fit(image: np.ndarray, aspect: float) -> np.ndarray:
    """Centre-crop to width/height = aspect."""
    h, w = image.shape[:2]
    if w / h > aspect:
        new_w = int(h * aspect)
        return image[:, (w - new_w) // 2:(w - new_w) // 2 + new_w]
    new_h = int(w / aspect)
    return image[(h - new_h) // 2:(h - new_h) // 2 + new_h]


if __name__ == "__main__":
    main()
