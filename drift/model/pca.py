"""The fixed PCA trajectory latent of the DRIFT decoder (paper §III-B, §IV-A).

Fitted once, offline, on the position components of the train split's expert trajectories:
8 waypoints × (x, y) = 16 dimensions projected to 8 (paper §IV-A). The basis, mean and inverse
transform stay fixed through both training stages and are stored with the run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drift.data.atomic import atomic_write_bytes
from drift.errors import DriftError

INPUT_DIM = 16  # paper §IV-A: 8 two-dimensional waypoints
LATENT_DIM = 8  # paper §IV-A: projected to an eight-dimensional latent space


@dataclass(frozen=True)
class TrajectoryPCA:
    """x = (p − μ) Uᵀ and p = x U + μ, with p the flattened (x₁, y₁, …, x₈, y₈) positions."""

    components: np.ndarray  # (d, 16) orthonormal rows U
    mean: np.ndarray  # (16,) μ
    explained_variance: np.ndarray  # (d,)

    @classmethod
    def fit(cls, positions: np.ndarray, latent_dim: int = LATENT_DIM) -> TrajectoryPCA:
        """positions (N, 8, 2) expert trajectories, local frame → the PCA (SVD of the centred data)."""
        flat = np.asarray(positions, dtype=np.float64).reshape(len(positions), -1)
        if flat.shape[1] != INPUT_DIM or len(flat) <= latent_dim:
            raise DriftError(
                f"PCA fit needs more than {latent_dim} trajectories of 8 × 2 positions, got {positions.shape}"
            )
        mean = flat.mean(axis=0)
        _, singular, vt = np.linalg.svd(flat - mean, full_matrices=False)
        # a deterministic sign per component (largest-magnitude loading positive)
        signs = np.sign(vt[np.arange(len(vt)), np.abs(vt).argmax(axis=1)])
        vt = vt * signs[:, None]
        variance = singular**2 / (len(flat) - 1)
        return cls(vt[:latent_dim], mean, variance[:latent_dim])

    def encode(self, positions: np.ndarray) -> np.ndarray:
        """(..., 8, 2) → (..., d) PCA coefficients."""
        flat = np.asarray(positions, dtype=np.float64).reshape(*np.shape(positions)[:-2], INPUT_DIM)
        return (flat - self.mean) @ self.components.T

    def decode(self, coefficients: np.ndarray) -> np.ndarray:
        """(..., d) → (..., 8, 2) positions."""
        flat = np.asarray(coefficients, dtype=np.float64) @ self.components + self.mean
        return flat.reshape(*flat.shape[:-1], 8, 2)

    def save(self, path: str | Path) -> None:
        import io

        buffer = io.BytesIO()
        np.savez(
            buffer,
            components=self.components,
            mean=self.mean,
            explained_variance=self.explained_variance,
        )
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> TrajectoryPCA:
        try:
            with np.load(path, allow_pickle=False) as data:  # a run directory's file: data only
                return cls(data["components"], data["mean"], data["explained_variance"])
        except (OSError, KeyError, ValueError) as exc:
            raise DriftError(f"{path}: not a PCA file ({type(exc).__name__}); refit it") from None

    def torch_decoder(self):  # noqa: ANN201 (torch.nn.Module; torch imported lazily)
        """A torch module holding U and μ as buffers (fixed, no gradients): (..., d) → (..., 8, 2)."""
        import torch

        class PCADecoder(torch.nn.Module):
            def __init__(self, components: np.ndarray, mean: np.ndarray, std: np.ndarray) -> None:
                super().__init__()
                self.register_buffer("components", torch.as_tensor(components, dtype=torch.float32))
                self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
                # per-coefficient standard deviation on the fit data: networks emitting PCA
                # coefficients scale a unit-variance output by it (a fixed reparametrization)
                self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

            def forward(self, coefficients: torch.Tensor) -> torch.Tensor:
                flat = coefficients @ self.components + self.mean
                return flat.reshape(*flat.shape[:-1], 8, 2)

        return PCADecoder(self.components, self.mean, np.sqrt(self.explained_variance))


def expert_positions(scenes) -> np.ndarray:  # noqa: ANN001 (iterable of Scene)
    """(N, 8, 2) logged human positions of scenes, local frame: the PCA's training data."""
    return np.stack([scene.human_trajectory()[:, :2] for scene in scenes])
