"""The fast PDM scorer (drift.scoring.fast) against NAVSIM's official outputs and against the
reference path, on the golden cases and on a few hundred random trajectories."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from drift.scoring.bench import bench_scorer, results_differ
from drift.scoring.fast import epdms_batch, score_batch, score_versions
from drift.scoring.fast.comfort import comfort_batch
from drift.scoring.fast.metrics import ddc_batch, lane_keeping_counter
from drift.scoring.fast.sim import simulate_batch
from drift.scoring.golden import V1_KEYS, V2_KEYS, CaseCheck, load_golden, official_metrics
from drift.scoring.metric_cache import from_golden
from drift.scoring.reference import metrics as M
from drift.scoring.reference.comfort import comfort, history_comfort, history_states
from drift.scoring.reference.pdm_score import epdms, score_v1, score_v2, simulate_trajectory
from drift.scoring.reference.simulation import simulate_proposals

GOLDEN = Path(__file__).parent / "data" / "golden"
RANDOM_PAIRS = 220  # per version


@pytest.fixture(scope="module")
def v1() -> dict:
    return load_golden(GOLDEN / "golden_v1.json")


@pytest.fixture(scope="module")
def v2() -> dict:
    return load_golden(GOLDEN / "golden_v2.json")


def _cases(data: dict, version: str, prev: bool = False) -> tuple[list, np.ndarray, list]:
    caches, poses, names = [], [], []
    key = "trajectory_local_prev" if prev else "trajectory_local"
    for scene in data["scenes"]:
        cache = from_golden(scene, version, prev=prev)
        for case in scene["cases"]:
            caches.append(cache)
            poses.append(np.asarray(case[key], dtype=np.float64))
            names.append((scene, case))
    return caches, np.stack(poses), names


def _assert_same(fast: list, reference: list, exact_states: bool = True) -> None:
    bad = {}
    for i, (a, b) in enumerate(zip(fast, reference, strict=True)):
        fields = results_differ(a, b)
        if set(a.metrics) != set(b.metrics):
            fields.append("keys")
        if exact_states and not np.array_equal(a.simulated, b.simulated):
            fields.append("simulated")
        if fields:
            bad[i] = fields
    assert not bad, bad


# ---- (a) the golden cases: official outputs --------------------------------------------------------
def test_fast_v1_matches_official_on_every_golden_case(v1: dict) -> None:
    caches, poses, names = _cases(v1, "v1")
    results = score_batch(caches, poses, "v1")
    assert len(results) == 59
    bad = {}
    for result, (scene, case) in zip(results, names, strict=True):
        check = CaseCheck(
            scene["name"],
            case["name"],
            dict(result.metrics, score=result.score),
            official_metrics(case["official"], V1_KEYS),
            1e-6,
        )
        details = case["details"]["pred"]
        mismatches = check.mismatches()
        if not math.isclose(result.raw_progress_m, details["raw_progress_m"], abs_tol=1e-6):
            mismatches.append("raw_progress_m")
        for field in ("collision_time_idx", "ttc_time_idx"):
            expected = -1 if details[field] is None else details[field]
            if getattr(result, field) != expected:
                mismatches.append(field)
        if mismatches:
            bad[f"{scene['name']}/{case['name']}"] = mismatches
    assert not bad


def test_fast_v2_matches_official_on_every_golden_case(v2: dict) -> None:
    caches, poses, names = _cases(v2, "v2")
    prev_caches, prev_poses, _ = _cases(v2, "v2", prev=True)
    now = score_batch(caches, poses, "v2")
    prev = score_batch(prev_caches, prev_poses, "v2")
    assert len(now) == 59
    bad = {}
    for result, previous, (scene, case) in zip(now, prev, names, strict=True):
        ec, final = epdms(result, previous)
        ours = dict(
            result.metrics, pdm_score=result.score, two_frame_extended_comfort=ec, score=final
        )
        check = CaseCheck(
            scene["name"], case["name"], ours, official_metrics(case["official"], V2_KEYS), 1e-6
        )
        if check.mismatches():
            bad[f"{scene['name']}/{case['name']}"] = check.mismatches()
    assert not bad


def test_epdms_batch_equals_reference_ec(v2: dict) -> None:
    caches, poses, _ = _cases(v2, "v2")
    prev_caches, prev_poses, _ = _cases(v2, "v2", prev=True)
    now, prev = score_batch(caches, poses, "v2"), score_batch(prev_caches, prev_poses, "v2")
    rng = np.random.default_rng(11)
    noisy = prev_poses + rng.choice([0.0, 1e-3, 1e-2, 0.1], size=(len(poses), 1, 1)) * rng.normal(
        size=prev_poses.shape
    )
    prev_noisy = score_batch(prev_caches, noisy, "v2")
    results = now + now
    predecessors = prev + prev_noisy
    predecessors[3] = None  # no predecessor: EC = NaN, weight dropped
    got = epdms_batch(results, predecessors)
    expected = [epdms(r, p) for r, p in zip(results, predecessors, strict=True)]
    assert len({e for e, _ in expected if not math.isnan(e)}) == 2  # both EC values occur
    for (ec, score), (ec_ref, score_ref) in zip(got, expected, strict=True):
        assert (ec == ec_ref or (math.isnan(ec) and math.isnan(ec_ref))) and score == score_ref


def test_fast_v2_without_human_filter_matches_official(v2: dict) -> None:
    caches, poses, names = _cases(v2, "v2")
    results = score_batch(caches, poses, "v2", human_filter=False)
    for result, (scene, case) in zip(results, names, strict=True):
        expected = case["without_human_penalty_filter"]
        for key in V2_KEYS:
            if key in expected and key in result.metrics:
                assert math.isclose(result.metrics[key], expected[key], abs_tol=1e-6), (
                    scene["name"],
                    case["name"],
                    key,
                )


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_fast_equals_reference_on_golden_cases(v1: dict, v2: dict, version: str) -> None:
    data = v1 if version == "v1" else v2
    caches, poses, _ = _cases(data, version)
    scorer = score_v1 if version == "v1" else score_v2
    _assert_same(
        score_batch(caches, poses, version),
        [scorer(c, p) for c, p in zip(caches, poses, strict=True)],
    )


# ---- (b) random trajectories on the golden metric caches ------------------------------------------
def random_trajectory(rng: np.random.Generator) -> np.ndarray:
    """(8, 3) float32-rounded local poses at 0.5 s: arcs, stops, reversing, sharp turns, lateral
    offsets, noise, hard acceleration / braking and 30 m/s."""
    kind = rng.choice(
        ["arc", "arc", "arc", "stop", "reverse", "sharp", "lateral", "jitter", "fast", "accel"]
    )
    speed, accel = rng.uniform(0, 15), rng.uniform(-3, 3)
    curvature, lateral, jitter = rng.uniform(-0.05, 0.05), 0.0, 0.0
    if kind == "stop":
        speed, accel = 0.0, 0.0
    elif kind == "reverse":
        speed, accel = -rng.uniform(0.5, 5), 0.0
    elif kind == "sharp":
        curvature, speed = rng.choice([-1, 1]) * rng.uniform(0.1, 0.5), rng.uniform(1, 10)
    elif kind == "lateral":
        lateral = rng.uniform(-4, 4)
    elif kind == "jitter":
        jitter = rng.uniform(0.05, 1.0)
    elif kind == "fast":
        speed, accel = rng.uniform(20, 30), 0.0
    elif kind == "accel":
        speed, accel = rng.uniform(0, 5), rng.uniform(2, 6)
    x = y = heading = 0.0
    poses = []
    for k in range(8):
        speed += accel * 0.5
        if kind != "reverse":
            speed = max(speed, 0.0)
        heading += curvature * speed * 0.5
        x += speed * 0.5 * np.cos(heading)
        y += speed * 0.5 * np.sin(heading)
        poses.append([x, y + lateral * (k + 1) / 8, heading])
    out = np.array(poses)
    if jitter:
        out += rng.normal(scale=jitter, size=out.shape) * np.array([1.0, 1.0, 0.2])
    return out.astype(np.float32).astype(np.float64)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_fast_equals_reference_on_random_trajectories(v1: dict, v2: dict, version: str) -> None:
    data = v1 if version == "v1" else v2
    rng = np.random.default_rng(20240 + (version == "v2"))
    scenes = [from_golden(s, version) for s in data["scenes"]]
    caches = [scenes[i] for i in rng.integers(len(scenes), size=RANDOM_PAIRS)]
    poses = np.stack([random_trajectory(rng) for _ in caches])
    # the first 40 on private copies (no cache shared inside the batch), the rest shared
    caches[:40] = [copy.deepcopy(c) for c in caches[:40]]
    scorer = score_v1 if version == "v1" else score_v2
    reference = [scorer(c, p) for c, p in zip(caches, poses, strict=True)]
    fast = score_batch(caches, poses, version)
    _assert_same(fast, reference)
    # the random set reaches every value of the discrete metrics
    seen = {(k, v) for r in reference for k, v in r.metrics.items() if k != "ego_progress"}
    for key in ("no_at_fault_collisions", "driving_direction_compliance"):
        assert {(key, 0.0), (key, 0.5), (key, 1.0)} <= seen
    for key in ("drivable_area_compliance", "time_to_collision_within_bound"):
        assert {(key, 0.0), (key, 1.0)} <= seen
    extra = (
        ("comfort",)
        if version == "v1"
        else ("traffic_light_compliance", "lane_keeping", "history_comfort")
    )
    for key in extra:
        assert {(key, 0.0), (key, 1.0)} <= seen


def test_score_versions_shares_the_simulation_and_agrees(v1: dict, v2: dict) -> None:
    c1, poses, _ = _cases(v1, "v1")
    c2, _, _ = _cases(v2, "v2")
    out = score_versions({"v1": (c1, poses), "v2": (c2, poses)})
    _assert_same(out["v1"], score_batch(c1, poses, "v1"))
    _assert_same(out["v2"], score_batch(c2, poses, "v2"))


PHASE_PAIRS = 240  # v1 + v2 requests of the both-versions identity check

HUMAN_FAILABLE = (  # the v2 metrics the human filter can rewrite from a human's 0
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "time_to_collision_within_bound",
    "lane_keeping",
)


def test_fast_equals_reference_both_versions_human_phase(v1: dict, v2: dict) -> None:
    """score_versions on v1 + v2 at once (one map pass, the drivable test of the proposals both
    versions share run once, the v2 human simulated and scored only where an agent fails a metric
    the human could fail) against the reference, bit for bit, on random and near-human
    trajectories; both branches of the human phase are taken, and PDM-Closed, the agent and the
    human meet in every combination of shared and private caches."""
    rng = np.random.default_rng(15)
    s1 = [from_golden(s, "v1") for s in v1["scenes"]]
    s2 = [from_golden(s, "v2") for s in v2["scenes"]]
    pick = rng.integers(len(s2), size=PHASE_PAIRS)
    poses = []
    for u in pick:
        if rng.random() < 0.5:  # near the human: the agent mostly passes what the human passes
            noise = rng.normal(scale=rng.choice([0.0, 0.02, 0.3]), size=(8, 3)) * [1, 1, 0.05]
            poses.append(s2[u].human_trajectory + noise)
        else:
            poses.append(random_trajectory(rng))
    poses = np.stack(poses).astype(np.float32).astype(np.float64)
    c1, c2 = [s1[u] for u in pick], [s2[u] for u in pick]
    c1[:30] = [copy.deepcopy(c) for c in c1[:30]]  # private copies: no map crop shared
    c2[:30] = [copy.deepcopy(c) for c in c2[:30]]
    for i in range(30, 90):  # a human that fails metrics too, so that the filter rewrites them
        c2[i] = copy.copy(c2[i])
        c2[i].human_trajectory = random_trajectory(rng)
    out = score_versions({"v1": (c1, poses), "v2": (c2, poses)}, chunk=97)
    ref1 = [score_v1(c, p) for c, p in zip(c1, poses, strict=True)]
    ref2 = [score_v2(c, p) for c, p in zip(c2, poses, strict=True)]
    _assert_same(out["v1"], ref1)
    _assert_same(out["v2"], ref2)
    unfiltered = [score_v2(c, p, False) for c, p in zip(c2, poses, strict=True)]
    passes = [all(r.metrics[k] == 1.0 for k in HUMAN_FAILABLE) for r in unfiltered]
    assert 0 < sum(passes) < len(passes)  # scenes without and with the human's phase
    # the filter changed something somewhere (the human phase is not idle)
    assert any(a.metrics != b.metrics for a, b in zip(ref2, unfiltered, strict=True))


def test_solve_solver_agrees_on_every_metric(v2: dict) -> None:
    rng = np.random.default_rng(7)
    scenes = [from_golden(s, "v2") for s in v2["scenes"]]
    caches = [scenes[i % len(scenes)] for i in range(60)]
    poses = np.stack([random_trajectory(rng) for _ in caches])
    fast = score_batch(caches, poses, "v2", solver="solve")
    reference = [score_v2(c, p) for c, p in zip(caches, poses, strict=True)]
    _assert_same(fast, reference, exact_states=False)
    for a, b in zip(fast, reference, strict=True):
        np.testing.assert_allclose(a.simulated, b.simulated, rtol=0, atol=1e-8)


# ---- kernels -------------------------------------------------------------------------------------------
def test_batched_simulation_is_bit_identical(v1: dict) -> None:
    rng = np.random.default_rng(3)
    caches, poses, _ = _cases(v1, "v1")
    from drift.scoring.fast.plan import plan_requests

    poses = poses + rng.normal(scale=0.3, size=poses.shape)
    plan = plan_requests(caches, poses, "v1", True)
    states = simulate_batch(plan.inputs, plan.initial)
    for u, cache in enumerate(plan.scenes):
        rows = np.flatnonzero(plan.prop_scene == u)
        expected = simulate_proposals(plan.inputs[rows], cache.ego_state)
        assert np.array_equal(states[rows], expected)
    # and the inputs are those of the reference path
    ref = simulate_trajectory(caches[0], poses[0])
    assert np.array_equal(states[plan.request_prop[0]], ref[1])


def test_ddc_windows_match_reference() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        P, T = 7, 41
        states = np.zeros((P, T, 11))
        steps = rng.choice([0.0, 0.05, 0.3, 1.0, 2.0], size=(P, T)) * rng.random((P, T))
        states[..., 0] = np.cumsum(steps, axis=1)
        areas = np.zeros((P, T, 3), dtype=bool)
        areas[..., 2] = rng.random((P, T)) < 0.7
        inside = rng.random((P, T)) < 0.2
        expected = M.driving_direction_compliance(states, areas, inside)
        centres = states[..., :2] + np.array([1.461, 0.0])
        d = np.concatenate(
            [np.zeros((P, 1)), np.linalg.norm(np.diff(centres, axis=1), axis=-1)], axis=1
        )
        d = np.where(inside, 0.0, np.where(areas[..., 2], d, 0.0))
        assert np.array_equal(ddc_batch(d), expected)


def test_lane_keeping_counter_matches_reference_logic() -> None:
    rng = np.random.default_rng(6)
    off = rng.random((500, 41)) < 0.8
    skip = rng.random((500, 41)) < 0.2
    expected = np.ones(500)
    for p in range(500):
        counter = 0
        for t in range(41):
            if skip[p, t]:
                continue
            counter = counter + 1 if off[p, t] else 0
            if counter >= M.LK_HORIZON:
                expected[p] = 0.0
                break
    assert np.array_equal(lane_keeping_counter(off, skip), expected)


def test_comfort_batch_matches_reference_where_certain(v2: dict) -> None:
    rng = np.random.default_rng(8)
    caches, poses, _ = _cases(v2, "v2")
    states = np.stack(
        [
            simulate_trajectory(c, p + rng.normal(scale=0.5, size=p.shape))[1]
            for c, p in zip(caches, poses, strict=True)
        ]
    )
    values, uncertain = comfort_batch(states, "v1")
    expected = np.array([comfort(states[[i, i]], "v1")[1] for i in range(len(states))])
    assert np.array_equal(values[~uncertain], expected[~uncertain])
    history = history_states(caches[0].past_times_us, caches[0].past_states)
    joined = np.concatenate(
        [np.broadcast_to(history, (len(states), *history.shape)), states], axis=1
    )
    values, uncertain = comfort_batch(joined, "v2")
    expected = np.array([history_comfort(history, states[[i]])[0] for i in range(len(states))])
    assert np.array_equal(values[~uncertain], expected[~uncertain])
    # a value exactly at a bound is flagged for the exact recomputation
    flat = states[:1].copy()
    flat[..., 5] = 2.4  # lon. acceleration at the strict upper bound
    assert comfort_batch(flat, "v1")[1][0]


# ---- optional: an embedded scene cache with PDM-Closed fields ------------------------------------------
def _embedded_cache() -> str | None:
    from drift.data.cache import SceneCache

    root = Path(__file__).resolve().parents[1] / "data"
    for manifest in sorted(root.glob("*/*/manifest.json")):
        try:
            cache = SceneCache(manifest.parent)
            if len(cache) and "pdm_states" in cache.scene(cache.tokens[0]).extras:
                return str(manifest.parent)
        except Exception:  # noqa: BLE001 (any unreadable cache: not this test's business)
            continue
    return None


def test_fast_equals_reference_on_embedded_scenes() -> None:
    path = _embedded_cache()
    if path is None:
        pytest.skip("no embedded scene cache with PDM-Closed fields under data/")
    from components.agents.reference import ConstantVelocityAgent
    from drift.data.cache import SceneCache
    from drift.scoring.metric_cache import from_scene

    cache = SceneCache(path)
    rng = np.random.default_rng(9)
    for version, scorer in (("v1", score_v1), ("v2", score_v2)):
        caches, poses = [], []
        for token in cache.tokens[:12]:
            scene = cache.scene(token)
            metric_cache = from_scene(scene, cache.map(scene.map_name), version)
            for plan in (
                ConstantVelocityAgent().plan(scene),
                scene.human_trajectory(),
                random_trajectory(rng),
            ):
                caches.append(metric_cache)
                poses.append(np.asarray(plan, dtype=np.float64))
        poses_a = np.stack(poses)
        _assert_same(
            score_batch(caches, poses_a, version),
            [scorer(c, p) for c, p in zip(caches, poses_a, strict=True)],
        )


# ---- the benchmark --------------------------------------------------------------------------------------
def test_bench_scorer_reports_rates_and_agreement(v1: dict, v2: dict) -> None:
    c1 = [from_golden(s, "v1") for s in v1["scenes"]]
    c2 = [from_golden(s, "v2") for s in v2["scenes"]]
    poses = np.stack([np.asarray(s["cases"][0]["trajectory_local"]) for s in v1["scenes"]])
    report = bench_scorer({"v1": c1, "v2": c2}, poses, repeats=1, workers=(1,), reference_limit=3)
    assert report["scenes"] == len(c1) and report["reference"]["scenes"] == 3
    assert report["fast"]["1"]["scenes_per_s"] > 0 and not report["agreement"]["mismatches"]
    assert report["machine"]["cpu_count"] >= 1


def test_drift_bench_cli(capsys: pytest.CaptureFixture) -> None:
    from drift.cli.bench import main

    code = main(
        [
            "scorer",
            "--golden",
            str(GOLDEN / "golden_v1.json"),
            str(GOLDEN / "golden_v2.json"),
            "--limit",
            "4",
            "--workers",
            "1",
            "--repeats",
            "1",
            "--reference-limit",
            "2",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "scenes/s" in out and "machine:" in out and "4/4 results identical" in out


def test_drift_bench_cli_bad_input_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from drift.cli import run
    from drift.cli.bench import main

    assert run(main, ["scorer", "--scenes", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
