"""The ray-caster interface shared by every implementation.

Convention:
    ``cast(poses (P, 3), angles (B,)) -> ranges (P, B)``: ``poses`` are *sensor* poses in the
    world (map) frame, ``angles`` are beam directions relative to the sensor heading (radians),
    ranges are metres from the sensor to the first occupied cell's boundary, clamped to
    ``max_range``. A ray that leaves the map without a hit returns ``max_range``; unknown cells
    are free unless ``unknown_is_occupied``; a ray starting inside an occupied cell returns 0.
    Implementations work on flat rays in the grid frame (:meth:`RayCaster.cast_rays`), so the
    map's origin (including its yaw) is applied exactly once, in :meth:`RayCaster.cast`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from gbptorch.maps.grid import OccupancyGrid

__all__ = ["RayCaster"]


class RayCaster(ABC):
    """Base class: subclasses implement :meth:`cast_rays` on grid-frame rays.

    Args:
        grid: the occupancy grid.
        max_range: maximum range in metres.
        unknown_is_occupied: treat unknown cells as obstacles (default: free, as range_libc).
    """

    def __init__(self, grid: OccupancyGrid, max_range: float, unknown_is_occupied: bool = False) -> None:
        if not max_range > 0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        self.grid = grid
        self.max_range = float(max_range)
        self.unknown_is_occupied = bool(unknown_is_occupied)

    def obstacle_mask(self) -> Tensor:
        """``(H, W)`` bool: cells that stop a ray."""
        occ = self.grid.occupied
        return occ | self.grid.unknown if self.unknown_is_occupied else occ

    @abstractmethod
    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """Ranges (m) for flat rays ``x, y, theta (N,)`` given in the grid frame (metres)."""

    def cast(self, poses: Tensor, angles: Tensor) -> Tensor:
        """Ranges ``(P, B)`` for world sensor poses ``(P, 3)`` and beam angles ``(B,)``."""
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        if angles.dim() != 1:
            raise ValueError(f"angles must be (B,), got {tuple(angles.shape)}")
        g = self.grid.world_to_grid(poses)
        p, b = poses.shape[0], angles.shape[0]
        x = g[:, 0:1].expand(p, b).reshape(-1)
        y = g[:, 1:2].expand(p, b).reshape(-1)
        th = (g[:, 2:3] + angles.to(g)[None, :]).reshape(-1)
        return self.cast_rays(x, y, th).reshape(p, b).to(poses.dtype)
