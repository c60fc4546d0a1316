"""Exact GPs fitted by their marginal likelihood: the model, the optimisers, the fitted values.

* :class:`ConstantMeanExactGP`: a GPyTorch ``ExactGP`` with a constant mean and any kernel;
* :func:`exact_log_marginal_likelihood` and :func:`fit_exact_gp` (L-BFGS or Adam);
* :func:`lbfgs`: the one L-BFGS driver of the GP fits (strong-Wolfe line search, Cholesky
  solves), with :func:`_check_finite` guarding every evaluation;
* ``_settings``: the GPyTorch settings of every fit and prediction (Cholesky up to a size, no
  fast predictive variances), ``_hyper``: a kernel's fitted values as plain floats.

Fitting is deterministic (L-BFGS, or Adam when asked for, from data-driven initial values); no
random numbers are drawn. A non-finite objective or gradient raises ``FloatingPointError`` naming
the GP being fitted: the fit never switches optimiser on its own.
"""

from __future__ import annotations

import math
import warnings
from contextlib import ExitStack
from typing import Any

import gpytorch
import torch
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.means import ConstantMean
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.utils.warnings import GPInputWarning
from torch import Tensor
from linear_operator.utils.errors import NanError

__all__ = ["ConstantMeanExactGP", "exact_log_marginal_likelihood", "fit_exact_gp", "lbfgs"]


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
    :meth:`~gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit_replicates`, the GBP's range offset).
    ``torch.optim.LBFGS(lr=1, max_iter=max_iter, line_search_fn="strong_wolfe")`` with the given
    tolerances and history, under Cholesky solves up to ``max_cholesky_size`` points.

    Raises:
        FloatingPointError: the loss (at any evaluation, line search included, or at the end) or
            a parameter's gradient is not finite, or the covariance at a line-search point is NaN;
            the message names ``what`` and the value. There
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
        try:
            loss = loss_fn()
        except NanError as err:
            raise FloatingPointError(f"L-BFGS fit of {what}: non-finite covariance at evaluation {evaluations} "
                                     f"(the line search stepped to non-finite hyper-parameters): {err}") from err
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
