"""The fast PDM-Closed (drift/scoring/fast/pdm_closed.py) against the reference one: the same
chosen proposals, trajectories, centerline and route on real SUMO scenes and on the golden cases,
and the build's curation (drift/scoring/curation.py) keeping the same scenes with the same
fields."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from drift.data.cache import SceneCache
from drift.errors import ConfigError
from drift.scoring.curation import (
    annotate,
    implementation,
    pdm_closed_inputs,
    reference_scores,
    store_pdm_closed,
)
from drift.scoring.fast.pdm_closed import pdm_closed_fast
from drift.scoring.golden import golden_map_layers
from drift.scoring.metric_cache import from_golden
from drift.scoring.reference.pdm_closed import (
    golden_detections,
    golden_red_connectors,
    pdm_closed,
)

GOLDEN = Path(__file__).parent / "data" / "golden" / "golden_v1.json"
CURATION = {"metric_cache": True, "enabled": True, "drop_human_failures": True, "cv_max_pdms": 0.8}


def _same(reference, fast) -> None:  # noqa: ANN001 (PDMClosedResult)
    assert fast.debug["chosen"] == reference.debug["chosen"]
    assert fast.debug["chosen_v2"] == reference.debug["chosen_v2"]
    # bit-identical: the IDM unroll, the 15 scores of both rankings and the stored fields
    np.testing.assert_array_equal(fast.debug["proposals"], reference.debug["proposals"])
    np.testing.assert_array_equal(fast.debug["leading"], reference.debug["leading"])
    np.testing.assert_array_equal(fast.debug["idm"], reference.debug["idm"])
    np.testing.assert_array_equal(fast.debug["simulated"], reference.debug["simulated"])
    np.testing.assert_array_equal(fast.debug["scores"], reference.debug["scores"])
    np.testing.assert_array_equal(fast.debug["scores_v2"], reference.debug["scores_v2"])
    for name in ("times_us", "states", "states_v2", "centerline"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(reference, name), err_msg=name)
    assert fast.route_lane_ids == reference.route_lane_ids
    assert fast.route_roadblock_ids == reference.route_roadblock_ids


DRT_SCENES = 12  # of the Berlin cache (multi-lane roads, traffic lights): enough variety


@pytest.fixture(scope="module")
def sumo_results(tiny_cache: SceneCache, drt_cache: SceneCache) -> list[tuple]:
    """(scene, layers, reference result, fast result) of every scene of the tiny SUMO cache and
    of the first scenes of the Berlin one."""
    out = []
    scenes = [(tiny_cache, s) for s in tiny_cache]
    scenes += [(drt_cache, drt_cache.scene(t)) for t in drt_cache.tokens[:DRT_SCENES]]
    for cache, scene in scenes:
        layers = cache.map(scene.map_name)
        args = pdm_closed_inputs(scene)
        out.append((scene, layers, pdm_closed(layers, *args), pdm_closed_fast(layers, *args)))
    return out


def test_fast_equals_reference_on_sumo_scenes(sumo_results: list[tuple]) -> None:
    assert len(sumo_results) >= 20 + DRT_SCENES
    for _, _, reference, fast in sumo_results:
        _same(reference, fast)
    # the scenes exercise the lead-agent search: on the centerline (proposals 0-4) some update
    # finds an object ahead (lead progress other than the free-driving path length)
    ahead = 0
    for _, _, reference, _ in sumo_results:
        free = shapely.length(shapely.linestrings(reference.centerline[:, :2]))
        ahead += int((reference.debug["leading"][:5, 2:41:2, 0] != free).any())
    assert ahead > 0
    # and the ranking is not trivial: some scene has proposals of different scores
    assert any(np.ptp(r.debug["scores"]) > 0 for _, _, r, _ in sumo_results)


def test_fast_equals_reference_on_golden_cases() -> None:
    if not GOLDEN.exists():
        pytest.skip("golden_v1.json is missing")
    scenes = json.loads(GOLDEN.read_text())["scenes"]
    for scene in scenes:
        cache = from_golden(scene, "v1")
        args = (
            golden_map_layers(scene),
            cache.ego_state,
            cache.time_us,
            list(scene["route_roadblock_ids"]),
            golden_detections(scene),
            golden_red_connectors(scene),
        )
        _same(pdm_closed(*args), pdm_closed_fast(*args))


def _copy(scene):  # noqa: ANN001, ANN202 (Scene)
    return dataclasses.replace(scene, extras=dict(scene.extras))


def test_fast_curation_keeps_the_same_scenes(sumo_results: list[tuple]) -> None:
    """annotate with the fast PDM-Closed keeps exactly the scenes the reference path keeps, with
    the same fields."""
    decisions = []
    for scene, layers, reference, _ in sumo_results:
        expected = _copy(scene)
        store_pdm_closed(expected, reference)
        scores = reference_scores(expected, layers)
        failed = min(scores["human_nc"], scores["human_dac"], scores["human_ttc"]) < 1.0
        keep_expected = not failed and scores["cv_pdms"] < CURATION["cv_max_pdms"]
        ours = _copy(scene)
        kept = annotate(ours, layers, dict(CURATION, pdm_closed="fast"))
        assert kept == keep_expected
        if kept:
            expected.extras["curation_scores"] = scores
            assert ours.extras.keys() == expected.extras.keys()
            for key, value in expected.extras.items():
                if isinstance(value, np.ndarray):
                    np.testing.assert_array_equal(ours.extras[key], value, err_msg=key)
                else:
                    assert ours.extras[key] == value, key
        decisions.append((failed, kept))
    assert any(kept for _, kept in decisions)  # the fixture keeps some scenes and drops others
    assert not all(kept for _, kept in decisions)


def test_switch_back_to_the_reference(sumo_results: list[tuple]) -> None:
    assert implementation({}) == "fast"
    assert implementation({"pdm_closed": "reference"}) == "reference"
    with pytest.raises(ConfigError, match="pdm_closed"):
        implementation({"pdm_closed": "quick"})
    scene, layers, reference, _ = sumo_results[0]
    ours = _copy(scene)
    assert annotate(ours, layers, dict(CURATION, enabled=False, pdm_closed="reference"))
    np.testing.assert_array_equal(ours.extras["pdm_states"], reference.states)
    np.testing.assert_array_equal(ours.extras["pdm_states_v2"], reference.states_v2)


def test_the_switch_is_no_part_of_the_build_request_or_the_config_hash() -> None:
    """fast / reference give the same fields, so a curated cache built before the switch existed
    (its build.json without the key) or with the other value is the same request, and the run
    config hash (grid cells, shared training runs) does not move with it."""
    from drift.config import load_config
    from drift.data.build import recorded_config
    from drift.experiments.runs import config_hash

    old = dict(CURATION)
    old.pop("pdm_closed", None)
    for value in ("fast", "reference"):
        assert recorded_config(annotate, dict(CURATION, pdm_closed=value)) == old
    assert recorded_config(None, None) is None
    assert recorded_config(annotate, dict(CURATION, cv_max_pdms=0.5)) != old  # result keys stay
    fast = load_config("smoke", ["data.curation.pdm_closed=fast"])
    reference = load_config("smoke", ["data.curation.pdm_closed=reference"])
    assert config_hash(fast) == config_hash(reference)
    assert config_hash(fast) != config_hash(load_config("smoke", ["data.curation.cv_max_pdms=0.5"]))
