"""Observations of people in images: detectors, uncertainty, tracking, caching."""

from holocap.observe.observations import Observations, ObservationsError

__all__ = ["Observations", "ObservationsError"]
