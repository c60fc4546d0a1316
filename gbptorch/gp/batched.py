r"""Many small Gaussian beam processes at once: the dense batched Cholesky path.

All particles share the beam angles, so every kernel matrix over the angles is one ``B x B``
matrix (from the GPyTorch kernel modules of :mod:`gbptorch.models.gbp.hyper`); only the replicate
means and noise levels differ per particle. This module holds the dense pieces as plain tensor
functions (batched over leading dimensions, differentiable, no Python loop over particles or
beams): the reference of the state-space solver (:mod:`gbptorch.gp.state_space`) and the solver of
the chordal distance. :mod:`gbptorch.models.gbp.density` composes them and
``tests/test_gbp_reference.py`` checks them against GPyTorch ``ExactGP`` models (full ``S x B``
data and the batched reduced data) to 1e-8 relative in float64.

Math (design notes §4.5): with ``S`` replicate scans ``R (..., S, B)`` of the ``B`` angles,

* replicate moments: ``rbar = mean_s R``, ``z = log(var_s R + floor)`` (unbiased variance);
* noise smoothing with the noise GP (SE kernel ``K_g``, mean ``m_g``, noise ``s_g^2``):
  ``g = m_g + W (z - m_g)`` with the fixed smoother ``W = K_g (K_g + s_g^2 I)^{-1}``; ``v = exp(g)``;
* range posterior given the replicate means (exact replicate reduction): with
  ``D = diag(v / S)`` and ``A = K + D``,
  ``mu* = m + K A^{-1} (rbar - m) = rbar - D A^{-1} (rbar - m)`` and
  ``Sigma* = K - K A^{-1} K + diag(v) = D - D A^{-1} D + diag(v)``.
  The second forms (``K A^{-1} = I - D A^{-1}``) need only ``L^{-1} D`` and subtract terms of
  the size of the noise, not of the signal: better conditioned, and one triangular solve
  with a diagonal right-hand side instead of a full ``K``.

Cost per particle: two ``B x B`` Cholesky factorisations, one triangular solve with ``B``
right-hand sides and one ``B x B`` product (about ``(2/3 + 1 + 1) B^3`` flops).

Convention:
    ``angles (B,)`` radians; the kernels are :mod:`gbptorch.gp.kernels`' (one Matérn, one SE,
    one angular distance in the code base).
"""

from __future__ import annotations

import math
import warnings
from typing import Optional

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.errors import NotPSDError
from linear_operator.utils.warnings import NumericalWarning
from torch import Tensor

__all__ = [
    "LowRankSmoother",
    "cholesky_jitter",
    "masked_smooth_log_noise",
    "reduced_posterior",
    "predict_reduced",
    "masked_gaussian_log_prob",
    "sequential_outlier_log_prob",
    "replicate_log_likelihood_correction",
    "NotPositiveDefiniteError",
]

#: relative jitters of :func:`cholesky_jitter` after the plain attempt (``psd_safe_cholesky``'s
#: ``jitter * 10 ** i``, ``i < len``)
_JITTERS = (1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
_LOG_2PI = math.log(2.0 * math.pi)


class NotPositiveDefiniteError(RuntimeError):
    """A covariance matrix stayed non-positive-definite after the jitter escalation."""


class LowRankSmoother:
    r"""The noise GP's smoother ``W = K_g (K_g + s_g^2 I)^{-1}`` at the training angles, applied
    in ``O(B r)`` per particle instead of ``O(B^2)``.

    ``W`` is symmetric with the eigenvectors ``U`` of ``K_g`` and eigenvalues
    ``w_k = lambda_k / (lambda_k + s_g^2)``. The spectrum of a squared-exponential kernel decays
    faster than exponentially, so only ``r`` components have ``w_k > tol`` (about the field of
    view over the lengthscale, independent of ``B``); the others change ``g`` by less than
    ``tol |z - m_g|``. With ``tol = 1e-13`` the result equals the dense smoother to float64
    rounding. When ``2 r >= B`` (no fewer multiply-adds than ``B^2``) the dense ``W`` is kept
    instead (``rank = None``). (The mean is added apart from the product, not in one ``addmm``:
    MKL's ``addmm`` rounds a one-row product differently, and a pose's value must not depend
    on the chunk it is scored in.)

    Args:
        kg: ``(B, B)`` noise-kernel matrix over the beam angles.
        noise: ``s_g^2``.
        tol: eigenvalue cut-off of ``W``.

    Example:
        >>> import torch
        >>> a = torch.linspace(-1.5, 1.5, 361, dtype=torch.float64)
        >>> kg = torch.exp(-0.5 * ((a[:, None] - a[None]) / 0.2) ** 2)
        >>> sm = LowRankSmoother(kg, 0.5)
        >>> sm.rank < 100
        True
        >>> z = torch.randn(4, 361, dtype=torch.float64)
        >>> dense = z @ (kg @ torch.linalg.inv(kg + 0.5 * torch.eye(361, dtype=torch.float64))).T
        >>> bool(torch.allclose(sm.apply(z, 0.0), dense, atol=1e-10))
        True
    """

    def __init__(self, kg: Tensor, noise: Tensor | float, tol: float = 1e-13) -> None:
        b = kg.shape[-1]
        lam, u = torch.linalg.eigh(0.5 * (kg + kg.mT))
        lam = lam.clamp_min(0.0)
        w = lam / (lam + noise)
        keep = w > tol
        r = int(keep.sum())
        if 2 * r < b:
            self.rank: Optional[int] = r
            self.basis = u[:, keep].contiguous()  # (B, r)
            self.weights = w[keep]  # (r,)
            self.dense = None
            self._left = (self.basis * self.weights).contiguous()  # (B, r): U diag(w)
        else:
            self.rank = None
            self.basis = self.weights = None
            self.dense = (u * w) @ u.mT  # (B, B), symmetric

    def apply(self, z: Tensor, mean: Tensor | float) -> Tensor:
        """``g = m_g + W (z - m_g)`` for log-variances ``z (..., B)`` -> ``(..., B)``."""
        return mean + self.product(z - mean)

    def product(self, d: Tensor, out: Optional[Tensor] = None, work: Optional[Tensor] = None) -> Tensor:
        """``W d`` for ``d (N, B)`` (row by row) -> ``(N, B)``, into ``out (N, B)`` when given
        (with ``work (N, r)`` for the low-rank form's intermediate product)."""
        if out is None:
            if self.rank is None:
                return d @ self.dense
            return (d @ self._left) @ self.basis.mT
        if self.rank is None:
            return torch.matmul(d, self.dense, out=out)
        c = torch.matmul(d, self._left, out=work)
        return torch.matmul(c, self.basis.mT, out=out)


def cholesky_jitter(a: Tensor, name: str = "GBP", index_offset: int = 0) -> Tensor:
    """Batched lower Cholesky factor of ``a (..., n, n)`` with relative jitter escalation.

    The factorisation and the jitter loop are linear_operator's
    :func:`~linear_operator.utils.cholesky.psd_safe_cholesky` (GPyTorch's): ``a`` as it is first,
    then, for the matrices that failed only (still batched), ``j * mean(diag(a)) * I`` added for
    ``j`` in 1e-10 ... 1e-4 (each matrix is divided by its mean diagonal so that
    ``psd_safe_cholesky``'s absolute jitter is relative to the matrix's scale; its
    ``NumericalWarning`` per attempt is not passed on). What this wrapper adds is the error:
    :class:`NotPositiveDefiniteError` naming ``name`` and the flattened batch index (plus
    ``index_offset``: the pose index of a chunk's first matrix) of the first matrix that is not
    positive definite even with the largest jitter, or has NaN or infinite entries, instead of
    linear_operator's ``NotPSDError`` / ``NanError`` for the whole batch."""
    lower, info = torch.linalg.cholesky_ex(a)
    if not bool((info != 0).any()):
        return lower
    batch = a.shape[:-2]
    n = a.shape[-1]
    flat_a = a.reshape(-1, n, n)
    flat_l = lower.reshape(-1, n, n).clone()
    bad = torch.nonzero(info.reshape(-1) != 0).squeeze(1)
    sub = flat_a[bad]
    finite = torch.isfinite(sub).flatten(1).all(1)
    if not bool(finite.all()):
        raise NotPositiveDefiniteError(
            f"{name}: covariance has NaN or infinite entries for pose index {int(bad[~finite][0]) + index_offset} "
            f"(flattened batch index; {int((~finite).sum())} such matrices); check the hyper-parameters and for "
            f"NaN ranges")
    scale = sub.diagonal(dim1=-2, dim2=-1).mean(-1).abs().clamp_min(torch.finfo(a.dtype).tiny)[:, None, None]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            l_sub = psd_safe_cholesky(sub / scale, jitter=_JITTERS[0], max_tries=len(_JITTERS))
    except NotPSDError:
        eye = torch.eye(n, dtype=a.dtype, device=a.device)
        _, info_last = torch.linalg.cholesky_ex(sub + _JITTERS[-1] * scale * eye)
        still = bad[info_last != 0]
        still = still if still.numel() else bad  # rounding: the scaled matrix failed, this one did not
        raise NotPositiveDefiniteError(
            f"{name}: covariance not positive definite for pose index {int(still[0]) + index_offset} (flattened "
            f"batch index; {still.numel()} matrices failed) even with relative jitter {_JITTERS[-1]:g}; "
            f"check the hyper-parameters (lengthscale, variance floor) and for NaN ranges") from None
    flat_l[bad] = l_sub * scale.sqrt()
    return flat_l.reshape(*batch, n, n)


def masked_smooth_log_noise(z: Tensor, kg: Tensor, noise: Tensor | float, mean: Tensor | float,
                            mask: Tensor, name: str = "GBP noise GP") -> Tensor:
    """The noise smoother restricted to each batch element's valid angles (batched).

    ``z, mask (..., B)``, ``kg (B, B)`` the noise kernel: for each element, the noise GP's
    posterior mean at its valid angles given ``z`` at those angles only (masked rows/columns
    of ``K_g + s_g^2 I`` replaced by the identity, masked residuals by 0). Entries at masked
    angles are ``mean`` (not used)."""
    b = kg.shape[-1]
    eye = torch.eye(b, dtype=kg.dtype, device=kg.device)
    pair = mask[..., :, None] & mask[..., None, :]
    a = torch.where(pair, kg + noise * eye, eye)
    lower = cholesky_jitter(a, name=name)
    resid = torch.where(mask, z - mean, torch.zeros_like(z))
    alpha = torch.cholesky_solve(resid[..., None], lower)[..., 0]
    g = mean + torch.where(mask, alpha @ kg.mT, torch.zeros_like(z))
    return g


def reduced_posterior(
    k: Tensor,
    rbar: Tensor,
    v: Tensor,
    samples: int,
    mean: Tensor,
    mask: Optional[Tensor] = None,
    name: str = "GBP",
) -> tuple[Tensor, Tensor]:
    """Predictive distribution of a new scan at the training angles (exact replicate reduction).

    Args:
        k: A ``B x B`` (or ``... x B x B``) range-kernel matrix over the beam angles.
        rbar: A ``... x B`` tensor of replicate means.
        v: A ``... x B`` tensor of noise variances (one replicate's noise, also the test noise).
        samples: ``S``, the number of replicates behind each mean.
        mean: A ``...`` tensor: the constant prior mean per local model.
        mask: optional ``... x B`` bool: each element's GP is built on (and predicts at) its
            valid angles only — exactly the model on the scan with the other beams removed.
            Masked rows/columns of the result are 0 (``masked_gaussian_log_prob`` ignores them).

    Returns:
        ``mu* (..., B)`` and ``Sigma* (..., B, B)`` with
        ``Sigma* = D - D A^{-1} D + diag(v)``, ``D = diag(v / S)``, ``A = K + D``.
    """
    d = v / samples
    resid = rbar - mean[..., None]
    if mask is None:
        a = k + torch.diag_embed(d)
    else:
        d = torch.where(mask, d, torch.zeros_like(d))
        v = torch.where(mask, v, torch.zeros_like(v))
        resid = torch.where(mask, resid, torch.zeros_like(resid))
        eye = torch.eye(k.shape[-1], dtype=k.dtype, device=k.device)
        a = torch.where(mask[..., :, None] & mask[..., None, :], k + torch.diag_embed(d), eye)
    lower = cholesky_jitter(a, name=name)
    alpha = torch.cholesky_solve(resid[..., None], lower)[..., 0]  # A^{-1} (rbar - m)
    mu = rbar - d * alpha
    y = torch.linalg.solve_triangular(lower, torch.diag_embed(d), upper=False)  # L^{-1} D
    cov = -(y.mT @ y)
    cov.diagonal(dim1=-2, dim2=-1).add_(d + v)
    return mu, cov


def predict_reduced(
    k_train: Tensor,
    k_cross: Tensor,
    k_test_diag: Tensor,
    rbar: Tensor,
    v: Tensor,
    v_test: Tensor,
    samples: int,
    mean: Tensor,
    k_test: Optional[Tensor] = None,
    name: str = "GBP",
) -> tuple[Tensor, Tensor]:
    """Predictive ranges at test angles (anywhere, e.g. between beams).

    Args:
        k_train: ``B x B`` kernel over the training angles.
        k_cross: ``Q x B`` kernel between test and training angles.
        k_test_diag: ``Q`` prior variances at the test angles.
        rbar, v: ``... x B`` replicate means and noise variances at the training angles.
        v_test: ``... x Q`` noise variances at the test angles (noise GP prediction).
        samples: ``S``.
        mean: ``...`` constant prior means.
        k_test: optional ``Q x Q`` test kernel: then the full covariance is returned.

    Returns:
        ``mean (..., Q)`` and ``var (..., Q)`` (or ``cov (..., Q, Q)`` when ``k_test`` is given).
    """
    d = v / samples
    lower = cholesky_jitter(k_train + torch.diag_embed(d), name=name)
    resid = (rbar - mean[..., None])[..., None]
    alpha = torch.cholesky_solve(resid, lower)[..., 0]
    mu = mean[..., None] + alpha @ k_cross.mT
    x = torch.linalg.solve_triangular(lower, k_cross.mT.expand(*lower.shape[:-2], *k_cross.mT.shape),
                                      upper=False)  # L^{-1} K_bq  (..., B, Q)
    if k_test is None:
        var = k_test_diag - x.square().sum(-2) + v_test
        return mu, var
    cov = k_test - x.mT @ x
    cov = cov + torch.diag_embed(v_test)
    return mu, cov


def masked_gaussian_log_prob(x: Tensor, mu: Tensor, cov: Tensor, mask: Optional[Tensor] = None,
                             name: str = "GBP") -> Tensor:
    """``log N(x_valid; mu_valid, cov_valid)`` for ``x, mu (..., B)``, ``cov (..., B, B)``.

    ``mask (..., B)`` bool selects the valid entries (``None``: all). Masked rows/columns of the
    covariance are replaced by the identity and the residual by 0: the log-density of the
    marginal over the valid entries exactly, with no log-det contribution, batched even when
    every batch element has a different mask. A batch element without a valid entry gets 0."""
    resid = x - mu
    if mask is not None:
        mask = mask.expand_as(resid)
        resid = torch.where(mask, resid, torch.zeros_like(resid))
        if not bool(mask.all()):
            pair = mask[..., :, None] & mask[..., None, :]
            eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
            cov = torch.where(pair, cov, eye)
        n = mask.sum(-1).to(cov.dtype)
    else:
        n = torch.full(resid.shape[:-1], resid.shape[-1], dtype=cov.dtype, device=cov.device)
    lower = cholesky_jitter(cov, name=name)
    w = torch.linalg.solve_triangular(lower, resid[..., None], upper=False)[..., 0]
    logdet = 2.0 * torch.log(lower.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (w.square().sum(-1) + logdet + n * _LOG_2PI)


def sequential_outlier_log_prob(
    x: Tensor,
    mu: Tensor,
    cov: Tensor,
    v: Tensor,
    mask: Optional[Tensor],
    outlier_probability: float,
    log_outlier_density: Tensor | float,
    order: Optional[Tensor] = None,
    return_responsibilities: bool = False,
):
    r"""The outlier-robust sequential score with a dense covariance (reference / non-Markov kernels).

    The same model as :func:`gbptorch.gp.state_space.gbp_robust_log_likelihood`: the valid
    readings are scored one at a time in *reverse* ``order``, each given the ones after it,
    ``p(x) = prod_i [(1 - eps) N(x_i; m_i, s_i) + eps u]``, with the latent Gaussian updated by
    the inlier responsibility and moment-matched after each reading. ``O(B^3)`` per batch element.

    Args:
        x: ``(..., B)`` readings.
        mu: ``(..., B)`` predictive means.
        cov: ``(..., B, B)`` predictive covariance ``Sigma* = Sigma_f + diag(v)``.
        v: ``(..., B)`` per-reading noise (``Sigma_f = cov - diag(v)`` is the latent part).
        mask: optional ``(..., B)`` bool of valid readings.
        outlier_probability: ``eps``; ``log_outlier_density``: ``log u``, a float, a ``(...)``
            tensor or a ``(..., B)`` tensor of per-reading outlier densities.
        order: ``(B,)`` the beams in angle order (default ``0 .. B-1``).
        return_responsibilities: also return the ``(..., B)`` outlier responsibilities.
    """
    eps = float(outlier_probability)
    b = x.shape[-1]
    batch = torch.broadcast_shapes(x.shape[:-1], mu.shape[:-1], cov.shape[:-2])
    x = x.expand(*batch, b)
    mu_f = mu.expand(*batch, b).clone()
    sig = (cov - torch.diag_embed(v)).expand(*batch, b, b).clone()
    valid = torch.ones_like(x, dtype=torch.bool) if mask is None else mask.expand(*batch, b)
    log_u = torch.as_tensor(log_outlier_density, dtype=x.dtype, device=x.device)
    log_u = log_u.reshape(*log_u.shape, 1).expand(*batch, b) if log_u.dim() < len(batch) + 1 else log_u.expand(*batch, b)
    log_in = math.log1p(-eps)
    total = torch.zeros(batch, dtype=x.dtype, device=x.device)
    resp = torch.zeros(*batch, b, dtype=x.dtype, device=x.device)
    idx = range(b) if order is None else order.tolist()
    v = v.expand(*batch, b)
    for i in reversed(list(idx)):
        o = valid[..., i]
        s = sig[..., i, i] + v[..., i]
        s = torch.where(o, s, torch.ones_like(s))
        e = torch.where(o, x[..., i] - mu_f[..., i], torch.zeros_like(s))
        l_in = log_in - 0.5 * (e * e / s + torch.log(s) + _LOG_2PI)
        if eps > 0:
            term = torch.logaddexp(l_in, math.log(eps) + log_u[..., i])
        else:
            term = l_in
        rho = torch.where(o, torch.exp(l_in - term), torch.zeros_like(s))
        total = total + torch.where(o, term, torch.zeros_like(term))
        resp[..., i] = torch.where(o, 1.0 - rho, torch.zeros_like(rho))
        k = sig[..., :, i] / s[..., None]
        mu_f = mu_f + (rho * e)[..., None] * k
        c = rho * s - rho * (1.0 - rho) * e * e
        sig = sig - c[..., None, None] * (k[..., :, None] * k[..., None, :])
    return (total, resp) if return_responsibilities else total


def replicate_log_likelihood_correction(ranges: Tensor, v: Tensor) -> Tensor:
    """The term that turns the reduced marginal log-likelihood into the full-data one.

    For replicates ``ranges (..., S, B)`` with noise ``v (..., B)`` per replicate:
    ``log N(R_full; m, K_full + diag(v_full)) = log N(rbar; m, K + diag(v / S)) + c`` with
    ``c = sum_i [-(S - 1)/2 log(2 pi v_i) - 1/2 log S - SS_i / (2 v_i)]``,
    ``SS_i = sum_s (R_si - rbar_i)^2`` (Binois et al. 2018). Returns ``c (...)``; it does not
    depend on the range kernel, so kernel hyper-parameters can be fitted on the reduced data."""
    s = ranges.shape[-2]
    rbar = ranges.mean(-2, keepdim=True)
    ss = (ranges - rbar).square().sum(-2)
    return (-(s - 1) / 2.0 * (_LOG_2PI + torch.log(v)) - 0.5 * math.log(s) - ss / (2.0 * v)).sum(-1)
