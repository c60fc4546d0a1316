r"""The hyper-parameters of a Gaussian beam process, held in GPyTorch modules.

:class:`GBPHyperparameters` is one :class:`gpytorch.Module` with

* ``range_kernel``: ``ScaleKernel(AngularMaternKernel(nu, distance))``, the range process
  :math:`k(a, b) = \sigma_f^2\, \mathrm{Matern}_\nu(D(a, b) / \ell)`;
* the noise GP over the log-variances: ``noise_mean_module`` (``ConstantMean``, :math:`m_g`),
  ``noise_kernel`` (``ScaleKernel(AngularRBFKernel(distance))``, :math:`K_g`) and
  ``noise_likelihood`` (``GaussianLikelihood``, :math:`s_g^2`);
* ``range_offset`` :math:`b` (m, a parameter: a reading is the cast plus ``b`` plus noise) and
  the buffer ``variance_floor`` (m^2, added to every range variance before its log).

It is what :func:`~gbptorch.models.gbp.fit.fit_gbp` optimises and what ``state_dict`` saves and
loads: every other part of the model (the density, the moment sources) reads the values from it.
In ``eval()`` mode the kernel matrices, the noise smoother and the Matérn chain of an angle set
are computed once and cached (keyed on the angles and the values); in ``train()`` mode they are
rebuilt on every call and differentiable in the raw parameters.

Noise levels (design §4.5): with the replicate log-variances ``z = log(var + floor)`` at the beam
angles, ``v = exp(m_g + W (z - m_g))``, ``W = K_g (K_g + s_g^2 I)^{-1}`` (the noise GP's posterior
mean), one fixed ``W`` per angle set (:meth:`noise_levels`).

Convention:
    angles in radians ``(B,)``; values are float64 in the modules; :meth:`values` casts them to
    the dtype and device asked for.

Example:
    >>> hyper = GBPHyperparameters(range_max=10.0, range_lengthscale=0.1)
    >>> round(float(hyper.range_lengthscale), 9)
    0.1
    >>> sorted(hyper.as_dict())[:3]
    ['noise_lengthscale', 'noise_mean', 'noise_noise']
"""

from __future__ import annotations

import copy
import math
from collections import OrderedDict
from typing import Any, Callable, Mapping, Optional

import gpytorch
import torch
from gpytorch.constraints import Interval
from torch import Tensor

from gbptorch.gp.batched import LowRankSmoother, cholesky_jitter, masked_smooth_log_noise
from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel
from gbptorch.gp.state_space import MaternChain
from gbptorch.validation import number

__all__ = ["GBPHyperparameters", "GP_HYPERPARAMETERS", "HYPERPARAMETERS", "DEFAULTS", "default_priors"]

#: the six GP hyper-parameters (the modules' constrained values)
GP_HYPERPARAMETERS = ("range_lengthscale", "range_outputscale", "noise_mean", "noise_lengthscale",
                      "noise_outputscale", "noise_noise")
#: every value this module holds
HYPERPARAMETERS = GP_HYPERPARAMETERS + ("variance_floor", "range_offset")
#: round values of what fit_gbp learns on office() with 31 beams over 180 degrees
DEFAULTS = dict(range_lengthscale=0.2, range_outputscale=2.0, noise_mean=-4.0, noise_lengthscale=0.12,
                noise_outputscale=2.5, noise_noise=1.2, variance_floor=1e-4, range_offset=0.0)
DISTANCES = ("unwrapped", "arc", "chordal")
NUS = (0.5, 1.5, 2.5)
_CACHE_SIZE = 24


def bounds(range_max: float) -> dict[str, tuple[float, float]]:
    """Physical bounds of each GP hyper-parameter (the modules' ``Interval`` constraints): a
    lengthscale between 0.001 rad and a full turn (noise: 10 rad), a range variance below
    ``range_max^2``, a log-noise mean between ``log 1e-8`` and ``log range_max^2``, the log-noise
    process' variances below 100 (a factor ``e^10`` of spread)."""
    top = float(range_max) ** 2
    return {"range_lengthscale": (1e-3, 2 * math.pi), "range_outputscale": (1e-8, top),
            "noise_mean": (math.log(1e-8), math.log(top)), "noise_lengthscale": (1e-3, 10.0),
            "noise_outputscale": (1e-6, 100.0), "noise_noise": (1e-6, 100.0)}


def default_priors(range_max: float = 10.0) -> dict[str, gpytorch.priors.Prior]:
    """Weak priors (for refining on real scans): log-normal lengthscales around 0.1 rad (range)
    and 0.2 rad (noise), a log-normal range variance around 1 m^2, a normal log-noise mean around
    ``log(0.05^2)``, each two to three e-folds wide."""
    p = gpytorch.priors
    return {"range_lengthscale": p.LogNormalPrior(math.log(0.1), 1.5),
            "range_outputscale": p.LogNormalPrior(0.0, 2.5),
            "noise_mean": p.NormalPrior(math.log(0.05 ** 2), 3.0),
            "noise_lengthscale": p.LogNormalPrior(math.log(0.2), 1.5),
            "noise_outputscale": p.LogNormalPrior(0.0, 1.5),
            "noise_noise": p.LogNormalPrior(math.log(0.5), 1.5)}


def _angle_key(a: Tensor) -> tuple:
    return (a.detach().cpu().numpy().tobytes(), str(a.device), str(a.dtype))


class GBPHyperparameters(gpytorch.Module):
    """The range kernel, the noise GP, the range offset and the variance floor of a GBP.

    Args:
        range_max: the sensor's max range (m): sets the physical bounds of the values.
        nu: smoothness of the range Matérn kernel, 0.5, 1.5 or 2.5 (default, the paper's).
        distance: angular distance of both kernels: ``"unwrapped"`` (default: the arc length
            along the scan, positive definite and exactly Markov), ``"arc"`` (the paper's, equal
            for fields of view up to 180 degrees) or ``"chordal"`` (:mod:`gbptorch.gp.kernels`).
        priors: optional GPyTorch priors by GP hyper-parameter name (:func:`default_priors`).
        **values: initial values by name (:data:`HYPERPARAMETERS`; default :data:`DEFAULTS`).
    """

    def __init__(self, range_max: float = 10.0, nu: float = 2.5, distance: str = "unwrapped",
                 priors: Optional[Mapping[str, Any]] = None, **values: Any) -> None:
        super().__init__()
        self.range_max = number(range_max, "range_max (m)", low=0.0, low_open=True)
        if number(nu, "nu") not in NUS:
            raise ValueError(f"nu must be one of {NUS}, got {nu}")
        if distance not in DISTANCES:
            raise ValueError(f"distance must be one of {DISTANCES}, got {distance!r}")
        if priors is not None and not isinstance(priors, Mapping):
            raise TypeError(f"priors must be a mapping of hyper-parameter name -> prior (or None), "
                            f"got {type(priors).__name__}")
        pri = dict(priors or {})
        unknown = set(pri) - set(GP_HYPERPARAMETERS)
        if unknown:
            raise KeyError(f"priors for unknown hyper-parameters {sorted(unknown)}; known: {GP_HYPERPARAMETERS}")
        self.nu = float(nu)
        self.distance = distance
        self.bounds = bounds(self.range_max)
        b = self.bounds
        self.range_kernel = gpytorch.kernels.ScaleKernel(
            AngularMaternKernel(nu=self.nu, distance=distance, lengthscale_constraint=Interval(*b["range_lengthscale"]),
                                lengthscale_prior=pri.get("range_lengthscale")),
            outputscale_constraint=Interval(*b["range_outputscale"]), outputscale_prior=pri.get("range_outputscale"))
        self.noise_mean_module = gpytorch.means.ConstantMean(
            constant_constraint=Interval(*b["noise_mean"]), constant_prior=pri.get("noise_mean"))
        self.noise_kernel = gpytorch.kernels.ScaleKernel(
            AngularRBFKernel(distance=distance, lengthscale_constraint=Interval(*b["noise_lengthscale"]),
                             lengthscale_prior=pri.get("noise_lengthscale")),
            outputscale_constraint=Interval(*b["noise_outputscale"]), outputscale_prior=pri.get("noise_outputscale"))
        self.noise_likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=Interval(*b["noise_noise"]), noise_prior=pri.get("noise_noise"))
        self.range_offset = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))
        self.register_buffer("variance_floor", torch.tensor(DEFAULTS["variance_floor"], dtype=torch.float64))
        self.to(torch.float64)
        self._cache: "OrderedDict[Any, Any]" = OrderedDict()
        self.set(**dict(DEFAULTS, **values))

    # ------------------------------------------------------------------ values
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

    def as_dict(self) -> dict[str, float]:
        """Every value (:data:`HYPERPARAMETERS`) as a Python float."""
        return {k: float(getattr(self, k).detach()) for k in HYPERPARAMETERS}

    def set(self, **values: Any) -> None:
        """Set values by name, validated first: a value that is not a finite number, not
        positive (all but ``noise_mean`` and ``range_offset``) or outside the physical bounds
        raises an error naming it, and nothing is changed."""
        checked: dict[str, float] = {}
        for k, val in values.items():
            if k in GP_HYPERPARAMETERS:
                x = (number(val, f"GBP {k}") if k == "noise_mean" else
                     number(val, f"GBP {k}", low=0.0, low_open=True))
                lo, hi = self.bounds[k]
                if not lo < x < hi:
                    raise ValueError(f"GBP {k} = {x:g} is outside its physical bounds ({lo:g}, {hi:g}) "
                                     f"(max range {self.range_max:g} m)")
            elif k == "variance_floor":
                x = number(val, "GBP variance_floor (m^2)", low=0.0, low_open=True)
            elif k == "range_offset":
                x = number(val, "GBP range_offset (m)", low=-1.0, high=1.0, low_open=True, high_open=True)
            else:
                raise KeyError(f"unknown GBP hyper-parameter {k!r}; known: {HYPERPARAMETERS}")
            checked[k] = x
        dev = self.variance_floor.device
        with torch.no_grad():
            for k, x in checked.items():
                t = torch.tensor(x, dtype=torch.float64, device=dev)
                if k == "range_lengthscale":
                    self.range_kernel.base_kernel.lengthscale = t
                elif k == "range_outputscale":
                    self.range_kernel.outputscale = t
                elif k == "noise_mean":
                    self.noise_mean_module.constant = t
                elif k == "noise_lengthscale":
                    self.noise_kernel.base_kernel.lengthscale = t
                elif k == "noise_outputscale":
                    self.noise_kernel.outputscale = t
                elif k == "noise_noise":
                    self.noise_likelihood.noise = t
                elif k == "variance_floor":
                    self.variance_floor.fill_(x)
                else:
                    self.range_offset.fill_(x)
        self.clear_cache()

    def values(self, device=None, dtype: torch.dtype = torch.float64) -> dict[str, Tensor]:
        """Every value as a 0-dim tensor of ``dtype`` on ``device``: live (differentiable) in
        ``train()`` mode, detached constants in ``eval()`` mode."""
        if self.training:
            return {k: getattr(self, k).to(device=device, dtype=dtype) for k in HYPERPARAMETERS}
        key = ("values", str(device), dtype)
        hit = self._cache.get(key)
        if hit is None:
            hit = {k: getattr(self, k).detach().to(device=device, dtype=dtype) for k in HYPERPARAMETERS}
            self._cache[key] = hit
        return hit

    def log_prior(self) -> Tensor:
        """Sum of the registered priors' log-densities at the current values (0 without priors)."""
        total = torch.zeros((), dtype=torch.float64, device=self.variance_floor.device)
        for _, module, prior, closure, _ in self.named_priors():
            total = total + prior.log_prob(closure(module)).sum()
        return total

    def extra_repr(self) -> str:
        return f"nu={self.nu}, distance={self.distance!r}, " + ", ".join(
            f"{k}={v:.4g}" for k, v in self.as_dict().items())

    # ------------------------------------------------------------------ derived matrices (cached in eval mode)
    def clear_cache(self) -> None:
        """Forget the cached matrices (after the values changed in place, e.g. by an optimiser)."""
        if hasattr(self, "_cache"):
            self._cache.clear()

    def train(self, mode: bool = True):
        self.clear_cache()
        return super().train(mode)

    def _load_from_state_dict(self, *args, **kwargs):
        self.clear_cache()
        return super()._load_from_state_dict(*args, **kwargs)

    def _apply(self, fn, *args, **kwargs):  # .to(device / dtype)
        self.clear_cache()
        return super()._apply(fn, *args, **kwargs)

    def _cached(self, key: tuple, build: Callable[[], Any]):
        """``build()``, cached in eval mode under ``key`` until :meth:`clear_cache` (called by
        :meth:`set`, :meth:`train` and ``load_state_dict``)."""
        if self.training:
            return build()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        val = build()
        self._cache[key] = val
        while len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return val

    def _kernel_matrix(self, module, a: Tensor, b: Optional[Tensor], dtype: torch.dtype) -> Tensor:
        mod = module if dtype == torch.float64 else copy.deepcopy(module).to(dtype)
        a2 = a.to(dtype)[:, None]
        b2 = a2 if b is None else b.to(device=a.device, dtype=dtype)[:, None]
        with torch.set_grad_enabled(self.training and torch.is_grad_enabled()):
            return mod(a2, b2).to_dense()

    def range_kernel_matrix(self, a: Tensor, b: Optional[Tensor] = None, dtype: torch.dtype = torch.float64) -> Tensor:
        """``k(a (n,), b (m,)) -> (n, m)`` of :attr:`range_kernel` (``b`` default ``a``)."""
        if b is not None:
            return self._kernel_matrix(self.range_kernel, a, b, dtype)
        return self._cached(("K", dtype) + _angle_key(a), lambda: self._kernel_matrix(self.range_kernel, a, None, dtype))

    def noise_kernel_matrix(self, a: Tensor, b: Optional[Tensor] = None, dtype: torch.dtype = torch.float64) -> Tensor:
        """``k_g(a (n,), b (m,)) -> (n, m)`` of :attr:`noise_kernel`."""
        if b is not None:
            return self._kernel_matrix(self.noise_kernel, a, b, dtype)
        return self._cached(("Kg", dtype) + _angle_key(a), lambda: self._kernel_matrix(self.noise_kernel, a, None, dtype))

    def chain(self, angles: Tensor, dtype: torch.dtype = torch.float64) -> MaternChain:
        """The range process over ``angles (B,)`` as a Gauss-Markov chain (:mod:`gbptorch.gp.state_space`)."""
        def build():
            hp = self.values(angles.device, dtype)
            return MaternChain(angles.to(dtype), self.nu, hp["range_lengthscale"], hp["range_outputscale"], dtype=dtype)
        return self._cached(("chain", dtype) + _angle_key(angles), build)

    def noise_levels(self, z: Tensor, angles: Tensor, mask: Optional[Tensor] = None,
                     test_angles: Optional[Tensor] = None) -> Tensor:
        """Noise variances ``v = exp(g)`` from the log-variances ``z (P, B)`` at ``angles (B,)``:
        ``g`` is the noise GP's posterior mean at ``angles`` (or at ``test_angles (Q,)`` ->
        ``(P, Q)``), given ``z`` at each pose's valid beams ``mask (P, B)`` (default: all)."""
        dt = z.dtype
        hp = self.values(z.device, dt)
        m = hp["noise_mean"]
        if test_angles is not None:
            a = angles.to(dt)
            kg = self.noise_kernel_matrix(a, dtype=dt) + hp["noise_noise"] * torch.eye(a.numel(), dtype=dt, device=a.device)
            kq = self.noise_kernel_matrix(test_angles.to(device=a.device, dtype=dt), a, dtype=dt)
            w = torch.cholesky_solve(kq.mT, cholesky_jitter(kg, name="GBP noise GP")).mT  # (Q, B)
            return torch.exp(m + (z - m) @ w.mT)
        if mask is not None:
            g = masked_smooth_log_noise(z, self.noise_kernel_matrix(angles.to(dt), dtype=dt), hp["noise_noise"], m,
                                        mask, name="GBP noise GP")
            return torch.exp(g)
        if self.training:
            a = angles.to(dt)
            kg = self.noise_kernel_matrix(a, dtype=dt)
            w = torch.cholesky_solve(kg, cholesky_jitter(kg + hp["noise_noise"] * torch.eye(a.numel(), dtype=dt,
                                                                                              device=a.device),
                                                         name="GBP noise GP")).mT
            return torch.exp(m + (z - m) @ w.mT)
        return torch.exp(self.noise_smoother(angles, dt).apply(z, m))

    def noise_smoother(self, angles: Tensor, dtype: torch.dtype = torch.float64) -> LowRankSmoother:
        """The noise GP's smoother ``W`` at ``angles (B,)`` (cached; evaluation only)."""
        return self._cached(("W", dtype) + _angle_key(angles),
                            lambda: LowRankSmoother(self.noise_kernel_matrix(angles.to(dtype), dtype=dtype),
                                                    self.values(angles.device, dtype)["noise_noise"]))
