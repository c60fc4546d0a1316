r"""Building a moment table: Gaussian blurs of the cast range and its square, by quadrature.

Let ``R(q, phi)`` be the exact range from grid-frame point ``q`` at heading ``phi`` (``R = 0``
inside obstacles). For a sensor at ``q`` with heading ``phi`` the moments under the pose noise are
blurs of ``R`` and ``R^2``::

    E[r^n](q, phi) = int N(q'; q, diag(sx^2, sy^2)) N(e; 0, st^2) R(q', phi + e)^n dq' de

evaluated at the centres ``c`` of a lattice of cells (``cell_size``, no finer than the map) and
at the bin headings ``phi_k = k 2 pi / T``, by quadrature on the lattice: ``k x k`` points per
lattice cell (``supersample``; offsets ``(a + 1/2) / k - 1/2`` cells) and ``kt`` headings per bin
(``theta_supersample``), with normalised Gaussian weights at the lattice offsets, truncated at
``truncate`` sigmas (a standard deviation of 0 is the identity)::

    E[r^n](c, phi_k) = sum_{dx, dy, dk} wx(dx) wy(dy) wt(dk) R(c + (dx, dy) h, phi_k + dk 2 pi / T)^n

The kernel is separable: per heading ``R`` is cast (exact marching caster on the full-resolution
map) from every non-obstacle lattice point in the blur halo of a stored cell (off the map: free,
cast too), blurred along x then y (strided sums, float64), and the blurred ``E[R], E[R^2]`` of
the stored cells are blurred over headings circularly, one output bin at a time from a sliding
window of ``(2 h + 1) kt`` heading slices, so the memory is bounded by the window, not by ``T``.
The variance is formed in float64 and stored as a standard deviation.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np
import torch
from torch import Tensor

__all__ = ["lattice_weights", "dilate", "plan_rows", "build_table"]

QMAX = 32767


def lattice_weights(sigma_cells: float, half: int, sub: int) -> np.ndarray:
    """Normalised Gaussian weights ``((2 half + 1) sub,)`` of the lattice offsets
    ``m // sub - half + ((m % sub) + 1/2) / sub - 1/2`` (cells or bins) for std ``sigma_cells``;
    ``sigma_cells = 0`` (then ``half = 0, sub = 1``) gives ``[1]``."""
    m = np.arange((2 * half + 1) * sub)
    off = m // sub - half + ((m % sub) + 0.5) / sub - 0.5
    if sigma_cells <= 0:
        w = (np.abs(off) < 1e-12).astype(np.float64)
    else:
        w = np.exp(-0.5 * (off / sigma_cells) ** 2)
    return w / w.sum()


def dilate(mask: np.ndarray, hy: int, hx: int) -> np.ndarray:
    """``mask`` dilated by the ``(2 hy + 1) x (2 hx + 1)`` rectangle (outside: False)."""
    if hy == 0 and hx == 0:
        return mask.copy()
    from scipy.ndimage import maximum_filter

    return maximum_filter(mask.astype(np.uint8), size=(2 * hy + 1, 2 * hx + 1), mode="constant", cval=0) > 0


def plan_rows(obst: np.ndarray, region: np.ndarray, hy: int, hx: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Which lattice cells get a row: ``(stored (H, W), padded index (H + 2, W + 2) int32, rows)``.

    Stored: the ``region`` cells, plus the obstacle cells whose blur halo reaches a non-obstacle
    point (a sensor inside a wall has nonzero mean ranges: most of its samples land in free
    space). Row 0 holds zeros (obstacle cells with only obstacles in their halo); -1 marks cells
    without a row (queries there fall back), also in the one-cell border."""
    h, w = obst.shape
    obst_p = np.zeros((h + 2 * hy, w + 2 * hx), dtype=bool)
    obst_p[hy:hy + h, hx:hx + w] = obst
    near = dilate(~obst_p, hy, hx)[hy:hy + h, hx:hx + w]
    stored = region | (obst & near)
    n_rows = int(stored.sum()) + 1
    index = np.where(stored, 0, np.where(obst, 0, -1)).astype(np.int64)
    index[stored] = np.arange(1, n_rows)
    padded = np.full((h + 2, w + 2), -1, dtype=np.int32)
    padded[1:-1, 1:-1] = index
    return stored, padded, n_rows


def build_table(cast_rays: Callable[[Tensor, Tensor, Tensor], Tensor], obst: np.ndarray, stored: np.ndarray,
                n_rows: int, cell_size: float, sigma_x: tuple[float, float, float], theta_bins: int,
                halo: tuple[int, int, int, int, int, int], scale: float, build_chunk: int = 1 << 19,
                progress: Optional[Callable[[int], None]] = None) -> Tensor:
    """The ``(rows, T, 2)`` int16 table (mean, std in units of ``scale``) of the module docstring.

    Args:
        cast_rays: ``cast_rays(x, y, theta) -> ranges`` on grid-frame rays (metres, the exact
            caster of the full-resolution map, clamped at the max range).
        obst: ``(H, W)`` bool, the lattice cells whose centre is in an obstacle.
        stored, n_rows: from :func:`plan_rows`.
        cell_size: the lattice spacing ``h`` (m).
        sigma_x: ``(sx, sy, stheta)``.
        theta_bins: ``T``.
        halo: ``(hx, hy, kx, ky, ht, kt)``: blur half-widths in cells / bins and subdivisions.
        scale: metres per int16 unit.
        build_chunk: rays per caster call.
        progress: called with 1 after each finished heading bin.
    """
    h, w = obst.shape
    res = float(cell_size)
    t_bins = int(theta_bins)
    hx, hy, kx, ky, ht, kt = halo
    hp, wp = h + 2 * hy, w + 2 * hx
    obst_p = np.zeros((hp, wp), dtype=bool)
    obst_p[hy:hy + h, hx:hx + w] = obst
    stored_p = np.zeros((hp, wp), dtype=bool)
    stored_p[hy:hy + h, hx:hx + w] = stored
    castable = dilate(stored_p, hy, hx) & ~obst_p
    stored_flat = torch.from_numpy(np.flatnonzero(stored))
    table = torch.zeros(n_rows, t_bins, 2, dtype=torch.int16)
    if n_rows == 1:
        return table
    ci, cj = np.nonzero(castable)
    a = np.arange(kx)
    b = np.arange(ky)
    fy_idx = (ci[:, None, None] * ky + b[None, :, None]) + 0 * a[None, None, :]
    fx_idx = (cj[:, None, None] * kx + a[None, None, :]) + 0 * b[None, :, None]
    fine_flat = torch.from_numpy((fy_idx * (wp * kx) + fx_idx).reshape(-1))
    px = torch.from_numpy(((cj[:, None, None] - hx + (a[None, None, :] + 0.5) / kx)
                           + 0 * b[None, :, None]).reshape(-1) * res).float()
    py = torch.from_numpy(((ci[:, None, None] - hy + (b[None, :, None] + 0.5) / ky)
                           + 0 * a[None, None, :]).reshape(-1) * res).float()
    n_pts = px.numel()
    wx = lattice_weights(sigma_x[0] / res, hx, kx).tolist()
    wy = lattice_weights(sigma_x[1] / res, hy, ky).tolist()
    wt = lattice_weights(sigma_x[2] / (2 * math.pi / t_bins), ht, kt)
    sub_off = (np.arange(kt) + 0.5) / kt - 0.5

    def blur(r: Tensor) -> tuple[Tensor, Tensor]:
        """Spatially blurred ``E[R], E[R^2]`` at the stored cells ``(rows - 1,)`` float64 from the
        ranges ``r (n_pts,)`` of one heading."""
        fine = torch.zeros(2, hp * ky * wp * kx, dtype=torch.float64)
        rd = r.to(torch.float64)
        fine[0].index_copy_(0, fine_flat, rd)
        fine[1].index_copy_(0, fine_flat, rd * rd)
        fine = fine.view(2, hp * ky, wp * kx)
        xb = torch.zeros(2, hp * ky, w, dtype=torch.float64)
        for m, wm in enumerate(wx):
            xb.add_(fine[:, :, m:m + (w - 1) * kx + 1:kx], alpha=wm)
        yb = torch.zeros(2, h, w, dtype=torch.float64)
        for m, wm in enumerate(wy):
            yb.add_(xb[:, m:m + (h - 1) * ky + 1:ky, :], alpha=wm)
        yb = yb.view(2, h * w)
        return yb[0].index_select(0, stored_flat), yb[1].index_select(0, stored_flat)

    # heading bins in the order the sliding window first needs them; the last use of each
    offsets = range(-ht, ht + 1)
    order, seen, last_use = [], set(), [0] * t_bins
    for k in range(t_bins):
        for d in offsets:
            bb = (k + d) % t_bins
            last_use[bb] = k
            if bb not in seen:
                seen.add(bb)
                order.append(bb)
    per_batch = max(1, build_chunk // max(1, n_pts * kt))
    memo: dict[int, list[tuple[Tensor, Tensor]]] = {}
    pos = 0
    bin_w = 2 * math.pi / t_bins
    inv_scale = 1.0 / scale
    for k in range(t_bins):
        need = [(k + d) % t_bins for d in offsets]
        while any(bb not in memo for bb in need):
            batch = order[pos:pos + per_batch]
            pos += len(batch)
            heads = torch.tensor([(bb + o) * bin_w for bb in batch for o in sub_off], dtype=torch.float64).float()
            nh = heads.numel()
            r = cast_rays(px.repeat(nh), py.repeat(nh), heads.repeat_interleave(n_pts)).view(nh, n_pts)
            for i, bb in enumerate(batch):
                memo[bb] = [blur(r[i * kt + t]) for t in range(kt)]
            del r
        m1 = torch.zeros(n_rows - 1, dtype=torch.float64)
        m2 = torch.zeros(n_rows - 1, dtype=torch.float64)
        for i, d in enumerate(offsets):
            slices = memo[(k + d) % t_bins]
            for t in range(kt):
                wgt = float(wt[i * kt + t])
                m1.add_(slices[t][0], alpha=wgt)
                m2.add_(slices[t][1], alpha=wgt)
        std = (m2 - m1 * m1).clamp_(min=0.0).sqrt_()
        table[1:, k, 0] = torch.round(m1 * inv_scale).clamp_(0, QMAX).to(torch.int16)
        table[1:, k, 1] = torch.round(std * inv_scale).clamp_(0, QMAX).to(torch.int16)
        for bb in set(need):
            if last_use[bb] == k:
                memo.pop(bb, None)
        if progress is not None:
            progress(1)
    return table
