"""The richer simulated world (gbptorch/world.py): objects, misalignment and glass panes, and
the sensor config key that simulates scans in it while the models keep the map."""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.geometry import wrap_angle
from gbptorch.maps.grid import CellState
from gbptorch.maps.synthetic import office
from gbptorch.raycast import make_caster
from gbptorch.scans import beam_angles
from gbptorch.sensor import Sensor
from gbptorch.sim import People, ray_circle_ranges
from gbptorch.world import richer_world

SENSOR = dict(num_beams=31, fov=math.pi, range_min=0.05, range_max=10.0, caster="marching",
              noise=dict(sigma_hit=0.0))


@pytest.fixture(scope="module")
def grid():
    return office(resolution=0.1)


def test_deterministic_objects_in_free_space(grid):
    a = richer_world(grid, objects=5, glass=0, misalignment=(0, 0, 0), seed=3)
    b = richer_world(grid, objects=5, glass=0, misalignment=(0, 0, 0), seed=3)
    torch.testing.assert_close(a.objects.centres, b.objects.centres)
    assert a.objects.num_people == 5 and not a.objects.solid
    row, col = grid.world_to_cell(a.objects.centres.double())
    dist = grid.distance_field[row, col]
    assert bool((grid.states[row, col] == CellState.FREE).all())
    assert bool((dist > a.objects.radius + 0.1 - 1e-6).all())  # clear of the mapped obstacles
    assert not torch.equal(richer_world(grid, objects=5, seed=4).objects.centres, a.objects.centres)


def test_misaligned_world_is_the_map_moved(grid):
    """Casting in the world at pose p equals casting in the map at T^-1 p (T: the misalignment)."""
    dx, dy, dth = 0.12, -0.07, 0.02
    world = richer_world(grid, objects=0, glass=0, misalignment=(dx, dy, dth))
    cw = make_caster("exact", world.grid, 10.0, dtype=torch.float64)
    cm = make_caster("exact", grid, 10.0, dtype=torch.float64)
    poses = grid.sample_free_poses(20, generator=torch.Generator().manual_seed(0), clearance=0.5).double()
    h, w = grid.shape
    cx, cy = grid.grid_to_world_points(torch.tensor([w * grid.resolution / 2, h * grid.resolution / 2],
                                                    dtype=torch.float64)).tolist()
    # T(m) = c + R(dth) (m - c) + (dx, dy)  ->  T^-1(p) = c + R(-dth) (p - (dx, dy) - c)
    c, s = math.cos(-dth), math.sin(-dth)
    qx, qy = poses[:, 0] - dx - cx, poses[:, 1] - dy - cy
    inv = torch.stack([cx + c * qx - s * qy, cy + s * qx + c * qy, wrap_angle(poses[:, 2] - dth)], -1)
    angles = beam_angles(31, math.pi, dtype=torch.float64)
    torch.testing.assert_close(cw.cast(poses, angles), cm.cast(inv, angles), rtol=0, atol=1e-6)


def test_glass_panes_let_beams_through(grid):
    world = richer_world(grid, objects=0, glass=1, glass_length=1.0, misalignment=(0, 0, 0), seed=1)
    cells = world.glass_cells
    assert cells.shape[0] > 0
    assert bool((grid.states[cells[:, 0], cells[:, 1]] == CellState.OCCUPIED).all())
    assert bool((world.grid.states[cells[:, 0], cells[:, 1]] == CellState.FREE).all())
    # every other cell is unchanged
    changed = (world.grid.states != grid.states).sum()
    assert int(changed) == cells.shape[0]
    # beams from free cells near a pane towards it: longer in the world than in the map for some
    cw, cm = make_caster("exact", world.grid, 10.0), make_caster("exact", grid, 10.0)
    centre = grid.cell_to_world(cells[:, 0], cells[:, 1]).mean(0)
    poses = grid.sample_free_poses(400, generator=torch.Generator().manual_seed(2), clearance=0.2)
    near = poses[(poses[:, :2].double() - centre).norm(dim=1) < 3.0]
    to = torch.atan2(centre[1] - near[:, 1].double(), centre[0] - near[:, 0].double()).float()
    near = torch.cat([near[:, :2], to[:, None]], 1)
    longer = cw.cast(near, torch.zeros(1)) > cm.cast(near, torch.zeros(1)) + 0.2
    assert bool(longer.any())


def test_non_solid_circles_are_ignored_from_inside():
    origins = torch.tensor([[0.0, 0.0]])
    d = torch.tensor([[0.0]])
    centres = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    assert float(ray_circle_ranges(origins, d, centres, torch.tensor([0.5, 0.5]))[0, 0]) == 0.0
    got = ray_circle_ranges(origins, d, centres, torch.tensor([0.5, 0.5]), solid=False)
    assert float(got[0, 0]) == pytest.approx(1.5)
    assert People(centres, 0.3, solid=False).at(torch.arange(2)).solid is False


def test_sensor_world_simulates_in_the_world_and_models_keep_the_map(grid):
    plain = Sensor.from_config(grid, SENSOR)
    rich = Sensor.from_config(grid, dict(SENSOR, world=dict(objects=8, glass=2, seed=0)))
    assert plain.world is None and rich.world is not None
    assert rich.caster.grid is grid and rich.simulator.caster.grid.origin == rich.world.grid.origin != grid.origin
    poses = grid.sample_free_poses(30, generator=torch.Generator().manual_seed(5), clearance=0.4)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    a = plain.simulator.simulate(poses, plain.angles, gen()).clean_ranges
    b = rich.simulator.simulate(poses, rich.angles, gen()).clean_ranges
    assert float((a - b).abs().gt(0.05).double().mean()) > 0.05  # the world differs from the map
    expected = plain.caster.cast(poses, plain.angles)
    torch.testing.assert_close(a, expected.clamp(max=10.0), rtol=0, atol=1e-4)  # noise-free: the map itself


@pytest.mark.parametrize("world, match", [(dict(objects=-1), "world.objects"), (dict(glass=1.5), "world.glass"),
                                          (dict(object_radius=[0.5, 0.1]), "world.object_radius"),
                                          (dict(misalignment=[0.1, float("nan"), 0]), "world.misalignment"),
                                          (dict(glass_length=-1), "world.glass_length"), ("richer", "'world' must be")])
def test_bad_world_settings_are_named(grid, world, match):
    with pytest.raises(ValueError, match=match):
        Sensor.from_config(grid, dict(SENSOR, world=world))
