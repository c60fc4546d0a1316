"""``experiment=global_localization``: success rate of global localization vs particle count
(paper Fig. 5c).

Each trial starts the robot at a random point of the waypoint path (the office tour by
default; :func:`gbptorch.experiments.tracking.resolve_waypoints`) and follows it for
``integrations`` steps (noisy odometry, simulated scans). The filter (``conf/filter``, default the
particle filter) starts uniform over the free space of the map (``initialize_uniform``) and
integrates the ``K = integrations`` scans (predict with odometry between them). Success: more
than ``success_fraction`` (0.95) of the probability mass (particle weights) lies within
``success_radius`` (0.3 m) of the true position after the K-th update. Reported per model and
particle count: the success rate with a Wilson 95 % interval over ``num_trials`` trials. The
trials (start points, odometry, scans) are the same for every model and particle count.

Command lines (2 busy CPU cores)::

    # default: office, 31 beams, 10 trials, 500 / 1000 / 2000 particles, beam / likelihood_field /
    # gbp: ~10 min (the GBP dominates: S = 16 casts per particle)
    python train_eval.py experiment=global_localization
    # more particles / trials (the paper's setting needs tens of thousands of particles)
    python train_eval.py experiment=global_localization 'experiment.num_particles=[1000,4000,16000]' \
        experiment.num_trials=30 device=cuda

Outputs: ``results.json`` (incremental, one unit per model and particle count, resumable),
``global_localization.csv``, ``global_localization.png`` (success rate vs particles, 95 % CI).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import torch

from gbptorch.experiments.configs import GlobalLocalizationConfig, experiment
from gbptorch.experiments.common import (
    progress, ResultsStore, build_filter, build_model, build_sensor, check_device, check_float, check_floats, check_int,
    check_ints, filter_fraction_within, make_generator, model_configs, model_signature, run_signature, wilson_interval,
    write_csv,
)
from gbptorch.experiments.component_configs import filter_config
from gbptorch.experiments.tracking import resolve_waypoints
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.motion import OdometryMotionModel
from gbptorch.plotting import plot_curves, save_figure
from gbptorch.sim import Trajectory

__all__ = ["run", "make_trials"]

log = logging.getLogger("gbptorch")


def make_trials(grid, sensor, waypoints, num_trials: int, integrations: int, step: float, turn_step: float,
                motion_noise: Sequence[float], seed: int) -> list[dict]:
    """``num_trials`` short runs: ``true (K, 3)``, ``odometry (K, 3)``, ``scans`` (``(K, B)``)."""
    traj = Trajectory.from_waypoints(waypoints, step, turn_step).poses.to(sensor.angles.device)
    if len(traj) < integrations:
        raise ValueError(f"path has {len(traj)} steps, fewer than integrations={integrations}")
    motion = OdometryMotionModel(*motion_noise)
    gen = make_generator(seed, "global", "trials")
    starts = torch.randint(0, len(traj) - integrations + 1, (num_trials,), generator=gen)
    trials = []
    for k, t0 in enumerate(starts.tolist()):
        true = traj[t0:t0 + integrations]
        odom = torch.zeros_like(true)
        for t in range(1, integrations):
            odom[t] = motion.sample(odom[t - 1:t], true[t - 1], true[t], gen)[0]
        scans = sensor.simulator.simulate(true, sensor.angles, generator=gen)
        trials.append(dict(start=t0, true=true, odometry=odom, scans=scans))
    return trials


def localize(filt, trial: Mapping[str, Any], radius: float) -> tuple[float, float]:
    """Global localization over one trial; returns (mass within ``radius`` of the truth at the
    end, final position error of the estimate)."""
    filt.initialize_uniform()  # the Filter protocol: uniform over the free space of the map
    true, odom, scans = trial["true"], trial["odometry"], trial["scans"]
    for t in range(true.shape[0]):
        if t > 0:
            filt.predict(odom[t - 1], odom[t])
        filt.update(scans[t])
    frac = filter_fraction_within(filt, true[-1], radius)
    est = filt.estimate()[0].to(true)
    return frac, float(torch.linalg.vector_norm(est[:2] - true[-1, :2]))


@experiment(GlobalLocalizationConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        filter: Optional[Mapping[str, Any]] = None, models: Any, num_beams: Optional[int],
        num_particles: Sequence[int], num_trials: int, integrations: int, success_radius: float,
        success_fraction: float, waypoints: Any, step: float, turn_step_deg: float, motion_noise: Sequence[float],
        cache_dir: Optional[str]) -> dict:
    """Run the global-localization study (module docstring); returns the results dict."""
    params = dict(locals())
    check_device(device)
    check_int("experiment.num_beams", num_beams, optional=True)
    counts = check_ints("experiment.num_particles", num_particles)
    check_int("experiment.num_trials", num_trials)
    check_int("experiment.integrations", integrations)
    check_float("experiment.success_radius", success_radius, low=0.0, low_open=True)
    check_float("experiment.success_fraction", success_fraction, low=0.0, high=1.0, high_open=True)
    check_float("experiment.step", step, low=0.0, low_open=True)
    check_float("experiment.turn_step_deg", turn_step_deg, low=0.0, low_open=True)
    check_floats("experiment.motion_noise", motion_noise, length=4, low=0.0)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    mcfgs = model_configs(models, model, model_library)
    fcfg = dict(filter or filter_config())
    wps = resolve_waypoints(grid, waypoints)
    s = build_sensor(grid, sensor, device=device, num_beams=num_beams)
    settings = run_signature(params, grid, experiment="global_localization", exclude=("num_particles",),
                             sensor=dict(sensor, num_beams=s.num_beams), num_beams=s.num_beams, filter=fcfg,
                             waypoints=wps)
    usigs = {name: model_signature(mcfg) for name, mcfg in mcfgs.items()}
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="global_localization", map=grid.name, models=list(mcfgs), num_particles=counts,
        num_beams=s.num_beams))
    t_start = time.perf_counter()
    trials = make_trials(grid, s, wps, num_trials, integrations, step, math.radians(turn_step_deg),
                         motion_noise, seed)
    for name, mcfg in mcfgs.items():
        m = None
        for n in progress(counts, f"global localization, {name}"):
            key = f"{name}/{n}"
            if store.has(key, usigs[name]):
                continue
            if m is None:
                m = build_model(mcfg, grid, s, make_generator(seed, "model", name, s.num_beams), cache_dir=cache_dir, record_dir=out)
            tu = time.perf_counter()
            fracs, errs = [], []
            for k, trial in enumerate(trials):
                filt = build_filter(fcfg, m, grid, make_generator(seed, "global", "filter", name, n, k), n)
                f, e = localize(filt, trial, success_radius)
                fracs.append(f)
                errs.append(e)
            succ = [f > success_fraction for f in fracs]
            lo, hi = wilson_interval(sum(succ), len(succ))
            res = dict(model=name, num_particles=n, trials=len(succ), successes=int(sum(succ)),
                       success_rate=sum(succ) / len(succ), ci_low=lo, ci_high=hi, fraction_within=fracs,
                       final_error=errs, seconds=time.perf_counter() - tu)
            store.put(key, res, usigs[name])
            log.info("global %-16s %6d particles: success %d/%d (%.2f) in %.1f s", name, n, res["successes"],
                     res["trials"], res["success_rate"], res["seconds"])
    store.update(total_seconds=time.perf_counter() - t_start)
    rows = [{k: v for k, v in u.items() if k not in ("fraction_within", "final_error")} for u in store.current.values()]
    write_csv(rows, out / "global_localization.csv")
    _plot(store.current, out / "global_localization.png", grid.name, success_radius, success_fraction, integrations)
    return dict(store.data, units=store.current)  # this run's units (results.json keeps earlier ones too)


def _plot(units, path: Path, title: str, radius: float, fraction: float, k: int) -> None:
    series: dict = {}
    for u in units.values():
        series.setdefault(u["model"], []).append((u["num_particles"], u["success_rate"], u["ci_low"], u["ci_high"]))
    curves = {}
    for name, pts in series.items():
        pts.sort()
        curves[name] = tuple(list(c) for c in zip(*pts))
    fig, ax = plt.subplots(figsize=(6, 4.5))
    plot_curves(ax, curves, xlabel="particles", ylabel="success rate", markers=True, logx=True, band=False)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{title}: >{fraction:.0%} within {radius} m after {k} scans")
    save_figure(fig, path)
