#!/usr/bin/env bash
# The GPU benchmark of DRIFT (bench/README.md): on a machine with one CUDA GPU and the project
# installed (pip install -e ".[dev]" done beforehand; nothing is downloaded), it measures
#   1. drift-bench latency: the paper-size planner at batch 1 under drift-latency-v2: module and
#      full model, generators drift / diffusion / none, eager + torch.compile (default and
#      reduce-overhead = CUDA graphs), fp32 + bf16, the K sweep;
#   2. drift-bench train-throughput: stage-2 optimizer steps per second at the paper's batch
#      size, fp32 and bf16 autocast;
# and renders them with drift-report. Everything goes under $OUT (default ./bench-out). Each
# step has a timeout and the whole script stays under TOTAL_S (default 470 s, < 8 minutes);
# the latency JSON is rewritten after every measurement, so a step cut short keeps its rows.
#
# Environment (defaults: the GPU run): OUT, DEVICE=cuda, PROFILE=paper, COMPILE, PRECISION,
# K, GENERATORS, QUICK (non-empty: --quick), STEPS, THROUGHPUT_PRECISIONS, TOTAL_S, DRY_RUN (non-empty: print the
# commands only). The CPU fallback that the tests run:
#   DEVICE=cpu PROFILE=smoke QUICK=1 COMPILE=eager bash bench/gpu.sh
set -uo pipefail

OUT="${OUT:-./bench-out}"
DEVICE="${DEVICE:-cuda}"
PROFILE="${PROFILE:-paper}"
COMPILE="${COMPILE:-eager,default,reduce-overhead}"
PRECISION="${PRECISION:-fp32,bf16}"
K="${K:-1,8,16,48,96}"
GENERATORS="${GENERATORS:-drift,diffusion,none}"
QUICK="${QUICK:-}"
STEPS="${STEPS:-30}"
TOTAL_S="${TOTAL_S:-470}"
DRY_RUN="${DRY_RUN:-}"               # non-empty: print the commands, run nothing
LATENCY_S="${LATENCY_S:-270}"        # step timeout; no new measurement starts after BUDGET_S
BUDGET_S="${BUDGET_S:-225}"
THROUGHPUT_S="${THROUGHPUT_S:-75}"  # per precision
THROUGHPUT_PRECISIONS="${THROUGHPUT_PRECISIONS:-fp32 bf16}"

mkdir -p "$OUT" || exit 2
START=$SECONDS
QUICK_ARGS=()
if [ -n "$QUICK" ]; then QUICK_ARGS=(--quick); fi
FAILED=()

# step NAME SECONDS COMMAND...: run with a timeout capped by the time left; log to $OUT/NAME.log
step() {
    local name="$1" limit="$2"
    shift 2
    local left=$((TOTAL_S - (SECONDS - START) - 5))
    if [ "$left" -lt "$limit" ]; then limit="$left"; fi
    if [ "$limit" -le 0 ]; then
        echo "== $name: skipped (no time left of TOTAL_S=$TOTAL_S s)"
        FAILED+=("$name (no time)")
        return 0
    fi
    if [ -n "$DRY_RUN" ]; then
        printf 'DRY-RUN'; printf ' %q' "$@"; printf '\n'
        return 0
    fi
    echo "== $name (timeout ${limit}s): $*"
    timeout -k 5 "$limit" "$@" 2>&1 | tee "$OUT/$name.log"
    local rc=${PIPESTATUS[0]}
    if [ "$rc" -ne 0 ]; then
        echo "== $name: exit $rc$([ "$rc" -eq 124 ] && echo ' (timed out)')"
        FAILED+=("$name (exit $rc)")
    fi
    return 0
}

if [ "$DEVICE" = "cuda" ]; then
    if command -v nvidia-smi > /dev/null; then
        step nvidia-smi 10 nvidia-smi
    fi
fi
step environment 20 python -c "import torch, platform; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available(), 'python', platform.python_version()); print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no CUDA device')"
if [ -z "$DRY_RUN" ] && [ "$DEVICE" = "cuda" ] && ! python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "error: DEVICE=cuda but torch sees no CUDA device; for the CPU path: DEVICE=cpu PROFILE=smoke QUICK=1 COMPILE=eager bash bench/gpu.sh" >&2
    exit 2
fi

LATENCY_JSON="$OUT/latency-$PROFILE-$DEVICE.json"
step latency "$LATENCY_S" drift-bench latency --profile "$PROFILE" --device "$DEVICE" --k "$K" --compile "$COMPILE" --precision "$PRECISION" --generators "$GENERATORS" --threads 1 --budget-s "$BUDGET_S" --out "$LATENCY_JSON" "${QUICK_ARGS[@]}"

export PYTORCH_CUDA_ALLOC_CONF="${PYTORCH_CUDA_ALLOC_CONF:-expandable_segments:True}"
THROUGHPUT_JSONS=()
for precision in $THROUGHPUT_PRECISIONS; do
    json="$OUT/train-throughput-$PROFILE-$DEVICE-$precision.json"
    step "train-throughput-$precision" "$THROUGHPUT_S" drift-bench train-throughput --profile "$PROFILE" --device "$DEVICE" --steps "$STEPS" --precision "$precision" --out "$json" "${QUICK_ARGS[@]}"
    if [ -f "$json" ] || [ -n "$DRY_RUN" ]; then THROUGHPUT_JSONS+=("$json"); fi
done

REPORTS=()
if [ -f "$LATENCY_JSON" ] || [ -n "$DRY_RUN" ]; then REPORTS+=("$LATENCY_JSON"); fi
REPORTS+=("${THROUGHPUT_JSONS[@]}")
if [ "${#REPORTS[@]}" -gt 0 ]; then
    step report 20 drift-report --bench "${REPORTS[@]}" --out "$OUT/reports"
fi

echo "== done in $((SECONDS - START)) s; everything is under $OUT:"
ls -l "$OUT" "$OUT/reports" 2> /dev/null
if [ "${#FAILED[@]}" -gt 0 ]; then
    echo "== steps that did not finish: ${FAILED[*]}"
    exit 1
fi
echo "== next: copy $LATENCY_JSON (and the train-throughput JSONs) into reports/ named after the GPU and run drift-report --bench (bench/README.md)"
