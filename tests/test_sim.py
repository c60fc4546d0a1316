"""Scan simulator (error sources, people, determinism) and synthetic runs."""

import math

import pytest
import torch

from gbptorch.geometry import relative, wrap_angle
from gbptorch.maps.grid import CellState
from gbptorch.maps.synthetic import office, office_waypoints, rectangular_room
from gbptorch.raycast import make_caster
from gbptorch.scans import beam_angles
from gbptorch.sim import People, ScanSimulator, Trajectory, ray_circle_ranges, simulate_run

MAX = 8.0


@pytest.fixture(scope="module")
def room():
    return rectangular_room(6.0, 4.0, resolution=0.05)


@pytest.fixture(scope="module")
def caster(room):
    return make_caster("exact", room, MAX)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _poses(n=20, seed=0):
    g = _gen(seed)
    u = torch.rand(n, 3, generator=g)
    return torch.stack([1.0 + 4.0 * u[:, 0], 1.0 + 2.0 * u[:, 1], (u[:, 2] * 2 - 1) * math.pi], -1)


def test_noise_free_equals_caster(caster):
    sim = ScanSimulator(caster, sigma_hit=0.0, max_as_inf=False)
    poses, angles = _poses(), beam_angles(61)
    scan = sim.simulate(poses, angles, _gen())
    assert scan.ranges.shape == (20, 61) and scan.range_max == MAX
    assert torch.equal(scan.ranges, caster.cast(poses, angles))


def test_max_readings_are_inf_by_default():
    grid = rectangular_room(20.0, 20.0, resolution=0.1)
    sim = ScanSimulator(make_caster("exact", grid, 3.0), sigma_hit=0.0)
    scan = sim.simulate(torch.tensor([[10.0, 10.0, 0.0]]), beam_angles(31), _gen())
    assert torch.isposinf(scan.ranges).all() and scan.is_max.all() and scan.valid.all()


def test_p_max_one_gives_all_max(caster):
    scan = ScanSimulator(caster, p_max=1.0).simulate(_poses(), beam_angles(61), _gen())
    assert torch.isposinf(scan.ranges).all()
    scan = ScanSimulator(caster, p_max=1.0, max_as_inf=False).simulate(_poses(), beam_angles(61), _gen())
    assert (scan.ranges == MAX).all() and scan.is_max.all()


def test_gaussian_noise_std(caster):
    sigma = 0.05
    poses, angles = _poses(200), beam_angles(61)
    scan = ScanSimulator(caster, sigma_hit=sigma).simulate(poses, angles, _gen(1))
    err = scan.ranges - caster.cast(poses, angles)
    assert abs(float(err.mean())) < 3 * sigma / math.sqrt(err.numel()) + 1e-4
    assert abs(float(err.std()) / sigma - 1) < 0.02


def test_short_and_random_readings(caster):
    poses, angles = _poses(200), beam_angles(61)
    zstar = caster.cast(poses, angles).double()
    lam = 0.7
    short = ScanSimulator(caster, p_short=1.0, lambda_short=lam).simulate(poses, angles, _gen(2)).ranges
    assert (short <= zstar.float() + 1e-5).all() and (short >= 0).all()
    # mean of an exponential truncated at z*: 1/lam - z* e^{-lam z*} / (1 - e^{-lam z*})
    mean = 1 / lam - zstar * torch.exp(-lam * zstar) / (1 - torch.exp(-lam * zstar))
    assert abs(float(short.double().mean() - mean.mean())) < 0.02
    rnd = ScanSimulator(caster, p_rand=1.0).simulate(poses, angles, _gen(3)).ranges
    assert (rnd >= 0).all() and (rnd < MAX).all() and abs(float(rnd.mean()) - MAX / 2) < 0.05


def test_mixture_fractions(caster):
    sim = ScanSimulator(caster, sigma_hit=0.0, p_max=0.2, p_rand=0.1, p_short=0.1, max_as_inf=True)
    poses, angles = _poses(500), beam_angles(61)
    r = sim.simulate(poses, angles, _gen(4)).ranges
    assert abs(float(torch.isposinf(r).float().mean()) - 0.2) < 0.01


def test_range_min_gives_minus_inf(caster):
    sim = ScanSimulator(caster, range_min=0.5, p_short=1.0, lambda_short=5.0)
    scan = sim.simulate(_poses(50), beam_angles(61), _gen(5))
    r = scan.ranges
    assert torch.isneginf(r).any() and not ((r > -math.inf) & (r < 0.5)).any()
    assert not scan.valid[torch.isneginf(r)].any()


def test_people_shorten_exactly_the_beams_that_hit_them(caster):
    pose = torch.tensor([[1.5, 2.0, 0.3]])
    c, rad = torch.tensor([3.0, 2.2]), 0.3
    angles = beam_angles(181)
    sim = ScanSimulator(caster, sigma_hit=0.0, people=People(c[None], rad), max_as_inf=False)
    got = sim.simulate(pose, angles, _gen()).ranges[0].double()
    walls = caster.cast(pose, angles)[0].double()
    # closed form: beam at world angle a meets the circle at t = p - sqrt(r^2 - q^2)
    a = (pose[0, 2] + angles).double()
    rel = (c - pose[0, :2]).double()
    p = torch.cos(a) * rel[0] + torch.sin(a) * rel[1]
    q2 = rel.pow(2).sum() - p * p
    hits = (q2 < rad ** 2) & (p > 0)
    t = p - torch.sqrt((rad ** 2 - q2).clamp(min=0))
    expected = torch.where(hits, torch.minimum(t, walls), walls)
    assert 3 <= int(hits.sum()) < 181
    assert torch.allclose(got, expected, atol=1e-5)
    assert torch.equal(got[~hits], walls[~hits].to(got))


def test_ray_circle_inside_and_behind():
    o = torch.tensor([[0.0, 0.0], [5.0, 0.0]])
    d = torch.tensor([[0.0, math.pi], [0.0, math.pi]])
    t = ray_circle_ranges(o, d, torch.tensor([[0.0, 0.0], [3.0, 0.0]]), torch.tensor([0.5, 0.5]))
    assert float(t[0, 0]) == 0.0 and float(t[0, 1]) == 0.0  # inside the first circle
    assert math.isinf(float(t[1, 0])) and abs(float(t[1, 1]) - 1.5) < 1e-6  # second circle ahead only at pi


def test_determinism_and_sensor_offset(caster):
    sim = ScanSimulator(caster, sigma_hit=0.03, p_short=0.05, p_max=0.05, p_rand=0.05)
    poses, angles = _poses(), beam_angles(61)
    a = sim.simulate(poses, angles, _gen(7)).ranges
    b = sim.simulate(poses, angles, _gen(7)).ranges
    c = sim.simulate(poses, angles, _gen(8)).ranges
    assert torch.equal(a, b) and not torch.equal(a, c)
    # a forward sensor offset of 0.2 m equals casting from the shifted pose
    off = torch.tensor([0.2, 0.0, 0.0])
    sim0 = ScanSimulator(caster, sigma_hit=0.0, max_as_inf=False)
    shifted = poses.clone()
    shifted[:, 0] += 0.2 * torch.cos(poses[:, 2])
    shifted[:, 1] += 0.2 * torch.sin(poses[:, 2])
    assert torch.allclose(sim0.simulate(poses, angles, _gen(), sensor_offset=off).ranges,
                          caster.cast(shifted, angles), atol=1e-4)


def test_bad_probabilities(caster):
    with pytest.raises(ValueError):
        ScanSimulator(caster, p_max=0.6, p_rand=0.6)


def test_trajectory_shape_and_turns():
    wp = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    traj = Trajectory.from_waypoints(wp, step=0.25, turn_step=math.radians(30))
    p = traj.poses
    # 4 steps east, 3 turning steps (90 deg / 30), 4 steps north, plus the start
    assert len(traj) == 1 + 4 + 3 + 4
    assert torch.allclose(p[4], torch.tensor([1.0, 0.0, 0.0]))
    assert torch.allclose(p[7], torch.tensor([1.0, 0.0, math.pi / 2]))
    assert torch.allclose(p[-1], torch.tensor([1.0, 1.0, math.pi / 2]))
    steps = torch.linalg.vector_norm(p[1:, :2] - p[:-1, :2], dim=-1)
    assert (steps <= 0.25 + 1e-6).all()
    assert (wrap_angle(p[1:, 2] - p[:-1, 2]).abs() <= math.radians(30) + 1e-6).all()


def test_office_waypoint_trajectory_collision_free():
    grid = office(resolution=0.05, seed=0)
    traj = Trajectory.from_waypoints(office_waypoints(seed=0), step=0.05)
    states = grid.state_at(traj.poses[:, :2])
    assert len(traj) > 500 and (states == CellState.FREE).all()
    # and with some clearance from every obstacle
    row, col = grid.world_to_cell(traj.poses[:, :2])
    assert float(grid.distance_field[row, col].min()) >= 0.25


def test_simulate_run_zero_noise_odometry(caster, room):
    wp = torch.tensor([[1.0, 1.0], [5.0, 1.0], [5.0, 3.0], [1.0, 3.0]])
    sim = ScanSimulator(caster, sigma_hit=0.01)
    run = simulate_run(room, wp, sim, beam_angles(31), step=0.3, motion_noise=(0.0, 0.0, 0.0, 0.0),
                       generator=_gen(), odom_start=(10.0, -3.0, 1.0))
    t = len(run)
    assert run.true_poses.shape == (t, 3) and run.odometry.shape == (t, 3) and run.scans.ranges.shape == (t, 31)
    assert (room.state_at(run.true_poses[:, :2]) != CellState.OCCUPIED).all()
    assert torch.allclose(run.odometry[0], torch.tensor([10.0, -3.0, 1.0]))
    inc_err = run.odometry_increments() - run.true_increments()
    assert float(inc_err.abs().max()) < 1e-5
    # noisy odometry: increments close to the truth, but the odometry pose drifts
    noisy = simulate_run(room, wp, sim, beam_angles(31), step=0.3, motion_noise=(0.01, 0.01, 0.01, 0.01),
                         generator=_gen(1), odom_start=(10.0, -3.0, 1.0))
    err = noisy.odometry_increments() - noisy.true_increments()
    assert 0 < float(err[:, :2].abs().max()) < 0.15
    drift = relative(noisy.odometry[-1], run.odometry[-1])
    assert float(drift[:2].norm()) > 1e-3


def test_simulate_run_moving_people(caster, room):
    wp = torch.tensor([[1.0, 2.0], [3.0, 2.0]])
    sim = ScanSimulator(caster, sigma_hit=0.0, max_as_inf=False)
    people = People(torch.tensor([[4.0, 1.0]]), 0.3, velocities=torch.tensor([[0.0, 0.25]]))
    run = simulate_run(room, wp, sim, torch.tensor([0.0]), step=0.25, motion_noise=(0, 0, 0, 0),
                       generator=_gen(), people=people)
    plain = caster.cast(run.true_poses, torch.tensor([0.0]))[:, 0]
    r = run.scans.ranges[:, 0]
    # the person crosses the beam's line (y = 2) between steps 2.8 and 5.2: shorter there only
    crossing = (torch.arange(len(run)) * 0.25 + 1.0 - 2.0).abs() < 0.3
    assert torch.equal(r < plain - 1e-4, crossing)
