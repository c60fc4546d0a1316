"""Occupancy-grid mapping with known poses (gbptorch.mapping) and the traversal it uses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import binary_dilation

from gbptorch.mapping import L_FREE_BOOK, L_OCC, build_map, map_bounds, states_from_log_odds

#: Probabilistic Robotics' inverse sensor model (one observation decides a cell; max range carves)
BOOK = dict(l_free=L_FREE_BOOK, carve_max_range=True)
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.maps.io import load_map, save_map
from gbptorch.raycast.exact import ExactCaster, traverse_cells
from gbptorch.scans import LaserScan
from gbptorch.sim import ScanSimulator

RES = 0.05


def _room() -> OccupancyGrid:
    """8 m x 6 m room, 3-cell walls, a solid 1.2 m box and a partition wall."""
    occ = np.zeros((120, 160), dtype=bool)
    occ[:3], occ[-3:], occ[:, :3], occ[:, -3:] = True, True, True, True
    occ[40:64, 100:124] = True  # box: x 5.0-6.2, y 2.0-3.2
    occ[80:117, 50:53] = True  # partition from the top wall down to y = 4.0 at x = 2.5
    return OccupancyGrid.from_occupancy(torch.from_numpy(occ), RES, name="room")


def _poses() -> torch.Tensor:
    xs = torch.tensor([0.8, 1.8, 3.4, 4.4, 7.0])
    ys = torch.tensor([0.8, 1.6, 3.6, 4.6, 5.3])
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    th = torch.linspace(-3.0, 3.0, gx.numel())
    return torch.stack([gx.reshape(-1), gy.reshape(-1), th], dim=-1)


def _angles(n: int = 720) -> torch.Tensor:
    return -math.pi + torch.arange(n, dtype=torch.float32) * (2 * math.pi / n)


@pytest.fixture(scope="module")
def room_map():
    truth = _room()
    poses = _poses()
    assert bool((truth.state_at(poses[:, :2]) == CellState.FREE).all())
    sim = ScanSimulator(ExactCaster(truth, 15.0), sigma_hit=0.01)
    scan = sim.simulate(poses, _angles(), torch.Generator().manual_seed(0))
    assert bool(scan.is_hit.all())  # closed room: every beam returns
    result = build_map(scan, poses, resolution=RES, **BOOK)
    return truth, poses, scan, result


def _to_truth_cells(truth: OccupancyGrid, grid: OccupancyGrid, mask: torch.Tensor) -> np.ndarray:
    """Boolean (H, W) image on the truth grid of the cells of ``grid`` selected by ``mask``."""
    rows, cols = torch.nonzero(mask, as_tuple=True)
    tr, tc = truth.world_to_cell(grid.cell_to_world(rows, cols))
    keep = truth.in_bounds(tr, tc)
    out = np.zeros(truth.shape, dtype=bool)
    out[tr[keep].numpy(), tc[keep].numpy()] = True
    return out


def test_room_walls_precision_recall(room_map):
    truth, poses, scan, result = room_map
    grid = result.grid
    occ_true = truth.occupied.numpy()
    free_true = truth.free.numpy()
    # surface: occupied cells 4-adjacent to free space (the cells a beam can end in)
    surface = occ_true & binary_dilation(free_true, structure=np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]]))
    mapped = _to_truth_cells(truth, grid, grid.occupied)
    n_mapped = int(grid.occupied.sum())
    assert n_mapped > 0
    # precision: mapped occupied cells within 1 cell of a true obstacle (cells off the truth grid count as wrong)
    near_true = binary_dilation(occ_true, structure=np.ones((3, 3), bool))
    precision = float((mapped & near_true).sum()) / n_mapped
    recall = float((surface & binary_dilation(mapped, structure=np.ones((3, 3), bool))).sum()) / surface.sum()
    print(f"precision {precision:.3f} recall {recall:.3f}")
    assert precision >= 0.95, precision
    assert recall >= 0.9, recall


def test_room_free_space_carved_and_unseen_unknown(room_map):
    truth, poses, scan, result = room_map
    grid = result.grid
    # free cells 2+ cells from every obstacle are carved
    clear = truth.free & (truth.distance_field > 2.5 * RES)
    free_img = _to_truth_cells(truth, grid, grid.free)
    carved = float(free_img[clear.numpy()].mean())
    assert carved >= 0.98, carved
    # no carved cell inside an obstacle deeper than one cell
    deep = ~binary_dilation(~truth.occupied.numpy(), structure=np.ones((3, 3), bool))
    assert not (free_img & deep).any()
    # never-seen cells: the box's and walls' inside, and everything off the room, are unknown
    rows, cols = torch.meshgrid(torch.arange(grid.shape[0]), torch.arange(grid.shape[1]), indexing="ij")
    tr, tc = truth.world_to_cell(grid.cell_to_world(rows.reshape(-1), cols.reshape(-1)))
    inside = truth.in_bounds(tr, tc)
    deep_t = torch.from_numpy(deep)[tr.clamp(0, truth.shape[0] - 1), tc.clamp(0, truth.shape[1] - 1)]
    unseen = (~inside | deep_t).reshape(grid.shape)
    assert bool((grid.states[unseen] == CellState.UNKNOWN).all())
    assert bool((result.observations[unseen] == 0).all())
    assert bool((result.log_odds[unseen] == 0).all())
    # the poses themselves are free
    assert bool((grid.state_at(poses[:, :2]) == CellState.FREE).all())


def test_room_recast_matches_scans(room_map):
    """Ranges cast on the built map agree with the simulated scans."""
    truth, poses, scan, result = room_map
    z = ExactCaster(result.grid, 15.0).cast(poses, scan.angles)
    err = (z - scan.ranges).abs()
    assert float(err.median()) < 0.03
    assert float((err < 0.1).float().mean()) > 0.95  # grazing beams slip through a few gaps


def test_bounds_origin_and_size(room_map):
    truth, poses, scan, result = room_map
    grid = result.grid
    xmin, xmax, ymin, ymax = map_bounds(scan, poses, margin=1.0)
    assert grid.origin[2] == 0.0
    for v in grid.origin[:2]:
        assert abs(v / RES - round(v / RES)) < 1e-6  # on a multiple of the resolution
    bx0, bx1, by0, by1 = grid.world_bounds()
    assert bx0 <= xmin and by0 <= ymin and bx1 >= xmax - 1e-9 and by1 >= ymax - 1e-9
    assert bx1 - bx0 < xmax - xmin + 2 * RES and by1 - by0 < ymax - ymin + 2 * RES
    # the room (8 x 6 m) plus 1 m margins, end points sit on the inner wall faces
    assert 9.5 < grid.size_m[0] < 9.9 and 7.5 < grid.size_m[1] < 7.9


def test_save_load_round_trip(room_map, tmp_path):
    grid = room_map[3].grid
    for fmt in ("pgm", "png"):
        path = save_map(grid, tmp_path / f"room_{fmt}.yaml", image_format=fmt)
        back = load_map(path)
        assert torch.equal(back.states, grid.states)
        assert back.resolution == grid.resolution
        assert np.allclose(back.origin, grid.origin, atol=1e-12)


def test_chunking_and_batching_invariant(room_map):
    truth, poses, scan, result = room_map
    small = build_map(scan[:5], poses[:5], bounds=(-1.0, 9.0, -1.0, 7.0), chunk_rays=777, **BOOK)
    big = build_map(scan[:5], poses[:5], bounds=(-1.0, 9.0, -1.0, 7.0), **BOOK)
    assert torch.allclose(small.log_odds, big.log_odds, atol=1e-4)
    assert torch.equal(small.observations, big.observations)
    # one scan at a time, summed, equals the batch
    acc = torch.zeros_like(big.log_odds)
    for t in range(5):
        acc += build_map(scan[t], poses[t], bounds=(-1.0, 9.0, -1.0, 7.0), **BOOK).log_odds
    assert torch.allclose(acc, big.log_odds, atol=1e-4)


# ------------------------------------------------------------------ single beams, REP 117
_BOUNDS = (-1.0, 5.0, -1.0, 5.0)
_POSE = torch.tensor([[0.512, 0.437, 0.3]])


def _scan(ranges, angles=(0.0,), range_min=0.05, range_max=10.0) -> LaserScan:
    return LaserScan(torch.tensor([list(ranges)], dtype=torch.float32),
                     torch.tensor(angles, dtype=torch.float32), range_min, range_max)


def _cells_on_segment(grid: OccupancyGrid, pose, angle: float, t0: float, t1: float, n: int = 4000):
    t = torch.linspace(t0, t1, n, dtype=torch.float64)
    th = float(pose[2]) + angle
    pts = torch.stack([float(pose[0]) + t * math.cos(th), float(pose[1]) + t * math.sin(th)], dim=-1)
    r, c = grid.world_to_cell(pts)
    return set(zip(r.tolist(), c.tolist()))


def test_single_hit_exact_cells():
    z = 2.345
    res = build_map(_scan([z]), _POSE[0], bounds=_BOUNDS, **BOOK)
    grid = res.grid
    end = _POSE[0, :2].double() + z * torch.tensor([math.cos(0.3), math.sin(0.3)], dtype=torch.float64)
    er, ec = grid.world_to_cell(end)
    occ = set(map(tuple, torch.nonzero(grid.occupied).tolist()))
    assert occ == {(int(er), int(ec))}
    assert float(res.log_odds[er, ec]) == pytest.approx(L_OCC, rel=1e-6)
    # free: exactly the cells the segment crosses before the end cell (dense sampling finds them)
    before = _cells_on_segment(grid, _POSE[0], 0.0, 0.0, z) - {(int(er), int(ec))}
    free = set(map(tuple, torch.nonzero(grid.free).tolist()))
    assert free == before
    assert torch.allclose(res.log_odds[grid.free], torch.tensor(L_FREE_BOOK))
    assert int((res.observations > 0).sum()) == len(before) + 1
    assert int(grid.unknown.sum()) == grid.states.numel() - len(before) - 1


def test_hit_thickness_marks_band():
    z, a = 2.0, 0.3
    grid = build_map(_scan([z]), _POSE[0], bounds=_BOUNDS, **BOOK, hit_thickness=a).grid
    band = _cells_on_segment(grid, _POSE[0], 0.0, z - a / 2 + 1e-6, z + a / 2 - 1e-6)
    occ = set(map(tuple, torch.nonzero(grid.occupied).tolist()))
    assert band <= occ and len(occ) <= len(band) + 2
    free = set(map(tuple, torch.nonzero(grid.free).tolist()))
    assert free == _cells_on_segment(grid, _POSE[0], 0.0, 0.0, z - a / 2 - 1e-6) - occ


def test_nan_and_too_close_beams_write_nothing():
    scan = _scan([float("nan"), float("-inf"), 0.01], angles=(-0.5, 0.0, 0.5))
    res = build_map(scan, _POSE[0], bounds=_BOUNDS, **BOOK)
    assert int(res.observations.sum()) == 0
    assert bool(res.grid.unknown.all())
    assert float(res.log_odds.abs().sum()) == 0.0


def test_max_range_beams_only_carve_up_to_cap():
    cap = 3.0
    for reading in (float("inf"), 10.0, 25.0, 4.0):  # +inf, = range_max, > range_max, hit beyond the cap
        res = build_map(_scan([reading]), _POSE[0], bounds=_BOUNDS, **BOOK, range_max_used=cap)
        grid = res.grid
        assert int(grid.occupied.sum()) == 0, reading
        assert bool((res.log_odds <= 0).all())
        free = set(map(tuple, torch.nonzero(grid.free).tolist()))
        assert free == _cells_on_segment(grid, _POSE[0], 0.0, 0.0, cap - 1e-6), reading
    # disabled: max-range readings write nothing
    res = build_map(_scan([float("inf")]), _POSE[0], bounds=_BOUNDS, carve_max_range=False)
    assert int(res.observations.sum()) == 0


def test_mixed_scan_nan_beam_leaves_its_cells_unknown():
    angles = (-1.2, 0.0, 1.2)
    res = build_map(_scan([2.0, float("nan"), float("inf")], angles), _POSE[0], bounds=(-3.0, 5.0, -3.0, 5.0),
                    range_max_used=2.5, **BOOK)
    grid = res.grid
    nan_cells = _cells_on_segment(grid, _POSE[0], 0.0, 0.3, 3.0)  # away from the shared start cell
    assert all(grid.states[r, c] == CellState.UNKNOWN for r, c in nan_cells)
    assert int(grid.occupied.sum()) == 1


def test_rays_clipped_to_bounds_and_pose_off_map():
    # the beam leaves a small map: carved up to the edge, no error; a pose outside the map too
    res = build_map(_scan([8.0], angles=(0.0,)), torch.tensor([0.5, 0.5, 0.0]), bounds=(0.0, 2.0, 0.0, 1.0), **BOOK)
    assert int(res.grid.occupied.sum()) == 0 and int(res.grid.free.sum()) == 30  # x 0.5 .. 2.0
    res = build_map(_scan([3.0], angles=(0.0,)), torch.tensor([-1.0, 0.5, 0.0]), bounds=(0.0, 4.0, 0.0, 1.0), **BOOK)
    assert int(res.grid.free.sum()) == 40 and int(res.grid.occupied.sum()) == 1


def test_states_from_log_odds_thresholds():
    lo = torch.tensor([[2.0, 0.0, -2.0, 0.3]])
    obs = torch.tensor([[1, 0, 1, 1]])
    s = states_from_log_odds(lo, obs, 0.65, 0.45)
    assert s.tolist() == [[CellState.OCCUPIED, CellState.UNKNOWN, CellState.FREE, CellState.UNKNOWN]]
    # an unobserved cell stays unknown even when the thresholds would call p = 0.5 free
    assert states_from_log_odds(lo, obs, 0.9, 0.6)[0, 1] == CellState.UNKNOWN


@pytest.mark.parametrize("kwargs", [dict(resolution=0.0), dict(l_occ=-1.0), dict(l_free=0.5),
                                    dict(hit_thickness=-0.1), dict(range_max_used=0.0),
                                    dict(occupied_thresh=0.3, free_thresh=0.4), dict(bounds=(1.0, 0.0, 0.0, 1.0))])
def test_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        build_map(_scan([1.0]), _POSE[0], **kwargs)


def test_shape_mismatch():
    with pytest.raises(ValueError, match="poses"):
        build_map(_scan([1.0]), torch.zeros(2, 3), **BOOK)
    with pytest.raises(ValueError, match="finite"):
        build_map(_scan([1.0]), torch.tensor([float("nan"), 0.0, 0.0]), **BOOK)


# ------------------------------------------------------------------ the traversal
def test_traverse_cells_agrees_with_exact_caster():
    """The first obstacle cell the traversal visits is where the exact caster stops."""
    truth = _room()
    caster = ExactCaster(truth, 12.0)
    g = torch.Generator().manual_seed(1)
    n = 3000
    poses = truth.sample_free_poses(n, generator=g)
    x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
    ref = caster.cast_rays(x, y, th)
    first = torch.full((n,), 12.0)
    occ = truth.occupied
    for ray, row, col, t_in, t_out in traverse_cells(x, y, th, torch.full((n,), 12.0), truth.shape, RES):
        assert bool((t_out >= t_in - 1e-5).all())
        hit = occ[row, col]
        first[ray[hit]] = torch.minimum(first[ray[hit]], t_in[hit])
    assert torch.allclose(first.clamp(max=12.0), ref, atol=1e-4)


def test_traverse_cells_contiguous_segments():
    """Each ray's cells are 4-connected and its segments tile [0, t_max]."""
    g = torch.Generator().manual_seed(2)
    n = 200
    x = torch.rand(n, generator=g) * 3 + 3.5  # rays stay inside the 10 m x 10 m grid
    y = torch.rand(n, generator=g) * 3 + 3.5
    th = torch.rand(n, generator=g) * 2 * math.pi - math.pi
    th[:4] = torch.tensor([0.0, math.pi / 2, -math.pi, -math.pi / 2])  # axis-parallel rays
    t_max = torch.rand(n, generator=g) * 2.0
    cells: dict[int, list] = {i: [] for i in range(n)}
    for ray, row, col, t_in, t_out in traverse_cells(x, y, th, t_max, (200, 200), RES):
        for i, r, c, a, b in zip(ray.tolist(), row.tolist(), col.tolist(), t_in.tolist(), t_out.tolist()):
            cells[i].append((r, c, a, b))
    for i, seq in cells.items():
        assert seq[0][2] == 0.0
        assert seq[-1][2] <= t_max[i] + 1e-6 < seq[-1][3] + 1e-5
        for (r0, c0, _, b0), (r1, c1, a1, _) in zip(seq, seq[1:]):
            assert abs(r1 - r0) + abs(c1 - c0) == 1
            assert a1 == pytest.approx(b0, abs=1e-5)


def test_defaults_need_two_passes_and_do_not_carve_max_range():
    """The defaults (chosen on the shared logs, gbptorch.mapping's docstring): a cell passed once
    stays unknown (log odds -0.2: p = 0.45), twice is free; a max-range reading writes nothing."""
    one = build_map(_scan([2.345]), _POSE[0], bounds=_BOUNDS)
    assert int(one.grid.free.sum()) == 0 and int(one.grid.occupied.sum()) == 1
    two = LaserScan(torch.tensor([[2.345], [2.345]]), torch.tensor([0.0]), 0.05, 10.0)
    twice = build_map(two, _POSE[0].expand(2, 3), bounds=_BOUNDS)
    assert int(twice.grid.free.sum()) > 0
    assert int(build_map(_scan([float("inf")]), _POSE[0], bounds=_BOUNDS).observations.sum()) == 0
