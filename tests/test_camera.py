"""Tests of the semantic front camera (drift.data.synth.camera) on tiny hand-made maps."""

from __future__ import annotations

import numpy as np
import pytest
from shapely import union_all
from shapely.geometry import LineString, Polygon

from drift.data.geometry import local_to_global
from drift.data.map import (
    CROSSWALK,
    INTERSECTION,
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    WALKWAY,
    Area,
    Lane,
    MapLayers,
    Roadblock,
)
from drift.data.scene import AGENT_TYPES, TL_GREEN, TL_RED
from drift.data.synth.camera import (
    ASPHALT,
    CameraModel,
    clip_near,
    lane_boundaries,
    project_points,
    render_front_camera,
)

VEHICLE = AGENT_TYPES.index("vehicle")
PEDESTRIAN = AGENT_TYPES.index("pedestrian")
BICYCLE = AGENT_TYPES.index("bicycle")
CONE = AGENT_TYPES.index("traffic_cone")
LANE_WIDTH = 3.2


# ---- map builders -----------------------------------------------------------------------------
def _lane(lane_id, centerline, roadblock, left="", right="", layer=LANE, width=LANE_WIDTH):
    line = np.asarray(centerline, dtype=np.float64)
    poly = LineString(line).buffer(width / 2, cap_style="flat")
    return Lane(
        id=lane_id,
        name=lane_id,
        layer=layer,
        roadblock_id=roadblock,
        polygon=np.asarray(poly.exterior.coords)[:-1],
        centerline=line,
        speed_limit_mps=13.9,
        width=width,
        left_neighbor=left,
        right_neighbor=right,
    )


def _roadblock(rb_id, lanes):
    poly = union_all([Polygon(lane.polygon).buffer(0.01) for lane in lanes])
    return Roadblock(
        rb_id, rb_id, ROADBLOCK, np.asarray(poly.exterior.coords)[:-1], [lane.id for lane in lanes]
    )


def _box(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _assemble(name, lanes, roadblocks, areas, origin):
    """Move a map built in a local frame to the global pose ``origin`` (x, y, heading)."""

    def g(pts):
        return local_to_global(np.asarray(pts, dtype=np.float64), origin)

    for lane in lanes:
        lane.polygon, lane.centerline = g(lane.polygon), g(lane.centerline)
    for rb in roadblocks:
        rb.polygon = g(rb.polygon)
    for area in areas:
        area.polygon = g(area.polygon)
    return MapLayers(
        name,
        {lane.id: lane for lane in lanes},
        {rb.id: rb for rb in roadblocks},
        {a.id: a for a in areas},
    )


def straight_map(origin=(0.0, 0.0, 0.0)) -> MapLayers:
    """A 2-lane roadblock along +x (y = -1.6 ego lane, y = -4.8 right lane), an intersection."""
    ego = _lane("l0", [[-60.0, -1.6], [40.0, -1.6]], "rb0", right="l1")
    right = _lane("l1", [[-60.0, -4.8], [40.0, -4.8]], "rb0", left="l0")
    connector = _lane("c0", [[40.0, -1.6], [60.0, -1.6]], "rbc0", layer=LANE_CONNECTOR)
    lanes = [ego, right, connector]
    areas = [Area("i0", "i0", INTERSECTION, _box(40.0, -12.0, 60.0, 12.0))]
    return _assemble("straight", lanes, [_roadblock("rb0", [ego, right])], areas, np.array(origin))


def _arc(x0, yc, radius, theta0, theta1, n=40):
    t = np.linspace(theta0, theta1, n)
    return np.stack([x0 + radius * np.sin(t), yc - radius * np.cos(t)], axis=1)


def example_map(origin=(512.0, -230.0, 0.4)) -> MapLayers:
    """Two-way 2+2 lane road, a signalised junction, a left curve beyond it, sidewalks."""
    lanes, rbs, areas = [], [], []
    # approach (x < 40), ego direction +x on the right (y < 0), oncoming on y > 0
    a0 = _lane("a0", [[-80, -1.6], [40, -1.6]], "A", right="a1")
    a1 = _lane("a1", [[-80, -4.8], [40, -4.8]], "A", left="a0")
    b0 = _lane("b0", [[40, 1.6], [-80, 1.6]], "B", right="b1")
    b1 = _lane("b1", [[40, 4.8], [-80, 4.8]], "B", left="b0")
    lanes += [a0, a1, b0, b1]
    rbs += [_roadblock("A", [a0, a1]), _roadblock("B", [b0, b1])]
    # beyond the junction (x > 62): a left curve of radius 90 m
    radius, x_start = 90.0, 62.0
    c0 = _lane("c0", _arc(x_start, radius, radius + 1.6, 0, 1.1), "C", right="c1")
    c1 = _lane("c1", _arc(x_start, radius, radius + 4.8, 0, 1.1), "C", left="c0")
    d0 = _lane("d0", _arc(x_start, radius, radius - 1.6, 0, 1.1)[::-1], "D", right="d1")
    d1 = _lane("d1", _arc(x_start, radius, radius - 4.8, 0, 1.1)[::-1], "D", left="d0")
    lanes += [c0, c1, d0, d1]
    rbs += [_roadblock("C", [c0, c1]), _roadblock("D", [d0, d1])]
    # cross street, one lane per direction
    e0 = _lane("e0", [[54.4, -90], [54.4, -9]], "E")
    f0 = _lane("f0", [[47.6, -9], [47.6, -90]], "F")
    g0 = _lane("g0", [[54.4, 9], [54.4, 90]], "G")
    h0 = _lane("h0", [[47.6, 90], [47.6, 9]], "H")
    for lane, rb in ((e0, "E"), (f0, "F"), (g0, "G"), (h0, "H")):
        lanes.append(lane)
        rbs.append(_roadblock(rb, [lane]))
    areas.append(Area("J", "J", INTERSECTION, np.array(
        [[40, -9], [44, -11], [58, -11], [62, -9], [62, 9], [58, 11], [44, 11], [40, 9]], float
    )))  # fmt: skip
    areas.append(Area("X0", "X0", CROSSWALK, _box(41.0, -6.4, 44.0, 6.4)))
    areas.append(Area("X1", "X1", CROSSWALK, _box(44.0, 8.0, 58.0, 10.5)))
    for k, (y0, y1) in enumerate(((6.6, 9.4), (-9.4, -6.6))):
        areas.append(Area(f"W{k}", f"W{k}", WALKWAY, _box(-80, y0, 40, y1)))
    return _assemble("example", lanes, rbs, areas, np.array(origin))


def example_scene():
    """(ego_pose, map, boxes, types, ids, signals) of a rich hand-made junction scene."""
    origin = np.array([512.0, -230.0, 0.4])
    m = example_map(tuple(origin))
    local_boxes = np.array(
        [
            [16.0, -1.6, 0.0, 4.6, 1.9, 1.5],  # ahead, ego lane
            [30.0, -4.8, 0.02, 4.3, 1.8, 1.45],  # ahead, right lane
            [26.0, 1.6, np.pi, 4.8, 1.9, 1.6],  # oncoming
            [48.0, 4.8, np.pi, 12.0, 2.5, 3.2],  # oncoming bus
            [51.0, 0.5, np.pi / 2, 4.5, 1.9, 1.5],  # crossing in the junction
            [54.4, -16.0, np.pi / 2, 4.4, 1.8, 1.5],  # waiting on the cross street
            [80.0, -2.5, 0.15, 4.5, 1.9, 1.55],  # beyond the junction, in the curve
            [90.0, 8.0, np.pi + 0.3, 4.5, 1.9, 1.55],
            [-12.0, -1.6, 0.0, 4.5, 1.9, 1.5],  # behind the ego: invisible
            [42.5, -3.0, np.pi / 2, 0.6, 0.6, 1.75],  # pedestrian on the crosswalk
            [38.0, 7.8, 0.0, 0.6, 0.6, 1.7],  # pedestrian on the sidewalk
            [22.0, -7.6, 0.0, 1.8, 0.6, 1.7],  # cyclist at the right edge
            [12.0, -6.9, 0.0, 0.4, 0.4, 0.7],  # cone
            [13.5, -6.9, 0.0, 0.4, 0.4, 0.7],  # cone
        ]
    )
    boxes = local_to_global(local_boxes, origin)
    types = np.array([VEHICLE] * 9 + [PEDESTRIAN, PEDESTRIAN, BICYCLE, CONE, CONE])
    ids = np.arange(len(boxes)) * 7 + 3
    signals = np.array(
        [
            [*local_to_global(np.array([40.0, -1.6]), origin), TL_RED],
            [*local_to_global(np.array([40.0, -4.8]), origin), TL_RED],
            [*local_to_global(np.array([54.4, -9.0]), origin), TL_GREEN],
        ]
    )
    ego = np.array([*local_to_global(np.array([0.0, -1.6]), origin), origin[2]])
    return ego, m, boxes, types, ids, signals


# ---- helpers ----------------------------------------------------------------------------------
EGO = np.array([0.0, -1.6, 0.0])  # rear axle in the ego lane of straight_map, heading +x
NO_BOXES = np.zeros((0, 6))
NO_INTS = np.zeros(0, dtype=int)
NO_SIGNALS = np.zeros((0, 3))


def _render(camera, boxes=NO_BOXES, types=NO_INTS, ids=NO_INTS, signals=NO_SIGNALS, m=None):
    return render_front_camera(camera, EGO, m or straight_map(), boxes, types, ids, signals)


def _car(x, y, heading=0.0):
    return np.array([[x, y, heading, 4.5, 1.9, 1.5]])


def _changed(a, b):
    return np.abs(a.astype(int) - b.astype(int)).sum(axis=2) > 30


@pytest.fixture(scope="module")
def camera():
    return CameraModel.cam_f0(320)


@pytest.fixture(scope="module")
def empty(camera):
    return _render(camera)


# ---- tests ------------------------------------------------------------------------------------
def test_cam_f0_scaling():
    cam = CameraModel.cam_f0(160)
    assert (cam.width, cam.height) == (160, 90)
    assert cam.fx == pytest.approx(1545 * 160 / 1920)
    assert cam.fy == pytest.approx(1545 * 160 / 1920)
    assert (cam.cx, cam.cy) == pytest.approx((80.0, 560 * 160 / 1920))
    assert cam.translation == (1.62, -0.01, 1.52)
    assert CameraModel.cam_f0(1920).height == 1080


def test_shape_dtype_and_determinism(camera):
    ego, m, boxes, types, ids, signals = example_scene()
    a = render_front_camera(camera, ego, m, boxes, types, ids, signals)
    b = render_front_camera(camera, ego, m, boxes.copy(), types, ids, signals)
    assert a.shape == (camera.height, camera.width, 3) and a.dtype == np.uint8
    assert a.tobytes() == b.tobytes()
    small = render_front_camera(CameraModel.cam_f0(160), ego, m, boxes, types, ids, signals)
    assert small.shape == (90, 160, 3)


def test_sky_and_road_colours(camera, empty):
    top = empty[0].astype(int)
    assert (top[:, 2] > top[:, 0] + 40).all()  # blue sky
    bottom_centre = empty[-3, camera.width // 2].astype(int)
    assert np.abs(bottom_centre - np.array(ASPHALT)).max() < 12
    bottom_left = empty[-1, 2].astype(int)  # left of the road: grass
    assert bottom_left[1] > bottom_left[0] and bottom_left[1] > bottom_left[2]


def test_projection_signs():
    cam = CameraModel.cam_f0(320)
    tx, ty, tz = cam.translation
    pose = np.zeros(3)
    ground = np.array([[tx + 20.0, ty + 3.0, 0.0], [tx + 20.0, ty - 3.0, 0.0]])
    uv, depth = project_points(cam, pose, ground)
    assert uv[0, 0] < cam.cx < uv[1, 0]  # ahead-left projects left of centre
    assert (uv[:, 1] > cam.cy).all() and depth == pytest.approx([20.0, 20.0])
    above, _ = project_points(cam, pose, np.array([[tx + 20.0, ty, tz + 2.0]]))
    assert above[0, 1] < cam.cy and above[0, 0] == pytest.approx(cam.cx)  # above → above cy
    # the same point seen from a rotated, shifted ego lands on the same pixel
    origin = np.array([100.0, 50.0, 2.0])
    moved = np.concatenate([local_to_global(ground[:, :2], origin), ground[:, 2:]], axis=1)
    uv2, _ = project_points(cam, origin, moved)
    assert uv2 == pytest.approx(uv)


def test_car_ahead_is_centred_and_below_horizon(camera, empty):
    img = _render(camera, _car(20.0 + 1.6, -1.6), np.array([VEHICLE]), np.array([5]))
    rows, cols = np.nonzero(_changed(img, empty))
    assert len(rows) > 50
    assert abs(cols.mean() - camera.cx) < 4
    assert rows.min() >= np.floor(camera.cy) - 1  # 1.5 m tall car stays below a 1.52 m camera
    assert rows.mean() > camera.cy


def test_car_left_appears_left(camera, empty):
    img = _render(camera, _car(21.6, 3.4), np.array([VEHICLE]), np.array([5]))
    cols = np.nonzero(_changed(img, empty))[1]
    assert len(cols) > 30 and cols.max() < camera.cx - 10


def test_car_behind_not_drawn(camera, empty):
    img = _render(camera, _car(-15.0, -1.6), np.array([VEHICLE]), np.array([5]))
    assert img.tobytes() == empty.tobytes()


def test_car_colour_from_id(camera, empty):
    def body_colour(track_id):
        img = _render(camera, _car(21.6, -1.6), np.array([VEHICLE]), np.array([track_id]))
        return tuple(np.median(img[_changed(img, empty)], axis=0).tolist()), img

    colours = {body_colour(k)[0] for k in range(12)}
    assert len(colours) >= 4  # different ids, different bodies
    assert body_colour(7)[1].tobytes() == body_colour(7)[1].tobytes()  # deterministic per id


def test_pedestrian_is_tall_and_thin(camera, empty):
    ped = np.array([[15.0, -4.0, 0.0, 0.6, 0.6, 1.8]])
    img = _render(camera, ped, np.array([PEDESTRIAN]), np.array([2]))
    rows, cols = np.nonzero(_changed(img, empty))
    assert len(rows) > 10
    assert rows.max() - rows.min() > 2 * (cols.max() - cols.min())


def test_red_signal_ahead(camera, empty):
    signal = np.array([[41.6, -1.6, TL_RED]])
    img = _render(camera, signals=signal)
    px = img.astype(int)
    red = (px[..., 0] > 180) & (px[..., 1] < 90) & (px[..., 2] < 90)
    assert red.sum() >= 1
    assert ((empty[..., 0] > 180) & (empty[..., 1] < 90)).sum() == 0
    rows = np.nonzero(red)[0]
    assert rows.max() < camera.cy  # the head hangs above the horizon
    behind = _render(camera, signals=np.array([[-5.0, -1.6, TL_RED]]))
    assert behind.tobytes() == empty.tobytes()


def test_lane_boundaries_styles():
    m = straight_map()
    bounds = lane_boundaries(m)
    dashed = [b for b, d in bounds if d]
    solid = [b for b, d in bounds if not d]
    assert len(dashed) == 1 and len(solid) == 2  # one shared line, two roadblock borders
    assert np.allclose(dashed[0][:, 1], -3.2)
    assert sorted(round(float(b[0, 1]), 2) for b in solid) == [-6.4, 0.0]


def test_markings_visible(camera, empty):
    # the dashed line at y = -3.2 is right of centre, the solid border at y = 0 left of it
    row = empty[int(camera.cy + 0.3 * (camera.height - camera.cy))].astype(int)
    bright = np.nonzero(row.sum(axis=1) > 3 * 150)[0]
    assert (bright < camera.cx).any()


def test_clip_near():
    square = np.array([[-1.0, -1, 0], [3.0, -1, 0], [3.0, 1, 0], [-1.0, 1, 0]])
    clipped = clip_near(square, 0.5)
    assert len(clipped) == 4 and clipped[:, 0].min() == pytest.approx(0.5)
    assert len(clip_near(square - [5.0, 0, 0], 0.5)) == 0
    ahead = square + [5.0, 0, 0]
    assert np.array_equal(clip_near(ahead, 0.5), ahead)
    tri = clip_near(np.array([[0.0, 0, 0], [2.0, 1, 0], [2.0, -1, 0]]), 1.0)
    assert len(tri) == 4 and (tri[:, 0] >= 1.0).all()


def test_rotated_ego_matches_axis_aligned(camera):
    """The same scene in a rotated, shifted global frame renders (almost) identically."""
    origin = np.array([300.0, -120.0, 1.1])
    m = straight_map(tuple(origin))
    ego = np.array([*local_to_global(EGO[:2], origin), origin[2]])
    boxes = local_to_global(_car(21.6, 3.4), origin)
    a = render_front_camera(camera, ego, m, boxes, np.array([VEHICLE]), np.array([5]), NO_SIGNALS)
    b = _render(camera, _car(21.6, 3.4), np.array([VEHICLE]), np.array([5]))
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 8
