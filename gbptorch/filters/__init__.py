"""Bayes filters over robot poses: the particle filter (MCL) with its resampling schemes, and the
3-D (x, y, heading) histogram filter."""

from gbptorch.filters import resampling
from gbptorch.filters.histogram import HistogramFilter
from gbptorch.filters.particle import ParticleFilter, UpdateInfo, kld_bound
from gbptorch.filters.resampling import effective_sample_size, normalize_log_weights, resample

__all__ = ["ParticleFilter", "HistogramFilter", "UpdateInfo", "kld_bound", "resampling", "resample", "effective_sample_size",
           "normalize_log_weights"]

