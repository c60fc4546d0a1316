"""Tests for gbptorch.gp.kernels: GPyTorch's shipped kernel test base, closed forms computed in
numpy float64, positive definiteness on the full circle, wrap-around continuity, gradients."""

from __future__ import annotations

import math
import unittest

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase

from gbptorch.gp.kernels import AngularMaternKernel, AngularRBFKernel, angular_sq_dist

DT = torch.float64


# --------------------------------------------------------------------------------------------
# GPyTorch's base kernel test case (batch == looped, diag, active_dims, getitem, pickle, dtype)
# --------------------------------------------------------------------------------------------
def _make_base_case(name, factory):
    class _Case(BaseKernelTestCase, unittest.TestCase):
        seed = 0

        def create_kernel_no_ard(self, **kwargs):
            return factory(**kwargs)

        def create_kernel_ard(self, num_dims, **kwargs):
            return factory(ard_num_dims=num_dims, **kwargs)

    _Case.__name__ = _Case.__qualname__ = name
    return _Case


for _nu in (0.5, 1.5, 2.5):
    for _dist in ("chordal", "arc"):
        _n = f"TestAngularMatern{int(2 * _nu)}Half{_dist.capitalize()}Base"
        globals()[_n] = _make_base_case(
            _n, lambda _nu=_nu, _dist=_dist, **kw: AngularMaternKernel(nu=_nu, distance=_dist, **kw)
        )
for _dist in ("chordal", "arc"):
    _n = f"TestAngularRBF{_dist.capitalize()}Base"
    globals()[_n] = _make_base_case(_n, lambda _dist=_dist, **kw: AngularRBFKernel(distance=_dist, **kw))
del _n, _nu, _dist


# --------------------------------------------------------------------------------------------
# Independent numpy float64 reference
# --------------------------------------------------------------------------------------------
def np_dist(a, b, distance):
    """Per-dimension angular distance, n x m x d, written from the definitions."""
    delta = a[:, None, :] - b[None, :, :]
    if distance == "chordal":
        return 2.0 * np.abs(np.sin(delta / 2.0))
    r = np.mod(np.abs(delta), 2 * np.pi)
    return np.where(r <= np.pi, r, 2 * np.pi - r)


def np_kernel(a, b, ls, kind, distance):
    D = np.sqrt(np.sum((np_dist(a, b, distance) / np.asarray(ls)) ** 2, axis=-1))
    if kind == "rbf":
        return np.exp(-0.5 * D**2)
    if kind == 0.5:
        return np.exp(-D)
    if kind == 1.5:
        return (1 + np.sqrt(3) * D) * np.exp(-np.sqrt(3) * D)
    return (1 + np.sqrt(5) * D + 5.0 * D**2 / 3.0) * np.exp(-np.sqrt(5) * D)


def make(kind, distance, **kw):
    if kind == "rbf":
        return AngularRBFKernel(distance=distance, **kw).to(DT)
    return AngularMaternKernel(nu=kind, distance=distance, **kw).to(DT)


KINDS = [0.5, 1.5, 2.5, "rbf"]
DISTANCES = ["chordal", "arc"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize("d", [1, 2])
def test_closed_form_float64(kind, distance, d):
    g = torch.Generator().manual_seed(1)
    # angles over several turns, so the wrap-around is exercised
    a = (torch.rand(17, d, generator=g, dtype=DT) - 0.5) * 6 * math.pi
    b = (torch.rand(11, d, generator=g, dtype=DT) - 0.5) * 6 * math.pi
    ls = [0.3, 1.7][:d]
    k = make(kind, distance, ard_num_dims=d)
    k.lengthscale = torch.tensor(ls, dtype=DT)
    ref = np_kernel(a.numpy(), b.numpy(), ls, kind, distance)
    got = k(a, b).to_dense().detach().numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
    # diag (x1 = x2 and x1 != x2)
    np.testing.assert_allclose(k(a, diag=True).detach().numpy(), np.ones(17), rtol=1e-14)
    a2 = a[:11] + 0.1
    got_diag = k(a2, b, diag=True).detach().numpy()
    np.testing.assert_allclose(got_diag, np.diag(np_kernel(a2.numpy(), b.numpy(), ls, kind, distance)), rtol=1e-12)


def test_matern52_formula_points():
    """A few hand-computed values of (1 + sqrt5 D + 5/3 D^2) exp(-sqrt5 D)."""
    k = make(2.5, "arc")
    k.lengthscale = 0.5
    x = torch.tensor([[0.0], [0.25], [math.pi]], dtype=DT)
    K = k(x).to_dense().detach()
    for i, j, dist in [(0, 1, 0.25), (0, 2, math.pi), (1, 2, math.pi - 0.25)]:
        D = dist / 0.5
        assert K[i, j].item() == pytest.approx((1 + math.sqrt(5) * D + 5 * D * D / 3) * math.exp(-math.sqrt(5) * D), rel=1e-13)


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
def test_arc_equals_gpytorch_matern_within_half_circle(nu):
    """For |a - b| < pi the arc distance is |a - b|: identical to GPyTorch's Euclidean Matérn."""
    g = torch.Generator().manual_seed(2)
    x = (torch.rand(40, 1, generator=g, dtype=DT) - 0.5) * 0.99 * math.pi  # in (-pi/2, pi/2)
    ours = make(nu, "arc")
    ref = gpytorch.kernels.MaternKernel(nu=nu).to(DT)
    ours.lengthscale = ref.lengthscale = 0.4
    torch.testing.assert_close(ours(x).to_dense(), ref(x).to_dense(), rtol=1e-10, atol=1e-12)
    rbf, ref_rbf = make("rbf", "arc"), gpytorch.kernels.RBFKernel().to(DT)
    rbf.lengthscale = ref_rbf.lengthscale = 0.4
    torch.testing.assert_close(rbf(x).to_dense(), ref_rbf(x).to_dense(), rtol=1e-10, atol=1e-12)


def test_scale_kernel_and_batched_lengthscales():
    k = gpytorch.kernels.ScaleKernel(AngularMaternKernel(batch_shape=torch.Size([4])), batch_shape=torch.Size([4])).to(DT)
    k.outputscale = torch.arange(1, 5, dtype=DT)
    k.base_kernel.lengthscale = torch.linspace(0.1, 1.0, 4, dtype=DT).view(4, 1, 1)
    x = torch.linspace(-1, 1, 9, dtype=DT).unsqueeze(-1)
    K = k(x).to_dense().detach()
    assert K.shape == (4, 9, 9)
    for i in range(4):
        ref = (i + 1) * np_kernel(x.numpy(), x.numpy(), [k.base_kernel.lengthscale[i, 0, 0].item()], 2.5, "chordal")
        np.testing.assert_allclose(K[i].numpy(), ref, rtol=1e-12)


def test_last_dim_is_batch():
    k = make(2.5, "chordal", ard_num_dims=2)
    k.lengthscale = torch.tensor([0.5, 2.0], dtype=DT)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(6, 2, generator=g, dtype=DT) * 6
    with pytest.warns(DeprecationWarning):
        K = k(x, last_dim_is_batch=True).to_dense().detach()
    assert K.shape == (2, 6, 6)
    for j, ls in enumerate([0.5, 2.0]):
        np.testing.assert_allclose(K[j].numpy(), np_kernel(x[:, j : j + 1].numpy(), x[:, j : j + 1].numpy(), [ls], 2.5, "chordal"), rtol=1e-12)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        AngularMaternKernel(nu=2.0)
    with pytest.raises(ValueError):
        AngularRBFKernel(distance="euclid")
    with pytest.raises(RuntimeError):
        angular_sq_dist(torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(1, 2))


# --------------------------------------------------------------------------------------------
# Positive definiteness on the full circle
# --------------------------------------------------------------------------------------------
N_GRID = 720
GRID = torch.linspace(-math.pi, math.pi, N_GRID + 1, dtype=DT)[:-1].unsqueeze(-1)  # 0.5 deg


def circle_eigenvalues(kind, distance, ls):
    """Exact eigenvalues of the kernel matrix on the uniform grid.

    The matrix is symmetric circulant (checked), so its eigenvalues are the real DFT of its first
    row -- O(n log n) instead of a dense eigen-decomposition.
    """
    k = make(kind, distance)
    k.lengthscale = ls
    with torch.no_grad():
        K = k(GRID).to_dense()
    for shift in (1, 7, N_GRID // 2):  # circulant: row i is row 0 rolled by i
        torch.testing.assert_close(K[shift], torch.roll(K[0], shift), rtol=0, atol=1e-12)
    return torch.fft.fft(K[0]).real.sort().values, K


def rel_min_eig(kind, distance, ls):
    ev, _ = circle_eigenvalues(kind, distance, ls)
    return (ev[0] / ev[-1]).item()


@pytest.mark.parametrize("kind,distance,ls", [(2.5, "chordal", 2.0), (2.5, "arc", 2.0), ("rbf", "arc", 1.0)])
def test_circulant_eigenvalues_match_dense(kind, distance, ls):
    ev, K = circle_eigenvalues(kind, distance, ls)
    dense = torch.linalg.eigvalsh(K)
    torch.testing.assert_close(ev, dense, rtol=0, atol=1e-10 * dense[-1].item())


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("ls", [0.05, 0.5, 2.0, 5.0])
def test_chordal_positive_definite_on_full_circle(kind, ls):
    # PD in exact arithmetic; allow round-off of 1e-10 * n relative to the largest eigenvalue.
    assert rel_min_eig(kind, "chordal", ls) > -1e-10 * N_GRID


@pytest.mark.parametrize("kind,ls", [(2.5, 1.0), (2.5, 2.0), (1.5, 2.0), ("rbf", 1.0), ("rbf", 2.0)])
def test_arc_not_positive_definite_for_long_lengthscales(kind, ls):
    """The paper's arc-length Matérn 5/2 / 3/2 and SE are indefinite on the full circle.

    Measured relative minimum eigenvalues (720-point grid): Matérn 5/2 l = 1: -2.0e-4,
    l = 2: -4.9e-3; Matérn 3/2 l = 2: -2.5e-3; SE l = 1: -4.1e-4, l = 2: -2.6e-2 -- far outside
    round-off (~1e-16), while chordal stays >= -1e-15.
    """
    assert rel_min_eig(kind, "arc", ls) < -1e-5


@pytest.mark.parametrize("ls", [0.1, 1.0, 5.0])
def test_arc_exponential_is_positive_definite(ls):
    """Exception: Matérn 1/2 (exponential) of the arc length IS PD on the circle (Gneiting 2013)."""
    assert rel_min_eig(0.5, "arc", ls) > 0


def test_chordal_2d_torus_positive_definite():
    az = torch.linspace(-math.pi, math.pi, 37, dtype=DT)[:-1]
    el = torch.linspace(-math.pi, math.pi, 13, dtype=DT)[:-1]
    x = torch.cartesian_prod(az, el)  # 432 x 2
    for kind in (2.5, "rbf"):
        k = make(kind, "chordal", ard_num_dims=2)
        k.lengthscale = torch.tensor([1.5, 3.0], dtype=DT)
        with torch.no_grad():
            ev = torch.linalg.eigvalsh(k(x).to_dense())
        assert (ev[0] / ev[-1]).item() > -1e-10 * x.shape[0]


# --------------------------------------------------------------------------------------------
# Continuity across +-pi and gradients
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("distance", DISTANCES)
def test_continuity_across_pi(kind, distance):
    k = make(kind, distance)
    k.lengthscale = 0.3
    for eps in (1e-6, 1e-3, 0.05):
        across = k(torch.tensor([[math.pi - eps]], dtype=DT), torch.tensor([[-math.pi + eps]], dtype=DT)).to_dense()
        near0 = k(torch.tensor([[0.0]], dtype=DT), torch.tensor([[2 * eps]], dtype=DT)).to_dense()
        torch.testing.assert_close(across, near0, rtol=1e-9, atol=1e-12)
    # and a full turn changes nothing
    x = torch.linspace(-3, 3, 7, dtype=DT).unsqueeze(-1)
    torch.testing.assert_close(k(x, x + 2 * math.pi).to_dense(), k(x).to_dense(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("distance", DISTANCES)
def test_gradcheck_lengthscale(kind, distance):
    k = make(kind, distance, ard_num_dims=2)
    g = torch.Generator().manual_seed(4)
    x1 = (torch.rand(6, 2, generator=g, dtype=DT) - 0.5) * 2.5  # |delta| < pi: arc is smooth here
    x2 = torch.cat([x1[:3], (torch.rand(4, 2, generator=g, dtype=DT) - 0.5) * 2.5])  # includes D = 0
    raw = torch.tensor([[-0.3, 0.4]], dtype=DT, requires_grad=True)

    def f(raw_ls):
        return torch.func.functional_call(k, {"raw_lengthscale": raw_ls}, (x1, x2)).to_dense()

    assert torch.autograd.gradcheck(f, (raw,))
    # and through the diagonal path (D = 0 everywhere -> zero, finite gradient)
    out = torch.func.functional_call(k, {"raw_lengthscale": raw}, (x1,), {"diag": True}).sum()
    (grad,) = torch.autograd.grad(out, raw)
    assert torch.isfinite(grad).all()


@pytest.mark.parametrize("kind", [1.5, 2.5, "rbf"])
def test_gradcheck_inputs_chordal(kind):
    k = make(kind, "chordal")
    k.lengthscale = 0.7
    g = torch.Generator().manual_seed(5)
    x1 = ((torch.rand(5, 1, generator=g, dtype=DT) - 0.5) * 7).requires_grad_()
    x2 = ((torch.rand(4, 1, generator=g, dtype=DT) - 0.5) * 7).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: k(a, b).to_dense(), (x1, x2))
