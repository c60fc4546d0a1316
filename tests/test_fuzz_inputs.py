"""Bad and unusual inputs at the public entry points: each test pins a defect found by
fuzzing the library as a new user would.

- casters with poses that require gradients (the exact and marching traversals crashed);
- CARMEN files that are truncated / corrupt gzip, have a ``FLASER 0`` line or a ROBOTLASER1
  ``range_max`` of 0 (errors without the path; a silently invented max range);
- numpy, list, integer and half-precision poses at every model and caster;
- scans edited after construction (NaN angles, ranges and angles of different lengths) and
  poses of the wrong shape at every model's ``log_likelihood``.
"""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest
import torch

from gbptorch.data import read_carmen, to_laser_scan
from gbptorch.geometry import wrap_angle
from gbptorch.models import (BeamModel, GBPModel, LandmarkModel, LandmarkObservation, LikelihoodFieldModel,
                             UniformModel)
from gbptorch.raycast import make_caster
from gbptorch.raycast.exact import traverse_cells
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import BruteForceCaster, simulate_scan, small_test_grid

MAX_RANGE = 5.0
LANDMARKS = torch.tensor([[0.0, 0.0, 1.0], [3.0, 0.5, 2.0], [1.5, 2.5, 3.0], [-1.0, 2.0, 4.0]])
POSES = torch.tensor([[1.1, 1.0, 0.4], [1.3, 0.9, 0.2], [0.8, 1.4, -2.5]])
MODELS = ("uniform", "beam", "likelihood_field", "landmark", "gbp")


@pytest.fixture(scope="module")
def grid():
    return small_test_grid()


def make_model(name: str, grid):
    if name == "uniform":
        return UniformModel()
    if name == "beam":
        return BeamModel(make_caster("exact", grid, MAX_RANGE), sigma_hit=0.05, lambda_short=0.5)
    if name == "likelihood_field":
        return LikelihoodFieldModel(grid, sigma_hit=0.1, max_dist=1.0)
    if name == "landmark":
        return LandmarkModel(LANDMARKS, sigma_r=0.05, sigma_phi=0.02, sigma_s=0.05)
    if name == "gbp":
        return GBPModel(BruteForceCaster(grid, MAX_RANGE), samples=8)
    raise KeyError(name)


def make_observation(name: str, grid):
    """The observation ``name``'s model scores: a landmark observation or a 21-beam scan, both
    made at ``POSES[0]``."""
    pose = POSES[0].double()
    if name == "landmark":
        dx, dy = LANDMARKS[:, 0].double() - pose[0], LANDMARKS[:, 1].double() - pose[1]
        phi = wrap_angle(torch.atan2(dy, dx) - pose[2])
        return LandmarkObservation(torch.hypot(dx, dy).float(), phi.float(), torch.arange(4), LANDMARKS[:, 2])
    g = torch.Generator().manual_seed(0)
    return simulate_scan(BruteForceCaster(grid, MAX_RANGE), pose, beam_angles(21, 1.5 * math.pi, torch.float64),
                         0.02, g, 0.02).to(dtype=torch.float32)


def ll(model, obs, poses):
    with torch.no_grad():
        return model.log_likelihood(obs, poses)


# ---------------------------------------------------------------------------- 1. gradients
@pytest.mark.parametrize("name", ["exact", "marching"])
def test_casters_take_poses_that_require_grad(grid, name):
    caster = make_caster(name, grid, MAX_RANGE)
    angles = beam_angles(31, 1.5 * math.pi)
    poses = grid.sample_free_poses(40, generator=torch.Generator().manual_seed(1))
    expected = caster.cast(poses, angles)
    leaf = poses.clone().requires_grad_(True)
    r = caster.cast(leaf, angles)
    assert not r.requires_grad  # documented: the casts carry no gradient
    torch.testing.assert_close(r, expected, rtol=0, atol=0)
    # angles that require grad, and the flat grid-frame entry point
    torch.testing.assert_close(caster.cast(poses, angles.clone().requires_grad_(True)), expected, rtol=0, atol=0)
    g = grid.world_to_grid(poses)
    flat = [v.clone().requires_grad_(True) for v in (g[:, 0], g[:, 1], g[:, 2])]
    torch.testing.assert_close(caster.cast_rays(*flat), caster.cast_rays(g[:, 0], g[:, 1], g[:, 2]), rtol=0, atol=0)


def test_beam_model_and_cell_traversal_take_grad_poses(grid):
    model = make_model("beam", grid)
    scan = make_observation("beam", grid)
    expected = ll(model, scan, POSES)
    got = model.log_likelihood(scan, POSES.clone().requires_grad_(True))
    torch.testing.assert_close(got.detach(), expected, rtol=0, atol=0)
    # the traversal that carves free space in mapping
    g = grid.world_to_grid(POSES)
    t_max = torch.full((3,), 2.0)
    ref = [tuple(v.tolist() for v in step) for step in traverse_cells(g[:, 0], g[:, 1], g[:, 2], t_max, grid.shape,
                                                                      grid.resolution)]
    x = g[:, 0].clone().requires_grad_(True)
    out = [tuple(v.tolist() for v in step) for step in traverse_cells(x, g[:, 1], g[:, 2], t_max, grid.shape,
                                                                      grid.resolution)]
    assert out == ref and len(ref) > 5


# ---------------------------------------------------------------------------- 2. CARMEN files
def _flaser(n_beams: int, ts: float = 3.0) -> str:
    r = " ".join(["1.5"] * n_beams)
    return f"FLASER {n_beams} {r} 1.0 2.0 0.5 1.1 2.1 0.6 {ts} host {ts + 0.01}\n"


def _gzip_log(path, lines: int = 400):
    with gzip.open(path, "wt") as fh:
        for i in range(lines):
            fh.write(_flaser(180, ts=float(i)))
    return path.read_bytes()


def test_truncated_gzip_names_the_file(tmp_path):
    p = tmp_path / "cut.log.gz"
    data = _gzip_log(p)
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut\.log\.gz: truncated or corrupt gzip file after line \d+"):
        read_carmen(p)
    p.write_bytes(data[:12])  # the header and almost nothing else
    with pytest.raises(ValueError, match=r"cut\.log\.gz: truncated or corrupt gzip"):
        read_carmen(p)


def test_corrupt_gzip_names_the_file(tmp_path):
    p = tmp_path / "bad.log.gz"
    data = bytearray(_gzip_log(p))
    data[-8] ^= 0xFF  # the CRC
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"bad\.log\.gz: truncated or corrupt gzip"):
        read_carmen(p)
    data = bytearray(_gzip_log(p))
    for i in range(40, len(data) - 8, 97):  # the deflate stream
        data[i] ^= 0x5A
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"bad\.log\.gz"):
        read_carmen(p)


@pytest.mark.parametrize("line", [
    "FLASER 0 1.0 2.0 0.5 1.1 2.1 0.6 3.0 host 3.01\n",
    "ROBOTLASER1 0 -1.5708 3.1416 0.7854 30.0 0.01 0 0 0 1 2 0.1 0.9 1.9 0.2 0 0 0.5 0.5 0 7.0 host 7.01\n",
    "RAWLASER1 0 -1.5708 3.1416 0.7854 30.0 0.01 0 0 0 8.0 host 8.01\n",
])
def test_laser_line_without_beams_names_file_and_line(tmp_path, line):
    p = tmp_path / "empty.log"
    p.write_text(_flaser(4) + line)
    kind = line.split()[0]
    with pytest.raises(ValueError, match=rf"empty\.log:2: malformed {kind} line: {kind} with 0 beams"):
        read_carmen(p)


def test_stated_max_range_of_zero_is_not_replaced(tmp_path):
    n = 5
    r = " ".join(["1.5"] * n)
    robot = (f"ROBOTLASER1 0 -1.5708 3.1416 0.7854 0 0.01 0 {n} {r} 0 "
             "1.0 2.0 0.1 0.9 1.9 0.2 0.0 0.0 0.5 0.5 0.0 7.0 host 7.01\n")
    raw = f"RAWLASER1 0 -1.5708 3.1416 0.7854 0 0.01 0 {n} {r} 0 8.0 host 8.01\n"
    p = tmp_path / "zero.log"
    p.write_text("# a logger that writes range_max 0\n" + robot + raw)
    log = read_carmen(p)
    assert log.robotlaser.range_max == 0.0  # the file's value, as written
    for records, kind, line in ((log, "ROBOTLASER1", 2), (log.robotlaser, "ROBOTLASER1", 2),
                                (log.rawlaser, "RAWLASER1", 3)):
        with pytest.raises(ValueError, match=rf"zero\.log:{line}: the {kind} records state range_max 0"):
            to_laser_scan(records)
    scan = to_laser_scan(log, range_max=30.0)  # the user's value is used as given
    assert scan.range_max == 30.0 and scan.ranges.shape == (1, n)


# ---------------------------------------------------------------------------- 3. pose types
@pytest.mark.parametrize("name", MODELS)
def test_models_take_numpy_list_and_integer_poses(grid, name):
    model = make_model(name, grid)
    obs = make_observation(name, grid)
    ref32 = ll(model, obs, POSES)
    ref64 = ll(model, obs, POSES.double())
    for poses in (POSES.numpy(), POSES.tolist(), tuple(map(tuple, POSES.tolist())), list(POSES)):
        out = ll(model, obs, poses)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, ref32, rtol=0, atol=0)
    out = ll(model, obs, POSES.double().numpy())
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, ref64, rtol=0, atol=0)
    whole = torch.tensor([[1.0, 1.0, 0.0], [2.0, 1.0, 3.0]])
    for ints in (whole.long(), whole.int().numpy(), [[1, 1, 0], [2, 1, 3]]):
        out = ll(model, obs, ints)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, ll(model, obs, whole), rtol=0, atol=0)
    # the shared region likelihood, keyword and positional
    with torch.no_grad():
        a = model.region_log_likelihood(obs, POSES.numpy(), extent=0.0, samples=2)
        b = model.region_log_likelihood(obs, poses=POSES.tolist(), extent=0.0, samples=2)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert a.shape == (3,) and bool(torch.isfinite(a).all())


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("bad", ["float16", "bfloat16", "numpy_float16", "bool", "complex", "text"])
def test_models_reject_unsupported_pose_dtypes(grid, name, bad):
    model = make_model(name, grid)
    obs = make_observation(name, grid)
    poses = {"float16": POSES.half(), "bfloat16": POSES.bfloat16(), "numpy_float16": POSES.numpy().astype(np.float16),
             "bool": POSES > 1, "complex": POSES.to(torch.complex64), "text": np.array([["1", "2", "3"]])}[bad]
    dtype = {"numpy_float16": "float16", "text": "<U1"}.get(bad, bad)
    with pytest.raises(TypeError, match=rf"poses must be .*dtype (torch\.)?{dtype}"):
        ll(model, obs, poses)


def test_model_specific_methods_take_numpy_poses(grid):
    beam = make_model("beam", grid)
    scan = make_observation("beam", grid)
    torch.testing.assert_close(beam.expected_ranges(POSES.numpy(), scan.angles), beam.expected_ranges(POSES, scan.angles))
    with torch.no_grad():
        torch.testing.assert_close(beam.beam_log_likelihoods(scan, POSES.tolist()),
                                   beam.beam_log_likelihoods(scan, POSES))
    lf = make_model("likelihood_field", grid)
    torch.testing.assert_close(lf.end_points(scan, POSES.numpy()), lf.end_points(scan, POSES))
    lm = make_model("landmark", grid)
    obs = make_observation("landmark", grid)
    for a, b in zip(lm.predict(POSES.numpy(), obs.correspondences), lm.predict(POSES, obs.correspondences)):
        torch.testing.assert_close(a, b)
    gbp = make_model("gbp", grid)
    with torch.no_grad():
        torch.testing.assert_close(gbp.outlier_responsibilities(scan, POSES.numpy()),
                                   gbp.outlier_responsibilities(scan, POSES))
        m1, v1 = gbp.predict(POSES.tolist(), scan.angles)
        m2, v2 = gbp.predict(POSES, scan.angles)
    torch.testing.assert_close(m1, m2)
    torch.testing.assert_close(v1, v2)
    torch.testing.assert_close(gbp.sensor_poses(POSES.numpy()), gbp.sensor_poses(POSES))


@pytest.mark.parametrize("name", ["exact", "marching", "lut"])
def test_casters_take_numpy_list_and_integer_inputs(grid, name):
    caster = make_caster(name, grid, MAX_RANGE, **({"theta_bins": 72} if name == "lut" else {}))
    angles = beam_angles(11, 1.5 * math.pi)
    ref = caster.cast(POSES, angles)
    for poses, a in ((POSES.numpy(), angles.numpy()), (POSES.tolist(), angles.tolist()), (POSES.numpy(), angles)):
        out = caster.cast(poses, a)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, ref, rtol=0, atol=0)
    out64 = caster.cast(POSES.double().numpy(), angles)
    assert out64.dtype == torch.float64
    torch.testing.assert_close(out64, caster.cast(POSES.double(), angles), rtol=0, atol=0)
    # integer poses: float32 ranges (they were truncated to integers in the poses' dtype)
    whole = torch.tensor([[1, 1, 0], [2, 1, 3]])
    out = caster.cast(whole, angles)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, caster.cast(whole.float(), angles), rtol=0, atol=0)
    assert not bool((out == out.round()).all())
    with pytest.raises(TypeError, match=r"poses must be real numbers .*dtype torch\.bool"):
        caster.cast(POSES > 1, angles)
    with pytest.raises(TypeError, match=r"angles must be real numbers .*dtype torch\.complex64"):
        caster.cast(POSES, angles.to(torch.complex64))


# ---------------------------------------------------------------------------- 4. shapes and scans
@pytest.mark.parametrize("name", MODELS)
def test_wrong_pose_shapes_name_the_argument(grid, name):
    model = make_model(name, grid)
    obs = make_observation(name, grid)
    for poses in (POSES[0].numpy(), POSES[0].tolist(), POSES[:, :2].numpy(), POSES[:, :2].tolist(),
                  POSES[:, :, None].numpy(), [[1.0, 2.0, 3.0], [1.0, 2.0]]):
        with pytest.raises(ValueError, match=r"poses must be"):
            ll(model, obs, poses)


@pytest.mark.parametrize("name", [m for m in MODELS if m != "landmark"])
@pytest.mark.parametrize("edit", ["nan_angle", "short_angles", "long_ranges", "unsorted"])
def test_scan_edited_after_construction_is_rejected(grid, name, edit):
    """A LaserScan checks its fields when built; these edits come later (in place, or by
    assigning a field) and used to give silent results (uniform, GBP) or index errors."""
    model = make_model(name, grid)
    scan = make_observation(name, grid)
    if edit == "nan_angle":
        scan.angles[3] = math.nan
        why = r"scan: angles must be finite: angle 3 is nan"
    elif edit == "short_angles":
        scan.angles = scan.angles[:-1]
        why = r"scan: ranges \(\.\.\., B\) and angles \(B,\) differ in length"
    elif edit == "long_ranges":
        scan.ranges = torch.cat([scan.ranges, scan.ranges[:2]])
        why = r"scan: ranges \(\.\.\., B\) and angles \(B,\) differ in length"
    else:
        scan.angles[[2, 5]] = scan.angles[[5, 2]].clone()
        why = r"scan: angles must be strictly increasing"
    with pytest.raises(ValueError, match=why):
        ll(model, scan, POSES)


def test_landmark_observation_edited_after_construction_is_rejected(grid):
    model = make_model("landmark", grid)
    obs = make_observation("landmark", grid)
    obs.bearings = obs.bearings[:-1]
    with pytest.raises(ValueError, match=r"obs: ranges, bearings and signatures must have one shape"):
        ll(model, obs, POSES)
    obs = make_observation("landmark", grid)
    obs.correspondences = obs.correspondences[:2]
    with pytest.raises(ValueError, match=r"obs: correspondences must be \(K,\)"):
        ll(model, obs, POSES)
    # NaN bearings are not an error: such an observation is ignored, as documented
    obs = make_observation("landmark", grid)
    obs.bearings[1] = math.nan
    keep = torch.tensor([0, 2, 3])
    torch.testing.assert_close(ll(model, obs, POSES), ll(model, obs.select(keep), POSES))
