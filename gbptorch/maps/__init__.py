"""Occupancy maps: the grid, ROS map_server files and synthetic environments."""

from gbptorch.maps.grid import CellState, OccupancyGrid

__all__ = ["CellState", "OccupancyGrid"]

try:  # filled in as the modules land
    from gbptorch.maps.io import load_map, save_map  # noqa: F401

    __all__ += ["load_map", "save_map"]
except ImportError:  # pragma: no cover
    pass
try:
    from gbptorch.maps.synthetic import cluttered, office, rectangular_room  # noqa: F401

    __all__ += ["office", "cluttered", "rectangular_room"]
except ImportError:  # pragma: no cover
    pass
