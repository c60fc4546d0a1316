"""Ray-casting throughput and accuracy: exact traversal vs marching vs the lookup table.

For each map (the Stata basement and Willow Garage ROS maps when ../shared/datasets is present,
and the synthetic office), max range 10 m, two query patterns:

* ``random``: N rays from uniform free-space positions with uniform headings (``cast_rays``);
* ``poses x beams``: 1000 poses x 61 beams over 180 degrees (``cast``: the filter's pattern).

Reports rays/s (median of repeats, wall clock, ``torch.set_num_threads(2)`` by default), the
speed-up over the exact caster measured in the same run (the exact caster's random-ray rate
on the first 100k of the rays), the LUT build time and memory, and the
error vs the exact caster (median / p90 / p99, metres). Writes ``benchmarks/results/raycast.json``.

    .venv/bin/python benchmarks/raycast.py            # full run (1 M random rays)
    .venv/bin/python benchmarks/raycast.py --quick    # 100 k rays, office only, fewer repeats
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import markdown_table, set_threads, time_it, write_results  # noqa: E402
from gbptorch.maps.grid import OccupancyGrid  # noqa: E402
from gbptorch.raycast import ExactCaster, make_caster  # noqa: E402

MAX_RANGE = 10.0


def real_maps() -> list[OccupancyGrid]:
    """The Stata basement and Willow Garage maps loaded from their ROS map_server files (yaml
    thresholds; unknown cells outside the buildings stay unknown, so random rays start in known
    free space inside them), when ../shared/datasets is present."""
    from gbptorch.data.datasets import shared_datasets_dir, stata_map, willow_map

    if shared_datasets_dir() is None:
        return []
    out = []
    for load, name in ((stata_map, "stata_basement"), (willow_map, "willow")):
        grid = load()
        grid.name = name
        out.append(grid)
    return out


def synthetic_maps() -> list[OccupancyGrid]:
    try:
        from gbptorch.maps.synthetic import office
    except ImportError:
        return []
    return [office(seed=0)]


def free_rays(grid: OccupancyGrid, n: int, seed: int):
    """Grid-frame rays from uniform positions in known-free cells with uniform headings."""
    gen = torch.Generator().manual_seed(seed)
    g = grid.world_to_grid(grid.sample_free_poses(n, generator=gen))
    return g[:, 0].contiguous(), g[:, 1].contiguous(), g[:, 2].contiguous()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run: office only, 100k rays")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rays", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--maps", nargs="*", default=None, help="subset of map names")
    ap.add_argument("--json", default=None, help="output path (default benchmarks/results/raycast.json)")
    args = ap.parse_args()
    set_threads(args.threads)
    device = torch.device(args.device)
    n_rays = args.rays or (100_000 if args.quick else 1_000_000)
    repeats = args.repeats or (3 if args.quick else 5)
    maps = synthetic_maps() if args.quick else real_maps() + synthetic_maps()
    if args.maps:
        maps = [m for m in maps if m.name.split("(")[0] in args.maps or m.name in args.maps]
    angles = torch.linspace(-math.pi / 2, math.pi / 2, 61, device=device)

    rows, builds = [], []
    for grid in maps:
        grid_d = grid.to(device)
        x, y, th = (v.to(device) for v in free_rays(grid, n_rays, seed=0))
        poses = grid.sample_free_poses(1000, generator=torch.Generator().manual_seed(1)).to(device)
        exact = ExactCaster(grid_d, MAX_RANGE)
        ref_random = exact.cast_rays(x, y, th)
        ref_pb = exact.cast(poses, angles)
        casters = {"exact": exact, "marching": make_caster("marching", grid_d, MAX_RANGE)}
        t0 = time.perf_counter()
        lut = make_caster("lut", grid_d, MAX_RANGE)
        build_wall = time.perf_counter() - t0
        casters["lut"] = lut
        builds.append(dict(map=grid.name, shape=f"{grid.shape[0]}x{grid.shape[1]}", resolution=grid.resolution,
                           region=lut.region, theta_bins=lut.theta_bins, rows=lut.num_rows,
                           build_rays=(lut.num_rows - 1) * lut.theta_bins, build_s=round(build_wall, 2),
                           memory_MB=round(lut.nbytes / 1e6, 1)))
        if not args.quick:
            casters["lut+offset"] = make_caster("lut", grid_d, MAX_RANGE, offset_correction=True)
        base = {}
        for name, c in casters.items():
            for pattern in ("random", "poses x beams"):
                if pattern == "random":
                    fn = lambda c=c: c.cast_rays(x, y, th)  # noqa: E731
                    n, ref = n_rays, ref_random
                else:
                    fn = lambda c=c: c.cast(poses, angles)  # noqa: E731
                    n, ref = poses.shape[0] * angles.shape[0], ref_pb
                if name == "exact" and pattern == "random":
                    # the reference is slow: time it on the first 100k rays (its output is ref_random)
                    k = min(n, 100_000)
                    sec = time_it(lambda: exact.cast_rays(x[:k], y[:k], th[:k]), repeats=1, device=device) * n / k
                    err = np.zeros(1)
                else:
                    sec = time_it(fn, repeats=repeats if pattern == "random" else 5 * repeats, device=device)
                    err = (fn() - ref).abs().double().cpu().numpy()
                rate = n / sec
                base.setdefault(pattern, rate)
                rows.append(dict(map=grid.name, caster=name, pattern=pattern, rays=n, seconds=sec,
                                 Mrays_per_s=rate / 1e6, speedup_vs_exact=rate / base[pattern],
                                 err_median_m=float(np.median(err)), err_p90_m=float(np.percentile(err, 90)),
                                 err_p99_m=float(np.percentile(err, 99))))
                print(f"{grid.name:18s} {name:11s} {pattern:14s} {rate / 1e6:8.2f} M rays/s  "
                      f"err median {np.median(err):.2e} p99 {np.percentile(err, 99):.2e}", flush=True)
    cols = ["map", "caster", "pattern", "Mrays_per_s", "speedup_vs_exact", "err_median_m", "err_p90_m", "err_p99_m"]
    print()
    print(markdown_table(rows, cols))
    print()
    print(markdown_table(builds))
    out = write_results("raycast", rows, extra={"lut_builds": builds, "args": vars(args), "max_range": MAX_RANGE},
                        path=args.json)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
