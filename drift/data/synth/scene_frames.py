"""A scene's 4 history camera frames, rendered from its own ego poses, agents and signals (the
builder's renderer, build_shard; the closed loop renders live scenes with it, observe.py)."""

from __future__ import annotations

import numpy as np

from drift.data.map import MapLayers
from drift.data.scene import CURRENT_FRAME, NUM_HISTORY_FRAMES, NUM_PAST_STATES, Scene
from drift.data.synth.camera import CameraModel, render_front_camera
from drift.data.synth.scenes import FRAME_STEPS, TIMESTAMP_BASE_US, SceneCutter


def render_frames(
    cutter: SceneCutter,
    scene: Scene,
    patch: MapLayers,
    camera: CameraModel,
    frames: dict | None = None,
) -> np.ndarray:
    """(4, H, W, 3) uint8 front-camera frames of the history, each from that frame's ego pose.

    ``frames`` holds the frames already rendered for other scenes of the same ego run: the
    scenes of a run overlap by 3 of 4 history frames, and a frame is taken from there when all
    its inputs are the same (the instant, so the ego pose, agents and signal states; and the map
    patch, which is centred on each scene's current pose: the same objects, in the same order).
    Frames of scenes whose patches differ are rendered anew (they can differ in pixels)."""
    key = (tuple(patch.lanes), tuple(patch.roadblocks), tuple(patch.areas))
    step = (scene.timestamp_us - TIMESTAMP_BASE_US) // 100_000  # the current step (scenes.cut)
    out = []
    for f in range(NUM_HISTORY_FRAMES):
        instant = (int(step) + (f - CURRENT_FRAME) * FRAME_STEPS, key)
        if frames is not None and instant in frames:
            out.append(frames[instant])
            continue
        boxes, _, types, tracks = scene.agents_at(f)
        ids = np.array([int(scene.agent_tokens[t][:8], 16) for t in tracks], dtype=np.int64)
        state_index = NUM_PAST_STATES + (f - CURRENT_FRAME) * FRAME_STEPS
        signals = cutter.signal_heads(scene.tl_connector_ids, scene.tl_state[state_index])
        frame = render_front_camera(camera, scene.ego_poses[f], patch, boxes, types, ids, signals)
        if frames is not None:
            frames[instant] = frame
        out.append(frame)
    return np.stack(out)
