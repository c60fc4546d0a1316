"""The occupancy grid: the bottom layer every caster, model and filter reads.

Convention:
    ``states (H, W)`` is indexed ``[row, col]`` with row 0 at the *bottom* of the map (the
    ROS ``nav_msgs/OccupancyGrid`` data order; image files store row 0 at the top, and
    :mod:`gbptorch.maps.io` flips them). ``origin = (x, y, yaw)`` is the world pose of the
    lower-left corner of cell ``(0, 0)``, as in ROS map_server. The *grid frame* has its
    origin at that corner and its x axis along the columns; a point ``(gx, gy)`` in the grid
    frame lies in cell ``(floor(gy / resolution), floor(gx / resolution))``. World poses are
    transformed into the grid frame once, at the map's boundary (:meth:`world_to_grid`), so a
    map with a non-zero origin yaw (the Stata basement map has 3.14 rad) is handled exactly.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from gbptorch.geometry import compose, inverse, wrap_angle
from gbptorch.validation import number

__all__ = ["CellState", "OccupancyGrid"]


class CellState(IntEnum):
    """Cell states stored in :attr:`OccupancyGrid.states`."""

    FREE = 0
    OCCUPIED = 1
    UNKNOWN = 2


class OccupancyGrid:
    """A 2-D occupancy grid with resolution, origin and a cached distance field.

    Args:
        states: ``(H, W)`` integer tensor of :class:`CellState` values, row 0 at the bottom.
        resolution: cell side in metres (> 0).
        origin: ``(x, y, yaw)`` world pose of cell (0, 0)'s lower-left corner.
        name: a label for messages and plots.

    Example:
        >>> grid = OccupancyGrid.from_occupancy(torch.zeros(40, 60, dtype=torch.bool), 0.05)
        >>> grid.size_m
        (3.0, 2.0)
    """

    def __init__(
        self,
        states: Tensor,
        resolution: float,
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        name: str = "map",
    ) -> None:
        states = torch.as_tensor(states)
        if states.dim() != 2 or states.shape[0] == 0 or states.shape[1] == 0:
            raise ValueError(f"map {name!r}: states must be a non-empty (H, W) grid, got {tuple(states.shape)}")
        resolution = number(resolution, f"map {name!r}: resolution", low=0.0, low_open=True)
        try:
            origin = [number(v, "origin", finite=False) for v in origin]
        except (TypeError, ValueError):
            raise TypeError(f"map {name!r}: origin must be three finite numbers (x, y, yaw), got {origin!r}") from None
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(f"map {name!r}: origin must be three finite numbers (x, y, yaw), got {origin}")
        bad = (states != CellState.FREE) & (states != CellState.OCCUPIED) & (states != CellState.UNKNOWN)
        if bool(bad.any()):
            raise ValueError(f"map {name!r}: states must be CellState values 0/1/2")
        self.states = states.to(torch.uint8)
        self.resolution = float(resolution)
        self.origin = tuple(origin)
        self.name = name
        self._distance_field: Optional[Tensor] = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_occupancy(
        cls,
        occupied: Tensor,
        resolution: float,
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        unknown: Optional[Tensor] = None,
        name: str = "map",
    ) -> "OccupancyGrid":
        """Build from a boolean ``occupied (H, W)`` (row 0 at the bottom) and optional ``unknown``."""
        occupied = torch.as_tensor(occupied, dtype=torch.bool)
        states = torch.full(occupied.shape, int(CellState.FREE), dtype=torch.uint8)
        if unknown is not None:
            states[torch.as_tensor(unknown, dtype=torch.bool)] = int(CellState.UNKNOWN)
        states[occupied] = int(CellState.OCCUPIED)
        return cls(states, resolution, origin, name)

    # ------------------------------------------------------------------ properties
    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` in cells."""
        return int(self.states.shape[0]), int(self.states.shape[1])

    @property
    def size_m(self) -> tuple[float, float]:
        """``(width, height)`` of the grid in metres."""
        h, w = self.shape
        return w * self.resolution, h * self.resolution

    @property
    def device(self) -> torch.device:
        return self.states.device

    @property
    def occupied(self) -> Tensor:
        """``(H, W)`` bool: occupied cells."""
        return self.states == CellState.OCCUPIED

    @property
    def free(self) -> Tensor:
        """``(H, W)`` bool: known free cells."""
        return self.states == CellState.FREE

    @property
    def unknown(self) -> Tensor:
        """``(H, W)`` bool: unknown cells."""
        return self.states == CellState.UNKNOWN

    def to(self, device: torch.device | str) -> "OccupancyGrid":
        """A copy on ``device`` (the distance field is moved too when cached)."""
        out = OccupancyGrid(self.states.to(device), self.resolution, self.origin, self.name)
        if self._distance_field is not None:
            out._distance_field = self._distance_field.to(device)
        return out

    def fingerprint(self) -> str:
        """A short hash of the cells, resolution and origin: identifies the map (e.g. the map
        a saved model or a cached table was built for)."""
        import hashlib

        h = hashlib.sha256()
        h.update(self.states.detach().cpu().numpy().tobytes())
        h.update(repr((tuple(self.shape), float(self.resolution), tuple(float(v) for v in self.origin))).encode())
        return h.hexdigest()[:16]

    def __repr__(self) -> str:
        h, w = self.shape
        return (f"OccupancyGrid(name={self.name!r}, shape=({h}, {w}), resolution={self.resolution}, "
                f"origin={self.origin}, occupied={int(self.occupied.sum())})")

    # ------------------------------------------------------------------ frames
    def _origin_tensor(self, like: Tensor) -> Tensor:
        return torch.tensor(self.origin, dtype=like.dtype, device=like.device)

    def world_to_grid(self, poses: Tensor) -> Tensor:
        """World poses ``(..., 3)`` -> grid-frame poses ``(..., 3)`` (metres, radians)."""
        return compose(inverse(self._origin_tensor(poses)), poses)

    def grid_to_world(self, poses: Tensor) -> Tensor:
        """Grid-frame poses ``(..., 3)`` -> world poses ``(..., 3)``."""
        return compose(self._origin_tensor(poses), poses)

    def world_to_grid_points(self, points: Tensor) -> Tensor:
        """World points ``(..., 2)`` -> grid-frame points ``(..., 2)``."""
        ox, oy, yaw = self.origin
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = points[..., 0] - ox, points[..., 1] - oy
        return torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1)

    def grid_to_world_points(self, points: Tensor) -> Tensor:
        """Grid-frame points ``(..., 2)`` -> world points ``(..., 2)``."""
        ox, oy, yaw = self.origin
        c, s = math.cos(yaw), math.sin(yaw)
        return torch.stack([ox + c * points[..., 0] - s * points[..., 1],
                            oy + s * points[..., 0] + c * points[..., 1]], dim=-1)

    def world_to_cell(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """World points ``(..., 2)`` -> ``(row, col)`` long tensors (may be outside the grid)."""
        g = self.world_to_grid_points(points)
        col = torch.floor(g[..., 0] / self.resolution).long()
        row = torch.floor(g[..., 1] / self.resolution).long()
        return row, col

    def cell_to_world(self, row: Tensor, col: Tensor) -> Tensor:
        """Cell centres ``(...,)`` -> world points ``(..., 2)``."""
        g = torch.stack([(col.to(torch.float64) + 0.5) * self.resolution,
                         (row.to(torch.float64) + 0.5) * self.resolution], dim=-1)
        return self.grid_to_world_points(g)

    def in_bounds(self, row: Tensor, col: Tensor) -> Tensor:
        """Bool mask: the cell lies inside the grid."""
        h, w = self.shape
        return (row >= 0) & (row < h) & (col >= 0) & (col < w)

    def state_at(self, points: Tensor, off_map: CellState = CellState.UNKNOWN) -> Tensor:
        """Cell state (uint8) at world points ``(..., 2)``; ``off_map`` outside the grid."""
        row, col = self.world_to_cell(points)
        inside = self.in_bounds(row, col)
        h, w = self.shape
        vals = self.states.to(points.device)[row.clamp(0, h - 1), col.clamp(0, w - 1)]
        return torch.where(inside, vals, torch.full_like(vals, int(off_map)))

    # ------------------------------------------------------------------ distance field
    @property
    def distance_field(self) -> Tensor:
        """``(H, W)`` float32: Euclidean distance in metres from each cell centre to the nearest
        occupied cell centre (``scipy.ndimage.distance_transform_edt``; cached). A map with no
        occupied cell gets ``inf`` everywhere."""
        if self._distance_field is None:
            from scipy.ndimage import distance_transform_edt

            occ = self.occupied.cpu().numpy()
            if occ.any():
                d = distance_transform_edt(~occ).astype(np.float32) * self.resolution
            else:
                d = np.full(occ.shape, np.inf, dtype=np.float32)
            self._distance_field = torch.from_numpy(d).to(self.device)
        return self._distance_field

    # ------------------------------------------------------------------ sampling
    def sample_free_poses(
        self,
        n: int,
        generator: Optional[torch.Generator] = None,
        clearance: float = 0.0,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """``n`` world poses ``(n, 3)`` uniform over known-free space (uniform within cells,
        heading uniform in ``[-pi, pi)``). ``clearance`` (m) keeps them that far from obstacles."""
        mask = self.free
        if clearance > 0:
            mask = mask & (self.distance_field > clearance)
        idx = torch.nonzero(mask.reshape(-1).cpu()).squeeze(1)
        if idx.numel() == 0:
            raise ValueError(f"map {self.name!r}: no free cell with clearance {clearance} m to sample from")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        pick = torch.randint(idx.numel(), (n,), generator=generator, device=gen_device).cpu()
        cells = idx[pick]
        w = self.shape[1]
        row, col = cells // w, cells % w
        u = torch.rand(n, 3, generator=generator, device=gen_device, dtype=torch.float64).cpu()
        gx = (col.to(torch.float64) + u[:, 0]) * self.resolution
        gy = (row.to(torch.float64) + u[:, 1]) * self.resolution
        world_xy = self.grid_to_world_points(torch.stack([gx, gy], dim=-1))
        theta = wrap_angle(u[:, 2] * 2 * math.pi - math.pi)
        poses = torch.cat([world_xy, theta[:, None]], dim=-1)
        return poses.to(dtype=dtype, device=self.device)

    def world_bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the grid's corners in the world frame."""
        w, h = self.size_m
        corners = torch.tensor([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]], dtype=torch.float64)
        c = self.grid_to_world_points(corners)
        return (float(c[:, 0].min()), float(c[:, 0].max()), float(c[:, 1].min()), float(c[:, 1].max()))
