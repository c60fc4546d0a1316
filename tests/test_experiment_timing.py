"""``experiment=timing``'s GBP likelihood part (paper Fig. 4): every solver gives the same
log-likelihood, the full S*B GP is skipped above its size limit, the settings are checked; through
Hydra compose and run(). No assertion on the times themselves."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from gbptorch.experiments import common, timing
from gbptorch.maps import synthetic
from gbptorch.models.gbp import GBPModel
from gbptorch.scans import LaserScan

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]
TINY_LIKELIHOOD = dict(beams=[8, 16], samples=4, particles=3, full_particles=2, repeats=1, warmup=0,
                       full_max_points=40)


def _run_experiment(cfg, out):
    from train_eval import run_experiment

    return run_experiment(cfg, out)


@pytest.fixture(scope="module")
def room():
    return synthetic.rectangular_room(5.0, 4.0)


@pytest.fixture(scope="module")
def sensor_cfg():
    return OmegaConf.to_container(OmegaConf.load(CONF / "sensor" / "laser_31.yaml"), resolve=True)


def test_every_solver_gives_the_same_log_likelihood(room, sensor_cfg, tmp_path):
    res = timing.run(room, sensor_cfg, tmp_path, models=[], likelihood=TINY_LIKELIHOOD)
    units = res["units"]
    assert set(units) == {"likelihood/full/8", *(f"likelihood/{s}/{b}" for s in ("dense", "state_space")
                                                 for b in (8, 16))}
    for u in units.values():
        assert u["particles"] == (2 if u["solver"] == "full" else 3)
        assert u["points"] == 4 * u["beams"] and len(u["log_likelihood"]) == u["particles"]
        assert all(math.isfinite(v) for v in u["log_likelihood"])
        assert u["all_seconds"] == [u["seconds"]]
        assert u["seconds_per_likelihood"] == pytest.approx(u["seconds"] / u["particles"])
    # the paper's full S*B GP, the reduced dense solvers and the state-space solver: one density
    for solver, per_beams in res["likelihood_max_rel_diff"].items():
        for b, rel in per_beams.items():
            assert rel < 1e-8, (solver, b, rel)
    ref = torch.tensor(units["likelihood/dense/8"]["log_likelihood"])
    assert torch.allclose(torch.tensor(units["likelihood/state_space/8"]["log_likelihood"]), ref, rtol=1e-9)
    assert torch.allclose(torch.tensor(units["likelihood/full/8"]["log_likelihood"]), ref[:2], rtol=1e-9)
    assert len(set(ref.tolist())) == 3  # three particles, three different local models
    # the full GP above full_max_points: skipped with the reason, no unit
    assert res["likelihood_skipped"] == [dict(solver="full", beams=16, points=64, reason=pytest.approx(
        res["likelihood_skipped"][0]["reason"]))]
    assert "64 training points > likelihood.full_max_points = 40" in res["likelihood_skipped"][0]["reason"]
    assert set(res["likelihood_loglog_slope"]) == {"dense", "state_space"}  # full: one size
    rows = list(csv.DictReader((tmp_path / "timing_likelihood.csv").open()))
    assert len(rows) == 5 and {r["solver"] for r in rows} == {"full", "dense", "state_space"}
    assert (tmp_path / "timing.png").is_file() and not (tmp_path / "timing.csv").exists()  # no filter part


def test_full_gp_equals_the_reduced_model_with_rep117_beams(room):
    """The full S*B GP on a scan with NaN / too-close / max-range readings equals the
    replicate-reduced model (the beams drop out, max range is scored as range_max)."""
    from gbptorch.raycast import make_caster

    caster = make_caster("exact", room, 10.0)
    angles = torch.linspace(-math.pi / 2, math.pi / 2, 11)
    m = GBPModel(caster, samples=5, solver="dense", sigma_x=(0.05, 0.05, 0.05), moments="casts",
                 outlier_probability=0.0, effective_beams=None, unknown_cells="caster")
    poses = torch.tensor([[2.0, 1.5, 0.3], [2.2, 1.4, 0.2]])
    casts = m.cast_samples(m.sample_poses(poses, generator=torch.Generator().manual_seed(0)), angles)
    r = caster.cast(poses[:1], angles)[0].clone() + 0.02
    r[1], r[4], r[7] = float("nan"), 0.01, float("inf")
    scan = LaserScan(r, angles, 0.05, 10.0)
    with torch.no_grad():
        full = timing.full_log_likelihood(m, scan, casts)
        reduced = m.log_likelihood_from_casts(scan, casts)
    assert torch.allclose(full, reduced, rtol=1e-9), (full, reduced)
    m.set_hyperparameters(outlier_probability=0.1)
    with pytest.raises(ValueError, match="needs outlier_probability=0.0"):
        timing.full_log_likelihood(m, scan, casts)


def test_timing_through_compose_both_parts_and_resume(hydra_conf, compose_quick, tmp_path, monkeypatch):
    base = ROOM + ["experiment=timing", "sensor=laser_31", "experiment.models=[likelihood_field]",
                   "experiment.num_beams=8", "experiment.num_particles=[10]", "experiment.repeats=1",
                   "experiment.warmup=0", "experiment.likelihood.beams=[6,10]", "experiment.likelihood.samples=3",
                   "experiment.likelihood.particles=2", "experiment.likelihood.repeats=1",
                   "experiment.likelihood.warmup=0", "experiment.likelihood.full_max_points=100",
                   "experiment.likelihood.solvers=[full,state_space]"]
    out = tmp_path / "run"
    res = _run_experiment(compose_quick(*base), out)
    assert set(res["units"]) == {"likelihood_field/10", "likelihood/full/6", "likelihood/full/10",
                                 "likelihood/state_space/6", "likelihood/state_space/10",
                                 "likelihood/dense/6", "likelihood/dense/10"}  # + the reference
    for name in ("timing.csv", "timing_likelihood.csv", "timing.png", "results.json"):
        assert (out / name).is_file(), name
    for b in ("6", "10"):
        assert res["likelihood_max_rel_diff"]["state_space"][b] < 1e-8
        assert res["likelihood_max_rel_diff"]["full"][b] < 1e-8
    # the CSV holds the chosen solvers only (the reference is kept for the agreement)
    assert {r["solver"] for r in csv.DictReader((out / "timing_likelihood.csv").open())} == {"full", "state_space"}
    # resume: a likelihood setting changes -> only the likelihood units are recomputed
    computed = []
    put = common.ResultsStore.put
    monkeypatch.setattr(common.ResultsStore, "put", lambda self, key, *a, **k: computed.append(key) or
                        put(self, key, *a, **k))
    monkeypatch.setattr(timing, "_plot", lambda *a, **k: None)  # speed only: the figure was checked above
    _run_experiment(compose_quick(*base), out)
    assert computed == []
    _run_experiment(compose_quick(*base, "experiment.likelihood.particles=3"), out)
    assert computed and all(k.startswith("likelihood/") for k in computed)
    assert len(computed) == 6


@pytest.mark.parametrize("overrides, message", [
    (["experiment.likelihood.solvers=[banded]"], "gbptorch has no banded solver"),
    (["experiment.likelihood.solvers=[precision]"], "unknown solver 'precision'"),
    (["experiment.likelihood.solvers=[]"], "experiment.likelihood.solvers must not be empty"),
    (["experiment.likelihood.beams=[1]"], "experiment.likelihood.beams must be an integer >= 2, got 1"),
    (["experiment.likelihood.samples=1"], "experiment.likelihood.samples must be an integer >= 2, got 1"),
    (["experiment.likelihood.particles=0"], "experiment.likelihood.particles must be an integer >= 1, got 0"),
    (["experiment.likelihood.full_particles=200"],
     r"experiment.likelihood.full_particles must be <= experiment.likelihood.particles \(100\), got 200"),
    (["experiment.likelihood.full_max_points=-1"], "experiment.likelihood.full_max_points must be an integer >= 0"),
    (["experiment.likelihood.reference=banded"], "experiment.likelihood.reference must be one of"),
    (["+experiment.likelihood.beam=[3]"], r"experiment.likelihood: unknown settings \['beam'\]"),
    (["+experiment.likelihood.model.outlier_probability=0.1"], r"must not set \['outlier_probability'\]"),
])
def test_bad_likelihood_settings_are_value_errors_naming_the_key(hydra_conf, compose_quick, tmp_path, overrides,
                                                                 message):
    cfg = compose_quick(*ROOM, "experiment=timing", *overrides)
    with pytest.raises(ValueError, match=message):
        _run_experiment(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()


def test_default_config_runs_the_likelihood_study(hydra_conf, compose_quick):
    e = compose_quick("experiment=timing").experiment
    assert list(e.likelihood.solvers) == ["full", "dense", "state_space"]
    assert e.likelihood.full_max_points < e.likelihood.samples * max(e.likelihood.beams)  # the full GP is cut off


def test_unknown_setting_is_a_value_error(room, sensor_cfg, tmp_path):
    with pytest.raises(ValueError, match=r"experiment timing: unknown settings \['likelihod'\]"):
        timing.run(room, sensor_cfg, tmp_path, models=[], likelihod={})
