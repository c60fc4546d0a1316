"""Occupancy-grid mapping with known poses (Probabilistic Robotics, Thrun, Burgard, Fox 2005,
§9.2, Tables 9.1 and 9.2), batched over beams.

Math:
    Each cell ``m_i`` keeps the log odds ``l_i = log(p(m_i | z_{1:T}, x_{1:T}) / (1 - p))``,
    starting at 0 (prior 0.5). Every beam adds its inverse sensor model (Table 9.2) to the cells
    its ray visits::

        l_i += l_occ    for a hit, in the cells the ray passes through at distances
                        [z - alpha/2, z + alpha/2] (alpha = ``hit_thickness``; alpha = 0: the
                        cell that holds the end point)
        l_i += l_free   for the cells the ray leaves before z - alpha/2 (hits), or enters
                        before ``range_max_used`` (max-range readings)

    and nothing to cells beyond. The sum over beams is Table 9.1's update (with ``l_0 = 0``); the
    order of the beams does not matter, so all rays of a chunk of scans are integrated at once.
    The cells a ray visits come from the exact caster's Amanatides–Woo traversal
    (:func:`gbptorch.raycast.exact.traverse_cells`), so free space is carved exactly: every cell
    the segment from the sensor to the end point crosses, no Bresenham gaps or extra cells.

    States: ``p = 1 - 1 / (1 + exp(l))``; OCCUPIED when ``p > occupied_thresh``, FREE when
    ``p < free_thresh``, else UNKNOWN; cells no beam ever touched are UNKNOWN whatever the
    thresholds. With the defaults (``l_occ = log(0.7 / 0.3)``, ``l_free = -0.2``, thresholds
    0.65 / 0.45) one observation decides a cell, and a cell seen occupied ``k`` times stays
    occupied until more than ``4 k`` beams have passed through it; max-range readings carve
    nothing (``carve_max_range=False``: "no return" comes from glass and dark surfaces as much as
    from open space). Chosen on the shared Intel, ACES and fr079 logs (map from the even scans,
    the odd scans re-cast from their corrected poses, docs/real_data.md "Building maps"): the
    share of hits whose cast runs more than 0.5 m beyond the reading (a wall carved open) is
    2.6 / 11.2 / 2.8 % with these defaults against 12.0 / 21.7 / 13.4 % with the book's
    ``l_free = log(0.4 / 0.6)`` and carving max-range readings (``L_FREE_BOOK``).

Bad input (REP 117, via :class:`~gbptorch.scans.LaserScan`): NaN, ``-inf`` and too-close beams
write nothing; ``+inf`` and ``>= range_max`` readings are max-range readings and only carve free
space, up to ``range_max_used``; hits beyond ``range_max_used`` are treated as max-range readings.

Map frame: unless ``bounds`` is given, the map is axis aligned (origin yaw 0) and spans the poses
and the end points of all hits within ``range_max_used``, plus ``margin`` on each side, with its
origin on a multiple of ``resolution``. Max-range rays are clipped to the map (they do not grow
it). Poses are *sensor* poses in the world; for a robot pose use
:func:`gbptorch.geometry.sensor_to_world` first.

Example:
    Map the synthetic office from a few simulated scans (with a real log:
    :func:`gbptorch.data.carmen.read_carmen` and the laser poses of a corrected log):

    >>> import os, tempfile, torch
    >>> from gbptorch.mapping import build_map
    >>> from gbptorch.maps import office, save_map
    >>> from gbptorch.raycast import make_caster
    >>> from gbptorch.scans import beam_angles
    >>> from gbptorch.sim import ScanSimulator
    >>> gen = torch.Generator().manual_seed(0)
    >>> world = office()
    >>> laser_poses = world.sample_free_poses(8, generator=gen, clearance=0.3)  # (T, 3)
    >>> scans = ScanSimulator(make_caster("exact", world, 10.0)).simulate(laser_poses, beam_angles(91), gen)
    >>> result = build_map(scans, laser_poses, resolution=0.05)
    >>> grid, log_odds = result.grid, result.log_odds
    >>> log_odds.shape == grid.shape, grid.resolution
    (True, 0.05)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     save_map(grid, os.path.join(folder, "office.yaml")).name
    'office.yaml'
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.raycast.exact import traverse_cells
from gbptorch.scans import LaserScan

__all__ = ["MappingResult", "build_map", "map_bounds", "states_from_log_odds", "log_odds_to_probability",
           "L_OCC", "L_FREE", "L_FREE_BOOK"]

#: Default inverse-sensor-model increments of a hit and of a cell passed (module docstring).
L_OCC = math.log(0.7 / 0.3)
L_FREE = -0.2
#: the inverse sensor model's free increment of Probabilistic Robotics' example, ``log(0.4 / 0.6)``
L_FREE_BOOK = math.log(0.4 / 0.6)


class MappingResult(NamedTuple):
    """What :func:`build_map` returns (a named tuple: ``grid, log_odds, observations = result``).

    Attributes:
        grid: the trinary :class:`OccupancyGrid` (row 0 at the bottom).
        log_odds: ``(H, W)`` float32 accumulated log odds (0 where never observed).
        observations: ``(H, W)`` int32, how many beams wrote to each cell.
    """

    grid: OccupancyGrid
    log_odds: Tensor
    observations: Tensor

    @property
    def probability(self) -> Tensor:
        """``(H, W)`` occupancy probabilities ``1 - 1 / (1 + exp(l))`` (0.5 where unobserved)."""
        return log_odds_to_probability(self.log_odds)


def log_odds_to_probability(log_odds: Tensor) -> Tensor:
    """``p = 1 - 1 / (1 + exp(l)) = sigmoid(l)``, elementwise."""
    return torch.sigmoid(log_odds)


def states_from_log_odds(log_odds: Tensor, observations: Optional[Tensor] = None,
                         occupied_thresh: float = 0.65, free_thresh: float = 0.45) -> Tensor:
    """``(H, W)`` uint8 :class:`CellState` values: OCCUPIED where ``p > occupied_thresh``, FREE where
    ``p < free_thresh``, UNKNOWN otherwise and wherever ``observations == 0``."""
    _check_thresholds(occupied_thresh, free_thresh)
    p = log_odds_to_probability(log_odds.to(torch.float64))
    states = torch.full(log_odds.shape, int(CellState.UNKNOWN), dtype=torch.uint8, device=log_odds.device)
    states[p > occupied_thresh] = int(CellState.OCCUPIED)
    states[p < free_thresh] = int(CellState.FREE)
    if observations is not None:
        states[observations == 0] = int(CellState.UNKNOWN)
    return states


def _check_thresholds(occupied_thresh: float, free_thresh: float) -> None:
    if not (0.0 < free_thresh < occupied_thresh < 1.0):
        raise ValueError(f"need 0 < free_thresh < occupied_thresh < 1, got free_thresh={free_thresh}, "
                         f"occupied_thresh={occupied_thresh}")


def _prepare(scan: LaserScan, poses: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Flatten ``scan (T, B)`` / ``(B,)`` and ``poses (T, 3)`` / ``(3,)`` to ``ranges (T, B)``,
    ``valid``, ``is_max`` and ``poses (T, 3)`` float64."""
    if not isinstance(scan, LaserScan):
        raise TypeError(f"scan must be a LaserScan, got {type(scan).__name__}")
    poses = torch.as_tensor(poses)
    ranges = scan.ranges
    if ranges.dim() == 1:
        ranges = ranges[None]
    if poses.dim() == 1:
        poses = poses[None]
    if ranges.dim() != 2:
        raise ValueError(f"scan.ranges must be (T, B) or (B,), got {tuple(scan.ranges.shape)}")
    if poses.dim() != 2 or poses.shape[-1] != 3 or poses.shape[0] != ranges.shape[0]:
        raise ValueError(f"poses must be (T, 3) with T = {ranges.shape[0]} scans (ranges "
                         f"{tuple(scan.ranges.shape)}), got {tuple(poses.shape)}")
    poses = poses.to(device=ranges.device, dtype=torch.float64)
    if not bool(torch.isfinite(poses).all()):
        raise ValueError("poses must be finite")
    valid = ~torch.isnan(ranges) & (ranges >= scan.range_min)
    is_max = valid & (ranges >= scan.range_max)
    return ranges, valid, is_max, poses


def map_bounds(scan: LaserScan, poses: Tensor, range_max_used: Optional[float] = None,
               margin: float = 1.0) -> tuple[float, float, float, float]:
    """``(xmin, xmax, ymin, ymax)`` (m, world) spanning the sensor ``poses (T, 3)`` and the end
    points of every hit shorter than ``range_max_used`` (default ``scan.range_max``), widened
    by ``margin``."""
    ranges, valid, is_max, poses = _prepare(scan, poses)
    cap = scan.range_max if range_max_used is None else float(range_max_used)
    hit = valid & ~is_max & (ranges < cap)
    th = poses[:, 2:3] + scan.angles.to(poses)[None]
    r = ranges.to(torch.float64)
    ex = (poses[:, 0:1] + r * torch.cos(th))[hit]
    ey = (poses[:, 1:2] + r * torch.sin(th))[hit]
    xs = torch.cat([poses[:, 0], ex])
    ys = torch.cat([poses[:, 1], ey])
    return (float(xs.min()) - margin, float(xs.max()) + margin, float(ys.min()) - margin, float(ys.max()) + margin)


def build_map(
    scan: LaserScan,
    poses: Tensor,
    resolution: float = 0.05,
    l_occ: float = L_OCC,
    l_free: float = L_FREE,
    hit_thickness: float = 0.0,
    range_max_used: Optional[float] = None,
    bounds: Optional[Sequence[float]] = None,
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.45,
    margin: float = 1.0,
    carve_max_range: bool = False,
    chunk_rays: int = 1 << 16,
    dtype: torch.dtype = torch.float32,
    num_threads: Optional[int] = 1,
    name: str = "map",
) -> MappingResult:
    """Occupancy grid from scans taken at known sensor poses (module docstring has the model).

    Args:
        scan: ``LaserScan`` with ``ranges (T, B)`` (or ``(B,)`` for one scan).
        poses: ``(T, 3)`` sensor (laser) poses in the world frame, one per scan.
        resolution: cell side (m).
        l_occ: log-odds increment (> 0) of a hit's end cell(s).
        l_free: log-odds increment (< 0) of a cell a beam passes through.
        hit_thickness: ``alpha`` (m, >= 0): the band ``[z - alpha/2, z + alpha/2]`` along the beam
            marked occupied; 0 marks the end point's cell only.
        range_max_used: cap (m) on the ranges used: hits beyond it count as max-range readings,
            and max-range readings carve free space only up to it. Default ``scan.range_max``.
        bounds: ``(xmin, xmax, ymin, ymax)`` of the map in the world (m), or ``None`` for
            :func:`map_bounds` with ``margin``. The origin is snapped down to a multiple of
            ``resolution``; beams are clipped to the map.
        occupied_thresh, free_thresh: probability thresholds of the trinary states.
        margin: free border (m) around the poses and end points when ``bounds`` is ``None``.
        carve_max_range: max-range readings carve free space, or are ignored (default).
        chunk_rays: rays traversed together (bounds memory; about 13 tensors of this length).
        dtype: traversal dtype (float32; float64 for a tighter reference).
        num_threads: torch intra-op threads while the rays are traversed on the CPU (restored
            afterwards); ``None`` keeps the current setting. The traversal is hundreds of small
            steps, which run fastest on one thread: on 2 shared cores two threads were 10-40x
            slower (thread hand-offs), one thread maps the Intel log in about 3 s.
        name: the grid's name.

    Returns:
        :class:`MappingResult` ``(grid, log_odds (H, W), observations (H, W))``.

    Raises:
        ValueError: mismatched shapes, non-finite poses, bad parameters.
    """
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a positive number, got {resolution}")
    if not (math.isfinite(l_occ) and l_occ > 0):
        raise ValueError(f"l_occ must be a positive log-odds increment, got {l_occ}")
    if not (math.isfinite(l_free) and l_free < 0):
        raise ValueError(f"l_free must be a negative log-odds increment, got {l_free}")
    if not (math.isfinite(hit_thickness) and hit_thickness >= 0):
        raise ValueError(f"hit_thickness must be >= 0, got {hit_thickness}")
    if range_max_used is not None and not (range_max_used > 0 and math.isfinite(range_max_used)):
        raise ValueError(f"range_max_used must be a positive finite number, got {range_max_used}")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be >= 0, got {margin}")
    _check_thresholds(occupied_thresh, free_thresh)
    ranges, valid, is_max, poses = _prepare(scan, poses)
    cap = scan.range_max if range_max_used is None else float(range_max_used)
    device = ranges.device

    if bounds is None:
        bounds = map_bounds(scan, poses, cap, margin)
    xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    if not (all(math.isfinite(v) for v in (xmin, xmax, ymin, ymax)) and xmax > xmin and ymax > ymin):
        raise ValueError(f"bounds must be finite (xmin, xmax, ymin, ymax) with xmin < xmax, ymin < ymax, "
                         f"got {tuple(bounds)}")
    ox = math.floor(xmin / resolution + 1e-9) * resolution
    oy = math.floor(ymin / resolution + 1e-9) * resolution
    w = max(1, math.ceil((xmax - ox) / resolution - 1e-9))
    h = max(1, math.ceil((ymax - oy) / resolution - 1e-9))

    # every beam that writes something: valid hits and (optionally) max-range readings
    r = ranges.to(torch.float64)
    hit = valid & ~is_max & (r < cap)
    maxr = valid & ~hit if carve_max_range else torch.zeros_like(valid)
    use = hit | maxr
    t_idx, b_idx = torch.nonzero(use, as_tuple=True)
    z = torch.where(hit, r, torch.full_like(r, cap))[t_idx, b_idx]
    is_hit = hit[t_idx, b_idx]
    th = poses[t_idx, 2] + scan.angles.to(device=device, dtype=torch.float64)[b_idx]
    gx = (poses[t_idx, 0] - ox).to(dtype)
    gy = (poses[t_idx, 1] - oy).to(dtype)
    th = th.to(dtype)
    half = 0.5 * float(hit_thickness)
    z = z.to(dtype)
    # a hit ray runs to the far end of its occupied band, a max-range ray to the cap
    t_max = torch.where(is_hit, z + half, z)

    log_odds = torch.zeros(h * w, dtype=torch.float32, device=device)
    observations = torch.zeros(h * w, dtype=torch.int32, device=device)
    threads = torch.get_num_threads()
    set_threads = num_threads is not None and device.type == "cpu" and int(num_threads) != threads
    if set_threads:
        torch.set_num_threads(max(1, int(num_threads)))
    try:
        _integrate(log_odds, observations, gx, gy, th, z, is_hit, t_max, half, (h, w), resolution,
                   float(l_occ), float(l_free), int(chunk_rays))
    finally:
        if set_threads:
            torch.set_num_threads(threads)
    log_odds = log_odds.reshape(h, w)
    observations = observations.reshape(h, w)
    states = states_from_log_odds(log_odds, observations, occupied_thresh, free_thresh)
    grid = OccupancyGrid(states, resolution, (ox, oy, 0.0), name=name)
    return MappingResult(grid, log_odds, observations)


def _integrate(log_odds: Tensor, observations: Tensor, gx: Tensor, gy: Tensor, th: Tensor, z: Tensor,
               is_hit: Tensor, t_max: Tensor, half: float, shape: tuple[int, int], resolution: float,
               l_occ: float, l_free: float, chunk_rays: int) -> None:
    """Add every ray's inverse sensor model to the flat ``log_odds`` / ``observations`` (in place)."""
    w = shape[1]
    n = int(z.numel())
    for s in range(0, n, max(1, chunk_rays)):
        sl = slice(s, min(n, s + chunk_rays))
        zc, hc = z[sl], is_hit[sl]
        for ray, row, col, t_in, t_out in traverse_cells(gx[sl], gy[sl], th[sl], t_max[sl], shape, resolution):
            zr, hr = zc[ray], hc[ray]
            occ = hr & (t_out > zr - half) & (t_in <= zr + half)
            free = torch.where(hr, t_out <= zr - half, t_in < zr)
            write = occ | free
            if not bool(write.all()):
                row, col, occ = row[write], col[write], occ[write]
            flat = row * w + col
            inc = occ.to(torch.float32).mul_(l_occ - l_free).add_(l_free)  # l_occ or l_free
            log_odds.index_add_(0, flat, inc)
            observations.index_add_(0, flat, torch.ones_like(flat, dtype=torch.int32))
