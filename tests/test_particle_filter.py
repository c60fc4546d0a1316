"""Particle filter: robustness (never NaN), estimates, injection, KLD, tracking and global
localization on synthetic maps."""

import math

import pytest
import torch

from gbptorch.filters import ParticleFilter, kld_bound
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.maps.synthetic import office, office_waypoints, rectangular_room
from gbptorch.models import BeamModel, GBPModel, LikelihoodFieldModel, MeasurementModel
from gbptorch.motion import OdometryMotionModel
from gbptorch.raycast import make_caster
from gbptorch.scans import beam_angles
from gbptorch.sim import ScanSimulator, simulate_run


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


class _ConstModel(MeasurementModel):
    """Test-only model: returns a fixed value (e.g. -inf or NaN) for every pose."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def log_likelihood(self, scan, poses):
        return torch.full((poses.shape[0],), self.value, dtype=poses.dtype)


class _PointModel(MeasurementModel):
    """Test-only model: an isotropic Gaussian around the position carried by the 'scan'."""

    def __init__(self, sigma=0.2):
        super().__init__()
        self.sigma = sigma

    def log_likelihood(self, target, poses):
        d2 = ((poses[:, :2] - target.to(poses)) ** 2).sum(-1)
        return -0.5 * d2 / self.sigma ** 2 - 2 * math.log(self.sigma)


@pytest.fixture(scope="module")
def room():
    return rectangular_room(6.0, 4.0, resolution=0.05)


@pytest.fixture(scope="module")
def furnished_room():
    """6 m x 4 m room with asymmetric furniture (table, cabinet, column, box)."""
    base = rectangular_room(6.0, 4.0, resolution=0.05)
    occ = base.occupied.clone()
    for x0, y0, x1, y1 in [(0.8, 2.9, 1.8, 3.4), (5.3, 0.1, 5.9, 1.5), (3.4, 2.6, 3.7, 2.9), (2.2, 0.1, 2.6, 0.5)]:
        occ[round(y0 / 0.05):round(y1 / 0.05), round(x0 / 0.05):round(x1 / 0.05)] = True
    return OccupancyGrid.from_occupancy(occ, 0.05, name="furnished room")


MOTION = OdometryMotionModel(0.01, 0.01, 0.01, 0.01)


# ------------------------------------------------------------------------------ robustness
@pytest.mark.parametrize("case", ["off_map", "no_beam_scored", "flat_weights"])
def test_an_uninformative_update_warns_once_and_is_counted(room, case):
    """Particles all off the map (a start at (1e6, 1e6)), a scan whose readings are all NaN
    (REP 117: erroneous), and one where every beam reads max range on a caster that clamps there: each
    update runs on the motion alone, warns once per run, and is counted by kind."""
    import warnings

    from gbptorch.filters.checks import DegenerateUpdateWarning
    from gbptorch.models import LikelihoodFieldModel
    from gbptorch.scans import LaserScan

    angles = beam_angles(31)
    caster = make_caster("exact", room, 0.01 if case == "flat_weights" else 5.0)
    model = BeamModel(caster) if case == "flat_weights" else LikelihoodFieldModel(room)
    ranges = torch.full((31,), math.nan if case == "no_beam_scored" else 1.0)
    scan = LaserScan(ranges, angles, range_max=0.01 if case == "flat_weights" else 5.0)
    pf = ParticleFilter(model, MOTION, 100, generator=_gen(), grid=room)
    start = [1e6, 1e6, 0.0] if case == "off_map" else [3.0, 2.0, 0.0]
    pf.initialize_gaussian(start, [0.01, 0.01, 0.01])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        infos = [pf.update(scan) for _ in range(3)]
    degenerate = [w for w in caught if issubclass(w.category, DegenerateUpdateWarning)]
    expected = {"off_map": {"off_map", "flat_weights"}, "no_beam_scored": {"no_beam_scored", "flat_weights"},
                "flat_weights": {"flat_weights"}}[case]
    assert {k for k, v in pf.degenerate.counts.items() if v} == expected
    assert all(pf.degenerate.counts[k] == 3 for k in expected)
    assert len(degenerate) == len(expected)  # once per kind and run
    assert set(infos[-1].details["degenerate"]) == expected
    text = " ".join(str(w.message) for w in degenerate)
    assert {"off_map": "off the map", "no_beam_scored": "no beam", "flat_weights": "weights are equal"}[case] in text


def test_an_informative_update_is_not_flagged(room):
    caster = make_caster("exact", room, 5.0)
    angles = beam_angles(31)
    pose = torch.tensor([[3.0, 2.0, 0.3]])
    scan = ScanSimulator(caster, sigma_hit=0.02).simulate(pose, angles, generator=_gen())[0]
    pf = ParticleFilter(BeamModel(caster), MOTION, 100, generator=_gen(), grid=room)
    pf.initialize_gaussian(pose[0], [0.04, 0.04, 0.01])
    info = pf.update(scan)
    assert "degenerate" not in info.details and not any(pf.degenerate.counts.values())


@pytest.mark.parametrize("value", [-math.inf, float("nan"), math.inf])
def test_never_nan_reinitialises_globally(room, value):
    pf = ParticleFilter(_ConstModel(value), MOTION, 200, generator=_gen(), grid=room)
    pf.initialize_gaussian([3.0, 2.0, 0.0], [0.01, 0.01, 0.01])
    info = pf.update(None)
    assert info.reinitialized and pf.num_reinitializations == 1 and info.nonfinite == 200
    assert torch.isfinite(pf.particles).all() and torch.isfinite(pf.log_weights).all()
    assert abs(float(torch.logsumexp(pf.log_weights, 0))) < 1e-5
    # re-initialised uniformly over the free space, not around the old mean
    assert float(pf.particles[:, 0].std()) > 1.0
    mean, cov = pf.estimate()
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()


def test_never_nan_without_grid_keeps_particles():
    pf = ParticleFilter(_ConstModel(-math.inf), MOTION, 100, generator=_gen())
    pf.initialize_gaussian([1.0, 2.0, 3.0], [0.01, 0.01, 0.01])
    before = pf.particles.clone()
    pf.log_weights = torch.log(torch.linspace(0.01, 1, 100))  # non-uniform, unnormalised
    info = pf.update(None)
    assert info.reinitialized and torch.equal(pf.particles, before)
    assert torch.allclose(pf.weights, torch.full((100,), 0.01))


def test_partial_nan_is_dropped_not_propagated():
    class Half(MeasurementModel):
        def log_likelihood(self, scan, poses):
            out = torch.zeros(poses.shape[0])
            out[::2] = float("nan")
            return out

    pf = ParticleFilter(Half(), MOTION, 100, generator=_gen(), ess_threshold=0.0)
    pf.initialize_gaussian([0.0, 0.0, 0.0], [1.0, 1.0, 0.1])
    info = pf.update(None)
    assert not info.reinitialized and info.nonfinite == 50
    assert torch.isneginf(pf.log_weights[::2]).all() and abs(info.ess - 50) < 1e-3


# ------------------------------------------------------------------------------ estimates
def test_circular_mean_across_pi():
    pf = ParticleFilter(_PointModel(), MOTION, 4, generator=_gen())
    pf.initialize(torch.tensor([[0.0, 0.0, math.pi - 0.1], [0.0, 0.0, -math.pi + 0.1],
                                [2.0, 0.0, math.pi - 0.05], [2.0, 0.0, -math.pi + 0.05]]))
    mean, cov = pf.estimate()
    assert abs(abs(float(mean[2])) - math.pi) < 1e-5 and abs(float(mean[0]) - 1.0) < 1e-6
    assert abs(float(cov[2, 2]) - (2 * 0.1 ** 2 + 2 * 0.05 ** 2) / 4) < 1e-6
    assert abs(float(cov[0, 0]) - 1.0) < 1e-6


def test_gaussian_initialisation_estimate():
    pf = ParticleFilter(_PointModel(), MOTION, 50_000, generator=_gen(1))
    cov = torch.tensor([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.01]])
    pf.initialize_gaussian([1.0, -2.0, 3.1], cov)
    mean, c = pf.estimate()
    assert torch.allclose(mean[:2], torch.tensor([1.0, -2.0]), atol=0.01)
    assert abs(float(torch.remainder(mean[2] - 3.1 + math.pi, 2 * math.pi) - math.pi)) < 0.01
    assert torch.allclose(c, cov, atol=0.005)


def test_resampling_threshold_and_determinism():
    def run(seed):
        pf = ParticleFilter(_PointModel(0.3), MOTION, 500, generator=_gen(seed), ess_threshold=0.5)
        pf.initialize_gaussian([0.0, 0.0, 0.0], [1.0, 1.0, 0.1])
        info = pf.update(torch.tensor([0.5, 0.0]))
        return pf, info

    pf, info = run(3)
    assert info.resampled and info.ess < 250 and abs(pf.ess() - 500) < 1e-3
    pf2, _ = run(3)
    assert torch.equal(pf.particles, pf2.particles)
    pf3 = ParticleFilter(_PointModel(100.0), MOTION, 500, generator=_gen(3), ess_threshold=0.5)
    pf3.initialize_gaussian([0.0, 0.0, 0.0], [1.0, 1.0, 0.1])
    assert not pf3.update(torch.tensor([0.5, 0.0])).resampled  # flat likelihood: ESS stays high


def test_predict_moves_particles_with_odometry():
    pf = ParticleFilter(_PointModel(), OdometryMotionModel(0, 0, 0, 0), 10, generator=_gen(), local_share=0.0)
    pf.initialize(torch.tensor([[1.0, 1.0, math.pi / 2]]).repeat(10, 1))
    # odometry frame rotated against the map: only the relative motion counts
    pf.predict(torch.tensor([5.0, 5.0, -math.pi / 2]), torch.tensor([5.0, 4.5, -math.pi / 2]))
    assert torch.allclose(pf.particles, torch.tensor([[1.0, 1.5, math.pi / 2]]).expand(10, 3), atol=1e-6)


# ------------------------------------------------------------------------------ augmented MCL, KLD
def test_augmented_mcl_injects_after_kidnapping(room):
    pf = ParticleFilter(_PointModel(0.2), MOTION, 1000, generator=_gen(4), grid=room, augmented=(0.05, 0.5))
    pf.initialize_gaussian([1.0, 1.0, 0.0], [0.01, 0.01, 0.01])
    a, b = torch.tensor([1.0, 1.0]), torch.tensor([5.0, 3.0])
    for _ in range(10):
        info = pf.update(a)
    assert info.injected == 0 and info.inject_probability == 0.0
    injected = 0
    for _ in range(30):  # kidnapped to b
        injected += pf.update(b).injected
    assert injected > 0
    mean, _ = pf.estimate()
    assert float((mean[:2] - b).norm()) < 0.3


def test_kld_bound_formula():
    k = torch.tensor([1, 2, 10, 100])
    n = kld_bound(k, 0.05, 2.33)
    km1 = 9.0
    expected = km1 / 0.1 * (1 - 2 / (9 * km1) + math.sqrt(2 / (9 * km1)) * 2.33) ** 3
    assert float(n[0]) == 1.0 and abs(float(n[2]) - expected) < 1e-6
    assert (n[1:] > n[:-1]).all()


def test_kld_adapts_particle_count(room):
    kld = dict(epsilon=0.2, z=2.33, bin_size=(0.5, 0.5, math.radians(10)), min_particles=50, max_particles=20_000)
    # local_share=0: the count is that of the resampled particles, before any local move
    pf = ParticleFilter(_PointModel(1e6), MOTION, 20_000, generator=_gen(5), grid=room, kld=kld, local_share=0.0)
    pf.initialize_global()
    pf.update(torch.tensor([3.0, 2.0]))  # flat likelihood: still spread over the room
    n_spread = pf.num_particles
    pf2 = ParticleFilter(_PointModel(0.05), MOTION, 20_000, generator=_gen(5), grid=room, kld=kld)
    pf2.initialize_gaussian([3.0, 2.0, 0.0], [0.01, 0.01, 0.0001])
    pf2.update(torch.tensor([3.0, 2.0]))
    n_peaked = pf2.num_particles
    assert 50 <= n_peaked < 500 < n_spread <= 20_000
    # the count equals the bound of the bins its own particles occupy (Fox's stopping rule)
    p = pf.particles
    b = torch.floor(p.double() / torch.tensor([0.5, 0.5, math.radians(10)], dtype=torch.float64)).long()
    k = torch.unique(b, dim=0).shape[0]
    assert abs(n_spread - float(kld_bound(torch.tensor([k]), 0.2, 2.33))) <= 1.0


# ------------------------------------------------------------------------------ localization
def _track(run, model, num_particles, seed):
    pf = ParticleFilter(model, OdometryMotionModel(0.01, 0.01, 0.01, 0.01), num_particles, generator=_gen(seed),
                        grid=run.grid)
    pf.initialize_gaussian(run.true_poses[0], [0.1 ** 2, 0.1 ** 2, 0.05 ** 2])
    pf.update(run.scans[0])
    errs = []
    for t in range(1, len(run)):
        pf.step(run.odometry[t - 1], run.odometry[t], run.scans[t])
        mean, _ = pf.estimate()
        errs.append(float((mean[:2] - run.true_poses[t, :2]).norm()))
    return torch.tensor(errs), pf


@pytest.fixture(scope="module")
def office_run61():
    grid = office(resolution=0.05, seed=0)
    sim = ScanSimulator(make_caster("exact", grid, 10.0), sigma_hit=0.02, p_short=0.02, p_max=0.01, p_rand=0.01)
    return simulate_run(grid, office_waypoints(seed=0), sim, beam_angles(61), step=0.25,
                        motion_noise=(0.0025, 0.0025, 0.0025, 0.0025), generator=_gen(0), max_steps=60)


@pytest.fixture(scope="module")
def office_lut(office_run61):
    """The LUT caster of the office, shared by the beam model and the GBP: 36 heading bins (10
    degrees) instead of the default 108, a third of the build time (about 1 s instead of 2 s), and
    still far inside the tracking bound (beam model mean error 0.03-0.04 m over filter seeds 0-3,
    0.03 m with 108 bins)."""
    return make_caster("lut", office_run61.grid, 10.0, theta_bins=36)


def test_tracking_likelihood_field_office(office_run61):
    errs, pf = _track(office_run61, LikelihoodFieldModel(office_run61.grid, sigma_hit=0.1), 1000, seed=0)
    assert errs.mean() < 0.15 and pf.num_reinitializations == 0


def test_tracking_beam_model_office(office_run61, office_lut):
    model = BeamModel(office_lut, sigma_hit=0.1)
    errs, pf = _track(office_run61, model, 500, seed=0)
    assert errs.mean() < 0.15 and pf.num_reinitializations == 0


def test_tracking_gbp_model_office(office_run61, office_lut):
    """The GBP plugs into the filter like any other model (scans with outlier processes, so its
    outlier-robust likelihood is on). Its moment table has 36 heading bins (10 degrees, interpolated)
    instead of the default 360: a tenth of the build time (most of this test's), and tracking still
    far inside the bound (mean error 0.029-0.031 m over filter seeds 0-3, max 0.12 m; 0.017 m with
    90 bins)."""
    model = GBPModel(office_lut, samples=8, outlier_probability=0.05, moment_options=dict(theta_bins=36))
    errs, pf = _track(office_run61, model, 300, seed=0)
    assert errs.mean() < 0.15 and pf.num_reinitializations == 0


def _global(run, num_particles, seed, steps):
    pf = ParticleFilter(LikelihoodFieldModel(run.grid, sigma_hit=0.1), OdometryMotionModel(0.01, 0.01, 0.01, 0.01),
                        num_particles, generator=_gen(seed), grid=run.grid)
    pf.initialize_global()
    pf.update(run.scans[0])
    for t in range(1, steps + 1):
        pf.step(run.odometry[t - 1], run.odometry[t], run.scans[t])
    mean, _ = pf.estimate()
    err = float((mean[:2] - run.true_poses[steps, :2]).norm())
    return err, pf.fraction_within(run.true_poses[steps], 0.3)


@pytest.fixture(scope="module")
def room_run(furnished_room):
    sim = ScanSimulator(make_caster("exact", furnished_room, 8.0), sigma_hit=0.02)
    wp = torch.tensor([[0.7, 0.8], [4.5, 0.9], [4.6, 2.2], [1.5, 2.0], [0.8, 1.0]])
    return simulate_run(furnished_room, wp, sim, beam_angles(31), step=0.25, motion_noise=(0.0025,) * 4,
                        generator=_gen(0))


def test_global_localization_furnished_room(room_run):
    """From particles uniform over free space: after 8 integrations > 95 % of the particle mass
    lies within 0.3 m of the truth (the paper's success criterion) for each seed."""
    for seed in range(2):
        err, frac = _global(room_run, 2000, seed, steps=8)
        assert err < 0.3 and frac > 0.95, (seed, err, frac)


def test_global_localization_success_rate(room_run):
    """Measured (seeds 0-19, B = 31, 8 integrations): success 0.30 at P = 300, 0.85 at P = 1000,
    0.90 at P = 2000 (failures: the mass settles on a wrong, similar-looking place)."""
    results = [_global(room_run, 2000, seed, steps=8) for seed in range(20)]
    success = sum(frac > 0.95 for _, frac in results) / len(results)
    print("global localization success rate (P=2000, B=31, 8 steps):", success)
    assert success >= 0.8


def test_run_equals_manual_loop(office_run61):
    """``ParticleFilter.run`` over a log is the predict/update/estimate loop, on an index subset."""
    run = office_run61
    idx = [0, 2, 3, 7]

    def make():
        pf = ParticleFilter(LikelihoodFieldModel(run.grid, sigma_hit=0.1), OdometryMotionModel(0.01, 0.01, 0.01, 0.01),
                            200, generator=_gen(5), grid=run.grid)
        pf.initialize_gaussian(run.true_poses[0], [0.1 ** 2, 0.1 ** 2, 0.05 ** 2])
        return pf

    pf = make()
    manual = []
    for k, i in enumerate(idx):
        if k:
            pf.predict(run.odometry[idx[k - 1]], run.odometry[i])
        pf.update(run.scans[i])
        manual.append(pf.estimate()[0].double())
    got = make().run(run.odometry, run.scans, idx)
    assert got.shape == (4, 3) and got.dtype == torch.float64
    torch.testing.assert_close(got, torch.stack(manual))


@pytest.mark.parametrize("prior", ["occupied", "not_free"])
def test_map_prior_zero_weight_and_ruled_out_particles_are_not_scored(prior):
    """Particles in cells the map prior rules out get weight 0 and never reach the model."""
    from gbptorch.maps.grid import CellState

    grid = office()
    seen = []

    class Recording(MeasurementModel):
        def log_likelihood(self, scan, poses):
            seen.append(poses.clone())
            return -poses[:, 0].to(torch.float64)  # any finite score

    pf = ParticleFilter(Recording(), OdometryMotionModel(), 400, generator=_gen(), grid=grid, map_prior=prior)
    pf.initialize_global()
    # half the particles on random cells of every kind (walls, unknown border, free)
    g = _gen(1)
    h, w = grid.shape
    rows, cols = torch.randint(0, h, (200,), generator=g), torch.randint(0, w, (200,), generator=g)
    xy = grid.cell_to_world(rows, cols)
    parts = pf.particles.clone()
    parts[:200, :2] = xy.to(parts)
    pf.particles = parts
    state = grid.state_at(pf.particles[:, :2])
    ruled_out = state == CellState.OCCUPIED if prior == "occupied" else state != CellState.FREE
    assert int(ruled_out.sum()) > 10
    from gbptorch.scans import LaserScan

    scan = LaserScan(torch.full((8,), 2.0), beam_angles(8), 0.05, 10.0)
    info = pf.update(scan, resample_if_needed=False)
    assert len(seen) == 1 and seen[0].shape[0] == int((~ruled_out).sum())
    assert bool((grid.state_at(seen[0][:, :2]) != CellState.OCCUPIED).all())
    assert info.off_free == int(ruled_out.sum())
    w_ = pf.weights
    assert float(w_[ruled_out].abs().max()) == 0.0
    assert float(w_.sum()) == pytest.approx(1.0, abs=1e-6)
    # the scored particles keep the model's relative weights
    lw = -pf.particles[~ruled_out, 0].double()
    ref = torch.softmax(lw, 0)
    assert torch.allclose(w_[~ruled_out].double(), ref, atol=1e-6)


# ------------------------------------------------------------------------------ local moves
def test_local_share_moves_that_share_of_the_predicted_particles():
    pf = ParticleFilter(_PointModel(0.3), OdometryMotionModel(0, 0, 0, 0), 4000, generator=_gen(9),
                        local_share=0.1, injection_spread=(0.5, 0.5, 0.25))
    pf.initialize(torch.zeros(4000, 3))
    pf.predict(torch.zeros(3), torch.zeros(3))
    moved = pf.particles.abs().sum(-1) > 0
    assert abs(float(moved.float().mean()) - 0.1) < 0.02
    spread = pf.particles[moved].std(0)
    assert torch.allclose(spread, torch.tensor([0.5, 0.5, 0.25]), rtol=0.15)
    # the moved particles are weighed by the next scan like the others: the estimate stays put
    pf.update(torch.tensor([0.0, 0.0]))
    assert float(pf.estimate()[0][:2].norm()) < 0.02
    pf0 = ParticleFilter(_PointModel(0.3), OdometryMotionModel(0, 0, 0, 0), 4000, generator=_gen(9),
                         local_share=0.0)
    pf0.initialize(torch.zeros(4000, 3))
    pf0.predict(torch.zeros(3), torch.zeros(3))
    assert bool((pf0.particles == 0).all())


@pytest.mark.parametrize("local_share", [0.0, 0.05])
def test_local_share_recovers_an_odometry_jump(local_share):
    """A tight cloud whose odometry misses a 1 m displacement: noise-free motion never reaches
    the new position, the local moves find it within a few updates."""
    pf = ParticleFilter(_PointModel(0.2), OdometryMotionModel(0, 0, 0, 0), 1000, generator=_gen(10),
                        local_share=local_share)
    pf.initialize_gaussian([1.0, 1.0, 0.0], [0.01, 0.01, 0.01])
    for _ in range(20):
        pf.step(torch.zeros(3), torch.zeros(3), torch.tensor([2.0, 1.0]))
    err = float((pf.estimate()[0][:2] - torch.tensor([2.0, 1.0])).norm())
    assert (err < 0.3) == (local_share > 0), err


def test_augmented_local_injection_needs_no_grid():
    pf = ParticleFilter(_PointModel(0.2), MOTION, 1000, generator=_gen(11), augmented=(0.05, 0.5),
                        injection="local", local_share=0.0)
    pf.initialize_gaussian([1.0, 1.0, 0.0], [0.01, 0.01, 0.01])
    for _ in range(10):
        pf.update(torch.tensor([1.0, 1.0]))
    injected = sum(pf.update(torch.tensor([1.8, 1.0])).injected for _ in range(30))
    assert injected > 0
    assert float((pf.estimate()[0][:2] - torch.tensor([1.8, 1.0])).norm()) < 0.3
    with pytest.raises(ValueError, match="injection"):
        ParticleFilter(_PointModel(0.2), MOTION, 10, injection="everywhere")


def test_min_ess_tempers_a_likelihood_sharper_than_the_cloud():
    def run(min_ess):
        pf = ParticleFilter(_PointModel(0.005), OdometryMotionModel(0, 0, 0, 0), 1000, generator=_gen(12),
                            min_ess=min_ess)
        pf.initialize_gaussian([0.0, 0.0, 0.0], [0.25, 0.25, 0.01])
        return pf, pf.update(torch.tensor([0.1, 0.0]))

    pf, info = run(0.0)
    assert info.ess < 5 and info.tempering == 1.0
    pf, info = run(0.2)
    assert 0 < info.tempering < 1 and info.ess == pytest.approx(200.0, rel=0.02)
    # the untempered evidence is reported either way
    assert info.log_marginal == pytest.approx(run(0.0)[1].log_marginal, rel=1e-9)
    with pytest.raises(ValueError, match="min_ess"):
        ParticleFilter(_PointModel(0.2), MOTION, 10, min_ess=1.5)
