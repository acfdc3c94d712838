"""The `vjepa2` encoder: offline weight loading, preprocessing, token shapes, RoPE grid, gradients."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

pytest.importorskip("transformers")
from transformers import VJEPA2Config, VJEPA2Model  # noqa: E402

from components.encoders.vjepa2 import TINY_CONFIG, VJEPA2Encoder, grid_position_ids  # noqa: E402
from drift.errors import ConfigError, DriftError  # noqa: E402
from drift.registry import ENCODERS  # noqa: E402

# methods.md §5: tiny config → 32×32 crop, patch 8 → a 4×4 grid; tubelet 2 → 2 frames per slot
GRID = 4
HIDDEN = TINY_CONFIG["hidden_size"]


def tiny(**changes) -> VJEPA2Encoder:
    torch.manual_seed(0)
    return VJEPA2Encoder(**{**VJEPA2Encoder.tiny_kwargs(), **changes})


def camera(batch: int = 2, height: int = 36, width: int = 64) -> torch.Tensor:
    torch.manual_seed(1)
    return torch.rand(batch, 4, 3, height, width)


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, VJEPA2Model]:
    """A tiny random VJEPA2Model written with save_pretrained."""
    torch.manual_seed(0)
    model = VJEPA2Model(VJEPA2Config(**TINY_CONFIG)).eval()
    folder = tmp_path_factory.mktemp("vjepa2_weights")
    model.save_pretrained(folder)
    return folder, model


def test_registered() -> None:
    assert ENCODERS.get("vjepa2") is VJEPA2Encoder


def test_loaded_weights_reproduce_the_original_features(saved: tuple[Path, VJEPA2Model]) -> None:
    folder, model = saved
    encoder = VJEPA2Encoder(weights=str(folder)).eval()
    assert encoder.pretrained and encoder.dim == HIDDEN
    frames = camera()
    # independent preprocessing: previous + current frame, bilinear to the crop, ImageNet mean/std
    clip = frames[:, 2:].flatten(0, 1)
    clip = F.interpolate(clip, size=(32, 32), mode="bilinear", antialias=True)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    clip = ((clip - mean) / std).view(2, 2, 3, 32, 32)
    with torch.no_grad():
        expected = model(clip, skip_predictor=True).last_hidden_state
        tokens = encoder(frames)
    assert tokens.shape == (2, GRID * GRID, HIDDEN)
    torch.testing.assert_close(tokens, expected, rtol=0, atol=1e-6)
    assert not any(name.startswith("predictor") for name, _ in encoder.named_parameters())


def test_random_config_is_not_pretrained() -> None:
    assert tiny().pretrained is False


@pytest.mark.parametrize(
    ("changes", "tokens"),
    [
        ({}, GRID * GRID),  # 2 frames = 1 tubelet slot
        ({"frames": 4}, 2 * GRID * GRID),  # 2 tubelet slots
        ({"pool": 2}, (GRID // 2) ** 2),
        ({"frames": 4, "pool": 2}, 2 * (GRID // 2) ** 2),
        ({"pool": 4}, 1),
    ],
)
def test_token_shapes(changes: dict, tokens: int) -> None:
    out = tiny(**changes)(camera(batch=3))
    assert out.shape == (3, tokens, 16) and torch.isfinite(out).all()


def test_no_projection_keeps_the_hidden_size() -> None:
    encoder = tiny(dim=None)
    assert encoder.dim == HIDDEN and encoder(camera()).shape == (2, GRID * GRID, HIDDEN)


def test_pooling_averages_the_token_grid() -> None:
    full = tiny(dim=None)
    pooled = tiny(dim=None, pool=2)
    frames = camera(batch=1)
    with torch.no_grad():
        grid = full(frames).view(1, GRID, GRID, HIDDEN)
        expected = grid[:, :2, :2].mean(dim=(1, 2))  # top-left 2×2 cell
        assert torch.allclose(pooled(frames)[:, 0], expected, atol=1e-6)


def test_frames_uses_the_most_recent_history() -> None:
    encoder = tiny()
    frames = camera()
    changed = frames.clone()
    changed[:, :2] = 0.0  # the two oldest frames do not go in with frames=2
    assert torch.equal(encoder(frames), encoder(changed))
    changed[:, 3] = 0.0
    assert not torch.equal(encoder(frames), encoder(changed))


def test_missing_folder_is_one_line_error(tmp_path: Path) -> None:
    folder = tmp_path / "nowhere"
    with pytest.raises(DriftError) as error:
        VJEPA2Encoder(weights=str(folder))
    message = str(error.value)
    assert str(folder) in message and "\n" not in message


def test_folder_without_weights_is_one_line_error(
    saved: tuple[Path, VJEPA2Model], tmp_path: Path
) -> None:
    (tmp_path / "config.json").write_text((saved[0] / "config.json").read_text())
    with pytest.raises(DriftError) as error:
        VJEPA2Encoder(weights=str(tmp_path))
    assert str(tmp_path) in str(error.value) and "\n" not in str(error.value)
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(DriftError) as error:
        VJEPA2Encoder(weights=str(tmp_path))
    assert str(tmp_path) in str(error.value) and "\n" not in str(error.value)


def test_missing_transformers_is_one_line_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "transformers", None)  # makes `import transformers` fail
    with pytest.raises(DriftError, match=r'pip install -e "\.\[vjepa\]"') as error:
        tiny()
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    "changes",
    [
        {"frames": 3},  # not a multiple of tubelet 2
        {"frames": 6},
        {"pool": 3},  # does not divide the 4×4 grid
        {"input_shape": "letterbox"},
        {"native_size": (32, 64)},  # only with input_shape="native"
        {"input_shape": "native", "native_size": (30, 64)},  # not a patch multiple
        {"weights": "/somewhere"},  # weights and config together
        {"config": None},  # neither
        {"config": {**TINY_CONFIG, "no_such_field": 1}},  # a typo must not pass silently
        {"config": {**TINY_CONFIG, "hidden_size": 47}},  # not divisible by 2 heads
        {"config": {**TINY_CONFIG, "crop_size": 36}},  # not a patch multiple
    ],
)
def test_bad_arguments_raise_config_error(changes: dict) -> None:
    with pytest.raises(ConfigError):
        tiny(**changes)


def test_native_position_ids_follow_the_true_grid() -> None:
    encoder = tiny(input_shape="native", native_size=(32, 64))  # 4 × 8 tokens per frame
    square = tiny()
    tokens = torch.zeros(1, 2 * 4 * 8, HIDDEN)  # 2 tubelet slots
    native_ids = encoder.backbone.layer[0].attention.get_position_ids(tokens)
    frame, row, column = torch.meshgrid(
        torch.arange(2), torch.arange(4), torch.arange(8), indexing="ij"
    )
    for got, want in zip(native_ids, (frame, row, column), strict=True):
        assert torch.equal(got, want.flatten())
    square_ids = square.backbone.layer[0].attention.get_position_ids(tokens)
    assert any(not torch.equal(a, b) for a, b in zip(native_ids, square_ids, strict=True))
    out = encoder(camera())
    assert out.shape == (2, 4 * 8, 16) and torch.isfinite(out).all()
    pooled = tiny(input_shape="native", native_size=(32, 64), pool=2, frames=4)
    assert pooled(camera()).shape == (2, 2 * 2 * 4, 16)


def test_native_at_square_size_matches_square() -> None:
    """On a square grid the override reproduces HF's own ids, so the outputs agree exactly."""
    frames = camera()
    native = tiny(input_shape="native", native_size=(32, 32))
    assert torch.equal(native(frames), tiny()(frames))
    assert torch.equal(
        grid_position_ids(native.backbone.layer[0].attention, 3, 5, torch.zeros(1, 30, 1))[2],
        torch.arange(30) % 5,
    )


def test_native_encoder_survives_deepcopy() -> None:
    encoder = tiny(input_shape="native", native_size=(32, 64))
    clone = copy.deepcopy(encoder)
    attention = clone.backbone.layer[0].attention
    assert attention.get_position_ids.args[0] is attention  # bound to the copy, not the original
    assert torch.equal(clone(camera()), encoder(camera()))


def test_gradient_reaches_projection_and_backbone() -> None:
    encoder = tiny(pool=2)
    encoder(camera()).square().mean().backward()
    patch = encoder.backbone.embeddings.patch_embeddings.proj.weight
    for parameter in (encoder.project.weight, patch, encoder.backbone.layer[-1].mlp.fc2.weight):
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0


def test_frozen_backbone_trains_only_the_projection(saved: tuple[Path, VJEPA2Model]) -> None:
    encoder = VJEPA2Encoder(weights=str(saved[0]), dim=16)
    if encoder.pretrained:  # what stage 1 does with a pretrained encoder
        encoder.backbone.requires_grad_(False)
    encoder(camera()).sum().backward()
    assert encoder.project.weight.grad is not None
    assert all(p.grad is None for p in encoder.backbone.parameters())


class _RunsCode:
    """Unpickling this calls os.system (what a tampered pytorch_model.bin could do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        import os

        return (os.system, (f"touch {self.marker}",))


def test_pickled_weights_are_never_unpickled(
    saved: tuple[Path, VJEPA2Model], tmp_path: Path
) -> None:
    """Only model.safetensors is read: a pickled pytorch_model.bin beside config.json (one that
    would run code when loaded) is refused in one line and never opened (docs/security.md).
    A regression guard: transformers' own ``torch.load(weights_only=True)`` also stops this
    pickle today; ``use_safetensors=True`` keeps it from being parsed at all."""
    import pickle

    marker = tmp_path / "ran"
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "config.json").write_text((saved[0] / "config.json").read_text())
    (folder / "pytorch_model.bin").write_bytes(pickle.dumps(_RunsCode(marker)))
    with pytest.raises(DriftError) as error:
        VJEPA2Encoder(weights=str(folder))
    assert str(folder) in str(error.value) and "\n" not in str(error.value)
    assert not marker.exists()
