r"""Learning a GBP: the GP hyper-parameters from the map, the per-log settings from scans.

:func:`fit_gbp` fits the hyper-parameter modules (:class:`~gbptorch.models.gbp.hyper.GBPHyperparameters`)
of a model, in place, on the data a local GBP sees at run time: ``N`` poses (random free poses
of the map, or given ones), around each ``S`` poses ``x_s ~ N(x, diag(sigma_x^2))`` ray-cast at
the beam angles, ``R (N, S, B)``: ``N`` independent GPs sharing the hyper-parameters, fitted by
the "most likely heteroscedastic GP" (Kersting, Plagemann, Pfaff, Burgard, ICML 2007) in exact
replicate form (:meth:`gbptorch.gp.heteroscedastic.MostLikelyHeteroscedasticGP.fit_replicates`).

:func:`calibrate` learns what differs from robot to robot and log to log from real scans at known
or estimated poses (the first scans of a run at the filter's own estimates, or scans with a
reference pose), in place:

* the outlier rate ``eps`` by EM (:func:`fit_outlier_probability`: E step the posterior outlier
  probability of every reading under the scored model, M step their mean);
* the range offset ``b`` (readings minus casts: half a cell on maps built from scans) by maximum
  likelihood of the scans under the model itself (:func:`fit_range_offset`), alternated with the EM.

The learned values are written to ``model.learned`` (with the data they came from); a value that
does not converge or ends at a bound raises :class:`GBPFitError` naming the setting and the data.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Optional, Sequence

import torch
from linear_operator.utils.errors import NotPSDError
from torch import Tensor

from gbptorch.gp.batched import NotPositiveDefiniteError
from gbptorch.gp.heteroscedastic import MostLikelyHeteroscedasticGP, lbfgs
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.models.gbp.hyper import GP_HYPERPARAMETERS
from gbptorch.models.gbp.moments import CastMoments
from gbptorch.scans import LaserScan
from gbptorch.validation import integer

__all__ = ["GBPFitError", "fit_gbp", "fit_outlier_probability", "fit_range_offset", "calibrate"]


class GBPFitError(RuntimeError):
    """A GBP fit that cannot give a usable model; the message says which setting and why."""


def _fit_beams(n: int, most: int) -> Tensor:
    if n <= most:
        return torch.arange(n)
    return torch.unique(torch.linspace(0, n - 1, most).round().long())


def _check_at_bounds(model, where: str) -> None:
    hp = model.hyper.as_dict()
    for k in GP_HYPERPARAMETERS:
        lo, hi = model.hyper.bounds[k]
        x = hp[k]
        near_lo, near_hi = ((x - lo < 0.01, hi - x < 0.01) if k == "noise_mean" else
                            (math.log(x / lo) < 0.01, math.log(hi / x) < 0.01))
        if near_lo or near_hi:
            raise GBPFitError(
                f"fit_gbp ({where}): {k} = {x:.4g} ended at its physical bound {'lower' if near_lo else 'upper'} "
                f"({lo:.4g}, {hi:.4g}); the training casts do not determine it (too few poses, casts that are mostly "
                f"max range or pass through unknown space, or a sigma_x that makes the local scans identical). "
                f"Values: {hp}")


def fit_gbp(model, angles: Tensor, poses: Optional[Tensor] = None, grid: Optional[OccupancyGrid] = None,
            num_poses: int = 20, samples: int = 16, generator: Optional[torch.Generator] = None,
            clearance: float = 0.3, iterations: int = 4, tol: float = 1e-4, max_iter: int = 60,
            noise_targets: str = "mlhgp", max_fit_beams: int = 181, history: Optional[list] = None):
    """Fit ``model``'s GP hyper-parameters to casts around poses of its map, in place; returns it.

    Args:
        model: a :class:`~gbptorch.models.gbp.GBPModel` (its caster, ``sigma_x``, sensor offset).
        angles: ``(B,)`` beam angles (radians); at most ``max_fit_beams`` evenly spaced ones are used.
        poses: ``(N, 3)`` robot poses to cast around (default: ``num_poses`` random free poses of
            ``grid``, default the caster's map, ``clearance`` m from obstacles).
        samples: ``S`` casts per pose (independent offsets, ``S >= 2``).
        generator: randomness of the poses and offsets.
        iterations, tol, max_iter, noise_targets: of the heteroscedastic scheme (rounds, stop
            tolerance per point, L-BFGS iterations per GP fit, ``"mlhgp"`` or ``"replicate"``).
        history: if a list, one dict per step is appended.

    Raises:
        GBPFitError: the casts are nearly all max range, the marginal likelihood broke down, or a
            value ended at its physical bound.
    """
    grid = model.caster.grid if grid is None else grid
    if angles.dim() != 1 or angles.numel() < 2:
        raise ValueError(f"fit_gbp: angles must be (B,) with B >= 2, got {tuple(angles.shape)}")
    s = integer(samples, "fit_gbp samples", low=2)
    if poses is None:
        poses = grid.sample_free_poses(integer(num_poses, "num_poses", low=1), generator=generator, clearance=clearance)
    poses = torch.as_tensor(poses)
    if poses.dim() != 2 or poses.shape[-1] != 3 or not bool(torch.isfinite(poses).all()):
        raise ValueError(f"fit_gbp: poses must be finite (N, 3), got {tuple(poses.shape)}")
    fit_angles = angles[_fit_beams(angles.numel(), int(max_fit_beams))]
    src = CastMoments(model.caster, model.sigma_x, samples=s, antithetic=False, common_random_numbers=False)
    sensor = model.sensor_poses(poses.to(torch.float32 if poses.dtype != torch.float64 else poses.dtype))
    xs = src.sample_poses(sensor, generator)
    top = model.caster.range_max
    ranges = model.caster.cast(xs.reshape(-1, 3), fit_angles.to(xs.dtype)).reshape(*xs.shape[:2], -1)
    ranges = ranges.to(torch.float64).clamp(max=top)
    at_max = float((ranges >= top - 1e-6).double().mean())
    if at_max > 0.9:
        raise GBPFitError(f"fit_gbp: {100 * at_max:.0f} % of the training casts are max range ({top} m): the map "
                          f"around the training poses is open or unknown; use poses inside the mapped area or a "
                          f"caster that stops at unknown cells")
    hyper = model.hyper
    floor = float(hyper.variance_floor)
    mlhgp = MostLikelyHeteroscedasticGP(hyper.range_kernel, hyper.noise_kernel, max_iter=max(1, int(iterations)),
                                        tol=tol, max_steps=max_iter)
    hyper.train()
    try:
        records = mlhgp.fit_replicates(fit_angles.to(torch.float64), ranges, hyper.noise_mean_module,
                                       hyper.noise_likelihood, noise_targets=noise_targets, floor=floor)
    except (FloatingPointError, NotPSDError, NotPositiveDefiniteError) as exc:
        raise GBPFitError(f"fit_gbp: the GP fit broke down ({exc}) on {poses.shape[0]} poses x {s} casts x "
                          f"{fit_angles.numel()} beams; check the casts (NaN, all equal) and the variance floor "
                          f"({floor})") from None
    finally:
        hyper.eval()
    if history is not None:
        history.extend(dict(step=r.step, objective=r.objective, accepted=r.accepted, **r.values) for r in records)
    _check_at_bounds(model, "GP fit on simulated casts")
    model.fitted_for = {"map": grid.fingerprint(), "map_name": grid.name, "range_max": top,
                        "num_beams": int(angles.numel()), "angle_min": float(angles.min()),
                        "angle_max": float(angles.max()), "training_poses": int(poses.shape[0]), "samples": s}
    return model


def _check_scans(scans: LaserScan, poses: Tensor, what: str) -> None:
    if scans.ranges.dim() != 2 or scans.ranges.shape[0] != poses.shape[0]:
        raise ValueError(f"{what}: need one scan per pose, got ranges {tuple(scans.ranges.shape)} and poses "
                         f"{tuple(poses.shape)}")


def fit_outlier_probability(model, scans: LaserScan, poses: Tensor, iterations: int = 50, tol: float = 1e-5,
                            bounds: tuple[float, float] = (1e-4, 0.5), history: Optional[list] = None,
                            source: str = "the scans") -> float:
    """Learn ``model``'s outlier rate from ``scans (N, B)`` at ``poses (N, 3)`` by EM, in place.

    Starts from the model's rate (0.05 if it is 0), stops when it changes by less than ``tol``.
    Raises :class:`GBPFitError` when it does not converge in ``iterations`` or ends at a bound."""
    _check_scans(scans, poses, "fit_outlier_probability")
    lo, hi = bounds
    n_scored = float(model.scored_beams(scans).sum())
    if n_scored == 0:
        raise GBPFitError(f"fit_outlier_probability: {source} have no scored beam")
    eps = min(max(model.outlier_probability or 0.05, lo), hi)
    converged = False
    with torch.no_grad():
        for it in range(int(iterations)):
            model.outliers.probability = eps
            new = min(max(float(model.outlier_responsibilities(scans, poses).sum()) / n_scored, lo), hi)
            converged = abs(new - eps) < tol
            eps = new
            if converged:
                break
    model.outliers.probability = eps
    if not converged:
        raise GBPFitError(f"outlier_probability did not converge on {source} in {iterations} EM iterations "
                          f"(last value {eps:.4g})")
    if eps <= lo * 1.001 or eps >= hi * 0.999:
        raise GBPFitError(f"outlier_probability ended at its bound {eps:.4g} (bounds {bounds}) on {source}: the "
                          f"scans and poses do not fit the map")
    if history is not None:
        history.append(dict(step="outlier EM", outlier_probability=eps, iterations=it + 1))
    return eps


def fit_range_offset(model, scans: LaserScan, poses: Tensor, max_iter: int = 60, history: Optional[list] = None,
                     source: str = "the scans") -> float:
    """Maximise ``sum_n log p(z_n | x_n)`` over the model's range offset (the moments fixed), in
    place; an optimisation that does not improve the objective is undone. Returns the offset."""
    _check_scans(scans, poses, "fit_range_offset")
    with torch.no_grad():
        moments = model.moments(scans, poses)
    n_scored = float(model.scored_beams(scans).sum())
    if n_scored == 0:
        raise GBPFitError(f"range_offset: {source} have no scored beam")
    start = float(model.hyper.range_offset.detach())

    def objective() -> Tensor:
        return -model.score_moments(scans, moments, tempered=False).sum() / n_scored

    model.hyper.train()
    try:
        with torch.no_grad():
            before = float(objective())
        after = lbfgs([model.hyper.range_offset], objective, max_iter, what="the range offset")
        why = None if after <= before else "no improvement"
    except (FloatingPointError, NotPSDError, NotPositiveDefiniteError) as exc:
        after, why = math.nan, f"broke down: {exc}"
    finally:
        model.hyper.eval()
    offset = float(model.hyper.range_offset.detach())
    if why is not None or not abs(offset) < 0.999:
        model.hyper.set(range_offset=start)
        if why is None:
            raise GBPFitError(f"range_offset ran to {offset:.3g} m on {source}: the scans do not fit the map")
    model.hyper.clear_cache()
    if history is not None:
        history.append(dict(step="range offset", objective=-(before if why else after), undone=why,
                            range_offset=float(model.hyper.range_offset.detach())))
    return float(model.hyper.range_offset.detach())


def calibrate(model, scans: LaserScan, poses: Tensor, source: str = "the scans", rounds: int = 2,
              history: Optional[list] = None) -> dict[str, Any]:
    """Learn the per-log settings of ``model`` from ``scans (N, B)`` at ``poses (N, 3)``, in place:
    ``rounds`` alternations of the outlier rate (EM) and the range offset, then the rate once more
    (module docstring). Returns (and stores in ``model.learned``) the learned values with the
    number of scans and ``source``, the name of the data in messages and records.

    Raises :class:`GBPFitError` naming the setting and ``source`` when a value does not converge."""
    _check_scans(scans, poses, "calibrate")
    poses = torch.as_tensor(poses)
    for _ in range(int(rounds)):
        fit_outlier_probability(model, scans, poses, history=history, source=source)
        fit_range_offset(model, scans, poses, history=history, source=source)
    fit_outlier_probability(model, scans, poses, history=history, source=source)
    learned = dict(outlier_probability=model.outlier_probability,
                   range_offset=float(model.hyper.range_offset.detach()),
                   effective_beams=model.effective_beams, scans=int(poses.shape[0]), source=source,
                   scored_beams_per_scan=float(model.scored_beams(scans).sum(-1).double().mean()))
    model.learned = copy.deepcopy(learned)
    return learned
