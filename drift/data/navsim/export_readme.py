"""The README.md of a NAVSIM-format export: what is on disk and how NAVSIM opens it.

Only CAM_F0 of the four history frames exists (the scene cache holds those frames' front camera
and nothing else), so NAVSIM loads the export only with a :data:`SENSOR_CONFIG` that asks for
nothing more: ``SensorConfig.get_sensors_at_iteration`` takes a bool (every frame it is asked
about) or a list of frame indices per sensor, and ``Scene.from_scene_dict_list`` asks about all
14 frames of a scene, ``AgentInput.from_scene_dict_list`` about the 4 history frames
(navsim/common/dataclasses.py, v1.1 and HEAD). ``build_all_sensors()`` or ``cam_f0=True`` would
read future frames' images, the other cameras and the lidar, none of which exist.
"""

from __future__ import annotations

from pathlib import Path

from drift.data.scene import NUM_HISTORY_FRAMES

# navsim/common/dataclasses.py SensorConfig fields, in order; the history frames' CAM_F0 only
SENSOR_CONFIG: dict[str, bool | list[int]] = {
    "cam_f0": list(range(NUM_HISTORY_FRAMES)),  # frame indices 0-3: the history frames
    **{name: False for name in ("cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2")},
    "cam_b0": False,
    "lidar_pc": False,  # no point clouds are written
}


def sensor_config_call() -> str:
    """The exact ``SensorConfig(...)`` expression that loads the export."""
    return "SensorConfig(" + ", ".join(f"{k}={v}" for k, v in SENSOR_CONFIG.items()) + ")"


def readme_text(out: Path, split: str, scenes: int, logs: int, locations: dict[str, str]) -> str:
    """README.md of an export under ``out`` (``locations``: our map name → nuPlan location)."""
    placed = "\n".join(f"  - `{name}` as `{loc}`" for name, loc in locations.items())
    return f"""# NAVSIM-format export (drift-data export-navsim)

{scenes} scenes of data split `{split}` in {logs} logs, in NAVSIM's and nuPlan's formats;
`OPENSCENE_DATA_ROOT` and `NUPLAN_MAPS_ROOT` in one folder.

- `navsim_logs/{split}/<log>.pkl`: OpenScene log pickles (NumPy 1.x array paths: NAVSIM's
  pinned numpy 1.23 reads them).
- `sensor_blobs/{split}/<log>/CAM_F0/<token>.jpg`: the front camera of the {NUM_HISTORY_FRAMES}
  history frames of every scene, and nothing else: no other camera, no lidar point cloud, no
  future frame's image (the log entries name those files, as OpenScene's do, but they are not
  written).
- `maps/nuplan-maps-v1.0.json` and `maps/<location>/<version>/map.gpkg`: all four nuPlan
  locations (nuPlan's map DB opens every one of them when it starts):
{placed}

  every other location holds a map with every layer and no objects (or the map an earlier
  export into this folder wrote there). A map's coordinates are its
  network's, in the CRS its `meta` layer names (`projectedCoordSystem`), not the location's.
- `scene_filter/{split}.yaml`: a NAVSIM `SceneFilter` naming every scene token.

## Opening it with NAVSIM

```bash
export OPENSCENE_DATA_ROOT={out}
export NUPLAN_MAPS_ROOT={out / "maps"}  # NAVSIM opens the maps as version nuplan-maps-v1.0
```

Load with exactly this sensor config; any config asking for more (`SensorConfig.build_all_sensors()`,
`cam_f0=True`, another camera, the lidar) fails on a file that does not exist:

```python
{sensor_config_call()}
```

A list names frame indices: 0-3 are the history frames, 3 the current one. `Scene` loading asks
for the sensors of all 14 frames of a scene, `AgentInput` for the 4 history frames; an agent's
`get_sensor_config()` must return this config. `SensorConfig.build_no_sensors()` loads too (no
images at all).

```python
from pathlib import Path

from hydra.utils import instantiate
from omegaconf import OmegaConf

from navsim.common.dataclasses import SensorConfig
from navsim.common.dataloader import SceneLoader

scene_loader = SceneLoader(
    data_path=Path("{out / "navsim_logs" / split}"),
    sensor_blobs_path=Path("{out / "sensor_blobs" / split}"),  # NAVSIM v2: original_sensor_path
    scene_filter=instantiate(OmegaConf.load("{out / "scene_filter" / f"{split}.yaml"}")),
    sensor_config={sensor_config_call()},
)
```

Read back into a DRIFT scene cache with `drift-data build --source navsim --split {split}
--openscene-root {out} --maps-root {out / "maps"} --filter
{out / "scene_filter" / f"{split}.yaml"} --out DIR`. This file describes the last export written
into this folder.
"""
