# Inference-time α mixes on one trained full model (paper §III-D: 32 at α = 0.5 + 16 at 0.9).
# The Aggregation Head pools each proposal with the trained group nearest its α.
name: alpha_mix
title: PDMS against the α mix of the 48 proposals
kind: sweep
reference: paper_mix
split: test
proposals: true      # the same proposal diagnostics columns per cell (drift/scoring/proposals.py)
x_label: α mix (α:count)
cells:
  - {name: a05_48, label: "0.5:48", x: "0.5:48", inference: ["model.inference.alphas=[0.5]", "model.inference.counts=[48]"]}
  - {name: a09_48, label: "0.9:48", x: "0.9:48", inference: ["model.inference.alphas=[0.9]", "model.inference.counts=[48]"]}
  - {name: paper_mix, label: "0.5:32 + 0.9:16 (paper)", x: "0.5:32+0.9:16"}
  - {name: a05_16_09_32, label: "0.5:16 + 0.9:32", x: "0.5:16+0.9:32", inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[16,32]"]}
  - {name: three_groups, label: "0.2:16 + 0.5:16 + 0.9:16", x: "0.2:16+0.5:16+0.9:16", inference: ["model.inference.alphas=[0.2,0.5,0.9]", "model.inference.counts=[16,16,16]"]}
  - {name: a1_48, label: "1.0:48", x: "1.0:48", inference: ["model.inference.alphas=[1.0]", "model.inference.counts=[48]"]}
