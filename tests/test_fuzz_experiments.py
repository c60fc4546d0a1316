"""Fuzz regressions of the experiments and ``train_eval.py``: resume after a setting changes,
failing multirun jobs, bad experiment settings and an unavailable device.

The command-line cases run ``train_eval.py`` in this process (conftest's ``train_eval_here``);
their ``e2e`` twins run it as a separate process."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch
from hydra import compose
from omegaconf import OmegaConf

from gbptorch.experiments import common, global_localization, kld, simulate, timing, tracking
from gbptorch.maps import synthetic
from gbptorch.experiments.component_configs import MODEL_NAMES, filter_config, model_config

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
WAYPOINTS = [[1.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.5, 3.0]]
# the 5 m x 4 m room instead of the office: every job below builds its map in milliseconds
ROOM = ["map._target_=gbptorch.maps.synthetic.rectangular_room", "~map.seed"]


def _load_train_eval():
    spec = importlib.util.spec_from_file_location("train_eval_under_test", ROOT / "train_eval.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


train_eval = _load_train_eval()


def _yaml(path: Path) -> dict:
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


@pytest.fixture()
def computed(monkeypatch):
    """The unit keys each experiment run computes (``ResultsStore.put`` calls), in order."""
    keys: list[str] = []
    put = common.ResultsStore.put

    def spy(self, key, *args, **kwargs):
        keys.append(key)
        return put(self, key, *args, **kwargs)

    monkeypatch.setattr(common.ResultsStore, "put", spy)
    return keys


def _units(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())["units"]


def _strip_seconds(unit: dict) -> dict:
    return {k: v for k, v in unit.items() if "seconds" not in k}


# ------------------------------------------------------------------------------ resume signature
GLOBAL_TINY = ["experiment=global_localization", "experiment.models=[beam,likelihood_field]", "experiment.num_beams=8",
               "experiment.num_particles=[30]", "experiment.num_trials=2", "experiment.integrations=2",
               f"experiment.waypoints={WAYPOINTS}", "sensor=laser_31"]


def test_resume_recomputes_units_after_a_model_setting_changes(hydra_conf, compose_quick, computed, tmp_path,
                                                               monkeypatch):
    """The reported case through train_eval's compose path: global localization rerun in the same
    folder with ``model_library.beam.sigma_hit=5.0`` recomputes the beam units (and only them),
    and gives what a fresh run with that setting gives; an unchanged rerun reuses every unit."""
    monkeypatch.setattr(global_localization, "_plot", lambda *a, **k: None)  # speed only: no figure is checked

    def job(run_dir, *extra):
        cfg = compose_quick(*ROOM, *GLOBAL_TINY, *extra)
        train_eval.run_experiment(cfg, run_dir)
        return _units(run_dir)

    first = job(tmp_path / "a")
    assert computed == ["beam/30", "likelihood_field/30"]
    computed.clear()
    assert job(tmp_path / "a") == first and computed == []  # unchanged: reused
    changed = job(tmp_path / "a", "model_library.beam.sigma_hit=5.0")
    assert computed == ["beam/30"]
    assert changed["likelihood_field/30"] == first["likelihood_field/30"]
    assert changed["beam/30"]["final_error"] != first["beam/30"]["final_error"]
    fresh = job(tmp_path / "fresh", "model_library.beam.sigma_hit=5.0")
    assert {k: _strip_seconds(u) for k, u in changed.items()} == {k: _strip_seconds(u) for k, u in fresh.items()}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    lib = {name: model_config(name) for name in MODEL_NAMES}
    return dict(room=synthetic.rectangular_room(5.0, 4.0), sensor=_yaml(CONF / "sensor" / "laser_31.yaml"),
                library=lib, filter=filter_config("particle"))


def _tiny_run(name: str, setup: dict, out: Path, **change):
    """One tiny run of experiment ``name``; ``change`` edits ``seed`` / ``sensor`` / ``filter`` /
    ``beam`` (the beam model's config) / experiment keyword arguments."""
    lib = {k: dict(v) for k, v in setup["library"].items()}
    lib["beam"].update(change.pop("beam", {}))
    sensor = dict(setup["sensor"])
    sensor["noise"] = dict(sensor["noise"], **change.pop("noise", {}))
    filt = dict(setup["filter"])
    filt["motion"] = dict(filt["motion"], **change.pop("motion", {}))
    common_args = dict(grid=setup["room"], sensor=sensor, output_dir=out, seed=change.pop("seed", 0),
                       models=["beam", "likelihood_field"], model_library=lib)
    if name == "tracking":
        run, args = tracking.run, dict(filter=filt, num_beams=[6], num_runs=1, num_particles=30, waypoints=WAYPOINTS,
                                       max_steps=3)
    elif name == "global_localization":
        run, args = global_localization.run, dict(filter=filt, num_beams=6, num_particles=[30], num_trials=1,
                                                  waypoints=WAYPOINTS, integrations=2)
    elif name == "timing":
        run, args = timing.run, dict(filter=filt, num_beams=6, num_particles=[10], repeats=1, warmup=0, likelihood=None)
    else:
        run, args = kld.run, dict(num_beams=[6], bounds=[1.0, 4.0, 1.0, 3.0], cell_size=1.0, heading_bins=2,
                                  samples=3, num_true_cells=2, test_scans=1, cache_casts=False)
    return run(**common_args, **dict(args, **change))


EXPERIMENTS = ["tracking", "global_localization", "timing", "kld"]
EXPERIMENT_MODULES = {"tracking": tracking, "global_localization": global_localization, "timing": timing, "kld": kld}


def _changes(name: str) -> list[dict]:
    """The reruns of the resume-signature test: none, the beam model, the sensor, the seed, the
    filter (not kld) and an experiment setting."""
    changes = [dict(), dict(beam=dict(sigma_hit=1.5)), dict(noise=dict(sigma_hit=0.2)), dict(seed=3)]
    if name != "kld":
        changes.append(dict(motion=dict(alpha1=0.3)))
    changes.append(dict(clearance=0.05) if name == "kld" else dict(motion_noise=[0.01] * 4) if name != "timing"
                   else dict(warmup=1))
    return changes


def _check_recomputed(change: dict, recomputed: list, units: list) -> None:
    if not change:
        assert recomputed == [], "an unchanged rerun must reuse every unit"
    elif "beam" in change:
        assert sorted(recomputed) == [k for k in units if k.startswith("beam/")], change
    else:
        assert sorted(recomputed) == units, change


@pytest.mark.e2e
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_setting_is_in_the_resume_signature(name, setup, computed, tmp_path):
    """Each experiment rerun in its folder reuses its units when nothing changed and recomputes
    them after a change of the model (only that model's units), the sensor, the filter, the seed
    or an experiment setting."""
    out = tmp_path / name
    _tiny_run(name, setup, out)
    units = sorted(computed)
    assert units and all(k.startswith(("beam/", "likelihood_field/")) for k in units)
    for change in _changes(name):
        computed.clear()
        _tiny_run(name, setup, out, **{k: (dict(v) if isinstance(v, dict) else v) for k, v in change.items()})
        _check_recomputed(change, computed, units)
        _tiny_run(name, setup, out)  # back to the first settings (recomputed)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_setting_is_in_the_resume_signature_without_recomputing(name, setup, computed, resume_probe,
                                                                      tmp_path, monkeypatch):
    """The same reruns, each into a copy of the finished folder, where conftest's ResumeProbe
    records the units ``ResultsStore.has`` says are missing (those the rerun would compute) and
    stands the stored ones in for them instead of computing them: the same units as above."""
    monkeypatch.setattr(EXPERIMENT_MODULES[name], "_plot", lambda *a, **k: None)  # speed only
    if name == "kld":
        monkeypatch.setattr(kld, "_plot_grids", lambda *a, **k: None)
    done = tmp_path / "done"
    _tiny_run(name, setup, done)
    units = sorted(computed)
    assert units and all(k.startswith(("beam/", "likelihood_field/")) for k in units)
    resume_probe.arm(stand_in=json.loads((done / "results.json").read_text()))
    for i, change in enumerate(_changes(name)):
        out = tmp_path / f"rerun{i}"
        out.mkdir()
        shutil.copy(done / "results.json", out / "results.json")
        computed.clear()
        resume_probe.computed.clear()
        _tiny_run(name, setup, out, **{k: (dict(v) if isinstance(v, dict) else v) for k, v in change.items()})
        assert computed == []  # nothing was computed: the stored units stood in
        _check_recomputed(change, resume_probe.computed, units)


# ------------------------------------------------------------------------------ multirun
def _multirun(cli, sweep_dir: Path, values: str):
    return cli("-m", f"hydra.sweep.dir={sweep_dir}", *ROOM, "experiment=simulate", "sensor=laser_31",
               f"experiment.num_poses={values}")


# two Hydra sweeps of train_eval.py (4 jobs): the e2e tier; tests/test_report.py's study runs a sweep with
# failing jobs in the default tier
@pytest.mark.e2e
def test_multirun_with_a_failing_job_exits_nonzero_and_names_it(train_eval_cli, tmp_path):
    proc = _multirun(train_eval_cli, tmp_path / "bad", "-3,1")
    assert proc.returncode != 0, proc.stderr[-3000:]
    assert "1 of 2 jobs failed" in proc.stderr
    failed = [ln for ln in proc.stderr.splitlines() if ln.startswith("  #")]
    assert len(failed) == 1 and "#0" in failed[0] and "experiment.num_poses=-3" in failed[0]
    assert "experiment.num_poses must be an integer >= 1, got -3" in failed[0]
    jobs = sorted((tmp_path / "bad").glob("*_*"))
    assert (jobs[0] / "error.txt").exists()
    assert (jobs[1] / "results.json").exists() and not (jobs[1] / "error.txt").exists()  # the sweep went on
    # a sweep without failures still exits 0 and reports none
    proc = _multirun(train_eval_cli, tmp_path / "good", "1,2")
    assert proc.returncode == 0 and "failed" not in proc.stderr, proc.stderr[-3000:]


# ------------------------------------------------------------------------------ bad settings
@pytest.mark.parametrize("overrides, message", [
    (["experiment=simulate", "experiment.num_poses=-3"], "experiment.num_poses must be an integer >= 1, got -3"),
    (["experiment=simulate", "experiment.num_poses=0"], "experiment.num_poses must be an integer >= 1, got 0"),
    (["experiment=simulate", "experiment.clearance=-1"], "experiment.clearance must be a finite number >= 0, got -1"),
    (["experiment=tracking", "experiment.max_steps=0"], "experiment.max_steps must be an integer >= 1, got 0"),
    (["experiment=tracking", "experiment.num_runs=0"], "experiment.num_runs must be an integer >= 1, got 0"),
    (["experiment=tracking", "experiment.num_beams=[0]"], "experiment.num_beams must be an integer >= 1, got 0"),
    (["experiment=global_localization", "experiment.num_trials=0"], "experiment.num_trials must be an integer >= 1, got 0"),
    (["experiment=global_localization", "experiment.num_particles=[100,-5]"],
     "experiment.num_particles must be an integer >= 1, got -5"),
    (["experiment=global_localization", "experiment.integrations=0"], "experiment.integrations must be an integer >= 1, got 0"),
    (["experiment=kld", "experiment.cell_size=0"], "experiment.cell_size must be a finite number > 0, got 0"),
    (["experiment=kld", "experiment.epsilon=nan"], "experiment.epsilon must be a finite number, got nan"),
    (["experiment=kld", "experiment.test_scans=0"], "experiment.test_scans must be an integer >= 1, got 0"),
    (["experiment=timing", "experiment.repeats=0"], "experiment.repeats must be an integer >= 1, got 0"),
    (["experiment=timing", "experiment.num_particles=[]"], "experiment.num_particles must not be empty"),
])
def test_bad_experiment_setting_is_a_value_error_naming_the_key(hydra_conf, compose_quick, tmp_path, overrides,
                                                                message):
    cfg = compose_quick(*ROOM, *overrides)
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        train_eval.run_experiment(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()


def test_cuda_without_cuda_is_a_clear_error(hydra_conf, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    msg = r"device=cuda requested but torch\.cuda\.is_available\(\) is False"
    with pytest.raises(ValueError, match=msg):
        train_eval.run_experiment(compose(config_name="config", overrides=ROOM + ["device=cuda"]), tmp_path)
    # the experiments check it themselves too (they are called directly as well)
    room, sensor = synthetic.rectangular_room(5.0, 4.0), _yaml(CONF / "sensor" / "laser_31.yaml")
    for run in (simulate.run, tracking.run, global_localization.run, kld.run, timing.run):
        with pytest.raises(ValueError, match=msg):
            run(grid=room, sensor=sensor, output_dir=tmp_path / "direct", device="cuda")
    with pytest.raises(ValueError, match="not a torch device"):
        simulate.run(grid=room, sensor=sensor, output_dir=tmp_path / "direct", device="gpu0")


def test_bad_dtype_is_named(train_eval_cli, tmp_path):
    proc = train_eval_cli(f"hydra.run.dir={tmp_path / 'run'}", *ROOM, "dtype=float16")
    assert proc.returncode != 0 and "dtype must be one of ['float32', 'float64'], got 'float16'" in proc.stderr
