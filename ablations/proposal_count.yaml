# Proposal count K at inference on one trained full model, at the paper's 2:1 mix of
# α = 0.5 and α = 0.9 (K = 1 keeps one α = 0.5 proposal). paper §III-D uses K = 48.
name: proposal_count
title: PDMS against the proposal count K
kind: sweep
reference: k48
split: test
proposals: true      # the same proposal diagnostics columns per cell (drift/scoring/proposals.py)
x_label: proposals K
cells:
  - {name: k1, label: "1", x: 1, inference: ["model.inference.alphas=[0.5]", "model.inference.counts=[1]"]}
  - {name: k2, label: "2", x: 2, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[1,1]"]}
  - {name: k3, label: "3", x: 3, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[2,1]"]}
  - {name: k6, label: "6", x: 6, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[4,2]"]}
  - {name: k12, label: "12", x: 12, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[8,4]"]}
  - {name: k24, label: "24", x: 24, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[16,8]"]}
  - {name: k48, label: "48", x: 48, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[32,16]"]}
  - {name: k96, label: "96", x: 96, inference: ["model.inference.alphas=[0.5,0.9]", "model.inference.counts=[64,32]"]}
