from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from drift.data.cache import SceneCache
from drift.errors import DriftError
from drift.model.pca import LATENT_DIM, TrajectoryPCA, expert_positions


def test_pca_on_expert_trajectories(tiny_cache: SceneCache, tmp_path: Path) -> None:
    positions = expert_positions(tiny_cache)
    pca = TrajectoryPCA.fit(positions)
    assert pca.components.shape == (LATENT_DIM, 16) and pca.mean.shape == (16,)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(LATENT_DIM), atol=1e-10)
    assert np.all(np.diff(pca.explained_variance) <= 1e-9)  # sorted
    x = pca.encode(positions)
    assert x.shape == (len(positions), LATENT_DIM)
    # 8 of 16 dimensions keep smooth driving trajectories to centimetres
    assert np.abs(pca.decode(x) - positions).max() < 0.5
    pca.save(tmp_path / "pca.npz")
    again = TrajectoryPCA.load(tmp_path / "pca.npz")
    np.testing.assert_array_equal(again.components, pca.components)
    decoder = again.torch_decoder()
    assert not list(decoder.parameters())  # fixed: buffers only
    out = decoder(torch.as_tensor(x[:3], dtype=torch.float32))
    assert out.shape == (3, 8, 2)
    np.testing.assert_allclose(out.numpy(), pca.decode(x[:3]), atol=1e-4)


def test_pca_is_deterministic_and_refuses_too_little_data() -> None:
    rng = np.random.default_rng(0)
    positions = np.cumsum(rng.normal(1, 0.2, (50, 8, 2)), axis=1)
    a, b = TrajectoryPCA.fit(positions), TrajectoryPCA.fit(positions.copy())
    np.testing.assert_array_equal(a.components, b.components)
    with pytest.raises(DriftError, match="more than 8 trajectories"):
        TrajectoryPCA.fit(positions[:5])


def test_pca_load_bad_file(tmp_path: Path) -> None:
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(DriftError, match="not a PCA file"):
        TrajectoryPCA.load(tmp_path / "x.npz")
