"""Gaussian-process building blocks: angular kernels and the most likely heteroscedastic GP."""

from gbptorch.gp.kernels import AngularKernel, AngularMaternKernel, AngularRBFKernel, angular_sq_dist

__all__ = ["AngularKernel", "AngularMaternKernel", "AngularRBFKernel", "angular_sq_dist"]

try:  # heteroscedastic.py is added alongside; keep kernels importable on their own
    from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP  # noqa: F401

    __all__.append("MostLikelyHeteroscedasticGP")
except ImportError:  # pragma: no cover
    pass
