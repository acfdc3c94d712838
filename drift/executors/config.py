"""``executor.*``: where the work of a command runs (issue 17). Execution only: left out of
config hashes (drift/config.py EXECUTION_ONLY), so the same cell run locally, on SLURM or on Ray
shares its training run and gives the same files.

- ``local`` (default): today's behaviour, worker processes on this host (``--workers``,
  ``--jobs``).
- ``slurm``: through submitit (https://github.com/facebookincubator/submitit). A grid cell or
  a sweep trial is one job with the resources of :class:`SlurmConfig`; a cell whose model
  another cell trains depends on that job (``afterok``); data-parallel work (build shards, prior
  and scoring chunks) is one job array. ``cluster`` is submitit's ``AutoExecutor(cluster=…)``:
  ``slurm`` on a cluster, ``local`` runs the same jobs as local processes (the tests' stand-in).
- ``ray``: tasks on a Ray cluster (https://docs.ray.io), ``ray.init(address=…)`` from
  ``executor.ray.address`` or ``RAY_ADDRESS``; a grid cell waits on its training cell's task.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drift.ranges import COUNT, NONNEG, NONNEG_COUNT, POSITIVE, one_of, ranged

KINDS = ("local", "slurm", "ray")


@dataclass
class SlurmConfig:
    """One job's resources (sbatch options through submitit's parameters)."""

    # submitit AutoExecutor's cluster: "slurm" submits with sbatch; "local" runs each job as a
    # local process with the same pickled function (tests, a workstation)
    cluster: str = one_of("slurm", ("slurm", "local"))
    partition: str = ""  # sbatch --partition ("" : the cluster's default)
    account: str = ""  # sbatch --account
    qos: str = ""  # sbatch --qos
    nodes: int = ranged(1, COUNT)  # a cell training with train.num_nodes > 1 asks for those
    # GPUs per node; a cell's tasks per node are its train.devices (one Lightning DDP rank each,
    # Lightning reads SLURM's environment)
    gpus_per_node: int = ranged(0, NONNEG_COUNT)
    cpus_per_task: int = ranged(2, COUNT)
    mem_gb: int = ranged(8, COUNT)
    time_min: int = ranged(60, COUNT)  # a job past it checkpoints and requeues (submitit)
    # extra "#SBATCH" lines, e.g. ["--constraint=a100", "--exclusive"]
    additional: list[str] = field(default_factory=list)
    # requeues after a time-out or preemption (submitit's max_num_timeout)
    max_requeues: int = ranged(3, NONNEG_COUNT)
    # a job that fails otherwise (killed, node failure) is submitted again this many times
    max_resubmits: int = ranged(2, NONNEG_COUNT)
    poll_s: float = ranged(10.0, POSITIVE)  # how often drift-ablate reads its jobs' states
    # pickles and logs of data-parallel job arrays, on storage the compute nodes share (a grid
    # cell's job keeps its own in <cell>/slurm/)
    folder: str = "runs/_slurm"
    # a job array (build shards, prior / scoring chunks) runs at most this many tasks at once
    # (sbatch --array=…%N); each array task is single-process CPU work (SUMO and the renderer,
    # the scorer): these resources, no GPU, not a training cell's
    array_parallelism: int = ranged(64, COUNT)
    array_cpus_per_task: int = ranged(1, COUNT)
    array_mem_gb: int = ranged(4, COUNT)


@dataclass
class RayConfig:
    # "" : RAY_ADDRESS, else a local Ray instance started for the command ("local")
    address: str = ""
    num_cpus: float = ranged(1.0, POSITIVE)  # per task: a shard, a chunk, a grid cell
    num_gpus: float = ranged(0.0, NONNEG)  # per grid cell or sweep trial (data tasks use none)
    max_retries: int = ranged(2, NONNEG_COUNT)  # a task whose worker died runs again (Ray)


@dataclass
class ExecutorConfig:
    kind: str = one_of("local", KINDS)
    slurm: SlurmConfig = field(default_factory=SlurmConfig)
    ray: RayConfig = field(default_factory=RayConfig)
