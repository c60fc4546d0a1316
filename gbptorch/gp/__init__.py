"""Gaussian-process building blocks.

* ``kernels``: the angular Matérn and squared-exponential kernels (GPyTorch kernels);
* ``heteroscedastic``: the most likely heteroscedastic GP (Kersting et al. 2007);
* ``optimize``: the one L-BFGS driver and the exact-GP fit; ``replicates``: GPs on replicated
  inputs (the GBP's casts);
* ``batched``: the dense GBP algebra (the reference); ``state_space``: Matérn chains and the exact
  O(B) GBP likelihood (Numba kernels in ``state_space_kernels``).
"""

from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP
from gbptorch.gp.kernels import AngularKernel, AngularMaternKernel, AngularRBFKernel, angular_sq_dist

__all__ = [
    "AngularKernel",
    "AngularMaternKernel",
    "AngularRBFKernel",
    "MostLikelyHeteroscedasticGP",
    "angular_sq_dist",
]
