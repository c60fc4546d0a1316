"""Pose tracking on a real log (the Intel Research Lab): the maps, the splits, the models, the runs.

Protocol (issue 7's real-log acceptance; docs/real_data.md):

* **evaluation**: the map is built from the *even* scans with their corrected (GMapping) poses
  (:data:`~gbptorch.data.datasets.INTEL_MAP_SETTINGS`), and a particle filter tracks the *odd*
  scans from the *raw* wheel odometry (composed over two records), starting at the first odd
  scan's corrected pose with :data:`~gbptorch.data.datasets.INTEL_INIT_STD`; errors are the
  filter's mean against the corrected poses;
* **validation** (for fitting and choosing settings; never sees an odd scan): the map is built
  from the scans ``0 mod 4`` and the scans ``2 mod 4`` are tracked or scored against it;
* the GBP's outlier rate and range offset are fitted on validation scans at their corrected poses
  (:func:`gbptorch.models.gbp_fit.fit_outlier_probability`, the refinement of
  :func:`~gbptorch.models.gbp_fit.fit_gbp`), on the validation map, and then used with the
  evaluation map.

Example (needs the shared data sets; about 10 s)::

    setup = intel_setup()
    model = build_model(setup, "gbp", 61, cache_dir="outputs/cache")
    run = track_errors(setup, model, 61, seed=0)      # run["pos"]: (455,) position errors, m
    summary = summarize([run])
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from torch import Tensor

from gbptorch.data.carmen import to_laser_scan
from gbptorch.data.datasets import (
    INTEL_INIT_STD,
    INTEL_MAP_SETTINGS,
    INTEL_MOTION_NOISE,
    INTEL_RANGE_MAX,
    intel_raw_odometry,
    read_intel,
)
from gbptorch.filters import ParticleFilter
from gbptorch.geometry import wrap_angle
from gbptorch.mapping import build_map
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.motion import OdometryMotionModel
from gbptorch.scans import LaserScan

__all__ = ["IntelSetup", "intel_setup", "INTEL_GBP", "INTEL_GBP_SCORING", "build_model", "track_errors", "summarize",
           "global_localization",
           "MODELS", "SPLITS", "INTEL_MAP_PRIOR"]

MODELS = ("lf", "beam", "gbp", "gbp_paper", "gbp_drop")
SPLITS = ("eval", "val")

#: The GBP for the Intel log (chosen on the validation split, docs/real_data.md): pose noise with
#: a 0.01 rad heading spread (0.02 blurs distant structure into bimodal casts), two scans behind
#: each local model (a predictive variance 1.5 v), max-range readings scored as range_max (the
#: class default; it ties with dropping them, the paper's choice, on the validation split, and
#: keeps them in the outlier EM), moment tables, the sequential outlier mixture with the rate and
#: the range offset fitted on validation scans.
INTEL_GBP = dict(sigma_x=(0.05, 0.05, 0.01), samples=2, max_range_readings="score", moments="table")

#: How the tracking GBP scores scans on the Intel log (on top of :data:`INTEL_GBP`; the fit is
#: untouched): ``unknown_cells="mixture"``: half the prior mass on the map's unknown cells being
#: free, half on their being occupied (the maps' walls have unobserved gaps, and a pose near one
#: was penalised by the moments of casts that leak through it); ``effective_beams=6``: the
#: log-likelihood tempered to the evidence of 6 independent beams (0.1 at 61 beams, 0.033 at 180:
#: real scans' residuals are correlated across beams, and the untempered product collapsed the
#: filter onto one pose). Both chosen on the validation split (docs/real_data.md §6).
INTEL_GBP_SCORING = dict(unknown_cells="mixture", effective_beams=6.0)

#: The particle filter's map prior on the Intel log: particles in occupied or unknown cells get
#: weight 0 and are not scored (the robot drives in mapped free space; AMCL's semantics). On the
#: evaluation and validation splits it leaves the medians unchanged (one fewer lost GBP run in ten
#: on the evaluation split) and makes the GBP's steps 2.3-2.4x faster: particles in cells that the
#: free-space moment table does not cover take its Monte-Carlo fallback (docs/real_data.md §6).
INTEL_MAP_PRIOR = "not_free"


@dataclass
class IntelSetup:
    """The Intel log prepared for tracking (see the module docstring)."""

    scans: LaserScan                 # (910, 180), range_max INTEL_RANGE_MAX
    truth: Tensor                    # (910, 3) corrected poses
    odometry: Tensor                 # (910, 3) raw odometry
    map_index: Tensor                # scans that build the evaluation map (even)
    track_index: Tensor              # scans that are tracked (odd)
    val_map_index: Tensor            # validation map (0 mod 4)
    val_index: Tensor                # validation scans (2 mod 4)
    grid: OccupancyGrid
    val_grid: OccupancyGrid
    map_seconds: float = 0.0
    cache: dict = field(default_factory=dict)


def intel_setup(range_max: float = INTEL_RANGE_MAX, map_settings: Optional[dict] = None) -> IntelSetup:
    """Load the log (shared data sets) and build the evaluation and validation maps."""
    log = read_intel().flaser
    raw = to_laser_scan(log)
    scans = LaserScan(raw.ranges, raw.angles, raw.range_min, float(range_max))
    truth = log.laser_poses
    odom = intel_raw_odometry().poses
    n = len(log)
    kw = dict(INTEL_MAP_SETTINGS if map_settings is None else map_settings)
    even, odd = torch.arange(0, n, 2), torch.arange(1, n, 2)
    m0, v2 = torch.arange(0, n, 4), torch.arange(2, n, 4)
    t0 = time.perf_counter()
    grid = build_map(scans[even], truth[even], name="intel-even", **kw).grid
    val_grid = build_map(scans[m0], truth[m0], name="intel-val", **kw).grid
    return IntelSetup(scans, truth, odom, even, odd, m0, v2, grid, val_grid, time.perf_counter() - t0)


def _gbp(setup: IntelSetup, grid: OccupancyGrid, cache_dir, **kw):
    from gbptorch.models import GBPModel
    from gbptorch.raycast import make_caster

    caster = make_caster("lut", grid, float(setup.scans.range_max), cache_dir=cache_dir)
    cfg = dict(INTEL_GBP, **INTEL_GBP_SCORING)
    cfg.update(kw)
    table = dict(region="free", cache_dir=cache_dir)
    return GBPModel(caster, moment_table=table, **cfg)


def _split(setup: IntelSetup, split: str) -> tuple[OccupancyGrid, Tensor]:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return (setup.grid, setup.track_index) if split == "eval" else (setup.val_grid, setup.val_index)


def build_model(setup: IntelSetup, name: str, beams: int, cache_dir: Optional[str] = None,
                fit_scans: int = 3, history: Optional[list] = None, split: str = "eval"):
    """The model ``name`` for the evaluation map (``split="eval"``) or the validation map
    (``"val"``, to choose settings without seeing an odd scan):

    * ``"lf"``: likelihood field, ``sigma_hit = 0.1``, ``w_hit 0.9 / w_rand 0.1``, 2 m cap;
    * ``"beam"``: beam mixture, lookup-table caster, ``sigma_hit = 0.1``;
    * ``"gbp"``: :data:`INTEL_GBP`, scored with :data:`INTEL_GBP_SCORING`, fitted by
      :func:`~gbptorch.models.gbp_fit.fit_gbp` on the validation map and every ``fit_scans``-th
      validation scan: the GP hyper-parameters on 16 casts around each scan's corrected pose, then the outlier rate (EM) and the range offset
      on the scans themselves;
    * ``"gbp_paper"``: the paper's model (no outlier term, max-range readings dropped, unknown
      cells free, untempered), range offset fitted the same way;
    * ``"gbp_drop"``: ``"gbp"`` with max-range readings dropped instead of scored as
      ``range_max`` (the paper's choice; the evidence for the default, docs/real_data.md).
    """
    from gbptorch.models import BeamModel, LikelihoodFieldModel
    from gbptorch.models.gbp_fit import fit_gbp
    from gbptorch.raycast import make_caster

    grid, _ = _split(setup, split)
    if name == "lf":
        return LikelihoodFieldModel(grid, w_hit=0.9, w_rand=0.1, sigma_hit=0.1, max_dist=2.0)
    if name == "beam":
        return BeamModel(make_caster("lut", grid, float(setup.scans.range_max), cache_dir=cache_dir),
                         sigma_hit=0.1)
    if name not in ("gbp", "gbp_paper", "gbp_drop"):
        raise ValueError(f"unknown model {name!r}; choose from {MODELS}")
    key = (name, beams, fit_scans)
    if key not in setup.cache:
        robust = name != "gbp_paper"
        # the paper's model scores valid beams only; gbp_drop: the robust model the same way
        extra = dict(max_range_readings="drop") if name in ("gbp_drop", "gbp_paper") else {}
        cfg = dict(INTEL_GBP)
        cfg.update(extra)
        sigma_x, samples = cfg.pop("sigma_x"), cfg.pop("samples")
        sub = setup.scans.subsample(beams)
        idx = setup.val_index[::fit_scans]
        caster = make_caster("lut", setup.val_grid, float(setup.scans.range_max), cache_dir=cache_dir)
        # GP hyper-parameters from 16 casts around each validation pose, then (real scans at
        # their corrected poses) the outlier rate by EM and the range offset, twice
        fitted = fit_gbp(setup.val_grid, caster, sub.angles, samples=16, sigma_x=sigma_x, scans=sub[idx],
                         poses=setup.truth[idx].float(), learn_outliers=robust, history=history,
                         outlier_probability=0.05 if robust else 0.0,
                         moment_table=dict(region="free", cache_dir=cache_dir), **cfg)
        hp = fitted.hyperparameters()
        setup.cache[key] = dict(hp, samples=samples, **extra)
    # the paper's model is scored as the paper does: unknown cells as the caster has them, untempered
    scoring = dict(unknown_cells="caster", effective_beams=None) if name == "gbp_paper" else {}
    return _gbp(setup, grid, cache_dir, **setup.cache[key], **scoring)


def track_errors(setup: IntelSetup, model, beams: int, seed: int, particles: int = 500,
                 map_prior: Optional[str] = INTEL_MAP_PRIOR, split: str = "eval") -> dict[str, Any]:
    """Track the odd scans (``split="eval"``; the scans ``2 mod 4`` on the validation map with
    ``"val"``) with ``particles`` particles; returns per-step position and heading errors
    (``(T,)`` float64 tensors), the seconds per step and the re-initialisation count."""
    grid, index = _split(setup, split)
    sub = setup.scans.subsample(beams)
    pf = ParticleFilter(model, OdometryMotionModel(**INTEL_MOTION_NOISE), particles,
                        generator=torch.Generator().manual_seed(seed), grid=grid, map_prior=map_prior)
    idx = [int(i) for i in index]
    pf.initialize_gaussian(setup.truth[idx[0]], torch.tensor(INTEL_INIT_STD, dtype=torch.float64) ** 2)
    t0 = time.perf_counter()
    est = pf.run(setup.odometry, sub, idx)
    secs = time.perf_counter() - t0
    g = setup.truth[idx]
    pos = torch.linalg.vector_norm(est[:, :2] - g[:, :2], dim=-1)
    head = wrap_angle(est[:, 2] - g[:, 2]).abs()
    return dict(pos=pos, head=head, ms_per_step=1000.0 * secs / len(idx), reinit=pf.num_reinitializations)


def global_localization(setup: IntelSetup, model, beams: int, particles: int, trials: int = 50, steps: int = 8,
                        seed: int = 0, radius: float = 0.3, fraction: float = 0.95,
                        map_prior: Optional[str] = INTEL_MAP_PRIOR, split: str = "eval") -> dict[str, Any]:
    """Global localization on the Intel map (paper Fig. 5c on real data).

    Each of ``trials`` trials starts at a seeded random position of the tracked scans (the odd
    scans on the evaluation map; ``split="val"``: the scans 2 mod 4 on the validation map), draws
    ``particles`` particles uniform over the map's free space and integrates ``steps``
    consecutive tracked scans with the raw odometry between them. Success: at least
    ``fraction`` of the weight within ``radius`` m of the corrected pose after the last scan.
    Returns ``successes``, ``trials``, the Wilson 95 % interval of the rate, the final position
    errors ``(trials,)`` and the weight within ``radius`` per trial; the same start scans for
    every model (they depend on ``seed`` only)."""
    from gbptorch.experiments.common import wilson_interval

    if int(trials) < 1 or int(steps) < 1 or int(particles) < 1:
        raise ValueError(f"global_localization: trials, steps and particles must be >= 1, got {trials}, {steps}, "
                         f"{particles}")
    grid, index = _split(setup, split)
    sub = setup.scans.subsample(beams)
    idx = [int(i) for i in index]
    if len(idx) < steps:
        raise ValueError(f"global_localization: {steps} steps need at least that many tracked scans, got {len(idx)}")
    starts = torch.randint(0, len(idx) - steps + 1, (int(trials),), generator=torch.Generator().manual_seed(seed))
    errors, within = [], []
    t0 = time.perf_counter()
    for t, s0 in enumerate(starts.tolist()):
        pf = ParticleFilter(model, OdometryMotionModel(**INTEL_MOTION_NOISE), int(particles),
                            generator=torch.Generator().manual_seed(seed * 100003 + t), grid=grid, map_prior=map_prior)
        pf.initialize_global()
        steps_idx = idx[s0:s0 + steps]
        est = pf.run(setup.odometry, sub, steps_idx)
        truth = setup.truth[steps_idx[-1]]
        errors.append(float(torch.linalg.vector_norm(est[-1, :2] - truth[:2])))
        within.append(float(pf.fraction_within(truth.to(torch.float64), radius)))
    ok = sum(w >= fraction for w in within)
    lo, hi = wilson_interval(ok, len(within))
    return dict(successes=ok, trials=len(within), rate=ok / len(within), ci_low=lo, ci_high=hi,
                final_errors=errors, weight_within=within, starts=starts.tolist(),
                seconds_per_trial=(time.perf_counter() - t0) / len(within))


def _bootstrap(values: Tensor, stat, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    g = torch.Generator().manual_seed(seed)
    k = values.numel()
    idx = torch.randint(0, k, (n, k), generator=g)
    stats = torch.stack([stat(values[i]) for i in idx])
    lo, hi = torch.quantile(stats, torch.tensor([0.025, 0.975], dtype=stats.dtype)).tolist()
    return float(lo), float(hi)


def summarize(runs: list[dict], converge_after: int = 20) -> dict[str, Any]:
    """Pool the runs of one (model, beams): the median position error over all steps of all runs
    with a 95 % bootstrap interval over runs (resampling whole runs), per-run medians, the worst
    error after ``converge_after`` steps per run, and the number of runs whose error exceeded
    1 m after that."""
    meds = torch.tensor([float(r["pos"].median()) for r in runs], dtype=torch.float64)
    worst = torch.tensor([float(r["pos"][converge_after:].max()) for r in runs], dtype=torch.float64)
    pooled = torch.cat([r["pos"] for r in runs])
    heads = torch.cat([r["head"] for r in runs])

    def pooled_median(sel: Tensor) -> Tensor:
        return torch.cat([runs[int(i)]["pos"] for i in sel]).median()

    lo, hi = _bootstrap(torch.arange(len(runs)), pooled_median) if len(runs) > 1 else (math.nan, math.nan)
    return dict(runs=len(runs), median=float(pooled.median()), median_ci=(lo, hi),
                mean=float(pooled.mean()), p95=float(pooled.quantile(0.95)),
                heading_median_deg=math.degrees(float(heads.median())),
                run_medians=meds.tolist(), worst_after_convergence=worst.tolist(),
                runs_over_1m=int((worst > 1.0).sum()),
                ms_per_step=sum(r["ms_per_step"] for r in runs) / len(runs))
