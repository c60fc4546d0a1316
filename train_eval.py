"""gbptorch's entry point: ``python train_eval.py [group=option ...] [key=value ...]``.

Composes ``conf/config.yaml`` with Hydra, builds the map with ``hydra.utils.instantiate``, runs
the chosen experiment and writes its results and plots into Hydra's run directory under
``outputs/``. In a multirun (``-m``) a failing job is logged to ``error.txt`` in its folder and
the sweep goes on with the next job; at the end the failed jobs are listed on stderr and the
exit status is 1, with any launcher (a parallel launcher's jobs are found by their ``error.txt``:
``gbptorch/experiments/sweeps.py``).

Each job first sets torch's (and Numba's) CPU thread count from the config's ``threads`` key
(``auto``: 1 per job under a parallel launcher, else the cores available; see
``gbptorch/threads.py``) and logs the choice, e.g. ``torch threads: 2 (auto: 2 cores available)``.
"""

from __future__ import annotations

import inspect
import logging
import sys
import traceback
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("gbptorch")

# the experiments' settings are structured configs (gbptorch/experiments/configs.py), stored in
# Hydra's ConfigStore as experiment/<name> before Hydra composes the config
from gbptorch.experiments.configs import register_configs  # noqa: E402

register_configs()


_DTYPES = ("float32", "float64")

# multirun bookkeeping of this process: jobs run and the failed ones (basic launcher)
_JOBS: list[str] = []
_FAILED_JOBS: list[str] = []


def run_experiment(cfg: DictConfig, output_dir: Path) -> dict:
    """Instantiate the map and the experiment from ``cfg`` and run it in ``output_dir``."""
    # the experiments check their own settings; the device is checked before the map is built
    from gbptorch.experiments.common import check_device
    from gbptorch.validation import integer

    check_device(cfg.device)
    # one seed for every generator: a non-negative integer that fits torch's 64-bit seeds (1.5 or
    # 2**70 would be truncated or overflow)
    seed = integer(cfg.seed, "seed", low=0, high=2**63 - 1)
    output_dir.mkdir(parents=True, exist_ok=True)
    exp_cfg = OmegaConf.to_container(cfg.experiment, resolve=True)
    name = exp_cfg.pop("name")
    # an experiment with its own map (replay: a map_server yaml, or built from the log) does not
    # use the map group: config.yaml and the log say so instead of naming the group's map
    own_map = exp_cfg.get("map", "config") != "config"
    record = OmegaConf.to_container(cfg, resolve=True)
    if own_map:
        record["map"] = {"unused": f"experiment.map={exp_cfg['map']} (the map the experiment reads or builds)"}
    (output_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(record)))
    grid = None if own_map else instantiate(cfg.map)
    experiment = instantiate(exp_cfg, _partial_=True, _convert_="all")  # plain lists and dicts
    sensor = OmegaConf.to_container(cfg.sensor, resolve=True)
    # the model / filter configs go to experiments that take them (simulate does not)
    params = inspect.signature(experiment.func).parameters
    extra = {}
    for key in ("model", "model_library", "filter"):
        if key in params and key in cfg:
            extra[key] = OmegaConf.to_container(cfg[key], resolve=True)
    if own_map:
        log.info("experiment %s on its own map (experiment.map=%s)", name, exp_cfg["map"])
    else:
        log.info("experiment %s on map %s (%s)", name, grid.name, grid)
    results = experiment(grid=grid, sensor=sensor, output_dir=output_dir, seed=seed, device=cfg.device,
                         **extra)
    log.info("results written to %s", output_dir)
    return results


def _job_label(hc) -> str:
    overrides = " ".join(hc.overrides.task)
    return f"#{hc.job.num} ({overrides})" if overrides else f"#{hc.job.num}"


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    output_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    if multirun:
        _JOBS.append(_job_label(hc))
        (output_dir / "error.txt").unlink(missing_ok=True)  # from an earlier sweep into this folder
    try:
        # thread count first: a wrong one makes every step 10-50x slower (logs what it chose)
        from gbptorch.threads import set_threads

        set_threads(cfg.threads)
        if cfg.dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {list(_DTYPES)}, got {cfg.dtype!r}")
        torch.set_default_dtype(getattr(torch, cfg.dtype))
        run_experiment(cfg, output_dir)
    except Exception as exc:
        if not multirun:
            raise
        # task wrapper: one failed job must not kill the sweep; cli() reports it at the end
        output_dir.mkdir(parents=True, exist_ok=True)
        (output_dir / "error.txt").write_text(traceback.format_exc())
        first = (str(exc).strip().splitlines() or [""])[0]
        _FAILED_JOBS.append(f"{_job_label(hc)}: {type(exc).__name__}: {first} [{output_dir / 'error.txt'}]")
        log.exception("job %s failed; continuing the sweep", _job_label(hc))


def cli() -> None:
    """``main()``, then a non-zero exit status when jobs of a multirun failed (listed on stderr)."""
    from gbptorch.experiments.sweeps import FailedJobs

    _JOBS.clear()
    _FAILED_JOBS.clear()
    FailedJobs.found, FailedJobs.num_jobs = [], 0
    main()
    # the basic launcher ran the jobs here; a parallel one elsewhere (the callback read their error.txt)
    failed, total = (_FAILED_JOBS, len(_JOBS)) if _JOBS else (FailedJobs.found, FailedJobs.num_jobs)
    if failed:
        sys.stderr.write(f"{len(failed)} of {total} jobs failed:\n")
        for line in failed:
            sys.stderr.write(f"  {line}\n")
        sys.exit(1)


if __name__ == "__main__":
    cli()
