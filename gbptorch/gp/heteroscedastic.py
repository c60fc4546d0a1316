r"""Most likely heteroscedastic GP (Kersting, Plagemann, Pfaff, Burgard, ICML 2007).

Model (design notes §4.5): targets :math:`t_i = f(x_i) + \varepsilon_i` with
:math:`f \sim GP(m, k)` and input-dependent noise :math:`\varepsilon_i \sim N(0, r(x_i))`,
:math:`\log r \sim GP(m_g, k_g)` (the *noise GP*). Exact inference is intractable; the most likely
heteroscedastic GP replaces the noise process by its most likely values and alternates:

1. fit a homoscedastic GP :math:`G_1` (noise :math:`\sigma_n^2`) by maximising the exact
   marginal likelihood;
2. empirical log noise at the training inputs,
   :math:`z_i = \log\big(\tfrac12[(t_i - \mu_i)^2 + \sigma_i^2]\big)`, the closed form (infinitely
   many samples) of the paper's estimate :math:`\tfrac1s \sum_j \tfrac12 (t_i - t_i^j)^2` with
   :math:`t_i^j \sim N(\mu_i, \sigma_i^2)` the current GP's predictive distribution at
   :math:`x_i`;
3. fit the noise GP :math:`G_2` (homoscedastic GP on :math:`z`) by marginal likelihood;
4. refit the range GP :math:`G_3` with the noise fixed to :math:`r_i = \exp(g_i)`, :math:`g` the
   noise GP's posterior mean at the training inputs; set :math:`G_1 = G_3` and repeat while the
   range GP's log marginal likelihood :math:`\log p(t \mid X, r)` improves; the best iterate is
   kept.

What :math:`\sigma_i^2` is (``residual_variance``): the paper samples :math:`t_i^j` from the
*predictive distribution of the targets*, so by default :math:`\sigma_i^2 = \mathrm{var}[f(x_i)]
+ r_i` (``"target"``). Then :math:`E[\tfrac12((t_i - \mu_i)^2 + \sigma_i^2)] = r_i` exactly for a
well-specified GP (at a training point :math:`E(t_i - \mu_i)^2 = r_i - \mathrm{var} f(x_i)`), and the
:math:`\sigma_i^2 \ge r_i` floor keeps the bias of the logarithm small,
:math:`E \log \tfrac12(\chi^2_1 + 1) \approx -0.06`. With the latent variance only (``"latent"``,
:math:`\sigma_i^2 = \mathrm{var}[f(x_i)]`) the log noise is biased low by about
:math:`\log 2 + E\log\chi^2_1 \approx -1.96` nats (noise variance about 7x too small) wherever the
posterior of f is tight; it is offered for comparison only.

Pitfalls avoided: GPyTorch's ``HeteroskedasticNoise`` maps the noise GP through softplus, not
exp, so it is not used; ``FixedNoiseGaussianLikelihood`` silently reuses the *training* noise for
a test set of the same size (and adds no noise for another size) unless ``noise=`` is passed, so
every prediction here passes the noise GP's variance at the test inputs explicitly.

Replicated inputs (:meth:`MostLikelyHeteroscedasticGP.fit_replicates`, what the GBP's fit
uses): ``N`` independent data sets that *share* the hyper-parameters, each with ``S`` replicates
at the same ``B`` inputs, reduced exactly to their means (:mod:`gbptorch.gp.replicates`).

The exact GPs, the marginal-likelihood fits and the L-BFGS driver are in
:mod:`gbptorch.gp.optimize`; fitting is deterministic, and a non-finite objective or gradient
raises ``FloatingPointError`` naming the GP being fitted.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood, GaussianLikelihood
from torch import Tensor

from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel
from gbptorch.gp.optimize import (
    ConstantMeanExactGP,
    _hyper,
    _settings,
    exact_log_marginal_likelihood,
    fit_exact_gp,
    lbfgs,
)
from gbptorch.gp.replicates import ReplicateFitRecord, fit_replicates

__all__ = ["ConstantMeanExactGP", "MostLikelyHeteroscedasticGP", "fit_exact_gp", "exact_log_marginal_likelihood",
           "ReplicateFitRecord", "lbfgs"]


#: -E log(0.5 (chi2_1 + 1)): makes the true noise the fixed point of the "target" iteration
LOG_BIAS_TARGET = 0.1596940007160067
#: -E log(0.5 chi2_1) = log 2 + gamma + log 2 (the log-chi-square bias of the "latent" estimate)
LOG_BIAS_LATENT = 1.9635100260214235


@dataclass
class FitRecord:
    """One iteration of the alternating fit."""

    iteration: int  # 0 = homoscedastic GP
    log_marginal_likelihood: float  # total nats of the range GP, log p(y | X, noise)
    accepted: bool  # improved on the best so far by more than the tolerance (iteration 0: True)
    mean_log_noise: float  # mean of log noise variance at the training inputs
    extra: dict[str, Any] = field(default_factory=dict)


class MostLikelyHeteroscedasticGP:
    r"""Most likely heteroscedastic GP regression, fitted by the alternating scheme (module doc).

    Args:
        range_kernel: covariance of the range process; default
            ``ScaleKernel(AngularMaternKernel(nu=2.5))`` (chordal distance). Any GPyTorch kernel.
        noise_kernel: covariance of the log-noise process; default
            ``ScaleKernel(AngularRBFKernel())``.
        residual_variance: ``"target"`` (default, the paper's estimate) or ``"latent"``.
        debias: add ``-E log`` of the estimator's chi-square factor to ``z`` (0.160 nats for
            ``"target"``, 1.964 for ``"latent"``). Off by default (the paper's estimate): without
            it the iteration's fixed point (neglecting var f) lies at about 0.66 x the true noise
            variance (``c = exp(E log(0.5 (chi2_1 + c)))``), though the marginal-likelihood stop
            usually ends the loop before it gets there. With it the fits took about twice as many
            iterations in our tests.
        max_iter: maximal number of heteroscedastic iterations (steps 2-4). Starting from the
            homoscedastic noise the log-noise error roughly halves per iteration (the
            ``sigma_i^2`` term carries the previous noise), so a 100x noise contrast takes about
            ten iterations. Iteration 1 is always kept as the first heteroscedastic candidate;
            ``history[0]`` holds the homoscedastic GP's log marginal likelihood for comparison.
        tol: minimal improvement of the log marginal likelihood, in nats per training point, for
            an iteration to count as better; the loop stops at the first that is not.
        optimizer, max_steps, lr: marginal-likelihood optimiser of :meth:`fit` (see
            :func:`~gbptorch.gp.optimize.fit_exact_gp`: ``"lbfgs"`` or ``"adam"``; a non-finite
            objective raises ``FloatingPointError``). :meth:`fit_replicates` always uses
            :func:`~gbptorch.gp.optimize.lbfgs` with ``max_steps`` iterations.
        init: initial values, keys ``range_lengthscale`` (default 0.3 rad),
            ``noise_lengthscale`` (1.0 rad); outputscales, means and noises start from the data.
        noise_floor: added inside the logarithm of the empirical noise.
        dtype: floating point type of all GP computations (default float64).
        max_cholesky_size: Cholesky instead of GPyTorch's iterative solvers up to this size.

    Example:
        Noise std 0.05 for negative angles and 0.55 for positive ones:

        >>> import math, torch
        >>> from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.rand(150, 1, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
        >>> std = 0.05 + 0.5 * (x[:, 0] > 0)
        >>> y = torch.sin(x[:, 0]) + std * torch.randn(150, generator=g, dtype=torch.float64)
        >>> gp = MostLikelyHeteroscedasticGP(max_iter=8).fit(x, y)
        >>> test = torch.tensor([[-1.5], [1.5]], dtype=torch.float64)
        >>> mean, var_f, var_noise = gp.predict(test)  # total predictive variance: var_f + var_noise
        >>> mean.round(decimals=1)
        tensor([-1.,  1.], dtype=torch.float64)
        >>> bool(var_noise[1] > 10 * var_noise[0])  # the noisy side is recognised
        True
        >>> sorted(gp.hyperparameters())[:3]
        ['homoscedastic_noise', 'log_marginal_likelihood', 'n_iter']
    """

    def __init__(
        self,
        range_kernel: Kernel | None = None,
        noise_kernel: Kernel | None = None,
        *,
        residual_variance: str = "target",
        debias: bool = False,
        max_iter: int = 20,
        tol: float = 1e-4,
        optimizer: str = "lbfgs",
        max_steps: int = 200,
        lr: float = 0.05,
        init: dict[str, float] | None = None,
        noise_floor: float = 1e-12,
        dtype: torch.dtype = torch.float64,
        max_cholesky_size: int = 10_000,
    ):
        if residual_variance not in ("target", "latent"):
            raise ValueError(f"residual_variance must be 'target' or 'latent', got {residual_variance!r}")
        if optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
        self.range_kernel = range_kernel if range_kernel is not None else ScaleKernel(AngularMaternKernel(nu=2.5))
        self.noise_kernel = noise_kernel if noise_kernel is not None else ScaleKernel(AngularRBFKernel())
        self.residual_variance = residual_variance
        self.debias = bool(debias)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.optimizer = optimizer
        self.max_steps = int(max_steps)
        self.lr = float(lr)
        self.init = {"range_lengthscale": 0.3, "noise_lengthscale": 1.0, **(init or {})}
        self.noise_floor = float(noise_floor)
        self.dtype = dtype
        self.max_cholesky_size = int(max_cholesky_size)
        self.range_gp: ConstantMeanExactGP | None = None
        self.noise_gp: ConstantMeanExactGP | None = None
        self.homoscedastic_gp: ConstantMeanExactGP | None = None
        self.history: list[FitRecord] = []
        self.z_: Tensor | None = None  # empirical log noise the kept noise GP was fitted to
        self.replicate_history: list[ReplicateFitRecord] = []
        self._best_mll = float("nan")

    # ----------------------------------------------------------------------------------------
    def _prep_x(self, x: Tensor) -> Tensor:
        x = torch.as_tensor(x)
        if x.dim() == 1:
            x = x.unsqueeze(-1)
        if x.dim() != 2:
            raise ValueError(f"x must be (n,) or (n, d), got shape {tuple(x.shape)}")
        return x.to(self.dtype)

    @staticmethod
    def _set_lengthscale(kernel: Kernel, value: float) -> None:
        base = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
        if getattr(base, "has_lengthscale", False):
            base.lengthscale = torch.full_like(base.lengthscale, value)

    def _new_gp(self, x, y, likelihood, kernel, mean: float) -> ConstantMeanExactGP:
        gp = ConstantMeanExactGP(x, y, likelihood, kernel).to(device=x.device, dtype=self.dtype)
        gp.mean_module.constant.data.fill_(mean)
        return gp

    def _empirical_log_noise(self, gp: ConstantMeanExactGP, x: Tensor, y: Tensor, noise: Tensor) -> Tensor:
        with _settings(self.max_cholesky_size), torch.no_grad():
            gp.eval()
            post = gp(x)
            s2 = post.variance
            if self.residual_variance == "target":
                s2 = s2 + noise
        z = torch.log(0.5 * ((y - post.mean).square() + s2) + self.noise_floor)
        if self.debias:
            z = z + (LOG_BIAS_TARGET if self.residual_variance == "target" else LOG_BIAS_LATENT)
        return z

    def _noise_mean_at(self, noise_gp: ConstantMeanExactGP, x: Tensor) -> Tensor:
        with _settings(self.max_cholesky_size), torch.no_grad():
            noise_gp.eval()
            return noise_gp(x).mean

    # ----------------------------------------------------------------------------------------
    def fit(self, x: Tensor, y: Tensor) -> MostLikelyHeteroscedasticGP:
        """Fit by the alternating scheme.

        Args:
            x: An ``n x d`` (or ``n``) tensor of inputs (beam angles, radians); replicated
                inputs allowed.
            y: An ``n`` tensor of targets (ranges).

        Returns:
            ``self``; see :attr:`history` for the log marginal likelihood of every iteration.
        """
        x = self._prep_x(x)
        y = torch.as_tensor(y, device=x.device).to(self.dtype).reshape(-1)
        if y.shape[0] != x.shape[0]:
            raise ValueError(f"x has {x.shape[0]} points but y has {y.shape[0]}")
        if y.shape[0] < 3:
            raise ValueError("need at least 3 training points")
        if not torch.isfinite(y).all() or not torch.isfinite(x).all():
            raise ValueError("x and y must be finite (mask invalid beams before fitting)")
        n = y.shape[0]
        fit_kw = dict(optimizer=self.optimizer, max_steps=self.max_steps, lr=self.lr,
                      max_cholesky_size=self.max_cholesky_size)
        y_var = y.var().clamp_min(1e-12).item()

        # (1) homoscedastic GP
        kern = copy.deepcopy(self.range_kernel)
        self._set_lengthscale(kern, self.init["range_lengthscale"])
        if isinstance(kern, ScaleKernel):
            kern.outputscale = y_var
        lik = GaussianLikelihood(noise_constraint=GreaterThan(1e-10))
        lik.noise = 0.25 * y_var
        homo = self._new_gp(x, y, lik, kern, y.mean().item())
        mll0 = fit_exact_gp(homo, what="the homoscedastic range GP", **fit_kw)
        self.homoscedastic_gp = homo
        noise = homo.likelihood.noise.detach().expand(n)
        self.history = [FitRecord(0, mll0, True, math.log(noise[0].item()))]

        current, best_mll = homo, -math.inf
        best: tuple | None = None
        noise_gp = None
        for it in range(1, self.max_iter + 1):
            # (2) empirical log noise at the training inputs
            z = self._empirical_log_noise(current, x, y, noise)
            # (3) noise GP on z (warm-started from the previous iterate)
            if noise_gp is None:
                nk = copy.deepcopy(self.noise_kernel)
                self._set_lengthscale(nk, self.init["noise_lengthscale"])
                z_var = z.var().clamp_min(1e-6).item()
                if isinstance(nk, ScaleKernel):
                    nk.outputscale = 0.5 * z_var
                nlik = GaussianLikelihood(noise_constraint=GreaterThan(1e-6))
                nlik.noise = 0.5 * z_var
                noise_gp = self._new_gp(x, z, nlik, nk, z.mean().item())
            else:
                noise_gp = copy.deepcopy(noise_gp)
                noise_gp.set_train_data(x, z, strict=False)
            fit_exact_gp(noise_gp, what=f"the noise GP (iteration {it})", **fit_kw)
            g = self._noise_mean_at(noise_gp, x)
            new_noise = g.exp()
            # (4) range GP with the noise fixed to exp(g)
            flik = FixedNoiseGaussianLikelihood(noise=new_noise, learn_additional_noise=False)
            range_gp = self._new_gp(x, y, flik, copy.deepcopy(current.covar_module),
                                    current.mean_module.constant.item())
            mll = fit_exact_gp(range_gp, what=f"the range GP (iteration {it})", **fit_kw)
            accepted = mll > best_mll + self.tol * n
            self.history.append(FitRecord(it, mll, accepted, g.mean().item()))
            if not accepted:
                break
            best_mll = mll
            best = (range_gp, noise_gp, z)
            current, noise = range_gp, new_noise

        self.range_gp, self.noise_gp, self.z_ = best
        self._best_mll = best_mll
        return self

    # ----------------------------------------------------------------------------------------
    def fit_replicates(
        self,
        x: Tensor,
        y: Tensor,
        noise_mean: gpytorch.means.ConstantMean,
        noise_likelihood: GaussianLikelihood,
        *,
        noise_targets: str = "mlhgp",
        floor: float = 0.0,
        mean: str = "empirical",
    ) -> list[ReplicateFitRecord]:
        r"""Fit shared hyper-parameters to ``N`` replicated data sets, in place (module docstring).

        The range kernel is :attr:`range_kernel` and the noise process is ``noise_mean``,
        :attr:`noise_kernel` and ``noise_likelihood``: these very modules are optimised (pass a
        model's modules to fit the model). The scheme alternates (1) the homoscedastic range GP,
        (2) empirical log-noise targets, (3) the noise GP, (4) the range GP with the noise fixed
        to ``exp(g)``, ``g`` the noise GP's posterior mean, until the full-data log marginal
        likelihood per point improves by less than ``tol`` or ``max_iter`` rounds are done; the
        modules end at the best round.

        Args:
            x: ``(B,)`` or ``(B, d)`` inputs shared by all data sets (beam angles).
            y: ``(N, S, B)`` targets: ``S`` replicates of each of ``N`` data sets.
            noise_mean, noise_likelihood: the noise GP's mean and likelihood modules.
            noise_targets: ``"mlhgp"`` (the closed-form targets above) or ``"replicate"``
                (``log(var_s y + floor)``, the GBP's run-time estimate; one round suffices).
            floor: added inside the logarithm of the targets.
            mean: ``"empirical"``: each data set's constant mean is the average of its replicate
                means over the inputs (the GBP's run-time convention).

        Returns:
            the records of the steps (also in :attr:`replicate_history`).
        """
        return fit_replicates(self, x, y, noise_mean, noise_likelihood, noise_targets=noise_targets, floor=floor,
                              mean=mean)

    # ----------------------------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if self.range_gp is None or self.noise_gp is None:
            raise RuntimeError("MostLikelyHeteroscedasticGP is not fitted; call fit(x, y) first")

    def noise_variance(self, x: Tensor) -> Tensor:
        """Noise variance ``exp(noise GP posterior mean)`` at ``x`` (``n x d`` or ``n``) -> ``n``."""
        self._check_fitted()
        return self._noise_mean_at(self.noise_gp, self._prep_x(x)).exp()

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Predictive mean, latent variance var[f] and noise variance at the test inputs.

        Args:
            x: An ``m x d`` (or ``m``) tensor of test inputs.

        Returns:
            ``(mean, var_f, var_noise)``, each ``m``; the predictive variance of a new target is
            ``var_f + var_noise`` with ``var_noise`` the noise GP's value *at the test inputs*.
        """
        self._check_fitted()
        x = self._prep_x(x)
        var_noise = self.noise_variance(x)
        with _settings(self.max_cholesky_size), torch.no_grad():
            self.range_gp.eval()
            post = self.range_gp(x)
            return post.mean, post.variance.clamp_min(0.0), var_noise

    def predictive_distribution(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        """Joint predictive distribution of new targets at ``x``: ``N(mu, Sigma_f + diag(r(x)))``.

        The test-input noise is passed to ``FixedNoiseGaussianLikelihood`` explicitly (it would
        otherwise reuse the training noise).
        """
        self._check_fitted()
        x = self._prep_x(x)
        var_noise = self.noise_variance(x)
        with _settings(self.max_cholesky_size), torch.no_grad():
            self.range_gp.eval()
            return self.range_gp.likelihood(self.range_gp(x), noise=var_noise)

    def log_marginal_likelihood(self) -> float:
        """Log marginal likelihood (total nats) of the kept range GP, ``log p(y | X, r)``."""
        self._check_fitted()
        with _settings(self.max_cholesky_size):
            return exact_log_marginal_likelihood(self.range_gp)

    def hyperparameters(self) -> dict[str, Any]:
        """Learned global hyper-parameters as plain Python floats (lists for ARD lengthscales).

        Keys: ``range_mean``, ``range_lengthscale``, ``range_outputscale``, ``range_kernel``
        (+ ``range_nu``, ``range_distance`` for angular kernels); ``noise_mean`` (m_g),
        ``noise_lengthscale``, ``noise_outputscale``, ``noise_noise`` (the noise GP's own noise
        variance s_g^2), ``noise_kernel`` (+ ``noise_distance``); ``homoscedastic_noise`` (step 1);
        ``log_marginal_likelihood``; ``n_iter`` (heteroscedastic iterations run).
        """
        self._check_fitted()
        out: dict[str, Any] = {"range_mean": self.range_gp.mean_module.constant.item()}
        out.update({f"range_{k}": v for k, v in _hyper(self.range_gp.covar_module).items()})
        out["noise_mean"] = self.noise_gp.mean_module.constant.item()
        out.update({f"noise_{k}": v for k, v in _hyper(self.noise_gp.covar_module).items()})
        out["noise_noise"] = self.noise_gp.likelihood.noise.item()
        out["homoscedastic_noise"] = self.homoscedastic_gp.likelihood.noise.item()
        out["log_marginal_likelihood"] = self._best_mll
        out["n_iter"] = len(self.history) - 1
        return out
