# paper Table IV (component_table.yaml) with the privileged BEV encoder in every row
# (components/encoders/bev.py): does the paper's ordering (mean of 48 << Full; w/o Decoder,
# w/o Road, both) hold when perception is solved? (issue 16 item 3). Full DRIFT here is the
# perception ladder's "DRIFT, privileged BEV encoder" (same config: one training).
name: component_table_bev
title: Component ablation, privileged BEV encoder
paper_table: IV
kind: ablation
reference: full
split: test
cells:
  - name: full
    label: Full DRIFT (BEV)
    train: [model.encoder.name=bev]
  - name: mean48
    label: Mean of 48 proposals
    from: full
    inference: [model.aggregator.name=mean]
  - name: no_road
    label: w/o Road
    train: [model.encoder.name=bev, losses.road.enabled=false]
  - name: no_decoder
    label: w/o Decoder
    train: [model.encoder.name=bev, model.generator.name=none]
  - name: no_decoder_road
    label: w/o Decoder and Road
    train: [model.encoder.name=bev, model.generator.name=none, losses.road.enabled=false]
