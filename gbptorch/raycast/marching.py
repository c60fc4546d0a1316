"""Ray marching (sphere tracing) on a conservative distance field, finished by exact cell steps.

Convention:
    As :class:`~gbptorch.raycast.exact.ExactCaster`: grid-frame rays, range to the entry of the
    first obstacle cell clamped to ``max_range``, off-map space free (``max_range`` when a ray
    leaves the map), 0 when a ray starts inside an obstacle.

The step field. The grid's distance field ``D`` is the distance between cell *centres* and the
nearest obstacle cell centre, so every obstacle cell lies at an integer offset ``(a, b)`` with
``a^2 + b^2 >= D^2`` (in cells). The distance from *any point* of the current cell to *any point*
of such an obstacle square is at least::

    G(D^2) = min over integers a, b >= 0 with a^2 + b^2 >= D^2 of
             sqrt(max(a - 1, 0)^2 + max(b - 1, 0)^2)

(tabulated exactly for ``D^2 < 4096``, and bounded below by ``D - sqrt(2)`` beyond). A ray may
therefore advance by ``G`` from wherever it is in the cell without skipping an obstacle cell.
Cells next to an obstacle (``G = 0``) are left by one exact Amanatides–Woo boundary crossing
instead, so the ray enters the obstacle cell through its boundary and the range is *exact* (up to
float32 rounding, ~1e-4 cells; ties at cell corners may differ from the reference traversal).
All rays march together; finished rays are compacted out every iteration, and the work is split
into cache-sized chunks (``chunk_size`` rays).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.raycast.exact import _BIG, clip_rays_to_box

__all__ = ["MarchingCaster", "safe_step_table"]

_TABLE_SIZE = 4096


def safe_step_table(size: int = _TABLE_SIZE) -> np.ndarray:
    """``G[n]`` for integer squared centre distances ``n < size`` (cells), see the module doc."""
    n = np.arange(size, dtype=np.int64)[:, None]
    a = np.arange(int(math.isqrt(size)) + 2, dtype=np.int64)[None, :]
    m = n - a * a
    # smallest b >= 0 with a^2 + b^2 >= n: ceil(sqrt(m)) for m > 0, else 0
    mm = np.maximum(m, 0)
    b = np.ceil(np.sqrt(mm.astype(np.float64))).astype(np.int64)
    b = np.where(b * b < mm, b + 1, b)
    b = np.where((b - 1) >= 0, np.where((b - 1) ** 2 >= mm, b - 1, b), b)
    b = np.where(m > 0, b, 0)
    g = np.sqrt(np.maximum(a - 1, 0) ** 2 + np.maximum(b - 1, 0) ** 2)
    return g.min(axis=1)


class MarchingCaster(RayCaster):
    """Sphere tracing on a conservative obstacle-square distance field with exact finishing steps.

    Args:
        grid: the occupancy grid.
        max_range: maximum range (m).
        unknown_is_occupied: unknown cells stop rays (default: free).
        chunk_size: rays marched together (cache-sized chunks are faster than one big batch).

    Accuracy: the same ranges as :class:`~gbptorch.raycast.exact.ExactCaster` up to float32
    rounding (measured on the Stata / Willow maps: median 0, p99 < 1e-3 cells).

    Example:
        >>> occ = torch.zeros(20, 20, dtype=torch.bool); occ[:, 15] = True
        >>> caster = MarchingCaster(OccupancyGrid.from_occupancy(occ, 0.1), max_range=5.0)
        >>> round(float(caster.cast_rays(torch.tensor([0.5]), torch.tensor([1.0]), torch.tensor([0.0]))), 4)
        1.0
    """

    def __init__(self, grid: OccupancyGrid, max_range: float, unknown_is_occupied: bool = False,
                 chunk_size: int = 1 << 16) -> None:
        super().__init__(grid, max_range, unknown_is_occupied)
        self.chunk_size = int(chunk_size)
        h, w = grid.shape
        obstacles = self.obstacle_mask().cpu().numpy()
        if obstacles.any():
            if unknown_is_occupied and grid.unknown.any():
                from scipy.ndimage import distance_transform_edt

                d = distance_transform_edt(~obstacles)
            else:
                d = grid.distance_field.cpu().numpy().astype(np.float64) / grid.resolution
            n = np.rint(d * d).astype(np.int64)
            table = safe_step_table()
            g = np.where(n < _TABLE_SIZE, table[np.minimum(n, _TABLE_SIZE - 1)],
                         np.sqrt(n.astype(np.float64)) - math.sqrt(2.0))
        else:
            g = np.full((h, w), 2.0 * (h + w), dtype=np.float64)
        g = np.where(obstacles, -1.0, g)
        # one-cell border (only read by float round-off at the map edge): exact steps
        padded = np.zeros((h + 2, w + 2), dtype=np.float32)
        padded[1:-1, 1:-1] = g
        self._field_cpu = torch.from_numpy(padded.reshape(-1))
        self._fields: dict[torch.device, Tensor] = {}
        # flat indices are carried in the state as exact integers in float
        self._state_dtype = torch.float32 if padded.size < (1 << 24) else torch.float64

    @property
    def step_field(self) -> Tensor:
        """``(H, W)`` float32: the safe step (cells) per cell, -1 for obstacle cells."""
        h, w = self.grid.shape
        return self._field_cpu.reshape(h + 2, w + 2)[1:-1, 1:-1]

    def _field_on(self, device: torch.device) -> Tensor:
        if device not in self._fields:
            self._fields[device] = self._field_cpu.to(device)
        return self._fields[device]

    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """Ranges (m) ``(N,)`` for grid-frame rays ``x, y, theta (N,)``."""
        shape = x.shape
        x, y, theta = (v.reshape(-1).to(torch.float32) for v in (x, y, theta))
        n = x.numel()
        out = torch.empty(n, dtype=torch.float32, device=x.device)
        step = max(1, self.chunk_size)
        for s in range(0, n, step):
            out[s:s + step] = self._cast_chunk(x[s:s + step], y[s:s + step], theta[s:s + step])
        return out.reshape(shape)

    def _cast_chunk(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        device = x.device
        h, w = self.grid.shape
        res = self.grid.resolution
        wp = w + 2
        field = self._field_on(device)
        last = field.numel() - 1
        max_cells = self.max_range / res
        out = torch.full_like(x, self.max_range)

        px, py = x / res, y / res
        dx, dy = torch.cos(theta), torch.sin(theta)
        t_enter, t_exit = clip_rays_to_box(px, py, dx, dy, float(w), float(h))
        t_lim = torch.clamp(t_exit, max=max_cells) - t_enter
        sx0, sy0 = px + t_enter * dx, py + t_enter * dy
        ix = torch.clamp(torch.floor(sx0), 0, w - 1)
        iy = torch.clamp(torch.floor(sy0), 0, h - 1)
        fx = torch.clamp(sx0 - ix, 0.0, 1.0)
        fy = torch.clamp(sy0 - iy, 0.0, 1.0)
        big = torch.full_like(dx, _BIG)
        # boundary offsets and inverse directions: t_x = (cx + ox) * ivx is the distance to the
        # next x boundary of local cell cx (dx == 0: +BIG, never chosen)
        pos_x, pos_y = dx >= 0, dy >= 0
        ox = torch.where(pos_x, 1.0 - fx, -fx)
        oy = torch.where(pos_y, 1.0 - fy, -fy)
        ivx = torch.where(dx != 0, 1.0 / torch.where(dx != 0, dx, torch.ones_like(dx)), big)
        ivy = torch.where(dy != 0, 1.0 / torch.where(dy != 0, dy, torch.ones_like(dy)), big)
        stx = torch.where(pos_x, 1.0, -1.0).to(x)
        sty = torch.where(pos_y, 1.0, -1.0).to(x)
        sd = self._state_dtype
        base = ((iy + 1) * wp + (ix + 1)).to(sd)
        g0 = field[base.long()]
        enters = t_enter < torch.clamp(t_exit, max=max_cells)
        hit0 = enters & (g0 < 0)
        out = torch.where(hit0, t_enter * res, out)
        active = torch.nonzero(enters & ~hit0).squeeze(1)
        zeros = torch.zeros_like(x)
        # state rows: 0 fx, 1 fy, 2 dx, 3 dy, 4 ox, 5 oy, 6 ivx, 7 ivy, 8 stx, 9 sty, 10 t_lim,
        # 11 t_enter, 12 t, 13 cx, 14 cy, 15 g  (cx, cy: cell relative to the start cell)
        st = torch.stack([fx, fy, dx, dy, ox, oy, ivx, ivy, stx, sty, t_lim, t_enter,
                          zeros, zeros, zeros, g0])[:, active]
        flat_base = base[active]
        idx = active
        while idx.numel() > 0:
            (fx, fy, dx, dy, ox, oy, ivx, ivy, stx, sty, tl, t0, t, cx, cy, g) = st.unbind(0)
            dda = g <= 0
            tx = (cx + ox) * ivx
            ty = (cy + oy) * ivy
            xs = tx <= ty
            t_d = torch.maximum(torch.where(xs, tx, ty), t)
            t_new = torch.where(dda, t_d, t + g)
            # cells: exact neighbour after a boundary crossing, floor of the position otherwise
            cx_new = torch.where(dda, cx + torch.where(xs, stx, 0.0), torch.floor(torch.addcmul(fx, t_new, dx)))
            cy_new = torch.where(dda, cy + torch.where(xs, 0.0, sty), torch.floor(torch.addcmul(fy, t_new, dy)))
            t.copy_(t_new)
            cx.copy_(cx_new)
            cy.copy_(cy_new)
            flat = torch.addcmul(flat_base + cx_new.to(sd), cy_new.to(sd), torch.tensor(float(wp), dtype=sd))
            g_new = field[flat.long().clamp_(0, last)]
            g.copy_(g_new)
            past = t_new >= tl
            done = past | (g_new < 0)
            if bool(done.any()):
                hit = done & ~past
                out[idx[hit]] = (t0[hit] + t_new[hit]) * res
                keep = torch.nonzero(~done).squeeze(1)
                st = st[:, keep]
                idx = idx[keep]
                flat_base = flat_base[keep]
        return torch.clamp(out, max=self.max_range)
