# The inference-time α mix: two proposal groups, α_1 (low) and α_2 (high), 48 proposals in all
# (paper §III-D, §IV-B: 32 at α = 0.5 and 16 at α = 0.9). Trains nothing beyond the base model:
# every trial predicts the val split with the same weights and its own
# model.inference.{alphas,counts}. Objective: mean per-scene PDMS on val (WilcoxonPruner).
#
#   drift-sweep create --space sweeps/alpha_mix.yaml --profile cpu
#   drift-sweep run --study alpha_mix --trials 40      # any number of these, on one study
name: alpha_mix
description: inference-time alpha mix and group sizes of the 48 proposals
kind: inference
metric: pdms
base: []              # training overrides of the base model (added after create's --set)
params:
  alpha_low: {type: float, low: 0.3, high: 0.7}
  alpha_high: {type: float, low: 0.7, high: 1.0}
  count_low: {type: categorical, choices: [8, 16, 24, 32, 40]}
derived:
  count_high: "48 - count_low"   # the second group fills the 48 proposals
overrides:
  - "model.inference.alphas=[${alpha_low},${alpha_high}]"
  - "model.inference.counts=[${count_low},${count_high}]"
enqueue:
  - {alpha_low: 0.5, alpha_high: 0.9, count_low: 32}   # the paper's setting, trial 0
pruning:
  p_threshold: 0.1      # WilcoxonPruner: prune when significantly below the best trial
  n_startup_steps: 50   # scenes scored before the first test
  chunk: 100            # scenes scored between two pruning checks
sampler:
  n_startup_trials: 10  # TPE: random trials before the model kicks in
