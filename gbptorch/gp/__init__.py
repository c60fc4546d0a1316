"""Gaussian-process building blocks: angular kernels and the most likely heteroscedastic GP."""

from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP
from gbptorch.gp.kernels import AngularKernel, AngularMaternKernel, AngularRBFKernel, angular_sq_dist

__all__ = [
    "AngularKernel",
    "AngularMaternKernel",
    "AngularRBFKernel",
    "MostLikelyHeteroscedasticGP",
    "angular_sq_dist",
]
