"""holocap.synth: exact camera conversion, renders that match the labels, determinism, resume, bad input.

Renders are tiny (portrait 144 px short side, 8 samples, no denoising) so the file runs in about a minute.
"""

from __future__ import annotations

import json
import math
import shutil
import sys

import numpy as np
import pytest
import torch

from holocap.synth import PART_LABELS, SceneConfig, SynthError, generate, mesh_regions, sample_scene
from holocap.synth import groundtruth as gt
from holocap.synth.dataset import frame_done_path, scene_name
from holocap.synth.scene import FULL_FRAME_DIAGONAL_MM
from conftest import shared_path

SEED = 11


def cmu_motion_files() -> list[str]:
    """The shared CMU motions (the test skips, saying so, where ../shared is absent)."""
    return sorted(str(path) for path in shared_path("data", "cmu_bvh_samples").glob("*.bvh"))


def tiny_config(**changes) -> SceneConfig:
    options = dict(num_views=2, num_frames=2, resolution=144, samples=8, aspect="portrait", denoise=False,
                   max_occluders=0, distractor_probability=0.0, fill=(0.85, 0.92), motion_files=cmu_motion_files())
    options.update(changes)
    return SceneConfig(**options)


@pytest.fixture(scope="module")
def regions(model):
    return mesh_regions(model)


@pytest.fixture(scope="module")
def dataset(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    report = generate(out, 1, tiny_config(), seed=SEED, progress=False, model=model)
    assert report.rendered_frames == 2 and report.skipped_frames == 0
    return out


def _view(out, frame, cam):
    return dict(np.load(out / scene_name(0) / "frames" / f"{frame:06d}_cam{cam}.npz"))


# ----------------------------------------------------------------------------- no rendering
def test_blender_camera_matches_opencv_projection():
    """Blender's own projection of the converted camera equals holocap's to 1e-3 px (float32) (sensor fit,
    pixel-centre convention, off-centre principal point, portrait and landscape)."""
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    from holocap.synth.blender import BLENDER_FROM_WORLD, camera_intrinsics_to_blender, camera_matrix_world
    from holocap.synth.scene import _look_at

    rng = np.random.default_rng(0)
    scene = bpy.context.scene
    camera = bpy.data.objects.new("test_camera", bpy.data.cameras.new("test_camera"))
    scene.collection.objects.link(camera)
    try:
        for width, height in ((96, 160), (200, 120), (64, 64)):
            f = rng.uniform(0.8, 2.0) * max(width, height)
            K = np.array([[f, 0, (width - 1) / 2 + rng.uniform(-5, 5)], [0, f, (height - 1) / 2 + rng.uniform(-5, 5)],
                          [0, 0, 1]])
            R, t = _look_at(np.array([1.5, 1.2, 3.0]), np.array([0.1, 0.9, -0.2]), roll=0.2)
            scene.render.resolution_x, scene.render.resolution_y = width, height
            scene.render.resolution_percentage = 100
            scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
            for key, value in camera_intrinsics_to_blender(K, width, height).items():
                setattr(camera.data, key, value)
            camera.matrix_world = Matrix(camera_matrix_world(R, t).tolist())
            bpy.context.view_layer.update()
            points = rng.uniform(-0.8, 0.8, (20, 3)) + [0.1, 0.9, -0.2]
            pixels, depth = gt.project(points, K, R, t)
            for point, pixel, z in zip(points, pixels, depth):
                ndc = world_to_camera_view(scene, camera, Vector((BLENDER_FROM_WORLD @ point).tolist()))
                blender_pixel = np.array([ndc.x * width - 0.5, (1.0 - ndc.y) * height - 0.5])
                np.testing.assert_allclose(blender_pixel, pixel, atol=1e-3)  # Blender computes in float32
                assert ndc.z == pytest.approx(z, rel=1e-5)
    finally:
        bpy.data.objects.remove(camera)


def test_scene_sampler_is_deterministic_and_frames_the_subject(model, regions):
    config = tiny_config(num_views=4, num_frames=3, aspect="random", max_occluders=3, distractor_probability=0.5)
    a = sample_scene(model, regions, 5, config)
    b = sample_scene(model, regions, 5, config)
    for name, value in a.params.tensors().items():
        torch.testing.assert_close(value, getattr(b.params, name))
    np.testing.assert_array_equal(a.R, b.R)
    assert json.dumps(a.appearance, default=str) == json.dumps(b.appearance, default=str)
    assert a.environment == b.environment
    model.validate(a.params)
    with torch.no_grad():
        vertices = model(a.params).vertices.double().numpy()
    assert vertices[..., 1].min() == pytest.approx(0.0, abs=1e-4)  # on the floor
    for c in range(4):
        width, height = a.image_size[c]
        assert min(width, height) == 144
        focal_mm = a.K[c, 0, 0] / math.hypot(width, height) * FULL_FRAME_DIAGONAL_MM
        assert 20.0 - 1e-6 <= focal_mm <= 85.0 + 1e-6
        for frame in range(3):
            pixels, depth = gt.project(vertices[frame], a.K[c], a.R[frame, c], a.t[frame, c])
            assert (depth > 0).all()
            assert (pixels >= -0.5).all() and (pixels[:, 0] <= width - 0.5).all() and (pixels[:, 1] <= height - 0.5).all()


def test_sampled_motion_never_crosses_a_cut_of_its_clip(model, regions):
    # Every sample clip joins three windows far apart in time; 20 frames from one of them must
    # move the body a little per frame, never teleport it (as the unsplit clips did, by ~0.9 m).
    config = tiny_config(num_views=1, num_frames=20)
    for seed in range(4):
        scene = sample_scene(model, regions, seed, config)
        with torch.no_grad():
            joints = model(scene.params, vertices=False).joints
        step = (joints[1:] - joints[:-1]).norm(dim=-1).mean(-1)
        assert step.max() < 0.05, (seed, step.max())


def test_identities_cover_sexes_and_ages(model, regions):
    from holocap.synth.scene import sample_identity

    genders, ages = [], []
    for seed in range(12):
        params, info = sample_identity(model, np.random.default_rng(seed))
        genders.append(float(params.body_shape[0]))
        ages.append(info["age_years"])
        low, high = model.param_range("body_shape")
        assert ((params.body_shape >= low) & (params.body_shape <= high)).all()
    assert min(genders) < 0.3 and max(genders) > 0.7
    assert min(ages) < 25 and max(ages) > 50


def test_bad_requests_are_refused(tmp_path, model, monkeypatch):
    with pytest.raises(SynthError, match="--views"):
        generate(tmp_path / "a", 1, tiny_config(num_views=0), model=model, progress=False)
    with pytest.raises(SynthError, match="--res"):
        generate(tmp_path / "a", 1, tiny_config(resolution=16), model=model, progress=False)
    with pytest.raises(SynthError, match="nope.bvh"):
        generate(tmp_path / "a", 1, tiny_config(motion_files=[str(tmp_path / "nope.bvh")]), model=model,
                 progress=False)
    with pytest.raises(SynthError, match="--scenes"):
        generate(tmp_path / "a", 0, tiny_config(), model=model, progress=False)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed: `import ray` fails
    with pytest.raises(SynthError, match="needs Ray, which is not installed"):
        generate(tmp_path / "a", 1, tiny_config(), ray_address="local", model=model, progress=False)
    assert not (tmp_path / "a").exists()


def test_cli_refuses_with_a_message(tmp_path):
    from typer.testing import CliRunner

    from holocap.cli import app

    result = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "x"), "--views", "0"])
    assert result.exit_code == 2
    assert "--views must be between 1 and 8" in result.output
    result = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "x"), "--res", "31"])
    assert result.exit_code == 2 and "--res" in result.output


# ----------------------------------------------------------------------------- rendered
def test_layout_and_labels(dataset, model):
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["format"] == "holocap.synth_dataset" and manifest["version"] == 1
    scene_dir = dataset / scene_name(0)
    for name in ("scene.json", "cameras.json", "params.npz"):
        assert (scene_dir / name).exists()
    from holocap.camera import load_cameras_json
    from holocap.model import HumanParams

    cameras = load_cameras_json(scene_dir / "cameras.json")
    params = HumanParams.load(scene_dir / "params.npz", dtype=torch.float32)
    frame = np.load(scene_dir / "frames" / "000001.npz")
    with torch.no_grad():
        vertices = model(params.frames([1])).vertices[0].numpy()
    np.testing.assert_allclose(frame["vertices"], vertices, atol=1e-5)
    np.testing.assert_allclose(frame["K"], cameras.K.numpy())
    view = _view(dataset, 1, 0)
    width, height = (int(x) for x in cameras.image_size[0])
    assert view["segmentation"].shape == (height, width) and view["depth"].shape == (height, width)
    pixels, _ = gt.project(frame["vertices"], frame["K"][0], frame["R"][0], frame["t"][0])
    np.testing.assert_allclose(view["vertices_2d"], pixels, atol=1e-3)


def test_projected_silhouette_matches_rendered_mask(dataset, regions):
    """IoU ≥ 0.98 per view between the projected mesh and the rendered alpha of the subject."""
    for frame in range(2):
        for cam in range(2):
            view = _view(dataset, frame, cam)
            height, width = view["alpha"].shape
            projected = gt.silhouette(view["vertices_2d"], regions.faces, width, height) > 0.5
            rendered = view["alpha"] >= 128
            assert gt.iou(projected, rendered) >= 0.98, (frame, cam, gt.iou(projected, rendered))


def test_visibility_and_segmentation_agree_with_the_render(dataset, regions, model):
    import trimesh

    scene_dir = dataset / scene_name(0)
    frame = np.load(scene_dir / "frames" / "000000.npz")
    normals = trimesh.Trimesh(frame["vertices"], regions.faces, process=False).vertex_normals
    for cam in range(2):
        view = _view(dataset, 0, cam)
        visible, pixels, depth = view["visible"], view["vertices_2d"], view["vertex_depth"]
        ij = np.round(pixels).astype(int)
        rendered = view["depth"][ij[:, 1], ij[:, 0]]
        tolerance = gt.VISIBILITY_TOLERANCE + gt.VISIBILITY_RELATIVE_TOLERANCE * depth
        np.testing.assert_array_equal(visible, depth <= rendered + tolerance)
        # Visible vertices are where the depth buffer holds the subject's surface (or on its outline)...
        import cv2

        mask = cv2.dilate((view["alpha"] >= 128).astype(np.uint8), np.ones((3, 3), np.uint8))
        on_subject = mask[ij[:, 1], ij[:, 0]] > 0
        assert on_subject[visible].mean() > 0.97
        # ...and facing the camera far more often than facing away (the mouth, tongue and
        # eyeballs face it too but are hidden, so "towards" is far from all visible).
        centre = -frame["R"][cam].T @ frame["t"][cam]
        towards = np.einsum("vi,vi->v", normals, centre - frame["vertices"]) > 0
        assert visible[towards].mean() > 0.4 and visible[~towards].mean() < 0.5 * visible[towards].mean()
        # The depth buffer agrees with the mesh where a vertex is visible.
        assert np.median(np.abs(rendered[visible] - depth[visible])) < 0.01
        # Segmentation: subject pixels carry a part, others 0; seen parts match the visible vertices' parts.
        seg = view["segmentation"]
        assert ((seg > 0) == (view["alpha"] >= 128)).mean() > 0.99
        seen = set(np.unique(seg[seg > 0]))
        labelled = set(np.unique(regions.vertex_part[visible]))
        assert len(seen & labelled) >= 0.8 * len(labelled)
        assert seen <= set(range(1, len(PART_LABELS)))


def test_same_seed_same_images_and_labels(dataset, model, tmp_path):
    # Re-render frame 0 (both views) from scratch in a copy of the dataset and compare bit for bit.
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    scene_dir = copy / scene_name(0)
    for path in scene_dir.glob("frames/000000*"):
        path.unlink()
    report = generate(copy, 1, tiny_config(), seed=SEED, progress=False, model=model)
    assert report.rendered_frames == 1 and report.skipped_frames == 1
    for cam in range(2):
        original, rerendered = _view(dataset, 0, cam), _view(copy, 0, cam)
        for key in original:
            np.testing.assert_array_equal(original[key], rerendered[key], err_msg=key)
        png = f"frames/000000_cam{cam}.png"
        assert (dataset / scene_name(0) / png).read_bytes() == (scene_dir / png).read_bytes()


def test_resume_keeps_finished_frames(dataset, model, tmp_path):
    copy = tmp_path / "resume"
    shutil.copytree(dataset, copy)
    scene_dir = copy / scene_name(0)
    kept = {p: p.stat().st_mtime_ns for p in scene_dir.glob("frames/000000*")}
    frame_done_path(scene_dir, 1).unlink()  # as if interrupted while writing frame 1
    report = generate(copy, 1, tiny_config(), seed=SEED, progress=False, model=model)
    assert (report.rendered_frames, report.skipped_frames) == (1, 1)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert frame_done_path(scene_dir, 1).exists()
    # A finished dataset renders nothing; other settings in the same folder are refused.
    assert generate(copy, 1, tiny_config(), seed=SEED, progress=False, model=model).rendered_frames == 0
    with pytest.raises(SynthError, match="other settings"):
        generate(copy, 1, tiny_config(samples=4), seed=SEED, progress=False, model=model)


def test_hand_held_jitter_moves_cameras_a_little(model, regions):
    spec = sample_scene(model, regions, 8, tiny_config(num_views=2, num_frames=4, camera_jitter=True))
    for c in range(2):
        for frame in range(4):
            R = spec.R[frame, c]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        angle = np.degrees(np.arccos(np.clip((np.trace(spec.R[3, c] @ spec.R[0, c].T) - 1) / 2, -1, 1)))
        assert 0.0 < angle < 3.0


def test_ray_spreads_scenes_over_a_local_instance(model, tmp_path):
    pytest.importorskip("ray")
    config = tiny_config(num_views=1, num_frames=1, resolution=48, samples=1)
    report = generate(tmp_path / "ray", 2, config, seed=1, ray_address="local", progress=False)
    assert report.rendered_frames == 2
    assert all(frame_done_path(tmp_path / "ray" / scene_name(i), 0).exists() for i in range(2))
    # Each worker renders exactly what one process renders from the same seed.
    generate(tmp_path / "serial", 2, config, seed=1, progress=False, model=model)
    for i in range(2):
        spread, serial = (tmp_path / run / scene_name(i) / "frames" for run in ("ray", "serial"))
        assert (spread / "000000_cam0.png").read_bytes() == (serial / "000000_cam0.png").read_bytes()
        for name in ("000000.npz", "000000_cam0.npz"):
            with np.load(spread / name) as a, np.load(serial / name) as b:
                assert sorted(a.files) == sorted(b.files)
                for key in a.files:
                    if a[key].dtype.kind == "f":
                        # Ray gives each worker one thread: torch's float32 sums differ in the last bits.
                        np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-6, err_msg=f"{name}:{key}")
                    else:
                        np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}:{key}")


def test_the_frame_rate_is_the_rate_the_motion_plays_at(model, regions):
    # A CMU sample's short window slowed down by slerp to fill 20 frames plays at the source's
    # rate / rate frames per second, rate being the source frames per rendered frame (< 1).
    from holocap.model.motion import deepmimic_motion_dir, read_bvh

    slowed = sample_scene(model, regions, 3, tiny_config(num_frames=20))
    rate = slowed.info["rate"]
    source = read_bvh(shared_path("data", "cmu_bvh_samples", slowed.info["motion_file"]))
    assert rate < 1.0 and slowed.fps == pytest.approx(1.0 / (rate * source.frame_time), rel=1e-3)
    assert slowed.fps > 1.0 / source.frame_time
    # A DeepMimic walk (30 fps, 39 frames) is long enough to be played as it is.

    walk = str(deepmimic_motion_dir() / "humanoid3d_walk.txt")
    played = sample_scene(model, regions, 3, tiny_config(num_frames=20, motion_files=[walk]))
    assert played.info["rate"] == 1.0 and played.fps == pytest.approx(30.0, rel=1e-3)
    assert played.info["motion_file"] == "humanoid3d_walk.txt"
    # The person walks: over 20 frames (2/3 s) the body moves more than 0.5 m.
    assert np.linalg.norm(played.params.transl[-1] - played.params.transl[0]) > 0.5
