"""drift-bench latency / train-throughput, drift-report --bench and bench/gpu.sh (issue 7).

Only the shape of the output is checked, never a speed (ecosystem.md §4: CI has 2 cores and no
GPU). The quick runs use eager mode: a real torch.compile on this CPU takes minutes; the compile
columns' bookkeeping is checked with torch.compile replaced.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from drift.cli import bench as bench_cli
from drift.cli import report as report_cli
from drift.cli import run
from drift.experiments.bench.latency import run_latency
from drift.experiments.bench.protocol import PROTOCOL, QUICK_CALLS, QUICK_WARMUP
from drift.experiments.bench.spec import LatencySpec
from drift.experiments.bench.subjects import build_random, inputs, module_fn, scaled_counts
from drift.experiments.bench.summary import format_latency

# pytest-xdist (pyproject.toml): the module on one worker, its latency run once
pytestmark = pytest.mark.xdist_group("test_bench_latency")

ROOT = Path(__file__).resolve().parents[1]
GPU_SH = ROOT / "bench" / "gpu.sh"
GENERATORS = ("drift", "diffusion", "none")


@pytest.fixture(scope="module")
def latency_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "latency.json"
    argv = ["latency", "--profile", "smoke", "--device", "cpu", "--quick", "--k", "1,8",
            "--compile", "eager", "--out", str(out)]  # fmt: skip
    assert run(bench_cli.main, argv) == 0
    return out


def _check_stats(row: dict) -> None:
    assert row["status"] == "ok", row
    assert row["median_ms"] > 0
    assert row["p90_ms"] >= row["median_ms"]
    assert row["iqr_ms"] >= 0
    assert row["calls"] == QUICK_CALLS and row["warmup"] == QUICK_WARMUP


def test_latency_json_is_well_formed(latency_file: Path) -> None:
    data = json.loads(latency_file.read_text())
    assert data["protocol"] == PROTOCOL == "drift-latency-v2"
    assert data["complete"] is True
    assert data["quick"] is True and "quick" in data["quick_note"]
    assert data["profile"] == "smoke" and data["batch_size"] == 1 and data["seed"] == 0
    assert isinstance(data["config_hash"], str) and data["config_hash"]
    hw = data["hardware"]
    assert hw["threads"] == 1 and hw["device_type"] == "cpu"
    for key in ("device", "cpu_model", "torch", "git_sha", "cpu_count"):
        assert hw[key] not in (None, ""), key
    assert "latency does not depend on the weights" in data["weights"]
    assert data["inputs"]["frames"] == [1, 4, 3, 36, 64]  # smoke: 64 px wide, 16:9
    assert data["full_matches_forward_m"] == 0.0  # module composition = DriftPlanner.forward
    assert set(data["generators"]) == set(GENERATORS)
    for info in data["generators"].values():
        assert info["proposals"] == 48 and info["parameters"]["total"] > 0
        assert (
            info["parameters"]["total"]
            == info["parameters"]["encoder"] + (info["parameters"]["module"])
        )
    rows = {(r["generator"], r["part"], r["compile"], r["precision"]): r for r in data["results"]}
    assert len(rows) == len(data["results"]) == 3 * 2 * 2
    for gen in GENERATORS:
        for part in ("module", "full"):
            reference = rows[(gen, part, "eager", "fp32")]
            _check_stats(reference)
            assert reference["plan_max_diff_m"] == 0.0
            bf16 = rows[(gen, part, "eager", "bf16")]
            _check_stats(bf16)
            assert bf16["finite"] is True
            assert bf16["plan_max_diff_m"] is not None and math.isfinite(bf16["plan_max_diff_m"])
            if gen != "none":  # `none` decodes no proposals
                assert math.isfinite(bf16["proposals_max_diff_m"])
            else:
                assert bf16["proposals_max_diff_m"] is None
    sweep = {(r["generator"], r["proposals"]): r for r in data["k_sweep"]}
    assert set(sweep) == {(g, k) for g in ("drift", "diffusion") for k in (1, 8)}
    for row in sweep.values():
        _check_stats(row)
    assert sweep[("drift", 8)]["weights"] == "random-init"
    ratios = {(r["table"], r["part"], r["precision"], r["proposals"]): r for r in data["ratios"]}
    for part in ("module", "full"):
        ratio = ratios[("results", part, "fp32", 48)]
        assert ratio["diffusion_over_drift"] > 0
        assert math.isclose(ratio["diffusion_over_drift"],
                            ratio["diffusion_ms"] / ratio["drift_ms"])  # fmt: skip
    assert ("k_sweep", "module", "fp32", 8) in ratios


def test_compile_columns_and_compile_failures(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """The compile bookkeeping with torch.compile replaced: a working "compile" (identity) gives
    timed rows with first-call times and zero difference; a failing one a one-line reason."""
    calls = []

    def fake_compile(fn, mode=None):  # noqa: ANN001, ANN202
        calls.append(mode)
        if len(calls) % 2 == 0:

            def broken(*args):  # noqa: ANN002, ANN202
                raise RuntimeError("no C++ compiler\nsecond line")

            return broken
        return fn

    monkeypatch.setattr(torch, "compile", fake_compile)
    spec = LatencySpec(profile="smoke", device="cpu", ks=[8], quick=True,
                          compile_modes=["eager", "default"], precisions=["fp32"],
                          generators=["drift", "diffusion"])  # fmt: skip
    out = tmp_path / "compiled.json"
    data = run_latency(spec, out, log=lambda line: None)
    assert json.loads(out.read_text())["complete"] is True
    compiled = [r for r in data["results"] if r["compile"] == "default"]
    assert len(compiled) == 4  # 2 generators × (module, full)
    ok = [r for r in compiled if r["status"] == "ok"]
    failed = [r for r in compiled if r["status"] == "failed"]
    assert ok and failed
    for row in ok:
        _check_stats(row)
        assert row["first_call_s"] >= 0 and row["plan_max_diff_m"] == 0.0
    for row in failed:
        assert row["reason"] == "RuntimeError: no C++ compiler second line"
    assert len(data["compile"]) == 4
    assert any("failed" in c for c in data["compile"])
    assert "failed" in format_latency(data)


def test_budget_marks_skipped_rows(tmp_path: Path) -> None:
    spec = LatencySpec(profile="smoke", device="cpu", ks=[1], quick=True,
                          compile_modes=["eager"], precisions=["fp32"],
                          generators=["drift"], budget_s=1e-9)  # fmt: skip
    data = run_latency(spec, None, log=lambda line: None)
    assert all(r["status"] == "skipped" for r in data["results"] + data["k_sweep"])
    assert "time budget" in data["results"][0]["reason"]


BAD = [
    (["--device", "tpu"], "--device 'tpu'"),
    (["--k", "0,8"], "--k"),
    (["--k", "a,b"], "--k"),
    (["--k", ""], "--k"),
    (["--compile", "fastest"], "--compile"),
    (["--compile", "eager,reduce-overhead"], "reduce-overhead"),
    (["--precision", "fp8"], "--precision"),
    (["--generators", "gan"], "--generators"),
    (["--profile", "huge"], "--profile"),
    (["--threads", "0"], "--threads"),
]


@pytest.mark.parametrize(("extra", "needle"), BAD)
def test_bad_latency_input_is_one_line_exit_2(extra: list[str], needle: str, capsys) -> None:  # noqa: ANN001
    argv = ["latency", "--profile", "smoke", "--quick", "--compile", "eager", *extra]
    assert run(bench_cli.main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_without_cuda_is_one_line_exit_2(capsys) -> None:  # noqa: ANN001
    for argv in (["latency", "--device", "cuda", "--quick"],
                 ["train-throughput", "--device", "cuda", "--quick"]):  # fmt: skip
        assert run(bench_cli.main, argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "no CUDA device" in err


def test_scaled_counts_keep_the_mix() -> None:
    assert scaled_counts([0.5, 0.9], [32, 16], 48) == ([0.5, 0.9], [32, 16])
    assert scaled_counts([0.5, 0.9], [32, 16], 96) == ([0.5, 0.9], [64, 32])
    assert scaled_counts([0.5, 0.9], [32, 16], 1) == ([0.5], [1])
    for k in (1, 2, 7, 8, 16, 100):
        assert sum(scaled_counts([0.5, 0.9], [32, 16], k)[1]) == k


# ---- drift-report --bench ---------------------------------------------------------------------
def test_report_renders_the_bench_json(latency_file: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "reports"
    assert run(report_cli.main, ["--bench", str(latency_file), "--out", str(out)]) == 0
    md = (out / "latency_bench-smoke.md").read_text()
    for needle in ("protocol: drift-latency-v2", "threads: 1", "git SHA:", "device:",
                   "Latency at batch 1", "Module latency against the proposal count K",
                   "QUICK RUN", "| drift | module | 48 | eager | fp32 |", "×"):  # fmt: skip
        assert needle in md, needle
    tex = (out / "latency_bench-smoke.tex").read_text()
    assert "\\toprule" in tex and "$\\times$" in tex and "×" not in tex
    with open(out / "latency_bench-smoke.csv", newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["table"].startswith("Latency at batch")]
    assert {r["generator"] for r in rows} == set(GENERATORS)
    assert all(float(r["median_ms"]) > 0 for r in rows)
    # picked up from <runs>/bench/ without --bench, next to the experiments
    runs = tmp_path / "runs"
    (runs / "bench").mkdir(parents=True)
    (runs / "bench" / "latency.json").write_text(latency_file.read_text())
    out2 = tmp_path / "reports2"
    assert run(report_cli.main, ["--runs", str(runs), "--out", str(out2)]) == 0
    assert (out2 / "latency_bench-smoke.md").exists()
    capsys.readouterr()
    # a file that is not a bench file: one line, exit 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"protocol": "something-else"}))
    assert run(report_cli.main, ["--bench", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a drift-bench" in err


def test_train_throughput_json(tmp_path: Path) -> None:
    from drift.experiments.report.bench import bench_throughput_table, load_bench

    out = tmp_path / "tp.json"
    argv = ["train-throughput", "--profile", "smoke", "--quick", "--batch-size", "4",
            "--out", str(out)]  # fmt: skip
    assert run(bench_cli.main, argv) == 0
    data = json.loads(out.read_text())
    assert data["protocol"] == "drift-train-throughput-v1" and data["stage"] == 2
    assert data["batch_size"] == 4 and data["steps"] == 2 and data["quick"] is True
    assert data["steps_per_s"] > 0 and data["step_p90_s"] >= data["step_median_s"]
    assert set(data["losses"]) == {"trajectory", "drift", "road"}
    assert bench_throughput_table(load_bench(out)).rows[0][2] == "4"


# ---- bench/gpu.sh -----------------------------------------------------------------------------
def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(extra)
    return env


def test_gpu_script_parses_and_its_commands_are_valid(tmp_path: Path, monkeypatch, capsys) -> None:  # noqa: ANN001
    subprocess.run(["bash", "-n", str(GPU_SH)], check=True)
    out = subprocess.run(["bash", str(GPU_SH)], env=_env(DRY_RUN="1", OUT=str(tmp_path)),
                         capture_output=True, text=True, check=True, timeout=60)  # fmt: skip
    commands = [shlex.split(line)[1:] for line in out.stdout.splitlines()
                if line.startswith("DRY-RUN drift-")]  # fmt: skip
    names = [c[0] + " " + c[1] for c in commands]
    assert names == ["drift-bench latency", "drift-bench train-throughput",
                     "drift-bench train-throughput", "drift-report --bench"]  # fmt: skip
    latency = commands[0][1:]
    assert latency[latency.index("--out") + 1] == f"{tmp_path}/latency-paper-cuda.json"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # the GPU machine's view
    args = bench_cli._parser().parse_args(latency)
    spec = bench_cli.latency_spec(args)
    assert (spec.profile, spec.device, spec.ks) == ("paper", "cuda", [1, 8, 16, 48, 96])
    assert spec.compile_modes == ["eager", "default", "reduce-overhead"]
    assert spec.precisions == ["fp32", "bf16"] and spec.quick is False
    for command in commands[1:3]:
        args = bench_cli._parser().parse_args(command[1:])
        assert (args.profile, args.device, args.steps) == ("paper", "cuda", 30)
    monkeypatch.undo()
    # drift-report's arguments parse (the files do not exist here: one-line error, exit 2)
    assert run(report_cli.main, commands[3][1:]) == 2
    assert "no such bench file" in capsys.readouterr().err


@pytest.mark.slow  # ~25 s: the whole GPU script on CPU
def test_gpu_script_cpu_fallback_runs(tmp_path: Path) -> None:
    """The script's own CPU path: the same steps with --device cpu --profile smoke --quick."""
    out = tmp_path / "bench-out"
    env = _env(OUT=str(out), DEVICE="cpu", PROFILE="smoke", QUICK="1", COMPILE="eager", K="8",
               PRECISION="fp32", GENERATORS="drift,diffusion", THROUGHPUT_PRECISIONS="bf16")  # fmt: skip
    result = subprocess.run(["bash", str(GPU_SH)], env=env, capture_output=True, text=True,
                            timeout=300, cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert f"everything is under {out}" in result.stdout
    latency = json.loads((out / "latency-smoke-cpu.json").read_text())
    assert latency["complete"] and latency["quick"] and latency["hardware"]["threads"] == 1
    throughput = json.loads((out / "train-throughput-smoke-cpu-bf16.json").read_text())
    assert throughput["precision"] == "bf16" and throughput["steps_per_s"] > 0
    md = (out / "reports" / "latency_bench-smoke.md").read_text()
    assert "Training throughput" in md and "Latency at batch 1" in md


# ---- the GPU path of the forward: batched, no host syncs, buffers not copies ------------------
def _pca():  # noqa: ANN202
    from drift.model.pca import TrajectoryPCA

    rng = np.random.default_rng(0)
    return TrajectoryPCA.fit(np.cumsum(rng.normal(1.0, 0.3, (64, 8, 2)), axis=1))


def test_diffusion_box_buffers_give_identical_outputs(monkeypatch) -> None:  # noqa: ANN001
    """The normalization box as device buffers (no host-to-device copy per call) gives exactly
    the outputs of the former new_tensor code, in eval and in training mode."""
    import components.generators.diffusion as diffusion

    def old_normalize(points, offset=None, extent=None):  # noqa: ANN001, ANN202
        return (
            2.0
            * (points + points.new_tensor(diffusion.NORM_OFFSET))
            / points.new_tensor(diffusion.NORM_RANGE)
            - 1.0
        )

    def old_denormalize(points, offset=None, extent=None):  # noqa: ANN001, ANN202
        return (points + 1.0) / 2.0 * points.new_tensor(diffusion.NORM_RANGE) - points.new_tensor(
            diffusion.NORM_OFFSET
        )

    torch.manual_seed(0)
    gen = diffusion.DiffusionGenerator(16, _pca().torch_decoder(), anchors_count=6, heads=2)
    scene, nav, ego = torch.randn(2, 5, 16), torch.randn(2, 16), torch.randn(2, 16)
    alpha = torch.full((2, 6), 0.5)
    noise = torch.randn(2, 6, 16)

    def outputs(training: bool) -> dict:
        gen.train(training)
        torch.manual_seed(1)  # timesteps and dropout
        with torch.no_grad():
            return gen(scene, nav, ego, alpha, noise)

    new = [outputs(False), outputs(True)]
    monkeypatch.setattr(diffusion, "normalize", old_normalize)
    monkeypatch.setattr(diffusion, "denormalize", old_denormalize)
    old = [outputs(False), outputs(True)]
    for a, b in zip(new, old, strict=True):
        for key in ("h", "p", "x", "best"):
            assert torch.equal(a[key], b[key]), key
    points = torch.randn(3, 8, 2) * 10
    for dtype in (torch.float32, torch.float64):
        p = points.to(dtype)
        assert torch.equal(diffusion.normalize(p, gen.norm_offset, gen.norm_range),
                           old_normalize(p))  # fmt: skip
        assert torch.equal(diffusion.denormalize(p, gen.norm_offset, gen.norm_range),
                           old_denormalize(p))  # fmt: skip


def test_proposals_are_generated_in_one_batched_pass() -> None:
    """All K proposals go through each decoder block once (no loop over proposals or scenes),
    and proposal k depends on its own noise and α only."""
    from drift.config import load_config

    spec_cfg = load_config("smoke")
    subjects = build_random(spec_cfg, ["drift", "diffusion"], torch.device("cpu"), 0)
    frames = inputs(spec_cfg, torch.device("cpu"), 0)
    for s in subjects:
        calls = {"n": 0}
        blocks = s.model.generator.blocks if s.generator == "drift" else [s.model.generator.decoder]

        def count(*args, calls=calls) -> None:  # noqa: ANN002
            calls["n"] += 1

        handles = [b.register_forward_hook(count) for b in blocks]
        with torch.inference_mode():
            scene = s.model.scene_tokens(frames["frames"])
            nav, ego = s.model.conditions(frames["command"], frames["ego"])
            out = s.model.generator(scene, nav, ego, s.alpha, s.noise)
        for h in handles:
            h.remove()
        # drift: each block once; diffusion: the decoder twice (two denoising steps), any K
        assert calls["n"] == (len(blocks) if s.generator == "drift" else 2), s.generator
        assert out["p"].shape == (1, 48, 8, 2)
        if s.generator == "drift":
            with torch.inference_mode():
                one = [s.model.generator(scene, nav, ego, s.alpha[:, k : k + 1],
                                         s.noise[:, k : k + 1])["p"] for k in (0, 17, 47)]  # fmt: skip
            assert torch.allclose(torch.cat(one, 1), out["p"][:, [0, 17, 47]], atol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_module_forward_has_no_host_sync_on_cuda() -> None:
    """torch.cuda.set_sync_debug_mode("error") raises on any device-to-host sync: the module
    forward of every generator (and the full model) must run without one."""
    from drift.config import load_config

    device = torch.device("cuda")
    cfg = load_config("smoke")
    subjects = build_random(cfg, list(GENERATORS), device, 0)
    batch = inputs(cfg, device, 0)
    with torch.inference_mode():
        for s in subjects:
            scene = s.model.scene_tokens(batch["frames"])
            fn = module_fn(s.model)
            fn(scene, batch["command"], batch["ego"], s.alpha, s.noise)  # warm (lazy init)
            torch.cuda.synchronize()
            torch.cuda.set_sync_debug_mode("error")
            try:
                fn(scene, batch["command"], batch["ego"], s.alpha, s.noise)
                s.model(batch, s.alpha, s.noise)
            finally:
                torch.cuda.set_sync_debug_mode("default")
