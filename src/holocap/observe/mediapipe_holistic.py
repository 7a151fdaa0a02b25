"""MediaPipe Holistic backend: 33 body (+ 3D world pose), 478 face (iris included), 2 × 21 hand.

Uses the legacy ``mediapipe.solutions.holistic`` graph whose models ship inside the
``mediapipe==0.10.21`` wheel. Only ``model_complexity=1`` is bundled (0 and 2 would be
downloaded at run time), so it is the only one accepted.

- **Coordinates**: MediaPipe's normalised coordinates put pixel centres at (i + 0.5) / W;
  holocap's origin is the centre of the top-left pixel, so ``x_px = x_norm · W − 0.5``.
  Normalised coordinates do not depend on the resolution the graph was fed, so a frame may be
  downscaled before detection (``max_side``) and the landmarks are still in pixels of the
  original frame.
- **Tracking**: in video mode the graph follows the subject from the previous frame's landmarks
  and re-runs its person detector when tracking confidence drops. On top of that, when the body's
  median visibility falls below ``redetect_below`` (or no body is found) the frame is also run
  through a second graph in image mode (a fresh detection) and the better of the two is kept.
- **Handedness**: Holistic crops hands from the body's wrists; each detected hand is assigned
  to the subject's left or right by the distance of its wrist to the body's left and right wrist
  landmarks (the assignment with the smaller total distance when both are seen).
- **Left/right flips**: MediaPipe's body model sometimes exchanges the subject's left and right
  limbs from one frame to the next (seen on the demo's cam02 when the subject turns). In video
  mode, a frame whose limbs match the previous frame far better with left and right exchanged
  (``FLIP_RATIO``) gets its body pairs, world pose and hands swapped back. This keeps a track
  consistent with its first frame; a view labelled mirror-wrong from its first frame needs the
  multi-view fit to notice.
- **Mirror averaging** (``mirror_average=True``, test-time augmentation): every frame is also
  read mirrored (its own tracker, so tracking stays consistent), the mirrored reading is mapped
  back to the frame's pixels and the subject's sides (``read_back_mirrored``: body pairs and hands
  exchanged, face landmarks through ``face_mirror()``) and the two are averaged. Their distance,
  ``FrameDetection.spread``, says how much the detector can be trusted on that landmark: σ grows
  with it (``holocap.observe.sigma``), most where one reading failed grossly. Twice the detection
  time; figures in docs/OBSERVE.md.
- **Confidence**: body landmarks carry MediaPipe's visibility. Face and hand landmarks carry
  none, so they get the mean visibility of the body landmarks of that region (face: nose, eyes,
  ears, mouth; hand: wrist, pinky, index, thumb of that side).
"""

from __future__ import annotations

import functools
import os
from importlib import resources
from pathlib import Path

import numpy as np

from holocap.npzfile import read_npz, write_npz_atomic
from holocap.observe.detector import FrameDetection, LandmarkDetector, Tracker

BODY_LABELS = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index")
HAND_LABELS = (
    "wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip", "index_mcp", "index_pip", "index_dip",
    "index_tip", "middle_mcp", "middle_pip", "middle_dip", "middle_tip", "ring_mcp", "ring_pip", "ring_dip",
    "ring_tip", "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip")
NUM_FACE = 478  # 468 face mesh + 2 × 5 iris (refine_face_landmarks)
SETS = [("mediapipe_body", 33), ("mediapipe_face", NUM_FACE), ("mediapipe_left_hand", 21),
        ("mediapipe_right_hand", 21)]
BODY, FACE, LEFT_HAND, RIGHT_HAND = (slice(0, 33), slice(33, 33 + NUM_FACE), slice(511, 532), slice(532, 553))
FACE_BODY_POINTS = list(range(11))          # nose, eyes, ears, mouth
LEFT_HAND_BODY_POINTS = [15, 17, 19, 21]    # wrist, pinky, index, thumb
RIGHT_HAND_BODY_POINTS = [16, 18, 20, 22]
LEFT_WRIST, RIGHT_WRIST = 15, 16
# Left/right pairs of the body (MediaPipe indices); the permutation swaps them.
BODY_PAIRS = ((1, 4), (2, 5), (3, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16), (17, 18), (19, 20), (21, 22),
              (23, 24), (25, 26), (27, 28), (29, 30), (31, 32))
LIMB_PAIRS = [pair for pair in BODY_PAIRS if pair[0] >= 11]
BODY_MIRROR = np.arange(33)
for _a, _b in BODY_PAIRS:
    BODY_MIRROR[_a], BODY_MIRROR[_b] = _b, _a
# A frame whose limbs match the previous frame's with left and right exchanged this much better
# (crossed cost < FLIP_RATIO × straight cost) is a left/right flip of the detector, undone.
FLIP_RATIO = 0.5
# Body landmarks whose visibility is below this are reported as not seen.
MIN_VISIBILITY = 0.1
FACE_MIRROR_FORMAT = "holocap.landmark_mirror"
FACE_MIRROR_VERSION = 1


def set_labels(set_name: str) -> tuple[str, ...]:
    """Landmark names of one of this backend's sets."""
    if set_name == "mediapipe_body":
        return BODY_LABELS
    if set_name == "mediapipe_face":
        return tuple(f"face_{i:03d}" for i in range(NUM_FACE))  # MediaPipe's indices; 468-477 the irises
    if set_name in ("mediapipe_left_hand", "mediapipe_right_hand"):
        return HAND_LABELS
    raise KeyError(set_name)


def _array(landmarks, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    points = np.array([(p.x, p.y, p.visibility) for p in landmarks.landmark], dtype=np.float64)
    pixels = np.stack([points[:, 0] * width - 0.5, points[:, 1] * height - 0.5], axis=1)
    return pixels.astype(np.float32), points[:, 2].astype(np.float32)


def _extent(points: np.ndarray) -> float:
    """Bounding-box diagonal in pixels."""
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


class MediaPipeHolistic(LandmarkDetector):
    """MediaPipe Holistic as a ``LandmarkDetector``.

    Args:
        max_side: downscale frames whose long side exceeds this before detection (None: feed
            the full-resolution frame; face and hand crops are then cut from full resolution).
        redetect_below: body median visibility under which a frame is also detected afresh.
        smooth: MediaPipe's temporal landmark smoothing in video mode.
        mirror_average: also read every frame mirrored and average the two readings, recording
            their distance as ``spread`` (module docstring); twice the detection time.
    """

    name = "mediapipe_holistic"
    version = "1"
    landmark_sets = SETS
    world_pose_labels = list(BODY_LABELS)

    def __init__(self, max_side: int | None = None, redetect_below: float = 0.5, smooth: bool = True,
                 min_detection_confidence: float = 0.5, min_tracking_confidence: float = 0.5,
                 mirror_average: bool = False) -> None:
        self.max_side = max_side
        self.mirror_average = mirror_average
        self.redetect_below = redetect_below
        self.smooth = smooth
        self.min_detection_confidence = min_detection_confidence
        self.min_tracking_confidence = min_tracking_confidence

    @property
    def identifier(self) -> str:
        return (f"{self.name}/{self.version}/max_side={self.max_side}/redetect={self.redetect_below}/"
                f"smooth={self.smooth}/det={self.min_detection_confidence}/track={self.min_tracking_confidence}"
                + ("/mirror_average" if self.mirror_average else ""))

    @property
    def sigma_name(self) -> str:
        # Averaged readings err otherwise than single ones, and their spread enters σ: a σ model of their own.
        return f"{self.name}_mirror_average" if self.mirror_average else self.name

    @staticmethod
    def set_labels(set_name: str) -> tuple[str, ...]:
        return set_labels(set_name)

    def _graph(self, static: bool):
        import mediapipe as mp

        return mp.solutions.holistic.Holistic(
            static_image_mode=static, model_complexity=1, smooth_landmarks=self.smooth and not static,
            refine_face_landmarks=True, min_detection_confidence=self.min_detection_confidence,
            min_tracking_confidence=self.min_tracking_confidence)

    def open_track(self, video: bool = True) -> Tracker:
        return _HolisticTracker(self, video)

    def convert(self, result, width: int, height: int) -> FrameDetection:
        """MediaPipe's result for a frame of ``width × height`` → ``FrameDetection``."""
        out = self.empty()
        if result.pose_landmarks is None:
            return out
        body, visibility = _array(result.pose_landmarks, width, height)
        inside = ((body[:, 0] >= -0.5) & (body[:, 0] <= width - 0.5) & (body[:, 1] >= -0.5)
                  & (body[:, 1] <= height - 0.5))
        out.mean[BODY], out.confidence[BODY] = body, visibility
        out.visible[BODY] = inside & (visibility >= MIN_VISIBILITY)
        out.region_scale[0] = _extent(body)
        if result.pose_world_landmarks is not None:
            out.world[:] = np.array([(p.x, p.y, p.z) for p in result.pose_world_landmarks.landmark], np.float32)
        if result.face_landmarks is not None:
            face, _ = _array(result.face_landmarks, width, height)
            if len(face) == NUM_FACE:
                out.mean[FACE], out.visible[FACE] = face, True
                out.confidence[FACE] = visibility[FACE_BODY_POINTS].mean()
                out.region_scale[1] = _extent(face)
        hands = [_array(h, width, height)[0] for h in (result.left_hand_landmarks, result.right_hand_landmarks)
                 if h is not None]
        for hand, side in zip(hands, self.resolve_handedness(body, hands)):
            region, points, index = ((LEFT_HAND, LEFT_HAND_BODY_POINTS, 2) if side == "left"
                                     else (RIGHT_HAND, RIGHT_HAND_BODY_POINTS, 3))
            out.mean[region], out.visible[region] = hand, True
            out.confidence[region] = visibility[points].mean()
            out.region_scale[index] = _extent(hand)
        return out

    @staticmethod
    def resolve_handedness(body: np.ndarray, hands: list[np.ndarray]) -> list[str]:
        """The subject's side ("left"/"right") of each hand, by wrist proximity to the body's wrists."""
        wrists = body[[LEFT_WRIST, RIGHT_WRIST]]
        if len(hands) == 1:
            distance = np.linalg.norm(wrists - hands[0][0], axis=1)
            return ["left" if distance[0] <= distance[1] else "right"]
        if len(hands) == 2:
            straight = np.linalg.norm(hands[0][0] - wrists[0]) + np.linalg.norm(hands[1][0] - wrists[1])
            crossed = np.linalg.norm(hands[0][0] - wrists[1]) + np.linalg.norm(hands[1][0] - wrists[0])
            return ["left", "right"] if straight <= crossed else ["right", "left"]
        return []


def holistic_for(camera_count: int, mirror_average: bool | None = None, **options) -> MediaPipeHolistic:
    """MediaPipe Holistic for ``holocap observe`` of ``camera_count`` cameras (``options``: the other
    arguments of ``MediaPipeHolistic``). ``mirror_average`` None: mirror-averaged for one camera,
    where it costs seconds and gains most (synthetic single-view PA-MPJPE 85.2 -> 78.6 mm), one
    reading for several, which keeps detection at 29 view-frames/s instead of 15 (the demo's 4 x 100
    frames; docs/BENCHMARKS.md, "Mirror averaging"). ``holocap capture`` mirror-averages any number
    of cameras: its cameras gain (the demo's focal error -5.5% -> -2%), and since the fit was made
    faster the demo's whole capture takes 56-61 s with it (docs/BENCHMARKS.md, "One mode for the
    cameras and the minute")."""
    return MediaPipeHolistic(mirror_average=camera_count == 1 if mirror_average is None else mirror_average, **options)


def _side_order(face: np.ndarray) -> np.ndarray:
    """(553,) the landmark order that exchanges the subject's sides: body pairs and hands swapped,
    the face's (478,) landmarks taken in the order ``face``."""
    return np.concatenate([BODY_MIRROR, FACE.start + face, np.arange(RIGHT_HAND.start, RIGHT_HAND.stop),
                           np.arange(LEFT_HAND.start, LEFT_HAND.stop)])


def _reordered(detection: FrameDetection, order: np.ndarray, mean: np.ndarray, world: np.ndarray) -> FrameDetection:
    return FrameDetection(mean[order], detection.confidence[order], detection.visible[order],
                          detection.region_scale[[0, 1, 3, 2]], world[BODY_MIRROR], detection.spread[order])


def swap_sides(detection: FrameDetection) -> FrameDetection:
    """The same detection with the subject's left and right exchanged (body pairs, world pose, hands);
    the face keeps its landmarks, which MediaPipe places by the face's own geometry."""
    return _reordered(detection, _side_order(np.arange(NUM_FACE)), detection.mean, detection.world)


@functools.cache
def face_mirror() -> np.ndarray:
    """(478,) int64: the face landmark at the mirror image of each (an involution; shipped as
    holocap/data/observe/mediapipe_face_mirror.npz, made by benchmarks/mediapipe_face_mirror.py)."""
    resource = resources.files("holocap") / "data" / "observe" / "mediapipe_face_mirror.npz"
    with resources.as_file(resource) as path:
        arrays = read_npz(Path(path), FACE_MIRROR_FORMAT, FACE_MIRROR_VERSION, ValueError)
    permutation = np.asarray(arrays["permutation"], np.int64)
    if permutation.shape != (NUM_FACE,) or not (permutation[permutation] == np.arange(NUM_FACE)).all():
        raise ValueError(f"{resource}: field 'permutation' must be a ({NUM_FACE},) involution")
    return permutation


def save_face_mirror(path: str | os.PathLike, permutation: np.ndarray, source: str) -> None:
    write_npz_atomic(Path(path), {"format": np.array(FACE_MIRROR_FORMAT), "version": np.array(FACE_MIRROR_VERSION),
                                  "permutation": np.asarray(permutation, np.int64), "source": np.array(source)})


def read_back_mirrored(detection: FrameDetection, width: int) -> FrameDetection:
    """A reading of the mirrored frame (``image[:, ::-1]``, ``width`` pixels wide) in the frame's own
    pixels and the subject's own sides: what MediaPipe calls the left of a mirrored person is the
    person's right, and face landmarks trade places with their mirror images."""
    mean = detection.mean.copy()
    mean[:, 0] = width - 1 - mean[:, 0]
    world = detection.world * np.array([-1.0, 1.0, 1.0], np.float32)  # camera-aligned axes, x to the right
    return _reordered(detection, _side_order(face_mirror()), mean, world)


def mirror_averaged(straight: FrameDetection, mirrored: FrameDetection) -> FrameDetection:
    """The mean of two readings of a frame (the frame's own and its mirror image's, read back),
    with their distance in ``spread`` where both saw a landmark; where one did, its reading alone
    (spread NaN). The mirrored reading takes the straight one's left/right labelling first: the
    two may disagree on sides as a track does between frames.

    Why the landmarks only one reading found are kept: with them the demo's rig reaches a focal
    error of -2% (one reading: -5.5%); keeping the straight reading's landmarks only left it at
    -5.6%. On the renders they raise the hands' gross failures from 9-10% to 12-15%, and the
    capture still improves (docs/BENCHMARKS.md, "Mirror averaging in capture")."""
    if np.isfinite(straight.region_scale[0]) and np.isfinite(mirrored.region_scale[0]) \
            and is_side_flip(straight.mean[BODY], mirrored.mean[BODY]):
        mirrored = swap_sides(mirrored)
    both = straight.visible & mirrored.visible
    mean = _mean_where_known(straight.mean, straight.visible, mirrored.mean, mirrored.visible)
    confidence = _mean_where_known(straight.confidence, straight.visible, mirrored.confidence, mirrored.visible)
    with np.errstate(invalid="ignore"):
        spread = np.where(both, np.linalg.norm(straight.mean - mirrored.mean, axis=-1), np.nan).astype(np.float32)
    region_scale = _mean_where_known(straight.region_scale, np.isfinite(straight.region_scale),
                                     mirrored.region_scale, np.isfinite(mirrored.region_scale))
    world = _mean_where_known(straight.world, np.isfinite(straight.world).all(-1),
                              mirrored.world, np.isfinite(mirrored.world).all(-1))
    return FrameDetection(mean, confidence, straight.visible | mirrored.visible, region_scale, world, spread)


def _mean_where_known(a: np.ndarray, a_known: np.ndarray, b: np.ndarray, b_known: np.ndarray) -> np.ndarray:
    """(N, ...) the mean of ``a`` and ``b`` where both are known ((N,) masks), the known one where
    one is, ``a`` where neither is."""
    shape = (-1,) + (1,) * (a.ndim - 1)
    both, only_b = (a_known & b_known).reshape(shape), (b_known & ~a_known).reshape(shape)
    return np.where(both, 0.5 * (a + b), np.where(only_b, b, a)).astype(a.dtype)


def is_side_flip(previous: np.ndarray, current: np.ndarray) -> bool:
    """Whether the (33, 2) body ``current`` is ``previous`` with left and right exchanged."""
    a, b = np.array(LIMB_PAIRS).T
    straight = np.linalg.norm(current[a] - previous[a], axis=1) + np.linalg.norm(current[b] - previous[b], axis=1)
    crossed = np.linalg.norm(current[a] - previous[b], axis=1) + np.linalg.norm(current[b] - previous[a], axis=1)
    return bool(np.nansum(crossed) < FLIP_RATIO * np.nansum(straight))


def _median_body_visibility(detection: FrameDetection) -> float:
    if np.isnan(detection.region_scale[0]):
        return -1.0
    return float(np.median(detection.confidence[BODY]))


class _HolisticTracker(Tracker):
    """One stream's reading of every frame, and with ``mirror_average`` a second stream's of the
    mirrored frames, averaged (``mirror_averaged``)."""

    def __init__(self, detector: MediaPipeHolistic, video: bool) -> None:
        self.streams = [_Stream(detector, video)] + ([_Stream(detector, video)] if detector.mirror_average else [])

    @property
    def redetections(self) -> int:
        return sum(stream.redetections for stream in self.streams)

    @property
    def side_flips(self) -> int:
        return sum(stream.side_flips for stream in self.streams)

    def __call__(self, image: np.ndarray) -> FrameDetection:
        detection = self.streams[0](image)
        if len(self.streams) == 2:
            mirrored = self.streams[1](np.ascontiguousarray(image[:, ::-1]))
            detection = mirror_averaged(detection, read_back_mirrored(mirrored, image.shape[1]))
        return detection

    def close(self) -> None:
        for stream in self.streams:
            stream.close()


class _Stream:
    """MediaPipe's graph over one stream of frames, with re-detection and side-flip tracking."""

    def __init__(self, detector: MediaPipeHolistic, video: bool) -> None:
        self.detector = detector
        self.video = video
        self.graph = detector._graph(static=not video)
        self.fresh = None  # image-mode graph for re-detection, made on first need
        self.redetections = 0
        self.side_flips = 0
        self.previous_body: np.ndarray | None = None

    def _run(self, graph, image: np.ndarray) -> FrameDetection:
        import cv2

        height, width = image.shape[:2]
        feed = image
        max_side = self.detector.max_side
        if max_side is not None and max(width, height) > max_side:
            factor = max_side / max(width, height)
            feed = cv2.resize(image, (round(width * factor), round(height * factor)), interpolation=cv2.INTER_AREA)
        return self.detector.convert(graph.process(np.ascontiguousarray(feed)), width, height)

    def __call__(self, image: np.ndarray) -> FrameDetection:
        detection = self._run(self.graph, image)
        if self.video and _median_body_visibility(detection) < self.detector.redetect_below:
            if self.fresh is None:
                self.fresh = self.detector._graph(static=True)
            candidate = self._run(self.fresh, image)
            self.redetections += 1
            if _median_body_visibility(candidate) > _median_body_visibility(detection):
                detection = candidate
        if self.video:
            if np.isnan(detection.region_scale[0]):
                self.previous_body = None
            else:
                if self.previous_body is not None and is_side_flip(self.previous_body, detection.mean[BODY]):
                    detection = swap_sides(detection)
                    self.side_flips += 1
                self.previous_body = detection.mean[BODY].copy()
        return detection

    def close(self) -> None:
        for graph in (self.graph, self.fresh):
            if graph is not None:
                graph.close()
        self.graph = self.fresh = None
