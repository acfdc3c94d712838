"""drift-bench: ``protocol`` is the one latency protocol (drift-latency-v2) that ``latency``
(the full benchmark: ``spec``, ``subjects``, ``runner``, ``summary``) and the grids' latency cells
(``grid_latency``) time with; ``throughput`` measures training throughput."""
