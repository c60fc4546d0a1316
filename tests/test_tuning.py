"""Fair tuning (gbptorch/experiments/tuning.py): validation data apart from the evaluation's,
one criterion for every model, the tuned values saved next to the results."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from gbptorch.experiments import common
from gbptorch.experiments.tuning import validation_data, validation_score
from gbptorch.maps import synthetic
from gbptorch.experiments.component_configs import MODEL_NAMES, filter_config, model_config

CONF = Path(__file__).resolve().parents[1] / "conf"


def _yaml(p):
    return OmegaConf.to_container(OmegaConf.load(p), resolve=True)


@pytest.fixture(scope="module")
def setup():
    grid = synthetic.office(resolution=0.1)
    sensor = common.build_sensor(grid, _yaml(CONF / "sensor" / "laser_31.yaml"), num_beams=15)
    return grid, sensor


def test_likelihood_field_tuning_beats_the_hand_set_values(setup, tmp_path):
    grid, sensor = setup
    cfg = dict(model_config("likelihood_field"), tune=dict(enabled=True, scans=12, samples=4))
    hand = common.build_model(dict(cfg, tune={"enabled": False}), grid, sensor)
    tuned = common.build_model(cfg, grid, sensor, record_dir=tmp_path)
    rec = tuned.tuning
    assert len(rec["candidates"]) == 24
    assert rec["score"] == pytest.approx(max(c["score"] for c in rec["candidates"]))
    data = validation_data(grid, sensor, 12, 4, [0.1, 0.1, 0.05], 12345)
    assert validation_score(tuned, data) == pytest.approx(rec["score"])
    assert rec["score"] >= validation_score(hand, data)  # the hand-set values are among the candidates
    assert float(tuned.sigma_hit) == pytest.approx(rec["tuned"]["sigma_hit"])
    saved = json.loads((tmp_path / "tuned_likelihood_field_15beams.json").read_text())
    assert saved["tuned"] == rec["tuned"] and "criterion" in saved


def test_beam_model_tuned_by_em_beats_the_hand_set_values(setup):
    """EM against casts at the perturbed poses scores better than the hand-set sigma_hit = 0.2;
    EM against the true poses learns the simulator's 3 cm noise and is far worse (overconfident)."""
    from gbptorch.models import BeamModel
    from gbptorch.models.beam import fit_beam_model

    grid, sensor = setup
    cfg = dict(model_config("beam"), tune=dict(enabled=True, scans=30, samples=4))
    tuned = common.build_model(cfg, grid, sensor)
    hand = common.build_model(dict(cfg, tune={"enabled": False}), grid, sensor)
    data = validation_data(grid, sensor, 30, 4, [0.1, 0.1, 0.05], 12345)
    assert validation_score(tuned, data) > validation_score(hand, data)
    at_truth = fit_beam_model(data["scans"].ranges.reshape(-1),
                              sensor.caster.cast(data["poses"], sensor.angles).reshape(-1), sensor.range_max)
    assert at_truth["sigma_hit"] < 0.06  # the simulator's hit noise is 0.03 m (laser_31.yaml)
    keys = ("w_hit", "w_short", "w_max", "w_rand", "sigma_hit", "lambda_short")
    naive = BeamModel(sensor.caster, **{k: float(at_truth[k]) for k in keys})
    assert validation_score(naive, data) < validation_score(hand, data) - 5.0


def test_gbp_tuning_picks_the_best_candidate(setup):
    grid, sensor = setup
    cfg = dict(model_config("gbp"), fit={"enabled": False},
               tune=dict(enabled=True, scans=6, samples=3, sigma_x_scale=[1.0, 3.0], gbp_samples=[4]))
    tuned = common.build_model(cfg, grid, sensor)
    rec = tuned.tuning
    assert len(rec["candidates"]) == 2
    best = max(rec["candidates"], key=lambda c: c["score"])
    assert rec["tuned"]["sigma_x"] == best["sigma_x"]
    assert 0 < rec["tuned"]["outlier_probability"] < 0.5  # learned by EM (the config has an outlier term)
    assert all(math.isfinite(c["score"]) for c in rec["candidates"])


def test_validation_data_is_apart_from_the_evaluation_streams(setup):
    """The validation poses come from tune.seed only: other seeds give other poses."""
    grid, sensor = setup
    a = validation_data(grid, sensor, 5, 2, [0.1, 0.1, 0.05], 1)
    b = validation_data(grid, sensor, 5, 2, [0.1, 0.1, 0.05], 2)
    assert not torch.equal(a["poses"], b["poses"])
    torch.testing.assert_close(a["poses"], validation_data(grid, sensor, 5, 2, [0.1, 0.1, 0.05], 1)["poses"])


@pytest.mark.parametrize("tune, match", [(dict(scans=0), "tune.scans"), (dict(spread=[0.1, -1, 0]), "tune.spread")])
def test_bad_tune_settings_are_named(setup, tune, match):
    grid, sensor = setup
    cfg = dict(model_config("likelihood_field"), tune=dict(enabled=True, **tune))
    with pytest.raises(ValueError, match=match):
        common.build_model(cfg, grid, sensor)
