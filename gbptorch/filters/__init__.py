"""Bayes filters over robot poses: the particle filter (MCL) and its resampling schemes."""

from gbptorch.filters import resampling
from gbptorch.filters.particle import ParticleFilter, UpdateInfo, kld_bound
from gbptorch.filters.resampling import effective_sample_size, normalize_log_weights, resample

__all__ = ["ParticleFilter", "UpdateInfo", "kld_bound", "resampling", "resample", "effective_sample_size",
           "normalize_log_weights"]

try:  # the histogram filter lands separately
    from gbptorch.filters.histogram import HistogramFilter  # noqa: F401

    __all__ += ["HistogramFilter"]
except ImportError:  # pragma: no cover
    pass
