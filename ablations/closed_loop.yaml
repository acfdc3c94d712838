# Closed loop (issue 18): every planner of the main comparison driven in SUMO for 15 s on the
# test scenes, the others reacting (reactive) or replaying the original simulation (log-replay),
# beside its open-loop PDMS on the same scenes; the report adds the rank correlation between
# the two (drift/experiments/report/closed_loop.py). Human drives its logged path, PDM-Closed
# replans live (both privileged).
name: closed_loop
title: Open loop against closed loop
kind: comparison
reference: drift
split: test
# 420 episodes on 30 test scenes spread over the split (every len/30-th: each network keeps its
# share; the cache's first 30 would all be one network); smoke: 24 min on 2 cores, build included
# (measured with select: first, as reports/closed_loop-smoke.* was made)
closed_loop: {modes: [reactive, log-replay], seconds: 15, scenes: 30, select: spread}
cells:
  - {name: human, label: Human (logged path), agent: human, privileged: true}
  - {name: pdm_closed, label: PDM-Closed, agent: pdm_closed, privileged: true}
  - {name: constant_velocity, label: Constant velocity, agent: constant_velocity}
  - {name: ego_mlp, label: Ego Status MLP, train: [model.planner=ego_mlp]}
  - {name: regression, label: "Regression (no generator)", train: [model.generator.name=none]}
  - {name: diffusion, label: "Truncated diffusion (DiffusionDrive-style)", train: [model.generator.name=diffusion]}
  - {name: drift, label: DRIFT}
