"""Min/max envelope decimation: which samples of a long series to draw.

    idx = envelope_rows(values, max_rows)     # values (T,) or (T, k); sorted sample indices
    t_shown, v_shown = t[idx], values[idx]

The T samples are cut into about max_rows / 2 equal buckets of consecutive samples; of every
bucket the samples holding each column's minimum and maximum are kept (for k columns, the union
over the columns: at most 2k per bucket), and the first and last sample of the series. Every
row kept is a real sample, so a plot of them passes through every bucket's extremes: a
one-sample spike survives, a barrier crossing cannot disappear. NaN samples are not extremes;
a bucket with no finite value keeps its first sample (the NaN, so a gap stays a gap). Series of
at most max_rows samples are kept whole.
"""
from __future__ import annotations

import numpy as np

__all__ = ["envelope_rows"]


def envelope_rows(values: np.ndarray, max_rows: int) -> np.ndarray:
    """Sorted indices of the samples to keep (module docstring)."""
    v = np.asarray(values, dtype=np.float64)
    n = v.shape[0]
    if n <= max_rows:
        return np.arange(n)
    v = v.reshape(n, -1)
    k = v.shape[1]
    size = int(np.ceil(n / max(1, max_rows // 2)))
    nb = int(np.ceil(n / size))
    pad = nb * size - n
    vv = np.concatenate([v, np.full((pad, k), np.nan)]).reshape(nb, size, k)
    finite = np.isfinite(vv)
    lo = np.where(finite, vv, np.inf).argmin(axis=1)  # (nb, k); 0 where a bucket has no finite value
    hi = np.where(finite, vv, -np.inf).argmax(axis=1)
    rows = (np.arange(nb)[:, None] * size + np.concatenate([lo, hi], axis=1)).ravel()
    return np.unique(np.concatenate([rows[rows < n], [0, n - 1]]))
