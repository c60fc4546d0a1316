"""Odometry motion model: sampler and density agree; exact without noise; backwards motion."""

import math

import pytest
import torch

from gbptorch.geometry import compose, relative, wrap_angle
from gbptorch.motion import OdometryMotionModel, compose_increment, decompose_odometry, fit_motion_noise

D = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("odom_now", [(0.3, 0.1, 0.4), (-0.25, 0.05, -0.2), (0.0, 0.0, 0.6), (1.0, -0.5, 2.5)])
def test_zero_noise_is_exact_increment(odom_now):
    m = OdometryMotionModel(0.0, 0.0, 0.0, 0.0)
    odom_prev = torch.tensor([2.0, -1.0, 0.7], dtype=D)
    odom_now = compose(odom_prev, torch.tensor(odom_now, dtype=D))
    poses = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, -3.0], [-4.0, 0.5, 3.1]], dtype=D)
    out = m.sample(poses, odom_prev, odom_now, _gen())
    expected = compose(poses, relative(odom_prev, odom_now))
    assert torch.allclose(out[:, :2], expected[:, :2], atol=1e-9)
    assert torch.allclose(wrap_angle(out[:, 2] - expected[:, 2]), torch.zeros(3, dtype=D), atol=1e-9)


def test_decomposition_rules():
    prev = torch.tensor([0.0, 0.0, 0.3], dtype=D)
    # backwards: drive 0.4 m backwards with a small turn
    now = compose(prev, torch.tensor([-0.4, 0.02, 0.1], dtype=D))
    r1, t, r2 = decompose_odometry(prev, now)
    assert t < 0 and abs(float(r1)) < 0.1 and abs(float(t) + math.hypot(0.4, 0.02)) < 1e-12
    assert torch.allclose(compose_increment(prev, r1, t, r2), now, atol=1e-12)
    # pure rotation: everything in rot2
    now = torch.tensor([0.001, 0.0, 1.0], dtype=D)
    r1, t, r2 = decompose_odometry(prev, now)
    assert float(r1) == 0.0 and abs(float(r2) - 0.7) < 1e-12


def test_backwards_motion_pose_and_noise_scale():
    # driving straight backwards: with translation-only alphas there is no heading noise from rot1
    m = OdometryMotionModel(alpha1=0.2, alpha2=0.0, alpha3=0.0, alpha4=0.0)
    prev = torch.tensor([0.0, 0.0, 0.0], dtype=D)
    now = torch.tensor([-0.5, 0.0, 0.0], dtype=D)
    poses = torch.tensor([[1.0, 1.0, math.pi / 2]], dtype=D).repeat(1000, 1)
    out = m.sample(poses, prev, now, _gen(1))
    # rot1 = rot2 = 0 after the flip: alpha1 rot^2 = 0, so the result is exact: (1, 0.5, pi/2)
    assert torch.allclose(out, torch.tensor([[1.0, 0.5, math.pi / 2]], dtype=D).expand(1000, 3), atol=1e-12)


def _grid(prev, now, m, n=(81, 81, 120), pad=0.6, around_start=False):
    # 81 x 81 x 120 nodes: the integrals of the cases below are within 0.004 of 1 (as at 121 x 121 x
    # 180, a sixth of the cost), the moments within 2e-4 of the finer grid's. around_start: centred
    # on the start pose (both the forward and the reversed end poses inside)
    inc = relative(prev, now)
    c = prev if around_start else compose(prev, inc)
    # grid nodes offset by a third of a cell from the start pose: the pose-space density has an
    # integrable 1/|trans| singularity there
    xs = torch.linspace(float(c[0]) - pad, float(c[0]) + pad, n[0], dtype=D) + pad / (3 * (n[0] - 1))
    ys = torch.linspace(float(c[1]) - pad, float(c[1]) + pad, n[1], dtype=D) + pad / (3 * (n[1] - 1))
    ts = torch.linspace(-math.pi, math.pi, n[2] + 1, dtype=D)[:-1]
    X, Y, T = torch.meshgrid(xs, ys, ts, indexing="ij")
    P = torch.stack([X, Y, T], -1).reshape(-1, 3)
    vol = float((xs[1] - xs[0]) * (ys[1] - ys[0]) * (ts[1] - ts[0]))
    return P, vol


@pytest.mark.parametrize("odom_now,min_var,reverse", [((0.3, 0.1, 0.4), 0.0, 0.0), ((-0.3, 0.05, 0.2), 0.0, 0.0),
                                                       ((0.0, 0.0, 0.5), 1e-2, 0.0), ((0.3, 0.1, 0.4), 0.0, 0.3),
                                                       ((-0.3, 0.05, 0.2), 1e-3, 1.0)])
def test_density_integrates_to_one(odom_now, min_var, reverse):
    # a rotation in place is degenerate without a variance floor (rot1 := 0 exactly)
    m = OdometryMotionModel(0.05, 0.05, 0.05, 0.05, min_var=min_var, reverse_probability=reverse)
    prev = torch.zeros(3, dtype=D)
    now = torch.tensor(odom_now, dtype=D)
    P, vol = _grid(prev, now, m, pad=0.9 if reverse else 0.6, around_start=reverse > 0)
    ld = m.log_density(P, torch.zeros_like(P), prev, now)
    assert torch.isfinite(ld).all()
    assert abs(float(ld.exp().sum()) * vol - 1.0) < 0.02


def test_sample_moments_match_density():
    """Mean and covariance of the sampled poses equal those of the density on a grid, and the
    sample's mean log-density equals the density's negative entropy."""
    m = OdometryMotionModel(0.05, 0.05, 0.05, 0.05)
    prev = torch.zeros(3, dtype=D)
    now = torch.tensor([0.3, 0.1, 0.4], dtype=D)
    P, vol = _grid(prev, now, m)
    ld = m.log_density(P, torch.zeros_like(P), prev, now)
    w = ld.exp() * vol
    w = w / w.sum()
    mean_d = (w[:, None] * P).sum(0)
    dev_d = P - mean_d
    cov_d = (w[:, None] * dev_d).T @ dev_d
    neg_entropy = float((w * ld).sum())

    s = m.sample(torch.zeros(200_000, 3, dtype=D), prev, now, _gen(2))
    mean_s = s.mean(0)
    cov_s = torch.cov(s.T)
    assert torch.allclose(mean_s, mean_d, atol=3e-3)
    assert torch.allclose(cov_s, cov_d, atol=1e-3, rtol=0.05)
    ld_s = m.log_density(s, torch.zeros_like(s), prev, now)
    assert abs(float(ld_s.mean()) - neg_entropy) < 0.05


def test_trans_marginal_ks():
    """The sampled translation is N(trans, alpha3 trans^2 + alpha4 (rot1^2 + rot2^2)) (KS test)."""
    m = OdometryMotionModel(0.02, 0.03, 0.04, 0.05)
    prev = torch.tensor([1.0, 2.0, 0.5], dtype=D)
    inc = torch.tensor([0.4, 0.1, 0.3], dtype=D)
    now = compose(prev, inc)
    r1, t, r2 = decompose_odometry(prev, now)
    std = math.sqrt(0.04 * float(t) ** 2 + 0.05 * (float(r1) ** 2 + float(r2) ** 2))
    poses = torch.zeros(20_000, 3, dtype=D)
    s = m.sample(poses, prev, now, _gen(3))
    _, ts, _ = decompose_odometry(poses, s, eps=0.0)
    z = torch.sort((ts - t) / std).values
    cdf = 0.5 * (1 + torch.erf(z / math.sqrt(2)))
    emp = torch.arange(1, z.numel() + 1, dtype=D) / z.numel()
    ks = float((cdf - emp).abs().max())
    assert ks < 1.63 / math.sqrt(z.numel())  # 1 % level


def test_increment_space_is_book_product():
    m = OdometryMotionModel(0.1, 0.1, 0.1, 0.1)
    prev = torch.zeros(3, dtype=D)
    now = torch.tensor([0.5, 0.0, 0.0], dtype=D)
    ld = m.log_density(now[None], prev[None], prev, now, space="increment")
    var_r, var_t = 0.1 * 0.25, 0.1 * 0.25
    expected = -0.5 * (2 * math.log(2 * math.pi * var_r) + math.log(2 * math.pi * var_t))
    assert abs(float(ld) - expected) < 1e-9


def test_generator_determinism_and_batching():
    m = OdometryMotionModel(0.1, 0.1, 0.1, 0.1)
    poses = torch.randn(50, 3, generator=_gen(4))
    a = m.sample(poses, torch.zeros(3), torch.tensor([0.2, 0.0, 0.1]), _gen(5))
    b = m.sample(poses, torch.zeros(3), torch.tensor([0.2, 0.0, 0.1]), _gen(5))
    assert torch.equal(a, b) and a.dtype == torch.float32


def test_bad_alphas():
    with pytest.raises(ValueError):
        OdometryMotionModel(-1.0, 0.0, 0.0, 0.0)


# ------------------------------------------------------------------------------ Student-t noise
def test_student_t_increment_density_is_scipy_multivariate_t():
    from scipy.stats import multivariate_t

    m = OdometryMotionModel(0.05, 0.02, 0.03, 0.04, min_var=1e-4, dof=3.5)
    prev = torch.zeros(3, dtype=D)
    now = torch.tensor([0.4, 0.1, 0.3], dtype=D)
    r1, t, r2 = (float(v) for v in decompose_odometry(prev, now))
    v_r1 = 0.05 * r1 ** 2 + 0.02 * t ** 2 + 1e-4
    v_t = 0.03 * t ** 2 + 0.04 * (r1 ** 2 + r2 ** 2) + 1e-4
    v_r2 = 0.05 * r2 ** 2 + 0.02 * t ** 2 + 1e-4
    g = _gen(6)
    inc = torch.tensor([r1, t, r2], dtype=D) + 0.3 * torch.randn(20, 3, generator=g, dtype=D)
    ends = compose_increment(prev.expand(20, 3), inc[:, 0], inc[:, 1], inc[:, 2])
    ld = m.log_density(ends, prev.expand(20, 3), prev, now, space="increment")
    ref = multivariate_t(loc=[r1, t, r2], shape=[v_r1, v_t, v_r2], df=3.5).logpdf(inc.numpy())
    assert torch.allclose(ld, torch.as_tensor(ref), atol=1e-8)


def test_student_t_sampler_matches_its_density():
    """The sampled translation's standardised residual is Student-t with ``dof`` (KS test), and
    the heavy tails are real: far more mass beyond 4 sigma than the Gaussian's."""
    from scipy.stats import t as student_t

    dof = 3.0
    m = OdometryMotionModel(0.02, 0.03, 0.04, 0.05, dof=dof)
    prev = torch.tensor([1.0, 2.0, 0.5], dtype=D)
    now = compose(prev, torch.tensor([0.4, 0.1, 0.3], dtype=D))
    r1, t, r2 = decompose_odometry(prev, now)
    std = math.sqrt(0.04 * float(t) ** 2 + 0.05 * (float(r1) ** 2 + float(r2) ** 2))
    poses = torch.zeros(20_000, 3, dtype=D)
    s = m.sample(poses, prev, now, _gen(7))
    _, ts, _ = decompose_odometry(poses, s, eps=0.0)
    z = torch.sort((ts - t) / std).values
    emp = torch.arange(1, z.numel() + 1, dtype=D) / z.numel()
    ks = float((torch.as_tensor(student_t.cdf(z.numpy(), dof)) - emp).abs().max())
    assert ks < 1.63 / math.sqrt(z.numel())
    assert float((z.abs() > 4).double().mean()) > 20 * 6.3e-5  # Gaussian: P(|z| > 4) = 6.3e-5


def test_fit_motion_noise_recovers_alphas_and_tails():
    g = _gen(8)
    truth = OdometryMotionModel(0.02, 0.01, 0.03, 0.01, min_var=1e-4, dof=3.0)
    T = 3000
    k = torch.arange(T, dtype=D)
    odo = torch.stack([0.3 * k, 0.2 * torch.sin(0.05 * k), 0.4 * torch.sin(0.1 * k)], -1)
    ref = [torch.zeros(1, 3, dtype=D)]
    for i in range(1, T):
        ref.append(truth.sample(ref[-1], odo[i - 1], odo[i], g))
    fit = fit_motion_noise(odo, torch.cat(ref))
    assert fit.dof is not None and 2.0 < fit.dof < 4.5, fit
    assert 0.02 < fit.alpha3 < 0.045 and 0.012 < fit.alpha1 < 0.03, fit
    gauss = OdometryMotionModel(0.02, 0.01, 0.03, 0.01, min_var=1e-4)
    ref = [torch.zeros(1, 3, dtype=D)]
    for i in range(1, T):
        ref.append(gauss.sample(ref[-1], odo[i - 1], odo[i], g))
    dof = fit_motion_noise(odo, torch.cat(ref)).dof  # Gaussian noise: no (or very light) tails
    assert dof is None or dof > 30, dof


def test_reversed_steps_sampler_matches_density():
    """With ``reverse_probability = w`` a share ``w`` of the samples moves against the odometry
    (binomial 99.9 % bounds), each half as the density says: the density's mass on the reversed
    half-plane is ``w`` too, and the samples' mean log-density is the density's negative entropy."""
    w = 0.3
    m = OdometryMotionModel(0.02, 0.02, 0.02, 0.02, reverse_probability=w)
    prev = torch.tensor([1.0, -2.0, 0.7], dtype=D)
    now = compose(prev, torch.tensor([0.4, 0.05, 0.2], dtype=D))
    n = 100_000
    s = m.sample(prev.expand(n, 3).clone(), prev, now, _gen(11))
    along = relative(prev.expand(n, 3), s)[:, 0]
    share = float((along < 0).double().mean())
    assert abs(share - w) < 3.3 * math.sqrt(w * (1 - w) / n), share
    # the plain model draws the same noise (no reversal draws at w = 0) and never goes back here
    plain = OdometryMotionModel(0.02, 0.02, 0.02, 0.02).sample(prev.expand(n, 3).clone(), prev, now, _gen(11))
    assert float((relative(prev.expand(n, 3), plain)[:, 0] < 0).double().mean()) < 1e-3
    P, vol = _grid(prev, now, m, pad=0.9, around_start=True)
    ld = m.log_density(P, prev.expand_as(P), prev, now)
    mass = ld.exp() * vol
    back = relative(prev.expand_as(P), P)[:, 0] < 0
    assert abs(float(mass[back].sum()) / float(mass.sum()) - w) < 0.01
    neg_entropy = float((mass / mass.sum() * ld).sum())
    assert abs(float(m.log_density(s, prev.expand_as(s), prev, now).mean()) - neg_entropy) < 0.05


def test_fit_motion_noise_learns_the_reversed_share():
    """An odometry that reports 5 % of its steps with the wrong sign: the fit finds that share and
    the noise of the others; an odometry that is right about its sign gets ``0``."""
    g = _gen(9)
    T = 3000
    k = torch.arange(T, dtype=D)
    odo = torch.stack([0.3 * k, 0.2 * torch.sin(0.05 * k), 0.4 * torch.sin(0.1 * k)], -1)
    for w, lo, hi in ((0.05, 0.035, 0.07), (0.0, 0.0, 0.0)):
        truth = OdometryMotionModel(0.02, 0.01, 0.03, 0.01, min_var=1e-4, reverse_probability=w)
        ref = [torch.zeros(1, 3, dtype=D)]
        for i in range(1, T):
            ref.append(truth.sample(ref[-1], odo[i - 1], odo[i], g))
        fit = fit_motion_noise(odo, torch.cat(ref))
        assert lo <= fit.reverse_probability <= hi, (w, fit)
        assert 0.02 < fit.alpha3 < 0.045, fit
        assert fit.dof is None or fit.dof > 10, fit  # the reversed steps are not taken for heavy tails


def test_bad_reverse_probability():
    for bad in (-0.1, 1.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="reverse_probability"):
            OdometryMotionModel(reverse_probability=bad)
    for bad in (True, "0.1", None):
        with pytest.raises(TypeError, match="reverse_probability"):
            OdometryMotionModel(reverse_probability=bad)
    with pytest.raises(TypeError, match="reversal"):
        fit_motion_noise(torch.zeros(6, 3), torch.zeros(6, 3), reversal="False")


def test_no_reversed_steps_draw_no_extra_random_numbers():
    """``reverse_probability=0`` draws exactly the Gaussian noise (seeded runs of the plain model
    repeat); a positive share draws one uniform per particle more."""
    prev, now = torch.zeros(3, dtype=D), torch.tensor([0.4, 0.1, 0.2], dtype=D)
    poses = torch.zeros(50, 3, dtype=D)
    for w, extra in ((0.0, 0), (0.2, 1)):
        g = _gen(5)
        OdometryMotionModel(0.02, 0.02, 0.02, 0.02, reverse_probability=w).sample(poses, prev, now, g)
        ref = _gen(5)
        torch.randn(50, 3, generator=ref, dtype=D)
        if extra:
            torch.rand(50, generator=ref, dtype=D)
        assert torch.equal(g.get_state(), ref.get_state()), w


def test_fit_warns_when_most_steps_are_reversed():
    g = _gen(12)
    T = 400
    k = torch.arange(T, dtype=D)
    odo = torch.stack([0.3 * k, 0.2 * torch.sin(0.05 * k), 0.4 * torch.sin(0.1 * k)], -1)
    truth = OdometryMotionModel(0.02, 0.01, 0.03, 0.01, min_var=1e-4, reverse_probability=0.9)
    ref = [torch.zeros(1, 3, dtype=D)]
    for i in range(1, T):
        ref.append(truth.sample(ref[-1], odo[i - 1], odo[i], g))
    with pytest.warns(RuntimeWarning, match="wrong sign on at least half"):
        fit = fit_motion_noise(odo, torch.cat(ref))
    assert fit.reverse_probability == pytest.approx(0.5)


def test_bad_dof():
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="dof"):
            OdometryMotionModel(dof=bad)
