"""ROS map_server yaml + image I/O (gbptorch.maps.io)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gbptorch.maps import CellState, OccupancyGrid, load_map, save_map
from gbptorch.maps.io import read_image

GOOD_META = dict(resolution=0.1, origin=[1.0, -2.0, 0.5], negate=0, occupied_thresh=0.65, free_thresh=0.196)


def _yaml_text(meta: dict) -> str:
    lines = []
    for k, v in meta.items():
        if isinstance(v, list):
            v = "[" + ", ".join(str(x) for x in v) + "]"
        lines.append(f"{k}: {v}")
    return "\n".join(lines) + "\n"


def _write_pgm(path: Path, img: np.ndarray, maxval: int = 255, ascii_: bool = False, comment: bool = True) -> None:
    h, w = img.shape
    head = f"{'P2' if ascii_ else 'P5'}\n" + ("# a comment\n" if comment else "") + f"{w} {h}\n{maxval}\n"
    if ascii_:
        body = "\n".join(" ".join(str(int(v)) for v in row) for row in img) + "\n"
        path.write_text(head + body)
    else:
        dtype = ">u2" if maxval > 255 else "u1"
        path.write_bytes(head.encode() + img.astype(dtype).tobytes())


# a 3 x 4 image, row 0 at the top: occupied (0), free (254), unknown (205)
IMG = np.array([[0, 254, 205, 254],
                [254, 254, 254, 0],
                [205, 0, 254, 254]], dtype=np.uint8)
# expected states, row 0 at the bottom
EXPECTED = np.array([[2, 1, 0, 0],
                     [0, 0, 0, 1],
                     [1, 0, 2, 0]], dtype=np.uint8)


def _map(tmp_path: Path, meta: dict | None = None, img: np.ndarray = IMG, name: str = "m", **pgm) -> Path:
    meta = dict(GOOD_META if meta is None else meta)
    meta.setdefault("image", f"{name}.pgm")
    _write_pgm(tmp_path / f"{name}.pgm", img, **pgm)
    y = tmp_path / f"{name}.yaml"
    y.write_text(_yaml_text(meta))
    return y


# ------------------------------------------------------------------ reading
@pytest.mark.parametrize("ascii_", [False, True])
def test_load_pgm_trinary_and_flip(tmp_path, ascii_):
    grid = load_map(_map(tmp_path, ascii_=ascii_))
    assert grid.shape == (3, 4)
    np.testing.assert_array_equal(grid.states.numpy(), EXPECTED)
    assert grid.resolution == 0.1 and grid.origin == (1.0, -2.0, 0.5)
    assert grid.name == "m"


def test_load_pgm_16bit(tmp_path):
    img16 = (IMG.astype(np.int64) * 257).astype(np.uint16)  # same shades at maxval 65535
    for ascii_ in (False, True):
        grid = load_map(_map(tmp_path, img=img16, maxval=65535, ascii_=ascii_))
        np.testing.assert_array_equal(grid.states.numpy(), EXPECTED)


def test_negate(tmp_path):
    meta = dict(GOOD_META, negate=1)
    grid = load_map(_map(tmp_path, meta, img=255 - IMG))
    np.testing.assert_array_equal(grid.states.numpy(), EXPECTED)


def test_threshold_semantics(tmp_path):
    # p = (255 - v) / 255: occupied when p > 0.65 (v <= 89), free when p < 0.196 (v >= 206)
    img = np.array([[89, 90, 205, 206]], dtype=np.uint8)
    grid = load_map(_map(tmp_path, img=img))
    assert grid.states[0].tolist() == [CellState.OCCUPIED, CellState.UNKNOWN, CellState.UNKNOWN, CellState.FREE]


def test_threshold_overrides(tmp_path):
    """load_map's occupied_thresh / free_thresh replace the yaml's: at 0.5 a pixel of 127
    (p = 0.502) is occupied, 128 (p = 0.498) unknown; invalid overrides name the argument."""
    img = np.array([[89, 127, 128, 205, 206]], dtype=np.uint8)
    y = _map(tmp_path, img=img)
    grid = load_map(y, occupied_thresh=0.5)
    assert grid.states[0].tolist() == [CellState.OCCUPIED, CellState.OCCUPIED, CellState.UNKNOWN,
                                       CellState.UNKNOWN, CellState.FREE]
    grid = load_map(y, occupied_thresh=0.5, free_thresh=0.3)  # p(128) = 0.498, p(205) = 0.196
    assert grid.states[0].tolist() == [CellState.OCCUPIED, CellState.OCCUPIED, CellState.UNKNOWN,
                                       CellState.FREE, CellState.FREE]
    with pytest.raises(ValueError, match="'occupied_thresh' must be a number in"):
        load_map(y, occupied_thresh=1.5)
    with pytest.raises(ValueError, match="'free_thresh' .* must be below 'occupied_thresh'"):
        load_map(y, free_thresh=0.7)


def test_png_rgb_rgba_and_modes(tmp_path):
    from PIL import Image

    rgb = np.stack([IMG] * 3, axis=-1)
    rgb[0, 0] = (0, 30, 60)  # mean 30: occupied
    Image.fromarray(rgb).save(tmp_path / "c.png")
    (tmp_path / "c.yaml").write_text(_yaml_text(dict(GOOD_META, image="c.png")))
    np.testing.assert_array_equal(load_map(tmp_path / "c.yaml").states.numpy(), EXPECTED)

    rgba = np.concatenate([np.stack([IMG] * 3, axis=-1), np.full(IMG.shape + (1,), 255, np.uint8)], axis=-1)
    rgba[1, 1, 3] = 0  # transparent free pixel (image row 1 -> grid row 1)
    Image.fromarray(rgba).save(tmp_path / "a.png")
    (tmp_path / "a.yaml").write_text(_yaml_text(dict(GOOD_META, image="a.png")))
    np.testing.assert_array_equal(load_map(tmp_path / "a.yaml").states.numpy(), EXPECTED)  # alpha ignored
    (tmp_path / "s.yaml").write_text(_yaml_text(dict(GOOD_META, image="a.png", mode="scale")))
    scale = load_map(tmp_path / "s.yaml").states.numpy()
    exp = EXPECTED.copy()
    exp[1, 1] = CellState.UNKNOWN
    np.testing.assert_array_equal(scale, exp)

    raw = np.array([[0, 100, 50, 255]], dtype=np.uint8)  # occupancy percentages; 255 = -1
    _write_pgm(tmp_path / "r.pgm", raw)
    (tmp_path / "r.yaml").write_text(_yaml_text(dict(GOOD_META, image="r.pgm", mode="raw")))
    assert load_map(tmp_path / "r.yaml").states[0].tolist() == [0, 1, 2, 2]


def test_image_path_absolute_and_subfolder(tmp_path):
    (tmp_path / "img").mkdir()
    _write_pgm(tmp_path / "img" / "x.pgm", IMG)
    (tmp_path / "rel.yaml").write_text(_yaml_text(dict(GOOD_META, image="img/x.pgm")))
    (tmp_path / "abs.yaml").write_text(_yaml_text(dict(GOOD_META, image=str(tmp_path / "img" / "x.pgm"))))
    for y in ("rel.yaml", "abs.yaml"):
        np.testing.assert_array_equal(load_map(tmp_path / y).states.numpy(), EXPECTED)


# ------------------------------------------------------------------ round trip
@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_round_trip(tmp_path, fmt):
    g = torch.Generator().manual_seed(0)
    states = torch.randint(0, 3, (17, 23), generator=g).to(torch.uint8)
    grid = OccupancyGrid(states, 0.037, (-3.25, 12.5, 3.14), name="rt")
    y = save_map(grid, tmp_path / "out" / "rt.yaml", image_format=fmt)
    assert (tmp_path / "out" / f"rt.{fmt}").is_file()
    back = load_map(y)
    assert torch.equal(back.states, grid.states)
    assert back.resolution == grid.resolution
    assert back.origin == grid.origin
    # the image holds map_saver's values with row 0 at the top
    img, maxval, _ = read_image(tmp_path / "out" / f"rt.{fmt}")
    assert maxval == 255 and set(np.unique(img).tolist()) <= {0.0, 205.0, 254.0}
    assert (img[-1] == 0).tolist() == (states[0] == CellState.OCCUPIED).tolist()


def test_save_bad_format(tmp_path):
    grid = OccupancyGrid(torch.zeros(2, 2, dtype=torch.uint8), 0.1)
    with pytest.raises(ValueError, match="image_format"):
        save_map(grid, tmp_path / "x.yaml", image_format="jpg")


# ------------------------------------------------------------------ malformed input
def test_missing_yaml(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_map(tmp_path / "nope.yaml")


def test_missing_image(tmp_path):
    y = tmp_path / "m.yaml"
    y.write_text(_yaml_text(dict(GOOD_META, image="gone.pgm")))
    with pytest.raises(FileNotFoundError, match="gone.pgm"):
        load_map(y)


@pytest.mark.parametrize("key", ["image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"])
def test_missing_key(tmp_path, key):
    meta = dict(GOOD_META, image="m.pgm")
    del meta[key]
    _write_pgm(tmp_path / "m.pgm", IMG)
    y = tmp_path / "m.yaml"
    y.write_text(_yaml_text(meta))
    with pytest.raises(ValueError, match=rf"m\.yaml.*{key}"):
        load_map(y)


@pytest.mark.parametrize("field,value", [
    ("resolution", "abc"), ("resolution", -0.05), ("resolution", 0), ("resolution", ".nan"),
    ("origin", [1.0, 2.0]), ("origin", [1.0, 2.0, 3.0, 4.0]), ("origin", "[a, b, c]"), ("origin", 5),
    ("occupied_thresh", 1.5), ("free_thresh", -0.1), ("free_thresh", "x"),
    ("free_thresh", 0.7), ("free_thresh", 0.65),  # free_thresh >= occupied_thresh
    ("negate", 2), ("mode", "fancy"),
])
def test_bad_field(tmp_path, field, value):
    y = _map(tmp_path, dict(GOOD_META, **{field: value}))
    with pytest.raises(ValueError, match=rf"m\.yaml.*{field}"):
        load_map(y)


def test_not_a_mapping_and_invalid_yaml(tmp_path):
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="list.yaml"):
        load_map(tmp_path / "list.yaml")
    (tmp_path / "bad.yaml").write_text("image: [unclosed\n")
    with pytest.raises(ValueError, match="bad.yaml"):
        load_map(tmp_path / "bad.yaml")


def test_truncated_and_unreadable_images(tmp_path):
    y = _map(tmp_path)
    data = (tmp_path / "m.pgm").read_bytes()
    (tmp_path / "m.pgm").write_bytes(data[:-3])
    with pytest.raises(ValueError, match=r"m\.pgm.*truncated"):
        load_map(y)
    _map(tmp_path, ascii_=True)
    text = (tmp_path / "m.pgm").read_text().split()
    (tmp_path / "m.pgm").write_text(" ".join(text[:-2]))
    with pytest.raises(ValueError, match=r"m\.pgm.*truncated"):
        load_map(y)
    (tmp_path / "m.pgm").write_bytes(b"P5\n4")  # truncated header
    with pytest.raises(ValueError, match=r"m\.pgm"):
        load_map(y)
    (tmp_path / "m.pgm").write_bytes(b"GIF89a garbage")
    with pytest.raises(ValueError, match=r"m\.pgm"):
        load_map(y)
    from PIL import Image

    Image.fromarray(np.stack([IMG] * 3, axis=-1)).save(tmp_path / "t.png")
    (tmp_path / "t.png").write_bytes((tmp_path / "t.png").read_bytes()[:40])
    (tmp_path / "t.yaml").write_text(_yaml_text(dict(GOOD_META, image="t.png")))
    with pytest.raises(ValueError, match=r"t\.png"):
        load_map(tmp_path / "t.yaml")


@pytest.mark.parametrize("data,match", [
    (b"", "empty image file"),
    (b"P7\n4 3\n255\n" + bytes(12), r"not an image format.*P7"),  # wrong magic
    (b"XY\n4 3\n255\n" + bytes(12), r"not an image format.*XY"),
    (b"P5\n4 3\n255\n" + bytes(11), "truncated"),  # one byte short
    (b"P5\n4 3\n65535\n" + bytes(23), "truncated"),  # 16-bit, one byte short
    (b"P2\n4 3\n255\n" + b"0 " * 11, "truncated"),  # ASCII, one pixel short
    (b"P5\n4 3", "truncated"),  # header without maxval
    (b"P5\n4 3\n0\n" + bytes(12), "malformed.*maxval"),
    (b"P5\n4 3\n70000\n" + bytes(24), "malformed.*maxval"),
    (b"P2\n2 1\n255\n1 x\n", "malformed"),  # non-integer ASCII pixel
    (b"P2\n2 1\n10\n1 11\n", r"malformed PGM: 1 pixel value\(s\) exceed the header's maxval 10 \(largest 11"),
    (b"P5\n2 1\n10\n" + bytes([1, 11]), r"malformed PGM: .*maxval 10 \(largest 11"),  # binary: Pillow clips it
])
def test_bad_pgm_errors_name_the_file(tmp_path, data, match):
    y = _map(tmp_path)
    (tmp_path / "m.pgm").write_bytes(data)
    with pytest.raises(ValueError, match=rf"m\.pgm: .*{match}"):
        load_map(y)
    with pytest.raises(ValueError, match=rf"m\.pgm: .*{match}"):
        read_image(tmp_path / "m.pgm")


def test_pgm_maxval_is_the_headers_not_the_pixels(tmp_path):
    # 16-bit file whose pixels are all <= 255: dark, so occupied (not read as 8-bit free pixels)
    dark = np.array([[0, 200, 255]], dtype=np.uint16)
    grid = load_map(_map(tmp_path, img=dark, maxval=65535))
    assert grid.states[0].tolist() == [CellState.OCCUPIED] * 3
    img, maxval, _ = read_image(tmp_path / "m.pgm")
    assert maxval == 65535 and img[0].tolist() == [0.0, 200.0, 255.0]
    # a maxval other than 255 / 65535 is rescaled: 1000 at maxval 1000 is white, 300 (p = 0.7) occupied
    for bits16 in (False, True):
        maxval = 1000 if bits16 else 100
        row = np.array([[maxval, int(0.3 * maxval), int(0.5 * maxval), int(0.9 * maxval)]])
        grid = load_map(_map(tmp_path, img=row, maxval=maxval))
        assert grid.states[0].tolist() == [CellState.FREE, CellState.OCCUPIED, CellState.UNKNOWN, CellState.FREE]


def test_ppm_colour_and_pbm(tmp_path):
    # P6: mean of R, G, B; P4 (bitmap): 1 bits are black (occupied), 0 bits white (free)
    (tmp_path / "m.pgm").write_bytes(b"P6\n2 1\n255\n" + bytes([0, 30, 60, 254, 254, 254]))
    (tmp_path / "m.yaml").write_text(_yaml_text(dict(GOOD_META, image="m.pgm")))
    assert load_map(tmp_path / "m.yaml").states[0].tolist() == [CellState.OCCUPIED, CellState.FREE]
    (tmp_path / "m.pgm").write_bytes(b"P4\n3 1\n" + bytes([0b10100000]))
    assert load_map(tmp_path / "m.yaml").states[0].tolist() == [CellState.OCCUPIED, CellState.FREE,
                                                                CellState.OCCUPIED]


def test_saved_pgm_is_binary_p5(tmp_path):
    states = torch.tensor([[0, 1], [2, 0]], dtype=torch.uint8)  # row 0 at the bottom
    save_map(OccupancyGrid(states, 0.1), tmp_path / "s.yaml")
    data = (tmp_path / "s.pgm").read_bytes()
    assert data.startswith(b"P5") and data.endswith(bytes([205, 254, 254, 0]))  # top row first


# ------------------------------------------------------------------ the real maps
def test_willow(shared_file):
    grid = load_map(shared_file("maps", "willow-full-0.05.yaml"))
    assert grid.shape == (945, 1165)  # (H, W): 1165 x 945 pixels
    assert grid.resolution == 0.05 and grid.origin == (0.0, 0.0, 0.0)
    free = float(grid.free.float().mean())
    assert 0.3 < free < 0.7, free
    assert 0.005 < float(grid.occupied.float().mean()) < 0.05


def test_stata(shared_file):
    grid = load_map(shared_file("maps", "stata_basement.yaml"))
    assert grid.shape == (1300, 1730)
    assert grid.resolution == pytest.approx(0.0504)
    assert grid.origin == (25.9, 48.5, 3.14)
    free = float(grid.free.float().mean())
    assert 0.05 < free < 0.5, free
    # world poses sampled in free space map back into free cells through the yawed origin
    gen = torch.Generator().manual_seed(0)
    poses = grid.sample_free_poses(500, generator=gen, dtype=torch.float64)
    g = grid.world_to_grid(poses)
    row = torch.floor(g[:, 1] / grid.resolution).long()
    col = torch.floor(g[:, 0] / grid.resolution).long()
    assert bool(grid.in_bounds(row, col).all())
    assert bool(grid.free[row, col].all())
    assert bool((grid.state_at(poses[:, :2]) == CellState.FREE).all())
    # the yaw of ~pi puts the map to the lower left of the origin in the world
    xmin, xmax, ymin, ymax = grid.world_bounds()
    assert xmax == pytest.approx(25.9, abs=0.2) and ymax == pytest.approx(48.5, abs=0.2)


def test_stata_against_reference_occupancy(shared_file, tmp_path):
    ref = np.load(shared_file("maps", "raycast_reference_queries.npz"))["occupied"]  # image rows, pixel < 128
    grid = load_map(shared_file("maps", "stata_basement.yaml"))
    ours = grid.occupied.numpy()[::-1]  # back to image row order
    assert ours.shape == ref.shape
    # with the file's occupied_thresh 0.65 (pixel <= 89) our occupied cells are a subset of the
    # reference's (pixel < 128), and the rest of the reference's are unknown, never free
    assert not (ours & ~ref).any()
    assert not (ref & grid.free.numpy()[::-1]).any()
    # a threshold of 0.5 (pixel <= 127) reproduces the reference exactly
    y = tmp_path / "stata_05.yaml"
    img = shared_file("maps", "stata_basement.png")
    y.write_text(_yaml_text(dict(image=str(img), resolution=0.0504, origin=[25.9, 48.5, 3.14], negate=0,
                                 occupied_thresh=0.5, free_thresh=0.196)))
    np.testing.assert_array_equal(load_map(y).occupied.numpy()[::-1], ref)


@pytest.mark.parametrize("name, yaml_name", [("willow", "willow-full-0.05.yaml"), ("stata", "stata_basement.yaml")])
def test_map_configs_load_the_shared_maps(shared_file, hydra_conf, monkeypatch, name, yaml_name):
    """``map=willow`` / ``map=stata`` instantiate (through Hydra) the shared map files with the
    0.5 occupancy threshold: no pixel darker than 128 is left UNKNOWN; ``occupied_thresh=null``
    gives the yaml's 0.65, which leaves some of them UNKNOWN."""
    from hydra import compose
    from hydra.core.hydra_config import HydraConfig
    from hydra.utils import instantiate
    from PIL import Image

    path = shared_file("maps", yaml_name)
    monkeypatch.setenv("GBPTORCH_DATASETS", str(path.parent.parent))

    def compose_map(*overrides):
        cfg = compose("config", overrides=[f"map={name}", *overrides], return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)  # the map path's fallback names hydra:runtime.cwd
        return instantiate(cfg.map)

    grid = compose_map()
    img = np.asarray(Image.open(path.parent / load_yaml_image(path)).convert("L"))[::-1]
    dark = torch.from_numpy((img < 128).copy())
    assert grid.shape == tuple(img.shape)
    assert bool(grid.occupied[dark].all())
    legacy = compose_map("map.occupied_thresh=null")
    assert int((legacy.unknown & dark).sum()) > 0


def load_yaml_image(path: Path) -> str:
    import yaml

    return yaml.safe_load(path.read_text())["image"]
