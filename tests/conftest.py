"""Shared fixtures.

``shared_datasets``: the folder of the shared reference data (``$GBPTORCH_DATASETS``, else
``<repo>/../shared/datasets``); tests that use it skip cleanly when it is absent. Use
``shared_file(*parts)`` (a fixture returning a function) to get one file, skipping when missing.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Optional

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DATASETS_ENV = "GBPTORCH_DATASETS"


def shared_datasets_path() -> Optional[Path]:
    """The shared data folder, or ``None`` when it is absent (no gbptorch import, so a broken
    package cannot break test collection)."""
    env = os.environ.get(DATASETS_ENV)
    p = Path(env).expanduser() if env else REPO_ROOT.parent / "shared" / "datasets"
    return p if p.is_dir() else None


def pytest_configure(config):
    """Under pytest-xdist (``make test`` runs ``-n 2``) each worker gets its share of the cores
    for torch (and Numba, which follows torch): two workers with every core each would
    oversubscribe the machine."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers and workers.isdigit() and int(workers) > 1:
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(workers)))


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    """Path of the shared data folder; skips the test when it is absent."""
    p = shared_datasets_path()
    if p is None:
        pytest.skip(f"shared data sets absent (set ${DATASETS_ENV} or provide ../shared/datasets)")
    return p


@pytest.fixture(scope="session")
def shared_file(shared_datasets):
    """``shared_file("maps", "willow-full-0.05.yaml") -> Path``; skips when the file is missing."""

    def get(*parts: str) -> Path:
        p = shared_datasets.joinpath(*parts)
        if not p.exists():
            pytest.skip(f"shared data file absent: {p}")
        return p

    return get


_CONFIGS_REGISTERED = False


def _register_configs_once() -> None:
    """The experiments' structured configs in Hydra's ConfigStore (``register_configs``), stored
    once per session: the store is a process-wide singleton that nothing in the tests clears, and
    storing them again (~50 ms) on each of the ~150 compose blocks only repeated the same work."""
    global _CONFIGS_REGISTERED
    if not _CONFIGS_REGISTERED:
        from gbptorch.experiments.configs import register_configs

        register_configs()
        _CONFIGS_REGISTERED = True


@contextlib.contextmanager
def hydra_on_conf():
    """Hydra initialised on the project's ``conf/`` for ``compose`` within the block (any scope);
    cleared afterwards, with no job config left behind."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    _register_configs_once()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(REPO_ROOT / "conf"), version_base="1.3"):
            yield
    finally:
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None


@pytest.fixture()
def hydra_conf():
    """Hydra initialised on the project's ``conf/`` for ``compose``; cleared afterwards, with no
    job config left behind for later tests."""
    with hydra_on_conf():
        yield


#: the config groups of conf/config.yaml's defaults list (the ``experiment``, ``model`` and ``filter``
#: options are structured configs in Hydra's ConfigStore)
CONFIG_GROUPS = ("map", "sensor", "model", "filter", "experiment")


@pytest.fixture(scope="session")
def compose_quick():
    """``compose_quick(*overrides)`` == ``hydra.compose(config_name="config", overrides=overrides)``
    (within ``hydra_conf``), about 15x faster for the tests that compose many variants of a few
    configs: the config of the group overrides (``experiment=tracking``, ``hydra/launcher=...``) is
    composed once per session, and the value overrides (``key=value``, ``+key=value``, ``~key``) are
    applied to a copy of it by Hydra's own step of ``compose`` for them
    (``ConfigLoaderImpl._apply_overrides_to_config``). tests/test_configs.py checks the two agree."""
    import copy

    from hydra import compose
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra.core.override_parser.overrides_parser import OverridesParser

    apply = getattr(ConfigLoaderImpl, "_apply_overrides_to_config", None)
    parser = OverridesParser.create()
    bases: dict = {}

    def quick(*overrides: str):
        if apply is None:  # another Hydra: compose every time
            return compose(config_name="config", overrides=list(overrides))
        parsed = parser.parse_overrides(list(overrides))
        groups = tuple(o.input_line for o in parsed if o.key_or_group in CONFIG_GROUPS or "/" in o.key_or_group)
        values = [o for o in parsed if o.input_line not in groups]
        if groups not in bases:
            bases[groups] = compose(config_name="config", overrides=list(groups))
        cfg = copy.deepcopy(bases[groups])
        apply(values, cfg)
        return cfg

    return quick


# ------------------------------------------------------------------------------ the office's layout, drawn once
@pytest.fixture(scope="session", autouse=True)
def _office_layout_drawn_once():
    """Speed only: ``gbptorch.maps.synthetic.office_layout(seed)`` (~50 ms, called ~80 times by the
    office map and its waypoints in the tests and the experiments they run) is drawn once per seed
    and each call gets a deep copy of it, so no caller can change another's. The layout itself
    (seeded, deterministic) is checked unmemoized in tests/test_synthetic_maps.py, which puts the
    real function back for its tests (``office_layout.__wrapped__``)."""
    import copy
    import functools

    from gbptorch.maps import synthetic

    real = synthetic.office_layout
    drawn: dict = {}

    @functools.wraps(real)
    def office_layout(seed=0):
        try:
            key = (type(seed), seed)
            hash(key)
        except TypeError:  # an unhashable seed: nothing to share
            return real(seed)
        if key not in drawn:
            drawn[key] = real(seed)
        return copy.deepcopy(drawn[key])

    synthetic.office_layout = office_layout
    yield
    synthetic.office_layout = real


# ------------------------------------------------------------------------------ shared tiny runs
#: a KL-D study small enough for every test that needs one (``experiment.kld.<key>=...``)
KLD_TINY = ["bounds=[1.0,5.0,1.0,5.0]", "cell_size=1.0", "heading_bins=4", "samples=4", "num_true_cells=4",
            "test_scans=2"]
#: ``experiment=compare`` (the default job) with two models at a tiny size
COMPARE_TINY = ["experiment.models=[uniform,likelihood_field]", "experiment.num_runs=2", "experiment.max_steps=30",
                "experiment.num_particles=100", *(f"experiment.kld.{o}" for o in KLD_TINY)]


@pytest.fixture(scope="session")
def tiny_compare(tmp_path_factory):
    """One run of :data:`COMPARE_TINY` through ``train_eval.run_experiment`` (about 1 s), shared by
    tests/test_compare.py and the report study of tests/test_report.py: ``{"dir", "results",
    "overrides"}``. Tests that write into a run folder copy ``dir`` first."""
    from hydra import compose

    from train_eval import run_experiment

    out = tmp_path_factory.mktemp("tiny_compare") / "run"
    with hydra_on_conf():
        results = run_experiment(compose(config_name="config", overrides=COMPARE_TINY), out)
    return {"dir": out, "results": results, "overrides": list(COMPARE_TINY)}


# ------------------------------------------------------------------------------ train_eval.py in this process
TRAIN_EVAL = REPO_ROOT / "train_eval.py"


class Completed:
    """What a command-line run of ``train_eval.py`` gave: ``returncode``, ``stdout``, ``stderr``
    (the fields of ``subprocess.CompletedProcess``)."""

    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr

    def __repr__(self) -> str:
        return f"Completed(returncode={self.returncode}, stderr=...{self.stderr[-2000:]!r})"


def run_train_eval_here(*args: str, env: Optional[dict] = None) -> Completed:
    """``python train_eval.py ARGS`` run as ``__main__`` inside this process (``runpy``; the
    same Hydra command line, launcher, job folders, ``train_eval.log`` and exit status as the
    script), without a new interpreter. ``env``: variables to set for the run (``None`` removes
    one). The working directory is the repository root, as for the script; the environment,
    ``sys.argv``, the logging set-up Hydra installs, torch's thread count and default dtype and
    Hydra's singletons are restored afterwards."""
    import contextlib
    import io
    import logging
    import runpy
    import sys

    import torch
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    env = dict(env or {})
    saved_env = {k: os.environ.get(k) for k in env}
    loggers = [logging.getLogger()] + [lg for lg in logging.root.manager.loggerDict.values()
                                       if isinstance(lg, logging.Logger)]
    saved_logs = [(lg, list(lg.handlers), lg.level, lg.propagate, lg.disabled) for lg in loggers]
    threads, dtype, argv, cwd = torch.get_num_threads(), torch.get_default_dtype(), sys.argv, os.getcwd()
    out, err, code = io.StringIO(), io.StringIO(), 0
    try:
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = str(v)
        os.chdir(REPO_ROOT)
        sys.argv = [str(TRAIN_EVAL), *args]
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(str(TRAIN_EVAL), run_name="__main__")
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = argv
        os.chdir(cwd)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        kept = {id(h) for _, hs, *_ in saved_logs for h in hs}
        for lg in [logging.getLogger()] + [lg for lg in logging.root.manager.loggerDict.values()
                                           if isinstance(lg, logging.Logger)]:
            for h in lg.handlers:
                if id(h) not in kept:  # the handlers Hydra's job logging opened (train_eval.log)
                    h.close()
        for lg, hs, level, propagate, disabled in saved_logs:
            lg.handlers[:] = hs
            lg.setLevel(level)
            lg.propagate, lg.disabled = propagate, disabled
        torch.set_num_threads(threads)
        torch.set_default_dtype(dtype)
        from gbptorch import _jit

        _jit.sync_threads()
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None
    return Completed(code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def train_eval_here():
    """:func:`run_train_eval_here`: ``train_eval_here("experiment=simulate", ...) -> Completed``
    (session-scoped, so module-scoped fixtures can run jobs too)."""
    return run_train_eval_here


def run_train_eval_process(*args: str, env: Optional[dict] = None, timeout: float = 600):
    """``python train_eval.py ARGS`` as a separate process in the repository root
    (``subprocess.CompletedProcess``); ``env`` as for :func:`run_train_eval_here`."""
    import subprocess
    import sys

    full = dict(os.environ)
    for k, v in (env or {}).items():
        if v is None:
            full.pop(k, None)
        else:
            full[k] = str(v)
    return subprocess.run([sys.executable, str(TRAIN_EVAL), *args], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=timeout, env=full)


@pytest.fixture(params=["here", pytest.param("process", marks=pytest.mark.e2e)])
def train_eval_cli(request):
    """``train_eval.py``'s command line, ``train_eval_cli(*args, env=None)`` -> ``returncode``,
    ``stdout``, ``stderr``; each test that uses it runs twice: ``[here]`` in this process (the
    default tier) and ``[process]`` as a new interpreter (the e2e tier)."""
    return run_train_eval_here if request.param == "here" else run_train_eval_process


# ------------------------------------------------------------------------------ resume without computing
class WouldCompute(Exception):
    """Raised by :class:`ResumeProbe` where an experiment would compute a unit."""


class ResumeProbe:
    """Reruns of an experiment into a finished folder that compute nothing: :meth:`ResultsStore.has
    <gbptorch.experiments.common.ResultsStore.has>` answers as it always does (stored run
    signature and unit signature against the rerun's), and each unit it reports missing, i.e. a
    unit the rerun would compute, is recorded in :attr:`computed`. With ``stand_in`` (a
    results.json's data) the unit's stored value there is put in its place so the run goes on
    without computing it; without one (or for a key it lacks) :class:`WouldCompute` stops the
    run at the first such unit. The probe does nothing until :meth:`arm` (so the finished
    folder can be computed first)."""

    def __init__(self) -> None:
        self.computed: list[str] = []
        self.stand_in: Optional[dict] = None
        self.armed = False

    def arm(self, stand_in: Optional[dict] = None) -> "ResumeProbe":
        self.armed, self.stand_in = True, stand_in
        return self

    def has(self, real, store, key, unit_signature=None) -> bool:
        stored = real(store, key, unit_signature)
        if stored or not self.armed:
            return stored
        self.computed.append(key)
        units = (self.stand_in or {}).get("units", {})
        if key not in units:
            raise WouldCompute(key)
        from gbptorch.experiments.common import to_jsonable

        store.data["units"][key] = units[key]
        store.data["unit_signatures"][key] = None if unit_signature is None else to_jsonable(dict(unit_signature))
        return True


ResumeProbe.WouldCompute = WouldCompute


@pytest.fixture()
def resume_probe(monkeypatch):
    """A :class:`ResumeProbe` hooked into ``ResultsStore.has`` for the test."""
    from gbptorch.experiments.common import ResultsStore

    probe = ResumeProbe()
    real = ResultsStore.has
    monkeypatch.setattr(ResultsStore, "has", lambda self, key, unit_signature=None:
                        probe.has(real, self, key, unit_signature))
    return probe
