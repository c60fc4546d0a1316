"""The Numba kernels' own arithmetic: the vectorisable exponential of the outlier mixture
against ``numpy.exp`` (the kernels as a whole are tested against the PyTorch recursions in
``tests/test_state_space.py``)."""

import numpy as np
import pytest

from gbptorch._jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba")


def test_vectorisable_exp_matches_numpy_to_a_few_ulp_and_underflows_to_zero():
    from gbptorch.gp.kalman_blocks import _exp_into

    rng = np.random.default_rng(0)
    x = np.concatenate([-rng.exponential(5.0, 20000), -rng.uniform(0, 700, 5000),
                        [0.0, -1e-300, -0.5 * np.log(2.0), -np.log(2.0), -707.9, -708.5, -750.0, -1e6, -np.inf]])
    out = np.empty_like(x)
    _exp_into(x, out, np.empty(x.shape, dtype=np.int64))
    ref = np.exp(x)
    normal = ref > 1e-300
    rel = np.abs(out[normal] - ref[normal]) / ref[normal]
    assert rel.max() < 1e-15
    assert np.all(out[x == 0.0] == 1.0)
    assert np.all(out[x < -708.0] == 0.0)
    assert np.all(out >= 0.0) and np.all(np.isfinite(out))


def test_vectorisable_exp_of_positive_arguments_matches_numpy():
    # the local GBP's noise levels exp(g) use it for g of either sign
    from gbptorch.gp.kalman_blocks import _exp_into

    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-20.0, 20.0, 20000), rng.uniform(0.0, 709.0, 5000), [1e-300, 0.5, 1.0, 708.9]])
    out = np.empty_like(x)
    _exp_into(x, out, np.empty(x.shape, dtype=np.int64))
    assert np.abs(out / np.exp(x) - 1.0).max() < 1e-15


def test_kernels_compile_with_noalias_where_numba_has_the_flag():
    # without it the forward filter's loop over a block's particles does not vectorise
    # (docs/benchmarks.md); a Numba without the flag compiles the kernels plainly
    from numba.core import compiler

    from gbptorch._jit import KERNEL_OPTIONS

    assert KERNEL_OPTIONS.get("noalias", False) == hasattr(compiler.Flags, "noalias")
    assert KERNEL_OPTIONS["cache"] and KERNEL_OPTIONS["error_model"] == "numpy"
