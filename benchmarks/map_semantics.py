"""Map semantics, on evidence: do unknown cells (and the map edge) stop rays, and which
occupancy threshold makes a greyscale SLAM map's obstacles obstacles?

Two questions of issue 9 item 3, answered with the data the project has:

1. **Real map files** (Willow, Stata; ../shared/datasets/maps). The reference queries
   (``raycast_reference_queries.npz``: 1000 rays per map from known-free cells, ranges of an
   independent exact traversal where a pixel is an obstacle when its value is < 128, i.e. an
   occupancy probability > 0.5) are compared with our casts of the map as ``load_map`` reads it,
   for the yaml's ``occupied_thresh`` 0.65 and for 0.5, with unknown cells passing rays
   (``unknown_is_occupied=False``) or stopping them (True, AMCL). Also: the share of dark pixels
   (p > 0.5) that the thresholds leave UNKNOWN.
2. **A real log** (Intel, validation split: map from the scans 0 mod 4, the scans 2 mod 4 scored
   at their corrected poses and tracked from raw odometry). The beam model and the GBP (fitted on
   the validation split, S = 16 casts per particle) score the scans with unknown cells passing
   or stopping rays: mean log-likelihood per scan at the true pose, and the share of scans where
   stopping scores higher; the beam model also tracks the scans (500 particles, 3 seeds).

    .venv/bin/python benchmarks/map_semantics.py --threads 2       # ~5 min
    .venv/bin/python benchmarks/map_semantics.py --skip-intel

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


def intel_rows(beams: int, seeds: list[int], cache_dir: str) -> list[dict]:
    from gbptorch.experiments.real_log import build_model, intel_setup, summarize, track_errors
    from gbptorch.models import BeamModel, GBPModel

    setup = intel_setup()
    grid, index = setup.val_grid, setup.val_index
    sub = setup.scans.subsample(beams)
    rm = float(setup.scans.range_max)
    hp = build_model(setup, "gbp", beams, cache_dir=cache_dir, split="val").hyperparameters()
    for key in ("samples", "moments", "sigma_x"):
        hp.pop(key, None)
    scans = sub[index]
    truth = setup.truth[index].float()
    scores, rows = {}, []
    for stop in (False, True):
        caster = make_caster("lut", grid, rm, unknown_is_occupied=stop, cache_dir=cache_dir)
        beam = BeamModel(caster, sigma_hit=0.1)
        gbp = GBPModel(caster, sigma_x=(0.05, 0.05, 0.01), samples=16, **hp)
        for label, model in (("beam", beam), ("gbp", gbp)):
            ll = torch.stack([model.log_likelihood(scans[i], truth[i:i + 1])[0].double()
                              for i in range(len(index))])
            scores[(label, stop)] = ll
        runs = [track_errors(setup, beam, beams, seed, split="val") for seed in seeds]
        s = summarize(runs)
        rows.append(dict(model="beam", unknown_stops=stop, what="tracking", median_m=s["median"],
                         seeds_gt_1m=s["runs_over_1m"], seeds=len(seeds)))
    for label in ("beam", "gbp"):
        a, b = scores[(label, False)], scores[(label, True)]
        rows.append(dict(model=label, what="log p(z | truth)", mean_ll_pass=float(a.mean()),
                         mean_ll_stop=float(b.mean()), mean_gain_stop=float((b - a).mean()),
                         frac_scans_stop_better=float((b > a).double().mean()),
                         frac_scans_equal=float((b == a).double().mean()), scans=len(index)))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--beams", type=int, default=61)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--skip-intel", action="store_true")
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
    intel = [] if args.skip_intel else intel_rows(args.beams, args.seeds, args.cache_dir)
    if intel:
        print(f"\n## Intel, validation split, {args.beams} beams\n")
        print(markdown_table([r for r in intel if r["what"] != "tracking"]))
        print()
        print(markdown_table([r for r in intel if r["what"] == "tracking"]))
    write_results("map_semantics", rows + intel, extra=dict(threads=threads, beams=args.beams))


if __name__ == "__main__":
    main()
