"""Exact Shapley values for a handful of players (the 6 action components: 64 coalitions).

The paper samples a "continuous space serialized Shapley value" [43]; with m = 6 players the exact
sum over all 2^m coalitions is cheap, so it is computed exactly (method.md section 5).
"""

from __future__ import annotations

from math import factorial

import numpy as np


def coalition_masks(m: int) -> np.ndarray:
    """(2^m, m) array of 0/1: row c has player u active when bit u of c is set."""
    c = np.arange(2**m)[:, None]
    return ((c >> np.arange(m)[None, :]) & 1).astype(np.float32)


def exact_shapley(values: np.ndarray) -> np.ndarray:
    """Shapley values of each player from the value of every coalition.

    `values[c]` is the (possibly vector) value of coalition c (bit u = player u). Returns an array
    of shape (m, *values.shape[1:]): phi_u = sum over S not containing u of
    |S|! (m - |S| - 1)! / m! * (v(S + u) - v(S)). The values sum to v(all) - v(empty) (efficiency).
    """
    n_coalitions = values.shape[0]
    m = n_coalitions.bit_length() - 1
    if 2**m != n_coalitions:
        raise ValueError(f"values: need 2^m coalition rows, got {n_coalitions}")
    sizes = np.array([bin(c).count("1") for c in range(n_coalitions)])
    weight = np.array([factorial(k) * factorial(m - k - 1) / factorial(m) for k in range(m)])
    phi = np.zeros((m, *values.shape[1:]), dtype=float)
    for u in range(m):
        bit = 1 << u
        without = np.array([c for c in range(n_coalitions) if not c & bit])
        w = weight[sizes[without]].reshape(-1, *([1] * (values.ndim - 1)))
        phi[u] = np.sum(w * (values[without | bit] - values[without]), axis=0)
    return phi
