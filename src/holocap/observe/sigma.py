"""The σ model: a standard deviation in pixels for every landmark and frame.

    σ_l = s_r(l) · exp(a_l + b_g(l) · (1 − c_l)),    σ ≥ ``min_sigma``

with s_r the pixel size of the landmark's region (``FrameDetection.region_scale``), c_l the
detector's own confidence, a_l a per-landmark log scale and b_g a slope per landmark set. So σ
grows with the region's size in the image (errors scale with it) and with the detector's doubt.
A detector that reads each frame twice (``MediaPipeHolistic(mirror_average=True)``) also reports
the two readings' distance d_l (``FrameDetection.spread``); then

    σ_l² = σ_l(above)² + (k_g · d_l)²

with a gain k_g per set (0 for detectors without a second reading, or where d_l is unknown). A
gross failure of one reading (a hand on the wrong spot) sets the two far apart, so σ grows where
the detector's confidence does not (``fit_spread_gain``).

Fitted by maximum likelihood of the isotropic 2D Gaussian on detections with known ground truth
(``fit_sigma_model``): the per-landmark a_l are shrunk toward their set's mean so that rarely seen
landmarks stay sensible. Calibration is reported as the RMS of the per-coordinate normalised
error e_x/σ, e_y/σ (1 for a calibrated model; ``calibration_report``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from holocap.npzfile import read_npz, write_npz_atomic

FILE_FORMAT = "holocap.sigma_model"
FILE_VERSION = 2


class SigmaModelError(ValueError):
    """A σ model file that is malformed or does not match the detector."""


@dataclass
class SigmaModel:
    """Per-landmark σ as a function of region scale and confidence (module docstring).

    Attributes:
        landmark_sets: (name, count) pairs, as the detector's.
        log_scale: (L,) a_l.
        slope: (S,) b_g per set.
        min_sigma: floor in pixels.
        spread_gain: (S,) k_g per set (zeros: the spread is not used).
        source: how it was calibrated (free text, for reports).
    """

    landmark_sets: list[tuple[str, int]]
    log_scale: np.ndarray
    slope: np.ndarray
    min_sigma: float = 0.5
    source: str = "uncalibrated"
    spread_gain: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.landmark_sets = [(str(n), int(c)) for n, c in self.landmark_sets]
        self.log_scale = np.asarray(self.log_scale, dtype=np.float64)
        self.slope = np.asarray(self.slope, dtype=np.float64)
        self.spread_gain = np.zeros(len(self.landmark_sets)) if self.spread_gain is None else \
            np.asarray(self.spread_gain, dtype=np.float64)
        if self.spread_gain.shape != (len(self.landmark_sets),):
            raise SigmaModelError(f"field 'spread_gain' must have shape (S,), got {self.spread_gain.shape}")
        if self.log_scale.shape != (sum(c for _, c in self.landmark_sets),):
            raise SigmaModelError(f"field 'log_scale' must have shape (L,), got {self.log_scale.shape}")
        if self.slope.shape != (len(self.landmark_sets),):
            raise SigmaModelError(f"field 'slope' must have shape (S,), got {self.slope.shape}")

    @property
    def set_index(self) -> np.ndarray:
        """(L,) the set of each landmark."""
        return np.repeat(np.arange(len(self.landmark_sets)), [c for _, c in self.landmark_sets])

    @classmethod
    def uniform(cls, landmark_sets, relative: float = 0.02, slope: float = 1.0) -> "SigmaModel":
        """σ = ``relative`` × region size, growing with doubt: a guess, before calibration."""
        total = sum(int(c) for _, c in landmark_sets)
        return cls(landmark_sets, np.full(total, np.log(relative)), np.full(len(landmark_sets), slope),
                   source=f"uncalibrated guess: {relative} x region size")

    def __call__(self, confidence: np.ndarray, region_scale: np.ndarray, spread: np.ndarray | None = None) -> np.ndarray:
        """σ in pixels.

        Args:
            confidence: (..., L) in [0, 1].
            region_scale: (..., S) region sizes in pixels (NaN where the region was not seen).
            spread: (..., L) pixels between two readings of each landmark (NaN or None: unknown).
        Returns:
            (..., L) float32; NaN where the region was not seen.
        """
        index = self.set_index
        scale = np.asarray(region_scale, dtype=np.float64)[..., index]
        doubt = 1.0 - np.clip(np.asarray(confidence, dtype=np.float64), 0.0, 1.0)
        sigma = np.maximum(scale * np.exp(self.log_scale + self.slope[index] * doubt), self.min_sigma)
        if spread is not None and self.spread_gain.any():
            disagreement = np.nan_to_num(np.asarray(spread, dtype=np.float64), nan=0.0) * self.spread_gain[index]
            sigma = np.hypot(sigma, disagreement)
        return sigma.astype(np.float32)

    def save(self, path: str | os.PathLike) -> None:
        write_npz_atomic(Path(path), {
            "format": np.array(FILE_FORMAT), "version": np.array(FILE_VERSION),
            "landmark_set_names": np.array([n for n, _ in self.landmark_sets]),
            "landmark_set_counts": np.array([c for _, c in self.landmark_sets], dtype=np.int64),
            "log_scale": self.log_scale, "slope": self.slope, "min_sigma": np.array(self.min_sigma),
            "spread_gain": self.spread_gain, "source": np.array(self.source)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SigmaModel":
        arrays = read_npz(Path(path), FILE_FORMAT, FILE_VERSION, SigmaModelError)
        for key in ("landmark_set_names", "landmark_set_counts", "log_scale", "slope", "min_sigma", "spread_gain",
                    "source"):
            if key not in arrays:
                raise SigmaModelError(f"{path}: missing field '{key}'")
        try:
            return cls(list(zip(arrays["landmark_set_names"], arrays["landmark_set_counts"])), arrays["log_scale"],
                       arrays["slope"], float(arrays["min_sigma"]), str(arrays["source"]), arrays["spread_gain"])
        except SigmaModelError as error:
            raise SigmaModelError(f"{path}: {error}") from error


def packaged_sigma_model(sigma_name: str, landmark_sets) -> SigmaModel:
    """The shipped σ model of a detector (``holocap/data/observe/sigma_<sigma_name>.npz``, with the
    detector's ``sigma_name``), or the uncalibrated guess when none is shipped or it does not match
    the detector's sets."""
    resource = resources.files("holocap") / "data" / "observe" / f"sigma_{sigma_name}.npz"
    if resource.is_file():
        with resources.as_file(resource) as path:
            model = SigmaModel.load(path)
        if model.landmark_sets == [(str(n), int(c)) for n, c in landmark_sets]:
            return model
    return SigmaModel.uniform(landmark_sets)


def fit_sigma_model(landmark_sets, confidence: np.ndarray, region_scale: np.ndarray, error: np.ndarray,
                    mask: np.ndarray, shrink: float = 10.0, min_sigma: float = 0.5,
                    source: str = "fitted") -> SigmaModel:
    """Maximum-likelihood σ model from detections with ground truth.

    Args:
        confidence: (N, L) detector confidences.
        region_scale: (N, S) region sizes in pixels.
        error: (N, L, 2) detection − ground truth, pixels.
        mask: (N, L) bool, samples to use (visible and with ground truth).
        shrink: strength of the pull of each a_l toward its set's mean, in equivalent samples.
    """
    sets = [(str(n), int(c)) for n, c in landmark_sets]
    model = SigmaModel.uniform(sets)
    index = model.set_index
    count, num_sets = len(index), len(sets)
    mask = np.asarray(mask, bool) & np.isfinite(error).all(-1) & np.isfinite(region_scale[:, index])
    scale = np.where(mask, np.asarray(region_scale, np.float64)[:, index], 1.0)
    doubt = np.where(mask, 1.0 - np.clip(confidence, 0.0, 1.0), 0.0)
    squared = np.where(mask, (np.nan_to_num(error) ** 2).sum(-1), 0.0)
    weight = mask.astype(np.float64)
    log_s = np.log(scale)

    def objective(theta):
        offset, slope, base = theta[:count], theta[count:count + num_sets], theta[count + num_sets:]
        log_sigma = log_s + base[index] + offset + slope[index] * doubt
        inverse = np.exp(-2.0 * log_sigma)
        nll = weight * (2.0 * log_sigma + 0.5 * squared * inverse)
        grad_z = weight * (2.0 - squared * inverse)          # d nll / d log σ
        g_offset = grad_z.sum(0) + 2.0 * shrink * offset
        g_slope = np.bincount(index, (grad_z * doubt).sum(0), num_sets)
        g_base = np.bincount(index, grad_z.sum(0), num_sets)
        return nll.sum() + shrink * (offset ** 2).sum(), np.concatenate([g_offset, g_slope, g_base])

    theta0 = np.concatenate([np.zeros(count), np.ones(num_sets), np.full(num_sets, np.log(0.02))])
    result = minimize(objective, theta0, jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    theta = result.x
    log_scale = theta[count + num_sets:][index] + theta[:count]
    return SigmaModel(sets, log_scale, theta[count:count + num_sets], min_sigma, source)


def fit_spread_gain(model: SigmaModel, confidence: np.ndarray, region_scale: np.ndarray, spread: np.ndarray,
                    error: np.ndarray, mask: np.ndarray, source: str | None = None) -> SigmaModel:
    """``model`` with a per-set spread gain k_g and a per-set rescaling of its σ, both of maximum
    likelihood on ``mask`` (module docstring); the rescaling lets σ of readings that agree shrink
    where the spread now carries the doubt.

    Arguments as ``fit_sigma_model``'s, plus spread: (N, L) pixels (NaN: one reading only, counted
    with k_g d = 0).
    """
    base = model(confidence, region_scale).astype(np.float64)
    disagreement = np.nan_to_num(np.asarray(spread, np.float64), nan=0.0)
    use = np.asarray(mask, bool) & np.isfinite(error).all(-1) & np.isfinite(base)
    squared = (np.nan_to_num(error) ** 2).sum(-1)
    rescale, gain = np.zeros(len(model.landmark_sets)), np.zeros(len(model.landmark_sets))
    for s, part in enumerate(model.set_index == k for k in range(len(model.landmark_sets))):
        take = use[:, part]
        if not take.any():
            continue
        b, d, e2 = base[:, part][take], disagreement[:, part][take], squared[:, part][take]

        def nll(theta):  # isotropic 2D Gaussian, per sample and up to a constant: log σ² + e²/(2σ²)
            variance = (np.exp(theta[0]) * b) ** 2 + (np.exp(theta[1]) * d) ** 2
            return np.mean(np.log(variance) + e2 / (2.0 * variance))

        theta = minimize(nll, np.array([0.0, -1.0]), method="Nelder-Mead",
                         options={"xatol": 1e-4, "fatol": 1e-10, "maxiter": 2000}).x
        rescale[s], gain[s] = theta[0], np.exp(theta[1])
    return SigmaModel(model.landmark_sets, model.log_scale + rescale[model.set_index], model.slope, model.min_sigma,
                      source if source is not None else model.source, gain)


def calibration_report(model: SigmaModel, confidence: np.ndarray, region_scale: np.ndarray, error: np.ndarray,
                       mask: np.ndarray, spread: np.ndarray | None = None) -> dict[str, dict[str, float]]:
    """Per set: RMS of the per-coordinate normalised error e/σ (1 when calibrated), the median
    pixel error and the sample count."""
    sigma = model(confidence, region_scale, spread)
    report = {}
    start = 0
    for name, count in model.landmark_sets:
        part = slice(start, start + count)
        start += count
        use = np.asarray(mask, bool)[:, part] & np.isfinite(error[:, part]).all(-1) & np.isfinite(sigma[:, part])
        if not use.any():
            report[name] = {"samples": 0, "rms_normalised": float("nan"), "median_error_px": float("nan")}
            continue
        normalised = error[:, part][use] / sigma[:, part][use][:, None]
        report[name] = {"samples": int(use.sum()), "rms_normalised": float(np.sqrt((normalised ** 2).mean())),
                        "median_error_px": float(np.median(np.linalg.norm(error[:, part][use], axis=-1)))}
    return report
