"""The online estimator: every sample in, an estimate as good as the data allows out, and changes followed.

Two estimators share this class, selected by ``EKFConfig.estimator``:

- ``ekf``: the thesis's filter (3.14-3.24) with a fixed process noise Q, kept as the reference. A fixed Q
  is the wrong tool for an arm that is stationary most of the time: large enough to follow a change it
  caps the accuracy (about 2 mm from 50 samples on with Q = 1e-7); zero, it cannot follow anything.
- ``smoother`` (the default): no process noise while the arm is stationary, and the linearisation errors
  of the filter removed by re-solving the MAP problem of a window of recent samples on top of a Gaussian
  *anchor* that summarises the older ones (a fixed-lag smoother with marginalisation, as iSAM2 or a
  sliding-window VIO back end does). Early samples are linearised far from the answer (the Table 5.2
  start is ~27 cm off at the hand); re-solving them around the current estimate is what makes the online
  estimate equal the batch MAP, and marginalising the oldest ones keeps the cost bounded. A change
  detector (:mod:`components.estimator.detector`) watches the normalised innovations; when it fires, the
  parameters the change explains best (Bayesian evidence over parameter groups) get their prior covariance
  back and the samples since the onset are re-solved on that re-opened anchor. Changes that keep coming
  (a second one within ``drift_horizon`` samples) are taken as a drift, followed by a bank of filters with
  different random-walk rates (:mod:`components.estimator.drift`) until it settles.

Both keep every sample's verdict (a :class:`Status`, plus a reason for people), refuse outliers with the
chi-square gate, and re-anchor (re-solve the window from its anchor) when the gate refuses samples in a
row that no change explains.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh
from common.observation import Observation, Sample, Status
from common.robots import Chain
from common.runfile import status_from_reason
from components.estimator import checkpoint, detector, window
from components.estimator.core import EKF, EKFConfig, at_predicted_angle
from components.estimator.drift import WATCH_RATES, DriftBank
from components.estimator.events import OBSERVED, ChangeEvent, StepResult
from components.estimator.refine import RefineResult, refine
from components.estimator.window import Window
from components.estimator.window import inverse as _inverse

Array = NDArray[np.float64]
DRIFT_CLIP = 2.0  # nats: the most one sample adds to the evidence for a drift
AMBIGUOUS_WEIGHT = 3.0  # the most an ambiguous observation adds to the change detector's statistic


def _empty() -> list[Any]:
    return []


class OnlineEstimator:
    """One run's estimator: the filter, the record of every sample and the verdicts, changes detected."""

    def __init__(self, model: Chain, x0: Array, p0: Array, config: EKFConfig, compiled: bool = True) -> None:
        self.ekf = EKF(model, x0, p0, config, compiled)
        self.config = config
        self.x0, self.p0 = np.array(x0, dtype=float), np.array(p0, dtype=float)
        self.samples: list[Sample] = []
        self.accepted: list[bool] = []
        self.reasons: list[str] = []
        self.statuses: list[Status] = []
        self.nis: list[float] = []
        self.loglik: list[float] = []  # each observation's log-likelihood under no change (smoother only)
        self._cinv: dict[int, Array] = {}  # inverse measurement covariances, as the re-solves need them
        self.ambiguous: list[bool] = []  # the image allowed another pose (a single marker's IPPE ambiguity)
        self.changes: list[ChangeEvent] = _empty()
        self.smoother = config.estimator == "smoother"
        if self.smoother:
            self.ekf.Q = np.zeros_like(self.ekf.P)  # stationary until a drift is detected
        self.window = Window(self.x0.copy(), np.linalg.inv(self.p0))
        model = self.ekf.model
        self.groups = detector.parameter_groups(
            model.n_joints, model.kinds, self.x0.size > dh.PARAMS_PER_LINK * model.n_joints
        )
        self.cusum, self.cusum_start = 0.0, 0  # the detector's statistic and where its excursion began
        self.bank: DriftBank | None = None  # while a drift is followed
        self._deferred = False  # the last localisation waits for more samples after its likeliest onset
        self._observed = 0  # observations judged so far (accepted, gated or refused)
        self.watch: DriftBank | None = None  # random-walk filters beside the smoother, to notice a drift

    # -- what the rest of the system reads ---------------------------------------------------------------
    @property
    def x(self) -> Array:
        return self.ekf.x

    @property
    def P(self) -> Array:  # noqa: N802 (the filter's own name for it)
        return self.ekf.P

    @property
    def process_noise(self) -> Array:
        """The diagonal Q the next predict step adds: what the planner must add to P to plan as we update."""
        return np.diag(self.ekf.Q).copy()

    @property
    def n_updates(self) -> int:
        return self.ekf.n_updates

    @property
    def n_rejected(self) -> int:
        return self.ekf.n_rejected

    def accepted_samples(self) -> list[Sample]:
        return [s for s, ok in zip(self.samples, self.accepted, strict=True) if ok]

    # -- samples ------------------------------------------------------------------------------------------
    def miss(self, sample: Sample, reason: str) -> StepResult:
        """Nothing was seen: the filter stays as it was (no predict step either); the sample is recorded."""
        self.ekf.n_rejected += 1
        self._record(sample, False, reason, Status.MISS, float("nan"))
        return StepResult(False, Status.MISS, reason)

    def step(self, q: Array, obs: Observation) -> StepResult:
        """Predict, update (with the IPPE alternative the filter predicts best), then detect and re-solve."""
        if self.smoother:  # the thesis EKF keeps the sensor's covariance, as the thesis does
            obs = at_predicted_angle(self.ekf.model, self.ekf.x, self.ekf.P, q, obs)
            self.window.snapshots.append((len(self.samples), self.ekf.x.copy(), self.ekf.P.copy()))
        result = self._bank_step(q, obs) if self.bank is not None else self.ekf.step(q, obs)
        sample = Sample(np.array(q, dtype=float), obs.choose(result.alternative))
        loglik = float("nan")
        if self.smoother and self.window.snapshots and math.isfinite(result.nis):
            # The sample's likelihood under "no change", given the estimate before it (to place an onset).
            _, x_before, p_before = self.window.snapshots[-1]
            r, h, cov = self.ekf.residual_and_jacobian(x_before, sample.q, sample.obs)
            loglik = detector.log_likelihood(r, h @ p_before @ h.T + cov)
        status = status_from_reason(result.reason, result.accepted)  # an update's own: accepted, gated, invalid
        self._record(sample, result.accepted, result.reason, status, result.nis, loglik, bool(obs.alternatives))
        out = StepResult(result.accepted, status, result.reason, result.nis, result.alternative)
        # Changes are looked for once the filter has learnt the arm: before, its covariance takes them in.
        # (Counted in observations judged, not updates: a change that the gate refuses must not hold it off.)
        self._observed += status in OBSERVED
        learnt = self._observed > self.config.detect_after
        # An invalid sample is no observation: the detectors and the watch do not see it.
        detect = self.smoother and self.config.detect_threshold > 0 and learnt and status is not Status.INVALID
        change = self._detect_change() if detect else None
        if detect and change is None and self.bank is None:
            change = self._watch_drift(q, obs)
        elif change is not None:
            self.watch = None  # a step: the random walks would now look better only for having followed it
        if change is not None:
            out.event, out.change = "change", change
        elif (
            self.bank is None  # while a drift is followed the bank's filters judge their own samples
            and self._gated_streak() >= self.config.reanchor_after > 0
            and self.config.gate_probability is not None
        ):
            self.reanchor()
            out.event = "reanchored"
        elif self.smoother and self._solve_due():
            self.relinearise()
            out.event = "relinearised"
        last = len(self.samples) - 1
        out.accepted, out.status, out.reason = self.accepted[last], self.statuses[last], self.reasons[last]
        return out

    def _watch_drift(self, q: Array, obs: Observation) -> ChangeEvent | None:
        """Run the watch; a drift when a random walk explained the last samples far better than the smoother."""
        cfg, last = self.config, len(self.samples) - 1
        if self.watch is None:
            if sum(self.accepted[self.window.start :]) >= cfg.warm_up:
                self.watch = DriftBank(
                    self.ekf.model, self.ekf.x, self.ekf.P, self.p0, cfg, self.ekf.compiled, rates=WATCH_RATES
                )
            return None
        self.watch.step(q, obs)
        n = self.watch.memory
        mine: list[float] = []  # the smoother's log-likelihoods of the same (latest n) observations
        for i in range(last, self.window.start - 1, -1):
            if len(mine) == n:
                break
            if self.statuses[i] in OBSERVED:
                mine.append(self.loglik[i] if math.isfinite(self.loglik[i]) else -1e6)
        if len(mine) < n or len(self.watch.logliks[0]) < n:
            return None
        own = np.array(mine[::-1])
        # Each sample's gain is clipped: one large residual (a step change the CUSUM is about to catch, an
        # outlier) is likelier under any inflated covariance and must not decide alone; a drift gains a
        # little on most samples.
        gains = [
            float(np.clip(np.array(list(lls)[-n:]) - own, -DRIFT_CLIP, DRIFT_CLIP).sum()) for lls in self.watch.logliks
        ]
        best = int(np.argmax(gains))
        if gains[best] <= cfg.drift_evidence:
            return None
        # A step explains a run of large innovations as well as a random walk does: look for one first.
        obs_idx = [i for i in range(max(self.window.start, last - n + 1), last + 1) if self.statuses[i] in OBSERVED]
        step = self._localise(obs_idx, cfg.detect_slow_evidence)
        if step is not None:
            self.watch = None
            return step
        if self._deferred:  # a step is likeliest but began too recently to tell: wait, as the CUSUM does
            return None
        member = self.watch.members[best]
        event = ChangeEvent(last, max(self.window.start, last - n + 1), tuple(range(self.x0.size)), "drift", True)
        self.changes.append(event)
        self.bank = DriftBank(self.ekf.model, member.x, member.P, self.p0, cfg, self.ekf.compiled)
        self.bank.seed_ramps(self.watch)
        self.ekf.x, self.ekf.P = member.x.copy(), member.P.copy()
        self.watch = None
        self.window.snapshots.clear()  # they describe the estimate before the switch
        return event

    def _bank_step(self, q: Array, obs: Observation) -> Any:
        """A drift is followed: the bank's likeliest member gives the estimate; a settled drift ends it."""
        assert self.bank is not None
        result = self.bank.step(q, obs)
        chosen = self.bank.chosen
        self.ekf.x, self.ekf.P, self.ekf.Q = chosen.x.copy(), chosen.P.copy(), chosen.Q.copy()
        if result.accepted:
            self.ekf.n_updates += 1
        else:
            self.ekf.n_rejected += 1
        if self.bank.settled:
            self.bank = None
            self.ekf.Q = np.zeros_like(self.ekf.P)
            # The smoother again, on an anchor that is the estimate now: the drift's samples stay behind it.
            self.window.x, self.window.info = self.ekf.x.copy(), _inverse(self.ekf.P)
            self.window.start, self.window.since_solve = len(self.samples) + 1, 0
        return result

    def _record(
        self,
        sample: Sample,
        accepted: bool,
        reason: str,
        status: Status,
        nis: float,
        loglik: float = math.nan,
        ambiguous: bool = False,
    ) -> None:
        self.loglik.append(loglik)
        self.ambiguous.append(ambiguous)
        self.samples.append(sample)
        self.accepted.append(accepted)
        self.reasons.append(reason)
        self.statuses.append(status)
        self.nis.append(float(nis))

    def _gated_streak(self) -> int:
        """Observations the gate refused in a row, the latest last; misses neither count nor break it.

        Only the gate's own refusals count, not the samples a batch re-solve refused, so one re-anchoring
        cannot set off the next.
        """
        n = 0
        for status in reversed(self.statuses):
            if status is Status.MISS:
                continue
            if status is not Status.GATED:
                break
            n += 1
        return n

    # -- the smoother -------------------------------------------------------------------------------------
    def _solve_due(self) -> bool:
        """Every sample while the window is young (the estimate still moves), then every few samples."""
        if self.bank is not None:  # a drift is being followed: random walks, not a static batch
            return False
        self.window.since_solve += 1
        in_window = sum(self.accepted[self.window.start :])
        return in_window <= self.config.warm_up or self.window.since_solve >= self.config.relinearise_every

    def _window_indices(self, judged: bool) -> list[int]:
        """The window's samples: the accepted ones, or (``judged``) every observation to judge again."""
        keep = OBSERVED if judged else (Status.ACCEPTED,)
        return [i for i in range(self.window.start, len(self.samples)) if self.statuses[i] in keep]

    def relinearise(self) -> None:
        """Re-solve the window's MAP problem around the current estimate; marginalise the oldest samples."""
        self.window.since_solve = 0
        idx = self._window_indices(judged=False)
        # From the filter's estimate, a few Gauss-Newton steps reach the window's optimum: it moved little.
        x, info = self._solve(idx, self.ekf.x, iterations=4)
        if x is not None:
            self.ekf.x, self.ekf.P = x, _inverse(info)
        if len(idx) > self.config.window:
            self._marginalise(idx[: max(1, self.config.window // 4)])

    def _normal(self, idx: list[int], x: Array) -> tuple[Array, Array, float]:
        """Normal equations of the samples ``idx`` at ``x``."""
        return window.normal_equations(self.ekf, self.samples, idx, x, self._cov_inv)

    def _cov_inv(self, i: int) -> Array:
        """Sample ``i``'s inverse measurement covariance, computed once (every re-solve needs it)."""
        if i not in self._cinv:  # only observations the filter judged get here: their covariance is valid
            self._cinv[i] = _inverse(self.samples[i].obs.covariance)
        return self._cinv[i]

    def _solve(self, idx: list[int], x_start: Array, iterations: int = 8) -> tuple[Array | None, Array]:
        """The MAP of the window's samples ``idx`` on the anchor, from ``x_start``: (solution or None, information)."""
        return window.solve(self.window, self._normal, idx, x_start, iterations)

    def _marginalise(self, idx: list[int]) -> None:
        """Fold samples ``idx`` into the anchor, linearised at the current estimate (they leave the window)."""
        window.marginalise(self.window, self._normal, idx, self.ekf.x)

    def reanchor(self) -> None:
        """The gate refuses sample after sample and no change explains it: the filter went wrong.

        Re-solve the window's observations on its anchor, dropping the worst beyond the gate, from the
        anchor's mean and from the current estimate, and restart from the solution that keeps more samples
        (on a tie the lower MAP cost); the samples it explains count as accepted again.
        """
        idx = self._window_indices(judged=True)
        chosen = [self.samples[i] for i in idx]
        p_anchor = _inverse(self.window.info)
        results = []
        # Each start with its own covariance: a refinement that finds nothing better keeps it.
        for x_start, p_start in ((self.window.x, p_anchor), (self.ekf.x, self.ekf.P)):
            start = EKF(self.ekf.model, x_start.copy(), p_start.copy(), self.config, self.ekf.compiled)
            results.append(refine(start, self.window.x, p_anchor, chosen, self.config.gate_threshold))
        result = min(results, key=lambda r: (len(r.gated), r.cost_refined))
        self.ekf.x, self.ekf.P = result.x_refined.copy(), result.covariance.copy()
        self.window.snapshots.clear()  # they describe the estimate the re-anchoring replaced
        self._rejudge(idx, {idx[j] for j in result.gated}, "gated in re-anchoring")

    def _rejudge(self, idx: list[int], dropped: set[int], why: str) -> None:
        """New verdicts for the observations ``idx`` after a batch re-solve; the counters follow them."""
        for i in idx:
            ok = i not in dropped
            self.accepted[i] = ok
            self.statuses[i] = Status.ACCEPTED if ok else Status.REFUSED
            self.reasons[i] = "" if ok else why
        self.ekf.n_updates = sum(self.accepted)
        self.ekf.n_rejected = len(self.accepted) - self.ekf.n_updates
        self.window.since_solve = 0

    # -- changes ------------------------------------------------------------------------------------------
    def _detect_change(self) -> ChangeEvent | None:
        """Feed the latest NIS to the CUSUM; when it fires, find which parameters changed and re-open them."""
        cfg, last = self.config, len(self.samples) - 1
        # An ambiguous observation (IPPE's mirrored solution) that the filter finds far off is likelier the
        # vision's flip than a change of the arm; the same flip is seen again from a similar pose, so it
        # counts for little: several such in a row do not make a change.
        cap = min(cfg.detect_cap, cfg.detect_slack + AMBIGUOUS_WEIGHT) if self.ambiguous[last] else cfg.detect_cap
        self.cusum, self.cusum_start = detector.cusum_step(
            self.cusum, self.cusum_start, self.nis[last], last, cfg.detect_slack, cap
        )
        if self.cusum > cfg.detect_threshold:
            onset = max(self.cusum_start, self.window.start, last - detector.MAX_BACK + 1)
            obs_idx = [i for i in range(onset, last + 1) if self.statuses[i] in OBSERVED]
            found = self._localise(obs_idx, 0.0)
            if found is not None or not self._deferred:
                self.cusum, self.cusum_start = 0.0, last + 1  # judged now, whatever the verdict
            return found
        if cfg.detect_slow_every and (last + 1) % cfg.detect_slow_every == 0 and self.bank is None:
            # The slow test: a change too small for the CUSUM (a drift) still moves the innovations along
            # the directions of the parameters it moves; the evidence over the last observations sees that.
            first = max(self.window.start, last - detector.MAX_BACK + 1)
            obs_idx = [i for i in range(first, last + 1) if self.statuses[i] in OBSERVED]
            if len(obs_idx) >= detector.SLOW_WINDOW:
                return self._localise(obs_idx[-detector.SLOW_WINDOW :], cfg.detect_slow_evidence, onsets=0)
        return None

    def _localise(self, obs_idx: list[int], min_gain: float, onsets: int = detector.MAX_ONSETS) -> ChangeEvent | None:
        """The onset and the parameters of a change among the observations ``obs_idx``; re-open them."""
        self._deferred = False
        if not obs_idx:
            return None
        # The onset: the candidate (among the latest MAX_ONSETS observations of the excursion) that makes
        # "no change before it, the best group's change from it on" most likely.
        best: tuple[int, float, int, Array, Array, str, list[int], Array] | None = None
        pre = 0.0
        snapshots = {i: (x, p) for i, x, p in self.window.snapshots}
        for k, onset in enumerate(obs_idx):
            if k > 0:
                pre += self.loglik[obs_idx[k - 1]] if math.isfinite(self.loglik[obs_idx[k - 1]]) else -1e6
            if onset not in snapshots or (k > 0 and len(obs_idx) - k > onsets):  # the start, the latest few
                continue
            x_ref, p_ref = snapshots[onset]
            post = obs_idx[k:]
            res = [self.ekf.residual_and_jacobian(x_ref, self.samples[i].q, self.samples[i].obs) for i in post]
            found = detector.best_group(res, p_ref, self.groups, self.p0, gate=self.config.gate_threshold)
            if found is not None and found[1] > min_gain and (best is None or pre + found[0] > best[1]):
                best = (len(post), pre + found[0], onset, x_ref, p_ref, *found[2:])
        if best is None:
            return None
        n_post, _, onset, x_ref, p_ref, name, params, delta = best
        if n_post < detector.MIN_POST:
            # The likeliest onset is among the last samples: too few to tell the change (a group of several
            # parameters fits one or two samples anyhow). Wait for more rather than take an earlier onset.
            self._deferred = True
            return None
        # Changes that keep coming: a drift, not a sequence of steps.
        drift = any(onset - c.onset <= self.config.drift_horizon for c in self.changes)
        if self.bank is not None:  # a step while a drift was followed: the step first, then look again
            self.bank, drift = None, False
            self.ekf.Q = np.zeros_like(self.ekf.P)
        event = ChangeEvent(len(self.samples) - 1, onset, tuple(params), name, drift)
        self.changes.append(event)
        self._reopen(x_ref, p_ref, params, delta, onset)
        if drift:
            self.bank = DriftBank(self.ekf.model, self.ekf.x, self.ekf.P, self.p0, self.config, self.ekf.compiled)
        return event

    def _reopen(self, x_ref: Array, p_ref: Array, params: list[int], delta: Array, onset: int) -> None:
        """The anchor before the change, with the changed parameters' covariance back at the prior; re-solve."""
        p = p_ref.copy()
        p[params, :] = 0.0
        p[:, params] = 0.0
        p[np.ix_(params, params)] = self.p0[np.ix_(params, params)]
        x = x_ref.copy()
        x[params] += delta
        self.window.x, self.window.info, self.window.start = x, _inverse(p), onset
        self.window.snapshots.clear()  # they describe the estimate before the change
        idx = self._window_indices(judged=True)
        self.ekf.x, self.ekf.P = x, p
        sol, info = self._solve(idx, x)
        dropped: set[int] = set()
        if sol is not None:
            gate = self.config.gate_threshold
            # The samples of the window the re-opened model still cannot explain stay refused.
            for i in idx:
                r, _, cov = self.ekf.residual_and_jacobian(sol, self.samples[i].q, self.samples[i].obs)
                if gate is not None and float(r @ np.linalg.solve(cov, r)) > gate:
                    dropped.add(i)
            if dropped:
                sol, info = self._solve([i for i in idx if i not in dropped], sol)
            if sol is not None:
                self.ekf.x, self.ekf.P = sol, _inverse(info)
        self._rejudge(idx, dropped, "refused after the change")

    def refine(self) -> RefineResult:
        """The batch MAP of what the estimate stands on: the accepted samples of the window on its anchor.

        Without a change and within the window that is every accepted sample on the prior (the refinement
        of the thesis filter); after a change, the samples before its onset speak of the arm as it was, and
        the anchor keeps of them only what the change left (a batch over all samples would mix both arms).
        """
        start = self.window.start
        used = [s for i, s in enumerate(self.samples) if i >= start and self.accepted[i]]
        p_anchor = _inverse(self.window.info)
        ekf = EKF(self.ekf.model, self.ekf.x.copy(), self.ekf.P.copy(), self.config, self.ekf.compiled)
        return refine(ekf, self.window.x, p_anchor, used, self.config.gate_threshold)

    # -- checkpoints --------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything but the samples (those are in the journal), to resume bit-identically."""
        return checkpoint.dump(self)

    def load_state_dict(self, state: dict[str, Any], samples: list[Sample]) -> None:
        """Restore :meth:`state_dict` output with the journal's samples; refuses what does not fit."""
        checkpoint.load(self, state, samples)
