from __future__ import annotations

import pytest

from drift.errors import ConfigError
from drift.registry import AGENTS, AGGREGATORS, ENCODERS, GENERATORS, LOSSES, SOURCES, Registry

ALL = [ENCODERS, GENERATORS, AGGREGATORS, LOSSES, AGENTS, SOURCES]


def test_duplicate_registration_raises() -> None:
    registry = Registry("thing", "Thing: () → int.", "components.generators")
    registry.register("a")(lambda: 1)
    with pytest.raises(KeyError, match="already registered"):
        registry.register("a")(lambda: 2)


def test_unknown_name_lists_sorted_valid_names() -> None:
    registry = Registry("thing", "Thing: () → int.", "components.generators")
    for name in ("zeta", "alpha", "mid"):
        registry.register(name)(lambda: 0)
    with pytest.raises(ConfigError, match=r"unknown thing 'nope'; valid names: alpha, mid, zeta"):
        registry.create("nope")
    assert registry.names("m*") == ["mid"]
    assert registry.create("alpha") == 0


@pytest.mark.parametrize("registry", ALL, ids=lambda r: r.kind)
def test_every_registry_states_its_contract(registry: Registry) -> None:
    assert registry.__doc__ and "→" in registry.__doc__
    assert registry.names() == sorted(registry.names())


@pytest.mark.parametrize("name", SOURCES.names())
def test_sources_implement_the_source_contract(name: str) -> None:
    source = SOURCES.create(name)
    for method in ("plan", "build_shard", "map_layers"):
        assert callable(getattr(source, method))
