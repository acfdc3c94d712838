# paper Tables I (PDMS, v1) and II (EPDMS, v2): the main comparison on the embedded benchmark.
# Human (log replay) and PDM-Closed (privileged: sees the map, the route and the agents) are
# reference rows, not planners.
name: main_table
title: Main comparison
paper_table: I and II
kind: comparison
reference: drift
split: test
cells:
  - {name: human, label: Human (log replay), agent: human, privileged: true}
  - {name: pdm_closed, label: PDM-Closed, agent: pdm_closed, privileged: true}
  - {name: constant_velocity, label: Constant velocity, agent: constant_velocity}
  - {name: ego_mlp, label: Ego Status MLP, train: [model.planner=ego_mlp]}
  - {name: regression, label: "Regression (no generator)", train: [model.generator.name=none]}
  - {name: diffusion, label: "Truncated diffusion (DiffusionDrive-style)", train: [model.generator.name=diffusion]}
  - {name: drift, label: DRIFT}
