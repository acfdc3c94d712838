"""One ``drift-bench latency`` run's rows: the eager references, eager columns per precision, the
K sweep and the torch.compile columns, each row timed by the protocol (protocol.measure) and
saved as soon as it is measured, so a killed run leaves what it measured."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from drift.experiments.bench.protocol import (
    PARTS,
    Budget,
    clone_outputs,
    compiled,
    max_distance,
    measure,
    one_line,
    sync,
    with_precision,
)
from drift.experiments.bench.spec import LatencySpec
from drift.experiments.bench.subjects import (
    Subject,
    inputs,
    module_fn,
    sweep_generator,
)


class LatencyRun:
    """One benchmark run's state: the inputs, eager references, and the report rows as they
    are timed (saved after every row, so a killed run leaves what it measured)."""

    def __init__(self, spec: LatencySpec, device: torch.device, out: str | Path | None,
                 log: Callable[[str], None], subjects: list[Subject], budget: Budget,
                 calls: int, warmup: int) -> None:  # fmt: skip
        self.spec, self.device, self.out, self.log = spec, device, out, log
        self.subjects, self.budget, self.calls, self.warmup = subjects, budget, calls, warmup
        self.batch = inputs(subjects[0].cfg, device, spec.seed)
        self.scene = subjects[0].model.scene_tokens(self.batch[subjects[0].model.encoder.reads])
        self.report: dict[str, Any] = {}
        self.scene_eager: dict[int, Callable] = {}  # id(encoder) → scene-token callable
        for s in subjects:
            self.scene_eager.setdefault(id(s.model.encoder), s.model.scene_tokens)
        self.references: dict[tuple[str, str], tuple] = {}

    def save(self) -> None:
        from drift.data.atomic import atomic_write_json

        if self.out is not None:
            atomic_write_json(self.out, self.report)

    def args_for(self, s: Subject, part: str) -> tuple:
        batch = self.batch
        sensor = batch[s.model.encoder.reads]  # frames, or the bev raster
        first = sensor if part == "full" else self.scene
        if part == "module" and s.model.encoder is not self.subjects[0].model.encoder:
            first = s.model.scene_tokens(sensor)
        return (first, batch["command"], batch["ego"], s.alpha, s.noise)

    @staticmethod
    def part_fn(s: Subject, part: str, module: Callable, scene_fn: Callable | None) -> Callable:
        if part == "module":
            return module

        def full(frames, command, ego, alpha, noise):  # noqa: ANN001, ANN202
            return module(scene_fn(frames), command, ego, alpha, noise)

        return full

    def references_and_check(self) -> None:
        """Per subject: the module and full callables (eager fp32) on the fixed noise, kept as
        references; and a check that the composition is the planner's forward."""
        for s in self.subjects:
            for part in PARTS:
                fn = self.part_fn(
                    s, part, module_fn(s.model), self.scene_eager[id(s.model.encoder)]
                )
                self.references[(s.name, part)] = clone_outputs(fn(*self.args_for(s, part)))
        s0 = self.subjects[0]
        forward = s0.model(self.batch, s0.alpha, s0.noise)
        composed = self.references[(s0.name, "full")][0]
        self.report["full_matches_forward_m"] = max_distance(forward["trajectory"], composed)

    def count_flops(self) -> None:
        """``--flops``: FLOPs of one call of each subject's module and full callables (eager,
        fp32, batch 1, on the fixed noise; drift/experiments/bench/flops.py), untimed, in
        ``report["flops"]``; the encoder's share is full − module."""
        from drift.experiments.bench.flops import INFERENCE_NOTE, forward_flops

        counts = {}
        for s in self.subjects:
            scene_fn = self.scene_eager[id(s.model.encoder)]
            counts[s.name] = {
                part: forward_flops(self.part_fn(s, part, module_fn(s.model), scene_fn),
                                    *self.args_for(s, part))
                for part in PARTS
            }  # fmt: skip
            counts[s.name]["proposals"] = s.k
        self.report["flops"] = {"counter": INFERENCE_NOTE, "batch_size": 1, "by_generator": counts}
        self.save()

    def record(self, row: dict[str, Any], into: str = "results") -> None:
        self.report[into].append(row)
        self.save()
        log = self.log
        if row["status"] == "ok":
            extra = ""
            if row.get("plan_max_diff_m") is not None and (row["compile"], row["precision"]) != (
                "eager",
                "fp32",
            ):
                extra = f"  Δplan {row['plan_max_diff_m']:.2e} m"
            log(f"  {row['generator']:>10} {row['part']:>6} K={row['proposals']:<3} "
                f"{row['compile']:>15} {row['precision']:>4}: median {row['median_ms']:8.3f} ms"
                f"  p90 {row['p90_ms']:8.3f}  IQR {row['iqr_ms']:.3f}{extra}")  # fmt: skip
        else:
            log(f"  {row['generator']:>10} {row['part']:>6} {row['compile']:>15} "
                f"{row['precision']:>4}: {row['status']}: {row.get('reason')}")  # fmt: skip

    def time_row(self, s: Subject, part: str, mode: str, precision: str, fn: Callable,
                 args: tuple, reference: tuple | None, k: int, weights: str,
                 first_calls: list | None = None, into: str = "results") -> None:  # fmt: skip
        spec, device = self.spec, self.device
        row: dict[str, Any] = {"generator": s.name, "part": part, "compile": mode,
                               "precision": precision, "proposals": k, "weights": weights}  # fmt: skip
        if self.budget.spent():
            row.update(status="skipped", reason=f"time budget of {spec.budget_s:g} s spent")
            self.record(row, into)
            return
        step = fn
        if mode == "reduce-overhead":

            def step(*a):  # noqa: ANN002, ANN202 (a new CUDA-graph generation per call)
                torch.compiler.cudagraph_mark_step_begin()
                return fn(*a)

        try:
            if first_calls is not None:  # the compile: first (and second) call, not averaged in
                for index in range(2):
                    t0 = time.perf_counter()
                    step(*args)
                    sync(device)
                    row["first_call_s" if index == 0 else "second_call_s"] = round(
                        time.perf_counter() - t0, 4
                    )
            output = clone_outputs(step(*args))
            stats, measurement = measure(
                lambda: step(*args), spec.threads, self.calls, self.warmup,
                label=f"{part} latency, batch 1", sub_label=f"{s.name} K={k}",
                description=f"{mode}/{precision}",
            )  # fmt: skip
        except Exception as exc:  # a compile or a run that fails is a result, not a crash
            row.update(status="failed", reason=one_line(exc))
            self.record(row, into)
            return
        row.update(status="ok", **stats)
        if reference is not None:
            row["plan_max_diff_m"] = max_distance(output[0], reference[0])
            row["proposals_max_diff_m"] = max_distance(output[1], reference[1])
            row["finite"] = bool(torch.isfinite(output[0]).all())
        self.record(row, into)

    def eager_columns(self) -> None:
        """1. eager, every precision."""
        for precision in self.spec.precisions:
            for s in self.subjects:
                module = with_precision(module_fn(s.model), self.device, precision)
                scene_fn = with_precision(
                    self.scene_eager[id(s.model.encoder)], self.device, precision
                )
                for part in PARTS:
                    fn = self.part_fn(s, part, module, scene_fn)
                    self.time_row(s, part, "eager", precision, fn, self.args_for(s, part),
                                  self.references[(s.name, part)], s.k, s.weights)  # fmt: skip

    def k_sweep(self) -> None:
        """2. the K sweep: module, eager, fp32."""
        batch = self.batch
        for s in self.subjects:
            if not getattr(s.model.generator, "decodes_proposals", False):  # K sizes only queries
                continue
            for k in self.spec.ks:
                generator, alpha, noise, weights = sweep_generator(
                    s, k, self.device, self.spec.seed
                )
                fn = module_fn(s.model, generator)
                args = (self.args_for(s, "module")[0], batch["command"], batch["ego"], alpha, noise)
                self.time_row(s, "module", "eager", "fp32", fn, args, None, k, weights,
                              into="k_sweep")  # fmt: skip

    def compile_columns(self) -> None:
        """3. torch.compile columns: the module first (the headline), then the full model.
        `default` full = the compiled encoder (once per mode and precision, shared by the
        planners that share it) + the compiled module; `reduce-overhead` full = one compiled
        graph per planner (two CUDA-graph callables in sequence trip cudagraph trees' generation
        heuristics, pytorch/pytorch#160281, #122192)."""
        compiled_modules: dict[tuple, Callable] = {}
        order = [("module", m) for m in ("reduce-overhead", "default")] + [
            ("full", m) for m in ("default", "reduce-overhead")
        ]
        for part, mode in order:
            if mode not in self.spec.compile_modes:
                continue
            for precision in self.spec.precisions:
                encoders: dict[int, Callable] = {}
                for s in self.subjects:
                    fn, target = self._compiled_fn(s, part, mode, precision, compiled_modules,
                                                   encoders)  # fmt: skip
                    self._time_compiled(s, part, mode, precision, fn, target)

    def _compiled_fn(self, s: Subject, part: str, mode: str, precision: str,
                     compiled_modules: dict[tuple, Callable],
                     encoders: dict[int, Callable]) -> tuple[Callable, str]:  # fmt: skip
        device = self.device
        key = (s.name, mode, precision)
        if part == "full" and mode == "reduce-overhead":
            eager = self.part_fn(
                s, "full", module_fn(s.model), self.scene_eager[id(s.model.encoder)]
            )
            return compiled(with_precision(eager, device, precision), mode), (
                f"encoder+module (one graph):{s.name}"
            )
        if key not in compiled_modules:
            compiled_modules[key] = compiled(
                with_precision(module_fn(s.model), device, precision), mode
            )
        scene_fn = None
        target = f"module:{s.name}"
        if part == "full":
            enc = id(s.model.encoder)
            if enc not in encoders:
                encoders[enc] = compiled(
                    with_precision(self.scene_eager[enc], device, precision), mode
                )
            scene_fn = encoders[enc]
            target = f"encoder + module:{s.name}"
        return self.part_fn(s, part, compiled_modules[key], scene_fn), target

    def _time_compiled(self, s: Subject, part: str, mode: str, precision: str, fn: Callable,
                       target: str) -> None:  # fmt: skip
        report = self.report
        before = len(report["results"])
        self.time_row(s, part, mode, precision, fn, self.args_for(s, part),
                      self.references[(s.name, part)], s.k, s.weights, first_calls=[])  # fmt: skip
        row = report["results"][before]
        entry = {"target": target, "mode": mode, "precision": precision}
        if row["status"] == "ok":
            entry["first_call_s"] = row.get("first_call_s")
            entry["second_call_s"] = row.get("second_call_s")
        else:
            entry[row["status"]] = row.get("reason")
        report["compile"].append(entry)
