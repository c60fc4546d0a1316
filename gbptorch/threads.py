"""How many CPU threads torch (and Numba) use: one policy, chosen and stated in one place.

Why it matters. gbptorch's filter steps are many small tensor operations, for which intra-op
threads add synchronisation, and on an oversubscribed machine every step waits for descheduled
workers. Measured step times per process:

    ===========================  ================  =======
    threads                      likelihood field  GBP
    ===========================  ================  =======
    1 thread                     1.8 ms            0.15 s
    2 threads                    27.7 ms           2.1 s
    two processes x 2 threads    220 ms            12.4 s
    ===========================  ================  =======

so oversubscription (more busy threads than cores) costs 10-50x per step. Hence:

:func:`choose_threads` ``(requested="auto") -> int``
    An explicit integer ``>= 1`` is used as given (a ``ValueError`` naming ``threads`` for
    anything else: ``0``, ``-1``, ``"x"``, ``2.5``, ``True``). ``"auto"`` (or ``None``) picks:

    1. **1 thread per job in a parallel sweep**: a Hydra multirun whose launcher runs jobs side by
       side on this machine (``hydra.launcher._target_`` is the joblib, Ray or submitit-local
       launcher; a joblib ``n_jobs: 1`` is not parallel), or ``$GBPTORCH_PARALLEL_JOBS`` set to a
       number > 1 (for sweeps driven by other tools: GNU parallel, xargs -P, a shell loop with ``&``).
    2. Otherwise the cores this process may use: the physical cores in its CPU affinity mask
       (``os.sched_getaffinity``, hyper-thread siblings counted once, as torch's own default counts
       physical cores; all CPUs where the call does not exist), capped by a cgroup CPU quota
       (containers, ``docker --cpus``), ``$SLURM_CPUS_PER_TASK`` and ``$OMP_NUM_THREADS`` where set.

:func:`set_threads` ``(n="auto") -> int``
    Applies the choice with ``torch.set_num_threads``, makes Numba use the same count (through
    :func:`gbptorch._jit.sync_threads`, when Numba is installed) and logs one INFO line on the
    ``gbptorch.threads`` logger, e.g. ``torch threads: 2 (auto: 2 cores available)``. An explicit
    count above the available cores, or above 1 in a parallel sweep, is logged as a warning.
    ``train_eval.py`` calls it at the start of every job with the config's ``threads`` key; library
    users call it once themselves (gbptorch never changes torch's thread count on import).

:func:`explain_threads` returns the same choice with its reason (a :class:`ThreadChoice`), and
:func:`last_choice` the one :func:`set_threads` applied last in this process.
"""

from __future__ import annotations

import logging
import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch

__all__ = ["ThreadChoice", "choose_threads", "explain_threads", "set_threads", "last_choice", "thread_record",
           "available_cores", "parallel_jobs", "PARALLEL_JOBS_ENV"]

log = logging.getLogger(__name__)

#: environment variable saying how many gbptorch jobs run side by side on this machine
PARALLEL_JOBS_ENV = "GBPTORCH_PARALLEL_JOBS"

#: Hydra launchers that run a sweep's jobs in parallel on this machine (matched against the end of
#: ``hydra.launcher._target_``); Slurm launchers are not here: a Slurm job has its own CPUs
#: (``$SLURM_CPUS_PER_TASK`` and its affinity mask).
PARALLEL_LAUNCHERS = (
    "hydra_joblib_launcher.joblib_launcher.JoblibLauncher",
    "hydra_ray_launcher.ray_launcher.RayLauncher",
    "hydra_ray_launcher.ray_aws_launcher.RayAWSLauncher",
    "hydra_submitit_launcher.submitit_launcher.LocalLauncher",
)

_CGROUP = Path("/sys/fs/cgroup")
_SYS_CPU = Path("/sys/devices/system/cpu")
_LAST: Optional["ThreadChoice"] = None


@dataclass(frozen=True)
class ThreadChoice:
    """A thread count and why it was chosen (``str()`` is the line :func:`set_threads` logs)."""

    threads: int
    reason: str
    requested: Any = "auto"

    def __str__(self) -> str:
        return f"torch threads: {self.threads} ({self.reason})"


def _parse(requested: Any) -> Optional[int]:
    """``None`` for auto, else the validated explicit count."""
    if requested is None:
        return None
    value = requested
    if isinstance(value, str):
        text = value.strip()
        if text.lower() == "auto":
            return None
        try:
            value = int(text)
        except ValueError:
            raise ValueError(f"threads must be 'auto' or an integer >= 1, got {requested!r}") from None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"threads must be 'auto' or an integer >= 1, got {requested!r}")
    if value < 1:
        raise ValueError(f"threads must be 'auto' or an integer >= 1, got {requested!r}")
    return int(value)


def _env_count(name: str) -> Optional[int]:
    """A positive integer from the environment (``OMP_NUM_THREADS=4,2`` gives 4), else ``None``."""
    text = os.environ.get(name, "").strip().split(",")[0].strip()
    try:
        n = int(text)
    except ValueError:
        return None
    return n if n >= 1 else None


def _affinity() -> Optional[set]:
    getaffinity = getattr(os, "sched_getaffinity", None)
    if getaffinity is None:
        return None
    try:
        cpus = set(getaffinity(0))
    except OSError:
        return None
    return cpus or None


def _physical_cores(cpus) -> Optional[int]:
    """Distinct (package, core) pairs of these logical CPUs from Linux's sysfs, else ``None``."""
    cores = set()
    try:
        for cpu in cpus:
            topo = _SYS_CPU / f"cpu{int(cpu)}" / "topology"
            cores.add(((topo / "physical_package_id").read_text().strip(), (topo / "core_id").read_text().strip()))
    except (OSError, ValueError):
        return None
    return len(cores) or None


def _cgroup_quota() -> Optional[int]:
    """CPUs allowed by a cgroup CPU quota (v2 ``cpu.max``, v1 ``cpu.cfs_quota_us``), rounded up."""
    try:
        fields = (_CGROUP / "cpu.max").read_text().split()
        if fields and fields[0] != "max":
            quota, period = float(fields[0]), float(fields[1]) if len(fields) > 1 else 100000.0
            return max(1, math.ceil(quota / period)) if quota > 0 and period > 0 else None
        return None
    except (OSError, ValueError, IndexError):
        pass
    try:
        quota = float((_CGROUP / "cpu" / "cpu.cfs_quota_us").read_text())
        period = float((_CGROUP / "cpu" / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return max(1, math.ceil(quota / period)) if quota > 0 and period > 0 else None


def available_cores() -> tuple[int, str]:
    """The cores this process may use (rule 2 of the module docstring) and a reason, e.g.
    ``(2, "2 cores available")`` or ``(1, "OMP_NUM_THREADS=1")``."""
    cpus = _affinity()
    logical = len(cpus) if cpus is not None else (os.cpu_count() or 1)
    physical = _physical_cores(cpus if cpus is not None else range(logical))
    cores = min(logical, physical) if physical else logical
    what = f"{cores} core{'s' if cores != 1 else ''} available"
    if cores != logical:
        what += f" ({logical} logical CPUs)"
    limits = [(cores, what)]
    quota = _cgroup_quota()
    if quota is not None:
        limits.append((quota, f"cgroup CPU quota {quota}"))
    for name in ("SLURM_CPUS_PER_TASK", "OMP_NUM_THREADS"):
        n = _env_count(name)
        if n is not None:
            limits.append((n, f"{name}={n}"))
    n = min(v for v, _ in limits)
    return n, ", ".join(why for v, why in limits if v == n)


def parallel_jobs() -> tuple[bool, str]:
    """Whether this process is one of several gbptorch jobs running side by side (rule 1 of the
    module docstring), and how that was detected."""
    env = _env_count(PARALLEL_JOBS_ENV)
    if env is not None and env > 1:
        return True, f"{PARALLEL_JOBS_ENV}={env}"
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode
    except ImportError:  # pragma: no cover - hydra is a dependency of train_eval only
        return False, ""
    if not HydraConfig.initialized():
        return False, ""
    hc = HydraConfig.get()
    try:
        if hc.mode != RunMode.MULTIRUN:
            return False, ""
        launcher = hc.launcher
        target = str(launcher.get("_target_", "") or "")
        n_jobs = launcher.get("n_jobs", None)
    except Exception:  # an unusual hydra config: not a parallel sweep we know of
        return False, ""
    if not any(target.endswith(name) for name in PARALLEL_LAUNCHERS):
        return False, ""
    if n_jobs is not None and str(n_jobs).strip() == "1":
        return False, ""
    return True, f"{target.rsplit('.', 1)[-1]}" + (f", n_jobs={n_jobs}" if n_jobs is not None else "")


def explain_threads(requested: Any = "auto") -> ThreadChoice:
    """The thread count for ``requested`` (an integer >= 1, ``"auto"`` or ``None``) and why."""
    n = _parse(requested)
    if n is not None:
        return ThreadChoice(n, f"threads={n}", requested)
    parallel, how = parallel_jobs()
    if parallel:
        return ThreadChoice(1, f"auto: 1 per job in a parallel sweep ({how})", requested)
    cores, why = available_cores()
    return ThreadChoice(cores, f"auto: {why}", requested)


def choose_threads(requested: Any = "auto") -> int:
    """The thread count for ``requested``: an integer >= 1 as given, or ``"auto"`` (module
    docstring). Raises ``ValueError`` naming ``threads`` for anything else."""
    return explain_threads(requested).threads


def set_threads(n: Any = "auto", *, log_choice: bool = True) -> int:
    """Set torch's intra-op thread count (and Numba's, to the same) to :func:`choose_threads`
    ``(n)``; log what was chosen and why (INFO on ``gbptorch.threads``) and return it."""
    global _LAST
    choice = explain_threads(n)
    torch.set_num_threads(choice.threads)
    numba_threads = None
    try:
        from gbptorch import _jit
    except ImportError:  # pragma: no cover
        _jit = None
    sync = getattr(_jit, "sync_threads", None)
    if sync is not None:
        synced = sync()
        if getattr(_jit, "HAVE_NUMBA", False):
            numba_threads = synced
    _LAST = choice
    if log_choice:
        log.info("%s%s", choice, "" if numba_threads is None else f"; numba threads: {numba_threads}")
        if choice.reason.startswith("threads="):
            cores, why = available_cores()
            parallel, how = parallel_jobs()
            if choice.threads > 1 and parallel:
                log.warning("threads=%d in a parallel sweep (%s): the jobs oversubscribe the cores "
                            "(10-50x slower steps measured); threads=auto uses 1 per job", choice.threads, how)
            elif choice.threads > cores:
                log.warning("threads=%d is more than this process may use (%s): oversubscription "
                            "(10-50x slower steps measured)", choice.threads, why)
    return choice.threads


def last_choice() -> Optional[ThreadChoice]:
    """The choice :func:`set_threads` applied last in this process (``None`` before the first)."""
    return _LAST


def thread_record() -> dict:
    """What this process runs with, for results headers: ``{"torch_threads": n, "choice": "..."}``
    (``choice``: how :func:`set_threads` chose it, or ``"not set by gbptorch"``)."""
    return {"torch_threads": torch.get_num_threads(),
            "choice": str(_LAST) if _LAST is not None else "not set by gbptorch"}
