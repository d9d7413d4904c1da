"""
Median and percentile of small 1-D float arrays, without numpy's per-call overhead.

The geometry stage takes them of a few hundred values many times per frame, where
``np.median`` and ``np.percentile`` spend longer on argument handling than on the
selection itself; these return the same values.
"""
from __future__ import annotations

import numpy as np


def median(x: np.ndarray) -> float:
    """
    Median of a 1-D finite float array: ``np.median``'s value.

    Parameters
    ----------
    x
        (N,) float, N >= 1, no NaN

    """
    n = len(x)
    if n == 0:
        raise ValueError('median of an empty array')
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def row_medians(a: np.ndarray) -> np.ndarray:
    """
    Median of each row of a 2-D finite float array: ``np.median(a, axis=1)``'s values.

    Parameters
    ----------
    a
        (R, N) float, N >= 1, no NaN

    Returns
    -------
    (R,) float64

    """
    n = a.shape[1]
    if n == 0:
        raise ValueError('median of an empty array')
    k = n // 2
    if n % 2:
        return np.partition(a, k, axis=1)[:, k]
    part = np.partition(a, (k - 1, k), axis=1)
    return (part[:, k - 1] + part[:, k]) / 2


def percentile(x: np.ndarray, q: float) -> float:
    """
    Percentile of a 1-D finite float array: the value of numpy's default (linear) method.

    Parameters
    ----------
    x
        (N,) float, N >= 1, no NaN
    q
        Percentile, 0 to 100.

    """
    n = len(x)
    if n == 0:
        raise ValueError('percentile of an empty array')
    if not 0 <= q <= 100:
        raise ValueError(f'q must be in [0, 100], got {q}')
    index = (n - 1) * (q / 100)
    lo = int(np.floor(index))
    hi = min(lo + 1, n - 1)
    part = np.partition(x, (lo, hi))
    a, b = float(part[lo]), float(part[hi])
    t = index - lo
    # numpy's lerp: from the nearer end, so t = 0 and t = 1 give the end values exactly.
    return b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t
