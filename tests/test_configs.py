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


# ---------------------------------------------------------------------------- model and filter groups
def _component_cases():
    from gbptorch.experiments.component_configs import FILTER_CONFIGS, MODEL_CONFIGS, register_component_configs

    register_component_configs()
    return [("model", n, c) for n, c in MODEL_CONFIGS.items()] + [("filter", n, c) for n, c in FILTER_CONFIGS.items()]


@pytest.mark.parametrize("group, name, node", _component_cases(), ids=lambda v: v if isinstance(v, str) else "")
def test_component_config_defaults_are_the_class_signature(group, name, node):
    """Every field of a model / filter config (and of the filter's motion config) is an argument
    of its class with the same default; every argument but the injected ones is a field."""
    import torch
    from hydra.utils import get_class

    from gbptorch.experiments.component_configs import INJECTED

    def check(node, cls, extra=()):
        params = inspect.signature(cls).parameters
        fields = {f.name: f for f in dataclasses.fields(node) if f.name not in ("name", "_target_", *extra)}
        args = {k for k, p in params.items() if k not in INJECTED and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
        assert set(fields) == args, (cls.__name__, set(fields) ^ args)
        inst = node()
        for k in fields:
            want = params[k].default
            want = str(want).removeprefix("torch.") if isinstance(want, torch.dtype) else want
            want = list(want) if isinstance(want, tuple) else want
            assert getattr(inst, k) == want, (cls.__name__, k)

    extra = {"model": ("cache_dir", "tune", "learn", "learn_poses", "learn_iters", "fit"), "filter": ("motion",)}[group]
    check(node, get_class(node()._target_), extra)
    if group == "filter":
        from gbptorch.motion import OdometryMotionModel

        check(type(node().motion), OdometryMotionModel)
    if name == "gbp":
        from gbptorch.models.gbp import fit_gbp

        fit = node().fit
        params = inspect.signature(fit_gbp).parameters
        for f in dataclasses.fields(fit):
            if f.name not in ("enabled", "seed"):
                assert getattr(fit, f.name) == params[f.name].default, f.name


@pytest.mark.parametrize("override, key", [("model=beam model.sigma_hit=abc", "model.sigma_hit"),
                                           ("model=gbp model.samples=1.5", "model.samples"),
                                           ("filter.motion.alpha1=abc", "filter.motion.alpha1"),
                                           ("filter.num_particlez=3", "num_particlez"),
                                           ("model.nonsense=1", "nonsense")])
def test_hydra_type_checks_model_and_filter_overrides(hydra_conf, override, key):
    from hydra import compose

    with pytest.raises(ConfigCompositionException) as info:
        compose("config", overrides=override.split())
    assert key in str(info.value) + str(info.value.__cause__ or "")


ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]


@pytest.mark.parametrize("overrides", [
    [*ROOM, "experiment=tracking", "+filter.motion.bogus=1", "seed=abc", "experiment.waypoints=[[1.0,1.0],[4.0,1.0]]"],
    [*ROOM, "experiment=timing", "++experiment.likelihood=null", "experiment.num_particles=[10,20]", "sensor.fov=nan"],
    ["experiment=replay", "model=likelihood_field", "experiment.map_settings={no_such: 1}", "model.sigma_hit=0.3"],
    ["hydra/launcher=joblib", "experiment=kld", "experiment.models=null", "model=uniform", "+map.wall_thickness=-1"],
], ids=["add-delete", "force-add-nan", "mapping-model-group", "launcher-group"])
def test_compose_quick_equals_compose(hydra_conf, compose_quick, overrides):
    """conftest's compose_quick (group overrides composed once, value overrides applied by Hydra's
    own step) gives the config compose gives, for plain, added (+), forced (++) and deleted (~)
    keys, list / mapping / NaN values and model / launcher groups."""
    from hydra import compose
    from omegaconf import OmegaConf

    full = compose(config_name="config", overrides=overrides)
    for _ in range(2):  # the second time from the cached base
        quick = compose_quick(*overrides)
        assert OmegaConf.to_yaml(quick) == OmegaConf.to_yaml(full)  # (== would fail on NaN values)
        assert OmegaConf.is_struct(quick) == OmegaConf.is_struct(full)
        assert OmegaConf.get_type(quick.experiment) is OmegaConf.get_type(full.experiment)


@pytest.mark.parametrize("bad", ["experiment.no_such_key=1", "experiment.num_runs=abc"])
def test_compose_quick_fails_as_compose_does(hydra_conf, compose_quick, bad):
    from hydra import compose

    with pytest.raises(ConfigCompositionException) as quick_error:
        compose_quick("experiment=tracking", bad)
    with pytest.raises(ConfigCompositionException) as full_error:
        compose(config_name="config", overrides=["experiment=tracking", bad])
    assert str(quick_error.value) == str(full_error.value)
    assert str(quick_error.value.__cause__) == str(full_error.value.__cause__)
