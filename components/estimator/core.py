"""Estimator core: an Extended Kalman Filter on the arm's DH parameters (thesis 3.3, 3.14-3.24).

The state is the flat DH vector of :mod:`common.dh`, constant up to process noise (3.10). Two measurement
models are offered:

- ``so3`` (default): the residual is position error plus the root-frame rotation vector
  ``log(R_meas R_pred^T)``; it is continuous everywhere, so a hand rotated by about pi is no trouble.
- ``angle_axis``: the thesis's 7-D observation ``[p, rho, beta]`` (3.28-3.30), with its discontinuities
  where ``beta`` reaches 0 or pi; kept for comparison.

The update can be iterated (Gauss-Newton re-linearisation around the running estimate, an IEKF), which
keeps the filter from diverging from the large initial errors of Table 5.2. The covariance is updated in
Joseph form and symmetrised, so it stays symmetric positive definite. An optional Mahalanobis gate refuses
observations whose normalised innovation exceeds a chi-square threshold; an update that would put a
non-finite number into the state is refused too, with a reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from dataclasses import replace as dataclass_replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from common import dh, kernels
from common.observation import Observation
from common.robots import Chain
from common.rotations import angle_axis_from_matrix, left_jacobian_inv, right_jacobian_inv, so3_log

Array = NDArray[np.float64]
Residual = Literal["so3", "angle_axis"]
EstimatorKind = Literal["smoother", "ekf"]
ESTIMATORS: tuple[str, ...] = ("smoother", "ekf")


@dataclass(frozen=True)
class EKFConfig:
    """Filter settings. ``process_var`` is sigma_Q^2 of (3.24) in SI units (m^2, rad^2).

    ``estimator`` picks the online estimator (:mod:`components.estimator.online`): ``smoother`` (the
    default: no process noise while stationary, a re-linearised window, change detection) or ``ekf``, the
    thesis's filter with the fixed process noise ``process_var``. ``process_var`` is the thesis filter's.
    """

    estimator: EstimatorKind = "smoother"
    residual: Residual = "so3"
    iterations: int = 5
    process_var: float = 1e-7  # lengths, m^2 per sample
    process_var_angle: float | None = None  # angles, rad^2 per sample; None: the same as the lengths (3.24)
    gate_probability: float | None = 0.999  # refuse innovations beyond this chi-square quantile; None: off
    reanchor_after: int = 3  # this many gated samples in a row: restart from the batch solution (0: never)
    inflate_probability: float | None = None  # e.g. 0.99: beyond that quantile, scale R by NIS / threshold
    sigma_axis: float = 0.08  # angle_axis residual only: R of the axis components (3.21)
    sigma_angle: float = float(np.radians(5.0))  # angle_axis residual only: R of the angle
    # The smoother: samples kept for re-linearisation, re-solved after every sample up to ``warm_up``
    # accepted ones, then every ``relinearise_every``; the change detector's CUSUM threshold (0: off),
    # slack and clip of the NIS (components.estimator.detector); a second change of the same parameters
    # within ``drift_horizon`` samples is a drift.
    window: int = 150
    warm_up: int = 50
    relinearise_every: int = 5
    detect_after: int = 20  # accepted samples before changes are looked for
    detect_threshold: float = 30.0
    detect_slack: float = 8.0
    detect_cap: float = 20.0
    detect_slow_every: int = 0  # every this many samples a structured test over the last 30 observations (0: off)
    detect_slow_evidence: float = 13.8  # its threshold on the log-evidence over no change (ln 1e6; and
    # over the detector's own bar: an understated covariance, the groups' prior share)
    drift_horizon: int = 60
    drift_evidence: float = 6.9  # a random walk explains the last 20 samples e^6.9 = 1000 times better: drift

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, not {self.estimator!r}")
        for name, low, high in (
            ("window", 10, 100_000),
            ("warm_up", 0, 100_000),
            ("relinearise_every", 1, 10_000),
            ("drift_horizon", 0, 100_000),
            ("detect_after", 0, 100_000),
            ("detect_slow_every", 0, 10_000),
        ):
            value = getattr(self, name)
            if not low <= value <= high:
                raise ValueError(f"{name} must be in {low}..{high}, not {value}")
        for name in ("detect_threshold", "detect_slack", "detect_cap", "detect_slow_evidence", "drift_evidence"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1e6:
                raise ValueError(f"{name} must be in [0, 1e6], not {value}")
        if self.detect_threshold and self.detect_cap <= self.detect_slack:
            raise ValueError("detect_cap must exceed detect_slack (else the detector can never fire)")
        if self.residual not in ("so3", "angle_axis"):
            raise ValueError(f"residual must be 'so3' or 'angle_axis', not {self.residual!r}")
        if not 1 <= self.iterations <= 50:
            raise ValueError(f"iterations must be in 1..50, not {self.iterations}")
        if not (0 <= self.reanchor_after <= 1000):
            raise ValueError(f"reanchor_after must be in 0..1000, not {self.reanchor_after}")
        for name in ("process_var", "process_var_angle"):
            value = getattr(self, name)
            if value is not None and not (0.0 <= value < 1e-4):
                raise ValueError(f"{name} must be in [0, 1e-4) (3.24), not {value}")
        for name in ("gate_probability", "inflate_probability"):
            value = getattr(self, name)
            if value is not None and not (0.0 < value < 1.0):
                raise ValueError(f"{name} must be in (0, 1), not {value}")

    @property
    def measurement_dim(self) -> int:
        return 6 if self.residual == "so3" else 7

    @property
    def gate_threshold(self) -> float | None:
        """Chi-square threshold on the normalised innovation squared, or None when the gate is off."""
        if self.gate_probability is None:
            return None
        return float(chi2.ppf(self.gate_probability, df=self.measurement_dim))


@dataclass
class UpdateResult:
    """What one update did: accepted or refused (with why), the innovation and its NIS."""

    accepted: bool
    reason: str = ""
    nis: float = float("nan")
    innovation: Array = field(default_factory=lambda: np.zeros(0))
    alternative: int = -1  # which of the observation's alternatives was used (-1: the observation itself)


def predicted_measurement(model: Chain, x: Array, q: Array) -> tuple[Array, Array]:
    """Hand pose ``(4, 4)`` and its DH Jacobian ``(6, n_params)`` at joints ``q``."""
    pose, jac = dh.pose_jacobian(q[None], x, model.base, model.tool, model.kinds)
    return pose[0], jac[0]


def at_predicted_angle(model: Chain, x: Array, p: Array, q: Array, obs: Observation) -> Observation:
    """``obs`` with its declared Table 4.3 covariance re-evaluated at the rotation angle the state ``x``
    (covariance ``p``) predicts at joints ``q`` (about the measured axis, turned to the predicted one's sense);
    an observation that declares no noise model as it is. The axis noise's share is the expectation of
    ``(beta sigma_axis)^2`` over the prediction: ``(beta_hat^2 + var(beta_hat)) sigma_axis^2``.

    The sensor evaluates the model at the rotation it measured, whose angle is off by the angle noise
    itself; near the identity orientation that understates the axis noise's share by up to half (a rotation
    NIS of 1.3 of 3 where the true angle is below 30 deg). The prediction is independent of this sample's
    noise, and the samples of a run keep the covariance it gave (the journal holds it).
    """
    if obs.noise_sigmas is None:
        return obs
    from common.noise import GeometricNoise

    poses, jac = kernels.pose_jacobian_batch(np.asarray(q, dtype=float)[None], x, model.kinds, model.base, model.tool)
    angle, axis_predicted = angle_axis_from_matrix(poses[0][:3, :3])
    j_rot = jac[0][3:]
    angle_var = float(np.trace(j_rot @ p @ j_rot.T)) / 3.0  # the predicted orientation's variance per axis
    # The measured axis from the log, exact at any angle: angle_axis_from_matrix calls it arbitrary below a
    # sine of 1e-3, and at a measured angle near zero a wrong axis takes the angle noise for axis noise.
    phi = kernels.rotation_vector(np.ascontiguousarray(obs.rotation, dtype=float))
    norm = float(np.linalg.norm(phi))
    axis = phi / norm if norm > 1e-12 else axis_predicted
    axis = axis if float(axis @ axis_predicted) >= 0.0 else -axis
    cov = GeometricNoise(*obs.noise_sigmas).covariance_at(float(angle), axis, angle_var)
    return dataclass_replace(obs, covariance=cov, noise_sigmas=None)


class EKF:
    """The filter; ``x`` and ``P`` are public so the planner can read them and checkpoints can store them."""

    def __init__(
        self, model: Chain, x0: Array, p0: Array, config: EKFConfig | None = None, compiled: bool = True
    ) -> None:
        self.model = model
        self.compiled = compiled  # the numba kernel for the so3 residual; False: the numpy reference
        self.config = config or EKFConfig()
        self.x = np.array(x0, dtype=float)
        self.P = np.array(p0, dtype=float)
        n = self.x.size
        if self.P.shape != (n, n):
            raise ValueError(f"P0 must be {n}x{n}, got {self.P.shape}")
        angle_var = self.config.process_var if self.config.process_var_angle is None else self.config.process_var_angle
        self.Q = np.diag(
            np.where(
                dh.length_mask(model.n_joints, model.kinds, n > dh.PARAMS_PER_LINK * model.n_joints),
                self.config.process_var,
                angle_var,
            )
        )
        self.n_updates = 0
        self.n_rejected = 0
        # scipy's chi2.ppf costs ~0.1 ms: once per filter, not once per sample.
        self._gate = self.config.gate_threshold
        p_inflate = self.config.inflate_probability
        self._inflate_tau = None if p_inflate is None else float(chi2.ppf(p_inflate, df=self.config.measurement_dim))

    # -- EKF steps -------------------------------------------------------------------------------------
    def predict(self) -> None:
        """(3.14)-(3.15): the parameters stay, their covariance grows by Q."""
        self.P = self.P + self.Q

    def predicted(self) -> tuple[Array, Array]:
        """The state and covariance :meth:`predict` would give, without changing the filter."""
        return self.x.copy(), self.P + self.Q

    def residual_and_jacobian(self, x: Array, q: Array, obs: Observation) -> tuple[Array, Array, Array]:
        """Residual ``z - h(x)``, the measurement Jacobian ``H = dh/dx`` and the measurement covariance."""
        if self.config.residual == "so3" and self.compiled:
            r, h = kernels.so3_residual(
                q, x, self.model.kinds, self.model.base, self.model.tool, obs.position, obs.rotation
            )
            return r, h, obs.covariance
        pose, jac = predicted_measurement(self.model, x, q)
        r_pos = obs.position - pose[:3, 3]
        if self.config.residual == "so3":
            r_rot = so3_log(obs.rotation @ pose[:3, :3].T)
            h = jac.copy()
            h[3:] = right_jacobian_inv(r_rot) @ jac[3:]
            return np.concatenate([r_pos, r_rot]), h, obs.covariance
        # Thesis 7-D: [p, rho, beta]; derivative of (rho, beta) through phi = beta * rho.
        beta_z, rho_z = angle_axis_from_matrix(obs.rotation)
        beta, rho = angle_axis_from_matrix(pose[:3, :3])
        dphi = left_jacobian_inv(beta * rho) @ jac[3:]
        safe_beta = max(float(beta), 1e-9)
        d_rho = (np.eye(3) - np.outer(rho, rho)) / safe_beta @ dphi
        d_beta = rho @ dphi
        h = np.vstack([jac[:3], d_rho, d_beta[None]])
        residual = np.concatenate([r_pos, rho_z - rho, [beta_z - beta]])
        cov = np.zeros((7, 7))
        cov[:3, :3] = obs.covariance[:3, :3]
        cov[3:6, 3:6] = self.config.sigma_axis**2 * np.eye(3)
        cov[6, 6] = self.config.sigma_angle**2
        return residual, h, cov

    def update(self, q: Array, obs: Observation) -> UpdateResult:
        """(3.16)-(3.20), iterated ``config.iterations`` times; state unchanged unless accepted."""
        q = np.asarray(q, dtype=float)
        bad = _invalid_input(q, obs, self.model.n_joints)
        if bad:
            self.n_rejected += 1
            return UpdateResult(False, bad)
        # The first linearisation decides: the gate (chi-square on the NIS with the sample's own R), and
        # for the robust update the inflation of R by NIS / threshold beyond its quantile.
        r0, h0, cov0 = self.residual_and_jacobian(self.x, q, obs)
        try:
            nis = float(r0 @ np.linalg.solve(h0 @ self.P @ h0.T + cov0, r0))
        except np.linalg.LinAlgError:
            self.n_rejected += 1
            return UpdateResult(False, "innovation covariance is singular")
        threshold = self._gate
        if threshold is not None and not nis <= threshold:
            self.n_rejected += 1
            return UpdateResult(False, f"gated: NIS {nis:.1f} > chi2 {threshold:.1f}", nis, r0)
        scale = 1.0
        if self._inflate_tau is not None:
            scale = max(1.0, nis / self._inflate_tau)
        if self.compiled and self.config.residual == "so3":
            return self._update_compiled(q, obs, scale, nis, r0, h0)
        x_prior, p_prior = self.x, self.P
        p_inv: Array | None = None
        cov_inv: Array | None = None
        x_iter = x_prior.copy()
        residual, h, cov = r0, h0, cov0 * scale
        first = r0
        for it in range(self.config.iterations):
            ph_t = p_prior @ h.T
            s = h @ ph_t + cov
            try:
                s_inv = np.linalg.inv(s)
            except np.linalg.LinAlgError:
                self.n_rejected += 1
                return UpdateResult(False, "innovation covariance is singular")
            gain = ph_t @ s_inv
            x_next = x_prior + gain @ (residual + h @ (x_iter - x_prior))
            # Gauss-Newton step on the MAP cost of this sample (the last one too); halve it while the cost
            # does not drop. (The measurement covariance is the same at every linearisation point.)
            if p_inv is None or cov_inv is None:
                p_inv = np.asarray(np.linalg.inv(p_prior), dtype=float)
                cov_inv = np.asarray(np.linalg.inv(cov), dtype=float)
            assert p_inv is not None and cov_inv is not None
            cost_now = _map_cost(residual, cov_inv, x_iter - x_prior, p_inv)
            step = x_next - x_iter
            r_try, h_try, cov_try = self.residual_and_jacobian(x_iter + step, q, obs)
            cov_try = cov_try * scale
            for _ in range(6):
                if _map_cost(r_try, cov_inv, x_iter + step - x_prior, p_inv) <= cost_now:
                    break
                step = 0.5 * step
                r_try, h_try, cov_try = self.residual_and_jacobian(x_iter + step, q, obs)
                cov_try = cov_try * scale
            x_iter = x_iter + step
            residual, h, cov = r_try, h_try, cov_try
            if it + 1 == self.config.iterations or np.abs(step).max() < 1e-12:
                break
        gain = p_prior @ h.T @ np.linalg.inv(h @ p_prior @ h.T + cov)
        ikh = np.eye(x_prior.size) - gain @ h
        p_new = ikh @ p_prior @ ikh.T + gain @ cov @ gain.T
        p_new = 0.5 * (p_new + p_new.T)
        return self._commit(x_iter, p_new, nis, first)

    def _update_compiled(
        self, q: Array, obs: Observation, scale: float, nis: float, first: Array, h0: Array
    ) -> UpdateResult:
        """The same iterated update as the numpy code above, in one compiled call (so3 residual)."""
        x_new, p_new, _, _, status = kernels.iterated_update_so3(
            self.x,
            self.P,
            q,
            self.model.kinds,
            self.model.base,
            self.model.tool,
            obs.position,
            obs.rotation,
            obs.covariance * scale,
            self.config.iterations,
            np.inf,  # the gate was applied by the caller
            first,
            h0,
        )
        if status == 2:
            self.n_rejected += 1
            return UpdateResult(False, "innovation covariance is singular")
        return self._commit(x_new, p_new, nis, first)

    def _commit(self, x_iter: Array, p_new: Array, nis: float, first: Array) -> UpdateResult:
        """Take the new state unless it holds a non-finite value or an indefinite covariance."""
        if not (np.all(np.isfinite(x_iter)) and np.all(np.isfinite(p_new))):
            self.n_rejected += 1
            return UpdateResult(False, "update would put a non-finite value into the state", nis, first)
        if np.any(np.diag(p_new) <= 0.0):
            self.n_rejected += 1
            return UpdateResult(False, "update would make the covariance indefinite", nis, first)
        self.x, self.P = x_iter, p_new
        self.n_updates += 1
        return UpdateResult(True, "", nis, first)

    def step(self, q: Array, obs: Observation) -> UpdateResult:
        """One calibration sample: predict, then update (with the alternative the filter predicts best)."""
        self.predict()
        index = self.best_alternative(q, obs)
        result = self.update(q, obs.choose(index))
        return dataclass_replace(result, alternative=index) if index >= 0 else result

    def best_alternative(self, q: Array, obs: Observation) -> int:
        """-1 for the observation itself, else the index of the alternative with the smallest NIS.

        The observation (the best-reprojecting solution) stands while the gate accepts it: with a large
        P early in a run both solutions fit and the NIS cannot tell them apart. Only a refused one is
        replaced, by the alternative its prediction explains better.
        """
        if not obs.alternatives:
            return -1
        q = np.asarray(q, dtype=float)
        best, best_nis = -1, float("inf")
        for index in range(-1, len(obs.alternatives)):
            candidate = obs.choose(index)
            if _invalid_input(q, candidate, self.model.n_joints):
                continue
            r, h, cov = self.residual_and_jacobian(self.x, q, candidate)
            try:
                nis = float(r @ np.linalg.solve(h @ self.P @ h.T + cov, r))
            except np.linalg.LinAlgError:
                continue
            if index == -1 and self._gate is not None and nis <= self._gate:
                return -1
            if nis < best_nis:
                best, best_nis = index, nis
        return best

    # -- checkpoints -------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume the filter bit-identically (plain lists, JSON-safe)."""
        return {
            "x": self.x.tolist(),
            "P": self.P.tolist(),
            "n_updates": self.n_updates,
            "n_rejected": self.n_rejected,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; refuses shapes or values that do not fit this filter."""
        x = np.array(state["x"], dtype=float)
        p = np.array(state["P"], dtype=float)
        if x.shape != self.x.shape or p.shape != self.P.shape:
            raise ValueError("checkpoint shapes do not match the model")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
            raise ValueError("checkpoint holds non-finite values")
        self.x, self.P = x, p
        self.n_updates = int(state["n_updates"])
        self.n_rejected = int(state["n_rejected"])


def _map_cost(residual: Array, cov_inv: Array, dx: Array, p_inv: Array) -> float:
    """The negative log-posterior of one sample (up to a constant): measurement term plus prior term."""
    return float(residual @ cov_inv @ residual + dx @ p_inv @ dx)


_EYE3 = np.eye(3)


def _invalid_input(q: Array, obs: Observation, n_joints: int) -> str:
    """Reason why ``(q, obs)`` cannot be used, or an empty string."""
    if q.shape != (n_joints,):
        return f"joint vector has shape {q.shape}, expected ({n_joints},)"
    if obs.position.shape != (3,) or obs.rotation.shape != (3, 3) or obs.covariance.shape != (6, 6):
        return "observation has the wrong shape"
    # A sum is finite only if every term is: one reduction per array instead of isfinite + all.
    for name, arr in (
        ("joints", q),
        ("position", obs.position),
        ("rotation", obs.rotation),
        ("covariance", obs.covariance),
    ):
        if not math.isfinite(float(arr.sum())) or not math.isfinite(float(np.abs(arr).max())):
            return f"{name} holds a non-finite value"
    if np.abs(obs.rotation.T @ obs.rotation - _EYE3).max() > 1e-6 or np.linalg.det(obs.rotation) < 0:
        return "rotation is not a rotation matrix"
    try:
        np.linalg.cholesky(0.5 * (obs.covariance + obs.covariance.T))
    except np.linalg.LinAlgError:
        return "covariance is not positive definite"
    return ""
