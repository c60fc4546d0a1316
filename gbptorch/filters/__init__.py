"""Bayes filters over robot poses, all members of the :class:`Filter` protocol: the particle
filter (MCL) with its resampling schemes, the 3-D (x, y, heading) histogram filter, and the
extended / unscented Kalman filters for landmark localization."""

from gbptorch.filters import resampling
from gbptorch.filters.gaussian import ExtendedKalmanFilter, UnscentedKalmanFilter
from gbptorch.filters.histogram import HistogramFilter
from gbptorch.filters.particle import ParticleFilter, kld_bound
from gbptorch.filters.protocol import Filter, UpdateInfo, check_mean_cov
from gbptorch.filters.resampling import effective_sample_size, normalize_log_weights, resample

__all__ = ["Filter", "UpdateInfo", "ParticleFilter", "HistogramFilter", "ExtendedKalmanFilter",
           "UnscentedKalmanFilter", "check_mean_cov", "kld_bound", "resampling", "resample",
           "effective_sample_size", "normalize_log_weights"]
