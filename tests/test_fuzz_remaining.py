"""Regressions of the defects the fuzz campaign listed as remaining (docs/fuzz.md, "Fixed
defects"; ``tests/tools/fuzz_campaign.py --case ID`` reproduces each). Every bad input is a
``ValueError`` / ``TypeError`` naming the argument (or config key / file), or gives the correct
result. The sections below follow the rows of that table, in order; each test is named after the
behaviour it checks."""

from __future__ import annotations

import importlib.util
import json
import math
import re
import sys
from pathlib import Path

import pytest
import torch

from gbptorch import validation
from gbptorch.data import read_carmen, to_laser_scan
from gbptorch.filters import ExtendedKalmanFilter, HistogramFilter, ParticleFilter
from gbptorch.filters.resampling import resample
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.maps.synthetic import rectangular_room
from gbptorch.models import (BeamModel, GBPModel, LandmarkModel, LandmarkObservation, LikelihoodFieldModel,
                             UniformModel)
from gbptorch.models.beam import beam_log_density
from gbptorch.motion import OdometryMotionModel
from gbptorch.raycast import make_caster
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import small_test_grid

nan, inf = math.nan, math.inf
P = torch.tensor([[1.1, 1.0, 0.4]])
LANDMARKS = torch.tensor([[0.0, 0.0, 1.0], [3.0, 0.5, 2.0]])
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def grid():
    return small_test_grid()


@pytest.fixture(scope="module")
def caster(grid):
    return make_caster("marching", grid, 5.0)


@pytest.fixture(scope="module")
def room():
    return rectangular_room()


def scan(n: int = 5) -> LaserScan:
    return LaserScan(torch.full((n,), 2.0), beam_angles(n), 0.0, 5.0)


# ------------------------------------------------------------------ the shared helpers
def test_validation_helpers():
    assert validation.number(2, "x") == 2.0 and validation.integer(3.0, "n") == 3
    assert validation.boolean(True, "b") is True
    for bad in ("abc", None, True, [1.0]):
        with pytest.raises(TypeError, match="x must be a finite number"):
            validation.number(bad, "x")
    for bad, err in ((1.5, ValueError), (nan, ValueError), ("3", TypeError), (True, TypeError), (-1, ValueError)):
        with pytest.raises(err, match="n must be an integer"):
            validation.integer(bad, "n", low=0)
    with pytest.raises(TypeError, match="b must be true or false, got 'abc'"):
        validation.boolean("abc", "b")
    with pytest.raises(ValueError, match=r"t must have shape \(3,\)"):
        validation.tensor([1.0, 2.0], "t", shape=(3,))
    with pytest.raises(ValueError, match="t must be finite"):
        validation.tensor([1.0, nan, 2.0], "t")
    with pytest.raises(TypeError, match="t must be an array of real numbers"):
        validation.tensor("abc", "t")
    assert validation.tensor(0.5, "t").shape == ()


# ------------------------------------------------------------------ strings / None for numbers
@pytest.mark.parametrize("make, name", [
    (lambda c, g: BeamModel(c, sigma_hit="abc"), "sigma_hit"),
    (lambda c, g: BeamModel(c, w_rand=None), "w_rand"),
    (lambda c, g: BeamModel(c, max_bin="abc"), "max_bin"),
    (lambda c, g: BeamModel(c, range_max="abc"), "range_max"),
    (lambda c, g: LikelihoodFieldModel(g, max_dist="abc"), "max_dist"),
    (lambda c, g: UniformModel(range_max="abc"), "range_max"),
    (lambda c, g: LandmarkModel(LANDMARKS, sigma_r="abc"), "sigma_r"),
    (lambda c, g: GBPModel(c, variance_floor="abc"), "variance_floor"),
    (lambda c, g: GBPModel(c, outlier_probability="abc"), "outlier_probability"),
    (lambda c, g: GBPModel(c, nu="abc"), "nu"),
    (lambda c, g: OccupancyGrid(g.states, "abc"), "resolution"),
    (lambda c, g: OccupancyGrid(g.states, 0.05, ("a", 0, 0)), "origin"),
    (lambda c, g: LaserScan(torch.ones(3), beam_angles(3), range_max="abc"), "range_max"),
    (lambda c, g: LaserScan(torch.ones(3), beam_angles(3), range_max=None), "range_max"),
    (lambda c, g: make_caster("exact", g, "abc"), "range_max"),
    (lambda c, g: make_caster("lut", g, 5.0, theta_bins="abc"), "theta_bins"),
    (lambda c, g: OdometryMotionModel(alpha1="abc"), "alpha1"),
    (lambda c, g: ParticleFilter(LikelihoodFieldModel(g), OdometryMotionModel(), "abc"), "num_particles"),
    (lambda c, g: ParticleFilter(LikelihoodFieldModel(g), OdometryMotionModel(), None), "num_particles"),
    # arrays
    (lambda c, g: BeamModel(c, sensor_offset="abc"), "sensor_offset"),
    (lambda c, g: UniformModel(sensor_offset="abc"), "sensor_offset"),
    (lambda c, g: LandmarkModel("abc"), "landmarks"),
    (lambda c, g: GBPModel(c, sigma_x="abc"), "sigma_x"),
    (lambda c, g: GBPModel(c).set_hyperparameters(sigma_x="abc"), "sigma_x"),
])
def test_text_or_none_for_a_number_names_the_argument(caster, grid, make, name):
    with pytest.raises((TypeError, ValueError), match=name):
        make(caster, grid)


def test_to_laser_scan_range_max_text_names_the_argument(tmp_path):
    p = tmp_path / "a.log"
    p.write_text("FLASER 3 1.0 2.0 3.0 0.0 0.0 0.0 0.0 0.0 0.0 1.0 host 1.0\n")
    with pytest.raises((TypeError, ValueError), match="range_max"):
        to_laser_scan(read_carmen(p), range_max="abc")


# ------------------------------------------------------------------ integer settings
@pytest.mark.parametrize("value", [nan, 1.5, "abc", True])
@pytest.mark.parametrize("make, name", [
    (lambda c, g, v: BeamModel(c, chunk_beams=v), "chunk_beams"),
    (lambda c, g, v: LikelihoodFieldModel(g, chunk_beams=v), "chunk_beams"),
    (lambda c, g, v: GBPModel(c, samples=v), "samples"),
    (lambda c, g, v: GBPModel(c, chunk_size=v), "chunk_size"),
    (lambda c, g, v: GBPModel(c, seed=v), "seed"),
    (lambda c, g, v: make_caster("lut", g, 5.0, theta_bins=v), "theta_bins"),
    (lambda c, g, v: ParticleFilter(LikelihoodFieldModel(g), OdometryMotionModel(), v), "num_particles"),
    (lambda c, g, v: HistogramFilter(LikelihoodFieldModel(g), OdometryMotionModel(), g, heading_bins=v),
     "heading_bins"),
    (lambda c, g, v: beam_angles(v), "num_beams"),
])
def test_integer_settings_reject_nan_fractions_text_and_bools(caster, grid, make, name, value):
    with pytest.raises((TypeError, ValueError), match=name):
        make(caster, grid, value)


def test_integer_settings_accept_integral_floats(caster):
    assert GBPModel(caster, samples=8.0).samples == 8


@pytest.mark.parametrize("kw", [dict(cell_size=nan), dict(bounds=(0.0, nan, 0.0, 2.0))])
def test_histogram_filter_rejects_a_nan_cell_size_or_bound(grid, kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        HistogramFilter(LikelihoodFieldModel(grid), OdometryMotionModel(), grid, **kw)


# ------------------------------------------------------------------ LaserScan value types
@pytest.mark.parametrize("ranges, angles, name", [
    (torch.ones(5, dtype=torch.bool), beam_angles(5), "ranges"),
    (torch.ones(5, dtype=torch.complex64), beam_angles(5), "ranges"),
    (torch.ones(5), beam_angles(5).to(torch.complex64), "angles"),
    (["a", "b"], beam_angles(2), "ranges"),
    ({"a": 1}, beam_angles(2), "ranges"),
])
def test_laser_scan_rejects_bool_complex_and_text(ranges, angles, name):
    with pytest.raises(TypeError, match=name):
        LaserScan(ranges, angles)


# ------------------------------------------------------------------ region extent / samples
@pytest.mark.parametrize("model", ["uniform", "beam", "likelihood_field", "gbp"])
@pytest.mark.parametrize("kw, name", [(dict(extent=nan), "extent"), (dict(extent=inf), "extent"),
                                      (dict(extent=0.1, samples=2.5), "samples")])
def test_region_likelihood_rejects_a_non_finite_extent_and_fractional_samples(caster, grid, model, kw, name):
    m = {"uniform": lambda: UniformModel(), "beam": lambda: BeamModel(caster),
         "likelihood_field": lambda: LikelihoodFieldModel(grid), "gbp": lambda: GBPModel(caster, samples=4)}[model]()
    with pytest.raises(ValueError, match=name):
        m.region_log_likelihood(scan(), P, **kw)


# ------------------------------------------------------------------ casters and far poses
@pytest.mark.parametrize("kind", ["exact", "marching", "lut"])
@pytest.mark.parametrize("poses, angles, name", [
    (torch.tensor([[nan, 1.0, 0.0]]), beam_angles(5), "poses"),
    (torch.tensor([[inf, 1.0, 0.0]]), beam_angles(5), "poses"),
    (P, torch.tensor([0.0, nan]), "angles"),
])
def test_casters_reject_non_finite_poses_and_angles(grid, kind, poses, angles, name):
    with pytest.raises(ValueError, match=f"{name} must be finite"):
        make_caster(kind, grid, 5.0).cast(poses, angles)


@pytest.mark.parametrize("kind", ["exact", "marching", "lut"])
def test_poses_near_float32_max_cast_to_range_max(grid, kind):
    far = torch.tensor([[3e38, -3e38, 0.0], [1e30, 1e30, 0.3]])
    z = make_caster(kind, grid, 5.0).cast(far, beam_angles(5))
    assert torch.equal(z, torch.full((2, 5), 5.0))


def test_models_score_poses_near_float32_max(caster):
    far = torch.tensor([[3e38, -3e38, 0.0]])
    for m in (BeamModel(caster), GBPModel(caster, samples=4)):
        assert bool(torch.isfinite(m.log_likelihood(scan(), far)).all())


# ------------------------------------------------------------------ NaN sensor_offset
@pytest.mark.parametrize("make", [lambda c, g: BeamModel(c, sensor_offset=[nan, 0, 0]),
                                  lambda c, g: LikelihoodFieldModel(g, sensor_offset=[nan, 0, 0]),
                                  lambda c, g: GBPModel(c, sensor_offset=[nan, 0, 0]),
                                  lambda c, g: LandmarkModel(LANDMARKS, sensor_offset=[nan, 0, 0])])
def test_nan_sensor_offset_is_rejected(caster, grid, make):
    with pytest.raises(ValueError, match="sensor_offset"):
        make(caster, grid)


# ------------------------------------------------------------------ likelihood field, tiny sigma
def test_likelihood_field_tiny_sigma_is_rejected_in_float32_and_finite_in_float64(grid):
    m = LikelihoodFieldModel(grid, sigma_hit=1e-30)
    with pytest.raises(ValueError, match="sigma_hit"):
        m.log_likelihood(scan(), P)
    assert bool(torch.isfinite(m.log_likelihood(scan(), P.double())).all())


# ------------------------------------------------------------------ beam model densities
@pytest.mark.parametrize("max_bin", [5.0, 7.0, 1e30])
def test_beam_max_bin_must_be_below_range_max(caster, max_bin):
    with pytest.raises(ValueError, match="max_bin"):
        BeamModel(caster, max_bin=max_bin, range_max=5.0)
    m = BeamModel(caster, max_bin=max_bin)  # no range_max: checked against the scan's
    with pytest.raises(ValueError, match="max_bin"):
        m.log_likelihood(scan(), P)


def test_beam_density_with_a_tiny_range_max_integrates_to_one():
    rmax = 1e-30
    z = torch.linspace(0.0, rmax, 20001, dtype=torch.float64)[:-1] + rmax / 40000
    zs = torch.zeros_like(z)
    lw = torch.log(torch.tensor([0.8, 0.1, 0.05, 0.05], dtype=torch.float64))
    sig, lam = torch.tensor(0.2, dtype=torch.float64), torch.tensor(0.1, dtype=torch.float64)
    p = beam_log_density(z, zs, torch.zeros_like(z, dtype=torch.bool), rmax, lw, sig, lam).exp()
    mass = float(p.sum() * rmax / 20000) + 0.05
    assert mass == pytest.approx(1.0, rel=1e-3)


# ------------------------------------------------------------------ infinite caster range
@pytest.mark.parametrize("kind", ["exact", "marching", "lut"])
def test_caster_range_max_must_be_finite(grid, kind):
    with pytest.raises(ValueError, match="range_max"):
        make_caster(kind, grid, math.inf)


# ------------------------------------------------------------------ landmark correspondences
def test_landmark_float_correspondences_are_not_truncated():
    with pytest.raises(TypeError, match="correspondences"):
        LandmarkObservation(torch.ones(2), torch.zeros(2), torch.tensor([0.0, 1.5]))
    obs = LandmarkObservation(torch.ones(2), torch.zeros(2), torch.tensor([0.0, 1.0]))  # whole numbers
    assert obs.correspondences.tolist() == [0, 1]


# ------------------------------------------------------------------ wrong-typed objects
@pytest.mark.parametrize("make, name", [(lambda c, g: GBPModel(c, moments=3), "moments"),
                                        (lambda c, g: GBPModel(c, priors="abc"), "priors"),
                                        (lambda c, g: make_caster("exact", torch.zeros(3, 3), 5.0), "grid")])
def test_wrong_typed_objects_are_type_errors_naming_the_argument(caster, grid, make, name):
    with pytest.raises(TypeError, match=name):
        make(caster, grid)


# ------------------------------------------------------------------ motion model min_var
@pytest.mark.parametrize("v", [nan, inf, -1.0])
def test_motion_min_var_must_be_finite_and_non_negative(v):
    with pytest.raises(ValueError, match="min_var"):
        OdometryMotionModel(min_var=v)


# ------------------------------------------------------------------ histogram bounds, chunk size
@pytest.mark.parametrize("kw, match", [
    (dict(bounds=(4.0, 1.0, 0.0, 4.0)), "xmin < xmax"),
    (dict(bounds=(1.0, 4.0, 3.0, 1.0)), "ymin < ymax"),
    (dict(bounds=(100.0, 110.0, 100.0, 110.0)), "outside the map"),
    (dict(bounds=(0.0, 4.0)), "bounds must be four numbers"),
    (dict(chunk_size=0), "chunk_size"),
])
def test_histogram_bounds_and_chunk_size_are_checked(room, kw, match):
    with pytest.raises(ValueError, match=match):
        HistogramFilter(LikelihoodFieldModel(room), OdometryMotionModel(), room, **kw)


# ------------------------------------------------------------------ model output shapes
class _Stub(UniformModel):
    def __init__(self, out):
        super().__init__()
        self.out = out

    def log_likelihood(self, scan, poses):
        return self.out(poses.shape[0])

    def region_log_likelihood(self, scan, poses, extent, samples=32, generator=None, region="uniform"):
        return self.out(poses.shape[0])


@pytest.mark.parametrize("out", [lambda n: torch.zeros(n - 1), lambda n: torch.zeros(n, 1), lambda n: torch.zeros(()),
                                 lambda n: [0.0] * n])
@pytest.mark.parametrize("which", ["pf", "hf"])
def test_filters_check_the_model_output(room, out, which):
    m = _Stub(out)
    if which == "pf":
        f = ParticleFilter(m, OdometryMotionModel(), 20, grid=room, generator=torch.Generator().manual_seed(0))
        f.initialize_global()
    else:
        f = HistogramFilter(m, OdometryMotionModel(), room, cell_size=1.0, heading_bins=2)
    with pytest.raises((TypeError, ValueError), match="log_likelihood"):
        f.update(scan())


# ------------------------------------------------------------------ particle filter settings
@pytest.mark.parametrize("kw, name", [(dict(augmented=(0.1,)), "augmented"), (dict(device="gpu0"), "device"),
                                      (dict(dtype=torch.int64), "dtype"), (dict(dtype=torch.float16), "dtype")])
def test_particle_filter_settings_are_checked(grid, kw, name):
    with pytest.raises(ValueError, match=name):
        ParticleFilter(LikelihoodFieldModel(grid), OdometryMotionModel(), 10, grid=grid, **kw)


# ------------------------------------------------------------------ resample n
def test_resample_n_must_be_a_non_negative_integer():
    with pytest.raises(ValueError, match="n must be an integer"):
        resample(torch.zeros(4), "systematic", -3)
    assert resample(torch.zeros(4), "systematic", 0).numel() == 0


# ------------------------------------------------------------------ fraction_within, run
@pytest.fixture()
def filters(room):
    lf = LikelihoodFieldModel(room)
    pf = ParticleFilter(lf, OdometryMotionModel(), 20, generator=torch.Generator().manual_seed(0))
    pf.initialize_gaussian([1.0, 1.0, 0.0], [0.1] * 3)
    hf = HistogramFilter(lf, OdometryMotionModel(), room, cell_size=1.0, heading_bins=2)
    ekf = ExtendedKalmanFilter(LandmarkModel(LANDMARKS), OdometryMotionModel())
    ekf.initialize_gaussian([1.0, 1.0, 0.0], [0.1] * 3)
    return {"pf": pf, "hf": hf, "ekf": ekf}


@pytest.mark.parametrize("which", ["pf", "hf", "ekf"])
def test_fraction_within_rejects_a_nan_radius(filters, which):
    with pytest.raises(ValueError, match="radius"):
        filters[which].fraction_within(torch.zeros(3), nan)


@pytest.mark.parametrize("which", ["pf", "hf"])
def test_filter_run_checks_lengths_and_indices(filters, which):
    s = scan()
    with pytest.raises(ValueError, match="got 2 scans and 3 odometry poses"):
        filters[which].run(torch.zeros(3, 3), [s, s])
    with pytest.raises(ValueError, match="index 5 is out of range"):
        filters[which].run(torch.zeros(3, 3), [s, s, s], index=[0, 5])


# ------------------------------------------------------------------ GBPModel.load
@pytest.mark.parametrize("edit, names", [
    (lambda b: b["state"].pop("hyper.range_offset"), ["state", "hyper.range_offset"]),
    (lambda b: b.__setitem__("config", "abc"), ["config"]),
    (lambda b: b.__setitem__("state", [1, 2]), ["state"]),
])
def test_gbp_load_of_an_edited_file_names_file_and_field(caster, tmp_path, edit, names):
    import hashlib

    path = tmp_path / "g.json"
    GBPModel(caster, samples=4).save(path)
    body = json.loads(path.read_text())
    body.pop("checksum", None)
    edit(body)
    body["checksum"] = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()  # a consistent edit
    bad = tmp_path / "edited.json"
    bad.write_text(json.dumps(body))
    with pytest.raises(ValueError) as info:
        GBPModel.load(bad, caster)
    assert "edited.json" in str(info.value) and all(n in str(info.value) for n in names)


# ------------------------------------------------------------------ CARMEN NaN poses
@pytest.mark.parametrize("line", ["FLASER 3 1.0 2.0 3.0 nan 2.0 0.5 1.1 2.1 0.6 1.0 host 1.0",
                                  "ODOM nan 0.0 0.0 0.0 0.0 0.0 1.0 host 1.0"])
def test_carmen_nan_pose_is_an_error_naming_file_and_line(tmp_path, line):
    p = tmp_path / "posenan.log"
    p.write_text("# a comment\n" + line + "\n")
    with pytest.raises(ValueError, match=r"posenan\.log:2: .*non-finite"):
        read_carmen(p)


# ------------------------------------------------------------------ rosbag without scans
def test_rosbag_topic_without_messages_names_bag_and_topic(tmp_path):
    pytest.importorskip("rosbags")
    spec = importlib.util.spec_from_file_location("fuzz_campaign", ROOT / "tests" / "tools" / "fuzz_campaign.py")
    fc = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_campaign"] = fc  # its dataclasses look their module up
    try:
        spec.loader.exec_module(fc)
    finally:
        sys.modules.pop("fuzz_campaign", None)
    from gbptorch.data import read_rosbag

    bag = fc._write_bag(tmp_path / "noscan.bag", 1, scans=0)
    with pytest.raises(ValueError, match=r"noscan\.bag: topic '/scan' has no messages"):
        read_rosbag(bag)


# ------------------------------------------------------------------ train_eval.py settings (strings, non-integers and unknown keys there too)
@pytest.fixture(scope="module")
def train_eval():
    spec = importlib.util.spec_from_file_location("train_eval_under_test", ROOT / "train_eval.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]
WAYPOINTS = "experiment.waypoints=[[1.0,1.0],[4.0,1.0]]"


@pytest.mark.parametrize("overrides, message", [
    (["experiment=tracking", "+filter.motion.bogus=1", WAYPOINTS], r"filter.motion: unknown keys \['bogus'\]"),
    (["experiment=simulate", "seed=1.5"], "seed must be an integer"),
    (["experiment=simulate", "seed=abc"], "seed must be an integer"),
    (["experiment=simulate", "seed=-1"], "seed must be an integer"),
    (["experiment=simulate", f"seed={2 ** 70}"], "seed must be an integer"),
    (["experiment=simulate", "sensor.num_beams=2.5"], "sensor.num_beams"),
    (["experiment=simulate", "sensor.range_max=abc"], "sensor.range_max"),
    (["experiment=simulate", "sensor.fov=0"], "sensor.fov"),
    (["experiment=simulate", "sensor.fov=nan"], "sensor.fov"),
    (["experiment=simulate", "sensor.unknown_is_occupied=abc"], "sensor.unknown_is_occupied"),
    (["experiment=simulate", "+map.wall_thickness=-1"], "wall_thickness"),
    (["experiment=tracking", "experiment.waypoints=[[100.0,100.0],[200.0,200.0]]"], "outside the map"),
    (["experiment=tracking", "experiment.waypoints=abc"], "experiment.waypoints"),
    (["experiment=tracking", "filter.clearance=nan", WAYPOINTS], "filter.clearance"),
])
def test_bad_train_eval_settings_name_the_key(train_eval, hydra_conf, compose_quick, tmp_path, overrides, message):
    cfg = compose_quick(*ROOM, *overrides)
    with pytest.raises(Exception) as info:
        train_eval.run_experiment(cfg, tmp_path)
    exc = info.value
    text = f"{exc} {exc.__cause__ or ''}"
    assert isinstance(exc, (ValueError, TypeError)) or "InstantiationException" in type(exc).__name__, repr(exc)
    assert re.search(message, text), text
