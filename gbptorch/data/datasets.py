"""Locating the shared reference data sets (never copied into the repository).

Convention:
    The data live in ``$GBPTORCH_DATASETS`` when that variable is set, else in
    ``../shared/datasets`` next to the repository (``<repo>/../shared/datasets``). Layout (see
    that folder's README.md)::

        intel/intel-corrected.log.gz     CARMEN log, 910 FLASER 180 records, corrected poses
        intel/intel-odometry-raw.csv     raw wheel odometry for each FLASER record
        maps/willow-full-0.05.{yaml,pgm} maps/stata_basement.{yaml,png}
        maps/raycast_reference_queries.npz

    Tests skip when the folder is absent; the helpers here raise ``FileNotFoundError`` saying
    where they looked and how to point them elsewhere.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle

__all__ = [
    "ENV_VAR",
    "INTEL_MOTION_NOISE",
    "INTEL_INIT_STD",
    "INTEL_MAP_SETTINGS",
    "INTEL_RANGE_MAX",
    "shared_datasets_dir",
    "dataset_path",
    "intel_log",
    "read_intel",
    "intel_raw_odometry",
    "RawOdometry",
    "willow_map",
    "REAL_MAP_OCCUPIED_THRESH",
    "stata_map",
    "raycast_reference",
]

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


def intel_log() -> Path:
    """Path of the Intel Research Lab CARMEN log (``intel/intel-corrected.log.gz``)."""
    return dataset_path("intel", "intel-corrected.log.gz")


def read_intel():
    """The parsed Intel log (:func:`gbptorch.data.carmen.read_carmen` of :func:`intel_log`)."""
    from gbptorch.data.carmen import read_carmen

    return read_carmen(intel_log())


@dataclass
class RawOdometry:
    """Raw wheel odometry per FLASER record of the Intel log.

    Attributes:
        flaser_index: ``(T,)`` long, the FLASER record each row belongs to (0 .. 909).
        logger_timestamps: ``(T,)`` float64 (s), equal to the FLASER records' logger timestamps.
        poses: ``(T, 3)`` float64 raw odometry poses (theta wrapped to ``[-pi, pi)``).
    """

    flaser_index: Tensor
    logger_timestamps: Tensor
    poses: Tensor

    def __len__(self) -> int:
        return int(self.poses.shape[0])


#: Odometry motion-model noise for the Intel log's raw odometry (``OdometryMotionModel(**...)``),
#: set from the measured per-step gap between raw and corrected odometry (median 5 cm / 0.045 rad).
INTEL_MOTION_NOISE = dict(alpha1=0.03, alpha2=0.01, alpha3=0.01, alpha4=0.02, min_var=1e-4)
#: Initial particle spread (m, m, rad) around the first corrected pose for tracking on the log.
INTEL_INIT_STD = (0.1, 0.1, 0.05)
#: :func:`gbptorch.mapping.build_map` settings for maps built from the Intel log: its 81.8 m
#: "no return" readings do not carve free space (they come from glass and dark surfaces as much
#: as from open space) and a beam's pass through a cell counts less (``l_free = -0.2``), so walls
#: seen at grazing angles are not carved open. Measured on the odd scans against the map of the
#: even ones (hits with a cast more than 0.5 m beyond the reading, from the corrected pose): 12 %
#: with the defaults, 5.9 % without the no-return carving, 2.6 % with both (docs/real_data.md).
INTEL_MAP_SETTINGS = dict(carve_max_range=False, l_free=-0.2)
#: The max range (m) the Intel scans are used with: every hit of the log is shorter (longest
#: 25.4 m); the 81.8 m readings become REP-117 max-range readings at 30 m.
INTEL_RANGE_MAX = 30.0


def intel_raw_odometry(path: Optional[os.PathLike] = None) -> RawOdometry:
    """Read ``intel/intel-odometry-raw.csv`` (or ``path``): columns ``flaser_index,
    logger_timestamp, odom_x, odom_y, odom_theta``; ``#`` lines are comments."""
    path = Path(path) if path is not None else dataset_path("intel", "intel-odometry-raw.csv")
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
