"""The "giant lookup table": ranges precomputed for every (cell, heading bin).

Convention:
    As the other casters (grid-frame rays, range to the first obstacle cell's boundary, clamped
    to ``max_range``, off-map space free, 0 from inside an obstacle). A query returns the range
    stored for the *centre* of the cell that contains the ray's start (of its ``stride x stride``
    block when downsampled) and the heading bin nearest to the ray's heading: bin ``k`` is
    centred on ``k * 2 pi / theta_bins`` (grid frame). Rays that start off the map, or in a cell
    the table does not cover (``region="free"``: unknown cells), are cast by the builder caster
    (:class:`~gbptorch.raycast.marching.MarchingCaster`, exact) instead, so every query has an
    answer.

Storage: ``int16`` ranges in units of ``max_range / 32767`` (0.31 mm for 10 m: negligible next to
the discretisation), one row of ``theta_bins`` per stored cell; obstacle cells share one row of
zeros. A per-cell ``int32`` index maps each cell to its row. Memory = ``rows * theta_bins * 2 +
H * W * 4`` bytes: the 20 m x 14 m office at 5 cm with 108 bins is 93 k rows -> 20 MB + 0.45 MB.

Build: ``rows * theta_bins`` rays from the cell centres with the marching caster (exact), in
chunks of ``build_chunk`` rays: 10 M rays for the office map (20 m x 14 m, 5 cm, 108 bins),
measured 2.7 s on one CPU thread (the benchmark reports it per map; on an oversubscribed machine
two threads can be far slower than one). Optionally cached on disk (``cache_dir``), keyed on a
hash of the map's cells, resolution, ``max_range`` and every table parameter.

Discretisation error vs the exact caster (random free-space rays, office map at 5 cm, 10 m,
108 bins, measured): median 1.9 cm, p90 9 cm, p99 2.2 m. The start moves by up to half a cell
diagonal (1.8 cm) and the heading by up to half a bin (1.67 deg), so typical errors are a few cm,
growing with range and obliquity, and rays that graze an obstacle's edge from the cell centre but
not from the true start (or vice versa) are off by metres: that is the p99, heavier on maps with
many one-cell posts (cluttered(): p90 ~2 m). Options, measured on the same rays:

==========================  ==========  ======  =====  =========================
variant                     median (m)  p90     p99    speed (1 thread, random)
==========================  ==========  ======  =====  =========================
nearest (default)           0.019       0.090   2.23   ~42 M rays/s
interpolate=True            0.018       0.174   1.75   ~15 M rays/s
offset_correction=True      0.010       0.087   2.23   ~19 M rays/s
both                        0.0065      0.174   1.75   ~12 M rays/s
==========================  ==========  ======  =====  =========================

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

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.raycast.marching import MarchingCaster

__all__ = ["LookupTableCaster"]

_QMAX = 32767
_VERSION = 1


class LookupTableCaster(RayCaster):
    """Ray casting by table lookup: ``(cell, heading bin) -> range``.

    Args:
        grid: the occupancy grid.
        max_range: maximum range (m).
        unknown_is_occupied: unknown cells stop rays (default: free).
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
        >>> lut = LookupTableCaster(OccupancyGrid.from_occupancy(occ, 0.1), max_range=5.0)
        >>> round(float(lut.cast_rays(torch.tensor([0.55]), torch.tensor([1.05]), torch.tensor([0.0]))), 3)
        0.95
    """

    def __init__(self, grid: OccupancyGrid, max_range: float, unknown_is_occupied: bool = False,
                 theta_bins: int = 108, stride: int = 1, region: str = "auto", interpolate: bool = False,
                 offset_correction: bool = False, cache_dir: Optional[str | os.PathLike] = None,
                 build_chunk: int = 1 << 21) -> None:
        super().__init__(grid, max_range, unknown_is_occupied)
        if theta_bins < 1:
            raise ValueError(f"theta_bins must be >= 1, got {theta_bins}")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if region not in ("auto", "all", "free"):
            raise ValueError(f"region must be 'auto', 'all' or 'free', got {region!r}")
        if region == "auto":
            region = "free" if float(grid.unknown.float().mean()) > 0.5 else "all"
        self.theta_bins = int(theta_bins)
        self.stride = int(stride)
        self.region = region
        self.interpolate = bool(interpolate)
        self.offset_correction = bool(offset_correction)
        self.build_chunk = int(build_chunk)
        self.builder = MarchingCaster(grid, max_range, unknown_is_occupied)
        # decode scale rounded up in float32, so the stored max range decodes to >= max_range and
        # the final clamp returns exactly max_range (models test ``r >= max_range``)
        self.scale = float(np.nextafter(np.float32(self.max_range / _QMAX), np.float32(np.inf)))
        self.build_seconds = 0.0
        self.from_cache = False
        table, cell_row, centres = self._load_or_build(cache_dir)
        self._table_cpu = table            # (rows * T,) int16, row-major
        self._cell_row_cpu = cell_row      # ((H + 2) * (W + 2),) int32, -1: fall back to the builder
        self._centres_cpu = centres        # (rows, 2) float32 grid-frame metres of each row's sample
        self._dev: dict[torch.device, tuple[Tensor, Tensor, Tensor, Tensor]] = {}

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
        h.update(repr((_VERSION, self.grid.shape, self.grid.resolution, self.max_range, self.unknown_is_occupied,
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
            q = torch.round(r * (_QMAX / self.max_range)).clamp_(0, _QMAX).to(torch.int16)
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
            r = torch.lerp(q0, q1, frac).mul_(self.scale).clamp_(max=self.max_range)
            k = torch.where(frac < 0.5, k0, k1)
        else:
            k = torch.remainder(torch.floor(bins_f + 0.5), t_bins).to(torch.int64)
            idx = (base + k).reshape(-1)
            r = torch.index_select(table, 0, idx).reshape(k.shape).to(torch.float32)
            r = r.mul_(self.scale).clamp_(max=self.max_range)
        if self.offset_correction:
            c = centres[rows]
            d = dirs[k]
            along = (x - c[..., 0]) * d[..., 0] + (y - c[..., 1]) * d[..., 1]
            corrected = (r - along).clamp_(min=0.0)
            # max-range readings and starts in obstacles (row 0) stay as they are
            r = torch.where((r < self.max_range) & (rows > 0), corrected.clamp_(max=self.max_range), r)
        return r

    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """Ranges (m) ``(N,)`` for grid-frame rays ``x, y, theta (N,)``."""
        shape = x.shape
        x, y, theta = (v.reshape(-1).to(torch.float32) for v in (x, y, theta))
        if x.numel() == 0:
            return torch.empty(0, dtype=torch.float32, device=x.device).reshape(shape)
        _, cell_row, _, _ = self._on(x.device)
        rows = self._rows(x, y, cell_row)
        bins_f = theta * (self.theta_bins / (2 * math.pi))
        missing = int(rows.min()) < 0
        if not missing:
            return self._lookup(rows, bins_f, x, y).reshape(shape)
        covered = rows >= 0
        r = self._lookup(rows.clamp(min=0), bins_f, x, y)
        miss = torch.nonzero(~covered).squeeze(1)
        r[miss] = self.builder.cast_rays(x[miss], y[miss], theta[miss])
        return r.reshape(shape)

    def cast(self, poses: Tensor, angles: Tensor) -> Tensor:
        """Ranges ``(P, B)`` for world sensor poses ``(P, 3)`` and beam angles ``(B,)``.

        The poses x beams fast path: the world->grid transform, the cell and the table row are
        computed once per pose and the bin offset once per beam; per ray it is one add, a
        rounding, one gather and a scale.
        """
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        if angles.dim() != 1:
            raise ValueError(f"angles must be (B,), got {tuple(angles.shape)}")
        p, b = poses.shape[0], angles.shape[0]
        if p == 0 or b == 0:
            return torch.zeros(p, b, dtype=poses.dtype, device=poses.device)
        g = self.grid.world_to_grid(poses.to(torch.float32))
        _, cell_row, _, _ = self._on(poses.device)
        rows = self._rows(g[:, 0], g[:, 1], cell_row)
        k = self.theta_bins / (2 * math.pi)
        # pose bins in [0, T), beam offsets in [0, T): the sum is in [0, 2T)
        pose_bins = torch.remainder(g[:, 2] * k, float(self.theta_bins))
        beam_bins = torch.remainder(angles.to(device=poses.device, dtype=torch.float32) * k, float(self.theta_bins))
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
        th = g[miss, 2:3] + angles.to(g)[None, :]
        r[miss] = self.builder.cast_rays(g[miss, 0:1].expand(-1, b).reshape(-1), g[miss, 1:2].expand(-1, b).reshape(-1),
                                         th.reshape(-1)).reshape(-1, b)
        return r.to(poses.dtype)
