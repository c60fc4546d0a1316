"""The experiments' settings: one dataclass per experiment, the single source of their defaults.

Each class is registered in Hydra's ConfigStore as ``experiment/<name>`` (so
``python train_eval.py experiment=tracking experiment.num_runs=5`` composes it, type-checked:
``experiment.num_runs=abc`` and unknown keys are rejected by Hydra, naming the key), and the
experiment's ``run`` function takes its defaults from the same class through :func:`experiment`
(a library call ``tracking.run(grid, sensor, out, num_runs=5)`` gets the same defaults; an
unknown setting raises ``ValueError`` naming it). ``python train_eval.py experiment=kld --cfg job``
prints the composed settings.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import inspect
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional

__all__ = ["experiment", "register_configs", "EXPERIMENT_CONFIGS", "SimulateConfig", "TrackingConfig",
           "GlobalLocalizationConfig", "KLDConfig", "CompareConfig", "ReplayConfig", "PredictiveConfig",
           "HeteroFitConfig", "TimingConfig"]

_MOTION_NOISE = [0.0025, 0.0025, 0.0025, 0.0025]  # odometry corruption of the simulated runs (alphas)


def _list(*values: Any):
    return field(default_factory=lambda: list(values))


@dataclass
class SimulateConfig:
    """Simulate scans at random free poses of the map; results.json and a plot of the beams."""

    name: str = "simulate"
    _target_: str = "gbptorch.experiments.simulate.run"
    num_poses: int = 6
    clearance: float = 0.4                  # m from the nearest obstacle


@dataclass
class TrackingConfig:
    """Position tracking with MCL along a tour (paper Fig. 5a,b); gbptorch/experiments/tracking.py.
    ``experiment=tracking 'experiment.num_beams=[31,61,181]' experiment.max_steps=200``."""

    name: str = "tracking"
    _target_: str = "gbptorch.experiments.tracking.run"
    models: Optional[List[str]] = _list("beam", "likelihood_field", "gbp")  # null: the `model` group's choice
    num_beams: Any = _list(31)              # int or list; null: the sensor's num_beams
    num_runs: int = 3
    num_particles: Optional[int] = 300      # null: the filter config's
    waypoints: Any = "auto"                 # office tour; [[x, y], ...] for other maps
    step: float = 0.25                      # m per step
    turn_step_deg: float = 30.0
    max_steps: Optional[int] = 60           # null: the whole tour (542 steps on office)
    motion_noise: List[float] = _list(*_MOTION_NOISE)
    init_std: List[float] = _list(0.1, 0.1, 0.05)  # initial particle spread around the true pose (m, m, rad)
    divergence_threshold: float = 1.0       # m, final error counted as divergence
    cache_dir: Optional[str] = None         # override the models' cache_dir (GBP fits)


@dataclass
class GlobalLocalizationConfig:
    """Global localization success vs particle count (paper Fig. 5c)."""

    name: str = "global_localization"
    _target_: str = "gbptorch.experiments.global_localization.run"
    models: Optional[List[str]] = _list("beam", "likelihood_field", "gbp")
    num_beams: Optional[int] = 31
    num_particles: List[int] = _list(1000, 5000, 20000)  # success needs >= 5k particles on office
    num_trials: int = 10
    integrations: int = 8                   # K scans integrated before the success test
    success_radius: float = 0.3             # m
    success_fraction: float = 0.95          # of the particle weight within success_radius
    waypoints: Any = "auto"
    step: float = 0.25
    turn_step_deg: float = 30.0
    motion_noise: List[float] = _list(*_MOTION_NOISE)
    cache_dir: Optional[str] = None


@dataclass
class KLDConfig:
    """KL-D of the pose posterior on a 3-D cell grid (paper Fig. 6); gbptorch/experiments/kld.py.
    ``experiment=kld map=cluttered``."""

    name: str = "kld"
    _target_: str = "gbptorch.experiments.kld.run"
    models: Optional[List[str]] = _list("uniform", "beam", "likelihood_field", "gbp")
    num_beams: Any = _list(31, 61, 181)     # int or list of beam counts in one run; null: the sensor's
    bounds: Optional[List[float]] = _list(0.0, 10.0, 0.0, 8.0)  # [xmin, xmax, ymin, ymax] m; null: whole map
    cell_size: float = 0.5                  # m
    heading_bins: int = 8                   # 45 degree cells
    samples: int = 16                       # oversample x samples candidates per cell decide its free fraction
    # poses per cell for p(z | X), the same for every model (the GBP's local model, the point models'
    # Monte-Carlo average, the oracle); int or list (the first is the headline unit, the others add
    # <model>/<beams>/S<n> on the first n of the same poses); null: `samples`
    region_samples: Any = 128
    oversample: int = 4                     # candidates per sample when looking for free poses
    min_free_fraction: float = 0.25         # a cell belongs to the state space if this much of it is free
    clearance: float = 0.0                  # m, sample / test poses keep this far from obstacles
    num_true_cells: Optional[int] = 20      # seeded subset of true cells (null: all)
    test_scans: int = 5                     # test scans per true cell
    epsilon: float = 1e-10                  # added to the empty cells of the ground truth
    epsilon_sensitivity: Optional[List[float]] = _list(1e-6, 1e-10, 1e-20)  # every variant also at these
    # the protocol (module docstring of kld.py; every variant of direction x aggregation is stored)
    direction: str = "truth_model"          # KL(truth || model) | model_truth: KL(model || truth), literally
    aggregation: str = "product"            # the scans' log-likelihoods summed | sum: their likelihoods summed
    region: str = "monte_carlo"             # point models: average over the cell's samples | centre: at the centre
    outliers: bool = True                   # test scans with the sensor's short / max / random readings
    max_range_readings: str = "keep"        # keep | drop (invalid for every model)
    oracle: bool = True                     # with a GBP in models: also oracle_gaussian (per-cell moment-matched)
    untempered: bool = True                 # also score each tempered GBP untempered (<name>_untempered)
    cache_casts: bool = True                # keep the cells' ray casts in the run folder (resume)
    cache_dir: Optional[str] = None         # override the models' cache_dir (GBP fits)


def _compare_kld() -> Dict[str, Any]:
    # a quick look, not the study: 16 poses per cell and no extra rows (the study: experiment=kld)
    return dict(bounds=[0.0, 10.0, 0.0, 8.0], cell_size=0.5, heading_bins=8, samples=16, region_samples=16,
                num_true_cells=20, test_scans=5, oracle=False, untempered=False)


@dataclass
class CompareConfig:
    """The default job: uniform / beam / likelihood field / GBP on the office, MCL tracking plus a
    tiny KL-D study (gbptorch/experiments/compare.py). ``experiment.kld=null`` skips the KL-D."""

    name: str = "compare"
    _target_: str = "gbptorch.experiments.compare.run"
    models: Optional[List[str]] = _list("uniform", "beam", "likelihood_field", "gbp")
    num_beams: Optional[int] = 31           # null: the sensor's num_beams
    num_runs: int = 3
    num_particles: Optional[int] = 300      # null: the filter config's
    waypoints: Any = "auto"
    step: float = 0.25
    turn_step_deg: float = 30.0
    max_steps: Optional[int] = 40
    motion_noise: List[float] = _list(*_MOTION_NOISE)
    init_std: List[float] = _list(0.1, 0.1, 0.05)
    divergence_threshold: float = 1.0
    kld: Optional[Dict[str, Any]] = field(default_factory=_compare_kld)  # KLDConfig settings; null: skip
    cache_dir: Optional[str] = None


@dataclass
class ReplayConfig:
    """Replay a recorded log (CARMEN .log/.gz or a ROS bag) with a model and a filter on a map
    (gbptorch/experiments/replay.py). ``experiment=replay experiment.log=run.log.gz``."""

    name: str = "replay"
    _target_: str = "gbptorch.experiments.replay.run"
    log: Optional[str] = None               # required: a CARMEN log or a ROS bag (.bag, ROS 2 folder, .db3/.mcap)
    log_format: str = "auto"                # auto (by suffix) | carmen | rosbag
    # (Any, not Optional[Dict]: OmegaConf cannot merge a mapping override into a typed None)
    rosbag: Any = None                      # read_rosbag arguments: scan_topic, odom_topic, pose_source, ...
    map: Any = "build"                      # a map_server yaml | build (from the log) | config (the map group)
    map_stride: int = 1                     # map=build: scans map_offset::map_stride build the map
    map_offset: int = 0
    map_settings: Any = None                # map=build: build_map arguments (resolution, l_free, ...)
    models: Optional[List[str]] = None      # null: the `model` group's choice
    num_beams: Optional[int] = 61           # an evenly spaced subset (all when the log has fewer); null: all
    num_particles: Optional[int] = None     # null: the filter config's
    odometry: str = "auto"                  # auto | log | rebuilt (raw odometry of a corrected CARMEN log)
    ground_truth: str = "auto"              # auto | laser | none | a ROS bag's pose topic (e.g. /ground_truth)
    motion: str = "auto"                    # auto (fitted when there is ground truth, else filter.motion) | fit | config
    calibration_steps: int = 20             # the model learns its per-log settings from the first scans (0: none)
    range_max: Optional[float] = None       # m; null: the log's (CARMEN: its largest reading)
    range_min: Optional[float] = None       # m; null: the log's (CARMEN: 0)
    start: int = 0                          # first step
    stride: int = 1                         # every stride-th scan
    max_steps: Optional[int] = None         # null: to the end of the log
    init: Any = "truth"                     # truth | global | [x, y, theta]
    init_std: List[float] = _list(0.1, 0.1, 0.05)  # m, m, rad
    caster: Optional[str] = None            # null: the sensor group's caster; exact | marching | lut
    cache_dir: Optional[str] = None


@dataclass
class PredictiveConfig:
    """The GBP's predictive distribution of the range over the beam angle at one pose (paper
    Fig. 1); gbptorch/experiments/predictive.py. ``experiment=predictive experiment.pose=[x,y,theta]``."""

    name: str = "predictive"
    _target_: str = "gbptorch.experiments.predictive.run"
    models: Any = "gbp"                     # GBP configs of the model library: a name, a list or a mapping
    pose: Optional[List[float]] = field(default_factory=lambda: [3.0, 7.0, 0.3])  # free; null: seeded random
    clearance: float = 0.5                  # m, for the random pose
    sigma_x: Optional[List[float]] = field(default_factory=lambda: [0.0, 0.0, 0.0872665])  # heading +-5 deg; null: the model's
    samples: Optional[int] = 32             # S casts of the local model; null: the model's
    num_beams: Optional[int] = 31           # training beams; null: the sensor's
    num_test_angles: int = 361              # dense prediction grid over the field of view
    test_scans: int = 20                    # held-out simulated scans at poses drawn like the casts
    band: float = 2.0                       # +- band sigma
    cache_dir: Optional[str] = None         # override the models' cache_dir (GBP fits)


@dataclass
class HeteroFitConfig:
    """Most likely heteroscedastic GP vs a constant-noise GP on ray-cast scans from an uncertain
    heading (paper Fig. 3); gbptorch/experiments/hetero_fit.py. ``experiment=hetero_fit``."""

    name: str = "hetero_fit"
    _target_: str = "gbptorch.experiments.hetero_fit.run"
    num_poses: int = 10                     # seeded random free poses
    samples: int = 10                       # S training scans per pose (S x B points per fit)
    test_scans: int = 10                    # held-out scans per pose
    num_beams: Optional[int] = 31           # null: the sensor's
    sigma_x: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0872665])  # heading sigma 5 deg
    noise_std: Optional[float] = None       # m, Gaussian range noise on the casts; null: the sensor's noise.sigma_hit
    nu: float = 2.5                         # Matern smoothness of the range kernel
    distance: str = "unwrapped"             # angular distance of both kernels: unwrapped | arc | chordal
    max_iter: int = 20                      # heteroscedastic rounds at most (stops when the marginal likelihood stops improving)
    max_steps: int = 100                    # L-BFGS steps per GP fit
    num_test_angles: int = 181              # prediction curves in the plot
    band: float = 2.0                       # +- band sigma in the plot
    clearance: float = 0.3                  # m from obstacles for the random poses
    plot_pose: Optional[int] = None         # pose index to plot; null: the pose with the largest noise contrast


def _timing_likelihood() -> Dict[str, Any]:
    return dict(solvers=["full", "dense", "state_space"], beams=[31, 61, 121, 241, 481],
                samples=16, particles=100, full_particles=2, repeats=5, warmup=1, full_max_points=2000,
                reference="dense", model={})


@dataclass
class TimingConfig:
    """Run time vs problem size (paper Fig. 4; gbptorch/experiments/timing.py): (1) a full filter
    iteration (simulate, predict, build + evaluate) vs particles per model; (2) the GBP likelihood
    vs the number of training points S x B per solver (the paper's full S*B GP, the replicate-
    reduced dense solvers, the O(B) state-space solver; ``likelihood`` keys: solvers, beams (B),
    samples (S), particles per timed call, full_particles scored by the full GP, repeats (the
    minimum is reported), warmup, full_max_points (the full GP is skipped above, logged),
    reference (max_rel_diff of every solver to it), model (GBPModel arguments))."""

    name: str = "timing"
    _target_: str = "gbptorch.experiments.timing.run"
    models: Optional[List[str]] = _list("beam", "likelihood_field", "gbp")  # [] skips the filter part
    num_beams: Optional[int] = 31
    num_particles: List[int] = _list(100, 300, 1000, 3000)
    repeats: int = 3
    warmup: int = 1
    likelihood: Any = field(default_factory=_timing_likelihood)  # null skips the solver part
    cache_dir: Optional[str] = None


#: experiment name -> its config class (registered as ``experiment/<name>``)
EXPERIMENT_CONFIGS: Dict[str, type] = {cls().name: cls for cls in (
    SimulateConfig, TrackingConfig, GlobalLocalizationConfig, KLDConfig, CompareConfig, ReplayConfig,
    PredictiveConfig, HeteroFitConfig, TimingConfig)}

_PASSED = ("model", "model_library", "filter")  # configs handed over by train_eval.py, not settings


def experiment(config: type) -> Callable:
    """Decorator of an experiment's ``run(grid, sensor, output_dir, seed, device, *, <settings>)``
    whose settings are keyword-only without defaults: the wrapper fills them from ``config``'s
    defaults, passes ``model`` / ``model_library`` / ``filter`` through when ``run`` takes them,
    and raises ``ValueError`` naming any unknown setting."""
    names = [f.name for f in dataclasses.fields(config) if f.name not in ("name", "_target_")]
    label = config().name

    def deco(fn: Callable) -> Callable:
        takes = set(inspect.signature(fn).parameters)
        missing = sorted(set(names) - takes)
        if missing:
            raise TypeError(f"{fn.__module__}.{fn.__name__} does not take the settings {missing} of {config.__name__}")

        @functools.wraps(fn)
        def run(grid, sensor, output_dir, seed: int = 0, device="cpu", **kwargs):
            unknown = sorted(k for k in kwargs if k not in names and not (k in _PASSED and k in takes))
            if unknown:
                raise ValueError(f"experiment {label}: unknown settings {unknown}; its settings are {names}")
            defaults = config()
            settings = {n: copy.deepcopy(getattr(defaults, n)) for n in names}
            settings.update(kwargs)
            return fn(grid, sensor, output_dir, seed=seed, device=device, **settings)

        run.config = config  # type: ignore[attr-defined]
        return run

    return deco


def register_configs() -> None:
    """Store every experiment's config (:data:`EXPERIMENT_CONFIGS`) in Hydra's ConfigStore as
    ``experiment/<name>`` (idempotent)."""
    from hydra.core.config_store import ConfigStore

    from gbptorch.experiments.component_configs import register_component_configs

    cs = ConfigStore.instance()
    for name, cls in EXPERIMENT_CONFIGS.items():
        cs.store(group="experiment", name=name, node=cls)
    register_component_configs()
