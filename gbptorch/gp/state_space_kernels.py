"""Numba kernels of the GBP's state-space recursions (the CPU fast path).

Each kernel fuses the per-beam ``3 x 3`` algebra of :mod:`gbptorch.gp.state_space` into one
compiled loop: particles in blocks (the recursions of :mod:`gbptorch.gp.kalman_blocks`, whose
inner loop over the particles of a block is SIMD-vectorised), blocks in parallel (``prange``),
beams in order within a block. The plain PyTorch functions of :mod:`gbptorch.gp.state_space` are
the reference these are tested against (``tests/test_state_space.py``); the wrappers here take
and return torch tensors (float64, CPU, sorted angle order:
:func:`gbptorch.gp.state_space.gbp_log_likelihood` does the sorting).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from gbptorch._jit import njit, prange
from gbptorch.gp.kalman_blocks import _BLOCK, _JIT, _LOG_2PI, _LOG_EVERY, _kf_block, _outlier_terms, _robust_score

__all__ = ["uw_log_likelihood", "robust_log_likelihood"]


@njit(parallel=True, **_JIT)
def _uw_kernel(rbar, v, z, valid, mean, s, A, Q, P0, out):  # pragma: no cover - compiled
    n, b = rbar.shape
    shared = z.shape[0] == 1
    vshared = valid.shape[0] == 1
    nblk = (n + _BLOCK - 1) // _BLOCK
    for blk in prange(nblk):
        lo = blk * _BLOCK
        hi = min(n, lo + _BLOCK)
        m = hi - lo
        yr = np.empty((b, m))
        nr = np.empty((b, m))
        yw = np.empty((b, m))
        nw = np.empty((b, m))
        ob = np.empty((b, m))
        indep = np.zeros(m)
        for j in range(m):
            jj = lo + j
            mu = mean[jj]
            zr = 0 if shared else jj
            vr = 0 if vshared else jj
            quad = 0.0
            logc = 0.0
            prod = 1.0
            count = 0
            for i in range(b):
                rb = rbar[jj, i]
                vi = v[jj, i]
                yr[i, j] = rb - mu
                nr[i, j] = vi / s
                nw[i, j] = vi / (s + 1.0)
                if valid[vr, i]:
                    ob[i, j] = 1.0
                    zi = z[zr, i]
                    yw[i, j] = (s * rb + zi) / (s + 1.0) - mu
                    c = vi * (1.0 + 1.0 / s)
                    u = zi - rb
                    quad += u * u / c
                    prod *= c
                    count += 1
                    if count % _LOG_EVERY == 0:
                        logc += math.log(prod)
                        prod = 1.0
                else:
                    ob[i, j] = 0.0
                    yw[i, j] = 0.0
                    yr[i, j] = 0.0
            logc += math.log(prod)
            indep[j] = -0.5 * (quad + logc + count * _LOG_2PI)
        st = np.empty((13, m))
        llw = _kf_block(yw, nw, ob, A, Q, P0, st)
        llr = _kf_block(yr, nr, ob, A, Q, P0, st)
        for j in range(m):
            out[lo + j] = indep[j] + llw[j] - llr[j]


@njit(parallel=True, **_JIT)
def _robust_kernel(rbar, v, z, valid, mean, s, eps, log_u, A, Q, P0, out, resp):  # pragma: no cover
    n, b = rbar.shape
    shared = z.shape[0] == 1
    vshared = valid.shape[0] == 1
    ushared = log_u.shape[0] == 1
    want = resp.shape[0] == n  # write the responsibilities (else resp is (0, B))
    log_in = math.log1p(-eps)
    linear = eps > 0.0
    w_u = _outlier_terms(eps, log_u)
    nblk = (n + _BLOCK - 1) // _BLOCK
    for blk in prange(nblk):
        lo = blk * _BLOCK
        hi = min(n, lo + _BLOCK)
        m = hi - lo
        y = np.empty((b, m))
        r = np.empty((b, m))
        zc = np.empty((b, m))
        vv = np.empty((b, m))
        ok = np.empty((b, m))
        out_w = np.empty((b, m))
        zsum = np.zeros(m)  # of the scored readings: a NaN or infinite one scores NaN
        for j in range(m):
            jj = lo + j
            mu = mean[jj]
            zr = 0 if shared else jj
            vr = 0 if vshared else jj
            ur = 0 if ushared else jj
            for i in range(b):
                if linear:
                    out_w[i, j] = w_u[ur, i]
                r[i, j] = v[jj, i] / s
                vv[i, j] = v[jj, i]
                if valid[vr, i]:
                    ok[i, j] = 1.0
                    y[i, j] = rbar[jj, i] - mu
                    zc[i, j] = z[zr, i] - mu
                    zsum[j] += zc[i, j]
                else:
                    ok[i, j] = 0.0
                    y[i, j] = 0.0
                    zc[i, j] = 0.0
        total, rb = _robust_score(y, r, zc, vv, ok, A, Q, P0, log_in, out_w, linear)
        for j in range(m):
            out[lo + j] = total[j] if math.isfinite(zsum[j]) else np.nan
        if want:
            for j in range(m):
                for i in range(b):
                    resp[lo + j, i] = rb[i, j]


def _np(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().numpy())


def _rows(x: Tensor) -> np.ndarray:
    return _np(x[None] if x.dim() == 1 else x)


def _chain(chain):
    return _np(chain.transitions), _np(chain.process_noise), _np(chain.initial)


def uw_log_likelihood(chain, rbar: Tensor, v: Tensor, z: Tensor, valid: Tensor, mean: Tensor, samples: int) -> Tensor:
    """Numba form of :func:`gbptorch.gp.state_space.gbp_log_likelihood` (sorted float64 CPU
    inputs: ``rbar, v (N, B)``, ``z, valid (N, B)`` or ``(B,)``, ``mean (N,)``) -> ``(N,)``."""
    n = rbar.shape[0]
    out = np.empty(n)
    if n:
        _uw_kernel(_np(rbar), _np(v), _rows(z), _rows(valid.to(torch.bool)), _np(mean), float(samples),
                   *_chain(chain), out)
    return torch.from_numpy(out)


def robust_log_likelihood(chain, rbar: Tensor, v: Tensor, z: Tensor, valid: Tensor, mean: Tensor, samples: int,
                          eps: float, log_u: Tensor, responsibilities: bool = True) -> tuple[Tensor, Tensor | None]:
    """Numba form of :func:`gbptorch.gp.state_space.gbp_robust_log_likelihood` (sorted inputs;
    ``log_u (N, B)`` or ``(1, B)`` shared by all rows) -> ``(ll (N,), outlier responsibilities
    (N, B))``, or ``(ll, None)`` with ``responsibilities=False`` (the filters' update: nothing
    ``(N, B)`` is written)."""
    n, b = rbar.shape
    out = np.empty(n)
    resp = np.zeros((n, b)) if responsibilities else np.zeros((0, b))
    if n:
        _robust_kernel(_np(rbar), _np(v), _rows(z), _rows(valid.to(torch.bool)), _np(mean), float(samples),
                       float(eps), _np(log_u), *_chain(chain), out, resp)
    return torch.from_numpy(out), (torch.from_numpy(resp) if responsibilities else None)
