import math

import torch

from gbptorch.models import UniformModel
from gbptorch.scans import LaserScan
from gbptorch.testing import BaseMeasurementModelTestCase


class TestUniformModel(BaseMeasurementModelTestCase):
    peaks_at_true_pose = False

    def create_model(self, grid, dtype, device):
        return UniformModel().to(device)


def test_value_is_minus_valid_beams_log_range_max():
    scan = LaserScan(torch.tensor([1.0, math.nan, math.inf, -math.inf, 0.01, 2.0]),
                     torch.linspace(-1, 1, 6), range_min=0.05, range_max=8.0)
    ll = UniformModel().log_likelihood(scan, torch.randn(4, 3))
    torch.testing.assert_close(ll, torch.full((4,), -3 * math.log(8.0)))
    ll = UniformModel(range_max=2.0).log_likelihood(scan, torch.randn(2, 3, dtype=torch.float64))
    assert ll.dtype == torch.float64
    torch.testing.assert_close(ll, torch.full((2,), -3 * math.log(2.0), dtype=torch.float64))


def test_per_pose_scans_count_their_own_valid_beams():
    r = torch.tensor([[1.0, 2.0, 3.0], [1.0, math.nan, 3.0]])
    scan = LaserScan(r, torch.tensor([-0.1, 0.0, 0.1]), 0.0, 10.0)
    ll = UniformModel().log_likelihood(scan, torch.zeros(2, 3))
    torch.testing.assert_close(ll, torch.tensor([-3.0, -2.0]) * math.log(10.0))
