"""ROS map_server map files: a yaml description plus a PGM/PNG image.

Convention:
    The yaml holds ``image`` (a path relative to the yaml's folder, or absolute),
    ``resolution`` (m per cell, > 0), ``origin`` ``[x, y, yaw]`` (the world pose of the
    lower-left corner of the lower-left pixel), ``negate`` (0/1), ``occupied_thresh`` and
    ``free_thresh`` (in ``[0, 1]``, ``free_thresh < occupied_thresh``) and an optional ``mode``
    (``trinary``, the default, ``scale`` or ``raw``). A pixel of value ``v`` (``0 .. maxval``;
    RGB(A) images: the mean of the colour channels, alpha excluded) has the occupancy
    probability ``p = (maxval - v) / maxval`` (``v / maxval`` when ``negate``), so black is
    occupied: ``p > occupied_thresh`` -> OCCUPIED, ``p < free_thresh`` -> FREE, else UNKNOWN.
    With the usual thresholds 0.65 / 0.196 an 8-bit pixel is occupied for ``v <= 89`` and free
    for ``v >= 206``; the map_saver values 0 / 254 / 205 read as occupied / free / unknown.

    ``scale`` mode gives the same three states (our grid has no intermediate values), except
    that a pixel whose alpha is below full opacity is UNKNOWN (as nav2's map_io). ``raw`` mode reads the pixel as
    an occupancy percentage (``p = v / 100``, ``negate`` ignored, as in map_server), values above
    100 (e.g. 255 = ``-1``) are UNKNOWN.

    Image row 0 is the *top* of the map; :class:`~gbptorch.maps.grid.OccupancyGrid` stores row 0
    at the bottom, so rows are flipped on load and on save.

Example:
    >>> grid = load_map("../shared/datasets/maps/willow-full-0.05.yaml")  # doctest: +SKIP
    >>> grid.shape, grid.resolution                                       # doctest: +SKIP
    ((945, 1165), 0.05)
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from gbptorch.maps.grid import CellState, OccupancyGrid

__all__ = ["load_map", "save_map", "read_image", "MODES"]

PathLike = Union[str, "os.PathLike[str]"]
MODES = ("trinary", "scale", "raw")

# map_saver's pixel values
_FREE_PIXEL = 254
_OCCUPIED_PIXEL = 0
_UNKNOWN_PIXEL = 205


# ---------------------------------------------------------------------------- images
# Pillow modes read as they are; any other mode is converted to RGBA first
_DIRECT_MODES = ("L", "LA", "RGB", "RGBA", "I;16", "I;16B", "I;16L", "I", "F")


def _image_error(path: Path, exc: Exception) -> str:
    """What was wrong with an image Pillow could not read, in words."""
    if path.stat().st_size == 0:
        return "empty image file"
    if isinstance(exc, UnidentifiedImageError):
        with open(path, "rb") as fh:
            magic = fh.read(2)
        return f"not an image format Pillow reads (starts with {magic!r})"
    msg = str(exc)
    if any(k in msg for k in ("truncated", "not enough image data", "EOF")):
        return f"truncated image ({msg})"
    return f"malformed image ({msg})"


_NETPBM_CHANNELS = {b"P2": 1, b"P5": 1, b"P3": 3, b"P6": 3}


def _netpbm_header(data: bytes) -> tuple[int, int, int, int] | None:
    """``(width, height, maxval, raster offset)`` of a netpbm (P2/P3/P5/P6) file's bytes, or
    ``None`` when the header does not parse (Pillow then says what is wrong)."""
    pos, fields = 2, []
    while len(fields) < 3:
        while pos < len(data) and (data[pos:pos + 1].isspace() or data[pos:pos + 1] == b"#"):
            if data[pos:pos + 1] == b"#":
                end = data.find(b"\n", pos)
                pos = len(data) if end < 0 else end
            pos += 1
        start = pos
        while pos < len(data) and data[pos:pos + 1].isdigit():
            pos += 1
        if pos == start:
            return None
        fields.append(int(data[start:pos]))
    if pos >= len(data) or not data[pos:pos + 1].isspace():
        return None
    return fields[0], fields[1], fields[2], pos + 1  # one whitespace byte ends the header


def _check_netpbm_maxval(path: Path) -> None:
    """``ValueError`` naming the file and the values when a PGM / PPM (P2, P3, P5, P6) holds
    pixel values above its header's maxval (Pillow clips them to white silently in P5 files).
    Files whose header or raster does not parse are left to Pillow's checks."""
    with open(path, "rb") as fh:
        magic = fh.read(2)
    channels = _NETPBM_CHANNELS.get(magic)
    if channels is None:
        return
    data = path.read_bytes()
    head = _netpbm_header(data)
    if head is None:
        return
    w, h, maxval, offset = head
    if not 0 < maxval < 65536 or w * h == 0:
        return
    count = w * h * channels
    if magic in (b"P5", b"P6"):
        dtype = np.dtype("u1") if maxval < 256 else np.dtype(">u2")
        raster = data[offset:offset + count * dtype.itemsize]
        if len(raster) < count * dtype.itemsize:
            return  # truncated
        values = np.frombuffer(raster, dtype=dtype).astype(np.int64)
    else:
        tokens = re.sub(rb"#[^\n]*", b" ", data[offset:]).split()[:count]
        if len(tokens) < count or not all(t.isdigit() for t in tokens):
            return  # truncated or malformed
        values = np.array([int(t) for t in tokens], dtype=np.int64)
    over = values > maxval
    if over.any():
        first = int(np.flatnonzero(over)[0]) // channels
        kind = "PGM" if channels == 1 else "PPM"
        raise ValueError(f"{path}: malformed {kind}: {int(over.sum())} pixel value(s) exceed the header's maxval "
                         f"{maxval} (largest {int(values.max())}; the first at image row {first // w} from the top, "
                         f"column {first % w}); the values must lie in 0 .. maxval")


def read_image(path: PathLike) -> tuple[np.ndarray, int, np.ndarray | None]:
    """Read a map image (any format Pillow reads: PGM/PPM/PBM, PNG, ...) -> ``(grey (H, W)
    float64, maxval, alpha (H, W) float64 in [0, 1] or None)``; row 0 is the top of the image;
    colour images are averaged over R, G, B.

    Pillow rescales a netpbm file's pixels to the full range of its mode (as map_server's
    SDL_image does), so an 8-bit PGM reads with ``maxval`` 255 and a 16-bit one (``maxval``
    above 255 in the header) with ``maxval`` 65535, whatever maxval the header names.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: an empty, truncated, malformed or unrecognised image (the message names it),
            or a PGM / PPM whose pixel values exceed its header's maxval (naming the values).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"map image not found: {path}")
    _check_netpbm_maxval(path)
    alpha = None
    try:
        with Image.open(path) as img:
            img.load()
            fmt, mode = img.format, img.mode
            if mode == "P":
                img = img.convert("RGBA" if "transparency" in img.info else "RGB")
                mode = img.mode
            elif mode == "1":
                img = img.convert("L")
                mode = "L"
            elif mode not in _DIRECT_MODES:
                img = img.convert("RGBA")
                mode = "RGBA"
            arr = np.array(img)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"{path}: {_image_error(path, exc)}") from exc
    if mode.startswith("I;16") or (mode == "I" and fmt == "PPM"):
        maxval = 65535  # a 16-bit PGM comes as mode I, rescaled to 0 .. 65535
    elif mode in ("I", "F"):
        maxval = 65535 if float(arr.max(initial=0)) > 255 else 255
    else:
        maxval = 255
    if arr.ndim == 3 and mode in ("LA", "RGBA"):
        alpha = arr[..., -1].astype(np.float64) / 255.0
        arr = arr[..., :-1]
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 3:
        arr = arr.mean(axis=-1)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{path}: expected a non-empty 2-D image, got shape {arr.shape}")
    return arr, int(maxval), alpha


# ---------------------------------------------------------------------------- yaml
def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def _field(meta: dict, key: str, yaml_path: Path) -> Any:
    if key not in meta or meta[key] is None:
        raise ValueError(f"{yaml_path}: missing required field {key!r}")
    return meta[key]


def _thresholds(values: dict, where: str) -> dict:
    """``occupied_thresh`` / ``free_thresh`` checked: numbers in [0, 1], free below occupied
    (``ValueError`` starting with ``where`` and naming the key otherwise)."""
    out = {}
    for key in ("occupied_thresh", "free_thresh"):
        v = values[key]
        if not _is_number(v) or not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"{where}{key!r} must be a number in [0, 1], got {v!r}")
        out[key] = float(v)
    if out["free_thresh"] >= out["occupied_thresh"]:
        raise ValueError(f"{where}'free_thresh' ({out['free_thresh']}) must be below "
                         f"'occupied_thresh' ({out['occupied_thresh']})")
    return out


def _parse_yaml(yaml_path: Path) -> dict:
    import yaml

    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{yaml_path}: invalid yaml ({exc})") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{yaml_path}: expected a yaml mapping of map fields, got {type(meta).__name__}")

    image = _field(meta, "image", yaml_path)
    if not isinstance(image, str) or not image.strip():
        raise ValueError(f"{yaml_path}: field 'image' must be a file name, got {image!r}")

    res = _field(meta, "resolution", yaml_path)
    if not _is_number(res) or float(res) <= 0:
        raise ValueError(f"{yaml_path}: field 'resolution' must be a positive number, got {res!r}")

    origin = _field(meta, "origin", yaml_path)
    if not isinstance(origin, (list, tuple)) or len(origin) != 3 or not all(_is_number(v) for v in origin):
        raise ValueError(f"{yaml_path}: field 'origin' must be three numbers [x, y, yaw], got {origin!r}")

    negate = _field(meta, "negate", yaml_path)
    if isinstance(negate, bool):
        negate = int(negate)
    if not _is_number(negate) or float(negate) not in (0.0, 1.0):
        raise ValueError(f"{yaml_path}: field 'negate' must be 0 or 1, got {negate!r}")

    thresh = _thresholds({k: _field(meta, k, yaml_path) for k in ("occupied_thresh", "free_thresh")},
                         f"{yaml_path}: field ")

    mode = meta.get("mode", "trinary")
    if mode is None:
        mode = "trinary"
    if not isinstance(mode, str) or mode.lower() not in MODES:
        raise ValueError(f"{yaml_path}: field 'mode' must be one of {MODES}, got {mode!r}")

    return {
        "image": image.strip(),
        "resolution": float(res),
        "origin": [float(v) for v in origin],
        "negate": bool(int(negate)),
        "occupied_thresh": thresh["occupied_thresh"],
        "free_thresh": thresh["free_thresh"],
        "mode": mode.lower(),
    }


def _states_from_pixels(grey: np.ndarray, maxval: int, alpha: np.ndarray | None, meta: dict) -> np.ndarray:
    occ_t, free_t = meta["occupied_thresh"], meta["free_thresh"]
    if meta["mode"] == "raw":
        # map_server raw: the (negate-free) pixel value is the occupancy percentage
        v = np.rint(grey * (255.0 / maxval)) if maxval != 255 else grey
        p = v / 100.0
        states = np.full(grey.shape, int(CellState.UNKNOWN), dtype=np.uint8)
        ok = v <= 100
        states[ok & (p > occ_t)] = int(CellState.OCCUPIED)
        states[ok & (p < free_t)] = int(CellState.FREE)
        return states
    p = grey / maxval if meta["negate"] else (maxval - grey) / maxval
    states = np.full(grey.shape, int(CellState.UNKNOWN), dtype=np.uint8)
    states[p > occ_t] = int(CellState.OCCUPIED)
    states[p < free_t] = int(CellState.FREE)
    if meta["mode"] == "scale" and alpha is not None:
        states[alpha < 1.0] = int(CellState.UNKNOWN)  # as nav2's map_io: transparent is unknown
    return states


def load_map(yaml_path: PathLike, name: str | None = None, occupied_thresh: float | None = None,
             free_thresh: float | None = None) -> OccupancyGrid:
    """Load a ROS map_server map (yaml + PGM/PNG image) as an :class:`OccupancyGrid`.

    Args:
        yaml_path: the map's yaml file.
        name: the grid's name (default: the yaml file's stem).
        occupied_thresh, free_thresh: override the yaml's thresholds (``None``: the yaml's, as
            map_server). Greyscale SLAM maps such as Willow's hold occupancy probabilities
            between the thresholds (anti-aliased walls): with the yaml's 0.65 those cells are
            UNKNOWN, which stop rays only with ``unknown_is_occupied`` (the default of the
            sensor configs, as AMCL; docs/real_data.md "Map semantics").

    Returns:
        The grid, ``states (H, W)`` with row 0 at the bottom (the image flipped).

    Raises:
        FileNotFoundError: the yaml or the image file does not exist (the message names it).
        ValueError: a missing or invalid yaml field (named), or an unreadable/truncated image.
    """
    yaml_path = Path(yaml_path)
    if not yaml_path.is_file():
        raise FileNotFoundError(f"map yaml not found: {yaml_path}")
    meta = _parse_yaml(yaml_path)
    overrides = {k: v for k, v in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh))
                 if v is not None}
    if overrides:
        meta.update(_thresholds({**{k: meta[k] for k in ("occupied_thresh", "free_thresh")}, **overrides},
                                f"load_map({yaml_path}): "))
    image_path = Path(os.path.expanduser(meta["image"]))
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    if not image_path.is_file():
        raise FileNotFoundError(f"map image not found: {image_path} (field 'image' of {yaml_path})")
    grey, maxval, alpha = read_image(image_path)
    states = _states_from_pixels(grey, maxval, alpha, meta)
    states = states[::-1].copy()  # image row 0 is the top; ours is the bottom
    return OccupancyGrid(torch.from_numpy(states), meta["resolution"], meta["origin"],
                         name=name if name is not None else yaml_path.stem)


def _fmt(v: float) -> str:
    return repr(float(v))


def save_map(grid: OccupancyGrid, yaml_path: PathLike, image_format: str = "pgm") -> Path:
    """Write ``grid`` as a map_server map: ``yaml_path`` plus an image next to it with the same
    stem (``.pgm`` binary P5 or ``.png``). Pixels use map_saver's values (free 254, occupied 0,
    unknown 205) and the yaml the thresholds 0.65 / 0.196, so :func:`load_map` restores the
    states, resolution and origin exactly.

    Returns:
        The yaml path.
    """
    fmt = image_format.lower().lstrip(".")
    if fmt not in ("pgm", "png"):
        raise ValueError(f"image_format must be 'pgm' or 'png', got {image_format!r}")
    yaml_path = Path(yaml_path)
    yaml_path.parent.mkdir(parents=True, exist_ok=True)
    image_path = yaml_path.with_suffix("." + fmt)
    states = grid.states.cpu().numpy()
    img = np.full(states.shape, _UNKNOWN_PIXEL, dtype=np.uint8)
    img[states == int(CellState.FREE)] = _FREE_PIXEL
    img[states == int(CellState.OCCUPIED)] = _OCCUPIED_PIXEL
    img = img[::-1].copy()  # row 0 at the top in the file
    Image.fromarray(img).save(image_path, format="PPM" if fmt == "pgm" else "PNG")
    x, y, yaw = grid.origin
    yaml_path.write_text(
        f"image: {image_path.name}\n"
        f"resolution: {_fmt(grid.resolution)}\n"
        f"origin: [{_fmt(x)}, {_fmt(y)}, {_fmt(yaw)}]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
        "mode: trinary\n"
    )
    return yaml_path
