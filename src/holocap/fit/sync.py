"""Time offsets between unsynchronised cameras, from the 2D motion they all see.

Phones started by hand begin recording a fraction of a second apart. Every camera sees the
same body accelerate and stop at the same instants, so each view's motion-energy signal
(the speed of its visible body landmarks, normalised by the body's size in that view) is a
time-shifted copy of the others'. The shift that maximises the normalised cross-correlation
with the reference camera, refined to a sub-frame by a parabola through the peak, is that
camera's offset.
"""

from __future__ import annotations

from dataclasses import replace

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


def apply_time_offsets(observations: Observations, offsets: np.ndarray, fps: float) -> Observations:
    """The observations resampled onto the common clock (that of the frames' index).

    Camera c's frame g shows the instant ``g / fps + offsets[c]``, so its detection for frame f is
    read at its own (fractional) frame ``g = f - offsets[c] * fps``: linear interpolation between
    its two nearest frames, seen only where both see the landmark, with the larger of their two σ.
    Frames outside a camera's recording become not seen. The world pose is resampled the same way.

    Args:
        offsets: (C,) seconds, as from ``estimate_time_offsets``.
    """
    frames = observations.shape[0]
    mean, sigma = observations.mean.copy(), observations.sigma.copy()
    visible, timestamps = observations.visible.copy(), observations.timestamps.copy()
    world = None if observations.world_pose is None else observations.world_pose.copy()
    target = np.arange(frames, dtype=np.float64)
    for camera, offset in enumerate(np.asarray(offsets, dtype=np.float64)):
        if offset == 0.0:
            continue
        source = target - offset * fps
        low = np.floor(source + 1e-6).astype(np.int64)
        weight = np.clip(source - low, 0.0, 1.0)
        exact = weight < 1e-6  # an integer shift needs one frame only
        high = np.where(exact, low, low + 1)
        inside = (low >= 0) & (high < frames)
        lo, hi = np.clip(low, 0, frames - 1), np.clip(high, 0, frames - 1)
        w = weight[:, None]
        columns = (slice(None), camera)
        mean[columns] = (1 - w[..., None]) * observations.mean[lo, camera] + w[..., None] * observations.mean[hi, camera]
        sigma[columns] = np.maximum(observations.sigma[lo, camera], observations.sigma[hi, camera])
        visible[columns] = observations.visible[lo, camera] & observations.visible[hi, camera] & inside[:, None]
        timestamps[columns] = ((1 - weight) * observations.timestamps[lo, camera]
                               + weight * observations.timestamps[hi, camera] + offset)
        if world is not None:
            world[columns] = ((1 - w[..., None]) * observations.world_pose[lo, camera]
                              + w[..., None] * observations.world_pose[hi, camera])
            world[~inside, camera] = np.nan
    return replace(observations, mean=mean, sigma=sigma, visible=visible, timestamps=timestamps, world_pose=world)
