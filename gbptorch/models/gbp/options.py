"""The options of :class:`~gbptorch.models.gbp.model.GBPModel`: their defaults, their allowed
values and the checks of the constructor's arguments.

Example:
    >>> UNKNOWN_CELLS
    ('caster', 'free', 'occupied', 'mixture')
    >>> sorted(default_hyperparameters()) == sorted(DEFAULTS)
    True
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Union

from gbptorch.models.gbp.density import SOLVERS
from gbptorch.models.gbp.hyper import DEFAULTS, GBPHyperparameters
from gbptorch.raycast.base import RayCaster

__all__ = ["DEFAULT_SIGMA_X", "UNKNOWN_CELLS", "MAX_RANGE_READINGS", "MAX_WORK_BYTES", "check_options",
           "make_hyperparameters", "default_hyperparameters"]

#: the pose noise behind each local model (m, m, rad)
DEFAULT_SIGMA_X = (0.05, 0.05, 0.01)
UNKNOWN_CELLS = ("caster", "free", "occupied", "mixture")
MAX_RANGE_READINGS = ("score", "drop")
#: work arrays of one chunk of poses stay below this many bytes
MAX_WORK_BYTES = 1 << 29


def check_options(caster: RayCaster, unknown_cells: str, max_range_readings: str, solver: str,
                  moment_options: Optional[Mapping[str, Any]]) -> None:
    """Raise ``TypeError`` / ``ValueError`` naming the first argument of a
    :class:`~gbptorch.models.gbp.model.GBPModel` that is not one of its allowed values."""
    if not isinstance(caster, RayCaster):
        raise TypeError(f"caster must be a RayCaster, got {type(caster).__name__}")
    if unknown_cells not in UNKNOWN_CELLS:
        raise ValueError(f"unknown_cells must be one of {UNKNOWN_CELLS}, got {unknown_cells!r}")
    if max_range_readings not in MAX_RANGE_READINGS:
        raise ValueError(f"max_range_readings must be one of {MAX_RANGE_READINGS}, got {max_range_readings!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if moment_options is not None and not isinstance(moment_options, Mapping):
        raise TypeError(f"moment_options must be a mapping of the moment source's arguments, got "
                        f"{type(moment_options).__name__}")


def make_hyperparameters(hyperparameters: Union[GBPHyperparameters, Mapping[str, Any], None],
                         range_max: float, resolution: float = 0.0) -> GBPHyperparameters:
    """A :class:`~gbptorch.models.gbp.hyper.GBPHyperparameters` as it is, or built for
    ``range_max`` from a mapping of its arguments (``None``: the defaults). Unless the mapping
    sets it, the variance floor is ``max(1e-4, resolution^2)`` m^2 for a map of ``resolution`` m:
    a cast cannot place a wall better than the cell it stops in, and a floor below that makes the
    model sharper than the map (a basin of a few centimetres that a particle cloud lagging behind
    the odometry misses: docs/real_data.md)."""
    if isinstance(hyperparameters, GBPHyperparameters):
        return hyperparameters
    if hyperparameters is None or isinstance(hyperparameters, Mapping):
        values = dict(hyperparameters or {})
        values.setdefault("variance_floor", max(DEFAULTS["variance_floor"], float(resolution) ** 2))
        return GBPHyperparameters(range_max, **values)
    raise TypeError(f"hyperparameters must be a GBPHyperparameters, a mapping or None, got "
                    f"{type(hyperparameters).__name__}")


def default_hyperparameters() -> dict[str, float]:
    """The default values of :class:`~gbptorch.models.gbp.hyper.GBPHyperparameters`."""
    return dict(DEFAULTS)
