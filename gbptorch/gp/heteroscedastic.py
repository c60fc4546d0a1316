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
at the same ``B`` inputs (the GBP's ``N`` local models, ``S`` casts at ``B`` beam angles). The
replicates are reduced exactly to their means with noise :math:`r_i / S` (Binois, Gramacy,
Ludkovski 2018): a batch ``(N,)`` GPyTorch ``ExactGP`` of ``B`` points each, plus the term
(:func:`gbptorch.gp.batched.replicate_log_likelihood_correction`) that makes the objective the
full ``N S B``-point marginal likelihood. The empirical log-noise is the same closed form,
averaged over the replicates: :math:`z_i = \log(\mathrm{mean}_s (t_{si} - \mu_i)^2 + \sigma_i^2)`.
This form optimises the GPyTorch modules it is given *in place* (the model's own modules), while
:meth:`~MostLikelyHeteroscedasticGP.fit` (one data set, each point its own noise, ``O(n^3)``)
works on copies and keeps the fitted GPs.

Fitting is deterministic (L-BFGS, or Adam when asked for, from data-driven initial values); no
random numbers are drawn. A non-finite objective or gradient raises ``FloatingPointError`` naming
the GP being fitted: the fit never switches optimiser on its own.
"""

from __future__ import annotations

import copy
import math
import warnings
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood, GaussianLikelihood
from gpytorch.means import ConstantMean
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.utils.warnings import GPInputWarning
from torch import Tensor

from gbptorch.gp.batched import replicate_log_likelihood_correction
from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel

__all__ = ["ConstantMeanExactGP", "MostLikelyHeteroscedasticGP", "fit_exact_gp", "exact_log_marginal_likelihood",
           "ReplicateFitRecord", "lbfgs"]


#: -E log(0.5 (chi2_1 + 1)): makes the true noise the fixed point of the "target" iteration
LOG_BIAS_TARGET = 0.1596940007160067
#: -E log(0.5 chi2_1) = log 2 + gamma + log 2 (the log-chi-square bias of the "latent" estimate)
LOG_BIAS_LATENT = 1.9635100260214235


class ConstantMeanExactGP(gpytorch.models.ExactGP):
    """Exact GP with a constant mean and the given covariance module.

    Args:
        train_x: An ``n x d`` tensor of inputs (angles).
        train_y: An ``n`` tensor of targets.
        likelihood: A GPyTorch Gaussian likelihood (homoscedastic or fixed-noise).
        covar_module: The covariance module, e.g. ``ScaleKernel(AngularMaternKernel())``.
    """

    def __init__(self, train_x: Tensor, train_y: Tensor, likelihood, covar_module: Kernel):
        super().__init__(train_x, train_y, likelihood)
        self.mean_module = ConstantMean()
        self.covar_module = covar_module

    def forward(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _settings(max_cholesky_size: int) -> ExitStack:
    stack = ExitStack()
    stack.enter_context(gpytorch.settings.max_cholesky_size(max_cholesky_size))
    stack.enter_context(gpytorch.settings.fast_pred_var(False))
    stack.enter_context(gpytorch.settings.fast_computations(False, False, False))
    stack.enter_context(warnings.catch_warnings())
    warnings.simplefilter("ignore", GPInputWarning)  # eval at the training inputs is intended
    return stack


def exact_log_marginal_likelihood(model: ConstantMeanExactGP) -> float:
    """Total log marginal likelihood ``log p(y | X, theta)`` in nats (not divided by n)."""
    model.train()
    with torch.no_grad():
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        out = mll(model(*model.train_inputs), model.train_targets)
    return out.item() * model.train_targets.shape[-1]


def fit_exact_gp(
    model: ConstantMeanExactGP,
    *,
    optimizer: str = "lbfgs",
    max_steps: int = 200,
    lr: float = 0.05,
    max_cholesky_size: int = 10_000,
    what: str = "the GP",
) -> float:
    """Maximise the exact marginal likelihood of ``model`` in place; returns it (total nats).

    Args:
        model: the GP; its trainable parameters are optimised.
        optimizer: ``"lbfgs"`` (:func:`lbfgs`: ``torch.optim.LBFGS`` with strong-Wolfe line
            search) or ``"adam"`` (``torch.optim.Adam``, ``max_steps`` steps at rate ``lr``).
            Either raises ``FloatingPointError`` when the objective or its gradient becomes
            non-finite; neither switches to the other.
        max_steps: L-BFGS iterations or Adam steps.
        lr: Adam learning rate.
        max_cholesky_size: use Cholesky (not CG) up to this many points.
        what: the name of the GP in error messages.

    Raises:
        FloatingPointError: non-finite objective or gradient (the message names ``what`` and
            the value). A covariance that is not positive definite raises linear_operator's
            ``NotPSDError``.
    """
    if optimizer not in ("lbfgs", "adam"):
        raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
    with _settings(max_cholesky_size):
        model.train()
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        params = [p for p in model.parameters() if p.requires_grad]
        x, y = model.train_inputs, model.train_targets

        def loss_fn() -> Tensor:
            return -mll(model(*x), y)

        if optimizer == "lbfgs":
            final = lbfgs(params, loss_fn, max_steps, what=what, tolerance_grad=1e-9, tolerance_change=1e-12,
                          history_size=20, max_cholesky_size=max_cholesky_size)
            return -final * y.shape[-1]
        opt = torch.optim.Adam(params, lr=lr)
        for step in range(max_steps):
            opt.zero_grad()
            loss = loss_fn()
            _check_finite(loss, params, what, "Adam", step + 1)
            loss.backward()
            _check_finite(loss, params, what, "Adam", step + 1, grad=True)
            opt.step()
        out = exact_log_marginal_likelihood(model)
        if not math.isfinite(out):
            raise FloatingPointError(f"Adam fit of {what}: non-finite log marginal likelihood {out} after "
                                     f"{max_steps} steps")
        return out


def _constraint_range(module, name: str) -> tuple[float, float]:
    """``(lower, upper)`` of a module's ``raw_<name>`` constraint (strictly inside), or +-inf."""
    c = getattr(module, f"raw_{name}_constraint", None)
    if c is None:
        return -math.inf, math.inf
    lo, hi = float(c.lower_bound), float(c.upper_bound)
    span = hi - lo if math.isfinite(hi - lo) else 1.0
    return lo + 1e-6 * span, hi - 1e-6 * span


def _hyper(module: Kernel) -> dict[str, Any]:
    """Plain-float lengthscale / outputscale of a (ScaleKernel-wrapped) kernel."""

    def fl(t: Tensor):
        t = t.detach().reshape(-1).cpu()
        return t.item() if t.numel() == 1 else t.tolist()

    out: dict[str, Any] = {"outputscale": 1.0}
    base = module
    if isinstance(module, ScaleKernel):
        out["outputscale"] = fl(module.outputscale)
        base = module.base_kernel
    out["lengthscale"] = fl(base.lengthscale) if getattr(base, "has_lengthscale", False) else None
    out["kernel"] = type(base).__name__
    for attr in ("nu", "distance"):
        if hasattr(base, attr):
            out[attr] = getattr(base, attr)
    return out


@dataclass
class FitRecord:
    """One iteration of the alternating fit."""

    iteration: int  # 0 = homoscedastic GP
    log_marginal_likelihood: float  # total nats of the range GP, log p(y | X, noise)
    accepted: bool  # improved on the best so far by more than the tolerance (iteration 0: True)
    mean_log_noise: float  # mean of log noise variance at the training inputs
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class ReplicateFitRecord:
    """One step of :meth:`MostLikelyHeteroscedasticGP.fit_replicates`."""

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


def _check_finite(loss: Tensor, params, what: str, method: str, evaluation: int, grad: bool = False) -> None:
    """Raise ``FloatingPointError`` naming ``what`` when ``loss`` (or, with ``grad``, the
    gradient of a parameter) is not finite."""
    value = float(loss.detach())
    if not grad:
        if not math.isfinite(value):
            raise FloatingPointError(f"{method} fit of {what}: non-finite objective {value} at evaluation "
                                     f"{evaluation}; check the data (NaN, all equal) and the initial values")
        return
    grads = [p.grad for p in params if p.grad is not None]
    if not grads or bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()):
        return
    for i, p in enumerate(params):
        if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
            raise FloatingPointError(f"{method} fit of {what}: non-finite gradient of parameter {i} "
                                     f"(shape {tuple(p.shape)}) at evaluation {evaluation}, objective {value}")


def lbfgs(params, loss_fn, max_iter: int, *, what: str = "the objective", tolerance_grad: float = 1e-7,
          tolerance_change: float = 1e-10, history_size: int = 100, max_cholesky_size: int = 100_000) -> float:
    """Minimise ``loss_fn()`` over ``params`` with strong-Wolfe L-BFGS; returns the final loss.

    The one L-BFGS driver of the GP fits (:func:`fit_exact_gp`,
    :meth:`MostLikelyHeteroscedasticGP.fit_replicates`, the GBP's range offset).
    ``torch.optim.LBFGS(lr=1, max_iter=max_iter, line_search_fn="strong_wolfe")`` with the given
    tolerances and history, under Cholesky solves up to ``max_cholesky_size`` points.

    Raises:
        FloatingPointError: the loss (at any evaluation, line search included, or at the end) or
            a parameter's gradient is not finite; the message names ``what`` and the value. There
            is no fallback to another optimiser: the caller decides what a broken fit means.

    Example:
        >>> import torch
        >>> w = torch.zeros(2, dtype=torch.float64, requires_grad=True)
        >>> round(lbfgs([w], lambda: ((w - 3.0) ** 2).sum(), 50), 12)
        0.0
        >>> lbfgs([w], lambda: torch.log(w - 10.0).sum(), 5, what="a log")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FloatingPointError: L-BFGS fit of a log: non-finite objective nan at evaluation 1; ...
    """
    params = list(params)
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe",
                            tolerance_grad=tolerance_grad, tolerance_change=tolerance_change,
                            history_size=history_size)
    evaluations = 0

    def closure():
        nonlocal evaluations
        evaluations += 1
        opt.zero_grad()
        loss = loss_fn()
        _check_finite(loss, params, what, "L-BFGS", evaluations)
        loss.backward()
        _check_finite(loss, params, what, "L-BFGS", evaluations, grad=True)
        return loss

    with _settings(max_cholesky_size):
        opt.step(closure)
        with torch.no_grad():
            final = loss_fn()
        _check_finite(final, params, what, "L-BFGS", evaluations + 1)
        return float(final)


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
            :func:`fit_exact_gp`: ``"lbfgs"`` or ``"adam"``; a non-finite objective raises
            ``FloatingPointError``). :meth:`fit_replicates` always uses :func:`lbfgs` with
            ``max_steps`` iterations.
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
        if noise_targets not in ("mlhgp", "replicate"):
            raise ValueError(f"noise_targets must be 'mlhgp' or 'replicate', got {noise_targets!r}")
        if mean != "empirical":
            raise ValueError(f"mean must be 'empirical', got {mean!r}")
        x = self._prep_x(x)
        y = torch.as_tensor(y, device=x.device).to(self.dtype)
        if y.dim() != 3 or y.shape[-1] != x.shape[0]:
            raise ValueError(f"y must be (N, S, B) with B = {x.shape[0]} inputs, got {tuple(y.shape)}")
        n, s, b = y.shape
        if s < 2:
            raise ValueError("fit_replicates needs S >= 2 replicates to estimate the noise")
        if not bool(torch.isfinite(y).all()):
            raise ValueError("y must be finite (cast ranges: check the caster and max range)")
        dt = self.dtype
        xb = x[None].expand(n, b, x.shape[-1])
        rbar = y.mean(1)
        m = rbar.mean(-1)
        yc = rbar - m[:, None]
        npts = n * s * b
        floor_t = torch.tensor(float(floor), dtype=dt, device=x.device)
        kernel, nkernel = self.range_kernel, self.noise_kernel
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

        obj = -lbfgs(list(kernel.parameters()) + list(hom.parameters()), hom_loss, self.max_steps,
                     what="the homoscedastic range GP (replicates)")
        noise_v = (hom.noise.detach().reshape(()) * s).expand(n, b)
        records.append(ReplicateFitRecord("homoscedastic", obj, True, dict(values(), noise=float(noise_v[0, 0]))))

        best: tuple | None = None
        for it in range(max(1, self.max_iter)):
            # (2) empirical log-noise targets at the inputs
            with torch.no_grad(), _settings(self.max_cholesky_size):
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
                  lambda: -noise_likelihood(ngp(xb)).log_prob(z).sum() / (n * b), self.max_steps,
                  what=f"the noise GP (round {it + 1}, replicates)")
            with torch.no_grad(), _settings(self.max_cholesky_size):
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
                         self.max_steps, what=f"the range GP (round {it + 1}, replicates)")
            improved = best is None or obj > best[0] + self.tol * max(1.0, abs(best[0]))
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
        self.replicate_history = records
        return records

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
