"""Exact ray casting by grid traversal (Amanatides & Woo 1987): the reference caster.

Convention:
    Rays are flat ``x, y, theta (N,)`` in the grid frame (metres, radians counter-clockwise
    from the grid's +x axis = the column direction). The range is the distance from the ray's
    start to the *entry* of the first obstacle cell it visits, clamped to ``range_max``. A ray
    that leaves the map without a hit returns ``range_max``; space off the map is free, so a
    ray that starts off the map is first advanced to where it enters the map (and returns
    ``range_max`` if it never does). A ray starting inside an obstacle cell returns 0.
    Obstacles are occupied cells (plus unknown cells when ``unknown_is_occupied``). When a ray
    passes exactly through a cell corner (a tie), the x crossing is taken first. The traversal
    is not differentiable (it steps through integer cells and updates its state in place):
    inputs that require gradients are detached and the ranges carry no gradient.

Every active ray advances one cell boundary per step, all rays together; finished rays are
compacted out after each step, so the cost per step falls as rays hit walls. A ray crosses at
most ``range_max / resolution * sqrt(2)`` boundaries (283 for 10 m at 5 cm).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster, clip_rays_to_box, safe_direction, wrap_float64_angles

# clip_rays_to_box and safe_direction live in gbptorch.raycast.base (shared by every caster) and
# are re-exported here
__all__ = ["ExactCaster", "clip_rays_to_box", "safe_direction", "traverse_cells"]

_BIG = 1e30


def _dda_setup(px: Tensor, py: Tensor, theta: Tensor, w: int, h: int):
    """Amanatides–Woo initialisation for rays ``(N,)`` in cell units: the map entry and exit
    distances ``t_enter, t_exit`` (:func:`clip_rays_to_box`), the entry cell ``ix, iy``, the
    distances from the entry point to the first x / y cell boundary ``tmx0, tmy0``, the
    distances between boundaries ``tdx, tdy`` and the step signs ``stx, sty`` (all float)."""
    dx, dy = torch.cos(theta), torch.sin(theta)
    t_enter, t_exit = clip_rays_to_box(px, py, dx, dy, float(w), float(h))
    sx0, sy0 = px + t_enter * dx, py + t_enter * dy
    ix = torch.clamp(torch.floor(sx0), 0, w - 1)
    iy = torch.clamp(torch.floor(sy0), 0, h - 1)
    fx = torch.clamp(sx0 - ix, 0.0, 1.0)
    fy = torch.clamp(sy0 - iy, 0.0, 1.0)
    adx, ady = dx.abs(), dy.abs()
    nzx, nzy = adx > 0, ady > 0
    tdx = torch.where(nzx, 1.0 / torch.where(nzx, adx, torch.ones_like(adx)), torch.zeros_like(adx))
    tdy = torch.where(nzy, 1.0 / torch.where(nzy, ady, torch.ones_like(ady)), torch.zeros_like(ady))
    tmx0 = torch.where(nzx, torch.where(dx > 0, 1.0 - fx, fx) * tdx, torch.full_like(fx, math.inf))
    tmy0 = torch.where(nzy, torch.where(dy > 0, 1.0 - fy, fy) * tdy, torch.full_like(fy, math.inf))
    return t_enter, t_exit, ix, iy, tmx0, tmy0, tdx, tdy, torch.sign(dx), torch.sign(dy)


class ExactCaster(RayCaster):
    """Exact batched grid traversal (Amanatides–Woo), the reference for the other casters.

    Args:
        grid: the occupancy grid.
        range_max: maximum range (m).
        unknown_is_occupied: unknown cells and the map edge stop rays, as AMCL (default: free).
        dtype: computation dtype (``torch.float32``; ``torch.float64`` for a tighter reference).

    Accuracy: matches an independent float64 traversal to ~1e-4 cells in float32 (ties at cell
    corners aside). Speed: ~0.4 M random rays/s on the office map (10 m, 5 cm, one CPU thread); use
    :class:`~gbptorch.raycast.marching.MarchingCaster` or the lookup table for throughput.

    Example:
        >>> occ = torch.zeros(20, 20, dtype=torch.bool); occ[:, 15] = True
        >>> caster = ExactCaster(OccupancyGrid.from_occupancy(occ, 0.1), range_max=5.0)
        >>> round(float(caster.cast_rays(torch.tensor([0.5]), torch.tensor([1.0]), torch.tensor([0.0]))), 4)
        1.0
    """

    def __init__(self, grid: OccupancyGrid, range_max: float, unknown_is_occupied: bool = False,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__(grid, range_max, unknown_is_occupied)
        self.dtype = dtype
        h, w = grid.shape
        # obstacle codes with a one-cell border: 0 free, 1 obstacle, 2 off the map
        padded = torch.full((h + 2, w + 2), 2, dtype=torch.uint8)
        padded[1:-1, 1:-1] = self.obstacle_mask().cpu().to(torch.uint8)
        self._codes_cpu = padded.reshape(-1)
        self._codes: dict[torch.device, Tensor] = {}

    def settings(self) -> dict:
        return dict(dtype=self.dtype)

    def _codes_on(self, device: torch.device) -> Tensor:
        if device not in self._codes:
            self._codes[device] = self._codes_cpu.to(device)
        return self._codes[device]

    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """Ranges (m) ``(N,)`` for grid-frame rays ``x, y, theta (N,)``."""
        device, dt = x.device, self.dtype
        shape = x.shape
        # the traversal updates its state in place: it is not differentiable, inputs are detached
        theta = wrap_float64_angles(theta.detach())
        x, y, theta = (v.detach().reshape(-1).to(dt) for v in (x, y, theta))
        n = x.numel()
        out = torch.full((n,), self.range_max, dtype=dt, device=device)
        if n == 0:
            return out.reshape(shape)
        h, w = self.grid.shape
        res = self.grid.resolution
        max_cells = self.range_max / res
        codes = self._codes_on(device)
        wp = w + 2

        t_enter, t_exit, ix, iy, tmx0, tmy0, tdx, tdy, stx, sty = _dda_setup(x / res, y / res, theta, w, h)
        t_lim = torch.clamp(t_exit, max=max_cells)

        # rays that miss the map or enter it beyond max range keep range_max
        start_code = codes[((iy + 1) * wp + ix + 1).long()]
        enters = t_enter < t_lim
        hit0 = enters & (start_code == 1)
        out = torch.where(hit0, t_enter * res, out)
        active = torch.nonzero(enters & ~hit0).squeeze(1)
        # state rows: ix, iy, kx, ky, tmx0, tmy0, tdx, tdy, stx, sty, t_enter, t_lim
        st = torch.stack([ix, iy, torch.zeros_like(ix), torch.zeros_like(iy), tmx0, tmy0, tdx, tdy,
                          stx, sty, t_enter, t_lim])[:, active]
        idx = active
        while idx.numel() > 0:
            ix, iy, kx, ky, tmx0, tmy0, tdx, tdy, stx, sty, t0, tl = st.unbind(0)
            tmx = tmx0 + kx * tdx
            tmy = tmy0 + ky * tdy
            xs = tmx <= tmy
            t = torch.where(xs, tmx, tmy)
            xsf = xs.to(dt)
            ysf = 1.0 - xsf
            ix.add_(stx * xsf)
            kx.add_(xsf)
            iy.add_(sty * ysf)
            ky.add_(ysf)
            code = codes[((iy + 1) * wp + ix + 1).long()]
            ttot = t0 + t
            past = ttot >= tl
            hit = (code == 1) & ~past
            done = past | (code != 0)
            if bool(hit.any()):
                out[idx[hit]] = ttot[hit] * res
            keep = torch.nonzero(~done).squeeze(1)
            if keep.numel() < idx.numel():
                st = st[:, keep]
                idx = idx[keep]
        out = self.stop_at_map_edge(x, y, theta, torch.clamp(out, max=self.range_max))
        return out.reshape(shape)


def traverse_cells(x: Tensor, y: Tensor, theta: Tensor, t_max: Tensor, shape: tuple[int, int],
                   resolution: float):
    """Every cell each ray visits, step by step: the Amanatides–Woo traversal of
    :class:`ExactCaster` without the obstacle test (for free-space carving in mapping).

    Args:
        x, y, theta: ``(N,)`` grid-frame rays (metres, radians), as :meth:`ExactCaster.cast_rays`.
        t_max: ``(N,)`` length (m) of each ray: a cell is visited when the ray enters it at a
            distance ``<= t_max``.
        shape: ``(H, W)`` of the grid; rays are clipped to it (a ray starting off the map is
            first advanced to where it enters it, one that never does yields nothing).
        resolution: cell side (m).

    Yields, once per boundary crossing (the first yield holds the start cells), a tuple
    ``(ray, row, col, t_in, t_out)`` over the rays still active: ``ray`` long indices into the
    inputs, ``row, col`` long cells inside the grid, ``t_in``/``t_out`` the distances (m, in the
    rays' dtype) from the ray's start to where it enters and leaves the cell (``t_out`` is not
    clipped to ``t_max``). A ray stops after the cell it leaves the map from or the cell that
    holds ``t_max``. Ties at cell corners take the x crossing first, as :class:`ExactCaster`.
    """
    dt = x.dtype
    h, w = int(shape[0]), int(shape[1])
    x, y, theta, t_max = (v.detach() for v in (x, y, theta, t_max))  # in-place state: not differentiable
    theta = wrap_float64_angles(theta)
    px, py = x.reshape(-1) / resolution, y.reshape(-1) / resolution
    theta = theta.reshape(-1).to(dt)
    t_enter, t_exit, ix, iy, tmx0, tmy0, tdx, tdy, stx, sty = _dda_setup(px, py, theta, w, h)
    t_lim = torch.minimum(t_exit, t_max.reshape(-1).to(dt) / resolution)
    idx = torch.nonzero(t_enter <= t_lim).squeeze(1)
    # state rows: ix, iy, kx, ky, tmx0, tmy0, tdx, tdy, stx, sty, t_enter, t_lim, t_in (from t_enter)
    st = torch.stack([ix, iy, torch.zeros_like(ix), torch.zeros_like(iy), tmx0, tmy0, tdx, tdy,
                      stx, sty, t_enter, t_lim, torch.zeros_like(ix)])[:, idx]
    while idx.numel() > 0:
        ix, iy, kx, ky, tmx0, tmy0, tdx, tdy, stx, sty, t0, tl, tin = st.unbind(0)
        tmx = tmx0 + kx * tdx
        tmy = tmy0 + ky * tdy
        xs = tmx <= tmy
        t_next = torch.where(xs, tmx, tmy)
        yield (idx, iy.long(), ix.long(), (t0 + tin) * resolution,
               torch.minimum(t0 + t_next, t_exit[idx]) * resolution)
        xsf = xs.to(dt)
        ysf = 1.0 - xsf
        ix.add_(stx * xsf)
        kx.add_(xsf)
        iy.add_(sty * ysf)
        ky.add_(ysf)
        tin.copy_(t_next)
        keep = torch.nonzero((t0 + t_next <= tl) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)).squeeze(1)
        if keep.numel() < idx.numel():
            st = st[:, keep]
            idx = idx[keep]
