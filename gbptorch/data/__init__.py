"""Data: CARMEN logs, ROS bags (:mod:`gbptorch.data.rosbag`, needs ``pip install gbptorch[ros]``)
and the shared reference data sets."""

from gbptorch.data.carmen import (
    CarmenLog,
    LaserRecords,
    OdometryRecords,
    RawLaserRecords,
    flaser_angles,
    interpolate_poses,
    largest_reading,
    odometry_restarts,
    raw_odometry_from_corrected,
    read_carmen,
    rebuild_raw_odometry,
    to_laser_scan,
)
from gbptorch.data.datasets import (
    SHARED_LOGS,
    RawOdometry,
    dataset_path,
    read_raw_odometry,
    read_shared_log,
    shared_datasets_dir,
    shared_log_path,
)
from gbptorch.data.rosbag import RosbagLog, read_rosbag  # imports rosbags only when a bag is read

__all__ = [
    "largest_reading",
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
    "SHARED_LOGS",
    "shared_log_path",
    "read_shared_log",
    "read_raw_odometry",
    "shared_datasets_dir",
]
