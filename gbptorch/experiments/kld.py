r"""``experiment=kld``: KL-divergence of the pose posterior on a 3-D cell grid (paper Fig. 6).

Setting:
    A grid of cells ``X_i`` (``cell_size`` m x ``cell_size`` m x ``360 / heading_bins`` deg) over
    ``bounds = [xmin, xmax, ymin, ymax]`` of the map (``null``: the whole map). A cell belongs to
    the state space when at least ``min_free_fraction`` of ``oversample * samples`` uniform
    candidate poses in it are free. ``X_i`` is the *free* part of the cell (a robot cannot stand
    inside a table).

    For each true cell ``j`` (``num_true_cells`` of them, a seeded subset; ``null``: all) ``m =
    test_scans`` poses are drawn uniformly in the free part of ``X_j`` and their scans simulated
    with the sensor's noise (``conf/sensor``). Every model scores every scan against every cell
    with its region log-likelihood ``log p(z | X_i)`` from the same ``S = region_samples`` poses
    uniform in the free part of the cell (the region budget, the same for every model):

    * point models: ``log (1/S) sum_s p(z | x_s)`` (:meth:`MeasurementModel.region_log_likelihood`
      on the cell's poses; the beam model from the poses' casts);
    * the GBP: its local model of the cell built from the ``S`` casts
      (:meth:`GBPModel.region_log_likelihood_from_casts`: the casts' moments with ``S``
      replicates, the outlier mixture, the tempering). ``gbp_untempered`` (``untempered=true``)
      is the same local model without the tempering, i.e. the normalised density;
    * ``oracle_gaussian`` (``oracle=true``, in a study with a GBP): independent beams, each
      ``N(mean, var + sigma_hit^2)`` of the cell's ``S`` casts (``sigma_hit`` the simulator's),
      mixed with the GBP's default outlier term (5 % uniform on ``[0, range_max]``): the
      moment-matched Gaussian that any Gaussian region model approximates;
    * uniform: a constant.

    ``region_samples`` may be a list (e.g. ``[128, 16]``): the first budget gives the units
    ``<model>/<beams>``, each other ``S`` the units ``<model>/<beams>/S<S>``, scored on the first
    ``S`` of the same poses (nested, so the budgets differ only in ``S``).

    The cell scores aggregate the ``m`` scans (``aggregation``):

        product: L_i = sum_m log p(z_m | X_i)   (the scans' likelihoods multiplied, the default)
        sum:     L_i = log sum_m p(z_m | X_i)   (the likelihoods summed)

    ``q_i = exp(L_i) / sum_k exp(L_k)``. The ground truth is binary with a tiny value ``epsilon``
    added to every other cell and normalised, ``p_j = 1 / (1 + (C - 1) eps)``, ``p_i = eps / (1 +
    (C - 1) eps)``; the reported number (``direction``) is ``KL(p || q)`` (``truth_model``, the
    default) or ``KL(q || p)`` (``model_truth``), averaged over the true cells (mean, std and a
    95 % Student-t interval). The paper writes that the tiny value "did not have a notable
    influence", which holds for ``KL(p || q)`` (``-log q_j`` as ``eps -> 0``) and not for
    ``KL(q || p)``, where ``-log eps`` weighs every cell the model gives mass; and "sum up" then
    reads as summed log-likelihoods: ``truth_model/product`` is the default, the literal
    ``model_truth/sum`` is stored beside it. Every direction x aggregation variant is stored per
    unit (``variants``), and every variant at each ``epsilon_sensitivity`` value
    (``epsilon_sensitivity``; ``kld_epsilon.csv``). For the uniform model ``KL(p || u) = log C -
    H(p)`` (``results["uniform_kld_exact"]``).

    Per unit, ``one_scan`` says how much one scan decides the summed-likelihood score: ``decided``
    is the share of true cells whose winning cell under summed likelihoods is the best cell of the
    single most likely test scan, ``top_scan_weight_median`` the median share of the winner's
    summed likelihood that this one scan gives, and ``product_margin_median`` the median of
    ``L_true - L_winner`` under multiplied likelihoods (positive: the scans together prefer the
    true cell to the summed-likelihood winner).

Speed: the cells' poses, and so their ray casts, do not depend on the test scan: they are drawn
once (common random numbers for every model, scan and beam count), cast once at the union of all
beam angles (``canonical_angles``: 31 and 61 beams are subsets of 181) and kept in ``casts_*.pt``
in the run folder. The scoring runs in chunks of cells; the beam model's cast terms, and the
GBP's and the oracle's moments, are computed once per cell and beam count, not once per scan.
``cast_seconds`` (results.json) and each unit's ``seconds`` give the cost.

Incremental: ``results.json`` is rewritten after each (model, beam count) unit; rerunning with
the same ``hydra.run.dir`` and settings skips the units already there (adding beam counts,
models or region budgets to the lists computes only the new units).

Command lines::

    # default: office, x in [0, 10], y in [0, 8] (two rooms + corridor), 0.5 m x 0.5 m x 45 deg,
    # 20 true cells x 5 scans, 31/61/181 beams, uniform/beam/likelihood_field/gbp (+ gbp_untempered,
    # oracle_gaussian), 128 poses per cell
    python train_eval.py experiment=kld threads=1
    # the cluttered lab (10 m x 8 m, the whole map), 100 true cells, the budgets 128 and 16
    python train_eval.py experiment=kld threads=1 map=cluttered experiment.num_true_cells=100 \
        'experiment.region_samples=[128,16]'
    # the paper's formula read literally as the headline number
    python train_eval.py experiment=kld experiment.direction=model_truth experiment.aggregation=sum
    # a Hydra sweep, one job per model and sensor (beam count from the sensor)
    python train_eval.py -m experiment=kld experiment.models=null experiment.num_beams=null \
        model=beam,likelihood_field,gbp sensor=laser_31,laser_61,laser_181

Outputs: ``results.json`` (settings, cells, one unit per model / beam count / budget with the
KL-D per true cell), ``kld.csv`` (one row per unit), ``kld_epsilon.csv`` (every variant at every
epsilon), ``kld.png`` (KL-D vs beams per model at the first budget, 95 % CI) and ``kld_grid.png``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import statistics
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import torch

from gbptorch.experiments.configs import KLDConfig, experiment
from gbptorch.experiments.common import (
    ResultsStore, build_model, build_sensor, check_device, check_float, check_floats, check_int,
    check_ints, make_generator, mean_ci, model_configs, model_signature, run_signature, write_csv,
)
from gbptorch.geometry import wrap_angle
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.models.base import scan_beams
from gbptorch.plotting import plot_curves, save_figure
from gbptorch.scans import LaserScan
from gbptorch.sensor import canonical_angles

__all__ = ["run", "CellGrid", "make_cells", "cast_cells", "region_scores", "gbp_region_scores",
           "beam_region_scores", "oracle_region_scores", "region_budgets", "one_scan_stats", "kl_binary",
           "uniform_kld", "aggregate", "binary_truth", "posterior_image", "kld_variants", "kld_by_epsilon",
           "DIRECTIONS", "AGGREGATIONS", "REGIONS", "ORACLE", "ORACLE_OUTLIER_PROBABILITY", "UNTEMPERED_SUFFIX"]

log = logging.getLogger("gbptorch")

ORACLE = "oracle_gaussian"
ORACLE_OUTLIER_PROBABILITY = 0.05  # the GBP's default outlier_probability
UNTEMPERED_SUFFIX = "_untempered"
_CHUNK_ELEMENTS = 1 << 18  # (cells x poses x beams) per scoring chunk: cache sized


# ------------------------------------------------------------------------------ cells
class CellGrid:
    """The kept cells: ``centres (C, 3)``, ``extent (3,)`` and ``sample_poses (C, S, 3)`` (the
    region poses: a budget ``S' <= S`` uses the first ``S'`` of each cell)."""

    def __init__(self, centres, extent, sample_poses, free_fraction, shape):
        self.centres, self.extent, self.sample_poses = centres, extent, sample_poses
        self.free_fraction, self.shape = free_fraction, shape

    @property
    def num_cells(self) -> int:
        return int(self.centres.shape[0])


def _free_mask(grid: OccupancyGrid, xy: torch.Tensor, clearance: float) -> torch.Tensor:
    ok = grid.state_at(xy, off_map=CellState.UNKNOWN) == CellState.FREE
    if clearance > 0:
        row, col = grid.world_to_cell(xy)
        inb = grid.in_bounds(row, col)
        d = grid.distance_field[row.clamp(0, grid.shape[0] - 1), col.clamp(0, grid.shape[1] - 1)]
        ok = ok & inb & (d > clearance)
    return ok


def _uniform_in_cells(centres: torch.Tensor, extent: torch.Tensor, n: int, gen) -> torch.Tensor:
    u = torch.rand(centres.shape[0], n, 3, generator=gen, dtype=torch.float64) - 0.5
    out = centres.to(torch.float64)[:, None, :] + u * extent.to(torch.float64)
    return torch.cat([out[..., :2], wrap_angle(out[..., 2:])], -1)


def _pick_free(cand: torch.Tensor, free: torch.Tensor, n: int) -> torch.Tensor:
    """The first ``n`` free candidates of each row (cycling if fewer; all candidates for a row
    without a free one): ``(C, K, 3) -> (C, n, 3)``."""
    order = torch.sort((~free).to(torch.int8), dim=1, stable=True).indices  # free first, in order
    count = free.sum(1)
    count = torch.where(count == 0, torch.full_like(count, cand.shape[1]), count)
    sel = order.gather(1, torch.arange(n)[None, :] % count[:, None])
    return cand.gather(1, sel[..., None].expand(-1, -1, cand.shape[2]))


def make_cells(grid: OccupancyGrid, bounds: Optional[Sequence[float]], cell_size: float, heading_bins: int,
               samples: int, generator: torch.Generator, oversample: int = 4, min_free_fraction: float = 0.25,
               clearance: float = 0.0, region_samples: Optional[int] = None,
               region_generator: Optional[torch.Generator] = None) -> CellGrid:
    """The state-space cells of ``bounds`` and their region poses (module docstring).

    ``samples * oversample`` uniform candidates per cell decide its free fraction; the region
    poses are the first ``region_samples`` (default ``samples``) free ones of a stream that
    continues those candidates with blocks of as many more from ``region_generator`` (while a
    cell has too few): the first ``S`` poses of a cell do not depend on the largest budget."""
    xmin, xmax, ymin, ymax = grid.world_bounds() if bounds is None else [float(v) for v in bounds]
    nx = max(1, int(math.floor((xmax - xmin) / cell_size + 1e-9)))
    ny = max(1, int(math.floor((ymax - ymin) / cell_size + 1e-9)))
    dth = 2 * math.pi / heading_bins
    xs = xmin + (torch.arange(nx, dtype=torch.float64) + 0.5) * cell_size
    ys = ymin + (torch.arange(ny, dtype=torch.float64) + 0.5) * cell_size
    ths = -math.pi + (torch.arange(heading_bins, dtype=torch.float64) + 0.5) * dth
    t, y, x = torch.meshgrid(ths, ys, xs, indexing="ij")
    centres = torch.stack([x, y, t], -1).reshape(-1, 3)
    extent = torch.tensor([cell_size, cell_size, dth], dtype=torch.float64)
    k0 = max(samples * oversample, 8)
    cand = _uniform_in_cells(centres, extent, k0, generator)
    free = _free_mask(grid, cand[..., :2].reshape(-1, 2).float(), clearance).reshape(cand.shape[:2]).cpu()
    frac = free.double().mean(1)
    keep = frac >= min_free_fraction
    if not bool(keep.any()):
        raise ValueError(f"kld: no cell of {bounds} has a free fraction >= {min_free_fraction}")
    n = samples if region_samples is None else int(region_samples)
    cands, frees = [cand[keep]], [free[keep]]
    count, blocks = frees[0].sum(1), 0
    max_blocks = 8 * math.ceil(n * max(oversample, 1) / k0)
    while region_generator is not None and int(count.min()) < n and blocks < max_blocks:
        extra = _uniform_in_cells(centres[keep], extent, k0, region_generator)
        f = _free_mask(grid, extra[..., :2].reshape(-1, 2).float(), clearance).reshape(extra.shape[:2]).cpu()
        cands.append(extra)
        frees.append(f)
        count, blocks = count + f.sum(1), blocks + 1
    poses = _pick_free(torch.cat(cands, 1), torch.cat(frees, 1), n)
    return CellGrid(centres[keep].float(), extent.float(), poses.float(), frac[keep], (heading_bins, ny, nx))


def cast_cells(caster, poses: torch.Tensor, angles: torch.Tensor, range_max: float, chunk: int = 16384) -> torch.Tensor:
    """Ray casts ``(C, S, B)`` of the cells' poses ``(C, S, 3)``, clamped to ``range_max``."""
    c, s, _ = poses.shape
    flat = poses.reshape(-1, 3)
    out = [caster.cast(flat[i:i + chunk], angles) for i in range(0, flat.shape[0], chunk)]
    return torch.cat(out).reshape(c, s, -1).clamp(max=range_max)


def region_budgets(region_samples: Any, samples: int) -> list[int]:
    """The region budgets ``S`` (poses per cell) of ``experiment.region_samples`` (an int, a list,
    or ``null``: ``samples``), in order and without repeats; the first is the headline budget."""
    values = check_ints("experiment.region_samples", samples if region_samples is None else region_samples)
    return list(dict.fromkeys(values))


# ------------------------------------------------------------------------------ scoring
def _cell_chunk(samples: int, beams: int, elements: int = _CHUNK_ELEMENTS) -> int:
    return max(1, elements // max(1, samples * beams))


def _scan_list(scans: LaserScan) -> list[LaserScan]:
    if scans.ranges.dim() == 1:
        return [scans]
    return [scans[t] for t in range(scans.ranges.shape[0])]


def _cast_moments(casts: torch.Tensor, top: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and (unbiased) variance ``(C, B)`` float64 over the ``S`` casts of each cell, the
    casts clamped at ``top`` (chunked: no float64 copy of all the casts)."""
    c, s, b = casts.shape
    mean = torch.empty(c, b, dtype=torch.float64, device=casts.device)
    var = torch.zeros(c, b, dtype=torch.float64, device=casts.device)
    k = _cell_chunk(s, b)
    for i in range(0, c, k):
        rr = casts[i:i + k].to(torch.float64).clamp(max=top)
        mean[i:i + k] = rr.mean(1)
        if s > 1:
            var[i:i + k] = rr.var(1, correction=1)
    return mean, var


def gbp_region_scores(model, scans: LaserScan, casts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The GBP's region log-likelihoods from the casts ``(C, S, B)`` of each cell: ``(untempered
    (T, C), power (T,))`` float64, so that :meth:`GBPModel.region_log_likelihood_from_casts` is
    ``untempered * power[:, None]``. The same local model (the casts' moments with ``S``
    replicates, the outlier mixture), with each cell's moments computed once for all the scans."""
    scans, casts = model.check_casts(scans, casts)
    c, s, b = casts.shape
    top = min(float(scans.range_max), float(model.caster.range_max))
    mean, var = _cast_moments(casts, top)
    rows, power = [], []
    for scan in _scan_list(scans):
        index, mask = model._split(scan)
        power.append(float(model.tempering.power(model.scored_beams(scan).sum())))
        if index is not None and index.numel() == 0:
            rows.append(torch.zeros(c, dtype=torch.float64, device=casts.device))
            continue
        m, v = (mean, var) if index is None else (mean[:, index], var[:, index])
        k = model._chunk(m.shape[1], 1)
        rows.append(torch.cat([model._score(scan, [(m[i:i + k], v[i:i + k])], s, index, mask, temper=False)
                               for i in range(0, c, k)]).double())
    return torch.stack(rows), torch.tensor(power, dtype=torch.float64, device=casts.device)


def _beam_fast(model) -> bool:
    """The beam model's linear-space form applies: no max-range bin, and ``w_rand > 0`` (the
    density is at least ``w_rand / range_max``, so its log cannot underflow)."""
    return float(getattr(model, "max_bin", 0.0)) == 0.0 and float(model.log_weights[3]) > -math.inf


def beam_region_scores(model, scans: LaserScan, casts: torch.Tensor) -> torch.Tensor:
    """:meth:`BeamModel.region_log_likelihood_from_casts` ``(T, C)`` float64, with the terms of
    the mixture that depend only on a cast (the truncated Gaussian's and the short component's
    normalisers) computed once per cast for all the scans (``max_bin = 0`` and ``w_rand > 0``;
    otherwise the model's own method, in chunks of cells)."""
    from gbptorch.models.beam import _SHORT_FLOOR

    scans, casts = model.check_casts(scans, casts)
    c, s, b = casts.shape
    t_n = scans.ranges.shape[0]
    if not _beam_fast(model):
        k = _cell_chunk(s, b)
        return torch.cat([model.region_log_likelihood_from_casts(scans, casts[i:i + k]) for i in range(0, c, k)], 1)
    rm = float(scans.range_max if model.range_max is None else model.range_max)
    lw = model.log_weights.float()
    w = lw.exp()
    sigma, lam = float(model.sigma_hit), float(model.lambda_short)
    kk = 1.0 / (sigma * math.sqrt(2.0))
    hit_coef = float(2.0 * w[0] / (sigma * math.sqrt(2.0 * math.pi)))
    rand = float(w[3]) / rm
    per_scan = []  # (mask of the continuous beams, z * kk, w_short * lambda * exp(-lambda z), z, constant)
    for scan in _scan_list(scans):
        ranges, valid, is_max = scan_beams(scan, casts.float())
        ranges = ranges[0].clamp(max=rm)
        is_max = is_max[0] | (ranges >= rm)
        cont = valid[0] & ~is_max
        n_max = int((valid[0] & is_max).sum())
        const = n_max * float(lw[2]) if n_max else 0.0
        z = torch.where(cont, ranges, 0.0)
        per_scan.append((cont.float(), z * kk, float(w[1]) * lam * torch.exp(-lam * z), z, const, bool(cont.any())))
    out = torch.empty(t_n, c, dtype=torch.float64, device=casts.device)
    log_s = math.log(s)
    k = _cell_chunk(s, b)
    for i in range(0, c, k):
        zs = casts[i:i + k].float().clamp(0.0, rm)
        a_hit = (torch.erf(zs * kk) + torch.erf((rm - zs) * kk)).reciprocal_().mul_(hit_coef)
        top = zs.clamp(min=min(_SHORT_FLOOR, rm))
        b_short = torch.expm1(-lam * top).neg_().reciprocal_()
        u = zs * kk
        for t, (mask, zk, e_short, z, const, any_cont) in enumerate(per_scan):
            if not any_cont:
                out[t, i:i + k] = const  # every pose scores the same constant
                continue
            # exp(-d^2) clamped at exp(-80): no denormal floats (slow), and far below w_rand / range_max
            p = (zk - u).square_().neg_().clamp_(min=-80.0).exp_().mul_(a_hit)
            # the short component where z <= top: sign(top - z) + 1 clamped to 1 (a bool mask is slower)
            short = (top - z).sign_().add_(1.0).clamp_(max=1.0).mul_(b_short)
            p.addcmul_(short, e_short).add_(rand)
            ll = (p.log_() @ mask).double()  # (k, S): the sum over the continuous beams
            out[t, i:i + k] = torch.logsumexp(ll, 1) - log_s + const
    return out


def oracle_region_scores(scans: LaserScan, casts: torch.Tensor, sigma_hit: float,
                         outlier_probability: float = ORACLE_OUTLIER_PROBABILITY) -> torch.Tensor:
    """The "oracle Gaussian" ``(T, C)`` float64: each cell's ``S`` casts moment-matched per beam,
    ``log p(z | X) = sum_b log[(1 - eps) N(z_b; mean_b, var_b + sigma_hit^2) + eps / range_max]``
    over the valid beams (max-range readings as the value ``range_max``, the casts clamped there)."""
    from gbptorch.models.base import MeasurementModel

    scans, casts = MeasurementModel.check_casts(scans, casts)
    rm = float(scans.range_max)
    mean, var = _cast_moments(casts, rm)
    var = var + float(sigma_hit) ** 2
    inv = var.reciprocal().mul_(-0.5)
    coef = torch.rsqrt(2 * math.pi * var).mul_(1.0 - outlier_probability)
    rand = outlier_probability / rm
    rows = []
    for scan in _scan_list(scans):
        ranges, valid, _ = scan_beams(scan, mean)
        mask = valid[0].to(mean.dtype)
        z = torch.where(valid[0], ranges[0].clamp(max=rm), 0.0)
        p = (z - mean).square_().mul_(inv).exp_().mul_(coef).add_(rand)  # > 0: the outlier term
        rows.append(p.log_() @ mask)
    return torch.stack(rows)


def region_scores(model, scans: LaserScan, cells: CellGrid, casts: Optional[torch.Tensor] = None,
                  chunk: Optional[int] = None, samples: Optional[int] = None, tempered: bool = True) -> torch.Tensor:
    """``log p(z_t | X_c)`` ``(T, C)`` float64 for the scans ``ranges (T, B)`` and every cell,
    from the first ``samples`` (default all) region poses of each cell.

    ``casts (C, S, B)``: the cells' ray casts at ``scans.angles``, scored by models that score
    casts (``model.scores_casts``: beam, GBP, uniform; the GBP ``tempered`` or not); other models
    (the likelihood field) evaluate their point likelihood at the cells' poses, averaged in
    probability. ``chunk``: cells per chunk (default: cache sized)."""
    from gbptorch.models import BeamModel, GBPModel

    s = cells.sample_poses.shape[1] if samples is None else int(samples)
    if casts is not None and getattr(model, "scores_casts", False):
        casts = casts[:, :s]
        if isinstance(model, GBPModel):
            raw, power = gbp_region_scores(model, scans, casts)
            return raw * power[:, None] if tempered else raw
        if isinstance(model, BeamModel):
            return beam_region_scores(model, scans, casts)
        k = chunk or _cell_chunk(casts.shape[1], casts.shape[2])
        return torch.cat([model.region_log_likelihood_from_casts(scans, casts[i:i + k])
                          for i in range(0, casts.shape[0], k)], 1)
    poses = cells.sample_poses[:, :s]
    c = poses.shape[0]
    scan_list = _scan_list(scans)
    out = torch.empty(len(scan_list), c, dtype=torch.float64)
    k = chunk or _cell_chunk(s, scans.num_beams, 8 * _CHUNK_ELEMENTS)
    for i in range(0, c, k):
        flat = poses[i:i + k].reshape(-1, 3)
        for t, scan in enumerate(scan_list):
            ll = model.log_likelihood(scan, flat).double().reshape(-1, s)
            out[t, i:i + k] = torch.logsumexp(ll, 1) - math.log(s)
    return out


DIRECTIONS = ("model_truth", "truth_model")
AGGREGATIONS = ("sum", "product")
REGIONS = ("monte_carlo", "centre")
MAX_RANGE_READINGS = ("keep", "drop")


def aggregate(log_lik: torch.Tensor, how: str) -> torch.Tensor:
    """Cell scores ``L (C,)`` from the test scans' region log-likelihoods ``(m, C)``:
    ``"product"`` of the likelihoods, ``L_i = sum_m log p(z_m | X_i)`` (the scans as independent
    evidence: their log-likelihoods summed), or their ``"sum"``, ``L_i = log sum_m p(z_m | X_i)``
    (the likelihoods summed)."""
    if how == "sum":
        return torch.logsumexp(log_lik.double(), 0)
    if how == "product":
        return log_lik.double().sum(0)
    raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {how!r}")


def binary_truth(num_cells: int, true_index: int, epsilon: float) -> torch.Tensor:
    """``p (C,)``: 1 at the true cell, ``epsilon`` elsewhere, normalised."""
    z = 1.0 + (num_cells - 1) * epsilon
    p = torch.full((num_cells,), epsilon / z, dtype=torch.float64)
    p[true_index] = 1.0 / z
    return p


def kl_binary(log_lik: torch.Tensor, true_index: int, epsilon: float, direction: str = "model_truth"
              ) -> tuple[float, float]:
    """``(KL, -log q_true)`` for the cell scores ``(C,)``, ``q = softmax(scores)``, against the
    binary ground truth ``p`` (:func:`binary_truth`): ``direction="model_truth"`` is
    ``KL(q || p) = sum_i q_i log(q_i / p_i)`` (the paper's formula: it needs the tiny value
    ``epsilon > 0``), ``"truth_model"`` is ``KL(p || q) = sum_i p_i log(p_i / q_i)``."""
    lq = log_lik.double() - torch.logsumexp(log_lik.double(), 0)
    p = binary_truth(lq.numel(), true_index, epsilon)
    if direction == "truth_model":
        lp = torch.where(p > 0, torch.log(p), torch.zeros_like(p))
        terms = torch.where(p > 0, p * (lp - lq), torch.zeros_like(p))
    elif direction == "model_truth":
        if not epsilon > 0:
            raise ValueError("KL(model || truth) needs epsilon > 0 (the tiny value added to the empty cells)")
        q = lq.exp()
        terms = torch.where(q > 0, q * (lq - torch.log(p)), torch.zeros_like(q))
    else:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    return float(terms.sum()), float(-lq[true_index])


def uniform_kld(num_cells: int, epsilon: float, direction: str = "model_truth") -> float:
    """KL-D of the uniform model (``q_i = 1/C``) in closed form: ``KL(p || u) = log C - H(p)``,
    ``KL(u || p) = -log C - (1/C) sum_i log p_i``."""
    c = num_cells
    z = 1.0 + (c - 1) * epsilon
    if direction == "truth_model":
        h = math.log(z) - ((c - 1) * epsilon * math.log(epsilon) / z if epsilon > 0 else 0.0)
        return math.log(c) - h
    if direction == "model_truth":
        if not epsilon > 0:
            raise ValueError("KL(model || truth) needs epsilon > 0")
        return -math.log(c) + math.log(z) - (c - 1) / c * math.log(epsilon)
    raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")


def kld_variants(per_scan: torch.Tensor, true_idx: Sequence[int], epsilon: float) -> dict:
    """Every protocol variant from the scans' region log-likelihoods ``per_scan (J, m, C)`` (true
    cell ``k`` of ``J``, test scan, cell): ``{"<direction>/<aggregation>": (kl (J,), nlq (J,))}``."""
    out = {}
    for a in AGGREGATIONS:
        scores = [aggregate(per_scan[k], a) for k in range(per_scan.shape[0])]
        for d in DIRECTIONS:
            if d == "model_truth" and not epsilon > 0:
                continue
            pairs = [kl_binary(scores[k], j, epsilon, d) for k, j in enumerate(true_idx)]
            out[f"{d}/{a}"] = ([x for x, _ in pairs], [y for _, y in pairs])
    return out


def kld_by_epsilon(per_scan: torch.Tensor, true_idx: Sequence[int], epsilons: Sequence[float]) -> dict:
    """``{"<epsilon>": {"<direction>/<aggregation>": mean KL-D over the true cells}}`` for each
    ``epsilon`` (the keys as ``f"{epsilon:g}"``)."""
    return {f"{float(e):g}": {k: float(sum(v[0]) / len(v[0])) for k, v in kld_variants(per_scan, true_idx, e).items()}
            for e in epsilons}


def one_scan_stats(per_scan: torch.Tensor, true_idx: Sequence[int]) -> dict:
    """How much one scan decides the summed-likelihood score, from ``per_scan (J, m, C)``:

    * ``decided``: the share of true cells whose (unique) winning cell under summed likelihoods
      is the best cell of the single most likely test scan (the scan with the largest
      ``max_i log p(z_m | X_i)``);
    * ``top_scan_weight_median``: the median over true cells of the largest share one scan
      gives of the winner's summed likelihood;
    * ``product_margin_median``: the median of ``L_true - L_winner`` under multiplied
      likelihoods (positive: the scans together prefer the true cell to that winner)."""
    x = per_scan.double()
    j = x.shape[0]
    sums, prods = torch.logsumexp(x, 1), x.sum(1)  # (J, C)
    win = sums.argmax(1)
    rows = torch.arange(j)
    unique = (sums == sums[rows, win][:, None]).sum(1) == 1
    best_val, best_cell = x.max(2)  # (J, m)
    top = best_val.argmax(1)
    decided = (best_cell[rows, top] == win) & unique
    at_win = x[rows, :, win]  # (J, m)
    weight = torch.softmax(at_win, 1).max(1).values
    t = torch.as_tensor(list(true_idx))
    margin = prods[rows, t] - prods[rows, win]
    return dict(decided=float(decided.double().mean()), decided_per_true_cell=decided.tolist(),
                top_scan_weight_median=float(weight.median()), product_margin_median=float(margin.median()))


# ------------------------------------------------------------------------------ the experiment
def _unit_key(name: str, beams: int, budget: int, headline: int) -> str:
    return f"{name}/{beams}" if budget == headline else f"{name}/{beams}/S{budget}"


def _is_gbp_config(cfg: Mapping[str, Any]) -> bool:
    return str(cfg.get("_target_", "")).rsplit(".", 1)[-1] == "GBPModel"


@experiment(KLDConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        models: Any, num_beams: Any, bounds: Optional[Sequence[float]], cell_size: float, heading_bins: int,
        samples: int, region_samples: Any, oversample: int, min_free_fraction: float, clearance: float,
        num_true_cells: Optional[int], test_scans: int, epsilon: float, epsilon_sensitivity: Any, direction: str,
        aggregation: str, region: str, outliers: bool, max_range_readings: str, oracle: bool, untempered: bool,
        cache_dir: Optional[str], cache_casts: bool) -> dict:
    """Run the KL-D study (module docstring); returns the results dict (also on disk)."""
    params = dict(locals())
    check_device(device)
    beams = (check_ints("sensor.num_beams", sensor["num_beams"]) if num_beams is None
             else check_ints("experiment.num_beams", num_beams))
    if bounds is not None:
        bounds = check_floats("experiment.bounds", bounds, length=4)
        if not (bounds[0] < bounds[1] and bounds[2] < bounds[3]):
            raise ValueError(f"experiment.bounds must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax, "
                             f"got {bounds}")
    check_float("experiment.cell_size", cell_size, low=0.0, low_open=True)
    check_int("experiment.heading_bins", heading_bins)
    check_int("experiment.samples", samples)
    budgets = region_budgets(region_samples, samples)
    check_int("experiment.oversample", oversample)
    check_float("experiment.min_free_fraction", min_free_fraction, low=0.0, high=1.0)
    check_float("experiment.clearance", clearance, low=0.0)
    check_int("experiment.num_true_cells", num_true_cells, optional=True)
    check_int("experiment.test_scans", test_scans)
    check_float("experiment.epsilon", epsilon, low=0.0, high=1.0)
    eps_list = [] if epsilon_sensitivity is None else check_floats("experiment.epsilon_sensitivity",
                                                                   epsilon_sensitivity, low=0.0, high=1.0,
                                                                   low_open=True)
    for key, value, options in (("direction", direction, DIRECTIONS), ("aggregation", aggregation, AGGREGATIONS),
                                ("region", region, REGIONS), ("max_range_readings", max_range_readings,
                                                              MAX_RANGE_READINGS)):
        if value not in options:
            raise ValueError(f"experiment.{key} must be one of {options}, got {value!r}")
    if direction == "model_truth" and not epsilon > 0:
        raise ValueError("experiment.epsilon must be > 0 for direction=model_truth (KL(model || truth))")
    for key, value in (("outliers", outliers), ("oracle", oracle), ("untempered", untempered)):
        if not isinstance(value, bool):
            raise ValueError(f"experiment.{key} must be true or false, got {value!r}")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    mcfgs = model_configs(models, model, model_library)
    for name in (ORACLE, *(n + UNTEMPERED_SUFFIX for n in mcfgs if _is_gbp_config(mcfgs[n]))):
        if name in mcfgs:
            raise ValueError(f"experiment.models: the name {name!r} is the study's own unit; rename the model")
    # the beam counts, budgets and the extra units are in each unit's key (the cells, true cells and
    # scans do not depend on them)
    settings = run_signature(params, grid, experiment="kld",
                             exclude=("num_beams", "region_samples", "oracle", "untempered"),
                             sensor={k: v for k, v in sensor.items() if k != "num_beams"}, bounds=bounds)
    noise = dict(sensor.get("noise", {}) or {})
    sigma_hit = float(noise.get("sigma_hit", 0.03))
    usigs = {name: model_signature(mcfg) for name, mcfg in mcfgs.items()}
    t0 = time.perf_counter()
    cells = make_cells(grid, bounds, cell_size, heading_bins, samples, make_generator(seed, "kld", "cells"),
                       oversample, min_free_fraction, clearance, region_samples=max(budgets),
                       region_generator=make_generator(seed, "kld", "region"))
    c = cells.num_cells
    g_true = make_generator(seed, "kld", "true")
    order = torch.randperm(c, generator=g_true)
    true_idx = order if num_true_cells is None else order[:min(int(num_true_cells), c)]
    true_idx = true_idx.sort().values
    cand = _uniform_in_cells(cells.centres[true_idx], cells.extent, 8 * test_scans, g_true)
    free = _free_mask(grid, cand[..., :2].reshape(-1, 2).float(), clearance).reshape(cand.shape[:2]).cpu()
    test_poses = _pick_free(cand, free, test_scans).float()  # (J, m, 3)
    variants_ok = [f"{d}/{a}" for d in DIRECTIONS for a in AGGREGATIONS if epsilon > 0 or d == "truth_model"]
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="kld", map=grid.name, num_cells=c, cells_shape=list(cells.shape),
        uniform_kld_exact=uniform_kld(c, epsilon, direction),
        uniform_kld_exact_variants={v: uniform_kld(c, epsilon, v.split("/")[0]) for v in variants_ok},
        uniform_kld_by_epsilon={f"{e:g}": {d: uniform_kld(c, e, d) for d in DIRECTIONS} for e in eps_list},
        protocol=dict(direction=direction, aggregation=aggregation, epsilon=epsilon, region=region,
                      outliers=outliers, max_range_readings=max_range_readings),
        region_samples=budgets, log_num_cells=math.log(c),
        true_cells=true_idx.tolist(), true_cell_centres=cells.centres[true_idx],
        models=list(mcfgs), num_beams=beams))
    log.info("kld: %d cells (%s), %d true cells x %d scans, %s poses per cell", c, cells.shape, true_idx.numel(),
             test_scans, budgets)
    headline = budgets[0]

    def result(name: str, base: str, b: int, budget: int, ll: torch.Tensor, seconds: float, **extra) -> dict:
        per_scan = ll.reshape(true_idx.numel(), test_scans, c)
        variants = kld_variants(per_scan, true_idx.tolist(), epsilon)
        kl, nlq = variants[f"{direction}/{aggregation}"]
        scores = [aggregate(per_scan[k], aggregation) for k in range(true_idx.numel())]
        rank = [int((scores[k] > scores[k][j]).sum()) for k, j in enumerate(true_idx.tolist())]
        # top-1: the true cell is the unique best (a tie, e.g. the uniform model's, is not)
        unique = [int((scores[k] == scores[k][j]).sum()) == 1 for k, j in enumerate(true_idx.tolist())]
        return dict(model=name if budget == headline else f"{name}@S{budget}", base_model=base, num_beams=b,
                    region_samples=budget, headline=budget == headline, epsilon=epsilon,
                    kld=mean_ci(kl), neg_log_q_true=mean_ci(nlq), kld_per_true_cell=kl, neg_log_q_true_per_cell=nlq,
                    rank_of_true_cell=rank,
                    variants={k: dict(kld=mean_ci(v[0]), neg_log_q_true=mean_ci(v[1])) for k, v in variants.items()},
                    epsilon_sensitivity=kld_by_epsilon(per_scan, true_idx.tolist(), eps_list),
                    one_scan=one_scan_stats(per_scan, true_idx.tolist()),
                    top1=sum(r == 0 and u for r, u in zip(rank, unique)) / len(rank),
                    # the posterior over the cells for the first true cell (Fig. 6c images)
                    example_true_cell=int(true_idx[0]), example_scores=scores[0].tolist(), seconds=seconds, **extra)

    def put(key: str, sig: Mapping[str, Any], res: dict) -> None:
        store.put(key, res, sig)
        log.info("kld %-28s %3d beams, S=%3d: KL-D %.3f (+- %.3f) in %.1f s", res["model"], res["num_beams"],
                 res["region_samples"], res["kld"]["mean"], res["kld"]["std"], res["seconds"])

    def sig_of(name: str, budget: int) -> dict:
        if name == ORACLE:
            return dict(oracle="diagonal", sigma_hit=sigma_hit, outlier_probability=ORACLE_OUTLIER_PROBABILITY,
                        region_samples=budget)
        if name.endswith(UNTEMPERED_SUFFIX) and name not in usigs:
            return dict(model=usigs[name[:-len(UNTEMPERED_SUFFIX)]], region_samples=budget, tempered=False)
        return dict(model=usigs[name], region_samples=budget)

    def missing(name: str, b: int) -> list[int]:
        return [s for s in budgets if not store.has(_unit_key(name, b, s, headline), sig_of(name, s))]

    with_oracle = oracle and any(_is_gbp_config(cfg) for cfg in mcfgs.values())  # beside a GBP only
    plan = {}
    for b in beams:
        for name, mcfg in mcfgs.items():
            want = {name: missing(name, b)}
            if untempered and _is_gbp_config(mcfg) and mcfg.get("effective_beams", 8.0) is not None:
                want[name + UNTEMPERED_SUFFIX] = missing(name + UNTEMPERED_SUFFIX, b)
            if any(want.values()):
                plan[(name, b)] = want
        if with_oracle and missing(ORACLE, b):
            plan[(ORACLE, b)] = {ORACLE: missing(ORACLE, b)}
    if plan:
        base = build_sensor(grid, sensor, device=device)
        union_b = sorted({b for _, b in plan})
        all_angles = torch.unique(torch.cat([canonical_angles(b, float(sensor.get("fov", math.pi)))
                                             for b in union_b]))
        casts_all = _load_or_cast(out, cache_casts, base, cells, all_angles, settings, store)
        centres = CellGrid(cells.centres, cells.extent, cells.centres[:, None, :], cells.free_fraction, cells.shape)
        centre_casts = (cast_cells(base.caster, centres.sample_poses.to(base.angles.device),
                                   all_angles.to(base.angles.device), base.range_max).cpu()
                        if region == "centre" else None)
        sim_sensor = sensor if outliers else _without_outliers(sensor)
        for b in union_b:
            s = build_sensor(grid, sim_sensor, device=device, caster=base.caster, num_beams=b)
            cols = torch.searchsorted(all_angles, s.angles)
            casts = casts_all if cols.numel() == all_angles.numel() else casts_all[..., cols]
            scans = s.simulator.simulate(test_poses.reshape(-1, 3), s.angles,
                                         generator=make_generator(seed, "kld", "scans", b))
            if max_range_readings == "drop":  # REP 117: an invalid reading is scored by no model
                scans = LaserScan(torch.where(scans.is_max, torch.full_like(scans.ranges, float("nan")),
                                              scans.ranges), scans.angles, scans.range_min, scans.range_max)
            for (name, bb), want in plan.items():
                if bb != b:
                    continue
                if name == ORACLE:
                    for budget in want[ORACLE]:
                        tu = time.perf_counter()
                        ll = oracle_region_scores(scans, casts[:, :budget], sigma_hit)
                        put(_unit_key(ORACLE, b, budget, headline), sig_of(ORACLE, budget),
                            result(ORACLE, ORACLE, b, budget, ll, time.perf_counter() - tu))
                    continue
                mcfg = mcfgs[name]
                m = build_model(mcfg, grid, s, make_generator(seed, "kld", "model", name, b), cache_dir=cache_dir,
                                record_dir=out)
                unt = name + UNTEMPERED_SUFFIX
                budgets_here = sorted(set(want.get(name, [])) | set(want.get(unt, [])), key=budgets.index)
                for budget in budgets_here:
                    tu = time.perf_counter()
                    if _is_gbp_model(m):
                        raw, power = gbp_region_scores(m, scans, casts[:, :budget])
                        secs = time.perf_counter() - tu
                        tempered_model = m.effective_beams is not None
                        if budget in want.get(name, []):
                            put(_unit_key(name, b, budget, headline), sig_of(name, budget),
                                result(name, name, b, budget, raw * power[:, None], secs,
                                       tempering_power=power.unique().tolist()))
                        if tempered_model and budget in want.get(unt, []):
                            put(_unit_key(unt, b, budget, headline), sig_of(unt, budget),
                                result(unt, name, b, budget, raw, secs, tempering_power=[1.0]))
                        continue
                    if region == "centre" and _point_model(m):  # the baselines at the cell centre only
                        ll = region_scores(m, scans, centres, centre_casts[..., cols])
                        used = 1
                    else:
                        ll = region_scores(m, scans, cells, casts, samples=budget)  # (J * m, C)
                        used = budget
                    put(_unit_key(name, b, budget, headline), sig_of(name, budget),
                        result(name, name, b, budget, ll, time.perf_counter() - tu, poses_per_cell=used))
    store.update(total_seconds=time.perf_counter() - t0)
    current = store.current
    rows = [dict(model=u["model"], num_beams=u["num_beams"], region_samples=u.get("region_samples"),
                 kld_mean=u["kld"]["mean"], kld_std=u["kld"]["std"], kld_ci_low=u["kld"]["ci_low"],
                 kld_ci_high=u["kld"]["ci_high"], n=u["kld"]["n"], neg_log_q_true_mean=u["neg_log_q_true"]["mean"],
                 top1=u["top1"], one_scan_decided=u.get("one_scan", {}).get("decided"),
                 product_margin_median=u.get("one_scan", {}).get("product_margin_median"), seconds=u["seconds"],
                 **{f"kld_{k.replace('/', '_')}": v["kld"]["mean"] for k, v in u.get("variants", {}).items()})
            for u in current.values()]
    write_csv(rows, out / "kld.csv")
    eps_rows = [dict(model=u["model"], num_beams=u["num_beams"], region_samples=u.get("region_samples"),
                     variant=v, epsilon=e, kld_mean=val,
                     uniform_exact=store.data.get("uniform_kld_by_epsilon", {}).get(e, {}).get(v.split("/")[0]))
                for u in current.values() for e, by in u.get("epsilon_sensitivity", {}).items()
                for v, val in by.items()]
    if eps_rows:
        write_csv(eps_rows, out / "kld_epsilon.csv")
    shown = {k: u for k, u in current.items() if u.get("headline", True)}
    _plot(dict(store.data, units=shown), out / "kld.png")
    _plot_grids(shown, cells, cell_size, out / "kld_grid.png")
    return dict(store.data, units=current)  # this run's units (results.json keeps earlier ones too)


def _is_gbp_model(model) -> bool:
    from gbptorch.models import GBPModel

    return isinstance(model, GBPModel)


def _point_model(model) -> bool:
    """A model scored at poses (beam, likelihood field), not by a local model of the region (GBP)
    or a constant (uniform): ``region="centre"`` scores these at the cell centre."""
    from gbptorch.models import GBPModel, UniformModel

    return not isinstance(model, (GBPModel, UniformModel))


def _without_outliers(sensor: Mapping[str, Any]) -> dict:
    """The sensor config with the simulator's short / max / random readings switched off."""
    noise = dict(sensor.get("noise", {}) or {})
    noise.update(p_short=0.0, p_max=0.0, p_rand=0.0)
    return dict(sensor, noise=noise)


def _load_or_cast(out: Path, cache: bool, sensor, cells: CellGrid, angles: torch.Tensor, settings,
                  store: Optional[ResultsStore] = None) -> torch.Tensor:
    key = hashlib.sha256(json.dumps({"s": settings, "a": angles.tolist(), "n": int(cells.sample_poses.shape[1])},
                                    sort_keys=True, default=str).encode()).hexdigest()[:12]
    path = out / f"casts_{key}.pt"
    meta = path.with_suffix(".json")  # how long the casts took (kept for reruns from the cache)
    if cache and path.exists():
        casts = torch.load(path, weights_only=True)
        if store is not None and meta.exists():
            store.update(**json.loads(meta.read_text()))
        return casts
    t0 = time.perf_counter()
    casts = cast_cells(sensor.caster, cells.sample_poses.to(sensor.angles.device), angles.to(sensor.angles.device),
                       sensor.range_max).cpu()
    info = dict(cast_seconds=time.perf_counter() - t0, casts_shape=list(casts.shape))
    log.info("kld: %d rays cast in %.1f s", casts.numel(), info["cast_seconds"])
    if store is not None:
        store.update(**info)
    if cache:
        for old in [*out.glob("casts_*.pt"), *out.glob("casts_*.json")]:
            old.unlink()
        tmp = path.with_suffix(".tmp")
        torch.save(casts, tmp)
        tmp.replace(path)
        meta.write_text(json.dumps(info))
    return casts


def posterior_image(scores: Sequence[float], cells: CellGrid, cell_size: float) -> torch.Tensor:
    """``(ny, nx)`` image of the posterior ``q = softmax(scores)`` over the cells, summed over the
    heading bins (NaN where no cell of the state space is)."""
    q = torch.softmax(torch.as_tensor(scores, dtype=torch.float64), 0)
    _, ny, nx = cells.shape
    xy = cells.centres[:, :2].double()
    lo = xy.min(0).values - 0.5 * cell_size
    idx = torch.floor((xy - lo) / cell_size + 1e-6).long()
    img = torch.zeros(ny, nx, dtype=torch.float64)
    seen = torch.zeros(ny, nx, dtype=torch.bool)
    ix, iy = idx[:, 0].clamp(0, nx - 1), idx[:, 1].clamp(0, ny - 1)
    img.index_put_((iy, ix), q, accumulate=True)
    seen[iy, ix] = True
    return torch.where(seen, img, torch.full_like(img, float("nan")))


def _plot_grids(units: Mapping[str, Any], cells: CellGrid, cell_size: float, path: Path) -> None:
    """Paper Fig. 6c: each model's posterior over the cells for one true cell (largest beam count)."""
    have = [u for u in units.values() if "example_scores" in u]
    if not have:
        return
    top = max(u["num_beams"] for u in have)
    sel = [u for u in have if u["num_beams"] == top]
    fig, axes = plt.subplots(1, len(sel), figsize=(3.2 * len(sel), 3.2), squeeze=False)
    xy = cells.centres[:, :2].double()
    lo = (xy.min(0).values - 0.5 * cell_size).tolist()
    _, ny, nx = cells.shape
    for ax, u in zip(axes[0], sel):
        img = posterior_image(u["example_scores"], cells, cell_size).clamp(min=1e-12).log10()
        ax.imshow(img.numpy(), origin="lower", cmap="viridis", vmin=-6, vmax=0,
                  extent=(lo[0], lo[0] + nx * cell_size, lo[1], lo[1] + ny * cell_size))
        t = cells.centres[u["example_true_cell"]]
        ax.plot(float(t[0]), float(t[1]), marker="x", color="red", markersize=8)
        ax.set_title(f"{u['model']} ({top} beams)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("log10 posterior over the cells (x: true cell)", fontsize=10)
    save_figure(fig, path)


def _plot(data: Mapping[str, Any], path: Path) -> None:
    series: dict[str, list] = {}
    for u in data["units"].values():
        series.setdefault(u["model"], []).append((u["num_beams"], u["kld"]["mean"], u["kld"]["ci_low"],
                                                  u["kld"]["ci_high"]))
    fig, ax = plt.subplots(figsize=(6, 4.5))
    curves = {}
    for name, pts in series.items():
        pts.sort()
        curves[name] = ([p[0] for p in pts], [p[1] for p in pts], [p[2] for p in pts], [p[3] for p in pts])
    plot_curves(ax, curves, xlabel="number of beams", ylabel="KL-D to ground truth [nats]", markers=True)
    ax.set_title(f"KL-D, {data.get('map', '')}, {data.get('num_cells', '?')} cells")
    save_figure(fig, path)
