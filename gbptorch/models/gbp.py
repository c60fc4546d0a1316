r"""Gaussian beam process (GBP) measurement model — Plagemann, Kersting, Pfaff, Burgard, RSS 2007.

A scan is a sample of a heteroscedastic Gaussian process over the beam angle. For each pose
``x`` the model builds a *local* GBP from scans ray-cast at poses drawn around it
(``x_s ~ N(x, diag(sigma_x^2))``, or uniform in a region for :meth:`~GBPModel.region_log_likelihood`)
and scores the observed scan with the GBP's predictive distribution (paper eq. 9-10):

.. math::

    \bar r_i &= \mathrm{E}[r_i], \quad z_i = \log(\mathrm{Var}[r_i] + \text{floor}),
    \quad v = \exp(m_g + W (z - m_g)),\quad W = K_g (K_g + s_g^2 I)^{-1} \\
    A &= K + \mathrm{diag}(v / S), \quad \mu^* = m + K A^{-1} (\bar r - m), \quad
    \Sigma^* = K - K A^{-1} K + \mathrm{diag}(v) \\
    \log p(z \mid x) &= \log \mathcal N(z_{\text{valid}}; \mu^*_{\text{valid}}, \Sigma^*_{\text{valid}})

with the range kernel ``K`` (a GPyTorch ``ScaleKernel(AngularMaternKernel)``, Matérn 5/2 of
the angular distance by default), the constant mean ``m`` = the average of ``rbar`` over the
beams (per pose), and the noise GP (GPyTorch ``ConstantMean``, ``ScaleKernel(AngularRBFKernel)``
and ``GaussianLikelihood``: mean ``m_g``, SE kernel ``K_g``, noise ``s_g^2``) as a fixed linear
smoother ``W`` shared by all particles. ``E[r_i]`` and ``Var[r_i]`` are the replicate mean and
variance of ``S`` casts (``moments="samples"``), or one lookup in a precomputed
:class:`~gbptorch.raycast.moments.MomentTable` (``moments="table"``); ``S`` is the number of
scans the local model is built from (``v / S`` is the noise of their mean) either way.

Solvers (``solver``): the Matérn process over the beam angle with the arc length along the
scan is a Gauss-Markov chain, so ``"state_space"`` evaluates the same density exactly by Kalman
filtering over the beams, ``O(B)`` per particle (:mod:`gbptorch.gp.state_space`); the dense
solvers ``"precision"`` and ``"covariance"`` (``O(B^3)``, :mod:`gbptorch.gp.batched`) serve the
chordal distance and are the references; ``"auto"`` picks the state-space solver wherever it is
exact (``nu`` 3/2 or 5/2 with ``distance="unwrapped"``, or ``"arc"`` over at most 180 degrees).

Outliers (``outlier_probability = eps > 0``; 0 is the paper's model): the joint Gaussian has no
outlier component, so one short or random reading on a beam with a small predictive variance
costs hundreds of nats (docs/gbp_outliers.md). With ``eps > 0`` (``outlier_method=
"sequential"``, default) the valid readings are scored one at a time in reverse angle order,
each given the casts and the readings after it, as the mixture ``(1 - eps) N(z_i; m_i, s_i) +
eps u`` (``u`` = ``outlier_density``, default ``1 / range_max``), with the Gaussian state
updated by the inlier responsibility and moment-matched: a normalised density of the scan,
smooth in the pose, equal to the paper's model at ``eps = 0``
(:func:`~gbptorch.gp.state_space.gbp_robust_log_likelihood`). ``outlier_method="hard"`` keeps
the older hard-classification score (one labelling of the ``2^B`` mixture; a lower bound,
discontinuous in the pose; dense solvers only). Learn ``eps`` from real scans with
:func:`gbptorch.models.gbp_fit.fit_outlier_probability` (EM).

Convention:
    * hyper-parameters are global (one set per map and sensor), learned once by
      :func:`gbptorch.models.gbp_fit.fit_gbp`; they live in the GPyTorch modules
      ``range_kernel``, ``noise_mean``, ``noise_kernel`` and ``noise_likelihood`` (float64,
      with constraints; :meth:`GBPModel.hyperparameters` gives them as floats). In ``eval()``
      mode (the default after construction) they are used as constants (cached kernel
      matrices, the Numba kernels); in ``train()`` mode the score is differentiable in them.
    * angles in radians, ranges in metres, variances m^2; ``poses (P, 3)`` robot poses in the map
      frame; ``scan.ranges`` ``(B,)`` shared by all poses or ``(P, B)``.
    * REP 117: NaN, -Inf and too-close beams drop out — the result is exactly the model of the
      scan with those beams removed (no reading and no cast at that angle). Max-range readings
      (+Inf or >= ``range_max``) are scored as the value ``range_max``
      (``max_range_readings="score"``, consistent with the casts, which are clamped to
      ``min(range_max, caster.range_max)``) or dropped like invalid beams (``"drop"``, the
      paper's choice). A pose whose scan has no scored beam gets log-likelihood 0.
    * sampling: by default the ``S`` standard offsets are *common random numbers* — one draw
      shared by every pose of a call — and *antithetic* (``+e`` and ``-e``), drawn from a
      generator seeded with ``seed`` when none is passed. The likelihood is then a
      deterministic, smooth function of the pose (batched == looped). Pass ``generator=`` for
      fresh draws; set ``common_random_numbers=False`` for independent draws per pose.
    * dtypes: the GP algebra runs in ``dtype`` (float64 by default); ray casting in the dtype of
      the poses (float32 in the filters); the result is returned in the dtype of the poses.

Example:
    >>> from gbptorch.maps.synthetic import office
    >>> from gbptorch.raycast import make_caster
    >>> caster = make_caster("exact", office(), range_max=10.0)
    >>> model = GBPModel(caster, samples=16)  # or fit_gbp(grid, caster, angles, ...)
    >>> angles = torch.linspace(-math.pi / 2, math.pi / 2, 31)
    >>> pose = torch.tensor([[2.5, 7.0, 0.3]])
    >>> scan = LaserScan(caster.cast(pose, angles)[0], angles, 0.05, 10.0)
    >>> model.log_likelihood(scan, pose).shape
    torch.Size([1])
    >>> model.solver_for(angles)  # exact and linear in the number of beams
    'state_space'
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import gpytorch
import torch
from gpytorch.constraints import Interval
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.gp.batched import (
    OUTLIER_TESTS,
    LowRankSmoother,
    NotPositiveDefiniteError,
    cholesky_jitter,
    masked_gaussian_log_prob,
    masked_smooth_log_noise,
    noise_smoother,
    outlier_robust_log_prob,
    precision_log_prob,
    predict_reduced,
    reduced_posterior,
    replicate_moments,
    sequential_outlier_log_prob,
    smooth_log_noise,
)
from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel
from gbptorch.gp.state_space import (
    STATE_SPACE_NUS,
    MaternChain,
    gbp_log_likelihood,
    gbp_robust_log_likelihood,
    kalman_smoother,
    state_space_exact,
)
from gbptorch.models.base import Extent, MeasurementModel, sample_region_poses
from gbptorch.validation import integer, number, optional_number, tensor
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan

__all__ = ["GBPModel", "DEFAULT_SIGMA_X", "HYPERPARAMETERS", "default_priors"]

DEFAULT_SIGMA_X = (0.05, 0.05, 0.02)
#: the GP hyper-parameters (module values) by name
HYPERPARAMETERS = ("range_lengthscale", "range_outputscale", "noise_mean", "noise_lengthscale",
                   "noise_outputscale", "noise_noise")
_DTYPES = {"float64": torch.float64, "float32": torch.float32}
SOLVERS = ("auto", "state_space", "precision", "covariance")
OUTLIER_METHODS = ("sequential", "hard")
MAX_RANGE_READINGS = ("score", "drop")
MOMENT_SOURCES = ("samples", "table")
UNKNOWN_CELLS = ("caster", "mixture")
FORMAT = "gbptorch.GBPModel"
FORMAT_VERSION = 2


def _dtype_name(dtype: torch.dtype) -> str:
    for k, v in _DTYPES.items():
        if v == dtype:
            return k
    raise ValueError(f"dtype must be torch.float64 or torch.float32, got {dtype}")


def _bounds(range_max: float) -> dict[str, tuple[float, float]]:
    """Physical bounds of each hyper-parameter (the modules' ``Interval`` constraints): a
    lengthscale between 0.001 rad and a full turn (noise: 10 rad), a range variance below
    ``range_max^2`` (ranges lie in ``[0, range_max]``), a noise level between 1e-8 m^2 and
    ``range_max^2``, the log-noise process' variances below 100 (a factor ``e^10`` of spread)."""
    top = float(range_max) ** 2
    return {"range_lengthscale": (1e-3, 2 * math.pi), "range_outputscale": (1e-8, top),
            "noise_mean": (math.log(1e-8), math.log(top)), "noise_lengthscale": (1e-3, 10.0),
            "noise_outputscale": (1e-6, 100.0), "noise_noise": (1e-6, 100.0)}


def default_priors(range_max: float = 10.0) -> dict[str, gpytorch.priors.Prior]:
    """Weak priors on the hyper-parameters (for refining on real scans, where a few wild
    readings should not move them far): log-normal lengthscales around 0.1 rad (range) and
    0.2 rad (noise), a log-normal range variance around 1 m^2, a normal log-noise mean around
    ``log(0.05^2)``, each two to three e-folds wide."""
    p = gpytorch.priors
    return {"range_lengthscale": p.LogNormalPrior(math.log(0.1), 1.5),
            "range_outputscale": p.LogNormalPrior(0.0, 2.5),
            "noise_mean": p.NormalPrior(math.log(0.05 ** 2), 3.0),
            "noise_lengthscale": p.LogNormalPrior(math.log(0.2), 1.5),
            "noise_outputscale": p.LogNormalPrior(0.0, 1.5),
            "noise_noise": p.LogNormalPrior(math.log(0.5), 1.5)}


class GBPModel(MeasurementModel):
    """Gaussian beam process measurement model (see the module docstring for the math).

    The default hyper-parameters are round values of what
    :func:`~gbptorch.models.gbp_fit.fit_gbp` learns on ``office()`` with 31 beams over 180
    degrees; fit them for your map and sensor.

    Args:
        caster: ray caster of the map (``cast(poses (P, 3), angles (B,)) -> (P, B)``).
        range_lengthscale: ``l`` of the range Matérn kernel (radians).
        range_outputscale: ``sigma_f^2`` (m^2).
        noise_mean: ``m_g``, the noise GP's constant mean (log m^2).
        noise_lengthscale: the noise GP's SE lengthscale (radians).
        noise_outputscale: the noise GP's signal variance ((log m^2)^2).
        noise_noise: ``s_g^2``, the noise GP's observation noise ((log m^2)^2).
        variance_floor: added to the range variances before the log (m^2); also the smallest
            noise level a beam effectively gets (think: the sensor's own noise).
        sigma_x: ``(sigma_x, sigma_y, sigma_theta)`` of the pose samples (m, m, rad); zeros give
            ``S`` identical scans (the fully peaked model).
        samples: ``S``, the scans the local model is built from.
        range_offset: ``b`` (m), added to the predicted ranges: a reading is ``f + b`` plus
            noise. Ray casting stops at the *boundary* of the first occupied cell, while the
            surface a mapped cell stands for lies inside it, so on a map built from scans the
            readings are longer than the casts by about half a cell (Intel log: median +2 cm
            at 5 cm cells). :func:`~gbptorch.models.gbp_fit.fit_gbp` learns it from real scans.
        nu: smoothness of the range kernel, 1.5 or 2.5 (the paper; default).
        distance: ``"unwrapped"`` (default: the arc length along the scan; equal to the paper's
            ``"arc"`` for fields of view up to 180 degrees, positive definite for any, and
            exactly Markov), ``"arc"`` (wrapped) or ``"chordal"`` (see :mod:`gbptorch.gp.kernels`).
        dtype: dtype of the GP linear algebra (float64 default; float32 runs the torch paths).
        seed: seed of the default (common, antithetic) pose offsets.
        antithetic: use offsets ``+e, -e`` (the sample mean pose is exactly ``x``).
        common_random_numbers: share the offsets among the poses of a call.
        backend: ``"batched"`` (default) or ``"gpytorch"`` (a batch GPyTorch ``ExactGP`` on the
            reduced data per pose; slow, the reference).
        solver: ``"auto"`` (default), ``"state_space"``, ``"precision"`` or ``"covariance"``
            (module docstring; :meth:`solver_for` tells which one ``"auto"`` takes).
        chunk_size: at most this many poses are evaluated together ...
        max_work_bytes: ... and fewer when the work arrays would exceed this many bytes.
        sensor_offset: the sensor's pose on the robot.
        outlier_probability: ``eps`` in ``[0, 1)`` (module docstring); 0 is the paper's model.
        outlier_density: ``u`` (1/m); ``None``: ``1 / scan.range_max``.
        outlier_method: ``"sequential"`` (default) or ``"hard"`` (module docstring).
        outlier_short_fraction: ``w``, the share of outliers that are *short* readings (an
            unmapped obstacle in front of the expected surface, the beam model's ``p_short``):
            the outlier density is ``(1 - w) u + w p_short(z)``, ``p_short(z) proportional to
            lambda exp(-lambda z) Phi((mu - z) / s)`` on ``z >= 0`` — exponential below the
            expected range ``mu`` with a soft cut-off of the beam's own noise std ``s`` (smooth
            in the pose; normalised in closed form). 0 (default): uniform outliers only.
        outlier_short_rate: ``lambda`` (1/m) of the short readings.
        outlier_test: the per-beam predictive of the ``"hard"`` method: ``"marginal"`` or ``"loo"``.
        max_range_readings: ``"score"`` (as ``range_max``, default) or ``"drop"``.
        moments: where ``E[r]``, ``Var[r]`` come from: ``"samples"`` (``S`` casts per particle,
            default) or ``"table"`` (a :class:`~gbptorch.raycast.moments.MomentTable` of the
            caster's map, built on first use with ``moment_table`` arguments; or pass a table).
            Point likelihoods only; region likelihoods and fresh ``generator`` draws cast.
        moment_table: keyword arguments of the table (e.g. ``theta_bins``, ``cache_dir``), or a
            :class:`~gbptorch.raycast.moments.MomentTable` built for this caster and ``sigma_x``.
        priors: optional GPyTorch priors by hyper-parameter name (see :func:`default_priors`),
            registered on the modules; :meth:`log_prior` sums them.
        unknown_cells: ``"caster"`` (default): unknown cells are what the caster makes of them
            (free, unless ``unknown_is_occupied``); ``"mixture"``: the scan's density is the
            mixture ``1/2 p(z | x, unknown cells free) + 1/2 p(z | x, unknown cells occupied)``
            (an unknown cell's occupancy prior), from two moment tables (``moments="table"``
            only). On maps built from scans the walls have unobserved gaps: with unknown cells
            free, the pose blur sends a share of the casts through them, and the moments of
            that bimodal cast (variances of metres where the reading matches the wall) penalise
            every pose near a gap by the log-determinant; with unknown cells occupied, readings
            into space the map has not seen become outliers. The mixture takes whichever
            hypothesis explains the scan (docs/real_data.md §6). Point likelihoods from the
            tables only: fresh ``generator`` draws and region likelihoods cast with the caster.
        effective_beams: ``N_eff``: :meth:`log_likelihood` returns ``min(1, N_eff / n)`` times
            the log-density of the scan, ``n`` its scored beams (a composite-likelihood power, as
            if the scan carried the evidence of ``N_eff`` independent beams). The GBP's predictive
            covariance is nearly diagonal, so the density treats the beams as independent, but
            real scans' residuals are correlated across beams (map errors, unmodelled objects,
            the pose blur's shared structure) and the product is overconfident: a particle filter
            collapses onto one pose on evidence that a few correlated beams carry
            (docs/real_data.md §6). ``None`` (default): the density itself; the tempered value is
            no longer a normalised density of the scan (only :meth:`log_likelihood` is scaled;
            fitting, region likelihoods and :meth:`outlier_responsibilities` are not).
    """

    def __init__(
        self,
        caster: RayCaster,
        range_lengthscale: float = 0.2,
        range_outputscale: float = 2.0,
        noise_mean: float = -4.0,
        noise_lengthscale: float = 0.12,
        noise_outputscale: float = 2.5,
        noise_noise: float = 1.2,
        variance_floor: float = 1e-4,
        sigma_x: Sequence[float] = DEFAULT_SIGMA_X,
        samples: int = 16,
        range_offset: float = 0.0,
        nu: float = 2.5,
        distance: str = "unwrapped",
        dtype: Union[torch.dtype, str] = torch.float64,
        seed: int = 0,
        antithetic: bool = True,
        common_random_numbers: bool = True,
        backend: str = "batched",
        solver: str = "auto",
        chunk_size: int = 4096,
        max_work_bytes: int = 1 << 29,
        sensor_offset: Optional[Sequence[float]] = None,
        outlier_probability: float = 0.0,
        outlier_density: Optional[float] = None,
        outlier_method: str = "sequential",
        outlier_short_fraction: float = 0.0,
        outlier_short_rate: float = 1.0,
        outlier_test: str = "marginal",
        max_range_readings: str = "score",
        moments: Any = "samples",
        moment_table: Any = None,
        priors: Optional[Mapping[str, Any]] = None,
        unknown_cells: str = "caster",
        effective_beams: Optional[float] = None,
    ) -> None:
        super().__init__(sensor_offset)
        if not isinstance(caster, RayCaster):
            raise TypeError(f"caster must be a RayCaster, got {type(caster).__name__}")
        if isinstance(dtype, str):
            if dtype not in _DTYPES:
                raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
            dtype = _DTYPES[dtype]
        _dtype_name(dtype)
        if distance not in ("chordal", "arc", "unwrapped"):
            raise ValueError(f"distance must be 'unwrapped', 'arc' or 'chordal', got {distance!r}")
        if number(nu, "nu") not in (0.5, 1.5, 2.5):
            raise ValueError(f"nu must be 0.5, 1.5 or 2.5, got {nu}")
        if backend not in ("batched", "gpytorch"):
            raise ValueError(f"backend must be 'batched' or 'gpytorch', got {backend!r}")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if outlier_method not in OUTLIER_METHODS:
            raise ValueError(f"outlier_method must be one of {OUTLIER_METHODS}, got {outlier_method!r}")
        if outlier_test not in OUTLIER_TESTS:
            raise ValueError(f"outlier_test must be one of {OUTLIER_TESTS}, got {outlier_test!r}")
        if max_range_readings not in MAX_RANGE_READINGS:
            raise ValueError(f"max_range_readings must be one of {MAX_RANGE_READINGS}, got {max_range_readings!r}")
        samples = integer(samples, "samples", low=1)
        chunk_size = integer(chunk_size, "chunk_size", low=1)
        max_work_bytes = integer(max_work_bytes, "max_work_bytes", low=1)
        outlier_density = optional_number(outlier_density, "outlier_density (or None)", low=0.0, low_open=True)
        seed = integer(seed, "seed", low=0, high=2**63 - 1)
        if priors is not None and not isinstance(priors, Mapping):
            raise TypeError(f"priors must be a mapping of hyper-parameter name -> prior (or None), "
                            f"got {type(priors).__name__}")
        if not isinstance(moments, (str, Mapping)) and not all(hasattr(moments, a) for a in ("sigma_x", "range_max", "grid")):
            raise TypeError(f"moments must be one of {MOMENT_SOURCES} or a MomentTable, got {moments!r}")
        self.caster = caster
        self.samples = samples
        self.nu = float(nu)
        self.distance = distance
        self.dtype = dtype
        self.seed = seed
        self.antithetic = bool(antithetic)
        self.common_random_numbers = bool(common_random_numbers)
        self.backend = backend
        self.solver = solver
        self.chunk_size = chunk_size
        self.max_work_bytes = max_work_bytes
        self.outlier_density = outlier_density
        self.outlier_method = outlier_method
        self.outlier_test = outlier_test
        self.max_range_readings = max_range_readings
        if effective_beams is not None and not (math.isfinite(float(effective_beams)) and float(effective_beams) > 0):
            raise ValueError(f"effective_beams must be positive (or None), got {effective_beams}")
        self.effective_beams = None if effective_beams is None else float(effective_beams)
        if unknown_cells not in UNKNOWN_CELLS:
            raise ValueError(f"unknown_cells must be one of {UNKNOWN_CELLS}, got {unknown_cells!r}")
        self.unknown_cells = unknown_cells
        self._tables_unknown: dict[bool, Any] = {}
        #: what the hyper-parameters were fitted for (set by fit_gbp; saved with the model)
        self.fitted_for: dict[str, Any] = {}

        # ---- the GPyTorch modules that hold the hyper-parameters
        bounds = _bounds(caster.range_max)
        pri = dict(priors or {})
        unknown = set(pri) - set(HYPERPARAMETERS)
        if unknown:
            raise KeyError(f"priors for unknown hyper-parameters {sorted(unknown)}; known: {HYPERPARAMETERS}")
        self._bounds = bounds
        self.range_kernel = gpytorch.kernels.ScaleKernel(
            AngularMaternKernel(nu=self.nu, distance=distance, lengthscale_constraint=Interval(*bounds["range_lengthscale"]),
                                lengthscale_prior=pri.get("range_lengthscale")),
            outputscale_constraint=Interval(*bounds["range_outputscale"]), outputscale_prior=pri.get("range_outputscale"))
        self.noise_mean_module = gpytorch.means.ConstantMean(
            constant_constraint=Interval(*bounds["noise_mean"]), constant_prior=pri.get("noise_mean"))
        self.noise_kernel = gpytorch.kernels.ScaleKernel(
            AngularRBFKernel(distance=distance, lengthscale_constraint=Interval(*bounds["noise_lengthscale"]),
                             lengthscale_prior=pri.get("noise_lengthscale")),
            outputscale_constraint=Interval(*bounds["noise_outputscale"]), outputscale_prior=pri.get("noise_outputscale"))
        self.noise_likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=Interval(*bounds["noise_noise"]), noise_prior=pri.get("noise_noise"))
        for m in (self.range_kernel, self.noise_mean_module, self.noise_kernel, self.noise_likelihood):
            m.to(torch.float64)
        self.register_buffer("variance_floor", torch.tensor(1e-4, dtype=torch.float64))
        self.register_buffer("sigma_x", torch.tensor(DEFAULT_SIGMA_X, dtype=torch.float64))
        self.range_offset = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))
        self.outlier_probability = 0.0
        self.outlier_short_fraction = 0.0
        self.outlier_short_rate = 1.0
        self.set_hyperparameters(range_lengthscale=range_lengthscale, range_outputscale=range_outputscale,
                                 noise_mean=noise_mean, noise_lengthscale=noise_lengthscale,
                                 noise_outputscale=noise_outputscale, noise_noise=noise_noise,
                                 variance_floor=variance_floor, sigma_x=sigma_x, range_offset=range_offset,
                                 outlier_probability=outlier_probability,
                                 outlier_short_fraction=outlier_short_fraction, outlier_short_rate=outlier_short_rate)

        # ---- moments source
        self._table = None
        self._table_kwargs: dict[str, Any] = {}
        if isinstance(moments, str):
            if moments not in MOMENT_SOURCES:
                raise ValueError(f"moments must be one of {MOMENT_SOURCES} or a MomentTable, got {moments!r}")
            self.moments = moments
        else:
            self.moments = "table"
            moment_table = moments
        if moment_table is not None and not isinstance(moment_table, Mapping):
            self._table = moment_table
            self._check_table(moment_table)
        elif moment_table is not None:
            self._table_kwargs = dict(moment_table)
        if unknown_cells == "mixture":
            if self.moments != "table":
                raise ValueError("unknown_cells='mixture' needs moments='table' (it scores with two moment tables)")
            if self._table is not None:
                raise ValueError("unknown_cells='mixture' builds its two moment tables itself: pass moment_table "
                                 "keyword arguments, not a table")

        self._cache: "OrderedDict[Any, Any]" = OrderedDict()
        self._offset_cache: dict[Any, Tensor] = {}
        self.eval()

    # ------------------------------------------------------------------ hyper-parameters
    @property
    def range_lengthscale(self) -> Tensor:
        return self.range_kernel.base_kernel.lengthscale.reshape(())

    @property
    def range_outputscale(self) -> Tensor:
        return self.range_kernel.outputscale.reshape(())

    @property
    def noise_mean(self) -> Tensor:
        return self.noise_mean_module.constant.reshape(())

    @property
    def noise_lengthscale(self) -> Tensor:
        return self.noise_kernel.base_kernel.lengthscale.reshape(())

    @property
    def noise_outputscale(self) -> Tensor:
        return self.noise_kernel.outputscale.reshape(())

    @property
    def noise_noise(self) -> Tensor:
        return self.noise_likelihood.noise.reshape(())

    def hyperparameters(self) -> dict[str, Any]:
        """The hyper-parameters as Python numbers (``sigma_x`` as a list): the six GP values,
        ``variance_floor``, ``range_offset``, ``sigma_x`` and the outlier process
        (``outlier_probability``, ``outlier_short_fraction``, ``outlier_short_rate``)."""
        out = {k: float(getattr(self, k).detach()) for k in HYPERPARAMETERS}
        out["variance_floor"] = float(self.variance_floor)
        out["range_offset"] = float(self.range_offset.detach())
        out["sigma_x"] = [float(v) for v in self.sigma_x]
        out["outlier_probability"] = float(self.outlier_probability)
        out["outlier_short_fraction"] = float(self.outlier_short_fraction)
        out["outlier_short_rate"] = float(self.outlier_short_rate)
        return out

    def set_hyperparameters(self, **values: Any) -> None:
        """Set hyper-parameters by name (as :meth:`hyperparameters`), validated first: a value
        that is not finite, not positive (all but ``noise_mean``) or outside the physical bounds
        of the module's constraint raises ``ValueError`` naming it, and nothing is changed."""
        checked: dict[str, Any] = {}
        for k, val in values.items():
            if k in HYPERPARAMETERS:
                x = (number(val, f"GBPModel: {k}") if k == "noise_mean" else
                     number(val, f"GBPModel: {k}", low=0.0, low_open=True))
                lo, hi = self._bounds[k]
                if not lo < x < hi:
                    raise ValueError(f"GBPModel: {k} = {x:g} is outside its physical bounds ({lo:g}, {hi:g}) "
                                     f"(caster max range {self.caster.range_max:g} m)")
                checked[k] = x
            elif k == "variance_floor":
                checked[k] = number(val, "GBPModel: variance_floor", low=0.0, low_open=True)
            elif k == "range_offset":
                checked[k] = number(val, "GBPModel: range_offset (m)", low=-1.0, high=1.0, low_open=True,
                                    high_open=True)
            elif k == "sigma_x":
                sx = tensor(val, "GBPModel: sigma_x (three non-negative numbers)", shape=(3,), dtype=torch.float64)
                if bool((sx < 0).any()):
                    raise ValueError(f"GBPModel: sigma_x must be three non-negative finite numbers, got {val}")
                checked[k] = sx
            elif k in ("outlier_probability", "outlier_short_fraction"):
                checked[k] = number(val, f"GBPModel: {k}", low=0.0, high=1.0, high_open=True)
            elif k == "outlier_short_rate":
                checked[k] = number(val, "GBPModel: outlier_short_rate (1/m)", low=0.0, high=1e3, low_open=True)
            else:
                raise KeyError(f"unknown GBP hyper-parameter {k!r}; known: "
                               f"{HYPERPARAMETERS + ('variance_floor', 'range_offset', 'sigma_x', 'outlier_probability', 'outlier_short_fraction', 'outlier_short_rate')}")
        t = lambda x: torch.tensor(x, dtype=torch.float64, device=self.variance_floor.device)  # noqa: E731
        with torch.no_grad():
            for k, x in checked.items():
                if k == "range_lengthscale":
                    self.range_kernel.base_kernel.lengthscale = t(x)
                elif k == "range_outputscale":
                    self.range_kernel.outputscale = t(x)
                elif k == "noise_mean":
                    self.noise_mean_module.constant = t(x)
                elif k == "noise_lengthscale":
                    self.noise_kernel.base_kernel.lengthscale = t(x)
                elif k == "noise_outputscale":
                    self.noise_kernel.outputscale = t(x)
                elif k == "noise_noise":
                    self.noise_likelihood.noise = t(x)
                elif k == "variance_floor":
                    self.variance_floor.fill_(x)
                elif k == "range_offset":
                    self.range_offset.fill_(x)
                elif k == "sigma_x":
                    self.sigma_x.copy_(x.to(self.sigma_x.device))
                elif k in ("outlier_probability", "outlier_short_fraction", "outlier_short_rate"):
                    setattr(self, k, x)
        if "sigma_x" in checked and getattr(self, "_table", None) is not None and getattr(self, "_table_kwargs", None):
            self._table = None  # a table built by the model for the old sigma_x
        if "sigma_x" in checked and getattr(self, "_tables_unknown", None):
            self._tables_unknown = {}
        if hasattr(self, "_cache"):
            self._cache.clear()

    def gp_modules(self) -> dict[str, torch.nn.Module]:
        """The GPyTorch modules that hold the GP hyper-parameters (what a fit optimises)."""
        return {"range_kernel": self.range_kernel, "noise_mean": self.noise_mean_module,
                "noise_kernel": self.noise_kernel, "noise_likelihood": self.noise_likelihood}

    def log_prior(self) -> Tensor:
        """Sum of the registered priors' log-densities at the current values (0 without priors)."""
        total = torch.zeros((), dtype=torch.float64, device=self.variance_floor.device)
        for gp_module in self.gp_modules().values():
            for _, module, prior, closure, _ in gp_module.named_priors():
                total = total + prior.log_prob(closure(module)).sum()
        return total

    def robust_log_prob(self, obs: Tensor, mu: Tensor, cov: Tensor, mask: Optional[Tensor], range_max: float,
                        lower: Optional[Tensor] = None, return_outliers: bool = False):
        """The hard-classification outlier score (``outlier_method="hard"``) of observations
        ``obs (..., B)`` under a dense predictive ``mu (..., B)``, ``cov (..., B, B)``
        (:func:`~gbptorch.gp.batched.outlier_robust_log_prob`)."""
        return outlier_robust_log_prob(obs, mu, cov, mask, self.outlier_probability,
                                       self.log_outlier_density(range_max), self.outlier_test, lower=lower,
                                       name=self._name(), return_outliers=return_outliers)

    def log_outlier_density(self, range_max: float) -> float:
        """``log u``: ``log outlier_density``, or ``-log range_max`` (uniform) when it is ``None``."""
        return math.log(self.outlier_density) if self.outlier_density is not None else -math.log(float(range_max))

    def outlier_log_densities(self, obs: Tensor, rbar: Tensor, v: Tensor, range_max: float) -> tuple:
        """``(log u_rand, log p_short (P, B) or None)``: the two outlier components' log-densities
        of the readings ``obs (B,) / (P, B)`` given the expected ranges ``rbar (P, B)`` and noise
        ``v (P, B)`` (``None`` when ``outlier_short_fraction = 0``).

        ``log p_short(z) = log lambda - lambda z + log Phi((mu - z)/s) - log Z``,
        ``Z = Phi(mu/s) - exp(-lambda mu + lambda^2 s^2 / 2) Phi((mu - lambda s^2)/s)``
        (the exponential times a normal CDF, integrated over ``z >= 0``)."""
        log_rand = self.log_outlier_density(range_max)
        if self.outlier_short_fraction == 0.0:
            return log_rand, None
        lam = float(self.outlier_short_rate)
        sd = v.sqrt()
        mu = rbar
        log_a = torch.special.log_ndtr(mu / sd)
        log_b = -lam * mu + 0.5 * lam * lam * v + torch.special.log_ndtr((mu - lam * v) / sd)
        log_z = log_a + torch.log1p(-torch.exp((log_b - log_a).clamp(max=-1e-12)))
        log_ps = math.log(lam) - lam * obs + torch.special.log_ndtr((mu - obs) / sd) - log_z
        return log_rand, log_ps

    def _outlier_log_density(self, obs: Tensor, rbar: Tensor, v: Tensor, range_max: float):
        """``log u`` of the mixture: a float (uniform only) or a ``(P, B)`` tensor."""
        log_rand, log_ps = self.outlier_log_densities(obs, rbar, v, range_max)
        if log_ps is None:
            return log_rand
        w = self.outlier_short_fraction
        return torch.logaddexp(math.log1p(-w) + log_rand + torch.zeros_like(log_ps), math.log(w) + log_ps)

    def _values(self, device) -> dict[str, Tensor]:
        """The GP hyper-parameters in the model dtype on ``device``: live (differentiable) in
        ``train()`` mode, detached constants in ``eval()`` mode."""
        out = {}
        for k in HYPERPARAMETERS:
            v = getattr(self, k)
            if not self.training:
                v = v.detach()
            out[k] = v.to(device=device, dtype=self.dtype)
        out["variance_floor"] = self.variance_floor.to(device=device, dtype=self.dtype)
        b = self.range_offset if self.training else self.range_offset.detach()
        out["range_offset"] = b.to(device=device, dtype=self.dtype)
        return out

    def _describe(self) -> str:
        hp = self.hyperparameters()
        return ", ".join(f"{k}={hp[k]:.4g}" for k in HYPERPARAMETERS + ("variance_floor", "range_offset"))

    # ------------------------------------------------------------------ config / io
    @property
    def config(self) -> dict:
        """Constructor arguments other than the caster, the hyper-parameters and the priors."""
        return dict(samples=self.samples, nu=self.nu, distance=self.distance, dtype=_dtype_name(self.dtype),
                    seed=self.seed, antithetic=self.antithetic, common_random_numbers=self.common_random_numbers,
                    backend=self.backend, solver=self.solver, chunk_size=self.chunk_size,
                    max_work_bytes=self.max_work_bytes, outlier_density=self.outlier_density,
                    outlier_method=self.outlier_method, outlier_test=self.outlier_test,
                    max_range_readings=self.max_range_readings, moments=self.moments,
                    unknown_cells=self.unknown_cells, effective_beams=self.effective_beams,
                    moment_table={k: (str(v) if isinstance(v, Path) else v) for k, v in self._table_kwargs.items()},
                    sensor_offset=[float(v) for v in self.sensor_offset])

    def _map_record(self) -> dict:
        grid = self.caster.grid
        return {"map": grid.fingerprint(), "map_name": grid.name, "map_shape": list(grid.shape),
                "resolution": grid.resolution, "caster": type(self.caster).__name__,
                "range_max": self.caster.range_max}

    def save(self, path: Union[str, Path]) -> None:
        """Save configuration, hyper-parameters and what they were fitted for (map fingerprint,
        caster, sensor) as checksummed JSON; reload with :meth:`load`."""
        body = {"format": FORMAT, "version": FORMAT_VERSION, "config": self.config,
                "hyperparameters": self.hyperparameters(), "map": self._map_record(),
                "fitted_for": self.fitted_for,
                # the modules' raw values (exact round trip; the hyper-parameters above are their
                # constrained values, for reading and validation)
                "state": {k: v.detach().cpu().double().reshape(-1).tolist() for k, v in self.state_dict().items()}}
        text = json.dumps(body, sort_keys=True)
        body["checksum"] = hashlib.sha256(text.encode()).hexdigest()
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(body, indent=1, sort_keys=True))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Union[str, Path], caster: RayCaster, **overrides: Any) -> "GBPModel":
        """Rebuild a saved model for ``caster`` (``overrides`` replace config entries).

        Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file for
        anything that is not an intact saved GBPModel (empty, text, pickle, truncated, a failed
        checksum, invalid hyper-parameters). Warns when ``caster`` is not for the map (or max
        range) the model was saved with."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"GBP model file not found: {path}")
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the GBP model file ({exc})") from None
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            body = cls._load_legacy(path, exc)
        if not isinstance(body, dict) or body.get("format") != FORMAT:
            raise ValueError(f"{path}: not a saved GBPModel (no format {FORMAT!r})")
        if int(body.get("version", 0)) > FORMAT_VERSION:
            raise ValueError(f"{path}: GBPModel format version {body.get('version')} is newer than this "
                             f"gbptorch reads ({FORMAT_VERSION})")
        if "checksum" in body:
            want = body.pop("checksum")
            got = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
            if got != want:
                raise ValueError(f"{path}: GBPModel file is corrupted (checksum mismatch)")
        for field in ("config", "hyperparameters"):
            if field not in body:
                raise ValueError(f"{path}: GBPModel file lacks the field {field!r}")
            if not isinstance(body[field], dict):
                raise ValueError(f"{path}: GBPModel field {field!r} must be a mapping, got "
                                 f"{type(body[field]).__name__} {body[field]!r:.60}")
        config = dict(body["config"])
        hyper = dict(body["hyperparameters"])
        missing = [k for k in HYPERPARAMETERS if k not in hyper]
        if missing:
            raise ValueError(f"{path}: GBPModel field 'hyperparameters' lacks {missing}")
        config.update(overrides)
        try:
            model = cls(caster, **config, **{k: hyper[k] for k in hyper})
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: invalid saved GBPModel: {exc}") from None
        state = body.get("state")
        if state is not None:
            own = model.state_dict()
            try:
                model.load_state_dict({k: torch.tensor(v, dtype=own[k].dtype).reshape(own[k].shape)
                                       for k, v in state.items()})
            except (KeyError, RuntimeError, TypeError, ValueError) as exc:
                raise ValueError(f"{path}: GBPModel state does not fit the model: {exc}") from None
            got = model.hyperparameters()
            for k in HYPERPARAMETERS:
                if not (math.isfinite(got[k]) and abs(got[k] - float(hyper[k])) <= 1e-9 * max(1.0, abs(got[k]))):
                    raise ValueError(f"{path}: GBPModel state and hyper-parameters disagree on {k} "
                                     f"({got[k]} vs {hyper[k]})")
        model.fitted_for = dict(body.get("fitted_for") or {})
        rec = body.get("map") or {}
        here = model._map_record()
        if rec and (rec.get("map") != here["map"] or abs(float(rec.get("range_max", rec.get("max_range", here["range_max"])))
                                                         - here["range_max"]) > 1e-9):
            warnings.warn(f"{path}: the GBP was saved for map {rec.get('map_name')!r} ({rec.get('map')}, max range "
                          f"{rec.get('range_max')} m) but is loaded for {here['map_name']!r} ({here['map']}, max "
                          f"range {here['range_max']} m); its hyper-parameters may not fit", stacklevel=2)
        return model

    @staticmethod
    def _load_legacy(path: Path, why: Exception) -> dict:
        """Format 1 (a torch file of buffers) -> the format-2 body; anything else -> ValueError."""
        try:
            blob = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear error
            raise ValueError(f"{path}: not a saved GBPModel (neither JSON: {why}; nor a torch file: "
                             f"{type(exc).__name__})") from None
        if not isinstance(blob, dict) or blob.get("format") != "gbptorch.GBPModel/1":
            raise ValueError(f"{path}: not a saved GBPModel (a torch file without format 'gbptorch.GBPModel/1')")
        sd = blob.get("state_dict", {})
        try:
            hyper = {k: float(sd[k]) for k in HYPERPARAMETERS + ("variance_floor",)}
            hyper["sigma_x"] = [float(v) for v in sd["sigma_x"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: legacy GBPModel file lacks {exc}") from None
        config = dict(blob.get("config", {}))
        hyper["outlier_probability"] = float(config.pop("outlier_probability", 0.0))
        config.setdefault("distance", "chordal")  # format 1's default
        return {"format": FORMAT, "version": 1, "config": config, "hyperparameters": hyper}

    def extra_repr(self) -> str:
        return (self._describe() + f", outlier_probability={self.outlier_probability:g}, samples={self.samples}, "
                f"nu={self.nu}, distance={self.distance!r}, moments={self.moments!r}, dtype={_dtype_name(self.dtype)}"
                + (f", effective_beams={self.effective_beams:g}" if self.effective_beams is not None else "")
                + (f", unknown_cells={self.unknown_cells!r}" if self.unknown_cells != "caster" else ""))

    # ------------------------------------------------------------------ kernel matrices (cached)
    def _key(self, *parts) -> tuple:
        hp = tuple(float(getattr(self, k).detach()) for k in HYPERPARAMETERS)
        return parts + (self.dtype, self.distance, self.nu, hp)

    def _cached(self, key, build):
        if self.training:
            return build()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        val = build()
        self._cache[key] = val
        while len(self._cache) > 24:
            self._cache.popitem(last=False)
        return val

    @staticmethod
    def _akey(a: Tensor) -> tuple:
        return (a.detach().cpu().numpy().tobytes(), str(a.device))

    def range_kernel_matrix(self, a: Tensor, b: Optional[Tensor] = None) -> Tensor:
        """``k(a (n,), b (m,)) -> (n, m)`` of :attr:`range_kernel` in the model dtype."""
        mod = self.range_kernel
        if self.dtype != torch.float64:
            mod = copy.deepcopy(mod).to(self.dtype)
        a = a.to(self.dtype)[:, None]
        b = a if b is None else b.to(self.dtype)[:, None]
        with torch.set_grad_enabled(self.training and torch.is_grad_enabled()):
            return mod(a, b).to_dense()

    def noise_kernel_matrix(self, a: Tensor, b: Optional[Tensor] = None) -> Tensor:
        """``k_g(a, b)`` of :attr:`noise_kernel` in the model dtype."""
        mod = self.noise_kernel
        if self.dtype != torch.float64:
            mod = copy.deepcopy(mod).to(self.dtype)
        a = a.to(self.dtype)[:, None]
        b = a if b is None else b.to(self.dtype)[:, None]
        with torch.set_grad_enabled(self.training and torch.is_grad_enabled()):
            return mod(a, b).to_dense()

    # backwards-compatible names
    def range_kernel_fn(self, a: Tensor, b: Tensor) -> Tensor:  # pragma: no cover - alias
        return self.range_kernel_matrix(a, b)

    def _k(self, angles: Tensor) -> Tensor:
        return self._cached(self._key("K", *self._akey(angles)), lambda: self.range_kernel_matrix(angles))

    def _kg(self, angles: Tensor) -> Tensor:
        return self._cached(self._key("Kg", *self._akey(angles)), lambda: self.noise_kernel_matrix(angles))

    def _smoother(self, angles: Tensor) -> LowRankSmoother:
        def build():
            kg = self._kg(angles)
            return LowRankSmoother(kg, self._values(kg.device)["noise_noise"])
        return self._cached(self._key("W", *self._akey(angles)), build)

    def _chain(self, angles: Tensor) -> MaternChain:
        def build():
            hp = self._values(angles.device)
            return MaternChain(angles.to(self.dtype), self.nu, hp["range_lengthscale"], hp["range_outputscale"],
                               dtype=self.dtype)
        return self._cached(self._key("chain", *self._akey(angles)), build)

    def _k_inverse(self, angles: Tensor) -> Optional[Tensor]:
        """``K^{-1}`` for the precision solver, or ``None`` when ``K`` is too ill-conditioned."""
        def build():
            k = self._k(angles)
            eig = torch.linalg.eigvalsh(k.detach().double())
            cond = float(eig[-1] / eig[0]) if float(eig[0]) > 0 else math.inf
            limit = 1e10 if self.dtype == torch.float64 else 1e4
            if self.solver == "auto" and not cond < limit:
                return None
            k_inv = torch.cholesky_inverse(cholesky_jitter(k, name=f"{type(self).__name__} range kernel"))
            return 0.5 * (k_inv + k_inv.mT)
        return self._cached(self._key("Kinv", self.solver, *self._akey(angles)), build)

    def solver_for(self, angles: Tensor, per_pose_masks: bool = False) -> str:
        """The solver that scores a scan with these (valid) beam ``angles (B,)``: the
        configured one, or for ``solver="auto"`` the state-space solver wherever it is exact
        (``nu`` 3/2 or 5/2 with the unwrapped arc distance, or the arc over at most 180
        degrees), else the precision form (all beams valid, well-conditioned ``K``, no outlier
        term) or the covariance form. ``"gpytorch"`` for the GPyTorch backend."""
        if self.backend == "gpytorch":
            return "gpytorch"
        exact = state_space_exact(angles, self.nu, self.distance)
        if self.solver == "state_space":
            if not exact:
                raise ValueError(
                    f"GBPModel: solver='state_space' is exact only for nu in {STATE_SPACE_NUS} with "
                    f"distance='unwrapped' (or 'arc' over at most 180 degrees); got nu={self.nu}, "
                    f"distance={self.distance!r} over {math.degrees(float(angles.max() - angles.min())):.1f} degrees")
            if self.outlier_probability > 0 and self.outlier_method == "hard":
                raise ValueError("GBPModel: outlier_method='hard' needs a dense solver ('covariance')")
            return "state_space"
        if self.solver == "auto" and exact and not (self.outlier_probability > 0 and self.outlier_method == "hard"):
            return "state_space"
        if self.solver in ("auto", "precision") and self.outlier_probability == 0.0 and not per_pose_masks:
            if self.solver == "precision" or self._k_inverse(angles) is not None:
                return "precision"
        return "covariance"

    # ------------------------------------------------------------------ moment tables
    @property
    def moment_table(self):
        """The :class:`~gbptorch.raycast.moments.MomentTable` of ``moments="table"`` (built on
        first use for the caster's map, max range and ``sigma_x``; cached on disk when
        ``moment_table`` has a ``cache_dir``)."""
        if self._table is None:
            from gbptorch.raycast.moments import MomentTable

            kw = dict(self._table_kwargs)
            kw.setdefault("unknown_is_occupied", self.caster.unknown_is_occupied)
            self._table = MomentTable(self.caster.grid, self.caster.range_max,
                                      sigma_x=[float(v) for v in self.sigma_x], **kw)
            self._check_table(self._table)
        return self._table

    def unknown_table(self, occupied: bool):
        """The moment table with unknown cells free (``occupied=False``) or occupied (the two
        hypotheses of ``unknown_cells="mixture"``; built on first use like :attr:`moment_table`,
        which is one of them)."""
        if bool(occupied) == bool(self._table_kwargs.get("unknown_is_occupied", self.caster.unknown_is_occupied)):
            return self.moment_table
        if bool(occupied) not in self._tables_unknown:
            from gbptorch.raycast.moments import MomentTable

            kw = dict(self._table_kwargs, unknown_is_occupied=bool(occupied))
            table = MomentTable(self.caster.grid, self.caster.range_max, sigma_x=[float(v) for v in self.sigma_x], **kw)
            self._check_table(table)
            self._tables_unknown[bool(occupied)] = table
        return self._tables_unknown[bool(occupied)]

    def _check_table(self, table) -> None:
        sx = [float(v) for v in torch.as_tensor(table.sigma_x, dtype=torch.float64)]
        if any(abs(a - float(b)) > 1e-12 for a, b in zip(sx, self.sigma_x)):
            raise ValueError(f"GBPModel: the moment table was built for sigma_x {sx}, the model has "
                             f"{[float(v) for v in self.sigma_x]}")
        if abs(float(table.range_max) - self.caster.range_max) > 1e-9:
            raise ValueError(f"GBPModel: the moment table was built for max range {table.range_max} m, the "
                             f"caster has {self.caster.range_max} m")
        if table.grid is not self.caster.grid and table.grid.fingerprint() != self.caster.grid.fingerprint():
            raise ValueError("GBPModel: the moment table was built for another map than the caster's")

    # ------------------------------------------------------------------ sampling and casting
    def _unit_offsets(self, n: int, kind: str, generator: Optional[torch.Generator], p: int) -> Tensor:
        """Standard offsets ``(n, 3)`` (common) or ``(p, n, 3)``: N(0, I) or U(-1/2, 1/2)."""
        common = self.common_random_numbers
        key = (n, kind, common, p if not common else None)
        if generator is None and key in self._offset_cache:
            return self._offset_cache[key]
        gen = generator if generator is not None else torch.Generator().manual_seed(self.seed)
        lead = () if common else (p,)
        half = n // 2 if self.antithetic else n
        shape = (*lead, half, 3)
        dev = gen.device
        if kind == "gaussian":
            e = torch.randn(shape, generator=gen, device=dev, dtype=torch.float64)
        else:
            e = torch.rand(shape, generator=gen, device=dev, dtype=torch.float64) - 0.5
        if self.antithetic:
            parts = [e, -e]
            if n % 2:
                parts.insert(0, torch.zeros(*lead, 1, 3, dtype=torch.float64, device=dev))
            e = torch.cat(parts, dim=-2)
        e = e.cpu()
        if generator is None:
            self._offset_cache[key] = e
        return e

    def sample_poses(self, poses: Tensor, generator: Optional[torch.Generator] = None,
                     samples: Optional[int] = None) -> Tensor:
        """The ``S`` poses ``x_s ~ N(x, diag(sigma_x^2))`` behind each local model: ``(P, 3) -> (P, S, 3)``."""
        s = self.samples if samples is None else integer(samples, "samples", low=1)
        e = self._unit_offsets(s, "gaussian", generator, poses.shape[0]).to(poses)
        out = poses[:, None, :] + e * self.sigma_x.to(poses)
        return torch.cat([out[..., :2], wrap_angle(out[..., 2:])], dim=-1)

    def cast_samples(self, sample_poses: Tensor, angles: Tensor, range_max: Optional[float] = None) -> Tensor:
        """Ray-cast robot poses ``(P, S, 3)`` at ``angles (B,)`` -> ranges ``(P, S, B)`` in the
        model dtype, clamped to ``min(range_max, caster.range_max)``."""
        p, s, _ = sample_poses.shape
        sensor = self.sensor_poses(sample_poses.reshape(p * s, 3))
        r = self.caster.cast(sensor, angles.to(sensor.dtype)).reshape(p, s, angles.shape[-1]).to(self.dtype)
        top = self.caster.range_max if range_max is None else min(float(range_max), self.caster.range_max)
        return r.clamp(max=top)

    # ------------------------------------------------------------------ the local GBP (dense)
    def local_posterior(self, ranges: Tensor, angles: Tensor, mask: Optional[Tensor] = None
                        ) -> tuple[Tensor, Tensor]:
        """Predictive ``mu* (P, B)``, ``Sigma* (P, B, B)`` of a new scan at the training angles
        from replicate casts ``ranges (P, S, B)`` (the dense reference).

        ``mask (P, B)``: build each pose's GBP on its valid angles only (the model of the scan
        with the other beams removed; masked rows/columns of ``Sigma*`` are 0)."""
        s = ranges.shape[-2]
        hp = self._values(ranges.device)
        rbar, z = replicate_moments(ranges, hp["variance_floor"])
        rbar = self._offset(rbar, hp, self.caster.range_max)
        v, m = self._noise_and_mean(z, rbar, angles, mask)
        if mask is None and self.backend == "gpytorch":
            return self._posterior_gpytorch(angles, rbar, v, s, m)
        return reduced_posterior(self._k(angles), rbar, v, s, m, mask=mask, name=self._name())

    def _offset(self, rbar: Tensor, hp: dict, top: float) -> Tensor:
        """``min(rbar + range_offset, top)`` (the readings' offset from the casts)."""
        if self.training or float(hp["range_offset"]) != 0.0:
            return (rbar + hp["range_offset"]).clamp(max=top)
        return rbar

    def _name(self) -> str:
        return f"{type(self).__name__}({self._describe()})"

    def _noise_and_mean(self, z: Tensor, rbar: Tensor, angles: Tensor, mask: Optional[Tensor]):
        """Noise levels ``v (P, B)`` (the noise GP's posterior mean of the log-variances ``z``)
        and the constant prior means ``m (P,)``, on each pose's valid beams."""
        hp = self._values(z.device)
        if mask is None:
            if self.training:
                w = noise_smoother(angles.to(self.dtype), hp["noise_lengthscale"], hp["noise_outputscale"],
                                   hp["noise_noise"], distance=self.distance, kernel=self.noise_kernel_matrix)
                g = smooth_log_noise(z, w, hp["noise_mean"])
            else:
                g = self._smoother(angles).apply(z, hp["noise_mean"])
            return torch.exp(g), rbar.mean(-1)
        g = masked_smooth_log_noise(z, self._kg(angles), hp["noise_noise"], hp["noise_mean"], mask,
                                    name=f"{type(self).__name__} noise GP")
        n = mask.sum(-1).clamp_min(1).to(rbar.dtype)
        return torch.exp(g), torch.where(mask, rbar, torch.zeros_like(rbar)).sum(-1) / n

    def _posterior_gpytorch(self, angles: Tensor, rbar: Tensor, v: Tensor, s: int, m: Tensor):
        """The reference path: a batch (P,) GPyTorch ``ExactGP`` on the reduced data, with this
        model's range kernel module."""
        p, b = rbar.shape
        x = angles.to(device=rbar.device, dtype=self.dtype)[:, None].expand(p, b, 1)
        kernel = self.range_kernel if self.dtype == torch.float64 else copy.deepcopy(self.range_kernel).to(self.dtype)
        lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v / s).to(device=rbar.device, dtype=self.dtype)
        gp = _ReducedGP(x, rbar - m[:, None], lik, kernel).to(device=rbar.device, dtype=self.dtype)
        gp.eval()
        lik.eval()
        with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False), \
                gpytorch.settings.max_cholesky_size(100000), warnings.catch_warnings():
            warnings.simplefilter("ignore", gpytorch.utils.warnings.GPInputWarning)
            pred = lik(gp(x), noise=v)  # noise= : the test noise, not the training noise v / S
            return pred.mean + m[:, None], pred.covariance_matrix

    # ------------------------------------------------------------------ scoring
    def scored_beams(self, scan: LaserScan) -> Tensor:
        """``(..., B)`` bool: the beams the model scores (:attr:`LaserScan.valid`, minus the
        max-range readings with ``max_range_readings="drop"``)."""
        valid = scan.valid
        if self.max_range_readings == "drop":
            valid = valid & ~scan.is_max
        return valid

    def _split_scan(self, scan: LaserScan) -> tuple[Optional[Tensor], Optional[Tensor]]:
        """``(index, mask)``: ``index`` of the beams every pose shares as scored (``None``: all),
        or a per-pose ``mask (P, B)`` when the scans' scored sets differ (``index`` all beams)."""
        valid = self.scored_beams(scan)
        if valid.dim() == 2 and not bool((valid == valid[:1]).all()):
            return None, valid
        v1 = valid if valid.dim() == 1 else valid[0]
        if bool(v1.all()):
            return None, None
        return torch.nonzero(v1).squeeze(1), None

    def _chunk(self, num_beams: int, samples: int, dense: bool) -> int:
        """Poses per chunk: ``chunk_size``, fewer when the work arrays would exceed
        ``max_work_bytes`` (dense: ~32 B^2 bytes a pose; state space: ~48 S B)."""
        per = 32 * num_beams * num_beams if dense else 48 * max(1, samples) * num_beams + 256 * num_beams
        return max(1, min(self.chunk_size if dense else 1 << 30, self.max_work_bytes // per))

    @staticmethod
    def _scan_rows(scan: LaserScan, start: int, size: int) -> LaserScan:
        """The scan for poses ``start : start + size`` (a shared scan ``(B,)`` is shared)."""
        if scan.ranges.dim() == 1:
            return scan
        return LaserScan(scan.ranges[start:start + size], scan.angles, scan.range_min, scan.range_max)

    def _score(self, scan: LaserScan, rbar: Tensor, var: Tensor, s: int, index: Optional[Tensor],
               mask: Optional[Tensor], return_responsibilities: bool = False):
        """``log p(z | local GBP)`` from the range moments ``rbar, var (P, B')`` at the scored
        beams ``index`` (or all beams with a per-pose ``mask``) -> ``(P,)`` in the model dtype."""
        p = rbar.shape[0]
        dev = rbar.device
        obs = scan.clean_ranges.to(device=dev, dtype=self.dtype)
        angles = scan.angles.to(dev)
        if index is not None:
            obs, angles = obs[..., index], angles[index]
        if mask is not None:
            mask = mask.to(dev)
        hp = self._values(dev)
        z = torch.log(var + hp["variance_floor"])
        rbar = self._offset(rbar, hp, min(float(scan.range_max), self.caster.range_max))
        v, m = self._noise_and_mean(z, rbar, angles, mask)
        eps = self.outlier_probability
        log_u = self._outlier_log_density(obs, rbar, v, scan.range_max) if eps > 0 else 0.0
        solver = self.solver_for(angles, per_pose_masks=mask is not None)
        valid = mask if mask is not None else torch.ones(angles.shape[0], dtype=torch.bool, device=dev)
        resp = None
        if solver == "state_space":
            chain = self._chain(angles)
            backend = "torch" if self.training else "auto"
            if eps > 0:
                ll, resp = gbp_robust_log_likelihood(chain, rbar, v, obs, valid, m, s, eps, log_u, backend=backend,
                                                     return_responsibilities=True)
            else:
                ll = gbp_log_likelihood(chain, rbar, v, obs, valid, m, s, backend=backend)
        elif solver == "precision":
            ll = precision_log_prob(self._k_inverse(angles), rbar, v, s, m, obs, name=self._name())
        else:
            if solver == "gpytorch" and mask is None:
                mu, cov = self._posterior_gpytorch(angles, rbar, v, s, m)
            else:
                mu, cov = reduced_posterior(self._k(angles), rbar, v, s, m, mask=mask, name=self._name())
            if eps == 0.0:
                ll = masked_gaussian_log_prob(obs, mu, cov, mask, name=self._name())
            elif self.outlier_method == "hard":
                ll, out = outlier_robust_log_prob(obs, mu, cov, mask, eps, log_u, self.outlier_test,
                                                  name=self._name(), return_outliers=True)
                resp = out.to(ll.dtype)
            else:
                vv = torch.where(mask, v, torch.zeros_like(v)) if mask is not None else v
                ll, resp = sequential_outlier_log_prob(obs, mu, cov, vv, mask, eps, log_u,
                                                       order=torch.argsort(angles), return_responsibilities=True)
        ll = ll.to(device=dev)
        bad = ~torch.isfinite(ll)
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            raise NotPositiveDefiniteError(
                f"{self._name()}: log-likelihood not finite for pose index {i} (solver {solver!r}; NaN or "
                f"infinite casts, or a predictive covariance that is not positive definite)")
        if return_responsibilities:
            if resp is None:
                resp = torch.zeros(p, angles.shape[0], dtype=ll.dtype, device=dev)
            return ll, resp.to(dev)
        return ll

    scores_casts = True

    def region_log_likelihood_from_casts(self, scans: LaserScan, casts: Tensor, chunk: int = 16) -> Tensor:
        """``log p(z_t | local GBP of X_c)`` ``(T, C)`` float64 for scans ``(T, B)`` and the casts
        ``(C, S, B)`` of ``S`` sensor poses per region (the paper's region likelihood, one local
        GBP per region shared by all the scans). The dense solver without an outlier term
        factorises each region's covariance once for every scan whose beams are all scored;
        other scans (and the state-space solver, the outlier term) go through
        :meth:`log_likelihood_from_casts`, one scan at a time (``O(C B)`` per scan with the
        state-space solver)."""
        from gbptorch.gp.batched import cholesky_jitter

        scans, casts = self.check_casts(scans, casts)
        ranges = casts.to(self.dtype)
        c, _, b = ranges.shape
        t_n = scans.ranges.shape[0]
        out = torch.empty(t_n, c, dtype=torch.float64, device=ranges.device)
        full = self.scored_beams(scans).all(-1)
        dense = self.solver_for(scans.angles) != "state_space"
        done = torch.zeros(t_n, dtype=torch.bool)
        if dense and float(self.outlier_probability) == 0.0 and bool(full.any()):
            mu, cov = self.local_posterior(ranges, scans.angles)
            chol = cholesky_jitter(cov, name=type(self).__name__)
            logdet = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (C,)
            obs = scans.clean_ranges.to(device=ranges.device, dtype=self.dtype)
            idx = torch.nonzero(full).squeeze(1)
            for i in range(0, idx.numel(), chunk):
                sel = idx[i:i + chunk]
                r = obs[sel].T[None] - mu[..., None]  # (C, B, t)
                y = torch.linalg.solve_triangular(chol, r, upper=False)
                ll = -0.5 * ((y * y).sum(1) + logdet[:, None] + b * math.log(2 * math.pi))  # (C, t)
                out[sel] = ll.T.double()
            done[idx] = True
        for t in torch.nonzero(~done).squeeze(1).tolist():
            out[t] = self.log_likelihood_from_casts(scans[t], ranges).double()
        return out

    def log_likelihood_from_casts(self, scan: LaserScan, ranges: Tensor) -> Tensor:
        """``log p(z | local GBP)`` for replicate casts ``ranges (P, S, B)`` at ``scan.angles``
        -> ``(P,)`` in the model dtype (REP 117 as in the module docstring)."""
        chunk = self._chunk(scan.num_beams, ranges.shape[-2], dense=True)
        if ranges.shape[0] > chunk:
            return torch.cat([self.log_likelihood_from_casts(self._scan_rows(scan, i, chunk), ranges[i:i + chunk])
                              for i in range(0, ranges.shape[0], chunk)])
        index, mask = self._split_scan(scan)
        if index is not None:
            if index.numel() == 0:
                return torch.zeros(ranges.shape[0], dtype=self.dtype, device=ranges.device)
            ranges = ranges[..., index]
        self._check_casts(ranges)
        rbar, var = _replicate_mean_var(ranges)
        return self._score(scan, rbar, var, ranges.shape[-2], index, mask)

    @staticmethod
    def _check_casts(ranges: Tensor) -> None:
        bad = ~torch.isfinite(ranges)
        if bool(bad.any()):
            i = int(bad.reshape(ranges.shape[0], -1).any(-1).nonzero()[0, 0])
            raise NotPositiveDefiniteError(f"GBPModel: non-finite casts for pose index {i} (a caster returned "
                                           f"NaN or Inf): the local GBP is undefined")

    def _log_likelihood_at(self, scan: LaserScan, sample_poses: Tensor, out_dtype: torch.dtype) -> Tensor:
        p = sample_poses.shape[0]
        dense = self.solver_for(scan.angles) != "state_space"
        chunk = self._chunk(scan.num_beams, sample_poses.shape[1], dense)
        if p <= chunk:
            return self._log_likelihood_chunk(scan, sample_poses, out_dtype)
        return torch.cat([self._log_likelihood_chunk(self._scan_rows(scan, i, chunk), sample_poses[i:i + chunk],
                                                     out_dtype)
                          for i in range(0, p, chunk)])

    def _log_likelihood_chunk(self, scan: LaserScan, sample_poses: Tensor, out_dtype: torch.dtype) -> Tensor:
        index, mask = self._split_scan(scan)
        if index is not None and index.numel() == 0:
            return torch.zeros(sample_poses.shape[0], dtype=out_dtype, device=sample_poses.device)
        angles = scan.angles if index is None else scan.angles[index]
        ranges = self.cast_samples(sample_poses, angles, scan.range_max)  # only the beams used
        rbar, var = _replicate_mean_var(ranges)
        return self._score(scan, rbar, var, ranges.shape[-2], index, mask).to(out_dtype)

    def range_moments(self, scan: LaserScan, poses: Tensor) -> tuple[Tensor, Tensor]:
        """``E[r]``, ``Var[r]`` ``(P, B)`` of the casts at ``scan.angles`` under the pose noise,
        from the moment table (``moments="table"``) or ``S`` casts."""
        if self.moments == "table":
            return self._table_moments(scan, poses, scan.angles)
        ranges = self.cast_samples(self.sample_poses(poses), scan.angles, scan.range_max)
        return _replicate_mean_var(ranges)

    def _table_moments(self, scan: LaserScan, poses: Tensor, angles: Tensor, table=None) -> tuple[Tensor, Tensor]:
        table = self.moment_table if table is None else table
        top = min(float(scan.range_max), self.caster.range_max)
        if abs(top - float(table.range_max)) > 1e-9:
            raise ValueError(f"GBPModel: the moment table holds ranges clamped at {table.range_max} m but this scan "
                             f"needs {top} m (scan range_max {scan.range_max}); build the caster for the sensor's "
                             f"max range or use moments='samples'")
        mean, var = table.moments(self.sensor_poses(poses), angles.to(poses.dtype))
        return mean.to(self.dtype), var.to(self.dtype)

    def _log_likelihood_table(self, scan: LaserScan, poses: Tensor) -> Tensor:
        p = poses.shape[0]
        chunk = self._chunk(scan.num_beams, 1, self.solver_for(scan.angles) != "state_space")
        if p > chunk:
            return torch.cat([self._log_likelihood_table(self._scan_rows(scan, i, chunk), poses[i:i + chunk])
                              for i in range(0, p, chunk)])
        index, mask = self._split_scan(scan)
        if index is not None and index.numel() == 0:
            return torch.zeros(p, dtype=poses.dtype, device=poses.device)
        angles = scan.angles if index is None else scan.angles[index]
        if self.unknown_cells == "mixture":
            ll = []
            for occupied in (False, True):
                mean, var = self._table_moments(scan, poses, angles, self.unknown_table(occupied))
                ll.append(self._score(scan, mean, var, self.samples, index, mask))
            return (torch.logaddexp(ll[0], ll[1]) - math.log(2.0)).to(poses.dtype)
        mean, var = self._table_moments(scan, poses, angles)
        return self._score(scan, mean, var, self.samples, index, mask).to(poses.dtype)

    # ------------------------------------------------------------------ the interface
    def log_likelihood(self, scan: LaserScan, poses: Tensor, generator: Optional[torch.Generator] = None) -> Tensor:
        """``log p(z | x)`` for robot poses ``(P, 3)`` -> ``(P,)`` (in the dtype of the poses).

        ``generator``: draw fresh pose offsets from it (default: the model's fixed, seeded,
        common offsets, or the moment table, see the module docstring)."""
        self.check_inputs(scan, poses)
        if self.moments == "table" and generator is None:
            ll = self._log_likelihood_table(scan, poses)
        else:
            ll = self._log_likelihood_at(scan, self.sample_poses(poses, generator), poses.dtype)
        return self._temper(scan, ll)

    def tempering(self, scan: LaserScan) -> Tensor:
        """The power ``min(1, effective_beams / n)`` that :meth:`log_likelihood` applies for
        ``scan`` (``n`` its scored beams; a scalar, or ``(P,)`` for per-pose scans); 1 when
        ``effective_beams`` is ``None``."""
        n = self.scored_beams(scan).sum(-1).to(torch.float64)
        if self.effective_beams is None:
            return torch.ones_like(n)
        return (self.effective_beams / n.clamp_min(1.0)).clamp(max=1.0)

    def _temper(self, scan: LaserScan, ll: Tensor) -> Tensor:
        if self.effective_beams is None:
            return ll
        return ll * self.tempering(scan).to(device=ll.device, dtype=ll.dtype)

    def outlier_responsibilities(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``(P, B)`` posterior probability that each reading is an outlier under the current
        ``outlier_probability`` (0 at unscored beams and when ``outlier_probability = 0``): the
        E step of :func:`~gbptorch.models.gbp_fit.fit_outlier_probability`."""
        self.check_inputs(scan, poses)
        p, b = poses.shape[0], scan.num_beams
        out = torch.zeros(p, b, dtype=self.dtype, device=poses.device)
        index, mask = self._split_scan(scan)
        if index is not None and index.numel() == 0:
            return out
        angles = scan.angles if index is None else scan.angles[index]
        if self.moments == "table":
            rbar, var = self._table_moments(scan, poses, angles)
            s = self.samples
        else:
            ranges = self.cast_samples(self.sample_poses(poses), angles, scan.range_max)
            rbar, var = _replicate_mean_var(ranges)
            s = ranges.shape[-2]
        _, resp = self._score(scan, rbar, var, s, index, mask, return_responsibilities=True)
        if index is None:
            return resp
        out[:, index] = resp
        return out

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

        The local GBP is built from ``samples`` poses drawn in the region directly (uniform in
        ``pose ± extent / 2``, or Gaussian with std ``extent``; a scalar extent covers x and y),
        the paper's ``p(z | X)``; ``sigma_x`` is not used."""
        self.check_inputs(scan, poses)
        if region not in ("uniform", "gaussian"):
            raise ValueError(f"region must be 'uniform' or 'gaussian', got {region!r}")
        samples = integer(samples, "samples", low=1)
        if generator is not None and not self.common_random_numbers and not self.antithetic:
            xs = sample_region_poses(poses, extent, samples, region, generator)
        else:
            ext = tensor(extent, "extent", dtype=poses.dtype, device=poses.device)  # finite
            if ext.dim() == 0:
                ext = torch.stack([ext, ext, torch.zeros_like(ext)])
            if ext.shape[-1] != 3:
                raise ValueError(f"extent must be a scalar or (3,) / (P, 3), got {tuple(ext.shape)}")
            e = self._unit_offsets(samples, region, generator, poses.shape[0]).to(poses)
            out = poses[:, None, :] + e * (ext[:, None, :] if ext.dim() == 2 else ext)
            xs = torch.cat([out[..., :2], wrap_angle(out[..., 2:])], dim=-1)
        return self._log_likelihood_at(scan, xs, poses.dtype)

    def predict(
        self,
        poses: Tensor,
        angles: Tensor,
        test_angles: Optional[Tensor] = None,
        range_max: Optional[float] = None,
        full_cov: bool = False,
        generator: Optional[torch.Generator] = None,
    ) -> tuple[Tensor, Tensor]:
        """Predictive ranges of the local GBP at any angles, e.g. between the beams.

        Args:
            poses: ``(P, 3)`` robot poses.
            angles: ``(B,)`` beam angles of the training casts.
            test_angles: ``(Q,)`` angles to predict at (default: ``angles``).
            range_max: clamp of the casts (default: the caster's max range).
            full_cov: return ``(P, Q, Q)`` covariances instead of variances (dense solver).
            generator: fresh pose offsets for the casts.

        Returns:
            ``mean (P, Q)`` and ``var (P, Q)`` (or ``cov (P, Q, Q)``), including the noise at
            the test angles (the noise GP's posterior mean there). With the state-space solver
            the variances come from a Rauch-Tung-Striebel smoother over the training and test
            angles together (``O(B + Q)`` per pose).
        """
        test = angles if test_angles is None else test_angles
        a = angles.to(self.dtype)
        t = test.to(device=a.device, dtype=self.dtype)
        top = self.caster.range_max if range_max is None else min(float(range_max), self.caster.range_max)
        if self.moments == "table" and generator is None and abs(top - self.caster.range_max) < 1e-9:
            mean_r, var_r = self.moment_table.moments(self.sensor_poses(poses), angles.to(poses.dtype))
            rbar, var = mean_r.to(self.dtype), var_r.to(self.dtype)
            s = self.samples
        else:
            ranges = self.cast_samples(self.sample_poses(poses, generator), angles, range_max)
            rbar, var = _replicate_mean_var(ranges)
            s = ranges.shape[-2]
        hp = self._values(a.device)
        z = torch.log(var + hp["variance_floor"])
        rbar = self._offset(rbar, hp, top)
        v, m = self._noise_and_mean(z, rbar, a, None)
        w_test = noise_smoother(a, hp["noise_lengthscale"], hp["noise_outputscale"], hp["noise_noise"],
                                test_angles=t, distance=self.distance, kernel=self.noise_kernel_matrix)
        v_test = torch.exp(smooth_log_noise(z, w_test, hp["noise_mean"]))
        both = torch.cat([a, t])
        if (not full_cov and self.backend == "batched" and self.solver in ("auto", "state_space")
                and state_space_exact(both, self.nu, self.distance)):
            chain = MaternChain(both, self.nu, hp["range_lengthscale"], hp["range_outputscale"], dtype=self.dtype)
            p, b, q = rbar.shape[0], a.shape[0], t.shape[0]
            y = torch.cat([rbar - m[:, None], torch.zeros(p, q, dtype=self.dtype, device=a.device)], -1)
            noise = torch.cat([v / s, torch.ones(p, q, dtype=self.dtype, device=a.device)], -1)
            observed = torch.cat([torch.ones(b, dtype=torch.bool, device=a.device),
                                  torch.zeros(q, dtype=torch.bool, device=a.device)])
            mean_f, var_f = kalman_smoother(chain, y, noise, observed)
            return m[:, None] + mean_f[:, b:], var_f[:, b:] + v_test
        k = self._k(angles)
        k_cross = self.range_kernel_matrix(t, a)
        k_diag = hp["range_outputscale"].expand(t.shape[0])
        k_test = self.range_kernel_matrix(t) if full_cov else None
        return predict_reduced(k, k_cross, k_diag, rbar, v, v_test, s, m, k_test=k_test, name=self._name())


def _replicate_mean_var(ranges: Tensor) -> tuple[Tensor, Tensor]:
    """Replicate mean and unbiased variance of ``ranges (P, S, B)`` (variance 0 for ``S = 1``)."""
    s = ranges.shape[-2]
    rbar = ranges.mean(dim=-2)
    var = ranges.var(dim=-2, correction=1) if s > 1 else torch.zeros_like(rbar)
    return rbar, var


class _ReducedGP(gpytorch.models.ExactGP):
    """Zero-mean GPyTorch ``ExactGP`` on centred replicate means (batch over poses)."""

    def __init__(self, x: Tensor, y: Tensor, likelihood, kernel) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x: Tensor):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))
