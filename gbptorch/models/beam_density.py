"""The beam mixture of :class:`~gbptorch.models.beam.BeamModel` (Probabilistic Robotics §6.3,
design §4.2): its component densities, its log-density and draws from it.

Math:
    For a beam with measured range ``z``, expected range ``z*`` (ray cast from the pose, clamped
    to ``[0, range_max]``) and maximum range ``range_max``::

        p(z | x) = w_hit p_hit + w_short p_short + w_max p_max + w_rand p_rand

        p_hit   = eta N(z; z*, sigma_hit^2) on [0, range_max],
                  eta = 1 / (Phi((range_max - z*) / sigma_hit) - Phi(-z* / sigma_hit))
        p_short = lambda e^{-lambda z} / (1 - e^{-lambda z*})  for 0 <= z <= z*, else 0
        p_max   = point mass at range_max (a max-range reading)
        p_rand  = 1 / range_max on [0, range_max)

    and ``log p(z | x) = sum_b log p(z_b | x)`` over the valid beams (REP 117: NaN, -Inf and
    below-``range_min`` beams are dropped; +Inf and finite readings ``>= range_max`` are max-range
    readings). The mixture weights ``w_*`` are normalised to sum to one.

The max-range reading, exactly:
    ``p`` is a density with respect to the measure ``Lebesgue on [0, range_max) + Dirac at range_max``.
    With ``max_bin = 0`` (default) a max-range reading has probability ``w_max`` (the continuous
    components put no mass on a single point) and a reading ``z < range_max`` has density
    ``w_hit p_hit + w_short p_short + w_rand / range_max``; the total mass is exactly
    ``w_hit + w_short + w_rand + w_max = 1``. (Probabilistic Robotics instead adds the continuous
    densities at ``range_max`` to ``w_max``, mixing a density with a probability.) With
    ``max_bin = w > 0`` every reading in ``[range_max - w, range_max]`` is a max-range event whose
    probability is ``w_max`` plus the continuous components' mass in that bin: then a max-range
    reading also says "the expected range is near or beyond range_max", and the model is still
    normalised, over ``[0, range_max - w)`` plus the bin.

Numerics:
    Everything is in log space (``logaddexp``; ``log eta`` from two non-negative ``erf`` terms,
    so no cancellation). For ``z* -> 0`` (a pose inside a wall) ``p_short`` would collapse to a
    point mass at 0: its support is floored at ``short_floor`` (1 mm, or ``range_max`` if that is
    smaller), which keeps it normalised and finite. Far-tail beams give large negative but finite
    log-densities (``p_rand`` floors them when ``w_rand > 0``). With ``max_bin = 0``,
    ``w_rand > 0`` and no parameter gradient requested, :class:`~gbptorch.models.beam.BeamModel`
    evaluates the mixture in linear space with in-place ops (:func:`_fast_beam_log_density`; its
    log cannot underflow since the density is at least ``w_rand / range_max``); it matches the
    log-space :func:`beam_log_density` (tested) at about half the cost.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor

from gbptorch.validation import number

__all__ = ["beam_component_log_densities", "beam_log_density", "sample_beam_ranges"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LN2 = math.log(2.0)
_COMPONENTS = ("w_hit", "w_short", "w_max", "w_rand")
_SHORT_FLOOR = 1e-3


def _log1mexp(x: Tensor) -> Tensor:
    """``log(1 - exp(x))`` for ``x <= 0``, stable at both ends (Mächler 2012)."""
    x = x.clamp(max=0.0)
    return torch.where(x > -_LN2, torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


def _log_ndtr_diff(a: Tensor, b: Tensor) -> Tensor:
    """``log(Phi(b) - Phi(a))`` for ``a <= b`` elementwise, stable in both tails."""
    straddle = (a <= 0) & (b >= 0)
    mid = torch.log1p(-(torch.special.ndtr(a.clamp(max=0.0)) + torch.special.ndtr(-b.clamp(min=0.0))))
    left = b < 0  # both in the left tail; else both in the right tail (mirror)
    lo = torch.where(left, a, -b)
    hi = torch.where(left, b, -a)
    lhi = torch.special.log_ndtr(hi)
    tail = lhi + _log1mexp(torch.special.log_ndtr(lo) - lhi)
    return torch.where(straddle, mid, tail)


def beam_component_log_densities(
    z: Tensor,
    z_star: Tensor,
    is_max: Tensor,
    range_max: float,
    sigma_hit: Tensor,
    lambda_short: Tensor,
    max_bin: float = 0.0,
    short_floor: float = _SHORT_FLOOR,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Log-densities of the four components (unweighted), w.r.t. Lebesgue on ``[0, range_max)`` plus
    the max-range point (see the module docstring).

    Args:
        z: ``(...)`` measured ranges in metres (finite; max-range readings may hold anything).
        z_star: ``(...)`` expected ranges (broadcast with ``z``), clamped to ``[0, range_max]``.
        is_max: ``(...)`` bool, the max-range readings.
        range_max: maximum range (m).
        sigma_hit, lambda_short: 0-dim tensors (std of p_hit in m, rate of p_short in 1/m).
        max_bin: width (m) of the max-range bin, 0 for a pure point mass.

    Returns:
        ``(log_hit, log_short, log_max, log_rand)``, each broadcast to ``z``'s shape.
    """
    zs = z_star.clamp(0.0, range_max)
    s2 = sigma_hit * math.sqrt(2.0)
    # log(1/eta): two non-negative erf terms (z* in [0, range_max]) -> no cancellation
    log_norm = torch.log(0.5 * (torch.erf(zs / s2) + torch.erf((range_max - zs) / s2)))
    zs_short = zs.clamp(min=min(short_floor, range_max))  # the floor never reaches past range_max
    log_short_norm = torch.log(lambda_short) - _log1mexp(-lambda_short * zs_short)
    neg_inf = torch.tensor(-math.inf, dtype=z.dtype, device=z.device)
    if max_bin > 0.0:
        lo = range_max - max_bin
        is_max = is_max | (z >= lo)
    zc = torch.where(is_max, torch.zeros_like(z), z)  # safe value for the continuous branch
    res = (zc - zs) / sigma_hit
    c_hit = -0.5 * res * res - torch.log(sigma_hit) - _LOG_SQRT_2PI - log_norm
    c_short = torch.where(zc <= zs_short, log_short_norm - lambda_short * zc, neg_inf)
    c_rand = torch.full_like(c_hit, -math.log(range_max))
    if max_bin > 0.0:
        m_hit = _log_ndtr_diff((lo - zs) / sigma_hit, (range_max - zs) / sigma_hit) - log_norm
        top = zs_short.clamp(max=range_max)
        gap = (top - lo).clamp(min=0.0)
        m_short = torch.where(top > lo, -lambda_short * lo + _log1mexp(-lambda_short * gap)
                              + log_short_norm - torch.log(lambda_short), neg_inf)
        m_rand = math.log(max_bin / range_max)
        log_hit = torch.where(is_max, m_hit, c_hit)
        log_short = torch.where(is_max, m_short, c_short)
        log_rand = torch.where(is_max, torch.full_like(c_rand, m_rand), c_rand)
    else:
        log_hit = torch.where(is_max, neg_inf, c_hit)
        log_short = torch.where(is_max, neg_inf, c_short)
        log_rand = torch.where(is_max, neg_inf, c_rand)
    log_max = torch.where(is_max, torch.zeros_like(c_hit), neg_inf)
    return log_hit, log_short, log_max, log_rand


def beam_log_density(
    z: Tensor,
    z_star: Tensor,
    is_max: Tensor,
    range_max: float,
    log_weights: Tensor,
    sigma_hit: Tensor,
    lambda_short: Tensor,
    max_bin: float = 0.0,
    short_floor: float = _SHORT_FLOOR,
) -> Tensor:
    """Per-beam ``log p(z | z*)`` of the mixture, shape of ``z`` (broadcast with ``z_star``).

    ``log_weights (4,)``: log of the normalised weights ``(w_hit, w_short, w_max, w_rand)``.
    Other arguments as :func:`beam_component_log_densities`."""
    comps = beam_component_log_densities(z, z_star, is_max, range_max, sigma_hit, lambda_short, max_bin, short_floor)
    out = comps[0] + log_weights[0]
    for k in (1, 3, 2):
        out = torch.logaddexp(out, comps[k] + log_weights[k])
    return out


def _fast_beam_log_density(z: Tensor, z_star: Tensor, is_max: Tensor, range_max: float, log_weights: Tensor,
                           sigma_hit: Tensor, lambda_short: Tensor, short_floor: float = _SHORT_FLOOR) -> Tensor:
    """:func:`beam_log_density` for ``max_bin = 0`` and ``w_rand > 0`` in linear space (about half
    the passes): the density ``w_hit p_hit + w_short p_short + w_rand / range_max`` is at least
    ``w_rand / range_max > 0``, so its log cannot underflow."""
    w = log_weights.exp()
    zs = z_star.clamp(0.0, range_max)
    k = 1.0 / (sigma_hit * math.sqrt(2.0))
    norm = torch.erf(zs * k).add_(torch.erf((range_max - zs) * k))  # 2 / eta
    res = (z - zs).mul_(k)
    p = res.square_().neg_().exp_().mul_(2.0 * w[0] / (sigma_hit * math.sqrt(2.0 * math.pi))).div_(norm)
    top = zs.clamp(min=min(short_floor, range_max))
    p_short = torch.expm1(-lambda_short * top).neg_().reciprocal_().mul_(torch.exp(-lambda_short * z))
    p_short.mul_(w[1] * lambda_short)
    p.add_(p_short.masked_fill_(z > top, 0.0)).add_(w[3] / range_max)
    return p.log_().masked_fill_(is_max, 0.0).add_(torch.where(is_max, log_weights[2], torch.zeros_like(log_weights[2])))


def _check_weights(weights: Sequence[float]) -> Tensor:
    names = _COMPONENTS if len(weights) == 4 else [f"weight {i}" for i in range(len(weights))]
    vals = []
    for n, v in zip(names, weights):
        try:
            vals.append(number(v, n, finite=False))  # a string or None: TypeError naming the weight
        except ValueError:
            vals.append(math.nan)  # NaN: reported below, with all four weights
    w = torch.as_tensor(vals, dtype=torch.float64)
    if w.shape != (4,) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
        raise ValueError(f"mixture weights (w_hit, w_short, w_max, w_rand) must be 4 finite non-negative numbers "
                         f"with a positive sum, got {list(weights)}")
    return w / w.sum()


def _check_positive(value: float, name: str) -> float:
    return number(value, name, low=0.0, low_open=True)


def _check_max_bin(max_bin: float, range_max: float, where: str = "range_max") -> None:
    if max_bin >= range_max:
        raise ValueError(f"max_bin must lie in [0, range_max): got max_bin={max_bin:g} >= {where}={range_max:g} "
                         f"(the max-range bin would hold more than the whole range)")


# ---------------------------------------------------------------------- draws
def sample_beam_ranges(
    expected: Tensor,
    range_max: float,
    w_hit: float = 0.8,
    w_short: float = 0.1,
    w_max: float = 0.05,
    w_rand: float = 0.05,
    sigma_hit: float = 0.2,
    lambda_short: float = 0.1,
    generator: Optional[torch.Generator] = None,
    return_components: bool = False,
):
    """Draw ranges from the beam mixture (``max_bin = 0``): for each expected range in
    ``expected (N,)`` (clamped to ``[0, range_max]``) pick a component with the given weights, then
    draw from it (inverse CDFs; max-range draws are exactly ``range_max``). Returns ``(N,)`` ranges
    (and the ``(N,)`` long component indices 0..3 = hit, short, max, rand when
    ``return_components``). Uses ``generator`` for all randomness (CPU draws, moved to the
    input's device)."""
    w = _check_weights((w_hit, w_short, w_max, w_rand))
    zs = expected.detach().to(torch.float64).cpu().clamp(0.0, range_max)
    n = zs.shape[0]
    comp = torch.multinomial(w, n, replacement=True, generator=generator)
    u = torch.rand(n, generator=generator, dtype=torch.float64).clamp(1e-12, 1 - 1e-12)
    # hit: truncated normal by inverse CDF
    a = torch.special.ndtr(-zs / sigma_hit)
    b = torch.special.ndtr((range_max - zs) / sigma_hit)
    hit = (zs + sigma_hit * torch.special.ndtri(a + u * (b - a))).clamp(0.0, range_max * (1 - 1e-12))
    # short: truncated exponential on [0, max(z*, floor)]
    top = zs.clamp(min=min(_SHORT_FLOOR, range_max))
    short = -torch.log1p(u * torch.expm1(-lambda_short * top)) / lambda_short
    rand = u * range_max
    out = torch.where(comp == 0, hit, torch.where(comp == 1, short, torch.where(comp == 2, torch.full_like(u, range_max),
                                                                                rand)))
    out = out.to(dtype=expected.dtype, device=expected.device)
    return (out, comp.to(expected.device)) if return_components else out
