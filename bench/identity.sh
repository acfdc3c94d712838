#!/usr/bin/env bash
# Byte-identity check between two commits (issues 14 and 15: "no number may change").
#
#   bash bench/identity.sh BASE_REF [NEW_REF]      # NEW_REF defaults to HEAD
#
# For each ref, in a detached git worktree run with this checkout's venv (PYTHONPATH = the
# worktree), it builds a small synth train split and a small curated test split (SUMO, with
# PDM-Closed and curation), trains a cpu-profile planner for a few steps, predicts with it and
# with two registered agents, scores everything (PDMS + EPDMS), and writes one line per output:
# the scene caches' content hashes and the sha256 of model.pt, the predictions and the score
# CSVs, plus summary.json without its (path-bearing) "predictions" field. It then diffs the
# two listings: exit 0 when identical, 1 when anything differs (the differing lines printed).
#
# Environment: OUT (default: a temp dir, kept), TRAIN_SCENES (100), TEST_SCENES (40),
# WORKERS (2). About 10 minutes per ref on 2 cores (the curated test build is most of it).
set -euo pipefail
base_ref="${1:?usage: bash bench/identity.sh BASE_REF [NEW_REF]}"
new_ref="${2:-HEAD}"
root="$(git rev-parse --show-toplevel)"
python="${PYTHON:-$root/.venv/bin/python}"
out="${OUT:-$(mktemp -d -t drift-identity.XXXXXX)}"
train_scenes="${TRAIN_SCENES:-100}"
test_scenes="${TEST_SCENES:-40}"
workers="${WORKERS:-2}"

listing() {  # listing REF LABEL: outputs of one ref under $out/LABEL, listing to $out/LABEL.txt
  local ref="$1" label="$2" tree="$out/$2/tree" work="$out/$2"
  mkdir -p "$work"
  git -C "$root" worktree prune  # a tree left by an interrupted run
  git -C "$root" worktree add --quiet --detach "$tree" "$ref"
  local run=(env PYTHONPATH="$tree" DRIFT_DERIVED_CACHE="$work/derived" "$python" -m)
  (
    cd "$work"
    "${run[@]}" drift.cli.data build --source synth --split train --scenes "$train_scenes" \
      --seed 0 --out data/train --workers "$workers" --no-progress
    "${run[@]}" drift.cli.data build --source synth --split test --scenes "$test_scenes" \
      --seed 0 --out data/test --workers "$workers" --no-progress
    "${run[@]}" drift.cli.train --profile cpu --scenes data/train --out runs/cpu --no-progress \
      --set train.stage1_epochs=1 --set train.stage2_epochs=1 \
      --set train.limit_train_batches=2 --set train.batch_size=16
    "${run[@]}" drift.cli.predict --checkpoint runs/cpu --seed 0 --scenes data/test \
      --out pred/drift.npz --no-progress
    for agent in constant_velocity pdm_closed; do
      "${run[@]}" drift.cli.predict --agent "$agent" --scenes data/test \
        --out "pred/$agent.npz" --no-progress
    done
    for name in drift constant_velocity pdm_closed; do
      "${run[@]}" drift.cli.eval --scenes data/test --predictions "pred/$name.npz" \
        --out "eval/$name" --no-progress
    done
  ) >"$work/log.txt" 2>&1 || { tail -n 30 "$work/log.txt" >&2; exit 2; }
  (
    cd "$work"
    for split in train test; do
      "$python" -c 'import json,sys; print(sys.argv[1], json.load(open(sys.argv[2]))["content_hash"])' \
        "data/$split" "data/$split/manifest.json"
    done
    sha256sum runs/cpu/checkpoints/model.pt pred/*.npz eval/*/scores_*.csv
    for summary in eval/*/summary.json; do
      "$python" -c 'import json,sys; d=json.load(open(sys.argv[1])); d.pop("predictions",None); print(sys.argv[1], json.dumps(d, sort_keys=True))' "$summary" | sha256sum | sed "s|-|$summary|"
    done
  ) >"$out/$label.txt"
  git -C "$root" worktree remove --force "$tree"
}

listing "$base_ref" base
listing "$new_ref" new
echo "base $(git -C "$root" rev-parse --short "$base_ref"), new $(git -C "$root" rev-parse --short "$new_ref"); outputs in $out"
if diff "$out/base.txt" "$out/new.txt"; then
  echo "identical: $(wc -l <"$out/new.txt") outputs"
else
  echo "DIFFERENT (lines above: < base, > new)"
  exit 1
fi
