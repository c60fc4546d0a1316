r"""Learning the global hyper-parameters of a :class:`~gbptorch.models.gbp.GBPModel`.

Training data: ``N`` poses (random free poses of the map, or the poses of real scans), and
around each ``S`` poses ``x_s ~ N(x, diag(sigma_x^2))`` ray-cast at the beam angles ->
``R (N, S, B)``, exactly the data a local GBP sees at run time. The ``N`` local models are
independent GPs that *share* the hyper-parameters: a batch ``(N,)`` GPyTorch ``ExactGP`` whose
kernel has no batch shape. The replicates are reduced exactly (means with noise ``v / S``;
:func:`gbptorch.gp.batched.replicate_log_likelihood_correction` adds the term that makes the
objective the full ``S x B`` data's marginal likelihood, which matters only for the noise).

Scheme, the "most likely heteroscedastic GP" (Kersting, Plagemann, Pfaff, Burgard, ICML 2007)
in replicate form, alternating:

1. homoscedastic range GP (Matérn 5/2, ``l``, ``sigma_f^2``, one noise ``c``), constant mean per
   pose = the replicate mean averaged over the beams (as at run time), by maximising the
   full-data marginal likelihood;
2. empirical log-noise at each angle: ``z = log(mean_s (R_s - mu)^2 + sigma^2 + floor)`` with
   the latent posterior mean ``mu`` and variance ``sigma^2`` of step 1/4 (the closed form of the
   paper's sampling estimate, averaged over the replicates);
3. noise GP (SE kernel, constant mean ``m_g``, outputscale, lengthscale, noise ``s_g^2``) on ``z``
   by marginal likelihood; ``v = exp(m_g + W (z - m_g))`` (its posterior mean, the run-time smoother);
4. range GP refit with the noise fixed to ``v`` (``l``, ``sigma_f^2``); repeat 2-4 until the
   full-data marginal likelihood stops improving (relative ``tol``) or ``iterations`` are done.

``noise_targets="replicate"`` uses the run-time targets ``z = log(var_s R + floor)`` in step 2
instead (then the scheme converges after one round).

With real ``scans`` at known ``poses``, the replicates are simulated at those poses and, with
``refine=True``, the fitted hyper-parameters (except ``sigma_x`` and the floor) are refined by
maximising the model's own predictive log-likelihood of the real scans,
``sum_n log p(z_n | x_n)`` — the quantity a filter uses — by L-BFGS on log-parameters through
the batched path.

Example:
    >>> import os, tempfile, torch
    >>> from gbptorch.gp.fit_gbp import fit_gbp
    >>> from gbptorch.maps import office
    >>> from gbptorch.models import GBPModel
    >>> from gbptorch.raycast import make_caster
    >>> from gbptorch.scans import beam_angles
    >>> grid = office()
    >>> caster = make_caster("marching", grid, 10.0)
    >>> angles = beam_angles(31)
    >>> model = fit_gbp(grid, caster, angles, num_poses=10, samples=16,
    ...                 generator=torch.Generator().manual_seed(0))
    >>> 0 < model.range_lengthscale.item() < 1  # radians
    True
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     model.save(os.path.join(folder, "office_gbp.pt"))
    ...     reloaded = GBPModel.load(os.path.join(folder, "office_gbp.pt"), caster)
    >>> torch.equal(reloaded.range_lengthscale, model.range_lengthscale)
    True
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Optional, Sequence

import gpytorch
import torch
from torch import Tensor

from gbptorch.gp.batched import (
    angular_distance,
    masked_gaussian_log_prob,
    matern52,
    noise_smoother,
    reduced_posterior,
    replicate_log_likelihood_correction,
    replicate_moments,
    smooth_log_noise,
)
from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan

if TYPE_CHECKING:  # the model lives a layer up (models/); imported lazily, so gp/ never cycles
    from gbptorch.models.gbp import GBPModel

DEFAULT_SIGMA_X = (0.05, 0.05, 0.02)  # == gbptorch.models.gbp.DEFAULT_SIGMA_X

__all__ = ["fit_gbp", "simulate_replicates"]


class _SharedBatchGP(gpytorch.models.ExactGP):
    """Batch ``(N,)`` ExactGP whose mean and kernel have no batch shape (shared hyper-parameters)."""

    def __init__(self, x: Tensor, y: Tensor, likelihood, mean, kernel) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = mean
        self.covar_module = kernel

    def forward(self, x: Tensor):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def simulate_replicates(
    caster: RayCaster,
    poses: Tensor,
    angles: Tensor,
    samples: int,
    sigma_x: Sequence[float],
    generator: Optional[torch.Generator] = None,
    range_max: Optional[float] = None,
    sensor_offset: Optional[Sequence[float]] = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """``R (N, S, B)``: ``samples`` casts around each pose ``(N, 3)`` with independent Gaussian
    offsets of std ``sigma_x`` (the fit uses fresh, independent draws per pose)."""
    from gbptorch.models.gbp import GBPModel

    model = GBPModel(caster, sigma_x=sigma_x, samples=samples, dtype=dtype, antithetic=False,
                     common_random_numbers=False, sensor_offset=sensor_offset)
    xs = model.sample_poses(poses, generator=generator)
    return model.cast_samples(xs, angles, range_max)


def _optimise(params, closure_loss, max_iter: int) -> None:
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-7, tolerance_change=1e-10)

    def closure():
        opt.zero_grad()
        loss = closure_loss()
        if not torch.isfinite(loss):
            raise FloatingPointError("non-finite loss")
        loss.backward()
        return loss

    with gpytorch.settings.fast_computations(False, False, False), gpytorch.settings.max_cholesky_size(100000):
        opt.step(closure)


def _latent_posterior(k: Tensor, rbar: Tensor, noise: Tensor, samples: int, m: Tensor) -> tuple[Tensor, Tensor]:
    """Latent posterior mean and variance of f at the training angles (reduced data)."""
    mu, cov = reduced_posterior(k, rbar, noise, samples, m, name="fit_gbp")
    # predictive = latent + noise at the training angles
    return mu, cov.diagonal(dim1=-2, dim2=-1) - noise


def fit_gbp(
    grid: Optional[OccupancyGrid],
    caster: RayCaster,
    angles: Tensor,
    num_poses: int = 20,
    samples: int = 16,
    sigma_x: Sequence[float] = DEFAULT_SIGMA_X,
    generator: Optional[torch.Generator] = None,
    scans: Optional[LaserScan] = None,
    poses: Optional[Tensor] = None,
    clearance: float = 0.3,
    iterations: int = 4,
    tol: float = 1e-4,
    max_iter: int = 60,
    noise_targets: str = "mlhgp",
    refine: bool = True,
    variance_floor: float = 1e-4,
    distance: str = "chordal",
    range_max: Optional[float] = None,
    dtype: torch.dtype = torch.float64,
    sensor_offset: Optional[Sequence[float]] = None,
    history: Optional[list] = None,
    **model_kwargs: Any,
) -> GBPModel:
    """Fit a :class:`GBPModel` for a map (see module docstring for the scheme).

    Args:
        grid: the map to draw ``num_poses`` random free poses from (unused if ``poses`` given).
        caster: the map's ray caster (also the returned model's caster).
        angles: ``(B,)`` beam angles (radians; the scans' angles when ``scans`` is given).
        num_poses: ``N`` random free poses (keep 10-30 on 2 CPU cores).
        samples: ``S`` casts per pose (also the returned model's ``samples``).
        sigma_x: pose-sample std ``(m, m, rad)`` (also the model's).
        generator: randomness of the poses and offsets.
        scans: optional real scans ``(N, B)`` at ``poses``; with ``refine`` the hyper-parameters
            are refined on them.
        poses: ``(N, 3)`` training poses (default: random free poses of ``grid``).
        clearance: distance of random poses from obstacles (m).
        iterations: maximum alternations of the heteroscedastic scheme.
        tol: stop when the full-data marginal log-likelihood per point improves less than this.
        max_iter: L-BFGS iterations per GP fit.
        noise_targets: ``"mlhgp"`` (closed-form most-likely-heteroscedastic targets) or
            ``"replicate"`` (the run-time empirical log-variances).
        variance_floor, distance, dtype, sensor_offset, model_kwargs: passed to the model.
        range_max: clamp of the casts (default: the scans' or the caster's max range).
        history: if a list, one dict per step (objective, hyper-parameters) is appended.

    Returns:
        The fitted :class:`GBPModel` (in ``eval`` mode, buffers in float64).
    """
    from gbptorch.models.gbp import GBPModel

    if noise_targets not in ("mlhgp", "replicate"):
        raise ValueError(f"noise_targets must be 'mlhgp' or 'replicate', got {noise_targets!r}")
    if scans is not None:
        if poses is None:
            raise ValueError("fit_gbp: real scans need their poses (poses=(N, 3))")
        if scans.ranges.dim() != 2 or scans.ranges.shape[0] != poses.shape[0]:
            raise ValueError(f"fit_gbp: scans.ranges must be (N, B) with one scan per pose, got "
                             f"{tuple(scans.ranges.shape)} for poses {tuple(poses.shape)}")
        angles = scans.angles
        if range_max is None:
            range_max = scans.range_max
    if poses is None:
        if grid is None:
            raise ValueError("fit_gbp: need a grid to sample training poses from, or poses=")
        poses = grid.sample_free_poses(num_poses, generator=generator, clearance=clearance)
    if poses.dim() != 2 or poses.shape[-1] != 3:
        raise ValueError(f"fit_gbp: poses must be (N, 3), got {tuple(poses.shape)}")
    if angles.dim() != 1 or angles.numel() < 2:
        raise ValueError(f"fit_gbp: angles must be (B,) with B >= 2, got {tuple(angles.shape)}")
    s = int(samples)
    if s < 2:
        raise ValueError("fit_gbp: need samples >= 2 to estimate replicate variances")

    ranges = simulate_replicates(caster, poses, angles, s, sigma_x, generator, range_max, sensor_offset, dtype)
    n, _, b = ranges.shape
    floor = torch.tensor(float(variance_floor), dtype=dtype, device=ranges.device)
    a = angles.to(dtype)
    x = a[None, :, None].expand(n, b, 1)
    rbar, z_rep = replicate_moments(ranges, floor)
    m = rbar.mean(-1)
    y = rbar - m[:, None]
    npts = n * s * b

    # ---------------------------------------------------------------- 1. homoscedastic range GP
    kernel = gpytorch.kernels.ScaleKernel(AngularMaternKernel(nu=2.5, distance=distance)).to(dtype)
    kernel.base_kernel.lengthscale = 0.1
    kernel.outputscale = float(y.var().clamp_min(1e-3))
    hom = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=gpytorch.constraints.GreaterThan(1e-10)).to(dtype)
    hom.noise = float(ranges.var(dim=1).mean().clamp_min(1e-6)) / s  # reduced noise c / S
    gp = _SharedBatchGP(x, y, hom, gpytorch.means.ZeroMean(), kernel).to(dtype)
    gp.train()

    def hom_loss():
        c = hom.noise.reshape(()) * s
        ll = hom(gp(x)).log_prob(y).sum() + replicate_log_likelihood_correction(ranges, c.expand(n, b)).sum()
        return -ll / npts

    _optimise(list(gp.parameters()), hom_loss, max_iter)
    with torch.no_grad():
        objective = -float(hom_loss())
    if history is not None:
        history.append(dict(step="homoscedastic", objective=objective,
                            lengthscale=kernel.base_kernel.lengthscale.item(),
                            outputscale=kernel.outputscale.item(), noise=hom.noise.item() * s))
    noise_v = (hom.noise.detach().reshape(()) * s).expand(n, b)

    # noise GP modules (persist across alternations: warm starts)
    nk = gpytorch.kernels.ScaleKernel(AngularRBFKernel(distance=distance)).to(dtype)
    nk.base_kernel.lengthscale = 0.3
    nmean = gpytorch.means.ConstantMean().to(dtype)
    nlik = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=gpytorch.constraints.GreaterThan(1e-6)).to(dtype)
    best = None
    for it in range(max(1, int(iterations))):
        # ------------------------------------------------------------ 2. empirical log-noise
        with torch.no_grad():
            k = _range_k(a, kernel, distance)
            if noise_targets == "mlhgp":
                mu_f, var_f = _latent_posterior(k, rbar, noise_v, s, m)
                msq = (ranges - mu_f[:, None, :]).square().mean(1)
                z = torch.log(msq + var_f.clamp_min(0) + floor)
            else:
                z = z_rep
        # ------------------------------------------------------------ 3. noise GP
        if it == 0:
            nmean.constant = float(z.mean())
            nk.outputscale = float(z.var().clamp_min(1e-2))
            nlik.noise = float(z.var().clamp_min(1e-2)) / 2
        ngp = _SharedBatchGP(x, z, nlik, nmean, nk).to(dtype)
        ngp.train()
        _optimise(list(ngp.parameters()), lambda: -nlik(ngp(x)).log_prob(z).sum() / (n * b), max_iter)
        with torch.no_grad():
            w = noise_smoother(a, nk.base_kernel.lengthscale.reshape(()), nk.outputscale.reshape(()),
                               nlik.noise.reshape(()), distance=distance)
            v = torch.exp(smooth_log_noise(z, w, nmean.constant.reshape(())))
        # ------------------------------------------------------------ 4. range GP, noise fixed
        het = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v / s).to(dtype)
        rgp = _SharedBatchGP(x, y, het, gpytorch.means.ZeroMean(), kernel).to(dtype)
        rgp.train()
        corr = replicate_log_likelihood_correction(ranges, v).sum()

        def het_loss():
            return -(het(rgp(x)).log_prob(y).sum() + corr) / npts

        _optimise(list(kernel.parameters()), het_loss, max_iter)
        with torch.no_grad():
            obj = -float(het_loss())
        state = dict(range_lengthscale=kernel.base_kernel.lengthscale.item(),
                     range_outputscale=kernel.outputscale.item(), noise_mean=nmean.constant.item(),
                     noise_lengthscale=nk.base_kernel.lengthscale.item(),
                     noise_outputscale=nk.outputscale.item(), noise_noise=nlik.noise.item())
        if history is not None:
            history.append(dict(step=f"heteroscedastic {it + 1}", objective=obj, **state))
        improved = best is None or obj > best[0] + tol * max(1.0, abs(best[0]))
        if best is None or obj > best[0]:
            best = (obj, state)
        noise_v = v
        if not improved:
            break

    model = GBPModel(caster, variance_floor=variance_floor, sigma_x=sigma_x, samples=s, distance=distance,
                     dtype=dtype, sensor_offset=sensor_offset, **best[1], **model_kwargs)
    if scans is not None and refine:
        _refine_on_scans(model, scans, poses, history, max_iter)
    return model.eval()


def _range_k(a: Tensor, kernel, distance: str) -> Tensor:
    return matern52(angular_distance(a, a, distance), kernel.base_kernel.lengthscale.reshape(()),
                    kernel.outputscale.reshape(()))


def _refine_on_scans(model: GBPModel, scans: LaserScan, poses: Tensor, history, max_iter: int) -> None:
    """Maximise ``sum_n log p(z_n | x_n)`` over the log hyper-parameters (casts fixed). The casts
    use the model's own (seeded, common) pose offsets: the ones it scores with at run time."""
    names = ["range_lengthscale", "range_outputscale", "noise_lengthscale", "noise_outputscale", "noise_noise"]
    dtype = model.dtype
    with torch.no_grad():
        xs = model.sample_poses(poses)
        ranges = model.cast_samples(xs, scans.angles, scans.range_max)
    obs = scans.clean_ranges.to(dtype)
    valid = scans.valid
    a = scans.angles.to(dtype)
    s = ranges.shape[1]
    floor = model.variance_floor.to(dtype)
    rbar, z = replicate_moments(ranges, floor)
    m = rbar.mean(-1)
    logs = {k: torch.log(getattr(model, k).to(dtype)).clone().requires_grad_(True) for k in names}
    mean_g = model.noise_mean.to(dtype).clone().requires_grad_(True)
    dist = model.distance

    def loss():
        hp = {k: torch.exp(v) for k, v in logs.items()}
        k = matern52(angular_distance(a, a, dist), hp["range_lengthscale"], hp["range_outputscale"])
        w = noise_smoother(a, hp["noise_lengthscale"], hp["noise_outputscale"], hp["noise_noise"], distance=dist)
        v = torch.exp(smooth_log_noise(z, w, mean_g))
        mu, cov = reduced_posterior(k, rbar, v, s, m, name="fit_gbp refine")
        return -masked_gaussian_log_prob(obs, mu, cov, valid, name="fit_gbp refine").sum() / valid.sum()

    before = float(loss().detach())
    params = list(logs.values()) + [mean_g]
    try:
        _optimise(params, loss, max_iter)
    except (FloatingPointError, RuntimeError):  # keep the simulated fit if refinement breaks down
        return
    after = float(loss().detach())
    if not after < before:
        return
    with torch.no_grad():
        model.set_hyperparameters(noise_mean=float(mean_g), **{k: float(torch.exp(v)) for k, v in logs.items()})
    if history is not None:
        history.append(dict(step="refine on scans", objective=-after, objective_before=-before,
                            **model.hyperparameters()))

