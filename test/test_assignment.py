"""core/assignment.py: SciPy's assignment, loaded without importing scipy.optimize."""

import subprocess
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_it_is_scipys_function_and_gives_scipys_result():
    from scipy.optimize import linear_sum_assignment as scipy_assignment

    from stereo_mocap.core import assignment

    rng = np.random.default_rng(3)
    for shape in ((1, 1), (5, 7), (7, 5), (16, 16)):
        cost = rng.random(shape)
        ours, theirs = assignment.linear_sum_assignment(cost), scipy_assignment(cost)
        for a, b in zip(ours, theirs, strict=True):
            np.testing.assert_array_equal(a, b)
    # The compiled function itself, not a re-implementation: the cheap load is exact.
    assert assignment._compiled_lsap() is not None
    assert assignment._compiled_lsap().__name__ == scipy_assignment.__name__


def test_first_use_does_not_import_scipy_optimize():
    # A fresh interpreter: what the first assignment loads, and how long it takes.
    code = ('import sys, time\n'
            'from stereo_mocap.core.assignment import linear_sum_assignment\n'
            't = time.perf_counter()\n'
            'rows, cols = linear_sum_assignment([[1.0, 0.0], [0.0, 1.0]])\n'
            'print(*(int(c) for c in cols), "scipy.optimize" in sys.modules,\n'
            '      time.perf_counter() - t)\n')
    result = subprocess.run([sys.executable, '-c', code], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=60, check=True)
    first, second, optimize_imported, seconds = result.stdout.split()
    assert (first, second) == ('1', '0'), result.stdout
    assert optimize_imported == 'False', result.stdout
    print(f'\nfirst assignment in a fresh process: {float(seconds) * 1e3:.1f} ms')
