from __future__ import annotations

import inspect
from typing import Protocol, get_type_hints

import numpy as np
import pytest

from drift.errors import ConfigError
from drift.registry import (
    AGGREGATORS,
    ALL_REGISTRIES,
    PLANNERS,
    PROTOCOLS,
    SOURCES,
    Registry,
)

ALL = list(ALL_REGISTRIES)
ENTRIES = [(r.kind, name) for r in ALL for name in r.names()]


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
def test_every_registry_has_a_protocol_and_entries(registry: Registry) -> None:
    protocol = PROTOCOLS[registry.kind]
    assert issubclass(type(protocol), type(Protocol)) and protocol.__doc__
    assert registry.__doc__ and "→" in registry.__doc__
    assert registry.names(), f"no {registry.kind} registered"


def contract_problems(protocol: type, entry: object) -> list[str]:
    """What ``entry`` (a registered class) lacks of ``protocol``: an attribute, a method, or a
    method whose leading parameters are not the protocol's, in its order."""
    problems = []
    for attribute in get_type_hints(protocol):
        if not hasattr(entry, attribute):
            problems.append(f"no class attribute {attribute}")
    for name, member in vars(protocol).items():
        if (
            name.startswith("_")
            and name != "__call__"
            or not callable(getattr(member, "__func__", member))
        ):
            continue
        if not callable(getattr(entry, name, None)):
            problems.append(f"no method {name}")
            continue
        want = list(inspect.signature(getattr(member, "__func__", member)).parameters)[1:]
        got = list(inspect.signature(getattr(entry, name)).parameters)
        got = got[1:] if got and got[0] in ("self", "cls") else got
        if got[: len(want)] != want:
            problems.append(f"{name}{tuple(got)} is not {name}{tuple(want)}")
    return problems


@pytest.mark.parametrize(("kind", "name"), ENTRIES, ids=lambda v: str(v))
def test_every_registered_name_meets_its_protocol(kind: str, name: str) -> None:
    registry = next(r for r in ALL if r.kind == kind)
    assert contract_problems(PROTOCOLS[kind], registry.get(name)) == []


def test_the_contract_check_fails_on_a_wrong_entry() -> None:
    """The check above can fail: an aggregator with its arguments in another order, or without
    the capability attribute, is reported."""

    class Swapped:
        needs_proposals = False

        def forward(self, h, scene_tokens, alpha, nav, ego, proposals):  # noqa: ANN001, ANN201
            return h

        @classmethod
        def tiny_kwargs(cls) -> dict:
            return {}

    class Bare:
        def forward(self, h, alpha, scene_tokens, nav, ego, proposals):  # noqa: ANN001, ANN201
            return h

    protocol = PROTOCOLS["aggregator"]
    assert any("forward" in p for p in contract_problems(protocol, Swapped))
    assert contract_problems(protocol, Bare) == [
        "no class attribute needs_proposals", "no method tiny_kwargs",
    ]  # fmt: skip


def test_planners_registry_names_drift_and_ego_mlp() -> None:
    assert PLANNERS.names() == ["drift", "ego_mlp"]
    assert PLANNERS.get("drift").proposes and not PLANNERS.get("ego_mlp").proposes


def test_the_aggregator_contract_is_the_planner_call() -> None:
    """The AGGREGATORS docstring and protocol name the arguments in the order
    drift/model/planner.py passes them: recorded from a real planner forward."""
    import torch

    from drift.config import load_config
    from drift.model.build import build_model
    from drift.model.pca import TrajectoryPCA

    cfg = load_config("smoke")
    rng = np.random.default_rng(0)
    model = build_model(cfg, TrajectoryPCA.fit(rng.normal(size=(40, 8, 2)) * 3.0))
    seen = {}

    def record(module, args, kwargs) -> None:  # noqa: ANN001
        names = list(inspect.signature(module.forward).parameters)
        seen.update(zip(names, args, strict=False))

    model.aggregator.register_forward_pre_hook(record, with_kwargs=True)
    b, k = 2, 5
    height, width = 32, int(cfg.data.image_width)
    batch = {"frames": torch.rand(b, 4, 3, height, width), "command": torch.eye(4)[:b],
             "ego": torch.zeros(b, 4)}  # fmt: skip
    with torch.no_grad():
        model.propose(batch, alpha=torch.full((b, k), 0.5))
    dim = int(cfg.model.dim)
    assert seen["h"].shape == (b, k, dim) and seen["alpha"].shape == (b, k)
    assert seen["scene_tokens"].shape[::2] == (b, dim)
    assert seen["nav"].shape == seen["ego"].shape == (b, dim)
    assert seen["proposals"].shape == (b, k, 8, 2)
    order = list(inspect.signature(PROTOCOLS["aggregator"].forward).parameters)[1:]
    assert list(seen) == order
    doc = AGGREGATORS.__doc__
    positions = [
        doc.index(word) for word in ("h (", "alpha (", "scene tokens", "nav", "ego", "p (")
    ]
    assert positions == sorted(positions), doc


@pytest.mark.parametrize("name", SOURCES.names())
def test_sources_implement_the_source_contract(name: str) -> None:
    source = SOURCES.create(name)
    for method in ("plan", "build_shard", "map_layers"):
        assert callable(getattr(source, method))
