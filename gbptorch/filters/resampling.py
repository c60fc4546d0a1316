"""Resampling schemes for particle filters, from log-weights.

Convention:
    Every scheme takes ``log_weights (P,)`` (unnormalised, ``-inf`` allowed for dead particles;
    at least one must be finite) and returns ``indices (n,)`` (long) of the selected particles,
    ``n = P`` by default. Each selects particle ``i`` ``n w_i`` times in expectation
    (unbiased). The weights' cumulative sum is formed in float64 (float32 loses the last
    particles' mass at P = 10^5) and searched with :func:`torch.searchsorted`: O(P + n log P)
    work, fully vectorised. Randomness comes from ``generator``.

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

__all__ = ["normalize_log_weights", "effective_sample_size", "systematic", "stratified", "multinomial",
           "resample", "SCHEMES"]


def normalize_log_weights(log_weights: Tensor) -> Tensor:
    """``log_weights - logsumexp(log_weights)``; an all ``-inf`` input gives uniform weights
    (never NaN). NaN entries count as ``-inf``."""
    lw = torch.where(torch.isnan(log_weights), torch.full_like(log_weights, -math.inf), log_weights)
    if bool(torch.isposinf(lw).any()):  # +inf dominates: uniform over the +inf entries
        lw = torch.where(torch.isposinf(lw), torch.zeros_like(lw), torch.full_like(lw, -math.inf))
    total = torch.logsumexp(lw, dim=-1, keepdim=True)
    if not bool(torch.isfinite(total).all()):
        return torch.full_like(lw, -math.log(lw.shape[-1]))
    return lw - total


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """Kish's effective sample size ``1 / sum w_i^2`` of the normalised weights (scalar tensor,
    in ``[1, P]``)."""
    lw = normalize_log_weights(log_weights)
    return torch.exp(-torch.logsumexp(2.0 * lw, dim=-1))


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
    return fn(log_weights, n, generator)
