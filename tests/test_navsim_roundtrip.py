"""Round trip: embedded scenes → NAVSIM formats (export-navsim) → the navsim reader → a scene
cache with bit-identical planner inputs and identical per-scene PDMS / EPDMS (issue 6)."""

from __future__ import annotations

import json
import math
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from drift.config import load_config
from drift.data.build import build_cache
from drift.data.cache import SceneCache
from drift.data.navsim.export import NETWORK_LOCATIONS, export_navsim, map_locations
from drift.data.navsim.formats import FRAME_KEYS, NUPLAN_LOCATIONS, NUPLAN_MAP_VERSIONS
from drift.data.scene import CURRENT_STATE, NUM_FRAMES
from drift.errors import DriftError
from drift.experiments.splits import ANNOTATE_HOOK
from tests.conftest import CURATION_OFF, tiny_synth_config
from tests.test_navsim_gpkg import _copy_gpkg
from tests.test_navsim_submission import NUMPY_123, pickle_globals

# pytest-xdist (pyproject.toml): the module on one worker, build, export, read-back once
pytestmark = pytest.mark.xdist_group("test_navsim_roundtrip")

pytest.importorskip("pyogrio")

# Agents are stored in the ego frame (navsim.md §1.2) and NAVSIM's reader rotates them back;
# the float grid of a rotation misses about a third of the velocities (and atan2(sin, cos) some
# headings), so they come back a few ulps off. PDM-Closed's progress, hence EP and the score,
# inherit that at ~1e-14; every discrete sub-metric comes back exactly.
CONTINUOUS = ("ego_progress", "score")


def navsim_config(root: Path, split: str, **changes) -> dict:
    cfg = OmegaConf.to_container(load_config("smoke").data.navsim, resolve=True)
    cfg.update(
        openscene_root=str(root),
        maps_root=str(root / "maps"),
        filters={split: str(root / "scene_filter" / f"{split}.yaml")},
    )
    cfg.update(changes)
    return cfg


def read_back(root: Path, out: Path, split: str = "test", workers: int = 1) -> dict:
    return build_cache(
        "navsim", split, 0, 0, out, 64, navsim_config(root, split), workers, False,
        ANNOTATE_HOOK, CURATION_OFF,
    )  # fmt: skip


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> SceneCache:
    """24 test scenes of Berlin (DRT: traffic lights, multi-lane roads) with the metric cache,
    in runs of 3 consecutive scenes (predecessor links)."""
    out = tmp_path_factory.mktemp("orig") / "test"
    synth = tiny_synth_config(
        networks=["DRT"], shard_size=24, sim_duration_s=150.0, scenes_per_run=3
    )
    build_cache("synth", "test", 24, 0, out, 64, synth, 1, False, ANNOTATE_HOOK, CURATION_OFF)
    return SceneCache(out)


@pytest.fixture(scope="module")
def exported(original: SceneCache, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("navsim")
    print(export_navsim(original.root, root, progress=False))
    return root


@pytest.fixture(scope="module")
def reread(exported: Path, tmp_path_factory: pytest.TempPathFactory) -> SceneCache:
    out = tmp_path_factory.mktemp("reread") / "test"
    read_back(exported, out, workers=2)
    return SceneCache(out)


def test_exported_pickles_have_navsim_keys(exported: Path) -> None:
    logs = sorted((exported / "navsim_logs" / "test").glob("*.pkl"))
    assert logs
    for path in logs:
        frames = pickle.loads(path.read_bytes())
        assert isinstance(frames, list) and len(frames) >= NUM_FRAMES
        for frame in frames:
            assert tuple(frame) == FRAME_KEYS  # navsim.md §1.2, exactly and in order
            assert frame["log_name"] == path.stem
            assert frame["map_location"] == "us-nv-las-vegas-strip"  # DRT's nuPlan location


def test_log_pickles_open_under_numpy_1x(exported: Path) -> None:
    """NAVSIM pins numpy 1.23 (navsim.md §5.2), which has no numpy._core: the log pickles name
    only globals it resolves, so its filter_scenes opens them."""
    logs = sorted((exported / "navsim_logs" / "test").glob("*.pkl"))
    for path in logs:
        data = path.read_bytes()
        found = pickle_globals(data)
        assert not [m for m, _ in found if m == "numpy._core" or m.startswith("numpy._core.")]
        assert found <= NUMPY_123, (path.name, found - NUMPY_123)
        assert data[:2] == b"\x80\x04"  # protocol 4, NAVSIM's Python 3.9 default


def _navsim_sensors(config: dict, iteration: int) -> list[str]:
    """NAVSIM's SensorConfig.get_sensors_at_iteration (navsim/common/dataclasses.py)."""
    return [
        name
        for name, include in config.items()
        if (isinstance(include, bool) and include)
        or (isinstance(include, list) and iteration in include)
    ]


def test_readme_names_the_sensor_config_that_loads(original: SceneCache, exported: Path) -> None:
    """Only the history frames' CAM_F0 exists: NAVSIM's Scene loading (sensors of all 14 frames,
    Scene.from_scene_dict_list) opens every scene with the README's SensorConfig, and would miss
    files with build_all_sensors()."""
    from drift.data.navsim.export_readme import SENSOR_CONFIG, sensor_config_call
    from drift.data.navsim.logs import load_filter, load_log, scene_windows

    call = "SensorConfig(cam_f0=[0, 1, 2, 3], cam_l0=False, cam_l1=False, cam_l2=False, "
    call += "cam_r0=False, cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=False)"
    assert sensor_config_call() == call and call in (exported / "README.md").read_text()
    filt = load_filter(str(exported / "scene_filter" / "test.yaml"))
    blobs = exported / "sensor_blobs" / "test"
    configs = {"readme": SENSOR_CONFIG, "all": dict.fromkeys(SENSOR_CONFIG, True)}
    missing, scenes = dict.fromkeys(configs, 0), 0
    for path in sorted((exported / "navsim_logs" / "test").glob("*.pkl")):
        frames = load_log(path)
        for start in scene_windows(frames, filt):
            scenes += 1
            for k, frame in enumerate(frames[start : start + filt.num_frames]):
                for key, config in configs.items():
                    names = _navsim_sensors(config, k)
                    files = [
                        frame["cams"][n.upper()]["data_path"] for n in names if n != "lidar_pc"
                    ]
                    files += [frame["lidar_path"]] if "lidar_pc" in names else []
                    missing[key] += sum(not (blobs / f).is_file() for f in files)
    assert scenes == len(original)
    assert missing["readme"] == 0 and missing["all"] > 0


def test_inputs_are_bit_identical(original: SceneCache, reread: SceneCache) -> None:
    assert sorted(reread.tokens) == sorted(original.tokens)
    assert not reread.manifest.get("problems")
    linked = 0
    for token in original.tokens:
        a, b = original.scene(token), reread.scene(token)
        # what a planner sees (navsim.md §1.3 AgentInput) and its training target
        np.testing.assert_array_equal(a.history_poses(), b.history_poses())
        np.testing.assert_array_equal(a.ego_status(), b.ego_status())
        np.testing.assert_array_equal(a.driving_command, b.driving_command)
        np.testing.assert_array_equal(a.human_trajectory(), b.human_trajectory())
        # what the scorer reads
        np.testing.assert_array_equal(a.ego_poses, b.ego_poses)
        # the map comes back under the nuPlan location it was exported as (DRT: Las Vegas)
        assert (a.timestamp_us, NETWORK_LOCATIONS[a.map_name], a.predecessor_token) == (
            b.timestamp_us,
            b.map_name,
            b.predecessor_token,
        )
        assert a.agent_tokens == b.agent_tokens
        for name in ("agent_frame", "agent_track", "agent_type"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        # agents are scorer inputs, stored in the ego frame by the format (navsim.md §1.2): box
        # x, y and size come back bit-exact; a heading passes NAVSIM's wrap atan2(sin, cos) and
        # a velocity a rotation, whose float grids miss some values: a few ulps off there
        np.testing.assert_array_equal(
            a.agent_box[:, [0, 1, 3, 4, 5]], b.agent_box[:, [0, 1, 3, 4, 5]]
        )
        np.testing.assert_allclose(a.agent_box[:, 2], b.agent_box[:, 2], rtol=0, atol=2e-15)
        np.testing.assert_allclose(a.agent_velocity, b.agent_velocity, rtol=0, atol=1e-14)
        assert a.route_roadblock_ids == b.route_roadblock_ids
        assert a.route_lane_ids == b.route_lane_ids
        assert a.tl_connector_ids == b.tl_connector_ids
        frames = CURRENT_STATE % 5 + 5 * np.arange(NUM_FRAMES)  # the 2 Hz frames' states
        red_a = a.tl_state[frames] == 2
        red_b = b.tl_state[frames] == 2
        np.testing.assert_array_equal(red_a, red_b)  # NAVSIM keeps is_red only (§1.2)
        # PDM-Closed, recomputed by the reader's build: agents a few ulps off move it by less
        # than 1e-9 m (its route and centerline come back exactly)
        np.testing.assert_array_equal(a.extras["pdm_centerline"], b.extras["pdm_centerline"])
        np.testing.assert_allclose(a.extras["pdm_states"], b.extras["pdm_states"], atol=1e-9)
        assert a.extras["pdm_route_lane_ids"] == b.extras["pdm_route_lane_ids"]
        linked += bool(a.predecessor_token)
        # camera frames: JPEG is lossy, so close but not bit-identical (quality 95, 4:4:4)
        ia = np.asarray(original.images(token), dtype=np.float64)
        ib = np.asarray(reread.images(token), dtype=np.float64)
        assert ia.shape == ib.shape
        mse = float(np.mean((ia - ib) ** 2))
        assert 10 * np.log10(255**2 / max(mse, 1e-12)) > 30.0
    assert linked > 0
    assert any(len(original.scene(t).tl_connector_ids) for t in original.tokens)


def _scores(cache: SceneCache, agent: str, tmp: Path) -> dict:
    from drift.experiments.predict import predict_agent
    from drift.scoring.evaluate import evaluate

    path = tmp / f"{agent}-{cache.root.parent.name}.npz"
    predict_agent(agent, cache.root, path, progress=False)
    from drift.data.predictions import load_predictions

    results = evaluate(cache.root, load_predictions(path), ("pdms", "epdms"), progress=False)
    return {
        name: {row["token"]: {k: v for k, v in row.items() if k != "valid"} for row in rows}
        for name, rows in results.items()
    }


@pytest.mark.parametrize("agent", ["human", "constant_velocity", "pdm_closed"])
def test_scores_are_identical(
    original: SceneCache, reread: SceneCache, agent: str, tmp_path: Path
) -> None:
    a, b = _scores(original, agent, tmp_path), _scores(reread, agent, tmp_path)
    for metric in ("pdms", "epdms"):
        assert a[metric].keys() == b[metric].keys()
        for token in a[metric]:
            ra, rb = a[metric][token], b[metric][token]
            assert ra.keys() == rb.keys()
            for key in ra:
                if key in CONTINUOUS:  # through PDM-Closed's progress: see the module doc
                    assert abs(ra[key] - rb[key]) <= 1e-12, (metric, token, key)
                else:  # every discrete sub-metric (and the token) exactly, NaN as NaN
                    nan = isinstance(ra[key], float) and math.isnan(ra[key])
                    assert (nan and math.isnan(rb[key])) or ra[key] == rb[key], (metric, token, key)


def test_build_is_resumable_and_reports_bad_inputs(exported: Path, tmp_path: Path) -> None:
    """Malformed inputs are reported per scene (or log) and counted; the rest is built."""
    root = tmp_path / "navsim"
    shutil.copytree(exported, root)
    logs = sorted((root / "navsim_logs" / "test").glob("*.pkl"))
    # 1. a truncated log pickle
    data = logs[0].read_bytes()
    logs[0].write_bytes(data[: len(data) // 2])
    # 2. a missing history JPEG of one scene of another log
    frames = pickle.loads(logs[1].read_bytes())
    jpeg = root / "sensor_blobs" / "test" / frames[3]["cams"]["CAM_F0"]["data_path"]
    jpeg.unlink()
    # 3. a log without annotations
    frames = pickle.loads(logs[2].read_bytes())
    for frame in frames:
        del frame["anns"]
    logs[2].write_bytes(pickle.dumps(frames))
    # 4. a map without a required layer (one log's location), 5. an unknown location
    versions_path = root / "maps" / "nuplan-maps-v1.0.json"
    versions = json.loads(versions_path.read_text())
    (root / "maps" / "broken-town" / "1.0").mkdir(parents=True)
    broken = root / "maps" / "broken-town" / "1.0" / "map.gpkg"
    drt = root / "maps" / "us-nv-las-vegas-strip" / "9.15.1915" / "map.gpkg"  # DRT's location
    _copy_gpkg(drt, broken, skip=("lanes_polygons",))
    versions["broken-town"] = {"version": "1.0", "layers": {}}
    versions_path.write_text(json.dumps(versions))
    for log, location in ((logs[3], "broken-town"), (logs[4], "atlantis")):
        frames = pickle.loads(log.read_bytes())
        for frame in frames:
            frame["map_location"] = location
        log.write_bytes(pickle.dumps(frames))
    # 6. a filter token that is in no log
    filt = root / "scene_filter" / "test.yaml"
    filt.write_text(filt.read_text().replace("tokens:\n", "tokens:\n- 0123456789abcdef\n", 1))
    out = tmp_path / "cache"
    manifest = read_back(root, out)
    problems = manifest["problems"]
    assert problems["log unreadable"] == 1
    assert problems["camera JPEG"] >= 1
    assert problems["missing annotations"] >= 1
    assert problems["token not in logs"] >= 1  # the invented one and the truncated log's
    assert problems["map unreadable"] >= 1 and problems["unknown map location"] >= 1
    assert manifest["count"] > 0
    listed = (out / "problems.json").read_text()
    for needle in (logs[0].name, jpeg.name, "0123456789abcdef", "lanes_polygons", "atlantis"):
        assert needle in listed, needle
    assert all("\n" not in p["message"] for p in json.loads(listed))  # one line each
    # rerun: nothing rebuilt, same manifest
    assert read_back(root, out)["content_hash"] == manifest["content_hash"]


def test_export_holds_all_four_nuplan_locations(exported: Path) -> None:
    """nuPlan's GPKGMapsDB opens the map of every location in its list when it starts and NAVSIM
    asserts map_name in that list (navsim.md §2): all four exist, in the index with the v1.0
    package's versions, each with every layer (geometry types: test_navsim_gpkg.py)."""
    import pyogrio

    from drift.data.navsim.gpkg import NUPLAN_LAYERS
    from drift.data.navsim.gpkg_reader import read_gpkg
    from tests.test_navsim_gpkg import NUPLAN_GEOMETRY

    versions = json.loads((exported / "maps" / "nuplan-maps-v1.0.json").read_text())
    assert versions == {
        loc: {"version": NUPLAN_MAP_VERSIONS[loc], "layers": {}} for loc in NUPLAN_LOCATIONS
    }
    for location, entry in versions.items():
        path = exported / "maps" / location / entry["version"] / "map.gpkg"
        names = {str(name) for name, _ in pyogrio.list_layers(path)}
        assert set(NUPLAN_LAYERS) <= names  # navsim.md §2 layer names
        for layer, geometry_type in NUPLAN_GEOMETRY.items():
            assert pyogrio.read_info(path, layer=layer)["geometry_type"] == geometry_type
        layers = read_gpkg(path, location)
        # the scenes' network where they drive, every other location without objects
        assert bool(layers.lanes) == (location == "us-nv-las-vegas-strip"), location


def test_every_network_has_its_own_location(original: SceneCache, tmp_path: Path) -> None:
    # the four embedded networks on the four nuPlan locations, one each
    assert sorted(map_locations(list(NETWORK_LOCATIONS))) == sorted(NETWORK_LOCATIONS)
    assert sorted(NETWORK_LOCATIONS.values()) == sorted(NUPLAN_LOCATIONS)
    assert map_locations(["las_vegas", "sg-one-north"]) == {  # NAVSIM data keeps its location
        "las_vegas": "us-nv-las-vegas-strip",
        "sg-one-north": "sg-one-north",
    }
    # aliases for networks the scenes do not use are accepted (one set of flags for any cache)
    swap = {"DRT": "sg-one-north", "A10KW": "us-nv-las-vegas-strip", "fkk_in": "us-ma-boston"}
    assert map_locations(["DRT"], swap) == {"DRT": "sg-one-north"}
    root = tmp_path / "navsim"
    summary = export_navsim(original.root, root, map_aliases=swap, progress=False)
    assert "DRT as sg-one-north" in summary
    log = next((root / "navsim_logs" / "test").glob("*.pkl"))
    assert {f["map_location"] for f in pickle.loads(log.read_bytes())} == {"sg-one-north"}
    for location in NUPLAN_LOCATIONS:
        assert (root / "maps" / location / NUPLAN_MAP_VERSIONS[location] / "map.gpkg").is_file()
    # bad aliases: one line naming the problem, nothing exported
    cases = {
        "both go to us-ma-boston": (["DRT", "bs3d"], {"DRT": "us-ma-boston"}),
        "not a nuPlan location": (["DRT"], {"DRT": "berlin"}),
        "no such map or network": (["DRT"], {"atlantis": "us-ma-boston"}),
        "no nuPlan location; give --map-alias atlantis=LOCATION": (["atlantis"], {}),
    }
    for needle, (maps, aliases) in cases.items():
        with pytest.raises(DriftError, match=needle) as err:
            map_locations(maps, aliases)
        assert "\n" not in str(err.value)
    with pytest.raises(DriftError, match="not a nuPlan location"):
        export_navsim(original.root, tmp_path / "bad", map_aliases={"DRT": "x"}, progress=False)
    assert not (tmp_path / "bad").exists()


def test_cli_export_and_build(original: SceneCache, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    """The two commands of the README's "Real NAVSIM data" section, end to end."""
    from drift.cli import run
    from drift.cli.data import main

    root = tmp_path / "navsim"
    assert run(main, ["export-navsim", "--scenes", str(original.root), "--out", str(root),
                      "--no-progress"]) == 0  # fmt: skip
    build = [
        "build", "--source", "navsim", "--profile", "smoke", "--split", "test",
        "--openscene-root", str(root), "--maps-root", str(root / "maps"),
        "--filter", str(root / "scene_filter" / "test.yaml"), "--out", str(tmp_path / "cache"),
        "--workers", "2", "--no-progress",
    ]  # fmt: skip
    assert run(main, build) == 0
    assert f"{len(original)} scenes" in capsys.readouterr().out
    # bad input: one line, exit 2, nothing written
    bad = [*build[:11], "--filter", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "x")]
    assert run(main, [*bad, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "nope.yaml" in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_scenes_of_all_four_networks(tmp_path: Path) -> None:
    """Issue 12's case: scenes of every embedded network export to one folder whose logs name
    nuPlan locations only, each network's map at its own location, read back whole (1 minute)."""
    synth = tiny_synth_config(networks=list(NETWORK_LOCATIONS), shard_size=4, sim_duration_s=150.0)
    orig = tmp_path / "orig" / "test"
    build_cache("synth", "test", 16, 0, orig, 64, synth, 1, False, ANNOTATE_HOOK, CURATION_OFF)
    cache = SceneCache(orig)
    assert sorted(cache.manifest["maps"]) == sorted(NETWORK_LOCATIONS)  # every network's map
    root = tmp_path / "navsim"
    export_navsim(orig, root, progress=False)
    for path in (root / "navsim_logs" / "test").glob("*.pkl"):
        for frame in pickle.loads(path.read_bytes()):
            assert frame["map_location"] in NUPLAN_LOCATIONS
    from drift.data.navsim.source import load_map

    for network, location in NETWORK_LOCATIONS.items():
        layers = load_map(str(root / "maps"), location)
        assert list(layers.lanes) == list(cache.map(network).lanes), network
    reread = tmp_path / "reread" / "test"
    manifest = read_back(root, reread)
    assert not manifest.get("problems") and manifest["count"] == len(cache)
    by_token = {s.token: s.map_name for s in SceneCache(reread)}
    assert by_token == {t: NETWORK_LOCATIONS[cache.scene(t).map_name] for t in cache.tokens}


@pytest.mark.slow
def test_round_trip_200_scenes(tmp_path: Path) -> None:
    """Issue 6's acceptance size: 200 curated embedded test scenes (about 6 minutes)."""
    synth = tiny_synth_config(networks=["DRT", "bs3d"], shard_size=50, sim_duration_s=240.0)
    orig = tmp_path / "orig" / "test"
    curation = dict(CURATION_OFF, enabled=True, cv_max_pdms=0.8)
    build_cache("synth", "test", 200, 0, orig, 64, synth, 2, False, ANNOTATE_HOOK, curation)
    export_navsim(orig, tmp_path / "navsim", progress=False)
    read_back(tmp_path / "navsim", tmp_path / "reread" / "test", workers=2)
    a, b = SceneCache(orig), SceneCache(tmp_path / "reread" / "test")
    assert sorted(a.tokens) == sorted(b.tokens) and len(a) == 200
    for token in a.tokens:
        sa, sb = a.scene(token), b.scene(token)
        np.testing.assert_array_equal(sa.history_poses(), sb.history_poses())
        np.testing.assert_array_equal(sa.ego_status(), sb.ego_status())
        np.testing.assert_array_equal(sa.driving_command, sb.driving_command)
        assert sa.predecessor_token == sb.predecessor_token
    for agent in ("human", "constant_velocity"):
        sa, sb = _scores(a, agent, tmp_path), _scores(b, agent, tmp_path)
        for metric in ("pdms", "epdms"):
            for token, row in sa[metric].items():
                other = sb[metric][token]
                for key in row:
                    if key in CONTINUOUS:
                        assert abs(row[key] - other[key]) <= 1e-12
                    elif not (isinstance(row[key], float) and math.isnan(row[key])):
                        assert row[key] == other[key], (metric, token, key)


@pytest.mark.slow
def test_component_table_on_navsim_data(
    original: SceneCache, drt_cache: SceneCache, tmp_path: Path
) -> None:
    """The paper's command path on NAVSIM-format data: drift-ablate builds its splits with the
    navsim source (from exported embedded scenes), trains, scores and writes Table IV."""
    import subprocess
    import sys

    from tests.test_ablate import TINY

    root = tmp_path / "navsim"
    export_navsim(drt_cache.root, root, progress=False)  # split "train"
    export_navsim(original.root, root, progress=False)  # split "test"
    navsim = [
        "data.source=navsim", f"data.navsim.openscene_root={root}",
        f"data.navsim.maps_root={root / 'maps'}",
        f"data.navsim.filters.train={root / 'scene_filter' / 'train.yaml'}",
        f"data.navsim.filters.test={root / 'scene_filter' / 'test.yaml'}",
    ]  # fmt: skip
    command = [
        sys.executable, "-m", "drift.cli.ablate", "--grid", "component_table", "--profile",
        "smoke", "--data-dir", str(tmp_path / "data"), "--runs", str(tmp_path / "runs"),
        "--reports", str(tmp_path / "reports"), "--no-progress", "--jobs", "1",
        *[f"--set={o}" for o in [*TINY, *navsim]],
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=1500)
    assert result.returncode == 0, result.stderr[-3000:]
    report = (tmp_path / "reports" / "component_table-smoke.md").read_text()
    assert "| Full DRIFT |" in report and f"scenes: {len(original)}" in report
    assert (tmp_path / "data" / "navsim" / "smoke-test" / "manifest.json").exists()
