"""Geometry kernels of the fast scorer: batched shapely 2 predicates over many scenes at once.

Every exact test is the same GEOS predicate the reference path (:mod:`drift.scoring.metrics`)
calls, on the same coordinates: ``contains_xy`` for point-in-polygon, ``intersects`` for
polygon overlap, ``line_locate_point`` / ``distance`` for the centerline. What is batched is
the candidate search: axis-aligned boxes in numpy (a conservative filter: the box of a polygon
is the min / max of its own coordinates, so overlapping polygons always have overlapping
boxes). Shapely's STRtree is not used: querying it needs a GEOS point per ego corner, and
building those costs more than the box filters.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

FLOAT = np.float64


def polygons_from_rings(rings: Sequence[np.ndarray]) -> np.ndarray:
    """Ragged rings [(K_i, 2)] -> (n,) shapely Polygons, as ``Polygon(ring)`` builds them."""
    if len(rings) == 0:
        return np.empty(0, dtype=object)
    sizes = np.fromiter((len(r) for r in rings), dtype=np.int64, count=len(rings))
    coords = np.concatenate([np.asarray(r, dtype=FLOAT).reshape(-1, 2) for r in rings])
    indices = np.repeat(np.arange(len(rings)), sizes)
    return shapely.polygons(shapely.linearrings(coords, indices=indices))


def boxes(corners: np.ndarray) -> np.ndarray:
    """(..., K, 2) polygon vertices -> (..., 4) axis-aligned boxes (min x, min y, max x, max y)."""
    k = corners.shape[-2]
    if k == 1:
        return np.concatenate([corners[..., 0, :], corners[..., 0, :]], axis=-1)
    if k == 4:  # element-wise minima are much faster than a reduction over a short axis
        c = [corners[..., i, :] for i in range(4)]
        lo = np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3]))
        hi = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
    else:
        lo = corners.min(axis=-2)
        hi = corners.max(axis=-2)
    return np.concatenate([lo, hi], axis=-1)


def overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Closed overlap of boxes (..., 4) and (..., 4) -> (...) bool."""
    return (
        (a[..., 0] <= b[..., 2])
        & (b[..., 0] <= a[..., 2])
        & (a[..., 1] <= b[..., 3])
        & (b[..., 1] <= a[..., 3])
    )


def group_pairs(
    keys: np.ndarray, starts: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For every item i with group keys[i], pair it with each member starts[g] … starts[g] +
    counts[g] − 1 of its group -> (item indices, member indices), both (Σ counts[keys],)."""
    reps = counts[keys]
    items = np.repeat(np.arange(len(keys)), reps)
    if len(items) == 0:
        return items, items.copy()
    offsets = np.arange(len(items)) - np.repeat(np.cumsum(reps) - reps, reps)
    return items, starts[keys][items] + offsets


def csr(groups: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Members sorted by group -> (order, starts (G,), counts (G,)): members of g are
    order[starts[g] : starts[g] + counts[g]]."""
    order = np.argsort(groups, kind="stable")
    counts = np.bincount(groups, minlength=num_groups)
    starts = np.cumsum(counts) - counts
    return order, starts, counts


def contains_xy_pairs(polygons: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Strict point-in-polygon for pairs: polygons[i] (n,) contains xy[i] (n, 2) (the reference's
    ``shapely.contains_xy``, i.e. ``shapely.vectorized.contains`` semantics)."""
    if len(polygons) == 0:
        return np.zeros(0, dtype=bool)
    return shapely.contains_xy(polygons, xy[:, 0], xy[:, 1])


def intersects_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise ``intersects`` of two geometry arrays (empty-safe)."""
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    return shapely.intersects(a, b)
