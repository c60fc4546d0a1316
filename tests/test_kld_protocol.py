"""The KL-D protocol options: KL direction and aggregation over test scans against hand-computed
values on a 3-cell toy grid; the default reading (KL(truth || model), the scans' likelihoods
multiplied) and the literal one beside it; the epsilon sensitivity; the one-scan statistics; the
baselines' region likelihood, outlier processes and max-range readings as options of the
experiment."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from gbptorch.experiments import kld
from gbptorch.maps import synthetic
from gbptorch.experiments.component_configs import MODEL_NAMES, filter_config, model_config

CONF = Path(__file__).resolve().parents[1] / "conf"

# two test scans x three cells: the scans' likelihoods p(z_m | X_i)
LIK = [[0.5, 0.25, 0.25], [0.2, 0.6, 0.2]]
EPS = 0.01


def _hand(direction: str, aggregation: str, true: int) -> float:
    if aggregation == "product":
        s = [LIK[0][i] * LIK[1][i] for i in range(3)]
    else:
        s = [LIK[0][i] + LIK[1][i] for i in range(3)]
    q = [v / sum(s) for v in s]
    z = 1 + 2 * EPS
    p = [(1 if i == true else EPS) / z for i in range(3)]
    if direction == "truth_model":
        return sum(p[i] * math.log(p[i] / q[i]) for i in range(3))
    return sum(q[i] * math.log(q[i] / p[i]) for i in range(3))


@pytest.mark.parametrize("direction", kld.DIRECTIONS)
@pytest.mark.parametrize("aggregation", kld.AGGREGATIONS)
@pytest.mark.parametrize("true", [0, 1])
def test_kl_variants_match_hand_computed_values(direction, aggregation, true):
    ll = torch.log(torch.tensor(LIK, dtype=torch.float64))  # (m, C)
    scores = kld.aggregate(ll, aggregation)
    kl, nlq = kld.kl_binary(scores, true, EPS, direction)
    assert kl == pytest.approx(_hand(direction, aggregation, true), rel=1e-12)
    # the variants helper gives the same numbers for every true cell at once
    variants = kld.kld_variants(ll[None], [true], EPS)
    assert variants[f"{direction}/{aggregation}"][0][0] == pytest.approx(kl, rel=1e-12)
    assert nlq > 0


def test_the_variants_differ_on_the_toy_grid():
    """The choices matter: the four numbers are distinct (so a wrong default would show)."""
    vals = {(d, a): _hand(d, a, 0) for d in kld.DIRECTIONS for a in kld.AGGREGATIONS}
    assert len({round(v, 9) for v in vals.values()}) == 4


def test_model_truth_needs_epsilon_and_bad_options_are_named():
    with pytest.raises(ValueError, match="epsilon > 0"):
        kld.kl_binary(torch.zeros(3), 0, 0.0, "model_truth")
    with pytest.raises(ValueError, match="direction must be one of"):
        kld.kl_binary(torch.zeros(3), 0, 0.1, "backwards")
    with pytest.raises(ValueError, match="aggregation must be one of"):
        kld.aggregate(torch.zeros(2, 3), "mean")


@pytest.fixture(scope="module")
def room():
    return synthetic.rectangular_room(5.0, 4.0)


@pytest.fixture(scope="module")
def setting():
    sensor = OmegaConf.to_container(OmegaConf.load(CONF / "sensor" / "laser_31.yaml"), resolve=True)
    lib = {name: model_config(name) for name in MODEL_NAMES}
    return sensor, lib


TINY = dict(bounds=None, cell_size=1.0, heading_bins=4, samples=4, region_samples=4, num_true_cells=3, test_scans=2,
            num_beams=[7], oracle=False, untempered=False)


def _no_figures(monkeypatch):
    """Speed only: the study's figures are not drawn (test_posterior_image_and_grid_plot checks them)."""
    monkeypatch.setattr(kld, "_plot", lambda *a, **k: None)
    monkeypatch.setattr(kld, "_plot_grids", lambda *a, **k: None)


def test_protocol_options_in_the_experiment(room, setting, tmp_path, monkeypatch):
    """The default is KL(truth || model) with multiplied likelihoods; the literal KL(model ||
    truth) with summed likelihoods is an option and stored beside it; every variant is stored,
    and the other options change what is scored."""
    _no_figures(monkeypatch)
    sensor, lib = setting
    models = ["uniform", "beam", "likelihood_field"]
    a = kld.run(room, sensor, tmp_path / "a", models=models, model_library=lib, **TINY)
    b = kld.run(room, sensor, tmp_path / "b", models=models, model_library=lib, direction="model_truth",
                aggregation="sum", **TINY)
    for key, u in a["units"].items():
        v = b["units"][key]
        assert u["variants"]["model_truth/sum"]["kld"]["mean"] == pytest.approx(v["kld"]["mean"], rel=1e-9)
        assert v["variants"]["truth_model/product"]["kld"]["mean"] == pytest.approx(u["kld"]["mean"], rel=1e-9)
    c = a["num_cells"]
    assert a["units"]["uniform/7"]["kld"]["mean"] == pytest.approx(kld.uniform_kld(c, 1e-10, "truth_model"))
    assert b["units"]["uniform/7"]["kld"]["mean"] == pytest.approx(kld.uniform_kld(c, 1e-10, "model_truth"))
    stored = json.loads((tmp_path / "a" / "results.json").read_text())
    assert stored["protocol"] == dict(direction="truth_model", aggregation="product", epsilon=1e-10,
                                      region="monte_carlo", outliers=True, max_range_readings="keep")
    # the baselines at the cell centre score differently from the Monte-Carlo average; uniform does not change
    cen = kld.run(room, sensor, tmp_path / "c", models=models, model_library=lib, region="centre", **TINY)
    assert cen["units"]["uniform/7"]["kld"] == a["units"]["uniform/7"]["kld"]
    assert cen["units"]["beam/7"]["kld_per_true_cell"] != a["units"]["beam/7"]["kld_per_true_cell"]
    # without outlier processes / with max-range readings dropped the scans differ
    clean = kld.run(room, sensor, tmp_path / "d", models=["beam"], model_library=lib, outliers=False, **TINY)
    drop = kld.run(room, sensor, tmp_path / "e", models=["beam"], model_library=lib, max_range_readings="drop", **TINY)
    assert clean["units"]["beam/7"]["kld_per_true_cell"] != a["units"]["beam/7"]["kld_per_true_cell"]
    assert all(math.isfinite(x) for x in drop["units"]["beam/7"]["kld_per_true_cell"])


def test_default_config_reads_the_text():
    cfg = kld.KLDConfig()
    assert (cfg.direction, cfg.aggregation) == ("truth_model", "product")
    assert cfg.epsilon_sensitivity == [1e-6, 1e-10, 1e-20] and 64 <= cfg.region_samples <= 256


def test_epsilon_sensitivity_of_each_direction():
    """The uniform posterior in closed form at each epsilon: KL(model || truth) grows like
    -log eps (the tiny value decides it), KL(truth || model) moves by less than 1e-3 nats."""
    c, eps = 50, [1e-6, 1e-10, 1e-20]
    per_scan = torch.zeros(2, 3, c)  # two true cells, three scans, a flat posterior
    table = kld.kld_by_epsilon(per_scan, [4, 17], eps)
    assert list(table) == ["1e-06", "1e-10", "1e-20"]
    for e in eps:
        row = table[f"{e:g}"]
        for a in kld.AGGREGATIONS:
            for d in kld.DIRECTIONS:
                assert row[f"{d}/{a}"] == pytest.approx(kld.uniform_kld(c, e, d), rel=1e-9)
    mt = [table[f"{e:g}"]["model_truth/sum"] for e in eps]
    tm = [table[f"{e:g}"]["truth_model/product"] for e in eps]
    assert mt[2] - mt[0] > 30 and max(tm) - min(tm) < 1e-3


def test_one_scan_stats_by_hand():
    """Two scans, three cells, true cell 0: scan 1 is far more likely at cell 2 than any scan
    anywhere else, so the summed likelihoods pick cell 2 (the one scan decides), while the
    product prefers the true cell by (0 + 0) - (-30 + 5) = 25 nats."""
    ll = torch.tensor([[[0.0, -1.0, -30.0], [0.0, -2.0, 5.0]]], dtype=torch.float64)
    st = kld.one_scan_stats(ll, [0])
    assert st["decided"] == 1.0 and st["decided_per_true_cell"] == [True]
    assert st["product_margin_median"] == pytest.approx(25.0)
    assert st["top_scan_weight_median"] == pytest.approx(1 / (1 + math.exp(-35.0)))
    # the same scans when scan 1 peaks at the true cell: the winner is the true cell, margin 0
    ll2 = ll.clone()
    ll2[0, 1] = torch.tensor([5.0, -2.0, 0.0])
    st2 = kld.one_scan_stats(ll2, [0])
    assert st2["decided"] == 1.0 and st2["product_margin_median"] == 0.0
    # a flat posterior has no unique winner: nothing is decided
    assert kld.one_scan_stats(torch.zeros(1, 2, 3), [0])["decided"] == 0.0


@pytest.mark.parametrize("key, value", [("direction", "up"), ("aggregation", "mean"), ("region", "corner"),
                                        ("max_range_readings", "score")])
def test_invalid_protocol_settings_name_the_key(room, setting, tmp_path, key, value):
    sensor, lib = setting
    with pytest.raises(ValueError, match=f"experiment.{key} must be one of"):
        kld.run(room, sensor, tmp_path, models=["uniform"], model_library=lib, **{**TINY, key: value})


@pytest.mark.parametrize("key, value, match", [
    ("region_samples", 0, "experiment.region_samples must be an integer >= 1"),
    ("region_samples", [8, "x"], "experiment.region_samples"),
    ("epsilon_sensitivity", [1e-6, 0.0], "experiment.epsilon_sensitivity"),
    ("oracle", "yes", "experiment.oracle must be true or false"),
    ("untempered", 1, "experiment.untempered must be true or false"),
])
def test_invalid_study_settings_name_the_key(room, setting, tmp_path, key, value, match):
    sensor, lib = setting
    with pytest.raises(ValueError, match=match):
        kld.run(room, sensor, tmp_path, models=["uniform"], model_library=lib, **{**TINY, key: value})


def test_unknown_setting_is_named(room, setting, tmp_path):
    sensor, lib = setting
    with pytest.raises(ValueError, match=r"unknown settings \['num_cels'\]"):
        kld.run(room, sensor, tmp_path, models=["uniform"], model_library=lib, num_cels=3, **TINY)


def test_top1_does_not_count_ties(room, setting, tmp_path, monkeypatch):
    """The uniform model ties every cell: its top-1 rate is 0, not 1."""
    _no_figures(monkeypatch)
    sensor, lib = setting
    res = kld.run(room, sensor, tmp_path, models=["uniform", "beam"], model_library=lib, **TINY)
    assert res["units"]["uniform/7"]["top1"] == 0.0
    assert 0.0 <= res["units"]["beam/7"]["top1"] <= 1.0


def test_posterior_image_and_grid_plot(room, setting, tmp_path):
    """Fig. 6c: the posterior image sums to 1 over the cells, and kld_grid.png is written."""
    sensor, lib = setting
    res = kld.run(room, sensor, tmp_path, models=["beam", "likelihood_field"], model_library=lib, **TINY)
    cells = kld.make_cells(room, None, TINY["cell_size"], TINY["heading_bins"], TINY["samples"],
                           kld.make_generator(0, "kld", "cells"))
    u = res["units"]["beam/7"]
    img = kld.posterior_image(u["example_scores"], cells, TINY["cell_size"])
    assert img.shape == cells.shape[1:]
    assert float(torch.nan_to_num(img).sum()) == pytest.approx(1.0, abs=1e-9)
    assert (tmp_path / "kld_grid.png").stat().st_size > 5000
