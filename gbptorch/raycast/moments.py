"""The moment table: mean and variance of the cast range under Gaussian pose noise, per (cell, heading bin).

What it is for:
    The GBP measurement model (design §4.5) builds the local GP of a pose ``x`` from the ranges
    cast at ``x_s ~ N(x, diag(sigma_x^2))``, but all it uses of them is, per beam, the *mean* and
    the *variance* of the range under that pose noise. This table precomputes those two moments
    once per map, so one lookup replaces the casts.

Convention:
    ``moments(poses (P, 3), angles (B,)) -> mean (P, B), var (P, B)``: world *sensor* poses and
    beam angles relative to the sensor heading, as :meth:`RayCaster.cast`; the moments are those
    of ``r = min(cast(x_s, angle), range_max)`` with ``x_s = pose + N(0, diag(sx^2, sy^2,
    stheta^2))`` (world frame), with the casters' semantics (:mod:`gbptorch.raycast.base`: range
    to the first obstacle cell's boundary, off-map space free, unknown cells free unless
    ``unknown_is_occupied``, and 0 for a sample that lands inside an obstacle). The table holds
    the moments at the centres of a *lattice* of square cells of side ``cell_size`` over the map
    (grid frame; default: the map's resolution, or ``min(sx, sy)`` when that is coarser: the blur
    is smooth on that scale, so a finer map does not make the table larger) and at every heading
    bin ``k`` (centred on ``k 2 pi / T``, grid frame). A query (default, ``interpolate=True``)
    interpolates them trilinearly: bilinearly over the 4 lattice centres around the sensor and
    linearly over the 2 bins around the beam's grid-frame heading ``theta + angle`` (neighbours
    without a row are dropped and the weights renormalised); ``interpolate=False`` returns the
    entry of the lattice cell that holds the sensor and of the nearest bin. Poses whose own cell
    has no row (off the map, or unknown cells with ``region="free"``) get the sigma-point
    moments of the exact caster (the unscented transform of the pose noise, ``2 n`` casts per
    beam for the ``n`` noisy pose dimensions; deterministic), counted in :attr:`fallback_poses`
    and logged once.

Build (:mod:`gbptorch.raycast.moment_build` has the math): Gaussian blurs of the exact range and
its square by quadrature on the lattice, cast with the marching caster of the full-resolution
map. Rows: every non-obstacle lattice cell (``region="all"``) or every known-free one
(``"free"``; ``"auto"``: ``"free"`` when more than half the map is unknown, as the LUT), plus the
obstacle cells whose blur halo reaches a non-obstacle point. The build is logged with its size
before it starts and shows a progress bar (``progress=True``); a table above ``max_bytes`` is
refused with an error that names the settings that shrink it.

Storage: ``int16`` mean and standard deviation in units of ``range_max / 32767`` (0.31 mm at
10 m), interleaved ``(rows, T, 2)`` so an entry is one 4-byte read; a per-lattice-cell ``int32``
index (with a one-cell border of -1) maps each cell to its row. Memory = ``rows * T * 4 +
(H + 2) (W + 2) * 4`` bytes. Optionally cached on disk (``cache_dir``), keyed on a hash of the
map's cells, its resolution, ``range_max``, ``sigma_x`` and every table parameter, written
atomically; a corrupt or mismatched cache file is rebuilt. ``benchmarks/moments.py`` measures the
accuracy against 2,048-sample Monte Carlo, the memory and the build time of each variant.

The fused Numba query kernels (:mod:`gbptorch.raycast.moment_kernels`) repeat the torch
arithmetic operation by operation in float64 without fast-math, so both paths give identical
numbers (tested).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from gbptorch._jit import sync_threads, use_numba
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.raycast.marching import MarchingCaster
from gbptorch.raycast.moment_build import build_table, plan_rows
from gbptorch.validation import integer, number

__all__ = ["MomentTable"]

_LOG = logging.getLogger("gbptorch")
_QMAX = 32767
_VERSION = 2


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
        cell_size: the lattice spacing (m); default ``max(resolution, min(sx, sy))``.
        supersample: ``k``: cast from ``k x k`` lattice points per cell for the position
            quadrature (1: the cell centres).
        theta_supersample: ``kt`` headings per bin for the heading quadrature.
        interpolate: trilinear lookup (default) or the nearest cell and bin.
        offset_correction: (``interpolate=False`` only) subtract from the mean the projection of
            the sensor's offset from its cell centre onto the beam direction.
        truncate: the Gaussian kernels are cut at this many standard deviations.
        max_bytes: the largest table built (bytes; default 1 GiB).
        progress: show a progress bar while building.
        build_chunk: rays per caster call while building (2^19: on a 1 cm map of 20 m x 10 m the
            build peaks at about 210 MB of extra memory, 2^21 at 410 MB, in the same time).

    Attributes: ``build_seconds`` (of the build, also when loaded from the cache), ``from_cache``,
    ``nbytes`` (table + index), ``num_rows``, ``region`` (resolved), ``cell_size``,
    ``lattice_shape``, ``fallback_poses`` (queries answered by the sigma-point fallback).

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
                 cache_dir: Optional[str | os.PathLike] = None, cell_size: Optional[float] = None,
                 supersample: int = 1, theta_supersample: int = 1, interpolate: bool = True,
                 offset_correction: bool = False, truncate: float = 4.0, max_bytes: int = 1 << 30,
                 progress: bool = False, build_chunk: int = 1 << 19) -> None:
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
        yaw = float(grid.origin[2])
        if sig[0] != sig[1] and yaw != 0.0:
            raise ValueError(f"sigma_x with sx != sy ({sig[0]} != {sig[1]}) needs a map without origin yaw "
                             f"(the position blur is done in the grid frame); this map has yaw {yaw}")
        if region == "auto":
            region = "free" if float(grid.unknown.float().mean()) > 0.5 else "all"
        if interpolate and offset_correction:
            raise ValueError("offset_correction applies to the nearest-cell lookup only (interpolate=False)")
        self.grid = grid
        self.range_max = float(range_max)
        self.sigma_x = tuple(sig)
        self.theta_bins = int(theta_bins)
        self.unknown_is_occupied = bool(unknown_is_occupied)
        self.region = region
        noise = min(sig[0], sig[1])
        self.cell_size = (number(cell_size, "cell_size (m)", low=0.0, low_open=True) if cell_size is not None
                          else max(grid.resolution, noise))
        if self.cell_size < grid.resolution * (1 - 1e-9):
            raise ValueError(f"cell_size {self.cell_size} m is finer than the map ({grid.resolution} m)")
        hgt, wid = grid.shape
        self.lattice_shape = (int(math.ceil(hgt * grid.resolution / self.cell_size - 1e-9)),
                              int(math.ceil(wid * grid.resolution / self.cell_size - 1e-9)))
        self.supersample = int(supersample)
        self.theta_supersample = int(theta_supersample)
        self.interpolate = bool(interpolate)
        self.offset_correction = bool(offset_correction)
        self.truncate = float(truncate)
        self.max_bytes = integer(max_bytes, "max_bytes", low=1)
        self.progress = bool(progress)
        self.build_chunk = int(build_chunk)
        self.builder = MarchingCaster(grid, range_max, unknown_is_occupied)
        # decode scale rounded up in float32, as the LUT: range_max decodes to >= range_max and
        # the clamp returns exactly range_max
        self.scale = float(np.nextafter(np.float32(self.range_max / _QMAX), np.float32(np.inf)))
        self.build_seconds = 0.0
        self.from_cache = False
        self.fallback_poses = 0
        self._warned = False
        table, cell_row = self._load_or_build(cache_dir)
        self._table_cpu = table          # (rows, T, 2) int16: mean, std
        self._cell_row_cpu = cell_row    # ((H + 2) * (W + 2),) int32; 0: zeros, -1: fallback
        self._dev: dict[torch.device, tuple[Tensor, Tensor, Tensor]] = {}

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
        """``(H, W)`` int32 over the lattice: each cell's row (0: all zeros, -1: fallback)."""
        h, w = self.lattice_shape
        return self._cell_row_cpu.reshape(h + 2, w + 2)[1:-1, 1:-1]

    def lattice_states(self) -> np.ndarray:
        """``(H, W)`` the map's state at each lattice cell's centre (off the map: unknown)."""
        h, w = self.lattice_shape
        cs, res = self.cell_size, self.grid.resolution
        if abs(cs - res) < 1e-12 * res:
            return self.grid.states.cpu().numpy()
        rows = np.floor((np.arange(h) + 0.5) * cs / res).astype(np.int64)
        cols = np.floor((np.arange(w) + 0.5) * cs / res).astype(np.int64)
        gh, gw = self.grid.shape
        states = self.grid.states.cpu().numpy()
        out = np.full((h, w), int(CellState.UNKNOWN), dtype=states.dtype)
        ok_r, ok_c = rows < gh, cols < gw
        out[np.ix_(ok_r, ok_c)] = states[np.ix_(rows[ok_r], cols[ok_c])]
        return out

    def _masks(self) -> tuple[np.ndarray, np.ndarray]:
        """``(obstacles, region)`` over the lattice."""
        st = self.lattice_states()
        obst = st == int(CellState.OCCUPIED)
        if self.unknown_is_occupied:
            obst = obst | (st == int(CellState.UNKNOWN))
        region = ~obst if self.region == "all" else (st == int(CellState.FREE)) & ~obst
        return obst, region

    def _halo(self) -> tuple[int, int, int, int, int, int]:
        """``(hx, hy, kx, ky, ht, kt)``: half-widths in lattice cells / bins and subdivisions."""
        sx, sy, st = self.sigma_x
        res = self.cell_size
        bin_w = 2 * math.pi / self.theta_bins
        hx = int(math.ceil(self.truncate * sx / res - 1e-9)) if sx > 0 else 0
        hy = int(math.ceil(self.truncate * sy / res - 1e-9)) if sy > 0 else 0
        ht = int(math.ceil(self.truncate * st / bin_w - 1e-9)) if st > 0 else 0
        kx = self.supersample if sx > 0 else 1
        ky = self.supersample if sy > 0 else 1
        kt = self.theta_supersample if st > 0 else 1
        return hx, hy, kx, ky, ht, kt

    # ------------------------------------------------------------------ cache and build
    def _cache_key(self) -> str:
        h = hashlib.sha256()
        h.update(self.grid.states.cpu().numpy().tobytes())
        h.update(repr((_VERSION, self.grid.shape, self.grid.resolution, self.range_max, self.sigma_x,
                       self.theta_bins, self.region, self.unknown_is_occupied, self.cell_size, self.supersample,
                       self.theta_supersample, self.truncate)).encode())
        return h.hexdigest()[:24]

    def _load_or_build(self, cache_dir):
        path = None
        h, w = self.lattice_shape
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
                except Exception:  # noqa: BLE001 - a corrupt cache file of any kind is rebuilt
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

    def _build(self) -> tuple[Tensor, Tensor]:
        hx, hy, kx, ky, ht, kt = halo = self._halo()
        obst, region = self._masks()
        stored, padded, n_rows = plan_rows(obst, region, hy, hx)
        h, w = self.lattice_shape
        nbytes = n_rows * self.theta_bins * 4 + (h + 2) * (w + 2) * 4
        if nbytes > self.max_bytes:
            raise ValueError(
                f"MomentTable: {n_rows} rows x {self.theta_bins} heading bins need {nbytes / 1e6:.0f} MB, above "
                f"max_bytes = {self.max_bytes / 1e6:.0f} MB; use a coarser cell_size (now {self.cell_size} m), fewer "
                f"theta_bins, region='free', or raise max_bytes")
        _LOG.info("building the GBP moment table of %s: %d x %d lattice cells of %.3g m, %d rows x %d heading bins "
                  "(%.0f MB), sigma_x %s", self.grid.name, h, w, self.cell_size, n_rows, self.theta_bins,
                  nbytes / 1e6, list(self.sigma_x))
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=self.theta_bins, desc=f"GBP moment table ({nbytes / 1e6:.0f} MB)", unit="bin",
                       leave=False, disable=None)
        try:
            table = build_table(self.builder.cast_rays, obst, stored, n_rows, self.cell_size, self.sigma_x,
                                self.theta_bins, halo, self.scale, self.build_chunk,
                                progress=bar.update if bar is not None else None)
        finally:
            if bar is not None:
                bar.close()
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
        in a cell without a row, the sigma-point moments of the exact caster.

        CPU tensors that need no gradient use a fused Numba kernel; CUDA, gradients or
        ``GBPTORCH_NUMBA=0`` use the torch reference :meth:`moments_torch` (the same numbers
        exactly). Raises ``ValueError`` for poses not ``(P, 3)`` floating point, angles not
        ``(B,)``, or non-finite values."""
        self._check(poses, angles)
        if use_numba(poses, angles) and sys.byteorder == "little":  # the kernel reads int16 pairs as int32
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
        h, w = self.lattice_shape
        res = self.cell_size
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
        return self._fill_fallback(poses, angles, mean, var, rows)

    def _moments_numba(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        from gbptorch.raycast.moment_kernels import interp_kernel, nearest_kernel

        p, b = poses.shape[0], angles.shape[0]
        dt = poses.dtype
        if p == 0 or b == 0:
            return torch.zeros(p, b, dtype=dt), torch.zeros(p, b, dtype=dt)
        table, cell_row, dirs = self._on(poses.device)
        h, w = self.lattice_shape
        g = self.grid.world_to_grid(poses.to(torch.float64)).contiguous()
        mean = torch.empty(p, b, dtype=dt)
        var = torch.empty(p, b, dtype=dt)
        rows = torch.empty(p, dtype=torch.int64)
        args = (g.numpy(), angles.to(torch.float64).contiguous().numpy(), table.numpy(), cell_row.numpy(),
                h, w, self.cell_size, self.theta_bins, self.scale, self.range_max)
        if self.interpolate:  # the (mean, std) int16 pairs as one int32 each (little-endian: mean low)
            args = args[:2] + (table.view(torch.int32).numpy(),) + args[3:]
        n_torch = torch.get_num_threads()
        sync_threads()
        try:
            if self.interpolate:
                interp_kernel(*args, mean.numpy(), var.numpy(), rows.numpy())
            else:
                nearest_kernel(*args, dirs.numpy(), self.offset_correction, mean.numpy(), var.numpy(), rows.numpy())
        finally:
            # Numba's OpenMP launch resets the OpenMP thread count that torch reads as its own; put
            # torch's back
            if torch.get_num_threads() != n_torch:
                torch.set_num_threads(n_torch)
        return self._fill_fallback(poses, angles, mean, var, rows)

    def _fill_fallback(self, poses: Tensor, angles: Tensor, mean: Tensor, var: Tensor, rows: Tensor):
        miss = torch.nonzero(rows < 0).squeeze(1)
        if miss.numel():
            self.fallback_poses += int(miss.numel())
            if not self._warned:
                self._warned = True
                _LOG.info("GBP moment table of %s: poses in cells without a row (off the map or unknown) get "
                          "sigma-point moments from the exact caster (counted in fallback_poses)", self.grid.name)
            mm, vv = self.fallback(poses[miss], angles)
            mean[miss], var[miss] = mm, vv
        return mean, var

    def fallback(self, poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        """Sigma-point moments ``(M, B)`` for world sensor poses ``(M, 3)``: the casts of the
        marching caster at ``pose +- sqrt(n) sigma_k e_k`` for the ``n`` pose dimensions with
        ``sigma_k > 0``, each of weight ``1 / (2 n)`` (the pose itself when ``sigma_x = 0``)."""
        dims = [k for k in range(3) if self.sigma_x[k] > 0]
        m, b = poses.shape[0], angles.shape[0]
        if not dims:
            r = self.builder.cast(poses.to(torch.float64), angles.to(device=poses.device, dtype=torch.float64))
            return r.to(poses.dtype).clamp(max=self.range_max), torch.zeros(m, b, dtype=poses.dtype,
                                                                            device=poses.device)
        n = len(dims)
        e = torch.zeros(2 * n, 3, dtype=torch.float64, device=poses.device)
        for i, k in enumerate(dims):
            e[2 * i, k] = math.sqrt(n) * self.sigma_x[k]
            e[2 * i + 1, k] = -math.sqrt(n) * self.sigma_x[k]
        xs = (poses.to(torch.float64)[:, None, :] + e[None]).reshape(m * 2 * n, 3)
        r = self.builder.cast(xs, angles.to(device=poses.device, dtype=torch.float64))
        r = r.to(torch.float64).clamp(max=self.range_max).reshape(m, 2 * n, b)
        mean = r.mean(dim=1)
        var = (r - mean[:, None]).square().mean(dim=1)
        return mean.to(poses.dtype), var.to(poses.dtype)
