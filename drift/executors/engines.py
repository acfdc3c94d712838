"""The engines a grid's cells run on (drift/executors/cells.py drives them): SLURM jobs
through submitit, or Ray tasks. Each gives ``submit`` (a cell's job after others), ``state``
(running, done or failed), ``error`` (one line), ``cancel`` and ``reattach`` (a SLURM job of a
restarted driver)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from drift.errors import DriftError
from drift.executors.cells import CellSpec, run_cell
from drift.experiments.grid.ablate import Task


def _checkpointable() -> type:
    """submitit's Checkpointable around :func:`run_cell`: at a time-out or preemption the job
    requeues itself with the same spec, and the cell resumes (training from its last epoch)."""
    import submitit

    class CellJob(submitit.helpers.Checkpointable):
        def __call__(self, spec: CellSpec) -> str:
            return run_cell(spec)

    return CellJob


@dataclass
class Submitted:
    handle: Any
    job_id: str
    attempt: int
    record: dict = field(default_factory=dict)


class SubmititEngine:
    """SLURM jobs (or submitit's local processes) with afterok dependencies."""

    kind = "slurm"

    def __init__(self, slurm: Any) -> None:
        self.slurm = slurm
        self.cluster = str(slurm.cluster)
        # SLURM holds a dependant until its dependency is done; the local stand-in cannot, so
        # its dependants are submitted when their dependencies have finished
        self.eager = self.cluster == "slurm"
        self.detached = self.cluster == "slurm"  # its jobs outlive the driver
        self.job_class = _checkpointable()

    def submit(self, task: Task, spec: CellSpec, after: list[Submitted]) -> tuple[Any, str, dict]:
        from drift.executors.slurm import make_executor

        cfg = task.cfg
        devices = int(cfg.train.devices) if cfg is not None else 1
        nodes = int(cfg.train.num_nodes) if cfg is not None else 1
        gpus = int(self.slurm.gpus_per_node)
        if cfg is not None and devices > 1 and gpus and gpus < devices:
            raise DriftError(
                f"cell {task.cell.name!r}: train.devices={devices} but "
                f"executor.slurm.gpus_per_node={gpus}; ask for as many GPUs as DDP ranks"
            )
        name = f"{task.cell.name}-s{task.seed}"
        executor = make_executor(
            self.slurm, task.root / "slurm" / "%j", name=name, tasks_per_node=devices,
            nodes=nodes, dependency=[s.job_id for s in after] or None,
        )  # fmt: skip
        job = executor.submit(self.job_class(), spec)
        record = {"stdout": str(job.paths.stdout), "stderr": str(job.paths.stderr)}
        return job, str(job.job_id), record

    @staticmethod
    def state(job: Any) -> str:
        """running, done or failed."""
        if not job.done():
            return "running"
        try:
            job.result()
        except Exception:  # the job's own error, a killed process, a node failure
            return "failed"
        return "done"

    @staticmethod
    def error(job: Any) -> str:
        """One line: a Python error's last traceback line; a job that died without a result
        (killed, node failure) submitit's first line, which names its state."""
        import submitit

        try:
            job.result()
        except submitit.core.utils.FailedJobError as exc:
            lines = [line for line in str(exc).splitlines() if line.strip()]
            return lines[-1].strip() if lines else type(exc).__name__
        except Exception as exc:  # "Job N (task: 0) with path P\nhas not produced any output
            # (state: S)\nError stream produced: ...": the first two lines say what happened
            lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
            return " ".join(lines[:2]) if lines else type(exc).__name__
        return ""

    @staticmethod
    def cancel(job: Any) -> None:
        job.cancel(check=False)

    def reattach(self, record: dict, task: Task) -> Any | None:
        """The SLURM job of a record still queued or running (a restarted driver), or None."""
        if self.cluster != "slurm" or record.get("executor") != "slurm":
            return None
        import submitit

        job = submitit.SlurmJob(folder=task.root / "slurm" / "%j", job_id=record["job_id"])
        return job if job.state in ("PENDING", "RUNNING", "REQUEUED", "CONFIGURING") else None


class RayEngine:
    """Ray tasks; a dependant takes its dependencies' results as arguments (Ray runs it after
    them). Ray itself retries a task whose worker process died."""

    kind = "ray"
    eager = True
    detached = False  # tasks end with the driver

    def __init__(self, ray_module: Any, ray_cfg: Any) -> None:
        self.ray = ray_module
        self.remote = ray_module.remote(
            num_cpus=float(ray_cfg.num_cpus), num_gpus=float(ray_cfg.num_gpus),
            max_retries=int(ray_cfg.max_retries), retry_exceptions=False,
        )(_ray_cell)  # fmt: skip

    def submit(self, task: Task, spec: CellSpec, after: list[Submitted]) -> tuple[Any, str, dict]:
        ref = self.remote.options(name=f"{task.cell.name}-s{task.seed}").remote(
            spec, *[s.handle for s in after]
        )
        return ref, ref.hex(), {}

    def state(self, ref: Any) -> str:
        return ray_task_state(self.ray, ref)

    def error(self, ref: Any) -> str:
        try:
            self.ray.get(ref)
        except Exception as exc:
            text = str(exc).strip()
            return text.splitlines()[-1] if text else type(exc).__name__
        return ""

    def cancel(self, ref: Any) -> None:
        self.ray.cancel(ref, force=True)

    def reattach(self, record: dict, task: Task) -> None:
        return None  # a Ray task ends with its driver


def ray_task_state(ray: Any, ref: Any) -> str:
    """running, done or failed, of a Ray task's result ``ref`` (without waiting)."""
    ready, _ = ray.wait([ref], timeout=0)
    if not ready:
        return "running"
    try:
        ray.get(ref)
    except Exception:
        return "failed"
    return "done"


def _ray_cell(spec: CellSpec, *upstream: str) -> str:
    return run_cell(spec)
