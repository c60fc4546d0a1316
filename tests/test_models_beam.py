import math

import pytest
import torch

from gbptorch.models import BeamModel, fit_beam_model, sample_beam_ranges
from gbptorch.models.beam import beam_component_log_densities, beam_log_density
from gbptorch.raycast import make_caster
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import BaseMeasurementModelTestCase, BruteForceCaster, simulate_scan, small_test_grid, torch_threads

TRUE = dict(w_hit=0.7, w_short=0.1, w_max=0.1, w_rand=0.1, sigma_hit=0.15, lambda_short=0.8)


class TestBeamModel(BaseMeasurementModelTestCase):
    def create_model(self, grid, dtype, device):
        return BeamModel(BruteForceCaster(grid.to(device), self.range_max), sigma_hit=0.05,
                         lambda_short=0.5).to(device)


class TestBeamModelMaxBin(BaseMeasurementModelTestCase):
    def create_model(self, grid, dtype, device):
        return BeamModel(BruteForceCaster(grid.to(device), self.range_max), w_hit=0.7, w_short=0.1, w_max=0.1,
                         w_rand=0.1, sigma_hit=0.05, max_bin=0.05).to(device)


# ---------------------------------------------------------------------- normalisation
def _total_mass(z_star, z_max, max_bin, weights, sigma, lam):
    """Quadrature over [0, z_max - max_bin) (pieces split at z*) + the max event's probability."""
    lw = torch.log(torch.tensor(weights, dtype=torch.float64))
    s, l = torch.tensor(sigma, dtype=torch.float64), torch.tensor(lam, dtype=torch.float64)
    top = z_max - max_bin
    zs_eff = max(z_star, 1e-3)  # p_short's floored support
    cuts = sorted({0.0, top, *[c for c in (z_star, zs_eff, z_star - 6 * sigma, z_star + 6 * sigma) if 0 < c < top]})
    nodes, wts = torch.tensor(_GL[0]), torch.tensor(_GL[1])
    mass = 0.0
    for a, b in zip(cuts[:-1], cuts[1:]):
        # Gauss-Legendre on 200 sub-intervals of each smooth piece
        edges = torch.linspace(a, b, 201, dtype=torch.float64)
        lo, hi = edges[:-1, None], edges[1:, None]
        z = (0.5 * (hi - lo) * nodes + 0.5 * (hi + lo)).reshape(-1)
        w = (0.5 * (hi - lo) * wts).reshape(-1)
        lp = beam_log_density(z, torch.full_like(z, z_star), torch.zeros_like(z, dtype=torch.bool), z_max, lw, s, l,
                              max_bin)
        mass += float((lp.exp() * w).sum())
    zm = torch.tensor([z_max], dtype=torch.float64)
    p_max = float(beam_log_density(zm, torch.tensor([z_star], dtype=torch.float64), torch.tensor([True]), z_max, lw,
                                   s, l, max_bin).exp())
    return mass + p_max


_GL = [[-0.906179845938664, -0.5384693101056831, 0.0, 0.5384693101056831, 0.906179845938664],
       [0.2369268850561891, 0.4786286704993665, 0.5688888888888889, 0.4786286704993665, 0.2369268850561891]]


@pytest.mark.parametrize("max_bin", [0.0, 0.1])
@pytest.mark.parametrize("z_star", [0.0, 1e-4, 0.02, 1.0, 4.5, 9.98, 10.0])
def test_density_integrates_to_one(z_star, max_bin):
    w = [0.6, 0.2, 0.05, 0.15]
    total = _total_mass(z_star, 10.0, max_bin, w, 0.1, 1.5)
    assert abs(total - 1.0) < 1e-6, total


def test_tail_and_wall_numerics_finite_with_gradients():
    z = torch.tensor([0.0, 1e-6, 5.0, 9.999, 10.0], dtype=torch.float64)
    zs = torch.tensor([0.0, 0.0, 0.0, 0.0, 10.0], dtype=torch.float64)
    sigma = torch.tensor(0.01, dtype=torch.float64, requires_grad=True)
    lam = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    lw = torch.log(torch.tensor([0.7, 0.1, 0.1, 0.1], dtype=torch.float64))
    lp = beam_log_density(z, zs, torch.tensor([False, False, False, False, True]), 10.0, lw, sigma, lam)
    assert bool(torch.isfinite(lp).all()), lp
    lp.sum().backward()
    assert bool(torch.isfinite(sigma.grad)) and bool(torch.isfinite(lam.grad))
    # no random component: a far-tail beam is very unlikely but finite
    lw0 = torch.log(torch.tensor([0.9, 0.1, 0.0, 0.0], dtype=torch.float64))
    lp0 = beam_log_density(torch.tensor([9.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64),
                           torch.tensor([False]), 10.0, lw0, sigma.detach(), lam.detach())
    assert bool(torch.isfinite(lp0).all()) and float(lp0) < -1e5


# ---------------------------------------------------------------------- EM
def test_em_recovers_known_parameters():
    g = torch.Generator().manual_seed(0)
    n = 100_000
    expected = 0.5 + 8.5 * torch.rand(n, generator=g, dtype=torch.float64)
    measured = sample_beam_ranges(expected, 10.0, TRUE["w_hit"], TRUE["w_short"], TRUE["w_max"], TRUE["w_rand"],
                                  TRUE["sigma_hit"], TRUE["lambda_short"], generator=g)
    with torch_threads(1):
        fit = fit_beam_model(measured, expected, 10.0, iters=300)
    rel = {k: abs(fit[k] - TRUE[k]) / TRUE[k] for k in TRUE}
    print("EM fit", {k: round(fit[k], 4) for k in TRUE}, "iters", fit["iterations"], "rel err",
          {k: round(v, 4) for k, v in rel.items()})
    assert max(rel.values()) < 0.10, (fit, rel)
    assert fit["converged"]
    model = BeamModel.from_fit(BruteForceCaster(small_test_grid(), 10.0), fit)
    assert abs(float(model.sigma_hit) - fit["sigma_hit"]) < 1e-6
    assert abs(model.weights["w_short"] - fit["w_short"]) < 1e-6


def test_em_closed_form_m_step_and_bad_input():
    g = torch.Generator().manual_seed(1)
    expected = 1.0 + 6.0 * torch.rand(50_000, generator=g, dtype=torch.float64)
    measured = sample_beam_ranges(expected, 10.0, 0.8, 0.05, 0.1, 0.05, 0.1, 2.0, generator=g)
    measured[:10] = math.nan
    measured[10:20] = math.inf
    with torch_threads(1):
        fit = fit_beam_model(measured, expected, 10.0, exact_m_step=False)
    assert abs(fit["sigma_hit"] - 0.1) / 0.1 < 0.1 and abs(fit["w_hit"] - 0.8) / 0.8 < 0.1
    with pytest.raises(ValueError):
        fit_beam_model(torch.ones(3), torch.ones(4), 10.0)
    with pytest.raises(ValueError):
        fit_beam_model(torch.full((3,), math.nan), torch.ones(3), 10.0)


# ---------------------------------------------------------------------- model
def test_likelihood_grid_peaks_at_true_pose():
    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    model = BeamModel(caster, sigma_hit=0.05)
    true = torch.tensor([2.0, 1.6, -0.8], dtype=torch.float64)
    scan = simulate_scan(caster, true, beam_angles(31, 1.5 * math.pi, dtype=torch.float64), 0.01,
                         torch.Generator().manual_seed(5), 0.02, 5.0)
    d = torch.linspace(-0.2, 0.2, 9, dtype=torch.float64)
    gx, gy, gt = torch.meshgrid(d, d, d, indexing="ij")
    poses = true + torch.stack([gx, gy, gt], -1).reshape(-1, 3)
    ll = model.log_likelihood(scan, poses)
    best = poses[int(torch.argmax(ll))]
    assert torch.allclose(best, true, atol=1e-9), best


def test_gradient_wrt_sigma_hit_matches_finite_differences():
    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    model = BeamModel(caster, trainable=True, max_bin=0.05).double()
    model.sigma_hit = 0.08
    true = torch.tensor([1.1, 1.0, 0.4], dtype=torch.float64)
    scan = simulate_scan(caster, true, beam_angles(31, 1.5 * math.pi, dtype=torch.float64), 0.05,
                         torch.Generator().manual_seed(2), 0.02, 5.0)
    poses = true + torch.tensor([[0.0, 0.0, 0.0], [0.05, -0.03, 0.02], [-0.1, 0.1, -0.05]], dtype=torch.float64)
    ll = model.log_likelihood(scan, poses).sum()
    (g_raw,) = torch.autograd.grad(ll, model.raw_sigma_hit)
    grad_sigma = g_raw / model.sigma_hit.detach()  # d/d sigma = d/d log sigma / sigma
    eps = 1e-6
    vals = []
    for sgn in (1, -1):
        m2 = BeamModel(caster, max_bin=0.05).double()
        m2.sigma_hit = 0.08 + sgn * eps  # set in float64 (the constructor stores float32)
        vals.append(float(m2.log_likelihood(scan, poses).sum()))
    fd = (vals[0] - vals[1]) / (2 * eps)
    assert abs(float(grad_sigma) - fd) <= 1e-5 * max(1.0, abs(fd)), (float(grad_sigma), fd)


def test_max_range_reading_probability_is_w_max():
    grid = small_test_grid()
    model = BeamModel(BruteForceCaster(grid, 5.0), w_hit=0.5, w_short=0.2, w_max=0.2, w_rand=0.1)
    scan = LaserScan(torch.tensor([math.inf, 7.0]), torch.tensor([0.0, 0.1]), 0.0, 5.0)
    ll = model.log_likelihood(scan, torch.tensor([[1.0, 1.0, 0.0], [2.0, 0.5, 1.0]]))
    torch.testing.assert_close(ll, torch.full((2,), 2 * math.log(0.2)))


def test_bad_parameters():
    caster = BruteForceCaster(small_test_grid(), 5.0)
    with pytest.raises(ValueError):
        BeamModel(caster, w_hit=-0.1)
    with pytest.raises(ValueError):
        BeamModel(caster, w_hit=0, w_short=0, w_max=0, w_rand=0)
    with pytest.raises(ValueError):
        BeamModel(caster, sigma_hit=0.0)
    with pytest.raises(ValueError):
        BeamModel(caster, max_bin=-1.0)
    m = BeamModel(caster)
    m.sigma_hit = 0.3
    m.set_weights(1, 1, 1, 1)
    assert abs(float(m.sigma_hit) - 0.3) < 1e-6 and abs(m.weights["w_hit"] - 0.25) < 1e-6


def test_with_project_exact_caster():
    grid = small_test_grid()
    caster = make_caster("exact", grid, 5.0)
    model = BeamModel(caster, sigma_hit=0.05)
    ref = BeamModel(BruteForceCaster(grid, 5.0), sigma_hit=0.05)
    true = torch.tensor([1.1, 1.0, 0.4])
    scan = simulate_scan(ref.caster, true.double(), beam_angles(31, 1.5 * math.pi, dtype=torch.float64), 0.02,
                         torch.Generator().manual_seed(0), 0.02, 5.0).to(dtype=torch.float32)
    poses = true + torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.1]])
    torch.testing.assert_close(model.log_likelihood(scan, poses), ref.log_likelihood(scan, poses), rtol=1e-3, atol=0.5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_path_matches_log_space_density(dtype):
    from gbptorch.models.beam import _fast_beam_log_density

    g = torch.Generator().manual_seed(4)
    zs = torch.cat([torch.tensor([0.0, 1e-5, 10.0, 9.99]), 10 * torch.rand(200, generator=g, dtype=torch.float64)])
    z = torch.cat([torch.tensor([0.0, 3.0, 10.0, 2.0]), 10 * torch.rand(200, generator=g, dtype=torch.float64)])
    z[50:60] = zs[50:60] + 1e-3  # near the hit peak
    z[60:70] = 0.5 * zs[60:70]  # inside the short support
    is_max = z >= 10.0
    is_max[100:110] = True
    lw = torch.log(torch.tensor([0.6, 0.2, 0.1, 0.1], dtype=torch.float64))
    s, l = torch.tensor(0.05, dtype=torch.float64), torch.tensor(0.7, dtype=torch.float64)
    ref = beam_log_density(z.clamp(max=10.0), zs, is_max, 10.0, lw, s, l)
    fast = _fast_beam_log_density(z.to(dtype)[None].expand(3, -1), zs.to(dtype)[None].expand(3, -1).clone(),
                                  is_max[None], 10.0, lw.to(dtype), s.to(dtype), l.to(dtype))
    tol = dict(rtol=1e-5, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-10)
    for row in fast:
        torch.testing.assert_close(row.double(), ref, **tol)


def test_chunked_evaluation_matches_single_chunk():
    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    true = torch.tensor([1.1, 1.0, 0.4], dtype=torch.float64)
    angles = beam_angles(31, 1.5 * math.pi, dtype=torch.float64)
    poses = true + (torch.rand(23, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 0.5) * 0.4
    shared = simulate_scan(caster, true, angles, 0.02, torch.Generator().manual_seed(1), 0.02, 5.0)
    per = simulate_scan(caster, poses, angles, 0.02, torch.Generator().manual_seed(2), 0.02, 5.0)
    big = BeamModel(caster, sigma_hit=0.05)
    small = BeamModel(caster, sigma_hit=0.05, chunk_beams=2 * 31, cast_chunk_beams=5 * 31)
    for scan in (shared, per):
        torch.testing.assert_close(small.log_likelihood(scan, poses), big.log_likelihood(scan, poses))
