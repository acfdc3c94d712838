"""The predictions file (ARCHITECTURE.md contracts): ``tokens`` (N,) str, ``poses`` (N, 8, 3)
float32 local rear-axle poses at 0.5 … 4.0 s; optional ``proposals`` (N, K, 8, 2) and
``proposal_alpha`` (K,). Bad files are refused with one line naming the file."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from drift.data.atomic import atomic_write_bytes
from drift.errors import DriftError

NUM_POSES = 8


def save_predictions(
    path: str | Path, tokens: list[str], poses: np.ndarray, **optional: np.ndarray
) -> None:
    arrays = {
        "tokens": np.asarray(tokens, dtype=str),
        "poses": np.asarray(poses, dtype=np.float32),
        **optional,
    }
    validate(Path(path), arrays)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_predictions(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise DriftError(f"{path}: no such predictions file") from None
    except Exception as exc:
        raise DriftError(
            f"{path}: not a readable .npz predictions file ({type(exc).__name__})"
        ) from None
    validate(path, arrays)
    return arrays


def validate(path: Path, arrays: dict[str, np.ndarray]) -> None:
    for key in ("tokens", "poses"):
        if key not in arrays:
            raise DriftError(
                f"{path}: missing array {key!r} (need tokens (N,) and poses (N, 8, 3))"
            )
    tokens, poses = arrays["tokens"], arrays["poses"]
    if tokens.ndim != 1:
        raise DriftError(f"{path}: tokens has shape {tokens.shape}, need (N,)")
    if poses.shape != (len(tokens), NUM_POSES, 3):
        raise DriftError(
            f"{path}: poses has shape {poses.shape}, need ({len(tokens)}, 8, 3) for {len(tokens)} tokens"
        )
    bad = ~np.isfinite(poses).all(axis=(1, 2))
    if bad.any():
        raise DriftError(
            f"{path}: {int(bad.sum())} trajectories hold NaN or inf (first token {tokens[bad][0]!s})"
        )
    unique, counts = np.unique(tokens, return_counts=True)
    if (counts > 1).any():
        raise DriftError(
            f"{path}: duplicate token {unique[counts > 1][0]!s} ({int((counts > 1).sum())} duplicated)"
        )
    if "proposals" in arrays:
        proposals = arrays["proposals"]
        if (
            proposals.ndim != 4
            or proposals.shape[0] != len(tokens)
            or proposals.shape[2:] != (NUM_POSES, 2)
        ):
            raise DriftError(
                f"{path}: proposals has shape {proposals.shape}, need ({len(tokens)}, K, 8, 2)"
            )
