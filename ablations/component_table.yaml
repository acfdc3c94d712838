# paper Table IV: component ablation (paper §IV-D). Every variant is scored on the same test
# scenes; rows get a paired bootstrap interval of their PDMS difference to Full DRIFT.
name: component_table
title: Component ablation
paper_table: IV
kind: ablation
reference: full
split: test
cells:
  - name: full
    label: Full DRIFT
  - name: mean48
    label: Mean of 48 proposals      # the full model's checkpoint, no Aggregation Head, no retraining
    from: full
    inference: [model.aggregator.name=mean]
  - name: no_road
    label: w/o Road
    train: [losses.road.enabled=false]
  - name: no_decoder
    label: w/o Decoder               # learned query tokens in place of proposals, no drift loss
    train: [model.generator.name=none]
  - name: no_decoder_road
    label: w/o Decoder and Road
    train: [model.generator.name=none, losses.road.enabled=false]
