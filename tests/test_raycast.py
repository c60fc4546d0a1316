"""Ray casters: closed-form ranges, the map frame, the reference traversal, casters vs exact."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gbptorch.data.datasets import reference_rays, shared_datasets_dir
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.maps.synthetic import cluttered, office
from gbptorch.raycast import CASTERS, ExactCaster, RayCaster, make_caster

_DATA = shared_datasets_dir()  # $GBPTORCH_DATASETS, else ../shared/datasets
REF = (_DATA or Path("../shared/datasets")) / "maps" / "raycast_reference_queries.npz"
needs_ref = pytest.mark.skipif(not REF.exists(), reason=f"reference queries not found at {REF}")

# name -> constructor kwargs used in the tests (small LUT: coarse but fast to build)
CASTER_KW = {"exact": {}, "marching": {}, "lut": {"theta_bins": 72}}
NAMES = list(CASTERS)  # exact, marching, lut
# |error| vs the closed form (m) in the room tests: exact / marching are exact up to float32 and
# the marching's 1e-3-cell crossing nudge; the LUT is tested separately against the exact caster
ROOM_TOL = {"exact": 2e-4, "marching": 5e-4}


# ----------------------------------------------------------------------------- helpers
def room_grid(h=40, w=60, res=0.1, origin=(0.0, 0.0, 0.0)) -> OccupancyGrid:
    """A closed room: a one-cell wall around ``h x w`` cells; the free interior in the grid
    frame is ``[res, (w - 1) res] x [res, (h - 1) res]``."""
    occ = torch.zeros(h, w, dtype=torch.bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return OccupancyGrid.from_occupancy(occ, res, origin)


def box_ranges(x, y, theta, x0, x1, y0, y1, range_max):
    """Closed-form distance from inside the box ``[x0, x1] x [y0, y1]`` to its boundary."""
    c, s = np.cos(theta), np.sin(theta)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (x1 - x) / c, np.where(c < 0, (x0 - x) / c, np.inf))
        ty = np.where(s > 0, (y1 - y) / s, np.where(s < 0, (y0 - y) / s, np.inf))
    return np.minimum(np.minimum(tx, ty), range_max)


def random_rects_grid(seed=0, h=160, w=200, res=0.05, n=40) -> OccupancyGrid:
    """Random axis-aligned boxes and single-cell posts inside a walled room."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((h, w), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    for _ in range(n):
        r0, c0 = rng.integers(0, h), rng.integers(0, w)
        occ[r0:r0 + rng.integers(1, 12), c0:c0 + rng.integers(1, 12)] = True
    for _ in range(60):
        occ[rng.integers(0, h), rng.integers(0, w)] = True
    return OccupancyGrid.from_occupancy(torch.from_numpy(occ), res)


def random_rays(grid: OccupancyGrid, n: int, seed: int = 0):
    """Grid-frame rays uniform over free space with uniform headings."""
    gen = torch.Generator().manual_seed(seed)
    poses = grid.world_to_grid(grid.sample_free_poses(n, generator=gen))
    return poses[:, 0].contiguous(), poses[:, 1].contiguous(), poses[:, 2].contiguous()


def load_reference(prefix: str):
    """``(grid, x, y, theta, ref, range_max)`` in metres from the npz (our row order)."""
    d = np.load(REF)
    occ = d[prefix + "occupied"]
    res = float(d[prefix + "resolution_m"])
    grid = OccupancyGrid.from_occupancy(torch.from_numpy(occ[::-1].copy()), res, name=prefix or "stata")
    # image coords (row 0 at the top, theta toward +row) -> grid frame (row 0 at the bottom)
    return (grid, *reference_rays(d, prefix))


# ----------------------------------------------------------------------------- API
def test_make_caster_names():
    grid = room_grid()
    for name in NAMES:
        c = make_caster(name.upper(), grid, 5.0, **CASTER_KW[name])  # names are case-insensitive
        assert type(c) is CASTERS[name] and c.range_max == 5.0
    with pytest.raises(ValueError, match="unknown ray caster"):
        make_caster("nope", grid, 5.0)
    with pytest.raises(ValueError):
        ExactCaster(grid, 0.0)


@pytest.mark.parametrize("name", NAMES)
def test_shapes_and_dtype(name):
    grid = room_grid()
    c = make_caster(name, grid, 5.0, **CASTER_KW[name])
    poses = torch.tensor([[3.0, 2.0, 0.1], [1.0, 1.0, -2.0]])
    angles = torch.linspace(-1.5, 1.5, 7)
    r = c.cast(poses, angles)
    assert r.shape == (2, 7) and r.dtype == torch.float32
    assert c.cast_rays(torch.zeros(0), torch.zeros(0), torch.zeros(0)).shape == (0,)


# ----------------------------------------------------------------------------- closed form
@pytest.mark.parametrize("name", [n for n in NAMES if n in ROOM_TOL])
def test_room_axes_and_diagonals(name):
    grid = room_grid()  # interior [0.1, 5.9] x [0.1, 3.9]
    c = make_caster(name, grid, 10.0, **CASTER_KW[name])
    x0, y0 = 3.03, 2.01  # off the cell lattice, so diagonals do not pass through corners
    th = torch.tensor([0.0, math.pi, math.pi / 2, -math.pi / 2, math.pi / 4, 3 * math.pi / 4,
                       -math.pi / 4, -3 * math.pi / 4])
    r = c.cast_rays(torch.full((8,), x0), torch.full((8,), y0), th).double().numpy()
    d2 = math.sqrt(2.0)
    expect = [5.9 - x0, x0 - 0.1, 3.9 - y0, y0 - 0.1,
              min(5.9 - x0, 3.9 - y0) * d2, min(x0 - 0.1, 3.9 - y0) * d2,
              min(5.9 - x0, y0 - 0.1) * d2, min(x0 - 0.1, y0 - 0.1) * d2]
    np.testing.assert_allclose(r, expect, atol=ROOM_TOL[name])


@pytest.mark.parametrize("name", [n for n in NAMES if n in ROOM_TOL])
def test_room_random_rays_closed_form(name):
    grid = room_grid()
    c = make_caster(name, grid, 4.0, **CASTER_KW[name])
    rng = np.random.default_rng(1)
    n = 5000
    x = rng.uniform(0.1, 5.9, n)
    y = rng.uniform(0.1, 3.9, n)
    th = rng.uniform(-math.pi, math.pi, n)
    r = c.cast_rays(torch.tensor(x).float(), torch.tensor(y).float(), torch.tensor(th).float())
    expect = box_ranges(x, y, th, 0.1, 5.9, 0.1, 3.9, 4.0)
    err = np.abs(r.double().numpy() - expect)
    assert err.max() < ROOM_TOL[name] + 1e-5 * expect.max()
    assert (r.numpy() == 4.0).sum() == (expect >= 4.0).sum()  # max-range rays exact


@pytest.mark.parametrize("name", [n for n in NAMES if n in ROOM_TOL])
def test_room_corners_and_special_starts(name):
    grid = room_grid()
    c = make_caster(name, grid, 10.0, **CASTER_KW[name])
    tol = ROOM_TOL[name]
    # rays aimed exactly at the interior corners from the centre
    x0, y0 = 3.0, 2.0
    corners = [(5.9, 3.9), (0.1, 3.9), (0.1, 0.1), (5.9, 0.1)]
    th = torch.tensor([math.atan2(cy - y0, cx - x0) for cx, cy in corners])
    r = c.cast_rays(torch.full((4,), x0), torch.full((4,), y0), th)
    expect = [math.hypot(cx - x0, cy - y0) for cx, cy in corners]
    np.testing.assert_allclose(r.numpy(), expect, atol=tol)
    # just inside a corner cell, looking along the walls and into the corner
    r = c.cast_rays(torch.tensor([0.12, 0.12, 0.12]), torch.tensor([0.13, 0.13, 0.13]),
                    torch.tensor([math.pi, -math.pi / 2, -3 * math.pi / 4]))
    np.testing.assert_allclose(r.numpy(), [0.02, 0.03, 0.02 * math.sqrt(2)], atol=tol)
    # inside a wall -> 0; off the map looking in -> distance to the wall cell; away -> max range
    r = c.cast_rays(torch.tensor([0.05, -1.0, -1.0, 7.0, 3.0]),
                    torch.tensor([2.0, 2.0, 2.0, -1.0, 2.0]),
                    torch.tensor([0.0, 0.0, math.pi, math.pi / 2, 0.0]))
    np.testing.assert_allclose(r[:4].numpy(), [0.0, 1.0, 10.0, 10.0], atol=tol)


@pytest.mark.parametrize("name", [n for n in NAMES if n in ROOM_TOL])
def test_max_range_and_unknown(name):
    h, w, res = 20, 200, 0.1  # 20 m long corridor
    occ = torch.zeros(h, w, dtype=torch.bool)
    occ[:, -1] = True
    unknown = torch.zeros(h, w, dtype=torch.bool)
    unknown[:, 100] = True  # an unknown column at x = 10 m
    grid = OccupancyGrid.from_occupancy(occ, res, unknown=unknown)
    x, y, th = torch.tensor([0.55, 6.05, 12.0, 19.0]), torch.full((4,), 1.0), torch.zeros(4)
    c = make_caster(name, grid, 5.0, **CASTER_KW[name])
    np.testing.assert_allclose(c.cast_rays(x, y, th).numpy(), [5.0, 5.0, 5.0, 0.9], atol=ROOM_TOL[name])
    c = make_caster(name, grid, 5.0, unknown_is_occupied=True, **CASTER_KW[name])
    np.testing.assert_allclose(c.cast_rays(x, y, th).numpy(), [5.0, 3.95, 5.0, 0.9], atol=ROOM_TOL[name])
    assert grid.states[0, 100] == CellState.UNKNOWN


@pytest.mark.parametrize("name", NAMES)
def test_origin_with_yaw_matches_axis_aligned(name):
    """A map with a non-zero origin and yaw 3.14 (as the Stata basement map) gives the same
    ranges as the axis-aligned map for corresponding poses."""
    plain = room_grid()
    origin = (25.9, 48.5, 3.14)
    rotated = room_grid(origin=origin)
    c0 = make_caster(name, plain, 10.0, **CASTER_KW[name])
    c1 = make_caster(name, rotated, 10.0, **CASTER_KW[name])
    gen = torch.Generator().manual_seed(3)
    grid_poses = plain.sample_free_poses(200, generator=gen, dtype=torch.float64)
    world_poses = rotated.grid_to_world(grid_poses)
    angles = torch.linspace(-math.pi / 2, math.pi / 2, 31)
    r0 = c0.cast(grid_poses.float(), angles)
    r1 = c1.cast(world_poses.float(), angles)
    # float32 world coordinates near (26, 48) carry ~4e-6 m rounding
    diff = (r0 - r1).abs()
    if name == "lut":  # a start within ~4e-6 m of a cell boundary may look up the neighbour cell
        assert (diff > 1e-3).float().mean() < 0.01 and diff.max() < 0.5
    else:
        assert diff.max() < 1e-3
    # and against the closed form for the exact caster (the room is convex: no jumps)
    if name == "exact":
        g = grid_poses.numpy()
        th = (g[:, 2:3] + angles.double().numpy()[None, :])
        x = np.broadcast_to(g[:, 0:1], th.shape)
        y = np.broadcast_to(g[:, 1:2], th.shape)
        expect = box_ranges(x, y, th, 0.1, 5.9, 0.1, 3.9, 10.0)
        assert np.abs(r1.double().numpy() - expect).max() < 1e-3


# ----------------------------------------------------------------------------- reference
@needs_ref
@pytest.mark.parametrize("prefix", ["", "willow_"])
def test_exact_matches_reference_traversal(prefix):
    """ExactCaster vs the npz's independent float64 traversal (``ref_dda``), 1000 rays per map.
    Measured: max 4e-4 px in float32 (0 in float64)."""
    grid, x, y, th, ref, range_max = load_reference(prefix)
    res = grid.resolution
    r = ExactCaster(grid, range_max).cast_rays(x, y, th).double().numpy()
    err_px = np.abs(r - ref) / res
    assert err_px.max() < 2e-3
    r64 = ExactCaster(grid, range_max, dtype=torch.float64).cast_rays(x.double(), y.double(), th.double())
    assert (np.abs(r64.double().numpy() - ref) / res).max() < 2e-3


# ----------------------------------------------------------------------------- vs exact
def _errors(caster, exact, grid, n, seed=0):
    x, y, th = random_rays(grid, n, seed)
    return (caster.cast_rays(x, y, th) - exact.cast_rays(x, y, th)).abs().double().numpy()


def _synthetic_maps():
    return [cluttered(seed=0), office(resolution=0.1, seed=0), random_rects_grid(0)]


@pytest.mark.parametrize("which", [0, 1, 2])
def test_marching_matches_exact_on_synthetic_maps(which):
    grid = _synthetic_maps()[which]
    exact, march = ExactCaster(grid, 10.0), make_caster("marching", grid, 10.0)
    err = _errors(march, exact, grid, 20000, seed=which)
    # measured: median 0, max ~2e-6 m (float32 rounding; the marcher finishes with exact crossings)
    assert np.median(err) < 1e-6
    assert np.percentile(err, 99) < 1e-4
    assert (err > 1e-3).mean() < 1e-3  # only cell-corner ties may differ


@pytest.mark.parametrize("which", [0, 1, 2])
def test_marching_numba_kernel_matches_the_torch_march(which):
    """The compiled per-ray march and the torch pool march agree to float32 rounding, including
    rays from obstacles, off the map and along the axes; the same semantics at the map edge."""
    from gbptorch._jit import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("numba not installed")
    grid = _synthetic_maps()[which]
    for unknown in (False, True):
        march = make_caster("marching", grid, 10.0, unknown_is_occupied=unknown)
        g = torch.Generator().manual_seed(which)
        h, w = grid.shape
        n = 30000
        x = (torch.rand(n, generator=g) * 1.2 - 0.1) * w * grid.resolution
        y = (torch.rand(n, generator=g) * 1.2 - 0.1) * h * grid.resolution
        th = torch.rand(n, generator=g) * 2 * math.pi
        th[:400] = torch.arange(400).remainder(4) * (math.pi / 2)  # axis-parallel rays
        fast, ref = march.cast_rays(x, y, th), march.cast_rays_torch(x, y, th)
        d = (fast - ref).abs()
        assert fast.dtype == torch.float32 and float(d.median()) < 1e-6
        assert float((d > 1e-3).float().mean()) < 1e-3  # only cell-corner ties may differ


def _lut_test_map() -> OccupancyGrid:
    return office(resolution=0.1, seed=0)


def test_lut_matches_exact_within_discretisation():
    grid = _lut_test_map()
    exact = ExactCaster(grid, 10.0)
    lut = make_caster("lut", grid, 10.0)  # 108 bins, nearest cell centre and bin
    err = _errors(lut, exact, grid, 20000, seed=5)
    # measured on office(resolution=0.1): median 3.4 cm, p90 12 cm, p99 2.3 m (rays that graze an
    # obstacle edge from a cell centre and not from the true start, or vice versa); at 5 cm the
    # median is 1.9 cm. Maps full of one-cell posts (cluttered()) have a heavier tail: p90 ~2 m.
    assert np.median(err) < 0.05
    assert np.percentile(err, 90) < 0.25
    assert np.percentile(err, 99) < 4.0
    # the offset correction halves the typical error (office at 5 cm: 1.9 -> 1.0 cm)
    corr = make_caster("lut", grid, 10.0, offset_correction=True)
    err_c = _errors(corr, exact, grid, 20000, seed=5)
    assert np.median(err_c) < 0.7 * np.median(err)


def test_lut_special_cells_and_pose_beam_path():
    grid = room_grid()
    lut = make_caster("lut", grid, 10.0, theta_bins=180)
    exact = ExactCaster(grid, 10.0)
    # inside a wall -> 0, off the map -> exact fallback, a ray along a bin centre from a cell
    # centre -> exact up to the 0.3 mm quantisation
    r = lut.cast_rays(torch.tensor([0.05, -1.0, -1.0, 3.05]), torch.tensor([2.0, 2.05, 2.0, 2.05]),
                      torch.tensor([0.0, 0.0, math.pi, 0.0]))
    np.testing.assert_allclose(r.numpy(), [0.0, 1.0, 10.0, 2.85], atol=1e-3)
    # the poses x beams fast path equals the generic per-ray path
    gen = torch.Generator().manual_seed(0)
    poses = grid.sample_free_poses(300, generator=gen)
    poses = torch.cat([poses, torch.tensor([[-0.5, 2.0, 0.0], [3.0, 2.0, 7.0]])])  # off-map, unwrapped
    angles = torch.linspace(-math.pi, math.pi, 37)
    fast = lut.cast(poses, angles)
    generic = RayCaster.cast(lut, poses, angles)
    assert (fast - generic).abs().max() < 1e-4
    np.testing.assert_allclose(fast[-2].numpy(), exact.cast(poses[-2:-1], angles)[0].numpy(), atol=1e-4)
    for kw in ({"interpolate": True}, {"offset_correction": True}):
        c = make_caster("lut", grid, 10.0, theta_bins=180, **kw)
        assert (c.cast(poses, angles) - RayCaster.cast(c, poses, angles)).abs().max() < 1e-3


def test_lut_disk_cache(tmp_path):
    grid = room_grid()
    a = make_caster("lut", grid, 6.0, theta_bins=36, cache_dir=tmp_path)
    assert not a.from_cache and len(list(tmp_path.glob("lut_*.pt"))) == 1
    b = make_caster("lut", grid, 6.0, theta_bins=36, cache_dir=tmp_path)
    assert b.from_cache and torch.equal(a._table_cpu, b._table_cpu)
    c = make_caster("lut", grid, 6.0, theta_bins=72, cache_dir=tmp_path)  # other parameters: new key
    assert not c.from_cache and len(list(tmp_path.glob("lut_*.pt"))) == 2


@needs_ref
@pytest.mark.parametrize("prefix", ["", "willow_"])
def test_marching_matches_reference_on_real_maps(prefix):
    """Measured (px): Stata median 5e-6, p99 2.6e-4, max 7.8e-4; Willow p99 1.4e-4, max 5.1e-4."""
    grid, x, y, th, ref, range_max = load_reference(prefix)
    r = make_caster("marching", grid, range_max).cast_rays(x, y, th).double().numpy()
    err_px = np.abs(r - ref) / grid.resolution
    assert np.median(err_px) < 1e-4
    assert np.percentile(err_px, 99) < 1e-3
    assert err_px.max() < 2e-3


@needs_ref
@pytest.mark.slow
@pytest.mark.parametrize("prefix", ["", "willow_"])
def test_lut_on_real_maps(prefix):
    """108-bin LUT vs the reference traversal, and vs range_libc's 108-bin giant lookup table on
    the same rays (the npz's ``ranges_glt108``). Measured (px): Stata median 0.43, p75 1.1, p90 3.4
    (range_libc GLT108: 0.71, -, 3.5); Willow median 0.47, p75 2.0, p90 36 (GLT108: 0.94, -, 55).
    The npz occupancy has no unknown cells, so every non-obstacle cell gets a row (Stata: 490 MB,
    ~50 s build on one thread)."""
    grid, x, y, th, ref, range_max = load_reference(prefix)
    lut = make_caster("lut", grid, range_max)
    err_px = np.abs(lut.cast_rays(x, y, th).double().numpy() - ref) / grid.resolution
    glt = np.load(REF)[prefix + "ranges_glt108"].astype(np.float64)
    err_glt = np.abs(np.minimum(glt, range_max / grid.resolution) - ref / grid.resolution)
    assert np.median(err_px) < 1.0
    assert np.percentile(err_px, 75) < 3.0
    assert np.median(err_px) < np.median(err_glt)
    assert np.percentile(err_px, 90) <= 1.05 * np.percentile(err_glt, 90)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", NAMES)
def test_cuda_matches_cpu(name):
    grid = _synthetic_maps()[0]
    c = make_caster(name, grid, 10.0, **CASTER_KW[name])
    x, y, th = random_rays(grid, 20000, seed=7)
    r_cpu = c.cast_rays(x, y, th)
    r_gpu = c.cast_rays(x.cuda(), y.cuda(), th.cuda())
    assert r_gpu.device.type == "cuda"
    diff = (r_gpu.cpu() - r_cpu).abs()
    # float32 sin/cos differ in the last bit between devices: rare bin/tie flips for the LUT
    assert (diff > 1e-3).float().mean() < (2e-3 if name == "lut" else 1e-3)
    poses = grid.sample_free_poses(100, generator=torch.Generator().manual_seed(1))
    angles = torch.linspace(-1.5, 1.5, 31)
    assert ((c.cast(poses.cuda(), angles.cuda()).cpu() - c.cast(poses, angles)).abs() > 1e-3).float().mean() < 2e-3


@pytest.mark.parametrize("name", NAMES)
def test_unknown_is_occupied_stops_rays_at_the_map_edge(name):
    """With ``unknown_is_occupied`` off-map space counts as unknown (AMCL): a ray that leaves the
    map stops at the edge and one that starts off the map returns 0; by default it returns
    range_max in both cases."""
    h, w, res = 40, 60, 0.1  # 6 m x 4 m, no obstacles
    grid = OccupancyGrid.from_occupancy(torch.zeros(h, w, dtype=torch.bool), res)
    # cell centres and headings on the 72-bin grid: the lookup table is exact there
    x = torch.tensor([1.05, 5.55, 3.05, 3.05, -1.0, 3.0])
    y = torch.tensor([2.05, 2.05, 0.55, 3.45, 2.0, 5.0])
    th = torch.tensor([0.0, math.pi, -math.pi / 2, math.pi / 4, 0.0, 0.0])
    edge = [4.95, 5.55, 0.55, 0.55 * math.sqrt(2.0), 0.0, 0.0]
    tol = ROOM_TOL.get(name, 5e-4) + 1e-5
    free = make_caster(name, grid, 8.0, **CASTER_KW[name])
    np.testing.assert_allclose(free.cast_rays(x, y, th).numpy(), [8.0] * 6, atol=tol)
    stop = make_caster(name, grid, 8.0, unknown_is_occupied=True, **CASTER_KW[name])
    np.testing.assert_allclose(stop.cast_rays(x, y, th).numpy(), edge, atol=tol)
    # the poses x beams path: sensor at (1.05, 2.05, 0) looking forward / back / left
    poses = torch.tensor([[1.05, 2.05, 0.0]])
    np.testing.assert_allclose(stop.cast(poses, torch.tensor([0.0, math.pi, math.pi / 2])).numpy(),
                               [[4.95, 1.05, 1.95]], atol=tol)
    # short max range: range_max wins over the edge
    short = make_caster(name, grid, 0.5, unknown_is_occupied=True, **CASTER_KW[name])
    np.testing.assert_allclose(short.cast_rays(x[:2], y[:2], th[:2]).numpy(), [0.5, 0.5], atol=tol)
