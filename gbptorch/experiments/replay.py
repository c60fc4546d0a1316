"""``experiment=replay``: run a measurement model and a filter along a recorded log on a map.

Inputs (:class:`~gbptorch.experiments.configs.ReplayConfig`, ``experiment=replay``):

* ``log``: a CARMEN log (``.log``, ``.log.gz``, any other name: read by
  :func:`gbptorch.data.carmen.read_carmen`) or a ROS bag (``.bag`` file, a ROS 2 bag folder or
  its ``.db3`` / ``.mcap``: :func:`gbptorch.data.rosbag.read_rosbag` with the ``rosbag``
  arguments); ``log_format: carmen | rosbag`` overrides the choice by suffix. The scans are the
  FLASER records (else ROBOTLASER1; a bag's LaserScan messages), with ``range_max`` /
  ``range_min`` overriding what the log states (:func:`~gbptorch.data.carmen.to_laser_scan`; a
  CARMEN log's ``range_max`` is its largest reading, :func:`~gbptorch.data.carmen.largest_reading`).
* ``map``: a ROS map_server yaml (:func:`gbptorch.maps.io.load_map`), ``build`` (the map is
  built from the log's scans ``map_offset::map_stride`` at the laser records' poses with
  :func:`gbptorch.mapping.build_map` and ``map_settings``, and saved as ``map.yaml`` in the run
  folder) or ``config`` (the grid of the ``map`` config group, e.g. for a log simulated on a
  synthetic map). With a yaml or ``build``, the ``map`` config group is not used.
* the model(s): ``models`` (null: the ``model`` group's choice; names from ``model_library``),
  the filter: the ``filter`` group (``num_particles`` overrides its particle count),
  ``num_beams`` (an evenly spaced subset, default 61; all of them when the log has fewer or
  ``num_beams`` is null: with correlated beams more of them add little but time). The ``sensor``
  group gives only the caster type (``caster`` overrides it): the beams, their angles and the
  range limits come from the log.
* ``odometry``: ``log`` (the laser records' odometry poses: CARMEN's ``odom_*`` / ``robot_*``, a
  bag's laser pose in the odometry frame), ``rebuilt`` (the raw odometry of a corrected CARMEN
  log, :func:`~gbptorch.data.carmen.raw_odometry_from_corrected`; laser records outside the ODOM
  records' span are left out) or ``auto`` (``rebuilt`` for a CARMEN log whose ODOM records
  restart at the laser records' poses, i.e. a corrected log; else ``log``).
* ``ground_truth``: ``laser`` (the laser records' poses), ``none``, ``auto`` (a CARMEN log's
  laser poses unless they equal the odometry used, i.e. a raw log; a bag has none) or, for a ROS
  bag, the name of a pose topic (``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or
  ``PoseWithCovarianceStamped``, e.g. ``/ground_truth``; :func:`~gbptorch.data.rosbag.read_rosbag`'s
  ``truth_topic``): the laser's reference pose at every scan.
* ``motion``: ``auto`` (fitted when the log has ground truth, else the ``filter.motion`` config),
  ``fit`` (always fitted; needs ground truth) or ``config``. The fit
  (:func:`~gbptorch.motion.fit_motion_noise`: the four alphas, the noise floor, the Student-t
  tails and the share of steps that go against the odometry's sign) uses the records between the tracked ones (rows ``start + 1 :: stride`` when
  ``stride > 1``: records the filter is not scored on), else the tracked rows themselves.
* ``calibration_steps``: after this many updates the model learns its per-log settings from
  those scans at the filter's estimates (:meth:`~gbptorch.models.MeasurementModel.calibrate`:
  the GBP's outlier rate and range offset); ``0``: none. The learned values (motion noise and
  calibration) are in ``results.json`` (``learned``) and ``learned_<m>.json``.
* the steps: scans ``start::stride`` (of those with odometry), at most ``max_steps``.
* ``init``: ``truth`` (the first step's ground-truth pose, particles with ``init_std``),
  ``global`` (uniform over the free space) or a pose ``[x, y, theta]`` (with ``init_std``).

Outputs in the run folder, per model ``<m>``: ``trajectory_<m>.csv`` (one row per step: ``step``,
the log's scan ``index``, its timestamp ``t``, the estimate ``x, y, theta``, ``ess`` (particle
filter), ``reinitialized``, ``resampled``, ``log_marginal`` and, with ground truth,
``true_x, true_y, true_theta, position_error, heading_error``), ``replay_<m>.png`` (error and ESS
vs step); ``replay_trajectory.png`` (the map, the ground truth, dead-reckoned odometry from the
first pose, the estimates); ``results.json`` (one unit per model with the per-step data and a
summary; resumable: a rerun in the same folder with the same settings and log skips the done
models); ``replay.csv`` (the summaries).

Command lines::

    # a corrected CARMEN log (the shared ACES log): the map from the even scans at their
    # corrected poses, the odd scans tracked with the rebuilt raw odometry, the motion noise
    # fitted on the even scans, the GBP with its defaults
    python train_eval.py experiment=replay experiment.log=../shared/datasets/aces/aces.clf \\
        experiment.map_stride=2 experiment.start=1 experiment.stride=2 model=gbp
    # a bag with a reference pose topic on a map_server map
    python train_eval.py experiment=replay experiment.log=run.bag experiment.map=maps/lab.yaml \\
        experiment.ground_truth=/ground_truth 'experiment.rosbag={scan_topic: /scan, odom_topic: /odom}'
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib.pyplot as plt
import torch

from gbptorch.experiments.component_configs import filter_config
from gbptorch.experiments.configs import ReplayConfig, experiment
from gbptorch.experiments.common import (
    ResultsStore, Sensor, build_filter, build_model, check_device, check_float, check_floats, check_int,
    make_generator, model_configs, model_signature, run_signature, write_csv, write_json,
)
from gbptorch.experiments.real_log import CALIBRATION_STEPS, track_log
from gbptorch.geometry import compose, relative, wrap_angle
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.motion import fit_motion_noise
from gbptorch.plotting import plot_map, save_figure

__all__ = ["run", "ReplayLog", "load_log", "replay"]

_LOG = logging.getLogger("gbptorch")

_ODOMETRY = ("auto", "log", "rebuilt")
_GROUND_TRUTH = ("auto", "laser", "none")  # or a ROS bag's pose topic
_MOTION = ("auto", "fit", "config")
_FORMATS = ("auto", "carmen", "rosbag")
_BAG_SUFFIXES = (".bag", ".db3", ".mcap")


class ReplayLog:
    """A log prepared for replay: ``scans`` (``LaserScan (T, B)``), ``odometry (T, 3)``,
    ``truth (T, 3)`` or ``None``, ``laser_poses (T, 3)`` (the records' poses, for ``map=build``),
    ``timestamps (T,)``, ``index (T,)`` (the laser record of each row), ``all_scans`` (every
    laser record's scan, ``laser_poses`` their poses), ``odometry_source``, ``path`` and ``kind``
    (``carmen`` / ``rosbag``)."""

    def __init__(self, scans, odometry, truth, laser_poses, timestamps, index, odometry_source, path, kind,
                 all_scans=None):
        self.scans, self.odometry, self.truth, self.laser_poses = scans, odometry, truth, laser_poses
        self.all_scans = scans if all_scans is None else all_scans
        self.timestamps, self.index, self.odometry_source = timestamps, index, odometry_source
        self.path, self.kind = path, kind

    def __len__(self) -> int:
        return int(self.odometry.shape[0])


def _log_format(path: Path, log_format: str) -> str:
    if log_format != "auto":
        return log_format
    if path.is_dir() or path.suffix.lower() in _BAG_SUFFIXES:
        return "rosbag"
    return "carmen"


def load_log(path, log_format: str = "auto", odometry: str = "auto", ground_truth: str = "auto",
             range_max: Optional[float] = None, range_min: Optional[float] = None,
             rosbag: Optional[Mapping[str, Any]] = None) -> ReplayLog:
    """Read the log at ``path`` and pick its scans, odometry and ground truth (module docstring).

    Raises ``FileNotFoundError`` naming the path, ``ValueError`` naming the setting."""
    from gbptorch.data.carmen import odometry_restarts, raw_odometry_from_corrected, read_carmen, to_laser_scan

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"experiment.log: log not found: {p}")
    fmt = _log_format(p, log_format)
    if fmt == "rosbag":
        from gbptorch.data.rosbag import read_rosbag

        bag_args = dict(rosbag or {})
        if ground_truth not in _GROUND_TRUTH:
            bag_args["truth_topic"] = ground_truth
        try:
            data = read_rosbag(p, **bag_args)
        except TypeError as exc:
            raise ValueError(f"experiment.rosbag: {exc} (read_rosbag's arguments)") from None
        except ValueError as exc:
            if ground_truth not in _GROUND_TRUTH:
                raise ValueError(f"experiment.ground_truth={ground_truth}: {exc}") from None
            raise
        recs = data.laser
    else:
        if ground_truth not in _GROUND_TRUTH:
            raise ValueError(f"experiment.ground_truth must be one of {list(_GROUND_TRUTH)} or, for a ROS bag, a "
                             f"pose topic; {p} is a CARMEN log, got {ground_truth!r}")
        if rosbag:
            raise ValueError(f"experiment.rosbag {dict(rosbag)} applies to ROS bags only; {p} is a CARMEN log "
                             f"(remove the setting, or set experiment.log_format=rosbag for a bag)")
        data = read_carmen(p)
        recs = data.flaser if data.flaser is not None else data.robotlaser
    if recs is None or len(recs) == 0:
        raise ValueError(f"experiment.log: {p} holds no laser scans with poses (FLASER / ROBOTLASER1 / LaserScan)")
    scans = to_laser_scan(recs, range_max=range_max, range_min=range_min)
    index = torch.arange(len(recs))
    laser_poses = recs.laser_poses.to(torch.float64)
    if fmt == "rosbag":
        if odometry == "rebuilt":
            raise ValueError("experiment.odometry=rebuilt needs a corrected CARMEN log; a bag's odometry is 'log'")
        source, odom = "log", laser_poses  # the laser pose in the odometry frame
        if ground_truth not in _GROUND_TRUTH:
            truth = data.truth_poses.to(torch.float64)
        else:
            truth = laser_poses if ground_truth == "laser" else None
    else:
        corrected = False
        if data.odom is not None and len(data.odom):
            corrected = bool(odometry_restarts(data).any())
        source = ("rebuilt" if corrected else "log") if odometry == "auto" else odometry
        if source == "rebuilt":
            if data.odom is None or len(data.odom) == 0:
                raise ValueError(f"experiment.odometry=rebuilt: {p} has no ODOM records to rebuild the raw "
                                 f"odometry from")
            raw = raw_odometry_from_corrected(data, laser="flaser" if recs is data.flaser else "robotlaser",
                                              outside="drop")
            index = raw.flaser_index.long()
            odom = raw.poses.to(torch.float64)
        else:
            odom = recs.odom_poses.to(torch.float64)
        if ground_truth == "laser":
            truth = laser_poses[index]
        elif ground_truth == "auto":
            same = bool(torch.allclose(laser_poses[index], odom, atol=1e-6, rtol=0.0))
            truth = None if same else laser_poses[index]
        else:
            truth = None
    return ReplayLog(scans[index], odom, truth, laser_poses, recs.timestamps.to(torch.float64)[index], index,
                     source, str(p), fmt, all_scans=scans)


def _fingerprint(path: Path) -> str:
    """sha256 of the log's bytes (a bag folder: of its files' names, sizes and contents)."""
    h = hashlib.sha256()
    files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def _load_grid(map_spec: Any, grid: Optional[OccupancyGrid], data: ReplayLog, map_stride: int, map_offset: int,
               map_settings: Mapping[str, Any], out: Path) -> OccupancyGrid:
    if map_spec == "config":
        if grid is None:
            raise ValueError("experiment.map=config needs the map config group's grid")
        return grid
    if map_spec == "build":
        from gbptorch.mapping import build_map
        from gbptorch.maps.io import save_map

        n = data.laser_poses.shape[0]
        sel = torch.arange(map_offset, n, map_stride)
        if sel.numel() == 0:
            raise ValueError(f"experiment.map_offset={map_offset} leaves no scans of the {n} in the log to build "
                             f"the map")
        # every laser record may build the map (also those without odometry)
        try:
            res = build_map(data.all_scans[sel], data.laser_poses[sel], name=f"{Path(data.path).name}-map",
                            **dict(map_settings))
        except TypeError as exc:
            raise ValueError(f"experiment.map_settings: {exc} (build_map's arguments)") from None
        save_map(res.grid, out / "map.yaml")
        return res.grid
    from gbptorch.maps.io import load_map

    p = Path(str(map_spec))
    if not p.is_file():
        raise FileNotFoundError(f"experiment.map: map yaml not found: {p} (or use 'build' / 'config')")
    return load_map(p)


def replay(filt, data: ReplayLog, steps: Sequence[int], calibration_steps: int = CALIBRATION_STEPS,
           timings: Optional[dict] = None) -> tuple[torch.Tensor, list, dict]:
    """Run any filter (:class:`~gbptorch.filters.Filter`) over the rows ``steps`` of ``data`` from
    its current belief, the model calibrated on the first ``calibration_steps`` scans
    (:func:`~gbptorch.experiments.real_log.track_log`; ``timings`` gets its
    ``calibration_seconds``): the estimates ``(S, 3)`` float64, the
    :class:`~gbptorch.filters.UpdateInfo` of each update and the model's learned values."""
    return track_log(filt, data.odometry, data.scans, steps, calibration_steps, source=Path(data.path).name,
                     timings=timings)


def _fit_motion(data: ReplayLog, steps: Sequence[int], stride: int, mode: str) -> Optional[dict]:
    """The motion noise fitted to the log's ground truth (module docstring), or ``None``."""
    if mode == "config" or (mode == "auto" and data.truth is None):
        return None
    if data.truth is None:
        raise ValueError(f"experiment.motion=fit needs ground truth, and {data.path} has none; set "
                         f"experiment.motion=config (the filter.motion settings) or name the ground truth")
    if stride > 1:
        rows, used = list(range((steps[0] + 1) % stride, len(data), stride)), "records between the tracked ones"
    else:
        rows, used = list(steps), "the tracked records"
    if len(rows) < 5:
        rows, used = list(steps), "the tracked records"
    try:
        fit = fit_motion_noise(data.odometry[rows], data.truth[rows])
    except ValueError as exc:
        raise ValueError(f"experiment.motion={mode}: fitting the motion noise to the ground truth of {data.path} "
                         f"failed: {exc}") from None
    _LOG.info("replay: motion noise fitted on %d %s: %s", len(rows), used, fit)
    return dict(motion=fit.settings(), records=len(rows), fitted_on=used)


@experiment(ReplayConfig)
def run(grid: Optional[OccupancyGrid], sensor: Mapping[str, Any], output_dir, seed: int = 0, device="cpu", *,
        model: Optional[Mapping[str, Any]] = None, model_library: Optional[Mapping[str, Any]] = None,
        filter: Optional[Mapping[str, Any]] = None, models: Any, log: Optional[str], log_format: str, map: Any,
        map_stride: int, map_offset: int, map_settings: Optional[Mapping[str, Any]], num_beams: Optional[int],
        num_particles: Optional[int], odometry: str, ground_truth: str, range_max: Optional[float],
        range_min: Optional[float], start: int, stride: int, max_steps: Optional[int], init: Any,
        init_std: Sequence[float], caster: Optional[str], rosbag: Optional[Mapping[str, Any]],
        motion: str, calibration_steps: int, cache_dir: Optional[str]) -> dict:
    """Replay the log (module docstring); returns the results dict (also in ``results.json``)."""
    params = dict(locals())
    check_device(device)
    if not log:
        raise ValueError("experiment.log must be the path of a CARMEN log or a ROS bag, got null")
    if log_format not in _FORMATS:
        raise ValueError(f"experiment.log_format must be one of {list(_FORMATS)}, got {log_format!r}")
    if odometry not in _ODOMETRY:
        raise ValueError(f"experiment.odometry must be one of {list(_ODOMETRY)}, got {odometry!r}")
    if not isinstance(ground_truth, str) or not ground_truth.strip():
        raise ValueError(f"experiment.ground_truth must be one of {list(_GROUND_TRUTH)} or a ROS bag's pose topic, "
                         f"got {ground_truth!r}")
    if motion not in _MOTION:
        raise ValueError(f"experiment.motion must be one of {list(_MOTION)}, got {motion!r}")
    check_int("experiment.calibration_steps", calibration_steps, minimum=0)
    if map is None or (isinstance(map, str) and not map.strip()):
        raise ValueError("experiment.map must be a map_server yaml path, 'build' or 'config', got "
                         f"{map!r}")
    check_int("experiment.map_stride", map_stride)
    check_int("experiment.map_offset", map_offset, minimum=0)
    check_int("experiment.num_beams", num_beams, optional=True)
    check_int("experiment.num_particles", num_particles, optional=True)
    check_int("experiment.start", start, minimum=0)
    check_int("experiment.stride", stride)
    check_int("experiment.max_steps", max_steps, optional=True)
    check_float("experiment.range_max", range_max, low=0.0, low_open=True, optional=True)
    check_float("experiment.range_min", range_min, low=0.0, optional=True)
    check_floats("experiment.init_std", init_std, length=3, low=0.0)
    if not (init in ("truth", "global") or (not isinstance(init, str))):
        raise ValueError(f"experiment.init must be 'truth', 'global' or a pose [x, y, theta], got {init!r}")
    init_pose = None if isinstance(init, str) else check_floats("experiment.init", init, length=3)
    if map_settings is not None and not isinstance(map_settings, Mapping):
        raise ValueError(f"experiment.map_settings must be a mapping of build_map arguments, got {map_settings!r}")
    if rosbag is not None and not isinstance(rosbag, Mapping):
        raise ValueError(f"experiment.rosbag must be a mapping of read_rosbag arguments, got {rosbag!r}")
    mcfgs = model_configs(models, model, model_library)
    fcfg = dict(filter or filter_config())
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)

    t_start = time.perf_counter()
    data = load_log(log, log_format, odometry, ground_truth, range_max, range_min, rosbag)
    if init == "truth" and data.truth is None:
        raise ValueError(f"experiment.init=truth needs ground truth, and {data.path} has none "
                         f"(ground_truth={ground_truth}); set experiment.init to 'global' or [x, y, theta]")
    steps = list(range(start, len(data), stride))[:max_steps]
    if not steps:
        raise ValueError(f"experiment.start={start} leaves no steps of the {len(data)} scans with odometry")
    the_map = _load_grid(map, grid, data, map_stride, map_offset, map_settings or {}, out).to(device)
    _LOG.info("replay %s (%d steps, %s odometry, %s) on map %s", data.path, len(steps), data.odometry_source,
              "with ground truth" if data.truth is not None else "no ground truth", the_map)
    scans = data.scans if num_beams is None else _subsample(data.scans, num_beams)
    scans = scans.to(device=device, dtype=torch.get_default_dtype())
    data.scans = scans
    from gbptorch.raycast import make_caster
    from gbptorch.sim import ScanSimulator

    caster_kind = str(caster if caster is not None else sensor.get("caster", "exact"))
    rc = make_caster(caster_kind, the_map, float(scans.range_max))
    sens = Sensor(scans.angles, rc, ScanSimulator(rc, range_min=float(scans.range_min)), float(scans.range_min),
                  float(scans.range_max))

    fitted = _fit_motion(data, steps, stride, motion)
    if fitted is not None:
        fcfg["motion"] = {**dict(fcfg.get("motion") or {}), **fitted["motion"]}
    settings = run_signature(params, the_map, filter=fcfg, log_fingerprint=_fingerprint(Path(log)),
                             map_source=str(map), caster=caster_kind, odometry_used=data.odometry_source)
    store = ResultsStore(out / "results.json", settings,
                         header=dict(experiment="replay", log=str(log), map=the_map.name, models=list(mcfgs),
                                     num_beams=scans.num_beams, steps=len(steps),
                                     odometry=data.odometry_source, ground_truth=data.truth is not None))
    for name, mcfg in mcfgs.items():
        usig = model_signature(mcfg)
        if store.has(name, usig):
            _LOG.info("replay %s: stored in %s", name, store.path)
            continue
        mdl = build_model(mcfg, the_map, sens, make_generator(seed, "model", name), cache_dir=cache_dir,
                          record_dir=out)
        filt = build_filter(fcfg, mdl, the_map, make_generator(seed, "filter", name), num_particles)
        first = steps[0]
        std = torch.as_tensor(init_std, dtype=torch.float64)
        if init == "global":
            filt.initialize_uniform()
        else:
            mean = data.truth[first] if init == "truth" else torch.tensor(init_pose, dtype=torch.float64)
            filt.initialize_gaussian(mean, torch.diag(std ** 2))
        t0 = time.perf_counter()
        timings = {"calibration_seconds": 0.0}
        est, infos, calibrated = replay(filt, data, steps, calibration_steps, timings)
        # seconds per step: predict + update; the one-off calibration apart
        sec = (time.perf_counter() - t0 - timings["calibration_seconds"]) / len(steps)
        unit = _unit(name, data, steps, est.cpu(), infos, sec)
        unit["learned"] = dict(motion=fitted, calibration=calibrated,
                               calibration_seconds=timings["calibration_seconds"])
        write_json(dict(model=name, **unit["learned"]), out / f"learned_{_safe(name)}.json")
        store.put(name, unit, usig)
        s = unit["summary"]
        _LOG.info("replay %-16s %d steps: mean error %s, %d reinitialisations, mean ESS %s (%.3f s/step)", name,
                  len(steps), "n/a" if s["mean_error"] is None else f"{s['mean_error']:.3f} m",
                  s["reinitializations"], "n/a" if s["mean_ess"] is None else f"{s['mean_ess']:.1f}", sec)
    units = {name: store[name] for name in mcfgs}
    for name, u in units.items():
        write_csv(u["rows"], out / f"trajectory_{_safe(name)}.csv")
        _plot_steps(name, u, out / f"replay_{_safe(name)}.png")
    write_csv([dict(model=name, **u["summary"]) for name, u in units.items()], out / "replay.csv")
    _plot_trajectory(the_map, data, steps, units, out / "replay_trajectory.png")
    store.update(summary={name: u["summary"] for name, u in units.items()}, motion_fit=fitted,
                 total_seconds=time.perf_counter() - t_start)
    return store.data


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _subsample(scans, num_beams: int):
    if num_beams >= scans.num_beams:
        if num_beams > scans.num_beams:
            _LOG.info("replay: the log has %d beams (experiment.num_beams=%d): all of them are used", scans.num_beams,
                      num_beams)
        return scans
    return scans.subsample(num_beams)


def _unit(name: str, data: ReplayLog, steps: Sequence[int], est: torch.Tensor, infos: list, sec: float) -> dict:
    rows = []
    pos = head = None
    if data.truth is not None:
        g = data.truth[list(steps)]
        pos = torch.linalg.vector_norm(est[:, :2] - g[:, :2], dim=-1)
        head = wrap_angle(est[:, 2] - g[:, 2]).abs()
    for k, (i, info) in enumerate(zip(steps, infos)):
        row = dict(step=k, index=int(data.index[i]), t=float(data.timestamps[i]), x=float(est[k, 0]),
                   y=float(est[k, 1]), theta=float(est[k, 2]), ess=info.ess, reinitialized=int(info.reinitialized),
                   resampled=int(info.resampled), num_particles=info.num_particles,
                   log_marginal=(None if info.log_marginal is None or isinstance(info.log_marginal, torch.Tensor)
                                 else float(info.log_marginal)))
        if pos is not None:
            row.update(true_x=float(g[k, 0]), true_y=float(g[k, 1]), true_theta=float(g[k, 2]),
                       position_error=float(pos[k]), heading_error=float(head[k]))
        rows.append(row)
    ess = [r["ess"] for r in rows if r["ess"] is not None]
    degenerate: dict[str, int] = {}
    for info in infos:  # updates that carried no information (the filters warn once per run)
        for kind in info.details.get("degenerate", ()):
            degenerate[kind] = degenerate.get(kind, 0) + 1
    summary = dict(steps=len(rows), reinitializations=sum(r["reinitialized"] for r in rows),
                   degenerate_updates=degenerate,
                   resamplings=sum(r["resampled"] for r in rows),
                   mean_ess=sum(ess) / len(ess) if ess else None, min_ess=min(ess) if ess else None,
                   mean_error=None, median_error=None, p95_error=None, final_error=None, max_error=None,
                   mean_heading_error=None, seconds_per_step=sec)
    if pos is not None:
        summary.update(mean_error=float(pos.mean()), median_error=float(pos.median()),
                       p95_error=float(pos.quantile(0.95)), final_error=float(pos[-1]), max_error=float(pos.max()),
                       mean_heading_error=float(head.mean()))
    return dict(model=name, rows=rows, summary=summary)


def _plot_trajectory(grid: OccupancyGrid, data: ReplayLog, steps: Sequence[int], units: Mapping[str, Any],
                     path: Path) -> None:
    fig, ax = plt.subplots(figsize=(9, 7))
    plot_map(grid.to("cpu"), ax)
    idx = list(steps)
    if data.truth is not None:
        g = data.truth[idx]
        ax.plot(g[:, 0], g[:, 1], "k--", lw=1.2, label="ground truth")
    first = next(iter(units.values()))["rows"][0] if units else None
    if first is not None:
        # dead reckoning: the odometry increments composed from the first estimate (or truth)
        anchor = (data.truth[idx[0]] if data.truth is not None
                  else torch.tensor([first["x"], first["y"], first["theta"]], dtype=torch.float64))
        od = data.odometry[idx]
        dr = compose(anchor.expand_as(od), relative(od[:1].expand_as(od), od))
        ax.plot(dr[:, 0], dr[:, 1], color="tab:gray", lw=0.8, alpha=0.8, label="odometry")
    for name, u in units.items():
        xs, ys = [r["x"] for r in u["rows"]], [r["y"] for r in u["rows"]]
        ax.plot(xs, ys, lw=1.2, label=name)
        re = [r for r in u["rows"] if r["reinitialized"]]
        if re:
            ax.plot([r["x"] for r in re], [r["y"] for r in re], "rx", ms=6)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"replay: {Path(data.path).name} on {grid.name}")
    save_figure(fig, path)


def _plot_steps(name: str, unit: Mapping[str, Any], path: Path) -> None:
    rows = unit["rows"]
    has_err = "position_error" in rows[0]
    fig, axes = plt.subplots(2 if has_err else 1, 1, figsize=(8, 6 if has_err else 3.2), sharex=True, squeeze=False)
    k = [r["step"] for r in rows]
    ax_e = axes[0, 0] if has_err else None
    ax_s = axes[-1, 0]
    if ax_e is not None:
        ax_e.plot(k, [r["position_error"] for r in rows], color="tab:blue")
        ax_e.set_ylabel("position error [m]")
        ax_e.set_ylim(bottom=0)
        ax_e.grid(alpha=0.3)
    ess = [math.nan if r["ess"] is None else r["ess"] for r in rows]
    ax_s.plot(k, ess, color="tab:green")
    ax_s.set_ylabel("ESS")
    ax_s.set_xlabel("step")
    ax_s.set_ylim(bottom=0)
    ax_s.grid(alpha=0.3)
    for r in rows:
        if r["reinitialized"]:
            for ax in axes[:, 0]:
                ax.axvline(r["step"], color="tab:red", lw=0.8, alpha=0.7)
    axes[0, 0].set_title(f"{name}: {unit['summary']['steps']} steps, {unit['summary']['reinitializations']} "
                         f"reinitialisations")
    save_figure(fig, path)
