r"""What a GBP's density is wrapped in, the same way for every entry point: outliers, the map's
unknown cells, tempering.

* :class:`OutlierMixture`: each scored reading is an inlier of the local GBP or, with probability
  ``eps``, an outlier of density ``u`` (default ``1 / range_max``): the sequential mixture of
  :func:`gbptorch.gp.state_space.gbp_robust_log_likelihood` (``eps = 0`` is the paper's model).
* :func:`mix_hypotheses`: the scan's density under several moment hypotheses with equal prior
  weights, ``log (1/H) sum_h p(z | h)`` (``unknown_cells="mixture"``: the map's unknown cells free
  or occupied, the occupancy prior of a cell no scan has seen), with the responsibilities of the
  hypotheses for the outlier responsibilities and the moment-matched predictive.
* :class:`Tempering`: the log-density times ``w = min(1, N_eff / n)`` for a scan of ``n`` scored
  beams (a composite-likelihood power, as if the scan carried the evidence of ``N_eff``
  independent beams). The GBP's predictive covariance is nearly diagonal, while the residuals of
  real scans are correlated along the scan (map errors, unmapped objects, the pose blur's shared
  structure): untempered, a particle filter collapses onto evidence that a few correlated beams
  carry. ``N_eff`` counts beams, not a share of them, so one value serves any beam count
  (``GBPModel(effective_beams=8)``, chosen on real logs: docs/real_data.md); tempered, the value
  is no longer a normalised density of the scan.

:class:`OutlierMixture` and :class:`Tempering` are ``torch.nn.Module`` s whose values are buffers:
they are saved in the model's ``state_dict`` with the hyper-parameters.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from gbptorch.validation import number, optional_number

__all__ = ["OutlierMixture", "Tempering", "mix_hypotheses"]


class OutlierMixture(nn.Module):
    """The outlier term: probability ``eps`` in ``[0, 1)`` and density ``u`` (1/m; ``None``:
    uniform on ``[0, range_max]``).

    Example:
        >>> om = OutlierMixture(0.05)
        >>> om.probability, round(om.log_density(20.0), 4)
        (0.05, -2.9957)
    """

    def __init__(self, probability: float = 0.0, density: Optional[float] = None) -> None:
        super().__init__()
        self.register_buffer("_probability", torch.zeros((), dtype=torch.float64))
        self.density = optional_number(density, "outlier_density (1/m, or None)", low=0.0, low_open=True)
        self.probability = probability

    @property
    def probability(self) -> float:
        return float(self._probability)

    @probability.setter
    def probability(self, value: float) -> None:
        self._probability.fill_(number(value, "outlier_probability", low=0.0, high=1.0, high_open=True))

    def log_density(self, range_max: float) -> float:
        """``log u``."""
        return math.log(self.density) if self.density is not None else -math.log(float(range_max))

    def extra_repr(self) -> str:
        return f"probability={self.probability:.4g}, density={self.density}"


class Tempering(nn.Module):
    """The power ``w = min(1, N_eff / n)`` of a scan's log-density (``N_eff = None``: 1).

    Example:
        >>> t = Tempering(6.0)
        >>> float(t.power(torch.tensor(60)))
        0.1
    """

    def __init__(self, effective_beams: Optional[float] = None) -> None:
        super().__init__()
        self.register_buffer("_effective_beams", torch.tensor(math.nan, dtype=torch.float64))
        self.effective_beams = effective_beams

    @property
    def effective_beams(self) -> Optional[float]:
        v = float(self._effective_beams)
        return None if math.isnan(v) else v

    @effective_beams.setter
    def effective_beams(self, value: Optional[float]) -> None:
        v = optional_number(value, "effective_beams (or None)", low=0.0, low_open=True)
        self._effective_beams.fill_(math.nan if v is None else v)

    def power(self, scored: Tensor) -> Tensor:
        """``w`` for scans with ``scored`` beams (a scalar or ``(P,)`` count) in float64."""
        n = scored.to(torch.float64)
        n_eff = self.effective_beams
        if n_eff is None:
            return torch.ones_like(n)
        return (n_eff / n.clamp_min(1.0)).clamp(max=1.0)

    def extra_repr(self) -> str:
        return f"effective_beams={self.effective_beams}"


def mix_hypotheses(log_probs: Sequence[Tensor], responsibilities: Optional[Sequence[Tensor]] = None
                   ) -> tuple[Tensor, Optional[Tensor], Tensor]:
    """Equal-weight mixture of ``H`` hypotheses' log-densities ``(P,)`` each.

    Returns ``(log p (P,), outlier responsibilities (P, B) or None, posterior weights (H, P))``:
    ``log p = logsumexp_h log p_h - log H``; the outlier responsibility of a reading is its
    responsibility under each hypothesis weighted by that hypothesis' posterior."""
    if len(log_probs) == 1:  # one hypothesis: nothing to mix
        lp0 = log_probs[0]
        return lp0, (responsibilities[0] if responsibilities is not None else None), torch.ones_like(lp0)[None]
    lp = torch.stack(list(log_probs))
    total = torch.logsumexp(lp, 0) - math.log(lp.shape[0])
    post = torch.softmax(lp, 0)
    resp = None
    if responsibilities is not None:
        resp = sum(post[h][:, None] * r for h, r in enumerate(responsibilities))
    return total, resp, post
