r"""Matérn processes over the beam angle as linear Gaussian state-space models (design §4.6).

A Matérn process of smoothness :math:`\nu = p + 1/2` over a one-dimensional input with the
Euclidean distance is the output ``f = H s`` of a linear stochastic differential equation
``ds/dt = F s + L w`` with a ``p + 1``-dimensional state (Hartikainen and Särkkä 2010; Särkkä
and Solin, *Applied Stochastic Differential Equations*, ch. 12). Over the beam angle with the
arc length along the scan (``distance="unwrapped"``, or ``"arc"`` when the field of view is at
most pi, where the two are equal) the range process of a Gaussian beam process is therefore a
Gauss-Markov chain over the beams in angle order, and every Gaussian quantity of the local GBP
(the marginal likelihood, the predictive density of a new scan, the posterior at any angle) is
a Kalman filter / Rauch-Tung-Striebel smoother over that chain: ``O(B)`` per particle with
``3 x 3`` algebra instead of ``O(B^3)``.

State, in *normalised* coordinates (each component of unit scale, which keeps the recursions
well conditioned in float64), with :math:`\lambda = \sqrt{2\nu} / \ell`:

* :math:`\nu = 5/2`: ``s = (f, f'/lambda, f''/lambda^2)``, ``F = lambda [[0, 1, 0], [0, 0, 1],
  [-1, -3, -3]]``, stationary covariance ``P_inf = sigma_f^2 [[1, 0, -1/3], [0, 1/3, 0],
  [-1/3, 0, 1]]``;
* :math:`\nu = 3/2`: ``s = (f, f'/lambda, u)``, ``F = lambda [[0, 1], [-1, -2]]`` and
  ``P_inf = sigma_f^2 I`` for the first two components; a third, independent and never
  observed Ornstein-Uhlenbeck component ``u`` pads the state to three dimensions so that one
  kernel serves both smoothnesses (it never mixes with ``f``: it changes no result).

Between beams ``Delta`` apart: ``A = expm(F Delta)``, ``Q = P_inf - A P_inf A^T`` (one pair per
gap, so non-uniform angles are exact). ``H = [1, 0, 0]``.

The local GBP (design §4.5) observes ``f`` at every beam twice: the replicate mean ``rbar_i``
with noise ``v_i / S`` and the new reading ``z_i`` with noise ``v_i``. With
``u_i = z_i - rbar_i`` and ``w_i = (S rbar_i + z_i) / (S + 1)``, a unit-Jacobian change of
variables, ``u_i`` is independent of ``f`` and of ``w`` (its noise ``e_z - e_r`` is
uncorrelated with ``(S e_r + e_z) / (S + 1)``), so exactly

.. math::

    \log p(z \mid \bar r) = \sum_{i \in V} \log \mathcal N\big(u_i; 0, v_i (1 + 1/S)\big)
        + \log p_{GP}\big(w; \tfrac{v}{S+1}\big) - \log p_{GP}\big(\bar r; \tfrac{v}{S}\big)

where ``V`` are the valid beams (at an invalid beam ``w_i`` is replaced by ``rbar_i`` with noise
``v_i / S``: the beam's reading is missing, its cast is not) and ``log p_GP(y; n)`` is the
marginal likelihood of ``y`` under the range GP with noise ``n``: two Kalman filters with one
scalar update per beam, run as one batch (:func:`gbp_log_likelihood`).

Outliers (:func:`gbp_robust_log_likelihood`): the paper's joint Gaussian has no outlier
component. The robust model scores the readings one at a time in *reverse* angle order, each
given all casts and the readings after it: ``p(z | rbar) = prod_i p(z_i | z_{>i}, rbar)``.
``f | rbar`` is itself a Gauss-Markov chain run backwards (the RTS smoother's backward kernel
``s_{i-1} | s_i, rbar_{<=i-1}``), so each factor is one Kalman step on that chain. The robust
factor is the mixture ``(1 - eps) N(z_i; m_i, s_i) + eps u`` (an outlier with probability
``eps`` and density ``u``); the state is then updated with the inlier responsibility ``rho_i``
and moment-matched to a Gaussian (assumed density filtering). Every factor is a normalised
density of ``z_i``, so the product is a normalised density of the scan; it is smooth in the
casts and noise levels (hence in the pose); and with ``eps = 0`` it is exactly the Gaussian
``log N(z; mu*, Sigma*)``. It approximates the exact ``2^B``-term mixture (the gap is measured
in docs/gbp_state_space.md).

Each recursion has a plain PyTorch implementation (the reference: batched over particles, a
loop over beams, differentiable, any device) and a fused Numba kernel for CPU tensors without
gradients (:mod:`gbptorch.gp.state_space_kernels`), chosen by :func:`gbptorch._jit.use_numba`.

Convention:
    ``angles (B,)`` in radians, sorted ascending by :class:`MaternChain` (inputs in any order
    are permuted internally and results are returned in the input order); ranges in metres,
    noise variances in m^2; batch dimension ``N`` first: ``(N, B)``.

Example:
    >>> import math, torch
    >>> from gbptorch.gp.state_space import MaternChain, kalman_log_likelihood
    >>> angles = torch.linspace(-math.pi / 2, math.pi / 2, 181, dtype=torch.float64)
    >>> chain = MaternChain(angles, nu=2.5, lengthscale=0.2, outputscale=2.0)
    >>> y = torch.zeros(4, 181, dtype=torch.float64)
    >>> kalman_log_likelihood(chain, y, torch.full_like(y, 1e-2)).shape
    torch.Size([4])
"""

from __future__ import annotations

import math
from typing import Optional, Union

import torch
from torch import Tensor

from gbptorch._jit import sync_threads, use_numba

__all__ = [
    "MaternChain",
    "STATE_SPACE_NUS",
    "state_space_exact",
    "outlier_log_density_rows",
    "kalman_log_likelihood",
    "kalman_smoother",
    "gbp_log_likelihood",
    "gbp_robust_log_likelihood",
]

_LOG_2PI = math.log(2.0 * math.pi)
STATE_SPACE_NUS = (1.5, 2.5)
_DIM = 3


def state_space_exact(angles: Tensor, nu: float, distance: str) -> bool:
    """``True`` when the Matérn(``nu``) kernel of ``distance`` over ``angles (B,)`` is exactly a
    Gauss-Markov chain in angle order: ``nu`` in (3/2, 5/2) and the distance is the arc length
    along the scan (``"unwrapped"``, or ``"arc"`` when ``max - min <= pi``, where the wrapped
    arc equals it). The chordal distance is never Markov."""
    if float(nu) not in STATE_SPACE_NUS:
        return False
    if distance == "unwrapped":
        return True
    if distance == "arc":
        if angles.numel() < 2:
            return True
        span = float(angles.max() - angles.min())
        return span <= math.pi
    return False


def _normalised_model(nu: float, dtype, device) -> tuple[Tensor, Tensor]:
    """``(G, P)``: ``F = lambda G`` and ``P_inf = sigma_f^2 P`` in normalised coordinates, padded
    to three dimensions."""
    if nu == 2.5:
        g = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -3.0, -3.0]]
        p = [[1.0, 0.0, -1.0 / 3.0], [0.0, 1.0 / 3.0, 0.0], [-1.0 / 3.0, 0.0, 1.0]]
    elif nu == 1.5:
        g = [[0.0, 1.0, 0.0], [-1.0, -2.0, 0.0], [0.0, 0.0, -1.0]]
        p = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    else:
        raise ValueError(f"state-space form needs nu in {STATE_SPACE_NUS}, got {nu}")
    return (torch.tensor(g, dtype=dtype, device=device), torch.tensor(p, dtype=dtype, device=device))


class MaternChain:
    """The discretised state-space model of a Matérn range process over a set of beam angles.

    Built once per angle set and hyper-parameters (shared by every particle).

    Args:
        angles: ``(B,)`` beam angles (radians, any order).
        nu: 1.5 or 2.5.
        lengthscale: ``l`` (radians; a float or 0-dim tensor, e.g. a GPyTorch kernel's value).
        outputscale: ``sigma_f^2`` (m^2).
        dtype: dtype of the chain (float64 default).

    Attributes:
        order: ``(B,)`` permutation sorting the angles ascending (``None`` if already sorted).
        transitions: ``(B, 3, 3)`` ``A_i`` from beam ``i - 1`` to ``i`` (``A_0 = I``).
        process_noise: ``(B, 3, 3)`` ``Q_i`` (``Q_0 = 0``).
        initial: ``(3, 3)`` ``P_inf`` (the prior at the first beam).
    """

    def __init__(self, angles: Tensor, nu: float, lengthscale: Union[float, Tensor],
                 outputscale: Union[float, Tensor], dtype: torch.dtype = torch.float64) -> None:
        if angles.dim() != 1 or angles.numel() < 1:
            raise ValueError(f"angles must be (B,) with B >= 1, got {tuple(angles.shape)}")
        ls = torch.as_tensor(lengthscale, dtype=dtype, device=angles.device).reshape(())
        os_ = torch.as_tensor(outputscale, dtype=dtype, device=angles.device).reshape(())
        for name, val in (("lengthscale", ls), ("outputscale", os_)):
            val = float(val.detach())
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"MaternChain: {name} must be positive and finite, got {val}")
        a = angles.to(dtype)
        if a.numel() > 1 and bool((a[1:] < a[:-1]).any()):
            self.order: Optional[Tensor] = torch.argsort(a)
            a = a[self.order]
        else:
            self.order = None
        self.nu = float(nu)
        self.num_beams = a.numel()
        g, p = _normalised_model(self.nu, dtype, a.device)
        lam = math.sqrt(2.0 * self.nu) / ls
        gaps = torch.diff(a, prepend=a[:1])  # (B,), gap 0 before the first beam
        a_mat = torch.linalg.matrix_exp((lam * gaps)[:, None, None] * g)  # (B, 3, 3)
        p_inf = os_ * p
        q = p_inf - a_mat @ p_inf @ a_mat.mT
        self.transitions = a_mat
        self.process_noise = 0.5 * (q + q.mT)
        self.initial = p_inf
        self.sorted_angles = a

    def tensors(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(transitions, process_noise, initial)``."""
        return self.transitions, self.process_noise, self.initial

    def sort(self, x: Tensor) -> Tensor:
        """Columns of ``x (..., B)`` in ascending angle order."""
        return x if self.order is None else x[..., self.order]

    def unsort(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`sort`."""
        if self.order is None:
            return x
        out = torch.empty_like(x)
        out[..., self.order] = x
        return out

    def covariance(self) -> Tensor:
        """The implied ``(B, B)`` prior covariance of ``f`` at the (input-order) angles: for
        ``i >= j`` (sorted), ``k_ij = H A_i ... A_{j+1} P_inf H^T`` (a check of the chain against
        the kernel module; ``O(B^2)``)."""
        b = self.num_beams
        k = torch.empty(b, b, dtype=self.initial.dtype, device=self.initial.device)
        for j in range(b):
            col = self.initial[:, 0].clone()  # Cov(s_i, f_j) for i = j (stationary)
            k[j, j] = col[0]
            for i in range(j + 1, b):
                col = self.transitions[i] @ col
                k[i, j] = k[j, i] = col[0]
        if self.order is not None:
            inv = torch.argsort(self.order)
            k = k[inv][:, inv]
        return k


# ---------------------------------------------------------------------------- torch reference
def _expand_rows(x: Tensor, n: int) -> Tensor:
    return x.expand(n, x.shape[-1]) if x.dim() == 1 or x.shape[0] == 1 else x


def kalman_log_likelihood(chain: MaternChain, y: Tensor, noise: Tensor, observed: Optional[Tensor] = None,
                          sorted_input: bool = False) -> Tensor:
    r"""``log N(y_obs; 0, K_obs + diag(noise_obs))``: the GP marginal likelihood by Kalman filtering.

    Args:
        chain: the discretised process.
        y: ``(N, B)`` observations minus the prior mean.
        noise: ``(N, B)`` observation noise variances (positive where observed).
        observed: optional ``(N, B)`` / ``(B,)`` bool; unobserved beams are skipped.
        sorted_input: ``y``, ``noise``, ``observed`` are already in ascending angle order.

    Returns:
        ``(N,)`` log-likelihoods, the sum of the innovations' log-densities. Plain PyTorch
        (differentiable); use :func:`gbp_log_likelihood` for the GBP's hot path.
    """
    if not sorted_input:
        y, noise = chain.sort(y), chain.sort(noise)
        observed = None if observed is None else chain.sort(observed)
    n, b = y.shape
    dt = chain.initial.dtype
    y, noise = y.to(dt), noise.to(dt)
    obs = None if observed is None else _expand_rows(observed, n)
    x = torch.zeros(n, _DIM, dtype=dt, device=y.device)
    p = chain.initial.expand(n, _DIM, _DIM)
    ll = torch.zeros(n, dtype=dt, device=y.device)
    for i in range(b):
        if i:
            a = chain.transitions[i]
            x = x @ a.mT
            p = a @ p @ a.mT + chain.process_noise[i]
        s = p[:, 0, 0] + noise[:, i]
        e = y[:, i] - x[:, 0]
        if obs is not None:
            o = obs[:, i]
            s = torch.where(o, s, torch.ones_like(s))
            e = torch.where(o, e, torch.zeros_like(e))
        k = p[:, :, 0] / s[:, None]
        x_new = x + k * e[:, None]
        p_new = p - (k[:, :, None] * k[:, None, :]) * s[:, None, None]
        term = -0.5 * (e * e / s + torch.log(s) + _LOG_2PI)
        if obs is None:
            x, p, ll = x_new, p_new, ll + term
        else:
            x = torch.where(o[:, None], x_new, x)
            p = torch.where(o[:, None, None], p_new, p)
            ll = ll + torch.where(o, term, torch.zeros_like(term))
    return ll


def kalman_smoother(chain: MaternChain, y: Tensor, noise: Tensor, observed: Optional[Tensor] = None,
                    sorted_input: bool = False) -> tuple[Tensor, Tensor]:
    """Posterior mean and variance of ``f`` at every beam: forward filter + RTS smoother.

    Args as :func:`kalman_log_likelihood` (``y`` without the prior mean). Returns ``mean (N, B)``
    and ``var (N, B)`` of the latent ``f`` (add the noise for a new reading), in the input order.
    """
    if not sorted_input:
        y, noise = chain.sort(y), chain.sort(noise)
        observed = None if observed is None else chain.sort(observed)
    n, b = y.shape
    dt = chain.initial.dtype
    y, noise = y.to(dt), noise.to(dt)
    obs = torch.ones(n, b, dtype=torch.bool, device=y.device) if observed is None else _expand_rows(observed, n)
    x = torch.zeros(n, _DIM, dtype=dt, device=y.device)
    p = chain.initial.expand(n, _DIM, _DIM)
    xf, pf, xp, pp = [], [], [], []
    for i in range(b):
        if i:
            a = chain.transitions[i]
            x = x @ a.mT
            p = a @ p @ a.mT + chain.process_noise[i]
        xp.append(x)
        pp.append(p)
        o = obs[:, i]
        s = torch.where(o, p[:, 0, 0] + noise[:, i], torch.ones_like(noise[:, i]))
        e = torch.where(o, y[:, i] - x[:, 0], torch.zeros_like(x[:, 0]))
        k = p[:, :, 0] / s[:, None]
        x = torch.where(o[:, None], x + k * e[:, None], x)
        p = torch.where(o[:, None, None], p - (k[:, :, None] * k[:, None, :]) * s[:, None, None], p)
        xf.append(x)
        pf.append(p)
    mean = torch.empty(n, b, dtype=dt, device=y.device)
    var = torch.empty(n, b, dtype=dt, device=y.device)
    xs, ps = xf[-1], pf[-1]
    mean[:, -1], var[:, -1] = xs[:, 0], ps[:, 0, 0]
    for i in range(b - 1, 0, -1):
        a = chain.transitions[i]
        # J = Pf_{i-1} A^T Pp_i^{-1}  <=>  Pp_i J^T = A Pf_{i-1}
        jt = torch.linalg.solve(pp[i], a @ pf[i - 1])
        j = jt.mT
        xs = xf[i - 1] + ((xs - xp[i])[:, None, :] @ jt)[:, 0, :]
        ps = pf[i - 1] + j @ (ps - pp[i]) @ jt
        mean[:, i - 1], var[:, i - 1] = xs[:, 0], ps[:, 0, 0]
    return chain.unsort(mean), chain.unsort(var)


def _uw_inputs(rbar: Tensor, v: Tensor, z: Tensor, valid: Tensor, mean: Tensor, samples: int):
    """The two Kalman filters' data of the (u, w) decomposition (module docstring): at an
    invalid beam neither the reading nor the cast is observed (the scan without that beam)."""
    s = float(samples)
    n = rbar.shape[0]
    z = _expand_rows(z, n)
    valid = _expand_rows(valid, n)
    y_r = rbar - mean[:, None]
    n_r = v / s
    zz = torch.where(valid, z, rbar)
    y_w = (s * rbar + zz) / (s + 1.0) - mean[:, None]
    n_w = v / (s + 1.0)
    c = v * (1.0 + 1.0 / s)
    u = zz - rbar
    indep = torch.where(valid, -0.5 * (u * u / c + torch.log(c) + _LOG_2PI), torch.zeros_like(u)).sum(-1)
    return y_r, n_r, y_w, n_w, indep, valid


def gbp_log_likelihood(chain: MaternChain, rbar: Tensor, v: Tensor, z: Tensor, valid: Tensor, mean: Tensor,
                       samples: int, backend: str = "auto") -> Tensor:
    """``log p(z_valid | rbar)`` of the local GBP, exactly (the (u, w) form of the module docstring).

    Args:
        chain: the range process over the beam angles.
        rbar: ``(N, B)`` replicate means of the casts (input angle order).
        v: ``(N, B)`` noise variance of one replicate (= of a new reading) per beam.
        z: ``(N, B)`` or ``(B,)`` (shared) observed ranges; entries at invalid beams are ignored.
        valid: ``(N, B)`` or ``(B,)`` bool, the beams that are scored; at the others neither
            the reading nor the cast is used (exactly the model of the scan without them).
        mean: ``(N,)`` constant prior mean of each local model.
        samples: ``S``.
        backend: ``"auto"`` (Numba for CPU tensors without gradients), ``"numba"``, ``"torch"``.

    Returns:
        ``(N,)`` log-likelihoods in the chain's dtype.
    """
    dt = chain.initial.dtype
    rbar, v, mean = rbar.to(dt), v.to(dt), mean.to(dt)
    z = z.to(dt)
    if _numba_backend(backend, rbar, v, z, mean, *chain.tensors()):
        from gbptorch.gp.state_space_kernels import uw_log_likelihood

        sync_threads()
        return uw_log_likelihood(chain, chain.sort(rbar), chain.sort(v), chain.sort(z), chain.sort(valid),
                                 mean, int(samples))
    y_r, n_r, y_w, n_w, indep, valid = _uw_inputs(rbar, v, z, valid, mean, samples)
    n = rbar.shape[0]
    both = kalman_log_likelihood(chain, torch.cat([y_w, y_r]), torch.cat([n_w, n_r]), torch.cat([valid, valid]))
    return indep + both[:n] - both[n:]


def gbp_robust_log_likelihood(chain: MaternChain, rbar: Tensor, v: Tensor, z: Tensor, valid: Tensor,
                              mean: Tensor, samples: int, outlier_probability: float,
                              log_outlier_density: Union[float, Tensor], backend: str = "auto",
                              return_responsibilities: bool = False):
    r"""The outlier-robust ``log p(z_valid | rbar)``: sequential mixture in reverse angle order.

    Each valid reading ``z_i``, given the casts and the readings at larger angles, is an inlier
    of the local GBP's conditional ``N(m_i, s_i)`` with probability ``1 - eps`` or an outlier of
    density ``u``; the state is updated with the inlier responsibility ``rho_i`` and moment-
    matched (module docstring). ``eps = 0`` gives :func:`gbp_log_likelihood` exactly.

    Args: as :func:`gbp_log_likelihood`, plus ``outlier_probability`` (``eps`` in [0, 1)),
    ``log_outlier_density`` (``log u``: a float, an ``(N,)`` tensor, or an ``(N, B)`` tensor of
    per-reading outlier densities in the input angle order) and
    ``return_responsibilities``: also return the ``(N, B)`` *outlier* responsibilities
    ``1 - rho_i`` (0 at invalid beams; the E step of the outlier rate's EM).
    """
    eps = float(outlier_probability)
    if not (math.isfinite(eps) and 0.0 <= eps < 1.0):
        raise ValueError(f"outlier_probability must be in [0, 1), got {outlier_probability}")
    dt = chain.initial.dtype
    rbar, v, mean, z = rbar.to(dt), v.to(dt), mean.to(dt), z.to(dt)
    n = rbar.shape[0]
    log_u = outlier_log_density_rows(chain, log_outlier_density, n, dt, rbar.device)
    if _numba_backend(backend, rbar, v, z, mean, log_u, *chain.tensors()):
        from gbptorch.gp.state_space_kernels import robust_log_likelihood

        sync_threads()
        out = robust_log_likelihood(chain, chain.sort(rbar), chain.sort(v), chain.sort(z), chain.sort(valid),
                                    mean, int(samples), eps, log_u, responsibilities=return_responsibilities)
        return (out[0], chain.unsort(out[1])) if return_responsibilities else out[0]
    log_u = log_u.expand(n, rbar.shape[-1]).contiguous()
    ll, resp = _robust_torch(chain, chain.sort(rbar), chain.sort(v), chain.sort(_expand_rows(z, n)),
                             chain.sort(_expand_rows(valid, n)), mean, float(samples), eps, log_u)
    return (ll, chain.unsort(resp)) if return_responsibilities else ll


def outlier_log_density_rows(chain: MaternChain, log_outlier_density: Union[float, Tensor], n: int,
                             dtype: torch.dtype, device) -> Tensor:
    """``log u`` (a float, ``(N,)`` per pose or ``(N, B)`` per reading in the input angle order)
    as rows in sorted angle order: ``(1, B)`` shared by every pose, or ``(N, B)``."""
    log_u = torch.as_tensor(log_outlier_density, dtype=dtype, device=device)
    b = chain.num_beams
    if log_u.numel() == 1:
        return log_u.reshape(1, 1).expand(1, b)
    return (log_u.reshape(-1, 1) if log_u.dim() <= 1 else chain.sort(log_u)).expand(n, b)


def _numba_backend(backend: str, *tensors: Tensor) -> bool:
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    if backend == "torch":
        return False
    ok = use_numba(*tensors) and all(t.dtype == torch.float64 for t in tensors)
    if backend == "numba" and not ok:
        raise ValueError("backend='numba' needs Numba, float64 CPU tensors and no gradients")
    return ok


def _robust_torch(chain: MaternChain, rbar: Tensor, v: Tensor, z: Tensor, valid: Tensor, mean: Tensor,
                  s: float, eps: float, log_u: Tensor) -> tuple[Tensor, Tensor]:
    """Reference implementation of :func:`gbp_robust_log_likelihood` (sorted inputs)."""
    n, b = rbar.shape
    dt = rbar.dtype
    y = rbar - mean[:, None]
    zc = z - mean[:, None]
    noise = v / s
    # pass 1: forward filter on the casts, keeping the filtered moments
    x = torch.zeros(n, _DIM, dtype=dt, device=rbar.device)
    p = chain.initial.expand(n, _DIM, _DIM)
    xf, pf = [], []
    for i in range(b):
        if i:
            a = chain.transitions[i]
            x = x @ a.mT
            p = a @ p @ a.mT + chain.process_noise[i]
        o = valid[:, i]
        sk = p[:, 0, 0] + noise[:, i]
        k = p[:, :, 0] / sk[:, None]
        x = torch.where(o[:, None], x + k * (y[:, i] - x[:, 0])[:, None], x)
        p = torch.where(o[:, None, None], p - (k[:, :, None] * k[:, None, :]) * sk[:, None, None], p)
        xf.append(x)
        pf.append(p)
    # pass 2: backward over the readings on the chain f | rbar
    log_in = math.log1p(-eps)
    log_out = (math.log(eps) + log_u) if eps > 0 else None  # (N, B)
    mu, sig = xf[-1], pf[-1]
    ll = torch.zeros(n, dtype=dt, device=rbar.device)
    resp = torch.zeros(n, b, dtype=dt, device=rbar.device)
    for i in range(b - 1, -1, -1):
        o = valid[:, i]
        sk = sig[:, 0, 0] + v[:, i]
        sk = torch.where(o, sk, torch.ones_like(sk))
        e = torch.where(o, zc[:, i] - mu[:, 0], torch.zeros_like(sk))
        l_in = -0.5 * (e * e / sk + torch.log(sk) + _LOG_2PI)
        if log_out is None:
            term, rho = l_in, torch.ones_like(l_in)
        else:
            term = torch.logaddexp(log_in + l_in, log_out[:, i])
            rho = torch.exp(log_in + l_in - term)
        ll = ll + torch.where(o, term, torch.zeros_like(term))
        resp[:, i] = torch.where(o, 1.0 - rho, torch.zeros_like(rho))
        k = sig[:, :, 0] / sk[:, None]
        c = rho * sk - rho * (1.0 - rho) * e * e
        mu = torch.where(o[:, None], mu + (rho * e)[:, None] * k, mu)
        sig = torch.where(o[:, None, None], sig - c[:, None, None] * (k[:, :, None] * k[:, None, :]), sig)
        if i:
            a = chain.transitions[i]
            pp = a @ pf[i - 1] @ a.mT + chain.process_noise[i]
            xp = xf[i - 1] @ a.mT
            jt = torch.linalg.solve(pp, a @ pf[i - 1])  # J^T
            mu = xf[i - 1] + ((mu - xp)[:, None, :] @ jt)[:, 0, :]
            sig = pf[i - 1] + jt.mT @ (sig - pp) @ jt
    return ll, resp
