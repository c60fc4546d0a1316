"""Pose tracking on the Intel Research Lab log with raw odometry, scored against the corrected poses.

The map is built with :func:`gbptorch.mapping.build_map` from the corrected CARMEN log and its
corrected (GMapping) poses; a particle filter then tracks the robot along the same log with the
*raw* wheel odometry (``intel-odometry-raw.csv``) and the logged scans (subsampled), starting at
the first corrected pose with small noise. Errors are the filter's mean pose against the corrected
pose of every scan.

Caveat: the map comes from the same log (and its poses), so this is a consistency check, not an
independent benchmark. ``--split evenodd`` builds the map from the even scans and localises on
the odd ones (odometry composed over two records), which removes the exact scan-map reuse.

Usage::

    .venv/bin/python benchmarks/intel_tracking.py                       # LF model, all scans
    .venv/bin/python benchmarks/intel_tracking.py --split evenodd --seeds 0 1 2
    .venv/bin/python benchmarks/intel_tracking.py --model beam --json out.json

Needs the shared data sets (``$GBPTORCH_DATASETS`` or ``../shared/datasets``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gbptorch.data.carmen import to_laser_scan  # noqa: E402
from gbptorch.data.datasets import INTEL_INIT_STD, INTEL_MOTION_NOISE, intel_raw_odometry, read_intel  # noqa: E402
from gbptorch.filters import ParticleFilter  # noqa: E402
from gbptorch.geometry import wrap_angle  # noqa: E402
from gbptorch.mapping import build_map  # noqa: E402
from gbptorch.models import BeamModel, LikelihoodFieldModel  # noqa: E402
from gbptorch.motion import OdometryMotionModel  # noqa: E402
from gbptorch.raycast import make_caster  # noqa: E402

#: motion noise for the Intel robot: per-step raw-vs-corrected increments differ by a median
#: 5 cm / 0.045 rad (p99 17 cm / 0.17 rad) for median steps of 0.67 m and 0.42 rad of turning.


def load(split: str):
    log = read_intel().flaser
    scans = to_laser_scan(log)
    odom = intel_raw_odometry().poses
    gt = log.laser_poses
    n = len(log)
    if split == "all":
        map_idx, loc_idx = torch.arange(n), torch.arange(n)
    elif split == "evenodd":
        map_idx, loc_idx = torch.arange(0, n, 2), torch.arange(1, n, 2)
    else:
        raise ValueError(f"split must be 'all' or 'evenodd', got {split!r}")
    return scans, odom, gt, map_idx, loc_idx


def make_model(name: str, grid, max_range: float = 40.0):
    if name == "lf":
        return LikelihoodFieldModel(grid, z_hit=0.9, z_rand=0.1, sigma_hit=0.1, max_dist=2.0)
    if name == "beam":
        return BeamModel(make_caster("marching", grid, max_range), sigma_hit=0.1)
    raise ValueError(f"model must be 'lf' or 'beam', got {name!r}")


def track(model, grid, scans, odom, gt, idx, particles: int = 500, beams: int = 61, seed: int = 0):
    """Run the filter over the scans ``idx`` -> (estimates (T, 3) float64, seconds, filter)."""
    sub = scans.subsample(beams)
    pf = ParticleFilter(model, OdometryMotionModel(**INTEL_MOTION_NOISE), particles,
                        generator=torch.Generator().manual_seed(seed), grid=grid)
    idx = [int(i) for i in idx]
    pf.initialize_gaussian(gt[idx[0]], torch.tensor(INTEL_INIT_STD, dtype=torch.float64) ** 2)
    t0 = time.perf_counter()
    est = pf.run(odom, sub, idx)
    return est, time.perf_counter() - t0, pf


def dead_reckoning(odom, gt, idx):
    """Raw odometry alone, anchored at the first corrected pose: ``(T, 3)`` float64."""
    from gbptorch.geometry import compose, relative

    idx = torch.as_tensor(idx)
    rel = relative(odom[idx[0]].expand(len(idx), 3), odom[idx])
    return compose(gt[idx[0]].expand(len(idx), 3), rel)


def errors(est, gt) -> dict:
    pos = torch.linalg.vector_norm(est[:, :2] - gt[:, :2], dim=-1)
    head = wrap_angle(est[:, 2] - gt[:, 2]).abs()
    q = torch.tensor([0.5, 0.95], dtype=torch.float64)
    pm, p95 = pos.quantile(q).tolist()
    hm, h95 = head.quantile(q).tolist()
    return dict(pos_mean=float(pos.mean()), pos_median=pm, pos_p95=p95, pos_max=float(pos.max()),
                head_mean=float(head.mean()), head_median=hm, head_p95=h95, head_max=float(head.max()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", choices=("lf", "beam"), default="lf")
    ap.add_argument("--split", choices=("all", "evenodd"), default="all")
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--beams", type=int, default=61)
    ap.add_argument("--steps", type=int, default=0, help="only the first N localisation scans (0: all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    scans, odom, gt, map_idx, loc_idx = load(args.split)
    if args.steps:
        loc_idx = loc_idx[: args.steps]
    t0 = time.perf_counter()
    grid = build_map(scans[map_idx], gt[map_idx], name="intel").grid
    t_map = time.perf_counter() - t0
    w, h = grid.size_m
    print(f"map: {grid.shape[1]} x {grid.shape[0]} cells ({w:.1f} m x {h:.1f} m) from {len(map_idx)} scans "
          f"in {t_map:.1f} s")
    model = make_model(args.model, grid)
    dr = errors(dead_reckoning(odom, gt, loc_idx), gt[loc_idx])
    print(f"raw odometry alone: position mean {dr['pos_mean']:.2f} / p95 {dr['pos_p95']:.2f} / max "
          f"{dr['pos_max']:.2f} m; heading mean {math.degrees(dr['head_mean']):.1f} deg")
    runs = []
    for seed in args.seeds:
        est, secs, pf = track(model, grid, scans, odom, gt, loc_idx, args.particles, args.beams, seed)
        e = errors(est, gt[loc_idx])
        e.update(seed=seed, seconds=secs, ms_per_step=1000 * secs / len(loc_idx),
                 reinitializations=pf.num_reinitializations)
        runs.append(e)
        print(f"seed {seed}: position mean {e['pos_mean']:.3f} / median {e['pos_median']:.3f} / "
              f"p95 {e['pos_p95']:.3f} / max {e['pos_max']:.3f} m; heading mean {math.degrees(e['head_mean']):.2f} / "
              f"median {math.degrees(e['head_median']):.2f} / p95 {math.degrees(e['head_p95']):.2f} deg; "
              f"{e['ms_per_step']:.1f} ms/step")
    out = dict(model=args.model, split=args.split, particles=args.particles, beams=args.beams,
               steps=len(loc_idx), map_seconds=t_map, map_shape=list(grid.shape), dead_reckoning=dr, runs=runs)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
