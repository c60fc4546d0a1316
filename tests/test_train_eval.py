"""The Hydra entry point: every config composes, the default job runs and writes its outputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"


def group_options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.mark.parametrize("group", ["map", "sensor", "model", "filter", "experiment"])
def test_every_option_composes(hydra_conf, group):
    for option in group_options(group):
        cfg = compose(config_name="config", overrides=[f"{group}={option}"], return_hydra_config=True)
        assert cfg.hydra.runtime.choices[group] == option
        HydraConfig.instance().set_config(cfg)  # as inside a job: ${hydra:...} interpolations resolve
        OmegaConf.to_container(cfg[group], resolve=True)  # every interpolation in the group resolves
        if group == "experiment":
            assert "_target_" in cfg.experiment and cfg.experiment.name
        if group in ("model", "filter"):
            assert "_target_" in cfg[group] and cfg[group].name == option


def test_unknown_option_is_hydras_error(hydra_conf):
    with pytest.raises(ConfigCompositionException):
        compose(config_name="config", overrides=["map=no_such_map"])


def test_key_typo_is_rejected(hydra_conf):
    with pytest.raises(ConfigCompositionException):
        compose(config_name="config", overrides=["experiment.num_posess=3"])


def test_default_job_writes_results_and_plot(train_eval_cli, tmp_path):
    """`python train_eval.py experiment=simulate` (shrunk with overrides) runs end to end (the default
    experiment, compare, is tested in tests/test_compare.py)."""
    run_dir = tmp_path / "run"
    proc = train_eval_cli(f"hydra.run.dir={run_dir}", "experiment=simulate", "experiment.num_poses=2", "sensor=laser_31")
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((run_dir / "results.json").read_text())
    assert results["num_beams"] == 31
    assert len(results["poses"]) == 2
    assert all(0.0 < f <= 1.0 for f in results["valid_fraction"])
    assert (run_dir / "simulate.png").stat().st_size > 10_000
    cfg = OmegaConf.load(run_dir / "config.yaml")
    assert cfg.map._target_.endswith("office")
