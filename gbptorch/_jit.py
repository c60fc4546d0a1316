"""Optional Numba acceleration of the CPU hot loops (one place for the policy).

The fused per-particle kernels (the GBP's state-space Kalman recursions, the lookup-table and
moment-table casts) have a plain-PyTorch implementation — the reference, used on CUDA, when
gradients are needed, and when Numba is not installed — and a Numba kernel for CPU tensors that
fuses the per-beam algebra into one compiled loop (benchmarks/gbp.py and benchmarks/raycast.py
measure both side by side). Kernels are compiled on first use and cached on disk next to the
module (``cache=True``).

Convention:
    :func:`use_numba` decides per call: Numba is used for CPU tensors that do not require
    gradients, when it is importable and not disabled with ``GBPTORCH_NUMBA=0``.
    :func:`sync_threads` makes Numba use as many threads as torch (``torch.get_num_threads()``),
    so the two never oversubscribe the cores together, and puts torch's count back should a
    Numba launch change it. Numba runs on its OpenMP threading layer where it is available
    (Numba's ``THREADING_LAYER_PRIORITY`` ``omp``, ``tbb``, ``workqueue``, unless
    ``NUMBA_THREADING_LAYER`` says otherwise): it shares the OpenMP runtime, and so the worker
    threads, with torch. With Numba's own ``workqueue`` threads, torch's OpenMP threads still
    spin after each torch operation and take the cores from the next kernel: inside the GBP's
    update the kernels then ran at about half their speed alone (a PF step of 10,000 x 181 at 2
    threads: 0.118 s on ``workqueue``, 0.080 s on ``omp``, two processes run back to back: a
    process keeps the layer it starts).
"""

from __future__ import annotations

import os
from typing import Callable

import torch

__all__ = ["HAVE_NUMBA", "njit", "prange", "use_numba", "sync_threads", "FASTMATH", "KERNEL_OPTIONS"]

try:  # pragma: no cover - depends on the environment
    import numba as _numba
    from numba import njit, prange

    if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
        _numba.config.THREADING_LAYER = "default"  # the first available of the priority list
        _numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _numba = None
    HAVE_NUMBA = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        """Stand-in when Numba is absent: returns the function unchanged (never called on the
        fast path, since :func:`use_numba` is then ``False``)."""
        if args and callable(args[0]):
            return args[0]

        def wrap(fn: Callable) -> Callable:
            return fn

        return wrap

    prange = range  # type: ignore[assignment]

#: LLVM fast-math flags for the kernels: FMA contraction and reciprocal approximations only — no
#: ``nnan`` / ``ninf``, so NaN and infinity keep their IEEE meaning (the kernels test for them).
FASTMATH = {"contract", "arcp"}


def _register_noalias() -> bool:
    """Expose Numba's ``noalias`` compiler flag (LLVM ``noalias`` on every array argument) as a
    jit option; Numba has the flag but its decorator does not pass it on. Without it, a loop
    that writes some arrays and reads others needs a run-time overlap check per pair of arrays,
    and past eight pairs LLVM does not vectorise it ("too many memory checks"): the state-space
    filter's loop over the particles of a block then runs scalar, at half its speed. ``False``
    (kernels correct, not vectorised) where this Numba has no such flag."""
    if not HAVE_NUMBA:
        return False
    try:  # pragma: no cover - depends on the Numba version
        from numba.core import compiler, cpu, options

        if not hasattr(compiler.Flags, "noalias"):
            return False
        if not hasattr(cpu.CPUTargetOptions, "noalias"):
            cpu.CPUTargetOptions.noalias = options._mapping("noalias")
        return True
    except (ImportError, AttributeError):  # pragma: no cover
        return False


#: The options of the compiled kernels: cached on disk, :data:`FASTMATH`, NumPy's error model
#: (no zero-division checks), and ``noalias`` where this Numba has it (:func:`_register_noalias`):
#: a kernel's array arguments must then not overlap where one of them is written (each kernel's
#: wrapper passes fresh arrays for its outputs).
KERNEL_OPTIONS = dict(cache=True, fastmath=FASTMATH, error_model="numpy")
if _register_noalias():
    KERNEL_OPTIONS["noalias"] = True


def use_numba(*tensors: torch.Tensor) -> bool:
    """``True`` when the Numba kernels should run for these tensors: Numba is importable, not
    disabled (``GBPTORCH_NUMBA=0``), every tensor is on the CPU and none requires gradients."""
    if not HAVE_NUMBA or os.environ.get("GBPTORCH_NUMBA", "1") == "0":
        return False
    return all(t.device.type == "cpu" and not t.requires_grad for t in tensors)


def sync_threads() -> int:
    """Set Numba's thread count to torch's (capped by Numba's pool size); returns it. Torch's
    own count is left as it was (launching Numba's pool must not change it)."""
    if not HAVE_NUMBA:
        return 1
    n_torch = torch.get_num_threads()
    n = max(1, min(n_torch, _numba.config.NUMBA_NUM_THREADS))
    if _numba.get_num_threads() != n:
        _numba.set_num_threads(n)
    if torch.get_num_threads() != n_torch:
        torch.set_num_threads(n_torch)
    return n
