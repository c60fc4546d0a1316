"""Shared helpers for the speed scripts: machine info, timing, JSON results, markdown tables.

Example:
    >>> from benchmarks.common import machine_info, time_it, write_results, markdown_table
    >>> t = time_it(lambda: sum(range(1000)), repeats=3)      # median seconds
    >>> print(markdown_table([{"case": "sum", "s": t}]))      # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable, Iterable, Mapping, Optional, Sequence

import torch

RESULTS_DIR = Path(__file__).resolve().parent / "results"

__all__ = ["RESULTS_DIR", "machine_info", "time_it", "write_results", "write_json", "markdown_table", "set_threads"]


def set_threads(n: int) -> int:
    """``torch.set_num_threads(n)`` (and interop threads when still possible); returns ``n``."""
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # already set in this process
        pass
    return n


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """Versions, threads, CPU, GPU and the load average at the time of the run."""
    info = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.is_available(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    try:
        info["load_average"] = os.getloadavg()
    except OSError:
        pass
    return info


def _sync(device: Optional[torch.device | str]) -> None:
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def time_it(fn: Callable[[], object], repeats: int = 5, warmup: int = 1,
            device: Optional[torch.device | str] = None, cpu_time: bool = False) -> float:
    """Median seconds of ``repeats`` calls of ``fn`` after ``warmup`` calls (wall clock, or this
    process's CPU time with ``cpu_time=True``; CUDA is synchronised around each call)."""
    clock = time.process_time if cpu_time else time.perf_counter
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        _sync(device)
        times.append(clock() - start)
    return statistics.median(times)


def write_results(name: str, rows: Sequence[Mapping], extra: Optional[Mapping] = None,
                  path: Optional[str | os.PathLike] = None) -> Path:
    """Write ``{"machine": ..., "rows": rows, **extra}`` to ``benchmarks/results/<name>.json``
    (or ``path``); returns the path."""
    out = Path(path) if path is not None else RESULTS_DIR / f"{name}.json"
    payload = {"benchmark": name, "machine": machine_info(), "rows": list(rows)}
    if extra:
        payload.update(extra)
    return write_json(payload, out)


def write_json(obj, path: str | os.PathLike) -> Path:
    """Write any JSON-able ``obj`` to ``path`` atomically (folders created); returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    tmp.replace(out)
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e6:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def markdown_table(rows: Iterable[Mapping], columns: Optional[Sequence[str]] = None) -> str:
    """A markdown table of ``rows`` (dicts); ``columns`` defaults to the keys in first-seen order."""
    rows = list(rows)
    if columns is None:
        columns = []
        for r in rows:
            columns += [k for k in r if k not in columns]
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join(" --- " for _ in columns) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |")
    return "\n".join(lines)
