"""The uniform baseline: every pose explains a scan equally well.

Math:
    Each valid beam (a hit or a max-range reading, REP 117) is uniform on ``[0, range_max]``:
    ``p(z_b | x) = 1 / range_max``, so ``log p(z | x) = -B_valid * log(range_max)`` for every pose ``x``,
    with ``B_valid`` the number of valid beams of the scan scored at that pose and ``range_max`` the
    scan's ``range_max`` (or the model's ``range_max`` when given). Invalid beams (NaN, -Inf,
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
from gbptorch.validation import optional_number

__all__ = ["UniformModel"]


class UniformModel(MeasurementModel):
    """Constant log-likelihood ``-B_valid * log(range_max)``.

    Args:
        range_max: the range bound in metres; ``None`` (default) uses each scan's ``range_max``.
        sensor_offset: the sensor's pose on the robot (unused: the value does not depend on it).

    Example:
        >>> scan = LaserScan(torch.tensor([1.0, float("nan"), 2.0]), torch.tensor([-0.1, 0.0, 0.1]), 0.0, 10.0)
        >>> UniformModel().log_likelihood(scan, torch.zeros(2, 3))
        tensor([-4.6052, -4.6052])
    """

    def __init__(self, range_max: Optional[float] = None, sensor_offset: Optional[Sequence[float]] = None) -> None:
        super().__init__(sensor_offset)
        self.range_max = optional_number(range_max, "range_max", low=0.0, low_open=True)

    def log_likelihood(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``log p(z | x)`` for robot poses ``poses (P, 3)`` (world) -> ``(P,)`` in the poses' dtype."""
        self.check_inputs(scan, poses)
        _, valid, _ = scan_beams(scan, poses)  # (R, B)
        range_max = scan.range_max if self.range_max is None else self.range_max
        n_valid = valid.sum(dim=-1).to(poses.dtype)  # (R,)
        return (-math.log(range_max) * n_valid).expand(poses.shape[0]).clone()

    scores_casts = True

    def region_log_likelihood_from_casts(self, scans: LaserScan, casts: Tensor) -> Tensor:
        """``(T, C)`` float64: every region scores ``-B_valid(t) log(range_max)`` (the casts only
        give ``C``)."""
        scans, casts = self.check_casts(scans, casts)
        range_max = scans.range_max if self.range_max is None else self.range_max
        n_valid = scans.valid.sum(dim=-1).to(torch.float64)  # (T,)
        return (-math.log(range_max) * n_valid)[:, None].expand(-1, casts.shape[0]).clone()
