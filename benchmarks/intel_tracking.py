"""Pose tracking on the Intel Research Lab log: GBP, likelihood field and beam model, side by side.

The protocol of :mod:`gbptorch.experiments.real_log`: the map from the even scans (corrected
poses), the odd scans tracked from the raw odometry with 500 particles, every seed and beam
count for every model; the GBP's outlier rate and range offset fitted on validation scans that
the evaluation never sees. Reported per (model, beams): the median position error over all
steps of all seeds with a 95 % bootstrap interval over seeds, the mean and p95, the median
heading error, the per-seed medians, the worst error after the first 20 steps per seed, and how
many seeds exceeded 1 m after that.

Usage::

    .venv/bin/python benchmarks/intel_tracking.py                    # 10 seeds, 61 and 180 beams (~25 min)
    .venv/bin/python benchmarks/intel_tracking.py --seeds 0 1 --beams 61 --models lf gbp
    options: --particles N, --threads N (default 2), --json PATH, --cache-dir DIR, --map-prior MODE

Needs the shared data sets (``$GBPTORCH_DATASETS`` or ``../shared/datasets``). The log has 180
beams: "all beams" is 180 (the issue's 181).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine_info, markdown_table, set_threads, write_json  # noqa: E402
from gbptorch.experiments.real_log import MODELS, build_model, intel_setup, summarize, track_errors  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", default=["lf", "beam", "gbp", "gbp_paper"], choices=MODELS)
    ap.add_argument("--beams", nargs="+", type=int, default=[61, 180])
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--map-prior", default=None, choices=[None, "occupied", "not_free"])
    ap.add_argument("--cache-dir", default="outputs/cache")
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "intel_tracking.json"))
    args = ap.parse_args(argv)
    set_threads(args.threads)
    setup = intel_setup()
    h, w = setup.grid.shape
    print(f"maps built in {setup.map_seconds:.1f} s: evaluation {w} x {h} cells from {len(setup.map_index)} scans, "
          f"tracking {len(setup.track_index)} odd scans", flush=True)
    rows, fitted = [], {}
    for beams in args.beams:
        for name in args.models:
            t0 = time.perf_counter()
            model = build_model(setup, name, beams, cache_dir=args.cache_dir)
            if name.startswith("gbp"):
                fitted[f"{name}/{beams}"] = {k: v for k, v in model.hyperparameters().items()
                                             if k in ("outlier_probability", "range_offset")}
                print(f"{name} {beams} beams fitted in {time.perf_counter() - t0:.1f} s: {fitted[f'{name}/{beams}']}",
                      flush=True)
            runs = []
            for seed in args.seeds:
                r = track_errors(setup, model, beams, seed, args.particles, map_prior=args.map_prior)
                runs.append(r)
                print(f"  {name} B={beams} seed {seed}: median {float(r['pos'].median()):.3f} m, worst after 20 "
                      f"steps {float(r['pos'][20:].max()):.2f} m, {r['ms_per_step']:.1f} ms/step", flush=True)
            s = summarize(runs)
            rows.append(dict(model=name, beams=beams, **s))
    print()
    print(f"Intel log, {args.particles} particles, seeds {args.seeds}, map prior {args.map_prior}, "
          f"{args.threads} threads")
    print()
    table = [dict(model=r["model"], beams=r["beams"], median_m=r["median"],
                  median_ci=f"{r['median_ci'][0]:.3f}-{r['median_ci'][1]:.3f}", mean_m=r["mean"], p95_m=r["p95"],
                  heading_median_deg=r["heading_median_deg"], seeds_over_1m=f"{r['runs_over_1m']}/{r['runs']}",
                  worst_after_20_m=max(r["worst_after_convergence"]), ms_per_step=r["ms_per_step"]) for r in rows]
    print(markdown_table(table))
    out = dict(benchmark="intel_tracking", machine=machine_info(), particles=args.particles, seeds=args.seeds,
               map_prior=args.map_prior, fitted=fitted, rows=rows)
    print(f"\nwrote {write_json(out, args.json)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
