"""A test (or any evaluation) split given to drift-train as training data gets one warning line
on stderr, and the training goes on (issue 13 item 12): the user may mean it (a quick check),
but every score on that split is meaningless afterwards."""

from __future__ import annotations

from pathlib import Path

import pytest

from drift.config import load_config
from drift.data.cache import SceneCache

# ego_mlp, one batch per epoch: the whole training in a few seconds (no prior, no images)
QUICK = [
    "model.planner=ego_mlp",
    "train.stage2_epochs=1",
    "train.batch_size=8",
    "train.limit_train_batches=1",
]


def test_training_on_the_test_split_warns_once_and_trains(
    tiny_cache: SceneCache, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from drift.cli.train import main

    assert tiny_cache.split == "test"
    out = tmp_path / "run"
    argv = ["--profile", "smoke", "--scenes", str(tiny_cache.root), "--out", str(out)]
    code = main([*argv, "--no-progress", *[f"--set={o}" for o in QUICK]])
    assert code == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, err
    assert warnings[0].startswith(
        f"warning: {tiny_cache.root} is the test split; training on it makes every test score "
        "meaningless"
    )
    assert (out / "checkpoints" / "model.pt").is_file()  # it went on and trained


def test_only_evaluation_splits_warn(tiny_cache: SceneCache) -> None:
    """The evaluation splits are data.curation.splits (val, test, navtest by default)."""
    from drift.train.run import evaluation_split_warning

    cfg = load_config("smoke")
    assert evaluation_split_warning(tiny_cache.root, "train", cfg) is None
    for split in cfg.data.curation.splits:
        line = evaluation_split_warning(tiny_cache.root, split, cfg)
        assert line is not None and f"is the {split} split" in line and "\n" not in line
    own = load_config("smoke", ["data.curation.splits=[holdout]"])
    assert evaluation_split_warning(tiny_cache.root, "test", own) is None
    assert evaluation_split_warning(tiny_cache.root, "holdout", own) is not None
