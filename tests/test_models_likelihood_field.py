import math

import pytest
import torch

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.models import LikelihoodFieldModel
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import BaseMeasurementModelTestCase, BruteForceCaster, simulate_scan, small_test_grid


class TestLikelihoodFieldBilinear(BaseMeasurementModelTestCase):
    def create_model(self, grid, dtype, device):
        return LikelihoodFieldModel(grid, sigma_hit=0.1, max_dist=1.0).to(device)


class TestLikelihoodFieldNearestClamp(BaseMeasurementModelTestCase):
    def create_model(self, grid, dtype, device):
        return LikelihoodFieldModel(grid, w_hit=0.9, w_rand=0.1, sigma_hit=0.1, interpolation="nearest",
                                    off_map="clamp").to(device)


# ---------------------------------------------------------------------- reference implementation
def _reference(model: LikelihoodFieldModel, scan: LaserScan, poses: torch.Tensor) -> torch.Tensor:
    """Slow per-beam reference in float64: Python loops over poses and beams."""
    grid = model.grid
    field = grid.distance_field.double().clamp(max=model.max_dist)
    h, w = field.shape
    res = grid.resolution
    range_max = scan.range_max
    sigma, w_hit, w_rand = float(model.sigma_hit), float(model.w_hit), float(model.w_rand)

    def value(row, col):  # padded-field semantics
        if 0 <= row < h and 0 <= col < w:
            return float(field[row, col])
        if model.off_map == "clamp":
            return float(field[min(max(row, 0), h - 1), min(max(col, 0), w - 1)])
        return model.max_dist

    out = []
    ranges = scan.ranges.double()
    for i in range(poses.shape[0]):
        x, y, th = [float(v) for v in poses[i]]
        r_i = ranges if ranges.dim() == 1 else ranges[i]
        total = 0.0
        for b in range(scan.num_beams):
            z = float(r_i[b])
            if math.isnan(z) or z < scan.range_min or z >= scan.range_max:
                continue
            a = th + float(scan.angles[b])
            ex, ey = x + z * math.cos(a), y + z * math.sin(a)
            g = grid.world_to_grid_points(torch.tensor([ex, ey], dtype=torch.float64))
            gx, gy = float(g[0]) / res, float(g[1]) / res
            if model.interpolation == "nearest":
                d = value(math.floor(gy), math.floor(gx))
            else:
                u, v = gx - 0.5, gy - 0.5
                # clamp far away points like the padded table (2 cells) — values there are constant
                u, v = min(max(u, -2.0), w + 1.0), min(max(v, -2.0), h + 1.0)
                c0, r0 = math.floor(u), math.floor(v)
                fu, fv = u - c0, v - r0
                d = ((1 - fu) * (1 - fv) * value(r0, c0) + fu * (1 - fv) * value(r0, c0 + 1)
                     + (1 - fu) * fv * value(r0 + 1, c0) + fu * fv * value(r0 + 1, c0 + 1))
            p = w_hit * math.exp(-0.5 * d * d / sigma ** 2) / (math.sqrt(2 * math.pi) * sigma) + w_rand / range_max
            total += math.log(p)
        out.append(total)
    return torch.tensor(out, dtype=torch.float64)


@pytest.mark.parametrize("interpolation", ["bilinear", "nearest"])
@pytest.mark.parametrize("off_map", ["max_dist", "clamp"])
def test_matches_reference(interpolation, off_map):
    grid = OccupancyGrid(small_test_grid().states, 0.05, origin=(0.3, -0.2, 0.7))  # rotated origin
    model = LikelihoodFieldModel(grid, sigma_hit=0.15, max_dist=0.8, interpolation=interpolation, off_map=off_map)
    caster = BruteForceCaster(grid, 4.0)
    g = torch.Generator().manual_seed(0)
    true = grid.grid_to_world(torch.tensor([[1.1, 1.0, 0.4]], dtype=torch.float64))[0]
    angles = beam_angles(21, 1.5 * math.pi, dtype=torch.float64)
    scan = simulate_scan(caster, true, angles, 0.03, g, 0.02, 4.0)
    r = scan.ranges.clone()
    r[3] = math.nan
    r[5] = 9.0  # beyond max: skipped
    scan = LaserScan(r, angles, 0.02, 4.0)
    poses = true + (torch.rand(6, 3, generator=g, dtype=torch.float64) - 0.5) * 0.8
    poses = torch.cat([poses, torch.tensor([[-5.0, 7.0, 1.0], [9.0, 0.1, -2.0]], dtype=torch.float64)])
    ref = _reference(model, scan, poses)
    torch.testing.assert_close(model.log_likelihood(scan, poses), ref, rtol=1e-9, atol=1e-8)
    got32 = model.log_likelihood(scan.to(dtype=torch.float32), poses.float())
    torch.testing.assert_close(got32.double(), ref, rtol=1e-4, atol=2e-3)
    # per-pose scans
    per = LaserScan(r[None].expand(poses.shape[0], -1).clone(), angles, 0.02, 4.0)
    torch.testing.assert_close(model.log_likelihood(per, poses), ref, rtol=1e-9, atol=1e-8)


def test_likelihood_grid_peaks_at_true_pose():
    grid = small_test_grid()
    model = LikelihoodFieldModel(grid, sigma_hit=0.1)
    caster = BruteForceCaster(grid, 5.0)
    true = torch.tensor([2.0, 1.6, -0.8], dtype=torch.float64)
    scan = simulate_scan(caster, true, beam_angles(61, 1.5 * math.pi, dtype=torch.float64), 0.01,
                         torch.Generator().manual_seed(5), 0.02, 5.0)
    d = torch.linspace(-0.3, 0.3, 13, dtype=torch.float64)
    dt = torch.linspace(-0.3, 0.3, 13, dtype=torch.float64)
    gx, gy, gt = torch.meshgrid(d, d, dt, indexing="ij")
    poses = true + torch.stack([gx, gy, gt], -1).reshape(-1, 3)
    ll = model.log_likelihood(scan, poses)
    best = poses[int(torch.argmax(ll))]
    assert torch.allclose(best, true, atol=0.051), best


def test_off_map_end_points_get_max_dist_or_border():
    occ = torch.zeros(10, 10, dtype=torch.bool)
    occ[5, 5] = True
    grid = OccupancyGrid.from_occupancy(occ, 0.1)
    scan = LaserScan(torch.tensor([3.0]), torch.tensor([0.0]), 0.0, 10.0)
    pose = torch.tensor([[0.55, 0.25, 0.0]])  # end point at x = 3.55, far off the right edge
    m1 = LikelihoodFieldModel(grid, w_hit=1.0, w_rand=0.0, sigma_hit=1.0, max_dist=0.3)
    expect = -0.5 * 0.3 ** 2 - 0.5 * math.log(2 * math.pi)
    torch.testing.assert_close(m1.log_likelihood(scan, pose), torch.tensor([expect]))
    m2 = LikelihoodFieldModel(grid, w_hit=1.0, w_rand=0.0, sigma_hit=1.0, max_dist=5.0, off_map="clamp")
    d = float(grid.distance_field[2, 9])  # border cell of the end point's row
    torch.testing.assert_close(m2.log_likelihood(scan, pose), torch.tensor([-0.5 * d * d - 0.5 * math.log(2 * math.pi)]))


def test_bad_arguments():
    grid = small_test_grid()
    with pytest.raises(ValueError):
        LikelihoodFieldModel(grid, sigma_hit=0.0)
    with pytest.raises(ValueError):
        LikelihoodFieldModel(grid, interpolation="cubic")
    with pytest.raises(ValueError):
        LikelihoodFieldModel(grid, off_map="wrap")
    model = LikelihoodFieldModel(grid)
    with pytest.raises(ValueError):
        model.log_likelihood(LaserScan(torch.ones(3, 5), torch.linspace(0, 1, 5)), torch.zeros(2, 3))


def test_chunked_evaluation_matches_single_chunk():
    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    true = torch.tensor([1.1, 1.0, 0.4], dtype=torch.float64)
    angles = beam_angles(31, 1.5 * math.pi, dtype=torch.float64)
    poses = true + (torch.rand(23, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 0.5) * 0.4
    shared = simulate_scan(caster, true, angles, 0.02, torch.Generator().manual_seed(1), 0.02, 5.0)
    per = simulate_scan(caster, poses, angles, 0.02, torch.Generator().manual_seed(2), 0.02, 5.0)
    for interpolation in ("bilinear", "nearest"):
        big = LikelihoodFieldModel(grid, sigma_hit=0.1, interpolation=interpolation)
        small = LikelihoodFieldModel(grid, sigma_hit=0.1, interpolation=interpolation, chunk_beams=3 * 31)
        for scan in (shared, per):
            torch.testing.assert_close(small.log_likelihood(scan, poses), big.log_likelihood(scan, poses))
