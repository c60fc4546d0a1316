r"""The replicate form of the most likely heteroscedastic GP
(:meth:`gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit_replicates`).

Replicated inputs (what the GBP's fit uses): ``N`` independent data sets that *share* the
hyper-parameters, each with ``S`` replicates at the same ``B`` inputs (the GBP's ``N`` local
models, ``S`` casts at ``B`` beam angles). The replicates are reduced exactly to their means with
noise :math:`r_i / S` (Binois, Gramacy, Ludkovski 2018): a batch ``(N,)`` GPyTorch ``ExactGP`` of
``B`` points each, plus the term
(:func:`gbptorch.gp.batched.replicate_log_likelihood_correction`) that makes the objective the
full ``N S B``-point marginal likelihood. The empirical log-noise is the same closed form,
averaged over the replicates: :math:`z_i = \log(\mathrm{mean}_s (t_{si} - \mu_i)^2 + \sigma_i^2)`.
This form optimises the GPyTorch modules it is given *in place* (the model's own modules), while
:meth:`~gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit` (one data set, each point
its own noise, ``O(n^3)``) works on copies and keeps the fitted GPs.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood, GaussianLikelihood
from torch import Tensor

from gbptorch.gp.batched import replicate_log_likelihood_correction
from gbptorch.gp.optimize import _hyper, _settings, lbfgs

__all__ = ["ReplicateFitRecord", "fit_replicates"]


@dataclass
class ReplicateFitRecord:
    """One step of :meth:`~gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit_replicates`."""

    step: str  # "homoscedastic" or "heteroscedastic <k>"
    objective: float  # full-data log marginal likelihood per point (nats)
    accepted: bool
    values: dict[str, float] = field(default_factory=dict)


class _SharedBatchGP(gpytorch.models.ExactGP):
    """Batch ``(N,)`` ExactGP whose mean and kernel have no batch shape (shared hyper-parameters)."""

    def __init__(self, x: Tensor, y: Tensor, likelihood, mean, kernel) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = mean
        self.covar_module = kernel

    def forward(self, x: Tensor):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _constraint_range(module, name: str) -> tuple[float, float]:
    """``(lower, upper)`` of a module's ``raw_<name>`` constraint (strictly inside), or +-inf."""
    c = getattr(module, f"raw_{name}_constraint", None)
    if c is None:
        return -math.inf, math.inf
    lo, hi = float(c.lower_bound), float(c.upper_bound)
    span = hi - lo if math.isfinite(hi - lo) else 1.0
    return lo + 1e-6 * span, hi - 1e-6 * span


def fit_replicates(
    model: Any,
    x: Tensor,
    y: Tensor,
    noise_mean: gpytorch.means.ConstantMean,
    noise_likelihood: GaussianLikelihood,
    *,
    noise_targets: str = "mlhgp",
    floor: float = 0.0,
    mean: str = "empirical",
) -> list[ReplicateFitRecord]:
    """:meth:`MostLikelyHeteroscedasticGP.fit_replicates
    <gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit_replicates>` of ``model`` (its
    range and noise kernels, its settings): the records, also in ``model.replicate_history``."""
    if noise_targets not in ("mlhgp", "replicate"):
        raise ValueError(f"noise_targets must be 'mlhgp' or 'replicate', got {noise_targets!r}")
    if mean != "empirical":
        raise ValueError(f"mean must be 'empirical', got {mean!r}")
    x = model._prep_x(x)
    y = torch.as_tensor(y, device=x.device).to(model.dtype)
    if y.dim() != 3 or y.shape[-1] != x.shape[0]:
        raise ValueError(f"y must be (N, S, B) with B = {x.shape[0]} inputs, got {tuple(y.shape)}")
    n, s, b = y.shape
    if s < 2:
        raise ValueError("fit_replicates needs S >= 2 replicates to estimate the noise")
    if not bool(torch.isfinite(y).all()):
        raise ValueError("y must be finite (cast ranges: check the caster and max range)")
    dt = model.dtype
    xb = x[None].expand(n, b, x.shape[-1])
    rbar = y.mean(1)
    m = rbar.mean(-1)
    yc = rbar - m[:, None]
    npts = n * s * b
    floor_t = torch.tensor(float(floor), dtype=dt, device=x.device)
    kernel, nkernel = model.range_kernel, model.noise_kernel
    records: list[ReplicateFitRecord] = []

    def values() -> dict[str, float]:
        out = {"range_" + k: v for k, v in _hyper(kernel).items() if isinstance(v, float)}
        out.update({"noise_" + k: v for k, v in _hyper(nkernel).items() if isinstance(v, float)})
        out["noise_mean"] = float(noise_mean.constant.detach())
        out["noise_noise"] = float(noise_likelihood.noise.detach())
        return out

    # (1) homoscedastic range GP: one noise c per replicate, reduced noise c / S
    hom = GaussianLikelihood(noise_constraint=GreaterThan(1e-10)).to(device=x.device, dtype=dt)
    hom.noise = torch.tensor(float(y.var(dim=1).mean().clamp_min(1e-8)) / s, dtype=dt)
    gp = _SharedBatchGP(xb, yc, hom, gpytorch.means.ZeroMean(), kernel).to(dt)
    gp.train()

    def hom_loss():
        c = hom.noise.reshape(()) * s
        ll = hom(gp(xb)).log_prob(yc).sum() + replicate_log_likelihood_correction(y, c.expand(n, b)).sum()
        return -ll / npts

    obj = -lbfgs(list(kernel.parameters()) + list(hom.parameters()), hom_loss, model.max_steps,
                 what="the homoscedastic range GP (replicates)")
    noise_v = (hom.noise.detach().reshape(()) * s).expand(n, b)
    records.append(ReplicateFitRecord("homoscedastic", obj, True, dict(values(), noise=float(noise_v[0, 0]))))

    best: tuple | None = None
    for it in range(max(1, model.max_iter)):
        # (2) empirical log-noise targets at the inputs
        with torch.no_grad(), _settings(model.max_cholesky_size):
            if noise_targets == "mlhgp":
                k = kernel(x).to_dense()
                lower = torch.linalg.cholesky(k + torch.diag_embed(noise_v / s))
                alpha = torch.cholesky_solve(yc[..., None], lower)[..., 0]
                mu = m[:, None] + alpha @ k  # latent posterior mean (K symmetric)
                w = torch.linalg.solve_triangular(lower, k.expand(n, b, b), upper=False)
                var_f = (k.diagonal() - w.square().sum(-2)).clamp_min(0.0)
                z = torch.log((y - mu[:, None, :]).square().mean(1) + var_f + floor_t)
            else:
                z = torch.log(y.var(dim=1) + floor_t)
        # (3) noise GP on z (warm-started from the modules' current values)
        if it == 0:
            with torch.no_grad():
                noise_mean.constant = z.mean().clamp(*_constraint_range(noise_mean, "constant"))
        ngp = _SharedBatchGP(xb, z, noise_likelihood, noise_mean, nkernel).to(dt)
        ngp.train()
        lbfgs(list(noise_mean.parameters()) + list(nkernel.parameters()) + list(noise_likelihood.parameters()),
              lambda: -noise_likelihood(ngp(xb)).log_prob(z).sum() / (n * b), model.max_steps,
              what=f"the noise GP (round {it + 1}, replicates)")
        with torch.no_grad(), _settings(model.max_cholesky_size):
            kg = nkernel(x).to_dense()
            a = kg + noise_likelihood.noise.reshape(()) * torch.eye(b, dtype=dt, device=x.device)
            c_g = torch.linalg.cholesky(a)
            mg = noise_mean.constant.reshape(())
            g = mg + torch.cholesky_solve((z - mg).mT, c_g).mT @ kg
            v = torch.exp(g)
        # (4) range GP with the noise fixed
        het = FixedNoiseGaussianLikelihood(noise=v / s).to(device=x.device, dtype=dt)
        rgp = _SharedBatchGP(xb, yc, het, gpytorch.means.ZeroMean(), kernel).to(dt)
        rgp.train()
        corr = replicate_log_likelihood_correction(y, v).sum()
        obj = -lbfgs(list(kernel.parameters()), lambda: -(het(rgp(xb)).log_prob(yc).sum() + corr) / npts,
                     model.max_steps, what=f"the range GP (round {it + 1}, replicates)")
        improved = best is None or obj > best[0] + model.tol * max(1.0, abs(best[0]))
        records.append(ReplicateFitRecord(f"heteroscedastic {it + 1}", obj, improved, values()))
        if best is None or obj > best[0]:
            best = (obj, copy.deepcopy(kernel.state_dict()), copy.deepcopy(nkernel.state_dict()),
                    copy.deepcopy(noise_mean.state_dict()), copy.deepcopy(noise_likelihood.state_dict()))
        noise_v = v
        if not improved:
            break
    kernel.load_state_dict(best[1])
    nkernel.load_state_dict(best[2])
    noise_mean.load_state_dict(best[3])
    noise_likelihood.load_state_dict(best[4])
    model.replicate_history = records
    return records
