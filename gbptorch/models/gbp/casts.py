r"""The likelihoods of :class:`~gbptorch.models.gbp.model.GBPModel` whose local GBP is built from
casts rather than from the model's moment source.

* :func:`region_log_likelihood`: the paper's ``p(z | X)`` for a region ``X`` around each pose,
  from the casts of poses drawn in it (:func:`check_extent`, :func:`region_poses`,
  :func:`score_region`; ``sigma_x`` is not used);
* :func:`log_likelihood_from_casts`: from replicate casts given (their sample moments,
  :func:`sample_moments`, after :func:`check_finite_casts`).

Both score the moments through the model's pipeline (:mod:`~gbptorch.models.gbp.pipeline`):
the density with the outlier mixture, the hypotheses' mixture, the tempering.

Example:
    >>> import torch
    >>> poses = torch.tensor([[1.0, 2.0, 3.0]])
    >>> offsets = torch.tensor([[[1.0, -1.0, 1.0]]])
    >>> region_poses(poses, offsets, check_extent(0.5, poses))  # a scalar extent covers x and y
    tensor([[[1.5000, 1.5000, 3.0000]]])
    >>> mean, var = sample_moments(torch.tensor([[[1.0], [3.0], [9.0]]]), top=5.0)
    >>> mean, var
    (tensor([[3.]], dtype=torch.float64), tensor([[4.]], dtype=torch.float64))
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.gp.batched import NotPositiveDefiniteError
from gbptorch.models.base import Extent
from gbptorch.models.gbp.moments import cast_moments
from gbptorch.scans import LaserScan
from gbptorch.validation import integer, tensor

__all__ = ["region_log_likelihood", "score_region", "log_likelihood_from_casts", "check_extent", "region_poses",
           "check_finite_casts", "sample_moments"]


# ---------------------------------------------------------------------- regions
def check_extent(extent: Extent, poses: Tensor) -> Tensor:
    """A region's extent as ``(3,)`` or ``(P, 3)`` in the poses' dtype and device (a scalar
    covers x and y)."""
    ext = tensor(extent, "extent", dtype=poses.dtype, device=poses.device)
    if ext.dim() == 0:
        ext = torch.stack([ext, ext, torch.zeros_like(ext)])
    if ext.shape[-1] != 3:
        raise ValueError(f"extent must be a scalar or (3,) / (P, 3), got {tuple(ext.shape)}")
    return ext


def region_poses(poses: Tensor, unit_offsets: Tensor, extent: Tensor) -> Tensor:
    """``(P, S, 3)``: ``poses (P, 3)`` moved by ``unit_offsets (P, S, 3)`` scaled by ``extent``
    (``(3,)`` or one row per pose), the headings wrapped."""
    e_x = extent[:, None, :] if extent.dim() == 2 else extent
    if extent.dim() == 2 and poses.shape[0] != extent.shape[0]:
        raise ValueError(f"extent (P, 3) must have one row per pose, got {tuple(extent.shape)}")
    xs = poses[:, None, :] + unit_offsets * e_x
    return torch.cat([xs[..., :2], wrap_angle(xs[..., 2:])], dim=-1)


def region_log_likelihood(model: Any, scan: LaserScan, poses: Tensor, extent: Extent, samples: int = 32,
                          generator: Optional[torch.Generator] = None, region: str = "uniform") -> Tensor:
    """:meth:`GBPModel.region_log_likelihood <gbptorch.models.gbp.model.GBPModel.region_log_likelihood>`
    of ``model``: ``(P,)`` in the poses' dtype, the poses chunked unless the extent has one row
    per pose."""
    model.check_inputs(scan, poses)
    if region not in ("uniform", "gaussian"):
        raise ValueError(f"region must be 'uniform' or 'gaussian', got {region!r}")
    samples = integer(samples, "samples", low=1)
    ext = check_extent(extent, poses)

    def one(s: LaserScan, x: Tensor) -> Tensor:
        e = model.region_source.unit_offsets(samples, region, generator, x.shape[0]).to(x)
        return model._score_region(s, region_poses(x, e, ext))

    if ext.dim() == 2:
        return one(scan, poses).to(poses.dtype)
    return model._chunked(scan, poses, one, samples).to(poses.dtype)


def score_region(model: Any, scan: LaserScan, poses: Tensor) -> Tensor:
    """``(P,)`` (the model dtype): the scan under the local GBP of the casts of the robot poses
    ``(P, S, 3)`` drawn in each region, for every hypothesis' caster."""
    p, s, _ = poses.shape
    index, mask = model._split(scan)
    if index is not None and index.numel() == 0:
        return torch.zeros(p, dtype=model.dtype, device=poses.device)
    angles = scan.angles if index is None else scan.angles[index]
    sensor = model.sensor_poses(poses.reshape(p * s, 3)).reshape(p, s, 3)
    moments = [cast_moments(c, sensor, angles, c.range_max) for c in model.hypothesis_casters()]
    return model._score(scan, moments, s, index, mask)


# ---------------------------------------------------------------------- casts given
def check_finite_casts(ranges: Tensor) -> None:
    """Raise :class:`~gbptorch.gp.batched.NotPositiveDefiniteError` naming the first pose of
    replicate casts ``ranges (P, S, B)`` with a NaN or Inf."""
    bad = ~torch.isfinite(ranges)
    if bool(bad.any()):
        i = int(bad.reshape(ranges.shape[0], -1).any(-1).nonzero()[0, 0])
        raise NotPositiveDefiniteError(f"GBPModel: non-finite casts for pose index {i} (a caster returned NaN "
                                       f"or Inf): the local GBP is undefined")


def sample_moments(ranges: Tensor, top: float) -> tuple[Tensor, Tensor]:
    """The sample mean and variance ``(P, B)`` (float64; variance 0 for one cast) of replicate
    casts ``ranges (P, S, B)`` clamped at ``top``."""
    rr = ranges.to(torch.float64).clamp(max=top)
    mean = rr.mean(1)
    var = rr.var(1, correction=1) if rr.shape[1] > 1 else torch.zeros_like(mean)
    return mean, var


def log_likelihood_from_casts(model: Any, scan: LaserScan, ranges: Tensor, tempered: bool = True) -> Tensor:
    """:meth:`GBPModel.log_likelihood_from_casts
    <gbptorch.models.gbp.model.GBPModel.log_likelihood_from_casts>` of ``model``: ``(P,)`` in
    the model dtype, the casts clamped at ``min(scan.range_max, caster.range_max)``."""
    ranges = torch.as_tensor(ranges)
    if ranges.dim() != 3 or ranges.shape[-1] != scan.num_beams:
        raise ValueError(f"casts must be (P, S, B) at the scan's {scan.num_beams} beams, got {tuple(ranges.shape)}")
    check_finite_casts(ranges)

    def one(s: LaserScan, r: Tensor) -> Tensor:
        index, mask = model._split(s)
        if index is not None and index.numel() == 0:
            return torch.zeros(r.shape[0], dtype=model.dtype, device=r.device)
        rr = r if index is None else r[..., index]
        mean, var = sample_moments(rr, min(float(s.range_max), model.caster.range_max))
        return model._score(s, [(mean, var)], rr.shape[1], index, mask, temper=tempered)

    return model._chunked(scan, ranges, one, ranges.shape[1])
