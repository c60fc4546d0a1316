"""The GBP's moment sources side by side: accuracy against Monte Carlo, memory, build and query time.

The GBP needs, per particle and beam, the mean and the variance of the cast range under the pose
noise ``x_s ~ N(x, diag(sigma_x^2))`` (the defaults' sigma_x = 0.05 m, 0.05 m, 0.01 rad). Compared
on the same poses, in one process:

* ``table`` (the default): :class:`gbptorch.raycast.MomentTable` on its default lattice (the map's
  cells, or sigma_x when that is coarser), 360 heading bins, int16;
* ``table, 180 bins`` / ``table, 0.1 m cells``: coarser variants;
* ``sigma points (exact)``: the unscented transform, 6 casts per beam of the exact (marching)
  caster; ``sigma points (LUT)``: the same with the lookup-table caster;
* ``16 casts (LUT)``: 16 sampled poses cast with the lookup-table caster (common antithetic
  offsets, the replaced path);

against the reference: ``--samples`` (2048) exact casts per pose (marching caster, exact to float
rounding) at ``--poses`` (300) random known-free poses x 61 beams over 180 degrees on the
synthetic office (5 cm). Errors of the mean and of the standard deviation: median / p90 / p99
over all pose x beam pairs, with the reference's own standard error of the mean.

Memory and time on a 1 cm map of 20 m x 10 m (the synthetic cluttered lab, shelves, tables and
chairs on legs, at that size): for the default source, the table's size, its build time (with the progress bar the
library shows) and the process's peak-RSS growth during the build, then the time of the first
filter update (500 particles x 61 beams) after ``ParticleFilter`` construction, which builds the
table (announced) before the first update.

    .venv/bin/python benchmarks/moments.py --threads 2          # both parts (~3 min)
    .venv/bin/python benchmarks/moments.py --quick --threads 2  # 100 poses, S = 512

Writes ``benchmarks/results/moments.json``.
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
from gbptorch.models.gbp import DEFAULT_SIGMA_X  # noqa: E402
from gbptorch.models.gbp.moments import CastMoments, SigmaPointMoments, TableMoments  # noqa: E402
from gbptorch.raycast import make_caster  # noqa: E402
from gbptorch.scans import beam_angles  # noqa: E402

MAX_RANGE = 10.0


def _rss_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak() -> None:
    try:  # Linux: reset the peak-RSS counter so VmHWM is the next step's peak
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def reference(caster, poses, angles, sigma, n, gen):
    """Monte-Carlo mean / variance (P, B) from ``n`` exact casts per pose and the standard error
    of the mean."""
    means, vars_ = [], []
    for k in range(poses.shape[0]):
        e = torch.randn(n, 3, generator=gen, dtype=torch.float64) * torch.tensor(sigma, dtype=torch.float64)
        xs = poses[k].double()[None] + e
        r = caster.cast(xs.float(), angles).double().clamp(max=MAX_RANGE)
        means.append(r.mean(0))
        vars_.append(r.var(0))
    m, v = torch.stack(means), torch.stack(vars_)
    return m, v, (v / n).sqrt()


def quantiles(x: torch.Tensor) -> tuple[float, float, float]:
    q = torch.quantile(x.reshape(-1).double(), torch.tensor([0.5, 0.9, 0.99], dtype=torch.float64))
    return tuple(float(v) for v in q)


def accuracy(args, sigma) -> list[dict]:
    from gbptorch.maps import office

    grid = office()
    gen = torch.Generator().manual_seed(0)
    poses = grid.sample_free_poses(args.poses, generator=gen, clearance=0.2)
    angles = beam_angles(61)
    exact = make_caster("marching", grid, MAX_RANGE)
    lut = make_caster("lut", grid, MAX_RANGE, cache_dir=args.cache_dir)
    t0 = time.perf_counter()
    ref_m, ref_v, sem = reference(exact, poses, angles, sigma, args.samples, gen)
    print(f"reference: {args.samples} casts x {args.poses} poses in {time.perf_counter() - t0:.1f} s", flush=True)
    sources = {
        "table (default)": TableMoments(exact, sigma, dict(cache_dir=args.cache_dir)),
        "table, 180 bins": TableMoments(exact, sigma, dict(cache_dir=args.cache_dir, theta_bins=180)),
        "table, 0.1 m cells": TableMoments(exact, sigma, dict(cache_dir=args.cache_dir, cell_size=0.1)),
        "sigma points (exact)": SigmaPointMoments(exact, sigma),
        "sigma points (LUT)": SigmaPointMoments(lut, sigma),
        "16 casts (LUT)": CastMoments(lut, sigma, samples=16),
    }
    rows = []
    for name, src in sources.items():
        t0 = time.perf_counter()
        src.prepare()
        build = time.perf_counter() - t0
        m, v = src.moments(poses, angles)
        em = quantiles((m - ref_m).abs())
        es = quantiles((v.clamp_min(0).sqrt() - ref_v.sqrt()).abs())
        mb = src.table.nbytes / 1e6 if isinstance(src, TableMoments) else 0.0
        rows.append(dict(source=name, mean_median_m=em[0], mean_p90_m=em[1], mean_p99_m=em[2], std_median_m=es[0],
                         std_p90_m=es[1], std_p99_m=es[2], megabytes=mb,
                         build_s=(src.table.build_seconds if isinstance(src, TableMoments) else build)))
        print(f"  {name}: mean err median {em[0]:.4f} p90 {em[1]:.4f}, std err median {es[0]:.4f}", flush=True)
    s = quantiles(sem)
    rows.append(dict(source="reference's own standard error", mean_median_m=s[0], mean_p90_m=s[1], mean_p99_m=s[2]))
    return rows


def fine_map():
    """The cluttered lab (shelves, tables and chairs on legs) as a 20 m x 10 m room at 1 cm."""
    from gbptorch.maps import synthetic

    return synthetic.cluttered(resolution=0.01, width=20.0, height=10.0)


def memory(args) -> list[dict]:
    from gbptorch.filters import ParticleFilter
    from gbptorch.models import GBPModel
    from gbptorch.motion import OdometryMotionModel
    from gbptorch.sim import ScanSimulator

    grid = fine_map()
    print(f"fine map: {grid.shape} cells at {grid.resolution} m", flush=True)
    caster = make_caster("marching", grid, MAX_RANGE)
    rows = []
    _reset_peak()
    rss0 = _rss_mb("VmRSS")
    model = GBPModel(caster)  # the defaults; builds nothing yet
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    pf = ParticleFilter(model, OdometryMotionModel(), 500, generator=gen, grid=grid)  # builds the table(s)
    build = time.perf_counter() - t0
    peak = _rss_mb("VmHWM")
    pose = grid.sample_free_poses(1, generator=gen, clearance=0.5)[0]
    pf.initialize_gaussian(pose, torch.tensor([0.1, 0.1, 0.05]) ** 2)
    scan = ScanSimulator(caster).simulate(pose[None], beam_angles(61), generator=gen)[0]
    t0 = time.perf_counter()
    pf.update(scan)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    pf.update(scan)
    second = time.perf_counter() - t0
    tables = [s.table for s in model.hypotheses()]
    rows.append(dict(map=f"{grid.shape[1]} x {grid.shape[0]} cells at {grid.resolution} m", source="table (default)",
                     tables=len(tables), lattice_cell_m=tables[0].cell_size,
                     lattice=f"{tables[0].lattice_shape[1]} x {tables[0].lattice_shape[0]}",
                     rows=sum(t.num_rows for t in tables), table_megabytes=sum(t.nbytes for t in tables) / 1e6,
                     peak_rss_growth_mb=peak - rss0, seconds_before_first_update=build,
                     first_update_s=first, second_update_s=second))
    print(markdown_table(rows), flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--samples", type=int, default=2048)
    ap.add_argument("--cache-dir", default=None, help="table cache (default: none, so builds are timed)")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-memory", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.poses, args.samples = 100, 512
    threads = set_threads(args.threads)
    sigma = tuple(float(v) for v in DEFAULT_SIGMA_X)
    acc = [] if args.skip_accuracy else accuracy(args, sigma)
    if acc:
        print(f"\nMoment sources against {args.samples}-sample Monte Carlo (office, {args.poses} poses x 61 beams, "
              f"sigma_x {list(sigma)}, {threads} threads)\n")
        print(markdown_table(acc))
    mem = [] if args.skip_memory else memory(args)
    write_results("moments", acc + mem, extra=dict(sigma_x=list(sigma), poses=args.poses, samples=args.samples,
                                                  threads=threads))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
