"""Optuna studies of a sweep: storage (journal file or RDB URL), the stored space, sampler and
pruner, creation and loading."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from drift.errors import ConfigError, DriftError
from drift.experiments.sweep.corners import samples
from drift.experiments.sweep.space import Space, check_study_name, load_space, parse_space

DEFAULT_STORAGE = "journal:runs/sweeps/optuna.journal"
SWEEP_ATTR = "drift_sweep"  # study user attribute holding the space, profile, seed, overrides
JOINED_ATTR = "drift_workers_joined"  # study user attribute: workers that joined so far
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
MAX_RETRY = 3  # a killed trial's parameters are re-queued at most this often
HEARTBEAT_INTERVAL_S = 60  # RDB storage: Optuna's heartbeat (RDBStorage docs' example values)
HEARTBEAT_GRACE_S = 120  # a RUNNING trial whose last beat is older than this is marked FAIL
# whole seconds replacing the two above, for tests (and impatient sweeps): a worker killed in a
# trial is noticed after the grace period, which is 2 minutes by default
HEARTBEAT_ENV = "DRIFT_SWEEP_HEARTBEAT_S"
GRACE_ENV = "DRIFT_SWEEP_GRACE_S"
logger = optuna.logging.get_logger("optuna.drift.sweep")


# ---- the study's settings and configs -----------------------------------------------------------
@dataclass(frozen=True)
class Sweep:
    """What a study stores about itself: the space and the config it sweeps."""

    space: Space
    profile: str
    seed: int
    overrides: tuple[str, ...]  # create's --set, under the space's base

    def base_overrides(self) -> list[str]:
        return [*self.overrides, *self.space.base]

    def train_config(self, params: dict[str, Any] | None = None) -> Any:
        """The training config of a trial (inference kind: the base model's, for every trial)."""
        from drift.config import load_config

        extra = (
            self.space.render(params)
            if params is not None and self.space.kind == "training"
            else []
        )
        return load_config(self.profile, [*self.base_overrides(), *extra])

    def predict_overrides(self, params: dict[str, Any]) -> list[str]:
        return self.space.render(params) if self.space.kind == "inference" else []

    def check(self) -> None:
        """Every corner and enqueued trial resolves to a valid config (one-line errors)."""
        from drift.config import apply_overrides, validate
        from drift.model.planner import inference_alpha

        base = self.train_config()
        for sample in samples(self.space):
            rendered = self.space.render(sample)
            where = f"{self.space.source} with {sample}"
            try:
                if self.space.kind == "training":
                    cfg = self.train_config(sample)
                else:
                    cfg = apply_overrides(base, rendered)
                    validate(cfg)
                inference_alpha(
                    1, list(cfg.model.inference.alphas), list(cfg.model.inference.counts)
                )
            except ConfigError as exc:
                raise ConfigError(f"{where}: {exc}") from None

    def to_attr(self) -> dict[str, Any]:
        return {
            "space": self.space.to_dict(), "source": self.space.source, "profile": self.profile,
            "seed": self.seed, "overrides": list(self.overrides), "version": 1,
        }  # fmt: skip

    @classmethod
    def from_attr(cls, attr: dict[str, Any]) -> Sweep:
        space = parse_space(attr["space"], attr.get("source", "space"))
        return cls(space, attr["profile"], int(attr["seed"]), tuple(attr["overrides"]))


def pruner_for(space: Space) -> optuna.pruners.BasePruner:
    """Inference spaces: WilcoxonPruner on per-scene scores; training spaces: no pruning."""
    if space.kind == "inference":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.pruners.WilcoxonPruner(
                p_threshold=float(space.pruning["p_threshold"]),
                n_startup_steps=int(space.pruning["n_startup_steps"]),
            )
    return optuna.pruners.NopPruner()


def sampler_for(sweep: Sweep, offset: int = 0) -> optuna.samplers.BaseSampler:
    """Seeded TPE; ``offset`` (the how-many-th worker joining the study) keeps two workers'
    random draws apart while a study run by one worker stays reproducible."""
    return optuna.samplers.TPESampler(
        seed=sweep.seed + offset, n_startup_trials=int(sweep.space.sampler["n_startup_trials"])
    )


# ---- storage -------------------------------------------------------------------------------------
RDB_SCHEMES = ("postgresql", "sqlite", "mysql")


def journal_path(storage: str) -> Path | None:
    """The journal file of a storage spec, or None for an RDB URL."""
    if storage.startswith("journal:"):
        return Path(storage[len("journal:") :])
    if "://" in storage:
        return None
    return Path(storage)


def _env_seconds(name: str, default: int) -> int:
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < 1:
        raise DriftError(f"{name}={raw!r}: need a whole number of seconds, at least 1")
    return value


def heartbeat_settings() -> tuple[int, int]:
    """(interval, grace) of the RDB heartbeat in seconds: 60 / 120, or the environment's
    DRIFT_SWEEP_HEARTBEAT_S / DRIFT_SWEEP_GRACE_S. Every worker of a study should use the same:
    the grace is what *another* worker waits before it fails a trial that stopped beating."""
    interval = _env_seconds(HEARTBEAT_ENV, HEARTBEAT_INTERVAL_S)
    grace = _env_seconds(GRACE_ENV, HEARTBEAT_GRACE_S)
    if grace <= interval:
        raise DriftError(
            f"heartbeat grace {grace} s must exceed its interval {interval} s "
            f"({GRACE_ENV}, {HEARTBEAT_ENV}): a live trial would be failed between two beats"
        )
    return interval, grace


def open_storage(storage: str, create: bool = True) -> optuna.storages.BaseStorage:
    """``journal:PATH`` / a path → JournalStorage; ``postgresql://`` / ``sqlite:///`` → RDBStorage
    (with Optuna's heartbeat, :func:`heartbeat_settings`). ``create=False`` refuses a journal
    file that does not exist."""
    path = journal_path(storage)
    if path is not None:
        if storage.strip() in ("", "journal:"):
            raise DriftError(
                "storage 'journal:' needs a file path, e.g. journal:runs/sweeps/optuna.journal"
            )
        if not create and not path.is_file():
            raise DriftError(
                f"storage {storage!r}: no journal file {path}; create the study first "
                "(drift-sweep create --storage ...)"
            )
        path.parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    scheme = storage.split("://", 1)[0].split("+", 1)[0]
    if scheme not in RDB_SCHEMES:
        raise DriftError(
            f"storage {storage!r}: unsupported scheme {scheme!r}; use journal:PATH, "
            "postgresql://… or sqlite:///…"
        )
    interval, grace = heartbeat_settings()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            return optuna.storages.RDBStorage(
                storage, heartbeat_interval=interval, grace_period=grace,
                heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                    max_retry=MAX_RETRY
                ),
            )  # fmt: skip
        except ImportError as exc:
            raise DriftError(
                f"storage {scheme}: database driver missing ({exc.name or exc}); "
                "e.g. pip install psycopg2-binary for postgresql"
            ) from None
        except Exception as exc:  # sqlalchemy's connection and URL errors
            line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DriftError(f"storage {storage!r}: cannot open ({line})") from None


def load_sweep(storage: str, study_name: str) -> tuple[optuna.Study, Sweep]:
    """Join a study made by :func:`create_study` (sampler and pruner from its stored space)."""
    check_study_name(study_name)
    backend = open_storage(storage, create=False)
    try:
        study = optuna.load_study(study_name=study_name, storage=backend)
    except KeyError:
        names = sorted(s.study_name for s in optuna.get_all_study_summaries(backend))
        known = f"; studies there: {', '.join(names)}" if names else "; it holds no study"
        raise DriftError(
            f"no study {study_name!r} in {storage}{known} (drift-sweep create makes one)"
        ) from None
    attr = study.user_attrs.get(SWEEP_ATTR)
    if attr is None:
        raise DriftError(
            f"study {study_name!r} in {storage} was not made by drift-sweep create (no {SWEEP_ATTR!r})"
        )
    sweep = Sweep.from_attr(attr)
    study.sampler = sampler_for(sweep)
    study.pruner = pruner_for(sweep.space)
    return study, sweep


def create_study(
    space_path: str | Path,
    storage: str = DEFAULT_STORAGE,
    study_name: str | None = None,
    profile: str = "cpu",
    seed: int = 0,
    overrides: list[str] | None = None,
) -> optuna.Study:
    """Create the study once; workers then need only the storage and the name.

    The space is validated first (every param mapped, every corner and enqueued trial a valid
    config); nothing is written on a mistake.
    """
    space = load_space(space_path)
    sweep = Sweep(space, profile, int(seed), tuple(overrides or []))
    sweep.check()
    name = check_study_name(study_name or space.name)
    backend = open_storage(storage)
    try:
        study = optuna.create_study(
            storage=backend, study_name=name, direction="maximize",
            sampler=sampler_for(sweep), pruner=pruner_for(space),
        )  # fmt: skip
    except optuna.exceptions.DuplicatedStudyError:
        raise DriftError(
            f"study {name!r} already exists in {storage}; join it with drift-sweep run --study "
            f"{name}, or pass another --study name"
        ) from None
    study.set_user_attr(SWEEP_ATTR, sweep.to_attr())
    for params in space.enqueue:
        study.enqueue_trial(params, skip_if_exists=True)
    return study


# ---- workers -------------------------------------------------------------------------------------
def study_dir(runs: str | Path, study_name: str) -> Path:
    return Path(runs) / "sweeps" / study_name


def trial_counts(study: optuna.Study) -> dict[str, int]:
    counts = {s.name.lower(): 0 for s in TrialState}
    for trial in study.get_trials(deepcopy=False):
        counts[trial.state.name.lower()] += 1
    return counts
