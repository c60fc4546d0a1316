"""Synthetic environments (gbptorch.maps.synthetic)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from gbptorch.maps import OccupancyGrid, cluttered, office, office_waypoints, rectangular_room
from gbptorch.maps.synthetic import office_layout


@pytest.fixture(autouse=True)
def _real_office_layout(monkeypatch):
    """These tests check the layout itself: the real ``office_layout``, not the session's memo
    of it (tests/conftest.py)."""
    from gbptorch.maps import synthetic

    monkeypatch.setattr(synthetic, "office_layout", getattr(synthetic.office_layout, "__wrapped__",
                                                            synthetic.office_layout))


@pytest.fixture(scope="module")
def office0() -> OccupancyGrid:
    return office(seed=0)


@pytest.fixture(scope="module")
def lab0() -> OccupancyGrid:
    return cluttered(seed=0)


def _cell(grid: OccupancyGrid, x: float, y: float) -> tuple[int, int]:
    return int(y // grid.resolution), int(x // grid.resolution)


# ------------------------------------------------------------------ rectangular room
def test_rectangular_room_closed_form():
    room = rectangular_room(4.0, 3.0, resolution=0.05, wall_thickness=0.1)
    assert room.shape == (60, 80) and room.size_m == pytest.approx((4.0, 3.0))
    occ = room.occupied.numpy()
    assert occ[:2].all() and occ[-2:].all() and occ[:, :2].all() and occ[:, -2:].all()
    assert not occ[2:-2, 2:-2].any()
    assert bool((room.unknown == 0).all())
    # from (1.0, 1.5) looking +x, the first occupied cell starts at W r - k r = 4.0 - 0.1
    row, col = _cell(room, 1.0, 1.5)
    first = col + int(np.argmax(occ[row, col:]))
    assert first * room.resolution == pytest.approx(3.9)
    # the enclosed interior is one connected free region
    _, n = ndimage.label(room.free.numpy())
    assert n == 1


def test_rectangular_room_resolution_and_errors():
    room = rectangular_room(2.0, 1.0, resolution=0.1, wall_thickness=0.02)  # thinner than a cell: 1 cell
    assert room.shape == (10, 20) and int(room.occupied[5].sum()) == 2
    with pytest.raises(ValueError):
        rectangular_room(0.1, 0.1, resolution=0.05, wall_thickness=0.1)
    with pytest.raises(ValueError):
        rectangular_room(1.0, 1.0, resolution=-1.0)


# ------------------------------------------------------------------ office
def test_office_deterministic_and_seeded(office0):
    again = office(seed=0)
    assert torch.equal(again.states, office0.states)
    assert not torch.equal(office(seed=1).states, office0.states)
    assert office0.name and "office" in office0.name
    assert office_waypoints(0) == office_waypoints(0)


def test_office_size_and_free_fraction(office0):
    assert office0.resolution == 0.05 and office0.origin == (0.0, 0.0, 0.0)
    assert office0.size_m == pytest.approx((20.0, 14.0))
    assert office0.shape == (280, 400)
    free = float(office0.free.float().mean())
    assert 0.7 < free < 0.92, free
    coarse = office(resolution=0.1, seed=0)
    assert coarse.shape == (140, 200)


def test_office_doors_connect_rooms(office0):
    lay = office_layout(0)
    assert len(lay.rooms) == 8 and len(lay.doors) == 8
    labels, _ = ndimage.label(office0.free.numpy())  # 4-connected free space
    cx = 0.5 * (lay.corridor[0] + lay.corridor[2])
    cy = 0.5 * (lay.corridor[1] + lay.corridor[3])
    corridor_label = labels[_cell(office0, cx, cy)]
    assert corridor_label > 0
    for (vx, vy) in lay.visit_points:
        assert labels[_cell(office0, vx, vy)] == corridor_label
    # without the door gaps the rooms are closed off: the doors are what connects them
    occ = office0.occupied.numpy().copy()
    t = lay.wall
    for dx, dy in lay.doors:
        r0, r1 = int(round((dy - t / 2) / 0.05)), int(round((dy + t / 2) / 0.05))
        occ[r0:r1, int(round((dx - 0.5) / 0.05)):int(round((dx + 0.5) / 0.05))] = True
    closed, _ = ndimage.label(~occ)
    corridor_closed = closed[_cell(office0, cx, cy)]
    for (vx, vy) in lay.visit_points:
        assert closed[_cell(office0, vx, vy)] != corridor_closed
    # each door is a ~0.9 m gap in its wall
    for dx, dy in lay.doors:
        row = _cell(office0, dx, dy)[0]
        gap = ~office0.occupied.numpy()[row, int((dx - 1.0) / 0.05):int((dx + 1.0) / 0.05)]
        assert gap.sum() * 0.05 == pytest.approx(0.9, abs=0.051)


def test_office_rooms_differ(office0):
    occ = office0.occupied.numpy()
    lay = office_layout(0)
    patches = []
    for x0, y0, x1, y1 in lay.rooms:
        r0, c0 = _cell(office0, x0 + 0.2, y0 + 0.2)
        patches.append(occ[r0:r0 + 100, c0:c0 + 85])  # same-size interior windows
    for i in range(8):
        assert patches[i].any(), f"room {i} has no furniture"
        for j in range(i):
            assert (patches[i] != patches[j]).mean() > 0.02, (i, j)


def test_office_waypoints_clearance(office0):
    wps = np.array(office_waypoints(0))
    assert len(wps) >= 10
    assert not np.any(np.all(wps[1:] == wps[:-1], axis=1)), "consecutive duplicate waypoints"
    dist = office0.distance_field.numpy()
    # sample every segment densely (2 cm) and look up the distance to the nearest obstacle
    for a, b in zip(wps[:-1], wps[1:]):
        n = int(np.linalg.norm(b - a) / 0.02) + 2
        pts = a + np.linspace(0, 1, n)[:, None] * (b - a)
        rows = np.floor(pts[:, 1] / office0.resolution).astype(int)
        cols = np.floor(pts[:, 0] / office0.resolution).astype(int)
        assert office0.free.numpy()[rows, cols].all()
        # distance between cell centres, minus half a cell diagonal for the point's offset
        clearance = dist[rows, cols] - office0.resolution * np.sqrt(0.5)
        assert clearance.min() >= 0.3, (a, b, clearance.min())
    # the waypoints enter every room
    lay = office_layout(0)
    for x0, y0, x1, y1 in lay.rooms:
        assert np.any((wps[:, 0] > x0) & (wps[:, 0] < x1) & (wps[:, 1] > y0) & (wps[:, 1] < y1))


@pytest.mark.parametrize("seed", [1, 2])
def test_office_other_seeds_valid(seed):
    grid = office(seed=seed)
    labels, _ = ndimage.label(grid.free.numpy())
    lay = office_layout(seed)
    wps = np.array(lay.waypoints)
    lab = {labels[_cell(grid, x, y)] for x, y in wps}
    assert len(lab) == 1 and 0 not in lab
    d = grid.distance_field.numpy()
    for a, b in zip(wps[:-1], wps[1:]):
        pts = a + np.linspace(0, 1, int(np.linalg.norm(b - a) / 0.05) + 2)[:, None] * (b - a)
        rc = np.floor(pts[:, ::-1] / grid.resolution).astype(int)
        assert (d[rc[:, 0], rc[:, 1]] - grid.resolution * np.sqrt(0.5)).min() >= 0.3


# ------------------------------------------------------------------ cluttered lab
def test_cluttered_deterministic(lab0):
    assert torch.equal(cluttered(seed=0).states, lab0.states)
    assert not torch.equal(cluttered(seed=3).states, lab0.states)
    assert "cluttered" in lab0.name


def test_cluttered_size_and_small_obstacles(lab0):
    assert lab0.size_m == pytest.approx((10.0, 8.0)) and lab0.shape == (160, 200)
    assert lab0.resolution == 0.05
    occ = lab0.occupied.numpy()
    labels, n = ndimage.label(occ)
    sizes = np.bincount(labels.ravel())[1:]
    small = int((sizes <= 4).sum())  # single cells and 2 x 2 legs
    assert small >= 80, small
    assert n >= 90
    walls = 2 * (200 + 160) * 3
    assert sizes.max() > walls + 200  # the walls with the solid shelves standing against them
    free = float(lab0.free.float().mean())
    assert 0.75 < free < 0.95, free
    # the free space is one region (the legs do not wall anything off)
    fl, nf = ndimage.label(~occ)
    inner = np.bincount(fl.ravel())[1:]
    assert inner.max() > 0.97 * inner.sum()


def test_cluttered_resolution():
    coarse = cluttered(resolution=0.1, seed=0)
    assert coarse.shape == (80, 100)
    labels, n = ndimage.label(coarse.occupied.numpy())
    assert n >= 60
