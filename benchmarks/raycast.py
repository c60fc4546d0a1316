"""Ray-casting throughput and accuracy: exact traversal vs marching vs the lookup table.

For each map (the Stata basement and Willow Garage ROS maps when ../shared/datasets is present,
and the synthetic office), max range 10 m, three query patterns:

* ``random``: N rays from uniform free-space positions with uniform headings (``cast_rays``);
* ``1000x61``: 1000 poses x 61 beams over 180 degrees (``cast``: the filter's pattern);
* ``10000x181``: 10000 poses x 181 beams over 180 degrees (``cast``).

Reports rays/s (median of repeats, or the minimum with ``--stat min``, wall clock, ``torch.set_num_threads(2)`` by default), the
speed-up over the exact caster measured in the same run (the exact caster's rates other than
1000x61 are timed on the first ~100k rays), the LUT build time and memory, and the error vs the
exact caster (median / p90 / p99, metres; poses x beams: over the rays of the first 1000 poses).
The lookup-table casters have two implementations, timed back to back on the same queries: the
fused Numba kernel (``path=numba``, the default on the CPU) and the eager-torch reference
(``path=torch``, ``GBPTORCH_NUMBA=0``); ``numba_vs_torch`` is their speed ratio, and their
outputs must be identical (``identical``, checked). Writes ``benchmarks/results/raycast.json``.

    .venv/bin/python benchmarks/raycast.py            # full run (1 M random rays)
    .venv/bin/python benchmarks/raycast.py --quick    # 100 k rays, office only, fewer repeats
    .venv/bin/python benchmarks/raycast.py --casters lut lut+offset   # only the lookup tables
    .venv/bin/python benchmarks/raycast.py --stat min --cache-dir /tmp/luts   # on a loaded machine
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import markdown_table, set_threads, time_it, write_results  # noqa: E402
from gbptorch.maps.grid import OccupancyGrid  # noqa: E402
from gbptorch._jit import HAVE_NUMBA  # noqa: E402
from gbptorch.raycast import ExactCaster, make_caster  # noqa: E402

MAX_RANGE = 10.0
# poses x beams patterns: name -> (poses, beams over 180 degrees)
POSE_PATTERNS = {"1000x61": (1000, 61), "10000x181": (10000, 181)}
ERR_POSES = 1000  # errors of the poses x beams patterns: over the rays of the first 1000 poses
CASTER_NAMES = ("exact", "marching", "lut", "lut+offset")


def timed(fn, repeats: int, device, stat: str = "median") -> float:
    """Seconds per call of ``fn``: the median (``time_it``) or the minimum of ``repeats`` calls
    after a warm-up (``stat="min"``: robust to other processes stalling this one's threads on a
    shared machine)."""
    if stat == "median":
        return time_it(fn, repeats=repeats, device=device)
    fn()
    return min(time_it(fn, repeats=1, warmup=0, device=device) for _ in range(repeats))


@contextlib.contextmanager
def numba_disabled():
    """Run the block with ``GBPTORCH_NUMBA=0`` (the casters' torch reference paths)."""
    old = os.environ.get("GBPTORCH_NUMBA")
    os.environ["GBPTORCH_NUMBA"] = "0"
    try:
        yield
    finally:
        if old is None:
            del os.environ["GBPTORCH_NUMBA"]
        else:
            os.environ["GBPTORCH_NUMBA"] = old


def real_maps() -> list[OccupancyGrid]:
    """The Stata basement and Willow Garage maps loaded from their ROS map_server files (yaml
    thresholds; unknown cells outside the buildings stay unknown, so random rays start in known
    free space inside them), when ../shared/datasets is present."""
    from gbptorch.data.datasets import shared_datasets_dir, stata_map, willow_map

    if shared_datasets_dir() is None:
        return []
    out = []
    for load, name in ((stata_map, "stata_basement"), (willow_map, "willow")):
        grid = load(occupied_thresh=None)  # the yamls' thresholds, as the numbers in docs/benchmarks.md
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
    ap.add_argument("--casters", nargs="*", default=None, choices=CASTER_NAMES,
                    help="subset of casters (default: all; lut+offset not with --quick)")
    ap.add_argument("--stat", choices=("median", "min"), default="median",
                    help="per-call time statistic over the repeats (min: for a loaded machine)")
    ap.add_argument("--cache-dir", default=None,
                    help="on-disk cache of the lookup tables (build_s is then the first build's time)")
    ap.add_argument("--json", default=None, help="output path (default benchmarks/results/raycast.json)")
    args = ap.parse_args()
    set_threads(args.threads)
    device = torch.device(args.device)
    n_rays = args.rays or (100_000 if args.quick else 1_000_000)
    repeats = args.repeats or (3 if args.quick else 5)
    maps = synthetic_maps() if args.quick else real_maps() + synthetic_maps()
    if args.maps:
        maps = [m for m in maps if m.name.split("(")[0] in args.maps or m.name in args.maps]
    wanted = args.casters or [c for c in CASTER_NAMES if not (args.quick and c == "lut+offset")]
    # the Numba kernels run for CPU tensors only: elsewhere both paths are the torch one
    compare_paths = HAVE_NUMBA and device.type == "cpu" and os.environ.get("GBPTORCH_NUMBA", "1") != "0"

    rows, builds, paired = [], [], []
    for grid in maps:
        grid_d = grid.to(device)
        x, y, th = (v.to(device) for v in free_rays(grid, n_rays, seed=0))
        queries = {"random": (x, y, th)}
        for pattern, (n_poses, n_beams) in POSE_PATTERNS.items():
            poses = grid.sample_free_poses(n_poses, generator=torch.Generator().manual_seed(1)).to(device)
            queries[pattern] = (poses, torch.linspace(-math.pi / 2, math.pi / 2, n_beams, device=device))
        print(f"{grid.name}: exact references, lookup-table build ...", flush=True)
        exact = ExactCaster(grid_d, MAX_RANGE)
        refs = {pattern: (exact.cast_rays(*q) if pattern == "random" else exact.cast(q[0][:ERR_POSES], q[1]))
                for pattern, q in queries.items()}
        casters = {}
        if "exact" in wanted:
            casters["exact"] = exact
        if "marching" in wanted:
            casters["marching"] = make_caster("marching", grid_d, MAX_RANGE)
        with contextlib.ExitStack() as stack:  # the second table loads the first's build
            cache = args.cache_dir or stack.enter_context(tempfile.TemporaryDirectory())
            t0 = time.perf_counter()
            lut = make_caster("lut", grid_d, MAX_RANGE, cache_dir=cache)
            build_wall = time.perf_counter() - t0
            if "lut" in wanted:
                casters["lut"] = lut
            if "lut+offset" in wanted:
                casters["lut+offset"] = make_caster("lut", grid_d, MAX_RANGE, offset_correction=True, cache_dir=cache)
        builds.append(dict(map=grid.name, shape=f"{grid.shape[0]}x{grid.shape[1]}", resolution=grid.resolution,
                           region=lut.region, theta_bins=lut.theta_bins, rows=lut.num_rows,
                           build_rays=(lut.num_rows - 1) * lut.theta_bins,
                           build_s=round(lut.build_seconds if lut.from_cache else build_wall, 2),
                           from_cache=lut.from_cache, memory_MB=round(lut.nbytes / 1e6, 1)))
        base = {}
        for name, c in casters.items():
            paths = ("numba", "torch") if name.startswith("lut") and compare_paths else ("torch",)
            for pattern, q in queries.items():
                ref = refs[pattern]
                fn = (lambda c=c, q=q: c.cast_rays(*q)) if pattern == "random" else (lambda c=c, q=q: c.cast(*q))
                n = q[0].numel() if pattern == "random" else q[0].shape[0] * q[1].shape[0]
                reps = repeats if pattern != "1000x61" else 5 * repeats
                outs, by_path = {}, {}
                for path in paths:
                    ctx = numba_disabled() if path == "torch" and name.startswith("lut") else contextlib.nullcontext()
                    with ctx:
                        if name == "exact" and pattern != "1000x61":
                            # the reference is slow: time it on the first ~100k rays (its output is the reference)
                            if pattern == "random":
                                k = min(n, 100_000)
                                sub = lambda: exact.cast_rays(x[:k], y[:k], th[:k])  # noqa: E731
                            else:
                                m = max(1, 100_000 // q[1].shape[0])
                                k = m * q[1].shape[0]
                                sub = lambda: exact.cast(q[0][:m], q[1])  # noqa: E731
                            sec = timed(sub, 1, device, args.stat) * n / k
                            out = ref if pattern == "random" else exact.cast(q[0][:ERR_POSES], q[1])
                        else:
                            sec = timed(fn, reps, device, args.stat)
                            out = fn()
                    outs[path] = out
                    err = (out[:ref.shape[0]] - ref).abs().double().cpu().numpy()
                    rate = n / sec
                    base.setdefault(pattern, rate)
                    row = dict(map=grid.name, caster=name, path=path, pattern=pattern, rays=n, seconds=sec,
                               Mrays_per_s=rate / 1e6, speedup_vs_exact=rate / base[pattern],
                               err_median_m=float(np.median(err)), err_p90_m=float(np.percentile(err, 90)),
                               err_p99_m=float(np.percentile(err, 99)))
                    by_path[path] = row
                    rows.append(row)
                    print(f"{grid.name:18s} {name:11s} {path:6s} {pattern:10s} {rate / 1e6:8.2f} M rays/s  "
                          f"err median {np.median(err):.2e} p99 {np.percentile(err, 99):.2e}", flush=True)
                if len(by_path) == 2:
                    same = bool(torch.equal(outs["numba"], outs["torch"]))
                    ratio = by_path["numba"]["Mrays_per_s"] / by_path["torch"]["Mrays_per_s"]
                    for row in by_path.values():
                        row.update(numba_vs_torch=ratio, identical=same)
                    paired.append(dict(map=grid.name, caster=name, pattern=pattern,
                                       numba_Mrays_per_s=by_path["numba"]["Mrays_per_s"],
                                       torch_Mrays_per_s=by_path["torch"]["Mrays_per_s"], numba_vs_torch=ratio,
                                       identical=same))
                    print(f"{'':18s} {name:11s} numba / torch = {ratio:.2f}x, identical: {same}", flush=True)
    cols = ["map", "caster", "path", "pattern", "Mrays_per_s", "speedup_vs_exact", "err_median_m", "err_p90_m",
            "err_p99_m"]
    print()
    print(markdown_table(rows, cols))
    if paired:
        print("\nLookup table, Numba kernel vs torch reference (same run, same queries):\n")
        print(markdown_table(paired))
    print()
    print(markdown_table(builds))
    out = write_results("raycast", rows, extra={"lut_builds": builds, "lut_numba_vs_torch": paired,
                                                "args": vars(args), "range_max": MAX_RANGE}, path=args.json)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
