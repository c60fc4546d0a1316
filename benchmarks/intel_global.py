"""Global localization on the Intel Research Lab log: likelihood field, beam model and GBP.

The protocol of :func:`gbptorch.experiments.real_log.global_localization`: the map from the even
scans (corrected poses); each trial starts at a seeded random odd scan, spreads the particles
uniformly over the map's free space and integrates ``--steps`` consecutive odd scans with the raw
odometry; success = at least 95 % of the weight within 0.3 m of the corrected pose after the last
scan. The same start scans for every model and particle count. Reported: successes / trials with
the Wilson 95 % interval, the median final error, seconds per trial.

    .venv/bin/python benchmarks/intel_global.py --threads 1              # 50 trials, 1000 and 5000 particles
    .venv/bin/python benchmarks/intel_global.py --trials 10 --particles 2000 --models lf

Needs the shared data sets (``$GBPTORCH_DATASETS`` or ``../shared/datasets``). Writes
``benchmarks/results/intel_global.json``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import markdown_table, set_threads, write_results  # noqa: E402
from gbptorch.experiments.real_log import build_model, global_localization, intel_setup  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", default=["lf", "beam", "gbp"], choices=["lf", "beam", "gbp", "gbp_paper"])
    ap.add_argument("--beams", type=int, default=61)
    ap.add_argument("--particles", nargs="+", type=int, default=[1000, 5000])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-dir", default="outputs/cache")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    threads = set_threads(args.threads)
    setup = intel_setup()
    rows, runs = [], {}
    for name in args.models:
        model = build_model(setup, name, args.beams, cache_dir=args.cache_dir)
        for n in args.particles:
            r = global_localization(setup, model, args.beams, n, trials=args.trials, steps=args.steps, seed=args.seed)
            runs[f"{name}/{n}"] = r
            rows.append(dict(model=name, beams=args.beams, particles=n, successes=f"{r['successes']}/{r['trials']}",
                             rate=r["rate"], wilson_95=f"{r['ci_low']:.2f}-{r['ci_high']:.2f}",
                             median_final_error_m=statistics.median(r["final_errors"]),
                             s_per_trial=r["seconds_per_trial"]))
            print(f"  {name} {n} particles: {r['successes']}/{r['trials']} ({r['ci_low']:.2f}-{r['ci_high']:.2f})",
                  flush=True)
    print(f"\nIntel global localization, {args.trials} trials x {args.steps} scans, {args.beams} beams, "
          f"{threads} threads\n")
    print(markdown_table(rows))
    write_results("intel_global", rows, extra=dict(threads=threads, runs=runs, steps=args.steps, trials=args.trials),
                  path=args.json)


if __name__ == "__main__":
    main()
