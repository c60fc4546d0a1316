"""Moment table: accuracy vs a large Monte-Carlo reference, build cost, and lookup speed vs S=16 casts.

The GBP needs, per particle and beam, the mean and variance of the cast range under the pose
noise ``x_s ~ N(x, diag(sigma_x^2))`` (sigma_x = 0.05 m, 0.05 m, 0.02 rad). This script compares
:class:`gbptorch.raycast.MomentTable` with

* the reference: ``--samples`` (2048) exact casts (:class:`~gbptorch.raycast.ExactCaster`) per
  pose, at ``--poses`` (300) random known-free poses x 61 beams over 180 degrees; its own
  standard error is reported next to the errors;
* what the table replaces: 16 sampled poses cast with the lookup-table caster
  (``make_caster("lut", grid, 10.0)``) and their sample mean / variance;

on the synthetic office map and on the Intel map built from its corrected log (when
../shared/datasets is present). Errors are |table - reference| of the mean, of the standard
deviation and of ``log(var + 1e-4)`` (the GBP's noise-GP target), median / p90 / p99 over all
pose x beam pairs, for the lookup variants (trilinear default, nearest cell and bin, nearest +
offset correction) and a 2 x 2 supersampled build (office only by default: 4x the build). Build
time, table size and the build's peak extra memory per map; lookups/s at P=10000 x B=181 for the
Numba kernel, the torch reference and the S=16 LUT path, side by side, same poses, same process.
Writes ``benchmarks/results/moments.json``.

    .venv/bin/python benchmarks/moments.py                 # office + Intel; lookups at 1 and 2 threads
    .venv/bin/python benchmarks/moments.py --quick         # office only, 100 poses, S=512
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

from benchmarks.common import markdown_table, set_threads, time_it, write_results  # noqa: E402
from gbptorch.raycast import ExactCaster, MomentTable, make_caster  # noqa: E402
from gbptorch.scans import beam_angles  # noqa: E402

MAX_RANGE = 10.0
SIGMA = (0.05, 0.05, 0.02)


def load_maps(names):
    from gbptorch.maps import office

    out = []
    if "office" in names:
        g = office()
        g.name = "office"
        out.append(g)
    if "intel" in names:
        from gbptorch.data.datasets import shared_datasets_dir

        if shared_datasets_dir() is None:
            print("intel: ../shared/datasets absent, skipped")
        else:
            from gbptorch.data.carmen import to_laser_scan
            from gbptorch.data.datasets import read_intel
            from gbptorch.mapping import build_map

            log = read_intel().flaser
            out.append(build_map(to_laser_scan(log), log.laser_poses, name="intel").grid)
    return out


def _rss_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def build_table(grid, cache_dir, **kw):
    """(table, wall seconds, growth of the peak RSS during the build in MB: the table plus the
    build's working set, where it is not served by memory the process already holds)."""
    try:  # reset the peak-RSS counter (Linux), so VmHWM is this build's peak
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    before = _rss_mb("VmRSS")
    t0 = time.perf_counter()
    mt = MomentTable(grid, MAX_RANGE, SIGMA, cache_dir=cache_dir, **kw)
    wall = time.perf_counter() - t0
    return mt, wall, _rss_mb("VmHWM") - before


def offsets(samples: int, seed: int) -> torch.Tensor:
    e = torch.randn(samples, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return e * torch.tensor(SIGMA, dtype=torch.float64)


def sampled_moments(caster, poses, angles, e, chunk_rays: int = 1 << 21):
    """Sample mean and variance ``(P, B)`` of casts at ``pose + e_s`` (``e (S, 3)``), float64."""
    s, b = e.shape[0], angles.shape[0]
    per = max(1, chunk_rays // (s * b))
    means, varis = [], []
    for i in range(0, poses.shape[0], per):
        p = poses[i:i + per]
        xs = (p[:, None, :] + e[None].to(p)).reshape(-1, 3)
        r = caster.cast(xs, angles.to(p)).to(torch.float64).clamp(max=MAX_RANGE).reshape(p.shape[0], s, b)
        means.append(r.mean(1))
        varis.append(r.var(1))
    return torch.cat(means), torch.cat(varis)


def errors(mean, var, ref_mean, ref_var) -> dict:
    out = {}
    parts = {"mean": (mean - ref_mean).abs(),
             "std": (var.clamp(min=0).sqrt() - ref_var.sqrt()).abs(),
             "logvar": (torch.log(var.clamp(min=0) + 1e-4) - torch.log(ref_var + 1e-4)).abs()}
    for name, e in parts.items():
        e = e.reshape(-1).to(torch.float64)
        for q, tag in ((0.5, "med"), (0.9, "p90"), (0.99, "p99")):
            out[f"{name}_{tag}"] = float(torch.quantile(e, q))
    return out


def numba_disabled_call(fn):
    old = os.environ.get("GBPTORCH_NUMBA")
    os.environ["GBPTORCH_NUMBA"] = "0"
    try:
        return fn()
    finally:
        if old is None:
            del os.environ["GBPTORCH_NUMBA"]
        else:
            os.environ["GBPTORCH_NUMBA"] = old


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="office only, 100 poses, S=512, no supersampled build")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                    help="torch / numba thread counts for the lookup timings")
    ap.add_argument("--build-threads", type=int, default=1,
                    help="threads for the builds and the reference (1: on this shared 2-core machine two "
                         "threads made the build 10x slower)")
    ap.add_argument("--maps", nargs="*", default=["office", "intel"])
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--samples", type=int, default=2048)
    ap.add_argument("--theta-bins", type=int, default=360)
    ap.add_argument("--supersample-maps", nargs="*", default=["office"],
                    help="maps that also get a supersample=2 build (4x the rays)")
    ap.add_argument("--lookup-poses", type=int, default=10000)
    ap.add_argument("--lookup-beams", type=int, default=181)
    ap.add_argument("--cache-dir", default=None, help="table cache folder (default: none, every table is built)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.maps, args.poses, args.samples, args.supersample_maps = ["office"], 100, 512, []
    set_threads(args.build_threads)
    print(f"threads: {args.build_threads} for builds and the reference, {args.threads} for the lookups; "
          f"sigma_x {SIGMA}, max range {MAX_RANGE} m, {args.theta_bins} bins, "
          f"reference: {args.samples} exact casts per pose")
    angles = beam_angles(61).to(torch.float64)
    acc_rows, builds, lookups, buckets = [], [], [], []
    for grid in load_maps(args.maps):
        name = grid.name
        poses = grid.sample_free_poses(args.poses, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        tables = {}
        variants = [("default", {})]
        if name in args.supersample_maps:
            variants.append(("supersample=2", {"supersample": 2}))
        for tag, kw in variants:
            mt, wall, peak = build_table(grid, args.cache_dir, theta_bins=args.theta_bins, **kw)
            tables[tag] = mt
            builds.append(dict(map=name, table=tag, shape=f"{grid.shape[0]}x{grid.shape[1]}", region=mt.region,
                               threads=args.build_threads,
                               rows=mt.num_rows, theta_bins=mt.theta_bins, build_s=round(mt.build_seconds, 1),
                               from_cache=mt.from_cache, table_MB=round(mt.nbytes / 1e6, 1),
                               build_rss_growth_MB=round(peak, 0)))
            print(f"{name}: table {tag}: {mt.num_rows} rows x {mt.theta_bins} bins, {mt.nbytes / 1e6:.0f} MB, "
                  f"built in {mt.build_seconds:.1f} s (from cache: {mt.from_cache}), peak +{peak:.0f} MB", flush=True)
        t0 = time.perf_counter()
        ref_mean, ref_var = sampled_moments(ExactCaster(grid, MAX_RANGE), poses, angles, offsets(args.samples, 2))
        t_ref = time.perf_counter() - t0
        se_mean = (ref_var / args.samples).sqrt()
        print(f"{name}: reference {args.poses} x 61 x {args.samples} exact casts in {t_ref:.0f} s; "
              f"its standard error of the mean: median {float(se_mean.median()) * 1000:.1f} mm, "
              f"p90 {float(torch.quantile(se_mean, 0.9)) * 1000:.1f} mm", flush=True)
        acc_rows.append(dict(map=name, variant="reference standard error (mean)", mean_med=float(se_mean.median()),
                             mean_p90=float(torch.quantile(se_mean, 0.9)),
                             mean_p99=float(torch.quantile(se_mean, 0.99))))
        mt = tables["default"]
        cases = [("table, trilinear (default)", mt, dict(interpolate=True, offset_correction=False)),
                 ("table, nearest", mt, dict(interpolate=False, offset_correction=False)),
                 ("table, nearest + offset correction", mt, dict(interpolate=False, offset_correction=True))]
        if "supersample=2" in tables:
            cases.append(("table supersample=2, trilinear", tables["supersample=2"],
                          dict(interpolate=True, offset_correction=False)))
        for label, table, opts in cases:
            table.interpolate, table.offset_correction = opts["interpolate"], opts["offset_correction"]
            m, v = table.moments(poses, angles)
            acc_rows.append(dict(map=name, variant=label, **errors(m, v, ref_mean, ref_var)))
            if label.endswith("(default)"):
                # where the error is: by the beam's spread, next to the reference's own noise
                ref_std = ref_var.sqrt()
                err = (m - ref_mean).abs()
                for lo, hi in ((0.0, 0.01), (0.01, 0.1), (0.1, 0.5), (0.5, math.inf)):
                    sel = (ref_std >= lo) & (ref_std < hi)
                    if int(sel.sum()) == 0:
                        continue
                    buckets.append(dict(map=name, ref_std=f"[{lo}, {hi})", share=float(sel.float().mean()),
                                        mean_err_med=float(err[sel].median()),
                                        mean_err_p90=float(torch.quantile(err[sel], 0.9)),
                                        ref_se_med=float(se_mean[sel].median()),
                                        std_err_med=float((v.sqrt() - ref_std)[sel].abs().median())))
        mt.interpolate, mt.offset_correction = True, False
        t0 = time.perf_counter()
        lut = make_caster("lut", grid, MAX_RANGE, cache_dir=args.cache_dir)
        t_lut = time.perf_counter() - t0
        m16, v16 = sampled_moments(lut, poses, angles, offsets(16, 3))
        acc_rows.append(dict(map=name, variant="S=16 LUT casts (replaced path)", **errors(m16, v16, ref_mean, ref_var)))
        builds.append(dict(map=name, table=f"lut caster ({lut.theta_bins} bins)",
                           shape=f"{grid.shape[0]}x{grid.shape[1]}", region=lut.region,
                           threads=args.build_threads, rows=lut.num_rows, theta_bins=lut.theta_bins,
                           build_s=round(t_lut, 1),
                           from_cache=getattr(lut, "from_cache", False), table_MB=round(lut.nbytes / 1e6, 1)))
        # lookup throughput, P x B, same poses for every path
        lp = grid.sample_free_poses(args.lookup_poses, generator=torch.Generator().manual_seed(7))
        la = beam_angles(args.lookup_beams)
        n = lp.shape[0] * la.shape[0]
        e16 = offsets(16, 3).float()

        def s16():
            xs = (lp[:, None, :] + e16[None]).reshape(-1, 3)
            r = lut.cast(xs, la).reshape(lp.shape[0], 16, -1)
            return r.mean(1), r.var(1)

        timings = {"table trilinear, numba": lambda: mt.moments(lp, la),
                   "table trilinear, torch": lambda: numba_disabled_call(lambda: mt.moments(lp, la))}

        def nearest_numba():
            mt.interpolate = False
            try:
                return mt.moments(lp, la)
            finally:
                mt.interpolate = True

        timings["table nearest, numba"] = nearest_numba
        timings["S=16 LUT casts + mean/var"] = s16
        for threads in args.threads:
            set_threads(threads)
            base = None
            for label, fn in reversed(list(timings.items())):     # the S=16 baseline first
                sec = time_it(fn, repeats=5, warmup=1)
                rate = n / sec
                if base is None:
                    base = rate
                lookups.append(dict(map=name, path=label, P=lp.shape[0], B=la.shape[0], threads=threads,
                                    seconds=sec, Mlookups_per_s=rate / 1e6, speedup_vs_S16_lut=rate / base))
                print(f"{name}: {threads} thr {label:28s} {sec * 1000:8.1f} ms  {rate / 1e6:7.2f} M (pose, beam)/s",
                      flush=True)
        set_threads(args.build_threads)
        del tables, mt, lut

    print("\n### Error vs the Monte-Carlo reference (m; logvar: |log(var + 1e-4) difference|)\n")
    cols = ["map", "variant", "mean_med", "mean_p90", "mean_p99", "std_med", "std_p90", "std_p99",
            "logvar_med", "logvar_p90", "logvar_p99"]
    print(markdown_table(acc_rows, cols))
    print("\n### Default table: error of the mean by the beam's spread (reference std), with the "
          "reference's own standard error\n")
    print(markdown_table(buckets))
    print(f"\n### Build ({args.build_threads} thread)\n")
    print(markdown_table(builds))
    print("\n### Lookup throughput (torch and numba threads as stated)\n")
    print(markdown_table(lookups, ["map", "path", "P", "B", "threads", "seconds", "Mlookups_per_s",
                                   "speedup_vs_S16_lut"]))
    out = write_results("moments", acc_rows, extra=dict(builds=builds, lookups=lookups, by_spread=buckets,
                                                       settings=dict(sigma_x=SIGMA, range_max=MAX_RANGE,
                                                                     poses=args.poses, samples=args.samples,
                                                                     theta_bins=args.theta_bins, threads=args.threads,
                                                                     build_threads=args.build_threads)),
                        path=args.json)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
