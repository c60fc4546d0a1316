"""A reader for ROS 1 and ROS 2 bags (laser scans, odometry and tf) through ``rosbags``.

``rosbags`` (pure Python, no ROS installation) is an optional dependency: install it with
``pip install gbptorch[ros]`` (or ``pip install rosbags``). It is imported when a bag is read,
so the rest of gbptorch works without it.

What is read:
    * ``sensor_msgs/msg/LaserScan`` on ``scan_topic`` (default ``/scan``): one scan per message,
      stamped with its ``header.stamp``; the laser frame is its ``header.frame_id``.
    * the base pose: ``nav_msgs/msg/Odometry`` on ``odom_topic`` (default ``/odom``;
      ``pose.pose`` in ``header.frame_id``, of the robot frame ``child_frame_id``), or the tf chain
      ``odom_frame -> base_frame`` when the bag has no such topic (``pose_source="auto"``) or when
      asked (``pose_source="tf"``).
    * ``tf2_msgs/msg/TFMessage`` on ``/tf`` and ``/tf_static``: the laser's extrinsic (the chain
      ``base_frame -> laser frame``, any number of hops, static or dynamic) and, for
      ``pose_source="tf"``, the base pose.
    * optionally, the base's ground-truth pose on ``truth_topic``: ``nav_msgs/msg/Odometry``,
      ``geometry_msgs/msg/PoseStamped`` or ``geometry_msgs/msg/PoseWithCovarianceStamped``, in
      its ``header.frame_id`` (the truth frame).

Convention (as :mod:`gbptorch.data.carmen`):
    Poses are planar ``(x, y, theta)`` in metres and radians, ``theta`` wrapped to ``[-pi, pi)``:
    3-D transforms are composed in 3-D and then projected (x, y and the yaw of the x axis).
    Base poses and dynamic transforms are interpolated at the scan stamps: linear in
    translation, shortest arc (slerp) in rotation. ``odom_poses`` is the base pose in the odometry
    frame; ``laser_poses = odom_poses o extrinsic`` is the laser's pose in that frame, and
    ``truth_poses = truth o extrinsic`` the laser's ground-truth pose in the truth frame.

    Beam angles are ``angle_min + i * angle_increment`` wrapped to ``[-pi, pi)`` and made strictly
    increasing (counter-clockwise), as :class:`~gbptorch.scans.LaserScan` needs: a scan with a
    negative increment is reversed and a 360 degree scan that crosses ``+-pi`` is rotated; the
    ranges are permuted with the angles. A scan whose ``angle_max`` is not its last beam's angle
    ``angle_min + angle_increment * (n - 1)`` (to within half an increment) is rejected with a
    ``ValueError`` naming the topic, the scan and the fields. Ranges keep their REP-117 values
    (``+inf`` no return, ``-inf`` too close, ``NaN`` invalid); ``range_max`` and ``range_min``
    are the messages' ``range_max`` / ``range_min`` and
    :func:`~gbptorch.data.carmen.to_laser_scan` applies them.

    Timestamps: ``timestamps`` are the scans' header stamps (s, float64: about 0.2 us resolution
    at present-day epoch times; interpolation uses exact integer nanoseconds), and
    ``logger_timestamps`` the times the bag recorded the messages.

Returns a :class:`RosbagLog`: a :class:`~gbptorch.data.carmen.CarmenLog` whose ``robotlaser``
(also ``log.laser``) holds :class:`~gbptorch.data.carmen.LaserRecords` (a laser with its own
angles, max range, laser pose and robot pose, like CARMEN's ROBOTLASER1), so
``to_laser_scan(log)`` and everything that takes CARMEN records takes a bag too; ``log.odom``
holds the base-pose samples read (odometry messages, or the tf chain's samples).

Example:
    >>> from gbptorch.data import read_rosbag, to_laser_scan              # doctest: +SKIP
    >>> log = read_rosbag("run.bag", scan_topic="/scan", odom_topic="/odom")  # doctest: +SKIP
    >>> scans = to_laser_scan(log)            # LaserScan (T, B), REP 117   # doctest: +SKIP
    >>> log.laser.odom_poses.shape, log.laser.laser_poses.shape             # doctest: +SKIP
    (torch.Size([T, 3]), torch.Size([T, 3]))
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch
from torch import Tensor

from gbptorch.data.carmen import CarmenLog, LaserRecords, OdometryRecords, interpolate_poses
from gbptorch.geometry import compose, wrap_angle

__all__ = ["RosbagLog", "read_rosbag", "TF_TOPICS", "TRUTH_TYPES"]

PathLike = Union[str, "os.PathLike[str]"]

#: The tf topics read (dynamic, static).
TF_TOPICS = ("/tf", "/tf_static")
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
#: The message types a ground-truth topic may have.
TRUTH_TYPES = (ODOMETRY, POSE_STAMPED, "geometry_msgs/msg/PoseWithCovarianceStamped")
_OUTSIDE = ("drop", "error", "clamp")


def _import_rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:  # pragma: no cover - exercised only without rosbags
        raise ImportError("reading ROS bags needs the rosbags package: pip install gbptorch[ros] "
                          f"(or pip install rosbags) ({exc})") from exc
    return AnyReader, Stores, get_typestore


@dataclass
class RosbagLog(CarmenLog):
    """The scans and poses of one ROS bag (a :class:`~gbptorch.data.carmen.CarmenLog`).

    Attributes (beyond CarmenLog's ``path``, ``robotlaser``, ``odom``):
        scan_topic, odom_topic: the topics read (``odom_topic`` ``None`` with tf poses).
        pose_source: ``"odom"`` (odometry messages) or ``"tf"`` (the tf chain).
        odom_frame, base_frame, laser_frame: the frames (leading ``/`` stripped).
        extrinsic: ``(T, 3)`` float64 pose of the laser in the base frame at each scan
            (constant rows for a static mount).
        dropped: number of scans left out because they lie outside the base pose's (or a dynamic
            transform's, or the ground truth's) time span (``outside="drop"``).
        truth_poses: ``(T, 3)`` float64 ground-truth pose of the laser in ``truth_frame`` at each
            scan (the truth topic's base pose composed with ``extrinsic``); ``None`` without a
            truth topic.
        truth_topic, truth_frame: the ground-truth topic and its ``header.frame_id`` (``None``
            without a truth topic).
    """

    scan_topic: str = "/scan"
    odom_topic: Optional[str] = None
    pose_source: str = "odom"
    odom_frame: str = ""
    base_frame: str = ""
    laser_frame: str = ""
    extrinsic: Optional[Tensor] = None
    dropped: int = 0
    truth_poses: Optional[Tensor] = None
    truth_topic: Optional[str] = None
    truth_frame: Optional[str] = None

    @property
    def laser(self) -> LaserRecords:
        """The scans with poses (``self.robotlaser``)."""
        return self.robotlaser


# ------------------------------------------------------------------ quaternions (x, y, z, w), numpy
def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def _qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _qnormalize(q: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-9):
        raise ValueError(f"{what}: a rotation quaternion is zero or not finite")
    return q / n


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation, rows ``(N, 4)``, fractions ``a (N,)``."""
    d = np.sum(q0 * q1, axis=-1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    lin = d > 0.9995
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    s_safe = np.where(lin, 1.0, s)
    w0 = np.where(lin, 1.0 - a, np.sin((1.0 - a) * theta) / s_safe)
    w1 = np.where(lin, a, np.sin(a * theta) / s_safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _yaw(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _planar(t: np.ndarray, q: np.ndarray) -> Tensor:
    p = torch.tensor(np.column_stack([t[:, 0], t[:, 1], _yaw(q)]), dtype=torch.float64)
    p[:, 2] = wrap_angle(p[:, 2])
    return p


# ------------------------------------------------------------------ tf
def _frame(name: str) -> str:
    return name.lstrip("/")


class _Edge:
    """One parent -> child transform: static (one sample) or dynamic (a time series)."""

    def __init__(self, static: bool):
        self.static = static
        self.ns: list[int] = []
        self.t: list[tuple] = []
        self.q: list[tuple] = []

    def add(self, ns: int, t: tuple, q: tuple) -> None:
        if self.static:  # a re-published static transform replaces the earlier one
            self.ns, self.t, self.q = [ns], [t], [q]
        else:
            self.ns.append(ns)
            self.t.append(t)
            self.q.append(q)

    def at(self, ns: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(translations (T, 3), quaternions (T, 4), inside (T,))`` at times ``ns``."""
        T = ns.shape[0]
        t = np.asarray(self.t, dtype=np.float64)
        q = _qnormalize(np.asarray(self.q, dtype=np.float64), what)
        if self.static:
            return np.repeat(t[:1], T, 0), np.repeat(q[:1], T, 0), np.ones(T, dtype=bool)
        times = np.asarray(self.ns, dtype=np.int64)
        order = np.argsort(times, kind="stable")
        times, t, q = times[order], t[order], q[order]
        inside = (ns >= times[0]) & (ns <= times[-1])
        if times.shape[0] == 1:
            return np.repeat(t, T, 0), np.repeat(q, T, 0), inside
        i = np.clip(np.searchsorted(times, ns, side="right") - 1, 0, times.shape[0] - 2)
        dt = (times[i + 1] - times[i]).astype(np.float64)
        a = np.where(dt > 0, (ns - times[i]).astype(np.float64) / np.where(dt > 0, dt, 1.0), 1.0)
        a = np.clip(a, 0.0, 1.0)
        tt = t[i] + a[:, None] * (t[i + 1] - t[i])
        return tt, _slerp(q[i], q[i + 1], a), inside


class _TfTree:
    def __init__(self, path: str):
        self.path = path
        self.edges: dict[tuple[str, str], _Edge] = {}
        self.children_of: dict[str, list[str]] = {}
        self.parent_of: dict[str, str] = {}

    def add(self, msg, static: bool) -> None:
        for tr in msg.transforms:
            parent, child = _frame(tr.header.frame_id), _frame(tr.child_frame_id)
            if not parent or not child or parent == child:
                continue
            key = (parent, child)
            e = self.edges.get(key)
            if e is None:
                e = self.edges[key] = _Edge(static)
                self.children_of.setdefault(parent, []).append(child)
                self.parent_of.setdefault(child, parent)
            s = tr.header.stamp
            v, r = tr.transform.translation, tr.transform.rotation
            e.add(int(s.sec) * 1_000_000_000 + int(s.nanosec), (v.x, v.y, v.z), (r.x, r.y, r.z, r.w))

    @property
    def frames(self) -> list[str]:
        return sorted({f for k in self.edges for f in k})

    def _path(self, src: str, dst: str) -> Optional[list[tuple[str, str, bool]]]:
        """Edges from ``src`` to ``dst`` as ``(parent, child, forward)``; BFS over both
        directions."""
        if src == dst:
            return []
        prev: dict[str, tuple[str, tuple[str, str, bool]]] = {src: ("", ("", "", True))}
        queue = [src]
        while queue:
            f = queue.pop(0)
            nbrs = [(c, (f, c, True)) for c in self.children_of.get(f, [])]
            nbrs += [(p, (p, f, False)) for (p, c) in self.edges if c == f]
            for g, step in nbrs:
                if g in prev:
                    continue
                prev[g] = (f, step)
                if g == dst:
                    out = []
                    while g != src:
                        g, step = prev[g]
                        out.append(step)
                    return out[::-1]
                queue.append(g)
        return None

    def lookup(self, target: str, source: str, ns: np.ndarray, what: str
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Pose of ``source`` in ``target`` at times ``ns``: ``(t (T, 3), q (T, 4), inside (T,),
        static)``; ``ValueError`` naming the frames when no chain links them."""
        steps = self._path(target, source)
        if steps is None:
            have = ", ".join(self.frames) or "none"
            raise ValueError(f"{self.path}: no transform from frame '{target}' to frame '{source}' in "
                             f"{' or '.join(TF_TOPICS)} ({what}; frames in the bag's tf: {have})")
        T = ns.shape[0]
        t = np.zeros((T, 3))
        q = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (T, 1))
        inside = np.ones(T, dtype=bool)
        static = True
        for parent, child, forward in steps:
            e = self.edges[(parent, child)]
            et, eq, ein = e.at(ns, f"{self.path}: transform {parent} -> {child}")
            static &= e.static
            inside &= ein
            if not forward:  # child -> parent: the inverse
                eq = _qconj(eq)
                et = -_qrot(eq, et)
            t = t + _qrot(q, et)
            q = _qmul(q, eq)
        return t, q, inside, static


# ------------------------------------------------------------------ reading
def _stamp_ns(header) -> int:
    s = header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _check_angle_max(angle_min: float, angle_max: float, inc: float, n: int, where: str) -> None:
    """``ValueError`` naming the fields when a scan's ``angle_max`` is not its last beam's angle
    ``angle_min + angle_increment * (n - 1)`` to within half an increment (plus float32 rounding of
    the message's fields): the header then contradicts its ranges (a wrong beam count, increment
    or field of view), and the angles it implies are not the sensor's."""
    if not (math.isfinite(angle_min) and (n == 1 or math.isfinite(inc))):
        return  # _beam_order names the bad field
    if not math.isfinite(angle_max):
        raise ValueError(f"{where}: angle_max is {angle_max}")
    last = angle_min + inc * (n - 1) if n > 1 else angle_min
    # float32 fields: angle_min, angle_increment and angle_max each carry ~1e-7 relative rounding
    rounding = 1e-6 * (abs(angle_min) + abs(inc) * n + abs(angle_max)) + 1e-9
    tol = 0.5 * abs(inc) + rounding if math.isfinite(inc) else rounding
    if not abs(angle_max - last) <= tol:
        # (the fields are float32: 7 significant digits show them)
        raise ValueError(f"{where}: angle_max {angle_max:.7g} disagrees with angle_min + angle_increment * (n - 1) = "
                         f"{angle_min:.7g} + {inc:.7g} * {n - 1} = {last:.7g} (by {angle_max - last:+.4g} rad, more "
                         f"than half an increment): the scan's angle fields do not fit its {n} ranges")


def _beam_order(angle_min: float, inc: float, n: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(angles (n,) float64 in [-pi, pi) strictly increasing, permutation (n,))``."""
    if n > 1 and not (math.isfinite(inc) and inc != 0.0):
        raise ValueError(f"{where}: angle_increment is {inc}; the beams need distinct angles")
    if not math.isfinite(angle_min):
        raise ValueError(f"{where}: angle_min is {angle_min}")
    raw = angle_min + np.arange(n, dtype=np.float64) * (inc if n > 1 else 0.0)
    a = wrap_angle(torch.tensor(raw, dtype=torch.float64)).numpy()
    perm = np.arange(n)
    if inc < 0:
        perm = perm[::-1]
    a = a[perm]
    if n > 1:
        drops = np.nonzero(np.diff(a) <= 0)[0]
        if drops.size == 1 and a[-1] < a[0]:  # crosses +-pi: start at the smallest angle
            k = drops[0] + 1
            perm = np.roll(perm, -k)
            a = np.roll(a, -k)
        if np.any(np.diff(a) <= 0):
            raise ValueError(f"{where}: {n} beams of {inc} rad from {angle_min} rad overlap after wrapping to "
                             f"[-pi, pi) (a scan covers at most 360 degrees)")
    return a, perm.copy()


def _pose_topic(name: str, topic: str, msgtype: str, msgs: list, what: str
                ) -> tuple[np.ndarray, np.ndarray, Tensor, str, str]:
    """``(stamps (N,) int64 ns, record times (N,) int64 ns, planar poses (N, 3), frame, child
    frame)`` of the ``(stamp, record time, msg)`` messages of a pose topic of type ``msgtype``
    (one of ``TRUTH_TYPES``), sorted by stamp; the child frame is ``""`` without one."""
    if not msgs:
        raise ValueError(f"{name}: topic '{topic}' has no messages (no {what})")
    msgs.sort(key=lambda s: s[0])
    child = {_frame(getattr(m, "child_frame_id", "")) for _, _, m in msgs}
    parent = {_frame(m.header.frame_id) for _, _, m in msgs}
    if len(child) > 1 or len(parent) > 1:
        raise ValueError(f"{name}: topic '{topic}': the frames change between messages "
                         f"({sorted(parent)} -> {sorted(child)})")
    poses = [m.pose if msgtype == POSE_STAMPED else m.pose.pose for _, _, m in msgs]
    tq = np.array([[p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                    p.orientation.z, p.orientation.w] for p in poses], dtype=np.float64)
    planar = _planar(tq[:, :3], _qnormalize(tq[:, 3:], f"{name}: topic '{topic}'"))
    ns, log_ns = (np.array([s[k] for s in msgs], dtype=np.int64) for k in (0, 1))
    return ns, log_ns, planar, parent.pop(), child.pop()


def read_rosbag(
    path: PathLike,
    scan_topic: str = "/scan",
    odom_topic: Optional[str] = "/odom",
    pose_source: str = "auto",
    base_frame: Optional[str] = None,
    odom_frame: Optional[str] = None,
    outside: str = "drop",
    truth_topic: Optional[str] = None,
) -> RosbagLog:
    """Read laser scans with their base and laser poses from a ROS 1 or ROS 2 bag.

    Args:
        path: a ROS 1 bag file (``*.bag``) or a ROS 2 bag folder (``metadata.yaml`` and
            ``*.db3`` / ``*.mcap``).
        scan_topic: the ``sensor_msgs/msg/LaserScan`` topic.
        odom_topic: the ``nav_msgs/msg/Odometry`` topic (``None``: use tf).
        pose_source: ``"odom"`` (the odometry topic; an error if absent), ``"tf"`` (the tf
            chain ``odom_frame -> base_frame``) or ``"auto"`` (the odometry topic when the bag
            has it, else tf).
        base_frame: the robot frame. Default: the odometry messages' ``child_frame_id`` (with
            odometry poses; passing another frame is an error), else ``base_link`` or, failing
            that, ``base_footprint``.
        odom_frame: the frame of the base poses for ``pose_source="tf"``. Default: ``odom``.
        outside: scans stamped outside the base poses' time span (or a dynamic transform's, or
            the ground truth's): ``"drop"`` (left out of every output, with a warning;
            ``log.dropped`` counts them), ``"error"`` or ``"clamp"`` (the end pose).
        truth_topic: the base's ground-truth pose (``None``: none), of a type in ``TRUTH_TYPES``
            (``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or
            ``geometry_msgs/msg/PoseWithCovarianceStamped``), in its ``header.frame_id``;
            interpolated at the scan stamps as the odometry is.

    Returns:
        :class:`RosbagLog`; ``log.laser`` holds ``ranges (T, B)`` float32, ``angles (B,)``,
        ``odom_poses (T, 3)``, ``laser_poses (T, 3)``, ``timestamps (T,)``, ``range_max``,
        ``range_min``; with ``truth_topic``, ``log.truth_poses (T, 3)`` float64 is the laser's
        ground-truth pose in ``log.truth_frame`` (the truth pose composed with the extrinsic).

    Raises:
        ImportError: rosbags is not installed (``pip install gbptorch[ros]``).
        FileNotFoundError: ``path`` does not exist.
        ValueError: naming the bag (and topic or frames): not a readable bag; a topic missing or
            of another type; no scans; scans whose beam count, angles or range limits change, or
            whose ``angle_max`` disagrees with ``angle_min + angle_increment * (n - 1)``;
            no odometry or truth messages; a truth topic whose ``child_frame_id`` is not the base
            frame; no transform between the frames needed; the laser mounted upside down; scans
            outside the poses' time span with ``outside="error"``.
    """
    AnyReader, Stores, get_typestore = _import_rosbags()
    if pose_source not in ("auto", "odom", "tf"):
        raise ValueError(f"pose_source must be 'auto', 'odom' or 'tf', got {pose_source!r}")
    if outside not in _OUTSIDE:
        raise ValueError(f"outside must be one of {_OUTSIDE}, got {outside!r}")
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise FileNotFoundError(f"ROS bag not found: {path}")
    if path.is_file() and path.suffix != ".bag":
        with open(path, "rb") as fh:
            if fh.read(13) == b"#ROSBAG V2.0\n":
                raise ValueError(f"{name}: a ROS 1 bag must have the .bag suffix to be read (rename it)")

    scans: list = []  # (stamp_ns, log_ns, msg)
    odoms: list = []
    truths: list = []
    tf = _TfTree(name)
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises several types for damaged bags
        raise ValueError(f"{name}: not a readable ROS 1 or ROS 2 bag ({type(exc).__name__}: {exc}); a ROS 1 "
                         f"bag is a .bag file, a ROS 2 bag a folder with metadata.yaml") from exc
    try:
        topics = {}
        for c in reader.connections:
            topics.setdefault(c.topic, set()).add(c.msgtype)
        listing = ", ".join(f"{t} ({'/'.join(sorted(v))})" for t, v in sorted(topics.items())) or "none"

        def _check(topic: str, what: str, *msgtypes: str) -> str:
            if topic not in topics:
                raise ValueError(f"{name}: no topic '{topic}' ({what}) in the bag; topics: {listing}")
            if len(topics[topic]) != 1 or not topics[topic] <= set(msgtypes):
                raise ValueError(f"{name}: topic '{topic}' has type {'/'.join(sorted(topics[topic]))}, "
                                 f"expected {' or '.join(msgtypes)}")
            return next(iter(topics[topic]))

        _check(scan_topic, "laser scans", LASER_SCAN)
        if pose_source == "odom" and odom_topic is None:
            raise ValueError("pose_source='odom' needs an odom_topic")
        use_odom = pose_source == "odom" or (pose_source == "auto" and odom_topic is not None
                                             and odom_topic in topics)
        if use_odom:
            _check(odom_topic, "odometry", ODOMETRY)
        truth_type = None if truth_topic is None else _check(truth_topic, "ground truth", *TRUTH_TYPES)
        wanted = {scan_topic, odom_topic if use_odom else None, truth_topic} - {None}
        tf_topics = [t for t in TF_TOPICS if t in topics and topics[t] == {TF_MESSAGE}]
        conns = [c for c in reader.connections if c.topic in wanted or c.topic in tf_topics]
        for conn, log_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic in tf_topics:
                tf.add(msg, static=conn.topic == "/tf_static")
                continue
            rec = (_stamp_ns(msg.header), int(log_ns), msg)
            for topic, out in ((scan_topic, scans), (odom_topic if use_odom else None, odoms),
                               (truth_topic, truths)):
                if conn.topic == topic:
                    out.append(rec)
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"{name}: the bag could not be read ({type(exc).__name__}: {exc})") from exc
    finally:
        reader.close()

    # ---------------------------------------------------------------- scans
    if not scans:
        raise ValueError(f"{name}: topic '{scan_topic}' has no messages (no scans)")
    scans.sort(key=lambda s: s[0])
    first = scans[0][2]
    n = len(first.ranges)
    if n == 0:
        raise ValueError(f"{name}: topic '{scan_topic}': the first scan has no beams")
    head = (float(first.angle_min), float(first.angle_increment))
    limits = (float(first.range_min), float(first.range_max))
    laser_frame = _frame(first.header.frame_id)
    for i, (ns, _, m) in enumerate(scans):
        where = f"{name}: topic '{scan_topic}' scan {i} (stamp {ns / 1e9:.9f} s)"
        if len(m.ranges) != n:
            raise ValueError(f"{where} has {len(m.ranges)} beams, the first scan {n}; scans of one topic "
                             f"must share their beams")
        if (float(m.angle_min), float(m.angle_increment)) != head:
            raise ValueError(f"{where}: beam angles change (angle_min {m.angle_min}, angle_increment "
                             f"{m.angle_increment}; first scan {head[0]}, {head[1]})")
        _check_angle_max(float(m.angle_min), float(m.angle_max), float(m.angle_increment), n, where)
        if (float(m.range_min), float(m.range_max)) != limits:
            raise ValueError(f"{where}: range limits change ({m.range_min}, {m.range_max}; first scan "
                             f"{limits[0]}, {limits[1]})")
        if _frame(m.header.frame_id) != laser_frame:
            raise ValueError(f"{where}: frame '{m.header.frame_id}', the first scan '{laser_frame}'")
    if not laser_frame:
        raise ValueError(f"{name}: topic '{scan_topic}': the scans have no header.frame_id (laser frame)")
    angles, perm = _beam_order(head[0], head[1], n, f"{name}: topic '{scan_topic}'")
    ranges = np.stack([np.asarray(m.ranges, dtype=np.float32) for _, _, m in scans])[:, perm]
    scan_ns = np.array([s[0] for s in scans], dtype=np.int64)
    scan_log_ns = np.array([s[1] for s in scans], dtype=np.int64)
    t0 = int(scan_ns[0])

    # ---------------------------------------------------------------- base poses
    rel_s = lambda ns: torch.tensor((ns - t0) / 1e9, dtype=torch.float64)  # noqa: E731
    if use_odom:
        sample_ns, sample_log_ns, samples, parent_frame, child_frame = _pose_topic(
            name, odom_topic, ODOMETRY, odoms, "odometry")
        if base_frame is not None and child_frame and _frame(base_frame) != child_frame:
            raise ValueError(f"{name}: base_frame '{base_frame}' differs from the odometry's child_frame_id "
                             f"'{child_frame}' on '{odom_topic}' (the poses are of that frame)")
        base = child_frame or _frame(base_frame or "base_link")
        oframe = parent_frame or _frame(odom_frame or "odom")
        vel = torch.tensor([[m.twist.twist.linear.x, m.twist.twist.angular.z, 0.0] for _, _, m in odoms],
                           dtype=torch.float64)
        base_poses, inside_t = interpolate_poses(rel_s(sample_ns), samples, rel_s(scan_ns), outside="clamp",
                                                 what=f"{name}: topic '{odom_topic}'")
        inside = inside_t.numpy()
        source = "odom"
    else:
        oframe = _frame(odom_frame or "odom")
        if base_frame is not None:
            base = _frame(base_frame)
        else:
            have = set(tf.frames)
            base = next((f for f in ("base_link", "base_footprint") if f in have), "base_link")
        what = (f"base pose; topic '{odom_topic}' absent" if odom_topic is not None and pose_source == "auto"
                else "base pose")
        bt, bq, inside, static = tf.lookup(oframe, base, scan_ns, what)
        base_poses = _planar(bt, bq)
        # the samples: the chain at the stamps of its dynamic transforms
        stamps = sorted({ns for (p, c), e in tf.edges.items() if not e.static for ns in e.ns}) or [t0]
        sample_ns = np.array(stamps, dtype=np.int64)
        st, sq, sin, _ = tf.lookup(oframe, base, sample_ns, what)
        sample_ns = sample_ns[sin]
        samples = _planar(st[sin], sq[sin])
        sample_log_ns = sample_ns
        vel = torch.zeros(samples.shape[0], 3, dtype=torch.float64)
        source = "tf"

    # ---------------------------------------------------------------- ground truth
    truth, truth_frame, tin = None, None, np.ones(len(scan_ns), dtype=bool)
    if truth_topic is not None:
        truth_ns, _, truth_samples, truth_frame, truth_child = _pose_topic(
            name, truth_topic, truth_type, truths, "ground truth")
        if truth_child and truth_child != base:
            raise ValueError(f"{name}: topic '{truth_topic}' (ground truth) has child_frame_id '{truth_child}', "
                             f"the base frame is '{base}' (the truth poses are of another body)")
        truth, tin_t = interpolate_poses(rel_s(truth_ns), truth_samples, rel_s(scan_ns), outside="clamp",
                                         what=f"{name}: topic '{truth_topic}'")
        tin = tin_t.numpy()

    # ---------------------------------------------------------------- extrinsic
    et, eq, ein, _ = tf.lookup(base, laser_frame, scan_ns, f"the laser extrinsic, base -> laser of '{scan_topic}'")
    zaxis = _qrot(eq, np.array([0.0, 0.0, 1.0]))
    if np.any(zaxis[:, 2] <= 0):
        raise ValueError(f"{name}: laser frame '{laser_frame}' is mounted upside down or sideways in '{base}' "
                         f"(its z axis points {zaxis[0].round(3).tolist()}); mirrored scans are not supported")
    if np.any(zaxis[:, 2] < math.cos(math.radians(5.0))):
        warnings.warn(f"{name}: laser frame '{laser_frame}' is tilted by more than 5 degrees in '{base}'; "
                      f"the scans are used as if planar", stacklevel=2)
    extrinsic = _planar(et, eq)
    base_what = f"topic '{odom_topic}'" if source == "odom" else f"tf {oframe} -> {base}"
    spans = [(inside, f"the base poses ({base_what})"), (ein, "a dynamic transform"),
             (tin, f"the ground truth (topic '{truth_topic}')")]
    inside = inside & ein & tin

    if not inside.all():
        bad = int((~inside).sum())
        msg = (f"{name}: {bad} of {len(inside)} scans on '{scan_topic}' are stamped outside the time span of "
               + " and of ".join(what for ok, what in spans if not ok.all()))
        if outside == "error":
            raise ValueError(msg + "; pass outside='drop' or 'clamp'")
        if outside == "drop":
            if not inside.any():
                raise ValueError(msg + "; no scans remain")
            warnings.warn(msg + "; left out", stacklevel=2)
    keep = inside if outside == "drop" else np.ones(len(inside), dtype=bool)
    keep_t = torch.from_numpy(keep)
    base_poses, extrinsic = base_poses[keep_t], extrinsic[keep_t]
    laser_poses = compose(base_poses, extrinsic)  # the laser's pose: base o extrinsic
    truth = None if truth is None else compose(truth[keep_t], extrinsic)

    f64 = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    records = LaserRecords(
        ranges=torch.from_numpy(np.ascontiguousarray(ranges[keep])),
        laser_poses=laser_poses,
        odom_poses=base_poses,
        timestamps=f64(scan_ns[keep] / 1e9),
        logger_timestamps=f64(scan_log_ns[keep] / 1e9),
        angles=torch.tensor(angles, dtype=torch.float32),
        range_max=limits[1],
        line_numbers=None,
        path=name,
        range_min=limits[0],
    )
    odom = OdometryRecords(samples, vel, f64(sample_ns / 1e9), f64(sample_log_ns / 1e9))
    return RosbagLog(path=name, robotlaser=records, odom=odom, scan_topic=scan_topic,
                     odom_topic=odom_topic if source == "odom" else None, pose_source=source,
                     odom_frame=oframe, base_frame=base, laser_frame=laser_frame, extrinsic=extrinsic,
                     dropped=int((~keep).sum()), truth_poses=truth, truth_topic=truth_topic,
                     truth_frame=truth_frame)
