"""The browser viewer (`holocap export -f viewer`, `holocap view`): files, errors, and the page in
headless Chromium (tests/browser/viewer_check.mjs, driven by playwright-core)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from holocap.cli import embedded_sample_videos
from holocap.export import ExportError, export_capture, load_capture, skinned_animation
from holocap.export.web_viewer import find_node_modules, prepare_viewer, serve_viewer, viewer_is_current
from holocap.fit.capture import Capture
from test_export import FPS, FRAMES, tiny_cameras, tiny_params

REPO_ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
NODE_MODULES = Path(os.environ.get("HOLOCAP_NODE_MODULES") or REPO_ROOT / "node_modules")
SIDE_OFFSET = 0.1  # s: the side camera's clock is 0.1 s behind the capture's
START = 0.5  # s: the capture's first timestamp (inside the 1.65 s sample videos)


@pytest.fixture(scope="module")
def viewer_capture(tmp_path_factory, model):
    """The tiny capture of test_export, with real H.264 footage (a sample video per camera) and a time offset."""
    folder = tmp_path_factory.mktemp("viewer_capture")
    footage = tmp_path_factory.mktemp("footage")
    inputs = [shutil.copyfile(embedded_sample_videos()[0], footage / f"{name}.mp4") for name in ("front", "side")]
    cameras = tiny_cameras()
    cameras.time_offset = torch.tensor([0.0, SIDE_OFFSET], dtype=torch.float64)
    capture = Capture(params=tiny_params(model), cameras=cameras.to(dtype=torch.float32),
                      frame_confidence=np.array([0.9, 0.4, 0.8], dtype=np.float32),
                      reprojection_error_px=np.array([[1.0, 2.0], [3.0, np.nan], [1.5, 2.5]], dtype=np.float32),
                      timestamps=START + np.arange(FRAMES) / FPS,
                      summary={"frames": FRAMES, "warnings": [], "inputs": [str(p) for p in inputs]})
    capture.save(folder, labels=model.param_labels)
    return folder


def three_missing() -> str | None:
    try:
        find_node_modules()
    except ExportError as error:
        return str(error)
    return None


needs_three = pytest.mark.skipif(three_missing() is not None, reason=f"three.js not installed: {three_missing()}")


@pytest.fixture(scope="module")
def viewer_folder(viewer_capture, model, tmp_path_factory):
    return export_capture(viewer_capture, "viewer", tmp_path_factory.mktemp("viewer") / "viewer", model=model)


@needs_three
def test_viewer_export_files(viewer_capture, viewer_folder, model, tmp_path):
    import pygltflib

    for name in ("index.html", "viewer.js", "viewer.css", "capture.glb", "viewer.json", "three/LICENSE",
                 "three/build/three.module.js", "three/build/three.core.js", "three/examples/jsm/loaders/GLTFLoader.js",
                 "three/examples/jsm/controls/OrbitControls.js", "videos/front.mp4", "videos/side.mp4"):
        assert (viewer_folder / name).is_file(), name
    config = json.loads((viewer_folder / "viewer.json").read_text())
    assert config["format"] == "holocap.viewer" and config["frames"] == FRAMES and config["missing_videos"] == []
    assert [c["name"] for c in config["cameras"]] == ["front", "side"]
    assert config["cameras"][1]["time_offset"] == pytest.approx(SIDE_OFFSET)
    assert config["cameras"][1]["video"] == "videos/side.mp4" and config["bones"] == model.bone_labels
    np.testing.assert_allclose(config["timestamps"], START + np.arange(FRAMES) / FPS)
    assert all((viewer_folder / name).is_file() for name in config["three_files"])
    attributes = pygltflib.GLTF2().load(str(viewer_folder / "capture.glb")).meshes[0].primitives[0].attributes
    assert attributes.JOINTS_0 is not None and getattr(attributes, "JOINTS_1", None) is None  # three.js reads one set
    page = (viewer_folder / "index.html").read_text() + (viewer_folder / "viewer.js").read_text()
    assert "http:" not in page and "https:" not in page  # nothing from the network
    # Current until the capture changes; a viewer without footage says which videos are missing.
    assert viewer_is_current(viewer_capture, viewer_folder)
    stale = tmp_path / "stale"
    shutil.copytree(viewer_capture, stale)
    summary = json.loads((stale / "summary.json").read_text())
    (stale / "summary.json").write_text(json.dumps({**summary, "warnings": ["edited"]}))
    assert not viewer_is_current(stale, viewer_folder)
    bare = export_capture(viewer_capture, "viewer", tmp_path / "bare", model=model, inputs=[tmp_path / "none.mp4"])
    config = json.loads((bare / "viewer.json").read_text())
    assert config["missing_videos"] == ["front", "side"] and not (bare / "videos").exists()
    with pytest.raises(ExportError, match="not a holocap viewer folder"):
        export_capture(viewer_capture, "viewer", stale, model=model)


def test_viewer_refuses_missing_three_and_bad_captures(viewer_capture, model, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from holocap.cli import app

    empty = tmp_path / "node_modules"
    empty.mkdir()
    monkeypatch.setenv("HOLOCAP_NODE_MODULES", str(empty))
    with pytest.raises(ExportError, match=r"needs three\.js from npm: .*HOLOCAP_NODE_MODULES.*Run `npm ci`"):
        export_capture(viewer_capture, "viewer", tmp_path / "viewer", model=model)
    assert not (tmp_path / "viewer").exists()
    runner = CliRunner()
    result = runner.invoke(app, ["view", str(viewer_capture), "--port", "0"])
    assert result.exit_code == 1 and "npm ci" in result.output
    monkeypatch.delenv("HOLOCAP_NODE_MODULES")
    result = runner.invoke(app, ["view", str(tmp_path / "missing")])
    assert result.exit_code == 1 and "no such capture folder" in result.output
    corrupt = tmp_path / "corrupt"
    shutil.copytree(viewer_capture, corrupt)
    (corrupt / "capture.npz").write_bytes(b"not an archive")
    result = runner.invoke(app, ["view", str(corrupt)])
    assert result.exit_code == 1 and "capture.npz" in result.output


@pytest.fixture
def served(viewer_folder):
    server = serve_viewer(viewer_folder, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()


@needs_three
def test_server_local_with_ranges(served, viewer_folder):
    assert served.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(served) as response:
        assert response.status == 200 and b'type="importmap"' in response.read()
    request = urllib.request.Request(served + "videos/side.mp4", headers={"Range": "bytes=100-199"})
    with urllib.request.urlopen(request) as response:
        size = (viewer_folder / "videos/side.mp4").stat().st_size
        assert response.status == 206 and response.headers["Content-Range"] == f"bytes 100-199/{size}"
        assert response.read() == (viewer_folder / "videos/side.mp4").read_bytes()[100:200]


@needs_three
def test_view_command(viewer_capture, model):
    prepare_viewer(viewer_capture, model=model)  # current: `holocap view` serves it without a rebuild
    process = subprocess.Popen([sys.executable, "-m", "holocap.cli", "view", str(viewer_capture), "--port", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in process.stdout:
            lines.append(line)
            if line.startswith("viewer at "):
                break
        assert lines and lines[-1].startswith("viewer at http://127.0.0.1:"), "".join(lines)
        assert "serving the current" in "".join(lines)
        with urllib.request.urlopen(lines[-1].split()[2]) as response:
            assert b"holocap viewer" in response.read()
    finally:
        process.terminate()
        process.wait(timeout=10)


def browser_missing() -> str | None:
    if not CHROMIUM.is_file():
        return f"{CHROMIUM} not installed (apt-get install chromium)"
    if three_missing() is not None:
        return f"three.js not installed: {three_missing()}"
    if not (NODE_MODULES / "playwright-core" / "package.json").is_file():
        return f"{NODE_MODULES / 'playwright-core'} missing (run `npm ci`)"
    if shutil.which("node") is None:
        return "node not installed"
    return None


def run_viewer_check(url: str, *options: str) -> dict:
    result = subprocess.run(["node", str(REPO_ROOT / "tests" / "browser" / "viewer_check.mjs"), "--url", url, *options],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))
def test_viewer_in_chromium(served, viewer_capture, model):
    bones = ["root", "head", "upperarm01.R"]
    report = run_viewer_check(served, "--frames", f"0,{FRAMES - 1}", "--bones", ",".join(bones), "--play-ms", "400")
    assert report["errors"] == [] and report["failedRequests"] == [], (report["errors"], report["failedRequests"])
    assert report["ready"] and report["frameCount"] == FRAMES and report["cameras"] == ["front", "side"]
    capture = load_capture(viewer_capture)
    animation = skinned_animation(model, capture.params, capture.timestamps)
    jaw = model.expression_labels.index("jawOpen")
    first, last = report["frames"]
    for shown in (first, last):
        f = shown["frame"]
        # The canvas shows something (grid, frusta, body), not the bare background.
        assert shown["pixels"]["differing"] > 0.02 and shown["pixels"]["std"] > 2.0
        # three.js poses the bones as holocap does (bone heads = the animation's bone frames).
        for name in bones:
            expected = animation.world_matrices[f, model.bone_labels.index(name), :3, 3]
            np.testing.assert_allclose(shown["bones"][name], expected, atol=1e-4)
        assert len(shown["morphWeights"]) == 52
        assert shown["morphWeights"]["jawOpen"] == pytest.approx(float(capture.params.expression[f, jaw]), abs=1e-5)
        # Each video shows the frame's time on its own clock: timestamp - the camera's time offset.
        expected_times = {"front": START + f / FPS, "side": START + f / FPS - SIDE_OFFSET}
        for name, time in expected_times.items():
            assert shown["expectedVideoTimes"][name] == pytest.approx(time, abs=1e-6)
            assert shown["videoTimes"][name] == pytest.approx(time, abs=3e-3)
    # Scrubbing changes the pose.
    assert np.linalg.norm(np.subtract(first["bones"]["head"], last["bones"]["head"])) > 0.01
    assert report["play"]["playing"]
