"""A sweep's search space: the YAML file, parsed and checked before any trial runs (drift-sweep).

The file format is in drift/experiments/sweep/__init__.py; parse_space reports every mistake as
one line naming the file and key (a trial that fails an hour in on a typo is the failure this
prevents)."""

from __future__ import annotations

import ast
import operator
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import yaml

from drift.errors import ConfigError, DriftError
from drift.experiments.sweep.corners import PLACEHOLDER, check_ranges, format_value, parses, samples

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
            PLACEHOLDER.sub(lambda m: format_value(values[m.group(1)]), item)
            for item in self.overrides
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
        if not isinstance(expression, (str, int, float)) or not parses(str(expression)):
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
        for ref in PLACEHOLDER.findall(item):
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
    for sample in samples(space):
        space.values(sample)  # a derived expression that fails on some value fails now
    check_ranges(space)
    return space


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
