"""MomentTable: mean / variance of the cast range under pose noise, by table lookup.

Small maps (60 x 60 cells at 5 cm) so every build takes about a second on one thread.
"""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch._jit import HAVE_NUMBA
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast import ExactCaster, MarchingCaster, MomentTable

SIGMA = (0.05, 0.05, 0.02)
MAX_RANGE = 4.0


def room(origin=(0.0, 0.0, 0.0), unknown: bool = False) -> OccupancyGrid:
    """3 m x 3 m: outer walls, a one-cell post, a box and a thin wall with a door."""
    occ = torch.zeros(60, 60, dtype=torch.bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[30, 30] = True                     # post
    occ[10:18, 40:50] = True               # box
    occ[40, 5:35] = True                   # thin wall ...
    occ[40, 20:24] = False                 # ... with a door
    unk = None
    if unknown:
        unk = torch.zeros(60, 60, dtype=torch.bool)
        unk[45:58, 40:58] = True           # an unexplored corner
    return OccupancyGrid.from_occupancy(occ, 0.05, origin=origin, unknown=unk, name="room")


def mc_moments(grid, poses, angles, sigma, samples, seed=0):
    """Reference: ``samples`` exact casts per pose at pose + N(0, diag(sigma^2)) (world frame)."""
    caster = ExactCaster(grid, MAX_RANGE)
    gen = torch.Generator().manual_seed(seed)
    e = torch.randn(samples, 3, generator=gen, dtype=torch.float64) * torch.tensor(sigma, dtype=torch.float64)
    means, varis = [], []
    for i in range(poses.shape[0]):
        r = caster.cast(poses[i].to(torch.float64)[None] + e, angles.to(torch.float64)).to(torch.float64)
        r = r.clamp(max=MAX_RANGE)
        means.append(r.mean(0))
        varis.append(r.var(0))
    return torch.stack(means), torch.stack(varis)


@pytest.fixture(scope="module")
def grid():
    return room()


@pytest.fixture(scope="module")
def table(grid):
    return MomentTable(grid, MAX_RANGE, SIGMA, theta_bins=360)


@pytest.fixture(scope="module")
def free_poses(grid):
    # 20 poses x 21 beams: the Monte Carlo reference below (1024 exact casts per pose) is most of
    # this module's time, and 420 beams pin the medians and 90th percentiles checked below
    return grid.sample_free_poses(20, generator=torch.Generator().manual_seed(3), dtype=torch.float64)


ANGLES = torch.linspace(-math.pi / 2, math.pi / 2, 21, dtype=torch.float64)


@pytest.fixture(scope="module")
def reference(grid, free_poses):
    return mc_moments(grid, free_poses, ANGLES, SIGMA, 1024)


# ---------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("interpolate", [True, False])
def test_matches_monte_carlo(table, free_poses, reference, interpolate):
    table.interpolate = interpolate
    try:
        mean, var = table.moments(free_poses, ANGLES)
    finally:
        table.interpolate = True
    ref_mean, ref_var = reference
    # the spread is worth modelling here: median reference std ~7 cm, so mm tolerances mean something
    assert float(ref_var.sqrt().median()) > 0.05
    err_mean = (mean - ref_mean).abs()
    err_std = (var.sqrt() - ref_var.sqrt()).abs()
    err_logvar = (torch.log(var + 1e-4) - torch.log(ref_var + 1e-4)).abs()
    # measured (1024-sample reference, standard error of the mean ~3 mm): trilinear median
    # 0.4 mm / p90 2.1 cm for the mean, 1.5 mm / 3.6 cm for the std; nearest 1.6 cm / 7.0 cm
    # and 1.5 mm / 6.0 cm (40 poses: 0.9 mm / 2.9 cm, 2.1 mm / 4.5 cm; 1.7 cm / 6.4 cm, 2.5 mm / 6.9 cm)
    if interpolate:
        assert float(err_mean.median()) < 0.005
        assert float(torch.quantile(err_mean, 0.9)) < 0.06
        assert float(err_std.median()) < 0.006
        assert float(torch.quantile(err_std, 0.9)) < 0.08
    else:
        assert float(err_mean.median()) < 0.03
        assert float(err_std.median()) < 0.006
    assert float(err_logvar.median()) < 0.1


def test_sigma_zero_is_the_plain_cast(grid):
    mt = MomentTable(grid, MAX_RANGE, (0.0, 0.0, 0.0), theta_bins=90, interpolate=False)
    poses = grid.sample_free_poses(50, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    mean, var = mt.moments(poses, ANGLES)
    assert torch.all(var == 0)
    # the cast from the centre of the pose's cell at the heading of the nearest bin
    g = grid.world_to_grid(poses)
    res = grid.resolution
    cx = (torch.floor(g[:, 0] / res) + 0.5) * res
    cy = (torch.floor(g[:, 1] / res) + 0.5) * res
    bins = torch.floor((g[:, 2:3] + ANGLES[None]) * (90 / (2 * math.pi)) + 0.5)
    heading = (torch.remainder(bins, 90) * (2 * math.pi / 90)).float()
    exact = ExactCaster(grid, MAX_RANGE).cast_rays(cx[:, None].expand_as(heading).float(),
                                                   cy[:, None].expand_as(heading).float(), heading)
    assert torch.allclose(mean, exact.to(torch.float64), atol=mt.scale, rtol=0)
    # the trilinear lookup is exact at cell centres and bin headings
    mt.interpolate = True
    centres = grid.grid_to_world(torch.stack([cx, cy, torch.zeros_like(cx)], 1))
    m2, v2 = mt.moments(centres, torch.arange(90, dtype=torch.float64) * (2 * math.pi / 90))
    ref = MarchingCaster(grid, MAX_RANGE).cast(centres, torch.arange(90, dtype=torch.float64) * (2 * math.pi / 90))
    assert torch.allclose(m2, ref.to(torch.float64), atol=mt.scale, rtol=0)
    assert torch.all(v2 == 0)


def test_pose_inside_a_wall_sees_its_neighbourhood(grid):
    """A sensor inside the one-cell post: the samples around it mostly land in free space."""
    mt = MomentTable(grid, MAX_RANGE, SIGMA, theta_bins=120)
    post = grid.cell_to_world(torch.tensor([30]), torch.tensor([30]))
    pose = torch.cat([post, torch.zeros(1, 1, dtype=torch.float64)], 1)
    assert int(mt.cell_row[30, 30]) > 0
    mean, var = mt.moments(pose, ANGLES)
    ref_mean, ref_var = mc_moments(grid, pose, ANGLES, SIGMA, 2048)
    assert float(mean.min()) > 0.1
    # 0.15 m: the lattice casts from cell centres at exact bin headings, whose rays meet the post's
    # corners at ties that float32 and float64 marching break differently (0.4 % of entries)
    assert float((mean - ref_mean).abs().max()) < 0.15
    assert float((var.sqrt() - ref_var.sqrt()).abs().max()) < 0.15
    # an obstacle cell with only obstacles in its blur halo is row 0 (zeros, exact)
    occ = torch.zeros(30, 30, dtype=torch.bool)
    occ[10:20, 10:20] = True
    mt2 = MomentTable(OccupancyGrid.from_occupancy(occ, 0.05), MAX_RANGE, SIGMA, theta_bins=8)
    assert int(mt2.cell_row[15, 15]) == 0 and int(mt2.cell_row[10, 10]) > 0
    deep = torch.tensor([[0.775, 0.775, 0.3]], dtype=torch.float64)
    m, v = mt2.moments(deep, ANGLES)
    assert torch.all(m == 0) and torch.all(v == 0)


def test_rotated_map_gives_the_same_moments():
    plain = room()
    rotated = room(origin=(1.0, -2.0, 0.7))
    a = MomentTable(plain, MAX_RANGE, SIGMA, theta_bins=72)
    b = MomentTable(rotated, MAX_RANGE, SIGMA, theta_bins=72)
    assert torch.equal(a.table, b.table)
    gpose = plain.sample_free_poses(30, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    wpose = rotated.grid_to_world(gpose)
    ma, va = a.moments(gpose, ANGLES)
    mb, vb = b.moments(wpose, ANGLES)
    assert torch.allclose(ma, mb, atol=1e-6) and torch.allclose(va, vb, atol=1e-6)
    with pytest.raises(ValueError, match="origin yaw"):
        MomentTable(rotated, MAX_RANGE, (0.05, 0.02, 0.02), theta_bins=8)
    MomentTable(plain, MAX_RANGE, (0.05, 0.02, 0.0), theta_bins=8)   # fine without a yaw


# ---------------------------------------------------------------------- cache
def test_cache_round_trip_and_corrupt_file(tmp_path, grid):
    kw = dict(theta_bins=24, cache_dir=tmp_path)
    first = MomentTable(grid, MAX_RANGE, SIGMA, **kw)
    assert not first.from_cache
    files = list(tmp_path.glob("moments_*.pt"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp*"))
    second = MomentTable(grid, MAX_RANGE, SIGMA, **kw)
    assert second.from_cache and second.build_seconds == first.build_seconds
    assert torch.equal(first.table, second.table) and torch.equal(first.cell_row, second.cell_row)
    # another sigma_x is another table
    other = MomentTable(grid, MAX_RANGE, (0.05, 0.05, 0.05), **kw)
    assert not other.from_cache and len(list(tmp_path.glob("moments_*.pt"))) == 2
    files[0].write_bytes(b"not a torch file")
    rebuilt = MomentTable(grid, MAX_RANGE, SIGMA, **kw)
    assert not rebuilt.from_cache and torch.equal(rebuilt.table, first.table)
    assert MomentTable(grid, MAX_RANGE, SIGMA, **kw).from_cache


def test_attributes(table, grid):
    h, w = grid.shape
    assert table.table.shape == (table.num_rows, 360, 2) and table.table.dtype == torch.int16
    assert table.nbytes == table.num_rows * 360 * 4 + (h + 2) * (w + 2) * 4
    assert table.region == "all" and table.cell_row.shape == (h, w)


# ---------------------------------------------------------------------- paths
@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize("mode", ["interpolate", "nearest", "offset"])
def test_numba_equals_torch(mode, monkeypatch):
    grid = room(unknown=True)
    kw = {"interpolate": mode == "interpolate", "offset_correction": mode == "offset"}
    mt = MomentTable(grid, MAX_RANGE, SIGMA, theta_bins=72, region="free", **kw)
    gen = torch.Generator().manual_seed(6)
    # all over the map and a bit beyond: free, unknown (fallback), obstacle and off-map poses
    poses = torch.rand(400, 3, generator=gen, dtype=torch.float64) * torch.tensor([3.4, 3.4, 20.0]) \
        - torch.tensor([0.2, 0.2, 10.0])
    angles = torch.linspace(-3.0, 3.0, 37)
    for dt in (torch.float32, torch.float64):
        threads = torch.get_num_threads()
        m1, v1 = mt.moments(poses.to(dt), angles)
        assert torch.get_num_threads() == threads
        m2, v2 = mt.moments_torch(poses.to(dt), angles)
        assert torch.equal(m1, m2) and torch.equal(v1, v2)
    monkeypatch.setenv("GBPTORCH_NUMBA", "0")
    m3, v3 = mt.moments(poses, angles)            # the torch reference, table and fallback caster
    g = mt.grid.world_to_grid(poses)
    col, row = torch.floor(g[:, 0] / mt.cell_size).long(), torch.floor(g[:, 1] / mt.cell_size).long()
    h, w = mt.lattice_shape
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    covered = torch.zeros_like(inside)
    covered[inside] = mt.cell_row[row[inside], col[inside]] >= 0
    assert 0 < int(covered.sum()) < covered.numel()
    assert torch.equal(m3[covered], m2[covered]) and torch.equal(v3[covered], v2[covered])
    # the fallback's casts: torch and Numba marching agree to float32 rounding
    assert torch.allclose(m3, m2, atol=1e-3, rtol=0) and torch.allclose(v3, v2, atol=1e-3, rtol=0)


def test_fallback_rows_are_sigma_points_and_counted():
    grid = room(unknown=True)
    mt = MomentTable(grid, MAX_RANGE, SIGMA, theta_bins=36, region="free")
    assert mt.region == "free"
    assert int(mt.cell_row[50, 50]) == -1 and int(mt.cell_row[5, 5]) > 0
    unknown_pose = torch.cat([grid.cell_to_world(torch.tensor([50]), torch.tensor([50])),
                              torch.tensor([[0.4]], dtype=torch.float64)], 1)
    off_map = torch.tensor([[-0.5, 1.0, 0.1]], dtype=torch.float64)
    free_pose = torch.tensor([[0.52, 0.61, 0.2]], dtype=torch.float64)
    poses = torch.cat([unknown_pose, free_pose, off_map])
    mean, var = mt.moments(poses, ANGLES)
    assert mt.fallback_poses == 2
    # the fallback: the builder caster at pose +- sqrt(3) sigma_k e_k, weights 1/6
    e = torch.zeros(6, 3, dtype=torch.float64)
    for k in range(3):
        e[2 * k, k], e[2 * k + 1, k] = math.sqrt(3) * SIGMA[k], -math.sqrt(3) * SIGMA[k]
    for i in (0, 2):
        r = MarchingCaster(grid, MAX_RANGE).cast(poses[i][None] + e, ANGLES).to(torch.float64)
        assert torch.allclose(mean[i], r.mean(0)) and torch.allclose(var[i], r.var(0, correction=0))
    m2, v2 = mt.moments(poses, ANGLES)
    assert torch.equal(mean, m2) and torch.equal(var, v2)           # deterministic
    assert mt.fallback_poses == 4
    # region "all" covers the unknown corner
    assert int(MomentTable(grid, MAX_RANGE, SIGMA, theta_bins=8, region="all").cell_row[50, 50]) > 0


def test_dtype_and_device(table, free_poses):
    m64, v64 = table.moments(free_poses, ANGLES)
    assert m64.dtype == v64.dtype == torch.float64 and m64.shape == (20, 21)
    m32, v32 = table.moments(free_poses.float(), ANGLES.float())
    assert m32.dtype == v32.dtype == torch.float32
    assert torch.allclose(m32.double(), m64, atol=1e-3)
    e1, e2 = table.moments(free_poses[:0], ANGLES)
    assert e1.shape == (0, 21) and e2.dtype == torch.float64
    assert torch.all(m64 >= 0) and torch.all(m64 <= MAX_RANGE) and torch.all(v64 >= 0)
    if torch.cuda.is_available():
        mc, vc = table.moments(free_poses.cuda(), ANGLES.cuda())
        assert mc.device.type == "cuda" and mc.dtype == torch.float64
        assert torch.allclose(mc.cpu(), table.moments_torch(free_poses, ANGLES)[0], atol=1e-9)


# ---------------------------------------------------------------------- bad input
def test_bad_input(grid, table):
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="range_max"):
            MomentTable(grid, bad)
    for bad in ((-0.1, 0.05, 0.02), (0.05, float("nan"), 0.02), (0.05, 0.05, float("inf")), (0.05, 0.05), 3.0):
        with pytest.raises(ValueError, match="sigma_x"):
            MomentTable(grid, MAX_RANGE, bad)
    with pytest.raises(ValueError, match="theta_bins"):
        MomentTable(grid, MAX_RANGE, theta_bins=0)
    with pytest.raises(ValueError, match="region"):
        MomentTable(grid, MAX_RANGE, region="known")
    with pytest.raises(ValueError, match="offset_correction"):
        MomentTable(grid, MAX_RANGE, interpolate=True, offset_correction=True)
    with pytest.raises(ValueError, match="supersample"):
        MomentTable(grid, MAX_RANGE, supersample=0)
    p = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="poses"):
        table.moments(torch.zeros(2, 2), ANGLES)
    with pytest.raises(ValueError, match="poses"):
        table.moments(torch.zeros(3), ANGLES)
    with pytest.raises(ValueError, match="angles"):
        table.moments(p, torch.zeros(3, 1))
    with pytest.raises(ValueError, match="finite"):
        table.moments(torch.tensor([[0.5, float("nan"), 0.0]]), ANGLES)
    with pytest.raises(ValueError, match="finite"):
        table.moments(torch.tensor([[0.5, 0.5, float("inf")]]), ANGLES)
    with pytest.raises(ValueError, match="floating"):
        table.moments(torch.zeros(2, 3, dtype=torch.int64), ANGLES)


def test_one_heading_bin_and_no_heading_noise(grid):
    mt = MomentTable(grid, MAX_RANGE, (0.05, 0.05, 0.0), theta_bins=1)
    m, v = mt.moments(torch.tensor([[1.0, 1.0, 0.0]], dtype=torch.float64), torch.tensor([0.0]))
    assert m.shape == (1, 1) and 0 < float(m) <= MAX_RANGE and float(v) >= 0
