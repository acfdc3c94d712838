"""PDM scorer (NAVSIM v1 PDMS, v2 EPDMS): numpy / scipy / shapely only, no torch.

- :mod:`.keys`: metric names, weights and column orders (the one table);
- :mod:`.aggregate`: EP normalisation and the v1 / v2 aggregation, called by both paths;
- :mod:`.reference`: the readable port of NAVSIM, one scene at a time;
- :mod:`.fast`: batched kernels over many scenes, bit-identical to the reference (tests);
- :mod:`.metric_cache`, :mod:`.evaluate`, :mod:`.curation`, :mod:`.golden`, :mod:`.bench`.
"""
