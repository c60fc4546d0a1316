"""Gaussian filters for landmark localization: the extended and the unscented Kalman filter
(Probabilistic Robotics, Thrun, Burgard, Fox 2005, §7.4-7.5, Tables 7.2 and 7.4), with the
landmark model of :mod:`gbptorch.models.landmark` (range and bearing to known landmarks, known
correspondences) and the odometry motion model of :mod:`gbptorch.motion`, batched over ``R``
independent runs.

Convention:
    The belief of run ``r`` is ``N(mean[r] (3,), cov[r] (3, 3))`` over the robot pose
    ``(x, y, theta)`` (float64; ``theta`` wrapped to ``[-pi, pi)``). Built with ``num_runs=None``
    (default) the filter holds one belief and speaks the shapes of the other filters
    (:class:`~gbptorch.filters.Filter`): ``estimate() -> (3,), (3, 3)``. Built with
    ``num_runs=R`` every input may carry a leading ``R`` axis (odometry ``(R, 3)``, observation
    ranges ``(R, K)``; a ``(3,)`` / ``(K,)`` input is shared by all runs) and the outputs have
    one (``estimate() -> (R, 3), (R, 3, 3)``). Runs never interact: a batched filter gives what
    ``R`` separate filters give.

Motion update (odometry model). The reading ``odom_prev -> odom_now`` is decomposed into
``u = (rot1, trans, rot2)`` (:func:`gbptorch.motion.decompose_odometry`, backwards motion and
rotations in place included), and the pose moves by
``g(x, u) = (x + trans cos(theta + rot1), y + trans sin(theta + rot1), theta + rot1 + rot2)``.
The control noise lives in the ``u`` parametrisation: ``M = diag(var(rot1), var(trans),
var(rot2))`` from the motion model's alphas (evaluated at the odometry's increments, as its
sampler :meth:`~gbptorch.motion.OdometryMotionModel.sample` does, so the filters share the
particle filter's motion model exactly; a Gaussian belief holds one mode, so a motion model's
``reverse_probability``, the share of steps that go against the odometry, is not represented:
these filters follow the odometry's sign). EKF: ``cov' = G cov G^T + V M V^T`` with
``G = dg/dx``, ``V = dg/du``. UKF: sigma points of the state augmented with the control noise
(``3 + 3`` dimensions) pushed through ``g``.

Measurement update (range-bearing, Table 7.2): the features of an observation are processed
one after the other (each relinearised at the mean updated by the previous ones), with
``Q = diag(sigma_r^2, sigma_phi^2)`` from the model. Innovations are wrapped in bearing; the
EKF updates the covariance in Joseph form ``(I - K H) cov (I - K H)^T + K Q K^T``, the UKF by
``cov - K S K^T``; both are symmetrised. The log marginal likelihood
``log p(z_t | z_{1:t-1}) = sum_k log N(nu_k; 0, S_k)`` (plus the signature factor
``log N(s_k - s_c; 0, sigma_s^2)`` of the model when it uses signatures: it does not depend on
the pose) and the normalised innovation squared ``sum_k nu_k^T S_k^-1 nu_k`` are reported in the
:class:`~gbptorch.filters.UpdateInfo`. Invalid observations (NaN range, negative
correspondence, ... as :attr:`~gbptorch.models.LandmarkObservation.valid`) are skipped, per run.

Limits: the landmark model's false-positive term (``z_det < 1``) is not Gaussian, so the
filters refuse such a model; a uniform belief cannot be represented
(:meth:`initialize_uniform` raises ``NotImplementedError``); a landmark at the sensor's position
(range ``< 1e-6`` m) makes the bearing undefined, and such a feature is skipped.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor

from gbptorch.filters.protocol import UpdateInfo, check_mean_cov, gaussian_fraction_within, psd_factor, run_steps
from gbptorch.geometry import wrap_angle
from gbptorch.models.base import revalidate
from gbptorch.models.landmark import LandmarkModel, LandmarkObservation
from gbptorch.motion import OdometryMotionModel, check_odometry
from gbptorch.validation import number

__all__ = ["ExtendedKalmanFilter", "UnscentedKalmanFilter"]

_LOG_2PI = math.log(2.0 * math.pi)
_MIN_RANGE = 1e-6


def _symmetrise(c: Tensor) -> Tensor:
    return 0.5 * (c + c.transpose(-1, -2))


def _log_gauss2(nu: Tensor, chol: Tensor) -> tuple[Tensor, Tensor]:
    """``log N(nu; 0, s)`` and ``nu^T s^-1 nu`` for ``nu (R, 2)`` and the Cholesky factor
    ``chol (R, 2, 2)`` of ``s``."""
    y = torch.linalg.solve_triangular(chol, nu[..., None], upper=False)[..., 0]
    maha = (y * y).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (maha + logdet + 2 * _LOG_2PI), maha


def _show_matrix(m: Tensor) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{float(v):.4g}" for v in row) + "]" for row in m) + "]"


class _GaussianFilter:
    """Shared state, checks and the Filter protocol of the EKF and the UKF."""

    def __init__(self, model: LandmarkModel, motion: OdometryMotionModel, num_runs: Optional[int] = None,
                 device=None) -> None:
        if not isinstance(model, LandmarkModel):
            raise TypeError(f"{type(self).__name__} needs a LandmarkModel (range-bearing landmarks with known "
                            f"correspondences), got {type(model).__name__}")
        if float(model.z_det) < 1.0:
            raise ValueError(f"{type(self).__name__}: the landmark model's false-positive term (z_det = "
                             f"{float(model.z_det)} < 1) is not Gaussian; use z_det=1 or a ParticleFilter")
        for name in ("alphas", "eps", "min_var"):
            if not hasattr(motion, name):
                raise TypeError(f"motion must be an OdometryMotionModel, got {type(motion).__name__}")
        if num_runs is not None:
            if isinstance(num_runs, bool) or not isinstance(num_runs, int) or num_runs < 1:
                raise ValueError(f"num_runs must be None (one belief) or an integer >= 1, got {num_runs!r}")
        self.model = model
        self.motion = motion
        self.num_runs = num_runs
        self.batched = num_runs is not None
        self.device = torch.device(device) if device is not None else model.landmarks.device
        r = num_runs or 1
        self.mean = torch.zeros(r, 3, dtype=torch.float64, device=self.device)
        self.cov = torch.zeros(r, 3, 3, dtype=torch.float64, device=self.device)
        self.initialized = False
        self.num_updates = 0
        self.last_update = UpdateInfo()
        lm = model.landmarks.to(device=self.device, dtype=torch.float64)
        self._landmarks = lm
        self._offset = model.sensor_offset.to(device=self.device, dtype=torch.float64)
        self._q = torch.diag(torch.stack([model.sigma_r.double() ** 2, model.sigma_phi.double() ** 2])).to(self.device)

    @property
    def _r(self) -> int:
        return self.mean.shape[0]

    # ------------------------------------------------------------------ initialisation
    def initialize_gaussian(self, mean, cov) -> None:
        """Belief ``N(mean, cov)``: ``mean (3,)`` (or ``(R, 3)`` when batched), ``cov (3, 3)``,
        ``(3,)`` variances, or per run ``(R, 3, 3)`` / ``(R, 3)``; finite, symmetric, positive
        semi-definite (``ValueError`` naming the argument otherwise, also for a covariance too
        large for float64 arithmetic)."""
        try:
            m, c = check_mean_cov(mean, cov, batch=self.num_runs)
        except torch.linalg.LinAlgError as exc:  # eigenvalues of entries near the float64 limit
            raise ValueError(f"{type(self).__name__}: cov is too large for float64 arithmetic (its eigenvalues "
                             f"cannot be computed: {exc}); initialise the filter with a smaller covariance") from None
        if not self.batched:
            m, c = m[None], c[None]
        m = m.to(self.device).clone()
        m[:, 2] = wrap_angle(m[:, 2])
        self.mean, self.cov = m, c.to(self.device)
        self.initialized = True

    def initialize_uniform(self) -> None:
        """Not available: a Gaussian cannot represent a uniform belief over the map (global
        localization). Raises ``NotImplementedError``; use :meth:`initialize_gaussian`, or a
        :class:`~gbptorch.filters.ParticleFilter` / :class:`~gbptorch.filters.HistogramFilter`
        for global localization."""
        raise NotImplementedError(f"{type(self).__name__} is a Gaussian filter: it cannot represent a uniform belief "
                                  "(global localization); use initialize_gaussian(mean, cov), or a ParticleFilter / "
                                  "HistogramFilter")

    def _check_ready(self, what: str) -> None:
        if not self.initialized:
            raise RuntimeError(f"{type(self).__name__}.{what} before initialize_gaussian(mean, cov)")

    # ------------------------------------------------------------------ inputs
    def _odometry(self, odom_prev, odom_now) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(rot1, trans, rot2)`` ``(R,)`` each and ``M (R, 3)`` (their variances)."""
        out = []
        for name, v in (("odom_prev", odom_prev), ("odom_now", odom_now)):
            t = check_odometry(v, name).to(device=self.device, dtype=torch.float64)
            if t.shape == (3,) or (not self.batched and t.shape == (1, 3)):
                t = t.reshape(1, 3).expand(self._r, 3)
            elif t.shape != (self._r, 3) or not self.batched:
                want = "(3,)" if not self.batched else f"(3,) or (R, 3) = ({self._r}, 3)"
                raise ValueError(f"{name} must be {want}, got shape {tuple(t.shape)}")
            out.append(t)
        inc = self.motion.increment(out[0], out[1])
        m = torch.stack([inc.var_rot1, inc.var_trans, inc.var_rot2], -1)
        return inc.rot1, inc.trans, inc.rot2, m

    def _observation(self, obs) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``ranges, bearings, signatures (R, K)``, ``valid (R, K)``, ``landmarks (K, 3)``."""
        revalidate(obs, LandmarkObservation, "obs", f"{type(self).__name__}.update needs a LandmarkObservation")
        k = obs.num_features
        if obs.ranges.dim() == 2 and obs.ranges.shape[0] != self._r:
            raise ValueError(f"per-run observations (R, K) need one row per run: ranges {tuple(obs.ranges.shape)}, "
                             f"{self._r} run(s)")
        n = self._landmarks.shape[0]
        if k and int(obs.correspondences.max()) >= n:
            raise ValueError(f"correspondence {int(obs.correspondences.max())} out of range for {n} landmarks")
        f = lambda t: t.to(device=self.device, dtype=torch.float64).expand(self._r, k)  # noqa: E731
        valid = obs.valid.to(self.device).expand(self._r, k)
        lm = self._landmarks[obs.correspondences.to(self.device).clamp(min=0)]
        return f(obs.ranges), f(obs.bearings), f(obs.signatures), valid, lm

    # ------------------------------------------------------------------ models
    def sensor_poses(self, poses: Tensor) -> Tensor:
        """World sensor poses ``(..., 3)`` of robot poses ``(..., 3)``."""
        ox, oy, ot = self._offset.unbind(-1)
        c, s = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])
        return torch.stack([poses[..., 0] + ox * c - oy * s, poses[..., 1] + ox * s + oy * c, poses[..., 2] + ot], -1)

    def measure(self, poses: Tensor, landmark: Tensor) -> Tensor:
        """``h(x) = (r_hat, phi_hat)`` ``(..., 2)`` of ``landmark (..., 2+)`` (world x, y) seen
        from robot poses ``(..., 3)``; ``phi_hat`` wrapped."""
        sp = self.sensor_poses(poses)
        dx = landmark[..., 0] - sp[..., 0]
        dy = landmark[..., 1] - sp[..., 1]
        return torch.stack([torch.hypot(dx, dy), wrap_angle(torch.atan2(dy, dx) - sp[..., 2])], -1)

    def measurement_jacobian(self, poses: Tensor, landmark: Tensor) -> Tensor:
        """``H = dh/dx`` ``(..., 2, 3)`` at robot poses ``(..., 3)`` (the sensor offset included)."""
        ox, oy, _ = self._offset.unbind(-1)
        c, s = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])
        sp = self.sensor_poses(poses)
        dx = landmark[..., 0] - sp[..., 0]
        dy = landmark[..., 1] - sp[..., 1]
        q = (dx * dx + dy * dy).clamp(min=_MIN_RANGE ** 2)
        r = q.sqrt()
        dsx = -ox * s - oy * c  # d(sensor x) / d theta
        dsy = ox * c - oy * s
        zero = torch.zeros_like(dx)
        row_r = torch.stack([-dx / r, -dy / r, -(dx * dsx + dy * dsy) / r], -1)
        row_phi = torch.stack([dy / q, -dx / q, (dy * dsx - dx * dsy) / q - 1.0 + zero], -1)
        return torch.stack([row_r, row_phi], -2)

    @staticmethod
    def motion_function(poses: Tensor, rot1: Tensor, trans: Tensor, rot2: Tensor) -> Tensor:
        """``g(x, u)`` ``(..., 3)`` (heading wrapped)."""
        h = poses[..., 2] + rot1
        return torch.stack([poses[..., 0] + trans * torch.cos(h), poses[..., 1] + trans * torch.sin(h),
                            wrap_angle(h + rot2)], -1)

    @staticmethod
    def motion_jacobians(poses: Tensor, rot1: Tensor, trans: Tensor, rot2: Tensor) -> tuple[Tensor, Tensor]:
        """``G = dg/dx`` and ``V = dg/du`` (``u = (rot1, trans, rot2)``), ``(..., 3, 3)`` each."""
        h = poses[..., 2] + rot1
        c, s = torch.cos(h), torch.sin(h)
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        g = torch.stack([torch.stack([one, zero, -trans * s], -1),
                         torch.stack([zero, one, trans * c], -1),
                         torch.stack([zero, zero, one], -1)], -2)
        v = torch.stack([torch.stack([-trans * s, c, zero], -1),
                         torch.stack([trans * c, s, zero], -1),
                         torch.stack([one, zero, one], -1)], -2)
        return g, v

    # ------------------------------------------------------------------ numerical checks
    def _innovation_factor(self, s: Tensor, k: int, ok: Tensor) -> Tensor:
        """The Cholesky factor ``(R, 2, 2)`` of the innovation covariances ``s (R, 2, 2)`` of
        feature ``k``; runs outside ``ok (R,)`` (whose update is discarded) get the identity where
        ``s`` does not factor.

        Raises:
            ValueError: ``s`` of a run in ``ok`` is not finite or not positive definite: the
                belief's covariance is too large (or degenerate) for float64 arithmetic.
        """
        chol, info = torch.linalg.cholesky_ex(s)
        bad = (info != 0) | ~torch.isfinite(chol).flatten(-2).all(-1)
        if bool((bad & ok).any()):
            r = int(torch.nonzero(bad & ok)[0, 0])
            raise ValueError(
                f"{type(self).__name__}.update: the innovation covariance S = H cov H^T + Q of feature {k} is not "
                f"positive definite{f' in run {r}' if self.batched else ''} (S = {_show_matrix(s[r])}); the belief's "
                f"covariance (largest entry {float(self.cov[r].abs().max()):.4g}) is too large or degenerate for "
                f"float64 arithmetic: initialise the filter with a smaller covariance")
        if bool(bad.any()):
            chol = torch.where(bad[:, None, None], torch.eye(2, dtype=s.dtype, device=s.device), chol)
        return chol

    def _check_posterior(self, cov: Tensor, k: int, ok: Tensor) -> None:
        """``ValueError`` when the updated covariance ``cov (R, 3, 3)`` of a run in ``ok`` is not
        finite or not positive semi-definite (to ``1e-9`` of its largest entry, as
        :func:`~gbptorch.filters.protocol.check_mean_cov`): rounding in the update of a huge
        covariance, which the next update would carry on."""
        finite = torch.isfinite(cov).flatten(-2).all(-1)
        scale = torch.where(finite, cov.abs().amax(dim=(-2, -1)), torch.ones_like(finite, dtype=cov.dtype))
        # eigenvalues of cov / its largest entry: no overflow whatever the covariance's size
        unit = torch.where(finite[:, None, None], cov / scale.clamp(min=1e-300)[:, None, None],
                           torch.eye(3, dtype=cov.dtype, device=cov.device))
        eig = torch.linalg.eigvalsh(unit)
        bad = ok & (~finite | (eig.min(dim=-1).values < -1e-9))
        if bool(bad.any()):
            r = int(torch.nonzero(bad)[0, 0])
            shown = ("non-finite entries" if not bool(finite[r]) else
                     f"eigenvalues {_show_matrix(eig[r:r + 1] * scale[r])[1:-1]}")
            raise ValueError(
                f"{type(self).__name__}.update: the covariance after feature {k} is not positive definite"
                f"{f' in run {r}' if self.batched else ''} ({shown}); the belief's covariance before it (largest "
                f"entry {float(self.cov[r].abs().max()):.4g}) is too large for float64 arithmetic: initialise the "
                f"filter with a smaller covariance")

    # ------------------------------------------------------------------ filtering
    def predict(self, odom_prev, odom_now) -> None:
        """Motion update with the odometry reading ``odom_prev -> odom_now`` (``(3,)``, or
        ``(R, 3)`` per run when batched); finite, coordinates within
        :data:`gbptorch.motion.MAX_ODOMETRY` (``ValueError`` naming the argument)."""
        rot1, trans, rot2, m = self._odometry(odom_prev, odom_now)
        self._check_ready("predict")
        self._predict(rot1, trans, rot2, m)
        self.mean[:, 2] = wrap_angle(self.mean[:, 2])
        self.cov = _symmetrise(self.cov)

    def update(self, obs: LandmarkObservation) -> UpdateInfo:
        """Measurement update with the landmark observation ``obs`` (ranges ``(K,)``, shared by
        all runs, or ``(R, K)`` per run); returns (and stores in :attr:`last_update`) an
        :class:`~gbptorch.filters.UpdateInfo` with ``log_marginal``, ``nis`` (float / ``(R,)``)
        and ``num_observations``.

        Raises:
            ValueError: the innovation covariance, or the updated covariance, of a run is not
                positive definite (a covariance too large for float64 arithmetic, e.g. ``1e300``);
                the belief is left as it was before the call.
        """
        r_obs, phi_obs, s_obs, valid, lm = self._observation(obs)
        self._check_ready("update")
        prior = (self.mean, self.cov, self.num_updates)
        try:
            return self._update(r_obs, phi_obs, s_obs, valid, lm)
        except ValueError:
            self.mean, self.cov, self.num_updates = prior  # a failed update leaves the belief as it was
            raise

    def _update(self, r_obs: Tensor, phi_obs: Tensor, s_obs: Tensor, valid: Tensor, lm: Tensor) -> UpdateInfo:
        """:meth:`update` on the checked observation (``(R, K)`` ranges, bearings, signatures and
        valid flags, ``(K, 3)`` landmarks)."""
        self.num_updates += 1
        log_m = torch.zeros(self._r, dtype=torch.float64, device=self.device)
        nis = torch.zeros_like(log_m)
        used = torch.zeros(self._r, dtype=torch.long, device=self.device)
        for k in range(r_obs.shape[1]):
            z = torch.stack([r_obs[:, k], phi_obs[:, k]], -1)
            landmark = lm[k].expand(self._r, 3)
            ok = valid[:, k] & (self.measure(self.mean, landmark)[:, 0] >= _MIN_RANGE)
            if not bool(ok.any()):
                continue
            mean, cov, ll, maha = self._update_one(z, landmark, k, ok)
            self._check_posterior(cov, k, ok)
            self.mean = torch.where(ok[:, None], mean, self.mean)
            self.cov = torch.where(ok[:, None, None], cov, self.cov)
            if self.model.use_signatures:
                ss = float(self.model.sigma_s)
                es = (s_obs[:, k] - landmark[:, 2]) / ss
                ll = ll - 0.5 * es * es - math.log(ss) - 0.5 * _LOG_2PI
            log_m = log_m + torch.where(ok, ll, torch.zeros_like(ll))
            nis = nis + torch.where(ok, maha, torch.zeros_like(maha))
            used = used + ok.long()
        info = UpdateInfo(step=self.num_updates, num_observations=int(used.sum()),
                          log_marginal=log_m if self.batched else float(log_m[0]),
                          nis=nis if self.batched else nis[0], details={"observations_per_run": used})
        self.last_update = info
        return info

    def step(self, odom_prev, odom_now, obs: LandmarkObservation) -> UpdateInfo:
        """``predict`` then ``update``."""
        self.predict(odom_prev, odom_now)
        return self.update(obs)

    def run(self, odometry, observations: Sequence[LandmarkObservation], index=None) -> Tensor:
        """Filter along a log from the current belief, as :meth:`ParticleFilter.run`.

        Args:
            odometry: ``(T, 3)`` odometry poses (or ``(T, R, 3)`` per run when batched).
            observations: ``T`` :class:`~gbptorch.models.LandmarkObservation`.
            index: the time steps to use, increasing (default: all ``T``).

        Returns:
            the means after each update: ``(len(index), 3)``, or ``(len(index), R, 3)``.
        """
        steps = run_steps(odometry, observations, index, "observations")
        est = []
        for k, i in enumerate(steps):
            if k:
                self.predict(odometry[steps[k - 1]], odometry[i])
            self.update(observations[i])
            est.append(self.estimate()[0])
        return torch.stack(est)

    # ------------------------------------------------------------------ estimates
    def estimate(self) -> tuple[Tensor, Tensor]:
        """The belief's mean and covariance: ``(3,), (3, 3)`` (batched: ``(R, 3), (R, 3, 3)``)."""
        if self.batched:
            return self.mean.clone(), self.cov.clone()
        return self.mean[0].clone(), self.cov[0].clone()

    def fraction_within(self, pose, radius: float):
        """``P(|position - pose[:2]| <= radius)`` under the belief (exact up to quadrature,
        ``~1e-6``): a float, or ``(R,)`` when batched (``pose (3,)`` or ``(R, 3)``)."""
        radius = number(radius, "radius (m)", finite=False)
        pose = torch.as_tensor(pose, dtype=torch.float64, device=self.device)
        frac = gaussian_fraction_within(self.mean[:, :2], self.cov[:, :2, :2], pose[..., :2], radius)
        return frac if self.batched else float(frac[0])

    def nees(self, true_poses) -> Tensor:
        """Normalised estimation error squared ``e^T cov^-1 e`` (heading error wrapped) of the
        true poses ``(3,)`` / ``(R, 3)``: ``()`` or ``(R,)``. Consistent filters give
        ``E[nees] = 3`` (chi-square with 3 degrees of freedom)."""
        t = torch.as_tensor(true_poses, dtype=torch.float64, device=self.device).reshape(-1, 3)
        e = t - self.mean
        e[:, 2] = wrap_angle(e[:, 2])
        out = (e[:, None, :] @ torch.linalg.solve(self.cov, e[:, :, None]))[:, 0, 0]
        return out if self.batched else out[0]

    # implemented by the subclasses
    def _predict(self, rot1: Tensor, trans: Tensor, rot2: Tensor, m: Tensor) -> None:
        raise NotImplementedError

    def _update_one(self, z: Tensor, landmark: Tensor, k: int, ok: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The update by feature ``k`` (``z (R, 2)``, ``landmark (R, 3)``) of every run; only the
        runs in ``ok (R,)`` are kept (and checked)."""
        raise NotImplementedError


class ExtendedKalmanFilter(_GaussianFilter):
    """EKF localization with known correspondences (Probabilistic Robotics Table 7.2, with the
    odometry motion model), batched over independent runs; the module docstring has the math.

    Args:
        model: a :class:`~gbptorch.models.LandmarkModel` with ``z_det == 1`` (its ``sigma_r``,
            ``sigma_phi`` give ``Q``; its ``sigma_s`` the signature factor of the evidence; its
            sensor offset is honoured).
        motion: an :class:`~gbptorch.motion.OdometryMotionModel` (its alphas give ``M``).
        num_runs: ``None`` (one belief) or ``R`` independent runs.
        device: of the state (default: the model's).

    Example:
        >>> import torch
        >>> from gbptorch.filters import ExtendedKalmanFilter
        >>> from gbptorch.models import LandmarkModel, LandmarkObservation
        >>> from gbptorch.motion import OdometryMotionModel
        >>> model = LandmarkModel(torch.tensor([[2.0, 1.0], [0.0, 3.0]]), sigma_r=0.1, sigma_phi=0.05, sigma_s=None)
        >>> ekf = ExtendedKalmanFilter(model, OdometryMotionModel(0.01, 0.01, 0.01, 0.01))
        >>> ekf.initialize_gaussian([0.0, 0.0, 0.0], [0.3 ** 2, 0.3 ** 2, 0.1 ** 2])
        >>> ekf.predict([0.0, 0.0, 0.0], [0.5, 0.0, 0.0])
        >>> obs = LandmarkObservation(torch.tensor([1.80, 3.04]), torch.tensor([0.59, 1.74]), torch.tensor([0, 1]))
        >>> info = ekf.update(obs)
        >>> mean, cov = ekf.estimate()
        >>> bool((mean - torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)).abs().max() < 0.05)
        True
        >>> cov.diagonal().sqrt().lt(0.11).tolist(), info.num_observations  # from 0.3 m std to ~0.1 m
        ([True, True, True], 2)
    """

    def _predict(self, rot1, trans, rot2, m):
        g, v = self.motion_jacobians(self.mean, rot1, trans, rot2)
        self.mean = self.motion_function(self.mean, rot1, trans, rot2)
        self.cov = g @ self.cov @ g.transpose(-1, -2) + (v * m[:, None, :]) @ v.transpose(-1, -2)

    def _update_one(self, z, landmark, k, ok):
        h = self.measurement_jacobian(self.mean, landmark)  # (R, 2, 3)
        z_hat = self.measure(self.mean, landmark)
        nu = z - z_hat
        nu[:, 1] = wrap_angle(nu[:, 1])
        ph = self.cov @ h.transpose(-1, -2)  # (R, 3, 2)
        s = _symmetrise(h @ ph + self._q)
        chol = self._innovation_factor(s, k, ok)
        ll, maha = _log_gauss2(nu, chol)
        gain = torch.cholesky_solve(ph.transpose(-1, -2), chol).transpose(-1, -2)  # P H^T S^-1 (S symmetric)
        mean = self.mean + (gain @ nu[..., None])[..., 0]
        mean[:, 2] = wrap_angle(mean[:, 2])
        a = torch.eye(3, dtype=torch.float64, device=self.device) - gain @ h
        cov = _symmetrise(a @ self.cov @ a.transpose(-1, -2) + gain @ self._q @ gain.transpose(-1, -2))
        return mean, cov, ll, maha


class UnscentedKalmanFilter(_GaussianFilter):
    """UKF localization with known correspondences (Probabilistic Robotics Table 7.4, with the
    odometry motion model), batched over independent runs; the module docstring has the math.

    Sigma points (scaled unscented transform): ``lambda = alpha^2 (n + kappa) - n``, points
    ``mean ± sqrt(n + lambda) L_i`` (``L L^T = cov``), mean weights ``lambda / (n + lambda)``
    and ``1 / (2 (n + lambda))``, covariance weight of the centre ``+ 1 - alpha^2 + beta``.
    The prediction uses the state augmented with the control noise (``n = 6``), the update the
    state (``n = 3``) with the additive measurement noise ``Q``. Angle means are taken as
    weighted means of wrapped differences from the centre point.

    Args:
        model, motion, num_runs, device: as :class:`ExtendedKalmanFilter`.
        alpha, beta, kappa: the sigma-point parameters (default ``1, 2, 0``: all weights >= 0
            but the centre's covariance weight).
    """

    def __init__(self, model: LandmarkModel, motion: OdometryMotionModel, num_runs: Optional[int] = None,
                 device=None, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> None:
        super().__init__(model, motion, num_runs, device)
        for name, v in (("alpha", alpha), ("beta", beta), ("kappa", kappa)):
            if not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite, got {v}")
        if not alpha > 0:
            raise ValueError(f"alpha must be > 0, got {alpha}")
        for n in (3, 6):
            if not alpha ** 2 * (n + kappa) > 0:
                raise ValueError(f"alpha^2 (n + kappa) must be > 0 for n = {n}, got alpha={alpha}, kappa={kappa}")
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)

    def _weights(self, n: int) -> tuple[float, Tensor, Tensor]:
        lam = self.alpha ** 2 * (n + self.kappa) - n
        wm = torch.full((2 * n + 1,), 0.5 / (n + lam), dtype=torch.float64, device=self.device)
        wc = wm.clone()
        wm[0] = lam / (n + lam)
        wc[0] = lam / (n + lam) + 1.0 - self.alpha ** 2 + self.beta
        return math.sqrt(n + lam), wm, wc

    @staticmethod
    def _sigma_points(mean: Tensor, cov: Tensor, scale: float) -> Tensor:
        """``(R, 2n + 1, n)``: the mean, then ``mean + scale L_i``, then ``mean - scale L_i``."""
        f = scale * psd_factor(cov).transpose(-1, -2)  # rows are the columns L_i
        return torch.cat([mean[:, None, :], mean[:, None, :] + f, mean[:, None, :] - f], 1)

    @staticmethod
    def _mean(points: Tensor, wm: Tensor, angle: Sequence[int]) -> Tensor:
        """Weighted mean ``(R, d)`` of ``points (R, N, d)``; the ``angle`` columns as the centre
        plus the weighted mean of wrapped differences (wrapped)."""
        mean = (wm[None, :, None] * points).sum(1)
        for j in angle:
            d = wrap_angle(points[:, :, j] - points[:, :1, j])
            mean[:, j] = wrap_angle(points[:, 0, j] + (wm[None] * d).sum(1))
        return mean

    @staticmethod
    def _diff(points: Tensor, mean: Tensor, angle: Sequence[int]) -> Tensor:
        d = points - mean[:, None, :]
        for j in angle:
            d[:, :, j] = wrap_angle(d[:, :, j])
        return d

    def _predict(self, rot1, trans, rot2, m):
        r = self._r
        mean_a = torch.cat([self.mean, torch.zeros(r, 3, dtype=torch.float64, device=self.device)], -1)
        cov_a = torch.zeros(r, 6, 6, dtype=torch.float64, device=self.device)
        cov_a[:, :3, :3] = self.cov
        cov_a[:, 3:, 3:] = torch.diag_embed(m)
        scale, wm, wc = self._weights(6)
        pts = self._sigma_points(mean_a, cov_a, scale)  # (R, 13, 6)
        moved = self.motion_function(pts[..., :3], rot1[:, None] + pts[..., 3], trans[:, None] + pts[..., 4],
                                     rot2[:, None] + pts[..., 5])
        mean = self._mean(moved, wm, (2,))
        d = self._diff(moved, mean, (2,))
        self.mean = mean
        self.cov = (wc[None, :, None, None] * d[..., :, None] * d[..., None, :]).sum(1)

    def _update_one(self, z, landmark, k, ok):
        scale, wm, wc = self._weights(3)
        pts = self._sigma_points(self.mean, self.cov, scale)  # (R, 7, 3)
        zs = self.measure(pts, landmark[:, None, :].expand(-1, pts.shape[1], -1))  # (R, 7, 2)
        z_hat = self._mean(zs, wm, (1,))
        dz = self._diff(zs, z_hat, (1,))
        dx = self._diff(pts, self.mean, (2,))
        s = _symmetrise((wc[None, :, None, None] * dz[..., :, None] * dz[..., None, :]).sum(1) + self._q)
        pxz = (wc[None, :, None, None] * dx[..., :, None] * dz[..., None, :]).sum(1)  # (R, 3, 2)
        nu = z - z_hat
        nu[:, 1] = wrap_angle(nu[:, 1])
        chol = self._innovation_factor(s, k, ok)
        ll, maha = _log_gauss2(nu, chol)
        gain = torch.cholesky_solve(pxz.transpose(-1, -2), chol).transpose(-1, -2)
        mean = self.mean + (gain @ nu[..., None])[..., 0]
        mean[:, 2] = wrap_angle(mean[:, 2])
        cov = _symmetrise(self.cov - gain @ s @ gain.transpose(-1, -2))
        return mean, cov, ll, maha
