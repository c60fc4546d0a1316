"""The odometry motion model (Probabilistic Robotics, Thrun, Burgard, Fox 2005, §5.4,
Tables 5.5 and 5.6), batched over particles.

Convention:
    Poses are ``(x, y, theta)`` (metres, radians, theta wrapped to ``[-pi, pi)``). The odometry
    reading of one step is the pair ``(odom_prev, odom_now)`` of poses in the robot's odometry
    frame (any frame: only the increment between the two is used). It is decomposed into

    * ``rot1  = atan2(y' - y, x' - x) - theta``  (turn towards the direction of motion),
    * ``trans = sqrt((x' - x)^2 + (y' - y)^2)``  (drive straight),
    * ``rot2  = theta' - theta - rot1``          (final turn),

    with two amendments:

    * **backwards motion**: when the direction of motion is more than ``pi/2`` away from the
      heading (``|rot1| > pi/2``) the robot is taken to drive *backwards*: ``rot1`` is flipped by
      ``pi`` (so ``|rot1| <= pi/2``), ``trans`` is negative and ``rot2`` absorbs the rest. The
      increment is the same pose, but the noise now scales with the small turn rather than with
      a spurious half turn (amcl folds ``rot1`` the same way for its noise terms);
    * **near-zero translation**: when ``|trans| < eps`` (default 0.01 m, as amcl), ``rot1 := 0``
      so that a rotation in place is carried entirely by ``rot2`` (``atan2`` of a tiny
      translation is meaningless).

    Noise (Table 5.6; the alphas multiply *squared* rotations/translations, i.e. they give
    variances, exactly as in the book's table and in amcl's ``sqrt(alpha1 rot^2 + alpha2
    trans^2)`` standard deviations):

    * ``var(rot1)  = alpha1 rot1^2 + alpha2 trans^2``
    * ``var(trans) = alpha3 trans^2 + alpha4 (rot1^2 + rot2^2)``
    * ``var(rot2)  = alpha1 rot2^2 + alpha2 trans^2``

    with the variances evaluated at the **odometry's** increments (as in the sampler, Table 5.6).
    The book's density (Table 5.5) evaluates them at the hypothesised increments instead, which
    makes its density differ from its sampler; here :meth:`OdometryMotionModel.log_density` is
    exactly the density of :meth:`OdometryMotionModel.sample`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.validation import number

__all__ = ["OdometryMotionModel", "decompose_odometry", "compose_increment", "check_odometry", "MAX_ODOMETRY"]

_LOG_2PI = math.log(2.0 * math.pi)

MAX_ODOMETRY = 1e6
"""Largest accepted odometry coordinate magnitude (m for x, y; rad for an unwrapped heading):
beyond it a reading is corrupt (at 1e6 m float32 resolves 6 cm; a 1e30 reading turns every
particle into garbage without an error)."""


def check_odometry(value, name: str, max_abs: float = MAX_ODOMETRY) -> Tensor:
    """Validate an odometry pose ``(..., 3)`` (tensor, array or sequence) where it enters a
    filter; returns it as a tensor (as ``torch.as_tensor`` gives it). Raises ``ValueError``
    naming ``name`` when it is not numeric, not ``(..., 3)``, not finite, or has a coordinate
    beyond ``max_abs`` (m, rad)."""
    try:
        t = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name} must be an odometry pose (x, y, theta), got {value!r}: {e}") from None
    if t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name} must be a real (x, y, theta) pose, got dtype {t.dtype}")
    if t.dim() < 1 or t.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (..., 3) (x, y, theta), got {tuple(t.shape)}")
    t64 = t.to(torch.float64)
    if not bool(torch.isfinite(t64).all()):
        raise ValueError(f"{name} must be finite, got {value!r}" if t.numel() <= 12
                         else f"{name} must be finite: {int((~torch.isfinite(t64)).sum())} non-finite entries")
    big = float(t64.abs().max()) if t.numel() else 0.0
    if big > max_abs:
        raise ValueError(f"{name} has a coordinate of magnitude {big:.3g}, beyond {max_abs:.3g} (m / rad): "
                         "a corrupt odometry reading?")
    return t


def decompose_odometry(prev: Tensor, now: Tensor, eps: float = 0.01) -> tuple[Tensor, Tensor, Tensor]:
    """``(rot1, trans, rot2)``, each ``(...)``, of the motion from ``prev (..., 3)`` to
    ``now (..., 3)`` (broadcast), with the backwards and near-zero-translation rules of the
    module docstring. ``compose_increment(prev, rot1, trans, rot2) == now`` (up to rounding)."""
    dx = now[..., 0] - prev[..., 0]
    dy = now[..., 1] - prev[..., 1]
    trans = torch.sqrt(dx * dx + dy * dy)
    rot1 = wrap_angle(torch.atan2(dy, dx) - prev[..., 2])
    backwards = rot1.abs() > 0.5 * math.pi
    rot1 = torch.where(backwards, wrap_angle(rot1 + math.pi), rot1)
    trans = torch.where(backwards, -trans, trans)
    rot1 = torch.where(trans.abs() < eps, torch.zeros_like(rot1), rot1)
    rot2 = wrap_angle(now[..., 2] - prev[..., 2] - rot1)
    return rot1, trans, rot2


def compose_increment(poses: Tensor, rot1: Tensor, trans: Tensor, rot2: Tensor) -> Tensor:
    """Apply the increment ``(rot1, trans, rot2)`` to ``poses (..., 3)`` -> ``(..., 3)``."""
    heading = poses[..., 2] + rot1
    x = poses[..., 0] + trans * torch.cos(heading)
    y = poses[..., 1] + trans * torch.sin(heading)
    th = wrap_angle(heading + rot2)
    return torch.stack(torch.broadcast_tensors(x, y, th), dim=-1)


@dataclass
class _Increment:
    rot1: Tensor
    trans: Tensor
    rot2: Tensor
    var_rot1: Tensor
    var_trans: Tensor
    var_rot2: Tensor


class OdometryMotionModel:
    """Sample-based and density form of the odometry motion model.

    Args:
        alpha1: rotation noise from rotation (variance per rad^2 of rotation).
        alpha2: rotation noise from translation (rad^2 per m^2).
        alpha3: translation noise from translation (m^2 per m^2).
        alpha4: translation noise from rotation (m^2 per rad^2).
        eps: translations shorter than this (m) are rotations in place (``rot1 := 0``).
        min_var: variance floor added to every component (default 0: exact book model; the
            density clamps variances at ``1e-12`` so a noise-free model stays finite).

    Example:
        >>> m = OdometryMotionModel(0.01, 0.01, 0.01, 0.01)
        >>> g = torch.Generator().manual_seed(0)
        >>> poses = torch.zeros(100, 3)
        >>> new = m.sample(poses, torch.zeros(3), torch.tensor([0.3, 0.0, 0.1]), g)
        >>> new.shape
        torch.Size([100, 3])
    """

    def __init__(self, alpha1: float = 0.01, alpha2: float = 0.01, alpha3: float = 0.01,
                 alpha4: float = 0.01, eps: float = 0.01, min_var: float = 0.0) -> None:
        alphas = (alpha1, alpha2, alpha3, alpha4)
        self.alpha1, self.alpha2, self.alpha3, self.alpha4 = (
            number(a, f"alpha{i + 1}", low=0.0) for i, a in enumerate(alphas))
        self.eps = number(eps, "eps", low=0.0)
        self.min_var = number(min_var, "min_var", low=0.0)  # NaN / inf would make every particle NaN

    def __repr__(self) -> str:
        return (f"OdometryMotionModel(alpha1={self.alpha1}, alpha2={self.alpha2}, alpha3={self.alpha3}, "
                f"alpha4={self.alpha4}, eps={self.eps})")

    @property
    def alphas(self) -> tuple[float, float, float, float]:
        return self.alpha1, self.alpha2, self.alpha3, self.alpha4

    # ------------------------------------------------------------------ increments
    def increment(self, odom_prev: Tensor, odom_now: Tensor) -> _Increment:
        """The odometry increment and its component variances (broadcast shapes)."""
        rot1, trans, rot2 = decompose_odometry(odom_prev, odom_now, self.eps)
        r1s, ts, r2s = rot1 * rot1, trans * trans, rot2 * rot2
        a1, a2, a3, a4 = self.alphas
        return _Increment(rot1, trans, rot2,
                          a1 * r1s + a2 * ts + self.min_var,
                          a3 * ts + a4 * (r1s + r2s) + self.min_var,
                          a1 * r2s + a2 * ts + self.min_var)

    # ------------------------------------------------------------------ sampling
    def sample(self, poses: Tensor, odom_prev: Tensor, odom_now: Tensor,
               generator: Optional[torch.Generator] = None) -> Tensor:
        """Sample new poses ``(P, 3)`` for particles ``poses (P, 3)`` given the odometry reading
        ``odom_prev (3,)`` -> ``odom_now (3,)`` (or ``(P, 3)`` each). Noise is drawn on the
        generator's device and moved to the device of ``poses``."""
        if poses.shape[-1] != 3:
            raise ValueError(f"poses must be (..., 3), got {tuple(poses.shape)}")
        odom_prev = torch.as_tensor(odom_prev, dtype=poses.dtype, device=poses.device)
        odom_now = torch.as_tensor(odom_now, dtype=poses.dtype, device=poses.device)
        inc = self.increment(odom_prev, odom_now)
        dev = generator.device if generator is not None else poses.device
        shape = poses.shape[:-1] + (3,)
        noise = torch.randn(shape, generator=generator, device=dev, dtype=poses.dtype).to(poses.device)
        rot1 = inc.rot1 + noise[..., 0] * inc.var_rot1.sqrt()
        trans = inc.trans + noise[..., 1] * inc.var_trans.sqrt()
        rot2 = inc.rot2 + noise[..., 2] * inc.var_rot2.sqrt()
        return compose_increment(poses, rot1, trans, rot2)

    # ------------------------------------------------------------------ density
    def log_density(self, poses_now: Tensor, poses_prev: Tensor, odom_prev: Tensor, odom_now: Tensor,
                    space: str = "pose") -> Tensor:
        """``log p(x_t | x_{t-1}, u_t)`` for pose pairs ``poses_now, poses_prev (P, 3)`` -> ``(P,)``.

        ``space="pose"`` (default): the density over end poses ``(x, y, theta)`` (per m^2 rad),
        which integrates to 1 over the pose space: the increment ``(rot1, trans, rot2) -> pose``
        map has Jacobian ``|trans|`` and is two-to-one (``(rot1, trans, rot2)`` and ``(rot1 + pi,
        -trans, rot2 - pi)`` reach the same pose), so both preimages are summed and divided by
        ``|trans|``. ``space="increment"``: Table 5.5's product of three Gaussians over the
        increment (per rad m rad), taking the preimage that best explains the pose pair; this
        is what the book tabulates and does not integrate to 1 over poses. Angle residuals are
        wrapped to ``[-pi, pi)`` (the Gaussians are not re-normalised on the circle).
        """
        if space not in ("pose", "increment"):
            raise ValueError(f"space must be 'pose' or 'increment', got {space!r}")
        odom_prev = torch.as_tensor(odom_prev, dtype=poses_now.dtype, device=poses_now.device)
        odom_now = torch.as_tensor(odom_now, dtype=poses_now.dtype, device=poses_now.device)
        inc = self.increment(odom_prev, odom_now)
        dx = poses_now[..., 0] - poses_prev[..., 0]
        dy = poses_now[..., 1] - poses_prev[..., 1]
        d = torch.sqrt(dx * dx + dy * dy)
        dth = poses_now[..., 2] - poses_prev[..., 2]
        r1a = wrap_angle(torch.atan2(dy, dx) - poses_prev[..., 2])
        r2a = wrap_angle(dth - r1a)
        # preimage A: forwards (rot1 = r1a, trans = d); preimage B: backwards.
        lp_a = self._log_gauss3(inc, r1a, d, r2a)
        lp_b = self._log_gauss3(inc, wrap_angle(r1a + math.pi), -d, wrap_angle(r2a - math.pi))
        if space == "increment":
            return torch.maximum(lp_a, lp_b)
        return torch.logaddexp(lp_a, lp_b) - torch.log(d.clamp(min=1e-12))

    @staticmethod
    def _log_gauss3(inc: _Increment, rot1: Tensor, trans: Tensor, rot2: Tensor) -> Tensor:
        def lg(res: Tensor, var: Tensor) -> Tensor:
            var = var.clamp(min=1e-12)
            return -0.5 * (res * res / var + torch.log(var) + _LOG_2PI)

        return (lg(wrap_angle(rot1 - inc.rot1), inc.var_rot1)
                + lg(trans - inc.trans, inc.var_trans)
                + lg(wrap_angle(rot2 - inc.rot2), inc.var_rot2))
