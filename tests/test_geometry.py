"""SE(2) geometry (gbptorch.geometry)."""

from __future__ import annotations

import math

import pytest
import torch

from gbptorch.geometry import circular_mean, compose, inverse, relative, sensor_to_world, transform_points, wrap_angle


def _poses(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g, dtype=dtype)
    p[:, :2] = (p[:, :2] - 0.5) * 20
    p[:, 2] = (p[:, 2] - 0.5) * 2 * math.pi
    return p


def test_wrap_angle_range_and_endpoints():
    x = torch.linspace(-20, 20, 4001, dtype=torch.float64)
    w = wrap_angle(x)
    assert bool((w >= -math.pi).all()) and bool((w < math.pi).all())
    torch.testing.assert_close(torch.sin(w), torch.sin(x))
    torch.testing.assert_close(torch.cos(w), torch.cos(x))
    for dtype in (torch.float32, torch.float64):
        ends = wrap_angle(torch.tensor([math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0], dtype=dtype))
        assert ends.tolist() == pytest.approx([-math.pi] * 4 + [0.0], abs=1e-6)
        assert bool((ends < math.pi).all()) and bool((ends >= -math.pi).all())
    # just below -pi wraps to just below +pi, never to +pi itself
    below = wrap_angle(torch.tensor([-math.pi - 1e-12], dtype=torch.float64))
    assert math.pi - 1e-9 < below.item() < math.pi
    # float32: the result stays inside [float32(-pi), float32(pi)) for inputs around +-pi
    pi32 = torch.tensor(math.pi, dtype=torch.float32)
    x32 = torch.tensor([-math.pi - 1e-3, -math.pi, math.pi, math.pi + 1e-6], dtype=torch.float32)
    x32 = torch.cat([x32, torch.nextafter(pi32, torch.tensor(0.0))[None], -torch.nextafter(pi32, torch.tensor(4.0))[None]])
    w32 = wrap_angle(x32)
    assert bool((w32 < pi32).all()) and bool((w32 >= -pi32).all())


def test_compose_example_and_identity():
    a = torch.tensor([1.0, 0.0, math.pi / 2], dtype=torch.float64)
    b = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(compose(a, b), torch.tensor([1.0, 1.0, math.pi / 2], dtype=torch.float64))
    p = _poses(50)
    zero = torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(compose(p, zero), p)
    torch.testing.assert_close(compose(zero, p), p)


def test_inverse_round_trip_and_relative():
    a, b = _poses(100, 0), _poses(100, 1)
    zero = torch.zeros(100, 3, dtype=torch.float64)
    for left in (compose(a, inverse(a)), compose(inverse(a), a)):
        torch.testing.assert_close(left[:, :2], zero[:, :2], atol=1e-12, rtol=0)
        torch.testing.assert_close(torch.sin(left[:, 2]), zero[:, 2], atol=1e-12, rtol=0)
    torch.testing.assert_close(inverse(inverse(a)), a)
    r = relative(a, b)
    back = compose(a, r)
    torch.testing.assert_close(back[:, :2], b[:, :2])
    torch.testing.assert_close(wrap_angle(back[:, 2] - b[:, 2]), zero[:, 2], atol=1e-12, rtol=0)
    # associativity
    c = _poses(100, 2)
    l, rr = compose(compose(a, b), c), compose(a, compose(b, c))
    torch.testing.assert_close(l[:, :2], rr[:, :2])
    torch.testing.assert_close(wrap_angle(l[:, 2] - rr[:, 2]), zero[:, 2], atol=1e-12, rtol=0)


def test_transform_points_matches_compose():
    p = _poses(30)
    pts = (torch.rand(30, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64) - 0.5) * 4
    out = transform_points(p, pts)
    as_pose = torch.cat([pts, torch.zeros(30, 1, dtype=torch.float64)], dim=-1)
    torch.testing.assert_close(out, compose(p, as_pose)[:, :2])
    # (2, 0) seen from (1, 1, pi/2) is (1, 3)
    one = transform_points(torch.tensor([1.0, 1.0, math.pi / 2]), torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(one, torch.tensor([1.0, 3.0]))
    # one pose, many points (broadcast over a leading points dimension)
    many = transform_points(p[0], pts)
    torch.testing.assert_close(many, transform_points(p[0].expand(30, 3), pts))


def test_batched_equals_looped():
    a = _poses(4 * 5, 0).reshape(4, 5, 3)
    b = _poses(4 * 5, 1).reshape(4, 5, 3)
    pts = _poses(4 * 5, 2)[:, :2].reshape(4, 5, 2)
    batched_c, batched_i, batched_t = compose(a, b), inverse(a), transform_points(a, pts)
    for i in range(4):
        for j in range(5):
            torch.testing.assert_close(batched_c[i, j], compose(a[i, j], b[i, j]))
            torch.testing.assert_close(batched_i[i, j], inverse(a[i, j]))
            torch.testing.assert_close(batched_t[i, j], transform_points(a[i, j], pts[i, j]))
    # broadcasting one pose against a batch
    torch.testing.assert_close(compose(a[0, 0], b), compose(a[0, 0].expand_as(b), b))


def test_shape_errors():
    with pytest.raises(ValueError, match="3"):
        compose(torch.zeros(2), torch.zeros(3))
    with pytest.raises(ValueError, match="2"):
        transform_points(torch.zeros(3), torch.zeros(3))


def test_sensor_to_world():
    robots = _poses(10)
    assert sensor_to_world(robots, None) is robots
    torch.testing.assert_close(sensor_to_world(robots, torch.zeros(3)), robots)
    off = torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)
    s = sensor_to_world(robots, off)
    torch.testing.assert_close(s[:, :2], robots[:, :2] + 0.2 * torch.stack([robots[:, 2].cos(), robots[:, 2].sin()], -1))


def test_circular_mean_across_pi():
    a = torch.tensor([math.pi - 0.1, -math.pi + 0.1], dtype=torch.float64)
    m = circular_mean(a)
    assert abs(abs(m.item()) - math.pi) < 1e-9  # mean at +-pi, wrapped to -pi
    assert -math.pi <= m.item() < math.pi
    b = torch.tensor([math.pi - 0.1, -math.pi + 0.3], dtype=torch.float64)
    assert circular_mean(b).item() == pytest.approx(-math.pi + 0.1)
    w = torch.tensor([3.0, 1.0], dtype=torch.float64)
    c = torch.tensor([0.2, -0.2], dtype=torch.float64)
    expected = math.atan2(3 * math.sin(0.2) - math.sin(0.2), 3 * math.cos(0.2) + math.cos(0.2))
    assert circular_mean(c, w).item() == pytest.approx(expected)
    # along a dimension, batched
    batch = torch.stack([a, c])
    torch.testing.assert_close(circular_mean(batch, dim=-1), torch.stack([circular_mean(a), circular_mean(c)]))
