"""``experiment=predictive``: the GBP's predictive distribution of the range over the beam angle
at one pose (paper Fig. 1).

At a pose ``x`` of the map the GBP builds its local model from ``S`` ray casts at poses
``x_s ~ N(x, diag(sigma_x^2))`` (the paper's Fig. 1: the position fixed, the heading known to
about 5 degrees, ``sigma_x = (0, 0, 5 deg)``) at the sensor's ``B`` beam angles, and predicts
the range at *any* angle (:meth:`gbptorch.models.gbp.GBPModel.predict`: the mean and the
variance including the noise GP's noise level there). The plot shows the mean and the
``band``-sigma band (default +-2 sigma) on a dense angle grid (``num_test_angles`` over the
field of view, i.e. between the beams), the training casts, and one scan simulated by the
sensor's simulator (noise, short / max / random readings) at a pose drawn from the same pose
distribution. The paper's finding: narrow bands where the ranges are predictable (walls seen
head-on), wide ones where they are not (depth discontinuities, grazing walls, far ranges).

Held out: ``test_scans`` simulated scans at fresh poses ``x_t ~ N(x, diag(sigma_x^2))``
(independent of the training casts), scored with the same local model (the same casts):

- ``log_density``: the model's own ``log p(z | casts)`` per scan (with its configured outlier
  term; :meth:`~gbptorch.models.gbp.GBPModel.log_likelihood_from_casts`), and per scored beam;
- ``log_density_gaussian``: the paper's model (the joint Gaussian, ``outlier_probability = 0``);
- ``marginal_log_density``: the mean per-beam Gaussian log density under the band's marginals;
- ``coverage``: the fraction of the scored beams (REP-117 valid; max-range readings at
  ``range_max``) inside the band (a Gaussian gives 95.4 % for +-2 sigma);

each with its mean and 95 % Student-t interval over the test scans.

Command line (2 CPU cores, ~10 s with the GBP fit cached, + ~1 min for the fit)::

    python train_eval.py experiment=predictive
    python train_eval.py experiment=predictive experiment.pose=[3.0,7.0,0.3] experiment.num_beams=61

Outputs: ``results.json`` (one unit per model, resumable), ``predictive.csv`` (the dense
prediction and the plotted scan's beams), ``predictive.png`` (map with the pose and the scan;
range over angle with the band, the casts and the scan).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch

from gbptorch.experiments.common import (
    ResultsStore, build_model, build_sensor, check_device, check_float, check_floats, check_int, make_generator,
    mean_ci, model_configs, model_signature, run_signature, write_csv,
)
from gbptorch.experiments.configs import PredictiveConfig, experiment
from gbptorch.geometry import wrap_angle
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.models.gbp import GBPModel
from gbptorch.plotting import plot_beams, plot_map, plot_poses, save_figure

__all__ = ["run", "predict_at_pose", "resolve_pose", "PredictiveConfig"]

log = logging.getLogger("gbptorch")

FIVE_DEGREES = math.radians(5.0)


def resolve_pose(grid: OccupancyGrid, pose: Optional[Sequence[float]], seed: int, clearance: float,
                 key: str = "experiment.pose") -> torch.Tensor:
    """The study's pose ``(3,)`` (float32): ``pose`` checked to be finite and in free space of
    ``grid`` (``ValueError`` naming ``key`` otherwise), or for ``None`` a seeded random free pose
    at least ``clearance`` m from obstacles."""
    if pose is None:
        return grid.sample_free_poses(1, generator=make_generator(seed, "predictive", "pose"),
                                      clearance=clearance)[0].cpu()
    p = check_floats(key, pose, length=3)
    t = torch.tensor([p[0], p[1], float(wrap_angle(torch.tensor(p[2])))], dtype=torch.float32)
    state = int(grid.state_at(t[None, :2].to(grid.device), off_map=CellState.UNKNOWN)[0])
    if state != int(CellState.FREE):
        raise ValueError(f"{key}={p} is not in free space of map {grid.name!r} (cell state "
                         f"{CellState(state).name}); pick a free pose or null for a random one")
    return t


def predict_at_pose(model: GBPModel, pose: torch.Tensor, angles: torch.Tensor, test_angles: torch.Tensor,
                    range_max: float, generator: torch.Generator) -> dict:
    """The local GBP of ``pose (3,)`` from fresh casts drawn with ``generator``.

    Returns ``casts (S, B)``, ``sample_poses (S, 3)``, the predictive ``mean``/``var`` ``(Q,)`` at
    ``test_angles`` and ``mean_beams``/``var_beams`` ``(B,)`` at the beam ``angles`` — all from
    the same casts (the generator state is replayed for each call)."""
    state = generator.get_state()
    xs = model.sample_poses(pose[None], generator=generator)  # (1, S, 3)
    casts = model.cast_samples(xs, angles, range_max)  # (1, S, B)
    generator.set_state(state)
    mean, var = model.predict(pose[None], angles, test_angles=test_angles, range_max=range_max, generator=generator,
                              tempered=False)
    generator.set_state(state)
    mean_b, var_b = model.predict(pose[None], angles, range_max=range_max, generator=generator, tempered=False)
    return dict(casts=casts[0], sample_poses=xs[0], mean=mean[0], var=var[0], mean_beams=mean_b[0],
                var_beams=var_b[0])


def _with_outlier_probability(model: GBPModel, eps: float, fn):
    old = float(model.outlier_probability)
    model.set_hyperparameters(outlier_probability=eps)
    try:
        return fn()
    finally:
        model.set_hyperparameters(outlier_probability=old)


@experiment(PredictiveConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        models: Any, model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        pose: Optional[Sequence[float]], clearance: float, sigma_x: Optional[Sequence[float]],
        samples: Optional[int], num_beams: Optional[int], num_test_angles: int, test_scans: int, band: float,
        cache_dir: Optional[str]) -> dict:
    """Run the predictive-distribution study (module docstring; defaults: :class:`PredictiveConfig`);
    returns the results dict (also on disk; ``units``: this run's)."""
    params = dict(locals())
    check_device(device)
    check_int("experiment.num_beams", num_beams, optional=True)
    samples = check_int("experiment.samples", samples, minimum=2, optional=True)
    q = check_int("experiment.num_test_angles", num_test_angles, minimum=2)
    t_scans = check_int("experiment.test_scans", test_scans)
    band = check_float("experiment.band", band, low=0.0, low_open=True)
    clearance = check_float("experiment.clearance", clearance, low=0.0)
    sx = None if sigma_x is None else check_floats("experiment.sigma_x", sigma_x, length=3, low=0.0)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    s = build_sensor(grid, sensor, device=device, num_beams=num_beams)
    p0 = resolve_pose(grid, pose, seed, clearance).to(device)
    mcfgs = model_configs(models, model, model_library)
    for name, mcfg in mcfgs.items():
        if not str(mcfg.get("_target_", "")).endswith("GBPModel"):
            raise ValueError(f"experiment.models: the predictive study needs GBP models; {name!r} is "
                             f"{mcfg.get('_target_')!r}")
        if sx is not None:
            mcfg["sigma_x"] = list(sx)  # the local model's pose spread (the fit is done for it too)
        if samples is not None:
            mcfg["samples"] = samples
    settings = run_signature(params, grid, experiment="predictive", sensor=dict(sensor, num_beams=s.num_beams),
                             num_beams=s.num_beams, pose=[float(v) for v in p0], sigma_x=sx)
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="predictive", map=grid.name, models=list(mcfgs), num_beams=s.num_beams,
        pose=[float(v) for v in p0]))
    fov = s.angles.double()
    test_angles = torch.linspace(float(fov[0]), float(fov[-1]), q, dtype=torch.float64, device=device)
    for name, mcfg in mcfgs.items():
        usig = model_signature(mcfg)
        if store.has(name, usig):
            continue
        m = build_model(mcfg, grid, s, make_generator(seed, "model", name, s.num_beams), cache_dir=cache_dir)
        res = _study(m, s, p0, test_angles, band, t_scans, seed)
        res.update(model=name, hyperparameters=m.hyperparameters())
        store.put(name, res, usig)
        log.info("predictive %s: coverage of the +-%g sigma band %.3f [%.3f, %.3f], held-out log density "
                 "%.1f nats/scan (%.3f per beam), Gaussian %.1f; band std %.3f-%.3f m", name, band,
                 res["coverage"]["mean"], res["coverage"]["ci_low"], res["coverage"]["ci_high"],
                 res["log_density"]["mean"], res["log_density_per_beam"]["mean"],
                 res["log_density_gaussian"]["mean"], res["std_min"], res["std_max"])
    _write_csv(store.current, out / "predictive.csv")
    _plot(store.current, grid, s, out / "predictive.png", band)
    return dict(store.data, units=store.current)


def _study(m: GBPModel, s, p0: torch.Tensor, test_angles: torch.Tensor, band: float, t_scans: int,
           seed: int) -> dict:
    gen = make_generator(seed, "predictive", "train")
    with torch.no_grad():
        pred = predict_at_pose(m, p0, s.angles, test_angles, s.range_max, gen)
        # held-out scans at fresh poses from the same pose distribution
        g_test = make_generator(seed, "predictive", "test")
        e = torch.randn(t_scans, 3, generator=g_test, dtype=torch.float64)
        tp = p0.double()[None] + e * m.sigma_x.double()
        tp = torch.cat([tp[:, :2], wrap_angle(tp[:, 2:])], -1).to(p0)
        scans = s.simulator.simulate(tp, s.angles, generator=g_test)
        casts = pred["casts"][None].expand(t_scans, *pred["casts"].shape)
        ll = m.log_likelihood_from_casts(scans, casts, tempered=False)
        ll_gauss = _with_outlier_probability(m, 0.0, lambda: m.log_likelihood_from_casts(scans, casts, tempered=False))
    scored = m.scored_beams(scans)
    obs = scans.clean_ranges.double()
    mu, var = pred["mean_beams"].double()[None], pred["var_beams"].double()[None]
    zscore = (obs - mu) / var.sqrt()
    inside = (zscore.abs() <= band) & scored
    n_scored = scored.sum(-1).double()
    ok = n_scored > 0
    coverage = (inside.sum(-1).double() / n_scored.clamp_min(1))[ok]
    marg = -0.5 * (zscore.square() + torch.log(2 * math.pi * var))
    marg_mean = (torch.where(scored, marg, torch.zeros_like(marg)).sum(-1) / n_scored.clamp_min(1))[ok]
    std = pred["var"].double().sqrt()
    return dict(
        pose=[float(v) for v in p0], sigma_x=[float(v) for v in m.sigma_x], samples=int(pred["casts"].shape[0]),
        test_scans=t_scans, band=band,
        coverage=mean_ci(coverage.tolist()), coverage_per_scan=coverage.tolist(),
        log_density=mean_ci(ll.double().tolist()), log_density_per_scan=ll.double().tolist(),
        log_density_per_beam=mean_ci((ll.double()[ok] / n_scored[ok]).tolist()),
        log_density_gaussian=mean_ci(ll_gauss.double().tolist()),
        log_density_gaussian_per_scan=ll_gauss.double().tolist(),
        marginal_log_density=mean_ci(marg_mean.tolist()),
        scored_beams_per_scan=float(n_scored.mean()),
        std_min=float(std.min()), std_median=float(std.median()), std_max=float(std.max()),
        test_angles=test_angles.tolist(), mean=pred["mean"].double().tolist(), std=std.tolist(),
        beam_angles=s.angles.double().tolist(), mean_beams=pred["mean_beams"].double().tolist(),
        std_beams=pred["var_beams"].double().sqrt().tolist(),
        casts=pred["casts"].double().tolist(), sample_poses=pred["sample_poses"].double().tolist(),
        scan_pose=tp[0].double().tolist(), scan=scans.ranges[0].double().tolist(),
        scan_scored=scored[0].tolist(), scan_inside=inside[0].tolist(),
    )


def _write_csv(units: Mapping[str, Any], path: Path) -> None:
    rows = []
    for name, u in units.items():
        for a, mu, sd in zip(u["test_angles"], u["mean"], u["std"]):
            rows.append(dict(model=name, kind="prediction", angle_deg=math.degrees(a), mean=mu, std=sd,
                             lower=mu - u["band"] * sd, upper=mu + u["band"] * sd))
        for a, r, mu, sd, sc, ins in zip(u["beam_angles"], u["scan"], u["mean_beams"], u["std_beams"],
                                         u["scan_scored"], u["scan_inside"]):
            rows.append(dict(model=name, kind="scan", angle_deg=math.degrees(a), mean=mu, std=sd,
                             lower=mu - u["band"] * sd, upper=mu + u["band"] * sd, range=r, scored=sc,
                             inside_band=ins))
    write_csv(rows, path)


def _plot(units: Mapping[str, Any], grid: OccupancyGrid, s, path: Path, band: float) -> None:
    n = max(1, len(units))
    fig, axes = plt.subplots(n, 2, figsize=(12, 4.2 * n), squeeze=False,
                             gridspec_kw=dict(width_ratios=[1, 1.6]))
    for row, (name, u) in enumerate(units.items()):
        ax_map, ax = axes[row]
        pose = torch.tensor(u["pose"])
        plot_map(grid, ax_map)
        scan = torch.tensor([float(v) for v in u["scan"]])
        plot_beams(ax_map, torch.tensor(u["scan_pose"]), torch.tensor(u["beam_angles"]), scan, s.range_max,
                   valid=torch.tensor(u["scan_scored"]))
        plot_poses(ax_map, torch.tensor(u["sample_poses"]), color="tab:grey", length=0.3)
        plot_poses(ax_map, pose[None], color="tab:red", length=0.5)
        r = min(s.range_max, 6.0)
        xmin, xmax, ymin, ymax = grid.world_bounds()
        ax_map.set_xlim(max(xmin, float(pose[0]) - r), min(xmax, float(pose[0]) + r))
        ax_map.set_ylim(max(ymin, float(pose[1]) - r), min(ymax, float(pose[1]) + r))
        ax_map.set_title(f"{grid.name}: pose ({u['pose'][0]:.2f}, {u['pose'][1]:.2f}, "
                         f"{math.degrees(u['pose'][2]):.0f} deg)")
        deg = np.degrees(np.asarray(u["test_angles"]))
        mu, sd = np.asarray(u["mean"]), np.asarray(u["std"])
        ax.fill_between(deg, mu - band * sd, mu + band * sd, color="C0", alpha=0.25, lw=0,
                        label=f"GBP +-{band:g} sigma")
        ax.plot(deg, mu, color="C0", lw=1.5, label="GBP mean")
        bdeg = np.degrees(np.asarray(u["beam_angles"]))
        casts = np.asarray(u["casts"])
        ax.plot(np.tile(bdeg, (casts.shape[0], 1)).ravel(), casts.ravel(), ".", color="0.45", ms=2.5,
                alpha=0.5, label=f"training casts (S={casts.shape[0]})")
        z = np.asarray([float(v) for v in u["scan"]])
        sc, ins = np.asarray(u["scan_scored"], bool), np.asarray(u["scan_inside"], bool)
        zc = np.minimum(z, s.range_max)
        ax.plot(bdeg[sc & ins], zc[sc & ins], "o", color="tab:red", ms=4, label="simulated scan (in band)")
        ax.plot(bdeg[sc & ~ins], zc[sc & ~ins], "x", color="tab:red", ms=6, mew=1.5, label="simulated scan (outside)")
        ax.set_xlabel("beam angle [deg]")
        ax.set_ylabel("range [m]")
        top = max(float(np.max(casts)), float(np.max(zc[sc])) if sc.any() else 0.0, float(np.max(mu + band * sd)))
        ax.set_ylim(0.0, min(s.range_max * 1.05, 1.1 * top))
        ax.grid(True, alpha=0.3)
        c, ld = u["coverage"], u["log_density_per_beam"]
        ax.set_title(f"{name}: sigma_x = ({u['sigma_x'][0]:.2f} m, {u['sigma_x'][1]:.2f} m, "
                     f"{math.degrees(u['sigma_x'][2]):.1f} deg); held-out coverage {c['mean']:.2f}, "
                     f"log density {ld['mean']:.2f} / beam", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    save_figure(fig, path)
