"""``experiment=timing``: run time of one full filter iteration vs problem size (paper Fig. 4).

One iteration = simulate the scan at the true pose (ray casting + noise), the motion update of
``P`` particles, and the measurement update: for the GBP this *builds* each particle's local
model (``S`` casts per particle, replicate moments, two ``B x B`` Cholesky factorisations) and
*evaluates* it; for the beam model one cast per beam and particle; for the likelihood field a
distance-field lookup per end point. Each (model, ``P``) is timed ``repeats`` times after
``warmup`` iterations; the median is reported, with particle-likelihoods per second and the
log-log slope of time vs ``P`` per model (1 = linear).

Command lines (2 busy CPU cores)::

    # default: office, 31 beams, P = 100 / 300 / 1000 / 3000, 3 repeats: ~3 min
    python train_eval.py experiment=timing
    python train_eval.py experiment=timing 'experiment.num_particles=[1000,10000,100000]' device=cuda

Outputs: ``results.json`` (incremental, resumable), ``timing.csv`` (the table), ``timing.png``
(seconds per iteration vs particles, log-log). Timings from different machines or devices are
not comparable; ``results.json`` records the machine, torch version and thread count.
"""

from __future__ import annotations

import logging
import math
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch

from gbptorch.experiments.common import (
    ResultsStore, build_filter, build_model, build_sensor, check_device, check_int, check_ints, make_generator,
    model_configs, model_signature, run_signature, write_csv,
)
from gbptorch.experiments.tracking import _DEFAULT_FILTER
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.plotting import plot_curves, save_figure

__all__ = ["run", "time_iteration"]

log = logging.getLogger("gbptorch")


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


def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu",
        models: Any = None, model: Optional[Mapping[str, Any]] = None,
        model_library: Optional[Mapping[str, Any]] = None, filter: Optional[Mapping[str, Any]] = None,
        num_beams: Optional[int] = 31, num_particles: Sequence[int] = (100, 300, 1000, 3000), repeats: int = 3,
        warmup: int = 1, cache_dir: Optional[str] = None, **_: Any) -> dict:
    """Run the timing study (module docstring); returns the results dict (also on disk)."""
    params = dict(locals())
    check_device(device)
    check_int("experiment.num_beams", num_beams, optional=True)
    counts = check_ints("experiment.num_particles", num_particles)
    check_int("experiment.repeats", repeats)
    check_int("experiment.warmup", warmup, minimum=0)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    mcfgs = model_configs(models, model, model_library)
    fcfg = dict(filter or _DEFAULT_FILTER)
    fcfg["ess_threshold"] = 1.0  # resample every iteration: the full cost
    s = build_sensor(grid, sensor, device=device, num_beams=num_beams)
    machine = dict(platform=platform.platform(), processor=platform.processor(), torch=torch.__version__,
                   threads=torch.get_num_threads(), device=str(device),
                   cuda=torch.cuda.get_device_name(0) if torch.device(device).type == "cuda" else None)
    settings = run_signature(params, grid, experiment="timing", exclude=("num_particles",),
                             sensor=dict(sensor, num_beams=s.num_beams), num_beams=s.num_beams, filter=fcfg,
                             machine=machine)
    usigs = {name: model_signature(mcfg) for name, mcfg in mcfgs.items()}
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="timing", map=grid.name, models=list(mcfgs), num_particles=counts, num_beams=s.num_beams))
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
    slopes = {}
    for name in mcfgs:
        pts = sorted((u["num_particles"], u["seconds"]) for u in store.units.values() if u["model"] == name)
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([max(p[1], 1e-9) for p in pts])
            slopes[name] = float(np.polyfit(x, y, 1)[0])
    store.update(loglog_slope=slopes)
    rows = [{k: v for k, v in u.items() if k != "all_seconds"} for u in store.units.values()]
    write_csv(rows, out / "timing.csv")
    _plot(store.units, out / "timing.png", f"{grid.name}, {s.num_beams} beams, {machine['device']}")
    return store.data


def _plot(units, path: Path, title: str) -> None:
    series: dict = {}
    for u in units.values():
        series.setdefault(u["model"], []).append((u["num_particles"], u["seconds"]))
    curves = {}
    for name, pts in series.items():
        pts.sort()
        curves[name] = ([p[0] for p in pts], [p[1] for p in pts], None, None)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    plot_curves(ax, curves, xlabel="particles", ylabel="seconds per iteration", markers=True, logx=True, logy=True)
    ax.set_title(title)
    save_figure(fig, path)
