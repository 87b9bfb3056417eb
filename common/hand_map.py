"""A monotone map of the planner's chance that the hand is seen, fitted to the outcomes of calibration runs.

Both eyes' per-eye tables (common.detection, ``visibility-fit --eyes both``) are each calibrated on their
own views, but the hand-level chance the planner combines from them (some marker found by some eye: the
eyes fully dependent, the markers independent) was not. On 150 Random stereo runs of worn arms (seeds
13300, 15400 and 15500, 7500 attempts) it over-predicted 0.1-0.4 (by up to 0.08, 259 attempts at 0.3-0.4)
and under-predicted 0.6-0.8 (+0.07, +0.08), and where it said 0.95 the hand was seen 0.91: the markers are
not independent where the forearm passes in front of the palm (most of those misses), and no table sees
the body. Pooled over 100 of those arms the 0.3-0.4 bin was off by -0.106 (p 0.006 for a calibrated
predictor). A map of the combined chance, fitted to such outcomes, corrects what the combination gets
wrong without touching each marker's chance, which the information weights use.

The map is piecewise linear through a few knots and nondecreasing, fitted by maximum likelihood of the
outcomes. Nondecreasing, so the planner's ranking by the chance is the map's; few knots, because a
flexible fit (an isotonic map, session 15) follows the training runs' noise into flat stretches where
the planner's floor then acts on nothing. Out of fold (fitted on two of the three seeds, evaluated on the
third, pooled): worst bin 0.084 -> 0.050 with six knots, log-likelihood per attempt -0.430 -> -0.409.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.special import expit
from scipy.special import logit as _logit

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HandMap:
    """``p -> interp(p, knots, values)``: knots from 0 to 1 increasing, values nondecreasing in [0, 1]."""

    knots: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        k, v = np.asarray(self.knots, dtype=float), np.asarray(self.values, dtype=float)
        if k.ndim != 1 or len(k) < 2 or len(v) != len(k):
            raise ValueError(f"a hand map needs >= 2 knots and one value per knot, not {len(k)} and {len(v)}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(v))):
            raise ValueError("a hand map's knots and values must be finite")
        if k[0] != 0.0 or k[-1] != 1.0 or np.any(np.diff(k) <= 0):
            raise ValueError(f"a hand map's knots must increase from 0 to 1, not {k.tolist()}")
        if np.any(v < 0) or np.any(v > 1) or np.any(np.diff(v) < 0):
            raise ValueError(f"a hand map's values must be nondecreasing in [0, 1], not {v.tolist()}")

    def __call__(self, p: Array) -> Array:
        """The mapped chance of ``p`` (any shape; clipped to [0, 1] first)."""
        return np.interp(np.clip(np.asarray(p, dtype=float), 0.0, 1.0), self.knots, self.values)

    def inverse(self, p: Array) -> Array:
        """The chance before the map of a mapped chance ``p`` (clipped to the map's range; where the map is flat
        the least such chance)."""
        v = np.asarray(self.values, dtype=float)
        keep = np.concatenate([[True], np.diff(v) > 0])  # np.interp needs increasing x: one knot per value
        return np.interp(np.clip(np.asarray(p, dtype=float), v[0], v[-1]), v[keep], np.asarray(self.knots)[keep])

    @classmethod
    def identity(cls) -> HandMap:
        return cls((0.0, 1.0), (0.0, 1.0))

    def to_json(self) -> dict[str, Any]:
        return {"knots": list(self.knots), "values": list(self.values)}

    @classmethod
    def from_json(cls, data: Any) -> HandMap:
        """The map in ``data`` (``{"knots": [...], "values": [...]}``); ValueError (one line) if malformed."""
        if not isinstance(data, dict) or not {"knots", "values"} <= data.keys():
            raise ValueError("a hand map is {knots: [...], values: [...]}")
        try:
            knots = tuple(float(x) for x in data["knots"])
            values = tuple(float(x) for x in data["values"])
        except (TypeError, ValueError):
            raise ValueError("a hand map's knots and values are lists of numbers") from None
        return cls(knots, values)

    @classmethod
    def fit(cls, predicted: Array, seen: Array, n_knots: int = 6) -> HandMap:
        """The nondecreasing map through ``n_knots`` evenly spaced knots most likely to give the outcomes
        ``seen`` (bool) of attempts the planner predicted ``predicted``.

        Nondecreasing by construction: the values are the logistic of a start plus a cumulative sum of
        positive steps (``exp``), so the unconstrained optimiser cannot leave the feasible set. Powell
        first (the likelihood is flat in the steps of knots no attempt is near), then BFGS to polish."""
        p = np.clip(np.asarray(predicted, dtype=float).ravel(), 0.0, 1.0)
        y = np.asarray(seen, dtype=float).ravel()
        if len(p) != len(y) or len(p) < 10 * n_knots:
            raise ValueError(f"fitting a hand map of {n_knots} knots needs >= {10 * n_knots} attempts, not {len(p)}")
        if n_knots < 2:
            raise ValueError(f"a hand map needs >= 2 knots, not {n_knots}")
        knots = np.linspace(0.0, 1.0, n_knots)

        def values(z: Array) -> Array:
            return np.asarray(expit(z[0] + np.concatenate([[0.0], np.cumsum(np.exp(z[1:]))])))

        def nll(z: Array) -> float:
            q = np.clip(np.interp(p, knots, values(z)), 1e-6, 1.0 - 1e-6)
            return float(-np.sum(y * np.log(q) + (1.0 - y) * np.log1p(-q)))

        edge = np.clip(knots, 0.02, 0.98)
        z0 = np.concatenate([[_logit(edge[0])], np.log(np.diff(_logit(edge)) + 1e-3)])
        first = minimize(nll, z0, method="Powell", options={"maxiter": 50_000, "xtol": 1e-5, "ftol": 1e-9})
        best = minimize(nll, first.x, method="BFGS")
        z = best.x if best.fun <= first.fun else first.x
        v = np.maximum.accumulate(np.clip(values(z), 0.0, 1.0))
        return cls(tuple(float(k) for k in knots), tuple(float(x) for x in v))
