"""A reusable test suite for :class:`gbptorch.models.MeasurementModel` implementations.

Like GPyTorch's ``gpytorch/test/`` bases, the checks every measurement model must pass live in
the package, and each model's test module inherits them::

    class TestMyModel(BaseMeasurementModelTestCase):
        def create_model(self, grid, dtype, device):
            return MyModel(grid, ...).to(device)

:class:`BaseMeasurementModelTestCase` is a pytest-style class (plain ``assert``; parametrised
over ``float32``/``float64``; collected only through a ``Test*`` subclass). Hooks:

- :meth:`create_model` (abstract): the model under test, on ``device``.
- :meth:`create_grid`: the map (default :func:`small_test_grid`, a 4 m x 3 m room with a door
  and two obstacles, 0.05 m cells).
- :meth:`true_pose`: the pose the default scan is simulated from.
- :meth:`create_scan`: one observation made at a pose (default: a :class:`LaserScan` of
  ``num_beams`` beams ray cast with :class:`BruteForceCaster` plus Gaussian noise).
- :meth:`create_poses`: ``n`` test poses ``(n, 3)`` around the true pose.
- For non-LaserScan observations (landmarks) override :meth:`stack_observations`,
  :meth:`select_beams` and :meth:`set_beams`, and set ``rep117 = False`` to skip the
  LaserScan-only REP-117 checks (+Inf / range_min / range_max clamping).

Class attributes tune the suite: ``peaks_at_true_pose`` (default True: the true pose scores
higher than every perturbed pose), ``supports_per_pose_scans``, ``rtol32``/``atol32`` (float32
tolerances, per pose value) and ``rtol64``/``atol64``.
"""

from __future__ import annotations

import contextlib
import copy
import math
from typing import Any, Optional, Sequence

import pytest
import torch
from torch import Tensor

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast.base import RayCaster
from gbptorch.scans import LaserScan, beam_angles

__all__ = [
    "BaseMeasurementModelTestCase",
    "BruteForceCaster",
    "small_test_grid",
    "simulate_scan",
    "DTYPES",
    "cuda_available",
    "torch_threads",
]

DTYPES = (torch.float32, torch.float64)


def cuda_available() -> bool:
    return torch.cuda.is_available()


@contextlib.contextmanager
def torch_threads(n: int):
    """Temporarily run torch's CPU kernels on ``n`` threads (restored afterwards). Iterative
    tests made of many medium-sized ops (EM) run far faster on one thread on a loaded machine,
    where every parallel op waits for its slowest thread."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def small_test_grid(resolution: float = 0.05) -> OccupancyGrid:
    """A 4 m x 3 m room (80 x 60 cells at 0.05 m): one-cell walls, a 0.6 m door gap in the
    right wall (rays through it leave the map: max-range readings), a 0.5 m x 0.4 m box and an
    L-shaped obstacle (so the pose is identifiable). Origin ``(-0.5, -0.3, 0)``."""
    h, w = int(round(3.0 / resolution)), int(round(4.0 / resolution))
    occ = torch.zeros(h, w, dtype=torch.bool)
    occ[0, :] = occ[-1, :] = True
    occ[:, 0] = occ[:, -1] = True
    c = lambda m: int(round(m / resolution))  # noqa: E731
    occ[c(1.2):c(1.8), -1] = False  # door in the right wall
    occ[c(0.6):c(1.0), c(2.6):c(3.1)] = True  # box
    occ[c(2.0):c(2.1), c(0.5):c(1.5)] = True  # L: horizontal bar
    occ[c(1.5):c(2.1), c(0.5):c(0.6)] = True  # L: vertical bar
    return OccupancyGrid.from_occupancy(occ, resolution, origin=(-0.5, -0.3, 0.0), name="test_room")


class BruteForceCaster(RayCaster):
    """An exact, slow reference caster for tests: every ray against every obstacle cell's box
    (slab test), chunked over rays. Semantics as :class:`RayCaster`: range to the first
    obstacle cell boundary, 0 for a ray starting inside one, ``range_max`` without a hit."""

    def __init__(self, grid: OccupancyGrid, range_max: float, unknown_is_occupied: bool = False,
                 chunk: int = 1 << 21) -> None:
        super().__init__(grid, range_max, unknown_is_occupied)
        rows, cols = torch.nonzero(self.obstacle_mask().cpu(), as_tuple=True)
        r = grid.resolution
        self._lo = torch.stack([cols * r, rows * r], dim=-1).to(torch.float64)  # (C, 2)
        self._hi = self._lo + r
        self._chunk = chunk

    def settings(self) -> dict:
        return dict(chunk=self._chunk)

    def cast_rays(self, x: Tensor, y: Tensor, theta: Tensor) -> Tensor:
        n = x.shape[0]
        out = torch.full((n,), self.range_max, dtype=torch.float64)
        if self._lo.shape[0] == 0 or n == 0:
            return out.to(device=x.device, dtype=x.dtype)
        ox, oy = x.detach().cpu().double(), y.detach().cpu().double()
        th = theta.detach().cpu().double()
        dx, dy = torch.cos(th), torch.sin(th)
        inv_x = torch.where(dx.abs() > 1e-300, 1.0 / dx, torch.full_like(dx, 1e300))
        inv_y = torch.where(dy.abs() > 1e-300, 1.0 / dy, torch.full_like(dy, 1e300))
        c = self._lo.shape[0]
        step = max(1, self._chunk // c)
        for s in range(0, n, step):
            sl = slice(s, s + step)
            t1x = (self._lo[None, :, 0] - ox[sl, None]) * inv_x[sl, None]
            t2x = (self._hi[None, :, 0] - ox[sl, None]) * inv_x[sl, None]
            t1y = (self._lo[None, :, 1] - oy[sl, None]) * inv_y[sl, None]
            t2y = (self._hi[None, :, 1] - oy[sl, None]) * inv_y[sl, None]
            t_in = torch.maximum(torch.minimum(t1x, t2x), torch.minimum(t1y, t2y))
            t_out = torch.minimum(torch.maximum(t1x, t2x), torch.maximum(t1y, t2y))
            hit = (t_in <= t_out) & (t_out >= 0)
            t = torch.where(hit, t_in.clamp(min=0.0), torch.full_like(t_in, math.inf))
            out[sl] = t.min(dim=1).values.clamp(max=self.range_max)
        return out.to(device=x.device, dtype=x.dtype)


def simulate_scan(
    caster: RayCaster,
    poses: Tensor,
    angles: Tensor,
    sigma: float = 0.02,
    generator: Optional[torch.Generator] = None,
    range_min: float = 0.0,
    range_max: Optional[float] = None,
) -> LaserScan:
    """Test scans: ray cast ``poses (3,) or (P, 3)`` (world sensor poses) at ``angles (B,)``,
    add ``N(0, sigma^2)`` noise; rays without a hit become ``+Inf`` (REP 117). Returns a
    :class:`LaserScan` with ranges ``(B,)`` or ``(P, B)`` in the poses' dtype."""
    range_max = caster.range_max if range_max is None else range_max
    single = poses.dim() == 1
    p = poses[None] if single else poses
    z = caster.cast(p, angles.to(p))
    noise = torch.randn(z.shape, generator=generator, dtype=torch.float64).to(z)
    r = torch.where(z >= caster.range_max, torch.full_like(z, math.inf), (z + sigma * noise).clamp(min=0.0))
    return LaserScan(r[0] if single else r, angles.to(p), range_min, range_max)


class BaseMeasurementModelTestCase:
    """Checks every :class:`~gbptorch.models.MeasurementModel` must pass (see module docs)."""

    num_beams: int = 31
    fov: float = 1.5 * math.pi
    range_max: float = 5.0
    range_min: float = 0.02
    noise_sigma: float = 0.02
    num_poses: int = 7
    peaks_at_true_pose: bool = True
    supports_per_pose_scans: bool = True
    rep117: bool = True
    rtol32, atol32 = 1e-4, 1e-2
    rtol64, atol64 = 1e-9, 1e-7

    # ------------------------------------------------------------------ hooks
    def create_model(self, grid: OccupancyGrid, dtype: torch.dtype, device: torch.device):
        """The model under test on ``device`` (parameters may stay float32; inputs carry ``dtype``)."""
        raise NotImplementedError(f"{type(self).__name__} must implement create_model(grid, dtype, device)")

    def create_grid(self) -> OccupancyGrid:
        return small_test_grid()

    def true_pose(self, dtype: torch.dtype = torch.float64, device="cpu") -> Tensor:
        """``(3,)`` world robot pose of the default observation."""
        return torch.tensor([1.1, 1.0, 0.4], dtype=dtype, device=device)

    def create_caster(self, grid: OccupancyGrid) -> RayCaster:
        return BruteForceCaster(grid, self.range_max)

    def create_scan(self, grid: OccupancyGrid, pose: Tensor, dtype: torch.dtype, device,
                    seed: int = 0) -> Any:
        """One observation made at robot pose ``pose (3,)`` (shared by all scored poses)."""
        g = torch.Generator().manual_seed(seed)
        angles = beam_angles(self.num_beams, self.fov, dtype=torch.float64)
        scan = simulate_scan(self.create_caster(grid), pose.double().cpu(), angles, self.noise_sigma, g,
                             self.range_min, self.range_max)
        return scan.to(device=device, dtype=dtype)

    def create_poses(self, grid: OccupancyGrid, n: int, dtype: torch.dtype, device, seed: int = 1) -> Tensor:
        """``(n, 3)`` poses near the true pose (within ~0.3 m, ~0.3 rad), the true pose first."""
        g = torch.Generator().manual_seed(seed)
        t = self.true_pose(torch.float64)
        d = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([0.6, 0.6, 0.6])
        d[0] = 0.0
        return (t + d).to(device=device, dtype=dtype)

    def stack_observations(self, observations: Sequence[Any]) -> Any:
        """Per-pose observation ``(P, ...)`` from ``P`` single observations."""
        s0 = observations[0]
        return LaserScan(torch.stack([o.ranges for o in observations]), s0.angles, s0.range_min, s0.range_max)

    def select_beams(self, obs: Any, index: Tensor) -> Any:
        """The observation restricted to beams/features ``index`` (last dimension)."""
        return obs.select(index)

    def set_beams(self, obs: Any, index: Tensor, value: float) -> Any:
        """A copy of ``obs`` with beams/features ``index`` (last dimension) set to ``value``."""
        r = obs.ranges.clone()
        r[..., index] = value
        return LaserScan(r, obs.angles, obs.range_min, obs.range_max)

    def num_features(self, obs: Any) -> int:
        return int(obs.ranges.shape[-1])

    # ------------------------------------------------------------------ helpers
    def tols(self, dtype: torch.dtype) -> dict:
        if dtype == torch.float64:
            return dict(rtol=self.rtol64, atol=self.atol64)
        return dict(rtol=self.rtol32, atol=self.atol32)

    def _setup(self, dtype, device="cpu"):
        grid = self.create_grid()
        model = self.create_model(grid, dtype, torch.device(device))
        scan = self.create_scan(grid, self.true_pose(), dtype, device)
        poses = self.create_poses(grid, self.num_poses, dtype, device)
        return grid, model, scan, poses

    @staticmethod
    def _ll(model, obs, poses) -> Tensor:
        with torch.no_grad():
            return model.log_likelihood(obs, poses)

    def _bad_index(self, obs) -> Tensor:
        n = self.num_features(obs)
        return torch.arange(1, n, 4)[: max(1, n // 4)]

    # ------------------------------------------------------------------ the checks
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_output_shape_dtype_finite(self, dtype):
        _, model, scan, poses = self._setup(dtype)
        ll = self._ll(model, scan, poses)
        assert ll.shape == (poses.shape[0],)
        assert ll.dtype == dtype
        assert bool(torch.isfinite(ll).all()), ll

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_batched_equals_looped(self, dtype):
        _, model, scan, poses = self._setup(dtype)
        batched = self._ll(model, scan, poses)
        looped = torch.cat([self._ll(model, scan, poses[i:i + 1]) for i in range(poses.shape[0])])
        torch.testing.assert_close(batched, looped, **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_per_pose_scans(self, dtype):
        if not self.supports_per_pose_scans:
            pytest.skip("model does not take per-pose observations")
        grid, model, _, poses = self._setup(dtype)
        obs = [self.create_scan(grid, self.true_pose(), dtype, "cpu", seed=10 + i) for i in range(poses.shape[0])]
        stacked = self.stack_observations(obs)
        batched = self._ll(model, stacked, poses)
        assert batched.shape == (poses.shape[0],)
        looped = torch.cat([self._ll(model, o, poses[i:i + 1]) for i, o in enumerate(obs)])
        torch.testing.assert_close(batched, looped, **self.tols(dtype))
        # a shared observation repeated per pose equals the shared observation
        same = self.stack_observations([obs[0]] * poses.shape[0])
        torch.testing.assert_close(self._ll(model, same, poses), self._ll(model, obs[0], poses), **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_theta_2pi_invariance(self, dtype):
        _, model, scan, poses = self._setup(dtype)
        shifted = poses.clone()
        shifted[:, 2] += 2 * math.pi
        shifted2 = poses.clone()
        shifted2[:, 2] -= 4 * math.pi
        a = self._ll(model, scan, poses)
        torch.testing.assert_close(self._ll(model, scan, shifted), a, **self.tols(dtype))
        torch.testing.assert_close(self._ll(model, scan, shifted2), a, **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_nan_beams_ignored(self, dtype):
        _, model, scan, poses = self._setup(dtype)
        bad = self._bad_index(scan)
        keep = torch.tensor([i for i in range(self.num_features(scan)) if i not in set(bad.tolist())])
        dropped = self._ll(model, self.select_beams(scan, keep), poses)
        nan = self._ll(model, self.set_beams(scan, bad, math.nan), poses)
        torch.testing.assert_close(nan, dropped, **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_neg_inf_and_too_close_beams_ignored(self, dtype):
        if not self.rep117:
            pytest.skip("observation type has no range_min / -Inf semantics")
        _, model, scan, poses = self._setup(dtype)
        bad = self._bad_index(scan)
        keep = torch.tensor([i for i in range(self.num_features(scan)) if i not in set(bad.tolist())])
        dropped = self._ll(model, self.select_beams(scan, keep), poses)
        torch.testing.assert_close(self._ll(model, self.set_beams(scan, bad, -math.inf), poses), dropped,
                                   **self.tols(dtype))
        close = self.set_beams(scan, bad, 0.5 * scan.range_min)
        torch.testing.assert_close(self._ll(model, close, poses), dropped, **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_pos_inf_is_max_range(self, dtype):
        if not self.rep117:
            pytest.skip("observation type has no max-range semantics")
        _, model, scan, poses = self._setup(dtype)
        bad = self._bad_index(scan)
        at_max = self._ll(model, self.set_beams(scan, bad, scan.range_max), poses)
        inf = self._ll(model, self.set_beams(scan, bad, math.inf), poses)
        beyond = self._ll(model, self.set_beams(scan, bad, 3.0 * scan.range_max), poses)
        assert bool(torch.isfinite(inf).all())
        torch.testing.assert_close(inf, at_max, **self.tols(dtype))
        torch.testing.assert_close(beyond, at_max, **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_all_beams_invalid_constant(self, dtype):
        _, model, scan, poses = self._setup(dtype)
        allbad = self.set_beams(scan, torch.arange(self.num_features(scan)), math.nan)
        ll = self._ll(model, allbad, poses)
        assert ll.shape == (poses.shape[0],)
        assert bool(torch.isfinite(ll).all())
        torch.testing.assert_close(ll, ll[:1].expand_as(ll), **self.tols(dtype))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_off_map_poses_finite(self, dtype):
        grid, model, scan, _ = self._setup(dtype)
        xmin, xmax, ymin, ymax = grid.world_bounds()
        poses = torch.tensor([[xmin - 3.0, ymin - 2.0, 0.3], [xmax + 10.0, 0.5 * (ymin + ymax), -2.0],
                              [xmax + 1e3, ymax + 1e3, 3.1], [xmin + 0.01, ymin + 0.01, 1.0],
                              [0.5 * (xmin + xmax), ymax - 0.001, -math.pi]], dtype=dtype)
        ll = self._ll(model, scan, poses)
        assert ll.shape == (5,)
        assert bool(torch.isfinite(ll).all()), ll

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_peaks_at_true_pose(self, dtype):
        if not self.peaks_at_true_pose:
            pytest.skip("model is pose-independent")
        grid, model, scan, _ = self._setup(dtype)
        t = self.true_pose(dtype)
        offsets = torch.tensor([[0.15, 0, 0], [-0.15, 0, 0], [0, 0.15, 0], [0, -0.15, 0], [0, 0, 0.15],
                                [0, 0, -0.15], [0.3, 0.3, 0.3], [-0.3, 0.2, -0.2]], dtype=dtype)
        poses = torch.cat([t[None], t[None] + offsets])
        ll = self._ll(model, scan, poses)
        assert int(torch.argmax(ll)) == 0, ll

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_region_log_likelihood(self, dtype):
        grid, model, scan, poses = self._setup(dtype)
        g = torch.Generator().manual_seed(3)
        with torch.no_grad():
            r = model.region_log_likelihood(scan, poses, extent=torch.tensor([0.1, 0.1, 0.05]), samples=8,
                                            generator=g)
            assert r.shape == (poses.shape[0],) and r.dtype == dtype
            assert bool(torch.isfinite(r).all())
            rg = model.region_log_likelihood(scan, poses, extent=0.05, samples=4, region="gaussian")
            assert rg.shape == (poses.shape[0],) and bool(torch.isfinite(rg).all())
            # a zero-size region is the point model
            r0 = model.region_log_likelihood(scan, poses, extent=torch.zeros(3), samples=2)
            torch.testing.assert_close(r0, self._ll(model, scan, poses), **self.tols(dtype))
            if self.supports_per_pose_scans:
                obs = [self.create_scan(grid, self.true_pose(), dtype, "cpu", seed=20 + i)
                       for i in range(poses.shape[0])]
                rp = model.region_log_likelihood(self.stack_observations(obs), poses, extent=torch.zeros(3),
                                                 samples=3)
                looped = torch.cat([self._ll(model, o, poses[i:i + 1]) for i, o in enumerate(obs)])
                torch.testing.assert_close(rp, looped, **self.tols(dtype))

    def test_state_dict_round_trip(self):
        grid, model, scan, poses = self._setup(torch.float32)
        other = self.create_model(grid, torch.float32, torch.device("cpu"))
        other.load_state_dict(copy.deepcopy(model.state_dict()))
        torch.testing.assert_close(self._ll(other, scan, poses), self._ll(model, scan, poses))
        moved = model.to("cpu")
        torch.testing.assert_close(self._ll(moved, scan, poses), self._ll(model, scan, poses))

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_cuda_matches_cpu(self, dtype):
        grid, model, scan, poses = self._setup(dtype)
        cpu = self._ll(model, scan, poses)
        dev = torch.device("cuda")
        model_cuda = self.create_model(grid, dtype, dev)
        model_cuda.load_state_dict(model.state_dict())
        scan_cuda = self.create_scan(grid, self.true_pose(), dtype, dev)
        out = self._ll(model_cuda, scan_cuda, poses.to(dev))
        assert out.device.type == "cuda"
        torch.testing.assert_close(out.cpu(), cpu, **self.tols(dtype))
        moved = copy.deepcopy(model).to(dev)
        torch.testing.assert_close(self._ll(moved, scan_cuda, poses.to(dev)).cpu(), cpu, **self.tols(dtype))
