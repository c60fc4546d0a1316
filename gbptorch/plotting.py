"""Matplotlib helpers: maps, poses, beams, and experiment curves (world frame, metres)."""

from __future__ import annotations

from typing import Optional, Sequence

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.transforms import Affine2D  # noqa: E402

from gbptorch.maps.grid import CellState, OccupancyGrid  # noqa: E402

__all__ = ["plot_map", "plot_poses", "plot_beams", "plot_curves", "save_figure"]


def plot_map(grid: OccupancyGrid, ax: Optional[plt.Axes] = None) -> plt.Axes:
    """Draw the grid in world coordinates (occupied black, free white, unknown grey); a map
    origin with yaw is drawn rotated, exactly."""
    if ax is None:
        _, ax = plt.subplots(figsize=(8, 6))
    states = grid.states.cpu().numpy()
    img = np.full(states.shape, 1.0)
    img[states == CellState.UNKNOWN] = 0.75
    img[states == CellState.OCCUPIED] = 0.0
    h, w = states.shape
    ox, oy, yaw = grid.origin
    im = ax.imshow(img, cmap="gray", vmin=0, vmax=1, origin="lower", interpolation="nearest",
                   extent=(0, w * grid.resolution, 0, h * grid.resolution))
    im.set_transform(Affine2D().rotate(yaw).translate(ox, oy) + ax.transData)
    xmin, xmax, ymin, ymax = grid.world_bounds()
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(grid.name)
    return ax


def plot_poses(ax: plt.Axes, poses: torch.Tensor, color: str = "tab:red", length: float = 0.4,
               label: Optional[str] = None, **kw) -> None:
    """Arrows for poses ``(P, 3)``."""
    p = poses.detach().cpu().double().numpy().reshape(-1, 3)
    ax.quiver(p[:, 0], p[:, 1], np.cos(p[:, 2]) * length, np.sin(p[:, 2]) * length, color=color,
              angles="xy", scale_units="xy", scale=1, width=0.004, label=label, **kw)


def plot_beams(ax: plt.Axes, pose: torch.Tensor, angles: torch.Tensor, ranges: torch.Tensor,
               range_max: float, color: str = "tab:blue", max_color: str = "tab:orange",
               valid: Optional[torch.Tensor] = None) -> None:
    """Beams of one scan from the sensor pose ``(3,)``: end points of hits, lines for all valid
    beams; max-range readings (``+inf`` or ``>= range_max``) drawn at ``range_max`` in ``max_color``."""
    x, y, th = [float(v) for v in pose.detach().cpu().double()]
    a = angles.detach().cpu().double().numpy() + th
    r = ranges.detach().cpu().double().numpy()
    ok = np.ones_like(r, dtype=bool) if valid is None else valid.detach().cpu().numpy()
    is_max = r >= range_max
    rr = np.where(is_max, range_max, r)
    ex, ey = x + rr * np.cos(a), y + rr * np.sin(a)
    for sel, col in ((ok & ~is_max, color), (ok & is_max, max_color)):
        if sel.any():
            segs = np.stack([np.stack([np.full(sel.sum(), x), ex[sel]], 1),
                             np.stack([np.full(sel.sum(), y), ey[sel]], 1)], 1)
            ax.plot(segs[:, 0].T, segs[:, 1].T, color=col, lw=0.3, alpha=0.5)
            ax.plot(ex[sel], ey[sel], ".", color=col, ms=2)


def plot_curves(ax: plt.Axes, curves: dict, xlabel: str = "", ylabel: str = "", markers: bool = False,
                logx: bool = False, logy: bool = False, band: bool = True) -> plt.Axes:
    """Curves with confidence intervals: ``curves = {label: (x, y, low, high)}`` (``low`` and
    ``high`` may be ``None``). Intervals are drawn as shaded bands (``band``) or error bars."""
    for i, (label, (x, y, lo, hi)) in enumerate(curves.items()):
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        color = f"C{i % 10}"
        ax.plot(x, y, "-o" if markers else "-", color=color, label=str(label), ms=4, lw=1.5)
        if lo is not None and hi is not None:
            lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
            if band and x.size > 1:
                ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)
            else:
                yerr = np.clip(np.stack([y - lo, hi - y]), 0.0, None)
                ax.errorbar(x, y, yerr=yerr, fmt="none", ecolor=color, capsize=3)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(fontsize=8)
    return ax


def save_figure(fig: plt.Figure, path) -> None:
    """Save and close a figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
