"""Triangulation and landmark embedding on ground truth made by projecting the HumanModel.

Stands in for the synthetic renders: a known point set on the mesh is projected into four known
cameras with pixel noise, triangulated, and embedded again; the embedding must find the points.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from holocap.camera import Cameras, default_intrinsics
from holocap.observe.embedding import embed_landmarks, triangulate


def ring_cameras(count=4, radius=3.0, height=0.2, size=(720, 1280)) -> Cameras:
    Rs, ts = [], []
    for c in range(count):
        angle = 2 * np.pi * c / count + 0.3
        centre = np.array([radius * np.sin(angle), height, radius * np.cos(angle)])
        z = -centre / np.linalg.norm(centre)
        x = np.cross(z, [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        Rs.append(R)
        ts.append(-R @ centre)
    K = default_intrinsics(*size).expand(count, 3, 3).clone()
    return Cameras([f"c{c}" for c in range(count)], K, torch.zeros(count, 4, dtype=torch.float64),
                   torch.as_tensor(np.stack(Rs)), torch.as_tensor(np.stack(ts)),
                   torch.tensor([list(size)] * count))


def test_triangulation_recovers_points_and_ignores_unseen_views():
    rng = np.random.default_rng(0)
    cameras = ring_cameras()
    points = rng.uniform(-0.8, 0.8, (50, 3))
    pixels = cameras.project(torch.as_tensor(points)[None].expand(4, -1, -1)).pixels.numpy()
    visible = np.ones((4, 50), bool)
    visible[0, :10] = False
    pixels[0, :10] = 1e6                      # garbage where not seen must not matter
    visible[1:, 10] = False                   # seen once: unknown
    estimate, views = triangulate(pixels + rng.normal(0, 0.3, pixels.shape), visible, cameras)
    assert views[10] == 1 and np.isnan(estimate[10]).all()
    good = np.arange(50) != 10
    assert np.abs(estimate[good] - points[good]).max() < 0.01


@pytest.fixture(scope="module")
def bodies(model):
    from holocap.model.body_joints import sample_bodies

    vertices, _ = sample_bodies(model, 10, torch.Generator().manual_seed(5))
    return vertices


def test_embedding_finds_known_mesh_points_through_noisy_multiview_detections(bodies):
    rng = np.random.default_rng(1)
    samples, num_vertices, _ = bodies.shape
    # Ground truth "detector landmarks": 6 points, each a convex combination of 3 nearby vertices.
    anchors = rng.choice(num_vertices, 6, replace=False)
    rest = bodies[0]
    indices = np.stack([np.argsort(np.linalg.norm(rest - rest[a], axis=1))[[0, 3, 7]] for a in anchors])
    weights = rng.dirichlet(np.ones(3), 6)
    truth = (bodies[:, indices] * weights[None, :, :, None]).sum(2)          # (S, 6, 3)
    cameras = ring_cameras()
    targets = np.zeros_like(truth)
    valid = np.ones(truth.shape[:2], bool)
    for s in range(samples):
        pixels = cameras.project(torch.as_tensor(truth[s])[None].expand(4, -1, -1)).pixels.numpy()
        pixels += rng.normal(0, 0.5, pixels.shape)
        targets[s], _ = triangulate(pixels, np.ones((4, 6), bool), cameras)
    valid[0, 0] = False
    targets[0, 0] = 99.0                      # an invalid sample must not pull the fit
    landmark_set, residual = embed_landmarks("test", [f"p{i}" for i in range(6)], bodies, targets, valid)
    assert landmark_set.num_vertices == num_vertices and len(landmark_set) == 6
    fitted = (bodies[:, landmark_set.vertex_indices] * landmark_set.weights[None, :, :, None]).sum(2)
    error = np.linalg.norm(fitted - truth, axis=-1)
    assert np.median(error) < 0.002 and error.max() < 0.006, error
    assert np.nanmax(residual) < 0.006
