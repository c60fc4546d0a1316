r"""``experiment=kld``: KL-divergence of the pose posterior on a 3-D cell grid (paper Fig. 6).

Setting:
    A grid of cells ``X_i`` (``cell_size`` m x ``cell_size`` m x ``360 / heading_bins`` deg) over
    ``bounds = [xmin, xmax, ymin, ymax]`` of the map (``null``: the whole map). A cell belongs to
    the state space when at least ``min_free_fraction`` of it is free (estimated from
    ``oversample * samples`` uniform candidate poses). ``X_i`` is the *free* part of the cell:
    its ``samples`` poses are uniform candidates that landed in free space (a robot cannot
    stand inside a table).

    For each true cell ``j`` (``num_true_cells`` of them, a seeded subset; ``null``: all) ``m =
    test_scans`` poses are drawn uniformly in the free part of ``X_j`` and their scans simulated
    with the sensor's noise (``conf/sensor``). For every model and cell::

        L_i = sum_m log p(z_m | X_i),        q_i = exp(L_i) / sum_k exp(L_k)

    with ``log p(z | X_i)`` the region log-likelihood: ``log (1/S) sum_s p(z | x_s)`` for point
    models (exactly :meth:`MeasurementModel.region_log_likelihood` on the cell's poses) and the
    GBP built from the ``S`` casts of the cell (:meth:`GBPModel.local_posterior`). The ground
    truth is binary with a tiny value ``epsilon`` added to every other cell and normalised,
    ``p_j = 1 / (1 + (C - 1) eps)``, ``p_i = eps / (1 + (C - 1) eps)``, and the reported number is
    ``KL(p || q) = sum_i p_i log(p_i / q_i)``, averaged over the true cells (mean, std and a 95 %
    Student-t interval). For the uniform model ``q_i = 1/C`` and ``KL = log C - H(p)``
    (``results["uniform_kld_exact"]``). ``neg_log_q_true = -log q_j`` (the ``eps -> 0`` limit)
    is reported next to it: the tiny value matters only for models that put almost no mass
    anywhere but far from the truth.

Speed: the cells' sample poses, and so their ray casts, do not depend on the test scan: they
are drawn once (common random numbers for every model, scan and beam count), cast once at the
union of all beam angles (``canonical_angles``: 31 and 61 beams are subsets of 181), and kept in
``casts.pt`` in the run folder. The beam model scores the cached casts, the GBP factorises each
cell's predictive covariance once and then needs one triangular solve per scan.

Incremental: ``results.json`` is rewritten after each (model, beam count) unit; rerunning with
the same ``hydra.run.dir`` and settings skips the units already there (adding beam counts or
models to the lists computes only the new units).

Command lines (timings on 2 busy CPU cores; expect about half on an idle laptop)::

    # default: office, x in [0, 10], y in [0, 8] (two rooms + corridor), 0.5 m x 0.5 m x 45 deg,
    # 20 true cells x 5 scans, 31/61/181 beams, uniform/beam/likelihood_field/gbp: ~5-10 min
    python train_eval.py experiment=kld
    # the cluttered lab (10 m x 8 m, the whole map)
    python train_eval.py experiment=kld map=cluttered
    # resume / extend an interrupted run in the same folder
    python train_eval.py experiment=kld hydra.run.dir=outputs/kld/office 'experiment.num_beams=[31,61,181]'
    # a Hydra sweep, one job per model and sensor (beam count from the sensor)
    python train_eval.py -m experiment=kld experiment.models=null experiment.num_beams=null \
        model=beam,likelihood_field,gbp sensor=laser_31,laser_61,laser_181

Outputs: ``results.json`` (settings, cells, one unit per model/beam count with the KL-D per true
cell), ``kld.csv`` (one row per unit) and ``kld.png`` (KL-D vs beams per model, 95 % CI).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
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
from gbptorch.plotting import plot_curves, save_figure
from gbptorch.scans import LaserScan
from gbptorch.sensor import canonical_angles

__all__ = ["run", "CellGrid", "make_cells", "region_scores", "kl_binary", "uniform_kld", "aggregate", "binary_truth",
           "posterior_image",
           "kld_variants", "DIRECTIONS", "AGGREGATIONS", "REGIONS"]

log = logging.getLogger("gbptorch")


# ------------------------------------------------------------------------------ cells
class CellGrid:
    """The kept cells: ``centres (C, 3)``, ``extent (3,)`` and ``sample_poses (C, S, 3)``."""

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
    """The first ``n`` free candidates of each row (cycling if fewer): ``(C, K, 3) -> (C, n, 3)``."""
    out = torch.empty(cand.shape[0], n, 3, dtype=cand.dtype)
    for c in range(cand.shape[0]):
        idx = torch.nonzero(free[c]).squeeze(1)
        if idx.numel() == 0:
            idx = torch.arange(cand.shape[1])
        out[c] = cand[c, idx[torch.arange(n) % idx.numel()]]
    return out


def make_cells(grid: OccupancyGrid, bounds: Optional[Sequence[float]], cell_size: float, heading_bins: int,
               samples: int, generator: torch.Generator, oversample: int = 4, min_free_fraction: float = 0.25,
               clearance: float = 0.0) -> CellGrid:
    """The state-space cells of ``bounds`` and ``samples`` free poses in each (module docstring)."""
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
    cand = _uniform_in_cells(centres, extent, max(samples * oversample, 8), generator)
    free = _free_mask(grid, cand[..., :2].reshape(-1, 2).float(), clearance).reshape(cand.shape[:2]).cpu()
    frac = free.double().mean(1)
    keep = frac >= min_free_fraction
    if not bool(keep.any()):
        raise ValueError(f"kld: no cell of {bounds} has a free fraction >= {min_free_fraction}")
    poses = _pick_free(cand[keep], free[keep], samples)
    return CellGrid(centres[keep].float(), extent.float(), poses.float(), frac[keep], (heading_bins, ny, nx))


def cast_cells(caster, poses: torch.Tensor, angles: torch.Tensor, range_max: float, chunk: int = 16384) -> torch.Tensor:
    """Ray casts ``(C, S, B)`` of the cells' poses ``(C, S, 3)``, clamped to ``range_max``."""
    c, s, _ = poses.shape
    flat = poses.reshape(-1, 3)
    out = [caster.cast(flat[i:i + chunk], angles) for i in range(0, flat.shape[0], chunk)]
    return torch.cat(out).reshape(c, s, -1).clamp(max=range_max)


# ------------------------------------------------------------------------------ scoring
def region_scores(model, scans: LaserScan, cells: CellGrid, casts: Optional[torch.Tensor] = None,
                  chunk: int = 16) -> torch.Tensor:
    """``log p(z_t | X_c)`` ``(T, C)`` for the scans ``ranges (T, B)`` and every cell.

    ``casts (C, S, B)``: the cells' ray casts at ``scans.angles``, scored by models that score
    casts (``model.scores_casts``: beam, GBP, uniform) through
    ``region_log_likelihood_from_casts``; other models (the likelihood field) evaluate their
    point likelihood at the cells' ``S`` sample poses, averaged in probability."""
    if casts is not None and getattr(model, "scores_casts", False):
        return model.region_log_likelihood_from_casts(scans, casts)
    t_n = scans.ranges.shape[0]
    c, s, _ = cells.sample_poses.shape
    out = torch.empty(t_n, c, dtype=torch.float64)
    flat = cells.sample_poses.reshape(-1, 3)
    for t in range(t_n):
        ll = model.log_likelihood(scans[t], flat).double().reshape(c, s)
        out[t] = torch.logsumexp(ll, 1) - math.log(s)
    return out


DIRECTIONS = ("model_truth", "truth_model")
AGGREGATIONS = ("sum", "product")
REGIONS = ("monte_carlo", "centre")
MAX_RANGE_READINGS = ("keep", "drop")


def aggregate(log_lik: torch.Tensor, how: str) -> torch.Tensor:
    """Cell scores ``L (C,)`` from the test scans' region log-likelihoods ``(m, C)``:
    ``"sum"`` of the likelihoods, ``L_i = log sum_m p(z_m | X_i)`` (the paper's "sum up the
    likelihoods"), or their ``"product"``, ``L_i = sum_m log p(z_m | X_i)`` (the scans as
    independent evidence)."""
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


# ------------------------------------------------------------------------------ the experiment
@experiment(KLDConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        models: Any, num_beams: Any, bounds: Optional[Sequence[float]], cell_size: float, heading_bins: int,
        samples: int, oversample: int, min_free_fraction: float, clearance: float, num_true_cells: Optional[int],
        test_scans: int, epsilon: float, direction: str, aggregation: str, region: str, outliers: bool,
        max_range_readings: str, cache_dir: Optional[str], cache_casts: bool) -> dict:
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
    check_int("experiment.oversample", oversample)
    check_float("experiment.min_free_fraction", min_free_fraction, low=0.0, high=1.0)
    check_float("experiment.clearance", clearance, low=0.0)
    check_int("experiment.num_true_cells", num_true_cells, optional=True)
    check_int("experiment.test_scans", test_scans)
    check_float("experiment.epsilon", epsilon, low=0.0, high=1.0)
    for key, value, options in (("direction", direction, DIRECTIONS), ("aggregation", aggregation, AGGREGATIONS),
                                ("region", region, REGIONS), ("max_range_readings", max_range_readings,
                                                              MAX_RANGE_READINGS)):
        if value not in options:
            raise ValueError(f"experiment.{key} must be one of {options}, got {value!r}")
    if direction == "model_truth" and not epsilon > 0:
        raise ValueError("experiment.epsilon must be > 0 for direction=model_truth (KL(model || truth))")
    if not isinstance(outliers, bool):
        raise ValueError(f"experiment.outliers must be true or false, got {outliers!r}")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid.to(device)
    mcfgs = model_configs(models, model, model_library)
    # the beam count is in each unit's key (the casts are shared by every beam count)
    settings = run_signature(params, grid, experiment="kld", exclude=("num_beams",),
                             sensor={k: v for k, v in sensor.items() if k != "num_beams"}, bounds=bounds)
    usigs = {name: model_signature(mcfg) for name, mcfg in mcfgs.items()}
    t0 = time.perf_counter()
    cells = make_cells(grid, bounds, cell_size, heading_bins, samples, make_generator(seed, "kld", "cells"),
                       oversample, min_free_fraction, clearance)
    c = cells.num_cells
    g_true = make_generator(seed, "kld", "true")
    order = torch.randperm(c, generator=g_true)
    true_idx = order if num_true_cells is None else order[:min(int(num_true_cells), c)]
    true_idx = true_idx.sort().values
    cand = _uniform_in_cells(cells.centres[true_idx], cells.extent, 8 * test_scans, g_true)
    free = _free_mask(grid, cand[..., :2].reshape(-1, 2).float(), clearance).reshape(cand.shape[:2]).cpu()
    test_poses = _pick_free(cand, free, test_scans).float()  # (J, m, 3)
    store = ResultsStore(out / "results.json", settings, header=dict(
        experiment="kld", map=grid.name, num_cells=c, cells_shape=list(cells.shape),
        uniform_kld_exact=uniform_kld(c, epsilon, direction),
        uniform_kld_exact_variants={f"{d}/{a}": uniform_kld(c, epsilon, d) for d in DIRECTIONS for a in AGGREGATIONS
                                    if epsilon > 0 or d == "truth_model"},
        protocol=dict(direction=direction, aggregation=aggregation, region=region, outliers=outliers,
                      max_range_readings=max_range_readings), log_num_cells=math.log(c),
        true_cells=true_idx.tolist(), true_cell_centres=cells.centres[true_idx],
        models=list(mcfgs), num_beams=beams))
    log.info("kld: %d cells (%s), %d true cells x %d scans", c, cells.shape, true_idx.numel(), test_scans)
    todo = [(name, b) for b in beams for name in mcfgs if not store.has(f"{name}/{b}", usigs[name])]
    if todo:
        base = build_sensor(grid, sensor, device=device)
        union_b = sorted({b for _, b in todo})
        all_angles = torch.unique(torch.cat([canonical_angles(b, float(sensor.get("fov", math.pi)))
                                             for b in union_b]))
        casts_all = _load_or_cast(out, cache_casts, base, cells, all_angles, settings)
        centres = CellGrid(cells.centres, cells.extent, cells.centres[:, None, :], cells.free_fraction, cells.shape)
        centre_casts = (cast_cells(base.caster, centres.sample_poses.to(base.angles.device),
                                   all_angles.to(base.angles.device), base.range_max).cpu()
                        if region == "centre" else None)
        sim_sensor = sensor if outliers else _without_outliers(sensor)
        for b in union_b:
            s = build_sensor(grid, sim_sensor, device=device, caster=base.caster, num_beams=b)
            cols = torch.searchsorted(all_angles, s.angles)
            casts = casts_all[..., cols]
            scans = s.simulator.simulate(test_poses.reshape(-1, 3), s.angles,
                                         generator=make_generator(seed, "kld", "scans", b))
            if max_range_readings == "drop":  # REP 117: an invalid reading is scored by no model
                scans = LaserScan(torch.where(scans.is_max, torch.full_like(scans.ranges, float("nan")),
                                              scans.ranges), scans.angles, scans.range_min, scans.range_max)
            for name, mcfg in mcfgs.items():
                key = f"{name}/{b}"
                if store.has(key, usigs[name]):
                    continue
                tu = time.perf_counter()
                m = build_model(mcfg, grid, s, make_generator(seed, "kld", "model", name, b), cache_dir=cache_dir,
                                record_dir=out)
                if region == "centre" and _point_model(m):  # the baselines at the cell centre only
                    ll = region_scores(m, scans, centres, centre_casts[..., cols])
                else:
                    ll = region_scores(m, scans, cells, casts)  # (J * m, C)
                per_scan = ll.reshape(true_idx.numel(), test_scans, c)
                variants = kld_variants(per_scan, true_idx.tolist(), epsilon)
                kl, nlq = variants[f"{direction}/{aggregation}"]
                scores = [aggregate(per_scan[k], aggregation) for k in range(true_idx.numel())]
                rank = [int((scores[k] > scores[k][j]).sum()) for k, j in enumerate(true_idx.tolist())]
                # top-1: the true cell is the unique best (a tie, e.g. the uniform model's, is not)
                unique = [int((scores[k] == scores[k][j]).sum()) == 1 for k, j in enumerate(true_idx.tolist())]
                res = dict(model=name, num_beams=b, kld=mean_ci(kl), neg_log_q_true=mean_ci(nlq),
                           kld_per_true_cell=kl, neg_log_q_true_per_cell=nlq, rank_of_true_cell=rank,
                           variants={k: dict(kld=mean_ci(v[0]), neg_log_q_true=mean_ci(v[1]))
                                     for k, v in variants.items()},
                           top1=sum(r == 0 and u for r, u in zip(rank, unique)) / len(rank),
                           # the posterior over the cells for the first true cell (Fig. 6c images)
                           example_true_cell=int(true_idx[0]), example_scores=scores[0].tolist(),
                           seconds=time.perf_counter() - tu)
                store.put(key, res, usigs[name])
                log.info("kld %-16s %3d beams: KL-D %.3f (+- %.3f) in %.1f s", name, b, res["kld"]["mean"],
                         res["kld"]["std"], res["seconds"])
    store.update(total_seconds=time.perf_counter() - t0)
    rows = [dict(model=u["model"], num_beams=u["num_beams"], kld_mean=u["kld"]["mean"], kld_std=u["kld"]["std"],
                 kld_ci_low=u["kld"]["ci_low"], kld_ci_high=u["kld"]["ci_high"], n=u["kld"]["n"],
                 neg_log_q_true_mean=u["neg_log_q_true"]["mean"], top1=u["top1"], seconds=u["seconds"],
                 **{f"kld_{k.replace('/', '_')}": v["kld"]["mean"] for k, v in u.get("variants", {}).items()})
            for u in store.current.values()]
    write_csv(rows, out / "kld.csv")
    _plot(dict(store.data, units=store.current), out / "kld.png")
    _plot_grids(store.current, cells, cell_size, out / "kld_grid.png")
    return dict(store.data, units=store.current)  # this run's units (results.json keeps earlier ones too)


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


def _load_or_cast(out: Path, cache: bool, sensor, cells: CellGrid, angles: torch.Tensor, settings) -> torch.Tensor:
    key = hashlib.sha256(json.dumps({"s": settings, "a": angles.tolist()}, sort_keys=True, default=str)
                         .encode()).hexdigest()[:12]
    path = out / f"casts_{key}.pt"
    if cache and path.exists():
        return torch.load(path, weights_only=True)
    t0 = time.perf_counter()
    casts = cast_cells(sensor.caster, cells.sample_poses.to(sensor.angles.device), angles.to(sensor.angles.device),
                       sensor.range_max).cpu()
    log.info("kld: %d rays cast in %.1f s", casts.numel(), time.perf_counter() - t0)
    if cache:
        for old in out.glob("casts_*.pt"):
            old.unlink()
        tmp = path.with_suffix(".tmp")
        torch.save(casts, tmp)
        tmp.replace(path)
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
