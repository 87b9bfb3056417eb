"""DIRECT global optimisation on the unit hypercube (thesis 4.1, Jones et al. 1993), batched.

Each iteration identifies the potentially optimal hyper-rectangles (4.2-4.3), then trisects them along
their longest sides (Algorithm 1). All the new centres of one iteration are independent, so they are
evaluated in one call of a vectorised objective ``f(points (N, n)) -> (N,)``: that is what makes a
2000-evaluation decision take milliseconds instead of seconds. ``locally_biased`` selects one rectangle
per size (Gablonsky and Kelley's DIRECT-L, as nlopt's ``GN_DIRECT_L``); otherwise every rectangle of
minimal value at its size is divided, as in the original.

:func:`minimize_nlopt` runs nlopt's implementation on a point-by-point objective; it is the reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
BatchObjective = Callable[[Array], Array]


@dataclass(frozen=True)
class DirectResult:
    """Best point found (unit-cube coordinates), its value and the number of evaluations used."""

    x: Array
    f: float
    evaluations: int
    iterations: int


def _potentially_optimal(sizes: Array, values: Array, fmin: float, eps: float, one_per_size: bool) -> NDArray[np.intp]:
    """Indices of the potentially optimal rectangles: the lower-right convex hull of (size, value), (4.2-4.3)."""
    order = np.lexsort((values, -sizes))  # by size descending, then value ascending
    s_sorted = sizes[order]
    # First row of each size group is that group's minimum.
    first = np.ones(len(order), dtype=bool)
    first[1:] = s_sorted[1:] != s_sorted[:-1]
    group_idx = order[first]
    g_size = sizes[group_idx][::-1]  # ascending size
    g_val = values[group_idx][::-1]
    g_idx = group_idx[::-1]
    # Start at the best value (largest size among ties), keep the lower convex hull to the largest size.
    best = np.flatnonzero(g_val == g_val.min())[-1]
    hull: list[int] = []
    for j in range(best, len(g_size)):
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            # Remove b if it lies on or above the segment a -> j.
            cross = (g_size[b] - g_size[a]) * (g_val[j] - g_val[a]) - (g_val[b] - g_val[a]) * (g_size[j] - g_size[a])
            if cross <= 0:
                hull.pop()
            else:
                break
        hull.append(j)
    chosen: list[int] = []
    threshold = fmin - eps * abs(fmin)
    for pos, j in enumerate(hull):
        if pos + 1 < len(hull):
            k = hull[pos + 1]
            slope = (g_val[k] - g_val[j]) / (g_size[k] - g_size[j])
            if g_val[j] - slope * g_size[j] > threshold:
                continue  # (4.3): the improvement it could bring is too small
        chosen.append(j)
    if one_per_size:
        return g_idx[chosen]
    # Original DIRECT: every rectangle at the chosen sizes that ties the group's minimum.
    out = [np.flatnonzero((sizes == g_size[j]) & (values == g_val[j])) for j in chosen]
    return np.concatenate(out)


def minimize(
    f: BatchObjective,
    dim: int,
    max_evals: int = 2000,
    eps: float = 0.0,
    locally_biased: bool = True,
    measure: str = "gablonsky",
) -> DirectResult:
    """Minimise ``f`` over ``[0, 1]^dim`` with at most ``max_evals`` evaluations.

    ``measure`` is the rectangle size: ``gablonsky`` (half the longest side, as DIRECT-L and nlopt) or
    ``jones`` (centre-to-vertex distance). ``eps`` is Jones's epsilon of (4.3); nlopt uses 0.
    """
    if measure not in ("gablonsky", "jones"):
        raise ValueError(f"measure must be 'gablonsky' or 'jones', not {measure!r}")
    if max_evals < 1:
        raise ValueError("max_evals must be at least 1")
    cap = max_evals + 2 * dim + 1
    centres = np.empty((cap, dim))
    levels = np.zeros((cap, dim), dtype=np.int64)  # trisections along each dimension
    values = np.empty(cap)
    sizes = np.empty(cap)  # rounded so that equal level patterns compare equal
    third_pow = 3.0 ** -np.arange(64)

    def size_of(lv: NDArray[np.int64]) -> Array:
        if measure == "gablonsky":
            return 0.5 * third_pow[lv.min(axis=-1)]
        return np.round(0.5 * np.sqrt((third_pow[lv] ** 2).sum(axis=-1)), 15)

    sizes[0] = size_of(levels[0])
    centres[0] = 0.5
    values[0] = float(np.asarray(f(centres[:1]))[0])
    count, iterations = 1, 0
    while count < max_evals:
        iterations += 1
        fmin = float(values[:count].min())
        selected = _potentially_optimal(sizes[:count], values[:count], fmin, eps, locally_biased)
        # Largest rectangles first, so a truncated last iteration still explores globally.
        selected = selected[np.argsort(-sizes[selected], kind="stable")]
        # Longest sides of every selected rectangle; keep the rectangles whose divisions fit the budget.
        lmin = levels[selected].min(axis=1)
        longest = levels[selected] == lmin[:, None]
        fits = np.cumsum(2 * longest.sum(axis=1)) <= max_evals - count
        if not fits[0]:
            break
        selected, lmin, longest = selected[fits], lmin[fits], longest[fits]
        # One pair of points c +- delta e_d per (rectangle, longest side d), all evaluated in one batch.
        pair_rect, pair_dim = np.nonzero(longest)
        n_pairs = pair_rect.size
        delta = third_pow[lmin + 1][pair_rect]
        batch = np.repeat(centres[selected[pair_rect]], 2, axis=0)
        rows = np.arange(n_pairs)
        batch[2 * rows, pair_dim] += delta
        batch[2 * rows + 1, pair_dim] -= delta
        fb = np.asarray(f(batch), dtype=float)
        fb = np.where(np.isfinite(fb), fb, np.inf)
        # Algorithm 1, step 3: within each rectangle, rank its sides by w = min(f(c + d), f(c - d)); the
        # pair of rank r is divided along the sides of rank <= r, the centre rectangle along all of them.
        w = np.minimum(fb[0::2], fb[1::2])
        order = np.lexsort((w, pair_rect))
        first_of_rect = np.searchsorted(pair_rect[order], pair_rect[order], side="left")
        rank = np.empty(n_pairs, dtype=np.int64)
        rank[order] = np.arange(n_pairs) - first_of_rect
        rank_of_side = np.full(longest.shape, dim, dtype=np.int64)
        rank_of_side[pair_rect, pair_dim] = rank
        steps = (rank_of_side[pair_rect] <= rank[:, None]).astype(np.int64)
        new = slice(count, count + 2 * n_pairs)
        centres[new] = batch
        values[new] = fb
        levels[new] = np.repeat(levels[selected[pair_rect]] + steps, 2, axis=0)
        sizes[new] = size_of(levels[new])
        count += 2 * n_pairs
        levels[selected] += longest
        sizes[selected] = size_of(levels[selected])
    best = int(np.argmin(values[:count]))
    return DirectResult(centres[best].copy(), float(values[best]), count, iterations)


def minimize_compiled(f: BatchObjective, dim: int, max_evals: int = 2000) -> DirectResult:
    """DIRECT-L exactly as :func:`minimize` with the defaults, its bookkeeping in compiled kernels."""
    from common import direct_kernels as kernels

    if max_evals < 1:
        raise ValueError("max_evals must be at least 1")
    cap = max_evals + 2 * dim + 1
    centres = np.empty((cap, dim))
    levels = np.zeros((cap, dim), dtype=np.int64)
    lmin = np.zeros(cap, dtype=np.int64)
    values = np.empty(cap)
    centres[0] = 0.5
    values[0] = float(np.asarray(f(centres[:1]))[0])
    count, iterations = 1, 0
    while count < max_evals:
        iterations += 1
        selected = kernels.direct_l_select(lmin, values, count)
        pair_rect, pair_dim, batch = kernels.direct_sample(selected, levels, centres, max_evals - count)
        if pair_rect.size == 0:
            break
        fb = np.asarray(f(batch), dtype=float)
        fb = np.where(np.isfinite(fb), fb, np.inf)
        count = kernels.direct_divide(selected, pair_rect, pair_dim, batch, fb, levels, lmin, centres, values, count)
    best = int(np.argmin(values[:count]))
    return DirectResult(centres[best].copy(), float(values[best]), count, iterations)


def minimize_nlopt(
    f_point: Callable[[Array], float], dim: int, max_evals: int = 2000, locally_biased: bool = True
) -> DirectResult:
    """nlopt's DIRECT (``GN_DIRECT_L`` or ``GN_DIRECT``) on a point-by-point objective; the reference."""
    import nlopt

    algorithm = nlopt.GN_DIRECT_L if locally_biased else nlopt.GN_DIRECT
    opt = nlopt.opt(algorithm, dim)
    opt.set_lower_bounds(np.zeros(dim))
    opt.set_upper_bounds(np.ones(dim))
    opt.set_maxeval(max_evals)
    calls = [0]

    def objective(u: Array, grad: Array) -> float:
        calls[0] += 1
        return float(f_point(u))

    opt.set_min_objective(objective)
    x = opt.optimize(np.full(dim, 0.5))
    return DirectResult(np.asarray(x), float(opt.last_optimum_value()), calls[0], 0)
