"""``experiment=compare`` (the default job): a short comparison of the measurement models.

Two studies, both run by the existing experiments' own code on the same map and beam count
(default: the built-in office, 31 beams, ``uniform`` / ``beam`` / ``likelihood_field`` / ``gbp``
from the model library):

- **tracking** (:func:`gbptorch.experiments.tracking.run`, in ``tracking/``): MCL along the
  office tour, ``num_runs`` runs x ``max_steps`` steps; per model the median and mean position
  error over every step of every run, the divergences (runs whose final error >
  ``divergence_threshold`` m) and the milliseconds per filter iteration (median over runs: the
  first run of a model also pays one-time set-up such as compilation).
- **likelihood** (:func:`gbptorch.experiments.kld.run`, in ``kld/``): a tiny KL-D study (the
  ``kld`` settings: a few cells of the office, a few scans per true cell): how much posterior mass
  each model puts on the cell the scans came from, ``KL(p || q)`` (lower is better; the uniform
  model's is ``log C``) with its 95 % interval over the true cells, and ``-log q_true`` (CSV).
  ``kld: null`` skips it.

Both sub-studies keep their resumable ``results.json`` in their own folder; a rerun into the
same ``hydra.run.dir`` recomputes nothing that is already there. Outputs: ``results.json``
(settings, one unit per model: the row of the table), ``compare.csv`` (the same rows),
``compare.png`` (error vs step per model, bar charts of mean error and KL-D), and the table as
markdown in the log.

Command line (2 CPU cores, ~1-2 min)::

    python train_eval.py                       # = python train_eval.py experiment=compare
    python train_eval.py experiment.num_runs=5 experiment.max_steps=80 experiment.kld=null
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt

from gbptorch.experiments import kld as kld_exp
from gbptorch.experiments import tracking as tracking_exp
from gbptorch.experiments.configs import CompareConfig, experiment
from gbptorch.experiments.common import (
    ResultsStore, check_device, check_float, check_int, model_configs, model_signature, run_signature, write_csv,
)
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.plotting import plot_curves, save_figure

__all__ = ["run", "markdown_table"]

log = logging.getLogger("gbptorch")

# the kld settings a partial ``experiment.kld`` override is merged into (the config's default)
_KLD_DEFAULT = CompareConfig().kld

_COLUMNS = [("model", "model", "{}"), ("median_error_m", "median err [m]", "{:.3f}"),
            ("mean_error_m", "mean err [m]", "{:.3f}"), ("divergences", "diverged", "{}"),
            ("ms_per_step", "ms / step", "{:.1f}"), ("kld", "KL-D [nats]", "{:.2f}"),
            ("kld_ci_low", "KL-D 95 % CI low", "{:.2f}"), ("kld_ci_high", "high", "{:.2f}")]


@experiment(CompareConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        filter: Optional[Mapping[str, Any]] = None, models: Any, num_beams: Optional[int], num_runs: int,
        num_particles: Optional[int], max_steps: Optional[int], waypoints: Any, step: float, turn_step_deg: float,
        motion_noise: Sequence[float], init_std: Sequence[float], divergence_threshold: float,
        kld: Optional[Mapping[str, Any]], cache_dir: Optional[str]) -> dict:
    """Run the comparison (module docstring); returns the results dict (also on disk)."""
    params = dict(locals())
    check_device(device)
    beams = int(sensor["num_beams"]) if num_beams is None else check_int("experiment.num_beams", num_beams)
    check_int("experiment.num_runs", num_runs)
    check_float("experiment.divergence_threshold", divergence_threshold, low=0.0, low_open=True)
    if kld is not None and not isinstance(kld, Mapping):
        raise ValueError(f"experiment.kld must be a mapping of kld settings or null, got {kld!r}")
    kld_cfg = None if kld is None else {**_KLD_DEFAULT, **dict(kld)}
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcfgs = model_configs(list(models) if isinstance(models, (list, tuple)) else models, model, model_library)
    t0 = time.perf_counter()

    track_res = tracking_exp.run(grid, sensor, out / "tracking", seed=seed, device=device, models=mcfgs,
                                 filter=filter, num_beams=[beams], num_runs=num_runs, num_particles=num_particles,
                                 waypoints=waypoints, step=step, turn_step_deg=turn_step_deg, max_steps=max_steps,
                                 motion_noise=motion_noise, init_std=init_std,
                                 divergence_threshold=divergence_threshold, cache_dir=cache_dir)
    t_track = time.perf_counter() - t0
    kld_res = None
    if kld_cfg is not None:
        kld_res = kld_exp.run(grid, sensor, out / "kld", seed=seed, device=device, models=mcfgs, num_beams=[beams],
                              cache_dir=cache_dir, **kld_cfg)
    t_kld = time.perf_counter() - t0 - t_track

    settings = run_signature(params, grid, experiment="compare", kld=kld_cfg,
                             sensor={k: v for k, v in sensor.items() if k != "num_beams"}, num_beams=beams)
    store = ResultsStore(out / "results.json", settings,
                         header=dict(experiment="compare", map=grid.name, models=list(mcfgs), num_beams=beams,
                                     num_runs=num_runs, max_steps=max_steps,
                                     divergence_threshold=divergence_threshold))
    summary = {r["model"]: r for r in track_res["summary"]}
    rows = []
    for name, mcfg in mcfgs.items():
        units = [u for u in track_res["units"].values() if u["model"] == name and u["num_beams"] == beams]
        errors = [e for u in units for e in u["position_error"]]
        s = summary[name]
        row = dict(model=name, num_beams=beams, runs=len(units), steps=len(units[0]["position_error"]),
                   median_error_m=statistics.median(errors), mean_error_m=s["mean_error"],
                   final_error_m=s["final_error_mean"],
                   divergences=int(round(s["divergence_rate"] * len(units))), divergence_rate=s["divergence_rate"],
                   mean_heading_error_rad=s["mean_heading_error"], ms_per_step=1000.0 * statistics.median(u["seconds_per_iteration"] for u in units))
        if kld_res is not None:
            k = kld_res["units"][f"{name}/{beams}"]
            row.update(kld=k["kld"]["mean"], kld_ci_low=k["kld"]["ci_low"], kld_ci_high=k["kld"]["ci_high"],
                       neg_log_q_true=k["neg_log_q_true"]["mean"])
        rows.append(row)
        store.put(name, dict(row, curve_mean=s["curve_mean"], curve_low=s["curve_low"], curve_high=s["curve_high"]),
                  model_signature(mcfg))
    header = dict(tracking_seconds=t_track, kld_seconds=t_kld, total_seconds=time.perf_counter() - t0)
    if kld_res is not None:
        header.update(kld_num_cells=kld_res["num_cells"], kld_uniform_exact=kld_res["uniform_kld_exact"])
    store.update(**header)
    write_csv(rows, out / "compare.csv")
    _plot(rows, store.current, out / "compare.png", f"{grid.name}, {beams} beams")
    table = markdown_table(rows)
    store.update(table=table)
    log.info("compare (%d runs x %s steps, %d beams; %.0f s):\n%s", num_runs, max_steps, beams,
             header["total_seconds"], table)
    return store.data


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The comparison rows as a markdown table (columns missing from the rows are left out)."""
    cols = [c for c in _COLUMNS if any(c[0] in r for r in rows)]
    lines = ["| " + " | ".join(c[1] for c in cols) + " |", "|" + "|".join(" --- " for _ in cols) + "|"]
    for r in rows:
        cells = []
        for key, _, fmt in cols:
            v = r.get(key)
            cells.append("" if v is None else (fmt.format(v) if not (isinstance(v, float) and math.isnan(v))
                                               else "nan"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _plot(rows: Sequence[Mapping[str, Any]], units: Mapping[str, Any], path: Path, title: str) -> None:
    has_kld = any("kld" in r for r in rows)
    fig, axes = plt.subplots(1, 3 if has_kld else 2, figsize=(15 if has_kld else 10.5, 4))
    curves = {}
    for r in rows:
        u = units[r["model"]]
        curves[r["model"]] = (list(range(len(u["curve_mean"]))), u["curve_mean"], u["curve_low"], u["curve_high"])
    plot_curves(axes[0], curves, xlabel="step", ylabel="mean position error [m]")
    axes[0].set_title(f"tracking, {title}")
    axes[0].set_ylim(bottom=0)
    names = [r["model"] for r in rows]
    colors = [f"C{i}" for i in range(len(names))]
    axes[1].bar(names, [r["mean_error_m"] for r in rows], color=colors)
    axes[1].set_ylabel("mean position error [m]")
    axes[1].set_title("tracking error (lower is better)")
    if has_kld:
        vals = [r.get("kld", float("nan")) for r in rows]
        axes[2].bar(names, vals, color=colors)
        axes[2].set_ylabel("KL-D to ground truth [nats]")
        axes[2].set_title("pose likelihood, KL-D (lower is better)")
    for ax in axes[1:]:
        ax.tick_params(axis="x", labelrotation=20)
    save_figure(fig, path)
