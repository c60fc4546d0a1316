"""Tracking and global localization on a real CARMEN log with corrected poses, with the defaults.

The protocol (``benchmarks/real_logs.py``, docs/real_data.md), for any log whose laser records
carry corrected (SLAM) poses and whose ODOM records restart at them (the shared Intel, ACES and
fr079 logs):

* the scans are the log's FLASER records, their max range the log's largest reading
  (:func:`gbptorch.data.carmen.largest_reading`); the odometry is the raw wheel odometry rebuilt
  from the ODOM records (:func:`gbptorch.data.carmen.raw_odometry_from_corrected`), the ground
  truth the corrected laser poses;
* the map is built from the *even* scans at their corrected poses (:func:`gbptorch.mapping.build_map`
  with its defaults), and the motion noise is fitted on the same scans' corrected poses against
  the odometry (:func:`gbptorch.motion.fit_motion_noise`, at the filter's step of two records);
* a particle filter (the class defaults, ``particles`` particles) tracks the *odd* scans (the
  first ``max_steps`` of them) from the odometry, starting around the first odd scan's corrected
  pose with :data:`INIT_STD`, with every model at its class defaults: the GBP's GP
  hyper-parameters fitted on the map (:func:`gbptorch.models.gbp.fit_gbp`), and its per-log
  settings learned from the first :data:`CALIBRATION_STEPS` scans at the filter's own estimates
  (:func:`track_log`, :meth:`MeasurementModel.calibrate`) — what ``experiment=replay`` does;
* the errors are the filter's mean against the corrected poses.

Example (needs the shared data sets)::

    setup = log_setup("aces")
    model = make_model(setup, "gbp", 61, cache_dir="outputs/cache")
    run = track(setup, model, 61, seed=0)      # run["pos"]: (T,) position errors, m
    summary = summarize([run])
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import torch
from torch import Tensor

from gbptorch.data.carmen import raw_odometry_from_corrected, read_carmen, to_laser_scan
from gbptorch.filters import ParticleFilter
from gbptorch.geometry import wrap_angle
from gbptorch.mapping import build_map
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.motion import OdometryMotionModel, fit_motion_noise
from gbptorch.scans import LaserScan

__all__ = ["LogSetup", "log_setup", "make_model", "track_log", "track", "summarize", "global_localization",
           "MODELS", "INIT_STD", "CALIBRATION_STEPS"]

MODELS = ("lf", "beam", "gbp")
#: the initial particle spread (m, m, rad) around the first tracked scan's corrected pose
INIT_STD = (0.1, 0.1, 0.05)
#: the scans at the start of a run that the models learn their per-log settings from
CALIBRATION_STEPS = 20


@dataclass
class LogSetup:
    """A corrected CARMEN log prepared for tracking (module docstring)."""

    name: str
    scans: LaserScan                 # (N, B) every laser record that has odometry
    truth: Tensor                    # (N, 3) corrected laser poses
    odometry: Tensor                 # (N, 3) raw odometry
    map_index: Tensor                # the records the map (and the motion noise) come from
    track_index: Tensor              # the records that are tracked
    grid: OccupancyGrid
    motion: OdometryMotionModel      # fitted on the map records
    map_seconds: float = 0.0
    cache: dict = field(default_factory=dict)


def log_setup(log: Union[str, Path], max_steps: Optional[int] = None, map_settings: Optional[dict] = None,
              name: Optional[str] = None, motion_options: Optional[dict] = None) -> LogSetup:
    """Read ``log`` (a path, or a shared log's name: :data:`gbptorch.data.datasets.SHARED_LOGS`),
    build the map from the even records (``map_settings``: :func:`~gbptorch.mapping.build_map`'s
    arguments) and fit the motion noise on them (``motion_options``:
    :func:`~gbptorch.motion.fit_motion_noise`'s, e.g. ``reversal=False``); the odd records (at
    most ``max_steps``) are tracked."""
    from gbptorch.data.datasets import SHARED_LOGS, shared_log_path

    path = shared_log_path(str(log)) if str(log) in SHARED_LOGS else Path(log)
    data = read_carmen(path)
    raw = raw_odometry_from_corrected(data, outside="drop")
    rec = data.flaser
    keep = raw.flaser_index.long()
    scans = to_laser_scan(rec)[keep]
    truth = rec.laser_poses.to(torch.float64)[keep]
    odom = raw.poses.to(torch.float64)
    n = truth.shape[0]
    even, odd = torch.arange(0, n, 2), torch.arange(1, n, 2)
    if max_steps is not None:
        odd = odd[:int(max_steps)]
    t0 = time.perf_counter()
    label = name or (str(log) if str(log) in SHARED_LOGS else Path(log).name)
    grid = build_map(scans[even], truth[even], name=f"{label}-even", **dict(map_settings or {})).grid
    motion = fit_motion_noise(odom[even], truth[even], **dict(motion_options or {}))
    return LogSetup(label, scans, truth, odom, even, odd, grid, motion, time.perf_counter() - t0)


def make_model(setup: LogSetup, name: str, beams: int, cache_dir: Optional[str] = None,
               unknown_is_occupied: bool = False, **overrides: Any):
    """The model ``name`` at its class defaults for the log's map: ``"lf"`` the likelihood field,
    ``"beam"`` the beam mixture (lookup-table caster), ``"gbp"`` the GBP (lookup-table caster,
    moment table cached in ``cache_dir``) with its GP hyper-parameters fitted on the map.
    ``overrides`` replace constructor arguments (for ablations; the protocol uses none)."""
    from gbptorch.models import BeamModel, GBPModel, LikelihoodFieldModel, fit_gbp
    from gbptorch.raycast import make_caster

    range_max = float(setup.scans.range_max)
    if name == "lf":
        return LikelihoodFieldModel(setup.grid, **overrides)
    if name == "beam":
        return BeamModel(make_caster("lut", setup.grid, range_max, cache_dir=cache_dir,
                                     unknown_is_occupied=unknown_is_occupied), **overrides)
    if name != "gbp":
        raise ValueError(f"unknown model {name!r}; choose from {MODELS}")
    key = ("gbp", beams)
    if key not in setup.cache:
        caster = make_caster("lut", setup.grid, range_max, cache_dir=cache_dir)
        model = GBPModel(caster, moment_options=dict(cache_dir=cache_dir) if cache_dir else None)
        fit_gbp(model, setup.scans.subsample(beams).angles, generator=torch.Generator().manual_seed(0))
        setup.cache[key] = model.hyper
    caster = make_caster("lut", setup.grid, range_max, cache_dir=cache_dir, unknown_is_occupied=unknown_is_occupied)
    return GBPModel(caster, hyperparameters=setup.cache[key],
                    moment_options=dict(cache_dir=cache_dir) if cache_dir else None, **overrides)


def track_log(filt, odometry: Tensor, scans, steps: Sequence[int], calibration_steps: int = CALIBRATION_STEPS,
              source: str = "the log", timings: Optional[dict] = None) -> tuple[Tensor, list, dict]:
    """Run any filter (:class:`~gbptorch.filters.Filter`) over the records ``steps`` from its
    current belief: predict with the odometry between consecutive records, update with each
    scan. After the first ``calibration_steps`` updates the model learns its per-log settings
    from those scans at the filter's estimates (:meth:`MeasurementModel.calibrate`) and the run
    goes on with them (``0``: the model as it is).

    Returns ``(estimates (len(steps), 3) float64, the UpdateInfo of each update, the learned
    values)``; ``timings``, a dict if given, gets ``calibration_seconds`` (a one-off cost, apart
    from the filter's time per step)."""
    steps = [int(i) for i in steps]
    k = min(int(calibration_steps), len(steps))
    est, infos, learned = [], [], {}
    for j, i in enumerate(steps):
        if j:
            filt.predict(odometry[steps[j - 1]], odometry[i])
        infos.append(filt.update(scans[i]))
        est.append(filt.estimate()[0].to(torch.float64).cpu())
        if j + 1 == k and hasattr(filt.model, "calibrate"):
            first = torch.tensor(steps[:k])
            t0 = time.perf_counter()
            learned = filt.model.calibrate(scans[first], torch.stack(est).to(torch.float32),
                                           source=f"the first {k} scans of {source} at the filter's estimates")
            if timings is not None:
                timings["calibration_seconds"] = time.perf_counter() - t0
    return torch.stack(est), infos, learned


def track(setup: LogSetup, model, beams: int, seed: int, particles: int = 500,
          calibration_steps: int = CALIBRATION_STEPS, filter_options: Optional[dict] = None) -> dict[str, Any]:
    """Track the odd records (module docstring); returns per-step position and heading errors
    (``(T,)`` float64), the ESS per step, the milliseconds per step (predict and update; the
    one-off calibration is ``calibration_seconds``), the re-initialisations and the model's
    learned values. The model's state (what ``calibrate`` learns during the run) is
    restored afterwards, so each seed starts from the same model whatever ran before it.
    ``filter_options``: :class:`~gbptorch.filters.ParticleFilter` arguments other than its
    defaults (for ablations; the protocol uses none)."""
    saved = {k: v.detach().clone() for k, v in model.state_dict().items()}
    try:
        return _track(setup, model, beams, seed, particles, calibration_steps, dict(filter_options or {}))
    finally:
        model.load_state_dict(saved)  # modules with caches clear them on load (GBPHyperparameters)


def _track(setup: LogSetup, model, beams: int, seed: int, particles: int, calibration_steps: int,
           filter_options: dict) -> dict[str, Any]:
    sub = setup.scans.subsample(beams)
    pf = ParticleFilter(model, setup.motion, particles, generator=torch.Generator().manual_seed(seed), grid=setup.grid,
                        **filter_options)
    idx = [int(i) for i in setup.track_index]
    pf.initialize_gaussian(setup.truth[idx[0]], torch.tensor(INIT_STD, dtype=torch.float64) ** 2)
    t0 = time.perf_counter()
    timings = {"calibration_seconds": 0.0}
    est, infos, learned = track_log(pf, setup.odometry, sub, idx, calibration_steps, source=setup.name,
                                    timings=timings)
    secs = time.perf_counter() - t0 - timings["calibration_seconds"]
    g = setup.truth[idx]
    pos = torch.linalg.vector_norm(est[:, :2] - g[:, :2], dim=-1)
    head = wrap_angle(est[:, 2] - g[:, 2]).abs()
    return dict(pos=pos, head=head, ess=torch.tensor([i.ess for i in infos], dtype=torch.float64),
                ms_per_step=1000.0 * secs / len(idx), calibration_seconds=timings["calibration_seconds"],
                reinit=pf.num_reinitializations, learned=learned,
                degenerate=dict(pf.degenerate.counts))


def global_localization(setup: LogSetup, model, beams: int, particles: int, trials: int = 50, steps: int = 8,
                        seed: int = 0, radius: float = 0.3, fraction: float = 0.95) -> dict[str, Any]:
    """Global localization on the log's map (paper Fig. 5c on real data).

    Each of ``trials`` trials starts at a seeded random tracked record, draws ``particles``
    particles uniform over the map's free space and integrates ``steps`` consecutive tracked
    scans with the odometry between them. Success: at least ``fraction`` of the weight within
    ``radius`` m of the corrected pose after the last scan. Returns ``successes``, ``trials``,
    the Clopper-Pearson 95 % interval of the rate, the final position errors ``(trials,)`` and
    the weight within ``radius`` per trial; the same start scans for every model."""
    from scipy.stats import binomtest

    if int(trials) < 1 or int(steps) < 1 or int(particles) < 1:
        raise ValueError(f"global_localization: trials, steps and particles must be >= 1, got {trials}, {steps}, "
                         f"{particles}")
    sub = setup.scans.subsample(beams)
    idx = [int(i) for i in setup.track_index]
    if len(idx) < steps:
        raise ValueError(f"global_localization: {steps} steps need at least that many tracked scans, got {len(idx)}")
    starts = torch.randint(0, len(idx) - steps + 1, (int(trials),), generator=torch.Generator().manual_seed(seed))
    errors, within = [], []
    t0 = time.perf_counter()
    for t, s0 in enumerate(starts.tolist()):
        pf = ParticleFilter(model, setup.motion, int(particles),
                            generator=torch.Generator().manual_seed(seed * 100003 + t), grid=setup.grid)
        pf.initialize_global()
        steps_idx = idx[s0:s0 + steps]
        est = pf.run(setup.odometry, sub, steps_idx)
        truth = setup.truth[steps_idx[-1]]
        errors.append(float(torch.linalg.vector_norm(est[-1, :2] - truth[:2])))
        within.append(float(pf.fraction_within(truth.to(torch.float64), radius)))
    ok = sum(w >= fraction for w in within)
    ci = binomtest(ok, len(within)).proportion_ci(0.95, method="exact")
    return dict(successes=ok, trials=len(within), rate=ok / len(within), ci_low=float(ci.low), ci_high=float(ci.high),
                final_errors=errors, weight_within=within, starts=starts.tolist(),
                seconds_per_trial=(time.perf_counter() - t0) / len(within))


def summarize(runs: list[dict], converge_after: int = 20, far: float = 0.5) -> dict[str, Any]:
    """Pool the runs of one (model, beams): the median, mean and p95 position error over all steps
    of all runs with 95 % bootstrap intervals over runs (``scipy.stats.bootstrap`` resampling
    whole runs), the share of steps above ``far`` m, per-run medians, the worst error after
    ``converge_after`` steps per run and how many runs exceeded 1 m after that."""
    import numpy as np
    from scipy.stats import bootstrap

    pooled = torch.cat([r["pos"] for r in runs])
    heads = torch.cat([r["head"] for r in runs])
    worst = [float(r["pos"][converge_after:].max()) for r in runs]

    def ci(stat) -> tuple[float, float]:
        if len(runs) < 2:
            return math.nan, math.nan
        idx = np.arange(len(runs))

        def pooled_stat(sel):
            return stat(np.concatenate([runs[int(i)]["pos"].numpy() for i in sel]))

        res = bootstrap((idx,), pooled_stat, n_resamples=2000, vectorized=False, method="percentile",
                        random_state=np.random.default_rng(0))
        return float(res.confidence_interval.low), float(res.confidence_interval.high)

    p = pooled.numpy()
    return dict(runs=len(runs), steps=int(p.size), median=float(np.median(p)), median_ci=ci(np.median),
                mean=float(p.mean()), p95=float(np.quantile(p, 0.95)), p95_ci=ci(lambda x: np.quantile(x, 0.95)),
                share_over=float((p > far).mean()), share_over_ci=ci(lambda x: float((x > far).mean())), far=far,
                heading_median_deg=math.degrees(float(heads.median())),
                run_medians=[float(r["pos"].median()) for r in runs], worst_after_convergence=worst,
                runs_over_1m=int(sum(w > 1.0 for w in worst)),
                mean_ess=float(torch.cat([r["ess"] for r in runs]).mean()),
                ms_per_step=sum(r["ms_per_step"] for r in runs) / len(runs),
                calibration_seconds=float(np.median([r.get("calibration_seconds", 0.0) for r in runs])),
                learned=[r["learned"] for r in runs if r["learned"]])
