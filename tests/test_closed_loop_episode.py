"""Closed-loop episodes end to end on a real re-simulated SUMO run (issue 18): the sanity checks
of the issue (the logged human reproduces its log, constant velocity drives worse than
PDM-Closed, the same seed gives the same episode), planner faults, and drift-sim's resume."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from drift.data.cache import SceneCache
from tests.conftest import in_process

SECONDS = 4.0  # short episodes: every test scene has this much logged future


def _episode(
    cache: SceneCache,
    token: str,
    planner,
    mode: str = "reactive",
    seconds=SECONDS,  # noqa: ANN001, ANN202
    tracker=None,
):  # noqa: ANN001
    from drift.closed_loop.episode import run_episode

    return run_episode(cache, token, planner, mode, seconds, tracker=tracker)


def _tokens(cache: SceneCache, n: int) -> list[str]:
    """``n`` scenes of different egos' runs (one per log, then the rest in order)."""
    by_log: dict[str, str] = {}
    for token in cache.tokens:
        by_log.setdefault(cache.scene(token).log_name, token)
    first = list(by_log.values())
    rest = [t for t in cache.tokens if t not in first]
    return (first + rest)[:n]


@pytest.mark.parametrize("tracker", ["perfect", "lqr"])
@pytest.mark.parametrize("mode", ["log-replay", "reactive"])
def test_logged_human_reproduces_its_log(drt_cache: SceneCache, mode: str, tracker: str) -> None:
    """The logged human in log playback (its default, perfect tracking) drives its logged
    rear-axle track exactly; through the LQR it stays within 2 m of it. Either way its episode
    has no infraction that the logged track itself has not."""
    from drift.closed_loop.metrics import episode_metrics
    from drift.closed_loop.planners import LoggedHuman

    token = _tokens(drt_cache, 1)[0]
    record = _episode(drt_cache, token, LoggedHuman(), mode,
                      tracker=None if tracker == "perfect" else tracker)  # fmt: skip
    assert record.tracker == tracker
    assert record.end_reason == "time", record.error
    assert len(record.states) == int(SECONDS / 0.1) + 1
    gap = np.linalg.norm(
        record.states[:, :2] - record.human_states[: len(record.states), :2], axis=1
    )
    assert gap.max() < (1e-9 if tracker == "perfect" else 2.0), gap.max()
    layers = drt_cache.map(drt_cache.scene(token).map_name)
    driven = episode_metrics(record, layers)
    logged = episode_metrics(_with_states(record, drt_cache.scene(token)), layers)
    for key in ("no_at_fault_collisions", "drivable_area_compliance",
                "traffic_light_compliance"):  # fmt: skip
        assert driven[key] >= logged[key], key


@pytest.mark.parametrize("mode", ["log-replay", pytest.param("reactive", marks=pytest.mark.slow)])
def test_logged_human_ends_where_its_log_ends(drt_cache: SceneCache, mode: str) -> None:
    """An episode longer than the logged ego's track (its vehicle arrived) ends there with
    log_end, its last state the log's last pose, instead of holding that pose in the lane while
    the logged traffic behind drives into it."""
    from drift.closed_loop.metrics import episode_metrics
    from drift.closed_loop.planners import LoggedHuman
    from drift.closed_loop.provenance import resolve

    def remaining_s(token: str) -> float:  # the logged ego's track after the scene's step
        ref, log, cutter = resolve(drt_cache, token)  # one log: simulated once, then held
        agent = log.agent_names.index(ref.ego_id)
        first = int(log.row_step[cutter.agent_rows[agent][0]])
        return (len(cutter.rear_axle_track(agent)) - 1 - (ref.step - first)) * 0.1

    left, token = min((remaining_s(t), t) for t in drt_cache.tokens)
    assert left < 12.0, left  # the fixture has egos that arrive soon after their scene
    record = _episode(drt_cache, token, LoggedHuman(), mode, seconds=left + 1.0)
    assert record.end_reason == "log_end", (record.end_reason, record.error)
    assert len(record.states) == round(left / 0.1) + 1
    assert np.allclose(record.states[-1, :2], record.human_states[-1, :2], atol=1e-9)
    metrics = episode_metrics(record, drt_cache.map(drt_cache.scene(token).map_name))
    assert metrics["no_at_fault_collisions"] == 1.0 and metrics["time_to_collision"] == 1.0


def test_replanning_at_10_hz_asks_every_step(drt_cache: SceneCache) -> None:
    """nuPlan's closed loop replans every 0.1 s step: at 10 Hz the planner is asked 10 times a
    second, its first step is the 2 Hz episode's (the same plan from the same state), and the
    logged human through the LQR stays within 2 m of its log at either rate. (Replanning does not
    take the LQR's lag away: 0.75 m at both rates on this scene; docs/closed_loop.md.)"""
    from drift.closed_loop.episode import run_episode
    from drift.closed_loop.planners import LoggedHuman
    from drift.errors import DriftError

    token = _tokens(drt_cache, 1)[0]
    records = {}
    for hz in (2.0, 10.0):
        record = run_episode(drt_cache, token, LoggedHuman(), "log-replay", SECONDS,
                             tracker="lqr", decision_hz=hz)  # fmt: skip
        assert record.end_reason == "time", record.error
        assert len(record.states) == int(SECONDS / 0.1) + 1 and record.decision_hz == hz
        assert len(record.plans) == int(SECONDS * hz)
        human = record.human_states[: len(record.states), :2]
        assert np.linalg.norm(record.states[:, :2] - human, axis=1).max() < 2.0
        records[hz] = record
    assert np.array_equal(records[2.0].states[:2], records[10.0].states[:2])
    assert np.array_equal(records[2.0].plans[0], records[10.0].plans[0])
    assert not np.array_equal(records[2.0].states, records[10.0].states)
    with pytest.raises(DriftError, match="decision rate 3 Hz; use one of 2, 5, 10"):
        run_episode(drt_cache, token, LoggedHuman(), "log-replay", SECONDS, decision_hz=3.0)


def _with_states(record, scene):  # noqa: ANN001, ANN202
    """The record with the scene's logged ego (its 10 Hz states from now on) as the driven one:
    the logged track scored in the same world."""
    import dataclasses

    from drift.closed_loop.track import state_vectors
    from drift.data.scene import NUM_PAST_STATES

    n = len(record.states)
    logged = state_vectors(scene.ego_states[NUM_PAST_STATES : NUM_PAST_STATES + n])
    return dataclasses.replace(record, states=logged)


def test_same_seed_same_episode(drt_cache: SceneCache) -> None:
    from drift.closed_loop.planners import make_planner

    token = _tokens(drt_cache, 1)[0]
    first = _episode(drt_cache, token, make_planner("constant_velocity"))
    second = _episode(drt_cache, token, make_planner("constant_velocity"))
    assert np.array_equal(first.states, second.states)
    assert np.array_equal(first.plans, second.plans)
    assert first.boxes == second.boxes


@pytest.mark.slow  # 19 s (two re-simulations of a 150 s DRT run); the fast check of the same
# mechanism is test_closed_loop_sim.py's shortened log equal to the whole log's head
def test_episode_on_the_shortened_log_equals_the_whole_logs(
    drt_cache: SceneCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An episode re-simulates its log only to its end plus the last plan's horizon
    (episode.LOG_AFTER_EPISODE_S); on the whole 150 s log it is the very same episode."""
    import drift.closed_loop.episode as episode
    import drift.closed_loop.provenance as provenance
    from drift.closed_loop.planners import LoggedHuman

    token = _tokens(drt_cache, 1)[0]
    provenance._last.clear()
    short = _episode(drt_cache, token, LoggedHuman(), "reactive", tracker="lqr")
    provenance._last.clear()
    monkeypatch.setattr(episode, "LOG_AFTER_EPISODE_S", 1e6)  # past the run's end: all of it
    whole = _episode(drt_cache, token, LoggedHuman(), "reactive", tracker="lqr")
    assert np.array_equal(short.states, whole.states)
    assert np.array_equal(short.plans, whole.plans)
    assert np.array_equal(short.human_states, whole.human_states)
    assert short.boxes == whole.boxes and short.red_connectors == whole.red_connectors


def test_a_crashed_episode_counts_in_end_reasons_not_in_the_means(tmp_path: Path) -> None:
    """A SUMO crash's episode file (no metrics, no tracker: the planner's default) is counted in
    the summary's end_reasons and left out of every mean and of the trackers list."""
    from drift.closed_loop.run import EPISODES, SUMMARY_COLUMNS, _crash_record, write_summary

    (tmp_path / EPISODES).mkdir()
    driven = {"token": "a", "tracker": "lqr", "end_reason": "time", "decision_hz": 2.0,
              **dict.fromkeys(SUMMARY_COLUMNS, 1.0)}  # fmt: skip
    (tmp_path / EPISODES / "a.json").write_text(json.dumps(driven))
    _crash_record(("scenes", "b", "pdm_closed", "reactive", 15.0, 0, [], str(tmp_path), None,
                   2.0), -11)  # fmt: skip
    summary = write_summary(tmp_path, ["a", "b"], "pdm_closed", "reactive", 15.0, 0)
    assert summary["end_reasons"] == {"simulator_crash": 1, "time": 1}
    assert summary["trackers"] == ["lqr"]
    assert summary["score"]["mean"] == 1.0 and summary["score"]["n"] == 1
    crashed = json.loads((tmp_path / EPISODES / "b.json").read_text())
    assert "SUMO crashed" in crashed["error"] and "exit code -11" in crashed["error"]


def test_planner_fault_ends_the_episode_not_the_run(drt_cache: SceneCache) -> None:
    class Broken:
        name = "broken"

        def plan(self, scene, images, decision):  # noqa: ANN001, ANN201
            if decision.index == 2:
                return np.full((8, 3), np.nan)
            return np.zeros((8, 3))

    record = _episode(drt_cache, _tokens(drt_cache, 1)[0], Broken())
    assert record.end_reason == "planner_error"
    assert "non-finite" in record.error
    assert len(record.plans) == 2


@pytest.mark.slow  # 2 planners × 6 scenes × 8 s, PDM-Closed live at every decision: ~1.5 min
def test_constant_velocity_drives_worse_than_pdm_closed(drt_cache: SceneCache) -> None:
    from drift.closed_loop.metrics import episode_metrics
    from drift.closed_loop.planners import make_planner

    def infractions(spec: str) -> int:
        planner = make_planner(spec)
        count = 0
        for token in _tokens(drt_cache, 6):
            record = _episode(drt_cache, token, planner, "reactive", 8.0)
            layers = drt_cache.map(drt_cache.scene(token).map_name)
            count += episode_metrics(record, layers)["first_infraction_s"] is not None
        return count

    assert infractions("constant_velocity") > infractions("pdm_closed")


def test_drift_sim_writes_episodes_and_resumes(drt_cache: SceneCache, tmp_path: Path) -> None:
    out = tmp_path / "cv"
    args = ["--scenes", str(drt_cache.root), "--planner", "constant_velocity", "--seconds",
            "2", "--out", str(out), "--no-progress"]  # fmt: skip
    first = in_process("drift.cli.sim", *args, "--limit", "1")
    assert first.returncode == 0, first.stderr
    done = sorted((out / "episodes").glob("*.json"))
    assert len(done) == 1
    stamp = done[0].stat().st_mtime_ns
    second = in_process("drift.cli.sim", *args, "--limit", "2")
    assert second.returncode == 0, second.stderr
    assert done[0].stat().st_mtime_ns == stamp  # the finished episode was not run again
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and 0.0 <= summary["score"]["mean"] <= 1.0
    assert "closed-loop score" in second.stdout
    lines = (out / "episodes.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("token,end_reason,score")


def test_drift_sim_bad_input_is_one_line(drt_cache: SceneCache, tmp_path: Path) -> None:
    result = in_process("drift.cli.sim", "--scenes", str(drt_cache.root), "--planner", "human",
                        "--out", str(tmp_path / "x"))  # fmt: skip
    assert result.returncode == 2
    assert "logged_human" in result.stderr and "Traceback" not in result.stderr


def test_drift_sim_refuses_to_resume_over_episodes_of_other_settings(
    drt_cache: SceneCache, tmp_path: Path
) -> None:
    """An --out holding an episode of another length is refused in one line, untouched."""
    held = tmp_path / "x" / "episodes" / f"{drt_cache.tokens[0]}.json"
    held.parent.mkdir(parents=True)
    held.write_text(json.dumps({"token": drt_cache.tokens[0], "mode": "reactive",
                                "seconds": 10.0, "seed": 0, "end_reason": "time"}))  # fmt: skip
    before = held.read_bytes()
    result = in_process("drift.cli.sim", "--scenes", str(drt_cache.root), "--planner",
                        "constant_velocity", "--limit", "1", "--out", str(tmp_path / "x"))  # fmt: skip
    assert result.returncode == 2, result.stderr[-2000:]
    assert "seconds=10.0" in result.stderr and "15.0" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    assert held.read_bytes() == before and not (tmp_path / "x" / "summary.json").exists()


def test_a_cell_driven_under_another_closed_loop_key_is_not_done(tmp_path: Path) -> None:
    """A grid's cell is done only for the closed_loop key its episodes were driven by: a summary
    from before the spec was recorded, or of other scenes, select or length, is driven again."""
    from drift.experiments.grid.ablate import CLOSED_LOOP_SPEC, Task, spec_record
    from drift.experiments.grid.grid import Cell, ClosedLoopSpec

    spec = ClosedLoopSpec(modes=("reactive",), seconds=15.0, scenes=30, select="spread")
    task = Task(Cell("cv", "CV", agent="constant_velocity"), 0, None, tmp_path, closed_loop=spec)
    summary = {"cell": "cv", "closed_loop": {"reactive": {}}}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert not task.done  # driven before the spec was kept
    summary[CLOSED_LOOP_SPEC] = spec_record(task)
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert task.done
    for other in ({"select": "first"}, {"scenes": 20}, {"seconds": 10.0}):
        moved = Task(task.cell, 0, None, tmp_path, closed_loop=dataclasses.replace(spec, **other))
        assert not moved.done, other


# slow (65 s): .ci/run drives the whole closed_loop grid on the smoke profile and checks its report
@pytest.mark.slow
def test_closed_loop_grid_writes_the_comparison_and_correlation(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """drift-ablate on a grid with ``closed_loop``: every cell driven in both modes beside its
    open-loop PDMS, the report's comparison and rank-correlation tables, re-derivable."""
    from tests.test_ablate import ablate

    grid = tmp_path / "cl.yaml"
    grid.write_text(
        "name: cl\nkind: comparison\nreference: mlp\nsplit: test\n"
        "closed_loop: {modes: [reactive, log-replay], seconds: 2, scenes: 3}\ncells:\n"
        "  - {name: human, label: Human, agent: human, privileged: true}\n"
        "  - {name: pdm, label: PDM-Closed, agent: pdm_closed, privileged: true}\n"
        "  - {name: cv, label: Constant velocity, agent: constant_velocity}\n"
        "  - {name: mlp, label: MLP, train: [model.planner=ego_mlp]}\n"
    )
    result = ablate(tmp_path, drt_cache.root, scored_cache, "--jobs", "1", grid=str(grid))
    assert result.returncode == 0, result.stderr[-3000:]
    report = (tmp_path / "reports" / "cl-smoke.md").read_text()
    assert "## Open-loop PDMS against closed-loop driving" in report
    assert "## Does open-loop PDMS rank closed-loop driving?" in report
    assert "| CL score (reactive) |" in report and "| CL score (log-replay) |" in report
    for mode in ("reactive", "log-replay"):
        episodes = tmp_path / "runs" / "cl-smoke" / "mlp" / "seed_0" / "closed_loop" / mode
        assert len(list((episodes / "episodes").glob("*.json"))) == 3
        summary = json.loads((tmp_path / "runs" / "cl-smoke" / "mlp" / "seed_0" /
                              "summary.json").read_text())  # fmt: skip
        assert summary["closed_loop"][mode]["episodes"] == 3
    csv_text = (tmp_path / "reports" / "cl-smoke.csv").read_text()
    assert "spearman" in csv_text and "cl_score_reactive" in csv_text
    again = in_process("drift.cli.report", "--from-data", str(tmp_path / "reports" / "data"),
                       "--out", str(tmp_path / "again"), "--no-figures")  # fmt: skip
    assert again.returncode == 0, again.stderr[-2000:]
    rebuilt = (tmp_path / "again" / "cl-smoke.md").read_text()
    assert rebuilt.split("![")[0].rstrip() == report.split("![")[0].rstrip()
    # a changed closed_loop key drives the cells again, reusing the episodes it shares
    episodes = tmp_path / "runs" / "cl-smoke" / "mlp" / "seed_0" / "closed_loop" / "reactive"
    kept = {p.name: p.stat().st_mtime_ns for p in (episodes / "episodes").glob("*.json")}
    grid.write_text(grid.read_text().replace("scenes: 3}", "scenes: 4}"))
    result = ablate(tmp_path, drt_cache.root, scored_cache, "--jobs", "1", grid=str(grid))
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((episodes.parents[1] / "summary.json").read_text())
    assert summary["closed_loop"]["reactive"]["episodes"] == 4
    assert summary["closed_loop_spec"]["scenes"] == 4
    assert all((episodes / "episodes" / n).stat().st_mtime_ns == t for n, t in kept.items())


def test_bench_prints_episodes_per_minute(drt_cache: SceneCache, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    result = in_process("drift.cli.bench", "closed-loop", "--scenes", str(drt_cache.root),
                        "--episodes", "1", "--seconds", "1", "--select", "spread", "--json",
                        str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "episodes/min" in result.stdout and "spread scenes" in result.stdout
    report = json.loads(out.read_text())
    assert report["episodes"] == 1 and report["episodes_per_minute"] > 0
    assert report["select"] == "spread"
    assert report["episode_median_s"] > 0 and report["machine"]["usable_cpus"] >= 1


def test_spread_selection_keeps_each_networks_share() -> None:
    """A cache's order follows its shards (one network each): ``first`` takes the head of that
    order, ``spread`` every len/N-th scene, so each network keeps its share to one scene."""
    from drift.closed_loop.run import pick_scenes
    from drift.errors import DriftError

    tokens = [f"DRT-{i}" for i in range(56)] + [f"A10KW-{i}" for i in range(25)]
    tokens += [f"bs3d-{i}" for i in range(17)] + [f"fkk_in-{i}" for i in range(2)]
    assert pick_scenes(tokens, 30, "first") == tokens[:30]
    spread = pick_scenes(tokens, 30, "spread")
    assert len(set(spread)) == 30 and spread == sorted(spread, key=tokens.index)
    for network, count in (("DRT", 56), ("A10KW", 25), ("bs3d", 17)):
        share = sum(t.startswith(network + "-") for t in spread)
        assert abs(share - 30 * count / len(tokens)) <= 1, (network, share)
    assert pick_scenes(tokens, None, "spread") == pick_scenes(tokens, 500, "spread") == tokens
    with pytest.raises(DriftError, match="--select random: use one of first, spread"):
        pick_scenes(tokens, 3, "random")
