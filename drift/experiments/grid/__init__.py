"""Ablation grids (drift-ablate): ``grid`` reads an ``ablations/*.yaml`` definition into cells,
``ablate`` plans, trains (shared runs), predicts, scores and times the cells, one lock per cell."""
