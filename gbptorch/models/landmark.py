"""The landmark (feature) model with known correspondences — design §4.4.

Math:
    Landmarks ``m_j = (x_j, y_j, s_j)`` (world frame, signature ``s_j``). A feature observation
    ``(r, phi, s)`` with correspondence ``c`` made from the sensor pose ``(x, y, theta)``::

        r_hat   = sqrt((m_x - x)^2 + (m_y - y)^2)
        phi_hat = atan2(m_y - y, m_x - x) - theta
        p_det   = N(r - r_hat; 0, sigma_r^2) N(wrap(phi - phi_hat); 0, sigma_phi^2) N(s - s_c; 0, sigma_s^2)
        p       = z_det p_det + (1 - z_det) p_fp,   p_fp = 1 / (r_max * 2 pi * (s_max - s_min))

    ``log p(z | x) = sum_k log p_k`` over the valid observations. ``wrap`` maps to
    ``[-pi, pi)``, so bearings are compared across the ±pi seam. ``p`` is a density over
    ``(r, phi, s)``; it integrates to 1 over ``[0, r_max] x [-pi, pi) x [s_min, s_max]`` up to
    the Gaussian mass outside that box (negligible for ``sigma_phi`` well below pi and landmarks
    inside the range). ``z_det`` (default 1) is the probability that an observation is a true
    detection rather than a false positive drawn uniformly over that box. With
    ``sigma_s=None`` signatures are ignored (no signature factor in ``p_det`` nor in ``p_fp``).

Observations:
    :class:`LandmarkObservation` (a LaserScan does not fit): ``ranges``, ``bearings``,
    ``signatures`` ``(K,)`` shared by all poses or ``(P, K)`` per pose, and
    ``correspondences (K,)`` (landmark indices, shared). An observation with a non-finite or
    negative range, a non-finite bearing or signature, or a negative correspondence is ignored
    (as if it had not been made), like a REP-117 NaN beam.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.models.base import MeasurementModel, check_finite_poses, revalidate
from gbptorch.raycast.base import as_poses
from gbptorch.validation import number, optional_number, tensor

__all__ = ["LandmarkObservation", "LandmarkModel"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass
class LandmarkObservation:
    """Feature observations with known correspondences.

    Args:
        ranges: ``(K,)`` or ``(P, K)`` ranges (m) from the sensor.
        bearings: same shape, bearings (rad) in the sensor frame (counter-clockwise).
        correspondences: ``(K,)`` long, the observed landmark's index (``< 0``: ignored).
        signatures: same shape as ``ranges`` (``None``: zeros).
    """

    ranges: Tensor
    bearings: Tensor
    correspondences: Tensor
    signatures: Optional[Tensor] = None

    def __post_init__(self) -> None:
        self.ranges = torch.as_tensor(self.ranges)
        if not self.ranges.is_floating_point():
            self.ranges = self.ranges.to(torch.get_default_dtype())
        self.bearings = torch.as_tensor(self.bearings, dtype=self.ranges.dtype, device=self.ranges.device)
        corr = torch.as_tensor(self.correspondences, device=self.ranges.device)
        if not corr.is_floating_point() or bool((corr == corr.round()).all()):  # whole numbers only
            corr = corr.long()
        self.correspondences = corr  # 1.5 stays float: validate() rejects it
        if self.signatures is None:
            self.signatures = torch.zeros_like(self.ranges)
        self.signatures = torch.as_tensor(self.signatures, dtype=self.ranges.dtype, device=self.ranges.device)
        self.validate()

    def validate(self) -> None:
        """Check the shapes (run on construction, and again by :class:`LandmarkModel`, since the
        fields can be reassigned afterwards). Non-finite values are not errors: such
        observations are ignored (see the module docstring).

        Raises:
            TypeError: a field is not a tensor, or ``correspondences`` is not integer.
            ValueError: ``ranges`` is not ``(K,)`` / ``(P, K)``, ``bearings`` or ``signatures``
                differ from it in shape, or ``correspondences`` is not ``(K,)``.
        """
        for name in ("ranges", "bearings", "correspondences", "signatures"):
            if not isinstance(getattr(self, name), Tensor):
                raise TypeError(f"{name} must be a tensor, got {type(getattr(self, name)).__name__}")
        if self.correspondences.is_floating_point() or self.correspondences.is_complex():
            raise TypeError(f"correspondences must be integer landmark indices, got dtype {self.correspondences.dtype}")
        if self.ranges.dim() not in (1, 2):
            raise ValueError(f"ranges must be (K,) or (P, K), got {tuple(self.ranges.shape)}")
        if self.bearings.shape != self.ranges.shape or self.signatures.shape != self.ranges.shape:
            raise ValueError(f"ranges, bearings and signatures must have one shape: {tuple(self.ranges.shape)}, "
                             f"{tuple(self.bearings.shape)}, {tuple(self.signatures.shape)}")
        if self.correspondences.shape != (self.ranges.shape[-1],):
            raise ValueError(f"correspondences must be (K,) = ({self.ranges.shape[-1]},), got "
                             f"{tuple(self.correspondences.shape)}")

    @property
    def num_features(self) -> int:
        return int(self.ranges.shape[-1])

    @property
    def valid(self) -> Tensor:
        """``(..., K)`` bool: observations a model uses."""
        inf = math.inf  # comparisons are False for NaN
        return ((self.ranges >= 0) & (self.ranges < inf) & (self.bearings.abs() < inf)
                & (self.signatures.abs() < inf) & (self.correspondences >= 0))

    def select(self, index: Tensor) -> "LandmarkObservation":
        """The observations ``index`` (last dimension)."""
        index = torch.as_tensor(index, device=self.ranges.device).long()
        return LandmarkObservation(self.ranges[..., index], self.bearings[..., index],
                                   self.correspondences[index], self.signatures[..., index])

    def to(self, device=None, dtype: Optional[torch.dtype] = None) -> "LandmarkObservation":
        return LandmarkObservation(self.ranges.to(device=device, dtype=dtype),
                                   self.bearings.to(device=device, dtype=dtype),
                                   self.correspondences.to(device=device),
                                   self.signatures.to(device=device, dtype=dtype))


class LandmarkModel(MeasurementModel):
    """Range-bearing-signature landmark model (module docstring has the math).

    Args:
        landmarks: ``(L, 3)`` world ``(x, y, signature)`` (or ``(L, 2)``: signatures 0).
        sigma_r: range std (m). sigma_phi: bearing std (rad).
        sigma_s: signature std; ``None`` ignores signatures.
        z_det: probability of a true detection (1: no false-positive term).
        r_max: range of the false-positive density (needed when ``z_det < 1``).
        signature_range: ``(s_min, s_max)`` of the false-positive density (needed when
            ``z_det < 1`` and signatures are used).
        sensor_offset: the sensor's pose on the robot.

    Example:
        One landmark at (2, 1), seen at range sqrt(5) and bearing atan(1/2) from the origin:

        >>> import torch
        >>> from gbptorch.models.landmark import LandmarkModel, LandmarkObservation
        >>> model = LandmarkModel(torch.tensor([[2.0, 1.0, 0.0]]), sigma_r=0.1, sigma_phi=0.05)
        >>> obs = LandmarkObservation(torch.tensor([2.236]), torch.tensor([0.4636]), torch.tensor([0]))
        >>> poses = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
        >>> model.log_likelihood(obs, poses).round(decimals=2)  # (P,)
        tensor([ 4.8400, -7.6400])
    """

    def __init__(
        self,
        landmarks: Tensor,
        sigma_r: float = 0.1,
        sigma_phi: float = 0.05,
        sigma_s: Optional[float] = 0.1,
        z_det: float = 1.0,
        r_max: Optional[float] = None,
        signature_range: Optional[Sequence[float]] = None,
        sensor_offset: Optional[Sequence[float]] = None,
    ) -> None:
        super().__init__(sensor_offset)
        lm = tensor(landmarks, "landmarks", dtype=torch.float32, finite=False)
        if lm.dim() != 2 or lm.shape[1] not in (2, 3) or lm.shape[0] == 0:
            raise ValueError(f"landmarks must be (L, 3) (x, y, signature) or (L, 2), got {tuple(lm.shape)}")
        if lm.shape[1] == 2:
            lm = torch.cat([lm, torch.zeros(lm.shape[0], 1, dtype=lm.dtype, device=lm.device)], dim=1)
        if not bool(torch.isfinite(lm).all()):
            raise ValueError("landmarks must be finite")
        sigma_r = number(sigma_r, "sigma_r", low=0.0, low_open=True)
        sigma_phi = number(sigma_phi, "sigma_phi", low=0.0, low_open=True)
        sigma_s = optional_number(sigma_s, "sigma_s", low=0.0, low_open=True)
        z_det = number(z_det, "z_det", low=0.0, high=1.0, low_open=True)
        self.use_signatures = sigma_s is not None
        log_fp = -math.inf
        if z_det < 1.0:
            if r_max is None:
                raise ValueError("z_det < 1 needs a positive r_max for the false-positive density, got None")
            r_max = number(r_max, "r_max (of the false-positive density)", low=0.0, low_open=True)
            log_fp = -math.log(r_max) - math.log(2 * math.pi)
            if self.use_signatures:
                if signature_range is None or not float(signature_range[1]) > float(signature_range[0]):
                    raise ValueError(f"z_det < 1 with signatures needs signature_range (s_min < s_max), "
                                     f"got {signature_range}")
                log_fp -= math.log(float(signature_range[1]) - float(signature_range[0]))
        self.register_buffer("landmarks", lm)
        self.register_buffer("sigma_r", torch.tensor(float(sigma_r)))
        self.register_buffer("sigma_phi", torch.tensor(float(sigma_phi)))
        self.register_buffer("sigma_s", torch.tensor(float(sigma_s) if sigma_s is not None else 1.0))
        self.register_buffer("z_det", torch.tensor(float(z_det)))
        self.log_fp = log_fp
        self.r_max = r_max
        self.signature_range = None if signature_range is None else tuple(float(v) for v in signature_range)

    # ------------------------------------------------------------------ interface
    def check_inputs(self, obs: LandmarkObservation, poses: Tensor) -> None:  # type: ignore[override]
        revalidate(obs, LandmarkObservation, "obs")
        poses = as_poses(poses)
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        check_finite_poses(poses)
        if obs.ranges.dim() == 2 and obs.ranges.shape[0] != poses.shape[0]:
            raise ValueError(f"per-pose observations (P, K) need one row per pose: ranges "
                             f"{tuple(obs.ranges.shape)}, poses {tuple(poses.shape)}")
        n = self.landmarks.shape[0]
        if obs.correspondences.numel() and int(obs.correspondences.max()) >= n:
            raise ValueError(f"correspondence {int(obs.correspondences.max())} out of range for {n} landmarks")

    def repeat_per_pose(self, obs: LandmarkObservation, num_poses: int, samples: int):
        if obs.ranges.dim() != 2:
            return obs
        rep = lambda t: t[:, None, :].expand(num_poses, samples, -1).reshape(num_poses * samples, -1)  # noqa: E731
        return LandmarkObservation(rep(obs.ranges), rep(obs.bearings), obs.correspondences, rep(obs.signatures))

    def predict(self, poses: Tensor, correspondences: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Predicted ``(r_hat, phi_hat, s_hat)``, each ``(P, K)``, for robot poses ``(P, 3)``
        (world) and landmark indices ``(K,)``; ``phi_hat`` wrapped to ``[-pi, pi)``."""
        sp = self.sensor_poses(poses)
        m = self.landmarks.to(poses)[correspondences.clamp(min=0).to(poses.device)]  # (K, 3)
        dx = m[None, :, 0] - sp[:, 0:1]
        dy = m[None, :, 1] - sp[:, 1:2]
        r_hat = torch.hypot(dx, dy)
        phi_hat = wrap_angle(torch.atan2(dy, dx) - sp[:, 2:3])
        return r_hat, phi_hat, m[None, :, 2].expand_as(r_hat)

    def observation_log_density(self, obs: LandmarkObservation, poses: Tensor) -> Tensor:
        """Per-observation ``log p(r_k, phi_k, s_k | x)`` ``(P, K)`` (invalid ones: 0)."""
        self.check_inputs(obs, poses)
        dtype, dev = poses.dtype, poses.device
        r_hat, phi_hat, s_hat = self.predict(poses, obs.correspondences)
        r = obs.ranges.to(dtype=dtype, device=dev)
        phi = obs.bearings.to(dtype=dtype, device=dev)
        sr, sphi = self.sigma_r.to(dtype), self.sigma_phi.to(dtype)
        er = (r - r_hat) / sr
        ephi = wrap_angle(phi - phi_hat) / sphi
        q = er * er + ephi * ephi
        log_norm = torch.log(sr) + torch.log(sphi) + 2 * _LOG_SQRT_2PI
        if self.use_signatures:
            ss = self.sigma_s.to(dtype)
            es = (obs.signatures.to(dtype=dtype, device=dev) - s_hat) / ss
            q = q + es * es
            log_norm = log_norm + torch.log(ss) + _LOG_SQRT_2PI
        lp = -0.5 * q - log_norm
        z_det = float(self.z_det)
        if z_det < 1.0:
            lp = torch.logaddexp(lp + math.log(z_det), torch.full_like(lp, math.log1p(-z_det) + self.log_fp))
        valid = obs.valid.to(dev)
        return torch.where(valid, lp, torch.zeros_like(lp))

    def log_likelihood(self, obs: LandmarkObservation, poses: Tensor) -> Tensor:  # type: ignore[override]
        """``log p(z | x)`` for robot poses ``poses (P, 3)`` (world) -> ``(P,)``: the sum over the
        valid observations (none: 0)."""
        return self.observation_log_density(obs, poses).sum(dim=-1)
