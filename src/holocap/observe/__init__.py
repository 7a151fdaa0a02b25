"""Observations of people in images: detectors, uncertainty, tracking, caching.

- ``Observations``: the (F, C, L) Gaussian landmark data object (observations.py).
- ``LandmarkDetector`` / ``Tracker`` / ``FrameDetection``: the detector interface (detector.py).
- ``MediaPipeHolistic``: the shipped backend (mediapipe_holistic.py; imports mediapipe lazily).
- ``SigmaModel``: σ from confidence and region scale, fitting and calibration (sigma.py).
- ``observe``: detector over videos with tracking, a resumable cache and a report (pipeline.py).
- ``holocap.observe.embedding``: multi-view triangulation and mesh embedding (not imported here).
See docs/OBSERVE.md.
"""

from holocap.observe.detector import FrameDetection, LandmarkDetector, Tracker
from holocap.observe.mediapipe_holistic import MediaPipeHolistic
from holocap.observe.observations import Observations, ObservationsError
from holocap.observe.pipeline import CameraReport, ObserveReport, observe
from holocap.observe.sigma import (SigmaModel, SigmaModelError, calibration_report, fit_sigma_model, fit_spread_gain,
                                   packaged_sigma_model)

__all__ = ["CameraReport", "FrameDetection", "LandmarkDetector", "MediaPipeHolistic", "ObserveReport", "Observations",
           "ObservationsError", "SigmaModel", "SigmaModelError", "Tracker", "calibration_report", "fit_sigma_model",
           "fit_spread_gain", "observe", "packaged_sigma_model"]
