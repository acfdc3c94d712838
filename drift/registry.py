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
from typing import Any, ClassVar, Protocol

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
    "Encoder: its batch input batch[reads] (camera history 'frames' (B, 4, 3, H, W) float, or "
    "the privileged 'bev' raster (B, C, H, W) float) → scene tokens (B, S, D).",
    "components.encoders",
)
GENERATORS = Registry(
    "generator",
    "Generator: (scene tokens (B, S, D), nav token (B, D), ego token (B, D), alpha per proposal "
    "(B, K), noise or None) → {'h': hidden proposal features (B, K, D), 'x': PCA coefficients "
    "(B, K, d) or None, 'p': decoded positions (B, K, 8, 2) or None, 'alpha': the α per "
    "proposal (B, K) the aggregator groups by}.",
    "components.generators",
)
AGGREGATORS = Registry(
    "aggregator",
    "Aggregator: (h (B, K, D), alpha (B, K), scene tokens (B, S, D), nav token (B, D), ego "
    "token (B, D), decoded positions p (B, K, 8, 2) or None) → final trajectory (B, 8, 3) "
    "rear-axle local poses (the call in drift/model/planner.py, DriftPlanner.forward).",
    "components.aggregators",
)
LOSSES = Registry(
    "loss",
    "Loss: (model outputs, batch) → scalar tensor plus a dict of logged floats.",
    "components.losses",
)
PLANNERS = Registry(
    "planner",
    "Planner: a class with from_config(model config, PCA decoder, anchors or None) → module; "
    "forward(batch, alpha (B, K) or None, noise) → {'trajectory' (B, 8, 3), 'h', 'x', 'p', "
    "'alpha'}; propose(batch, alpha=None, noise=None) runs it on its own proposal set, "
    "proposal_alpha(B) → (B, K) or None; inputs(model config) → {batch input: its spec}; class "
    "attributes proposes, loss_weights.",
    "components.planners",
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

ALL_REGISTRIES = (ENCODERS, GENERATORS, AGGREGATORS, LOSSES, PLANNERS, AGENTS, SOURCES)


def load_components() -> None:
    """Import every registry's package (tests and listings)."""
    for registry in ALL_REGISTRIES:
        registry._load()


# ---- call contracts ------------------------------------------------------------------------
# One typing.Protocol per registry: the methods (with their leading parameter names, in order)
# and class attributes every registered entry has. tests/test_registry.py checks every
# registered name against its registry's protocol, and the shapes by calling a tiny instance.
class Encoder(Protocol):
    """batch[reads] → scene tokens (B, S, dim). ``reads``: the batch input it encodes, "frames"
    (B, 4, 3, H, W) float in [0, 1] or "bev" (B, C, H, W) float 0/1 (drift/train/data.py makes
    it). An encoder whose input has parameters has a classmethod ``input_spec(args)`` giving the
    dataset what it needs to make it (``bev``: the raster's BevSpec)."""

    reads: ClassVar[str]

    def forward(self, inputs: Any) -> Any: ...


class Generator(Protocol):
    """See GENERATORS. ``proposal_loss``: the loss that trains its proposals (None: none);
    ``decodes_proposals``: whether ``p`` is not None; ``count_arg``: the constructor argument
    that fixes the number of proposals K (one slot per anchor: ``anchors_count``), or None when
    any K goes through one pass; ``tiny_kwargs()``: arguments of a test-size instance."""

    proposal_loss: ClassVar[str | None]
    decodes_proposals: ClassVar[bool]
    count_arg: ClassVar[str | None]

    def forward(self, scene_tokens: Any, nav: Any, ego: Any, alpha: Any, noise: Any) -> Any: ...

    @classmethod
    def tiny_kwargs(cls) -> dict: ...


class Aggregator(Protocol):
    """See AGGREGATORS. ``needs_proposals``: it reads the decoded positions p (a generator with
    ``decodes_proposals`` false cannot feed it)."""

    needs_proposals: ClassVar[bool]

    def forward(
        self, h: Any, alpha: Any, scene_tokens: Any, nav: Any, ego: Any, proposals: Any
    ) -> Any: ...

    @classmethod
    def tiny_kwargs(cls) -> dict: ...


class Loss(Protocol):
    """(model outputs dict, batch dict) → (scalar tensor, {name: float} to log)."""

    def __call__(self, outputs: dict, batch: dict) -> Any: ...


class Planner(Protocol):
    """See PLANNERS. ``inputs(model_cfg)``: the sensor inputs it reads from a batch, name → the
    spec the dataset makes it with (None: no parameters), e.g. {"frames": None}, {"bev": BevSpec},
    {} for ego_mlp (drift/train/data.py SceneDataset); ``proposes``: it has a proposal set (α per
    proposal, stage 1 trains the generator); ``loss_weights``: fixed loss weights, or None for
    the config's stage weights."""

    proposes: ClassVar[bool]
    loss_weights: ClassVar[dict[str, float] | None]

    @classmethod
    def from_config(cls, model_cfg: Any, pca: Any, anchors: Any) -> Any: ...

    @classmethod
    def inputs(cls, model_cfg: Any) -> dict[str, Any]: ...

    def forward(self, batch: dict, alpha: Any, noise: Any) -> dict: ...

    def propose(self, batch: dict, alpha: Any, noise: Any) -> dict: ...

    def proposal_alpha(self, batch_size: int) -> Any: ...


class Agent(Protocol):
    """scene → (8, 3) float32 local rear-axle poses."""

    def plan(self, scene: Any) -> Any: ...


class Source(Protocol):
    """A scene source: the build plan, one shard's scenes and frames, a map's layers."""

    def plan(self, split: str, count: int, seed: int, image_width: int, config: Any) -> Any: ...

    def build_shard(self, job: Any, keep: Any) -> Any: ...

    def map_layers(self, name: str, config: Any) -> Any: ...


PROTOCOLS: dict[str, type] = {
    "encoder": Encoder,
    "generator": Generator,
    "aggregator": Aggregator,
    "loss": Loss,
    "planner": Planner,
    "agent": Agent,
    "source": Source,
}  # registry kind → its call contract
