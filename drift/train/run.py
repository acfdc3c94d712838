"""drift-train's library function: PCA, datasets, both stages with resume (paper §IV-B).

Layout written under the run directory (ARCHITECTURE.md):
  config.yaml, env.json, pca.npz, anchors.npz (a generator with fitted anchors only),
  metrics.csv, train_time.json,
  checkpoints/stage{1,2}/last.ckpt (Lightning, resumable), checkpoints/stage{n}/done,
  checkpoints/model.pt (final weights: what drift-predict loads).
  data.json (the train and val caches: a resume on other data is refused, drift/train/rundir.py),
  wandb/offline-run-*/ (train.wandb=true only: one wandb run per stage attempt, tracking.py).
A killed run rerun with the same command resumes from the last finished epoch of its stage; Ctrl-C
or SIGTERM stops it at the next batch with one line (:class:`TrainingInterrupted`).

Over 400 lines: the run's checks (all before the first write), its stages, their resume and the
interrupt handling are one sequence whose order matters (checks, then writes; a stop only at a
batch boundary), easier to audit in one file than spread over several.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm, convert_inf
from lightning.pytorch.loggers import CSVLogger
from omegaconf import DictConfig
from torch.utils.data import DataLoader

from drift.data.atomic import atomic_open
from drift.errors import DriftError
from drift.model.anchors import ANCHORS_FILE, load_or_fit_anchors, save_anchors
from drift.model.build import planner_class
from drift.model.checkpoint import MODEL_FILE
from drift.model.pca import TrajectoryPCA
from drift.train.data import SceneDataset, collate
from drift.train.module import (
    PlannerModule,
    encoder_frozen_in_stage1,
    proposal_loss,
    stage_weights,
)
from drift.train.rundir import (
    check_run_dir,
    cpu_model,
    data_record,
    merge_metrics,
    prepare_run_dir,
    write_stage_times,
)
from drift.train.tracking import require_wandb, wandb_logger

# Lightning notices that are expected here and would bury the progress bars of a grid: no val
# loader is given on purpose, a tiny epoch has fewer batches than the logging interval, workers
# are 0 by default (deterministic, low memory), and a torch-internal pytree deprecation
QUIET_WARNINGS = (
    r".*validation_step.* but have no `val_dataloader`.*",
    r".*smaller than the logging interval.*",
    r".*does not have many workers.*",
    r".*isinstance\(treespec, LeafSpec\).*",
)
for _pattern in QUIET_WARNINGS:
    warnings.filterwarnings("ignore", message=_pattern)


def stages(cfg: DictConfig) -> list[tuple[int, int]]:
    """(stage, epochs) to run. ego_mlp has one stage (its epochs are stage2_epochs); so has a
    planner without a proposal generator (``generator=none``): stage 1 trains the decoder on the
    drift loss alone, and there is neither (paper Table IV, "w/o Decoder")."""
    if not planner_class(cfg).proposes or not stage_weights(cfg, 1):
        return [(2, int(cfg.train.stage2_epochs))]
    return [(1, int(cfg.train.stage1_epochs)), (2, int(cfg.train.stage2_epochs))]


def training_budget(cfg: DictConfig) -> dict[str, int]:
    """Epochs per stage and of the encoder backbone (what a table row states, issue 12 F).

    The backbone trains in stage 2 and, unless ``train.stage1_encoder`` freezes it, in stage 1
    (drift/train/module.py). A pretrained encoder is one given local weights (``weights``)."""
    epochs = dict(stages(cfg))
    encoder = cfg.model.encoder
    pretrained = bool((encoder.args.get(encoder.name) or {}).get("weights"))
    has_encoder = bool(planner_class(cfg).inputs(cfg.model))  # an encoder reads a sensor input
    stage1 = epochs.get(1, 0)
    return {
        "stage1_epochs": stage1,
        "stage2_epochs": epochs.get(2, 0),
        "encoder_epochs": (
            epochs.get(2, 0) + (0 if encoder_frozen_in_stage1(cfg, pretrained) else stage1)
            if has_encoder
            else 0
        ),
    }


class EpochSampler(torch.utils.data.Sampler[int]):
    """A shuffled order that is a function of (seed, epoch) only: Lightning calls set_epoch
    before each epoch, so a run resumed at epoch e sees the order the uninterrupted run saw."""

    def __init__(self, size: int, seed: int) -> None:
        self.size, self.seed, self.epoch = size, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.size

    def __iter__(self):  # noqa: ANN204
        generator = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        return iter(torch.randperm(self.size, generator=generator).tolist())


class EpochSeed(L.Callback):
    """Re-seed every RNG before each training batch from (seed, stage, epoch, batch): the α
    draws, noise and dropout of a step are the same whether the run was resumed or ran through
    (seeding at epoch start is not enough: a resumed loader draws from the global RNG before
    its first batch, an uninterrupted one does not)."""

    def __init__(self, seed: int, stage: int) -> None:
        self.seed, self.stage = seed, stage

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: dict, batch_idx: int
    ) -> None:
        epoch = trainer.current_epoch
        value = ((self.seed * 10 + self.stage) * 10_000 + epoch) * 100_000 + batch_idx
        value += trainer.global_rank * 1_000_003  # DDP ranks draw different α and noise
        L.seed_everything(value % 2**32, verbose=False)


def load_or_fit_pca(root: Path, scenes_dir: Path) -> TrajectoryPCA:
    """The run's PCA (pca.npz) or a new fit on the train split's experts (paper §IV-A)."""
    path = root / "pca.npz"
    if path.exists():
        return TrajectoryPCA.load(path)
    from drift.data.cache import SceneCache
    from drift.model.pca import expert_positions

    return TrajectoryPCA.fit(expert_positions(SceneCache(scenes_dir)))


def _loader(dataset: SceneDataset, cfg: DictConfig, train: bool) -> DataLoader:
    workers = int(cfg.train.num_workers)
    shuffle = train and bool(cfg.train.shuffle)
    sampler = EpochSampler(len(dataset), int(cfg.seed)) if shuffle else None
    return DataLoader(
        dataset, batch_size=int(cfg.train.batch_size), sampler=sampler, collate_fn=collate,
        num_workers=workers, persistent_workers=workers > 0, drop_last=train,
    )  # fmt: skip


def steps_per_epoch(scenes: int, cfg: DictConfig) -> int:
    """Optimizer steps per epoch: scenes split over every process, whole batches only."""
    world = int(cfg.train.devices) * int(cfg.train.num_nodes)
    steps = scenes // world // int(cfg.train.batch_size)
    limit = float(cfg.train.limit_train_batches)
    return max(1, int(steps * limit) if limit <= 1.0 else min(steps, int(limit)))


def _log_versions(root: Path, stage: int) -> list[Path]:
    """The CSVLogger folders of a stage, first attempt first (a resumed run adds one)."""
    base = root / "logs"
    found = [p for p in base.glob(f"stage{stage}*") if p.is_dir()]
    return sorted(found, key=lambda p: (len(p.name), p.name))


def _logger(cfg: DictConfig, root: Path, stage: int) -> list:
    attempt = len(_log_versions(root, stage))  # a resumed stage logs beside, never over, the old
    version = f"stage{stage}" if attempt == 0 else f"stage{stage}-resume{attempt}"
    loggers: list = [CSVLogger(str(root), name="logs", version=version)]
    if cfg.train.wandb:  # <run dir>/wandb/, one wandb run per stage attempt (tracking.py)
        loggers.append(wandb_logger(cfg, root, version))
    return loggers


# ---- interrupts --------------------------------------------------------------------------------
class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a training; ``str()`` is the one line to print.

    A KeyboardInterrupt (what Ctrl-C raises), so what stops on Ctrl-C stops on this too;
    ``exit_code`` is 128 + the signal number, as a shell reports a process killed by it (130
    for Ctrl-C, 143 for SIGTERM). Without this, Lightning ends a SIGTERMed fit with a bare
    ``SystemExit`` (exit 0, nothing printed, no model) and a Ctrl-C with ``sys.exit(1)``.
    """

    def __init__(self, signum: int, where: str) -> None:
        self.signum = int(signum)
        self.exit_code = 128 + self.signum
        self.message = f"interrupted {where}; rerun the same command to resume"
        super().__init__(self.message)

    def __str__(self) -> str:
        return self.message


def _check_resumable(last: Path, label: str) -> None:
    """``last.ckpt`` must load as data (``weights_only``: tensors and plain types, no pickled
    code, docs/security.md) before Lightning resumes from it; else one line naming the fix."""
    try:
        # mmap: the pickle is checked without reading the tensors (a paper-size checkpoint with
        # optimizer state is GBs, and Lightning reads it again right after)
        torch.load(last, weights_only=True, map_location="cpu", mmap=True)
    except Exception as exc:  # UnpicklingError (code or unknown globals), a damaged zip, ...
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise DriftError(
            f"{last}: not a loadable checkpoint ({type(exc).__name__}: {reason}); "
            f"delete it to restart {label} from its first epoch"
        ) from None


class _Stop(BaseException):
    """A stop signal inside :func:`train` (not a KeyboardInterrupt: Lightning would turn that
    into ``sys.exit(1)``; any other exception it re-raises after its teardown)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class _StopRequest:
    """SIGINT / SIGTERM while :func:`train` runs. Outside a stage's fit they stop at once;
    during it the first is noted and the stage stops at the next batch (:class:`_StopAtBatch`),
    so a step or a checkpoint write is never cut in half; a second one stops at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self.in_fit = False

    def handler(self, signum: int, frame: object) -> None:
        if self.in_fit and self.signum is None:
            self.signum = signum
            return
        raise _Stop(signum)

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Python runs signal handlers in the main thread only: elsewhere nothing changes. An
        ignored signal stays ignored (a grid's worker ignores Ctrl-C: its parent stops it,
        drift/data/workers.py; ``nohup`` ignores SIGHUP alike)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {
            s: signal.signal(s, self.handler)
            for s in self.SIGNALS
            if signal.getsignal(s) is not signal.SIG_IGN
        }
        try:
            yield
        finally:  # None: a handler not installed from Python; the default then
            for signum, handler in previous.items():
                signal.signal(signum, signal.SIG_DFL if handler is None else handler)


class _StopAtBatch(L.Callback):
    """Raise a noted stop request before the next training batch. (Lightning's own SIGTERM
    handler, which calls ours too, stops at its next boundary: whichever comes first.)"""

    def __init__(self, request: _StopRequest) -> None:
        self.request = request

    def on_train_batch_start(self, *args: object) -> None:
        if self.request.signum is not None:
            raise _Stop(self.request.signum)


# ---- what a run prints -------------------------------------------------------------------------
def stage_banner(
    cfg: DictConfig, stage: int, position: int, count: int, epochs: int, frozen: bool
) -> str:
    """The line a stage starts with, from the real weights (a disabled loss is not named):
    "stage 2/2: trajectory + 0.1 proposal + 0.2 road, 4 epochs". "proposal" is the generator's own loss (the drift loss for
    `drift`, named when it is another)."""
    own = proposal_loss(cfg)
    terms = []
    for name, weight in stage_weights(cfg, stage).items():
        label = name
        if name == own:
            label = "proposal" if own == "drift" else f"proposal ({own})"
        terms.append(label if weight == 1.0 else f"{weight:g} {label}")
    text = f"stage {position}/{count}: {' + '.join(terms)}, {epochs} epoch{'s' * (epochs != 1)}"
    return text + (" (encoder frozen)" if frozen else "")


class StageProgressBar(TQDMProgressBar):
    """Lightning's bar as "stage 1/2 epoch 3/8" (not "Epoch 2" with v_num=age1), on stderr
    with the other bars: stdout holds the result line only."""

    def __init__(self, label: str, epochs: int) -> None:
        super().__init__(refresh_rate=10)
        self.label, self.epochs = label, epochs

    def _bar(self, desc: str, position: int, leave: bool) -> Tqdm:
        return Tqdm(desc=desc, position=position, disable=self.is_disabled, leave=leave,
                    dynamic_ncols=True, file=sys.stderr, smoothing=0,
                    bar_format=self.BAR_FORMAT)  # fmt: skip

    def init_train_tqdm(self) -> Tqdm:
        return self._bar(self.label, 2 * self.process_position, True)

    def init_validation_tqdm(self) -> Tqdm:
        return self._bar(f"{self.label} validation", 2 * self.process_position + 1, False)

    def on_train_epoch_start(self, trainer: L.Trainer, *args: object) -> None:
        # Lightning's own names the bar "Epoch 0" and draws it before a subclass could rename it
        bar = self.train_progress_bar
        epoch = min(trainer.current_epoch + 1, self.epochs)
        bar.set_description_str(f"{self.label} epoch {epoch}/{self.epochs}", refresh=False)
        bar.reset(total=convert_inf(self.total_train_batches))
        bar.initial = 0

    def on_exception(self, *args: object) -> None:
        """An interrupt closes the bars, so the line after them starts on its own line."""
        for bar in (self._train_progress_bar, self._val_progress_bar):
            if bar is not None:
                bar.close()

    def get_metrics(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict:
        items = super().get_metrics(trainer, pl_module)
        items.pop("v_num", None)  # the logger's version ("stage1" cut to "age1"): noise here
        return items


def _device(trainer: L.Trainer) -> str:
    device = trainer.strategy.root_device
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model()
    world = trainer.world_size
    return f"{device.type} ({name})" + (f" x {world} processes" if world > 1 else "")


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)


# ---- the run -----------------------------------------------------------------------------------
def evaluation_split_warning(scenes_dir: str | Path, split: str, cfg: DictConfig) -> str | None:
    """The one line for training data that is an evaluation split (``data.curation.splits``:
    val, test, navtest), or None. A planner that has seen the scenes it is scored on gets scores
    that say nothing about other scenes; it is easy to do by mistake (``--scenes data/synth/test``)
    and nothing later would show it."""
    if split not in set(cfg.data.curation.splits):
        return None
    return (
        f"warning: {scenes_dir} is the {split} split; training on it makes every {split} score "
        f"meaningless (the planner has seen those scenes); train on a training split, e.g. "
        f"drift-data build --split train"
    )


def train(
    cfg: DictConfig,
    out: str | Path,
    scenes_dir: str | Path,
    val_dir: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Train both stages into the run directory ``out``; returns the final weights' path.

    Every check (config and data of an existing run, scenes against the batch size, the
    components) comes before the first write; the scene caches are only read (their prior and
    road files go to the derived-data cache, drift/data/derived.py). Ctrl-C or SIGTERM raises
    :class:`TrainingInterrupted`; the same call then resumes from the last saved epoch.
    """
    request = _StopRequest()
    state = {"where": f"before stage 1/{len(stages(cfg))} (preparing the data)"}
    try:
        with request.installed():
            return _train(cfg, Path(out), Path(scenes_dir), val_dir, progress, request, state)
    except _Stop as stop:
        raise TrainingInterrupted(stop.signum, state["where"]) from None
    except KeyboardInterrupt as exc:  # a Ctrl-C raised by a handler other than ours
        if isinstance(exc, TrainingInterrupted):
            raise
        signum = int(getattr(exc, "signum", signal.SIGINT))
        raise TrainingInterrupted(signum, state["where"]) from None


def batch_inputs(cfg: DictConfig, needs: set[str]) -> dict:
    """The planner's sensor inputs (its ``inputs``) plus the targets the ``needs`` losses read
    as batch inputs (a loss class with ``target_input`` and ``target_spec``: bev_semantic's BEV
    raster). The planner's encoder still reads only its own input; a target shared with it (the
    ``bev`` encoder's raster) must have the encoder's spec: a cache holds one raster file."""
    from omegaconf import OmegaConf

    from drift.data.bev import BevSpec
    from drift.registry import LOSSES

    inputs = dict(planner_class(cfg).inputs(cfg.model))
    for name in sorted(needs):
        loss = LOSSES.get(name)
        key, spec_of = getattr(loss, "target_input", None), getattr(loss, "target_spec", None)
        if key is None or spec_of is None:
            continue
        spec = spec_of(OmegaConf.to_container(cfg.losses[name], resolve=True))
        if key in inputs and (inputs[key] or BevSpec()) != spec:
            raise DriftError(
                f"losses.{name}: its {key} target {spec} differs from the planner's {key} input "
                f"{inputs[key] or BevSpec()} (one raster per cache); give losses.{name} the "
                "encoder's height, width, ahead_m, behind_m and lateral_m"
            )
        inputs[key] = spec
    return inputs


def _datasets(
    cfg: DictConfig, pca: TrajectoryPCA, scenes_dir: Path, val_dir: str | Path | None,
    progress: bool,
) -> tuple[SceneDataset, SceneDataset | None]:  # fmt: skip
    """The train and val datasets with what the stages' losses need (the drift loss's prior
    sets, the road loss's raster) and the sensor inputs the planner reads (camera frames or BEV
    rasters: its ``inputs``); they write only to the derived-data cache (prior, road, BEV),
    never to the caches."""
    needs = {name for stage, _ in stages(cfg) for name in stage_weights(cfg, stage)}
    proposes, inputs = planner_class(cfg).proposes, batch_inputs(cfg, needs)
    train_set = SceneDataset(
        scenes_dir, pca, with_prior="drift" in needs and proposes,
        with_road="road" in needs, progress=progress, inputs=inputs,
    )  # fmt: skip
    val_set = None
    if val_dir is not None:
        val_set = SceneDataset(
            val_dir, pca, with_prior="drift" in needs and proposes,
            with_road="road" in needs, prior_pool=scenes_dir, progress=progress,
            inputs=inputs,
        )  # fmt: skip
    return train_set, val_set


def _trainer(
    cfg: DictConfig, root: Path, stage: int, epochs: int, label: str, request: _StopRequest,
    progress: bool,
) -> L.Trainer:  # fmt: skip
    """The Lightning Trainer of one stage: checkpoints of every epoch in its stage folder,
    per-batch re-seeding, the stop request, the stage's progress bar."""
    checkpoint = ModelCheckpoint(
        # top_k 1 without a monitor keeps the newest epoch; Lightning writes last.ckpt only
        # when it saved a checkpoint in that step, so top_k 0 would never save one
        dirpath=root / "checkpoints" / f"stage{stage}", filename="epoch{epoch:03d}",
        save_last=True, save_top_k=1, every_n_epochs=1, auto_insert_metric_name=False,
    )  # fmt: skip
    return L.Trainer(
        max_epochs=epochs, accelerator=cfg.train.accelerator, devices=int(cfg.train.devices),
        num_nodes=int(cfg.train.num_nodes), strategy=cfg.train.strategy,
        precision=cfg.train.precision, deterministic=bool(cfg.train.deterministic),
        gradient_clip_val=float(cfg.train.grad_clip), logger=_logger(cfg, root, stage),
        callbacks=[checkpoint, EpochSeed(int(cfg.seed), stage), _StopAtBatch(request),
                   *([StageProgressBar(label, epochs)] if progress else [])],
        enable_progress_bar=progress, log_every_n_steps=int(cfg.train.log_every_n_steps),
        limit_train_batches=cfg.train.limit_train_batches, enable_model_summary=False,
        num_sanity_val_steps=0,
    )  # fmt: skip


def _train(
    cfg: DictConfig,
    root: Path,
    scenes_dir: Path,
    val_dir: str | Path | None,
    progress: bool,
    request: _StopRequest,
    state: dict,
) -> Path:
    # Lightning's INFO lines ("GPU available: False, used: False", TPU, HPU, the litlogger
    # tip, "`Trainer.fit` stopped") repeat for every stage; the banners below say what matters
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    from drift.data.cache import SceneCache

    data = data_record(scenes_dir, val_dir)
    check_run_dir(root, cfg, data)  # another config or other data here: refused, nothing written
    scenes = len(SceneCache(scenes_dir))
    if scenes < int(cfg.train.batch_size):
        raise DriftError(
            f"{scenes_dir}: {scenes} scenes, fewer than train.batch_size="
            f"{cfg.train.batch_size}; lower it or build more scenes"
        )
    warning = evaluation_split_warning(scenes_dir, data["train"]["split"], cfg)
    if warning:  # a warning, not a refusal: a quick check on test data may be meant
        print(warning, file=sys.stderr)
    pca = load_or_fit_pca(root, scenes_dir)
    anchors = load_or_fit_anchors(root, scenes_dir, cfg)
    # build every part once before anything is written: a bad component argument or a missing
    # weights folder fails here with its one line and leaves no half-made run directory
    first = PlannerModule(cfg, pca, stages(cfg)[0][0], anchors)
    frozen = first.proposes and encoder_frozen_in_stage1(cfg, first.model.encoder_pretrained)
    del first
    require_wandb(cfg)  # train.wandb=true without the extra: one line, nothing written
    train_set, val_set = _datasets(cfg, pca, scenes_dir, val_dir, progress)
    prepare_run_dir(root, cfg, data)
    if not (root / "pca.npz").exists():
        pca.save(root / "pca.npz")
    if anchors is not None and not (root / ANCHORS_FILE).exists():
        save_anchors(root / ANCHORS_FILE, anchors)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    model_path = root / MODEL_FILE
    previous_state = None
    announced = False
    plan = stages(cfg)
    for position, (stage, epochs) in enumerate(plan, start=1):
        label = f"stage {position}/{len(plan)}"
        stage_dir = root / "checkpoints" / f"stage{stage}"
        done = stage_dir / "done"
        if done.exists():
            _say(progress, f"{label}: done ({done.relative_to(root)})")
            previous_state = torch.load(stage_dir / "weights.pt", weights_only=True)
            continue
        module = PlannerModule(cfg, pca, stage, anchors)
        module.total_steps = steps_per_epoch(len(train_set), cfg) * epochs
        if previous_state is not None:
            module.model.load_state_dict(previous_state)  # stage 2 starts from stage 1
        L.seed_everything(int(cfg.seed) + stage, workers=True, verbose=False)
        trainer = _trainer(cfg, root, stage, epochs, label, request, progress)
        last = stage_dir / "last.ckpt"
        if not announced:  # once per run, before the first stage that trains
            announced = True
            val_text = f", {len(val_set)} val scenes" if val_set is not None else ""
            _say(progress, f"training {root} on {_device(trainer)}: {len(train_set)} train "
                           f"scenes ({scenes_dir}){val_text}")  # fmt: skip
        if last.exists():
            _check_resumable(last, label)
        resume = ", resuming from its last saved epoch" if last.exists() else ""
        _say(progress, stage_banner(cfg, stage, position, len(plan), epochs,
                                    frozen and stage == 1) + resume)  # fmt: skip
        state["where"] = f"at stage {position}/{len(plan)} epoch 1/{epochs}"
        start = time.perf_counter()
        request.in_fit = True
        try:
            trainer.fit(
                module, _loader(train_set, cfg, True),
                _loader(val_set, cfg, False) if val_set is not None else None,
                ckpt_path=str(last) if last.exists() else None,
                weights_only=True,  # a checkpoint is data: no pickled code (docs/security.md)
            )  # fmt: skip
        except (SystemExit, _Stop) as exc:
            # SIGTERMException (a SystemExit) after Lightning's own SIGTERM handler, its
            # sys.exit(1) after a KeyboardInterrupt, or our stop at a batch: all interrupts
            if isinstance(exc, SystemExit) and not trainer.interrupted:
                raise
            if (type(exc) is SystemExit and request.signum is None
                    and not trainer.received_sigterm
                    and not isinstance(exc.__context__, KeyboardInterrupt)):  # fmt: skip
                # another handler's exit, not a stop (Lightning turns a Ctrl-C into exit(1)
                # while handling it): submitit's requeue at a SLURM time limit or preemption
                # exits with its own code, which must reach submitit
                raise
            signum = getattr(exc, "signum", None) or request.signum
            if signum is None:
                signum = signal.SIGTERM if trainer.received_sigterm else signal.SIGINT
            epoch = min(trainer.current_epoch + 1, epochs)
            saved = "finished epochs are saved" if last.exists() else "no epoch had finished"
            state["where"] = f"at stage {position}/{len(plan)} epoch {epoch}/{epochs} ({saved})"
            raise _Stop(signum) from None
        finally:
            request.in_fit = False
        if trainer.global_rank != 0:
            continue
        write_stage_times(root, {f"stage{stage}_s": time.perf_counter() - start})
        previous_state = {k: v.detach().cpu() for k, v in module.model.state_dict().items()}
        with atomic_open(stage_dir / "weights.pt") as handle:
            torch.save(previous_state, handle)
        done.write_text("ok\n")
        state["where"] = f"after stage {position}/{len(plan)} (it is saved)"
        if request.signum is not None:  # came as the stage finished: stop before the next
            raise _Stop(request.signum)
    if previous_state is not None:
        model_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(model_path) as handle:
            torch.save(previous_state, handle)
    merge_metrics(
        root, [(s, v / "metrics.csv") for s, _ in stages(cfg) for v in _log_versions(root, s)]
    )
    return model_path
