"""The likelihood-field (end point) model — Probabilistic Robotics §6.4, design §4.3.

Math:
    Each valid, non-max beam ``b`` with range ``z_b`` and angle ``alpha_b`` ends at the world
    point ``e_b = s + z_b (cos(theta_s + alpha_b), sin(theta_s + alpha_b))`` of the sensor pose
    ``(s, theta_s)``. With ``d_b = min(dist(e_b), max_dist)`` the distance from ``e_b`` to the
    nearest occupied cell::

        log p(z | x) = sum_b log( w_hit N(d_b; 0, sigma_hit^2) + w_rand / range_max )

    Max-range readings are skipped (they carry no end point), invalid beams (NaN, -Inf, below
    ``range_min``) are dropped, so a scan without a hit scores 0. As in Probabilistic Robotics the
    result is a score, not a density normalised over end points.

The distance lookup:
    ``dist`` is the grid's cached :attr:`~gbptorch.maps.grid.OccupancyGrid.distance_field`
    (cell-centre EDT, metres), capped at ``max_dist``, in the grid frame (so any map origin,
    including its yaw, is handled). ``interpolation="bilinear"`` (default) interpolates between
    the four nearest cell centres; ``"nearest"`` reads the cell that contains the end point.
    End points off the map (``off_map``):

    - ``"max_dist"`` (default, as ROS amcl): the field is extended by a two-cell border of
      ``max_dist``; far off the map ``d = max_dist`` and, with bilinear interpolation, ``d`` ramps
      from the border cell's value to ``max_dist`` over the half cell around the map edge (a
      continuous field);
    - ``"clamp"``: the distance of the nearest border cell (the lookup is clamped to the grid).

Speed:
    The filter's hot loop. Poses are moved into the grid frame once; end points are built with
    the angle-sum identity (no per-beam trig); the lookup uses a flattened, padded table and
    integer index arithmetic (the bilinear table stores, per cell, the four coefficients of the
    bilinear patch, so one row gather serves a beam). A shared scan's dropped and max-range
    beams are removed before the loop. Poses are processed in chunks (``chunk_beams``) to stay in
    cache. Work happens in the poses' dtype: pass float32 poses for speed.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.models.base import MeasurementModel, scan_beams
from gbptorch.scans import LaserScan
from gbptorch.validation import integer, number, optional_number

__all__ = ["LikelihoodFieldModel"]

_PAD = 2
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class LikelihoodFieldModel(MeasurementModel):
    """End-point model on a precomputed distance field (module docstring has the math).

    Args:
        grid: the occupancy grid (its distance field is computed once and copied into a
            padded table; the model keeps no reference to later edits of the grid).
        w_hit, w_rand: mixture weights (non-negative, not both 0; used as given).
        sigma_hit: std (m) of the end-point Gaussian.
        max_dist: cap (m) on the distance to the nearest obstacle (amcl's
            ``laser_likelihood_max_dist``).
        interpolation: ``"bilinear"`` or ``"nearest"``.
        off_map: ``"max_dist"`` or ``"clamp"`` (see module docstring).
        range_max: the maximum range (m) in ``w_rand / range_max``; ``None`` uses each scan's ``range_max``.
        chunk_beams: poses are processed in chunks of about this many beams.
        sensor_offset: the sensor's pose on the robot.

    ``w_hit``, ``w_rand``, ``sigma_hit`` are buffers (saved in ``state_dict``); the padded
    distance table is a non-persistent buffer that moves with ``.to(device)``.

    Example:
        >>> import torch
        >>> from gbptorch.maps import office
        >>> from gbptorch.models import LikelihoodFieldModel
        >>> from gbptorch.raycast import make_caster
        >>> from gbptorch.scans import beam_angles
        >>> from gbptorch.sim import ScanSimulator
        >>> grid = office()
        >>> pose = torch.tensor([[2.5, 7.0, 0.3]])
        >>> scan = ScanSimulator(make_caster("exact", grid, 10.0), sigma_hit=0.05).simulate(
        ...     pose, beam_angles(61), torch.Generator().manual_seed(0))[0]  # ranges (61,)
        >>> particles = pose + torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.2]])
        >>> model = LikelihoodFieldModel(grid, sigma_hit=0.1)
        >>> ll = model.log_likelihood(scan, particles)  # particles (P, 3) -> (P,)
        >>> ll.shape, ll.argmax().item()  # the true pose scores highest
        (torch.Size([3]), 0)
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        w_hit: float = 0.95,
        w_rand: float = 0.05,
        sigma_hit: float = 0.2,
        max_dist: float = 2.0,
        interpolation: str = "bilinear",
        off_map: str = "max_dist",
        range_max: Optional[float] = None,
        chunk_beams: int = 1 << 16,
        sensor_offset: Optional[Sequence[float]] = None,
    ) -> None:
        super().__init__(sensor_offset)
        w_hit = number(w_hit, "w_hit", low=0.0)
        w_rand = number(w_rand, "w_rand", low=0.0)
        if w_hit + w_rand <= 0:
            raise ValueError("w_hit and w_rand cannot both be 0")
        sigma_hit = number(sigma_hit, "sigma_hit", low=0.0, low_open=True)
        max_dist = number(max_dist, "max_dist", low=0.0, low_open=True)
        if interpolation not in ("bilinear", "nearest"):
            raise ValueError(f"interpolation must be 'bilinear' or 'nearest', got {interpolation!r}")
        if off_map not in ("max_dist", "clamp"):
            raise ValueError(f"off_map must be 'max_dist' or 'clamp', got {off_map!r}")
        range_max = optional_number(range_max, "range_max", low=0.0, low_open=True)
        self.grid = grid
        self.max_dist = float(max_dist)
        self.interpolation = interpolation
        self.off_map = off_map
        self.range_max = None if range_max is None else float(range_max)
        self.chunk_beams = integer(chunk_beams, "chunk_beams", low=1)
        self.register_buffer("w_hit", torch.tensor(float(w_hit)))
        self.register_buffer("w_rand", torch.tensor(float(w_rand)))
        self.register_buffer("sigma_hit", torch.tensor(float(sigma_hit)))
        # float32, uncapped (the cap is applied in the evaluation dtype when building a table)
        field = grid.distance_field.detach().to(torch.float32).cpu()
        if off_map == "clamp":
            padded = torch.nn.functional.pad(field[None, None], (_PAD,) * 4, mode="replicate")[0, 0]
        else:
            padded = torch.nn.functional.pad(field, (_PAD,) * 4, value=math.inf)
        self._hp, self._wp = int(padded.shape[0]), int(padded.shape[1])
        self.register_buffer("_dist_flat", padded.reshape(-1).contiguous(), persistent=False)
        self._cache: dict = {}

    # ------------------------------------------------------------------ tables
    def _constants(self, range_max: float, dtype: torch.dtype) -> tuple[float, float, float]:
        """``(log A, k, C)`` with ``p = A exp(-k d^2) + C``."""
        sigma = float(self.sigma_hit)
        w_hit, w_rand = float(self.w_hit), float(self.w_rand)
        log_a = math.log(w_hit) - math.log(sigma) - _LOG_SQRT_2PI if w_hit > 0 else -math.inf
        k = 0.5 / (sigma * sigma)
        top = torch.finfo(dtype).max
        if w_hit > 0 and not (k < top and log_a < math.log(top)):
            # 1 / sigma^2 overflows in dtype: 0 * inf = NaN at distance 0, inf * 0 far away
            raise ValueError(f"sigma_hit = {sigma:g} m is too small to evaluate in {dtype}: 1 / sigma_hit^2 "
                             f"overflows (need sigma_hit > {math.sqrt(0.5 / top):.2g} m; float64 poses allow "
                             f"down to {math.sqrt(0.5 / torch.finfo(torch.float64).max):.2g} m)")
        return log_a, k, w_rand / range_max

    def _bilinear_coefficients(self, dist_flat: Tensor) -> Tensor:
        """``(Hp * Wp, 4)`` per padded cell ``(i, j)``: the patch ``d = a + b fu + fv (c + e fu)``
        between cell centres ``(i, j)``, ``(i, j+1)``, ``(i+1, j)``, ``(i+1, j+1)``."""
        d00 = dist_flat.reshape(self._hp, self._wp)
        d01 = torch.cat([d00[:, 1:], d00[:, -1:]], dim=1)
        d10 = torch.cat([d00[1:], d00[-1:]], dim=0)
        d11 = torch.cat([d10[:, 1:], d10[:, -1:]], dim=1)
        return torch.stack([d00, d01 - d00, d10 - d00, d11 - d10 - d01 + d00], dim=-1).reshape(-1, 4).contiguous()

    def _table(self, name: str, dtype: torch.dtype, device: torch.device, range_max: float = 0.0) -> Tensor:
        """Cached lookup tables in ``dtype`` on ``device``: ``"coef"`` (bilinear patches, built in
        ``dtype``) or ``"logp"`` (nearest: log p per padded cell for ``range_max``)."""
        src = self._dist_flat
        key = (name, dtype, device, range_max if name == "logp" else 0.0, float(self.sigma_hit), float(self.w_hit),
               float(self.w_rand), src.data_ptr())
        t = self._cache.get(key)
        if t is None:
            d = src.to(device=device, dtype=dtype, copy=True).clamp_(max=self.max_dist)
            if name == "logp":
                t = self._log_p(d, *self._constants(range_max, dtype))
            else:
                t = self._bilinear_coefficients(d)
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[key] = t
        return t

    @staticmethod
    def _log_p(d: Tensor, log_a: float, k: float, c: float) -> Tensor:
        """``log(A exp(-k d^2) + C)`` elementwise (in place on ``d``)."""
        if c > 0:
            return d.square_().mul_(-k).exp_().mul_(math.exp(log_a)).add_(c).log_() if log_a > -math.inf \
                else d.fill_(math.log(c))
        return d.square_().mul_(-k).add_(log_a)

    # ------------------------------------------------------------------ evaluation
    def end_points(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """World end points ``(P, B, 2)`` of every beam (invalid / max-range beams included,
        at ``clean_ranges``); for inspection and plots, not used by the hot loop."""
        ranges, _, _ = scan_beams(scan, poses)
        sp = self.sensor_poses(poses)
        th = sp[:, 2:3] + scan.angles.to(poses)[None]
        return torch.stack([sp[:, 0:1] + ranges * torch.cos(th), sp[:, 1:2] + ranges * torch.sin(th)], dim=-1)

    def log_likelihood(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``log p(z | x)`` for robot poses ``poses (P, 3)`` (world) -> ``(P,)`` in the poses' dtype.
        ``scan.ranges`` is ``(B,)`` (shared) or ``(P, B)`` (one scan per pose)."""
        self.check_inputs(scan, poses)
        dtype, device = poses.dtype, poses.device
        p = poses.shape[0]
        range_max = scan.range_max if self.range_max is None else self.range_max
        angles = scan.angles.to(device=device, dtype=dtype)
        inv_res = 1.0 / self.grid.resolution
        shared = scan.ranges.dim() == 1
        ca, sa = torch.cos(angles) * inv_res, torch.sin(angles) * inv_res  # (B,) in cells per metre
        if shared:
            ranges, valid, is_max = scan_beams(scan, poses)
            idx = torch.nonzero((valid & ~is_max)[0]).squeeze(1)
            if idx.numel() == 0:
                return torch.zeros(p, dtype=dtype, device=device)
            r = ranges[0, idx]
            ex, ey = (r * ca[idx])[None], (r * sa[idx])[None]  # (1, B') end points, sensor frame, cells
            raw = None
        else:  # per-pose: the REP-117 hit mask is built chunk by chunk inside the loop
            raw = scan.ranges.to(device=device, dtype=dtype)
            ex, ey = ca[None], sa[None]
        g = self.grid.world_to_grid(self.sensor_poses(poses))  # (P, 3) grid frame
        off = _PAD - (0.5 if self.interpolation == "bilinear" else 0.0)
        px = g[:, 0] * inv_res + off
        py = g[:, 1] * inv_res + off
        c, s = torch.cos(g[:, 2]), torch.sin(g[:, 2])
        if self.interpolation == "nearest":
            table = self._table("logp", dtype, device, range_max)
            consts = None
        else:
            table = self._table("coef", dtype, device)
            consts = self._constants(range_max, dtype)
        b = ex.shape[1]
        step = max(1, self.chunk_beams // b)
        out = torch.empty(p, dtype=dtype, device=device)
        rmin, rmax = scan.range_min, scan.range_max
        for s0 in range(0, p, step):
            sl = slice(s0, min(p, s0 + step))
            if raw is None:
                exs, eys, ms = ex, ey, None
            else:
                rr = raw[sl]
                ms = (rr >= rmin) & (rr < rmax)  # hits only: NaN / -Inf / too close / max range fail
                rr = torch.where(ms, rr, torch.zeros((), dtype=dtype, device=device))
                exs, eys = rr * ex, rr * ey
            out[sl] = self._chunk(px[sl, None], py[sl, None], c[sl, None], s[sl, None], exs, eys, ms, table, consts)
        return out

    def _chunk(self, px, py, c, s, ex, ey, mask, table, consts) -> Tensor:
        """Sum of per-beam log p for a chunk: ``px, py, c, s (n, 1)``, ``ex, ey (1 or n, B)``."""
        wp, hp = self._wp, self._hp
        # end points in padded-table cell units
        u = torch.addcmul(px, c, ex)
        u.addcmul_(s, ey, value=-1.0)
        v = torch.addcmul(py, s, ex)
        v.addcmul_(c, ey)
        if consts is None:  # nearest: the containing cell
            u.clamp_(0.0, wp - 1.0).floor_()
            v.clamp_(0.0, hp - 1.0).floor_()
            flat = torch.addcmul(u, v, torch.tensor(float(wp), dtype=u.dtype, device=u.device)).long()
            lp = table.take(flat)
        else:
            u.clamp_(0.0, wp - 1.5)
            v.clamp_(0.0, hp - 1.5)
            u0, v0 = torch.floor(u), torch.floor(v)
            fu, fv = u.sub_(u0), v.sub_(v0)
            flat = torch.addcmul(u0, v0, torch.tensor(float(wp), dtype=u0.dtype, device=u0.device)).long()
            q = table.index_select(0, flat.reshape(-1)).reshape(*flat.shape, 4)
            a_, b_, c_, e_ = q.unbind(-1)
            d = torch.addcmul(c_, e_, fu).mul_(fv)
            d.add_(a_).addcmul_(b_, fu)
            lp = self._log_p(d, *consts)
        if mask is not None:
            lp = lp.masked_fill_(~mask, 0.0)
        return lp.sum(dim=-1)
