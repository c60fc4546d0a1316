"""gbptorch's entry point: ``python train_eval.py [group=option ...] [key=value ...]``.

Composes ``conf/config.yaml`` with Hydra, builds the map with ``hydra.utils.instantiate``, runs
the chosen experiment and writes its results and plots into Hydra's run directory under
``outputs/``. In a multirun (``-m``) a failing job is logged to ``error.txt`` in its folder and
the sweep goes on with the next job.
"""

from __future__ import annotations

import inspect
import logging
import traceback
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("gbptorch")


def run_experiment(cfg: DictConfig, output_dir: Path) -> dict:
    """Instantiate the map and the experiment from ``cfg`` and run it in ``output_dir``."""
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    grid = instantiate(cfg.map)
    exp_cfg = OmegaConf.to_container(cfg.experiment, resolve=True)
    name = exp_cfg.pop("name")
    experiment = instantiate(exp_cfg, _partial_=True)
    sensor = OmegaConf.to_container(cfg.sensor, resolve=True)
    # the model / filter configs go to experiments that take them (simulate does not)
    params = inspect.signature(experiment.func).parameters
    extra = {}
    for key in ("model", "model_library", "filter"):
        if key in params and key in cfg:
            extra[key] = OmegaConf.to_container(cfg[key], resolve=True)
    log.info("experiment %s on map %s (%s)", name, grid.name, grid)
    results = experiment(grid=grid, sensor=sensor, output_dir=output_dir, seed=cfg.seed, device=cfg.device,
                         **extra)
    log.info("results written to %s", output_dir)
    return results


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    torch.set_default_dtype(getattr(torch, cfg.dtype))
    output_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        run_experiment(cfg, output_dir)
    except Exception:
        if HydraConfig.get().mode != RunMode.MULTIRUN:
            raise
        # task wrapper: one failed job must not kill the sweep
        (output_dir / "error.txt").write_text(traceback.format_exc())
        log.exception("job failed; continuing the sweep")


if __name__ == "__main__":
    main()
