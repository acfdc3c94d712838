# Training-time: the drift field's three RBF temperatures (paper §III-C sums over "multiple
# temperatures" without naming them; default 0.02, 0.05, 0.2 from Drifting Models) and the
# stage-2 weights of the drift and road losses (paper §IV-B: 0.1 and 0.2). Every trial trains
# (runs are shared by config hash, so a repeated config trains once), predicts the val split and
# scores it. Objective: mean per-scene PDMS on val. No pruning (the cost is the training).
#
#   drift-sweep create --space sweeps/drift_temperature.yaml --profile cpu
#   drift-sweep run --study drift_temperature --trials 20
name: drift_temperature
description: drift-field temperatures and stage-2 drift / road loss weights
kind: training
metric: pdms
base: []              # training overrides of every trial (added after create's --set)
params:
  tau_small: {type: float, low: 0.005, high: 0.05, log: true}
  tau_mid: {type: float, low: 0.02, high: 0.2, log: true}
  tau_large: {type: float, low: 0.1, high: 1.0, log: true}
  drift_weight: {type: float, low: 0.03, high: 0.3, log: true}
  road_weight: {type: float, low: 0.05, high: 0.5, log: true}
overrides:
  - "losses.drift.temperatures=[${tau_small},${tau_mid},${tau_large}]"
  - "losses.stage2_weights.proposal=${drift_weight}"
  - "losses.stage2_weights.road=${road_weight}"
enqueue:
  - {tau_small: 0.02, tau_mid: 0.05, tau_large: 0.2, drift_weight: 0.1, road_weight: 0.2}
sampler:
  n_startup_trials: 8
