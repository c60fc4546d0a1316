r"""``GBPModel``: the Gaussian beam process measurement model (Plagemann et al., RSS 2007), assembled.

One pipeline serves every entry point (:meth:`~GBPModel.log_likelihood`,
:meth:`~GBPModel.region_log_likelihood`, :meth:`~GBPModel.log_likelihood_from_casts`,
:meth:`~GBPModel.outlier_responsibilities`, :meth:`~GBPModel.predict`)::

    moments (source, per unknown-cell hypothesis)  ->  density (+ outlier mixture)
        ->  mixture over the hypotheses  ->  tempering

* the moments: :mod:`~gbptorch.models.gbp.moments` (a table by default; casts of poses drawn in
  the region for region likelihoods; the casts given for ``*_from_casts``);
* the density: :class:`~gbptorch.models.gbp.density.GBPDensity` with the hyper-parameters of
  :class:`~gbptorch.models.gbp.hyper.GBPHyperparameters` (GPyTorch modules);
* the wrappers: :mod:`~gbptorch.models.gbp.robust`.

Convention:
    * ``poses (P, 3)`` robot poses in the map frame; ``scan.ranges`` ``(B,)`` shared by every pose
      or ``(P, B)``; angles in radians, ranges in metres; the result ``(P,)`` in the poses' dtype.
    * REP 117: NaN, -Inf and too-close readings drop out (exactly the model of the scan without
      those beams: no reading and no cast there). Max-range readings (+Inf, >= ``range_max``) are
      scored as the value ``range_max`` (``max_range_readings="score"``; the casts are clamped at
      the same value) or dropped (``"drop"``, the paper's choice). A scan with no scored beam has
      log-likelihood 0 at every pose.
    * ``samples`` (``S``) is the replicate count of the local model: the expected ranges carry the
      noise ``v / S`` (the predictive variance of a reading is about ``v (1 + 1/S)``), whatever
      the moments come from.
    * dtypes: the GP algebra runs in ``dtype`` (float64 default); casts in the poses' dtype.

Example:
    >>> from gbptorch.maps.synthetic import office
    >>> from gbptorch.raycast import make_caster
    >>> from gbptorch.scans import LaserScan
    >>> caster = make_caster("exact", office(), range_max=10.0)
    >>> model = GBPModel(caster, moments="sigma_points")
    >>> angles = torch.linspace(-math.pi / 2, math.pi / 2, 31)
    >>> pose = torch.tensor([[2.5, 7.0, 0.3]])
    >>> scan = LaserScan(caster.cast(pose, angles)[0], angles, 0.05, 10.0)
    >>> model.log_likelihood(scan, pose).shape
    torch.Size([1])
    >>> model.solver_for(angles)  # exact and linear in the number of beams
    'state_space'
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence, Union

import torch
from torch import Tensor

from gbptorch.models.base import Extent, MeasurementModel
from gbptorch.models.gbp.casts import log_likelihood_from_casts, region_log_likelihood, score_region
from gbptorch.models.gbp.density import GBPDensity
from gbptorch.models.gbp.hyper import HYPERPARAMETERS, GBPHyperparameters
from gbptorch.models.gbp.io import load_model, save_model
from gbptorch.models.gbp.moments import (
    MOMENT_SOURCES,
    CastMoments,
    MomentSource,
    check_sigma_x,
    make_moment_source,
)
from gbptorch.models.gbp.options import (
    DEFAULT_SIGMA_X,
    MAX_RANGE_READINGS,
    MAX_WORK_BYTES,
    UNKNOWN_CELLS,
    check_options,
    default_hyperparameters,  # noqa: F401  (importable from here)
    make_hyperparameters,
)
from gbptorch.models.gbp.pipeline import (
    chunk_size,
    chunked,
    mix_predictives,
    scan_rows,
    score_hypotheses,
    scored_beams,
    split_beams,
)
from gbptorch.models.gbp.robust import OutlierMixture, Tempering
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan
from gbptorch.validation import dtype_of, integer

__all__ = ["GBPModel", "DEFAULT_SIGMA_X", "UNKNOWN_CELLS", "MAX_RANGE_READINGS"]


class GBPModel(MeasurementModel):
    """Gaussian beam process measurement model (module docstring for the pipeline).

    Args:
        caster: ray caster of the map (``cast(poses (P, 3), angles (B,)) -> (P, B)``).
        hyperparameters: a :class:`~gbptorch.models.gbp.hyper.GBPHyperparameters` (used as it is,
            e.g. fitted by :func:`~gbptorch.models.gbp.fit.fit_gbp`), or a mapping of its
            arguments (``nu``, ``distance``, ``priors`` and values by name), or ``None`` for the
            defaults (:data:`~gbptorch.models.gbp.hyper.DEFAULTS`: round values fitted on the
            synthetic office with 31 beams; fit them for your map and sensor). Built from
            ``None`` or a mapping, the variance floor is the map's resolution squared (at least
            1e-4 m^2) unless given (:func:`~gbptorch.models.gbp.options.make_hyperparameters`).
        sigma_x: ``(sigma_x, sigma_y, sigma_theta)`` of the pose noise behind each local model
            (m, m, rad): the model's smoothness; zeros give the fully peaked model.
        samples: ``S``, the replicate count of the local model (module docstring).
        moments: ``"table"`` (default), ``"sigma_points"``, ``"casts"`` or a
            :class:`~gbptorch.models.gbp.moments.MomentSource` (:mod:`gbptorch.models.gbp.moments`).
        moment_options: keyword arguments of the moment source (the table's ``theta_bins``,
            ``cell_size``, ``cache_dir``, ``max_bytes``, ...; the casts' ``samples``, ...).
        outlier_probability: ``eps`` of the outlier mixture (0: the paper's model); learned from
            scans by :func:`~gbptorch.models.gbp.fit.calibrate`.
        outlier_density: ``u`` (1/m) of an outlier; ``None``: ``1 / range_max``.
        effective_beams: ``N_eff`` of the tempering: the scan's joint log-density is multiplied
            by ``N_eff / B`` (a composite likelihood: real residuals are correlated along the scan
            beyond what the model's covariance says, so ``B`` beams carry the evidence of about
            ``N_eff`` independent ones); ``None``: untempered (the paper's model).
        unknown_cells: ``"occupied"`` (default: unknown cells and the map edge stop rays, as in
            AMCL), ``"free"``, ``"caster"`` (as the caster has them), or ``"mixture"``: the scan's
            density is ``1/2 p(z | unknown free) + 1/2 p(z | unknown occupied)`` (two moment
            sources, twice the cost).
        max_range_readings: ``"score"`` (as ``range_max``) or ``"drop"``.
        solver: ``"auto"``, ``"state_space"``, ``"dense"`` or ``"gpytorch"``
            (:mod:`gbptorch.models.gbp.density`).
        dtype: dtype of the GP algebra.
        seed: seed of the fixed pose offsets of cast moments and region likelihoods.
        sensor_offset: the sensor's pose on the robot.
    """

    scores_casts = True

    def __init__(
        self,
        caster: RayCaster,
        hyperparameters: Union[GBPHyperparameters, Mapping[str, Any], None] = None,
        sigma_x: Sequence[float] = DEFAULT_SIGMA_X,
        samples: int = 2,
        moments: Any = "table",
        moment_options: Optional[Mapping[str, Any]] = None,
        outlier_probability: float = 0.05,
        outlier_density: Optional[float] = None,
        effective_beams: Optional[float] = 8.0,
        unknown_cells: str = "occupied",
        max_range_readings: str = "score",
        solver: str = "auto",
        dtype: Union[torch.dtype, str] = torch.float64,
        seed: int = 0,
        sensor_offset: Optional[Sequence[float]] = None,
    ) -> None:
        super().__init__(sensor_offset)
        check_options(caster, unknown_cells, max_range_readings, solver, moment_options)
        self.caster = caster
        self.dtype = dtype_of(dtype)
        self.seed = integer(seed, "seed", low=0, high=2**63 - 1)
        self.samples = integer(samples, "samples (the local model's replicate count)", low=1)
        self.unknown_cells = unknown_cells
        self.max_range_readings = max_range_readings
        self.register_buffer("sigma_x", check_sigma_x(sigma_x))
        self.hyper = make_hyperparameters(hyperparameters, caster.range_max, caster.grid.resolution)
        self.outliers = OutlierMixture(outlier_probability, outlier_density)
        self.tempering = Tempering(effective_beams)
        self.density = GBPDensity(self.hyper, solver, self.dtype)
        self.moment_kind = moments if isinstance(moments, str) else type(moments).__name__
        self.moment_options = dict(moment_options or {})
        self.source = make_moment_source(moments, caster, self.sigma_x, self.moment_options, self.seed)
        self._sources = {self.source.unknown_is_occupied: self.source}
        #: casts of poses drawn in a region (region likelihoods) and fresh-draw point likelihoods
        self.region_source = CastMoments(caster, self.sigma_x, seed=self.seed)
        #: what the hyper-parameters were fitted for and what was learned from scans (records)
        self.fitted_for: dict[str, Any] = {}
        self.learned: dict[str, Any] = {}
        self.max_work_bytes = MAX_WORK_BYTES
        self.eval()

    # ------------------------------------------------------------------ parts
    @property
    def solver(self) -> str:
        return self.density.solver

    @property
    def outlier_probability(self) -> float:
        return self.outliers.probability

    @property
    def effective_beams(self) -> Optional[float]:
        return self.tempering.effective_beams

    def solver_for(self, angles: Tensor) -> str:
        """The solver that scores beams at ``angles (B,)`` (``"auto"`` resolved)."""
        return self.density.solver_for(angles)

    def hypotheses(self) -> list[MomentSource]:
        """The moment sources the density is mixed over: the model's source as the caster has
        unknown cells (``"caster"``), with them free or occupied, or both (``"mixture"``)."""
        if self.unknown_cells == "caster":
            return [self.source]
        flags = {"free": (False,), "occupied": (True,), "mixture": (False, True)}[self.unknown_cells]
        for occ in flags:
            if occ not in self._sources:
                self._sources[occ] = self.source.with_unknown_cells(occ)
        return [self._sources[occ] for occ in flags]

    def hypothesis_casters(self) -> list[RayCaster]:
        """The caster of each hypothesis (:meth:`hypotheses`), for casts of region poses and
        fresh draws."""
        return [self.caster.with_unknown_cells(src.unknown_is_occupied) for src in self.hypotheses()]

    def prepare(self) -> None:
        """Build what the moment sources precompute (the tables), announced with a progress bar;
        filters call it before their first update."""
        for src in self.hypotheses():
            src.prepare()

    def calibrate(self, scans: LaserScan, poses: Tensor, source: str = "the scans") -> dict:
        """Learn the outlier rate and the range offset from ``scans (N, B)`` at
        ``poses (N, 3)`` (:func:`gbptorch.models.gbp.fit.calibrate`), in place."""
        from gbptorch.models.gbp.fit import calibrate

        return calibrate(self, scans, torch.as_tensor(poses), source=source)

    def hyperparameters(self) -> dict[str, Any]:
        """Every learned or set value as Python numbers: the GP hyper-parameters, the variance
        floor and range offset, ``sigma_x``, ``outlier_probability`` and ``effective_beams``."""
        out: dict[str, Any] = self.hyper.as_dict()
        out.update(sigma_x=[float(v) for v in self.sigma_x], outlier_probability=self.outlier_probability,
                   effective_beams=self.effective_beams)
        return out

    def set_hyperparameters(self, **values: Any) -> None:
        """Set values by name (as :meth:`hyperparameters`; ``sigma_x`` rebuilds the moment
        sources), each validated with an error naming it."""
        hyper = {k: values.pop(k) for k in list(values) if k in HYPERPARAMETERS}
        if "outlier_probability" in values:
            self.outliers.probability = values.pop("outlier_probability")
        if "effective_beams" in values:
            self.tempering.effective_beams = values.pop("effective_beams")
        if "sigma_x" in values:
            if self.moment_kind not in MOMENT_SOURCES:
                raise ValueError("sigma_x of a model built with a moment source object is that source's")
            self.sigma_x.copy_(check_sigma_x(values.pop("sigma_x")).to(self.sigma_x.device))
            self.source = make_moment_source(self.moment_kind, self.caster, self.sigma_x, self.moment_options, self.seed)
            self._sources = {self.source.unknown_is_occupied: self.source}
            self.region_source = CastMoments(self.caster, self.sigma_x, seed=self.seed)
        if values:
            raise KeyError(f"unknown GBP value(s) {sorted(values)}; known: "
                           f"{HYPERPARAMETERS + ('sigma_x', 'outlier_probability', 'effective_beams')}")
        if hyper:
            self.hyper.set(**hyper)

    @property
    def config(self) -> dict:
        """The constructor arguments other than the caster and the learned values."""
        return dict(sigma_x=[float(v) for v in self.sigma_x], samples=self.samples, moments=self.moment_kind,
                    moment_options={
            k: (str(v) if not isinstance(v, (int, float, bool, str, type(None))) else v)
            for k, v in self.moment_options.items()},
            outlier_density=self.outliers.density, unknown_cells=self.unknown_cells,
            max_range_readings=self.max_range_readings, solver=self.solver,
            dtype="float64" if self.dtype == torch.float64 else "float32", seed=self.seed,
            sensor_offset=[float(v) for v in self.sensor_offset], nu=self.hyper.nu, distance=self.hyper.distance)

    def extra_repr(self) -> str:
        return (f"moments={self.moment_kind!r}, samples={self.samples}, sigma_x={[float(v) for v in self.sigma_x]}, "
                f"unknown_cells={self.unknown_cells!r}, max_range_readings={self.max_range_readings!r}")

    # ------------------------------------------------------------------ scans
    def scored_beams(self, scan: LaserScan) -> Tensor:
        """``(..., B)`` bool: the beams the model scores (:attr:`LaserScan.valid`, minus the
        max-range readings with ``max_range_readings="drop"``)."""
        return scored_beams(scan, self.max_range_readings == "drop")

    def _split(self, scan: LaserScan) -> tuple[Optional[Tensor], Optional[Tensor]]:
        """``(index, mask)``: the beams every pose scores (``None``: all), or a per-pose
        ``mask (P, B)`` when the scans' scored beams differ (``index`` then ``None``)."""
        return split_beams(self.scored_beams(scan))

    def _chunk(self, num_beams: int, casts: int) -> int:
        """Poses per chunk, so that the work arrays stay below :attr:`max_work_bytes`."""
        quadratic = (self.density.solver in ("dense", "gpytorch") or self.hyper.distance == "chordal"
                     or self.hyper.nu == 0.5)
        return chunk_size(num_beams, casts, quadratic, self.max_work_bytes)

    _rows = staticmethod(scan_rows)

    # ------------------------------------------------------------------ the pipeline
    def _score(self, scan: LaserScan, moments: list[tuple[Tensor, Tensor]], samples: int, index: Optional[Tensor],
               mask: Optional[Tensor], return_responsibilities: bool = False, temper: bool = True):
        """Density (+ outliers) of each hypothesis' moments ``(P, B')`` at the scored beams
        ``index`` (or all beams with a per-pose ``mask``), mixed, tempered -> ``(P,)``."""
        return score_hypotheses(self.density, self.outliers, self.tempering, self.caster.range_max, scan, moments,
                                samples, index, mask, return_responsibilities, temper)

    def _moments_at(self, poses: Tensor, angles: Tensor, generator: Optional[torch.Generator]):
        """``(moments of every hypothesis (P, B) at angles, S)``."""
        sensor = self.sensor_poses(poses)
        if generator is not None:
            srcs = [CastMoments(c, self.sigma_x, self.samples, self.seed) for c in self.hypothesis_casters()]
            return [s.moments(sensor, angles, generator) for s in srcs], self.samples
        samples = self.source.samples if isinstance(self.source, CastMoments) else self.samples
        return [s.moments(sensor, angles) for s in self.hypotheses()], samples

    def _point(self, scan: LaserScan, poses: Tensor, generator: Optional[torch.Generator],
               return_responsibilities: bool = False, temper: bool = True):
        """The point pipeline for one chunk: moments of every hypothesis at the scored beams."""
        index, mask = self._split(scan)
        p = poses.shape[0]
        if index is not None and index.numel() == 0:
            zero = torch.zeros(p, dtype=self.dtype, device=poses.device)
            return (zero, torch.zeros(p, 0, dtype=self.dtype, device=poses.device)) if return_responsibilities else zero
        moments, samples = self._moments_at(poses, scan.angles if index is None else scan.angles[index], generator)
        return self._score(scan, moments, samples, index, mask, return_responsibilities, temper)

    def moments(self, scan: LaserScan, poses: Tensor) -> list[tuple[Tensor, Tensor]]:
        """The range moments ``(mean, var)`` ``(P, B')`` of every hypothesis at the scan's scored
        beams (those every pose shares; all beams for per-pose scans), for :meth:`score_moments`."""
        self.check_inputs(scan, poses)
        index, _ = self._split(scan)
        return self._moments_at(poses, scan.angles if index is None else scan.angles[index], None)[0]

    def score_moments(self, scan: LaserScan, moments: list[tuple[Tensor, Tensor]], tempered: bool = True) -> Tensor:
        """``log p(z | x)`` ``(P,)`` (model dtype) from the moments :meth:`moments` gave: the
        density, the outlier mixture, the hypotheses' mixture and (``tempered``) the tempering.
        Differentiable in the hyper-parameters in ``train()`` mode (the moments held fixed)."""
        index, mask = self._split(scan)
        if index is not None and index.numel() == 0:
            return torch.zeros(moments[0][0].shape[0], dtype=self.dtype, device=moments[0][0].device)
        return self._score(scan, moments, self.samples, index, mask, temper=tempered)

    def _chunked(self, scan: LaserScan, poses: Tensor, fn, casts: int):
        return chunked(scan, poses, fn, self._chunk(scan.num_beams, casts))

    # ------------------------------------------------------------------ the interface
    def log_likelihood(self, scan: LaserScan, poses: Tensor, generator: Optional[torch.Generator] = None,
                       tempered: bool = True) -> Tensor:
        """``log p(z | x)`` for robot poses ``(P, 3)`` -> ``(P,)`` (in the poses' dtype).

        ``generator``: moments from ``samples`` casts with fresh offsets drawn from it instead of
        the model's source. ``tempered=False``: the normalised density, without the tempering."""
        self.check_inputs(scan, poses)
        ll = self._chunked(scan, poses, lambda s, x: self._point(s, x, generator, temper=tempered), 16)
        return ll.to(poses.dtype)

    def outlier_responsibilities(self, scan: LaserScan, poses: Tensor) -> Tensor:
        """``(P, B)``: the posterior probability that each reading is an outlier under the
        scored model (the hypotheses' responsibilities weighted by their posteriors; the
        tempering, a power on the joint density, does not enter); 0 at unscored beams. The E
        step of :func:`~gbptorch.models.gbp.fit.fit_outlier_probability`."""
        self.check_inputs(scan, poses)
        p, b = poses.shape[0], scan.num_beams
        index, mask = self._split(scan)
        out = torch.zeros(p, b, dtype=self.dtype, device=poses.device)
        if index is not None and index.numel() == 0:
            return out
        _, resp = self._chunked(scan, poses, lambda s, x: self._point(s, x, None, True, temper=False), 16)
        if index is None:
            return resp.to(self.dtype) if mask is None else torch.where(mask.to(resp.device), resp, 0.0).to(self.dtype)
        out[:, index] = resp.to(self.dtype)
        return out

    def region_log_likelihood(self, scan: LaserScan, poses: Tensor, extent: Extent, samples: int = 32,
                              generator: Optional[torch.Generator] = None, region: str = "uniform") -> Tensor:
        """``log p(z | X)`` for the region ``X`` around each pose ``(P, 3)`` -> ``(P,)``: the
        local GBP is built from the casts of ``samples`` poses drawn in the region (uniform in
        ``pose +- extent / 2``, or Gaussian with std ``extent``; a scalar extent covers x and y),
        the paper's ``p(z | X)`` (``sigma_x`` is not used), then the same wrappers."""
        return region_log_likelihood(self, scan, poses, extent, samples, generator, region)

    def _score_region(self, scan: LaserScan, region_poses: Tensor) -> Tensor:
        return score_region(self, scan, region_poses)

    def log_likelihood_from_casts(self, scan: LaserScan, ranges: Tensor, tempered: bool = True) -> Tensor:
        """``log p(z | local GBP)`` for replicate casts ``ranges (P, S, B)`` at ``scan.angles``
        -> ``(P,)`` (the model dtype): the casts' sample moments (one hypothesis: the casts
        given), the density with the outlier mixture, the tempering (``tempered``)."""
        return log_likelihood_from_casts(self, scan, ranges, tempered)

    def region_log_likelihood_from_casts(self, scans: LaserScan, casts: Tensor) -> Tensor:
        """``log p(z_t | X_c)`` ``(T, C)`` float64 for scans ``(T, B)`` and the casts
        ``(C, S, B)`` of ``S`` sensor poses per region (one local GBP per region, shared by all
        the scans; :meth:`log_likelihood_from_casts` per scan, ``O(C B)`` each with the
        state-space solver)."""
        scans, casts = self.check_casts(scans, casts)
        return torch.stack([self.log_likelihood_from_casts(scans[t], casts).double()
                            for t in range(scans.ranges.shape[0])])

    def predict(self, poses: Tensor, angles: Tensor, test_angles: Optional[Tensor] = None,
                range_max: Optional[float] = None, full_cov: bool = False,
                generator: Optional[torch.Generator] = None, tempered: bool = True) -> tuple[Tensor, Tensor]:
        """Predictive ranges of the local GBP of each pose at any angles, e.g. between beams.

        Args:
            poses: ``(P, 3)`` robot poses.
            angles: ``(B,)`` beam angles the local model is built at.
            test_angles: ``(Q,)`` angles to predict at (default ``angles``).
            range_max: clamp of the expected ranges (default the caster's).
            full_cov: ``(P, Q, Q)`` covariances (dense solver) instead of variances.
            generator: moments from fresh cast offsets.
            tempered: apply the tempering (``False``: the normalised predictive).

        Returns:
            ``mean (P, Q)`` and ``var (P, Q)`` (or ``cov``), including the noise at the test
            angles, through the same wrappers as the density: the hypotheses' predictives
            moment-matched into one (equal weights), the covariance divided by the tempering
            power of a ``Q``-beam scan (the Gaussian ``N(mu, Sigma)^w`` is ``N(mu, Sigma / w)``
            up to its normalisation; the outlier component is not part of the predictive).
        """
        poses = torch.as_tensor(poses)
        test = angles if test_angles is None else test_angles
        top = self.caster.range_max if range_max is None else min(float(range_max), self.caster.range_max)
        moments, samples = self._moments_at(poses, angles, generator)
        preds = [self.density.predict(m.clamp(max=top), v, angles, test, samples, top, full_cov) for m, v in moments]
        mu, cov = mix_predictives(preds, full_cov)
        if not tempered:
            return mu, cov
        w = self.tempering.power(torch.tensor(test.shape[0]))
        return mu, cov / w.to(cov)

    # ------------------------------------------------------------------ sampling (for studies and tests)
    def sample_poses(self, poses: Tensor, generator: Optional[torch.Generator] = None,
                     samples: Optional[int] = None) -> Tensor:
        """``(P, 3) -> (P, S, 3)``: poses ``x + sigma_x e_s`` (the fixed seeded offsets, or fresh
        ones from ``generator``; ``S`` default :attr:`samples`)."""
        return self.region_source.sample_poses(torch.as_tensor(poses), generator,
                                               self.samples if samples is None else samples)

    def cast_samples(self, sample_poses: Tensor, angles: Tensor, range_max: Optional[float] = None) -> Tensor:
        """Ray-cast robot poses ``(P, S, 3)`` at ``angles (B,)`` -> ranges ``(P, S, B)`` in the model
        dtype, clamped to ``min(range_max, caster.range_max)``."""
        p, s, _ = sample_poses.shape
        sensor = self.sensor_poses(sample_poses.reshape(p * s, 3))
        r = self.caster.cast(sensor, angles.to(sensor.dtype)).reshape(p, s, angles.shape[-1]).to(self.dtype)
        top = self.caster.range_max if range_max is None else min(float(range_max), self.caster.range_max)
        return r.clamp(max=top)

    def range_moments(self, scan: LaserScan, poses: Tensor) -> tuple[Tensor, Tensor]:
        """``E[r]``, ``Var[r]`` ``(P, B)`` at ``scan.angles`` from the model's moment source
        (the first hypothesis)."""
        return self.source.moments(self.sensor_poses(torch.as_tensor(poses)), scan.angles)

    # ------------------------------------------------------------------ io
    def save(self, path) -> None:
        """Save as checksummed JSON (:func:`gbptorch.models.gbp.io.save_model`)."""
        save_model(self, path)

    @classmethod
    def load(cls, path, caster: RayCaster, **overrides: Any) -> "GBPModel":
        """Rebuild a saved model for ``caster`` (:func:`gbptorch.models.gbp.io.load_model`)."""
        return load_model(path, caster, cls, **overrides)
