"""The ray-caster interface shared by every implementation, and the pose-input policy.

Convention:
    ``cast(poses (P, 3), angles (B,)) -> ranges (P, B)``: ``poses`` are *sensor* poses in the
    world (map) frame, ``angles`` are beam directions relative to the sensor heading (radians),
    ranges are metres from the sensor to the first occupied cell's boundary, clamped to
    ``range_max``. Unknown cells are free unless ``unknown_is_occupied``; a ray starting inside an
    occupied cell returns 0. Off-map space has the state of the unknown cells: by default a ray
    that leaves the map without a hit returns ``range_max``; with ``unknown_is_occupied`` (AMCL's
    range-finder semantics: its ray stops at unknown cells and at the map edge) it stops where it
    leaves the map, and a ray starting off the map returns 0.
    Implementations work on flat rays in the grid frame (:meth:`RayCaster.cast_rays`), so the
    map's origin (including its yaw) is applied exactly once, in :meth:`RayCaster.cast`.

Inputs (:func:`as_poses`, applied by :meth:`RayCaster.cast` of every caster and by every public
method of a measurement model that takes ``poses``):
    ``poses`` and ``angles`` may be tensors, numpy arrays or (nested) lists. Float32 and float64
    are kept (numpy float64 stays float64; Python lists become float32), integer values are
    converted to float32; bool and complex inputs raise ``TypeError`` naming the argument and
    its dtype. Casters also take float16 / bfloat16 poses (the cast runs in float32, the ranges
    come back in the poses' dtype); measurement models reject them (their per-beam arithmetic
    runs in the poses' dtype, where half precision cannot index a map cell). Float64 headings
    and beam angles far outside ``[-pi, pi)`` (beyond :data:`WRAP_BEYOND` = 64 rad, e.g. ``1e9``
    rad) are wrapped to ``[-pi, pi)`` in float64 before anything is converted to float32, so the
    ray points the way the float64 angle says (``cast_rays`` of every caster does the same for
    float64 ``theta``); within 64 rad a float64 angle casts as its float32 value does.

Gradients:
    Casts are not differentiable: the traversals are discrete (integer cell steps, in-place
    state updates), so :meth:`RayCaster.cast` detaches poses and angles that require gradients
    and returns ranges without a gradient (the same values as for detached inputs).
"""

from __future__ import annotations

import functools
import inspect
import math
from abc import ABC, abstractmethod
from typing import Any, Callable, Optional

import numpy as np
import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.validation import boolean, check_finite, number

__all__ = ["RayCaster", "as_poses", "accepts_poses", "clip_rays_to_box", "safe_direction", "wrap_float64_angles",
           "WRAP_BEYOND"]

_FLOATS = (torch.float32, torch.float64)
_HALF = (torch.float16, torch.bfloat16)


# ---------------------------------------------------------------------------- ray geometry
def safe_direction(d: Tensor) -> Tensor:
    """``d`` with zeros replaced by a signed ``1e-20`` (so ``1 / d`` is finite, keeps the sign)."""
    return torch.copysign(torch.clamp(d.abs(), min=1e-20), d)


def clip_rays_to_box(px: Tensor, py: Tensor, dx: Tensor, dy: Tensor, width: float, height: float
                     ) -> tuple[Tensor, Tensor]:
    """Slab test of rays ``p + t d`` (``t >= 0``) against the box ``[0, width] x [0, height]``.

    Returns ``(t_enter, t_exit)`` (same units as ``p``, for a unit ``d``): ``t_enter >= 0`` is
    where the ray is first inside the box (0 for a start inside) and ``t_exit`` where it leaves;
    ``t_exit <= t_enter`` means the ray misses the box. Branch-free (no ``torch.where``, which is
    slow on CPU): an axis-parallel ray gets a huge finite slab interval.
    """
    ivx = 1.0 / safe_direction(dx)
    ivy = 1.0 / safe_direction(dy)
    ax, bx = (0.0 - px) * ivx, (width - px) * ivx
    ay, by = (0.0 - py) * ivy, (height - py) * ivy
    t_enter = torch.maximum(torch.minimum(ax, bx), torch.minimum(ay, by)).clamp_(min=0.0)
    t_exit = torch.minimum(torch.maximum(ax, bx), torch.maximum(ay, by))
    return t_enter, t_exit


#: float64 angles beyond this (rad) are wrapped in float64 before a cast: float32 keeps angles
#: below it to 4e-6 rad (its spacing at 64 is 3.8e-6), far beyond it not at all (1e9 rad in
#: float32 is off by up to 32 rad)
WRAP_BEYOND = 64.0


def wrap_float64_angles(theta: Tensor) -> Tensor:
    """``theta (...)`` with its float64 entries beyond :data:`WRAP_BEYOND` in magnitude wrapped to
    ``[-pi, pi)`` in float64, so that the float32 arithmetic of the casters keeps the ray's
    direction. Float32 / half tensors and float64 tensors within ``WRAP_BEYOND`` (the usual case,
    one reduction) come back unchanged, so a float64 angle that is a float32 value casts as that
    float32 value does."""
    if theta.dtype != torch.float64 or theta.numel() == 0:
        return theta
    top = _abs_max(theta)
    if not top > WRAP_BEYOND:  # NaN (the caller's business) and angles of a few turns: unchanged
        return theta
    return torch.where(theta.abs() > WRAP_BEYOND, wrap_angle(theta), theta)


def as_poses(value: Any, name: str = "poses", device: Optional[torch.device] = None,
             allow_half: bool = False) -> Tensor:
    """``value`` as a float32 / float64 tensor (see the module docstring's input policy).

    Args:
        value: a tensor, a numpy array or a (nested) list / tuple of numbers.
        name: the argument's name, for the error messages.
        device: where numpy arrays and lists go (tensors stay on their device).
        allow_half: keep float16 / bfloat16 tensors (casters) instead of rejecting them.

    Float32 / float64 tensors are returned as they are (no copy); numpy arrays and lists are
    copied (float64 arrays stay float64, lists and float32 arrays become float32); integer
    values become float32. Only the dtype is checked here: shapes are the caller's business.

    Raises:
        TypeError: ``value`` is not array-like, or its dtype is bool, complex, float16 or
            bfloat16 (the latter two unless ``allow_half``); the message names ``name`` and the
            dtype.
    """
    if isinstance(value, Tensor):
        dt = value.dtype
        if dt in _FLOATS or (allow_half and dt in _HALF):
            return value
        if dt in _HALF:
            raise TypeError(f"{name} must be float32 or float64, got dtype {dt}: half precision cannot "
                            f"address map cells (convert with {name}.float())")
        if dt == torch.bool or dt.is_complex:
            raise TypeError(f"{name} must be real numbers (float32 or float64), got dtype {dt}")
        return value.to(torch.float32)  # integer poses
    is_array = isinstance(value, np.ndarray)
    if not (is_array or isinstance(value, (list, tuple, int, float, np.number))) or isinstance(value, bool):
        raise TypeError(f"{name} must be a tensor, a numpy array or a list of numbers, got {type(value).__name__}")
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, Tensor) for v in value):
        return as_poses(torch.stack(list(value)), name, device, allow_half)
    try:
        arr = np.asarray(value)
    except ValueError as exc:  # ragged nested lists
        raise ValueError(f"{name} must be a rectangular array of numbers: {exc}") from None
    kind = arr.dtype.kind
    if kind == "f" and arr.dtype.itemsize < 4:
        if not allow_half:
            raise TypeError(f"{name} must be float32 or float64, got dtype {arr.dtype}: half precision cannot "
                            f"address map cells (convert with {name}.astype('float32'))")
        dtype = torch.float16
    elif kind == "f":
        dtype = torch.float64 if (is_array and arr.dtype == np.float64) else torch.float32
    elif kind in "iu":
        dtype = torch.float32
    else:  # bool, complex, strings, objects, dates
        raise TypeError(f"{name} must be real numbers (float32 or float64), got dtype {arr.dtype}")
    return torch.tensor(np.ascontiguousarray(arr), dtype=dtype, device=device)


def accepts_poses(fn: Callable, device: Optional[Callable[[Any], Optional[torch.device]]] = None,
                  allow_half: bool = False) -> Callable:
    """Wrap the method ``fn(self, ..., poses, ...)`` so that its ``poses`` argument (positional
    or keyword) goes through :func:`as_poses` first; ``device(self)`` gives the device for numpy
    and list inputs. ``fn`` is returned unchanged when it has no ``poses`` parameter or is
    wrapped already."""
    if getattr(fn, "_accepts_poses", False):
        return fn
    params = inspect.signature(fn).parameters
    if "poses" not in params:
        return fn
    positional = params["poses"].kind in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    index = list(params).index("poses") if positional else -1  # position in args, counting self

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if 0 <= index < len(args):
            p = args[index]
            if not (isinstance(p, Tensor) and p.dtype in _FLOATS):
                dev = device(args[0]) if device is not None else None
                args = args[:index] + (as_poses(p, "poses", dev, allow_half),) + args[index + 1:]
        elif "poses" in kwargs:
            p = kwargs["poses"]
            if not (isinstance(p, Tensor) and p.dtype in _FLOATS):
                dev = device(args[0]) if device is not None and args else None
                kwargs["poses"] = as_poses(p, "poses", dev, allow_half)
        return fn(*args, **kwargs)

    wrapper._accepts_poses = True  # type: ignore[attr-defined]
    return wrapper


def _grid_device(caster: "RayCaster") -> Optional[torch.device]:
    grid = getattr(caster, "grid", None)
    return getattr(grid, "device", None)


def _cast_inputs(fn: Callable) -> Callable:
    """:meth:`RayCaster.cast` input policy for ``fn(self, poses, angles)``: both through
    :func:`as_poses` (half-precision poses allowed), angles on the poses' device."""
    if getattr(fn, "_accepts_poses", False):
        return fn

    @functools.wraps(fn)
    def cast(self, poses, angles):
        if not (isinstance(poses, Tensor) and poses.dtype in _FLOATS):
            poses = as_poses(poses, "poses", _grid_device(self), allow_half=True)
        if not (isinstance(angles, Tensor) and angles.is_floating_point()):
            angles = as_poses(angles, "angles", poses.device, allow_half=True)
        return fn(self, *_finite_cast_inputs(self, poses, angles))

    cast._accepts_poses = True  # type: ignore[attr-defined]
    return cast


def _finite_cast_inputs(caster: "RayCaster", poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
    """``ValueError`` for NaN / infinite poses or angles (they have no map cell); positions so far
    off the map that their grid coordinates could overflow (3e38 m in float32) are clamped to a
    distance still beyond ``range_max`` of the map, which leaves their ranges unchanged; float64
    headings and beam angles far outside ``[-pi, pi)`` are wrapped in float64
    (:func:`wrap_float64_angles`), so that a cast in float32 points the ray the right way. One
    reduction each for poses and angles (and one for float64 headings beyond ``WRAP_BEYOND``)."""
    if poses.numel():
        top = _abs_max(poses)  # NaN / inf propagate
        if not math.isfinite(top):
            check_finite(poses.detach(), "poses")
        far = caster._far_bound()
        if top > far:
            xy = poses[..., :2].clamp(-far, far)
            poses = torch.cat([xy, poses[..., 2:]], dim=-1)
        # float64 headings far outside [-pi, pi): wrapped before a float32 grid transform
        if top > WRAP_BEYOND and poses.dtype == torch.float64 and poses.shape[-1] == 3:
            heading = poses[..., 2]
            wrapped = wrap_float64_angles(heading)
            if wrapped is not heading:
                poses = torch.cat([poses[..., :2], wrapped[..., None]], dim=-1)
    if angles.numel() and not math.isfinite(_abs_max(angles)):
        check_finite(angles.detach(), "angles")
    # float64 beam angles far outside [-pi, pi): wrapped in float64 before the casters' float32 rays
    return poses, wrap_float64_angles(angles)


def _abs_max(t: Tensor) -> float:
    """``max |t|`` as a float (NaN if any entry is NaN): through numpy for CPU float32 / float64
    tensors (a few microseconds; a torch reduction costs ~10 us of dispatch per call, which is a
    sixth of a 1000 x 61 lookup-table cast), torch otherwise."""
    t = t.detach()
    if t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64):
        a = t.numpy()
        return float(max(a.max(), -a.min()))
    return float(t.abs().amax())


class RayCaster(ABC):
    """Base class: subclasses implement :meth:`cast_rays` on grid-frame rays.

    Args:
        grid: the occupancy grid.
        range_max: maximum range in metres.
        unknown_is_occupied: treat unknown cells and off-map space as obstacles, as AMCL
            (default: free, as range_libc).

    A subclass that overrides :meth:`cast` gets the same input policy (numpy / list / integer
    inputs converted, bool and complex rejected): it is wrapped when the class is created.
    """

    def __init__(self, grid: OccupancyGrid, range_max: float, unknown_is_occupied: bool = False) -> None:
        if not isinstance(grid, OccupancyGrid):
            raise TypeError(f"grid must be an OccupancyGrid (see gbptorch.maps.load_map), got {type(grid).__name__}")
        # finite: a march to infinity gives NaN ranges (use the largest range the laser reports)
        self.range_max = number(range_max, "range_max (m)", low=0.0, low_open=True)
        self.grid = grid
        self.unknown_is_occupied = boolean(unknown_is_occupied, "unknown_is_occupied")

    def _far_bound(self) -> float:
        """A coordinate bound (m): a world position with ``|x|`` or ``|y|`` beyond it lies more than
        ``range_max`` from every map cell, so no ray from it reaches the map."""
        h, w = self.grid.shape
        res = self.grid.resolution
        ox, oy = float(self.grid.origin[0]), float(self.grid.origin[1])
        return math.hypot(ox, oy) + math.hypot(w * res, h * res) + self.range_max + 1.0

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "cast" in cls.__dict__ and inspect.isfunction(cls.__dict__["cast"]):
            cls.cast = _cast_inputs(cls.__dict__["cast"])

    def settings(self) -> dict:
        """The constructor arguments besides ``grid``, ``range_max`` and ``unknown_is_occupied``
        (what :meth:`with_unknown_cells` passes on); casters with none return ``{}``."""
        return {}

    def with_unknown_cells(self, occupied: bool) -> "RayCaster":
        """The same caster with unknown cells (and the map edge) occupied (``True``) or free."""
        if bool(occupied) == self.unknown_is_occupied:
            return self
        return type(self)(self.grid, self.range_max, unknown_is_occupied=bool(occupied), **self.settings())

    def obstacle_mask(self) -> Tensor:
        """``(H, W)`` bool: cells that stop a ray."""
        occ = self.grid.occupied
        return occ | self.grid.unknown if self.unknown_is_occupied else occ

    def stop_at_map_edge(self, x: Tensor, y: Tensor, theta: Tensor, ranges: Tensor) -> Tensor:
        """``ranges (N,)`` clamped to where the grid-frame rays ``x, y, theta (N,)`` leave the map
        (0 for a ray starting off the map) when ``unknown_is_occupied``; unchanged otherwise."""
        if not self.unknown_is_occupied:
            return ranges
        h, w = self.grid.shape
        res = self.grid.resolution
        px, py = x.to(ranges.dtype) / res, y.to(ranges.dtype) / res
        th = theta.to(ranges.dtype)
        t_enter, t_exit = clip_rays_to_box(px, py, torch.cos(th), torch.sin(th), float(w), float(h))
        inside = (px >= 0) & (px <= w) & (py >= 0) & (py <= h)
        edge = torch.where(inside, t_exit.clamp(min=0.0) * res, torch.zeros_like(t_exit))
        return torch.minimum(ranges, edge)

    @abstractmethod
    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        """Ranges (m) for flat rays ``x, y, theta (N,)`` given in the grid frame (metres)."""

    @_cast_inputs
    def cast(self, poses: Tensor, angles: Tensor) -> Tensor:
        """Ranges ``(P, B)`` for world sensor poses ``(P, 3)`` and beam angles ``(B,)``.

        The ranges are in the poses' dtype (float32 for integer poses; half-precision poses are
        cast in float32). Inputs that require gradients are detached: the result carries no
        gradient (see the module docstring)."""
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        if angles.dim() != 1:
            raise ValueError(f"angles must be (B,), got {tuple(angles.shape)}")
        out_dtype = poses.dtype
        poses, angles = poses.detach(), angles.detach()
        if poses.dtype in _HALF:
            poses = poses.to(torch.float32)
        g = self.grid.world_to_grid(poses)
        p, b = poses.shape[0], angles.shape[0]
        x = g[:, 0:1].expand(p, b).reshape(-1)
        y = g[:, 1:2].expand(p, b).reshape(-1)
        th = (g[:, 2:3] + angles.to(g)[None, :]).reshape(-1)
        return self.cast_rays(x, y, th).reshape(p, b).to(out_dtype)
