import math

import pytest
import torch

from gbptorch.geometry import wrap_angle
from gbptorch.models import LandmarkModel, LandmarkObservation
from gbptorch.testing import BaseMeasurementModelTestCase, torch_threads

LANDMARKS = torch.tensor([[0.0, 0.0, 1.0], [3.0, 0.5, 2.0], [1.5, 2.5, 3.0], [-1.0, 2.0, 4.0], [2.5, -1.0, 5.0]])


def observe(pose, landmarks=LANDMARKS, noise=(0.05, 0.02, 0.05), seed=0, dtype=torch.float64):
    """Noisy (range, bearing, signature) of every landmark from a robot pose (3,)."""
    g = torch.Generator().manual_seed(seed)
    lm = landmarks.double()
    dx, dy = lm[:, 0] - pose[0], lm[:, 1] - pose[1]
    n = torch.randn(3, lm.shape[0], generator=g, dtype=torch.float64)
    r = torch.hypot(dx, dy) + noise[0] * n[0]
    phi = wrap_angle(torch.atan2(dy, dx) - pose[2] + noise[1] * n[1])
    s = lm[:, 2] + noise[2] * n[2]
    return LandmarkObservation(r.to(dtype), phi.to(dtype), torch.arange(lm.shape[0]), s.to(dtype))


class _LandmarkCase(BaseMeasurementModelTestCase):
    rep117 = False
    rtol32, atol32 = 1e-5, 1e-3

    def create_scan(self, grid, pose, dtype, device, seed=0):
        return observe(pose.double(), seed=seed, dtype=dtype).to(device=device)

    def stack_observations(self, observations):
        o = observations[0]
        return LandmarkObservation(torch.stack([x.ranges for x in observations]),
                                   torch.stack([x.bearings for x in observations]), o.correspondences,
                                   torch.stack([x.signatures for x in observations]))

    def set_beams(self, obs, index, value):
        r = obs.ranges.clone()
        r[..., index] = value
        return LandmarkObservation(r, obs.bearings, obs.correspondences, obs.signatures)

    def num_features(self, obs):
        return obs.num_features


class TestLandmarkModel(_LandmarkCase):
    def create_model(self, grid, dtype, device):
        return LandmarkModel(LANDMARKS, sigma_r=0.05, sigma_phi=0.02, sigma_s=0.05).to(device)


class TestLandmarkModelFalsePositives(_LandmarkCase):
    def create_model(self, grid, dtype, device):
        return LandmarkModel(LANDMARKS, sigma_r=0.05, sigma_phi=0.02, sigma_s=0.05, z_det=0.9, r_max=6.0,
                             signature_range=(0.0, 6.0)).to(device)


def test_density_integrates_to_one_over_range_and_bearing():
    pose = torch.tensor([[0.3, -0.2, 2.9]], dtype=torch.float64)
    nr, nphi = 600, 600
    r_max = 8.0
    for model in (LandmarkModel(LANDMARKS, sigma_r=0.2, sigma_phi=0.15, sigma_s=None),
                  LandmarkModel(LANDMARKS, sigma_r=0.2, sigma_phi=0.15, sigma_s=None, z_det=0.7, r_max=r_max)):
        model = model.double()
        r_hat = model.predict(pose, torch.arange(LANDMARKS.shape[0]))[0][0]
        for j in range(LANDMARKS.shape[0]):
            if float(r_hat[j]) < 5 * 0.2:
                continue  # the range Gaussian's mass below r = 0 is not negligible (documented)
            # midpoint rule on [0, r_max] x [-pi, pi)
            r = (torch.arange(nr, dtype=torch.float64) + 0.5) * (r_max / nr)
            phi = -math.pi + (torch.arange(nphi, dtype=torch.float64) + 0.5) * (2 * math.pi / nphi)
            rr, pp = torch.meshgrid(r, phi, indexing="ij")
            obs = LandmarkObservation(rr.reshape(-1), pp.reshape(-1), torch.full((nr * nphi,), j))
            with torch_threads(1):
                lp = model.observation_log_density(obs, pose)[0]
            total = float(lp.exp().sum()) * (r_max / nr) * (2 * math.pi / nphi)
            print("landmark", j, "z_det", float(model.z_det), "integral - 1 =", total - 1.0)
            assert abs(total - 1.0) < 1e-4, (j, total)


def test_density_with_signature_integrates_to_one():
    pose = torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)
    model = LandmarkModel(LANDMARKS, sigma_r=0.3, sigma_phi=0.2, sigma_s=0.4, z_det=0.8, r_max=6.0,
                          signature_range=(0.0, 6.0)).double()
    n = 120
    r = (torch.arange(n, dtype=torch.float64) + 0.5) * (6.0 / n)
    phi = -math.pi + (torch.arange(n, dtype=torch.float64) + 0.5) * (2 * math.pi / n)
    s = (torch.arange(n, dtype=torch.float64) + 0.5) * (6.0 / n)
    rr, pp, ss = torch.meshgrid(r, phi, s, indexing="ij")
    obs = LandmarkObservation(rr.reshape(-1), pp.reshape(-1), torch.full((n ** 3,), 1), ss.reshape(-1))
    total = float(model.observation_log_density(obs, pose)[0].exp().sum()) * (6.0 / n) * (2 * math.pi / n) * (6.0 / n)
    print("with signature: integral - 1 =", total - 1.0)
    assert abs(total - 1.0) < 2e-3, total


def test_bearing_wraps_across_pi():
    lm = torch.tensor([[-2.0, 0.0, 0.0]])  # straight behind: phi_hat = ±pi
    model = LandmarkModel(lm, sigma_r=0.1, sigma_phi=0.05, sigma_s=None).double()
    pose = torch.zeros(1, 3, dtype=torch.float64)
    a = model.log_likelihood(LandmarkObservation(torch.tensor([2.0]), torch.tensor([math.pi - 0.01]),
                                                 torch.tensor([0])), pose)
    b = model.log_likelihood(LandmarkObservation(torch.tensor([2.0]), torch.tensor([-math.pi + 0.01]),
                                                 torch.tensor([0])), pose)
    best = model.log_likelihood(LandmarkObservation(torch.tensor([2.0]), torch.tensor([-math.pi]),
                                                    torch.tensor([0])), pose)
    torch.testing.assert_close(a, b)
    expect = -0.5 * (0.01 / 0.05) ** 2 - math.log(0.1) - math.log(0.05) - math.log(2 * math.pi)
    torch.testing.assert_close(a, torch.tensor([expect], dtype=torch.float64))
    assert float(best) > float(a)


def test_likelihood_grid_peaks_at_true_pose():
    true = torch.tensor([1.0, 0.8, -2.5], dtype=torch.float64)
    model = LandmarkModel(LANDMARKS, sigma_r=0.05, sigma_phi=0.02, sigma_s=0.05).double()
    obs = observe(true, noise=(0.0, 0.0, 0.0))
    d = torch.linspace(-0.2, 0.2, 9, dtype=torch.float64)
    gx, gy, gt = torch.meshgrid(d, d, d, indexing="ij")
    poses = true + torch.stack([gx, gy, gt], -1).reshape(-1, 3)
    ll = model.log_likelihood(obs, poses)
    assert torch.allclose(poses[int(torch.argmax(ll))], true)


def test_bad_inputs():
    with pytest.raises(ValueError):
        LandmarkModel(torch.zeros(0, 3))
    with pytest.raises(ValueError):
        LandmarkModel(LANDMARKS, z_det=0.5)  # needs r_max
    with pytest.raises(ValueError):
        LandmarkModel(LANDMARKS, z_det=0.5, r_max=5.0)  # needs a signature range
    model = LandmarkModel(LANDMARKS)
    with pytest.raises(ValueError):
        model.log_likelihood(LandmarkObservation(torch.ones(1), torch.zeros(1), torch.tensor([7])), torch.zeros(1, 3))
    with pytest.raises(ValueError):
        LandmarkObservation(torch.ones(2), torch.zeros(3), torch.tensor([0, 1]))
    ignored = LandmarkObservation(torch.ones(2), torch.zeros(2), torch.tensor([-1, 0]))
    only = LandmarkObservation(torch.ones(1), torch.zeros(1), torch.tensor([0]))
    torch.testing.assert_close(model.log_likelihood(ignored, torch.zeros(3, 3)), model.log_likelihood(only, torch.zeros(3, 3)))
