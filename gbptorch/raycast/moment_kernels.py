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

_POSES = 64  # poses per parallel task of interp_kernel (its work arrays are allocated per task)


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
def interp_kernel(g, angles, pairs, cell_row, h, w, res, t_bins, scale, range_max,
                   out_mean, out_var, out_rows):  # pragma: no cover - compiled
    """Trilinear: 4 cell centres x 2 bins, uncovered neighbours dropped and the cell weights
    renormalised; uncovered poses (their own cell) get row -1 and are left to the caller.

    ``pairs``: the table's int16 (mean, std) pairs read as one little-endian int32 each (mean in
    the low half), so that a bin is one load and the loop over the beams vectorises with gathers;
    per pose, the heading bins of all beams first, then the lookups."""
    p = g.shape[0]
    b = angles.shape[0]
    inv = 1.0 / res
    kk = t_bins / (2 * math.pi)
    wp = float(w + 2)
    tf = float(t_bins)
    inv_t = 1.0 / tf
    nblk = (p + _POSES - 1) // _POSES
    for blk in prange(nblk):
        ftv = np.empty(b)
        k0v = np.empty(b, dtype=np.int64)
        k1v = np.empty(b, dtype=np.int64)
        bases = np.empty(4, dtype=np.int64)
        wts = np.empty(4)
        for i in range(blk * _POSES, min(p, (blk + 1) * _POSES)):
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
            # the 4 cell centres (row-major: (r0, c0), (r0, c0+1), (r0+1, c0), (r0+1, c0+1)); an
            # uncovered one gets weight 0 (and row 0, never read with weight)
            wr0 = h + 1.0
            wc0 = w + 1.0
            f00 = min(r0, wr0) * wp + min(c0, wc0)
            f01 = min(r0, wr0) * wp + min(c0 + 1.0, wc0)
            f10 = min(r0 + 1.0, wr0) * wp + min(c0, wc0)
            f11 = min(r0 + 1.0, wr0) * wp + min(c0 + 1.0, wc0)
            n0 = np.int64(cell_row[np.int64(f00)])
            n1 = np.int64(cell_row[np.int64(f01)])
            n2 = np.int64(cell_row[np.int64(f10)])
            n3 = np.int64(cell_row[np.int64(f11)])
            w0 = (1.0 - fu) * (1.0 - fv) if n0 >= 0 else 0.0
            w1 = fu * (1.0 - fv) if n1 >= 0 else 0.0
            w2 = (1.0 - fu) * fv if n2 >= 0 else 0.0
            w3 = fu * fv if n3 >= 0 else 0.0
            total = w0 + w1 + w2 + w3
            if not total > 0:
                total = 1.0
            bases[0] = max(n0, 0) * t_bins; bases[1] = max(n1, 0) * t_bins  # noqa: E702
            bases[2] = max(n2, 0) * t_bins; bases[3] = max(n3, 0) * t_bins  # noqa: E702
            wts[0] = w0; wts[1] = w1; wts[2] = w2; wts[3] = w3  # noqa: E702
            u = g[i, 2] * kk
            for j in range(b):
                bf = u + angles[j] * kk
                lo = math.floor(bf)
                ftv[j] = bf - lo
                k0 = np.int64(lo - tf * math.floor(lo * inv_t))
                k0 = k0 - t_bins if k0 >= t_bins else k0
                k0 = k0 + t_bins if k0 < 0 else k0
                k1 = k0 + 1
                k0v[j] = k0
                k1v[j] = 0 if k1 >= t_bins else k1
            for j in range(b):
                ft = ftv[j]
                wa = 1.0 - ft
                k0 = k0v[j]
                k1 = k1v[j]
                mean = 0.0
                var = 0.0
                for c in range(4):
                    base = bases[c]
                    wc = wts[c]
                    p0 = np.int64(pairs[base + k0])
                    p1 = np.int64(pairs[base + k1])
                    m = min(float((p0 << 48) >> 48) * scale, range_max)
                    sd = float(p0 >> 16) * scale
                    wgt = wc * wa
                    mean = mean + wgt * m
                    var = var + wgt * (sd * sd)
                    m = min(float((p1 << 48) >> 48) * scale, range_max)
                    sd = float(p1 >> 16) * scale
                    wgt = wc * ft
                    mean = mean + wgt * m
                    var = var + wgt * (sd * sd)
                out_mean[i, j] = min(mean / total, range_max)
                out_var[i, j] = var / total
