"""Laser scans with ROS REP 117 semantics.

Convention:
    ``ranges (..., B)`` in metres, ``angles (B,)`` in radians relative to the sensor heading,
    strictly increasing (counter-clockwise, right to left as in ROS/CARMEN). Leading dims of
    ``ranges`` index scans (time steps, test scans, or one scan per pose).

REP 117 (how every model reads a beam):

=====================  ==========================================================
reading                meaning
=====================  ==========================================================
NaN                    erroneous: masked out (``valid`` is False)
+Inf                   no return within range: a max-range reading (``is_max``)
-Inf, or < range_min   too close: masked out (never turned into max range)
finite > range_max     clamped to ``range_max``, a max-range reading
=====================  ==========================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from gbptorch.validation import integer, number

__all__ = ["LaserScan", "beam_angles"]


def beam_angles(num_beams: int, fov: float = math.pi, dtype=torch.float32, device=None) -> Tensor:
    """``(B,)`` evenly spaced angles covering ``fov`` symmetrically, e.g. 181 beams over 180°
    give -90°..90° in 1° steps (``fov`` includes both end beams)."""
    num_beams = integer(num_beams, "num_beams", low=1)
    fov = number(fov, "fov (radians)", low=0.0, low_open=num_beams > 1)
    if num_beams == 1:
        return torch.zeros(1, dtype=dtype, device=device)
    return torch.linspace(-fov / 2, fov / 2, num_beams, dtype=dtype, device=device)


def _real_tensor(value, name: str, device=None) -> Tensor:
    """``value`` as a tensor of real numbers: bool (True is not 1 m) and complex values (the
    imaginary part would be dropped) are rejected, as are strings and other objects."""
    try:
        t = value if isinstance(value, Tensor) else torch.as_tensor(value, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"{name} must be an array of real numbers, got {type(value).__name__}: {exc}") from None
    if t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{name} must be real numbers (a floating-point tensor), got dtype {t.dtype}")
    return t if device is None else t.to(device)


@dataclass
class LaserScan:
    """One or many planar laser scans sharing beam angles.

    Args:
        ranges: ``(..., B)`` raw ranges in metres (NaN / ±Inf allowed, see module docstring).
        angles: ``(B,)`` beam angles in the sensor frame, strictly increasing.
        range_min: smallest valid range (m).
        range_max: largest range (m); the max-range reading.

    Example:
        >>> scan = LaserScan(torch.tensor([1.0, float("inf"), float("nan")]),
        ...                  torch.tensor([-0.1, 0.0, 0.1]), 0.05, 10.0)
        >>> scan.valid.tolist(), scan.is_max.tolist()
        ([True, True, False], [False, True, False])
    """

    ranges: Tensor
    angles: Tensor
    range_min: float = 0.0
    range_max: float = 30.0

    def __post_init__(self) -> None:
        self.ranges = _real_tensor(self.ranges, "ranges")
        if not self.ranges.is_floating_point():
            self.ranges = self.ranges.to(torch.get_default_dtype())
        self.angles = _real_tensor(self.angles, "angles", device=self.ranges.device)
        if not self.angles.is_floating_point():
            self.angles = self.angles.to(self.ranges.dtype)
        self.validate()
        self.range_min = float(self.range_min)
        self.range_max = float(self.range_max)

    def validate(self) -> None:
        """Check the scan's invariants (run on construction, and again by every measurement
        model, since the fields of a dataclass can be reassigned or edited in place afterwards).

        Raises:
            TypeError: ``ranges`` or ``angles`` is not a floating-point tensor.
            ValueError: ``angles`` is not 1-D, empty, non-finite or not strictly increasing;
                ``ranges`` and ``angles`` differ in length; or the range limits are invalid.
        """
        for name in ("ranges", "angles"):
            v = getattr(self, name)
            if not (isinstance(v, Tensor) and v.is_floating_point()):
                what = f"dtype {v.dtype}" if isinstance(v, Tensor) else type(v).__name__
                raise TypeError(f"{name} must be a floating-point tensor, got {what}")
        if self.angles.dim() != 1:
            raise ValueError(f"angles must be 1-D (B,), got shape {tuple(self.angles.shape)}")
        if self.angles.numel() == 0:
            raise ValueError("empty scan: angles has no beams")
        if self.ranges.dim() == 0 or self.ranges.shape[-1] != self.angles.shape[0]:
            raise ValueError(
                f"ranges (..., B) and angles (B,) differ in length: ranges {tuple(self.ranges.shape)}, "
                f"angles {tuple(self.angles.shape)}")
        finite = torch.isfinite(self.angles)
        if not bool(finite.all()):
            i = int((~finite).nonzero()[0, 0])
            raise ValueError(f"angles must be finite: angle {i} is {float(self.angles[i])}")
        if self.angles.numel() > 1 and not bool((self.angles[1:] > self.angles[:-1]).all()):
            raise ValueError("angles must be strictly increasing")
        range_max = number(self.range_max, "range_max", finite=False)
        range_min = number(self.range_min, "range_min", finite=False)
        if not (math.isfinite(range_max) and range_max > 0):
            raise ValueError(f"range_max must be a positive finite number, got {self.range_max}")
        if not (math.isfinite(range_min) and 0 <= range_min < range_max):
            raise ValueError(f"need 0 <= range_min < range_max, got {self.range_min}, {self.range_max}")

    # ----------------------------------------------------------------- REP 117 masks
    @property
    def num_beams(self) -> int:
        return int(self.angles.shape[0])

    @property
    def batch_shape(self) -> torch.Size:
        return self.ranges.shape[:-1]

    @property
    def valid(self) -> Tensor:
        """``(..., B)`` bool: beams a model uses (hits and max-range readings)."""
        r = self.ranges
        return ~torch.isnan(r) & (r >= self.range_min)  # -inf and too-close fail the comparison

    @property
    def is_max(self) -> Tensor:
        """``(..., B)`` bool: valid max-range readings (+Inf or >= range_max)."""
        return self.ranges >= self.range_max

    @property
    def is_hit(self) -> Tensor:
        """``(..., B)`` bool: valid readings of an obstacle (valid and not max range)."""
        return self.valid & ~self.is_max

    @property
    def clean_ranges(self) -> Tensor:
        """``(..., B)`` ranges with max-range readings set to ``range_max`` and invalid beams set
        to ``range_max`` too (always read them together with :attr:`valid`)."""
        r = self.ranges.clamp(max=self.range_max)
        return torch.where(self.valid, r, torch.full_like(r, self.range_max))

    # ----------------------------------------------------------------- transforms
    def subsample(self, k: int) -> "LaserScan":
        """Evenly spaced subset of ``k`` beams (amcl's ``max_beams``), first and last kept."""
        b = self.num_beams
        if not 1 <= k <= b:
            raise ValueError(f"cannot subsample {b} beams to {k}")
        if k == b:
            return self
        idx = torch.linspace(0, b - 1, k).round().long().to(self.angles.device)
        return self.select(idx)

    def select(self, index: Tensor) -> "LaserScan":
        """Scan restricted to beams ``index`` (long, increasing)."""
        return LaserScan(self.ranges[..., index], self.angles[index], self.range_min, self.range_max)

    def __getitem__(self, item) -> "LaserScan":
        """Index the leading (scan) dimensions: ``scans[t]`` is one scan."""
        if self.ranges.dim() == 1:
            raise IndexError("a single scan has no leading dimension to index")
        return LaserScan(self.ranges[item], self.angles, self.range_min, self.range_max)

    def __len__(self) -> int:
        if self.ranges.dim() == 1:
            raise TypeError("a single scan has no length; use num_beams")
        return int(self.ranges.shape[0])

    def to(self, device=None, dtype: Optional[torch.dtype] = None) -> "LaserScan":
        return LaserScan(self.ranges.to(device=device, dtype=dtype),
                         self.angles.to(device=device, dtype=dtype), self.range_min, self.range_max)
