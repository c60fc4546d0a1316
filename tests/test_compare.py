"""``experiment=compare`` (the default job of ``train_eval.py``) at a tiny size, through the compose path:
all four models (e2e tier), and uniform / likelihood field (conftest's shared ``tiny_compare`` run)."""

from __future__ import annotations

import csv
import json
import shutil

import pytest
from hydra import compose

MODELS = ["uniform", "beam", "likelihood_field", "gbp"]


def test_default_experiment_is_compare(hydra_conf, compose_quick):
    cfg = compose(config_name="config", return_hydra_config=True)
    assert cfg.hydra.runtime.choices["experiment"] == "compare"
    assert cfg.experiment.name == "compare" and list(cfg.experiment.models) == MODELS
    assert cfg.experiment.num_beams == 31 and cfg.map._target_.endswith("office")
    # the simulate job stays available
    assert compose_quick("experiment=simulate").experiment.name == "simulate"


def _check_outputs(out, res, models, runs, steps):
    for name in ("results.json", "compare.csv", "compare.png", "tracking/results.json", "kld/results.json"):
        assert (out / name).is_file(), name
    assert (out / "compare.png").stat().st_size > 10_000
    rows = {r["model"]: r for r in csv.DictReader((out / "compare.csv").open())}
    assert list(rows) == models
    for r in rows.values():
        assert r["runs"] == str(runs) and r["steps"] == str(steps) and r["num_beams"] == "31"
        for key in ("median_error_m", "mean_error_m", "divergences", "ms_per_step", "kld"):
            assert r[key] != "" and float(r[key]) >= 0.0, (r["model"], key)
    stored = json.loads((out / "results.json").read_text())
    assert set(stored["units"]) == set(models) and stored == json.loads(json.dumps(res))
    assert all(m in stored["table"] for m in models)
    return rows


def test_compare_two_models_table_and_resume(hydra_conf, compose_quick, tiny_compare, tmp_path, monkeypatch):
    """The shared tiny compare run (uniform, likelihood field; 2 runs x 30 steps): its files and
    table, the likelihood field tracking better than the uniform baseline, and a rerun in (a copy
    of) the folder reusing every unit."""
    from gbptorch.experiments import compare, kld, tracking
    from train_eval import run_experiment

    rows = _check_outputs(tiny_compare["dir"], tiny_compare["results"], ["uniform", "likelihood_field"], 2, 30)
    lf, uniform = rows["likelihood_field"], rows["uniform"]
    assert float(lf["mean_error_m"]) < float(uniform["mean_error_m"]), (lf["mean_error_m"], uniform["mean_error_m"])
    assert float(lf["median_error_m"]) < float(uniform["median_error_m"])
    out = tmp_path / "run"
    shutil.copytree(tiny_compare["dir"], out)
    before = json.loads((out / "tracking" / "results.json").read_text())["units"]
    for mod, name in ((compare, "_plot"), (tracking, "_plot"), (kld, "_plot"), (kld, "_plot_grids")):
        monkeypatch.setattr(mod, name, lambda *a, **k: None)  # speed only: the rerun's figures are not checked
    run_experiment(compose_quick(*tiny_compare["overrides"]), out)
    assert json.loads((out / "tracking" / "results.json").read_text())["units"] == before


@pytest.mark.e2e
def test_compare_tiny_end_to_end(hydra_conf, tmp_path):
    from train_eval import run_experiment

    cache = tmp_path / "cache"
    cfg = compose(config_name="config", overrides=[
        "experiment.num_runs=2", "experiment.max_steps=30",
        "experiment.kld.bounds=[1.0,5.0,1.0,5.0]", "experiment.kld.cell_size=1.0", "experiment.kld.heading_bins=4",
        "experiment.kld.samples=6", "experiment.kld.num_true_cells=4", "experiment.kld.test_scans=2",
        "model_library.gbp.samples=4", "model_library.gbp.fit.num_poses=3", "model_library.gbp.fit.samples=6",
        "model_library.gbp.fit.iterations=1", "model_library.gbp.fit.max_iter=10",
        f"model_library.gbp.cache_dir={cache}",
    ])
    out = tmp_path / "run"
    res = run_experiment(cfg, out)
    rows = _check_outputs(out, res, MODELS, 2, 30)
    # a real property: a model that looks at the scans tracks better than the uniform baseline
    uniform = float(rows["uniform"]["mean_error_m"])
    for name in ("beam", "likelihood_field"):
        assert float(rows[name]["mean_error_m"]) < uniform, (name, rows[name]["mean_error_m"], uniform)
        assert float(rows[name]["median_error_m"]) < float(rows["uniform"]["median_error_m"])
    # rerun into the same folder: every unit is reused, nothing recomputed
    mtime = (out / "tracking" / "results.json").read_text()
    run_experiment(cfg, out)
    assert json.loads((out / "tracking" / "results.json").read_text())["units"] == json.loads(mtime)["units"]
