"""wandb tracking of a training run (``train.wandb=true``; the ``wandb`` extra).

Where it goes: ``<run dir>/wandb/offline-run-<time>-<id>/`` (``dir`` of wandb.init is the run
directory; never the current folder or ~/). ``train.wandb_mode=offline`` (the default) keeps it
on the machine: its ``run-<id>.wandb`` file holds the config and every logged metric, and
``wandb sync <that folder>`` uploads it later. One wandb run per stage and attempt, named
``<run dir name>-<CSVLogger version>`` (``stage1``, ``stage2``, ``stage2-resume1``) and grouped
by the run directory's name; its config is the resolved config (config.yaml); its metrics are
the ones metrics.csv holds (the same Lightning ``self.log`` calls). wandb itself keeps debug
logs and artifact staging in ~/.cache/wandb and ~/.local/share/wandb unless WANDB_CACHE_DIR /
WANDB_DATA_DIR point elsewhere (wandb's own settings; tests/test_wandb.py sets them).

wandb is imported only when ``train.wandb`` is set (about a second of import and a service
process start per run).
"""

from __future__ import annotations

from pathlib import Path

from lightning.pytorch.loggers import WandbLogger
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from drift.errors import DriftError


def require_wandb(cfg: DictConfig) -> None:
    """With ``train.wandb=true``, wandb must import: checked before the run directory is
    written (Lightning's own check would come at the first stage, after the writes)."""
    if not cfg.train.wandb:
        return
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise DriftError("train.wandb=true needs wandb: pip install -e '.[wandb]'") from None


class StageWandbLogger(WandbLogger):
    """Lightning's WandbLogger whose wandb run ends with its stage's fit.

    Lightning never finishes the run it starts, and a WandbLogger made while a run is open
    reuses that run: without this, stage 2 logged into stage 1's run (its name and config
    lost), and a process that trains again (tests, in-process grid cells) logged into the last
    run of the one before.
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        # Lightning 2.6 always passes anonymous (None by default), which wandb >= 0.19 warns
        # about on every run ("The anonymous setting has no effect")
        init = getattr(self, "_wandb_init", {})
        if init.get("anonymous") is None:
            init.pop("anonymous", None)

    @rank_zero_only
    def finalize(self, status: str) -> None:
        super().finalize(status)
        # _experiment: the run this logger opened (None if the fit never started one; reading
        # .experiment instead would open a new run just to close it)
        if self._experiment is not None:
            self._experiment.finish(exit_code=0 if status == "success" else 1)
            self._experiment = None


def wandb_logger(cfg: DictConfig, root: Path, version: str) -> StageWandbLogger:
    """The wandb logger of one stage attempt (``version``: its CSVLogger folder's name)."""
    require_wandb(cfg)
    return StageWandbLogger(
        project=cfg.train.wandb_project,
        save_dir=str(root),  # → <run dir>/wandb/
        mode=cfg.train.wandb_mode,
        name=f"{root.name}-{version}",
        group=root.name,
        config=OmegaConf.to_container(cfg, resolve=True),
    )
