"""``experiment=timing``: run time vs problem size (paper Fig. 4), in two parts.

**Filter iteration** (``models``, ``num_particles``). One iteration = simulate the scan at the
true pose (ray casting + noise), the motion update of ``P`` particles, and the measurement
update: for the GBP this *builds* each particle's local model (``S`` casts per particle,
replicate moments, the solver's set-up) and *evaluates* it; for the beam model one cast per beam
and particle; for the likelihood field a distance-field lookup per end point. Each (model,
``P``) is timed ``repeats`` times after ``warmup`` iterations; the median is reported, with
particle-likelihoods per second and the log-log slope of time vs ``P`` per model (1 = linear).

**GBP likelihood vs problem size** (``likelihood``; ``null`` skips it). The GBP observation
likelihood ``log p(z | local GBP)`` of ``likelihood.particles`` particles (the full GP:
the first ``likelihood.full_particles`` of them), from the same ``S`` casts per particle
(``likelihood.samples``; the casts are timed separately), at each beam count of
``likelihood.beams``; the problem size is the paper's number of training points ``S B``. Each
solver is timed ``likelihood.repeats`` times after ``likelihood.warmup`` calls (which build
the per-angle-set caches: ``K``, ``K^{-1}``, the chain) and the *minimum* is reported (the
least disturbed by the other processes of a shared machine; the median is stored too), as
seconds per particle likelihood. Solvers (``likelihood.solvers``):

- ``full``: the paper's GP on the full training set, ``S B`` points (each cast its own point with
  the noise level of its beam), ``O((S B)^3)`` per particle (:func:`full_log_likelihood`); skipped,
  with the reason logged and recorded, above ``likelihood.full_max_points`` points;
- ``dense``: the exact replicate reduction to ``B`` means (noise ``v / S``), dense
  ``B x B`` Cholesky factorisations, ``O(B^3)`` (:class:`~gbptorch.models.gbp.GBPModel`
  ``solver="dense"``);
- ``state_space``: the Matérn chain over the beam angle, Kalman filtering, ``O(B)``
  (``solver="state_space"``).

gbptorch has no banded solver: the state-space solver is its linear-time form (design notes
§4.5-4.6); asking for ``banded`` is a ``ValueError``. All solvers compute the same density
(the paper's model: ``outlier_probability = 0``, untempered); each unit stores its log-likelihoods
and ``max_rel_diff`` (to ``dense``) says how closely they agree. The log-log slope of the time
per likelihood vs ``S B`` is fitted per solver.

Command lines (2 busy CPU cores)::

    # default: office; filter part 31 beams, P = 100 / 300 / 1000 / 3000; likelihood part
    # S = 16, B = 31 ... 481, 100 particles (full GP: 2); ~40 s with the GBP fit cached
    python train_eval.py experiment=timing
    python train_eval.py experiment=timing 'experiment.likelihood.beams=[31,61,121,181]' \
        experiment.likelihood.full_max_points=3000
    python train_eval.py experiment=timing 'experiment.num_particles=[1000,10000,100000]' device=cuda

Outputs: ``results.json`` (incremental, resumable: units ``<model>/<P>`` and
``likelihood/<solver>/<B>``), ``timing.csv`` (the filter table), ``timing_likelihood.csv`` (the
solver table), ``timing.png`` (seconds per iteration vs particles; seconds per likelihood vs
``S B`` per solver, log-log, slopes in the legend). Timings from different machines or devices
are not comparable; ``results.json`` records the machine, torch version and thread count.
"""

from __future__ import annotations

import logging
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch

from gbptorch.experiments.configs import TimingConfig, experiment
from gbptorch.experiments.common import (
    ResultsStore, build_filter, build_model, build_sensor, check_device, check_int, check_ints, make_generator,
    model_configs, model_signature, run_signature, write_csv,
)
from gbptorch.experiments.component_configs import filter_config
from gbptorch.gp.batched import cholesky_jitter, masked_gaussian_log_prob
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.models.gbp import GBPModel
from gbptorch.plotting import plot_curves, save_figure
from gbptorch.scans import LaserScan

__all__ = ["run", "time_iteration", "full_log_likelihood", "LIKELIHOOD_SOLVERS", "LIKELIHOOD_DEFAULTS"]

log = logging.getLogger("gbptorch")

#: the solvers of the likelihood part (module docstring)
LIKELIHOOD_SOLVERS = ("full", "dense", "state_space")
#: the likelihood part's settings and their defaults (``experiment.likelihood``)
LIKELIHOOD_DEFAULTS: dict[str, Any] = TimingConfig().likelihood
#: GBPModel arguments the full S·B GP does not implement (it is the paper's model)
_FULL_UNSUPPORTED = dict(outlier_probability=0.0, effective_beams=None)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def time_iteration(filt, sensor, pose: torch.Tensor, gen, device="cpu") -> dict:
    """Seconds of one iteration (simulate, predict, update) with its parts."""
    odom0 = torch.zeros(3)
    odom1 = torch.tensor([0.1, 0.0, 0.02])
    _sync(device)
    t0 = time.perf_counter()
    scan = sensor.simulator.simulate(pose[None], sensor.angles, generator=gen)[0]
    _sync(device)
    t1 = time.perf_counter()
    filt.predict(odom0, odom1)
    _sync(device)
    t2 = time.perf_counter()
    filt.update(scan)
    _sync(device)
    t3 = time.perf_counter()
    return dict(total=t3 - t0, simulate=t1 - t0, predict=t2 - t1, update=t3 - t2)


# ------------------------------------------------------------------------------ the full S·B GP
def full_log_likelihood(model: GBPModel, scan: LaserScan, ranges: torch.Tensor) -> torch.Tensor:
    r"""``log p(z | casts)`` of the paper's GBP on the *full* training set: ``(P,)``.

    ``ranges (P, S, B)`` are the casts of each particle's local model at ``scan.angles``; every
    cast is its own training point, ``x_j`` its beam angle, with the noise level ``v_i`` of its
    beam (the noise GP's smoothed empirical log variance, as in the reduced model). Per
    particle, with the ``S B`` inputs ``X`` and the scored beam angles ``a``:
    ``A = K(X, X) + diag(v_X)``, ``mu* = m + K(a, X) A^{-1} (y - m)``,
    ``Sigma* = K(a, a) - K(a, X) A^{-1} K(X, a) + diag(v_a)``, and
    ``log N(z; mu*, Sigma*)`` — ``O((S B)^3)``; exactly equal to the replicate-reduced ``B x B``
    model (Binois et al. 2018), which makes it the reference of the reduction. The paper's
    model only: ``outlier_probability = 0``, no range offset, casts (not moment tables); the scan
    must be one scan ``(B,)`` shared by the particles (REP-117 beams drop out as in the model)."""
    for key, want in dict(_FULL_UNSUPPORTED, range_offset=0.0).items():
        have = model.hyperparameters()[key]
        if have != want:
            raise ValueError(f"full_log_likelihood implements the paper's model: needs {key}={want!r}, got {have!r}")
    if scan.ranges.dim() != 1:
        raise ValueError(f"full_log_likelihood takes one scan (B,) for all particles, got {tuple(scan.ranges.shape)}")
    scored = model.scored_beams(scan)
    index = torch.nonzero(scored).squeeze(1)
    p, s, _ = ranges.shape
    if index.numel() == 0:
        return torch.zeros(p, dtype=model.dtype, device=ranges.device)
    dt = model.dtype
    a = scan.angles[index].to(device=ranges.device, dtype=dt)
    obs = scan.clean_ranges[index].to(device=ranges.device, dtype=dt)
    r = ranges[..., index].to(dt)  # (P, S, B')
    hp = model.hyperparameters()
    rbar = r.mean(-2)
    var = r.var(-2, correction=1) if s > 1 else torch.zeros_like(rbar)
    z = torch.log(var + hp["variance_floor"])
    v = model.hyper.noise_levels(z, a)  # (P, B')
    m = rbar.mean(-1)  # (P,)
    b = a.shape[0]
    rep = torch.arange(b, device=a.device).repeat(s)  # training point j = (s, i), s-major like r.reshape
    x = a[rep]  # (S B',)
    k_xx = model.hyper.range_kernel_matrix(x, x, dtype=dt)  # (S B', S B'): the kernel on the full training set
    k_ax = model.hyper.range_kernel_matrix(a, x, dtype=dt)  # (B', S B')
    k_aa = model.hyper.range_kernel_matrix(a, dtype=dt)
    out = []
    for i in range(p):
        amat = k_xx.clone()
        amat.diagonal().add_(v[i][rep])
        lower = cholesky_jitter(amat, name="full S*B GP", index_offset=i)
        y = r[i].reshape(-1) - m[i]
        alpha = torch.cholesky_solve(y[:, None], lower)[:, 0]
        mu = m[i] + k_ax @ alpha
        g = torch.linalg.solve_triangular(lower, k_ax.mT, upper=False)  # L^{-1} K(X, a)
        cov = k_aa - g.mT @ g
        cov.diagonal().add_(v[i])
        out.append(masked_gaussian_log_prob(obs, mu, cov, name="full S*B GP"))
    return torch.stack(out)


def _check_likelihood(cfg: Any) -> dict:
    """The likelihood part's settings: defaults filled in, each checked (``ValueError`` naming the key)."""
    if not isinstance(cfg, Mapping):
        raise ValueError(f"experiment.likelihood must be a mapping of settings or null, got {cfg!r}")
    unknown = set(cfg) - set(LIKELIHOOD_DEFAULTS)
    if unknown:
        raise ValueError(f"experiment.likelihood: unknown settings {sorted(unknown)}; known: "
                         f"{sorted(LIKELIHOOD_DEFAULTS)}")
    c = {**LIKELIHOOD_DEFAULTS, **dict(cfg)}
    solvers = [c["solvers"]] if isinstance(c["solvers"], str) else list(c["solvers"] or [])
    if not solvers:
        raise ValueError("experiment.likelihood.solvers must not be empty")
    for name in solvers:
        if name == "banded":
            raise ValueError("experiment.likelihood.solvers: gbptorch has no banded solver; its linear-time "
                             f"solver is 'state_space' (choose from {list(LIKELIHOOD_SOLVERS)})")
        if name not in LIKELIHOOD_SOLVERS:
            raise ValueError(f"experiment.likelihood.solvers: unknown solver {name!r}; choose from "
                             f"{list(LIKELIHOOD_SOLVERS)}")
    c["solvers"] = list(dict.fromkeys(solvers))
    c["beams"] = sorted(set(check_ints("experiment.likelihood.beams", c["beams"], minimum=2)))
    c["samples"] = check_int("experiment.likelihood.samples", c["samples"], minimum=2)
    c["particles"] = check_int("experiment.likelihood.particles", c["particles"])
    c["full_particles"] = check_int("experiment.likelihood.full_particles", c["full_particles"])
    if c["full_particles"] > c["particles"]:
        raise ValueError(f"experiment.likelihood.full_particles must be <= experiment.likelihood.particles "
                         f"({c['particles']}), got {c['full_particles']}")
    c["repeats"] = check_int("experiment.likelihood.repeats", c["repeats"])
    c["warmup"] = check_int("experiment.likelihood.warmup", c["warmup"], minimum=0)
    c["full_max_points"] = check_int("experiment.likelihood.full_max_points", c["full_max_points"], minimum=0)
    if c["reference"] not in LIKELIHOOD_SOLVERS:
        raise ValueError(f"experiment.likelihood.reference must be one of {list(LIKELIHOOD_SOLVERS)}, "
                         f"got {c['reference']!r}")
    if not isinstance(c["model"], Mapping):
        raise ValueError(f"experiment.likelihood.model must be a mapping of GBPModel arguments, got {c['model']!r}")
    bad = sorted(set(c["model"]) & {"solver", "samples", "caster", *_FULL_UNSUPPORTED})
    if bad:
        raise ValueError(f"experiment.likelihood.model must not set {bad}: the study sets the solver and the "
                         f"samples and times the paper's model (no outlier term, no range offset, casts)")
    c["model"] = dict(c["model"])
    return c


def _best_time(fn: Callable[[], Any], repeats: int, warmup: int, device) -> tuple[float, list, Any]:
    """(minimum wall time over ``repeats`` calls after ``warmup`` ones: the least disturbed by
    other processes on a shared machine, all times, the last result)."""
    result = None
    for _ in range(warmup):
        result = fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        result = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return min(times), times, result


def _likelihood_study(grid: OccupancyGrid, sensor: Mapping[str, Any], s, pose: torch.Tensor, cfg: dict,
                      store: ResultsStore, seed: int, device) -> None:
    """Time the solvers of ``cfg`` at each beam count (units ``likelihood/<solver>/<B>``)."""
    usig = {k: v for k, v in cfg.items() if k not in ("solvers", "beams")}
    skipped = []
    n_part, n_s = cfg["particles"], cfg["samples"]
    gp_ = make_generator(seed, "timing", "likelihood", "particles")
    particles = (pose.double().cpu()[None] + torch.randn(n_part, 3, generator=gp_, dtype=torch.float64)
                 * torch.tensor([0.1, 0.1, 0.05], dtype=torch.float64)).to(device=pose.device, dtype=pose.dtype)
    for b in cfg["beams"]:
        todo = []
        for name in cfg["solvers"]:
            if name == "full" and n_s * b > cfg["full_max_points"]:
                reason = (f"S*B = {n_s} x {b} = {n_s * b} training points > likelihood.full_max_points = "
                          f"{cfg['full_max_points']} (O((S*B)^3) per particle)")
                log.info("timing likelihood: full S*B GP skipped at %d beams: %s", b, reason)
                skipped.append(dict(solver=name, beams=b, points=n_s * b, reason=reason))
                continue
            if not store.has(f"likelihood/{name}/{b}", usig):
                todo.append(name)
        ref = cfg["reference"]
        if todo and ref not in todo and not store.has(f"likelihood/{ref}/{b}", usig):
            todo.append(ref)  # the agreement needs the reference on the same data
        if not todo:
            continue
        sb = build_sensor(grid, sensor, device=device, caster=s.caster, num_beams=b)
        scan = sb.simulator.simulate(pose[None], sb.angles, generator=make_generator(seed, "timing", "scan", b))[0]
        models = {name: GBPModel(s.caster, samples=n_s, solver="dense" if name == "full" else name,
                                 **{**_FULL_UNSUPPORTED, "moments": "casts", "unknown_cells": "caster",
                                    "moment_options": dict(samples=n_s), **cfg["model"]})
                  for name in set(todo) | {"dense"}}
        cast_model = models["dense"]
        gen = make_generator(seed, "timing", "likelihood", "casts", b)
        xs = cast_model.sample_poses(particles, generator=gen)
        t_cast, _, casts = _best_time(lambda: cast_model.cast_samples(xs, sb.angles, sb.range_max),
                                        cfg["repeats"], cfg["warmup"], device)
        n_scored = int(cast_model.scored_beams(scan).sum())
        for name in todo:
            m = models[name]
            n_used = cfg["full_particles"] if name == "full" else n_part
            c_used = casts[:n_used]
            if name == "full":
                fn = lambda m=m, c=c_used: full_log_likelihood(m, scan, c)  # noqa: E731
            else:
                fn = lambda m=m, c=c_used: m.log_likelihood_from_casts(scan, c)  # noqa: E731
            with torch.no_grad():
                t, times, ll = _best_time(fn, cfg["repeats"], cfg["warmup"], device)
            unit = dict(solver=name, beams=b, samples=n_s, points=n_s * b, scored_beams=n_scored, particles=n_used,
                        seconds=t, seconds_median=statistics.median(times), all_seconds=times,
                        seconds_per_likelihood=t / n_used, likelihoods_per_second=n_used / t if t > 0 else float("inf"),
                        seconds_casts_per_particle=t_cast / n_part, log_likelihood=ll.double().cpu().tolist())
            store.put(f"likelihood/{name}/{b}", unit, usig)
            log.info("timing likelihood %-11s B=%4d S*B=%6d: %.3g s per likelihood (%d particles; casts %.3g s "
                     "per particle)", name, b, n_s * b, t / n_used, n_used, t_cast / n_part)
    store.update(likelihood_skipped=skipped)


def _likelihood_summary(units: Mapping[str, Any], cfg: dict) -> tuple[dict, dict]:
    """(log-log slopes of seconds per likelihood vs S*B per solver, max relative difference of
    each unit's log-likelihoods to the reference solver's at the same beam count)."""
    lik = {k: u for k, u in units.items() if k.startswith("likelihood/") and u["solver"] in cfg["solvers"]}
    slopes = {}
    for name in cfg["solvers"]:
        pts = sorted((u["points"], u["seconds_per_likelihood"]) for u in lik.values() if u["solver"] == name)
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([max(p[1], 1e-12) for p in pts])
            slopes[name] = float(np.polyfit(x, y, 1)[0])
    diffs: dict = {}
    for key, u in lik.items():
        ref = units.get(f"likelihood/{cfg['reference']}/{u['beams']}")
        if ref is None:
            continue
        a, r = np.asarray(u["log_likelihood"], float), np.asarray(ref["log_likelihood"], float)
        n = min(a.size, r.size)  # the full GP scores the first full_particles particles
        a, r = a[:n], r[:n]
        rel = float(np.max(np.abs(a - r) / np.maximum(np.abs(r), 1.0)))
        u["max_rel_diff"] = rel
        diffs.setdefault(u["solver"], {})[str(u["beams"])] = rel
    return slopes, diffs


@experiment(TimingConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        filter: Optional[Mapping[str, Any]] = None, models: Any, num_beams: Optional[int],
        num_particles: Sequence[int], repeats: int, warmup: int, likelihood: Optional[Mapping[str, Any]],
        cache_dir: Optional[str]) -> dict:
    """Run the timing study (module docstring); returns the results dict (also on disk;
    ``units``: this run's).

    ``models=[]`` skips the filter part; ``likelihood=None`` skips the likelihood part."""
    params = dict(locals())
    check_device(device)
    check_int("experiment.num_beams", num_beams, optional=True)
    counts = check_ints("experiment.num_particles", num_particles)
    check_int("experiment.repeats", repeats)
    check_int("experiment.warmup", warmup, minimum=0)
    lcfg = None if likelihood is None else _check_likelihood(likelihood)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    mcfgs = {} if isinstance(models, (list, tuple)) and not models else model_configs(models, model, model_library)
    fcfg = dict(filter or filter_config())
    fcfg["ess_threshold"] = 1.0  # resample every iteration: the full cost
    s = build_sensor(grid, sensor, device=device, num_beams=num_beams)
    machine = dict(platform=platform.platform(), processor=platform.processor(), torch=torch.__version__,
                   threads=torch.get_num_threads(), device=str(device),
                   cuda=torch.cuda.get_device_name(0) if torch.device(device).type == "cuda" else None)
    # the likelihood part's settings are its units' signatures (a change there keeps the filter units)
    settings = run_signature(params, grid, experiment="timing", exclude=("num_particles", "likelihood"),
                             sensor=dict(sensor, num_beams=s.num_beams), num_beams=s.num_beams, filter=fcfg,
                             machine=machine)
    usigs = {name: model_signature(mcfg) for name, mcfg in mcfgs.items()}
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="timing", map=grid.name, models=list(mcfgs), num_particles=counts, num_beams=s.num_beams,
        likelihood=lcfg))
    pose = grid.sample_free_poses(1, generator=make_generator(seed, "timing", "pose"), clearance=0.3)[0]
    for name, mcfg in mcfgs.items():
        m = None
        for n in counts:
            key = f"{name}/{n}"
            if store.has(key, usigs[name]):
                continue
            if m is None:
                m = build_model(mcfg, grid, s, make_generator(seed, "model", name, s.num_beams), cache_dir=cache_dir)
            gen = make_generator(seed, "timing", name, n)
            filt = build_filter(fcfg, m, grid, gen, n)
            filt.initialize_gaussian(pose.double().cpu(), torch.diag(torch.tensor([0.3, 0.3, 0.1]) ** 2))
            for _ in range(warmup):
                time_iteration(filt, s, pose, gen, device)
            parts = [time_iteration(filt, s, pose, gen, device) for _ in range(repeats)]
            med = {k: statistics.median(p[k] for p in parts) for k in parts[0]}
            res = dict(model=name, num_particles=n, seconds=med["total"], seconds_update=med["update"],
                       seconds_simulate=med["simulate"], seconds_predict=med["predict"],
                       all_seconds=[p["total"] for p in parts],
                       likelihoods_per_second=n / med["update"] if med["update"] > 0 else float("inf"))
            store.put(key, res, usigs[name])
            log.info("timing %-16s %7d particles: %.4f s/iteration (%.3g likelihoods/s)", name, n,
                     res["seconds"], res["likelihoods_per_second"])
    filter_units = {k: u for k, u in store.current.items() if not k.startswith("likelihood/")}
    slopes = {}
    for name in mcfgs:
        pts = sorted((u["num_particles"], u["seconds"]) for u in filter_units.values() if u["model"] == name)
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([max(p[1], 1e-9) for p in pts])
            slopes[name] = float(np.polyfit(x, y, 1)[0])
    store.update(loglog_slope=slopes)
    lik_units: dict = {}
    if lcfg is not None:
        _likelihood_study(grid, sensor, s, pose, lcfg, store, seed, device)
        lslopes, diffs = _likelihood_summary(store.current, lcfg)
        lik_units = {k: u for k, u in store.current.items() if k.startswith("likelihood/")
                     and u["solver"] in lcfg["solvers"]}
        store.update(likelihood_loglog_slope=lslopes, likelihood_max_rel_diff=diffs)
        log.info("timing likelihood: log-log slopes of time vs S*B %s; max relative difference to %s %s",
                 {k: round(v, 2) for k, v in lslopes.items()}, lcfg["reference"],
                 {k: max(v.values()) for k, v in diffs.items()})
        write_csv([{k: v for k, v in u.items() if k not in ("all_seconds", "log_likelihood")}
                   for u in sorted(lik_units.values(), key=lambda u: (u["solver"], u["beams"]))],
                  out / "timing_likelihood.csv")
    if filter_units:
        write_csv([{k: v for k, v in u.items() if k != "all_seconds"} for u in filter_units.values()],
                  out / "timing.csv")
    _plot(filter_units, lik_units, store.data.get("likelihood_loglog_slope", {}), out / "timing.png",
          f"{grid.name}, {s.num_beams} beams, {machine['device']}", lcfg)
    return dict(store.data, units=store.current)


def _plot(units, lik_units, lslopes: Mapping[str, float], path: Path, title: str, lcfg: Optional[dict]) -> None:
    panels = [p for p, have in (("filter", bool(units)), ("likelihood", bool(lik_units))) if have] or ["filter"]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.5), squeeze=False)
    for ax, panel in zip(axes[0], panels):
        if panel == "filter":
            series: dict = {}
            for u in units.values():
                series.setdefault(u["model"], []).append((u["num_particles"], u["seconds"]))
            curves = {}
            for name, pts in series.items():
                pts.sort()
                curves[name] = ([p[0] for p in pts], [p[1] for p in pts], None, None)
            plot_curves(ax, curves, xlabel="particles", ylabel="seconds per iteration", markers=True, logx=True,
                        logy=True)
            ax.set_title(f"filter iteration: {title}", fontsize=9)
            continue
        curves = {}
        for name in lcfg["solvers"]:
            pts = sorted((u["points"], u["seconds_per_likelihood"]) for u in lik_units.values()
                         if u["solver"] == name)
            if pts:
                label = f"{name} (slope {lslopes[name]:.2f})" if name in lslopes else name
                curves[label] = ([p[0] for p in pts], [p[1] for p in pts], None, None)
        casts = sorted({(u["points"], u["seconds_casts_per_particle"]) for u in lik_units.values()})
        plot_curves(ax, curves, xlabel=f"training points S x B (S = {lcfg['samples']})",
                    ylabel="seconds per particle likelihood", markers=True, logx=True, logy=True)
        if casts:
            ax.plot([c[0] for c in casts], [c[1] for c in casts], ":", color="0.5", lw=1.2,
                    label="ray casts (S x B rays)")
            ax.legend(fontsize=8)
        ax.set_title(f"GBP likelihood vs problem size (best of {lcfg['repeats']}): {title.split(',')[0]}",
                     fontsize=9)
    save_figure(fig, path)
