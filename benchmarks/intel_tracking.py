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
    .venv/bin/python benchmarks/intel_tracking.py --split val --models gbp gbp_drop --seeds 0 1 2 --beams 61
    .venv/bin/python benchmarks/intel_tracking.py --trace gbp:61:3:405:420   # where a run loses track
    options: --particles N, --threads N (default 2), --json PATH, --cache-dir DIR, --map-prior MODE,
             --split eval|val (val: map from the scans 0 mod 4, track the scans 2 mod 4: for choosing
             settings without looking at the evaluation scans)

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
from gbptorch.experiments.real_log import INTEL_MAP_PRIOR, MODELS, SPLITS, build_model, intel_setup, summarize, track_errors  # noqa: E402


def map_check(setup) -> list[dict]:
    """How well maps built with the default settings and with INTEL_MAP_SETTINGS predict the odd
    scans: the share of hits whose exact cast is more than 0.5 m *beyond* the reading (a wall
    the map has carved open) and the median of reading - cast."""
    from gbptorch.data.datasets import INTEL_MAP_SETTINGS
    from gbptorch.mapping import build_map
    from gbptorch.raycast import make_caster

    sc, gt = setup.scans, setup.truth
    odd, even = setup.track_index, setup.map_index
    hit = sc.is_hit[odd]
    rows = []
    for label, kw in (("defaults (carve max range, l_free log(0.4/0.6))", {}),
                      (f"INTEL_MAP_SETTINGS {INTEL_MAP_SETTINGS}", INTEL_MAP_SETTINGS)):
        grid = setup.grid if kw else build_map(sc[even], gt[even], name="intel-even-default").grid
        cast = make_caster("exact", grid, float(sc.range_max)).cast(gt[odd].float(), sc.angles)
        d = (sc.ranges[odd] - cast)[hit]
        rows.append(dict(map=label, hits=int(d.numel()), cast_beyond_reading_over_0_5m=float((d < -0.5).float().mean()),
                         within_0_1m=float((d.abs() < 0.1).float().mean()), median_reading_minus_cast_m=float(d.median())))
        print(f"map check, {label}: {rows[-1]}", flush=True)
    return rows


def trace(setup, model_name: str, beams: int, seed: int, start: int, end: int, cache_dir: str) -> list[dict]:
    """Run ``model_name`` on the evaluation split and, for the steps ``start..end``, compare the
    log-likelihood of the true pose and of the filter's estimate under that model and under the
    likelihood field: which poses does each model prefer where the filter loses track?"""
    import math

    import torch

    from gbptorch.data.datasets import INTEL_INIT_STD, INTEL_MOTION_NOISE
    from gbptorch.filters import ParticleFilter
    from gbptorch.geometry import wrap_angle
    from gbptorch.motion import OdometryMotionModel

    model = build_model(setup, model_name, beams, cache_dir=cache_dir)
    lf = build_model(setup, "lf", beams)
    sub = setup.scans.subsample(beams)
    pf = ParticleFilter(model, OdometryMotionModel(**INTEL_MOTION_NOISE), 500,
                        generator=torch.Generator().manual_seed(seed), grid=setup.grid, map_prior=INTEL_MAP_PRIOR)
    idx = [int(i) for i in setup.track_index]
    gt = setup.truth
    pf.initialize_gaussian(gt[idx[0]], torch.tensor(INTEL_INIT_STD, dtype=torch.float64) ** 2)
    rows, prev = [], None
    for k, t in enumerate(idx[: end + 1]):
        if prev is not None:
            pf.predict(setup.odometry[prev].float(), setup.odometry[t].float())
        pf.update(sub[t])
        prev = t
        if k >= start:
            est, _ = pf.estimate()
            both = torch.stack([gt[t].float(), est.float()])
            lm, ll = model.log_likelihood(sub[t], both), lf.log_likelihood(sub[t], both)
            rows.append(dict(step=k, scan=t, error_m=float(torch.linalg.vector_norm(est[:2].double() - gt[t, :2])),
                             heading_error_deg=math.degrees(float(wrap_angle(est[2] - gt[t, 2]))),
                             truth_minus_estimate_model=float(lm[0] - lm[1]),
                             truth_minus_estimate_lf=float(ll[0] - ll[1]),
                             truth=[round(x, 2) for x in gt[t].tolist()]))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", default=["lf", "beam", "gbp", "gbp_paper"], choices=MODELS)
    ap.add_argument("--beams", nargs="+", type=int, default=[61, 180])
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--map-prior", default=INTEL_MAP_PRIOR, choices=["none", "occupied", "not_free"],
                    help="particles in ruled-out cells get weight 0 and are not scored (default %(default)s)")
    ap.add_argument("--split", default="eval", choices=SPLITS,
                    help="eval: map from the even scans, track the odd ones; val: map 0 mod 4, track 2 mod 4")
    ap.add_argument("--cache-dir", default="outputs/cache")
    ap.add_argument("--json", default=None, help="default benchmarks/results/intel_tracking[_val].json")
    ap.add_argument("--trace", default=None, metavar="MODEL:BEAMS:SEED:START:END",
                    help="only trace one run: log p(z | truth) - log p(z | estimate) per step, e.g. gbp:61:3:405:420")
    args = ap.parse_args(argv)
    if args.map_prior == "none":
        args.map_prior = None
    if args.trace:
        set_threads(args.threads)
        name, b, seed, start, end = args.trace.split(":")
        rows = trace(intel_setup(), name, int(b), int(seed), int(start), int(end), args.cache_dir)
        print(markdown_table(rows))
        return 0
    if args.json is None:
        name = "intel_tracking.json" if args.split == "eval" else "intel_tracking_val.json"
        args.json = str(Path(__file__).resolve().parent / "results" / name)
    set_threads(args.threads)
    setup = intel_setup()
    h, w = setup.grid.shape
    print(f"maps built in {setup.map_seconds:.1f} s: evaluation {w} x {h} cells from {len(setup.map_index)} scans, "
          f"tracking {len(setup.track_index)} odd scans; split {args.split}", flush=True)
    map_rows = map_check(setup) if args.split == "eval" else []
    rows, fitted = [], {}
    for beams in args.beams:
        for name in args.models:
            t0 = time.perf_counter()
            model = build_model(setup, name, beams, cache_dir=args.cache_dir, split=args.split)
            if name.startswith("gbp"):
                fitted[f"{name}/{beams}"] = {k: v for k, v in model.hyperparameters().items()
                                             if k in ("outlier_probability", "range_offset")}
                print(f"{name} {beams} beams fitted in {time.perf_counter() - t0:.1f} s: {fitted[f'{name}/{beams}']}",
                      flush=True)
            runs = []
            for seed in args.seeds:
                r = track_errors(setup, model, beams, seed, args.particles, map_prior=args.map_prior, split=args.split)
                runs.append(r)
                print(f"  {name} B={beams} seed {seed}: median {float(r['pos'].median()):.3f} m, worst after 20 "
                      f"steps {float(r['pos'][20:].max()):.2f} m, {r['ms_per_step']:.1f} ms/step", flush=True)
            s = summarize(runs)
            rows.append(dict(model=name, beams=beams, **s))
    print()
    print(f"Intel log, split {args.split}, {args.particles} particles, seeds {args.seeds}, map prior {args.map_prior}, "
          f"{args.threads} threads")
    print()
    table = [dict(model=r["model"], beams=r["beams"], median_m=r["median"],
                  median_ci=f"{r['median_ci'][0]:.3f}-{r['median_ci'][1]:.3f}", mean_m=r["mean"], p95_m=r["p95"],
                  heading_median_deg=r["heading_median_deg"], seeds_over_1m=f"{r['runs_over_1m']}/{r['runs']}",
                  worst_after_20_m=max(r["worst_after_convergence"]), ms_per_step=r["ms_per_step"]) for r in rows]
    print(markdown_table(table))
    if map_rows:
        print("\nRe-cast check: the odd scans' hits against exact casts from their corrected poses on the "
              "map from the even scans (d = reading - cast)\n")
        print(markdown_table(map_rows))
    out = dict(map_check=map_rows, benchmark="intel_tracking", machine=machine_info(), split=args.split, particles=args.particles, seeds=args.seeds,
               map_prior=args.map_prior, fitted=fitted, rows=rows)
    print(f"\nwrote {write_json(out, args.json)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
