"""Pickles that NAVSIM's own environment reads: NumPy 1.x array paths, protocol 4.

NAVSIM pins ``numpy==1.23.4`` (navsim.md §5.2), which has ``numpy.core`` only; NumPy 2 pickles
arrays and scalars under ``numpy._core``, and a NumPy 1.x unpickler fails on them with
``ModuleNotFoundError: No module named 'numpy._core'``. :class:`NumPy1Pickler` writes numpy's
rebuilders under their NumPy 1.x paths, which NumPy 2 still reads (without a warning), and
refuses any other ``numpy._core`` global rather than write a file NAVSIM cannot open. Shared by
the log writer (``export.py``) and the submission writer (``submission.py``).
"""

from __future__ import annotations

import io
import pickle
import types
from typing import Any

import numpy as np

from drift.errors import DriftError

PICKLE_PROTOCOL = 4  # the default protocol of NAVSIM's Python 3.9
# numpy's rebuilders (objects of whichever NumPy is installed) → their NumPy 1.x path: arrays
# (protocols 2-4) and numpy scalars, e.g. a np.str_ in an object array
NUMPY_1X_PATHS: dict[Any, tuple[str, str]] = {
    np.zeros(1).__reduce_ex__(PICKLE_PROTOCOL)[0]: ("numpy.core.multiarray", "_reconstruct"),
    np.float64(0).__reduce__()[0]: ("numpy.core.multiarray", "scalar"),
}
# every global such a pickle may name: what NumPy 1.23 and the standard library both have
NUMPY_1X_GLOBALS = frozenset({*NUMPY_1X_PATHS.values(), ("numpy", "ndarray"), ("numpy", "dtype")})


class NumPy1Pickler(pickle._Pickler):  # the Python pickler: its save_global can be steered
    """Writes numpy's array and scalar rebuilders under their NumPy 1.x paths; ``paths`` adds
    more objects to write under a given (module, name), e.g. shims under official paths."""

    def __init__(self, file: io.BytesIO, paths: dict[Any, tuple[str, str]] | None = None):
        super().__init__(file, protocol=PICKLE_PROTOCOL)
        self.paths = {**NUMPY_1X_PATHS, **(paths or {})}

    def save_global(self, obj: Any, name: str | None = None) -> None:
        try:
            path = self.paths.get(obj)
        except TypeError:  # unhashable
            path = None
        if path is None:
            qualname = name or getattr(obj, "__qualname__", "")
            module = pickle.whichmodule(obj, qualname)
            if module == "numpy._core" or module.startswith("numpy._core."):
                raise DriftError(
                    f"cannot pickle {module}.{qualname} for NumPy 1.x (NAVSIM pins numpy 1.23, "
                    "which has no numpy._core); add its numpy.core path to NUMPY_1X_PATHS"
                )
            super().save_global(obj, name)
            return
        self.save(path[0])
        self.save(path[1])
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)

    # the base class dispatches Python functions straight to its own save_global
    dispatch = {**pickle._Pickler.dispatch, types.FunctionType: save_global}


def dumps(obj: Any, paths: dict[Any, tuple[str, str]] | None = None) -> bytes:
    """``obj`` pickled (protocol 4) so that NumPy 1.x and 2.x both read it."""
    buffer = io.BytesIO()
    NumPy1Pickler(buffer, paths).dump(obj)
    return buffer.getvalue()
