"""Test utilities shipped with the package (like ``gpytorch.test``): the shared measurement-model
test case and small helpers (a brute-force reference caster, a test map, a scan simulator)."""

from gbptorch.testing.measurement_model_test_case import (
    DTYPES,
    BaseMeasurementModelTestCase,
    BruteForceCaster,
    cuda_available,
    simulate_scan,
    small_test_grid,
    torch_threads,
)

__all__ = [
    "BaseMeasurementModelTestCase",
    "BruteForceCaster",
    "DTYPES",
    "cuda_available",
    "simulate_scan",
    "small_test_grid",
    "torch_threads",
]
