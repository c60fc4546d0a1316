"""The GBP against float64 GPyTorch references (design notes §4.5, §4.6).

(a) the replicate-reduced local GBP, scored by the default state-space (Kalman) solver, == a
    plain GPyTorch ``ExactGP`` on all ``S x B`` casts with the model's own kernel module;
(b) the state-space solver, the dense batched Cholesky path and the model's ``"gpytorch"``
    solver == a batch ``(P,)`` GPyTorch ``ExactGP`` on the reduced data, to 1e-8 relative;
(c) on office() and cluttered(): the GBP log-likelihood peaks at (near) the true pose and is
    smoother around it than the beam model's.

The paper's model throughout: casts, no outlier term, untempered, unknown cells as the caster
has them.
"""

from __future__ import annotations

import contextlib
import math
import warnings

import gpytorch
import pytest
import torch

from gbptorch.gp.batched import (
    NotPositiveDefiniteError, cholesky_jitter, masked_smooth_log_noise, reduced_posterior,
    replicate_log_likelihood_correction,
)
from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel
from gbptorch.models.gbp import GBPModel
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import BruteForceCaster, small_test_grid

DT = torch.float64
HYPER = dict(range_lengthscale=0.17, range_outputscale=1.7, noise_mean=-4.5, noise_lengthscale=0.25,
             noise_outputscale=1.9, noise_noise=0.6, variance_floor=2e-4)
PAPER = dict(moments="casts", outlier_probability=0.0, effective_beams=None, unknown_cells="caster")


def paper_model(caster, samples=16, distance="unwrapped", **kw):
    return GBPModel(caster, hyperparameters=dict(HYPER, distance=distance), samples=samples,
                    moment_options=dict(samples=samples), **{**PAPER, **kw})


def _matern52(d, lengthscale, outputscale):
    """The test's own Matérn 5/2 of a distance matrix (the reference of the kernel modules)."""
    s = math.sqrt(5.0) * d / lengthscale
    return outputscale * (1.0 + s + s * s / 3.0) * torch.exp(-s)


def _posterior(model, ranges, angles):
    """The dense local posterior ``mu* (P, B)``, ``Sigma* (P, B, B)`` from casts ``(P, S, B)``."""
    s = ranges.shape[1]
    rbar, v, m = model.density.local_model(ranges.mean(1), ranges.var(1), angles, model.caster.range_max)
    return reduced_posterior(model.hyper.range_kernel_matrix(angles), rbar, v, s, m)


class _GP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, mean, kernel):
        super().__init__(x, y, likelihood)
        self.mean_module, self.covar_module = mean, kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _t(x):
    # GPyTorch setters turn a Python float into a float32 tensor first: pass float64 tensors
    return torch.tensor(x, dtype=DT)


def _rel(a, b):
    return float((a - b).abs().max() / b.abs().max())


@contextlib.contextmanager
def _exact():
    """Exact Cholesky everywhere (no CG / Lanczos), no gradients."""
    with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False), \
            gpytorch.settings.max_cholesky_size(10 ** 6), gpytorch.settings.fast_pred_var(False):
        yield


@pytest.fixture(scope="module")
def setup():
    grid = small_test_grid()
    model = paper_model(BruteForceCaster(grid, 5.0), sigma_x=(0.05, 0.05, 0.03))
    angles = beam_angles(31, 1.5 * math.pi, dtype=DT)
    poses = torch.tensor([[1.1, 1.0, 0.4], [2.9, 1.6, -2.0], [0.3, 2.2, 1.3]], dtype=DT)
    g = torch.Generator().manual_seed(0)
    ranges = model.cast_samples(model.sample_poses(poses, generator=g), angles)  # (P, S, B)
    truth = model.caster.cast(poses + torch.tensor([0.02, -0.01, 0.01], dtype=DT), angles)
    obs = (truth + 0.03 * torch.randn(truth.shape, generator=g, dtype=DT)).clamp(0.05, 5.0)
    return model, angles, poses, ranges, obs


def _kernels(model, distance=None):
    distance = model.hyper.distance if distance is None else distance
    rk = gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=2.5, distance=distance)).to(DT)
    rk.base_kernel.lengthscale = _t(HYPER["range_lengthscale"])
    rk.outputscale = _t(HYPER["range_outputscale"])
    nk = gpytorch.kernels.ScaleKernel(AngularRBFKernel(distance=distance)).to(DT)
    nk.base_kernel.lengthscale = _t(HYPER["noise_lengthscale"])
    nk.outputscale = _t(HYPER["noise_outputscale"])
    return rk, nk


def _reference_noise(model, angles, r):
    """The noise GP in GPyTorch: ConstantMean(m_g), SE kernel, GaussianLikelihood(s_g^2), trained
    on the empirical log-variances; v = exp(posterior mean at the beam angles)."""
    _, nk = _kernels(model)
    z = torch.log(r.var(0) + HYPER["variance_floor"])
    x = angles[:, None]
    lik = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    lik.noise = _t(HYPER["noise_noise"])
    mean = gpytorch.means.ConstantMean().to(DT)
    mean.constant = _t(HYPER["noise_mean"])
    gp = _GP(x, z, lik, mean, nk).to(DT).eval()
    with _exact():
        return torch.exp(gp(x).mean)


def test_kernels_match_gpytorch(setup):
    """The model's kernel modules == gbptorch's GPyTorch kernels == GPyTorch's MaternKernel /
    RBFKernel on the raw angle (the unwrapped distance is the 1-D Euclidean one) and, for the
    chordal distance, on the (cos, sin) embedding; the Matérn formula agrees too."""
    model0, angles, *_ = setup
    a = angles
    lin = gpytorch.kernels.MaternKernel(nu=2.5).to(DT)
    lin.lengthscale = _t(HYPER["range_lengthscale"])
    with torch.no_grad():
        k0 = model0.hyper.range_kernel_matrix(a)
        assert _rel(k0, HYPER["range_outputscale"] * lin(a[:, None]).to_dense()) < 1e-12
        un = _matern52((a[:, None] - a[None]).abs(), HYPER["range_lengthscale"], HYPER["range_outputscale"])
        assert _rel(un, k0) < 1e-12
    model = paper_model(model0.caster, distance="chordal")
    rk, nk = _kernels(model)
    emb = torch.stack([torch.cos(a), torch.sin(a)], -1)
    mat = gpytorch.kernels.MaternKernel(nu=2.5).to(DT)
    mat.lengthscale = _t(HYPER["range_lengthscale"])
    rbf = gpytorch.kernels.RBFKernel().to(DT)
    rbf.lengthscale = _t(HYPER["noise_lengthscale"])
    with torch.no_grad():
        k = model.hyper.range_kernel_matrix(a)
        assert _rel(k, rk(a[:, None]).to_dense()) < 1e-12
        assert _rel(k, HYPER["range_outputscale"] * mat(emb).to_dense()) < 1e-12
        kg = model.hyper.noise_kernel_matrix(a)
        assert _rel(kg, nk(a[:, None]).to_dense()) < 1e-12
        assert _rel(kg, HYPER["noise_outputscale"] * rbf(emb).to_dense()) < 1e-12
        rka, _ = _kernels(model, "arc")
        d = (torch.remainder(a[:, None] - a[None] + math.pi, 2 * math.pi) - math.pi).abs()
        arc = _matern52(d, HYPER["range_lengthscale"], HYPER["range_outputscale"])
        assert _rel(arc, rka(a[:, None]).to_dense()) < 1e-12


def test_reduced_equals_full_data_exact_gp(setup):
    """(a) The replicate-reduced GBP (state-space solver) == GPyTorch ExactGP on all S x B points."""
    model, angles, poses, ranges, obs = setup
    assert model.solver_for(angles) == "state_space"
    s, b = ranges.shape[1:]
    mu, cov = _posterior(model, ranges, angles)
    scan = LaserScan(obs, angles, 0.02, 5.0)
    ll = model.log_likelihood_from_casts(scan, ranges)
    rk, _ = _kernels(model)
    errs = []
    for p in range(poses.shape[0]):
        r = ranges[p]
        v = _reference_noise(model, angles, r)
        x_full = angles[None, :].expand(s, b).reshape(-1, 1)
        y_full = r.reshape(-1)
        lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v.repeat(s)).to(DT)
        mean = gpytorch.means.ConstantMean().to(DT)
        mean.constant = _t(float(r.mean()))
        gp = _GP(x_full, y_full, lik, mean, rk).to(DT)
        gp.eval()
        lik.eval()
        with _exact():
            pred = lik(gp(angles[:, None]), noise=v)  # test noise v at the B test angles
            ref_mu, ref_cov = pred.mean, pred.covariance_matrix
            ref_ll = gpytorch.distributions.MultivariateNormal(ref_mu, ref_cov).log_prob(obs[p])
            # and the marginal likelihood: full data == reduced + the replicate correction
            gp.train()
            lik.train()
            full = lik(gp(x_full)).log_prob(y_full)
        k = model.hyper.range_kernel_matrix(angles)
        red = torch.distributions.MultivariateNormal(
            torch.full((b,), float(r.mean()), dtype=DT), k + torch.diag(v / s)).log_prob(r.mean(0))
        corr = replicate_log_likelihood_correction(r, v)
        errs.append((_rel(mu[p], ref_mu), _rel(cov[p], ref_cov), abs(float(ll[p] - ref_ll)) / abs(float(ref_ll)),
                     abs(float(red + corr - full)) / abs(float(full))))
    errs = torch.tensor(errs)
    print("max relative errors (mean, cov, log-lik, marginal-lik):", errs.max(0).values.tolist())
    assert bool((errs < 1e-6).all()), errs


def test_noise_smoother_matches_gpytorch_noise_gp(setup):
    """The noise levels (the noise GP's posterior mean; low-rank smoother in eval mode, the dense
    one in train mode) == a GPyTorch ExactGP on the log-variances."""
    model, angles, _, ranges, _ = setup
    z = torch.log(ranges[0].var(0) + HYPER["variance_floor"])[None]
    ref = _reference_noise(model, angles, ranges[0])
    assert _rel(model.hyper.noise_levels(z, angles)[0], ref) < 1e-10
    model.hyper.train()
    try:
        assert _rel(model.hyper.noise_levels(z, angles)[0].detach(), ref) < 1e-10
    finally:
        model.hyper.eval()
    mask = torch.ones_like(z, dtype=torch.bool)
    assert _rel(model.hyper.noise_levels(z, angles, mask=mask)[0], ref) < 1e-10


def test_batched_path_equals_batch_gpytorch_exact_gp(setup):
    """(b) Hand-written batched Cholesky path == batch (P,) GPyTorch ExactGP on the reduced data."""
    model, angles, poses, ranges, obs = setup
    p, s, b = ranges.shape
    mu, cov = _posterior(model, ranges, angles)
    rbar = ranges.mean(1)
    z = torch.log(ranges.var(1) + HYPER["variance_floor"])
    # noise: a batch (P,) noise GP
    rk, nk = _kernels(model)
    x = angles[None, :, None].expand(p, b, 1)
    nlik = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    nlik.noise = _t(HYPER["noise_noise"])
    nmean = gpytorch.means.ConstantMean().to(DT)
    nmean.constant = _t(HYPER["noise_mean"])
    ngp = _GP(x, z, nlik, nmean, nk).to(DT).eval()
    with _exact():
        v = torch.exp(ngp(x).mean)
    m = rbar.mean(-1, keepdim=True)
    lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v / s).to(DT)
    gp = _GP(x, rbar - m, lik, gpytorch.means.ZeroMean(), rk).to(DT)
    gp.eval()
    lik.eval()
    with _exact():
        pred = lik(gp(x), noise=v)
        ref_mu, ref_cov = pred.mean + m, pred.covariance_matrix
        ref_ll = gpytorch.distributions.MultivariateNormal(ref_mu, ref_cov).log_prob(obs)
    scan = LaserScan(obs, angles, 0.02, 5.0)
    ll = model.log_likelihood_from_casts(scan, ranges)  # state space
    ll_dense = paper_model(model.caster, solver="dense").log_likelihood_from_casts(scan, ranges)
    ll_gp = paper_model(model.caster, solver="gpytorch").log_likelihood_from_casts(scan, ranges)
    e = (_rel(mu, ref_mu), _rel(cov, ref_cov), _rel(ll, ref_ll), _rel(ll_dense, ref_ll), _rel(ll_gp, ref_ll))
    print("vs GPyTorch batch ExactGP, max relative errors (mean, cov, state-space, dense, gpytorch solver):", e)
    assert max(e) < 1e-8, e


def test_masked_beams_are_the_model_without_them(setup):
    """A NaN beam drops out: the shared-mask path (subset angles) and the per-pose masked path
    (identity embedding) both equal a GPyTorch ExactGP built on the remaining beams only."""
    model, angles, poses, ranges, obs = setup
    bad = torch.tensor([2, 3, 11, 20, 30])
    keep = torch.tensor([i for i in range(angles.numel()) if i not in set(bad.tolist())])
    r = obs.clone()
    r[:, bad] = math.nan
    shared = model.log_likelihood_from_casts(LaserScan(r, angles, 0.02, 5.0), ranges)
    r2 = r.clone()
    r2[0, 0] = math.nan  # pose 0 differs -> per-pose masked path
    per_pose = model.log_likelihood_from_casts(LaserScan(r2, angles, 0.02, 5.0), ranges)
    sub = model.log_likelihood_from_casts(LaserScan(obs[:, keep], angles[keep], 0.02, 5.0), ranges[..., keep])
    assert _rel(shared, sub) < 1e-12
    assert _rel(per_pose[1:], sub[1:]) < 1e-9
    keep0 = keep[keep != 0]
    sub0 = model.log_likelihood_from_casts(LaserScan(obs[:1, keep0], angles[keep0], 0.02, 5.0), ranges[:1, :, keep0])
    assert _rel(per_pose[:1], sub0) < 1e-9


# ---------------------------------------------------------------------------- (c) maps
SIGMA_HIT_EM = 0.05  # the beam model's sigma_hit at the level EM learns from scans at known poses


def _map_case(name, trials=3):
    from gbptorch.maps.synthetic import cluttered, office
    from gbptorch.raycast import CASTERS, make_caster

    grid = office() if name == "office" else cluttered()
    caster = make_caster("marching" if "marching" in CASTERS else "exact", grid, 10.0)
    g = torch.Generator().manual_seed(7)
    angles = beam_angles(61, math.pi)
    cases = []
    for _ in range(trials):
        true = grid.sample_free_poses(1, generator=g, clearance=0.5)[0]
        z = caster.cast(true[None], angles)[0]
        z = torch.where(z >= 10.0, torch.full_like(z, math.inf), z + 0.01 * torch.randn(z.shape, generator=g))
        cases.append((true, LaserScan(z, angles, 0.05, 10.0)))
    return caster, cases


def _drops(model, scan, true):
    """Log-likelihood drop from the truth to the mean of +-10 cm in x, y and +-0.05 rad."""
    offs = torch.zeros(9, 3)
    for axis, step in enumerate((0.1, 0.1, 0.05)):
        offs[3 * axis, axis], offs[3 * axis + 2, axis] = -step, step
    with torch.no_grad():
        ll = model.log_likelihood(scan, true[None] + offs).double()
    return torch.stack([ll[3 * a + 1] - 0.5 * (ll[3 * a] + ll[3 * a + 2]) for a in range(3)])


@pytest.mark.parametrize("name", ["office", "cluttered"])
def test_peak_and_smoothness_vs_beam_model(name):
    """(c) With 61 beams the GBP (default hyper-parameters, sigma_x = 5 cm / 0.02 rad) peaks
    near the truth on a 5 x 5 grid of 5 cm steps, and its log-likelihood drops less
    at +-10 cm / +-0.05 rad than the beam model's (sigma_hit as EM learns it at known poses),
    averaged over 3 true poses and the 3 axes."""
    from gbptorch.models import BeamModel

    caster, cases = _map_case(name)
    gbp = GBPModel(caster, **{**PAPER, "samples": 16, "moment_options": dict(samples=16), "sigma_x": (0.05, 0.05, 0.02)})
    gbp64 = GBPModel(caster, **{**PAPER, "samples": 64, "moment_options": dict(samples=64), "sigma_x": (0.05, 0.05, 0.02)})
    beam = BeamModel(caster, sigma_hit=SIGMA_HIT_EM)
    beam_default = BeamModel(caster)
    step = torch.tensor([-0.1, -0.05, 0.0, 0.05, 0.1])
    gx, gy = torch.meshgrid(step, step, indexing="ij")
    grid_offs = torch.stack([gx.reshape(-1), gy.reshape(-1), torch.zeros(25)], -1)
    dg, db, dd = [], [], []
    for true, scan in cases:
        # near the truth: the grid maximum within 5 cm (one step) of it and the truth within
        # 5 nats of the maximum. With S = 16 the Monte Carlo error of the local model moves the
        # maximum by a step now and then (up to 11 nats at one office pose), so this check uses
        # S = 64; along corridor-like directions the surface is flat anyway.
        with torch.no_grad():
            ll = gbp64.log_likelihood(scan, true[None] + grid_offs)
        best = grid_offs[int(torch.argmax(ll))]
        assert float(best[:2].abs().max()) <= 0.05 + 1e-6, (name, true, ll)
        assert float(ll.max() - ll[12]) < 5.0, (name, true, ll)
        dg.append(_drops(gbp, scan, true))
        db.append(_drops(beam, scan, true))
        dd.append(_drops(beam_default, scan, true))
    dg, db, dd = torch.stack(dg), torch.stack(db), torch.stack(dd)
    print(f"\n{name}: mean log-lik drop at +-10 cm / +-0.05 rad (x, y, theta): GBP {dg.mean(0).tolist()}, "
          f"beam(sigma_hit={SIGMA_HIT_EM}) {db.mean(0).tolist()}, beam(default 0.2) {dd.mean(0).tolist()}")
    assert float(dg.mean()) < float(db.mean())
    assert int((dg < db).sum()) >= 6  # of 9 (pose, axis) pairs


@pytest.mark.parametrize("num_beams", [31, 181])
def test_state_space_equals_dense_solver(num_beams):
    """The state-space solver == the dense covariance form (== GPyTorch, tests above), with and
    without the outlier mixture."""
    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    angles = beam_angles(num_beams, 1.5 * math.pi, dtype=DT)
    poses = torch.tensor([[1.1, 1.0, 0.4], [2.9, 1.6, -2.0], [0.3, 2.2, 1.3], [1.5, 0.2, 3.0]], dtype=DT)
    scan = LaserScan(caster.cast(poses[:1] + 0.02, angles)[0], angles, 0.02, 5.0)
    for eps in (0.0, 0.05):
        lls = {solver: paper_model(caster, samples=8, solver=solver, outlier_probability=eps).log_likelihood(scan, poses)
               for solver in ("dense", "state_space", "auto")}
        assert _rel(lls["state_space"], lls["dense"]) < 1e-9
        assert _rel(lls["auto"], lls["state_space"]) == 0.0


# ------------------------------------------------------------------------------ cholesky_jitter
def _escalated_cholesky(a: torch.Tensor) -> torch.Tensor:
    """Reference: plain Cholesky, else the first relative jitter 1e-10 ... 1e-4 that works."""
    lower, info = torch.linalg.cholesky_ex(a)
    if int(info) == 0:
        return lower
    scale = a.diagonal().mean().abs()
    for j in (1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4):
        lower, info = torch.linalg.cholesky_ex(a + j * scale * torch.eye(a.shape[-1], dtype=a.dtype))
        if int(info) == 0:
            return lower
    raise AssertionError("reference: not positive definite")


def test_cholesky_jitter_escalates_per_matrix_relative_to_its_scale():
    g = torch.Generator().manual_seed(0)
    n = 6
    q = torch.randn(4, n, n, generator=g, dtype=DT)
    a = q @ q.mT + n * torch.eye(n, dtype=DT)  # positive definite
    low_rank = torch.randn(2, n, 2, generator=g, dtype=DT)
    a[1] = 100.0 * (low_rank[0] @ low_rank[0].mT)  # rank 2, scale 100: needs jitter
    a[3] = 1e-6 * (low_rank[1] @ low_rank[1].mT)  # rank 2, scale 1e-6
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the jitter attempts are silent
        lower = cholesky_jitter(a.reshape(2, 2, n, n)).reshape(4, n, n)
    torch.testing.assert_close(lower[[0, 2]], torch.linalg.cholesky(a[[0, 2]]), rtol=0, atol=0)
    for i in (1, 3):
        ref = _escalated_cholesky(a[i])
        scale = float(a[i].diagonal().mean())
        added = (lower[i] @ lower[i].mT - a[i]) / scale  # j * I, the same j as the reference's
        added_ref = (ref @ ref.mT - a[i]) / scale
        j = float(added_ref.diagonal().mean())
        assert 1e-11 < j <= 1.1e-4, i
        torch.testing.assert_close(added, j * torch.eye(n, dtype=DT), rtol=0, atol=1e-3 * j)


def test_cholesky_jitter_error_names_the_matrix():
    n = 4
    a = torch.eye(n, dtype=DT).repeat(3, 4, 1, 1)
    a[2, 1, 0, 0] = -1.0  # indefinite at flattened index 2 * 4 + 1 = 9
    with pytest.raises(NotPositiveDefiniteError, match=r"^noise GP: covariance not positive definite for pose "
                                                       r"index 9 \(flattened batch index; 1 matrices failed\)"):
        cholesky_jitter(a, name="noise GP")
    with pytest.raises(NotPositiveDefiniteError, match=r"pose index 109 "):
        cholesky_jitter(a, index_offset=100)
    a[2, 1, 0, 0] = 1.0
    a[1, 3, 2, 1] = math.nan  # lower triangle: the factorisation fails
    with pytest.raises(NotPositiveDefiniteError, match=r"^GBP: covariance has NaN or infinite entries for pose "
                                                       r"index 7 "):
        cholesky_jitter(a)


def test_callers_name_the_matrix_that_is_not_positive_definite():
    """reduced_posterior / masked_smooth_log_noise pass their name and the batch index on."""
    b = 5
    angles = torch.linspace(-1.0, 1.0, b, dtype=DT)
    k = torch.exp(-0.5 * (angles[:, None] - angles[None]) ** 2 / 0.3 ** 2)
    v = torch.full((3, b), 0.01, dtype=DT)
    v[1, 2] = -50.0  # a negative noise variance: K + D is indefinite for element 1
    with pytest.raises(NotPositiveDefiniteError, match=r"range GP: covariance not positive definite for pose index 1"):
        reduced_posterior(k, torch.ones(3, b, dtype=DT), v, 4, torch.ones(3, dtype=DT), name="range GP")
    mask = torch.ones(3, b, dtype=torch.bool)
    mask[1, 2] = False  # the masked angle's entry is replaced by the identity: fine
    reduced_posterior(k, torch.ones(3, b, dtype=DT), v, 4, torch.ones(3, dtype=DT), mask=mask)
    with pytest.raises(NotPositiveDefiniteError, match=r"GBP noise GP: covariance not positive definite for pose "
                                                       r"index 0"):
        masked_smooth_log_noise(torch.zeros(2, b, dtype=DT), -k, 0.1, 0.0, torch.ones(2, b, dtype=torch.bool))
