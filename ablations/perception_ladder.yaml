# issue 16 item 3: how much the embedded benchmark rewards perception. From no perception
# (constant velocity, the ego-status MLP) through the camera encoder of the cpu profile to a
# privileged BEV encoder that sees the map, route and agent boxes of the history frames as a
# perfect perception stack would (components/encoders/bev.py), and the privileged references.
# Rows get a paired interval of their difference to DRIFT on the camera.
name: perception_ladder
title: Perception ladder
kind: comparison
reference: drift
split: test
cells:
  - {name: human, label: Human (log replay), agent: human, privileged: true}
  - {name: pdm_closed, label: PDM-Closed, agent: pdm_closed, privileged: true}
  - {name: constant_velocity, label: Constant velocity, agent: constant_velocity}
  - {name: ego_mlp, label: Ego Status MLP (no perception), train: [model.planner=ego_mlp]}
  - {name: drift, label: "DRIFT, camera (cnn encoder)"}
  - {name: drift_bev, label: "DRIFT, privileged BEV encoder", train: [model.encoder.name=bev], privileged: true}
