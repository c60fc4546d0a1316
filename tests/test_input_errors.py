"""Bad inputs give clear errors naming the problem, and the nearby good inputs still work.

Table-driven: ``ERRORS`` lists ``(id, make, exception, pattern)``, where ``make(tmp_path)``
builds the bad input and makes the call that must raise ``exception`` with a message matching
``pattern``; ``WORKS`` lists ``(id, make)`` of the good inputs next to them, whose call must
succeed (``make`` asserts on the result). Covered: ROS LaserScan angle fields that disagree,
casts with float64 angles far outside ``[-pi, pi)``, the removed ``max_range`` aliases of the
casters, CARMEN logs that are not ASCII / UTF-8 text or whose timestamps decrease, PGM pixels
above the header's maxval, and Gaussian-filter updates with a covariance too large for float64.
"""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gbptorch.data import raw_odometry_from_corrected, read_carmen
from gbptorch.filters import ExtendedKalmanFilter, UnscentedKalmanFilter
from gbptorch.maps import CellState, OccupancyGrid, load_map
from gbptorch.maps.io import read_image
from gbptorch.models import LandmarkModel, LandmarkObservation
from gbptorch.motion import OdometryMotionModel
from gbptorch.raycast import ExactCaster, LookupTableCaster, MarchingCaster, RayCaster, make_caster
from gbptorch.testing import torch_threads


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


# ------------------------------------------------------------------ ROS bags
T0 = 1_700_000_000 * 1_000_000_000  # ns


def _bag(tmp_path: Path, angle_min: float = -math.pi / 2, inc: float = math.pi / 180, n: int = 8,
         angle_max=None, name: str = "run") -> Path:
    """A ROS 2 bag: 5 scans of ``n`` beams on ``/scan`` (``angle_max`` default: the last beam's
    angle), odometry over their span and a static mount base_link -> laser."""
    rosbags = pytest.importorskip("rosbags")  # noqa: F841
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(ns, frame):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10 ** 9, nanosec=ns % 10 ** 9),
                                        frame_id=frame)

    def vec(x, y, z):
        return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    quat = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    amax = angle_min + inc * (n - 1) if angle_max is None else angle_max
    scans = [(T0 + k * 10 ** 8, T["sensor_msgs/msg/LaserScan"](
        header=header(T0 + k * 10 ** 8, "laser"), angle_min=angle_min, angle_max=amax, angle_increment=inc,
        time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=30.0,
        ranges=np.linspace(1.0, 2.0, n, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32)))
        for k in range(5)]
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0), orientation=quat)
    twist = T["geometry_msgs/msg/Twist"](linear=vec(0, 0, 0), angular=vec(0, 0, 0))
    odom = [(T0 + k * 5 * 10 ** 7, T["nav_msgs/msg/Odometry"](
        header=header(T0 + k * 5 * 10 ** 7, "odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))) for k in range(10)]
    mount = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=header(T0, "base_link"), child_frame_id="laser",
        transform=T["geometry_msgs/msg/Transform"](translation=vec(0.1, 0.0, 0.2), rotation=quat))])
    path = tmp_path / name
    with Writer(path, version=9) as w:
        for topic, msgtype, msgs in (("/scan", "sensor_msgs/msg/LaserScan", scans),
                                     ("/odom", "nav_msgs/msg/Odometry", odom),
                                     ("/tf_static", "tf2_msgs/msg/TFMessage", [(T0, mount)])):
            conn = w.add_connection(topic, msgtype, typestore=ts)
            for ns, m in msgs:
                w.write(conn, ns, ts.serialize_cdr(m, msgtype))
    return path


def _read_bag(**kw):
    def make(tmp_path):
        from gbptorch.data import read_rosbag

        return read_rosbag(_bag(tmp_path, **kw))
    return make


# ------------------------------------------------------------------ casters
def _room() -> OccupancyGrid:
    occ = torch.zeros(60, 70, dtype=torch.bool)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    occ[20:25, 40:44] = True  # a box, so that directions differ in range
    return OccupancyGrid.from_occupancy(occ, 0.1)


CASTERS = {"exact": ExactCaster, "marching": MarchingCaster, "lut": LookupTableCaster}
#: beam angles (rad) far outside [-pi, pi): float32 would point these rays the wrong way
FAR_ANGLES = [1e9, -1e9, 123456.789, -7.5, 3 * math.pi + 0.2, 1e15 + 0.5]


def _wrapped(a: float) -> float:
    """``a`` wrapped to ``[-pi, pi)`` directly in float64 (Python floats, not torch)."""
    w = math.fmod(a + math.pi, 2 * math.pi)
    return (w + 2 * math.pi if w < 0 else w) - math.pi


def _cast_far_angles(name: str, pose_dtype: torch.dtype):
    def make(tmp_path):
        caster = CASTERS[name](_room(), 6.0)
        poses = torch.tensor([[2.0, 3.0, 0.3], [5.0, 1.5, -2.0]], dtype=pose_dtype)
        far = torch.tensor(FAR_ANGLES, dtype=torch.float64)
        want = torch.tensor([_wrapped(a) for a in FAR_ANGLES], dtype=torch.float64)
        got, ref = caster.cast(poses, far), caster.cast(poses, want)
        assert torch.allclose(got.double(), ref.double(), atol=2e-4, rtol=0), (got, ref)
        # and the test can fail: the float32 angles point elsewhere
        assert not torch.allclose(caster.cast(poses, far.float()).double(), ref.double(), atol=0.05)
        # a heading far outside [-pi, pi) in float64 poses is wrapped the same way
        spun = poses.double().clone()
        spun[:, 2] += 2 * math.pi * 1e8
        assert torch.allclose(caster.cast(spun, want).double(), caster.cast(poses.double(), want).double(), atol=2e-4)
    return make


def _cast_rays_far_angles(name: str):
    def make(tmp_path):
        caster = CASTERS[name](_room(), 6.0)
        n = len(FAR_ANGLES)
        x, y = torch.full((n,), 2.0), torch.full((n,), 3.0)
        far = torch.tensor(FAR_ANGLES, dtype=torch.float64)
        want = torch.tensor([_wrapped(a) for a in FAR_ANGLES], dtype=torch.float64)
        assert torch.allclose(caster.cast_rays(x, y, far), caster.cast_rays(x, y, want), atol=2e-4, rtol=0)
    return make


def _no_max_range_attribute(tmp_path):
    caster = make_caster("exact", _room(), range_max=6.0)
    assert caster.range_max == 6.0
    assert not hasattr(caster, "max_range") and not hasattr(RayCaster, "max_range")


# ------------------------------------------------------------------ CARMEN logs
def _odom(p, ts) -> str:
    return f"ODOM {p[0]!r} {p[1]!r} {p[2]!r} 0.3 0.1 0 {ts!r} host {ts!r}\n"


def _flaser(p, ts) -> str:
    pose = " ".join(repr(float(v)) for v in p)
    return f"FLASER 4 1.5 1.5 1.5 1.5 {pose} {pose} {ts!r} host {ts!r}\n"


def _track(n: int = 6, t0: float = 10.0, dt: float = 0.1) -> list[tuple[tuple[float, float, float], float]]:
    return [((0.1 * k, 0.02 * k, 0.05 * k), t0 + dt * k) for k in range(n)]


CLEAN = "# a log\n" + "".join(_odom(p, t) + (_flaser(p, t + 0.05) if k in (1, 3) else "")
                              for k, (p, t) in enumerate(_track()))


def _log(data, name: str = "bad.log", call=read_carmen):
    def make(tmp_path):
        path = tmp_path / name
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
        return call(path)
    return make


def _raw(data, name: str = "bad.log", **kw):
    return _log(data, name, lambda p: raw_odometry_from_corrected(p, **kw))


TRACK = _track()
#: a laser record written after the last ODOM record, with a timestamp before it
LATE_LINE = "".join(_odom(p, t) for p, t in TRACK) + _flaser(TRACK[2][0], TRACK[2][1] + 0.01)
#: a laser record written before the first ODOM record, with a timestamp after it
EARLY_LINE = _flaser(TRACK[2][0], TRACK[2][1] + 0.01) + "".join(_odom(p, t) for p, t in TRACK)
#: the whole log in reverse order: time runs backwards
REVERSED = "".join(reversed(CLEAN.splitlines(keepends=True)[1:]))
#: timestamps that count down, laser records between the ODOM records
COUNTDOWN = "".join(_odom(p, 100.0 - t) + (_flaser(p, 100.0 - t - 0.05) if k in (1, 3) else "")
                    for k, (p, t) in enumerate(TRACK))


def _utf8_bom_reads(tmp_path):
    path = tmp_path / "bom.log"
    path.write_bytes(CLEAN.split("\n", 1)[1].encode("utf-8-sig"))  # the mark right before "ODOM"
    log = read_carmen(path)
    assert len(log.flaser) == 2 and len(log.odom) == 6  # the first line's message type survives the mark


def _clean_log_raw_odometry(tmp_path):
    path = tmp_path / "clean.log"
    path.write_text(CLEAN)
    assert len(raw_odometry_from_corrected(path)) == 2


def _late_line_is_clamped_on_request(tmp_path):
    path = tmp_path / "late.log"
    path.write_text(LATE_LINE)
    ro = raw_odometry_from_corrected(path, outside="clamp")
    assert torch.allclose(ro.poses[0], torch.tensor(TRACK[-1][0], dtype=torch.float64), atol=1e-12)


# ------------------------------------------------------------------ PGM maps
def _pgm_map(tmp_path: Path, data: bytes) -> Path:
    (tmp_path / "m.pgm").write_bytes(data)
    y = tmp_path / "m.yaml"
    y.write_text("image: m.pgm\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                 "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return y


def _pgm(data: bytes, call=load_map):
    return lambda tmp_path: call(_pgm_map(tmp_path, data))


P5_OVER = b"P5\n4 2\n100\n" + bytes([0, 100, 50, 100, 100, 200, 100, 0])
P2_OVER = b"P2\n# a comment\n4 2\n100\n0 100 50 100\n100 101 100 0\n"
P5_16_OVER = b"P5\n2 1\n1000\n" + np.array([500, 1500], dtype=">u2").tobytes()


def _pgm_at_maxval_reads(tmp_path):
    for data in (b"P5\n4 1\n100\n" + bytes([0, 100, 50, 100]), b"P2\n4 1\n100\n0 100 50 100\n"):
        grid = load_map(_pgm_map(tmp_path, data))
        assert grid.states[0].tolist() == [CellState.OCCUPIED, CellState.FREE, CellState.UNKNOWN, CellState.FREE]


# ------------------------------------------------------------------ Gaussian filters
LANDMARKS = torch.tensor([[0.5, 0.5], [5.5, 0.5], [5.5, 4.5], [0.5, 4.5], [3.0, 2.5]], dtype=torch.float64)
START = torch.tensor([2.0, 1.0, 0.0], dtype=torch.float64)


def _landmark_model() -> LandmarkModel:
    return LandmarkModel(LANDMARKS, sigma_r=0.1, sigma_phi=0.05, sigma_s=None).double()


def _observation(model: LandmarkModel) -> LandmarkObservation:
    r_hat, phi_hat, _ = model.predict(START[None], torch.arange(5))
    return LandmarkObservation(r_hat[0] + 0.03, phi_hat[0] - 0.01, torch.arange(5))


def _update_with_cov(cls, cov, num_runs=None):
    def make(tmp_path):
        model = _landmark_model()
        f = cls(model, OdometryMotionModel(0.01, 0.01, 0.01, 0.01), num_runs=num_runs)
        f.initialize_gaussian(START, cov)
        before = f.estimate()
        try:
            return f.update(_observation(model))
        finally:  # raising or not, the belief is a valid one
            mean, c = f.estimate()
            if not torch.equal(c, before[1]):  # updated: a covariance (finite, PSD)
                assert torch.isfinite(c).all() and torch.isfinite(mean).all()
                assert float(torch.linalg.eigvalsh(c / c.abs().max()).min()) > -1e-9
    return make


def _failed_update_keeps_the_belief(tmp_path):
    model = _landmark_model()
    f = ExtendedKalmanFilter(model, OdometryMotionModel(0.01, 0.01, 0.01, 0.01))
    f.initialize_gaussian(START, [1e300] * 3)
    before, steps = f.estimate(), f.num_updates
    with pytest.raises(ValueError, match="not positive definite"):
        f.update(_observation(model))
    after = f.estimate()
    assert torch.equal(after[0], before[0]) and torch.equal(after[1], before[1]) and f.num_updates == steps


def _ukf_huge_covariance_is_an_error_or_a_covariance(tmp_path):
    """The UKF's update takes another path (sigma points; nothing to factor but ``S``): a huge
    covariance gives a ValueError naming the covariance or a valid (finite, PSD) one, never a
    raw torch error."""
    for cov in ([1e300] * 3, 1e300 * torch.tensor([[1.0, 0.5, 0.2], [0.5, 1.0, 0.1], [0.2, 0.1, 1.0]],
                                                  dtype=torch.float64)):
        try:
            _update_with_cov(UnscentedKalmanFilter, cov)(tmp_path)
        except ValueError as exc:
            assert "covariance" in str(exc) and "not positive definite" in str(exc)


# ------------------------------------------------------------------ the tables
def _pf_init_with_cov(cov):
    def make(tmp_path):
        from gbptorch.filters import ParticleFilter
        from gbptorch.models import UniformModel
        from gbptorch.motion import OdometryMotionModel

        ParticleFilter(UniformModel(30.0), OdometryMotionModel(), 10).initialize_gaussian(START, cov)
    return make


ERRORS = [
    # ROS LaserScan: angle_max must be angle_min + angle_increment * (n - 1) (to half an increment)
    ("rosbag_angle_max_one_increment_too_far", _read_bag(angle_max=-math.pi / 2 + math.pi / 180 * 8),
     ValueError, r"run: topic '/scan' scan 0 .*angle_max .* disagrees with angle_min \+ angle_increment \* \(n - 1\)"),
    ("rosbag_angle_max_of_another_field_of_view", _read_bag(angle_max=math.pi / 2),
     ValueError, r"'/scan'.*angle_max 1\.57.*angle_min \+ angle_increment \* \(n - 1\)"),
    ("rosbag_angle_max_below_angle_min", _read_bag(angle_max=-math.pi),
     ValueError, r"'/scan'.*angle_max"),
    ("rosbag_angle_max_nan", _read_bag(angle_max=math.nan), ValueError, r"'/scan'.*angle_max is nan"),
    ("rosbag_reversed_scan_with_a_wrong_angle_max", _read_bag(angle_min=0.3, inc=-0.1, angle_max=0.3),
     ValueError, r"'/scan'.*angle_max 0\.3 disagrees .* = 0\.3 \+ -0\.1 \* 7 = -0\.4 \(by \+0\.7 rad"),
    # the deprecated caster aliases are gone: max_range= is an unknown argument
    ("make_caster_max_range_keyword", lambda tmp_path: make_caster("exact", _room(), max_range=6.0),
     TypeError, r"unexpected keyword argument.*'max_range'"),
    ("make_caster_max_range_beside_range_max", lambda tmp_path: make_caster("lut", _room(), 6.0, max_range=6.0),
     TypeError, r"unexpected keyword argument.*'max_range'"),
    ("caster_constructor_max_range_keyword", lambda tmp_path: ExactCaster(_room(), max_range=6.0),
     TypeError, r"max_range"),
    ("make_caster_unknown_keyword", lambda tmp_path: make_caster("marching", _room(), 6.0, theta_bins=8),
     TypeError, r"unexpected keyword argument.*'theta_bins'.*MarchingCaster takes"),
    ("make_caster_without_range_max", lambda tmp_path: make_caster("exact", _room()),
     TypeError, r"needs range_max"),
    # CARMEN logs that are not ASCII / UTF-8 text
    ("carmen_utf16_with_bom", _log(CLEAN.encode("utf-16")), ValueError,
     r"bad\.log: not a CARMEN text log: its encoding is UTF-16-LE \(byte-order mark ff fe\)"),
    ("carmen_utf16_le_without_bom", _log(CLEAN.encode("utf-16-le")), ValueError,
     r"bad\.log: not a CARMEN text log: its encoding is UTF-16-LE \(no byte-order mark"),
    ("carmen_utf16_be_without_bom", _log(CLEAN.encode("utf-16-be")), ValueError,
     r"not a CARMEN text log: its encoding is UTF-16-BE"),
    ("carmen_utf32", _log(CLEAN.encode("utf-32")), ValueError, r"not a CARMEN text log: its encoding is UTF-32"),
    ("carmen_gzipped_utf16", _log(gzip.compress(CLEAN.encode("utf-16")), "bad.log.gz"), ValueError,
     r"bad\.log\.gz: not a CARMEN text log: its encoding is UTF-16"),
    ("carmen_binary", _log(bytes(range(256)) * 16), ValueError, r"not a CARMEN text log: its encoding is"),
    ("carmen_latin1_without_records", _log(("# caf\xe9 r\xe9sum\xe9\n" * 4).encode("latin-1")), ValueError,
     r"not a CARMEN text log: its encoding is not ASCII / UTF-8 \(4 of 4 lines"),
    ("carmen_utf16_raw_odometry", _raw(CLEAN.encode("utf-16")), ValueError, r"not a CARMEN text log: .*encoding"),
    # CARMEN logs whose timestamps decrease: said so, naming the record, not blamed on the ODOM span
    ("carmen_laser_record_after_the_last_odom_but_earlier", _raw(LATE_LINE), ValueError,
     r"bad\.log:7: the timestamps decrease: FLASER record 0 \(10\.210000 s\) comes after ODOM record 5"),
    ("carmen_laser_record_before_the_first_odom_but_later", _raw(EARLY_LINE), ValueError,
     r"bad\.log:1: the timestamps decrease: FLASER record 0 \(10\.210000 s\) comes before ODOM record 0"),
    ("carmen_log_written_in_reverse", _raw(REVERSED), ValueError,
     r"the timestamps decrease: ODOM record 1 \(10\.400000 s\) comes after ODOM record 0 \(10\.500000 s\)"),
    ("carmen_timestamps_counting_down", _raw(COUNTDOWN, outside="clamp"), ValueError,
     r"bad\.log:\d+: the timestamps decrease: ODOM record 1 .*run backwards in time"),
    # PGM pixels above the header's maxval
    ("pgm_p5_pixel_above_maxval", _pgm(P5_OVER), ValueError,
     r"m\.pgm: malformed PGM: 1 pixel value\(s\) exceed the header's maxval 100 \(largest 200; the first at "
     r"image row 1 from the top, column 1\)"),
    ("pgm_p2_pixel_above_maxval", _pgm(P2_OVER), ValueError,
     r"m\.pgm: malformed PGM: 1 pixel value\(s\) exceed the header's maxval 100 \(largest 101"),
    ("pgm_16bit_pixel_above_maxval", _pgm(P5_16_OVER, call=lambda y: read_image(y.parent / "m.pgm")), ValueError,
     r"m\.pgm: malformed PGM: .*maxval 1000 \(largest 1500"),
    ("ppm_channel_above_maxval", _pgm(b"P6\n1 1\n100\n" + bytes([1, 2, 200])), ValueError,
     r"m\.pgm: malformed PPM: .*maxval 100 \(largest 200"),
    # Gaussian filters: a covariance too large for float64
    ("ekf_update_with_a_1e300_covariance", _update_with_cov(ExtendedKalmanFilter, [1e300] * 3), ValueError,
     r"ExtendedKalmanFilter\.update: the (innovation )?covariance .*not positive definite"),
    ("ekf_update_with_a_1e300_correlated_covariance", _update_with_cov(
        ExtendedKalmanFilter, 1e300 * torch.tensor([[1.0, 0.5, 0.2], [0.5, 1.0, 0.1], [0.2, 0.1, 1.0]],
                                                   dtype=torch.float64)),
     ValueError, r"covariance .*not positive definite"),
    ("ekf_batched_update_names_the_run", _update_with_cov(
        ExtendedKalmanFilter, torch.stack([torch.diag(torch.tensor([0.01, 0.01, 0.001], dtype=torch.float64)),
                                           1e300 * torch.eye(3, dtype=torch.float64)]), num_runs=2),
     ValueError, r"covariance .*not positive definite in run 1"),
    ("gaussian_filter_covariance_near_the_float64_limit", _update_with_cov(
        UnscentedKalmanFilter, 1e308 * torch.tensor([[1.0, 0.5, 0.2], [0.5, 1.0, 0.1], [0.2, 0.1, 1.0]],
                                                    dtype=torch.float64)),
     ValueError, r"too large (or degenerate )?for float64"),
    ("particle_filter_belief_near_the_float64_limit", _pf_init_with_cov(
        torch.tensor([[1e308, -1.7e308, 0.0], [-1.7e308, 1e308, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)),
     ValueError, r"cov must be positive semi-definite"),
    ("particle_filter_belief_of_1e308_variances", _pf_init_with_cov(
        torch.tensor([1e308, 1e308, 1.0], dtype=torch.float64)), ValueError, r"particles must be finite"),
]

WORKS = [
    ("rosbag_consistent_angle_max", lambda tmp_path: _read_bag()(tmp_path)),
    ("rosbag_angle_max_within_half_an_increment",
     lambda tmp_path: _read_bag(angle_max=-math.pi / 2 + math.pi / 180 * 7.4)(tmp_path)),
    ("rosbag_single_beam", lambda tmp_path: _read_bag(n=1, inc=0.0, angle_min=0.2)(tmp_path)),
    ("rosbag_full_circle", lambda tmp_path: _read_bag(angle_min=0.0, inc=2 * math.pi / 8)(tmp_path)),
    *[(f"{name}_{str(dt).split('.')[1]}_far_beam_angles_wrap_in_float64", _cast_far_angles(name, dt))
      for name in CASTERS for dt in (torch.float32, torch.float64)],
    *[(f"{name}_cast_rays_float64_theta_wraps", _cast_rays_far_angles(name)) for name in CASTERS],
    ("casters_have_no_max_range_alias", _no_max_range_attribute),
    ("carmen_utf8_with_bom", _utf8_bom_reads),
    ("carmen_in_time_order", _clean_log_raw_odometry),
    ("carmen_late_record_clamped_on_request", _late_line_is_clamped_on_request),
    ("pgm_at_maxval", _pgm_at_maxval_reads),
    ("ekf_failed_update_keeps_the_belief", _failed_update_keeps_the_belief),
    ("ekf_update_with_a_large_but_workable_covariance", lambda tmp_path: _update_with_cov(
        ExtendedKalmanFilter, [1e6] * 3)(tmp_path)),
    ("ukf_huge_covariance", _ukf_huge_covariance_is_an_error_or_a_covariance),
]


@pytest.mark.parametrize("make,exc,pattern", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_input_raises_a_clear_error(tmp_path, make, exc, pattern):
    with pytest.raises(exc, match=pattern):
        make(tmp_path)


@pytest.mark.parametrize("make", [c[1] for c in WORKS], ids=[c[0] for c in WORKS])
def test_good_input_next_to_it_works(tmp_path, make):
    make(tmp_path)


def test_the_tables_have_unique_names():
    names = [c[0] for c in ERRORS] + [c[0] for c in WORKS]
    assert len(names) == len(set(names))
