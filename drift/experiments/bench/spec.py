"""``drift-bench latency``'s arguments, checked: one line per mistake (DriftError)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from drift.errors import DriftError
from drift.experiments.bench.protocol import COMPILE_MODES, PRECISIONS
from drift.experiments.bench.subjects import GENERATORS

DEFAULT_K = (1, 8, 16, 48, 96)
DEVICES = ("cpu", "cuda")


# ---- arguments --------------------------------------------------------------------------------
def parse_list(text: str, valid: Sequence[str], option: str) -> list[str]:
    """'a,b' → ['a', 'b'], each in ``valid``, or a one-line DriftError."""
    items = [item.strip() for item in str(text).split(",") if item.strip()]
    bad = [item for item in items if item not in valid]
    if not items or bad:
        raise DriftError(
            f"{option} {text!r}: expected a comma-separated list of {', '.join(valid)}"
        )
    return list(dict.fromkeys(items))


def parse_k(text: str) -> list[int]:
    """'1,8,48' → [1, 8, 48]: positive proposal counts, or a one-line DriftError."""
    try:
        values = [int(item) for item in str(text).split(",") if item.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise DriftError(
            f"--k {text!r}: expected positive integers separated by commas, e.g. 1,8,48"
        )
    return sorted(set(values))


def check_device(name: str) -> torch.device:
    """'cpu' or 'cuda' (which needs a CUDA device), or a one-line DriftError."""
    if name not in DEVICES:
        raise DriftError(f"--device {name!r}: expected one of {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        raise DriftError(
            "--device cuda: no CUDA device is available to torch "
            f"{torch.__version__} (torch.cuda.is_available() is False); use --device cpu"
        )
    return torch.device(name)


@dataclass
class LatencySpec:
    """What ``drift-bench latency`` measures (its arguments, checked)."""

    profile: str = "smoke"
    device: str = "cpu"
    ks: list[int] = field(default_factory=lambda: list(DEFAULT_K))
    runs: list[str] = field(default_factory=list)
    threads: int = 1
    quick: bool = False
    compile_modes: list[str] | None = None  # None: eager + default (+ reduce-overhead on CUDA)
    precisions: list[str] = field(default_factory=lambda: ["fp32", "bf16"])
    generators: list[str] = field(default_factory=lambda: list(GENERATORS))
    seed: int = 0
    overrides: list[str] = field(default_factory=list)
    budget_s: float | None = None  # no new measurement starts after this many seconds
    flops: bool = False  # also count the FLOPs of one module and one full call (untimed)

    def check(self) -> None:
        check_device(self.device)
        if self.threads < 1:
            raise DriftError(f"--threads {self.threads}: need at least 1")
        if self.compile_modes is None:
            self.compile_modes = ["eager", "default"]
            if self.device == "cuda":
                self.compile_modes.append("reduce-overhead")
        bad = [m for m in self.compile_modes if m not in COMPILE_MODES]
        if bad or not self.compile_modes:
            raise DriftError(f"--compile {','.join(self.compile_modes)}: valid modes are "
                             f"{', '.join(COMPILE_MODES)}")  # fmt: skip
        if "reduce-overhead" in self.compile_modes and self.device != "cuda":
            raise DriftError("--compile reduce-overhead (CUDA graphs) needs --device cuda")
        if "eager" not in self.compile_modes:
            self.compile_modes.insert(0, "eager")  # the reference column
        if "fp32" not in self.precisions:
            self.precisions.insert(0, "fp32")  # the reference precision
        bad = [p for p in self.precisions if p not in PRECISIONS]
        if bad:
            raise DriftError(f"--precision {','.join(bad)}: valid are {', '.join(PRECISIONS)}")
        if self.budget_s is not None and self.budget_s <= 0:
            raise DriftError(f"--budget-s {self.budget_s}: must be positive")
