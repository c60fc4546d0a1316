"""A simulated world richer than the map the models are given.

By default the simulator casts in the same map the models score against, with independent
per-beam noise: the beam model's own generative model. :func:`richer_world` builds what a real
robot meets instead, from the map and a seed:

* **unmapped objects** (furniture, standing people): ``objects`` circles of radius drawn from
  ``object_radius`` (m), at random free positions at least their radius plus 0.1 m from the
  mapped obstacles; a sensor inside one sees through it (a planned path may cross it);
* **map misalignment**: the world is the map moved by ``misalignment = (dx, dy, dtheta)``
  (m, m, rad), the rotation about the map's centre — the map is slightly wrong everywhere;
* **glass panes**: ``glass`` stretches of wall, each a disc of diameter ``glass_length`` (m) of
  occupied cells around a random wall-surface cell, that the laser sees through: every beam
  that meets a pane returns what lies behind it (often the maximum range), a beam-correlated
  error over a span of beams, which independent per-beam models cannot represent.

``Sensor.from_config(grid, cfg)`` with ``cfg["world"] = {...}`` (the sensor config key
``world``) simulates in this world while the models keep the map.

Example:
    >>> from gbptorch.maps import office
    >>> world = richer_world(office(), objects=4, glass=1, seed=0)
    >>> world.grid.shape == office().shape, world.objects.num_people
    (True, 4)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import torch

from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.sim import People

__all__ = ["World", "richer_world"]


@dataclass
class World:
    """The simulated world: its grid (the map moved and with glass panes cleared), the
    unmapped objects, and where the panes are (``glass_cells (G, 2)`` rows/cols of the map)."""

    grid: OccupancyGrid
    objects: Optional[People]
    glass_cells: torch.Tensor
    misalignment: tuple


def _check(name: str, value: float, low: float = 0.0) -> float:
    v = float(value)
    if not math.isfinite(v) or v < low:
        raise ValueError(f"world.{name} must be a finite number >= {low}, got {value!r}")
    return v


def richer_world(grid: OccupancyGrid, objects: int = 6, object_radius: Sequence[float] = (0.15, 0.4),
                 misalignment: Sequence[float] = (0.05, 0.05, 0.01), glass: int = 2, glass_length: float = 1.5,
                 seed: int = 0) -> World:
    """Build the world of the module docstring from ``grid`` (deterministic in ``seed``)."""
    if int(objects) != objects or objects < 0:
        raise ValueError(f"world.objects must be an integer >= 0, got {objects!r}")
    if int(glass) != glass or glass < 0:
        raise ValueError(f"world.glass must be an integer >= 0, got {glass!r}")
    if len(object_radius) != 2 or not 0 < float(object_radius[0]) <= float(object_radius[1]):
        raise ValueError(f"world.object_radius must be [r_min, r_max] with 0 < r_min <= r_max, got {object_radius!r}")
    if len(misalignment) != 3 or not all(math.isfinite(float(v)) for v in misalignment):
        raise ValueError(f"world.misalignment must be three finite numbers (dx, dy, dtheta), got {misalignment!r}")
    glass_length = _check("glass_length", glass_length)
    gen = torch.Generator().manual_seed(int(seed))
    states = grid.states.clone()
    res = grid.resolution
    h, w = grid.shape

    # glass panes: discs of occupied cells around wall-surface cells, made free
    occ = grid.occupied.cpu()
    free = grid.free.cpu()
    pad = torch.nn.functional.pad(free[None, None].float(), (1, 1, 1, 1))[0, 0]
    near_free = (pad[:-2, 1:-1] + pad[2:, 1:-1] + pad[1:-1, :-2] + pad[1:-1, 2:]) > 0
    surface = torch.nonzero(occ & near_free)
    panes = []
    if glass and surface.shape[0]:
        pick = surface[torch.randperm(surface.shape[0], generator=gen)[:int(glass)]]
        rr, cc = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        rad = 0.5 * glass_length / res
        for r0, c0 in pick.tolist():
            disc = ((rr - r0) ** 2 + (cc - c0) ** 2 <= rad * rad) & occ
            states[disc.to(states.device)] = int(CellState.FREE)
            panes.append(torch.nonzero(disc))
    glass_cells = torch.cat(panes) if panes else torch.zeros(0, 2, dtype=torch.long)

    # unmapped objects in free space, clear of the mapped obstacles
    people = None
    if objects:
        lo, hi = float(object_radius[0]), float(object_radius[1])
        radii = lo + (hi - lo) * torch.rand(int(objects), generator=gen)
        dist = grid.distance_field.cpu()
        centres = []
        for r in radii.tolist():
            ok = torch.nonzero(free & (dist > r + 0.1))
            if ok.shape[0] == 0:
                raise ValueError(f"world: no free space for an object of radius {r:.2f} m")
            cell = ok[int(torch.randint(ok.shape[0], (1,), generator=gen))]
            centres.append(grid.cell_to_world(cell[0:1], cell[1:2])[0].float())
        people = People(torch.stack(centres), radii, solid=False)

    # misalignment: the world is the map moved by (dx, dy) and rotated by dtheta about its centre
    dx, dy, dth = (float(v) for v in misalignment)
    ox, oy, oth = grid.origin
    cx, cy = grid.grid_to_world_points(torch.tensor([w * res / 2, h * res / 2], dtype=torch.float64)).tolist()
    c, s = math.cos(dth), math.sin(dth)
    nx = cx + c * (ox - cx) - s * (oy - cy) + dx
    ny = cy + s * (ox - cx) + c * (oy - cy) + dy
    world_grid = OccupancyGrid(states, res, (nx, ny, oth + dth), name=f"{grid.name}+world")
    return World(world_grid, people, glass_cells, (dx, dy, dth))
