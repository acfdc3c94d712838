"""The sweeps report's figures: Optuna's matplotlib plots of one study, drawn from its report
data (sweeps.py) through an in-memory copy of the study, so they need no storage.

``sweeps_<study>_history.png``: the objective by trial and the best so far
(plot_optimization_history); ``sweeps_<study>_importance.png``: parameter importances
(plot_param_importances with PED-ANOVA, Optuna's own evaluator: fANOVA and mean decrease
impurity need scikit-learn, not a dependency here); ``sweeps_<study>_slice.png``, inference
studies only: the objective against each param (plot_slice).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

from drift.data.atomic import atomic_write_with
from drift.experiments.report.figures import DPI

STATES = {"complete": "COMPLETE", "pruned": "PRUNED", "fail": "FAIL"}  # finished trials drawn
MIN_IMPORTANCE_TRIALS = 2  # complete trials an importance needs (PED-ANOVA compares them)


def memory_study(study: dict[str, Any]) -> Any:
    """An in-memory Optuna study holding the finished trials of ``study`` (report data)."""
    import optuna
    from optuna.distributions import json_to_distribution
    from optuna.trial import TrialState, create_trial

    copy = optuna.create_study(study_name=study["study"], direction="maximize")
    for trial in study["trials"]:
        if trial["state"] not in STATES:
            continue  # running / waiting: nothing measured yet
        state = TrialState[STATES[trial["state"]]]
        copy.add_trial(create_trial(
            state=state, value=trial["value"] if state == TrialState.COMPLETE else None,
            params=trial["params"],
            distributions={k: json_to_distribution(d) for k, d in trial["distributions"].items()},
        ))  # fmt: skip
    return copy


def _save(axes: Any, path: Path) -> Path:
    import numpy as np

    from drift.data.show import plt  # matplotlib with the Agg backend

    fig = np.ravel(axes)[0].figure
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_with(
        path, lambda handle: fig.savefig(handle, format="png", dpi=DPI, bbox_inches="tight")
    )
    plt.close(fig)
    return path


def study_figures(study: dict[str, Any], folder: Path) -> tuple[list[Path], list[str]]:
    """Draw the study's figures into ``folder``; returns their paths and a note for each figure
    not drawn (why), for the report."""
    import optuna
    import optuna.visualization.matplotlib as plots
    from optuna.importance import PedAnovaImportanceEvaluator

    import drift.data.show  # noqa: F401  (selects the Agg backend before pyplot is used)

    name, copy = study["study"], memory_study(study)
    complete = [t for t in study["trials"] if t["state"] == "complete"]
    params = study["param_order"]
    target = f"val {study['sweep']['space']['metric'].upper()}"
    made, notes = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        made.append(_save(plots.plot_optimization_history(copy, target_name=target),
                          folder / f"sweeps_{name}_history.png"))  # fmt: skip
        values = {t["value"] for t in complete}
        if len(complete) < MIN_IMPORTANCE_TRIALS or len(params) < 2 or len(values) < 2:
            why = (f"{len(complete)} complete trial(s), {len(params)} param(s) and "
                   f"{len(values)} distinct value(s); it needs {MIN_IMPORTANCE_TRIALS} trials, "
                   "2 params and 2 values")  # fmt: skip
            notes.append(f"{name}: no parameter importance figure ({why}).")
        else:
            axes = plots.plot_param_importances(
                copy, evaluator=PedAnovaImportanceEvaluator(), target_name=target
            )
            made.append(_save(axes, folder / f"sweeps_{name}_importance.png"))
        if study["sweep"]["space"]["kind"] == "inference":
            made.append(_save(plots.plot_slice(copy, target_name=target),
                              folder / f"sweeps_{name}_slice.png"))  # fmt: skip
    return made, notes
