"""The fused Numba query kernels of :class:`~gbptorch.raycast.moments.MomentTable`.

They repeat the arithmetic of ``MomentTable.moments_torch`` operation by operation in float64,
without fast-math (no FMA contraction), so the two paths give identical numbers; uncovered
poses get row -1 and are left to the caller.
"""

from __future__ import annotations

import math

import numpy as np

from gbptorch._jit import njit, prange

__all__ = ["nearest_kernel", "interp_kernel"]


# The kernels repeat the arithmetic of MomentTable.moments_torch operation by operation in
# float64, without fast-math (no FMA contraction), so the two paths give identical numbers.

@njit(parallel=True, cache=True)
def nearest_kernel(g, angles, table, cell_row, h, w, res, t_bins, scale, range_max, dirs, offset_correction,
                    out_mean, out_var, out_rows):  # pragma: no cover - compiled
    """Nearest cell and bin: per pose the row, per beam the bin, one (mean, std) pair, decode
    (and the offset correction). Uncovered poses get row -1 and are left to the caller."""
    p = g.shape[0]
    b = angles.shape[0]
    inv = 1.0 / res
    kk = t_bins / (2 * math.pi)
    for i in prange(p):
        fx = math.floor(g[i, 0] * inv)
        fy = math.floor(g[i, 1] * inv)
        cx = min(max(fx, -1.0), float(w)) + 1.0
        cy = min(max(fy, -1.0), float(h)) + 1.0
        row = np.int64(cell_row[np.int64(cy * float(w + 2) + cx)])
        out_rows[i] = row
        if row < 0:
            continue
        u = g[i, 2] * kk
        ox = g[i, 0] - (fx + 0.5) * res
        oy = g[i, 1] - (fy + 0.5) * res
        base = row * t_bins
        for j in range(b):
            k = np.int64(math.floor((u + angles[j] * kk) + 0.5)) % t_bins
            if k < 0:
                k += t_bins
            idx = (base + k) * 2
            mean = min(float(table[idx]) * scale, range_max)
            std = float(table[idx + 1]) * scale
            if offset_correction and mean < range_max:
                c = mean - (ox * dirs[k, 0] + oy * dirs[k, 1])
                mean = min(max(c, 0.0), range_max)
            out_mean[i, j] = mean
            out_var[i, j] = std * std


@njit(parallel=True, cache=True)
def interp_kernel(g, angles, table, cell_row, h, w, res, t_bins, scale, range_max,
                   out_mean, out_var, out_rows):  # pragma: no cover - compiled
    """Trilinear: 4 cell centres x 2 bins, uncovered neighbours dropped and the cell weights
    renormalised; uncovered poses (their own cell) get row -1 and are left to the caller."""
    p = g.shape[0]
    b = angles.shape[0]
    inv = 1.0 / res
    kk = t_bins / (2 * math.pi)
    wp = float(w + 2)
    for i in prange(p):
        fx = math.floor(g[i, 0] * inv)
        fy = math.floor(g[i, 1] * inv)
        cx = min(max(fx, -1.0), float(w)) + 1.0
        cy = min(max(fy, -1.0), float(h)) + 1.0
        row = np.int64(cell_row[np.int64(cy * wp + cx)])
        out_rows[i] = row
        if row < 0:
            continue
        pu = g[i, 0] * inv - 0.5
        pv = g[i, 1] * inv - 0.5
        c0 = math.floor(pu)
        r0 = math.floor(pv)
        fu = pu - c0
        fv = pv - r0
        c0 = min(max(c0, -1.0), float(w)) + 1.0
        r0 = min(max(r0, -1.0), float(h)) + 1.0
        bases = np.empty(4, dtype=np.int64)
        wcs = np.empty(4, dtype=np.float64)
        total = 0.0
        n = 0
        for dr in range(2):
            for dc in range(2):
                wu = fu if dc == 1 else 1.0 - fu
                wv = fv if dr == 1 else 1.0 - fv
                wc = wu * wv
                flat = min(r0 + float(dr), float(h + 1)) * wp + min(c0 + float(dc), float(w + 1))
                nrow = np.int64(cell_row[np.int64(flat)])
                if nrow < 0:
                    wc = 0.0
                    nrow = 0
                total = total + wc
                bases[n] = nrow * t_bins
                wcs[n] = wc
                n += 1
        if not total > 0:
            total = 1.0
        u = g[i, 2] * kk
        for j in range(b):
            bf = u + angles[j] * kk
            lo = math.floor(bf)
            ft = bf - lo
            k0 = np.int64(lo) % t_bins
            if k0 < 0:
                k0 += t_bins
            k1 = (k0 + 1) % t_bins
            mean = 0.0
            var = 0.0
            for q in range(4):
                for s in range(2):
                    kq = k0 if s == 0 else k1
                    wq = 1.0 - ft if s == 0 else ft
                    idx = (bases[q] + kq) * 2
                    m = min(float(table[idx]) * scale, range_max)
                    sd = float(table[idx + 1]) * scale
                    wgt = wcs[q] * wq
                    mean = mean + wgt * m
                    var = var + wgt * (sd * sd)
            out_mean[i, j] = min(mean / total, range_max)
            out_var[i, j] = var / total
