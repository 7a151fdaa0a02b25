"""Triangulation and landmark embedding on ground truth made by projecting the HumanModel.

Stands in for the synthetic renders: a known point set on the mesh is projected into four known
cameras with pixel noise, triangulated, and embedded again; the embedding must find the points.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from holocap.camera import Cameras, default_intrinsics, triangulate_tracks
from holocap.observe.embedding import embed_landmarks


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
    noisy = (pixels + rng.normal(0, 0.3, pixels.shape)).swapaxes(0, 1)
    estimate, accepted, used = triangulate_tracks(cameras, noisy, visible.T, np.ones((50, 4)), np.inf)
    assert not accepted[10] and np.isnan(estimate[10]).all() and used[:10, 0].sum() == 0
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
        targets[s], _, _ = triangulate_tracks(cameras, pixels.swapaxes(0, 1), np.ones((6, 4), bool), np.ones((6, 4)))
    valid[0, 0] = False
    targets[0, 0] = 99.0                      # an invalid sample must not pull the fit
    landmark_set, residual = embed_landmarks("test", [f"p{i}" for i in range(6)], bodies, targets, valid)
    assert landmark_set.num_vertices == num_vertices and len(landmark_set) == 6
    fitted = (bodies[:, landmark_set.vertex_indices] * landmark_set.weights[None, :, :, None]).sum(2)
    error = np.linalg.norm(fitted - truth, axis=-1)
    assert np.median(error) < 0.002 and error.max() < 0.006, error
    assert np.nanmax(residual) < 0.006


def test_embed_detector_runs_the_whole_chain_with_a_detector_that_sees_the_truth(bodies):
    """A stand-in detector 'sees' known mesh points (projected, with noise): embed_detector must
    triangulate them over views and frames and find the points on the mesh again."""
    from holocap.observe import LandmarkDetector, SigmaModel, Tracker
    from holocap.observe.embedding import embed_detector

    rng = np.random.default_rng(2)
    cameras = ring_cameras(3)
    rest = bodies[0]
    anchors = rng.choice(rest.shape[0], 4, replace=False)
    truth = bodies[:, anchors]                                    # (S, 4, 3): 4 vertices as landmarks
    queue = []
    for s in range(len(bodies)):
        pixels = cameras.project(torch.as_tensor(truth[s])[None].expand(3, -1, -1)).pixels.numpy()
        queue.extend(pixels + rng.normal(0, 0.3, pixels.shape))

    class Oracle(LandmarkDetector):
        name, version, landmark_sets = "oracle", "1", [("a", 1), ("b", 3)]

        def open_track(self, video=True):
            detector = self

            class _T(Tracker):
                def __call__(self, image):
                    out = detector.empty()
                    out.mean[:] = queue.pop(0)
                    out.visible[:], out.confidence[:], out.region_scale[:] = True, 1.0, 100.0
                    return out
            return _T()

    images = [np.zeros((4, 4, 3), np.uint8)] * 3
    # Trackers are called camera by camera within a sample, as the queue is laid out.
    sets, residuals = embed_detector(Oracle(), [(images, cameras, v) for v in bodies],
                                     SigmaModel.uniform(Oracle.landmark_sets))
    assert set(sets) == {"a", "b"} and len(sets["b"]) == 3
    for name, part in (("a", [0]), ("b", [1, 2, 3])):
        fitted = (bodies[:, sets[name].vertex_indices] * sets[name].weights[None, :, :, None]).sum(2)
        assert np.linalg.norm(fitted - truth[:, part], axis=-1).max() < 0.003
        assert np.nanmax(residuals[name]) < 0.003


def test_robust_triangulation_drops_an_outlier_view_and_rejects_inconsistent_points():
    rng = np.random.default_rng(4)
    cameras = ring_cameras()
    points = rng.uniform(-0.5, 0.5, (20, 3))
    pixels = cameras.project(torch.as_tensor(points)[None].expand(4, -1, -1)).pixels.numpy()
    pixels = pixels + rng.normal(0, 0.5, pixels.shape)
    pixels[2, :5] += 150.0                                  # one view wrong on the first five points
    visible = np.ones((4, 20), bool)
    visible[2:, 19] = False                                 # the last point: two views only...
    pixels[1, 19] += 100.0                                  # ...that disagree
    # σ 1.25 px: views must agree within 4σ = 5 px.
    estimate, accepted, kept = triangulate_tracks(cameras, pixels.swapaxes(0, 1), visible.T, np.full((20, 4), 1.25))
    assert not kept[:5, 2].any() and kept[5:19].all() and not accepted[19]
    assert np.abs(estimate[:19] - points[:19]).max() < 0.01
    assert np.isnan(estimate[19]).all()
