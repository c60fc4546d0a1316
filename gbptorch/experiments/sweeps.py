"""Failed jobs of a Hydra multirun, for any launcher.

``train_eval.py`` catches a job's exception, writes its traceback to ``error.txt`` in the job's
folder and goes on with the sweep. With Hydra's basic launcher the jobs run in the
``train_eval.py`` process, which keeps the list; with a parallel launcher (joblib, submitit /
SLURM) they run in other processes, so :class:`FailedJobs`, a Hydra callback that runs in the
process that launched the sweep, reads the ``error.txt`` files the sweep wrote once it ends
(``hydra.callbacks.failed_jobs`` in ``conf/config.yaml``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback

__all__ = ["FailedJobs", "failed_jobs"]


def failed_jobs(sweep_dir: Any, since: float = 0.0) -> tuple[list[str], int]:
    """``(failures, jobs)`` of the sweep folder: one line per job folder whose ``error.txt`` was
    written at or after ``since`` (epoch seconds), naming the folder, the exception's last
    line and the file; ``jobs``: the job folders (those with a ``.hydra`` record)."""
    root = Path(sweep_dir)
    jobs = [d for d in sorted(root.iterdir()) if (d / ".hydra").is_dir()] if root.is_dir() else []
    out = []
    for d in jobs:
        err = d / "error.txt"
        if err.is_file() and err.stat().st_mtime >= since:
            lines = [ln for ln in err.read_text(errors="replace").splitlines() if ln.strip()]
            out.append(f"{d.name}: {lines[-1].strip() if lines else 'error'} [{err}]")
    return out, len(jobs)


class FailedJobs(Callback):
    """Hydra callback: records the failed jobs of the multirun that just ended (class attributes
    ``found`` and ``num_jobs``, read by ``train_eval.cli`` in the same process)."""

    found: list[str] = []
    num_jobs: int = 0

    def __init__(self) -> None:
        self._t0 = time.time()

    def on_multirun_start(self, config: Any, **kwargs: Any) -> None:
        self._t0 = time.time() - 1.0  # file times have a coarse resolution on some file systems
        FailedJobs.found, FailedJobs.num_jobs = [], 0

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        FailedJobs.found, FailedJobs.num_jobs = failed_jobs(config.hydra.sweep.dir, self._t0)
