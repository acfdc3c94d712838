"""The NAVSIM v1 leaderboard submission pickle (navsim.md §5.2), written and read without NAVSIM.

A submission is ``{"team_name", "authors", "email", "institution", "country / region",
"predictions": [{token: Trajectory}, ...]}``; several dicts are the seeds of one multi-seed
submission and all cover the same tokens. The values are pickled instances of
``navsim.common.dataclasses.Trajectory`` holding a nuPlan ``TrajectorySampling``, so a file is
only read where classes of those module paths import. This module carries shims of both
(dataclasses with the same fields in the same order, hence the same pickled ``__dict__``) under
the official paths, without shipping top-level ``navsim`` / ``nuplan`` packages that would shadow
real installs: where the real classes import, they are written and read instead.

Files are written with pickle protocol 4 (the default of NAVSIM's Python 3.9) and arrays in the
NumPy 1.x layout (``numpy.core.multiarray._reconstruct``, :mod:`drift.data.navsim.pickles`):
NAVSIM pins ``numpy==1.23.4``, which cannot import the ``numpy._core`` path NumPy 2 writes;
NumPy 2 reads both.

Reading never runs code: the unpickler resolves only the two classes and the numpy globals an
array needs, and refuses a file that names anything else.

Over 400 lines because the writer and the reader share the shim classes and must agree on one
pickled layout; keeping them together keeps that contract in one place.
"""

from __future__ import annotations

import functools
import importlib
import importlib.machinery
import io
import math
import pickle
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_bytes
from drift.data.navsim.pickles import dumps
from drift.data.predictions import NUM_POSES, load_predictions, validate
from drift.errors import DriftError

TRAJECTORY_PATH = ("navsim.common.dataclasses", "Trajectory")
SAMPLING_PATH = ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")
# navsim.md §5.2 [v1]: the header keys, in the order run_create_submission_pickle.py writes them
HEADER_KEYS = ("team_name", "authors", "email", "institution", "country / region")
# navsim.md §1.4: Trajectory's default sampling, 8 poses at 0.5 s (0.5 … 4.0 s, t = 0 excluded)
INTERVAL_LENGTH = 0.5
TIME_HORIZON = 4.0
_TOLERANCE = 1e-10  # nuPlan's PROXIMITY_ABS_TOL


@dataclass
class TrajectorySampling:
    """Shim of nuPlan's ``TrajectorySampling``: give two of the three, the third is derived.

    Same fields, order and derivation as the original (``trajectory_sampling.py``), so instances
    pickle to the same state: ``TrajectorySampling(time_horizon=4, interval_length=0.5)`` holds
    ``{"num_poses": 8, "time_horizon": 4.0, "interval_length": 0.5}``.
    """

    num_poses: int | None = None  # poses after the initial state
    time_horizon: float | None = None  # [s]
    interval_length: float | None = None  # [s] between two poses

    def __post_init__(self) -> None:
        # nuPlan treats a falsy value (None or 0) as "not given"
        if self.num_poses and not isinstance(self.num_poses, int):
            raise ValueError(f"num_poses must be an int, got {type(self.num_poses).__name__}")
        if self.time_horizon:
            self.time_horizon = float(self.time_horizon)
        if self.interval_length:
            self.interval_length = float(self.interval_length)
        n, horizon, interval = self.num_poses, self.time_horizon, self.interval_length
        if n and horizon and interval:
            if not math.isclose(n, horizon / interval, abs_tol=_TOLERANCE):
                raise ValueError(
                    f"inconsistent sampling: {n} poses, horizon {horizon} s, interval {interval} s"
                )
        elif n and horizon:
            self.interval_length = horizon / n
        elif n and interval:
            self.time_horizon = n * interval
        elif horizon and interval:
            remainder = math.fmod(horizon, interval)
            if not (
                math.isclose(remainder, 0.0, abs_tol=_TOLERANCE)
                or math.isclose(remainder, interval, abs_tol=_TOLERANCE)
            ):
                raise ValueError(
                    f"time horizon {horizon} s is not a multiple of the interval {interval} s"
                )
            self.num_poses = int(horizon / interval)
        else:
            raise ValueError(
                f"give two of num_poses ({n}), time_horizon ({horizon}), interval_length ({interval})"
            )

    @property
    def step_time(self) -> float:
        return float(self.interval_length)

    def __hash__(self) -> int:
        return hash((self.num_poses, self.time_horizon, self.interval_length))


def _default_sampling() -> TrajectorySampling:
    return TrajectorySampling(time_horizon=TIME_HORIZON, interval_length=INTERVAL_LENGTH)


@dataclass
class Trajectory:
    """Shim of ``navsim.common.dataclasses.Trajectory``: (N, 3) float32 poses (x, y, heading)
    in the local rear-axle frame and their sampling (navsim.md §1.4)."""

    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = field(default_factory=_default_sampling)

    def __post_init__(self) -> None:
        if self.poses.ndim != 2 or self.poses.shape[1] != 3:
            raise ValueError(f"poses must be (N, 3) x, y, heading, got {self.poses.shape}")
        if self.poses.shape[0] != self.trajectory_sampling.num_poses:
            raise ValueError(
                f"{self.poses.shape[0]} poses for a sampling of {self.trajectory_sampling.num_poses}"
            )


# the shims carry the official class paths, so that instances pickle as the originals do
for _shim, (_module, _name) in ((Trajectory, TRAJECTORY_PATH), (TrajectorySampling, SAMPLING_PATH)):
    _shim.__module__, _shim.__qualname__ = _module, _name
_SHIMS = {TRAJECTORY_PATH: Trajectory, SAMPLING_PATH: TrajectorySampling}


@functools.cache
def _real_class(module: str, name: str) -> type | None:
    """The installed NAVSIM / nuPlan class of that path, or None (a shim does not count)."""
    if getattr(sys.modules.get(module), "__drift_shim__", False):
        return None
    try:
        cls = getattr(importlib.import_module(module), name, None)
    except Exception:  # not installed, or installed without its dependencies
        return None
    return cls if isinstance(cls, type) and cls is not _SHIMS[(module, name)] else None


def trajectory_classes() -> tuple[type, type]:
    """(Trajectory, TrajectorySampling): the real classes where they import, else the shims."""
    return (
        _real_class(*TRAJECTORY_PATH) or Trajectory,
        _real_class(*SAMPLING_PATH) or TrajectorySampling,
    )


def install_shims() -> None:
    """Register the shims under their official module paths in ``sys.modules`` where the real
    module does not import, so that plain ``pickle.load`` reads a submission. Idempotent.

    The registered modules are empty packages holding only the shim class; a later
    ``import navsim.<anything else>`` fails as it would without them.
    """
    for path, shim in _SHIMS.items():
        if _real_class(*path) is not None:
            continue
        module_name, class_name = path
        parent = None
        parts = module_name.split(".")
        for i in range(1, len(parts) + 1):
            name = ".".join(parts[:i])
            module = sys.modules.get(name)
            if module is None:
                module = types.ModuleType(name, "drift shim (drift.data.navsim.submission)")
                module.__spec__ = importlib.machinery.ModuleSpec(name, None, is_package=True)
                module.__path__ = []  # a package with nothing else inside
                module.__drift_shim__ = True
                sys.modules[name] = module
                if parent is not None:
                    setattr(parent, parts[i - 1], module)
            parent = module
        setattr(parent, class_name, shim)


# --- writing ----------------------------------------------------------------------------------


def _submission_bytes(submission: dict) -> bytes:
    # the shims under their official paths (no sys.modules entries needed), numpy's arrays under
    # their NumPy 1.x paths (drift.data.navsim.pickles)
    return dumps(submission, {Trajectory: TRAJECTORY_PATH, TrajectorySampling: SAMPLING_PATH})


def write_submission(
    path: str | Path,
    predictions: dict[str, np.ndarray] | list[dict[str, np.ndarray]],
    team_name: str = "",
    authors: str = "",
    email: str = "",
    institution: str = "",
    country: str = "",
) -> None:
    """Write a v1 submission (navsim.md §5.2): ``predictions`` maps token → (8, 3) poses, or is a
    list of such dicts (one per seed, all with the same tokens). Atomic."""
    path = Path(path)
    entries = [predictions] if isinstance(predictions, dict) else list(predictions)
    if not entries:
        raise DriftError(f"{path}: no prediction sets to write")
    trajectory_cls, sampling_cls = trajectory_classes()
    # one sampling object shared by all trajectories, as a NAVSIM agent's self._trajectory_sampling
    sampling = sampling_cls(time_horizon=TIME_HORIZON, interval_length=INTERVAL_LENGTH)
    tokens = {str(t) for t in entries[0]}
    out: list[dict[str, Any]] = []
    for k, entry in enumerate(entries):
        keys = {str(t) for t in entry}
        if keys != tokens:
            other = sorted(keys ^ tokens)[0]
            raise DriftError(
                f"{path}: prediction set {k} covers other tokens than set 0 (first differing "
                f"token {other}); every set of a multi-seed submission covers the same tokens "
                "(navsim.md §5.2)"
            )
        trajectories: dict[str, Any] = {}
        for token, poses in entry.items():
            array = np.array(poses, dtype=np.float32)  # a contiguous copy, not a view
            if array.shape != (NUM_POSES, 3):
                raise DriftError(
                    f"{path}: token {token}: poses have shape {array.shape}, need (8, 3) x, y, "
                    "heading at 0.5 … 4.0 s"
                )
            if not np.isfinite(array).all():
                raise DriftError(f"{path}: token {token}: poses hold NaN or inf")
            trajectories[str(token)] = trajectory_cls(array, sampling)
        out.append(trajectories)
    header = dict(zip(HEADER_KEYS, (team_name, authors, email, institution, country), strict=True))
    atomic_write_bytes(path, _submission_bytes({**header, "predictions": out}))


def submission_from_predictions(npz_path: str | Path, pkl_path: str | Path, **header: str) -> int:
    """Convert a predictions .npz (drift.data.predictions) to a one-set submission pickle;
    ``header``: team_name, authors, email, institution, country. Returns the trajectory count."""
    arrays = load_predictions(npz_path)
    tokens = [str(t) for t in arrays["tokens"]]
    write_submission(pkl_path, dict(zip(tokens, arrays["poses"], strict=True)), **header)
    return len(tokens)


# --- reading ----------------------------------------------------------------------------------

# what a pickled float array needs (protocols 2-5, NumPy 1.x and 2.x paths), and nothing callable
_NUMPY_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    *(
        (f"numpy.{core}.multiarray", n)
        for core in ("core", "_core")
        for n in ("_reconstruct", "scalar")
    ),
    *((f"numpy.{core}.numeric", "_frombuffer") for core in ("core", "_core")),
}
_PLAIN_GLOBALS = {
    ("copyreg", "_reconstructor"),  # protocols 0-1 objects
    ("builtins", "object"),
    ("_codecs", "encode"),  # protocols 0-2 bytes
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "bytearray"),
}


def _numpy_global(module: str, name: str) -> Any:
    """A numpy global from either layout: ``numpy._core`` (NumPy 2) or ``numpy.core`` (1.x)."""
    if module == "numpy":
        return getattr(np, name)
    submodule = module.rsplit(".", 1)[1]
    for base in ("numpy._core", "numpy.core"):
        try:
            return getattr(importlib.import_module(f"{base}.{submodule}"), name)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"numpy has no {module}.{name}")


class _SubmissionUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, path: Path) -> None:
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _SHIMS:
            return _real_class(module, name) or _SHIMS[(module, name)]
        if (module, name) in _NUMPY_GLOBALS:
            return _numpy_global(module, name)
        if (module, name) in _PLAIN_GLOBALS:
            return super().find_class(module, name)
        raise DriftError(
            f"{self.path}: refers to {module}.{name}; a submission holds only Trajectory, "
            "TrajectorySampling and numpy arrays (data, not code), so it is refused unread"
        )


def _check_sampling(path: Path, token: str, sampling: Any, sampling_types: tuple) -> None:
    if not isinstance(sampling, sampling_types):
        raise DriftError(
            f"{path}: token {token}: trajectory_sampling is {type(sampling).__name__}, "
            "not a nuPlan TrajectorySampling"
        )
    n, horizon, interval = sampling.num_poses, sampling.time_horizon, sampling.interval_length

    def close(value: Any, target: float) -> bool:
        return isinstance(value, int | float | np.number) and math.isclose(
            float(value), target, abs_tol=1e-9
        )

    if (
        n != NUM_POSES
        or not close(interval, INTERVAL_LENGTH)
        or (horizon is not None and not close(horizon, TIME_HORIZON))
    ):
        raise DriftError(
            f"{path}: token {token}: trajectory sampled as {n} poses at {interval} s (horizon "
            f"{horizon} s); drift's scorer takes 8 poses at 0.5 s (navsim.md §1.4), resample first"
        )


def read_submission(path: str | Path, entry: int = 0) -> tuple[list[str], np.ndarray]:
    """Tokens and (N, 8, 3) float32 poses of prediction set ``entry`` of a v1 submission
    (navsim.md §5.2). Every malformed file is refused with one line naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DriftError(f"{path}: no such submission file") from None
    except OSError as exc:
        raise DriftError(f"{path}: cannot read the submission ({exc.strerror})") from None
    try:
        submission = _SubmissionUnpickler(io.BytesIO(data), path).load()
    except DriftError:
        raise
    except Exception as exc:
        raise DriftError(
            f"{path}: not a readable submission pickle ({type(exc).__name__}); "
            "write one with drift-predict --navsim-submission"
        ) from None
    if not isinstance(submission, dict) or "predictions" not in submission:
        raise DriftError(
            f"{path}: not a NAVSIM submission (need a dict with 'predictions', navsim.md §5.2)"
        )
    sets = submission["predictions"]
    if not isinstance(sets, list) or not sets:
        raise DriftError(f"{path}: 'predictions' must be a non-empty list of {{token: Trajectory}}")
    if not isinstance(entry, int) or not 0 <= entry < len(sets):
        raise DriftError(
            f"{path}: no prediction set {entry}; the file holds {len(sets)} (0 … {len(sets) - 1})"
        )
    for k, one in enumerate(sets):
        if not isinstance(one, dict):
            raise DriftError(f"{path}: prediction set {k} is a {type(one).__name__}, not a dict")
        if set(one) != set(sets[0]):
            raise DriftError(
                f"{path}: prediction set {k} covers other tokens than set 0; every set of a "
                "multi-seed submission covers the same tokens (navsim.md §5.2)"
            )
    trajectory_cls, sampling_cls = trajectory_classes()
    trajectory_types = tuple({trajectory_cls, Trajectory})
    sampling_types = tuple({sampling_cls, TrajectorySampling})
    tokens: list[str] = []
    poses: list[np.ndarray] = []
    for token, trajectory in sets[entry].items():
        if not isinstance(token, str):
            raise DriftError(f"{path}: token {token!r} is a {type(token).__name__}, not a str")
        if not isinstance(trajectory, trajectory_types):
            raise DriftError(
                f"{path}: token {token}: value is a {type(trajectory).__name__}, "
                "not a navsim Trajectory"
            )
        _check_sampling(
            path, token, getattr(trajectory, "trajectory_sampling", None), sampling_types
        )
        array = getattr(trajectory, "poses", None)
        if (
            not isinstance(array, np.ndarray)
            or array.shape != (NUM_POSES, 3)
            or not np.issubdtype(array.dtype, np.number)
        ):
            shape = array.shape if isinstance(array, np.ndarray) else type(array).__name__
            raise DriftError(f"{path}: token {token}: poses are {shape}, need (8, 3) numbers")
        if not np.isfinite(array).all():
            raise DriftError(f"{path}: token {token}: poses hold NaN or inf")
        tokens.append(token)
        poses.append(array.astype(np.float32))
    stacked = np.stack(poses) if poses else np.zeros((0, NUM_POSES, 3), np.float32)
    return tokens, stacked


def load_any_predictions(path: str | Path, entry: int | None = None) -> dict[str, np.ndarray]:
    """The arrays of ``load_predictions`` from a predictions .npz or, for a ``.pkl``, from
    prediction set ``entry`` (default 0) of a submission pickle."""
    path = Path(path)
    if path.suffix.lower() != ".pkl":
        if entry is not None:
            raise DriftError(f"{path}: a submission entry applies to .pkl submissions only")
        return load_predictions(path)
    tokens, poses = read_submission(path, 0 if entry is None else entry)
    arrays = {"tokens": np.asarray(tokens, dtype=str), "poses": poses}
    validate(path, arrays)
    return arrays
