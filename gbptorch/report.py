"""Collect the results of runs and Hydra sweeps into one tidy CSV, a summary with confidence
intervals, and one figure per experiment kind.

Command line::

    python -m gbptorch.report outputs/multirun/kld/2026-01-01_12-00-00          # a sweep
    python -m gbptorch.report outputs/tracking/2026-01-01_12-00-00 --out report  # one run
    python -m gbptorch.report outputs                                            # everything

``DIR`` is searched recursively for ``results.json`` files (hidden folders such as ``.hydra`` and
``.submitit`` are not entered). Each file belongs to the *job* folder around it: the nearest
folder, up to ``DIR``, with ``.hydra/``, ``config.yaml`` or ``error.txt`` (a compare job's
``tracking/`` and ``kld/`` sub-studies belong to the compare job). The job's Hydra overrides come
from ``.hydra/overrides.yaml``.

Written to ``OUT`` (default ``DIR/report``):

- ``report.csv``: one row per stored unit: ``experiment`` (tracking, global_localization, kld,
  timing, compare, replay), ``study`` (``compare`` for a compare job's sub-studies), ``job`` (the
  job folder relative to ``DIR``), ``overrides`` (the job's Hydra overrides), ``seed``, ``map``,
  ``model``, ``num_beams``, ``num_particles``, ``unit`` (the key in ``results.json``),
  ``condition`` (a hash of everything the results depend on except the seed: the stored run
  signature and the unit's model config), ``path`` (the results.json), ``torch_threads`` (from
  the file's ``threads`` header, where recorded), the experiment's metric columns
  (:data:`KINDS`), and one ``override.<key>`` column per override key.
- ``summary.csv``: per experiment, condition, model and beam / particle count, each metric's
  estimate with a 95 % interval over the rows of the group (jobs that differ only in ``seed``
  pool): continuous metrics ``mean_ci`` of the pooled per-observation values (per-run mean error
  for tracking, per-true-cell KL-D for kld, per-repeat seconds for timing, per-trial final error
  for global localization, one value per row for compare and replay); success counts a Wilson
  interval of the pooled counts (global-localization successes, tracking / compare divergences,
  kld top-1 hits).
- ``<experiment>.png``: one figure per experiment kind found, the summary metrics with their
  intervals, one series per model (and condition, when a model appears under several).
- ``skipped.csv``: the folders and files not reported, and why (missing or corrupt
  ``results.json``, a failed job's ``error.txt``, results with no units, duplicates).

Units a rerun no longer asks for (a folder run with ``num_runs=3`` and again with ``num_runs=2``
keeps the third run's units in ``results.json``) are left out: only the units the file's header
(``models``, ``num_beams``, ``num_runs``, ``num_particles``) names are reported. Units with the
same condition, seed and key in two folders (a run copied or repeated) are counted once.

As a library: :func:`collect` ``(dir) -> rows``, :func:`summarize` ``(rows) -> summary rows``,
:func:`report` ``(dir, out)`` writes everything and returns a :class:`Report`.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import logging
import math
import os
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

from gbptorch.experiments.common import mean_ci, to_jsonable, wilson_interval, write_csv

__all__ = ["collect", "summarize", "report", "Report", "Skipped", "KINDS", "main"]

log = logging.getLogger("gbptorch.report")

#: leading columns of ``report.csv`` (then the metrics, then ``override.<key>``)
ID_COLUMNS = ["experiment", "study", "job", "overrides", "seed", "map", "model", "num_beams", "num_particles",
              "unit", "condition", "path", "torch_threads"]
_HIDDEN = ("_samples", "_counts", "_signature", "_label")


@dataclass
class Skipped:
    """A folder or file that was not reported, and why."""

    path: str
    reason: str


@dataclass(frozen=True)
class Metric:
    """A summary metric: ``estimator`` is ``"mean_ci"`` (pooled ``row["_samples"][name]``) or
    ``"wilson"`` (pooled ``row["_counts"][name] = (successes, n)``)."""

    name: str
    estimator: str
    label: str


@dataclass(frozen=True)
class Kind:
    """How one experiment's ``results.json`` becomes rows, and its summary and figure."""

    unit_row: Callable[[Mapping[str, Any], Mapping[str, Any]], dict]
    requested: Callable[[Mapping[str, Any], Mapping[str, Any]], bool]
    metrics: tuple
    x: Optional[str] = None  # numeric x axis of the figure (None: bars per model)
    logx: bool = False
    logy: bool = False
    proportion_axes: tuple = ()


# ------------------------------------------------------------------------------ per-experiment rows
def _f(v: Any) -> Optional[float]:
    """A float, or None for missing / non-numeric values (to_jsonable stores inf/nan as strings)."""
    if v is None or isinstance(v, bool):
        return None if v is None else float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _finite(values: Iterable[Any]) -> list[float]:
    out = [_f(v) for v in values]
    return [v for v in out if v is not None and math.isfinite(v)]


def _in(header: Mapping[str, Any], key: str, value: Any) -> bool:
    """``value`` is one of the header's ``key`` entries (or the header does not say)."""
    want = header.get(key)
    if want is None:
        return True
    if not isinstance(want, (list, tuple)):
        want = [want]
    return value in want


def _tracking_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    pos = _finite(u.get("position_error", []))
    head = _finite(u.get("heading_error", []))
    threshold = _f(data.get("divergence_threshold"))
    threshold = 1.0 if threshold is None else threshold
    final = pos[-1] if pos else None
    diverged = None if final is None else int(final > threshold)
    row = dict(run=u.get("run"), steps=len(pos), mean_error=statistics.fmean(pos) if pos else None,
               median_error=statistics.median(pos) if pos else None, final_error=final,
               max_error=max(pos) if pos else None, mean_heading_error=statistics.fmean(head) if head else None,
               diverged=diverged, divergence_threshold=threshold,
               seconds_per_iteration=_f(u.get("seconds_per_iteration")))
    row["_samples"] = {k: [row[k]] for k in ("mean_error", "final_error", "seconds_per_iteration")
                       if row[k] is not None}
    row["_counts"] = {} if diverged is None else {"divergence": (diverged, 1)}
    return row


def _global_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    errs = _finite(u.get("final_error", []))
    fracs = _finite(u.get("fraction_within", []))
    trials, succ = int(u.get("trials", len(fracs))), int(u.get("successes", 0))
    row = dict(trials=trials, successes=succ, success_rate=succ / trials if trials else None,
               mean_final_error=statistics.fmean(errs) if errs else None,
               median_fraction_within=statistics.median(fracs) if fracs else None, seconds=_f(u.get("seconds")))
    row["_samples"] = {"final_error": errs} if errs else {}
    row["_counts"] = {"success": (succ, trials)}
    return row


def _kld_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    k = u.get("kld", {}) or {}
    q = u.get("neg_log_q_true", {}) or {}
    ranks = [int(r) for r in u.get("rank_of_true_cell", [])]
    row = dict(kld_mean=_f(k.get("mean")), kld_std=_f(k.get("std")), kld_ci_low=_f(k.get("ci_low")),
               kld_ci_high=_f(k.get("ci_high")), true_cells=k.get("n"), neg_log_q_true_mean=_f(q.get("mean")),
               top1=_f(u.get("top1")), num_cells=data.get("num_cells"), seconds=_f(u.get("seconds")))
    row["_samples"] = {"kld": _finite(u.get("kld_per_true_cell", [])),
                       "neg_log_q_true": _finite(u.get("neg_log_q_true_per_cell", []))}
    row["_counts"] = {"top1": (sum(r == 0 for r in ranks), len(ranks))} if ranks else {}
    return row


def _timing_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    secs = _finite(u.get("all_seconds", []))
    row = dict(seconds=_f(u.get("seconds")), seconds_update=_f(u.get("seconds_update")),
               seconds_simulate=_f(u.get("seconds_simulate")), seconds_predict=_f(u.get("seconds_predict")),
               likelihoods_per_second=_f(u.get("likelihoods_per_second")), repeats=len(secs))
    row["_samples"] = {"seconds": secs}
    row["_counts"] = {}
    return row


def _timing_likelihood_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    secs = _finite(u.get("all_seconds", []))
    n = int(u.get("particles") or 1)
    row = dict(solver=u.get("solver"), samples=u.get("samples"), points=u.get("points"),
               scored_beams=u.get("scored_beams"), seconds=_f(u.get("seconds")),
               seconds_per_likelihood=_f(u.get("seconds_per_likelihood")),
               likelihoods_per_second=_f(u.get("likelihoods_per_second")), seconds_casts=_f(u.get("seconds_casts")),
               repeats=len(secs))
    row["_samples"] = {"seconds_per_likelihood": [v / n for v in secs]} if secs else {}
    row["_counts"] = {}
    return row


def _req_timing_likelihood(u, h) -> bool:
    cfg = h.get("likelihood") if isinstance(h.get("likelihood"), Mapping) else {}
    return _in(cfg, "solvers", u.get("solver")) and _in(cfg, "beams", u.get("beams"))


_COMPARE_COLS = ("runs", "steps", "median_error_m", "mean_error_m", "final_error_m", "divergences",
                 "divergence_rate", "mean_heading_error_rad", "ms_per_step", "kld", "kld_ci_low", "kld_ci_high",
                 "neg_log_q_true")


def _compare_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    row = {k: u.get(k) for k in _COMPARE_COLS}
    row["_samples"] = {k: [_f(row[k])] for k in ("mean_error_m", "median_error_m", "ms_per_step", "kld")
                       if _f(row[k]) is not None and math.isfinite(_f(row[k]))}
    runs, div = row.get("runs"), row.get("divergences")
    row["_counts"] = {"divergence": (int(div), int(runs))} if runs is not None and div is not None else {}
    return row


_REPLAY_COLS = ("steps", "mean_error", "median_error", "p95_error", "final_error", "max_error", "mean_heading_error",
                "reinitializations", "resamplings", "mean_ess", "min_ess", "seconds_per_step")


def _replay_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    s = u.get("summary", {}) or {}
    row = {k: s.get(k) for k in _REPLAY_COLS}
    row["_samples"] = {k: [_f(row[k])] for k in ("mean_error", "median_error", "final_error", "reinitializations",
                                                 "seconds_per_step")
                       if _f(row[k]) is not None and math.isfinite(_f(row[k]))}
    row["_counts"] = {}
    return row


_ID_FIELDS = {"model", "num_beams", "num_particles", "run", "seed", "trial", "index", "pose", "key"}


def _scalars(u: Mapping[str, Any]) -> dict:
    """The numeric scalars of a unit (``{"mean": ...}`` summaries as ``<name>_mean`` etc.)."""
    out: dict = {}
    for k, v in u.items():
        if k in _ID_FIELDS:
            continue
        if isinstance(v, Mapping):
            for kk, vv in v.items():
                if isinstance(vv, (int, float)) and not isinstance(vv, bool):
                    out[f"{k}_{kk}"] = vv
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = v
    return out


def _generic_row(u: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
    row = _scalars(u)
    row["_samples"] = {k: [float(v)] for k, v in row.items() if math.isfinite(float(v))}
    row["_counts"] = {}
    return row


def _req_tracking(u, h) -> bool:
    runs = h.get("num_runs")
    return (_in(h, "models", u.get("model")) and _in(h, "num_beams", u.get("num_beams"))
            and (runs is None or u.get("run") is None or int(u["run"]) < int(runs)))


def _req_models(u, h) -> bool:
    return _in(h, "models", u.get("model"))


def _req_beams(u, h) -> bool:
    return _in(h, "models", u.get("model")) and _in(h, "num_beams", u.get("num_beams"))


def _req_particles(u, h) -> bool:
    return _in(h, "models", u.get("model")) and _in(h, "num_particles", u.get("num_particles"))


#: the experiments :func:`collect` understands (``results.json``'s ``experiment`` field)
KINDS: dict[str, Kind] = {
    "tracking": Kind(_tracking_row, _req_tracking, (
        Metric("mean_error", "mean_ci", "mean position error [m]"),
        Metric("divergence", "wilson", "divergence rate"),
    ), x="num_beams", proportion_axes=("divergence",)),
    "global_localization": Kind(_global_row, _req_particles, (
        Metric("success", "wilson", "success rate"),
        Metric("final_error", "mean_ci", "final position error [m]"),
    ), x="num_particles", logx=True, proportion_axes=("success",)),
    "kld": Kind(_kld_row, _req_beams, (
        Metric("kld", "mean_ci", "KL-D to ground truth [nats]"),
        Metric("top1", "wilson", "true cell ranked first"),
    ), x="num_beams", proportion_axes=("top1",)),
    "timing": Kind(_timing_row, _req_particles, (
        Metric("seconds", "mean_ci", "seconds per iteration"),
    ), x="num_particles", logx=True, logy=True),
    # timing's second part (GBP likelihood vs problem size S x B per solver; units likelihood/<solver>/<B>)
    "timing_likelihood": Kind(_timing_likelihood_row, _req_timing_likelihood, (
        Metric("seconds_per_likelihood", "mean_ci", "seconds per likelihood"),
    ), x="num_beams", logx=True, logy=True),
    "compare": Kind(_compare_row, _req_models, (
        Metric("mean_error_m", "mean_ci", "mean position error [m]"),
        Metric("divergence", "wilson", "divergence rate"),
        Metric("kld", "mean_ci", "KL-D [nats]"),
    ), proportion_axes=("divergence",)),
    "replay": Kind(_replay_row, _req_models, (
        Metric("mean_error", "mean_ci", "mean position error [m]"),
        Metric("reinitializations", "mean_ci", "re-initialisations"),
        Metric("seconds_per_step", "mean_ci", "seconds per step"),
    )),
}


_GENERIC = Kind(_generic_row, _req_models, ())


def _unit_kind(experiment: str, key: str, u: Mapping[str, Any]) -> str:
    """The :data:`KINDS` entry of one unit (timing's likelihood units are their own kind)."""
    if experiment == "timing" and (key.startswith("likelihood/") or "solver" in u):
        return "timing_likelihood"
    return experiment


def _kind_of(exp: str, rows: Sequence[Mapping[str, Any]] = ()) -> Kind:
    """The :class:`Kind` of an experiment. One not in :data:`KINDS` gets rows of its units'
    numeric scalars and a ``mean_ci`` of each over the rows (its figure shows the first three)."""
    if exp in KINDS:
        return KINDS[exp]
    cols: list = []
    for r in rows:
        if r.get("experiment") == exp:
            cols += [k for k in r.get("_samples", {}) if k not in cols]
    return Kind(_generic_row, _req_models, tuple(Metric(c, "mean_ci", c.replace("_", " ")) for c in cols))


# ------------------------------------------------------------------------------ discovery
def _is_job_dir(d: Path) -> bool:
    return (d / ".hydra").is_dir() or (d / "config.yaml").is_file() or (d / "error.txt").is_file()


def _job_dir(path: Path, root: Path) -> Path:
    """The job folder of a results.json: the nearest folder up to ``root`` that looks like one."""
    d = path.parent
    while True:
        if _is_job_dir(d):
            return d
        if d == root or root not in d.parents:
            return path.parent
        d = d.parent


def _overrides(job: Path) -> list[str]:
    f = job / ".hydra" / "overrides.yaml"
    if not f.is_file():
        return []
    try:
        import yaml

        val = yaml.safe_load(f.read_text())
    except Exception as exc:  # a broken overrides file does not hide the results
        log.warning("%s: unreadable (%s)", f, exc)
        return []
    return [str(v) for v in val] if isinstance(val, list) else []


def _error_line(job: Path) -> str:
    text = (job / "error.txt").read_text(errors="replace").strip().splitlines()
    return text[-1].strip() if text else "(empty error.txt)"


def _rel(p: Path, root: Path) -> str:
    try:
        r = p.relative_to(root)
    except ValueError:
        return str(p)
    return "." if str(r) == "." else str(r)


def _walk(root: Path, exclude: Sequence[Path] = ()) -> tuple[list[Path], list[Path]]:
    """results.json files and job folders under root (hidden folders and ``exclude`` not entered)."""
    files, jobs = [], []
    excl = {p.resolve() for p in exclude}
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        dirnames[:] = sorted(n for n in dirnames if not n.startswith(".") and (d / n).resolve() not in excl)
        if "results.json" in filenames:
            files.append(d / "results.json")
        if _is_job_dir(d):
            jobs.append(d)
    return files, jobs


# ------------------------------------------------------------------------------ collect
def _condition(signature: Mapping[str, Any], unit_signature: Any) -> tuple[str, dict]:
    sig = {k: v for k, v in dict(signature).items() if k != "seed"}
    full = {"run": sig, "model": unit_signature}
    key = json.dumps(full, sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()[:10], full


def _num_particles(sig: Mapping[str, Any]) -> Any:
    n = sig.get("num_particles")
    if n is None:
        n = (sig.get("filter") or {}).get("num_particles") if isinstance(sig.get("filter"), Mapping) else None
    return n


def _override_key(text: str) -> Optional[str]:
    if "=" not in text:
        return None
    return text.split("=", 1)[0].lstrip("+~")


def collect(dir, skipped: Optional[list] = None, exclude: Sequence[Any] = ()) -> list[dict]:
    """Rows (one per stored unit) of every ``results.json`` under ``dir`` (module docstring).

    ``skipped``: a list that receives a :class:`Skipped` for every folder or file left out, and
    why. Each row also carries ``_samples`` / ``_counts`` (the values :func:`summarize` pools) and
    ``_signature`` (the condition's settings); ``report.csv`` leaves these out."""
    root = Path(dir).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"{dir}: not a folder")
    skip: list = []
    files, jobs = _walk(root, [Path(p) for p in exclude])
    rows: list[dict] = []
    seen: dict = {}
    jobs_with_results = {_job_dir(f, root) for f in files}
    for job in jobs:
        if job not in jobs_with_results:
            if (job / "error.txt").is_file():
                skip.append(Skipped(_rel(job, root), f"job failed: {_error_line(job)}"))
            else:
                skip.append(Skipped(_rel(job, root), "no results.json (the job did not finish, or was interrupted "
                                                     "before its first unit)"))
    for f in files:
        job = _job_dir(f, root)
        where = _rel(f, root)
        if (job / "error.txt").is_file():
            skip.append(Skipped(where, f"job failed: {_error_line(job)} ({_rel(job / 'error.txt', root)})"))
            continue
        try:
            data = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            skip.append(Skipped(where, f"corrupt results.json ({type(exc).__name__}: {exc})"))
            continue
        if not isinstance(data, dict) or not isinstance(data.get("units"), dict):
            what = "simulate results" if isinstance(data, dict) and "poses" in data else "not a study's results"
            skip.append(Skipped(where, f"no 'units' ({what}; nothing to summarise)"))
            continue
        name = data.get("experiment")
        if not isinstance(name, str) or not name:
            skip.append(Skipped(where, "no 'experiment' field (not written by a gbptorch experiment)"))
            continue
        known = name in KINDS
        sig = data.get("signature") if isinstance(data.get("signature"), dict) else {}
        usigs = data.get("unit_signatures") if isinstance(data.get("unit_signatures"), dict) else {}
        overrides = _overrides(job)
        study = ""
        if f.parent != job:
            try:
                study = str(json.loads((job / "results.json").read_text()).get("experiment", ""))
            except (OSError, ValueError, AttributeError):
                study = _rel(job, root)
        new, stale, dup, bad = [], 0, [], 0
        for key, u in data["units"].items():
            if not isinstance(u, dict):
                bad += 1
                continue
            exp = _unit_kind(name, key, u)
            kind = KINDS.get(exp, _GENERIC)
            if not kind.requested(u, data):
                stale += 1
                continue
            cond, cond_sig = _condition(sig, usigs.get(key))
            ident = (exp, cond, json.dumps(sig.get("seed")), key)
            if ident in seen:
                dup.append(seen[ident])
                continue
            seen[ident] = where
            try:
                metrics = kind.unit_row(u, data)
            except (TypeError, ValueError, KeyError) as exc:
                bad += 1
                log.warning("%s: unit %s unreadable (%s)", where, key, exc)
                continue
            if exp == "timing_likelihood":
                model, beams, parts = f"gbp {u.get('solver')}", u.get("beams"), u.get("particles")
            else:
                model = u.get("model", key.split("/")[0])
                beams = u.get("num_beams", data.get("num_beams"))
                parts = u.get("num_particles", _num_particles(sig))
            row = dict(experiment=exp, study=study, job=_rel(job, root), overrides=" ".join(overrides),
                       seed=sig.get("seed"), map=data.get("map"), model=model, num_beams=beams, num_particles=parts,
                       unit=key, condition=cond, path=where,
                       torch_threads=(data.get("threads") or {}).get("torch_threads")
                       if isinstance(data.get("threads"), Mapping) else None)
            row.update(metrics)
            for o in overrides:
                k = _override_key(o)
                if k is not None:
                    row[f"override.{k}"] = o.split("=", 1)[1]
            row["_signature"] = cond_sig
            new.append(row)
        notes = []
        if stale:
            notes.append(f"{stale} stored unit(s) not asked for by the file's settings (models / beams / runs / "
                         f"particles)")
        if dup:
            notes.append(f"{len(dup)} unit(s) duplicate {sorted(set(dup))[0]} (same settings, seed and unit)")
        if bad:
            notes.append(f"{bad} unreadable unit(s)")
        if not new:
            skip.append(Skipped(where, "no units to report" + (": " + "; ".join(notes) if notes else
                                                                " (no finished unit)")))
            continue
        if notes:
            skip.append(Skipped(where, f"partly reported ({len(new)} unit(s)); left out: " + "; ".join(notes)))
        if not known:
            skip.append(Skipped(where, f"note: experiment {name!r} is not in gbptorch.report.KINDS; its units' "
                                       f"numeric fields are reported as they are"))
        rows.extend(new)
    _label_series(rows)
    if skipped is not None:
        skipped.extend(sorted(skip, key=lambda s: s.path))
    return rows


def _flatten(obj: Any, prefix: str = "") -> dict:
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: json.dumps(obj, sort_keys=True, default=str)}


def _label_series(rows: list[dict]) -> None:
    """``row["_label"]``: the model, plus the settings that tell its conditions apart (when a model
    appears under more than one condition in an experiment)."""
    conds: dict = {}
    for r in rows:
        conds.setdefault((r["experiment"], r["model"]), {})[r["condition"]] = r["_signature"]
    labels: dict = {}
    for (exp, model), cs in conds.items():
        if len(cs) == 1:
            labels[(exp, model, next(iter(cs)))] = str(model)
            continue
        flat = {c: _flatten(s) for c, s in cs.items()}
        keys = sorted(set().union(*flat.values()))
        diff = [k for k in keys if len({flat[c].get(k) for c in cs}) > 1]
        for c in cs:
            parts = []
            for k in diff[:3]:
                v = flat[c].get(k, "-")
                short = k.split(".", 1)[1] if k.startswith(("run.", "model.")) else k
                parts.append(f"{short}={v.strip(chr(34))}")
            more = ", ..." if len(diff) > 3 else ""
            labels[(exp, model, c)] = f"{model} ({', '.join(parts)}{more})" if parts else f"{model} [{c[:6]}]"
    for r in rows:
        r["_label"] = labels[(r["experiment"], r["model"], r["condition"])]


# ------------------------------------------------------------------------------ summary
def _xkey(v: Any) -> tuple:
    f = _f(v)
    return (0, f, "") if f is not None else (1, 0.0, str(v))


def summarize(rows: Sequence[Mapping[str, Any]], level: float = 0.95) -> list[dict]:
    """Per experiment, condition, model, beam count and particle count: every metric of the
    experiment's :data:`KINDS` entry with its interval (``mean_ci`` of the pooled samples, or a
    Wilson interval of the pooled counts)."""
    groups: dict = {}
    for r in rows:
        key = (r["experiment"], r["condition"], str(r["model"]), r.get("num_beams"), r.get("num_particles"))
        groups.setdefault(key, []).append(r)
    out = []
    for (exp, cond, model, beams, parts), rs in sorted(groups.items(), key=lambda kv: (
            kv[0][0], kv[1][0]["_label"], _xkey(kv[0][3]), _xkey(kv[0][4]))):
        kind = _kind_of(exp, rows)
        base = dict(experiment=exp, series=rs[0]["_label"], model=model, num_beams=beams, num_particles=parts,
                    condition=cond, rows=len(rs), jobs=len({r["job"] for r in rs}),
                    seeds=" ".join(sorted({str(r.get("seed")) for r in rs}, key=lambda s: (len(s), s))))
        for m in kind.metrics:
            if m.estimator == "mean_ci":
                values = [v for r in rs for v in r.get("_samples", {}).get(m.name, [])]
                if not values:
                    continue
                s = mean_ci(values, level)
                out.append(dict(base, metric=m.name, estimator="mean_ci", n=s["n"], estimate=s["mean"], std=s["std"],
                                ci_low=s["ci_low"], ci_high=s["ci_high"], successes=None, trials=None))
            else:
                counts = [r.get("_counts", {}).get(m.name) for r in rs]
                counts = [c for c in counts if c is not None]
                if not counts:
                    continue
                k, n = sum(int(c[0]) for c in counts), sum(int(c[1]) for c in counts)
                lo, hi = wilson_interval(k, n, level)
                out.append(dict(base, metric=m.name, estimator="wilson", n=n, estimate=k / n if n else float("nan"),
                                std=None, ci_low=lo, ci_high=hi, successes=k, trials=n))
    return out


# ------------------------------------------------------------------------------ figures
def _plot_kind(exp: str, summary: Sequence[Mapping[str, Any]], path: Path,
               rows: Sequence[Mapping[str, Any]] = ()) -> Optional[Path]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    kind = _kind_of(exp, rows)
    metrics = [m for m in kind.metrics if any(s["metric"] == m.name for s in summary)][:3]
    if not metrics:
        return None
    series = list(dict.fromkeys(s["series"] for s in summary))
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.5 * len(metrics), 4.2), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        pts = [s for s in summary if s["metric"] == m.name]
        if kind.x is not None:
            for i, name in enumerate(series):
                mine = sorted((s for s in pts if s["series"] == name), key=lambda s: _xkey(s[kind.x]))
                if not mine:
                    continue
                x = np.array([_f(s[kind.x]) or 0.0 for s in mine])
                shift = 1.0 + 0.03 * (i - (len(series) - 1) / 2) if len(series) > 1 else 1.0
                x = x * shift
                y = np.array([s["estimate"] for s in mine], dtype=float)
                lo = np.array([s["ci_low"] for s in mine], dtype=float)
                hi = np.array([s["ci_high"] for s in mine], dtype=float)
                err = np.clip(np.stack([y - lo, hi - y]), 0.0, None)
                ax.errorbar(x, y, yerr=err, fmt="-o", ms=4, capsize=3, color=f"C{i % 10}", label=name)
            ax.set_xlabel(kind.x.replace("_", " "))
            if kind.logx:
                ax.set_xscale("log")
        else:
            names = [n for n in series if any(s["series"] == n for s in pts)]
            mine = [next(s for s in pts if s["series"] == n) for n in names]
            models = list(dict.fromkeys(str(s["model"]) for s in mine))
            y = np.array([s["estimate"] for s in mine], dtype=float)
            err = np.clip(np.stack([y - np.array([s["ci_low"] for s in mine], dtype=float),
                                    np.array([s["ci_high"] for s in mine], dtype=float) - y]), 0.0, None)
            ax.bar(range(len(mine)), y, width=0.7, yerr=err, capsize=4,
                   color=[f"C{models.index(str(s['model'])) % 10}" for s in mine])
            ax.set_xticks(range(len(mine)))
            ax.set_xticklabels(names, rotation=20, ha="right", fontsize=8)
        if kind.logy:
            ax.set_yscale("log")
        if m.name in kind.proportion_axes:
            ax.set_ylim(-0.02, 1.02)
        ns = sorted({int(s["n"]) for s in pts})
        what = "Wilson" if m.estimator == "wilson" else "t"
        ax.set_title(f"{m.label}\n95 % {what} interval, n = {ns[0] if len(ns) == 1 else f'{ns[0]}-{ns[-1]}'}",
                     fontsize=10)
        ax.set_ylabel(m.label)
        ax.grid(True, alpha=0.3)
        if kind.x is not None:
            ax.legend(fontsize=7)
    fig.suptitle(exp)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------ report
@dataclass
class Report:
    """What :func:`report` found and wrote."""

    rows: list
    summary: list
    skipped: list
    files: dict = field(default_factory=dict)

    def text(self, root: Any = "") -> str:
        """The printed report: counts, the summary table and the skipped folders."""
        lines = []
        by_exp: dict = {}
        for r in self.rows:
            by_exp.setdefault(r["experiment"], set()).add(r["job"])
        counts = ", ".join(f"{e}: {sum(r['experiment'] == e for r in self.rows)} rows from {len(j)} job(s)"
                           for e, j in sorted(by_exp.items()))
        lines.append(f"report of {root}: {len(self.rows)} rows ({counts or 'none'})")
        if self.summary:
            lines.append("")
            lines.append("| experiment | series | beams | particles | metric | estimate | 95 % interval | n |")
            lines.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
            for s in self.summary:
                est = _fmt(s["estimate"])
                lines.append(f"| {s['experiment']} | {s['series']} | {_blank(s['num_beams'])} | "
                             f"{_blank(s['num_particles'])} | {s['metric']}"
                             f"{' (' + str(s['successes']) + '/' + str(s['trials']) + ')' if s['estimator'] == 'wilson' else ''}"
                             f" | {est} | [{_fmt(s['ci_low'])}, {_fmt(s['ci_high'])}] | {s['n']} |")
        if self.skipped:
            lines.append("")
            lines.append(f"skipped or partly reported ({len(self.skipped)}):")
            for s in self.skipped:
                lines.append(f"  {s.path}: {s.reason}")
        if self.files:
            lines.append("")
            lines.append("wrote " + ", ".join(str(p) for p in self.files.values()))
        return "\n".join(lines)


def _blank(v: Any) -> str:
    return "" if v is None else str(v)


def _fmt(v: Any) -> str:
    f = _f(v)
    return "" if f is None else f"{f:.4g}"


def _csv_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict]:
    metric_cols: list = []
    override_cols: set = set()
    for r in rows:
        for k in r:
            if k in ID_COLUMNS or k in _HIDDEN:
                continue
            if k.startswith("override."):
                override_cols.add(k)
            elif k not in metric_cols:
                metric_cols.append(k)
    cols = ID_COLUMNS + metric_cols + sorted(override_cols)
    return [{c: r.get(c) for c in cols} for r in rows]


def report(dir, out=None, plots: bool = True) -> Report:
    """Collect ``dir`` (:func:`collect`), summarise it and write ``report.csv``, ``summary.csv``,
    ``skipped.csv`` and one ``<experiment>.png`` per experiment kind into ``out`` (default
    ``dir/report``). Returns the :class:`Report` (``Report.text()`` is what the command prints)."""
    root = Path(dir)
    out = root / "report" if out is None else Path(out)
    skipped: list = []
    rows = collect(root, skipped, exclude=[out])
    summary = summarize(rows)
    files: dict = {}
    out.mkdir(parents=True, exist_ok=True)
    files["report.csv"] = write_csv(_csv_rows(rows), out / "report.csv") if rows else _empty_csv(out / "report.csv",
                                                                                                   ID_COLUMNS)
    cols = ["experiment", "series", "model", "num_beams", "num_particles", "metric", "estimator", "estimate",
            "ci_low", "ci_high", "n", "std", "successes", "trials", "rows", "jobs", "seeds", "condition"]
    files["summary.csv"] = (write_csv([{c: s.get(c) for c in cols} for s in summary], out / "summary.csv")
                            if summary else _empty_csv(out / "summary.csv", cols))
    sk = out / "skipped.csv"
    with sk.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["path", "reason"])
        for s in skipped:
            w.writerow([s.path, s.reason])
    files["skipped.csv"] = sk
    if plots:
        for exp in dict.fromkeys(r["experiment"] for r in rows):
            p = _plot_kind(exp, [s for s in summary if s["experiment"] == exp], out / f"{exp}.png", rows)
            if p is not None:
                files[f"{exp}.png"] = p
    return Report(rows=rows, summary=summary, skipped=skipped, files=files)


def _empty_csv(path: Path, cols: Sequence[str]) -> Path:
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerow(cols)
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m gbptorch.report DIR [--out OUT] [--no-plots]``; exit status 0 when something
    was reported, 1 when nothing was, 2 for a missing folder."""
    p = argparse.ArgumentParser(prog="python -m gbptorch.report", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", help="a run folder, a Hydra multirun sweep folder, or any folder above them")
    p.add_argument("--out", default=None, help="output folder (default: DIR/report)")
    p.add_argument("--no-plots", action="store_true", help="write the CSV files only")
    args = p.parse_args(argv)
    if not Path(args.dir).is_dir():
        sys.stderr.write(f"{args.dir}: not a folder\n")
        return 2
    rep = report(args.dir, args.out, plots=not args.no_plots)
    print(rep.text(args.dir))
    if not rep.rows:
        sys.stderr.write(f"nothing to report under {args.dir}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
