r"""Many small Gaussian beam processes at once: the hand-written batched Cholesky path.

The filter's hot loop evaluates one local Gaussian beam process (GBP) per particle. All
particles share the beam angles, so every kernel matrix over the angles is one ``B x B``
matrix; only the replicate means and noise levels differ per particle. This module holds the
pieces as plain tensor functions (batched over leading dimensions, differentiable, no Python
loop over particles or beams); :class:`gbptorch.models.gbp.GBPModel` composes them and
``tests/test_gbp_reference.py`` checks them against GPyTorch ``ExactGP`` models (full
``S x B`` data and the batched reduced data) to 1e-8 relative in float64.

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
    ``angles (B,)`` radians; kernel distances are angular (``"chordal"``: ``2|sin(d/2)|``,
    default; ``"arc"``: the wrapped arc length), as :mod:`gbptorch.gp.kernels`.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

__all__ = [
    "angular_distance",
    "matern52",
    "squared_exponential",
    "replicate_moments",
    "noise_smoother",
    "smooth_log_noise",
    "masked_smooth_log_noise",
    "cholesky_jitter",
    "reduced_posterior",
    "predict_reduced",
    "masked_gaussian_log_prob",
    "precision_log_prob",
    "outlier_robust_log_prob",
    "sequential_outlier_log_prob",
    "LowRankSmoother",
    "OUTLIER_TESTS",
    "replicate_log_likelihood_correction",
    "NotPositiveDefiniteError",
]

_JITTERS = (0.0, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
_LOG_2PI = math.log(2.0 * math.pi)


class NotPositiveDefiniteError(RuntimeError):
    """A covariance matrix stayed non-positive-definite after the jitter escalation."""


def angular_distance(a: Tensor, b: Tensor, distance: str = "chordal") -> Tensor:
    """Pairwise angular distances ``a (n,), b (m,) -> (n, m)`` (radians in, radians out)."""
    delta = a[..., :, None] - b[..., None, :]
    if distance == "chordal":
        return (2.0 * torch.sin(0.5 * delta)).abs()
    if distance == "arc":
        return (torch.remainder(delta + math.pi, 2.0 * math.pi) - math.pi).abs()
    if distance == "unwrapped":
        return delta.abs()
    raise ValueError(f"distance must be 'chordal', 'arc' or 'unwrapped', got {distance!r}")


def matern52(dist: Tensor, lengthscale: Tensor | float, outputscale: Tensor | float) -> Tensor:
    r"""Matérn 5/2: :math:`\sigma_f^2 (1 + \sqrt5 D/l + 5 D^2 / (3 l^2)) e^{-\sqrt5 D / l}`."""
    s = math.sqrt(5.0) * dist / lengthscale
    return outputscale * (1.0 + s + s * s / 3.0) * torch.exp(-s)


def squared_exponential(dist: Tensor, lengthscale: Tensor | float, outputscale: Tensor | float) -> Tensor:
    r"""Squared exponential: :math:`\sigma_f^2 e^{-D^2 / (2 l^2)}`."""
    return outputscale * torch.exp(-0.5 * (dist / lengthscale) ** 2)


def replicate_moments(ranges: Tensor, floor: Tensor | float) -> tuple[Tensor, Tensor]:
    """Replicate means and empirical log-variances of ``ranges (..., S, B)``.

    Returns ``rbar (..., B)`` and ``z = log(var_s + floor) (..., B)``; the variance is the
    unbiased one (``S - 1`` in the denominator), 0 for ``S = 1``."""
    s = ranges.shape[-2]
    rbar = ranges.mean(dim=-2)
    var = ranges.var(dim=-2, correction=1) if s > 1 else torch.zeros_like(rbar)
    return rbar, torch.log(var + floor)


def noise_smoother(
    angles: Tensor,
    lengthscale: Tensor | float,
    outputscale: Tensor | float,
    noise: Tensor | float,
    test_angles: Optional[Tensor] = None,
    distance: str = "chordal",
    kernel=None,
) -> Tensor:
    """The noise GP's fixed linear smoother ``W = K_g(test, train) (K_g + s_g^2 I)^{-1}``.

    ``angles (B,)`` training angles, ``test_angles (Q,)`` (default: the training angles) ->
    ``W (Q, B)``; the smoothed log-noise is ``g = m_g + (z - m_g) @ W.T``. Computed in the dtype
    of ``angles``; build it once per angle set and reuse it for every particle. ``kernel``: a
    function ``kernel(a (n,), b (m,) or None) -> (n, m)`` (e.g. a GPyTorch kernel module's
    matrix) used instead of the SE formula with ``lengthscale`` and ``outputscale``."""
    test = angles if test_angles is None else test_angles
    if kernel is not None:
        kg = kernel(angles)
        kq = kernel(test, angles) if test_angles is not None else kg
    else:
        kg = squared_exponential(angular_distance(angles, angles, distance), lengthscale, outputscale)
        kq = squared_exponential(angular_distance(test, angles, distance), lengthscale, outputscale)
    b = angles.shape[-1]
    a = kg + noise * torch.eye(b, dtype=kg.dtype, device=kg.device)
    lg = cholesky_jitter(a, name="noise GP")
    # W = kq A^{-1}  <=>  A W^T = kq^T
    return torch.cholesky_solve(kq.mT, lg).mT


class LowRankSmoother:
    r"""The noise GP's smoother ``W = K_g (K_g + s_g^2 I)^{-1}`` at the training angles, applied
    in ``O(B r)`` per particle instead of ``O(B^2)``.

    ``W`` is symmetric with the eigenvectors ``U`` of ``K_g`` and eigenvalues
    ``w_k = lambda_k / (lambda_k + s_g^2)``. The spectrum of a squared-exponential kernel decays
    faster than exponentially, so only ``r`` components have ``w_k > tol`` (about the field of
    view over the lengthscale, independent of ``B``); the others change ``g`` by less than
    ``tol |z - m_g|``. With ``tol = 1e-13`` the result equals the dense smoother to float64
    rounding. When ``r > B / 4`` the dense ``W`` is kept instead (``rank = None``).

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
        if r <= b // 4:
            self.rank: Optional[int] = r
            self.basis = u[:, keep].contiguous()  # (B, r)
            self.weights = w[keep]  # (r,)
            self.dense = None
        else:
            self.rank = None
            self.basis = self.weights = None
            self.dense = (u * w) @ u.mT  # (B, B), symmetric

    def apply(self, z: Tensor, mean: Tensor | float) -> Tensor:
        """``g = m_g + W (z - m_g)`` for log-variances ``z (..., B)`` -> ``(..., B)``."""
        d = z - mean
        if self.rank is None:
            return mean + d @ self.dense
        return mean + ((d @ self.basis) * self.weights) @ self.basis.mT


def smooth_log_noise(z: Tensor, smoother: Tensor, mean: Tensor | float) -> Tensor:
    """``g = m_g + (z - m_g) W^T`` for log-variances ``z (..., B)`` and ``W (Q, B)`` -> ``(..., Q)``."""
    return mean + (z - mean) @ smoother.mT


def cholesky_jitter(a: Tensor, name: str = "GBP", index_offset: int = 0) -> Tensor:
    """Batched lower Cholesky factor of ``a (..., n, n)`` with jitter escalation.

    Tries ``a`` as it is, then adds ``j * mean(diag(a)) * I`` for ``j`` in 1e-10 ... 1e-4 to the
    matrices that failed (only those, still batched). Raises :class:`NotPositiveDefiniteError`
    naming ``name`` and the (flattened batch) index of the first matrix that still fails."""
    lower, info = torch.linalg.cholesky_ex(a)
    if not bool((info != 0).any()):
        return lower
    batch = a.shape[:-2]
    n = a.shape[-1]
    flat_a = a.reshape(-1, n, n)
    flat_l = lower.reshape(-1, n, n).clone()
    bad = torch.nonzero(info.reshape(-1) != 0).squeeze(1)
    eye = torch.eye(n, dtype=a.dtype, device=a.device)
    for jitter in _JITTERS[1:]:
        sub = flat_a[bad]
        scale = sub.diagonal(dim1=-2, dim2=-1).mean(-1).abs().clamp_min(torch.finfo(a.dtype).tiny)
        l_sub, info_sub = torch.linalg.cholesky_ex(sub + (jitter * scale)[:, None, None] * eye)
        ok = info_sub == 0
        flat_l[bad[ok]] = l_sub[ok]
        bad = bad[~ok]
        if bad.numel() == 0:
            return flat_l.reshape(*batch, n, n)
    idx = int(bad[0]) + index_offset
    raise NotPositiveDefiniteError(
        f"{name}: covariance not positive definite for pose index {idx} (flattened batch index; "
        f"{bad.numel()} matrices failed) even with relative jitter {_JITTERS[-1]:g}; "
        f"check the hyper-parameters (lengthscale, variance floor) and for NaN ranges")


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


def precision_log_prob(
    k_inv: Tensor,
    rbar: Tensor,
    v: Tensor,
    samples: int,
    mean: Tensor,
    x: Tensor,
    name: str = "GBP",
) -> Tensor:
    r"""``log N(x; mu*, Sigma*)`` of the reduced GBP in precision form (no ``B x B`` products).

    Same value as :func:`reduced_posterior` + :func:`masked_gaussian_log_prob` (all beams
    valid), from the fixed inverse range kernel ``k_inv = K^{-1} (B, B)`` (one per angle set)
    and two *diagonal updates* of it per particle, with ``D = diag(v / S)``, ``V = diag(v)``:

    * ``G_1 = K^{-1} + D^{-1}``: ``K A^{-1} = G_1^{-1} D^{-1}``, so ``mu* = m + G_1^{-1} D^{-1} (rbar - m)``;
    * ``Sigma* = V + (K^{-1} + D^{-1})^{-1}``; with ``G_2 = G_1 + V^{-1}`` (Woodbury)
      ``Sigma*^{-1} = V^{-1} - V^{-1} G_2^{-1} V^{-1}`` and
      ``log det Sigma* = log det V + log det G_2 - log det G_1``.

    Two ``B x B`` Cholesky factorisations and three triangular solves with one right-hand side
    per particle: about ``2/3 B^3`` flops against ``~2.7 B^3`` for the covariance form. Needs a
    well-conditioned ``K`` (the caller checks; :class:`~gbptorch.models.gbp.GBPModel` falls back
    to the covariance form when ``cond(K) > 1e10``).

    Args:
        k_inv: ``B x B`` inverse range-kernel matrix.
        rbar, v: ``... x B`` replicate means and noise variances.
        samples: ``S``.
        mean: ``...`` constant prior means.
        x: ``... x B`` (or ``B``) observed ranges.
    """
    d = v / samples
    g1 = k_inv + torch.diag_embed(1.0 / d)
    l1 = cholesky_jitter(g1, name=name)
    mu = mean[..., None] + torch.cholesky_solve(((rbar - mean[..., None]) / d)[..., None], l1)[..., 0]
    r = x - mu
    g2 = g1
    g2.diagonal(dim1=-2, dim2=-1).add_(1.0 / v)  # in place: g1 is not needed any more
    l2 = cholesky_jitter(g2, name=name)
    u = r / v
    w = torch.linalg.solve_triangular(l2, u[..., None], upper=False)[..., 0]
    quad = (r * u).sum(-1) - w.square().sum(-1)
    logdet = (torch.log(v).sum(-1) + 2.0 * torch.log(l2.diagonal(dim1=-2, dim2=-1)).sum(-1)
              - 2.0 * torch.log(l1.diagonal(dim1=-2, dim2=-1)).sum(-1))
    return -0.5 * (quad + logdet + x.shape[-1] * _LOG_2PI)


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


OUTLIER_TESTS = ("marginal", "loo")


def outlier_robust_log_prob(
    x: Tensor,
    mu: Tensor,
    cov: Tensor,
    mask: Optional[Tensor] = None,
    outlier_probability: float = 0.05,
    log_outlier_density: Tensor | float = -math.log(10.0),
    test: str = "marginal",
    lower: Optional[Tensor] = None,
    name: str = "GBP",
    return_outliers: bool = False,
):
    r"""Outlier-robust ``log p(x)``: each valid entry is an inlier of ``N(mu, cov)`` or an outlier.

    The model (per batch element, ``V`` its valid entries, ``eps`` the outlier probability and
    ``u`` the outlier density, e.g. ``1 / range_max``): draw ``y ~ N(mu, cov)`` and independent
    labels ``c_i ~ Bernoulli(eps)``; ``x_i = y_i`` for an inlier (``c_i = 0``), ``x_i ~ u`` for
    an outlier. Marginalising ``y`` over the outliers ``O``, with inliers ``I = V \ O``,

    .. math::

        p(x) = \sum_{O \subseteq V} (1 - \epsilon)^{|I|} (\epsilon u)^{|O|}
               \mathcal N(x_I; \mu_I, \Sigma_{II}),

    a sum of ``2^{|V|}`` terms. This function returns the log of *one* term, that of the labels
    of a single hard classification step (hard EM / classification EM): beam ``i`` is an
    outlier when its responsibility

    .. math::

        r_i = \frac{\epsilon u}{\epsilon u + (1 - \epsilon) \mathcal N(x_i; m_i, s_i^2)} > \tfrac12,

    with a per-entry predictive ``N(m_i, s_i^2)``:

    * ``test="marginal"``: the marginal ``m_i = mu_i``, ``s_i^2 = Sigma_ii``;
    * ``test="loo"``: the leave-one-out conditional given all other valid entries, from the
      precision ``Q = Sigma_VV^{-1}``: ``m_i = x_i - (Q r)_i / Q_ii``, ``s_i^2 = 1 / Q_ii``
      (``r = x - mu``).

    The result is ``log N(x_I; mu_I, Sigma_II) + |I| log(1 - eps) + |O| log(eps u)`` (the
    Gaussian part is the exact marginal over the inliers, :func:`masked_gaussian_log_prob`).
    Being one term of the sum, it is a lower bound of the mixture's log-likelihood; it is exact
    when the responsibilities are 0 or 1 (one labelling dominates the sum), and for a diagonal
    ``Sigma`` the marginal test picks the largest term, within ``|V| log 2`` of the sum. With
    ``eps = 0`` nothing is an outlier and the value is :func:`masked_gaussian_log_prob`.

    Args:
        x: A ``... x B`` tensor of observations (broadcast against ``mu``).
        mu: A ``... x B`` tensor of means.
        cov: A ``... x B x B`` tensor of covariances (broadcast against the batch of ``x``/``mu``).
        mask: optional ``... x B`` bool of valid entries (others drop out, as
            :func:`masked_gaussian_log_prob`; they are neither inliers nor outliers).
        outlier_probability: ``eps`` in ``[0, 1)``.
        log_outlier_density: ``log u`` (scalar or broadcastable to the batch).
        test: ``"marginal"`` or ``"loo"`` (above).
        lower: optional Cholesky factor of ``cov`` (all entries valid; reused by the ``"loo"`` test).
        return_outliers: also return the ``... x B`` bool outlier labels.

    Returns:
        ``log p (...)`` (and the outlier labels when ``return_outliers``).
    """
    if test not in OUTLIER_TESTS:
        raise ValueError(f"outlier test must be one of {OUTLIER_TESTS}, got {test!r}")
    eps = float(outlier_probability)
    if not 0.0 <= eps < 1.0:
        raise ValueError(f"outlier_probability must be in [0, 1), got {outlier_probability}")
    resid = x - mu
    batch = torch.broadcast_shapes(resid.shape[:-1], cov.shape[:-2])
    b = resid.shape[-1]
    resid = resid.expand(*batch, b)
    valid = torch.ones_like(resid, dtype=torch.bool) if mask is None else mask.expand(*batch, b)
    if eps == 0.0:
        ll = masked_gaussian_log_prob(x.expand(*batch, b), mu.expand(*batch, b), cov, mask, name=name)
        out = torch.zeros_like(valid)
        return (ll, out) if return_outliers else ll
    r0 = torch.where(valid, resid, torch.zeros_like(resid))
    if test == "marginal":
        var = cov.diagonal(dim1=-2, dim2=-1).expand(*batch, b)
        log_n = -0.5 * (r0.square() / var + torch.log(var) + _LOG_2PI)
    else:
        if lower is None or mask is not None:
            eye = torch.eye(b, dtype=cov.dtype, device=cov.device)
            c = cov if mask is None else torch.where(valid[..., :, None] & valid[..., None, :], cov, eye)
            lower = cholesky_jitter(c, name=name)
        qr = torch.cholesky_solve(r0[..., None], lower.expand(*batch, b, b) if lower.shape[:-2] != batch
                                  else lower)[..., 0]
        eye = torch.eye(b, dtype=lower.dtype, device=lower.device)
        l_inv = torch.linalg.solve_triangular(lower, eye.expand_as(lower), upper=False)
        q_diag = l_inv.square().sum(-2).expand(*batch, b)  # diag(Q) = column norms of L^{-1}
        log_n = -0.5 * (qr.square() / q_diag - torch.log(q_diag) + _LOG_2PI)
    log_out = math.log(eps) + torch.as_tensor(log_outlier_density, dtype=resid.dtype, device=resid.device)
    log_in = math.log1p(-eps)
    if log_out.dim() > 0:
        log_out = log_out[..., None]
    outliers = valid & (log_out > log_in + log_n)
    inliers = valid & ~outliers
    ll = masked_gaussian_log_prob(x.expand(*batch, b), mu.expand(*batch, b), cov, inliers, name=name)
    n_out = outliers.sum(-1).to(ll.dtype)
    ll = ll + inliers.sum(-1).to(ll.dtype) * log_in + n_out * (log_out[..., 0] if log_out.dim() > 0 else log_out)
    return (ll, outliers) if return_outliers else ll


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
