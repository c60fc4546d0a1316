"""Batched ray casting on occupancy grids.

``ExactCaster`` (grid traversal, the reference), ``MarchingCaster`` (sphere tracing on a
conservative distance field, exact up to float rounding) and ``LookupTableCaster`` (precomputed
ranges per (cell, heading bin)). ``make_caster(name, grid, range_max, **kw)`` builds one by name:
``"exact"``, ``"marching"`` or ``"lut"``.
"""

from __future__ import annotations

import warnings
from typing import Optional

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.raycast.exact import ExactCaster
from gbptorch.raycast.lut import LookupTableCaster
from gbptorch.raycast.marching import MarchingCaster
from gbptorch.raycast.moments import MomentTable

__all__ = ["RayCaster", "ExactCaster", "MarchingCaster", "LookupTableCaster", "MomentTable", "make_caster", "CASTERS"]

CASTERS: dict[str, type] = {"exact": ExactCaster, "marching": MarchingCaster, "lut": LookupTableCaster}


def make_caster(name: str, grid: OccupancyGrid, range_max: Optional[float] = None, **kwargs) -> RayCaster:
    """Build the caster called ``name`` (``"exact"``, ``"marching"``, ``"lut"``) for ``grid``
    with maximum range ``range_max`` (m); ``kwargs`` go to its constructor (e.g.
    ``unknown_is_occupied``, ``theta_bins``). ``max_range=`` is the deprecated name of
    ``range_max``."""
    if "max_range" in kwargs:
        warnings.warn("make_caster(max_range=...) is deprecated; use range_max=", DeprecationWarning, stacklevel=2)
        legacy = kwargs.pop("max_range")
        range_max = legacy if range_max is None else range_max
    if range_max is None:
        raise TypeError("make_caster() needs range_max (the maximum range in metres)")
    key = str(name).lower()
    if key not in CASTERS:
        raise ValueError(f"unknown ray caster {name!r}; choose one of {sorted(CASTERS)}")
    return CASTERS[key](grid, range_max, **kwargs)
