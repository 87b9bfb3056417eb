"""Compiled (numba) bookkeeping of the planner's DIRECT-L (components.planner.direct): which rectangles are
potentially optimal, where their new centres go, and how they divide. Split from :mod:`common.kernels` (the
chain and the cost's kernels); ``tests/test_planner.py`` holds the search to the numpy reference.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

Array = NDArray[np.float64]


@njit(cache=True)
def direct_l_select(lmin: NDArray[np.int64], values: Array, count: int) -> NDArray[np.int64]:
    """DIRECT-L's potentially optimal rectangles (Gablonsky size, one per size, epsilon 0), largest first.

    ``lmin`` is each rectangle's smallest trisection level: its size is ``0.5 * 3**-lmin``.
    """
    max_l = 0
    for i in range(count):
        max_l = max(max_l, lmin[i])
    best = np.full(max_l + 1, -1, dtype=np.int64)
    best_v = np.full(max_l + 1, np.inf)
    for i in range(count):
        level = lmin[i]
        if best[level] < 0 or values[i] < best_v[level]:  # the lowest value; the oldest among ties
            best_v[level] = values[i]
            best[level] = i
    # Groups in ascending size (descending level).
    g_size = np.empty(max_l + 1)
    g_val = np.empty(max_l + 1)
    g_idx = np.empty(max_l + 1, dtype=np.int64)
    ng = 0
    for level in range(max_l, -1, -1):
        if best[level] >= 0:
            g_size[ng] = 0.5 * 3.0 ** (-level)
            g_val[ng] = best_v[level]
            g_idx[ng] = best[level]
            ng += 1
    start = 0
    for j in range(ng):
        if g_val[j] <= g_val[start]:
            start = j  # the best value, largest size among ties
    fmin = g_val[start]
    hull = np.empty(ng, dtype=np.int64)
    nh = 0
    for j in range(start, ng):
        while nh >= 2:
            a, b = hull[nh - 2], hull[nh - 1]
            cross = (g_size[b] - g_size[a]) * (g_val[j] - g_val[a]) - (g_val[b] - g_val[a]) * (g_size[j] - g_size[a])
            if cross <= 0:
                nh -= 1
            else:
                break
        hull[nh] = j
        nh += 1
    out = np.empty(nh, dtype=np.int64)
    n_out = 0
    for pos in range(nh):
        j = hull[pos]
        if pos + 1 < nh:
            k = hull[pos + 1]
            slope = (g_val[k] - g_val[j]) / (g_size[k] - g_size[j])
            if g_val[j] - slope * g_size[j] > fmin:
                continue
        out[n_out] = g_idx[j]
        n_out += 1
    # largest first: reverse (hull runs in ascending size)
    res = np.empty(n_out, dtype=np.int64)
    for i in range(n_out):
        res[i] = out[n_out - 1 - i]
    return res


@njit(cache=True)
def direct_sample(
    selected: NDArray[np.int64], levels: NDArray[np.int64], centres: Array, budget: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], Array]:
    """The pairs ``c +- delta e_d`` along the longest sides of the selected rectangles that fit ``budget``.

    Returns (pair_rect as an index into ``selected``, pair_dim, batch points (2 pairs, dim)).
    """
    dim = levels.shape[1]
    n_pairs = 0
    n_sel = 0
    for s in range(selected.shape[0]):
        r = selected[s]
        lm = levels[r].min()
        k = 0
        for d in range(dim):
            if levels[r, d] == lm:
                k += 1
        if 2 * (n_pairs + k) > budget:
            break
        n_pairs += k
        n_sel += 1
    pair_rect = np.empty(n_pairs, dtype=np.int64)
    pair_dim = np.empty(n_pairs, dtype=np.int64)
    batch = np.empty((2 * n_pairs, dim))
    p = 0
    for s in range(n_sel):
        r = selected[s]
        lm = levels[r].min()
        delta = 3.0 ** (-(lm + 1))
        for d in range(dim):
            if levels[r, d] == lm:
                pair_rect[p] = s
                pair_dim[p] = d
                for e in range(dim):
                    batch[2 * p, e] = centres[r, e]
                    batch[2 * p + 1, e] = centres[r, e]
                batch[2 * p, d] += delta
                batch[2 * p + 1, d] -= delta
                p += 1
    return pair_rect, pair_dim, batch


@njit(cache=True)
def direct_divide(
    selected: NDArray[np.int64],
    pair_rect: NDArray[np.int64],
    pair_dim: NDArray[np.int64],
    batch: Array,
    fb: Array,
    levels: NDArray[np.int64],
    lmin: NDArray[np.int64],
    centres: Array,
    values: Array,
    count: int,
) -> int:
    """Algorithm 1, step 3 for every sampled rectangle; appends the new ones, returns the new count."""
    n_pairs = pair_rect.shape[0]
    dim = levels.shape[1]
    p = 0
    while p < n_pairs:
        s = pair_rect[p]
        q = p
        while q < n_pairs and pair_rect[q] == s:
            q += 1
        k = q - p
        r = selected[s]
        # rank the rectangle's sides by w = min(f+, f-), stably
        order = np.empty(k, dtype=np.int64)
        w = np.empty(k)
        for i in range(k):
            order[i] = i
            w[i] = min(fb[2 * (p + i)], fb[2 * (p + i) + 1])
        for i in range(1, k):
            j = i
            while j > 0 and w[order[j]] < w[order[j - 1]]:
                order[j], order[j - 1] = order[j - 1], order[j]
                j -= 1
        base = levels[r].copy()
        for rank in range(k):
            i = order[rank]
            for side in range(2):
                row = 2 * (p + i) + side
                for e in range(dim):
                    centres[count, e] = batch[row, e]
                    levels[count, e] = base[e]
                for rr in range(rank + 1):
                    levels[count, pair_dim[p + order[rr]]] += 1
                values[count] = fb[row]
                lmin[count] = levels[count].min()
                count += 1
        for i in range(k):
            levels[r, pair_dim[p + i]] += 1
        lmin[r] = levels[r].min()
        p = q
    return count
