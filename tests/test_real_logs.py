"""Real data: maps built from the shared CARMEN logs with known poses, and tracking on them with
the defaults (the protocol of :mod:`gbptorch.experiments.real_log`; ``benchmarks/real_logs.py``
runs it with 10 seeds and both beam counts). Skips cleanly when the shared data sets are absent.

Default tier: the Intel map's sanity, its re-cast against the logged ranges, the fitted motion
noise, and the likelihood field along the first scans. Slow tier: tracking on the three logs with
every model at its defaults, 3 seeds, against the acceptance of the GBP the library ships
(median <= 0.10 m; no seed above 1 m after 20 steps on Intel and ACES; on fr079 no larger share
of steps above 0.5 m than the likelihood field; a p95 no larger than the likelihood field's).
"""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.maps.grid import CellState
from gbptorch.raycast import ExactCaster


def test_each_seed_starts_from_the_same_model():
    """``track`` restores what the model learned during a run, so a seed's result does not depend
    on the seeds that ran before it (a simulated log; the model learns a range offset)."""
    from gbptorch.experiments.real_log import LogSetup, track
    from gbptorch.maps.synthetic import rectangular_room
    from gbptorch.models import LikelihoodFieldModel
    from gbptorch.motion import OdometryMotionModel
    from gbptorch.scans import beam_angles
    from gbptorch.sim import ScanSimulator, simulate_run

    grid = rectangular_room(6.0, 4.0, resolution=0.05)
    caster = ExactCaster(grid, 5.0)
    run = simulate_run(grid, [[1.0, 1.0], [5.0, 1.0], [5.0, 3.0]], ScanSimulator(caster, sigma_hit=0.02),
                       beam_angles(31), generator=torch.Generator().manual_seed(0))
    n = len(run)
    setup = LogSetup("room", run.scans, run.true_poses.double(), run.odometry.double(), torch.arange(0, n, 2),
                     torch.arange(1, n, 2), grid, OdometryMotionModel())

    class Learning(LikelihoodFieldModel):
        """The likelihood field with a range offset that calibrate learns (and the update uses)."""

        def __init__(self, grid):
            super().__init__(grid)
            self.register_buffer("offset", torch.zeros(()))

        def log_likelihood(self, scan, poses):
            return super().log_likelihood(scan, poses) - 10.0 * self.offset * poses[:, 0]

        def calibrate(self, scans, poses, source="the scans"):
            self.offset += 0.1
            return {"offset": float(self.offset)}

    model = Learning(grid)
    first = track(setup, model, 31, seed=1, particles=200, calibration_steps=3)
    track(setup, model, 31, seed=0, particles=200, calibration_steps=3)
    again = track(setup, model, 31, seed=1, particles=200, calibration_steps=3)
    assert float(model.offset) == 0.0
    assert first["learned"] == again["learned"] == {"offset": pytest.approx(0.1)}
    assert torch.equal(first["pos"], again["pos"])


@pytest.fixture(scope="module")
def intel(shared_file):
    from gbptorch.experiments.real_log import log_setup

    return log_setup(shared_file("intel", "intel-corrected.log.gz"), name="intel")


def test_intel_map_from_the_even_scans(intel):
    grid = intel.grid
    w, h = grid.size_m
    assert 25.0 < w < 45.0 and 25.0 < h < 45.0, grid.size_m  # the building is ~ 28 m x 28 m
    assert grid.resolution == 0.05 and grid.origin[2] == 0.0
    assert int(grid.occupied.sum()) > 5000 and int(grid.free.sum()) > 100_000
    # every corrected pose lies in a free cell, away from the walls
    assert bool((grid.state_at(intel.truth[:, :2]) == CellState.FREE).all())
    # the odd scans re-cast from their corrected poses on the map of the even ones
    odd = intel.track_index
    z = ExactCaster(grid, range_max=30.0).cast(intel.truth[odd].float(), intel.scans.angles)
    hit = intel.scans.is_hit[odd]
    err = (z - intel.scans.ranges[odd]).abs()[hit]
    assert float(err.median()) < 0.1 and float((err < 0.2).float().mean()) > 0.8, float(err.median())


def test_intel_motion_noise_is_learned_from_the_map_scans(intel):
    m = intel.motion
    # the raw odometry's per-step error (two records, ~1 m): centimetres and a few degrees
    assert 1e-4 < m.min_var < 0.02 and (m.dof is None or m.dof > 1.0)
    g = torch.Generator().manual_seed(0)
    i0, i1 = int(intel.map_index[10]), int(intel.map_index[11])
    x = m.sample(intel.truth[i0].float().expand(4000, 3), intel.odometry[i0].float(), intel.odometry[i1].float(), g)
    d = torch.linalg.vector_norm(x[:, :2].double() - intel.truth[i1, :2], dim=-1)
    assert float(d.quantile(0.99)) > float(d.median()) > 0.01  # the truth inside the spread


@pytest.mark.parametrize("log", ["intel", "aces", "fr079"])
def test_reversed_odometry_share_is_learned_per_log(shared_file, log):
    """fr079's raw odometry reports forward motion on some steps where the corrected poses go
    backwards; the motion fit on the even records learns that share (it matches the count of such
    steps), and finds none on Intel and ACES."""
    from gbptorch.data.carmen import raw_odometry_from_corrected, read_carmen
    from gbptorch.data.datasets import SHARED_LOGS
    from gbptorch.geometry import relative
    from gbptorch.motion import decompose_odometry, fit_motion_noise

    data = read_carmen(shared_file(*SHARED_LOGS[log]))
    raw = raw_odometry_from_corrected(data, outside="drop")
    truth = data.flaser.laser_poses.double()[raw.flaser_index.long()][0::2]
    odo = raw.poses.double()[0::2]
    m = fit_motion_noise(odo, truth)
    rot1, trans, _ = decompose_odometry(odo[:-1], odo[1:])
    rel = relative(truth[:-1], truth[1:])
    along = torch.cos(rot1) * rel[:, 0] + torch.sin(rot1) * rel[:, 1]
    against = float(((trans.abs() > 0.05) & (along * trans < 0) & (along.abs() > 0.05)).double().mean())
    if log == "fr079":
        assert 0.01 < m.reverse_probability < 0.1, m
        assert 0.5 * m.reverse_probability < against < 2.0 * m.reverse_probability, (against, m)
    else:
        assert m.reverse_probability == 0.0 and against < 1e-3, (against, m)


def test_intel_likelihood_field_tracks_the_first_scans(intel):
    from gbptorch.experiments.real_log import make_model, track

    setup = intel
    short = type(setup)(**{**setup.__dict__, "track_index": setup.track_index[:120]})
    run = track(short, make_model(short, "lf", 61), 61, seed=0)
    assert float(run["pos"].median()) < 0.1 and float(run["pos"].max()) < 0.6
    assert float(run["head"].mean()) < math.radians(2.0) and run["reinit"] == 0


# ------------------------------------------------------------------------------------ slow tier
SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def three_logs(shared_file, tmp_path_factory):
    from gbptorch.experiments.real_log import log_setup, make_model, summarize, track

    cache = str(tmp_path_factory.mktemp("tables"))
    setups, results = {}, {}
    files = {"intel": ("intel", "intel-corrected.log.gz"), "aces": ("aces", "aces-corrected.log.gz"),
             "fr079": ("fr079", "freiburg-079-corrected.log.gz")}

    def get(log: str, name: str, beams: int = 61) -> dict:
        if log not in setups:
            setups[log] = log_setup(shared_file(*files[log]), max_steps=1200 if log == "fr079" else None, name=log)
        if (log, name, beams) not in results:
            model = make_model(setups[log], name, beams, cache_dir=cache)
            results[log, name, beams] = summarize([track(setups[log], model, beams, s) for s in SEEDS])
            r = results[log, name, beams]
            print(f"{log} {name} {beams}: median {r['median']:.3f} p95 {r['p95']:.3f} share>0.5 {r['share_over']:.3f} "
                  f"seeds>1m {r['runs_over_1m']}")
        return results[log, name, beams]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("log", ["intel", "aces", "fr079"])
def test_gbp_defaults_track_every_log(three_logs, log):
    """The GBP at its defaults tracks every log to a median of 10 cm or better (three seeds;
    benchmarks/real_logs.py runs ten)."""
    assert three_logs(log, "gbp")["median"] <= 0.10


@pytest.mark.slow
@pytest.mark.parametrize("log", ["intel", "aces", "fr079"])
def test_gbp_tails_no_worse_than_the_likelihood_field(three_logs, log):
    """The acceptance of the tails on three seeds: the GBP's p95 at most the likelihood field's
    (within the upper end of the field's bootstrap interval: on Intel the two tie to the
    millimetre); on Intel and ACES no seed above 1 m after 20 steps, on fr079 no larger share of
    steps above 0.5 m than the likelihood field's."""
    gbp, lf = three_logs(log, "gbp"), three_logs(log, "lf")
    assert gbp["p95"] <= lf["p95_ci"][1]
    if log == "fr079":
        assert gbp["share_over"] <= lf["share_over"]
    else:
        assert gbp["runs_over_1m"] == 0


@pytest.mark.slow
def test_gbp_defaults_at_all_beams_on_intel(three_logs):
    gbp, lf = three_logs("intel", "gbp", 180), three_logs("intel", "lf", 180)
    assert gbp["median"] <= 0.10 and gbp["runs_over_1m"] == 0 and gbp["p95"] <= lf["p95_ci"][1]


@pytest.mark.slow
def test_global_localization_protocol_on_the_intel_map(intel):
    """Seeded start scans shared across models, an exact binomial interval around the rate,
    one final error per trial."""
    from gbptorch.experiments.real_log import global_localization, make_model

    model = make_model(intel, "lf", 61)
    a = global_localization(intel, model, 61, 2000, trials=4, steps=4, seed=1)
    b = global_localization(intel, model, 61, 2000, trials=4, steps=4, seed=1)
    assert a["starts"] == b["starts"] and a["successes"] == b["successes"]
    assert a["ci_low"] <= a["rate"] <= a["ci_high"] and len(a["final_errors"]) == 4
    assert all(0.0 <= w <= 1.0 + 1e-9 for w in a["weight_within"])
    with pytest.raises(ValueError, match="trials, steps and particles must be >= 1"):
        global_localization(intel, model, 61, 2000, trials=0)
