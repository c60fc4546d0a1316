r"""The density of a scan under a local GBP, from the range moments: state space, dense, GPyTorch.

Given, per pose and beam, the moments of the cast range (``mean``, ``var``, from a
:mod:`~gbptorch.models.gbp.moments` source), the replicate count ``S`` and the
hyper-parameters (:class:`~gbptorch.models.gbp.hyper.GBPHyperparameters`), the local GBP is
(design §4.5)

.. math::

    \bar r = \min(\mathrm{mean} + b, r_{max}), \quad z = \log(\mathrm{var} + \text{floor}), \quad
    v = \exp(m_g + W (z - m_g)), \quad m = \overline{\bar r} \\
    A = K + \mathrm{diag}(v / S), \quad \mu^* = m + K A^{-1} (\bar r - m), \quad
    \Sigma^* = K - K A^{-1} K + \mathrm{diag}(v)

and a scan ``z_obs`` is scored by ``log N(z_obs; mu*, Sigma*)`` on its scored beams (the others
drop out: exactly the model of the scan without them), or, with an outlier mixture
(:class:`~gbptorch.models.gbp.robust.OutlierMixture`, ``eps > 0``), by the sequential mixture
``prod_i [(1 - eps) N(z_i; m_i, s_i) + eps u]`` in reverse angle order with moment-matched
updates (:func:`gbptorch.gp.state_space.gbp_robust_log_likelihood`).

Solvers (:func:`solver_for`), one scoring path each:

* ``"state_space"``: Kalman filtering over the beams, ``O(B)`` per pose
  (:mod:`gbptorch.gp.state_space`); exact for ``nu`` 3/2 or 5/2 with the arc length along the
  scan (``distance="unwrapped"``, or ``"arc"`` over at most 180 degrees, with a tolerance of
  ``1e-6`` rad for float32 angles);
* ``"dense"``: the ``B x B`` covariance form (:mod:`gbptorch.gp.batched`), ``O(B^3)``: the
  reference, and the solver for the chordal distance and ``nu = 1/2``;
* ``"gpytorch"``: a batch GPyTorch ``ExactGP`` on the reduced data (the slow reference the
  other two are tested against; no outlier term).

``"auto"`` takes the state-space solver wherever it is exact, else the dense one.
"""

from __future__ import annotations

import math
import warnings
from typing import Optional

import gpytorch
import torch
from torch import Tensor

from gbptorch._jit import sync_threads, use_numba
from gbptorch.gp.batched import (
    NotPositiveDefiniteError,
    masked_gaussian_log_prob,
    predict_reduced,
    reduced_posterior,
    sequential_outlier_log_prob,
)
from gbptorch.gp.state_space import (
    STATE_SPACE_NUS,
    MaternChain,
    gbp_log_likelihood,
    gbp_robust_log_likelihood,
    kalman_smoother,
    outlier_log_density_rows,
    state_space_exact,
)
from gbptorch.models.gbp.hyper import GBPHyperparameters

__all__ = ["SOLVERS", "solver_for", "GBPDensity"]

SOLVERS = ("auto", "state_space", "dense", "gpytorch")
_SPAN_TOLERANCE = 1e-6
_KEPT_BYTES = 64 << 20  # the largest work array kept between calls (a chunk of 40,000 poses x 200 beams)


def solver_for(solver: str, angles: Tensor, nu: float, distance: str) -> str:
    """The solver that scores beams at ``angles (B,)``: ``solver`` itself, or for ``"auto"`` the
    state-space solver where it is exact and the dense one elsewhere. A state-space request
    where it is not exact raises ``ValueError`` naming why."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if solver in ("dense", "gpytorch"):
        return solver
    a = angles.detach().to(torch.float64)
    if distance == "arc" and a.numel() > 1 and float(a.max() - a.min()) <= math.pi + _SPAN_TOLERANCE:
        exact = float(nu) in STATE_SPACE_NUS
    else:
        exact = state_space_exact(a, nu, distance)
    if solver == "state_space" and not exact:
        raise ValueError(
            f"solver='state_space' is exact only for nu in {STATE_SPACE_NUS} with distance='unwrapped' (or 'arc' "
            f"over at most 180 degrees); got nu={nu}, distance={distance!r} over "
            f"{math.degrees(float(a.max() - a.min())) if a.numel() > 1 else 0.0:.1f} degrees")
    return "state_space" if exact else "dense"


class GBPDensity:
    """``log p(z | local GBP)`` from range moments, for one set of hyper-parameters.

    Args:
        hyper: the hyper-parameter modules.
        solver: ``"auto"``, ``"state_space"``, ``"dense"`` or ``"gpytorch"`` (module docstring).
        dtype: dtype of the GP algebra (float64 default; float32 runs the torch paths).
    """

    def __init__(self, hyper: GBPHyperparameters, solver: str = "auto", dtype: torch.dtype = torch.float64) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.hyper = hyper
        self.solver = solver
        self.dtype = dtype
        self._work: dict[str, Tensor] = {}  # the one-pass path's (N, B) work arrays, reused across calls

    def _buffer(self, name: str, shape: tuple[int, int]) -> Tensor:
        """A float64 CPU work array ``(N, K)``: the first ``N`` rows of one kept while ``K`` stays
        and ``N`` fits (a fresh array of a few MB per call costs its page faults, more than the
        arithmetic on it); arrays above :data:`_KEPT_BYTES` are not kept. The work arrays make a
        ``GBPDensity`` unsafe to call from two threads at once."""
        buf = self._work.get(name)
        if buf is None or buf.shape[1] != shape[1] or buf.shape[0] < shape[0]:
            buf = torch.empty(shape, dtype=torch.float64)
            if buf.numel() * 8 <= _KEPT_BYTES:
                self._work[name] = buf
        return buf[:shape[0]]

    def solver_for(self, angles: Tensor) -> str:
        return solver_for(self.solver, angles, self.hyper.nu, self.hyper.distance)

    def local_model(self, mean: Tensor, var: Tensor, angles: Tensor, range_max: float,
                    mask: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor]:
        """``(rbar, v, m)``: the expected ranges ``(P, B)`` (offset, clamped at ``range_max``),
        the noise levels ``(P, B)`` and the constant prior means ``(P,)`` from the moments, on
        each pose's valid beams ``mask (P, B)`` (default all)."""
        dt = self.dtype
        hp = self.hyper.values(mean.device, dt)
        mean, var = mean.to(dt), var.to(dt)
        z = torch.log(var + hp["variance_floor"])
        rbar = (mean + hp["range_offset"]).clamp(max=float(range_max))
        rbar = torch.where(torch.isfinite(mean), rbar, torch.full_like(rbar, math.nan))  # no clamped infinity
        v = self.hyper.noise_levels(z, angles.to(mean.device), mask)
        if mask is None:
            m = rbar.mean(-1)
        else:
            n = mask.sum(-1).clamp_min(1).to(dt)
            m = torch.where(mask, rbar, torch.zeros_like(rbar)).sum(-1) / n
        return rbar, v, m

    def log_prob(self, obs: Tensor, valid: Tensor, mean: Tensor, var: Tensor, angles: Tensor, samples: int,
                 range_max: float, outlier_probability: float = 0.0, log_outlier_density: float = 0.0,
                 per_pose_mask: bool = False, return_responsibilities: bool = False):
        """``log p(obs | local GBP)`` ``(P,)`` (model dtype).

        Args:
            obs: ``(P, B)`` or ``(B,)`` readings (entries at unscored beams are ignored).
            valid: ``(P, B)`` or ``(B,)`` bool, the scored beams.
            mean, var: ``(P, B)`` range moments.
            angles: ``(B,)`` beam angles.
            samples: ``S``, the replicate count behind each mean (``v / S`` its noise).
            range_max: clamp of the expected ranges (m).
            outlier_probability, log_outlier_density: ``eps`` and ``log u`` of the outlier term.
            per_pose_mask: ``valid`` differs between poses (the GBP is built on each pose's beams).
            return_responsibilities: also return the ``(P, B)`` outlier responsibilities.
        """
        dev = mean.device
        dt = self.dtype
        obs = obs.to(device=dev, dtype=dt)
        valid = valid.to(dev)
        mask = valid if per_pose_mask else None
        solver = self.solver_for(angles)
        eps = float(outlier_probability)
        resp = None
        if solver == "state_space" and mask is None and self._fused(mean, var, obs, valid, log_outlier_density):
            ll, resp = self._fused_log_prob(obs, mean, var, angles.to(dev), samples, range_max, eps,
                                            log_outlier_density, return_responsibilities)
            return self._checked(ll, solver, resp, return_responsibilities)
        rbar, v, m = self.local_model(mean, var, angles, range_max, mask)
        if solver == "state_space":
            chain = self.hyper.chain(angles.to(dev), dt)
            backend = "torch" if self.hyper.training else "auto"
            if return_responsibilities:
                ll, resp = gbp_robust_log_likelihood(chain, rbar, v, obs, valid, m, samples, eps, log_outlier_density,
                                                     backend=backend, return_responsibilities=True)
            elif eps > 0:
                ll = gbp_robust_log_likelihood(chain, rbar, v, obs, valid, m, samples, eps, log_outlier_density,
                                               backend=backend)
            else:
                ll = gbp_log_likelihood(chain, rbar, v, obs, valid, m, samples, backend=backend)
        else:
            if solver == "gpytorch":
                if eps > 0 or per_pose_mask:
                    raise ValueError("solver='gpytorch' is the reference without an outlier term or per-pose masks")
                mu, cov = self.gpytorch_posterior(angles, rbar, v, samples, m)
            else:
                mu, cov = reduced_posterior(self.hyper.range_kernel_matrix(angles.to(dev), dtype=dt), rbar, v, samples,
                                            m, mask=mask, name="GBP")
            full_mask = valid.expand_as(rbar) if valid.dim() == 1 else valid
            if eps == 0.0 and not return_responsibilities:
                ll = masked_gaussian_log_prob(obs, mu, cov, full_mask, name="GBP")
            else:
                vv = torch.where(full_mask, v, torch.zeros_like(v))
                ll, resp = sequential_outlier_log_prob(obs, mu, cov, vv, full_mask, eps, log_outlier_density,
                                                       order=torch.argsort(angles), return_responsibilities=True)
        return self._checked(ll, solver, resp, return_responsibilities)

    @staticmethod
    def _checked(ll: Tensor, solver: str, resp: Optional[Tensor], return_responsibilities: bool):
        bad = ~torch.isfinite(ll)
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            raise NotPositiveDefiniteError(
                f"GBP: log-likelihood not finite for pose index {i} (solver {solver!r}; NaN or infinite moments, or "
                f"a predictive covariance that is not positive definite)")
        return (ll, resp) if return_responsibilities else ll

    def _fused(self, mean: Tensor, var: Tensor, obs: Tensor, valid: Tensor, log_outlier_density=0.0) -> bool:
        """The one-pass Numba kernel (:mod:`gbptorch.gp.local_gbp_kernels`) scores these inputs:
        evaluation mode, float64 CPU tensors without gradients, every beam scored."""
        extra = (log_outlier_density,) if isinstance(log_outlier_density, Tensor) else ()
        return (not self.hyper.training and self.dtype == torch.float64 and use_numba(mean, var, obs, *extra)
                and bool(valid.all()))

    def _fused_log_prob(self, obs: Tensor, mean: Tensor, var: Tensor, angles: Tensor, samples: int,
                        range_max: float, eps: float, log_outlier_density, return_responsibilities: bool):
        """:meth:`log_prob` through :func:`~gbptorch.gp.local_gbp_kernels.local_gbp_log_likelihood`
        (the same model as :meth:`local_model` followed by the state-space density)."""
        from gbptorch.gp.local_gbp_kernels import local_gbp_log_likelihood

        dt = self.dtype
        chain = self.hyper.chain(angles, dt)
        hp = self.hyper.values(angles.device, dt)
        n, b = mean.shape
        mean, var = mean.to(dt), var.to(dt)
        m_g = hp["noise_mean"]
        smoother = self.hyper.noise_smoother(angles, dt)
        d = torch.add(var, hp["variance_floor"], out=self._buffer("d", (n, b))).log_().sub_(m_g)
        wd = smoother.product(d, out=self._buffer("wd", (n, b)),
                              work=self._buffer("c", (n, smoother.rank or 0)))
        log_u = outlier_log_density_rows(chain, log_outlier_density, n, dt, angles.device)
        sync_threads()
        ll, resp = local_gbp_log_likelihood(
            chain, chain.sort(mean), chain.sort(wd), float(m_g), chain.sort(obs if obs.dim() == 2 else obs[None]),
            samples, float(hp["range_offset"]), float(range_max), eps, log_u, responsibilities=return_responsibilities)
        return ll, (chain.unsort(resp) if resp is not None else None)

    def posterior(self, mean: Tensor, var: Tensor, angles: Tensor, samples: int, range_max: float
                  ) -> tuple[Tensor, Tensor]:
        """The dense predictive ``mu* (P, B)``, ``Sigma* (P, B, B)`` of a new scan at ``angles``
        from the moments ``(P, B)`` (the reference of the state-space solver and of
        :meth:`predict`)."""
        rbar, v, m = self.local_model(mean, var, angles, range_max)
        k = self.hyper.range_kernel_matrix(angles.to(rbar.device), dtype=self.dtype)
        return reduced_posterior(k, rbar, v, samples, m, name="GBP")

    def gpytorch_posterior(self, angles: Tensor, rbar: Tensor, v: Tensor, samples: int, m: Tensor):
        """The reference: a batch ``(P,)`` GPyTorch ``ExactGP`` on the replicate means with noise
        ``v / S``, predicting a new scan with the test noise ``v``: ``mu* (P, B)``, ``Sigma* (P, B, B)``."""
        p, b = rbar.shape
        dt = self.dtype
        x = angles.to(device=rbar.device, dtype=dt)[:, None].expand(p, b, 1)
        kernel = self.hyper.range_kernel if dt == torch.float64 else _copy_to(self.hyper.range_kernel, dt)
        lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise=v / samples).to(device=rbar.device, dtype=dt)
        gp = _ReducedGP(x, rbar - m[:, None], lik, kernel).to(device=rbar.device, dtype=dt)
        gp.eval()
        lik.eval()
        with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False), \
                gpytorch.settings.max_cholesky_size(100000), warnings.catch_warnings():
            warnings.simplefilter("ignore", gpytorch.utils.warnings.GPInputWarning)
            pred = lik(gp(x), noise=v)  # noise= : the test noise, not the training noise v / S
            return pred.mean + m[:, None], pred.covariance_matrix

    def predict(self, mean: Tensor, var: Tensor, angles: Tensor, test_angles: Tensor, samples: int,
                range_max: float, full_cov: bool = False) -> tuple[Tensor, Tensor]:
        """Predictive ranges at ``test_angles (Q,)`` (anywhere, e.g. between beams) of the local
        GBPs built from the moments ``(P, B)`` at ``angles (B,)``: ``mean (P, Q)`` and ``var
        (P, Q)`` (or ``cov (P, Q, Q)``), with the noise GP's noise at the test angles. The
        state-space solver uses an RTS smoother over training and test angles together."""
        dt = self.dtype
        a = angles.to(dt)
        t = test_angles.to(device=a.device, dtype=dt)
        rbar, v, m = self.local_model(mean, var, a, range_max)
        z = torch.log(var.to(dt) + self.hyper.values(a.device, dt)["variance_floor"])
        v_test = self.hyper.noise_levels(z, a, test_angles=t)
        both = torch.cat([a, t])
        if not full_cov and self.solver_for(both) == "state_space":
            chain = MaternChain(both, self.hyper.nu, *[self.hyper.values(a.device, dt)[k] for k in
                                                       ("range_lengthscale", "range_outputscale")], dtype=dt)
            p, b, q = rbar.shape[0], a.shape[0], t.shape[0]
            y = torch.cat([rbar - m[:, None], torch.zeros(p, q, dtype=dt, device=a.device)], -1)
            noise = torch.cat([v / samples, torch.ones(p, q, dtype=dt, device=a.device)], -1)
            observed = torch.cat([torch.ones(b, dtype=torch.bool, device=a.device),
                                  torch.zeros(q, dtype=torch.bool, device=a.device)])
            mean_f, var_f = kalman_smoother(chain, y, noise, observed)
            return m[:, None] + mean_f[:, b:], var_f[:, b:] + v_test
        hp = self.hyper.values(a.device, dt)
        k = self.hyper.range_kernel_matrix(a, dtype=dt)
        k_cross = self.hyper.range_kernel_matrix(t, a, dtype=dt)
        k_test = self.hyper.range_kernel_matrix(t, t, dtype=dt) if full_cov else None
        return predict_reduced(k, k_cross, hp["range_outputscale"].expand(t.shape[0]), rbar, v, v_test, samples, m,
                               k_test=k_test, name="GBP")


def _copy_to(module, dtype):
    import copy

    return copy.deepcopy(module).to(dtype)


class _ReducedGP(gpytorch.models.ExactGP):
    """Zero-mean GPyTorch ``ExactGP`` on centred replicate means (batch over poses)."""

    def __init__(self, x: Tensor, y: Tensor, likelihood, kernel) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x: Tensor):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))
