r"""Where a GBP's range moments come from: casts, sigma points or a table.

The local GBP of a pose uses, per beam, the mean and the variance of the cast range under the
pose noise ``x_s ~ N(x, diag(sigma_x^2))`` (design §4.5). A *moment source* provides them:

.. code-block:: python

    mean, var = source.moments(sensor_poses, angles)   # (P, 3), (B,) -> (P, B), (P, B)

for world *sensor* poses and beam angles relative to the sensor heading (as
:meth:`gbptorch.raycast.RayCaster.cast`); every source blurs the sensor pose (world frame) with
the same ``sigma_x``, and clamps the casts at its ``range_max``.

* :class:`CastMoments`: ``S`` casts per pose with standard-normal offsets that are common to
  every pose of a call and antithetic (``+e, -e``), drawn once from a seeded generator: the
  reference, and the source of region likelihoods (:func:`cast_moments` of poses drawn in a
  region).
* :class:`SigmaPointMoments`: the unscented transform (Julier and Uhlmann's symmetric set, as
  MRPT's ``laserScanSimulatorWithUncertainty``): the casts at ``x +- sqrt(3) sigma_k e_k`` for the
  ``n <= 3`` pose dimensions with ``sigma_k > 0``, each of weight ``1 / (2 n)``: exact for ranges
  that are quadratic in the pose, ``2 n`` casts per beam, no precomputation.
* :class:`TableMoments`: one trilinear lookup in a :class:`~gbptorch.raycast.moments.MomentTable`
  (the blur integrated once per map by quadrature); the fastest per query, built once (announced
  and shown with a progress bar; :meth:`TableMoments.prepare`), with a lattice no finer than the
  pose noise so that its size does not grow with the map's resolution.

:meth:`MomentSource.with_unknown_cells` gives the same source with the map's unknown cells
occupied instead of free (or back): the two hypotheses of ``GBPModel(unknown_cells="mixture")``.
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Mapping, Optional, Sequence

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.raycast.base import RayCaster
from gbptorch.raycast.moments import MomentTable
from gbptorch.validation import integer, tensor

__all__ = ["MomentSource", "CastMoments", "SigmaPointMoments", "TableMoments", "cast_moments", "make_moment_source",
           "MOMENT_SOURCES"]

MOMENT_SOURCES = ("table", "sigma_points", "casts")


def check_sigma_x(value: Any) -> Tensor:
    """``(sigma_x, sigma_y, sigma_theta)`` as a float64 ``(3,)`` tensor of non-negative numbers."""
    sx = tensor(value, "sigma_x (three non-negative numbers: m, m, rad)", shape=(3,), dtype=torch.float64)
    if bool((sx < 0).any()):
        raise ValueError(f"sigma_x must be three non-negative finite numbers, got {value}")
    return sx


def cast_moments(caster: RayCaster, sensor_poses: Tensor, angles: Tensor, range_max: float,
                 weights: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """Moments of the casts from sensor poses ``(P, S, 3)`` at ``angles (B,)``, clamped at
    ``range_max``: the sample mean and the unbiased sample variance ``(P, B)`` (variance 0 for
    ``S = 1``), or with ``weights (S,)`` summing to 1 the weighted mean and variance. float64."""
    p, s, _ = sensor_poses.shape
    r = caster.cast(sensor_poses.reshape(p * s, 3), angles.to(sensor_poses.dtype))
    r = r.reshape(p, s, angles.shape[-1]).to(torch.float64).clamp(max=float(range_max))
    if weights is not None:
        w = weights.to(r)[None, :, None]
        mean = (w * r).sum(1)
        return mean, (w * (r - mean[:, None]).square()).sum(1)
    mean = r.mean(1)
    var = r.var(1, correction=1) if s > 1 else torch.zeros_like(mean)
    return mean, var


def _blur(poses: Tensor, offsets: Tensor) -> Tensor:
    """``poses (P, 3)`` plus ``offsets (S, 3)`` or ``(P, S, 3)`` -> ``(P, S, 3)``, heading wrapped."""
    out = poses[:, None, :] + offsets.to(poses)
    return torch.cat([out[..., :2], wrap_angle(out[..., 2:])], dim=-1)


class MomentSource:
    """Base class: ``moments(sensor_poses (P, 3), angles (B,)) -> (mean, var)`` ``(P, B)`` float64.

    Attributes: ``caster``, ``sigma_x`` (``(3,)`` float64), ``range_max`` (m, the clamp: the
    caster's).
    """

    name = "source"

    def __init__(self, caster: RayCaster, sigma_x: Sequence[float]) -> None:
        if not isinstance(caster, RayCaster):
            raise TypeError(f"caster must be a RayCaster, got {type(caster).__name__}")
        self.caster = caster
        self.sigma_x = check_sigma_x(sigma_x)
        self.range_max = float(caster.range_max)

    @property
    def unknown_is_occupied(self) -> bool:
        """Whether the moments treat unknown cells (and the map edge) as occupied."""
        return bool(self.caster.unknown_is_occupied)

    def prepare(self) -> None:
        """Do any precomputation now (announced), not in the first query. Cheap sources: nothing."""

    def moments(self, sensor_poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:  # pragma: no cover
        raise NotImplementedError

    def with_unknown_cells(self, occupied: bool) -> "MomentSource":
        """The same source with unknown cells occupied (``True``) or free (the caster's
        :meth:`~gbptorch.raycast.RayCaster.with_unknown_cells`)."""
        if bool(occupied) == bool(self.caster.unknown_is_occupied):
            return self
        return self._like(self.caster.with_unknown_cells(bool(occupied)))

    def _like(self, caster: RayCaster) -> "MomentSource":  # pragma: no cover - overridden
        raise NotImplementedError

    def describe(self) -> dict:
        """What this source is, for records and reprs."""
        return {"moments": self.name, "sigma_x": [float(v) for v in self.sigma_x]}


class CastMoments(MomentSource):
    """``samples`` casts around each pose (module docstring).

    Args:
        caster: the map's caster.
        sigma_x: pose-noise std ``(m, m, rad)``.
        samples: ``S`` casts per pose.
        seed: seed of the fixed offsets.
        antithetic: use ``+e, -e`` pairs (the sample mean pose is exactly the pose).
        common_random_numbers: one set of offsets for every pose of a call (the moments are then
            a deterministic, smooth function of the pose; batched == looped).
    """

    name = "casts"

    def __init__(self, caster: RayCaster, sigma_x: Sequence[float], samples: int = 16, seed: int = 0,
                 antithetic: bool = True, common_random_numbers: bool = True) -> None:
        super().__init__(caster, sigma_x)
        self.samples = integer(samples, "samples (casts per pose)", low=1)
        self.seed = integer(seed, "seed", low=0, high=2**63 - 1)
        self.antithetic = bool(antithetic)
        self.common_random_numbers = bool(common_random_numbers)
        self._offsets: dict[Any, Tensor] = {}

    def _like(self, caster: RayCaster) -> "CastMoments":
        return CastMoments(caster, self.sigma_x, self.samples, self.seed, self.antithetic, self.common_random_numbers)

    def unit_offsets(self, n: int, kind: str = "gaussian", generator: Optional[torch.Generator] = None,
                     num_poses: int = 1) -> Tensor:
        """Standard offsets ``(n, 3)`` (common) or ``(P, n, 3)``: ``N(0, I)`` (``kind="gaussian"``)
        or ``U(-1/2, 1/2)`` (``"uniform"``), antithetic when configured; fixed (seeded) without a
        ``generator``."""
        common = self.common_random_numbers
        key = (n, kind, common, None if common else num_poses)
        if generator is None and key in self._offsets:
            return self._offsets[key]
        gen = generator if generator is not None else torch.Generator().manual_seed(self.seed)
        lead = () if common else (num_poses,)
        half = n // 2 if self.antithetic else n
        shape = (*lead, half, 3)
        if kind == "gaussian":
            e = torch.randn(shape, generator=gen, device=gen.device, dtype=torch.float64)
        elif kind == "uniform":
            e = torch.rand(shape, generator=gen, device=gen.device, dtype=torch.float64) - 0.5
        else:
            raise ValueError(f"region must be 'uniform' or 'gaussian', got {kind!r}")
        if self.antithetic:
            parts = [e, -e]
            if n % 2:
                parts.insert(0, torch.zeros(*lead, 1, 3, dtype=torch.float64, device=e.device))
            e = torch.cat(parts, dim=-2)
        e = e.cpu()
        if generator is None:
            self._offsets[key] = e
        return e

    def sample_poses(self, poses: Tensor, generator: Optional[torch.Generator] = None,
                     samples: Optional[int] = None) -> Tensor:
        """``(P, 3) -> (P, S, 3)``: the poses ``x_s = x + sigma_x e_s``."""
        s = self.samples if samples is None else integer(samples, "samples", low=1)
        e = self.unit_offsets(s, "gaussian", generator, poses.shape[0])
        return _blur(poses, e * self.sigma_x)

    def moments(self, sensor_poses: Tensor, angles: Tensor,
                generator: Optional[torch.Generator] = None) -> tuple[Tensor, Tensor]:
        return cast_moments(self.caster, self.sample_poses(sensor_poses, generator), angles, self.range_max)

    def describe(self) -> dict:
        return dict(super().describe(), samples=self.samples, seed=self.seed)


class SigmaPointMoments(MomentSource):
    """The unscented transform of the pose noise: ``2 n`` casts per beam (module docstring).

    Example:
        >>> from gbptorch.maps.grid import OccupancyGrid
        >>> from gbptorch.raycast import make_caster
        >>> occ = torch.zeros(40, 40, dtype=torch.bool); occ[:, 30] = True  # a wall at x = 1.5 m
        >>> src = SigmaPointMoments(make_caster("exact", OccupancyGrid.from_occupancy(occ, 0.05), 5.0),
        ...                         (0.05, 0.05, 0.0))
        >>> mean, var = src.moments(torch.tensor([[0.55, 1.0, 0.0]]), torch.tensor([0.0]))
        >>> round(float(mean), 3), round(float(var.sqrt()), 3)  # the wall 0.95 m ahead, sd = sigma_x
        (0.95, 0.05)
    """

    name = "sigma_points"

    def _like(self, caster: RayCaster) -> "SigmaPointMoments":
        return SigmaPointMoments(caster, self.sigma_x)

    def points(self) -> tuple[Tensor, Tensor]:
        """``(offsets (2n, 3), weights (2n,))`` of the symmetric sigma-point set (one point, the
        pose itself, when ``sigma_x`` is zero)."""
        dims = [k for k in range(3) if float(self.sigma_x[k]) > 0]
        if not dims:
            return torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, dtype=torch.float64)
        n = len(dims)
        e = torch.zeros(2 * n, 3, dtype=torch.float64)
        for i, k in enumerate(dims):
            e[2 * i, k] = math.sqrt(n) * float(self.sigma_x[k])
            e[2 * i + 1, k] = -math.sqrt(n) * float(self.sigma_x[k])
        return e, torch.full((2 * n,), 1.0 / (2 * n), dtype=torch.float64)

    def moments(self, sensor_poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        e, w = self.points()
        return cast_moments(self.caster, _blur(sensor_poses, e), angles, self.range_max, weights=w)


class TableMoments(MomentSource):
    """Moments from a :class:`~gbptorch.raycast.moments.MomentTable` of the caster's map.

    Args:
        caster: the map's caster (the table casts with an exact marching caster of its map; its
            ``unknown_is_occupied`` is the caster's).
        sigma_x: pose-noise std ``(m, m, rad)``.
        table: keyword arguments of the table (``theta_bins``, ``cell_size``, ``region``,
            ``cache_dir``, ``max_bytes``, ...), or a built ``MomentTable`` for this map,
            ``sigma_x`` and max range.

    The table is built by :meth:`prepare` (filters call it before their first update; any first
    query does too), logged with its size and shown with a progress bar; poses in cells it does
    not cover get sigma-point moments (counted in ``table.fallback_poses`` and logged once).
    """

    name = "table"

    def __init__(self, caster: RayCaster, sigma_x: Sequence[float], table: Any = None) -> None:
        super().__init__(caster, sigma_x)
        self._table = None
        self._kwargs: dict[str, Any] = {}
        self._unknown = bool(caster.unknown_is_occupied)
        if table is None or isinstance(table, Mapping):
            self._kwargs = dict(table or {})
            allowed = set(inspect.signature(MomentTable).parameters) - {"grid", "sigma_x", "range_max"}
            unknown = set(self._kwargs) - allowed
            if unknown:
                raise ValueError(f"moments='table' options are MomentTable's arguments {sorted(allowed)}; got "
                                 f"{sorted(unknown)}")
            self._unknown = bool(self._kwargs.pop("unknown_is_occupied", self._unknown))
        elif all(hasattr(table, a) for a in ("sigma_x", "range_max", "grid", "moments")):
            self._unknown = bool(getattr(table, "unknown_is_occupied", False))
            self._check(table)
            self._table = table
        else:
            raise TypeError(f"table must be MomentTable keyword arguments or a MomentTable, got "
                            f"{type(table).__name__}")

    def _like(self, caster: RayCaster) -> "TableMoments":
        return TableMoments(caster, self.sigma_x, dict(self._kwargs))

    @property
    def unknown_is_occupied(self) -> bool:
        return self._unknown

    def with_unknown_cells(self, occupied: bool) -> "TableMoments":
        """The table of the same map with unknown cells occupied or free (the caster is only read
        for its map and max range: the table casts with its own exact caster)."""
        if bool(occupied) == self.unknown_is_occupied:
            return self
        return TableMoments(self.caster, self.sigma_x, dict(self._kwargs, unknown_is_occupied=bool(occupied)))
    def _check(self, table) -> None:
        sx = [float(v) for v in torch.as_tensor(table.sigma_x, dtype=torch.float64)]
        if any(abs(a - float(b)) > 1e-12 for a, b in zip(sx, self.sigma_x)):
            raise ValueError(f"the moment table was built for sigma_x {sx}, the model has "
                             f"{[float(v) for v in self.sigma_x]}")
        if abs(float(table.range_max) - self.range_max) > 1e-9:
            raise ValueError(f"the moment table was built for max range {table.range_max} m, the caster has "
                             f"{self.range_max} m")
        if table.grid is not self.caster.grid and table.grid.fingerprint() != self.caster.grid.fingerprint():
            raise ValueError("the moment table was built for another map than the caster's")
        if bool(getattr(table, "unknown_is_occupied", False)) != self.unknown_is_occupied:
            raise ValueError("the moment table and the caster treat unknown cells differently")

    @property
    def table(self):
        """The :class:`~gbptorch.raycast.moments.MomentTable` (built on first use)."""
        self.prepare()
        return self._table

    @property
    def built(self) -> bool:
        return self._table is not None

    def prepare(self) -> None:
        if self._table is None:
            from gbptorch.raycast.moments import MomentTable

            kw = dict(self._kwargs, unknown_is_occupied=self.unknown_is_occupied)
            kw.setdefault("progress", True)
            self._table = MomentTable(self.caster.grid, self.range_max, sigma_x=[float(v) for v in self.sigma_x], **kw)

    def moments(self, sensor_poses: Tensor, angles: Tensor) -> tuple[Tensor, Tensor]:
        # float64 in: the table's kernels compute in float64 and write the moments in the poses' dtype
        return self.table.moments(sensor_poses.to(torch.float64), angles.to(device=sensor_poses.device,
                                                                            dtype=torch.float64))

    def describe(self) -> dict:
        out = dict(super().describe(), table={k: (str(v) if not isinstance(v, (int, float, bool, type(None)))
                                                  else v) for k, v in self._kwargs.items()})
        if self._table is not None:
            out.update(table_rows=self._table.num_rows, table_megabytes=self._table.nbytes / 1e6,
                       table_cell_size=self._table.cell_size, table_theta_bins=self._table.theta_bins)
        return out


def make_moment_source(kind: Any, caster: RayCaster, sigma_x: Sequence[float],
                       options: Optional[Mapping[str, Any]] = None, seed: int = 0) -> MomentSource:
    """The moment source called ``kind`` (:data:`MOMENT_SOURCES`), or ``kind`` itself when it is
    one: ``"table"`` (``options`` are the table's keyword arguments), ``"sigma_points"``,
    ``"casts"`` (``options``: ``samples``, ``antithetic``, ``common_random_numbers``)."""
    if isinstance(kind, MomentSource):
        return kind
    opts = dict(options or {})
    if kind == "table":
        return TableMoments(caster, sigma_x, opts)
    if kind == "sigma_points":
        if opts:
            raise ValueError(f"moments='sigma_points' takes no options, got {sorted(opts)}")
        return SigmaPointMoments(caster, sigma_x)
    if kind == "casts":
        unknown = set(opts) - {"samples", "antithetic", "common_random_numbers"}
        if unknown:
            raise ValueError(f"moments='casts' options are samples, antithetic, common_random_numbers; got "
                             f"{sorted(unknown)}")
        return CastMoments(caster, sigma_x, seed=seed, **opts)
    if all(hasattr(kind, a) for a in ("sigma_x", "range_max", "grid", "moments")):  # a built MomentTable
        return TableMoments(caster, sigma_x, kind)
    if not isinstance(kind, str):
        raise TypeError(f"moments must be one of {MOMENT_SOURCES}, a MomentSource or a MomentTable, got "
                        f"{type(kind).__name__} {kind!r}")
    raise ValueError(f"moments must be one of {MOMENT_SOURCES}, a MomentSource or a MomentTable, got {kind!r}")
