"""The "giant lookup table": ranges precomputed for every (cell, heading bin).

Convention:
    As the other casters (grid-frame rays, range to the first obstacle cell's boundary, clamped
    to ``range_max``, off-map space free, 0 from inside an obstacle). A query returns the range
    stored for the *centre* of the cell that contains the ray's start (of its ``stride x stride``
    block when downsampled) and the heading bin nearest to the ray's heading: bin ``k`` is
    centred on ``k * 2 pi / theta_bins`` (grid frame). Rays that start off the map, or in a cell
    the table does not cover (``region="free"``: unknown cells), are cast by the builder caster
    (:class:`~gbptorch.raycast.marching.MarchingCaster`, exact) instead, so every query has an
    answer.

Storage: ``int16`` ranges in units of ``range_max / 32767`` (0.31 mm for 10 m: negligible next to
the discretisation), one row of ``theta_bins`` per stored cell; obstacle cells share one row of
zeros. A per-cell ``int32`` index maps each cell to its row. Memory = ``rows * theta_bins * 2 +
H * W * 4`` bytes: the 20 m x 14 m office at 5 cm with 108 bins is 93 k rows -> 20 MB + 0.45 MB.

Build: ``rows * theta_bins`` rays from the cell centres with the marching caster (exact), in
chunks of ``build_chunk`` rays: 10 M rays for the office map (20 m x 14 m, 5 cm, 108 bins),
measured 2.7 s on one CPU thread (the benchmark reports it per map; on an oversubscribed machine
two threads can be far slower than one). Optionally cached on disk (``cache_dir``), keyed on a
hash of the map's cells, resolution, ``range_max`` and every table parameter.

Query: for CPU tensors without gradients (and Numba installed, ``GBPTORCH_NUMBA`` not ``0``) the
queries run as one fused Numba kernel each (:func:`_cast_poses_kernel` for ``cast``: parallel
over poses, world->grid transform, cell row and pose bin once per pose, then per beam one add,
rounding, gather, scale and clamp; :func:`_cast_rays_kernel` for ``cast_rays``). Elsewhere (CUDA,
gradients, no Numba) they run in eager torch ops (``_cast_torch`` / ``_cast_rays_torch``, the
reference). The kernels repeat the reference's float32 arithmetic operation by operation, so the
two give identical ranges (tests/test_lut_fast.py); uncovered rows go to the builder in torch in
both. benchmarks/raycast.py times both side by side: in the poses x beams pattern (1000 x 61) the
kernel measured 3-5x the torch path on the Stata, Willow and office maps (~320-370 M rays/s, one
thread, a shared machine), on random rays 1.2-2x (memory bound: the table does not fit in cache).

Discretisation error vs the exact caster (random free-space rays, office map at 5 cm, 10 m,
108 bins, measured): median 1.9 cm, p90 9 cm, p99 2.2 m. The start moves by up to half a cell
diagonal (1.8 cm) and the heading by up to half a bin (1.67 deg), so typical errors are a few cm,
growing with range and obliquity, and rays that graze an obstacle's edge from the cell centre but
not from the true start (or vice versa) are off by metres: that is the p99, heavier on maps with
many one-cell posts (cluttered(): p90 ~2 m). Options, measured on the same rays:

==========================  ==========  ======  =====  ==================================
variant                     median (m)  p90     p99    speed (1 thread, random, torch path)
==========================  ==========  ======  =====  ==================================
nearest (default)           0.019       0.090   2.23   ~42 M rays/s
interpolate=True            0.018       0.174   1.75   ~15 M rays/s
offset_correction=True      0.010       0.087   2.23   ~19 M rays/s
both                        0.0065      0.174   1.75   ~12 M rays/s
==========================  ==========  ======  =====  ==================================

``interpolate`` blends the two nearest bins linearly (intermediate values at edges: a worse p90);
``offset_correction`` subtracts the projection of the start's offset from the cell centre onto
the bin direction (exact for a ray that slides along itself), halving the median error.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from gbptorch._jit import HAVE_NUMBA, njit, prange, sync_threads, use_numba
from gbptorch.geometry import inverse
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster, wrap_float64_angles
from gbptorch.raycast.marching import MarchingCaster
from gbptorch.validation import boolean, integer

__all__ = ["LookupTableCaster"]

_QMAX = 32767
_VERSION = 1


# ---------------------------------------------------------------------------- Numba kernels
# The kernels reproduce the torch reference (``_cast_torch`` / ``_cast_rays_torch``) bit for bit:
# every operation is done in float32 in the same order as the eager torch ops, with each
# intermediate rounded to float32, so they are compiled *without* fast-math (no FMA contraction:
# the torch ops are separate kernels, each rounding its result). The one fused multiply-add that
# torch does (``torch.lerp``'s vectorised ``fmadd``, used by ``interpolate``) is an explicit
# ``llvm.fma`` here. Float constants are ``np.float32`` globals: a Python float literal would
# promote the arithmetic to float64.
_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_HALF = np.float32(0.5)
_PI = np.float32(math.pi)
_TWO_PI = np.float32(2.0 * math.pi)
_BIG = np.float32(2.0 ** 62)  # |bin| below this converts to int64 exactly
_RAY_CHUNK = 1024  # rays per chunk in _cast_rays_kernel

if HAVE_NUMBA:  # pragma: no branch - depends on the environment
    from llvmlite import ir as _ir
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _fma32(typingctx, a, b, c):
        """``a * b + c`` with one rounding (float32), as torch's vectorised ``fmadd``."""
        sig = _types.float32(_types.float32, _types.float32, _types.float32)

        def codegen(context, builder, signature, args):
            f32 = _ir.FloatType()
            fn = builder.module.declare_intrinsic("llvm.fma", [f32], _ir.FunctionType(f32, [f32, f32, f32]))
            return builder.call(fn, args)

        return sig, codegen
else:  # pragma: no cover - never called without Numba (``use_numba`` is False)

    def _fma32(a, b, c):
        return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


@njit(cache=True)
def _rem32(a, b):
    """``torch.remainder`` of float32 scalars: ``fmod`` moved to the sign of ``b``. For
    ``b > 0`` and ``|a| < b`` (headings within a turn) without the ``fmod`` call: ``fmod(a, b)``
    is then ``a`` itself."""
    if b > _F0 and a > -b and a < b:
        return a + b if a < _F0 else a
    m = np.fmod(a, b)
    if m != _F0 and ((b < _F0) != (m < _F0)):
        m = m + b
    return m


@njit(cache=True)
def _wrap_bin(k, t_bins):
    """``k mod T`` for an int64 ``k`` in ``[0, 4T)`` (the poses x beams range: bins in
    ``[0, 2T]``). Branch-free (the comparisons are data-dependent: branches would mispredict)
    and without a division (which would keep the loop scalar)."""
    k -= t_bins * (k >= t_bins)
    k -= t_bins * (k >= t_bins)
    k -= t_bins * (k >= t_bins)
    return k


@njit(cache=True)
def _mod_bin(k, t_bins):
    """``k mod T`` in ``[0, T)`` for any int64 ``k`` (Python semantics, as ``torch.remainder``):
    branch-free for ``k`` in ``[-T, 2T)`` (headings within one turn either way), else a modulo."""
    k += t_bins * (k < 0)
    k -= t_bins * (k >= t_bins)
    if k < 0 or k >= t_bins:
        k = k % t_bins
    return k


@njit(cache=True)
def _cell_row(x, y, cell_row, w, h, inv):
    """Table row of the cell containing grid-frame point ``(x, y)`` (finite or infinite, not
    NaN): as ``LookupTableCaster._rows`` (off-map points land in the border of -1)."""
    fx = np.floor(x * inv)
    fy = np.floor(y * inv)
    cx = np.int64(min(max(fx, np.float32(-1.0)), np.float32(w))) + 1
    cy = np.int64(min(max(fy, np.float32(-1.0)), np.float32(h))) + 1
    return np.int64(cell_row[cy * (w + 2) + cx])


@njit(cache=True)
def _lookup_one(row, k0, k1, frac, x, y, table, centres, dirs, t_bins, scale, range_max, interpolate, offset):
    """Range (float32) for one ray, as ``LookupTableCaster._lookup``: table ``row >= 0``, bin
    ``k0`` (nearest) or bins ``k0, k1`` and weight ``frac`` (``interpolate``); ``x, y``: the
    grid-frame start, for the offset correction."""
    base = row * t_bins
    if interpolate:
        q0 = np.float32(table[base + k0])
        q1 = np.float32(table[base + k1])
        # torch.lerp: weight < 0.5 ? q0 + w (q1 - q0) : q1 + (w - 1) (q1 - q0), one FMA
        # (selects, not branches: which side is data-dependent)
        small = abs(frac) < _HALF
        r = _fma32(frac if small else frac - _F1, q1 - q0, q0 if small else q1) * scale
        k = k0 if frac < _HALF else k1
    else:
        r = np.float32(table[base + k0]) * scale
        k = k0
    r = min(r, range_max)
    if offset and row > 0 and r < range_max:
        along = (x - centres[row, 0]) * dirs[k, 0] + (y - centres[row, 1]) * dirs[k, 1]
        r = min(max(r - along, _F0), range_max)
    return r


@njit(parallel=True, cache=True)
def _cast_poses_kernel(poses, tf, angles, table, cell_row, centres, dirs, w, h, t_bins, inv, kb, scale,
                       range_max, interpolate, offset, out, miss):
    """The fused poses x beams cast.

    Args:
        poses: ``(P, 3)`` float32 world poses.
        tf: ``(5,)`` float32 ``(x, y, cos, sin, yaw)`` of the inverse map origin (world -> grid).
        angles: ``(B,)`` float32 beam angles.
        table, cell_row, centres, dirs: the caster's tables (numpy views).
        w, h, t_bins: map width, height (cells), number of heading bins.
        inv, kb, scale, range_max: float32 ``1 / resolution``, ``T / 2 pi``, decode scale, range.
        interpolate, offset: the variants.
        out: ``(P, B)`` float32 or float64, written for covered poses.
        miss: ``(P,)`` bool, zeros; set for poses whose cell is not covered (row -1).

    Returns:
        ``(n_miss, n_bad)``: poses not covered, and non-finite poses or angles (``n_bad > 0``:
        the output is incomplete, the caller defers to the torch path).
    """
    p = poses.shape[0]
    b = angles.shape[0]
    t32 = np.float32(t_bins)
    beam = np.empty(b, np.float32)  # in [0, T]
    for j in range(b):
        beam[j] = _rem32(angles[j] * kb, t32)
        if not np.isfinite(beam[j]):
            return 0, 1
    a0, a1, c, s, a2 = tf[0], tf[1], tf[2], tf[3], tf[4]
    plain = not interpolate and not offset
    n_miss = 0
    n_bad = 0
    for i in prange(p):
        px, py = poses[i, 0], poses[i, 1]
        # world -> grid as grid.world_to_grid (compose(inverse(origin), pose), wrap_angle)
        gx = (a0 + c * px) - s * py
        gy = (a1 + s * px) + c * py
        th = _rem32(a2 + poses[i, 2] + _PI, _TWO_PI) - _PI
        if th >= _PI:
            th = th - _TWO_PI
        pose_bin = _rem32(th * kb, t32)  # in [0, T]
        if gx != gx or gy != gy or not np.isfinite(pose_bin):
            n_bad += 1
            continue
        row = _cell_row(gx, gy, cell_row, w, h, inv)
        if row < 0:
            miss[i] = True
            n_miss += 1
            continue
        # one loop per variant, written out so that each compiles to a tight (vectorisable) loop
        base = row * t_bins
        if plain:  # the default: add, round, gather, scale, clamp
            for j in range(b):
                k = _wrap_bin(np.int64(np.floor(pose_bin + beam[j] + _HALF)), t_bins)
                out[i, j] = min(np.float32(table[base + k]) * scale, range_max)
        elif not offset:  # interpolate
            for j in range(b):
                bins = pose_bin + beam[j]
                lo = np.floor(bins)
                frac = bins - lo
                q0 = np.float32(table[base + _wrap_bin(np.int64(lo), t_bins)])
                q1 = np.float32(table[base + _wrap_bin(np.int64(lo + _F1), t_bins)])
                small = abs(frac) < _HALF
                r = _fma32(frac if small else frac - _F1, q1 - q0, q0 if small else q1) * scale
                out[i, j] = min(r, range_max)
        elif not interpolate:  # offset correction
            dx = gx - centres[row, 0]
            dy = gy - centres[row, 1]
            for j in range(b):
                k = _wrap_bin(np.int64(np.floor(pose_bin + beam[j] + _HALF)), t_bins)
                r = min(np.float32(table[base + k]) * scale, range_max)
                corrected = min(max(r - (dx * dirs[k, 0] + dy * dirs[k, 1]), _F0), range_max)
                out[i, j] = corrected if (r < range_max and row > 0) else r
        else:  # both
            for j in range(b):
                bins = pose_bin + beam[j]
                lo = np.floor(bins)
                out[i, j] = _lookup_one(row, _wrap_bin(np.int64(lo), t_bins), _wrap_bin(np.int64(lo + _F1), t_bins),
                                        bins - lo, gx, gy, table, centres, dirs, t_bins, scale, range_max, True, True)
    return n_miss, n_bad


@njit(parallel=True, cache=True)
def _cast_rays_kernel(x, y, theta, table, cell_row, centres, dirs, w, h, t_bins, inv, kb, scale, range_max,
                      interpolate, offset, out):
    """The fused per-ray cast of grid-frame rays ``x, y, theta (N,)`` float32 into ``out (N,)``
    float32 (arguments as :func:`_cast_poses_kernel`); rays whose cell is not covered get -1.

    Chunks of ``_RAY_CHUNK`` rays (parallel over chunks) in two passes: cell rows and bins, then
    the table gathers in a tight loop, so that many independent cache misses are in flight (a
    single pass per ray is about 3x slower on random rays).

    Returns:
        ``(n_miss, n_bad)``: rays not covered, and rays with a NaN start or a non-finite (or
        beyond ``2^62`` bins) heading (``n_bad > 0``: the caller defers to the torch path).
    """
    n = x.shape[0]
    plain = not interpolate and not offset
    n_miss = 0
    n_bad = 0
    for c in prange((n + _RAY_CHUNK - 1) // _RAY_CHUNK):
        i0 = c * _RAY_CHUNK
        m = min(n, i0 + _RAY_CHUNK) - i0
        rows = np.empty(m, np.int64)   # table row; < 0: not covered or bad
        k0 = np.zeros(m, np.int64)     # nearest bin, or the lower bin (interpolate)
        k1 = np.zeros(m, np.int64)     # the upper bin (interpolate)
        frac = np.zeros(m, np.float32)  # the weight of k1 (interpolate)
        for t in range(m):
            xi, yi = x[i0 + t], y[i0 + t]
            bins = theta[i0 + t] * kb
            if xi != xi or yi != yi or not abs(bins) < _BIG:
                rows[t] = -2
                n_bad += 1
                continue
            rows[t] = _cell_row(xi, yi, cell_row, w, h, inv)
            if rows[t] < 0:
                n_miss += 1
            elif interpolate:
                lo = np.floor(bins)
                frac[t] = bins - lo
                k0[t] = _mod_bin(np.int64(lo), t_bins)
                k1[t] = _mod_bin(np.int64(lo + _F1), t_bins)
            else:
                k0[t] = _mod_bin(np.int64(np.floor(bins + _HALF)), t_bins)
        # pass 2: one branch-free loop per variant (rows < 0 read row 0 and are marked after)
        if plain:
            for t in range(m):
                row = rows[t]
                r = min(np.float32(table[max(row, 0) * t_bins + k0[t]]) * scale, range_max)
                out[i0 + t] = r if row >= 0 else np.float32(-1.0)
        elif not offset:  # interpolate
            for t in range(m):
                row = rows[t]
                base = max(row, 0) * t_bins
                q0 = np.float32(table[base + k0[t]])
                q1 = np.float32(table[base + k1[t]])
                f = frac[t]
                small = abs(f) < _HALF
                r = min(_fma32(f if small else f - _F1, q1 - q0, q0 if small else q1) * scale, range_max)
                out[i0 + t] = r if row >= 0 else np.float32(-1.0)
        elif not interpolate:  # offset correction
            for t in range(m):
                row = rows[t]
                rc = max(row, 0)
                k = k0[t]
                r = min(np.float32(table[rc * t_bins + k]) * scale, range_max)
                along = (x[i0 + t] - centres[rc, 0]) * dirs[k, 0] + (y[i0 + t] - centres[rc, 1]) * dirs[k, 1]
                corrected = min(max(r - along, _F0), range_max)
                r = corrected if (r < range_max and row > 0) else r
                out[i0 + t] = r if row >= 0 else np.float32(-1.0)
        else:  # both
            for t in range(m):
                row = rows[t]
                if row < 0:
                    out[i0 + t] = np.float32(-1.0)
                else:
                    out[i0 + t] = _lookup_one(row, k0[t], k1[t], frac[t], x[i0 + t], y[i0 + t], table, centres,
                                              dirs, t_bins, scale, range_max, True, True)
    return n_miss, n_bad


class LookupTableCaster(RayCaster):
    """Ray casting by table lookup: ``(cell, heading bin) -> range``.

    Args:
        grid: the occupancy grid.
        range_max: maximum range (m).
        unknown_is_occupied: unknown cells and the map edge stop rays, as AMCL (default: free).
        theta_bins: heading bins over ``2 pi`` (default 108, range_libc's GLT default: 3.33 deg
            bins; 360 gives 1 deg bins at 3.3x the memory and build time).
        stride: spatial downsampling: one table row per ``stride x stride`` block of cells.
        region: which cells get a row: ``"all"`` (every non-obstacle cell), ``"free"`` (known-free
            cells; unknown cells fall back to the builder), ``"auto"`` (``"free"`` when more than
            half of the map is unknown, as in scanned building maps, else ``"all"``).
        interpolate: linear interpolation between the two nearest heading bins.
        offset_correction: correct the range for the start's offset from the cell centre along
            the bin direction (see the module doc).
        cache_dir: folder for an on-disk cache of the table (``None``: no cache).
        build_chunk: rays per chunk while building.

    Example:
        >>> occ = torch.zeros(20, 20, dtype=torch.bool); occ[:, 15] = True
        >>> lut = LookupTableCaster(OccupancyGrid.from_occupancy(occ, 0.1), range_max=5.0)
        >>> round(float(lut.cast_rays(torch.tensor([0.55]), torch.tensor([1.05]), torch.tensor([0.0]))), 3)
        0.95
    """

    def __init__(self, grid: OccupancyGrid, range_max: float, unknown_is_occupied: bool = False,
                 theta_bins: int = 108, stride: int = 1, region: str = "auto", interpolate: bool = False,
                 offset_correction: bool = False, cache_dir: Optional[str | os.PathLike] = None,
                 build_chunk: int = 1 << 21) -> None:
        super().__init__(grid, range_max, unknown_is_occupied)
        theta_bins = integer(theta_bins, "theta_bins", low=1)
        stride = integer(stride, "stride", low=1)
        build_chunk = integer(build_chunk, "build_chunk", low=1)
        if region not in ("auto", "all", "free"):
            raise ValueError(f"region must be 'auto', 'all' or 'free', got {region!r}")
        if region == "auto":
            region = "free" if float(grid.unknown.float().mean()) > 0.5 else "all"
        self.theta_bins = int(theta_bins)
        self.stride = int(stride)
        self.region = region
        self.interpolate = boolean(interpolate, "interpolate")
        self.offset_correction = boolean(offset_correction, "offset_correction")
        self.build_chunk = int(build_chunk)
        self.cache_dir = cache_dir
        self.builder = MarchingCaster(grid, range_max, unknown_is_occupied)
        # decode scale rounded up in float32, so the stored max range decodes to >= range_max and
        # the final clamp returns exactly range_max (models test ``r >= range_max``)
        self.scale = float(np.nextafter(np.float32(self.range_max / _QMAX), np.float32(np.inf)))
        self.build_seconds = 0.0
        self.from_cache = False
        table, cell_row, centres = self._load_or_build(cache_dir)
        self._table_cpu = table            # (rows * T,) int16, row-major
        self._cell_row_cpu = cell_row      # ((H + 2) * (W + 2),) int32, -1: fall back to the builder
        self._centres_cpu = centres        # (rows, 2) float32 grid-frame metres of each row's sample
        self._dev: dict[torch.device, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
        self._nb: Optional[tuple] = None  # numpy views and scalars for the Numba kernels

    def settings(self) -> dict:
        return dict(theta_bins=self.theta_bins, stride=self.stride, region=self.region, interpolate=self.interpolate,
                    offset_correction=self.offset_correction, cache_dir=self.cache_dir, build_chunk=self.build_chunk)

    # ------------------------------------------------------------------ build
    @property
    def num_rows(self) -> int:
        return self._table_cpu.numel() // self.theta_bins

    @property
    def nbytes(self) -> int:
        """Bytes held by the table and the cell index."""
        return self._table_cpu.numel() * 2 + self._cell_row_cpu.numel() * 4

    def _cache_key(self) -> str:
        h = hashlib.sha256()
        h.update(self.grid.states.cpu().numpy().tobytes())
        h.update(repr((_VERSION, self.grid.shape, self.grid.resolution, self.range_max, self.unknown_is_occupied,
                       self.theta_bins, self.stride, self.region)).encode())
        return h.hexdigest()[:24]

    def _load_or_build(self, cache_dir):
        path = None
        if cache_dir is not None:
            path = Path(cache_dir) / f"lut_{self._cache_key()}.pt"
            if path.exists():
                try:
                    data = torch.load(path, map_location="cpu", weights_only=True)
                    self.build_seconds = float(data["build_seconds"])
                    self.from_cache = True
                    return data["table"], data["cell_row"], data["centres"]
                except Exception:  # a corrupt cache file is rebuilt
                    pass
        import time

        start = time.perf_counter()
        table, cell_row, centres = self._build()
        self.build_seconds = time.perf_counter() - start
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            torch.save({"table": table, "cell_row": cell_row, "centres": centres,
                        "build_seconds": self.build_seconds}, tmp)
            os.replace(tmp, path)
        return table, cell_row, centres

    def _build(self) -> tuple[Tensor, Tensor, Tensor]:
        h, w = self.grid.shape
        s = self.stride
        res = self.grid.resolution
        obstacles = self.obstacle_mask().cpu().numpy()
        stored = ~obstacles if self.region == "all" else self.grid.free.cpu().numpy()
        # blocks: (h_b, w_b) of s x s cells; a block gets a row if any of its cells is stored
        hb, wb = -(-h // s), -(-w // s)
        pad = np.zeros((hb * s, wb * s), dtype=bool)
        pad[:h, :w] = stored
        block_stored = pad.reshape(hb, s, wb, s).any(axis=(1, 3))
        brow, bcol = np.nonzero(block_stored)
        # row 0: obstacle cells (all zeros); rows 1..: stored blocks
        block_index = np.full((hb, wb), -1, dtype=np.int64)
        block_index[brow, bcol] = np.arange(1, brow.size + 1)
        rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        cell_row = np.where(stored, block_index[rr // s, cc // s], -1)
        cell_row = np.where(obstacles, 0, cell_row)
        padded = np.full((h + 2, w + 2), -1, dtype=np.int32)
        padded[1:-1, 1:-1] = cell_row
        # sample points: block centres, clamped into the map
        cx = np.minimum((bcol * s + s / 2.0) * res, w * res - 1e-4)
        cy = np.minimum((brow * s + s / 2.0) * res, h * res - 1e-4)
        centres = np.zeros((brow.size + 1, 2), dtype=np.float32)
        centres[1:, 0], centres[1:, 1] = cx, cy
        t_bins = self.theta_bins
        table = torch.zeros((brow.size + 1) * t_bins, dtype=torch.int16)
        xs = torch.from_numpy(centres[1:, 0])
        ys = torch.from_numpy(centres[1:, 1])
        thetas = torch.arange(t_bins, dtype=torch.float64) * (2 * math.pi / t_bins)
        thetas = thetas.float()
        cells_per_chunk = max(1, self.build_chunk // t_bins)
        for c0 in range(0, xs.numel(), cells_per_chunk):
            c1 = min(xs.numel(), c0 + cells_per_chunk)
            m = c1 - c0
            r = self.builder.cast_rays(xs[c0:c1, None].expand(m, t_bins).reshape(-1),
                                       ys[c0:c1, None].expand(m, t_bins).reshape(-1),
                                       thetas[None, :].expand(m, t_bins).reshape(-1))
            q = torch.round(r * (_QMAX / self.range_max)).clamp_(0, _QMAX).to(torch.int16)
            table[(c0 + 1) * t_bins:(c1 + 1) * t_bins] = q
        return table, torch.from_numpy(padded.reshape(-1)), torch.from_numpy(centres)

    # ------------------------------------------------------------------ query
    def _on(self, device: torch.device):
        if device not in self._dev:
            t_bins = self.theta_bins
            ang = torch.arange(t_bins + 1, dtype=torch.float64) * (2 * math.pi / t_bins)
            dirs = torch.stack([torch.cos(ang), torch.sin(ang)], 1).float()
            self._dev[device] = (self._table_cpu.to(device), self._cell_row_cpu.to(device),
                                 self._centres_cpu.to(device), dirs.to(device))
        return self._dev[device]

    def _rows(self, x: Tensor, y: Tensor, cell_row: Tensor) -> Tensor:
        """Table rows ``(N,)`` int64 for grid-frame points (-1: not covered)."""
        h, w = self.grid.shape
        inv = 1.0 / self.grid.resolution
        # clamp to the one-cell border of -1 around the map: off-map points fall back
        cx = torch.floor(x * inv).clamp_(-1, w).add_(1.0)
        cy = torch.floor(y * inv).clamp_(-1, h).add_(1.0)
        flat = torch.addcmul(cx, cy, torch.tensor(float(w + 2), device=x.device)).to(torch.int64)
        return torch.index_select(cell_row, 0, flat).to(torch.int64)

    def _lookup(self, rows: Tensor, bins_f: Tensor, x: Optional[Tensor], y: Optional[Tensor]) -> Tensor:
        """Ranges for table ``rows`` (broadcastable, int64, all >= 0) and continuous bin
        positions ``bins_f`` (any real; bin k at k). ``x, y`` (grid-frame points, broadcast like
        ``bins_f``) are needed only for the offset correction."""
        table, _, centres, dirs = self._on(bins_f.device)
        t_bins = self.theta_bins
        base = rows * t_bins
        if self.interpolate:
            lo = torch.floor(bins_f)
            frac = bins_f - lo
            k0 = torch.remainder(lo, t_bins).to(torch.int64)
            k1 = torch.remainder(lo + 1.0, t_bins).to(torch.int64)
            q0 = torch.take(table, base + k0).to(torch.float32)
            q1 = torch.take(table, base + k1).to(torch.float32)
            r = torch.lerp(q0, q1, frac).mul_(self.scale).clamp_(max=self.range_max)
            k = torch.where(frac < 0.5, k0, k1)
        else:
            k = torch.remainder(torch.floor(bins_f + 0.5), t_bins).to(torch.int64)
            idx = (base + k).reshape(-1)
            r = torch.index_select(table, 0, idx).reshape(k.shape).to(torch.float32)
            r = r.mul_(self.scale).clamp_(max=self.range_max)
        if self.offset_correction:
            c = centres[rows]
            d = dirs[k]
            along = (x - c[..., 0]) * d[..., 0] + (y - c[..., 1]) * d[..., 1]
            corrected = (r - along).clamp_(min=0.0)
            # max-range readings and starts in obstacles (row 0) stay as they are
            r = torch.where((r < self.range_max) & (rows > 0), corrected.clamp_(max=self.range_max), r)
        return r

    def _numba_args(self) -> tuple:
        """Arguments shared by the Numba kernels: the tables as numpy views (CPU, zero-copy),
        then ``w, h, T``, the float32 scalars ``1 / resolution, T / 2 pi, scale, range_max`` and
        the variant flags ``interpolate, offset_correction``; and the float32 world->grid
        transform ``(5,)``."""
        if self._nb is None:
            table, cell_row, centres, dirs = self._on(torch.device("cpu"))
            h, w = self.grid.shape
            # the inverse origin and its cos / sin exactly as grid.world_to_grid computes them
            a = inverse(torch.tensor(self.grid.origin, dtype=torch.float32))
            c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
            tf = np.array([float(a[0]), float(a[1]), float(c), float(s), float(a[2])], dtype=np.float32)
            args = (table.numpy(), cell_row.numpy(), centres.numpy(), dirs.numpy(), int(w), int(h),
                    int(self.theta_bins), np.float32(1.0 / self.grid.resolution),
                    np.float32(self.theta_bins / (2 * math.pi)), np.float32(self.scale),
                    np.float32(self.range_max))
            self._nb = (args, tf)
        args, tf = self._nb
        return args + (self.interpolate, self.offset_correction), tf

    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """Ranges (m) ``(N,)`` float32 for grid-frame rays ``x, y, theta (N,)``.

        CPU tensors without gradients run the fused Numba kernel (when available and not
        disabled with ``GBPTORCH_NUMBA=0``), others the torch reference; both give identical
        results.
        """
        shape = x.shape
        theta = wrap_float64_angles(theta)
        x, y, theta = (v.reshape(-1).to(torch.float32) for v in (x, y, theta))
        if x.numel() == 0:
            return torch.empty(0, dtype=torch.float32, device=x.device).reshape(shape)
        if use_numba(x, y, theta):
            r = self._cast_rays_numba(x, y, theta)
            if r is not None:
                return r.reshape(shape)
        return self._cast_rays_torch(x, y, theta).reshape(shape)

    def _cast_rays_numba(self, x: Tensor, y: Tensor, theta: Tensor) -> Optional[Tensor]:
        """:meth:`cast_rays` for flat float32 CPU rays ``(N,)`` with the Numba kernel; ``None``
        for non-finite inputs (the torch path handles them)."""
        args, _ = self._numba_args()
        x, y, theta = (v.contiguous() for v in (x, y, theta))
        out = np.empty(x.numel(), dtype=np.float32)
        sync_threads()
        n_miss, n_bad = _cast_rays_kernel(x.numpy(), y.numpy(), theta.numpy(), *args, out)
        if n_bad:
            return None
        r = torch.from_numpy(out)
        if n_miss:
            miss = torch.nonzero(r < 0).squeeze(1)  # the kernel marks uncovered rays with -1
            r[miss] = self.builder.cast_rays(x[miss], y[miss], theta[miss])
        return r

    def _cast_rays_torch(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """:meth:`cast_rays` in torch ops (the reference; CUDA, gradients, no Numba) for flat
        float32 rays ``(N,)``, ``N > 0``."""
        _, cell_row, _, _ = self._on(x.device)
        rows = self._rows(x, y, cell_row)
        bins_f = theta * (self.theta_bins / (2 * math.pi))
        missing = int(rows.min()) < 0
        if not missing:
            return self._lookup(rows, bins_f, x, y)
        covered = rows >= 0
        r = self._lookup(rows.clamp(min=0), bins_f, x, y)
        miss = torch.nonzero(~covered).squeeze(1)
        r[miss] = self.builder.cast_rays(x[miss], y[miss], theta[miss])
        return r

    def cast(self, poses: Tensor, angles: Tensor) -> Tensor:
        """Ranges ``(P, B)`` (dtype of ``poses``) for world sensor poses ``(P, 3)`` and beam angles
        ``(B,)``.

        The poses x beams fast path: the world->grid transform, the cell and the table row are
        computed once per pose and the bin offset once per beam; per ray it is one add, a
        rounding, one gather and a scale. CPU float32 / float64 tensors without gradients run it
        as one fused Numba kernel (parallel over poses; when available and not disabled with
        ``GBPTORCH_NUMBA=0``), others in torch ops (the reference); both give identical results.
        """
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        if angles.dim() != 1:
            raise ValueError(f"angles must be (B,), got {tuple(angles.shape)}")
        p, b = poses.shape[0], angles.shape[0]
        if p == 0 or b == 0:
            return torch.zeros(p, b, dtype=poses.dtype, device=poses.device)
        if poses.dtype in (torch.float32, torch.float64) and use_numba(poses, angles):
            r = self._cast_numba(poses, angles)
            if r is not None:
                return r
        return self._cast_torch(poses, angles)

    def _cast_numba(self, poses: Tensor, angles: Tensor) -> Optional[Tensor]:
        """:meth:`cast` with the Numba kernel for CPU poses ``(P, 3)`` (float32 / float64) and
        angles ``(B,)``, ``P, B > 0``; ``None`` for non-finite inputs (the torch path handles
        them). Poses whose cell is not covered are cast by the builder, as in the torch path."""
        args, tf = self._numba_args()
        p32 = poses.to(torch.float32).contiguous()
        a32 = angles.to(torch.float32).contiguous()
        out = np.empty((poses.shape[0], angles.shape[0]), dtype=np.float64 if poses.dtype == torch.float64
                       else np.float32)
        miss = np.zeros(poses.shape[0], dtype=np.bool_)
        sync_threads()
        n_miss, n_bad = _cast_poses_kernel(p32.numpy(), tf, a32.numpy(), *args, out, miss)
        if n_bad:
            return None
        r = torch.from_numpy(out)
        if n_miss:
            idx = torch.from_numpy(np.flatnonzero(miss))
            g = self.grid.world_to_grid(p32[idx])
            r[idx] = self._cast_builder(g, a32).to(r.dtype)
        return r

    def _cast_builder(self, g: Tensor, angles: Tensor) -> Tensor:
        """Builder-caster ranges ``(M, B)`` float32 for grid-frame float32 poses ``g (M, 3)`` and
        float32 beam angles ``(B,)``."""
        m, b = g.shape[0], angles.shape[0]
        th = g[:, 2:3] + angles[None, :]
        return self.builder.cast_rays(g[:, 0:1].expand(m, b).reshape(-1), g[:, 1:2].expand(m, b).reshape(-1),
                                      th.reshape(-1)).reshape(m, b)

    def _cast_torch(self, poses: Tensor, angles: Tensor) -> Tensor:
        """:meth:`cast` in torch ops (the reference: CUDA, gradients, no Numba), ``P, B > 0``."""
        p, b = poses.shape[0], angles.shape[0]
        g = self.grid.world_to_grid(poses.to(torch.float32))
        _, cell_row, _, _ = self._on(poses.device)
        rows = self._rows(g[:, 0], g[:, 1], cell_row)
        k = self.theta_bins / (2 * math.pi)
        # pose bins in [0, T], beam offsets in [0, T]: the sum is in [0, 2T]
        a32 = angles.to(device=poses.device, dtype=torch.float32)
        pose_bins = torch.remainder(g[:, 2] * k, float(self.theta_bins))
        beam_bins = torch.remainder(a32 * k, float(self.theta_bins))
        bins_f = pose_bins[:, None] + beam_bins[None, :]
        if self.offset_correction:
            xg, yg = g[:, 0:1].expand(p, b), g[:, 1:2].expand(p, b)
        else:
            xg = yg = None
        missing = int(rows.min()) < 0
        if not missing:
            return self._lookup(rows[:, None], bins_f, xg, yg).to(poses.dtype)
        r = self._lookup(rows.clamp(min=0)[:, None], bins_f, xg, yg)
        miss = torch.nonzero(rows < 0).squeeze(1)
        r[miss] = self._cast_builder(g[miss], a32)
        return r.to(poses.dtype)
