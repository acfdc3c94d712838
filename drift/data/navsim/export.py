"""Write any scene cache in NAVSIM's formats (navsim.md §1–2): the reader's round-trip fixture,
and the embedded benchmark for the official toolkit.

Layout under ``out`` (OPENSCENE_DATA_ROOT and NUPLAN_MAPS_ROOT in one)::

    navsim_logs/<split>/<log>.pkl                 one log per chain of consecutive scenes
    sensor_blobs/<split>/<log>/CAM_F0/<token>.jpg  the history frames' front camera
    README.md                                     what exists, the SensorConfig that loads it
    maps/nuplan-maps-v1.0.json                    the four nuPlan locations → version
    maps/<location>/<version>/map.gpkg             nuPlan layers (drift.data.navsim.gpkg_writer)
    scene_filter/<split>.yaml                     NAVSIM SceneFilter listing every scene token

Maps. nuPlan's map DB opens all four of its locations when it starts and NAVSIM accepts no other
map name (navsim.md §2), so every network is written under one nuPlan location
(:data:`NETWORK_LOCATIONS`, ``--map-alias`` overrides), every location without scenes gets a map
with every layer and no objects, and the index names all four with the v1.0 package's versions.
Read back, the scenes' ``map_name`` is that location.

Scenes linked by ``predecessor_token`` (the same ego 0.5 s apart) share one log, so each frame is
written once and the reader recovers the predecessor link. Ego-frame annotations are written so
that the reader's transform (navsim.md §1.6) returns the cache's float64 values bit-exactly, and
quaternions so that NAVSIM's yaw returns the heading exactly (``formats.quaternion_of_yaw``).
Log pickles name numpy's rebuilders by their NumPy 1.x paths (:mod:`drift.data.navsim.pickles`),
which NAVSIM's pinned NumPy 1.23 and NumPy 2 both read.
What the format cannot carry: the 10 Hz ego states between frames (the reader interpolates, as
NAVSIM does), yellow lights (NAVSIM keeps is_red only), camera pixels bit-exactly (JPEG is lossy:
quality 95, 4:4:4), the seven cameras besides CAM_F0 and the lidar (entries carry calibration
and paths, no files), and the metric-cache extras (the reader's build recomputes them).

Over 400 lines because the export is one pipeline whose steps (chains of scenes, ego-frame
annotations that invert the reader's transform bit-exactly, camera entries, map locations)
share the reader's conventions; split apart, each would need the others to be checked.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drift.data.atomic import atomic_write_bytes
from drift.data.cache import SceneCache
from drift.data.map import MapLayers
from drift.data.navsim.export_readme import readme_text, sensor_config_call
from drift.data.navsim.formats import (
    CAMERAS,
    LOGS_DIR,
    MAP_ALIASES,
    MAP_VERSION,
    NUPLAN_LOCATIONS,
    NUPLAN_MAP_VERSIONS,
    NUPLAN_UTM_CRS,
    SENSORS_DIR,
    global_to_local_boxes,
    local_to_global_boxes,
    quaternion_of_yaw,
    rotate,
)
from drift.data.navsim.images import write_jpeg
from drift.data.navsim.logs import write_filter
from drift.data.navsim.pickles import dumps
from drift.data.scene import (
    AGENT_TYPES,
    CURRENT_FRAME,
    NUM_FRAMES,
    NUM_HISTORY_FRAMES,
    TL_RED,
    Scene,
)
from drift.errors import DriftError

# The nuPlan location each embedded network is written under: a choice of this project (nuPlan
# and NAVSIM open only their four locations, navsim.md §2), one network per location so that no
# two share a map, paired by character; --map-alias overrides
NETWORK_LOCATIONS = {
    "DRT": "us-nv-las-vegas-strip",  # Berlin arterials with signals: the Strip's arterials
    "bs3d": "us-ma-boston",  # Braunschweig old town, narrow streets: Boston's
    "fkk_in": "us-pa-pittsburgh-hazelwood",  # Ingolstadt, wide multi-lane junctions
    "A10KW": "sg-one-north",  # the Berlin ring motorway area: the one left
}
UNKNOWN_COMMAND = np.array([0, 0, 0, 1], dtype=np.int64)  # navsim.md §1.2: (l, s, r, unknown)
# sumo.md / drift.data.synth.camera: the nuPlan CAM_F0 rig at 1920 px, scaled to the frames
CAM_F0 = {"fx": 1545.0, "cx": 960.0, "cy": 560.0, "translation": (1.62, -0.01, 1.52)}
# float neighbours (in ulps) searched for an ego-frame value that the reader maps back exactly.
# Box positions always find one (ego-frame values are far finer than global ones); a rotated
# velocity often has none (both grids alike: about a third of the targets are unreachable), and
# a heading through NAVSIM's atan2(sin, cos) wrap misses some: those stay within a few ulps
NEIGHBOURS = np.array(
    sorted(
        ((i, j) for i in range(-3, 4) for j in range(-3, 4)),
        key=lambda o: (abs(o[0]) + abs(o[1]), o),
    ),
    dtype=np.float64,
)


def _hex(*parts: object) -> str:
    return hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:16]


def _consistent(prev: Scene, nxt: Scene) -> bool:
    """True when ``nxt`` is ``prev`` one frame later: the 13 shared frames agree exactly."""
    if prev.map_name != nxt.map_name or nxt.timestamp_us - prev.timestamp_us != 500_000:
        return False
    if not (
        np.array_equal(prev.ego_poses[1:], nxt.ego_poses[:-1])
        and np.array_equal(prev.ego_velocity[1:], nxt.ego_velocity[:-1])
        and np.array_equal(prev.ego_acceleration[1:], nxt.ego_acceleration[:-1])
        and np.array_equal(prev.driving_command[1:], nxt.driving_command[:-1])
    ):
        return False
    for f in range(NUM_FRAMES - 1):
        a, b = _frame_agents(prev, f + 1), _frame_agents(nxt, f)
        if a[0] != b[0] or not all(np.array_equal(x, y) for x, y in zip(a[1:], b[1:], strict=True)):
            return False
    return True


def _frame_agents(scene: Scene, f: int) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    boxes, velocities, types, tracks = scene.agents_at(f)
    return [scene.agent_tokens[int(t)] for t in tracks], boxes, velocities, types


def chains(cache: SceneCache) -> tuple[list[list[Scene]], int]:
    """Scenes grouped into runs linked by predecessor (each run one log), and the number of
    predecessor links that could not be kept (the two scenes disagree on a shared frame)."""
    scenes = {s.token: s for s in cache}
    successor: dict[str, str] = {}
    broken = 0
    for token, scene in scenes.items():
        pred = scenes.get(scene.predecessor_token)
        if pred is None:
            continue
        if pred.token in successor or not _consistent(pred, scene):
            broken += 1
            continue
        successor[pred.token] = token
    linked = set(successor.values())
    runs = []
    for token in scenes:
        if token in linked:
            continue
        run = [scenes[token]]
        while run[-1].token in successor:
            run.append(scenes[successor[run[-1].token]])
        runs.append(run)
    return runs, broken


def _refine(target: np.ndarray, local: np.ndarray, forward, inverse) -> tuple[np.ndarray, int]:  # noqa: ANN001
    """Make ``forward(local) == target`` bit-exactly where the float grid allows: one
    correction step, then a search of the float neighbours of each row's first two values.
    Returns ``local`` and the number of rows still off (by an ulp)."""
    local = local + inverse(target - forward(local))
    off = np.flatnonzero((target != forward(local)).any(axis=1))
    for r in off:
        candidates = np.repeat(local[r : r + 1], len(NEIGHBOURS), axis=0)
        candidates[:, :2] += NEIGHBOURS * np.spacing(local[r, :2])
        hit = np.flatnonzero((forward(candidates)[:, :2] == target[r, :2]).all(axis=1))
        if len(hit):
            local[r, :2] = candidates[hit[0], :2]
    return local, int((target != forward(local)).any(axis=1).sum())


def _local_boxes(boxes: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, int]:
    """(n, 3) ego-frame (x, y, yaw) that the reader maps back to the global ``boxes`` exactly."""
    h0 = float(pose[2])

    def inverse(error: np.ndarray) -> np.ndarray:
        return np.column_stack([rotate(error[:, :2], -h0), error[:, 2]])

    local, _ = _refine(
        boxes, global_to_local_boxes(boxes, pose), lambda v: local_to_global_boxes(v, pose), inverse
    )
    # the heading's wrap (atan2 of sin, cos) is not the identity: search the yaw's float
    # neighbours for one that decodes exactly
    off = np.flatnonzero((local_to_global_boxes(local, pose) != boxes).any(axis=1))
    for r in off:
        row = local[r : r + 1].copy()
        base = float(row[0, 2])
        for k in sorted(range(-64, 65), key=abs):
            row[0, 2] = base + k * float(np.spacing(base))
            if np.array_equal(local_to_global_boxes(row, pose)[0], boxes[r]):
                local[r] = row[0]
                break
    return local, int((local_to_global_boxes(local, pose) != boxes).any(axis=1).sum())


def _local_velocities(velocity: np.ndarray, heading: float) -> tuple[np.ndarray, int]:
    return _refine(
        velocity,
        rotate(velocity, -heading),
        lambda v: rotate(v, heading),
        lambda e: rotate(e, -heading),
    )


def _matrix(pose: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = pose[:2]
    return m


def _cams(log: str, token: str, width: int) -> dict:
    """navsim.md §1.2 camera entries; CAM_F0's intrinsics scaled to the exported frames."""
    scale = width / 1920.0
    # camera axes (x right, y down, z forward) in the lidar = ego frame (x fwd, y left, z up)
    front = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cams = {}
    for k, name in enumerate(CAMERAS):
        yaw = -2 * math.pi * k / len(CAMERAS) if name != "CAM_B0" else math.pi
        c, s = math.cos(yaw), math.sin(yaw)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        f = CAM_F0["fx"] * scale
        cams[name] = {
            "data_path": f"{log}/{name}/{token}.jpg",
            "sensor2lidar_rotation": turn @ front if name != "CAM_F0" else front,
            "sensor2lidar_translation": np.array(CAM_F0["translation"]),
            "cam_intrinsic": np.array(
                [[f, 0.0, CAM_F0["cx"] * scale], [0.0, f, CAM_F0["cy"] * scale], [0.0, 0.0, 1.0]]
            ),
            "distortion": np.zeros(5),  # the renderer is a pure pinhole
        }
    return cams


def _log_frames(run: list[Scene], log: str, width: int, stats: dict) -> tuple[list[dict], dict]:
    """The frames of one run's log, and per frame index the (scene, frame) its image comes from."""
    n = NUM_FRAMES + len(run) - 1
    log_token = _hex("log", log)
    tokens = []
    for j in range(n):
        i = j - CURRENT_FRAME
        tokens.append(run[i].token if 0 <= i < len(run) else _hex("frame", log, j))
    frames, images = [], {}
    for j in range(n):
        i = min(max(j - CURRENT_FRAME, 0), len(run) - 1)  # the scene whose frame this owns
        scene, f = run[i], j - i
        pose = scene.ego_poses[f]
        q, exact = quaternion_of_yaw(float(pose[2]))
        stats["inexact_headings"] += not exact
        ids, boxes, velocities, types = _frame_agents(scene, f)
        local, off = _local_boxes(boxes[:, :3], pose)
        stats["inexact_boxes"] += off
        moving = np.isin(
            types, [AGENT_TYPES.index(t) for t in ("vehicle", "pedestrian", "bicycle")]
        )
        local_v, off = _local_velocities(velocities, float(pose[2]))
        stats["inexact_velocities"] += int(off and moving.any())
        lights: dict[int, bool] = {}
        for k, other in enumerate(run):  # every scene covering this frame lists its lights
            g = j - k
            if 0 <= g < NUM_FRAMES:
                state = other.tl_state[g * 5]
                for cid, value in zip(other.tl_connector_ids, state, strict=True):
                    lights[int(cid)] = bool(value == TL_RED)
        vx, vy = (float(v) for v in scene.ego_velocity[f])
        ax, ay = (float(v) for v in scene.ego_acceleration[f])
        command = scene.driving_command[f] if f < NUM_HISTORY_FRAMES else UNKNOWN_COMMAND
        ego2global = _matrix(pose)
        frames.append(
            {
                "token": tokens[j],
                "timestamp": int(scene.timestamp_us + (f - CURRENT_FRAME) * 500_000),
                "log_name": log,
                "log_token": log_token,
                "scene_name": log,
                "scene_token": log_token,
                "frame_idx": j,
                "map_location": scene.map_name,
                "roadblock_ids": list(scene.route_roadblock_ids),
                "vehicle_name": "drift-export",
                "can_bus": np.array(
                    [pose[0], pose[1], 0.0, *q, ax, ay, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
                ),
                "lidar_path": f"{log}/MergedPointCloud/{tokens[j]}.pcd",
                "lidar2ego_translation": np.zeros(3),  # lidar frame = ego frame (no lidar written)
                "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
                "ego2global_translation": np.array([pose[0], pose[1], 0.0]),
                "ego2global_rotation": q,
                "ego2global": ego2global,
                "lidar2ego": np.eye(4),
                "lidar2global": ego2global.copy(),
                "ego_dynamic_state": [vx, vy, ax, ay],
                "driving_command": np.asarray(command, dtype=np.int64),
                "traffic_lights": sorted(lights.items()),
                "cams": _cams(log, tokens[j], width),
                "sample_prev": tokens[j - 1] if j > 0 else None,
                "sample_next": tokens[j + 1] if j + 1 < n else None,
                "anns": {
                    "gt_boxes": np.column_stack(
                        [local[:, :2], boxes[:, 5] / 2, boxes[:, 3:6], local[:, 2]]
                    ).reshape(-1, 7),
                    "gt_names": np.array([AGENT_TYPES[int(t)] for t in types], dtype=object),
                    "gt_velocity_3d": np.column_stack(
                        [np.where(moving[:, None], local_v, 0.0), np.zeros(len(types))]
                    ).reshape(-1, 3),
                    "instance_tokens": np.array(ids, dtype=object),
                    "track_tokens": np.array(ids, dtype=object),
                },
                "occ_gt_final_path": None,
                "flow_gt_final_path": None,
            }
        )
        if f < NUM_HISTORY_FRAMES:
            images[j] = (scene.token, f)
    return frames, images


def map_locations(maps: list[str], aliases: dict[str, str] | None = None) -> dict[str, str]:
    """The nuPlan location each of ``maps`` is written under: ``aliases`` (NETWORK=LOCATION, for
    any of the cache's maps or of our networks, whether or not the scenes use it), else
    :data:`NETWORK_LOCATIONS`, else the name itself when it is a nuPlan location (NAVSIM data,
    ``las_vegas`` aliased as NAVSIM does). Two maps on one location, a target that is no nuPlan
    location, or a map with no location raise :class:`DriftError` in one line."""
    aliases = dict(aliases or {})
    choices = ", ".join(NUPLAN_LOCATIONS)
    known = sorted(set(maps) | set(NETWORK_LOCATIONS))
    for name, location in aliases.items():
        if name not in known:
            raise DriftError(f"--map-alias {name}: no such map or network ({', '.join(known)})")
        if location not in NUPLAN_LOCATIONS:
            raise DriftError(
                f"--map-alias {name}={location}: not a nuPlan location ({choices}); nuPlan's map "
                "DB opens only these"
            )
    locations: dict[str, str] = {}
    for name in maps:
        location = aliases.get(name) or NETWORK_LOCATIONS.get(name) or MAP_ALIASES.get(name, name)
        if location not in NUPLAN_LOCATIONS:
            raise DriftError(
                f"map {name}: no nuPlan location; give --map-alias {name}=LOCATION ({choices})"
            )
        other = next((n for n, loc in locations.items() if loc == location), None)
        if other is not None:
            raise DriftError(
                f"maps {other} and {name} both go to {location}; nuPlan holds one map per "
                f"location: give one of them another --map-alias ({choices})"
            )
        locations[name] = location
    return locations


def export_navsim(
    scenes: str | Path,
    out: str | Path,
    data_split: str | None = None,
    map_aliases: dict[str, str] | None = None,
    progress: bool = True,
) -> str:
    """Write ``scenes`` under ``out`` in NAVSIM's formats; returns a one-paragraph summary."""
    cache = SceneCache(scenes)
    out = Path(out)
    split = data_split or cache.split
    locations = map_locations(list(cache.manifest["maps"]), map_aliases)  # validated first
    runs, broken = chains(cache)
    stats = {"inexact_headings": 0, "inexact_boxes": 0, "inexact_velocities": 0}
    jpegs = frames_written = 0
    log_names = []
    for run in tqdm(runs, desc="export logs", unit="log", disable=not progress):
        log = f"{run[0].log_name}-{run[0].token[:8]}"
        log_names.append(log)
        frames, images = _log_frames(run, log, _width(cache, run[0]), stats)
        for frame in frames:
            frame["map_location"] = locations[frame["map_location"]]
        path = out / LOGS_DIR / split / f"{log}.pkl"
        # NumPy 1.x array paths: NAVSIM pins numpy 1.23, which has no numpy._core (pickles.py)
        atomic_write_bytes(path, dumps(frames))
        frames_written += len(frames)
        for j, (token, f) in images.items():
            rgb = np.asarray(cache.images(token)[f])
            write_jpeg(out / SENSORS_DIR / split / frames[j]["cams"]["CAM_F0"]["data_path"], rgb)
            jpegs += 1
    write_maps(out / "maps", {loc: cache.map(name) for name, loc in locations.items()})
    write_filter(out / "scene_filter" / f"{split}.yaml", cache.tokens, log_names)
    # which files exist and the one SensorConfig that loads them (export_readme.py)
    readme = readme_text(out.resolve(), split, len(cache), len(runs), locations)
    atomic_write_bytes(out / "README.md", readme.encode())
    inexact = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in stats.items() if v)
    placed = ", ".join(f"{name} as {loc}" for name, loc in locations.items())
    empty = [loc for loc in NUPLAN_LOCATIONS if loc not in locations.values()]
    placed += f"; no scenes on {', '.join(empty)}" if empty else ""
    return (
        f"{out}: {len(runs)} logs ({len(cache)} scenes, {frames_written} frames), {jpegs} CAM_F0 "
        f"JPEGs (history frames only: load with {sensor_config_call()}, {out / 'README.md'}), "
        f"maps {placed}; read back with "
        f"--openscene-root {out} --maps-root {out / 'maps'} --split {split} --filter "
        f"{out / 'scene_filter' / f'{split}.yaml'}"
        + (f"; {broken} predecessor links not kept (frames disagree)" if broken else "")
        + (f"; not bit-exact: {inexact}" if inexact else "")
    )


def write_maps(root: Path, layers: dict[str, MapLayers]) -> None:
    """The nuPlan map package under ``root`` (NUPLAN_MAPS_ROOT): ``layers`` per location, a map
    without objects for each other location (kept where an earlier export wrote one there), and
    the index naming all four (navsim.md §1.1, §2)."""
    from drift.data.navsim.gpkg_writer import write_gpkg

    for location in NUPLAN_LOCATIONS:
        path = root / location / NUPLAN_MAP_VERSIONS[location] / "map.gpkg"
        if location in layers:
            write_gpkg(layers[location], path)
        elif not path.exists():  # every layer, in the location's UTM zone, no objects
            write_gpkg(MapLayers(location, {}, {}, {}, NUPLAN_UTM_CRS[location]), path)
    # GPKGMapsDB reads <location>/<version>/map.gpkg from it; no raster layers are written
    index = {loc: {"version": NUPLAN_MAP_VERSIONS[loc], "layers": {}} for loc in NUPLAN_LOCATIONS}
    atomic_write_bytes(root / f"{MAP_VERSION}.json", json.dumps(index, indent=2).encode())


def _width(cache: SceneCache, scene: Scene) -> int:
    return int(np.asarray(cache.images(scene.token)).shape[2])
