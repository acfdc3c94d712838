"""Declared ranges of every numeric config field (issue 13 items 8 and 9): checked when the config
is built (load_config and every validate() after overrides) and when a sweep space is loaded."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import pytest
from omegaconf import DictConfig

from drift.config import apply_overrides, load_config, schema, validate
from drift.errors import ConfigError
from drift.ranges import Interval, NumericField, numeric_fields
from tests.conftest import in_process  # a command's main in this process

# the failures issue 13 found: a traceback later, or accepted silently (stage 2 never ends)
ISSUE_13 = [
    ("train.batch_size=0", "train.batch_size", "0", "[1, "),
    ("train.lr=-1", "train.lr", "-1", "[0, inf)"),
    ("data.synth.shard_size=0", "data.synth.shard_size", "0", "[1, "),
    ("train.stage2_epochs=-1", "train.stage2_epochs", "-1", "[1, 10000]"),
    ("train.stage1_epochs=" + "3" + "0" * 100, "train.stage1_epochs", "3000", "[1, 10000]"),
    ("train.lr=nan", "train.lr", "nan", "[0, inf)"),
    ("train.lr=inf", "train.lr", "inf", "[0, inf)"),
    ("model.inference.counts=[32,0]", "model.inference.counts[1]", "0", "[1, "),
    ("model.inference.alphas=[0.5,1.5]", "model.inference.alphas[1]", "1.5", "[0, 1]"),
    ("losses.stage2_weights.proposal=-0.1", "losses.stage2_weights.proposal", "-0.1", "[0, inf)"),
    ("data.synth.stop_probability=2", "data.synth.stop_probability", "2", "[0, 1]"),
    ("seed=-1", "seed", "-1", "[0, 4294967295]"),
    ("model.encoder.args.cnn.dim=0", "model.encoder.args.cnn.dim", "0", "[1, "),
    ("model.encoder.args.cnn.channels=[8,-2]", "model.encoder.args.cnn.channels[1]", "-2", "[1, "),
    ("model.generator.args.drift.heads=0", "model.generator.args.drift.heads", "0", "[1, "),
]


def _one_line_error(overrides: list[str], *needles: str) -> str:
    with pytest.raises(ConfigError) as info:
        load_config("smoke", overrides)
    message = str(info.value)
    assert "\n" not in message, message
    for needle in needles:
        assert needle in message, (needle, message)
    return message


@pytest.mark.parametrize(("override", "key", "value", "allowed"), ISSUE_13)
def test_out_of_range_value_is_one_line_naming_key_value_range(
    override: str, key: str, value: str, allowed: str
) -> None:
    _one_line_error([override], key, value, allowed)


def _outside(interval: Interval, integer: bool) -> list[object]:
    """Values just outside ``interval`` (and non-finite ones for a float field)."""
    step = 1 if integer else 1e-3
    values: list[object] = []
    if math.isfinite(interval.low):
        values.append(interval.low if not interval.low_closed else interval.low - step)
    if math.isfinite(interval.high):
        values.append(interval.high if not interval.high_closed else interval.high + step)
    if not integer:
        values += [math.nan, math.inf]
    return [int(v) if integer and isinstance(v, float) and math.isfinite(v) else v for v in values]


FIELDS = [f for f in numeric_fields(schema()) if f.interval is not None]
CASES = [
    pytest.param(f, value, id=f"{f.key}={value}")
    for f in FIELDS
    for value in _outside(f.interval, f.integer)
]


def test_every_numeric_field_declares_a_range() -> None:
    """A new int / float field (or list / dict of them) without a range fails here."""
    missing = [f.key for f in numeric_fields(schema()) if f.interval is None]
    assert not missing, f"numeric config fields without a declared range: {missing}"
    assert len(FIELDS) > 50  # the walk reaches the nested dataclasses and list elements


def _override(f: NumericField, value: object) -> str:
    """A --set item putting ``value`` into field ``f`` (one element of a list / dict field)."""
    text = repr(float(value)) if isinstance(value, float) else str(value)
    if "[*]." in f.key:  # a list of dataclasses (data.splits) is set whole
        whole, name = f.key.split("[*].")
        return f"{whole}=[{{{name}: {text}}}]"
    if f.container == "list":
        return f"{f.key}=[{text}]"
    if f.container == "dict":
        return f"{f.key}.proposal={text}"
    return f"{f.key}={text}"


@pytest.fixture(scope="module")
def smoke_config() -> DictConfig:
    return load_config("smoke")


@pytest.mark.parametrize(("f", "value"), CASES)
def test_every_field_refuses_values_outside_its_range(
    f: NumericField, value: object, smoke_config: DictConfig
) -> None:
    """The override path every command takes (apply_overrides, then validate) on one built
    config: building it per case would cost ~0.1 s each."""
    with pytest.raises(ConfigError) as info:
        validate(apply_overrides(smoke_config, [_override(f, value)]))
    message = str(info.value)
    assert "\n" not in message and "range" in message, message
    assert f.key.split("[")[0] in message and str(f.interval) in message, message


def test_defaults_and_every_profile_are_inside_their_ranges() -> None:
    for profile in ("smoke", "cpu", "paper"):
        load_config(profile)  # raises if a profile's own value is out of range


def test_boundaries_are_inclusive_where_declared() -> None:
    cfg = load_config("smoke", ["train.warmup_fraction=0", "train.warmup_fraction=1",
                                "train.grad_clip=0", "data.synth.stop_probability=1"])  # fmt: skip
    assert cfg.train.grad_clip == 0.0 and cfg.data.synth.stop_probability == 1.0


def test_range_text_parses() -> None:
    interval = Interval.parse("(0, 1]")
    assert 1 in interval and 0.5 in interval and 0 not in interval and math.nan not in interval
    assert str(interval) == "(0, 1]"
    with pytest.raises(ValueError):
        Interval.parse("0..1")


# ---- plug-ins: every numeric constructor argument of a registered component declares a range ----
def _component_numeric_args() -> list[tuple[str, str, str]]:
    from drift.model.planner import FIXED_ARGS
    from drift.registry import AGGREGATORS, ENCODERS, GENERATORS

    found = []
    for registry in (ENCODERS, GENERATORS, AGGREGATORS):
        for name in registry.names():
            for parameter in inspect.signature(registry.get(name)).parameters.values():
                if parameter.name in FIXED_ARGS.get(registry.kind, ()):
                    continue
                if any(t in str(parameter.annotation) for t in ("int", "float")):
                    found.append((registry.kind, name, parameter.name))
    return found


@pytest.mark.parametrize(("kind", "name", "arg"), _component_numeric_args())
def test_every_numeric_component_argument_declares_a_range(kind: str, name: str, arg: str) -> None:
    from drift.registry import AGGREGATORS, ENCODERS, GENERATORS

    registry = {"encoder": ENCODERS, "generator": GENERATORS, "aggregator": AGGREGATORS}[kind]
    ranges = getattr(registry.get(name), "ARG_RANGES", {})
    assert arg in ranges, f"{kind} {name!r}: declare ARG_RANGES[{arg!r}] on the class"
    Interval.parse(ranges[arg])


# ---- CLI: exit 2, one line, nothing written ---------------------------------------------------
@pytest.mark.parametrize(
    "override", ["train.batch_size=0", "train.lr=-1", "train.stage2_epochs=-1"]
)
def test_drift_train_out_of_range_exits_2_writes_nothing(
    override: str, tmp_path: Path, small_cache: Path
) -> None:
    # a real cache: drift-train checks its scene caches before the config (issue 15), so the
    # range error is the first one only when the caches are fine
    scenes = small_cache
    before = {p: p.stat().st_mtime_ns for p in scenes.rglob("*")}
    out = tmp_path / "run"
    result = in_process(
        "drift.cli.train", "--profile", "smoke", "--scenes", str(scenes), "--out", str(out),
        "--no-progress", "--set", override,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert override.split("=")[0] in lines[0] and "range" in lines[0]
    assert not out.exists() and {p: p.stat().st_mtime_ns for p in scenes.rglob("*")} == before


def test_drift_data_build_shard_size_0_exits_2_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = in_process(
        "drift.cli.data", "build", "--split", "test", "--scenes", "5", "--out", str(out),
        "--set", "data.synth.shard_size=0",
    )  # fmt: skip
    assert result.returncode == 2, result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "data.synth.shard_size=0" in lines[0], result.stderr
    assert not out.exists()


# ---- sweep spaces: a bound outside the field's range fails when the space is loaded ----------
TRAINING = "name: x\nkind: training\nparams:\n  {param}\n{derived}overrides: ['{override}']\n"
BAD_SPACE_RANGES = {
    "negative_epochs": ("e: {type: int, low: -1, high: 3}", "", "train.stage2_epochs=${e}",
                        "train.stage2_epochs=-1"),
    "huge_epochs": ("e: {type: int, low: 1, high: " + "3" + "0" * 100 + "}", "",
                    "train.stage2_epochs=${e}", "train.stage2_epochs=3000"),
    "huge_float_epochs": ("e: {type: categorical, choices: [1, 3.0e+100]}", "",
                          "train.stage1_epochs=${e}", "train.stage1_epochs=3e+100"),
    "negative_lr": ("a: {type: float, low: -0.1, high: 0.1}", "", "train.lr=${a}",
                    "train.lr=-0.1"),
    "derived_negative": ("e: {type: int, low: 1, high: 8}", "derived:\n  n: '4 - e'\n",
                         "train.stage1_epochs=${n}", "train.stage1_epochs=-4"),
    "list_element": ("a: {type: float, low: 0.5, high: 1.5}", "",
                     "model.inference.alphas=[${a},0.9]", "model.inference.alphas[0]=1.5"),
    "dict_value": ("w: {type: float, low: -1.0, high: 1.0}", "",
                   "losses.stage2_weights.road=${w}", "losses.stage2_weights.road=-1.0"),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD_SPACE_RANGES)
def test_sweep_space_outside_a_field_range_fails_at_load(case: str, tmp_path: Path) -> None:
    from drift.experiments.sweep.space import load_space

    param, derived, override, needle = BAD_SPACE_RANGES[case]
    path = tmp_path / "space.yaml"
    path.write_text(TRAINING.format(param=param, derived=derived, override=override))
    with pytest.raises(ConfigError) as info:
        load_space(path)  # no profile, no study, no trial: the space alone
    message = str(info.value)
    assert "\n" not in message and needle in message and "range" in message, message


def test_shipped_sweep_spaces_are_inside_their_ranges() -> None:
    from drift.experiments.sweep.space import load_space

    root = Path(__file__).resolve().parents[1] / "sweeps"
    for path in sorted(root.glob("*.yaml")):
        load_space(path)
