"""Optuna sweeps over ``sweeps/*.yaml`` search spaces (drift-sweep).

A study is created once (:func:`create_study`: the space, profile, seed and overrides are stored
as the study's user attributes), then any number of workers join it (:func:`run_worker`) until
the study holds N finished trials. The objective is the mean per-scene score on the **val**
split, never test; :func:`best_on_test` re-scores the best trial on test for the report.

Space file (YAML)::

    name: alpha_mix
    kind: inference        # inference: one base model, overrides at predict time
                           # training: every trial trains (shared runs keyed by config hash)
    metric: pdms           # pdms or epdms, maximized on val
    base: []               # training overrides of the base model / of every trial
    params:                # float / int (low, high, log, step) or categorical (choices)
      alpha_low: {type: float, low: 0.3, high: 0.7}
      count_low: {type: categorical, choices: [8, 16, 24, 32, 40]}
    derived:               # arithmetic on params and numbers only (+ - * / //), no code
      count_high: "48 - count_low"
    overrides:             # config overrides; ${name} is a param or a derived value
      - "model.inference.counts=[${count_low},${count_high}]"
    enqueue:               # optional: trials run first (e.g. the paper's default)
      - {alpha_low: 0.5, count_low: 32}
    pruning: {p_threshold: 0.1, n_startup_steps: 50, chunk: 100}   # inference kind only

Storage: a journal file (``journal:PATH`` or a plain path; one host or NFS) or an RDB URL
(``postgresql://…``, ``sqlite:///…``; many hosts, with Optuna's heartbeat). A killed worker's
trial does not stay RUNNING: on RDB the heartbeat fails it; on a journal each trial holds a file
lock beside the journal (the OS drops it when the process dies), and the next worker to ask for a
trial marks a RUNNING trial whose lock is free as FAIL. Either way Optuna's
``RetryHeartbeatStaleTrialCallback`` re-queues its parameters.
"""

from __future__ import annotations

import ast
import json
import operator
import os
import re
import socket
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import yaml
from filelock import FileLock, Timeout
from optuna.trial import TrialState

from drift.errors import ConfigError, DriftError
from drift.experiments.runs import Splits

DEFAULT_STORAGE = "journal:runs/sweeps/optuna.journal"
SWEEP_ATTR = "drift_sweep"  # study user attribute holding the space, profile, seed, overrides
JOINED_ATTR = "drift_workers_joined"  # study user attribute: workers that joined so far
WORKER_ATTR = "worker"  # trial user attribute: {"host", "pid", "trial"} of the running worker
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
MAX_RETRY = 3  # a killed trial's parameters are re-queued at most this often
UNCLAIMED_GRACE_S = 120.0  # a RUNNING trial no worker has claimed is dead after this long
HEARTBEAT_INTERVAL_S = 60  # RDB storage: Optuna's heartbeat (RDBStorage)
HEARTBEAT_GRACE_S = 120
KINDS = ("inference", "training")
METRICS = ("pdms", "epdms")
INFERENCE_KEYS = ("model.inference.", "model.aggregator.name")  # what predict-time overrides touch
SPACE_KEYS = (
    "name", "description", "kind", "metric", "base", "params", "derived", "overrides",
    "enqueue", "pruning", "sampler",
)  # fmt: skip
PRUNING_DEFAULTS = {"p_threshold": 0.1, "n_startup_steps": 50, "chunk": 100}
SAMPLER_DEFAULTS = {"n_startup_trials": 10}
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_PLACEHOLDER = re.compile(r"\$\{([^}]*)\}")
_logger = optuna.logging.get_logger("optuna.drift.sweep")


# ---- the search space -------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    name: str
    type: str  # float, int or categorical
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: optuna.Trial) -> Any:
        if self.type == "float":
            return trial.suggest_float(self.name, self.low, self.high, log=self.log, step=self.step)
        if self.type == "int":
            return trial.suggest_int(
                self.name, self.low, self.high, log=self.log, step=int(self.step or 1)
            )
        return trial.suggest_categorical(self.name, list(self.choices))

    def corners(self) -> tuple[Any, Any]:
        """Two extreme values, to check the overrides at create time."""
        if self.type == "categorical":
            return self.choices[0], self.choices[-1]
        return self.low, self.high

    def check(self, value: Any, where: str) -> None:
        if self.type == "categorical":
            if value not in self.choices:
                raise ConfigError(
                    f"{where}: {self.name}={value!r} is not one of {list(self.choices)}"
                )
            return
        if not _is_number(value) or (self.type == "int" and not isinstance(value, int)):
            raise ConfigError(f"{where}: {self.name}={value!r} is not a {self.type}")
        if not self.low <= value <= self.high:
            raise ConfigError(
                f"{where}: {self.name}={value!r} is outside [{self.low}, {self.high}]"
            )


@dataclass(frozen=True)
class Space:
    """A validated search space: sampled params → derived values → config overrides."""

    name: str
    kind: str
    metric: str
    params: dict[str, Param]
    overrides: tuple[str, ...]
    base: tuple[str, ...] = ()
    derived: dict[str, str] = field(default_factory=dict)
    enqueue: tuple[dict[str, Any], ...] = ()
    pruning: dict[str, Any] = field(default_factory=dict)
    sampler: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    source: str = "space"

    def suggest(self, trial: optuna.Trial) -> dict[str, Any]:
        return {name: p.suggest(trial) for name, p in self.params.items()}

    def values(self, params: dict[str, Any]) -> dict[str, Any]:
        """Params plus derived values."""
        values = dict(params)
        for name, expression in self.derived.items():
            values[name] = _arithmetic(expression, values, f"{self.source}: derived.{name}")
        return values

    def render(self, params: dict[str, Any]) -> list[str]:
        """The config overrides of one trial."""
        values = self.values(params)
        return [
            _PLACEHOLDER.sub(lambda m: _format(values[m.group(1)]), item) for item in self.overrides
        ]

    def to_dict(self) -> dict[str, Any]:
        params = {}
        for name, p in self.params.items():
            if p.type == "categorical":
                params[name] = {"type": p.type, "choices": list(p.choices)}
            else:
                params[name] = {"type": p.type, "low": p.low, "high": p.high, "log": p.log}
                if p.step is not None:
                    params[name]["step"] = p.step
        return {
            "name": self.name, "description": self.description, "kind": self.kind,
            "metric": self.metric, "base": list(self.base), "params": params,
            "derived": dict(self.derived), "overrides": list(self.overrides),
            "enqueue": [dict(e) for e in self.enqueue], "pruning": dict(self.pruning),
            "sampler": dict(self.sampler),
        }  # fmt: skip


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _format(value: Any) -> str:
    if isinstance(value, float):
        return repr(float(value))
    return str(value)


_OPERATORS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.FloorDiv: operator.floordiv,
}


def _arithmetic(expression: str, names: dict[str, Any], where: str) -> float | int:
    """Evaluate ``+ - * / //`` on numbers and names; anything else is refused (no eval)."""

    def value(node: ast.AST) -> float | int:
        if isinstance(node, ast.Constant) and _is_number(node.value):
            return node.value
        if isinstance(node, ast.Name):
            if node.id not in names:
                raise ConfigError(
                    f"{where}: unknown name {node.id!r} in {expression!r}; "
                    f"known: {', '.join(names) or 'none'}"
                )
            if not _is_number(names[node.id]):
                raise ConfigError(f"{where}: {node.id}={names[node.id]!r} is not a number")
            return names[node.id]
        if isinstance(node, ast.BinOp) and type(node.op) in _OPERATORS:
            try:
                return _OPERATORS[type(node.op)](value(node.left), value(node.right))
            except ZeroDivisionError:
                raise ConfigError(f"{where}: division by zero in {expression!r}") from None
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            return -value(node.operand)
        raise ConfigError(
            f"{where}: {expression!r}: only numbers, names and + - * / // are allowed"
        )

    try:
        tree = ast.parse(str(expression), mode="eval")
    except SyntaxError:
        raise ConfigError(f"{where}: {expression!r} is not an arithmetic expression") from None
    return value(tree.body)


def _parse_param(name: str, spec: Any, where: str) -> Param:
    if not _NAME.match(str(name)):
        raise ConfigError(f"{where}: param name {name!r} must be an identifier")
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: params.{name} must be a mapping with a 'type'")
    kind = spec.get("type")
    if kind == "categorical":
        allowed = {"type", "choices"}
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise ConfigError(
                f"{where}: params.{name}: categorical needs a non-empty 'choices' list"
            )
        if not all(isinstance(c, (int, float, str, bool)) for c in choices):
            raise ConfigError(f"{where}: params.{name}: choices must be numbers or strings")
        if len(set(map(repr, choices))) != len(choices):
            raise ConfigError(f"{where}: params.{name}: duplicate choices {choices}")
        param = Param(name, kind, choices=tuple(choices))
    elif kind in ("float", "int"):
        allowed = {"type", "low", "high", "log", "step"}
        low, high, log, step = (
            spec.get("low"),
            spec.get("high"),
            spec.get("log", False),
            spec.get("step"),
        )
        numbers = (low, high) + (() if step is None else (step,))
        if kind == "int" and not all(
            isinstance(v, int) and not isinstance(v, bool) for v in numbers
        ):
            raise ConfigError(
                f"{where}: params.{name}: int needs integer 'low', 'high' (and 'step')"
            )
        # an int is finite however large (np.isfinite raised on ints beyond int64)
        if not all(_is_number(v) and (isinstance(v, int) or np.isfinite(v)) for v in numbers):
            raise ConfigError(
                f"{where}: params.{name}: {kind} needs finite numbers 'low' and 'high'"
            )
        if not low < high:
            raise ConfigError(f"{where}: params.{name}: need low < high, got [{low}, {high}]")
        if not isinstance(log, bool):
            raise ConfigError(f"{where}: params.{name}: 'log' must be true or false")
        if log and (low <= 0 or step is not None):
            raise ConfigError(f"{where}: params.{name}: log needs low > 0 and no step")
        if step is not None and step <= 0:
            raise ConfigError(f"{where}: params.{name}: step must be positive")
        if kind == "float":
            low, high = float(low), float(high)
        param = Param(name, kind, low, high, log, step)
    else:
        raise ConfigError(
            f"{where}: params.{name}: type {kind!r}; valid types: categorical, float, int"
        )
    extra = sorted(set(spec) - allowed)
    if extra:
        raise ConfigError(
            f"{where}: params.{name}: unknown key {extra[0]!r} for type {kind}; valid: {', '.join(sorted(allowed))}"
        )
    return param


def _string_list(data: dict, key: str, where: str) -> tuple[str, ...]:
    items = data.get(key) or []
    if not isinstance(items, list) or not all(isinstance(i, str) for i in items):
        raise ConfigError(f"{where}: '{key}' must be a list of strings")
    return tuple(items)


def _options(data: dict, key: str, defaults: dict[str, Any], where: str) -> dict[str, Any]:
    given = data.get(key) or {}
    if not isinstance(given, dict):
        raise ConfigError(f"{where}: '{key}' must be a mapping")
    extra = sorted(set(given) - set(defaults))
    if extra:
        raise ConfigError(
            f"{where}: {key}: unknown key {extra[0]!r}; valid: {', '.join(sorted(defaults))}"
        )
    options = {**defaults, **given}
    for name, default in defaults.items():
        if not _is_number(options[name]) or (
            isinstance(default, int) and not isinstance(options[name], int)
        ):
            raise ConfigError(
                f"{where}: {key}.{name}={options[name]!r} is not a {type(default).__name__}"
            )
    return options


def parse_space(data: Any, source: str = "space") -> Space:
    """A space from its YAML mapping; every mistake is a one-line ConfigError naming it."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: a sweep space must be a YAML mapping (name, kind, params, overrides)"
        )
    extra = sorted(set(data) - set(SPACE_KEYS))
    if extra:
        raise ConfigError(
            f"{source}: unknown key {extra[0]!r}; valid keys: {', '.join(SPACE_KEYS)}"
        )
    name = check_study_name(data.get("name"), f"{source}: 'name'")  # the default study name
    kind = data.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{source}: kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    metric = data.get("metric", "pdms")
    if metric not in METRICS:
        raise ConfigError(f"{source}: metric {metric!r}; valid metrics: {', '.join(METRICS)}")
    raw_params = data.get("params")
    if not isinstance(raw_params, dict) or not raw_params:
        raise ConfigError(f"{source}: 'params' must be a non-empty mapping of name: definition")
    params = {str(n): _parse_param(n, spec, source) for n, spec in raw_params.items()}
    derived_raw = data.get("derived") or {}
    if not isinstance(derived_raw, dict):
        raise ConfigError(f"{source}: 'derived' must be a mapping of name: expression")
    derived: dict[str, str] = {}
    for dname, expression in derived_raw.items():
        if not _NAME.match(str(dname)) or dname in params:
            raise ConfigError(f"{source}: derived name {dname!r} must be a new identifier")
        if not isinstance(expression, (str, int, float)) or not _parses(str(expression)):
            raise ConfigError(
                f"{source}: derived.{dname}: {expression!r} is not an arithmetic expression"
            )
        derived[str(dname)] = str(expression)
    overrides = _string_list(data, "overrides", source)
    if not overrides:
        raise ConfigError(f"{source}: 'overrides' is empty; map the params to config keys")
    known = set(params) | set(derived)
    used: set[str] = set()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"{source}: override {item!r} is not of the form key=value")
        key = item.split("=", 1)[0]
        if "${" in key:
            raise ConfigError(f"{source}: override {item!r}: the key may not hold a ${{...}}")
        if kind == "inference" and not key.startswith(INFERENCE_KEYS):
            raise ConfigError(
                f"{source}: override key {key!r} is not an inference setting; an inference space "
                f"may set only {', '.join(INFERENCE_KEYS)}* (use kind: training)"
            )
        for ref in _PLACEHOLDER.findall(item):
            if ref not in known:
                raise ConfigError(
                    f"{source}: override {item!r}: unknown ${{{ref}}}; known: {', '.join(sorted(known))}"
                )
            used.add(ref)
    unused_derived = sorted(set(derived) - used)
    if unused_derived:
        raise ConfigError(f"{source}: derived {unused_derived[0]!r} is not used by any override")
    for expression in derived.values():
        tree = ast.parse(expression, mode="eval")
        used |= {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    unused = sorted(set(params) - used)
    if unused:
        raise ConfigError(f"{source}: param {unused[0]!r} is not used by any override")
    base = _string_list(data, "base", source)
    raw_enqueue = data.get("enqueue") or []
    if not isinstance(raw_enqueue, list) or not all(isinstance(e, dict) for e in raw_enqueue):
        raise ConfigError(f"{source}: 'enqueue' must be a list of mappings param: value")
    for i, entry in enumerate(raw_enqueue):
        missing = sorted(set(params) - set(entry))
        unknown = sorted(set(entry) - set(params))
        if missing or unknown:
            what = f"misses {missing[0]!r}" if missing else f"has unknown {unknown[0]!r}"
            raise ConfigError(f"{source}: enqueue[{i}] {what}; give every param exactly once")
        for pname, value in entry.items():
            params[pname].check(value, f"{source}: enqueue[{i}]")
    if kind == "training" and data.get("pruning"):
        raise ConfigError(f"{source}: 'pruning' applies to inference spaces only (kind: inference)")
    pruning = _options(data, "pruning", PRUNING_DEFAULTS, source) if kind == "inference" else {}
    if pruning and (not 0 < pruning["p_threshold"] < 1 or pruning["chunk"] < 1):
        raise ConfigError(f"{source}: pruning needs 0 < p_threshold < 1 and chunk >= 1")
    sampler = _options(data, "sampler", SAMPLER_DEFAULTS, source)
    description = data.get("description") or ""
    if not isinstance(description, str):
        raise ConfigError(f"{source}: 'description' must be text, got {description!r}")
    space = Space(
        name=name, kind=kind, metric=metric, params=params, overrides=overrides, base=base,
        derived=derived, enqueue=tuple(dict(e) for e in raw_enqueue), pruning=pruning,
        sampler=sampler, description=str(description), source=source,
    )  # fmt: skip
    for sample in _samples(space):
        space.values(sample)  # a derived expression that fails on some value fails now
    check_ranges(space)
    return space


MAX_CORNERS = 256  # corner combinations checked per override at load: every one of 8 params


def check_ranges(space: Space) -> None:
    """Each override's value at the corners of the params it uses (the bounds of a float / int
    param, every choice of a categorical one, and the enqueued trials) against the config
    field's declared range (drift/ranges.py): a space that could sample −1 or 3e100 epochs
    fails when it is loaded, before any trial (issue 13). Keys without a declared range are
    left to Sweep.check, which builds whole configs at create time."""
    from drift.config import schema
    from drift.ranges import check_value, field_range

    base = _samples(space)[0]
    for item in space.overrides:
        key, template = item.split("=", 1)
        declared = field_range(schema(), key)
        if declared is None:
            continue
        for corner in _corners(space, _params_used(space, template)):
            values = space.values({**base, **corner})
            text = _PLACEHOLDER.sub(lambda m, v=values: _format(v[m.group(1)]), template)
            value = _override_value(text)
            if value is _UNPARSED:
                continue  # not a value OmegaConf reads: Sweep.check refuses it with its reason
            try:
                check_value(key, value, *declared)
            except ConfigError as exc:
                at = ", ".join(f"{n}={_format(v)}" for n, v in corner.items())
                raise ConfigError(f"{space.source}: override {item!r} with {at}: {exc}") from None


def _params_used(space: Space, template: str) -> list[str]:
    """The params an override depends on, through derived values too."""
    pending, used, seen = list(_PLACEHOLDER.findall(template)), [], set()
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        seen.add(name)
        if name in space.params:
            used.append(name)
        elif name in space.derived:
            tree = ast.parse(space.derived[name], mode="eval")
            pending += [n.id for n in ast.walk(tree) if isinstance(n, ast.Name)]
    return sorted(used)


def _corners(space: Space, names: list[str]) -> list[dict[str, Any]]:
    """Every combination of the extreme values of ``names`` (all choices of a categorical), plus
    the enqueued trials; all-low / all-high only when the combinations exceed MAX_CORNERS."""
    import itertools

    options = [
        space.params[n].choices if space.params[n].type == "categorical"
        else space.params[n].corners()
        for n in names
    ]  # fmt: skip
    combinations = 1
    for values in options:
        combinations *= len(values)
    if combinations <= MAX_CORNERS:
        corners = [dict(zip(names, c, strict=True)) for c in itertools.product(*options)]
    else:
        corners = [{n: v[0] for n, v in zip(names, options, strict=True)},
                   {n: v[-1] for n, v in zip(names, options, strict=True)}]  # fmt: skip
    return corners + [{n: e[n] for n in names} for e in space.enqueue]


_UNPARSED = object()


def _override_value(text: str) -> Any:
    """An override's value as the config loader reads it (OmegaConf's dotlist grammar)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        return OmegaConf.to_container(OmegaConf.from_dotlist([f"value={text}"]))["value"]
    except (OmegaConfBaseException, ValueError, TypeError):
        return _UNPARSED


def _parses(expression: str) -> bool:
    try:
        ast.parse(expression, mode="eval")
        return True
    except SyntaxError:
        return False


def _samples(space: Space) -> list[dict[str, Any]]:
    """Param values the overrides are checked with: all-low, all-high, and the enqueued ones."""
    low = {n: p.corners()[0] for n, p in space.params.items()}
    high = {n: p.corners()[1] for n, p in space.params.items()}
    return [low, high, *space.enqueue]


def load_space(path: str | Path) -> Space:
    path = Path(path)
    if not path.is_file():
        found = (
            sorted(p.name for p in Path("sweeps").glob("*.yaml")) if Path("sweeps").is_dir() else []
        )
        hint = f"; spaces in sweeps/: {', '.join(found)}" if found else ""
        raise DriftError(f"{path}: no such sweep space file{hint}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{at}") from None
    except (OSError, UnicodeDecodeError) as exc:  # unreadable, not UTF-8 text
        raise ConfigError(f"{path}: cannot read the sweep space ({type(exc).__name__})") from None
    return parse_space(data, str(path))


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
        for sample in _samples(self.space):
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


def open_storage(storage: str, create: bool = True) -> optuna.storages.BaseStorage:
    """``journal:PATH`` / a path → JournalStorage; ``postgresql://`` / ``sqlite:///`` → RDBStorage
    (with Optuna's heartbeat). ``create=False`` refuses a journal file that does not exist."""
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
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            return optuna.storages.RDBStorage(
                storage, heartbeat_interval=HEARTBEAT_INTERVAL_S, grace_period=HEARTBEAT_GRACE_S,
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


def check_study_name(name: object, what: str = "study name") -> str:
    """A study name: parts joined by ``/``, each one path component by the shared check
    (drift/names.py), since it names ``<runs>/sweeps/<study>/`` and its lock folder."""
    from drift.names import is_path_name

    if not isinstance(name, str) or not all(is_path_name(p) for p in name.split("/")):
        raise ConfigError(
            f"{what} {name!r}: use letters, digits, _ . - (not starting with . or -) and / "
            "between parts (e.g. alpha_mix)"
        )
    return name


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


def _counts(study: optuna.Study) -> dict[str, int]:
    counts = {s.name.lower(): 0 for s in TrialState}
    for trial in study.get_trials(deepcopy=False):
        counts[trial.state.name.lower()] += 1
    return counts


class _Gate:
    """Makes N exact and killed trials visible, with file locks (the OS drops them on death).

    The gate lock is held from "count the finished and running trials" until the next trial is
    claimed, so two workers never both start trial N+1. Each trial holds its own lock while it
    runs; under the gate, a RUNNING trial whose lock is free belongs to a dead worker (journal
    storage; RDB storage has Optuna's heartbeat instead)."""

    def __init__(self, study: optuna.Study, lock_dir: Path, reap: bool, n_trials: int) -> None:
        self.study = study
        self.lock_dir = lock_dir
        self.reap_dead = reap
        lock_dir.mkdir(parents=True, exist_ok=True)
        self.gate = FileLock(str(lock_dir / "gate.lock"))
        self.trial_lock: FileLock | None = None
        self.max_trials = optuna.study.MaxTrialsCallback(
            n_trials, states=(*FINISHED, TrialState.RUNNING)
        )
        self.n_trials = n_trials

    def _trial_lock_path(self, number: int) -> Path:
        return self.lock_dir / f"trial_{number}.lock"

    def enter(self) -> bool:
        """Before the first trial: True (gate held) when the study still needs a trial."""
        self.gate.acquire()
        self.reap()
        active = len(self.study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING)))
        if active >= self.n_trials:
            self.gate.release()
            return False
        return True

    def claim(self, trial: optuna.Trial) -> None:
        """First thing in a trial: take its lock, say who runs it, let the next worker in."""
        self.trial_lock = FileLock(str(self._trial_lock_path(trial.number)))
        self.trial_lock.acquire(timeout=60)
        trial.set_user_attr(
            WORKER_ATTR, {"host": socket.gethostname(), "pid": os.getpid(), "trial": trial.number}
        )
        if self.gate.is_locked:
            self.gate.release()

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        """After each trial (its state is stored): free its lock, take the gate, maybe stop."""
        self._release_trial()
        self.gate.acquire()
        self.reap()
        self.max_trials(study, trial)

    def _release_trial(self) -> None:
        if self.trial_lock is not None and self.trial_lock.is_locked:
            self.trial_lock.release()
        self.trial_lock = None

    def close(self) -> None:
        self._release_trial()
        while self.gate.is_locked:
            self.gate.release()

    def reap(self) -> list[int]:
        """Fail the RUNNING trials of dead workers on this host; re-queue their params.

        RDB storage: Optuna's own ``fail_stale_trials`` (heartbeat), before the trials are counted.
        """
        if not self.reap_dead:
            optuna.storages.fail_stale_trials(self.study)  # a no-op without a heartbeat
            return []
        host, now, reaped = socket.gethostname(), datetime.now(), []
        for trial in self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            worker = trial.user_attrs.get(WORKER_ATTR)
            if isinstance(worker, dict) and worker.get("trial") == trial.number:
                if worker.get("host") != host:
                    continue  # its lock may not be visible from here; its host's workers reap it
            elif (
                trial.datetime_start
                and (now - trial.datetime_start).total_seconds() < UNCLAIMED_GRACE_S
            ):
                continue
            lock = FileLock(str(self._trial_lock_path(trial.number)))
            try:
                lock.acquire(timeout=0)
            except Timeout:
                continue  # its worker is alive
            try:
                running = {
                    t.number
                    for t in self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
                }
                if trial.number not in running:
                    continue
                failed = self.study.tell(trial.number, state=TrialState.FAIL)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)(
                        self.study, failed
                    )
                reaped.append(trial.number)
                _logger.warning(
                    f"Trial {trial.number} was left RUNNING by a dead worker "
                    f"({worker.get('pid') if isinstance(worker, dict) else 'unclaimed'}); "
                    "marked FAIL, its params are queued again"
                )
            finally:
                lock.release()
        return reaped


def _lock_dir(storage: str, runs: str | Path, study_name: str) -> Path:
    path = journal_path(storage)
    if path is not None:  # beside the journal: every worker of the study sees the same locks
        return path.parent / f"{path.name}.locks" / study_name
    return study_dir(runs, study_name) / "locks"


def scene_chunks(scenes_dir: Path, chunk: int, seed: int) -> list[list[str]]:
    """Val tokens in a fixed, seeded order, in chunks of about ``chunk`` scenes. A scene and its
    predecessor stay in one chunk, so chunked scores equal whole-split scores (EPDMS comfort)."""
    from drift.data.cache import SceneCache

    cache = SceneCache(scenes_dir)
    parent = {t: t for t in cache.tokens}

    def root(token: str) -> str:
        while parent[token] != token:
            parent[token] = parent[parent[token]]
            token = parent[token]
        return token

    for scene in cache:
        previous = scene.predecessor_token
        if previous and previous in parent:
            parent[root(scene.token)] = root(previous)
    groups: dict[str, list[str]] = {}
    for token in cache.tokens:
        groups.setdefault(root(token), []).append(token)
    ordered = list(groups.values())
    order = np.random.default_rng(seed).permutation(len(ordered))
    chunks: list[list[str]] = [[]]
    for i in order:
        if len(chunks[-1]) >= chunk:
            chunks.append([])
        chunks[-1].extend(ordered[i])
    return [c for c in chunks if c]


def score_val(
    trial: optuna.Trial | None,
    scenes_dir: Path,
    predictions_path: Path,
    out_dir: Path,
    metric: str,
    chunks: list[list[str]],
    prune: bool,
    progress: bool = True,
) -> dict[str, Any]:
    """Score chunk by chunk; per scene ``trial.report(score, step=scene index)`` and, for
    inference spaces, ``should_prune`` after each chunk (WilcoxonPruner). Returns the summary."""
    from tqdm import tqdm

    from drift.data.cache import SceneCache
    from drift.data.predictions import load_predictions
    from drift.scoring.evaluate import evaluate, write_scores

    cache = SceneCache(scenes_dir)
    index = {t: i for i, t in enumerate(cache.tokens)}
    predictions = load_predictions(predictions_path)
    poses = dict(zip((str(t) for t in predictions["tokens"]), predictions["poses"], strict=True))
    missing = [t for t in cache.tokens if t not in poses]
    if missing:
        raise DriftError(
            f"{predictions_path}: no prediction for {len(missing)} val scenes (first {missing[0]})"
        )
    rows: dict[str, dict] = {}
    bar = tqdm(total=len(index), desc=f"score val {metric}", unit="scene", disable=not progress)
    for k, chunk in enumerate(chunks):
        subset = {
            "tokens": np.asarray(chunk, dtype=str),
            "poses": np.stack([poses[t] for t in chunk]),
        }
        result = evaluate(scenes_dir, subset, (metric,), allow_missing=True, progress=False)
        wanted = set(chunk)
        for row in result[metric]:
            if row["token"] in wanted:
                rows[row["token"]] = row
                if trial is not None and prune:
                    trial.report(float(row["score"]), index[row["token"]])
        bar.update(len(chunk))
        if trial is not None and prune and k < len(chunks) - 1 and trial.should_prune():
            bar.close()
            partial = float(np.mean([r["score"] for r in rows.values()]))
            trial.set_user_attr(
                "val_partial", {"score": partial, "scenes": len(rows), "of": len(index)}
            )
            raise optuna.TrialPruned(
                f"val {metric} {partial:.4f} on {len(rows)} of {len(index)} scenes "
                "is significantly below the best trial (WilcoxonPruner)"
            )
    bar.close()
    meta = {
        "scenes_dir": str(scenes_dir), "split": cache.split, "content_hash": cache.content_hash,
        "predictions": str(predictions_path),
    }  # fmt: skip
    return write_scores(out_dir, {metric: [rows[t] for t in cache.tokens]}, meta)


def _default_splits(
    sweep: Sweep, data_dir: str | None, workers: int, progress: bool, needed: tuple[str, ...]
) -> Splits:
    """The study's profile splits (built when missing from the data directory)."""
    from drift.experiments.runs import resolve_splits

    return resolve_splits(sweep.train_config(), data_dir, workers, progress, needed)


@contextmanager
def _quiet_experimental() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def run_worker(
    storage: str,
    study_name: str,
    n_trials: int,
    runs: str | Path = "runs",
    data_dir: str | None = None,
    progress: bool = True,
    splits: Splits | None = None,
    workers: int = 2,
    best: bool = True,
) -> dict[str, int]:
    """Join the study and run trials until it holds ``n_trials`` finished (complete or pruned)
    trials in total, counting every worker's. Returns the study's trial counts by state.

    The objective is the mean per-scene ``metric`` on the **val** split. Inference spaces train
    the base model once (shared, locked) and predict each trial with its overrides; training
    spaces train each trial's config. With ``best`` the last worker to finish re-scores the best
    trial on test (:func:`best_on_test`).
    """
    from drift.experiments.predict import predict_checkpoint
    from drift.experiments.runs import config_hash, ensure_trained
    from drift.train.rundir import git_sha

    if n_trials < 1:
        raise DriftError(f"--trials {n_trials}: need at least 1")
    study, sweep = load_sweep(storage, study_name)
    space = sweep.space
    needed = ("train", "val", "test") if best else ("train", "val")
    splits = splits or _default_splits(sweep, data_dir, workers, progress, needed)
    val_dir = splits.get("val")
    out_root = study_dir(runs, study_name)
    prune = space.kind == "inference"
    chunks = scene_chunks(val_dir, int(space.pruning.get("chunk", 10**9)), sweep.seed)
    sha = git_sha()
    gate = _Gate(
        study, _lock_dir(storage, runs, study_name), journal_path(storage) is not None, n_trials
    )

    def objective(trial: optuna.Trial) -> float:
        gate.claim(trial)
        params = space.suggest(trial)
        cfg = sweep.train_config(params)
        overrides = space.render(params)
        trial.set_user_attr("overrides", overrides)
        trial.set_user_attr("config_hash", config_hash(cfg))
        trial.set_user_attr("git_sha", sha)
        run_dir = ensure_trained(cfg, runs, splits, progress)
        trial.set_user_attr("train_run", str(run_dir))
        trial_dir = out_root / f"trial_{trial.number}"
        predictions = trial_dir / "predictions" / "val.npz"
        predict_checkpoint(
            run_dir, val_dir, predictions, seed=int(cfg.seed),
            overrides=sweep.predict_overrides(params), progress=progress,
        )  # fmt: skip
        summary = score_val(
            trial, val_dir, predictions, trial_dir / "scores" / "val", space.metric, chunks,
            prune, progress,
        )  # fmt: skip
        trial.set_user_attr("val_summary", str(trial_dir / "scores" / "val" / "summary.json"))
        return float(summary[space.metric]["score"])

    with _quiet_experimental():
        try:
            if gate.enter():
                # the k-th worker to join draws with seed + k (under the gate: k is unique)
                joined = int(study.user_attrs.get(JOINED_ATTR, 0))
                study.set_user_attr(JOINED_ATTR, joined + 1)
                study.sampler = sampler_for(sweep, offset=joined)
                study.optimize(objective, callbacks=[gate], gc_after_trial=True)
        finally:
            gate.close()
    counts = _counts(study)
    if (
        best
        and counts["complete"]
        and counts["running"] == 0
        and counts["complete"] + counts["pruned"] >= n_trials
    ):
        if splits.test is not None:
            best_on_test(storage, study_name, runs, splits=splits, progress=progress)
    return counts


# ---- the best trial on test --------------------------------------------------------------------
def best_summary_path(runs: str | Path, study_name: str) -> Path:
    return study_dir(runs, study_name) / "best" / "summary.json"


def best_on_test(
    storage: str,
    study_name: str,
    runs: str | Path = "runs",
    data_dir: str | None = None,
    progress: bool = True,
    splits: Splits | None = None,
    workers: int = 2,
) -> dict[str, Any]:
    """Re-score the study's best trial (by val) on the test split; writes and returns
    ``<runs>/sweeps/<study>/best/summary.json`` (params, val value, test summary). Reused when
    it is already there for the same best trial."""
    from drift.data.atomic import atomic_write_json
    from drift.experiments.predict import predict_checkpoint
    from drift.experiments.runs import ensure_trained, score_split
    from drift.train.rundir import git_sha

    study, sweep = load_sweep(storage, study_name)
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        raise DriftError(
            f"study {study_name!r} has no complete trial yet; run drift-sweep run --study {study_name}"
        )
    best = study.best_trial
    out = best_summary_path(runs, study_name)
    out.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(out.parent / ".lock")):
        if out.exists():
            done = json.loads(out.read_text())
            if done.get("trial") == best.number and done.get("study") == study_name:
                return done
        splits = splits or _default_splits(sweep, data_dir, workers, progress, ("train", "test"))
        test_dir = splits.get("test")
        cfg = sweep.train_config(best.params)
        run_dir = ensure_trained(cfg, runs, splits, progress)
        predictions = out.parent / "predictions" / "test.npz"
        predict_checkpoint(
            run_dir, test_dir, predictions, seed=int(cfg.seed),
            overrides=sweep.predict_overrides(best.params), progress=progress,
        )  # fmt: skip
        test = score_split(test_dir, predictions, out.parent / "scores" / "test", progress)
        val_path = study_dir(runs, study_name) / f"trial_{best.number}" / "scores" / "val"
        val_path = val_path / "summary.json"
        val_summary = json.loads(val_path.read_text()) if val_path.exists() else None
        counts = _counts(study)
        summary = {
            "study": study_name,
            "storage": storage,
            "space": sweep.space.source,
            "kind": sweep.space.kind,
            "metric": sweep.space.metric,
            "profile": sweep.profile,
            "overrides": list(sweep.base_overrides()),
            "trial": best.number,
            "params": best.params,
            "trial_overrides": sweep.space.render(best.params),
            "val": {
                "split": "val",
                "scenes_dir": str(splits.get("val")) if splits.val is not None else None,
                "score": float(best.value),
                "summary": val_summary,
            },
            "test": test,
            "train_run": str(run_dir),
            "trials": {k: v for k, v in counts.items() if v},
            "git_sha": git_sha(),
        }
        atomic_write_json(out, summary)
    return summary
