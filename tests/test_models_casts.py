"""``region_log_likelihood_from_casts``: the public way to score many scans against regions
whose ray casts are computed once (the KL-D study)."""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.maps.synthetic import office
from gbptorch.models import BeamModel, GBPModel, LikelihoodFieldModel, UniformModel
from gbptorch.raycast import make_caster
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.sim import ScanSimulator


@pytest.fixture(scope="module")
def setup():
    grid = office()
    caster = make_caster("marching", grid, 10.0)
    gen = torch.Generator().manual_seed(0)
    angles = beam_angles(21, math.pi)
    regions = grid.sample_free_poses(5, generator=gen, clearance=0.4)           # (C, 3)
    noise = torch.randn(5, 8, 3, generator=gen) * torch.tensor([0.05, 0.05, 0.02])
    poses = regions[:, None, :] + noise                                           # (C, S, 3)
    casts = caster.cast(poses.reshape(-1, 3), angles).reshape(5, 8, -1)
    scans = ScanSimulator(caster, p_max=0.05).simulate(regions[:3], angles, generator=gen)
    return grid, caster, angles, poses, casts, scans


def test_beam_matches_point_likelihood_averaged_over_the_poses(setup):
    _, caster, _, poses, casts, scans = setup
    model = BeamModel(caster, sigma_hit=0.1)
    got = model.region_log_likelihood_from_casts(scans, casts)
    assert got.shape == (3, 5) and got.dtype == torch.float64
    for t in range(3):
        ll = model.log_likelihood(scans[t], poses.reshape(-1, 3)).double().reshape(5, 8)
        torch.testing.assert_close(got[t], torch.logsumexp(ll, 1) - math.log(8), rtol=0, atol=1e-4)


@pytest.mark.parametrize("solver, eps", [("dense", 0.0), ("state_space", 0.0), ("dense", 0.05), ("state_space", 0.05)])
def test_gbp_batched_scores_equal_one_scan_at_a_time(setup, solver, eps):
    """Scoring many scans against the regions' casts gives each scan's own score, also with
    masked beams (a NaN reading)."""
    _, caster, _, _, casts, scans = setup
    ranges = scans.ranges.clone()
    ranges[1, 4] = float("nan")
    scans = LaserScan(ranges, scans.angles, scans.range_min, scans.range_max)
    model = GBPModel(caster, solver=solver, outlier_probability=eps, dtype=torch.float64)
    got = model.region_log_likelihood_from_casts(scans, casts)
    for t in range(3):
        ref = model.log_likelihood_from_casts(scans[t], casts.double()).double()
        torch.testing.assert_close(got[t], ref, rtol=1e-9, atol=1e-8)
    assert bool(torch.isfinite(got).all())


def test_uniform_is_constant_and_the_likelihood_field_scores_poses(setup):
    grid, _, _, _, casts, scans = setup
    got = UniformModel().region_log_likelihood_from_casts(scans, casts)
    n_valid = scans.valid.sum(-1).double()
    torch.testing.assert_close(got, (-math.log(10.0) * n_valid)[:, None].expand(3, 5))
    lf = LikelihoodFieldModel(grid)
    assert not lf.scores_casts
    with pytest.raises(NotImplementedError, match="scores poses"):
        lf.region_log_likelihood_from_casts(scans, casts)


def test_bad_casts_are_named(setup):
    _, caster, _, _, casts, scans = setup
    model = BeamModel(caster)
    with pytest.raises(ValueError, match=r"casts must be \(C, S, B\)"):
        model.region_log_likelihood_from_casts(scans, casts[0])
    with pytest.raises(ValueError, match="same beams"):
        model.region_log_likelihood_from_casts(scans, casts[..., :-1])
    bad = casts.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        model.region_log_likelihood_from_casts(scans, bad)
