"""GBPModel: the shared measurement-model checks, the pipeline's entry points, save / load, fitting.

The GP algebra against GPyTorch references lives in ``tests/test_gbp_reference.py``, the moment
sources against Monte Carlo in ``tests/test_gbp_moments.py``."""

from __future__ import annotations

import hashlib
import json
import math
import tempfile

import pytest
import torch

from gbptorch.gp.batched import NotPositiveDefiniteError
from gbptorch.models.gbp import GBPFitError, GBPHyperparameters, GBPModel, calibrate, fit_gbp, fit_outlier_probability
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import BaseMeasurementModelTestCase, BruteForceCaster, small_test_grid

#: the reference configuration: casts (no table), one hypothesis, untempered
CASTS = dict(moments="casts", moment_options=dict(samples=8), samples=8, unknown_cells="caster",
             effective_beams=None)


def make_model(grid=None, range_max=5.0, **kw) -> GBPModel:
    grid = small_test_grid() if grid is None else grid
    return GBPModel(BruteForceCaster(grid, range_max), **{**CASTS, **kw})


#: speed only: the moment tables of TestGBPModel's models (one map, ~20 models) are built once and
#: then read from this on-disk cache (the table's own cache_dir option)
_TABLES = tempfile.TemporaryDirectory(prefix="gbptorch_test_tables_")


class TestGBPModel(BaseMeasurementModelTestCase):
    """The defaults: moment tables, the unknown-cell mixture, the outlier term, tempering."""

    def create_model(self, grid, dtype, device):
        return GBPModel(BruteForceCaster(grid, self.range_max),
                        moment_options=dict(theta_bins=90, cache_dir=_TABLES.name)).to(device)

    @pytest.mark.parametrize("dtype", (torch.float32, torch.float64))
    def test_region_log_likelihood(self, dtype):
        # regions cast their poses: a zero-size region is the fully peaked model of S = samples
        # identical casts, through the same mixture and tempering
        grid, model, scan, poses = self._setup(dtype)
        with torch.no_grad():
            r = model.region_log_likelihood(scan, poses, extent=torch.tensor([0.1, 0.1, 0.05]), samples=8)
            assert r.shape == (poses.shape[0],) and r.dtype == dtype and bool(torch.isfinite(r).all())
            r0 = model.region_log_likelihood(scan, poses, extent=torch.zeros(3), samples=2)
            peaked = GBPModel(model.caster, moments="casts", moment_options=dict(samples=2), sigma_x=(0.0, 0.0, 0.0))
            torch.testing.assert_close(r0, peaked.log_likelihood(scan, poses), **self.tols(dtype))


class TestGBPModelCasts(BaseMeasurementModelTestCase):
    """The cast reference: ``S`` casts per pose."""

    def create_model(self, grid, dtype, device):
        return GBPModel(BruteForceCaster(grid, self.range_max), **CASTS).to(device)

    @pytest.mark.parametrize("dtype", (torch.float32, torch.float64))
    def test_region_log_likelihood(self, dtype):
        # a Gaussian region with std sigma_x and the model's own offsets is the point model; a
        # zero-size region is the fully peaked model (sigma_x = 0)
        grid, model, scan, poses = self._setup(dtype)
        with torch.no_grad():
            r = model.region_log_likelihood(scan, poses, extent=torch.tensor([0.1, 0.1, 0.05]), samples=8,
                                            generator=torch.Generator().manual_seed(3))
            assert r.shape == (poses.shape[0],) and r.dtype == dtype and bool(torch.isfinite(r).all())
            rs = model.region_log_likelihood(scan, poses, extent=model.sigma_x.to(dtype), samples=8,
                                             region="gaussian")
            torch.testing.assert_close(rs, model.log_likelihood(scan, poses), **self.tols(dtype))
            r0 = model.region_log_likelihood(scan, poses, extent=torch.zeros(3), samples=2)
            peaked = GBPModel(model.caster, **{**CASTS, "sigma_x": (0.0, 0.0, 0.0), "samples": 2,
                                               "moment_options": dict(samples=2)})
            torch.testing.assert_close(r0, peaked.log_likelihood(scan, poses), **self.tols(dtype))


def _scan_and_poses(num_beams=31, dtype=torch.float64, n=5, seed=0, **kw):
    model = make_model(**kw)
    angles = beam_angles(num_beams, 1.5 * math.pi, dtype=dtype)
    true = torch.tensor([[1.1, 1.0, 0.4]], dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    r = model.caster.cast(true, angles)[0]
    r = r + 0.02 * torch.randn(r.shape, generator=g, dtype=dtype)
    scan = LaserScan(r, angles, 0.02, 5.0)
    d = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * 0.4
    d[0] = 0
    return model, scan, true + d


# ---------------------------------------------------------------------------- the entry points
def test_one_pipeline_for_every_entry_point():
    """log_likelihood, region_log_likelihood, log_likelihood_from_casts and the outlier
    responsibilities see the same density: the same casts give the same numbers."""
    model, scan, poses = _scan_and_poses(effective_beams=6.0, outlier_probability=0.05)
    ll = model.log_likelihood(scan, poses)
    casts = model.cast_samples(model.sample_poses(poses, samples=8), scan.angles)
    torch.testing.assert_close(model.log_likelihood_from_casts(scan, casts), ll, rtol=1e-10, atol=1e-10)
    # a region that is the model's own pose noise (Gaussian, the same common offsets)
    region = model.region_log_likelihood(scan, poses, extent=model.sigma_x, samples=8, region="gaussian")
    torch.testing.assert_close(region, ll, rtol=1e-10, atol=1e-10)
    # the tempering is one power for every entry point
    n = int(model.scored_beams(scan).sum())
    plain = model.log_likelihood(scan, poses, tempered=False)
    torch.testing.assert_close(ll, plain * min(1.0, 6.0 / n), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(model.log_likelihood_from_casts(scan, casts, tempered=False), plain)


def test_responsibilities_are_those_of_the_scored_mixture():
    """With one beam the mixture is exact: sum(r) - eps = eps (1 - eps) d log p / d eps, also
    for the unknown-cell hypotheses (the responsibilities of the model that is scored)."""
    grid = small_test_grid()
    grid.states[20:40, 45:60] = 2  # an unknown block (CellState.UNKNOWN)
    for unknown in ("caster", "mixture"):
        model = GBPModel(BruteForceCaster(grid, 5.0), moments="casts", moment_options=dict(samples=8), samples=8,
                         unknown_cells=unknown, effective_beams=None)
        poses = torch.tensor([[1.5, 0.2, 0.3], [1.6, 0.25, 0.35]], dtype=torch.float64)
        scan = LaserScan(torch.tensor([1.7], dtype=torch.float64), torch.tensor([0.3], dtype=torch.float64), 0.02, 5.0)
        eps, h = 0.1, 1e-6
        lp = []
        for e in (eps - h, eps + h):
            model.set_hyperparameters(outlier_probability=e)
            lp.append(model.log_likelihood(scan, poses).double())
        model.set_hyperparameters(outlier_probability=eps)
        resp = model.outlier_responsibilities(scan, poses)[:, 0]
        deriv = (lp[1] - lp[0]) / (2 * h)
        torch.testing.assert_close(resp - eps, eps * (1 - eps) * deriv, rtol=1e-5, atol=1e-7)


def test_unknown_cell_mixture_is_the_two_hypotheses():
    grid = small_test_grid()
    grid.states[20:40, 45:60] = 2  # an unknown block (CellState.UNKNOWN) in view of the scan
    mix = GBPModel(BruteForceCaster(grid, 5.0), **{**CASTS, "unknown_cells": "mixture"})
    free = GBPModel(BruteForceCaster(grid, 5.0), **CASTS)
    occ = GBPModel(BruteForceCaster(grid, 5.0, unknown_is_occupied=True), **CASTS)
    _, scan, poses = _scan_and_poses()
    ll = mix.log_likelihood(scan, poses)
    ref = torch.logaddexp(free.log_likelihood(scan, poses), occ.log_likelihood(scan, poses)) - math.log(2)
    torch.testing.assert_close(ll, ref, rtol=1e-10, atol=1e-10)
    assert not torch.allclose(free.log_likelihood(scan, poses), occ.log_likelihood(scan, poses))
    # the predictive: the hypotheses moment-matched
    a = scan.angles
    mu, var = mix.predict(poses, a)
    (m0, v0), (m1, v1) = free.predict(poses, a), occ.predict(poses, a)
    torch.testing.assert_close(mu, 0.5 * (m0 + m1))
    torch.testing.assert_close(var, 0.5 * (v0 + v1) + 0.25 * (m0 - m1) ** 2)


def test_per_pose_masks_equal_scans_with_beams_removed():
    model, scan, poses = _scan_and_poses()
    r = scan.ranges.expand(poses.shape[0], -1).clone()
    removed = [[], [0, 5], [3, 4, 5, 6], list(range(0, 31, 2)), list(range(31))]
    for i, idx in enumerate(removed):
        r[i, idx] = math.nan
    batched = model.log_likelihood(LaserScan(r, scan.angles, 0.02, 5.0), poses)
    for i, idx in enumerate(removed):
        keep = torch.tensor([j for j in range(31) if j not in idx], dtype=torch.long)
        if keep.numel() == 0:
            assert float(batched[i]) == 0.0
            continue
        ref = model.log_likelihood(scan.select(keep), poses[i:i + 1])
        torch.testing.assert_close(batched[i:i + 1], ref, rtol=1e-9, atol=1e-8)


def test_max_range_readings_drop_equals_removing_them():
    model, scan, poses = _scan_and_poses()
    r = scan.ranges.clone()
    r[[2, 9]] = math.inf
    drop = make_model(max_range_readings="drop")
    with_max = LaserScan(r, scan.angles, 0.02, 5.0)
    keep = torch.tensor([j for j in range(31) if j not in (2, 9)])
    torch.testing.assert_close(drop.log_likelihood(with_max, poses), drop.log_likelihood(scan.select(keep), poses))
    assert not torch.allclose(model.log_likelihood(with_max, poses), drop.log_likelihood(with_max, poses))


def test_sigma_x_zero_gives_identical_scans_and_is_more_peaked():
    model, scan, poses = _scan_and_poses()
    peaked = make_model(sigma_x=(0.0, 0.0, 0.0))
    xs = peaked.sample_poses(poses)
    torch.testing.assert_close(xs, poses[:, None, :].expand_as(xs), rtol=0, atol=1e-15)
    ll_s, ll_0 = model.log_likelihood(scan, poses), peaked.log_likelihood(scan, poses)
    assert int(torch.argmax(ll_0)) == 0
    assert float(ll_s.max() - ll_s.min()) < float(ll_0.max() - ll_0.min())


def test_predict_between_beams_and_at_beams():
    model, scan, poses = _scan_and_poses()
    a = scan.angles
    mid = 0.5 * (a[1:] + a[:-1])
    mean, var = model.predict(poses, a, mid)
    assert mean.shape == (poses.shape[0], 30) and bool((var > 0).all())
    # at the beam angles the smoother's variances are the dense posterior's diagonal
    mean_b, cov_b = model.predict(poses, a, a, full_cov=True)
    _, var_b = model.predict(poses, a, a)
    torch.testing.assert_close(var_b, cov_b.diagonal(dim1=-2, dim2=-1), rtol=1e-8, atol=1e-10)
    lo = torch.minimum(mean_b[:, 1:], mean_b[:, :-1]) - 3 * var_b[:, 1:].sqrt()
    hi = torch.maximum(mean_b[:, 1:], mean_b[:, :-1]) + 3 * var_b[:, 1:].sqrt()
    assert float(((mean >= lo) & (mean <= hi)).double().mean()) > 0.9
    # the tempered predictive is the untempered one divided by the power
    tempered = make_model(effective_beams=3.1)
    torch.testing.assert_close(tempered.predict(poses, a)[1], tempered.predict(poses, a, tempered=False)[1] / (3.1 / 31))


# ---------------------------------------------------------------------------- parts and settings
def test_hyperparameters_live_in_gpytorch_modules_and_state_dict():
    import gpytorch

    model = make_model()
    assert isinstance(model.hyper, GBPHyperparameters) and isinstance(model.hyper, gpytorch.Module)
    assert isinstance(model.hyper.range_kernel, gpytorch.kernels.ScaleKernel)
    model.set_hyperparameters(range_lengthscale=0.17, outlier_probability=0.03, effective_beams=9.0)
    assert float(model.hyper.range_kernel.base_kernel.lengthscale) == pytest.approx(0.17, rel=1e-12)
    sd = model.state_dict()
    for k in ("hyper.range_kernel.raw_outputscale", "hyper.noise_likelihood.noise_covar.raw_noise",
              "hyper.range_offset", "hyper.variance_floor", "outliers._probability", "tempering._effective_beams",
              "sigma_x"):
        assert k in sd and sd[k].dtype == torch.float64, k
    other = make_model()
    other.load_state_dict(sd)
    assert other.hyperparameters() == model.hyperparameters()
    # a fitted module is shared by models built with it, not copied into floats
    shared = GBPModel(model.caster, hyperparameters=model.hyper)
    assert shared.hyper is model.hyper


def test_validation_names_the_setting():
    model = make_model()
    for key, val in (("range_lengthscale", 0.0), ("range_outputscale", -1.0), ("noise_noise", math.nan),
                     ("noise_mean", math.inf), ("range_lengthscale", 100.0), ("variance_floor", 0.0),
                     ("outlier_probability", 1.0), ("effective_beams", -2.0)):
        with pytest.raises(ValueError, match=key):
            model.set_hyperparameters(**{key: val})
    with pytest.raises(TypeError, match="effective_beams"):
        model.set_hyperparameters(effective_beams=True)
    with pytest.raises(TypeError, match="effective_beams"):
        GBPModel(model.caster, effective_beams="abc")
    with pytest.raises(KeyError, match="nonsense"):
        model.set_hyperparameters(nonsense=1.0)
    before = model.hyperparameters()
    with pytest.raises(ValueError):
        model.set_hyperparameters(range_lengthscale=0.3, noise_noise=-1.0)  # nothing is changed
    assert model.hyperparameters() == before
    caster = model.caster
    for kw, what in ((dict(sigma_x=(0.1, 0.1)), "sigma_x"), (dict(hyperparameters=dict(distance="euclid")), "distance"),
                     (dict(max_range_readings="keep"), "max_range_readings"), (dict(solver="cg"), "solver"),
                     (dict(dtype="float16"), "dtype"), (dict(moments="grid"), "moments"),
                     (dict(unknown_cells="maybe"), "unknown_cells"),
                     (dict(moment_options=dict(table="abc")), "moments='table' options are MomentTable's arguments"),
                     (dict(moments="casts", moment_options=dict(bins=3)), "moments='casts' options")):
        with pytest.raises((ValueError, TypeError), match=what):
            GBPModel(caster, **kw)
    with pytest.raises(TypeError, match="table"):
        GBPModel(caster, moments="table", moment_options=None).source.__class__(caster, (0, 0, 0), table=42)
    with pytest.raises(ValueError, match="exact only"):  # the chordal distance is not Markov
        GBPModel(caster, hyperparameters=dict(distance="chordal"), solver="state_space").solver_for(beam_angles(5))


def test_arc_distance_over_a_float32_half_turn_is_state_space():
    """180 degrees of float32 angles span pi + 9e-8: still the paper's arc, still exact."""
    a = torch.linspace(-math.pi / 2, math.pi / 2, 181, dtype=torch.float32)
    assert float(a.max().double() - a.min().double()) > math.pi
    model = make_model(hyperparameters=dict(distance="arc"))
    assert model.solver_for(a) == "state_space"
    assert GBPModel(model.caster, hyperparameters=dict(distance="arc"), solver="state_space").solver_for(a) == "state_space"


def test_float32_gp_dtype_close_to_float64():
    model, scan, poses = _scan_and_poses()
    m32 = make_model(dtype=torch.float32)
    torch.testing.assert_close(m32.log_likelihood(scan, poses), model.log_likelihood(scan, poses), rtol=1e-3, atol=0.5)


def test_fresh_generator_draws_and_seeded_determinism():
    model, scan, poses = _scan_and_poses()
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a, b = model.log_likelihood(scan, poses, generator=g1), model.log_likelihood(scan, poses, generator=g2)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, model.log_likelihood(scan, poses))
    xs = model.sample_poses(poses)  # antithetic common offsets: the sample mean is the pose
    torch.testing.assert_close(xs[..., :2].mean(1), poses[:, :2])


def test_not_positive_definite_error_names_the_pose():
    model, scan, poses = _scan_and_poses()
    ranges = model.cast_samples(model.sample_poses(poses), scan.angles)
    ranges[2, :, 3] = math.nan
    with pytest.raises(NotPositiveDefiniteError, match=r"pose index 2"):
        model.log_likelihood_from_casts(scan, ranges)


def test_chunked_equals_unchunked():
    model, scan, poses = _scan_and_poses(n=9)
    full = model.log_likelihood(scan, poses)
    model.max_work_bytes = 1  # one pose per chunk
    torch.testing.assert_close(model.log_likelihood(scan, poses), full, rtol=0, atol=0)
    r = scan.ranges.expand(9, -1).clone()
    r[3, :4] = math.nan
    per_pose = LaserScan(r, scan.angles, 0.02, 5.0)
    chunked = model.log_likelihood(per_pose, poses)
    model.max_work_bytes = 1 << 29
    torch.testing.assert_close(model.log_likelihood(per_pose, poses), chunked, rtol=1e-12, atol=1e-12)


def test_outlier_term_off_is_the_paper_model_and_caps_a_corrupted_beam():
    model, scan, poses = _scan_and_poses(outlier_probability=0.0)
    robust = make_model(outlier_probability=0.05)
    bad = scan.ranges.clone()
    bad[7] = 0.3  # a short reading where the map says several metres
    corrupted = LaserScan(bad, scan.angles, 0.02, 5.0)
    paper_drop = float(model.log_likelihood(scan, poses[:1]) - model.log_likelihood(corrupted, poses[:1]))
    robust_drop = float(robust.log_likelihood(scan, poses[:1]) - robust.log_likelihood(corrupted, poses[:1]))
    assert paper_drop > 50 and robust_drop < 12 and paper_drop > 5 * robust_drop  # the outlier's price: log u - log N


# ---------------------------------------------------------------------------- save / load
def test_save_load_round_trip_through_the_state_dict(tmp_path):
    model, scan, poses = _scan_and_poses(effective_beams=7.0)
    model.set_hyperparameters(range_lengthscale=0.15, noise_mean=-3.0, outlier_probability=0.02, range_offset=0.01,
                              sigma_x=[0.04, 0.04, 0.02])
    model.fitted_for, model.learned = {"num_beams": 31}, {"outlier_probability": 0.02}
    path = tmp_path / "gbp.json"
    model.save(path)
    loaded = GBPModel.load(path, model.caster)
    assert loaded.hyperparameters() == model.hyperparameters() and loaded.config == model.config
    assert loaded.fitted_for == {"num_beams": 31} and loaded.learned == {"outlier_probability": 0.02}
    torch.testing.assert_close(loaded.log_likelihood(scan, poses), model.log_likelihood(scan, poses), rtol=0, atol=0)
    body = json.loads(path.read_text())
    assert body["format"] == "gbptorch.GBPModel" and body["map"]["map"] == model.caster.grid.fingerprint()
    with pytest.raises(FileNotFoundError):
        GBPModel.load(tmp_path / "missing.json", model.caster)


def test_load_rejects_bad_files_by_name(tmp_path):
    model, _, _ = _scan_and_poses()
    good = tmp_path / "good.json"
    model.save(good)
    text = good.read_text()
    flipped = bytearray(text.encode())
    for i in [i for i, c in enumerate(flipped) if chr(c).isdigit()][5:69]:
        flipped[i] = ord("7") if flipped[i] != ord("7") else ord("3")
    body = json.loads(text)
    no_sum = dict(body)
    no_sum.pop("checksum")
    cases = {"empty.json": b"", "text.json": b"hello\n", "other.json": json.dumps({"x": 1}).encode(),
             "truncated.json": text[: len(text) // 2].encode(), "flipped.json": bytes(flipped),
             "unsigned.json": json.dumps(no_sum).encode()}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            GBPModel.load(tmp_path / name, model.caster)
    # a consistent checksum over an invalid value still fails, naming the field
    sigma_key = next(k for k in body["state"] if k.endswith("sigma_x"))
    for field, value in (("config", {"samples": 0}), ("state", [1, 2]), ("hyperparameters", [1, 2]),
                         ("state", {**body["state"], sigma_key: [-0.05, 0.05, 0.01]})):
        edited = dict(no_sum, **{field: value})
        edited["checksum"] = hashlib.sha256(json.dumps(edited, sort_keys=True).encode()).hexdigest()
        (tmp_path / "edited.json").write_text(json.dumps(edited))
        with pytest.raises(ValueError, match=r"edited\.json.*(config|state|hyperparameters|sigma_x)"):
            GBPModel.load(tmp_path / "edited.json", model.caster)
    with pytest.warns(UserWarning, match="saved for map"):
        GBPModel.load(good, BruteForceCaster(small_test_grid(0.1), 5.0))


# ---------------------------------------------------------------------------- fitting
def test_fit_gbp_fits_the_models_own_modules_in_place():
    model = make_model()
    angles = beam_angles(15, 1.5 * math.pi, dtype=torch.float64)
    hist = []
    before = model.hyper.as_dict()
    out = fit_gbp(model, angles, num_poses=4, samples=8, generator=torch.Generator().manual_seed(0), iterations=2,
                  max_iter=20, history=hist)
    assert out is model and model.hyper.as_dict() != before
    for k, (lo, hi) in model.hyper.bounds.items():
        assert lo < model.hyper.as_dict()[k] < hi, k
    assert hist[0]["step"] == "homoscedastic" and max(h["objective"] for h in hist[1:]) > hist[0]["objective"]
    assert model.fitted_for["num_beams"] == 15 and not model.training


def test_fit_gbp_failure_says_why():
    from gbptorch.maps.grid import OccupancyGrid

    open_grid = OccupancyGrid.from_occupancy(torch.zeros(40, 40, dtype=torch.bool), 0.05)
    with pytest.raises(GBPFitError, match="max range"):
        fit_gbp(make_model(open_grid), beam_angles(9, dtype=torch.float64), num_poses=3, samples=4,
                generator=torch.Generator().manual_seed(0))


def _real_like_scans(model, n=12, rate=0.1, offset=0.04, seed=0):
    """Scans a little longer than the casts (a range offset) with a share of random readings."""
    g = torch.Generator().manual_seed(seed)
    grid = model.caster.grid
    poses = grid.sample_free_poses(n, generator=g, clearance=0.3).double()
    angles = beam_angles(61, 1.5 * math.pi, dtype=torch.float64)
    r = model.caster.cast(poses, angles) + offset + 0.01 * torch.randn(n, 61, generator=g, dtype=torch.float64)
    out = torch.rand(n, 61, generator=g, dtype=torch.float64) < rate
    r = torch.where(out, torch.rand(n, 61, generator=g, dtype=torch.float64) * 5.0, r)
    return LaserScan(r.clamp(0.03, 5.0), angles, 0.02, 5.0), poses


def test_outlier_em_recovers_the_rate():
    model = make_model(outlier_probability=0.02)
    scans, poses = _real_like_scans(model, rate=0.1, offset=0.0)
    eps = fit_outlier_probability(model, scans, poses)
    assert 0.06 < eps < 0.16 and model.outlier_probability == eps


def test_calibrate_learns_the_outlier_rate_and_the_range_offset():
    # six scans (measured over scan seeds 0-3: offset 0.040-0.042, outlier rate 0.099-0.114)
    model = make_model()
    scans, poses = _real_like_scans(model, n=6, rate=0.08, offset=0.04)
    learned = calibrate(model, scans, poses, source="six test scans")
    assert 0.03 < learned["range_offset"] < 0.05
    assert 0.04 < learned["outlier_probability"] < 0.14
    assert learned["scans"] == 6 and learned["source"] == "six test scans" and model.learned == learned
    # the method's default source (on three of the scans: only the bookkeeping is checked here)
    assert model.calibrate(LaserScan(scans.ranges[:3], scans.angles, 0.02, 5.0), poses[:3])["source"] == "the scans"
    # scans that do not fit the map: the error names the setting and the data
    bad = LaserScan(torch.rand(6, 61, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 5.0,
                    scans.angles, 0.02, 5.0)
    with pytest.raises(GBPFitError, match="outlier_probability.*noise scans"):
        calibrate(make_model(), bad, poses, source="noise scans")
