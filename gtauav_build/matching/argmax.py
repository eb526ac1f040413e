"""numpy's ``argmax(axis=0)`` in one compiled pass along the rows (numba): mutual nearest matching's column
maxima (matching/features.py). A module of its own so that importing the features, as SIFT's localize does, loads
no numba."""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def column_argmax(m: np.ndarray) -> np.ndarray:
    """``m.argmax(axis=0)`` of a 2-D array with rows, the same indices (the first maximum, the first NaN where a
    column has one), in one pass along the rows: numpy walks down each column of a row-major array, 3x slower on
    2048 x 1844 similarities (benchmarks/bench_mutual_nearest.py)."""
    best = m[0].copy()
    arg = np.zeros(m.shape[1], np.int64)
    for i in range(1, m.shape[0]):
        row = m[i]
        for j in range(m.shape[1]):
            x, y = row[j], best[j]
            up = x > y or (x != x and y == y)  # larger, or the column's first NaN (numpy's rule)
            best[j] = x if up else y
            arg[j] = i if up else arg[j]
    return arg
