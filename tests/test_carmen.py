"""CARMEN log reader and the shared data helpers (gbptorch.data)."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest
import torch

from gbptorch.data import (
    flaser_angles,
    largest_reading,
    read_carmen,
    read_raw_odometry,
    shared_datasets_dir,
    shared_log_path,
    to_laser_scan,
)
from gbptorch.data import datasets as ds


def _flaser(ranges, pose=(1.0, 2.0, 0.5), odom=(1.1, 2.1, 0.6), ts=10.0) -> str:
    r = " ".join(f"{v:g}" for v in ranges)
    return (f"FLASER {len(ranges)} {r} {pose[0]} {pose[1]} {pose[2]} {odom[0]} {odom[1]} {odom[2]} "
            f"{ts} host {ts + 0.01}\n")


def _odom(x, y, th, ts) -> str:
    return f"ODOM {x} {y} {th} 0.1 0.2 0 {ts} host {ts + 0.01}\n"


def _log_text() -> str:
    return ("# message formats defined: PARAM SYNC ODOM FLASER\n"
            "PARAM robot_frontlaser_offset 0.0 nohost 0\n"
            + _odom(0, 0, 0, 1.0) + _odom(0.5, 0.1, 3.5, 2.0)
            + _flaser([1.0, 2.0, 81.83, 0.5], ts=3.0)
            + "NEFF 15\n"
            + _flaser([1.5, 2.5, 3.5, 4.5], pose=(2.0, 3.0, -3.2), ts=4.0))


def test_synthetic_log_plain_and_gzip(tmp_path):
    plain = tmp_path / "a.log"
    plain.write_text(_log_text())
    gz = tmp_path / "a.log.gz"
    with gzip.open(gz, "wt") as fh:
        fh.write(_log_text())
    for path in (plain, gz):
        log = read_carmen(path)
        f = log.flaser
        assert f.ranges.shape == (2, 4) and f.ranges.dtype == torch.float32
        assert f.laser_poses.shape == (2, 3) and f.odom_poses.shape == (2, 3)
        assert f.ranges[0].tolist() == pytest.approx([1.0, 2.0, 81.83, 0.5])
        assert f.laser_poses[0].tolist() == pytest.approx([1.0, 2.0, 0.5])
        assert f.odom_poses[0].tolist() == pytest.approx([1.1, 2.1, 0.6])
        assert f.laser_poses[1, 2].item() == pytest.approx(-3.2 + 2 * math.pi)  # wrapped to [-pi, pi)
        assert f.timestamps.tolist() == [3.0, 4.0]
        assert f.logger_timestamps.tolist() == pytest.approx([3.01, 4.01])
        assert f.line_numbers.tolist() == [5, 7]
        assert log.odom.poses.shape == (2, 3) and log.odom.timestamps.tolist() == [1.0, 2.0]
        assert log.odom.poses[1, 2].item() == pytest.approx(3.5 - 2 * math.pi)
        assert log.params == {"robot_frontlaser_offset": "0.0"}
        assert log.skipped == {"NEFF": 1}
        assert largest_reading(f) == pytest.approx(81.83, abs=1e-4)
        scan = to_laser_scan(f)  # FLASER states no max range: the largest reading
        assert scan.ranges.shape == (2, 4)
        assert scan.is_max[0].tolist() == [False, False, True, False]
        assert scan.valid.all()


@pytest.mark.parametrize("bad,why", [
    ("FLASER 4 1 2 3 1 2 0 1 2 0 5.0 host 5.0\n", "fields"),              # a beam missing
    ("FLASER 4 1 2 x 4 1 2 0 1 2 0 5.0 host 5.0\n", "non-numeric"),      # non-numeric range
    ("FLASER four 1 2 3 4 1 2 0 1 2 0 5.0 host 5.0\n", "integer"),       # bad count
    ("ODOM 1 2 3 0 0 0 5.0 host\n", "10 fields"),                        # short ODOM
    ("ODOM 1 2 nan? 0 0 0 5.0 host 5.0\n", "non-numeric"),
])
def test_malformed_line_names_file_and_line(tmp_path, bad, why):
    p = tmp_path / "bad.log"
    p.write_text(_log_text() + bad)
    with pytest.raises(ValueError, match=rf"bad\.log:8: malformed .*{why}"):
        read_carmen(p)


def test_beam_count_change_and_missing_file(tmp_path):
    p = tmp_path / "mixed.log"
    p.write_text(_flaser([1.0, 2.0]) + _flaser([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match=r"mixed\.log:2"):
        read_carmen(p)
    with pytest.raises(FileNotFoundError, match="missing.log"):
        read_carmen(tmp_path / "missing.log")


def test_robotlaser_and_rawlaser(tmp_path):
    n = 5
    r = " ".join(["1.5"] * n)
    robot = (f"ROBOTLASER1 0 -1.5708 3.1416 0.7854 30.0 0.01 0 {n} {r} 0 "
             "1.0 2.0 0.1 0.9 1.9 0.2 0.0 0.0 0.5 0.5 0.0 7.0 host 7.01\n")
    raw = f"RAWLASER1 0 -1.5708 3.1416 0.7854 30.0 0.01 0 {n} {r} 2 0.1 0.2 8.0 host 8.01\n"
    p = tmp_path / "r.log"
    p.write_text(robot + raw)
    log = read_carmen(p)
    assert log.flaser is None and log.odom is None
    rl = log.robotlaser
    assert rl.ranges.shape == (1, n) and rl.range_max == 30.0
    assert rl.laser_poses[0].tolist() == pytest.approx([1.0, 2.0, 0.1])
    assert rl.odom_poses[0].tolist() == pytest.approx([0.9, 1.9, 0.2])
    assert rl.timestamps.tolist() == [7.0]
    assert rl.angles.tolist() == pytest.approx([-1.5708 + i * 0.7854 for i in range(n)], abs=1e-6)
    assert log.rawlaser.ranges.shape == (1, n) and log.rawlaser.timestamps.tolist() == [8.0]
    scan = to_laser_scan(log)  # falls back to the ROBOTLASER1 records and their max range
    assert scan.range_max == 30.0
    p.write_text(robot.replace(" 7.0 host", " host"))
    with pytest.raises(ValueError, match=r"r\.log:1"):
        read_carmen(p)


def test_flaser_angles():
    a = flaser_angles(180, dtype=torch.float64)
    assert a[0].item() == pytest.approx(-math.pi / 2)
    assert a[-1].item() == pytest.approx(math.pi / 2 - math.pi / 180)
    assert torch.allclose(a[1:] - a[:-1], torch.full((179,), math.pi / 180, dtype=torch.float64))
    b = flaser_angles(181, dtype=torch.float64)
    assert b[0].item() == pytest.approx(-math.pi / 2) and b[-1].item() == pytest.approx(math.pi / 2)


def test_datasets_dir_env(tmp_path, monkeypatch):
    monkeypatch.setenv(ds.ENV_VAR, str(tmp_path))
    assert shared_datasets_dir() == tmp_path
    with pytest.raises(FileNotFoundError, match="intel-corrected.log.gz"):
        shared_log_path("intel")
    with pytest.raises(ValueError, match="unknown shared log 'mit'.*aces"):
        shared_log_path("mit")
    monkeypatch.setenv(ds.ENV_VAR, str(tmp_path / "absent"))
    assert shared_datasets_dir() is None
    with pytest.raises(FileNotFoundError, match=ds.ENV_VAR):
        shared_log_path("aces")


def test_raw_odometry_csv(tmp_path):
    p = tmp_path / "odo.csv"
    p.write_text("# comment\nflaser_index,logger_timestamp,odom_x,odom_y,odom_theta\n"
                 "0,1.5,0.1,0.2,0.3\n1,2.5,0.4,0.5,4.0\n")
    odo = read_raw_odometry(p)
    assert odo.flaser_index.tolist() == [0, 1]
    assert odo.poses[1, 2].item() == pytest.approx(4.0 - 2 * math.pi)
    p.write_text("flaser_index,logger_timestamp,odom_x,odom_y,odom_theta\n0,1.5,0.1,zz,0.3\n")
    with pytest.raises(ValueError, match=r"odo\.csv"):
        read_raw_odometry(p)


# ------------------------------------------------------------------ the real Intel log
@pytest.fixture(scope="module")
def intel(shared_file):
    return read_carmen(shared_file("intel", "intel-corrected.log.gz"))


def test_intel_log(intel):
    f = intel.flaser
    assert len(f) == 910 and f.num_beams == 180
    assert f.ranges.shape == (910, 180)
    assert bool(torch.isfinite(f.laser_poses).all()) and bool(torch.isfinite(f.odom_poses).all())
    # the file's timestamps go back by up to 0.86 s at 4 records (the log is stored as is)
    step = f.timestamps[1:] - f.timestamps[:-1]
    assert int((step < 0).sum()) <= 4 and float(step.min()) > -1.0
    assert len(intel.odom) == 14541
    assert float(f.ranges.max()) == pytest.approx(81.83, abs=1e-3)
    scan = to_laser_scan(f)
    assert scan.range_max == pytest.approx(81.83, abs=1e-4)  # the largest reading: "no return"
    n_max = int(scan.is_max.sum())
    assert 0 < n_max < 0.1 * scan.ranges.numel()
    assert bool((scan.ranges[scan.is_max] > 81.8).all())  # only the 81.83 m readings
    assert float(scan.ranges[scan.is_hit].max()) < 30.0
    assert scan.angles[0].item() == pytest.approx(-math.pi / 2)


def test_intel_angle_convention(intel):
    """The corrected poses make the sharpest map with angle_i = -pi/2 + i pi/180: shifting the
    beams by half a degree either way, or spreading them over a closed 180 degrees, blurs it."""
    f = intel.flaser
    r = f.ranges.double().numpy()
    p = f.laser_poses.numpy()
    i = np.arange(180)

    def cells(angles):
        m = r < 40
        th = p[:, 2:3] + angles[None]
        x = (p[:, 0:1] + r * np.cos(th))[m]
        y = (p[:, 1:2] + r * np.sin(th))[m]
        return len(np.unique(np.floor(x / 0.05).astype(np.int64) * 1_000_003 + np.floor(y / 0.05).astype(np.int64)))

    ours = cells(flaser_angles(180, dtype=torch.float64).numpy())
    for alt in (-math.pi / 2 + (i + 0.5) * math.pi / 180, -math.pi / 2 + (i - 0.5) * math.pi / 180,
                np.linspace(-math.pi / 2, math.pi / 2, 180)):
        assert ours < 0.97 * cells(alt)


def test_intel_raw_odometry(shared_file, intel):
    odo = read_raw_odometry(shared_file("intel", "intel-odometry-raw.csv"))
    assert len(odo) == 910
    assert odo.flaser_index.tolist() == list(range(910))
    torch.testing.assert_close(odo.logger_timestamps, intel.flaser.logger_timestamps, atol=1e-4, rtol=0)
    assert bool(torch.isfinite(odo.poses).all())
