"""Ray: join the cluster of ``executor.ray.address`` (or ``RAY_ADDRESS``), or start a local
instance for one command, and shut it down after."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from typing import Any

from drift.errors import ConfigError, DriftError

# environment the tasks need as the driver has it (the derived-data cache, thread counts): a
# worker on another node does not inherit this process's environment
PASSED_PREFIXES = ("DRIFT_", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def address(ray_cfg: Any) -> str:
    """The cluster to join: ``executor.ray.address``, else ``RAY_ADDRESS``, else "local"."""
    return str(ray_cfg.address) or os.environ.get("RAY_ADDRESS", "") or "local"


@contextlib.contextmanager
def ray_session(ray_cfg: Any) -> Iterator[Any]:
    """``ray`` connected for the block (a session already open, e.g. a test's, is reused and
    left open)."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs ray: pip install 'ray[default]'") from None
    if ray.is_initialized():
        yield ray
        return
    env = {k: v for k, v in os.environ.items() if k.startswith(PASSED_PREFIXES)}
    where = address(ray_cfg)
    kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env}, "logging_level": logging.WARNING,
                              "log_to_driver": True, "include_dashboard": False}  # fmt: skip
    try:
        # "local": a new instance for this command, not a `ray start` cluster ray.init() would
        # join on its own (Ray's docs: address="local" always starts one)
        ray.init(address=where, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DriftError(
            f"ray: cannot connect to {where!r} ({line}); start the cluster (ray start --head) "
            "or set executor.ray.address / RAY_ADDRESS"
        ) from None
    try:
        yield ray
    finally:
        ray.shutdown()
