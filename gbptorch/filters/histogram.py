"""A 3-D (heading, y, x) histogram filter: the discrete Bayes filter over a pose grid.

Convention:
    The belief lives on a regular grid of ``C = T * Y * X`` cells in log space,
    ``log_belief (T, Y, X)`` indexed ``[heading, y, x]``; cell centres are ``xs (X,)``, ``ys (Y,)``
    (world metres, axis aligned with the world frame) and ``thetas (T,)`` in ``[-pi, pi)``.
    Cells whose centre is not known-free on the map get probability zero (``-inf``).

Motion update (O(C), the "shift then blur" of the discrete Bayes filter slides): the odometry
increment is split into ``rot1, trans, rot2`` with its component variances
(:meth:`gbptorch.motion.OdometryMotionModel.increment`); each heading layer ``theta_k`` is shifted
by ``trans (cos(theta_k + rot1), sin(theta_k + rot1))`` (bilinear, mass preserving inside the grid;
with the motion model's ``reverse_probability = w``, the mixture ``(1 - w)`` shifted by ``trans``
plus ``w`` shifted by ``-trans``), the layers are shifted by ``rot1 + rot2`` along the
(circular) heading axis (linear interpolation), and the result is convolved with a separable
Gaussian kernel whose standard deviations come from the motion model's noise:
``sigma_xy^2 = var(trans) + trans^2 var(rot1)`` and ``sigma_theta^2 = var(rot1) + var(rot2)``
(an isotropic approximation of the sampled model's banana-shaped spread). The kernels are capped
by the grid, so any motion costs O(C) memory: the x/y kernel is cut at the grid's extent
(``|offset| <= max(X, Y) - 1`` cells; wider offsets move mass off the grid either way), and the
heading blur is a wrapped Gaussian folded onto the circle, uniform over headings once its
standard deviation reaches a full circle (the wrapped normal then differs from uniform by
``< 1e-8``). When the motion moves all the belief off the grid (or onto occupied cells) the
filter re-initialises uniformly over free space, warns, and records ``reinitialized`` in
:attr:`HistogramFilter.last_update`. Odometry must be finite with coordinates within
:data:`gbptorch.motion.MAX_ODOMETRY` (``ValueError`` naming the argument).

Measurement update: ``log_belief += log p(z | X_c)``, the region log-likelihood of each cell
``X_c`` (uniform in the cell), from any :class:`~gbptorch.models.MeasurementModel`, normalised in
float64 by max-subtraction (:func:`gbptorch.filters.resampling.log_normalize`), so the belief
sums to 1 for any finite log-likelihoods (even around ``-1e30``). As in the particle filter, a
``-inf`` log-likelihood gives the cell weight 0 and NaN or ``+inf`` ones are invalid: weight 0,
with a :class:`~gbptorch.filters.particle.NonFiniteLikelihoodWarning` naming their count. With
``belief_threshold = t > 0`` only cells with ``belief >= t * max belief`` are evaluated (the
slides' tip for peaked beliefs); skipped cells get the smallest finite log-likelihood among the
evaluated ones, so skipping never promotes a cell. When no evaluated cell has a finite
log-likelihood the belief is re-initialised uniformly (``last_update["reinitialized"]``).
"""

from __future__ import annotations

import math
import warnings
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from gbptorch.filters.checks import DegenerateUpdates, check_log_likelihoods, warn_invalid_log_likelihoods
from gbptorch.filters.protocol import UpdateInfo, check_mean_cov, run_steps
from gbptorch.filters.resampling import log_normalize
from gbptorch.geometry import circular_mean, wrap_angle
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.models.base import MeasurementModel
from gbptorch.models.uniform import UniformModel
from gbptorch.motion import OdometryMotionModel, check_odometry
from gbptorch.scans import LaserScan
from gbptorch.validation import dtype_of, integer, number, positive_numbers

__all__ = ["HistogramFilter"]


def _gaussian_kernel(sigma: float, device, dtype, max_half: Optional[int] = None) -> Tensor:
    """Normalised 1-D Gaussian kernel ``(2 h + 1,)`` (in cells), ``h = ceil(3 sigma)`` capped at
    ``max_half``; a delta for sigma < 0.05 cells."""
    if sigma < 0.05:
        return torch.ones(1, device=device, dtype=dtype)
    half = max(1, int(math.ceil(3.0 * sigma)) if math.isfinite(sigma) else 1 << 62)
    if max_half is not None:
        half = max(1, min(half, int(max_half)))
    t = torch.arange(-half, half + 1, device=device, dtype=torch.float64)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return (k / k.sum()).to(dtype)


def _circular_blur(p: Tensor, sigma: float) -> Tensor:
    """Blur ``p (T, ...)`` along its circular first axis with a Gaussian of ``sigma`` bins,
    wrapped onto the circle (every wrap counted): ``(T, ...)``. Memory O(T * rest) for any
    sigma: uniform over the circle once ``sigma >= T``."""
    t = p.shape[0]
    if sigma < 0.05 or t == 1:
        return p
    if not math.isfinite(sigma) or sigma >= t:  # wrapped normal ~ uniform (first harmonic exp(-2 pi^2))
        return p.mean(dim=0, keepdim=True).expand_as(p).clone()
    k = _gaussian_kernel(sigma, p.device, torch.float64)  # at most 6 T + 1 taps
    r = k.numel() // 2
    if r >= t:  # fold the taps onto offsets [-lo, hi], lo + hi = T - 1 (the kernel is symmetric)
        lo, hi = t // 2, t - 1 - t // 2
        offs = torch.arange(-r, r + 1, device=p.device)
        folded = torch.zeros(t, dtype=torch.float64, device=p.device)
        folded.index_add_(0, (offs + lo) % t, k)
        k, left, right = folded, lo, hi
    else:
        left = right = r
    rest = p.shape[1:]
    q = p.reshape(t, -1).T[:, None, :]  # (N, 1, T)
    q = F.pad(q, (left, right), mode="circular")
    out = F.conv1d(q, k.to(p.dtype).view(1, 1, -1))  # symmetric (mod T): correlation == convolution
    return out[:, 0, :].T.reshape(t, *rest)


def _check_bounds(bounds, grid: OccupancyGrid) -> tuple[float, float, float, float]:
    """``bounds`` as ``(xmin, xmax, ymin, ymax)``: four finite numbers, ``xmin < xmax``,
    ``ymin < ymax``, and a box that overlaps the map (cells off the map are never free)."""
    if isinstance(bounds, (str, bytes)) or not hasattr(bounds, "__len__") or len(bounds) != 4:
        raise ValueError(f"bounds must be four numbers (xmin, xmax, ymin, ymax), got {bounds!r}")
    xmin, xmax, ymin, ymax = (number(v, f"bounds {k}") for k, v in zip(("xmin", "xmax", "ymin", "ymax"), bounds))
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(f"bounds (xmin, xmax, ymin, ymax) need xmin < xmax and ymin < ymax, got {tuple(bounds)}")
    mx0, mx1, my0, my1 = grid.world_bounds()
    if xmax <= mx0 or xmin >= mx1 or ymax <= my0 or ymin >= my1:
        raise ValueError(f"bounds {(xmin, xmax, ymin, ymax)} lie outside the map, whose extent is "
                         f"x in [{mx0:g}, {mx1:g}], y in [{my0:g}, {my1:g}]")
    return xmin, xmax, ymin, ymax


class HistogramFilter:
    """Grid-based Bayes filter over ``(x, y, theta)``.

    Args:
        model: the measurement model (its ``region_log_likelihood`` scores each cell).
        motion: the odometry motion model (its increment's variances set the blur, its
            ``reverse_probability`` the share of the belief shifted backwards).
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
        cell_size = number(cell_size, "cell_size (m)", low=0.0, low_open=True)
        heading_bins = integer(heading_bins, "heading_bins", low=1)
        samples = integer(samples, "samples", low=1)
        chunk_size = integer(chunk_size, "chunk_size", low=1)
        belief_threshold = number(belief_threshold, "belief_threshold", low=0.0, high=1.0, high_open=True)
        dtype = dtype_of(dtype, "dtype")
        self.model, self.motion, self.grid = model, motion, grid
        if hasattr(model, "prepare"):
            model.prepare()  # precomputation now, not in the first update
        self.cell_size, self.samples = cell_size, samples
        self.belief_threshold, self.chunk_size, self.generator = belief_threshold, chunk_size, generator
        dev = grid.device
        xmin, xmax, ymin, ymax = _check_bounds(bounds, grid) if bounds is not None else grid.world_bounds()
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
            raise ValueError(f"no histogram cell centre lies in free space within bounds "
                             f"{(xmin, xmax, ymin, ymax)}; use a smaller cell_size")
        self.log_belief = torch.empty(heading_bins, ny, nx, device=dev, dtype=dtype)
        self.last_update: dict = {}
        self.last_log_likelihood: Optional[Tensor] = None
        self.num_updates = 0
        self.degenerate = DegenerateUpdates("HistogramFilter")
        self.initialize_uniform()

    # ------------------------------------------------------------------ state
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.log_belief.shape)  # (T, Y, X)

    def cell_poses(self) -> Tensor:
        """Cell-centre poses ``(C, 3)`` in ``log_belief.reshape(-1)`` order."""
        t, y, x = torch.meshgrid(self.thetas, self.ys, self.xs, indexing="ij")
        return torch.stack([x, y, t], -1).reshape(-1, 3)

    def _mask_and_normalise(self, log_belief: Optional[Tensor] = None) -> float:
        """Zero the non-free cells and normalise ``log_belief`` (default: the current one; any
        float dtype, kept as given) in float64 by max-subtraction; store it in the filter's
        dtype. Returns the log of the mass before normalising (``-inf``: no mass was left, the
        belief is now uniform over free cells and ``last_update["reinitialized"]`` is set)."""
        lb = self.log_belief if log_belief is None else log_belief
        lb = torch.where(self.free[None], lb, torch.full_like(lb, -math.inf))
        norm, total = log_normalize(lb.reshape(-1))
        if not bool(torch.isfinite(total)):
            self.last_update["reinitialized"] = True
            self.initialize_uniform()
            return -math.inf
        self.log_belief = norm.reshape(self.log_belief.shape).to(self.xs.dtype)
        return float(total)

    def initialize_uniform(self) -> None:
        """Uniform belief over free cells (global localization)."""
        self.log_belief = torch.zeros_like(self.log_belief)
        self._mask_and_normalise()

    def initialize_gaussian(self, mean, cov=None, *, std=None) -> None:
        """Belief ``∝ N(cell; mean (3,), cov)`` at the cell centres, with a wrapped heading
        difference, as :meth:`ParticleFilter.initialize_gaussian`: ``cov`` a ``(3, 3)``
        covariance or the ``(3,)`` variances (finite, symmetric, positive semi-definite).
        ``std=(sx, sy, stheta)`` (keyword; three finite numbers > 0, m, m, rad) gives
        ``cov = diag(std^2)`` instead. A singular ``cov`` is regularised by ``1e-9`` of its
        largest entry (the belief then lies on the cells nearest its support). ``ValueError``
        naming the argument for bad inputs."""
        if (cov is None) == (std is None):
            raise ValueError("initialize_gaussian needs exactly one of cov (3, 3) / (3,) variances, or std=")
        if std is not None:
            std = positive_numbers(std, "std", 3, " (m, m, rad)")
            cov = torch.diag(torch.tensor(std, dtype=torch.float64) ** 2)
        m, c = check_mean_cov(mean, cov)
        scale = float(c.abs().max())
        c = c + max(1e-9 * scale, 1e-300) * torch.eye(3, dtype=torch.float64)
        prec = torch.linalg.inv(c).to(device=self.xs.device)
        m = m.to(device=self.xs.device)
        dx = self.xs.double() - m[0]
        dy = self.ys.double() - m[1]
        dt = wrap_angle(self.thetas.double() - m[2])
        d = torch.stack(torch.broadcast_tensors(dx[None, None, :], dy[None, :, None], dt[:, None, None]), -1)
        self.log_belief = (-0.5 * torch.einsum("...i,ij,...j->...", d, prec, d)).to(self.xs.dtype)
        self._mask_and_normalise()

    def probabilities(self) -> Tensor:
        """``(T, Y, X)`` normalised belief."""
        return torch.exp(self.log_belief)

    # ------------------------------------------------------------------ motion update
    def predict(self, odom_prev: Tensor, odom_now: Tensor) -> None:
        """Shift each heading layer by the odometry translation, shift headings, blur.

        ``odom_prev``, ``odom_now``: odometry poses ``(3,)`` in any frame, finite, coordinates
        within :data:`gbptorch.motion.MAX_ODOMETRY` (``ValueError`` naming the argument). A
        motion that carries all the belief off the grid re-initialises it uniformly (with a
        warning and ``last_update["reinitialized"]``)."""
        dt = self.xs.dtype
        odom_prev = check_odometry(odom_prev, "odom_prev").to(torch.float64)
        odom_now = check_odometry(odom_now, "odom_now").to(torch.float64)
        if odom_prev.shape != (3,) or odom_now.shape != (3,):
            raise ValueError(f"odom_prev and odom_now must be (3,) poses, got {tuple(odom_prev.shape)} "
                             f"and {tuple(odom_now.shape)}")
        inc = self.motion.increment(odom_prev, odom_now)
        rot1, trans, rot2 = float(inc.rot1), float(inc.trans), float(inc.rot2)
        var_rot1, var_trans, var_rot2 = float(inc.var_rot1), float(inc.var_trans), float(inc.var_rot2)
        p = torch.exp(self.log_belief - self.log_belief.max())  # (T, Y, X), max = 1
        t, ny, nx = p.shape
        # 1) translate each heading layer: out(q) = in(q - d_k), bilinear via grid_sample; the
        #    motion model's reversed share (reverse_probability) moves by -trans
        head = self.thetas.double() + rot1
        ix = torch.arange(nx, device=p.device, dtype=dt)
        iy = torch.arange(ny, device=p.device, dtype=dt)

        def translate(p: Tensor, step: float) -> Tensor:
            dx_cells = (step * torch.cos(head) / self.cell_size).to(dt)
            dy_cells = (step * torch.sin(head) / self.cell_size).to(dt)
            gx = (ix[None, None, :] - dx_cells[:, None, None]) * (2.0 / max(nx - 1, 1)) - 1.0
            gy = (iy[None, :, None] - dy_cells[:, None, None]) * (2.0 / max(ny - 1, 1)) - 1.0
            sample_grid = torch.stack(torch.broadcast_tensors(gx, gy), dim=-1)  # (T, Y, X, 2)
            return F.grid_sample(p[:, None], sample_grid, mode="bilinear", padding_mode="zeros",
                                 align_corners=True)[:, 0]

        w = float(getattr(self.motion, "reverse_probability", 0.0))
        p = translate(p, trans) if w == 0 or trans == 0 else (1 - w) * translate(p, trans) + w * translate(p, -trans)
        sxy = math.sqrt(var_trans + trans ** 2 * var_rot1) / self.cell_size
        sth = math.sqrt(var_rot1 + var_rot2) / self.dtheta
        self.last_update = {"rot1": rot1, "trans": trans, "rot2": rot2, "sigma_xy_cells": sxy,
                            "sigma_theta_cells": sth, "reinitialized": False}
        if not bool((p > 0).any()):
            warnings.warn(f"HistogramFilter.predict: the motion (trans {trans:.3g} m) carried all the belief off "
                          f"the grid; re-initialised uniformly over free space", RuntimeWarning, stacklevel=2)
            self.last_update["reinitialized"] = True
            self.initialize_uniform()
            return
        # 2) rotate: heading layer k moves to k + (rot1 + rot2) / dtheta (circular, linear interp.)
        shift = (rot1 + rot2) / self.dtheta
        lo = math.floor(shift)
        frac = shift - lo
        p = (1 - frac) * torch.roll(p, lo, 0) + frac * torch.roll(p, lo + 1, 0)
        # 3) blur with the motion noise (separable Gaussian, cut at the grid's extent: offsets
        #    beyond it move mass off the grid anyway; circular in heading, capped at a full circle)
        kxy = _gaussian_kernel(sxy, p.device, dt, max_half=max(nx, ny) - 1)
        if kxy.numel() > 1:
            r = kxy.numel() // 2
            q = p.reshape(t * ny, 1, nx)
            p = F.conv1d(F.pad(q, (r, r)), kxy.view(1, 1, -1)).reshape(t, ny, nx)
            q = p.permute(0, 2, 1).reshape(t * nx, 1, ny)
            p = F.conv1d(F.pad(q, (r, r)), kxy.view(1, 1, -1)).reshape(t, nx, ny).permute(0, 2, 1)
        p = _circular_blur(p, sth)
        self.last_update["kernel_taps_xy"] = int(kxy.numel())
        if not math.isfinite(self._mask_and_normalise(torch.log(p.clamp(min=0).contiguous()))):
            warnings.warn("HistogramFilter.predict: no belief left on free cells after the motion; re-initialised "
                          "uniformly over free space", RuntimeWarning, stacklevel=2)

    # ------------------------------------------------------------------ measurement update
    def update(self, scan: LaserScan) -> UpdateInfo:
        """Add ``log p(z | X_c)`` for every (non-negligible, free) cell and renormalise; returns an
        :class:`~gbptorch.filters.UpdateInfo` (``log_marginal``: ``log sum_c b_c p(z | X_c)``,
        ``evaluated_cells``, ``reinitialized``, ``nonfinite``). The ``(T, Y, X)`` log-likelihoods
        used (skipped cells: the smallest finite one; NaN, ``+inf`` and ``-inf`` cells: ``-inf``,
        weight 0, the first two with a warning) are kept in :attr:`last_log_likelihood`, and
        ``last_update`` (a dict) records ``evaluated_cells`` and ``reinitialized``."""
        self.num_updates += 1
        flat = self.log_belief.reshape(-1)
        active = torch.isfinite(flat)
        if self.belief_threshold > 0:
            active &= flat >= flat.max() + math.log(self.belief_threshold)
        idx = torch.nonzero(active).squeeze(1)
        poses = self.cell_poses()[idx]
        extent = torch.tensor([self.cell_size, self.cell_size, self.dtheta], dtype=poses.dtype, device=poses.device)
        parts = [check_log_likelihoods(self.model.region_log_likelihood(
                     scan, poses[i:i + self.chunk_size], extent, self.samples, generator=self.generator,
                     region="uniform"), min(self.chunk_size, poses.shape[0] - i), "model.region_log_likelihood")
                 for i in range(0, poses.shape[0], self.chunk_size)]
        ll_active = torch.cat(parts).to(torch.float64) if parts else flat.new_empty(0, dtype=torch.float64)
        warn_invalid_log_likelihoods(ll_active, "cells")
        kinds = self.degenerate.check(ll_active, informative_model=not isinstance(self.model, UniformModel), scan=scan)
        finite = torch.isfinite(ll_active)
        info = UpdateInfo(step=self.num_updates, evaluated_cells=int(idx.numel()),
                          nonfinite=int((torch.isnan(ll_active) | torch.isposinf(ll_active)).sum()))
        if kinds:
            info.details["degenerate"] = kinds
        if not bool(finite.any()):
            self.last_update = {"evaluated_cells": int(idx.numel()), "reinitialized": True}
            self.initialize_uniform()
            self.last_log_likelihood = torch.zeros_like(self.log_belief)
            info.reinitialized = True
            return info
        floor = float(ll_active[finite].min())
        ll = torch.full(flat.shape, floor, dtype=torch.float64, device=flat.device)  # skipped cells
        ll[idx] = torch.where(finite, ll_active, torch.full_like(ll_active, -math.inf))  # NaN, +-inf: weight 0
        self.last_update = {"evaluated_cells": int(idx.numel()), "reinitialized": False}
        total = self._mask_and_normalise((flat.to(torch.float64) + ll).reshape(self.log_belief.shape))
        info.reinitialized = bool(self.last_update["reinitialized"])
        info.log_marginal = total if math.isfinite(total) else None
        self.last_log_likelihood = ll.to(flat.dtype).reshape(self.log_belief.shape)
        return info

    def step(self, odom_prev: Tensor, odom_now: Tensor, scan: LaserScan) -> UpdateInfo:
        """``predict`` then ``update``."""
        self.predict(odom_prev, odom_now)
        return self.update(scan)

    def run(self, odometry: Tensor, scans, index=None) -> Tensor:
        """Filter along a log from the current belief, as :meth:`ParticleFilter.run`: update with
        scan ``index[0]``, then for each next index predict with the odometry between the two
        indices and update. Returns the ``(len(index), 3)`` float64 estimates."""
        steps = run_steps(odometry, scans, index, "scans")
        est = []
        for k, i in enumerate(steps):
            if k:
                self.predict(odometry[steps[k - 1]], odometry[i])
            self.update(scans[i])
            est.append(self.estimate()[0].to(torch.float64))
        return torch.stack(est)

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

    def fraction_within(self, pose: Tensor, radius: float) -> float:
        """Belief mass of the cells whose centre lies within ``radius`` m of ``pose``."""
        cells = self.cell_poses()
        p = self.probabilities().reshape(-1)
        radius = number(radius, "radius (m)", finite=False)
        pose = torch.as_tensor(pose).to(cells)
        d = torch.linalg.vector_norm(cells[:, :2] - pose[:2], dim=-1)
        return float((p * (d <= radius).to(p.dtype)).sum())

    def mode(self) -> Tensor:
        """The most probable cell's centre pose ``(3,)``."""
        return self.cell_poses()[int(torch.argmax(self.log_belief))]
