"""``experiment=hetero_fit`` (paper Fig. 3): the fit on constructed data, and a tiny run through
Hydra compose and run()."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch

from gbptorch.experiments import common, hetero_fit
from gbptorch.maps import synthetic

ROOT = Path(__file__).resolve().parents[1]
ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]
TINY = ["experiment=hetero_fit", "sensor=laser_31", "experiment.num_poses=2", "experiment.samples=5",
        "experiment.test_scans=4", "experiment.num_beams=9", "experiment.max_iter=3", "experiment.max_steps=30",
        "experiment.num_test_angles=20"]


def _run_experiment(cfg, out):
    from train_eval import run_experiment

    return run_experiment(cfg, out)


def _data(std: torch.Tensor, angles: torch.Tensor, s: int, t: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 3.0 + torch.sin(2.0 * angles)
    return (f + std * torch.randn(s, angles.numel(), generator=g, dtype=torch.float64),
            f + std * torch.randn(t, angles.numel(), generator=g, dtype=torch.float64))


ANGLES = torch.linspace(-math.pi / 2, math.pi / 2, 25, dtype=torch.float64)


def test_heteroscedastic_wins_where_the_noise_depends_on_the_angle():
    std = torch.where(ANGLES < 0, 0.02, 0.5)  # 25x the noise std on the left half
    train, test = _data(std, ANGLES, 8, 20)
    r = hetero_fit.fit_and_score(ANGLES, train, test, max_iter=10, max_steps=60)
    assert math.isfinite(r["nlpd_heteroscedastic"]) and math.isfinite(r["nlpd_constant"])
    assert r["nlpd_heteroscedastic"] < r["nlpd_constant"] - 0.5, r
    assert r["improvement"] == pytest.approx(r["nlpd_constant"] - r["nlpd_heteroscedastic"])
    # it recovers the two noise levels (within a factor 2 in std), the constant GP sits in between
    noise = torch.tensor(r["heteroscedastic"]["noise"]).sqrt()
    assert 0.01 < float(noise[2]) < 0.04 and 0.25 < float(noise[-3]) < 1.0
    c = math.sqrt(r["constant"]["noise"][0])
    assert 0.04 < c < 0.5
    # per beam: far better on the quiet side, where the constant noise is far too wide
    het, con = torch.tensor(r["nlpd_heteroscedastic_per_beam"]), torch.tensor(r["nlpd_constant_per_beam"])
    assert bool((het[:10] < con[:10]).all())
    # the fit history: the homoscedastic start and accepted heteroscedastic rounds
    assert r["history"][0]["iteration"] == 0 and r["history"][1]["accepted"]
    assert r["history"][1]["log_marginal_likelihood"] > r["history"][0]["log_marginal_likelihood"]


def test_heteroscedastic_does_not_overfit_constant_noise():
    train, test = _data(torch.full_like(ANGLES, 0.1), ANGLES, 8, 20, seed=1)
    r = hetero_fit.fit_and_score(ANGLES, train, test, max_iter=10, max_steps=60)
    assert abs(r["nlpd_heteroscedastic"] - r["nlpd_constant"]) < 0.05, r
    noise = torch.tensor(r["heteroscedastic"]["noise"]).sqrt()
    assert float(noise.max() / noise.min()) < 1.5


def test_fit_and_score_checks_shapes():
    with pytest.raises(ValueError, match="must agree"):
        hetero_fit.fit_and_score(ANGLES, torch.zeros(3, 25), torch.zeros(2, 24))


def test_pose_scans_are_seeded_casts_plus_noise():
    room = synthetic.rectangular_room(5.0, 4.0)
    s = common.build_sensor(room, {"num_beams": 5, "range_max": 10.0, "caster": "exact"})
    pose = torch.tensor([2.0, 1.5, 0.0])
    a, xs = hetero_fit.simulate_pose_scans(s.caster, pose, s.angles, 6, (0.0, 0.0, 0.0), 0.0,
                                           torch.Generator().manual_seed(0))
    # no spread, no noise: every scan is the cast at the pose (the beam straight ahead hits x = 4.9)
    assert a.shape == (6, 5) and torch.allclose(a, a[:1].expand(6, 5))
    assert float(a[0, 2]) == pytest.approx(4.9 - 2.0, abs=1e-4)
    b, _ = hetero_fit.simulate_pose_scans(s.caster, pose, s.angles, 6, (0.0, 0.0, 0.1), 0.03,
                                          torch.Generator().manual_seed(0))
    c, _ = hetero_fit.simulate_pose_scans(s.caster, pose, s.angles, 6, (0.0, 0.0, 0.1), 0.03,
                                          torch.Generator().manual_seed(0))
    assert torch.equal(b, c) and float(b.std(0).min()) > 0.0


def test_hetero_fit_through_compose(hydra_conf, compose_quick, tmp_path, monkeypatch):
    cfg = compose_quick(*ROOM, *TINY)
    out = tmp_path / "run"
    res = _run_experiment(cfg, out)
    for name in ("results.json", "hetero_fit.csv", "hetero_fit.png"):
        assert (out / name).is_file(), name
    sm = res["summary"]
    assert sm["fitted_poses"] == 2 and sm["failed_poses"] == 0
    for key in ("heteroscedastic", "constant", "improvement"):
        assert math.isfinite(sm[key]["mean"]) and sm[key]["n"] == 2
        assert sm[key]["ci_low"] <= sm[key]["mean"] <= sm[key]["ci_high"]
    for u in res["units"].values():
        assert len(u["train"]) == 5 and len(u["heteroscedastic"]["mean"]) == 20
        assert u["improvement"] == pytest.approx(u["nlpd_constant"] - u["nlpd_heteroscedastic"])
    assert sm["heteroscedastic_better"] == sum(u["improvement"] > 0 for u in res["units"].values())
    rows = list(csv.DictReader((out / "hetero_fit.csv").open()))
    assert [r["pose"] for r in rows] == ["0", "1"]
    assert float(rows[0]["nlpd_constant"]) == pytest.approx(res["units"]["pose/0"]["nlpd_constant"])
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(res))
    # a rerun reuses every pose; one more pose computes only that one
    calls = []
    real = hetero_fit.fit_and_score
    monkeypatch.setattr(hetero_fit, "fit_and_score", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(hetero_fit, "_plot", lambda *a, **k: None)  # speed only: the figure was checked above
    again = _run_experiment(cfg, out)
    assert calls == [] and again["units"] == res["units"]
    more = _run_experiment(compose_quick(*ROOM, *TINY, "experiment.num_poses=3"), out)
    assert len(calls) == 1 and set(more["units"]) == {"pose/0", "pose/1", "pose/2"}
    assert more["units"]["pose/0"] == res["units"]["pose/0"]


def test_failed_fit_is_recorded_not_fatal(tmp_path, monkeypatch):
    room = synthetic.rectangular_room(5.0, 4.0)
    sensor = {"num_beams": 9, "range_max": 10.0, "caster": "marching", "noise": {"sigma_hit": 0.03}}
    real = hetero_fit.fit_and_score
    n = []

    def flaky(*a, **k):
        n.append(1)
        if len(n) == 1:
            raise RuntimeError("boom")
        return real(*a, **k)

    monkeypatch.setattr(hetero_fit, "fit_and_score", flaky)
    res = hetero_fit.run(room, sensor, tmp_path, num_poses=2, samples=4, test_scans=3, max_iter=2, max_steps=20)
    sm = res["summary"]
    assert sm["fitted_poses"] == 1 and sm["failed_poses"] == 1 and sm["errors"] == {"0": "RuntimeError: boom"}
    assert (tmp_path / "hetero_fit.png").is_file()


@pytest.mark.parametrize("overrides, message", [
    (["experiment.num_poses=0"], "experiment.num_poses must be an integer >= 1, got 0"),
    (["experiment.samples=1"], "experiment.samples must be an integer >= 2, got 1"),
    (["experiment.test_scans=0"], "experiment.test_scans must be an integer >= 1, got 0"),
    (["experiment.noise_std=-0.1"], "experiment.noise_std must be a finite number >= 0"),
    (["experiment.sigma_x=[0.0,0.1]"], "experiment.sigma_x must have 3 entries"),
    (["experiment.distance=euclid"], "experiment.distance must be one of"),
    (["experiment.nu=2.0"], "experiment.nu must be 0.5, 1.5 or 2.5"),
    (["experiment.max_iter=0"], "experiment.max_iter must be an integer >= 1, got 0"),
    (["experiment.plot_pose=2"], r"experiment.plot_pose must be < experiment.num_poses \(2\)"),
    (["experiment.sigma_x=[0.0,0.0,0.0]", "experiment.noise_std=0.0"], "would be identical"),
])
def test_bad_settings_are_value_errors_naming_the_key(hydra_conf, compose_quick, tmp_path, overrides, message):
    cfg = compose_quick(*ROOM, *TINY, *overrides)
    with pytest.raises(ValueError, match=message):
        _run_experiment(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()


def test_failed_pose_is_retried_by_a_rerun(tmp_path, monkeypatch):
    room = synthetic.rectangular_room(5.0, 4.0)
    sensor = {"num_beams": 9, "range_max": 10.0, "caster": "marching", "noise": {"sigma_hit": 0.03}}
    args = dict(num_poses=1, samples=4, test_scans=3, max_iter=2, max_steps=20)
    real = hetero_fit.fit_and_score

    def fail(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(hetero_fit, "fit_and_score", fail)
    res = hetero_fit.run(room, sensor, tmp_path, **args)
    assert res["units"]["pose/0"]["error"] == "RuntimeError: boom" and res["summary"]["fitted_poses"] == 0
    assert not (tmp_path / "hetero_fit.png").exists()  # nothing to plot
    monkeypatch.setattr(hetero_fit, "fit_and_score", real)
    monkeypatch.setattr(hetero_fit, "_plot", lambda *a, **k: None)  # speed only: no figure is checked below
    res = hetero_fit.run(room, sensor, tmp_path, **args)
    assert "error" not in res["units"]["pose/0"] and res["summary"]["fitted_poses"] == 1
