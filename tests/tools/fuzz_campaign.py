"""A reproducible fuzz campaign: bad and unusual inputs at gbptorch's public entry points and at
``train_eval.py``, as a new user would try them. A test harness run as a script (not collected by
pytest: ``tests/tools/conftest.py``); ``tests/test_fuzz_*.py`` hold the regression tests of the
defects it found.

Every case is built from fixed seeds (no wall-clock or machine dependence) and classified by an
oracle written for its family:

``fine``
    no error, and a checked property holds: finite values of the right shape, weights that sum
    to 1 within 1e-6, a normalised density, the same result as the clean input after REP-117
    cleaning, the states a map_server reference computes from the pixels, an exact round trip...
``clear error``
    ``ValueError`` / ``TypeError`` / ``KeyError`` / an ``OSError`` such as ``FileNotFoundError``
    / an exception class of gbptorch (or Hydra's override error for config keys), whose message
    names the offending argument, field, key or file (checked: the message contains the name);
``silent wrong``
    no error, but the property fails;
``NaN output``
    no error, but NaN / Inf where a finite result is required;
``crash``
    any other exception, or an expected-error exception whose message does not name the problem
    (also: a case over its time limit).

Families: ``maps`` (map_server yaml fields, images, thresholds, modes, the grid constructor),
``scans`` (REP-117 values, lengths, range limits, edits after construction, region
likelihoods, landmark observations), ``poses`` (array types, dtypes, NaN / Inf, off the map,
shapes, gradients, at every model and caster), ``models`` (every constructor hyper-parameter
and setter at 0 / negative / NaN / Inf / huge / tiny / wrong type), ``filters`` (odometry,
initial means and covariances, injected log-likelihoods via a stub model, particle counts,
histogram motions, KLD and motion settings, Kalman filters), ``gbp_io`` (GBPModel.save / load of
damaged files), ``carmen`` (logs written to a temporary folder), ``rosbag`` (missing and damaged
bags), ``train_eval`` (Hydra overrides, run in-process through ``compose`` +
``train_eval.run_experiment``; a handful through a subprocess).

    .venv/bin/python tests/tools/fuzz_campaign.py                    # all 1637 cases, ~75-90 s on 1 thread
    .venv/bin/python tests/tools/fuzz_campaign.py --quick            # every 5th case
    .venv/bin/python tests/tools/fuzz_campaign.py --families maps,scans
    .venv/bin/python tests/tools/fuzz_campaign.py --case models/beam/max_bin_huge   # one case + traceback

Results and the remaining defects, each with a reproduction: docs/fuzz.md. Prints a table per
family and in total, lists every case that is neither fine nor a clear error, and writes every
case (id, family, description, outcome, exception type, first line of its message) to
``benchmarks/results/fuzz_campaign.json`` (the results folder of the repository's scripts,
ignored by git).
"""

from __future__ import annotations

import argparse
import gzip
import importlib.util
import io
import json
import logging
import math
import os
import pickle
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("TQDM_DISABLE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]  # the repository (tests/tools/ -> ..)
sys.path.insert(0, str(ROOT))

from benchmarks.common import RESULTS_DIR, markdown_table, set_threads, write_results  # noqa: E402

FINE, CLEAR, SILENT, NAN, CRASH = "fine", "clear error", "silent wrong", "NaN output", "crash"
OUTCOMES = (FINE, CLEAR, SILENT, NAN, CRASH)
FAMILIES = ("maps", "scans", "poses", "models", "filters", "gbp_io", "carmen", "rosbag", "train_eval")
CASE_TIMEOUT_S = 120
SEED = 20240917


# ================================================================================ the harness
class Wrong(Exception):
    """Raised by an oracle: the call returned, but the checked property fails (silent wrong)."""


class NonFinite(Exception):
    """Raised by an oracle: the call returned NaN / Inf where a finite result is required."""


class CaseTimeout(Exception):
    pass


class HarnessError(Exception):
    pass


def need(cond: bool, why: str) -> None:
    """The oracle's assertion: ``cond`` or a silent wrong result."""
    if not bool(cond):
        raise Wrong(why)


def finite(t, what: str = "result", allow_neginf: bool = False) -> None:
    """NaN output unless every entry of ``t`` is finite (``allow_neginf``: or ``-inf``, a log
    density of a model without a floor term whose true value is below float's range)."""
    t = torch.as_tensor(t)
    if t.is_floating_point() or t.is_complex():
        ok = torch.isfinite(t) | (torch.isneginf(t) if allow_neginf else torch.zeros_like(t, dtype=torch.bool))
        if not bool(ok.all()):
            n = int((~ok).sum())
            raise NonFinite(f"{what}: {n} of {t.numel()} entries are NaN/{'+' if allow_neginf else ''}Inf")


def close(a, b, what: str, rtol: float = 1e-5, atol: float = 1e-5) -> None:
    a = torch.as_tensor(a).detach().double().cpu()
    b = torch.as_tensor(b).detach().double().cpu()
    need(a.shape == b.shape, f"{what}: shape {tuple(a.shape)} != {tuple(b.shape)}")
    finite(a, what)
    err = (a - b).abs()
    tol = atol + rtol * b.abs()
    need(bool((err <= tol).all()), f"{what}: differs by up to {float(err.max()):.3g}")


@dataclass
class Case:
    family: str
    id: str
    description: str
    run: Callable[[], Any]                      # the action; returns what the oracle checks
    check: Callable[[Any], None]                # the oracle: raises Wrong / NonFinite, else fine
    names: Sequence[str]                        # a clear error message names one of these ...
    errors: tuple = ()                          # further exception types accepted as clear errors
    all_names: bool = False                     # ... or all of them


def _is_gbptorch_error(exc: BaseException) -> bool:
    return any(c.__module__.startswith("gbptorch") for c in type(exc).__mro__ if c is not object)


CLEAR_TYPES = (ValueError, TypeError, KeyError, OSError)


def _message(exc: BaseException) -> str:
    """The exception's message with the campaign's temporary folder written ``<tmp>`` (so a
    name is never found in a random folder name)."""
    text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    return text.replace(str(TMP_ROOT), "<tmp>").strip()


def _first_line(exc: BaseException) -> str:
    return (_message(exc).splitlines() or [""])[0][:300]


def _alarm(signum, frame):  # pragma: no cover - only on a hang
    raise CaseTimeout(f"over {CASE_TIMEOUT_S} s")


def run_case(case: Case) -> dict:
    rec = {"id": case.id, "family": case.family, "description": case.description}
    t0 = time.perf_counter()
    exc_out: Optional[BaseException] = None
    detail = ""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(CASE_TIMEOUT_S)
        try:
            value = case.run()
            try:
                case.check(value)
                outcome = FINE
            except Wrong as w:
                outcome, detail = SILENT, str(w)
            except NonFinite as n:
                outcome, detail = NAN, str(n)
            except CaseTimeout:
                raise
            except Exception as e:  # the oracle itself failed: a bug of this script
                outcome, detail = "harness error", f"{type(e).__name__}: {e}"
                rec["traceback"] = traceback.format_exc()[-2000:]
        except CaseTimeout as e:
            outcome, exc_out = CRASH, e
        except Exception as e:  # noqa: BLE001 - classified below
            exc_out = e
            msg = _message(e).lower()
            typed = isinstance(e, CLEAR_TYPES + tuple(case.errors)) or _is_gbptorch_error(e)
            found = [n.lower() in msg for n in case.names]
            named = all(found) if case.all_names else any(found)
            outcome = CLEAR if (typed and named) else CRASH
            if outcome == CRASH:
                detail = ("unexpected exception type" if not typed else
                          f"message names {'not all' if case.all_names else 'none'} of {list(case.names)}")
                rec["traceback"] = "".join(traceback.format_exception(type(e), e, e.__traceback__))[-2500:]
        finally:
            signal.alarm(0)
    rec["outcome"] = outcome
    rec["exception"] = type(exc_out).__name__ if exc_out is not None else None
    rec["message"] = _first_line(exc_out) if exc_out is not None else None
    if detail:
        rec["detail"] = detail[:400]
    if caught:
        rec["warnings"] = sorted({f"{w.category.__name__}: {str(w.message).splitlines()[0][:160]}" for w in caught})[:3]
    rec["seconds"] = round(time.perf_counter() - t0, 4)
    return rec


# ------------------------------------------------------------------------------ oracle helpers
def should_raise(why: str) -> Callable[[Any], None]:
    """The oracle of an input with no meaningful result: returning at all is a silent wrong
    result (``why`` says what the call accepted)."""
    def check(_value):
        raise Wrong(f"accepted: {why}")
    return check


def finite_shape(shape) -> Callable[[Any], None]:
    def check(value):
        t = torch.as_tensor(value)
        need(tuple(t.shape) == tuple(shape), f"shape {tuple(t.shape)}, expected {tuple(shape)}")
        finite(t)
    return check


TMP_ROOT = Path(tempfile.gettempdir()) / f"gbptorch-fuzz-{os.getpid()}"
_TMP: list[Path] = []


def _tmpdir() -> Path:
    """A fresh folder under ``TMP_ROOT`` (numbered: no letters that could match a name)."""
    d = TMP_ROOT / f"d{len(_TMP):04d}"
    d.mkdir(parents=True, exist_ok=False)
    _TMP.append(d)
    return d


# ================================================================================ shared fixtures
MAX_RANGE = 5.0
RANGE_MIN = 0.02
B = 21
_CACHE: dict = {}


def cached(key: str, build: Callable[[], Any]):
    if key not in _CACHE:
        _CACHE[key] = build()
    return _CACHE[key]


def grid():
    from gbptorch.testing import small_test_grid
    return cached("grid", small_test_grid)


def caster(name: str = "marching"):
    from gbptorch.raycast import make_caster
    kw = {"theta_bins": 72} if name == "lut" else {}
    return cached(f"caster_{name}", lambda: make_caster(name, grid(), MAX_RANGE, **kw))


def poses3() -> torch.Tensor:
    return torch.tensor([[1.1, 1.0, 0.4], [1.3, 0.9, 0.2], [0.8, 1.4, -2.5]])


def angles() -> torch.Tensor:
    from gbptorch.scans import beam_angles
    return beam_angles(B, 1.5 * math.pi)


def clean_scan():
    """A 21-beam scan simulated at ``poses3()[0]`` (range_min 0.02, range_max 5)."""
    def build():
        from gbptorch.scans import LaserScan, beam_angles
        from gbptorch.testing import BruteForceCaster, simulate_scan
        s = simulate_scan(BruteForceCaster(grid(), MAX_RANGE), poses3()[0].double(),
                          beam_angles(B, 1.5 * math.pi, torch.float64), 0.02, torch.Generator().manual_seed(0),
                          RANGE_MIN).to(dtype=torch.float32)
        r = s.ranges.clone()
        r[~torch.isfinite(r)] = MAX_RANGE  # a scan without special values: the clean input
        return LaserScan(r, s.angles, RANGE_MIN, MAX_RANGE)
    sc = cached("scan", build)
    from gbptorch.scans import LaserScan
    return LaserScan(sc.ranges.clone(), sc.angles.clone(), sc.range_min, sc.range_max)


LANDMARKS = torch.tensor([[0.0, 0.0, 1.0], [3.0, 0.5, 2.0], [1.5, 2.5, 3.0], [-1.0, 2.0, 4.0]])


def landmark_obs():
    from gbptorch.geometry import wrap_angle
    from gbptorch.models import LandmarkObservation
    pose = poses3()[0].double()
    dx, dy = LANDMARKS[:, 0].double() - pose[0], LANDMARKS[:, 1].double() - pose[1]
    phi = wrap_angle(torch.atan2(dy, dx) - pose[2])
    return LandmarkObservation(torch.hypot(dx, dy).float(), phi.float(), torch.arange(4), LANDMARKS[:, 2].clone())


SCAN_MODELS = ("uniform", "beam", "likelihood_field", "gbp")
MODELS = SCAN_MODELS + ("landmark",)


def make_model(name: str, **kw):
    from gbptorch.models import BeamModel, GBPModel, LandmarkModel, LikelihoodFieldModel, UniformModel
    if name == "uniform":
        return UniformModel(**kw)
    if name == "beam":
        return BeamModel(caster(), **{"sigma_hit": 0.05, "lambda_short": 0.5, **kw})
    if name == "likelihood_field":
        return LikelihoodFieldModel(grid(), **{"sigma_hit": 0.1, "max_dist": 1.0, **kw})
    if name == "landmark":
        return LandmarkModel(kw.pop("landmarks", LANDMARKS), **{"sigma_r": 0.05, "sigma_phi": 0.02, "sigma_s": 0.05,
                                                                **kw})
    if name == "gbp":
        return GBPModel(kw.pop("caster", caster()), **{"samples": 8, **kw})
    raise KeyError(name)


def model(name: str):
    return cached(f"model_{name}", lambda: make_model(name))


def observation(name: str):
    return landmark_obs() if name == "landmark" else clean_scan()


def ll(m, obs, poses):
    with torch.no_grad():
        return m.log_likelihood(obs, poses)


# ================================================================================ family: maps
def _write_pgm(path: Path, pixels: np.ndarray, maxval: int = 255) -> None:
    h, w = pixels.shape
    if maxval < 256:
        data = pixels.astype(np.uint8).tobytes()
    else:
        data = pixels.astype(">u2").tobytes()
    path.write_bytes(f"P5\n{w} {h}\n{maxval}\n".encode() + data)


def _yaml_text(fields: dict) -> str:
    lines = []
    for k, v in fields.items():
        lines.append(f"{k}: {v}")
    return "\n".join(lines) + "\n"


BASE_YAML = {"image": "map.pgm", "resolution": "0.05", "origin": "[-0.5, -0.3, 0.0]", "negate": "0",
             "occupied_thresh": "0.65", "free_thresh": "0.196", "mode": "trinary"}


def _pixels() -> np.ndarray:
    """A 12 x 16 test image (row 0 at the top) with every kind of pixel: map_saver's 0 / 205 /
    254, greys on both sides of each threshold, and 255."""
    rng = np.random.default_rng(SEED)
    vals = np.array([0, 10, 89, 90, 120, 150, 204, 205, 206, 230, 254, 255])
    img = rng.choice(vals, size=(12, 16))
    img[0, :] = 0
    img[:, 0] = 254
    return img.astype(np.int64)


def ref_states(grey: np.ndarray, maxval: int, meta: dict, alpha: Optional[np.ndarray] = None) -> np.ndarray:
    """map_server's rule, written independently: p = (maxval - v) / maxval (v / maxval when
    negated); raw mode: v is the percentage; row 0 of the result is the bottom."""
    occ, free = float(meta.get("occupied_thresh", 0.65)), float(meta.get("free_thresh", 0.196))
    mode = str(meta.get("mode", "trinary")).lower()
    states = np.full(grey.shape, 2, dtype=np.uint8)
    if mode == "raw":
        v = np.rint(grey * 255.0 / maxval) if maxval != 255 else grey
        okv = v <= 100
        states[okv & (v / 100.0 > occ)] = 1
        states[okv & (v / 100.0 < free)] = 0
    else:
        neg = int(meta.get("negate", 0)) == 1
        p = grey / maxval if neg else (maxval - grey) / maxval
        states[p > occ] = 1
        states[p < free] = 0
        if mode == "scale" and alpha is not None:
            states[alpha < 1.0] = 2
    return states[::-1].copy()


def _map_dir(fields: Optional[dict] = None, pixels: Optional[np.ndarray] = None, maxval: int = 255,
             raw_yaml: Optional[str] = None, image_bytes: Optional[bytes] = None, image_name: str = "map.pgm"):
    d = _tmpdir()
    meta = dict(BASE_YAML)
    meta["image"] = image_name
    if fields:
        for k, v in fields.items():
            if v is _DROP:
                meta.pop(k, None)
            else:
                meta[k] = v
    (d / "map.yaml").write_text(raw_yaml if raw_yaml is not None else _yaml_text(meta))
    if image_bytes is not None:
        (d / image_name).write_bytes(image_bytes)
    else:
        _write_pgm(d / image_name, _pixels() if pixels is None else pixels, maxval)
    return d / "map.yaml"


_DROP = object()


def _load_check(expect_states: Optional[np.ndarray] = None, resolution: Optional[float] = None,
                origin: Optional[Sequence[float]] = None):
    def check(g):
        from gbptorch.maps import OccupancyGrid
        need(isinstance(g, OccupancyGrid), f"returned {type(g).__name__}")
        if expect_states is not None:
            got = g.states.numpy()
            need(got.shape == expect_states.shape, f"shape {got.shape} != {expect_states.shape}")
            bad = int((got != expect_states).sum())
            need(bad == 0, f"{bad} of {got.size} cells differ from the map_server reference")
        if resolution is not None:
            need(abs(g.resolution - resolution) <= 1e-12 * resolution, f"resolution {g.resolution}")
        if origin is not None:
            need(all(abs(a - b) < 1e-12 for a, b in zip(g.origin, origin)), f"origin {g.origin}")
        finite(torch.tensor(g.size_m), "size_m")
    return check


def maps_cases() -> list[Case]:
    from gbptorch.maps import OccupancyGrid, load_map, save_map
    cases: list[Case] = []
    px = _pixels()
    ref = ref_states(px, 255, BASE_YAML)

    def add(cid, desc, run, check, names):
        cases.append(Case("maps", f"maps/{cid}", desc, run, check, names))

    # --- the clean map and map_saver's round trip (controls)
    add("clean", "valid yaml + 8-bit PGM: states equal the map_server reference",
        lambda: load_map(_map_dir()), _load_check(ref, 0.05, (-0.5, -0.3, 0.0)), ["map.yaml"])

    def roundtrip(fmt):
        def run():
            d = _tmpdir()
            g = grid()
            y = save_map(g, d / "deep" / "er" / "m.yaml", image_format=fmt)
            return g, load_map(y)

        def check(v):
            a, b = v
            need(torch.equal(a.states, b.states), "states changed in the round trip")
            need(a.resolution == b.resolution and tuple(a.origin) == tuple(b.origin), "geometry changed")
        return run, check
    for fmt in ("pgm", "png", "PNG", ".pgm"):
        r, c = roundtrip(fmt)
        add(f"save_load_{fmt.replace('.', 'dot_')}", f"save_map(image_format={fmt!r}) into a new folder, load_map back", r, c,
            ["image_format"])
    for fmt in ("jpg", "", "tiff"):
        add(f"save_format_{fmt or 'empty'}", f"save_map(image_format={fmt!r})",
            lambda fmt=fmt: save_map(grid(), _tmpdir() / "m.yaml", image_format=fmt),
            should_raise(f"image_format {fmt!r}"), ["image_format"])

    # --- the yaml file itself
    add("yaml_missing", "load_map of a yaml path that does not exist",
        lambda: load_map(_tmpdir() / "nope.yaml"), should_raise("missing yaml"), ["nope.yaml"])
    add("yaml_dir", "load_map of a folder", lambda: load_map(_tmpdir()), should_raise("a folder"),
        ["<tmp>"])
    for cid, text in [("empty", ""), ("syntax", "image: [map.pgm\nresolution: 0.05\n"), ("list", "- 1\n- 2\n"),
                      ("scalar", "42\n"), ("binary", "\x00\x01\x02garbage\n"), ("tabs", "image:\tmap.pgm\n")]:
        add(f"yaml_{cid}", f"yaml file: {cid}", lambda text=text: load_map(_map_dir(raw_yaml=text)),
            should_raise(f"a {cid} yaml"), ["map.yaml"])
    add("yaml_unknown_field", "an extra unknown yaml field (map_server ignores it)",
        lambda: load_map(_map_dir({"colour": "blue"})), _load_check(ref), ["colour"])
    add("yaml_crlf", "yaml with CRLF line endings",
        lambda: load_map(_map_dir(raw_yaml=_yaml_text(BASE_YAML).replace("\n", "\r\n"))), _load_check(ref),
        ["map.yaml"])

    # --- required fields missing / null
    for key in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"):
        add(f"missing_{key}", f"yaml without the required field {key!r}",
            lambda key=key: load_map(_map_dir({key: _DROP})), should_raise(f"no {key}"), [key])
        add(f"null_{key}", f"yaml field {key!r}: null", lambda key=key: load_map(_map_dir({key: "null"})),
            should_raise(f"{key}: null"), [key])

    # --- resolution
    for cid, v in [("0", "0"), ("neg", "-0.05"), ("nan", ".nan"), ("inf", ".inf"), ("text", "abc"),
                   ("bool", "true"), ("list", "[0.05]"), ("quoted", "'0.05'")]:
        add(f"resolution_{cid}", f"resolution: {v}", lambda v=v: load_map(_map_dir({"resolution": v})),
            should_raise(f"resolution {v}"), ["resolution"])
    for cid, v, num in [("tiny", "1.0e-9", 1e-9), ("huge", "1.0e+6", 1e6), ("int", "1", 1.0),
                        ("exp_no_dot", "5e-2", 0.05)]:
        add(f"resolution_{cid}", f"resolution: {v} (valid, unusual)", lambda v=v: load_map(_map_dir({"resolution": v})),
            _load_check(ref, num), ["resolution"])

    # --- origin
    for cid, v in [("two", "[0.0, 0.0]"), ("four", "[0, 0, 0, 0]"), ("string", "'0 0 0'"), ("nan", "[.nan, 0, 0]"),
                   ("inf", "[0, .inf, 0]"), ("text", "[a, 0, 0]"), ("dict", "{x: 0, y: 0, yaw: 0}"), ("scalar", "0")]:
        add(f"origin_{cid}", f"origin: {v}", lambda v=v: load_map(_map_dir({"origin": v})),
            should_raise(f"origin {v}"), ["origin"])
    add("origin_yaw", "origin with a yaw of 3.14 (valid, honoured)",
        lambda: load_map(_map_dir({"origin": "[1.0, 2.0, 3.14]"})), _load_check(ref, 0.05, (1.0, 2.0, 3.14)),
        ["origin"])
    add("origin_far", "origin at 1e7 m (valid, unusual)", lambda: load_map(_map_dir({"origin": "[1.0e+7, -1.0e+7, 0]"})),
        _load_check(ref, 0.05, (1e7, -1e7, 0.0)), ["origin"])

    # --- negate
    for cid, v in [("2", "2"), ("neg", "-1"), ("half", "0.5"), ("text", "yes_please")]:
        add(f"negate_{cid}", f"negate: {v}", lambda v=v: load_map(_map_dir({"negate": v})),
            should_raise(f"negate {v}"), ["negate"])
    for cid, v in [("1", "1"), ("true", "true"), ("false", "false")]:
        meta = dict(BASE_YAML, negate="1" if v in ("1", "true") else "0")
        add(f"negate_ok_{cid}", f"negate: {v} (valid): states follow the negated rule",
            lambda v=v: load_map(_map_dir({"negate": v})), _load_check(ref_states(px, 255, meta)), ["negate"])

    # --- thresholds
    for key in ("occupied_thresh", "free_thresh"):
        for cid, v in [("above1", "1.5"), ("neg", "-0.1"), ("nan", ".nan"), ("text", "high"), ("inf", ".inf")]:
            add(f"{key}_{cid}", f"{key}: {v}", lambda key=key, v=v: load_map(_map_dir({key: v})),
                should_raise(f"{key} {v}"), [key])
    add("thresh_equal", "free_thresh == occupied_thresh",
        lambda: load_map(_map_dir({"free_thresh": "0.5", "occupied_thresh": "0.5"})), should_raise("equal"),
        ["free_thresh"])
    add("thresh_inverted", "free_thresh 0.8 > occupied_thresh 0.2",
        lambda: load_map(_map_dir({"free_thresh": "0.8", "occupied_thresh": "0.2"})), should_raise("inverted"),
        ["free_thresh"])
    for cid, occ, free in [("occ1", "1.0", "0.196"), ("free0", "0.65", "0.0"), ("tight", "0.51", "0.5"),
                           ("low", "0.1", "0.05")]:
        meta = dict(BASE_YAML, occupied_thresh=occ, free_thresh=free)
        add(f"thresh_{cid}", f"thresholds occupied {occ} / free {free} (valid): states follow them",
            lambda occ=occ, free=free: load_map(_map_dir({"occupied_thresh": occ, "free_thresh": free})),
            _load_check(ref_states(px, 255, meta)), ["thresh"])
    for cid, kw in [("occ2", dict(occupied_thresh=2.0)), ("freenan", dict(free_thresh=math.nan)),
                    ("inverted", dict(occupied_thresh=0.1, free_thresh=0.3)),
                    ("text", dict(occupied_thresh="0.5"))]:
        add(f"override_{cid}", f"load_map(..., {kw}) overrides",
            lambda kw=kw: load_map(_map_dir(), **kw), should_raise(str(kw)), ["thresh"])
    add("override_ok", "load_map(occupied_thresh=0.5) override (valid)",
        lambda: load_map(_map_dir(), occupied_thresh=0.5),
        _load_check(ref_states(px, 255, dict(BASE_YAML, occupied_thresh="0.5"))), ["thresh"])

    # --- mode
    for cid, v in [("bogus", "bogus"), ("int", "3"), ("list", "[trinary]")]:
        add(f"mode_{cid}", f"mode: {v}", lambda v=v: load_map(_map_dir({"mode": v})), should_raise(f"mode {v}"),
            ["mode"])
    for v in ("scale", "raw", "Trinary", "null"):
        meta = dict(BASE_YAML, mode="trinary" if v in ("Trinary", "null") else v)
        add(f"mode_ok_{v.lower()}", f"mode: {v} (valid): states follow the mode",
            lambda v=v: load_map(_map_dir({"mode": v})), _load_check(ref_states(px, 255, meta)), ["mode"])
    add("mode_missing", "no mode field (trinary)", lambda: load_map(_map_dir({"mode": _DROP})), _load_check(ref),
        ["mode"])

    # --- the image field and the image file
    for cid, v in [("empty", "''"), ("number", "123"), ("list", "[a.pgm]")]:
        add(f"image_field_{cid}", f"image: {v}", lambda v=v: load_map(_map_dir({"image": v})),
            should_raise(f"image {v}"), ["image"])
    add("image_missing", "image names a file that does not exist",
        lambda: load_map(_map_dir({"image": "nothere.pgm"})), should_raise("missing image"), ["nothere.pgm"])
    add("image_is_yaml", "image names the yaml itself (not an image)",
        lambda: load_map(_map_dir({"image": "map.yaml"})), should_raise("a yaml as image"), ["map.yaml"])
    add("image_absolute", "image as an absolute path (valid)",
        lambda: (lambda y: load_map(_map_dir({"image": str(y.parent / "map.pgm")})))(_map_dir()), _load_check(ref),
        ["map.pgm"])
    _write_pgm_bytes = b"P5\n16 12\n255\n" + px.astype(np.uint8).tobytes()
    rng = random.Random(SEED)
    bad_images = [("empty", b""), ("header_only", b"P5\n16 12\n255\n"),
                  ("truncated_half", _write_pgm_bytes[: len(_write_pgm_bytes) // 2]),
                  ("truncated_1", _write_pgm_bytes[:-1]), ("text", b"this is not an image\n" * 4),
                  ("random", bytes(rng.randrange(256) for _ in range(300))),
                  ("bad_header", b"P5\n16 x\n255\n" + bytes(192)), ("zero_size", b"P5\n0 0\n255\n"),
                  ("maxval0", b"P5\n16 12\n0\n" + bytes(192))]
    for cid, data in bad_images:
        add(f"image_{cid}", f"map image: {cid.replace('_', ' ')}",
            lambda data=data: load_map(_map_dir(image_bytes=data)), should_raise(f"{cid} image"), ["map.pgm"])

    def png_bytes(arr, mode=None, **kw):
        from PIL import Image
        b = io.BytesIO()
        Image.fromarray(arr, mode=mode).save(b, format="PNG", **kw)
        return b.getvalue()
    png = png_bytes(px.astype(np.uint8))
    png_cut = png[: len(png) - 30]
    png_flip = bytearray(png)
    png_flip[len(png) // 2] ^= 0xFF
    for cid, data in [("png_truncated", png_cut), ("png_flipped", bytes(png_flip))]:
        add(f"image_{cid}", f"map image: {cid.replace('_', ' ')}",
            lambda data=data: load_map(_map_dir(image_bytes=data, image_name="map.png")), should_raise(cid),
            ["map.png"])
    add("image_png_grey", "8-bit grey PNG (valid)",
        lambda: load_map(_map_dir(image_bytes=png, image_name="map.png")), _load_check(ref), ["map.png"])
    rgb = np.stack([px, px, px], -1).astype(np.uint8)
    add("image_png_rgb", "RGB PNG with equal channels (valid)",
        lambda: load_map(_map_dir(image_bytes=png_bytes(rgb), image_name="map.png")), _load_check(ref), ["map.png"])
    col = np.stack([px, np.zeros_like(px), np.full_like(px, 255)], -1).astype(np.uint8)
    grey_col = col.astype(np.float64).mean(-1)
    add("image_png_colour", "RGB PNG with unequal channels (valid: mean of R, G, B)",
        lambda: load_map(_map_dir(image_bytes=png_bytes(col), image_name="map.png")),
        _load_check(ref_states(grey_col, 255, BASE_YAML)), ["map.png"])
    alpha = np.full(px.shape, 255, dtype=np.uint8)
    alpha[3:6, 4:9] = 100
    rgba = np.concatenate([rgb, alpha[..., None]], -1)
    add("image_png_rgba_trinary", "RGBA PNG, trinary mode (alpha ignored)",
        lambda: load_map(_map_dir(image_bytes=png_bytes(rgba), image_name="map.png")), _load_check(ref), ["map.png"])
    add("image_png_rgba_scale", "RGBA PNG, scale mode (translucent pixels unknown)",
        lambda: load_map(_map_dir({"mode": "scale"}, image_bytes=png_bytes(rgba), image_name="map.png")),
        _load_check(ref_states(px.astype(float), 255, dict(BASE_YAML, mode="scale"), alpha / 255.0)), ["map.png"])
    px16 = (px * 257).astype(np.int64)
    add("image_pgm16", "16-bit PGM (maxval 65535, valid)", lambda: load_map(_map_dir(pixels=px16, maxval=65535)),
        _load_check(ref_states(px16.astype(float), 65535, BASE_YAML)), ["map.pgm"])
    px1000 = np.clip(px * 4, 0, 1000)
    add("image_pgm_maxval1000", "PGM with maxval 1000 (valid: p = (1000 - v) / 1000)",
        lambda: load_map(_map_dir(pixels=px1000, maxval=1000)),
        _load_check(ref_states(px1000.astype(float), 1000, BASE_YAML)), ["map.pgm"])
    px100 = np.clip(px // 2, 0, 100)
    add("image_pgm_maxval100", "PGM with maxval 100 (valid: p = (100 - v) / 100)",
        lambda: load_map(_map_dir(pixels=px100, maxval=100)),
        _load_check(ref_states(px100.astype(float), 100, BASE_YAML)), ["map.pgm"])
    one = np.array([[0]])
    add("image_1x1", "a 1 x 1 image (valid)", lambda: load_map(_map_dir(pixels=one)),
        _load_check(ref_states(one.astype(float), 255, BASE_YAML)), ["map.pgm"])
    pbm = b"P4\n16 12\n" + np.packbits(px < 128, axis=1).tobytes()
    add("image_pbm", "1-bit PBM (valid: black occupied, white free)",
        lambda: load_map(_map_dir(image_bytes=pbm, image_name="map.pbm")),
        _load_check(ref_states(np.where(px < 128, 0, 255).astype(float), 255, BASE_YAML)), ["map.pbm"])

    # --- the grid constructor
    ok_states = torch.zeros(4, 5, dtype=torch.uint8)
    for cid, fn, names in [
        ("states_3d", lambda: OccupancyGrid(torch.zeros(2, 3, 4, dtype=torch.uint8), 0.1), ["states"]),
        ("states_empty", lambda: OccupancyGrid(torch.zeros(0, 5, dtype=torch.uint8), 0.1), ["states"]),
        ("states_value5", lambda: OccupancyGrid(torch.full((4, 5), 5, dtype=torch.uint8), 0.1), ["states"]),
        ("states_float_half", lambda: OccupancyGrid(torch.full((4, 5), 0.5), 0.1), ["states"]),
        ("states_negative", lambda: OccupancyGrid(torch.full((4, 5), -1), 0.1), ["states"]),
        ("resolution_0", lambda: OccupancyGrid(ok_states, 0.0), ["resolution"]),
        ("resolution_nan", lambda: OccupancyGrid(ok_states, math.nan), ["resolution"]),
        ("resolution_text", lambda: OccupancyGrid(ok_states, "0.1"), ["resolution"]),
        ("origin_two", lambda: OccupancyGrid(ok_states, 0.1, (0.0, 0.0)), ["origin"]),
        ("origin_nan", lambda: OccupancyGrid(ok_states, 0.1, (0.0, math.nan, 0.0)), ["origin"]),
        ("origin_text", lambda: OccupancyGrid(ok_states, 0.1, "abc"), ["origin"]),
    ]:
        add(f"grid_{cid}", f"OccupancyGrid(...) with {cid.replace('_', ' ')}", fn, should_raise(cid), names)
    return cases


# ================================================================================ family: scans
def _scan(ranges, range_min: float = RANGE_MIN, range_max: float = MAX_RANGE, ang=None):
    from gbptorch.scans import LaserScan
    return LaserScan(ranges, angles() if ang is None else ang, range_min, range_max)


def _beams(seed: int, k: int = 3) -> list[int]:
    return sorted(random.Random(SEED + seed).sample(range(B), k))


def _rep117_variants():
    """``(id, description, bad scan, reference)``, both built lazily (callables): the reference
    is the clean scan after REP-117 cleaning (invalid beams dropped, max-range readings at
    exactly ``range_max``), or ``"zeros"`` (no valid beam: the documented score 0), or ``None``
    (finite is the property)."""
    R = clean_scan().ranges
    out = []

    def with_values(idx, value):
        r = R.clone()
        r[idx] = value
        return r

    for i, (cid, val, desc) in enumerate([("nan", math.nan, "NaN"), ("neginf", -math.inf, "-Inf"),
                                          ("below_min", 0.01, "0.01 m < range_min"), ("negative", -1.0, "-1 m"),
                                          ("neg_zero", -0.0, "-0.0 m"), ("zero", 0.0, "0 m (< range_min)"),
                                          ("neg_huge", -1e30, "-1e30 m")]):
        idx = _beams(i)
        keep = torch.tensor([j for j in range(B) if j not in idx])
        out.append((f"{cid}_some", f"{desc} at beams {idx}: same as the scan without them",
                    lambda idx=idx, val=val: _scan(with_values(idx, val)),
                    lambda keep=keep: clean_scan().select(keep)))
    for i, (cid, val, desc) in enumerate([("posinf", math.inf, "+Inf"), ("above_max", 7.0, "7 m > range_max"),
                                          ("huge", 1e30, "1e30 m"), ("f32max", 3.4e38, "3.4e38 m"),
                                          ("at_max", MAX_RANGE, "exactly range_max")]):
        idx = _beams(10 + i)
        out.append((f"{cid}_some", f"{desc} at beams {idx}: same as max-range readings (range_max)",
                    lambda idx=idx, val=val: _scan(with_values(idx, val)),
                    lambda idx=idx: _scan(with_values(idx, MAX_RANGE))))
    out.append(("nan_all", "every beam NaN: no valid beam, scores 0", lambda: _scan(torch.full((B,), math.nan)),
                "zeros"))
    out.append(("neginf_all", "every beam -Inf: scores 0", lambda: _scan(torch.full((B,), -math.inf)), "zeros"))
    out.append(("below_min_all", "every beam below range_min: scores 0", lambda: _scan(torch.full((B,), 0.001)),
                "zeros"))
    out.append(("posinf_all", "every beam +Inf: same as all at range_max", lambda: _scan(torch.full((B,), math.inf)),
                lambda: _scan(torch.full((B,), MAX_RANGE))))
    idx = _beams(20, 6)
    r = R.clone()
    for j, v in zip(idx, (math.nan, -math.inf, math.inf, 1e30, -1.0, 0.001)):
        r[j] = v
    keep = torch.tensor([i for i in range(B) if i not in (idx[0], idx[1], idx[4], idx[5])])
    ref = R.clone()
    ref[idx[2]] = ref[idx[3]] = MAX_RANGE
    out.append(("mixed", f"NaN, -Inf, +Inf, 1e30, -1, 0.001 at beams {idx}: same as the cleaned scan",
                lambda r=r: _scan(r), lambda ref=ref, keep=keep: _scan(ref).select(keep)))
    out.append(("at_min", "a beam at exactly range_min (a valid hit): finite",
                lambda: _scan(torch.where(torch.arange(B) == 4, torch.tensor(RANGE_MIN), R)), None))
    out.append(("zero_min0", "0 m readings with range_min 0 (valid hits at the sensor): finite",
                lambda: _scan(with_values(_beams(30), 0.0), range_min=0.0), None))
    far = torch.nonzero(R >= 4.9).squeeze(1)
    out.append(("range_min_high", "range_min 4.9 (nearly every beam too close): same as the scan without them",
                lambda: _scan(R, range_min=4.9), (lambda: clean_scan().select(far)) if far.numel() else "zeros"))
    out.append(("float64", "float64 ranges and angles with float32 poses: same as the float32 scan",
                lambda: _scan(R.double(), ang=angles().double()), clean_scan))
    out.append(("float16", "float16 ranges (kept as given): finite", lambda: _scan(R.half()), None))
    out.append(("int_ranges", "integer ranges (converted): same as their float values",
                lambda: _scan(torch.round(R).long()), lambda: _scan(torch.round(R))))
    out.append(("list_ranges", "ranges and angles as Python lists: same as tensors",
                lambda: _scan(R.tolist(), ang=angles().tolist()), clean_scan))
    out.append(("grad_ranges", "ranges that require grad: same values",
                lambda: _scan(R.clone().requires_grad_(True)), clean_scan))
    out.append(("scan_range_max_50", "scan range_max 50 m > the caster's 5 m: finite",
                lambda: _scan(R, range_max=50.0), None))
    out.append(("single_beam", "a one-beam scan: finite", lambda: _scan(R[10:11], ang=torch.zeros(1)), None))
    return out


def scans_cases() -> list[Case]:
    from gbptorch.scans import LaserScan
    cases: list[Case] = []
    R, A = clean_scan().ranges, angles()

    def add(cid, desc, run, check, names, errors=()):
        cases.append(Case("scans", f"scans/{cid}", desc, run, check, names, errors))

    def valid_scan(s):
        need(isinstance(s, LaserScan), "not a LaserScan")
        for name in ("uniform", "beam"):
            v = ll(model(name), s, poses3())
            need(tuple(v.shape) == (3,), f"{name}: shape {tuple(v.shape)}")
            finite(v, name)

    # --- construction
    nan_a = A.clone()
    nan_a[5] = math.nan
    inf_a = A.clone()
    inf_a[-1] = math.inf
    uns = A.clone()
    uns[[2, 6]] = uns[[6, 2]].clone()
    dup = A.clone()
    dup[4] = dup[3]
    for cid, fn, names in [
        ("angles_2d", lambda: LaserScan(R, A[None]), ["angles"]),
        ("angles_empty", lambda: LaserScan(torch.zeros(0), torch.zeros(0)), ["angles", "empty"]),
        ("angles_nan", lambda: LaserScan(R, nan_a), ["angle"]),
        ("angles_inf", lambda: LaserScan(R, inf_a), ["angle"]),
        ("angles_unsorted", lambda: LaserScan(R, uns), ["angles"]),
        ("angles_duplicate", lambda: LaserScan(R, dup), ["angles"]),
        ("angles_decreasing", lambda: LaserScan(R, A.flip(0)), ["angles"]),
        ("angles_complex", lambda: LaserScan(R, A.to(torch.complex64)), ["angles"]),
        ("ranges_scalar", lambda: LaserScan(torch.tensor(1.0), A), ["ranges"]),
        ("length_short", lambda: LaserScan(R[:-1], A), ["ranges"]),
        ("length_long", lambda: LaserScan(torch.cat([R, R[:3]]), A), ["ranges"]),
        ("ranges_empty", lambda: LaserScan(torch.zeros(0), A), ["ranges"]),
        ("range_min_gt_max", lambda: LaserScan(R, A, 6.0, 5.0), ["range_min"]),
        ("range_min_eq_max", lambda: LaserScan(R, A, 5.0, 5.0), ["range_min"]),
        ("range_min_neg", lambda: LaserScan(R, A, -0.1, 5.0), ["range_min"]),
        ("range_min_nan", lambda: LaserScan(R, A, math.nan, 5.0), ["range_min"]),
        ("range_max_0", lambda: LaserScan(R, A, 0.0, 0.0), ["range_max"]),
        ("range_max_neg", lambda: LaserScan(R, A, 0.0, -5.0), ["range_max"]),
        ("range_max_nan", lambda: LaserScan(R, A, 0.0, math.nan), ["range_max"]),
        ("range_max_inf", lambda: LaserScan(R, A, 0.0, math.inf), ["range_max"]),
        ("range_max_text", lambda: LaserScan(R, A, 0.0, "5"), ["range_max"]),
        ("range_max_none", lambda: LaserScan(R, A, 0.0, None), ["range_max"]),
        ("ranges_text", lambda: LaserScan(np.array(["1.0"] * B), A), ["ranges"]),
        ("ranges_dict", lambda: LaserScan({"r": 1.0}, A), ["ranges"]),
    ]:
        add(f"new_{cid}", f"LaserScan(...) with {cid.replace('_', ' ')}", fn, should_raise(cid), names)
    add("new_ranges_bool", "LaserScan(bool ranges): True / False are not ranges",
        lambda: LaserScan(torch.ones(B, dtype=torch.bool), A), should_raise("bool ranges read as 1 m / 0 m"),
        ["ranges"])
    add("new_ranges_complex", "LaserScan(complex ranges)", lambda: LaserScan(R.to(torch.complex64), A),
        should_raise("complex ranges (imaginary part dropped)"), ["ranges"])
    add("new_ranges_numpy", "LaserScan(numpy float64 ranges) (valid)", lambda: LaserScan(R.double().numpy(), A.double()),
        valid_scan, ["ranges"])
    add("new_angles_int", "LaserScan(integer angles [-1, 0, 1]) (valid)",
        lambda: LaserScan(torch.ones(3), torch.tensor([-1, 0, 1])), valid_scan, ["angles"])
    add("new_range_max_int", "LaserScan(range_max=5) as an int (valid)", lambda: LaserScan(R, A, 0, 5), valid_scan,
        ["range_max"])
    add("new_ranges_2d", "LaserScan(ranges (P, B)) one scan per pose (valid)", lambda: LaserScan(R.expand(3, B), A),
        valid_scan, ["ranges"])

    # --- REP-117 values at every scan model
    variants = _rep117_variants()
    for name in SCAN_MODELS:
        for cid, desc, bad, ref in variants:
            def check(v, name=name, ref=ref, cid=cid):
                need(tuple(v.shape) == (3,), f"shape {tuple(v.shape)}")
                finite(v)
                if ref is None:
                    return
                want = torch.zeros(3) if isinstance(ref, str) else ll(model(name), ref(), poses3())
                close(v, want, "vs the cleaned scan", rtol=1e-4, atol=1e-3 if cid != "float64" else 2e-2)
            add(f"{name}/{cid}", f"{name}: {desc}", lambda name=name, bad=bad: ll(model(name), bad(), poses3()), check,
                ["scan", "ranges"])

        # one scan per pose (P, B), different invalid beams per row
        def per_pose(name=name):
            rows = []
            for i in range(3):
                r = R.clone()
                r[_beams(40 + i)] = (math.nan, -math.inf, math.inf)[i]
                rows.append(r)
            return torch.stack(rows)

        def check_pp(v, name=name):
            rows = per_pose(name)
            want = torch.stack([ll(model(name), _scan(rows[i]), poses3()[i:i + 1])[0] for i in range(3)])
            close(v, want, "row-wise", rtol=1e-4, atol=1e-3)
        add(f"{name}/per_pose", f"{name}: one scan per pose (P, B), NaN / -Inf / +Inf rows: same as row by row",
            lambda name=name: ll(model(name), _scan(per_pose(name)), poses3()), check_pp, ["scan"])
        add(f"{name}/per_pose_wrong_P", f"{name}: ranges (2, B) for 3 poses",
            lambda name=name: ll(model(name), _scan(R.expand(2, B)), poses3()), should_raise("2 scans for 3 poses"),
            ["scan.ranges", "one scan per pose"])
        add(f"{name}/ranges_3d", f"{name}: ranges (1, 1, B)",
            lambda name=name: ll(model(name), _scan(R[None, None]), poses3()), should_raise("3-D ranges"),
            ["scan.ranges", "ranges"])

        # edits after construction
        def edited(what):
            s = clean_scan()
            if what == "range_max_nan":
                s.range_max = math.nan
            elif what == "range_min_above":
                s.range_min = 9.0
            elif what == "ranges_int":
                s.ranges = torch.ones(B, dtype=torch.long)
            elif what == "angles_short":
                s.angles = s.angles[:-2]
            return s
        for what, names in [("range_max_nan", ["range_max"]), ("range_min_above", ["range_min"]),
                            ("ranges_int", ["ranges"]), ("angles_short", ["angles"])]:
            add(f"{name}/edited_{what}", f"{name}: scan edited after construction ({what.replace('_', ' ')})",
                lambda name=name, what=what: ll(model(name), edited(what), poses3()),
                should_raise(f"edited scan ({what})"), names)
        add(f"{name}/not_a_scan", f"{name}: a tensor instead of a LaserScan",
            lambda name=name: ll(model(name), R, poses3()), should_raise("a tensor as scan"), ["scan"])

        # region likelihoods
        def region(name, scan=None, extent=(0.1, 0.1, 0.05), samples=4, region="uniform", seed=0):
            with torch.no_grad():
                return model(name).region_log_likelihood(clean_scan() if scan is None else scan, poses3(), extent,
                                                         samples, generator=torch.Generator().manual_seed(seed),
                                                         region=region)
        for cid, kw, names in [("extent_nan", dict(extent=(math.nan, 0.1, 0.1)), ["extent"]),
                               ("extent_inf", dict(extent=math.inf), ["extent"]),
                               ("extent_2", dict(extent=(0.1, 0.1)), ["extent"]),
                               ("samples_0", dict(samples=0), ["samples"]),
                               ("samples_float", dict(samples=2.5), ["samples"]),
                               ("region_box", dict(region="box"), ["region"])]:
            add(f"{name}/region_{cid}", f"{name}: region_log_likelihood with {kw}",
                lambda name=name, kw=kw: region(name, **kw), should_raise(str(kw)), names)
        for cid, kw in [("extent_neg", dict(extent=(-0.1, -0.1, -0.05))), ("extent_huge", dict(extent=1e4)),
                        ("gaussian", dict(region="gaussian")), ("extent_zero", dict(extent=0.0, samples=1))]:
            add(f"{name}/region_{cid}", f"{name}: region_log_likelihood with {kw} (valid): finite (P,)",
                lambda name=name, kw=kw: region(name, **kw), finite_shape((3,)), ["extent", "region"])
        nanr = R.clone()
        nanr[_beams(50)] = math.nan
        keep = torch.tensor([i for i in range(B) if i not in _beams(50)])
        add(f"{name}/region_nan_beams", f"{name}: region_log_likelihood of a scan with NaN beams: same as without them",
            lambda name=name: region(name, _scan(nanr)),
            lambda v, name=name: close(v, region(name, clean_scan().select(keep)), "vs cleaned", 1e-4, 1e-3),
            ["scan"])

    # --- landmark observations
    from gbptorch.models import LandmarkObservation
    lm = "landmark"
    o = landmark_obs()

    def obs_with(**edit):
        d = dict(ranges=o.ranges.clone(), bearings=o.bearings.clone(), correspondences=o.correspondences.clone(),
                 signatures=o.signatures.clone())
        for k, (i, v) in edit.items():
            d[k][i] = v
        return LandmarkObservation(**d)

    def same_as_without(i):
        keep = torch.tensor([j for j in range(4) if j != i])
        return lambda v: close(v, ll(model(lm), o.select(keep), poses3()), "vs without it", 1e-5, 1e-4)
    for cid, edit, i in [("range_nan", dict(ranges=(1, math.nan)), 1), ("range_inf", dict(ranges=(2, math.inf)), 2),
                         ("range_neg", dict(ranges=(0, -1.0)), 0), ("bearing_nan", dict(bearings=(3, math.nan)), 3),
                         ("bearing_inf", dict(bearings=(1, math.inf)), 1),
                         ("signature_nan", dict(signatures=(2, math.nan)), 2),
                         ("corr_minus1", dict(correspondences=(0, -1)), 0)]:
        add(f"landmark/{cid}", f"landmark: {cid.replace('_', ' ')} (documented: ignored)",
            lambda edit=edit: ll(model(lm), obs_with(**edit), poses3()), same_as_without(i), ["obs"])
    wrapped = o.bearings.clone()
    wrapped[1] += 6 * math.pi
    add("landmark/bearing_wrapped", "landmark: a bearing + 6 pi: same as the bearing",
        lambda: ll(model(lm), LandmarkObservation(o.ranges, wrapped, o.correspondences, o.signatures), poses3()),
        lambda v: close(v, ll(model(lm), o, poses3()), "vs unwrapped", 1e-4, 1e-2), ["bearing"])
    add("landmark/corr_99", "landmark: correspondence 99 of 4 landmarks",
        lambda: ll(model(lm), obs_with(correspondences=(2, 99)), poses3()), should_raise("correspondence 99"),
        ["correspondence"])
    add("landmark/corr_float", "landmark: float correspondences",
        lambda: LandmarkObservation(o.ranges, o.bearings, torch.tensor([0.0, 1.5, 2.0, 3.0])),
        should_raise("float correspondences"), ["correspondences"])
    add("landmark/bearings_short", "landmark: 3 bearings for 4 ranges",
        lambda: LandmarkObservation(o.ranges, o.bearings[:3], o.correspondences), should_raise("3 bearings"),
        ["bearings"])
    add("landmark/empty", "landmark: an observation of no landmarks (K = 0): scores 0",
        lambda: ll(model(lm), LandmarkObservation(torch.zeros(0), torch.zeros(0), torch.zeros(0, dtype=torch.long)),
                   poses3()),
        lambda v: close(v, torch.zeros(3), "K = 0"), ["obs"])
    add("landmark/per_pose_wrong_P", "landmark: ranges (2, K) for 3 poses",
        lambda: ll(model(lm), LandmarkObservation(o.ranges.expand(2, 4), o.bearings.expand(2, 4), o.correspondences),
                   poses3()), should_raise("2 rows for 3 poses"), ["obs", "per-pose", "row"])
    add("landmark/laser_scan", "landmark: a LaserScan instead of landmark observations",
        lambda: ll(model(lm), clean_scan(), poses3()), should_raise("a LaserScan"), ["obs"])
    return cases


# ================================================================================ family: poses
def _pose_variants():
    """``(id, description, make poses, expectation)``; expectation: ``("equal", ref_poses)`` the
    same values as those float32 poses, ``("equal64", ref)`` float64 output close to the float64
    reference, ``("finite", n)`` a finite ``(n,)`` result, ``("error", names)``."""
    P = poses3()
    whole = torch.tensor([[1.0, 1.0, 0.0], [2.0, 1.0, 3.0]])
    off = torch.tensor([[50.0, 50.0, 0.0], [-40.0, 3.0, 1.0], [1.1, 1.0, 0.4]])
    wrapped = P.clone()
    wrapped[:, 2] += 20 * math.pi
    neg_wrapped = P.clone()
    neg_wrapped[:, 2] -= 20 * math.pi
    big = torch.zeros(5, 7)
    big[::2, 1:4] = P
    nan_p = P.clone()
    nan_p[1, 0] = math.nan
    inf_p = P.clone()
    inf_p[2, 1] = math.inf
    ninf_h = P.clone()
    ninf_h[0, 2] = -math.inf
    return [
        ("numpy_f32", "numpy float32 poses: same as the tensor", lambda: P.numpy(), ("equal", P)),
        ("numpy_f64", "numpy float64 poses: float64 result", lambda: P.double().numpy(), ("equal64", P.double())),
        ("list", "poses as a list of lists: same as the tensor", lambda: P.tolist(), ("equal", P)),
        ("tuple", "poses as a tuple of tuples", lambda: tuple(map(tuple, P.tolist())), ("equal", P)),
        ("list_of_tensors", "poses as a list of (3,) tensors", lambda: list(P), ("equal", P)),
        ("float64", "float64 tensor poses: float64 result", lambda: P.double(), ("equal64", P.double())),
        ("int64", "integer tensor poses: same as their float values", lambda: whole.long(), ("equal", whole)),
        ("numpy_int32", "numpy int32 poses", lambda: whole.int().numpy(), ("equal", whole)),
        ("list_int", "a list of integer lists", lambda: [[1, 1, 0], [2, 1, 3]], ("equal", whole)),
        ("float16", "float16 poses (cannot address cells)", lambda: P.half(), ("error", ["poses"])),
        ("bfloat16", "bfloat16 poses", lambda: P.bfloat16(), ("error", ["poses"])),
        ("numpy_float16", "numpy float16 poses", lambda: P.numpy().astype(np.float16), ("error", ["poses"])),
        ("bool", "bool poses", lambda: P > 1, ("error", ["poses"])),
        ("complex", "complex poses", lambda: P.to(torch.complex64), ("error", ["poses"])),
        ("text", "numpy string poses", lambda: np.array([["1", "2", "3"]]), ("error", ["poses"])),
        ("none", "poses=None", lambda: None, ("error", ["poses"])),
        ("dict", "poses as a dict", lambda: {"x": 1.0, "y": 1.0, "theta": 0.0}, ("error", ["poses"])),
        ("nan", "a NaN coordinate", lambda: nan_p, ("error", ["poses"])),
        ("inf", "an infinite coordinate", lambda: inf_p, ("error", ["poses"])),
        ("neginf_heading", "a -Inf heading", lambda: ninf_h, ("error", ["poses"])),
        ("one_pose_1d", "one pose as (3,)", lambda: P[0], ("error", ["poses"])),
        ("shape_P2", "poses (P, 2)", lambda: P[:, :2], ("error", ["poses"])),
        ("shape_P4", "poses (P, 4)", lambda: torch.cat([P, P[:, :1]], 1), ("error", ["poses"])),
        ("shape_P31", "poses (P, 3, 1)", lambda: P[:, :, None], ("error", ["poses"])),
        ("ragged", "a ragged list", lambda: [[1.0, 2.0, 3.0], [1.0, 2.0]], ("error", ["poses"])),
        ("scalar", "a scalar", lambda: 1.0, ("error", ["poses"])),
        ("empty", "no poses (0, 3): an empty result", lambda: torch.zeros(0, 3), ("finite", 0)),
        ("one_pose", "one pose (1, 3)", lambda: P[:1], ("equal", P[:1])),
        ("requires_grad", "poses that require grad: same values", lambda: P.clone().requires_grad_(True), ("equal", P)),
        ("strided", "a strided, non-contiguous view", lambda: big[::2, 1:4], ("equal", P)),
        ("transposed", "a transposed (non-contiguous) tensor", lambda: P.T.contiguous().T, ("equal", P)),
        ("heading_plus_20pi", "headings + 20 pi: same as the wrapped headings", lambda: wrapped, ("close", P)),
        ("heading_minus_20pi", "headings - 20 pi", lambda: neg_wrapped, ("close", P)),
        ("off_map", "poses 50 m off the map: finite; an on-map pose unchanged", lambda: off, ("offmap", off)),
        ("far_1e7", "poses 1e7 m away: finite", lambda: torch.tensor([[1e7, -1e7, 0.3]]), ("finite", 1)),
        ("far_1e30", "poses at 1e30 m: finite", lambda: torch.tensor([[1e30, 1e30, 0.3]]), ("finite", 1)),
        ("near_f32max", "poses at 3e38 m (near float32's max): finite", lambda: torch.tensor([[3e38, -3e38, 0.0]]),
         ("finite", 1)),
        ("heading_1e30", "a heading of 1e30 rad: finite", lambda: torch.tensor([[1.1, 1.0, 1e30]]), ("finite", 1)),
        ("in_wall", "a pose inside a wall cell: finite", lambda: torch.tensor([[-0.48, 1.0, 0.0]]), ("finite", 1)),
        ("many", "2000 poses: finite (2000,)", lambda: grid().sample_free_poses(
            2000, generator=torch.Generator().manual_seed(SEED)), ("finite", 2000)),
    ]


def poses_cases() -> list[Case]:
    cases: list[Case] = []

    def add(cid, desc, run, check, names):
        cases.append(Case("poses", f"poses/{cid}", desc, run, check, names))

    def model_check(name, kind, ref):
        def check(v):
            m, obs = model(name), observation(name)
            if kind == "equal":
                need(v.dtype == torch.float32, f"dtype {v.dtype}, expected float32")
                close(v, ll(m, obs, ref), "vs float32 tensor poses", 0, 0)
            elif kind == "equal64":
                need(v.dtype == torch.float64, f"dtype {v.dtype}, expected float64")
                close(v, ll(m, obs, ref), "vs float64 tensor poses", 1e-6, 1e-5)
            elif kind == "close":
                close(v, ll(m, obs, ref), "vs wrapped headings", 1e-3, 1e-2)
            elif kind == "offmap":
                need(tuple(v.shape) == (3,), f"shape {tuple(v.shape)}")
                finite(v)
                close(v[2:], ll(m, obs, ref[2:]), "the on-map pose", 1e-5, 1e-4)
            elif kind == "finite":
                need(tuple(v.shape) == (ref,), f"shape {tuple(v.shape)}, expected ({ref},)")
                finite(v, allow_neginf=name == "landmark")  # a Gaussian 1e30 m away: -inf in float
            elif kind == "error":
                raise Wrong("accepted")
        return check

    for name in MODELS:
        for cid, desc, make, (kind, ref) in _pose_variants():
            if name == "gbp" and cid == "many":
                make = (lambda: grid().sample_free_poses(300, generator=torch.Generator().manual_seed(SEED)))
                ref, desc = 300, "300 poses: finite (300,)"
            add(f"{name}/{cid}", f"{name}.log_likelihood: {desc}",
                lambda name=name, make=make: ll(model(name), observation(name), make()),
                model_check(name, kind, ref), ["poses"])
        # region likelihood with numpy / list poses
        add(f"{name}/region_numpy", f"{name}.region_log_likelihood with numpy poses (positional) == list (keyword)",
            lambda name=name: (model(name).region_log_likelihood(observation(name), poses3().numpy(), 0.0, 2),
                               model(name).region_log_likelihood(observation(name), poses=poses3().tolist(),
                                                                 extent=0.0, samples=2)),
            lambda v: close(v[0], v[1], "numpy vs list", 0, 0), ["poses"])
        add(f"{name}/sensor_poses_f16", f"{name}.sensor_poses(float16)",
            lambda name=name: model(name).sensor_poses(poses3().half()), should_raise("float16"), ["poses"])

    # casters
    A = angles()

    def cast_check(kind, ref, rmax=MAX_RANGE):
        def check(v):
            v = torch.as_tensor(v)
            finite(v, "ranges")
            if v.numel():
                need(bool(((v >= 0) & (v <= rmax + 1e-5)).all()),
                     f"ranges outside [0, {rmax}]: {float(v.min())}..{float(v.max())}")
            if kind == "equal":
                close(v, ref(), "vs float32 tensor poses", 1e-6, 1e-5)
            elif kind == "shape":
                need(tuple(v.shape) == tuple(ref), f"shape {tuple(v.shape)}, expected {tuple(ref)}")
        return check

    for cname in ("exact", "marching", "lut"):
        c = lambda cname=cname: caster(cname)  # noqa: E731
        ref = lambda cname=cname: caster(cname).cast(poses3(), A)  # noqa: E731
        nan_p = poses3().clone()
        nan_p[0, 0] = math.nan
        nan_a = A.clone()
        nan_a[3] = math.nan
        for cid, desc, run, check, names in [
            ("numpy", "numpy poses and angles", lambda c=c: c().cast(poses3().numpy(), A.numpy()), cast_check("equal", ref),
             ["poses"]),
            ("list", "list poses and angles", lambda c=c: c().cast(poses3().tolist(), A.tolist()), cast_check("equal", ref),
             ["poses"]),
            ("float16", "float16 poses (casters accept half)", lambda c=c: c().cast(poses3().half(), A),
             cast_check("shape", (3, B)), ["poses"]),
            ("bool", "bool poses", lambda c=c: c().cast(poses3() > 1, A), should_raise("bool"), ["poses"]),
            ("nan_pose", "a NaN pose", lambda c=c, nan_p=nan_p: c().cast(nan_p, A), cast_check("shape", (3, B)),
             ["poses", "finite"]),
            ("inf_pose", "an infinite pose", lambda c=c: c().cast(torch.tensor([[math.inf, 0.0, 0.0]]), A),
             cast_check("shape", (1, B)), ["poses", "finite"]),
            ("nan_angle", "a NaN beam angle", lambda c=c, nan_a=nan_a: c().cast(poses3(), nan_a),
             cast_check("shape", (3, B)), ["angles", "finite"]),
            ("off_map", "poses 50 m off the map", lambda c=c: c().cast(torch.tensor([[50.0, 50.0, 0.0]]), A),
             cast_check("shape", (1, B)), ["poses"]),
            ("far_1e30", "poses at 1e30 m", lambda c=c: c().cast(torch.tensor([[1e30, 1e30, 0.0]]), A),
             cast_check("shape", (1, B)), ["poses"]),
            ("requires_grad", "poses that require grad", lambda c=c: c().cast(poses3().requires_grad_(True), A),
             cast_check("equal", ref), ["poses"]),
            ("empty", "no poses (0, 3)", lambda c=c: c().cast(torch.zeros(0, 3), A), cast_check("shape", (0, B)),
             ["poses"]),
            ("angles_2d", "angles (B, 1)", lambda c=c: c().cast(poses3(), A[:, None]), cast_check("shape", (3, B)),
             ["angles"]),
            ("pose_1d", "one pose (3,)", lambda c=c: c().cast(poses3()[0], A), cast_check("shape", (1, B)), ["poses"]),
            ("shape_P2", "poses (P, 2)", lambda c=c: c().cast(poses3()[:, :2], A), should_raise("(P, 2)"), ["poses"]),
        ]:
            add(f"caster_{cname}/{cid}", f"{cname} caster.cast: {desc}", run, check, names)
    return cases


# ================================================================================ family: models
BAD_NUMBERS = [("0", 0.0), ("neg", -1.0), ("nan", math.nan), ("inf", math.inf), ("huge", 1e30), ("tiny", 1e-30),
               ("text", "abc")]


def beam_mass(m, z_star: float) -> float:
    """``integral over [0, range_max - max_bin) of p(z | z*) dz + P(max-range reading)`` of a
    beam model (float64 trapezoid on a grid dense around z*, near 0 and over [0, range_max))."""
    from gbptorch.scans import LaserScan
    rm = float(m.range_max or MAX_RANGE)
    sigma = float(m.sigma_hit)
    top = rm - m.max_bin
    parts = [torch.linspace(0, rm, 40001, dtype=torch.float64), torch.linspace(0, min(rm, 10.0), 20001, dtype=torch.float64),
             torch.logspace(-6, math.log10(rm), 20001, dtype=torch.float64),
             torch.linspace(0, 0.002, 2001, dtype=torch.float64),
             (z_star + sigma * torch.linspace(-12, 12, 4001, dtype=torch.float64)).clamp(0, rm),
             torch.tensor([z_star], dtype=torch.float64)]
    z = torch.unique(torch.cat(parts))
    z = z[z < top]
    zero = torch.zeros(1, 3, dtype=torch.float64)
    with torch.no_grad():
        cont = 0.0
        if z.numel() > 1:
            scan = LaserScan(z, torch.linspace(-1, 1, z.numel(), dtype=torch.float64), 0.0, rm)
            lp = m.beam_log_likelihoods(scan, zero, z_star=torch.full((1, z.numel()), z_star, dtype=torch.float64))[0]
            cont = float(torch.trapezoid(lp.exp(), z))
        mx = m.beam_log_likelihoods(LaserScan(torch.tensor([rm], dtype=torch.float64),
                                              torch.zeros(1, dtype=torch.float64), 0.0, rm), zero,
                                    z_star=torch.full((1, 1), z_star, dtype=torch.float64))[0, 0]
    return cont + float(mx.exp())


def model_ok(name: str, normalised: bool = True) -> Callable[[Any], None]:
    """The oracle of a model that was built and scored the clean observation at three poses
    (the action returns ``(model, log-likelihoods)``): finite ``(3,)`` (the landmark model, a
    product of Gaussians without a floor, may give ``-inf``); the uniform model's value
    is exactly ``-B log(range_max)``; the beam model's per-beam density integrates to 1 (within
    2e-3, for z* in {0, 0.5, 2.5, 0.999 range_max} up to 1e4 m; checked when
    ``1e-4 <= sigma_hit <= 1e4`` and ``lambda_short <= 1e3``, where the grid resolves it). A
    beam model with ``w_max = 0`` gives a scan with max-range readings probability 0: exactly
    ``-inf`` is then the right answer."""
    def check(value):
        m, v = value
        need(tuple(v.shape) == (3,), f"shape {tuple(v.shape)}")
        if name == "beam" and float(m.weights["w_max"]) == 0.0 and m.max_bin == 0.0 \
                and bool(clean_scan().is_max.any()):
            need(bool(torch.isneginf(v).all()), f"w_max = 0 and max-range readings: expected -inf, got {v.tolist()}")
            return
        finite(v, allow_neginf=name == "landmark")
        if name == "uniform":
            rm = m.range_max or MAX_RANGE
            close(v, torch.full((3,), -B * math.log(rm)), "-B log(range_max)", 1e-6, 1e-4)
        if name == "beam" and normalised:
            s, lam = float(m.sigma_hit), float(m.lambda_short)
            if 1e-4 <= s <= 1e4 and lam <= 1e3:
                rm = float(m.range_max or MAX_RANGE)
                for zs in sorted({0.0, min(0.5, rm), min(2.5, rm), min(0.999 * rm, 1e4)}):
                    mass = beam_mass(m, zs)  # the library's log-densities were finite: a mass of inf is > 1
                    need(math.isfinite(mass), f"the density at z* = {zs:g} integrates to {mass} (probabilities > 1)")
                    need(abs(mass - 1.0) < 2e-3, f"the density at z* = {zs:g} integrates to {mass:.6f}, not 1")
    return check


def built(make: Callable[[], Any], name: str) -> Callable[[], Any]:
    """The action of a constructor case: build the model, score the clean observation."""
    def run():
        m = make()
        return m, ll(m, observation(name), poses3())
    return run


def models_cases() -> list[Case]:
    from gbptorch.models import BeamModel, GBPModel, LandmarkModel, fit_beam_model
    from gbptorch.raycast import make_caster
    cases: list[Case] = []

    def add(cid, desc, run, check, names):
        cases.append(Case("models", f"models/{cid}", desc, run, check, names))

    def build(name, **kw):
        return built(lambda: make_model(name, **kw), name)

    numeric = {
        "uniform": ["range_max"],
        "beam": ["w_hit", "w_short", "w_max", "w_rand", "sigma_hit", "lambda_short", "max_bin", "range_max"],
        "likelihood_field": ["w_hit", "w_rand", "sigma_hit", "max_dist", "range_max"],
        "landmark": ["sigma_r", "sigma_phi", "sigma_s"],
        "gbp": ["range_lengthscale", "range_outputscale", "noise_mean", "noise_lengthscale", "noise_outputscale",
                "noise_noise", "variance_floor", "range_offset", "outlier_probability", "outlier_short_fraction",
                "outlier_short_rate", "outlier_density"],
    }
    for name, params in numeric.items():
        for p in params:
            for vid, v in BAD_NUMBERS + ([("none", None)] if p in ("range_max", "outlier_density", "sigma_s") else []):
                add(f"{name}/{p}_{vid}", f"{name}({p}={v!r})", build(name, **{p: v}), model_ok(name), [p])
    # a few more values where they matter
    for vid, v in [("0.5", 0.5), ("1", 1.0), ("0.99", 0.99), ("-0.0", -0.0)]:
        add(f"gbp/outlier_probability_{vid}", f"gbp(outlier_probability={v})", build("gbp", outlier_probability=v),
            model_ok("gbp"), ["outlier_probability"])
    for name in ("beam", "likelihood_field"):
        add(f"{name}/weights_all_0", f"{name}: every mixture weight 0",
            build(name, **({"w_hit": 0, "w_short": 0, "w_max": 0, "w_rand": 0} if name == "beam" else
                           {"w_hit": 0, "w_rand": 0})), model_ok(name), ["w_hit", "weights"])
        add(f"{name}/bool_sigma", f"{name}(sigma_hit=True)", build(name, sigma_hit=True), model_ok(name), ["sigma_hit"])
        for cid, v in [("0", 0), ("nan", math.nan), ("text", "abc")]:
            add(f"{name}/chunk_beams_{cid}", f"{name}(chunk_beams={v!r})", build(name, chunk_beams=v), model_ok(name),
                ["chunk_beams"])
    add("beam/w_rand_0_max_bin", "beam(w_rand=0, max_bin=0.1) (the log-space path)", build("beam", w_rand=0.0, max_bin=0.1),
        model_ok("beam"), ["w_rand"])
    add("beam/max_bin_range", "beam(max_bin=5.0) (the bin is the whole range)", build("beam", max_bin=5.0),
        model_ok("beam"), ["max_bin"])
    add("beam/max_bin_above_range", "beam(max_bin=7.0 > range_max 5)", build("beam", max_bin=7.0), model_ok("beam"),
        ["max_bin"])
    for name, p, vals in [("likelihood_field", "interpolation", ["cubic", None, 1]),
                          ("likelihood_field", "off_map", ["wrap", None]),
                          ("gbp", "distance", ["bogus", None]), ("gbp", "solver", ["bogus"]), ("gbp", "backend", ["bogus"]),
                          ("gbp", "moments", ["bogus", 3]), ("gbp", "outlier_method", ["bogus"]),
                          ("gbp", "outlier_test", ["bogus"]), ("gbp", "max_range_readings", ["bogus"]),
                          ("gbp", "dtype", ["float16", torch.float16, "abc", torch.int64]),
                          ("gbp", "nu", [0.0, 1.0, 3.5, math.nan, "abc"]),
                          ("gbp", "samples", [0, -1, 1.5, math.nan, "abc"]),
                          ("gbp", "chunk_size", [0, -1, math.nan]),
                          ("gbp", "max_work_bytes", [0, 1]),
                          ("gbp", "priors", [{"bogus": None}, "abc"]),
                          ("gbp", "seed", [-1, 1.5, "abc"])]:
        for v in vals:
            vid = (f"torch_{str(v)[6:]}" if isinstance(v, torch.dtype) else str(v)).replace(" ", "")
            truncated = (p in ("samples", "seed", "chunk_size", "max_work_bytes") and isinstance(v, float)
                         and math.isfinite(v) and not v.is_integer())
            add(f"{name}/{p}_{vid}", f"{name}({p}={v!r})" + (" (an integer setting)" if truncated else ""),
                build(name, **{p: v}), should_raise(f"{p}={v} silently truncated to {int(v)}") if truncated
                else model_ok(name), [p])
    for vid, v in [("zeros", (0.0, 0.0, 0.0)), ("neg", (-0.1, 0.0, 0.0)), ("nan", (math.nan, 0.0, 0.0)),
                   ("two", (0.1, 0.1)), ("text", "abc"), ("huge", (1e6, 1e6, 1.0)), ("inf", (0.0, 0.0, math.inf))]:
        add(f"gbp/sigma_x_{vid}", f"gbp(sigma_x={v!r})", build("gbp", sigma_x=v), model_ok("gbp"), ["sigma_x"])
    # the landmark model's detection settings and landmarks
    for cid, kw, names in [
        ("z_det_0", dict(z_det=0.0), ["z_det"]), ("z_det_neg", dict(z_det=-1.0), ["z_det"]),
        ("z_det_nan", dict(z_det=math.nan), ["z_det"]), ("z_det_above1", dict(z_det=1.5), ["z_det"]),
        ("z_det_no_r_max", dict(z_det=0.5), ["r_max"]),
        ("r_max_0", dict(z_det=0.5, r_max=0.0), ["r_max"]), ("r_max_nan", dict(z_det=0.5, r_max=math.nan), ["r_max"]),
        ("r_max_inf", dict(z_det=0.5, r_max=math.inf), ["r_max"]),
        ("no_signature_range", dict(z_det=0.5, r_max=10.0), ["signature_range"]),
        ("signature_range_inverted", dict(z_det=0.5, r_max=10.0, signature_range=(5.0, 1.0)), ["signature_range"]),
        ("signature_range_nan", dict(z_det=0.5, r_max=10.0, signature_range=(0.0, math.nan)), ["signature_range"]),
        ("signature_range_ok", dict(z_det=0.5, r_max=10.0, signature_range=(0.0, 10.0)), ["signature_range"]),
        ("z_det_tiny", dict(z_det=1e-30, r_max=10.0, signature_range=(0.0, 10.0)), ["z_det"]),
        ("landmarks_empty", dict(landmarks=torch.zeros(0, 3)), ["landmarks"]),
        ("landmarks_nan", dict(landmarks=torch.tensor([[0.0, math.nan, 1.0]] + LANDMARKS[1:].tolist())), ["landmarks"]),
        ("landmarks_4col", dict(landmarks=torch.zeros(4, 4)), ["landmarks"]),
        ("landmarks_2col", dict(landmarks=LANDMARKS[:, :2], sigma_s=None), ["landmarks"]),
        ("landmarks_list", dict(landmarks=LANDMARKS.tolist()), ["landmarks"]),
        ("landmarks_text", dict(landmarks="abc"), ["landmarks"]),
        ("landmarks_f16", dict(landmarks=LANDMARKS.half()), ["landmarks"]),
    ]:
        add(f"landmark/{cid}", f"landmark({', '.join(f'{k}=...' if k == 'landmarks' else f'{k}={v!r}' for k, v in kw.items())})"
            + (f" [{cid}]" if "landmarks" in kw else ""), build("landmark", **kw), model_ok("landmark"), names)
    # sensor offsets (every model)
    for name in MODELS:
        for vid, v in [("nan", [math.nan, 0.0, 0.0]), ("two", [0.1, 0.0]), ("text", "abc"), ("ok", [0.1, -0.05, 0.2])]:
            add(f"{name}/sensor_offset_{vid}", f"{name}(sensor_offset={v!r})", build(name, sensor_offset=v),
                model_ok(name), ["sensor_offset"])

    # setters after construction
    def set_then(name, setter):
        def run():
            m = make_model(name)
            setter(m)
            return m
        return run
    for cid, name, fn, names in [
        ("beam/set_sigma_nan", "beam", lambda m: setattr(m, "sigma_hit", math.nan), ["sigma_hit"]),
        ("beam/set_sigma_0", "beam", lambda m: setattr(m, "sigma_hit", 0.0), ["sigma_hit"]),
        ("beam/set_lambda_neg", "beam", lambda m: setattr(m, "lambda_short", -1.0), ["lambda_short"]),
        ("beam/set_weights_0", "beam", lambda m: m.set_weights(0, 0, 0, 0), ["weights"]),
        ("beam/set_weights_nan", "beam", lambda m: m.set_weights(math.nan, 0.1, 0.1, 0.1), ["weights"]),
        ("gbp/set_lengthscale_nan", "gbp", lambda m: m.set_hyperparameters(range_lengthscale=math.nan),
         ["range_lengthscale"]),
        ("gbp/set_noise_mean_inf", "gbp", lambda m: m.set_hyperparameters(noise_mean=math.inf), ["noise_mean"]),
        ("gbp/set_unknown", "gbp", lambda m: m.set_hyperparameters(bogus=1.0), ["bogus"]),
        ("gbp/set_sigma_x_text", "gbp", lambda m: m.set_hyperparameters(sigma_x="abc"), ["sigma_x"]),
        ("gbp/set_variance_floor_text", "gbp", lambda m: m.set_hyperparameters(variance_floor="abc"),
         ["variance_floor"]),
        ("gbp/set_range_offset_nan", "gbp", lambda m: m.set_hyperparameters(range_offset=math.nan), ["range_offset"]),
        ("gbp/set_outlier_probability_1", "gbp", lambda m: m.set_hyperparameters(outlier_probability=1.0),
         ["outlier_probability"]),
    ]:
        add(cid, f"{name} setter: {cid.split('/')[1].replace('_', ' ')}", built(set_then(name, fn), name), model_ok(name),
            names)

    # casters
    for cname in ("exact", "marching", "lut"):
        kw = {"theta_bins": 36} if cname == "lut" else {}
        for vid, v in BAD_NUMBERS:
            def run(cname=cname, v=v, kw=kw):
                c = make_caster(cname, grid(), v, **kw)
                return c.cast(poses3(), angles())

            def check(r, v=v):
                rm = float(v) if isinstance(v, float) else MAX_RANGE
                if math.isinf(rm):
                    if bool(torch.isnan(r).any()):
                        raise NonFinite(f"ranges: {int(torch.isnan(r).sum())} of {r.numel()} NaN")
                else:
                    finite(r, "ranges")
                need(bool(((r >= 0) & (r <= rm)).all()), "ranges outside [0, range_max]")
            add(f"caster_{cname}/range_max_{vid}", f"make_caster({cname!r}, grid, range_max={v!r})", run, check,
                ["range_max"])
    add("caster/unknown_name", "make_caster('bogus', ...)", lambda: make_caster("bogus", grid(), 5.0),
        should_raise("unknown caster"), ["bogus"])
    add("caster/no_range_max", "make_caster('exact', grid) without range_max", lambda: make_caster("exact", grid()),
        should_raise("no range_max"), ["range_max"])
    for vid, v in [("0", 0), ("neg", -4), ("1", 1), ("nan", math.nan), ("text", "abc")]:
        def run(v=v):
            return make_caster("lut", grid(), 5.0, theta_bins=v).cast(poses3(), angles())
        add(f"caster_lut/theta_bins_{vid}", f"make_caster('lut', theta_bins={v!r})", run,
            lambda r: (finite(r), need(bool(((r >= 0) & (r <= MAX_RANGE)).all()), "ranges outside [0, 5]")),
            ["theta_bins"])
    add("caster/grid_not_a_grid", "make_caster('exact', a tensor instead of a grid)",
        lambda: make_caster("exact", torch.zeros(10, 10), 5.0), should_raise("a tensor as grid"), ["grid"])
    add("beam/caster_not_a_caster", "BeamModel(caster='exact')", lambda: BeamModel("exact"),
        should_raise("a string as caster"), ["caster"])
    add("gbp/caster_not_a_caster", "GBPModel(caster=grid)", lambda: GBPModel(grid()), should_raise("a grid as caster"),
        ["caster"])
    add("landmark/sigma_r_tensor", "landmark(sigma_r=torch.tensor(0.05)) (valid)",
        build("landmark", sigma_r=torch.tensor(0.05)), model_ok("landmark"), ["sigma_r"])
    add("landmark/no_landmarks_kw", "LandmarkModel() without landmarks", lambda: LandmarkModel(),
        should_raise("no landmarks"), ["landmarks"])

    # fitting the beam model on odd data
    g = torch.Generator().manual_seed(SEED)
    expected = 0.2 + 4.5 * torch.rand(400, generator=g)
    measured = (expected + 0.05 * torch.randn(400, generator=g)).clamp(min=0.0)

    def fit_ok(res):
        need(isinstance(res, dict), f"returned {type(res).__name__}")
        vals = torch.tensor([float(res[k]) for k in ("w_hit", "w_short", "w_max", "w_rand", "sigma_hit",
                                                     "lambda_short")])
        finite(vals, "fitted parameters")
        need(abs(float(vals[:4].sum()) - 1.0) < 1e-6, f"weights sum to {float(vals[:4].sum())}")
        need(bool((vals[4:] > 0).all()), "sigma_hit / lambda_short not positive")
    nanm = measured.clone()
    nanm[::7] = math.nan
    for cid, args, names in [
        ("clean", (measured, expected, 5.0), ["measured"]),
        ("nan_measured", (nanm, expected, 5.0), ["measured"]),
        ("all_nan", (torch.full((400,), math.nan), expected, 5.0), ["measured", "no valid"]),
        ("nan_expected", (measured, torch.where(torch.arange(400) % 5 == 0, torch.tensor(math.nan), expected), 5.0),
         ["expected"]),
        ("length_mismatch", (measured, expected[:300], 5.0), ["measured", "expected"]),
        ("range_max_0", (measured, expected, 0.0), ["range_max"]),
        ("range_max_nan", (measured, expected, math.nan), ["range_max"]),
        ("empty", (torch.zeros(0), torch.zeros(0), 5.0), ["measured", "empty", "no valid"]),
        ("all_max", (torch.full((400,), math.inf), expected, 5.0), ["measured"]),
        ("constant", (torch.full((400,), 2.0), torch.full((400,), 2.0), 5.0), ["measured"]),
    ]:
        add(f"fit_beam/{cid}", f"fit_beam_model on {cid.replace('_', ' ')} data",
            lambda args=args: fit_beam_model(*args, iters=50), fit_ok, names)
    return cases


# ================================================================================ family: filters
def _stub_model_class():
    """A measurement model (a subclass of gbptorch's MeasurementModel) whose log-likelihood of
    pose ``i`` is ``f(poses)``: the same numbers for a point and for a histogram cell."""
    from gbptorch.models import MeasurementModel

    class StubModel(MeasurementModel):
        def __init__(self, f):
            super().__init__()
            self.f = f

        def log_likelihood(self, scan, poses):
            return self.f(poses)

        def region_log_likelihood(self, scan, poses, extent, samples=32, generator=None, region="uniform"):
            return self.f(poses)
    return cached("stub_cls", lambda: StubModel)


def stub(f):
    return _stub_model_class()(f)


def zeros_ll(poses):
    return torch.zeros(poses.shape[0], dtype=poses.dtype)


def _room():
    from gbptorch.maps.synthetic import rectangular_room
    return cached("room", lambda: rectangular_room(6.0, 4.0, resolution=0.05))


def new_pf(n: int = 50, f=zeros_ll, grid_=None, **kw):
    from gbptorch.filters import ParticleFilter
    from gbptorch.motion import OdometryMotionModel
    pf = ParticleFilter(stub(f), kw.pop("motion", OdometryMotionModel()), n, generator=torch.Generator().manual_seed(SEED),
                        grid=grid_, **kw)
    pf.initialize_gaussian([2.0, 2.0, 0.3], [0.1, 0.1, 0.01])
    return pf


def new_hf(f=zeros_ll, motion=None, **kw):
    from gbptorch.filters import HistogramFilter
    from gbptorch.motion import OdometryMotionModel
    hf = HistogramFilter(stub(f), motion or OdometryMotionModel(0.01, 0.01, 0.01, 0.01), _room(),
                         **{"cell_size": 0.5, "heading_bins": 8, "samples": 2, **kw},
                         generator=torch.Generator().manual_seed(SEED))
    hf.initialize_gaussian(torch.tensor([2.0, 2.0, 0.3]), std=(0.5, 0.5, 0.5))
    return hf


def new_kf(kind: str = "ekf", **kw):
    from gbptorch.filters import ExtendedKalmanFilter, UnscentedKalmanFilter
    from gbptorch.motion import OdometryMotionModel
    cls = ExtendedKalmanFilter if kind == "ekf" else UnscentedKalmanFilter
    f = cls(model("landmark"), OdometryMotionModel(), **kw)
    f.initialize_gaussian([1.1, 1.0, 0.4], [0.01, 0.01, 0.01])
    return f


def pf_ok(pf) -> None:
    p = pf.particles
    finite(p, "particles")
    need(p.dim() == 2 and p.shape[1] == 3 and p.shape[0] >= 1, f"particles shape {tuple(p.shape)}")
    w = pf.weights.double()
    finite(w, "weights")
    need(abs(float(w.sum()) - 1.0) < 1e-6, f"weights sum to {float(w.sum())}")
    ess = pf.ess()
    need(1.0 - 1e-9 <= ess <= pf.num_particles + 1e-9, f"ESS {ess} outside [1, {pf.num_particles}]")


def hf_ok(hf) -> None:
    p = hf.probabilities()
    finite(p, "belief")
    need(abs(float(p.double().sum()) - 1.0) < 1e-6, f"belief sums to {float(p.double().sum())}")
    need(float(p[:, ~hf.free].sum()) == 0.0, "belief on non-free cells")


def kf_ok(f) -> None:
    mean, cov = f.estimate()
    finite(mean, "mean")
    finite(cov, "cov")
    c = cov.reshape(-1, 3, 3).double()
    need(bool(((c - c.transpose(-1, -2)).abs() <= 1e-9 * (1 + c.abs().amax())).all()), "cov not symmetric")
    need(float(torch.linalg.eigvalsh(0.5 * (c + c.transpose(-1, -2))).min()) >= -1e-9 * (1 + float(c.abs().max())),
         "cov not positive semi-definite")


FILTER_OK = {"pf": pf_ok, "hf": hf_ok, "ekf": kf_ok, "ukf": kf_ok}


def reference_weights(log_w0: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    v = values.to(torch.float64)
    v = torch.where(torch.isfinite(v) | torch.isneginf(v), v, torch.full_like(v, -math.inf))
    if not bool(torch.isfinite(v).any()):
        return None
    return torch.softmax(log_w0.to(torch.float64) + v, 0)


def filters_cases() -> list[Case]:
    from gbptorch.filters.resampling import effective_sample_size, normalize_log_weights, resample
    from gbptorch.motion import OdometryMotionModel
    cases: list[Case] = []

    def add(cid, desc, run, check, names, errors=()):
        cases.append(Case("filters", f"filters/{cid}", desc, run, check, names, errors))

    makers = {"pf": lambda: new_pf(), "hf": lambda: new_hf(), "ekf": lambda: new_kf("ekf"), "ukf": lambda: new_kf("ukf")}

    # --- odometry
    bad_odom = [("nan", [math.nan, 0.0, 0.0]), ("inf", [0.0, math.inf, 0.0]), ("neginf", [0.0, 0.0, -math.inf]),
                ("1e30", [1e30, 0.0, 0.0]), ("2e6", [0.0, -2e6, 0.0]), ("text", "abc"), ("none", None),
                ("two", [0.1, 0.2]), ("bool", [True, False, True])]
    good = [0.5, 0.5, 0.1]
    for fk, make in makers.items():
        for which in ("odom_prev", "odom_now"):
            for vid, v in bad_odom:
                def run(make=make, which=which, v=v):
                    f = make()
                    args = {"odom_prev": torch.tensor(good), "odom_now": torch.tensor(good) + 0.1}
                    args[which] = v
                    f.predict(**args)
                    return f
                add(f"{fk}/{which}_{vid}", f"{fk}.predict with {which} = {v!r}", run,
                    should_raise(f"{which} {v!r}"), [which])
        for vid, prev, now in [("list", [0.5, 0.5, 0.1], [0.7, 0.5, 0.1]),
                               ("numpy", np.array([0.5, 0.5, 0.1]), np.array([0.6, 0.55, 0.2])),
                               ("int", [0, 0, 0], [1, 0, 0]),
                               ("large_plausible", [5e5, -3e5, 100.0], [5e5 + 0.2, -3e5, 100.1]),
                               ("zero_motion", [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]),
                               ("backwards", [1.0, 1.0, 0.0], [0.7, 1.0, 0.0])]:
            def run(make=make, prev=prev, now=now):
                f = make()
                f.predict(prev, now)
                return f
            add(f"{fk}/odom_{vid}", f"{fk}.predict with {vid.replace('_', ' ')} odometry (valid)", run, FILTER_OK[fk],
                ["odom"])

    # --- initial beliefs
    bad_means = [("nan", [math.nan, 0.0, 0.0]), ("inf", [0.0, 0.0, math.inf]), ("two", [0.0, 0.0]),
                 ("text", "abc"), ("none", None)]
    bad_covs = [("nan_var", [0.1, math.nan, 0.1]), ("neg_var", [0.1, -0.1, 0.1]),
                ("indefinite", [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                ("asymmetric", [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                ("inf", [[1.0, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, 1.0]]),
                ("shape_2x2", [[1.0, 0.0], [0.0, 1.0]]), ("text", "abc"), ("none", None)]
    ok_covs = [("semidefinite", [[0.04, 0.04, 0.0], [0.04, 0.04, 0.0], [0.0, 0.0, 0.0]]), ("zero", [0.0, 0.0, 0.0]),
               ("huge", [1e6, 1e6, 1e6]), ("tiny", [1e-300, 1e-300, 1e-300])]
    for fk, make in makers.items():
        for vid, m in bad_means:
            add(f"{fk}/init_mean_{vid}", f"{fk}.initialize_gaussian(mean={m!r})",
                lambda make=make, m=m: make().initialize_gaussian(m, [0.1, 0.1, 0.1]), should_raise(f"mean {m!r}"),
                ["mean"])
        for vid, c in bad_covs:
            add(f"{fk}/init_cov_{vid}", f"{fk}.initialize_gaussian(cov={c!r})",
                lambda make=make, c=c: make().initialize_gaussian([2.0, 2.0, 0.0], c), should_raise(f"cov {c!r}"),
                ["cov"])
        for vid, c in ok_covs:
            def run(make=make, c=c):
                f = make()
                f.initialize_gaussian([2.0, 2.0, 0.3], c)
                return f
            add(f"{fk}/init_cov_{vid}", f"{fk}.initialize_gaussian(cov={vid}) (valid)", run, FILTER_OK[fk], ["cov"])
    add("hf/init_std_neg", "hf.initialize_gaussian(std=(-1, 1, 1))",
        lambda: new_hf().initialize_gaussian([2.0, 2.0, 0.0], std=(-1.0, 1.0, 1.0)), should_raise("negative std"),
        ["std"])
    add("hf/init_both", "hf.initialize_gaussian(cov and std)",
        lambda: new_hf().initialize_gaussian([2.0, 2.0, 0.0], [0.1] * 3, std=(1.0, 1.0, 1.0)),
        should_raise("cov and std"), ["cov", "std"])
    add("hf/init_mean_off_map", "hf.initialize_gaussian(mean 100 m off the map, std 0.1): no mass on the grid",
        lambda: (lambda f: (f.initialize_gaussian([100.0, 100.0, 0.0], std=(0.1, 0.1, 0.1)), f)[1])(new_hf()),
        hf_ok, ["mean"])
    add("pf/init_mean_off_map", "pf.initialize_gaussian(mean 1e5 m off the map) (valid: no map needed)",
        lambda: (lambda f: (f.initialize_gaussian([1e5, 1e5, 0.0], [0.1] * 3), f)[1])(new_pf()), pf_ok, ["mean"])

    # --- log-likelihoods injected through the stub model
    n = 60

    def spread(base, scale=6.0):
        return base + scale * torch.rand(n, generator=torch.Generator().manual_seed(SEED + 2), dtype=torch.float64)

    mixed = spread(-3.0)
    mixed[::7] = math.inf
    mixed[3::11] = math.nan
    mixed[5::13] = -math.inf
    injected = [
        ("all_posinf", torch.full((n,), math.inf, dtype=torch.float64)),
        ("all_nan", torch.full((n,), math.nan, dtype=torch.float64)),
        ("all_neginf", torch.full((n,), -math.inf, dtype=torch.float64)),
        ("minus_1e8", spread(-1e8)), ("minus_1e30", spread(-1e30)), ("plus_1e30", spread(1e30)),
        ("huge_spread", torch.cat([spread(1e30)[: n // 2], spread(-1e30)[n // 2:]])),
        ("mixed_invalid", mixed), ("float16", spread(-3.0).half()), ("float32_minus_1e7", spread(-1e7).float()),
        ("one_valid", torch.where(torch.arange(n) == 17, torch.tensor(-5.0, dtype=torch.float64),
                                  torch.tensor(math.nan, dtype=torch.float64))),
        ("int64", torch.arange(n) % 5 - 10),
        ("requires_grad", spread(-3.0).requires_grad_(True)),
    ]
    for vid, values in injected:
        def run_pf(values=values):
            pf = new_pf(n, f=lambda poses, values=values: values.clone() if not values.requires_grad else values * 1.0,
                        ess_threshold=0.0)
            pf.log_weights = torch.log(torch.linspace(0.5, 1.5, n))
            prior = normalize_log_weights(pf.log_weights.double())
            info = pf.update(None, resample_if_needed=False)
            return pf, prior, info

        def check_pf(v, values=values):
            pf, prior, info = v
            pf_ok(pf)
            ref = reference_weights(prior, values.detach())
            if ref is None:
                need(info.reinitialized, "no valid weight left but not re-initialised")
                close(pf.weights, torch.full((n,), 1.0 / n), "uniform after re-initialisation", 0, 1e-6)
            else:
                need(not info.reinitialized, "re-initialised although a weight was valid")
                close(pf.weights.double(), ref, "vs the float64 posterior", 0, 1e-6)
        add(f"pf/ll_{vid}", f"pf.update with injected log-likelihoods: {vid.replace('_', ' ')}", run_pf, check_pf,
            ["log_likelihood"])

        def run_hf(values=values):
            def f(poses, values=values):
                k = poses.shape[0]
                idx = torch.arange(k) % n
                out = values.detach()[idx]
                return out.requires_grad_(True) if values.requires_grad else out
            hf = new_hf(f)
            prior = hf.log_belief.reshape(-1).clone()
            info = hf.update(None)
            return hf, prior, info, f

        def check_hf(v, values=values):
            hf, prior, info, f = v
            hf_ok(hf)
            ll_cells = f(hf.cell_poses()).detach()
            ref = reference_weights(prior, ll_cells)
            if ref is not None and float(ref.sum()) > 0 and not info.reinitialized:
                close(hf.probabilities().reshape(-1).double(), ref, "vs the float64 posterior", 0, 1e-6)
            elif ref is not None:
                raise Wrong("re-initialised although a cell was valid")
        add(f"hf/ll_{vid}", f"hf.update with injected log-likelihoods: {vid.replace('_', ' ')}", run_hf, check_hf,
            ["log_likelihood"])
    for vid, f in [("short", lambda p: torch.zeros(p.shape[0] - 1)), ("column", lambda p: torch.zeros(p.shape[0], 1)),
                   ("list", lambda p: [0.0] * p.shape[0]), ("scalar", lambda p: torch.tensor(0.0))]:
        add(f"pf/ll_shape_{vid}", f"pf.update with a model that returns a {vid} log-likelihood",
            lambda f=f: new_pf(20, f=f).update(None), should_raise(f"a {vid} log-likelihood"),
            ["log_likelihood", "shape"])
        add(f"hf/ll_shape_{vid}", f"hf.update with a model that returns a {vid} log-likelihood",
            lambda f=f: new_hf(f).update(None), should_raise(f"a {vid} log-likelihood"), ["log_likelihood", "shape"])

    # --- particle counts, particles and weights
    for vid, v in [("0", 0), ("neg", -5), ("float", 2.5), ("bool", True), ("text", "abc"), ("none", None)]:
        add(f"pf/num_particles_{vid}", f"ParticleFilter(num_particles={v!r})",
            lambda v=v: new_pf(v), pf_ok if vid == "bool" else should_raise(f"num_particles {v!r}"),
            ["num_particles"])
    add("pf/num_particles_1", "ParticleFilter(num_particles=1) (valid)",
        lambda: (lambda pf: (pf.update(None), pf)[1])(new_pf(1)), pf_ok, ["num_particles"])
    add("pf/num_particles_200k", "ParticleFilter(num_particles=200000) (valid)",
        lambda: (lambda pf: (pf.update(None), pf)[1])(new_pf(200_000)), pf_ok, ["num_particles"])
    add("pf/initialize_empty", "pf.initialize(particles (0, 3))", lambda: new_pf().initialize(torch.zeros(0, 3)),
        should_raise("zero particles"), ["particles"])
    add("pf/set_particles_empty", "pf.particles = (0, 3)", lambda: setattr(new_pf(), "particles", torch.zeros(0, 3)),
        should_raise("zero particles"), ["particles"])
    add("pf/initialize_nan", "pf.initialize(NaN particles)",
        lambda: new_pf().initialize(torch.full((5, 3), math.nan)), should_raise("NaN particles"), ["particles"])
    add("pf/initialize_shape", "pf.initialize(particles (5, 2))", lambda: new_pf().initialize(torch.zeros(5, 2)),
        should_raise("(5, 2) particles"), ["particles"])
    for vid, lw in [("all_neginf", torch.full((5,), -math.inf)), ("all_nan", torch.full((5,), math.nan)),
                    ("one_posinf", torch.tensor([0.0, math.inf, 0.0, 0.0, 0.0])),
                    ("minus_1e30", torch.tensor([-1e30, -1e30 + 1e24, -1e30, -1e30, -1e30]))]:
        def run(lw=lw):
            pf = new_pf()
            pf.initialize(torch.zeros(5, 3) + torch.arange(5.0)[:, None], lw)
            pf.update(None, resample_if_needed=False)
            pf.resample()
            return pf
        add(f"pf/initial_weights_{vid}", f"pf.initialize(particles, log_weights {vid.replace('_', ' ')}) then update, "
            "resample", run, pf_ok, ["log_weights"])
    add("pf/initial_weights_shape", "pf.initialize(5 particles, 4 log-weights)",
        lambda: new_pf().initialize(torch.zeros(5, 3), torch.zeros(4)), should_raise("4 weights for 5"),
        ["log_weights"])
    for vid, lw in [("all_neginf", torch.full((6,), -math.inf)), ("all_nan", torch.full((6,), math.nan)),
                    ("empty", torch.zeros(0))]:
        add(f"resample/{vid}", f"resample(log-weights {vid.replace('_', ' ')})",
            lambda lw=lw: resample(lw, "systematic", 6, torch.Generator().manual_seed(SEED)),
            lambda idx: need(idx.shape == (6,) and bool(((idx >= 0) & (idx < 6)).all()), f"indices {idx.tolist()}"),
            ["log_weights"])
        add(f"ess/{vid}", f"effective_sample_size(log-weights {vid.replace('_', ' ')})",
            lambda lw=lw: effective_sample_size(lw),
            lambda e, lw=lw: (finite(e), need(1.0 <= float(e) <= max(lw.numel(), 1), f"ESS {float(e)}")),
            ["log_weights"])
    add("resample/bogus_method", "resample(method='bogus')", lambda: resample(torch.zeros(4), "bogus"),
        should_raise("bogus"), ["bogus"])
    add("resample/n_0", "resample(n=0)", lambda: resample(torch.zeros(4), "systematic", 0), lambda idx: need(
        idx.numel() == 0, f"{idx.numel()} indices"), ["n must", "n="])
    add("resample/n_neg", "resample(n=-3)", lambda: resample(torch.zeros(4), "systematic", -3),
        should_raise("n=-3"), ["n must", "n="])

    # --- particle filter settings
    room = _room()
    for cid, kw, names in [
        ("ess_nan", dict(ess_threshold=math.nan), ["ess_threshold"]),
        ("ess_1.5", dict(ess_threshold=1.5), ["ess_threshold"]),
        ("resampling_bogus", dict(resampling="bogus"), ["bogus", "resampling"]),
        ("augmented_0", dict(augmented=(0.0, 0.1), grid_=room), ["augmented"]),
        ("augmented_nan", dict(augmented=(math.nan, 0.1), grid_=room), ["augmented"]),
        ("augmented_one", dict(augmented=(0.1,), grid_=room), ["augmented"]),
        ("augmented_no_grid", dict(augmented=(0.001, 0.1)), ["grid"]),
        ("map_prior_bogus", dict(map_prior="bogus", grid_=room), ["map_prior"]),
        ("map_prior_no_grid", dict(map_prior="occupied"), ["grid"]),
        ("dtype_float16", dict(dtype=torch.float16), ["dtype"]),
        ("dtype_int64", dict(dtype=torch.int64), ["dtype"]),
        ("device_bogus", dict(device="gpu0"), ["device", "gpu0"]),
    ]:
        add(f"pf/{cid}", f"ParticleFilter({', '.join(f'{k}={v!r}' for k, v in kw.items() if k != 'grid_')})",
            lambda kw=kw: (lambda pf: (pf.update(None), pf)[1])(new_pf(**kw)), should_raise(cid), names)
    for cid, clearance in [("clearance_nan", math.nan), ("clearance_neg", -1.0), ("clearance_huge", 1e6)]:
        def run(clearance=clearance):
            pf = new_pf(grid_=room, clearance=clearance)
            pf.initialize_global()
            return pf

        def check(pf, clearance=clearance):
            pf_ok(pf)
            state = room.state_at(pf.particles[:, :2])
            need(bool((state == 0).all()), "particles outside free space")
        add(f"pf/{cid}", f"ParticleFilter(clearance={clearance}) then initialize_global", run,
            check if clearance != 1e6 else should_raise("no free pose is 1e6 m from the walls"), ["clearance"])
    add("pf/initialize_global_no_grid", "pf.initialize_global() without a grid", lambda: new_pf().initialize_global(),
        should_raise("no grid"), ["grid"])
    add("pf/map_prior_all_ruled_out", "map_prior='not_free' with every particle outside the map",
        lambda: (lambda pf: (pf.initialize(torch.full((30, 3), 100.0)), pf.update(None), pf)[2])(
            new_pf(30, grid_=room, map_prior="not_free")), pf_ok, ["map_prior"])

    # --- KLD settings
    for cid, kld, names in [
        ("epsilon_nan", dict(epsilon=math.nan), ["epsilon"]), ("epsilon_0", dict(epsilon=0.0), ["epsilon"]),
        ("epsilon_neg", dict(epsilon=-0.1), ["epsilon"]), ("z_nan", dict(z=math.nan), ["z"]),
        ("z_neg", dict(z=-1.0), ["z"]), ("bin_0", dict(bin_size=(0.5, 0.0, 0.1)), ["bin_size"]),
        ("bin_nan", dict(bin_size=(0.5, math.nan, 0.1)), ["bin_size"]), ("bin_two", dict(bin_size=(0.5, 0.5)), ["bin_size"]),
        ("bin_text", dict(bin_size="abc"), ["bin_size"]), ("max_float", dict(max_particles=200.5), ["max_particles"]),
        ("max_nan", dict(max_particles=math.nan), ["max_particles"]), ("min_bool", dict(min_particles=True), ["min_particles"]),
        ("min_neg", dict(min_particles=-1), ["min_particles"]), ("min_above_max", dict(min_particles=500, max_particles=100),
                                                                    ["min_particles"]),
        ("unknown_key", dict(epsilom=0.05), ["epsilom"]), ("epsilon_text", dict(epsilon="abc"), ["epsilon"]),
    ]:
        add(f"pf/kld_{cid}", f"ParticleFilter(kld={kld!r})", lambda kld=kld: new_pf(300, kld=kld),
            should_raise(cid), names)
    add("pf/kld_not_a_dict", "ParticleFilter(kld='abc')", lambda: new_pf(300, kld="abc"), should_raise("kld='abc'"),
        ["kld"])
    for cid, kld in [("defaults", {}), ("list_empty", []), ("small", dict(min_particles=2, epsilon=0.5))]:
        def run(kld=kld):
            pf = new_pf(300, kld=kld)
            pf.update(None)
            return pf

        def check(pf):
            pf_ok(pf)
            need(pf.kld.min_particles <= pf.num_particles <= pf.kld.max_particles,
                 f"{pf.num_particles} particles outside [{pf.kld.min_particles}, {pf.kld.max_particles}]")
        add(f"pf/kld_{cid}", f"ParticleFilter(kld={kld!r}) then a resampling update (valid)", run, check, ["kld"])

    # --- motion models
    for cid, kw, names in [("alpha_nan", dict(alpha1=math.nan), ["alpha"]), ("alpha_neg", dict(alpha2=-1.0), ["alpha"]),
                           ("alpha_inf", dict(alpha3=math.inf), ["alpha"]), ("alpha_text", dict(alpha4="abc"), ["alpha"]),
                           ("eps_neg", dict(eps=-1.0), ["eps"]), ("min_var_neg", dict(min_var=-1.0), ["min_var"])]:
        add(f"motion/{cid}", f"OdometryMotionModel({kw})", lambda kw=kw: OdometryMotionModel(**kw),
            should_raise(str(kw)), names)
    for cid, kw in [("eps_nan", dict(eps=math.nan)), ("min_var_nan", dict(min_var=math.nan)),
                    ("min_var_inf", dict(min_var=math.inf)), ("alpha_huge", dict(alpha1=1e12, alpha3=1e12)),
                    ("eps_inf", dict(eps=math.inf))]:
        def run(kw=kw):
            pf = new_pf(motion=OdometryMotionModel(**kw))
            pf.predict(torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.3, 0.1, 0.2]))
            return pf
        add(f"motion/{cid}_pf", f"OdometryMotionModel({kw}) in a particle filter predict", run, pf_ok,
            list(kw))

    # --- histogram filter settings and motions
    for cid, kw, names in [("cell_0", dict(cell_size=0.0), ["cell_size"]), ("cell_neg", dict(cell_size=-1.0), ["cell_size"]),
                           ("cell_nan", dict(cell_size=math.nan), ["cell_size"]),
                           ("cell_inf", dict(cell_size=math.inf), ["cell_size"]),
                           ("cell_huge", dict(cell_size=100.0), ["cell_size"]),
                           ("heading_0", dict(heading_bins=0), ["heading_bins"]),
                           ("heading_float", dict(heading_bins=2.5), ["heading_bins"]),
                           ("samples_0", dict(samples=0), ["samples"]),
                           ("threshold_1", dict(belief_threshold=1.0), ["belief_threshold"]),
                           ("threshold_nan", dict(belief_threshold=math.nan), ["belief_threshold"]),
                           ("bounds_inverted", dict(bounds=(5.0, 1.0, 0.0, 4.0)), ["bounds"]),
                           ("bounds_off_map", dict(bounds=(100.0, 110.0, 100.0, 110.0)), ["bounds"]),
                           ("bounds_nan", dict(bounds=(0.0, math.nan, 0.0, 4.0)), ["bounds"]),
                           ("bounds_two", dict(bounds=(0.0, 4.0)), ["bounds"]),
                           ("chunk_0", dict(chunk_size=0), ["chunk_size"])]:
        add(f"hf/{cid}", f"HistogramFilter({kw}) then an update",
            lambda kw=kw: (lambda hf: (hf.update(None), hf)[1])(new_hf(**kw)), should_raise(str(kw)), names)
    add("hf/heading_1", "HistogramFilter(heading_bins=1) then predict and update (valid)",
        lambda: (lambda hf: (hf.predict([0.0, 0.0, 0.0], [0.3, 0.0, 0.5]), hf.update(None), hf)[2])(
            new_hf(heading_bins=1)), hf_ok, ["heading_bins"])
    for cid, prev, now, alphas in [
        ("trans_50m", [0.0, 0.0, 0.0], [50.0, 0.0, 0.0], None), ("trans_9e5", [0.0, 0.0, 0.0], [9e5, 0.0, 0.0], None),
        ("rot_1e5", [0.0, 0.0, 0.0], [0.0, 0.0, 1e5], None), ("tiny", [0.0, 0.0, 0.0], [1e-12, 0.0, 1e-12], None),
        ("rot_pi", [0.0, 0.0, 0.0], [0.0, 0.0, math.pi], None), ("backwards", [1.0, 1.0, 0.0], [0.5, 1.0, 0.0], None),
        ("alpha3_1e12", [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], (0.01, 0.01, 1e12, 0.01)),
        ("alpha1_1e12", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], (1e12, 0.01, 0.01, 0.01)),
        ("alphas_0", [0.0, 0.0, 0.0], [0.3, 0.2, 0.4], (0.0, 0.0, 0.0, 0.0)),
        ("trans_1e5_noisy", [0.0, 0.0, 0.0], [1e5, 0.0, 0.0], (1.0, 1.0, 1.0, 1.0)),
    ]:
        def run(prev=prev, now=now, alphas=alphas):
            hf = new_hf(motion=OdometryMotionModel(*alphas) if alphas else None)
            hf.predict(prev, now)
            return hf
        add(f"hf/predict_{cid}", f"hf.predict: {cid.replace('_', ' ')} motion", run, hf_ok, ["odom"])

    # --- Kalman filters
    from gbptorch.filters import ExtendedKalmanFilter, UnscentedKalmanFilter
    from gbptorch.models import LandmarkObservation
    o = landmark_obs()
    for fk in ("ekf", "ukf"):
        cls = ExtendedKalmanFilter if fk == "ekf" else UnscentedKalmanFilter
        add(f"{fk}/update_before_init", f"{fk}.update before initialize_gaussian",
            lambda cls=cls: cls(model("landmark"), OdometryMotionModel()).update(o), should_raise("uninitialised"),
            ["initialize_gaussian"], errors=(RuntimeError,))
        add(f"{fk}/initialize_uniform", f"{fk}.initialize_uniform (not representable)",
            lambda fk=fk: new_kf(fk).initialize_uniform(), should_raise("uniform Gaussian"), ["initialize_gaussian"],
            errors=(NotImplementedError,))
        for vid, v in [("0", 0), ("neg", -1), ("bool", True), ("float", 2.5)]:
            add(f"{fk}/num_runs_{vid}", f"{cls.__name__}(num_runs={v!r})",
                lambda cls=cls, v=v: cls(model("landmark"), OdometryMotionModel(), num_runs=v),
                should_raise(f"num_runs {v!r}"), ["num_runs"])
        add(f"{fk}/beam_model", f"{cls.__name__}(a BeamModel)", lambda cls=cls: cls(model("beam"), OdometryMotionModel()),
            should_raise("a beam model"), ["LandmarkModel"])
        add(f"{fk}/z_det_model", f"{cls.__name__}(a landmark model with z_det 0.5)",
            lambda cls=cls: cls(make_model("landmark", z_det=0.5, r_max=10.0, signature_range=(0.0, 10.0)),
                                OdometryMotionModel()), should_raise("z_det < 1"), ["z_det"])
        add(f"{fk}/update_laser_scan", f"{fk}.update(a LaserScan)", lambda fk=fk: new_kf(fk).update(clean_scan()),
            should_raise("a LaserScan"), ["LandmarkObservation"])
        for vid, edit in [("range_nan", ("ranges", 1, math.nan)), ("bearing_inf", ("bearings", 2, math.inf)),
                          ("corr_minus1", ("correspondences", 0, -1))]:
            def run(fk=fk, edit=edit):
                d = dict(ranges=o.ranges.clone(), bearings=o.bearings.clone(), correspondences=o.correspondences.clone(),
                         signatures=o.signatures.clone())
                d[edit[0]][edit[1]] = edit[2]
                f = new_kf(fk)
                f.update(LandmarkObservation(**d))
                ref = new_kf(fk)
                keep = torch.tensor([j for j in range(4) if j != edit[1]])
                ref.update(o.select(keep))
                return f, ref

            def check(v):
                f, ref = v
                kf_ok(f)
                close(f.estimate()[0], ref.estimate()[0], "vs the observation without it", 1e-6, 1e-6)
            add(f"{fk}/obs_{vid}", f"{fk}.update with {vid.replace('_', ' ')} (ignored): same as without it", run, check,
                ["obs"])
        add(f"{fk}/obs_corr_99", f"{fk}.update with correspondence 99",
            lambda fk=fk: new_kf(fk).update(LandmarkObservation(o.ranges, o.bearings, torch.tensor([0, 1, 99, 3]),
                                                                o.signatures)), should_raise("correspondence 99"),
            ["correspondence"])
        add(f"{fk}/run_lengths", f"{fk}.run with 3 odometry poses and 2 observations",
            lambda fk=fk: new_kf(fk).run(torch.zeros(3, 3), [o, o]), should_raise("3 vs 2"), ["observation", "odometry"])
    for fk in ("ukf",):
        for vid, kw in [("alpha_0", dict(alpha=0.0)), ("alpha_nan", dict(alpha=math.nan)), ("kappa_neg", dict(kappa=-3.0))]:
            add(f"{fk}/{vid}", f"UnscentedKalmanFilter({kw})", lambda kw=kw: new_kf("ukf", **kw),
                should_raise(str(kw)), list(kw))

    # --- estimates and runs
    for fk in ("pf", "hf", "ekf"):
        for vid, r in [("nan", math.nan), ("neg", -1.0), ("inf", math.inf)]:
            def check(v, r=r):
                need(isinstance(v, float) or torch.as_tensor(v).numel() == 1, f"returned {v!r}")
                v = float(v)
                need(0.0 <= v <= 1.0 + 1e-9, f"fraction {v}")
                if r == -1.0:
                    need(v == 0.0, f"fraction {v} within a negative radius")
                if r == math.inf:
                    need(abs(v - 1.0) < 1e-6, f"fraction {v} within an infinite radius")
            add(f"{fk}/fraction_within_{vid}", f"{fk}.fraction_within(radius={r})",
                lambda fk=fk, r=r: makers[fk]().fraction_within(torch.tensor([2.0, 2.0, 0.0]), r),
                check if vid != "nan" else should_raise("radius nan"), ["radius"])
    add("pf/run_lengths", "pf.run with 3 odometry poses and 2 scans",
        lambda: new_pf().run(torch.zeros(3, 3), [None, None]), should_raise("3 vs 2"), ["scans", "odometry"])
    add("pf/run_index_out_of_range", "pf.run(index=[0, 5]) with 3 steps",
        lambda: new_pf().run(torch.zeros(3, 3), [None] * 3, index=[0, 5]), should_raise("index 5 of 3"), ["index"])
    add("hf/run_lengths", "hf.run with 3 odometry poses and 2 scans",
        lambda: new_hf().run(torch.zeros(3, 3), [None, None]), should_raise("3 vs 2"), ["scans", "odometry"])
    return cases


# ================================================================================ family: gbp_io
def gbp_io_cases() -> list[Case]:
    from gbptorch.models import GBPModel
    cases: list[Case] = []

    def add(cid, desc, run, check, names, all_names=False):
        cases.append(Case("gbp_io", f"gbp_io/{cid}", desc, run, check, names, all_names=all_names))

    def original():
        return cached("gbp_io_model", lambda: make_model(
            "gbp", outlier_probability=0.05, hyperparameters=dict(range_lengthscale=0.3, noise_mean=-5.0),
            sigma_x=(0.04, 0.03, 0.02)))

    def saved_bytes() -> bytes:
        def build():
            p = _tmpdir() / "orig.json"
            original().save(p)
            return p.read_bytes()
        return cached("gbp_io_bytes", build)

    def write(name: str, data: bytes) -> Path:
        p = _tmpdir() / name
        p.write_bytes(data)
        return p

    def same_model(m):
        need(isinstance(m, GBPModel), f"returned {type(m).__name__}")
        a, b = m.hyperparameters(), original().hyperparameters()
        need(a == b, f"hyper-parameters changed: {[k for k in a if a[k] != b.get(k)]}")
        close(ll(m, clean_scan(), poses3()), ll(original(), clean_scan(), poses3()), "log-likelihoods", 0, 0)

    def load(name: str, data: bytes, **kw):
        return lambda: GBPModel.load(write(name, data), caster(), **kw)

    def body() -> dict:
        return json.loads(saved_bytes())

    def unsigned(edit) -> bytes:
        b = body()
        b.pop("checksum", None)
        edit(b)
        return json.dumps(b).encode()

    def resigned(edit) -> bytes:
        """The saved body edited, with the checksum recomputed: the loader's field checks."""
        from gbptorch.models.gbp.io import _checksum
        b = body()
        b.pop("checksum", None)
        edit(b)
        b["checksum"] = _checksum(b)
        return json.dumps(b).encode()

    add("clean", "save then load: same hyper-parameters and log-likelihoods", load("clean.json", saved_bytes()),
        same_model, ["clean.json"])
    add("missing", "load a file that does not exist", lambda: GBPModel.load(_tmpdir() / "gone.json", caster()),
        should_raise("missing file"), ["gone.json"])
    add("directory", "load a folder", lambda: GBPModel.load(_tmpdir(), caster()), should_raise("a folder"),
        ["<tmp>"])
    for cid, data in [("empty", b""), ("text", b"hello, I am not a model\n"), ("json_list", b"[1, 2, 3]"),
                      ("json_empty", b"{}"), ("json_null", b"null"),
                      ("format_only", json.dumps({"format": "gbptorch.GBPModel", "version": 2}).encode()),
                      ("version_99", json.dumps(dict(json.loads(b"{}"), format="gbptorch.GBPModel", version=99)).encode()),
                      ("utf16", saved_bytes().decode().encode("utf-16")),
                      ("bom", b"\xef\xbb\xbf" + saved_bytes()), ("gzip", gzip.compress(saved_bytes())),
                      ("trailing_garbage", saved_bytes() + b"\nxyz"), ("binary", bytes(range(256)) * 4)]:
        add(f"bad_{cid}", f"load a file that is {cid.replace('_', ' ')}", load(f"{cid}.json", data),
            should_raise(f"a {cid} file"), [f"{cid}.json"])
    data = saved_bytes()
    for frac in (0.1, 0.5, 0.9, 0.999):
        add(f"truncated_{int(frac * 1000)}", f"a saved model truncated to {frac:.1%} of its bytes",
            load(f"cut{int(frac * 1000)}.json", data[: int(len(data) * frac)]), should_raise("a truncated file"),
            [f"cut{int(frac * 1000)}.json"])
    rng = random.Random(SEED + 7)
    for k in range(12):
        pos = rng.randrange(len(data))
        flipped = bytearray(data)
        flipped[pos] ^= 1 << rng.randrange(8)
        add(f"flipped_{k}", f"one flipped bit at byte {pos}: a clear error, or the same model",
            load(f"flip{k}.json", bytes(flipped)), same_model, [f"flip{k}.json"])
    edited = body()
    edited["hyperparameters"]["range_lengthscale"] = 0.31
    add("checksum_mismatch", "a hyper-parameter edited, checksum kept", load("edited.json", json.dumps(edited).encode()),
        should_raise("an edited file"), ["edited.json"])
    for k, (cid, edit, names) in enumerate([
        ("nan_lengthscale", lambda b: (b["hyperparameters"].__setitem__("range_lengthscale", math.nan),
                                       b.pop("state")), ["range_lengthscale"]),
        ("inf_outputscale", lambda b: (b["hyperparameters"].__setitem__("range_outputscale", math.inf),
                                       b.pop("state")), ["range_outputscale"]),
        ("neg_noise", lambda b: (b["hyperparameters"].__setitem__("noise_noise", -1.0), b.pop("state")), ["noise_noise"]),
        ("neg_sigma_x", lambda b: b["hyperparameters"].__setitem__("sigma_x", [-0.1, 0.0, 0.0]), ["sigma_x"]),
        ("nan_sigma_x", lambda b: b["hyperparameters"].__setitem__("sigma_x", [math.nan, 0.0, 0.0]), ["sigma_x"]),
        ("text_floor", lambda b: b["hyperparameters"].__setitem__("variance_floor", "abc"), ["variance_floor"]),
        ("samples_0", lambda b: b["config"].__setitem__("samples", 0), ["samples"]),
        ("unknown_config", lambda b: b["config"].__setitem__("bogus", 1), ["bogus"]),
        ("no_config", lambda b: b.pop("config"), ["config"]),
        ("no_hyper", lambda b: b.pop("hyperparameters"), ["hyperparameters"]),
        ("missing_hyper_key", lambda b: b["hyperparameters"].pop("noise_mean"), ["noise_mean"]),
        ("state_wrong_shape", lambda b: b["state"].__setitem__("sigma_x", [0.1, 0.2]), ["state", "sigma_x"]),
        ("state_unknown_key", lambda b: b["state"].__setitem__("bogus", [1.0]), ["state", "bogus"]),
        ("state_nan", lambda b: b["state"].__setitem__(next(k for k in b["state"] if "lengthscale" in k), [math.nan]),
         ["state", "lengthscale"]),
        ("state_disagrees", lambda b: b["state"].__setitem__(next(k for k in b["state"] if "raw_outputscale" in k),
                                                             [3.0]), ["outputscale", "disagree"]),
        ("config_text", lambda b: b.__setitem__("config", "abc"), ["config"]),
        ("hyper_list", lambda b: b.__setitem__("hyperparameters", [1, 2]), ["hyperparameters"]),
    ]):
        alts = [n for n in names]
        add(f"edit_{cid}", f"a saved model edited to {cid.replace('_', ' ')}, checksum recomputed (the message "
            f"names the file and {' or '.join(alts)})",
            (lambda k=k, edit=edit: GBPModel.load(write(f"e{k}.json", resigned(edit)), caster())),
            should_raise(cid), [f"e{k}.json", alts[0]], all_names=True)
    add("unsigned", "a saved model without its checksum", load("nosum.json", unsigned(lambda b: None)),
        should_raise("no checksum"), ["nosum.json", "checksum"], all_names=True)
    add("pickle_body", "a pickle of the saved body", load("body.pkl", pickle.dumps(body())),
        should_raise("a pickle"), ["body.pkl"])
    add("pickle_model", "a pickle of the GBPModel object", lambda: GBPModel.load(
        write("model.pkl", pickle.dumps(original())), caster()), should_raise("a pickled model"), ["model.pkl"])

    def torch_bytes(obj) -> bytes:
        b = io.BytesIO()
        torch.save(obj, b)
        return b.getvalue()
    add("torch_state_dict", "torch.save(model.state_dict())", load("sd.pt", torch_bytes(original().state_dict())),
        should_raise("a state_dict"), ["sd.pt"])
    add("torch_legacy_empty", "a legacy torch file {'format': 'gbptorch.GBPModel/1'} without the state",
        load("legacy.pt", torch_bytes({"format": "gbptorch.GBPModel/1"})), should_raise("an empty legacy file"),
        ["legacy.pt"])
    add("override_samples", "load(..., samples=-1)", load("ov.json", saved_bytes(), samples=-1),
        should_raise("samples=-1"), ["samples"])
    add("override_unknown", "load(..., bogus=1)", load("ov2.json", saved_bytes(), bogus=1), should_raise("bogus=1"),
        ["bogus"])
    add("override_ok", "load(..., samples=4) (valid)", load("ov3.json", saved_bytes(), samples=4),
        lambda m: (need(m.samples == 4, f"samples {m.samples}"), finite(ll(m, clean_scan(), poses3()))), ["samples"])

    def other_map():
        from gbptorch.maps.synthetic import rectangular_room
        from gbptorch.raycast import make_caster
        return make_caster("marching", rectangular_room(5.0, 4.0), MAX_RANGE)
    add("other_map", "load for a caster of another map (warns): finite log-likelihoods there",
        lambda: GBPModel.load(write("om.json", saved_bytes()), other_map()),
        lambda m: finite(ll(m, clean_scan(), poses3())), ["om.json"])
    add("save_missing_dir", "save into a folder that does not exist",
        lambda: original().save(_tmpdir() / "no" / "such" / "m.json"), should_raise("a missing folder"), ["m.json"])
    add("save_onto_dir", "save onto an existing folder", lambda: original().save(_tmpdir()),
        should_raise("a folder as file"), ["<tmp>"])
    add("save_nan_state", "a model whose raw parameter was set to NaN is saved, then loaded",
        lambda: (lambda m, p: (torch.nn.init.constant_(m.hyper.range_offset, math.nan), m.save(p), GBPModel.load(p, caster()))[2])(
            make_model("gbp"), _tmpdir() / "nanstate.json"), should_raise("a NaN parameter"),
        ["range_offset", "nanstate.json"])
    return cases


# ================================================================================ family: carmen
def _flaser(ranges, pose=(1.0, 2.0, 0.5), odom=(1.1, 2.1, 0.6), ts=3.0) -> str:
    r = " ".join(str(v) for v in ranges)
    return f"FLASER {len(ranges)} {r} {pose[0]} {pose[1]} {pose[2]} {odom[0]} {odom[1]} {odom[2]} {ts} host {ts + 0.01}\n"


def _odom(x, y, th, ts) -> str:
    return f"ODOM {x} {y} {th} 0.1 0.0 0.0 {ts} host {ts + 0.01}\n"


def _robotlaser(ranges, max_range=30.0, ts=7.0) -> str:
    r = " ".join(str(v) for v in ranges)
    return (f"ROBOTLASER1 0 -1.5708 3.1416 {3.1416 / max(len(ranges) - 1, 1):.6f} {max_range} 0.01 0 {len(ranges)} {r} 0 "
            f"1.0 2.0 0.1 0.9 1.9 0.2 0.0 0.0 0.5 0.5 0.0 {ts} host {ts + 0.01}\n")


def _clean_log(n_scans: int = 6, n_beams: int = 12) -> tuple[str, torch.Tensor]:
    rng = np.random.default_rng(SEED)
    ranges = np.round(rng.uniform(0.2, 20.0, size=(n_scans, n_beams)), 3)
    lines = ["# a CARMEN log written by the fuzz campaign\n", "PARAM robot_front_laser_max 81.9\n"]
    for t in range(n_scans):
        lines.append(_odom(0.1 * t, 0.0, 0.01 * t, float(t)))
        lines.append(_flaser(ranges[t].tolist(), pose=(0.1 * t, 0.0, 0.01 * t), odom=(0.1 * t, 0.0, 0.01 * t),
                             ts=t + 0.5))
    return "".join(lines), torch.tensor(ranges, dtype=torch.float32)


def carmen_cases() -> list[Case]:
    from gbptorch.data import read_carmen, to_laser_scan, raw_odometry_from_corrected
    cases: list[Case] = []
    text, ranges = _clean_log()

    def add(cid, desc, run, check, names):
        cases.append(Case("carmen", f"carmen/{cid}", desc, run, check, names))

    def write(name: str, data) -> Path:
        p = _tmpdir() / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        return p

    def read(name: str, data, **kw):
        def run():
            log = read_carmen(write(name, data))
            return log, to_laser_scan(log, **kw)
        return run

    def as_written(want: torch.Tensor, n_odom: Optional[int] = None):
        def check(v):
            log, scan = v
            need(tuple(scan.ranges.shape) == tuple(want.shape), f"ranges {tuple(scan.ranges.shape)}, "
                                                                f"expected {tuple(want.shape)}")
            same = (scan.ranges == want) | (torch.isnan(scan.ranges) & torch.isnan(want))
            need(bool(same.all()), f"{int((~same).sum())} ranges differ from the file")
            finite(log.flaser.laser_poses if log.flaser is not None else log.robotlaser.laser_poses, "poses")
            if n_odom is not None:
                need(log.odom is not None and len(log.odom) == n_odom, "ODOM records lost")
        return check

    add("clean", "a valid log: ranges and records as written", read("clean.log", text), as_written(ranges, 6),
        ["clean.log"])
    gz = gzip.compress(text.encode(), mtime=0)
    add("clean_gz", "the valid log gzip-compressed", read("clean.log.gz", gz), as_written(ranges, 6), ["clean.log.gz"])
    add("plain_named_gz", "a plain-text log named .gz", read("plain.log.gz", text), as_written(ranges, 6),
        ["plain.log.gz"])
    add("missing", "a log that does not exist", lambda: read_carmen(_tmpdir() / "gone.log"), should_raise("missing"),
        ["gone.log"])
    add("directory", "a folder as log", lambda: read_carmen(_tmpdir()), should_raise("a folder"), ["<tmp>"])
    for cid, data in [("empty", ""), ("comments_only", "# nothing\n# here\n"), ("gz_empty", gzip.compress(b"", mtime=0)),
                      ("only_odom", _odom(0, 0, 0, 1.0) + _odom(1, 0, 0, 2.0)),
                      ("lowercase", text.replace("FLASER", "flaser")), ("binary", bytes(range(256)) * 8)]:
        add(f"no_scans_{cid}", f"a log without laser records ({cid.replace('_', ' ')})", read(f"{cid}.log", data),
            should_raise("no scans"), [f"{cid}.log"])
    for frac in (0.05, 0.3, 0.6, 0.95):
        add(f"gz_truncated_{int(frac * 100)}", f"a gzip log truncated to {frac:.0%}",
            read(f"cut{int(frac * 100)}.log.gz", gz[: int(len(gz) * frac)]), should_raise("a truncated gzip"),
            [f"cut{int(frac * 100)}.log.gz"])
    rng = random.Random(SEED + 11)
    for k in range(6):
        pos = rng.randrange(10, len(gz) - 8)
        b = bytearray(gz)
        b[pos] ^= 0xFF
        add(f"gz_flipped_{k}", f"a gzip log with byte {pos} of its deflate stream flipped",
            read(f"flip{k}.log.gz", bytes(b)), as_written(ranges, 6), [f"flip{k}.log.gz"])
    for cid, off in [("crc", -8), ("isize", -2)]:
        b = bytearray(gz)
        b[off] ^= 0x55
        add(f"gz_bad_{cid}", f"a gzip log with a corrupt {cid.upper()} trailer", read(f"{cid}.log.gz", bytes(b)),
            should_raise(f"a bad {cid}"), [f"{cid}.log.gz"])
    b = bytearray(gz)
    b[0] ^= 0xFF
    add("gz_bad_magic", "a gzip log whose magic bytes are corrupt (read as text)", read("magic.log.gz", bytes(b)),
        should_raise("no scans"), ["magic.log.gz"])
    one = _flaser([1.0, 2.0, 3.0, 4.0])
    for cid, line, names in [
        ("flaser_0", "FLASER 0 1.0 2.0 0.5 1.1 2.1 0.6 3.0 host 3.01\n", ["flaser_0.log:2"]),
        ("flaser_neg", "FLASER -1 1.0 2.0 0.5 1.1 2.1 0.6 3.0 host 3.01\n", ["flaser_neg.log:2"]),
        ("flaser_float_count", "FLASER 3.5 1 2 3 1.0 2.0 0.5 1.1 2.1 0.6 3.0 host 3.01\n", ["flaser_float_count.log:2"]),
        ("flaser_text_count", "FLASER abc 1 2 3\n", ["flaser_text_count.log:2"]),
        ("flaser_only", "FLASER\n", ["flaser_only.log:2"]),
        ("flaser_short", _flaser([1.0, 2.0, 3.0, 4.0]).replace("FLASER 4", "FLASER 5"), ["flaser_short.log:2"]),
        ("flaser_long", _flaser([1.0, 2.0, 3.0, 4.0]).replace("FLASER 4", "FLASER 3"), ["flaser_long.log:2"]),
        ("flaser_huge_count", "FLASER 1000000000 1 2 3\n", ["flaser_huge_count.log:2"]),
        ("flaser_bad_range", _flaser([1.0, "2.0x", 3.0, 4.0]), ["flaser_bad_range.log:2"]),
        ("flaser_bad_pose", _flaser([1.0, 2.0, 3.0, 4.0], pose=("abc", 2.0, 0.5)), ["flaser_bad_pose.log:2"]),
        ("flaser_count_changes", _flaser([1.0, 2.0, 3.0]), ["flaser_count_changes.log:2"]),
        ("odom_short", "ODOM 1 2 3 0.1 0.0 0.0 5.0 host\n", ["odom_short.log:2"]),
        ("odom_text", "ODOM a 2 3 0.1 0.0 0.0 5.0 host 5.01\n", ["odom_text.log:2"]),
        ("robotlaser_0_beams", "ROBOTLASER1 0 -1.5708 3.1416 0.7854 30.0 0.01 0 0 0 1 2 0.1 0.9 1.9 0.2 0 0 0.5 0.5 0 "
                               "7.0 host 7.01\n", ["robotlaser_0_beams.log:2"]),
        ("robotlaser_truncated", _robotlaser([1.0, 2.0, 3.0])[:60] + "\n", ["robotlaser_truncated.log:2"]),
        ("rawlaser_truncated", "RAWLASER1 0 -1.5708 3.1416 0.7854 30.0 0.01 0 3 1.0 2.0\n", ["rawlaser_truncated.log:2"]),
        ("non_utf8", _flaser([1.0, 2.0, 3.0, 4.0]).replace("2.0 3.0", "2.0 \xff\xfe"), ["non_utf8.log:2"]),
    ]:
        add(f"line_{cid}", f"a log with a malformed line: {cid.replace('_', ' ')}",
            read(f"{cid}.log", (one + line).encode("latin-1") if cid == "non_utf8" else one + line),
            should_raise(cid), names)
    for cid, line, want in [
        ("nan_ranges", _flaser(["nan", 2.0, "NaN", 4.0]), [math.nan, 2.0, math.nan, 4.0]),
        ("inf_ranges", _flaser(["inf", 2.0, "-inf", 4.0]), [math.inf, 2.0, -math.inf, 4.0]),
        ("overflow_range", _flaser(["1e400", 2.0, 3.0, 4.0]), [math.inf, 2.0, 3.0, 4.0]),
        ("negative_ranges", _flaser([-1.0, 2.0, -0.0, 4.0]), [-1.0, 2.0, -0.0, 4.0]),
        ("zero_ranges", _flaser([0.0, 0.0, 3.0, 4.0]), [0.0, 0.0, 3.0, 4.0]),
        ("crlf", _flaser([1.0, 2.0, 3.0, 4.0]).replace("\n", "\r\n"), [1.0, 2.0, 3.0, 4.0]),
        ("tabs", _flaser([1.0, 2.0, 3.0, 4.0]).replace(" ", "\t"), [1.0, 2.0, 3.0, 4.0]),
        ("blank_lines", "\n\n   \n" + _flaser([1.0, 2.0, 3.0, 4.0]) + "\n\n", [1.0, 2.0, 3.0, 4.0]),
        ("unknown_messages", "TRUEPOS 1 2 3 4 5 6 7 host 8\nSYNC x\nNEFF 3\n" + _flaser([1.0, 2.0, 3.0, 4.0]),
         [1.0, 2.0, 3.0, 4.0]),
        ("garbage_line", "%%%% \x01\x02 garbage ~~~\n" + _flaser([1.0, 2.0, 3.0, 4.0]), [1.0, 2.0, 3.0, 4.0]),
        ("decreasing_time", _flaser([1.0, 2.0, 3.0, 4.0], ts=1.0), [1.0, 2.0, 3.0, 4.0]),
    ]:
        want_t = torch.tensor([[1.0, 2.0, 3.0, 4.0], want], dtype=torch.float32)
        add(f"ok_{cid}", f"a log with {cid.replace('_', ' ')} (valid): read as written",
            read(f"{cid}.log", one + line), as_written(want_t), [f"{cid}.log"])
    wide = _flaser([1.5] * 5000)
    add("ok_wide", "a FLASER line of 5000 beams (valid)", read("wide.log", wide + wide), as_written(
        torch.full((2, 5000), 1.5)), ["wide.log"])
    add("pose_nan", "a FLASER record with a NaN laser pose", read("posenan.log", one + _flaser(
        [1.0, 2.0, 3.0, 4.0], pose=("nan", 2.0, 0.5))), should_raise("a NaN pose read as data"), ["posenan.log:2"])
    for cid, mr, names in [("0", 0, ["robot_0.log:2", "range_max"]), ("neg", -1.0, ["robot_neg.log:2", "range_max"]),
                           ("nan", "nan", ["robot_nan.log:2", "range_max"]), ("inf", "inf", ["robot_inf.log:2", "range_max"])]:
        add(f"robotlaser_max_{cid}", f"ROBOTLASER1 records stating max_range {mr}",
            read(f"robot_{cid}.log", "# x\n" + _robotlaser([1.0, 2.0, 3.0], max_range=mr) * 2),
            should_raise(f"max_range {mr}"), names)
    add("robotlaser_ok", "ROBOTLASER1 records (valid)", read("robot_ok.log", _robotlaser([1.0, 2.0, 3.0]) * 2),
        as_written(torch.tensor([[1.0, 2.0, 3.0]] * 2)), ["robot_ok.log"])
    for k, (cid, kw, names) in enumerate([("range_max_0", dict(range_max=0.0), ["range_max"]),
                           ("range_max_nan", dict(range_max=math.nan), ["range_max"]),
                           ("range_max_text", dict(range_max="abc"), ["range_max"]),
                           ("range_min_neg", dict(range_min=-1.0), ["range_min"]),
                           ("range_min_above_max", dict(range_min=100.0), ["range_min"]),
                           ("angles_short", dict(angles=torch.zeros(3)), ["angles"]),
                           ("angles_unsorted", dict(angles=torch.tensor([0.3, 0.1, 0.2] + [0.5 + 0.1 * i for i in range(9)])),
                            ["angles"])]):
        add(f"to_scan_{cid}", f"to_laser_scan(log, {kw})", read(f"ts{k}.log", text, **kw), should_raise(str(kw)),
            names)
    add("raw_odometry_no_odom", "raw_odometry_from_corrected on a log without ODOM records",
        lambda: raw_odometry_from_corrected(read_carmen(write("noodom.log", one * 3))), should_raise("no ODOM"),
        ["ODOM"])
    add("raw_odometry_missing_file", "raw_odometry_from_corrected of a missing path",
        lambda: raw_odometry_from_corrected(_tmpdir() / "nolog.log"), should_raise("missing"), ["nolog.log"])
    return cases


# ================================================================================ family: rosbag
def _write_bag(path: Path, ros: int, scans: int = 10, ranges=(1.0, 2.5, math.inf, -math.inf, math.nan, 45.0, 0.05, 29.0),
               odom: bool = True, scan_topic: str = "/scan") -> Path:
    """A small bag with rosbags' own writers: LaserScan at 10 Hz, Odometry at 20 Hz, a static mount."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    if ros == 2:
        ts = get_typestore(Stores.ROS2_HUMBLE)
    else:
        ts = get_typestore(Stores.ROS1_NOETIC)
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types
    t0 = 1_700_000_000 * 1_000_000_000

    def time_(ns):
        return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(ns, frame):
        H = T["std_msgs/msg/Header"]
        return H(seq=0, stamp=time_(ns), frame_id=frame) if ros == 1 else H(stamp=time_(ns), frame_id=frame)

    def quat(yaw):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def vec(x, y, z):
        return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def scan(ns):
        r = np.asarray(ranges, dtype=np.float32)
        return T["sensor_msgs/msg/LaserScan"](header=header(ns, "laser"), angle_min=-math.pi / 2,
                                              angle_max=-math.pi / 2 + math.pi / 180 * (len(r) - 1),
                                              angle_increment=math.pi / 180, time_increment=0.0, scan_time=0.1,
                                              range_min=0.1, range_max=30.0, ranges=r,
                                              intensities=np.zeros(0, dtype=np.float32))

    def odom_msg(ns, t):
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.4 * t, y=0.1 * t, z=0.0),
                                           orientation=quat(0.2 * t))
        tw = T["geometry_msgs/msg/Twist"](linear=vec(0.4, 0, 0), angular=vec(0, 0, 0.2))
        return T["nav_msgs/msg/Odometry"](header=header(ns, "odom"), child_frame_id="base_link",
                                          pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                                          twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw,
                                                                                          covariance=np.zeros(36)))
    tf = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=header(t0, "base_link"), child_frame_id="laser",
        transform=T["geometry_msgs/msg/Transform"](translation=vec(0.2, 0.0, 0.3), rotation=quat(0.0)))])
    msgs = {scan_topic: [(t0 + int((0.013 + 0.1 * k) * 1e9), scan(t0 + int((0.013 + 0.1 * k) * 1e9)), "sensor_msgs/msg/LaserScan")
                         for k in range(scans)],
            "/tf_static": [(t0, tf, "tf2_msgs/msg/TFMessage")]}
    if odom:
        msgs["/odom"] = [(t0 + int(0.05 * k * 1e9), odom_msg(t0 + int(0.05 * k * 1e9), 0.05 * k), "nav_msgs/msg/Odometry")
                         for k in range(2 * scans + 3)]
    ser = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    with (Writer1(path) if ros == 1 else Writer2(path, version=9)) as w:
        types = {scan_topic: "sensor_msgs/msg/LaserScan", "/tf_static": "tf2_msgs/msg/TFMessage",
                 "/odom": "nav_msgs/msg/Odometry"}
        for topic, items in msgs.items():  # a topic without messages still gets its connection
            conn = w.add_connection(topic, types[topic], typestore=ts)
            for ns, m, mt in items:
                w.write(conn, ns, ser(m, mt))
    return path


def rosbag_cases() -> list[Case]:
    cases: list[Case] = []
    if importlib.util.find_spec("rosbags") is None:  # the family needs the optional ros extra
        return cases
    from gbptorch.data import read_rosbag, to_laser_scan

    def add(cid, desc, run, check, names):
        cases.append(Case("rosbag", f"rosbag/{cid}", desc, run, check, names))

    def ros1_bytes() -> bytes:
        return cached("bag1", lambda: _write_bag(_tmpdir() / "src.bag", 1).read_bytes())

    def reference():
        return cached("bag1_ref", lambda: read_rosbag(write("ref.bag", ros1_bytes())))

    def ok_log(n: int = 10):
        """The scans, poses and stamps of the clean bag (ROS 1 and ROS 2 bags hold the same
        messages); REP-117 masks of the ranges as written."""
        def check(log):
            ref = reference().laser
            need(len(log.laser) == n, f"{len(log.laser)} scans, expected {n}")
            finite(log.laser.odom_poses, "odometry poses")
            finite(log.laser.laser_poses, "laser poses")
            r, rr = log.laser.ranges, ref.ranges
            need(r.shape == rr.shape and bool(((r == rr) | (torch.isnan(r) & torch.isnan(rr))).all()),
                 "ranges differ from the clean bag's")
            for what in ("odom_poses", "laser_poses", "timestamps"):
                a, b = getattr(log.laser, what), getattr(ref, what)
                need(a.shape == b.shape and bool(torch.allclose(a.double(), b.double(), rtol=0, atol=1e-9)),
                     f"{what} differ from the clean bag's")
            scan = to_laser_scan(log)
            need(scan.valid[0].tolist() == [True, True, True, False, False, True, False, True], "REP-117 masks")
        return check

    def complete_log(n: int = 10):
        def check(log):
            need(len(log.laser) == n, f"{len(log.laser)} scans, expected {n}")
            for what in ("odom_poses", "laser_poses", "timestamps"):
                finite(getattr(log.laser, what), what)
            need(log.laser.ranges.shape == reference().laser.ranges.shape, "ranges shape")
        return check

    def write(name: str, data: bytes) -> Path:
        p = _tmpdir() / name
        p.write_bytes(data)
        return p
    add("clean_ros1", "a valid ROS 1 bag", lambda: read_rosbag(_write_bag(_tmpdir() / "ok.bag", 1)), ok_log(),
        ["ok.bag"])
    add("clean_ros2", "a valid ROS 2 bag (folder)", lambda: read_rosbag(_write_bag(_tmpdir() / "ok2", 2)), ok_log(),
        ["ok2"])
    add("missing", "a bag that does not exist", lambda: read_rosbag(_tmpdir() / "gone.bag"), should_raise("missing"),
        ["gone.bag"])
    for cid, data in [("empty", b""), ("text", b"not a bag at all\n" * 50), ("random", bytes(
            random.Random(SEED + 3).randrange(256) for _ in range(4000))),
            ("header_only", b"#ROSBAG V2.0\n"), ("carmen_log", _clean_log()[0].encode())]:
        add(f"bad_{cid}", f"a .bag file that is {cid.replace('_', ' ')}", lambda cid=cid, data=data: read_rosbag(
            write(f"{cid}.bag", data)), should_raise(cid), [f"{cid}.bag"])
    for frac in (0.1, 0.5, 0.9):
        add(f"truncated_{int(frac * 100)}", f"a ROS 1 bag truncated to {frac:.0%}",
            lambda frac=frac: read_rosbag(write(f"cut{int(frac * 100)}.bag", ros1_bytes()[: int(len(ros1_bytes()) * frac)])),
            should_raise("truncated"), [f"cut{int(frac * 100)}.bag"])
    rng = random.Random(SEED + 5)
    for k in range(5):
        def run(k=k, seed=rng.randrange(1 << 30)):
            data = bytearray(ros1_bytes())
            r = random.Random(seed)
            for _ in range(8):
                data[r.randrange(13, len(data))] ^= 0xFF
            return read_rosbag(write(f"flip{k}.bag", bytes(data)))
        add(f"flipped_{k}", "a ROS 1 bag with 8 flipped bytes (the format has no checksum): a clear error, or all "
            "10 scans with finite poses and stamps", run, complete_log(), [f"flip{k}.bag"])
    add("ros1_no_suffix", "a ROS 1 bag without the .bag suffix", lambda: read_rosbag(write("run.dat", ros1_bytes())),
        should_raise("no suffix"), ["run.dat"])
    add("ros2_no_metadata", "a ROS 2 bag folder without metadata.yaml",
        lambda: (lambda d: ((d / "metadata.yaml").unlink(), read_rosbag(d))[1])(_write_bag(_tmpdir() / "nometa", 2)),
        should_raise("no metadata"), ["nometa"])
    add("ros2_bad_metadata", "a ROS 2 bag whose metadata.yaml is garbage",
        lambda: (lambda d: ((d / "metadata.yaml").write_text("::: not yaml [\n"), read_rosbag(d))[1])(
            _write_bag(_tmpdir() / "badmeta", 2)), should_raise("bad metadata"), ["badmeta"])
    add("ros2_truncated_storage", "a ROS 2 bag whose storage file is truncated",
        lambda: (lambda d: ([f.write_bytes(f.read_bytes()[:200]) for f in d.iterdir() if f.name != "metadata.yaml"],
                            read_rosbag(d))[1])(_write_bag(_tmpdir() / "cut2", 2)), should_raise("truncated storage"),
        ["cut2"])
    add("empty_folder", "an empty folder", lambda: read_rosbag(_tmpdir()), should_raise("an empty folder"),
        ["<tmp>"])
    add("wrong_scan_topic", "scan_topic='/laser' that the bag lacks",
        lambda: read_rosbag(_write_bag(_tmpdir() / "t.bag", 1), scan_topic="/laser"), should_raise("no topic"),
        ["/laser"])
    add("odom_topic_is_scan", "odom_topic='/scan' (a LaserScan topic)",
        lambda: read_rosbag(_write_bag(_tmpdir() / "t2.bag", 1), odom_topic="/scan", pose_source="odom"),
        should_raise("wrong type"), ["/scan"])
    add("pose_source_bogus", "pose_source='bogus'", lambda: read_rosbag(_write_bag(_tmpdir() / "t3.bag", 1),
                                                                         pose_source="bogus"),
        should_raise("bogus"), ["pose_source"])
    add("outside_bogus", "outside='bogus'", lambda: read_rosbag(_write_bag(_tmpdir() / "t4.bag", 1), outside="bogus"),
        should_raise("bogus"), ["outside"])
    add("no_poses", "a bag without odometry or an odom -> base tf chain",
        lambda: read_rosbag(_write_bag(_tmpdir() / "noodom.bag", 1, odom=False)), should_raise("no poses"),
        ["noodom.bag"])
    add("no_scans", "a bag whose scan topic has no messages",
        lambda: read_rosbag(_write_bag(_tmpdir() / "noscan.bag", 1, scans=0)), should_raise("no scans"),
        ["noscan.bag"])
    add("scans_empty_ranges", "scans with zero beams",
        lambda: read_rosbag(_write_bag(_tmpdir() / "nobeams.bag", 1, ranges=())), should_raise("no beams"),
        ["nobeams.bag"])
    return cases


# ================================================================================ family: train_eval
WAYPOINTS = "[[1.0,1.0],[4.0,1.0],[4.0,3.0],[1.5,3.0]]"
ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]
BASES = {
    "simulate": ["experiment=simulate", "experiment.num_poses=2", "sensor=laser_31"],
    "tracking": ["experiment=tracking", "experiment.models=[beam,likelihood_field]", "experiment.num_beams=[8]",
                 "experiment.num_runs=1", "experiment.num_particles=30", "experiment.max_steps=3",
                 f"experiment.waypoints={WAYPOINTS}", "sensor=laser_31"],
    "global": ["experiment=global_localization", "experiment.models=[likelihood_field]", "experiment.num_beams=8",
               "experiment.num_particles=[30]", "experiment.num_trials=1", "experiment.integrations=2",
               f"experiment.waypoints={WAYPOINTS}", "sensor=laser_31"],
    "kld": ["experiment=kld", "experiment.models=[uniform,likelihood_field]", "experiment.num_beams=[6]",
            "experiment.bounds=[1.0,4.0,1.0,3.0]", "experiment.cell_size=1.0", "experiment.heading_bins=2",
            "experiment.samples=3", "experiment.num_true_cells=2", "experiment.test_scans=1",
            "experiment.cache_casts=false", "sensor=laser_31"],
    "timing": ["experiment=timing", "experiment.models=[likelihood_field]", "experiment.num_beams=6",
               "experiment.num_particles=[10]", "experiment.repeats=1", "experiment.warmup=0",
               "experiment.likelihood=null", "sensor=laser_31"],
    "compare": ["experiment=compare", "experiment.models=[uniform,likelihood_field]", "experiment.num_runs=1",
                "experiment.max_steps=3", "experiment.num_particles=30", f"experiment.waypoints={WAYPOINTS}",
                "experiment.kld.bounds=[1.0,4.0,1.0,3.0]", "experiment.kld.cell_size=1.0", "experiment.kld.heading_bins=2",
                "experiment.kld.samples=3", "experiment.kld.num_true_cells=2", "experiment.kld.test_scans=1",
                "sensor=laser_31"],
}


def _train_eval_module():
    def load():
        spec = importlib.util.spec_from_file_location("train_eval_fuzz", ROOT / "train_eval.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return cached("train_eval", load)


def _hydra():
    """Hydra initialised on conf/ once for the family (cleared at the end of the campaign)."""
    def init():
        from hydra import initialize_config_dir
        from hydra.core.global_hydra import GlobalHydra
        GlobalHydra.instance().clear()
        ctx = initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3")
        ctx.__enter__()
        return ctx
    return cached("hydra", init)


def _walk_numbers(obj, path="results"):
    if isinstance(obj, float):
        yield path, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk_numbers(v, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _walk_numbers(v, f"{path}[{i}]")


def te_results_ok(prop: Optional[Callable[[dict], None]] = None) -> Callable[[Any], None]:
    """A run that returned: ``results.json`` written and readable, every number in it finite
    (NaN marks a result that is not finite; ``Infinity`` too), plus the case's own property."""
    def check(v):
        results, out = v
        p = out / "results.json"
        need(p.exists(), "no results.json")
        saved = json.loads(p.read_text(), parse_constant=lambda c: float(c))
        bad = [path for path, x in _walk_numbers(saved) if not math.isfinite(x)]
        if bad:
            raise NonFinite(f"{len(bad)} non-finite numbers in results.json, e.g. {bad[:3]}")
        if prop is not None:
            prop(saved)
    return check


def _carmen_room_log(path: Path, steps: int = 6) -> Path:
    """A FLASER log in the 5 m x 4 m room: 31 beams cast from known poses."""
    from gbptorch.data.carmen import flaser_angles
    from gbptorch.maps.synthetic import rectangular_room
    from gbptorch.raycast import make_caster
    room = rectangular_room(5.0, 4.0)
    c = make_caster("exact", room, 8.0)
    lines = []
    for t in range(steps):
        pose = torch.tensor([[1.0 + 0.3 * t, 2.0, 0.1 * t]])
        r = c.cast(pose, flaser_angles(31))[0]
        rs = " ".join(f"{float(v):.4f}" for v in r)
        p = pose[0].tolist()
        lines.append(f"FLASER 31 {rs} {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {p[0] + 10:.4f} {p[1] - 5:.4f} {p[2]:.4f} "
                     f"{100 + 0.2 * t:.2f} sim {100.01 + 0.2 * t:.2f}\n")
    path.write_text("".join(lines))
    return path


def train_eval_cases() -> list[Case]:
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException
    cases: list[Case] = []
    errors = (HydraException, OmegaConfBaseException)

    def add(cid, desc, run, check, names):
        cases.append(Case("train_eval", f"train_eval/{cid}", desc, run, check, names, errors))

    def job(base: str, *overrides: str, no_cuda: bool = False):
        def run():
            from hydra import compose
            _hydra()
            te = _train_eval_module()
            cfg = compose(config_name="config", overrides=ROOM + BASES[base] + list(overrides))
            out = _tmpdir() / "run"
            if no_cuda:
                real = torch.cuda.is_available
                torch.cuda.is_available = lambda: False
                try:
                    return te.run_experiment(cfg, out), out
                finally:
                    torch.cuda.is_available = real
            return te.run_experiment(cfg, out), out
        return run

    def key_of(ov: str) -> str:
        return ov.split("=", 1)[0].lstrip("+~")

    def bad(base, ov, name=None, extra=()):
        """An override that must fail with an error naming the key (its full path, or its last
        component, e.g. ``range_max`` for ``sensor.range_max``) or ``name``."""
        key = key_of(ov)
        names = [name] if name else [key, key.split(".")[-1]]
        cid = f"{base}/{ov.replace('+', 'add.').replace('experiment.', '').replace('=', '_')}"
        add(cid, f"train_eval.py {' '.join(BASES[base][:1])} {ov}", job(base, ov, *extra),
            should_raise(f"{ov} ran"), names)

    def good(base, ov=None, prop=None, desc=None):
        ovs = [] if ov is None else ([ov] if isinstance(ov, str) else list(ov))
        cid = f"{base}/" + ("clean" if not ovs else "+".join(o.lstrip('+~').replace('experiment.', '').replace('=', '_')
                                                              for o in ovs))
        add(cid, desc or f"train_eval.py {BASES[base][0]} {' '.join(ovs)} (valid)", job(base, *ovs), te_results_ok(prop),
            [key_of(o) for o in ovs] or ["experiment"])

    # --- clean runs of every experiment (controls)
    good("simulate", prop=lambda r: need(len(r["poses"]) == 2, f"{len(r['poses'])} poses, expected 2"))
    for base in ("tracking", "global", "kld", "timing", "compare"):
        good(base)

    # --- simulate: bad numbers and types
    for v in ("-3", "0", "1.5", "nan", "abc", "[1,2]", "null", "true", "1e9"):
        bad("simulate", f"experiment.num_poses={v}")
    for v in ("-1", "nan", "abc", "inf"):
        bad("simulate", f"experiment.clearance={v}")
    bad("simulate", "experiment.clearance=100", "clearance")
    good("simulate", "experiment.num_poses=1", prop=lambda r: need(len(r["poses"]) == 1, "poses"))
    good("simulate", "experiment.clearance=0", prop=lambda r: need(len(r["poses"]) == 2, "poses"))
    good("simulate", "experiment.num_poses='2'", prop=lambda r: need(len(r["poses"]) == 2, "poses"),
         desc="train_eval.py experiment=simulate experiment.num_poses='2' (a quoted number)")
    # --- unknown keys
    bad("simulate", "experiment.num_posess=3")
    bad("simulate", "+experiment.bogus=1", "bogus")
    bad("simulate", "sensor.bogus=1")
    bad("simulate", "+sensor.bogus=1", "bogus")
    bad("simulate", "+sensor.noise.bogus=1", "bogus")
    bad("simulate", "bogus=1")
    bad("simulate", "map=no_such_map", "no_such_map")
    bad("tracking", "+model_library.beam.bogus=1", "bogus")
    bad("tracking", "+filter.bogus=1", "bogus")
    bad("tracking", "+filter.motion.bogus=1", "bogus")
    # --- seeds and devices
    for v in ("-1", "1.5", "abc", str(2 ** 70)):
        cid_ok = v == "-1"
        if cid_ok:
            good("simulate", f"seed={v}", desc=f"train_eval.py experiment=simulate seed={v}: a run, or an error naming seed")
        else:
            bad("simulate", f"seed={v}", "seed")
    add("simulate/device_cuda_unavailable", "train_eval.py device=cuda where CUDA is not available",
        job("simulate", "device=cuda", no_cuda=True), should_raise("device=cuda"), ["cuda"])
    for v in ("gpu0", "meta", "abc"):
        bad("simulate", f"device={v}", "device")
    good("simulate", "device=cpu:7", desc="train_eval.py experiment=simulate device=cpu:7 (torch ignores the index "
                                          "of a CPU device)")
    # --- sensor settings
    for ov in ("sensor.range_max=0", "sensor.range_max=-1", "sensor.range_max=nan", "sensor.range_max=abc",
               "sensor.num_beams=0", "sensor.num_beams=-1", "sensor.num_beams=2.5", "sensor.fov=0", "sensor.fov=nan",
               "sensor.range_min=-1", "sensor.range_min=20", "sensor.caster=bogus", "sensor.noise.sigma_hit=-1",
               "sensor.noise.sigma_hit=nan", "sensor.noise.p_short=2", "sensor.noise.p_max=-0.5",
               "sensor.unknown_is_occupied=abc"):
        bad("simulate", ov)
    good("simulate", "sensor.fov=6.5", desc="train_eval.py experiment=simulate sensor.fov=6.5 (> 2 pi: overlapping "
                                             "beams): a run, or an error naming fov")
    # --- the map group
    for ov, key in [("map.resolution=0", "resolution"), ("map.resolution=-0.05", "resolution"),
                    ("+map.width=0", "too small"), ("map._target_=gbptorch.maps.synthetic.no_such_map", "no_such_map"),
                    ("+map.wall_thickness=-1", "wall_thickness")]:
        bad("simulate", ov, key)
    # --- tracking
    for ov in ("experiment.max_steps=0", "experiment.max_steps=-1", "experiment.num_runs=0", "experiment.num_beams=[0]",
               "experiment.num_beams=[-5]", "experiment.num_beams=[]", "experiment.num_particles=0",
               "experiment.num_particles=-1", "experiment.num_particles=2.5", "experiment.step=0", "experiment.step=-0.25",
               "experiment.step=nan", "experiment.turn_step_deg=0", "experiment.motion_noise=[nan,0,0,0]",
               "experiment.motion_noise=[-1,0,0,0]", "experiment.motion_noise=[0.1]", "experiment.init_std=[-1,0.1,0.1]",
               "experiment.init_std=[nan,0.1,0.1]", "experiment.divergence_threshold=nan",
               "experiment.divergence_threshold=-1", "experiment.waypoints=[[1.0,1.0]]",
               "experiment.waypoints=[[100.0,100.0],[200.0,200.0]]", "experiment.waypoints=abc"):
        bad("tracking", ov)
    bad("tracking", "experiment.models=[bogus]", "bogus")
    good("tracking", "experiment.models=[]", desc="train_eval.py experiment=tracking experiment.models=[] (no model "
                                                  "asked for): a run, or an error naming models")
    for ov in ("filter.resampling=bogus", "filter.ess_threshold=2", "filter.kld={epsilon:nan}", "filter.augmented=[0,0.1]"):
        bad("tracking", ov)
    for ov in ("filter.motion.alpha1=-1", "filter.motion.alpha1=nan", "filter.motion.alpha1=abc"):
        bad("tracking", ov, "alpha")
    for ov in ("model_library.beam.sigma_hit=-1", "model_library.beam.sigma_hit=0", "model_library.beam.sigma_hit=nan",
               "model_library.beam.sigma_hit=abc", "model_library.beam.w_hit=-1", "model_library.likelihood_field.max_dist=0",
               "model_library.likelihood_field.sigma_hit=inf"):
        bad("tracking", ov)
    for ov in ("filter.clearance=nan", "model_library.beam.learn_poses=0"):
        good("tracking", ov, desc=f"train_eval.py experiment=tracking {ov} (a setting this run does not use): a run, "
                                  f"or an error naming it")
    good("tracking", "filter.kld={min_particles:10,epsilon:0.2}",
         desc="train_eval.py experiment=tracking with KLD sampling (valid)")
    gbp_track = ["experiment.models=[gbp]", "model_library.gbp.fit.enabled=false", "model_library.gbp.samples=4"]
    for ov in ("model_library.gbp.samples=0", "model_library.gbp.outlier_probability=1.5",
               "model_library.gbp.sigma_x=[-0.1,0,0]", "model_library.gbp.solver=bogus"):
        key = key_of(ov)
        add(f"tracking/gbp_{ov.split('gbp.')[-1].replace('=', '_')}", f"train_eval.py experiment=tracking (GBP) {ov}",
            job("tracking", *gbp_track, ov), should_raise(ov), [key.split(".")[-1]])
    # --- global localization, kld, timing, compare
    for ov in ("experiment.num_trials=0", "experiment.integrations=0", "experiment.success_radius=-1",
               "experiment.success_fraction=1.5", "experiment.num_particles=[100,-5]", "experiment.num_particles=[]"):
        bad("global", ov)
    for ov in ("experiment.cell_size=0", "experiment.cell_size=-1", "experiment.epsilon=nan", "experiment.test_scans=0",
               "experiment.heading_bins=0", "experiment.samples=0", "experiment.bounds=[4.0,1.0,1.0,3.0]",
               "experiment.bounds=[1.0,4.0]", "experiment.num_true_cells=0",
               "experiment.min_free_fraction=2", "experiment.oversample=0", "experiment.num_beams=[]"):
        bad("kld", ov)
    bad("kld", "experiment.bounds=[100.0,110.0,100.0,110.0]", "[100.0, 110.0, 100.0, 110.0]")
    for ov in ("experiment.repeats=0", "experiment.num_particles=[]", "experiment.warmup=-1",
               "experiment.num_particles=[0]"):
        bad("timing", ov)
    for ov in ("experiment.kld.cell_size=0", "experiment.num_runs=0"):
        bad("compare", ov)
    bad("compare", "experiment.models=[bogus]", "bogus")
    # --- replay
    def replay(*ovs, make_log=True, log_text=None):
        def run():
            d = _tmpdir()
            if log_text is not None:
                (d / "in.log").write_text(log_text)
            elif make_log:
                _carmen_room_log(d / "in.log")
            extra = [f"experiment.log={d / 'in.log'}"] if (make_log or log_text is not None) else []
            from hydra import compose
            _hydra()
            cfg = compose(config_name="config", overrides=ROOM + ["experiment=replay", "experiment.map=config",
                                                                  "model=likelihood_field", "experiment.num_particles=30",
                                                                  "experiment.range_max=8.0", "sensor=laser_31",
                                                                  *extra, *ovs])
            out = d / "run"
            return _train_eval_module().run_experiment(cfg, out), out
        return run
    add("replay/clean", "experiment=replay of a synthetic CARMEN log on the room (valid)", replay(), te_results_ok(),
        ["experiment.log"])
    add("replay/log_null", "experiment=replay without experiment.log", replay(make_log=False),
        should_raise("no log"), ["experiment.log"])
    add("replay/log_missing", "experiment=replay experiment.log=<missing file>",
        replay("experiment.log=/nonexistent/nothing.log", make_log=False), should_raise("missing log"), ["nothing.log"])
    add("replay/log_empty", "experiment=replay of an empty log file", replay(log_text=""), should_raise("empty log"),
        ["in.log"])
    add("replay/log_text", "experiment=replay of a text file that is no log", replay(log_text="hello\nworld\n"),
        should_raise("text as log"), ["in.log"])
    for ov in ("experiment.start=-1", "experiment.stride=0", "experiment.max_steps=0", "experiment.odometry=bogus",
               "experiment.init=bogus", "experiment.init=[1.0,2.0]", "experiment.num_beams=0", "experiment.range_max=-1",
               "experiment.log_format=bogus", "experiment.ground_truth=bogus", "experiment.map_stride=0",
               "experiment.map=/nonexistent/map.yaml", "experiment.start=1000"):
        key = key_of(ov) if "map.yaml" not in ov else "map.yaml"
        add(f"replay/{ov.replace('experiment.', '').replace('=', '_').replace('/', '_')}",
            f"train_eval.py experiment=replay {ov}", replay(ov), should_raise(ov), [key])

    # --- resume: a rerun in the same folder reuses finished units only while nothing changed
    def strip_seconds(units: dict) -> dict:
        return {k: {f: x for f, x in u.items() if "seconds" not in f} for k, u in units.items()}

    def rerun(*changed):
        def run():
            from hydra import compose
            _hydra()
            te = _train_eval_module()
            d = _tmpdir()
            te.run_experiment(compose(config_name="config", overrides=ROOM + BASES["global"]), d / "a")
            te.run_experiment(compose(config_name="config", overrides=ROOM + BASES["global"] + list(changed)), d / "a")
            te.run_experiment(compose(config_name="config", overrides=ROOM + BASES["global"] + list(changed)), d / "b")
            load = lambda q: json.loads((q / "results.json").read_text())["units"]  # noqa: E731
            return load(d / "a"), load(d / "b"), bool(changed)
        return run

    def same_as_fresh(v):
        resumed, fresh, changed = v
        need(strip_seconds(resumed) == strip_seconds(fresh),
             "the rerun in the old folder differs from a fresh run with the same settings"
             + (" (stale units reused after a setting changed)" if changed else ""))
    add("resume/unchanged", "experiment=global_localization rerun in its folder, nothing changed: same as a fresh run",
        rerun(), same_as_fresh, ["experiment"])
    add("resume/model_setting_changed", "rerun in the same folder with model_library.likelihood_field.sigma_hit=0.5: "
        "same as a fresh run with it", rerun("model_library.likelihood_field.sigma_hit=0.5"), same_as_fresh,
        ["experiment"])
    add("resume/seed_changed", "rerun in the same folder with seed=3: same as a fresh run with it", rerun("seed=3"),
        same_as_fresh, ["experiment"])

    # --- through a subprocess (main(): dtype, threads, multirun exit status)
    def sub(*args, multirun=False):
        def run():
            out = _tmpdir()
            cmd = [sys.executable, str(ROOT / "train_eval.py"), *(["-m"] if multirun else []),
                   f"hydra.run.dir={out / 'run'}", f"hydra.sweep.dir={out / 'sweep'}", *ROOM,
                   *[a for a in BASES["simulate"] if not (multirun and a.startswith("experiment.num_poses"))], *args]
            env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1", MPLBACKEND="Agg", TQDM_DISABLE="1")
            env.pop("HYDRA_FULL_ERROR", None)
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
            if proc.returncode != 0:
                # what the user reads: the multirun summary, else the exception line of the traceback
                lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
                summary = [ln for ln in lines if ln.startswith("  #") or "jobs failed" in ln]
                exc = [ln for ln in lines if re.match(r"^[A-Za-z_][\w.]*(Error|Exception)\b", ln)]
                raise _SubprocessError(proc.returncode, " | ".join(summary) if summary else
                                       (exc[-1] if exc else (lines[-1] if lines else "")))
            return proc, out
        return run

    def sub_ok(prop=None):
        def check(v):
            proc, out = v
            need(proc.returncode == 0, f"exit status {proc.returncode}")
            if prop:
                prop(proc, out)
        return check
    cases.append(Case("train_eval", "train_eval/subprocess/clean", "python train_eval.py experiment=simulate (exit 0)",
                      sub(), sub_ok(lambda p, o: need((o / "run" / "results.json").exists(), "no results.json")),
                      ["simulate"], (_SubprocessError,)))
    for cid, args, key, mr in [("dtype_float16", ["dtype=float16"], ["dtype"], False),
                               ("dtype_abc", ["dtype=abc"], ["dtype"], False),
                               ("threads_0", ["threads=0"], ["threads"], False),
                               ("threads_abc", ["threads=abc"], ["threads"], False),
                               ("multirun_failing_job", ["experiment.num_poses=-3,1"],
                                ["1 of 2 jobs failed", "experiment.num_poses must be >= 1, got -3"], True)]:
        cases.append(Case("train_eval", f"train_eval/subprocess/{cid}", f"python train_eval.py {'-m ' if mr else ''}"
                          f"{' '.join(args)}: exit status != 0 and stderr names the problem", sub(*args, multirun=mr),
                          should_raise(f"{' '.join(args)} exited 0"), key, (_SubprocessError,), all_names=mr))
    return cases


class _SubprocessError(Exception):
    """``train_eval.py`` exited non-zero; the message is the end of its stderr (what the user
    reads). It counts as a clear error when that text names the problem."""

    def __init__(self, rc: int, tail: str):
        super().__init__(f"exit status {rc}: {tail}")


# ================================================================================ main
def _builders() -> dict:
    g = globals()
    return {f: g[f"{f}_cases"] for f in FAMILIES if f"{f}_cases" in g}


def summary_rows(records: list[dict]) -> list[dict]:
    rows = []
    fams = [f for f in FAMILIES if any(r["family"] == f for r in records)]
    for fam in fams + ["total"]:
        rs = [r for r in records if fam == "total" or r["family"] == fam]
        row = {"family": fam, "tried": len(rs)}
        for o in OUTCOMES:
            row[o] = sum(r["outcome"] == o for r in rs)
        other = len(rs) - sum(row[o] for o in OUTCOMES)
        if other:
            row["harness errors"] = other
        rows.append(row)
    return rows


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", default=",".join(FAMILIES), help=f"comma-separated subset of {', '.join(FAMILIES)}")
    ap.add_argument("--quick", action="store_true", help="every 5th case of each family (a smoke run)")
    ap.add_argument("--threads", type=int, default=1, help="torch / numba threads (default 1)")
    ap.add_argument("--out", default=None, help="results JSON (default benchmarks/results/fuzz_campaign.json; "
                                                "--quick and --families runs write fuzz_campaign_partial.json)")
    ap.add_argument("--verbose", action="store_true", help="print every case as it runs")
    ap.add_argument("--case", default=None, help="run only the cases whose id starts with one of these "
                                                 "(comma-separated), print each with its traceback; no JSON")
    args = ap.parse_args(argv)
    fams = [f.strip() for f in args.families.split(",") if f.strip()]
    unknown = sorted(set(fams) - set(FAMILIES))
    if unknown:
        ap.error(f"unknown families {unknown}; choose from {list(FAMILIES)}")
    set_threads(args.threads)
    os.environ["OMP_NUM_THREADS"] = os.environ["NUMBA_NUM_THREADS"] = str(args.threads)
    try:
        import numba
        numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    except Exception:  # noqa: BLE001 - numba is optional
        pass
    logging.getLogger("gbptorch").setLevel(logging.ERROR)
    torch.manual_seed(SEED)
    builders = _builders()
    records: list[dict] = []
    t_start = time.perf_counter()
    try:
        for fam in fams:
            if args.case and not any(w.strip().split("/")[0] == fam for w in args.case.split(",")):
                continue
            t0 = time.perf_counter()
            try:
                cases = builders[fam]()
            except Exception as e:  # noqa: BLE001 - a family that cannot even be built is reported, not fatal
                records.append({"id": f"{fam}/<build>", "family": fam, "description": "building the family's cases",
                                "outcome": "harness error", "exception": type(e).__name__, "message": _first_line(e),
                                "traceback": traceback.format_exc()[-2500:], "seconds": 0.0})
                print(f"{fam}: could not build its cases: {type(e).__name__}: {e}", flush=True)
                continue
            ids = [c.id for c in cases]
            if len(set(ids)) != len(ids):
                raise HarnessError(f"duplicate case ids in {fam}: {sorted({i for i in ids if ids.count(i) > 1})}")
            if args.quick:
                cases = cases[::5]
            if args.case:
                wanted = [w.strip() for w in args.case.split(",") if w.strip()]
                cases = [c for c in cases if any(c.id.startswith(w) for w in wanted)]
                for c in cases:
                    rec = run_case(c)
                    records.append(rec)
                    print(json.dumps({k: v for k, v in rec.items() if k != "traceback"}, indent=1))
                    if rec.get("traceback"):
                        print(rec["traceback"])
                continue
            for c in cases:
                rec = run_case(c)
                records.append(rec)
                if args.verbose or rec["outcome"] not in (FINE, CLEAR):
                    print(f"  {rec['outcome']:>13}  {rec['id']}"
                          + (f"  [{rec['exception']}: {rec['message']}]" if rec.get("exception") else "")
                          + (f"  ({rec['detail']})" if rec.get("detail") else ""), flush=True)
            print(f"{fam}: {len(cases)} cases in {time.perf_counter() - t0:.1f} s", flush=True)
    finally:
        import shutil
        shutil.rmtree(TMP_ROOT, ignore_errors=True)
        _cleanup_hydra()
    if args.case:
        if not records:
            print(f"no case id starts with {args.case!r}")
        return 0
    rows = summary_rows(records)
    print()
    print(markdown_table(rows))
    bad = [r for r in records if r["outcome"] not in (FINE, CLEAR)]
    print(f"\n{len(bad)} cases neither fine nor a clear error:")
    for r in bad:
        why = f"{r['exception']}: {r['message']}" if r.get("exception") else r.get("detail", "")
        print(f"- [{r['outcome']}] {r['id']}: {r['description']} -> {why}")
    full = not args.quick and set(fams) == set(FAMILIES)
    out = args.out or str(RESULTS_DIR / ("fuzz_campaign.json" if full else "fuzz_campaign_partial.json"))
    path = write_results("fuzz_campaign", records, extra={
        "summary": rows, "seed": SEED, "threads": args.threads, "quick": args.quick, "families": fams,
        "seconds": round(time.perf_counter() - t_start, 1), "not_fine_or_clear": [r["id"] for r in bad]}, path=out)
    print(f"\nwrote {path} ({len(records)} cases, {time.perf_counter() - t_start:.0f} s)")
    return 0


def _cleanup_hydra() -> None:
    try:
        from hydra.core.global_hydra import GlobalHydra
        GlobalHydra.instance().clear()
    except Exception:  # noqa: BLE001
        pass


if __name__ == "__main__":
    sys.exit(main())
