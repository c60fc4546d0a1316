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

Max range: ROBOTLASER1 / RAWLASER1 records state the sensor's max range and
:func:`to_laser_scan` uses it; a stated max range that is not a positive number (some loggers
write 0) raises ``ValueError`` naming the file and the record's line, unless ``range_max`` is
passed explicitly. FLASER records state none: :func:`to_laser_scan` then uses
:data:`INTEL_MAX_RANGE` (the Intel log's), or the ``range_max`` passed.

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

__all__ = [
    "LaserRecords",
    "OdometryRecords",
    "RawLaserRecords",
    "CarmenLog",
    "read_carmen",
    "flaser_angles",
    "to_laser_scan",
    "INTEL_MAX_RANGE",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Max-range readings in the Intel log are 81.83 m; readings at or above this are max range.
INTEL_MAX_RANGE = 81.8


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
        max_range: the sensor's max range as the first record states it (ROBOTLASER1; as
            written, 0 included), else ``None``.
        line_numbers: ``(T,)`` 1-based line numbers in the file.
        path: the file the records were read from (``None`` when built by hand).
    """

    ranges: Tensor
    laser_poses: Tensor
    odom_poses: Tensor
    timestamps: Tensor
    logger_timestamps: Tensor
    angles: Tensor
    max_range: Optional[float] = None
    line_numbers: Optional[Tensor] = None
    path: Optional[str] = None

    def __len__(self) -> int:
        return int(self.ranges.shape[0])

    @property
    def num_beams(self) -> int:
        return int(self.ranges.shape[1])


@dataclass
class OdometryRecords:
    """ODOM records: ``poses (T, 3)``, ``velocities (T, 3)`` (tv, rv, accel), ``timestamps (T,)``
    (ipc) and ``logger_timestamps (T,)``, all float64."""

    poses: Tensor
    velocities: Tensor
    timestamps: Tensor
    logger_timestamps: Tensor

    def __len__(self) -> int:
        return int(self.poses.shape[0])


@dataclass
class RawLaserRecords:
    """RAWLASER records (no poses): ``ranges (T, B)``, ``angles (B,)``, ``timestamps (T,)``,
    ``logger_timestamps (T,)``, ``max_range`` (as the first record states it), ``line_numbers
    (T,)`` (1-based) and the ``path`` read."""

    ranges: Tensor
    angles: Tensor
    timestamps: Tensor
    logger_timestamps: Tensor
    max_range: Optional[float] = None
    line_numbers: Optional[Tensor] = None
    path: Optional[str] = None

    def __len__(self) -> int:
        return int(self.ranges.shape[0])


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


def _open(path: Path):
    """``(text file, compressed)``: gzip is recognised by its magic bytes, not the name."""
    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace"), True
    return open(path, "rt", encoding="utf-8", errors="replace"), False


class _Fail(ValueError):
    pass


def _floats(tokens: list[str], what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError as exc:
        raise _Fail(f"non-numeric {what}: {exc}") from None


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
    p = _floats(tok[2 + n:2 + n + 6], "FLASER pose")
    ts = _floats([tok[2 + n + 6], tok[2 + n + 8]], "FLASER timestamp")
    return r, p[:3], p[3:6], ts[0], ts[1]


def _parse_odom(tok: list[str]) -> tuple:
    if len(tok) != 10:
        raise _Fail(f"ODOM needs 10 fields (ODOM x y theta tv rv accel ts host logger_ts), got {len(tok)}")
    v = _floats(tok[1:7], "ODOM field")
    ts = _floats([tok[7], tok[9]], "ODOM timestamp")
    return v[:3], v[3:6], ts[0], ts[1]


def _parse_laser_header(tok: list[str], kind: str) -> tuple[float, float, float, float, int, list[float], int]:
    """Shared head of ROBOTLASER1 / RAWLASER1: returns (start, fov, res, max_range, n, ranges,
    index after the remissions)."""
    if len(tok) < 9:
        raise _Fail(f"{kind} is too short ({len(tok)} fields)")
    head = _floats(tok[2:7], f"{kind} header")
    start, fov, res, max_range = head[0], head[1], head[2], head[3]
    n = _count(tok[8], f"{kind} beam count")
    if n == 0:
        raise _Fail(f"{kind} with 0 beams (a scan needs at least one)")
    if len(tok) < 9 + n + 1:
        raise _Fail(f"{kind} with {n} beams is truncated ({len(tok)} fields)")
    ranges = _floats(tok[9:9 + n], f"{kind} range")
    m = _count(tok[9 + n], f"{kind} remission count")
    return start, fov, res, max_range, n, ranges, 9 + n + 1 + m


def _parse_robotlaser(tok: list[str]) -> tuple:
    start, fov, res, max_range, n, ranges, i = _parse_laser_header(tok, "ROBOTLASER1")
    if len(tok) != i + 14:
        raise _Fail(f"ROBOTLASER1 needs {i + 14} fields, got {len(tok)}")
    p = _floats(tok[i:i + 6], "ROBOTLASER1 pose")
    ts = _floats([tok[i + 11], tok[i + 13]], "ROBOTLASER1 timestamp")
    return (start, res, max_range), ranges, p[:3], p[3:6], ts[0], ts[1]


def _parse_rawlaser(tok: list[str]) -> tuple:
    start, fov, res, max_range, n, ranges, i = _parse_laser_header(tok, tok[0])
    if len(tok) != i + 3:
        raise _Fail(f"{tok[0]} needs {i + 3} fields, got {len(tok)}")
    ts = _floats([tok[i], tok[i + 2]], f"{tok[0]} timestamp")
    return (start, res, max_range), ranges, ts[0], ts[1]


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
    start, res, max_range = headers[0]
    for h, ln in zip(headers, lines):
        if not (math.isclose(h[0], start, abs_tol=1e-6) and math.isclose(h[1], res, abs_tol=1e-9)):
            raise ValueError(f"{path}:{ln}: {kind} beam angles change within the log")
    i = torch.arange(n, dtype=torch.float64)
    return (start + i * res).to(torch.float32), float(max_range)


def read_carmen(path: PathLike) -> CarmenLog:
    """Read a CARMEN log (plain or gzip-compressed) -> :class:`CarmenLog`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: a FLASER/ODOM/ROBOTLASER1/RAWLASER1 line is malformed or has no beams
            (``path:line: why``), the beam count changes between records of one type, or a
            gzip file is truncated or corrupt (``path: ... after line N``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CARMEN log not found: {path}")
    fl: dict[str, list] = {k: [] for k in ("r", "lp", "op", "ts", "lts", "ln")}
    od: dict[str, list] = {k: [] for k in ("p", "v", "ts", "lts")}
    rl: dict[str, list] = {k: [] for k in ("h", "r", "lp", "op", "ts", "lts", "ln")}
    rw: dict[str, list] = {k: [] for k in ("h", "r", "ts", "lts", "ln")}
    params: dict[str, str] = {}
    skipped: dict[str, int] = {}
    lineno = 0
    fh, compressed = _open(path)
    try:
        for lineno, line in enumerate(fh, start=1):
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
                    for k, x in zip(("p", "v", "ts", "lts"), (p, v, ts, lts)):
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

    log = CarmenLog(path=str(path), params=params, skipped=skipped)
    f64 = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    if fl["r"]:
        ranges = _ranges(fl["r"], "FLASER", path, fl["ln"])
        log.flaser = LaserRecords(ranges, _poses(fl["lp"]), _poses(fl["op"]), f64(fl["ts"]), f64(fl["lts"]),
                                  flaser_angles(ranges.shape[1]), None, torch.tensor(fl["ln"]), str(path))
    if od["p"]:
        log.odom = OdometryRecords(_poses(od["p"]), f64(od["v"]).reshape(-1, 3), f64(od["ts"]), f64(od["lts"]))
    if rl["r"]:
        ranges = _ranges(rl["r"], "ROBOTLASER1", path, rl["ln"])
        angles, max_range = _angles_from(rl["h"], ranges.shape[1], "ROBOTLASER1", path, rl["ln"])
        log.robotlaser = LaserRecords(ranges, _poses(rl["lp"]), _poses(rl["op"]), f64(rl["ts"]), f64(rl["lts"]),
                                      angles, max_range, torch.tensor(rl["ln"]), str(path))
    if rw["r"]:
        ranges = _ranges(rw["r"], "RAWLASER1", path, rw["ln"])
        angles, max_range = _angles_from(rw["h"], ranges.shape[1], "RAWLASER1", path, rw["ln"])
        log.rawlaser = RawLaserRecords(ranges, angles, f64(rw["ts"]), f64(rw["lts"]), max_range,
                                       torch.tensor(rw["ln"]), str(path))
    return log


def to_laser_scan(
    records: Union[LaserRecords, RawLaserRecords, CarmenLog],
    range_max: Optional[float] = None,
    range_min: float = 0.0,
    angles: Optional[Tensor] = None,
) -> LaserScan:
    """Laser records -> :class:`~gbptorch.scans.LaserScan` with ``ranges (T, B)``.

    Args:
        records: FLASER/ROBOTLASER1/RAWLASER1 records, or a :class:`CarmenLog` (its FLASER records,
            else its ROBOTLASER1 records).
        range_max: the max-range reading (m). Readings ``>= range_max`` are max-range readings
            (REP 117: clamped to ``range_max``); the Intel log's 81.83 m readings with
            ``range_max = INTEL_MAX_RANGE`` (81.8). Default: the max range the records state
            (ROBOTLASER1 / RAWLASER1), or :data:`INTEL_MAX_RANGE` for records that state none
            (FLASER). A smaller value (e.g. 40 m) treats long returns as max range.
        range_min: readings below it are invalid (too close). CARMEN logs write 0 for no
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
        stated = records.max_range
        if stated is None:
            range_max = INTEL_MAX_RANGE
        elif math.isfinite(stated) and stated > 0:
            range_max = stated
        else:
            kind = "ROBOTLASER1" if isinstance(records, LaserRecords) else "RAWLASER1"
            lines = getattr(records, "line_numbers", None)
            where = f"{records.path or '<records>'}" + (f":{int(lines[0])}" if lines is not None and len(lines) else "")
            raise ValueError(f"{where}: the {kind} records state max_range {stated}, not a positive range; "
                             f"pass the sensor's range_max to to_laser_scan explicitly")
    a = records.angles if angles is None else torch.as_tensor(angles, dtype=torch.float32)
    try:
        return LaserScan(records.ranges, a, range_min=range_min, range_max=float(range_max))
    except ValueError as exc:  # e.g. a header whose resolution gives non-increasing angles
        raise ValueError(f"{getattr(records, 'path', None) or '<records>'}: {exc}") from None
