"""The Filter protocol and its Gaussian members: the extended and the unscented
Kalman filter for landmark localization (odometry motion model, range-bearing landmark model),
batched over independent runs.

Checks: all four filters are ``Filter``s and run one shared scenario through the protocol alone;
the EKF's Jacobians match finite differences; its predicted covariance matches Monte Carlo
samples of the motion model; UKF ~= EKF at small noise; on a landmark map both agree with a
particle filter of many particles within a tolerance derived from their covariances; the EKF's
NEES over 200 runs stays inside chi-square bounds; batched == looped; bad inputs raise clear
errors; angles are wrapped across the ±pi seam."""

from __future__ import annotations

import math

import pytest
import torch
from scipy import stats

from gbptorch.filters import (ExtendedKalmanFilter, Filter, HistogramFilter, ParticleFilter, UnscentedKalmanFilter,
                              UpdateInfo)
from gbptorch.geometry import wrap_angle
from gbptorch.maps.synthetic import rectangular_room
from gbptorch.models import LandmarkModel, LandmarkObservation
from gbptorch.motion import OdometryMotionModel
from gbptorch.testing import torch_threads

LANDMARKS = torch.tensor([[0.5, 0.5], [5.5, 0.5], [5.5, 4.5], [0.5, 4.5], [3.0, 2.5]], dtype=torch.float64)
SIGMA_R, SIGMA_PHI = 0.1, 0.05
ALPHAS = (0.02, 0.01, 0.02, 0.01)
START = torch.tensor([2.0, 1.0, 0.0], dtype=torch.float64)
INIT_COV = torch.diag(torch.tensor([0.15, 0.15, 0.08], dtype=torch.float64) ** 2)
GAUSSIAN = [ExtendedKalmanFilter, UnscentedKalmanFilter]


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


def _model(**kw):
    kw.setdefault("sigma_s", None)
    return LandmarkModel(LANDMARKS, sigma_r=SIGMA_R, sigma_phi=SIGMA_PHI, **kw).double()


def _motion():
    return OdometryMotionModel(*ALPHAS)


def _odometry(steps: int, step: float = 0.25, turn: float = 0.1) -> torch.Tensor:
    """A clean odometry path ``(T, 3)`` from START: drive ``step`` m, turning ``turn`` rad."""
    odom = [START.clone()]
    for _ in range(steps - 1):
        p = odom[-1]
        odom.append(torch.stack([p[0] + step * torch.cos(p[2]), p[1] + step * torch.sin(p[2]), wrap_angle(p[2] + turn)]))
    return torch.stack(odom)


def _observe(model: LandmarkModel, true: torch.Tensor, gen: torch.Generator) -> LandmarkObservation:
    """Every landmark's noisy (range, bearing) from each pose ``true (R, 3)``: ranges ``(R, K)``."""
    k = LANDMARKS.shape[0]
    r_hat, phi_hat, _ = model.predict(true, torch.arange(k))
    n = torch.randn(2, *r_hat.shape, generator=gen, dtype=torch.float64)
    return LandmarkObservation(r_hat + SIGMA_R * n[0], wrap_angle(phi_hat + SIGMA_PHI * n[1]), torch.arange(k))


def _simulate(runs: int, steps: int, seed: int = 0):
    """Odometry ``(T, 3)`` (shared), true poses ``(T, R, 3)`` with the start drawn from the
    initial belief ``N(START, INIT_COV)`` and the motion from the motion model, observations
    (``T`` of ranges ``(R, K)``)."""
    gen = torch.Generator().manual_seed(seed)
    model, motion = _model(), _motion()
    odom = _odometry(steps)
    z = torch.randn(runs, 3, generator=gen, dtype=torch.float64)
    true = [START + z @ torch.linalg.cholesky(INIT_COV).T]
    for t in range(1, steps):
        true.append(motion.sample(true[-1], odom[t - 1], odom[t], gen))
    true = torch.stack(true)
    true[..., 2] = wrap_angle(true[..., 2])
    return odom, true, [_observe(model, true[t], gen) for t in range(steps)]


def _row(obs: LandmarkObservation, r: int) -> LandmarkObservation:
    return LandmarkObservation(obs.ranges[r], obs.bearings[r], obs.correspondences)


# ------------------------------------------------------------------------------ the protocol
def _all_filters(model, motion):
    room = rectangular_room(6.0, 5.0, resolution=0.1)
    return [ParticleFilter(model, motion, 4000, grid=room, generator=torch.Generator().manual_seed(0),
                           dtype=torch.float64),
            HistogramFilter(model, motion, room, cell_size=0.2, heading_bins=36, samples=4,
                            generator=torch.Generator().manual_seed(0)),
            ExtendedKalmanFilter(model, motion), UnscentedKalmanFilter(model, motion)]


def _drive(filt: Filter, odom, observations, true) -> torch.Tensor:
    """The shared scenario, through the protocol's methods only."""
    filt.initialize_gaussian(START, INIT_COV)
    info = filt.update(observations[0])
    assert isinstance(info, UpdateInfo) and not info.reinitialized
    assert info.log_marginal is not None and math.isfinite(float(info.log_marginal))
    for t in range(1, len(odom)):
        filt.predict(odom[t - 1], odom[t])
        assert isinstance(filt.update(observations[t]), UpdateInfo)
    mean, cov = filt.estimate()
    assert mean.shape == (3,) and cov.shape == (3, 3)
    assert -1e-9 <= filt.fraction_within(true[-1], 0.3) <= 1.0 + 1e-9
    return mean.double()


def test_all_filters_implement_the_protocol_and_track_a_shared_scenario():
    odom, true, obs = _simulate(1, 5, seed=3)
    true = true[:, 0]
    obs = [_row(o, 0) for o in obs]
    model, motion = _model(), _motion()
    means = {}
    for filt in _all_filters(model, motion):
        assert isinstance(filt, Filter), type(filt).__name__
        means[type(filt).__name__] = mean = _drive(filt, odom, obs, true)
        err = float(torch.linalg.vector_norm(mean[:2] - true[-1, :2]))
        print(type(filt).__name__, "final error", err, "mean", mean.tolist())
        assert err < 0.2 and abs(float(wrap_angle(mean[2] - true[-1, 2]))) < 0.2  # the histogram: 10 deg bins
        # run: the same filtering from a fresh belief, one estimate per step
        filt.initialize_gaussian(START, INIT_COV)
        est = filt.run(odom, obs)
        assert est.shape == (len(odom), 3)
    assert not isinstance(object(), Filter)
    # the grid filters cover the whole map; a Gaussian cannot
    pf, hf, ekf, ukf = _all_filters(model, motion)
    for filt in (pf, hf):
        filt.initialize_uniform()
        assert filt.fraction_within(true[0], 0.3) < 0.05
    for filt in (ekf, ukf):
        with pytest.raises(NotImplementedError, match="uniform"):
            filt.initialize_uniform()


def test_histogram_initialize_gaussian_takes_a_covariance():
    model, motion = _model(), _motion()
    room = rectangular_room(6.0, 5.0, resolution=0.1)
    a = HistogramFilter(model, motion, room, cell_size=0.25, heading_bins=12)
    b = HistogramFilter(model, motion, room, cell_size=0.25, heading_bins=12)
    a.initialize_gaussian(START, std=(0.3, 0.2, 0.5))
    b.initialize_gaussian(START, torch.tensor([0.3, 0.2, 0.5]) ** 2)  # (3,) variances, as the PF
    assert torch.allclose(a.probabilities(), b.probabilities(), atol=1e-6)
    cov = torch.tensor([[0.09, 0.05, 0.0], [0.05, 0.09, 0.0], [0.0, 0.0, 0.25]])
    b.initialize_gaussian(START, cov)
    _, est = b.estimate()
    assert float(est[0, 1]) > 0.5 * 0.05  # the correlation is kept (cells blur it a little)
    with pytest.raises(ValueError, match="cov"):
        b.initialize_gaussian(START, [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="exactly one"):
        b.initialize_gaussian(START)


def test_gaussian_fraction_within_matches_monte_carlo():
    """The Gaussian filters' ``fraction_within`` (the global-localization success criterion):
    exact quadrature against 10^6 samples, for round, elongated and degenerate beliefs."""
    f = ExtendedKalmanFilter(_model(), _motion(), num_runs=4)
    cov = torch.tensor([[[0.04, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.01]],
                        [[0.2, 0.15, 0.0], [0.15, 0.2, 0.0], [0.0, 0.0, 0.01]],
                        [[1e-4, 0.0, 0.0], [0.0, 0.09, 0.0], [0.0, 0.0, 0.01]],
                        [[0.09, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    f.initialize_gaussian(START, cov)
    centre = START + torch.tensor([0.2, -0.1, 0.0], dtype=torch.float64)
    frac = f.fraction_within(centre, 0.3)
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(4, 1_000_000, 2, generator=gen, dtype=torch.float64)
    from gbptorch.filters.protocol import psd_factor

    pts = START[:2] + z @ psd_factor(cov[:, :2, :2]).transpose(-1, -2)
    mc = (torch.linalg.vector_norm(pts - centre[:2], dim=-1) <= 0.3).double().mean(-1)
    print("fraction within: quadrature", frac.tolist(), "Monte Carlo", mc.tolist())
    assert torch.allclose(frac, mc, atol=2e-3)
    one = ExtendedKalmanFilter(_model(), _motion())
    one.initialize_gaussian(START, cov[1])
    assert one.fraction_within(centre, 0.3) == pytest.approx(float(frac[1]), abs=1e-12)


# ------------------------------------------------------------------------------ Jacobians
def test_jacobians_match_finite_differences():
    model = _model(sensor_offset=(0.15, -0.05, 0.3))
    ekf = ExtendedKalmanFilter(model, _motion())
    gen = torch.Generator().manual_seed(0)
    poses = torch.rand(6, 3, generator=gen, dtype=torch.float64) * torch.tensor([5.0, 4.0, 2 * math.pi]) \
        + torch.tensor([0.5, 0.5, -math.pi])
    lm = LANDMARKS[torch.arange(6) % 5]
    lm = torch.cat([lm, torch.zeros(6, 1, dtype=torch.float64)], -1)
    h = ekf.measurement_jacobian(poses, lm)
    eps = 1e-6
    for j in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[j] = eps
        diff = ekf.measure(poses + d, lm) - ekf.measure(poses - d, lm)
        diff[:, 1] = wrap_angle(diff[:, 1])
        assert torch.allclose(h[..., j], diff / (2 * eps), atol=1e-7), j
    # h matches the landmark model's own prediction (sensor offset included)
    r_hat, phi_hat, _ = model.predict(poses, torch.arange(6) % 5)
    z = ekf.measure(poses, lm)
    assert torch.allclose(z[:, 0], r_hat.diagonal(), atol=1e-6)
    assert torch.allclose(wrap_angle(z[:, 1] - phi_hat.diagonal()), torch.zeros(6, dtype=torch.float64), atol=1e-6)
    # motion: G = dg/dx, V = dg/du
    u = torch.tensor([[0.3, 0.5, -0.2], [-0.4, -0.3, 0.1], [0.0, 0.01, 1.0], [1.2, 2.0, -1.5], [0.1, 0.0, 0.0],
                      [-1.0, 0.7, 3.0]], dtype=torch.float64)
    g, v = ekf.motion_jacobians(poses, *u.unbind(-1))
    for j in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[j] = eps
        for jac, f in ((g, lambda dd: ekf.motion_function(poses + dd, *u.unbind(-1))),
                       (v, lambda dd: ekf.motion_function(poses, *(u + dd).unbind(-1)))):
            diff = f(d) - f(-d)
            diff[:, 2] = wrap_angle(diff[:, 2])
            assert torch.allclose(jac[..., j], diff / (2 * eps), atol=1e-7), j


def test_ekf_prediction_matches_the_sampled_motion_model():
    """Small noise: G cov G^T + V M V^T is the covariance of the motion model's samples (the
    alphas enter in the (rot1, trans, rot2) parametrisation, as the particle filter's sampler)."""
    motion = OdometryMotionModel(0.002, 0.001, 0.002, 0.001)
    ekf = ExtendedKalmanFilter(_model(), motion)
    cov0 = torch.diag(torch.tensor([0.02, 0.03, 0.01], dtype=torch.float64) ** 2)
    ekf.initialize_gaussian(START, cov0)
    odom_prev, odom_now = torch.tensor([1.0, 2.0, 0.5]), torch.tensor([1.3, 2.4, 1.2])
    ekf.predict(odom_prev, odom_now)
    mean, cov = ekf.estimate()
    gen = torch.Generator().manual_seed(0)
    n = 400_000
    x0 = START + torch.randn(n, 3, generator=gen, dtype=torch.float64) @ torch.linalg.cholesky(cov0).T
    x1 = motion.sample(x0, odom_prev.double(), odom_now.double(), gen)
    d = x1 - mean
    d[:, 2] = wrap_angle(d[:, 2])
    mc_mean, mc_cov = d.mean(0), d.T @ d / n
    sd = cov.diagonal().sqrt()
    assert (mc_mean.abs() / sd).max() < 0.02
    assert torch.allclose(mc_cov / (sd[:, None] * sd[None]), cov / (sd[:, None] * sd[None]), atol=0.02)


@pytest.mark.parametrize("scale", [0.1])
def test_ukf_matches_ekf_at_small_noise(scale):
    """With small uncertainty both linearisations are accurate: the UKF's mean and covariance
    agree with the EKF's (means to 2 % of a standard deviation, covariances to 3 %)."""
    gen = torch.Generator().manual_seed(1)
    model, motion = _model(), OdometryMotionModel(*(a * scale ** 2 for a in ALPHAS))
    ekf, ukf = ExtendedKalmanFilter(model, motion), UnscentedKalmanFilter(model, motion)
    odom = _odometry(6)
    cov0 = INIT_COV * scale ** 2
    for f in (ekf, ukf):
        f.initialize_gaussian(START, cov0)
    true = START.clone()
    for t in range(6):
        if t:
            true = motion.sample(true[None], odom[t - 1], odom[t], gen)[0]
            for f in (ekf, ukf):
                f.predict(odom[t - 1], odom[t])
            (me, ce), (mu, cu) = ekf.estimate(), ukf.estimate()
            sd = ce.diagonal().sqrt()
            assert ((me - mu).abs() / sd).max() < 0.02, t
            assert torch.allclose(cu / (sd[:, None] * sd[None]), ce / (sd[:, None] * sd[None]), atol=0.03), t
        obs = _observe(model, true[None], gen)
        ie, iu = ekf.update(_row(obs, 0)), ukf.update(_row(obs, 0))
        (me, ce), (mu, cu) = ekf.estimate(), ukf.estimate()
        sd = ce.diagonal().sqrt()
        assert ((me - mu).abs() / sd).max() < 0.02, t
        assert torch.allclose(cu / (sd[:, None] * sd[None]), ce / (sd[:, None] * sd[None]), atol=0.03), t
        assert abs(ie.log_marginal - iu.log_marginal) < 0.05


def test_ekf_update_is_the_kalman_update_of_the_linearised_model():
    """One feature: the EKF's mean and covariance (Joseph form) are the textbook Kalman update
    ``K = P H^T S^-1`` of the model linearised at the mean, and its log marginal is
    ``log N(nu; 0, S = H P H^T + Q)`` (torch's MultivariateNormal), its NIS ``nu^T S^-1 nu``."""
    model = _model()
    ekf = ExtendedKalmanFilter(model, _motion())
    ekf.initialize_gaussian(START, INIT_COV)
    obs = _observe(model, START[None], torch.Generator().manual_seed(0)).select(torch.tensor([0]))
    lm = torch.cat([LANDMARKS[0], torch.zeros(1, dtype=torch.float64)])[None]
    h = ekf.measurement_jacobian(START[None], lm)[0]
    nu = torch.stack([obs.ranges[0, 0], obs.bearings[0, 0]]) - ekf.measure(START[None], lm)[0]
    nu[1] = wrap_angle(nu[1])
    q = torch.diag(torch.stack([model.sigma_r, model.sigma_phi]).double() ** 2)  # the model's (float32) noise
    s = h @ INIT_COV @ h.T + q
    k = INIT_COV @ h.T @ torch.linalg.inv(s)
    info = ekf.update(_row(obs, 0))
    mean, cov = ekf.estimate()
    assert torch.allclose(mean, START + k @ nu, atol=1e-12)
    assert torch.allclose(cov, INIT_COV - k @ s @ k.T, atol=1e-12)
    ref = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64), s).log_prob(nu)
    assert info.log_marginal == pytest.approx(float(ref), abs=1e-10)
    assert float(info.nis) == pytest.approx(float(nu @ torch.linalg.solve(s, nu)), rel=1e-10)


# ------------------------------------------------------------------------------ against the PF
@pytest.mark.parametrize("cls", GAUSSIAN)
def test_gaussian_filters_agree_with_a_particle_filter_on_a_landmark_map(cls):
    """3 runs of 12 steps: after every update the Gaussian filter's mean lies within 0.4
    standard deviations (Mahalanobis distance under its own covariance; 0.1 on the median) of
    the mean of a 20000-particle filter, and its standard deviations within 25 % of the
    particles'. Measured (seed 5): worst 0.24 (EKF) / 0.25 (UKF) standard deviations, std
    ratios within 11 %; the particle filter's own Monte Carlo error is ~0.03 (ESS >= 900), the
    rest is the Gaussian approximation of a bearing-only-nonlinear posterior."""
    steps, runs = 12, 3
    odom, true, obs = _simulate(runs, steps, seed=5)
    model, motion = _model(), _motion()
    dists, worst_sd = [], 0.0
    for r in range(runs):
        # the plain Bayes filter (local_share=0: no defensive moves, which widen the posterior)
        pf = ParticleFilter(model, motion, 20000, generator=torch.Generator().manual_seed(r), dtype=torch.float64,
                            local_share=0.0)
        pf.initialize_gaussian(START, INIT_COV)
        est_pf = []
        for t in range(steps):
            if t:
                pf.predict(odom[t - 1], odom[t])
            pf.update(_row(obs[t], r))
            est_pf.append(pf.estimate())
        g_r = cls(model, motion)
        g_r.initialize_gaussian(START, INIT_COV)
        for t in range(steps):
            if t:
                g_r.predict(odom[t - 1], odom[t])
            g_r.update(_row(obs[t], r))
            m, c = g_r.estimate()
            mp, cp = est_pf[t]
            d = m - mp
            d[2] = wrap_angle(d[2])
            maha = float(d @ torch.linalg.solve(c, d)) ** 0.5
            ratio = (c.diagonal() / cp.diagonal()).sqrt()
            dists.append(maha)
            worst_sd = max(worst_sd, float((ratio - 1).abs().max()))
    dists = torch.tensor(dists)
    print(cls.__name__, "Mahalanobis distance to the PF mean: worst", float(dists.max()), "median",
          float(dists.median()), "; worst std ratio - 1", worst_sd)
    assert float(dists.max()) < 0.4 and float(dists.median()) < 0.1
    assert worst_sd < 0.25


@pytest.mark.parametrize("cls", GAUSSIAN)
def test_nees_is_chi_square_consistent(cls):
    """200 runs of 20 steps from the filter's own initial belief and models: the mean NEES over
    the runs at every step lies inside the two-sided chi-square(3 R) / R bounds (0.1 % in all,
    Bonferroni over the steps); its time average is close to 3."""
    runs, steps = 200, 20
    odom, true, obs = _simulate(runs, steps, seed=11)
    f = cls(_model(), _motion(), num_runs=runs)
    f.initialize_gaussian(START, INIT_COV)
    alpha = 0.001 / (steps + 1)
    lo, hi = (stats.chi2.ppf([alpha / 2, 1 - alpha / 2], 3 * runs) / runs).tolist()
    means = [float(f.nees(true[0]).mean())]
    for t in range(steps):
        if t:
            f.predict(odom[t - 1], odom[t])
        f.update(obs[t])
        means.append(float(f.nees(true[t]).mean()))
    print(cls.__name__, "mean NEES per step", [round(m, 2) for m in means], "bounds", lo, hi)
    assert all(lo <= m <= hi for m in means), means
    assert 2.7 < sum(means) / len(means) < 3.3


# ------------------------------------------------------------------------------ batching
@pytest.mark.parametrize("cls", GAUSSIAN)
def test_batched_equals_looped(cls):
    runs, steps = 4, 6
    odom, true, obs = _simulate(runs, steps, seed=2)
    gen = torch.Generator().manual_seed(9)
    odom_r = odom[:, None, :] + 0.01 * torch.randn(steps, runs, 3, generator=gen, dtype=torch.float64)  # per run
    means0 = START + 0.05 * torch.randn(runs, 3, generator=gen, dtype=torch.float64)
    obs[3].ranges[1, 2] = math.nan  # a missing observation in one run only
    b = cls(_model(), _motion(), num_runs=runs)
    b.initialize_gaussian(means0, INIT_COV)
    est_b = b.run(odom_r, obs)
    assert est_b.shape == (steps, runs, 3)
    info_b = b.last_update
    for r in range(runs):
        f = cls(_model(), _motion())
        f.initialize_gaussian(means0[r], INIT_COV)
        est = f.run(odom_r[:, r], [_row(o, r) for o in obs])
        assert torch.allclose(est, est_b[:, r], atol=1e-12, rtol=0), r
        assert torch.allclose(f.estimate()[1], b.estimate()[1][r], atol=1e-12, rtol=0)
        assert f.last_update.log_marginal == pytest.approx(float(info_b.log_marginal[r]), abs=1e-10)


@pytest.mark.parametrize("cls", GAUSSIAN)
def test_invalid_observations_are_skipped(cls):
    model = _model()
    obs = _observe(model, START[None], torch.Generator().manual_seed(0))
    a, b = cls(model, _motion()), cls(model, _motion())
    for f in (a, b):
        f.initialize_gaussian(START, INIT_COV)
    r = obs.ranges.clone()
    r[0, 1] = math.nan
    ia = a.update(LandmarkObservation(r[0], obs.bearings[0], obs.correspondences))
    ib = b.update(_row(obs, 0).select(torch.tensor([0, 2, 3, 4])))
    assert ia.num_observations == ib.num_observations == 4
    assert torch.allclose(a.estimate()[0], b.estimate()[0], atol=1e-12)
    assert ia.log_marginal == pytest.approx(ib.log_marginal, abs=1e-10)


# ------------------------------------------------------------------------------ angles, errors
@pytest.mark.parametrize("cls", GAUSSIAN)
def test_angles_are_wrapped_across_the_seam(cls):
    """A robot at heading ~pi turning across the seam, seeing a landmark right behind... its
    bearing ~±pi: the innovation is wrapped (a small correction, not 2 pi)."""
    model = _model()
    f = cls(model, _motion())
    f.initialize_gaussian([3.0, 2.5, math.pi - 0.02], [0.05 ** 2, 0.05 ** 2, 0.05 ** 2])
    f.predict([0.0, 0.0, 0.0], [0.0, 0.0, 0.05])  # rotate in place across +pi
    mean, _ = f.estimate()
    assert -math.pi <= float(mean[2]) < math.pi
    assert float(mean[2]) == pytest.approx(-math.pi + 0.03, abs=1e-6)
    true = torch.tensor([[3.0, 2.5, -math.pi + 0.03]], dtype=torch.float64)
    # landmark 4 is at (3.0, 2.5) itself (skipped); use a landmark straight behind: bearing ~ ±pi
    lm = LandmarkModel(torch.tensor([[4.5, 2.5]]), sigma_r=SIGMA_R, sigma_phi=SIGMA_PHI, sigma_s=None).double()
    g = cls(lm, _motion())
    g.initialize_gaussian(mean, [0.05 ** 2, 0.05 ** 2, 0.05 ** 2])
    r_hat, phi_hat, _ = lm.predict(true, torch.tensor([0]))
    assert abs(float(phi_hat)) > math.pi - 0.1
    obs = LandmarkObservation(r_hat[0], wrap_angle(phi_hat[0] - 0.04), torch.tensor([0]))  # across the seam
    g.update(obs)
    m2, _ = g.estimate()
    assert -math.pi <= float(m2[2]) < math.pi
    assert abs(float(wrap_angle(m2[2] - mean[2]))) < 0.05  # a small correction, not 2 pi
    assert float(g.last_update.nis) < 5.0


def test_bad_inputs_raise_clear_errors():
    from gbptorch.models import LikelihoodFieldModel
    from gbptorch.scans import LaserScan, beam_angles

    model, motion = _model(), _motion()
    room = rectangular_room(6.0, 5.0, resolution=0.1)
    with pytest.raises(TypeError, match="LandmarkModel"):
        ExtendedKalmanFilter(LikelihoodFieldModel(room), motion)
    with pytest.raises(ValueError, match="z_det"):
        ExtendedKalmanFilter(LandmarkModel(LANDMARKS, z_det=0.9, r_max=10.0, sigma_s=None), motion)
    with pytest.raises(ValueError, match="num_runs"):
        UnscentedKalmanFilter(model, motion, num_runs=0)
    with pytest.raises(ValueError, match="alpha"):
        UnscentedKalmanFilter(model, motion, alpha=0.0)
    f = ExtendedKalmanFilter(model, motion, num_runs=2)
    obs = _observe(model, START[None].expand(2, 3), torch.Generator().manual_seed(0))
    with pytest.raises(RuntimeError, match="initialize_gaussian"):
        f.update(obs)
    with pytest.raises(ValueError, match="mean"):
        f.initialize_gaussian([math.nan, 0.0, 0.0], INIT_COV)
    with pytest.raises(ValueError, match="mean"):
        f.initialize_gaussian(torch.zeros(3, 3), INIT_COV)
    with pytest.raises(ValueError, match="cov"):
        f.initialize_gaussian(START, [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="cov"):
        f.initialize_gaussian(START, torch.eye(2))
    f.initialize_gaussian(START, INIT_COV)
    with pytest.raises(ValueError, match="odom_now"):
        f.predict(torch.zeros(3), torch.tensor([math.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="odom_prev"):
        f.predict(torch.zeros(3, 3), torch.zeros(3))
    with pytest.raises(TypeError, match="LandmarkObservation"):
        f.update(LaserScan(torch.ones(5), beam_angles(5), 0.0, 10.0))
    with pytest.raises(ValueError, match="one row per run"):
        f.update(LandmarkObservation(torch.ones(3, 2), torch.zeros(3, 2), torch.tensor([0, 1])))
    with pytest.raises(ValueError, match="out of range"):
        f.update(LandmarkObservation(torch.ones(1), torch.zeros(1), torch.tensor([7])))
    assert torch.isfinite(f.estimate()[0]).all()
