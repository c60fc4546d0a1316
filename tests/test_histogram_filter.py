"""The 3-D histogram filter: motion update conserves and moves mass correctly; measurement
updates localize a robot in a small asymmetric room."""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.filters.histogram import HistogramFilter
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.models.likelihood_field import LikelihoodFieldModel
from gbptorch.motion import OdometryMotionModel
from gbptorch.raycast import make_caster
from gbptorch.scans import beam_angles
from gbptorch.sim import ScanSimulator


def asymmetric_room(res: float = 0.05) -> OccupancyGrid:
    """A 6 m x 4 m walled room with two boxes that break its symmetry."""
    h, w = int(round(4 / res)), int(round(6 / res))
    occ = torch.zeros(h, w, dtype=torch.bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    occ[int(0.6 / res):int(1.4 / res), int(1.0 / res):int(1.6 / res)] = True   # box near the lower left
    occ[int(2.6 / res):int(3.4 / res), int(2.2 / res):int(3.0 / res)] = True   # cabinet upper middle
    return OccupancyGrid.from_occupancy(occ, res, name="asymmetric_room")


def make_filter(grid, **kw):
    model = LikelihoodFieldModel(grid, sigma_hit=0.1)
    motion = OdometryMotionModel(0.02, 0.02, 0.02, 0.02)
    return HistogramFilter(model, motion, grid, generator=torch.Generator().manual_seed(0), **kw)


def test_motion_update_moves_the_mode_by_the_odometry():
    grid = asymmetric_room()
    hf = make_filter(grid, cell_size=0.1, heading_bins=16)
    start = torch.tensor([2.05, 2.05, float(hf.thetas[4])])  # a cell centre, heading bin 4
    hf.initialize_gaussian(start, std=(0.05, 0.05, 0.05))
    mean0, cov0 = hf.estimate()
    # drive 1 m along the current heading, then turn by one heading bin
    odom_prev = torch.tensor([0.0, 0.0, 0.0])
    odom_now = torch.tensor([1.0, 0.0, hf.dtheta])
    hf.predict(odom_prev, odom_now)
    mean1, cov1 = hf.estimate()
    expected = torch.tensor([start[0] + math.cos(start[2]), start[1] + math.sin(start[2])])
    assert torch.allclose(mean1[:2], expected, atol=0.05)
    assert abs(float(mean1[2] - (mean0[2] + hf.dtheta))) < 0.05
    assert torch.isclose(hf.probabilities().sum(), torch.tensor(1.0), atol=1e-5)
    assert float(cov1[0, 0]) > float(cov0[0, 0]) and float(cov1[2, 2]) > float(cov0[2, 2])  # motion noise spreads it


def test_motion_update_moves_the_reversed_share_backwards():
    """With the motion model's ``reverse_probability = w`` a share ``w`` of the belief moves against
    the odometry and the rest with it, as the particle filter's sampler does."""
    grid = asymmetric_room()
    w = 0.25
    hf = HistogramFilter(LikelihoodFieldModel(grid, sigma_hit=0.1),
                         OdometryMotionModel(0.02, 0.02, 0.02, 0.02, reverse_probability=w), grid, cell_size=0.1,
                         heading_bins=16)
    start = torch.tensor([3.05, 2.05, float(hf.thetas[0])])  # heading -pi: forward is -x
    hf.initialize_gaussian(start, std=(0.05, 0.05, 0.05))
    hf.predict(torch.zeros(3), torch.tensor([0.8, 0.0, 0.0]))
    p = hf.probabilities().sum(dim=(0, 1))  # (X,) mass per column
    xs = hf.xs
    ahead, behind = float(p[xs < 3.05 - 0.4].sum()), float(p[xs > 3.05 + 0.4].sum())
    assert abs(ahead - (1 - w)) < 0.02 and abs(behind - w) < 0.02, (ahead, behind)
    mean_ahead = float((p * xs)[xs < 3.05 - 0.4].sum()) / ahead
    mean_behind = float((p * xs)[xs > 3.05 + 0.4].sum()) / behind
    assert abs(mean_ahead - 2.25) < 0.05 and abs(mean_behind - 3.85) < 0.05, (mean_ahead, mean_behind)


def test_pure_rotation_keeps_position_and_free_cells_only():
    grid = asymmetric_room()
    hf = make_filter(grid, cell_size=0.2, heading_bins=12)
    hf.initialize_gaussian(torch.tensor([3.0, 2.0, 0.0]), std=(0.2, 0.2, 0.3))
    before, _ = hf.estimate()
    hf.predict(torch.zeros(3), torch.tensor([0.0, 0.0, math.pi / 2]))
    after, _ = hf.estimate()
    assert torch.allclose(after[:2], before[:2], atol=0.02)
    assert abs(float(after[2]) - math.pi / 2) < 0.05
    # occupied / off-map cells never hold belief
    p = hf.probabilities()
    assert float(p[:, ~hf.free].sum()) == 0.0


def test_global_localization_in_asymmetric_room():
    grid = asymmetric_room()
    caster = make_caster("exact", grid, 8.0)
    sim = ScanSimulator(caster, sigma_hit=0.02)
    angles = beam_angles(31, 2 * math.pi * 350 / 360)
    gen = torch.Generator().manual_seed(3)
    true_pose = torch.tensor([[4.3, 1.3, 2.0]])
    hf = make_filter(grid, cell_size=0.2, heading_bins=24, samples=16)
    for _ in range(2):
        scan = sim.simulate(true_pose, angles, generator=gen)[0]
        hf.update(scan)
    mean, _ = hf.estimate()
    mass = hf.probabilities().reshape(-1)
    near = torch.linalg.norm(hf.cell_poses()[:, :2] - true_pose[:, :2], dim=1) < 0.3
    assert float(mass[near].sum()) > 0.9
    assert torch.linalg.norm(mean[:2] - true_pose[0, :2]) < 0.25
    assert abs(float(torch.atan2(torch.sin(mean[2] - 2.0), torch.cos(mean[2] - 2.0)))) < 0.3
    # no belief threshold: every free cell, at every heading, is scored
    assert hf.last_update["evaluated_cells"] == int(hf.free.sum()) * 24


def test_belief_threshold_skips_cells_but_keeps_the_answer():
    grid = asymmetric_room()
    caster = make_caster("exact", grid, 8.0)
    angles = beam_angles(31, 2 * math.pi * 350 / 360)
    true_pose = torch.tensor([[4.3, 1.3, 2.0]])
    scan = ScanSimulator(caster, sigma_hit=0.02).simulate(true_pose, angles, torch.Generator().manual_seed(1))[0]
    full = make_filter(grid, cell_size=0.2, heading_bins=24, samples=4)
    full.initialize_gaussian(true_pose[0], std=(0.3, 0.3, 0.3))
    fast = make_filter(grid, cell_size=0.2, heading_bins=24, samples=4, belief_threshold=1e-3)
    fast.initialize_gaussian(true_pose[0], std=(0.3, 0.3, 0.3))
    full.update(scan)
    fast.update(scan)
    assert fast.last_update["evaluated_cells"] < 0.5 * full.last_update["evaluated_cells"]
    assert torch.equal(full.mode(), fast.mode())


def test_rejects_bad_arguments():
    grid = asymmetric_room()
    with pytest.raises(ValueError):
        make_filter(grid, belief_threshold=1.5)
    with pytest.raises(ValueError):
        make_filter(grid, cell_size=0.0)
