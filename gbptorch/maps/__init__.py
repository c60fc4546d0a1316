"""Occupancy maps: the grid, ROS map_server files and synthetic environments."""

from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.maps.io import load_map, save_map
from gbptorch.maps.synthetic import cluttered, office, office_waypoints, rectangular_room

__all__ = [
    "CellState",
    "OccupancyGrid",
    "load_map",
    "save_map",
    "rectangular_room",
    "office",
    "office_waypoints",
    "cluttered",
]
