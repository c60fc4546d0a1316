"""Data: CARMEN logs and the shared reference data sets."""

from gbptorch.data.carmen import (
    INTEL_MAX_RANGE,
    CarmenLog,
    LaserRecords,
    OdometryRecords,
    RawLaserRecords,
    flaser_angles,
    read_carmen,
    to_laser_scan,
)
from gbptorch.data.datasets import (
    RawOdometry,
    dataset_path,
    intel_log,
    intel_raw_odometry,
    read_intel,
    shared_datasets_dir,
)

__all__ = [
    "INTEL_MAX_RANGE",
    "CarmenLog",
    "LaserRecords",
    "OdometryRecords",
    "RawLaserRecords",
    "flaser_angles",
    "read_carmen",
    "to_laser_scan",
    "RawOdometry",
    "dataset_path",
    "intel_log",
    "intel_raw_odometry",
    "read_intel",
    "shared_datasets_dir",
]
