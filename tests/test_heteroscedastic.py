"""Tests for gbptorch.gp.heteroscedastic (most likely heteroscedastic GP, alternating fit)."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch

from gbptorch.gp import heteroscedastic
from gbptorch.gp.heteroscedastic import ConstantMeanExactGP, MostLikelyHeteroscedasticGP, fit_exact_gp, lbfgs
from gbptorch.gp.kernels import AngularMaternKernel

DT = torch.float64


def make_data(n: int, g: torch.Generator, hetero: bool):
    """Angles uniform on the circle; smooth range function; noise std 0.05 on one half of the
    circle and 0.8 on the other (smooth tanh transition), or constant 0.3."""
    x = (torch.rand(n, 1, generator=g, dtype=DT) * 2 - 1) * math.pi
    a = x[:, 0]
    f = 3 + torch.sin(a) + 0.5 * torch.cos(2 * a)
    if hetero:
        w = 0.5 * (1 + torch.tanh(3 * torch.sin(a)))
        std = torch.exp(math.log(0.05) + (math.log(0.8) - math.log(0.05)) * w)
    else:
        std = torch.full_like(a, 0.3)
    return x, f + std * torch.randn(n, generator=g, dtype=DT), std


def nlpd(mean, var, y) -> float:
    return (0.5 * torch.log(2 * math.pi * var) + 0.5 * (y - mean) ** 2 / var).mean().item()


def homo_nlpd(gp: MostLikelyHeteroscedasticGP, x, y) -> float:
    h = gp.homoscedastic_gp
    h.eval()
    with torch.no_grad():
        p = h.likelihood(h(x))  # GaussianLikelihood: homoscedastic noise, no test-noise pitfall
    return nlpd(p.mean, p.variance, y)


@pytest.fixture(scope="module")
def hetero_fit():
    g = torch.Generator().manual_seed(0)
    x, y, _ = make_data(200, g, hetero=True)
    xt, yt, st = make_data(1000, g, hetero=True)
    return MostLikelyHeteroscedasticGP().fit(x, y), (x, y), (xt, yt, st)


@pytest.fixture(scope="module")
def const_fit():
    g = torch.Generator().manual_seed(1)
    x, y, _ = make_data(200, g, hetero=False)
    xt, yt, _ = make_data(1000, g, hetero=False)
    # at most 60 L-BFGS steps per fit (default 200): the same fit (log marginal likelihoods
    # -63.3938, -64.4017, -66.2369 either way), in half the time
    return MostLikelyHeteroscedasticGP(max_steps=60).fit(x, y), (x, y), (xt, yt)


def test_heteroscedastic_beats_homoscedastic(hetero_fit):
    gp, _, (xt, yt, st) = hetero_fit
    m, vf, vn = gp.predict(xt)
    het, hom = nlpd(m, vf + vn, yt), homo_nlpd(gp, xt, yt)
    # measured (seed 0, n = 200): hetero -0.159, homo 0.721 nats/point -> margin 0.88
    assert hom - het > 0.2, (het, hom)
    # the learned noise follows the truth: low where std = 0.05, high where std = 0.8
    low = gp.noise_variance(torch.tensor([[-math.pi / 2]], dtype=DT)).sqrt().item()
    high = gp.noise_variance(torch.tensor([[math.pi / 2]], dtype=DT)).sqrt().item()
    assert low < 0.1 and high > 0.4, (low, high)


def test_constant_noise_matches_homoscedastic(const_fit):
    gp, _, (xt, yt) = const_fit
    m, vf, vn = gp.predict(xt)
    het, hom = nlpd(m, vf + vn, yt), homo_nlpd(gp, xt, yt)
    # measured (seed 1, n = 200): hetero 0.2129, homo 0.2132 nats/point
    assert abs(het - hom) < 0.05, (het, hom)
    # learned noise almost constant (std 0.3 true)
    s = gp.noise_variance(torch.linspace(-math.pi, math.pi, 50, dtype=DT)).sqrt()
    assert (s.max() / s.min()).item() < 1.5
    assert 0.2 < s.mean().item() < 0.4


@pytest.mark.parametrize("which", ["hetero_fit", "const_fit"])
def test_marginal_likelihood_non_decreasing(which, request):
    gp = request.getfixturevalue(which)[0]
    hist = gp.history
    assert hist[0].iteration == 0 and len(hist) >= 2
    kept = [r.log_marginal_likelihood for r in hist[1:] if r.accepted]
    assert len(kept) >= 1
    assert all(b >= a for a, b in zip(kept, kept[1:]))
    # only the last iteration may be rejected (the loop stops there), and the best one is kept
    assert all(r.accepted for r in hist[1:-1])
    assert gp.log_marginal_likelihood() == pytest.approx(max(kept), rel=1e-8)
    assert gp.hyperparameters()["log_marginal_likelihood"] == pytest.approx(max(kept), rel=1e-12)
    if which == "hetero_fit":  # input-dependent noise explains the data much better
        assert kept[-1] > hist[0].log_marginal_likelihood + 50


# --------------------------------------------------------------------------------------------
# float64 reference
# --------------------------------------------------------------------------------------------
def chordal(a, b):
    return 2 * np.abs(np.sin((a[:, None] - b[None, :]) / 2))


def matern52(D):
    return (1 + np.sqrt(5) * D + 5 * D**2 / 3) * np.exp(-np.sqrt(5) * D)


def test_float64_reference(hetero_fit):
    gp, (x, y), (xt, _, _) = hetero_fit
    hp = gp.hyperparameters()
    X, Y, XT = x[:, 0].numpy(), y.numpy(), xt[:200, 0].numpy()
    z = gp.z_.numpy()
    # noise GP: g = m_g + K_g (K_g + s_g^2 I)^-1 (z - m_g), squared exponential of chordal distance
    kg = lambda a, b: hp["noise_outputscale"] * np.exp(-0.5 * (chordal(a, b) / hp["noise_lengthscale"]) ** 2)
    alpha_g = np.linalg.solve(kg(X, X) + hp["noise_noise"] * np.eye(len(X)), z - hp["noise_mean"])
    v_train = np.exp(hp["noise_mean"] + kg(X, X) @ alpha_g)
    v_test = np.exp(hp["noise_mean"] + kg(XT, X) @ alpha_g)
    # range GP with fixed noise: mu = m + K* A^-1 (y - m), var = k** - diag(K* A^-1 K*^T)
    k = lambda a, b: hp["range_outputscale"] * matern52(chordal(a, b) / hp["range_lengthscale"])
    A = k(X, X) + np.diag(v_train)
    Ks = k(XT, X)
    mu = hp["range_mean"] + Ks @ np.linalg.solve(A, Y - hp["range_mean"])
    var = hp["range_outputscale"] - np.einsum("ij,ji->i", Ks, np.linalg.solve(A, Ks.T))

    m, vf, vn = gp.predict(xt[:200])
    assert m.dtype == DT
    np.testing.assert_allclose(m.numpy(), mu, rtol=1e-8)
    np.testing.assert_allclose(vf.numpy(), var, rtol=1e-8, atol=1e-10 * hp["range_outputscale"])
    np.testing.assert_allclose(vn.numpy(), v_test, rtol=1e-8)
    np.testing.assert_allclose(gp.noise_variance(x).numpy(), v_train, rtol=1e-8)
    # log marginal likelihood of the kept range GP
    L = np.linalg.cholesky(A)
    r = np.linalg.solve(L, Y - hp["range_mean"])
    lml = -0.5 * r @ r - np.log(np.diag(L)).sum() - 0.5 * len(X) * math.log(2 * math.pi)
    assert gp.log_marginal_likelihood() == pytest.approx(lml, rel=1e-8)


def test_predictions_use_test_input_noise(hetero_fit):
    """FixedNoiseGaussianLikelihood reuses the training noise for a same-size test set unless
    noise= is passed; predictions must use the noise GP at the *test* inputs."""
    gp, (x, _), _ = hetero_fit
    xt = torch.remainder(x + 1.3 + math.pi, 2 * math.pi) - math.pi  # same size as training set
    m, vf, vn = gp.predict(xt)
    v_train = gp.noise_variance(x)
    torch.testing.assert_close(vn, gp.noise_variance(xt))
    assert (vn - v_train).abs().max() > 0.1  # noise really differs between the two input sets
    pd = gp.predictive_distribution(xt)
    torch.testing.assert_close(pd.variance, vf + vn, rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(pd.mean, m)
    # the pitfall this guards against: without noise= the training noise is silently used
    rgp = gp.range_gp
    rgp.eval()
    with torch.no_grad():
        naive = rgp.likelihood(rgp(xt)).variance
    torch.testing.assert_close(naive, vf + v_train, rtol=1e-6, atol=1e-10)
    assert not torch.allclose(naive, pd.variance)
    # and a test set of another size works (1-D input accepted as (m,))
    m2, vf2, vn2 = gp.predict(xt[:7, 0])
    assert m2.shape == vf2.shape == vn2.shape == (7,)
    torch.testing.assert_close(gp.predictive_distribution(xt[:7]).variance, vf2 + vn2, rtol=1e-8, atol=1e-12)


def test_hyperparameters_are_plain(hetero_fit):
    hp = hetero_fit[0].hyperparameters()
    for key in ("range_mean", "range_lengthscale", "range_outputscale", "noise_mean", "noise_lengthscale",
                "noise_outputscale", "noise_noise", "homoscedastic_noise", "log_marginal_likelihood"):
        assert isinstance(hp[key], float) and math.isfinite(hp[key]), key
    assert hp["range_nu"] == 2.5 and hp["range_distance"] == "chordal" and hp["noise_kernel"] == "AngularRBFKernel"


def test_replicated_inputs_two_dims():
    """GBP-style data: S scans at the same B (azimuth, elevation) angles; ARD kernels."""
    import gpytorch

    from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel

    g = torch.Generator().manual_seed(3)
    B, S = 12, 8
    az = torch.linspace(-1.5, 1.5, B, dtype=DT)
    ang = torch.stack([az, 0.1 * torch.ones(B, dtype=DT)], -1)  # B x 2
    std = torch.where(az > 0, 0.5, 0.05).to(DT)
    r = 4 + torch.cos(az) + std * torch.randn(S, B, generator=g, dtype=DT)  # S x B
    x, y = ang.repeat(S, 1), r.reshape(-1)  # S*B points, B distinct inputs
    gp = MostLikelyHeteroscedasticGP(
        range_kernel=gpytorch.kernels.ScaleKernel(AngularMaternKernel(ard_num_dims=2)),
        noise_kernel=gpytorch.kernels.ScaleKernel(AngularRBFKernel(ard_num_dims=2)),
    ).fit(x, y)
    v = gp.noise_variance(ang)
    assert v.shape == (B,)
    assert v[az > 0.5].min() > 5 * v[az < -0.5].max()
    hp = gp.hyperparameters()
    assert isinstance(hp["range_lengthscale"], list) and len(hp["range_lengthscale"]) == 2


def test_errors():
    gp = MostLikelyHeteroscedasticGP()
    with pytest.raises(RuntimeError, match="not fitted"):
        gp.predict(torch.zeros(3, 1, dtype=DT))
    with pytest.raises(ValueError):
        gp.fit(torch.zeros(5, 1, dtype=DT), torch.zeros(4, dtype=DT))
    with pytest.raises(ValueError):
        gp.fit(torch.zeros(5, 1, dtype=DT), torch.tensor([0, 1, float("nan"), 2, 3], dtype=DT))
    with pytest.raises(ValueError):
        MostLikelyHeteroscedasticGP(residual_variance="sampled")
    with pytest.raises(ValueError, match="optimizer must be 'lbfgs' or 'adam'"):
        MostLikelyHeteroscedasticGP(optimizer="sgd")


# ------------------------------------------------------------------------------ optimiser
class _NanGradientKernel(gpytorch.kernels.ScaleKernel):
    """A scaled Matérn kernel whose covariance is finite but whose outputscale gradient is NaN
    (``0 * d sqrt(u) / du`` at ``u = 0``): the objective is finite, the first step is not."""

    def forward(self, x1, x2, **kw):
        k = gpytorch.kernels.ScaleKernel.forward(self, x1, x2, **kw).to_dense()
        return k * (1 + 0 * torch.sqrt(self.outputscale - self.outputscale))


def _small_gp(y: torch.Tensor, kernel=None) -> ConstantMeanExactGP:
    x = torch.linspace(-1, 1, y.numel(), dtype=DT)[:, None]
    lik = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    kernel = kernel if kernel is not None else gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=2.5))
    return ConstantMeanExactGP(x, y, lik, kernel).to(DT)


def test_lbfgs_minimises_and_raises_on_a_non_finite_objective():
    w = torch.zeros(2, dtype=DT, requires_grad=True)
    target = torch.tensor([1.0, -2.0], dtype=DT)
    assert lbfgs([w], lambda: ((w - target) ** 2).sum(), 50) == pytest.approx(0, abs=1e-14)
    torch.testing.assert_close(w.detach(), target)
    w = torch.ones(1, dtype=DT, requires_grad=True)
    with pytest.raises(FloatingPointError, match=r"L-BFGS fit of the offset: non-finite objective inf at evaluation 1"):
        lbfgs([w], lambda: (w / 0.0).sum(), 10, what="the offset")
    # finite at the start, non-finite once L-BFGS steps outside the domain: named, not skipped
    w = torch.full((1,), 0.5, dtype=DT, requires_grad=True)
    with pytest.raises(FloatingPointError, match=r"L-BFGS fit of a log barrier: non-finite objective nan"):
        lbfgs([w], lambda: (torch.log(1.0 - w) - 20.0 * w).sum(), 20, what="a log barrier")
    w = torch.zeros(1, dtype=DT, requires_grad=True)
    with pytest.raises(FloatingPointError, match=r"non-finite gradient of parameter 0 \(shape \(1,\)\) at evaluation"):
        lbfgs([w], lambda: torch.sqrt(w).sum(), 10)


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_fit_exact_gp_raises_on_a_non_finite_objective(optimizer, monkeypatch):
    """No silent switch of optimiser: NaN targets raise, naming the GP and the optimiser."""
    def no_adam(*args, **kwargs):
        raise AssertionError("Adam was used without being asked for")

    if optimizer == "lbfgs":
        monkeypatch.setattr(torch.optim, "Adam", no_adam)
    y = torch.sin(torch.linspace(0, 3, 12, dtype=DT))
    y[4] = math.nan
    name = "L-BFGS" if optimizer == "lbfgs" else "Adam"
    with pytest.raises(FloatingPointError, match=rf"{name} fit of the test GP: non-finite objective nan at evaluation"):
        fit_exact_gp(_small_gp(y), optimizer=optimizer, max_steps=5, what="the test GP")
    with pytest.raises(FloatingPointError, match=rf"{name} fit of the GP: non-finite gradient of parameter"):
        fit_exact_gp(_small_gp(y.nan_to_num(), _NanGradientKernel(AngularMaternKernel(nu=2.5))),
                     optimizer=optimizer, max_steps=5)


def test_fit_exact_gp_adam_when_asked_for():
    g = torch.Generator().manual_seed(0)
    y = torch.sin(3 * torch.linspace(-1, 1, 30, dtype=DT)) + 0.1 * torch.randn(30, generator=g, dtype=DT)
    gp = _small_gp(y)
    before = heteroscedastic.exact_log_marginal_likelihood(gp)
    after = fit_exact_gp(gp, optimizer="adam", max_steps=60, lr=0.05)
    assert math.isfinite(after) and after > before
    assert after == pytest.approx(heteroscedastic.exact_log_marginal_likelihood(gp), rel=1e-12)


def test_fits_name_the_gp_that_broke_down():
    """fit and fit_replicates raise FloatingPointError naming the step (no optimiser fallback)."""
    g = torch.Generator().manual_seed(2)
    x, y, _ = make_data(40, g, hetero=False)
    gp = MostLikelyHeteroscedasticGP(range_kernel=_NanGradientKernel(AngularMaternKernel(nu=2.5)), max_steps=5)
    with pytest.raises(FloatingPointError, match=r"L-BFGS fit of the homoscedastic range GP: non-finite gradient"):
        gp.fit(x, y)
    gp = MostLikelyHeteroscedasticGP(optimizer="adam", range_kernel=_NanGradientKernel(AngularMaternKernel(nu=2.5)),
                                     max_steps=5)
    with pytest.raises(FloatingPointError, match=r"Adam fit of the homoscedastic range GP: non-finite gradient"):
        gp.fit(x, y)
    b = 10
    angles = torch.linspace(-1.5, 1.5, b, dtype=DT)
    ranges = 3 + torch.cos(angles) + 0.1 * torch.randn(3, 4, b, generator=g, dtype=DT)
    gp = MostLikelyHeteroscedasticGP(range_kernel=_NanGradientKernel(AngularMaternKernel(nu=2.5)), max_steps=5)
    with pytest.raises(FloatingPointError, match=r"L-BFGS fit of the homoscedastic range GP \(replicates\)"):
        gp.fit_replicates(angles, ranges, gpytorch.means.ConstantMean().to(DT),
                          gpytorch.likelihoods.GaussianLikelihood().to(DT))


@pytest.mark.slow
def test_latent_residual_variance_underestimates_noise():
    """The "latent" variant (sigma_i^2 = var f only) is biased low in log noise and overfits:
    NLPD 1.00 vs 0.23 nats/point for the homoscedastic GP on constant-noise data (seed 1,
    n = 300). Fitted with Adam: with the noise driven towards zero, L-BFGS's line search steps
    to hyper-parameters whose covariance is not finite, which the fit reports as an error."""
    g = torch.Generator().manual_seed(1)
    x, y, _ = make_data(300, g, hetero=False)
    xt, yt, _ = make_data(1000, g, hetero=False)
    with pytest.raises(FloatingPointError, match="range GP .* non-finite covariance"):
        MostLikelyHeteroscedasticGP(residual_variance="latent").fit(x, y)
    gp = MostLikelyHeteroscedasticGP(residual_variance="latent", optimizer="adam").fit(x, y)
    m, vf, vn = gp.predict(xt)
    assert nlpd(m, vf + vn, yt) > homo_nlpd(gp, xt, yt) + 0.5
