"""``experiment=tracking``: position tracking with MCL along a path (paper Fig. 5a,b).

For each run ``r`` (``num_runs`` seeds) a run is simulated along the waypoints
(:func:`gbptorch.sim.simulate_run`: exact path, noisy odometry ``motion_noise``, scans from the
sensor's simulator); the odometry noise depends only on the seed, so every beam count sees the
same odometry. For each model and beam count a filter (``conf/filter``, default the particle
filter) starts around the true first pose (``init_std``), then predicts with the odometry and
updates with each scan. Recorded per iteration: the position error ``|mean_xy - true_xy|`` and
the absolute heading error of the filter's estimate. Reported per (model, beams): mean error vs
iteration with a 95 % Student-t interval over runs, the mean error over the run, and the
divergence rate (final error > ``divergence_threshold`` m) with a Wilson interval.

Waypoints: ``waypoints: auto`` takes :func:`gbptorch.maps.synthetic.office_waypoints` for an
``office(seed=k)`` map; other maps need an explicit list ``[[x, y], ...]``.

Command lines (2 busy CPU cores)::

    # default: office, first 60 steps (corridor and the first room), 3 runs, 300 particles,
    # 31 beams, beam / likelihood_field / gbp: ~5 min
    python train_eval.py experiment=tracking
    # the paper's beam counts and more steps (~20-40 min)
    python train_eval.py experiment=tracking 'experiment.num_beams=[31,61,181]' experiment.max_steps=200
    # one model per job
    python train_eval.py -m experiment=tracking experiment.models=null model=beam,gbp

Outputs: ``results.json`` (incremental; one unit per model/beam count/run, resumable like kld),
``tracking.csv`` (one row per model and beam count), ``tracking.png`` (error vs iteration).
"""

from __future__ import annotations

import logging
import math
import re
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import torch

from gbptorch.experiments.component_configs import filter_config
from gbptorch.experiments.configs import TrackingConfig, experiment
from gbptorch.experiments.common import (
    progress, ResultsStore, build_filter, build_model, build_sensor, check_device, check_float, check_floats, check_int,
    check_ints, filter_estimate, make_generator, mean_ci, model_configs, model_signature, run_signature,
    wilson_interval, write_csv,
)
from gbptorch.geometry import wrap_angle
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.plotting import plot_curves, save_figure
from gbptorch.sim import simulate_run

__all__ = ["run", "resolve_waypoints", "track"]

log = logging.getLogger("gbptorch")



def resolve_waypoints(grid: OccupancyGrid, waypoints: Any) -> list:
    """``"auto"`` -> the office's waypoints (seed from the map's name); else the list itself."""
    if waypoints is None or waypoints == "auto":
        m = re.match(r"office\(seed=(\d+)\)", grid.name or "")
        if m is None:
            raise ValueError(f"tracking: no default waypoints for map {grid.name!r}; set experiment.waypoints "
                             f"to [[x, y], ...]")
        from gbptorch.maps.synthetic import office_waypoints

        return [list(p) for p in office_waypoints(int(m.group(1)))]
    if isinstance(waypoints, (str, bytes)) or not isinstance(waypoints, (list, tuple)) or not waypoints:
        raise ValueError(f"experiment.waypoints must be 'auto' or a list of [x, y] points, got {waypoints!r}")
    x0, x1, y0, y1 = grid.world_bounds()
    out = []
    for p in waypoints:
        if isinstance(p, (str, bytes)) or not isinstance(p, (list, tuple)) or len(p) != 2:
            raise ValueError(f"experiment.waypoints must be a list of [x, y] points, got the entry {p!r}")
        x, y = (check_float("experiment.waypoints", v) for v in p)
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise ValueError(f"experiment.waypoints: the point [{x:g}, {y:g}] lies outside the map "
                             f"{grid.name!r} (x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}])")
        out.append([x, y])
    return out


def track(filt, sim_run, init_std: Sequence[float]) -> tuple[list, list, float]:
    """Run ``filt`` along ``sim_run``; returns per-iteration position and heading errors and the
    seconds per iteration."""
    true = sim_run.true_poses
    std = torch.as_tensor(init_std, dtype=torch.float64)
    filt.initialize_gaussian(true[0].double(), torch.diag(std ** 2))  # the Filter protocol
    pos, head = [], []
    t0 = time.perf_counter()
    for t in range(len(sim_run)):
        if t > 0:
            filt.predict(sim_run.odometry[t - 1], sim_run.odometry[t])
        filt.update(sim_run.scans[t])
        est = filter_estimate(filt).to(true)
        pos.append(float(torch.linalg.vector_norm(est[:2] - true[t, :2])))
        head.append(float(wrap_angle(est[2] - true[t, 2]).abs()))
    return pos, head, (time.perf_counter() - t0) / max(1, len(sim_run))


@experiment(TrackingConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        filter: Optional[Mapping[str, Any]] = None, models: Any, num_beams: Any, num_runs: int,
        num_particles: Optional[int], waypoints: Any, step: float, turn_step_deg: float, max_steps: Optional[int],
        motion_noise: Sequence[float], init_std: Sequence[float], divergence_threshold: float,
        cache_dir: Optional[str]) -> dict:
    """Run the tracking study (module docstring); returns the results dict (also on disk)."""
    params = dict(locals())
    check_device(device)
    beams = (check_ints("sensor.num_beams", sensor["num_beams"]) if num_beams is None
             else check_ints("experiment.num_beams", num_beams))
    check_int("experiment.num_runs", num_runs)
    check_int("experiment.num_particles", num_particles, optional=True)
    check_int("experiment.max_steps", max_steps, optional=True)
    check_float("experiment.step", step, low=0.0, low_open=True)
    check_float("experiment.turn_step_deg", turn_step_deg, low=0.0, low_open=True)
    check_floats("experiment.motion_noise", motion_noise, length=4, low=0.0)
    check_floats("experiment.init_std", init_std, length=3, low=0.0)
    check_float("experiment.divergence_threshold", divergence_threshold, low=0.0, low_open=True)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    mcfgs = model_configs(models, model, model_library)
    fcfg = dict(filter or filter_config())
    wps = resolve_waypoints(grid, waypoints)
    # beam count and run index are in each unit's key (a run's odometry depends on the seed and its
    # index only); the divergence threshold enters only the summary, recomputed every time
    settings = run_signature(params, grid, experiment="tracking",
                             exclude=("num_beams", "num_runs", "divergence_threshold"),
                             sensor={k: v for k, v in sensor.items() if k != "num_beams"}, filter=fcfg, waypoints=wps)
    usigs = {name: model_signature(mcfg) for name, mcfg in mcfgs.items()}
    store = ResultsStore(out / "results.json", settings,
                         header=dict(experiment="tracking", map=grid.name, models=list(mcfgs), num_beams=beams,
                                     num_runs=num_runs, divergence_threshold=divergence_threshold))
    t_start = time.perf_counter()
    base = build_sensor(grid, sensor, device=device)
    for b in beams:
        s = build_sensor(grid, sensor, device=device, caster=base.caster, num_beams=b)
        built: dict = {}
        for r in progress(range(num_runs), f"tracking, {b} beams"):
            keys = {name: f"{name}/{b}/{r}" for name in mcfgs}
            if all(store.has(k, usigs[name]) for name, k in keys.items()):
                continue
            sim_run = simulate_run(grid, wps, s.simulator, s.angles, step=step, turn_step=math.radians(turn_step_deg),
                                   motion_noise=tuple(motion_noise), generator=make_generator(seed, "run", r),
                                   max_steps=max_steps)
            for name, mcfg in mcfgs.items():
                if store.has(keys[name], usigs[name]):
                    continue
                if name not in built:
                    built[name] = build_model(mcfg, grid, s, make_generator(seed, "model", name, b),
                                              cache_dir=cache_dir, record_dir=out)
                filt = build_filter(fcfg, built[name], grid, make_generator(seed, "filter", name, b, r), num_particles)
                pos, head, sec = track(filt, sim_run, init_std)
                store.put(keys[name], dict(model=name, num_beams=b, run=r, position_error=pos, heading_error=head,
                                           seconds_per_iteration=sec), usigs[name])
                log.info("tracking %-16s %3d beams run %d: mean error %.3f m, final %.3f m (%.3f s/it)",
                         name, b, r, sum(pos) / len(pos), pos[-1], sec)
    summary = summarize(store.current, divergence_threshold)
    store.update(summary=summary, total_seconds=time.perf_counter() - t_start)
    write_csv([{k: v for k, v in row.items() if k not in ("curve_mean", "curve_low", "curve_high")}
               for row in summary], out / "tracking.csv")
    _plot(summary, out / "tracking.png", grid.name)
    return dict(store.data, units=store.current)  # this run's units (results.json keeps earlier ones too)


def summarize(units: Mapping[str, Any], threshold: float) -> list[dict]:
    """Per (model, beams): error curve with CI over runs, mean error, divergence rate."""
    groups: dict = {}
    for u in units.values():
        groups.setdefault((u["model"], u["num_beams"]), []).append(u)
    rows = []
    for (name, b), us in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        curves = torch.tensor([u["position_error"] for u in us], dtype=torch.float64)  # (R, T)
        per_t = [mean_ci(curves[:, t].tolist()) for t in range(curves.shape[1])]
        final = curves[:, -1]
        div = int((final > threshold).sum())
        lo, hi = wilson_interval(div, len(us))
        mean_err = mean_ci(curves.mean(1).tolist())
        rows.append(dict(model=name, num_beams=b, runs=len(us), mean_error=mean_err["mean"],
                         mean_error_ci_low=mean_err["ci_low"], mean_error_ci_high=mean_err["ci_high"],
                         final_error_mean=float(final.mean()), divergence_rate=div / len(us),
                         divergence_ci_low=lo, divergence_ci_high=hi,
                         mean_heading_error=float(torch.tensor([sum(u["heading_error"]) / len(u["heading_error"])
                                                                for u in us]).mean()),
                         seconds_per_iteration=float(sum(u["seconds_per_iteration"] for u in us) / len(us)),
                         curve_mean=[p["mean"] for p in per_t], curve_low=[p["ci_low"] for p in per_t],
                         curve_high=[p["ci_high"] for p in per_t]))
    return rows


def _plot(summary: Sequence[Mapping[str, Any]], path: Path, title: str) -> None:
    beams = sorted({r["num_beams"] for r in summary})
    fig, axes = plt.subplots(1, max(1, len(beams)), figsize=(5.5 * max(1, len(beams)), 4), squeeze=False)
    for ax, b in zip(axes[0], beams):
        curves = {r["model"]: (list(range(len(r["curve_mean"]))), r["curve_mean"], r["curve_low"], r["curve_high"])
                  for r in summary if r["num_beams"] == b}
        plot_curves(ax, curves, xlabel="iteration", ylabel="position error [m]")
        ax.set_title(f"{title}, {b} beams")
        ax.set_ylim(bottom=0)
    save_figure(fig, path)
