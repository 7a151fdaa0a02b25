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
- **Confidence**: body landmarks carry MediaPipe's visibility. Face and hand landmarks carry
  none, so they get the mean visibility of the body landmarks of that region (face: nose, eyes,
  ears, mouth; hand: wrist, pinky, index, thumb of that side).
"""

from __future__ import annotations

import numpy as np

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
    """

    name = "mediapipe_holistic"
    version = "1"
    landmark_sets = SETS
    world_pose_labels = list(BODY_LABELS)

    def __init__(self, max_side: int | None = None, redetect_below: float = 0.5, smooth: bool = True,
                 min_detection_confidence: float = 0.5, min_tracking_confidence: float = 0.5) -> None:
        self.max_side = max_side
        self.redetect_below = redetect_below
        self.smooth = smooth
        self.min_detection_confidence = min_detection_confidence
        self.min_tracking_confidence = min_tracking_confidence

    @property
    def identifier(self) -> str:
        return (f"{self.name}/{self.version}/max_side={self.max_side}/redetect={self.redetect_below}/"
                f"smooth={self.smooth}/det={self.min_detection_confidence}/track={self.min_tracking_confidence}")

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


def swap_sides(detection: FrameDetection) -> FrameDetection:
    """The same detection with the subject's left and right exchanged (body pairs, world pose, hands)."""
    order = np.concatenate([BODY_MIRROR, np.arange(FACE.start, FACE.stop), np.arange(RIGHT_HAND.start, RIGHT_HAND.stop),
                            np.arange(LEFT_HAND.start, LEFT_HAND.stop)])
    return FrameDetection(detection.mean[order], detection.confidence[order], detection.visible[order],
                          detection.region_scale[[0, 1, 3, 2]], detection.world[BODY_MIRROR])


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
