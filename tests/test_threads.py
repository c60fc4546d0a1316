"""gbptorch.threads: explicit and invalid thread counts, the ``auto`` policy (environment, affinity
mask, Slurm, cgroup quota, parallel Hydra sweeps) and train_eval.py's ``threads`` key."""

from __future__ import annotations

import logging
import json
import os
from pathlib import Path

import pytest
import torch
from hydra import compose
from hydra.core.hydra_config import HydraConfig

from gbptorch import threads as th
from gbptorch.threads import choose_threads, explain_threads, set_threads

ROOT = Path(__file__).resolve().parents[1]
JOBLIB = "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"
ENV_KEYS = ("OMP_NUM_THREADS", "SLURM_CPUS_PER_TASK", th.PARALLEL_JOBS_ENV)


@pytest.fixture(autouse=True)
def _restore_threads():
    """Every test leaves torch's (and Numba's) thread count and Hydra's singletons as it found them."""
    n = torch.get_num_threads()
    hydra_cfg = HydraConfig.instance().cfg
    yield
    HydraConfig.instance().cfg = hydra_cfg
    torch.set_num_threads(n)
    from gbptorch import _jit

    _jit.sync_threads()


@pytest.fixture()
def clean_env(monkeypatch, tmp_path):
    """No thread-related environment variables, no Hydra config, no cgroup quota."""
    for key in ENV_KEYS:
        monkeypatch.delenv(key, raising=False)
    HydraConfig.instance().cfg = None
    monkeypatch.setattr(th, "_CGROUP", tmp_path / "no_cgroup")
    return monkeypatch


def fake_affinity(monkeypatch, cpus):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(cpus), raising=False)


# --- explicit and invalid values ---------------------------------------------------------------------

@pytest.mark.parametrize("value, expected", [(1, 1), (2, 2), (3, 3), ("2", 2), (" 4 ", 4)])
def test_explicit_count_is_used_as_given(clean_env, value, expected):
    assert choose_threads(value) == expected
    assert set_threads(value) == expected
    assert torch.get_num_threads() == expected
    assert th.last_choice().threads == expected and th.last_choice().reason == f"threads={expected}"


def test_explicit_count_ignores_the_environment(clean_env):
    clean_env.setenv("OMP_NUM_THREADS", "1")
    clean_env.setenv(th.PARALLEL_JOBS_ENV, "4")
    assert choose_threads(2) == 2


@pytest.mark.parametrize("value", [0, -1, "x", "0", "-2", "", 2.5, 1.0, True, False, [1], "two"])
def test_invalid_count_is_a_value_error_naming_threads(value):
    before = torch.get_num_threads()
    with pytest.raises(ValueError, match="threads"):
        choose_threads(value)
    with pytest.raises(ValueError, match="threads"):
        set_threads(value)
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("value", ["auto", "AUTO", None])
def test_auto_spellings(clean_env, value):
    assert choose_threads(value) == choose_threads("auto") >= 1
    assert explain_threads(value).reason.startswith("auto: ")


def test_set_threads_syncs_numba_and_logs_its_choice(clean_env, caplog):
    from gbptorch import _jit

    with caplog.at_level(logging.INFO, logger="gbptorch.threads"):
        assert set_threads(1) == 1
    assert torch.get_num_threads() == 1
    if _jit.HAVE_NUMBA:
        import numba

        assert numba.get_num_threads() == 1
    lines = [r.getMessage() for r in caplog.records if r.name == "gbptorch.threads"]
    assert len(lines) == 1 and lines[0].startswith("torch threads: 1 (threads=1)")


def test_oversubscribing_explicit_count_warns(clean_env, caplog):
    fake_affinity(clean_env, [0])
    with caplog.at_level(logging.INFO, logger="gbptorch.threads"):
        assert set_threads(2) == 2  # used as given, but said to be too many
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "threads=2" in warnings[0] and "1 core available" in warnings[0]


# --- auto: the cores available -------------------------------------------------------------------------

def test_auto_respects_omp_num_threads(clean_env):
    clean_env.setenv("OMP_NUM_THREADS", "1")
    choice = explain_threads("auto")
    assert choice.threads == 1 and "OMP_NUM_THREADS=1" in choice.reason
    clean_env.setenv("OMP_NUM_THREADS", "1,1")  # OpenMP's nested form: the outer level counts
    assert choose_threads() == 1


def test_auto_ignores_a_malformed_omp_num_threads(clean_env):
    fake_affinity(clean_env, [0])
    clean_env.setenv("OMP_NUM_THREADS", "lots")
    assert explain_threads().reason == "auto: 1 core available"


def test_omp_num_threads_is_a_cap_not_a_floor(clean_env):
    fake_affinity(clean_env, [0])
    clean_env.setenv("OMP_NUM_THREADS", "64")
    assert choose_threads() == 1


def test_auto_respects_the_affinity_mask(clean_env):
    fake_affinity(clean_env, [0])
    choice = explain_threads()
    assert choice.threads == 1 and choice.reason == "auto: 1 core available"
    assert str(choice) == "torch threads: 1 (auto: 1 core available)"


def test_auto_counts_hyperthread_siblings_once(clean_env):
    fake_affinity(clean_env, range(8))
    clean_env.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)) // 2)
    choice = explain_threads()
    assert choice.threads == 4 and "(8 logical CPUs)" in choice.reason


def test_auto_without_sysfs_counts_the_logical_cpus(clean_env, tmp_path):
    fake_affinity(clean_env, range(6))
    clean_env.setattr(th, "_SYS_CPU", tmp_path / "no_sysfs")
    assert choose_threads() == 6


def test_auto_respects_slurm_cpus_per_task(clean_env):
    fake_affinity(clean_env, range(4))
    clean_env.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    assert choose_threads() == 4
    clean_env.setenv("SLURM_CPUS_PER_TASK", "3")
    choice = explain_threads()
    assert choice.threads == 3 and "SLURM_CPUS_PER_TASK=3" in choice.reason
    clean_env.setenv("OMP_NUM_THREADS", "2")  # the smallest limit wins
    assert explain_threads().threads == 2


def test_auto_respects_a_cgroup_quota(clean_env, tmp_path):
    fake_affinity(clean_env, range(8))
    clean_env.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    cgroup = tmp_path / "cgroup"
    cgroup.mkdir()
    clean_env.setattr(th, "_CGROUP", cgroup)
    (cgroup / "cpu.max").write_text("max 100000\n")
    assert choose_threads() == 8
    (cgroup / "cpu.max").write_text("250000 100000\n")  # 2.5 CPUs: 3 threads
    choice = explain_threads()
    assert choice.threads == 3 and "cgroup CPU quota 3" in choice.reason


def test_auto_without_sched_getaffinity_uses_cpu_count(clean_env):
    clean_env.delattr(os, "sched_getaffinity", raising=False)
    clean_env.setattr(os, "cpu_count", lambda: 3)
    clean_env.setattr(th, "_physical_cores", lambda cpus: None)
    assert choose_threads() == 3


def test_auto_on_this_machine_is_within_the_affinity_mask(clean_env):
    n = choose_threads()
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count() or 1)
    assert 1 <= n <= len(cpus)


# --- auto: parallel sweeps -----------------------------------------------------------------------------

def as_job(overrides):
    """Make HydraConfig look as it does inside a job launched with these hydra overrides."""
    HydraConfig.instance().set_config(compose(config_name="config", return_hydra_config=True, overrides=overrides))


def test_parallel_multirun_gives_one_thread_per_job(clean_env, hydra_conf):
    fake_affinity(clean_env, range(2))
    clean_env.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    as_job(["hydra.mode=MULTIRUN", f"hydra.launcher._target_={JOBLIB}", "+hydra.launcher.n_jobs=2"])
    choice = explain_threads("auto")
    assert choice.threads == 1
    assert choice.reason == "auto: 1 per job in a parallel sweep (JoblibLauncher, n_jobs=2)"
    assert set_threads("auto") == 1 and torch.get_num_threads() == 1
    assert choose_threads(2) == 2  # an explicit count still wins


def test_parallel_multirun_with_an_explicit_count_warns(clean_env, hydra_conf, caplog):
    as_job(["hydra.mode=MULTIRUN", f"hydra.launcher._target_={JOBLIB}"])
    with caplog.at_level(logging.INFO, logger="gbptorch.threads"):
        set_threads(2)
    assert any(r.levelno == logging.WARNING and "parallel sweep" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("overrides", [
    ["hydra.mode=MULTIRUN"],  # the basic launcher runs the jobs one after another in this process
    ["hydra.mode=MULTIRUN", f"hydra.launcher._target_={JOBLIB}", "+hydra.launcher.n_jobs=1"],
    ["hydra.mode=RUN", f"hydra.launcher._target_={JOBLIB}"],  # a single run is not a sweep
])
def test_sequential_jobs_use_the_cores(clean_env, hydra_conf, overrides):
    fake_affinity(clean_env, range(2))
    clean_env.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    as_job(overrides)
    assert explain_threads() == th.ThreadChoice(2, "auto: 2 cores available")


def test_parallel_jobs_env_var_gives_one_thread(clean_env):
    fake_affinity(clean_env, range(2))
    clean_env.setattr(th, "_physical_cores", lambda cpus: len(set(cpus)))
    clean_env.setenv(th.PARALLEL_JOBS_ENV, "1")
    assert choose_threads() == 2
    clean_env.setenv(th.PARALLEL_JOBS_ENV, "3")
    choice = explain_threads()
    assert choice.threads == 1 and f"{th.PARALLEL_JOBS_ENV}=3" in choice.reason


# --- train_eval.py -------------------------------------------------------------------------------------

def test_config_has_threads_auto(hydra_conf):
    assert compose(config_name="config").threads == "auto"
    assert compose(config_name="config", overrides=["threads=1"]).threads == 1


TINY = ["experiment=simulate", "experiment.num_poses=2", "sensor=laser_31"]


# a Hydra sweep of train_eval.py (3 jobs): the e2e tier; one job's logged choice is checked in the default tier
# by test_train_eval_auto_in_a_parallel_sweep
@pytest.mark.e2e
def test_train_eval_sets_and_logs_threads_per_job(train_eval_cli, tmp_path):
    """A sweep over threads=1,auto,0: each job logs its choice; the invalid one fails naming threads."""
    sweep = tmp_path / "sweep"
    env = {"OMP_NUM_THREADS": "1", th.PARALLEL_JOBS_ENV: None, "SLURM_CPUS_PER_TASK": None}
    proc = train_eval_cli("-m", f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${hydra.job.num}", *TINY,
                          "threads=1,auto,0", env=env)
    assert proc.returncode == 1, proc.stderr[-3000:]  # job #2 failed
    assert "1 of 3 jobs failed" in proc.stderr and "threads must be" in proc.stderr
    log0 = (sweep / "0" / "train_eval.log").read_text()
    log1 = (sweep / "1" / "train_eval.log").read_text()
    assert "torch threads: 1 (threads=1)" in log0
    assert "torch threads: 1 (auto: OMP_NUM_THREADS=1)" in log1
    for job, choice in (("0", "torch threads: 1 (threads=1)"), ("1", "torch threads: 1 (auto: OMP_NUM_THREADS=1)")):
        header = json.loads((sweep / job / "results.json").read_text())["threads"]
        assert header == {"torch_threads": 1, "choice": choice}  # the results say how they were computed
    assert "ValueError: threads must be" in (sweep / "2" / "error.txt").read_text()


def test_train_eval_auto_in_a_parallel_sweep(train_eval_cli, tmp_path):
    """threads=auto (the default) with GBPTORCH_PARALLEL_JOBS set: 1 thread, said so in the log."""
    run_dir = tmp_path / "run"
    proc = train_eval_cli(f"hydra.run.dir={run_dir}", *TINY, env={th.PARALLEL_JOBS_ENV: "2", "OMP_NUM_THREADS": None})
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = (run_dir / "train_eval.log").read_text()
    assert f"torch threads: 1 (auto: 1 per job in a parallel sweep ({th.PARALLEL_JOBS_ENV}=2))" in log
    assert (run_dir / "results.json").exists()


def test_results_store_header_records_the_thread_choice(clean_env, tmp_path):
    """Every results.json written through ResultsStore says how many threads computed it and why."""
    from gbptorch.experiments.common import ResultsStore

    old = torch.get_num_threads()
    try:
        th.set_threads(1, log_choice=False)
        store = ResultsStore(tmp_path / "results.json", {"a": 1})
        store.put("u", {"x": 1.0})
        header = json.loads((tmp_path / "results.json").read_text())["threads"]
        assert header == {"torch_threads": 1, "choice": "torch threads: 1 (threads=1)"}
    finally:
        torch.set_num_threads(old)
