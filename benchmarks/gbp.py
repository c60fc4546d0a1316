"""GBP speed with the defaults, beside the likelihood field and the beam model, in one run.

* **PF step** — ``ParticleFilter.predict`` + ``update`` (likelihood, normalisation, systematic
  resampling every step; the best of three rounds that interleave the models, each round the
  median of six steps) with each model at its class defaults (``GBPModel(caster)``: moment
  table, unknown cells occupied, outlier mixture, tempering; ``LikelihoodFieldModel(grid)``;
  ``BeamModel`` with the lookup-table caster) at 10,000 particles x 181 beams (180 degrees) and
  1,000 x 1,440 beams (a 0.25 degree, 360 degree scanner), on ``office()`` (10 m max range). The
  moment table is built before the first step (``ParticleFilter`` calls ``model.prepare()``).
* **parts of a GBP step** — moments (table lookup) and the density (state-space solver: Numba
  kernel and its PyTorch reference; the dense ``B x B`` solver, the reference, timed on a few
  particles and scaled linearly in P), on the same moments.
* the log-log slope of the GBP step's time in B from 61 to 1,440 beams (P = 1,000, 360 degrees).

Usage::

    .venv/bin/python benchmarks/gbp.py --threads 2          # everything (under a minute on 2 cores, table cached)
    .venv/bin/python benchmarks/gbp.py --quick --threads 2  # fewer sizes

Writes ``benchmarks/results/gbp.json``; ``--cache-dir`` (default outputs/cache) holds the tables.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import markdown_table, set_threads, write_results  # noqa: E402
from gbptorch.filters import ParticleFilter  # noqa: E402
from gbptorch.maps.synthetic import office  # noqa: E402
from gbptorch.models import BeamModel, GBPModel, LikelihoodFieldModel  # noqa: E402
from gbptorch.motion import OdometryMotionModel  # noqa: E402
from gbptorch.raycast import make_caster  # noqa: E402
from gbptorch.scans import LaserScan, beam_angles  # noqa: E402

MAX_RANGE = 10.0
TRUE_POSE = torch.tensor([[3.0, 7.0, 0.3]])  # office corridor, looking along it
ROUNDS = 3  # PF-step timings: the best of three interleaved rounds (each the median of 6 steps)


def best_time(fn, repeat: int = 5, budget: float = 10.0) -> float:
    """Minimum wall time of ``fn()`` over ``repeat`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if sum(times) > budget:
            break
    return min(times)


def slope(xs, ys) -> float:
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def angles_for(b: int, fov: float) -> torch.Tensor:
    if fov >= 2 * math.pi - 1e-9:  # a full turn: B beams 360/B degrees apart
        return (torch.arange(b, dtype=torch.float64) * (2 * math.pi / b) - math.pi).float()
    return beam_angles(b, fov)


def make_scan(caster, angles) -> LaserScan:
    g = torch.Generator().manual_seed(1)
    z = caster.cast(TRUE_POSE, angles)[0]
    z = torch.where(z >= MAX_RANGE, torch.full_like(z, math.inf), z + 0.01 * torch.randn(z.shape, generator=g))
    return LaserScan(z, angles, 0.05, MAX_RANGE)


def pf_step_time(model, grid, scan: LaserScan, p: int, steps: int = 6) -> float:
    """Median wall time of ``predict`` + ``update`` (resampling every step) over ``steps`` steps."""
    pf = ParticleFilter(model, OdometryMotionModel(), p, ess_threshold=1.0, generator=torch.Generator().manual_seed(0),
                        grid=grid)
    pf.initialize_gaussian(TRUE_POSE[0], torch.diag(torch.tensor([0.3, 0.3, 0.1]) ** 2))
    odom = torch.tensor([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]])
    pf.predict(odom[0], odom[1])
    pf.update(scan)  # warm-up (compiles the kernels)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        pf.predict(odom[0], odom[1])
        pf.update(scan)
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-dir", default="outputs/cache")
    args = ap.parse_args(argv)
    threads = set_threads(args.threads)
    grid = office()
    lut = make_caster("lut", grid, MAX_RANGE, cache_dir=args.cache_dir)
    models = {"likelihood field": LikelihoodFieldModel(grid), "beam (LUT)": BeamModel(lut),
              "GBP": GBPModel(lut, moment_options=dict(cache_dir=args.cache_dir))}
    t0 = time.perf_counter()
    models["GBP"].prepare()
    print(f"GBP moment table(s) ready in {time.perf_counter() - t0:.1f} s", flush=True)

    step_rows = []
    sizes = [(10000, 181, math.pi), (1000, 1440, 2 * math.pi)] if not args.quick else [(10000, 181, math.pi)]
    for p, b, fov in sizes:
        angles = angles_for(b, fov)
        scan = make_scan(lut, angles)
        row = dict(P=p, B=b, fov_deg=round(math.degrees(fov)))
        times = {name: [] for name in models}
        for _ in range(ROUNDS):  # interleaved rounds: a busy moment of the machine hits every model alike
            for name, model in models.items():
                times[name].append(pf_step_time(model, grid, scan, p))
        for name in models:
            row[f"{name} (s)"] = min(times[name])
        row["GBP / likelihood field"] = row["GBP (s)"] / row["likelihood field (s)"]
        row["GBP Hz"] = 1.0 / row["GBP (s)"]
        step_rows.append(row)
        print(markdown_table([row]), flush=True)

    # the parts of one GBP step at 10,000 x 181, on the same moments
    gbp = models["GBP"]
    angles = beam_angles(181)
    scan = make_scan(lut, angles)
    g = torch.Generator().manual_seed(123)
    poses = TRUE_POSE.expand(10000, 3) + torch.randn(10000, 3, generator=g) * torch.tensor([0.3, 0.3, 0.1])
    part_rows = [dict(part="moments (table lookup, every hypothesis)",
                      seconds=best_time(lambda: gbp.moments(scan, poses)))]
    moments = gbp.moments(scan, poses)
    part_rows.append(dict(part="density, state space (Numba)", seconds=best_time(lambda: gbp.score_moments(scan, moments))))
    ref = GBPModel(lut, hyperparameters=gbp.hyper, solver="state_space", unknown_cells=gbp.unknown_cells)
    with torch.enable_grad():  # the torch reference path (gradients disable the Numba kernels)
        gbp.hyper.train()
        small = [(m[:500], v[:500]) for m, v in moments]
        t = best_time(lambda: ref.score_moments(scan, small), repeat=2)
        gbp.hyper.eval()
    part_rows.append(dict(part="density, state space (torch reference), scaled from 500", seconds=t * 20))
    dense = GBPModel(lut, hyperparameters=gbp.hyper, solver="dense", unknown_cells=gbp.unknown_cells)
    few = [(m[:50], v[:50]) for m, v in moments]
    t = best_time(lambda: dense.score_moments(scan, few), repeat=2)
    part_rows.append(dict(part="density, dense (reference), scaled from 50", seconds=t * 200))
    ll_ss = gbp.score_moments(scan, [(m[:50], v[:50]) for m, v in moments])
    ll_dense = dense.score_moments(scan, few)
    agree = float(((ll_ss - ll_dense) / ll_dense.abs().clamp_min(1e-12)).abs().max())
    print(markdown_table(part_rows), f"\nstate space vs dense on 50 particles: max relative difference {agree:.2e}",
          flush=True)

    slope_rows = []
    if not args.quick:
        bs = [61, 181, 361, 721, 1440]
        scans = {b: make_scan(lut, angles_for(b, 2 * math.pi)) for b in bs}
        best = {b: math.inf for b in bs}
        for _ in range(ROUNDS):  # interleaved rounds, as above
            for b in bs:
                best[b] = min(best[b], pf_step_time(gbp, grid, scans[b], 1000, steps=4))
        slope_rows = [dict(B=b, seconds=best[b]) for b in bs]
        s = slope([r["B"] for r in slope_rows], [r["seconds"] for r in slope_rows])
        print(markdown_table(slope_rows), f"\nlog-log slope of the GBP PF step in B (P = 1,000): {s:.2f}", flush=True)
    else:
        s = None
    write_results("gbp", step_rows, extra=dict(parts=part_rows, state_space_vs_dense=agree, slope_rows=slope_rows,
                                               slope_in_B=s, threads=threads))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
