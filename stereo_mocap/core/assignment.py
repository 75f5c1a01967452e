"""Minimum-cost one-to-one assignment: ``scipy.optimize.linear_sum_assignment``, imported late.

Importing ``scipy.optimize`` takes about 0.4 s on this machine (it pulls in ``scipy.linalg``,
the array-API layer and the whole optimiser collection) while only this one function is
used. A node importing it at start-up delays its first output by that much, which matters
when a node restarts into a running graph. So it is imported on first use, and a node can
start the import in a background thread (:func:`preload_in_background`) while DDS discovery,
which the import does not slow, is still going on.
"""

import threading

import numpy as np

_lock = threading.Lock()
_function = None


def _load():
    global _function
    with _lock:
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


def preload_in_background() -> threading.Thread:
    """Start importing SciPy's assignment in a daemon thread; returns the thread."""
    thread = threading.Thread(target=_load, name='preload-linear-sum-assignment', daemon=True)
    thread.start()
    return thread
