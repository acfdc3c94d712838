"""drift-report's library: the paper's tables and figures, rebuilt from run directories only.

Per experiment folder (``<runs>/<experiment>/grid.json`` + cells, drift/experiments/grid/ablate.py)
it writes ``<out>/<experiment>.md``, ``.tex`` (booktabs, as the paper) and ``.csv``, and figures
under ``<out>/figures/``. Every table states the metric version, split, scene count, seeds,
epochs, profile, hardware and git SHA; every row of a scored grid gets a paired bootstrap 95%
interval of its PDMS (and EPDMS) difference to the reference row: the same scenes, resampled
together (per-scene scores are first averaged over the training seeds).

Modules: ``experiment`` (run directories read), ``tables`` (rows and intervals), ``render``
(Markdown / LaTeX / CSV), ``build`` (the entry points), ``bench`` (drift-bench files),
``report_data`` (the compressed per-scene scores a report is re-derived from), ``figures``,
``stats`` (seed-aware intervals).
"""
