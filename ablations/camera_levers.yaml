# issue 16 item 4: what limits the camera row, measured on val (never test). Each cell changes
# one training lever of the cpu profile's DRIFT; rows get a paired interval of their difference
# to the profile's own setting. Frame resolution and the train split's size are not here: each
# needs another scene build (README "Perception ladder" says what they would cost). The last
# two rows put the privileged BEV encoder in place of the camera.
name: camera_levers
title: Camera levers on val
kind: ablation
reference: camera
split: val
cells:
  - {name: camera, label: "DRIFT, camera (cpu profile)"}
  - name: encoder_trainable
    label: encoder trains in stage 1 too
    train: [train.stage1_encoder=trainable]
  - name: frames4
    label: 4 history frames (profile 2)
    train: [model.encoder.args.cnn.frames=4]
  - name: epochs8
    label: 8 stage-2 epochs (profile 4)
    train: [train.stage2_epochs=8]
  - name: bev_aux
    label: + BEV-semantic auxiliary loss
    train: [losses.stage2_weights.bev_semantic=1.0]
  # the same planner on the privileged BEV encoder: is the limit seeing, or learning to plan?
  - name: bev
    label: privileged BEV encoder (profile budget)
    train: [model.encoder.name=bev]
  - name: bev_long
    label: privileged BEV, 12 stage-2 epochs, encoder trainable in stage 1
    train: [model.encoder.name=bev, train.stage2_epochs=12, train.stage1_encoder=trainable]
