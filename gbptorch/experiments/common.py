"""Pieces shared by the experiments: the sensor, measurement models and filters built from their
configs, seeding, incremental (resumable) results files, CSV tables and confidence intervals.

Model configs (``conf/model/<name>.yaml``) hold ``_target_`` (the model class), the model's
constructor arguments, and a few keys :func:`build_model` handles itself:

- ``name``: the label in results and plots;
- ``learn`` (beam model): learn the intrinsic parameters with
  :func:`gbptorch.models.beam.fit_beam_model` from simulated ``(measured, expected)`` pairs
  (``learn_poses`` random free poses, scans from the sensor's simulator); the learned values
  replace the configured ones;
- ``fit`` (GBP): arguments of :func:`gbptorch.models.gbp_fit.fit_gbp` (``enabled``, ``num_poses``,
  ``samples``, ``iterations``, ``max_iter``, ...). The fitted hyper-parameters are cached in
  ``cache_dir`` (default ``outputs/cache``) under a key of the map's cells, the beam angles,
  the range limit and the fit settings, so a sweep fits each map + sensor once.

The caster (beam model, GBP) or the grid (likelihood field) is passed in by the constructor's
parameter name (``caster`` / ``grid``), so any model class with such a parameter works.
"""

from __future__ import annotations

import csv
import hashlib
import inspect
import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast import RayCaster
from gbptorch.sensor import Sensor
from gbptorch.validation import integer, number

__all__ = [
    "Sensor", "build_sensor", "write_json", "to_jsonable", "build_model", "build_filter", "build_motion",
    "make_generator", "derive_seed", "grid_key", "ResultsStore", "write_csv", "mean_ci", "wilson_interval",
    "proportion_interval", "model_configs", "filter_fraction_within", "filter_estimate", "progress", "check_device",
    "check_int", "check_ints", "check_float", "check_floats", "run_signature", "model_signature",
]

log = logging.getLogger("gbptorch")

_MODEL_KEYS = ("name", "learn", "learn_poses", "learn_iters", "fit", "tune", "cache_dir")


def build_sensor(grid: OccupancyGrid, cfg: Mapping[str, Any], device="cpu", dtype=torch.float32,
                 caster: Optional[RayCaster] = None, num_beams: Optional[int] = None) -> Sensor:
    """:meth:`gbptorch.sensor.Sensor.from_config` (the experiments' name for it)."""
    return Sensor.from_config(grid, cfg, device=device, dtype=dtype, caster=caster, num_beams=num_beams)


# ------------------------------------------------------------------------------ randomness
def derive_seed(seed: int, *parts: Any) -> int:
    """A 63-bit seed from ``seed`` and labels (stable across runs and Python versions), so each
    unit of an experiment has its own stream whatever else ran before it."""
    seed = integer(seed, "seed", low=0, high=2**63 - 1)
    h = hashlib.sha256(repr((seed,) + tuple(str(p) for p in parts)).encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def make_generator(seed: int, *parts: Any, device="cpu") -> torch.Generator:
    """A ``torch.Generator`` seeded with :func:`derive_seed` (CPU draws are moved by callers)."""
    return torch.Generator(device="cpu").manual_seed(derive_seed(seed, *parts))


# ------------------------------------------------------------------------------ validation
def check_device(device: Any) -> torch.device:
    """``device`` as a ``torch.device``; a ``ValueError`` naming the setting when it is not a
    device gbptorch runs on (``cpu``, ``cuda[:N]``) or not available on this machine."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"device={device!r} is not a torch device ({exc})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={device} requested but torch.cuda.is_available() is False")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device={device} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    elif dev.type != "cpu":
        raise ValueError(f"device={device} is not supported: use cpu or cuda[:N]")
    return dev


def check_int(key: str, value: Any, minimum: int = 1, optional: bool = False) -> Optional[int]:
    """``value`` as an ``int >= minimum`` (``None`` passes when ``optional``):
    :func:`gbptorch.validation.integer`, with a wrong type reported as the ``ValueError`` of a bad
    setting too, e.g. ``experiment.num_poses must be an integer >= 1, got -3``."""
    if value is None and optional:
        return None
    try:
        return integer(value, key, low=minimum)
    except TypeError as exc:
        raise ValueError(str(exc)) from None


def check_ints(key: str, values: Any, minimum: int = 1) -> list[int]:
    """A non-empty list of ``int >= minimum`` from one value or a list (``ValueError`` naming ``key``)."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        values = [values]
    values = list(values)
    if not values:
        raise ValueError(f"{key} must not be empty")
    return [check_int(key, v, minimum) for v in values]  # type: ignore[misc]


def check_float(key: str, value: Any, low: Optional[float] = None, high: Optional[float] = None,
                low_open: bool = False, high_open: bool = False, optional: bool = False) -> Optional[float]:
    """``value`` as a finite float in the interval given by ``low`` / ``high`` (open ends with
    ``low_open`` / ``high_open``): :func:`gbptorch.validation.number`, with a wrong type reported
    as a ``ValueError`` naming ``key`` too."""
    if value is None and optional:
        return None
    try:
        return number(value, key, low=low, high=high, low_open=low_open, high_open=high_open)
    except TypeError as exc:
        raise ValueError(str(exc)) from None


def check_floats(key: str, values: Any, length: Optional[int] = None, **bounds: Any) -> list[float]:
    """A list of floats (``length`` of them when given), each checked like :func:`check_float`."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise ValueError(f"{key} must be a list of numbers, got {values!r}")
    values = list(values)
    if length is not None and len(values) != length:
        raise ValueError(f"{key} must have {length} entries, got {len(values)}: {values!r}")
    return [check_float(key, v, **bounds) for v in values]  # type: ignore[misc]


# ------------------------------------------------------------------------------ resume signatures
_NOT_RESULTS = ("grid", "output_dir", "cache_dir", "cache_casts", "_", "models", "model", "model_library")


#: bumped when a change in gbptorch changes what an experiment computes for the same settings, so
#: that resumed runs do not reuse units computed before it (part of every :func:`run_signature`)
RESULTS_VERSION = 3


def run_signature(params: Mapping[str, Any], grid: OccupancyGrid, exclude: Iterable[str] = (),
                  **resolved: Any) -> dict:
    """The settings an experiment's shared results depend on, for :class:`ResultsStore`.

    ``params`` are the experiment function's arguments (``locals()`` at its start): every
    argument goes in except the grid (replaced by its name and cell fingerprint), the output
    folder, cache locations, the model choice (each unit records its own model config,
    :func:`model_signature`) and ``exclude`` (the lists a unit key already names, such as beam or
    particle counts). The default torch dtype goes in too; ``resolved`` replaces entries by
    their resolved values (the filter config actually used, the waypoints of ``auto``), and
    :data:`RESULTS_VERSION` names the code's results semantics."""
    skip = set(_NOT_RESULTS) | set(exclude)
    sig = {k: v for k, v in params.items() if k not in skip}
    sig.update(resolved)
    sig["map"] = {"name": grid.name, "fingerprint": grid.fingerprint()}
    sig["device"] = str(params.get("device", "cpu"))
    sig["dtype"] = str(torch.get_default_dtype())
    sig["results_version"] = RESULTS_VERSION
    return to_jsonable(sig)


def model_signature(model_cfg: Mapping[str, Any]) -> dict:
    """The part of a model config a unit's results depend on (all of it but cache locations)."""
    return to_jsonable({k: v for k, v in dict(model_cfg).items() if k != "cache_dir"})


def grid_key(grid: OccupancyGrid) -> str:
    """A short hash of the map's cells, resolution and origin (the cache key of a map)."""
    return grid.fingerprint()


# ------------------------------------------------------------------------------ models
def model_configs(models: Any, default: Optional[Mapping[str, Any]] = None,
                  library: Optional[Mapping[str, Mapping[str, Any]]] = None) -> dict[str, dict]:
    """Resolve an experiment's ``models`` entry to ``{label: model_cfg}``.

    ``models`` may be ``None`` (use ``default``, the ``model`` group's choice), a name, a
    comma-separated string or a list of names (looked up in ``library``, the composed
    ``model_library``) or a mapping ``{label: cfg}``."""
    if models is None:
        if default is None:
            raise ValueError("no model: set experiment.models or the model group")
        cfg = dict(default)
        return {str(cfg.get("name", "model")): cfg}
    if isinstance(models, Mapping):
        return {str(k): dict(v) for k, v in models.items()}
    names = [m.strip() for m in models.split(",")] if isinstance(models, str) else [str(m) for m in models]
    library = library or {}
    out = {}
    for name in names:
        if name not in library:
            raise ValueError(f"unknown model {name!r}; the model library has {sorted(library)}")
        out[name] = dict(library[name])
    return out


def _locate(target: str):
    from hydra.utils import get_class, get_method

    try:
        return get_class(target)
    except Exception:  # a factory function
        return get_method(target)


def build_model(model_cfg: Mapping[str, Any], grid: OccupancyGrid, sensor: Sensor,
                generator: Optional[torch.Generator] = None, cache_dir: Optional[str] = None,
                record_dir: Optional[Any] = None):
    """Instantiate the measurement model of ``model_cfg`` for ``grid`` and ``sensor``.

    Injects ``caster`` / ``grid`` by the constructor's parameter names, learns the beam model's
    parameters when ``learn: true``, fits (or loads the cached fit of) the GBP's
    hyper-parameters when its ``fit.enabled`` is true, and tunes the model on validation data
    when ``tune.enabled`` is true (:mod:`gbptorch.experiments.tuning`; the record is
    ``model.tuning`` and, with ``record_dir``, ``record_dir/tuned_<name>_<B>beams.json``). ``generator``
    drives the learning data; ``cache_dir`` overrides the config's ``cache_dir``. Returns the
    model in eval mode."""
    cfg = dict(model_cfg)
    target = cfg.pop("_target_")
    special = {k: cfg.pop(k) for k in _MODEL_KEYS if k in cfg}
    cls = _locate(target)
    params = inspect.signature(cls).parameters
    kwargs = dict(cfg)
    if "caster" in params:
        kwargs["caster"] = sensor.caster
    if "grid" in params:
        kwargs["grid"] = grid
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    name = special.get("name", target.rsplit(".", 1)[-1])
    if special.get("learn"):
        kwargs.update(_learn_beam(grid, sensor, gen, int(special.get("learn_poses", 50)),
                                  int(special.get("learn_iters", 200))))
    fit = dict(special.get("fit") or {})
    cache = cache_dir if cache_dir is not None else special.get("cache_dir", "outputs/cache")
    fitting = bool(fit.pop("enabled", False))
    if _is_gbp(cls):
        if kwargs.get("moments", "table") == "table" and cache:
            kwargs["moment_options"] = {"cache_dir": cache, **dict(kwargs.get("moment_options") or {})}
        if fitting:
            kwargs["hyperparameters"] = _fit_gbp_cached(grid, sensor, dict(fit), kwargs, gen, cache)
    record = None
    tune = dict(special.get("tune") or {})
    if tune.get("enabled"):
        from gbptorch.experiments.tuning import tune_kwargs

        fit_fn = (lambda kw: _fit_gbp_cached(grid, sensor, dict(fit), kw, gen, cache)) if fitting else None
        kwargs, record = tune_kwargs(cls, kwargs, grid, sensor, tune, fit_fn)
        log.info("%s tuned on validation data: %s (score %.3f nats per scan)", name, record["tuned"],
                 record["score"])
    model = cls(**kwargs)
    if isinstance(model, torch.nn.Module):
        model.eval()
    model.label = name  # type: ignore[attr-defined]
    model.tuning = record  # type: ignore[attr-defined]
    if record is not None and record_dir is not None:
        write_json(dict(record, model=name, num_beams=sensor.num_beams),
                   Path(record_dir) / f"tuned_{name}_{sensor.num_beams}beams.json")
    return model


def _learn_beam(grid, sensor: Sensor, gen, num_poses: int, iters: int) -> dict:
    from gbptorch.models.beam import fit_beam_model

    poses = grid.sample_free_poses(num_poses, generator=gen, clearance=0.2)
    scan = sensor.simulator.simulate(poses, sensor.angles, generator=gen)
    expected = sensor.caster.cast(poses, sensor.angles)
    fit = fit_beam_model(scan.ranges.reshape(-1), expected.reshape(-1), sensor.range_max, iters=iters)
    keys = ("w_hit", "w_short", "w_max", "w_rand", "sigma_hit", "lambda_short")
    out = {k: float(fit[k]) for k in keys}
    log.info("beam model learned from %d beams: %s", scan.ranges.numel(), out)
    return out


def _is_gbp(cls) -> bool:
    from gbptorch.models.gbp import GBPModel

    return isinstance(cls, type) and issubclass(cls, GBPModel)


def _fit_gbp_cached(grid, sensor: Sensor, fit: dict, model_kwargs: dict, gen, cache_dir):
    """The GBP's hyper-parameter modules fitted by :func:`gbptorch.models.gbp.fit_gbp` for
    ``grid``, ``sensor`` and the model arguments (``sigma_x``, ``hyperparameters``' ``nu`` and
    ``distance``), from the cache under ``cache_dir/gbp`` when there."""
    from gbptorch.models.gbp import GBPModel, fit_gbp
    from gbptorch.models.gbp.io import load_hyperparameters, save_hyperparameters

    fit.pop("sigma_x", None)
    fit_seed = int(fit.pop("seed", 0))
    kw = {k: v for k, v in model_kwargs.items() if k not in ("caster", "hyperparameters")}
    given = model_kwargs.get("hyperparameters")
    structure = (dict(given) if isinstance(given, Mapping) else
                 {"nu": given.nu, "distance": given.distance} if given is not None else {})
    model = GBPModel(sensor.caster, hyperparameters=structure, **kw)
    key_src = json.dumps({"grid": grid_key(grid), "angles": [round(float(a), 9) for a in sensor.angles],
                          "range_max": sensor.range_max, "caster": type(sensor.caster).__name__,
                          "unknown_is_occupied": bool(getattr(sensor.caster, "unknown_is_occupied", False)),
                          "sigma_x": [float(v) for v in model.sigma_x], "fit": fit, "seed": fit_seed,
                          "distance": model.hyper.distance, "nu": model.hyper.nu,
                          "variance_floor": float(model.hyper.variance_floor), "fit_version": 5}, sort_keys=True)
    key = hashlib.sha256(key_src.encode()).hexdigest()[:16]
    path = Path(cache_dir) / "gbp" / f"{key}.json" if cache_dir else None
    if path is not None and path.exists():
        try:
            hyper = load_hyperparameters(path)
            log.info("GBP hyper-parameters from cache %s", path)
            return hyper
        except ValueError as exc:
            log.warning("%s; refitting", exc)
    t0 = time.perf_counter()
    fit_gbp(model, sensor.angles, generator=torch.Generator().manual_seed(fit_seed), **fit)
    log.info("GBP fitted in %.1f s: %s", time.perf_counter() - t0, model.hyper.as_dict())
    if path is not None:
        save_hyperparameters(model.hyper, path, {"key": json.loads(key_src), "fit_seconds": time.perf_counter() - t0})
    return model.hyper


# ------------------------------------------------------------------------------ filters
def build_motion(cfg: Optional[Mapping[str, Any]]):
    """An :class:`~gbptorch.motion.OdometryMotionModel` from its arguments (the filter config's
    ``motion``; missing ones at the class defaults); an unknown key or a bad value raises an
    error naming ``filter.motion.<key>``."""
    from gbptorch.motion import OdometryMotionModel

    cfg = {k: v for k, v in dict(cfg or {}).items() if k not in ("name", "_target_")}
    keys = [p for p in inspect.signature(OdometryMotionModel).parameters]
    unknown = sorted(set(cfg) - set(keys))
    if unknown:
        raise ValueError(f"filter.motion: unknown keys {unknown}; its keys are {keys}")
    try:
        return OdometryMotionModel(**cfg)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"filter.motion.{exc}") from None


def build_filter(filter_cfg: Mapping[str, Any], model, grid: OccupancyGrid, generator: torch.Generator,
                 num_particles: Optional[int] = None):
    """The filter of ``filter_cfg`` (``conf/filter``): ``_target_`` plus its arguments, with
    ``motion: {alpha1..alpha4}`` and (particle filter) ``num_particles`` overridable."""
    cfg = dict(filter_cfg)
    target = cfg.pop("_target_")
    cfg.pop("name", None)
    motion = cfg.pop("motion", None)
    motion = motion if hasattr(motion, "sample") else build_motion(motion)
    cls = _locate(target)
    params = inspect.signature(cls).parameters
    if "num_particles" in params and num_particles is not None:
        cfg["num_particles"] = int(num_particles)
    for k in ("augmented",):
        if cfg.get(k) is not None:
            cfg[k] = tuple(cfg[k])
    try:
        return cls(model=model, motion=motion, grid=grid, generator=generator, **cfg)
    except (TypeError, ValueError) as exc:  # name the config key: filter.clearance, not clearance
        msg = str(exc)
        if not any(msg.startswith(k) for k in cfg):
            raise
        raise type(exc)(f"filter.{msg}") from None


def filter_estimate(filt) -> torch.Tensor:
    """The filter's pose estimate ``(3,)`` (weighted mean, circular in theta)."""
    return filt.estimate()[0]


def filter_fraction_within(filt, pose: torch.Tensor, radius: float) -> float:
    """Probability mass within ``radius`` m of ``pose`` (:class:`~gbptorch.filters.Filter`'s
    ``fraction_within``: particle weights, histogram cells or a Gaussian's mass)."""
    return float(filt.fraction_within(pose, radius))


# ------------------------------------------------------------------------------ statistics
def mean_ci(values: Sequence[float], level: float = 0.95) -> dict:
    """Mean, standard deviation (``ddof=1``) and the Student-t confidence interval of the mean.

    The interval is ``scipy.stats.t.interval(level, n - 1, loc=mean, scale=scipy.stats.sem(x))``.
    One value gives the degenerate interval ``(mean, mean)`` with ``std = 0``, as do identical
    values (zero standard error); no values give NaN throughout.

    Example:
        >>> ci = mean_ci([1.0, 2.0, 3.0])
        >>> ci["mean"], ci["std"], ci["n"], round(ci["ci_low"], 6), round(ci["ci_high"], 6)
        (2.0, 1.0, 3, -0.484138, 4.484138)
    """
    from scipy import stats

    x = np.asarray([float(v) for v in values], dtype=np.float64)
    n = x.size
    if n == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0, "ci_low": float("nan"), "ci_high": float("nan")}
    mean = float(x.mean())
    if n == 1:
        return {"mean": mean, "std": 0.0, "n": 1, "ci_low": mean, "ci_high": mean}
    std = float(x.std(ddof=1))
    sem = float(stats.sem(x))
    if sem == 0.0:  # scipy's interval is NaN for a zero scale
        lo = hi = mean
    else:
        lo, hi = (float(b) for b in stats.t.interval(level, n - 1, loc=mean, scale=sem))
    return {"mean": mean, "std": std, "n": int(n), "ci_low": lo, "ci_high": hi}


def proportion_interval(successes: int, n: int, level: float = 0.95, method: str = "wilson") -> tuple[float, float]:
    """Confidence interval of a binomial proportion ``successes / n``: ``(0, 1)`` for ``n = 0``.

    Calls ``scipy.stats.binomtest(successes, n).proportion_ci(level, method)``; ``method`` is
    ``"wilson"`` (Wilson score interval), ``"wilsoncc"`` (with continuity correction) or
    ``"exact"`` (Clopper-Pearson).

    Example:
        >>> lo, hi = proportion_interval(0, 10, method="exact")
        >>> lo, round(hi, 6)
        (0.0, 0.308497)
    """
    from scipy import stats

    if n == 0:
        return 0.0, 1.0
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method=method)
    return float(ci.low), float(ci.high)


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``(0, 1)`` for ``n = 0``): the
    ``method="wilson"`` interval of ``scipy.stats.binomtest(...).proportion_ci`` (see
    :func:`proportion_interval`).

    Example:
        >>> [round(b, 6) for b in wilson_interval(5, 10)]
        [0.236593, 0.763407]
    """
    return proportion_interval(successes, n, level, "wilson")


# ------------------------------------------------------------------------------ output
def to_jsonable(obj: Any) -> Any:
    """Tensors/arrays/numpy scalars -> lists and floats; non-finite floats -> strings (valid JSON)."""
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else str(v)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, Sequence) and not isinstance(obj, (str, bytes)):  # lists, tuples, OmegaConf ListConfig
        return [to_jsonable(v) for v in obj]
    return obj


def write_json(obj: Any, path) -> Path:
    """Write ``obj`` as JSON atomically (temp file + rename), so an interrupt never leaves a
    half-written results file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=2))
    tmp.replace(path)
    return path


def write_csv(rows: Iterable[Mapping[str, Any]], path) -> Path:
    """Write dict rows as CSV atomically (columns: the union of keys, first-seen order)."""
    rows = [dict(r) for r in rows]
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: to_jsonable(v) for k, v in r.items()})
    tmp.replace(path)
    return path


class ResultsStore:
    """An incrementally written ``results.json``: ``{"signature": ..., "units": {key: result}}``.

    The header records the torch thread count and how it was chosen (``threads``). Each finished
    unit (e.g. one model and beam count) is written at once (atomically); a rerun
    in the same folder skips the units already there, so an interrupted run loses at most the
    unit in progress. Two levels of settings decide what may be reused:

    - ``signature``: the settings every unit depends on (:func:`run_signature`: map, sensor,
      filter, seed, device, dtype, the experiment's parameters). A folder whose stored signature
      differs is not mixed: its old units are dropped (and a warning logged).
    - the unit signature given to :meth:`has` and :meth:`put` (:func:`model_signature`: the
      unit's model config): a stored unit computed with another one is dropped and recomputed.
    """

    def __init__(self, path, signature: Mapping[str, Any], header: Optional[Mapping[str, Any]] = None) -> None:
        self.path = Path(path)
        self.signature = to_jsonable(dict(signature))
        from gbptorch.threads import thread_record

        # threads: how this run was computed (not part of the signature: results do not depend on it)
        self.data: dict = {"signature": self.signature, "threads": thread_record(),
                           **to_jsonable(dict(header or {})), "units": {}, "unit_signatures": {}}
        self._asked: set = set()  # the units this run asked for (has / put): :attr:`current`
        if self.path.exists():
            try:
                old = json.loads(self.path.read_text())
            except (OSError, ValueError):
                old = None
            if old is not None and old.get("signature") == self.signature:
                self.data["units"] = dict(old.get("units", {}))
                self.data["unit_signatures"] = dict(old.get("unit_signatures", {}))
            elif old is not None:
                log.warning("%s was written with other settings; starting afresh", self.path)

    def has(self, key: str, unit_signature: Optional[Mapping[str, Any]] = None) -> bool:
        """Whether unit ``key`` is stored and was computed with ``unit_signature`` (a stored unit
        with another unit signature is dropped, so it is recomputed)."""
        self._asked.add(key)
        if key not in self.data["units"]:
            return False
        want = None if unit_signature is None else to_jsonable(dict(unit_signature))
        if self.data["unit_signatures"].get(key) == want:
            return True
        log.warning("%s: unit %s was computed with other settings; recomputing it", self.path, key)
        del self.data["units"][key]
        self.data["unit_signatures"].pop(key, None)
        return False

    def __contains__(self, key: str) -> bool:
        """``key in store``: :meth:`has` with no unit signature."""
        return self.has(key)

    def __getitem__(self, key: str):
        return self.data["units"][key]

    @property
    def units(self) -> dict:
        """Every stored unit (also those of earlier runs with other lists, kept for their reuse)."""
        return self.data["units"]

    @property
    def current(self) -> dict:
        """The stored units this run asked for (:meth:`has` or :meth:`put`), in the order they
        were stored: what the run's summaries, tables and plots describe."""
        return {k: v for k, v in self.data["units"].items() if k in self._asked}

    def put(self, key: str, value: Any, unit_signature: Optional[Mapping[str, Any]] = None) -> None:
        self._asked.add(key)
        self.data["units"][key] = to_jsonable(value)
        self.data["unit_signatures"][key] = None if unit_signature is None else to_jsonable(dict(unit_signature))
        self.save()

    def update(self, **fields: Any) -> None:
        self.data.update(to_jsonable(fields))
        self.save()

    def save(self) -> None:
        write_json(self.data, self.path)


def progress(iterable: Iterable, desc: str, total: Optional[int] = None) -> Iterable:
    """``tqdm`` progress bar for experiment loops (silent when stderr is not a terminal)."""
    return tqdm(iterable, desc=desc, total=total, disable=None, leave=False)
