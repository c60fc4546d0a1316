"""Resampling schemes for particle filters, from log-weights.

Convention:
    Every scheme takes ``log_weights (P,)`` (unnormalised, ``-inf`` allowed for dead particles,
    NaN and ``+inf`` count as ``-inf``, no finite entry means uniform weights) and returns
    ``indices (n,)`` (long) of the selected particles, ``n = P`` by default. Each selects
    particle ``i`` ``n w_i`` times in expectation (unbiased). Weights are normalised in float64
    by max-subtraction (:func:`log_normalize`: exact at log-weights of ``-1e30``) and their
    cumulative sum is formed in float64 (float32 loses the last particles' mass at P = 10^5) and
    searched with :func:`torch.searchsorted`: O(P + n log P) work, fully vectorised. Randomness
    comes from ``generator``.

Schemes (Douc, Cappé, Moulines 2005, "Comparison of resampling schemes for particle filtering"):

* ``systematic``: one uniform ``u ~ U[0, 1/n)``, pointers ``u + k/n``. This *is* Probabilistic
  Robotics' "low variance sampler" (Table 4.4), hence the alias ``low_variance``. Lowest
  variance in practice; each particle is drawn ``floor(n w_i)`` or ``ceil(n w_i)`` times.
* ``stratified``: one independent uniform per stratum, ``(k + u_k)/n``.
* ``multinomial``: ``n`` i.i.d. draws (the textbook baseline; highest variance).
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

from gbptorch.validation import integer

__all__ = ["log_normalize", "normalize_log_weights", "effective_sample_size", "tempering_exponent", "systematic",
           "stratified", "multinomial", "resample", "SCHEMES"]


def log_normalize(log_weights: Tensor) -> tuple[Tensor, Tensor]:
    """Normalise ``log_weights (..., P)`` along the last axis in float64, by max-subtraction.

    Returns ``(log_w (..., P) float64, log_total (...) float64)`` with ``logsumexp(log_w) == 0``
    and ``log_total = logsumexp(log_weights)``. NaN and ``+inf`` entries count as ``-inf``
    (invalid: weight 0). Where no entry is finite, ``log_total`` is ``-inf`` and ``log_w`` is
    uniform (never NaN).

    Why not ``log_weights - logsumexp(log_weights)``: at log-weights around ``-1e7`` (a long scan)
    float32 keeps 1 unit of absolute precision, and even in float64 ``-1e30 + log P`` rounds back
    to ``-1e30``, so the difference of two huge numbers makes the weights sum to anything. Here
    the maximum is subtracted first (exact for the entries that carry weight), the log-sum of the
    shifted weights lies in ``[0, log P]``, and nothing large is ever subtracted again.
    """
    lw = log_weights.to(torch.float64)
    lw = torch.where(torch.isnan(lw) | torch.isposinf(lw), torch.full_like(lw, -math.inf), lw)
    if lw.shape[-1] == 0:
        return lw, torch.full(lw.shape[:-1], -math.inf, dtype=lw.dtype, device=lw.device)
    m = lw.max(dim=-1, keepdim=True).values
    finite = torch.isfinite(m)
    shifted = lw - torch.where(finite, m, torch.zeros_like(m))  # max entry exactly 0
    lse = torch.logsumexp(shifted, dim=-1, keepdim=True)  # in [0, log P] where finite
    out = torch.where(finite, shifted - lse, torch.full_like(shifted, -math.log(lw.shape[-1])))
    total = torch.where(finite, m + lse, torch.full_like(m, -math.inf)).squeeze(-1)
    return out, total


def normalize_log_weights(log_weights: Tensor) -> Tensor:
    """``log_weights - logsumexp(log_weights)`` (same dtype as the input), computed in float64 by
    max-subtraction (:func:`log_normalize`), so the weights sum to 1 for any finite inputs, even
    at ``-1e30``. NaN and ``+inf`` entries count as ``-inf`` (weight 0: a model that returns
    ``+inf`` is broken, and one such particle must not take all the mass); an input with no
    finite entry gives uniform weights (never NaN)."""
    return log_normalize(log_weights)[0].to(log_weights.dtype)


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """Kish's effective sample size ``1 / sum w_i^2`` of the normalised weights (float64 scalar
    tensor, clamped to ``[1, P]`` against rounding)."""
    lw, _ = log_normalize(log_weights)
    return torch.exp(-torch.logsumexp(2.0 * lw, dim=-1)).clamp(min=1.0, max=float(max(lw.shape[-1], 1)))


def tempering_exponent(log_prior: Tensor, log_likelihood: Tensor, min_ess: float, iterations: int = 30,
                       smallest: float = 1e-4) -> float:
    """The largest ``beta`` in ``[smallest, 1]`` whose weights ``log_prior + beta * log_likelihood``
    (both ``(P,)``) keep an effective sample size of at least ``min_ess`` (adaptive tempering, as
    in tempered sequential Monte Carlo: the scan's information is let in as far as the particles
    can represent it).

    ``1.0`` when the full update keeps the ESS; else bisection on ``log beta`` (``iterations``
    halvings), assuming the ESS falls as ``beta`` grows, which holds for a likelihood that
    sharpens a flat or resampled prior. ``-inf`` likelihoods stay ``-inf`` for every ``beta``."""
    prior = log_prior.to(torch.float64)
    ll = log_likelihood.to(torch.float64)

    def ess(beta: float) -> float:
        z = prior + torch.where(torch.isfinite(ll), beta * ll, ll)
        return float(effective_sample_size(z))

    if ess(1.0) >= min_ess:
        return 1.0
    lo, hi = math.log(smallest), 0.0
    if ess(smallest) < min_ess:
        return smallest
    for _ in range(int(iterations)):
        mid = 0.5 * (lo + hi)
        if ess(math.exp(mid)) >= min_ess:
            lo = mid
        else:
            hi = mid
    return math.exp(lo)


def _cdf(log_weights: Tensor) -> Tensor:
    if log_weights.dim() != 1 or log_weights.numel() == 0:
        raise ValueError(f"log_weights must be (P,) with P >= 1, got {tuple(log_weights.shape)}")
    w = torch.exp(normalize_log_weights(log_weights.to(torch.float64)))
    cdf = torch.cumsum(w, dim=0)
    cdf = cdf / cdf[-1]
    cdf[-1] = 1.0  # pointers are < 1, so the search never runs off the end
    return cdf


def _rand(shape, generator, device) -> Tensor:
    dev = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, device=dev, dtype=torch.float64).to(device)


def _search(cdf: Tensor, pointers: Tensor) -> Tensor:
    idx = torch.searchsorted(cdf, pointers, right=True)
    return idx.clamp_(max=cdf.shape[0] - 1)


def systematic(log_weights: Tensor, n: Optional[int] = None, generator: Optional[torch.Generator] = None) -> Tensor:
    """Systematic (low-variance) resampling: ``indices (n,)``."""
    cdf = _cdf(log_weights)
    n = cdf.shape[0] if n is None else int(n)
    u = _rand((1,), generator, cdf.device)
    pointers = (torch.arange(n, dtype=torch.float64, device=cdf.device) + u) / n
    return _search(cdf, pointers)


def stratified(log_weights: Tensor, n: Optional[int] = None, generator: Optional[torch.Generator] = None) -> Tensor:
    """Stratified resampling: ``indices (n,)``."""
    cdf = _cdf(log_weights)
    n = cdf.shape[0] if n is None else int(n)
    u = _rand((n,), generator, cdf.device)
    pointers = (torch.arange(n, dtype=torch.float64, device=cdf.device) + u) / n
    return _search(cdf, pointers)


def multinomial(log_weights: Tensor, n: Optional[int] = None, generator: Optional[torch.Generator] = None) -> Tensor:
    """Multinomial resampling (i.i.d. draws): ``indices (n,)``."""
    cdf = _cdf(log_weights)
    n = cdf.shape[0] if n is None else int(n)
    return _search(cdf, _rand((n,), generator, cdf.device))


SCHEMES = {
    "systematic": systematic,
    "low_variance": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
}


def resample(log_weights: Tensor, method: str = "systematic", n: Optional[int] = None,
             generator: Optional[torch.Generator] = None) -> Tensor:
    """Dispatch to a scheme by name (``systematic``/``low_variance``, ``stratified``,
    ``multinomial``)."""
    try:
        fn = SCHEMES[method]
    except KeyError:
        raise ValueError(f"unknown resampling method {method!r}; choose from {sorted(SCHEMES)}") from None
    if n is not None:
        n = integer(n, "n", low=0)  # the number of indices to draw (0: none)
    return fn(log_weights, n, generator)
