"""A configured planar laser: its beam angles, its ray caster on a map and its scan simulator.

``Sensor`` ties together what every experiment and most library users need for one laser on
one map: ``angles (B,)`` (radians in the sensor frame, ascending, centred on the heading), the
:class:`~gbptorch.raycast.base.RayCaster` that the beam model and the GBP score against, and the
:class:`~gbptorch.sim.ScanSimulator` that produces noisy scans (``LaserScan``, REP 117 values)
at world poses ``(P, 3)`` from the same caster.

Example:
    >>> from gbptorch.maps import office
    >>> from gbptorch.sensor import Sensor
    >>> sensor = Sensor.from_config(office(), dict(num_beams=61, fov=3.14159, range_max=10.0, caster="marching"))
    >>> sensor.num_beams, sensor.range_max
    (61, 10.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import torch

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast import RayCaster, make_caster
from gbptorch.scans import beam_angles
from gbptorch.sim import ScanSimulator
from gbptorch.validation import boolean, integer, number
from gbptorch.world import World, richer_world

__all__ = ["Sensor", "canonical_angles"]

#: keys of a sensor config (``conf/sensor/*.yaml``)
SENSOR_KEYS = ("num_beams", "fov", "range_min", "range_max", "caster", "unknown_is_occupied", "noise", "world")


def canonical_angles(num_beams: int, fov: float = math.pi, dtype=torch.float32, device=None) -> torch.Tensor:
    """``(B,)`` beam angles: :func:`gbptorch.scans.beam_angles` computed in float64 and rounded
    to 1e-9 rad before the cast to ``dtype``, so beams that coincide in two beam counts (31 beams
    are every 6th of 181) get bit-identical angles and shared casts reproduce exactly."""
    a = beam_angles(integer(num_beams, "num_beams", low=1), number(fov, "fov", low=0.0, low_open=True),
                    dtype=torch.float64)
    return (torch.round(a * 1e9) / 1e9).to(dtype=dtype, device=device)


@dataclass
class Sensor:
    """A configured laser: beam angles ``(B,)``, its caster, and a scan simulator."""

    angles: torch.Tensor
    caster: RayCaster
    simulator: ScanSimulator
    range_min: float
    range_max: float
    world: Optional[World] = None  # the simulator's world when it is richer than the map

    @property
    def num_beams(self) -> int:
        return int(self.angles.numel())

    @classmethod
    def from_config(cls, grid: OccupancyGrid, cfg: Mapping[str, Any], device="cpu", dtype=torch.float32,
                    caster: Optional[RayCaster] = None, num_beams: Optional[int] = None) -> "Sensor":
        """Build from a ``conf/sensor`` mapping (``num_beams``, ``fov``, ``range_min``,
        ``range_max``, ``caster``, ``unknown_is_occupied``, ``noise``: the simulator's error
        sources, ``world``: ``None`` to simulate in the map, or the arguments of
        :func:`gbptorch.world.richer_world` (``{}``: its defaults) to simulate scans in a world
        the models' map does not know). ``caster`` reuses an existing caster (it must match the map and
        ``range_max``); ``num_beams`` overrides the config's beam count. Unknown keys raise
        ``ValueError`` naming them."""
        unknown = sorted(set(cfg) - set(SENSOR_KEYS))
        if unknown:
            raise ValueError(f"sensor config: unknown keys {unknown}; expected some of {list(SENSOR_KEYS)}")
        if "range_max" not in cfg:
            raise ValueError("sensor config: 'range_max' is required")
        range_max = number(cfg["range_max"], "sensor.range_max", low=0.0, low_open=True)
        range_min = number(cfg.get("range_min", 0.0), "sensor.range_min", low=0.0)
        unknown_is_occupied = boolean(cfg.get("unknown_is_occupied", False), "sensor.unknown_is_occupied")
        b = integer(cfg["num_beams"] if num_beams is None else num_beams, "sensor.num_beams", low=1)
        fov = number(cfg.get("fov", math.pi), "sensor.fov (radians)", low=0.0, low_open=True)
        if caster is None:
            caster = make_caster(str(cfg.get("caster", "exact")), grid, range_max,
                                 unknown_is_occupied=unknown_is_occupied)
        noise = dict(cfg.get("noise", {}) or {})
        world, sim_caster, objects = None, caster, None
        if cfg.get("world") is not None:
            if not isinstance(cfg["world"], Mapping):
                raise ValueError(f"sensor config: 'world' must be null or a mapping of richer_world arguments, "
                                 f"got {cfg['world']!r}")
            world = richer_world(grid, **dict(cfg["world"]))
            sim_caster = make_caster(str(cfg.get("caster", "exact")), world.grid.to(grid.device), range_max,
                                     unknown_is_occupied=unknown_is_occupied)
            objects = world.objects
        sim = ScanSimulator(sim_caster, range_min=range_min, people=objects, **noise)
        angles = canonical_angles(b, fov, dtype=dtype, device=device)
        return cls(angles, caster, sim, range_min, range_max, world)
