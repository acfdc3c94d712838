# paper Table IV (component_table.yaml) on the cpu model with a 2,000-scene train split: the
# 3-seed table that fits a session (about 35 min on 2 cores with the test split built; README).
# Run with the train split given and labelled (the grid itself cannot set the data):
#   drift-data build --source synth --split train --scenes 2000 --seed 0 --out data/synth/train-2k --workers 2
#   drift-ablate --grid ablations/component_table_train2k.yaml --seeds 0,1,2 \
#     --train-scenes data/synth/train-2k --test-scenes data/synth/test \
#     --set 'data.splits=[{split: train, scenes: 2000, seed: 0}, {split: val, scenes: 1000, seed: 0}, {split: test, scenes: 2000, seed: 0}]'
name: component_table_train2k
title: Component ablation (cpu model, 2,000 train scenes)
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
