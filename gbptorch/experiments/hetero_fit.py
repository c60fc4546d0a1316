"""``experiment=hetero_fit``: the most likely heteroscedastic GP against a constant-noise GP on
ray-cast scans (paper Fig. 3).

At each of ``num_poses`` seeded random free poses ``x`` of the map, ``samples`` training scans
are ray cast at poses ``x_s ~ N(x, diag(sigma_x^2))`` (the paper's Fig. 3: an uncertain heading,
sigma 5 degrees) at the sensor's ``B`` beam angles, plus Gaussian range noise of std
``noise_std`` (default: the sensor's ``noise.sigma_hit``; no clamping, no outliers: a regression
data set). On these ``S B`` points (angle -> range) two GPs are fitted by marginal likelihood,
with the GBP's kernels (Matérn ``nu`` of the ``distance`` for the range, SE for the log noise):

- ``heteroscedastic``: :class:`gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP`
  (Kersting et al. 2007, the scheme :func:`gbptorch.models.gbp_fit.fit_gbp` uses in its
  replicate form): homoscedastic GP, empirical log noise, noise GP, range GP with the noise fixed,
  repeated while the marginal likelihood improves (``max_iter`` rounds at most);
- ``constant``: the homoscedastic GP of its first step (one noise variance for all angles,
  fitted by marginal likelihood together with the kernel).

Both are scored on ``test_scans`` held-out scans drawn the same way (fresh poses, fresh noise):
**NLPD**, the negative log predictive density per point, ``mean_i -log N(y_i; mu_i, var f_i +
r_i)`` (nats; lower is better), with ``r_i`` the noise level at the test angle (the noise GP's
for the heteroscedastic GP, the constant for the other). The summary gives both NLPDs and
their paired difference (constant - heteroscedastic: > 0 means the heteroscedastic GP is
better) with mean and 95 % Student-t interval over the poses (and the median: a few poses
with a rare large reading can dominate the mean), the share of poses where the
heteroscedastic GP wins, and the difference split by the pose's *noise contrast* (the std over
the beams of the log empirical variance of the training replicates; design notes: the
heteroscedastic GP should help where the noise varies with the angle).

Command line (2 CPU cores, ~1 min)::

    python train_eval.py experiment=hetero_fit
    python train_eval.py experiment=hetero_fit map=cluttered experiment.num_poses=20

Outputs: ``results.json`` (one resumable unit per pose; a pose whose fit fails is recorded
with the error, left out of the summary and tried again by a rerun), ``hetero_fit.csv`` (one row per pose),
``hetero_fit.png`` (one pose's fit: data, both means and bands, the noise level over the angle;
the NLPD of both per pose with means and intervals).
"""

from __future__ import annotations

import logging
import math
import statistics
import time
import warnings
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import gpytorch
import matplotlib.pyplot as plt
import numpy as np
import torch
from gpytorch.kernels import ScaleKernel
from gpytorch.utils.warnings import GPInputWarning
from torch import Tensor

from gbptorch.experiments.common import (
    ResultsStore, build_sensor, check_device, check_float, check_floats, check_int, make_generator, mean_ci,
    run_signature, write_csv,
)
from gbptorch.experiments.configs import HeteroFitConfig, experiment
from gbptorch.geometry import wrap_angle
from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP
from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.plotting import save_figure

__all__ = ["run", "fit_and_score", "nlpd", "simulate_pose_scans", "HeteroFitConfig"]

log = logging.getLogger("gbptorch")

FIVE_DEGREES = math.radians(5.0)
DISTANCES = ("unwrapped", "arc", "chordal")


def nlpd(y: Tensor, mean: Tensor, var: Tensor) -> Tensor:
    """Negative log predictive density of each point, ``-log N(y; mean, var)`` (nats)."""
    return 0.5 * ((y - mean).square() / var + torch.log(2 * math.pi * var))


def _gp_settings():
    from contextlib import ExitStack

    stack = ExitStack()
    stack.enter_context(torch.no_grad())
    stack.enter_context(gpytorch.settings.max_cholesky_size(100_000))
    stack.enter_context(gpytorch.settings.fast_pred_var(False))
    stack.enter_context(gpytorch.settings.fast_computations(False, False, False))
    stack.enter_context(warnings.catch_warnings())
    warnings.simplefilter("ignore", GPInputWarning)
    return stack


def _constant_predict(gp, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Mean, latent variance and (constant) noise variance of a homoscedastic GPyTorch GP at ``x``."""
    with _gp_settings():
        gp.eval()
        post = gp(x)
        noise = gp.likelihood.noise.reshape(()).expand(x.shape[0])
        return post.mean, post.variance.clamp_min(0.0), noise


def fit_and_score(angles: Tensor, train: Tensor, test: Tensor, test_angles: Optional[Tensor] = None,
                  nu: float = 2.5, distance: str = "unwrapped", max_iter: int = 10, max_steps: int = 100) -> dict:
    """Fit the heteroscedastic and the constant-noise GP to ``train`` and score ``test``.

    Args:
        angles: ``(B,)`` input angles (radians).
        train: ``(S, B)`` training targets (``S`` replicates at the ``B`` angles).
        test: ``(T, B)`` held-out targets at the same angles.
        test_angles: ``(Q,)`` angles for the returned prediction curves (default: ``angles``).
        nu, distance: the range kernel (Matérn) and the angular distance of both kernels.
        max_iter, max_steps: heteroscedastic rounds and L-BFGS steps per GP fit.

    Returns:
        ``nlpd_heteroscedastic`` / ``nlpd_constant`` (mean per test point), their per-beam means
        ``(B,)`` lists, the curves at ``test_angles`` (``mean``, ``var_f``, ``noise`` per model),
        the fit history and the hyper-parameters.
    """
    a = torch.as_tensor(angles, dtype=torch.float64)
    y = torch.as_tensor(train, dtype=torch.float64)
    yt = torch.as_tensor(test, dtype=torch.float64)
    s, b = y.shape
    if a.shape != (b,) or yt.dim() != 2 or yt.shape[1] != b:
        raise ValueError(f"angles (B,), train (S, B) and test (T, B) must agree, got {tuple(a.shape)}, "
                         f"{tuple(y.shape)}, {tuple(yt.shape)}")
    q = a if test_angles is None else torch.as_tensor(test_angles, dtype=torch.float64)
    x = a.repeat(s)[:, None]  # (S B, 1), replicate-major like y.reshape(-1)
    gp = MostLikelyHeteroscedasticGP(ScaleKernel(AngularMaternKernel(nu=nu, distance=distance)),
                                     ScaleKernel(AngularRBFKernel(distance=distance)), max_iter=max_iter,
                                     max_steps=max_steps)
    t0 = time.perf_counter()
    gp.fit(x, y.reshape(-1))
    fit_seconds = time.perf_counter() - t0
    out: dict[str, Any] = dict(fit_seconds=fit_seconds)
    for name, predict in (("heteroscedastic", gp.predict),
                          ("constant", lambda xx: _constant_predict(gp.homoscedastic_gp, xx))):
        mu, var_f, noise = predict(a[:, None])
        per_point = nlpd(yt, mu[None], (var_f + noise)[None])  # (T, B)
        out[f"nlpd_{name}"] = float(per_point.mean())
        out[f"nlpd_{name}_per_beam"] = per_point.mean(0).tolist()
        out[f"train_nlpd_{name}"] = float(nlpd(y, mu[None], (var_f + noise)[None]).mean())
        mq, vq, nq = predict(q[:, None])
        out[name] = dict(mean=mq.tolist(), var_f=vq.tolist(), noise=nq.tolist())
    out["improvement"] = out["nlpd_constant"] - out["nlpd_heteroscedastic"]
    hp = gp.hyperparameters()
    out["hyperparameters"] = {k: v for k, v in hp.items() if isinstance(v, (int, float))}
    out["history"] = [dict(iteration=h.iteration, log_marginal_likelihood=h.log_marginal_likelihood,
                           accepted=h.accepted, mean_log_noise=h.mean_log_noise) for h in gp.history]
    out["test_angles"] = q.tolist()
    return out


def simulate_pose_scans(caster, pose: Tensor, angles: Tensor, n: int, sigma_x: Sequence[float], noise_std: float,
                        generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """``n`` scans ``(n, B)`` (float64) ray cast at poses ``x_s ~ N(pose, diag(sigma_x^2))`` plus
    Gaussian noise of std ``noise_std``, and those poses ``(n, 3)``."""
    e = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    xs = pose.double()[None] + e * torch.tensor(list(sigma_x), dtype=torch.float64)
    xs = torch.cat([xs[:, :2], wrap_angle(xs[:, 2:])], -1)
    r = caster.cast(xs.to(device=pose.device, dtype=torch.float32), angles.to(device=pose.device,
                                                                               dtype=torch.float32))
    r = r.double().cpu() + noise_std * torch.randn(n, angles.numel(), generator=generator, dtype=torch.float64)
    return r, xs


@experiment(HeteroFitConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        num_poses: int, samples: int, test_scans: int, num_beams: Optional[int], sigma_x: Sequence[float],
        noise_std: Optional[float], nu: float, distance: str, max_iter: int, max_steps: int,
        num_test_angles: int, band: float, clearance: float, plot_pose: Optional[int]) -> dict:
    """Run the heteroscedastic-fit study (module docstring; defaults: :class:`HeteroFitConfig`);
    returns the results dict (also on disk; ``units``: this run's)."""
    params = dict(locals())
    check_device(device)
    n_poses = check_int("experiment.num_poses", num_poses)
    s_train = check_int("experiment.samples", samples, minimum=2)
    t_scans = check_int("experiment.test_scans", test_scans)
    check_int("experiment.num_beams", num_beams, minimum=3, optional=True)
    sx = check_floats("experiment.sigma_x", sigma_x, length=3, low=0.0)
    if noise_std is None:
        noise_std = float((sensor.get("noise") or {}).get("sigma_hit", 0.0))
    noise_std = check_float("experiment.noise_std", noise_std, low=0.0)
    if float(nu) not in (0.5, 1.5, 2.5):
        raise ValueError(f"experiment.nu must be 0.5, 1.5 or 2.5, got {nu!r}")
    if distance not in DISTANCES:
        raise ValueError(f"experiment.distance must be one of {list(DISTANCES)}, got {distance!r}")
    check_int("experiment.max_iter", max_iter)
    check_int("experiment.max_steps", max_steps)
    q = check_int("experiment.num_test_angles", num_test_angles, minimum=2)
    band = check_float("experiment.band", band, low=0.0, low_open=True)
    clearance = check_float("experiment.clearance", clearance, low=0.0)
    if plot_pose is not None:
        plot_pose = check_int("experiment.plot_pose", plot_pose, minimum=0)
        if plot_pose >= n_poses:
            raise ValueError(f"experiment.plot_pose must be < experiment.num_poses ({n_poses}), got {plot_pose}")
    if sx[0] == sx[1] == sx[2] == 0.0 and noise_std == 0.0:
        raise ValueError("experiment.sigma_x and experiment.noise_std are all 0: the training scans would be "
                         "identical (no noise to fit)")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    s = build_sensor(grid, sensor, device=device, num_beams=num_beams)
    angles = s.angles.double().cpu()
    test_angles = torch.linspace(float(angles[0]), float(angles[-1]), q, dtype=torch.float64)
    settings = run_signature(params, grid, experiment="hetero_fit", exclude=("num_poses", "plot_pose"),
                             sensor=dict(sensor, num_beams=s.num_beams), num_beams=s.num_beams, noise_std=noise_std)
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="hetero_fit", map=grid.name, num_poses=n_poses, num_beams=s.num_beams, samples=s_train,
        test_scans=t_scans, sigma_x=sx, noise_std=noise_std))
    poses = grid.sample_free_poses(n_poses, generator=make_generator(seed, "hetero_fit", "poses"),
                                   clearance=clearance)
    for i in range(n_poses):
        key = f"pose/{i}"
        if store.has(key) and "error" not in store[key]:
            continue  # a failed pose is tried again
        g = make_generator(seed, "hetero_fit", "scans", i)
        train, _ = simulate_pose_scans(s.caster, poses[i], s.angles, s_train, sx, noise_std, g)
        test, _ = simulate_pose_scans(s.caster, poses[i], s.angles, t_scans, sx, noise_std, g)
        log_var = torch.log(train.var(0) + 1e-12)
        unit: dict[str, Any] = dict(index=i, pose=poses[i].double().tolist(), noise_contrast=float(log_var.std()),
                                    train=train.tolist(), test_std=test.std(0).tolist())
        try:
            res = fit_and_score(angles, train, test, test_angles, nu=nu, distance=distance, max_iter=max_iter,
                                max_steps=max_steps)
        except Exception as exc:  # one bad fit must not end the study; it is recorded and reported
            log.warning("hetero_fit pose %d %s: the fit failed (%s: %s); left out of the summary", i,
                        unit["pose"], type(exc).__name__, exc)
            unit["error"] = f"{type(exc).__name__}: {exc}"
        else:
            unit.update(res)
            log.info("hetero_fit pose %d (%.2f, %.2f, %.0f deg): NLPD heteroscedastic %.3f, constant %.3f "
                     "(noise contrast %.2f, %d rounds, %.1f s)", i, *unit["pose"][:2], math.degrees(unit["pose"][2]),
                     res["nlpd_heteroscedastic"], res["nlpd_constant"], unit["noise_contrast"],
                     res["hyperparameters"].get("n_iter", 0), res["fit_seconds"])
        store.put(key, unit)
    units = [store[f"pose/{i}"] for i in range(n_poses)]
    summary = _summary(units)
    store.update(summary=summary)
    log.info("hetero_fit: NLPD heteroscedastic %.3f [%.3f, %.3f], constant %.3f [%.3f, %.3f], improvement %.3f "
             "[%.3f, %.3f] (median %.3f) nats/point; heteroscedastic better at %d of %d poses", summary["heteroscedastic"]["mean"],
             summary["heteroscedastic"]["ci_low"], summary["heteroscedastic"]["ci_high"],
             summary["constant"]["mean"], summary["constant"]["ci_low"], summary["constant"]["ci_high"],
             summary["improvement"]["mean"], summary["improvement"]["ci_low"], summary["improvement"]["ci_high"],
             summary["improvement_median"], summary["heteroscedastic_better"], summary["fitted_poses"])
    rows = [dict(pose=u["index"], x=u["pose"][0], y=u["pose"][1], theta=u["pose"][2],
                 noise_contrast=u["noise_contrast"], nlpd_heteroscedastic=u.get("nlpd_heteroscedastic"),
                 nlpd_constant=u.get("nlpd_constant"), improvement=u.get("improvement"),
                 train_nlpd_heteroscedastic=u.get("train_nlpd_heteroscedastic"),
                 train_nlpd_constant=u.get("train_nlpd_constant"),
                 rounds=(u.get("hyperparameters") or {}).get("n_iter"), fit_seconds=u.get("fit_seconds"),
                 error=u.get("error", "")) for u in units]
    write_csv(rows, out / "hetero_fit.csv")
    ok = [u for u in units if "error" not in u]
    if ok:
        shown = (max(ok, key=lambda u: u["noise_contrast"]) if plot_pose is None
                 else units[plot_pose] if "error" not in units[plot_pose] else ok[0])
        _plot(shown, ok, angles, band, out / "hetero_fit.png", grid.name)
    return dict(store.data, units=store.current)


def _summary(units: list) -> dict:
    ok = [u for u in units if "error" not in u]
    het = [u["nlpd_heteroscedastic"] for u in ok]
    con = [u["nlpd_constant"] for u in ok]
    imp = [u["improvement"] for u in ok]
    out = dict(fitted_poses=len(ok), failed_poses=len(units) - len(ok),
               errors={str(u["index"]): u["error"] for u in units if "error" in u},
               heteroscedastic=mean_ci(het), constant=mean_ci(con), improvement=mean_ci(imp),
               improvement_median=statistics.median(imp) if imp else float("nan"),
               heteroscedastic_better=sum(d > 0 for d in imp),
               train_heteroscedastic=mean_ci([u["train_nlpd_heteroscedastic"] for u in ok]),
               train_constant=mean_ci([u["train_nlpd_constant"] for u in ok]))
    if len(ok) >= 2:
        med = statistics.median(u["noise_contrast"] for u in ok)
        hi = [u["improvement"] for u in ok if u["noise_contrast"] > med]
        lo = [u["improvement"] for u in ok if u["noise_contrast"] <= med]
        out["noise_contrast_median"] = med
        out["improvement_high_contrast"] = mean_ci(hi)
        out["improvement_low_contrast"] = mean_ci(lo)
        c = np.asarray([u["noise_contrast"] for u in ok])
        d = np.asarray(imp)
        out["improvement_contrast_correlation"] = (float(np.corrcoef(c, d)[0, 1])
                                                   if c.std() > 0 and d.std() > 0 else float("nan"))
    return out


def _plot(u: Mapping[str, Any], ok: list, angles: Tensor, band: float, path: Path, map_name: str) -> None:
    fig = plt.figure(figsize=(13, 6.5))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.7, 1], height_ratios=[2, 1])
    ax, ax_n, ax_c = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[:, 1])
    deg = np.degrees(np.asarray(u["test_angles"]))
    bdeg = np.degrees(angles.numpy())
    train = np.asarray(u["train"])
    ax.plot(np.tile(bdeg, (train.shape[0], 1)).ravel(), train.ravel(), ".", color="0.4", ms=3, alpha=0.6,
            label=f"training scans (S={train.shape[0]})")
    styles = {"heteroscedastic": ("C0", "-"), "constant": ("C1", "--")}
    for name, (color, ls) in styles.items():
        mu = np.asarray(u[name]["mean"])
        sd = np.sqrt(np.asarray(u[name]["var_f"]) + np.asarray(u[name]["noise"]))
        lab = f"{name} GP (test NLPD {u['nlpd_' + name]:.2f})"
        ax.plot(deg, mu, ls, color=color, lw=1.5, label=lab)
        if name == "heteroscedastic":
            ax.fill_between(deg, mu - band * sd, mu + band * sd, color=color, alpha=0.25, lw=0)
        else:
            ax.plot(deg, mu - band * sd, ls, color=color, lw=0.8)
            ax.plot(deg, mu + band * sd, ls, color=color, lw=0.8)
        ax_n.plot(deg, np.sqrt(np.asarray(u[name]["noise"])), ls, color=color, lw=1.5, label=f"{name}: noise std")
    ax_n.plot(bdeg, np.sqrt(np.var(train, axis=0, ddof=1)), ".", color="0.4", ms=5, label="training replicate std")
    ax_n.plot(bdeg, np.asarray(u["test_std"]), "x", color="tab:red", ms=5, label="held-out scan std")
    ax_n.set_yscale("log")
    ax.set_ylabel("range [m]")
    ax.set_title(f"{map_name}, pose {u['index']} ({u['pose'][0]:.2f}, {u['pose'][1]:.2f}, "
                 f"{math.degrees(u['pose'][2]):.0f} deg): +-{band:g} sigma predictive bands", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)
    ax_n.set_xlabel("beam angle [deg]")
    ax_n.set_ylabel("noise std [m]")
    ax_n.legend(fontsize=7, ncol=2)
    ax_n.grid(True, alpha=0.3)
    # the NLPD per pose, paired, with means and intervals
    idx = np.arange(len(ok))
    het = np.asarray([v["nlpd_heteroscedastic"] for v in ok])
    con = np.asarray([v["nlpd_constant"] for v in ok])
    for i in idx:
        ax_c.plot([0, 1], [con[i], het[i]], "-", color="0.7", lw=0.8)
    ax_c.plot(np.zeros_like(con), con, "o", color="C1", ms=4)
    ax_c.plot(np.ones_like(het), het, "o", color="C0", ms=4)
    for x, vals, color in ((0, con, "C1"), (1, het, "C0")):
        s = mean_ci(vals.tolist())
        ax_c.errorbar([x + 0.12], [s["mean"]], yerr=[[s["mean"] - s["ci_low"]], [s["ci_high"] - s["mean"]]],
                      fmt="s", color=color, capsize=4, ms=6)
    ax_c.set_xticks([0, 1], ["constant noise", "heteroscedastic"])
    ax_c.set_xlim(-0.4, 1.5)
    ax_c.set_ylabel("held-out NLPD [nats / point] (lower is better)")
    ax_c.set_title(f"{len(ok)} poses: mean and 95 % CI", fontsize=9)
    ax_c.grid(True, alpha=0.3)
    save_figure(fig, path)
