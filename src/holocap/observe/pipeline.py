"""Running a detector over one or more cameras' recordings, with a resumable cache.

``observe(inputs)`` opens every input first (so a bad path fails before any work), then runs one
tracker per camera over its frames and returns ``Observations`` plus an ``ObserveReport``.

Cache: raw detections (``FrameDetection`` fields) are written per camera in chunks of
``CHUNK_FRAMES`` frames under ``<cache root>/observe/<key>/``, where the key hashes the input's
content fingerprint (``holocap.io.source_fingerprint``), the detector's identifier (name, version,
options) and the frame range. A re-run loads the chunks and skips detection; an interrupted run
(Ctrl-C, crash, a truncated file) keeps every chunk written so far — the partial chunk in flight
is written on the way out — and a re-run resumes after the last cached frame. σ is computed from
the raw detections after loading, so a new σ model never invalidates the cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from holocap.io import InputError, TruncatedStreamWarning, open_source, source_fingerprint
from holocap.npzfile import read_npz, write_npz_atomic
from holocap.observe.detector import FrameDetection, LandmarkDetector
from holocap.observe.observations import Observations
from holocap.observe.sigma import SigmaModel, packaged_sigma_model
from holocap.paths import cache_root

CHUNK_FRAMES = 20
CHUNK_FORMAT = "holocap.observe_chunk"
CHUNK_VERSION = 2  # 2: with "spread"
FIELDS = ("mean", "confidence", "visible", "region_scale", "world", "spread")


@dataclass
class CameraReport:
    """What happened on one camera."""

    name: str
    path: str
    frames_expected: int
    frames_decoded: int = 0
    frames_from_cache: int = 0
    frames_with_body: int = 0
    frames_with_face: int = 0
    frames_with_left_hand: int = 0
    frames_with_right_hand: int = 0
    redetections: int = 0
    side_flips: int = 0
    detector_failures: int = 0
    detection_seconds: float = 0.0
    frames_detected: int = 0
    problems: list[str] = field(default_factory=list)


@dataclass
class ObserveReport:
    cameras: list[CameraReport]
    detection_seconds: float = 0.0
    frames_detected: int = 0
    # The raw detector outputs behind the observations, for σ calibration: "confidence" (F, C, L),
    # "region_scale" (F, C, S) and "spread" (F, C, L).
    raw: dict[str, np.ndarray] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = []
        for c in self.cameras:
            out.append(f"{c.name}: {c.frames_decoded}/{c.frames_expected} frames decoded "
                       f"({c.frames_from_cache} from cache); body seen in {c.frames_with_body}, "
                       f"face {c.frames_with_face}, left hand {c.frames_with_left_hand}, "
                       f"right hand {c.frames_with_right_hand}")
            out.extend(f"  {c.name}: {problem}" for problem in c.problems)
            if c.frames_decoded and not c.frames_with_body:
                out.append(f"  {c.name}: no person was seen in any frame")
        return out


def _cache_key(fingerprint: str, detector: LandmarkDetector, start: int, stop: int | None, stride: int,
               video: bool) -> str:
    text = json.dumps([fingerprint, detector.identifier, start, stop, stride, video])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class _CameraCache:
    """Chunks of raw detections for one camera, keyed by position in the frame range."""

    def __init__(self, folder: Path | None) -> None:
        self.folder = folder
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)

    def load(self) -> dict[int, tuple[int, float, FrameDetection]]:
        """position → (frame index, timestamp, detection) for every cached frame."""
        found: dict[int, tuple[int, float, FrameDetection]] = {}
        if self.folder is None:
            return found
        for path in sorted(self.folder.glob("chunk_*.npz")):
            try:
                arrays = read_npz(path, CHUNK_FORMAT, CHUNK_VERSION, ValueError)
            except ValueError:
                # A damaged chunk, or one of an older layout, is recomputed: the camera is no longer
                # complete, whatever done.json said.
                path.unlink(missing_ok=True)
                (self.folder / "done.json").unlink(missing_ok=True)
                continue
            for row, position in enumerate(arrays["position"]):
                detection = FrameDetection(*(arrays[name][row] for name in FIELDS))
                found[int(position)] = (int(arrays["frame_index"][row]), float(arrays["timestamp"][row]), detection)
        return found

    def write(self, rows: list[tuple[int, int, float, FrameDetection]]) -> None:
        if self.folder is None or not rows:
            return
        arrays = {"format": np.array(CHUNK_FORMAT), "version": np.array(CHUNK_VERSION),
                  "position": np.array([r[0] for r in rows], np.int64),
                  "frame_index": np.array([r[1] for r in rows], np.int64),
                  "timestamp": np.array([r[2] for r in rows], np.float64)}
        for name in FIELDS:
            arrays[name] = np.stack([getattr(r[3], name) for r in rows])
        write_npz_atomic(self.folder / f"chunk_{rows[0][0]:07d}.npz", arrays)

    def status(self) -> dict | None:
        if self.folder is None or not (self.folder / "done.json").is_file():
            return None
        try:
            return json.loads((self.folder / "done.json").read_text())
        except (OSError, ValueError):
            return None

    def finish(self, status: dict) -> None:
        if self.folder is not None:
            temporary = self.folder / ".done.json.tmp"
            temporary.write_text(json.dumps(status))
            temporary.replace(self.folder / "done.json")


def _prefetch(frames, depth: int = 4):
    """Decode ahead in a thread (OpenCV releases the GIL) while the detector runs.

    Exceptions of the reader (e.g. ``InputError``) are re-raised in the caller; stopping early
    (the caller breaks or is interrupted) stops the reader.
    """
    done = object()
    slots: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def read():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TruncatedStreamWarning)  # reported via source.ended_early
                for frame in frames:
                    while not stop.is_set():
                        try:
                            slots.put(frame, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if stop.is_set():
                        return
            slots.put(done)
        except BaseException as error:  # handed to the consumer
            slots.put(error)

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    try:
        while True:
            item = slots.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


def _unique_names(names: list[str]) -> list[str]:
    out, seen = [], {}
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        out.append(name if seen[name] == 1 else f"{name}_{seen[name]}")
    return out


def observe(inputs, detector: LandmarkDetector | None = None, sigma_model: SigmaModel | None = None,
            start: int = 0, stop: int | None = None, stride: int = 1, video: bool = True,
            cache: bool = True, cache_dir: Path | None = None, progress: bool = False,
            workers: int | None = None) -> tuple[Observations, ObserveReport]:
    """Detect landmarks in every input (one camera each) and return ``Observations``.

    Args:
        inputs: paths accepted by ``holocap.io.open_source`` (videos, image folders, images).
        detector: defaults to ``MediaPipeHolistic()``.
        sigma_model: defaults to the detector's packaged σ model.
        start, stop, stride: the frame range of every input (as ``FrameSource.frames``).
        video: track over frames (False: every frame is detected as an independent image).
        cache: read and write the detection cache; ``cache_dir`` defaults to
            ``<cache root>/observe``.
        progress: show a progress bar with ETA on stderr.
        workers: cameras detected at once (default: one per CPU core, at most one per camera).
    Raises:
        InputError: an input cannot be opened (before anything is computed).
    Frames that are not decoded (a truncated video, a shorter camera) or where nothing is detected
    are returned with ``visible = False``; the report says which and why.
    """
    if detector is None:
        from holocap.observe.mediapipe_holistic import MediaPipeHolistic

        detector = MediaPipeHolistic()
    if sigma_model is None:
        sigma_model = packaged_sigma_model(detector.sigma_name, detector.landmark_sets)
    if stride < 1 or start < 0 or (stop is not None and stop < 0):
        raise ValueError(f"invalid frame range start={start}, stop={stop}, stride={stride}")
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise ValueError("no inputs given")
    sources = [open_source(path) for path in inputs]   # InputError before any work
    names = _unique_names([source.name for source in sources])
    expected = [len(range(start, min(source.frame_count, stop if stop is not None else source.frame_count), stride))
                for source in sources]
    root = (Path(cache_dir) if cache_dir is not None else cache_root() / "observe") if cache else None
    # The key uses the effective range, so --stop 100 on a 100-frame video shares the full run's cache.
    caches = [_CameraCache(root / _cache_key(source_fingerprint(path), detector, start,
                                             min(source.frame_count, stop if stop is not None else source.frame_count),
                                             stride, video)
                           if root is not None else None) for path, source in zip(inputs, sources)]
    cached = [c.load() for c in caches]
    reports = [CameraReport(name, str(path), count) for name, path, count in zip(names, inputs, expected)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(expected), unit="frame", desc="observe", dynamic_ncols=True)
        bar.update(sum(min(len(c), e) for c, e in zip(cached, expected)))
    report = ObserveReport(reports)
    cancel = threading.Event()
    # One camera per worker: MediaPipe keeps ~1.33 cores busy on one stream, so two streams at once
    # use the idle rest (27.4 vs 19.5 view-frames/s end to end on 2 cores, docs/BENCHMARKS.md). Each camera has its
    # own tracker and cache; results do not depend on the number of workers.
    workers = max(1, min(len(sources), workers if workers is not None else (os.cpu_count() or 1)))
    began = time.perf_counter()
    try:
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="observe") as pool:
            futures = [pool.submit(_observe_camera, source, cam_cache, found, camera, detector, start, stop, stride,
                                   video, bar, cancel)
                       for source, cam_cache, found, camera in zip(sources, caches, cached, reports)]
            try:
                for future in futures:
                    future.result()
            except BaseException:
                # The other cameras stop after their current frame, writing what they have; queued ones don't start.
                cancel.set()
                for future in futures:
                    future.cancel()
                raise
    finally:
        if bar is not None:
            bar.close()
        report.detection_seconds = time.perf_counter() - began
        report.frames_detected = sum(camera.frames_detected for camera in reports)
    return _assemble(sources, names, cached, expected, start, stride, detector, sigma_model, report), report


def _observe_camera(source, cam_cache, found: dict, camera: CameraReport, detector: LandmarkDetector, start: int,
                    stop: int | None, stride: int, video: bool, bar, cancel: threading.Event) -> None:
    """Detect one camera's frames after its cached ones into ``found`` (position -> detection),
    writing the cache in chunks; stops early when ``cancel`` is set (another camera failed)."""
    camera.frames_from_cache = len(found)
    if cancel.is_set():
        return
    status = cam_cache.status()
    if status is not None and status.get("complete"):
        camera.problems.extend(status.get("problems", []))
        return
    resume = 0
    while resume in found:
        resume += 1
    if resume >= camera.frames_expected:
        cam_cache.finish({"complete": True, "problems": []})
        return
    if bar is not None:
        bar.set_description(f"observe {camera.name}")
    rows: list[tuple[int, int, float, FrameDetection]] = []
    problems: list[str] = []
    complete = False
    tracker = detector.open_track(video=video)
    camera_began = time.perf_counter()
    try:
        position = resume
        try:
            for frame in _prefetch(source.frames(start + resume * stride, stop, stride)):
                try:
                    detection = tracker(frame.image)
                except Exception as error:  # a backend failure on one frame is a "not seen" frame
                    camera.detector_failures += 1
                    if camera.detector_failures == 1:
                        problems.append(f"detector failed on frame {frame.index}: {error}")
                    detection = detector.empty()
                found[position] = (frame.index, frame.timestamp, detection)
                rows.append((position, frame.index, frame.timestamp, detection))
                camera.frames_detected += 1
                position += 1
                if len(rows) == CHUNK_FRAMES:
                    cam_cache.write(rows)
                    rows = []
                if bar is not None:
                    bar.update(1)
                if cancel.is_set():
                    return  # the finally below keeps what was detected; the cache stays incomplete
            complete = True
            if getattr(source, "ended_early", False):
                problems.append(f"the video stream ended after {start + position * stride} of "
                                f"{source.frame_count} declared frames (truncated or corrupt file); "
                                f"the later frames are marked not seen")
        except InputError as error:
            problems.append(f"stopped at frame {start + position * stride}: {error.problem}")
    finally:
        cam_cache.write(rows)
        camera.redetections = getattr(tracker, "redetections", 0)
        camera.side_flips = getattr(tracker, "side_flips", 0)
        camera.detection_seconds = time.perf_counter() - camera_began
        tracker.close()
    camera.problems.extend(problems)
    # A truncated file is complete once read to its end: re-runs should not retry it.
    cam_cache.finish({"complete": complete, "problems": problems})


def _assemble(sources, names, cached, expected, start, stride, detector, sigma_model, report) -> Observations:
    reports = report.cameras
    frames, cameras, landmarks = max(expected), len(sources), detector.num_landmarks
    regions, world_points = len(detector.landmark_sets), len(detector.world_pose_labels)
    mean = np.full((frames, cameras, landmarks, 2), np.nan, np.float32)
    confidence = np.zeros((frames, cameras, landmarks), np.float32)
    visible = np.zeros((frames, cameras, landmarks), bool)
    scale = np.full((frames, cameras, regions), np.nan, np.float32)
    world = np.full((frames, cameras, world_points, 3), np.nan, np.float32)
    spread = np.full((frames, cameras, landmarks), np.nan, np.float32)
    # Frames never decoded get the time they would have had.
    timestamps = np.array([[(start + f * stride) / (source.fps or 30.0) for source in sources]
                           for f in range(frames)], np.float64).reshape(frames, cameras)
    for c, (found, camera) in enumerate(zip(cached, reports)):
        for position, (_, timestamp, d) in found.items():
            if position >= frames:
                continue
            mean[position, c], confidence[position, c], visible[position, c] = d.mean, d.confidence, d.visible
            scale[position, c], world[position, c], spread[position, c] = d.region_scale, d.world, d.spread
            timestamps[position, c] = timestamp
        decoded = [p for p in found if p < frames]
        camera.frames_decoded = len(decoded)
        seen = np.isfinite(scale[:, c])
        camera.frames_with_body, camera.frames_with_face = int(seen[:, 0].sum()), int(seen[:, 1].sum()) if regions > 1 else 0
        if regions >= 4:
            camera.frames_with_left_hand, camera.frames_with_right_hand = int(seen[:, 2].sum()), int(seen[:, 3].sum())
    report.raw = {"confidence": confidence, "region_scale": scale, "spread": spread}
    sigma = sigma_model(confidence, scale, spread)
    visible &= np.isfinite(sigma) & np.isfinite(mean).all(-1)
    return Observations(camera_names=names, landmark_sets=detector.landmark_sets, mean=mean, sigma=sigma,
                        visible=visible, timestamps=timestamps,
                        detector=f"{detector.identifier}; sigma: {sigma_model.source}",
                        world_pose=world if world_points else None, world_pose_labels=detector.world_pose_labels)
