"""The moment table: mean and variance of the cast range under Gaussian pose noise, per (cell, heading bin).

What it is for:
    The GBP measurement model (design §4.5) builds the local GP of a pose ``x`` from ``S`` scans
    cast at ``x_s ~ N(x, diag(sigma_x^2))``, but all it uses of them is, per beam, the *mean* and
    the *variance* of the range under that pose noise. This table precomputes those two moments
    once per map, so one lookup replaces ``S`` casts per beam.

Convention:
    ``moments(poses (P, 3), angles (B,)) -> mean (P, B), var (P, B)``: world *sensor* poses and
    beam angles relative to the sensor heading, as :meth:`RayCaster.cast`; the moments are those
    of ``r = min(cast(x_s, angle), range_max)`` with ``x_s = pose + N(0, diag(sx^2, sy^2,
    stheta^2))`` (world frame), with the casters' semantics (:mod:`gbptorch.raycast.base`: range
    to the first obstacle cell's boundary, off-map space free, unknown cells free unless
    ``unknown_is_occupied``, and 0 for a sample that lands inside an obstacle). The table holds
    the moments at every cell centre (grid frame) and heading bin ``k`` (centred on
    ``k 2 pi / T``, grid frame). A query (default, ``interpolate=True``) interpolates them
    trilinearly: bilinearly over the 4 cell centres around the sensor position and linearly over
    the 2 bins around the beam's grid-frame heading ``theta + angle`` (mean and variance each
    interpolated; neighbours without a row are dropped and the weights renormalised);
    ``interpolate=False`` returns the entry of the cell that holds the sensor and of the nearest
    bin (the rounding of :class:`~gbptorch.raycast.lut.LookupTableCaster`). Poses whose own cell
    has no row (off the map, or unknown cells with ``region="free"``) get a Monte-Carlo
    estimate from the builder caster with ``fallback_samples`` fixed seeded offsets instead
    (deterministic; unbiased sample variance), so every query has an answer.

Math (the build). Let ``R(q, phi)`` be the exact range from grid-frame point ``q`` at heading
``phi`` (``R = 0`` inside obstacles). For a sensor at ``q`` with heading ``phi`` the moments are
Gaussian blurs of ``R`` and ``R^2``::

    E[r^n](q, phi) = int N(q'; q, diag(sx^2, sy^2)) N(e; 0, st^2) R(q', phi + e)^n dq' de
    var(q, phi)    = max(E[r^2] - E[r]^2, 0)

evaluated at cell centres ``c`` and bin headings ``phi_k = k 2 pi / T`` by quadrature on a
lattice: ``k x k`` points per cell (``supersample``; offsets ``(a + 1/2) / k - 1/2`` cells) and
``kt`` headings per bin (``theta_supersample``), with normalised Gaussian weights at the lattice
offsets, truncated at ``truncate`` sigmas (a standard deviation of 0 is the identity: the centre
alone)::

    E[r^n](c, phi_k) = sum_{dx, dy, dk} wx(dx) wy(dy) wt(dk) R(c + (dx, dy) res, phi_k + dk 2 pi / T)^n

The kernel is separable, so per heading ``R`` is cast from every non-obstacle lattice point in
the blur halo of a stored cell (:class:`~gbptorch.raycast.marching.MarchingCaster`, exact; the
map is padded by the halo and off-map points are cast too), blurred along x then y (strided
sums, float64), and the spatially blurred ``E[R], E[R^2]`` of the stored cells are then blurred
over headings circularly, one output bin at a time from a sliding window of ``(2 h + 1) kt``
heading slices (``h = ceil(truncate st T / 2 pi)``: 5 for the defaults), so the memory is
bounded by the window, not by ``T``. The variance is formed in float64 (cancellation ~1e-14 m^2
at 10 m). The grid frame may be rotated against the world frame (``grid.origin[2]``; the Stata
map has 3.14): the position blur is done in the grid frame, which is exact for ``sx == sy`` (an
isotropic Gaussian) or an unrotated map; ``sx != sy`` on a rotated map raises.

Rows: every non-obstacle cell (``region="all"``) or every known-free cell (``"free"``;
``"auto"``: ``"free"`` when more than half the map is unknown, as the LUT), *plus* the obstacle
cells whose blur halo reaches a non-obstacle point: a sensor inside a wall has nonzero mean
ranges, since most of its samples land in free space (the S-sample path does the same). Obstacle
cells with only obstacles in their halo share row 0 (zeros: exact).

Storage: ``int16`` mean and standard deviation in units of ``range_max / 32767`` (0.31 mm at
10 m), interleaved ``(rows, T, 2)`` so an entry is one 4-byte read; a per-cell ``int32`` index
(with a one-cell border of -1) maps each cell to its row. Memory = ``rows * T * 4 + (H + 2)
(W + 2) * 4`` bytes. Build = ``castable points x T x kt`` rays (castable: the stored
non-obstacle cells and their halo), ~``rows x T`` for the defaults. Measured (one thread,
``benchmarks/moments.py``): office (400 x 280 cells) 109 k rows, 158 MB, 11 s; Intel map built
from its log (814 x 761 cells) 619 k rows, 895 MB, 77-87 s (``theta_bins=180`` halves
both); the build's working set on top of the table is ~150 MB (the heading window).
Optionally cached on disk (``cache_dir``), keyed on a hash of the map's cells, its resolution,
``range_max``, ``sigma_x`` and every table parameter, written atomically; a corrupt or
mismatched cache file is rebuilt.

Accuracy: |table - reference| with the reference = 2048 exact casts per pose (its standard
error of the mean: median 2.3 mm, p90 2.1 cm / 5.1 cm), 300 random known-free poses x 61 beams,
sigma_x = (0.05 m, 0.05 m, 0.02 rad), 10 m, 360 bins; median / p90 / p99 in metres:

===================================  ==========================  ==========================
variant (office / Intel)             mean                        std
===================================  ==========================  ==========================
trilinear (default)                  0.0031 0.047 0.15 /         0.0045 0.063 0.17 /
                                     0.0025 0.10  0.37           0.0036 0.11  0.35
nearest cell and bin                 0.020  0.14  0.51 /         0.0055 0.10  0.32 /
                                     0.015  0.21  0.82           0.0044 0.18  0.59
nearest + offset correction          0.012  0.14  0.51 /         (as nearest)
                                     0.0085 0.21  0.82
trilinear, supersample=2 (4x build)  0.0032 0.044 0.13 (office)  0.0048 0.062 0.17
S=16 LUT casts (the replaced path)   0.017  0.19  0.69 /         0.016  0.22  0.74 /
                                     0.017  0.56  1.6            0.015  0.56  1.6
===================================  ==========================  ==========================

(|log(var + 1e-4)| error, trilinear: median 0.058 / 0.033, p90 0.39 / 0.33.) Choices, by those
numbers: trilinear lookup by default (a nearest entry is up to half a cell and half a bin off:
6x the median error of the mean, 3x / 2x the p90; the offset correction fixes only the
along-beam part of that, halving the median but not the p90); no supersampling (``supersample=2``: -6% p90 for 4x
the build; ``theta_supersample=2``, office, 200 poses: -6% p90 for 2x); 360 bins (office p90 of
the mean: 720 bins 4.1 cm, 360 4.6, 180 6.2, 120 8.1). For beams with a spread under 10 cm
(half of the office beams) the table's error is the reference's own noise (median 1.4 vs 1.3
mm); the p90 comes from beams with a spread of metres (edges, partial max-range), where it is
2x the reference's noise and a few percent of the spread. The table is far closer to the
reference than the 16-sample estimate it replaces.

Speed (P = 10000 x B = 181, one thread, a shared 2-core machine; two threads were no faster
there): the fused Numba kernel, trilinear / nearest, 52 M / 125 M (pose, beam)/s on the office
map and 29 M / 63 M on the Intel map (its 0.9 GB table misses the caches more), vs 3.7 M / 2.5 M
for 16 LUT casts + sample moments: 14x / 34x and 12x / 26x; the torch reference 3.6 M / 2.4 M.
The Numba kernels repeat the torch arithmetic operation by operation in float64 without
fast-math, so both paths give identical numbers (tested).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from gbptorch._jit import njit, prange, sync_threads, use_numba
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.marching import MarchingCaster

__all__ = ["MomentTable"]

_QMAX = 32767
_VERSION = 1


def _lattice_weights(sigma_cells: float, half: int, sub: int) -> np.ndarray:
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


def _dilate(mask: np.ndarray, hy: int, hx: int) -> np.ndarray:
    """``mask`` dilated by the ``(2 hy + 1) x (2 hx + 1)`` rectangle (outside: False)."""
    if hy == 0 and hx == 0:
        return mask.copy()
    from scipy.ndimage import maximum_filter

    return maximum_filter(mask.astype(np.uint8), size=(2 * hy + 1, 2 * hx + 1), mode="constant", cval=0) > 0


class MomentTable:
    """Mean and variance of the cast range under pose noise, by table lookup.

    Args:
        grid: the occupancy grid.
        range_max: maximum range (m, > 0).
        sigma_x: ``(sx, sy, stheta)`` standard deviations of the pose noise (m, m, rad; world
            frame, >= 0). ``sx != sy`` needs a map without origin yaw.
        theta_bins: heading bins ``T`` over ``2 pi`` (default 360: 1 degree bins).
        unknown_is_occupied: unknown cells and the map edge stop rays, as AMCL (default: free).
        region: ``"all"``, ``"free"`` or ``"auto"``: which cells get a row (module doc).
        cache_dir: folder for an on-disk cache of the table (``None``: no cache).
        supersample: ``k``: cast from ``k x k`` lattice points per cell for the position
            quadrature (1: the cell centres).
        theta_supersample: ``kt`` headings per bin for the heading quadrature.
        interpolate: trilinear lookup: bilinear over the 4 cell centres around the sensor and
            linear over the 2 bins around the beam heading (mean and variance interpolated;
            uncovered neighbours dropped, weights renormalised). ``False``: nearest cell and bin.
        offset_correction: (``interpolate=False`` only) subtract from the mean the projection of
            the sensor's offset from its cell centre onto the beam direction (as the LUT option;
            means below ``range_max`` only, clamped at 0; the variance is unchanged).
        truncate: the Gaussian kernels are cut at this many standard deviations.
        fallback_samples: ``K`` Monte-Carlo samples for uncovered poses.
        seed: seed of the fallback's standard-normal offsets.
        build_chunk: rays per builder call while building.

    Attributes: ``build_seconds`` (of the build, also when loaded from the cache), ``from_cache``,
    ``nbytes`` (table + index), ``num_rows``, ``region`` (resolved).

    Example:
        A wall 0.95 m ahead (cells 1.50-1.55 m): with the default pose noise the range along the
        wall normal spreads by sx = 5 cm; without noise it is the plain cast.

        >>> occ = torch.zeros(40, 40, dtype=torch.bool); occ[:, 30] = True
        >>> grid = OccupancyGrid.from_occupancy(occ, 0.05)
        >>> mean, var = MomentTable(grid, 5.0, theta_bins=90).moments(torch.tensor([[0.55, 1.05, 0.0]]),
        ...                                                         torch.tensor([0.0]))
        >>> round(float(mean), 3), round(float(var.sqrt()), 3)
        (0.95, 0.05)
        >>> exact = MomentTable(grid, 5.0, sigma_x=(0.0, 0.0, 0.0), theta_bins=8)
        >>> mean, var = exact.moments(torch.tensor([[0.575, 1.05, 0.0]]), torch.tensor([0.0]))
        >>> round(float(mean), 3), float(var)
        (0.925, 0.0)
    """

    def __init__(self, grid: OccupancyGrid, range_max: float, sigma_x: Sequence[float] = (0.05, 0.05, 0.02),
                 theta_bins: int = 360, unknown_is_occupied: bool = False, region: str = "auto",
                 cache_dir: Optional[str | os.PathLike] = None, supersample: int = 1, theta_supersample: int = 1,
                 interpolate: bool = True, offset_correction: bool = False, truncate: float = 4.0,
                 fallback_samples: int = 64, seed: int = 0, build_chunk: int = 1 << 21) -> None:
        try:
            top = float(range_max)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"range_max must be a positive finite number, got {range_max!r}") from exc
        if not (math.isfinite(top) and top > 0):
            raise ValueError(f"range_max must be a positive finite number, got {range_max}")
        try:
            sig = [float(v) for v in sigma_x]
        except TypeError as exc:
            raise ValueError(f"sigma_x must be three non-negative numbers, got {sigma_x}") from exc
        if len(sig) != 3 or not all(math.isfinite(v) and v >= 0 for v in sig):
            raise ValueError(f"sigma_x must be three finite non-negative numbers (sx, sy, stheta), got {sigma_x}")
        if int(theta_bins) != theta_bins or theta_bins < 1:
            raise ValueError(f"theta_bins must be an integer >= 1, got {theta_bins}")
        for name, v in (("supersample", supersample), ("theta_supersample", theta_supersample)):
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v}")
        if region not in ("auto", "all", "free"):
            raise ValueError(f"region must be 'auto', 'all' or 'free', got {region!r}")
        if not (math.isfinite(truncate) and truncate > 0):
            raise ValueError(f"truncate must be positive, got {truncate}")
        if int(fallback_samples) != fallback_samples or fallback_samples < 2:
            raise ValueError(f"fallback_samples must be an integer >= 2, got {fallback_samples}")
        yaw = float(grid.origin[2])
        if sig[0] != sig[1] and yaw != 0.0:
            raise ValueError(f"sigma_x with sx != sy ({sig[0]} != {sig[1]}) needs a map without origin yaw "
                             f"(the position blur is done in the grid frame); this map has yaw {yaw}")
        if region == "auto":
            region = "free" if float(grid.unknown.float().mean()) > 0.5 else "all"
        self.grid = grid
        self.range_max = float(range_max)
        self.sigma_x = tuple(sig)
        self.theta_bins = int(theta_bins)
        self.unknown_is_occupied = bool(unknown_is_occupied)
        self.region = region
        self.supersample = int(supersample)
        self.theta_supersample = int(theta_supersample)
        if interpolate and offset_correction:
            raise ValueError("offset_correction applies to the nearest-cell lookup only (interpolate=False)")
        self.interpolate = bool(interpolate)
        self.offset_correction = bool(offset_correction)
        self.truncate = float(truncate)
        self.fallback_samples = int(fallback_samples)
        self.seed = int(seed)
        self.build_chunk = int(build_chunk)
        self.builder = MarchingCaster(grid, range_max, unknown_is_occupied)
        # decode scale rounded up in float32, as the LUT: range_max decodes to >= range_max and
        # the clamp returns exactly range_max
        self.scale = float(np.nextafter(np.float32(self.range_max / _QMAX), np.float32(np.inf)))
        self.build_seconds = 0.0
        self.from_cache = False
        table, cell_row = self._load_or_build(cache_dir)
        self._table_cpu = table          # (rows, T, 2) int16: mean, std
        self._cell_row_cpu = cell_row    # ((H + 2) * (W + 2),) int32; 0: zeros, -1: fallback
        self._dev: dict[torch.device, tuple[Tensor, Tensor, Tensor]] = {}
        gen = torch.Generator().manual_seed(self.seed)
        self._fallback_offsets = torch.randn(self.fallback_samples, 3, generator=gen, dtype=torch.float64)

    # ------------------------------------------------------------------ properties
    @property
    def num_rows(self) -> int:
        return int(self._table_cpu.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes held by the table and the cell index."""
        return self._table_cpu.numel() * 2 + self._cell_row_cpu.numel() * 4

    @property
    def table(self) -> Tensor:
        """``(rows, T, 2)`` int16: mean and std in units of ``scale`` (row 0: zeros)."""
        return self._table_cpu

    @property
    def cell_row(self) -> Tensor:
        """``(H, W)`` int32: each cell's row (0: all zeros, -1: not covered, Monte-Carlo)."""
        h, w = self.grid.shape
        return self._cell_row_cpu.reshape(h + 2, w + 2)[1:-1, 1:-1]

    def _obstacles_np(self) -> np.ndarray:
        occ = self.grid.occupied
        if self.unknown_is_occupied:
            occ = occ | self.grid.unknown
        return occ.cpu().numpy()

    def _halo(self) -> tuple[int, int, int, int, int, int]:
        """``(hx, hy, kx, ky, ht, kt)``: half-widths in cells / bins and lattice subdivisions."""
        sx, sy, st = self.sigma_x
        res = self.grid.resolution
        bin_w = 2 * math.pi / self.theta_bins
        hx = int(math.ceil(self.truncate * sx / res - 1e-9)) if sx > 0 else 0
        hy = int(math.ceil(self.truncate * sy / res - 1e-9)) if sy > 0 else 0
        ht = int(math.ceil(self.truncate * st / bin_w - 1e-9)) if st > 0 else 0
        kx = self.supersample if sx > 0 else 1
        ky = self.supersample if sy > 0 else 1
        kt = self.theta_supersample if st > 0 else 1
        return hx, hy, kx, ky, ht, kt

    # ------------------------------------------------------------------ cache
    def _cache_key(self) -> str:
        h = hashlib.sha256()
        h.update(self.grid.states.cpu().numpy().tobytes())
        h.update(repr((_VERSION, self.grid.shape, self.grid.resolution, self.range_max, self.sigma_x,
                       self.theta_bins, self.region, self.unknown_is_occupied, self.supersample,
                       self.theta_supersample, self.truncate)).encode())
        return h.hexdigest()[:24]

    def _load_or_build(self, cache_dir):
        path = None
        h, w = self.grid.shape
        if cache_dir is not None:
            path = Path(cache_dir) / f"moments_{self._cache_key()}.pt"
            if path.exists():
                try:
                    data = torch.load(path, map_location="cpu", weights_only=True)
                    table, cell_row = data["table"], data["cell_row"]
                    ok = (table.dtype == torch.int16 and table.dim() == 3 and table.shape[1] == self.theta_bins
                          and table.shape[2] == 2 and cell_row.dtype == torch.int32
                          and cell_row.numel() == (h + 2) * (w + 2)
                          and int(cell_row.max()) < table.shape[0])
                    if ok:
                        self.build_seconds = float(data["build_seconds"])
                        self.from_cache = True
                        return table, cell_row
                except Exception:  # a corrupt cache file is rebuilt
                    pass
        start = time.perf_counter()
        table, cell_row = self._build()
        self.build_seconds = time.perf_counter() - start
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            torch.save({"table": table, "cell_row": cell_row, "build_seconds": self.build_seconds}, tmp)
            os.replace(tmp, path)
        return table, cell_row

    # ------------------------------------------------------------------ build
    def _build(self) -> tuple[Tensor, Tensor]:
        h, w = self.grid.shape
        res = self.grid.resolution
        t_bins = self.theta_bins
        hx, hy, kx, ky, ht, kt = self._halo()
        obst = self._obstacles_np()
        region = ~obst if self.region == "all" else self.grid.free.cpu().numpy() & ~obst
        # padded frame: the map plus the halo on each side (off the map: free)
        hp, wp = h + 2 * hy, w + 2 * hx
        obst_p = np.zeros((hp, wp), dtype=bool)
        obst_p[hy:hy + h, hx:hx + w] = obst
        near = _dilate(~obst_p, hy, hx)[hy:hy + h, hx:hx + w]   # halo holds a non-obstacle point
        stored = region | (obst & near)
        stored_p = np.zeros((hp, wp), dtype=bool)
        stored_p[hy:hy + h, hx:hx + w] = stored
        castable = _dilate(stored_p, hy, hx) & ~obst_p
        # rows: 0 = zeros (obstacles with an all-obstacle halo), 1.. = stored cells in raster order
        n_rows = int(stored.sum()) + 1
        index = np.where(stored, 0, np.where(obst, 0, -1)).astype(np.int64)
        index[stored] = np.arange(1, n_rows)
        padded = np.full((h + 2, w + 2), -1, dtype=np.int32)
        padded[1:-1, 1:-1] = index
        stored_flat = torch.from_numpy(np.flatnonzero(stored))
        table = torch.zeros(n_rows, t_bins, 2, dtype=torch.int16)
        if n_rows == 1:
            return table, torch.from_numpy(padded.reshape(-1))
        # lattice points to cast from: k x k per castable (padded) cell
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
        wx = _lattice_weights(self.sigma_x[0] / res, hx, kx).tolist()
        wy = _lattice_weights(self.sigma_x[1] / res, hy, ky).tolist()
        wt = _lattice_weights(self.sigma_x[2] / (2 * math.pi / t_bins), ht, kt)
        sub_off = (np.arange(kt) + 0.5) / kt - 0.5

        def blur(r: Tensor) -> tuple[Tensor, Tensor]:
            """Spatially blurred ``E[R], E[R^2]`` at the stored cells ``(rows - 1,)`` float64
            from the ranges ``r (n_pts,)`` of one heading."""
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

        # heading bins in the order the sliding window first needs them; last use of each
        offsets = range(-ht, ht + 1)
        order, seen, last_use = [], set(), [0] * t_bins
        for k in range(t_bins):
            for d in offsets:
                bb = (k + d) % t_bins
                last_use[bb] = k
                if bb not in seen:
                    seen.add(bb)
                    order.append(bb)
        per_batch = max(1, self.build_chunk // max(1, n_pts * kt))
        memo: dict[int, list[tuple[Tensor, Tensor]]] = {}
        pos = 0
        bin_w = 2 * math.pi / t_bins
        inv_scale = 1.0 / self.scale
        for k in range(t_bins):
            need = [(k + d) % t_bins for d in offsets]
            while any(bb not in memo for bb in need):
                batch = order[pos:pos + per_batch]
                pos += len(batch)
                heads = torch.tensor([(bb + o) * bin_w for bb in batch for o in sub_off], dtype=torch.float64)
                heads = heads.float()
                nh = heads.numel()
                r = self.builder.cast_rays(px.repeat(nh), py.repeat(nh), heads.repeat_interleave(n_pts))
                r = r.view(nh, n_pts)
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
            table[1:, k, 0] = torch.round(m1 * inv_scale).clamp_(0, _QMAX).to(torch.int16)
            table[1:, k, 1] = torch.round(std * inv_scale).clamp_(0, _QMAX).to(torch.int16)
            for bb in set(need):
                if last_use[bb] == k:
                    memo.pop(bb, None)
        return table, torch.from_numpy(padded.reshape(-1))

    # ------------------------------------------------------------------ query
    def _on(self, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        if device not in self._dev:
            t_bins = self.theta_bins
            ang = torch.arange(t_bins, dtype=torch.float64) * (2 * math.pi / t_bins)
            dirs = torch.stack([torch.cos(ang), torch.sin(ang)], 1).contiguous()
            self._dev[device] = (self._table_cpu.reshape(-1).to(device), self._cell_row_cpu.to(device),
                                 dirs.to(device))
        return self._dev[device]

    def _check(self, poses: Tensor, angles: Tensor) -> None:
        if not isinstance(poses, Tensor) or poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be a (P, 3) tensor, got {tuple(getattr(poses, 'shape', ()))}")
        if not isinstance(angles, Tensor) or angles.dim() != 1:
            raise ValueError(f"angles must be a (B,) tensor, got {tuple(getattr(angles, 'shape', ()))}")
        if not poses.is_floating_point():
            raise ValueError(f"poses must be floating point, got {poses.dtype}")
        if poses.numel() and not bool(torch.isfinite(poses).all()):
            raise ValueError("poses must be finite (got NaN or infinity)")
        if angles.numel() and not bool(torch.isfinite(angles).all()):
            raise ValueError("angles must be finite (got NaN or infinity)")

    def moments(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and variance ``(P, B)`` of the range for world sensor poses ``(P, 3)`` and beam
        angles ``(B,)`` (relative to the sensor heading), in the dtype of ``poses``, on their
        device: ``mean = E[r]``, ``var = E[r^2] - E[r]^2`` of ``r = min(cast(x_s, angle),
        range_max)``, ``x_s = pose + N(0, diag(sigma_x^2))``, interpolated from the table
        (trilinear, or nearest cell and bin with ``interpolate=False``; module doc) or, for poses
        in a cell without a row, from ``fallback_samples`` Monte-Carlo casts.

        CPU tensors that need no gradient use a fused Numba kernel; CUDA, gradients or
        ``GBPTORCH_NUMBA=0`` use the torch reference :meth:`moments_torch` (the same numbers
        exactly). Raises ``ValueError`` for poses not ``(P, 3)`` floating point, angles not
        ``(B,)``, or non-finite values."""
        self._check(poses, angles)
        if use_numba(poses, angles):
            return self._moments_numba(poses, angles)
        return self._moments_torch(poses, angles)

    def moments_torch(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        """The plain-torch reference of :meth:`moments` (any device; float64 arithmetic)."""
        self._check(poses, angles)
        return self._moments_torch(poses, angles)

    def _moments_torch(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        p, b = poses.shape[0], angles.shape[0]
        dev, dt = poses.device, poses.dtype
        if p == 0 or b == 0:
            return torch.zeros(p, b, dtype=dt, device=dev), torch.zeros(p, b, dtype=dt, device=dev)
        table, cell_row, dirs = self._on(dev)
        h, w = self.grid.shape
        res = self.grid.resolution
        inv = 1.0 / res
        t_bins = self.theta_bins
        kk = t_bins / (2 * math.pi)
        g = self.grid.world_to_grid(poses.to(torch.float64))
        fx = torch.floor(g[:, 0] * inv)
        fy = torch.floor(g[:, 1] * inv)
        cx = fx.clamp(-1.0, float(w)) + 1.0
        cy = fy.clamp(-1.0, float(h)) + 1.0
        rows = cell_row.index_select(0, (cy * float(w + 2) + cx).to(torch.int64)).to(torch.int64)   # (P,)
        u = g[:, 2] * kk
        v = angles.to(device=dev, dtype=torch.float64) * kk
        bf = u[:, None] + v[None, :]                                                                 # (P, B)
        top = self.range_max
        if not self.interpolate:
            k = torch.remainder(torch.floor(bf + 0.5).to(torch.int64), t_bins)
            idx = (rows.clamp(min=0)[:, None] * t_bins + k) * 2
            mean = (table[idx].to(torch.float64) * self.scale).clamp_(max=top)
            std = table[idx + 1].to(torch.float64) * self.scale
            if self.offset_correction:
                ox = g[:, 0] - (fx + 0.5) * res
                oy = g[:, 1] - (fy + 0.5) * res
                d = dirs[k]
                along = ox[:, None] * d[..., 0] + oy[:, None] * d[..., 1]
                corrected = (mean - along).clamp_(0.0, top)
                mean = torch.where(mean < top, corrected, mean)
            var = std * std
        else:
            # bilinear over the 4 cell centres around the point (uncovered ones dropped, weights
            # renormalised), linear over the 2 bins around the heading
            pu = g[:, 0] * inv - 0.5
            pv = g[:, 1] * inv - 0.5
            c0 = torch.floor(pu)
            r0 = torch.floor(pv)
            fu = pu - c0
            fv = pv - r0
            c0 = c0.clamp(-1.0, float(w)) + 1.0
            r0 = r0.clamp(-1.0, float(h)) + 1.0
            lo = torch.floor(bf)
            ft = bf - lo
            k0 = torch.remainder(lo.to(torch.int64), t_bins)
            k1 = torch.remainder(k0 + 1, t_bins)
            wk = (1.0 - ft, ft)
            mean = torch.zeros(p, b, dtype=torch.float64, device=dev)
            var = torch.zeros(p, b, dtype=torch.float64, device=dev)
            total = torch.zeros(p, dtype=torch.float64, device=dev)
            for dr in (0, 1):
                for dc in (0, 1):
                    wc = (fu if dc else 1.0 - fu) * (fv if dr else 1.0 - fv)
                    flat = ((r0 + float(dr)).clamp(max=float(h + 1)) * float(w + 2)
                            + (c0 + float(dc)).clamp(max=float(w + 1))).to(torch.int64)
                    nrow = cell_row.index_select(0, flat).to(torch.int64)
                    wc = torch.where(nrow >= 0, wc, torch.zeros_like(wc))
                    total = total + wc
                    base = nrow.clamp(min=0)[:, None] * t_bins
                    for kq, wq in zip((k0, k1), wk):
                        idx = (base + kq) * 2
                        m = (table[idx].to(torch.float64) * self.scale).clamp_(max=top)
                        sd = table[idx + 1].to(torch.float64) * self.scale
                        wgt = wc[:, None] * wq
                        mean = mean + wgt * m
                        var = var + wgt * (sd * sd)
            total = torch.where(total > 0, total, torch.ones_like(total))
            mean = (mean / total[:, None]).clamp_(max=top)
            var = var / total[:, None]
        mean, var = mean.to(dt), var.to(dt)
        miss = torch.nonzero(rows < 0).squeeze(1)
        if miss.numel():
            mm, vv = self._fallback(poses[miss], angles)
            mean[miss], var[miss] = mm, vv
        return mean, var

    def _moments_numba(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        p, b = poses.shape[0], angles.shape[0]
        dt = poses.dtype
        if p == 0 or b == 0:
            return torch.zeros(p, b, dtype=dt), torch.zeros(p, b, dtype=dt)
        table, cell_row, dirs = self._on(poses.device)
        h, w = self.grid.shape
        g = self.grid.world_to_grid(poses.to(torch.float64)).contiguous()
        mean = torch.empty(p, b, dtype=dt)
        var = torch.empty(p, b, dtype=dt)
        rows = torch.empty(p, dtype=torch.int64)
        args = (g.numpy(), angles.to(torch.float64).contiguous().numpy(), table.numpy(), cell_row.numpy(),
                h, w, self.grid.resolution, self.theta_bins, self.scale, self.range_max)
        n_torch = torch.get_num_threads()
        sync_threads()
        try:
            if self.interpolate:
                _interp_kernel(*args, mean.numpy(), var.numpy(), rows.numpy())
            else:
                _nearest_kernel(*args, dirs.numpy(), self.offset_correction, mean.numpy(), var.numpy(), rows.numpy())
        finally:
            # Numba's OpenMP launch resets the OpenMP thread count that torch reads as its own
            # (measured: torch.get_num_threads() 1 -> 2 after a parallel kernel, and torch's next
            # ops ran on 2 threads); put torch's back
            if torch.get_num_threads() != n_torch:
                torch.set_num_threads(n_torch)
        miss = torch.nonzero(rows < 0).squeeze(1)
        if miss.numel():
            mm, vv = self._fallback(poses[miss], angles)
            mean[miss], var[miss] = mm, vv
        return mean, var

    def _fallback(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        """Monte-Carlo moments ``(M, B)`` for world sensor poses ``(M, 3)``: ``K`` casts at
        ``pose + e_s * sigma_x`` with fixed seeded ``e_s ~ N(0, I)`` (builder caster), sample
        mean and unbiased sample variance."""
        m, b = poses.shape[0], angles.shape[0]
        kk = self.fallback_samples
        e = self._fallback_offsets.to(poses.device) * torch.tensor(self.sigma_x, dtype=torch.float64,
                                                                   device=poses.device)
        xs = (poses.to(torch.float64)[:, None, :] + e[None]).reshape(m * kk, 3)
        r = self.builder.cast(xs, angles.to(device=poses.device, dtype=torch.float64))
        r = r.to(torch.float64).clamp(max=self.range_max).reshape(m, kk, b)
        mean = r.mean(dim=1)
        var = r.var(dim=1, unbiased=True)
        return mean.to(poses.dtype), var.to(poses.dtype)


# The kernels repeat the arithmetic of MomentTable.moments_torch operation by operation in
# float64, without fast-math (no FMA contraction), so the two paths give identical numbers.

@njit(parallel=True, cache=True)
def _nearest_kernel(g, angles, table, cell_row, h, w, res, t_bins, scale, range_max, dirs, offset_correction,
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
def _interp_kernel(g, angles, table, cell_row, h, w, res, t_bins, scale, range_max,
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
