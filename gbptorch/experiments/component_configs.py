"""The model and filter config groups, generated from the classes' signatures.

Each measurement model and filter is one structured config in Hydra's ConfigStore
(``model/<name>``, ``filter/<name>``): a dataclass whose fields are the constructor's arguments
with the constructor's defaults (the signature is their one source), typed from the default and
the annotation, so ``model.sigma_hit=abc`` or an unknown key is refused by Hydra naming the key,
plus the few keys :func:`gbptorch.experiments.common.build_model` handles itself (``name``,
``cache_dir``, ``tune``, the beam model's ``learn*``, the GBP's ``fit``: :func:`fit_gbp`'s
arguments). The arguments an experiment passes in (the caster or grid, the filter's model,
motion model, generator, grid, device) are not fields; the filter's ``motion`` is the
:class:`~gbptorch.motion.OdometryMotionModel` config.

``tests/test_configs.py`` checks every field against the signature it came from.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import field
from typing import Any, Callable, Dict, List, Optional

import torch

__all__ = ["signature_config", "MODEL_CONFIGS", "FILTER_CONFIGS", "register_component_configs", "model_config",
           "filter_config", "INJECTED", "MODEL_NAMES"]

#: the model group's configs
MODEL_NAMES = ("uniform", "beam", "likelihood_field", "gbp")
#: constructor arguments an experiment passes in: never config fields
INJECTED = ("caster", "grid", "model", "motion", "generator", "device")


def _default(value: Any) -> Any:
    """A signature default as a config value (dtypes as their names, tuples as lists)."""
    if isinstance(value, torch.dtype):
        return str(value).removeprefix("torch.")
    if isinstance(value, tuple):
        return [_default(v) for v in value]
    return value


def _field_type(annotation: Any, default: Any) -> Any:
    """The OmegaConf type of a field: from a builtin annotation or the default's type, Optional
    when the annotation admits ``None``; ``Any`` for everything else (mappings, objects)."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    optional = "Optional" in text or "None" in text
    base: Any = Any
    simple = {"float": float, "int": int, "bool": bool, "str": str}
    if text in simple:
        base = simple[text]
    elif isinstance(default, bool):
        base = bool
    elif isinstance(default, (int, float, str)) and not isinstance(default, bool):
        base = float if ("float" in text and isinstance(default, (int, float))) else type(default)
    elif isinstance(default, torch.dtype):
        base = str
    elif isinstance(default, (tuple, list)) and default and all(isinstance(v, (int, float)) for v in default):
        base = List[float]
    elif "Sequence[float]" in text:
        base = List[float]
    if base is Any:
        return Any
    return Optional[base] if optional or default is None else base


def signature_config(fn: Callable, name: str, extra: Optional[list] = None, skip: tuple = INJECTED,
                     target: Optional[str] = None) -> type:
    """A dataclass of ``fn``'s arguments (except ``skip``) with its defaults, plus ``name``,
    ``_target_`` and the ``extra`` fields ``(name, type, field)``."""
    fields: list = [("name", str, field(default=name)),
                    ("_target_", str, field(default=target or f"{fn.__module__}.{fn.__qualname__}"))]
    for p in inspect.signature(fn).parameters.values():
        if p.name in skip or p.name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        if p.default is inspect.Parameter.empty:
            raise TypeError(f"{fn.__qualname__}({p.name}) has no default: a config needs one")
        value = _default(p.default)
        typ = _field_type(p.annotation, p.default)
        if isinstance(value, (list, dict)):
            fields.append((p.name, typ, field(default_factory=lambda v=value: list(v) if isinstance(v, list) else dict(v))))
        else:
            fields.append((p.name, typ, field(default=value)))
    fields += list(extra or [])
    cls_name = "".join(w.capitalize() for w in name.split("_")) + "Config"
    return dataclasses.make_dataclass(cls_name, fields)


def _tune() -> Dict[str, Any]:
    return {"enabled": False}


def _motion_config() -> type:
    from gbptorch.motion import OdometryMotionModel

    return signature_config(OdometryMotionModel, "motion", skip=())


def _model_configs() -> dict[str, type]:
    from gbptorch.models import BeamModel, GBPModel, LikelihoodFieldModel, UniformModel
    from gbptorch.models.gbp import fit_gbp

    common = [("cache_dir", Optional[str], field(default="outputs/cache")),
              ("tune", Dict[str, Any], field(default_factory=_tune))]
    fit_cfg = signature_config(fit_gbp, "gbp_fit", skip=("model", "angles", "poses", "grid", "generator", "history"),
                               extra=[("enabled", bool, field(default=True)), ("seed", int, field(default=0))])
    fit_fields = {f.name for f in dataclasses.fields(fit_cfg)} - {"name", "_target_"}
    fit_cfg = dataclasses.make_dataclass("GbpFitConfig", [(f.name, f.type, field(default=f.default) if f.default is not
                                                           dataclasses.MISSING else field(default_factory=f.default_factory))
                                                          for f in dataclasses.fields(fit_cfg) if f.name in fit_fields])
    return {
        "uniform": signature_config(UniformModel, "uniform", common, target="gbptorch.models.UniformModel"),
        "beam": signature_config(BeamModel, "beam", common + [
            ("learn", bool, field(default=False)), ("learn_poses", int, field(default=50)),
            ("learn_iters", int, field(default=200))], target="gbptorch.models.BeamModel"),
        "likelihood_field": signature_config(LikelihoodFieldModel, "likelihood_field", common,
                                             target="gbptorch.models.LikelihoodFieldModel"),
        "gbp": signature_config(GBPModel, "gbp", common + [("fit", fit_cfg, field(default_factory=fit_cfg))],
                                target="gbptorch.models.GBPModel"),
    }


def _filter_configs() -> dict[str, type]:
    from gbptorch.filters import HistogramFilter, ParticleFilter

    motion = _motion_config()
    extra = [("motion", motion, field(default_factory=motion))]
    return {"particle": signature_config(ParticleFilter, "particle", extra, target="gbptorch.filters.ParticleFilter"),
            "histogram": signature_config(HistogramFilter, "histogram", extra,
                                          target="gbptorch.filters.histogram.HistogramFilter")}


MODEL_CONFIGS: dict[str, type] = {}
FILTER_CONFIGS: dict[str, type] = {}


def _build() -> None:
    if not MODEL_CONFIGS:
        MODEL_CONFIGS.update(_model_configs())
        FILTER_CONFIGS.update(_filter_configs())


def _as_dict(node: type) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.structured(node), resolve=True)


def model_config(name: str) -> dict:
    """The config of the model ``name`` (``uniform``, ``beam``, ``likelihood_field``, ``gbp``)
    at its defaults, as a plain dict (what ``model=<name>`` composes)."""
    _build()
    if name not in MODEL_CONFIGS:
        raise ValueError(f"unknown model {name!r}; choose from {sorted(MODEL_CONFIGS)}")
    return _as_dict(MODEL_CONFIGS[name])


def filter_config(name: str = "particle") -> dict:
    """The config of the filter ``name`` (``particle``, ``histogram``) at its defaults."""
    _build()
    if name not in FILTER_CONFIGS:
        raise ValueError(f"unknown filter {name!r}; choose from {sorted(FILTER_CONFIGS)}")
    return _as_dict(FILTER_CONFIGS[name])


def register_component_configs() -> None:
    """Store the model and filter configs in Hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    _build()
    cs = ConfigStore.instance()
    for name, node in MODEL_CONFIGS.items():
        cs.store(group="model", name=name, node=node)
    for name, node in FILTER_CONFIGS.items():
        cs.store(group="filter", name=name, node=node)
