"""Ray marching (sphere tracing) on a conservative distance field, finished by exact cell steps.

Convention:
    As :class:`~gbptorch.raycast.exact.ExactCaster`: grid-frame rays, range to the entry of the
    first obstacle cell clamped to ``range_max``, off-map space free (``range_max`` when a ray
    leaves the map), 0 when a ray starts inside an obstacle. Not differentiable (the march
    updates its state in place): inputs that require gradients are detached, the ranges carry
    no gradient.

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
A pool of up to ``chunk_size`` rays marches together; every ``compact_every`` steps finished rays
write their ranges and leave, and fresh rays refill the pool (so the working set stays
cache-sized and the long tail of rays grazing walls is paid for once per call, not per chunk).
The step is branch-free float arithmetic: ``torch.where`` and bool ops are 10-30x slower than
float ops on CPU in this torch build, so they appear only at compaction.

Speed (random free-space rays, office map, 10 m, 5 cm): ~3.5-4 M rays/s on one CPU thread in
torch; ``benchmarks/raycast.py`` measures it on each map (rays that run parallel to a wall next
to it need one exact crossing per cell, so maps dense in walls are slower). For CPU tensors
without gradients (Numba installed, ``GBPTORCH_NUMBA`` not ``0``) :func:`_march_kernel` runs the
same march one ray at a time in a compiled loop, parallel over rays, in float64 (the torch pool
is the reference and the CUDA path; both agree with the exact caster to float32 rounding).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from gbptorch._jit import njit, prange, sync_threads, use_numba
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster, clip_rays_to_box, safe_direction, wrap_float64_angles
from gbptorch.validation import integer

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
        range_max: maximum range (m).
        unknown_is_occupied: unknown cells and the map edge stop rays, as AMCL (default: free).
        chunk_size: rays marched together (the pool size; cache-sized is fastest on one thread,
            larger pools amortise thread synchronisation when several threads share the work).
        compact_every: march steps between compactions of the pool.

    Accuracy: the same ranges as :class:`~gbptorch.raycast.exact.ExactCaster` up to float32
    rounding (measured vs the npz reference traversal on the Stata / Willow maps: median ~5e-6
    px, p99 2.6e-4 px, max 7.8e-4 px; vs ExactCaster on the office map: max 1e-6 m).

    Example:
        >>> occ = torch.zeros(20, 20, dtype=torch.bool); occ[:, 15] = True
        >>> caster = MarchingCaster(OccupancyGrid.from_occupancy(occ, 0.1), range_max=5.0)
        >>> round(float(caster.cast_rays(torch.tensor([0.5]), torch.tensor([1.0]), torch.tensor([0.0]))), 4)
        1.0
    """

    def __init__(self, grid: OccupancyGrid, range_max: float, unknown_is_occupied: bool = False,
                 chunk_size: int = 1 << 17, compact_every: int = 6) -> None:
        super().__init__(grid, range_max, unknown_is_occupied)
        self.chunk_size = integer(chunk_size, "chunk_size", low=1)
        self.compact_every = max(1, integer(compact_every, "compact_every"))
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
        # flat indices are carried in the state as exact integers in float (float64 state for
        # maps of more than 2^24 cells)
        self._state_dtype = torch.float32 if padded.size < (1 << 24) else torch.float64

    def settings(self) -> dict:
        return dict(chunk_size=self.chunk_size, compact_every=self.compact_every)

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
        # the march updates its state in place: it is not differentiable, inputs are detached
        theta = wrap_float64_angles(theta.detach())
        x, y, theta = (v.detach().reshape(-1).to(torch.float32) for v in (x, y, theta))
        if use_numba(x, y, theta):
            ranges = self._march_numba(x, y, theta)
        else:
            ranges = self._march(x, y, theta)
        return self.stop_at_map_edge(x, y, theta, ranges).reshape(shape)

    def cast_rays_torch(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """The plain-torch march (the reference of the Numba kernel; any device)."""
        shape = x.shape
        theta = wrap_float64_angles(theta.detach())
        x, y, theta = (v.detach().reshape(-1).to(torch.float32) for v in (x, y, theta))
        return self.stop_at_map_edge(x, y, theta, self._march(x, y, theta)).reshape(shape)

    def _march_numba(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        out = torch.empty(x.numel(), dtype=torch.float32)
        if x.numel():
            h, w = self.grid.shape
            sync_threads()
            _march_kernel(x.numpy(), y.numpy(), theta.numpy(), self._field_cpu.numpy(), h, w,
                          float(self.grid.resolution), float(self.range_max), out.numpy())
        return out

    def _initial_state(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """``(17, N)`` state of fresh rays (rows documented in :meth:`_march`); branch-free."""
        h, w = self.grid.shape
        res = self.grid.resolution
        px, py = x / res, y / res
        dx, dy = torch.cos(theta), torch.sin(theta)
        t_enter, t_exit = clip_rays_to_box(px, py, dx, dy, float(w), float(h))
        t_lim = torch.clamp(t_exit, max=self.range_max / res) - t_enter
        sx0, sy0 = torch.addcmul(px, t_enter, dx), torch.addcmul(py, t_enter, dy)
        ix = torch.floor(sx0).clamp_(0, w - 1)
        iy = torch.floor(sy0).clamp_(0, h - 1)
        fx = (sx0 - ix).clamp_(0.0, 1.0)
        fy = (sy0 - iy).clamp_(0.0, 1.0)
        sdx, sdy = safe_direction(dx), safe_direction(dy)
        stx, sty = torch.sign(sdx), torch.sign(sdy)
        # t_x = (cx + ox) * ivx: distance to the next x boundary of the local cell cx
        ox = 0.5 * stx + 0.5 - fx
        oy = 0.5 * sty + 0.5 - fy
        sd = self._state_dtype
        base = (iy.to(sd) + 1) * (w + 2) + (ix.to(sd) + 1)
        g0 = torch.index_select(self._field_on(x.device), 0, base.to(torch.int64))
        zeros = torch.zeros_like(x)
        rows = [fx, fy, dx, dy, ox, oy, 1.0 / sdx, 1.0 / sdy, stx, sty, t_lim, t_enter, base,
                zeros, zeros, zeros, g0]
        return torch.stack([r.to(sd) for r in rows])

    def _march(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        n = x.numel()
        device = x.device
        out = torch.full((n,), self.range_max, dtype=torch.float32, device=device)
        if n == 0:
            return out
        res = self.grid.resolution
        range_max = self.range_max
        wp = torch.tensor(float(self.grid.shape[1] + 2), dtype=self._state_dtype, device=device)
        field = self._field_on(device)
        last = field.numel() - 1
        big = 1e30
        # A pool of up to ``chunk_size`` rays marches together; every ``compact_every`` steps the
        # finished rays write their ranges and leave, and fresh rays refill the pool, so the
        # working set stays cache-sized and the long tail of grazing rays is paid for once.
        # State rows: 0 fx, 1 fy (start offset in the start cell), 2 dx, 3 dy, 4 ox, 5 oy,
        # 6 ivx, 7 ivy, 8 stx, 9 sty, 10 t_lim (cells after the start), 11 t_enter, 12 base (flat
        # index of the start cell in the padded field), 13 t, 14 cx, 15 cy (cell relative to the
        # start cell), 16 g (safe step of that cell: -1 obstacle, 0 exact crossing, >= 1 sphere)
        pool_size = max(1024, self.chunk_size)
        taken = min(n, pool_size)
        st = self._initial_state(x[:taken], y[:taken], theta[:taken])
        idx = torch.arange(taken, device=device)
        every = self.compact_every
        while idx.numel() > 0:
            (fx, fy, dx, dy, ox, oy, ivx, ivy, stx, sty, tl, t0, base, t, cx, cy, g) = st.unbind(0)
            for _ in range(every):
                # branch-free step (torch.where and bool ops are slow on CPU): finished rays
                # (g = -1) stand still, rays beyond t_lim keep going and are dropped below
                sph = g.clamp(0.0, 1.0)                      # 1: sphere step of g cells
                dda = 1.0 - g.abs().clamp_(max=1.0)          # 1: exact boundary crossing
                tx = (cx + ox).mul_(ivx)
                ty = (cy + oy).mul_(ivy)
                xs = (ty - tx).mul_(big).add_(1.0).clamp_(0.0, 1.0)   # x boundary first (ties: x)
                dtd = torch.minimum(tx, ty).sub_(t).clamp_(min=0.0)
                t.addcmul_(sph, g).addcmul_(dda, dtd)
                ddx = dda.mul(xs)
                dda.sub_(ddx)                                # now: y crossing
                csx = torch.addcmul(fx, t, dx).floor_().sub_(cx)
                csy = torch.addcmul(fy, t, dy).floor_().sub_(cy)
                cx.addcmul_(sph, csx).addcmul_(ddx, stx)
                cy.addcmul_(sph, csy).addcmul_(dda, sty)
                flat = torch.addcmul(base + cx, cy, wp).clamp_(0, last)
                torch.index_select(field, 0, flat.to(torch.int64), out=g)
            # hit: in an obstacle cell before t_lim; alive: neither hit nor past t_lim
            before = (tl - t).mul_(big).clamp_(0.0, 1.0)
            hit = g.neg().clamp_(0.0, 1.0).mul_(before)
            r = ((t0 + t).mul_(res).clamp_(max=range_max).sub_(range_max)).mul_(hit).add_(range_max)
            out.index_copy_(0, idx, r.to(torch.float32))
            alive = (g + 1.0).clamp_(0.0, 1.0).mul_(before)
            keep = torch.nonzero(alive > 0).squeeze(1)
            if keep.numel() < idx.numel() or taken < n:
                st = torch.index_select(st, 1, keep)
                idx = torch.index_select(idx, 0, keep)
                if taken < n and st.shape[1] < pool_size * 3 // 4:
                    m = min(n - taken, pool_size - st.shape[1])
                    fresh = self._initial_state(x[taken:taken + m], y[taken:taken + m], theta[taken:taken + m])
                    st = torch.cat([st, fresh], dim=1)
                    idx = torch.cat([idx, torch.arange(taken, taken + m, device=device)])
                    taken += m
        return out


@njit(parallel=True, cache=True)
def _march_kernel(x, y, theta, field, h, w, res, range_max, out):  # pragma: no cover - compiled
    """The march of :meth:`MarchingCaster._march`, one ray at a time (float64): sphere steps of
    the safe step ``g >= 1`` cells, exact boundary crossings where ``g = 0`` (ties: x first),
    stop in an obstacle cell (``g < 0``) or beyond the ray's limit (map exit or max range)."""
    n = x.shape[0]
    wp = w + 2
    last = field.shape[0] - 1
    t_max = range_max / res
    for i in prange(n):
        px = float(x[i]) / res
        py = float(y[i]) / res
        dx = math.cos(float(theta[i]))
        dy = math.sin(float(theta[i]))
        sdx = math.copysign(max(abs(dx), 1e-20), dx)
        sdy = math.copysign(max(abs(dy), 1e-20), dy)
        ivx = 1.0 / sdx
        ivy = 1.0 / sdy
        ax = (0.0 - px) * ivx
        bx = (w - px) * ivx
        ay = (0.0 - py) * ivy
        by = (h - py) * ivy
        t_enter = max(max(min(ax, bx), min(ay, by)), 0.0)
        t_exit = min(max(ax, bx), max(ay, by))
        t_lim = min(t_exit, t_max) - t_enter
        if not t_lim > 0.0:
            out[i] = range_max
            continue
        sx0 = px + t_enter * dx
        sy0 = py + t_enter * dy
        ix = min(max(math.floor(sx0), 0.0), w - 1.0)
        iy = min(max(math.floor(sy0), 0.0), h - 1.0)
        fx = min(max(sx0 - ix, 0.0), 1.0)
        fy = min(max(sy0 - iy, 0.0), 1.0)
        stx = 1.0 if sdx > 0 else -1.0
        sty = 1.0 if sdy > 0 else -1.0
        ox = 0.5 * stx + 0.5 - fx
        oy = 0.5 * sty + 0.5 - fy
        base = (int(iy) + 1) * wp + (int(ix) + 1)
        g = float(field[base])
        t = 0.0
        cx = 0.0
        cy = 0.0
        r = range_max
        while True:
            if g < 0.0:
                if t < t_lim:
                    r = min((t_enter + t) * res, range_max)
                break
            if t >= t_lim:
                break
            if g >= 1.0:
                t += g
                cx = math.floor(fx + t * dx)
                cy = math.floor(fy + t * dy)
            else:
                tx = (cx + ox) * ivx
                ty = (cy + oy) * ivy
                if tx <= ty:
                    t = max(t, tx)
                    cx += stx
                else:
                    t = max(t, ty)
                    cy += sty
            flat = base + int(cx) + int(cy) * wp
            flat = min(max(flat, 0), last)
            g = float(field[flat])
        out[i] = r
