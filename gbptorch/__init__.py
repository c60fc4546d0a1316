"""gbptorch: probabilistic range-finder measurement models (Gaussian beam processes and the
classic models) with batched filters, in PyTorch and GPyTorch.

Example:
    >>> import gbptorch
    >>> grid = gbptorch.maps.office()
    >>> caster = gbptorch.raycast.make_caster("exact", grid, range_max=10.0)
    >>> model = gbptorch.models.LikelihoodFieldModel(grid)
"""

from gbptorch import data, filters, geometry, gp, mapping, maps, models, motion, raycast, scans, sensor, sim
from gbptorch.scans import LaserScan, beam_angles
from gbptorch.sensor import Sensor

__version__ = "0.1.0"

__all__ = ["data", "filters", "geometry", "gp", "mapping", "maps", "models", "motion", "raycast", "scans",
           "sensor", "sim", "LaserScan", "Sensor", "beam_angles", "__version__"]
