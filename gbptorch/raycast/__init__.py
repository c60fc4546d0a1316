"""Batched ray casting on occupancy grids.

``ExactCaster`` (grid traversal, the reference), ``MarchingCaster`` (sphere tracing on a
conservative distance field, exact up to float rounding) and ``LookupTableCaster`` (precomputed
ranges per (cell, heading bin)). ``make_caster(name, grid, max_range, **kw)`` builds one by name:
``"exact"``, ``"marching"`` or ``"lut"``.
"""

from __future__ import annotations

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.raycast.exact import ExactCaster
from gbptorch.raycast.lut import LookupTableCaster
from gbptorch.raycast.marching import MarchingCaster
from gbptorch.raycast.moments import MomentTable

__all__ = ["RayCaster", "ExactCaster", "MarchingCaster", "LookupTableCaster", "MomentTable", "make_caster", "CASTERS"]

CASTERS: dict[str, type] = {"exact": ExactCaster, "marching": MarchingCaster, "lut": LookupTableCaster}


def make_caster(name: str, grid: OccupancyGrid, max_range: float, **kwargs) -> RayCaster:
    """Build the caster called ``name`` (``"exact"``, ``"marching"``, ``"lut"``) for ``grid``;
    ``kwargs`` go to its constructor (e.g. ``unknown_is_occupied``, ``theta_bins``)."""
    key = str(name).lower()
    if key not in CASTERS:
        raise ValueError(f"unknown ray caster {name!r}; choose one of {sorted(CASTERS)}")
    return CASTERS[key](grid, max_range, **kwargs)
