"""Training batches from a scene cache (ARCHITECTURE.md data flow, step 2).

A batch is a dict of tensors:
  frames (B, 4, 3, H, W) float32 in [0, 1]   the 4 history camera frames (a camera encoder's input)
  bev (B, C, H, W) float32 0/1                 the privileged BEV raster (the bev encoder's input,
                                               drift/data/bev.py)
  command (B, 4) float32 one-hot               driving command at the current frame
  ego (B, 4) float32                           (vx, vy, ax, ay), the paper's s_ego (§III-A)
  expert (B, 8, 3) float32                     logged human trajectory (targets)
  expert_latent (B, d) float32                 its PCA coefficients (drift positives)
  prior_latent (B, U, d), prior_mask (B, U)    the unconditional prior set (paper §IV-A)
  road_segments (B, S, 4), road_kind (B, S)    drivable-area boundary (road loss)
  index (B,) int64                             row in the dataset (tokens for predictions)
The small arrays are gathered once when the dataset is made; frames are read from the cache's
memory-mapped image shards per item; BEV rasters are computed once per cache into the
derived-data cache (drift/data/bev.py ``ensure_bev_file``) and unpacked per item.

Which sensor inputs an item has is the planner's ``inputs(model_cfg)`` (drift/registry.py
``Planner``): {"frames": None}, {"bev": BevSpec} or {} (ego_mlp), passed as ``inputs``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from drift.data.cache import SceneCache
from drift.data.scene import CURRENT_FRAME
from drift.errors import DriftError
from drift.model.pca import TrajectoryPCA

PRIOR_SIZE = 32  # paper §IV-A: 32 diverse trajectories per scene
SENSOR_INPUTS = ("frames", "bev")  # the batch inputs an encoder may read (its ``reads``)
CAMERA = {"frames": None}  # the default: the camera history, as every camera planner reads


class SceneDataset(Dataset):
    """One scene cache as training items; prior and road geometry optional (inference needs
    neither)."""

    def __init__(
        self,
        scenes_dir: str | Path,
        pca: TrajectoryPCA,
        with_prior: bool = False,
        with_road: bool = False,
        prior_pool: str | Path | None = None,
        progress: bool = True,
        inputs: Mapping[str, Any] = CAMERA,
    ) -> None:
        unknown = sorted(set(inputs) - set(SENSOR_INPUTS))
        if unknown:
            raise DriftError(
                f"planner inputs {', '.join(unknown)}: the dataset makes only "
                f"{', '.join(SENSOR_INPUTS)}; give the encoder one of them as its `reads`"
            )
        self.root = Path(scenes_dir)
        self.with_frames = "frames" in inputs  # off for planners without a camera (ego_mlp, bev)
        self.cache = SceneCache(self.root)
        self.tokens = self.cache.tokens
        commands, egos, experts = [], [], []
        for scene in self.cache:
            commands.append(scene.driving_command[CURRENT_FRAME])
            egos.append(scene.ego_status())
            experts.append(scene.human_trajectory())
        self.command = np.asarray(commands, dtype=np.float32).reshape(-1, 4)
        self.ego = np.asarray(egos, dtype=np.float32).reshape(-1, 4)
        self.expert = np.asarray(experts, dtype=np.float32).reshape(-1, 8, 3)
        self.expert_latent = pca.encode(self.expert[..., :2]).astype(np.float32)
        self.cache.release()  # the records are not needed after this
        self.prior_latent = self.prior_mask = None
        if with_prior:
            from drift.data.prior.build import ensure_prior
            from drift.data.prior.file import load_prior

            ensure_prior(self.root, prior_pool, progress=progress)
            prior = load_prior(self.root)
            trajectories = np.zeros((len(self.tokens), PRIOR_SIZE, 8, 2), np.float32)
            mask = np.zeros((len(self.tokens), PRIOR_SIZE), bool)
            for i, token in enumerate(self.tokens):
                sets, count = prior.get(token)
                trajectories[i] = sets
                mask[i, : int(count)] = True
            self.prior_latent = pca.encode(trajectories).astype(np.float32)
            self.prior_mask = mask
        self.bev = None
        if "bev" in inputs:
            from drift.data.bev import BevSpec, load_bev

            spec = inputs["bev"] or BevSpec()  # None: the default raster
            self.bev = load_bev(self.root, spec, progress=progress)
        self.road = None
        if with_road:
            from drift.data.drivable import ensure_road_file, load_road_file

            ensure_road_file(self.root, progress=progress)
            self.road = load_road_file(self.root)

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, index: int) -> dict:
        token = self.tokens[index]
        item = {
            "index": index,
            "command": torch.from_numpy(self.command[index]),
            "ego": torch.from_numpy(self.ego[index]),
            "expert": torch.from_numpy(self.expert[index]),
            "expert_latent": torch.from_numpy(self.expert_latent[index]),
        }
        if self.with_frames:
            frames = np.array(self.cache.images(token))  # (4, H, W, 3) uint8, a writable copy
            item["frames"] = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
        if self.bev is not None:
            item["bev"] = torch.from_numpy(self.bev.get(token)).float()  # (C, H, W) 0/1
        if self.prior_latent is not None:
            item["prior_latent"] = torch.from_numpy(self.prior_latent[index])
            item["prior_mask"] = torch.from_numpy(self.prior_mask[index])
        if self.road is not None:
            item["road"] = self.road.get(token)
        return item


def collate(items: list[dict]) -> dict:
    """Stack the items; road segments are padded to the batch's longest (kind 0 = padding)."""
    batch: dict = {}
    for key in items[0]:
        if key == "road":
            from drift.data.drivable import collate_segments

            segments, kind = collate_segments([item["road"] for item in items])
            batch["road_segments"] = torch.from_numpy(segments)
            batch["road_kind"] = torch.from_numpy(kind)
        elif key == "index":
            batch["index"] = torch.tensor([item["index"] for item in items])
        else:
            batch[key] = torch.stack([item[key] for item in items])
    return batch
