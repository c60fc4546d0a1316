"""Repository-wide pytest set-up, shared by ``tests/`` and the doctests of ``gbptorch/``.

(``tests/conftest.py`` holds the data-set fixtures.)
"""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _torch_threads():
    """One torch thread for the whole test session (``$GBPTORCH_TEST_THREADS`` to change).

    The suite is mostly many small tensor ops, for which intra-op threading only adds overhead,
    and on a shared or oversubscribed machine it makes them ~10x slower. Speed is measured by
    benchmarks/, never by tests."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("GBPTORCH_TEST_THREADS", "1")))
    yield
    torch.set_num_threads(n)
