"""Physical-space losses (paper §III-E): road boundary loss and arc-length-weighted L1."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from components.losses.road import RoadBoundaryLoss, boundary_distance, point_in_polygon
from components.losses.trajectory import ArcLengthL1Loss
from drift.config import load_config
from drift.data.cache import SceneCache
from drift.data.drivable import collate_segments, drivable_segments
from drift.errors import ConfigError
from drift.registry import LOSSES

M_SAFE, M_SOFT, EPS = 0.5, 1.0, 0.1  # the defaults, restated so a changed default is noticed


def ring_segments(ring: np.ndarray, kind: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Closed ring (P, 2) → its P edges (P, 4) and kinds (P,)."""
    ring = np.asarray(ring, dtype=np.float64)
    return np.concatenate([ring, np.roll(ring, -1, axis=0)], axis=1), np.full(len(ring), kind)


def square(half: float, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    return np.array(
        [
            [cx - half, cy - half],
            [cx + half, cy - half],
            [cx + half, cy + half],
            [cx - half, cy + half],
        ]
    )


def road_batch(*scenes: tuple[np.ndarray, np.ndarray], dtype=torch.float32) -> dict:
    width = max(len(k) for _, k in scenes)
    segments = np.zeros((len(scenes), width, 4))
    kinds = np.zeros((len(scenes), width), dtype=np.int8)
    for i, (s, k) in enumerate(scenes):
        segments[i, : len(k)], kinds[i, : len(k)] = s, k
    return {"road_segments": torch.tensor(segments, dtype=dtype), "road_kind": torch.tensor(kinds)}


def plan(points, dtype=torch.float32) -> torch.Tensor:
    """(B, 8, 2) or one (x, y) repeated → (B, 8, 3) trajectory with zero heading."""
    xy = torch.as_tensor(np.asarray(points, dtype=np.float64), dtype=dtype)
    if xy.dim() == 1:
        xy = xy.expand(1, 8, 2)
    return torch.cat([xy, torch.zeros(*xy.shape[:-1], 1, dtype=dtype)], dim=-1)


def r(d: float) -> float:
    return 1.0 / (d + EPS) - 1.0 / (M_SAFE + EPS)


def q(d: float) -> float:
    return ((M_SOFT - d) / (M_SOFT - M_SAFE)) ** 2


C_OUT = r(0.0) + q(0.0)  # the default: the inside maximum, 10 − 1/0.6 + 4 = 12.333…
SQUARE = ring_segments(square(10.0))  # drivable [-10, 10]², every edge a road boundary


# ---- road boundary loss: the piecewise definition ----------------------------------------------
@pytest.mark.parametrize(
    ("point", "expected"),
    [
        ((12.0, 0.0), C_OUT),  # outside the polygon
        ((9.8, 0.0), r(0.2) + q(0.2)),  # inside, d = 0.2 < m_safe: barrier + quadratic
        ((9.5, 3.0), q(0.5)),  # d = m_safe exactly: r = 0, q = 1
        ((0.0, 9.3), q(0.7)),  # m_safe ≤ d = 0.7 < m_soft: quadratic only
        ((-9.0, 0.0), 0.0),  # d = m_soft: zero
        ((0.0, 0.0), 0.0),  # d = 10 ≥ m_soft: zero
    ],
)
def test_each_branch_equals_the_formula(point: tuple[float, float], expected: float) -> None:
    loss, logs = RoadBoundaryLoss()(
        {"trajectory": plan(point, torch.float64)}, road_batch(SQUARE, dtype=torch.float64)
    )
    assert loss.item() == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert logs["loss"] == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_formula_values_by_hand() -> None:
    assert C_OUT == pytest.approx(12.3333333, rel=1e-6)
    assert r(0.2) + q(0.2) == pytest.approx(1.6666667 + 2.56, rel=1e-6)
    assert q(0.7) == pytest.approx(0.36)
    assert RoadBoundaryLoss().c_out == pytest.approx(C_OUT)


def test_penalty_is_monotone_towards_the_outside() -> None:
    loss = RoadBoundaryLoss()
    d = torch.linspace(0.0, 2.0, 401)
    values = loss.penalty_inside(d)
    assert torch.all(values[1:] <= values[:-1]) and values[0] <= loss.c_out
    assert values[0].item() == pytest.approx(C_OUT) and values[-1].item() == 0.0


def test_reduction_and_logged_fractions() -> None:
    points = [
        [12.0, 0.0],
        [0.0, 11.0],
        [9.8, 0.0],
        [9.3, 0.0],
        [0.0, 9.6],
        [0.0, 0.0],
        [1, 1],
        [2, 2],
    ]
    loss, logs = RoadBoundaryLoss()(
        {"trajectory": plan([points], torch.float64)}, road_batch(SQUARE, dtype=torch.float64)
    )
    expected = (2 * C_OUT + r(0.2) + q(0.2) + q(0.7) + r(0.4) + q(0.4)) / 8
    assert loss.item() == pytest.approx(expected)
    assert logs["outside_fraction"] == pytest.approx(2 / 8)
    assert logs["within_soft_fraction"] == pytest.approx(3 / 8)


def test_c_out_below_the_inside_maximum_is_refused() -> None:
    with pytest.raises(ConfigError, match="c_out"):
        RoadBoundaryLoss(c_out=5.0)
    assert RoadBoundaryLoss(c_out=20.0).c_out == 20.0
    with pytest.raises(ConfigError, match="m_safe < m_soft"):
        RoadBoundaryLoss(m_safe=1.0, m_soft=1.0)


# ---- inside test and distance ------------------------------------------------------------------
def test_polygon_with_a_hole() -> None:
    outer, hole = ring_segments(square(10.0)), ring_segments(square(2.0))
    scene = (np.concatenate([outer[0], hole[0]]), np.concatenate([outer[1], hole[1]]))
    batch = road_batch(scene, dtype=torch.float64)
    points = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [2.3, 0.0], [11.0, 0.0]]], dtype=torch.float64)
    inside = point_in_polygon(points, batch["road_segments"], batch["road_kind"])
    assert inside.tolist() == [[False, True, True, False]]  # the hole is off-road
    d = boundary_distance(points, batch["road_segments"], batch["road_kind"])
    np.testing.assert_allclose(d[0].numpy(), [2.0, 3.0, 0.3, 1.0], atol=1e-9)
    loss, _ = RoadBoundaryLoss()({"trajectory": plan(np.full((1, 8, 2), [2.3, 0.0]))}, batch)
    assert loss.item() == pytest.approx(r(0.3) + q(0.3), rel=1e-5)  # near the hole's edge


def test_inside_test_matches_shapely_on_random_points() -> None:
    polygon = shapely.Polygon(
        [(0, 0), (12, -3), (20, 6), (9, 4), (4, 14), (-3, 5)], holes=[[(5, 2), (8, 2), (6, 5)]]
    )
    rings = [np.asarray(polygon.exterior.coords)[:-1], np.asarray(polygon.interiors[0].coords)[:-1]]
    parts = [ring_segments(ring) for ring in rings]
    batch = road_batch(
        (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))
    )
    rng = np.random.default_rng(0)
    xy = rng.uniform([-5, -5], [22, 16], size=(400, 2))
    inside = point_in_polygon(
        torch.tensor(xy[None], dtype=torch.float32), batch["road_segments"], batch["road_kind"]
    )
    expected = shapely.contains_xy(polygon, xy[:, 0], xy[:, 1])
    assert (inside[0].numpy() == expected).mean() >= 0.995  # float32 on-edge ties at most


def test_clip_edges_close_the_polygon_but_are_no_boundary() -> None:
    # a road strip cut by the box front at x = 100: kind 1 on y = ±5 and x = −10, kind 2 at x = 100
    strip = np.array([[-10.0, -5.0], [100.0, -5.0], [100.0, 5.0], [-10.0, 5.0]])
    segments, kind = ring_segments(strip)
    kind[1] = 2  # the edge (100, −5) → (100, 5)
    batch = road_batch((segments, kind), dtype=torch.float64)
    loss_fn = RoadBoundaryLoss()
    at_clip_edge, _ = loss_fn({"trajectory": plan((99.8, 0.0), torch.float64)}, batch)
    assert at_clip_edge.item() == 0.0  # 0.2 m from the clip edge, 5 m from the road's edges
    near_edge, _ = loss_fn({"trajectory": plan((50.0, 4.8), torch.float64)}, batch)
    assert near_edge.item() == pytest.approx(r(0.2) + q(0.2))
    beyond = plan([[[50.0, 0.0]] * 7 + [[120.0, 0.0]]], torch.float64)  # last one past the box
    loss, logs = loss_fn({"trajectory": beyond}, batch)
    assert loss.item() == 0.0 and logs["outside_fraction"] == 0.0  # unknown, not off-road


def test_scene_without_segments_is_not_counted() -> None:
    empty = (np.zeros((0, 4)), np.zeros(0, dtype=np.int8))
    batch = road_batch(SQUARE, (np.zeros((1, 4)), np.zeros(1, dtype=np.int8)))
    trajectory = plan([[[9.8, 0.0]] * 8, [[500.0, 0.0]] * 8]).requires_grad_(True)
    loss, logs = RoadBoundaryLoss()({"trajectory": trajectory}, batch)
    assert loss.item() == pytest.approx(r(0.2) + q(0.2), rel=1e-5)  # the map-less scene is left out
    loss.backward()
    assert torch.all(trajectory.grad[1] == 0.0)
    assert torch.all(trajectory.grad[0, :, 0] > 0.0)  # descent moves it inward, away from x = 10
    segments, kind = collate_segments([empty, empty])
    nothing = plan(np.zeros((2, 8, 2))).requires_grad_(True)
    loss, logs = RoadBoundaryLoss()(
        {"trajectory": nothing}, {"road_segments": segments, "road_kind": kind}
    )
    loss.backward()
    assert loss.item() == 0.0 and logs["loss"] == 0.0 and torch.all(nothing.grad == 0.0)


# ---- gradients ---------------------------------------------------------------------------------
def test_gradcheck_away_from_branch_boundaries() -> None:
    points = [
        [9.8, 1.0],
        [9.3, -2.0],
        [0.0, 0.0],
        [12.0, 0.0],
        [-9.85, 3.0],
        [4.0, 9.6],
        [-3.0, -9.2],
        [2.0, 9.1],
    ]
    trajectory = plan([points, points[::-1]], torch.float64).requires_grad_(True)
    batch = road_batch(SQUARE, SQUARE, dtype=torch.float64)
    loss_fn = RoadBoundaryLoss()
    assert torch.autograd.gradcheck(
        lambda t: loss_fn({"trajectory": t}, batch)[0], (trajectory,), eps=1e-6, atol=1e-6
    )


def test_no_nan_gradient_on_edges_vertices_and_degenerate_segments() -> None:
    segments, kind = SQUARE
    degenerate = np.array([[3.0, 3.0, 3.0, 3.0]])  # a zero-length boundary segment
    batch = road_batch(
        (np.concatenate([segments, degenerate]), np.concatenate([kind, [1]])),
        (segments, np.full(4, 2)),  # clip edges only: no boundary to measure to
        dtype=torch.float64,
    )
    points = [
        [10.0, 0.0],
        [10.0, 10.0],
        [3.0, 3.0],
        [3.0, 3.2],
        [-10.0, -3.0],
        [0, 0],
        [9.9, 9.9],
        [1, 1],
    ]
    trajectory = plan([points, points], torch.float64).requires_grad_(True)
    loss, _ = RoadBoundaryLoss()({"trajectory": trajectory}, batch)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(trajectory.grad).all()
    assert torch.all(trajectory.grad[1] == 0.0)  # no kind-1 segment: d is far, no penalty
    assert trajectory.grad[0, 3, 1] < 0.0  # 0.2 m above the degenerate point: pushed away (up)


# ---- on a real tiny cache ----------------------------------------------------------------------
def test_expert_plans_are_rarely_penalised_on_real_roads(tiny_cache: SceneCache) -> None:
    scenes = list(tiny_cache)
    items = [drivable_segments(s, tiny_cache.map(s.map_name)) for s in scenes]
    segments, kind = collate_segments(items)
    expert = torch.tensor(np.stack([s.human_trajectory() for s in scenes]))
    loss, logs = LOSSES.create("road")(
        {"trajectory": expert}, {"road_segments": segments, "road_kind": kind}
    )
    assert torch.isfinite(loss)
    assert logs["outside_fraction"] <= 0.05 and logs["within_soft_fraction"] <= 0.1
    shifted = expert.clone()
    shifted[..., 1] += 30.0  # 30 m to the left: mostly off the road
    worse, worse_logs = LOSSES.create("road")(
        {"trajectory": shifted}, {"road_segments": segments, "road_kind": kind}
    )
    assert worse > loss and worse_logs["outside_fraction"] > logs["outside_fraction"]


# ---- arc-length-weighted L1 --------------------------------------------------------------------
def straight(step: float, first: float | None = None, n: int = 8) -> np.ndarray:
    x = step * np.arange(1, n + 1, dtype=np.float64)
    if first is not None:
        x = x - x[0] + first
    return np.stack([x, np.zeros(n), np.zeros(n)], axis=1)


def test_arc_length_weights() -> None:
    loss_fn = ArcLengthL1Loss()
    expert = torch.tensor(np.stack([straight(1.0), straight(5.0)]))  # ℓ = 7 m and 35 m
    w = loss_fn.weights(expert)
    raw = np.array([1 / (5.0 + 7.0), 1 / (5.0 + 35.0)])
    np.testing.assert_allclose(w.numpy(), raw / raw.mean())
    assert w.mean().item() == pytest.approx(1.0) and w[0] > w[1]  # the shorter plan weighs more
    far_start = torch.tensor(np.stack([straight(1.0, first=100.0), straight(5.0)]))
    torch.testing.assert_close(loss_fn.weights(far_start), w)  # origin → first is not counted
    assert ArcLengthL1Loss().weights(expert[:1]).item() == pytest.approx(1.0)


def test_l1_by_hand_and_no_gradient_through_the_weights() -> None:
    expert = torch.tensor(np.stack([straight(1.0), straight(5.0)]), requires_grad=True)
    predicted = expert.detach().clone()
    predicted[0, :, 0] += 0.3  # every x 0.3 m ahead
    predicted[0, 2, 2] += 0.1  # one heading off by 0.1 rad
    predicted[1, :, 1] -= 0.6  # every y 0.6 m to the right
    predicted.requires_grad_(True)
    loss, logs = ArcLengthL1Loss()({"trajectory": predicted}, {"expert": expert})
    # paper Eq. traj_loss: |Δx| + |Δy| + |Δθ| per pose, averaged over the 8 poses
    l1 = np.array([(8 * 0.3 + 0.1) / 8, 8 * 0.6 / 8])
    raw = np.array([1 / 12, 1 / 40])
    w = raw / raw.mean()
    assert loss.item() == pytest.approx(float((w * l1).mean()))
    assert logs["l1"] == pytest.approx(l1.mean())
    assert logs["ade"] == pytest.approx((0.3 * 8 + 0.6 * 8) / 16)
    loss.backward()
    assert predicted.grad[0, 0, 0].item() == pytest.approx(w[0] / 8 / 2)  # d|e|/de = sign, /T, /B
    assert predicted.grad[1, 0, 1].item() == pytest.approx(-w[1] / 8 / 2)
    assert expert.grad is not None and torch.all(expert.grad == -predicted.grad)  # only via |e|


def test_paper_reduction_is_three_times_drive_jepa_and_the_equation() -> None:
    """Default "paper": (1/B) Σ_b w_b (1/T) Σ_t ‖T̂_bt − T_bt‖₁ (paper Eq. traj_loss), three
    times Drive-JEPA's mean over poses × channels (methods.md §4) on any batch."""
    g = torch.Generator().manual_seed(0)
    expert = torch.cumsum(torch.rand(6, 8, 3, generator=g, dtype=torch.float64) * 3.0, dim=1)
    predicted = expert + torch.randn(6, 8, 3, generator=g, dtype=torch.float64)
    batch = {"expert": expert}
    paper, _ = ArcLengthL1Loss()({"trajectory": predicted}, batch)
    drive_jepa, logs = ArcLengthL1Loss(reduction="drive_jepa")({"trajectory": predicted}, batch)
    assert paper.item() == pytest.approx(3.0 * drive_jepa.item(), rel=1e-12)
    e, p = expert.numpy(), predicted.numpy()
    arc = np.linalg.norm(np.diff(e[:, :, :2], axis=1), axis=-1).sum(-1)  # Σ_{t=1..7}
    w = 1.0 / (5.0 + arc)
    w = w / w.mean()
    by_hand = np.mean([w[b] * np.mean([np.abs(p[b, t] - e[b, t]).sum() for t in range(8)])
                       for b in range(6)])  # fmt: skip
    assert paper.item() == pytest.approx(by_hand, rel=1e-12)
    assert logs["l1"] == pytest.approx(np.abs(p - e).mean(), rel=1e-12)


def test_heading_plain_by_default_wrapped_on_request() -> None:
    expert = torch.tensor(straight(1.0)[None])
    expert[0, :, 2] = 3.1
    predicted = expert.clone()
    predicted[0, :, 2] = -3.1
    plain, _ = ArcLengthL1Loss()({"trajectory": predicted}, {"expert": expert})
    wrapped, _ = ArcLengthL1Loss(wrap_heading=True)({"trajectory": predicted}, {"expert": expert})
    assert plain.item() == pytest.approx(6.2 * 8 / 8)  # every pose's |Δθ|, the paper's L1
    assert wrapped.item() == pytest.approx((2 * math.pi - 6.2) * 8 / 8)
    predicted[0, :, 2] = 3.1 - math.pi  # error −π wraps to +π (the interval is (−π, π])
    edge, _ = ArcLengthL1Loss(wrap_heading=True)({"trajectory": predicted}, {"expert": expert})
    assert edge.item() == pytest.approx(math.pi * 8 / 8)


def test_registered_and_checked() -> None:
    assert {"road", "trajectory"} <= set(LOSSES.names())
    with pytest.raises(ConfigError, match="gamma"):
        ArcLengthL1Loss(gamma=0.0)
    with pytest.raises(ConfigError, match="valid: paper, drive_jepa"):
        ArcLengthL1Loss(reduction="mean")
    with pytest.raises(ConfigError, match=r"^losses.trajectory.reduction='mean'; valid: paper"):
        load_config("cpu", ["losses.trajectory.reduction=mean"])  # before training starts
    assert load_config("cpu").losses.trajectory.reduction == "paper"
    with pytest.raises(ValueError, match="expert"):
        ArcLengthL1Loss()({"trajectory": torch.zeros(2, 8, 3)}, {"expert": torch.zeros(2, 6, 3)})
