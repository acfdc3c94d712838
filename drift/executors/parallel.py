"""Data-parallel work on the active executor: build shards, prior chunks, scoring chunks.

:func:`parallel_map` runs ``fn(*call)`` for every call and yields ``(index, result)`` as each
finishes; every item is its own seeded, self-contained job writing atomically to shared storage
(as the local pools always did), so where it runs changes no byte of the output:

- ``local``: a spawn pool of ``workers`` processes that stops with its parent
  (drift/data/workers.py), or in this process when ``workers`` is 1;
- ``ray``: one Ray task per item (``executor.ray.num_cpus`` each; the cluster's resources bound
  how many run at once, ``workers`` is not used);
- ``slurm``: one submitit job array (``executor.slurm.array_cpus_per_task`` and
  ``array_mem_gb`` per array task, no GPU, at most ``array_parallelism`` at once).

``initializer(*initargs)`` runs once per worker process before its first item (a pool's
initializer; on Ray once per worker process and initializer; on SLURM once per array task).
The executor is chosen for a block with :func:`using` (the CLIs' ``--executor``); code that
runs inside a grid cell's job or a Ray task sees ``local``, the default.
"""

from __future__ import annotations

import contextlib
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from drift.errors import DriftError
from drift.executors.config import ExecutorConfig

_ACTIVE: list[Any] = []  # a stack: the innermost ``using`` block's executor config


@contextlib.contextmanager
def using(executor: Any) -> Iterator[None]:
    """Run the data-parallel work of the block on ``executor`` (an ``executor.*`` section)."""
    _ACTIVE.append(executor)
    try:
        yield
    finally:
        _ACTIVE.pop()


def active() -> Any:
    """The executor config of the innermost :func:`using` block (``local`` outside one)."""
    if _ACTIVE:
        return _ACTIVE[-1]
    from omegaconf import OmegaConf

    return OmegaConf.structured(ExecutorConfig())


def parallel_map(
    fn: Callable[..., Any],
    calls: Sequence[tuple],
    workers: int = 1,
    initializer: Callable[..., Any] | None = None,
    initargs: tuple = (),
    name: str = "drift",
) -> Iterator[tuple[int, Any]]:
    """``(i, fn(*calls[i]))`` for every call, in the order they finish. ``fn`` and
    ``initializer``: module-level functions (they travel by name). ``name``: the jobs' name."""
    kind = str(active().kind)
    if kind == "ray":
        yield from _ray_map(fn, calls, initializer, initargs)
    elif kind == "slurm":
        yield from _slurm_map(fn, calls, initializer, initargs, name)
    else:
        yield from _local_map(fn, calls, workers, initializer, initargs)


def _local_map(fn, calls, workers, initializer, initargs) -> Iterator[tuple[int, Any]]:  # noqa: ANN001
    from concurrent.futures import FIRST_COMPLETED, wait

    from drift.data.workers import worker_pool

    if workers <= 1 or len(calls) <= 1:
        if initializer is not None:
            initializer(*initargs)
        for i, call in enumerate(calls):
            yield i, fn(*call)
        return
    with worker_pool(min(workers, len(calls)), initializer, initargs) as pool:
        futures = {pool.submit(fn, *call): i for i, call in enumerate(calls)}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                yield futures[future], future.result()


# ---- Ray ------------------------------------------------------------------------------------
_INITIALIZED: set[str] = set()  # in a Ray worker process: the initializers already run


def _ray_call(key: str, initializer, initargs, fn, call) -> Any:  # noqa: ANN001
    if initializer is not None and key not in _INITIALIZED:
        initializer(*initargs)
        _INITIALIZED.add(key)
    return fn(*call)


def _ray_map(fn, calls, initializer, initargs) -> Iterator[tuple[int, Any]]:  # noqa: ANN001
    from drift.executors.ray_cluster import ray_session

    ray_cfg = active().ray
    with ray_session(ray_cfg) as ray:
        remote = ray.remote(num_cpus=float(ray_cfg.num_cpus), max_retries=int(ray_cfg.max_retries))(
            _ray_call
        )
        key = uuid.uuid4().hex  # this map's initializer, once per worker process
        shared = ray.put(initargs)  # stored once, not once per task
        refs = {
            remote.remote(key, initializer, shared, fn, call): i for i, call in enumerate(calls)
        }
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    yield refs[ref], _ray_result(ray, ref)
        except BaseException:
            for ref in pending:  # Ctrl-C, an item's error: nothing keeps running
                ray.cancel(ref, force=True)
            raise


def _ray_result(ray: Any, ref: Any) -> Any:
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:  # the item's own error, as a local pool raises it
        cause = exc.as_instanceof_cause()
        if isinstance(cause, DriftError):
            raise DriftError(str(cause).splitlines()[0]) from None
        raise


# ---- SLURM (submitit job array) ----------------------------------------------------------------
def _slurm_call(initializer, initargs, fn, call) -> Any:  # noqa: ANN001
    if initializer is not None:
        initializer(*initargs)
    return fn(*call)


def _slurm_map(fn, calls, initializer, initargs, name) -> Iterator[tuple[int, Any]]:  # noqa: ANN001
    import submitit

    from drift.executors.slurm import make_executor

    slurm = active().slurm
    folder = Path(str(slurm.folder)) / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}" / "%j"
    executor = make_executor(slurm, folder, name=name, gpus_per_node=0, nodes=1,
                             cpus_per_task=int(slurm.array_cpus_per_task),
                             mem_gb=int(slurm.array_mem_gb))  # fmt: skip
    n = len(calls)
    jobs = executor.map_array(_slurm_call, [initializer] * n, [initargs] * n, [fn] * n, list(calls))
    index = {job.job_id: i for i, job in enumerate(jobs)}
    try:
        for job in submitit.helpers.as_completed(jobs, poll_frequency=float(slurm.poll_s)):
            try:
                yield index[job.job_id], job.result()
            except submitit.core.utils.FailedJobError as exc:
                raise DriftError(
                    f"SLURM job {job.job_id} ({name} item {index[job.job_id]}) failed: "
                    f"{str(exc).strip().splitlines()[0]}; its log: {job.paths.stderr}"
                ) from None
    except BaseException:
        for job in jobs:
            if not job.done():
                job.cancel(check=False)
        raise
