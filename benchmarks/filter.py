"""Particle-filter speed: full updates (predict + measurement update + resample) per second and
beam evaluations per second, for the likelihood-field and the beam model.

For P particles (uniform over the office's free space) and one simulated scan of B beams, one
filter update is ``predict`` (odometry motion model sample), ``update`` (the model's
``log_likelihood`` + logsumexp normalisation) and a systematic ``resample`` (forced every
update). Reported per (model, P, B): time per update and its parts, filter updates/s, beam
evaluations/s of the model alone (P * B / likelihood time) and of the whole update; plus the
log-log slope of the update time in P (1.0 = linear). The beam model uses the fastest caster
available (``lut``; ``marching`` then ``exact`` as fallbacks, named in the table).

Wall times on a shared machine overstate the cost: the table adds the process CPU time
(``M beams/CPU-s``, summed over threads) and the 1-minute load average. On an oversubscribed
machine run with ``OMP_WAIT_POLICY=PASSIVE`` (or ``--threads 1``): spinning OpenMP workers
otherwise make multi-threaded torch 10-50x slower.

Targets (2-core machine, P = 100k, B = 181): likelihood field >= 50 M beam evaluations/s, beam
model (LUT caster) >= 10 M.

Usage:
    .venv/bin/python benchmarks/filter.py            # P in {1k, 10k, 100k}, B in {61, 181}
    .venv/bin/python benchmarks/filter.py --quick    # P in {1k, 10k}, B = 61
    options: --json PATH (default benchmarks/results/filter.json), --threads N, --device DEV,
             --repeat N, --models lf,beam
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gbptorch.filters import ParticleFilter  # noqa: E402
from gbptorch.maps.synthetic import office  # noqa: E402
from gbptorch.models import BeamModel, LikelihoodFieldModel  # noqa: E402
from gbptorch.motion import OdometryMotionModel  # noqa: E402
from gbptorch.raycast import CASTERS, make_caster  # noqa: E402
from gbptorch.scans import beam_angles  # noqa: E402
from gbptorch.sim import ScanSimulator  # noqa: E402

try:  # shared helpers (machine info, JSON, markdown tables) when present
    from benchmarks import common as _common  # noqa: E402
except Exception:  # pragma: no cover - fallback below
    _common = None

MAX_RANGE = 10.0
SLOW_CASTER_MAX_RAYS = 2e6  # with a non-LUT caster, skip configurations that cast more rays per update


def machine_info() -> dict:
    if _common is not None and hasattr(_common, "machine_info"):
        return _common.machine_info()
    return dict(python=platform.python_version(), torch=torch.__version__, platform=platform.platform(),
                processor=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
                threads=torch.get_num_threads(),
                cuda=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    if _common is not None and hasattr(_common, "markdown_table"):
        try:
            return _common.markdown_table(rows, columns)
        except TypeError:
            pass
    head = "| " + " | ".join(columns) + " |"
    sep = "| " + " | ".join("---" for _ in columns) + " |"
    body = ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def write_json(obj, path: Path) -> None:
    if _common is not None and hasattr(_common, "write_json"):
        try:
            _common.write_json(obj, path)
            return
        except TypeError:
            pass
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


CPU_TIMES: list[float] = []  # process CPU seconds of the last timeit call (all threads)


def timeit(fn, device, repeat: int) -> float:
    """Median wall time of ``fn()`` over ``repeat`` runs after one warm-up (the median process
    CPU time goes to ``CPU_TIMES[-1]``: on a shared, loaded machine wall time overstates cost)."""
    fn()
    _sync(device)
    times, cpu = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU_TIMES.append(statistics.median(cpu))
    return statistics.median(times)


def loglog_slope(xs, ys) -> float:
    lx = [math.log(x) for x in xs]
    ly = [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    num = sum((a - mx) * (b - my) for a, b in zip(lx, ly))
    den = sum((a - mx) ** 2 for a in lx)
    return num / den if den > 0 else float("nan")


def build_models(grid, device, names):
    models = {}
    if "lf" in names:
        models["likelihood_field"] = (LikelihoodFieldModel(grid, sigma_hit=0.1).to(device), "-")
    if "beam" in names:
        cname = next(c for c in ("lut", "marching", "exact") if c in CASTERS)
        models["beam"] = (BeamModel(make_caster(cname, grid, MAX_RANGE), sigma_hit=0.1).to(device), cname)
    return models


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "filter.json"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=None)
    ap.add_argument("--models", default="lf,beam")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    ps = [1_000, 10_000] if args.quick else [1_000, 10_000, 100_000]
    bs = [61] if args.quick else [61, 181]
    repeat = args.repeat or (3 if args.quick else 5)

    grid = office(resolution=0.05, seed=0).to(device)
    gen = torch.Generator(device=device).manual_seed(0)
    true_pose = torch.tensor([[3.0, 7.0, 0.3]], device=device)
    sim = ScanSimulator(make_caster("exact", grid, MAX_RANGE), sigma_hit=0.02, p_short=0.02, p_max=0.01,
                        p_rand=0.01)
    scans = {b: sim.simulate(true_pose, beam_angles(b, device=device), gen)[0] for b in bs}
    motion = OdometryMotionModel(0.01, 0.01, 0.01, 0.01)
    odom0 = torch.zeros(3, device=device)
    odom1 = torch.tensor([0.2, 0.0, 0.05], device=device)
    models = build_models(grid, device, args.models.split(","))

    rows, results = [], []
    for mname, (model, cname) in models.items():
        for b in bs:
            scan = scans[b]
            for p in ps:
                if cname not in ("lut", "-") and p * b > SLOW_CASTER_MAX_RAYS:
                    print(f"skip {mname}/{cname} P={p} B={b}: {p * b:.1e} rays with a slow caster", flush=True)
                    continue
                pf = ParticleFilter(model, motion, p, ess_threshold=1.0, generator=gen, grid=grid, device=device)
                pf.initialize_global()
                start = pf.particles.clone()

                def full():  # the particles drift a little from repeat to repeat: immaterial here
                    pf.predict(odom0, odom1)
                    pf.update(scan)  # ess_threshold=1: resamples every update

                with torch.no_grad():
                    t_ll = timeit(lambda: model.log_likelihood(scan, start), device, repeat)
                    c_ll = CPU_TIMES[-1]
                    t_pred = timeit(lambda: motion.sample(start, odom0, odom1, gen), device, repeat)
                    t_res = timeit(lambda: pf.resample(), device, repeat)
                    t_full = timeit(full, device, repeat)
                    c_full = CPU_TIMES[-1]
                rec = dict(model=mname, caster=cname, P=p, B=b, t_update_s=t_full, t_likelihood_s=t_ll,
                           t_predict_s=t_pred, t_resample_s=t_res, updates_per_s=1.0 / t_full,
                           beam_evals_per_s_model=p * b / t_ll, beam_evals_per_s_update=p * b / t_full,
                           cpu_update_s=c_full, cpu_likelihood_s=c_ll,
                           beam_evals_per_cpu_s_model=p * b / max(c_ll, 1e-9),
                           load_average=os.getloadavg()[0])
                results.append(rec)
                rows.append({"model": mname, "caster": cname, "P": p, "B": b,
                             "update ms": f"{t_full * 1e3:.2f}", "likelihood ms": f"{t_ll * 1e3:.2f}",
                             "predict ms": f"{t_pred * 1e3:.2f}", "resample ms": f"{t_res * 1e3:.2f}",
                             "updates/s": f"{1.0 / t_full:.1f}",
                             "M beams/s (model)": f"{p * b / t_ll / 1e6:.1f}",
                             "M beams/s (update)": f"{p * b / t_full / 1e6:.1f}",
                             "M beams/CPU-s (model)": f"{p * b / max(c_ll, 1e-9) / 1e6:.1f}",
                             "load": f"{os.getloadavg()[0]:.1f}"})
                print(rows[-1], flush=True)

    slopes = []
    for mname in models:
        for b in bs:
            sel = [r for r in results if r["model"] == mname and r["B"] == b]
            if len(sel) >= 2:
                slopes.append(dict(model=mname, B=b, slope_update_in_P=loglog_slope([r["P"] for r in sel],
                                                                                    [r["t_update_s"] for r in sel]),
                                   slope_likelihood_in_P=loglog_slope([r["P"] for r in sel],
                                                                      [r["t_likelihood_s"] for r in sel])))
    cols = ["model", "caster", "P", "B", "update ms", "likelihood ms", "predict ms", "resample ms", "updates/s",
            "M beams/s (model)", "M beams/s (update)", "M beams/CPU-s (model)", "load"]
    info = machine_info()
    print()
    print(f"machine: {info}")
    print(markdown_table(rows, cols))
    print()
    print(markdown_table([{k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in s.items()} for s in slopes],
                         ["model", "B", "slope_update_in_P", "slope_likelihood_in_P"]))
    targets = {"likelihood_field": 50e6, "beam": 10e6}
    for r in results:
        if r["P"] == 100_000 and r["B"] == 181 and r["model"] in targets:
            ok = r["beam_evals_per_s_model"] >= targets[r["model"]]
            print(f"target {r['model']} >= {targets[r['model']] / 1e6:.0f} M beams/s at P=100k, B=181: "
                  f"{r['beam_evals_per_s_model'] / 1e6:.1f} M ({'met' if ok else 'NOT met'})")
    write_json(dict(benchmark="filter", machine=info, quick=args.quick, device=str(device), repeat=repeat,
                    results=results, slopes=slopes), Path(args.json))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
