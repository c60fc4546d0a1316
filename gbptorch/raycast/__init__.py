"""Batched ray casting on occupancy grids.

``ExactCaster`` (grid traversal, the reference), ``MarchingCaster`` (sphere tracing on a
conservative distance field, exact up to float rounding) and ``LookupTableCaster`` (precomputed
ranges per (cell, heading bin)). ``make_caster(name, grid, range_max, **kw)`` builds one by name:
``"exact"``, ``"marching"`` or ``"lut"``.
"""

from __future__ import annotations

import inspect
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
    ``unknown_is_occupied``, ``theta_bins``).

    Raises:
        ValueError: an unknown caster name.
        TypeError: ``range_max`` is missing, or a keyword argument the caster's constructor does
            not take (named, with the ones it takes).
    """
    key = str(name).lower()
    if key not in CASTERS:
        raise ValueError(f"unknown ray caster {name!r}; choose one of {sorted(CASTERS)}")
    cls = CASTERS[key]
    params = inspect.signature(cls.__init__).parameters
    takes = [p for p in params if p not in ("self", "grid", "range_max")]
    open_ended = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    unknown = [] if open_ended else sorted(set(kwargs) - set(takes))
    if unknown:
        raise TypeError(f"make_caster({name!r}) got unexpected keyword argument(s) {unknown}; "
                        f"{cls.__name__} takes range_max and {takes}")
    if range_max is None:
        raise TypeError("make_caster() needs range_max (the maximum range in metres)")
    return cls(grid, range_max, **kwargs)
