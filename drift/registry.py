"""The one Registry class and its instances (timm's decorator style, mmengine's strictness).

``register(name)`` raises on a duplicate; ``create(name, ...)`` and ``get(name)`` raise on an
unknown name with the sorted list of valid names. Registries are filled by the modules in
``components/`` (and ``drift.data`` for sources); :func:`load_components` imports them all.
"""

from __future__ import annotations

import fnmatch
import importlib
import importlib.metadata
import pkgutil
from collections.abc import Callable
from typing import Any

from drift.errors import ConfigError


class Registry:
    """A strict name → factory table whose docstring states the call contract."""

    def __init__(self, kind: str, contract: str, package: str) -> None:
        self.kind = kind
        self.__doc__ = contract
        self.package = package  # where the entries live; imported on first lookup
        self._entries: dict[str, Callable[..., Any]] = {}
        self._configs: dict[str, type] = {}  # name → the plug-in's config dataclass (losses)
        self._loaded = False

    def _load(self) -> None:
        """Import every module of this registry's package once, so that their decorators run
        (only this registry's: looking up a source never imports torch)."""
        if self._loaded:
            return
        self._loaded = True
        package = importlib.import_module(self.package)
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{self.package}."):
            importlib.import_module(info.name)
        # plug-in packages outside components/: installed distributions that name a module in
        # the entry point group "drift.<package's last part>" (drift.losses, drift.generators,
        # ...), imported here by module name; a config or grid file never names a module
        for entry in importlib.metadata.entry_points(group=self.entry_point_group):
            importlib.import_module(entry.module)

    @property
    def entry_point_group(self) -> str:
        """``drift.losses`` for LOSSES: where an installed plug-in package lists its modules."""
        return f"drift.{self.package.rsplit('.', 1)[-1]}"

    def register(
        self, name: str, config: type | None = None
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: ``@ENCODERS.register("cnn")`` on a class or factory function;
        ``config``: the plug-in's config dataclass (every loss has one: drift/config.py puts it
        in the schema as ``losses.<name>``)."""

        def decorator(factory: Callable[..., Any]) -> Callable[..., Any]:
            if name in self._entries:
                raise KeyError(f"{self.kind} {name!r} is already registered")
            self._entries[name] = factory
            if config is not None:
                self._configs[name] = config
            return factory

        return decorator

    def get(self, name: str) -> Callable[..., Any]:
        self._load()
        if name not in self._entries:
            valid = ", ".join(self.names()) or "(none registered)"
            raise ConfigError(f"unknown {self.kind} {name!r}; valid names: {valid}")
        return self._entries[name]

    def create(self, name: str, *args: Any, **kwargs: Any) -> Any:
        return self.get(name)(*args, **kwargs)

    def configs(self) -> dict[str, type]:
        """name → config dataclass of the entries registered with one, in registration order."""
        self._load()
        return dict(self._configs)

    def names(self, pattern: str = "*") -> list[str]:
        """Sorted registered names, optionally filtered by a wildcard (``"vjepa*"``)."""
        self._load()
        return sorted(n for n in self._entries if fnmatch.fnmatch(n, pattern))

    def __contains__(self, name: str) -> bool:
        self._load()
        return name in self._entries

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {sorted(self._entries)})"


ENCODERS = Registry(
    "encoder",
    "Encoder: camera history (B, 4, 3, H, W) float → scene tokens (B, S, D).",
    "components.encoders",
)
GENERATORS = Registry(
    "generator",
    "Generator: (scene tokens (B, S, D), nav token (B, D), ego token (B, D), alpha per proposal "
    "(B, K)) → hidden proposal features h (B, K, D), PCA coefficients x (B, K, d), decoded "
    "positions p (B, K, 8, 2).",
    "components.generators",
)
AGGREGATORS = Registry(
    "aggregator",
    "Aggregator: (h (B, K, D), x (B, K, d), p (B, K, 8, 2), alpha (B, K), scene tokens (B, S, D), "
    "nav and ego tokens) → final trajectory (B, 8, 3) rear-axle local poses.",
    "components.aggregators",
)
LOSSES = Registry(
    "loss",
    "Loss: (model outputs, batch) → scalar tensor plus a dict of logged floats.",
    "components.losses",
)
AGENTS = Registry(
    "agent",
    "Agent: scene → planned trajectory (8, 3) float32, local rear-axle poses at 0.5 … 4.0 s.",
    "components.agents",
)
SOURCES = Registry(
    "source",
    "Source: (split, n scenes, seed, source config) → a build plan of shards; each shard job "
    "returns a list of Scene records and their camera frames (n, 4, H, W, 3) uint8.",
    "drift.data.sources",
)

ALL_REGISTRIES = (ENCODERS, GENERATORS, AGGREGATORS, LOSSES, AGENTS, SOURCES)


def load_components() -> None:
    """Import every registry's package (tests and listings)."""
    for registry in ALL_REGISTRIES:
        registry._load()
