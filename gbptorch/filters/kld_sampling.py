"""KLD sampling (Fox, "Adapting the sample size in particle filters through KLD-sampling", IJRR
2003): how many particles the :class:`~gbptorch.filters.particle.ParticleFilter` keeps at each
resampling.

Resampling draws candidates one by one (here: all ``max_particles`` at once, in random
order) and stops at the first ``n`` with ``n >= n_chi(k(n))``, where ``k(n)`` is the number of
histogram bins (``bin_size`` in x, y, theta) occupied by the first ``n`` candidates and
``n_chi(k) = (k-1)/(2 eps) (1 - 2/(9(k-1)) + sqrt(2/(9(k-1))) z)^3``, clamped to
``[min_particles, max_particles]``. This is Fox's sequential algorithm, vectorised with a prefix
count of first occurrences.

Example:
    >>> import torch
    >>> kld_bound(torch.tensor([1, 2, 10]), epsilon=0.05, z=2.33).round()
    tensor([  1.,  66., 217.], dtype=torch.float64)
    >>> settings = _KLD.from_config({"min_particles": 10}, num_particles=1000)
    >>> poses = torch.zeros(1000, 3)  # every candidate in one bin
    >>> kld_sample_size(poses, settings)
    10
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, fields
from typing import Sequence

import torch
from torch import Tensor

from gbptorch.validation import positive_numbers

__all__ = ["kld_bound", "kld_sample_size"]


def kld_bound(k: Tensor, epsilon: float, z: float) -> Tensor:
    """Fox's KLD bound ``n_chi(k)`` (float tensor) on the particles needed for ``k`` occupied
    bins: with probability ``1 - delta`` (``z`` its upper normal quantile) the KL divergence
    between the sample-based and the true (binned) posterior stays below ``epsilon``.
    ``k <= 1`` gives 1."""
    k = k.to(torch.float64)
    km1 = (k - 1).clamp(min=1.0)
    a = 2.0 / (9.0 * km1)
    n = km1 / (2.0 * epsilon) * (1.0 - a + torch.sqrt(a) * z) ** 3
    return torch.where(k > 1, n, torch.ones_like(n))


@dataclass
class _KLD:
    epsilon: float = 0.05
    z: float = 2.33  # upper 0.99 quantile
    bin_size: Sequence[float] = (0.5, 0.5, math.radians(10.0))
    min_particles: int = 100
    max_particles: int = 10000

    @classmethod
    def from_config(cls, kld: dict, num_particles: int) -> "_KLD":
        """Validated settings (``ValueError`` naming the parameter); ``max_particles`` defaults
        to ``num_particles``."""
        try:
            cfg = dict(kld)
        except (TypeError, ValueError):
            raise ValueError(f"kld must be a dict of {sorted(f.name for f in fields(cls))}, got {kld!r}") from None
        unknown = sorted(set(cfg) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown kld settings {unknown}; choose from {sorted(f.name for f in fields(cls))}")

        def real(key, default):
            v = cfg.get(key, default)
            try:
                return float(v)
            except (TypeError, ValueError):
                raise ValueError(f"kld {key} must be a number, got {v!r}") from None

        epsilon = real("epsilon", cls.epsilon)
        if not (math.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"kld epsilon (the KL divergence bound) must be finite and > 0, got {epsilon}")
        z = real("z", cls.z)
        if not (math.isfinite(z) and z > 0):
            raise ValueError(f"kld z (the upper 1 - delta normal quantile, e.g. 2.33) must be finite and > 0, got {z}")
        bin_size = positive_numbers(cfg.get("bin_size", cls.bin_size), "kld bin_size", 3, " (x m, y m, theta rad)")
        counts = {}
        for key, default in (("min_particles", cls.min_particles), ("max_particles", num_particles)):
            v = cfg.get(key, default)
            try:
                counts[key] = operator.index(v)
            except TypeError:
                if not (isinstance(v, float) and v.is_integer()):
                    raise ValueError(f"kld {key} must be an integer, got {v!r}") from None
                counts[key] = int(v)
            if isinstance(v, bool):
                raise ValueError(f"kld {key} must be an integer, got {v!r}")
        lo, hi = counts["min_particles"], counts["max_particles"]
        if hi < 1:
            raise ValueError(f"kld max_particles must be >= 1, got {hi}")
        if not 1 <= lo <= hi:
            src_lo = "" if "min_particles" in cfg else " (the default)"
            src_hi = "" if "max_particles" in cfg else " (default: num_particles)"
            raise ValueError(f"kld needs 1 <= min_particles <= max_particles, got min_particles={lo}{src_lo}, "
                             f"max_particles={hi}{src_hi}")
        return cls(epsilon, z, bin_size, lo, hi)


def kld_sample_size(candidates: Tensor, settings: _KLD) -> int:
    """The number ``n*`` of the candidate poses ``(N, 3)`` (in their draw order) that KLD
    sampling keeps: the first ``n`` with ``n >= n_chi(k(n))`` and ``n >= min_particles``
    (``k(n)``: the bins of ``bin_size`` the first ``n`` candidates occupy, a prefix count of
    first occurrences), or all ``N`` when no ``n`` qualifies."""
    n_max = candidates.shape[0]
    bs = torch.as_tensor(settings.bin_size, dtype=torch.float64, device=candidates.device)
    b = torch.floor(candidates.to(torch.float64) / bs).long()
    b = b - b.min(dim=0).values  # non-negative
    span = b.max(dim=0).values + 1
    key = (b[:, 0] * span[1] + b[:, 1]) * span[2] + b[:, 2]
    order = torch.sort(key, stable=True).indices  # equal keys keep draw order
    sk = key[order]
    first_sorted = torch.ones_like(sk, dtype=torch.bool)
    first_sorted[1:] = sk[1:] != sk[:-1]
    first = torch.zeros(n_max, dtype=torch.bool, device=key.device)
    first[order[first_sorted]] = True
    k = torch.cumsum(first.long(), dim=0)  # bins occupied by the first n candidates
    n = torch.arange(1, n_max + 1, device=key.device)
    bound = kld_bound(k, settings.epsilon, settings.z)
    ok = (n >= bound) & (n >= settings.min_particles)
    hits = torch.nonzero(ok)
    return int(hits[0]) + 1 if hits.numel() else n_max

