"""gbptorch: probabilistic range-finder measurement models (Gaussian beam processes and the
classic models) with batched filters, in PyTorch and GPyTorch."""

__version__ = "0.1.0"
