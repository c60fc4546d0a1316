"""LaserScan with ROS REP 117 semantics (gbptorch.scans)."""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.scans import LaserScan, beam_angles

INF, NAN = float("inf"), float("nan")


def _scan(ranges, range_min=0.1, range_max=10.0):
    r = torch.tensor(ranges, dtype=torch.float32)
    return LaserScan(r, beam_angles(r.shape[-1]), range_min, range_max)


def test_rep117_masks():
    s = _scan([1.0, NAN, INF, -INF, 0.05, 12.0, 10.0, 0.1])
    assert s.valid.tolist() == [True, False, True, False, False, True, True, True]
    assert s.is_max.tolist() == [False, False, True, False, False, True, True, False]
    assert s.is_hit.tolist() == [True, False, False, False, False, False, False, True]
    clean = s.clean_ranges
    assert clean.tolist() == pytest.approx([1.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 0.1])
    assert bool(torch.isfinite(clean).all())
    # -inf and too-close readings are never turned into max-range readings
    assert not bool((s.is_max & ~s.valid).any())


def test_masks_batched():
    r = torch.tensor([[1.0, NAN, INF], [0.01, 2.0, 20.0]])
    s = LaserScan(r, torch.tensor([-0.5, 0.0, 0.5]), 0.05, 10.0)
    assert s.batch_shape == (2,) and len(s) == 2 and s.num_beams == 3
    assert s.valid.tolist() == [[True, False, True], [False, True, True]]
    assert s.is_max.tolist() == [[False, False, True], [False, False, True]]
    assert s[1].ranges.tolist() == pytest.approx([0.01, 2.0, 20.0])


@pytest.mark.parametrize("ranges,angles,match", [
    ([1.0, 2.0, 3.0], [0.0, 0.1], "differ in length"),
    ([[1.0, 2.0]], [0.0, 0.1, 0.2], "differ in length"),
    ([], [], "empty"),
    ([1.0, 2.0, 3.0], [0.0, 0.2, 0.1], "increasing"),
    ([1.0, 2.0, 3.0], [0.0, 0.1, 0.1], "increasing"),
    ([1.0, 2.0], [[0.0, 0.1]], "1-D"),
    ([1.0, 2.0], [0.0, NAN], "finite"),
])
def test_bad_shapes_raise(ranges, angles, match):
    with pytest.raises(ValueError, match=match):
        LaserScan(torch.tensor(ranges), torch.tensor(angles), 0.0, 10.0)


def test_bad_limits_raise():
    with pytest.raises(ValueError):
        LaserScan(torch.ones(2), torch.tensor([0.0, 1.0]), 0.0, INF)
    with pytest.raises(ValueError):
        LaserScan(torch.ones(2), torch.tensor([0.0, 1.0]), 5.0, 4.0)


def test_beam_angles():
    a = beam_angles(181, math.pi, dtype=torch.float64)
    assert a[0].item() == pytest.approx(-math.pi / 2) and a[-1].item() == pytest.approx(math.pi / 2)
    torch.testing.assert_close(a[1:] - a[:-1], torch.full((180,), math.pi / 180, dtype=torch.float64))
    assert beam_angles(1).tolist() == [0.0]
    with pytest.raises(ValueError):
        beam_angles(0)


@pytest.mark.parametrize("b,k", [(181, 31), (181, 61), (180, 31), (10, 2), (10, 10), (7, 1)])
def test_subsample_even_and_keeps_ends(b, k):
    r = torch.arange(b, dtype=torch.float32)[None].repeat(3, 1) * 0.01 + 1.0
    s = LaserScan(r, beam_angles(b, dtype=torch.float64), 0.0, 30.0)
    sub = s.subsample(k)
    assert sub.num_beams == k and sub.ranges.shape == (3, k)
    if k > 1:
        assert sub.angles[0] == s.angles[0] and sub.angles[-1] == s.angles[-1]
        step = (b - 1) / (k - 1)
        idx = torch.round((sub.angles - s.angles[0]) / (s.angles[1] - s.angles[0])).long()
        expected = torch.tensor([round(i * step) for i in range(k)])
        assert (idx - expected).abs().max() <= 1
        gaps = idx[1:] - idx[:-1]
        assert int(gaps.max() - gaps.min()) <= 1  # evenly spaced
        assert bool((gaps > 0).all())
    torch.testing.assert_close(sub.ranges, s.ranges[..., idx] if k > 1 else sub.ranges)
    with pytest.raises(ValueError):
        s.subsample(b + 1)
    with pytest.raises(ValueError):
        s.subsample(0)
