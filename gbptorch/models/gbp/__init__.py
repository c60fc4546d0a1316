"""The Gaussian beam process (Plagemann, Kersting, Pfaff, Burgard, RSS 2007) as a composition.

======================  ============================================================================
module                  its one job
======================  ============================================================================
``hyper``               the GPyTorch modules holding the hyper-parameters (fitted, saved, read by the rest)
``moments``             where the range moments come from: casts, sigma points, a table
``density``             ``log p(z | moments)``: state space, dense (the reference), GPyTorch ``ExactGP``
``robust``              the outlier mixture, the unknown-cell hypotheses, the tempering
``pipeline``            the steps of the scoring pipeline: scored beams, hypotheses, mixture, tempering
``casts``               the likelihoods built from casts: regions, ``*_from_casts``
``options``             the options' defaults, allowed values and the constructor's checks
``model``               :class:`GBPModel`, assembling the parts behind the measurement-model interface
``fit``                 :func:`fit_gbp` (GP hyper-parameters from the map), :func:`calibrate` (per log)
``io``                  save / load (checksummed JSON of the config and the ``state_dict``)
======================  ============================================================================
"""

from gbptorch.models.gbp.density import GBPDensity
from gbptorch.models.gbp.fit import (
    GBPFitError,
    calibrate,
    fit_gbp,
    fit_outlier_probability,
    fit_range_offset,
)
from gbptorch.models.gbp.hyper import DEFAULTS, GP_HYPERPARAMETERS, HYPERPARAMETERS, GBPHyperparameters, default_priors
from gbptorch.models.gbp.model import DEFAULT_SIGMA_X, GBPModel
from gbptorch.models.gbp.moments import CastMoments, MomentSource, SigmaPointMoments, TableMoments
from gbptorch.models.gbp.robust import OutlierMixture, Tempering

__all__ = ["GBPModel", "GBPHyperparameters", "GBPDensity", "MomentSource", "CastMoments", "SigmaPointMoments",
           "TableMoments", "OutlierMixture", "Tempering", "fit_gbp", "calibrate", "fit_outlier_probability",
           "fit_range_offset", "GBPFitError", "DEFAULT_SIGMA_X", "DEFAULTS", "HYPERPARAMETERS",
           "GP_HYPERPARAMETERS", "default_priors"]
