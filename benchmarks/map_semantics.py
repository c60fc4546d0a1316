"""Map semantics, on evidence: do unknown cells (and the map edge) stop rays, and which
occupancy threshold makes a greyscale SLAM map's obstacles obstacles?

Two questions, answered with the data the project has:

1. **Real map files** (Willow, Stata; ../shared/datasets/maps). The reference queries
   (``raycast_reference_queries.npz``: 1000 rays per map from known-free cells, ranges of an
   independent exact traversal where a pixel is an obstacle when its value is < 128, i.e. an
   occupancy probability > 0.5) are compared with our casts of the map as ``load_map`` reads it,
   for the yaml's ``occupied_thresh`` 0.65 and for 0.5, with unknown cells passing rays
   (``unknown_is_occupied=False``) or stopping them (True, AMCL). Also: the share of dark pixels
   (p > 0.5) that the thresholds leave UNKNOWN.
2. **Real logs** (Intel, ACES, fr079; the protocol of :mod:`gbptorch.experiments.real_log`: map
   from the even scans, odd scans at their corrected poses and tracked from the raw odometry).
   The beam model with unknown cells passing or stopping rays, and the GBP with
   ``unknown_cells`` free / occupied / mixture, at their defaults otherwise: the mean
   log-likelihood per scan at the true pose (every 5th odd scan), the gain over passing (free)
   and the share of scans where it is higher; each variant also tracks the odd scans (500
   particles, 3 seeds).

    .venv/bin/python benchmarks/map_semantics.py --threads 1       # maps and three logs
    .venv/bin/python benchmarks/map_semantics.py --maps-only       # the map files and the logs' map checks
    .venv/bin/python benchmarks/map_semantics.py --logs            # the map files only

3. **Map settings** (``build_map``'s defaults against the book's ``l_free = log(0.4/0.6)`` with
   max-range readings carving free space): the odd scans' hits re-cast from their corrected
   poses on the map of the even scans.

Writes ``benchmarks/results/map_semantics.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import markdown_table, set_threads, write_results  # noqa: E402
from gbptorch.data.datasets import reference_rays, shared_datasets_dir  # noqa: E402
from gbptorch.maps.io import load_map  # noqa: E402
from gbptorch.raycast import make_caster  # noqa: E402

MAPS = {"stata": ("stata_basement.yaml", ""), "willow": ("willow-full-0.05.yaml", "willow_")}


def map_rows(root: Path) -> list[dict]:
    npz = np.load(root / "maps" / "raycast_reference_queries.npz")
    rows = []
    for name, (yaml_name, prefix) in MAPS.items():
        dark = None
        for occ_t in (0.65, 0.5):
            grid = load_map(root / "maps" / yaml_name, occupied_thresh=occ_t, free_thresh=min(0.196, occ_t - 1e-3))
            if dark is None:
                dark = torch.from_numpy(np.ascontiguousarray(npz[prefix + "occupied"][::-1]))
            unknown_dark = float((grid.unknown & dark).sum()) / float(dark.sum())
            x, y, th, ref, range_max = reference_rays(npz, prefix)
            assert bool(grid.free[(y / grid.resolution).long(), (x / grid.resolution).long()].all())
            for stop in (False, True):
                caster = make_caster("marching", grid, range_max, unknown_is_occupied=stop)
                err = np.abs(caster.cast_rays(x, y, th).double().numpy() - ref)
                rows.append(dict(map=name, occupied_thresh=occ_t, unknown_stops=stop,
                                 dark_pixels_unknown=round(unknown_dark, 4),
                                 median_err_m=float(np.median(err)),
                                 frac_err_gt_0p1m=float((err > 0.1).mean()),
                                 frac_err_gt_1m=float((err > 1.0).mean())))
    return rows


def map_settings_rows(log: str) -> list[dict]:
    """How well maps built from a log's even scans predict its odd scans: the odd scans' hits
    re-cast (marching caster) from their corrected poses, for ``build_map``'s defaults and for the
    book's settings (``l_free = log(0.4/0.6)``, max-range readings carve free space): the share of
    hits whose cast lies more than 0.5 m *beyond* the reading (the map has no wall where the world
    has one), the share within 0.1 m, and the median of reading - cast."""
    from gbptorch.experiments.real_log import log_setup
    from gbptorch.mapping import L_FREE_BOOK, build_map

    setup = log_setup(log, max_steps=1200 if log == "fr079" else None)
    sc, gt, odd, even = setup.scans, setup.truth, setup.track_index, setup.map_index
    hit = sc.is_hit[odd]
    rows = []
    for label, kw in (("defaults", {}), ("book: l_free log(0.4/0.6), carve max range",
                                         dict(l_free=L_FREE_BOOK, carve_max_range=True))):
        grid = setup.grid if not kw else build_map(sc[even], gt[even], **kw).grid
        cast = make_caster("marching", grid, float(sc.range_max)).cast(gt[odd].float(), sc.angles)
        d = (sc.ranges[odd] - cast)[hit]
        rows.append(dict(log=log, map=label, what="map check", hits=int(d.numel()),
                         cast_beyond_reading_over_0_5m=float((d < -0.5).float().mean()),
                         within_0_1m=float((d.abs() < 0.1).float().mean()), median_reading_minus_cast_m=float(d.median())))
        print(f"  {log} map check, {label}: {rows[-1]}", flush=True)
    return rows


def log_rows(log: str, beams: int, seeds: list[int], cache_dir: str, stride: int = 5) -> list[dict]:
    """Unknown cells passing or stopping rays on a real log's map (the even scans'): every
    ``stride``-th odd scan scored at its corrected pose by the beam model and by the GBP with
    ``unknown_cells`` free / occupied / mixture, and both models tracking the odd scans."""
    from gbptorch.experiments.real_log import log_setup, make_model, summarize, track

    setup = log_setup(log, max_steps=1200 if log == "fr079" else None)
    sub = setup.scans.subsample(beams)
    index = setup.track_index[::stride]
    scans, truth = sub[index], setup.truth[index].float()
    variants = [("beam", "pass", dict(unknown_is_occupied=False)), ("beam", "stop", dict(unknown_is_occupied=True))]
    variants += [("gbp", u, dict(unknown_cells=u)) for u in ("free", "occupied", "mixture")]
    scores, rows = {}, []
    for label, unknown, kw in variants:
        model = make_model(setup, label, beams, cache_dir=cache_dir, **kw)
        ll = torch.stack([model.log_likelihood(scans[i], truth[i:i + 1])[0].double() for i in range(len(index))])
        scores[(label, unknown)] = ll
        s = summarize([track(setup, model, beams, seed) for seed in seeds])
        rows.append(dict(log=log, model=label, unknown=unknown, what="tracking", median_m=s["median"], p95_m=s["p95"],
                         over_0_5m=s["share_over"], seeds_gt_1m=s["runs_over_1m"], seeds=len(seeds),
                         ms_per_update=s["ms_per_step"]))
        print(f"  {log} {label} unknown {unknown}: mean log p(z | truth) {float(ll.mean()):.2f}, {rows[-1]}", flush=True)
    for (label, unknown), ll in scores.items():
        ref = scores[(label, "pass" if label == "beam" else "free")]
        rows.append(dict(log=log, model=label, unknown=unknown, what="log p(z | truth)", mean_ll=float(ll.mean()),
                         mean_gain=float((ll - ref).mean()), frac_scans_better=float((ll > ref).double().mean()),
                         scans=len(index)))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--beams", type=int, default=61)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--logs", nargs="*", default=["intel", "aces", "fr079"], help="real logs (none: map files only)")
    p.add_argument("--maps-only", action="store_true", help="the logs' map checks, without scoring and tracking")
    p.add_argument("--cache-dir", default="outputs/cache")
    args = p.parse_args()
    threads = set_threads(args.threads)
    root = shared_datasets_dir()
    if root is None:
        print("needs ../shared/datasets (or GBPTORCH_DATASETS): skipped")
        return
    rows = map_rows(Path(root))
    print(f"## reference queries (threads {threads})\n")
    print(markdown_table(rows))
    checks = [r for log in args.logs for r in map_settings_rows(log)]
    if checks:
        print("\n## maps from the even scans: the odd scans' hits re-cast from their corrected poses\n")
        print(markdown_table(checks))
    logs = [] if args.maps_only else [r for log in args.logs for r in log_rows(log, args.beams, args.seeds,
                                                                               args.cache_dir)]
    if logs:
        print(f"\n## real logs, {args.beams} beams\n")
        print(markdown_table([r for r in logs if r["what"] != "tracking"]))
        print()
        print(markdown_table([r for r in logs if r["what"] == "tracking"]))
    write_results("map_semantics", rows + checks + logs, extra=dict(threads=threads, beams=args.beams))


if __name__ == "__main__":
    main()
