"""Hydra launchers for sweeps (the ``sweeps`` extra): joblib (parallel local jobs), submitit's
local executor, and the SLURM preset ``conf/hydra/launcher/slurm.yaml``.

The joblib and submitit-local sweeps run ``train_eval.py -m`` end to end at a tiny size (e2e tier);
each job must log ``torch threads: 1`` chosen because a parallel launcher runs it. The default
tier checks the same choice inside a job of each launcher's composed config, and the failed-job
list the sweep callback reads from the jobs' ``error.txt``. SLURM itself is not
available here: the preset is checked through the sbatch script submitit writes for it (with a
stand-in ``srun`` on PATH, which is all submitit looks for) and through the thread count
``threads=auto`` picks inside a job, where SLURM exports ``SLURM_CPUS_PER_TASK=cpus_per_task``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate

import gbptorch.threads as th
from gbptorch.report import report

ROOT = Path(__file__).resolve().parents[1]
TINY = ["experiment=tracking", "experiment.models=[likelihood_field]", "experiment.num_runs=1",
        "experiment.max_steps=3", "experiment.num_particles=30", "sensor=laser_31"]
SLURM_TARGET = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    env.pop(th.PARALLEL_JOBS_ENV, None)
    env.pop("SLURM_CPUS_PER_TASK", None)
    return env


def _sweep(tmp_path: Path, *launcher: str) -> Path:
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "train_eval.py"), "-m", *launcher, f"hydra.sweep.dir={sweep}",
           "hydra.sweep.subdir=${hydra.job.num}", *TINY, "seed=0,1"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, env=_env())
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])
    return sweep


def _check_jobs(sweep: Path, reason: str) -> None:
    for job in ("0", "1"):
        log = (sweep / job / "train_eval.log").read_text()
        assert f"torch threads: 1 (auto: 1 per job in a parallel sweep ({reason}))" in log, log[-2000:]
        units = json.loads((sweep / job / "results.json").read_text())["units"]
        assert set(units) == {"likelihood_field/31/0"}
    # the report of the sweep: one row per job, the seeds pooled into one interval
    rep = report(sweep, sweep / "report", plots=False)
    assert sorted((r["job"], r["seed"]) for r in rep.rows) == [("0", 0), ("1", 1)]
    (s,) = [s for s in rep.summary if s["metric"] == "mean_error"]
    assert s["n"] == 2 and s["jobs"] == 2 and s["seeds"] == "0 1"


@pytest.mark.e2e
def test_joblib_sweep_runs_each_job_with_one_torch_thread(tmp_path):
    sweep = _sweep(tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    hydra_cfg = (sweep / "0" / ".hydra" / "hydra.yaml").read_text()
    assert "hydra_joblib_launcher.joblib_launcher.JoblibLauncher" in hydra_cfg
    _check_jobs(sweep, "JoblibLauncher, n_jobs=2")


@pytest.mark.e2e
def test_joblib_sweep_with_a_failing_job_exits_1_and_names_it(tmp_path):
    """The jobs run in joblib's worker processes: the failure is found by its error.txt."""
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "train_eval.py"), "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
           f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${hydra.job.num}", *TINY,
           "experiment.num_particles=50,0"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, env=_env())
    assert proc.returncode == 1, (proc.stdout[-2000:], proc.stderr[-3000:])
    assert "1 of 2 jobs failed" in proc.stderr
    assert "1: ValueError: experiment.num_particles must be an integer >= 1, got 0" in proc.stderr
    assert (sweep / "1" / "error.txt").exists() and not (sweep / "0" / "error.txt").exists()


@pytest.mark.e2e
def test_submitit_local_sweep_runs_each_job_with_one_torch_thread(tmp_path):
    sweep = _sweep(tmp_path, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10")
    assert (sweep / ".submitit").is_dir()  # the jobs ran through submitit's executor
    _check_jobs(sweep, "LocalLauncher")


@pytest.mark.parametrize("launcher, reason", [
    (["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"], "JoblibLauncher, n_jobs=2"),
    (["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"], "LocalLauncher"),
], ids=["joblib", "submitit_local"])
def test_a_job_of_a_parallel_launcher_gets_one_torch_thread(hydra_conf, tmp_path, monkeypatch, launcher, reason):
    """Inside a job of each launcher's sweep (HydraConfig as the launcher sets it up), threads=auto
    is 1 per job, for the reason the sweeps' jobs log."""
    cfg = compose(config_name="config", return_hydra_config=True, overrides=[
        *launcher, "hydra.mode=MULTIRUN", f"hydra.sweep.dir={tmp_path / 'sweep'}", *TINY, "seed=0"])
    HydraConfig.instance().set_config(cfg)
    for name in ("OMP_NUM_THREADS", "SLURM_CPUS_PER_TASK", th.PARALLEL_JOBS_ENV):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(th, "_affinity", lambda: set(range(4)))
    monkeypatch.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    monkeypatch.setattr(th, "_cgroup_quota", lambda: None)
    choice = th.explain_threads(cfg.threads)
    assert choice == th.ThreadChoice(1, f"auto: 1 per job in a parallel sweep ({reason})")
    assert str(choice) == f"torch threads: 1 (auto: 1 per job in a parallel sweep ({reason}))"
    assert th.explain_threads(2).threads == 2  # an explicit count still wins


def test_failed_jobs_of_a_sweep_are_read_from_their_error_txt(tmp_path):
    """What train_eval.py reports for a parallel launcher's sweep (its jobs ran in other
    processes): the job folders with an error.txt written during the sweep, by their last line."""
    import time

    from omegaconf import OmegaConf

    from gbptorch.experiments.sweeps import FailedJobs, failed_jobs

    sweep = tmp_path / "sweep"
    for job in ("0", "1", "2"):
        (sweep / job / ".hydra").mkdir(parents=True)
    (sweep / "stray").mkdir()  # no .hydra: not a job
    (sweep / "stray" / "error.txt").write_text("Traceback\nValueError: not a job\n")
    old = sweep / "2" / "error.txt"
    old.write_text("Traceback\nRuntimeError: an earlier sweep\n")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    callback = FailedJobs()
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    callback.on_multirun_start(config)
    assert (FailedJobs.found, FailedJobs.num_jobs) == ([], 0)
    (sweep / "1" / "error.txt").write_text(
        "Traceback (most recent call last):\n  ...\nValueError: experiment.num_particles must be an integer >= 1, got 0\n\n")
    callback.on_multirun_end(config)
    assert FailedJobs.num_jobs == 3
    assert FailedJobs.found == [
        f"1: ValueError: experiment.num_particles must be an integer >= 1, got 0 [{sweep / '1' / 'error.txt'}]"]
    found, jobs = failed_jobs(sweep)  # since the epoch: the earlier sweep's error too
    assert jobs == 3 and [line.split(":")[0] for line in found] == ["1", "2"]
    assert failed_jobs(tmp_path / "missing") == ([], 0)


# ------------------------------------------------------------------------------ SLURM preset
def _slurm_cfg(tmp_path, *overrides):
    cfg = compose(config_name="config", return_hydra_config=True, overrides=[
        "hydra/launcher=slurm", "hydra.mode=MULTIRUN", f"hydra.sweep.dir={tmp_path / 'sweep'}", *overrides])
    HydraConfig.instance().set_config(cfg)
    return cfg


def test_slurm_preset_settings(hydra_conf, tmp_path):
    launcher = _slurm_cfg(tmp_path).hydra.launcher
    assert launcher._target_ == SLURM_TARGET
    assert launcher.partition is None  # left to the user (null: the cluster's default partition)
    assert (launcher.timeout_min, launcher.cpus_per_task, launcher.mem_gb) == (120, 4, 16)
    assert any("SRUN_CPUS_PER_TASK" in line for line in launcher.setup)
    assert _slurm_cfg(tmp_path, "hydra.launcher.partition=gpu").hydra.launcher.partition == "gpu"


def test_slurm_preset_sbatch_script(hydra_conf, tmp_path, monkeypatch):
    """The sbatch script submitit writes for the preset's sweep: resources, setup, srun."""
    import submitit

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")  # submitit checks that srun exists
    (bin_dir / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    cfg = _slurm_cfg(tmp_path, "hydra.launcher.partition=short", "hydra.launcher.cpus_per_task=3",
                     "hydra.launcher.mem_gb=5", "hydra.launcher.timeout_min=30")
    launcher = instantiate(cfg.hydra.launcher)
    launcher.config = cfg
    seen = {}

    class _Job:
        def results(self):
            return [None]

    def fake_map_array(self, fn, *args):  # capture the configured executor instead of calling sbatch
        seen["executor"] = self
        seen["jobs"] = len(args[0])
        return [_Job() for _ in args[0]]

    monkeypatch.setattr(submitit.AutoExecutor, "map_array", fake_map_array)
    launcher.launch([["seed=0"], ["seed=1"]], initial_job_idx=0)
    assert seen["jobs"] == 2
    script = seen["executor"]._executor._make_submission_file_text("python -u -m submitit.core._submit x", "uid")
    for line in ("#SBATCH --partition=short", "#SBATCH --cpus-per-task=3", "#SBATCH --mem=5GB",
                 "#SBATCH --time=30", "#SBATCH --ntasks-per-node=1", "#SBATCH --nodes=1"):
        assert line in script.splitlines(), (line, script)
    setup = script.index('export SRUN_CPUS_PER_TASK="$SLURM_CPUS_PER_TASK"')
    assert setup < script.index("srun --unbuffered")  # the setup runs before the job step
    # without a partition the script asks for none (the cluster's default)
    cfg = _slurm_cfg(tmp_path)
    launcher = instantiate(cfg.hydra.launcher)
    launcher.config = cfg
    launcher.launch([["seed=0"]], initial_job_idx=0)
    script = seen["executor"]._executor._make_submission_file_text("true", "uid")
    assert "--partition" not in script and "#SBATCH --cpus-per-task=4" in script


@pytest.mark.parametrize("cpus", [None, 8])
def test_threads_in_a_slurm_job_follow_cpus_per_task(hydra_conf, tmp_path, monkeypatch, cpus):
    """Inside a job of the preset (SLURM exports SLURM_CPUS_PER_TASK), threads=auto uses that
    many threads on a bigger node: the SLURM launcher is not a parallel launcher on this machine."""
    cfg = _slurm_cfg(tmp_path, *([] if cpus is None else [f"hydra.launcher.cpus_per_task={cpus}"]))
    n = int(cfg.hydra.launcher.cpus_per_task)
    for name in ("OMP_NUM_THREADS", th.PARALLEL_JOBS_ENV):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(th, "_affinity", lambda: set(range(32)))
    monkeypatch.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    monkeypatch.setattr(th, "_cgroup_quota", lambda: None)
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", str(n))
    assert th.parallel_jobs() == (False, "")
    assert th.explain_threads("auto") == th.ThreadChoice(n, f"auto: SLURM_CPUS_PER_TASK={n}")


def test_sweeps_extra_and_dev_install_the_launchers():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for extra in ("sweeps", "dev"):
        names = {d.split(">")[0].split("=")[0].strip() for d in extras[extra]}
        assert {"hydra-joblib-launcher", "hydra-submitit-launcher"} <= names, extra
    import hydra_plugins.hydra_joblib_launcher  # noqa: F401
    import hydra_plugins.hydra_submitit_launcher  # noqa: F401
