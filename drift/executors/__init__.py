"""Where work runs: this host's processes (``local``), SLURM jobs through submitit, or Ray
tasks (issue 17). ``config.py`` holds ``executor.*``; ``parallel.py`` runs data-parallel items
(build shards, prior and scoring chunks); ``cells.py`` runs a grid's cells as a dependency
graph of jobs or tasks; ``slurm.py`` and ``ray_cluster.py`` hold what each engine needs."""
