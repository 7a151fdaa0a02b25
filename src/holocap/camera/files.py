"""Camera files: holocap's own JSON format and Qualisys ``.qca.txt`` calibrations.

Both readers raise ``CameraFileError`` (a ValueError) naming the file and the field for
any malformed input. See docs/CAMERAS.md for the schemas and conventions.
"""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import torch

from holocap.atomic import write_text_atomic

from .cameras import Y_UP_FROM_Z_UP, Cameras

CAMERAS_FORMAT = "holocap.cameras"
CAMERAS_VERSION = 1

# Qualisys stores pixel quantities (focal lengths, centre point, sensor extent) in
# 1/64-pixel "subpixel" units.
QUALISYS_SUBPIXELS_PER_PIXEL = 64.0

# A Qualisys camera looks along its -z axis with y up in the image; OpenCV's looks along +z
# with y down. Flipping y and z (a half turn about x) maps the one to the other.
OPENCV_FROM_QUALISYS_CAMERA = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))


class CameraFileError(ValueError):
    """A camera file is unreadable or malformed; the message names the file and the field."""


def save_cameras_json(cameras: Cameras, path: str | os.PathLike) -> None:
    """Write ``cameras`` as a holocap camera file (format ``holocap.cameras``, version 1).

    Atomic: the JSON goes to a temporary file in the same folder, which then replaces
    ``path``, so readers never see a half-written file. Values are written as float64
    (shortest repr), so a float64 round trip is exact.
    """
    path = Path(path)
    cameras = cameras.to(dtype=torch.float64, device="cpu")
    document = {
        "format": CAMERAS_FORMAT,
        "version": CAMERAS_VERSION,
        "cameras": [
            {
                "name": name,
                "K": cameras.K[index].tolist(),
                "R": cameras.R[index].tolist(),
                "t": cameras.t[index].tolist(),
                "image_size": cameras.image_size[index].tolist(),
                "distortion": cameras.dist[index].tolist(),
                "time_offset": cameras.time_offset[index].item(),
            }
            for index, name in enumerate(cameras.names)
        ],
    }
    write_text_atomic(path, json.dumps(document, indent=2) + "\n")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _number_array(path: Path, field: str, value, shape: tuple[int, ...]) -> list:
    """``value`` checked to be a nested list of finite numbers of ``shape``."""

    def matches(item, dimensions: tuple[int, ...]) -> bool:
        if not dimensions:
            return _is_number(item)
        return isinstance(item, list) and len(item) == dimensions[0] and all(matches(x, dimensions[1:]) for x in item)

    if not matches(value, shape):
        text = "x".join(str(size) for size in shape)
        raise CameraFileError(f"{path}: {field}: expected a {text} array of finite numbers, got {value!r}")
    return value


def load_cameras_json(path: str | os.PathLike, dtype: torch.dtype = torch.float64) -> Cameras:
    """Read a holocap camera file (see ``save_cameras_json`` and docs/CAMERAS.md).

    "distortion" and "time_offset" may be omitted (zero); every other field is required.
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CameraFileError(f"{path}: unreadable JSON: {error}") from error
    if not isinstance(document, dict):
        raise CameraFileError(f"{path}: expected a JSON object at the top level")
    if document.get("format") != CAMERAS_FORMAT:
        raise CameraFileError(f"{path}: format: expected {CAMERAS_FORMAT!r}, got {document.get('format')!r}")
    version = document.get("version")
    if type(version) is not int or version != CAMERAS_VERSION:
        raise CameraFileError(f"{path}: version: expected {CAMERAS_VERSION}, got {version!r}")
    entries = document.get("cameras")
    if not isinstance(entries, list) or not entries:
        raise CameraFileError(f"{path}: cameras: expected a non-empty list")

    names, K, R, t, sizes, distortions, offsets = [], [], [], [], [], [], []
    for index, entry in enumerate(entries):
        where = f"cameras[{index}]"
        if not isinstance(entry, dict):
            raise CameraFileError(f"{path}: {where}: expected an object")
        for required in ("name", "K", "R", "t", "image_size"):
            if required not in entry:
                raise CameraFileError(f"{path}: {where}.{required}: missing")
        if not isinstance(entry["name"], str) or not entry["name"]:
            raise CameraFileError(f"{path}: {where}.name: expected a non-empty string, got {entry['name']!r}")
        size = entry["image_size"]
        if not (isinstance(size, list) and len(size) == 2 and all(type(v) is int and v > 0 for v in size)):
            raise CameraFileError(
                f"{path}: {where}.image_size: expected [width, height] positive integers, got {size!r}"
            )
        offset = entry.get("time_offset", 0.0)
        if not _is_number(offset):
            raise CameraFileError(f"{path}: {where}.time_offset: expected a finite number of seconds, got {offset!r}")
        names.append(entry["name"])
        K.append(_number_array(path, f"{where}.K", entry["K"], (3, 3)))
        R.append(_number_array(path, f"{where}.R", entry["R"], (3, 3)))
        t.append(_number_array(path, f"{where}.t", entry["t"], (3,)))
        distortions.append(_number_array(path, f"{where}.distortion", entry.get("distortion", [0.0] * 4), (4,)))
        sizes.append(size)
        offsets.append(offset)
    try:
        return Cameras(
            names=names,
            K=torch.tensor(K, dtype=torch.float64),
            dist=torch.tensor(distortions, dtype=torch.float64),
            R=torch.tensor(R, dtype=torch.float64),
            t=torch.tensor(t, dtype=torch.float64),
            image_size=torch.tensor(sizes, dtype=torch.int64),
            time_offset=torch.tensor(offsets, dtype=torch.float64),
        ).to(dtype=dtype)
    except ValueError as error:
        raise CameraFileError(f"{path}: {error}") from error


def _qualisys_numbers(
    path: Path, camera: str, element: ElementTree.Element | None, tag: str, names: list[str]
) -> list[float]:
    """The attributes ``names`` of ``element`` (a ``<tag>`` of ``camera``) as finite floats."""
    if element is None:
        raise CameraFileError(f"{path}: camera {camera}: missing <{tag}> element")
    values = []
    for name in names:
        text = element.get(name)
        if text is None:
            raise CameraFileError(f"{path}: camera {camera}: <{tag}> lacks attribute {name!r}")
        try:
            value = float(text)
        except ValueError:
            raise CameraFileError(f"{path}: camera {camera}: <{tag}> {name}={text!r} is not a number") from None
        if not math.isfinite(value):
            raise CameraFileError(f"{path}: camera {camera}: <{tag}> {name}={text!r} is not finite")
        values.append(value)
    return values


def load_qualisys_calibration(path: str | os.PathLike, dtype: torch.dtype = torch.float64) -> Cameras:
    """Read a Qualisys (QTM) ``.qca.txt`` XML calibration, in holocap's y-up world.

    Conversions (checked on the Pose2Sim demo calibration, see docs/CAMERAS.md):

    - names: the ``serial`` attribute; every ``<camera>`` is read, active or not.
    - image size: the ``<fov_video>`` rectangle, inclusive pixel bounds:
      (right - left + 1, bottom - top + 1).
    - K: ``focalLengthU/V`` and ``centerPointU/V`` are in 1/64 pixel; the centre point is
      on the sensor, so the ``fov_video`` left/top offset is subtracted. Taken as
      OpenCV-convention pixels with no half-pixel shift.
    - distortion: ``radialDistortion1/2`` and ``tangentalDistortion1/2`` are taken as
      OpenCV's dimensionless k1, k2, p1, p2 without rescaling (they act on normalised
      coordinates, so pixel units do not enter); a nonzero ``radialDistortion3`` or
      ``skew`` is rejected rather than silently dropped.
    - pose: ``<transform>`` x, y, z is the camera centre in millimetres; the matrix M with
      M[i][j] = r{i+1}{j+1} has the camera's axes as its ROWS (M^T is camera-to-world), for
      a camera looking along its -z with y up, so R_opencv = diag(1, -1, -1) @ M.
    - world: the file's world is z-up; it is rotated to holocap's y-up world by
      ``Y_UP_FROM_Z_UP``. To get the file's own world back, call
      ``cameras.transform_world(Y_UP_FROM_Z_UP.T)``.
    - time offsets: zero (the file has none).

    ``viewrotation`` other than 0 (video rotated against the sensor) is rejected.
    """
    path = Path(path)
    try:
        root = ElementTree.parse(path).getroot()
    except (OSError, ElementTree.ParseError) as error:
        raise CameraFileError(f"{path}: unreadable XML: {error}") from error
    elements = root.findall("cameras/camera")
    if root.tag != "calibration" or not elements:
        raise CameraFileError(f"{path}: expected <calibration><cameras><camera .../>..., found no <camera> elements")

    names, K, R, t, sizes, distortions = [], [], [], [], [], []
    for index, element in enumerate(elements):
        serial = element.get("serial")
        if not serial:
            raise CameraFileError(f"{path}: camera #{index}: missing attribute 'serial'")
        camera = repr(serial)
        if element.get("viewrotation", "0") != "0":
            raise CameraFileError(
                f"{path}: camera {camera}: viewrotation={element.get('viewrotation')!r} is not supported (only 0)"
            )
        left, right, top, bottom = _qualisys_numbers(
            path, camera, element.find("fov_video"), "fov_video", ["left", "right", "top", "bottom"]
        )
        width, height = right - left + 1, bottom - top + 1
        if width <= 0 or height <= 0 or not float(width).is_integer() or not float(height).is_integer():
            raise CameraFileError(f"{path}: camera {camera}: <fov_video> gives an invalid image size {width}x{height}")
        intrinsic = element.find("intrinsic")
        fu, fv, cu, cv, k1, k2, k3, p1, p2, skew = _qualisys_numbers(
            path, camera, intrinsic, "intrinsic",
            ["focalLengthU", "focalLengthV", "centerPointU", "centerPointV", "radialDistortion1",
             "radialDistortion2", "radialDistortion3", "tangentalDistortion1", "tangentalDistortion2", "skew"],
        )
        for name, value in (("radialDistortion3", k3), ("skew", skew)):
            if value != 0.0:
                raise CameraFileError(f"{path}: camera {camera}: <intrinsic> {name}={value} is not supported (only 0)")
        transform = _qualisys_numbers(
            path, camera, element.find("transform"), "transform",
            ["x", "y", "z"] + [f"r{row}{column}" for row in (1, 2, 3) for column in (1, 2, 3)],
        )
        scale = QUALISYS_SUBPIXELS_PER_PIXEL
        rotation = OPENCV_FROM_QUALISYS_CAMERA @ torch.tensor(transform[3:], dtype=torch.float64).reshape(3, 3)
        center_m = torch.tensor(transform[:3], dtype=torch.float64) / 1000.0
        names.append(serial)
        K.append([[fu / scale, 0.0, cu / scale - left], [0.0, fv / scale, cv / scale - top], [0.0, 0.0, 1.0]])
        R.append(rotation)
        t.append(-rotation @ center_m)
        sizes.append([int(width), int(height)])
        distortions.append([k1, k2, p1, p2])
    try:
        cameras = Cameras(
            names=names,
            K=torch.tensor(K, dtype=torch.float64),
            dist=torch.tensor(distortions, dtype=torch.float64),
            R=torch.stack(R),
            t=torch.stack(t),
            image_size=torch.tensor(sizes, dtype=torch.int64),
        )
    except ValueError as error:
        raise CameraFileError(f"{path}: {error}") from error
    return cameras.transform_world(Y_UP_FROM_Z_UP).to(dtype=dtype)


def load_calibration(path: str | os.PathLike, dtype: torch.dtype = torch.float64) -> Cameras:
    """A calibration file by its name: holocap's ``cameras.json`` or a Qualisys ``.qca.txt``."""
    path = Path(path)
    if path.name.endswith(".qca.txt"):
        return load_qualisys_calibration(path, dtype)
    if path.suffix == ".json":
        return load_cameras_json(path, dtype)
    raise CameraFileError(f"{path}: not a calibration holocap reads (cameras.json or a Qualisys .qca.txt)")
