"""Output paths of every console script (issue 13 items 8, 9 and 11): drift/data/outdir.py.

- A read-only output, or ``--out`` naming a file where a directory is expected (or the
  reverse), is one line and exit 2 before any work, with nothing written.
- One run at a time per output: a second run refuses naming the holder, or waits (``--wait``);
  a rerun of drift-eval leaves only its own files.
- ``--workers`` below 1 is one line and exit 2 on every command that has it.

Commands run in this process through ``drift.cli.run`` (what the console scripts call), except
the concurrent drift-eval runs, which are real processes.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drift.cli import run
from drift.data.outdir import OutputLock, check_output
from drift.errors import DriftError
from drift.experiments.predict import predict_agent

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def read_only(folder: Path) -> Iterator[None]:
    """``folder`` made read-only for this user: chmod, or for root (whom permissions do not
    stop) the immutable attribute, as a read-only mount would be."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)
        return
    made = subprocess.run(["chattr", "+i", str(folder)], capture_output=True)
    if made.returncode != 0:
        pytest.skip("running as root without chattr: cannot make a read-only directory")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(folder)], check=True)


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def one_line(capsys: pytest.CaptureFixture, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


# ---- the module itself ---------------------------------------------------------------------------
def test_lock_refuses_naming_the_holder_waits_and_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "new" / "scores"
    with OutputLock(out, "drift-eval"):
        lock = tmp_path / "new" / ".scores.lock"
        assert "drift-eval (pid" in lock.read_text()
        with pytest.raises(DriftError, match=r"in use by drift-eval \(pid \d+ on .*--wait"):
            OutputLock(out, "drift-eval").__enter__()
        got: list[float] = []

        def waiter() -> None:
            with OutputLock(out, "drift-eval", wait=True):
                got.append(time.time())

        thread = threading.Thread(target=waiter)
        thread.start()
        time.sleep(0.3)
        assert not got  # still waiting
        released = time.time()
    thread.join(10)
    assert got and got[0] >= released
    assert not (tmp_path / "new").exists()  # the lock file and the folder made for it: gone


def test_check_output_kinds(tmp_path: Path) -> None:
    afile, adir = tmp_path / "f.npz", tmp_path / "d"
    afile.write_bytes(b"x")
    adir.mkdir()
    with pytest.raises(DriftError, match="is a file, not a directory"):
        check_output(afile, "dir")
    with pytest.raises(DriftError, match="is a directory, not a file"):
        check_output(adir, "file")
    with pytest.raises(DriftError, match="is a file, so it cannot hold"):
        check_output(afile / "sub" / "x", "dir")
    assert check_output(tmp_path / "a" / "b", "dir") == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()  # nothing made by a check


# ---- every command ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def inputs(scored_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("outdir")
    predictions = root / "cv.npz"
    predict_agent("constant_velocity", scored_cache, predictions, progress=False)
    grid = root / "grid.yaml"
    grid.write_text("name: g\nkind: comparison\ncells:\n  - {name: cv, agent: constant_velocity}\n")
    return {"scenes": scored_cache, "predictions": predictions, "grid": grid, "root": root}


# command -> (cli module, argv with {out}, what --out is, the library function doing the work)
COMMANDS = {
    "eval": ("eval", "--scenes {scenes} --predictions {predictions} --out {out} --no-progress",
             "dir", "drift.scoring.evaluate:evaluate"),
    "predict": ("predict", "--agent constant_velocity --scenes {scenes} --out {out}", "file",
                "drift.experiments.predict:predict_agent"),
    "train": ("train", "--profile smoke --scenes {scenes} --out {out} --no-progress", "dir",
              "drift.train.run:train"),
    "build": ("data", "build --split test --scenes 4 --profile smoke --out {out} --no-progress",
              "dir", "drift.data.build:build_cache"),
    "show": ("data", "show {scenes} --out {out}", "file", "drift.data.show:show_scene"),
    "export-navsim": ("data", "export-navsim --scenes {scenes} --out {out} --no-progress", "dir",
                      "drift.data.navsim.export:export_navsim"),
    "prior-png": ("data", "prior --scenes {scenes} --png {out} --no-progress", "file",
                  "drift.data.prior.build:ensure_prior"),
    "report": ("report", "--runs {root} --out {out}", "dir",
               "drift.experiments.report.build:find_experiments"),
    "bench": ("bench", "latency --profile smoke --quick --out {out}", "file",
              "drift.experiments.bench.latency:run_latency"),
    "ablate-runs": ("ablate", "--grid {grid} --profile smoke --train-scenes {scenes} "
                    "--test-scenes {scenes} --runs {out} --no-progress", "dir",
                    "drift.experiments.grid.jobs:run_grid_jobs"),
    "ablate-reports": ("ablate", "--grid {grid} --profile smoke --train-scenes {scenes} "
                       "--test-scenes {scenes} --runs {root}/runs --reports {out} --no-progress",
                       "dir", "drift.experiments.grid.jobs:run_grid_jobs"),
    "sweep": ("sweep", "run --storage journal:{root}/j.journal --study s --trials 1 --runs {out} "
              "--train-scenes {scenes} --val-scenes {scenes} --no-progress", "dir",
              "drift.experiments.sweep.worker:run_worker"),
}  # fmt: skip


def _no_work(monkeypatch: pytest.MonkeyPatch, target: str) -> None:
    module, name = target.split(":")

    def started(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"{target} ran: the output was not checked before the work")

    monkeypatch.setattr(f"{module}.{name}", started)


def _main(cli: str):  # noqa: ANN202
    import importlib

    return importlib.import_module(f"drift.cli.{cli}").main


@pytest.mark.parametrize("case", ["wrong-kind", "read-only"])
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_unwritable_or_wrong_kind_output_refused_before_any_work(
    command: str,
    case: str,
    inputs: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
) -> None:
    cli, argv, kind, work = COMMANDS[command]
    _no_work(monkeypatch, work)
    monkeypatch.setenv("DRIFT_DERIVED_CACHE", str(tmp_path / "derived"))
    if case == "wrong-kind":  # a file where a directory is expected, or the reverse
        out = tmp_path / ("taken.txt" if kind == "dir" else "taken")
        out.write_text("mine") if kind == "dir" else (out / "keep").mkdir(parents=True)
        expected = "is a file, not a directory" if kind == "dir" else "is a directory, not a file"
        before = snapshot(tmp_path)
        assert run(_main(cli), argv.format(out=out, **inputs).split()) == 2
        one_line(capsys, str(out), expected)
        assert snapshot(tmp_path) == before
        return
    locked = tmp_path / "locked"
    out = locked / ("out" if kind == "dir" else "out.json")
    with read_only(locked):
        assert run(_main(cli), argv.format(out=out, **inputs).split()) == 2
        one_line(capsys, str(out), "is not writable")
        assert not list(locked.iterdir())


def test_eval_into_an_existing_read_only_directory(
    inputs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """The issue's case: drift-eval used to score everything, then fail to write."""
    _no_work(monkeypatch, "drift.scoring.evaluate:evaluate")
    out = tmp_path / "scores"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    argv = COMMANDS["eval"][1].format(out=out, **inputs).split()
    with read_only(out):
        assert run(_main("eval"), argv) == 2
    one_line(capsys, f"{out}: {out.absolute()} is not writable")
    assert snapshot(out) == {"summary.json": b"{}"}


def test_prior_into_a_read_only_derived_cache(
    inputs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """drift-data prior writes the derived-data cache (drift/data/derived.py): checked first."""
    _no_work(monkeypatch, "drift.data.prior.build:ensure_prior")
    derived = tmp_path / "derived"
    monkeypatch.setenv("DRIFT_DERIVED_CACHE", str(derived))
    with read_only(derived):
        assert run(_main("data"), ["prior", "--scenes", str(inputs["scenes"])]) == 2
        one_line(capsys, "derived-data cache ($DRIFT_DERIVED_CACHE)", "is not writable")
        assert not list(derived.iterdir())


LOCKED = ["eval", "predict", "train", "build", "export-navsim", "report", "prior-png"]


@pytest.mark.parametrize("command", LOCKED)
def test_output_in_use_is_refused_naming_the_holder(
    command: str,
    inputs: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
) -> None:
    """Another run holds the output (its lock, taken here): the command refuses at once."""
    cli, argv, kind, work = COMMANDS[command]
    _no_work(monkeypatch, work)
    monkeypatch.setenv("DRIFT_DERIVED_CACHE", str(tmp_path / "derived"))
    out = tmp_path / ("out" if kind == "dir" else "out.png")
    held = out
    if command == "prior-png":  # what drift-data prior writes: the prior, in the derived cache
        from drift.data.prior.file import prior_path

        held = prior_path(inputs["scenes"])
    with OutputLock(held, "drift-other"):
        assert run(_main(cli), argv.format(out=out, **inputs).split()) == 2
    one_line(capsys, str(held), "in use by drift-other (pid", "--wait")
    assert not out.exists() and not held.exists()


# ---- two real drift-eval processes ------------------------------------------------------------
def _eval(inputs: dict[str, Path], out: Path, *extra: str) -> list[str]:
    argv = COMMANDS["eval"][1].format(out=out, **inputs).split()
    return [sys.executable, "-m", "drift.cli.eval", *argv, *extra]


def test_second_eval_refuses_or_waits_for_the_first(
    inputs: dict[str, Path], tmp_path: Path
) -> None:
    """Run A holds --out while its workers score (blocked: tests/signal_site); B refuses in one
    line naming A; C with --wait waits, A is stopped by SIGTERM, and C then scores alone."""
    out = tmp_path / "scores"
    marks = tmp_path / "marks"
    marks.mkdir()
    hook = {"slow": "drift.scoring.evaluate:_score_tokens", "marks": str(marks)}
    env = dict(os.environ, DRIFT_TEST_HOOK=json.dumps(hook),
               PYTHONPATH=os.pathsep.join([str(ROOT / "tests" / "signal_site"), str(ROOT)]))  # fmt: skip
    first = subprocess.Popen(_eval(inputs, out, "--workers", "2"), cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    waiting = None
    try:
        deadline = time.time() + 120
        while len(os.listdir(marks)) < 2 and first.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert first.poll() is None and len(os.listdir(marks)) == 2
        second = subprocess.run(_eval(inputs, out), cwd=ROOT, capture_output=True, text=True)
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"in use by drift-eval (pid {first.pid} on" in lines[0]
        waiting = subprocess.Popen(_eval(inputs, out, "--wait"), cwd=ROOT, text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
        line = waiting.stderr.readline()
        assert f"waiting for drift-eval (pid {first.pid}" in line, line
        first.send_signal(signal.SIGTERM)
        assert first.wait(60) == 128 + signal.SIGTERM
        stdout, stderr = waiting.communicate(timeout=120)
        assert waiting.returncode == 0, stderr
        assert "PDMS" in stdout and json.loads((out / "summary.json").read_text())["pdms"]
    finally:
        for process in (first, waiting):
            if process is not None and process.poll() is None:
                process.kill()


def test_rerun_of_eval_replaces_the_previous_runs_files(
    inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """--metrics pdms,epdms then --metrics pdms into one --out: no scores_epdms.csv is left
    beside the new summary.json."""
    out = tmp_path / "scores"
    argv = COMMANDS["eval"][1].format(out=out, **inputs).split()
    assert run(_main("eval"), argv) == 0
    assert (out / "scores_epdms.csv").exists()
    assert run(_main("eval"), [*argv, "--metrics", "pdms"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["scores_pdms.csv", "summary.json"]
    assert "epdms" not in json.loads((out / "summary.json").read_text())


# ---- --workers ------------------------------------------------------------------------------------
WORKERS = {
    "eval": ("eval", COMMANDS["eval"][1]),
    "build": ("data", COMMANDS["build"][1]),
    "prepare": ("data", "prepare --profile smoke --data-dir {root}/data --no-progress"),
    "prior": ("data", "prior --scenes {scenes} --no-progress"),
    "train": ("train", COMMANDS["train"][1]),
    "ablate": ("ablate", COMMANDS["ablate-runs"][1]),
    "sweep": ("sweep", COMMANDS["sweep"][1]),
    "bench": ("bench", "scorer --scenes {scenes}"),
}


@pytest.mark.parametrize("value", ["-3", "0"])
@pytest.mark.parametrize("command", sorted(WORKERS))
def test_workers_below_one_is_one_line(
    command: str, value: str, inputs: dict[str, Path], tmp_path: Path, capsys
) -> None:
    cli, argv = WORKERS[command]
    argv = argv.format(out=tmp_path / "out", **inputs).split()
    assert run(_main(cli), [*argv, "--workers", value]) == 2
    one_line(capsys, f"--workers {value}", "at least 1")
    assert not (tmp_path / "out").exists()
