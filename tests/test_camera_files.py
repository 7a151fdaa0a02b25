"""Camera files: holocap JSON round trip, malformed files, and the Qualisys reader."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest
import roma
import torch

from holocap.camera import (
    DEFAULT_LONG_SIDE_FOV_DEG,
    CameraFileError,
    Cameras,
    load_cameras_json,
    load_qualisys_calibration,
    save_cameras_json,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEMO_CALIBRATION = SHARED / "data" / "pose2sim_demo" / "Calib.qca.txt"


# --- holocap JSON ----------------------------------------------------------------------


def arbitrary_cameras(count: int, seed: int) -> Cameras:
    """Cameras with full-precision random float64 values in every field."""
    generator = torch.Generator().manual_seed(seed)
    K = torch.eye(3, dtype=torch.float64).repeat(count, 1, 1)
    K[:, :2, :] += 1000 * torch.rand(count, 2, 3, generator=generator, dtype=torch.float64)
    return Cameras(
        names=[f"cam{index}" for index in range(count)],
        K=K,
        dist=0.1 * torch.randn(count, 4, generator=generator, dtype=torch.float64),
        R=roma.random_rotmat(count, dtype=torch.float64, generator=generator),
        t=torch.randn(count, 3, generator=generator, dtype=torch.float64),
        image_size=torch.randint(100, 4000, (count, 2), generator=generator),
        time_offset=torch.randn(count, generator=generator, dtype=torch.float64),
    )


def test_json_round_trip_is_exact(tmp_path):
    cameras = arbitrary_cameras(3, seed=1)
    path = tmp_path / "cameras.json"
    save_cameras_json(cameras, path)
    loaded = load_cameras_json(path)
    assert loaded.names == cameras.names
    for field in ("K", "dist", "R", "t", "image_size", "time_offset"):
        assert torch.equal(getattr(loaded, field), getattr(cameras, field)), field
    document = json.loads(path.read_text())
    assert (document["format"], document["version"]) == ("holocap.cameras", 1)
    assert set(document["cameras"][0]) == {"name", "K", "R", "t", "image_size", "distortion", "time_offset"}
    assert list(tmp_path.iterdir()) == [path]  # the temporary file was renamed, not left behind


def test_json_save_replaces_an_existing_file(tmp_path):
    path = tmp_path / "cameras.json"
    path.write_text("old")
    cameras = arbitrary_cameras(2, seed=2)
    save_cameras_json(cameras.select([1]), path)
    assert load_cameras_json(path, dtype=torch.float32).names == ["cam1"]


def valid_document() -> dict:
    return {
        "format": "holocap.cameras",
        "version": 1,
        "cameras": [
            {
                "name": "left",
                "K": [[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]],
                "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                "t": [0.0, 0.0, 3.0],
                "image_size": [1280, 720],
                "distortion": [0.01, 0.0, 0.0, 0.0],
                "time_offset": 0.0,
            }
        ],
    }


def test_json_optional_fields_default_to_zero(tmp_path):
    document = valid_document()
    del document["cameras"][0]["distortion"], document["cameras"][0]["time_offset"]
    path = tmp_path / "minimal.json"
    path.write_text(json.dumps(document))
    cameras = load_cameras_json(path)
    assert torch.equal(cameras.dist, torch.zeros(1, 4, dtype=torch.float64))
    assert torch.equal(cameras.time_offset, torch.zeros(1, dtype=torch.float64))


def _delete_K(document):
    del document["cameras"][0]["K"]


def _bad_number(document):
    document["cameras"][0]["t"][1] = "zero"


def _short_distortion(document):
    document["cameras"][0]["distortion"] = [0.0, 0.0, 0.0]


def _version_two(document):
    document["version"] = 2


def _wrong_format(document):
    document["format"] = "pose2sim"


def _float_image_size(document):
    document["cameras"][0]["image_size"] = [1280.0, 720]


def _not_a_rotation(document):
    document["cameras"][0]["R"][0][0] = 2.0


@pytest.mark.parametrize(
    ("corrupt", "field"),
    [
        (_delete_K, "cameras[0].K: missing"),
        (_bad_number, "cameras[0].t: expected a 3 array"),
        (_short_distortion, "cameras[0].distortion: expected a 4 array"),
        (_version_two, "version: expected 1, got 2"),
        (_wrong_format, "format: expected 'holocap.cameras'"),
        (_float_image_size, "cameras[0].image_size"),
        (_not_a_rotation, "Cameras.R[0]: not a rotation"),
    ],
)
def test_malformed_json_names_file_and_field(tmp_path, corrupt, field):
    document = valid_document()
    corrupt(document)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(document))
    with pytest.raises(CameraFileError) as raised:
        load_cameras_json(path)
    assert str(path) in str(raised.value) and field in str(raised.value)


def test_unreadable_json_names_the_file(tmp_path):
    path = tmp_path / "truncated.json"
    path.write_text('{"format": "holocap.cameras", ')
    with pytest.raises(CameraFileError, match="truncated.json: unreadable JSON"):
        load_cameras_json(path)
    assert issubclass(CameraFileError, ValueError)


# --- Qualisys: malformed files (no shared data needed) ----------------------------------

MINIMAL_QCA = """<?xml version='1.0' encoding='ASCII'?>
<calibration>
  <cameras>
    <camera active="1" serial="cam01" viewrotation="0">
      <fov_video bottom="719" left="0" right="1279" top="0"/>
      <transform r11="1" r12="0" r13="0" r21="0" r22="0" r23="1" r31="0" r32="-1" r33="0" x="0" y="-3000" z="1000"/>
      <intrinsic centerPointU="40928" centerPointV="23008" focalLengthU="64000" focalLengthV="64000"
        radialDistortion1="-0.05" radialDistortion2="0.1" radialDistortion3="0" skew="0"
        tangentalDistortion1="0.001" tangentalDistortion2="-0.002"/>
    </camera>
  </cameras>
</calibration>
"""


def test_minimal_qualisys_file_converts_units_and_axes(tmp_path):
    path = tmp_path / "minimal.qca.txt"
    path.write_text(MINIMAL_QCA)
    cameras = load_qualisys_calibration(path)
    # Camera at file (0, -3, 1) m, z-up; holocap y-up puts it at (0, 1, 3).
    torch.testing.assert_close(cameras.centers[0], torch.tensor([0.0, 1.0, 3.0], dtype=torch.float64))
    # Its rows are the camera axes: x = world x, y (image up) = world z, z = -world y, so it
    # looks along file +y, i.e. holocap -z, with the image top towards holocap +y.
    torch.testing.assert_close(cameras.optical_axes[0], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(cameras.R[0, 1], torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(
        cameras.K[0], torch.tensor([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    )
    assert cameras.image_size.tolist() == [[1280, 720]]
    torch.testing.assert_close(cameras.dist[0], torch.tensor([-0.05, 0.1, 0.001, -0.002], dtype=torch.float64))


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ('focalLengthU="64000"', "", "<intrinsic> lacks attribute 'focalLengthU'"),
        ('x="0"', 'x="zero"', "<transform> x='zero' is not a number"),
        ('r11="1"', 'r11="2"', "Cameras.R[0]: not a rotation"),
        ("<fov_video", "<fov_other", "missing <fov_video> element"),
        ('radialDistortion3="0"', 'radialDistortion3="0.01"', "radialDistortion3=0.01 is not supported"),
        ('viewrotation="0"', 'viewrotation="90"', "viewrotation='90' is not supported"),
        ("</cameras>", "", "unreadable XML"),
        ('serial="cam01"', "", "camera #0: missing attribute 'serial'"),
    ],
)
def test_malformed_qualisys_file_names_file_and_field(tmp_path, old, new, field):
    assert old in MINIMAL_QCA
    path = tmp_path / "broken.qca.txt"
    path.write_text(MINIMAL_QCA.replace(old, new))
    with pytest.raises(CameraFileError) as raised:
        load_qualisys_calibration(path)
    assert str(path) in str(raised.value) and field in str(raised.value)


# --- Qualisys: the Pose2Sim demo calibration ----------------------------------------------


@pytest.fixture
def demo_calibration() -> Path:
    if not DEMO_CALIBRATION.is_file():
        pytest.skip(f"needs the shared demo data at {DEMO_CALIBRATION} (the checkout's sibling 'shared' folder)")
    return DEMO_CALIBRATION


def parse_demo_independently(path: Path) -> list[dict]:
    """The raw numbers of each <camera>, read without the reader under test."""
    cameras = []
    for element in ElementTree.parse(path).getroot().iter("camera"):
        transform = element.find("transform").attrib
        intrinsic = {key: float(value) for key, value in element.find("intrinsic").attrib.items()}
        fov = {key: int(value) for key, value in element.find("fov_video").attrib.items()}
        cameras.append(
            {
                "serial": element.get("serial"),
                "position_m": np.array([float(transform[axis]) for axis in "xyz"]) / 1000,
                "intrinsic": intrinsic,
                "fov": fov,
            }
        )
    return cameras


def point_nearest_to_lines(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Least-squares point closest to the lines origin + s * direction, (C, 3) each."""
    projectors = np.eye(3) - directions[:, :, None] * directions[:, None, :]
    return np.linalg.solve(projectors.sum(0), np.einsum("cij,cj->i", projectors, origins))


def test_demo_calibration_camera_centres(demo_calibration):
    raw = parse_demo_independently(demo_calibration)
    cameras = load_qualisys_calibration(demo_calibration)
    assert cameras.names == [camera["serial"] for camera in raw] and len(cameras) == 4
    for index, camera in enumerate(raw):
        x, y, z = camera["position_m"]
        # z-up file world to y-up holocap world: (x, y, z) -> (x, z, -y).
        np.testing.assert_allclose(cameras.centers[index].numpy(), [x, z, -y], atol=1e-12)


def test_demo_cameras_look_at_the_capture_volume(demo_calibration):
    cameras = load_qualisys_calibration(demo_calibration)
    centers, axes = cameras.centers.numpy(), cameras.optical_axes.numpy()
    target = point_nearest_to_lines(centers, axes)
    for index in range(len(cameras)):
        to_target = target - centers[index]
        distance = np.linalg.norm(to_target)
        angle = math.degrees(math.acos(np.clip(axes[index] @ to_target / distance, -1, 1)))
        assert 2.0 < distance < 4.0, (cameras.names[index], distance)
        assert angle < 15.0, (cameras.names[index], angle)
        # Image "down" (camera +y) points down in the y-up world: the frames are upright.
        assert cameras.R[index, 1, 1] < -0.5
    # The volume sits above the floor, below the cameras.
    assert 0.0 < target[1] < centers[:, 1].min()


def test_demo_intrinsics_match_the_stated_field_of_view(demo_calibration):
    raw = parse_demo_independently(demo_calibration)
    cameras = load_qualisys_calibration(demo_calibration)
    for index, camera in enumerate(raw):
        fov, intrinsic = camera["fov"], camera["intrinsic"]
        width, height = fov["right"] - fov["left"] + 1, fov["bottom"] - fov["top"] + 1
        assert cameras.image_size[index].tolist() == [width, height] == [1088, 1920]  # portrait
        # The sensor extent in the file's units is the fov_video extent times 64: the pixel
        # quantities are in 1/64 pixel.
        assert intrinsic["sensorMaxU"] == 64 * fov["right"] and intrinsic["sensorMaxV"] == 64 * fov["bottom"]
        fx, fy = cameras.focal[index].tolist()
        assert fx == pytest.approx(intrinsic["focalLengthU"] / 64) and fy == pytest.approx(fx, rel=1e-3)
        cx, cy = cameras.principal_point[index].tolist()
        assert abs(cx - (width - 1) / 2) < 0.05 * width and abs(cy - (height - 1) / 2) < 0.05 * height
        # A phone main camera filming portrait video: the long (vertical) side sees about
        # 60 degrees, within 15 degrees of holocap's default prior, the short side about 36.
        vertical_fov = 2 * math.degrees(math.atan(height / 2 / fy))
        horizontal_fov = 2 * math.degrees(math.atan(width / 2 / fx))
        assert abs(vertical_fov - DEFAULT_LONG_SIDE_FOV_DEG) < 15.0
        assert horizontal_fov < vertical_fov


def test_demo_calibration_survives_the_json_round_trip(demo_calibration, tmp_path):
    cameras = load_qualisys_calibration(demo_calibration)
    save_cameras_json(cameras, tmp_path / "demo.json")
    loaded = load_cameras_json(tmp_path / "demo.json")
    assert isinstance(loaded, Cameras) and torch.equal(loaded.R, cameras.R) and torch.equal(loaded.K, cameras.K)
