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

    Two learned extensions for real odometry (:func:`fit_motion_noise`): Student-t noise
    (``dof``: slips and bumps) and a **reversal** share ``reverse_probability = w``: with
    probability ``w`` a step's true translation is ``-trans`` (same turns, same noise), an
    odometry that cannot tell forward from backward (wheel encoders that count ticks without
    their direction, or a driver that reports speed magnitudes). The increment density is
    ``(1 - w) p(n | rot1, trans, rot2) + w p(n | rot1, -trans, rot2)``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.validation import number

__all__ = ["OdometryMotionModel", "fit_motion_noise", "decompose_odometry", "compose_increment", "check_odometry", "MAX_ODOMETRY"]

_LOG_2PI = math.log(2.0 * math.pi)

MIN_REVERSE_PROBABILITY = 1e-4
""":func:`fit_motion_noise` returns ``reverse_probability=0`` below this share of reversed steps
(one in 10,000: too rare to change a filter of a few thousand particles)."""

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
        dof: ``nu``: the noise ``(n1, n2, n3)`` of a step is Student-t with ``nu`` degrees of
            freedom (the Gaussian of Table 5.6 divided by ``sqrt(g)``, ``g ~ Gamma(nu/2, nu/2)``
            per step and particle: heavy tails for wheel slip and bumps); ``None`` (default):
            the book's Gaussian.
            :func:`fit_motion_noise` learns it from a reference trajectory.
        reverse_probability: ``w`` in ``[0, 1]``: the share of steps whose true translation is
            the reverse of the odometry's (module docstring); ``0`` (default): the odometry's
            sign is right. :func:`fit_motion_noise` learns it.

    Example:
        >>> m = OdometryMotionModel(0.01, 0.01, 0.01, 0.01)
        >>> g = torch.Generator().manual_seed(0)
        >>> poses = torch.zeros(100, 3)
        >>> new = m.sample(poses, torch.zeros(3), torch.tensor([0.3, 0.0, 0.1]), g)
        >>> new.shape
        torch.Size([100, 3])
    """

    def __init__(self, alpha1: float = 0.01, alpha2: float = 0.01, alpha3: float = 0.01,
                 alpha4: float = 0.01, eps: float = 0.01, min_var: float = 0.0,
                 dof: Optional[float] = None, reverse_probability: float = 0.0) -> None:
        alphas = (alpha1, alpha2, alpha3, alpha4)
        self.alpha1, self.alpha2, self.alpha3, self.alpha4 = (
            number(a, f"alpha{i + 1}", low=0.0) for i, a in enumerate(alphas))
        self.eps = number(eps, "eps", low=0.0)
        self.min_var = number(min_var, "min_var", low=0.0)  # NaN / inf would make every particle NaN
        self.dof = None if dof is None else number(dof, "dof (Student-t degrees of freedom, or None)", low=0.0,
                                                   low_open=True)
        self.reverse_probability = number(reverse_probability, "reverse_probability", low=0.0, high=1.0)

    def __repr__(self) -> str:
        return (f"OdometryMotionModel(alpha1={self.alpha1:.4g}, alpha2={self.alpha2:.4g}, alpha3={self.alpha3:.4g}, "
                f"alpha4={self.alpha4:.4g}, eps={self.eps}, min_var={self.min_var:.4g}, "
                f"dof={self.dof if self.dof is None else round(self.dof, 4)}, "
                f"reverse_probability={self.reverse_probability:.4g})")

    def settings(self) -> dict[str, float]:
        """The constructor arguments (for records)."""
        return dict(alpha1=self.alpha1, alpha2=self.alpha2, alpha3=self.alpha3, alpha4=self.alpha4, eps=self.eps,
                    min_var=self.min_var, dof=self.dof, reverse_probability=self.reverse_probability)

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
        if self.dof is not None:
            # Student-t: the Gaussian divided by sqrt(g), g ~ Gamma(nu / 2, rate nu / 2) = chi2_nu / nu
            g = _gamma_sample(self.dof, poses.shape[:-1], generator).to(device=poses.device, dtype=poses.dtype)
            noise = noise / g.sqrt()[..., None]
        rot1 = inc.rot1 + noise[..., 0] * inc.var_rot1.sqrt()
        mean_trans = inc.trans
        if self.reverse_probability > 0:  # no extra draws at 0: seeded runs of the plain model repeat
            u = torch.rand(poses.shape[:-1], generator=generator, device=dev, dtype=poses.dtype).to(poses.device)
            mean_trans = torch.where(u < self.reverse_probability, -inc.trans, inc.trans)
        trans = mean_trans + noise[..., 1] * inc.var_trans.sqrt()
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
        lp_a = self._log_mixture(inc, r1a, d, r2a)
        lp_b = self._log_mixture(inc, wrap_angle(r1a + math.pi), -d, wrap_angle(r2a - math.pi))
        if space == "increment":
            return torch.maximum(lp_a, lp_b)
        return torch.logaddexp(lp_a, lp_b) - torch.log(d.clamp(min=1e-12))

    def _log_mixture(self, inc: _Increment, rot1: Tensor, trans: Tensor, rot2: Tensor) -> Tensor:
        """The increment density: three Gaussians, or their joint Student-t (``dof``), mixed with
        its reversed-translation copy (``reverse_probability``)."""
        var = [inc.var_rot1.clamp(min=1e-12), inc.var_trans.clamp(min=1e-12), inc.var_rot2.clamp(min=1e-12)]
        logdet = sum(torch.log(v) for v in var)
        turns = wrap_angle(rot1 - inc.rot1) ** 2 / var[0] + wrap_angle(rot2 - inc.rot2) ** 2 / var[2]
        lp = _log_density(turns + (trans - inc.trans) ** 2 / var[1], logdet, self.dof)
        w = self.reverse_probability
        if w == 0:
            return lp
        lp_rev = _log_density(turns + (trans + inc.trans) ** 2 / var[1], logdet, self.dof)
        if w == 1:
            return lp_rev
        return torch.logaddexp(math.log1p(-w) + lp, math.log(w) + lp_rev)


def _gamma_sample(dof: float, shape, generator: Optional[torch.Generator]) -> Tensor:
    """``g ~ Gamma(dof / 2, rate dof / 2)`` of ``shape`` from ``generator`` (Marsaglia-Tsang on the
    generator's own normal and uniform draws, so seeded runs repeat), float64."""
    a = dof / 2.0
    boost = a < 1.0
    d = (a + 1.0 if boost else a) - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    n = int(math.prod(shape)) if len(shape) else 1
    out = torch.empty(n, dtype=torch.float64)
    todo = torch.arange(n)
    dev = generator.device if generator is not None else torch.device("cpu")
    while todo.numel():
        x = torch.randn(todo.numel(), generator=generator, device=dev, dtype=torch.float64).cpu()
        u = torch.rand(todo.numel(), generator=generator, device=dev, dtype=torch.float64).cpu()
        v = (1.0 + c * x) ** 3
        ok = (v > 0) & (torch.log(u.clamp_min(1e-300)) < 0.5 * x * x + d - d * v + d * torch.log(v.clamp_min(1e-300)))
        out[todo[ok]] = d * v[ok]
        todo = todo[~ok]
    if boost:
        u = torch.rand(n, generator=generator, device=dev, dtype=torch.float64).cpu()
        out = out * u.clamp_min(1e-300) ** (1.0 / a)
    return (out / a).reshape(shape)  # Gamma(a, 1) / a = Gamma(a, rate a)


def _log_density(q: Tensor, logdet: Tensor, dof: Optional[float], dim: int = 3) -> Tensor:
    """log of a ``dim``-variate Gaussian (``dof=None``) or Student-t with Mahalanobis ``q`` and
    ``log det`` of its scale matrix."""
    if dof is None:
        return -0.5 * (q + logdet + dim * _LOG_2PI)
    nu = float(dof)
    return (math.lgamma((nu + dim) / 2) - math.lgamma(nu / 2) - 0.5 * dim * math.log(nu * math.pi)
            - 0.5 * logdet - 0.5 * (nu + dim) * torch.log1p(q / nu))


def fit_motion_noise(odometry: Tensor, reference: Tensor, eps: float = 0.01, max_alpha: float = 10.0,
                     reversal: bool = True) -> OdometryMotionModel:
    """The odometry motion model whose noise best explains a reference trajectory.

    Maximum likelihood of the reference increments ``reference[t-1] -> reference[t]`` given the
    odometry increments ``(rot1, trans, rot2)`` of ``odometry[t-1] -> odometry[t]``, each reference
    increment (in the frame of ``reference[t-1]``) split into its displacement *along* the
    odometry's direction of motion ``rot1``, *across* it, and its rotation. To first order in the
    sampler's noise ``(n1, n2, n3)`` (Table 5.6) these are ``trans + n2``, ``trans n1`` and
    ``rot1 + rot2 + n1 + n3``: a Gaussian with

    * ``Var(along) = v_trans``, ``Var(across) = trans^2 v_rot1 + min_var``,
    * ``Var(rotation) = v_rot1 + v_rot2``, ``Cov(across, rotation) = trans v_rot1``,

    (``v_*`` the model's component variances, each with the floor ``min_var``), well defined also
    for rotations in place, where the book's ``rot1`` of the reference is the direction of a
    vanishing translation; the three are jointly Student-t with ``dof`` degrees of freedom (the
    model's heavy tails). The four ``alpha``, ``min_var`` (the noise of a step without motion:
    jitter of the reference, a sensor off the rotation centre) and ``dof`` (in ``[0.5, 1e4]``;
    the fit returns ``dof=None``, the Gaussian, when it ends above 1e3) and the share of reversed
    steps ``reverse_probability`` (the mixture with the reversed step's density: the along
    residual about ``-trans`` and the across-rotation covariance of opposite sign; searched
    in ``[MIN_REVERSE_PROBABILITY / e^2, 0.5]``; a fit that ends below
    :data:`MIN_REVERSE_PROBABILITY` returns the fit without it, ``reverse_probability=0``) are
    fitted by L-BFGS-B
    (``scipy.optimize.minimize``) on log scales, the alphas in ``[1e-6, max_alpha]``, ``min_var``
    in ``[1e-8, 1]``. Use poses the filter is not scored on (e.g. the corrected poses
    of the scans a map is built from), at the step the filter runs at.

    Args:
        odometry: ``(T, 3)`` odometry poses (any frame), ``T >= 5``.
        reference: ``(T, 3)`` reference poses at the same times (e.g. SLAM-corrected).
        eps: as :class:`OdometryMotionModel`.
        max_alpha: upper bound of every alpha.
        reversal: fit ``reverse_probability`` (default); ``False``: keep it at 0 (the odometry's
            sign taken as right).

    Raises:
        ValueError: shapes that differ, fewer than 5 poses, non-finite poses, or a fit that does
            not converge (naming the alphas reached).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> truth = OdometryMotionModel(0.02, 0.01, 0.03, 0.01, min_var=1e-4)
        >>> odo = torch.zeros(400, 3); odo[:, 0] = torch.arange(400) * 0.5; odo[:, 2] = 0.3 * torch.sin(torch.arange(400.))
        >>> ref = [torch.zeros(1, 3)]
        >>> for t in range(1, 400):
        ...     ref.append(truth.sample(ref[-1], odo[t - 1], odo[t], g))
        >>> fit = fit_motion_noise(odo, torch.cat(ref))
        >>> 0.015 < fit.alpha3 < 0.045
        True
    """
    import numpy as np
    from scipy.optimize import minimize

    from gbptorch.geometry import relative

    odo = check_odometry(odometry, "odometry").to(torch.float64)
    ref = check_odometry(reference, "reference").to(torch.float64)
    if odo.dim() != 2 or odo.shape != ref.shape:
        raise ValueError(f"odometry and reference must both be (T, 3), got {tuple(odo.shape)} and {tuple(ref.shape)}")
    if odo.shape[0] < 5:
        raise ValueError(f"fit_motion_noise needs at least 5 poses, got {odo.shape[0]}")
    if not isinstance(reversal, bool):
        raise TypeError(f"fit_motion_noise: reversal must be True or False, got {reversal!r}")
    rot1, trans, rot2 = decompose_odometry(odo[:-1], odo[1:], eps)
    rel = relative(ref[:-1], ref[1:])
    c, s = torch.cos(rot1), torch.sin(rot1)
    e_along = c * rel[:, 0] + s * rel[:, 1] - trans
    e_across = -s * rel[:, 0] + c * rel[:, 1]
    e_rot = wrap_angle(rel[:, 2] - (rot1 + rot2))
    r1s, ts, r2s = rot1 * rot1, trans * trans, rot2 * rot2

    def log_lik(a1, a2, a3, a4, min_var, dof, w) -> Tensor:
        v1 = a1 * r1s + a2 * ts + min_var
        vt = a3 * ts + a4 * (r1s + r2s) + min_var
        v2 = a1 * r2s + a2 * ts + min_var
        saa, sar, srr = ts * v1 + min_var, trans * v1, v1 + v2
        det = saa * srr - sar * sar
        logdet = torch.log(det) + torch.log(vt)
        q = (srr * e_across ** 2 - 2 * sar * e_across * e_rot + saa * e_rot ** 2) / det + e_along ** 2 / vt
        lp = _log_density(q, logdet, dof)
        if w == 0:
            return lp
        # the reversed step: along = -trans + n2, across = -trans n1 (so Cov(across, rotation) flips)
        q_rev = (srr * e_across ** 2 + 2 * sar * e_across * e_rot + saa * e_rot ** 2) / det + (e_along + 2 * trans) ** 2 / vt
        lp_rev = _log_density(q_rev, logdet, dof)
        return torch.logaddexp(math.log1p(-w) + lp, math.log(w) + lp_rev)

    def nll(x: np.ndarray) -> float:
        v = np.exp(x).tolist()
        return -float(log_lik(*v[:6], v[6] if reversal else 0.0).mean())

    lo, hi = math.log(1e-6), math.log(number(max_alpha, "max_alpha", low=1e-6, low_open=True))
    start = np.array([math.log(0.01)] * 4 + [math.log(1e-4), math.log(10.0)] + ([math.log(0.01)] if reversal else []))
    bounds = ([(lo, hi)] * 4 + [(math.log(1e-8), 0.0), (math.log(0.5), math.log(1e4))]
              + ([(math.log(MIN_REVERSE_PROBABILITY) - 2.0, math.log(0.5))] if reversal else []))
    res = minimize(nll, start, method="L-BFGS-B", bounds=bounds)
    if not res.success:  # e.g. a line search stuck on a flat ridge (dof -> the Gaussian): finish derivative-free
        res = minimize(nll, res.x, method="Powell", bounds=bounds, options=dict(xtol=1e-6, ftol=1e-10))
    values = np.exp(res.x).tolist() + ([] if reversal else [0.0])
    if not (res.success and all(math.isfinite(a) for a in values)):
        raise ValueError(f"fit_motion_noise did not converge ({res.message}); alpha1..4, min_var, dof, "
                         f"reverse_probability reached {values}")
    if reversal and values[6] < MIN_REVERSE_PROBABILITY:  # no reversed steps: the nested model's own fit
        return fit_motion_noise(odometry, reference, eps, max_alpha, reversal=False)
    if reversal and values[6] >= 0.5 * (1 - 1e-6):
        warnings.warn(f"fit_motion_noise: the share of reversed steps reached its bound 0.5: the odometry's "
                      f"translation has the wrong sign on at least half of the steps; check the sign convention of "
                      f"the odometry (or of the reference poses)", RuntimeWarning, stacklevel=2)
    return OdometryMotionModel(*values[:4], eps=eps, min_var=values[4], dof=None if values[5] > 1e3 else values[5],
                               reverse_probability=values[6])
