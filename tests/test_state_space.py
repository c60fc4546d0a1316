"""The state-space (Kalman) form of the local GBP against dense float64 references.

(a) the chain's implied covariance == the GPyTorch kernel module (``AngularMaternKernel`` with
    the unwrapped arc distance);
(b) ``log p(z | rbar)`` by the two Kalman filters of the (u, w) decomposition == the dense
    ``log N(z; mu*, Sigma*)``, relative difference <= 1e-9, 31 to 1,440 beams, fields of view up
    to 270 degrees, per-pose masks, non-uniform and unsorted angles; Numba == torch;
(c) the robust sequential score: ``eps = 0`` gives (b); ``eps > 0``: Numba == torch == a dense
    reverse-order implementation; normalised (integrates to one over a 2-beam scan); its gap
    to the exact 2^B-term mixture is small (enumerated);
(d) the RTS smoother == the dense posterior of ``f``.
"""

from __future__ import annotations

import functools
import itertools
import math

import gpytorch
import pytest
import torch

from gbptorch._jit import HAVE_NUMBA
from gbptorch.gp.kernels import AngularMaternKernel
from gbptorch.gp.state_space import (
    MaternChain,
    gbp_log_likelihood,
    gbp_robust_log_likelihood,
    kalman_log_likelihood,
    kalman_smoother,
    state_space_exact,
)

DT = torch.float64
LS, OS, S = 0.2, 2.0, 16
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba")


def _kernel(nu, angles, ls=LS, os_=OS):
    k = gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=nu, distance="unwrapped")).to(DT)
    k.base_kernel.lengthscale = torch.tensor(ls, dtype=DT)
    k.outputscale = torch.tensor(os_, dtype=DT)
    with torch.no_grad():
        return k(angles[:, None]).to_dense()


def _data(b, n, gen, fov=math.pi, shuffle=False, jitter=False, p_invalid=0.2):
    a = torch.linspace(-fov / 2, fov / 2, b, dtype=DT)
    if jitter:  # non-uniform spacing
        a = torch.sort(a + (torch.rand(b, generator=gen, dtype=DT) - 0.5) * (fov / b))[0]
    if shuffle:
        a = a[torch.randperm(b, generator=gen)]
    rbar = 3.0 + torch.cumsum(0.05 * torch.randn(n, b, generator=gen, dtype=DT), -1)
    v = torch.rand(n, b, generator=gen, dtype=DT) * 0.01 + 1e-4
    z = rbar + 0.05 * torch.randn(n, b, generator=gen, dtype=DT)
    valid = torch.rand(n, b, generator=gen) > p_invalid
    valid[:, 0] = True
    return a, rbar, v, z, valid, rbar.mean(-1)


def _dense(k, rbar, v, z, valid, m, s=S):
    """``log N(z_V; mu*_V, Sigma*_VV)`` of the GBP built on the valid beams only."""
    out = []
    for n in range(rbar.shape[0]):
        idx = valid[n].nonzero()[:, 0]
        kn, vn, rn = k[idx][:, idx], v[n, idx], rbar[n, idx]
        ln = torch.linalg.cholesky(kn + torch.diag(vn / s))
        mu = m[n] + kn @ torch.cholesky_solve((rn - m[n])[:, None], ln)[:, 0]
        cov = kn - kn @ torch.cholesky_solve(kn, ln) + torch.diag(vn)
        out.append(torch.distributions.MultivariateNormal(mu, cov).log_prob(z[n, idx]))
    return torch.stack(out)


def _rel(a, b):
    return float(((a - b) / b).abs().max())


@pytest.mark.parametrize("nu", [1.5, 2.5])
def test_chain_covariance_is_the_gpytorch_kernel(nu):
    gen = torch.Generator().manual_seed(0)
    a, *_ = _data(61, 1, gen, fov=1.5 * math.pi, shuffle=True, jitter=True)
    chain = MaternChain(a, nu, LS, OS)
    torch.testing.assert_close(chain.covariance(), _kernel(nu, a), rtol=0, atol=1e-13)


def test_exactness_rule():
    a180 = torch.linspace(-math.pi / 2, math.pi / 2, 5, dtype=DT)
    a270 = torch.linspace(-0.75 * math.pi, 0.75 * math.pi, 5, dtype=DT)
    assert state_space_exact(a180, 2.5, "arc") and state_space_exact(a270, 2.5, "unwrapped")
    assert not state_space_exact(a270, 2.5, "arc")  # the wrapped arc is not Markov beyond 180 deg
    assert not state_space_exact(a180, 2.5, "chordal") and not state_space_exact(a180, 0.5, "arc")


@functools.lru_cache(maxsize=None)
def _case(nu, b, fov):
    """The data of one (nu, beams, field of view) case and its dense reference (about 1 s at 1,440
    beams), computed once for both backends."""
    gen = torch.Generator().manual_seed(b)
    a, rbar, v, z, valid, m = _data(b, 3, gen, fov=fov, shuffle=(b == 181), jitter=(b == 361))
    return (a, rbar, v, z, valid, m), _dense(_kernel(nu, a), rbar, v, z, valid, m)


@pytest.mark.parametrize("nu", [1.5, 2.5])
@pytest.mark.parametrize("b,fov", [(31, math.pi), (181, math.pi), (361, 1.5 * math.pi), (1440, 1.5 * math.pi)])
@pytest.mark.parametrize("backend", ["torch", pytest.param("numba", marks=needs_numba)])
def test_state_space_equals_dense(nu, b, fov, backend):
    (a, rbar, v, z, valid, m), ref = _case(nu, b, fov)
    chain = MaternChain(a, nu, LS, OS)
    ll = gbp_log_likelihood(chain, rbar, v, z, valid, m, S, backend=backend)
    assert _rel(ll, ref) <= 1e-9
    if b > 361:  # the broadcasting checks below do not depend on the beam count (31 to 361 beams cover them)
        return
    # a shared scan (z, valid (B,)) == the same scan per pose
    shared = gbp_log_likelihood(chain, rbar, v, z[0], valid[0], m, S, backend=backend)
    per_pose = gbp_log_likelihood(chain, rbar, v, z[:1].expand_as(z), valid[:1].expand_as(valid), m, S,
                                  backend=backend)
    torch.testing.assert_close(shared, per_pose, rtol=1e-12, atol=1e-10)
    # per-pose readings with one shared validity mask, and the reverse
    mixed = gbp_log_likelihood(chain, rbar, v, z[:1].expand_as(z), valid[0], m, S, backend=backend)
    torch.testing.assert_close(mixed, shared, rtol=1e-12, atol=1e-10)
    mixed2 = gbp_log_likelihood(chain, rbar, v, z[0], valid[:1].expand_as(valid), m, S, backend=backend)
    torch.testing.assert_close(mixed2, shared, rtol=1e-12, atol=1e-10)
    rob = gbp_robust_log_likelihood(chain, rbar, v, z[:1].expand_as(z), valid[0], m, S, 0.1, -1.0, backend=backend)
    rob_ref = gbp_robust_log_likelihood(chain, rbar, v, z[0], valid[0], m, S, 0.1, -1.0, backend=backend)
    torch.testing.assert_close(rob, rob_ref, rtol=1e-12, atol=1e-10)


@needs_numba
def test_numba_equals_torch_and_masked_beams_drop_out():
    gen = torch.Generator().manual_seed(1)
    a, rbar, v, z, valid, m = _data(97, 300, gen, fov=1.2 * math.pi, shuffle=True)
    chain = MaternChain(a, 2.5, 0.15, 1.3)
    t = gbp_log_likelihood(chain, rbar, v, z, valid, m, 8, backend="torch")
    nb = gbp_log_likelihood(chain, rbar, v, z, valid, m, 8, backend="numba")
    torch.testing.assert_close(nb, t, rtol=1e-12, atol=1e-9)
    # an invalid beam is the scan without that beam (reading and cast)
    keep = valid[0].nonzero()[:, 0]
    sub = MaternChain(a[keep], 2.5, 0.15, 1.3)
    one = gbp_log_likelihood(sub, rbar[:1, keep], v[:1, keep], z[0, keep], torch.ones(keep.numel(), dtype=torch.bool),
                             m[:1], 8)
    torch.testing.assert_close(nb[:1], one, rtol=1e-11, atol=1e-9)


def test_kalman_gradient_matches_finite_differences():
    gen = torch.Generator().manual_seed(2)
    a, rbar, v, z, valid, m = _data(25, 2, gen)
    ls = torch.tensor(0.3, dtype=DT, requires_grad=True)

    def f(lsv):
        chain = MaternChain(a, 2.5, lsv, OS)
        return gbp_log_likelihood(chain, rbar, v, z, valid, m, S).sum()

    f(ls).backward()
    h = 1e-6
    fd = (f(torch.tensor(0.3 + h, dtype=DT)) - f(torch.tensor(0.3 - h, dtype=DT))) / (2 * h)
    assert float(ls.grad) == pytest.approx(float(fd), rel=1e-5)


# ---------------------------------------------------------------------------- robust score
def _dense_sequential(k, rbar, v, z, valid, m, eps, log_u, s=S):
    """Reverse-order sequential mixture with a dense B x B latent posterior (the reference of
    the state-space robust score: moment matching the joint Gaussian == matching the state)."""
    out = []
    for n in range(rbar.shape[0]):
        idx = valid[n].nonzero()[:, 0]
        kn, vn, rn, zn = k[idx][:, idx], v[n, idx], rbar[n, idx], z[n, idx]
        ln = torch.linalg.cholesky(kn + torch.diag(vn / s))
        mu = m[n] + kn @ torch.cholesky_solve((rn - m[n])[:, None], ln)[:, 0]
        sig = kn - kn @ torch.cholesky_solve(kn, ln)
        total = 0.0
        for i in range(idx.numel() - 1, -1, -1):
            sk = sig[i, i] + vn[i]
            e = zn[i] - mu[i]
            l_in = math.log1p(-eps) - 0.5 * (e * e / sk + torch.log(sk) + math.log(2 * math.pi))
            term = torch.logaddexp(l_in, torch.tensor(math.log(eps) + log_u, dtype=DT)) if eps > 0 else l_in
            rho = torch.exp(l_in - term)
            total = total + term
            kk = sig[:, i] / sk
            mu = mu + rho * e * kk
            sig = sig - (rho * sk - rho * (1 - rho) * e * e) * torch.outer(kk, kk)
        out.append(total)
    return torch.stack(out)


@pytest.mark.parametrize("backend", ["torch", pytest.param("numba", marks=needs_numba)])
def test_robust_score(backend):
    gen = torch.Generator().manual_seed(3)
    a, rbar, v, z, valid, m = _data(61, 4, gen, fov=1.5 * math.pi, shuffle=True)
    z[0, 10] += 3.0  # outliers
    z[2, 40:44] -= 2.0
    valid[0, 10] = True
    valid[2, 40:44] = True
    chain = MaternChain(a, 2.5, LS, OS)
    exact = gbp_log_likelihood(chain, rbar, v, z, valid, m, S)
    zero = gbp_robust_log_likelihood(chain, rbar, v, z, valid, m, S, 0.0, -math.log(10.0), backend=backend)
    assert _rel(zero, exact) <= 1e-9
    k = _kernel(2.5, a)
    order = torch.argsort(a)  # the reference walks the beams in angle order
    ref = _dense_sequential(k[order][:, order], rbar[:, order], v[:, order], z[:, order], valid[:, order], m,
                            0.05, -math.log(10.0))
    ll, resp = gbp_robust_log_likelihood(chain, rbar, v, z, valid, m, S, 0.05, -math.log(10.0), backend=backend,
                                         return_responsibilities=True)
    assert _rel(ll, ref) <= 1e-9
    assert bool((ll[[0, 2]] > exact[[0, 2]] + 100).all())  # the outliers cost far less under the mixture
    assert bool((ll[[1, 3]] < exact[[1, 3]]).all())  # a clean scan pays log(1 - eps) per beam
    assert float(resp[0, 10]) > 0.99 and bool((resp[2, 40:44] > 0.9).all())
    assert float(resp[~valid].abs().max()) == 0.0
    clean = torch.ones_like(resp, dtype=torch.bool)
    clean[0, 10] = False
    clean[2, 40:44] = False
    assert float(resp[clean & valid].median()) < 0.01


@needs_numba
def test_numba_robust_score_over_blocks_without_responsibilities():
    """150 poses span several of the kernel's particle blocks (the last one partial): the Numba
    score equals the torch reference with and without responsibilities, and a shared outlier
    density equals the same value given per pose."""
    gen = torch.Generator().manual_seed(5)
    a, rbar, v, z, valid, m = _data(37, 150, gen, fov=math.pi, shuffle=True)
    z[7, 3] += 2.0
    valid[7, 3] = True
    chain = MaternChain(a, 2.5, LS, OS)
    ref, ref_resp = gbp_robust_log_likelihood(chain, rbar, v, z, valid, m, S, 0.05, -math.log(10.0), backend="torch",
                                              return_responsibilities=True)
    fast = gbp_robust_log_likelihood(chain, rbar, v, z, valid, m, S, 0.05, -math.log(10.0), backend="numba")
    per_pose = gbp_robust_log_likelihood(chain, rbar, v, z, valid, m, S, 0.05,
                                         torch.full((150,), -math.log(10.0), dtype=rbar.dtype), backend="numba")
    ll, resp = gbp_robust_log_likelihood(chain, rbar, v, z, valid, m, S, 0.05, -math.log(10.0), backend="numba",
                                         return_responsibilities=True)
    assert _rel(fast, ref) <= 1e-9 and _rel(per_pose, ref) <= 1e-9 and _rel(ll, ref) <= 1e-9
    assert float((resp - ref_resp).abs().max()) <= 1e-9 and float(resp[7, 3]) > 0.9


def test_robust_score_is_normalised_and_close_to_the_exact_mixture():
    """Two beams: the density integrates to one over z (quadrature on a grid that covers the
    outlier density's support); five beams: the gap to the enumerated 2^5-term mixture."""
    a = torch.tensor([-0.05, 0.05], dtype=DT)
    chain = MaternChain(a, 2.5, LS, OS)
    rbar = torch.tensor([[2.0, 2.1]], dtype=DT)
    v = torch.tensor([[0.02, 0.03]], dtype=DT)
    m = rbar.mean(-1)
    eps, u_max = 0.1, 5.0
    h = 0.01
    grid = torch.arange(0.5 * h, u_max, h, dtype=DT)
    zz = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    n = zz.shape[0]
    ll = gbp_robust_log_likelihood(chain, rbar.expand(n, 2), v.expand(n, 2), zz, torch.ones(n, 2, dtype=torch.bool),
                                   m.expand(n), S, eps, -math.log(u_max))
    # outside [0, u_max]^2 only the Gaussian parts have mass: they lie far inside here
    assert float(torch.exp(ll).sum() * h * h) == pytest.approx(1.0, abs=2e-3)

    gen = torch.Generator().manual_seed(4)
    a5, rbar5, v5, z5, _, m5 = _data(5, 6, gen)
    z5[1, 2] += 1.5
    z5[3, [0, 4]] -= 1.0
    valid5 = torch.ones(6, 5, dtype=torch.bool)
    k5 = _kernel(2.5, a5)
    approx = gbp_robust_log_likelihood(MaternChain(a5, 2.5, LS, OS), rbar5, v5, z5, valid5, m5, S, eps,
                                       -math.log(u_max))
    exact = []
    for n_ in range(6):
        terms = []
        for kk in range(6):
            for out in itertools.combinations(range(5), kk):
                inl = torch.tensor([i for i in range(5) if i not in out], dtype=torch.long)
                lp = kk * (math.log(eps) - math.log(u_max)) + inl.numel() * math.log1p(-eps)
                if inl.numel():
                    mask = torch.zeros(1, 5, dtype=torch.bool)
                    mask[0, inl] = True
                    # the exact mixture term: inliers jointly Gaussian given all casts
                    ln = torch.linalg.cholesky(k5 + torch.diag(v5[n_] / S))
                    mu = m5[n_] + k5 @ torch.cholesky_solve((rbar5[n_] - m5[n_])[:, None], ln)[:, 0]
                    cov = k5 - k5 @ torch.cholesky_solve(k5, ln) + torch.diag(v5[n_])
                    lp += float(torch.distributions.MultivariateNormal(mu[inl], cov[inl][:, inl]).log_prob(z5[n_, inl]))
                terms.append(lp)
        exact.append(torch.logsumexp(torch.tensor(terms, dtype=DT), 0))
    gap = (approx - torch.stack(exact)).abs()
    print("\nsequential mixture vs exact 2^5 mixture, |gap| (nats):", gap.tolist())
    assert float(gap.max()) < 0.5


# ---------------------------------------------------------------------------- smoother
def test_smoother_equals_dense_posterior():
    gen = torch.Generator().manual_seed(5)
    a, rbar, v, _, valid, m = _data(121, 3, gen, fov=1.5 * math.pi, shuffle=True)
    chain = MaternChain(a, 2.5, LS, OS)
    k = _kernel(2.5, a)
    mean, var = kalman_smoother(chain, rbar - m[:, None], v / S, valid)
    for n in range(3):
        idx = valid[n].nonzero()[:, 0]
        ln = torch.linalg.cholesky(k[idx][:, idx] + torch.diag(v[n, idx] / S))
        kx = k[:, idx]
        mu = kx @ torch.cholesky_solve((rbar[n, idx] - m[n])[:, None], ln)[:, 0]
        w = torch.linalg.solve_triangular(ln, kx.T, upper=False)
        vr = k.diagonal() - w.square().sum(0)
        torch.testing.assert_close(mean[n], mu, rtol=1e-8, atol=1e-9)
        torch.testing.assert_close(var[n], vr, rtol=1e-7, atol=1e-12)
    # the log-likelihood of the same filter == GPyTorch's marginal likelihood
    n_ = 0
    idx = valid[n_].nonzero()[:, 0]
    mvn = torch.distributions.MultivariateNormal(torch.zeros(idx.numel(), dtype=DT),
                                                 k[idx][:, idx] + torch.diag(v[n_, idx] / S))
    ll = kalman_log_likelihood(chain, rbar[:1] - m[:1, None], v[:1] / S, valid[:1])
    assert float(ll[0]) == pytest.approx(float(mvn.log_prob(rbar[n_, idx] - m[n_])), rel=1e-10)
