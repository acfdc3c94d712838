"""The losses, one file each; each registers its loss with its config dataclass
(``LOSSES.register(name, config=...)``), which drift/config.py collects as ``losses.<name>``.

Imported here in a fixed order, so that the registry lists them in it whatever is imported
first: the order of the ``losses`` sections in a resolved config (config.yaml), kept as it was
before each loss declared its own config, so the config hashes of existing runs and grid cells
stay the same (drift/experiments/runs.py). A new loss needs no line here: the registry imports
every module of the package, and drift/config.py puts losses from elsewhere after these.
"""

import importlib

for _module in ("trajectory", "drift", "road", "diffusion"):  # the config's order
    importlib.import_module(f"{__name__}.{_module}")
