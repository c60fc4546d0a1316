"""gbptorch.report on real tiny runs (a Hydra multirun with failing jobs, and one run of every
other experiment), and the resume signature of the experiments' results.json.

The summary's intervals are recomputed here from the CSV rows (and, where the report pools
per-observation values, from the results.json units the rows name) with ``mean_ci`` and
``wilson_interval``."""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from gbptorch.experiments import tracking as tracking_mod
from gbptorch.experiments.common import mean_ci, wilson_interval
from gbptorch.report import collect, report, summarize
from gbptorch.report import main as report_main

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
KINDS = ("tracking", "global_localization", "kld", "timing", "compare", "replay")

TRACK = ["experiment=tracking", "experiment.models=[beam,likelihood_field]", "experiment.max_steps=4",
         "experiment.num_particles=40", "sensor=laser_31"]
KLD_TINY = ["bounds=[1.0,5.0,1.0,5.0]", "cell_size=1.0", "heading_bins=4", "samples=4", "num_true_cells=4",
            "test_scans=2"]
RUNS = {
    "global_localization": ["experiment=global_localization", "experiment.models=[beam,likelihood_field]",
                            "experiment.num_particles=[50,100]", "experiment.num_trials=3",
                            "experiment.integrations=2"],
    # (settings other than the compare job's sub-studies, so that no unit duplicates one of theirs)
    "kld": ["experiment=kld", "experiment.models=[uniform,likelihood_field]", "experiment.num_beams=[31]",
            *(f"experiment.{o}" for o in KLD_TINY), "experiment.test_scans=3"],
    "timing": ["experiment=timing", "experiment.models=[likelihood_field]", "experiment.num_particles=[10,20]",
               "experiment.repeats=2", "experiment.warmup=0", "++experiment.likelihood=null"],
    # compare: a copy of conftest's shared tiny_compare run (uniform and likelihood field, KLD_TINY)
}


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(v: str):
    return None if v in ("", None) else float(v)


class _Hydra:
    """Hydra initialised on conf/ (for a module-scoped fixture; conftest's hydra_conf is per test)."""

    def __enter__(self):
        try:  # the experiments' structured configs, where they live in Hydra's ConfigStore
            from gbptorch.experiments.configs import register_configs
        except ImportError:
            pass
        else:
            register_configs()
        GlobalHydra.instance().clear()
        self.ctx = initialize_config_dir(config_dir=str(CONF), version_base="1.3")
        self.ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self.ctx.__exit__(*exc)
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None


def _write_replay_inputs(d: Path) -> dict:
    """A 10-step synthetic CARMEN log of the office (true poses as laser poses) and its map."""
    from gbptorch.data.carmen import flaser_angles
    from gbptorch.maps import synthetic
    from gbptorch.maps.io import save_map
    from gbptorch.raycast import make_caster
    from gbptorch.sim import ScanSimulator, simulate_run

    office = synthetic.office()
    sim = ScanSimulator(make_caster("exact", office, 8.0), sigma_hit=0.02)
    run = simulate_run(office, synthetic.office_waypoints(0), sim, flaser_angles(61), step=0.25,
                       generator=torch.Generator().manual_seed(3), odom_start=(10.0, -5.0, 1.0), max_steps=10)
    ranges = torch.nan_to_num(run.scans.ranges, posinf=8.0).clamp(max=8.0)
    lines = ["# message formats defined: PARAM SYNC ODOM FLASER\n"]
    for t in range(len(run)):
        p, o = run.true_poses[t].tolist(), run.odometry[t].tolist()
        ts = 100.0 + 0.2 * t
        lines.append(f"FLASER {ranges.shape[1]} {' '.join(f'{float(v):.4f}' for v in ranges[t])} "
                     f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {o[0]:.6f} {o[1]:.6f} {o[2]:.6f} {ts:.3f} sim {ts + 0.01:.3f}\n")
    log = d / "sim.log"
    log.write_text("".join(lines))
    return dict(log=log, map=save_map(office, d / "office.yaml"))


@pytest.fixture(scope="module")
def study(tmp_path_factory, train_eval_here, tiny_compare, compose_quick):
    """A folder holding: a tracking multirun (seed=0,1 x num_runs=2,0: jobs 1 and 3 fail; the
    ``train_eval.py -m`` command line run in this process), one tiny run of every other
    experiment, a copy of a job with a corrupt results.json and an interrupted job (``.hydra``
    only); and the report of it all."""
    from gbptorch.experiments import global_localization, kld, replay, timing
    from train_eval import run_experiment

    root = tmp_path_factory.mktemp("report_study")
    sweep = root / "sweep"
    inputs = _write_replay_inputs(root)
    with pytest.MonkeyPatch.context() as mp:
        # speed only: the report reads results.json, not the experiments' own figures (their tests check those)
        for mod, name in ((tracking_mod, "_plot"), (global_localization, "_plot"), (kld, "_plot"), (timing, "_plot"),
                          (replay, "_plot_steps"), (replay, "_plot_trajectory")):
            mp.setattr(mod, name, lambda *a, **k: None)
        proc = train_eval_here("-m", f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${hydra.job.num}", *TRACK,
                               "seed=0,1", "experiment.num_runs=2,0", env=dict(OMP_NUM_THREADS="1"))
        assert proc.returncode == 1, proc.stderr[-3000:]  # jobs 1 and 3 failed (num_runs=0)
        assert "2 of 4 jobs failed" in proc.stderr
        with _Hydra():
            for name, overrides in RUNS.items():
                run_experiment(compose_quick(*overrides), root / "runs" / name)
            replay_run = ["experiment=replay", f"experiment.log={inputs['log']}", f"experiment.map={inputs['map']}",
                          "experiment.models=[likelihood_field,beam]", "experiment.range_max=8.0",
                          "experiment.num_particles=100", "experiment.num_beams=31", "experiment.caster=exact"]
            run_experiment(compose_quick(*replay_run), root / "runs" / "replay")
    shutil.copytree(tiny_compare["dir"], root / "runs" / "compare")
    shutil.copytree(sweep / "0", root / "broken")
    (root / "broken" / "results.json").write_text('{"signature": {"seed": 0}, "units": {')
    (root / "interrupted" / "0" / ".hydra").mkdir(parents=True)
    (root / "interrupted" / "0" / ".hydra" / "overrides.yaml").write_text("- seed=5\n")
    rep = report(root, root / "out")
    return root, rep


def _results(root: Path, row) -> dict:
    return json.loads((root / row["path"]).read_text())


# ------------------------------------------------------------------------------ rows
def test_one_row_per_unit_with_the_jobs_overrides(study):
    root, rep = study
    rows = [r for r in rep.rows if r["path"].startswith("sweep/")]
    # jobs 0 (seed 0) and 2 (seed 1) x 2 models x 2 runs; the failed jobs 1 and 3 have no rows
    assert sorted({r["job"] for r in rows}) == ["sweep/0", "sweep/2"]
    assert len(rows) == 8
    for r in rows:
        unit = _results(root, r)["units"][r["unit"]]
        pos = unit["position_error"]
        assert r["experiment"] == "tracking" and r["model"] == unit["model"] and r["num_beams"] == 31
        assert r["num_particles"] == 40 and r["run"] == unit["run"] and r["steps"] == len(pos) == 4
        assert r["mean_error"] == pytest.approx(statistics.fmean(pos))
        assert r["final_error"] == pytest.approx(pos[-1])
        assert r["diverged"] == int(pos[-1] > 1.0)
        seed = {"sweep/0": 0, "sweep/2": 1}[r["job"]]
        assert r["seed"] == seed and f"seed={seed}" in r["overrides"].split()
        assert r["override.seed"] == str(seed) and r["override.experiment.num_runs"] == "2"
        assert r["override.experiment.models"] == "[beam,likelihood_field]"
    # the CSV holds the same rows
    csv_rows = {(r["path"], r["unit"]): r for r in _csv(root / "out" / "report.csv")}
    for r in rows:
        c = csv_rows[(r["path"], r["unit"])]
        assert float(c["mean_error"]) == pytest.approx(r["mean_error"])
        assert c["overrides"] == r["overrides"] and c["seed"] == str(r["seed"])


def test_every_experiment_kind_is_collected(study):
    root, rep = study
    by_kind = {}
    for r in rep.rows:
        by_kind.setdefault(r["experiment"], []).append(r)
    assert set(KINDS) <= set(by_kind)
    gl = {(r["model"], r["num_particles"]) for r in by_kind["global_localization"]}
    assert gl == {(m, n) for m in ("beam", "likelihood_field") for n in (50, 100)}
    assert {(r["model"], r["num_beams"]) for r in by_kind["kld"] if r["study"] == ""} == {
        ("uniform", 31), ("likelihood_field", 31)}
    # the compare job's sub-studies are reported as tracking / kld rows of study "compare"
    sub = {(r["experiment"], r["model"]) for r in rep.rows if r["study"] == "compare"}
    assert sub == {(e, m) for e in ("tracking", "kld") for m in ("uniform", "likelihood_field")}
    assert {r["model"] for r in by_kind["replay"]} == {"likelihood_field", "beam"}
    for r in by_kind["replay"]:
        s = _results(root, r)["units"][r["unit"]]["summary"]
        assert r["mean_error"] == pytest.approx(s["mean_error"]) and r["steps"] == s["steps"] == 10
        assert r["num_beams"] == 31 and r["num_particles"] == 100
    for r in by_kind["timing"]:
        u = _results(root, r)["units"][r["unit"]]
        assert r["seconds"] == pytest.approx(u["seconds"]) and r["repeats"] == len(u["all_seconds"]) == 2


# ------------------------------------------------------------------------------ intervals
def _groups(csv_rows):
    groups: dict = {}
    for r in csv_rows:
        key = (r["experiment"], r["condition"], r["model"], r["num_beams"], r["num_particles"])
        groups.setdefault(key, []).append(r)
    return groups


def test_summary_intervals_are_mean_ci_and_wilson_of_the_rows(study):
    root, rep = study
    rows = _csv(root / "out" / "report.csv")
    summary = _csv(root / "out" / "summary.csv")
    groups = _groups(rows)
    checked = set()

    def units(rs):
        return [json.loads((root / r["path"]).read_text())["units"][r["unit"]] for r in rs]

    for s in summary:
        rs = groups[(s["experiment"], s["condition"], s["model"], s["num_beams"], s["num_particles"])]
        exp, metric = s["experiment"], s["metric"]
        if s["estimator"] == "wilson":
            if exp in ("tracking",):
                k, n = sum(int(r["diverged"]) for r in rs), len(rs)
            elif exp == "compare":
                k, n = sum(int(r["divergences"]) for r in rs), sum(int(r["runs"]) for r in rs)
            elif exp == "global_localization":
                k, n = sum(int(r["successes"]) for r in rs), sum(int(r["trials"]) for r in rs)
                # one job: the experiment's own interval of that unit
                (u,) = units(rs)
                assert (u["ci_low"], u["ci_high"]) == pytest.approx(wilson_interval(k, n))
            elif exp == "kld":
                k = sum(sum(x == 0 for x in u["rank_of_true_cell"]) for u in units(rs))
                n = sum(len(u["rank_of_true_cell"]) for u in units(rs))
            else:
                raise AssertionError(f"unexpected Wilson metric {exp}/{metric}")
            lo, hi = wilson_interval(k, n)
            assert (int(s["successes"]), int(s["trials"]), int(s["n"])) == (k, n, n)
            assert float(s["estimate"]) == pytest.approx(k / n)
            assert (float(s["ci_low"]), float(s["ci_high"])) == pytest.approx((lo, hi))
        else:
            if exp in ("tracking", "compare", "replay"):  # one value per row
                values = [float(r[metric]) for r in rs]
            elif exp == "kld":
                values = [v for u in units(rs) for v in u["kld_per_true_cell"]]
                if len(rs) == 1:  # the experiment's own interval over the true cells
                    assert mean_ci(values)["ci_low"] == pytest.approx(float(rs[0]["kld_ci_low"]))
            elif exp == "timing":
                values = [v for u in units(rs) for v in u["all_seconds"]]
            elif exp == "global_localization":
                values = [v for u in units(rs) for v in u["final_error"]]
            else:
                raise AssertionError(f"unexpected metric {exp}/{metric}")
            m = mean_ci(values)
            assert int(s["n"]) == m["n"]
            assert float(s["estimate"]) == pytest.approx(m["mean"])
            assert (float(s["ci_low"]), float(s["ci_high"])) == pytest.approx((m["ci_low"], m["ci_high"]))
        checked.add((exp, metric))
    assert {e for e, _ in checked} >= set(KINDS)
    assert ("global_localization", "success") in checked and ("tracking", "divergence") in checked
    # the two seeds of the sweep pool into one group per model: 2 jobs x 2 runs
    pooled = [s for s in summary if s["experiment"] == "tracking" and s["metric"] == "mean_error"
              and s["seeds"] == "0 1"]
    assert {s["model"] for s in pooled} == {"beam", "likelihood_field"}
    assert all(int(s["n"]) == 4 and int(s["jobs"]) == 2 for s in pooled)


def test_summarize_matches_the_written_summary(study):
    root, rep = study
    again = summarize(collect(root, exclude=[root / "out"]))
    assert [(s["experiment"], s["series"], s["metric"], s["n"]) for s in again] == [
        (s["experiment"], s["series"], s["metric"], s["n"]) for s in rep.summary]
    assert [s["estimate"] for s in again] == pytest.approx([s["estimate"] for s in rep.summary], nan_ok=True)


# ------------------------------------------------------------------------------ skipped
def test_skipped_folders_are_listed_with_their_reasons(study):
    root, rep = study
    reasons = {s.path: s.reason for s in rep.skipped}
    for job in ("sweep/1", "sweep/3"):
        assert reasons[job].startswith("job failed: ValueError: experiment.num_runs must be an integer >= 1"), reasons[job]
    assert reasons["broken/results.json"].startswith("corrupt results.json (JSONDecodeError"), reasons
    assert reasons["interrupted/0"].startswith("no results.json"), reasons
    assert not any(r["path"].startswith(("broken/", "interrupted/")) for r in rep.rows)
    on_disk = {r["path"]: r["reason"] for r in _csv(root / "out" / "skipped.csv")}
    assert on_disk == reasons
    text = rep.text(root)
    assert "sweep/1: job failed: ValueError" in text and "broken/results.json: corrupt results.json" in text


def test_one_figure_per_experiment_kind(study):
    root, rep = study
    for kind in KINDS:
        png = root / "out" / f"{kind}.png"
        assert rep.files[f"{kind}.png"] == png and png.stat().st_size > 10_000, kind


def _check_command_line_output(stdout: str, out: Path) -> None:
    assert "8 rows (tracking: 8 rows from 2 job(s))" in stdout
    assert "| tracking | beam | 31 | 40 | mean_error |" in stdout
    assert "1: job failed: ValueError: experiment.num_runs must be an integer >= 1" in stdout
    assert len(_csv(out / "report.csv")) == 8 and (out / "tracking.png").is_file()


@pytest.mark.e2e
def test_command_line(study, tmp_path):
    """``python -m gbptorch.report`` as a separate process."""
    root, _ = study
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "gbptorch.report", str(root / "sweep"), "--out", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    _check_command_line_output(proc.stdout, out)


def test_command_line_main(study, tmp_path, capsys):
    """The command line's ``main`` (what ``python -m gbptorch.report`` runs): its output, exit
    status 1 when nothing is found and 2 for a missing folder."""
    root, _ = study
    out = tmp_path / "out"
    assert report_main([str(root / "sweep"), "--out", str(out)]) == 0
    _check_command_line_output(capsys.readouterr().out, out)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert report_main([str(empty)]) == 1 and "nothing to report" in capsys.readouterr().err
    assert report_main([str(tmp_path / "missing")]) == 2 and "not a folder" in capsys.readouterr().err


# ------------------------------------------------------------------------------ stale units, duplicates, unknown
def test_units_a_rerun_no_longer_asks_for_and_duplicates_are_left_out(hydra_conf, compose_quick, tmp_path,
                                                                       monkeypatch):
    from train_eval import run_experiment

    monkeypatch.setattr(tracking_mod, "_plot", lambda *a, **k: None)  # speed only: the report reads results.json
    run = tmp_path / "run"
    run_experiment(compose_quick(*TRACK, "experiment.num_runs=2"), run)
    run_experiment(compose_quick(*TRACK, "experiment.num_runs=1"), run)
    assert len(json.loads((run / "results.json").read_text())["units"]) == 4  # run 1's units stay on disk
    shutil.copytree(run, tmp_path / "copy")
    skipped: list = []
    rows = collect(tmp_path, skipped)
    assert sorted((r["model"], r["run"]) for r in rows) == [("beam", 0), ("likelihood_field", 0)]
    assert all(r["path"] == "copy/results.json" for r in rows)  # "copy" sorts first; "run" repeats it
    reasons = {s.path: s.reason for s in skipped}
    assert "2 stored unit(s) not asked for" in reasons["copy/results.json"]
    assert reasons["run/results.json"].startswith("no units to report") and "duplicate copy/results.json" in \
        reasons["run/results.json"]


def test_unknown_experiment_reports_its_numeric_fields(tmp_path):
    for seed, score in ((0, 1.5), (1, 2.5)):
        d = tmp_path / f"s{seed}"
        d.mkdir()
        (d / "results.json").write_text(json.dumps({"experiment": "novel", "signature": {"seed": seed, "k": 1},
                                                    "units": {"m": {"model": "m", "score": score, "tag": "x"}}}))
    rep = report(tmp_path, tmp_path / "out")
    assert [(r["experiment"], r["score"]) for r in rep.rows] == [("novel", 1.5), ("novel", 2.5)]
    (s,) = rep.summary
    assert s["metric"] == "score" and s["n"] == 2
    assert (s["ci_low"], s["ci_high"]) == pytest.approx((mean_ci([1.5, 2.5])["ci_low"], mean_ci([1.5, 2.5])["ci_high"]))
    assert any("not in gbptorch.report.KINDS" in x.reason for x in rep.skipped)
    assert (tmp_path / "out" / "novel.png").is_file()


def test_collect_rejects_a_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError):
        collect(tmp_path / "nope")


# ------------------------------------------------------------------------------ resume signature
@pytest.fixture()
def track_calls(monkeypatch):
    """The model label of every tracking run the experiment actually computes."""
    calls: list = []
    real = tracking_mod.track

    def counting(filt, sim_run, init_std):
        calls.append(getattr(filt.model, "label", "?"))
        return real(filt, sim_run, init_std)

    monkeypatch.setattr(tracking_mod, "track", counting)
    return calls


def _units(run: Path) -> dict:
    """The stored units without their timings (which differ between two computations)."""
    units = json.loads((run / "results.json").read_text())["units"]
    return {k: {f: v for f, v in u.items() if f != "seconds_per_iteration"} for k, u in units.items()}


def test_rerun_reuses_units_and_a_changed_model_setting_recomputes_them(hydra_conf, compose_quick, tmp_path,
                                                                        track_calls, monkeypatch):
    from train_eval import run_experiment

    monkeypatch.setattr(tracking_mod, "_plot", lambda *a, **k: None)  # speed only: no figure is checked here
    run = tmp_path / "run"
    base = [*TRACK, "experiment.num_runs=2"]
    run_experiment(compose_quick(*base), run)
    assert sorted(track_calls) == ["beam", "beam", "likelihood_field", "likelihood_field"]
    first = _units(run)
    # the same config: every unit reused, nothing computed
    track_calls.clear()
    run_experiment(compose_quick(*base), run)
    assert track_calls == [] and _units(run) == first
    # a changed beam-model setting: the beam units are recomputed, the likelihood-field ones reused
    run_experiment(compose_quick(*base, "model_library.beam.sigma_hit=0.35"), run)
    assert track_calls == ["beam", "beam"]
    changed = _units(run)
    for key in ("likelihood_field/31/0", "likelihood_field/31/1"):
        assert changed[key] == first[key]
    for key in ("beam/31/0", "beam/31/1"):
        assert changed[key]["position_error"] != first[key]["position_error"]
    # back to the first config: recomputed again, and the same numbers as the first time
    track_calls.clear()
    run_experiment(compose_quick(*base), run)
    assert track_calls == ["beam", "beam"]
    assert _units(run) == first


def _leaves(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, f"{prefix}{k}.")
    else:
        yield prefix[:-1], obj


_STRING_ALTERNATIVES = {"sensor.caster": "exact", "filter.resampling": "multinomial", "dtype": "float64"}
# settings the tracking results do not depend on in this configuration (a rerun must reuse the units)
_REUSE = {
    "threads": 1,                              # CPU threads only
    "experiment.divergence_threshold": 2.0,    # enters the summary, recomputed on every run
    "sensor.num_beams": 61,                    # experiment.num_beams=[31] decides
    "model.sigma_hit": 0.35,                   # the model group: unused when experiment.models names models
    "model_library.gbp.samples": 8,            # a model this run does not use
}
# prefixes that are not perturbed one by one (unused by this run: a sample of each is in _REUSE)
_UNUSED = ("model.", "model_library.uniform.", "model_library.gbp.", "hydra.", "device", "experiment.name",
           "experiment._target_", "experiment.models", "experiment.cache_dir", "experiment.waypoints")


def _perturbed(key, value):
    """A different valid-looking value for a config leaf, as a Hydra override value (None: skip)."""
    if key in _STRING_ALTERNATIVES:
        return _STRING_ALTERNATIVES[key]
    if isinstance(value, bool):
        return "false" if value else "true"
    if isinstance(value, int):
        return str(value + 1)
    if isinstance(value, float):
        return repr(value * 1.25 if value else 0.01)
    if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  for v in value):
        first = value[0] + 1 if isinstance(value[0], int) else (value[0] * 1.25 if value[0] else 0.01)
        return "[" + ",".join(repr(v) for v in [first, *value[1:]]) + "]"
    return None


@pytest.mark.parametrize("compute", [
    pytest.param(True, marks=pytest.mark.e2e, id="computed"),  # each rerun really computes what it does not reuse
    pytest.param(False, id="probed"),  # each rerun stops where it would compute (conftest's ResumeProbe)
])
def test_every_setting_the_results_depend_on_is_in_the_resume_signature(hydra_conf, compose_quick, tmp_path,
                                                                         track_calls, monkeypatch, request, compute):
    """Perturb every leaf of the resolved configuration a tracking run reads, rerun into a copy of
    the finished folder: the units must be recomputed (or the value rejected), never reused;
    the settings in _REUSE must be reused. ``probed``: the same decision, ``ResultsStore.has``
    against the finished folder, without computing the units it says are missing."""
    import functools

    from gbptorch.maps import synthetic
    from train_eval import run_experiment

    # speed only: the office map of each (resolution, seed) built once, no plots
    monkeypatch.setattr(synthetic, "office", functools.lru_cache(maxsize=None)(synthetic.office))
    monkeypatch.setattr(synthetic, "office_waypoints", functools.lru_cache(maxsize=None)(synthetic.office_waypoints))
    monkeypatch.setattr(tracking_mod, "_plot", lambda *a, **k: None)

    base = [*TRACK, "experiment.num_runs=1", "experiment.max_steps=3"]
    done = tmp_path / "base"
    run_experiment(compose_quick(*base), done)
    cfg = OmegaConf.to_container(compose_quick(*base), resolve=True)
    cases = {k: _perturbed(k, v) for k, v in _leaves(cfg) if not k.startswith(_UNUSED) and k not in _REUSE}
    cases = {k: v for k, v in cases.items() if v is not None}
    assert {"map.seed", "sensor.noise.sigma_hit", "sensor.range_max", "filter.motion.alpha1", "seed", "dtype",
            "experiment.step", "experiment.num_particles", "model_library.beam.sigma_hit",
            "model_library.likelihood_field.max_dist"} <= set(cases)
    cases.update({k: str(v) for k, v in _REUSE.items()})
    probe = None if compute else request.getfixturevalue("resume_probe").arm()
    if compute:
        def configure(key, value):
            return compose(config_name="config", overrides=[*base, f"{key}={value}"])
    else:  # the composed base with the one value set as Hydra parses the override (composing is ~0.1 s)
        from hydra.core.override_parser.overrides_parser import OverridesParser

        parser, composed = OverridesParser.create(), compose_quick(*base)

        def configure(key, value):
            cfg = copy.deepcopy(composed)
            OmegaConf.update(cfg, key, parser.parse_override(f"{key}={value}").value(), merge=False)
            return cfg
    reused, errors = [], {}
    for i, (key, value) in enumerate(cases.items()):
        run = tmp_path / f"case{i}"
        run.mkdir()
        shutil.copy(done / "results.json", run / "results.json")
        track_calls.clear()
        old_dtype = torch.get_default_dtype()
        if key == "dtype":  # train_eval's main() sets it before run_experiment
            torch.set_default_dtype(getattr(torch, value))
        try:
            run_experiment(configure(key, value), run)
        except Exception as exc:  # a value the experiment rejects reuses nothing either
            if probe is not None and isinstance(exc, probe.WouldCompute):
                track_calls.append(str(exc))  # it would have computed this unit
                continue
            errors[key] = f"{type(exc).__name__}: {exc}"
            continue
        finally:
            torch.set_default_dtype(old_dtype)
        if not track_calls:
            reused.append(key)
    assert sorted(reused) == sorted(_REUSE), (sorted(set(reused) - set(_REUSE)), errors)
    assert len(errors) < len(cases) / 4, errors  # the perturbations mostly produce valid configs
