"""Real data: the Intel Research Lab map built with known poses, and tracking on raw odometry.

Skips cleanly when the shared data sets are absent. The map is built from the same log that the
filter then runs on, so the tracking numbers are a consistency check, not an independent
benchmark; the slow even/odd test maps the even scans and localises on the odd ones. The full
likelihood-field run takes about 5 s (one thread), so it is a default test; the beam model's
(about 40 s) is marked slow.
"""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.data.carmen import read_carmen, to_laser_scan
from gbptorch.data.datasets import INTEL_INIT_STD, INTEL_MOTION_NOISE, intel_raw_odometry
from gbptorch.filters import ParticleFilter
from gbptorch.geometry import wrap_angle
from gbptorch.mapping import build_map
from gbptorch.maps.grid import CellState
from gbptorch.models import BeamModel, LikelihoodFieldModel
from gbptorch.motion import OdometryMotionModel
from gbptorch.raycast import ExactCaster, make_caster



@pytest.fixture(scope="module")
def intel(shared_file):
    log = read_carmen(shared_file("intel", "intel-corrected.log.gz")).flaser
    odom = intel_raw_odometry(shared_file("intel", "intel-odometry-raw.csv"))
    assert torch.equal(odom.flaser_index, torch.arange(len(log)))
    return to_laser_scan(log), log.laser_poses, odom.poses


@pytest.fixture(scope="module")
def intel_map(intel):
    scans, poses, _ = intel
    return build_map(scans, poses, name="intel")


def _track(model, grid, scans, odom, gt, idx, particles=500, beams=61, seed=0):
    sub = scans.subsample(beams)
    pf = ParticleFilter(model, OdometryMotionModel(**INTEL_MOTION_NOISE), particles,
                        generator=torch.Generator().manual_seed(seed), grid=grid)
    idx = [int(i) for i in idx]
    pf.initialize_gaussian(gt[idx[0]], torch.tensor(INTEL_INIT_STD, dtype=torch.float64) ** 2)
    est = pf.run(odom, sub, idx)
    g = gt[idx]
    pos = torch.linalg.vector_norm(est[:, :2] - g[:, :2], dim=-1)
    head = wrap_angle(est[:, 2] - g[:, 2]).abs()
    assert pf.num_reinitializations == 0
    return pos, head


def _lf(grid):
    return LikelihoodFieldModel(grid, w_hit=0.9, w_rand=0.1, sigma_hit=0.1, max_dist=2.0)


def _summary(pos, head) -> str:
    q = torch.tensor([0.5, 0.95], dtype=torch.float64)
    pm, p95 = pos.quantile(q).tolist()
    hm, h95 = head.quantile(q).tolist()
    return (f"position mean {float(pos.mean()):.3f} median {pm:.3f} p95 {p95:.3f} max {float(pos.max()):.3f} m; "
            f"heading mean {math.degrees(float(head.mean())):.2f} median {math.degrees(hm):.2f} "
            f"p95 {math.degrees(h95):.2f} deg")


def test_intel_map_sanity(intel, intel_map):
    scans, poses, _ = intel
    grid = intel_map.grid
    w, h = grid.size_m
    assert 25.0 < w < 45.0 and 25.0 < h < 45.0, grid.size_m  # the building is ~ 28 m x 28 m
    assert grid.resolution == 0.05 and grid.origin[2] == 0.0
    assert int(grid.occupied.sum()) > 5000 and int(grid.free.sum()) > 100_000
    # every corrected pose lies in a free cell, away from the walls
    assert bool((grid.state_at(poses[:, :2]) == CellState.FREE).all())
    row, col = grid.world_to_cell(poses[:, :2])
    assert float(grid.distance_field[row, col].min()) > 0.2  # measured 0.25 m


def test_intel_map_recast_matches_logged_ranges(intel, intel_map):
    scans, poses, _ = intel
    caster = ExactCaster(intel_map.grid, range_max=30.0)  # the longest hit is 25.4 m
    z = caster.cast(poses.to(torch.float32), scans.angles)
    hit = scans.is_hit
    err = (z - scans.ranges).abs()[hit]
    assert float(err.median()) < 0.1, float(err.median())
    assert float((err < 0.2).float().mean()) > 0.8


def test_intel_tracking_first_150_scans(intel, intel_map):
    scans, gt, odom = intel
    pos, head = _track(_lf(intel_map.grid), intel_map.grid, scans, odom, gt, torch.arange(150))
    print("LF, first 150 scans:", _summary(pos, head))
    assert float(pos.mean()) < 0.15 and float(pos.max()) < 0.6
    assert float(head.mean()) < math.radians(2.0) and float(head.max()) < math.radians(10.0)


def test_intel_tracking_full_log_likelihood_field(intel, intel_map):
    scans, gt, odom = intel
    pos, head = _track(_lf(intel_map.grid), intel_map.grid, scans, odom, gt, torch.arange(len(gt)))
    print("LF, all 910 scans:", _summary(pos, head))
    assert float(pos.mean()) < 0.15 and float(pos.quantile(0.95)) < 0.35 and float(pos.max()) < 1.0
    assert float(head.mean()) < math.radians(2.0) and float(head.quantile(0.95)) < math.radians(5.0)


@pytest.mark.slow
def test_intel_tracking_even_map_odd_scans(intel):
    """Map from the even scans, localise on the odd ones (odometry composed over two records)."""
    scans, gt, odom = intel
    even, odd = torch.arange(0, len(gt), 2), torch.arange(1, len(gt), 2)
    grid = build_map(scans[even], gt[even], name="intel-even").grid
    pos, head = _track(_lf(grid), grid, scans, odom, gt, odd)
    print("LF, even map / odd scans:", _summary(pos, head))
    assert float(pos.mean()) < 0.2 and float(pos.quantile(0.95)) < 0.4
    assert float(head.mean()) < math.radians(2.5) and float(head.quantile(0.95)) < math.radians(5.0)


@pytest.mark.slow
def test_intel_tracking_full_log_beam_model(intel, intel_map):
    scans, gt, odom = intel
    grid = intel_map.grid
    model = BeamModel(make_caster("marching", grid, 40.0), sigma_hit=0.1)
    pos, head = _track(model, grid, scans, odom, gt, torch.arange(len(gt)))
    print("beam, all 910 scans:", _summary(pos, head))
    assert float(pos.mean()) < 0.15 and float(pos.quantile(0.95)) < 0.35
    assert float(head.mean()) < math.radians(2.0) and float(head.quantile(0.95)) < math.radians(5.0)


# --------------------------------------------------------------------------------------------
# Issue 7's real-log acceptance for the GBP (benchmarks/intel_tracking.py, docs/real_data.md):
# map from the even scans (INTEL_MAP_SETTINGS), odd scans tracked from the raw odometry,
# 500 particles, 10 seeds, 61 and 180 beams (all of the log's beams), the GBP's outlier rate and
# range offset fitted on the validation split. About 3 minutes per beam count.

ACCEPT_SEEDS = tuple(range(10))


@pytest.fixture(scope="module")
def intel_acceptance(shared_file, tmp_path_factory):
    from gbptorch.experiments.real_log import build_model, intel_setup, summarize, track_errors

    shared_file("intel", "intel-corrected.log.gz")
    shared_file("intel", "intel-odometry-raw.csv")
    setup = intel_setup()
    cache = str(tmp_path_factory.mktemp("intel_tables"))
    results: dict = {}

    def get(name: str, beams: int) -> dict:
        if (name, beams) not in results:
            model = build_model(setup, name, beams, cache_dir=cache)
            runs = [track_errors(setup, model, beams, seed) for seed in ACCEPT_SEEDS]
            results[name, beams] = summarize(runs)
            s = results[name, beams]
            print(f"{name} {beams} beams: median {s['median']:.3f} m CI {s['median_ci']}, "
                  f"runs over 1 m {s['runs_over_1m']}, worst {max(s['worst_after_convergence']):.2f} m")
        return results[name, beams]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("beams", [61, 180])
def test_intel_gbp_median_error(intel_acceptance, beams):
    """The GBP's median position error over 10 seeds <= 0.10 m."""
    assert intel_acceptance("gbp", beams)["median"] <= 0.10


@pytest.mark.slow
@pytest.mark.parametrize("beams", [61, 180])
def test_intel_gbp_no_divergence(intel_acceptance, beams):
    """No GBP run with an error above 1 m after convergence (20 steps): the corridor fix
    (``INTEL_GBP_SCORING``: the unknown-cell mixture and 6 effective beams; docs/real_data.md
    §6; worst after convergence 0.37 m at 61 beams, 0.40 m at 180)."""
    assert intel_acceptance("gbp", beams)["runs_over_1m"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("beams", [61, 180])
def test_intel_gbp_at_least_as_good_as_likelihood_field(intel_acceptance, beams):
    """On the same runs: a median no larger and no more seeds above 1 m (measured 0.046 vs
    0.057 m at 61 beams, 0.045 vs 0.063 m at 180; docs/real_data.md §6)."""
    gbp, lf = intel_acceptance("gbp", beams), intel_acceptance("lf", beams)
    assert gbp["median"] <= lf["median"] and gbp["runs_over_1m"] <= lf["runs_over_1m"]


@pytest.mark.slow
def test_global_localization_protocol_on_the_intel_map(shared_file):
    """The Intel global-localization trials (benchmarks/intel_global.py): seeded start scans
    shared across models, a Wilson interval around the rate, one final error per trial."""
    from gbptorch.experiments.real_log import build_model, global_localization, intel_setup

    shared_file("intel", "intel-corrected.log.gz")
    shared_file("intel", "intel-odometry-raw.csv")
    setup = intel_setup()
    model = build_model(setup, "lf", 61)
    a = global_localization(setup, model, 61, 2000, trials=4, steps=4, seed=1)
    b = global_localization(setup, model, 61, 2000, trials=4, steps=4, seed=1)
    assert a["starts"] == b["starts"] and a["successes"] == b["successes"]
    assert a["ci_low"] <= a["rate"] <= a["ci_high"] and len(a["final_errors"]) == 4
    assert all(0.0 <= w <= 1.0 + 1e-9 for w in a["weight_within"])
    with pytest.raises(ValueError, match="trials, steps and particles must be >= 1"):
        global_localization(setup, model, 61, 2000, trials=0)
