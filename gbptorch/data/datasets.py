"""Locating the shared reference data sets (never copied into the repository).

Convention:
    The data live in ``$GBPTORCH_DATASETS`` when that variable is set, else in
    ``../shared/datasets`` next to the repository (``<repo>/../shared/datasets``). Layout (see
    that folder's README.md)::

        intel/intel-corrected.log.gz     CARMEN logs with corrected poses (:data:`SHARED_LOGS`)
        aces/aces-corrected.log.gz
        fr079/freiburg-079-corrected.log.gz
        intel/intel-odometry-raw.csv     raw wheel odometry for each Intel FLASER record
        maps/willow-full-0.05.{yaml,pgm} maps/stata_basement.{yaml,png}
        maps/raycast_reference_queries.npz

    Tests skip when the folder is absent; the helpers here raise ``FileNotFoundError`` saying
    where they looked and how to point them elsewhere.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any, Optional

import torch
from torch import Tensor

from gbptorch.data.carmen import CarmenLog, RawOdometry, read_carmen
from gbptorch.geometry import wrap_angle

__all__ = [
    "ENV_VAR",
    "SHARED_LOGS",
    "shared_datasets_dir",
    "dataset_path",
    "shared_log_path",
    "read_shared_log",
    "read_raw_odometry",
    "RawOdometry",  # defined in gbptorch.data.carmen, re-exported here
    "willow_map",
    "REAL_MAP_OCCUPIED_THRESH",
    "stata_map",
    "raycast_reference",
]

#: the shared CARMEN logs by name: (folder, file) in the shared data folder
SHARED_LOGS = {"intel": ("intel", "intel-corrected.log.gz"), "aces": ("aces", "aces-corrected.log.gz"),
               "fr079": ("fr079", "freiburg-079-corrected.log.gz")}

ENV_VAR = "GBPTORCH_DATASETS"
_REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_datasets_dir() -> Optional[Path]:
    """The shared data folder: ``$GBPTORCH_DATASETS`` if set (and a folder), else
    ``<repo>/../shared/datasets`` if it exists, else ``None``."""
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env).expanduser()
        return p if p.is_dir() else None
    p = _REPO_ROOT.parent / "shared" / "datasets"
    return p if p.is_dir() else None


def dataset_path(*parts: str) -> Path:
    """Path of a file in the shared data folder; ``FileNotFoundError`` when it is absent."""
    root = shared_datasets_dir()
    if root is None:
        where = os.environ.get(ENV_VAR) or str(_REPO_ROOT.parent / "shared" / "datasets")
        raise FileNotFoundError(
            f"shared data sets not found (looked in {where}); set ${ENV_VAR} to the folder that "
            f"holds intel/ and maps/")
    p = root.joinpath(*parts)
    if not p.exists():
        raise FileNotFoundError(f"{p} not found in the shared data sets folder {root} "
                                f"(set ${ENV_VAR} to use another folder)")
    return p


def shared_log_path(name: str) -> Path:
    """Path of the shared CARMEN log called ``name`` (:data:`SHARED_LOGS`)."""
    if name not in SHARED_LOGS:
        raise ValueError(f"unknown shared log {name!r}; the shared logs are {sorted(SHARED_LOGS)}")
    return dataset_path(*SHARED_LOGS[name])


def read_shared_log(name: str) -> CarmenLog:
    """The parsed shared log ``name`` (:func:`gbptorch.data.carmen.read_carmen`)."""
    return read_carmen(shared_log_path(name))


def read_raw_odometry(path: os.PathLike) -> RawOdometry:
    """Read a raw-odometry CSV (e.g. the shared ``intel/intel-odometry-raw.csv``): columns
    ``flaser_index, logger_timestamp, odom_x, odom_y, odom_theta``; ``#`` lines are comments."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"raw odometry file not found: {path}")
    idx, ts, poses = [], [], []
    with open(path, newline="") as fh:
        rows = csv.reader(line for line in fh if line.strip() and not line.lstrip().startswith("#"))
        header = next(rows, None)
        want = ["flaser_index", "logger_timestamp", "odom_x", "odom_y", "odom_theta"]
        if header is None or [h.strip() for h in header] != want:
            raise ValueError(f"{path}: expected the header {','.join(want)}, got {header}")
        for n, row in enumerate(rows, start=2):
            try:
                if len(row) != 5:
                    raise ValueError(f"expected 5 columns, got {len(row)}")
                idx.append(int(row[0]))
                ts.append(float(row[1]))
                poses.append([float(v) for v in row[2:5]])
            except ValueError as exc:
                raise ValueError(f"{path}: data row {n - 1}: {exc}") from None
    p = torch.tensor(poses, dtype=torch.float64).reshape(-1, 3)
    p[:, 2] = wrap_angle(p[:, 2])
    return RawOdometry(torch.tensor(idx, dtype=torch.long), torch.tensor(ts, dtype=torch.float64), p)


#: ``occupied_thresh`` for the shared greyscale map files (their yamls say 0.65): a pixel whose
#: occupancy probability is above 0.5 is an obstacle. With 0.65, 42 % of Willow's dark pixels
#: (p > 0.5, its anti-aliased walls) are UNKNOWN and 18.5 % of the reference rays pass through a
#: wall by more than 1 m; with 0.5 none do (``benchmarks/map_semantics.py``; docs/real_data.md
#: "Map semantics"). ``None`` keeps the yaml's.
REAL_MAP_OCCUPIED_THRESH = 0.5


def willow_map(occupied_thresh: Optional[float] = REAL_MAP_OCCUPIED_THRESH):
    """The Willow Garage map (``maps/willow-full-0.05.yaml``) as an OccupancyGrid."""
    from gbptorch.maps.io import load_map

    return load_map(dataset_path("maps", "willow-full-0.05.yaml"), occupied_thresh=occupied_thresh)


def stata_map(occupied_thresh: Optional[float] = REAL_MAP_OCCUPIED_THRESH):
    """The MIT Stata basement map (``maps/stata_basement.yaml``) as an OccupancyGrid."""
    from gbptorch.maps.io import load_map

    return load_map(dataset_path("maps", "stata_basement.yaml"), occupied_thresh=occupied_thresh)


def raycast_reference() -> Path:
    """Path of ``maps/raycast_reference_queries.npz`` (reference rays on both maps)."""
    return dataset_path("maps", "raycast_reference_queries.npz")


def reference_rays(npz, prefix: str = "") -> tuple[Tensor, Tensor, Tensor, Any, float]:
    """The reference queries of one map (``prefix`` ``""``: Stata, ``"willow_"``: Willow) of the
    loaded npz in our grid frame: ``x, y, theta (N,)`` float32 (metres, radians; row 0 at the
    bottom, so the image's y and angles flip), the reference ranges ``ref (N,)`` float64 (m) and
    the max range (m)."""
    import numpy as np

    res = float(npz[prefix + "resolution_m"])
    h = npz[prefix + "occupied"].shape[0]
    x = torch.from_numpy(npz[prefix + "x_px"].astype(np.float64) * res).float()
    y = torch.from_numpy((h - npz[prefix + "y_px"].astype(np.float64)) * res).float()
    th = torch.from_numpy(-npz[prefix + "theta"].astype(np.float64)).float()
    ref = npz[prefix + "ref_dda"].astype(np.float64) * res
    return x, y, th, ref, float(npz[prefix + "max_range_px"]) * res
