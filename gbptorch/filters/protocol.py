"""The interface every Bayes filter over robot poses shares, and what an update reports.

:class:`Filter` is a :func:`typing.runtime_checkable` :class:`typing.Protocol`; its members
are :class:`~gbptorch.filters.ParticleFilter`, :class:`~gbptorch.filters.HistogramFilter`,
:class:`~gbptorch.filters.ExtendedKalmanFilter` and
:class:`~gbptorch.filters.UnscentedKalmanFilter`. Code that drives a filter (the experiments)
calls only these methods, so any member fits::

    filt.initialize_gaussian(mean, cov)       # or filt.initialize_uniform()
    for t in range(T):
        if t:
            filt.predict(odometry[t - 1], odometry[t])
        info = filt.update(observation[t])    # an UpdateInfo
        mean, cov = filt.estimate()

Conventions shared by the members:

* ``mean (3,)`` is a pose ``(x, y, theta)``; ``cov`` a ``(3, 3)`` covariance (symmetric,
  positive semi-definite, finite) or the ``(3,)`` variances; :func:`check_mean_cov` validates
  both with a ``ValueError`` naming the argument.
* ``predict(odom_prev, odom_now)`` takes two odometry poses (any frame; only the increment
  counts), ``update(z)`` one observation (a :class:`~gbptorch.scans.LaserScan` or a
  :class:`~gbptorch.models.LandmarkObservation`, as the filter's model needs).
* ``estimate()`` returns the belief's mean (circular in theta) and covariance (heading residuals
  wrapped).
* ``fraction_within(pose, radius)`` is the belief's probability that the position lies within
  ``radius`` m of ``pose`` (the success criterion of the global-localization study).
* ``run(odometry (T, 3), observations, index=None)`` filters along a log from the current
  belief and returns the ``(len(index), 3)`` estimates.

The Gaussian filters are batched over ``R`` independent runs when built with ``num_runs=R``;
their inputs and outputs then gain a leading ``R`` axis (documented there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional, Protocol, Union, runtime_checkable

import torch
from torch import Tensor

from gbptorch.validation import integer

__all__ = ["Filter", "UpdateInfo", "check_mean_cov", "run_steps"]


@dataclass
class UpdateInfo:
    """What one measurement update did (returned by every filter's ``update``).

    Fields that a filter cannot report keep their defaults (``None`` or 0). For a filter batched
    over ``R`` runs, ``log_marginal`` and ``nis`` are ``(R,)`` tensors.
    """

    step: int = 0  # updates so far, this one included
    log_marginal: Union[float, Tensor, None] = None  # log p(z_t | z_{1:t-1}), the evidence of the observation
    ess: Optional[float] = None  # particle filter: effective sample size after weighting, before resampling
    tempering: float = 1.0  # particle filter: the exponent the scan's likelihood entered with (min_ess)
    reinitialized: bool = False  # the belief had no mass left and was re-initialised
    nonfinite: int = 0  # poses / cells / runs whose log-likelihood was NaN or +inf (weight 0)
    resampled: bool = False  # particle filter
    injected: int = 0  # particle filter (augmented MCL): particles replaced by random poses
    inject_probability: float = 0.0  # particle filter (augmented MCL)
    num_particles: int = 0  # particle filter: count after the update
    off_free: int = 0  # particle filter: particles given weight 0 by the map prior
    evaluated_cells: Optional[int] = None  # histogram filter: cells whose likelihood was evaluated
    num_observations: Optional[int] = None  # Gaussian filters: valid observations used (all runs)
    nis: Optional[Tensor] = None  # Gaussian filters: normalised innovation squared, (R,) or ()
    details: dict[str, Any] = field(default_factory=dict)  # filter-specific extras


@runtime_checkable
class Filter(Protocol):
    """A recursive Bayes filter over robot poses ``(x, y, theta)`` (module docstring)."""

    def initialize_gaussian(self, mean, cov) -> None:
        """Belief ``N(mean (3,), cov (3, 3) or (3,) variances)``."""

    def initialize_uniform(self) -> None:
        """Uniform belief (global localization); filters that cannot represent it raise
        ``NotImplementedError``."""

    def predict(self, odom_prev, odom_now) -> None:
        """Motion update with the odometry reading ``odom_prev -> odom_now``."""

    def update(self, observation) -> UpdateInfo:
        """Measurement update; returns what it did."""

    def estimate(self) -> tuple[Tensor, Tensor]:
        """Belief mean and covariance."""

    def fraction_within(self, pose, radius: float):
        """Belief probability of a position within ``radius`` m of ``pose``."""

    def run(self, odometry, observations, index=None) -> Tensor:
        """Filter along a log; returns the estimates after each update."""


def check_mean_cov(mean, cov, batch: Optional[int] = None) -> tuple[Tensor, Tensor]:
    """Validate a Gaussian belief's parameters; returns float64 CPU tensors.

    With ``batch=None``: ``mean`` a pose of 3 numbers, ``cov`` ``(3, 3)`` or ``(3,)``
    variances -> ``(3,)``, ``(3, 3)``. With ``batch=R``: ``mean`` ``(3,)`` (shared) or
    ``(R, 3)``, ``cov`` ``(3,)`` or ``(R, 3)`` variances (``(3, 3)`` is a matrix even for
    ``R = 3``), ``(3, 3)`` or ``(R, 3, 3)`` -> ``(R, 3)``, ``(R, 3, 3)``. ``mean`` must be finite; ``cov`` finite, symmetric (to ``1e-6`` of its
    largest entry; symmetrised here) and positive semi-definite (to ``1e-9``). Raises
    ``ValueError`` naming ``mean`` or ``cov``."""
    try:
        m = torch.as_tensor(mean, dtype=torch.float64).cpu()
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"mean must be a pose (x, y, theta), got {mean!r}: {e}") from None
    if batch is None:
        if m.numel() != 3:
            raise ValueError(f"mean must be a pose (x, y, theta) of 3 numbers, got shape {tuple(m.shape)}")
        m = m.reshape(1, 3)
    else:
        if m.shape == (3,):
            m = m.expand(batch, 3)
        if m.shape != (batch, 3):
            raise ValueError(f"mean must be (3,) or (R, 3) = ({batch}, 3), got shape {tuple(m.shape)}")
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"mean must be finite, got {m.tolist() if m.numel() <= 12 else 'non-finite entries'}")
    try:
        c = torch.as_tensor(cov, dtype=torch.float64).cpu()
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"cov must be a (3, 3) covariance or (3,) variances, got {cov!r}: {e}") from None
    n = m.shape[0]
    if c.shape == (3,) or (batch is not None and n != 3 and c.shape == (n, 3)):  # variances
        if not bool((c >= 0).all()):  # also False for NaN
            raise ValueError(f"cov as (3,) variances must be finite and >= 0, got {c.tolist()}")
        c = torch.diag_embed(c)
    if c.shape == (3, 3):
        c = c.expand(n, 3, 3)
    if c.shape != (n, 3, 3):
        raise ValueError(f"cov must be a (3, 3) covariance or (3,) variances"
                         f"{'' if batch is None else f', or ({n}, 3, 3) / ({n}, 3)'}, got shape {tuple(c.shape)}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError(f"cov must be finite, got {c.tolist() if c.numel() <= 9 else 'non-finite entries'}")
    scale = c.abs().amax(dim=(-2, -1))
    asym = (c - c.transpose(-1, -2)).abs().amax(dim=(-2, -1))
    if bool((asym > 1e-6 * scale).any()):  # float32 rounding passes
        raise ValueError(f"cov must be symmetric, got {c.tolist() if n == 1 else 'asymmetric matrices'}")
    c = 0.5 * c + 0.5 * c.transpose(-1, -2)  # (c + c^T) / 2 overflows near float64's maximum
    unit = scale.clamp(min=1e-300)[..., None]
    try:  # on the matrix scaled to a largest entry of 1: no overflow near float64's maximum
        cs = c / unit[..., None]
        cs = torch.where(cs.abs() < 1e-200, torch.zeros_like(cs), cs)  # subnormal ratios stall eigh
        eig = torch.linalg.eigvalsh(cs) * unit
    except RuntimeError as exc:  # torch.linalg.LinAlgError
        raise ValueError(f"cov has no eigendecomposition ({exc}); it must be a finite positive semi-definite "
                         f"matrix") from None
    if bool((eig.min(dim=-1).values < -1e-9 * unit[..., 0]).any()):
        raise ValueError(f"cov must be positive semi-definite, its eigenvalues are "
                         f"{eig.tolist() if n == 1 else 'negative for some runs'}")
    if batch is None:
        return m[0].clone(), c[0].clone()
    return m.clone(), c.clone()


def psd_factor(cov: Tensor) -> Tensor:
    """A factor ``L (..., 3, 3)`` with ``L L^T == cov`` for symmetric positive semi-definite
    ``cov`` (Cholesky, or the clamped eigendecomposition when it is singular)."""
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    chol, info = torch.linalg.cholesky_ex(cov + 1e-12 * eye)
    if bool((info != 0).any()):
        lam, vec = torch.linalg.eigh(cov)
        alt = vec * lam.clamp(min=0).sqrt()[..., None, :]
        chol = torch.where((info != 0)[..., None, None], alt, chol)
    return chol


def gaussian_fraction_within(mean: Tensor, cov: Tensor, centre: Tensor, radius: float, panels: int = 16,
                             nodes: int = 16) -> Tensor:
    """``P(|p - centre| <= radius)`` for ``p ~ N(mean (..., 2), cov (..., 2, 2))`` -> ``(...)``.

    In the covariance's eigenbasis (standard deviations ``s_small <= s_big``) the disk stays a
    disk: integrate the density of the ``s_small`` coordinate ``v`` (composite Gauss-Legendre,
    ``panels x nodes`` points on the disk's extent in ``v`` cut at ``10 s_small``) times the exact
    probability (``Phi`` differences) that the ``s_big`` coordinate lies on the disk's chord at
    ``v``. A degenerate ``s_small = 0`` is a point mass in ``v``; ``s_big = 0`` a point."""
    mean, cov, centre = (torch.as_tensor(t, dtype=torch.float64) for t in (mean, cov, centre))
    lam, vec = torch.linalg.eigh(0.5 * (cov + cov.transpose(-1, -2)))
    s = lam.clamp(min=0).sqrt()  # ascending
    c = ((centre - mean)[..., None, :] @ vec)[..., 0, :]  # the disk centre in the eigenbasis
    sv, su, cv, cu = s[..., 0], s[..., 1], c[..., 0], c[..., 1]
    r = float(radius)
    tiny = 1e-300
    normal = torch.distributions.Normal(0.0, 1.0)

    def chord(v: Tensor) -> Tensor:  # P(u on the chord at v), v (..., n)
        h = (r * r - (v - cv[..., None]) ** 2).clamp(min=0).sqrt()
        sue = su[..., None].clamp(min=tiny)
        p = normal.cdf((cu[..., None] + h) / sue) - normal.cdf((cu[..., None] - h) / sue)
        inside = ((cu[..., None] - h <= 0) & (0 <= cu[..., None] + h) & (h > 0)).double()
        return torch.where(su[..., None] > 0, p, inside)

    lo = torch.maximum(cv - r, -10 * sv)
    hi = torch.minimum(cv + r, 10 * sv)
    x, w = _gauss_legendre(nodes)
    k = torch.arange(panels, dtype=torch.float64)
    width = (hi - lo).clamp(min=0) / panels
    v = (lo[..., None, None] + width[..., None, None] * (k[:, None] + 0.5 * (x + 1)))  # (..., panels, nodes)
    v = v.flatten(-2)
    dens = torch.exp(-0.5 * (v / sv[..., None].clamp(min=tiny)) ** 2) / (math.sqrt(2 * math.pi) * sv[..., None].clamp(min=tiny))
    val = 0.5 * width * (w.repeat(panels) * dens * chord(v)).sum(-1)
    point = chord(torch.zeros_like(sv)[..., None])[..., 0]  # sv == 0: v = 0
    return torch.where(sv > 0, val, point).clamp(0.0, 1.0)


def _gauss_legendre(n: int) -> tuple[Tensor, Tensor]:
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(n)
    return torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(w, dtype=torch.float64)


def run_steps(odometry, observations, index=None, what: str = "scans") -> list[int]:
    """The time steps of a filter's ``run``: checks that there is one observation per odometry
    pose and that every index lies in ``[0, T)``; returns ``index`` (default: all ``T``) as ints.

    Raises:
        ValueError: the lengths differ, or an index is out of range or not an integer.
    """
    try:
        t, n = len(odometry), len(observations)
    except TypeError as exc:
        raise TypeError(f"run needs odometry (T, 3) and T {what}: {exc}") from None
    if t != n:
        raise ValueError(f"run needs one of the {what} per odometry pose: got {n} {what} and {t} odometry poses")
    if index is None:
        return list(range(t))
    steps = [integer(i, "index", low=0) for i in index]
    bad = [i for i in steps if i >= t]
    if bad:
        raise ValueError(f"run index {bad[0]} is out of range for {t} odometry poses and {what}")
    return steps
