"""The beam (ray-cast) mixture model — Probabilistic Robotics §6.3, design §4.2.

Math:
    For a beam with measured range ``z``, expected range ``z*`` (ray cast from the pose, clamped
    to ``[0, range_max]``) and maximum range ``range_max``::

        p(z | x) = w_hit p_hit + w_short p_short + w_max p_max + w_rand p_rand

        p_hit   = eta N(z; z*, sigma_hit^2) on [0, range_max],
                  eta = 1 / (Phi((range_max - z*) / sigma_hit) - Phi(-z* / sigma_hit))
        p_short = lambda e^{-lambda z} / (1 - e^{-lambda z*})  for 0 <= z <= z*, else 0
        p_max   = point mass at range_max (a max-range reading)
        p_rand  = 1 / range_max on [0, range_max)

    and ``log p(z | x) = sum_b log p(z_b | x)`` over the valid beams (REP 117: NaN, -Inf and
    below-``range_min`` beams are dropped; +Inf and finite readings ``>= range_max`` are max-range
    readings). The mixture weights ``w_*`` are normalised to sum to one.

The max-range reading, exactly:
    ``p`` is a density with respect to the measure ``Lebesgue on [0, range_max) + Dirac at range_max``.
    With ``max_bin = 0`` (default) a max-range reading has probability ``w_max`` (the continuous
    components put no mass on a single point) and a reading ``z < range_max`` has density
    ``w_hit p_hit + w_short p_short + w_rand / range_max``; the total mass is exactly
    ``w_hit + w_short + w_rand + w_max = 1``. (Probabilistic Robotics instead adds the continuous
    densities at ``range_max`` to ``w_max``, mixing a density with a probability.) With
    ``max_bin = w > 0`` every reading in ``[range_max - w, range_max]`` is a max-range event whose
    probability is ``w_max`` plus the continuous components' mass in that bin: then a max-range
    reading also says "the expected range is near or beyond range_max", and the model is still
    normalised, over ``[0, range_max - w)`` plus the bin.

Numerics:
    Everything is in log space (``logaddexp``; ``log eta`` from two non-negative ``erf`` terms,
    so no cancellation). For ``z* -> 0`` (a pose inside a wall) ``p_short`` would collapse to a
    point mass at 0: its support is floored at ``short_floor`` (1 mm, or ``range_max`` if that is
    smaller), which keeps it normalised and finite. Far-tail beams give large negative but finite log-densities (``p_rand`` floors
    them when ``w_rand > 0``). With ``max_bin = 0``, ``w_rand > 0`` and no parameter gradient
    requested, :class:`BeamModel` evaluates the mixture in linear space with in-place ops (its
    log cannot underflow since the density is at least ``w_rand / range_max``); it matches the
    log-space :func:`beam_log_density` (tested) at about half the cost.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import torch
from torch import Tensor, nn

from gbptorch.models.base import MeasurementModel, scan_beams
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

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LN2 = math.log(2.0)
_COMPONENTS = ("w_hit", "w_short", "w_max", "w_rand")
_SHORT_FLOOR = 1e-3


def _log1mexp(x: Tensor) -> Tensor:
    """``log(1 - exp(x))`` for ``x <= 0``, stable at both ends (Mächler 2012)."""
    x = x.clamp(max=0.0)
    return torch.where(x > -_LN2, torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


def _log_ndtr_diff(a: Tensor, b: Tensor) -> Tensor:
    """``log(Phi(b) - Phi(a))`` for ``a <= b`` elementwise, stable in both tails."""
    straddle = (a <= 0) & (b >= 0)
    mid = torch.log1p(-(torch.special.ndtr(a.clamp(max=0.0)) + torch.special.ndtr(-b.clamp(min=0.0))))
    left = b < 0  # both in the left tail; else both in the right tail (mirror)
    lo = torch.where(left, a, -b)
    hi = torch.where(left, b, -a)
    lhi = torch.special.log_ndtr(hi)
    tail = lhi + _log1mexp(torch.special.log_ndtr(lo) - lhi)
    return torch.where(straddle, mid, tail)


def beam_component_log_densities(
    z: Tensor,
    z_star: Tensor,
    is_max: Tensor,
    range_max: float,
    sigma_hit: Tensor,
    lambda_short: Tensor,
    max_bin: float = 0.0,
    short_floor: float = _SHORT_FLOOR,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Log-densities of the four components (unweighted), w.r.t. Lebesgue on ``[0, range_max)`` plus
    the max-range point (see the module docstring).

    Args:
        z: ``(...)`` measured ranges in metres (finite; max-range readings may hold anything).
        z_star: ``(...)`` expected ranges (broadcast with ``z``), clamped to ``[0, range_max]``.
        is_max: ``(...)`` bool, the max-range readings.
        range_max: maximum range (m).
        sigma_hit, lambda_short: 0-dim tensors (std of p_hit in m, rate of p_short in 1/m).
        max_bin: width (m) of the max-range bin, 0 for a pure point mass.

    Returns:
        ``(log_hit, log_short, log_max, log_rand)``, each broadcast to ``z``'s shape.
    """
    zs = z_star.clamp(0.0, range_max)
    s2 = sigma_hit * math.sqrt(2.0)
    # log(1/eta): two non-negative erf terms (z* in [0, range_max]) -> no cancellation
    log_norm = torch.log(0.5 * (torch.erf(zs / s2) + torch.erf((range_max - zs) / s2)))
    zs_short = zs.clamp(min=min(short_floor, range_max))  # the floor never reaches past range_max
    log_short_norm = torch.log(lambda_short) - _log1mexp(-lambda_short * zs_short)
    neg_inf = torch.tensor(-math.inf, dtype=z.dtype, device=z.device)
    if max_bin > 0.0:
        lo = range_max - max_bin
        is_max = is_max | (z >= lo)
    zc = torch.where(is_max, torch.zeros_like(z), z)  # safe value for the continuous branch
    res = (zc - zs) / sigma_hit
    c_hit = -0.5 * res * res - torch.log(sigma_hit) - _LOG_SQRT_2PI - log_norm
    c_short = torch.where(zc <= zs_short, log_short_norm - lambda_short * zc, neg_inf)
    c_rand = torch.full_like(c_hit, -math.log(range_max))
    if max_bin > 0.0:
        m_hit = _log_ndtr_diff((lo - zs) / sigma_hit, (range_max - zs) / sigma_hit) - log_norm
        top = zs_short.clamp(max=range_max)
        gap = (top - lo).clamp(min=0.0)
        m_short = torch.where(top > lo, -lambda_short * lo + _log1mexp(-lambda_short * gap)
                              + log_short_norm - torch.log(lambda_short), neg_inf)
        m_rand = math.log(max_bin / range_max)
        log_hit = torch.where(is_max, m_hit, c_hit)
        log_short = torch.where(is_max, m_short, c_short)
        log_rand = torch.where(is_max, torch.full_like(c_rand, m_rand), c_rand)
    else:
        log_hit = torch.where(is_max, neg_inf, c_hit)
        log_short = torch.where(is_max, neg_inf, c_short)
        log_rand = torch.where(is_max, neg_inf, c_rand)
    log_max = torch.where(is_max, torch.zeros_like(c_hit), neg_inf)
    return log_hit, log_short, log_max, log_rand


def beam_log_density(
    z: Tensor,
    z_star: Tensor,
    is_max: Tensor,
    range_max: float,
    log_weights: Tensor,
    sigma_hit: Tensor,
    lambda_short: Tensor,
    max_bin: float = 0.0,
    short_floor: float = _SHORT_FLOOR,
) -> Tensor:
    """Per-beam ``log p(z | z*)`` of the mixture, shape of ``z`` (broadcast with ``z_star``).

    ``log_weights (4,)``: log of the normalised weights ``(w_hit, w_short, w_max, w_rand)``.
    Other arguments as :func:`beam_component_log_densities`."""
    comps = beam_component_log_densities(z, z_star, is_max, range_max, sigma_hit, lambda_short, max_bin, short_floor)
    out = comps[0] + log_weights[0]
    for k in (1, 3, 2):
        out = torch.logaddexp(out, comps[k] + log_weights[k])
    return out


def _fast_beam_log_density(z: Tensor, z_star: Tensor, is_max: Tensor, range_max: float, log_weights: Tensor,
                           sigma_hit: Tensor, lambda_short: Tensor, short_floor: float = _SHORT_FLOOR) -> Tensor:
    """:func:`beam_log_density` for ``max_bin = 0`` and ``w_rand > 0`` in linear space (about half
    the passes): the density ``w_hit p_hit + w_short p_short + w_rand / range_max`` is at least
    ``w_rand / range_max > 0``, so its log cannot underflow."""
    w = log_weights.exp()
    zs = z_star.clamp(0.0, range_max)
    k = 1.0 / (sigma_hit * math.sqrt(2.0))
    norm = torch.erf(zs * k).add_(torch.erf((range_max - zs) * k))  # 2 / eta
    res = (z - zs).mul_(k)
    p = res.square_().neg_().exp_().mul_(2.0 * w[0] / (sigma_hit * math.sqrt(2.0 * math.pi))).div_(norm)
    top = zs.clamp(min=min(short_floor, range_max))
    p_short = torch.expm1(-lambda_short * top).neg_().reciprocal_().mul_(torch.exp(-lambda_short * z))
    p_short.mul_(w[1] * lambda_short)
    p.add_(p_short.masked_fill_(z > top, 0.0)).add_(w[3] / range_max)
    return p.log_().masked_fill_(is_max, 0.0).add_(torch.where(is_max, log_weights[2], torch.zeros_like(log_weights[2])))


def _check_weights(weights: Sequence[float]) -> Tensor:
    names = _COMPONENTS if len(weights) == 4 else [f"weight {i}" for i in range(len(weights))]
    vals = []
    for n, v in zip(names, weights):
        try:
            vals.append(number(v, n, finite=False))  # a string or None: TypeError naming the weight
        except ValueError:
            vals.append(math.nan)  # NaN: reported below, with all four weights
    w = torch.as_tensor(vals, dtype=torch.float64)
    if w.shape != (4,) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
        raise ValueError(f"mixture weights (w_hit, w_short, w_max, w_rand) must be 4 finite non-negative numbers "
                         f"with a positive sum, got {list(weights)}")
    return w / w.sum()


def _check_positive(value: float, name: str) -> float:
    return number(value, name, low=0.0, low_open=True)


def _check_max_bin(max_bin: float, range_max: float, where: str = "range_max") -> None:
    if max_bin >= range_max:
        raise ValueError(f"max_bin must lie in [0, range_max): got max_bin={max_bin:g} >= {where}={range_max:g} "
                         f"(the max-range bin would hold more than the whole range)")


class BeamModel(MeasurementModel):
    """The ray-cast beam mixture model (module docstring has the math).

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


# ---------------------------------------------------------------------- simulation and fitting
def sample_beam_ranges(
    expected: Tensor,
    range_max: float,
    w_hit: float = 0.8,
    w_short: float = 0.1,
    w_max: float = 0.05,
    w_rand: float = 0.05,
    sigma_hit: float = 0.2,
    lambda_short: float = 0.1,
    generator: Optional[torch.Generator] = None,
    return_components: bool = False,
):
    """Draw ranges from the beam mixture (``max_bin = 0``): for each expected range in
    ``expected (N,)`` (clamped to ``[0, range_max]``) pick a component with the given weights, then
    draw from it (inverse CDFs; max-range draws are exactly ``range_max``). Returns ``(N,)`` ranges
    (and the ``(N,)`` long component indices 0..3 = hit, short, max, rand when
    ``return_components``). Uses ``generator`` for all randomness (CPU draws, moved to the
    input's device)."""
    w = _check_weights((w_hit, w_short, w_max, w_rand))
    zs = expected.detach().to(torch.float64).cpu().clamp(0.0, range_max)
    n = zs.shape[0]
    comp = torch.multinomial(w, n, replacement=True, generator=generator)
    u = torch.rand(n, generator=generator, dtype=torch.float64).clamp(1e-12, 1 - 1e-12)
    # hit: truncated normal by inverse CDF
    a = torch.special.ndtr(-zs / sigma_hit)
    b = torch.special.ndtr((range_max - zs) / sigma_hit)
    hit = (zs + sigma_hit * torch.special.ndtri(a + u * (b - a))).clamp(0.0, range_max * (1 - 1e-12))
    # short: truncated exponential on [0, max(z*, floor)]
    top = zs.clamp(min=min(_SHORT_FLOOR, range_max))
    short = -torch.log1p(u * torch.expm1(-lambda_short * top)) / lambda_short
    rand = u * range_max
    out = torch.where(comp == 0, hit, torch.where(comp == 1, short, torch.where(comp == 2, torch.full_like(u, range_max),
                                                                                rand)))
    out = out.to(dtype=expected.dtype, device=expected.device)
    return (out, comp.to(expected.device)) if return_components else out


def _maximise_1d(f, t: Tensor, steps: int = 3, h: float = 1e-4) -> Tensor:
    """A few safeguarded Newton steps maximising the scalar function ``f`` of a 0-dim float64
    ``t`` (derivatives by central differences with step ``h``; backtracking keeps each step an
    ascent step, so the EM stays monotone)."""
    t = t.detach().clone()
    with torch.no_grad():
        for _ in range(steps):
            f0, fp, fm = f(t), f(t + h), f(t - h)
            g = (fp - fm) / (2 * h)
            hess = (fp - 2 * f0 + fm) / (h * h)
            if not bool(torch.isfinite(g)):
                break
            step = (-g / hess if bool(hess < 0) else torch.sign(g) * 0.5).clamp(-1.0, 1.0)
            if float(step.abs()) < 1e-10:
                break
            accepted = False
            for _ in range(30):
                fc = f(t + step)
                if bool(torch.isfinite(fc)) and bool(fc >= f0):
                    t, accepted = t + step, True
                    break
                step = step / 2
            if not accepted:
                break
    return t


def fit_beam_model(
    measured: Tensor,
    expected: Tensor,
    range_max: float,
    init: Optional[Mapping[str, float]] = None,
    iters: int = 200,
    tol: float = 1e-8,
    exact_m_step: bool = True,
    newton_steps: int = 3,
) -> dict:
    """Learn the beam model's intrinsic parameters by EM (Probabilistic Robotics Table 6.2).

    Args:
        measured: ``(N,)`` measured ranges (REP 117: NaN, -Inf and negative values are dropped;
            +Inf and values ``>= range_max`` are max-range readings).
        expected: ``(N,)`` expected (ray-cast) ranges for the same beams.
        range_max: maximum range (m).
        init: starting values for any of ``w_hit, w_short, w_max, w_rand, sigma_hit,
            lambda_short`` (defaults 0.4, 0.2, 0.2, 0.2, 0.5, 1.0).
        iters: maximum EM iterations.
        tol: stop when the mean log-likelihood improves by less than ``tol``.
        exact_m_step: maximise the exact expected log-likelihood for ``sigma_hit`` and
            ``lambda_short`` (a few Newton steps that account for the truncations of p_hit to
            [0, range_max] and of p_short to [0, z*]); ``False`` uses Table 6.2's closed forms
            ``sigma^2 = sum e_hit (z - z*)^2 / sum e_hit`` and
            ``lambda = sum e_short / sum e_short z``, which ignore them.
        newton_steps: safeguarded Newton steps per EM iteration for each of ``sigma_hit`` and
            ``lambda_short`` (a generalised EM: each step increases the expected log-likelihood).

    Unlike Table 6.2 the responsibilities include the current mixture weights (proper EM; the
    table's version omits them). The max-range reading is a point mass (``max_bin = 0``), so
    ``w_max`` is the fraction of max-range readings. Everything is batched over the N
    pairs, in float64.

    Returns:
        dict with ``w_hit, w_short, w_max, w_rand, sigma_hit, lambda_short`` (floats),
        ``log_likelihood`` (mean per-beam log-likelihood at the end), ``iterations`` and
        ``converged``. Pass it to :meth:`BeamModel.from_fit`.
    """
    if measured.shape != expected.shape or measured.dim() != 1:
        raise ValueError(f"measured and expected must both be (N,), got {tuple(measured.shape)} and "
                         f"{tuple(expected.shape)}")
    range_max = _check_positive(range_max, "range_max")
    z = measured.detach().to(torch.float64)
    zs = expected.detach().to(dtype=torch.float64, device=z.device).clamp(0.0, range_max)
    keep = ~torch.isnan(z) & (z >= 0) & torch.isfinite(zs)
    z, zs = z[keep], zs[keep]
    if z.numel() == 0:
        raise ValueError("fit_beam_model: no valid (measured, expected) pair")
    is_max = z >= range_max
    z = torch.where(is_max, torch.full_like(z, range_max), z)
    p = dict(w_hit=0.4, w_short=0.2, w_max=0.2, w_rand=0.2, sigma_hit=0.5, lambda_short=1.0)
    p.update(init or {})
    lw = torch.log(_check_weights([p[k] for k in _COMPONENTS])).to(z.device)
    t_sigma = torch.tensor(math.log(_check_positive(p["sigma_hit"], "sigma_hit")), dtype=torch.float64,
                           device=z.device)
    t_lambda = torch.tensor(math.log(_check_positive(p["lambda_short"], "lambda_short")), dtype=torch.float64,
                            device=z.device)
    prev = -math.inf
    converged = False
    it = 0
    ll = -math.inf
    for it in range(1, iters + 1):
        with torch.no_grad():
            comps = torch.stack(beam_component_log_densities(z, zs, is_max, range_max, t_sigma.exp(),
                                                             t_lambda.exp()))  # (4, N)
            joint = comps + lw[:, None]
            lse = torch.logsumexp(joint, dim=0)
            ll = float(lse.mean())
            resp = torch.exp(joint - lse)  # (4, N)
        if ll - prev < tol and it > 1:
            converged = True
            break
        prev = ll
        # M-step: weights
        nk = resp.sum(dim=1)
        lw = torch.log(nk / nk.sum())
        e_hit, e_short = resp[0], resp[1]
        cont = ~is_max
        if float(e_hit.sum()) > 0:
            if exact_m_step:
                sel = cont & (e_hit > 1e-12)
                eh, r2, zh = e_hit[sel], (z[sel] - zs[sel]) ** 2, zs[sel]
                tail = range_max - zh

                def f_sigma(t):  # sum e_hit log p_hit, p_hit truncated to [0, range_max]
                    s = t.exp()
                    s2 = s * math.sqrt(2.0)
                    lh = -0.5 * r2 / (s * s) - t - torch.log(0.5 * (torch.erf(zh / s2) + torch.erf(tail / s2)))
                    return (eh * lh).sum()
                t_sigma = _maximise_1d(f_sigma, t_sigma, steps=newton_steps)
            else:
                var = (e_hit * (z - zs) ** 2).sum() / e_hit.sum()
                t_sigma = 0.5 * torch.log(var.clamp(min=1e-12))
        if float(e_short.sum()) > 0:
            if exact_m_step:
                sel = cont & (e_short > 1e-12)
                es, zsh, top = e_short[sel], z[sel], zs[sel].clamp(min=_SHORT_FLOOR)

                def f_lambda(t):  # sum e_short log p_short, p_short truncated to [0, z*]
                    lam = t.exp()
                    return (es * (t - lam * zsh - _log1mexp(-lam * top))).sum()
                t_lambda = _maximise_1d(f_lambda, t_lambda, steps=newton_steps)
            else:
                t_lambda = torch.log(e_short.sum() / (e_short * z).sum().clamp(min=1e-12))
    w = lw.exp().tolist()
    out = dict(zip(_COMPONENTS, w))
    out.update(sigma_hit=float(t_sigma.exp()), lambda_short=float(t_lambda.exp()), log_likelihood=ll,
               iterations=it, converged=converged)
    return out
