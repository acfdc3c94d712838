"""FLOPs of one training step or one inference forward, counted with torch's own
``torch.utils.flop_counter.FlopCounterMode`` (``drift-bench train-throughput --flops``,
``drift-bench latency --flops``): the figure a GPU-hour estimate can start from on a machine
without a GPU (docs/cluster.md).

What the counter counts (torch.utils.flop_counter.flop_registry): matrix products (mm, addmm, bmm,
baddbmm), convolutions and fused attention, forward and backward, at 2 FLOPs per multiply-add
(``2·M·N·K`` for an (M, K) @ (K, N) product). Elementwise work (norms, activations, softmax
outside a fused kernel, the resize, the losses' arithmetic, the AdamW update) is not counted: in
a ViT-L step it is a few per cent of the matrix products. The AdamW update is about 15
elementwise FLOPs per trainable parameter (moments, bias corrections, decay, the step), a few GFLOP
for ViT-L against the TFLOPs of its forward and backward.

CPU attention: torch dispatches ``scaled_dot_product_attention`` on CPU to
``_scaled_dot_product_flash_attention_for_cpu`` (and its backward), which the registry of torch
2.13 does not list, so they are counted here with the registry's own formulas for the CUDA
kernels (``sdpa_flop_count`` / ``sdpa_backward_flop_count``): the count on CPU is the count a GPU
run's flash or memory-efficient kernels give.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.utils import flop_counter

aten = torch.ops.aten
INFERENCE_NOTE = (
    "torch.utils.flop_counter.FlopCounterMode: matrix products, convolutions and attention of "
    "one forward, 2 FLOPs per multiply-add; elementwise ops (norms, activations) not counted"
)


# FlopCounterMode hands a formula the shapes of its tensor arguments (shape_wrapper), not them
def _cpu_sdpa(query, key, value, *args, out_shape=None, **kwargs) -> int:  # noqa: ANN001
    """FLOPs of the CPU flash-attention forward: (B, H, L, E) query, (B, H, S, E) key/value."""
    return flop_counter.sdpa_flop_count(query, key, value)


def _cpu_sdpa_backward(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:  # noqa: ANN001
    """FLOPs of the CPU flash-attention backward (the registry's formula of the CUDA ones)."""
    return flop_counter.sdpa_backward_flop_count(grad_out, query, key, value)


def _custom_mapping() -> dict[Any, Callable[..., int]]:
    mapping: dict[Any, Callable[..., int]] = {}
    for name, formula in (
        ("_scaled_dot_product_flash_attention_for_cpu", _cpu_sdpa),
        ("_scaled_dot_product_flash_attention_for_cpu_backward", _cpu_sdpa_backward),
    ):
        op = getattr(aten, name, None)  # absent in a torch without the CPU kernel: nothing to add
        if op is not None and op not in flop_counter.flop_registry:
            mapping[op] = formula
    return mapping


def counter() -> flop_counter.FlopCounterMode:
    """A silent FlopCounterMode that also counts the CPU attention kernels."""
    return flop_counter.FlopCounterMode(display=False, custom_mapping=_custom_mapping())


def forward_by_part(mode: flop_counter.FlopCounterMode, model: torch.nn.Module) -> dict[str, int]:
    """FLOPs of each direct child of ``model`` (called as ``model(...)`` under ``mode``: the
    counter names its modules ``DriftPlanner.encoder``, ...) and ``other``: the rest of the count
    (the losses, code outside any child). Forward counts only: the counter attributes backward
    ops to modules through gradient hooks, and puts some of them in the wrong module."""
    counts = mode.get_flop_counts()
    prefix = type(model).__name__
    parts = {name: int(sum(counts.get(f"{prefix}.{name}", {}).values()))
             for name, _ in model.named_children()}  # fmt: skip
    parts = {name: value for name, value in parts.items() if value}
    parts["other"] = int(mode.get_total_flops()) - sum(parts.values())
    return parts


def step_flops(forward: Callable[[], torch.Tensor], update: Callable[[torch.Tensor], None],
               model: torch.nn.Module) -> dict[str, Any]:  # fmt: skip
    """FLOPs of one training step: ``forward()`` → the loss (training_step, under its autocast),
    ``update(loss)``: backward, gradient clipping, optimizer and scheduler step, zero_grad. The
    step is run for real (its update lands in the weights). {"per_step", "forward", "backward"
    (``update``'s count: the backward's matrix products; the clip and AdamW update are not
    counted), "forward_by_part"}."""
    with counter() as forward_mode:
        loss = forward()
    with counter() as update_mode:
        update(loss)
    forward_flops = int(forward_mode.get_total_flops())
    backward_flops = int(update_mode.get_total_flops())
    return {
        "per_step": forward_flops + backward_flops,
        "forward": forward_flops,
        "backward": backward_flops,
        "forward_by_part": forward_by_part(forward_mode, model),
    }


def encoder_step_flops(model: torch.nn.Module, inputs: torch.Tensor,
                       autocast: Callable[[], Any]) -> dict[str, int] | None:  # fmt: skip
    """FLOPs of the scene tokens' forward and backward alone (``model.scene_tokens``: encoder +
    projection; a gradient of ones into the tokens; what the encoder costs in a training step of
    the same trainable parameters), or None for a planner without ``scene_tokens``. Leaves no
    gradient behind (zero_grad, set to None)."""
    scene_tokens = getattr(model, "scene_tokens", None)
    if scene_tokens is None:
        return None
    with counter() as forward_mode, autocast():
        tokens = scene_tokens(inputs)
    with counter() as backward_mode:
        if tokens.requires_grad:  # stage 1 with a frozen backbone still trains the projection
            tokens.float().sum().backward()  # the sum's backward is an expand: no FLOPs counted
    model.zero_grad(set_to_none=True)
    forward_flops = int(forward_mode.get_total_flops())
    backward_flops = int(backward_mode.get_total_flops())
    return {"per_step": forward_flops + backward_flops, "forward": forward_flops,
            "backward": backward_flops}  # fmt: skip


def forward_flops(fn: Callable[..., Any], *args: Any) -> int:
    """FLOPs of one call ``fn(*args)`` (an inference forward). Counted with autograd on, on
    normal copies of the inputs, also when called under ``torch.inference_mode`` (the latency
    bench): the counter's module tracker hooks every module input that requires grad, and a
    parameter passed to a submodule has no autograd node in inference mode (AttributeError in
    torch 2.13's register_multi_grad_hook). The graph is dropped; the FLOPs are the same."""
    with torch.inference_mode(False), torch.enable_grad():
        copies = [a.clone() if isinstance(a, torch.Tensor) else a for a in args]
        with counter() as mode:
            fn(*copies)
    return int(mode.get_total_flops())


def flop_text(flops: float) -> str:
    """1.234e12 → '1.234 TFLOP'; 5.6e7 → '56 MFLOP' (4 significant digits)."""
    for scale, unit in ((1e12, "TFLOP"), (1e9, "GFLOP"), (1e6, "MFLOP")):
        if abs(flops) >= scale:
            return f"{flops / scale:.4g} {unit}"
    return f"{flops:.4g} FLOP"
