"""Monte Carlo localization: a batched particle filter (Probabilistic Robotics Table 8.2), with
augmented-MCL random injection (Table 8.3) and KLD-adaptive particle counts (Fox 2003).

Convention:
    ``particles (P, 3)`` robot poses in the map frame, ``log_weights (P,)`` normalised
    (``logsumexp == 0``). ``predict(odom_prev, odom_now)`` samples the motion model;
    ``update(scan)`` adds ``model.log_likelihood(scan, particles)`` and normalises in float64
    by max-subtraction (:func:`gbptorch.filters.resampling.log_normalize`: the weights sum to 1
    and the ESS lies in ``[1, P]`` for any finite log-likelihoods, even around ``-1e30``), then
    resamples when the effective sample size drops below ``ess_threshold * P`` (always, when KLD
    sampling or injection is active). Nothing ever becomes NaN: NaN or ``+inf``
    log-likelihoods are invalid and count as ``-inf`` (weight 0, as in the histogram filter),
    with a :class:`NonFiniteLikelihoodWarning` naming their count; when no particle keeps a
    finite weight the filter re-initialises (uniformly over the free space of ``grid`` when it
    has one, else it keeps the particles with uniform weights) and reports it in
    :attr:`ParticleFilter.last_update` and :attr:`ParticleFilter.num_reinitializations`.
An update that carries no information (every particle off the map, no beam of the scan scored,
all weights equal) warns once per run (:class:`~gbptorch.filters.checks.DegenerateUpdateWarning`)
and is counted in :attr:`ParticleFilter.degenerate` (``.counts``) and ``UpdateInfo.details``.

Inputs are checked where they enter, with a ``ValueError`` naming the argument: odometry
(finite, coordinates within :data:`gbptorch.motion.MAX_ODOMETRY`), ``initialize_gaussian``'s
``mean`` (finite) and ``cov`` (finite, symmetric positive semi-definite), particles (finite)
and the KLD settings.

Augmented MCL: ``w_avg`` is the weighted mean likelihood of the scan (the filter's marginal
likelihood ``p(z_t | z_{1:t-1})``); ``w_slow += alpha_slow (w_avg - w_slow)`` and likewise
``w_fast`` (both kept in log space, so likelihoods of 10^-300 do not underflow, and both start
at the first ``w_avg`` as in amcl). At each resampling every particle is replaced with
probability ``max(0, 1 - w_fast / w_slow)`` by a pose uniform over free space. Use
``alpha_slow << alpha_fast`` (e.g. ``(0.001, 0.1)``).

KLD sampling (Fox, IJRR 2003): the number of particles kept at each resampling adapts to the
spread of the cloud (:mod:`gbptorch.filters.kld_sampling`). The checks of poses and of the
model's log-likelihoods are in :mod:`gbptorch.filters.checks`.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor

from gbptorch.filters.checks import (
    DegenerateUpdates, DegenerateUpdateWarning, NonFiniteLikelihoodWarning, _check_poses, check_log_likelihoods,
    warn_invalid_log_likelihoods,
)
from gbptorch.filters.kld_sampling import _KLD, kld_bound, kld_sample_size
from gbptorch.filters.protocol import UpdateInfo, check_mean_cov, psd_factor, run_steps
from gbptorch.filters.resampling import (
    effective_sample_size, log_normalize, normalize_log_weights, resample, tempering_exponent,
)
from gbptorch.geometry import circular_mean, wrap_angle
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.models.uniform import UniformModel
from gbptorch.motion import OdometryMotionModel, check_odometry
from gbptorch.validation import device_of, dtype_of, integer, number, positive_numbers

__all__ = ["ParticleFilter", "UpdateInfo", "kld_bound", "NonFiniteLikelihoodWarning", "DegenerateUpdateWarning"]


class ParticleFilter:
    """Particle filter over robot poses with any :class:`gbptorch.models.MeasurementModel`.

    Args:
        model: measurement model: ``model.log_likelihood(scan, poses (P, 3)) -> (P,)``.
        motion: an :class:`OdometryMotionModel` (or anything with its ``sample``).
        num_particles: ``P`` (the initial count; the maximum under KLD unless given there).
        resampling: ``"systematic"`` (= ``"low_variance"``), ``"stratified"`` or ``"multinomial"``.
        ess_threshold: resample when ``ESS / P`` falls below this (1.0: every update).
        augmented: ``None`` or ``(alpha_slow, alpha_fast)`` for augmented-MCL injection (Table 8.3):
            at each resampling a share ``max(0, 1 - w_fast / w_slow)`` of the particles is replaced
            (``w_slow``, ``w_fast``: slow and fast running averages of the scans' marginal
            likelihood, so the share grows when the scans stop fitting the cloud).
        injection: where the augmented-MCL particles come from: ``"global"`` (uniform over the
            map's free space, the book's; needs ``grid``) or ``"local"`` (resampled particles moved
            by Gaussian noise of std ``injection_spread``: the cloud expands when it stops
            fitting the scans, as expansion resetting does).
        local_share: at every prediction this share of the particles gets an extra Gaussian
            move of std ``injection_spread`` (a defensive mixture in the proposal, weighed by the
            next scan like every other draw: a filter that tracks survives an odometry failure
            its motion noise does not cover, such as wheel slip along a corridor, or a robot
            reversing while its odometry reports forward motion when the motion model's
            ``reverse_probability`` is not learned).
        injection_spread: ``(m, m, rad)`` std of the local moves.
        min_ess: adaptive tempering: when an update would leave fewer than ``min_ess * P``
            effective particles, the scan's log-likelihoods are multiplied by the largest
            ``beta < 1`` that keeps that many (:func:`~gbptorch.filters.resampling.tempering_exponent`;
            ``UpdateInfo.tempering``). A likelihood sharper than the cloud can represent (a
            precise model, a cloud lagging behind the odometry) then narrows the cloud over a few
            scans instead of collapsing it onto one particle; ``0``: the plain Bayes update.
        kld: ``None`` or ``dict(epsilon, z, bin_size, min_particles, max_particles)``.
        generator: ``torch.Generator`` for every random draw (motion, resampling, injection).
        grid: the map: global initialisation, injection, re-initialisation.
        device, dtype: of the particles (default: the grid's device, float32).
        clearance: free-space samples keep this distance (m) from obstacles.
        map_prior: ``None`` (default) or ``"occupied"`` / ``"not_free"``: particles whose cell is
            occupied (or, with ``"not_free"``, occupied, unknown or off the map) get weight 0 in
            every update and are not passed to the model at all: the map says the robot cannot
            be there (and a model may be slow exactly there, e.g. the GBP's moment-table
            fallback for cells its table does not cover). Needs ``grid``. Cast-based
            models score a pose inside a wall from casts that start in the wall (range 0) and
            a few that leave it: a broad, uninformative local model, which can outscore the
            truth where the truth is poorly explained (measured on the Intel log,
            docs/real_data.md).

    Example:
        One predict / update cycle, tracking from a known start pose:

        >>> import math, torch
        >>> from gbptorch.filters import ParticleFilter
        >>> from gbptorch.maps import office
        >>> from gbptorch.models import LikelihoodFieldModel
        >>> from gbptorch.motion import OdometryMotionModel
        >>> from gbptorch.raycast import make_caster
        >>> from gbptorch.scans import beam_angles
        >>> from gbptorch.sim import ScanSimulator
        >>> grid = office()
        >>> pf = ParticleFilter(LikelihoodFieldModel(grid), OdometryMotionModel(), 1000, grid=grid,
        ...                     generator=torch.Generator().manual_seed(0))
        >>> start = torch.tensor([2.5, 7.0, 0.3])
        >>> pf.initialize_gaussian(start, torch.diag(torch.tensor([0.2, 0.2, 0.1]) ** 2))
        >>> odom = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]])  # 0.2 m straight ahead
        >>> pf.predict(odom[0], odom[1])
        >>> truth = start + torch.tensor([0.2 * math.cos(0.3), 0.2 * math.sin(0.3), 0.0])
        >>> sim = ScanSimulator(make_caster("exact", grid, 10.0))
        >>> info = pf.update(sim.simulate(truth[None], beam_angles(61), torch.Generator().manual_seed(1))[0])
        >>> mean, cov = pf.estimate()  # (3,), (3, 3)
        >>> bool((mean[:2] - truth[:2]).norm() < 0.3), cov.shape
        (True, torch.Size([3, 3]))
    """

    def __init__(self, model, motion: OdometryMotionModel, num_particles: int = 500, resampling: str = "systematic",
                 ess_threshold: float = 0.5, augmented: Optional[Sequence[float]] = None,
                 injection: str = "global", local_share: float = 0.1,
                 injection_spread: Sequence[float] = (0.5, 0.5, 0.1), min_ess: float = 0.0,
                 kld: Optional[dict] = None, generator: Optional[torch.Generator] = None,
                 grid: Optional[OccupancyGrid] = None, device=None, dtype: torch.dtype = torch.float32,
                 clearance: float = 0.0, map_prior: Optional[str] = None) -> None:
        num_particles = integer(num_particles, "num_particles", low=1)
        ess_threshold = number(ess_threshold, "ess_threshold", low=0.0, high=1.0)
        dtype = dtype_of(dtype, "dtype (of the particles)")
        device = device_of(device, "device")
        resample(torch.zeros(1), resampling)  # validates the name
        if map_prior not in (None, "occupied", "not_free"):
            raise ValueError(f"map_prior must be None, 'occupied' or 'not_free', got {map_prior!r}")
        if map_prior is not None and grid is None:
            raise ValueError("map_prior needs the map: pass grid=")
        self.map_prior = map_prior
        self.model = model
        self.motion = motion
        self.resampling = resampling
        self.ess_threshold = float(ess_threshold)
        self.generator = generator
        self.grid = grid
        self.clearance = number(clearance, "clearance", low=0.0)
        self.device = device if device is not None else (grid.device if grid is not None else torch.device("cpu"))
        self.dtype = dtype
        if augmented is not None:
            if isinstance(augmented, (str, bytes)) or not hasattr(augmented, "__len__") or len(augmented) != 2:
                raise ValueError(f"augmented must be (alpha_slow, alpha_fast), two numbers in (0, 1), got {augmented!r}")
            a_slow = number(augmented[0], "augmented alpha_slow", low=0.0, high=1.0, low_open=True, high_open=True)
            a_fast = number(augmented[1], "augmented alpha_fast", low=0.0, high=1.0, low_open=True, high_open=True)
            if not (0 < a_slow < 1 and 0 < a_fast < 1):
                raise ValueError(f"augmented needs 0 < alpha_slow, alpha_fast < 1, got {augmented}")
            if grid is None and injection == "global":
                raise ValueError("augmented MCL injects poses from free space: pass grid=")
            self.augmented: Optional[tuple[float, float]] = (a_slow, a_fast)
        else:
            self.augmented = None
        if injection not in ("global", "local"):
            raise ValueError(f"injection must be 'global' or 'local', got {injection!r}")
        self.injection = injection
        self.local_share = number(local_share, "local_share", low=0.0, high=1.0)
        self.injection_spread = positive_numbers(injection_spread, "injection_spread", 3, " (m, m, rad)")
        self.min_ess = number(min_ess, "min_ess", low=0.0, high=1.0)
        self.kld: Optional[_KLD] = _KLD.from_config(kld, num_particles) if kld is not None else None
        self.num_particles_init = int(num_particles)
        self.log_w_slow: Optional[float] = None
        self.log_w_fast: Optional[float] = None
        self.num_reinitializations = 0
        self.num_updates = 0
        self.degenerate = DegenerateUpdates("ParticleFilter")
        self.last_update = UpdateInfo()
        self._particles = torch.zeros(num_particles, 3, dtype=dtype, device=self.device)
        self.log_weights = torch.full((num_particles,), -math.log(num_particles), dtype=dtype, device=self.device)
        if hasattr(model, "prepare"):
            model.prepare()  # precomputation (e.g. the GBP's moment table) now, not in the first update

    # ------------------------------------------------------------------ state
    @property
    def particles(self) -> Tensor:
        """``(P, 3)`` particle poses in the map frame. Setting checks them (``(P >= 1, 3)``,
        finite: ``ValueError`` naming ``particles``), converts to the filter's dtype and device
        and wraps the headings; a new count ``P`` resets the weights to uniform."""
        return self._particles

    @particles.setter
    def particles(self, value) -> None:
        p = _check_poses(value, "particles", self.dtype, self.device).clone()
        p[:, 2] = wrap_angle(p[:, 2])
        self._particles = p
        if self.log_weights.shape != (p.shape[0],):
            self._reset_weights()

    @property
    def num_particles(self) -> int:
        return int(self._particles.shape[0])

    @property
    def weights(self) -> Tensor:
        """``(P,)`` normalised weights."""
        return torch.exp(self.log_weights)

    def ess(self) -> float:
        """Effective sample size ``1 / sum w^2``, in ``[1, P]``."""
        return float(effective_sample_size(self.log_weights))

    def _rand(self, shape, dtype=None, normal: bool = False) -> Tensor:
        dev = self.generator.device if self.generator is not None else self.device
        draw = torch.randn if normal else torch.rand
        return draw(shape, generator=self.generator, device=dev, dtype=dtype or self.dtype).to(self.device)

    def _reset_weights(self) -> None:
        n = self.num_particles
        self.log_weights = torch.full((n,), -math.log(n), dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ initialisation
    def initialize(self, particles: Tensor, log_weights: Optional[Tensor] = None) -> None:
        """Set the particles ``(P, 3)`` (finite; headings wrapped) and optional log-weights
        ``(P,)`` (normalised here; NaN / ``+inf`` count as ``-inf``)."""
        p = _check_poses(particles, "particles", self.dtype, self.device).clone()
        p[:, 2] = wrap_angle(p[:, 2])
        if log_weights is not None:
            log_weights = torch.as_tensor(log_weights)
            if log_weights.shape != (p.shape[0],):
                raise ValueError(f"log_weights must be ({p.shape[0]},) like the particles, "
                                 f"got {tuple(log_weights.shape)}")
        self._particles = p
        if log_weights is None:
            self._reset_weights()
        else:
            self.log_weights = normalize_log_weights(log_weights.to(device=self.device, dtype=self.dtype))
        self.log_w_slow = self.log_w_fast = None

    def initialize_gaussian(self, mean, cov, num_particles: Optional[int] = None) -> None:
        """Particles ``~ N(mean (3,), cov (3, 3))`` (heading wrapped); ``cov`` may also be the
        ``(3,)`` variances. ``mean`` must be finite and ``cov`` finite, symmetric and positive
        semi-definite (``ValueError`` naming the argument otherwise)."""
        n = num_particles or self.num_particles_init
        mean, cov = check_mean_cov(mean, cov)
        chol = psd_factor(cov)
        dev = self.generator.device if self.generator is not None else self.device
        z = torch.randn(n, 3, generator=self.generator, device=dev, dtype=torch.float64).cpu()
        self.initialize(mean[None] + z @ chol.T)

    def initialize_global(self, grid: Optional[OccupancyGrid] = None, num_particles: Optional[int] = None) -> None:
        """Particles uniform over the free space of ``grid`` (default: the filter's grid)."""
        grid = grid if grid is not None else self.grid
        if grid is None:
            raise ValueError("initialize_global needs a grid (pass grid= here or to the filter)")
        n = num_particles or self.num_particles_init
        self.initialize(grid.sample_free_poses(n, generator=self.generator, clearance=self.clearance,
                                               dtype=self.dtype).to(self.device))

    def initialize_uniform(self) -> None:
        """The :class:`~gbptorch.filters.Filter` protocol's uniform belief: particles uniform
        over the free space of the filter's grid (:meth:`initialize_global`; ``ValueError``
        without a grid)."""
        self.initialize_global()

    # ------------------------------------------------------------------ filtering
    def predict(self, odom_prev: Tensor, odom_now: Tensor) -> None:
        """Motion update: sample ``x_t ~ p(x_t | x_{t-1}, u_t)`` for every particle (and move
        a share ``local_share`` of them further, see the class docstring).

        ``odom_prev``, ``odom_now``: odometry poses ``(3,)`` (or ``(P, 3)``), any frame; they must
        be finite with coordinates within :data:`gbptorch.motion.MAX_ODOMETRY` (``ValueError``
        naming the argument)."""
        odom_prev = check_odometry(odom_prev, "odom_prev")
        odom_now = check_odometry(odom_now, "odom_now")
        particles = self.motion.sample(self._particles, odom_prev, odom_now, self.generator)
        if self.local_share > 0:
            moved = self._rand((particles.shape[0],), torch.float64) < self.local_share
            k = int(moved.sum())
            if k:
                spread = torch.tensor(self.injection_spread, dtype=particles.dtype, device=particles.device)
                new = particles[moved] + self._rand((k, 3), particles.dtype, normal=True) * spread
                particles = particles.clone()
                particles[moved] = torch.cat([new[:, :2], wrap_angle(new[:, 2:])], dim=-1)
        self._particles = particles

    def update(self, scan, resample_if_needed: bool = True) -> UpdateInfo:
        """Measurement update with ``scan`` (one scan, ``ranges (B,)``); returns (and stores in
        :attr:`last_update`) an :class:`UpdateInfo`."""
        self.num_updates += 1
        info = UpdateInfo(step=self.num_updates)
        scored = None  # None: every particle; else the mask of particles the map prior allows
        if self.map_prior is not None:
            # particles the map prior rules out get weight 0 and are not scored at all (a
            # model may be expensive exactly there: cells its tables do not cover)
            state = self.grid.state_at(self.particles[:, :2])
            off = state == CellState.OCCUPIED if self.map_prior == "occupied" else state != CellState.FREE
            info.off_free = int(off.sum())
            scored = ~off
        poses = self.particles if scored is None else self.particles[scored]
        with torch.no_grad():  # the filter never differentiates through the model
            part = self.model.log_likelihood(scan, poses) if poses.shape[0] else poses.new_zeros(0)
        part = check_log_likelihoods(part, poses.shape[0], "model.log_likelihood").to(device=self.device,
                                                                                      dtype=torch.float64)
        if scored is None:
            ll, bad = part, ~torch.isfinite(part)
        else:
            ll = torch.full((self.num_particles,), -math.inf, dtype=torch.float64, device=self.device)
            ll[scored] = part
            bad = ~torch.isfinite(ll) & scored
        info.nonfinite = int(bad.sum())
        if info.nonfinite:
            warn_invalid_log_likelihoods(ll, "particles")
        ll = torch.where(bad, torch.full_like(ll, -math.inf), ll)
        inside = None
        if self.grid is not None:
            inside = self.grid.in_bounds(*self.grid.world_to_cell(self.particles[:, :2]))
        kinds = self.degenerate.check(ll, informative_model=not isinstance(self.model, UniformModel), scan=scan,
                                      inside=inside)
        if kinds:
            info.details["degenerate"] = kinds
        prior = self.log_weights.to(torch.float64)
        lw, total = log_normalize(prior + ll)  # float64, max-subtracted
        if self.min_ess > 0 and bool(torch.isfinite(total)):
            target = min(self.min_ess * self.num_particles, 0.999 * float(effective_sample_size(prior)))
            beta = tempering_exponent(prior, ll, target)
            if beta < 1.0:
                info.tempering = beta
                lw, _ = log_normalize(prior + torch.where(torch.isfinite(ll), beta * ll, ll))
        if not bool(torch.isfinite(total)):
            info.reinitialized = True
            self.num_reinitializations += 1
            if self.grid is not None:
                self.initialize_global()
            else:
                self._reset_weights()
                self.log_w_slow = self.log_w_fast = None
            info.ess = float(self.num_particles)
            info.num_particles = self.num_particles
            self.last_update = info
            return info
        info.log_marginal = float(total)
        self.log_weights = lw.to(self.dtype)
        info.ess = min(max(float(torch.exp(-torch.logsumexp(2.0 * lw, dim=0))), 1.0), float(self.num_particles))
        if self.augmented is not None:
            a_slow, a_fast = self.augmented
            lwa = float(total)
            if self.log_w_slow is None:
                self.log_w_slow = self.log_w_fast = lwa
            else:
                self.log_w_slow = float(torch.logaddexp(torch.tensor(math.log1p(-a_slow) + self.log_w_slow),
                                                        torch.tensor(math.log(a_slow) + lwa)))
                self.log_w_fast = float(torch.logaddexp(torch.tensor(math.log1p(-a_fast) + self.log_w_fast),
                                                        torch.tensor(math.log(a_fast) + lwa)))
        info.inject_probability = self.inject_probability()
        if resample_if_needed and (info.ess < self.ess_threshold * self.num_particles or self.kld is not None
                                   or info.inject_probability > 0):
            info.injected = self.resample()
            info.resampled = True
        info.num_particles = self.num_particles
        self.last_update = info
        return info

    def step(self, odom_prev: Tensor, odom_now: Tensor, scan) -> UpdateInfo:
        """``predict`` then ``update``."""
        self.predict(odom_prev, odom_now)
        return self.update(scan)

    def run(self, odometry: Tensor, scans, index=None, return_info: bool = False):
        """Filter along a log from the current state: update with scan ``index[0]``, then for each
        next index predict with the odometry between the two indices and update.

        Args:
            odometry: ``(T, 3)`` odometry poses (any frame), one per scan.
            scans: ``T`` scans, indexable (a ``LaserScan`` with ranges ``(T, B)``).
            index: the time steps to use, increasing (default: all ``T``).
            return_info: also return the per-step diagnostics.

        Returns:
            ``(len(index), 3)`` float64 pose estimates after each update; with
            ``return_info=True`` the pair ``(estimates, infos)``, ``infos`` the list of the
            :class:`UpdateInfo` of each update (ESS, re-initialisation, resampling, ...; the
            last one is :attr:`last_update`).

        Example:
            >>> est, infos = pf.run(odometry, scans, return_info=True)  # doctest: +SKIP
            >>> [i.ess for i in infos], sum(i.reinitialized for i in infos)  # doctest: +SKIP
        """
        steps = run_steps(odometry, scans, index, "scans")
        est, infos = [], []
        for k, i in enumerate(steps):
            if k:
                self.predict(odometry[steps[k - 1]].to(self.dtype), odometry[i].to(self.dtype))
            infos.append(self.update(scans[i]))
            est.append(self.estimate()[0].to(torch.float64))
        est_t = torch.stack(est)
        return (est_t, infos) if return_info else est_t

    def inject_probability(self) -> float:
        """Augmented MCL's ``max(0, 1 - w_fast / w_slow)`` (0 when disabled)."""
        if self.augmented is None or self.log_w_slow is None:
            return 0.0
        return max(0.0, 1.0 - math.exp(min(0.0, self.log_w_fast - self.log_w_slow)))

    def resample(self) -> int:
        """Resample (KLD-sized when enabled, with injection when augmented); weights become
        uniform. Returns the number of injected particles."""
        if self.kld is not None:
            idx = self._kld_indices()
        else:
            idx = resample(self.log_weights, self.resampling, self.num_particles, self.generator)
        particles = self._particles[idx.to(self.device)]
        injected = 0
        p_inj = self.inject_probability()
        if p_inj > 0:
            mask = self._rand((particles.shape[0],), torch.float64) < p_inj
            injected = int(mask.sum())
            if injected:
                if self.injection == "global":
                    new = self.grid.sample_free_poses(injected, generator=self.generator, clearance=self.clearance,
                                                      dtype=self.dtype).to(self.device)
                else:
                    spread = torch.tensor(self.injection_spread, dtype=self.dtype, device=self.device)
                    new = particles[mask] + self._rand((injected, 3), self.dtype, normal=True) * spread
                    new = torch.cat([new[:, :2], wrap_angle(new[:, 2:])], dim=-1)
                particles = particles.clone()
                particles[mask] = new
        self._particles = particles
        self._reset_weights()
        return injected

    def _kld_indices(self) -> Tensor:
        n_max = int(self.kld.max_particles)
        idx = resample(self.log_weights, self.resampling, n_max, self.generator)
        dev = self.generator.device if self.generator is not None else self.device
        perm = torch.randperm(n_max, generator=self.generator, device=dev).to(idx.device)
        idx = idx[perm]
        return idx[:kld_sample_size(self.particles[idx.to(self.device)], self.kld)]

    # ------------------------------------------------------------------ estimates
    def estimate(self) -> tuple[Tensor, Tensor]:
        """Weighted mean ``(3,)`` (circular mean for theta) and covariance ``(3, 3)`` (heading
        residuals wrapped around the circular mean)."""
        w = torch.exp(normalize_log_weights(self.log_weights.to(torch.float64)))
        p = self.particles.to(torch.float64)
        mx = (w * p[:, 0]).sum()
        my = (w * p[:, 1]).sum()
        mth = circular_mean(p[:, 2], w, dim=0)
        mean = torch.stack([mx, my, mth])
        d = torch.stack([p[:, 0] - mx, p[:, 1] - my, wrap_angle(p[:, 2] - mth)], dim=-1)
        cov = (w[:, None] * d).T @ d
        return mean.to(self.dtype), cov.to(self.dtype)

    def fraction_within(self, pose: Tensor, radius: float) -> float:
        """Weighted fraction of particles whose position lies within ``radius`` m of ``pose``."""
        radius = number(radius, "radius (m)", finite=False)
        pose = torch.as_tensor(pose, dtype=self.dtype, device=self.device)
        d = torch.linalg.vector_norm(self.particles[:, :2] - pose[:2], dim=-1)
        return float((self.weights * (d <= radius).to(self.dtype)).sum())
