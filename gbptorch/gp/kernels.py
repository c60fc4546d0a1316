"""Angular kernels for Gaussian beam processes (design notes §4.5).

Inputs are beam angles in radians, ``... x n x d`` tensors: ``d = 1`` for a planar scanner,
``d = 2`` (azimuth, elevation) for a 3-D sensor. Each angle dimension is a circle, so the
distance between two angles must respect the wrap-around at +-pi.

Convention:
    per-dimension angular distance ``delta_k = a_k - b_k`` (radians, any range):

    * ``distance="chordal"`` (default): ``dist_k = 2 |sin(delta_k / 2)|`` in [0, 2]. This is the
      Euclidean distance after embedding the circle in R^2 (``a -> (cos a, sin a)``), so every
      kernel that is positive definite on R^(2d) -- the Matérn family and the squared
      exponential -- is positive definite on the circle / torus. For small angles it equals the
      arc length (2 sin(1 deg / 2) = 0.99999 deg).
    * ``distance="arc"``: ``dist_k = min(|delta_k| mod 2 pi, 2 pi - |delta_k| mod 2 pi)`` in
      [0, pi] (the wrapped arc length used by Plagemann et al., RSS 2007). A Matérn of the arc
      length is positive definite on the circle only for nu = 1/2 (Gneiting 2013); Matérn 3/2,
      5/2 and the squared exponential with long length scales give indefinite matrices on the
      full circle (tests/test_gp_kernels.py shows one). For fields of view <= 180 degrees and
      length scales of a few degrees the two distances agree in practice.
    * ``distance="unwrapped"``: ``dist_k = |delta_k|``, the arc length along the scan without
      wrapping (the kernel of a process over the open interval the scanner sweeps). Positive
      definite for every Matérn and the squared exponential (it is the Euclidean distance on a
      line) and, for ``nu`` = 3/2 and 5/2, exactly a Gauss-Markov chain over the beams
      (:mod:`gbptorch.gp.state_space`). Equal to ``"arc"`` for fields of view up to 180
      degrees; for a 360 degree scan it cuts the circle between the last and the first beam.

    Combined scaled distance ``D = sqrt(sum_k (dist_k / l_k)^2)`` with ``l_k`` the lengthscale
    (one shared, or one per angle dimension with ``ard_num_dims=d``).

Wrap the kernels in :class:`gpytorch.kernels.ScaleKernel` for the signal variance sigma_f^2.
"""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import Kernel
from torch import Tensor

__all__ = ["AngularKernel", "AngularMaternKernel", "AngularRBFKernel", "angular_sq_dist"]

_DISTANCES = ("chordal", "arc", "unwrapped")
_TWO_PI = 2.0 * math.pi
# D^2 is clamped from below before the square root so that gradients at D = 0 (the diagonal)
# stay finite; every Matérn is smooth in D^2 near 0 or has zero derivative there.
_MIN_SQ_DIST = 1e-30


def _per_dim_sq_dist(delta: Tensor, distance: str) -> Tensor:
    """Squared per-dimension angular distance of an angle difference ``delta`` (radians)."""
    if distance == "chordal":
        # (2 sin(delta / 2))^2: no abs, smooth everywhere, periodic by construction.
        return torch.sin(0.5 * delta).mul(2.0).square()
    if distance == "unwrapped":
        return delta.square()
    # wrapped arc length: remainder maps into [-pi, pi); its square is continuous across +-pi.
    return torch.remainder(delta + math.pi, _TWO_PI).sub(math.pi).square()


def angular_sq_dist(
    x1: Tensor,
    x2: Tensor,
    lengthscale: Tensor,
    distance: str = "chordal",
    diag: bool = False,
    last_dim_is_batch: bool = False,
) -> Tensor:
    r"""Squared scaled angular distance :math:`D^2 = \sum_k (\mathrm{dist}_k / l_k)^2`.

    Loops over the (few) angle dimensions so that no ``n x m x d`` intermediate is created.

    Args:
        x1: A ``batch_shape x n x d`` tensor of angles (radians).
        x2: A ``batch_shape x m x d`` tensor of angles (radians); ``m == n`` if ``diag``.
        lengthscale: A ``batch_shape x 1 x d`` (ARD) or ``batch_shape x 1 x 1`` tensor.
        distance: ``"chordal"``, ``"arc"`` or ``"unwrapped"``.
        diag: Return only the diagonal ``D^2(x1_i, x2_i)``.
        last_dim_is_batch: Keep the per-dimension terms separate as a batch dimension
            (deprecated in GPyTorch, supported for its additive-structure kernels).

    Returns:
        ``batch_shape x n x m`` (``batch_shape x n`` if ``diag``); with ``last_dim_is_batch`` a
        ``batch_shape x d x n x m`` (``batch_shape x d x n``) tensor.
    """
    if distance not in _DISTANCES:
        raise ValueError(f"distance must be one of {_DISTANCES}, got {distance!r}")
    d = x1.shape[-1]
    n_ls = lengthscale.shape[-1]
    if n_ls not in (1, d):
        raise RuntimeError(f"lengthscale has {n_ls} entries in its last dimension but the input has d = {d} dims")
    terms = []
    for k in range(d):
        ls_k = lengthscale[..., k : k + 1] if n_ls > 1 else lengthscale  # batch x 1 x 1
        if diag:
            delta = x1[..., k] - x2[..., k]  # ... x n
            ls_k = ls_k[..., 0]  # batch x 1
        else:
            delta = x1[..., :, k : k + 1] - x2[..., :, k].unsqueeze(-2)  # ... x n x m
        terms.append(_per_dim_sq_dist(delta, distance) / ls_k.square())
    if last_dim_is_batch:
        terms = torch.broadcast_tensors(*terms)
        return torch.stack(terms, dim=-2 if diag else -3)
    res = terms[0]
    for t in terms[1:]:
        res = res + t
    return res


class AngularKernel(Kernel):
    """Base class: a stationary kernel of the scaled angular distance (see module docstring).

    Subclasses implement :meth:`_from_sq_dist` mapping ``D^2`` to the covariance.

    Args:
        distance: ``"chordal"`` (default, positive definite on the circle), ``"arc"`` or
            ``"unwrapped"`` (module docstring).
        **kwargs: passed to :class:`gpytorch.kernels.Kernel` (``ard_num_dims``, ``batch_shape``,
            ``active_dims``, ``lengthscale_prior``, ``lengthscale_constraint``, ``eps``).
    """

    has_lengthscale = True

    def __init__(self, distance: str = "chordal", **kwargs):
        if distance not in _DISTANCES:
            raise ValueError(f"distance must be one of {_DISTANCES}, got {distance!r}")
        super().__init__(**kwargs)
        self.distance = distance

    def _from_sq_dist(self, sq_dist: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must map the scaled squared distance to k")

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, last_dim_is_batch: bool = False, **params):
        sq = angular_sq_dist(
            x1, x2, self.lengthscale, self.distance, diag=diag, last_dim_is_batch=last_dim_is_batch
        )
        return self._from_sq_dist(sq)

    def extra_repr(self) -> str:
        return f"distance={self.distance!r}"


class AngularMaternKernel(AngularKernel):
    r"""Matérn kernel of the angular distance between beam angles.

    .. math::

        k(a, b) = \begin{cases}
            e^{-D} & \nu = 1/2 \\
            (1 + \sqrt3 D)\, e^{-\sqrt3 D} & \nu = 3/2 \\
            (1 + \sqrt5 D + \tfrac53 D^2)\, e^{-\sqrt5 D} & \nu = 5/2
        \end{cases}
        \qquad D = \sqrt{\textstyle\sum_k (\mathrm{dist}_k(a_k, b_k) / l_k)^2}

    with the chordal (default) or arc angular distance (module docstring). No outputscale: wrap
    in :class:`gpytorch.kernels.ScaleKernel`.

    Args:
        nu: smoothness, 0.5, 1.5 or 2.5 (default; the Gaussian beam process' range kernel).
        distance: ``"chordal"``, ``"arc"`` or ``"unwrapped"``.
        **kwargs: passed to :class:`gpytorch.kernels.Kernel`.

    Example:
        >>> import math, torch, gpytorch
        >>> from gbptorch.gp.kernels import AngularMaternKernel
        >>> angles = torch.linspace(-math.pi / 2, math.pi / 2, 31).unsqueeze(-1)  # 31 x 1
        >>> k = gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=2.5))
        >>> k.base_kernel.lengthscale = 0.1
        >>> with torch.no_grad():
        ...     K = k(angles).to_dense()  # 31 x 31
        >>> K.shape
        torch.Size([31, 31])
        >>> bool(torch.linalg.eigvalsh(K.double()).min() > 0)  # positive definite
        True
    """

    def __init__(self, nu: float = 2.5, distance: str = "chordal", **kwargs):
        if nu not in (0.5, 1.5, 2.5):
            raise ValueError(f"nu must be 0.5, 1.5 or 2.5, got {nu}")
        super().__init__(distance=distance, **kwargs)
        self.nu = nu

    def _from_sq_dist(self, sq_dist: Tensor) -> Tensor:
        dist = sq_dist.clamp_min(_MIN_SQ_DIST).sqrt()
        if self.nu == 0.5:
            return torch.exp(-dist)
        if self.nu == 1.5:
            s = math.sqrt(3.0) * dist
            return (1.0 + s) * torch.exp(-s)
        s = math.sqrt(5.0) * dist
        return (1.0 + s + (5.0 / 3.0) * sq_dist) * torch.exp(-s)

    def extra_repr(self) -> str:
        return f"nu={self.nu}, distance={self.distance!r}"


class AngularRBFKernel(AngularKernel):
    r"""Squared-exponential kernel of the angular distance, :math:`k = \exp(-D^2 / 2)`.

    The Gaussian beam process' noise-process kernel (smoother than the range kernel). With the
    chordal distance this equals, up to a constant factor, the von Mises kernel
    ``exp(cos(a - b) / l^2)`` for d = 1.

    Args:
        distance: ``"chordal"`` (default), ``"arc"`` or ``"unwrapped"``.
        **kwargs: passed to :class:`gpytorch.kernels.Kernel`.

    Example:
        >>> import math, torch, gpytorch
        >>> from gbptorch.gp.kernels import AngularRBFKernel
        >>> angles = torch.linspace(-math.pi, math.pi, 360).unsqueeze(-1)  # 360 x 1
        >>> with torch.no_grad():
        ...     K = gpytorch.kernels.ScaleKernel(AngularRBFKernel())(angles).to_dense()
        >>> K.shape
        torch.Size([360, 360])
        >>> bool(torch.isclose(K[0, -1], K[0, 0]))  # -pi and pi are the same direction
        True
    """

    def _from_sq_dist(self, sq_dist: Tensor) -> Tensor:
        return torch.exp(-0.5 * sq_dist)
