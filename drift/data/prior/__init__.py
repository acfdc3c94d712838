"""The unconditional prior (paper §III-C, §IV-A, Fig. 2): per scene, 32 diverse expert
trajectories of *other* scenes that stay inside *this* scene's drivable area.

The drift loss uses them as the positive set of the unconditional field V_unc (paper §III-C).
Computed once per scene cache and stored in the derived-data cache (never in the scene cache,
which may be read-only or shared: drift/data/derived.py) as ``drift.data.prior.file.prior_path``, that is
``<derived cache>/<content hash>/prior.npz``::

    tokens         (N,) str          the scenes, in cache order
    trajectories   (N, 32, 8, 2)     float32 local (x, y) at 0.5 … 4.0 s, ego rear-axle frame
    count          (N,) int16        distinct selected trajectories; < 32 means padded by repetition
    mask           (N, 32) bool      True for the first ``count`` slots (the distinct ones)
    source_index   (N, 32) int32     row of each trajectory in ``pool_tokens`` (−1 when count 0)
    pool_tokens    (P,) str          the pool scenes whose experts were candidates
    admissible     (N,) int32        candidates that passed the drivable-area test
    candidates     (N,) int32        candidates tested (the pool minus exclusions, capped)
    meta           JSON string       content hashes, pool path, parameters, summary statistics

How a scene's set is chosen:

1. Candidates are the experts (``Scene.human_trajectory()[:, :2]``) of the pool cache (the train
   split; for a train cache its own scenes), minus every scene of the same ego run (the chain of
   ``predecessor_token`` links: the predecessor's expert is this expert shifted by 0.5 s, a leak).
   Experts are ego-centric, so a candidate is used unchanged in this scene's local frame.
2. A candidate is admissible when each waypoint lies in the union of the drivable polygons of the
   scene's full network map (``MapLayers.drivable_area()``, not the 100 m patch: a 4 s expert can
   reach farther), tested with ``shapely.contains_xy`` on prepared geometries (:class:`TiledArea`,
   the union cut into 32 m tiles), vectorized over all candidates' points; no loop over points.
3. Farthest-point sampling over the admissible set, in the flattened 16-D waypoint space (metres),
   from a seeded start, picks 32. Fewer admissible: all are kept and the set is padded by
   repeating them (``count``, ``mask``). None admissible: ``count`` is 0 and the trajectories
   are zeros; the drift loss then has no unconditional positives for that scene and must fall
   back (e.g. to the conditional field alone), so it has to read ``count``.

Modules: ``selection`` (admissibility and farthest-point sampling), ``build`` (``build_prior``,
``ensure_prior``: the whole cache, in worker processes), ``file`` (``prior_path``, ``Prior``,
``load_prior``, ``draw_prior``).
"""
