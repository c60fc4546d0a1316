"""Structured configs: the dataclasses of gbptorch/experiments/configs.py are the experiments'
single source of defaults, for Hydra and for library calls alike."""

from __future__ import annotations

import dataclasses
import importlib
import inspect

import pytest
from hydra.errors import ConfigCompositionException

from gbptorch.experiments.configs import EXPERIMENT_CONFIGS

NOT_SETTINGS = {"grid", "sensor", "output_dir", "seed", "device", "model", "model_library", "filter"}


def _run(cls):
    target = cls()._target_
    module, name = target.rsplit(".", 1)
    return getattr(importlib.import_module(module), name)


@pytest.mark.parametrize("name", sorted(EXPERIMENT_CONFIGS))
def test_config_fields_are_exactly_the_run_settings(name):
    cls = EXPERIMENT_CONFIGS[name]
    run = _run(cls)
    assert run.config is cls
    fields = {f.name for f in dataclasses.fields(cls)} - {"name", "_target_"}
    params = inspect.signature(run.__wrapped__).parameters
    settings = {k for k, p in params.items() if k not in NOT_SETTINGS}
    assert settings == fields
    # no defaults in the function: the dataclass is the only source
    assert all(params[k].default is inspect.Parameter.empty for k in settings)


@pytest.mark.parametrize("name", sorted(EXPERIMENT_CONFIGS))
def test_hydra_composes_each_experiment_with_the_dataclass_defaults(hydra_conf, name):
    from hydra import compose
    from omegaconf import OmegaConf

    cfg = compose("config", overrides=[f"experiment={name}"])
    got = OmegaConf.to_container(cfg.experiment, resolve=True)
    want = dataclasses.asdict(EXPERIMENT_CONFIGS[name]())
    assert got == want


@pytest.mark.parametrize("override, match", [("experiment.num_runs=abc", "could not be converted to Integer"),
                                             ("experiment.num_runz=3", "Key 'num_runz' not in 'TrackingConfig'")])
def test_hydra_rejects_bad_types_and_unknown_keys(hydra_conf, override, match):
    from hydra import compose

    with pytest.raises(ConfigCompositionException) as info:
        compose("config", overrides=["experiment=tracking", override])
    assert match in str(info.value.__cause__ or info.value)


@pytest.mark.parametrize("name", sorted(EXPERIMENT_CONFIGS))
def test_library_calls_reject_unknown_settings_by_name(name):
    from gbptorch.maps.synthetic import rectangular_room

    with pytest.raises(ValueError, match=rf"experiment {name}: unknown settings \['num_posez'\]"):
        _run(EXPERIMENT_CONFIGS[name])(rectangular_room(5.0, 4.0), {}, "unused", num_posez=3)
