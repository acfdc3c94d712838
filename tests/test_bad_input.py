"""Bad input everywhere (issue 7 part 4): one line naming what and where, exit 2, nothing touched.

Covered elsewhere, not repeated here: bad predictions files through drift-eval (shape, NaN,
duplicate / unknown / missing tokens): tests/test_eval.py::
test_bad_predictions_are_refused_with_one_line; bad grids (empty cells, unknown cell key,
duplicate name, dangling from, bad override, unknown agent, bad kind):
tests/test_ablate.py::test_bad_grid_is_one_line_exit_2; bad sweep spaces (unknown param type,
bad / training key, unknown placeholder, low > high, code in derived, wrong value type, unused
param, YAML syntax, missing file): tests/test_sweep.py::test_bad_space_is_one_line_exit_2; bad
--set on drift-data and the config loader: tests/test_config.py; another config in a run
directory: tests/test_train.py::test_smoke_train_predict_eval_cli.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drift.cli import run
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions, save_predictions
from drift.errors import DriftError
from drift.scoring.evaluate import evaluate
from drift.scoring.fast import epdms_batch, score_batch
from drift.scoring.reference.pdm_score import MAX_POSE_VALUE, epdms, score_v1, score_v2
from tests.test_scoring_properties import (
    ALLOWED_V1,
    ALLOWED_V2,
    NUM_SCENES,
    golden_cache,
    smooth_trajectories,
)

ROOT = Path(__file__).resolve().parents[1]


def snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``root`` with its bytes and mtime: 'untouched' means equal snapshots."""
    if root.is_file():
        return {root.name: (root.read_bytes(), root.stat().st_mtime_ns)}
    return {
        str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def one_line(capsys: pytest.CaptureFixture, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


# ---- B1: the scorer on degenerate trajectories ---------------------------------------------------
SPECIAL = (0.0, 1e6, -1e6, 3.4e38, -3.4e38, 1e300, math.nan, math.inf, -math.inf)
OPERATIONS = ("reverse", "backward", "jumps", "flips", "spike", "constant")


@st.composite
def degenerate_trajectories(draw: st.DrawFn) -> np.ndarray:
    """(8, 3) local poses: zeros, a smooth drive or noise, then up to three of: time reversed,
    driven backwards, 1000 m jumps between poses, heading flips of π at every pose, special
    values (±1e6, ±3.4e38, 1e300, NaN, ±inf) at random entries, or one huge constant."""
    kind = draw(st.sampled_from(("zeros", "smooth", "noise")))
    if kind == "zeros":
        poses = np.zeros((8, 3))
    elif kind == "smooth":
        poses = draw(smooth_trajectories())
    else:
        values = draw(st.lists(st.floats(-200, 200), min_size=24, max_size=24))
        poses = np.array(values).reshape(8, 3)
    for op in draw(st.lists(st.sampled_from(OPERATIONS), max_size=3)):
        if op == "reverse":
            poses = poses[::-1].copy()
        elif op == "backward":
            poses[:, :2] *= -1
        elif op == "jumps":
            poses[:, draw(st.integers(0, 1))] += draw(st.sampled_from((1000.0, -1000.0))) * (
                np.arange(8) + 1
            )
        elif op == "flips":
            poses[:, 2] += math.pi * (np.arange(8) % 2)
        elif op == "spike":
            for _ in range(draw(st.integers(1, 3))):
                row, col = draw(st.integers(0, 7)), draw(st.integers(0, 2))
                poses[row, col] = draw(st.sampled_from(SPECIAL))
        else:
            poses[:] = draw(st.sampled_from((1e6, -1e6)))
    return poses


def _in_range(metrics: dict, score: float, allowed: dict) -> None:
    for key, values in allowed.items():
        assert metrics[key] in values, (key, metrics[key])
    assert 0.0 <= metrics["ego_progress"] <= 1.0, metrics["ego_progress"]
    assert 0.0 <= score <= 1.0, score


def _scorable(poses: np.ndarray) -> bool:
    return bool((np.abs(poses) <= MAX_POSE_VALUE).all())


def check_scene(index: int, poses: np.ndarray) -> None:
    """Reference and fast path on golden scene ``index``, v1 and v2 (+ EC against the scene's
    predecessor): both score within the allowed sets (navsim.md §3.7–3.13, §4.1, §4.5) and
    agree, or both refuse with one line naming the scene's token."""
    v1, v2, prev = (
        golden_cache("v1", index),
        golden_cache("v2", index),
        golden_cache("v2", index, True),
    )
    if not _scorable(poses):
        for cache, call in (
            (v1, lambda: score_v1(v1, poses)),
            (v1, lambda: score_batch([v1], poses[None], "v1")),
            (v2, lambda: score_v2(v2, poses)),
            (v2, lambda: score_batch([v2], poses[None], "v2")),
        ):
            with pytest.raises(DriftError) as info:
                call()
            assert cache.token in str(info.value) and "\n" not in str(info.value)
        return
    reference = score_v1(v1, poses)
    fast = score_batch([v1], poses[None], "v1")[0]
    for result in (reference, fast):
        _in_range(result.metrics, result.score, ALLOWED_V1)
        if (
            result.metrics["no_at_fault_collisions"] * result.metrics["drivable_area_compliance"]
            == 0
        ):
            assert result.score == 0.0  # navsim.md §3.13: the multipliers gate the score
    _agree(reference, fast)
    reference2, previous = score_v2(v2, poses), score_v2(prev, poses)
    fast2, fast_previous = score_batch([v2, prev], np.stack([poses, poses]), "v2")
    for result in (reference2, fast2):
        _in_range(result.metrics, result.score, ALLOWED_V2)
        assert result.metrics["multiplicative_metrics_prod"] in {0.0, 0.25, 0.5, 1.0}
    _agree(reference2, fast2)
    ec, final = epdms(reference2, previous)
    (fast_ec, fast_final), _ = epdms_batch([fast2, fast_previous], [fast_previous, None])
    assert ec in {0.0, 1.0} and 0.0 <= final <= 1.0, (ec, final)
    assert fast_ec == ec and abs(fast_final - final) <= 1e-9


def _agree(reference, fast) -> None:  # noqa: ANN001
    assert reference.metrics.keys() == fast.metrics.keys()
    for key, value in reference.metrics.items():
        if key == "ego_progress":
            assert abs(fast.metrics[key] - value) <= 1e-9, (key, value, fast.metrics[key])
        else:
            assert fast.metrics[key] == value, (key, value, fast.metrics[key])
    assert abs(fast.score - reference.score) <= 1e-9


@settings(max_examples=40, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(index=st.integers(0, NUM_SCENES - 1), poses=degenerate_trajectories())
def test_scorer_on_degenerate_trajectories_scores_in_range_or_refuses(
    index: int, poses: np.ndarray
) -> None:
    check_scene(index, poses)


BASE = np.stack([np.arange(1, 9) * 2.0, np.zeros(8), np.zeros(8)], axis=-1)
NAMED = {
    "zeros": np.zeros((8, 3)),
    "huge_1e6": np.full((8, 3), 1e6),
    "float32_max": np.full((8, 3), 3.4e38),
    "nan": np.where(np.arange(24).reshape(8, 3) == 4, np.nan, BASE),
    "inf": np.where(np.arange(24).reshape(8, 3) == 4, np.inf, BASE),
    "beyond_float32": np.full((8, 3), 1e300),  # used to crash the SVD: LinAlgError
    "reversed_time": BASE[::-1].copy(),
    "jumps_1000m": np.stack([np.arange(1, 9) * 1000.0, np.zeros(8), np.zeros(8)], axis=-1),
    "heading_flips": BASE + np.stack([np.zeros(8), np.zeros(8), np.arange(8) % 2 * np.pi], -1),
    # found by the property test above: the ego reverses at 33 m/s and a track's centroid lies
    # on its heading line, where nuPlan's unclipped arccos can be NaN; the fast path clipped it
    # to 0° (TTC 0) while the reference did not: both clip now (navsim.md §3.7)
    "back_300km": np.stack([np.full(8, -3e5), np.full(8, -3e5), np.zeros(8)], axis=-1),
    "back_1e6_heading_1e6": np.stack([np.full(8, -1e6), np.full(8, -1e6), np.full(8, 1e6)], -1),
}


@pytest.mark.parametrize("name", NAMED)
def test_named_degenerate_trajectories(name: str) -> None:
    """The issue's cases, each on every golden scene (before the fix NaN, inf and 1e300 ended
    in numpy's LinAlgError 'SVD did not converge' on both paths)."""
    for index in range(NUM_SCENES):
        check_scene(index, NAMED[name])


def test_degenerate_trajectories_on_embedded_scenes(scored_cache: Path) -> None:
    """drift-eval's library path on the 12 embedded scenes, fast and reference, with a named
    finite case per scene: every sub-score in its set, the two paths equal."""
    cache = SceneCache(scored_cache)
    finite = [p for n, p in NAMED.items() if _scorable(p)]
    poses = np.stack([finite[i % len(finite)] for i in range(len(cache))]).astype(np.float32)
    predictions = {"tokens": np.array(cache.tokens), "poses": poses}
    results = {
        path: evaluate(scored_cache, predictions, progress=False, path=path)
        for path in ("fast", "reference")
    }
    for rows in results.values():
        for row in rows["pdms"]:
            _in_range(row, row["score"], {k: v for k, v in ALLOWED_V1.items() if k in row})
        for row in rows["epdms"]:
            _in_range(row, row["score"], {k: v for k, v in ALLOWED_V2.items() if k in row})
            assert math.isnan(row["two_frame_extended_comfort"]) or row[
                "two_frame_extended_comfort"
            ] in {0.0, 1.0}
    for metric in ("pdms", "epdms"):
        for a, b in zip(results["fast"][metric], results["reference"][metric], strict=True):
            assert abs(a["score"] - b["score"]) <= 1e-9, (metric, a["token"])


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_predictions_file_refuses_non_finite_poses(
    value: float, scored_cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """save_predictions and load_predictions refuse NaN / ±inf naming the file and the first
    bad token; drift-eval on such a file exits 2 and leaves an existing output untouched."""
    from drift.cli.eval import main as eval_main

    tokens = SceneCache(scored_cache).tokens
    poses = np.zeros((len(tokens), 8, 3), np.float32)
    poses[5, 3, 1] = value
    target = tmp_path / "refused.npz"
    with pytest.raises(
        DriftError,
        match=rf"refused\.npz: 1 trajectories hold NaN or inf \(first token {tokens[5]}\)",
    ):
        save_predictions(target, tokens, poses)
    assert not target.exists() and not list(tmp_path.iterdir())
    bad = tmp_path / "bad.npz"
    np.savez(bad, tokens=np.array(tokens), poses=poses)
    with pytest.raises(DriftError, match=tokens[5]):
        load_predictions(bad)
    out = tmp_path / "scores"
    out.mkdir()
    (out / "summary.json").write_text('{"earlier": "result"}\n')
    before = snapshot(out)
    argv = ["--scenes", str(scored_cache), "--predictions", str(bad), "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert run(eval_main, argv) == 2
    one_line(capsys, str(bad), tokens[5])
    assert snapshot(out) == before


def _bad_arrays(case: str, n: int) -> dict[str, np.ndarray]:
    """A predictions file's arrays with one defect (issue 13 items 8 and 9)."""
    tokens = np.array([f"{i:016x}" for i in range(n)])
    poses = np.zeros((n, 8, 3), np.float32)
    proposals = np.zeros((n, 4, 8, 2), np.float32)
    alpha = np.full(4, 0.5, np.float32)
    arrays = {"tokens": tokens, "poses": poses}
    if case == "string_poses":  # a traceback (np.isfinite on str) before
        arrays["poses"] = np.full((n, 8, 3), "1.0")
    elif case == "complex_poses":  # scored as metres before
        arrays["poses"] = poses.astype(np.complex64) + 1j
    elif case == "bool_poses":  # scored as metres (0 / 1) before
        arrays["poses"] = np.ones((n, 8, 3), bool)
    elif case == "int_tokens":
        arrays["tokens"] = np.arange(n)
    elif case == "nan_proposals":  # accepted before
        proposals[1, 2, 3, 0] = np.nan
        arrays.update(proposals=proposals, proposal_alpha=alpha)
    elif case == "string_proposals":
        arrays.update(proposals=np.full((n, 4, 8, 2), "x"), proposal_alpha=alpha)
    elif case == "alpha_shape":
        arrays.update(proposals=proposals, proposal_alpha=np.full(3, 0.5, np.float32))
    elif case == "alpha_outside":
        arrays.update(proposals=proposals, proposal_alpha=np.full(4, 1.5, np.float32))
    elif case == "alpha_nan":
        arrays.update(proposals=proposals, proposal_alpha=np.full(4, np.nan, np.float32))
    return arrays


BAD_ARRAYS = {
    "string_poses": "poses has dtype <U3",
    "complex_poses": "poses has dtype complex64",
    "bool_poses": "poses has dtype bool",
    "int_tokens": "tokens has dtype int64",
    "nan_proposals": "proposals hold NaN or inf",
    "string_proposals": "proposals has dtype <U1",
    "alpha_shape": "proposal_alpha has shape (3,)",
    "alpha_outside": "proposal_alpha",
    "alpha_nan": "proposal_alpha",
}


@pytest.mark.parametrize("case", BAD_ARRAYS)
def test_predictions_file_refuses_wrong_dtypes_and_bad_proposals(case: str, tmp_path: Path) -> None:
    """load_predictions refuses (one line naming the file and the array) what scored as metres
    or crashed before; save_predictions writes nothing for the same arrays."""
    arrays = _bad_arrays(case, 6)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(DriftError) as info:
        load_predictions(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and BAD_ARRAYS[case] in message, message
    target = tmp_path / "written.npz"
    extra = {k: v for k, v in arrays.items() if k not in ("tokens", "poses")}
    if case not in ("string_poses", "complex_poses", "bool_poses", "int_tokens"):
        with pytest.raises(DriftError):
            save_predictions(target, list(arrays["tokens"]), arrays["poses"], **extra)
        assert not target.exists()


def test_drift_eval_refuses_string_poses_in_one_line(
    scored_cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """drift-eval on string poses: exit 2, one line (a numpy TypeError traceback before)."""
    from drift.cli.eval import main as eval_main

    tokens = np.array(SceneCache(scored_cache).tokens)
    bad = tmp_path / "strings.npz"
    np.savez(bad, tokens=tokens, poses=np.full((len(tokens), 8, 3), "0.5"))
    out = tmp_path / "scores"
    argv = ["--scenes", str(scored_cache), "--predictions", str(bad), "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert run(eval_main, argv) == 2
    one_line(capsys, str(bad), "poses has dtype")
    assert not out.exists()


def test_predictions_accept_integer_and_float64_poses(tmp_path: Path) -> None:
    """Real numbers of any width are metres: only non-real dtypes are refused."""
    tokens = np.array(["a", "b"])
    for dtype in (np.int32, np.float64, np.float16):
        path = tmp_path / f"{np.dtype(dtype).name}.npz"
        np.savez(path, tokens=tokens, poses=np.ones((2, 8, 3), dtype))
        assert load_predictions(path)["poses"].dtype == dtype


# ---- B2: malformed grids and sweep spaces -------------------------------------------------------
BAD_GRIDS = {
    "empty_file": ("", "a grid is a mapping"),
    "only_a_comment": ("# nothing\n", "a grid is a mapping"),
    "a_list": ("- a\n- b\n", "a grid is a mapping"),
    "yaml_syntax": ("name: x\ncells: [\n", "not valid YAML"),
    "tab_indent": ("name: x\n\tcells: []\n", "not valid YAML"),
    "unknown_top_key": ("name: x\ncels: []\ncells:\n  - {name: a}\n", "unknown key(s) cels"),
    "seed_not_int": ("name: x\ncells:\n  - {name: a, predict_seed: abc}\n", "predict_seed"),
    "seed_float": ("name: x\ncells:\n  - {name: a, predict_seed: 1.5}\n", "expected an integer"),
    "seed_negative": ("name: x\ncells:\n  - {name: a, predict_seed: -1}\n", "must be >= 0"),
    "latency_string": ("name: x\ncells:\n  - {name: a, latency: 'no'}\n", "true or false"),
    "privileged_string": ("name: x\ncells:\n  - {name: a, privileged: 'yes'}\n", "privileged"),
    "reference_list": ("name: x\nreference: [a]\ncells:\n  - {name: a}\n", "reference"),
    "grid_name_list": ("name: [x]\ncells:\n  - {name: a}\n", "name: expected text"),
    "cell_name_null": ("name: x\ncells:\n  - {name: null}\n", "cells[0].name"),
    "label_mapping": ("name: x\ncells:\n  - {name: a, label: {b: 1}}\n", "label"),
    "agent_list": ("name: x\ncells:\n  - {name: a, agent: [human]}\n", "agent"),
    "from_list": ("name: x\ncells:\n  - {name: a}\n  - {name: b, from: [a]}\n", "from"),
    "train_string": ("name: x\ncells:\n  - {name: a, train: 'model.dim=3'}\n", "train"),
    "cells_mapping": ("name: x\ncells: {a: 1}\n", "non-empty list"),
    "unknown_split": ("name: x\nsplit: holdout\ncells:\n  - {name: a}\n", "split 'holdout'"),
    "not_utf8": (b"\xff\xfe\x00name: x", "cannot read the grid file"),
    # issue 13: an agent has no model, so its inference overrides were never checked or used
    "agent_inference": (
        "name: x\ncells:\n  - {name: h, agent: human, inference: ['model.nope=1']}\n",
        "an agent cell has no model",
    ),
    "agent_valid_inference": (
        "name: x\ncells:\n  - {name: h, agent: human, inference: "
        "['model.inference.counts=[48]']}\n",
        "drop inference",
    ),
    "agent_latency": (
        "name: x\ncells:\n  - {name: h, agent: human, latency: true}\n",
        "drop inference/latency",
    ),
    "grid_name_dotdot": ("name: '..'\ncells:\n  - {name: a}\n", "grid name '..'"),
    "cell_name_dotdot": ("name: x\ncells:\n  - {name: '..'}\n", "cell name '..'"),
    "cell_name_newline": ('name: x\ncells:\n  - {name: "a\\n"}\n', "cell name 'a\\n'"),
}


@pytest.mark.parametrize("case", [*BAD_GRIDS, "missing_file", "unknown_name", "directory"])
def test_malformed_grid_is_one_line_exit_2_nothing_written(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from drift.cli.ablate import main as ablate_main

    grid = tmp_path / "grid.yaml"
    message = {"missing_file": "does not exist", "unknown_name": "unknown grid 'no_such_grid'",
               "directory": "cannot read the grid file"}.get(case)  # fmt: skip
    if case in BAD_GRIDS:
        text, message = BAD_GRIDS[case]
        grid.write_bytes(text if isinstance(text, bytes) else text.encode())
    elif case == "directory":
        grid.mkdir()
    runs = tmp_path / "runs"
    (runs / "x-smoke" / "a" / "seed_0").mkdir(parents=True)
    (runs / "x-smoke" / "a" / "seed_0" / "summary.json").write_text('{"done": true}\n')
    before = snapshot(runs)
    argv = ["--grid", "no_such_grid" if case == "unknown_name" else str(grid), "--profile",
            "smoke", "--train-scenes", str(tmp_path), "--test-scenes", str(tmp_path),
            "--runs", str(runs), "--reports", str(tmp_path / "reports"), "--no-progress"]  # fmt: skip
    assert run(ablate_main, argv) == 2
    one_line(capsys, message)
    assert snapshot(runs) == before and not (tmp_path / "reports").exists()


OK_SPACE = (
    "name: x\nkind: training\nparams:\n  a: {type: float, low: 0.1, high: 0.9}\n"
    "overrides: ['train.lr=${a}']\n"
)
BAD_SPACES = {
    "empty_file": ("", "must be a YAML mapping"),
    "a_scalar": ("3\n", "must be a YAML mapping"),
    "unknown_top_key": (OK_SPACE + "extra: 1\n", "unknown key 'extra'"),
    "name_not_text": (OK_SPACE.replace("name: x", "name: 3"), "'name' 3"),
    "params_list": (
        "name: x\nkind: training\nparams: [a]\noverrides: ['train.lr=${a}']\n",
        "'params' must be",
    ),  # fmt: skip
    "low_bool": (OK_SPACE.replace("low: 0.1", "low: true"), "finite numbers"),
    "high_inf": (OK_SPACE.replace("high: 0.9", "high: .inf"), "finite numbers"),
    "low_nan": (OK_SPACE.replace("low: 0.1", "low: .nan"), "params.a"),
    "log_string": (OK_SPACE.replace("high: 0.9}", "high: 0.9, log: 'yes'}"), "'log'"),
    "overrides_string": (OK_SPACE.replace("['train.lr=${a}']", "train.lr=${a}"), "overrides"),
    "sampler_string": (OK_SPACE + "sampler: fast\n", "'sampler' must be a mapping"),
    "sampler_value": (OK_SPACE + "sampler: {n_startup_trials: abc}\n", "n_startup_trials"),
    "enqueue_mapping": (OK_SPACE + "enqueue: {a: 0.5}\n", "'enqueue' must be a list"),
    "enqueue_outside": (OK_SPACE + "enqueue: [{a: 5.0}]\n", "outside [0.1, 0.9]"),
    "description_list": (OK_SPACE + "description: [a]\n", "'description' must be text"),
    "not_utf8": (b"\xff\xfe\x00name: x", "cannot read the sweep space"),
}


@pytest.mark.parametrize("case", [*BAD_SPACES, "directory"])
def test_malformed_sweep_space_is_one_line_exit_2_journal_untouched(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from drift.cli.sweep import main as sweep_main

    journal = tmp_path / "j.journal"
    storage = f"journal:{journal}"
    good = tmp_path / "good.yaml"
    good.write_text(OK_SPACE.replace("name: x", "name: earlier"))
    assert run(sweep_main, ["create", "--space", str(good), "--storage", storage, "--profile",
                            "smoke"]) == 0  # fmt: skip
    capsys.readouterr()
    before = snapshot(journal)
    space = tmp_path / "space.yaml"
    if case == "directory":
        space.mkdir()
        message = "no such sweep space file"
    else:
        text, message = BAD_SPACES[case]
        space.write_bytes(text if isinstance(text, bytes) else text.encode())
    argv = ["create", "--space", str(space), "--storage", storage, "--profile", "smoke"]
    assert run(sweep_main, argv) == 2
    one_line(capsys, message)
    assert snapshot(journal) == before


# ---- B3: unknown keys, and checkpoints from another config ---------------------------------------
@pytest.fixture()
def run_copy(tiny_run: Path, tmp_path: Path) -> Path:
    """What drift-predict reads of the tiny run (config, PCA, final weights), copied."""
    copy = tmp_path / "run"
    (copy / "checkpoints").mkdir(parents=True)
    for name in ("config.yaml", "pca.npz", "checkpoints/model.pt"):
        shutil.copy2(tiny_run / name, copy / name)
    return copy


def _existing_predictions(tmp_path: Path) -> tuple[Path, dict]:
    out = tmp_path / "predictions.npz"
    out.write_bytes(b"an earlier result\n")
    return out, snapshot(out)


@pytest.mark.parametrize("tool", ["train", "ablate", "predict"])
def test_unknown_config_key_is_one_line_exit_2(
    tool: str, tiny_run: Path, scored_cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """--set model.nope=1 on drift-train, drift-ablate and drift-predict: one line naming the
    key, exit 2; the existing run directory / runs / predictions file are untouched."""
    bad = ["--set", "model.nope=1"]
    run_before = snapshot(tiny_run)
    out, out_before = _existing_predictions(tmp_path)
    if tool == "train":
        from drift.cli.train import main

        argv = ["--profile", "smoke", "--scenes", str(scored_cache), "--out", str(tiny_run), *bad]
    elif tool == "ablate":
        from drift.cli.ablate import main

        argv = ["--grid", "component_table", "--profile", "smoke", "--train-scenes",
                str(scored_cache), "--test-scenes", str(scored_cache), "--runs",
                str(tmp_path / "runs"), "--no-progress", *bad]  # fmt: skip
    else:
        from drift.cli.predict import main

        argv = ["--checkpoint", str(tiny_run), "--scenes", str(scored_cache), "--out", str(out),
                "--no-progress", *bad]  # fmt: skip
    assert run(main, argv) == 2
    one_line(capsys, "model.nope")
    assert snapshot(tiny_run) == run_before and snapshot(out) == out_before
    assert not (tmp_path / "runs").exists()


def _edit_config(run_dir: Path, old: str, new: str) -> None:
    path = run_dir / "config.yaml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


DAMAGE = {
    # (what is done to the run copy, extra --set, the message's needles)
    "set_model_dim": (None, ["model.dim=64"], ["the weights do not match", "parameter "]),
    "edited_config_dim": (
        lambda r: _edit_config(r, "  dim: 32\n", "  dim: 48\n"),
        [],
        ["the weights do not match", "parameter "],
    ),
    "edited_config_unknown_key": (
        lambda r: _edit_config(r, "  dim: 32\n", "  dim: 32\n  nope: 1\n"),
        [],
        ["config.yaml: not a valid run config", "nope"],
    ),
    "config_yaml_syntax": (
        lambda r: (r / "config.yaml").write_text("model: {dim: [\n"),
        [],
        ["config.yaml: not a valid run config"],
    ),
    "extra_parameter": (
        lambda r: torch.save(
            {**torch.load(r / "checkpoints/model.pt"), "extra.weight": torch.zeros(2)},
            r / "checkpoints/model.pt",
        ),
        [],
        ["parameter extra.weight: in the checkpoint but not in the model"],
    ),
    "truncated_model_pt": (
        lambda r: (r / "checkpoints/model.pt").write_bytes(
            (r / "checkpoints/model.pt").read_bytes()[:1000]
        ),
        [],
        ["model.pt: not a readable checkpoint"],
    ),
    "garbage_model_pt": (
        lambda r: (r / "checkpoints/model.pt").write_bytes(b"\x00" * 4096),
        [],
        ["model.pt: not a readable checkpoint"],
    ),
    "model_pt_not_a_state_dict": (
        lambda r: torch.save([1, 2, 3], r / "checkpoints/model.pt"),
        [],
        ["model.pt: not a state dict of tensors"],
    ),
}


@pytest.mark.parametrize("case", DAMAGE)
def test_checkpoint_from_another_config_or_damaged_is_refused(
    case: str, run_copy: Path, scored_cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """drift-predict never loads weights into a model they were not trained for (it used to
    raise torch's multi-line RuntimeError, and latency.py loads with strict=False): one line
    naming the run directory and the first mismatching parameter, or the damaged file."""
    from drift.cli.predict import main

    damage, extra, needles = DAMAGE[case]
    if damage is not None:
        damage(run_copy)
    out, before = _existing_predictions(tmp_path)
    argv = ["--checkpoint", str(run_copy), "--scenes", str(scored_cache), "--out", str(out),
            "--no-progress", *[a for s in extra for a in ("--set", s)]]  # fmt: skip
    assert run(main, argv) == 2
    one_line(capsys, str(run_copy), *needles)
    assert snapshot(out) == before


def test_intact_copy_still_predicts(run_copy: Path, scored_cache: Path, tmp_path: Path) -> None:
    """The checks refuse only mismatches: the same copy, undamaged, predicts (also with an
    inference-only change that drops the aggregator's weights, paper Table IV's mean)."""
    from drift.experiments.predict import predict_checkpoint

    for extra in ([], ["model.aggregator.name=mean"]):
        out = tmp_path / f"p{len(extra)}.npz"
        assert predict_checkpoint(run_copy, scored_cache, out, overrides=extra, progress=False)
        assert np.isfinite(load_predictions(out)["poses"]).all()
