"""The beam (ray-cast) mixture model — Probabilistic Robotics §6.3, design §4.2.

:class:`BeamModel` scores a scan by the mixture of a hit, a short, a max-range and a random
component per beam around the ray-cast expected range. The mixture's math (its max-range
reading, its numerics) and draws from it are in :mod:`~gbptorch.models.beam_density`, the EM
fit of its parameters in :mod:`~gbptorch.models.beam_fit`; both are importable from here.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import torch
from torch import Tensor, nn

from gbptorch.models.base import MeasurementModel, scan_beams
from gbptorch.models.beam_density import (
    _COMPONENTS,
    _SHORT_FLOOR,  # noqa: F401  (importable from here)
    _check_max_bin,
    _check_positive,
    _check_weights,
    _fast_beam_log_density,
    beam_component_log_densities,
    beam_log_density,
    sample_beam_ranges,
)
from gbptorch.models.beam_fit import fit_beam_model
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan
from gbptorch.validation import integer, number

__all__ = [
    "BeamModel",
    "beam_component_log_densities",
    "beam_log_density",
    "sample_beam_ranges",
    "fit_beam_model",
]


class BeamModel(MeasurementModel):
    """The ray-cast beam mixture model (:mod:`~gbptorch.models.beam_density` has the math).

    Args:
        caster: any :class:`~gbptorch.raycast.base.RayCaster`; expected ranges are
            ``caster.cast(sensor_poses, scan.angles)``. Its ``range_max`` should be at least the
            scans' ``range_max`` (expected ranges are clamped to ``range_max``).
        w_hit, w_short, w_max, w_rand: mixture weights (non-negative, normalised to sum 1).
        sigma_hit: std (m) of the hit component.
        lambda_short: rate (1/m) of the short component.
        max_bin: width (m) of the max-range bin (0: point mass, the default).
        range_max: the maximum range (m) of the mixture; ``None`` uses each scan's ``range_max``.
        trainable: make the raw parameters require gradients (off by default: the filter's
            hot loop then builds no autograd graph).
        chunk_beams: the mixture is evaluated in pose chunks of about this many beams (cache).
        cast_chunk_beams: expected ranges are cast in pose chunks of about this many beams
            (bounds memory; large, since casters have a per-call overhead).
        sensor_offset: the sensor's pose on the robot.

    Parameters are stored unconstrained: ``raw_log_weights (4,)`` (``log_softmax`` gives the log
    weights; ``-inf`` for a zero weight), ``raw_sigma_hit = log sigma_hit``,
    ``raw_lambda_short = log lambda_short``.

    Example:
        >>> import torch
        >>> from gbptorch.maps import office
        >>> from gbptorch.models import BeamModel
        >>> from gbptorch.raycast import make_caster
        >>> from gbptorch.scans import beam_angles
        >>> from gbptorch.sim import ScanSimulator
        >>> caster = make_caster("exact", office(), 10.0)
        >>> pose = torch.tensor([[2.5, 7.0, 0.3]])
        >>> scan = ScanSimulator(caster, sigma_hit=0.05).simulate(
        ...     pose, beam_angles(61), torch.Generator().manual_seed(0))[0]  # ranges (61,)
        >>> particles = pose + torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.2]])
        >>> model = BeamModel(caster, sigma_hit=0.1)
        >>> ll = model.log_likelihood(scan, particles)  # particles (P, 3) -> (P,)
        >>> ll.shape, ll.argmax().item()  # the true pose scores highest
        (torch.Size([3]), 0)
    """

    def __init__(
        self,
        caster: RayCaster,
        w_hit: float = 0.8,
        w_short: float = 0.1,
        w_max: float = 0.05,
        w_rand: float = 0.05,
        sigma_hit: float = 0.2,
        lambda_short: float = 0.1,
        max_bin: float = 0.0,
        range_max: Optional[float] = None,
        trainable: bool = False,
        chunk_beams: int = 1 << 16,
        cast_chunk_beams: int = 1 << 21,
        sensor_offset: Optional[Sequence[float]] = None,
    ) -> None:
        super().__init__(sensor_offset)
        if not isinstance(caster, RayCaster) and not hasattr(caster, "cast"):
            raise TypeError(f"caster must be a RayCaster, got {type(caster).__name__}")
        self.caster = caster
        w = _check_weights((w_hit, w_short, w_max, w_rand))
        self.raw_log_weights = nn.Parameter(torch.log(w).float(), requires_grad=trainable)
        self.raw_sigma_hit = nn.Parameter(torch.tensor(math.log(_check_positive(sigma_hit, "sigma_hit"))),
                                          requires_grad=trainable)
        self.raw_lambda_short = nn.Parameter(
            torch.tensor(math.log(_check_positive(lambda_short, "lambda_short"))), requires_grad=trainable)
        self.max_bin = number(max_bin, "max_bin", low=0.0)
        self.range_max = None if range_max is None else _check_positive(range_max, "range_max")
        if self.range_max is not None:
            _check_max_bin(self.max_bin, self.range_max)
        self.chunk_beams = integer(chunk_beams, "chunk_beams", low=1)
        self.cast_chunk_beams = integer(cast_chunk_beams, "cast_chunk_beams", low=1)

    # ------------------------------------------------------------------ parameters
    @property
    def log_weights(self) -> Tensor:
        """``(4,)`` log of the normalised weights ``(w_hit, w_short, w_max, w_rand)``."""
        return torch.log_softmax(self.raw_log_weights, dim=0)

    @property
    def weights(self) -> dict:
        """The normalised mixture weights as floats."""
        return dict(zip(_COMPONENTS, self.log_weights.exp().tolist()))

    def set_weights(self, w_hit: float, w_short: float, w_max: float, w_rand: float) -> None:
        w = _check_weights((w_hit, w_short, w_max, w_rand))
        with torch.no_grad():
            self.raw_log_weights.copy_(torch.log(w))

    @property
    def sigma_hit(self) -> Tensor:
        return self.raw_sigma_hit.exp()

    @sigma_hit.setter
    def sigma_hit(self, value: float) -> None:
        with torch.no_grad():
            self.raw_sigma_hit.fill_(math.log(_check_positive(value, "sigma_hit")))

    @property
    def lambda_short(self) -> Tensor:
        return self.raw_lambda_short.exp()

    @lambda_short.setter
    def lambda_short(self, value: float) -> None:
        with torch.no_grad():
            self.raw_lambda_short.fill_(math.log(_check_positive(value, "lambda_short")))

    @classmethod
    def from_fit(cls, caster: RayCaster, fit: Mapping[str, float], **kwargs) -> "BeamModel":
        """A model with the parameters returned by :func:`fit_beam_model`."""
        keys = _COMPONENTS + ("sigma_hit", "lambda_short")
        return cls(caster, **{k: float(fit[k]) for k in keys}, **kwargs)

    # ------------------------------------------------------------------ evaluation
    def expected_ranges(self, poses: Tensor, angles: Tensor) -> Tensor:
        """Ray-cast ranges ``(P, B)`` for robot poses ``(P, 3)`` (world) and beam angles ``(B,)``,
        in the poses' dtype and device (the caster runs on its grid's device)."""
        dev = getattr(getattr(self.caster, "grid", None), "device", poses.device)
        sp = self.sensor_poses(poses)
        z = self.caster.cast(sp.to(dev), angles.to(device=dev, dtype=poses.dtype))
        return z.to(dtype=poses.dtype, device=poses.device)

    def beam_log_likelihoods(self, scan: LaserScan, poses: Tensor, z_star: Optional[Tensor] = None) -> Tensor:
        """Per-beam ``log p(z_b | x)`` ``(P, B)`` (0 for invalid beams); ``z_star (P, B)``: the
        expected ranges when already cast."""
        self.check_inputs(scan, poses)
        ranges, valid, is_max = scan_beams(scan, poses)
        if z_star is None:
            z_star = self.expected_ranges(poses, scan.angles)
        range_max = scan.range_max if self.range_max is None else self.range_max
        if self.max_bin > 0.0 and self.range_max is None:
            _check_max_bin(self.max_bin, range_max, "the scan's range_max")
        lw = self.log_weights.to(poses.dtype)
        sigma, lam = self.sigma_hit.to(poses.dtype), self.lambda_short.to(poses.dtype)
        is_max = is_max | (ranges >= range_max)
        needs_grad = torch.is_grad_enabled() and any(q.requires_grad for q in self.parameters())
        if self.max_bin == 0.0 and not needs_grad and bool(lw[3] > -math.inf):  # in-place fast path
            lp = _fast_beam_log_density(ranges, z_star, is_max, range_max, lw, sigma, lam)
        else:
            lp = beam_log_density(ranges.clamp(max=range_max), z_star, is_max, range_max, lw, sigma, lam, self.max_bin)
        return torch.where(valid, lp, torch.zeros_like(lp))

    scores_casts = True

    def region_log_likelihood_from_casts(self, scans: LaserScan, casts: Tensor) -> Tensor:
        """``log p(z_t | X_c) = log (1/S) sum_s p(z_t | x_cs)`` ``(T, C)`` float64 from the expected
        ranges ``casts (C, S, B)`` of the ``S`` sensor poses ``x_cs`` per region (see
        :meth:`~gbptorch.models.base.MeasurementModel.region_log_likelihood_from_casts`)."""
        scans, casts = self.check_casts(scans, casts)
        z_star = casts.float()
        s = casts.shape[1]
        range_max = scans.range_max if self.range_max is None else self.range_max
        if self.max_bin > 0.0 and self.range_max is None:
            _check_max_bin(self.max_bin, range_max, "the scans' range_max")
        lw, sigma, lam = self.log_weights.float(), self.sigma_hit.float(), self.lambda_short.float()
        out = torch.empty(scans.ranges.shape[0], casts.shape[0], dtype=torch.float64, device=casts.device)
        for t in range(scans.ranges.shape[0]):
            ranges, valid, is_max = scan_beams(scans[t], z_star)
            lp = beam_log_density(ranges.clamp(max=range_max), z_star.clamp(max=range_max),
                                  is_max | (ranges >= range_max), range_max, lw, sigma, lam, self.max_bin)
            ll = torch.where(valid, lp, torch.zeros_like(lp)).sum(-1)  # (C, S)
            out[t] = torch.logsumexp(ll.double(), 1) - math.log(s)
        return out

    def log_likelihood(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``log p(z | x)`` for robot poses ``poses (P, 3)`` (world) -> ``(P,)``: the sum over valid
        beams (a scan with no valid beam scores 0 at every pose)."""
        self.check_inputs(scan, poses)
        p = poses.shape[0]
        if scan.ranges.dim() == 1:
            keep = torch.nonzero(scan.valid).squeeze(1)
            if keep.numel() == 0:
                return torch.zeros(p, dtype=poses.dtype, device=poses.device)
            if keep.numel() < scan.num_beams:  # cast only the beams that count
                scan = scan.select(keep.to(scan.angles.device))
        b = scan.num_beams
        step = max(1, self.chunk_beams // b)  # arithmetic chunk (cache sized)
        cast_step = max(step, self.cast_chunk_beams // b)  # casting chunk (casters have per-call overhead)
        out = torch.empty(p, dtype=poses.dtype, device=poses.device)
        for c0 in range(0, p, cast_step):
            c1 = min(p, c0 + cast_step)
            z_star = self.expected_ranges(poses[c0:c1], scan.angles)
            for s0 in range(c0, c1, step):
                s1 = min(c1, s0 + step)
                sub = scan if scan.ranges.dim() == 1 else scan[s0:s1]
                out[s0:s1] = self.beam_log_likelihoods(sub, poses[s0:s1], z_star[s0 - c0:s1 - c0]).sum(-1)
        return out
