"""The predictions file (ARCHITECTURE.md contracts): ``tokens`` (N,) str, ``poses`` (N, 8, 3)
float32 local rear-axle poses at 0.5 … 4.0 s; optional ``proposals`` (N, K, 8, 2) and
``proposal_alpha`` (K,). Bad files are refused with one line naming the file."""

from __future__ import annotations

import io
import zipfile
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
    atomic_write_bytes(path, npz_bytes(arrays))


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """What ``np.savez`` writes, but with a fixed zip timestamp: the same arrays give the same
    bytes whenever they are written (np.savez stamps each member with the current time), so a
    rerun's predictions file is byte-identical (docs/determinism.md)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with archive.open(info, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, np.asanyarray(value), allow_pickle=False)
    return buffer.getvalue()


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


def _real(path: Path, name: str, array: np.ndarray, need: str) -> None:
    """Refuse an array that is not real numbers: strings crashed the NaN check, and complex or
    bool poses were scored as metres (issue 13). Integers of any width and floats are metres."""
    if array.dtype.kind not in "fiu":
        raise DriftError(f"{path}: {name} has dtype {array.dtype}, need {need}")


def validate(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """The contract of the file (module docstring), checked before any value is used."""
    for key in ("tokens", "poses"):
        if key not in arrays:
            raise DriftError(
                f"{path}: missing array {key!r} (need tokens (N,) and poses (N, 8, 3))"
            )
    tokens, poses = arrays["tokens"], arrays["poses"]
    if tokens.dtype.kind != "U":
        raise DriftError(f"{path}: tokens has dtype {tokens.dtype}, need (N,) scene token strings")
    if tokens.ndim != 1:
        raise DriftError(f"{path}: tokens has shape {tokens.shape}, need (N,)")
    if poses.shape != (len(tokens), NUM_POSES, 3):
        raise DriftError(
            f"{path}: poses has shape {poses.shape}, need ({len(tokens)}, 8, 3) for {len(tokens)} tokens"
        )
    _real(path, "poses", poses, "real numbers: float32 x, y (m), heading (rad)")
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
    proposals = arrays.get("proposals")
    if proposals is not None:
        if (
            proposals.ndim != 4
            or proposals.shape[0] != len(tokens)
            or proposals.shape[2:] != (NUM_POSES, 2)
        ):
            raise DriftError(
                f"{path}: proposals has shape {proposals.shape}, need ({len(tokens)}, K, 8, 2)"
            )
        _real(path, "proposals", proposals, "real numbers: float32 x, y (m)")
        bad = ~np.isfinite(proposals).all(axis=(1, 2, 3))
        if bad.any():
            raise DriftError(
                f"{path}: proposals hold NaN or inf in {int(bad.sum())} scenes "
                f"(first token {tokens[bad][0]!s})"
            )
    alpha = arrays.get("proposal_alpha")
    if alpha is not None:
        k = proposals.shape[1] if proposals is not None else None
        shapes = [(k,), (len(tokens), k)] if k is not None else [alpha.shape]
        if alpha.shape not in shapes or alpha.ndim not in (1, 2):
            raise DriftError(
                f"{path}: proposal_alpha has shape {alpha.shape}, need ({k},) or "
                f"({len(tokens)}, {k}) for {k} proposals"
            )
        _real(path, "proposal_alpha", alpha, "real numbers: float32 α in [0, 1]")
        if not (np.isfinite(alpha).all() and (alpha >= 0).all() and (alpha <= 1).all()):
            raise DriftError(f"{path}: proposal_alpha holds values outside [0, 1] (or NaN)")
