"""Tests of holocap.io on small synthetic videos and images written with OpenCV.

Each synthetic frame carries its index as the grey level of its top half, so decoding the
level tells which frame came out, even through lossy codecs.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

import holocap.io.fingerprint
from holocap.io import (
    InputError,
    TruncatedStreamWarning,
    VideoSource,
    open_source,
    source_fingerprint,
)

WIDTH, HEIGHT, FRAME_COUNT, FPS = 64, 48, 10, 10.0
LEVEL_OFFSET, LEVEL_STEP = 10, 20
RED_BGR = (0, 0, 255)
SHARED_VIDEOS = Path(__file__).resolve().parents[1].parent / "shared/data/pose2sim_demo/videos"


def synthetic_frame_bgr(index: int, rng: np.random.Generator) -> np.ndarray:
    """``(HEIGHT, WIDTH, 3)`` BGR: top half grey coding ``index``, bottom-left red, rest noise.

    The noise makes every frame a few kilobytes, so cutting a file in half cuts through
    frame data rather than through the header.
    """
    frame = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    frame[: HEIGHT // 2] = LEVEL_OFFSET + LEVEL_STEP * index
    frame[HEIGHT // 2 :, : WIDTH // 2] = RED_BGR
    frame[HEIGHT // 2 :, WIDTH // 2 :] = rng.integers(0, 256, (HEIGHT // 2, WIDTH // 2, 3))
    return frame


def decoded_index(image: np.ndarray) -> int:
    """The index coded in the top half of a synthetic frame, ``image`` ``(H, W, 3)``."""
    return round((float(image[: image.shape[0] // 2].mean()) - LEVEL_OFFSET) / LEVEL_STEP)


def write_video(path: Path, fourcc: str, frame_count: int = FRAME_COUNT) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), FPS, (WIDTH, HEIGHT))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} to {path.name}"
    rng = np.random.default_rng(0)
    for index in range(frame_count):
        writer.write(synthetic_frame_bgr(index, rng))
    writer.release()
    return path


def mp4_box_chain(data: bytes | bytearray, box_types: list[bytes]) -> list[tuple[int, int]]:
    """``(offset, size)`` of each box along a path such as ``[b"moov", b"trak", b"tkhd"]``."""
    start, end, chain = 0, len(data), []
    for box_type in box_types:
        offset = start
        while offset < end:
            size, found_type = struct.unpack_from(">I4s", data, offset)
            if found_type == box_type:
                break
            offset += size
        else:
            raise AssertionError(f"no {box_type!r} box in the MP4 written by OpenCV")
        chain.append((offset, size))
        start, end = offset + 8, offset + size
    return chain


def write_rotated_copy(source: Path, target: Path, degrees: int) -> Path:
    """Copy an MP4 with its track's display matrix set to rotate ``degrees`` clockwise.

    This is how phones record portrait video: landscape frames plus a display matrix in the
    track header (``tkhd``), which players apply. No tool beyond the standard library needed.
    """
    data = bytearray(source.read_bytes())
    tkhd_offset, _ = mp4_box_chain(data, [b"moov", b"trak", b"tkhd"])[-1]
    version = data[tkhd_offset + 8]
    matrix_offset = tkhd_offset + (48 if version == 0 else 60)
    cos, sin = round(math.cos(math.radians(degrees))), round(math.sin(math.radians(degrees)))
    fixed_one, fraction_one = 1 << 16, 1 << 30  # 16.16 for a, b, c, d; 2.30 for w
    matrix = (cos * fixed_one, sin * fixed_one, 0, -sin * fixed_one, cos * fixed_one, 0)
    matrix += (0, 0, fraction_one)  # no translation
    struct.pack_into(">9i", data, matrix_offset, *matrix)
    target.write_bytes(data)
    return target


def write_variable_rate_copy(source: Path, target: Path) -> tuple[Path, list[float]]:
    """Copy an MP4 with frames alternating between half and 1.5 times the nominal duration.

    Rewrites the sample-duration table (``stts``), keeping the total duration so the edit
    list still covers every frame. Returns the copy and its true frame start times (s).
    """
    data = bytearray(source.read_bytes())
    mdhd_offset, _ = mp4_box_chain(data, [b"moov", b"trak", b"mdia", b"mdhd"])[-1]
    assert data[mdhd_offset + 8] == 0, "expected a version-0 mdhd"
    (timescale,) = struct.unpack_from(">I", data, mdhd_offset + 20)
    chain = mp4_box_chain(data, [b"moov", b"trak", b"mdia", b"minf", b"stbl", b"stts"])
    stts_offset, stts_size = chain[-1]
    (nominal,) = struct.unpack_from(">I", data, stts_offset + 20)
    durations = [(nominal if index % 2 else 3 * nominal) // 2 for index in range(FRAME_COUNT)]
    entries = b"".join(struct.pack(">II", 1, duration) for duration in durations)
    stts = struct.pack(">I4sII", 16 + len(entries), b"stts", 0, FRAME_COUNT) + entries
    growth = len(stts) - stts_size
    # The moov box follows the frame data in OpenCV's MP4s, so growing it moves no sample.
    for offset, size in chain[:-1]:
        struct.pack_into(">I", data, offset, size + growth)
    data[stts_offset : stts_offset + stts_size] = stts
    target.write_bytes(data)
    return target, list(np.cumsum([0, *durations[:-1]]) / timescale)


def write_exif_oriented_jpeg(path: Path, image_bgr: np.ndarray, orientation: int) -> Path:
    """Write a JPEG with an EXIF orientation tag, as phone cameras do for portrait photos."""
    ok, encoded = cv2.imencode(".jpg", image_bgr)
    assert ok
    orientation_entry = struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)  # tag, SHORT, 1 value
    ifd = struct.pack(">H", 1) + orientation_entry + struct.pack(">I", 0)
    exif = b"Exif\x00\x00" + b"MM\x00\x2a" + struct.pack(">I", 8) + ifd
    app1 = b"\xff\xe1" + struct.pack(">H", len(exif) + 2) + exif
    jpeg = encoded.tobytes()
    path.write_bytes(jpeg[:2] + app1 + jpeg[2:])  # right after the SOI marker
    return path


def write_image_folder(folder: Path, frame_count: int = FRAME_COUNT) -> Path:
    """PNG frames named ``frame1.png`` ... so plain string sorting would misorder them."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    for index in range(frame_count):
        extension = ".PNG" if index == 3 else ".png"  # extensions match whatever their case
        cv2.imwrite(str(folder / f"frame{index + 1}{extension}"), synthetic_frame_bgr(index, rng))
    (folder / "notes.txt").write_text("not a frame")
    shutil.copy(folder / "frame1.png", folder / ".frame0.png")  # hidden metadata-like file
    return folder


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("videos")
    return {
        "avi": write_video(folder / "clip.avi", "MJPG"),
        "mp4": write_video(folder / "clip.mp4", "mp4v"),
    }


def assert_is_red(image: np.ndarray) -> None:
    red_patch = image[HEIGHT // 2 :, : WIDTH // 2].reshape(-1, 3).mean(axis=0)
    assert red_patch[0] > 200 and red_patch[1] < 50 and red_patch[2] < 50, red_patch


@pytest.mark.parametrize("container", ["avi", "mp4"])
def test_video_frames_come_in_order_with_container_timestamps(videos, container):
    source = open_source(videos[container])
    assert isinstance(source, VideoSource)
    assert (source.name, source.frame_count, len(source)) == ("clip", FRAME_COUNT, FRAME_COUNT)
    assert source.fps == pytest.approx(FPS)
    assert source.size == (WIDTH, HEIGHT)

    frames = list(source)
    assert [frame.index for frame in frames] == list(range(FRAME_COUNT))
    assert [decoded_index(frame.image) for frame in frames] == list(range(FRAME_COUNT))
    assert [frame.timestamp for frame in frames] == pytest.approx(np.arange(FRAME_COUNT) / FPS)
    for frame in frames:
        assert frame.image.shape == (HEIGHT, WIDTH, 3) and frame.image.dtype == np.uint8
    assert_is_red(frames[0].image)
    assert not source.ended_early


def test_video_range_and_stride(videos):
    source = open_source(videos["avi"])
    frames = list(source.frames(start=2, stop=9, stride=3))
    assert [frame.index for frame in frames] == [2, 5, 8]
    assert [decoded_index(frame.image) for frame in frames] == [2, 5, 8]
    assert [frame.timestamp for frame in frames] == pytest.approx([0.2, 0.5, 0.8])
    # Like slicing, a stop past the end is clamped; a start past it gives nothing.
    assert [frame.index for frame in source.frames(start=8, stop=100)] == [8, 9]
    assert list(source.frames(start=50)) == []
    # Every call reads afresh, so a source can be iterated again.
    assert len(list(source)) == len(list(source)) == FRAME_COUNT


@pytest.mark.parametrize("arguments", [{"stride": 0}, {"start": -1}, {"stop": -2}])
def test_invalid_range_is_rejected_at_call_time(videos, arguments):
    with pytest.raises(ValueError):
        open_source(videos["avi"]).frames(**arguments)


def test_variable_frame_rate_uses_container_timestamps(videos, tmp_path):
    path, true_times = write_variable_rate_copy(videos["mp4"], tmp_path / "vfr.mp4")
    frames = list(open_source(path))
    assert [decoded_index(frame.image) for frame in frames] == list(range(FRAME_COUNT))
    assert [frame.timestamp for frame in frames] == pytest.approx(true_times, abs=1e-6)
    assert true_times != pytest.approx(np.arange(FRAME_COUNT) / FPS), "test would not tell"


@pytest.mark.parametrize("degrees", [90, 180, 270])
def test_rotation_metadata_is_applied(videos, tmp_path, degrees):
    rotated_path = write_rotated_copy(videos["mp4"], tmp_path / f"rot{degrees}.mp4", degrees)
    probe = cv2.VideoCapture(str(rotated_path), cv2.CAP_FFMPEG)
    assert probe.get(cv2.CAP_PROP_ORIENTATION_META) == degrees, "display matrix not written"
    probe.release()

    rotated = open_source(rotated_path)
    expected_size = (HEIGHT, WIDTH) if degrees in (90, 270) else (WIDTH, HEIGHT)
    assert rotated.size == expected_size
    upright_frames = list(open_source(videos["mp4"]))
    rotated_frames = list(rotated)
    assert len(rotated_frames) == FRAME_COUNT
    for upright, turned in zip(upright_frames, rotated_frames):
        # Same bitstream, so the rotated decode is exactly the clockwise-turned original.
        np.testing.assert_array_equal(turned.image, np.rot90(upright.image, k=-degrees // 90))
        assert (turned.image.shape[1], turned.image.shape[0]) == expected_size


def test_truncated_video_yields_decodable_frames_then_reports(videos, tmp_path):
    data = videos["avi"].read_bytes()
    truncated_path = tmp_path / "cut.avi"
    truncated_path.write_bytes(data[: len(data) // 2])
    source = open_source(truncated_path)
    assert source.frame_count == FRAME_COUNT  # the header still declares every frame

    with pytest.warns(TruncatedStreamWarning, match=r"cut\.avi.*ended after \d+ of 10"):
        frames = list(source)
    assert source.ended_early
    assert 0 < len(frames) < FRAME_COUNT
    # The frame the cut went through may be partly garbage; the ones before are intact.
    assert [decoded_index(frame.image) for frame in frames[:-1]] == list(range(len(frames) - 1))

    # A range that ends before the cut is complete, and says so.
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedStreamWarning)
        assert len(list(source.frames(stop=2))) == 2
    assert not source.ended_early


def test_image_folder_in_natural_order_with_configured_fps(tmp_path):
    folder = write_image_folder(tmp_path / "cam_left")
    source = open_source(folder, image_fps=25.0)
    assert (source.name, source.frame_count, source.fps) == ("cam_left", FRAME_COUNT, 25.0)
    assert source.size == (WIDTH, HEIGHT)
    assert [path.name for path in source.files][:3] == ["frame1.png", "frame2.png", "frame3.png"]

    frames = list(source.frames(stride=2))
    assert [frame.index for frame in frames] == [0, 2, 4, 6, 8]
    assert [decoded_index(frame.image) for frame in frames] == [0, 2, 4, 6, 8]
    assert [frame.timestamp for frame in frames] == pytest.approx(np.array([0, 2, 4, 6, 8]) / 25.0)
    assert_is_red(frames[0].image)


def test_single_image_is_a_one_frame_source(tmp_path):
    image_path = tmp_path / "still.png"
    cv2.imwrite(str(image_path), synthetic_frame_bgr(7, np.random.default_rng(0)))
    source = open_source(image_path)
    (frame,) = list(source)
    assert (source.name, source.frame_count, source.size) == ("still", 1, (WIDTH, HEIGHT))
    assert (frame.index, frame.timestamp, decoded_index(frame.image)) == (0, 0.0, 7)
    assert_is_red(frame.image)


def test_exif_orientation_of_phone_photo_is_applied(tmp_path):
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[:8, :8] = 255  # marker in the stored top-left corner
    path = write_exif_oriented_jpeg(tmp_path / "portrait.jpg", image, orientation=6)
    (frame,) = list(open_source(path))
    # EXIF orientation 6 means "rotate 90 degrees clockwise to display".
    assert frame.image.shape == (WIDTH, HEIGHT, 3)
    assert frame.image[:8, -8:].mean() > 200 and frame.image[:8, :8].mean() < 50


def test_image_of_another_size_in_a_folder_names_the_file(tmp_path):
    folder = write_image_folder(tmp_path / "frames", frame_count=3)
    cv2.imwrite(str(folder / "frame3.png"), np.zeros((10, 20, 3), np.uint8))
    frames = []
    with pytest.raises(InputError, match=r"frame3\.png: is 20x10 but .* frame1\.png is 64x48"):
        frames.extend(open_source(folder))
    assert len(frames) == 2


def write_truncated_mp4(folder: Path, videos: dict[str, Path]) -> Path:
    data = videos["mp4"].read_bytes()
    path = folder / "cut.mp4"
    path.write_bytes(data[: len(data) // 2])
    return path


def write_frameless_video(folder: Path, _videos: dict[str, Path]) -> Path:
    return write_video(folder / "no_frames.avi", "MJPG", frame_count=0)


def write_zero_byte_video(folder: Path, _videos: dict[str, Path]) -> Path:
    path = folder / "zero.mp4"
    path.touch()
    return path


def write_text_as_image(folder: Path, _videos: dict[str, Path]) -> Path:
    path = folder / "fake.png"
    path.write_text("this is not a PNG")
    return path


def write_text_as_video(folder: Path, _videos: dict[str, Path]) -> Path:
    path = folder / "fake.mov"
    path.write_text("this is not a video")
    return path


def make_empty_folder(folder: Path, _videos: dict[str, Path]) -> Path:
    path = folder / "empty_dir"
    path.mkdir()
    (path / "readme.txt").write_text("no images here")
    return path


def missing_path(folder: Path, _videos: dict[str, Path]) -> Path:
    return folder / "missing.mp4"


@pytest.mark.parametrize(
    ("make_input", "problem"),
    [
        (missing_path, "does not exist"),
        (write_zero_byte_video, r"empty file \(0 bytes\)"),
        (write_truncated_mp4, "cannot open it as a video"),
        (write_frameless_video, "no decodable frames"),
        (write_text_as_video, "cannot open it as a video"),
        (write_text_as_image, "cannot be decoded as an image"),
        (make_empty_folder, "contains no images"),
    ],
)
def test_bad_input_raises_input_error_naming_the_file(tmp_path, videos, make_input, problem):
    path = make_input(tmp_path, videos)
    with pytest.raises(InputError, match=problem) as caught:
        open_source(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert caught.value.path == path
    assert isinstance(caught.value, ValueError)


def test_fingerprint_survives_copy_rename_and_touch_but_not_content_change(videos, tmp_path):
    original = source_fingerprint(videos["avi"])
    copy = tmp_path / "elsewhere" / "renamed.avi"
    copy.parent.mkdir()
    shutil.copyfile(videos["avi"], copy)
    os.utime(copy, (0, 0))
    assert source_fingerprint(copy) == original
    assert len(original) == 64 and int(original, 16) >= 0
    assert source_fingerprint(videos["mp4"]) != original

    folder = write_image_folder(tmp_path / "frames")
    folder_fingerprint = source_fingerprint(folder)
    assert source_fingerprint(folder.rename(tmp_path / "frames_renamed")) == folder_fingerprint
    (tmp_path / "frames_renamed" / "frame10.png").unlink()
    assert source_fingerprint(tmp_path / "frames_renamed") != folder_fingerprint


def test_fingerprint_samples_only_the_ends_of_large_files(tmp_path, monkeypatch):
    # BMP stores raw pixels, so any byte can change without breaking the decode.
    monkeypatch.setattr(holocap.io.fingerprint, "SAMPLE_BYTES", 1024)
    image_path = tmp_path / "still.bmp"
    cv2.imwrite(str(image_path), synthetic_frame_bgr(1, np.random.default_rng(0)))
    before = source_fingerprint(image_path)

    data = bytearray(image_path.read_bytes())
    assert len(data) > 3 * 1024
    data[len(data) // 2] ^= 0xFF
    image_path.write_bytes(data)
    assert source_fingerprint(image_path) == before, "middle bytes are outside the sample"

    data[-1] ^= 0xFF
    image_path.write_bytes(data)
    assert source_fingerprint(image_path) != before


def test_pose2sim_demo_videos():
    if not SHARED_VIDEOS.is_dir():
        pytest.skip(f"shared demo data not present at {SHARED_VIDEOS}")
    sources = [open_source(path) for path in sorted(SHARED_VIDEOS.glob("cam*.mp4"))]
    assert [source.name for source in sources] == ["cam01", "cam02", "cam03", "cam04"]
    for source in sources:
        assert (source.frame_count, source.fps) == (100, pytest.approx(60.0))
        width, height = source.size
        assert height == 1920 and width in (1080, 1088), source  # portrait, stored upright

    frames = list(sources[0])
    assert len(frames) == 100 and not sources[0].ended_early
    assert frames[0].image.shape == (1920, 1080, 3)
    assert np.diff([frame.timestamp for frame in frames]) == pytest.approx(np.full(99, 1 / 60))
