"""The KL-D study's region models: one region budget (poses per cell) for every model, nested
budgets on the same poses, the GBP tempered and untempered, the oracle Gaussian, and the
scoring shortcuts against the models' own region likelihoods."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from gbptorch.experiments import common, kld
from gbptorch.experiments.component_configs import MODEL_NAMES, model_config
from gbptorch.maps import synthetic

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = dict(bounds=None, cell_size=1.0, heading_bins=4, samples=4, num_true_cells=3, test_scans=2, num_beams=[7])
MODELS = ["uniform", "beam", "likelihood_field", "gbp"]


@pytest.fixture(autouse=True)
def _no_figures(monkeypatch):
    """Speed only: the study's figures are not drawn here (tests/test_experiments.py and
    tests/test_kld_protocol.py check them)."""
    monkeypatch.setattr(kld, "_plot", lambda *a, **k: None)
    monkeypatch.setattr(kld, "_plot_grids", lambda *a, **k: None)


@pytest.fixture(scope="module")
def room():
    return synthetic.rectangular_room(5.0, 4.0)


@pytest.fixture(scope="module")
def sensor_cfg():
    return OmegaConf.to_container(OmegaConf.load(CONF / "sensor" / "laser_31.yaml"), resolve=True)


@pytest.fixture(scope="module")
def library():
    lib = {name: model_config(name) for name in MODEL_NAMES}
    lib["gbp"]["fit"] = {"enabled": False}  # the default hyper-parameters: fast, and tempered (effective_beams 8)
    return lib


@pytest.fixture(scope="module")
def scene(room, sensor_cfg):
    """Cells with 6 region poses, their casts at 9 beams, and 3 scans (one with a NaN beam and
    one with a max-range reading)."""
    s = common.build_sensor(room, sensor_cfg, num_beams=9)
    cells = kld.make_cells(room, None, 1.0, 2, 4, torch.Generator().manual_seed(0), region_samples=6,
                           region_generator=torch.Generator().manual_seed(1))
    casts = kld.cast_cells(s.caster, cells.sample_poses, s.angles, s.range_max)
    poses = torch.tensor([[2.2, 1.7, 0.4], [3.1, 2.5, -2.0], [1.0, 1.0, 2.5]])
    scans = s.simulator.simulate(poses, s.angles, torch.Generator().manual_seed(3))
    scans.ranges[1, 0] = float("nan")
    scans.ranges[2, 4] = float("inf")
    return s, cells, casts, scans


def test_region_poses_are_nested_and_free(room):
    """The first S region poses of a cell do not depend on the largest budget, all lie in free
    space inside the cell, and the state space (which cells) does not depend on the budget."""
    def cells(n):
        return kld.make_cells(room, None, 1.0, 4, 4, torch.Generator().manual_seed(0), region_samples=n,
                              region_generator=torch.Generator().manual_seed(7))

    small, large = cells(4), cells(40)  # 40 > the 16 candidates deciding the free fraction
    assert torch.equal(small.centres, large.centres)
    assert large.sample_poses.shape[1] == 40
    torch.testing.assert_close(large.sample_poses[:, :4], small.sample_poses)
    xy = large.sample_poses[..., :2].reshape(-1, 2)
    assert bool(kld._free_mask(room, xy, 0.0).all())
    off = (large.sample_poses[..., :2] - large.centres[:, None, :2]).abs()
    assert float(off.max()) <= 0.5 + 1e-6
    # the poses of a cell are distinct (no cycling: the stream went on past the first candidates)
    assert all(torch.unique(large.sample_poses[c], dim=0).shape[0] == 40 for c in range(large.num_cells))


@pytest.mark.parametrize("budget", [6, 2])
def test_every_model_uses_the_same_region_poses(room, library, scene, budget):
    """At budget S every model's region likelihood is the one of the cells' first S poses: the
    point models averaged over them (beam from their casts, likelihood field at the poses), the
    GBP built from their S casts, the oracle moment-matched to them."""
    s, cells, casts, scans = scene
    poses = cells.sample_poses[:, :budget]
    fresh = kld.cast_cells(s.caster, poses, s.angles, s.range_max)  # cast anew from the S poses
    c = cells.num_cells
    for name in ("beam", "likelihood_field", "gbp", "uniform"):
        m = common.build_model(library[name], room, s)
        got = kld.region_scores(m, scans, cells, casts, samples=budget)
        if name == "likelihood_field":
            ref = torch.stack([torch.logsumexp(m.log_likelihood(scans[t], poses.reshape(-1, 3)).double()
                                               .reshape(c, budget), 1) - math.log(budget) for t in range(3)])
        else:
            ref = m.region_log_likelihood_from_casts(scans, fresh)
        torch.testing.assert_close(got, ref.double(), rtol=1e-5, atol=2e-4, msg=name)
    # the oracle: N(mean, var + sigma^2) of the S casts per beam, 5 % uniform outliers, valid beams
    got = kld.oracle_region_scores(scans, casts[:, :budget], 0.03)
    r = fresh.double().clamp(max=s.range_max)
    var = (r.var(1) if budget > 1 else torch.zeros_like(r[:, 0])) + 0.03 ** 2
    for t in range(3):
        v = scans[t].valid
        z = scans[t].clean_ranges.double().clamp(max=s.range_max)[v]
        lg = torch.distributions.Normal(r.mean(1)[:, v], var[:, v].sqrt()).log_prob(z) + math.log(0.95)
        ref = torch.logaddexp(lg, torch.full_like(lg, math.log(0.05 / s.range_max))).sum(-1)
        torch.testing.assert_close(got[t], ref, rtol=1e-9, atol=1e-9)


def test_scoring_shortcuts_match_the_models(room, library, scene):
    """The beam model's cached cast terms and the GBP's once-per-cell moments give the models' own
    region likelihoods; the GBP's untempered scores times its tempering power are its tempered
    ones; a beam model with a max-range bin takes the model's own method."""
    s, cells, casts, scans = scene
    beam = common.build_model(library["beam"], room, s)
    torch.testing.assert_close(kld.beam_region_scores(beam, scans, casts),
                               beam.region_log_likelihood_from_casts(scans, casts), rtol=1e-5, atol=2e-4)
    binned = common.build_model(dict(library["beam"], max_bin=0.2), room, s)
    torch.testing.assert_close(kld.beam_region_scores(binned, scans, casts),
                               binned.region_log_likelihood_from_casts(scans, casts), rtol=0, atol=0)
    gbp = common.build_model(library["gbp"], room, s)
    assert gbp.effective_beams is not None
    raw, power = kld.gbp_region_scores(gbp, scans, casts)
    torch.testing.assert_close(raw * power[:, None], gbp.region_log_likelihood_from_casts(scans, casts),
                               rtol=1e-10, atol=1e-10)
    for t in range(3):
        torch.testing.assert_close(raw[t], gbp.log_likelihood_from_casts(scans[t], casts, tempered=False).double(),
                                   rtol=1e-10, atol=1e-10)
    # min(1, 8 / scored beams): 9 beams, 8 with the NaN, 9 with the max-range reading (scored)
    torch.testing.assert_close(power, torch.tensor([8 / 9, 1.0, 8 / 9], dtype=torch.float64))


def test_region_budget_is_the_same_for_every_model(room, sensor_cfg, library, tmp_path):
    """Every unit of a budget records it, and its scores are those of a run with that budget
    alone (so every model, the GBP untempered and the oracle included, used the same first S
    poses of each cell); a smaller budget changes every model that looks at the scans."""
    tiny = dict(TINY, num_beams=[12])  # more beams than the GBP's 8 effective ones: tempered
    res = kld.run(room, sensor_cfg, tmp_path / "both", models=MODELS, model_library=library,
                  region_samples=[5, 2], **tiny)
    names = MODELS + ["gbp_untempered", kld.ORACLE]
    assert set(res["units"]) == {f"{n}/12" for n in names} | {f"{n}/12/S2" for n in names}
    for key, u in res["units"].items():
        assert u["region_samples"] == (2 if key.endswith("/S2") else 5), key
        assert u["headline"] == (not key.endswith("/S2"))
    alone = kld.run(room, sensor_cfg, tmp_path / "two", models=MODELS, model_library=library, region_samples=2,
                    **tiny)
    for n in names:
        assert res["units"][f"{n}/12/S2"]["kld_per_true_cell"] == pytest.approx(
            alone["units"][f"{n}/12"]["kld_per_true_cell"], rel=1e-9, abs=1e-9), n
        if n != "uniform":
            assert res["units"][f"{n}/12/S2"]["neg_log_q_true_per_cell"] != res["units"][f"{n}/12"][
                "neg_log_q_true_per_cell"], n
    # tempered and untempered GBP: the same local models, the scans' log-likelihoods times 8 / 12 or not
    gt, gu = res["units"]["gbp/12"], res["units"]["gbp_untempered/12"]
    assert pytest.approx(8 / 12) in gt["tempering_power"] and gu["tempering_power"] == [1.0]
    assert gt["kld_per_true_cell"] != gu["kld_per_true_cell"]
    # the epsilon sensitivity and the one-scan statistics are stored per unit
    for u in res["units"].values():
        assert set(u["epsilon_sensitivity"]) == {"1e-06", "1e-10", "1e-20"}
        assert 0.0 <= u["one_scan"]["decided"] <= 1.0
    assert (tmp_path / "both" / "kld_epsilon.csv").stat().st_size > 0


def test_untempered_units_only_for_tempered_gbps(room, sensor_cfg, library, tmp_path):
    """A GBP without tempering (effective_beams null) is its own untempered model: no extra
    unit; the oracle comes with a GBP; a model may not take a name of the study's own units."""
    lib = dict(library, gbp=dict(library["gbp"], effective_beams=None))
    res = kld.run(room, sensor_cfg, tmp_path, models=["gbp"], model_library=lib, region_samples=3, oracle=False,
                  **TINY)
    assert set(res["units"]) == {"gbp/7"} and res["units"]["gbp/7"]["tempering_power"] == [1.0]
    # the oracle is scored beside a GBP only
    both = kld.run(room, sensor_cfg, tmp_path / "o", models=["gbp"], model_library=lib, region_samples=3, **TINY)
    alone = kld.run(room, sensor_cfg, tmp_path / "b", models=["beam"], model_library=lib, region_samples=3, **TINY)
    assert set(both["units"]) == {"gbp/7", f"{kld.ORACLE}/7"} and set(alone["units"]) == {"beam/7"}
    with pytest.raises(ValueError, match="the study's own unit"):
        kld.run(room, sensor_cfg, tmp_path / "x", models={kld.ORACLE: library["beam"]}, **TINY)
