"""Which MediaPipe face landmark is the mirror image of which: the permutation that reading a
mirrored frame needs (``MediaPipeHolistic(mirror_average=True)``), learnt from MediaPipe itself.

    .venv/bin/python benchmarks/mediapipe_face_mirror.py FOLDER... [--write]

Every image under the FOLDERs (``*.png``, ``*.jpg``; the synthetic renders of
``benchmarks/observe_synthetic.py`` were used) is read by MediaPipe Holistic as it is and mirrored.
Where both readings found a face, the mirrored reading's landmarks are mapped back into the image
(x → W − 1 − x) and every pair (i, j) costs the distance of mirrored landmark i to landmark j, as a
fraction of the face's size. The permutation is the assignment of least total cost over all faces
(``scipy.optimize.linear_sum_assignment``). MediaPipe's canonical face mesh is left/right
symmetric, so the answer must be an involution whose fixed points lie on the midline; the script
refuses to write anything else. Why learnt, not looked up: the wheel ships no canonical mesh, and
mirroring holocap's own embedding of the landmarks on the (symmetric) Anny template is not an
involution — the embedding is fitted to noisy detections, 3 mm apart from its mirror image in the
median (a scratch check, not a repository command). ``--write`` ships the result as src/holocap/data/observe/mediapipe_face_mirror.npz.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from holocap.observe import MediaPipeHolistic
from holocap.observe.mediapipe_holistic import FACE, NUM_FACE, save_face_mirror

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("folders", type=Path, nargs="+")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    images = sorted(path for folder in args.folders for pattern in ("*.png", "*.jpg") for path in folder.rglob(pattern))
    if not images:
        raise SystemExit(f"{', '.join(map(str, args.folders))}: no .png or .jpg images")
    detector = MediaPipeHolistic()
    cost = np.zeros((NUM_FACE, NUM_FACE))
    faces = 0
    with detector.open_track(video=False) as tracker:
        for path in images:
            image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
            straight = tracker(image)
            mirrored = tracker(np.ascontiguousarray(image[:, ::-1]))
            if not (straight.visible[FACE].all() and mirrored.visible[FACE].all()):
                continue
            face, back = straight.mean[FACE], mirrored.mean[FACE].copy()
            back[:, 0] = image.shape[1] - 1 - back[:, 0]
            size = np.linalg.norm(face.max(0) - face.min(0))
            cost += np.linalg.norm(back[:, None] - face[None], axis=-1) / size
            faces += 1
    if faces < 10:
        raise SystemExit(f"only {faces} images with a face read both ways; need at least 10")
    _, permutation = linear_sum_assignment(cost)
    disagreement = cost[np.arange(NUM_FACE), permutation] / faces
    involution = bool((permutation[permutation] == np.arange(NUM_FACE)).all())
    fixed = np.flatnonzero(permutation == np.arange(NUM_FACE))
    print(json.dumps({"images": len(images), "faces_read_both_ways": faces, "involution": involution,
                      "fixed_points": fixed.tolist(),
                      "mean_disagreement_of_face_size": float(disagreement.mean()),
                      "worst_disagreement_of_face_size": float(disagreement.max()),
                      "irises": permutation[468:].tolist()}, indent=1))
    if not involution:
        raise SystemExit("the assignment is not an involution: not written")
    if args.write:
        target = ROOT / "src" / "holocap" / "data" / "observe" / "mediapipe_face_mirror.npz"
        names = ", ".join(folder.name for folder in args.folders)
        save_face_mirror(target, permutation, f"MediaPipe Holistic's own readings of {faces} faces and their mirror "
                                              f"images ({names}), benchmarks/mediapipe_face_mirror.py --write")
        print(f"wrote {target.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
