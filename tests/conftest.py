"""Shared fixtures.

``shared_datasets``: the folder of the shared reference data (``$GBPTORCH_DATASETS``, else
``<repo>/../shared/datasets``); tests that use it skip cleanly when it is absent. Use
``shared_file(*parts)`` (a fixture returning a function) to get one file, skipping when missing.
"""

from __future__ import annotations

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


@pytest.fixture()
def hydra_conf():
    """Hydra initialised on the project's ``conf/`` for ``compose``; cleared afterwards, with no
    job config left behind for later tests."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    from gbptorch.experiments.configs import register_configs

    register_configs()  # the experiments' structured configs (ConfigStore)
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        yield
    GlobalHydra.instance().clear()
    HydraConfig.instance().cfg = None
