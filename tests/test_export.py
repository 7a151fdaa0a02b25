"""Export layer: skinned animation, glTF (Blender round trip), bad capture folders."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from holocap.camera import Cameras, default_intrinsics
from holocap.export import ExportError, load_capture, skinned_animation
from holocap.fit.capture import Capture

FRAMES = 3
FPS = 30.0


def tiny_params(model):
    generator = torch.Generator().manual_seed(7)
    params = model.neutral_params(FRAMES)
    angle = torch.linspace(0.0, 1.2, FRAMES)
    global_orient = torch.stack([0.1 * angle, angle, torch.zeros(FRAMES)], dim=1)
    return params.replace(
        body_pose=0.25 * torch.randn(params.body_pose.shape, generator=generator),
        left_hand_pose=0.2 * torch.randn(params.left_hand_pose.shape, generator=generator),
        global_orient=global_orient, transl=torch.tensor([[0.3, 0.95, -0.2]]).repeat(FRAMES, 1),
        expression=0.6 * torch.rand(params.expression.shape, generator=generator),
        tongue=0.2 * torch.randn(params.tongue.shape, generator=generator),
        eye_pose=0.2 * torch.randn(params.eye_pose.shape, generator=generator),
        face_shape=0.5 * torch.rand(params.face_shape.shape, generator=generator) - 0.25)


def tiny_cameras() -> Cameras:
    """Two 160x120 views 3 m in front of and beside the origin, looking at the body's middle."""
    K = torch.stack([default_intrinsics(160, 120)] * 2).double()
    front = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    side = torch.tensor([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]], dtype=torch.float64)
    centres = torch.tensor([[0.3, 1.0, 3.0], [3.3, 1.0, -0.2]], dtype=torch.float64)
    R = torch.stack([front, side])
    t = -(R @ centres[..., None])[..., 0]
    return Cameras(names=["front", "side"], K=K, dist=torch.zeros(2, 4, dtype=torch.float64), R=R, t=t,
                   image_size=torch.tensor([[160, 120]] * 2), time_offset=torch.zeros(2, dtype=torch.float64))


@pytest.fixture(scope="module")
def capture_folder(tmp_path_factory, model):
    folder = tmp_path_factory.mktemp("capture")
    capture = Capture(params=tiny_params(model), cameras=tiny_cameras().to(dtype=torch.float32),
                      frame_confidence=np.array([0.9, 0.4, 0.8], dtype=np.float32),
                      reprojection_error_px=np.array([[1.0, 2.0], [3.0, np.nan], [1.5, 2.5]], dtype=np.float32),
                      timestamps=10.0 + np.arange(FRAMES) / FPS, summary={"frames": FRAMES, "warnings": []})
    capture.save(folder, labels=model.param_labels)
    return folder


@pytest.fixture(scope="module")
def posed_vertices(model, capture_folder):
    with torch.no_grad():
        return model(load_capture(capture_folder).params).vertices.double().numpy()


def test_skinned_animation_plays_back_holocap_vertices(model, capture_folder, posed_vertices):
    capture = load_capture(capture_folder)
    animation = skinned_animation(model, capture.params, capture.timestamps)
    np.testing.assert_allclose(animation.times, np.arange(FRAMES) / FPS, atol=1e-9)
    for frame in range(FRAMES):
        assert np.abs(animation.posed_vertices(frame) - posed_vertices[frame]).max() < 1e-5
    # Bones that expressions do not move keep holocap's own bone frames.
    posed = model(capture.params, vertices=False).joint_transforms.double().numpy()
    head = model.bone_labels.index("head")
    np.testing.assert_allclose(animation.world_matrices[:, head], posed[:, head], atol=1e-5)


BLENDER_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import bpy

    path, times = sys.argv[1], json.loads(sys.argv[2])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    if path.endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=path)
        # The FBX importer starts the baked keys at the first action frame.
        fps = scene.render.fps / scene.render.fps_base
        start = min(action.frame_range[0] for action in bpy.data.actions)
        times = [start / fps + time for time in times]
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    fps = scene.render.fps / scene.render.fps_base
    meshes = [o for o in scene.objects if o.type == "MESH" and o.data.shape_keys is not None]
    mesh = meshes[0]
    result = {"shape_keys": [k.name for k in mesh.data.shape_keys.key_blocks], "frames": []}
    for time in times:
        frame = time * fps
        scene.frame_set(int(np.floor(frame)), subframe=float(frame - np.floor(frame)))
        evaluated = mesh.evaluated_get(bpy.context.evaluated_depsgraph_get())
        data = evaluated.to_mesh()
        points = np.empty(len(data.vertices) * 3)
        data.vertices.foreach_get("co", points)
        matrix = np.array(evaluated.matrix_world)
        points = points.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]
        evaluated.to_mesh_clear()
        result["frames"].append(points.tolist())
    print("RESULT" + json.dumps(result))
""")


@pytest.mark.parametrize("file_format", ["glb", "fbx"])
def test_blender_round_trip(model, capture_folder, posed_vertices, tmp_path, file_format):
    from holocap.export.fbx import write_fbx
    from holocap.export.gltf import write_glb

    capture = load_capture(capture_folder)
    animation = skinned_animation(model, capture.params, capture.timestamps)
    path = (write_glb if file_format == "glb" else write_fbx)(animation, tmp_path / f"capture.{file_format}")
    script = tmp_path / "import_glb.py"
    script.write_text(BLENDER_SCRIPT)
    run = subprocess.run([sys.executable, str(script), str(path), json.dumps(animation.times.tolist())],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(run.stdout.split("RESULT", 1)[1])
    assert result["shape_keys"][1:] == model.expression_labels  # key 0 is Blender's Basis
    for frame, points in enumerate(result["frames"]):
        points = np.asarray(points)
        # Blender's importers turn y up into z up: (x, y, z)_glTF/FBX → (x, -z, y)_Blender.
        gltf = np.stack([points[:, 0], points[:, 2], -points[:, 1]], axis=1)
        assert gltf.shape == posed_vertices[frame].shape
        error = np.abs(gltf - posed_vertices[frame]).max()
        assert error < 1e-3, f"frame {frame}: {error * 1000:.2f} mm"


def test_load_capture_errors(capture_folder, tmp_path):
    with pytest.raises(ExportError, match="no such capture folder"):
        load_capture(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match=r"capture\.npz: file does not exist"):
        load_capture(tmp_path / "empty")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    for name in ("cameras.json", "summary.json"):
        (corrupt / name).write_bytes((capture_folder / name).read_bytes())
    (corrupt / "capture.npz").write_bytes(b"not a zip file")
    with pytest.raises(ExportError, match=r"capture\.npz: not a readable \.npz"):
        load_capture(corrupt)
    future = tmp_path / "future"
    future.mkdir()
    for name in ("cameras.json", "summary.json"):
        (future / name).write_bytes((capture_folder / name).read_bytes())
    with np.load(capture_folder / "capture.npz") as data:
        arrays = {key: data[key] for key in data.files}
    arrays["version"] = np.array(2)
    np.savez(future / "capture.npz", **arrays)
    with pytest.raises(ExportError, match=r"field 'version' is 2.*re-run `holocap capture"):
        load_capture(future)
    (corrupt / "capture.npz").write_bytes((capture_folder / "capture.npz").read_bytes())
    (corrupt / "cameras.json").write_text("{")
    with pytest.raises(ExportError, match=r"cameras\.json"):
        load_capture(corrupt)


def test_bvh_round_trip(model, capture_folder, tmp_path):
    from holocap.export.bvh import write_bvh
    from holocap.model.motion import read_bvh

    capture = load_capture(capture_folder)
    animation = skinned_animation(model, capture.params, capture.timestamps)
    motion = read_bvh(write_bvh(animation, tmp_path / "capture.bvh"))
    assert motion.num_frames == FRAMES
    assert motion.frame_time == pytest.approx(1.0 / FPS, abs=1e-6)
    rotations, positions = motion.forward_kinematics()
    rows = [motion.joint_names.index(label) for label in model.bone_labels]
    heads = animation.world_matrices[..., :3, 3]
    error = np.linalg.norm(positions[:, rows] - heads, axis=-1).max(axis=0)  # (J,)
    # Expressions move the rest heads of the neck and tongue bones (and so their descendants
    # by up to a millimetre, the tongue by several), which BVH cannot carry.
    moved = set(model.expression_moved_bones.tolist())
    for joint, parent in enumerate(model.bone_parents):  # parents come first: descendants follow
        if parent in moved:
            moved.add(joint)
    still = [j for j in range(len(model.bone_labels)) if j not in moved]
    assert error[still].max() < 1e-4
    assert error.max() < 0.015
    bind_to_posed = animation.world_matrices[..., :3, :3] @ np.swapaxes(animation.bind_matrices[:, :3, :3], 1, 2)
    assert np.abs(rotations[:, rows] - bind_to_posed).max() < 1e-5


def test_npz_and_csv(model, capture_folder, posed_vertices, tmp_path):
    import csv

    from holocap.export.tables import write_csv, write_npz

    capture = load_capture(capture_folder)
    with np.load(write_npz(model, capture, tmp_path / "capture.npz")) as data:
        assert str(data["format"]) == "holocap.export" and int(data["version"]) == 1
        np.testing.assert_allclose(data["vertices"], posed_vertices, atol=1e-5)
        assert data["body_joints"].shape == (FRAMES, 22, 3)
        assert data["faces"].shape == tuple(model.faces.shape)
        np.testing.assert_allclose(data["params/expression"], capture.params.expression.numpy())
    with open(write_csv(model, capture, tmp_path / "capture.csv")) as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == FRAMES
    assert float(rows[2]["time_s"]) == pytest.approx(2.0 / FPS, abs=1e-6)
    assert float(rows[1]["jawOpen"]) == pytest.approx(
        float(capture.params.expression[1, model.expression_labels.index("jawOpen")]), abs=1e-4)
    assert "head_y" in rows[0] and "pelvis_x" in rows[0]


def test_export_capture_and_cli(model, capture_folder, tmp_path):
    from typer.testing import CliRunner

    from holocap.cli import app
    from holocap.export import export_capture

    for file_format in ("glb", "bvh", "csv"):
        path = export_capture(capture_folder, file_format, tmp_path / f"out.{file_format}", model=model)
        assert path.stat().st_size > 0 and oct(path.stat().st_mode & 0o777) == "0o644"
    with pytest.raises(ExportError, match="one of the capture's own files"):
        export_capture(capture_folder, "npz", capture_folder / "capture.npz", model=model)
    runner = CliRunner()
    result = runner.invoke(app, ["export", str(tmp_path / "missing"), "--format", "glb"])
    assert result.exit_code == 1 and "no such capture folder" in result.output
    result = runner.invoke(app, ["export", str(capture_folder), "--format", "obj"])
    assert result.exit_code == 1 and "unknown export format 'obj'" in result.output


def test_overlay_videos(model, capture_folder, tmp_path):
    import cv2

    from holocap.export.overlay import OverlayTimings, write_overlay_videos

    inputs = []
    for name in ("front", "side"):
        path = tmp_path / f"{name}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (160, 120))
        for _ in range(FRAMES):
            writer.write(np.full((120, 160, 3), 40, np.uint8))
        writer.release()
        inputs.append(path)
    with pytest.raises(ExportError, match="no footage found for camera"):
        write_overlay_videos(capture_folder, tmp_path / "none", model=model)
    timings = OverlayTimings()
    paths = write_overlay_videos(capture_folder, tmp_path / "overlay", model=model, inputs=inputs, timings=timings)
    assert [p.name for p in paths] == ["front.mp4", "side.mp4"] and timings.frames == 2 * FRAMES
    video = cv2.VideoCapture(str(paths[0]))
    ok, image = video.read()
    assert ok and image.shape == (120, 160, 3)
    # The body stands in the middle of the front view: drawn there, background left alone.
    changed = np.abs(image.astype(int) - 40).max(axis=2) > 15
    assert changed[31:92, 58:107].mean() > 0.25  # the projected body's box (58..106, 31..92)
    assert changed[100:, :20].mean() < 0.02


def test_report(model, capture_folder, tmp_path):
    from holocap.export import export_capture

    path = export_capture(capture_folder, "report", tmp_path / "report.html", model=model)
    text = path.read_text()
    assert text.startswith("<!doctype html>") and "Reprojection error per view" in text
    assert "<td>front</td>" in text and "unreliable frames (&lt; 0.5)" in text and "<td>1: 1</td>" in text
    assert text.count("data:image/png;base64,") == 2 and "http" not in text  # self-contained


def test_glb_structure_and_four_influences(model, capture_folder, tmp_path):
    import pygltflib

    from holocap.export.gltf import write_glb

    capture = load_capture(capture_folder)
    animation = skinned_animation(model, capture.params, capture.timestamps)
    document = pygltflib.GLTF2().load(str(write_glb(animation, tmp_path / "all.glb")))
    attributes = document.meshes[0].primitives[0].attributes
    assert getattr(attributes, "JOINTS_2", None) is not None and len(document.skins[0].joints) == len(model.bone_labels)
    assert document.meshes[0].extras["targetNames"] == model.expression_labels
    assert len(document.animations[0].channels) == 2 * len(model.bone_labels) + 1
    document = pygltflib.GLTF2().load(str(write_glb(animation, tmp_path / "four.glb", max_influences=4)))
    attributes = document.meshes[0].primitives[0].attributes
    assert attributes.JOINTS_0 is not None and getattr(attributes, "JOINTS_1", None) is None
