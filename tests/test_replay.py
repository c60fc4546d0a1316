"""experiment=replay: a model and a filter along a recorded log (a synthetic CARMEN log here),
and ParticleFilter.run's per-step diagnostics."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch
from hydra import compose

from gbptorch.data.carmen import flaser_angles
from gbptorch.experiments import common
from gbptorch.filters import ParticleFilter, UpdateInfo
from gbptorch.maps import synthetic
from gbptorch.maps.io import save_map
from gbptorch.models import LikelihoodFieldModel
from gbptorch.motion import OdometryMotionModel
from gbptorch.raycast import make_caster
from gbptorch.sim import ScanSimulator, simulate_run

ROOT = Path(__file__).resolve().parents[1]
RANGE_MAX = 8.0
STEPS = 40
PARTICLES = 200


def _load_train_eval():
    spec = importlib.util.spec_from_file_location("train_eval_under_test_replay", ROOT / "train_eval.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


train_eval = _load_train_eval()


@pytest.fixture(scope="module")
def office():
    return synthetic.office()


@pytest.fixture(scope="module")
def sim_run(office):
    sim = ScanSimulator(make_caster("exact", office, RANGE_MAX), sigma_hit=0.02)
    return simulate_run(office, synthetic.office_waypoints(0), sim, flaser_angles(61), step=0.25,
                        motion_noise=(0.0025, 0.0025, 0.0025, 0.0025), generator=torch.Generator().manual_seed(3),
                        odom_start=(10.0, -5.0, 1.0), max_steps=STEPS)


def _write_log(path: Path, run) -> Path:
    """A CARMEN log of the run: FLASER records with the true pose as the laser pose and the noisy
    odometry as the odometry pose (max-range readings written as RANGE_MAX)."""
    lines = ["# message formats defined: PARAM SYNC ODOM FLASER\n"]
    ranges = torch.nan_to_num(run.scans.ranges, posinf=RANGE_MAX).clamp(max=RANGE_MAX)
    for t in range(len(run)):
        r = " ".join(f"{float(v):.4f}" for v in ranges[t])
        p, o = run.true_poses[t].tolist(), run.odometry[t].tolist()
        ts = 100.0 + 0.2 * t
        lines.append(f"FLASER {ranges.shape[1]} {r} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {o[0]:.6f} {o[1]:.6f} "
                     f"{o[2]:.6f} {ts:.3f} sim {ts + 0.01:.3f}\n")
    path.write_text("".join(lines))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory, office, sim_run):
    d = tmp_path_factory.mktemp("replay_inputs")
    return dict(log=_write_log(d / "sim.log", sim_run), map=save_map(office, d / "office.yaml"))


def _overrides(files, *extra) -> list[str]:
    return ["experiment=replay", f"experiment.log={files['log']}", f"experiment.map={files['map']}",
            "model=likelihood_field", f"experiment.range_max={RANGE_MAX}", f"experiment.num_particles={PARTICLES}",
            "experiment.num_beams=31", "experiment.caster=exact", *extra]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture()
def no_figures(monkeypatch):
    """Speed only: the replay's two figures are not drawn (test_replay_tracks_synthetic_log and
    test_replay_global_and_explicit_init check them)."""
    from gbptorch.experiments import replay

    monkeypatch.setattr(replay, "_plot_steps", lambda *a, **k: None)
    monkeypatch.setattr(replay, "_plot_trajectory", lambda *a, **k: None)


@pytest.fixture()
def recorded(monkeypatch):
    """Every UpdateInfo ParticleFilter.update returns (and stores in last_update), in order."""
    infos: list[UpdateInfo] = []
    update = ParticleFilter.update

    def spy(self, *args, **kwargs):
        info = update(self, *args, **kwargs)
        assert info is self.last_update
        infos.append(info)
        return info

    monkeypatch.setattr(ParticleFilter, "update", spy)
    return infos


def test_replay_tracks_synthetic_log(hydra_conf, compose_quick, files, tmp_path, sim_run, recorded, monkeypatch):
    cfg = compose_quick(*_overrides(files))
    results = train_eval.run_experiment(cfg, tmp_path)
    rows = _rows(tmp_path / "trajectory_likelihood_field.csv")
    assert len(rows) == STEPS
    assert [int(r["index"]) for r in rows] == list(range(STEPS))
    assert float(rows[1]["t"]) == pytest.approx(100.2)
    for name in ("replay_trajectory.png", "replay_likelihood_field.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    assert (tmp_path / "replay.csv").exists()
    err = torch.tensor([float(r["position_error"]) for r in rows])
    assert float(err.mean()) < 0.15 and float(err.max()) < 0.4, err
    head = torch.tensor([float(r["heading_error"]) for r in rows])
    assert float(head.max()) < 0.2
    true = torch.tensor([[float(r["true_x"]), float(r["true_y"])] for r in rows], dtype=torch.float64)
    torch.testing.assert_close(true, sim_run.true_poses[:, :2].double(), atol=1e-5, rtol=0)
    ess = [float(r["ess"]) for r in rows]
    assert all(1.0 <= e <= PARTICLES for e in ess)
    assert all(r["reinitialized"] == "0" for r in rows)
    # the CSV holds the UpdateInfo each update returned (= the filter's last_update)
    assert len(recorded) == STEPS
    assert [i.step for i in recorded] == list(range(1, STEPS + 1))
    assert ess == pytest.approx([i.ess for i in recorded])
    assert [int(r["resampled"]) for r in rows] == [int(i.resampled) for i in recorded]
    assert [float(r["log_marginal"]) for r in rows] == pytest.approx([i.log_marginal for i in recorded])
    s = results["summary"]["likelihood_field"]
    assert s["steps"] == STEPS and s["reinitializations"] == 0 and s["degenerate_updates"] == {}
    assert s["mean_error"] == pytest.approx(float(err.mean()), rel=1e-6)
    assert results["odometry"] == "log" and results["ground_truth"] is True
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["units"]["likelihood_field"]["rows"][0]["ess"] == pytest.approx(ess[0])

    # resume: the same settings in the same folder compute nothing
    puts: list[str] = []
    put = common.ResultsStore.put
    monkeypatch.setattr(common.ResultsStore, "put",
                        lambda self, key, *a, **k: (puts.append(key), put(self, key, *a, **k)))
    again = train_eval.run_experiment(compose_quick(*_overrides(files)), tmp_path)
    assert puts == []
    assert again["summary"] == results["summary"]
    # another particle count is another run
    train_eval.run_experiment(compose_quick(*_overrides(files)[:-3] + [
        "experiment.num_particles=150", "experiment.num_beams=31", "experiment.caster=exact",
        "experiment.max_steps=5"]), tmp_path)
    assert puts == ["likelihood_field"]
    assert len(_rows(tmp_path / "trajectory_likelihood_field.csv")) == 5


def test_replay_builds_the_map_from_the_log(hydra_conf, compose_quick, no_figures, files, tmp_path):
    cfg = compose_quick(*_overrides(files, "experiment.map=build", "experiment.stride=2",
                                                             "experiment.start=1", "experiment.map_stride=2"))
    results = train_eval.run_experiment(cfg, tmp_path)
    assert (tmp_path / "map.yaml").exists() and (tmp_path / "map.pgm").exists()
    rows = _rows(tmp_path / "trajectory_likelihood_field.csv")
    assert [int(r["index"]) for r in rows] == list(range(1, STEPS, 2))
    assert results["summary"]["likelihood_field"]["mean_error"] < 0.2


def test_replay_global_and_explicit_init(hydra_conf, compose_quick, files, tmp_path, sim_run):
    pose = sim_run.true_poses[0].tolist()
    cfg = compose_quick(*_overrides(
        files, "experiment.ground_truth=none", f"experiment.init=[{pose[0]},{pose[1]},{pose[2]}]",
        "experiment.max_steps=10"))
    results = train_eval.run_experiment(cfg, tmp_path)
    rows = _rows(tmp_path / "trajectory_likelihood_field.csv")
    assert len(rows) == 10 and "position_error" not in rows[0]
    assert results["ground_truth"] is False and results["summary"]["likelihood_field"]["mean_error"] is None
    assert (tmp_path / "replay_likelihood_field.png").exists()
    # init=truth without ground truth is a clear error
    with pytest.raises(ValueError, match="experiment.init=truth needs ground truth"):
        train_eval.run_experiment(compose_quick(*_overrides(
            files, "experiment.ground_truth=none")), tmp_path / "b")


@pytest.mark.parametrize("extra,exc,match", [
    (["experiment.log=/no/such/run.log"], FileNotFoundError, "experiment.log: log not found: /no/such/run.log"),
    (["experiment.map=/no/such/map.yaml"], FileNotFoundError, "experiment.map: map yaml not found: /no/such/map.yaml"),
    (["experiment.log=null"], ValueError, "experiment.log must be"),
    (["experiment.odometry=wheel"], ValueError, "experiment.odometry must be one of"),
    (["experiment.ground_truth=gps"], ValueError, "experiment.ground_truth must be one of"),
    (["experiment.stride=0"], ValueError, "experiment.stride must be an integer >= 1"),
    (["experiment.motion=learned"], ValueError, "experiment.motion must be one of"),
    (["experiment.motion=fit", "experiment.ground_truth=none", "experiment.init=[1.0,1.0,0.0]"], ValueError,
     "experiment.motion=fit needs ground truth"),
    (["experiment.ground_truth=/ground_truth"], ValueError, "for a ROS bag, a pose topic"),
    (["+experiment.rosbag.x=1"], ValueError, "applies to ROS bags only"),
    (["experiment.calibration_steps=-1"], ValueError, "experiment.calibration_steps must be an integer >= 0"),
    (["experiment.init=somewhere"], ValueError, "experiment.init must be"),
    (["experiment.init_std=[0.1,0.1]"], ValueError, "experiment.init_std must have 3 entries"),
    (["experiment.start=1000"], ValueError, "experiment.start=1000 leaves no steps"),
    (["experiment.odometry=rebuilt"], ValueError, "has no ODOM records"),
    (["experiment.map=build", "experiment.map_settings={no_such: 1}"], ValueError, "experiment.map_settings"),
])
def test_bad_inputs_are_clear_errors(hydra_conf, compose_quick, files, tmp_path, extra, exc, match):
    cfg = compose_quick(*_overrides(files), *extra)
    with pytest.raises(exc, match=match.replace("[", r"\[").replace(".", r"\.")):
        train_eval.run_experiment(cfg, tmp_path)


# ------------------------------------------------------------------------------ ParticleFilter.run
def test_particle_filter_run_returns_the_update_infos(office, sim_run):
    scans = sim_run.scans.subsample(31)

    def make():
        pf = ParticleFilter(LikelihoodFieldModel(office), OdometryMotionModel(0.05, 0.05, 0.05, 0.05), 150,
                            grid=office, generator=torch.Generator().manual_seed(0))
        pf.initialize_gaussian(sim_run.true_poses[0], torch.tensor([0.1, 0.1, 0.05]) ** 2)
        return pf

    index = list(range(0, STEPS, 3))
    plain = make().run(sim_run.odometry, scans, index)
    pf = make()
    est, infos = pf.run(sim_run.odometry, scans, index, return_info=True)
    torch.testing.assert_close(est, plain)  # same draws, same estimates
    assert est.shape == (len(index), 3) and est.dtype == torch.float64
    assert len(infos) == len(index) and all(isinstance(i, UpdateInfo) for i in infos)
    assert infos[-1] is pf.last_update
    assert [i.step for i in infos] == list(range(1, len(index) + 1))
    assert all(1.0 <= i.ess <= 150 for i in infos)
    assert all(math.isfinite(i.log_marginal) for i in infos)
    assert sum(i.reinitialized for i in infos) == pf.num_reinitializations == 0
    err = torch.linalg.vector_norm(est[:, :2] - sim_run.true_poses[index, :2].double(), dim=-1)
    assert float(err.max()) < 0.5


# ------------------------------------------------------------------------------ the Intel log
@pytest.mark.slow
@pytest.mark.parametrize("model", ["likelihood_field", "gbp"])
def test_replay_intel_log_with_the_defaults(hydra_conf, shared_file, tmp_path, model):
    """The documented replay of a corrected log: no setting but the split into map and tracked
    scans; the motion noise is fitted, the GBP calibrated, and the filter tracks."""
    log = shared_file("intel", "intel-corrected.log.gz")
    cfg = compose(config_name="config", overrides=[
        "experiment=replay", f"experiment.log={log}", "experiment.map_stride=2", "experiment.start=1",
        "experiment.stride=2", "experiment.max_steps=60", f"model={model}",
        f"experiment.cache_dir={tmp_path / 'cache'}"])
    results = train_eval.run_experiment(cfg, tmp_path)
    assert results["odometry"] == "rebuilt" and results["ground_truth"] is True
    rows = _rows(tmp_path / f"trajectory_{model}.csv")
    assert len(rows) == 60 and [int(r["index"]) for r in rows[:3]] == [1, 3, 5]
    err = torch.tensor([float(r["position_error"]) for r in rows])
    assert float(err.median()) < 0.15, err
    assert float(torch.tensor([float(r["ess"]) for r in rows]).mean()) > 10  # no collapse to a few particles
    assert (tmp_path / "replay_trajectory.png").stat().st_size > 10_000
    learned = results["units"][model]["learned"]
    # fitted on the 455 even records (the map's scans), which the filter is not scored on
    assert learned["motion"]["fitted_on"] == "records between the tracked ones"
    assert learned["motion"]["records"] == 455
    if model == "gbp":
        assert 0 < learned["calibration"]["outlier_probability"] < 0.5


def test_replay_learns_the_motion_noise_and_records_it(hydra_conf, compose_quick, no_figures, files, tmp_path):
    """Motion fitted on the records between the tracked ones, written next to the results with
    the model's calibration; config.yaml names the map actually used, not the map group's."""
    cfg = compose_quick(*_overrides(files, "experiment.stride=2", "experiment.start=1",
                                                             "experiment.num_beams=500", "experiment.max_steps=15"))
    results = train_eval.run_experiment(cfg, tmp_path)
    fit = results["motion_fit"]
    assert fit["fitted_on"] == "records between the tracked ones" and fit["records"] == STEPS // 2
    # the simulated odometry noise: alphas 0.0025 (the fit sees steps of two records)
    assert 1e-4 < fit["motion"]["alpha3"] < 0.05, fit
    learned = json.loads((tmp_path / "learned_likelihood_field.json").read_text())
    assert learned["motion"] == fit and learned["calibration"] == {}
    assert results["num_beams"] == 61  # the log has 61 beams: all of them
    saved = (tmp_path / "config.yaml").read_text()
    assert f"experiment.map={files['map']}" in saved and "office(" not in saved
    # motion=config: the filter group's motion, nothing fitted
    off = train_eval.run_experiment(compose_quick(*_overrides(
        files, "experiment.motion=config", "experiment.max_steps=5")), tmp_path / "config")
    assert off["motion_fit"] is None


def test_replay_of_a_bag_with_a_ground_truth_topic(hydra_conf, compose_quick, no_figures, files, tmp_path, sim_run):
    pytest.importorskip("rosbags")
    from test_rosbag import Bag, ns_of

    bag = Bag(tmp_path / "sim", 2)
    t = [0.2 * k for k in range(STEPS)]
    ranges = sim_run.scans.ranges.numpy()
    inc = float(sim_run.scans.angles[1] - sim_run.scans.angles[0])
    msgs = {"/scan": [(ns_of(tk) + 1000, bag.scan(ns_of(tk), ranges[k], angle_min=-math.pi / 2, inc=inc, rmin=0.0,
                                                  rmax=RANGE_MAX)) for k, tk in enumerate(t)],
            "/odom": [(ns_of(tk), bag.odom(ns_of(tk), sim_run.odometry[k].tolist())) for k, tk in enumerate(t)],
            "/ground_truth": [(ns_of(tk), bag.truth("geometry_msgs/msg/PoseStamped", ns_of(tk),
                                                    sim_run.true_poses[k].tolist())) for k, tk in enumerate(t)],
            "/tf_static": [(ns_of(0.0), bag.tf(ns_of(0.0), [("base_link", "laser", (0.0, 0.0, 0.0), 0.0)]))]}
    path = bag.write(msgs)
    over = [o for o in _overrides(files) if not o.startswith(("experiment.log=", "experiment.range_max"))]
    cfg = compose_quick(*over + [f"experiment.log={path}",
                                                          "experiment.ground_truth=/ground_truth"])
    results = train_eval.run_experiment(cfg, tmp_path / "out")
    assert results["ground_truth"] is True and results["motion_fit"]["fitted_on"] == "the tracked records"
    rows = _rows(tmp_path / "out" / "trajectory_likelihood_field.csv")
    true = torch.tensor([[float(r["true_x"]), float(r["true_y"])] for r in rows], dtype=torch.float64)
    torch.testing.assert_close(true, sim_run.true_poses[:, :2].double(), atol=1e-5, rtol=0)
    err = torch.tensor([float(r["position_error"]) for r in rows])
    assert float(err.mean()) < 0.15, err
    with pytest.raises(ValueError, match="experiment.ground_truth=/gt: .*no topic '/gt'"):
        train_eval.run_experiment(compose_quick(*over + [
            f"experiment.log={path}", "experiment.ground_truth=/gt"]), tmp_path / "bad")


def test_replay_defaults_are_the_protocols():
    """One source: replay calibrates on as many scans as the real-log protocol."""
    from gbptorch.experiments.configs import ReplayConfig
    from gbptorch.experiments.real_log import CALIBRATION_STEPS

    assert ReplayConfig().calibration_steps == CALIBRATION_STEPS
