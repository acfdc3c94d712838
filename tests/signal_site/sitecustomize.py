"""Put on PYTHONPATH by tests/test_signals.py: makes one function of every spawn worker block.

``DRIFT_TEST_HOOK`` (JSON): ``slow`` = "module:function" to replace in each multiprocessing
spawn worker (argv holds ``--multiprocessing-fork``) by one that drops a file named after its
pid into ``marks`` and then sleeps; ``set`` = {"module:NAME": value} constants to set in every
process. So a test signals the parent exactly while all its workers are inside a job, without
depending on how long the real job takes. Other processes (the parent, the resource tracker)
import nothing extra unless ``set`` names a module.
"""

import json
import os
import sys

_HOOK = os.environ.get("DRIFT_TEST_HOOK")
if _HOOK:
    import functools
    import importlib
    import time

    _spec = json.loads(_HOOK)
    for _target, _value in _spec.get("set", {}).items():
        _module, _name = _target.split(":")
        setattr(importlib.import_module(_module), _name, _value)
    if "--multiprocessing-fork" in sys.argv and _spec.get("slow"):
        _module, _name = _spec["slow"].split(":")
        _mod = importlib.import_module(_module)
        _original = getattr(_mod, _name)

        @functools.wraps(_original)
        def _blocked(*args, **kwargs):
            with open(os.path.join(_spec["marks"], str(os.getpid())), "w"):
                pass
            time.sleep(600)  # the test's signal ends this process long before
            return _original(*args, **kwargs)

        setattr(_mod, _name, _blocked)
