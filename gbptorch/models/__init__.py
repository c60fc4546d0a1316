"""Measurement models: ``log_likelihood(observation, poses (P, 3)) -> (P,)`` (see base.py)."""

from gbptorch.models.base import MeasurementModel, sample_region_poses, scan_beams
from gbptorch.models.beam import BeamModel, fit_beam_model, sample_beam_ranges
from gbptorch.models.gbp import GBPModel, calibrate, fit_gbp, fit_outlier_probability
from gbptorch.models.landmark import LandmarkModel, LandmarkObservation
from gbptorch.models.likelihood_field import LikelihoodFieldModel
from gbptorch.models.uniform import UniformModel

__all__ = [
    "MeasurementModel",
    "sample_region_poses",
    "scan_beams",
    "UniformModel",
    "BeamModel",
    "fit_beam_model",
    "sample_beam_ranges",
    "LikelihoodFieldModel",
    "LandmarkModel",
    "LandmarkObservation",
    "GBPModel",
    "fit_gbp",
    "fit_outlier_probability",
    "calibrate",
]
