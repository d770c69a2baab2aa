"""Small array helpers shared by the stages."""

import numpy as np


def unique_inverse(key, size):
    """``np.unique(key, return_inverse=True)`` of non-negative integers below ``size``: through
    a count table (no sort) when ``size`` is at most four times the number of keys."""
    key = np.asarray(key)
    if size > 4 * key.size:
        return np.unique(key, return_inverse=True)
    values = np.flatnonzero(np.bincount(key, minlength=int(size)))
    slot = np.zeros(int(size), np.int64)
    slot[values] = np.arange(values.size)
    return values, slot[key]
