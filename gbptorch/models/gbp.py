r"""Gaussian beam process (GBP) measurement model — Plagemann, Kersting, Pfaff, Burgard, RSS 2007.

A scan is a sample of a heteroscedastic Gaussian process over the beam angle. For each pose
``x`` the model builds a *local* GBP from ``S`` scans ray-cast at poses drawn around ``x``
(``x_s ~ N(x, diag(sigma_x^2))``, or uniform in a region for :meth:`~GBPModel.region_log_likelihood`)
and scores the observed scan with the GBP's predictive distribution (paper eq. 9-10):

.. math::

    \bar r &= \mathrm{mean}_s R_{s\cdot}, \quad z = \log(\mathrm{var}_s R_{s\cdot} + \text{floor}),
    \quad v = \exp(m_g + W (z - m_g)),\quad W = K_g (K_g + s_g^2 I)^{-1} \\
    A &= K + \mathrm{diag}(v / S), \quad \mu^* = m + K A^{-1} (\bar r - m), \quad
    \Sigma^* = K - K A^{-1} K + \mathrm{diag}(v) \\
    \log p(z \mid x) &= \log \mathcal N(z_{\text{valid}}; \mu^*_{\text{valid}}, \Sigma^*_{\text{valid}})

with the range kernel ``K`` (Matérn 5/2 of the angular distance, lengthscale ``l``, outputscale
``sigma_f^2``), the constant mean ``m`` = the replicate mean averaged over the beams (per pose),
and the noise GP (SE kernel, mean ``m_g``, observation noise ``s_g^2``) as a fixed ``B x B``
smoother ``W`` shared by all particles. The ``S x B`` replicate data are reduced exactly to
``B`` means with noise ``v / S`` (see :mod:`gbptorch.gp.batched`), so each particle costs two
``B x B`` Cholesky factorisations, batched over particles (by default in precision form:
diagonal updates of the fixed ``K^{-1}``, no ``B x B`` products; see ``solver``).

Outliers (``outlier_probability = eps > 0``; off by default, the paper's model): the joint
Gaussian has no outlier component, so one short or random reading on a beam with a small
predictive variance costs hundreds of nats (docs/gbp_outliers.md). With ``eps > 0`` each valid
beam is an inlier of the joint Gaussian or, with probability ``eps``, an outlier of density ``u``
(``outlier_density``, default ``1 / range_max``); the exact likelihood is a sum over the
``2^B`` labellings. The model scores the one labelling of a hard classification step (hard /
classification EM): beam ``i`` is an outlier when its responsibility
``eps u / (eps u + (1 - eps) N(z_i; m_i, s_i^2)) > 1/2``, with the beam's marginal predictive
``(mu*_i, Sigma*_ii)`` (``outlier_test="marginal"``) or its leave-one-out conditional given the
other valid beams (``"loo"``: ``m_i = z_i - (Q r)_i / Q_ii``, ``s_i^2 = 1 / Q_ii``, ``Q =
Sigma*^{-1}``, ``r = z - mu*``), and

.. math::

    \log p(z \mid x) \approx \log \mathcal N(z_I; \mu^*_I, \Sigma^*_{II})
        + |I| \log(1 - \epsilon) + |O| \log(\epsilon u)

with inliers ``I`` and outliers ``O`` among the valid beams: the exact marginal of the local
GBP over the inliers (the masking of :func:`~gbptorch.gp.batched.masked_gaussian_log_prob`;
the GBP itself is still built on all valid beams' casts: an outlier is a corrupted reading,
not a missing angle). It is one term of the mixture's sum, so a lower bound, exact when the
responsibilities are 0/1; batched with per-pose labels.

Convention:
    * hyper-parameters are global (one set per map and sensor), learned once by
      :func:`gbptorch.gp.fit_gbp.fit_gbp`; angles in radians, ranges in metres, variances m^2.
    * REP 117: NaN, -Inf and too-close beams drop out — the result is exactly the model of
      the scan with those beams removed (the local GBP is built from casts at the valid angles
      only; when the poses' scans differ in their valid beams, masked rows/columns are
      replaced by the identity in every ``B x B`` system, batched). Max-range readings (+Inf
      or >= ``range_max``) are scored as the value ``range_max``, consistent with the casts,
      which are clamped to ``min(range_max, caster.max_range)`` (use a caster with
      ``max_range == scan.range_max``). A pose whose scan has no valid beam gets
      log-likelihood 0 (the empty product).
    * sampling: by default the ``S`` standard offsets are *common random numbers* — one draw
      shared by every pose of a call — and *antithetic* (``+e`` and ``-e``), drawn from a
      generator seeded with ``seed`` when none is passed. The likelihood is then a
      deterministic, smooth function of the pose (batched == looped), which a particle filter
      and a histogram filter both want. Pass ``generator=`` for fresh draws; set
      ``common_random_numbers=False`` for independent draws per pose.
    * dtypes: the GP linear algebra runs in ``dtype`` (float64 by default); ray casting in
      the dtype of the poses (float32 in the filters).

Example:
    >>> from gbptorch.maps.synthetic import office
    >>> from gbptorch.raycast import make_caster
    >>> caster = make_caster("exact", office(), max_range=10.0)
    >>> model = GBPModel(caster, samples=16)  # or fit_gbp(grid, caster, angles, ...)
    >>> angles = torch.linspace(-math.pi / 2, math.pi / 2, 31)
    >>> pose = torch.tensor([[2.5, 7.0, 0.3]])
    >>> scan = LaserScan(caster.cast(pose, angles)[0], angles, 0.05, 10.0)
    >>> model.log_likelihood(scan, pose).shape
    torch.Size([1])
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import gpytorch
import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.gp.batched import (
    angular_distance,
    cholesky_jitter,
    masked_gaussian_log_prob,
    masked_smooth_log_noise,
    matern52,
    OUTLIER_TESTS,
    outlier_robust_log_prob,
    noise_smoother,
    precision_log_prob,
    predict_reduced,
    reduced_posterior,
    replicate_moments,
    smooth_log_noise,
    squared_exponential,
)
from gbptorch.gp.kernels import AngularMaternKernel
from gbptorch.models.base import Extent, MeasurementModel, sample_region_poses
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan

__all__ = ["GBPModel", "DEFAULT_SIGMA_X"]

DEFAULT_SIGMA_X = (0.05, 0.05, 0.02)
_HYPER = ("range_lengthscale", "range_outputscale", "noise_mean", "noise_lengthscale",
          "noise_outputscale", "noise_noise", "variance_floor")
_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def _dtype_name(dtype: torch.dtype) -> str:
    for k, v in _DTYPES.items():
        if v == dtype:
            return k
    raise ValueError(f"dtype must be torch.float64 or torch.float32, got {dtype}")


class GBPModel(MeasurementModel):
    """Gaussian beam process measurement model (see module docstring for the math).

    The default hyper-parameters are round values of what :func:`~gbptorch.gp.fit_gbp.fit_gbp`
    learns on ``office()`` with 31 beams over 180 degrees; fit them for your map and sensor.

    Args:
        caster: ray caster of the map (``cast(poses (P, 3), angles (B,)) -> (P, B)``).
        range_lengthscale: ``l`` of the range Matérn 5/2 kernel (radians).
        range_outputscale: ``sigma_f^2`` (m^2).
        noise_mean: ``m_g``, the noise GP's constant mean (log m^2).
        noise_lengthscale: the noise GP's SE lengthscale (radians).
        noise_outputscale: the noise GP's signal variance ((log m^2)^2).
        noise_noise: ``s_g^2``, the noise GP's observation noise ((log m^2)^2).
        variance_floor: added to the empirical replicate variances before the log (m^2); also
            the smallest noise level a beam effectively gets (think: the sensor's own noise).
        sigma_x: ``(sigma_x, sigma_y, sigma_theta)`` of the pose samples (m, m, rad); zeros give
            ``S`` identical scans (the fully peaked model).
        samples: ``S``, scans ray-cast per pose for :meth:`log_likelihood`.
        distance: ``"chordal"`` (default, positive definite) or ``"arc"`` angular distance.
        dtype: dtype of the GP linear algebra (float64 default; float32 is ~2x faster and
            fine when the variance floor keeps ``Sigma*`` well conditioned).
        seed: seed of the default (common, antithetic) pose offsets.
        antithetic: use offsets ``+e, -e`` (the sample mean pose is exactly ``x``).
        common_random_numbers: share the offsets among the poses of a call.
        backend: ``"batched"`` (hand-written Cholesky path, default) or ``"gpytorch"`` (a
            batch GPyTorch ``ExactGP`` on the reduced data; slower, the reference).
        solver: how the batched backend scores scans whose valid beams all poses share:
            ``"precision"`` (diagonal updates of the fixed ``K^{-1}``, two Cholesky factorisations
            and no ``B x B`` products, :func:`~gbptorch.gp.batched.precision_log_prob`),
            ``"covariance"`` (forms ``Sigma*``), or ``"auto"`` (default: precision unless
            ``cond(K) > 1e10``). Per-pose beam masks always use the covariance form.
        chunk_size: at most this many poses are evaluated together (a loop over chunks, not
            particles, bounds the ``P x B x B`` work arrays, ~4 x 8 x chunk x B^2 bytes) ...
        max_work_bytes: ... and fewer when those arrays would exceed this many bytes (default
            512 MiB), so large beam counts (B = 361: ~500 poses a chunk) stay within memory.
        sensor_offset: the sensor's pose on the robot.
        outlier_probability: ``eps``, the probability that a valid beam is an outlier (a short,
            random or failed reading the joint Gaussian does not describe). ``0`` (default) is the
            paper's model, scored exactly as before. ``eps > 0`` scores each valid beam as an
            inlier of the joint Gaussian or an outlier with density ``outlier_density``, by one
            hard classification step (see "Outliers" in the module docstring and
            :func:`~gbptorch.gp.batched.outlier_robust_log_prob`); always the covariance form.
        outlier_density: ``u``, the outliers' density (1/m); ``None``: uniform on
            ``[0, scan.range_max]``, ``1 / range_max``.
        outlier_test: the per-beam predictive the classification uses: ``"marginal"`` (default,
            ``N(mu_i, Sigma_ii)``) or ``"loo"`` (conditional on the other valid beams).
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
        distance: str = "chordal",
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
        outlier_test: str = "marginal",
    ) -> None:
        super().__init__(sensor_offset)
        eps = float(outlier_probability)
        if not (math.isfinite(eps) and 0.0 <= eps < 1.0):
            raise ValueError(f"outlier_probability must be in [0, 1), got {outlier_probability}")
        if outlier_density is not None and not (math.isfinite(float(outlier_density)) and float(outlier_density) > 0):
            raise ValueError(f"outlier_density must be positive (or None), got {outlier_density}")
        if outlier_test not in OUTLIER_TESTS:
            raise ValueError(f"outlier_test must be one of {OUTLIER_TESTS}, got {outlier_test!r}")
        self.outlier_probability = eps
        self.outlier_density = None if outlier_density is None else float(outlier_density)
        self.outlier_test = str(outlier_test)
        if isinstance(dtype, str):
            if dtype not in _DTYPES:
                raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
            dtype = _DTYPES[dtype]
        _dtype_name(dtype)
        if distance not in ("chordal", "arc"):
            raise ValueError(f"distance must be 'chordal' or 'arc', got {distance!r}")
        if backend not in ("batched", "gpytorch"):
            raise ValueError(f"backend must be 'batched' or 'gpytorch', got {backend!r}")
        if solver not in ("auto", "precision", "covariance"):
            raise ValueError(f"solver must be 'auto', 'precision' or 'covariance', got {solver!r}")
        if int(samples) < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        values = dict(range_lengthscale=range_lengthscale, range_outputscale=range_outputscale,
                      noise_mean=noise_mean, noise_lengthscale=noise_lengthscale,
                      noise_outputscale=noise_outputscale, noise_noise=noise_noise,
                      variance_floor=variance_floor)
        for k, val in values.items():
            val = float(val)
            if not math.isfinite(val) or (k != "noise_mean" and val <= 0):
                raise ValueError(f"GBPModel: {k} must be {'finite' if k == 'noise_mean' else 'positive'}, got {val}")
            self.register_buffer(k, torch.tensor(val, dtype=torch.float64))
        sx = torch.as_tensor(sigma_x, dtype=torch.float64)
        if sx.shape != (3,) or bool((sx < 0).any()) or not bool(torch.isfinite(sx).all()):
            raise ValueError(f"sigma_x must be three non-negative numbers, got {sigma_x}")
        self.register_buffer("sigma_x", sx)
        self.caster = caster
        self.samples = int(samples)
        self.distance = distance
        self.dtype = dtype
        self.seed = int(seed)
        self.antithetic = bool(antithetic)
        self.common_random_numbers = bool(common_random_numbers)
        self.backend = backend
        self.solver = solver
        self.chunk_size = int(chunk_size)
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.max_work_bytes = int(max_work_bytes)
        if self.max_work_bytes < 1:
            raise ValueError(f"max_work_bytes must be >= 1, got {max_work_bytes}")
        self._precision_cache: "OrderedDict[Any, Optional[Tensor]]" = OrderedDict()
        self._cache: "OrderedDict[Any, tuple[Tensor, Tensor, Tensor]]" = OrderedDict()
        self._offset_cache: dict[Any, Tensor] = {}

    # ------------------------------------------------------------------ config / io
    @property
    def config(self) -> dict:
        """Constructor arguments other than the caster and the hyper-parameter buffers."""
        return dict(samples=self.samples, distance=self.distance, dtype=_dtype_name(self.dtype),
                    seed=self.seed, antithetic=self.antithetic,
                    common_random_numbers=self.common_random_numbers, backend=self.backend,
                    solver=self.solver, chunk_size=self.chunk_size, max_work_bytes=self.max_work_bytes,
                    outlier_probability=self.outlier_probability, outlier_density=self.outlier_density,
                    outlier_test=self.outlier_test)

    def hyperparameters(self) -> dict[str, Any]:
        """The global hyper-parameters as Python numbers (``sigma_x`` as a list)."""
        out = {k: float(getattr(self, k)) for k in _HYPER}
        out["sigma_x"] = [float(v) for v in self.sigma_x]
        return out

    def set_hyperparameters(self, **values: float) -> None:
        """Overwrite hyper-parameter buffers in place (names as :meth:`hyperparameters`)."""
        for k, val in values.items():
            if k not in _HYPER and k != "sigma_x":
                raise KeyError(f"unknown GBP hyper-parameter {k!r}")
            buf = getattr(self, k)
            buf.copy_(torch.as_tensor(val, dtype=buf.dtype, device=buf.device))
        self._cache.clear()
        self._precision_cache.clear()

    def save(self, path: Union[str, Path]) -> None:
        """Save hyper-parameters (``state_dict``) and config; reload with :meth:`load`."""
        torch.save({"format": "gbptorch.GBPModel/1", "config": self.config,
                    "state_dict": {k: v.cpu() for k, v in self.state_dict().items()}}, str(path))

    @classmethod
    def load(cls, path: Union[str, Path], caster: RayCaster, **overrides: Any) -> "GBPModel":
        """Rebuild a saved model for ``caster`` (the map's caster; ``overrides`` replace config)."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"GBP model file not found: {path}")
        blob = torch.load(str(path), map_location="cpu", weights_only=True)
        if not isinstance(blob, dict) or blob.get("format") != "gbptorch.GBPModel/1":
            raise ValueError(f"{path}: not a saved GBPModel (missing format 'gbptorch.GBPModel/1')")
        config = dict(blob["config"])
        config.update(overrides)
        model = cls(caster, **config)
        model.load_state_dict(blob["state_dict"])
        return model

    def extra_repr(self) -> str:
        hp = self.hyperparameters()
        return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in hp.items()) + \
            f", samples={self.samples}, distance={self.distance!r}, dtype={_dtype_name(self.dtype)}"

    # ------------------------------------------------------------------ matrices (cached)
    def _hyper(self, name: str, device) -> Tensor:
        return getattr(self, name).to(device=device, dtype=self.dtype)

    def range_kernel(self, a: Tensor, b: Tensor) -> Tensor:
        """Range-process covariance ``k(a (n,), b (m,)) -> (n, m)`` in the model dtype."""
        a, b = a.to(self.dtype), b.to(self.dtype)
        return matern52(angular_distance(a, b, self.distance), self._hyper("range_lengthscale", a.device),
                        self._hyper("range_outputscale", a.device))

    def noise_kernel(self, a: Tensor, b: Tensor) -> Tensor:
        """Noise-process covariance ``(n, m)`` (SE of the angular distance)."""
        a, b = a.to(self.dtype), b.to(self.dtype)
        return squared_exponential(angular_distance(a, b, self.distance),
                                   self._hyper("noise_lengthscale", a.device),
                                   self._hyper("noise_outputscale", a.device))

    def _matrices(self, angles: Tensor, test_angles: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor]:
        """``(K (B, B), W (Q, B), K_g (B, B))``: range kernel over the beam angles, the noise
        smoother (to ``test_angles``, default the beams) and the noise kernel, cached per angle
        set and hyper-parameters (the same angles for every particle: computed once)."""
        key = (angles.detach().cpu().numpy().tobytes(),
               None if test_angles is None else test_angles.detach().cpu().numpy().tobytes(),
               str(angles.device), self.dtype, self.distance,
               tuple(float(getattr(self, k)) for k in _HYPER))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        a = angles.to(self.dtype)
        k = self.range_kernel(a, a)
        w = noise_smoother(a, self._hyper("noise_lengthscale", a.device), self._hyper("noise_outputscale", a.device),
                           self._hyper("noise_noise", a.device),
                           test_angles=None if test_angles is None else test_angles.to(self.dtype),
                           distance=self.distance)
        kg = self.noise_kernel(a, a)
        self._cache[key] = (k, w, kg)
        while len(self._cache) > 8:
            self._cache.popitem(last=False)
        return k, w, kg

    def _k_inverse(self, angles: Tensor) -> Optional[Tensor]:
        """``K^{-1}`` for the precision solver, or ``None`` when ``K`` is too ill-conditioned
        (``cond > 1e10``, ``solver="auto"``); cached like :meth:`_matrices`."""
        key = (angles.detach().cpu().numpy().tobytes(), str(angles.device), self.dtype, self.distance,
               float(self.range_lengthscale), float(self.range_outputscale), self.solver)
        if key in self._precision_cache:
            self._precision_cache.move_to_end(key)
            return self._precision_cache[key]
        k, _, _ = self._matrices(angles)
        eig = torch.linalg.eigvalsh(k.double())
        cond = float(eig[-1] / eig[0]) if float(eig[0]) > 0 else math.inf
        limit = 1e10 if self.dtype == torch.float64 else 1e4
        if self.solver == "auto" and not cond < limit:
            k_inv = None
        else:
            k_inv = torch.cholesky_inverse(cholesky_jitter(k, name=f"{type(self).__name__} range kernel"))
            k_inv = 0.5 * (k_inv + k_inv.mT)
        self._precision_cache[key] = k_inv
        while len(self._precision_cache) > 8:
            self._precision_cache.popitem(last=False)
        return k_inv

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
        s = self.samples if samples is None else int(samples)
        e = self._unit_offsets(s, "gaussian", generator, poses.shape[0]).to(poses)
        out = poses[:, None, :] + e * self.sigma_x.to(poses)
        return torch.cat([out[..., :2], wrap_angle(out[..., 2:])], dim=-1)

    def cast_samples(self, sample_poses: Tensor, angles: Tensor, range_max: Optional[float] = None) -> Tensor:
        """Ray-cast robot poses ``(P, S, 3)`` at ``angles (B,)`` -> ranges ``(P, S, B)`` in the
        model dtype, clamped to ``min(range_max, caster.max_range)``."""
        p, s, _ = sample_poses.shape
        sensor = self.sensor_poses(sample_poses.reshape(p * s, 3))
        r = self.caster.cast(sensor, angles.to(sensor.dtype)).reshape(p, s, angles.shape[-1]).to(self.dtype)
        top = self.caster.max_range if range_max is None else min(float(range_max), self.caster.max_range)
        return r.clamp(max=top)

    # ------------------------------------------------------------------ the local GBP
    def local_posterior(self, ranges: Tensor, angles: Tensor, mask: Optional[Tensor] = None
                        ) -> tuple[Tensor, Tensor]:
        """Predictive ``mu* (P, B)``, ``Sigma* (P, B, B)`` of a new scan at the training angles
        from replicate casts ``ranges (P, S, B)``.

        ``mask (P, B)``: build each pose's GBP on its valid angles only (the model of the scan
        with the other beams removed; masked rows/columns of ``Sigma*`` are 0)."""
        s = ranges.shape[-2]
        floor = self._hyper("variance_floor", ranges.device)
        rbar, z = replicate_moments(ranges, floor)
        k, w, kg = self._matrices(angles)
        m_g = self._hyper("noise_mean", ranges.device)
        if mask is None:
            v = torch.exp(smooth_log_noise(z, w, m_g))
            m = rbar.mean(-1)
            if self.backend == "gpytorch":
                return self._posterior_gpytorch(angles, rbar, v, s, m)
        else:
            g = masked_smooth_log_noise(z, kg, self._hyper("noise_noise", ranges.device), m_g, mask,
                                        name=f"{type(self).__name__} noise GP")
            v = torch.exp(g)
            n = mask.sum(-1).clamp_min(1).to(rbar.dtype)
            m = torch.where(mask, rbar, torch.zeros_like(rbar)).sum(-1) / n
        return reduced_posterior(k, rbar, v, s, m, mask=mask, name=type(self).__name__)

    def _posterior_gpytorch(self, angles: Tensor, rbar: Tensor, v: Tensor, s: int, m: Tensor):
        """The reference path: a batch (P,) GPyTorch ``ExactGP`` on the reduced data."""
        p, b = rbar.shape
        x = angles.to(device=rbar.device, dtype=self.dtype)[:, None].expand(p, b, 1)
        kernel = gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=2.5, distance=self.distance))
        kernel = kernel.to(device=rbar.device, dtype=self.dtype)
        kernel.base_kernel.lengthscale = self._hyper("range_lengthscale", rbar.device)
        kernel.outputscale = self._hyper("range_outputscale", rbar.device)
        lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v / s).to(device=rbar.device, dtype=self.dtype)
        gp = _ReducedGP(x, rbar - m[:, None], lik, kernel).to(device=rbar.device, dtype=self.dtype)
        gp.eval()
        lik.eval()
        with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False), \
                gpytorch.settings.max_cholesky_size(100000), warnings.catch_warnings():
            warnings.simplefilter("ignore", gpytorch.utils.warnings.GPInputWarning)
            pred = lik(gp(x), noise=v)  # noise= : the test noise, not the training noise v / S
            return pred.mean + m[:, None], pred.covariance_matrix

    def _split_scan(self, scan: LaserScan) -> tuple[Optional[Tensor], Optional[Tensor]]:
        """``(index, mask)``: ``index`` of the beams every pose shares as valid (``None``: all),
        or a per-pose ``mask (P, B)`` when the scans' valid sets differ (``index`` all beams)."""
        valid = scan.valid
        if valid.dim() == 2 and not bool((valid == valid[:1]).all()):
            return None, valid
        v1 = valid if valid.dim() == 1 else valid[0]
        if bool(v1.all()):
            return None, None
        return torch.nonzero(v1).squeeze(1), None

    def log_likelihood_from_casts(self, scan: LaserScan, ranges: Tensor) -> Tensor:
        """``log p(z | local GBP)`` for replicate casts ``ranges (P, S, B)`` at ``scan.angles``
        -> ``(P,)`` in the model dtype (REP 117 as in the module docstring)."""
        chunk = self._chunk(scan.num_beams)
        if ranges.shape[0] > chunk:
            return torch.cat([self.log_likelihood_from_casts(self._scan_rows(scan, i, chunk), ranges[i:i + chunk])
                              for i in range(0, ranges.shape[0], chunk)])
        index, mask = self._split_scan(scan)
        if index is not None:
            ranges = ranges[..., index]
        return self._score(scan, ranges, index, mask)

    def _chunk(self, num_beams: int) -> int:
        """Poses per chunk: ``chunk_size``, fewer when ``4 x 8 x chunk x B^2 > max_work_bytes``."""
        return max(1, min(self.chunk_size, self.max_work_bytes // (32 * num_beams * num_beams)))

    @staticmethod
    def _scan_rows(scan: LaserScan, start: int, size: int) -> LaserScan:
        """The scan for poses ``start : start + size`` (a shared scan ``(B,)`` is shared)."""
        if scan.ranges.dim() == 1:
            return scan
        return LaserScan(scan.ranges[start:start + size], scan.angles, scan.range_min, scan.range_max)

    def _score(self, scan: LaserScan, ranges: Tensor, index: Optional[Tensor], mask: Optional[Tensor]) -> Tensor:
        obs = scan.clean_ranges.to(device=ranges.device, dtype=self.dtype)
        angles = scan.angles.to(ranges.device)
        if index is not None:
            if index.numel() == 0:
                return torch.zeros(ranges.shape[0], dtype=self.dtype, device=ranges.device)
            obs, angles = obs[..., index], angles[index]
        if mask is not None:
            mask = mask.to(ranges.device)
        elif self.backend == "batched" and self.solver != "covariance" and self.outlier_probability == 0.0:
            k_inv = self._k_inverse(angles)
            if k_inv is not None:
                s = ranges.shape[-2]
                rbar, z = replicate_moments(ranges, self._hyper("variance_floor", ranges.device))
                _, w, _ = self._matrices(angles)
                v = torch.exp(smooth_log_noise(z, w, self._hyper("noise_mean", ranges.device)))
                return precision_log_prob(k_inv, rbar, v, s, rbar.mean(-1), obs, name=type(self).__name__)
        mu, cov = self.local_posterior(ranges, angles, mask)
        if self.outlier_probability > 0.0:
            return self.robust_log_prob(obs, mu, cov, mask, scan.range_max)
        return masked_gaussian_log_prob(obs, mu, cov, mask, name=type(self).__name__)

    def log_outlier_density(self, range_max: float) -> float:
        """``log u``: ``log outlier_density``, or ``-log range_max`` (uniform) when it is ``None``."""
        return math.log(self.outlier_density) if self.outlier_density is not None else -math.log(float(range_max))

    def robust_log_prob(self, obs: Tensor, mu: Tensor, cov: Tensor, mask: Optional[Tensor], range_max: float,
                        lower: Optional[Tensor] = None, return_outliers: bool = False):
        """The outlier-robust score of observations ``obs (..., B)`` under the predictive
        ``mu (..., B)``, ``cov (..., B, B)`` (REP-117 ``mask (..., B)`` or ``None``) with this
        model's ``outlier_probability``, density and test
        (:func:`~gbptorch.gp.batched.outlier_robust_log_prob`)."""
        return outlier_robust_log_prob(obs, mu, cov, mask, self.outlier_probability,
                                       self.log_outlier_density(range_max), self.outlier_test, lower=lower,
                                       name=type(self).__name__, return_outliers=return_outliers)

    def _log_likelihood_at(self, scan: LaserScan, sample_poses: Tensor, out_dtype: torch.dtype) -> Tensor:
        p, chunk = sample_poses.shape[0], self._chunk(scan.num_beams)
        if p <= chunk:
            return self._log_likelihood_chunk(scan, sample_poses, out_dtype)
        return torch.cat([self._log_likelihood_chunk(self._scan_rows(scan, i, chunk), sample_poses[i:i + chunk],
                                                     out_dtype)  # bounds the P x B x B work arrays
                          for i in range(0, p, chunk)])

    def _log_likelihood_chunk(self, scan: LaserScan, sample_poses: Tensor, out_dtype: torch.dtype) -> Tensor:
        index, mask = self._split_scan(scan)
        if index is not None and index.numel() == 0:
            return torch.zeros(sample_poses.shape[0], dtype=out_dtype, device=sample_poses.device)
        angles = scan.angles if index is None else scan.angles[index]
        ranges = self.cast_samples(sample_poses, angles, scan.range_max)  # only the beams used
        return self._score(scan, ranges, None if index is None else index, mask).to(out_dtype)

    # ------------------------------------------------------------------ the interface
    def log_likelihood(self, scan: LaserScan, poses: Tensor, generator: Optional[torch.Generator] = None) -> Tensor:
        """``log p(z | x)`` for robot poses ``(P, 3)`` -> ``(P,)`` (in the model dtype).

        ``generator``: draw fresh pose offsets from it (default: the model's fixed, seeded,
        common offsets, see the module docstring)."""
        self.check_inputs(scan, poses)
        return self._log_likelihood_at(scan, self.sample_poses(poses, generator), poses.dtype)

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
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        if generator is not None and not self.common_random_numbers and not self.antithetic:
            xs = sample_region_poses(poses, extent, samples, region, generator)
        else:
            ext = torch.as_tensor(extent, dtype=poses.dtype, device=poses.device)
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
            full_cov: return ``(P, Q, Q)`` covariances instead of variances.

        Returns:
            ``mean (P, Q)`` and ``var (P, Q)`` (or ``cov (P, Q, Q)``), including the noise at
            the test angles (the noise GP's prediction there, ``exp`` of its mean).
        """
        test = angles if test_angles is None else test_angles
        xs = self.sample_poses(poses, generator)
        ranges = self.cast_samples(xs, angles, range_max)
        s = ranges.shape[-2]
        a = angles.to(self.dtype)
        t = test.to(device=a.device, dtype=self.dtype)
        rbar, z = replicate_moments(ranges, self._hyper("variance_floor", ranges.device))
        k, w_train, _ = self._matrices(angles)
        _, w_test, _ = self._matrices(angles, test)
        m_g = self._hyper("noise_mean", a.device)
        v = torch.exp(smooth_log_noise(z, w_train, m_g))
        v_test = torch.exp(smooth_log_noise(z, w_test, m_g))
        k_cross = self.range_kernel(t, a)
        k_diag = self._hyper("range_outputscale", a.device).expand(t.shape[0])
        k_test = self.range_kernel(t, t) if full_cov else None
        return predict_reduced(k, k_cross, k_diag, rbar, v, v_test, s, rbar.mean(-1), k_test=k_test,
                               name=type(self).__name__)


class _ReducedGP(gpytorch.models.ExactGP):
    """Zero-mean GPyTorch ``ExactGP`` on centred replicate means (batch over poses)."""

    def __init__(self, x: Tensor, y: Tensor, likelihood, kernel) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x: Tensor):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))
