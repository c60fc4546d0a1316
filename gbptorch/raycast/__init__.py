"""Batched ray casting on occupancy grids.

``ExactCaster`` (grid traversal, the reference), ``MarchingCaster`` (sphere tracing on a
conservative distance field, exact up to ~1e-3 cells) and ``LookupTableCaster`` (precomputed
ranges per (cell, heading bin)). ``make_caster(name, grid, max_range, **kw)`` builds one by name:
``"exact"``, ``"marching"`` or ``"lut"``.
"""

from __future__ import annotations

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.raycast.exact import ExactCaster

__all__ = ["RayCaster", "ExactCaster", "make_caster", "CASTERS"]

CASTERS: dict[str, type] = {"exact": ExactCaster}

try:
    from gbptorch.raycast.marching import MarchingCaster  # noqa: F401

    CASTERS["marching"] = MarchingCaster
    __all__.append("MarchingCaster")
except ImportError:  # pragma: no cover - during development
    pass
try:
    from gbptorch.raycast.lut import LookupTableCaster  # noqa: F401

    CASTERS["lut"] = LookupTableCaster
    __all__.append("LookupTableCaster")
except ImportError:  # pragma: no cover
    pass


def make_caster(name: str, grid: OccupancyGrid, max_range: float, **kwargs) -> RayCaster:
    """Build the caster called ``name`` (``"exact"``, ``"marching"``, ``"lut"``) for ``grid``;
    ``kwargs`` go to its constructor (e.g. ``unknown_is_occupied``, ``theta_bins``)."""
    key = str(name).lower()
    if key not in CASTERS:
        raise ValueError(f"unknown ray caster {name!r}; choose one of {sorted(CASTERS)}")
    return CASTERS[key](grid, max_range, **kwargs)
