"""drift-report --wandb: the tables just written, as wandb Tables of one wandb run.

Where it goes: ``<wandb dir>/wandb/offline-run-<time>-<id>/``, the wandb dir being
drift-report's ``--wandb-dir`` (default: its ``--runs`` folder, which git ignores; never the
current folder or ~/). In offline mode (the default) its ``run-<id>.wandb`` file holds each
table in the run's history and summary and ``files/media/table/*.table.json`` their rows;
``wandb sync <that folder>`` uploads it later. wandb itself keeps debug logs and artifact
staging in ~/.cache/wandb and ~/.local/share/wandb unless WANDB_CACHE_DIR / WANDB_DATA_DIR
point elsewhere (wandb's own settings).

A .csv of drift-report holds several tables, each with its own header row and a blank line
after it (render.csv_text); each becomes one wandb Table, logged as ``<csv stem>/table<n>``
(n from 1, in file order; the title is each row's ``table`` column). Numbers are logged as
numbers, empty cells as None, the rest as text.
"""

from __future__ import annotations

import csv
from pathlib import Path

from drift.errors import DriftError

Cell = float | str | None


def csv_tables(path: Path) -> list[tuple[list[str], list[list[Cell]]]]:
    """(columns, rows) of each table of a drift-report .csv, in file order."""
    tables: list[tuple[list[str], list[list[Cell]]]] = []
    columns: list[str] | None = None
    with open(path, newline="") as handle:
        for row in csv.reader(handle):
            if not row:  # the blank line after a table: the next row is a header
                columns = None
            elif columns is None:
                columns = row
                tables.append((columns, []))
            else:
                tables[-1][1].append([_cell(value) for value in row])
    return tables


def _cell(value: str) -> Cell:
    if value == "":
        return None
    try:
        return float(value)
    except ValueError:
        return value


def require_wandb() -> None:
    """--wandb needs the ``wandb`` extra: checked before any table is written."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise DriftError("--wandb needs wandb: pip install -e '.[wandb]'") from None


def log_wandb(
    paths: list[Path], wandb_dir: str | Path, project: str = "drift", mode: str = "offline"
) -> Path:
    """Log every table of the .csv files among ``paths`` to one wandb run (job type
    ``report``) under ``<wandb_dir>/wandb/``; returns that run's folder."""
    require_wandb()
    import wandb

    root = Path(wandb_dir)
    # made here: wandb 0.31 makes it too, older versions put the run in the system's temp folder
    root.mkdir(parents=True, exist_ok=True)
    files = [path for path in paths if path.suffix == ".csv"]
    run = wandb.init(
        project=project, mode=mode, dir=str(root), job_type="report",
        config={"tables": [path.name for path in files]},
    )  # fmt: skip
    folder = Path(run.dir).parent  # run.dir: <run folder>/files
    try:
        tables = {
            f"{path.stem}/table{index}": wandb.Table(columns=columns, data=rows,
                                                     allow_mixed_types=True)
            for path in files
            for index, (columns, rows) in enumerate(csv_tables(path), start=1)
        }  # fmt: skip
        run.log(tables)  # one step: the report's tables belong together
    except BaseException:
        run.finish(exit_code=1)
        raise
    run.finish()
    return folder
