"""SE(2) geometry, batched over leading dimensions.

Convention:
    A pose is ``(x, y, theta)`` in metres and radians, ``theta`` counter-clockwise from the +x
    axis and wrapped to ``[-pi, pi)``. Every function broadcasts over leading dimensions:
    ``poses (..., 3)``, ``points (..., 2)``. ``compose(a, b)`` is ``a ⊕ b``: the pose ``b``,
    expressed in the frame of ``a``, mapped into the frame ``a`` is expressed in. For example,
    ``compose((1, 0, pi/2), (1, 0, 0)) == (1, 1, pi/2)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "wrap_angle",
    "compose",
    "inverse",
    "relative",
    "transform_points",
    "sensor_to_world",
    "circular_mean",
]


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles (any shape) to ``[-pi, pi)``."""
    two_pi = 2.0 * math.pi
    wrapped = torch.remainder(angle + math.pi, two_pi) - math.pi
    # remainder can round up to exactly pi for inputs just below -pi; fold it back.
    return torch.where(wrapped >= math.pi, wrapped - two_pi, wrapped)


def _check_pose(pose: Tensor, name: str) -> None:
    if pose.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) (x, y, theta), got {tuple(pose.shape)}")


def compose(a: Tensor, b: Tensor) -> Tensor:
    """``a ⊕ b`` for poses ``a (..., 3)`` and ``b (..., 3)`` (broadcast) -> ``(..., 3)``."""
    _check_pose(a, "a")
    _check_pose(b, "b")
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    th = wrap_angle(a[..., 2] + b[..., 2])
    return torch.stack(torch.broadcast_tensors(x, y, th), dim=-1)


def inverse(a: Tensor) -> Tensor:
    """``a⁻¹`` for poses ``(..., 3)``: ``compose(a, inverse(a)) == 0``."""
    _check_pose(a, "a")
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = s * a[..., 0] - c * a[..., 1]
    return torch.stack([x, y, wrap_angle(-a[..., 2])], dim=-1)


def relative(a: Tensor, b: Tensor) -> Tensor:
    """The pose of ``b`` in the frame of ``a``: ``a⁻¹ ⊕ b`` (both ``(..., 3)``)."""
    return compose(inverse(a), b)


def transform_points(pose: Tensor, points: Tensor) -> Tensor:
    """Map ``points (..., 2)`` from the frame of ``pose (..., 3)`` into its parent frame."""
    _check_pose(pose, "pose")
    if points.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., 2), got {tuple(points.shape)}")
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    x = pose[..., 0] + c * points[..., 0] - s * points[..., 1]
    y = pose[..., 1] + s * points[..., 0] + c * points[..., 1]
    return torch.stack([x, y], dim=-1)


def sensor_to_world(robot_poses: Tensor, sensor_offset: Tensor | None) -> Tensor:
    """Sensor poses in the world for robot poses ``(..., 3)`` and the sensor's pose on the
    robot ``sensor_offset (3,)`` (``None`` or zeros: the sensor sits at the robot origin)."""
    if sensor_offset is None:
        return robot_poses
    offset = torch.as_tensor(sensor_offset, dtype=robot_poses.dtype, device=robot_poses.device)
    if not torch.any(offset != 0):
        return robot_poses
    return compose(robot_poses, offset)


def circular_mean(angles: Tensor, weights: Tensor | None = None, dim: int = -1) -> Tensor:
    """Weighted circular mean ``atan2(sum w sin, sum w cos)`` along ``dim``, in ``[-pi, pi)``."""
    if weights is None:
        weights = torch.ones_like(angles)
    s = (weights * torch.sin(angles)).sum(dim)
    c = (weights * torch.cos(angles)).sum(dim)
    return wrap_angle(torch.atan2(s, c))
