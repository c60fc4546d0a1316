r"""Learning a :class:`~gbptorch.models.gbp.GBPModel`: the global hyper-parameters and the outlier rate.

Training data: ``N`` poses (random free poses of the map, or the poses of real scans), and
around each ``S`` poses ``x_s ~ N(x, diag(sigma_x^2))`` ray-cast at the beam angles ->
``R (N, S, B)``, exactly the data a local GBP sees at run time. The ``N`` local models are
independent GPs that *share* the hyper-parameters. :func:`fit_gbp` builds the model first and
then optimises *its own* GPyTorch modules (``range_kernel``, ``noise_mean_module``,
``noise_kernel``, ``noise_likelihood``) with
:meth:`gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit_replicates` — the "most likely
heteroscedastic GP" (Kersting, Plagemann, Pfaff, Burgard, ICML 2007) in exact replicate form,
alternating the range GP and the noise GP by marginal likelihood.

With real ``scans`` at known ``poses`` (e.g. a log with corrected poses):

* the outlier rate ``eps`` is learned by EM (:func:`fit_outlier_probability`): the E step is
  the model's posterior outlier probability of every reading
  (:meth:`~gbptorch.models.gbp.GBPModel.outlier_responsibilities`), the M step their mean;
* with ``refine=True`` the range offset ``b`` (readings minus casts; half a cell on maps built
  from scans) is then fitted by maximising the model's own robust log-likelihood of the real
  scans — the quantity a filter uses — alternating with the EM of ``eps``; with
  ``refine_gp=True`` the six GP hyper-parameters too, under priors centred at the simulated fit
  (or ``priors``). The modules' interval constraints keep every value physical (lengthscales
  below a turn, variances below ``range_max^2``); a refinement that does not improve the
  objective, or breaks down numerically, is undone and says why in ``history``; one that ends
  at a physical bound raises :class:`GBPFitError`.

Large scans: the GP fit uses at most ``max_fit_beams`` evenly spaced beams (the
hyper-parameters are scales in radians and metres, not per beam); the refinement uses all.

Failures raise :class:`GBPFitError` with the reason (casts that are nearly all max range, a
marginal likelihood that became non-finite, a hyper-parameter that ended at its physical bound).

Example:
    >>> import os, tempfile, torch
    >>> from gbptorch.models.gbp_fit import fit_gbp
    >>> from gbptorch.maps import office
    >>> from gbptorch.models import GBPModel
    >>> from gbptorch.raycast import make_caster
    >>> from gbptorch.scans import beam_angles
    >>> grid = office()
    >>> caster = make_caster("marching", grid, 10.0)
    >>> angles = beam_angles(31)
    >>> model = fit_gbp(grid, caster, angles, num_poses=10, samples=16,
    ...                 generator=torch.Generator().manual_seed(0))
    >>> 0 < model.range_lengthscale.item() < 1  # radians
    True
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     model.save(os.path.join(folder, "office_gbp.json"))
    ...     reloaded = GBPModel.load(os.path.join(folder, "office_gbp.json"), caster)
    >>> reloaded.hyperparameters() == model.hyperparameters()
    True
"""

from __future__ import annotations

import copy
import math
from typing import Any, Mapping, Optional, Sequence

import torch
from torch import Tensor

from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.models.gbp import DEFAULT_SIGMA_X, HYPERPARAMETERS, GBPModel
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan

__all__ = ["fit_gbp", "fit_outlier_probability", "simulate_replicates", "GBPFitError"]


class GBPFitError(RuntimeError):
    """A GBP fit that cannot give a usable model; the message says why."""


def simulate_replicates(
    caster: RayCaster,
    poses: Tensor,
    angles: Tensor,
    samples: int,
    sigma_x: Sequence[float],
    generator: Optional[torch.Generator] = None,
    range_max: Optional[float] = None,
    sensor_offset: Optional[Sequence[float]] = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """``R (N, S, B)``: ``samples`` casts around each pose ``(N, 3)`` with independent Gaussian
    offsets of std ``sigma_x`` (the fit uses fresh, independent draws per pose)."""
    model = GBPModel(caster, sigma_x=sigma_x, samples=samples, dtype=dtype, antithetic=False,
                     common_random_numbers=False, sensor_offset=sensor_offset)
    xs = model.sample_poses(poses, generator=generator)
    return model.cast_samples(xs, angles, range_max)


def _fit_beams(angles: Tensor, max_fit_beams: int) -> Tensor:
    b = angles.numel()
    if b <= max_fit_beams:
        return torch.arange(b)
    return torch.unique(torch.linspace(0, b - 1, max_fit_beams).round().long())


def _check_at_bounds(model: GBPModel, where: str) -> None:
    """Raise :class:`GBPFitError` when a fitted value sits at its physical bound."""
    hp = model.hyperparameters()
    for k in HYPERPARAMETERS:
        lo, hi = model._bounds[k]
        x = hp[k]
        if k == "noise_mean":  # a log-variance: distances in nats
            near_lo, near_hi = x - lo < 0.01, hi - x < 0.01
        else:
            near_lo, near_hi = math.log(x / lo) < 0.01, math.log(hi / x) < 0.01
        if near_lo or near_hi:
            raise GBPFitError(
                f"fit_gbp ({where}): {k} = {x:.4g} ended at its physical bound "
                f"{'lower' if near_lo else 'upper'} ({lo:.4g}, {hi:.4g}); the training casts do not determine it "
                f"(too few poses, casts that are mostly max range or pass through unknown space, or a sigma_x "
                f"that makes the local scans identical). Values: {hp}")


def fit_gbp(
    grid: Optional[OccupancyGrid],
    caster: RayCaster,
    angles: Optional[Tensor] = None,
    num_poses: int = 20,
    samples: int = 16,
    sigma_x: Sequence[float] = DEFAULT_SIGMA_X,
    generator: Optional[torch.Generator] = None,
    scans: Optional[LaserScan] = None,
    poses: Optional[Tensor] = None,
    clearance: float = 0.3,
    iterations: int = 4,
    tol: float = 1e-4,
    max_iter: int = 60,
    noise_targets: str = "mlhgp",
    refine: bool = True,
    refine_gp: bool = False,
    learn_outliers: bool = True,
    variance_floor: float = 1e-4,
    distance: str = "unwrapped",
    nu: float = 2.5,
    range_max: Optional[float] = None,
    dtype: torch.dtype = torch.float64,
    sensor_offset: Optional[Sequence[float]] = None,
    max_fit_beams: int = 181,
    max_refine_scans: int = 200,
    priors: Optional[Mapping[str, Any]] = None,
    history: Optional[list] = None,
    **model_kwargs: Any,
) -> GBPModel:
    """Fit a :class:`GBPModel` for a map (see the module docstring for the scheme).

    Args:
        grid: the map to draw ``num_poses`` random free poses from (unused if ``poses`` given).
        caster: the map's ray caster (also the returned model's caster).
        angles: ``(B,)`` beam angles (radians; the scans' angles when ``scans`` is given).
        num_poses: ``N`` random free poses (keep 10-30 on 2 CPU cores).
        samples: ``S`` casts per pose (also the returned model's ``samples``).
        sigma_x: pose-sample std ``(m, m, rad)`` (also the model's).
        generator: randomness of the poses and offsets.
        scans: optional real scans ``(N, B)`` at ``poses``: they set the outlier rate (EM,
            ``learn_outliers``) and, with ``refine``, refine the hyper-parameters.
        poses: ``(N, 3)`` training poses (default: random free poses of ``grid``).
        clearance: distance of random poses from obstacles (m).
        iterations: maximum alternations of the heteroscedastic scheme.
        tol: stop when the full-data marginal log-likelihood per point improves less than this.
        max_iter: L-BFGS iterations per GP fit.
        noise_targets: ``"mlhgp"`` (closed-form most-likely-heteroscedastic targets) or
            ``"replicate"`` (the run-time empirical log-variances).
        refine: refine the range offset on the real scans (robust objective).
        refine_gp: also refine the six GP hyper-parameters on the real scans, under priors
            centred at the values of the fit on simulated casts (log-normal, 0.5 e-folds; or
            ``priors``). Off by default: the likelihood of real scans at their *true* poses
            always prefers noise levels below the pose-sampling spread that ``sigma_x`` puts into
            the model (on the Intel log it drove the noise mean to its lower bound), which a
            filter whose particles are not at the true pose pays for.
        learn_outliers: learn ``outlier_probability`` from the real scans by EM (needs ``scans``;
            without scans the model keeps ``model_kwargs.get("outlier_probability", 0)``).
        variance_floor, distance, nu, dtype, sensor_offset, model_kwargs: passed to the model.
        range_max: clamp of the casts (default: the scans' or the caster's max range).
        max_fit_beams: at most this many evenly spaced beams in the GP fit.
        max_refine_scans: at most this many (evenly spaced) real scans in EM and refinement.
        priors: priors by hyper-parameter name for ``refine_gp`` (default: centred at the
            simulated fit; :func:`~gbptorch.models.gbp.default_priors` are generic ones).
        history: if a list, one dict per step (objective, values) is appended.

    Returns:
        The fitted :class:`GBPModel` in ``eval`` mode, with ``fitted_for`` recording the map,
        the sensor and the training data.
    """
    if scans is not None:
        if poses is None:
            raise ValueError("fit_gbp: real scans need their poses (poses=(N, 3))")
        if scans.ranges.dim() != 2 or scans.ranges.shape[0] != poses.shape[0]:
            raise ValueError(f"fit_gbp: scans.ranges must be (N, B) with one scan per pose, got "
                             f"{tuple(scans.ranges.shape)} for poses {tuple(poses.shape)}")
        angles = scans.angles
        if range_max is None:
            range_max = scans.range_max
    if angles is None:
        raise ValueError("fit_gbp: give the beam angles (angles=(B,)) or real scans")
    if poses is None:
        if grid is None:
            raise ValueError("fit_gbp: need a grid to sample training poses from, or poses=")
        poses = grid.sample_free_poses(num_poses, generator=generator, clearance=clearance)
    poses = torch.as_tensor(poses)
    if poses.dim() != 2 or poses.shape[-1] != 3 or not bool(torch.isfinite(poses).all()):
        raise ValueError(f"fit_gbp: poses must be finite (N, 3), got {tuple(poses.shape)}")
    if angles.dim() != 1 or angles.numel() < 2:
        raise ValueError(f"fit_gbp: angles must be (B,) with B >= 2, got {tuple(angles.shape)}")
    s = int(samples)
    if s < 2:
        raise ValueError("fit_gbp: need samples >= 2 to estimate replicate variances")
    if range_max is None:
        range_max = caster.range_max
    top = min(float(range_max), caster.range_max)
    model = GBPModel(caster, variance_floor=variance_floor, sigma_x=sigma_x, samples=s, distance=distance, nu=nu,
                     dtype=dtype, sensor_offset=sensor_offset, **model_kwargs)

    sub = _fit_beams(angles, int(max_fit_beams))
    fit_angles = angles[sub]
    ranges = simulate_replicates(caster, poses.to(torch.float32 if poses.dtype == torch.float32 else poses.dtype),
                                 fit_angles, s, sigma_x, generator, range_max, sensor_offset, torch.float64)
    at_max = float((ranges >= top - 1e-6).double().mean())
    if at_max > 0.9:
        raise GBPFitError(f"fit_gbp: {100 * at_max:.0f} % of the training casts are max range ({top} m): the map "
                          f"around the training poses is open or unknown; use poses inside the mapped area or a "
                          f"caster that stops at unknown cells")
    mlhgp = MostLikelyHeteroscedasticGP(model.range_kernel, model.noise_kernel, max_iter=max(1, int(iterations)),
                                        tol=tol, max_steps=max_iter)
    model.train()
    try:
        records = mlhgp.fit_replicates(fit_angles.to(torch.float64), ranges, model.noise_mean_module,
                                       model.noise_likelihood, noise_targets=noise_targets, floor=variance_floor)
    except FloatingPointError as exc:
        raise GBPFitError(f"fit_gbp: the GP fit broke down ({exc}) on {poses.shape[0]} poses x {s} casts x "
                          f"{fit_angles.numel()} beams; check the casts (NaN, all equal) and the variance floor "
                          f"({variance_floor})") from None
    finally:
        model.eval()
    model._cache.clear()
    if history is not None:
        history.extend(dict(step=r.step, objective=r.objective, accepted=r.accepted, **r.values) for r in records)
    _check_at_bounds(model, "GP fit on simulated casts")

    if scans is not None:
        if refine and refine_gp:
            model = _with_priors(model, priors)
        idx = _fit_beams(torch.arange(scans.ranges.shape[0]), int(max_refine_scans))
        sc, ps = scans[idx], poses[idx]
        for rnd in range(2 if refine else 1):
            if learn_outliers:
                fit_outlier_probability(model, sc, ps, history=history)
            if refine:
                _refine_on_scans(model, sc, ps, history, max_iter, gp=refine_gp)
        model.eval()
        _check_at_bounds(model, "refinement on real scans")
    model.fitted_for = {
        "map": caster.grid.fingerprint(), "map_name": caster.grid.name, "range_max": top,
        "num_beams": int(angles.numel()), "angle_min": float(angles.min()), "angle_max": float(angles.max()),
        "training_poses": int(poses.shape[0]), "samples": s, "real_scans": 0 if scans is None else int(len(scans)),
        "refined": bool(scans is not None and refine),
    }
    return model


def fit_outlier_probability(model: GBPModel, scans: LaserScan, poses: Tensor, iterations: int = 50,
                            tol: float = 1e-5, initial: Optional[float] = None,
                            bounds: tuple[float, float] = (1e-4, 0.5), history: Optional[list] = None) -> float:
    """Learn the model's ``outlier_probability`` from real ``scans (N, B)`` at known ``poses (N, 3)``
    by EM, in place; returns it.

    E step: the posterior outlier probability of every scored reading under the current rate
    (:meth:`GBPModel.outlier_responsibilities`); M step: the rate is their mean over all scored
    readings. Starts from ``initial`` (default: the model's rate, or 0.05 if it is 0), stops
    when the rate changes by less than ``tol``; the rate is kept within ``bounds``."""
    if scans.ranges.dim() != 2 or scans.ranges.shape[0] != poses.shape[0]:
        raise ValueError(f"fit_outlier_probability: need one scan per pose, got ranges {tuple(scans.ranges.shape)} "
                         f"and poses {tuple(poses.shape)}")
    lo, hi = bounds
    eps = float(initial if initial is not None else (model.outlier_probability or 0.05))
    eps = min(max(eps, lo), hi)
    n_scored = float(model.scored_beams(scans).sum())
    if n_scored == 0:
        raise ValueError("fit_outlier_probability: the scans have no scored beam")
    with torch.no_grad():
        for it in range(int(iterations)):
            model.set_hyperparameters(outlier_probability=eps)
            resp = model.outlier_responsibilities(scans, poses)
            new = min(max(float(resp.sum()) / n_scored, lo), hi)
            done = abs(new - eps) < tol
            eps = new
            if done:
                break
    model.set_hyperparameters(outlier_probability=eps)
    if history is not None:
        history.append(dict(step="outlier EM", outlier_probability=eps, iterations=it + 1))
    return eps


def _with_priors(model: GBPModel, priors: Optional[Mapping[str, Any]]) -> GBPModel:
    """A copy of ``model`` with priors on its GP hyper-parameters: ``priors``, or log-normal
    (normal for the noise mean) priors centred at its current values, 0.5 e-folds wide."""
    import gpytorch

    hp = model.hyperparameters()
    if priors is None:
        priors = {k: (gpytorch.priors.NormalPrior(hp[k], 0.5) if k == "noise_mean"
                      else gpytorch.priors.LogNormalPrior(math.log(hp[k]), 0.5)) for k in HYPERPARAMETERS}
    cfg = model.config
    cfg.pop("moment_table", None)
    new = GBPModel(model.caster, priors=priors, moment_table=model._table if model._table is not None
                   else (model._table_kwargs or None), **cfg, **hp)
    new.load_state_dict(model.state_dict())
    return new


def _refine_on_scans(model: GBPModel, scans: LaserScan, poses: Tensor, history, max_iter: int,
                     gp: bool = False) -> None:
    """Maximise ``sum_n log p(z_n | x_n) (+ log prior)`` over the range offset (and, with
    ``gp``, the GP modules' raw parameters; the casts fixed: the model's own seeded offsets, or
    its moment table). Undone when it does not improve the objective or breaks down."""
    from gbptorch.gp.heteroscedastic import _lbfgs

    with torch.no_grad():
        index, mask = model._split_scan(scans)
        angles = scans.angles if index is None else scans.angles[index]
        if model.moments == "table":
            rbar, var = model._table_moments(scans, poses, angles)
            s = model.samples
        else:
            from gbptorch.models.gbp import _replicate_mean_var

            ranges = model.cast_samples(model.sample_poses(poses), angles, scans.range_max)
            rbar, var = _replicate_mean_var(ranges)
            s = ranges.shape[-2]
    n_scored = float(model.scored_beams(scans).sum())
    if n_scored == 0:
        return
    params = [model.range_offset]
    if gp:
        params += [p for m in model.gp_modules().values() for p in m.parameters()]
    start = copy.deepcopy({k: m.state_dict() for k, m in model.gp_modules().items()})
    start_offset = float(model.range_offset.detach())

    def objective() -> Tensor:
        ll = model._score(scans, rbar, var, s, index, mask).sum()
        return -(ll + (model.log_prior() if gp else 0.0)) / n_scored

    model.train()
    try:
        with torch.no_grad():
            before = float(objective())
        after = _lbfgs(params, objective, max_iter)
        why = None if after < before else "no improvement"
    except (FloatingPointError, RuntimeError, ValueError) as exc:
        after, why = math.nan, f"broke down: {exc}"
    finally:
        model.eval()
    if why is not None:
        for k, m in model.gp_modules().items():
            m.load_state_dict(start[k])
        with torch.no_grad():
            model.range_offset.fill_(start_offset)
    model._cache.clear()
    if history is not None:
        history.append(dict(step="refine on scans", objective=-after if why is None else -before,
                            objective_before=-before, undone=why, **model.hyperparameters()))
