"""The lookup-table caster's Numba fast path equals its torch reference bit for bit.

``LookupTableCaster.cast`` / ``cast_rays`` run a fused Numba kernel for CPU tensors without
gradients and the eager-torch reference otherwise (CUDA, gradients, no Numba,
``GBPTORCH_NUMBA=0``). The kernel replicates the reference's float32 arithmetic, so the two must
agree exactly: same cell, same heading bin (``floor(bins + 0.5) mod T``), same ``interpolate``
blend (torch's ``lerp`` is one FMA), same ``offset_correction``, same builder fallback for rays
from uncovered cells and off the map, same output dtype. Small tables keep the tests fast.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gbptorch._jit import HAVE_NUMBA
from gbptorch.maps import cluttered, office
from gbptorch.maps.grid import CellState, OccupancyGrid
from gbptorch.raycast import lut as lut_module
from gbptorch.raycast.lut import LookupTableCaster

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

VARIANTS = {
    "nearest": {},
    "interpolate": {"interpolate": True},
    "offset": {"offset_correction": True},
    "both": {"interpolate": True, "offset_correction": True},
}
# torch.lerp fuses its multiply-add only where its vectorised CPU kernels have FMA; elsewhere the
# kernel's FMA can differ from it by one float32 ulp (~1e-6 m at 10 m)
LERP_FMA = torch.backends.cpu.get_cpu_capability() != "DEFAULT"


# ----------------------------------------------------------------------------- helpers
def unknown_grid() -> OccupancyGrid:
    """A walled 6 m x 4 m room at 0.1 m with an unknown block and a rotated, offset origin (the
    world -> grid transform is not the identity), for ``region="free"`` fallbacks."""
    h, w = 40, 60
    states = torch.full((h, w), int(CellState.FREE), dtype=torch.uint8)
    states[0, :] = states[-1, :] = states[:, 0] = states[:, -1] = int(CellState.OCCUPIED)
    states[10:25, 30:45] = int(CellState.UNKNOWN)
    states[5:8, 10:13] = int(CellState.OCCUPIED)
    return OccupancyGrid(states, 0.1, origin=(1.5, -2.0, 2.5), name="unknown_room")


MAPS = {
    "office": lambda: office(resolution=0.1, seed=0),
    "cluttered": lambda: cluttered(resolution=0.1, seed=0),
    "unknown_room": unknown_grid,
}
_CASTERS: dict = {}


def caster(map_name: str, variant: str = "nearest", **kw) -> LookupTableCaster:
    """A small (36-bin) table for ``map_name``, built once per session."""
    key = (map_name, variant, tuple(sorted(kw.items())))
    if key not in _CASTERS:
        region = "free" if map_name == "unknown_room" else "all"
        kw = {"theta_bins": 36, "region": region, **VARIANTS[variant], **kw}
        _CASTERS[key] = LookupTableCaster(MAPS[map_name](), 8.0, **kw)
    return _CASTERS[key]


def world_box(grid: OccupancyGrid, margin: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper world ``(x, y)`` corners of the map's bounding box, ``margin`` beyond."""
    h, w = grid.shape
    r = grid.resolution
    corners = torch.tensor([[0.0, 0.0, 0.0], [w * r, 0.0, 0.0], [0.0, h * r, 0.0], [w * r, h * r, 0.0]],
                           dtype=torch.float64)
    xy = grid.grid_to_world(corners)[:, :2].numpy()
    return xy.min(0) - margin, xy.max(0) + margin


def mixed_poses(grid: OccupancyGrid, n: int, seed: int) -> torch.Tensor:
    """World poses ``(n, 3)`` float32: half uniform in free space, half uniform over the map's
    bounding box and a metre around it (off-map starts, obstacles, unknown cells), headings
    unwrapped up to +-20 rad."""
    gen = torch.Generator().manual_seed(seed)
    free = grid.sample_free_poses(n // 2, generator=gen)
    lo, hi = world_box(grid)
    m = n - free.shape[0]
    xy = torch.from_numpy(lo).float() + torch.rand(m, 2, generator=gen) * torch.from_numpy(hi - lo).float()
    th = (torch.rand(m, 1, generator=gen) - 0.5) * 40.0
    return torch.cat([free, torch.cat([xy, th], 1)]).contiguous()


@pytest.fixture(autouse=True)
def torch_builder(monkeypatch):
    """Both paths send uncovered rays to the builder: make it the torch march in both, so the
    comparison is of the table paths alone (the Numba march is checked against the torch one
    in tests/test_raycast.py)."""
    from gbptorch.raycast.marching import MarchingCaster

    monkeypatch.setattr(MarchingCaster, "cast_rays", MarchingCaster.cast_rays_torch)


def reference(monkeypatch, fn, *args):
    """``fn(*args)`` with the Numba path disabled (the torch reference)."""
    with monkeypatch.context() as m:
        m.setenv("GBPTORCH_NUMBA", "0")
        return fn(*args)


def assert_same(fast: torch.Tensor, ref: torch.Tensor, interpolate: bool = False) -> None:
    assert fast.dtype == ref.dtype and fast.shape == ref.shape
    if interpolate and not LERP_FMA:  # pragma: no cover - depends on the CPU build of torch
        torch.testing.assert_close(fast, ref, rtol=0.0, atol=2e-6)
    else:
        assert torch.equal(fast, ref), f"max |diff| {(fast - ref).abs().max().item():.3e}"


def spy_kernels(monkeypatch) -> dict:
    """Count the calls of the two Numba kernels."""
    calls = {"poses": 0, "rays": 0}
    for name, key in (("_cast_poses_kernel", "poses"), ("_cast_rays_kernel", "rays")):
        kernel = getattr(lut_module, name)

        def wrapped(*a, _k=kernel, _key=key):
            calls[_key] += 1
            return _k(*a)

        monkeypatch.setattr(lut_module, name, wrapped)
    return calls


# ----------------------------------------------------------------------------- poses x beams
@needs_numba
@pytest.mark.parametrize("map_name", list(MAPS))
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_cast_equals_reference(monkeypatch, map_name, variant):
    lut = caster(map_name, variant)
    poses = mixed_poses(lut.grid, 400, seed=1)
    angles = torch.cat([torch.linspace(-math.pi, math.pi, 61), torch.tensor([0.0, 1e-7, -1e-7, 7.5, -31.0])])
    calls = spy_kernels(monkeypatch)
    fast = lut.cast(poses, angles)
    assert calls["poses"] == 1
    ref = reference(monkeypatch, lut.cast, poses, angles)
    assert calls["poses"] == 1  # the reference did not use the kernel
    assert_same(fast, ref, VARIANTS[variant].get("interpolate", False))
    assert fast.dtype == torch.float32 and float(fast.max()) <= lut.range_max and float(fast.min()) >= 0.0


@needs_numba
def test_cast_fallback_rows_are_cast_by_builder(monkeypatch):
    """Poses in unknown cells (``region="free"``) and off the map go to the builder, as in the
    reference; poses inside obstacles read 0."""
    lut = caster("unknown_room")
    gen = torch.Generator().manual_seed(2)
    # grid-frame starts: in the unknown block, off the map, inside the obstacle block, free
    g = torch.tensor([[3.75, 1.75, 0.3], [-0.5, 2.0, 0.0], [6.5, 2.0, 3.0], [1.15, 0.65, 1.0], [2.0, 3.0, -2.0]])
    g = torch.cat([g, torch.cat([torch.rand(200, 2, generator=gen) * torch.tensor([6.0, 4.0]),
                                 torch.rand(200, 1, generator=gen) * 7.0], 1)])
    poses = lut.grid.grid_to_world(g)
    angles = torch.linspace(-math.pi / 2, math.pi / 2, 31)
    rows = lut._rows(g[:, 0], g[:, 1], lut._cell_row_cpu).long()
    assert int((rows < 0).sum()) > 10 and int((rows == 0).sum()) > 0  # both kinds are exercised
    fast = lut.cast(poses, angles)
    assert_same(fast, reference(monkeypatch, lut.cast, poses, angles))
    assert torch.equal(fast[3], torch.zeros(31))
    exact_rows = lut._cast_builder(lut.grid.world_to_grid(poses[:3]), angles)
    assert torch.equal(fast[:2], exact_rows[:2])


@needs_numba
@pytest.mark.parametrize("variant", ["nearest", "both"])
def test_cast_float64_and_strided_inputs(monkeypatch, variant):
    lut = caster("office", variant)
    poses = mixed_poses(lut.grid, 300, seed=3).double()
    angles = torch.linspace(-math.pi / 2, math.pi / 2, 121, dtype=torch.float64)[::2]  # strided
    fast = lut.cast(poses, angles)
    assert fast.dtype == torch.float64
    assert_same(fast, reference(monkeypatch, lut.cast, poses, angles), variant == "both")
    # strided float32 poses (a column-major copy) give the same ranges
    strided = poses.float().t().contiguous().t()
    assert not strided.is_contiguous()
    assert_same(lut.cast(strided, angles), fast.float(), variant == "both")


@needs_numba
@pytest.mark.parametrize("theta_bins,stride", [(1, 1), (2, 1), (7, 2)])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_small_and_strided_tables(monkeypatch, theta_bins, stride, variant):
    """Few heading bins (the bin wrap-around of ``floor(bins + 0.5)`` up to ``2T``) and a
    downsampled table (block centres) on the unknown-cell map."""
    lut = LookupTableCaster(unknown_grid(), 5.0, theta_bins=theta_bins, stride=stride, region="free",
                            **VARIANTS[variant])
    poses = mixed_poses(lut.grid, 200, seed=12)
    angles = torch.linspace(-math.pi, math.pi, 19)
    interp = VARIANTS[variant].get("interpolate", False)
    assert_same(lut.cast(poses, angles), reference(monkeypatch, lut.cast, poses, angles), interp)
    g = lut.grid.world_to_grid(poses)
    x, y, th = g[:, 0].contiguous(), g[:, 1].contiguous(), g[:, 2].contiguous()
    assert_same(lut.cast_rays(x, y, th), reference(monkeypatch, lut.cast_rays, x, y, th), interp)


def test_cast_empty_shapes():
    lut = caster("office")
    poses = mixed_poses(lut.grid, 10, seed=4)
    angles = torch.linspace(-1.0, 1.0, 5)
    assert lut.cast(poses[:0], angles).shape == (0, 5)
    assert lut.cast(poses, angles[:0]).shape == (10, 0)
    assert lut.cast(poses.double()[:0], angles).dtype == torch.float64
    assert lut.cast_rays(torch.empty(0), torch.empty(0), torch.empty(0)).shape == (0,)
    assert lut.cast_rays(torch.empty(0, 3), torch.empty(0, 3), torch.empty(0, 3)).shape == (0, 3)


@needs_numba
def test_cast_single_pose_single_beam(monkeypatch):
    lut = caster("cluttered", "both")
    poses = mixed_poses(lut.grid, 2, seed=5)[:1]
    angles = torch.tensor([0.4])
    assert_same(lut.cast(poses, angles), reference(monkeypatch, lut.cast, poses, angles), True)


@needs_numba
def test_scalar_remainder_matches_torch():
    """The kernels' float32 ``remainder`` (with its fast path for ``|a| < b``) equals
    ``torch.remainder``, including tiny negatives that round up to ``b`` and signed zeros."""
    rng = np.random.default_rng(11)
    a = np.concatenate([rng.uniform(-300, 300, 400), rng.uniform(-1e-6, 1e-6, 100), [0.0, -0.0, 36.0, -36.0, 72.0,
                        -1e-30, 1e-30, 35.999996, -35.999996, 1e9, -1e9]]).astype(np.float32)
    for b in (np.float32(36.0), np.float32(2 * math.pi)):
        ref = torch.remainder(torch.from_numpy(a), float(b)).numpy()
        got = np.array([lut_module._rem32(v, b) for v in a], dtype=np.float32)
        assert np.array_equal(got.view(np.int32), ref.view(np.int32))  # bit-equal, signed zeros too


# ----------------------------------------------------------------------------- random rays
@needs_numba
@pytest.mark.parametrize("map_name", ["office", "unknown_room"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_cast_rays_equals_reference(monkeypatch, map_name, variant):
    lut = caster(map_name, variant)
    gen = torch.Generator().manual_seed(6)
    h, w = lut.grid.shape
    r = lut.grid.resolution
    n = 20000
    x = torch.rand(n, generator=gen) * (w * r + 2.0) - 1.0
    y = torch.rand(n, generator=gen) * (h * r + 2.0) - 1.0
    theta = (torch.rand(n, generator=gen) - 0.5) * 60.0  # negative and unwrapped bins
    theta[:8] = torch.tensor([0.0, -0.0, 1e-9, -1e-9, math.pi, -math.pi, 2 * math.pi, 1e7])
    calls = spy_kernels(monkeypatch)
    fast = lut.cast_rays(x, y, theta)
    assert calls["rays"] == 1
    assert_same(fast, reference(monkeypatch, lut.cast_rays, x, y, theta), VARIANTS[variant].get("interpolate", False))
    # (N,) in, (N,) out; other shapes are kept
    assert_same(lut.cast_rays(x.reshape(100, 200), y.reshape(100, 200), theta.reshape(100, 200)),
                fast.reshape(100, 200))


@needs_numba
def test_cast_rays_float64_inputs_give_float32(monkeypatch):
    lut = caster("cluttered")
    gen = torch.Generator().manual_seed(7)
    x, y, th = torch.rand(3, 500, generator=gen, dtype=torch.float64) * torch.tensor([[10.0], [8.0], [6.3]],
                                                                                    dtype=torch.float64)
    fast = lut.cast_rays(x, y, th)
    assert fast.dtype == torch.float32
    assert_same(fast, reference(monkeypatch, lut.cast_rays, x, y, th))


# ----------------------------------------------------------------------------- dispatch
def test_env_var_forces_torch_path(monkeypatch):
    lut = caster("office")
    poses = mixed_poses(lut.grid, 50, seed=8)
    angles = torch.linspace(-1.0, 1.0, 9)
    calls = spy_kernels(monkeypatch)
    monkeypatch.setenv("GBPTORCH_NUMBA", "0")
    r = lut.cast(poses, angles)
    rr = lut.cast_rays(poses[:, 0], poses[:, 1], poses[:, 2])
    assert calls == {"poses": 0, "rays": 0}
    assert r.shape == (50, 9) and rr.shape == (50,)
    monkeypatch.delenv("GBPTORCH_NUMBA")
    lut.cast(poses, angles)
    lut.cast_rays(poses[:, 0], poses[:, 1], poses[:, 2])
    expected = 1 if HAVE_NUMBA else 0
    assert calls == {"poses": expected, "rays": expected}


def test_grad_and_half_inputs_use_torch_path(monkeypatch):
    lut = caster("office")
    poses = lut.grid.sample_free_poses(20, generator=torch.Generator().manual_seed(9))
    angles = torch.linspace(-1.0, 1.0, 7)
    calls = spy_kernels(monkeypatch)
    r = lut.cast(poses.clone().requires_grad_(True), angles)
    assert calls["poses"] == 0 and r.shape == (20, 7)
    half = lut.cast(poses.to(torch.bfloat16), angles)  # no bfloat16 kernel: the torch path
    assert calls["poses"] == 0 and half.dtype == torch.bfloat16


@needs_numba
def test_nan_input_behaves_as_reference(monkeypatch):
    """Non-finite inputs never reach the kernel: ``cast`` rejects NaN / infinite poses and angles
    with a ValueError naming them (both paths); the flat ``cast_rays`` is left to the torch path,
    where a NaN start raises (an index out of range) instead of reading out of bounds."""
    lut = caster("office")
    poses = mixed_poses(lut.grid, 20, seed=10)
    angles = torch.linspace(-1.0, 1.0, 7)
    bad = poses.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="poses must be finite"):
        reference(monkeypatch, lut.cast, bad, angles)
    with pytest.raises(ValueError, match="poses must be finite"):
        lut.cast(bad, angles)
    bad_angles = angles.clone()
    bad_angles[2] = float("inf")
    with pytest.raises(ValueError, match="angles must be finite"):
        lut.cast(poses, bad_angles)
    x, y, th = poses[:, 0].clone(), poses[:, 1].clone(), poses[:, 2].clone()
    th[5] = float("nan")
    with pytest.raises((IndexError, RuntimeError)):
        lut.cast_rays(x, y, th)


@pytest.mark.e2e
@needs_numba
def test_numba_pool_launch_keeps_torch_threads():
    """Launching Numba's thread pool (the first kernel call) leaves torch's thread count as it was
    (Numba's OpenMP layer shares the OpenMP runtime with torch; see gbptorch._jit). In a fresh
    process: the pool may already run in this one."""
    code = (
        "import torch, math\n"
        "torch.set_num_threads(1)\n"
        "from gbptorch.maps.grid import OccupancyGrid\n"
        "from gbptorch.raycast.lut import LookupTableCaster\n"
        "occ = torch.zeros(20, 30, dtype=torch.bool); occ[:, 0] = occ[:, -1] = True\n"
        "lut = LookupTableCaster(OccupancyGrid.from_occupancy(occ, 0.1), 4.0, theta_bins=12)\n"
        "lut.cast(torch.tensor([[1.0, 1.0, 0.0]]), torch.linspace(-1, 1, 5))\n"
        "lut.cast_rays(torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([0.5]))\n"
        "print(torch.get_num_threads())\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "2", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    env.pop("GBPTORCH_NUMBA", None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "1"


@needs_numba
def test_numba_shares_torchs_openmp_layer_and_keeps_torch_threads():
    """In this process (the pool may already run): Numba takes its OpenMP threading layer first
    (the runtime, and so the threads, torch uses; on Linux torch ships libgomp) unless
    NUMBA_THREADING_LAYER chooses one, and kernel calls at 1 and 2 torch threads leave torch's
    count as it was (the fresh-process launch itself: the e2e test above)."""
    import numba

    from gbptorch import _jit

    chosen = "NUMBA_THREADING_LAYER" in os.environ or "NUMBA_THREADING_LAYER_PRIORITY" in os.environ
    if not chosen:
        assert numba.config.THREADING_LAYER == "default"
        assert numba.config.THREADING_LAYER_PRIORITY[0] == "omp"
    occ = torch.zeros(20, 30, dtype=torch.bool)
    occ[:, 0] = occ[:, -1] = True
    lut = LookupTableCaster(OccupancyGrid.from_occupancy(occ, 0.1), 4.0, theta_bins=12)
    before = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            assert _jit.sync_threads() == min(n, numba.config.NUMBA_NUM_THREADS)
            lut.cast(torch.tensor([[1.0, 1.0, 0.0]]), torch.linspace(-1, 1, 5))
            lut.cast_rays(torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([0.5]))
            assert torch.get_num_threads() == n
        if not chosen and sys.platform.startswith("linux"):
            assert numba.threading_layer() == "omp"
    finally:
        torch.set_num_threads(before)
        _jit.sync_threads()
