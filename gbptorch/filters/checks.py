"""Checks of what enters and leaves the filters: particle poses, and a measurement model's
log-likelihoods (a real ``(n,)`` tensor; NaN and ``+inf`` entries are invalid, get weight 0 in
the particle and the histogram filter, and are announced by a
:class:`NonFiniteLikelihoodWarning`).

Example:
    >>> import math, torch
    >>> check_log_likelihoods(torch.zeros(3), 3, "model.log_likelihood").shape
    torch.Size([3])
    >>> check_log_likelihoods(torch.zeros(2), 3, "model.log_likelihood")
    Traceback (most recent call last):
    ...
    ValueError: model.log_likelihood returned shape (2,), expected (3,)
    >>> _check_poses([[0.0, 1.0, math.nan]], "particles", torch.float32, "cpu")
    Traceback (most recent call last):
    ...
    ValueError: particles must be finite: 1 of 1 poses hold NaN or inf
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

__all__ = ["NonFiniteLikelihoodWarning", "DegenerateUpdateWarning", "DegenerateUpdates", "check_log_likelihoods",
           "warn_invalid_log_likelihoods"]


class NonFiniteLikelihoodWarning(RuntimeWarning):
    """A measurement model returned NaN or ``+inf`` log-likelihoods; the filters treat them as
    invalid (weight 0). ``warnings.simplefilter("error", NonFiniteLikelihoodWarning)`` makes it
    an error."""


class DegenerateUpdateWarning(RuntimeWarning):
    """A filter update that carried no information about the pose: every particle off the map,
    no beam of the scan scored, or all weights equal because nothing was scored. The filter runs
    on (odometry) regardless; its errors are then not a measure of the model."""


class DegenerateUpdates:
    """Counts a filter's degenerate updates by kind and warns (:class:`DegenerateUpdateWarning`)
    the first time each kind occurs in a run.

    Kinds: ``off_map`` (every pose outside the grid), ``no_beam_scored`` (no reading of the scan
    is valid: all NaN, ``-inf`` or below ``range_min``), ``flat_weights`` (at least two finite
    log-likelihoods, all equal, from a model that is not the uniform baseline: nothing in the
    scan told the poses apart). :attr:`counts` is written to the experiments' ``results.json``.

    Example:
        >>> import warnings, torch
        >>> d = DegenerateUpdates("ParticleFilter")
        >>> with warnings.catch_warnings(record=True) as w:
        ...     warnings.simplefilter("always")
        ...     d.check(torch.zeros(4), informative_model=True)
        ...     d.check(torch.zeros(4), informative_model=True)
        ['flat_weights']
        ['flat_weights']
        >>> d.counts["flat_weights"], len(w)
        (2, 1)
    """

    KINDS = ("off_map", "no_beam_scored", "flat_weights")

    def __init__(self, what: str) -> None:
        self.what = what
        self.counts = dict.fromkeys(self.KINDS, 0)

    def check(self, ll: Tensor, *, informative_model: bool, scan=None, inside: Tensor | None = None) -> list[str]:
        """The kinds that apply to one update (``ll (n,)`` the log-likelihoods, ``scan`` a
        :class:`~gbptorch.scans.LaserScan` or ``None``, ``inside (n,)`` bool: poses on the map),
        counted and, the first time, warned about."""
        kinds = []
        if inside is not None and inside.numel() and not bool(inside.any()):
            kinds.append("off_map")
        valid = getattr(scan, "valid", None)
        if isinstance(valid, Tensor) and valid.numel() and not bool(valid.any()):
            kinds.append("no_beam_scored")
        finite = ll[torch.isfinite(ll)]
        if informative_model and finite.numel() >= 2:
            spread = float(finite.max() - finite.min())
            if spread <= 1e-12 * max(1.0, float(finite.abs().max())):
                kinds.append("flat_weights")
        for kind in kinds:
            self.counts[kind] += 1
            if self.counts[kind] == 1:
                warnings.warn(f"{self.what} update: {_DEGENERATE_TEXT[kind]}; the filter follows the motion model "
                              f"alone (warned once per run; counted in degenerate_updates)", DegenerateUpdateWarning,
                              stacklevel=3)
        return kinds


_DEGENERATE_TEXT = {
    "off_map": "every particle is off the map",
    "no_beam_scored": "no beam of the scan was scored (every reading NaN, -inf or below range_min)",
    "flat_weights": "all weights are equal: nothing in the scan told the poses apart (no beam scored, "
                    "every reading a max-range reading, or every pose off the map)",
}


def check_log_likelihoods(value, n: int, what: str) -> Tensor:
    """A measurement model's output: a real tensor of shape ``(n,)`` (one log-likelihood per
    pose), else ``TypeError`` / ``ValueError`` naming ``what`` and the shape."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{what} must return a tensor of shape ({n},), got {type(value).__name__}")
    if value.dtype == torch.bool or value.is_complex():
        raise TypeError(f"{what} must return real log-likelihoods, got dtype {value.dtype}")
    if value.shape != (n,):
        raise ValueError(f"{what} returned shape {tuple(value.shape)}, expected ({n},)")
    return value


def warn_invalid_log_likelihoods(ll: Tensor, what: str = "poses") -> None:
    """Warn (:class:`NonFiniteLikelihoodWarning`) when ``ll`` holds NaN or ``+inf`` entries,
    naming their counts; they get weight 0 in both filters."""
    n_pos = int(torch.isposinf(ll).sum())
    n_nan = int(torch.isnan(ll).sum())
    if n_pos or n_nan:
        parts = [f"{n_pos} +inf"] if n_pos else []
        parts += [f"{n_nan} NaN"] if n_nan else []
        warnings.warn(f"the measurement model returned {' and '.join(parts)} log-likelihoods for {ll.numel()} "
                      f"{what}; they are invalid and get weight 0", NonFiniteLikelihoodWarning, stacklevel=3)


def _check_poses(value, name: str, dtype: torch.dtype, device) -> Tensor:
    """``value`` as finite poses ``(P >= 1, 3)`` of ``dtype`` on ``device``, else ``ValueError``."""
    try:
        t = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name} must be poses (P, 3), got {type(value).__name__}: {e}") from None
    if t.dim() != 2 or t.shape[-1] != 3 or t.shape[0] < 1:
        raise ValueError(f"{name} must be (P >= 1, 3), got {tuple(t.shape)}")
    if t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name} must be real poses, got dtype {t.dtype}")
    t = t.to(device=device, dtype=dtype)
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        raise ValueError(f"{name} must be finite: {int(bad.any(-1).sum())} of {t.shape[0]} poses hold NaN or inf")
    return t
