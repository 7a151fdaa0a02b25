"""Temporal consistency of detections: readings that break from their own track, and view-frames
too uncertain to trust.

A detector run frame by frame sometimes snaps to a wrong answer for a frame or two (the legs
exchanged, a hand on the wrong spot, the skeleton jumping to a shape in the background) and
reports it with its usual confidence, so its σ does not grow. Such a reading stands out from the
same landmark's positions in the frames around it. A running median over ``window`` frames (a
Hampel filter) judges every detection by its distance r to that median: it is an outlier where

    r > k s,   s = max(σ, ŝ),

on the scale s: the larger of the landmark's own σ (the textbook filter has none;
without it a landmark held still would be judged on its sub-pixel wobble) and the window's robust
spread ŝ = median distance of its readings to their median / √(2 ln 2) (the Gaussian median
distance in 2D), which carries the motion — a limb moving v pixels a frame spreads its window by
about v, and a window at the sequence's end is centred off its last frame by as much.

``TemporalConsistency.apply`` leaves outliers out (marks them unseen) rather than down-weighting
them. A softer weight, (k s / r)² beyond the threshold applied as σ/√w, was measured and not kept
(docs/BENCHMARKS.md, "Temporal consistency"): it reaches no term that does not weigh by σ — a single
view's detector 3D pose kept pulling a swung arm where it was read — and a coherent error of
hundreds of landmarks pulls the fit even at a hundredth of their weight (in a scratch run of
tests/test_capture.py's 80-pixel jump, 2 cm at a weight of 0.007).

A view-frame is *uncertain* where most of the body's visible landmarks are outliers: the reading
as a whole broke from its track, and ``apply`` leaves all of it out, its face and hands too. The
other views, where there are any, and the temporal term carry the fit across it, and the
capture's initialisation fills its pose from the trusted frames around it instead of reading the
detector's 3D pose there. A reading that is merely doubtful (blurred, half hidden) is the σ
model's business: the detector's own confidence already raises σ there.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from holocap.observe.observations import Observations

# Frames of the running median: the reading and two on each side. A glitch of up to two frames
# is outvoted; a smooth trajectory is its own median (exactly where it is monotone per coordinate).
WINDOW = 5
# Outlier threshold k, in units of the scale s.
THRESHOLD = 4.0
# A view-frame is uncertain where more than this share of its visible body landmarks are outliers.
MAX_OUTLIER_SHARE = 0.5
# Frames handled at once (memory bounded for long videos).
CHUNK_FRAMES = 2048


@dataclass
class TemporalConsistency:
    """Which detections break from their landmark's track.

    outliers: (F, C, L) bool, readings farther than the threshold from their running median.
    uncertain: (F, C) bool, view-frames too uncertain to trust: most of their body's readings are
        outliers (see the module's docstring).
    visible: (F, C, L) bool, the detections' visibility.
    """

    outliers: np.ndarray
    uncertain: np.ndarray
    visible: np.ndarray

    def apply(self, observations: Observations) -> Observations:
        """The observations with the outliers and the uncertain view-frames unseen."""
        return replace(observations, visible=observations.visible & ~self.outliers & ~self.uncertain[..., None])

    def reliable_share(self, body: slice) -> np.ndarray:
        """(F,) share of the visible body detections over all views that are not outliers, 0 in
        view-frames that are uncertain (1 where nothing is seen)."""
        trusted = ~self.outliers[:, :, body] & ~self.uncertain[:, :, None]
        seen = self.visible[:, :, body]
        counts = seen.sum(axis=(1, 2))
        return np.where(counts > 0, (trusted & seen).sum(axis=(1, 2)) / np.maximum(counts, 1), 1.0)


def temporal_consistency(observations: Observations, body_set: str | None = None, window: int = WINDOW,
                         threshold: float = THRESHOLD) -> TemporalConsistency:
    """Outliers against each landmark's running median, and the uncertain view-frames.

    Args:
        observations: (F, C, L) detections.
        body_set: the landmark set whose share decides whether a view-frame is uncertain
            (default: the first set).
        window: odd number of frames of the running median.
        threshold: outlier distance from the median, in units of the scale max(σ, the window's spread).
    """
    if window < 3 or window % 2 == 0:
        raise ValueError(f"the running median's window must be odd and at least 3 frames, got {window}")
    frames, count, landmarks = observations.shape
    distance = np.zeros((frames, count, landmarks), dtype=np.float32)
    spread = np.zeros((frames, count, landmarks), dtype=np.float32)
    judged = np.zeros((frames, count, landmarks), dtype=bool)
    half = window // 2
    for start in range(0, frames, CHUNK_FRAMES):
        stop = min(start + CHUNK_FRAMES, frames)
        low, high = max(start - half, 0), min(stop + half, frames)
        parts = _distance_to_running_median(observations.mean[low:high], observations.visible[low:high], window)
        for target, part in zip((distance, spread, judged), parts):
            target[start:stop] = part[start - low:stop - low]
    visible = observations.visible
    scale = np.maximum(np.where(visible, observations.sigma, 1.0), spread)
    outliers = judged & visible & (distance > threshold * scale)

    body = observations.set_slice(body_set or observations.landmark_sets[0][0])
    seen_count = visible[:, :, body].sum(-1)
    uncertain = outliers[:, :, body].sum(-1) > MAX_OUTLIER_SHARE * seen_count
    return TemporalConsistency(outliers, uncertain, visible)


def _distance_to_running_median(mean: np.ndarray, visible: np.ndarray,
                                window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel distance (F, C, L) of each reading from the per-coordinate median of the visible readings
    of the same landmark within ``window`` frames centred on it, the window's robust spread (F, C, L)
    in pixels (their median distance to that median / √(2 ln 2)), and where both are judged from at
    least 3 readings (F, C, L) bool.

    Written here rather than with ``scipy.ndimage.median_filter``: that filter has no notion of
    missing readings, and a landmark's track has gaps wherever it is not seen."""
    half = window // 2
    values = np.where(visible[..., None], mean, np.nan)
    padded = np.pad(values, ((half, half), (0, 0), (0, 0), (0, 0)), constant_values=np.nan)
    windows = sliding_window_view(padded, window, axis=0)  # (F, C, L, 2, window)
    readings = sliding_window_view(np.pad(visible, ((half, half), (0, 0), (0, 0))), window, axis=0).sum(-1)
    median = _median_of_readings(windows, readings[..., None])
    spread = _median_of_readings(np.linalg.norm(windows - median[..., None], axis=-2), readings) / np.sqrt(2 * np.log(2))
    distance = np.linalg.norm(np.nan_to_num(mean - median), axis=-1)
    judged = visible & (readings >= 3)
    return distance, np.nan_to_num(spread), judged


def _median_of_readings(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median over the last axis of ``values`` whose missing entries are NaN, ``counts`` (...) of them
    present. Why not ``np.nanmedian``: over the Pose2Sim demo's windows it took 0.99 s against 0.13 s
    (a scratch timing, docs/BENCHMARKS.md); sorting puts the NaNs last, so the median is read off the
    sorted front."""
    ordered = np.sort(values, axis=-1)
    counts = np.maximum(counts, 1)[..., None]
    low = np.take_along_axis(ordered, (counts - 1) // 2, axis=-1)[..., 0]
    high = np.take_along_axis(ordered, counts // 2, axis=-1)[..., 0]
    return 0.5 * (low + high)
