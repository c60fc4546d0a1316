"""The paper's experiments end to end on tiny settings (rectangular room, few cells/beams/particles)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from gbptorch.experiments import common, global_localization, kld, timing, tracking
from gbptorch.maps import synthetic
from gbptorch.experiments.component_configs import MODEL_NAMES, filter_config, model_config

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
WAYPOINTS = [[1.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.5, 3.0]]


def _yaml(path: Path) -> dict:
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


@pytest.fixture(scope="module")
def room():
    return synthetic.rectangular_room(5.0, 4.0)


@pytest.fixture(scope="module")
def sensor_cfg():
    return _yaml(CONF / "sensor" / "laser_31.yaml")


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    lib = {name: model_config(name) for name in MODEL_NAMES}
    lib["gbp"]["samples"] = 4
    lib["gbp"]["moment_options"] = dict(theta_bins=90)  # a quarter of the default table's build time
    lib["gbp"]["fit"].update(num_poses=3, samples=6, iterations=1, max_iter=10)
    lib["gbp"]["cache_dir"] = str(tmp_path_factory.mktemp("cache"))
    return lib


@pytest.fixture(scope="module")
def particle_cfg():
    return filter_config("particle")


KLD_TINY = dict(bounds=None, cell_size=1.0, heading_bins=4, samples=6, num_true_cells=4, test_scans=2)


# ------------------------------------------------------------------------------ common
def test_build_every_model(room, sensor_cfg, library):
    s = common.build_sensor(room, sensor_cfg, num_beams=9)
    scan = s.simulator.simulate(torch.tensor([[2.5, 2.0, 0.3]]), s.angles, torch.Generator().manual_seed(0))[0]
    poses = torch.tensor([[2.5, 2.0, 0.3], [1.0, 1.0, 0.0]])
    for name, cfg in library.items():
        m = common.build_model(cfg, room, s, torch.Generator().manual_seed(0))
        assert m.label == name
        ll = m.log_likelihood(scan, poses)
        assert ll.shape == (2,) and bool(torch.isfinite(ll).all()), name
    # the GBP fit is cached: a second build reads the file
    cache = Path(library["gbp"]["cache_dir"]) / "gbp"
    assert len(list(cache.glob("*.json"))) == 1
    m2 = common.build_model(library["gbp"], room, s)
    assert len(list(cache.glob("*.json"))) == 1
    assert m2.hyperparameters() == common.build_model(library["gbp"], room, s).hyperparameters()


def test_beam_model_learned(room, sensor_cfg, library):
    s = common.build_sensor(room, sensor_cfg, num_beams=31)
    cfg = dict(library["beam"], learn=True, learn_poses=20)
    m = common.build_model(cfg, room, s, torch.Generator().manual_seed(1))
    assert abs(float(m.sigma_hit) - sensor_cfg["noise"]["sigma_hit"]) < 0.02  # the simulator's noise


def test_wilson_and_mean_ci():
    assert common.wilson_interval(0, 10)[0] == 0.0 and common.wilson_interval(10, 10)[1] == 1.0
    lo, hi = common.wilson_interval(5, 10)
    assert 0.2 < lo < 0.5 < hi < 0.8
    ci = common.mean_ci([1.0, 2.0, 3.0])
    assert ci["mean"] == 2.0 and ci["ci_low"] < 2.0 < ci["ci_high"]


def test_wilson_interval_equals_the_closed_form():
    """Wilson score interval by hand: centre (p + z^2/2n) / (1 + z^2/n), half-width
    z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n), z the 97.5 % normal quantile."""
    z = 1.959963984540054
    for k, n in [(5, 10), (3, 7), (1, 20)]:
        p = k / n
        den = 1 + z * z / n
        centre = (p + z * z / (2 * n)) / den
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
        assert common.wilson_interval(k, n) == pytest.approx((centre - half, centre + half), rel=1e-12)
    # k = 0: the lower bound is 0, the upper one (z^2/n) / (1 + z^2/n)
    assert common.wilson_interval(0, 10) == pytest.approx((0.0, (z * z / 10) / (1 + z * z / 10)), rel=1e-12)
    assert common.wilson_interval(0, 0) == (0.0, 1.0)


def test_exact_proportion_interval_equals_the_closed_form():
    """Clopper-Pearson with k = 0 or k = n: the bound is (alpha / 2)^(1/n)."""
    assert common.proportion_interval(0, 10, method="exact") == pytest.approx((0.0, 1 - 0.025 ** 0.1), rel=1e-12)
    assert common.proportion_interval(10, 10, method="exact") == pytest.approx((0.025 ** 0.1, 1.0), rel=1e-12)
    assert common.proportion_interval(4, 0, method="exact") == (0.0, 1.0)


def test_mean_ci_equals_the_closed_form():
    """Student-t with 2 degrees of freedom has the quantile (2q - 1) / sqrt(2 q (1 - q))."""
    q = 0.975
    t2 = (2 * q - 1) / math.sqrt(2 * q * (1 - q))
    ci = common.mean_ci([1.0, 2.0, 6.0])  # mean 3, std sqrt(7), sem sqrt(7/3)
    assert (ci["mean"], ci["n"]) == (3.0, 3) and ci["std"] == pytest.approx(math.sqrt(7.0), rel=1e-14)
    half = t2 * math.sqrt(7.0 / 3.0)
    assert (ci["ci_low"], ci["ci_high"]) == pytest.approx((3.0 - half, 3.0 + half), rel=1e-12)
    q = 0.95  # level 0.9
    half = (2 * q - 1) / math.sqrt(2 * q * (1 - q)) * math.sqrt(7.0 / 3.0)
    ci = common.mean_ci([1.0, 2.0, 6.0], level=0.9)
    assert (ci["ci_low"], ci["ci_high"]) == pytest.approx((3.0 - half, 3.0 + half), rel=1e-12)
    assert common.mean_ci([4.0]) == dict(mean=4.0, std=0.0, n=1, ci_low=4.0, ci_high=4.0)
    assert common.mean_ci([2.5, 2.5, 2.5]) == dict(mean=2.5, std=0.0, n=3, ci_low=2.5, ci_high=2.5)
    empty = common.mean_ci([])
    assert empty["n"] == 0 and all(math.isnan(empty[k]) for k in ("mean", "std", "ci_low", "ci_high"))


# ------------------------------------------------------------------------------ kld
def test_kl_binary_and_uniform_closed_form():
    c, eps = 7, 1e-3
    kl, nlq = kld.kl_binary(torch.zeros(c), 2, eps, "truth_model")
    z = 1 + (c - 1) * eps
    p = [eps / z] * (c - 1) + [1 / z]
    exact = sum(pi * math.log(pi * c) for pi in p)
    assert kl == pytest.approx(exact, rel=1e-12) == pytest.approx(kld.uniform_kld(c, eps, "truth_model"), rel=1e-12)
    assert nlq == pytest.approx(math.log(c))
    exact_rev = sum((1 / c) * math.log((1 / c) / pi) for pi in p)  # KL(u || p)
    kl_rev, _ = kld.kl_binary(torch.zeros(c), 2, eps, "model_truth")
    assert kl_rev == pytest.approx(exact_rev, rel=1e-12) == pytest.approx(kld.uniform_kld(c, eps), rel=1e-12)
    kl_peak, nlq_peak = kld.kl_binary(torch.tensor([0.0, 0, 50, 0, 0, 0, 0]), 2, 0.0, "truth_model")
    assert kl_peak == pytest.approx(nlq_peak, abs=1e-12) and kl_peak < 1e-20


def test_region_scores_match_models(room, sensor_cfg, library):
    """The cached-cast scores equal each model's own point / local-GBP likelihoods."""
    s = common.build_sensor(room, sensor_cfg, num_beams=9)
    cells = kld.make_cells(room, None, 1.0, 2, 5, torch.Generator().manual_seed(0))
    casts = kld.cast_cells(s.caster, cells.sample_poses, s.angles, s.range_max)
    poses = torch.tensor([[2.2, 1.7, 0.4], [3.1, 2.5, -2.0]])
    scans = s.simulator.simulate(poses, s.angles, torch.Generator().manual_seed(3))
    scans.ranges[1, 0] = float("nan")  # one scan with an invalid beam (the GBP's masked path)
    c, n = cells.num_cells, cells.sample_poses.shape[1]
    flat = cells.sample_poses.reshape(-1, 3)
    for name in ("beam", "gbp", "likelihood_field", "uniform"):
        m = common.build_model(dict(library[name], fit={"enabled": False}), room, s)
        got = kld.region_scores(m, scans, cells, casts)
        for t in range(2):
            if name == "gbp":
                ref = m.log_likelihood_from_casts(scans[t], m.cast_samples(cells.sample_poses, s.angles, s.range_max))
            else:
                ll = m.log_likelihood(scans[t], flat).double().reshape(c, n)
                ref = torch.logsumexp(ll, 1) - math.log(n)
            torch.testing.assert_close(got[t], ref.double(), rtol=1e-5, atol=1e-4, msg=name)


def test_kld_end_to_end_and_resume(room, sensor_cfg, library, tmp_path, monkeypatch):
    names = ["uniform", "beam", "likelihood_field", "gbp"]
    full = kld.run(room, sensor_cfg, tmp_path / "full", models=names, model_library=library, num_beams=[5, 9],
                   **KLD_TINY)
    res = json.loads((tmp_path / "full" / "results.json").read_text())
    # a study with a GBP also scores the untempered GBP and the oracle Gaussian beside it
    assert set(res["units"]) == {f"{m}/{b}" for m in names + ["gbp_untempered", "oracle_gaussian"] for b in (5, 9)}
    c = res["num_cells"]
    for u in res["units"].values():
        assert u["kld"]["mean"] >= 0 and len(u["kld_per_true_cell"]) == 4
    eps = KLD_TINY.get("epsilon", 1e-10)
    direction = res["protocol"]["direction"]
    for b in (5, 9):
        assert res["units"][f"uniform/{b}"]["kld"]["mean"] == pytest.approx(kld.uniform_kld(c, eps, direction),
                                                                            rel=1e-9)
    z = 1 + (c - 1) * eps
    # KL(uniform || truth) = -log C + log z - (C - 1) / C log eps; KL(truth || uniform) = log C - H(p)
    assert res["uniform_kld_exact_variants"]["model_truth/sum"] == pytest.approx(
        -math.log(c) + math.log(z) - (c - 1) / c * math.log(eps))
    assert res["uniform_kld_exact_variants"]["truth_model/product"] == pytest.approx(
        math.log(c) - (math.log(z) - (c - 1) * eps * math.log(eps) / z))
    assert res["uniform_kld_exact"] == res["uniform_kld_exact_variants"][f"{direction}/{res['protocol']['aggregation']}"]
    for u in res["units"].values():
        assert all(math.isfinite(v) and v >= -1e-9 for v in u["neg_log_q_true_per_cell"])
    assert (tmp_path / "full" / "kld.png").stat().st_size > 5000 and (tmp_path / "full" / "kld.csv").exists()
    # interrupted run: a subset first, then the full lists in the same folder (speed only: no figures)
    monkeypatch.setattr(kld, "_plot", lambda *a, **k: None)
    monkeypatch.setattr(kld, "_plot_grids", lambda *a, **k: None)
    part = tmp_path / "part"
    kld.run(room, sensor_cfg, part, models=["beam", "gbp"], model_library=library, num_beams=[5], **KLD_TINY)
    first = json.loads((part / "results.json").read_text())
    assert set(first["units"]) == {"beam/5", "gbp/5", "gbp_untempered/5", "oracle_gaussian/5"}
    kld.run(room, sensor_cfg, part, models=names, model_library=library, num_beams=[5, 9], **KLD_TINY)
    resumed = json.loads((part / "results.json").read_text())
    assert resumed["units"]["beam/5"]["seconds"] == first["units"]["beam/5"]["seconds"]  # not recomputed
    for key, u in res["units"].items():
        assert resumed["units"][key]["kld_per_true_cell"] == pytest.approx(u["kld_per_true_cell"], rel=1e-9), key


# ------------------------------------------------------------------------------ filters
def test_tracking_end_to_end(room, sensor_cfg, library, particle_cfg, tmp_path):
    res = tracking.run(room, sensor_cfg, tmp_path, models=["likelihood_field", "beam"], model_library=library,
                       filter=particle_cfg, num_beams=[8], num_runs=2, num_particles=60, waypoints=WAYPOINTS,
                       max_steps=12)
    rows = {r["model"]: r for r in res["summary"]}
    assert set(rows) == {"likelihood_field", "beam"}
    assert len(rows["likelihood_field"]["curve_mean"]) == 12
    assert rows["likelihood_field"]["mean_error"] < 0.3
    # the divergence rate is the share of runs that end more than divergence_threshold (1 m) off
    finals = [u["position_error"][-1] for u in res["units"].values() if u["model"] == "beam"]
    assert len(finals) == 2 and rows["beam"]["runs"] == 2
    assert rows["beam"]["divergence_rate"] == sum(f > 1.0 for f in finals) / 2
    assert (tmp_path / "tracking.png").exists() and (tmp_path / "tracking.csv").exists()


def test_tracking_needs_waypoints_off_office(room, sensor_cfg, library, tmp_path):
    with pytest.raises(ValueError, match="waypoints"):
        tracking.run(room, sensor_cfg, tmp_path, models=["uniform"], model_library=library, num_runs=1)


def test_tracking_histogram_filter(room, sensor_cfg, library, tmp_path, monkeypatch):
    monkeypatch.setattr(tracking, "_plot", lambda *a, **k: None)  # speed only: test_tracking_end_to_end checks it
    hist = dict(filter_config("histogram"), cell_size=0.5, heading_bins=8, samples=2)
    res = tracking.run(room, sensor_cfg, tmp_path, models=["likelihood_field"], model_library=library, filter=hist,
                       num_beams=[8], num_runs=1, num_particles=None, waypoints=WAYPOINTS, max_steps=4,
                       init_std=[0.3, 0.3, 0.2])
    assert res["summary"][0]["mean_error"] < 1.0


def test_global_localization_end_to_end(room, sensor_cfg, library, particle_cfg, tmp_path):
    res = global_localization.run(room, sensor_cfg, tmp_path, models=["likelihood_field", "beam"],
                                  model_library=library, filter=particle_cfg, num_beams=8, num_particles=[40, 120],
                                  num_trials=3, waypoints=WAYPOINTS, integrations=3)
    assert set(res["units"]) == {"likelihood_field/40", "likelihood_field/120", "beam/40", "beam/120"}
    for u in res["units"].values():
        assert u["trials"] == 3 and all(0.0 <= f <= 1.0 + 1e-6 for f in u["fraction_within"])
        # a success is a trial that ends with more than success_fraction (0.95) of the mass within reach
        assert u["successes"] == sum(f > 0.95 for f in u["fraction_within"])
        assert u["success_rate"] == u["successes"] / 3 and u["ci_low"] <= u["success_rate"] <= u["ci_high"]
    assert (tmp_path / "global_localization.png").exists()


def test_timing_end_to_end(room, sensor_cfg, library, particle_cfg, tmp_path, monkeypatch):
    monkeypatch.setattr(timing, "_plot", lambda *a, **k: None)  # speed only: tests/test_experiment_timing.py checks it
    res = timing.run(room, sensor_cfg, tmp_path, models=["likelihood_field", "gbp"], model_library=library,
                     filter=particle_cfg, num_beams=8, num_particles=[10, 40], repeats=1, warmup=0, likelihood=None)
    assert set(res["units"]) == {"likelihood_field/10", "likelihood_field/40", "gbp/10", "gbp/40"}
    for u in res["units"].values():  # repeats=1: the unit's time is its one iteration, split in its parts
        assert u["all_seconds"] == [u["seconds"]]
        assert u["seconds"] == pytest.approx(u["seconds_simulate"] + u["seconds_predict"] + u["seconds_update"])
    assert set(res["loglog_slope"]) == {"likelihood_field", "gbp"}
    assert (tmp_path / "timing.csv").read_text().startswith("model,")


# ------------------------------------------------------------------------------ entry point
def _no_kld_figures(monkeypatch):
    """Speed only, in this process (the ``[here]`` runs): the KL-D figures are not drawn
    (test_kld_end_to_end_and_resume checks them)."""
    monkeypatch.setattr(kld, "_plot", lambda *a, **k: None)
    monkeypatch.setattr(kld, "_plot_grids", lambda *a, **k: None)


def test_train_eval_kld_job(train_eval_cli, tmp_path, monkeypatch):
    """`train_eval.py experiment=kld` on a small part of the office, models from the library."""
    _no_kld_figures(monkeypatch)
    run_dir = tmp_path / "run"
    proc = train_eval_cli(f"hydra.run.dir={run_dir}", "experiment=kld",
                          "experiment.models=[uniform,likelihood_field]", "experiment.num_beams=[7]",
                          "experiment.bounds=[1.0,4.0,1.0,4.0]", "experiment.cell_size=1.0", "experiment.heading_bins=2",
                          "experiment.samples=4", "experiment.num_true_cells=2", "experiment.test_scans=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((run_dir / "results.json").read_text())
    assert set(res["units"]) == {"uniform/7", "likelihood_field/7"}


def test_train_eval_model_group_when_models_null(train_eval_cli, tmp_path, monkeypatch):
    _no_kld_figures(monkeypatch)
    run_dir = tmp_path / "run"
    proc = train_eval_cli(f"hydra.run.dir={run_dir}", "experiment=kld",
                          "experiment.models=null", "model=uniform", "experiment.num_beams=null", "sensor=laser_31",
                          "experiment.bounds=[1.0,3.0,1.0,3.0]", "experiment.cell_size=1.0", "experiment.heading_bins=2",
                          "experiment.samples=2", "experiment.num_true_cells=1", "experiment.test_scans=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert set(json.loads((run_dir / "results.json").read_text())["units"]) == {"uniform/31"}


def test_summaries_describe_only_the_units_this_run_asked_for(room, sensor_cfg, library, tmp_path, monkeypatch):
    """A rerun with fewer runs in the same folder reuses the stored units but summarises only
    the ones it asked for (results.json keeps the others for later reuse)."""
    monkeypatch.setattr(tracking, "_plot", lambda *a, **k: None)  # speed only: no figure is checked here
    kw = dict(models=["likelihood_field"], model_library=library, num_beams=[9], max_steps=4, num_particles=50,
              waypoints=WAYPOINTS)
    tracking.run(room, sensor_cfg, tmp_path, num_runs=2, **kw)
    res = tracking.run(room, sensor_cfg, tmp_path, num_runs=1, **kw)
    assert set(res["units"]) == {"likelihood_field/9/0"}
    assert set(json.loads((tmp_path / "results.json").read_text())["units"]) == {"likelihood_field/9/0",
                                                                                 "likelihood_field/9/1"}
    (row,) = res["summary"]
    assert row["runs"] == 1
    csv_text = (tmp_path / "tracking.csv").read_text().splitlines()
    assert len(csv_text) == 2 and ",1," in csv_text[1]
