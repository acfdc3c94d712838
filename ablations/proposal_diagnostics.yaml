# issue 16 item 1: what the proposals and the aggregator really do (paper §V: "measure proposal
# diversity and aggregation behavior more directly"). Every proposal of every scene is scored
# (PDMS and EPDMS, the fast scorer), so each row shows the ceiling of any selector (oracle
# best-of-K), the mean / median / a random proposal, the final plan and the gap between them,
# the proposals' diversity per α group, min-ADE / min-FDE and prior coverage, and where the
# final plan lies relative to the proposals (drift/scoring/proposals.py).
name: proposal_diagnostics
title: Proposal diagnostics
kind: comparison
reference: drift
split: test
proposals: true
cells:
  - {name: drift, label: DRIFT}
  - name: drift_mean
    label: DRIFT, mean of the proposals   # same checkpoint, no Aggregation Head (paper Table IV)
    from: drift
    inference: [model.aggregator.name=mean]
  - {name: diffusion, label: "Truncated diffusion (DiffusionDrive-style)", train: [model.generator.name=diffusion]}
  - name: diffusion_mean
    label: Truncated diffusion, mean of the proposals
    from: diffusion
    inference: [model.aggregator.name=mean]
