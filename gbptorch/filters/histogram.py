"""A 3-D (heading, y, x) histogram filter: the discrete Bayes filter over a pose grid.

Convention:
    The belief lives on a regular grid of ``C = T * Y * X`` cells in log space,
    ``log_belief (T, Y, X)`` indexed ``[heading, y, x]``; cell centres are ``xs (X,)``, ``ys (Y,)``
    (world metres, axis aligned with the world frame) and ``thetas (T,)`` in ``[-pi, pi)``.
    Cells whose centre is not known-free on the map get probability zero (``-inf``).

Motion update (O(C), the "shift then blur" of the discrete Bayes filter slides): the odometry
increment is split into ``rot1, trans, rot2`` (:func:`gbptorch.motion.decompose_odometry`); each
heading layer ``theta_k`` is shifted by ``trans (cos(theta_k + rot1), sin(theta_k + rot1))``
(bilinear, mass preserving inside the grid), the layers are shifted by ``rot1 + rot2`` along the
(circular) heading axis (linear interpolation), and the result is convolved with a separable
Gaussian kernel whose standard deviations come from the motion model's noise:
``sigma_xy^2 = var(trans) + trans^2 var(rot1)`` and ``sigma_theta^2 = var(rot1) + var(rot2)``
(an isotropic approximation of the sampled model's banana-shaped spread).

Measurement update: ``log_belief += log p(z | X_c)``, the region log-likelihood of each cell
``X_c`` (uniform in the cell), from any :class:`~gbptorch.models.MeasurementModel`. With
``belief_threshold = t > 0`` only cells with ``belief >= t * max belief`` are evaluated (the
slides' tip for peaked beliefs); skipped cells get the smallest log-likelihood among the evaluated
ones, so skipping never promotes a cell.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from gbptorch.geometry import circular_mean, wrap_angle
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.models.base import MeasurementModel
from gbptorch.motion import OdometryMotionModel, decompose_odometry
from gbptorch.scans import LaserScan

__all__ = ["HistogramFilter"]


def _gaussian_kernel(sigma: float, device, dtype) -> Tensor:
    """Normalised 1-D Gaussian kernel (in cells); a delta for sigma < 0.05 cells."""
    if sigma < 0.05:
        return torch.ones(1, device=device, dtype=dtype)
    half = max(1, int(math.ceil(3.0 * sigma)))
    t = torch.arange(-half, half + 1, device=device, dtype=dtype)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return k / k.sum()


class HistogramFilter:
    """Grid-based Bayes filter over ``(x, y, theta)``.

    Args:
        model: the measurement model (its ``region_log_likelihood`` scores each cell).
        motion: the odometry motion model (its alphas set the blur).
        grid: the occupancy map; the filter covers its world bounding box (or ``bounds``).
        cell_size: x/y cell side in metres.
        heading_bins: number of heading cells over ``[-pi, pi)``.
        samples: poses sampled per cell for the region likelihood.
        belief_threshold: relative belief below which cells are not evaluated (0: all cells).
        bounds: optional ``(xmin, xmax, ymin, ymax)`` sub-region of the map.
        chunk_size: cells per model call (bounds memory).
        generator: random numbers for the region sampling.
    """

    def __init__(self, model: MeasurementModel, motion: OdometryMotionModel, grid: OccupancyGrid,
                 cell_size: float = 0.25, heading_bins: int = 36, samples: int = 16,
                 belief_threshold: float = 0.0, bounds: Optional[tuple[float, float, float, float]] = None,
                 chunk_size: int = 8192, generator: Optional[torch.Generator] = None,
                 dtype: torch.dtype = torch.float32) -> None:
        if cell_size <= 0 or heading_bins < 1 or samples < 1:
            raise ValueError("cell_size must be > 0, heading_bins and samples >= 1")
        if not 0.0 <= belief_threshold < 1.0:
            raise ValueError(f"belief_threshold must be in [0, 1), got {belief_threshold}")
        self.model, self.motion, self.grid = model, motion, grid
        self.cell_size, self.samples = float(cell_size), int(samples)
        self.belief_threshold, self.chunk_size, self.generator = belief_threshold, int(chunk_size), generator
        dev = grid.device
        xmin, xmax, ymin, ymax = bounds if bounds is not None else grid.world_bounds()
        nx = max(1, int(math.floor((xmax - xmin) / cell_size)))
        ny = max(1, int(math.floor((ymax - ymin) / cell_size)))
        self.xs = xmin + (torch.arange(nx, device=dev, dtype=dtype) + 0.5) * cell_size
        self.ys = ymin + (torch.arange(ny, device=dev, dtype=dtype) + 0.5) * cell_size
        self.dtheta = 2 * math.pi / heading_bins
        self.thetas = wrap_angle(-math.pi + (torch.arange(heading_bins, device=dev, dtype=dtype) + 0.5) * self.dtheta)
        yy, xx = torch.meshgrid(self.ys, self.xs, indexing="ij")
        free = grid.state_at(torch.stack([xx, yy], -1), off_map=CellState.UNKNOWN) == CellState.FREE
        self.free = free  # (Y, X)
        if not bool(free.any()):
            raise ValueError("no histogram cell centre lies in free space; use a smaller cell_size")
        self.log_belief = torch.empty(heading_bins, ny, nx, device=dev, dtype=dtype)
        self.last_update: dict = {}
        self.initialize_uniform()

    # ------------------------------------------------------------------ state
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.log_belief.shape)  # (T, Y, X)

    def cell_poses(self) -> Tensor:
        """Cell-centre poses ``(C, 3)`` in ``log_belief.reshape(-1)`` order."""
        t, y, x = torch.meshgrid(self.thetas, self.ys, self.xs, indexing="ij")
        return torch.stack([x, y, t], -1).reshape(-1, 3)

    def _mask_and_normalise(self) -> None:
        lb = torch.where(self.free[None], self.log_belief, torch.full_like(self.log_belief, -math.inf))
        total = torch.logsumexp(lb.reshape(-1), 0)
        if not torch.isfinite(total):
            self.last_update["reinitialized"] = True
            self.initialize_uniform()
            return
        self.log_belief = lb - total

    def initialize_uniform(self) -> None:
        """Uniform belief over free cells (global localization)."""
        self.log_belief = torch.zeros_like(self.log_belief)
        self._mask_and_normalise()

    def initialize_gaussian(self, mean: Tensor, std: tuple[float, float, float]) -> None:
        """Belief ``∝ N(cell; mean, diag(std^2))`` with a wrapped heading difference."""
        m = torch.as_tensor(mean, dtype=self.xs.dtype, device=self.xs.device)
        dx = (self.xs - m[0]) / std[0]
        dy = (self.ys - m[1]) / std[1]
        dt = wrap_angle(self.thetas - m[2]) / std[2]
        self.log_belief = -0.5 * (dt[:, None, None] ** 2 + dy[None, :, None] ** 2 + dx[None, None, :] ** 2)
        self._mask_and_normalise()

    def probabilities(self) -> Tensor:
        """``(T, Y, X)`` normalised belief."""
        return torch.exp(self.log_belief)

    # ------------------------------------------------------------------ motion update
    def predict(self, odom_prev: Tensor, odom_now: Tensor) -> None:
        """Shift each heading layer by the odometry translation, shift headings, blur."""
        dt = self.xs.dtype
        odom_prev = torch.as_tensor(odom_prev, dtype=torch.float64)
        odom_now = torch.as_tensor(odom_now, dtype=torch.float64)
        rot1, trans, rot2 = (float(v) for v in decompose_odometry(odom_prev, odom_now, self.motion.eps))
        a1, a2, a3, a4 = self.motion.alphas
        var_rot1 = a1 * rot1 ** 2 + a2 * trans ** 2
        var_rot2 = a1 * rot2 ** 2 + a2 * trans ** 2
        var_trans = a3 * trans ** 2 + a4 * (rot1 ** 2 + rot2 ** 2)
        p = torch.exp(self.log_belief - self.log_belief.max())  # (T, Y, X), max = 1
        t, ny, nx = p.shape
        # 1) translate each heading layer: out(q) = in(q - d_k), bilinear via grid_sample
        head = self.thetas.double() + rot1
        dx_cells = (trans * torch.cos(head) / self.cell_size).to(dt)
        dy_cells = (trans * torch.sin(head) / self.cell_size).to(dt)
        ix = torch.arange(nx, device=p.device, dtype=dt)
        iy = torch.arange(ny, device=p.device, dtype=dt)
        gx = (ix[None, None, :] - dx_cells[:, None, None]) * (2.0 / max(nx - 1, 1)) - 1.0
        gy = (iy[None, :, None] - dy_cells[:, None, None]) * (2.0 / max(ny - 1, 1)) - 1.0
        sample_grid = torch.stack(torch.broadcast_tensors(gx, gy), dim=-1)  # (T, Y, X, 2)
        p = F.grid_sample(p[:, None], sample_grid, mode="bilinear", padding_mode="zeros",
                          align_corners=True)[:, 0]
        # 2) rotate: heading layer k moves to k + (rot1 + rot2) / dtheta (circular, linear interp.)
        shift = (rot1 + rot2) / self.dtheta
        lo = math.floor(shift)
        frac = shift - lo
        p = (1 - frac) * torch.roll(p, lo, 0) + frac * torch.roll(p, lo + 1, 0)
        # 3) blur with the motion noise (separable Gaussian; circular in heading)
        sxy = math.sqrt(var_trans + trans ** 2 * var_rot1) / self.cell_size
        sth = math.sqrt(var_rot1 + var_rot2) / self.dtheta
        kxy = _gaussian_kernel(sxy, p.device, dt)
        kth = _gaussian_kernel(sth, p.device, dt)
        if kxy.numel() > 1:
            r = kxy.numel() // 2
            q = p.reshape(t * ny, 1, nx)
            p = F.conv1d(F.pad(q, (r, r)), kxy.view(1, 1, -1)).reshape(t, ny, nx)
            q = p.permute(0, 2, 1).reshape(t * nx, 1, ny)
            p = F.conv1d(F.pad(q, (r, r)), kxy.view(1, 1, -1)).reshape(t, nx, ny).permute(0, 2, 1)
        if kth.numel() > 1:
            r = kth.numel() // 2
            q = p.permute(1, 2, 0).reshape(ny * nx, 1, t)
            q = F.pad(q, (r, r), mode="circular") if r < t else q.repeat(1, 1, 3)[..., t - r:2 * t + r]
            p = F.conv1d(q, kth.view(1, 1, -1)).reshape(ny, nx, t).permute(2, 0, 1)
        self.last_update = {"rot1": rot1, "trans": trans, "rot2": rot2, "sigma_xy_cells": sxy,
                            "sigma_theta_cells": sth}
        self.log_belief = torch.log(p.clamp(min=0).contiguous())
        self._mask_and_normalise()

    # ------------------------------------------------------------------ measurement update
    def update(self, scan: LaserScan) -> Tensor:
        """Add ``log p(z | X_c)`` for every (non-negligible, free) cell; returns ``(T, Y, X)`` log-likelihoods."""
        flat = self.log_belief.reshape(-1)
        active = torch.isfinite(flat)
        if self.belief_threshold > 0:
            active &= flat >= flat.max() + math.log(self.belief_threshold)
        idx = torch.nonzero(active).squeeze(1)
        poses = self.cell_poses()[idx]
        extent = torch.tensor([self.cell_size, self.cell_size, self.dtheta], dtype=poses.dtype, device=poses.device)
        parts = [self.model.region_log_likelihood(scan, poses[i:i + self.chunk_size], extent, self.samples,
                                                  generator=self.generator, region="uniform")
                 for i in range(0, poses.shape[0], self.chunk_size)]
        ll_active = torch.cat(parts).to(flat.dtype)
        if not bool(torch.isfinite(ll_active).any()):
            self.last_update = {"evaluated_cells": int(idx.numel()), "reinitialized": True}
            self.initialize_uniform()
            return torch.zeros_like(self.log_belief)
        floor = ll_active[torch.isfinite(ll_active)].min()
        ll = torch.full_like(flat, float(floor))
        ll[idx] = torch.nan_to_num(ll_active, nan=float(floor), neginf=float(floor))
        self.log_belief = (flat + ll).reshape(self.log_belief.shape)
        self.last_update = {"evaluated_cells": int(idx.numel()), "reinitialized": False}
        self._mask_and_normalise()
        return ll.reshape(self.log_belief.shape)

    # ------------------------------------------------------------------ estimate
    def estimate(self) -> tuple[Tensor, Tensor]:
        """Belief mean ``(3,)`` (circular mean for theta) and covariance ``(3, 3)``."""
        w = self.probabilities().reshape(-1)
        poses = self.cell_poses()
        mx = (w * poses[:, 0]).sum()
        my = (w * poses[:, 1]).sum()
        mt = circular_mean(poses[:, 2], w, dim=0)
        d = torch.stack([poses[:, 0] - mx, poses[:, 1] - my, wrap_angle(poses[:, 2] - mt)], -1)
        cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0)
        return torch.stack([mx, my, mt]), cov

    def mode(self) -> Tensor:
        """The most probable cell's centre pose ``(3,)``."""
        return self.cell_poses()[int(torch.argmax(self.log_belief))]
