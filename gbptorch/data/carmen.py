"""A reader for CARMEN log files (plain text or gzip), e.g. the Radish Intel Research Lab log.

Convention:
    Poses are ``(x, y, theta)`` in metres and radians, ``theta`` wrapped to ``[-pi, pi)``.
    Ranges are in metres, beams ordered right to left (counter-clockwise), as in the file.

    ``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname
    logger_timestamp``: the laser pose ``(x, y, theta)`` and the robot's odometry pose. FLASER
    records carry no angles; the beams are taken to cover a 180 degree front field of view with
    ``n`` beams at ``angle_i = -pi/2 + i * pi/n`` (i = 0 .. n-1; for n = 180: -90, -89, .., +89
    degrees). This is the convention of GMapping's CARMEN reader (``RangeSensor``: start
    ``-res * n / 2``, step ``res = pi / 180`` for 180/181 beams), the program that produced the
    Intel log's corrected poses; for an odd ``n`` (181) it is ``-pi/2 .. pi/2`` with step
    ``pi / (n - 1)``. :func:`flaser_angles` returns these angles; pass your own to
    :func:`to_laser_scan` for a different sensor.

    ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp``.

    ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 .. r_n
    n_rem rem_1 .. rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv
    forward_safety side_safety turn_axis ipc_timestamp ipc_hostname logger_timestamp`` and
    ``RAWLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 .. r_n
    n_rem rem_1 .. rem_m ipc_timestamp ipc_hostname logger_timestamp`` (``RAWLASER2..4`` too)
    carry their own angles: ``start_angle + i * resolution``.

    Timestamps: the ``ipc_timestamp`` (when the message was sent) is returned as
    ``timestamps``; ``logger_timestamps`` holds the logger's.

Lines starting with ``#`` and message types this reader does not know (PARAM, SYNC, NEFF,
TRUEPOS, ...) are skipped; known messages with a wrong field count, a non-numeric field or no
beams raise ``ValueError`` naming the file and the line number, and so does a truncated or
corrupt gzip file (naming the last line read).

Encoding: logs are ASCII (UTF-8, a byte-order mark allowed) text. A file in another encoding
(UTF-16 / UTF-32, with or without a byte-order mark) or binary data raises ``ValueError`` ("not
a CARMEN text log: ... encoding"), as does a file with undecodable bytes and no record, instead
of reading as an empty log; a few undecodable bytes within a text log are replaced (a record
holding one is malformed, naming its line).

Max range: ROBOTLASER1 / RAWLASER1 records state the sensor's max range and
:func:`to_laser_scan` uses it; a stated max range that is not a positive number (some loggers
write 0) raises ``ValueError`` naming the file and the record's line, unless ``range_max`` is
passed explicitly. FLASER records state none: :func:`to_laser_scan` then uses the largest finite
reading of the records (:func:`largest_reading`: the no-return value of lasers that report one,
81.83 m in the Intel log, 50 m in ACES), or the ``range_max`` passed.

Example:
    >>> log = read_carmen("../shared/datasets/intel/intel-corrected.log.gz")  # doctest: +SKIP
    >>> log.flaser.ranges.shape                                                 # doctest: +SKIP
    torch.Size([910, 180])
    >>> scans = to_laser_scan(log.flaser, range_max=81.8)                       # doctest: +SKIP
"""

from __future__ import annotations

import gzip
import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import torch
from torch import Tensor

from gbptorch.geometry import wrap_angle
from gbptorch.scans import LaserScan
from gbptorch.validation import number

__all__ = [
    "LaserRecords",
    "OdometryRecords",
    "RawLaserRecords",
    "RawOdometry",
    "CarmenLog",
    "read_carmen",
    "flaser_angles",
    "to_laser_scan",
    "largest_reading",
    "interpolate_poses",
    "odometry_restarts",
    "rebuild_raw_odometry",
    "raw_odometry_from_corrected",
]

PathLike = Union[str, "os.PathLike[str]"]

def largest_reading(records) -> float:
    """The largest finite positive reading of laser records (m): the max range of a log whose
    records state none. Lasers that report "no return" as a fixed value (the SICK LMS's 81.83 m
    in CARMEN logs) have it as their largest reading, which then becomes the REP-117 max-range
    reading; otherwise the one longest hit is.

    Raises:
        ValueError: no finite positive reading (naming the file)."""
    r = records.ranges
    ok = torch.isfinite(r) & (r > 0)
    if not bool(ok.any()):
        raise ValueError(f"{getattr(records, 'path', None) or '<records>'}: no finite positive range reading to take "
                         f"the max range from; pass range_max")
    return float(r[ok].max())


def flaser_angles(num_beams: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """``(B,)`` beam angles of a CARMEN FLASER record with ``num_beams`` beams over the 180 degree
    front field of view: ``-pi/2 + i * pi / B`` for even ``B`` (180: -90 .. +89 degrees), and
    ``-pi/2 + i * pi / (B - 1)`` for odd ``B`` (181: -90 .. +90 degrees)."""
    if num_beams < 1:
        raise ValueError(f"num_beams must be >= 1, got {num_beams}")
    if num_beams == 1:
        return torch.zeros(1, dtype=dtype, device=device)
    step = math.pi / (num_beams - 1 if num_beams % 2 == 1 else num_beams)
    i = torch.arange(num_beams, dtype=torch.float64)
    return (-math.pi / 2 + i * step).to(dtype=dtype, device=device)


@dataclass
class LaserRecords:
    """Laser records with poses (FLASER, or ROBOTLASER1).

    Attributes:
        ranges: ``(T, B)`` float32 ranges in metres (right to left).
        laser_poses: ``(T, 3)`` float64 pose of the laser in the log's world frame.
        odom_poses: ``(T, 3)`` float64 odometry pose of the robot (FLASER's ``odom_*``;
            ROBOTLASER1's ``robot_*``).
        timestamps: ``(T,)`` float64 ipc timestamps (s).
        logger_timestamps: ``(T,)`` float64 logger timestamps (s).
        angles: ``(B,)`` float32 beam angles (see the module's convention).
        range_max: the sensor's max range as the first record states it (ROBOTLASER1; as
            written, 0 included), else ``None``.
        line_numbers: ``(T,)`` 1-based line numbers in the file.
        path: the file the records were read from (``None`` when built by hand).
        range_min: the sensor's min range (m) where the source states one (ROS ``LaserScan``,
            see :mod:`gbptorch.data.rosbag`); :func:`to_laser_scan` uses it when no
            ``range_min`` is passed. CARMEN records state none (``None``: 0).
    """

    ranges: Tensor
    laser_poses: Tensor
    odom_poses: Tensor
    timestamps: Tensor
    logger_timestamps: Tensor
    angles: Tensor
    range_max: Optional[float] = None
    line_numbers: Optional[Tensor] = None
    path: Optional[str] = None
    range_min: Optional[float] = None

    def __len__(self) -> int:
        return int(self.ranges.shape[0])

    @property
    def num_beams(self) -> int:
        return int(self.ranges.shape[1])


@dataclass
class OdometryRecords:
    """ODOM records: ``poses (T, 3)``, ``velocities (T, 3)`` (tv, rv, accel), ``timestamps (T,)``
    (ipc) and ``logger_timestamps (T,)``, all float64; ``line_numbers (T,)``: 1-based line
    numbers in the file (``None`` when built by hand or read from a ROS bag)."""

    poses: Tensor
    velocities: Tensor
    timestamps: Tensor
    logger_timestamps: Tensor
    line_numbers: Optional[Tensor] = None

    def __len__(self) -> int:
        return int(self.poses.shape[0])


@dataclass
class RawLaserRecords:
    """RAWLASER records (no poses): ``ranges (T, B)``, ``angles (B,)``, ``timestamps (T,)``,
    ``logger_timestamps (T,)``, ``range_max`` (as the first record states it), ``line_numbers
    (T,)`` (1-based) and the ``path`` read."""

    ranges: Tensor
    angles: Tensor
    timestamps: Tensor
    logger_timestamps: Tensor
    range_max: Optional[float] = None
    line_numbers: Optional[Tensor] = None
    path: Optional[str] = None

    def __len__(self) -> int:
        return int(self.ranges.shape[0])


@dataclass
class RawOdometry:
    """Raw wheel odometry per laser record of a log (:func:`raw_odometry_from_corrected`,
    :func:`gbptorch.data.datasets.read_raw_odometry`).

    Attributes:
        flaser_index: ``(T,)`` long, the laser record each row belongs to.
        logger_timestamps: ``(T,)`` float64 (s), equal to the FLASER records' logger timestamps.
        poses: ``(T, 3)`` float64 raw odometry poses (theta wrapped to ``[-pi, pi)``).
    """

    flaser_index: Tensor
    logger_timestamps: Tensor
    poses: Tensor

    def __len__(self) -> int:
        return int(self.poses.shape[0])


@dataclass
class CarmenLog:
    """The records of one CARMEN log. Empty record types are ``None``.

    Attributes:
        path: the file read.
        flaser: FLASER records (front laser), or ``None``.
        odom: ODOM records, or ``None``.
        robotlaser: ROBOTLASER1 records, or ``None``.
        rawlaser: RAWLASER1 records, or ``None``.
        params: ``PARAM name value`` pairs.
        skipped: count of lines of each unknown message type.
    """

    path: str
    flaser: Optional[LaserRecords] = None
    odom: Optional[OdometryRecords] = None
    robotlaser: Optional[LaserRecords] = None
    rawlaser: Optional[RawLaserRecords] = None
    params: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)


_SNIFF_BYTES = 4096
_BOMS = ((b"\xff\xfe\x00\x00", "UTF-32-LE"), (b"\x00\x00\xfe\xff", "UTF-32-BE"), (b"\xff\xfe", "UTF-16-LE"),
         (b"\xfe\xff", "UTF-16-BE"))


def _foreign_encoding(head: bytes) -> Optional[str]:
    """What the first bytes of a log show when it is not ASCII / UTF-8 text (a byte-order mark
    of UTF-16 / UTF-32, or NUL bytes: UTF-16 without a mark, or binary data), else ``None``."""
    for bom, name in _BOMS:
        if head.startswith(bom):
            return f"{name} (byte-order mark {bom.hex(' ')})"
    nul = head.count(0)
    if nul * 100 <= len(head):  # ASCII text has none; a stray NUL is left to the line checks
        return None
    even, odd = head[0::2].count(0), head[1::2].count(0)
    if odd * 4 >= len(head) and even * 4 <= odd:
        return "UTF-16-LE (no byte-order mark: every second byte is NUL)"
    if even * 4 >= len(head) and odd * 4 <= even:
        return "UTF-16-BE (no byte-order mark: every second byte is NUL)"
    return f"binary, not text ({nul} NUL bytes in the first {len(head)})"


def _not_text(path: Path, what: str) -> ValueError:
    hint = ""
    if what.startswith("UTF-"):  # iconv's name of the encoding
        hint = f" (convert it: iconv -f {what.split(' ')[0].replace('-LE', 'LE').replace('-BE', 'BE')} -t UTF-8)"
    return ValueError(f"{path}: not a CARMEN text log: its encoding is {what}; CARMEN logs are ASCII (UTF-8) "
                      f"text{hint}")


def _open(path: Path):
    """``(text file, compressed)``: gzip is recognised by its magic bytes, not the name.

    Raises:
        ValueError: the (decompressed) file starts like UTF-16 / UTF-32 or binary data.
    """
    with open(path, "rb") as fh:
        head = fh.read(_SNIFF_BYTES)
    compressed = head[:2] == b"\x1f\x8b"
    if compressed:
        try:
            with gzip.open(path, "rb") as fh:
                head = fh.read(_SNIFF_BYTES)
        except (EOFError, OSError, zlib.error):  # a damaged gzip file: the reader names it
            head = b""
    what = _foreign_encoding(head)
    if what is not None:
        raise _not_text(path, what)
    # utf-8-sig: a UTF-8 byte-order mark is dropped (it would hide the first line's message type)
    if compressed:
        return gzip.open(path, "rt", encoding="utf-8-sig", errors="replace"), True
    return open(path, "rt", encoding="utf-8-sig", errors="replace"), False


class _Fail(ValueError):
    pass


def _floats(tokens: list[str], what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError as exc:
        raise _Fail(f"non-numeric {what}: {exc}") from None


def _finite_floats(tokens: list[str], what: str) -> list[float]:
    """:func:`_floats` for values that have no NaN / Inf meaning (poses): such a value is an error."""
    vals = _floats(tokens, what)
    if not all(math.isfinite(v) for v in vals):
        raise _Fail(f"non-finite {what}: {' '.join(tokens)}")
    return vals


def _count(tok: str, what: str) -> int:
    try:
        n = int(tok)
    except ValueError:
        raise _Fail(f"{what} must be an integer, got {tok!r}") from None
    if n < 0:
        raise _Fail(f"{what} must be >= 0, got {n}")
    return n


def _parse_flaser(tok: list[str]) -> tuple:
    if len(tok) < 2:
        raise _Fail("FLASER needs a beam count")
    n = _count(tok[1], "FLASER beam count")
    if n == 0:
        raise _Fail("FLASER with 0 beams (a scan needs at least one)")
    if len(tok) != 2 + n + 9:
        raise _Fail(f"FLASER with {n} beams needs {2 + n + 9} fields, got {len(tok)}")
    r = _floats(tok[2:2 + n], "FLASER range")
    p = _finite_floats(tok[2 + n:2 + n + 6], "FLASER pose")
    ts = _floats([tok[2 + n + 6], tok[2 + n + 8]], "FLASER timestamp")
    return r, p[:3], p[3:6], ts[0], ts[1]


def _parse_odom(tok: list[str]) -> tuple:
    if len(tok) != 10:
        raise _Fail(f"ODOM needs 10 fields (ODOM x y theta tv rv accel ts host logger_ts), got {len(tok)}")
    v = _finite_floats(tok[1:4], "ODOM pose") + _floats(tok[4:7], "ODOM field")
    ts = _floats([tok[7], tok[9]], "ODOM timestamp")
    return v[:3], v[3:6], ts[0], ts[1]


def _parse_laser_header(tok: list[str], kind: str) -> tuple[float, float, float, float, int, list[float], int]:
    """Shared head of ROBOTLASER1 / RAWLASER1: returns (start, fov, res, range_max, n, ranges,
    index after the remissions)."""
    if len(tok) < 9:
        raise _Fail(f"{kind} is too short ({len(tok)} fields)")
    head = _floats(tok[2:7], f"{kind} header")
    start, fov, res, range_max = head[0], head[1], head[2], head[3]
    n = _count(tok[8], f"{kind} beam count")
    if n == 0:
        raise _Fail(f"{kind} with 0 beams (a scan needs at least one)")
    if len(tok) < 9 + n + 1:
        raise _Fail(f"{kind} with {n} beams is truncated ({len(tok)} fields)")
    ranges = _floats(tok[9:9 + n], f"{kind} range")
    m = _count(tok[9 + n], f"{kind} remission count")
    return start, fov, res, range_max, n, ranges, 9 + n + 1 + m


def _parse_robotlaser(tok: list[str]) -> tuple:
    start, fov, res, range_max, n, ranges, i = _parse_laser_header(tok, "ROBOTLASER1")
    if len(tok) != i + 14:
        raise _Fail(f"ROBOTLASER1 needs {i + 14} fields, got {len(tok)}")
    p = _finite_floats(tok[i:i + 6], "ROBOTLASER1 pose")
    ts = _floats([tok[i + 11], tok[i + 13]], "ROBOTLASER1 timestamp")
    return (start, res, range_max), ranges, p[:3], p[3:6], ts[0], ts[1]


def _parse_rawlaser(tok: list[str]) -> tuple:
    start, fov, res, range_max, n, ranges, i = _parse_laser_header(tok, tok[0])
    if len(tok) != i + 3:
        raise _Fail(f"{tok[0]} needs {i + 3} fields, got {len(tok)}")
    ts = _floats([tok[i], tok[i + 2]], f"{tok[0]} timestamp")
    return (start, res, range_max), ranges, ts[0], ts[1]


def _poses(rows: list[list[float]]) -> Tensor:
    t = torch.tensor(rows, dtype=torch.float64).reshape(-1, 3)
    t[:, 2] = wrap_angle(t[:, 2])
    return t


def _ranges(rows: list[list[float]], kind: str, path: Path, lines: list[int]) -> Tensor:
    n = {len(r) for r in rows}
    if len(n) > 1:
        first = len(rows[0])
        bad = next(i for i, r in enumerate(rows) if len(r) != first)
        raise ValueError(f"{path}:{lines[bad]}: {kind} has {len(rows[bad])} beams, earlier records {first}")
    return torch.tensor(rows, dtype=torch.float32).reshape(len(rows), -1)


def _angles_from(headers: list[tuple], n: int, kind: str, path: Path, lines: list[int]) -> tuple[Tensor, float]:
    start, res, range_max = headers[0]
    for h, ln in zip(headers, lines):
        if not (math.isclose(h[0], start, abs_tol=1e-6) and math.isclose(h[1], res, abs_tol=1e-9)):
            raise ValueError(f"{path}:{ln}: {kind} beam angles change within the log")
    i = torch.arange(n, dtype=torch.float64)
    return (start + i * res).to(torch.float32), float(range_max)


def read_carmen(path: PathLike) -> CarmenLog:
    """Read a CARMEN log (plain or gzip-compressed) -> :class:`CarmenLog`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: a FLASER/ODOM/ROBOTLASER1/RAWLASER1 line is malformed or has no beams
            (``path:line: why``), the beam count changes between records of one type, a
            gzip file is truncated or corrupt (``path: ... after line N``), or the file is not
            ASCII / UTF-8 text (``path: not a CARMEN text log: its encoding is ...``: UTF-16,
            UTF-32, binary data).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CARMEN log not found: {path}")
    fl: dict[str, list] = {k: [] for k in ("r", "lp", "op", "ts", "lts", "ln")}
    od: dict[str, list] = {k: [] for k in ("p", "v", "ts", "lts", "ln")}
    rl: dict[str, list] = {k: [] for k in ("h", "r", "lp", "op", "ts", "lts", "ln")}
    rw: dict[str, list] = {k: [] for k in ("h", "r", "ts", "lts", "ln")}
    params: dict[str, str] = {}
    skipped: dict[str, int] = {}
    lineno = 0
    undecodable = 0  # lines with bytes that are not UTF-8 (replaced by U+FFFD)
    fh, compressed = _open(path)
    try:
        for lineno, line in enumerate(fh, start=1):
            if "\ufffd" in line:
                undecodable += 1
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            kind = tok[0]
            try:
                if kind == "FLASER":
                    r, lp, op, ts, lts = _parse_flaser(tok)
                    for k, v in zip(("r", "lp", "op", "ts", "lts", "ln"), (r, lp, op, ts, lts, lineno)):
                        fl[k].append(v)
                elif kind == "ODOM":
                    p, v, ts, lts = _parse_odom(tok)
                    for k, x in zip(("p", "v", "ts", "lts", "ln"), (p, v, ts, lts, lineno)):
                        od[k].append(x)
                elif kind == "ROBOTLASER1":
                    h, r, lp, op, ts, lts = _parse_robotlaser(tok)
                    for k, x in zip(("h", "r", "lp", "op", "ts", "lts", "ln"), (h, r, lp, op, ts, lts, lineno)):
                        rl[k].append(x)
                elif kind == "RAWLASER1":
                    h, r, ts, lts = _parse_rawlaser(tok)
                    for k, x in zip(("h", "r", "ts", "lts", "ln"), (h, r, ts, lts, lineno)):
                        rw[k].append(x)
                elif kind == "PARAM":
                    if len(tok) >= 3:
                        params[tok[1]] = tok[2]
                else:
                    skipped[kind] = skipped.get(kind, 0) + 1
            except _Fail as exc:
                raise ValueError(f"{path}:{lineno}: malformed {kind} line: {exc}") from None
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        if not compressed:
            raise
        raise ValueError(f"{path}: truncated or corrupt gzip file after line {lineno} "
                         f"({type(exc).__name__}: {exc})") from exc
    finally:
        fh.close()
    if undecodable and not (fl["r"] or od["p"] or rl["r"] or rw["r"] or params):
        raise _not_text(path, f"not ASCII / UTF-8 ({undecodable} of {lineno} lines hold undecodable bytes) "
                              f"and no CARMEN record was found")

    log = CarmenLog(path=str(path), params=params, skipped=skipped)
    f64 = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    if fl["r"]:
        ranges = _ranges(fl["r"], "FLASER", path, fl["ln"])
        log.flaser = LaserRecords(ranges, _poses(fl["lp"]), _poses(fl["op"]), f64(fl["ts"]), f64(fl["lts"]),
                                  flaser_angles(ranges.shape[1]), None, torch.tensor(fl["ln"]), str(path))
    if od["p"]:
        log.odom = OdometryRecords(_poses(od["p"]), f64(od["v"]).reshape(-1, 3), f64(od["ts"]), f64(od["lts"]),
                                   torch.tensor(od["ln"]))
    if rl["r"]:
        ranges = _ranges(rl["r"], "ROBOTLASER1", path, rl["ln"])
        angles, range_max = _angles_from(rl["h"], ranges.shape[1], "ROBOTLASER1", path, rl["ln"])
        log.robotlaser = LaserRecords(ranges, _poses(rl["lp"]), _poses(rl["op"]), f64(rl["ts"]), f64(rl["lts"]),
                                      angles, range_max, torch.tensor(rl["ln"]), str(path))
    if rw["r"]:
        ranges = _ranges(rw["r"], "RAWLASER1", path, rw["ln"])
        angles, range_max = _angles_from(rw["h"], ranges.shape[1], "RAWLASER1", path, rw["ln"])
        log.rawlaser = RawLaserRecords(ranges, angles, f64(rw["ts"]), f64(rw["lts"]), range_max,
                                       torch.tensor(rw["ln"]), str(path))
    return log


def to_laser_scan(
    records: Union[LaserRecords, RawLaserRecords, CarmenLog],
    range_max: Optional[float] = None,
    range_min: Optional[float] = None,
    angles: Optional[Tensor] = None,
) -> LaserScan:
    """Laser records -> :class:`~gbptorch.scans.LaserScan` with ``ranges (T, B)``.

    Args:
        records: FLASER/ROBOTLASER1/RAWLASER1 records, or a :class:`CarmenLog` (its FLASER records,
            else its ROBOTLASER1 records).
        range_max: the max-range reading (m). Readings ``>= range_max`` are max-range readings
            (REP 117: clamped to ``range_max``). Default: the max range the records state
            (ROBOTLASER1 / RAWLASER1), or for records that state none (FLASER) their largest
            reading (:func:`largest_reading`). A smaller value (e.g. 40 m) treats long returns as
            max range.
        range_min: readings below it are invalid (too close). Default: the records'
            ``range_min`` (ROS bags state it), else ``0.0``. CARMEN logs write 0 for no
            return on some lasers; with the default ``0.0`` such zeros stay valid hits, pass e.g.
            ``0.01`` to mask them out.
        angles: ``(B,)`` beam angles overriding the records' (see :func:`flaser_angles`).

    Raises:
        ValueError: ``range_max`` is not given and the records state a max range that is not a
            positive finite number (e.g. 0: the value is not made up; pass the sensor's
            ``range_max``); the message names the file and the first record's line.
    """
    if isinstance(records, CarmenLog):
        rec = records.flaser if records.flaser is not None else records.robotlaser
        if rec is None:
            raise ValueError(f"{records.path}: no FLASER or ROBOTLASER1 records")
        records = rec
    if range_max is None:
        stated = records.range_max
        if stated is None:
            range_max = largest_reading(records)
        elif math.isfinite(stated) and stated > 0:
            range_max = stated
        else:
            kind = "ROBOTLASER1" if isinstance(records, LaserRecords) else "RAWLASER1"
            lines = getattr(records, "line_numbers", None)
            where = f"{records.path or '<records>'}" + (f":{int(lines[0])}" if lines is not None and len(lines) else "")
            raise ValueError(f"{where}: the {kind} records state range_max {stated}, not a positive range; "
                             f"pass the sensor's range_max to to_laser_scan explicitly")
    range_max = number(range_max, "range_max (m)", low=0.0, low_open=True)
    if range_min is None:
        stated_min = getattr(records, "range_min", None)
        range_min = 0.0 if stated_min is None else float(stated_min)
    range_min = number(range_min, "range_min (m)", low=0.0)
    a = records.angles if angles is None else torch.as_tensor(angles, dtype=torch.float32)
    try:
        return LaserScan(records.ranges, a, range_min=range_min, range_max=float(range_max))
    except ValueError as exc:  # e.g. a header whose resolution gives non-increasing angles
        raise ValueError(f"{getattr(records, 'path', None) or '<records>'}: {exc}") from None


# --------------------------------------------------------------------------- raw odometry
_OUTSIDE = ("drop", "error", "clamp")


def interpolate_poses(times: Tensor, poses: Tensor, query: Tensor, outside: str = "error",
                      what: str = "poses") -> tuple[Tensor, Tensor]:
    """Poses at ``query`` times from a time series: linear in ``x, y``, shortest arc in ``theta``.

    Args:
        times: ``(N,)`` sample times (s), non-decreasing (equal times allowed: the later sample
            of a tie is used from that time on).
        poses: ``(N, 3)`` ``(x, y, theta)`` at ``times``.
        query: ``(T,)`` times (s) to interpolate at.
        outside: query times before ``times[0]`` or after ``times[-1]``: ``"error"`` raises
            ``ValueError``, ``"clamp"`` holds the end pose, ``"drop"`` leaves them out of the
            result (see the returned mask).
        what: the series' name in error messages.

    Returns:
        ``(poses (T', 3) float64 with theta wrapped to [-pi, pi), inside (T,) bool)``: ``inside``
        marks the query times within ``[times[0], times[-1]]``; ``T' = T`` unless ``outside`` is
        ``"drop"``, then ``T' = inside.sum()``.

    Example:
        >>> t = torch.tensor([0.0, 1.0])
        >>> p = torch.tensor([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0]], dtype=torch.float64)
        >>> out, inside = interpolate_poses(t, p, torch.tensor([0.5]))
        >>> [round(v, 4) for v in out[0].tolist()]  # heading across +-pi, not through 0
        [0.5, 1.0, -3.1416]
    """
    if outside not in _OUTSIDE:
        raise ValueError(f"outside must be one of {_OUTSIDE}, got {outside!r}")
    t = torch.as_tensor(times, dtype=torch.float64).reshape(-1)
    p = torch.as_tensor(poses, dtype=torch.float64).reshape(-1, 3)
    q = torch.as_tensor(query, dtype=torch.float64).reshape(-1)
    if t.numel() == 0 or t.numel() != p.shape[0]:
        raise ValueError(f"{what}: need N >= 1 times and (N, 3) poses, got {tuple(t.shape)} and {tuple(p.shape)}")
    if t.numel() > 1 and bool((t[1:] < t[:-1]).any()):
        i = int(torch.nonzero(t[1:] < t[:-1])[0, 0]) + 1
        raise ValueError(f"{what}: sample times must be non-decreasing: the timestamps decrease at sample {i} "
                         f"({float(t[i]):.6f} s after {float(t[i - 1]):.6f} s)")
    if not (bool(torch.isfinite(t).all()) and bool(torch.isfinite(p).all()) and bool(torch.isfinite(q).all())):
        raise ValueError(f"{what}: times, poses and query times must be finite")
    inside = (q >= t[0]) & (q <= t[-1])
    if outside == "error" and not bool(inside.all()):
        bad = int((~inside).sum())
        raise ValueError(f"{what}: {bad} of {q.numel()} query times lie outside the samples' time span "
                         f"[{float(t[0]):.6f}, {float(t[-1]):.6f}] s (first {float(q[~inside][0]):.6f} s); "
                         f"pass outside='drop' to leave them out or 'clamp' to hold the end poses")
    if outside == "drop":
        q = q[inside]
    qc = q.clamp(float(t[0]), float(t[-1]))
    n = t.numel()
    if n == 1:
        out = p.expand(q.numel(), 3).clone()
    else:
        i = (torch.searchsorted(t, qc, right=True) - 1).clamp(0, n - 2)
        t0, t1 = t[i], t[i + 1]
        dt = t1 - t0
        a = torch.where(dt > 0, (qc - t0) / torch.where(dt > 0, dt, torch.ones_like(dt)), torch.ones_like(dt))
        a = a.clamp(0.0, 1.0)
        p0, p1 = p[i], p[i + 1]
        xy = p0[:, :2] + a[:, None] * (p1[:, :2] - p0[:, :2])
        th = p0[:, 2] + a * wrap_angle(p1[:, 2] - p0[:, 2])
        out = torch.cat([xy, th[:, None]], dim=1)
    out[:, 2] = wrap_angle(out[:, 2])
    return out, inside


def _laser_lines(log: CarmenLog) -> tuple[list[int], Tensor, Tensor]:
    """Line numbers, robot (odometry) poses and ipc timestamps of all laser records with poses
    (FLASER and ROBOTLASER1), in file order."""
    recs = [r for r in (log.flaser, log.robotlaser) if r is not None]
    if not recs:
        return [], torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, dtype=torch.float64)
    for r in recs:
        if r.line_numbers is None:
            raise ValueError(f"{log.path}: laser records without line numbers (read the log with read_carmen)")
    lines = torch.cat([r.line_numbers for r in recs])
    poses = torch.cat([r.odom_poses for r in recs])
    ts = torch.cat([r.timestamps for r in recs])
    order = torch.argsort(lines)
    return lines[order].tolist(), poses[order], ts[order]


def odometry_restarts(log: CarmenLog, tol: float = 1e-6) -> Tensor:
    """``(N,)`` bool over ``log.odom``: the ODOM records that restart odometry at a corrected pose.

    A corrected CARMEN log (e.g. the Radish Intel log) writes, after each laser record, an ODOM
    record holding the laser record's (corrected) robot pose, and continues the following ODOM
    records from there with the raw odometry increments. A record counts as a restart when it is
    the first ODOM record after a FLASER/ROBOTLASER1 record in the file and its pose equals that
    record's robot pose (``odom_x odom_y odom_theta`` / ``robot_*``) within ``tol`` (m, rad).

    Raises:
        ValueError: the log has no ODOM records, or records without line numbers.
    """
    odom = log.odom
    if odom is None or len(odom) == 0:
        raise ValueError(f"{log.path}: no ODOM records")
    if odom.line_numbers is None:
        raise ValueError(f"{log.path}: ODOM records without line numbers (read the log with read_carmen)")
    lines, lposes, _ = _laser_lines(log)
    restart = torch.zeros(len(odom), dtype=torch.bool)
    if not lines:
        return restart
    olines = odom.line_numbers.tolist()
    j = -1  # index of the last laser record before the current ODOM record
    prev_line = -1
    for k, ln in enumerate(olines):
        while j + 1 < len(lines) and lines[j + 1] < ln:
            j += 1
        if j >= 0 and lines[j] > prev_line:  # first ODOM after laser record j
            d = odom.poses[k] - lposes[j]
            if abs(float(d[0])) <= tol and abs(float(d[1])) <= tol and abs(float(wrap_angle(d[2:3])[0])) <= tol:
                restart[k] = True
        prev_line = ln
    return restart


def rebuild_raw_odometry(log: CarmenLog, tol: float = 1e-6) -> OdometryRecords:
    """Continuous raw odometry from the ODOM records of a corrected CARMEN log.

    Frames: the result is in the raw odometry frame of the log's first ODOM record (the ODOM
    records before the first restart are raw odometry and are kept as they are). Each later
    record is the previous continuous pose composed with the increment between consecutive ODOM
    records, ``inverse(odom[k-1]) o odom[k]`` (in the robot frame of ``odom[k-1]``); at a restart
    (:func:`odometry_restarts`) the increment is zero (the jump there is the correction, not
    motion). A log without restarts (a raw log) comes back unchanged up to rounding.

    Returns:
        :class:`OdometryRecords` with ``poses (N, 3)`` float64 (theta wrapped to ``[-pi, pi)``),
        the records' velocities, line numbers and logger timestamps, and ``timestamps (N,)``: the
        records' ipc timestamps, except at restarts (written with timestamp 0 in the Intel log),
        which get the timestamp of the laser record whose pose they restart from.
    """
    odom = log.odom
    restart = odometry_restarts(log, tol)
    p = odom.poses.tolist()
    out = [list(p[0])]
    ts = odom.timestamps.clone()
    if bool(restart.any()):
        lines, _, lts = _laser_lines(log)
        lines_t = torch.tensor(lines)
        idx = torch.searchsorted(lines_t, odom.line_numbers[restart]) - 1
        ts[restart] = lts[idx]
    rs = restart.tolist()
    x, y, th = p[0]
    for k in range(1, len(p)):
        if not rs[k]:
            px, py, pth = p[k - 1]
            cx, cy, cth = p[k]
            c, s = math.cos(pth), math.sin(pth)
            dx, dy = cx - px, cy - py
            lx, ly = c * dx + s * dy, -s * dx + c * dy  # increment in the frame of odom[k-1]
            dth = cth - pth
            c2, s2 = math.cos(th), math.sin(th)
            x, y, th = x + c2 * lx - s2 * ly, y + s2 * lx + c2 * ly, th + dth
        out.append([x, y, th])
    poses = _poses(out)
    return OdometryRecords(poses, odom.velocities.clone(), ts, odom.logger_timestamps.clone(),
                           None if odom.line_numbers is None else odom.line_numbers.clone())


def _time_order_error(log: CarmenLog, recs: LaserRecords, laser: str, raw: OdometryRecords, k: Tensor,
                      inside: Tensor) -> Optional[str]:
    """Why laser records lie before the first / after the last ODOM record in the file when the
    cause is that the timestamps decrease, else ``None``: a record before the first ODOM record
    but later than it in time (or after the last, earlier). ``k (T,)``: the index of the ODOM
    record before each laser record in the file (-1: none); ``inside (T,)``: covered records."""
    kind = "FLASER" if laser == "flaser" else "ROBOTLASER1"
    ts, n = raw.timestamps, len(raw)
    olines = raw.line_numbers
    tail = ("; the raw odometry is interpolated between the ODOM records around each laser record in the file, so "
            "the records must be written in time order (the timestamps must not decrease)")
    for i in torch.nonzero(~inside).squeeze(1).tolist():
        t, line = float(recs.timestamps[i]), int(recs.line_numbers[i])
        if int(k[i]) < 0 and t > float(ts[0]):
            return (f"{log.path}:{line}: the timestamps decrease: {kind} record {i} ({t:.6f} s) comes before ODOM "
                    f"record 0 (line {int(olines[0])}, {float(ts[0]):.6f} s) in the file but after it in time" + tail)
        if int(k[i]) >= n - 1 and t < float(ts[n - 1]):
            return (f"{log.path}:{line}: the timestamps decrease: {kind} record {i} ({t:.6f} s) comes after ODOM "
                    f"record {n - 1} (line {int(olines[n - 1])}, {float(ts[n - 1]):.6f} s) in the file but before "
                    f"it in time" + tail)
    return None


def _check_odometry_runs_forward(log: CarmenLog, raw: OdometryRecords) -> None:
    """``ValueError`` naming the first decreasing ODOM record when the ODOM records run backwards
    in time over the log (the last earlier than the first: a log written in reverse, or
    timestamps that count down). Local jitter (the Intel log's ODOM timestamps go back by up to
    0.6 s) passes."""
    ts, n = raw.timestamps, len(raw)
    if n > 1 and float(ts[-1]) < float(ts[0]):
        j = int(torch.nonzero(ts[1:] < ts[:-1])[0, 0]) + 1
        line = f":{int(raw.line_numbers[j])}" if raw.line_numbers is not None else ""
        raise ValueError(f"{log.path}{line}: the timestamps decrease: ODOM record {j} ({float(ts[j]):.6f} s) comes "
                         f"after ODOM record {j - 1} ({float(ts[j - 1]):.6f} s), and the ODOM records run backwards "
                         f"in time (from {float(ts[0]):.6f} s at the first to {float(ts[-1]):.6f} s at the last); "
                         f"the raw odometry is interpolated in time between the ODOM records, which must be written "
                         f"in time order")


def raw_odometry_from_corrected(log: Union[CarmenLog, PathLike], laser: str = "flaser",
                                outside: str = "error", tol: float = 1e-6):
    """Raw odometry at the laser records' times, rebuilt from a corrected log's ODOM records.

    Corrected CARMEN logs overwrite the poses of their laser records with the corrected (SLAM)
    poses and restart ODOM at each of them; this undoes the restarts
    (:func:`rebuild_raw_odometry`) and interpolates the continuous odometry at the laser
    records' ipc timestamps, between the ODOM records just before and just after each laser
    record in the file (linear in x, y, shortest arc in theta; the fraction clamped to
    ``[0, 1]``). The file's order is used, not a search over sorted timestamps: the Intel log's
    ODOM timestamps jitter out of order by up to 0.6 s, and a time search mixes records (the
    ODOM record written just before each laser record carries the laser record's timestamp, so
    there the result is that record's pose exactly).

    Args:
        log: a :class:`CarmenLog` from :func:`read_carmen`, or the path of a log.
        laser: ``"flaser"`` or ``"robotlaser"``: the records to interpolate at.
        outside: laser records before the first or after the last ODOM record in the file
            (and not at that record's timestamp): ``"error"``, ``"drop"`` (left out of the
            result; ``flaser_index`` says which remain) or ``"clamp"`` (the end pose).
        tol: pose tolerance (m, rad) of the restart detection.

    Returns:
        :class:`RawOdometry` (as :func:`~gbptorch.data.datasets.read_raw_odometry`):
        ``flaser_index (T,)`` the laser records' indices, ``logger_timestamps (T,)`` theirs,
        ``poses (T, 3)`` float64 raw odometry in the frame of the log's first ODOM record.

    Raises:
        ValueError: no ODOM or no such laser records (naming the file), or laser records outside
            the ODOM records with ``outside="error"``: the message says the timestamps decrease
            (naming the record, its index and line) when that is why (a laser record before the
            first ODOM record in the file but later in time, or after the last but earlier, or
            ODOM records that run backwards in time), else that the records lie outside; ODOM
            records that run backwards in time (the last earlier than the first) with any
            ``outside``, naming the first ODOM record whose timestamp decreases.
    """
    if not isinstance(log, CarmenLog):
        log = read_carmen(log)
    if outside not in _OUTSIDE:
        raise ValueError(f"outside must be one of {_OUTSIDE}, got {outside!r}")
    if laser not in ("flaser", "robotlaser"):
        raise ValueError(f"laser must be 'flaser' or 'robotlaser', got {laser!r}")
    recs = getattr(log, laser)
    if recs is None or len(recs) == 0:
        raise ValueError(f"{log.path}: no {'FLASER' if laser == 'flaser' else 'ROBOTLASER1'} records")
    raw = rebuild_raw_odometry(log, tol)
    _check_odometry_runs_forward(log, raw)
    n = len(raw)
    if recs.line_numbers is None:
        raise ValueError(f"{log.path}: laser records without line numbers (read the log with read_carmen)")
    # the ODOM records just before (k) and after (k + 1) each laser record in the file
    k = torch.searchsorted(raw.line_numbers, recs.line_numbers) - 1
    t = recs.timestamps
    kb, ka = k.clamp(0, n - 1), (k + 1).clamp(0, n - 1)
    tb, ta = raw.timestamps[kb], raw.timestamps[ka]
    both = (k >= 0) & (k + 1 <= n - 1)
    # with one neighbour only (before the first / after the last ODOM record), the laser record is
    # covered only when it has that record's timestamp
    inside = both | ((k < 0) & (t == ta)) | ((k + 1 > n - 1) & (t == tb))
    kb = torch.where(k < 0, ka, kb)
    ka = torch.where(k + 1 > n - 1, kb, ka)
    tb, ta = raw.timestamps[kb], raw.timestamps[ka]
    dt = ta - tb
    a = torch.where(dt > 0, (t - tb) / torch.where(dt > 0, dt, torch.ones_like(dt)), torch.zeros_like(dt)).clamp(0, 1)
    p0, p1 = raw.poses[kb], raw.poses[ka]
    poses = torch.cat([p0[:, :2] + a[:, None] * (p1[:, :2] - p0[:, :2]),
                       (p0[:, 2] + a * wrap_angle(p1[:, 2] - p0[:, 2]))[:, None]], dim=1)
    poses[:, 2] = wrap_angle(poses[:, 2])
    if outside == "error" and not bool(inside.all()):
        decrease = _time_order_error(log, recs, laser, raw, k, inside)
        if decrease is not None:
            raise ValueError(decrease)
        bad = int((~inside).sum())
        first = int(recs.line_numbers[~inside][0])
        raise ValueError(f"{log.path}:{first}: {bad} laser record(s) lie before the first or after the last ODOM "
                         f"record; pass outside='drop' to leave them out or 'clamp' to hold the end poses")
    index = torch.arange(len(recs))
    lts = recs.logger_timestamps
    if outside == "drop":
        index, lts, poses = index[inside], lts[inside], poses[inside]
    return RawOdometry(index, lts.clone(), poses)
