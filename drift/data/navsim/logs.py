"""OpenScene log pickles and NAVSIM scene filters: load, check, cut into scene windows.

A log pickle is a list of per-frame dicts at 2 Hz (navsim.md §1.2); a scene filter is NAVSIM's
``SceneFilter`` YAML (navsim.md §1.3, §1.7). Windows follow ``dataloader.py::filter_scenes``:
``frames[i : i + 14]`` for i = 0, interval, …; short windows dropped; with ``has_route`` a
window whose current frame (index 3) has no ``roadblock_ids`` is dropped; with ``tokens`` only
windows whose current-frame token is listed are kept.
"""

from __future__ import annotations

import importlib
import io
import pickle
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml

from drift.data.navsim.formats import READ_KEYS
from drift.data.navsim.pickles import NUMPY_1X_GLOBALS
from drift.data.scene import CURRENT_FRAME, NUM_FUTURE_FRAMES, NUM_HISTORY_FRAMES
from drift.errors import CacheError, DriftError


@dataclass(frozen=True)
class SceneFilter:
    """NAVSIM's SceneFilter fields (navsim.md §1.3); defaults are NAVSIM's."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None  # None: num_frames, non-overlapping windows
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: frozenset[str] | None = None

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def interval(self) -> int:
        return self.frame_interval or self.num_frames


FILTER_FIELDS = ("num_history_frames", "num_future_frames", "frame_interval", "has_route")
FILTER_FIELDS += ("max_scenes", "log_names", "tokens")


@lru_cache(maxsize=4)
def load_filter(path: str) -> SceneFilter:
    """Read a NAVSIM scene-filter YAML (e.g. ``navtest.yaml``); one-line errors name the file."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise DriftError(
            f"{p}: no such scene-filter file (give NAVSIM's e.g. navtest.yaml)"
        ) from None
    except (OSError, yaml.YAMLError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DriftError(f"{p}: not a readable scene-filter YAML ({first})") from None
    if not isinstance(data, dict):
        raise DriftError(f"{p}: a scene filter is a mapping of SceneFilter fields")
    unknown = sorted(k for k in data if not k.startswith("_") and k not in FILTER_FIELDS)
    # [v2] fields of synthetic scenes (navsim.md §1.3) are accepted when empty
    v2 = {"include_synthetic_scenes", "synthetic_scene_tokens", "reactive_synthetic_initial_tokens"}
    v2 |= {"non_reactive_synthetic_initial_tokens", "reactive_all_mapping"}
    unknown = [k for k in unknown if k not in v2 or data[k]]
    if unknown:
        raise DriftError(
            f"{p}: unsupported scene-filter field(s) {', '.join(unknown)} "
            f"(known: {', '.join(FILTER_FIELDS)}; synthetic two-stage scenes are not supported)"
        )
    fields = {k: data[k] for k in FILTER_FIELDS if k in data}
    filt = SceneFilter(
        **{k: v for k, v in fields.items() if k not in ("log_names", "tokens")},
        log_names=tuple(str(n) for n in fields["log_names"]) if fields.get("log_names") else None,
        tokens=frozenset(str(t) for t in fields["tokens"]) if fields.get("tokens") else None,
    )
    if (filt.num_history_frames, filt.num_future_frames) != (
        NUM_HISTORY_FRAMES,
        NUM_FUTURE_FRAMES,
    ):
        raise DriftError(
            f"{p}: {filt.num_history_frames} history + {filt.num_future_frames} future frames; "
            f"the scene cache holds NAVSIM's standard v1 scene ({NUM_HISTORY_FRAMES} + "
            f"{NUM_FUTURE_FRAMES}, navsim.md §1.3)"
        )
    if filt.max_scenes is not None:
        raise DriftError(
            f"{p}: max_scenes={filt.max_scenes} is not supported (its result depends on the "
            "order a sequential loader visits the logs); list the tokens to keep instead"
        )
    return filt


def write_filter(path: Path, tokens: list[str], log_names: list[str]) -> None:
    """A NAVSIM SceneFilter YAML listing ``tokens`` (navtest-style: interval 1, has_route)."""
    from drift.data.atomic import atomic_write_bytes

    data: dict[str, Any] = {
        "_target_": "navsim.common.dataclasses.SceneFilter",  # navsim.md §1.3
        "_convert_": "all",
        "num_history_frames": NUM_HISTORY_FRAMES,
        "num_future_frames": NUM_FUTURE_FRAMES,
        "frame_interval": 1,
        "has_route": True,
        "max_scenes": None,
        "log_names": list(log_names),
        "tokens": list(tokens),
    }
    atomic_write_bytes(path, yaml.safe_dump(data, sort_keys=False).encode())


# every global a log pickle may name (ARCHITECTURE.md "Trust boundaries": logs are data): the
# NumPy 1.x paths NAVSIM's own logs and drift's exporter write (pickles.NUMPY_1X_GLOBALS), their
# NumPy 2 twins, protocol 5's array rebuilder, and builtins that build containers or bytes
_LOG_GLOBALS = frozenset(
    {
        *NUMPY_1X_GLOBALS,
        *((m.replace("numpy.core", "numpy._core"), n) for m, n in NUMPY_1X_GLOBALS),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("_codecs", "encode"),  # bytes in protocols 0-2
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "bytearray"),
        ("collections", "OrderedDict"),
    }
)


class RefusedGlobal(pickle.UnpicklingError):
    """A log pickle named a global outside the allow-list."""


class _LogUnpickler(pickle.Unpickler):
    """Resolves only :data:`_LOG_GLOBALS`; any other global (``os.system``, a class) is refused
    before it is imported, so loading a log never runs code from it."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _LOG_GLOBALS:
            raise RefusedGlobal(f"{module}.{name}")
        if module.startswith("numpy.core") or module.startswith("numpy._core"):
            # NumPy 2 has numpy._core; numpy.core is its deprecated alias (NumPy 1.x: the only)
            tail = module.split(".", 2)[2]
            for base in ("numpy._core", "numpy.core"):
                try:
                    return getattr(importlib.import_module(f"{base}.{tail}"), name)
                except (ImportError, AttributeError):
                    continue
        return super().find_class(module, name)


def load_log(path: Path) -> list[dict]:
    """The frames of one log pickle, each checked for the keys NAVSIM reads (navsim.md §1.2).

    The pickle goes through a restricted unpickler (NumPy arrays and plain containers only)."""
    try:
        data = Path(path).read_bytes()
        frames = _LogUnpickler(io.BytesIO(data)).load()
    except FileNotFoundError:
        raise CacheError(f"{path}: log pickle missing") from None
    except RefusedGlobal as exc:
        raise CacheError(
            f"{path}: refers to {exc}, which an OpenScene log never holds (numpy arrays and "
            "plain data only), so it is refused unread; re-download the log"
        ) from None
    except Exception as exc:  # truncated or not a pickle at all
        raise CacheError(
            f"{path}: unreadable log pickle ({type(exc).__name__}: {exc}); re-download it"
        ) from None
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise CacheError(f"{path}: a log pickle holds a list of per-frame dicts (navsim.md §1.2)")
    for i, frame in enumerate(frames):
        missing = [k for k in READ_KEYS if k not in frame]
        if missing:
            raise CacheError(f"{path}: frame {i} lacks key(s) {', '.join(missing)}")
    return frames


def scene_windows(frames: list[dict], filt: SceneFilter) -> list[int]:
    """Start indices of the windows the filter keeps (navsim.md §1.3), in log order."""
    starts = []
    for start in range(0, len(frames), filt.interval):
        window = frames[start : start + filt.num_frames]
        if len(window) < filt.num_frames:
            continue
        current = window[CURRENT_FRAME]
        if filt.has_route and len(current["roadblock_ids"]) == 0:
            continue
        if filt.tokens is not None and str(current["token"]) not in filt.tokens:
            continue
        starts.append(start)
    return starts
