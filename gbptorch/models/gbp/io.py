"""Saving and loading a GBP model: its configuration and its ``state_dict`` as checksummed JSON.

The file holds the constructor arguments (:attr:`GBPModel.config`), the ``state_dict`` of the
modules (the hyper-parameters' raw values, the outlier rate, the tempering, ``sigma_x``, the
sensor offset: an exact round trip), the learned values in readable form (``hyperparameters``),
what they were fitted for (``fitted_for``, ``learned``) and the map they belong to, with a
SHA-256 checksum over the rest. :func:`load_model` rebuilds the model for a caster, restores the
state and warns when the caster's map or max range differ from the saved ones.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from pathlib import Path
from typing import Any, Union

import torch

from gbptorch.raycast.base import RayCaster

__all__ = ["save_model", "load_model", "save_hyperparameters", "load_hyperparameters", "FORMAT", "FORMAT_VERSION"]

FORMAT = "gbptorch.GBPModel"
FORMAT_VERSION = 3


def _map_record(model) -> dict:
    grid = model.caster.grid
    return {"map": grid.fingerprint(), "map_name": grid.name, "map_shape": list(grid.shape),
            "resolution": grid.resolution, "caster": type(model.caster).__name__, "range_max": model.caster.range_max}


def _body(model) -> dict:
    return {"format": FORMAT, "version": FORMAT_VERSION, "config": model.config,
            "hyperparameters": model.hyperparameters(), "map": _map_record(model),
            "fitted_for": model.fitted_for, "learned": model.learned,
            "state": {k: v.detach().cpu().double().reshape(-1).tolist() for k, v in model.state_dict().items()}}


def _checksum(body: dict) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def save_model(model, path: Union[str, Path]) -> None:
    """Write ``model`` to ``path`` atomically (a temporary file, then a rename)."""
    body = _body(model)
    body["checksum"] = _checksum(body)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=1, sort_keys=True))
    tmp.replace(path)


def load_model(path: Union[str, Path], caster: RayCaster, model_class: type, **overrides: Any):
    """Rebuild the model saved at ``path`` for ``caster`` as a ``model_class`` (``GBPModel.load``
    passes itself; ``overrides`` replace config entries).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file and the
    field for anything that is not an intact saved model (not JSON, another format or a newer
    version, no checksum or a failed one, a missing or malformed field, a state that does not fit).
    Warns when ``caster`` is not for the map (or max range) the model was saved with."""
    from gbptorch.models.gbp.moments import check_sigma_x

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"GBP model file not found: {path}")
    try:
        body = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a saved GBPModel (not a JSON file: {exc})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise ValueError(f"{path}: not a saved GBPModel (no format {FORMAT!r})")
    version = body.get("version")
    if not isinstance(version, int) or version != FORMAT_VERSION:
        raise ValueError(f"{path}: GBPModel format version {version!r}; this gbptorch reads version {FORMAT_VERSION}")
    if "checksum" not in body:
        raise ValueError(f"{path}: GBPModel file has no checksum (edited by hand?); save it again with GBPModel.save")
    want = body.pop("checksum")
    if _checksum(body) != want:
        raise ValueError(f"{path}: GBPModel file is corrupted (checksum mismatch)")
    for field, kind in (("config", dict), ("state", dict), ("fitted_for", dict), ("learned", dict),
                        ("hyperparameters", dict)):
        if not isinstance(body.get(field), kind):
            raise ValueError(f"{path}: GBPModel field {field!r} must be a mapping, got "
                             f"{type(body.get(field)).__name__}")
    config = dict(body["config"])
    hyper = {"nu": config.pop("nu", 2.5), "distance": config.pop("distance", "unwrapped")}
    config.update(overrides)
    try:
        model = model_class(caster, hyperparameters=hyper, **config)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: invalid saved GBPModel config: {exc}") from None
    own = model.state_dict()
    state = body["state"]
    missing = sorted(set(own) - set(state))
    if missing:
        raise ValueError(f"{path}: GBPModel state lacks {missing}")
    try:
        model.load_state_dict({k: torch.tensor(v, dtype=own[k].dtype).reshape(own[k].shape) for k, v in state.items()})
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: GBPModel state does not fit the model: {exc}") from None
    try:
        check_sigma_x(model.sigma_x.tolist())
    except ValueError as exc:
        raise ValueError(f"{path}: GBPModel state: {exc}") from None
    got = model.hyperparameters()
    for k, v in body["hyperparameters"].items():
        if isinstance(v, float) and k in got and isinstance(got[k], float):
            if not (math.isfinite(got[k]) and abs(got[k] - v) <= 1e-9 * max(1.0, abs(v))):
                raise ValueError(f"{path}: GBPModel state and hyperparameters disagree on {k} ({got[k]} vs {v})")
    model.hyper.clear_cache()
    model.fitted_for = dict(body["fitted_for"])
    model.learned = dict(body["learned"])
    rec = body.get("map") or {}
    here = _map_record(model)
    if rec and (rec.get("map") != here["map"] or abs(float(rec.get("range_max", here["range_max"]))
                                                     - here["range_max"]) > 1e-9):
        warnings.warn(f"{path}: the GBP was saved for map {rec.get('map_name')!r} ({rec.get('map')}, max range "
                      f"{rec.get('range_max')} m) but is loaded for {here['map_name']!r} ({here['map']}, max "
                      f"range {here['range_max']} m); its hyper-parameters may not fit", stacklevel=2)
    return model


def save_hyperparameters(hyper, path: Union[str, Path], record: Any = None) -> None:
    """Write a :class:`~gbptorch.models.gbp.hyper.GBPHyperparameters`' structure (range max, ``nu``,
    distance), ``state_dict`` and values, with ``record`` (e.g. what it was fitted on), as
    checksummed JSON, atomically."""
    body = {"format": FORMAT + "/hyperparameters", "version": FORMAT_VERSION,
            "structure": {"range_max": hyper.range_max, "nu": hyper.nu, "distance": hyper.distance},
            "values": hyper.as_dict(), "record": record,
            "state": {k: v.detach().cpu().double().reshape(-1).tolist() for k, v in hyper.state_dict().items()}}
    body["checksum"] = _checksum(body)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=1, sort_keys=True))
    tmp.replace(path)


def load_hyperparameters(path: Union[str, Path]):
    """The :class:`~gbptorch.models.gbp.hyper.GBPHyperparameters` saved by :func:`save_hyperparameters`
    (``ValueError`` naming the file for anything else)."""
    from gbptorch.models.gbp.hyper import GBPHyperparameters

    path = Path(path)
    try:
        body = json.loads(path.read_text())
        want = body.pop("checksum")
    except (OSError, ValueError, KeyError, AttributeError, TypeError) as exc:
        raise ValueError(f"{path}: not saved GBP hyper-parameters ({exc})") from None
    if body.get("format") != FORMAT + "/hyperparameters" or _checksum(body) != want:
        raise ValueError(f"{path}: not intact saved GBP hyper-parameters (format or checksum)")
    s = body["structure"]
    hyper = GBPHyperparameters(s["range_max"], nu=s["nu"], distance=s["distance"])
    own = hyper.state_dict()
    try:
        hyper.load_state_dict({k: torch.tensor(v, dtype=own[k].dtype).reshape(own[k].shape)
                               for k, v in body["state"].items()})
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: saved GBP hyper-parameters do not fit: {exc}") from None
    hyper.clear_cache()
    return hyper
