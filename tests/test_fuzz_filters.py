"""Fuzz and regression tests of the filters: weights normalised exactly at huge
log-likelihoods, histogram motion updates for any motion, NaN / +inf log-likelihoods treated alike
by both filters, and bad inputs rejected where they enter (odometry, initial means and
covariances, particles, KLD settings) with a ValueError naming the argument.

Every test here failed on the code before the fix (float32 cancellation, crashes, silent
acceptance); two parametrized cases are controls that already passed (a heading blur narrower
than the circle, ``epsilon=0``)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from gbptorch.filters import HistogramFilter, ParticleFilter
from gbptorch.filters.resampling import effective_sample_size, normalize_log_weights
from gbptorch.filters.checks import DegenerateUpdateWarning
from gbptorch.maps.synthetic import rectangular_room
from gbptorch.models import MeasurementModel
from gbptorch.motion import OdometryMotionModel


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


HUGE = [-1e7, -1e8, -1e30]


class _TableModel(MeasurementModel):
    """Test-only model: the log-likelihood of pose ``i`` (P, 3) is ``f(poses)``, the same for a
    point (``log_likelihood``) and a histogram cell (``region_log_likelihood`` at the cell's
    centre), so both filters see the same numbers. ``f`` returns ``(P,)`` in any float dtype."""

    def __init__(self, f):
        super().__init__()
        self.f = f

    def log_likelihood(self, scan, poses):
        return self.f(poses)

    def region_log_likelihood(self, scan, poses, extent, samples=32, generator=None, region="uniform"):
        return self.f(poses)


def _reference_weights(log_w0: torch.Tensor, ll: torch.Tensor) -> torch.Tensor:
    """Exact float64 posterior weights (softmax subtracts the maximum first); NaN / +inf are
    invalid (weight 0)."""
    ll = ll.to(torch.float64)
    ll = torch.where(torch.isfinite(ll) | torch.isneginf(ll), ll, torch.full_like(ll, -math.inf))
    return torch.softmax(log_w0.to(torch.float64) + ll, dim=0)


def _ll_from_values(values: torch.Tensor):
    """A model returning ``values (P,)`` (its dtype) for the filter's particles, in order."""
    return _TableModel(lambda poses: values.clone())


def _pf_with_ll(values: torch.Tensor, seed=0) -> tuple[ParticleFilter, torch.Tensor]:
    n = values.shape[0]
    pf = ParticleFilter(_ll_from_values(values), OdometryMotionModel(), n, generator=_gen(seed), ess_threshold=0.0)
    pf.initialize_gaussian([0.0, 0.0, 0.0], [1.0, 1.0, 0.1])
    # non-uniform prior weights, as after a few updates without resampling
    pf.log_weights = torch.log(torch.linspace(0.5, 1.5, n))
    prior = normalize_log_weights(pf.log_weights.double())
    return pf, prior


def _assert_normalised(w: torch.Tensor, ess: float, n: int, ref: torch.Tensor) -> None:
    total = float(w.double().sum())
    assert abs(total - 1.0) < 1e-6, total
    assert 1.0 <= ess <= n, (ess, n)
    torch.testing.assert_close(w.double(), ref, atol=1e-6, rtol=0)
    ref_ess = float(1.0 / (ref ** 2).sum())
    assert abs(ess - ref_ess) <= 1e-5 * ref_ess, (ess, ref_ess)


# ------------------------------------------------------------------------------ 1. normalisation
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("base", HUGE)
def test_particle_weights_sum_to_one_at_huge_log_likelihoods(base, dtype):
    """Log-likelihoods ``base + [0, 6)``: float32 cancellation made the weights sum to 1.35 at
    -1e7 (ESS 44,430 of 200 at -1e8, weights of 1 each at -1e30)."""
    n = 200
    values = (base + 6.0 * torch.rand(n, generator=_gen(1), dtype=torch.float64)).to(dtype)
    pf, prior = _pf_with_ll(values)
    info = pf.update(None, resample_if_needed=False)
    assert not info.reinitialized
    _assert_normalised(pf.weights, info.ess, n, _reference_weights(prior, values))
    assert 1.0 <= pf.ess() <= n
    assert math.isfinite(info.log_marginal)


def test_particle_weights_fuzz_mixed_huge_spreads():
    """Random mixtures of scales (1 to 1e30) and offsets (0, +-1e7, -1e8, +-1e30), with dead
    particles: weights sum to 1, ESS in [1, P], both equal to the exact float64 posterior; valid
    inputs (finite or -inf) raise no warning."""
    g = _gen(7)
    scales = [1.0, 30.0, 1e3, 1e7, 1e30]
    offsets = [0.0, -1e7, 1e7, -1e8, -1e30, 1e30]
    for trial in range(40):
        n = int(torch.randint(1, 300, (1,), generator=g))
        s = scales[int(torch.randint(len(scales), (1,), generator=g))]
        o = offsets[int(torch.randint(len(offsets), (1,), generator=g))]
        values = o + s * torch.randn(n, generator=g, dtype=torch.float64)
        if trial % 3 == 0:  # a few outliers of another magnitude, and dead particles
            k = torch.randint(n, (max(1, n // 10),), generator=g)
            values[k] = -1e30 if trial % 2 else 1e20
            values[torch.randint(n, (max(1, n // 20),), generator=g)] = -math.inf
        if not bool(torch.isfinite(values).any()):
            continue
        dtype = torch.float32 if trial % 2 else torch.float64
        values = values.to(dtype)
        pf, prior = _pf_with_ll(values, seed=trial)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            # in float32, 1e30 + N(0, 1) rounds to one value: a flat update, rightly flagged
            warnings.simplefilter("ignore", DegenerateUpdateWarning)
            info = pf.update(None, resample_if_needed=False)
        assert not info.reinitialized
        _assert_normalised(pf.weights, info.ess, n, _reference_weights(prior, values))


@pytest.mark.parametrize("base", HUGE)
def test_resampling_helpers_at_huge_log_weights(base):
    """``normalize_log_weights`` and ``effective_sample_size`` on float32 log-weights at -1e30:
    the old ``lw - logsumexp(lw)`` gave weights of 1 each (sum P, ESS P^2 / P...)."""
    n = 100
    lw = (base + torch.arange(n, dtype=torch.float64) % 4).to(torch.float32)
    w = normalize_log_weights(lw).double().exp()
    ref = torch.softmax(lw.double(), 0)
    assert abs(float(w.sum()) - 1.0) < 1e-6
    torch.testing.assert_close(w, ref, atol=1e-6, rtol=0)
    ess = float(effective_sample_size(lw))
    assert 1.0 <= ess <= n and abs(ess - float(1 / (ref ** 2).sum())) < 1e-4


def _room_filter(alphas=(0.01,) * 4, heading_bins=36, cell_size=0.25, width=6.0, height=4.0, **kw):
    grid = rectangular_room(width, height, resolution=0.05)
    model = _TableModel(lambda poses: torch.zeros(poses.shape[0], dtype=poses.dtype))
    return HistogramFilter(model, OdometryMotionModel(*alphas), grid, cell_size=cell_size,
                           heading_bins=heading_bins, generator=_gen(0), **kw)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("base", HUGE)
def test_histogram_belief_sums_to_one_at_huge_log_likelihoods(base, dtype):
    hf = _room_filter(heading_bins=8, cell_size=0.5)
    hf.initialize_gaussian(torch.tensor([2.0, 2.0, 0.5]), std=(1.0, 1.0, 1.0))
    prior = hf.log_belief.reshape(-1).clone()

    def f(poses):  # a smooth bump in x, y, theta, 6 nats deep, on top of `base`
        d = (poses[:, 0].double() - 3.0) ** 2 + (poses[:, 1].double() - 2.0) ** 2 + poses[:, 2].double() ** 2
        return (base - 6.0 * d / (1.0 + d)).to(dtype)

    hf.model = _TableModel(f)
    hf.update(None)
    p = hf.probabilities().reshape(-1)
    assert abs(float(p.double().sum()) - 1.0) < 1e-6
    ref = _reference_weights(prior, f(hf.cell_poses()))
    torch.testing.assert_close(p.double(), ref, atol=1e-6, rtol=0)
    assert not hf.last_update["reinitialized"]


# ------------------------------------------------------------------------------ 2. histogram motion
def _check_belief(hf: HistogramFilter) -> torch.Tensor:
    p = hf.probabilities()
    assert torch.isfinite(hf.log_belief[torch.isfinite(hf.log_belief)]).all() and not torch.isnan(p).any()
    assert abs(float(p.double().sum()) - 1.0) < 1e-6
    assert float(p[:, ~hf.free].sum()) == 0.0
    return p


@pytest.mark.parametrize("alphas, step", [((1.0,) * 4, 1.5), ((0.05,) * 4, 7.0), ((0.01, 10.0, 0.01, 0.01), 1.0)])
def test_histogram_predict_moderate_motions(alphas, step):
    """Heading blurs wider than the 36 heading bins crashed ("Kernel size can't be greater than
    actual input size"); they now wrap onto the circle, conserve mass and move the mean."""
    hf = _room_filter(alphas, heading_bins=36, width=20.0, height=10.0)
    start = torch.tensor([3.0, 5.0, 0.0])
    hf.initialize_gaussian(start, std=(0.2, 0.2, 0.1))
    hf.predict(torch.zeros(3), torch.tensor([step, 0.0, 0.0]))
    _check_belief(hf)
    assert not hf.last_update["reinitialized"]
    mean, _ = hf.estimate()
    assert float(mean[0]) > float(start[0]) + 0.2  # the mass moved forwards


@pytest.mark.parametrize("sigma_bins", [2.0, 15.0, 30.0, 60.0, 1e4])
def test_histogram_heading_blur_is_the_wrapped_normal(sigma_bins):
    """A rotation in place with rotation noise only: the heading marginal is the wrapped normal
    of the motion model's sigma (up to the kernel's 3-sigma cut), for sigmas below, across and
    far beyond a full circle."""
    t = 36
    rot2 = 2 * (2 * math.pi / t)
    sigma = sigma_bins * 2 * math.pi / t  # rad
    hf = _room_filter((sigma ** 2 / rot2 ** 2, 0.0, 0.0, 0.0), heading_bins=t, cell_size=0.5)
    k0 = 5
    hf.initialize_gaussian(torch.tensor([3.25, 2.25, float(hf.thetas[k0])]), std=(0.1, 0.1, 0.01))
    hf.predict(torch.zeros(3), torch.tensor([0.0, 0.0, rot2]))
    marginal = _check_belief(hf).double().sum((1, 2))
    d = torch.arange(t, dtype=torch.float64) - (k0 + 2)  # bins from the new mode
    wraps = torch.arange(-2000, 2001, dtype=torch.float64)
    ref = torch.exp(-0.5 * ((d[:, None] + t * wraps[None]) / sigma_bins) ** 2).sum(1)
    ref = ref / ref.sum()
    assert float((marginal - ref).abs().sum()) < 0.01, (marginal, ref)
    assert hf.last_update["sigma_theta_cells"] == pytest.approx(sigma_bins, rel=1e-6)


def test_histogram_predict_blur_wider_than_the_grid_is_capped():
    """A blur of 4e6 cells (alpha3 = 1e12) tried to build a 2.4e7-tap kernel and a 55 GB padded
    array; the kernel is now cut at the grid, and the belief becomes ~uniform in x, y."""
    hf = _room_filter((0.01, 0.01, 1e12, 0.01), heading_bins=36)
    hf.initialize_gaussian(torch.tensor([2.0, 2.0, 0.0]), std=(0.2, 0.2, 0.1))
    hf.predict(torch.zeros(3), torch.tensor([1.0, 0.0, 0.0]))
    p = _check_belief(hf)
    _, ny, nx = p.shape
    assert hf.last_update["kernel_taps_xy"] <= 2 * max(nx, ny) - 1
    xy = p.sum(0)[hf.free]
    assert float(xy.max() / xy.min()) < 3.0  # spread over the whole room (edges lose mass to the outside)


@pytest.mark.parametrize("jump", [1e4, 7e5])
def test_histogram_predict_jump_off_the_grid_reinitialises(jump):
    """A 10 km jump tried to allocate tens of GB; a motion that carries all the belief off the
    grid now re-initialises uniformly over free space, with a warning."""
    hf = _room_filter()
    hf.initialize_gaussian(torch.tensor([2.0, 2.0, 0.0]), std=(0.2, 0.2, 0.1))
    with pytest.warns(RuntimeWarning, match="off the grid"):
        hf.predict(torch.zeros(3), torch.tensor([jump, 0.0, 0.0]))
    p = _check_belief(hf)
    assert hf.last_update["reinitialized"]
    free = p[:, hf.free]
    assert torch.allclose(free, free.reshape(-1)[0].expand_as(free))  # uniform


# ------------------------------------------------------------------------------ 3. NaN / +inf agree
def _special(poses):
    """A bump, with +inf, NaN and -inf at fixed cells (by position)."""
    x, y = poses[:, 0].double(), poses[:, 1].double()
    out = -((x - 3.0) ** 2 + (y - 2.0) ** 2) - 0.1 * poses[:, 2].double().cos()
    key = torch.round(4 * x).long() * 31 + torch.round(4 * y).long()
    out = torch.where(key % 7 == 0, torch.full_like(out, math.inf), out)
    out = torch.where(key % 11 == 0, torch.full_like(out, math.nan), out)
    out = torch.where(key % 13 == 0, torch.full_like(out, -math.inf), out)
    return out.to(poses.dtype)


def test_histogram_and_particle_filter_agree_on_invalid_log_likelihoods():
    """+inf collapsed the histogram belief onto one cell while the particle filter gave it weight
    0. Both now give NaN and +inf weight 0 (with a warning naming the count): with particles on
    the cell centres and the histogram's prior, the posteriors are equal."""
    hf = _room_filter(heading_bins=4, cell_size=0.5)
    hf.initialize_gaussian(torch.tensor([2.5, 2.0, 1.0]), std=(1.5, 1.0, 2.0))
    hf.model = _TableModel(_special)
    poses = hf.cell_poses()
    ll = _special(poses)
    assert bool(torch.isposinf(ll[torch.isfinite(hf.log_belief.reshape(-1))]).any())  # the case is exercised
    pf = ParticleFilter(_TableModel(_special), OdometryMotionModel(), poses.shape[0], generator=_gen(),
                        ess_threshold=0.0)
    pf.initialize(poses, hf.log_belief.reshape(-1))
    ref = _reference_weights(hf.log_belief.reshape(-1), ll)
    with pytest.warns(RuntimeWarning, match=r"\d+ \+inf"):
        hf.update(None)
    with pytest.warns(RuntimeWarning, match=r"\d+ \+inf"):
        pf.update(None, resample_if_needed=False)
    p_hf = hf.probabilities().reshape(-1).double()
    torch.testing.assert_close(p_hf, ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(pf.weights.double(), p_hf, atol=1e-6, rtol=0)
    invalid = torch.isposinf(ll) | torch.isnan(ll)
    assert float(p_hf[invalid].sum()) == 0.0 and float(pf.weights[invalid].sum()) == 0.0


@pytest.mark.parametrize("value", [math.inf, math.nan])
def test_all_invalid_log_likelihoods_reinitialise_both_filters_and_warn(value):
    """All +inf (or NaN): no valid weight is left, so both filters re-initialise (uniformly), and
    both say why."""
    def f(poses):
        return torch.full((poses.shape[0],), value, dtype=poses.dtype)

    hf = _room_filter(heading_bins=4, cell_size=0.5)
    hf.initialize_gaussian(torch.tensor([2.5, 2.0, 1.0]), std=(0.3, 0.3, 0.3))
    hf.model = _TableModel(f)
    with pytest.warns(RuntimeWarning, match="invalid"):
        hf.update(None)
    assert hf.last_update["reinitialized"]
    p = _check_belief(hf)[:, hf.free]
    assert torch.allclose(p, p.reshape(-1)[0].expand_as(p))
    pf = ParticleFilter(_TableModel(f), OdometryMotionModel(), 50, generator=_gen(), grid=hf.grid)
    pf.initialize_gaussian([2.5, 2.0, 1.0], [0.01, 0.01, 0.01])
    with pytest.warns(RuntimeWarning, match="invalid"):
        info = pf.update(None)
    assert info.reinitialized and info.nonfinite == 50
    assert abs(float(pf.weights.double().sum()) - 1.0) < 1e-6 and torch.isfinite(pf.particles).all()


# ------------------------------------------------------------------------------ 4. inputs where they enter
def _pf(n=20):
    pf = ParticleFilter(_TableModel(lambda p: torch.zeros(p.shape[0], dtype=p.dtype)), OdometryMotionModel(), n,
                        generator=_gen())
    pf.initialize_gaussian([1.0, 2.0, 0.3], [0.1, 0.1, 0.01])
    return pf


BAD_ODOMETRY = [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf], [1e30, 0.0, 0.0],
                [0.0, -2e6, 0.0], [0.0, 0.0, 1e30]]


@pytest.mark.parametrize("bad", BAD_ODOMETRY)
@pytest.mark.parametrize("which", ["odom_prev", "odom_now"])
def test_particle_filter_rejects_bad_odometry(which, bad):
    pf = _pf()
    before = pf.particles.clone()
    good = torch.tensor([0.5, 0.5, 0.1])
    args = {"odom_prev": good, "odom_now": good + 0.1}
    args[which] = torch.tensor(bad)
    with pytest.raises(ValueError, match=which):
        pf.predict(**args)
    assert torch.equal(pf.particles, before)  # nothing moved
    with pytest.raises(ValueError, match=which):
        pf.step(args["odom_prev"], args["odom_now"], None)
    pf.predict(torch.tensor([5e5, -3e5, 100.0]), torch.tensor([5e5 + 0.2, -3e5, 100.1]))  # large but plausible
    assert torch.isfinite(pf.particles).all()


@pytest.mark.parametrize("bad", BAD_ODOMETRY)
def test_histogram_filter_rejects_bad_odometry(bad):
    hf = _room_filter(heading_bins=4, cell_size=0.5)
    before = hf.log_belief.clone()
    with pytest.raises(ValueError, match="odom_now"):
        hf.predict(torch.zeros(3), torch.tensor(bad))
    with pytest.raises(ValueError, match="odom_prev"):
        hf.predict(bad, torch.zeros(3))
    assert torch.equal(hf.log_belief, before)


@pytest.mark.parametrize("mean", [[math.nan, 0.0, 0.0], [0.0, 0.0, math.inf], [0.0, 0.0], "abc"])
def test_initialize_gaussian_rejects_bad_mean(mean):
    with pytest.raises(ValueError, match="mean"):
        _pf().initialize_gaussian(mean, [0.1, 0.1, 0.1])


@pytest.mark.parametrize("cov", [
    [0.1, math.nan, 0.1],                                             # NaN variance
    [0.1, -0.1, 0.1],                                                 # negative variance
    [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]],              # indefinite (raw _LinAlgError)
    [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],              # not symmetric
    [[1.0, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, 1.0]],         # infinite
    [[1.0, 0.0], [0.0, 1.0]],                                         # wrong shape
])
def test_initialize_gaussian_rejects_bad_cov(cov):
    """Non-positive-semidefinite covariances gave a raw ``_LinAlgError`` (or NaN particles);
    semi-definite ones stay accepted."""
    pf = _pf(2000)
    before = pf.particles.clone()
    with pytest.raises(ValueError, match="cov"):
        pf.initialize_gaussian([0.0, 0.0, 0.0], cov)
    assert torch.equal(pf.particles, before)
    semi = torch.tensor([[0.04, 0.04, 0.0], [0.04, 0.04, 0.0], [0.0, 0.0, 0.0]])  # x == y, fixed heading
    pf.initialize_gaussian([1.0, 1.0, 0.5], semi)
    p = pf.particles
    assert torch.isfinite(p).all()
    assert torch.allclose(p[:, 0], p[:, 1], atol=1e-4) and float(p[:, 0].std()) > 0.15
    assert torch.allclose(p[:, 2], torch.full_like(p[:, 2], 0.5), atol=1e-4)


@pytest.mark.parametrize("how", ["initialize", "setter"])
def test_nan_particles_are_rejected_where_they_enter(how):
    """NaN particles were accepted and failed only at the next update ("poses must be finite")."""
    pf = _pf(10)
    bad = torch.zeros(10, 3)
    bad[3, 1] = math.nan
    bad[7, 2] = math.inf
    with pytest.raises(ValueError, match="particles"):
        if how == "initialize":
            pf.initialize(bad)
        else:
            pf.particles = bad
    assert torch.isfinite(pf.particles).all()
    pf.particles = torch.ones(4, 3)  # a valid set of another size: uniform weights of that size
    assert pf.num_particles == 4 and torch.allclose(pf.weights, torch.full((4,), 0.25))


# ------------------------------------------------------------------------------ 5. KLD settings
@pytest.mark.parametrize("kld, name", [
    (dict(epsilon=math.nan), "epsilon"),
    (dict(epsilon=math.inf), "epsilon"),
    (dict(epsilon=0.0), "epsilon"),
    (dict(z=math.nan), "z"),
    (dict(z=-1.0), "z"),
    (dict(z=math.inf), "z"),
    (dict(bin_size=(0.5, 0.0, 0.1)), "bin_size"),
    (dict(bin_size=(0.5, 0.5, -0.1)), "bin_size"),
    (dict(bin_size=(0.5, math.nan, 0.1)), "bin_size"),
    (dict(bin_size=(0.5, 0.5)), "bin_size"),
    (dict(max_particles=200.5), "max_particles"),
    (dict(min_particles=True), "min_particles"),
    (dict(epsilom=0.05), "epsilom"),
])
def test_kld_settings_are_validated(kld, name):
    with pytest.raises(ValueError, match=name):
        ParticleFilter(_TableModel(lambda p: torch.zeros(p.shape[0])), OdometryMotionModel(), 1000, kld=kld)


def test_kld_nan_epsilon_with_few_particles_names_epsilon():
    """With 5 particles, ``epsilon=nan`` used to report only min/max particles (the default
    min_particles=100 > 5)."""
    with pytest.raises(ValueError, match="epsilon"):
        ParticleFilter(_TableModel(lambda p: torch.zeros(p.shape[0])), OdometryMotionModel(), 5,
                       kld=dict(epsilon=math.nan))
    with pytest.raises(ValueError, match="min_particles=100 \\(the default\\)"):
        ParticleFilter(_TableModel(lambda p: torch.zeros(p.shape[0])), OdometryMotionModel(), 5, kld=dict())
    pf = ParticleFilter(_TableModel(lambda p: torch.zeros(p.shape[0])), OdometryMotionModel(), 5,
                        kld=dict(min_particles=2, epsilon=0.1, z=2.33, bin_size=[0.5, 0.5, 0.2]))
    assert pf.kld.max_particles == 5 and pf.kld.bin_size == (0.5, 0.5, 0.2)
