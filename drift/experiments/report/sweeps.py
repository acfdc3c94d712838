"""The sweeps report: ``<out>/sweeps.{md,tex,csv}`` from drift-sweep's Optuna studies.

Per study: its search space (params with ranges), its trials by state (complete, pruned,
failed), the best trial by the val objective against the space's first enqueued trial (the
paper's setting, trial 0) with the difference, the top 5 trials, and the best trial's test
scores when ``drift-sweep best`` has written them (``<runs>/sweeps/<study>/best/summary.json``).

As for experiments (report_data.py), the trials are first stored in
``<out>/data/sweeps.json.xz`` and the tables built from that file, so
``drift-report --from-data <out>/data`` rebuilds them byte for byte without the storage.
Figures (sweep_figures.py) are drawn from the same file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from drift.data.atomic import atomic_write_bytes
from drift.errors import DriftError
from drift.experiments.report.render import csv_text, latex, markdown
from drift.experiments.report.tables import Table, interval, pct

FORMAT = "drift-sweep-report-data-v1"
NAME = "sweeps"  # <out>/sweeps.{md,tex,csv}, <out>/data/sweeps.json.xz
TOP = 5  # trials listed per study
BEST_KEYS = ("trial", "metric", "git_sha")  # what the report keeps of best/summary.json


# ---- data: the studies, read once from the storage ---------------------------------------------
def _environment(train_run: str) -> dict[str, Any] | None:
    """Device and CPU count of a trial's training run (env.json), None when not on this host."""
    path = Path(train_run) / "env.json"
    if not path.is_file():
        return None
    env = json.loads(path.read_text())
    return {"device": env.get("device", "unknown"), "cpu_count": env.get("cpu_count")}


def _best_on_test(runs: str | Path, study: str) -> dict[str, Any] | None:
    from drift.experiments.sweep.worker import best_summary_path

    path = best_summary_path(runs, study)
    if not path.is_file():
        return None
    summary = json.loads(path.read_text())
    kept = {k: summary.get(k) for k in BEST_KEYS}
    kept["test"] = {
        metric: {k: scores[k] for k in ("score", "score_ci95", "scenes")}
        for metric, scores in summary["test"].items()
        if metric in ("pdms", "epdms")
    }
    return kept


def study_data(storage: str, name: str, runs: str | Path = "runs") -> dict[str, Any]:
    """One study's report data: its stored sweep, every trial, the hardware its trials trained
    on and the best trial's test scores (None before ``drift-sweep best``)."""
    from optuna.distributions import distribution_to_json
    from optuna.trial import TrialState

    from drift.experiments.sweep.study import load_sweep, trial_counts

    study, sweep = load_sweep(storage, name)
    trials = study.get_trials(deepcopy=False)
    if not any(t.state == TrialState.COMPLETE for t in trials):
        counts = ", ".join(f"{v} {k}" for k, v in trial_counts(study).items() if v) or "no trials"
        raise DriftError(
            f"study {name!r} in {storage} has no complete trial yet ({counts}); run "
            f"drift-sweep run --storage {storage} --study {name} --trials N first"
        )
    rows, environments = [], []
    for trial in trials:
        rows.append({
            "number": trial.number, "state": trial.state.name.lower(), "value": trial.value,
            "params": trial.params,
            "distributions": {k: distribution_to_json(d) for k, d in trial.distributions.items()},
            "git_sha": trial.user_attrs.get("git_sha"),
            "val_partial": trial.user_attrs.get("val_partial"),
        })  # fmt: skip
        env = (
            _environment(trial.user_attrs["train_run"]) if "train_run" in trial.user_attrs else None
        )
        if env is not None and env not in environments:
            environments.append(env)
    return {
        "study": name, "storage": storage, "sweep": sweep.to_attr(), "trials": rows,
        "param_order": list(sweep.space.params),  # the space's order (the file sorts keys)
        "environments": environments, "best_on_test": _best_on_test(runs, name),
        "figure_notes": [],
    }  # fmt: skip


def sweeps_data(studies: list[tuple[str, str]], runs: str | Path = "runs") -> dict[str, Any]:
    """(storage, study name) pairs → the report data (JSON types only)."""
    if not studies:
        raise DriftError("no study to report: name one, e.g. drift-report --sweeps alpha_mix")
    data = {
        "format": FORMAT,
        "figures": [],
        "studies": [study_data(s, n, runs) for s, n in studies],
    }
    return json.loads(json.dumps(data, allow_nan=False))  # tuples → lists, as read back


def read_sweeps_data(path: str | Path) -> dict[str, Any] | None:
    """The sweeps report data in ``path``, or None when it is another report data file."""
    from drift.experiments.report.report_data import read_report_file

    data = read_report_file(path, "drift-report --sweeps NAME")
    return data if isinstance(data, dict) and data.get("format") == FORMAT else None


# ---- trials, as the tables need them -----------------------------------------------------------
def complete_trials(study: dict[str, Any]) -> list[dict[str, Any]]:
    """Complete trials, best first (ties: the earlier trial, as Optuna's best_trial)."""
    done = [t for t in study["trials"] if t["state"] == "complete"]
    return sorted(done, key=lambda t: (-t["value"], t["number"]))


def reference_trial(study: dict[str, Any]) -> dict[str, Any] | None:
    """The first trial run with the space's first enqueued params (the paper's setting)."""
    enqueue = study["sweep"]["space"]["enqueue"]
    if not enqueue:
        return None
    matches = [t for t in study["trials"] if t["params"] == enqueue[0]]
    complete = [t for t in matches if t["state"] == "complete"]
    return (complete or matches or [None])[0]


def _counts(study: dict[str, Any]) -> dict[str, int]:
    counts = {"complete": 0, "pruned": 0, "fail": 0, "running": 0, "waiting": 0}
    for trial in study["trials"]:
        counts[trial["state"]] = counts.get(trial["state"], 0) + 1
    return counts


def _score(value: float | None) -> str:
    """×100 with two decimals: trials of one sweep often differ by tenths of a point."""
    return "–" if value is None else f"{100 * value:.2f}"


def _delta(value: float | None, reference: dict[str, Any] | None) -> float | None:
    if value is None or reference is None or reference["state"] != "complete":
        return None
    return value - reference["value"]


def _param(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _test_scores(study: dict[str, Any], best: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    found = study["best_on_test"]
    if found is None:
        return "– (drift-sweep best not run)", {}
    if found["trial"] != best["number"]:
        return f"stale: scored trial {found['trial']}; rerun drift-sweep best", {}
    pdms, epdms = found["test"]["pdms"], found["test"].get("epdms")
    text = f"PDMS {pct(pdms['score'])} {interval(*pdms['score_ci95'])}"
    row = {"test_pdms": pdms["score"], "test_pdms_ci_low": pdms["score_ci95"][0],
           "test_pdms_ci_high": pdms["score_ci95"][1], "test_scenes": pdms["scenes"]}  # fmt: skip
    if epdms is not None:
        text += f"; EPDMS {pct(epdms['score'])}"
        row["test_epdms"] = epdms["score"]
    return text, row


# ---- tables -------------------------------------------------------------------------------------
def summary_table(data: dict[str, Any]) -> Table:
    header = ["Study", "Kind", "Objective", "Complete", "Pruned", "Failed", "Best trial",
              "Best val", "Trial 0 val", "Δ best − trial 0", "Best on test [95% CI]"]  # fmt: skip
    rows, csv_rows, notes = [], [], []
    for study in data["studies"]:
        space, counts = study["sweep"]["space"], _counts(study)
        best, reference = complete_trials(study)[0], reference_trial(study)
        delta = _delta(best["value"], reference)
        test_text, test_row = _test_scores(study, best)
        ref_text = "–" if reference is None else (
            _score(reference["value"]) if reference["state"] == "complete"
            else f"{reference['state']} (trial {reference['number']})"
        )  # fmt: skip
        rows.append([study["study"], space["kind"], f"val {space['metric'].upper()}",
                     str(counts["complete"]), str(counts["pruned"]), str(counts["fail"]),
                     str(best["number"]), _score(best["value"]), ref_text,
                     "–" if delta is None else f"{100 * delta:+.2f}", test_text])  # fmt: skip
        csv_rows.append({
            "study": study["study"], "kind": space["kind"], "metric": space["metric"],
            **{f"trials_{k}": v for k, v in counts.items()}, "best_trial": best["number"],
            "best_value": best["value"],
            "trial0_number": None if reference is None else reference["number"],
            "trial0_value": None if reference is None else reference["value"],
            "best_minus_trial0": delta, **test_row,
        })  # fmt: skip
        if counts["running"] or counts["waiting"]:
            notes.append(f"{study['study']}: {counts['running']} trials running and "
                         f"{counts['waiting']} waiting when this was made.")  # fmt: skip
        notes += study["figure_notes"]
    caption = "Sweeps: trials, the best trial by val against trial 0, the best on test"
    notes.insert(0, "Scores ×100. The objective is the val split; test is scored once, for the "
                 "best trial only (drift-sweep best), never to choose. Trial 0: the space's "
                 "first enqueued setting (the paper's); Δ is the best trial's val score minus "
                 "trial 0's, on the same val scenes.")  # fmt: skip
    return Table(caption, caption, header, rows, csv_rows, notes)


def space_table(study: dict[str, Any]) -> Table:
    space = study["sweep"]["space"]
    header = ["Param", "Type", "Range", "Log"]
    rows, csv_rows = [], []
    for name in study["param_order"]:
        spec = space["params"][name]
        if spec["type"] == "categorical":
            text = ", ".join(str(c) for c in spec["choices"])
        else:
            text = f"[{spec['low']}, {spec['high']}]" + (
                f" step {spec['step']}" if spec.get("step") is not None else ""
            )
        rows.append([name, spec["type"], text, "yes" if spec.get("log") else "no"])
        csv_rows.append({"study": study["study"], "param": name, "type": spec["type"],
                         "low": spec.get("low"), "high": spec.get("high"),
                         "step": spec.get("step"), "log": bool(spec.get("log")),
                         "choices": json.dumps(spec.get("choices")) if "choices" in spec
                         else None})  # fmt: skip
    notes = [f"From {study['sweep']['source']} ({space['kind']} kind: "
             + ("one base model, the params change inference only" if space["kind"] == "inference"
                else "every trial trains") + ")."]  # fmt: skip
    notes += [f"Derived: {k} = {v}." for k, v in space["derived"].items()]
    notes.append("Overrides: " + "; ".join(f"`{o}`" for o in space["overrides"]) + ".")
    caption = f"Study {study['study']}: search space"
    return Table(caption, caption, header, rows, csv_rows, notes)


def top_table(study: dict[str, Any]) -> Table:
    space = study["sweep"]["space"]
    params = study["param_order"]
    metric = space["metric"].upper()
    ranked = complete_trials(study)
    reference = reference_trial(study)
    shown = ranked[:TOP]
    if reference is not None and reference not in shown:
        shown.append(reference)
    header = ["Rank", "Trial", *params, f"Val {metric}", "Δ to trial 0"]
    rows, csv_rows = [], []
    for trial in shown:
        rank = ranked.index(trial) + 1 if trial in ranked else None
        delta = _delta(trial["value"], reference)
        label = str(trial["number"]) + (" (trial 0 setting)" if trial is reference else "")
        rows.append([str(rank) if rank else trial["state"], label,
                     *[_param(trial["params"].get(p, "–")) for p in params],
                     _score(trial["value"]),
                     "–" if delta is None else f"{100 * delta:+.2f}"])  # fmt: skip
        csv_rows.append({"study": study["study"], "rank": rank, "trial": trial["number"],
                         "state": trial["state"],
                         **{f"param_{p}": trial["params"].get(p) for p in params},
                         "val_score": trial["value"], "delta_trial0": delta,
                         "trial0_setting": trial is reference})  # fmt: skip
    caption = f"Study {study['study']}: the top {TOP} trials by val {metric}, and trial 0"
    notes = [f"Scores ×100 on val; {len(ranked)} complete trials ranked."]
    if reference is None:
        notes.append("The space enqueues no trial, so there is no trial 0 setting to compare.")
    return Table(caption, caption, header, rows, csv_rows, notes)


def metadata(data: dict[str, Any]) -> dict[str, Any]:
    """What every sweeps table states: studies, storage, profile, hardware, git SHA."""
    studies = data["studies"]
    shas = {t["git_sha"][:10] + ("-dirty" if t["git_sha"].endswith("-dirty") else "")
            for s in studies for t in s["trials"] if t.get("git_sha")}  # fmt: skip
    hardware = {
        f"{e['device']} ({e['cpu_count']} CPUs)" for s in studies for e in s["environments"]
    }
    return {
        "experiment": NAME,
        "studies": ", ".join(s["study"] for s in studies),
        "storage": ", ".join(sorted({s["storage"] for s in studies})),
        "profile": ", ".join(sorted({s["sweep"]["profile"] for s in studies})),
        "overrides": "; ".join(
            f"{s['study']}: {' '.join(s['sweep']['overrides']) or 'none'}" for s in studies
        ),  # fmt: skip
        "hardware": ", ".join(sorted(hardware)) or "–",
        "git SHA": ", ".join(sorted(shas)) or "–",
    }


def write_tables(data: dict[str, Any], out: Path) -> list[Path]:
    from drift.experiments.report.report_data import SUFFIX

    tables = [summary_table(data)]
    for study in data["studies"]:
        tables += [space_table(study), top_table(study)]
    meta = metadata(data)
    source = (f"from the Optuna studies' trials in `data/{NAME}{SUFFIX}` (`drift-report "
              "--from-data` rebuilds this file from it)")  # fmt: skip
    figures = [out / f for f in data["figures"]]
    written = []
    for suffix, text in (
        (".md", markdown(tables, meta, figures, out, source)),
        (".tex", latex(tables, meta, "from the Optuna studies")),
        (".csv", csv_text(tables, meta)),
    ):
        path = out / f"{NAME}{suffix}"
        atomic_write_bytes(path, text.encode())
        written.append(path)
    return written


# ---- entry points -------------------------------------------------------------------------------
def build_sweeps_report(
    studies: list[tuple[str, str]], out: str | Path, runs: str | Path = "runs",
    figures: bool = True,
) -> list[Path]:  # fmt: skip
    """(storage, study) pairs → <out>/data/sweeps.json.xz, then <out>/sweeps.{md,tex,csv} from
    it and the figures under <out>/figures/; returns the written paths."""
    from drift.experiments.report.report_data import SUFFIX, write_experiment_data

    out = Path(out)
    data = sweeps_data(studies, runs)
    made: list[Path] = []
    if figures:
        from drift.experiments.report.sweep_figures import study_figures

        for study in data["studies"]:
            paths, notes = study_figures(study, out / "figures")
            made += paths
            study["figure_notes"] = notes
        data["figures"] = [p.relative_to(out).as_posix() for p in made]
    data_path = write_experiment_data(data, out / "data" / f"{NAME}{SUFFIX}")
    # the tables from the file as written (sorted keys), so --from-data gives the same bytes
    return [data_path, *write_tables(read_sweeps_data(data_path), out), *made]


def build_sweeps_report_from_data(data: dict[str, Any], out: str | Path) -> list[Path]:
    """<out>/sweeps.{md,tex,csv} from the report data alone (the figures linked as made)."""
    return write_tables(data, Path(out))


def studies_with_best(runs: str | Path) -> list[tuple[str, str]]:
    """(storage, study) of every study under <runs>/sweeps that drift-sweep best has scored."""
    found = []
    for path in sorted(Path(runs).glob("sweeps/*/best/summary.json")):
        summary = json.loads(path.read_text())
        found.append((summary["storage"], summary["study"]))
    return found
