"""GBP measurement-model speed: particle likelihoods per second, split into ray casting and GP.

For B beams, S samples per particle and P particles, one "update" is what a particle filter
does per scan: draw the S poses per particle, ray-cast them (P * S * B rays; particles uniform over the office's free space,
the scan from a fixed corridor pose), reduce the
replicates, smooth the noise, and evaluate the local GBP (two batched B x B Cholesky
factorisations per particle). Reported per configuration: cast time, GP time, total, particle
likelihoods/s. In the same run: log-log slopes of the GP time in P and B, the batched GPyTorch
path (``backend="gpytorch"``), and the paper's formulation — one GPyTorch ``ExactGP`` per
particle on the full S x B training set — measured on a few particles and stated as such.

Usage:
    .venv/bin/python benchmarks/gbp.py            # full grid (skips what exceeds memory/time)
    .venv/bin/python benchmarks/gbp.py --quick    # B in {31, 61}, S = 16, P in {100, 1000}
    options: --json PATH (default benchmarks/results/gbp.json), --caster NAME, --threads N
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import gpytorch
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gbptorch.gp.kernels import AngularMaternKernel  # noqa: E402
from gbptorch.maps.synthetic import office  # noqa: E402
from gbptorch.models.gbp import GBPModel  # noqa: E402
from gbptorch.raycast import CASTERS, make_caster  # noqa: E402
from gbptorch.scans import LaserScan, beam_angles  # noqa: E402

MAX_RANGE = 10.0
MAX_RAYS = 1.2e8        # skip a configuration that casts more rays than this per update (the
                        # GP work arrays are chunked by the model: GBPModel.max_work_bytes)


def machine_info() -> dict:
    return dict(python=platform.python_version(), torch=torch.__version__, gpytorch=gpytorch.__version__,
                platform=platform.platform(), processor=platform.processor() or platform.machine(),
                cpu_count=os.cpu_count(), threads=torch.get_num_threads(),
                cuda=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)


CPU_TIMES: list = []  # process CPU seconds of the last timeit's best run


def timeit(fn, repeat: int = 3) -> float:
    """Best wall time of ``fn()`` over ``repeat`` runs after one warm-up (the minimum is the
    least disturbed by other processes on a shared machine). The process CPU time of the
    same runs goes to ``CPU_TIMES`` (minimum): on a loaded machine it is the steadier number
    (it counts every thread, so with T threads it is up to T x the wall time)."""
    fn()
    times, cpu = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if sum(times) > 20.0:  # keep slow configurations short
            break
    CPU_TIMES[:] = [min(cpu)]
    return min(times)


def slope(xs, ys) -> float:
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def make_scan(caster, angles, gen, true=None) -> tuple[LaserScan, torch.Tensor]:
    if true is None:
        true = caster.grid.sample_free_poses(1, generator=gen, clearance=0.5)
    z = caster.cast(true, angles)[0]
    z = torch.where(z >= MAX_RANGE, torch.full_like(z, math.inf), z + 0.01 * torch.randn(z.shape, generator=gen))
    return LaserScan(z, angles, 0.05, MAX_RANGE), true


TRUE_POSE = torch.tensor([[3.0, 7.0, 0.3]])  # office corridor, looking along it
PARTICLES: dict = {}


def particles(caster, p: int) -> torch.Tensor:
    """The same particles for every configuration: uniform over the free space (as in global
    localization), the first ``p`` of a fixed seeded draw of 10000."""
    if "all" not in PARTICLES:
        PARTICLES["all"] = caster.grid.sample_free_poses(10000, generator=torch.Generator().manual_seed(123),
                                                         clearance=0.1)
    return PARTICLES["all"][:p]


def bench_config(caster, b: int, s: int, p: int, gen, dtype=torch.float64, backend="batched", repeat=3) -> dict:
    angles = beam_angles(b, math.pi)
    scan, _ = make_scan(caster, angles, gen, TRUE_POSE)
    poses = particles(caster, p)
    model = GBPModel(caster, samples=s, dtype=dtype, backend=backend)
    with torch.no_grad():
        xs = model.sample_poses(poses)
        t_cast = timeit(lambda: model.cast_samples(xs, angles, MAX_RANGE), repeat)
        c_cast = CPU_TIMES[0]
        ranges = model.cast_samples(xs, angles, MAX_RANGE)
        t_gp = timeit(lambda: model.log_likelihood_from_casts(scan, ranges), repeat)
        c_gp = CPU_TIMES[0]
        t_total = timeit(lambda: model.log_likelihood(scan, poses), repeat)
        c_total = CPU_TIMES[0]
    return dict(B=b, S=s, P=p, dtype=str(dtype).replace("torch.", ""), backend=backend, cast_s=t_cast, gp_s=t_gp,
                total_s=t_total, cast_cpu_s=c_cast, gp_cpu_s=c_gp, total_cpu_s=c_total,
                likelihoods_per_s=p / t_total, rays_per_s=p * s * b / t_cast)


class _FullGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, lik, kernel, mean):
        super().__init__(x, y, lik)
        self.mean_module, self.covar_module = mean, kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def paper_per_particle(caster, b: int, s: int, n_particles: int, gen) -> dict:
    """The paper's formulation: per particle one GPyTorch ExactGP on all S x B casts (noise v
    from the same smoother, given to it for free), predictive at the B beams with noise v,
    log N(z; mu*, Sigma*). A Python loop over ``n_particles`` particles; casting excluded."""
    angles = beam_angles(b, math.pi)
    scan, _ = make_scan(caster, angles, gen, TRUE_POSE)
    poses = particles(caster, n_particles)
    model = GBPModel(caster, samples=s)
    with torch.no_grad():
        ranges = model.cast_samples(model.sample_poses(poses), angles, MAX_RANGE)
        from gbptorch.gp.batched import replicate_moments, smooth_log_noise

        _, z = replicate_moments(ranges, model.variance_floor)
        _, w, _ = model._matrices(angles)
        v_all = torch.exp(smooth_log_noise(z, w, model.noise_mean))
    a = angles.double()[:, None]
    obs = scan.clean_ranges.double()
    lls = []

    def run():
        lls.clear()
        for i in range(n_particles):
            r = ranges[i]
            v = v_all[i]
            x = a.repeat(s, 1)
            kernel = gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=2.5)).double()
            kernel.base_kernel.lengthscale = model.range_lengthscale
            kernel.outputscale = model.range_outputscale
            mean = gpytorch.means.ConstantMean().double()
            mean.constant = r.mean()
            lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v.repeat(s)).double()
            gp = _FullGP(x, r.reshape(-1), lik, kernel, mean).double().eval()
            lik.eval()
            with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False), \
                    gpytorch.settings.max_cholesky_size(10 ** 6), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pred = lik(gp(a), noise=v)
                lls.append(pred.log_prob(obs))

    t = timeit(run, repeat=1)
    c = CPU_TIMES[0]
    batched = model.log_likelihood_from_casts(scan, ranges)
    err = float((torch.stack(lls) - batched).abs().max() / batched.abs().max())
    return dict(B=b, S=s, particles=n_particles, seconds=t, per_particle_s=t / n_particles,
                per_particle_cpu_s=c / n_particles, max_rel_diff=err)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "gbp.json"))
    ap.add_argument("--caster", default="lut" if "lut" in CASTERS else "marching")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)
    load0 = os.getloadavg()
    grid = office()
    caster = make_caster(args.caster, grid, MAX_RANGE)
    if args.quick:
        bs, ss, ps = (31, 61), (16,), (100, 1000)
    else:
        bs, ss, ps = (31, 61, 181, 361), (8, 16, 32), (100, 1000, 10000)
    rows, skipped = [], []
    for b in bs:
        for s in ss:
            for p in ps:
                rays = p * s * b
                if rays > MAX_RAYS:
                    skipped.append(dict(B=b, S=s, P=p, rays=rays, reason=f"rays {rays:.1e} > {MAX_RAYS:.0e}"))
                    continue
                row = bench_config(caster, b, s, p, gen)
                rows.append(row)
                print(f"B={b:4d} S={s:3d} P={p:6d}: cast {row['cast_s']:.4f} s  GP {row['gp_s']:.4f} s  "
                      f"total {row['total_s']:.4f} s  ({row['likelihoods_per_s']:.0f} likelihoods/s; CPU s: cast "
                      f"{row['cast_cpu_s']:.4f} GP {row['gp_cpu_s']:.4f} total {row['total_cpu_s']:.4f})", flush=True)
    extra = []
    for dtype, backend, p in ((torch.float32, "batched", 1000), (torch.float64, "gpytorch", 1000)):
        row = bench_config(caster, 61, 16, p, gen, dtype=dtype, backend=backend)
        extra.append(row)
        print(f"B=61 S=16 P={p} {row['dtype']} {backend}: GP {row['gp_s']:.4f} s total {row['total_s']:.4f} s", flush=True)
    paper = paper_per_particle(caster, 61, 16, 3 if args.quick else 5, gen)
    print(f"paper formulation (GPyTorch ExactGP per particle on S x B = {61 * 16} points): "
          f"{paper['per_particle_s']:.4f} s per particle (on {paper['particles']} particles), "
          f"max rel. diff to batched {paper['max_rel_diff']:.1e}", flush=True)

    def find(b, s, p, rs=rows):
        for r in rs:
            if (r["B"], r["S"], r["P"]) == (b, s, p):
                return r
        return None

    slopes = {}
    sp = [r for r in rows if r["B"] == 61 and r["S"] == 16]
    if len(sp) >= 2:
        slopes["gp_time_vs_P(B=61,S=16)"] = slope([r["P"] for r in sp], [r["gp_s"] for r in sp])
        slopes["cast_time_vs_P(B=61,S=16)"] = slope([r["P"] for r in sp], [r["cast_s"] for r in sp])
    sb = [r for r in rows if r["S"] == 16 and r["P"] == 100]
    if len(sb) >= 2:
        slopes["gp_time_vs_B(P=100,S=16)"] = slope([r["B"] for r in sb], [r["gp_s"] for r in sb])
        slopes["cast_time_vs_B(P=100,S=16)"] = slope([r["B"] for r in sb], [r["cast_s"] for r in sb])
    ss_ = [r for r in rows if r["B"] == 61 and r["P"] == 1000]
    if len(ss_) >= 2:
        slopes["total_time_vs_S(B=61,P=1000)"] = slope([r["S"] for r in ss_], [r["total_s"] for r in ss_])
    target = find(61, 16, 1000)
    summary = {}
    if target is not None:
        per_particle_batched = target["total_s"] / 1000
        summary = dict(
            target_config="P=1000, B=61, S=16",
            total_s=target["total_s"], total_cpu_s=target["total_cpu_s"], target_total_s=0.25,
            meets_time_target=target["total_s"] <= 0.25,
            speedup_vs_paper_gp_only=paper["per_particle_s"] / (target["gp_s"] / 1000),
            speedup_vs_paper_whole_update=paper["per_particle_s"] / per_particle_batched,
            speedup_vs_gpytorch_batched_gp=extra[1]["gp_s"] / target["gp_s"],
            float32_gp_speedup=target["gp_s"] / extra[0]["gp_s"],
        )
    # ---------------------------------------------------------------- table
    print()
    print(f"GBP likelihood benchmark, caster={args.caster!r}, map=office(), {torch.get_num_threads()} threads, "
          f"torch {torch.__version__}")
    print()
    print("| B | S | P | cast (s) | GP (s) | total (s) | likelihoods/s | rays/s | CPU s: cast / GP / total |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows + extra:
        label = str(r["P"]) if r in rows else f"{r['P']} ({r['dtype']}, {r['backend']})"
        print(f"| {r['B']} | {r['S']} | {label} | {r['cast_s']:.4f} | {r['gp_s']:.4f} | {r['total_s']:.4f} | "
              f"{r['likelihoods_per_s']:.0f} | {r['rays_per_s']:.2e} | {r['cast_cpu_s']:.4f} / {r['gp_cpu_s']:.4f} / "
              f"{r['total_cpu_s']:.4f} |")
    print()
    print(f"paper formulation, one GPyTorch ExactGP per particle on all S x B points (B=61, S=16; measured on "
          f"{paper['particles']} particles, casting excluded): {paper['per_particle_s'] * 1e3:.1f} ms per particle")
    for k, v in slopes.items():
        print(f"log-log slope {k}: {v:.2f}")
    for k, v in summary.items():
        print(f"{k}: {v:.3g}" if isinstance(v, float) else f"{k}: {v}")
    for sk in skipped:
        print(f"skipped B={sk['B']} S={sk['S']} P={sk['P']}: {sk['reason']}")
    out = dict(benchmark="gbp", machine=machine_info(), load_average_start=load0, load_average_end=os.getloadavg(), caster=args.caster, map="office()", quick=args.quick,
               rows=rows, extra=extra, paper_per_particle=paper, slopes=slopes, summary=summary, skipped=skipped)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
