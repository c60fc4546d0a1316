"""The KL-D protocol options (issue 8 item 2): KL direction and aggregation over test scans
against hand-computed values on a 3-cell toy grid; the baselines' region likelihood, outlier
processes and max-range readings as options of the experiment."""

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


TINY = dict(bounds=None, cell_size=1.0, heading_bins=4, samples=4, num_true_cells=3, test_scans=2, num_beams=[7])


def test_protocol_options_in_the_experiment(room, setting, tmp_path):
    """The headline number follows direction / aggregation, every variant is stored, and the
    other options change what is scored."""
    sensor, lib = setting
    models = ["uniform", "beam", "likelihood_field"]
    a = kld.run(room, sensor, tmp_path / "a", models=models, model_library=lib, **TINY)
    b = kld.run(room, sensor, tmp_path / "b", models=models, model_library=lib, direction="truth_model",
                aggregation="product", **TINY)
    for key, u in a["units"].items():
        v = b["units"][key]
        assert u["variants"]["truth_model/product"]["kld"]["mean"] == pytest.approx(v["kld"]["mean"], rel=1e-9)
        assert v["variants"]["model_truth/sum"]["kld"]["mean"] == pytest.approx(u["kld"]["mean"], rel=1e-9)
    c = a["num_cells"]
    assert a["units"]["uniform/7"]["kld"]["mean"] == pytest.approx(kld.uniform_kld(c, 1e-10, "model_truth"))
    assert json.loads((tmp_path / "a" / "results.json").read_text())["protocol"]["direction"] == "model_truth"
    # the baselines at the cell centre score differently from the Monte-Carlo average; uniform does not change
    cen = kld.run(room, sensor, tmp_path / "c", models=models, model_library=lib, region="centre", **TINY)
    assert cen["units"]["uniform/7"]["kld"] == a["units"]["uniform/7"]["kld"]
    assert cen["units"]["beam/7"]["kld_per_true_cell"] != a["units"]["beam/7"]["kld_per_true_cell"]
    # without outlier processes / with max-range readings dropped the scans differ
    clean = kld.run(room, sensor, tmp_path / "d", models=["beam"], model_library=lib, outliers=False, **TINY)
    drop = kld.run(room, sensor, tmp_path / "e", models=["beam"], model_library=lib, max_range_readings="drop", **TINY)
    assert clean["units"]["beam/7"]["kld_per_true_cell"] != a["units"]["beam/7"]["kld_per_true_cell"]
    assert all(math.isfinite(x) for x in drop["units"]["beam/7"]["kld_per_true_cell"])


@pytest.mark.parametrize("key, value", [("direction", "up"), ("aggregation", "mean"), ("region", "corner"),
                                        ("max_range_readings", "score")])
def test_invalid_protocol_settings_name_the_key(room, setting, tmp_path, key, value):
    sensor, lib = setting
    with pytest.raises(ValueError, match=f"experiment.{key} must be one of"):
        kld.run(room, sensor, tmp_path, models=["uniform"], model_library=lib, **{**TINY, key: value})


def test_unknown_setting_is_named(room, setting, tmp_path):
    sensor, lib = setting
    with pytest.raises(ValueError, match=r"unknown settings \['num_cels'\]"):
        kld.run(room, sensor, tmp_path, models=["uniform"], model_library=lib, num_cels=3, **TINY)


def test_top1_does_not_count_ties(room, setting, tmp_path):
    """The uniform model ties every cell: its top-1 rate is 0, not 1."""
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
