"""`drift-data info`: what a scene cache holds, as text."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from drift.data.cache import SceneCache
from drift.data.scene import COMMANDS, CURRENT_FRAME

SPEED_BINS = (0.0, 0.5, 3.0, 6.0, 9.0, 12.0, 15.0, 20.0, 25.0, 40.0)  # m/s; 13.9 m/s = 50 km/h


def cache_stats(cache: SceneCache) -> dict:
    commands: Counter[str] = Counter()
    networks: Counter[str] = Counter()
    speeds, agents, pedestrians, lights, predecessors = [], [], [], [], 0
    for scene in cache:
        commands[scene.command] += 1
        networks[scene.map_name] += 1
        speeds.append(scene.ego_speed)
        current = scene.agent_frame == CURRENT_FRAME
        agents.append(int(current.sum()))
        pedestrians.append(int((scene.agent_type[current] == 1).sum()))
        lights.append(len(scene.tl_connector_ids) > 0)
        predecessors += bool(scene.predecessor_token)
    return {
        "count": len(cache),
        "commands": commands,
        "networks": networks,
        "speeds": np.asarray(speeds),
        "agents": np.asarray(agents),
        "pedestrians": np.asarray(pedestrians),
        "with_lights": int(np.sum(lights)),
        "with_predecessor": predecessors,
    }


def cache_info(path: str | Path) -> str:
    cache = SceneCache(path)
    m = cache.manifest
    s = cache_stats(cache)
    n = max(s["count"], 1)
    shape = m["shards"][0]["images"]["shape"][1:] if m["shards"] else []
    lines = [
        f"{path}: {s['count']} scenes, source {m['source']}, split {m['split']}, seed {m['seed']}",
        f"content hash {m['content_hash']}, {len(m['shards'])} shards, camera frames {shape}",
        "networks: " + ", ".join(f"{k} {v}" for k, v in sorted(s["networks"].items())),
        "driving command:",
    ]
    for name in COMMANDS:
        count = s["commands"].get(name, 0)
        lines.append(
            f"  {name:<9}{count:>7}  {100 * count / n:5.1f}%  " + "#" * int(round(40 * count / n))
        )
    hist, _ = np.histogram(s["speeds"], bins=SPEED_BINS)
    lines.append("ego speed at the current frame (m/s):")
    for lo, hi, count in zip(SPEED_BINS[:-1], SPEED_BINS[1:], hist, strict=True):
        lines.append(
            f"  {lo:4.1f}-{hi:4.1f}{count:>7}  {100 * count / n:5.1f}%  "
            + "#" * int(round(40 * count / n))
        )
    if s["count"]:
        speeds = s["speeds"]
        lines.append(
            f"  median {np.median(speeds):.1f} m/s, p90 {np.percentile(speeds, 90):.1f}, max {speeds.max():.1f} "
            f"({speeds.max() * 3.6:.0f} km/h)"
        )
        lines.append(
            f"agents at t=0: mean {s['agents'].mean():.1f} (pedestrians {s['pedestrians'].mean():.1f}); "
            f"scenes with traffic lights {100 * s['with_lights'] / n:.0f}%; "
            f"with predecessor {100 * s['with_predecessor'] / n:.0f}%"
        )
    return "\n".join(lines)
