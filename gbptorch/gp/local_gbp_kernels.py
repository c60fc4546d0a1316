r"""Numba kernels that build the local GBP from range moments and score a scan in one pass.

:class:`~gbptorch.models.gbp.density.GBPDensity` turns the moments of the cast ranges
(``mean, var (N, B)``) into the local model and scores it:

.. math::

    \bar r = \min(\mathrm{mean} + b, r_{top}), \quad g = m_g + W (\log(\mathrm{var} + \text{floor}) - m_g),
    \quad v = \exp(g), \quad m = \tfrac1B \textstyle\sum_i \bar r_i

then the state-space density of :mod:`gbptorch.gp.kalman_blocks` (the (u, w) form without
outliers, the sequential mixture with them). The noise GP's smoother ``W`` is a matrix product
(:class:`gbptorch.gp.batched.LowRankSmoother`, torch's BLAS: a BLAS called from inside a Numba
parallel loop would fight OpenMP for the threads); everything after it runs here, per block of
``64`` particles in ``(B, 64)`` arrays: the offset, the clamp, the mean, the exponential
(:func:`~gbptorch.gp.kalman_blocks._exp_into`'s plain arithmetic) and the density. Written
as torch operations these steps are a chain of ``(N, B)`` temporaries that cost as much as the
density itself.

Every beam is scored (a per-pose mask of scored beams takes the torch path of
:meth:`GBPDensity.local_model`). The torch composition (:meth:`GBPDensity.local_model` and
:func:`gbptorch.gp.state_space.gbp_robust_log_likelihood`) is the reference these kernels are
tested against (``tests/test_local_gbp_kernels.py``). A row with a NaN or infinite moment scores
NaN, so that the caller's finiteness check names it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from gbptorch._jit import njit, prange
from gbptorch.gp.kalman_blocks import _BLOCK, _JIT, _LOG_2PI, _LOG_EVERY, _exp_into, _kf_block, _outlier_terms, \
    _robust_score

__all__ = ["local_gbp_log_likelihood"]

_MAX_EXP = 709.0  # exp overflows above this (a noise level of e^709 m^2 is no noise level)


@njit(**_JIT)
def _local_block(mean, wd, m_g, lo, m, offset, top, rbar, v, mu, bad, x, kbits):  # pragma: no cover - compiled
    """The local model of the particles ``lo : lo + m`` from their moments ``mean (N, B)`` and
    the smoothed log noise ``g = m_g + wd`` (``wd (N, B)``): ``rbar, v (B, m)``, the prior means
    ``mu (m,)`` and ``bad (m,)`` (1.0 where a mean or ``g`` is NaN or infinite). ``x (m,)``,
    ``kbits (m,)``: work space."""
    b = rbar.shape[0]
    # the transpose in tiles of 8 beams (a tile's (8, m) rows stay in L1; a fixed trip count of
    # 8 lets LLVM unroll it: 4x faster than the plain double loop), then the remaining beams
    full = b - b % 8
    for i0 in range(0, full, 8):
        for j in range(m):
            mj = mean[lo + j]
            wj = wd[lo + j]
            for di in range(8):
                rbar[i0 + di, j] = mj[i0 + di] + offset
                v[i0 + di, j] = m_g + wj[i0 + di]
    for j in range(m):
        mj = mean[lo + j]
        wj = wd[lo + j]
        for i in range(full, b):
            rbar[i, j] = mj[i] + offset
            v[i, j] = m_g + wj[i]
    for j in range(m):
        mu[j] = 0.0
        bad[j] = 0.0
    for i in range(b):  # then by beam: the sums and the exponential, vectorised over the particles
        ri = rbar[i]
        vi = v[i]
        for j in range(m):
            gi = vi[j]
            rb = ri[j]
            bad[j] += rb + gi  # NaN or infinite once any term is
            rb = min(rb, top)
            ri[j] = rb
            mu[j] += rb
            x[j] = min(gi, _MAX_EXP) if math.isfinite(gi) else 0.0
        _exp_into(x, vi, kbits)
    for j in range(m):
        mu[j] = mu[j] / b
        bad[j] = 0.0 if math.isfinite(bad[j]) else 1.0


@njit(**_JIT)
def _local_model(mean, wd, m_g, lo, m, offset, top):  # pragma: no cover - compiled
    """:func:`_local_block` into fresh arrays: ``(rbar (B, m), v (B, m), mu (m,), bad (m,))``."""
    b = mean.shape[1]
    rbar = np.empty((b, m))
    v = np.empty((b, m))
    mu = np.empty(m)
    bad = np.empty(m)
    _local_block(mean, wd, m_g, lo, m, offset, top, rbar, v, mu, bad, np.empty(m), np.empty(m, dtype=np.int64))
    return rbar, v, mu, bad


@njit(parallel=True, **_JIT)
def _local_robust_kernel(mean, wd, m_g, z, offset, top, s, eps, log_u, A, Q, P0, out, resp):  # pragma: no cover - compiled
    n, b = mean.shape
    shared = z.shape[0] == 1
    ushared = log_u.shape[0] == 1
    want = resp.shape[0] == n
    log_in = math.log1p(-eps)
    linear = eps > 0.0
    w_u = _outlier_terms(eps, log_u)
    nblk = (n + _BLOCK - 1) // _BLOCK
    for blk in prange(nblk):
        lo = blk * _BLOCK
        m = min(n, lo + _BLOCK) - lo
        rbar, v, mu, bad = _local_model(mean, wd, m_g, lo, m, offset, top)
        y = np.empty((b, m))
        r = np.empty((b, m))
        zc = np.empty((b, m))
        ok = np.ones((b, m))
        out_w = np.empty((b, m))
        zsum = np.zeros(m)
        for i in range(b):
            for j in range(m):
                y[i, j] = rbar[i, j] - mu[j]
                r[i, j] = v[i, j] / s
                zc[i, j] = z[0 if shared else lo + j, i] - mu[j]
                zsum[j] += zc[i, j]
                if linear:
                    out_w[i, j] = w_u[0 if ushared else lo + j, i]
        total, rb = _robust_score(y, r, zc, v, ok, A, Q, P0, log_in, out_w, linear)
        for j in range(m):  # a NaN or infinite reading, too, scores NaN (the mixture would take it as an outlier)
            out[lo + j] = np.nan if (bad[j] != 0.0 or not math.isfinite(zsum[j])) else total[j]
        if want:
            for j in range(m):
                for i in range(b):
                    resp[lo + j, i] = rb[i, j]


@njit(parallel=True, **_JIT)
def _local_uw_kernel(mean, wd, m_g, z, offset, top, s, A, Q, P0, out):  # pragma: no cover - compiled
    n, b = mean.shape
    shared = z.shape[0] == 1
    nblk = (n + _BLOCK - 1) // _BLOCK
    for blk in prange(nblk):
        lo = blk * _BLOCK
        m = min(n, lo + _BLOCK) - lo
        rbar, v, mu, bad = _local_model(mean, wd, m_g, lo, m, offset, top)
        yr = np.empty((b, m))
        nr = np.empty((b, m))
        yw = np.empty((b, m))
        nw = np.empty((b, m))
        ob = np.ones((b, m))
        quad = np.zeros(m)
        logc = np.zeros(m)
        prod = np.ones(m)
        for i in range(b):
            for j in range(m):
                rb = rbar[i, j]
                vi = v[i, j]
                zi = z[0 if shared else lo + j, i]
                yr[i, j] = rb - mu[j]
                nr[i, j] = vi / s
                nw[i, j] = vi / (s + 1.0)
                yw[i, j] = (s * rb + zi) / (s + 1.0) - mu[j]
                c = vi * (1.0 + 1.0 / s)
                u = zi - rb
                quad[j] += u * u / c
                prod[j] *= c
            if (i + 1) % _LOG_EVERY == 0 or i == b - 1:
                for j in range(m):
                    logc[j] += math.log(prod[j])
                    prod[j] = 1.0
        st = np.empty((13, m))
        llw = _kf_block(yw, nw, ob, A, Q, P0, st)
        llr = _kf_block(yr, nr, ob, A, Q, P0, st)
        for j in range(m):
            ll = -0.5 * (quad[j] + logc[j] + b * _LOG_2PI) + llw[j] - llr[j]
            out[lo + j] = np.nan if bad[j] != 0.0 else ll


def _np(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to(torch.float64).numpy())


def local_gbp_log_likelihood(chain, mean: Tensor, wd: Tensor, noise_mean: float, z: Tensor, samples: int,
                             offset: float, top: float,
                             eps: float = 0.0, log_u: Tensor | None = None, responsibilities: bool = False
                             ) -> tuple[Tensor, Tensor | None]:
    """The local GBP of the moments scored at every beam, in one pass (module docstring).

    Args:
        chain: the range process (:class:`~gbptorch.gp.state_space.MaternChain`) over the beams.
        mean: ``(N, B)`` mean cast ranges, sorted angle order (``chain.sort``), float64 CPU.
        wd, noise_mean: the noise GP's smoothed log noise levels ``g = noise_mean + wd`` (``wd
            (N, B)``: ``W (log(var + floor) - noise_mean)``, sorted); the noise levels are
            ``v = exp(g)``.
        z: ``(N, B)`` or ``(1, B)`` readings, sorted.
        samples: ``S``, the replicate count behind each mean.
        offset, top: the range offset ``b`` and the clamp of the expected ranges.
        eps, log_u: the outlier rate and the ``(1, B)`` or ``(N, B)`` log outlier densities
            (sorted); ``eps = 0`` scores the Gaussian density (the (u, w) form).
        responsibilities: also return the ``(N, B)`` outlier responsibilities (sorted order).

    Returns:
        ``(ll (N,), resp (N, B) or None)``; ``ll`` is NaN for a row with a NaN or infinite
        ``mean`` or ``wd``.
    """
    eps = float(eps)
    if not (math.isfinite(eps) and 0.0 <= eps < 1.0):
        raise ValueError(f"outlier probability must be in [0, 1), got {eps}")
    n, b = mean.shape
    z = z[None] if z.dim() == 1 else z
    if tuple(wd.shape) != (n, b) or z.dim() != 2 or z.shape[1] != b or z.shape[0] not in (1, n):
        raise ValueError(f"local_gbp_log_likelihood: mean {tuple(mean.shape)}, wd {tuple(wd.shape)} and readings "
                         f"{tuple(z.shape)} must be (N, B), (N, B) and (1 or N, B)")
    if log_u is not None and (log_u.dim() != 2 or log_u.shape[1] != b or log_u.shape[0] not in (1, n)):
        raise ValueError(f"local_gbp_log_likelihood: log outlier densities {tuple(log_u.shape)} must be (1 or N, {b})")
    out = np.empty(n)
    resp = np.zeros((n, b)) if responsibilities else np.zeros((0, b))
    zz = _np(z)
    tensors = (_np(chain.transitions), _np(chain.process_noise), _np(chain.initial))
    if n:
        args = (_np(mean), _np(wd), float(noise_mean), zz, float(offset), float(top), float(samples))
        if eps > 0.0 or responsibilities:
            lu = np.zeros((1, b)) if log_u is None else _np(log_u)
            _local_robust_kernel(*args, float(eps), lu, *tensors, out, resp)
        else:
            _local_uw_kernel(*args, *tensors, out)
    return torch.from_numpy(out), (torch.from_numpy(resp) if responsibilities else None)
