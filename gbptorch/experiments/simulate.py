"""``experiment=simulate``: scans simulated at random free poses of a map.

Writes ``results.json`` (poses, per-scan statistics, the configuration) and ``simulate.png``
(map, poses and beams) into the run's output directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import matplotlib.pyplot as plt
import torch

from gbptorch.experiments.configs import SimulateConfig, experiment
from gbptorch.experiments.common import build_sensor, check_device, check_float, check_int, write_json
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.plotting import plot_beams, plot_map, plot_poses, save_figure

__all__ = ["run"]


@experiment(SimulateConfig)
def run(grid: OccupancyGrid, sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        num_poses: int, clearance: float) -> dict:
    """Simulate ``num_poses`` scans; returns the results dict (also written to disk)."""
    check_device(device)
    num_poses = check_int("experiment.num_poses", num_poses)
    clearance = check_float("experiment.clearance", clearance, low=0.0)
    out = Path(output_dir)
    gen = torch.Generator(device=device).manual_seed(int(seed))
    grid = grid.to(device)
    s = build_sensor(grid, sensor, device=device)
    poses = grid.sample_free_poses(num_poses, generator=gen, clearance=clearance)
    scan = s.simulator.simulate(poses, s.angles, generator=gen)
    expected = s.caster.cast(poses, s.angles)
    r = scan.ranges
    results = {
        "map": {"name": grid.name, "shape": list(grid.shape), "resolution": grid.resolution,
                "origin": list(grid.origin)},
        "num_beams": int(s.angles.numel()),
        "poses": poses,
        "valid_fraction": scan.valid.float().mean(dim=1),
        "max_range_fraction": scan.is_max.float().mean(dim=1),
        "mean_hit_range": torch.where(scan.is_hit, r, torch.zeros_like(r)).sum(1) / scan.is_hit.sum(1).clamp(min=1),
        "mean_abs_error_vs_raycast": (torch.where(scan.is_hit, (r - expected).abs(), torch.zeros_like(r)).sum(1)
                                      / scan.is_hit.sum(1).clamp(min=1)),
    }
    fig, ax = plt.subplots(figsize=(9, 7))
    plot_map(grid, ax)
    for i in range(num_poses):
        plot_beams(ax, poses[i], s.angles, r[i], s.range_max, valid=scan.valid[i])
    plot_poses(ax, poses, label="sensor poses")
    ax.legend(loc="upper right")
    save_figure(fig, out / "simulate.png")
    from gbptorch.threads import thread_record

    write_json({"threads": thread_record(), **results}, out / "results.json")
    return results
