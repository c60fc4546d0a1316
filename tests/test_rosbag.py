"""gbptorch.data.rosbag: ROS 1 and ROS 2 bags written with rosbags' own writers."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from gbptorch.data import RosbagLog, read_rosbag, to_laser_scan  # noqa: E402
from gbptorch.data import rosbag as rb  # noqa: E402
from gbptorch.geometry import compose, wrap_angle  # noqa: E402

T0 = 1_700_000_000  # a present-day epoch second: stamps need float64 care
SCAN = "sensor_msgs/msg/LaserScan"
ODOM = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF = "tf2_msgs/msg/TFMessage"
# the static mount: base_link -> laser_mount -> laser
MOUNT = [("base_link", "laser_mount", (0.2, 0.05, 0.3), 0.1), ("laser_mount", "laser", (0.05, -0.01, 0.02), -0.3)]


def _typestore(ros: int):
    if ros == 2:
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    return ts


def true_pose(t: np.ndarray) -> np.ndarray:
    """The known base trajectory: constant velocity and turn rate, heading crossing +-pi."""
    return np.stack([1.0 + 0.4 * t, -2.0 + 0.25 * t, wrap_angle(torch.tensor(2.9 + 0.5 * t)).numpy()], -1)


def mount_pose() -> np.ndarray:
    a = torch.tensor([MOUNT[0][2][0], MOUNT[0][2][1], MOUNT[0][3]], dtype=torch.float64)
    b = torch.tensor([MOUNT[1][2][0], MOUNT[1][2][1], MOUNT[1][3]], dtype=torch.float64)
    return compose(a, b).numpy()


class Bag:
    """Writes a bag (ROS 1 file or ROS 2 folder) from a few message builders."""

    def __init__(self, path, ros: int):
        self.path, self.ros, self.ts = path, ros, _typestore(ros)
        T = self.ts.types
        self.T = T

    def time(self, ns: int):
        return self.T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, ns: int, frame: str):
        H = self.T["std_msgs/msg/Header"]
        if self.ros == 1:
            return H(seq=0, stamp=self.time(ns), frame_id=frame)
        return H(stamp=self.time(ns), frame_id=frame)

    def quat(self, yaw: float):
        return self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def vec(self, x, y, z):
        return self.T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def scan(self, ns, ranges, frame="laser", angle_min=-math.pi / 2, inc=math.pi / 180, rmin=0.1, rmax=30.0):
        r = np.asarray(ranges, dtype=np.float32)
        return self.T[SCAN](header=self.header(ns, frame), angle_min=angle_min,
                            angle_max=angle_min + inc * (len(r) - 1), angle_increment=inc, time_increment=0.0,
                            scan_time=0.1, range_min=rmin, range_max=rmax, ranges=r,
                            intensities=np.zeros(0, dtype=np.float32))

    def pose(self, pose, z=0.0):
        T = self.T
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=float(z)),
            orientation=self.quat(float(pose[2])))

    def pose_cov(self, pose):
        return self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(pose), covariance=np.zeros(36))

    def odom(self, ns, pose, frame="odom", child="base_link"):
        T = self.T
        tw = T["geometry_msgs/msg/Twist"](linear=self.vec(0.47, 0, 0), angular=self.vec(0, 0, 0.5))
        return T[ODOM](header=self.header(ns, frame), child_frame_id=child, pose=self.pose_cov(pose),
                       twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36)))

    def truth(self, msgtype, ns, pose, frame="map", child="base_link"):
        """A ground-truth message of ``msgtype`` (Odometry, PoseStamped or PoseWithCovarianceStamped)."""
        if msgtype == ODOM:
            return self.odom(ns, pose, frame=frame, child=child)
        body = self.pose(pose, z=1.5) if msgtype == POSE else self.pose_cov(pose)
        return self.T[msgtype](header=self.header(ns, frame), pose=body)

    def tf(self, ns, edges):
        T = self.T
        trs = [T["geometry_msgs/msg/TransformStamped"](
            header=self.header(ns, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=self.vec(*xyz), rotation=self.quat(yaw)))
            for parent, child, xyz, yaw in edges]
        return T[TF](transforms=trs)

    def write(self, messages: dict):
        """``messages``: topic -> list of (record time ns, msg); a topic with [] gets a
        connection and no messages."""
        ser = self.ts.serialize_ros1 if self.ros == 1 else self.ts.serialize_cdr
        W = Writer1(self.path) if self.ros == 1 else Writer2(self.path, version=9)
        with W as w:
            for topic, msgs in messages.items():
                msgtype = {"/tf": TF, "/tf_static": TF}.get(topic)
                if msgtype is None:
                    msgtype = msgs[0][1].__msgtype__ if msgs else SCAN
                conn = w.add_connection(topic, msgtype, typestore=self.ts)
                for ns, m in msgs:
                    w.write(conn, ns, ser(m, msgtype))
        return self.path


def ns_of(t: float) -> int:
    return T0 * 1_000_000_000 + int(round(t * 1e9))


RANGES = [1.0, 2.5, math.inf, -math.inf, math.nan, 45.0, 0.05, 29.0]


def standard(bag: Bag, scans_t=None, odom=True, tf_static=True, tf_odom=False, ranges=RANGES, **scan_kw):
    """Odometry at 20 Hz over 0..3 s, scans at 10 Hz at 0.013 + 0.1 k (k = 0..27)."""
    odom_t = np.arange(61) * 0.05
    scans_t = 0.013 + 0.1 * np.arange(28) if scans_t is None else np.asarray(scans_t)
    msgs = {"/scan": [(ns_of(t) + 1000, bag.scan(ns_of(t), ranges, **scan_kw)) for t in scans_t]}
    poses = true_pose(odom_t)
    if odom:
        msgs["/odom"] = [(ns_of(t), bag.odom(ns_of(t), p)) for t, p in zip(odom_t, poses)]
    if tf_static:
        msgs["/tf_static"] = [(ns_of(0.0), bag.tf(ns_of(0.0), MOUNT))]
    if tf_odom:
        msgs["/tf"] = [(ns_of(t), bag.tf(ns_of(t), [("odom", "base_link", (p[0], p[1], 0.0), p[2])]))
                       for t, p in zip(odom_t, poses)]
    return msgs, scans_t


def _bag_path(tmp_path, ros, name="run"):
    return tmp_path / (f"{name}.bag" if ros == 1 else name)


def _check_poses(log: RosbagLog, scans_t):
    want = true_pose(np.asarray(scans_t))
    got = log.laser.odom_poses.numpy()
    assert got.shape == (len(scans_t), 3)
    d = got - want
    d[:, 2] = wrap_angle(torch.tensor(d[:, 2])).numpy()
    assert np.abs(d).max() < 1e-6
    m = mount_pose()
    np.testing.assert_allclose(log.extrinsic.numpy(), np.tile(m, (len(scans_t), 1)), atol=1e-9)
    want_laser = compose(torch.tensor(want), torch.tensor(m).expand(len(scans_t), 3)).numpy()
    dl = log.laser.laser_poses.numpy() - want_laser
    dl[:, 2] = wrap_angle(torch.tensor(dl[:, 2])).numpy()
    assert np.abs(dl).max() < 1e-6
    np.testing.assert_allclose(log.laser.timestamps.numpy(), T0 + np.asarray(scans_t), rtol=0, atol=1e-6)


@pytest.mark.parametrize("ros", [1, 2])
def test_odometry_poses_extrinsic_and_scans(tmp_path, ros):
    bag = Bag(_bag_path(tmp_path, ros), ros)
    msgs, scans_t = standard(bag)
    log = read_rosbag(bag.write(msgs))
    assert log.pose_source == "odom"
    assert (log.base_frame, log.laser_frame, log.odom_frame) == ("base_link", "laser", "odom")
    _check_poses(log, scans_t)
    # headings cross +-pi within the run and stay wrapped
    th = log.laser.odom_poses[:, 2]
    assert bool((th >= -math.pi).all() and (th < math.pi).all()) and float(th.max() - th.min()) > 5
    # ranges round-trip, REP-117 values kept; angles from angle_min / angle_increment
    rec = log.laser
    want_r = np.tile(np.asarray(RANGES, dtype=np.float32), (len(scans_t), 1))
    np.testing.assert_array_equal(rec.ranges.numpy(), want_r)
    a32 = np.float64(np.float32(-math.pi / 2)) + np.arange(len(RANGES)) * np.float64(np.float32(math.pi / 180))
    np.testing.assert_allclose(rec.angles.numpy(), a32, atol=1e-6)
    assert rec.range_max == pytest.approx(30.0) and rec.range_min == pytest.approx(0.1)
    scan = to_laser_scan(log)
    assert scan.ranges.shape == (len(scans_t), len(RANGES))
    assert scan.range_min == pytest.approx(0.1) and scan.range_max == pytest.approx(30.0)
    assert scan.valid[0].tolist() == [True, True, True, False, False, True, False, True]
    assert scan.is_max[0].tolist() == [False, False, True, False, False, True, False, False]
    assert scan.is_hit[0].tolist() == [True, True, False, False, False, False, False, True]
    # the odometry samples read
    assert len(log.odom) == 61 and log.odom.velocities[0, 0] == pytest.approx(0.47)


@pytest.mark.parametrize("ros", [1, 2])
def test_tf_base_pose_when_no_odometry_topic(tmp_path, ros):
    bag = Bag(_bag_path(tmp_path, ros), ros)
    msgs, scans_t = standard(bag, odom=False, tf_odom=True)
    log = read_rosbag(bag.write(msgs))
    assert log.pose_source == "tf" and log.odom_topic is None
    _check_poses(log, scans_t)
    # asking for tf explicitly on a bag that has odometry too gives the same poses
    bag2 = Bag(_bag_path(tmp_path, ros, "both"), ros)
    msgs2, _ = standard(bag2, odom=True, tf_odom=True)
    log2 = read_rosbag(bag2.write(msgs2), pose_source="tf")
    assert log2.pose_source == "tf"
    torch.testing.assert_close(log2.laser.odom_poses, log.laser.odom_poses, atol=1e-9, rtol=0)


def test_dynamic_extrinsic_and_selected_topics(tmp_path):
    """Topics by argument; the mount published on /tf (not static) is interpolated too."""
    bag = Bag(tmp_path / "sel", 2)
    odom_t = np.arange(61) * 0.05
    scans_t = 0.013 + 0.1 * np.arange(20)
    poses = true_pose(odom_t)
    msgs = {
        "/front/scan": [(ns_of(t), bag.scan(ns_of(t), [1.0, 2.0, 3.0])) for t in scans_t],
        "/wheel/odom": [(ns_of(t), bag.odom(ns_of(t), p)) for t, p in zip(odom_t, poses)],
        "/tf": [(ns_of(t), bag.tf(ns_of(t), MOUNT)) for t in odom_t],
    }
    log = read_rosbag(bag.write(msgs), scan_topic="/front/scan", odom_topic="/wheel/odom")
    assert log.scan_topic == "/front/scan" and log.odom_topic == "/wheel/odom"
    _check_poses(log, scans_t)


@pytest.mark.parametrize("ros", [1, 2])
def test_scans_outside_the_odometry_span(tmp_path, ros):
    bag = Bag(_bag_path(tmp_path, ros), ros)
    msgs, _ = standard(bag, scans_t=[-0.2, 0.5, 1.0, 3.5])
    path = bag.write(msgs)
    with pytest.warns(UserWarning, match="2 of 4 scans"):
        log = read_rosbag(path)
    assert len(log.laser) == 2 and log.dropped == 2
    _check_poses(log, [0.5, 1.0])
    with pytest.raises(ValueError, match="outside the time span"):
        read_rosbag(path, outside="error")
    log = read_rosbag(path, outside="clamp")
    assert len(log.laser) == 4
    np.testing.assert_allclose(log.laser.odom_poses[0].numpy(), true_pose(np.array([0.0]))[0], atol=1e-9)


def test_negative_increment_and_full_circle_scans(tmp_path):
    bag = Bag(tmp_path / "rev", 2)
    msgs, _ = standard(bag, ranges=[1.0, 2.0, 3.0, 4.0], angle_min=0.3, inc=-0.1)
    log = read_rosbag(bag.write(msgs))
    np.testing.assert_allclose(log.laser.angles.numpy(), [0.0, 0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_array_equal(log.laser.ranges[0].numpy(), [4.0, 3.0, 2.0, 1.0])
    # 8 beams over 360 degrees starting at 0: wrapped to [-pi, pi) and rotated to start at -pi
    bag = Bag(tmp_path / "circle", 2)
    msgs, _ = standard(bag, ranges=[float(i) + 1 for i in range(8)], angle_min=0.0, inc=2 * math.pi / 8)
    log = read_rosbag(bag.write(msgs))
    np.testing.assert_allclose(log.laser.angles.numpy(), -math.pi + np.arange(8) * math.pi / 4, atol=1e-6)
    np.testing.assert_array_equal(log.laser.ranges[0].numpy(), [5, 6, 7, 8, 1, 2, 3, 4])
    to_laser_scan(log)  # strictly increasing angles


# ------------------------------------------------------------------ errors
def test_missing_and_corrupt_bags(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.bag"):
        read_rosbag(tmp_path / "nothere.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all" * 100)
    with pytest.raises(ValueError, match="junk.bag"):
        read_rosbag(junk)
    # a truncated ROS 1 bag
    bag = Bag(tmp_path / "full.bag", 1)
    msgs, _ = standard(bag)
    data = bag.write(msgs).read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.bag"):
        read_rosbag(cut)
    # a ROS 2 folder with a broken metadata.yaml; a ROS 1 bag under another name
    bad = tmp_path / "bad2"
    bad.mkdir()
    (bad / "metadata.yaml").write_text("rosbag2_bagfile_information: [oops\n")
    with pytest.raises(ValueError, match="bad2"):
        read_rosbag(bad)
    renamed = tmp_path / "run.dat"
    renamed.write_bytes(data)
    with pytest.raises(ValueError, match=r"run\.dat.*\.bag suffix"):
        read_rosbag(renamed)


@pytest.mark.parametrize("ros", [1, 2])
def test_missing_topics_and_no_scans(tmp_path, ros):
    bag = Bag(_bag_path(tmp_path, ros), ros)
    msgs, _ = standard(bag)
    path = bag.write(msgs)
    with pytest.raises(ValueError, match=r"run.*no topic '/laser'.*topics: /odom"):
        read_rosbag(path, scan_topic="/laser")
    with pytest.raises(ValueError, match=r"topic '/odom' has type nav_msgs/msg/Odometry, expected sensor_msgs"):
        read_rosbag(path, scan_topic="/odom")
    with pytest.raises(ValueError, match=r"no topic '/wheel_odom' \(odometry\)"):
        read_rosbag(path, odom_topic="/wheel_odom", pose_source="odom")
    # no odometry topic and no tf odom -> base_link: names the frames and the missing topic
    with pytest.raises(ValueError, match=r"frame 'odom' to frame 'base_link'.*'/wheel_odom' absent"):
        read_rosbag(path, odom_topic="/wheel_odom")
    empty = Bag(_bag_path(tmp_path, ros, "empty"), ros)
    msgs = {"/scan": [], "/tf_static": [(ns_of(0), empty.tf(ns_of(0), MOUNT))]}
    with pytest.raises(ValueError, match=r"empty.*'/scan' has no messages"):
        read_rosbag(empty.write(msgs))


@pytest.mark.parametrize("ros", [1, 2])
def test_varying_scans(tmp_path, ros):
    bag = Bag(_bag_path(tmp_path, ros, "beams"), ros)
    msgs, _ = standard(bag)
    msgs["/scan"][5] = (msgs["/scan"][5][0], bag.scan(ns_of(0.513), [1.0, 2.0]))
    with pytest.raises(ValueError, match=r"beams.*'/scan' scan 5 .* has 2 beams, the first scan 8"):
        read_rosbag(bag.write(msgs))
    bag = Bag(_bag_path(tmp_path, ros, "angles"), ros)
    msgs, _ = standard(bag)
    msgs["/scan"][3] = (msgs["/scan"][3][0], bag.scan(ns_of(0.313), RANGES, angle_min=-1.0))
    with pytest.raises(ValueError, match=r"angles.*'/scan' scan 3 .*beam angles change"):
        read_rosbag(bag.write(msgs))


@pytest.mark.parametrize("ros", [1, 2])
def test_missing_transforms(tmp_path, ros):
    bag = Bag(_bag_path(tmp_path, ros), ros)
    msgs, _ = standard(bag, tf_static=False)
    path = bag.write(msgs)
    with pytest.raises(ValueError, match=r"run.*from frame 'base_link' to frame 'laser'"):
        read_rosbag(path)
    bag = Bag(_bag_path(tmp_path, ros, "half"), ros)
    msgs, _ = standard(bag, tf_static=False)
    msgs["/tf_static"] = [(ns_of(0), bag.tf(ns_of(0), MOUNT[:1]))]  # laser_mount -> laser missing
    with pytest.raises(ValueError, match=r"'base_link' to frame 'laser'.*frames in the bag's tf: base_link, laser_mount"):
        read_rosbag(bag.write(msgs))


def test_upside_down_laser_is_rejected(tmp_path):
    bag = Bag(tmp_path / "flip", 2)
    msgs, _ = standard(bag, tf_static=False)
    T = bag.T
    flip = T["geometry_msgs/msg/TransformStamped"](
        header=bag.header(ns_of(0), "base_link"), child_frame_id="laser",
        transform=T["geometry_msgs/msg/Transform"](translation=bag.vec(0, 0, 0.3),
                                                   rotation=T["geometry_msgs/msg/Quaternion"](x=1.0, y=0.0, z=0.0, w=0.0)))
    msgs["/tf_static"] = [(ns_of(0), T[TF](transforms=[flip]))]
    with pytest.raises(ValueError, match="upside down"):
        read_rosbag(bag.write(msgs))


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="pose_source"):
        read_rosbag(tmp_path, pose_source="gps")
    with pytest.raises(ValueError, match="outside"):
        read_rosbag(tmp_path, outside="ignore")


def test_without_rosbags_import_error(monkeypatch):
    for mod in ("rosbags", "rosbags.highlevel", "rosbags.typesys"):
        monkeypatch.setitem(sys.modules, mod, None)
    with pytest.raises(ImportError, match=r"pip install gbptorch\[ros\]"):
        read_rosbag("whatever.bag")


@pytest.mark.e2e
def test_gbptorch_data_imports_without_rosbags():
    """In a fresh interpreter whose imports of rosbags fail."""
    code = ("import sys\n"
            "class Block:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'rosbags' or name.startswith('rosbags.'):\n"
            "            raise ImportError('blocked')\n"
            "sys.meta_path.insert(0, Block())\n"
            "import gbptorch.data\n"
            "from gbptorch.data import read_rosbag\n"
            "try:\n"
            "    read_rosbag('x.bag')\n"
            "except ImportError as e:\n"
            "    assert 'pip install gbptorch[ros]' in str(e), e\n"
            "    print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_gbptorch_data_imports_without_rosbags_in_this_process(monkeypatch):
    """The same in this process: rosbags hidden (its ``sys.modules`` entries ``None``, so importing
    it fails) and gbptorch.data imported afresh; everything is put back afterwards."""
    import importlib

    import gbptorch

    before = gbptorch.data
    monkeypatch.setattr(gbptorch, "data", before)  # the fresh import rebinds the attribute
    for name in [n for n in sys.modules if n == "gbptorch.data" or n.startswith("gbptorch.data.")]:
        monkeypatch.delitem(sys.modules, name)
    hidden = [n for n in sys.modules if n == "rosbags" or n.startswith("rosbags.")]
    assert "rosbags" in hidden
    for name in hidden:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError):
        importlib.import_module("rosbags.highlevel")
    data = importlib.import_module("gbptorch.data")
    assert data is not before and sys.modules["gbptorch.data.rosbag"] is not rb  # imported afresh
    with pytest.raises(ImportError, match=r"pip install gbptorch\[ros\]"):
        data.read_rosbag("x.bag")


def test_slerp_and_yaw_helpers():
    q0 = np.array([[0.0, 0.0, math.sin(1.5), math.cos(1.5)]])   # yaw 3.0
    q1 = np.array([[0.0, 0.0, math.sin(-1.5), math.cos(-1.5)]])  # yaw -3.0
    mid = rb._slerp(q0, q1, np.array([0.5]))
    assert abs(abs(float(rb._yaw(mid)[0])) - math.pi) < 1e-9  # shortest arc, through +-pi


# ------------------------------------------------------------------ ground truth
def truth_traj(t: np.ndarray) -> np.ndarray:
    """The known ground-truth base trajectory (not the odometry's), heading crossing +pi."""
    return np.stack([0.5 + 0.3 * t, 1.0 - 0.2 * t, wrap_angle(torch.tensor(3.0 + 0.7 * t)).numpy()], -1)


def with_truth(bag: Bag, msgs: dict, msgtype=ODOM, truth_t=None, topic="/ground_truth", **kw) -> dict:
    """Truth messages every 0.15 s over 0..3 s (between the scan stamps) on ``topic``."""
    truth_t = np.arange(21) * 0.15 if truth_t is None else np.asarray(truth_t)
    msgs[topic] = [(ns_of(t), bag.truth(msgtype, ns_of(t), p, **kw)) for t, p in zip(truth_t, truth_traj(truth_t))]
    return msgs


def _check_truth(log: RosbagLog, scans_t):
    want = compose(torch.tensor(truth_traj(np.asarray(scans_t))), torch.tensor(mount_pose())).numpy()
    got = log.truth_poses
    assert got.dtype == torch.float64 and got.shape == (len(scans_t), 3)
    d = got.numpy() - want
    d[:, 2] = wrap_angle(torch.tensor(d[:, 2])).numpy()
    assert np.abs(d).max() < 1e-6


@pytest.mark.parametrize("msgtype, ros", [(ODOM, 2), (POSE, 2), (POSE_COV, 1)])
def test_truth_topic_gives_laser_truth_poses(tmp_path, msgtype, ros):
    bag = Bag(_bag_path(tmp_path, ros), ros)
    msgs, scans_t = standard(bag)
    log = read_rosbag(bag.write(with_truth(bag, msgs, msgtype)), truth_topic="/ground_truth")
    assert (log.truth_topic, log.truth_frame) == ("/ground_truth", "map")
    _check_truth(log, scans_t)  # interpolated between the 0.15 s messages, composed with the mount
    _check_poses(log, scans_t)  # the odometry and laser poses as without a truth topic
    assert log.dropped == 0


def test_without_truth_topic_nothing_changes(tmp_path):
    bag = Bag(_bag_path(tmp_path, 2), 2)
    msgs, _ = standard(bag)
    path = bag.write(with_truth(bag, msgs))
    plain, truth = read_rosbag(path), read_rosbag(path, truth_topic="/ground_truth")
    assert (plain.truth_poses, plain.truth_topic, plain.truth_frame) == (None, None, None)
    for attr in ("ranges", "odom_poses", "laser_poses", "timestamps", "logger_timestamps"):
        torch.testing.assert_close(getattr(truth.laser, attr), getattr(plain.laser, attr), rtol=0, atol=0,
                                   equal_nan=True)
    torch.testing.assert_close(truth.extrinsic, plain.extrinsic, rtol=0, atol=0)


def test_truth_topic_errors(tmp_path):
    bag = Bag(_bag_path(tmp_path, 2), 2)
    msgs, _ = standard(bag)
    path = bag.write(with_truth(bag, msgs, ODOM, child="other_robot"))
    with pytest.raises(ValueError, match=r"topic '/scan' has type sensor_msgs/msg/LaserScan, expected "
                                         r"nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped or "
                                         r"geometry_msgs/msg/PoseWithCovarianceStamped"):
        read_rosbag(path, truth_topic="/scan")
    with pytest.raises(ValueError, match=r"run: no topic '/gt' \(ground truth\) in the bag; topics: "
                                         r"/ground_truth \(nav_msgs/msg/Odometry\), /odom"):
        read_rosbag(path, truth_topic="/gt")
    with pytest.raises(ValueError, match=r"'/ground_truth' \(ground truth\) has child_frame_id 'other_robot', "
                                         r"the base frame is 'base_link'"):
        read_rosbag(path, truth_topic="/ground_truth")


def test_scans_outside_the_truth_span(tmp_path):
    """Truth over 0.4..2.0 s, odometry over 0..3 s: the scans outside the truth follow ``outside``."""
    bag = Bag(_bag_path(tmp_path, 2), 2)
    msgs, scans_t = standard(bag)
    path = bag.write(with_truth(bag, msgs, POSE, truth_t=0.4 + 0.1 * np.arange(17)))
    with pytest.warns(UserWarning, match=r"12 of 28 scans.*the ground truth \(topic '/ground_truth'\)"):
        log = read_rosbag(path, truth_topic="/ground_truth")
    inside = scans_t[(scans_t >= 0.4) & (scans_t <= 2.0)]
    assert len(inside) == 16 and log.dropped == 12
    for v in (log.laser.ranges, log.laser.odom_poses, log.laser.laser_poses, log.laser.timestamps,
              log.laser.logger_timestamps, log.extrinsic, log.truth_poses):
        assert v.shape[0] == 16
    _check_truth(log, inside)
    _check_poses(log, inside)
    with pytest.raises(ValueError, match=r"outside the time span of the ground truth \(topic '/ground_truth'\)"):
        read_rosbag(path, truth_topic="/ground_truth", outside="error")
    log = read_rosbag(path, truth_topic="/ground_truth", outside="clamp")
    assert len(log.laser) == 28 and log.dropped == 0
    _check_truth(log, np.clip(scans_t, 0.4, 2.0))  # the end poses held
    _check_poses(log, scans_t)
