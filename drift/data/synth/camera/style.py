"""Look of the semantic front camera: geometry limits, palette, object sizes and lighting.

Constants only (no drawing code), shared by the view, ground, marking and object modules of
``drift.data.synth.camera``.
"""

from __future__ import annotations

import numpy as np

from drift.data.map import CARPARK_AREA, INTERSECTION, ROADBLOCK, ROADBLOCK_CONNECTOR, WALKWAY
from drift.data.scene import TL_GREEN, TL_RED, TL_YELLOW

# ---- geometry and drawing --------------------------------------------------------------------
NEAR_M = 0.5  # near plane (camera x), clipped before projecting
FAR_M = 120.0  # ground polygons and objects entirely beyond this camera x are skipped
MARKING_RANGE_M = 80.0  # lane markings are drawn (clipped) up to this camera x
MARKING_HALF_WIDTH_M = 0.075  # 15 cm lines
MARKING_MIN_PX = 1.0  # markings never get thinner than this on screen (no aliasing shimmer)
DASH_M, DASH_PERIOD_M = 3.0, 9.0  # urban broken line: 3 m dash, 6 m gap
CROSSWALK_STRIPE_M = 0.5  # zebra: 0.5 m stripe, 0.5 m gap
CROSSWALK_STRIPE_RANGE_M = 50.0  # beyond this a crosswalk is a flat light patch
DENSIFY_STEP_M = 8.0  # longest polyline segment used for markings (perspective width interp)
FOG_DISTANCE_M = 110.0  # haze: f(x) = 1 − exp(−(x / FOG_DISTANCE_M)^FOG_POWER)
FOG_POWER = 1.6
SHIFT = 4  # sub-pixel bits for OpenCV drawing
ONE = 1 << SHIFT
COORD_LIMIT = float(1 << 26)  # keeps shifted int32 coordinates far from overflow

# ---- palette (RGB) -------------------------------------------------------------------------
SKY_ZENITH = np.array([84.0, 138.0, 206.0])
SKY_HORIZON = np.array([198.0, 214.0, 232.0])
HAZE = np.array([190.0, 200.0, 208.0])
GRASS = (92.0, 116.0, 74.0)
ASPHALT = (80.0, 82.0, 86.0)
CARPARK = (92.0, 92.0, 95.0)
WALKWAY_GREY = (150.0, 148.0, 142.0)
MARKING_WHITE = (226.0, 226.0, 222.0)
CROSSWALK_PATCH = (150.0, 151.0, 152.0)
GROUND_COLOURS = {
    WALKWAY: WALKWAY_GREY,
    ROADBLOCK: ASPHALT,
    ROADBLOCK_CONNECTOR: ASPHALT,
    INTERSECTION: ASPHALT,
    CARPARK_AREA: CARPARK,
}
# Road surface: the DAC drivable layers, plus roadblock connectors, which fill the junctions
# that have no INTERSECTION polygon (trivial SUMO junctions) so the road has no grass gaps.
ROAD_LAYERS = (ROADBLOCK_CONNECTOR, ROADBLOCK, INTERSECTION, CARPARK_AREA)

CAR_PALETTE = np.array(
    [
        [222, 222, 218],  # white
        [226, 226, 224],  # white
        [172, 175, 180],  # silver
        [168, 170, 172],  # silver
        [104, 106, 112],  # grey
        [36, 36, 40],  # black
        [42, 42, 46],  # black
        [34, 52, 104],  # dark blue
        [48, 96, 172],  # blue
        [168, 30, 30],  # red
        [112, 24, 30],  # dark red
        [40, 78, 56],  # dark green
        [186, 170, 134],  # beige
        [210, 170, 40],  # yellow
    ],
    dtype=np.float64,
)
GLASS = (46.0, 56.0, 68.0)
TYRE = (28.0, 28.0, 30.0)
SHIRTS = np.array(
    [[180, 40, 40], [40, 80, 160], [230, 230, 225], [40, 40, 44], [70, 130, 70], [210, 170, 50]],
    dtype=np.float64,
)
TROUSERS = np.array([[36, 40, 64], [30, 30, 32], [90, 90, 96], [140, 120, 90]], dtype=np.float64)
SKIN = np.array([[230, 190, 160], [200, 150, 110], [140, 95, 65]], dtype=np.float64)
CONE_ORANGE = (236, 110, 24)
BARRIER_ORANGE = (222, 120, 40)
OBJECT_GREY = (128, 128, 124)
POLE_GREY = (70, 72, 76)
SIGNAL_HOUSING = (30, 32, 34)
LAMP_ON = {TL_RED: (255, 36, 28), TL_YELLOW: (255, 190, 20), TL_GREEN: (40, 235, 110)}
LAMP_OFF = (52, 52, 50)
TAIL_LIGHT = (200, 24, 24)
HEAD_LIGHT = (236, 232, 200)
STRIPE_WHITE = (232, 232, 228)
# height of the three lamps (red top, yellow, green bottom) on a 3.1 … 4.1 m signal head
LAMP_Z = {TL_RED: 3.85, TL_YELLOW: 3.6, TL_GREEN: 3.35}
SIGNAL_HEAD_Z = (3.1, 4.1)
SIGNAL_ARM_Z = (4.25, 4.37)
LAMP_RADIUS_M = 0.11

# light, unit vector toward it, fixed in the ego frame (from behind-left, high): a stable look
LIGHT_DIR = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
AMBIENT, DIFFUSE = 0.5, 0.5
