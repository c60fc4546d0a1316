"""Resampling schemes: unbiased counts, variance ordering, dead particles, ESS."""

import math

import pytest
import torch

from gbptorch.filters.resampling import (SCHEMES, effective_sample_size, normalize_log_weights, resample,
                                         systematic)

METHODS = ["systematic", "stratified", "multinomial"]


def _weights(p=50, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(p, generator=g, dtype=torch.float64) ** 3
    w[::7] = 0.0  # dead particles
    return w / w.sum()


@pytest.mark.parametrize("method", METHODS)
def test_unbiased_counts(method):
    w = _weights()
    p, reps = w.numel(), 2000
    g = torch.Generator().manual_seed(1)
    counts = torch.zeros(p, dtype=torch.float64)
    sq = torch.zeros(p, dtype=torch.float64)
    for _ in range(reps):
        c = torch.bincount(resample(torch.log(w), method, generator=g), minlength=p).double()
        counts += c
        sq += c * c
    mean = counts / reps
    var = sq / reps - mean ** 2
    expected = p * w
    # multinomial variance p w (1 - w) bounds every scheme's; 5-sigma tolerance
    tol = 5 * torch.sqrt(p * w * (1 - w) / reps) + 1e-9
    assert ((mean - expected).abs() <= tol).all()
    assert (mean[w == 0] == 0).all()
    if method == "systematic":  # each particle drawn floor(P w) or ceil(P w) times
        assert (var <= 0.25 + 1e-9).all()


def test_variance_ordering():
    w = _weights(200, seed=2)
    g = torch.Generator().manual_seed(3)

    def total_var(method):
        cs = torch.stack([torch.bincount(resample(torch.log(w), method, generator=g), minlength=200).double()
                          for _ in range(500)])
        return float(cs.var(0).sum())

    assert total_var("systematic") <= total_var("stratified") <= total_var("multinomial")


def test_n_and_aliases_and_errors():
    lw = torch.log(_weights())
    assert resample(lw, "low_variance", n=123, generator=torch.Generator().manual_seed(0)).shape == (123,)
    assert SCHEMES["low_variance"] is systematic
    with pytest.raises(ValueError):
        resample(lw, "nope")
    with pytest.raises(ValueError):
        systematic(torch.zeros(0))


def test_all_minus_inf_is_uniform_and_never_nan():
    lw = torch.full((10,), -math.inf)
    assert torch.allclose(normalize_log_weights(lw).exp(), torch.full((10,), 0.1))
    lw = torch.tensor([float("nan"), 0.0, -math.inf])
    assert torch.allclose(normalize_log_weights(lw).exp(), torch.tensor([0.0, 1.0, 0.0]))
    idx = systematic(lw, generator=torch.Generator().manual_seed(0))
    assert (idx == 1).all()


def test_ess_and_float32_large_p():
    assert abs(float(effective_sample_size(torch.zeros(100))) - 100) < 1e-3
    lw = torch.full((100,), -math.inf)
    lw[3] = 0.0
    assert abs(float(effective_sample_size(lw)) - 1.0) < 1e-6
    w = torch.tensor([0.5, 0.25, 0.25])
    assert abs(float(effective_sample_size(torch.log(w))) - 1 / (0.25 + 2 * 0.0625)) < 1e-5
    # float32 log-weights at P = 200k: the last particles are still reachable
    p = 200_000
    lw = torch.zeros(p, dtype=torch.float32)
    idx = systematic(lw, generator=torch.Generator().manual_seed(0))
    assert torch.equal(torch.sort(idx).values, torch.arange(p))


# ------------------------------------------------------------------------------ adaptive tempering
def test_tempering_exponent_keeps_the_requested_ess():
    from gbptorch.filters.resampling import effective_sample_size, tempering_exponent

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2000, generator=g, dtype=torch.float64)
    prior = torch.zeros(2000, dtype=torch.float64)
    ll = -0.5 * (x / 0.01) ** 2  # far sharper than the particles' spread
    assert float(effective_sample_size(prior + ll)) < 60  # ~28 expected (formula below)
    beta = tempering_exponent(prior, ll, 200.0)
    assert 0 < beta < 1
    assert float(effective_sample_size(prior + beta * ll)) == pytest.approx(200.0, rel=0.01)
    # a Gaussian likelihood of std 0.01 tempered by beta is one of std 0.01 / sqrt(beta); for a
    # standard normal cloud the ESS share of N(0, s^2) weights is sqrt(1 + 2/s^2) / (1 + 1/s^2)
    s = 0.01 / math.sqrt(beta)
    assert math.sqrt(1 + 2 / s ** 2) / (1 + 1 / s ** 2) == pytest.approx(0.1, rel=0.25)  # 2000 draws
    assert tempering_exponent(prior, -0.5 * x ** 2, 200.0) == 1.0  # the full update keeps it
    ll[:10] = -math.inf
    beta = tempering_exponent(prior, ll, 200.0)
    assert float(effective_sample_size(prior + torch.where(torch.isfinite(ll), beta * ll, ll))) >= 199.0
