"""Load-time checks of a space's overrides: every corner of the parameter box must give a
config value the schema accepts (drift/ranges.py), so no trial fails on a range mid-study."""

from __future__ import annotations

import ast
import re
from typing import TYPE_CHECKING, Any

from drift.errors import ConfigError

if TYPE_CHECKING:  # annotations only: space.py imports this module
    from drift.experiments.sweep.space import Space
PLACEHOLDER = re.compile(r"\$\{([^}]*)\}")


def format_value(value: Any) -> str:
    if isinstance(value, float):
        return repr(float(value))
    return str(value)


MAX_CORNERS = 256  # corner combinations checked per override at load: every one of 8 params


def check_ranges(space: Space) -> None:
    """Each override's value at the corners of the params it uses (the bounds of a float / int
    param, every choice of a categorical one, and the enqueued trials) against the config
    field's declared range (drift/ranges.py): a space that could sample −1 or 3e100 epochs
    fails when it is loaded, before any trial (issue 13). Keys without a declared range are
    left to Sweep.check, which builds whole configs at create time."""
    from drift.config import schema
    from drift.ranges import check_value, field_range

    base = samples(space)[0]
    for item in space.overrides:
        key, template = item.split("=", 1)
        declared = field_range(schema(), key)
        if declared is None:
            continue
        for corner in _corners(space, _params_used(space, template)):
            values = space.values({**base, **corner})
            text = PLACEHOLDER.sub(lambda m, v=values: format_value(v[m.group(1)]), template)
            value = _override_value(text)
            if value is _UNPARSED:
                continue  # not a value OmegaConf reads: Sweep.check refuses it with its reason
            try:
                check_value(key, value, *declared)
            except ConfigError as exc:
                at = ", ".join(f"{n}={format_value(v)}" for n, v in corner.items())
                raise ConfigError(f"{space.source}: override {item!r} with {at}: {exc}") from None


def _params_used(space: Space, template: str) -> list[str]:
    """The params an override depends on, through derived values too."""
    pending, used, seen = list(PLACEHOLDER.findall(template)), [], set()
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


def parses(expression: str) -> bool:
    try:
        ast.parse(expression, mode="eval")
        return True
    except SyntaxError:
        return False


def samples(space: Space) -> list[dict[str, Any]]:
    """Param values the overrides are checked with: all-low, all-high, and the enqueued ones."""
    low = {n: p.corners()[0] for n, p in space.params.items()}
    high = {n: p.corners()[1] for n, p in space.params.items()}
    return [low, high, *space.enqueue]
