"""Pieces shared by the experiments: building the sensor from its config, writing results."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.raycast import RayCaster, make_caster
from gbptorch.scans import beam_angles
from gbptorch.sim import ScanSimulator

__all__ = ["Sensor", "build_sensor", "write_json", "to_jsonable"]


@dataclass
class Sensor:
    """A configured laser: beam angles ``(B,)``, its caster, and a scan simulator."""

    angles: torch.Tensor
    caster: RayCaster
    simulator: ScanSimulator
    range_min: float
    range_max: float


def build_sensor(grid: OccupancyGrid, cfg: Mapping[str, Any], device="cpu", dtype=torch.float32) -> Sensor:
    """Build a :class:`Sensor` from a ``conf/sensor`` mapping (num_beams, fov, range_min,
    range_max, caster, noise)."""
    caster = make_caster(str(cfg.get("caster", "exact")), grid, float(cfg["range_max"]))
    noise = dict(cfg.get("noise", {}) or {})
    sim = ScanSimulator(caster, range_min=float(cfg.get("range_min", 0.0)), **noise)
    angles = beam_angles(int(cfg["num_beams"]), float(cfg.get("fov", math.pi)), dtype=dtype, device=device)
    return Sensor(angles, caster, sim, float(cfg.get("range_min", 0.0)), float(cfg["range_max"]))


def to_jsonable(obj: Any) -> Any:
    """Tensors/arrays/numpy scalars -> lists and floats; non-finite floats -> strings (valid JSON)."""
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else str(v)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    return obj


def write_json(obj: Any, path) -> Path:
    """Write ``obj`` as JSON atomically (temp file + rename), so an interrupt never leaves a
    half-written results file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=2))
    tmp.replace(path)
    return path
