"""Following a drift: a bank of filters with different random-walk process noise, chosen by likelihood.

A fixed process noise is the thesis's answer to a changing arm and the wrong one for a stationary arm;
the smoother runs without any until changes keep coming (a second detection within the drift horizon).
Then a drift is likelier than a sequence of steps, and how fast it goes is not known: the bank runs one
filter per rate ``Q = q diag(P0)`` (the random walk sized by each parameter's prior width, ``q`` from
zero up; of the joint offsets alone or of every parameter), all from the estimate of that moment, and the
one whose innovations were likeliest over the
last ``memory`` samples gives the estimate (multiple-model adaptive estimation with maximum-likelihood
selection). When the zero-rate member has been the likeliest for ``settle`` samples in a row the drift is
over and the smoother takes over again.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh
from common.observation import Observation, Status
from common.robots import Chain
from common.runfile import decode_array, encode_array, status_from_reason
from components.estimator import detector
from components.estimator.core import EKF, EKFConfig, UpdateResult

Array = NDArray[np.float64]
# The members: (which parameters walk, q relative to their diag(P0) per sample). The joint offsets are
# what drifts most on a real arm (an encoder or a joint slipping), so they also walk alone, which costs
# less accuracy on the rest than a walk of every parameter.
# "ramp" members model a steady drift (wear that goes on at a rate): the offsets move by a rate that is
# itself estimated (prior width RAMP_RATE_WIDTH of diag(P0) per sample), and the rate walks by q. A random
# walk follows a ramp only with a lag; a ramp model follows it with none once its rate is learnt.
RATES: tuple[tuple[str, float], ...] = (
    ("all", 0.0),
    ("ramp", 0.0),
    ("ramp", 1e-10),
    ("offsets", 1e-7),
    ("offsets", 3e-7),
    ("offsets", 1e-6),
    ("offsets", 3e-6),
    ("offsets", 1e-5),
    ("all", 1e-7),
    ("all", 1e-6),
)
# Beside the smoother, to notice a drift; the ramp learns a drift's rate before it is declared, and the
# bank's ramps start from what it learnt.
WATCH_RATES: tuple[tuple[str, float], ...] = (("offsets", 1e-6), ("all", 1e-6), ("ramp", 0.0))
RAMP_RATE_WIDTH = 1e-6  # the rates' prior variance relative to diag(P0): about 0.03 deg/sample for the iCub


class RampEKF(EKF):
    """The filter with a rate for each joint offset: ``offset(k + 1) = offset(k) + rate(k)``.

    The measurement depends on the DH parameters alone, so the update is the filter's own on their
    marginal, and the rates follow from the joint Gaussian's conditional (exact for a linear update):
    with ``A = P_vx P_xx^-1``, ``v += A (x' - x)``, ``P_vx' = A P_xx'``, ``P_vv' -= A (P_xx - P_xx') A^T``.
    ``x`` and ``P`` stay the DH parameters' marginal, so everything that reads a filter reads this one.
    """

    def __init__(
        self, model: Chain, x0: Array, p0: Array, prior_p0: Array, q: float, config: EKFConfig, compiled: bool
    ) -> None:
        super().__init__(model, x0, p0, config, compiled)
        n = self.x.size
        self.offsets = np.arange(dh.OFFSET, dh.PARAMS_PER_LINK * model.n_joints, dh.PARAMS_PER_LINK)
        m = self.offsets.size
        self.v = np.zeros(m)
        self.Z = np.zeros((n + m, n + m))  # the joint covariance of (parameters, rates)
        self.Z[:n, :n] = self.P
        width = np.diag(prior_p0)[self.offsets]
        self.Z[n:, n:] = np.diag(RAMP_RATE_WIDTH * width)
        self.q_rate = q * width
        self.Q = np.zeros((n, n))

    def _transition(self) -> Array:
        n, m = self.x.size, self.v.size
        f = np.eye(n + m)
        f[self.offsets, n + np.arange(m)] = 1.0
        return f

    def _propagated(self) -> tuple[Array, Array]:
        """The state and joint covariance one step on, before the rates' own walk."""
        f = self._transition()
        x = self.x.copy()
        x[self.offsets] += self.v
        return x, f @ self.Z @ f.T

    def predict(self) -> None:
        n = self.x.size
        x, z = self._propagated()
        z[n:, n:] += np.diag(self.q_rate)
        growth = np.diag(z[:n, :n]) - np.diag(self.Z[:n, :n])
        self.Q = np.diag(np.maximum(growth, 0.0))  # what the planner adds to P: the marginal's growth
        self.Z = 0.5 * (z + z.T)
        self.x = x
        self.P = self.Z[:n, :n].copy()

    def predicted(self) -> tuple[Array, Array]:
        x, z = self._propagated()
        return x, z[: self.x.size, : self.x.size]

    def update(self, q: Array, obs: Observation) -> UpdateResult:
        x_prior, p_prior = self.x.copy(), self.P.copy()
        result = super().update(q, obs)
        if not result.accepted:
            return result
        n = x_prior.size
        gain = np.linalg.solve(p_prior, self.Z[:n, n:]).T  # A = P_vx P_xx^-1 (P_xx symmetric)
        self.v = self.v + gain @ (self.x - x_prior)
        z = self.Z.copy()
        z[:n, :n] = self.P
        z[n:, :n] = gain @ self.P
        z[:n, n:] = z[n:, :n].T
        z[n:, n:] = self.Z[n:, n:] - gain @ (p_prior - self.P) @ gain.T
        self.Z = 0.5 * (z + z.T)
        return result

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "v": encode_array(self.v, True), "Z": encode_array(self.Z, True)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        v, z = decode_array(state["v"]), decode_array(state["Z"])
        if v.shape != self.v.shape or z.shape != self.Z.shape:
            raise ValueError("checkpoint's drift rates do not match the model")
        self.v, self.Z = v, z


class DriftBank:
    """The filters of the bank and their recent log-likelihoods."""

    def __init__(
        self,
        model: Chain,
        x: Array,
        p: Array,
        p0: Array,
        config: EKFConfig,
        compiled: bool = True,
        memory: int = 20,
        settle: int = 40,
        rates: tuple[tuple[str, float], ...] = RATES,
    ) -> None:
        self.rates = rates
        self.members: list[EKF] = []
        offsets = np.zeros(x.size, dtype=bool)
        offsets[dh.OFFSET : dh.PARAMS_PER_LINK * model.n_joints : dh.PARAMS_PER_LINK] = True
        for which, q in self.rates:
            if which == "ramp":
                self.members.append(RampEKF(model, x.copy(), p.copy(), p0, q, config, compiled))
                continue
            ekf = EKF(model, x.copy(), p.copy(), config, compiled)
            walks = offsets if which == "offsets" else np.ones(x.size, dtype=bool)
            ekf.Q = np.diag(np.where(walks, q * np.diag(p0), 0.0))
            self.members.append(ekf)
        self.memory, self.settle = memory, settle
        self.logliks: list[deque[float]] = [deque(maxlen=memory) for _ in self.rates]
        self.best = 0
        self.still = 0  # samples in a row that the zero-rate member was the likeliest

    def step(self, q: Array, obs: Observation) -> UpdateResult:
        """Every member predicts and updates; the likeliest one's result is the bank's."""
        results = []
        for ekf, lls in zip(self.members, self.logliks, strict=True):
            x_before, p_before = ekf.predicted()
            result = ekf.step(q, obs)
            if status_from_reason(result.reason, result.accepted) is Status.INVALID:
                lls.append(0.0)  # unusable input: no evidence for any member (the same for all of them)
                results.append(result)
                continue
            chosen = obs.choose(result.alternative)
            r, h, cov = ekf.residual_and_jacobian(x_before, q, chosen)
            ll = detector.log_likelihood(r, h @ p_before @ h.T + cov)
            lls.append(ll if math.isfinite(ll) else -1e6)
            results.append(result)
        totals = [sum(lls) for lls in self.logliks]
        self.best = int(np.argmax(totals))
        self.still = self.still + 1 if self.best == 0 else 0
        return results[self.best]

    def seed_ramps(self, other: DriftBank) -> None:
        """Start this bank's ramps from ``other``'s (the watch's): its rates were learnt over its samples."""
        source = next((m for m in other.members if isinstance(m, RampEKF)), None)
        if source is None:
            return
        for member in self.members:
            if isinstance(member, RampEKF):
                member.x, member.P = source.x.copy(), source.P.copy()
                member.v, member.Z = source.v.copy(), source.Z.copy()

    def recent(self, member: int, n: int) -> float:
        """The member's log-likelihood summed over its last ``n`` samples."""
        lls = self.logliks[member]
        return float(sum(list(lls)[-n:]))

    @property
    def settled(self) -> bool:
        """The drift is over: no rate but zero has explained the samples better for a while."""
        return self.still >= self.settle

    @property
    def chosen(self) -> EKF:
        return self.members[self.best]

    def state_dict(self) -> dict[str, Any]:
        return {
            "members": [
                {**ekf.state_dict(), "x": encode_array(ekf.x, True), "P": encode_array(ekf.P, True)}
                for ekf in self.members
            ],
            "logliks": [list(lls) for lls in self.logliks],
            "best": self.best,
            "still": self.still,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        members = state["members"]
        if len(members) != len(self.members) or len(state["logliks"]) != len(self.members):
            raise ValueError("checkpoint's drift bank does not match this build's")
        for ekf, member in zip(self.members, members, strict=True):
            ekf.load_state_dict({**member, "x": decode_array(member["x"]), "P": decode_array(member["P"])})
        for lls, values in zip(self.logliks, state["logliks"], strict=True):
            lls.clear()
            lls.extend(float(v) for v in values)
        self.best, self.still = int(state["best"]), int(state["still"])
