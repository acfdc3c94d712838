"""A resume never unpickles code: a tampered ``last.ckpt`` is one line, exit 2 (issue 13 item 1)."""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path

from drift.data.cache import SceneCache
from tests.conftest import in_process

TINY = ["train.batch_size=8", "train.log_every_n_steps=1", "train.limit_train_batches=1"]


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.system, (f"touch {self.marker}",))


def test_a_tampered_resume_checkpoint_is_refused_unrun(
    drt_cache: SceneCache, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    command = [
        sys.executable, "-m", "drift.cli.train", "--profile", "smoke", "--scenes",
        str(drt_cache.root), "--out", str(out), "--no-progress",
        *[f"--set={o}" for o in [*TINY, "train.stage1_epochs=1", "train.stage2_epochs=1"]],
    ]  # fmt: skip
    first = in_process(*command[2:])  # drift-train's main in this process (tests/conftest.py)
    assert first.returncode == 0, first.stderr[-2000:]
    stage2 = out / "checkpoints" / "stage2"
    (stage2 / "done").unlink()  # as if stage 2 had been killed after a saved epoch
    marker = tmp_path / "ran"
    (stage2 / "last.ckpt").write_bytes(pickle.dumps(_RunsCode(marker)))
    resumed = in_process(*command[2:])
    assert resumed.returncode == 2, resumed.stderr[-2000:]
    lines = resumed.stderr.strip().splitlines()
    assert "last.ckpt: not a loadable checkpoint" in lines[-1] and "delete it" in lines[-1]
    assert "Traceback" not in resumed.stderr
    assert not marker.exists()
