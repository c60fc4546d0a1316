"""GBP measurement-model speed: the state-space solver and moment tables against the dense path.

What one particle-filter step costs with the GBP, split into its parts, on ``office()`` (10 m
max range), all measured side by side in one run:

* **moments** — per particle and beam the mean and variance of the cast range under the pose
  noise: one moment-table lookup (``moments="table"``) or ``S = 16`` lookup-table casts and
  their sample moments (the path before moment tables);
* **GP** — ``log p(z | local GBP)`` from those moments: the state-space (Kalman) solver
  (Numba kernel; and its PyTorch reference) or the dense ``B x B`` solvers (the precision form,
  the default before the state-space solver, and the covariance form). The dense solvers are
  timed on as many particles as fit a few seconds and scaled linearly in P (their cost is
  exactly linear in P; the rows say so);
* **PF step** — ``ParticleFilter.predict`` + ``update`` (likelihood, normalisation,
  systematic resampling every step) with the GBP, moment table + state-space solver, against the
  pre-issue configuration (16 LUT casts + dense precision solver), at 10,000 particles x 181
  beams (180 degrees) and 1,000 particles x 1,440 beams (a 0.25 degree, 360 degree scanner).

Also: the log-log slope of the time in B from 61 to 1,440 beams (P = 1,000, 360 degree scans),
and the agreement of the solvers on the benchmark data (float64 relative difference).

Targets (issue 7; 2-core CPU): PF step at 10,000 x 181 >= 10 Hz; 1,000 x 1,440 <= 0.5 s per
step; slope in B <= 1.1.

Usage::

    .venv/bin/python benchmarks/gbp.py            # everything (~3 minutes on 2 cores)
    .venv/bin/python benchmarks/gbp.py --quick    # fewer sizes
    options: --threads N (default 2), --json PATH (default benchmarks/results/gbp.json),
             --cache-dir DIR (moment table and lookup table, default outputs/cache)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine_info, markdown_table, set_threads, write_json  # noqa: E402
from gbptorch.filters import ParticleFilter  # noqa: E402
from gbptorch.maps.synthetic import office  # noqa: E402
from gbptorch.models.gbp import GBPModel, _replicate_mean_var  # noqa: E402
from gbptorch.motion import OdometryMotionModel  # noqa: E402
from gbptorch.raycast import MomentTable, make_caster  # noqa: E402
from gbptorch.scans import LaserScan, beam_angles  # noqa: E402

MAX_RANGE = 10.0
TRUE_POSE = torch.tensor([[3.0, 7.0, 0.3]])  # office corridor, looking along it
DENSE_BUDGET_S = 4.0  # time the dense solvers on at most this long a batch, then scale in P


def best_time(fn, repeat: int = 5, budget: float = 10.0) -> float:
    """Minimum wall time of ``fn()`` over ``repeat`` runs after one warm-up (the least disturbed
    by other processes on a shared machine)."""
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


def make_scan(caster, angles) -> LaserScan:
    g = torch.Generator().manual_seed(1)
    z = caster.cast(TRUE_POSE, angles)[0]
    z = torch.where(z >= MAX_RANGE, torch.full_like(z, math.inf), z + 0.01 * torch.randn(z.shape, generator=g))
    return LaserScan(z, angles, 0.05, MAX_RANGE)


def particles(grid, p: int) -> torch.Tensor:
    """The first ``p`` of a fixed draw of 10,000 poses near the truth (tracking-like spread)."""
    g = torch.Generator().manual_seed(123)
    base = TRUE_POSE.expand(10000, 3) + torch.randn(10000, 3, generator=g) * torch.tensor([0.3, 0.3, 0.1])
    return base[:p].contiguous()


def angles_for(b: int, fov: float) -> torch.Tensor:
    if fov >= 2 * math.pi - 1e-9:  # a full turn: B beams 360/B degrees apart
        return (torch.arange(b, dtype=torch.float64) * (2 * math.pi / b) - math.pi).float()
    return beam_angles(b, fov)


def gp_rows(models: dict, scan: LaserScan, mean: torch.Tensor, var: torch.Tensor, s: int, p_full: int) -> list:
    """Time each solver's ``log p(z | moments)`` (dense ones on a sub-batch, scaled in P)."""
    rows = []
    ref = None
    for name, model in models.items():
        dense = name.startswith("dense")
        p = mean.shape[0]
        if dense:  # how many particles fit the budget: time 8, scale
            t8 = best_time(lambda: model._score(scan, mean[:8], var[:8], s, None, None), repeat=1, budget=30)
            p = int(max(8, min(p, DENSE_BUDGET_S / max(t8 / 8, 1e-9))))
        m, v = mean[:p], var[:p]
        t = best_time(lambda: model._score(scan, m, v, s, None, None), repeat=3 if dense else 5)
        ll = model._score(scan, m[:64], v[:64], s, None, None)
        if ref is None:
            ref = ll
        rel = float(((ll - ref) / ref.abs().clamp_min(1e-12)).abs().max())
        rows.append(dict(solver=name, P=p_full, timed_P=p, seconds=t * p_full / p, scaled=p != p_full,
                         per_particle_us=1e6 * t / p, rel_diff_to_first=rel))
    return rows


def pf_step_time(model, grid, scan: LaserScan, p: int, steps: int = 6) -> float:
    """Median wall time of ``predict`` + ``update`` (resampling every step) over ``steps`` steps."""
    pf = ParticleFilter(model, OdometryMotionModel(0.01, 0.01, 0.01, 0.01), p, ess_threshold=1.0,
                        generator=torch.Generator().manual_seed(0), grid=grid)
    pf.initialize_gaussian(TRUE_POSE[0], torch.diag(torch.tensor([0.1, 0.1, 0.05]) ** 2))
    odom = torch.tensor([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]])
    pf.predict(odom[0], odom[1])
    pf.update(scan)  # warm-up (compiles the kernels, fills the caches)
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
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "gbp.json"))
    ap.add_argument("--cache-dir", default="outputs/cache")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    grid = office()
    lut = make_caster("lut", grid, MAX_RANGE, cache_dir=args.cache_dir)
    t0 = time.perf_counter()
    table = MomentTable(grid, MAX_RANGE, sigma_x=(0.05, 0.05, 0.02), cache_dir=args.cache_dir)
    table_s = time.perf_counter() - t0
    print(f"moment table: {table.num_rows} rows x {table.theta_bins} bins, {table.nbytes / 1e6:.0f} MB, "
          f"{'from cache' if table.from_cache else f'built in {table_s:.1f} s'}", flush=True)

    fast = GBPModel(lut, samples=16, moments=table)                  # moment table + state space
    casts = GBPModel(lut, samples=16)                                # 16 LUT casts + state space
    old = GBPModel(lut, samples=16, solver="precision", distance="chordal")  # the pre-issue default
    solvers = {"state_space (numba)": fast,
               "state_space (torch reference)": GBPModel(lut, samples=16, moments=table),
               "dense precision (pre-issue default)": GBPModel(lut, samples=16, solver="precision"),
               "dense covariance": GBPModel(lut, samples=16, solver="covariance")}
    os.environ.setdefault("GBPTORCH_NUMBA", "1")

    # ------------------------------------------------------------ A. moments: table vs casts
    moment_rows = []
    sizes = [(1000, 61), (10000, 181), (1000, 1440)] if not args.quick else [(1000, 61), (2000, 181)]
    for p, b in sizes:
        fov = 2 * math.pi if b == 1440 else math.pi
        a = angles_for(b, fov)
        poses = particles(grid, p)
        sensor = fast.sensor_poses(poses)
        t_tab = best_time(lambda: table.moments(sensor, a))
        xs = casts.sample_poses(poses)
        t_cast = best_time(lambda: _replicate_mean_var(casts.cast_samples(xs, a, MAX_RANGE)), repeat=3)
        moment_rows.append(dict(P=p, B=b, table_s=t_tab, casts16_s=t_cast, speedup=t_cast / t_tab,
                                table_M_per_s=p * b / t_tab / 1e6))
        print(f"moments P={p} B={b}: table {t_tab:.4f} s, 16 casts {t_cast:.4f} s ({t_cast / t_tab:.1f}x)", flush=True)

    # ------------------------------------------------------------ B. GP part vs B (and the slope)
    gp_rows_all = []
    bs = (61, 181, 361, 721, 1440) if not args.quick else (61, 181, 361)
    p = 1000
    for b in bs:
        a = angles_for(b, 2 * math.pi)
        scan = make_scan(lut, a)
        poses = particles(grid, p)
        mean, var = table.moments(fast.sensor_poses(poses), a)
        mean, var = mean.double(), var.double()
        torch_ref = solvers["state_space (torch reference)"]
        os.environ["GBPTORCH_NUMBA"] = "1"
        rows = []
        for name, model in solvers.items():
            if name == "state_space (torch reference)":
                os.environ["GBPTORCH_NUMBA"] = "0"
            r = gp_rows({name: model}, scan, mean, var, 16, p)[0]
            os.environ["GBPTORCH_NUMBA"] = "1"
            rows.append(r)
        ll_fast = fast._score(scan, mean[:64], var[:64], 16, None, None)
        for r, (name, model) in zip(rows, solvers.items()):
            if name == "state_space (torch reference)":
                os.environ["GBPTORCH_NUMBA"] = "0"
            ll = model._score(scan, mean[:64], var[:64], 16, None, None)
            os.environ["GBPTORCH_NUMBA"] = "1"
            r["rel_diff_to_numba"] = float(((ll - ll_fast) / ll_fast.abs()).abs().max())
            r["B"] = b
            r.pop("rel_diff_to_first", None)
        gp_rows_all += rows
        print("GP B=%d: " % b + ", ".join(f"{r['solver']} {r['seconds']:.4f} s" for r in rows), flush=True)
    del torch_ref

    # ------------------------------------------------------------ C. the full PF step
    step_rows = []
    cases = [(10000, 181, math.pi), (1000, 1440, 2 * math.pi)] if not args.quick else [(2000, 181, math.pi)]
    for p, b, fov in cases:
        a = angles_for(b, fov)
        scan = make_scan(lut, a)
        t_new = pf_step_time(fast, grid, scan, p)
        t_casts = pf_step_time(casts, grid, scan, p)
        # the pre-issue configuration on a sub-batch (linear in P), scaled
        p_old = max(50, min(p, int(p * DENSE_BUDGET_S / max(1e-9, 50 * pf_step_time(old, grid, scan, 50, 2) / 50 * p))))
        t_old = pf_step_time(old, grid, scan, p_old, 3) * p / p_old
        step_rows.append(dict(P=p, B=b, fov_deg=round(math.degrees(fov)), table_state_space_s=t_new,
                              hz=1.0 / t_new, casts16_state_space_s=t_casts, pre_issue_s=t_old,
                              pre_issue_timed_P=p_old, speedup_vs_pre_issue=t_old / t_new))
        print(f"PF step P={p} B={b}: table+state space {t_new:.4f} s ({1 / t_new:.1f} Hz); 16 casts+state space "
              f"{t_casts:.4f} s; pre-issue (casts+dense precision) {t_old:.3f} s "
              f"(timed on {p_old} particles, scaled)", flush=True)

    # ------------------------------------------------------------ D. the 360-degree wrap
    # the state-space solver cuts the circle between the last and the first beam (unwrapped arc
    # length); the dense solvers keep it closed (chordal, or the wrapped arc): how much does it
    # change log p(z | x) on a 360-beam scan?
    a360 = angles_for(360, 2 * math.pi)
    scan360 = make_scan(lut, a360)
    poses = particles(grid, 200)
    mean, var = table.moments(fast.sensor_poses(poses), a360)
    mean, var = mean.double(), var.double()
    ll_ss = fast._score(scan360, mean, var, 16, None, None)
    wrap_rows = []
    for dist in ("chordal", "arc"):
        dense = GBPModel(lut, samples=16, distance=dist, solver="covariance")
        ll_d = dense._score(scan360, mean, var, 16, None, None)
        diff = (ll_ss - ll_d).abs()
        order_ss, order_d = torch.argsort(ll_ss, descending=True), torch.argsort(ll_d, descending=True)
        wrap_rows.append(dict(dense_distance=dist, median_abs_diff_nats=float(diff.median()),
                              max_abs_diff_nats=float(diff.max()),
                              median_rel_diff=float((diff / ll_d.abs()).median()),
                              same_best_pose=bool(order_ss[0] == order_d[0]),
                              top10_overlap=len(set(order_ss[:10].tolist()) & set(order_d[:10].tolist()))))
    print("wrap (360 beams, 200 poses): " + "; ".join(f"vs dense {r['dense_distance']}: median |diff| "
                                                     f"{r['median_abs_diff_nats']:.3f} nats" for r in wrap_rows), flush=True)

    # slopes in B at P = 1000 (360 degree scans)
    full_b = []
    for b in bs:
        a = angles_for(b, 2 * math.pi)
        full_b.append(pf_step_time(fast, grid, make_scan(lut, a), 1000))
    gp_ss = [r["seconds"] for r in gp_rows_all if r["solver"] == "state_space (numba)"]
    slopes = {"PF step time vs B (P=1000, table + state space)": slope(bs, full_b),
              "GP time vs B (P=1000, state space, numba)": slope(bs, gp_ss),
              "GP time vs B (P=1000, dense precision)": slope(bs, [r["seconds"] for r in gp_rows_all
                                                                    if r["solver"].startswith("dense precision")])}
    # ------------------------------------------------------------ tables
    print()
    print(f"GBP benchmark, office(), max range {MAX_RANGE} m, {torch.get_num_threads()} torch threads "
          f"(Numba the same), torch {torch.__version__}")
    print("\n### Moments per (particle, beam): moment table vs 16 LUT casts\n")
    print(markdown_table(moment_rows))
    print("\n### log p(z | local GBP) from the moments, P = 1000, 360-degree scans (dense rows timed on "
          "timed_P particles and scaled)\n")
    print(markdown_table(gp_rows_all, ["B", "solver", "seconds", "per_particle_us", "timed_P", "rel_diff_to_numba"]))
    print("\n### 360-degree scan, 360 beams: state space (circle cut between last and first beam) vs "
          "dense closed-circle solvers, 200 poses\n")
    print(markdown_table(wrap_rows))
    print("\n### Full particle-filter step (predict + update + resample)\n")
    print(markdown_table(step_rows))
    print()
    for k, v in slopes.items():
        print(f"log-log slope, {k}: {v:.2f}")
    print("PF step time vs B (P=1000): " + ", ".join(f"B={b}: {t:.4f} s" for b, t in zip(bs, full_b)))
    out = dict(benchmark="gbp", machine=machine_info(), map="office()", range_max=MAX_RANGE, quick=args.quick,
               moment_table=dict(rows=table.num_rows, bins=table.theta_bins, megabytes=table.nbytes / 1e6,
                                 build_s=table.build_seconds, from_cache=table.from_cache),
               moments=moment_rows, gp=gp_rows_all, pf_step=step_rows, slopes=slopes, wrap=wrap_rows,
               pf_step_vs_B=dict(zip([str(b) for b in bs], full_b)),
               targets={"pf_step_10000x181_hz>=10": step_rows[0]["hz"] >= 10 if not args.quick else None,
                        "pf_step_1000x1440_s<=0.5": (step_rows[1]["table_state_space_s"] <= 0.5
                                                     if not args.quick else None),
                        "slope_B<=1.1": slopes["PF step time vs B (P=1000, table + state space)"] <= 1.1})
    path = write_json(out, args.json)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
