"""FLOP counts of drift-bench train-throughput --flops and drift-bench latency --flops (issue 17
item 6: the figures docs/cluster.md's GPU-hour estimates start from).

Beside tests/test_bench_latency.py (near 400 lines) rather than in it. Counts, not speeds: they
are exact on any machine, so the checks are equalities and orderings.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch.utils import flop_counter

from drift.cli import bench as bench_cli
from drift.cli import run
from drift.experiments.bench.flops import counter, flop_text, forward_flops
from drift.experiments.bench.latency import run_latency
from drift.experiments.bench.spec import LatencySpec


@pytest.fixture(scope="module")
def throughput_flops(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[int, int], dict]:
    """{(stage, batch size): report} of train-throughput --flops on the smoke profile."""
    out = tmp_path_factory.mktemp("flops")
    reports = {}
    for stage, batch in ((2, 1), (2, 2), (1, 1)):
        path = out / f"s{stage}-b{batch}.json"
        argv = ["train-throughput", "--profile", "smoke", "--quick", "--flops", "--stage",
                str(stage), "--batch-size", str(batch), "--out", str(path)]  # fmt: skip
        assert run(bench_cli.main, argv) == 0
        reports[(stage, batch)] = json.loads(path.read_text())
    return reports


def test_step_flops_are_positive_and_add_up(throughput_flops: dict) -> None:
    for (stage, batch), report in throughput_flops.items():
        assert report["complete"] is True and report["stage"] == stage
        counted = report["flops"]
        assert report["flops_per_step"] == counted["per_step"] > 0
        assert counted["forward"] > 0 and counted["backward"] > 0
        assert counted["forward"] + counted["backward"] == counted["per_step"]
        assert report["flops_per_scene"] == pytest.approx(counted["per_step"] / batch)
        parts = counted["forward_by_part"]
        assert parts["encoder"] > 0 and parts["generator"] > 0
        assert sum(parts.values()) == counted["forward"]
        assert 0 < counted["encoder_step"]["per_step"] < counted["per_step"]


def test_stage2_counts_the_backward_through_the_encoder(throughput_flops: dict) -> None:
    stage1, stage2 = throughput_flops[(1, 1)]["flops"], throughput_flops[(2, 1)]["flops"]
    assert stage2["per_step"] > stage1["per_step"]
    # the same encoder forward; stage 1 freezes it (train.stage1_encoder), so no backward there
    assert stage2["forward_by_part"]["encoder"] == stage1["forward_by_part"]["encoder"]
    assert stage2["encoder_step"]["backward"] > stage1["encoder_step"]["backward"]
    assert stage2["backward"] - stage1["backward"] >= (
        stage2["encoder_step"]["backward"] - stage1["encoder_step"]["backward"]
    )
    assert "aggregator" in stage2["forward_by_part"]  # stage 1 skips the Aggregation Head
    assert "aggregator" not in stage1["forward_by_part"]


def test_step_flops_scale_with_the_batch(throughput_flops: dict) -> None:
    one, two = throughput_flops[(2, 1)], throughput_flops[(2, 2)]
    assert two["flops_per_step"] == pytest.approx(2 * one["flops_per_step"], rel=0.05)
    assert two["flops_per_scene"] == pytest.approx(one["flops_per_scene"], rel=0.05)


def test_throughput_prints_the_flops(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    argv = ["train-throughput", "--profile", "smoke", "--quick", "--batch-size", "1"]
    assert run(bench_cli.main, [*argv, "--flops"]) == 0
    assert "FLOPs (FlopCounterMode, one step)" in capsys.readouterr().out
    out = tmp_path / "plain.json"
    assert run(bench_cli.main, [*argv, "--out", str(out)]) == 0  # without --flops: no count
    assert "FLOPs" not in capsys.readouterr().out
    assert "flops" not in json.loads(out.read_text())


def test_cpu_attention_is_counted_as_the_explicit_products() -> None:
    """torch 2.13's registry lacks the CPU flash-attention kernels; the counter adds them with
    the registry's formulas: the forward equals the two batched products written out."""
    q, k, v = (torch.randn(2, 4, 16, 8, requires_grad=True) for _ in range(3))
    with counter() as mode:
        F.scaled_dot_product_attention(q, k, v).sum().backward()
    shape = (2, 4, 16, 8)
    expected = flop_counter.sdpa_flop_count(shape, shape, shape)
    expected += flop_counter.sdpa_backward_flop_count(shape, shape, shape, shape)
    assert mode.get_total_flops() == expected > 0
    explicit = forward_flops(
        lambda a, b, c: torch.softmax(a @ b.transpose(-1, -2), -1) @ c, q, k, v
    )
    fused = forward_flops(F.scaled_dot_product_attention, q, k, v)
    assert fused == explicit == 2 * 2 * (2 * 4) * 16 * 16 * 8  # two (16×8)·(8×16)-sized products


def test_latency_flops_module_and_full(tmp_path: Path) -> None:
    """latency --flops counts before the rows (here all skipped by the budget): the full model
    is the module plus one shared encoder forward."""
    spec = LatencySpec(profile="smoke", device="cpu", ks=[1], quick=True,
                       compile_modes=["eager"], precisions=["fp32"],
                       generators=["drift", "none"], budget_s=1e-9, flops=True)  # fmt: skip
    out = tmp_path / "latency.json"
    data = run_latency(spec, out, log=lambda line: None)
    counts = json.loads(out.read_text())["flops"]["by_generator"]
    assert set(counts) == {"drift", "none"} and data["flops"]["batch_size"] == 1
    encoder = {name: c["full"] - c["module"] for name, c in counts.items()}
    assert encoder["drift"] == encoder["none"] > 0
    assert counts["drift"]["module"] > counts["none"]["module"] > 0  # K proposals vs one plan


def test_flop_text() -> None:
    assert flop_text(1.5e12) == "1.5 TFLOP" and flop_text(2.5e9) == "2.5 GFLOP"
    assert flop_text(5.6e7) == "56 MFLOP" and flop_text(12) == "12 FLOP"
