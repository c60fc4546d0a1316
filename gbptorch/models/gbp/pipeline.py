r"""The steps of :class:`~gbptorch.models.gbp.model.GBPModel`'s scoring pipeline, as functions of
the model's parts.

* which beams are scored: :func:`scored_beams` (REP 117, the max-range readings kept or dropped)
  and :func:`split_beams` (the beams every pose scores, or a per-pose mask);
* chunks of poses: :func:`chunk_size` (the work arrays of one chunk stay below a byte budget),
  :func:`scan_rows` and :func:`chunked`;
* the score of moments: :func:`score_hypotheses` (the density with the outlier mixture of every
  hypothesis, mixed over the hypotheses, tempered), :func:`mix_predictives` (the hypotheses'
  predictives moment-matched into one).

The likelihoods from casts (regions, casts given) are in :mod:`~gbptorch.models.gbp.casts`.

Example:
    >>> import torch
    >>> split_beams(torch.tensor([True, False, True]))
    (tensor([0, 2]), None)
    >>> split_beams(torch.tensor([True, True]))
    (None, None)
    >>> chunk_size(31, 16, quadratic=False, max_work_bytes=1 << 20)
    26
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from gbptorch.models.gbp.density import GBPDensity
from gbptorch.models.gbp.robust import OutlierMixture, Tempering, mix_hypotheses
from gbptorch.scans import LaserScan

__all__ = ["scored_beams", "split_beams", "chunk_size", "scan_rows", "chunked", "score_hypotheses",
           "mix_predictives"]


# ---------------------------------------------------------------------- scored beams
def scored_beams(scan: LaserScan, drop_max_range: bool) -> Tensor:
    """``(..., B)`` bool: :attr:`LaserScan.valid`, minus the max-range readings when
    ``drop_max_range``."""
    valid = scan.valid
    if drop_max_range:
        valid = valid & ~scan.is_max
    return valid


def split_beams(valid: Tensor) -> tuple[Optional[Tensor], Optional[Tensor]]:
    """``(index, mask)`` of the scored beams ``valid (B,)`` or ``(P, B)``: the beams every pose
    scores (``None``: all), or a per-pose ``mask (P, B)`` when the scans' scored beams differ
    (``index`` then ``None``)."""
    if valid.dim() == 2 and not bool((valid == valid[:1]).all()):
        return None, valid
    v1 = valid if valid.dim() == 1 else valid[0]
    if bool(v1.all()):
        return None, None
    return torch.nonzero(v1).squeeze(1), None


# ---------------------------------------------------------------------- chunks of poses
def chunk_size(num_beams: int, casts: int, quadratic: bool, max_work_bytes: int) -> int:
    """Poses per chunk, so that the work arrays (``casts`` casts per pose and beam, and the
    ``B x B`` matrices of a ``quadratic`` solver) stay below ``max_work_bytes``."""
    per = 64 * max(1, casts) * num_beams + 256 * num_beams
    if quadratic:
        per += 32 * num_beams * num_beams
    return max(1, max_work_bytes // per)


def scan_rows(scan: LaserScan, start: int, size: int) -> LaserScan:
    """The rows ``start:start + size`` of per-pose scans (a shared scan as it is)."""
    if scan.ranges.dim() == 1:
        return scan
    return LaserScan(scan.ranges[start:start + size], scan.angles, scan.range_min, scan.range_max)


def chunked(scan: LaserScan, poses: Tensor, fn: Callable, chunk: int):
    """``fn(scan, poses)`` over chunks of ``chunk`` poses (and their rows of per-pose scans),
    the results (tensors, or tuples of tensors) concatenated along the poses."""
    p = poses.shape[0]
    if p <= chunk:
        return fn(scan, poses)
    parts = [fn(scan_rows(scan, i, chunk), poses[i:i + chunk]) for i in range(0, p, chunk)]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat([q[k] for q in parts]) for k in range(len(parts[0])))
    return torch.cat(parts)


# ---------------------------------------------------------------------- the score of moments
def score_hypotheses(density: GBPDensity, outliers: OutlierMixture, tempering: Tempering, range_max: float,
                     scan: LaserScan, moments: list[tuple[Tensor, Tensor]], samples: int, index: Optional[Tensor],
                     mask: Optional[Tensor], return_responsibilities: bool = False, temper: bool = True):
    """Density (+ outliers) of each hypothesis' moments ``(P, B')`` at the scored beams
    ``index`` (or all beams with a per-pose ``mask``), mixed, tempered -> ``(P,)``; the casts
    are clamped at ``min(scan.range_max, range_max)`` (``range_max``: the caster's)."""
    dev = moments[0][0].device
    obs = scan.clean_ranges
    angles = scan.angles.to(dev)
    valid = mask if mask is not None else torch.ones(angles.shape[0], dtype=torch.bool, device=dev)
    if index is not None:
        obs, angles = obs[..., index], angles[index]
        valid = torch.ones(index.numel(), dtype=torch.bool, device=dev)
    top = min(float(scan.range_max), range_max)
    eps = outliers.probability
    log_u = outliers.log_density(scan.range_max)
    lls, resps = [], []
    for mean, var in moments:
        out = density.log_prob(obs, valid, mean, var, angles, samples, top, eps, log_u,
                               per_pose_mask=mask is not None, return_responsibilities=return_responsibilities)
        if return_responsibilities:
            lls.append(out[0])
            resps.append(out[1])
        else:
            lls.append(out)
    ll, resp, _ = mix_hypotheses(lls, resps if return_responsibilities else None)
    if temper:
        n = (mask.sum(-1) if mask is not None else torch.tensor(angles.shape[0], device=dev))
        ll = ll * tempering.power(n).to(device=dev, dtype=ll.dtype)
    return (ll, resp) if return_responsibilities else ll


def mix_predictives(preds: Sequence[tuple[Tensor, Tensor]], full_cov: bool) -> tuple[Tensor, Tensor]:
    """The hypotheses' predictives ``(mean (P, Q), var (P, Q) or cov (P, Q, Q))`` moment-matched
    into one (equal weights)."""
    mus = torch.stack([p[0] for p in preds])
    mu = mus.mean(0)
    if full_cov:
        d = mus - mu
        cov = torch.stack([p[1] for p in preds]).mean(0) + (d[..., :, None] * d[..., None, :]).mean(0)
    else:
        cov = torch.stack([p[1] for p in preds]).mean(0) + (mus - mu).square().mean(0)
    return mu, cov
