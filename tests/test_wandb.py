"""wandb offline logging for real (issue 17 item 5): a tiny training run with train.wandb=true
and drift-report --wandb, each read back from the offline run's ``.wandb`` file.

No network and nothing in the home folder: wandb runs offline with its config, cache, data and
artifact folders in a temporary folder, and HOME points at an empty temporary folder that must
hold nothing of wandb's afterwards. WANDB_DIR points at yet another folder, which must stay
empty: the runs go where drift puts them (<run dir>/wandb/, <--wandb-dir>/wandb/), not where
wandb's defaults would.

wandb ≥ 0.20 has no Python reader of its ``.wandb`` transaction log any more (the old
``wandb.sdk.internal.datastore``); :func:`wandb_records` reads the format it documented, a
LevelDB log (https://github.com/google/leveldb/blob/main/doc/log_format.md) after a 7-byte
``:W&B`` header, whose records are ``wandb.proto.wandb_internal_pb2.Record`` messages.
"""

from __future__ import annotations

import csv
import json
import math
import struct
import sys
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from drift.config import load_config
from drift.data.cache import SceneCache
from tests.conftest import in_process
from tests.test_imports import loaded_after
from tests.test_report_data import make_experiment

pytestmark = pytest.mark.xdist_group("test_wandb")  # one worker: one wandb service start

# one epoch per stage, two batches each: four steps, both stages
TINY = ["train.batch_size=8", "train.limit_train_batches=2", "train.log_every_n_steps=1",
        "train.stage2_epochs=1"]  # fmt: skip

# the .wandb file: wandb's old datastore.py (header "<4sHB": ":W&B", 0xBEE1, version 0) and
# LevelDB's log format (32 KiB blocks; records "<IHB": checksum, length, type)
HEADER = struct.Struct("<4sHB")
WANDB_HEADER = (b":W&B", 0xBEE1, 0)
RECORD = struct.Struct("<IHB")
BLOCK = 32768
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def wandb_records(path: Path) -> Iterator:
    """The ``Record`` messages of a ``.wandb`` file, in order, their checksums verified
    (wandb's checksum: zlib's CRC-32 of the data, seeded with the CRC-32 of the type byte)."""
    from wandb.proto import wandb_internal_pb2

    raw = path.read_bytes()
    assert HEADER.unpack_from(raw) == WANDB_HEADER, f"{path}: not a .wandb file"
    position, pending = HEADER.size, b""
    while position + RECORD.size <= len(raw):
        left = BLOCK - position % BLOCK
        if left < RECORD.size:  # a block's zero-padded trailer
            position += left
            continue
        checksum, length, kind = RECORD.unpack_from(raw, position)
        if kind == 0 and length == 0:  # zero padding up to the block's end
            position += left
            continue
        data = raw[position + RECORD.size : position + RECORD.size + length]
        assert zlib.crc32(data, zlib.crc32(bytes([kind]))) == checksum, f"{path}@{position}"
        position += RECORD.size + length
        assert kind in (FULL, FIRST, MIDDLE, LAST), f"{path}@{position}: record type {kind}"
        pending += data
        if kind in (FULL, LAST):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            pending = b""
            yield record
    assert pending == b"", f"{path}: ends inside a record"


def read_run(folder: Path, wait_s: float = 30.0) -> dict:
    """What a finished offline run folder holds: its run record, config, history rows, summary
    and exit code (history rows as {key: value}, nested keys joined by "/").

    wandb's service process writes the file's last block just after ``finish()`` returns
    (measured: about 10 ms later, in 8 of 40 runs in a row); so this reads it again until its
    exit record is there, for at most ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            run = _read_run(folder)
            if run["exit_code"] is not None:
                return run
            problem = f"{folder}: no exit record"
        except AssertionError as exc:  # a block still being written
            problem = str(exc)
        if time.monotonic() > deadline:
            raise AssertionError(f"{problem} after {wait_s} s")
        time.sleep(0.02)


def _read_run(folder: Path) -> dict:
    (log,) = folder.glob("run-*.wandb")
    run, history, summary, exit_code = None, [], {}, None
    config: dict = {}
    for record in wandb_records(log):
        kind = record.WhichOneof("record_type")
        if kind == "run":
            run = record.run
            config.update({u.key: json.loads(u.value_json) for u in run.config.update})
        elif kind == "config":
            config.update({u.key: json.loads(u.value_json) for u in record.config.update})
        elif kind == "history":
            history.append({_key(i): json.loads(i.value_json) for i in record.history.item})
        elif kind == "summary":
            summary.update({_key(u): json.loads(u.value_json) for u in record.summary.update})
        elif kind == "exit":
            exit_code = record.exit.exit_code
    assert run is not None, f"{log}: no run record"
    return {"run": run, "config": config, "history": history, "summary": summary,
            "exit_code": exit_code}  # fmt: skip


def _key(item) -> str:
    return "/".join(item.nested_key) if item.nested_key else item.key


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


@pytest.fixture(scope="module")
def wandb_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Path]]:
    """Offline, silent wandb whose every folder is temporary (module scope: wandb's service
    process starts once and keeps the environment it started with)."""
    base = tmp_path_factory.mktemp("wandb_env")
    places = {name: base / name for name in ("home", "elsewhere", "config", "cache", "data",
                                             "artifacts")}  # fmt: skip
    for place in places.values():
        place.mkdir()
    import matplotlib  # its font cache where it is now: a fresh one in HOME is seconds to build

    fonts = matplotlib.get_cachedir()
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MPLCONFIGDIR", fonts)
        for name, value in {
            "HOME": places["home"], "WANDB_DIR": places["elsewhere"],
            "WANDB_CONFIG_DIR": places["config"], "WANDB_CACHE_DIR": places["cache"],
            "WANDB_DATA_DIR": places["data"], "WANDB_ARTIFACT_DIR": places["artifacts"],
            "WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DISABLE_GIT": "true",
            "WANDB_DISABLE_CODE": "true", "WANDB_CONSOLE": "off",
            # no system-metrics process (it competes with the training for 2 cores) and no
            # pip list per run: wandb's private settings x_disable_stats, x_save_requirements
            "WANDB__DISABLE_STATS": "true", "WANDB__SAVE_REQUIREMENTS": "false",
        }.items():  # fmt: skip
            patch.setenv(name, str(value))
        for name in ("WANDB_API_KEY", "WANDB_BASE_URL", "WANDB_PROJECT", "WANDB_ENTITY"):
            patch.delenv(name, raising=False)
        yield places
        wandb = sys.modules.get("wandb")
        if wandb is not None:  # stop the service process this module started
            wandb.teardown()
    assert _files(places["elsewhere"]) == [], "a wandb run went to WANDB_DIR"
    home = [str(p.relative_to(places["home"])) for p in _files(places["home"])]
    assert not [p for p in home if "wandb" in p], home


def _metrics(path: Path) -> dict[str, list[float]]:
    """A CSVLogger metrics.csv as {column: its non-empty values, in row order}."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {
        key: [float(row[key]) for row in rows if row[key] != ""]
        for key in rows[0]
        if key not in ("epoch", "step")
    }


def test_a_training_run_logs_each_stage_to_its_own_offline_run(
    wandb_env: dict[str, Path], drt_cache: SceneCache, tmp_path: Path, monkeypatch
) -> None:
    """Both stages of a tiny run: one wandb run each under <run dir>/wandb/, named and grouped
    after the run directory, with the resolved config and every metric of the CSVLogger (the
    same values), finished with exit code 0."""
    from drift.train.run import train

    monkeypatch.chdir(tmp_path)  # a run left in the current folder would show here
    root = tmp_path / "run"
    train(load_config("smoke", [*TINY, "train.wandb=true"]), root, drt_cache.root, progress=False)
    folders = sorted((root / "wandb").glob("offline-run-*"))
    assert len(folders) == 2, folders
    resolved = OmegaConf.to_container(OmegaConf.load(root / "config.yaml"), resolve=True)
    runs = {(r := read_run(folder))["run"].display_name: r for folder in folders}
    assert sorted(runs) == ["run-stage1", "run-stage2"]
    for stage in (1, 2):
        logged = runs[f"run-stage{stage}"]
        assert logged["run"].run_group == "run" and logged["run"].project == "drift"
        assert logged["exit_code"] == 0
        config = {k: v for k, v in logged["config"].items() if k != "_wandb"}
        assert config == resolved
        expected = _metrics(root / "logs" / f"stage{stage}" / "metrics.csv")
        assert {"train/loss_step", "train/loss_epoch"} <= set(expected)
        for key, values in expected.items():
            got = [row[key] for row in logged["history"] if key in row]
            assert got == pytest.approx(values, rel=1e-6), key
    assert [p.name for p in tmp_path.iterdir()] == ["run"]
    assert sys.modules["wandb"].run is None  # no run left open for the next training


def test_a_failed_fit_finishes_its_run_with_exit_code_1(wandb_env, tmp_path: Path) -> None:
    """Lightning calls finalize("failed") when a fit raises (a NaN loss, Ctrl-C): the stage's
    run ends there, marked failed, and a second finalize does nothing."""
    import wandb

    from drift.train.tracking import StageWandbLogger

    logger = StageWandbLogger(project="drift", save_dir=str(tmp_path), mode="offline",
                              name="x-stage1", config={"seed": 3})  # fmt: skip
    logger.log_metrics({"train/loss_step": 2.5}, step=0)
    logger.finalize("failed")
    logger.finalize("failed")
    assert wandb.run is None
    (folder,) = (tmp_path / "wandb").glob("offline-run-*")
    logged = read_run(folder)
    assert logged["exit_code"] == 1 and logged["config"]["seed"] == 3
    assert [row["train/loss_step"] for row in logged["history"]] == [2.5]


def _logged_tables(folder: Path) -> dict[str, dict]:
    """{key: the table's JSON (columns, data)} of the tables an offline run logged."""
    logged = read_run(folder)
    assert logged["exit_code"] == 0
    (row,) = logged["history"]  # one wandb.log of every table
    tables = {}
    for key, value in row.items():
        if key.endswith("/_type"):
            assert value == "table-file", key
            name = key.removesuffix("/_type")
            assert logged["summary"][f"{name}/path"] == row[f"{name}/path"]
            tables[name] = json.loads((folder / "files" / row[f"{name}/path"]).read_text())
    return tables


def _same(got: list, want: list) -> bool:
    if len(got) != len(want):
        return False
    for a, b in zip(got, want, strict=True):
        if isinstance(b, float) and math.isnan(b):
            if not (isinstance(a, float) and math.isnan(a)):
                return False
        elif a != b:
            return False
    return True


def test_report_wandb_logs_every_table_of_every_csv(wandb_env: dict[str, Path], tmp_path: Path,
                                                     monkeypatch) -> None:  # fmt: skip
    """drift-report --wandb from runs and --from-data --wandb-dir: one offline run each under
    <dir>/wandb/, holding each table of each .csv (a .csv holds several) row for row."""
    from drift.experiments.report.tracking import csv_tables

    monkeypatch.chdir(tmp_path)
    runs, out = tmp_path / "runs", tmp_path / "reports"
    make_experiment(runs, [0, 1], {"full": 0.0, "no_dec": -0.05})
    done = in_process("drift.cli.report", "--runs", str(runs), "--out", str(out),
                      "--no-figures", "--wandb")  # fmt: skip
    assert done.returncode == 0, done.stderr
    (folder,) = (runs / "wandb").glob("offline-run-*")
    assert f"wrote {folder} (wandb, offline)" in done.stdout
    expected = csv_tables(out / "toy.csv")
    assert len(expected) >= 2  # the multi-table .csv that the first log_wandb crashed on
    tables = _logged_tables(folder)
    assert sorted(tables) == [f"toy/table{n}" for n in range(1, len(expected) + 1)]
    for n, (columns, rows) in enumerate(expected, start=1):
        table = tables[f"toy/table{n}"]
        assert table["columns"] == columns
        assert len(table["data"]) == len(rows)
        assert all(_same(a, b) for a, b in zip(table["data"], rows, strict=True)), n
    assert read_run(folder)["config"]["tables"] == ["toy.csv"]

    again = tmp_path / "elsewhere"
    done = in_process("drift.cli.report", "--from-data", str(out / "data"), "--out",
                      str(tmp_path / "rebuilt"), "--wandb", "--wandb-dir", str(again))  # fmt: skip
    assert done.returncode == 0, done.stderr
    (rebuilt,) = (again / "wandb").glob("offline-run-*")
    assert _logged_tables(rebuilt).keys() == tables.keys()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere", "rebuilt", "reports",
                                                          "runs"]  # fmt: skip


def test_without_wandb_installed_both_refuse_before_writing(
    drt_cache: SceneCache, tmp_path: Path, monkeypatch
) -> None:
    from drift.errors import ConfigError, DriftError
    from drift.train.run import train

    monkeypatch.setitem(sys.modules, "wandb", None)  # makes `import wandb` fail
    with pytest.raises(DriftError, match=r"train.wandb=true needs wandb: pip install"):
        train(load_config("smoke", [*TINY, "train.wandb=true"]), tmp_path / "run",
              drt_cache.root, progress=False)  # fmt: skip
    assert not (tmp_path / "run").exists()
    make_experiment(tmp_path / "runs", [0], {"full": 0.0})
    done = in_process("drift.cli.report", "--runs", str(tmp_path / "runs"), "--out",
                      str(tmp_path / "reports"), "--wandb")  # fmt: skip
    assert done.returncode != 0 and "--wandb needs wandb: pip install" in done.stderr
    assert not (tmp_path / "reports").exists()
    with pytest.raises(ConfigError, match="train.wandb_mode='offlin'; valid: offline, online"):
        load_config("smoke", ["train.wandb_mode=offlin"])


def test_wandb_is_imported_only_when_asked_for(tmp_path: Path) -> None:
    """drift-report without --wandb and a training's loggers without train.wandb leave wandb
    unimported (about a second of import, and a service process, for nothing)."""
    make_experiment(tmp_path / "runs", [0], {"full": 0.0})
    code = (
        "from pathlib import Path\n"
        "from drift.cli import report, run\n"
        "from drift.config import load_config\n"
        "from drift.train.run import _logger\n"
        f"tmp = Path({str(tmp_path)!r})\n"
        "argv = ['--runs', str(tmp / 'runs'), '--out', str(tmp / 'out'), '--no-figures']\n"
        "assert run(report.main, argv) == 0\n"
        "assert len(_logger(load_config('smoke'), tmp / 'run', 1)) == 1\n"
    )
    assert loaded_after(code, ("wandb",), cwd=tmp_path) == []
