"""GNSS outage bridge: a health monitor (AVAILABLE / DEGRADED / OUTAGE) and dead-reckoning Q inflation.

Status model (spec "GNSS Outage Bridging"; codes from :class:`agrinav.msgs.GnssStatus`), with
dt = time since the last ACCEPTED fix::

    OUTAGE     dt > switch_s (2 s), or no fix accepted yet      -> dead reckoning (once a fix was had)
    DEGRADED   dt > degraded_after_periods * nominal_period_s (1.5 s at 1 Hz), or the latest fix
               was rejected (gate, plausibility, bad input), or its reported sigma > degraded_std_m
    AVAILABLE  otherwise

Dead-reckoning process noise (spec)::

    Q_DR = Q_base (1 + inflation_rate t_DR),   t_DR = time since the last valid fix,

applied only while dead reckoning (status OUTAGE after a fix has been had): a late fix inside
the 2 s switch threshold does not inflate anything (FusionCore's "coast only after a real gap").

Re-acquisition policy (:class:`GnssOutageBridge`). After an outage the inflated covariance widens
the chi-square gate, so a single multipath jump could be fused. A fix after an outage is therefore
fused only when either

* the gate alone is tight: its radius sqrt(chi2_thr * lambda_max(S)) <= reacquire_max_gate_radius_m
  (then no outlier larger than that radius can pass), or
* it is the ``reacquire_fixes``-th of consecutive fixes whose innovations are mutually consistent
  (pairwise chi-square test on nu_j - nu_i with covariance R_i + R_j + growth of H P H^T between
  them): a one-off jump is inconsistent with the fixes around it and never collects the count.

Lock-up recovery: if ``recover_fixes`` consecutive, mutually-consistent fixes are all rejected by
the gate, the filter (not the receiver) is wrong; the position is reset to the latest fix
(:meth:`agrinav.navigation.localization.CvtrEkf.reset_position`) with a warning.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from scipy.stats import chi2

from agrinav.config import check
from agrinav.msgs.types import GnssStatus, Header
from agrinav.navigation.localization import CvtrEkf, GateResult, LocalizationParams

log = logging.getLogger("agrinav.navigation.gnss")

AVAILABLE = GnssStatus.AVAILABLE
DEGRADED = GnssStatus.DEGRADED
OUTAGE = GnssStatus.OUTAGE


@dataclass
class GnssMonitorParams:
    """GNSS health monitor and outage-bridge parameters (spec defaults: 2 s switch, 0.5 inflation rate)."""

    nominal_period_s: float = 1.0  # expected time between fixes (s): a 1 Hz receiver
    degraded_after_periods: float = 1.5  # DEGRADED after this many nominal periods without an accepted fix
    switch_s: float = 2.0  # OUTAGE (dead reckoning) after more than this without an accepted fix (s), spec
    inflation_rate: float = 0.5  # Q_DR = Q_base (1 + inflation_rate t_DR) (1/s), spec
    max_q_inflation: float = 1000.0  # cap on the inflation factor (reached after ~33 min of dead reckoning)
    degraded_std_m: float = 1.5  # a fix reporting a horizontal sigma above this (m) makes the status DEGRADED
    reacquire_fixes: int = 3  # after an outage: consecutive mutually-consistent fixes needed before one is fused
    reacquire_max_gate_radius_m: float = 2.5  # ... unless the gate radius sqrt(thr lambda_max(S)) is below this (m)
    consistency_probability: float = 0.999  # chi-square probability of the fix-to-fix consistency test (2 dof)
    recover_fixes: int = 5  # consecutive consistent fixes all rejected by the gate -> reset the position to GNSS
    candidate_window_s: float = 10.0  # candidate fixes older than this (s) no longer count

    def validate(self) -> None:
        check(self.nominal_period_s > 0, "nominal_period_s", "must be > 0")
        check(self.degraded_after_periods >= 1.0, "degraded_after_periods", "must be >= 1")
        check(
            self.switch_s >= self.degraded_after_periods * self.nominal_period_s,
            "switch_s",
            "must be >= degraded_after_periods * nominal_period_s",
        )
        check(self.inflation_rate >= 0, "inflation_rate", "must be >= 0")
        check(self.max_q_inflation >= 1, "max_q_inflation", "must be >= 1")
        check(self.degraded_std_m > 0, "degraded_std_m", "must be > 0")
        check(self.reacquire_fixes >= 1, "reacquire_fixes", "must be >= 1")
        check(self.reacquire_max_gate_radius_m >= 0, "reacquire_max_gate_radius_m", "must be >= 0")
        check(0.0 < self.consistency_probability < 1.0, "consistency_probability", "must be in (0, 1)")
        check(self.recover_fixes >= 2, "recover_fixes", "must be >= 2")
        check(self.candidate_window_s > 0, "candidate_window_s", "must be > 0")


class GnssMonitor:
    """AVAILABLE / DEGRADED / OUTAGE state machine driven by fix stamps (see the module docstring).

    ``on_fix(t, accepted)`` after each fix (accepted = fused by the filter), ``tick(t)`` at any
    time (e.g. every IMU sample); ``timeline`` holds (t, status) at every change, starting with
    the first call.
    """

    def __init__(self, params: GnssMonitorParams | None = None):
        self.params = p = params or GnssMonitorParams()
        p.validate()
        self.last_fix_t: float | None = None  # last ACCEPTED fix
        self.last_received_t: float | None = None
        self._last_rejected = False
        self._last_std: float | None = None
        self.fixes_accepted = 0
        self.fixes_rejected = 0
        self.status: int = OUTAGE
        self.timeline: list[tuple[float, int]] = []
        self._t: float | None = None

    # -- queries
    def time_since_last_fix(self, t: float) -> float:
        return math.inf if self.last_fix_t is None else max(0.0, t - self.last_fix_t)

    @property
    def dead_reckoning(self) -> bool:
        """True while in OUTAGE after a fix has been had (the EKF runs on IMU + odometry alone)."""
        return self.status == OUTAGE and self.last_fix_t is not None

    def q_inflation(self, t: float) -> float:
        """1 + inflation_rate t_DR while dead reckoning at ``t`` (capped), else 1."""
        p = self.params
        dt = self.time_since_last_fix(t)
        if self.last_fix_t is None or dt <= p.switch_s:
            return 1.0
        return min(1.0 + p.inflation_rate * dt, p.max_q_inflation)

    def _evaluate(self, t: float) -> int:
        p = self.params
        dt = self.time_since_last_fix(t)
        if dt > p.switch_s:
            return OUTAGE
        if (
            dt > p.degraded_after_periods * p.nominal_period_s
            or self._last_rejected
            or (self._last_std is not None and self._last_std > p.degraded_std_m)
        ):
            return DEGRADED
        return AVAILABLE

    def _set(self, t: float, status: int) -> None:
        if not self.timeline or status != self.status:
            if self.timeline and status != self.status:
                log.info(
                    "GNSS %s -> %s at t=%.3f (%.1f s since the last fix)",
                    GnssStatus.NAMES[self.status],
                    GnssStatus.NAMES[status],
                    t,
                    self.time_since_last_fix(t),
                )
            self.timeline.append((t, status))
        self.status = status

    # -- inputs
    def tick(self, t: float) -> int:
        """Re-evaluate the status at ``t``; returns it. Stamps older than the last call are ignored."""
        if self._t is not None and t < self._t:
            return self.status
        self._t = t
        self._set(t, self._evaluate(t))
        return self.status

    def on_fix(self, t: float, accepted: bool, std_m: float | None = None) -> int:
        """Record a fix received at ``t``; ``accepted`` = the filter fused it; ``std_m`` its reported sigma."""
        self.last_received_t = t
        if accepted:
            if self.last_fix_t is None or t >= self.last_fix_t:
                self.last_fix_t = t
            self.fixes_accepted += 1
            self._last_rejected = False
            self._last_std = std_m
        else:
            self.fixes_rejected += 1
            self._last_rejected = True
        if self._t is None or t >= self._t:
            self._t = t
        self._set(t, self._evaluate(self._t))
        return self.status

    def status_message(self, t: float, frame_id: str = "map") -> GnssStatus:
        """The /gnss/status message at ``t``."""
        return GnssStatus(
            header=Header(t, frame_id),
            status=self.status,
            time_since_last_fix=self.time_since_last_fix(t),
            dead_reckoning=self.dead_reckoning,
            q_inflation=self.q_inflation(t),
            fixes_accepted=self.fixes_accepted,
            fixes_rejected=self.fixes_rejected,
        )


@dataclass(frozen=True)
class _Candidate:
    t: float
    nu: tuple[float, float]
    hph: tuple[tuple[float, float], tuple[float, float]]  # H P H^T at t (prediction covariance)
    R: tuple[tuple[float, float], tuple[float, float]]
    passed_gate: bool


def _sub(a, b):
    return ((a[0][0] - b[0][0], a[0][1] - b[0][1]), (a[1][0] - b[1][0], a[1][1] - b[1][1]))


def _lambda_max(S) -> float:
    a, b, d = S[0][0], 0.5 * (S[0][1] + S[1][0]), S[1][1]
    return 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b)


def _quad2(v, C) -> float:
    a, b, d = C[0][0], 0.5 * (C[0][1] + C[1][0]), C[1][1]
    det = a * d - b * b
    if not (a > 0 and det > 0):
        return math.inf
    return (d * v[0] * v[0] - 2 * b * v[0] * v[1] + a * v[1] * v[1]) / det


class GnssOutageBridge:
    """The EKF plus the GNSS monitor: feeds every measurement through, inflates Q while dead reckoning,
    and applies the re-acquisition and lock-up-recovery policy to fixes (module docstring).

        bridge = GnssOutageBridge(CvtrEkf(LocalizationParams()))
        bridge.imu(t, yaw, yaw_rate); bridge.odom(t, vx, vy, wz); bridge.fix(t, x, y, R)
        bridge.ekf.state, bridge.monitor.status, bridge.monitor.timeline
    """

    def __init__(self, ekf: CvtrEkf | None = None, params: GnssMonitorParams | None = None):
        self.ekf = ekf if ekf is not None else CvtrEkf(LocalizationParams())
        self.monitor = GnssMonitor(params)
        self.params = self.monitor.params
        self._consistency_thr = float(chi2.ppf(self.params.consistency_probability, 2))
        self._candidates: list[_Candidate] = []
        self.position_resets = 0

    @property
    def status(self) -> int:
        return self.monitor.status

    def tick(self, t: float) -> int:
        """Advance the monitor to ``t`` and set the EKF's Q inflation accordingly."""
        if self.ekf.t is not None and t < self.ekf.t:
            return self.monitor.status  # a late stamp: the EKF rejects or lag-buffers it
        status = self.monitor.tick(t)
        self.ekf.set_q_scale(self.monitor.q_inflation(t))
        return status

    def imu(self, t: float, yaw: float | None, yaw_rate: float | None, R=None) -> GateResult:
        self.tick(t)
        return self.ekf.update_imu(t, yaw, yaw_rate, R)

    def odom(self, t: float, v_x: float, v_y: float, yaw_rate: float | None = None, R=None) -> GateResult:
        self.tick(t)
        return self.ekf.update_odom(t, v_x, v_y, yaw_rate, R)

    def ground_speed(self, t: float, speed: float, variance: float | None = None) -> GateResult:
        self.tick(t)
        return self.ekf.update_ground_speed(t, speed, variance)

    def fix(self, t: float, x: float, y: float, R=None) -> GateResult:
        """Offer a GNSS fix (map frame, m). Returns whether it was fused and why not."""
        p = self.params
        self.tick(t)
        reacquiring = self.monitor.dead_reckoning
        res = self.ekf.check_gnss(t, x, y, R)
        if not res.innovation:  # bad input or stamp: nothing to compare
            self.ekf.reject_fix(t, res.reason)
            self.monitor.on_fix(t, False)
            return res
        S = res.innovation_covariance
        Rm = res.measurement_covariance
        std_m = math.sqrt(max(_lambda_max(Rm), 0.0))
        cand = _Candidate(t, res.innovation, _sub(S, Rm), Rm, res.accepted)
        window = self._consistent_window(cand)
        required = 1
        if reacquiring:
            radius = math.sqrt(res.threshold * _lambda_max(S)) if math.isfinite(res.threshold) else math.inf
            if radius > p.reacquire_max_gate_radius_m:
                required = p.reacquire_fixes
        if res.accepted and len(window) >= required:
            out = self.ekf.update_gnss(t, x, y, R, gate=False)  # same stamp: the check above was the gate
            self._candidates = []
            self.monitor.on_fix(t, out.accepted, std_m)
            if reacquiring:
                log.info("GNSS re-acquired at t=%.3f after %d consistent fix(es)", t, len(window))
            return GateResult(out.accepted, res.mahalanobis2, res.threshold, out.reason, *_info(res))
        if not res.accepted and len(window) >= p.recover_fixes and all(not c.passed_gate for c in window):
            out = self.ekf.reset_position(t, x, y, R)
            self._candidates = []
            self.position_resets += 1
            self.monitor.on_fix(t, out.accepted, std_m)
            return GateResult(
                out.accepted,
                res.mahalanobis2,
                res.threshold,
                f"position reset after {len(window)} consistent fixes rejected by the gate",
                *_info(res),
            )
        self._candidates = window
        reason = res.reason or f"re-acquisition: {len(window)} of {required} consistent fixes"
        self.ekf.reject_fix(t, reason)
        self.monitor.on_fix(t, False, std_m)
        return GateResult(False, res.mahalanobis2, res.threshold, reason, *_info(res))

    def _consistent_window(self, cand: _Candidate) -> list[_Candidate]:
        """``cand`` plus the newest run of earlier candidates each consistent with it (pairwise by induction)."""
        keep = []
        for c in reversed(self._candidates):
            if cand.t - c.t > self.params.candidate_window_s:
                break
            growth = _sub(cand.hph, c.hph)
            C = tuple(
                tuple(c.R[a][b] + cand.R[a][b] + (growth[a][b] if _quad_ok(growth) else 0.0) for b in range(2))
                for a in range(2)
            )
            d = (cand.nu[0] - c.nu[0], cand.nu[1] - c.nu[1])
            if _quad2(d, C) > self._consistency_thr:
                break
            keep.append(c)
        keep.reverse()
        return keep + [cand]


def _info(res: GateResult) -> tuple:
    return res.innovation, res.innovation_covariance, res.measurement_covariance


def _quad_ok(G) -> bool:
    """Whether the 2x2 symmetric G is positive semi-definite."""
    a, b, d = G[0][0], 0.5 * (G[0][1] + G[1][0]), G[1][1]
    return a >= 0 and d >= 0 and a * d - b * b >= -1e-18
