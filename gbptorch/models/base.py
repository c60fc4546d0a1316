"""The one interface every measurement model implements.

Convention:
    ``log_likelihood(scan, poses (P, 3)) -> (P,)``: ``log p(z | x)`` for each robot pose ``x``
    (world frame). ``scan.ranges`` is either one scan ``(B,)`` scored at every pose, or one scan
    per pose ``(P, B)``. The sensor sits at ``sensor_offset`` (x, y, theta) on the robot.
    Models are ``torch.nn.Module``s: parameters and buffers move with ``.to(device)`` and are
    saved in ``state_dict()``; fitting is a separate function next to each model.

Inputs:
    Every public method of a model that takes ``poses`` (``log_likelihood``,
    ``region_log_likelihood``, ``sensor_poses`` and each subclass's own, e.g. the beam model's
    ``expected_ranges``) accepts tensors, numpy arrays and lists: float32 / float64 are kept
    (numpy float64 stays float64, lists become float32), integers become float32, and bool,
    complex, float16 and bfloat16 poses raise ``TypeError`` naming the argument and the dtype
    (:func:`~gbptorch.raycast.base.as_poses`; numpy and list poses go to the model's device).
    Subclasses get this by being subclasses: the methods are wrapped when the class is created.
    :meth:`MeasurementModel.check_inputs` then checks shapes (poses ``(P, 3)``, finite) and
    re-validates the scan (:meth:`~gbptorch.scans.LaserScan.validate`: ranges and angles of one
    length, finite and increasing angles), raising ``ValueError`` naming the argument.
"""

from __future__ import annotations

import functools
import inspect
import math
from abc import ABC, abstractmethod
from typing import Any, Optional, Sequence, Union

import torch
from torch import Tensor, nn

from gbptorch.geometry import sensor_to_world, wrap_angle
from gbptorch.raycast.base import accepts_poses, as_poses
from gbptorch.scans import LaserScan
from gbptorch.validation import integer, tensor

__all__ = ["MeasurementModel", "check_finite_poses", "revalidate", "sample_region_poses", "scan_beams"]

Extent = Union[float, Sequence[float], Tensor]


def sample_region_poses(
    poses: Tensor,
    extent: Extent,
    samples: int,
    region: str = "uniform",
    generator: Optional[torch.Generator] = None,
) -> Tensor:
    """Poses drawn in the region around each pose: ``poses (P, 3) -> (P, S, 3)``.

    ``region="uniform"``: uniform in the box ``pose ± extent / 2`` (``extent`` = the full cell
    size ``(dx, dy, dtheta)``); ``region="gaussian"``: ``pose + extent * N(0, I)`` (``extent`` =
    standard deviations). A scalar ``extent`` applies to x and y, with the heading unchanged.
    """
    samples = integer(samples, "samples", low=1)
    poses = as_poses(poses)
    ext = tensor(extent, "extent", dtype=poses.dtype, device=poses.device)  # finite
    if ext.dim() == 0:
        ext = torch.stack([ext, ext, torch.zeros_like(ext)])
    if ext.shape[-1] != 3:
        raise ValueError(f"extent must be a scalar or (3,) / (P, 3), got {tuple(ext.shape)}")
    p = poses.shape[0]
    shape = (p, samples, 3)
    dev = generator.device if generator is not None else poses.device
    if region == "uniform":
        noise = torch.rand(shape, generator=generator, device=dev, dtype=poses.dtype).to(poses.device) - 0.5
    elif region == "gaussian":
        noise = torch.randn(shape, generator=generator, device=dev, dtype=poses.dtype).to(poses.device)
    else:
        raise ValueError(f"region must be 'uniform' or 'gaussian', got {region!r}")
    out = poses[:, None, :] + noise * (ext[:, None, :] if ext.dim() == 2 else ext)
    return torch.cat([out[..., :2], wrap_angle(out[..., 2:])], dim=-1)


def check_finite_poses(poses: Tensor) -> None:
    """Raise ``ValueError`` naming the first pose ``(P, 3)`` with a NaN / infinite entry (such a
    pose has no map cell: casters and distance lookups would fail with an index error)."""
    finite = torch.isfinite(poses).all(dim=-1)
    if not bool(finite.all()):
        i = int((~finite).nonzero()[0, 0])
        raise ValueError(f"poses must be finite: pose {i} is {poses[i].tolist()}")


def _model_device(model) -> Optional[torch.device]:
    """Where numpy / list poses go: the device of the model's ``sensor_offset`` buffer."""
    offset = getattr(model, "sensor_offset", None)
    return offset.device if isinstance(offset, Tensor) else None


#: ``accepts_poses`` for model methods: numpy / list poses go to the model's device
_pose_method = functools.partial(accepts_poses, device=_model_device)


class MeasurementModel(nn.Module, ABC):
    """Base class of all range-finder / feature measurement models.

    Args:
        sensor_offset: the sensor's pose ``(x, y, theta)`` on the robot (default: at the origin).

    Every public method with a ``poses`` argument, here and in subclasses, takes tensors, numpy
    arrays and lists (see the module docstring's input policy).
    """

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        for name, attr in list(cls.__dict__.items()):
            if name.startswith("_") or not inspect.isfunction(attr):
                continue
            wrapped = _pose_method(attr)
            if wrapped is not attr:
                setattr(cls, name, wrapped)

    def __init__(self, sensor_offset: Optional[Sequence[float]] = None) -> None:
        super().__init__()
        offset = (torch.zeros(3) if sensor_offset is None else
                  tensor(sensor_offset, "sensor_offset (x, y, theta)", shape=(3,), dtype=torch.float32))
        self.register_buffer("sensor_offset", offset)

    @_pose_method
    def sensor_poses(self, poses: Tensor) -> Tensor:
        """World sensor poses ``(P, 3)`` for robot poses ``(P, 3)``."""
        return sensor_to_world(poses, self.sensor_offset.to(poses))

    @staticmethod
    def check_inputs(scan: LaserScan, poses: Tensor) -> None:
        """Shared argument checks: ``poses`` a float32 / float64 ``(P, 3)`` array of finite
        poses, ``scan`` a valid :class:`LaserScan` (re-validated: its fields may have been
        edited since it was built) with ranges ``(B,)`` or ``(P, B)``.

        Raises:
            TypeError: ``scan`` is not a LaserScan, or ``poses`` has an unsupported dtype.
            ValueError: a shape or value is wrong (the message names the argument).
        """
        revalidate(scan, LaserScan, "scan")
        poses = as_poses(poses)
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        check_finite_poses(poses)
        if scan.ranges.dim() == 2 and scan.ranges.shape[0] != poses.shape[0]:
            raise ValueError(
                f"scan.ranges (P, B) must have one scan per pose: ranges {tuple(scan.ranges.shape)}, "
                f"poses {tuple(poses.shape)}")
        if scan.ranges.dim() > 2:
            raise ValueError(f"scan.ranges must be (B,) or (P, B), got {tuple(scan.ranges.shape)}")

    @abstractmethod
    def log_likelihood(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``log p(z | x)`` for robot poses ``(P, 3)`` -> ``(P,)``."""

    def prepare(self) -> None:
        """Build whatever the model precomputes (announced), before a filter's first update;
        filters call it once. Models without precomputation: nothing."""

    def calibrate(self, scans: LaserScan, poses: Tensor, source: str = "the scans") -> dict:
        """Learn the settings that differ from robot to robot from ``scans (N, B)`` at known or
        estimated ``poses (N, 3)`` (e.g. a run's first scans at the filter's estimates), in
        place; returns the learned values (``{}``: nothing to learn, the default). ``source``
        names the data in messages."""
        return {}

    @_pose_method
    def region_log_likelihood(
        self,
        scan: LaserScan,
        poses: Tensor,
        extent: Extent,
        samples: int = 32,
        generator: Optional[torch.Generator] = None,
        region: str = "uniform",
    ) -> Tensor:
        """``log p(z | X)`` for the region ``X`` around each pose ``(P, 3)`` -> ``(P,)``.

        Point models: ``log (1/S) sum_s p(z | x_s)`` over ``S = samples`` poses from
        :func:`sample_region_poses` (computed with logsumexp)."""
        self.check_inputs(scan, poses)
        p = poses.shape[0]
        xs = sample_region_poses(poses, extent, samples, region, generator)  # (P, S, 3)
        scan = self.repeat_per_pose(scan, p, samples)
        ll = self.log_likelihood(scan, xs.reshape(p * samples, 3)).reshape(p, samples)
        return torch.logsumexp(ll, dim=1) - math.log(samples)

    #: whether :meth:`region_log_likelihood_from_casts` scores precomputed ray casts
    scores_casts: bool = False

    def region_log_likelihood_from_casts(self, scans: LaserScan, casts: Tensor) -> Tensor:
        """``log p(z_t | X_c)`` ``(T, C)`` for scans ``ranges (T, B)`` (or one scan ``(B,)``:
        ``(1, C)``) and the ray casts ``casts (C, S, B)`` at ``scans.angles`` of ``S`` sensor
        poses sampled in each region ``X_c``, so a study that scores many scans against the same
        regions casts once (the KL-D study). Models that cast (beam, GBP) and the uniform
        baseline implement it (``scores_casts``); the others score poses (raise
        ``NotImplementedError``: use :meth:`region_log_likelihood`)."""
        raise NotImplementedError(f"{type(self).__name__} scores poses, not ray casts: use region_log_likelihood")

    @staticmethod
    def check_casts(scans: LaserScan, casts: Tensor) -> tuple[LaserScan, Tensor]:
        """Shared checks of :meth:`region_log_likelihood_from_casts`: ``scans`` a LaserScan with
        ranges ``(T, B)`` (a ``(B,)`` scan becomes ``(1, B)``), ``casts`` a finite ``(C, S, B)``
        tensor. Returns ``(scans, casts)``."""
        if not isinstance(scans, LaserScan):
            raise TypeError(f"scans must be a LaserScan, got {type(scans).__name__}")
        casts = torch.as_tensor(casts)
        if casts.dim() != 3:
            raise ValueError(f"casts must be (C, S, B), got {tuple(casts.shape)}")
        if scans.ranges.dim() == 1:
            scans = LaserScan(scans.ranges[None], scans.angles, scans.range_min, scans.range_max)
        if scans.ranges.dim() != 2 or scans.num_beams != casts.shape[-1]:
            raise ValueError(f"scans.ranges (T, B) and casts (C, S, B) must have the same beams: "
                             f"{tuple(scans.ranges.shape)} vs {tuple(casts.shape)}")
        if not bool(torch.isfinite(casts).all()):
            raise ValueError("casts must be finite (a caster returned NaN or Inf)")
        return scans, casts

    def repeat_per_pose(self, scan, num_poses: int, samples: int):
        """The observation for ``num_poses * samples`` poses (pose-major, as
        ``sample_region_poses(...).reshape(-1, 3)``): a per-pose observation ``(P, B)`` has each
        row repeated ``samples`` times -> ``(P * S, B)``; a shared observation ``(B,)`` is
        returned unchanged. Models with another observation type (e.g. landmarks) override it."""
        if isinstance(scan, LaserScan) and scan.ranges.dim() == 2:
            ranges = scan.ranges[:, None, :].expand(num_poses, samples, -1).reshape(num_poses * samples, -1)
            return LaserScan(ranges, scan.angles, scan.range_min, scan.range_max)
        return scan


def revalidate(obj: Any, cls: type, name: str, wrong_type: Optional[str] = None) -> None:
    """Check that ``obj`` is a ``cls`` (``TypeError``: ``wrong_type``, default ``"<name> must be a
    <cls>"``, plus the type found) and re-run its ``validate()`` (its fields may have been edited
    since it was built): its ``TypeError`` / ``ValueError`` comes back prefixed with ``name``."""
    if not isinstance(obj, cls):
        raise TypeError(f"{wrong_type or f'{name} must be a {cls.__name__}'}, got {type(obj).__name__}")
    try:
        obj.validate()
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"{name}: {exc}") from None


def scan_beams(scan: LaserScan, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The REP-117 view of a scan, in the dtype and on the device of ``like``.

    Returns ``(ranges, valid, is_max)``, each ``(R, B)`` with ``R = 1`` for a shared scan
    ``(B,)`` and ``R = P`` for per-pose scans ``(P, B)``: ``ranges`` are
    :attr:`LaserScan.clean_ranges` (max-range readings set to ``range_max``; invalid beams set to
    ``range_max`` too, so every entry is finite), ``valid`` marks the beams a model uses (hits and
    max-range readings), ``is_max`` the valid max-range readings.
    """
    ranges = scan.clean_ranges.to(dtype=like.dtype, device=like.device)
    valid = scan.valid.to(like.device)
    is_max = (scan.is_max & scan.valid).to(like.device)
    if ranges.dim() == 1:
        ranges, valid, is_max = ranges[None], valid[None], is_max[None]
    return ranges, valid, is_max
