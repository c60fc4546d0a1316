"""Synthetic, seeded environments: a closed room, the paper's office and a cluttered lab.

Convention:
    Every map's origin is ``(0, 0, 0)``: world metres equal grid-frame metres, the map spans
    ``[0, width] x [0, height]`` and the lower-left corner of cell (0, 0) is the world origin.
    Layouts are drawn in metres with a ``numpy.random.Generator`` seeded by ``seed`` and then
    rasterised at ``resolution``: the same ``(seed, resolution)`` gives the identical map, and
    the layout (rooms, doors, furniture, waypoints) does not depend on the resolution.
    A rectangle ``[x0, x1) x [y0, y1)`` covers the cells ``round(x0 / res) .. round(x1 / res) - 1``
    (at least one cell); small obstacles (legs) cover ``max(1, round(size / res))`` cells per side.

Example:
    >>> grid = office(seed=0)
    >>> grid.size_m
    (20.0, 14.0)
    >>> waypoints = office_waypoints(seed=0)   # corridor -> door -> room -> ... (metres)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from gbptorch.maps.grid import OccupancyGrid
from gbptorch.validation import number

__all__ = [
    "rectangular_room",
    "office",
    "office_layout",
    "office_waypoints",
    "OfficeLayout",
    "cluttered",
]

Rect = tuple[float, float, float, float]  # (x0, y0, x1, y1), metres


# ---------------------------------------------------------------------------- rasterising
def _cells(v: float, res: float) -> int:
    return int(round(v / res))


def _fill_rect(occ: np.ndarray, rect: Rect, res: float) -> None:
    x0, y0, x1, y1 = rect
    h, w = occ.shape
    c0, c1 = _cells(x0, res), _cells(x1, res)
    r0, r1 = _cells(y0, res), _cells(y1, res)
    c1, r1 = max(c1, c0 + 1), max(r1, r0 + 1)
    occ[max(r0, 0):min(r1, h), max(c0, 0):min(c1, w)] = True


def _fill_square(occ: np.ndarray, cx: float, cy: float, size: float, res: float) -> None:
    """A small square obstacle (a table or chair leg) of side ``size`` centred at (cx, cy)."""
    n = max(1, int(round(size / res)))
    c0 = int(math.floor(cx / res - n / 2 + 0.5))
    r0 = int(math.floor(cy / res - n / 2 + 0.5))
    h, w = occ.shape
    occ[max(r0, 0):min(r0 + n, h), max(c0, 0):min(c0 + n, w)] = True


def _grid_shape(width: float, height: float, res: float) -> tuple[int, int]:
    if not (res > 0 and math.isfinite(res)):
        raise ValueError(f"resolution must be a positive number, got {res}")
    return _cells(height, res), _cells(width, res)


def _outer_walls(occ: np.ndarray, width: float, height: float, t: float, res: float) -> None:
    _fill_rect(occ, (0.0, 0.0, width, t), res)
    _fill_rect(occ, (0.0, height - t, width, height), res)
    _fill_rect(occ, (0.0, 0.0, t, height), res)
    _fill_rect(occ, (width - t, 0.0, width, height), res)


def _grid(occ: np.ndarray, res: float, name: str) -> OccupancyGrid:
    return OccupancyGrid.from_occupancy(torch.from_numpy(occ.copy()), res, (0.0, 0.0, 0.0), name=name)


# ---------------------------------------------------------------------------- furniture
@dataclass
class _Piece:
    """A piece of furniture: an oriented rectangle, solid or standing on four legs."""

    cx: float
    cy: float
    length: float  # along the heading
    depth: float
    heading: float
    legs: bool
    leg_size: float = 0.05

    def corners(self, inset: float = 0.0) -> np.ndarray:
        c, s = math.cos(self.heading), math.sin(self.heading)
        hl, hd = self.length / 2 - inset, self.depth / 2 - inset
        local = np.array([[-hl, -hd], [hl, -hd], [hl, hd], [-hl, hd]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.cx, self.cy])

    def bbox(self) -> Rect:
        c, s = abs(math.cos(self.heading)), abs(math.sin(self.heading))
        ex = c * self.length / 2 + s * self.depth / 2
        ey = s * self.length / 2 + c * self.depth / 2
        return self.cx - ex, self.cy - ey, self.cx + ex, self.cy + ey

    @property
    def radius(self) -> float:
        return 0.5 * math.hypot(self.length, self.depth)

    def rasterise(self, occ: np.ndarray, res: float) -> None:
        if self.legs:
            for x, y in self.corners(inset=self.leg_size / 2):
                _fill_square(occ, float(x), float(y), self.leg_size, res)
        elif abs(math.sin(2 * self.heading)) < 1e-9:  # axis aligned
            _fill_rect(occ, self.bbox(), res)
        else:  # filled oriented rectangle: cells whose centres lie inside
            x0, y0, x1, y1 = self.bbox()
            cols = np.arange(max(int(x0 / res) - 1, 0), min(int(x1 / res) + 2, occ.shape[1]))
            rows = np.arange(max(int(y0 / res) - 1, 0), min(int(y1 / res) + 2, occ.shape[0]))
            gx, gy = np.meshgrid((cols + 0.5) * res, (rows + 0.5) * res)
            c, s = math.cos(self.heading), math.sin(self.heading)
            u = c * (gx - self.cx) + s * (gy - self.cy)
            v = -s * (gx - self.cx) + c * (gy - self.cy)
            inside = (np.abs(u) <= self.length / 2) & (np.abs(v) <= self.depth / 2)
            occ[np.ix_(rows, cols)] |= inside


def _seg_point_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances of points ``p (N, 2)`` to the segment ``a -> b``."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _piece_clear_of(piece: _Piece, segments: Sequence[tuple[np.ndarray, np.ndarray]], clearance: float) -> bool:
    """True when no point of the piece's rectangle comes within ``clearance`` of a segment."""
    centre = np.array([[piece.cx, piece.cy]])
    segments = [(a, b) for a, b in segments
                if float(_seg_point_dist(centre, a, b)[0]) < piece.radius + clearance]
    if not segments:  # every segment is farther than the piece's circumcircle
        return True
    # sample the rectangle's boundary densely (a segment cannot cross the interior without
    # crossing the boundary, except when fully inside, which the centre sample catches)
    pts = [np.array([[piece.cx, piece.cy]])]
    cs = piece.corners()
    for i in range(4):
        a, b = cs[i], cs[(i + 1) % 4]
        n = max(2, int(np.linalg.norm(b - a) / 0.02) + 1)
        pts.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    pts = np.concatenate(pts)
    return all(float(_seg_point_dist(pts, a, b).min()) >= clearance for a, b in segments)


def _overlaps(piece: _Piece, others: Sequence[_Piece], gap: float) -> bool:
    bx0, by0, bx1, by1 = piece.bbox()
    for o in others:
        ox0, oy0, ox1, oy1 = o.bbox()
        if bx0 < ox1 + gap and ox0 < bx1 + gap and by0 < oy1 + gap and oy0 < by1 + gap:
            return True
    return False


def _inside(piece: _Piece, box: Rect, margin: float) -> bool:
    x0, y0, x1, y1 = piece.bbox()
    return x0 >= box[0] + margin and y0 >= box[1] + margin and x1 <= box[2] - margin and y1 <= box[3] - margin


def _place(rng: np.random.Generator, make, box: Rect, placed: list[_Piece], gap: float, margin: float,
           keep_out: Sequence[tuple[np.ndarray, np.ndarray]] = (), keep_clear: float = 0.0,
           tries: int = 200) -> _Piece | None:
    """Rejection-sample ``make(rng, box)`` until it fits in ``box`` without overlaps."""
    for _ in range(tries):
        piece = make(rng, box)
        if (_inside(piece, box, margin) and not _overlaps(piece, placed, gap)
                and _piece_clear_of(piece, keep_out, keep_clear)):
            placed.append(piece)
            return piece
    return None


# ---------------------------------------------------------------------------- rectangular room
def rectangular_room(
    width: float = 5.0,
    height: float = 4.0,
    resolution: float = 0.05,
    wall_thickness: float = 0.1,
    name: str | None = None,
) -> OccupancyGrid:
    """A closed, empty rectangular room.

    The grid covers ``[0, width] x [0, height]`` (origin ``(0, 0, 0)``); the walls fill the outer
    ``k = max(1, round(wall_thickness / resolution))`` cells, so the free interior is exactly
    ``[k r, W r - k r] x [k r, H r - k r]`` with ``r = resolution``, ``W = round(width / r)``,
    ``H = round(height / r)``. Closed form: from a free point ``(x, y)`` looking along ``+x``, the
    first occupied cell starts at ``W r - k r``, so the range is ``W r - k r - x``.

    Args:
        width, height: outer size in metres.
        resolution: cell side in metres.
        wall_thickness: wall thickness in metres (at least one cell).
    """
    width = number(width, "width (m)")  # 0 or negative: "too small" below
    height = number(height, "height (m)")
    resolution = number(resolution, "resolution (m)", low=0.0, low_open=True)
    wall_thickness = number(wall_thickness, "wall_thickness (m)", low=0.0, low_open=True)
    h, w = _grid_shape(width, height, resolution)
    k = max(1, _cells(wall_thickness, resolution))
    if h <= 2 * k or w <= 2 * k:
        raise ValueError(f"room {width} x {height} m is too small for walls of {wall_thickness} m")
    occ = np.zeros((h, w), dtype=bool)
    occ[:k, :] = occ[-k:, :] = True
    occ[:, :k] = occ[:, -k:] = True
    return _grid(occ, resolution, name or f"room({width}x{height})")


# ---------------------------------------------------------------------------- office
@dataclass
class OfficeLayout:
    """The office's geometry in metres (independent of the resolution).

    Attributes:
        width, height: map size (20 x 14 m).
        wall: wall thickness.
        corridor: ``(x0, y0, x1, y1)`` free corridor box.
        rooms: free box of each of the 8 rooms (0-3 south of the corridor, west to east; 4-7 north).
        doors: ``(x_centre, y_wall_centre)`` of each room's door in the corridor wall.
        door_width: the door gap.
        visit_points: a free point inside each room (the waypoints' goal in the room).
        furniture: the pieces of furniture per room.
        waypoints: corridor -> door -> room -> door -> corridor ..., see :func:`office_waypoints`.
    """

    width: float
    height: float
    wall: float
    corridor: Rect
    rooms: list[Rect]
    doors: list[tuple[float, float]]
    door_width: float
    visit_points: list[tuple[float, float]]
    furniture: list[list[_Piece]] = field(default_factory=list)
    waypoints: list[tuple[float, float]] = field(default_factory=list)


_OFFICE_W, _OFFICE_H, _OFFICE_WALL = 20.0, 14.0, 0.15
_CORRIDOR_Y = (6.0, 8.0)  # free corridor between its two walls
_DOOR_W = 0.9
_WAYPOINT_KEEP_CLEAR = 0.6  # furniture stays this far from waypoint segments (>= 0.3 m clearance)


def _table(rng: np.random.Generator, box: Rect, legs: bool | None = None) -> _Piece:
    length, depth = rng.uniform(1.2, 1.8), rng.uniform(0.7, 0.9)
    heading = float(rng.choice([0.0, math.pi / 2]))
    return _Piece(float(rng.uniform(box[0], box[2])), float(rng.uniform(box[1], box[3])), length, depth,
                  heading, legs=bool(rng.random() < 0.5) if legs is None else legs, leg_size=0.1)


def _chair(rng: np.random.Generator, box: Rect, legs: bool = False, rotate: bool = False) -> _Piece:
    size = rng.uniform(0.4, 0.5)
    heading = float(rng.uniform(-math.pi, math.pi)) if rotate else 0.0
    return _Piece(float(rng.uniform(box[0], box[2])), float(rng.uniform(box[1], box[3])), size, size,
                  heading, legs=legs, leg_size=0.05)


def _shelf_against_wall(rng: np.random.Generator, box: Rect, depth_range=(0.35, 0.5),
                        length_range=(1.0, 2.0)) -> _Piece:
    """A solid shelf/cabinet with its back to one of the box's walls."""
    length, depth = rng.uniform(*length_range), rng.uniform(*depth_range)
    side = int(rng.integers(4))
    x0, y0, x1, y1 = box
    eps = 0.01
    if side in (0, 1):  # south / north wall, runs along x
        cx = rng.uniform(x0 + length / 2, max(x0 + length / 2, x1 - length / 2))
        cy = y0 + depth / 2 + eps if side == 0 else y1 - depth / 2 - eps
        return _Piece(float(cx), float(cy), length, depth, 0.0, legs=False)
    cy = rng.uniform(y0 + length / 2, max(y0 + length / 2, y1 - length / 2))
    cx = x0 + depth / 2 + eps if side == 2 else x1 - depth / 2 - eps
    return _Piece(float(cx), float(cy), depth, length, 0.0, legs=False)


def office_layout(seed: int = 0) -> OfficeLayout:
    """Draw the office's layout (rooms, doors, furniture, waypoints) for ``seed``."""
    rng = np.random.default_rng(seed)
    W, H, t = _OFFICE_W, _OFFICE_H, _OFFICE_WALL
    cy0, cy1 = _CORRIDOR_Y
    corridor = (t, cy0, W - t, cy1)
    xs = [0.0, 5.0, 10.0, 15.0, 20.0]
    rooms: list[Rect] = []
    doors: list[tuple[float, float]] = []
    for south in (True, False):
        for i in range(4):
            x0 = xs[i] + (t if i == 0 else t / 2)
            x1 = xs[i + 1] - (t if i == 3 else t / 2)
            box = (x0, t, x1, cy0 - t) if south else (x0, cy1 + t, x1, H - t)
            rooms.append(box)
            # door centre on a 5 cm lattice so that every resolution that divides 5 cm is exact
            dx = round(float(rng.uniform(x0 + 0.9, x1 - 0.9)) / 0.05) * 0.05
            doors.append((dx, cy0 - t / 2 if south else cy1 + t / 2))

    visit_points: list[tuple[float, float]] = []
    furniture: list[list[_Piece]] = []
    room_segments: list[list[tuple[np.ndarray, np.ndarray]]] = []
    for k, (box, (dx, _)) in enumerate(zip(rooms, doors)):
        south = k < 4
        inside_y = box[3] - 0.8 if south else box[1] + 0.8
        # visit point: somewhere in the room's far half, away from the walls
        vx = float(rng.uniform(box[0] + 1.0, box[2] - 1.0))
        vy = float(rng.uniform(box[1] + 1.0, box[1] + 2.6) if south else rng.uniform(box[3] - 2.6, box[3] - 1.0))
        visit_points.append((vx, vy))
        inside = np.array([dx, inside_y])
        segs = [(np.array([dx, box[3] + 0.5 if south else box[1] - 0.5]), inside), (inside, np.array([vx, vy]))]
        room_segments.append(segs)
        placed: list[_Piece] = []
        # shelves against the walls, then tables, then chairs (each room different)
        for _ in range(int(rng.integers(0, 3))):
            _place(rng, _shelf_against_wall, box, placed, gap=0.3, margin=0.0, keep_out=segs,
                   keep_clear=_WAYPOINT_KEEP_CLEAR)
        for _ in range(int(rng.integers(2, 5))):
            _place(rng, _table, box, placed, gap=0.5, margin=0.3, keep_out=segs,
                   keep_clear=_WAYPOINT_KEEP_CLEAR)
        for _ in range(int(rng.integers(2, 7))):
            _place(rng, _chair, box, placed, gap=0.25, margin=0.2, keep_out=segs,
                   keep_clear=_WAYPOINT_KEEP_CLEAR)
        furniture.append(placed)

    # waypoints: along the corridor's centre line, into each room and back, west to east
    yc = 0.5 * (cy0 + cy1)
    order = sorted(range(8), key=lambda k: (doors[k][0], k))
    wps: list[tuple[float, float]] = [(t + 0.8, yc)]
    for k in order:
        dx = doors[k][0]
        south = k < 4
        inside_y = rooms[k][3] - 0.8 if south else rooms[k][1] + 0.8
        for p in [(dx, yc), (dx, inside_y), visit_points[k], (dx, inside_y), (dx, yc)]:
            if wps[-1] != p:
                wps.append((float(p[0]), float(p[1])))
    wps.append((W - t - 0.8, yc))
    return OfficeLayout(W, H, t, corridor, rooms, doors, _DOOR_W, visit_points, furniture, wps)


def office(resolution: float = 0.05, seed: int = 0) -> OccupancyGrid:
    """The paper's global-localization office: 20 m x 14 m, an east-west corridor (2 m wide)
    with four rooms on each side, a 0.9 m door from every room into the corridor, walls of
    0.15 m and, in every room, a different (seeded) arrangement of tables (solid desks or
    tables on four 10 cm legs), chairs (solid 0.4-0.5 m squares) and shelves against the walls.

    Args:
        resolution: cell side in metres.
        seed: layout seed (:func:`office_layout`); same seed, same map.
    """
    lay = office_layout(seed)
    occ = np.zeros(_grid_shape(lay.width, lay.height, resolution), dtype=bool)
    t = lay.wall
    _outer_walls(occ, lay.width, lay.height, t, resolution)
    cy0, cy1 = _CORRIDOR_Y
    _fill_rect(occ, (0.0, cy0 - t, lay.width, cy0), resolution)  # corridor walls
    _fill_rect(occ, (0.0, cy1, lay.width, cy1 + t), resolution)
    for x in (5.0, 10.0, 15.0):  # partitions between rooms
        _fill_rect(occ, (x - t / 2, 0.0, x + t / 2, cy0), resolution)
        _fill_rect(occ, (x - t / 2, cy1, x + t / 2, lay.height), resolution)
    for dx, dy in lay.doors:  # door gaps
        c0, c1 = _cells(dx - lay.door_width / 2, resolution), _cells(dx + lay.door_width / 2, resolution)
        r0, r1 = _cells(dy - t / 2, resolution), _cells(dy + t / 2, resolution)
        occ[r0:max(r1, r0 + 1), c0:c1] = False
    for pieces in lay.furniture:
        for p in pieces:
            p.rasterise(occ, resolution)
    return _grid(occ, resolution, f"office(seed={seed})")


def office_waypoints(seed: int = 0) -> list[tuple[float, float]]:
    """Waypoints ``(x, y)`` in metres for tracking runs on :func:`office` with the same ``seed``:
    from the corridor's west end along its centre line, into each of the 8 rooms through its
    door (corridor point, a point 0.8 m inside the door, a visit point in the room, and back the
    same way), ending at the corridor's east end. Every straight segment between consecutive
    waypoints keeps at least 0.3 m from every obstacle (furniture is placed 0.6 m away from
    them; the doors are 0.9 m wide). No two consecutive waypoints are equal."""
    return list(office_layout(seed).waypoints)


# ---------------------------------------------------------------------------- cluttered lab
def cluttered(resolution: float = 0.05, seed: int = 0, width: float = 10.0, height: float = 8.0) -> OccupancyGrid:
    """The paper's "highly cluttered" laboratory: a closed ``width x height`` room (10 m x 8 m)
    with solid shelves along the walls and densely packed tables and chairs that stand on legs:
    tables (1.0-1.6 m x 0.6-0.8 m) on four 10 cm legs (2 x 2 cells at 5 cm), chairs (0.4-0.5 m,
    any heading) on four 5 cm legs (single cells), a few of them placed at the tables. Most
    obstacles are therefore tiny, which is where ray-cast beam models struggle.

    Args:
        resolution: cell side in metres.
        seed: layout seed; same seed, same map.
        width, height: room size in metres.
    """
    rng = np.random.default_rng(seed)
    t = 0.15
    occ = np.zeros(_grid_shape(width, height, resolution), dtype=bool)
    _outer_walls(occ, width, height, t, resolution)
    box = (t, t, width - t, height - t)
    placed: list[_Piece] = []
    n_shelves = int(rng.integers(4, 7))
    for _ in range(n_shelves):
        _place(rng, lambda g, b: _shelf_against_wall(g, b, (0.3, 0.45), (1.0, 2.5)), box, placed,
               gap=0.4, margin=0.0)

    def lab_table(g: np.random.Generator, b: Rect) -> _Piece:
        p = _table(g, b, legs=True)
        p.length, p.depth = float(g.uniform(1.0, 1.6)), float(g.uniform(0.6, 0.8))
        return p

    tables: list[_Piece] = []
    for _ in range(int(rng.integers(10, 14))):
        p = _place(rng, lab_table, box, placed, gap=0.6, margin=0.5)
        if p is not None:
            tables.append(p)

    def chair_at_table(g: np.random.Generator, b: Rect) -> _Piece:
        tab = tables[int(g.integers(len(tables)))]
        side = float(g.choice([-1.0, 1.0]))
        off = tab.depth / 2 + 0.45
        c, s = math.cos(tab.heading), math.sin(tab.heading)
        along = float(g.uniform(-tab.length / 3, tab.length / 3))
        cx = tab.cx + c * along - s * side * off
        cy = tab.cy + s * along + c * side * off
        p = _chair(g, b, legs=True, rotate=True)
        p.cx, p.cy = float(cx), float(cy)
        return p

    n_chairs = int(rng.integers(26, 34))
    for i in range(n_chairs):
        make = chair_at_table if (tables and i % 3 != 2) else (lambda g, b: _chair(g, b, legs=True, rotate=True))
        _place(rng, make, box, placed, gap=0.1, margin=0.3)
    for p in placed:
        p.rasterise(occ, resolution)
    return _grid(occ, resolution, f"cluttered(seed={seed})")
