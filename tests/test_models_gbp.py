"""GBPModel: the shared measurement-model checks plus GBP-specific behaviour.

The GP math against GPyTorch references lives in ``tests/test_gbp_reference.py``."""

from __future__ import annotations

import math

import pytest
import torch

import hashlib
import json

from gbptorch.gp.batched import NotPositiveDefiniteError
from gbptorch.gp.kernels import AngularRBFKernel
from gbptorch.models.gbp import GBPModel
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.testing import BaseMeasurementModelTestCase, BruteForceCaster, small_test_grid


def make_model(grid=None, range_max=5.0, **kw) -> GBPModel:
    grid = small_test_grid() if grid is None else grid
    kw.setdefault("samples", 8)
    return GBPModel(BruteForceCaster(grid, range_max), **kw)


class TestGBPModel(BaseMeasurementModelTestCase):
    def create_model(self, grid, dtype, device):
        return GBPModel(BruteForceCaster(grid, self.range_max), samples=8).to(device)

    @pytest.mark.parametrize("dtype", (torch.float32, torch.float64))
    def test_region_log_likelihood(self, dtype):
        # The base check expects a zero-size region to equal the point model. For the GBP a
        # zero-size region is the fully peaked GBP (sigma_x = 0) built from ``samples``
        # identical casts, so compare with that model instead; the rest as the base check.
        grid, model, scan, poses = self._setup(dtype)
        g = torch.Generator().manual_seed(3)
        with torch.no_grad():
            r = model.region_log_likelihood(scan, poses, extent=torch.tensor([0.1, 0.1, 0.05]), samples=8,
                                            generator=g)
            assert r.shape == (poses.shape[0],) and r.dtype == dtype and bool(torch.isfinite(r).all())
            rg = model.region_log_likelihood(scan, poses, extent=0.05, samples=4, region="gaussian")
            assert rg.shape == (poses.shape[0],) and bool(torch.isfinite(rg).all())
            r0 = model.region_log_likelihood(scan, poses, extent=torch.zeros(3), samples=2)
            peaked = GBPModel(model.caster, samples=2, sigma_x=(0.0, 0.0, 0.0))
            torch.testing.assert_close(r0, peaked.log_likelihood(scan, poses), **self.tols(dtype))
            # a Gaussian region with std sigma_x and the same offsets is the point model
            rs = model.region_log_likelihood(scan, poses, extent=model.sigma_x.to(dtype), samples=model.samples,
                                             region="gaussian")
            torch.testing.assert_close(rs, model.log_likelihood(scan, poses), **self.tols(dtype))


# ---------------------------------------------------------------------------- GBP specifics
def _scan_and_poses(num_beams=31, dtype=torch.float64, n=5, seed=0):
    grid = small_test_grid()
    model = make_model(grid)
    angles = beam_angles(num_beams, 1.5 * math.pi, dtype=dtype)
    true = torch.tensor([[1.1, 1.0, 0.4]], dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    r = model.caster.cast(true, angles)[0]
    r = r + 0.02 * torch.randn(r.shape, generator=g, dtype=dtype)
    scan = LaserScan(r, angles, 0.02, 5.0)
    d = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * 0.4
    d[0] = 0
    return model, scan, true + d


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


def test_sigma_x_zero_gives_identical_scans_and_is_more_peaked():
    model, scan, poses = _scan_and_poses()
    peaked = GBPModel(model.caster, samples=8, sigma_x=(0.0, 0.0, 0.0))
    xs = peaked.sample_poses(poses)
    torch.testing.assert_close(xs, poses[:, None, :].expand_as(xs), rtol=0, atol=1e-15)
    ll_s, ll_0 = model.log_likelihood(scan, poses), peaked.log_likelihood(scan, poses)
    assert int(torch.argmax(ll_0)) == 0
    # smoothing: the spread of log-likelihoods over nearby poses is smaller with sigma_x > 0
    assert float(ll_s.max() - ll_s.min()) < float(ll_0.max() - ll_0.min())


def test_predict_between_beams_and_at_beams():
    model, scan, poses = _scan_and_poses()
    a = scan.angles
    mid = 0.5 * (a[1:] + a[:-1])
    mean, var = model.predict(poses, a, mid)
    assert mean.shape == (poses.shape[0], 30) and var.shape == mean.shape
    assert bool((var > 0).all())
    # at the beam angles, predict == the posterior used by log_likelihood
    mean_b, cov_b = model.predict(poses, a, a, full_cov=True)
    ranges = model.cast_samples(model.sample_poses(poses), a)
    mu, cov = model.local_posterior(ranges, a)
    torch.testing.assert_close(mean_b, mu, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(cov_b, cov, rtol=1e-8, atol=1e-10)
    _, var_b = model.predict(poses, a, a)
    torch.testing.assert_close(var_b, cov.diagonal(dim1=-2, dim2=-1), rtol=1e-8, atol=1e-10)
    # the prediction between two beams lies near their predictions
    lo = torch.minimum(mean_b[:, 1:], mean_b[:, :-1]) - 3 * var_b[:, 1:].sqrt()
    hi = torch.maximum(mean_b[:, 1:], mean_b[:, :-1]) + 3 * var_b[:, 1:].sqrt()
    assert float(((mean >= lo) & (mean <= hi)).double().mean()) > 0.9


def test_save_load_round_trip(tmp_path):
    model, scan, poses = _scan_and_poses()
    model.set_hyperparameters(range_lengthscale=0.15, noise_mean=-3.0, outlier_probability=0.02)
    model.fitted_for = {"num_beams": 31}
    path = tmp_path / "gbp.json"
    model.save(path)
    loaded = GBPModel.load(path, model.caster)
    assert loaded.hyperparameters() == model.hyperparameters()
    assert loaded.config == model.config and loaded.fitted_for == {"num_beams": 31}
    torch.testing.assert_close(loaded.log_likelihood(scan, poses), model.log_likelihood(scan, poses), rtol=0, atol=0)
    body = json.loads(path.read_text())
    assert body["format"] == "gbptorch.GBPModel" and body["version"] == 2
    assert body["map"]["map"] == model.caster.grid.fingerprint() and body["map"]["range_max"] == 5.0
    with pytest.raises(FileNotFoundError):
        GBPModel.load(tmp_path / "missing.pt", model.caster)


def test_load_rejects_bad_files_with_their_name(tmp_path):
    import pickle

    model, _, _ = _scan_and_poses()
    good = tmp_path / "good.json"
    model.save(good)
    text = good.read_text()
    cases = {"empty.json": b"", "text.json": b"hello world\n", "pickle.pt": pickle.dumps({"a": 1}),
             "other.json": json.dumps({"x": 1}).encode(), "truncated.json": text[: len(text) // 2].encode()}
    # flipped bytes inside the numbers: the checksum catches them
    flipped = bytearray(text.encode())
    digits = [i for i, c in enumerate(flipped) if chr(c).isdigit()]
    for i in digits[5:69]:
        flipped[i] = ord("7") if flipped[i] != ord("7") else ord("3")
    cases["flipped.json"] = bytes(flipped)
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            GBPModel.load(tmp_path / name, model.caster)
    torch.save({"x": 1}, tmp_path / "torch.pt")
    with pytest.raises(ValueError, match="not a saved GBPModel"):
        GBPModel.load(tmp_path / "torch.pt", model.caster)
    # NaN / negative hyper-parameters with a consistent checksum are still refused, by name
    for key, val in (("range_lengthscale", float("nan")), ("noise_noise", -1.0)):
        body = json.loads(text)
        body.pop("checksum")
        body.pop("state")
        body["hyperparameters"][key] = val
        body["checksum"] = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
        (tmp_path / "bad_hyper.json").write_text(json.dumps(body))
        with pytest.raises(ValueError, match=f"bad_hyper.json.*{key}"):
            GBPModel.load(tmp_path / "bad_hyper.json", model.caster)
    # another map: loads, with a warning naming both maps
    from gbptorch.testing import BruteForceCaster as BF

    other = BF(small_test_grid(0.1), 5.0)
    with pytest.warns(UserWarning, match="saved for map"):
        GBPModel.load(good, other)


def test_hyperparameter_validation_names_the_parameter():
    model = make_model()
    for key, val in (("range_lengthscale", 0.0), ("range_outputscale", -1.0), ("noise_noise", math.nan),
                     ("noise_mean", math.inf), ("range_lengthscale", 100.0), ("noise_mean", 50.0),
                     ("variance_floor", 0.0), ("outlier_probability", 1.0)):
        with pytest.raises(ValueError, match=key):
            model.set_hyperparameters(**{key: val})
        with pytest.raises(ValueError, match=key):
            GBPModel(model.caster, **{key: val})
    with pytest.raises(KeyError, match="nonsense"):
        model.set_hyperparameters(nonsense=1.0)
    before = model.hyperparameters()
    with pytest.raises(ValueError):
        model.set_hyperparameters(range_lengthscale=0.3, noise_noise=-1.0)  # nothing is changed
    assert model.hyperparameters() == before


def test_hyperparameters_live_in_gpytorch_modules():
    import gpytorch

    model = make_model()
    assert isinstance(model.range_kernel, gpytorch.kernels.ScaleKernel)
    assert isinstance(model.noise_kernel.base_kernel, AngularRBFKernel)
    assert isinstance(model.noise_mean_module, gpytorch.means.ConstantMean)
    assert isinstance(model.noise_likelihood, gpytorch.likelihoods.GaussianLikelihood)
    model.set_hyperparameters(range_lengthscale=0.17)
    assert float(model.range_kernel.base_kernel.lengthscale) == pytest.approx(0.17, rel=1e-12)
    # the dense solver's K is the module's matrix
    a = beam_angles(11, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(model.range_kernel_matrix(a), model.range_kernel(a[:, None]).to_dense())
    # priors register on the modules and add up
    from gbptorch.models.gbp import default_priors

    with_priors = GBPModel(model.caster, samples=8, priors=default_priors(5.0))
    lp = with_priors.log_prior()
    assert lp.requires_grad and bool(torch.isfinite(lp)) and float(model.log_prior()) == 0.0


def test_state_dict_holds_hyperparameters_in_float64():
    model = make_model()
    sd = model.state_dict()
    for k in ("range_kernel.raw_outputscale", "range_kernel.base_kernel.raw_lengthscale",
              "noise_mean_module.raw_constant", "noise_kernel.raw_outputscale",
              "noise_kernel.base_kernel.raw_lengthscale", "noise_likelihood.noise_covar.raw_noise",
              "variance_floor", "sigma_x"):
        assert k in sd and sd[k].dtype == torch.float64, k


def test_float32_gp_dtype_close_to_float64():
    model, scan, poses = _scan_and_poses()
    m32 = GBPModel(model.caster, samples=8, dtype=torch.float32)
    a, b = model.log_likelihood(scan, poses), m32.log_likelihood(scan, poses)
    torch.testing.assert_close(b, a, rtol=1e-3, atol=0.5)


def test_fresh_generator_draws_and_seeded_determinism():
    model, scan, poses = _scan_and_poses()
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a, b = model.log_likelihood(scan, poses, generator=g1), model.log_likelihood(scan, poses, generator=g2)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, model.log_likelihood(scan, poses))
    indep = GBPModel(model.caster, samples=8, common_random_numbers=False, antithetic=False)
    xs = indep.sample_poses(poses, generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(xs[0] - poses[0], xs[1] - poses[1])
    # antithetic common offsets: the sample mean is the pose itself
    xs = model.sample_poses(poses)
    torch.testing.assert_close(xs[..., :2].mean(1), poses[:, :2])


def test_bad_arguments():
    caster = make_model().caster
    with pytest.raises(ValueError, match="range_lengthscale"):
        GBPModel(caster, range_lengthscale=0.0)
    with pytest.raises(ValueError, match="sigma_x"):
        GBPModel(caster, sigma_x=(0.1, 0.1))
    with pytest.raises(ValueError, match="distance"):
        GBPModel(caster, distance="euclid")
    with pytest.raises(ValueError, match="max_range_readings"):
        GBPModel(caster, max_range_readings="keep")
    with pytest.raises(ValueError, match="solver"):
        GBPModel(caster, solver="cg")
    with pytest.raises(ValueError, match="exact only"):  # the chordal distance is not Markov
        GBPModel(caster, distance="chordal", solver="state_space").solver_for(beam_angles(5))
    with pytest.raises(ValueError, match="dtype"):
        GBPModel(caster, dtype="float16")


def test_not_positive_definite_error_names_model_and_pose():
    model, scan, poses = _scan_and_poses()
    ranges = model.cast_samples(model.sample_poses(poses), scan.angles)
    ranges[2, :, 3] = math.nan  # a NaN cast poisons pose 2's covariance
    with pytest.raises(NotPositiveDefiniteError, match=r"GBPModel.*pose index 2"):
        model.log_likelihood_from_casts(scan, ranges)
    # a dense system that is not positive definite names the pose and the parameter values
    dense = GBPModel(model.caster, samples=8, solver="covariance")
    with pytest.raises(NotPositiveDefiniteError, match=r"range_lengthscale=0.2.*pose index|pose index 2"):
        dense.log_likelihood_from_casts(scan, ranges)


def test_gpytorch_backend_matches_batched():
    model, scan, poses = _scan_and_poses()
    ref = GBPModel(model.caster, samples=8, backend="gpytorch")
    torch.testing.assert_close(ref.log_likelihood(scan, poses), model.log_likelihood(scan, poses),
                               rtol=1e-8, atol=1e-8)


# ---------------------------------------------------------------------------- fit_gbp
def test_fit_gbp_optimises_the_models_modules(tmp_path):
    from gbptorch.models.gbp_fit import fit_gbp

    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    angles = beam_angles(15, 1.5 * math.pi, dtype=torch.float64)
    hist = []
    model = fit_gbp(grid, caster, angles, num_poses=4, samples=8, generator=torch.Generator().manual_seed(0),
                    iterations=2, max_iter=20, history=hist)
    hp = model.hyperparameters()
    assert all(math.isfinite(v) for k, v in hp.items() if k != "sigma_x")
    # the constraints hold: every value inside its physical bounds
    for k, (lo, hi) in model._bounds.items():
        assert lo < hp[k] < hi, k
    assert hist[0]["step"] == "homoscedastic" and len(hist) >= 2
    # the heteroscedastic noise explains the replicates better than one constant noise
    assert max(h["objective"] for h in hist[1:]) > hist[0]["objective"]
    assert model.fitted_for["num_beams"] == 15 and model.fitted_for["map"] == grid.fingerprint()
    assert not model.training
    path = tmp_path / "fit.json"
    model.save(path)
    assert GBPModel.load(path, caster).hyperparameters() == hp


def test_fit_gbp_on_real_scans_learns_outliers_and_cannot_run_away():
    """Scans with 15 % random readings at known poses: EM learns a rate near 0.15, and the
    refinement (robust objective + priors) keeps the noise level near the sensor's, where the
    plain Gaussian objective would inflate it to explain the outliers."""
    from gbptorch.models.gbp_fit import fit_gbp

    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    angles = beam_angles(31, 1.5 * math.pi, dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    poses = grid.sample_free_poses(12, generator=g, clearance=0.3, dtype=torch.float64)
    r = caster.cast(poses, angles) + 0.02 * torch.randn(12, 31, generator=g, dtype=torch.float64)
    out = torch.rand(12, 31, generator=g) < 0.15
    r = torch.where(out, torch.rand(12, 31, generator=g, dtype=torch.float64) * 5.0, r).clamp(0.03, 5.0)
    scans = LaserScan(r, angles, 0.02, 5.0)
    hist = []
    model = fit_gbp(None, caster, angles, samples=8, generator=g, scans=scans, poses=poses, iterations=2,
                    max_iter=20, history=hist)
    eps = model.outlier_probability
    assert 0.08 < eps < 0.25, eps
    assert any(h["step"] == "outlier EM" for h in hist) and any(h["step"] == "refine on scans" for h in hist)
    hp = model.hyperparameters()
    assert hp["noise_mean"] < math.log(0.3 ** 2), hp  # noise std well below the outliers' spread
    for k, (lo, hi) in model._bounds.items():
        assert lo < hp[k] < hi, k
    ll = model.log_likelihood(scans, poses)
    assert bool(torch.isfinite(ll).all())
    with pytest.raises(ValueError, match="poses"):
        fit_gbp(None, caster, angles, scans=scans)


def test_fit_gbp_failure_says_why():
    from gbptorch.models.gbp_fit import GBPFitError, fit_gbp
    from gbptorch.maps.grid import OccupancyGrid

    empty = OccupancyGrid.from_occupancy(torch.zeros(40, 40, dtype=torch.bool), 0.05)
    caster = BruteForceCaster(empty, 5.0)
    with pytest.raises(GBPFitError, match="max range"):
        fit_gbp(empty, caster, beam_angles(15), num_poses=3, samples=4, generator=torch.Generator().manual_seed(0))


def test_outlier_em_recovers_the_rate():
    from gbptorch.models.gbp_fit import fit_outlier_probability

    model, scan, poses = _scan_and_poses(num_beams=61, n=1)
    g = torch.Generator().manual_seed(3)
    true = poses[:1].expand(40, 3)
    r = scan.ranges.expand(40, -1).clone()
    r = r + 0.01 * torch.randn(r.shape, generator=g, dtype=r.dtype)
    bad = torch.rand(r.shape, generator=g) < 0.1
    r = torch.where(bad, torch.rand(r.shape, generator=g, dtype=r.dtype) * 5.0, r).clamp(0.03, 5.0)
    scans = LaserScan(r, scan.angles, 0.02, 5.0)
    robust = GBPModel(model.caster, samples=8)
    eps = fit_outlier_probability(robust, scans, true)
    assert abs(eps - float(bad.double().mean())) < 0.03, (eps, float(bad.double().mean()))
    resp = robust.outlier_responsibilities(scans, true)
    assert float(resp[bad].mean()) > 0.7 and float(resp[~bad].mean()) < 0.05


@pytest.mark.slow
def test_fit_gbp_office_recovers_plausible_values():
    from gbptorch.models.gbp_fit import fit_gbp
    from gbptorch.maps.synthetic import office
    from gbptorch.raycast import CASTERS, make_caster

    grid = office()
    caster = make_caster("marching" if "marching" in CASTERS else "exact", grid, 10.0)
    model = fit_gbp(grid, caster, beam_angles(31), num_poses=10, samples=16,
                    generator=torch.Generator().manual_seed(0))
    hp = model.hyperparameters()
    assert 0.02 < hp["range_lengthscale"] < 1.0
    assert -8.0 < hp["noise_mean"] < 0.0


def test_chunked_equals_unchunked():
    model, scan, poses = _scan_and_poses(n=7)
    small = GBPModel(model.caster, samples=8, chunk_size=3)
    torch.testing.assert_close(small.log_likelihood(scan, poses), model.log_likelihood(scan, poses),
                               rtol=1e-10, atol=1e-10)
    r = scan.ranges.expand(7, -1).clone()
    r[1, 4] = math.nan
    per_pose = LaserScan(r, scan.angles, scan.range_min, scan.range_max)
    torch.testing.assert_close(small.log_likelihood(per_pose, poses), model.log_likelihood(per_pose, poses),
                               rtol=1e-10, atol=1e-10)


def test_memory_budget_chunks_and_agrees():
    """``max_work_bytes`` shrinks the chunk (4 x 8 x chunk x B^2 bytes) without changing results,
    for log_likelihood and for log_likelihood_from_casts."""
    model, scan, poses = _scan_and_poses(n=7)
    b = scan.num_beams
    tight = GBPModel(model.caster, samples=8, max_work_bytes=2 * 32 * b * b)
    assert tight._chunk(b, 8, dense=True) == 2 and model._chunk(b, 8, dense=True) == model.chunk_size
    torch.testing.assert_close(tight.log_likelihood(scan, poses), model.log_likelihood(scan, poses),
                               rtol=1e-10, atol=1e-10)
    ranges = model.cast_samples(model.sample_poses(poses), scan.angles, scan.range_max)
    torch.testing.assert_close(tight.log_likelihood_from_casts(scan, ranges),
                               model.log_likelihood_from_casts(scan, ranges), rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError):
        GBPModel(model.caster, max_work_bytes=0)


# ---------------------------------------------------------------------------- outlier-robust option
EPS = 0.05


def _corrupt(scan, beams, value=0.3):
    r = scan.ranges.clone()
    r[..., beams] = value
    return LaserScan(r, scan.angles, scan.range_min, scan.range_max)


def test_outlier_option_off_is_the_paper_model():
    from gbptorch.gp.batched import masked_gaussian_log_prob, outlier_robust_log_prob

    model, scan, poses = _scan_and_poses()
    off = GBPModel(model.caster, samples=8, outlier_probability=0.0, outlier_test="loo", outlier_method="hard")
    bad = _corrupt(scan, [7])
    for s in (scan, bad):
        assert torch.equal(off.log_likelihood(s, poses), model.log_likelihood(s, poses))
    ranges = model.cast_samples(model.sample_poses(poses), scan.angles)
    mu, cov = model.local_posterior(ranges, scan.angles)
    torch.testing.assert_close(outlier_robust_log_prob(scan.clean_ranges, mu, cov, None, 0.0),
                               masked_gaussian_log_prob(scan.clean_ranges, mu, cov), rtol=0, atol=0)


@pytest.mark.parametrize("test", ("marginal", "loo"))
def test_one_corrupted_beam_costs_only_the_outlier_term(test):
    model, scan, poses = _scan_and_poses()
    robust = GBPModel(model.caster, samples=8, outlier_probability=EPS, outlier_test=test, outlier_method="hard")
    bad = _corrupt(scan, [7])  # a short reading far from the predicted range
    b = scan.num_beams
    log_in, log_out = math.log1p(-EPS), math.log(EPS / scan.range_max)
    true = poses[:1]
    clean_plain, bad_plain = model.log_likelihood(scan, true), model.log_likelihood(bad, true)
    clean_rob, bad_rob = robust.log_likelihood(scan, true), robust.log_likelihood(bad, true)
    # nothing is flagged on the clean scan at the true pose: the plain score plus B log(1 - eps)
    torch.testing.assert_close(clean_rob, clean_plain + b * log_in, rtol=1e-12, atol=1e-9)
    # the corrupted beam is flagged, and only it: exactly the marginal over the other beams
    ranges = robust.cast_samples(robust.sample_poses(true), scan.angles)
    mu, cov = robust.local_posterior(ranges, scan.angles)
    ll, out = robust.robust_log_prob(bad.clean_ranges[None], mu, cov, None, scan.range_max, return_outliers=True)
    assert out[0].nonzero().squeeze(1).tolist() == [7]
    keep = torch.ones(b, dtype=torch.bool)
    keep[7] = False
    from gbptorch.gp.batched import masked_gaussian_log_prob

    expected = masked_gaussian_log_prob(bad.clean_ranges[None], mu, cov, keep[None]) + (b - 1) * log_in + log_out
    torch.testing.assert_close(bad_rob, expected, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(ll, bad_rob)
    # close to the clean score minus the outlier cost (the clean beam's own term, a few nats),
    # and far better than the paper's model does
    assert abs(float(bad_rob - (clean_rob + log_out - log_in))) < 10.0
    assert float(bad_rob - bad_plain) > 50.0 and float(clean_plain - bad_plain) > 50.0


def test_outlier_scores_finite_batched_equals_looped_and_masking():
    model, scan, poses = _scan_and_poses()
    robust = GBPModel(model.caster, samples=8, outlier_probability=EPS)
    p = poses.shape[0]
    r = scan.ranges.expand(p, -1).clone()
    r[1, [3, 4]] = 0.1          # two short readings
    r[2, :] = 4.9               # every beam corrupted
    r[3, 10] = math.inf         # a max-range failure
    r[3, 0] = math.nan          # and an invalid beam (per-pose masks)
    r[4, 20] = -math.inf
    per_pose = LaserScan(r, scan.angles, scan.range_min, scan.range_max)
    batched = robust.log_likelihood(per_pose, poses)
    assert bool(torch.isfinite(batched).all())
    looped = torch.cat([robust.log_likelihood(LaserScan(r[i], scan.angles, scan.range_min, scan.range_max),
                                              poses[i:i + 1]) for i in range(p)])
    torch.testing.assert_close(batched, looped, rtol=1e-10, atol=1e-8)
    # chunked == unchunked
    small = GBPModel(model.caster, samples=8, outlier_probability=EPS, chunk_size=2)
    torch.testing.assert_close(small.log_likelihood(per_pose, poses), batched, rtol=1e-10, atol=1e-8)
    # REP 117 semantics unchanged: a NaN beam is the scan without it (the GBP built without it)
    nan_scan = _corrupt(scan, [5, 6], math.nan)
    keep = torch.tensor([j for j in range(scan.num_beams) if j not in (5, 6)])
    torch.testing.assert_close(robust.log_likelihood(nan_scan, poses), robust.log_likelihood(scan.select(keep), poses),
                               rtol=1e-10, atol=1e-8)
    # region likelihood: finite, and robust to the corrupted beam
    ext = torch.tensor([0.1, 0.1, 0.05])
    bad = _corrupt(scan, [7])
    rr = robust.region_log_likelihood(bad, poses, ext, samples=8)
    rp = model.region_log_likelihood(bad, poses, ext, samples=8)
    assert bool(torch.isfinite(rr).all()) and float(rr[0] - rp[0]) > 100.0


def test_outlier_options_config_and_bad_arguments(tmp_path):
    model, scan, poses = _scan_and_poses()
    robust = GBPModel(model.caster, samples=8, outlier_probability=EPS, outlier_density=0.5, outlier_test="loo",
                      outlier_method="hard")
    path = tmp_path / "robust.json"
    robust.save(path)
    loaded = GBPModel.load(path, model.caster)
    assert (loaded.outlier_probability, loaded.outlier_density, loaded.outlier_test, loaded.outlier_method) == \
        (EPS, 0.5, "loo", "hard")
    torch.testing.assert_close(loaded.log_likelihood(scan, poses), robust.log_likelihood(scan, poses))
    with pytest.raises(ValueError, match="outlier_probability"):
        GBPModel(model.caster, outlier_probability=1.0)
    with pytest.raises(ValueError, match="outlier_density"):
        GBPModel(model.caster, outlier_probability=EPS, outlier_density=0.0)
    with pytest.raises(ValueError, match="outlier_test"):
        GBPModel(model.caster, outlier_probability=EPS, outlier_test="median")


def test_kld_fast_scores_with_outliers_equal_the_model():
    from gbptorch.experiments import kld

    model, scan, poses = _scan_and_poses(num_beams=15, n=6)
    robust = GBPModel(model.caster, samples=8, outlier_probability=EPS)
    xs = robust.sample_poses(poses)
    casts = robust.cast_samples(xs, scan.angles)
    cells = kld.CellGrid(poses.float(), torch.tensor([0.1, 0.1, 0.05]), xs.float(), torch.ones(6), (1, 1, 6))
    r = scan.ranges.expand(3, -1).clone()
    r[1, 2] = 0.1
    r[2, 0] = math.nan  # the model's masked path
    scans = LaserScan(r, scan.angles, scan.range_min, scan.range_max)
    got = kld.region_scores(robust, scans, cells, casts, chunk=2)
    for t in range(3):
        torch.testing.assert_close(got[t], robust.log_likelihood_from_casts(scans[t], casts).double(),
                                   rtol=1e-10, atol=1e-8)


# ---------------------------------------------------------------------------- moment tables, max range, wrap
def _table_model(**kw):
    from gbptorch.raycast import MomentTable

    grid = small_test_grid()
    caster = BruteForceCaster(grid, 5.0)
    table = MomentTable(grid, 5.0, sigma_x=kw.pop("sigma_x", (0.05, 0.05, 0.02)), theta_bins=180)
    return GBPModel(caster, samples=8, moments=table, sigma_x=table.sigma_x, **kw), table


class TestGBPModelMomentTable(BaseMeasurementModelTestCase):
    """The shared checks with the moment-table source (one lookup per beam instead of casts)."""

    _table = None

    def create_model(self, grid, dtype, device):
        from gbptorch.raycast import MomentTable

        if TestGBPModelMomentTable._table is None or TestGBPModelMomentTable._table.grid is not grid:
            TestGBPModelMomentTable._table = MomentTable(grid, self.range_max, theta_bins=180)
        return GBPModel(BruteForceCaster(grid, self.range_max), samples=8, moments=TestGBPModelMomentTable._table).to(device)

    @pytest.mark.parametrize("dtype", (torch.float32, torch.float64))
    def test_region_log_likelihood(self, dtype):
        # regions are built from casts (the table holds the point model's sigma_x blur only)
        grid, model, scan, poses = self._setup(dtype)
        with torch.no_grad():
            r = model.region_log_likelihood(scan, poses, extent=torch.tensor([0.1, 0.1, 0.05]), samples=8)
            assert r.shape == (poses.shape[0],) and r.dtype == dtype and bool(torch.isfinite(r).all())


def test_moment_table_model_matches_many_samples():
    """The table path == the casting path in the limit of many samples (S = 512 antithetic
    casts with the exact caster, same sigma_x, same virtual S in v / S)."""
    model_t, table = _table_model()
    model, scan, poses = _scan_and_poses(num_beams=61)
    mean_t, var_t = model_t.range_moments(scan, poses)
    many = GBPModel(model.caster, samples=512, sigma_x=table.sigma_x)
    mean_s, var_s = many.range_moments(scan, poses)
    err = (mean_t - mean_s).abs()
    assert float(err.median()) < 0.01 and float((var_t.sqrt() - var_s.sqrt()).abs().median()) < 0.01
    # the likelihoods: same S in the noise of the mean; close in log-likelihood per beam
    many8 = GBPModel(model.caster, samples=8, sigma_x=table.sigma_x)
    ll_t = model_t.log_likelihood(scan, poses)
    ll_s = many8._score(scan, mean_s, var_s, 8, None, None)
    # at the true pose within 0.1 nats per beam; the ranking of the poses around it the same
    assert float((ll_t[0] - ll_s[0]).abs()) / scan.num_beams < 0.1, (ll_t, ll_s)
    assert torch.equal(torch.argsort(ll_t), torch.argsort(ll_s)), (ll_t, ll_s)
    with pytest.raises(ValueError, match="sigma_x"):
        GBPModel(model.caster, moments=table, sigma_x=(0.1, 0.1, 0.02))


def test_max_range_readings_drop_equals_removing_them():
    model, scan, poses = _scan_and_poses()
    r = scan.ranges.clone()
    r[[3, 9, 20]] = math.inf
    with_max = LaserScan(r, scan.angles, scan.range_min, scan.range_max)
    drop = GBPModel(model.caster, samples=8, max_range_readings="drop")
    r_nan = r.clone()
    r_nan[[3, 9, 20]] = math.nan
    torch.testing.assert_close(drop.log_likelihood(with_max, poses),
                               drop.log_likelihood(LaserScan(r_nan, scan.angles, scan.range_min, scan.range_max),
                                                   poses), rtol=1e-12, atol=1e-10)
    assert not torch.allclose(model.log_likelihood(with_max, poses), drop.log_likelihood(with_max, poses))


def test_predict_state_space_smoother_equals_dense():
    model, scan, poses = _scan_and_poses(num_beams=41)
    a = beam_angles(41, math.pi, dtype=torch.float64)  # 180 degrees: exact for the state space
    test = torch.cat([0.5 * (a[1:] + a[:-1]), a[:3]])
    mean_ss, var_ss = model.predict(poses, a, test)
    dense = GBPModel(model.caster, samples=8, solver="covariance")
    mean_d, var_d = dense.predict(poses, a, test)
    torch.testing.assert_close(mean_ss, mean_d, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(var_ss, var_d, rtol=1e-7, atol=1e-10)


def test_short_outlier_component_is_normalised_and_helps_short_readings():
    model, scan, poses = _scan_and_poses()
    short = GBPModel(model.caster, samples=8, outlier_probability=0.1, outlier_short_fraction=0.6,
                     outlier_short_rate=1.5)
    z = torch.linspace(0, 60, 300001, dtype=torch.float64)
    for mu, v in ((2.0, 0.01), (0.3, 0.25), (4.0, 4.0)):
        _, lp = short.outlier_log_densities(z[None], torch.full((1, z.numel()), mu, dtype=torch.float64),
                                            torch.full((1, z.numel()), v, dtype=torch.float64), 5.0)
        assert float(torch.trapezoid(lp.exp()[0], z)) == pytest.approx(1.0, abs=1e-6)
    uniform = GBPModel(model.caster, samples=8, outlier_probability=0.1)
    bad = _corrupt(scan, [7, 8, 9], 0.2)  # an unmapped obstacle in front of the wall
    assert float(short.log_likelihood(bad, poses[:1])) > float(uniform.log_likelihood(bad, poses[:1])) + 3.0


def test_effective_beams_tempers_the_point_likelihood(tmp_path):
    """``effective_beams = N``: log_likelihood is ``min(1, N / n)`` times the density's (n the
    scored beams), saved and reloaded; the fit's objective and the responsibilities are not
    tempered; bad values are rejected by name."""
    model, scan, poses = _scan_and_poses(num_beams=31)
    base = model.log_likelihood(scan, poses)
    tempered = GBPModel(model.caster, samples=8, effective_beams=6.0)
    assert float(tempered.tempering(scan)) == pytest.approx(6.0 / 31)
    torch.testing.assert_close(tempered.log_likelihood(scan, poses), base * (6.0 / 31))
    # fewer scored beams (NaN = REP-117 invalid): a larger power, still the same N_eff
    r = scan.ranges.clone()
    r[:7] = float("nan")
    short = LaserScan(r, scan.angles, scan.range_min, scan.range_max)
    torch.testing.assert_close(tempered.log_likelihood(short, poses), model.log_likelihood(short, poses) * (6.0 / 24))
    # per-pose scans: one power per row
    rows = LaserScan(torch.stack([scan.ranges, r]), scan.angles, scan.range_min, scan.range_max)
    torch.testing.assert_close(tempered.tempering(rows), torch.tensor([6.0 / 31, 6.0 / 24], dtype=torch.float64))
    # never above the density: N_eff >= n leaves it unchanged
    torch.testing.assert_close(GBPModel(model.caster, samples=8, effective_beams=100.0).log_likelihood(scan, poses),
                               base)
    assert torch.equal(tempered.outlier_responsibilities(scan, poses), model.outlier_responsibilities(scan, poses))
    path = tmp_path / "tempered.json"
    tempered.save(path)
    loaded = GBPModel.load(path, model.caster)
    assert loaded.effective_beams == 6.0 and loaded.config == tempered.config
    torch.testing.assert_close(loaded.log_likelihood(scan, poses), tempered.log_likelihood(scan, poses))
    assert model.effective_beams is None and "effective_beams=6" in repr(tempered)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="effective_beams"):
            GBPModel(model.caster, effective_beams=bad)


def test_unknown_cells_mixture_is_the_two_hypotheses():
    """``unknown_cells="mixture"``: log p = log(p_free / 2 + p_occupied / 2) with the moment tables
    of the map with unknown cells free and occupied; it keeps a pose next to an unobserved gap in
    a wall (the truth, where the scan sees the wall) from being penalised by the leaking casts."""
    from gbptorch.maps.grid import OccupancyGrid

    base = small_test_grid()
    occ = base.occupied.clone()
    unknown = torch.zeros_like(occ)
    unknown[20:32, 45:78] = True      # an unobserved 0.6 m x 1.65 m block of the room ...
    occ[20:32, 45:78] = False
    occ[20:32, 44] = True             # ... behind a wall with a gap that was never seen
    unknown[24:28, 44] = True
    occ[24:28, 44] = False
    grid = OccupancyGrid.from_occupancy(occ, base.resolution, origin=base.origin, unknown=unknown, name="gap")
    sx = (0.05, 0.05, 0.02)
    tables = dict(theta_bins=180)
    mix = GBPModel(BruteForceCaster(grid, 5.0), samples=8, sigma_x=sx, moments="table", moment_table=tables,
                   unknown_cells="mixture")
    free = GBPModel(BruteForceCaster(grid, 5.0), samples=8, sigma_x=sx, moments="table", moment_table=tables)
    occupied = GBPModel(BruteForceCaster(grid, 5.0, unknown_is_occupied=True), samples=8, sigma_x=sx,
                        moments="table", moment_table=tables)
    assert mix.unknown_table(False).unknown_is_occupied is False and mix.unknown_table(True).unknown_is_occupied
    assert mix.unknown_table(False) is mix.moment_table
    angles = beam_angles(61, 1.5 * math.pi, dtype=torch.float64)
    true = torch.tensor([[1.45, 0.95, 0.0]], dtype=torch.float64)   # 0.25 m in front of the gap
    g = torch.Generator().manual_seed(0)
    seen = BruteForceCaster(grid, 5.0, unknown_is_occupied=True).cast(true, angles)[0]  # the wall is there
    scan = LaserScan(seen + 0.01 * torch.randn(seen.shape, generator=g, dtype=torch.float64), angles, 0.02, 5.0)
    poses = torch.cat([true, true + torch.tensor([[0.0, 0.4, 0.0]], dtype=torch.float64)])
    lf, lo, lm = free.log_likelihood(scan, poses), occupied.log_likelihood(scan, poses), mix.log_likelihood(scan, poses)
    torch.testing.assert_close(lm, torch.logaddexp(lf, lo) - math.log(2.0))
    assert float(lo[0] - lf[0]) > 5.0        # the leaking casts cost the true pose under "free"
    assert float(lm[0]) >= float(lo[0]) - math.log(2.0)
    # config round trip and argument checks
    assert mix.config["unknown_cells"] == "mixture" and "unknown_cells='mixture'" in repr(mix)
    with pytest.raises(ValueError, match="unknown_cells"):
        GBPModel(BruteForceCaster(grid, 5.0), unknown_cells="occupied")
    with pytest.raises(ValueError, match="moments='table'"):
        GBPModel(BruteForceCaster(grid, 5.0), unknown_cells="mixture")
    with pytest.raises(ValueError, match="keyword arguments"):
        GBPModel(BruteForceCaster(grid, 5.0), sigma_x=sx, moments=mix.moment_table, unknown_cells="mixture")
