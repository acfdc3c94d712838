"""SLURM through submitit: the executor of one kind of job, built from ``executor.slurm``.

submitit pickles the function and its arguments into ``folder``, writes the sbatch script,
submits it, and in the job runs the function and pickles its result; a job that reaches its
time limit or is preempted gets SIGUSR2 ``signal_delay_s`` before, calls the callable's
``checkpoint()`` and requeues itself, up to ``max_requeues`` times (submitit's
``Checkpointable``). ``executor.slurm.cluster=local`` runs the same jobs as local processes
(submitit's LocalExecutor), which the tests use in place of a cluster.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drift.errors import ConfigError

SIGNAL_DELAY_S = 120  # SIGUSR2 this long before the time limit: an epoch checkpoint fits


def additional_parameters(lines: list[str]) -> dict[str, Any]:
    """``["--constraint=a100", "--exclusive"]`` → submitit's ``additional_parameters``
    (``#SBATCH --constraint=a100``, ``#SBATCH --exclusive``)."""
    out: dict[str, Any] = {}
    for line in lines:
        text = str(line).strip()
        if not text.startswith("--") or len(text) < 3:
            raise ConfigError(
                f"executor.slurm.additional: {line!r} is not an sbatch option; write it as "
                "--name=value or --flag, e.g. --constraint=a100"
            )
        key, sep, value = text[2:].partition("=")
        out[key] = value if sep else True
    return out


def job_parameters(
    slurm: Any,
    name: str,
    tasks_per_node: int = 1,
    nodes: int | None = None,
    gpus_per_node: int | None = None,
    dependency: list[str] | None = None,
    cpus_per_task: int | None = None,
    mem_gb: int | None = None,
) -> dict[str, Any]:
    """submitit ``AutoExecutor.update_parameters`` keywords of one job (``slurm``: the
    ``executor.slurm`` section). ``dependency``: job ids this job starts after (``afterok``)."""
    params: dict[str, Any] = {
        "name": name,
        "timeout_min": int(slurm.time_min),
        "mem_gb": int(mem_gb if mem_gb is not None else slurm.mem_gb),
        "nodes": int(nodes if nodes is not None else slurm.nodes),
        "cpus_per_task": int(cpus_per_task if cpus_per_task is not None else slurm.cpus_per_task),
        "gpus_per_node": int(gpus_per_node if gpus_per_node is not None else slurm.gpus_per_node),
        "tasks_per_node": int(tasks_per_node),
        "slurm_signal_delay_s": SIGNAL_DELAY_S,
        "slurm_array_parallelism": int(slurm.array_parallelism),
    }
    for key in ("partition", "account", "qos"):
        if str(slurm[key]):
            params[f"slurm_{key}"] = str(slurm[key])
    extra = additional_parameters(list(slurm.additional))
    if extra:
        params["slurm_additional_parameters"] = extra
    if dependency:
        params["slurm_dependency"] = "afterok:" + ":".join(str(d) for d in dependency)
    return params


def make_executor(slurm: Any, folder: str | Path, **job: Any) -> Any:
    """A submitit executor on ``folder`` (its pickles and logs) with :func:`job_parameters`."""
    try:
        import submitit
    except ImportError:  # pragma: no cover - submitit is a dependency
        raise ConfigError("--executor slurm needs submitit: pip install submitit") from None
    cluster = str(slurm.cluster)
    try:
        executor = submitit.AutoExecutor(
            folder=str(folder), cluster=cluster, slurm_max_num_timeout=int(slurm.max_requeues)
        )
    except RuntimeError as exc:  # submitit: 'Could not detect "srun", are you indeed on a slurm…'
        raise ConfigError(
            f"--executor slurm: no SLURM on this machine ({str(exc).strip()}); run it on the "
            "cluster's login node, or --set executor.slurm.cluster=local to run the jobs as "
            "local processes"
        ) from None
    params = job_parameters(slurm, **job)
    if cluster != "slurm":  # the local stand-in takes the generic keywords only
        params = {k: v for k, v in params.items() if not k.startswith("slurm_")}
        params["nodes"] = 1
    executor.update_parameters(**params)
    return executor
