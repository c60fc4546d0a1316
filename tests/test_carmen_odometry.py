"""Raw odometry rebuilt from a corrected CARMEN log's ODOM records (gbptorch.data.carmen)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gbptorch.data import (
    read_raw_odometry,
    odometry_restarts,
    raw_odometry_from_corrected,
    read_carmen,
    rebuild_raw_odometry,
)
from gbptorch.geometry import compose, relative, wrap_angle


def _raw_trajectory(n: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """Known raw odometry: a curvy drive from the origin, heading through +-pi, at 10 Hz."""
    t = 5.0 + 0.1 * np.arange(n)
    v = 0.3 + 0.1 * np.sin(0.05 * np.arange(n))
    w = 0.4 + 0.3 * np.cos(0.07 * np.arange(n))
    p = np.zeros((n, 3))
    p[0] = (0.0, 0.0, 2.5)
    for k in range(1, n):
        x, y, th = p[k - 1]
        p[k] = (x + 0.1 * v[k] * math.cos(th), y + 0.1 * v[k] * math.sin(th), th + 0.1 * w[k])
    p[:, 2] = wrap_angle(torch.tensor(p[:, 2])).numpy()
    return t, p


def _f(v) -> str:
    return repr(float(v))  # full precision


def _odom(p, ts) -> str:
    return f"ODOM {_f(p[0])} {_f(p[1])} {_f(p[2])} 0.3 0.4 0 {_f(ts)} host {_f(ts)}\n"


def _flaser(p, odom, ts) -> str:
    r = " ".join(["1.5"] * 4)
    return (f"FLASER 4 {r} {_f(p[0])} {_f(p[1])} {_f(p[2])} {_f(odom[0])} {_f(odom[1])} {_f(odom[2])} "
            f"{_f(ts)} host {_f(ts)}\n")


def corrected_log(scan_steps, jitter=True, seed=0):
    """A log as the Radish corrected logs are written: after each FLASER (at the time of the
    ODOM record just before it, carrying the corrected pose), an ODOM record with the corrected
    pose and timestamp 0, then the raw increments continued from the corrected pose."""
    rng = np.random.default_rng(seed)
    t, raw = _raw_trajectory()
    lines = ["# message formats defined: PARAM SYNC ODOM FLASER\n", "PARAM robot_frontlaser_offset 0.0 nohost 0\n"]
    anchor_raw, anchor_written = None, None  # written = anchor_written o relative(anchor_raw, raw)
    tt = torch.tensor
    scan_set = set(scan_steps)
    for k in range(len(t)):
        if anchor_raw is None:
            written = raw[k]
        else:
            written = compose(tt(anchor_written), relative(tt(anchor_raw), tt(raw[k]))).numpy()
        ts = t[k]
        if jitter and k not in scan_set and k % 7 == 3:
            ts = t[k] + 0.25  # out-of-order timestamps, as in the Intel log
        lines.append(_odom(written, float(ts)))
        if k in scan_set:
            corr = written + np.array([rng.normal(0, 0.3), rng.normal(0, 0.3), rng.normal(0, 0.2)])
            corr[2] = float(wrap_angle(tt(corr[2:3]))[0])
            lines.append(_flaser(corr, corr, float(t[k])))
            lines.append("NEFF 12.5\n")
            lines.append(_odom(corr, 0.0))
            anchor_raw, anchor_written = raw[k], corr
    return "".join(lines), t, raw


def _close(a, b, tol):
    d = torch.as_tensor(a, dtype=torch.float64) - torch.as_tensor(b, dtype=torch.float64)
    d[..., 2] = wrap_angle(d[..., 2])
    assert float(d.abs().max()) < tol, float(d.abs().max())


def test_corrected_log_restarts_undone(tmp_path):
    steps = [10, 17, 25, 40, 41, 60, 88, 119]
    text, t, raw = corrected_log(steps)
    path = tmp_path / "corrected.log"
    path.write_text(text)
    log = read_carmen(path)
    restarts = odometry_restarts(log)
    assert int(restarts.sum()) == len(steps)
    # the corrected log's ODOM track jumps at every restart; the rebuilt one is the raw odometry
    cont = rebuild_raw_odometry(log)
    keep = ~restarts
    _close(cont.poses[keep], raw, 1e-9)
    _close(cont.poses[restarts], raw[steps], 1e-9)
    # restart records get the time of the laser record they restart from
    np.testing.assert_allclose(cont.timestamps[restarts].numpy(), t[steps])
    ro = raw_odometry_from_corrected(log)
    assert ro.flaser_index.tolist() == list(range(len(steps)))
    assert ro.poses.shape == (len(steps), 3) and ro.poses.dtype == torch.float64
    _close(ro.poses, raw[steps], 1e-9)
    torch.testing.assert_close(ro.logger_timestamps, log.flaser.logger_timestamps)
    # the corrected poses are far off the raw odometry, so the rebuild did something
    assert float((log.flaser.odom_poses[:, :2] - ro.poses[:, :2]).norm(dim=1).max()) > 0.2
    # a path works as well as a parsed log
    torch.testing.assert_close(raw_odometry_from_corrected(path).poses, ro.poses, rtol=0, atol=0)


def test_raw_log_is_interpolated_at_scan_times(tmp_path):
    """No restarts in a raw log: the ODOM records, interpolated at the laser timestamps between
    the records around each laser record (linear in x, y; shortest arc in theta)."""
    t, raw = _raw_trajectory(30)
    lines = []
    want = []
    for k in range(len(t)):
        lines.append(_odom(raw[k], float(t[k])))
        if k in (3, 11, 20) and k + 1 < len(t):
            a = 0.3
            p = raw[k] + a * (raw[k + 1] - raw[k])
            p[2] = raw[k][2] + a * float(wrap_angle(torch.tensor(raw[k + 1][2] - raw[k][2])))
            want.append(p)
            lines.append(_flaser(p, p, float(t[k] + a * 0.1)))
    path = tmp_path / "raw.log"
    path.write_text("".join(lines))
    log = read_carmen(path)
    assert not bool(odometry_restarts(log).any())
    _close(rebuild_raw_odometry(log).poses, raw, 1e-9)
    _close(raw_odometry_from_corrected(log).poses, torch.tensor(np.array(want)), 1e-9)


def test_heading_interpolation_takes_the_short_arc(tmp_path):
    a, b = (0.0, 0.0, 3.1), (0.1, 0.0, -3.1)
    text = _odom(a, 1.0) + _flaser((0.05, 0, 3.13), (0.05, 0, 3.13), 1.5) + _odom(b, 2.0)
    path = tmp_path / "wrap.log"
    path.write_text(text)
    ro = raw_odometry_from_corrected(read_carmen(path))
    assert abs(abs(float(ro.poses[0, 2])) - math.pi) < 1e-9
    assert float(ro.poses[0, 0]) == pytest.approx(0.05)


def test_laser_records_outside_the_odometry(tmp_path):
    t, raw = _raw_trajectory(10)
    early = raw[0] + 0.1  # not raw[0]: an ODOM record right after with its pose would be a restart
    text = (_flaser(early, early, 1.0) + "".join(_odom(raw[k], float(t[k])) for k in range(10))
            + _flaser(raw[9], raw[9], float(t[9]) + 1.0))
    path = tmp_path / "outside.log"
    path.write_text(text)
    log = read_carmen(path)
    with pytest.raises(ValueError, match=r"outside\.log:1: 2 laser record\(s\) lie before the first or after the last"):
        raw_odometry_from_corrected(log)
    assert len(raw_odometry_from_corrected(log, outside="drop")) == 0
    ro = raw_odometry_from_corrected(log, outside="clamp")
    _close(ro.poses, raw[[0, 9]], 1e-12)
    # a laser record at the last ODOM record's time is covered
    text = "".join(_odom(raw[k], float(t[k])) for k in range(10)) + _flaser(raw[9], raw[9], float(t[9]))
    path.write_text(text)
    _close(raw_odometry_from_corrected(read_carmen(path)).poses, raw[[9]], 1e-12)


def test_errors_name_the_file(tmp_path):
    path = tmp_path / "no_odom.log"
    path.write_text(_flaser((0, 0, 0), (0, 0, 0), 1.0))
    with pytest.raises(ValueError, match=r"no_odom\.log: no ODOM records"):
        raw_odometry_from_corrected(path)
    path = tmp_path / "no_laser.log"
    path.write_text(_odom((0, 0, 0), 1.0))
    with pytest.raises(ValueError, match=r"no_laser\.log: no FLASER records"):
        raw_odometry_from_corrected(path)
    with pytest.raises(ValueError, match="outside must be"):
        raw_odometry_from_corrected(path, outside="keep")
    with pytest.raises(ValueError, match="laser must be"):
        raw_odometry_from_corrected(path, laser="rear")


def test_intel_matches_the_published_raw_odometry(shared_file):
    """The Intel log's rebuilt raw odometry against intel-odometry-raw.csv (from the GMapping
    .gfs file): per-scan increments agree to 0.5 mm / 1e-4 rad (the .gfs rounding)."""
    ref = read_raw_odometry(shared_file("intel", "intel-odometry-raw.csv"))
    log = read_carmen(shared_file("intel", "intel-corrected.log.gz"))
    assert int(odometry_restarts(log).sum()) == len(log.flaser) == 910
    ro = raw_odometry_from_corrected(log)
    assert len(ro) == len(ref) == 910
    torch.testing.assert_close(ro.logger_timestamps, ref.logger_timestamps)
    inc = relative(ro.poses[:-1], ro.poses[1:])
    inc_ref = relative(ref.poses[:-1], ref.poses[1:])
    d = inc - inc_ref
    d[:, 2] = wrap_angle(d[:, 2])
    assert float(d[:, :2].norm(dim=1).max()) < 5e-4
    assert float(d[:, 2].abs().max()) < 1e-4
    # the first scan's raw pose: the log's ODOM record before it (the .gfs rounds to mm)
    _close(ro.poses[0], ref.poses[0], 5e-3)
