# Closed loop (closed_loop.yaml) on the cpu model, trained on a 2,000-scene train split and
# driven on the first 30 scenes of a 200-scene curated test split: the cpu-profile reading that
# fits a session (the full cpu protocol, 10k train and 2,000 test scenes, is about 1.5 h of
# scene builds on 2 cores before any training). Run with the splits given and labelled (the grid
# itself cannot set the data):
#   drift-data build --source synth --split train --scenes 2000 --seed 0 --out data/synth/train-2k --workers 2
#   drift-data build --source synth --split test --scenes 200 --seed 0 --out data/synth/test-200 --workers 2
#   drift-ablate --grid ablations/closed_loop_train2k.yaml \
#     --train-scenes data/synth/train-2k --test-scenes data/synth/test-200 \
#     --set 'data.splits=[{split: train, scenes: 2000, seed: 0}, {split: val, scenes: 1000, seed: 0}, {split: test, scenes: 200, seed: 0}]'
name: closed_loop_train2k
title: Open loop against closed loop (cpu model, 2,000 train scenes)
kind: comparison
reference: drift
split: test
# 420 episodes on the split's first 30 scenes (all Berlin, DRT: the cache's order follows its
# shards), as reports/closed_loop_train2k.* was made; closed_loop.yaml spreads them instead
closed_loop: {modes: [reactive, log-replay], seconds: 15, scenes: 30, select: first}
cells:
  - {name: human, label: Human (logged path), agent: human, privileged: true}
  - {name: pdm_closed, label: PDM-Closed, agent: pdm_closed, privileged: true}
  - {name: constant_velocity, label: Constant velocity, agent: constant_velocity}
  - {name: ego_mlp, label: Ego Status MLP, train: [model.planner=ego_mlp]}
  - {name: regression, label: "Regression (no generator)", train: [model.generator.name=none]}
  - {name: diffusion, label: "Truncated diffusion (DiffusionDrive-style)", train: [model.generator.name=diffusion]}
  - {name: drift, label: DRIFT}
