"""Maximum-likelihood learning of the beam mixture's intrinsic parameters
(:class:`~gbptorch.models.beam.BeamModel`) by EM: :func:`fit_beam_model` (Probabilistic Robotics
Table 6.2, with the exact M step of the truncated components by safeguarded Newton steps).

Example:
    >>> import torch
    >>> from gbptorch.models.beam_density import sample_beam_ranges
    >>> g = torch.Generator().manual_seed(0)
    >>> expected = 1.0 + 8.0 * torch.rand(4000, generator=g, dtype=torch.float64)
    >>> measured = sample_beam_ranges(expected, 10.0, 0.7, 0.1, 0.1, 0.1, 0.1, 1.0, generator=g)
    >>> fit = fit_beam_model(measured, expected, 10.0)
    >>> round(fit["w_hit"], 1), round(fit["sigma_hit"], 1), fit["converged"]
    (0.7, 0.1, True)
"""

from __future__ import annotations

import math
from typing import Mapping, Optional

import torch
from torch import Tensor

from gbptorch.models.beam_density import (
    _COMPONENTS,
    _SHORT_FLOOR,
    _check_positive,
    _check_weights,
    _log1mexp,
    beam_component_log_densities,
)

__all__ = ["fit_beam_model"]


def _maximise_1d(f, t: Tensor, steps: int = 3, h: float = 1e-4) -> Tensor:
    """A few safeguarded Newton steps maximising the scalar function ``f`` of a 0-dim float64
    ``t`` (derivatives by central differences with step ``h``; backtracking keeps each step an
    ascent step, so the EM stays monotone)."""
    t = t.detach().clone()
    with torch.no_grad():
        for _ in range(steps):
            f0, fp, fm = f(t), f(t + h), f(t - h)
            g = (fp - fm) / (2 * h)
            hess = (fp - 2 * f0 + fm) / (h * h)
            if not bool(torch.isfinite(g)):
                break
            step = (-g / hess if bool(hess < 0) else torch.sign(g) * 0.5).clamp(-1.0, 1.0)
            if float(step.abs()) < 1e-10:
                break
            accepted = False
            for _ in range(30):
                fc = f(t + step)
                if bool(torch.isfinite(fc)) and bool(fc >= f0):
                    t, accepted = t + step, True
                    break
                step = step / 2
            if not accepted:
                break
    return t


def fit_beam_model(
    measured: Tensor,
    expected: Tensor,
    range_max: float,
    init: Optional[Mapping[str, float]] = None,
    iters: int = 200,
    tol: float = 1e-8,
    exact_m_step: bool = True,
    newton_steps: int = 3,
) -> dict:
    """Learn the beam model's intrinsic parameters by EM (Probabilistic Robotics Table 6.2).

    Args:
        measured: ``(N,)`` measured ranges (REP 117: NaN, -Inf and negative values are dropped;
            +Inf and values ``>= range_max`` are max-range readings).
        expected: ``(N,)`` expected (ray-cast) ranges for the same beams.
        range_max: maximum range (m).
        init: starting values for any of ``w_hit, w_short, w_max, w_rand, sigma_hit,
            lambda_short`` (defaults 0.4, 0.2, 0.2, 0.2, 0.5, 1.0).
        iters: maximum EM iterations.
        tol: stop when the mean log-likelihood improves by less than ``tol``.
        exact_m_step: maximise the exact expected log-likelihood for ``sigma_hit`` and
            ``lambda_short`` (a few Newton steps that account for the truncations of p_hit to
            [0, range_max] and of p_short to [0, z*]); ``False`` uses Table 6.2's closed forms
            ``sigma^2 = sum e_hit (z - z*)^2 / sum e_hit`` and
            ``lambda = sum e_short / sum e_short z``, which ignore them.
        newton_steps: safeguarded Newton steps per EM iteration for each of ``sigma_hit`` and
            ``lambda_short`` (a generalised EM: each step increases the expected log-likelihood).

    Unlike Table 6.2 the responsibilities include the current mixture weights (proper EM; the
    table's version omits them). The max-range reading is a point mass (``max_bin = 0``), so
    ``w_max`` is the fraction of max-range readings. Everything is batched over the N
    pairs, in float64.

    Returns:
        dict with ``w_hit, w_short, w_max, w_rand, sigma_hit, lambda_short`` (floats),
        ``log_likelihood`` (mean per-beam log-likelihood at the end), ``iterations`` and
        ``converged``. Pass it to :meth:`BeamModel.from_fit`.
    """
    if measured.shape != expected.shape or measured.dim() != 1:
        raise ValueError(f"measured and expected must both be (N,), got {tuple(measured.shape)} and "
                         f"{tuple(expected.shape)}")
    range_max = _check_positive(range_max, "range_max")
    z = measured.detach().to(torch.float64)
    zs = expected.detach().to(dtype=torch.float64, device=z.device).clamp(0.0, range_max)
    keep = ~torch.isnan(z) & (z >= 0) & torch.isfinite(zs)
    z, zs = z[keep], zs[keep]
    if z.numel() == 0:
        raise ValueError("fit_beam_model: no valid (measured, expected) pair")
    is_max = z >= range_max
    z = torch.where(is_max, torch.full_like(z, range_max), z)
    p = dict(w_hit=0.4, w_short=0.2, w_max=0.2, w_rand=0.2, sigma_hit=0.5, lambda_short=1.0)
    p.update(init or {})
    lw = torch.log(_check_weights([p[k] for k in _COMPONENTS])).to(z.device)
    t_sigma = torch.tensor(math.log(_check_positive(p["sigma_hit"], "sigma_hit")), dtype=torch.float64,
                           device=z.device)
    t_lambda = torch.tensor(math.log(_check_positive(p["lambda_short"], "lambda_short")), dtype=torch.float64,
                            device=z.device)
    prev = -math.inf
    converged = False
    it = 0
    ll = -math.inf
    for it in range(1, iters + 1):
        with torch.no_grad():
            comps = torch.stack(beam_component_log_densities(z, zs, is_max, range_max, t_sigma.exp(),
                                                             t_lambda.exp()))  # (4, N)
            joint = comps + lw[:, None]
            lse = torch.logsumexp(joint, dim=0)
            ll = float(lse.mean())
            resp = torch.exp(joint - lse)  # (4, N)
        if ll - prev < tol and it > 1:
            converged = True
            break
        prev = ll
        # M-step: weights
        nk = resp.sum(dim=1)
        lw = torch.log(nk / nk.sum())
        e_hit, e_short = resp[0], resp[1]
        cont = ~is_max
        if float(e_hit.sum()) > 0:
            if exact_m_step:
                sel = cont & (e_hit > 1e-12)
                eh, r2, zh = e_hit[sel], (z[sel] - zs[sel]) ** 2, zs[sel]
                tail = range_max - zh

                def f_sigma(t):  # sum e_hit log p_hit, p_hit truncated to [0, range_max]
                    s = t.exp()
                    s2 = s * math.sqrt(2.0)
                    lh = -0.5 * r2 / (s * s) - t - torch.log(0.5 * (torch.erf(zh / s2) + torch.erf(tail / s2)))
                    return (eh * lh).sum()
                t_sigma = _maximise_1d(f_sigma, t_sigma, steps=newton_steps)
            else:
                var = (e_hit * (z - zs) ** 2).sum() / e_hit.sum()
                t_sigma = 0.5 * torch.log(var.clamp(min=1e-12))
        if float(e_short.sum()) > 0:
            if exact_m_step:
                sel = cont & (e_short > 1e-12)
                es, zsh, top = e_short[sel], z[sel], zs[sel].clamp(min=_SHORT_FLOOR)

                def f_lambda(t):  # sum e_short log p_short, p_short truncated to [0, z*]
                    lam = t.exp()
                    return (es * (t - lam * zsh - _log1mexp(-lam * top))).sum()
                t_lambda = _maximise_1d(f_lambda, t_lambda, steps=newton_steps)
            else:
                t_lambda = torch.log(e_short.sum() / (e_short * z).sum().clamp(min=1e-12))
    w = lw.exp().tolist()
    out = dict(zip(_COMPONENTS, w))
    out.update(sigma_hit=float(t_sigma.exp()), lambda_short=float(t_lambda.exp()), log_likelihood=ll,
               iterations=it, converged=converged)
    return out
