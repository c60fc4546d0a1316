"""Tracking and global localization on the shared real logs (Intel, ACES, fr079), every model at
its class defaults.

The protocol of :mod:`gbptorch.experiments.real_log`: the map from the even scans at their
corrected poses, the motion noise fitted on the same scans, the odd scans tracked from the raw
odometry with 500 particles; fr079 tracks its first 1,200 odd scans. The GBP's hyper-parameters
are fitted on the map; its outlier rate and range offset are learned from the first 20 scans at
the filter's own estimates. Reported per (log, model, beams), pooled over seeds: the median,
mean and p95 position error over all steps with 95 % bootstrap intervals over seeds
(``scipy.stats.bootstrap`` resampling whole runs), the share of steps above 0.5 m, the seeds
above 1 m after the first 20 steps, the mean ESS, ms per update, and what the models learned.

Usage::

    .venv/bin/python benchmarks/real_logs.py --threads 1                 # 3 logs, 10 seeds, 61 and 180 beams
    .venv/bin/python benchmarks/real_logs.py --logs aces --models lf gbp --seeds 0 1 --beams 61
    .venv/bin/python benchmarks/real_logs.py --global --logs intel --particles 5000 --trials 50
    .venv/bin/python benchmarks/real_logs.py --trace fr079:gbp:61:8:450:460    # a run step by step
    .venv/bin/python benchmarks/real_logs.py --logs fr079 --no-reversal --json benchmarks/results/real_logs_no_reversal.json
    .venv/bin/python benchmarks/real_logs.py --models lf gbp --filter local_share=0 --json benchmarks/results/real_logs_no_local_moves.json

Every finished (log, model, beams) row is written to the JSON at once (an interrupted run keeps
them; ``--resume`` skips the rows already there). Needs the shared data sets
(``$GBPTORCH_DATASETS`` or ``../shared/datasets``). Writes ``benchmarks/results/real_logs.json``
(``real_logs_global.json`` with ``--global``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import RESULTS_DIR, machine_info, markdown_table, set_threads, write_json  # noqa: E402
from gbptorch.experiments.real_log import (  # noqa: E402
    INIT_STD, MODELS, global_localization, log_setup, make_model, summarize, track,
)

LOGS = ("intel", "aces", "fr079")
#: fr079 is tracked over its first 1,200 odd scans (the reversing stretches of its raw odometry
#: come later and are not what the measurement models are compared on)
MAX_STEPS = {"fr079": 1200}


def _learned_summary(runs: list[dict]) -> dict:
    """Median over seeds of every number a model learned (outlier rate, range offset, ...)."""
    keys = sorted({k for r in runs for k, v in (r["learned"] or {}).items() if isinstance(v, (int, float))})
    return {k: statistics.median(float(r["learned"][k]) for r in runs if k in (r["learned"] or {})) for k in keys}


def key_values(items, what: str) -> dict:
    """``["local_share=0", ...]`` -> ``{"local_share": 0}`` (values read as Python literals)."""
    import ast

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"{what}: expected KEY=VALUE, got {item!r}")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise SystemExit(f"{what}: {key}={value!r} is not a number or a Python literal") from None
    return out


def motion_options(args) -> dict:
    """``fit_motion_noise`` options: ``--no-reversal`` fits the motion noise without its reversed-step
    share (the odometry's sign taken as right), for the ablation in docs/real_data.md."""
    return dict(reversal=False) if getattr(args, "no_reversal", False) else {}


def tracking(args) -> int:
    path = Path(args.json or RESULTS_DIR / "real_logs.json")
    done = json.loads(path.read_text()) if args.resume and path.exists() else {}
    rows = list(done.get("rows", []))
    have = {(r["log"], r["model"], r["beams"]) for r in rows}
    filter_options, gbp_values = key_values(args.filter, "--filter"), key_values(args.gbp, "--gbp")
    out = dict(benchmark="real_logs", machine=machine_info(), particles=args.particles, seeds=args.seeds,
               threads=args.threads, motion_options=motion_options(args), filter_options=filter_options,
               gbp_values=gbp_values, rows=rows, motion={}, maps={})
    out["motion"].update(done.get("motion", {}))
    out["maps"].update(done.get("maps", {}))
    for log in args.logs:
        setup = log_setup(log, max_steps=MAX_STEPS.get(log), motion_options=motion_options(args))
        h, w = setup.grid.shape
        out["motion"][log] = setup.motion.settings()
        out["maps"][log] = dict(cells=f"{w} x {h}", resolution=setup.grid.resolution, seconds=setup.map_seconds,
                                map_scans=len(setup.map_index), tracked_scans=len(setup.track_index))
        print(f"{log}: map {w} x {h} cells in {setup.map_seconds:.1f} s, {len(setup.track_index)} tracked scans, "
              f"motion {setup.motion}", flush=True)
        for beams in args.beams:
            for name in args.models:
                if (log, name, beams) in have:
                    print(f"  {log} {name} {beams}: in {path}", flush=True)
                    continue
                t0 = time.perf_counter()
                model = make_model(setup, name, beams, cache_dir=args.cache_dir)
                if name == "gbp" and gbp_values:
                    model.hyper.set(**gbp_values)
                build_s = time.perf_counter() - t0
                runs = []
                for seed in args.seeds:
                    r = track(setup, model, beams, seed, args.particles, filter_options=filter_options)
                    runs.append(r)
                    print(f"  {log} {name} B={beams} seed {seed}: median {float(r['pos'].median()):.3f} m, "
                          f"p95 {float(r['pos'].quantile(0.95)):.3f} m, worst after 20 steps "
                          f"{float(r['pos'][20:].max()):.2f} m, {r['ms_per_step']:.1f} ms/step", flush=True)
                s = summarize(runs)
                s.pop("learned")
                rows.append(dict(log=log, model=name, beams=beams, model_seconds=build_s,
                                 learned=_learned_summary(runs), **s))
                write_json(out, path)
    print(f"\n{args.particles} particles, seeds {args.seeds}, {args.threads} threads\n")
    table = [dict(log=r["log"], model=r["model"], beams=r["beams"], median_m=r["median"],
                  median_ci=f"{r['median_ci'][0]:.3f}-{r['median_ci'][1]:.3f}", p95_m=r["p95"],
                  p95_ci=f"{r['p95_ci'][0]:.3f}-{r['p95_ci'][1]:.3f}", over_0_5m=r["share_over"],
                  seeds_over_1m=f"{r['runs_over_1m']}/{r['runs']}", mean_ess=r["mean_ess"],
                  ms_per_update=r["ms_per_step"]) for r in rows]
    print(markdown_table(table))
    print(f"\nwrote {write_json(out, path)}")
    return 0


def global_runs(args) -> int:
    rows = []
    for log in args.logs:
        setup = log_setup(log, max_steps=MAX_STEPS.get(log), motion_options=motion_options(args))
        for name in args.models:
            model = make_model(setup, name, args.beams[0], cache_dir=args.cache_dir)
            r = global_localization(setup, model, args.beams[0], args.particles, trials=args.trials,
                                    steps=args.steps, seed=args.seeds[0])
            rows.append(dict(log=log, model=name, beams=args.beams[0], particles=args.particles,
                             successes=f"{r['successes']}/{r['trials']}", rate=r["rate"],
                             ci_95=f"{r['ci_low']:.2f}-{r['ci_high']:.2f}",
                             median_final_error_m=statistics.median(r["final_errors"]),
                             s_per_trial=r["seconds_per_trial"]))
            print(f"  {log} {name}: {rows[-1]['successes']} ({rows[-1]['ci_95']})", flush=True)
            write_json(dict(benchmark="real_logs_global", machine=machine_info(), trials=args.trials,
                            steps=args.steps, rows=rows), Path(args.json or RESULTS_DIR / "real_logs_global.json"))
    print(f"\nglobal localization: {args.trials} trials x {args.steps} scans, {args.threads} threads "
          f"(success: 95 % of the weight within 0.3 m; Clopper-Pearson interval)\n")
    print(markdown_table(rows))
    return 0


def trace(spec: str, cache_dir: str, particles: int, motion: Optional[dict] = None) -> int:
    """``LOG:MODEL:BEAMS:SEED:START:END``: per step of START..END the error, the ESS, the tempering
    exponent, and log p(z | truth) - log p(z | estimate) under the model and the likelihood field."""
    import torch

    from gbptorch.experiments.real_log import CALIBRATION_STEPS, track_log
    from gbptorch.filters import ParticleFilter

    log, name, beams, seed, start, end = spec.split(":")
    beams, seed, start, end = int(beams), int(seed), int(start), int(end)
    setup = log_setup(log, max_steps=MAX_STEPS.get(log), motion_options=motion)
    model, lf = make_model(setup, name, beams, cache_dir=cache_dir), make_model(setup, "lf", beams)
    sub = setup.scans.subsample(beams)
    idx = [int(i) for i in setup.track_index][: end + 1]
    pf = ParticleFilter(model, setup.motion, particles, generator=torch.Generator().manual_seed(seed), grid=setup.grid)
    pf.initialize_gaussian(setup.truth[idx[0]], torch.tensor(INIT_STD, dtype=torch.float64) ** 2)
    est, infos, _ = track_log(pf, setup.odometry, sub, idx[:start], CALIBRATION_STEPS, source=log)
    rows = []
    for k in range(start, len(idx)):
        t = idx[k]
        pf.predict(setup.odometry[idx[k - 1]], setup.odometry[t])
        info = pf.update(sub[t])
        e, _ = pf.estimate()
        both = torch.stack([setup.truth[t].float(), e.float()])
        lm, ll = model.log_likelihood(sub[t], both), lf.log_likelihood(sub[t], both)
        rows.append(dict(step=k, scan=t, error_m=float(torch.linalg.vector_norm(e[:2].double() - setup.truth[t, :2])),
                         ess=info.ess, tempering=info.tempering, truth_minus_estimate_model=float(lm[0] - lm[1]),
                         truth_minus_estimate_lf=float(ll[0] - ll[1])))
    print(markdown_table(rows))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=LOGS)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    ap.add_argument("--beams", nargs="+", type=int, default=[61, 180])
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache-dir", default="outputs/cache")
    ap.add_argument("--json", default=None)
    ap.add_argument("--resume", action="store_true", help="skip the (log, model, beams) rows already in the JSON")
    ap.add_argument("--global", dest="global_", action="store_true", help="global localization instead of tracking")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--trace", default=None, metavar="LOG:MODEL:BEAMS:SEED:START:END")
    ap.add_argument("--filter", nargs="+", metavar="KEY=VALUE",
                    help="ParticleFilter arguments other than its defaults, e.g. local_share=0 (an ablation)")
    ap.add_argument("--gbp", nargs="+", metavar="KEY=VALUE",
                    help="GBP hyper-parameters set after the fit, e.g. variance_floor=1e-4 (an ablation)")
    ap.add_argument("--no-reversal", action="store_true",
                    help="fit the motion noise without the share of reversed steps (an ablation)")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    if (args.filter or args.gbp) and (args.trace or args.global_):
        ap.error("--filter and --gbp apply to tracking runs, not to --trace or --global")
    if args.trace:
        return trace(args.trace, args.cache_dir, args.particles, motion_options(args))
    if args.global_:
        return global_runs(args)
    return tracking(args)


if __name__ == "__main__":
    raise SystemExit(main())
