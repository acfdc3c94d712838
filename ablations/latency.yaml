# Latency per generator: the proposal + aggregation module alone and the full model, batch 1
# (ecosystem.md §4 protocol: eval, inference_mode, warm-up excluded, median and p90).
name: latency
title: Latency
kind: latency
split: test
cells:
  - {name: drift, label: "DRIFT (48 proposals, 1 pass)", latency: true}
  - {name: diffusion, label: Truncated diffusion (2 steps), latency: true, train: [model.generator.name=diffusion]}
  - {name: none, label: Regression (no generator), latency: true, train: [model.generator.name=none]}
