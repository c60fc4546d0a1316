"""The per-block recursions of the GBP's Numba kernels (the CPU fast path).

A block is up to 64 particles; its arrays are ``(B, m)`` (beam, particle), and the inner loop of
every recursion runs over the particles of a block, SIMD-vectorised: row slices, no branches,
Numba's ``error_model="numpy"`` so divisions carry no zero checks, and the arrays a loop writes
are arguments (or rows of one work-space argument) of a function compiled with ``noalias``
(:data:`gbptorch._jit.KERNEL_OPTIONS`), so that LLVM needs no overlap checks against the data. The parallel kernels that call these are
:mod:`gbptorch.gp.state_space_kernels` (from expected ranges and noise levels) and
:mod:`gbptorch.gp.local_gbp_kernels` (from range moments).

* :func:`_kf_block`: a Kalman filter's log marginal likelihood (the (u, w) form's two passes);
* :func:`_filter_store`: the forward filter on the casts, keeping the filtered moments;
* :func:`_robust_block`: the backward pass of the outlier-robust score (the readings in reverse
  angle order, moment-matched, and an RTS step per beam whose gain solves with the ``LDL^T``
  factors of the predicted covariance: three divisions, no square roots; a pivot that is not
  positive gives NaN);
* :func:`_robust_score`: the two together for one block, with :func:`_outlier_terms` (``eps u``);
* :func:`_exp_into`: an exponential in plain arithmetic (relative error below ``1e-15``).

Logarithms and exponentials are the costly scalar operations (Numba's pip builds have no SVML,
so ``math.log`` and ``math.exp`` are libm calls that keep a loop from vectorising): the
innovation variances (and the outlier mixture's factors) are multiplied up over ``_LOG_EVERY``
beams and their logarithm taken once (each factor lies between the smallest noise level and the
prior variance, so the product of a few stays far inside the float64 range); the mixture's
Gaussian factor goes through :func:`_exp_into`, and the outlier term ``eps u`` is computed once
per beam, not per particle.
"""

from __future__ import annotations

import math

import numpy as np

from gbptorch._jit import KERNEL_OPTIONS, njit

_BLOCK = 64
_LOG_EVERY = 8
_LOG_2PI = math.log(2.0 * math.pi)
_JIT = KERNEL_OPTIONS


@njit(**_JIT)
def _kf_block(y, r, o, A, Q, P0, st):  # pragma: no cover - compiled
    """Kalman-filter log-likelihood of one block: ``y, r, o (B, m)`` -> ``(m,)``; ``o`` is 1.0
    where the beam is observed, 0.0 where it is skipped (``A_0 = I``, ``Q_0 = 0``, so the first
    predict step is the identity and the loop needs no branch). ``st (13, m)``: work space (the
    state, and the sums of the score), an argument so that it is known not to overlap the data."""
    b, m = y.shape
    x0 = st[0]
    x1 = st[1]
    x2 = st[2]
    p00 = st[3]
    p01 = st[4]
    p02 = st[5]
    p11 = st[6]
    p12 = st[7]
    p22 = st[8]
    quad = st[9]
    logdet = st[10]
    prod = st[11]
    count = st[12]
    for j in range(m):
        x0[j] = 0.0; x1[j] = 0.0; x2[j] = 0.0  # noqa: E702
        p00[j] = P0[0, 0]; p01[j] = P0[0, 1]; p02[j] = P0[0, 2]  # noqa: E702
        p11[j] = P0[1, 1]; p12[j] = P0[1, 2]; p22[j] = P0[2, 2]  # noqa: E702
        quad[j] = 0.0; logdet[j] = 0.0; prod[j] = 1.0; count[j] = 0.0  # noqa: E702
    for i in range(b):
        a00 = A[i, 0, 0]; a01 = A[i, 0, 1]; a02 = A[i, 0, 2]  # noqa: E702
        a10 = A[i, 1, 0]; a11 = A[i, 1, 1]; a12 = A[i, 1, 2]  # noqa: E702
        a20 = A[i, 2, 0]; a21 = A[i, 2, 1]; a22 = A[i, 2, 2]  # noqa: E702
        q00 = Q[i, 0, 0]; q01 = Q[i, 0, 1]; q02 = Q[i, 0, 2]  # noqa: E702
        q11 = Q[i, 1, 1]; q12 = Q[i, 1, 2]; q22 = Q[i, 2, 2]  # noqa: E702
        yi = y[i]
        ri = r[i]
        oi = o[i]
        for j in range(m):
            X0 = x0[j]; X1 = x1[j]; X2 = x2[j]  # noqa: E702
            P00 = p00[j]; P01 = p01[j]; P02 = p02[j]  # noqa: E702
            P11 = p11[j]; P12 = p12[j]; P22 = p22[j]  # noqa: E702
            n0 = a00 * X0 + a01 * X1 + a02 * X2
            n1 = a10 * X0 + a11 * X1 + a12 * X2
            n2 = a20 * X0 + a21 * X1 + a22 * X2
            t00 = a00 * P00 + a01 * P01 + a02 * P02
            t01 = a00 * P01 + a01 * P11 + a02 * P12
            t02 = a00 * P02 + a01 * P12 + a02 * P22
            t10 = a10 * P00 + a11 * P01 + a12 * P02
            t11 = a10 * P01 + a11 * P11 + a12 * P12
            t12 = a10 * P02 + a11 * P12 + a12 * P22
            t20 = a20 * P00 + a21 * P01 + a22 * P02
            t21 = a20 * P01 + a21 * P11 + a22 * P12
            t22 = a20 * P02 + a21 * P12 + a22 * P22
            P00 = t00 * a00 + t01 * a01 + t02 * a02 + q00
            P01 = t00 * a10 + t01 * a11 + t02 * a12 + q01
            P02 = t00 * a20 + t01 * a21 + t02 * a22 + q02
            P11 = t10 * a10 + t11 * a11 + t12 * a12 + q11
            P12 = t10 * a20 + t11 * a21 + t12 * a22 + q12
            P22 = t20 * a20 + t21 * a21 + t22 * a22 + q22
            ob = oi[j]
            s = P00 + ri[j]
            inv = ob / s
            e = yi[j] - n0
            k0 = P00 * inv; k1 = P01 * inv; k2 = P02 * inv  # noqa: E702
            x0[j] = n0 + k0 * e
            x1[j] = n1 + k1 * e
            x2[j] = n2 + k2 * e
            p00[j] = P00 - k0 * P00
            p01[j] = P01 - k1 * P00
            p02[j] = P02 - k2 * P00
            p11[j] = P11 - k1 * P01
            p12[j] = P12 - k1 * P02
            p22[j] = P22 - k2 * P02
            quad[j] += e * e * inv
            prod[j] *= ob * s + (1.0 - ob)
            count[j] += ob
        if (i + 1) % _LOG_EVERY == 0 or i == b - 1:
            for j in range(m):
                logdet[j] += math.log(prod[j])
                prod[j] = 1.0
    out = np.empty(m)
    for j in range(m):
        out[j] = -0.5 * (quad[j] + logdet[j] + count[j] * _LOG_2PI)
    return out


@njit(**_JIT)
def _filter_store(y, r, o, A, Q, P0, xf, pf):  # pragma: no cover - compiled
    """Forward filter of one block (``y, r, o (B, m)``, ``o`` as in :func:`_kf_block`) keeping the filtered moments:
    ``xf (B, 3, m)`` means, ``pf (B, 6, m)`` covariances (00, 01, 02, 11, 12, 22). The state at a
    beam is read from the previous beam's stored moments (the prior at the first), so the loop
    touches only its arguments and vectorises."""
    b, m = y.shape
    for i in range(b):
        a00 = A[i, 0, 0]; a01 = A[i, 0, 1]; a02 = A[i, 0, 2]  # noqa: E702
        a10 = A[i, 1, 0]; a11 = A[i, 1, 1]; a12 = A[i, 1, 2]  # noqa: E702
        a20 = A[i, 2, 0]; a21 = A[i, 2, 1]; a22 = A[i, 2, 2]  # noqa: E702
        q00 = Q[i, 0, 0]; q01 = Q[i, 0, 1]; q02 = Q[i, 0, 2]  # noqa: E702
        q11 = Q[i, 1, 1]; q12 = Q[i, 1, 2]; q22 = Q[i, 2, 2]  # noqa: E702
        first = i == 0
        ip = i - 1 if i > 0 else 0
        for j in range(m):
            if first:
                X0 = 0.0; X1 = 0.0; X2 = 0.0  # noqa: E702
                P00 = P0[0, 0]; P01 = P0[0, 1]; P02 = P0[0, 2]  # noqa: E702
                P11 = P0[1, 1]; P12 = P0[1, 2]; P22 = P0[2, 2]  # noqa: E702
            else:
                X0 = xf[ip, 0, j]; X1 = xf[ip, 1, j]; X2 = xf[ip, 2, j]  # noqa: E702
                P00 = pf[ip, 0, j]; P01 = pf[ip, 1, j]; P02 = pf[ip, 2, j]  # noqa: E702
                P11 = pf[ip, 3, j]; P12 = pf[ip, 4, j]; P22 = pf[ip, 5, j]  # noqa: E702
            n0 = a00 * X0 + a01 * X1 + a02 * X2
            n1 = a10 * X0 + a11 * X1 + a12 * X2
            n2 = a20 * X0 + a21 * X1 + a22 * X2
            t00 = a00 * P00 + a01 * P01 + a02 * P02
            t01 = a00 * P01 + a01 * P11 + a02 * P12
            t02 = a00 * P02 + a01 * P12 + a02 * P22
            t10 = a10 * P00 + a11 * P01 + a12 * P02
            t11 = a10 * P01 + a11 * P11 + a12 * P12
            t12 = a10 * P02 + a11 * P12 + a12 * P22
            t20 = a20 * P00 + a21 * P01 + a22 * P02
            t21 = a20 * P01 + a21 * P11 + a22 * P12
            t22 = a20 * P02 + a21 * P12 + a22 * P22
            P00 = t00 * a00 + t01 * a01 + t02 * a02 + q00
            P01 = t00 * a10 + t01 * a11 + t02 * a12 + q01
            P02 = t00 * a20 + t01 * a21 + t02 * a22 + q02
            P11 = t10 * a10 + t11 * a11 + t12 * a12 + q11
            P12 = t10 * a20 + t11 * a21 + t12 * a22 + q12
            P22 = t20 * a20 + t21 * a21 + t22 * a22 + q22
            s = P00 + r[i, j]
            inv = o[i, j] / s
            e = y[i, j] - n0
            k0 = P00 * inv; k1 = P01 * inv; k2 = P02 * inv  # noqa: E702
            xf[i, 0, j] = n0 + k0 * e; xf[i, 1, j] = n1 + k1 * e; xf[i, 2, j] = n2 + k2 * e  # noqa: E702
            pf[i, 3, j] = P11 - k1 * P01; pf[i, 4, j] = P12 - k1 * P02; pf[i, 5, j] = P22 - k2 * P02  # noqa: E702
            pf[i, 1, j] = P01 - k1 * P00; pf[i, 2, j] = P02 - k2 * P00; pf[i, 0, j] = P00 - k0 * P00  # noqa: E702


_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238
_LN2_LO = 1.9082149292705877e-10


@njit(**_JIT)
def _exp_into(x, out, kbits):  # pragma: no cover - compiled
    """``out = exp(x)`` for ``x <= 709`` (``(m,)`` arrays; below ``-708`` the result is 0): ``x = k ln2
    + y`` with ``|y| <= ln2 / 2``, ``e^y`` by its Taylor series to degree 12 (relative error below
    ``1e-15``), ``2^k`` written into the exponent bits — plain arithmetic, so the loops vectorise
    where ``math.exp`` (a libm call) does not."""
    m = x.shape[0]
    for j in range(m):
        xj = max(x[j], -708.0)
        k = math.floor(xj * _LOG2E + 0.5)
        y = (xj - k * _LN2_HI) - k * _LN2_LO
        p = 1.0 / 479001600.0
        p = p * y + 1.0 / 39916800.0
        p = p * y + 1.0 / 3628800.0
        p = p * y + 1.0 / 362880.0
        p = p * y + 1.0 / 40320.0
        p = p * y + 1.0 / 5040.0
        p = p * y + 1.0 / 720.0
        p = p * y + 1.0 / 120.0
        p = p * y + 1.0 / 24.0
        p = p * y + 1.0 / 6.0
        p = p * y + 0.5
        p = p * y + 1.0
        p = p * y + 1.0
        out[j] = p if x[j] > -708.0 else 0.0
        kbits[j] = (np.int64(k) + 1023) << 52
    scale = kbits.view(np.float64)
    for j in range(m):
        out[j] *= scale[j]


@njit(**_JIT)
def _robust_block(xf, pf, zc, v, ok, A, Q, log_in, out_w, linear, total, resp, st, kbits):  # pragma: no cover
    """Backward pass of the robust score for one block: readings ``zc (B, m)`` (minus the prior
    mean), noise ``v (B, m)``, validity ``ok (B, m)`` (1.0 / 0.0), the outlier term ``out_w (B, m)``
    (``eps u``, read when ``linear``: ``eps > 0``; with ``eps = 0`` every reading is an inlier);
    adds each particle's score to ``total (m,)`` and writes outlier responsibilities
    ``resp (B, m)``. ``st (16, m)`` and ``kbits (m,)`` (int64): work space, arguments so that
    they are known not to overlap the data."""
    b, m = zc.shape
    c_in = math.exp(log_in) / math.sqrt(2.0 * math.pi)
    count = 0
    M0 = st[0]; M1 = st[1]; M2 = st[2]  # noqa: E702
    S00 = st[3]; S01 = st[4]; S02 = st[5]; S11 = st[6]; S12 = st[7]; S22 = st[8]  # noqa: E702
    sk = st[9]
    e = st[10]
    rho = st[11]
    inv_s = st[12]
    xarg = st[13]
    gauss = st[14]
    prod = st[15]
    for j in range(m):
        M0[j] = xf[b - 1, 0, j]; M1[j] = xf[b - 1, 1, j]; M2[j] = xf[b - 1, 2, j]  # noqa: E702
        S00[j] = pf[b - 1, 0, j]; S01[j] = pf[b - 1, 1, j]; S02[j] = pf[b - 1, 2, j]  # noqa: E702
        S11[j] = pf[b - 1, 3, j]; S12[j] = pf[b - 1, 4, j]; S22[j] = pf[b - 1, 5, j]  # noqa: E702
        prod[j] = 1.0
    for i in range(b - 1, -1, -1):
        zi = zc[i]
        vi = v[i]
        oi = ok[i]
        u_i = out_w[i]
        for j in range(m):
            sk[j] = S00[j] + vi[j]
            inv_s[j] = 1.0 / sk[j]
            e[j] = oi[j] * (zi[j] - M0[j])
        if linear:
            # the mixture in linear space, branch-free so that the loop vectorises: the Gaussian
            # factor through _exp_into (a vectorisable exp), the logarithm of the product of
            # _LOG_EVERY factors once (each factor lies between eps u > 0 and the largest inlier
            # density, so a few multiply far inside the float64 range)
            for j in range(m):
                xarg[j] = -0.5 * e[j] * e[j] * inv_s[j]
            _exp_into(xarg, gauss, kbits)
            for j in range(m):
                o = oi[j]
                n_in = c_in * gauss[j] * math.sqrt(inv_s[j])
                mix = n_in + u_i[j]
                prod[j] *= o * mix + (1.0 - o)
                r_ = o * n_in / mix
                rho[j] = r_
                resp[i, j] = o - r_
            count += 1
            if count == _LOG_EVERY or i == 0:
                for j in range(m):
                    total[j] += math.log(prod[j])
                    prod[j] = 1.0
                count = 0
        else:
            for j in range(m):  # eps = 0: the Gaussian term in log space, every reading an inlier
                if oi[j] != 0.0:
                    total[j] += log_in - 0.5 * (e[j] * e[j] / sk[j] + math.log(sk[j]) + _LOG_2PI)
                    rho[j] = 1.0
                else:
                    rho[j] = 0.0
                resp[i, j] = 0.0
        if i == 0:
            break  # the score is complete; the state at the first beam is not needed
        a00 = A[i, 0, 0]; a01 = A[i, 0, 1]; a02 = A[i, 0, 2]  # noqa: E702
        a10 = A[i, 1, 0]; a11 = A[i, 1, 1]; a12 = A[i, 1, 2]  # noqa: E702
        a20 = A[i, 2, 0]; a21 = A[i, 2, 1]; a22 = A[i, 2, 2]  # noqa: E702
        g00 = Q[i, 0, 0]; g01 = Q[i, 0, 1]; g02 = Q[i, 0, 2]  # noqa: E702
        g11 = Q[i, 1, 1]; g12 = Q[i, 1, 2]; g22 = Q[i, 2, 2]  # noqa: E702
        F0r = xf[i - 1, 0]; F1r = xf[i - 1, 1]; F2r = xf[i - 1, 2]  # noqa: E702
        f00r = pf[i - 1, 0]; f01r = pf[i - 1, 1]; f02r = pf[i - 1, 2]  # noqa: E702
        f11r = pf[i - 1, 3]; f12r = pf[i - 1, 4]; f22r = pf[i - 1, 5]  # noqa: E702
        for j in range(m):
            # the reading's update of the state at beam i (weight rho: moment matching) ...
            inv = inv_s[j]
            s00 = S00[j]; s01 = S01[j]; s02 = S02[j]  # noqa: E702
            k0 = s00 * inv; k1 = s01 * inv; k2 = s02 * inv  # noqa: E702
            r_ = rho[j]
            ej = e[j]
            g = r_ * ej
            m0 = M0[j] + g * k0; m1 = M1[j] + g * k1; m2 = M2[j] + g * k2  # noqa: E702
            c = r_ * sk[j] - r_ * (1.0 - r_) * ej * ej
            s11 = S11[j] - c * k1 * k1; s12 = S12[j] - c * k1 * k2; s22 = S22[j] - c * k2 * k2  # noqa: E702
            s00 = s00 - c * k0 * k0; s01 = s01 - c * k0 * k1; s02 = s02 - c * k0 * k2  # noqa: E702
            # ... then the RTS step to beam i - 1
            F0 = F0r[j]; F1 = F1r[j]; F2 = F2r[j]  # noqa: E702
            f00 = f00r[j]; f01 = f01r[j]; f02 = f02r[j]  # noqa: E702
            f11 = f11r[j]; f12 = f12r[j]; f22 = f22r[j]  # noqa: E702
            # C = A Pf
            c00 = a00 * f00 + a01 * f01 + a02 * f02
            c01 = a00 * f01 + a01 * f11 + a02 * f12
            c02 = a00 * f02 + a01 * f12 + a02 * f22
            c10 = a10 * f00 + a11 * f01 + a12 * f02
            c11 = a10 * f01 + a11 * f11 + a12 * f12
            c12 = a10 * f02 + a11 * f12 + a12 * f22
            c20 = a20 * f00 + a21 * f01 + a22 * f02
            c21 = a20 * f01 + a21 * f11 + a22 * f12
            c22 = a20 * f02 + a21 * f12 + a22 * f22
            # predicted covariance Pp = C A^T + Q
            q00 = c00 * a00 + c01 * a01 + c02 * a02 + g00
            q01 = c00 * a10 + c01 * a11 + c02 * a12 + g01
            q02 = c00 * a20 + c01 * a21 + c02 * a22 + g02
            q11 = c10 * a10 + c11 * a11 + c12 * a12 + g11
            q12 = c10 * a20 + c11 * a21 + c12 * a22 + g12
            q22 = c20 * a20 + c21 * a21 + c22 * a22 + g22
            # LDL^T of Pp (no square roots; a pivot that is not positive, Pp not positive definite
            # in rounding, makes the score NaN as a Cholesky factor would), then X = Pp^{-1} C
            # (= J^T) column by column
            i0 = 1.0 / q00 if q00 > 0.0 else np.nan
            l10 = q01 * i0
            l20 = q02 * i0
            d1 = q11 - l10 * q01
            i1 = 1.0 / d1 if d1 > 0.0 else np.nan
            l21 = (q12 - l20 * q01) * i1
            d2 = q22 - l20 * q02 - l21 * l21 * d1
            i2 = 1.0 / d2 if d2 > 0.0 else np.nan
            y1 = c10 - l10 * c00; y2 = (c20 - l20 * c00 - l21 * y1) * i2  # noqa: E702
            x20 = y2; x10 = y1 * i1 - l21 * x20; x00 = c00 * i0 - l10 * x10 - l20 * x20  # noqa: E702
            y1 = c11 - l10 * c01; y2 = (c21 - l20 * c01 - l21 * y1) * i2  # noqa: E702
            x21 = y2; x11 = y1 * i1 - l21 * x21; x01 = c01 * i0 - l10 * x11 - l20 * x21  # noqa: E702
            y1 = c12 - l10 * c02; y2 = (c22 - l20 * c02 - l21 * y1) * i2  # noqa: E702
            x22 = y2; x12 = y1 * i1 - l21 * x22; x02 = c02 * i0 - l10 * x12 - l20 * x22  # noqa: E702
            # mean: Ff + J (M - A Ff)
            d0 = m0 - (a00 * F0 + a01 * F1 + a02 * F2)
            d1 = m1 - (a10 * F0 + a11 * F1 + a12 * F2)
            d2 = m2 - (a20 * F0 + a21 * F1 + a22 * F2)
            M0[j] = F0 + x00 * d0 + x10 * d1 + x20 * d2
            M1[j] = F1 + x01 * d0 + x11 * d1 + x21 * d2
            M2[j] = F2 + x02 * d0 + x12 * d1 + x22 * d2
            # covariance: Pf + X^T (S - Pp) X
            e00 = s00 - q00; e01 = s01 - q01; e02 = s02 - q02  # noqa: E702
            e11 = s11 - q11; e12 = s12 - q12; e22 = s22 - q22  # noqa: E702
            t00 = e00 * x00 + e01 * x10 + e02 * x20
            t01 = e00 * x01 + e01 * x11 + e02 * x21
            t02 = e00 * x02 + e01 * x12 + e02 * x22
            t10 = e01 * x00 + e11 * x10 + e12 * x20
            t11 = e01 * x01 + e11 * x11 + e12 * x21
            t12 = e01 * x02 + e11 * x12 + e12 * x22
            t20 = e02 * x00 + e12 * x10 + e22 * x20
            t21 = e02 * x01 + e12 * x11 + e22 * x21
            t22 = e02 * x02 + e12 * x12 + e22 * x22
            S00[j] = f00 + x00 * t00 + x10 * t10 + x20 * t20
            S01[j] = f01 + x00 * t01 + x10 * t11 + x20 * t21
            S02[j] = f02 + x00 * t02 + x10 * t12 + x20 * t22
            S11[j] = f11 + x01 * t01 + x11 * t11 + x21 * t21
            S12[j] = f12 + x01 * t02 + x11 * t12 + x21 * t22
            S22[j] = f22 + x02 * t02 + x12 * t12 + x22 * t22


@njit(**_JIT)
def _outlier_terms(eps, log_u):  # pragma: no cover - compiled
    """The outlier term ``eps u`` of each row of ``log_u (K, B)`` (zeros with ``eps = 0``, where
    there is none), computed once per kernel call and not per particle."""
    w_u = np.zeros(log_u.shape)
    if eps > 0.0:
        for k in range(log_u.shape[0]):
            for i in range(log_u.shape[1]):
                w_u[k, i] = eps * math.exp(log_u[k, i])
    return w_u


@njit(**_JIT)
def _robust_score(y, r, zc, v, ok, A, Q, P0, log_in, out_w, linear):  # pragma: no cover - compiled
    """The robust score of one block: the forward filter on the casts (``y, r (B, m)``), then the
    backward pass over the readings (``zc, v, ok, out_w (B, m)``, as :func:`_robust_block`) ->
    ``(total (m,), outlier responsibilities (B, m))``."""
    b, m = y.shape
    xf = np.empty((b, 3, m))
    pf = np.empty((b, 6, m))
    _filter_store(y, r, ok, A, Q, P0, xf, pf)
    total = np.zeros(m)
    rb = np.empty((b, m))
    _robust_block(xf, pf, zc, v, ok, A, Q, log_in, out_w, linear, total, rb, np.empty((16, m)),
                  np.empty(m, dtype=np.int64))
    return total, rb
