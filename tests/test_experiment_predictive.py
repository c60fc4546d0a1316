"""``experiment=predictive`` (paper Fig. 1) at a tiny size: through Hydra compose and run()."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from gbptorch.experiments import common, predictive
from gbptorch.maps import synthetic
from gbptorch.experiments.component_configs import MODEL_NAMES, filter_config, model_config

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]
TINY_GBP = ["model_library.gbp.fit.num_poses=3", "model_library.gbp.fit.samples=6",
            "model_library.gbp.fit.iterations=1", "model_library.gbp.fit.max_iter=10"]


def _yaml(path: Path) -> dict:
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def _run_experiment(cfg, out):
    from train_eval import run_experiment

    return run_experiment(cfg, out)


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    lib = {name: model_config(name) for name in MODEL_NAMES}
    lib["gbp"]["fit"].update(num_poses=3, samples=6, iterations=1, max_iter=10)
    lib["gbp"]["cache_dir"] = str(tmp_path_factory.mktemp("cache"))
    return lib


def test_config_defaults(hydra_conf, compose_quick):
    cfg = compose_quick("experiment=predictive")
    e = cfg.experiment
    assert e._target_ == "gbptorch.experiments.predictive.run" and e.name == "predictive"
    assert e.models == "gbp" and e.band == 2.0
    assert list(e.sigma_x)[:2] == [0.0, 0.0] and math.degrees(e.sigma_x[2]) == pytest.approx(5.0, abs=1e-4)


def test_predictive_through_compose(hydra_conf, compose_quick, tmp_path, monkeypatch):
    """The band covers most beams of held-out scans, the dense prediction is finite and wider
    where the casts spread, and a rerun reuses the unit."""
    cfg = compose_quick(*ROOM, *TINY_GBP, "experiment=predictive", "sensor=laser_31", "experiment.pose=[2.0,1.5,0.4]",
                        "experiment.num_beams=15", "experiment.samples=8", "experiment.test_scans=12",
                        "experiment.num_test_angles=60", f"model_library.gbp.cache_dir={tmp_path / 'cache'}")
    out = tmp_path / "run"
    res = _run_experiment(cfg, out)
    for name in ("results.json", "predictive.csv", "predictive.png", "config.yaml"):
        assert (out / name).is_file(), name
    u = res["units"]["gbp"]
    assert u["pose"] == pytest.approx([2.0, 1.5, 0.4]) and u["samples"] == 8 and len(u["casts"]) == 8
    # the +-2 sigma band holds most valid beams of the held-out scans (4 % of the simulated
    # readings are outliers by the sensor config)
    assert u["coverage"]["mean"] >= 0.8, u["coverage"]
    assert math.isfinite(u["log_density"]["mean"]) and math.isfinite(u["marginal_log_density"]["mean"])
    std = torch.tensor(u["std"])
    assert std.shape == (60,) and bool((std > 0).all())
    # the std at the beams follows the spread of the casts: the beam with the widest spread of
    # its casts has a wider band than the one with the narrowest
    spread = torch.tensor(u["casts"]).std(0)
    sb = torch.tensor(u["std_beams"])
    assert sb[spread.argmax()] > 2 * sb[spread.argmin()]
    rows = list(csv.DictReader((out / "predictive.csv").open()))
    assert sum(r["kind"] == "prediction" for r in rows) == 60 and sum(r["kind"] == "scan" for r in rows) == 15
    scan_rows = [r for r in rows if r["kind"] == "scan"]
    for r in scan_rows:  # the band columns are mean -+ 2 std
        assert float(r["upper"]) - float(r["lower"]) == pytest.approx(4 * float(r["std"]), rel=1e-6)
    stored = json.loads((out / "results.json").read_text())
    assert stored == json.loads(json.dumps(res))
    monkeypatch.setattr(predictive, "_plot", lambda *a, **k: None)  # speed only: the figure was checked above
    again = _run_experiment(cfg, out)
    assert again["units"] == stored["units"]


def test_band_comes_from_the_returned_casts(library):
    """predict_at_pose's curves are the local GBP of the casts it returns: at the beams they
    equal the dense reference posterior of those casts (GBPDensity.posterior), and the dense
    grid's end points (the first and last beam) give the same prediction."""
    room = synthetic.rectangular_room(5.0, 4.0)
    s = common.build_sensor(room, _yaml(CONF / "sensor" / "laser_31.yaml"), num_beams=9)
    m = common.build_model(dict(library["gbp"], sigma_x=[0.0, 0.0, 0.0873], samples=6, unknown_cells="caster"),
                           room, s)
    pose = torch.tensor([2.0, 1.5, 0.4])
    test = torch.linspace(float(s.angles[0]), float(s.angles[-1]), 17, dtype=torch.float64)
    pred = predictive.predict_at_pose(m, pose, s.angles, test, s.range_max, common.make_generator(0, "t"))
    assert pred["casts"].shape == (6, 9) and pred["mean"].shape == (17,)
    assert bool((pred["casts"].std(0) > 0).any())  # the heading spread gives different casts
    c = pred["casts"].double()
    mu, cov = m.density.posterior(c.mean(0)[None], c.var(0)[None], s.angles, 6, s.range_max)
    assert torch.allclose(pred["mean_beams"], mu[0], rtol=1e-9, atol=1e-9)
    assert torch.allclose(pred["var_beams"], torch.diagonal(cov[0]), rtol=1e-7, atol=1e-10)
    assert float(pred["mean"][0]) == pytest.approx(float(pred["mean_beams"][0]), rel=1e-9)
    assert float(pred["var"][-1]) == pytest.approx(float(pred["var_beams"][-1]), rel=1e-7)
    # the same generator gives the same casts (the study is reproducible)
    again = predictive.predict_at_pose(m, pose, s.angles, test, s.range_max, common.make_generator(0, "t"))
    assert torch.equal(again["casts"], pred["casts"])


def test_random_pose_is_free_and_seeded():
    room = synthetic.rectangular_room(5.0, 4.0)
    a = predictive.resolve_pose(room, None, seed=3, clearance=0.5)
    assert torch.equal(a, predictive.resolve_pose(room, None, seed=3, clearance=0.5))
    assert 0.5 <= float(a[0]) <= 4.5 and 0.5 <= float(a[1]) <= 3.5


@pytest.mark.parametrize("overrides, message", [
    (["experiment.pose=[9.0,9.0,0.0]"], r"experiment.pose=\[9.0, 9.0, 0.0\] is not in free space"),
    (["experiment.pose=[0.02,1.0,0.0]"], "is not in free space"),
    (["experiment.pose=[1.0,1.0]"], "experiment.pose must have 3 entries"),
    (["experiment.sigma_x=[0.0,-0.1,0.1]"], "experiment.sigma_x must be a finite number >= 0"),
    (["experiment.num_test_angles=1"], "experiment.num_test_angles must be an integer >= 2, got 1"),
    (["experiment.test_scans=0"], "experiment.test_scans must be an integer >= 1, got 0"),
    (["experiment.samples=1"], "experiment.samples must be an integer >= 2, got 1"),
    (["experiment.band=0"], "experiment.band must be a finite number > 0"),
    (["experiment.models=beam"], "the predictive study needs GBP models; 'beam'"),
])
def test_bad_settings_are_value_errors_naming_the_key(hydra_conf, compose_quick, tmp_path, overrides, message):
    cfg = compose_quick(*ROOM, "experiment=predictive", "experiment.pose=[2.0,1.5,0.4]", *overrides)
    with pytest.raises(ValueError, match=message):
        _run_experiment(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()
