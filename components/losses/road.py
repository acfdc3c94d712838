"""`road`: the road boundary loss on the final plan (paper §III-E, Eq. road_loss).

Each waypoint (x, y) of ``outputs["trajectory"]`` is tested against the scene's drivable polygon
(``batch["road_segments"]`` (B, S, 4) local [x0, y0, x1, y1], ``batch["road_kind"]`` (B, S):
1 road boundary, 2 clip-box edge, 0 padding; see ``drift.data.drivable``):

    outside the polygon           C_out
    inside, d < m_safe            r(d) + q(d)      r(d) = 1/(d + ε) − 1/(m_safe + ε)
    inside, m_safe ≤ d < m_soft   q(d)             q(d) = ((m_soft − d)/Δm)², Δm = m_soft − m_safe
    inside, d ≥ m_soft            0

with d the unsigned distance to the nearest kind-1 segment (a clip edge is not a road edge).
Because r(m_safe) = 0 and q(m_soft) = 0, the inside branch equals r(min(d, m_safe)) +
q(min(d, m_soft)): one continuous expression, no ``where`` over branches whose unused side could
turn an infinite value into a NaN gradient. The inside test (even-odd crossing number over kinds
1 and 2) carries no gradient; neither does C_out: an outside waypoint is pulled back by the
imitation loss, as the paper says.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from drift.data.drivable import DEFAULT_BOX, KIND_BOUNDARY, KIND_PAD
from drift.errors import ConfigError
from drift.ranges import NONNEG, POSITIVE, ranged
from drift.registry import LOSSES

_FAR = 1e6  # m²: squared distance put on non-boundary segments (finite, so min/sqrt stay clean)
_MIN_SQUARED = 1e-12  # m²: sqrt is clamped here, so d = 0 has a finite (zero) gradient
_MIN_LENGTH_SQUARED = 1e-12  # m²: a degenerate segment's projection falls back to its start


def point_in_polygon(
    points: torch.Tensor, segments: torch.Tensor, kind: torch.Tensor
) -> torch.Tensor:
    """Even-odd crossing number: (B, T, 2) points, (B, S, 4) segments, (B, S) kind → (B, T) bool.

    A horizontal ray towards +x from each point crosses an edge when the edge straddles the
    point's y (half-open, so a shared vertex counts once) and the crossing lies right of the
    point. Kinds 1 and 2 both close the polygon; padding (kind 0) is ignored. No gradient.
    """
    with torch.no_grad():
        px, py = points[..., 0, None], points[..., 1, None]  # (B, T, 1)
        ax, ay, bx, by = (segments[:, None, :, i] for i in range(4))  # (B, 1, S)
        straddles = (ay > py) != (by > py)
        dy = torch.where(straddles, by - ay, torch.ones_like(by))
        crossing_x = ax + (py - ay) * (bx - ax) / dy
        crosses = straddles & (px < crossing_x) & (kind[:, None, :] != KIND_PAD)
        return crosses.sum(dim=-1) % 2 == 1


def boundary_distance(
    points: torch.Tensor, segments: torch.Tensor, kind: torch.Tensor
) -> torch.Tensor:
    """Unsigned distance (B, T) from (B, T, 2) points to the nearest kind-1 segment of (B, S, 4).

    Differentiable in the points; 1000 m (sqrt of _FAR) when a scene has no kind-1 segment.
    """
    a, b = segments[:, None, :, :2], segments[:, None, :, 2:]  # (B, 1, S, 2)
    p = points[:, :, None, :]  # (B, T, 1, 2)
    edge = b - a
    length_squared = (edge * edge).sum(-1).clamp_min(_MIN_LENGTH_SQUARED)
    t = (((p - a) * edge).sum(-1) / length_squared).clamp(0.0, 1.0)  # (B, T, S)
    offset = p - (a + t[..., None] * edge)
    squared = (offset * offset).sum(-1)
    squared = torch.where(
        kind[:, None, :] == KIND_BOUNDARY, squared, torch.full_like(squared, _FAR)
    )
    return squared.min(dim=-1).values.clamp_min(_MIN_SQUARED).sqrt()


@dataclass
class RoadLossConfig:
    """``losses.road``: the margins of the road boundary loss (RoadBoundaryLoss defends them)."""

    enabled: bool = True  # the `losses.road.enabled=off` ablation (paper Table IV)
    # paper Eq. road_loss leaves the values open; defended in RoadBoundaryLoss
    m_safe: float = ranged(0.5, NONNEG)
    m_soft: float = ranged(1.0, POSITIVE)
    epsilon: float = ranged(0.1, POSITIVE)
    # None: r(0) + q(0), the largest inside value (monotone)
    c_out: float | None = ranged(None, NONNEG)


@LOSSES.register("road", config=RoadLossConfig)
class RoadBoundaryLoss:
    """Road boundary loss (paper §III-E, Eq. road_loss); the paper gives no values, so:

    - ``m_safe`` = 0.5 m: where the inverse-distance barrier starts; half of m_soft, so the barrier
      acts only in the last half metre before the edge.
    - ``m_soft`` = 1.0 m: VAD's boundary threshold d_thr (methods.md §6). The expert, centred in
      an edge lane, sits ≈ 1.9 m from the road edge in the embedded benchmark (lane half-width +
      curb margin) and so is never penalised. The rear-axle point carries the penalty, not the
      footprint (half width 1.15 m): the loss is a regulariser, not a DAC certificate (paper).
    - ``epsilon`` = 0.1 m: bounds the barrier at the edge, r(0) = 1/0.1 − 1/0.6 ≈ 8.3 (gradient
      −1/ε² = −100 per metre), so one waypoint on the edge cannot swamp a batch.
    - ``c_out`` = None → the inside maximum r(0) + q(0) (≈ 12.3 with the defaults): the penalty
      is then continuous at the edge and monotone towards the outside. A given value must be
      at least that (a smaller one would make leaving the road look better than grazing its edge).
      C_out has no gradient; it only sets how much the logged value weighs an outside waypoint.
    - ``box`` = the road file's window: waypoints beyond it are unknown, not off-road, and are
      left out (neither penalised nor counted).

    Reduction: the mean over the waypoints of the scenes that have segments; a scene without any
    (no map around it) contributes nothing and is not counted.
    """

    def __init__(
        self,
        cfg: RoadLossConfig | None = None,
        box: tuple[float, float, float, float] = DEFAULT_BOX,
        **changes: Any,
    ) -> None:
        """``cfg`` (default: the config's defaults), with ``changes`` of its fields on top."""
        cfg = dataclasses.replace(cfg or RoadLossConfig(), **changes)
        m_safe, m_soft, epsilon, c_out = cfg.m_safe, cfg.m_soft, cfg.epsilon, cfg.c_out
        if not 0.0 <= m_safe < m_soft:
            raise ConfigError(f"road loss: need 0 ≤ m_safe < m_soft, got {m_safe}, {m_soft}")
        if epsilon <= 0.0:
            raise ConfigError(f"road loss: epsilon {epsilon} must be positive")
        self.m_safe, self.m_soft, self.epsilon = float(m_safe), float(m_soft), float(epsilon)
        inside_max = self.r(0.0) + self.q(0.0)  # at the edge, d = 0
        if c_out is not None and c_out < inside_max:
            raise ConfigError(
                f"road loss: c_out {c_out} is below the inside maximum {inside_max:.3f} "
                "(r(0) + q(0)); raise it or leave it unset"
            )
        self.c_out = float(inside_max if c_out is None else c_out)
        self.box = tuple(float(v) for v in box)

    def r(self, d: torch.Tensor | float) -> torch.Tensor | float:
        return 1.0 / (d + self.epsilon) - 1.0 / (self.m_safe + self.epsilon)

    def q(self, d: torch.Tensor | float) -> torch.Tensor | float:
        return ((self.m_soft - d) / (self.m_soft - self.m_safe)) ** 2

    def penalty_inside(self, d: torch.Tensor) -> torch.Tensor:
        """r + q below m_safe, q up to m_soft, 0 beyond: r(min(d, m_safe)) + q(min(d, m_soft))."""
        return self.r(d.clamp_max(self.m_safe)) + self.q(d.clamp_max(self.m_soft))

    def __call__(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """outputs["trajectory"] (B, 8, 3) local poses; batch["road_segments"] (B, S, 4),
        batch["road_kind"] (B, S) → (scalar loss, logged floats)."""
        points = outputs["trajectory"][..., :2]  # (B, T, 2): only positions are penalised
        segments = torch.as_tensor(batch["road_segments"], device=points.device).to(points.dtype)
        kind = torch.as_tensor(batch["road_kind"], device=points.device)
        inside = point_in_polygon(points, segments, kind)
        d = boundary_distance(points, segments, kind)
        penalty = torch.where(inside, self.penalty_inside(d), torch.full_like(d, self.c_out))
        x_min, x_max, y_min, y_max = self.box
        with torch.no_grad():
            in_box = (
                (points[..., 0] >= x_min)
                & (points[..., 0] <= x_max)
                & (points[..., 1] >= y_min)
                & (points[..., 1] <= y_max)
            )
            has_map = (kind != KIND_PAD).any(dim=-1, keepdim=True)  # (B, 1)
            counted = in_box & has_map  # (B, T)
            count = int(counted.sum())
        if count == 0:
            loss = (points * 0.0).sum()  # zero, but still part of the graph
            return loss, {"loss": 0.0, "outside_fraction": 0.0, "within_soft_fraction": 0.0}
        loss = (penalty * counted).sum() / count
        outside = (~inside & counted).sum().item() / count
        near = (inside & counted & (d < self.m_soft)).sum().item() / count
        return loss, {
            "loss": loss.item(),
            "outside_fraction": outside,
            "within_soft_fraction": near,
        }
