"""Time offsets between unsynchronised cameras, from the 2D motion they all see.

Phones started by hand begin recording a fraction of a second apart. Every camera sees the
same body accelerate and stop at the same instants, so each view's motion-energy signal
(the speed of its visible body landmarks, normalised by the body's size in that view) is a
time-shifted copy of the others'. The shift that maximises the normalised cross-correlation
with the reference camera, refined to a sub-frame by a parabola through the peak, is that
camera's offset.
"""

from __future__ import annotations

import numpy as np

from holocap.observe import Observations

# Below this normalised cross-correlation the motion signals do not agree enough to trust a lag.
MIN_CORRELATION = 0.5


def motion_signal(pixels: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(F,) speed of the visible landmarks between frames, in body sizes per frame.

    Args:
        pixels: (F, L, 2); visible: (F, L).
    """
    both = visible[1:] & visible[:-1]
    step = np.linalg.norm(pixels[1:] - pixels[:-1], axis=-1)
    size = np.array([np.ptp(frame[seen], axis=0).max() if seen.sum() > 1 else np.nan
                     for frame, seen in zip(pixels, visible)])
    speed = np.where(both, step, np.nan)
    with np.errstate(invalid="ignore"):
        signal = np.nanmedian(speed, axis=1) / np.nanmedian(size)
    signal = np.concatenate([[np.nan], signal])
    return np.nan_to_num(signal, nan=0.0)


def estimate_offset_frames(reference: np.ndarray, other: np.ndarray, max_lag: int) -> tuple[float, float]:
    """The shift d (frames) with other[f + d] ≈ reference[f], and its correlation in [-1, 1]."""
    best_lag, best_score, scores = 0, -np.inf, {}
    for lag in range(-max_lag, max_lag + 1):
        a = reference[max(0, -lag): len(reference) - max(0, lag)]
        b = other[max(0, lag): len(other) - max(0, -lag)]
        count = min(len(a), len(b))
        if count < 5:
            continue
        a, b = a[:count] - a[:count].mean(), b[:count] - b[:count].mean()
        denominator = np.linalg.norm(a) * np.linalg.norm(b)
        scores[lag] = float(a @ b / denominator) if denominator > 0 else 0.0
        if scores[lag] > best_score:
            best_lag, best_score = lag, scores[lag]
    refined = float(best_lag)
    if best_lag - 1 in scores and best_lag + 1 in scores:
        left, centre, right = scores[best_lag - 1], scores[best_lag], scores[best_lag + 1]
        curvature = left - 2 * centre + right
        if curvature < 0:
            refined += 0.5 * (left - right) / curvature
    return refined, best_score


def estimate_time_offsets(observations: Observations, set_name: str, fps: float, max_offset_s: float = 1.0,
                          reference: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera offsets in seconds to add to each camera's frame times, and their correlations.

    Uses the landmarks of ``set_name`` (the body). The reference camera's offset is 0.
    """
    rows = observations.set_slice(set_name)
    signals = [motion_signal(observations.mean[:, camera, rows], observations.visible[:, camera, rows])
               for camera in range(len(observations.camera_names))]
    # Never search lags that leave less than half the sequence overlapping.
    max_lag = max(1, min(int(round(max_offset_s * fps)), len(signals[reference]) // 4))
    offsets, scores = np.zeros(len(signals)), np.ones(len(signals))
    for camera, signal in enumerate(signals):
        if camera == reference:
            continue
        lag, scores[camera] = estimate_offset_frames(signals[reference], signal, max_lag)
        if scores[camera] < MIN_CORRELATION or abs(lag) >= max_lag - 0.5:
            # A weak or boundary peak says the motion does not determine the offset: assume none.
            offsets[camera] = 0.0
            continue
        # This camera sees at its frame f + lag what the reference sees at f, so its frame
        # times are brought to the common clock by subtracting the lag.
        offsets[camera] = -lag / fps
    return offsets, scores
