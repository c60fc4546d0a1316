"""The one-pass Numba scoring of the local GBP (:mod:`gbptorch.gp.local_gbp_kernels`) against its
reference, the torch composition :meth:`GBPDensity.local_model` + the state-space density with the
torch backend, in every case the filters meet: with and without the outlier term, with
responsibilities, a shared or a per-pose scan, per-reading outlier densities, beams not in angle
order, the dense and the low-rank noise smoother, clamped expected ranges; NaN moments name the
pose."""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch._jit import HAVE_NUMBA
from gbptorch.gp.batched import NotPositiveDefiniteError
from gbptorch.gp.state_space import gbp_log_likelihood, gbp_robust_log_likelihood
from gbptorch.models.gbp.density import GBPDensity
from gbptorch.models.gbp.hyper import GBPHyperparameters

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba")

F64 = torch.float64


def _inputs(p=130, b=61, seed=0, fov=math.pi, shuffle=False):
    g = torch.Generator().manual_seed(seed)
    angles = torch.linspace(-fov / 2, fov / 2, b, dtype=F64)
    if shuffle:
        angles = angles[torch.randperm(b, generator=g)]
    mean = 0.5 + 4.0 * torch.rand(p, b, generator=g, dtype=F64)
    var = 1e-4 + 0.3 * torch.rand(p, b, generator=g, dtype=F64) ** 3
    obs = mean[0] + 0.05 * torch.randn(b, generator=g, dtype=F64)
    obs[::7] -= 1.5  # a few short readings for the outlier term
    return angles, mean, var, obs


def _density(**values):
    hyper = GBPHyperparameters(range_max=5.0, **values)
    hyper.eval()
    return GBPDensity(hyper)


def _reference(density, obs, mean, var, angles, samples, top, eps, log_u, responsibilities=False):
    """The torch composition, the torch backend of the state-space recursions."""
    rbar, v, m = density.local_model(mean, var, angles, top)
    chain = density.hyper.chain(angles)
    valid = torch.ones(angles.shape[0], dtype=torch.bool)
    if eps == 0.0 and not responsibilities:
        return gbp_log_likelihood(chain, rbar, v, obs, valid, m, samples, backend="torch")
    return gbp_robust_log_likelihood(chain, rbar, v, obs, valid, m, samples, eps, log_u, backend="torch",
                                     return_responsibilities=responsibilities)


def _fused(density, obs, mean, var, angles, samples, top, eps, log_u, responsibilities=False):
    valid = torch.ones(angles.shape[0], dtype=torch.bool)
    assert density._fused(mean, var, obs, valid)
    return density.log_prob(obs, valid, mean, var, angles, samples, top, eps, log_u,
                            return_responsibilities=responsibilities)


@pytest.mark.parametrize("eps", [0.0, 0.03])
@pytest.mark.parametrize("shuffle", [False, True])
def test_one_pass_equals_the_torch_composition(eps, shuffle):
    angles, mean, var, obs = _inputs(shuffle=shuffle)
    density = _density(range_offset=0.02)
    ref = _reference(density, obs, mean, var, angles, 8, 4.0, eps, -math.log(5.0))
    got = _fused(density, obs, mean, var, angles, 8, 4.0, eps, -math.log(5.0))
    assert bool((mean + 0.02 > 4.0).any())  # the clamp is exercised
    torch.testing.assert_close(got, ref, rtol=1e-11, atol=1e-9)


def test_responsibilities_and_per_reading_outlier_densities_equal_the_reference():
    angles, mean, var, obs = _inputs(p=70, shuffle=True)
    density = _density()
    g = torch.Generator().manual_seed(3)
    log_u = -math.log(5.0) + 0.5 * torch.rand(70, angles.shape[0], generator=g, dtype=F64)
    ll_ref, resp_ref = _reference(density, obs, mean, var, angles, 4, 5.0, 0.05, log_u, responsibilities=True)
    ll, resp = _fused(density, obs, mean, var, angles, 4, 5.0, 0.05, log_u, responsibilities=True)
    torch.testing.assert_close(ll, ll_ref, rtol=1e-11, atol=1e-9)
    torch.testing.assert_close(resp, resp_ref, rtol=1e-9, atol=1e-12)
    assert float(resp.max()) > 0.5  # the short readings are outliers


def test_per_pose_scans_and_the_dense_smoother():
    # 21 beams: the noise smoother keeps more than half of its components, so it is dense
    angles, mean, var, _ = _inputs(p=40, b=21, fov=math.radians(120))
    density = _density(noise_lengthscale=0.05)
    assert density.hyper.noise_smoother(angles).rank is None
    g = torch.Generator().manual_seed(5)
    obs = mean + 0.1 * torch.randn(mean.shape, generator=g, dtype=F64)
    for eps in (0.0, 0.02):
        ref = _reference(density, obs, mean, var, angles, 16, 5.0, eps, -math.log(5.0))
        got = _fused(density, obs, mean, var, angles, 16, 5.0, eps, -math.log(5.0))
        torch.testing.assert_close(got, ref, rtol=1e-11, atol=1e-9)


def test_a_pose_scores_the_same_alone_and_in_a_batch():
    angles, mean, var, obs = _inputs(p=200, b=181)
    density = _density()
    full = _fused(density, obs, mean, var, angles, 8, 5.0, 0.03, -math.log(5.0))
    for i in (0, 77, 199):
        one = _fused(density, obs, mean[i:i + 1], var[i:i + 1], angles, 8, 5.0, 0.03, -math.log(5.0))
        torch.testing.assert_close(one, full[i:i + 1], rtol=1e-13, atol=1e-11)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0])
def test_a_bad_moment_names_its_pose(bad):
    angles, mean, var, obs = _inputs(p=90)
    var = var.clone()
    var[71, 5] = bad  # a negative variance has no logarithm
    density = _density()
    valid = torch.ones(angles.shape[0], dtype=torch.bool)
    with pytest.raises(NotPositiveDefiniteError, match=r"pose index 71"):
        density.log_prob(obs, valid, mean, var, angles, 8, 5.0, 0.03, -math.log(5.0))
    mean = mean.clone()
    mean[12, 0] = math.nan
    with pytest.raises(NotPositiveDefiniteError, match=r"pose index 12"):
        density.log_prob(obs, valid, mean, var.clamp_min(0.0).nan_to_num(0.0, 0.0), angles, 8, 5.0, 0.0, 0.0)


def test_training_mode_and_float32_take_the_torch_path():
    angles, mean, var, obs = _inputs(p=8)
    density = _density()
    valid = torch.ones(angles.shape[0], dtype=torch.bool)
    density.hyper.train()
    assert not density._fused(mean, var, obs, valid)
    density.hyper.eval()
    assert not GBPDensity(density.hyper, dtype=torch.float32)._fused(mean, var, obs, valid)
    assert not density._fused(mean, var, obs, valid & (torch.arange(angles.shape[0]) != 3))


@pytest.mark.parametrize("b", [1, 5, 8, 13])
def test_fewer_beams_than_a_tile_and_responsibilities_without_outliers(b):
    angles, mean, var, obs = _inputs(p=70, b=b, fov=math.radians(60))
    density = _density()
    for eps in (0.0, 0.04):
        ll_ref, resp_ref = _reference(density, obs, mean, var, angles, 8, 5.0, eps, -math.log(5.0),
                                      responsibilities=True)
        ll, resp = _fused(density, obs, mean, var, angles, 8, 5.0, eps, -math.log(5.0), responsibilities=True)
        torch.testing.assert_close(ll, ll_ref, rtol=1e-11, atol=1e-9)
        torch.testing.assert_close(resp, resp_ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_bad_reading_or_an_infinite_mean_is_an_error_on_both_paths(bad):
    angles, mean, var, obs = _inputs(p=20)
    density = _density()
    valid = torch.ones(angles.shape[0], dtype=torch.bool)
    for i in (0, 30, angles.shape[0] - 1):  # the first sorted beam, too (the backward pass ends there)
        z = obs.clone()
        z[i] = bad
        with pytest.raises(NotPositiveDefiniteError, match=r"pose index 0"):
            density.log_prob(z, valid, mean, var, angles, 8, 5.0, 0.03, -math.log(5.0))
    m = mean.clone()
    m[4, 7] = math.inf
    with pytest.raises(NotPositiveDefiniteError, match=r"pose index 4"):
        density.log_prob(obs, valid, m, var, angles, 8, 5.0, 0.03, -math.log(5.0))
    density.hyper.train()  # the torch path does not clamp an infinite mean into a score either
    with torch.no_grad(), pytest.raises(NotPositiveDefiniteError, match=r"pose index 4"):
        density.log_prob(obs, valid, m, var, angles, 8, 5.0, 0.03, -math.log(5.0))


def test_the_one_pass_wrapper_checks_its_inputs():
    from gbptorch.gp.local_gbp_kernels import local_gbp_log_likelihood

    angles, mean, var, obs = _inputs(p=6, b=11)
    chain = _density().hyper.chain(angles)
    wd = torch.zeros_like(mean)
    with pytest.raises(ValueError, match="outlier probability"):
        local_gbp_log_likelihood(chain, mean, wd, -4.0, obs, 8, 0.0, 5.0, eps=-0.1)
    with pytest.raises(ValueError, match="must be"):
        local_gbp_log_likelihood(chain, mean, wd, -4.0, obs[:7], 8, 0.0, 5.0)
    with pytest.raises(ValueError, match="log outlier densities"):
        local_gbp_log_likelihood(chain, mean, wd, -4.0, obs, 8, 0.0, 5.0, eps=0.1, log_u=torch.zeros(3, 11))


def test_the_robust_numba_kernel_scores_a_nan_reading_nan():
    # the sequential mixture takes a NaN reading's Gaussian factor as 0 (an outlier); at the
    # first sorted beam nothing after it would turn the score NaN, so the kernel checks the readings
    angles, mean, var, obs = _inputs(p=9)
    density = _density()
    rbar, v, m = density.local_model(mean, var, angles, 5.0)
    z = obs.clone()
    z[0] = math.nan
    valid = torch.ones(angles.shape[0], dtype=torch.bool)
    ll = gbp_robust_log_likelihood(density.hyper.chain(angles), rbar, v, z, valid, m, 8, 0.05, -1.0, backend="numba")
    assert bool(torch.isnan(ll).all())
    valid[0] = False  # an unscored beam's reading is ignored
    ll = gbp_robust_log_likelihood(density.hyper.chain(angles), rbar, v, z, valid, m, 8, 0.05, -1.0, backend="numba")
    assert bool(torch.isfinite(ll).all())
