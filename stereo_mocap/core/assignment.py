"""Minimum-cost one-to-one assignment: SciPy's ``linear_sum_assignment``, loaded cheaply.

Importing ``scipy.optimize`` takes about 0.4 s on this machine (it pulls in ``scipy.linalg``,
the array-API layer and the whole optimiser collection; over a second on two busy cores)
while only this one function is used, and a node that restarts into a running graph must
produce output again within 2 s. The public ``scipy.optimize.linear_sum_assignment`` *is*
the function of SciPy's compiled ``scipy/optimize/_lsap`` extension (checked for the pinned
SciPy by ``test/test_assignment.py``), so that extension is loaded on its own, in about
1 ms, at the first call. Should a SciPy release move it, the public import is used instead.
"""

import importlib.machinery
import importlib.util
from pathlib import Path

import numpy as np

_function = None


def _compiled_lsap():
    """SciPy's ``_lsap.linear_sum_assignment`` loaded without ``scipy.optimize``, or None."""
    spec = importlib.util.find_spec('scipy')      # finds the package without importing it
    for folder in (spec.submodule_search_locations or []) if spec else []:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = Path(folder) / 'optimize' / f'_lsap{suffix}'
            if not path.is_file():
                continue
            loader = importlib.machinery.ExtensionFileLoader('scipy.optimize._lsap', str(path))
            module = importlib.util.module_from_spec(
                importlib.util.spec_from_loader(loader.name, loader))
            loader.exec_module(module)
            function = getattr(module, 'linear_sum_assignment', None)
            return function if callable(function) else None
    return None


def _load():
    global _function
    try:
        _function = _compiled_lsap()
    except (ImportError, OSError):
        _function = None
    if _function is None:
        from scipy.optimize import linear_sum_assignment
        _function = linear_sum_assignment
    return _function


def linear_sum_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the minimum-total-cost assignment (exactly SciPy's result).

    Args:
        cost: (N, M) costs, any units.

    Returns:
        (row indices, column indices), min(N, M) each, rows ascending.
    """
    return (_function or _load())(cost)
