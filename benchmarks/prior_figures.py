"""Figures for the priors: contact sheets of prior samples, rendered with matplotlib.

    .venv/bin/python benchmarks/prior_figures.py [--weights FILE] [--out docs] [--seed 0]

Writes ``docs/prior_body_samples.png`` (16 body poses drawn from the body flow, neutral shape,
mesh seen from the front-left) and ``docs/prior_hand_samples.png`` (16 left hands from the hand
flow, mesh of the hand seen from the palm side). With ``--gestures`` it renders the hand
library's noise-free gestures instead (a check of the anatomical axes).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("HOLOCAP_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".cache"))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from holocap.model import HumanModel  # noqa: E402


def _view(points: np.ndarray, azimuth: float, elevation: float) -> np.ndarray:
    """Rotate model-axes points (x left, y up, z forward) to a camera looking at them: returns (x, y, depth)."""
    a, e = np.radians(azimuth), np.radians(elevation)
    yaw = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    pitch = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    rotated = points @ (pitch @ yaw).T
    # Camera on +z looking towards -z: image x = -x (the subject's left appears on the right).
    return np.stack([-rotated[:, 0], rotated[:, 1], rotated[:, 2]], axis=1)


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, azimuth: float = 0.0, elevation: float = 0.0,
              light=(0.3, 0.5, 0.8)) -> None:
    """Painter's-algorithm flat-shaded mesh on a 2D axis."""
    from matplotlib.collections import PolyCollection

    projected = _view(vertices, azimuth, elevation)
    tri = projected[faces]  # (T, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    facing = normals[:, 2] > 0
    tri, normals = tri[facing], normals[facing]
    order = np.argsort(tri[:, :, 2].mean(axis=1))
    tri, normals = tri[order], normals[order]
    shade = np.clip(normals @ (np.array(light) / np.linalg.norm(light)), 0, 1) * 0.7 + 0.3
    colours = np.stack([0.85 * shade, 0.72 * shade, 0.62 * shade], axis=1)
    ax.add_collection(PolyCollection(tri[:, :, :2], facecolors=colours, edgecolors=colours, linewidths=0.2))
    ax.set_xlim(tri[:, :, 0].min(), tri[:, :, 0].max())
    ax.set_ylim(tri[:, :, 1].min(), tri[:, :, 1].max())
    ax.set_aspect("equal")
    ax.axis("off")


def hand_faces(model: HumanModel) -> np.ndarray:
    """Faces of the left hand: those whose vertices mostly follow the wrist or the left fingers."""
    bones = {model.bone_labels.index(b) for b in ["wrist.L", *model.left_hand_joint_labels]}
    weights = model.vertex_bone_weights.numpy()
    indices = model.vertex_bone_indices.numpy()
    on_hand = np.zeros(model.num_vertices)
    for column in range(indices.shape[1]):
        on_hand += weights[:, column] * np.isin(indices[:, column], list(bones))
    faces = model.faces.numpy()
    return faces[(on_hand[faces] > 0.5).all(axis=1)]


def sheet(model: HumanModel, params, path: Path, hand: bool, titles=None) -> None:
    with torch.no_grad():
        output = model(params)
    vertices = output.vertices.numpy()
    faces = hand_faces(model) if hand else model.faces.numpy()
    count = vertices.shape[0]
    columns = 4 if hand else 8
    rows = int(np.ceil(count / columns))
    figure, axes = plt.subplots(rows, columns, figsize=(columns * (1.6 if hand else 1.1), rows * (1.6 if hand else 2.2)))
    for index, ax in enumerate(np.ravel(axes)):
        ax.axis("off")
        if index >= count:
            continue
        if hand:
            wrist = output.joints[index, model.bone_labels.index("wrist.L")].numpy()
            # Look at the palm: the left hand's palm faces roughly -x (towards the body's midline).
            draw_mesh(ax, vertices[index] - wrist, faces, azimuth=-90.0, elevation=10.0, light=(0.2, 0.6, 0.8))
        else:
            draw_mesh(ax, vertices[index], faces, azimuth=-25.0, elevation=5.0)
        if titles:
            ax.set_title(titles[index], fontsize=6)
    figure.tight_layout(pad=0.2)
    figure.savefig(path, dpi=90)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path("docs"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gestures", action="store_true")
    args = parser.parse_args()
    model = HumanModel()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.gestures:
        from holocap.prior.hands import GESTURES, gesture_poses

        poses = gesture_poses(model)
        params = model.neutral_params(poses.shape[0]).replace(left_hand_pose=poses)
        sheet(model, params, args.out / "prior_hand_gestures.png", hand=True, titles=list(GESTURES))
        return
    from holocap.prior import load_pose_prior

    prior = load_pose_prior(args.weights)
    generator = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        body = prior.sample_body(16, generator=generator)
        hands = prior.sample_hand(16, generator=generator)
    params = model.neutral_params(16).replace(body_pose=body["body_pose"], global_orient=body["global_orient"])
    sheet(model, params, args.out / "prior_body_samples.png", hand=False)
    params = model.neutral_params(16).replace(left_hand_pose=hands)
    sheet(model, params, args.out / "prior_hand_samples.png", hand=True)


if __name__ == "__main__":
    main()
