"""Data: CARMEN logs, ROS bags (:mod:`gbptorch.data.rosbag`, needs ``pip install gbptorch[ros]``)
and the shared reference data sets."""

from gbptorch.data.carmen import (
    INTEL_MAX_RANGE,
    CarmenLog,
    LaserRecords,
    OdometryRecords,
    RawLaserRecords,
    flaser_angles,
    interpolate_poses,
    odometry_restarts,
    raw_odometry_from_corrected,
    read_carmen,
    rebuild_raw_odometry,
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
from gbptorch.data.rosbag import RosbagLog, read_rosbag  # imports rosbags only when a bag is read

__all__ = [
    "INTEL_MAX_RANGE",
    "CarmenLog",
    "LaserRecords",
    "OdometryRecords",
    "RawLaserRecords",
    "flaser_angles",
    "read_carmen",
    "to_laser_scan",
    "interpolate_poses",
    "odometry_restarts",
    "rebuild_raw_odometry",
    "raw_odometry_from_corrected",
    "RosbagLog",
    "read_rosbag",
    "RawOdometry",
    "dataset_path",
    "intel_log",
    "intel_raw_odometry",
    "read_intel",
    "shared_datasets_dir",
]
