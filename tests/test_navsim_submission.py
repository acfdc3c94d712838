"""The NAVSIM v1 submission pickle (navsim.md §5.2): shims, writer, safe reader, CLI round trip."""

from __future__ import annotations

import json
import os
import pickle
import pickletools
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from drift.data.navsim import submission as sub
from drift.data.navsim.pickles import dumps
from drift.data.predictions import load_predictions
from drift.errors import DriftError

TRAJECTORY = ("navsim.common.dataclasses", "Trajectory")
SAMPLING = ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")
NUMPY_1X = {("numpy.core.multiarray", "_reconstruct"), ("numpy", "ndarray"), ("numpy", "dtype")}
# what NumPy 1.23 (NAVSIM's pin, navsim.md §5.2) resolves: the above and numpy scalars' rebuilder
NUMPY_123 = NUMPY_1X | {("numpy.core.multiarray", "scalar")}
ROOT = Path(__file__).resolve().parents[1]


def predictions(n: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {f"{seed:08x}{i:08x}": rng.normal(size=(8, 3)).astype(np.float32) for i in range(n)}


def pickle_globals(data: bytes) -> set[tuple[str, str]]:
    """(module, name) of every GLOBAL / STACK_GLOBAL in a pickle, following the memo."""
    memo: dict[int, object] = {}
    last: object = None
    strings: list[object] = []
    found: set[tuple[str, str]] = set()
    for op, arg, _ in pickletools.genops(data):
        if op.name == "GLOBAL":
            module, name = arg.split(" ", 1)
            found.add((module, name))
            last = None
        elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"):
            last = arg
            strings.append(arg)
        elif op.name == "MEMOIZE":
            memo[len(memo)] = last
        elif op.name in ("BINGET", "LONG_BINGET", "GET"):
            last = memo.get(int(arg))
            strings.append(last)
        elif op.name == "STACK_GLOBAL":
            found.add((str(strings[-2]), str(strings[-1])))
            last = None
        else:
            last = None
    return found


def python(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-W", "error", "-c", textwrap.dedent(script), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


# --- the shims -------------------------------------------------------------------------------


def test_shims_hold_nuplan_and_navsim_state() -> None:
    # nuPlan trajectory_sampling.py: fields num_poses, time_horizon, interval_length; the third is
    # derived, floats coerced; navsim dataclasses.py: Trajectory(poses, trajectory_sampling)
    sampling = sub.TrajectorySampling(time_horizon=4, interval_length=0.5)
    assert list(vars(sampling).items()) == [
        ("num_poses", 8),
        ("time_horizon", 4.0),
        ("interval_length", 0.5),
    ]
    assert type(sampling.num_poses) is int and type(sampling.time_horizon) is float
    assert sub.TrajectorySampling(num_poses=8, interval_length=0.5) == sampling
    assert sub.TrajectorySampling(num_poses=8, time_horizon=4.0) == sampling
    assert sub.TrajectorySampling(8, 4.0, 0.5) == sampling and hash(sampling)
    for bad in ({"time_horizon": 4, "interval_length": 0.3}, {"num_poses": 8}, {"num_poses": 8.0}):
        with pytest.raises(ValueError):
            sub.TrajectorySampling(**bad)
    with pytest.raises(ValueError):
        sub.TrajectorySampling(num_poses=8, time_horizon=4.0, interval_length=0.4)
    trajectory = sub.Trajectory(np.zeros((8, 3), np.float32))
    assert list(vars(trajectory)) == ["poses", "trajectory_sampling"]
    assert trajectory.trajectory_sampling == sampling
    with pytest.raises(ValueError):
        sub.Trajectory(np.zeros((6, 3), np.float32))
    assert (sub.Trajectory.__module__, sub.Trajectory.__qualname__) == TRAJECTORY
    assert (sub.TrajectorySampling.__module__, sub.TrajectorySampling.__qualname__) == SAMPLING


def test_no_navsim_or_nuplan_package_is_shipped() -> None:
    import drift

    package_root = Path(drift.__file__).resolve().parents[1]
    assert not (package_root / "navsim").exists() and not (package_root / "nuplan").exists()


# --- writing and reading ---------------------------------------------------------------------


def test_round_trip_is_exact(tmp_path: Path) -> None:
    preds = predictions(7)
    preds["ffffffffffffffff"] = np.full((8, 3), np.float32(1e-38))  # tiny values survive
    path = tmp_path / "submission.pkl"
    sub.write_submission(path, preds, team_name="drift", authors="a, b", country="DE")
    tokens, poses = sub.read_submission(path)
    assert tokens == list(preds)
    assert poses.dtype == np.float32 and poses.shape == (8, 8, 3)
    assert np.array_equal(poses, np.stack(list(preds.values())))
    arrays = sub.load_any_predictions(path)
    assert list(arrays["tokens"]) == tokens and np.array_equal(arrays["poses"], poses)


def test_the_pickle_names_only_the_official_classes(tmp_path: Path) -> None:
    path = tmp_path / "submission.pkl"
    sub.write_submission(path, predictions(3))
    data = path.read_bytes()
    assert data[:2] == b"\x80\x04"  # protocol 4, NAVSIM's Python 3.9 default
    found = pickle_globals(data)
    assert {g for g in found if not g[0].startswith("numpy")} == {TRAJECTORY, SAMPLING}
    assert found - {TRAJECTORY, SAMPLING} == NUMPY_1X  # loadable by NAVSIM's numpy==1.23.4


def test_shared_pickler_writes_numpy_1x_paths_or_refuses() -> None:
    # arrays, object arrays of numpy strings and numpy scalars: NumPy 1.x paths only, read back
    value = {
        "a": np.arange(6.0).reshape(2, 3),
        "names": np.array([np.str_("vehicle"), "pedestrian"], dtype=object),
        "scalars": [np.float32(1.5), np.int64(-3), np.bool_(True)],
    }
    data = dumps(value)
    assert data[:2] == b"\x80\x04"
    found = pickle_globals(data)
    assert found <= NUMPY_123 and ("numpy.core.multiarray", "scalar") in found
    back = pickle.loads(data)
    assert np.array_equal(back["a"], value["a"]) and list(back["names"]) == list(value["names"])
    assert [type(v) for v in back["scalars"]] == [np.float32, np.int64, np.bool_]
    # a numpy._core global without a NumPy 1.x path is refused, not written
    with pytest.raises(DriftError, match=r"numpy\._core\.numeric\._frombuffer"):
        dumps(np._core.numeric._frombuffer)


def test_plain_pickle_load_after_install_shims(tmp_path: Path) -> None:
    path = tmp_path / "submission.pkl"
    preds = predictions(3)
    sub.write_submission(path, preds, team_name="drift", email="x@y.z")
    script = """
        import json, pickle, sys
        try:
            pickle.load(open(sys.argv[1], "rb"))
        except ModuleNotFoundError as exc:
            before = exc.name
        from drift.data.navsim.submission import install_shims
        install_shims()
        install_shims()  # idempotent
        data = pickle.load(open(sys.argv[1], "rb"))
        try:
            import navsim.agents  # noqa: F401
        except ModuleNotFoundError:
            other = "ModuleNotFoundError"
        first = data["predictions"][0][sys.argv[2]]
        s = first.trajectory_sampling
        print(json.dumps({
            "before": before, "other": other, "keys": list(data),
            "team": data["team_name"], "email": data["email"],
            "trajectory": [type(first).__module__, type(first).__qualname__],
            "sampling": [type(s).__module__, type(s).__qualname__], "state": vars(s),
            "dtype": str(first.poses.dtype), "poses": first.poses.tolist(),
            "shared": len({id(t.trajectory_sampling) for t in data["predictions"][0].values()}),
        }))
    """
    token = next(iter(preds))
    result = python(script, str(path), token)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["before"] == "navsim"  # without the shims nothing named navsim imports
    assert out["other"] == "ModuleNotFoundError"
    assert out["keys"] == [*sub.HEADER_KEYS, "predictions"]  # navsim.md §5.2 [v1]
    assert (out["team"], out["email"]) == ("drift", "x@y.z")
    assert tuple(out["trajectory"]) == TRAJECTORY and tuple(out["sampling"]) == SAMPLING
    assert out["state"] == {"num_poses": 8, "time_horizon": 4.0, "interval_length": 0.5}
    assert out["dtype"] == "float32"
    assert np.array_equal(np.asarray(out["poses"], np.float32), preds[token])
    assert out["shared"] == 1


def test_multi_seed_sets(tmp_path: Path) -> None:
    a, b = predictions(4, seed=1), predictions(4, seed=1)
    b = {k: v + 1.0 for k, v in b.items()}
    path = tmp_path / "seeds.pkl"
    sub.write_submission(path, [a, b])
    for entry, expected in enumerate((a, b)):
        tokens, poses = sub.read_submission(path, entry)
        assert tokens == list(expected) and np.array_equal(poses, np.stack(list(expected.values())))
        arrays = sub.load_any_predictions(path, entry)
        assert np.array_equal(arrays["poses"], poses)
    with pytest.raises(DriftError, match=r"seeds\.pkl.*no prediction set 2.*holds 2"):
        sub.read_submission(path, 2)
    other = dict(b)
    other.pop(next(iter(other)))
    bad = tmp_path / "unequal.pkl"
    with pytest.raises(DriftError, match=r"unequal\.pkl.*set 1.*same tokens"):
        sub.write_submission(bad, [a, other])
    assert not bad.exists()
    with pytest.raises(DriftError, match="no prediction sets"):
        sub.write_submission(bad, [])


def test_writer_refuses_bad_poses(tmp_path: Path) -> None:
    path = tmp_path / "w.pkl"
    preds = predictions(2)
    token = next(iter(preds))
    with pytest.raises(DriftError, match=rf"w\.pkl: token {token}: poses have shape \(6, 3\)"):
        sub.write_submission(path, {**preds, token: np.zeros((6, 3))})
    nan = np.zeros((8, 3))
    nan[2, 1] = np.nan
    with pytest.raises(DriftError, match=rf"w\.pkl: token {token}: poses hold NaN"):
        sub.write_submission(path, {**preds, token: nan})
    assert not path.exists()


def _raw_trajectory(poses: object, sampling: object) -> sub.Trajectory:
    """A shim instance without its checks, as a foreign writer might produce."""
    trajectory = object.__new__(sub.Trajectory)
    trajectory.__dict__.update(poses=poses, trajectory_sampling=sampling)
    return trajectory


def _submission(values: dict) -> dict:
    return {**dict.fromkeys(sub.HEADER_KEYS, ""), "predictions": [values]}


def test_malformed_files_raise_one_line_naming_the_file(tmp_path: Path) -> None:
    good = sub.TrajectorySampling(time_horizon=4, interval_length=0.5)
    nan = np.zeros((8, 3), np.float32)
    nan[4, 2] = np.nan
    valid = tmp_path / "valid.pkl"
    sub.write_submission(valid, predictions(3))
    token = "0123456789abcdef"
    objects = {
        "list": [1, 2],
        "no_predictions": {"team_name": "x"},
        "empty": {"predictions": []},
        "not_list": {"predictions": {"a": 1}},
        "set_not_dict": {"predictions": [[1]]},
        "value": _submission({token: {"poses": np.zeros((8, 3))}}),
        "token_type": _submission({7: sub.Trajectory(np.zeros((8, 3), np.float32))}),
        "shape": _submission({token: _raw_trajectory(np.zeros((6, 3), np.float32), good)}),
        "poses_type": _submission({token: _raw_trajectory([[0.0] * 3] * 8, good)}),
        "nan": _submission({token: _raw_trajectory(nan, good)}),
        "sampling_type": _submission({token: _raw_trajectory(np.zeros((8, 3)), None)}),
        "sampling": _submission(
            {
                token: sub.Trajectory(
                    np.zeros((10, 3), np.float32),
                    sub.TrajectorySampling(num_poses=10, interval_length=0.5),
                )
            }
        ),
        "interval": _submission(
            {
                token: sub.Trajectory(
                    np.zeros((8, 3), np.float32),
                    sub.TrajectorySampling(num_poses=8, interval_length=0.1),
                )
            }
        ),
    }
    files = {name: tmp_path / f"{name}.pkl" for name in objects}
    for name, obj in objects.items():
        files[name].write_bytes(sub._submission_bytes(obj))
    files["missing"] = tmp_path / "missing.pkl"
    files["text"] = tmp_path / "text.pkl"
    files["text"].write_bytes(b"team_name,predictions\n")
    files["truncated"] = tmp_path / "truncated.pkl"
    files["truncated"].write_bytes(valid.read_bytes()[: valid.stat().st_size // 2])
    files["directory"] = tmp_path / "directory.pkl"
    files["directory"].mkdir()
    with_token = {"value", "shape", "poses_type", "nan", "sampling_type", "sampling", "interval"}
    for name, path in files.items():
        with pytest.raises(DriftError) as info:
            sub.read_submission(path)
        message = str(info.value)
        assert "\n" not in message and str(path) in message, (name, message)
        if name in with_token:
            assert f"token {token}" in message, (name, message)
    with pytest.raises(DriftError, match="8 poses at 0.5 s"):
        sub.read_submission(files["sampling"])


def test_other_spellings_of_the_default_sampling_are_accepted(tmp_path: Path) -> None:
    poses = np.arange(24, dtype=np.float64).reshape(8, 3)
    path = tmp_path / "spelled.pkl"
    sampling = sub.TrajectorySampling(num_poses=8, interval_length=0.5)
    path.write_bytes(sub._submission_bytes(_submission({"a": sub.Trajectory(poses, sampling)})))
    tokens, read = sub.read_submission(path)
    assert tokens == ["a"] and read.dtype == np.float32 and np.array_equal(read[0], poses)


class _Exploit:
    def __init__(self, func: object, *args: object) -> None:
        self.call = (func, args)

    def __reduce__(self) -> tuple:
        return self.call


def test_a_pickle_naming_code_is_refused_unrun(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    payloads = {
        "system": _Exploit(os.system, f"touch {marker}"),
        "eval": _Exploit(eval, f"open({str(marker)!r}, 'w')"),
        "getattr": _Exploit(getattr, "x", "upper"),
    }
    for name, payload in payloads.items():
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(pickle.dumps(_submission({"a": payload}), protocol=4))
        with pytest.raises(DriftError, match=rf"{name}\.pkl: refers to .*{name}.*refused") as info:
            sub.read_submission(path)
        assert "\n" not in str(info.value)
    assert not marker.exists()


def test_a_pickle_of_the_python_pickler_reads_too(tmp_path: Path) -> None:
    # a file written where the classes are registered (plain pickle.dump, NumPy 2 array layout)
    preds = predictions(2)
    script = """
        import pickle, sys
        import numpy as np
        from drift.data.navsim.submission import Trajectory, install_shims
        install_shims()
        values = {k: Trajectory(np.full((8, 3), i, np.float32)) for i, k in enumerate(sys.argv[2:])}
        with open(sys.argv[1], "wb") as f:
            pickle.dump({"predictions": [values]}, f)
    """
    path = tmp_path / "plain.pkl"
    result = python(script, str(path), *preds)
    assert result.returncode == 0, result.stderr
    tokens, poses = sub.read_submission(path)
    assert tokens == list(preds) and np.array_equal(poses[1], np.ones((8, 3), np.float32))


FAKE_NUPLAN = """
from dataclasses import dataclass
from typing import Optional


@dataclass
class TrajectorySampling:
    num_poses: Optional[int] = None
    time_horizon: Optional[float] = None
    interval_length: Optional[float] = None

    def __post_init__(self):
        self.time_horizon = float(self.time_horizon)
        self.interval_length = float(self.interval_length)
        self.num_poses = int(self.time_horizon / self.interval_length)

    def __hash__(self):  # as nuPlan's; a dataclass default must be hashable
        return hash((self.num_poses, self.time_horizon, self.interval_length))
"""
FAKE_NAVSIM = """
from dataclasses import dataclass

import numpy as np
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling


@dataclass
class Trajectory:
    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4, interval_length=0.5)

    def __post_init__(self):
        assert self.poses.shape == (self.trajectory_sampling.num_poses, 3)
"""


def test_installed_classes_read_our_file_and_are_written_instead(tmp_path: Path) -> None:
    # stand-ins with the official module paths and field layout (navsim dataclasses.py, nuPlan
    # trajectory_sampling.py), importable as an install would be
    site = tmp_path / "site"
    for module, text in (
        ("nuplan.planning.simulation.trajectory.trajectory_sampling", FAKE_NUPLAN),
        ("navsim.common.dataclasses", FAKE_NAVSIM),
    ):
        parts = module.split(".")
        for i in range(1, len(parts)):
            package = site.joinpath(*parts[:i])
            package.mkdir(parents=True, exist_ok=True)
            (package / "__init__.py").touch()
        site.joinpath(*parts[:-1], parts[-1] + ".py").write_text(text)
    ours = tmp_path / "ours.pkl"
    preds = predictions(3)
    sub.write_submission(ours, preds)
    script = """
        import pickle, sys
        import navsim.common.dataclasses as real
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
        from drift.data.navsim import submission as sub

        data = pickle.load(open(sys.argv[1], "rb"))  # no shims: the installed classes read it
        for t in data["predictions"][0].values():
            assert type(t) is real.Trajectory and type(t.trajectory_sampling) is TrajectorySampling
            assert vars(t.trajectory_sampling) == vars(real.Trajectory.trajectory_sampling)
        assert sub.trajectory_classes() == (real.Trajectory, TrajectorySampling)
        sub.install_shims()
        assert not hasattr(sys.modules["navsim.common.dataclasses"], "__drift_shim__")
        sub.write_submission(sys.argv[2], {k: t.poses for k, t in data["predictions"][0].items()})
        again = pickle.load(open(sys.argv[2], "rb"))
        assert all(type(t) is real.Trajectory for t in again["predictions"][0].values())
        tokens, poses = sub.read_submission(sys.argv[2])
        print(",".join(tokens))
    """
    theirs = tmp_path / "theirs.pkl"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    result = subprocess.run(
        [sys.executable, "-W", "error", "-c", textwrap.dedent(script), str(ours), str(theirs)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=env,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().split(",") == list(preds)
    assert pickle_globals(theirs.read_bytes()) == pickle_globals(ours.read_bytes())
    tokens, poses = sub.read_submission(theirs)  # and back here, on the shims
    assert tokens == list(preds) and np.array_equal(poses, np.stack(list(preds.values())))


# --- the CLIs --------------------------------------------------------------------------------


def test_predict_writes_a_submission_that_eval_scores_as_the_npz(
    scored_cache: Path, tmp_path: Path
) -> None:
    # scored_cache, not tiny_cache: scoring needs the metric-cache fields (PDM-Closed)
    from drift.cli import eval as eval_cli
    from drift.cli import predict as predict_cli

    npz, pkl = tmp_path / "p.npz", tmp_path / "s.pkl"
    args = ["--agent", "constant_velocity", "--scenes", str(scored_cache), "--out", str(npz)]
    extra = ["--navsim-submission", str(pkl), "--team-name", "drift", "--no-progress"]
    assert predict_cli.main([*args, *extra]) == 0
    arrays = load_predictions(npz)
    tokens, poses = sub.read_submission(pkl)
    assert tokens == [str(t) for t in arrays["tokens"]] and np.array_equal(poses, arrays["poses"])
    outs = {}
    for name, predictions_path in (("npz", npz), ("pkl", pkl)):
        outs[name] = tmp_path / f"scores_{name}"
        argv = ["--scenes", str(scored_cache), "--predictions", str(predictions_path)]
        assert eval_cli.main([*argv, "--out", str(outs[name]), "--no-progress"]) == 0
    for csv_name in ("scores_pdms.csv", "scores_epdms.csv"):
        assert (outs["npz"] / csv_name).read_bytes() == (outs["pkl"] / csv_name).read_bytes()
    summaries = [json.loads((outs[n] / "summary.json").read_text()) for n in ("npz", "pkl")]
    assert summaries[1].pop("predictions") == str(pkl)
    summaries[0].pop("predictions")
    assert summaries[0] == summaries[1]
    base = ["--scenes", str(scored_cache), "--out", str(tmp_path / "x")]
    with pytest.raises(DriftError, match=r"s\.pkl: no prediction set 1"):
        eval_cli.main([*base, "--predictions", str(pkl), "--submission-entry", "1"])
    with pytest.raises(DriftError, match=r"p\.npz: a submission entry applies to \.pkl"):
        eval_cli.main([*base, "--predictions", str(npz), "--submission-entry", "0"])
    assert not (tmp_path / "x").exists()
