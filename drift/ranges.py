"""Declared ranges of numeric config values (and the names a str field takes), checked when a
config is built and when a sweep space is loaded (issue 13: ``train.batch_size=0`` crashed later
with a traceback, ``stage2_epochs=-1`` trained forever, a sweep could sample −1 epochs).

A config dataclass field declares its range where its value lives::

    batch_size: int = ranged(32, COUNT)
    lr: float = ranged(3e-4, NONNEG)

A range is interval text, ``[lo, hi]`` closed, ``(lo, hi)`` open, ``inf`` for unbounded; a
list or dict field's range applies to each element. A plug-in (an encoder, generator or
aggregator class under ``components/``) declares the ranges of its numeric constructor
arguments in a class attribute ``ARG_RANGES = {"heads": COUNT, ...}``. Values are finite
numbers, never bools; an int field takes only integers. A str field that takes one of a few
names declares them the same way: ``kernel: str = one_of("rbf", KERNELS)``.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from drift.errors import ConfigError

RANGE = "range"  # the dataclass field metadata key
CHOICES = "choices"  # the metadata key of a field that takes one of a few names (one_of)

INT32_MAX = 2**31 - 1  # torch / numpy int32 indices and sizes: a count beyond it is a typo
SEED = f"[0, {2**32 - 1}]"  # numpy's SeedSequence and Lightning's seed_everything: 0 … 2³² − 1
COUNT = f"[1, {INT32_MAX}]"  # a number of things, at least one (batches, scenes, heads, ...)
NONNEG_COUNT = f"[0, {INT32_MAX}]"  # a number of things that may be none (loader workers, ...)
# paper §IV-B trains 50 + 50 epochs; 10k is far beyond any run of this project, so a larger
# value is a typo or an exponent (3e100 from a sweep), not a choice
EPOCHS = "[1, 10000]"
POSITIVE = "(0, inf)"  # a finite positive number: a rate, a length, a duration, a temperature
NONNEG = "[0, inf)"  # a finite number ≥ 0: a loss weight, a margin, a decay
FRACTION = "[0, 1]"  # a probability or a share

_INTERVAL = re.compile(r"\s*([\[(])\s*([^,\s]+)\s*,\s*([^\])\s]+)\s*([\])])\s*\Z")


@dataclass(frozen=True)
class Interval:
    """A closed, open or half-open interval of finite numbers."""

    low: float
    high: float
    low_closed: bool
    high_closed: bool
    text: str

    @classmethod
    def parse(cls, text: str) -> Interval:
        match = _INTERVAL.match(text)
        if match is None:
            raise ValueError(f"range {text!r}: write it as [lo, hi], (lo, hi], ... with inf")
        opening, low, high, closing = match.groups()
        bounds = [float(low.replace("−", "-")), float(high.replace("−", "-"))]
        if bounds[0] > bounds[1] or math.isnan(bounds[0]) or math.isnan(bounds[1]):
            raise ValueError(f"range {text!r}: need lo <= hi")
        return cls(bounds[0], bounds[1], opening == "[", closing == "]", text.strip())

    def __contains__(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if isinstance(value, float) and not math.isfinite(value):
            return False
        above = value >= self.low if self.low_closed else value > self.low
        below = value <= self.high if self.high_closed else value < self.high
        return above and below

    def __str__(self) -> str:
        return self.text


def ranged(default: Any, interval: str) -> Any:
    """A dataclass field with a declared range; a callable default is a default factory."""
    metadata = {RANGE: Interval.parse(interval)}
    if callable(default):
        return field(default_factory=default, metadata=metadata)
    return field(default=default, metadata=metadata)


def one_of(default: str, choices: tuple[str, ...]) -> Any:
    """A str dataclass field that takes one of ``choices`` (checked with the ranges)."""
    if default not in choices:
        raise ValueError(f"default {default!r} is not one of {choices}")
    return field(default=default, metadata={CHOICES: tuple(choices)})


# ---- the schema walk ------------------------------------------------------------------------
@dataclass(frozen=True)
class NumericField:
    key: str  # dotted; "[*]" marks the elements of a list of dataclasses (data.splits[*].seed)
    interval: Interval | None  # None: declared no range (a test refuses that)
    integer: bool
    container: str  # "scalar", "list" or "dict": what the range applies to each element of


def _numeric(hint: Any) -> tuple[str, bool] | None:
    """("scalar" | "list" | "dict", integer) for int / float hints (Optional too), else None."""
    origin = typing.get_origin(hint)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if origin in (typing.Union, types.UnionType):
        return _numeric(args[0]) if len(args) == 1 else None
    if hint in (int, float):
        return "scalar", hint is int
    if origin in (list, tuple) and args and args[0] in (int, float):
        return "list", args[0] is int
    if origin is dict and len(args) == 2 and args[1] in (int, float):
        return "dict", args[1] is int
    return None


def _dataclass_of(hint: Any) -> tuple[type | None, bool]:
    """(the dataclass a field holds, whether it is a list of them)."""
    if dataclasses.is_dataclass(hint):
        return hint, False
    args = typing.get_args(hint)
    if typing.get_origin(hint) is list and args and dataclasses.is_dataclass(args[0]):
        return args[0], True
    return None, False


def numeric_fields(schema: type, prefix: str = "") -> list[NumericField]:
    """Every numeric field of a config dataclass tree, with its declared range (or None)."""
    found: list[NumericField] = []
    hints = typing.get_type_hints(schema)
    for item in dataclasses.fields(schema):
        key = f"{prefix}{item.name}"
        nested, many = _dataclass_of(hints[item.name])
        if nested is not None:
            found += numeric_fields(nested, f"{key}[*]." if many else f"{key}.")
            continue
        kind = _numeric(hints[item.name])
        if kind is not None:
            found.append(NumericField(key, item.metadata.get(RANGE), kind[1], kind[0]))
    return found


def _show(value: Any) -> str:
    return repr(value) if isinstance(value, (float, str)) else str(value)


def check_value(key: str, value: Any, interval: Interval, integer: bool, container: str) -> None:
    """One-line ConfigError naming the key, the value and the range when ``value`` (each element
    of a list / dict) is outside ``interval``; None is left to the type (an optional field)."""
    if value is None:
        return
    if container == "list" and isinstance(value, (list, tuple)):
        items = [(f"{key}[{i}]", v) for i, v in enumerate(value)]
    elif container == "dict" and isinstance(value, dict):
        items = [(f"{key}.{k}", v) for k, v in value.items()]
    else:
        items = [(key, value)]
    for where, item in items:
        if integer and (isinstance(item, bool) or not isinstance(item, int)):
            raise ConfigError(
                f"{where}={_show(item)}: not an integer in the allowed range {interval}"
            )
        if item not in interval:
            raise ConfigError(
                f"{where}={_show(item)}: outside the allowed range {interval}; set a value in it"
            )


def check_ranges(cfg: Any, schema: type, prefix: str = "") -> None:
    """Every declared range of ``schema`` against the built config ``cfg`` (a DictConfig or a
    plain mapping), depth first in field order; the first value outside is a ConfigError."""
    hints = typing.get_type_hints(schema)
    for item in dataclasses.fields(schema):
        key = f"{prefix}{item.name}"
        value = _get(cfg, item.name)
        nested, many = _dataclass_of(hints[item.name])
        if nested is not None:
            for i, element in enumerate(value if many else [value]):
                check_ranges(element, nested, f"{key}[{i}]." if many else f"{key}.")
            continue
        choices = item.metadata.get(CHOICES)
        if choices is not None and value not in choices:
            raise ConfigError(f"{key}={value!r}; valid: {', '.join(choices)}")
        interval = item.metadata.get(RANGE)
        kind = _numeric(hints[item.name])
        if interval is not None and kind is not None:
            check_value(key, _plain(value), interval, kind[1], kind[0])


def _get(cfg: Any, name: str) -> Any:
    return cfg[name] if isinstance(cfg, dict) else getattr(cfg, name)


def _plain(value: Any) -> Any:
    """OmegaConf list / dict nodes as Python lists / dicts (scalars as they are)."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value, resolve=True)
    return value


def check_component_ranges(kind: str, factory: Any, name: str, args: dict[str, Any]) -> None:
    """A plug-in's given arguments against its ARG_RANGES (list / tuple values: each element)."""
    for arg, text in getattr(factory, "ARG_RANGES", {}).items():
        if arg not in args:
            continue
        value = _plain(args[arg])
        container = "list" if isinstance(value, (list, tuple)) else "scalar"
        integer = _annotated_int(factory, arg)
        check_value(f"model.{kind}.args.{name}.{arg}", value, Interval.parse(text), integer,
                    container)  # fmt: skip


def _annotated_int(factory: Any, arg: str) -> bool:
    """Whether the constructor annotates ``arg`` as int (or a tuple / list of ints)."""
    annotation = str(inspect.signature(factory).parameters[arg].annotation)
    return "int" in annotation and "float" not in annotation


def field_range(schema: type, key: str) -> tuple[Interval, bool, str] | None:
    """(interval, integer, container) of a dotted override key, or None when the key is not a
    ranged field (unknown keys are the config loader's to refuse). Knows component arguments:
    ``model.encoder.args.cnn.dim`` is the cnn encoder's ARG_RANGES["dim"]."""
    parts = key.split(".")
    if len(parts) == 5 and parts[0] == "model" and parts[2] == "args":
        return _component_range(parts[1], parts[3], parts[4])
    current: type | None = schema
    for i, part in enumerate(parts):
        if current is None or not dataclasses.is_dataclass(current):
            return None
        hints = typing.get_type_hints(current)
        match = next((f for f in dataclasses.fields(current) if f.name == part), None)
        if match is None:
            return None
        nested, many = _dataclass_of(hints[part])
        if nested is not None:
            if many:
                return None  # a list of dataclasses is set whole; its values are checked at build
            current = nested
            continue
        kind = _numeric(hints[part])
        interval = match.metadata.get(RANGE)
        if kind is None or interval is None:
            return None
        rest = parts[i + 1 :]
        if not rest:
            return interval, kind[1], kind[0]
        if kind[0] == "dict" and len(rest) == 1:
            return interval, kind[1], "scalar"  # one value of the map: losses.stage2_weights.road
        return None
    return None


def _component_range(kind: str, name: str, arg: str) -> tuple[Interval, bool, str] | None:
    from drift.registry import AGGREGATORS, ENCODERS, GENERATORS

    registry = {"encoder": ENCODERS, "generator": GENERATORS, "aggregator": AGGREGATORS}.get(kind)
    if registry is None or name not in registry:
        return None
    factory = registry.get(name)
    text = getattr(factory, "ARG_RANGES", {}).get(arg)
    if text is None:
        return None
    # "list": each element of a list value, else the value itself (channels, native_size)
    return Interval.parse(text), _annotated_int(factory, arg), "list"
