"""Fair tuning: each model's free parameters chosen on validation data the evaluation never sees.

The paper tuned every model independently; hand-set values (``sigma_hit = 0.2`` for the beam
model and the likelihood field, a fixed GBP ``sigma_x``) favour whichever model they happen to
suit. With ``tune: {enabled: true}`` in a model config, :func:`gbptorch.experiments.common.build_model`
tunes the model before the experiment uses it:

* **validation data**: ``scans`` poses drawn uniformly in the map's free space (clearance
  0.3 m) with their scans simulated by the experiment's sensor, from a generator seeded with
  ``tune.seed`` only (the evaluation's poses and scans come from other streams);
* **criterion** (every model alike): the mean predictive log-density of a validation scan for a
  filter that knows the pose to within ``spread`` = ``(sx, sy, stheta)``,
  ``score = mean_n log (1/S) sum_s p(z_n | x_ns)``, ``x_ns ~ N(x_n, diag(spread^2))``
  (``S = samples``, common random numbers for every candidate). A model tuned at the exact true
  pose would be overconfident: a filter never scores only the true pose;
* **beam model**: its six parameters by EM on the validation scans (the slides' ML calibration,
  :func:`gbptorch.models.beam.fit_beam_model`), the readings measured against ray casts at the
  perturbed poses ``x_ns`` (against the true poses EM finds the simulator's 3 cm hit noise,
  and that model scores 17 nats per 15-beam scan worse than the hand-set ``sigma_hit = 0.2`` under the
  criterion: it is overconfident for a filter; ``tests/test_tuning.py``);
* **likelihood field**: ``sigma_hit`` x ``w_hit`` (``w_rand = 1 - w_hit``) on a grid, the best score;
* **GBP**: ``sigma_x`` (scaled versions of the configured one) x ``samples`` on a grid, each with
  its own fitted hyper-parameters (``fit``; cached), then its outlier rate by EM at the true
  poses (:func:`gbptorch.models.gbp.fit_outlier_probability`) when it has an outlier term.

The tuned values and every candidate's score are returned (and written by the experiments as
``tuned_<model>_<B>beams.json`` next to ``results.json``).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Optional, Sequence

import torch

__all__ = ["TUNE_DEFAULTS", "validation_data", "validation_score", "tune_kwargs"]

#: defaults of a model config's ``tune`` mapping
TUNE_DEFAULTS = dict(enabled=False, scans=40, samples=8, spread=[0.1, 0.1, 0.05], seed=12345,
                     sigma_hit=[0.05, 0.1, 0.15, 0.2, 0.3, 0.5], w_hit=[0.5, 0.7, 0.9, 0.95],
                     sigma_x_scale=[0.5, 1.0, 2.0, 3.0], gbp_samples=[8, 16])


def validation_data(grid, sensor, scans: int, samples: int, spread: Sequence[float], seed: int) -> dict:
    """``poses (N, 3)``, ``scans`` (LaserScan ``(N, B)``) and the perturbed poses
    ``around (N, S, 3)`` of the criterion (module docstring)."""
    gen = torch.Generator().manual_seed(int(seed))
    poses = grid.sample_free_poses(int(scans), generator=gen, clearance=0.3).to(sensor.angles.device)
    z = sensor.simulator.simulate(poses, sensor.angles, generator=gen)
    noise = torch.randn(int(scans), int(samples), 3, generator=gen) * torch.tensor([float(v) for v in spread])
    around = poses[:, None, :] + noise.to(poses)
    return dict(poses=poses, scans=z, around=around)


def validation_score(model, data: Mapping[str, Any]) -> float:
    """``mean_n log (1/S) sum_s p(z_n | x_ns)`` (nats per scan); ``-inf`` if any scan is impossible."""
    around = data["around"]
    n, s, _ = around.shape
    total = 0.0
    with torch.no_grad():
        for i in range(n):
            ll = model.log_likelihood(data["scans"][i], around[i]).double()
            total += float(torch.logsumexp(ll, 0) - math.log(s))
    return total / n


def _grid_search(build: Callable[[dict], Any], candidates: list[dict], data) -> tuple[dict, list]:
    scored = []
    for cand in candidates:
        scored.append(dict(cand, score=validation_score(build(cand), data)))
    best = max(scored, key=lambda r: r["score"])
    return {k: v for k, v in best.items() if k != "score"}, scored


def tune_kwargs(cls: type, kwargs: dict, grid, sensor, tune: Mapping[str, Any],
                fit_gbp: Optional[Callable[[dict], dict]] = None) -> tuple[dict, dict]:
    """Tuned constructor arguments of ``cls`` (the module docstring's rules) and a record
    ``{"tuned": {...}, "candidates": [...], "score": best, "criterion": ...}``. ``fit_gbp(kw)``
    returns the GBP's fitted hyper-parameters for the constructor arguments ``kw``."""
    from gbptorch.models import BeamModel, GBPModel, LikelihoodFieldModel
    from gbptorch.models.gbp import DEFAULT_SIGMA_X as GBP_DEFAULT_SIGMA_X
    from gbptorch.models.beam import fit_beam_model

    t = {**TUNE_DEFAULTS, **dict(tune)}
    for key in ("scans", "samples"):
        if int(t[key]) < 1:
            raise ValueError(f"tune.{key} must be >= 1, got {t[key]!r}")
    spread = [float(v) for v in t["spread"]]
    if len(spread) != 3 or not all(math.isfinite(v) and v >= 0 for v in spread):
        raise ValueError(f"tune.spread must be three non-negative numbers (m, m, rad), got {t['spread']!r}")
    data = validation_data(grid, sensor, int(t["scans"]), int(t["samples"]), spread, int(t["seed"]))
    criterion = (f"mean log (1/S) sum_s p(z | x_s), x_s ~ N(x, diag({spread})^2), S={int(t['samples'])}, "
                 f"{int(t['scans'])} validation scans (seed {int(t['seed'])})")
    out = dict(kwargs)
    candidates: list = []
    if issubclass(cls, BeamModel):
        # readings against the casts at the perturbed poses: the errors a filter's particles see
        n, s_, _ = data["around"].shape
        expected = sensor.caster.cast(data["around"].reshape(-1, 3), sensor.angles)  # (N S, B)
        measured = data["scans"].ranges[:, None, :].expand(n, s_, -1).reshape(n * s_, -1)
        fit = fit_beam_model(measured.reshape(-1), expected.reshape(-1), sensor.range_max)
        keys = ("w_hit", "w_short", "w_max", "w_rand", "sigma_hit", "lambda_short")
        out.update({k: float(fit[k]) for k in keys})
        tuned = {k: out[k] for k in keys}
    elif issubclass(cls, LikelihoodFieldModel):
        cands = [dict(sigma_hit=float(s), w_hit=float(w), w_rand=1.0 - float(w))
                 for s in t["sigma_hit"] for w in t["w_hit"]]
        tuned, candidates = _grid_search(lambda c: cls(**{**kwargs, **c}), cands, data)
        out.update(tuned)
    elif issubclass(cls, GBPModel):
        base = [float(v) for v in kwargs.get("sigma_x", GBP_DEFAULT_SIGMA_X)]
        built: dict = {}

        def build(c: dict):
            kw = {**kwargs, "sigma_x": c["sigma_x"], "samples": c["samples"]}
            key = tuple(c["sigma_x"])
            if fit_gbp is not None:
                if key not in built:
                    built[key] = fit_gbp(kw)
                kw["hyperparameters"] = built[key]
            return cls(**kw).eval()

        cands = [dict(sigma_x=[round(v * float(k), 6) for v in base], samples=int(s))
                 for k in t["sigma_x_scale"] for s in t["gbp_samples"]]
        tuned, candidates = _grid_search(build, cands, data)
        model = build(tuned)
        if model.outlier_probability > 0:
            from gbptorch.models.gbp import fit_outlier_probability

            tuned["outlier_probability"] = fit_outlier_probability(model, data["scans"], data["poses"],
                                                                   source="the validation scans")
        if fit_gbp is not None:
            out["hyperparameters"] = built[tuple(tuned["sigma_x"])]
        out.update(tuned)
    else:
        tuned = {}
    best = validation_score(cls(**out).eval() if hasattr(cls, "eval") else cls(**out), data)
    return out, dict(tuned=tuned, candidates=candidates, score=best, criterion=criterion)
