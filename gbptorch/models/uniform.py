"""The uniform baseline: every pose explains a scan equally well.

Math:
    Each valid beam (a hit or a max-range reading, REP 117) is uniform on ``[0, z_max]``:
    ``p(z_b | x) = 1 / z_max``, so ``log p(z | x) = -B_valid * log(z_max)`` for every pose ``x``,
    with ``B_valid`` the number of valid beams of the scan scored at that pose and ``z_max`` the
    scan's ``range_max`` (or the model's ``max_range`` when given). Invalid beams (NaN, -Inf,
    below ``range_min``) are dropped, so a scan without valid beams scores 0.

This is the paper's "uniform" baseline of the KL-D study: its posterior over poses is flat.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor

from gbptorch.models.base import MeasurementModel, scan_beams
from gbptorch.scans import LaserScan

__all__ = ["UniformModel"]


class UniformModel(MeasurementModel):
    """Constant log-likelihood ``-B_valid * log(z_max)``.

    Args:
        max_range: ``z_max`` in metres; ``None`` (default) uses each scan's ``range_max``.
        sensor_offset: the sensor's pose on the robot (unused: the value does not depend on it).

    Example:
        >>> scan = LaserScan(torch.tensor([1.0, float("nan"), 2.0]), torch.tensor([-0.1, 0.0, 0.1]), 0.0, 10.0)
        >>> UniformModel().log_likelihood(scan, torch.zeros(2, 3))
        tensor([-4.6052, -4.6052])
    """

    def __init__(self, max_range: Optional[float] = None, sensor_offset: Optional[Sequence[float]] = None) -> None:
        super().__init__(sensor_offset)
        if max_range is not None and not (math.isfinite(max_range) and max_range > 0):
            raise ValueError(f"max_range must be a positive finite number, got {max_range}")
        self.max_range = None if max_range is None else float(max_range)

    def log_likelihood(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``log p(z | x)`` for robot poses ``poses (P, 3)`` (world) -> ``(P,)`` in the poses' dtype."""
        self.check_inputs(scan, poses)
        _, valid, _ = scan_beams(scan, poses)  # (R, B)
        z_max = scan.range_max if self.max_range is None else self.max_range
        n_valid = valid.sum(dim=-1).to(poses.dtype)  # (R,)
        return (-math.log(z_max) * n_valid).expand(poses.shape[0]).clone()
