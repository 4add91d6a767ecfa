"""Per-row 2-state EKF (spec "LiDAR-IMU EKF Row Following"): each crop row tracked as x = [d, phi].

State and sign convention (the same as :mod:`agrinav.navigation.rows` and
:class:`agrinav.msgs.RowLine`, REP-103 base_link, x forward, y left): the row is the line
``n . p = d`` with ``n = (-sin phi, cos phi)``; ``d`` is the *signed* perpendicular distance from
base_link (m, + left: the left row has d > 0, the right row d < 0), ``phi`` the row direction
relative to the heading (rad, + counter-clockwise).

**Prediction** from wheel-odometry increments ``u = [dX, dY, dpsi]`` (the motion since the last
prediction, expressed in the *previous* body frame: forward, left, yaw)::

    d'   = d - dY cos(phi) + dX sin(phi)          (spec equation, verbatim)
    phi' = phi - dpsi

    F = df/dx = [[1, dY sin(phi) + dX cos(phi)],
                 [0, 1                        ]]
    G = df/du = [[sin(phi), -cos(phi),  0],
                 [0,         0,        -1]]
    P' = F P F^T + G M G^T + Q_row

This is exact geometry, for the left and the right row alike: the new origin is ``p0 = (dX, dY)``
in the old frame, so the distance to the line becomes ``d - n . p0 = d + dX sin(phi) - dY cos(phi)``,
and rotating the frame by ``dpsi`` leaves the distance unchanged and turns the row direction by
``-dpsi``. The spec's equation therefore agrees with REP-103 for both rows *because d is signed*;
with an unsigned distance for the right row (``|d_R| = -d_R``) the dX and dY terms would flip sign
for that row only. ``M = diag(s_t^2, s_t^2, s_r^2)`` is the odometry noise with
``s_t = odom_translation_noise_frac * ds`` and
``s_r = odom_rotation_noise_frac * |dpsi| + odom_rotation_noise_per_m_rad * ds`` (``ds = |(dX, dY)|``),
and ``Q_row = diag(row_noise_d_m^2, row_noise_phi_rad^2) * ds`` is the row's own irregularity
(a random walk per metre travelled).

**Update** with a RANSAC line ``z = [d_meas, phi_meas]`` (H = I)::

    y = z - x,   S = P + R,   m^2 = y^T S^-1 y   (rejected if m^2 > gate_mahalanobis_sq)
    K = P S^-1,  x <- x + K y,  P <- (I - K) P (I - K)^T + K R K^T       (Joseph form)

``R = diag(measurement_sigma_d_m^2, measurement_sigma_phi_rad^2)`` plus the line's own fit
covariance when ``use_fit_covariance``. After ``max_gated_rejections`` consecutive gated-out
measurements the row is re-initialised from the measurement (the track had locked onto something
else). A row with no accepted measurement for more than ``max_prediction_s`` (stamp time) or
``max_prediction_m`` (travelled) is reported lost (``tracked = False``) and the next measurement that
passes the corridor checks below re-initialises it; in between the filter runs prediction-only
through occlusions.

**Corridor consistency** (``RowTracker``, before a line reaches its row EKF; docs/ROWS.md "Gaps in
the rows"): a line is refused - and counts as not detected - when it jumps more than
``max_offset_jump_frac`` x the row spacing or ``max_angle_jump_rad`` from its predicted row, when it is
more than ``max_angle_gap_rad`` from parallel to the other row, when it changes the corridor width by
more than ``max_width_change_frac`` x the spacing, or when it would (re)start a row from less than
``min_init_extent_m`` of row (a lost row keeps its dead-reckoned prediction, so the jump gates hold
for a restart too). When a pair breaks the pair checks, the line that agrees with the other side's
tracked row is kept (with one row tracked: that row's line); with no row tracked both are refused. So in a gap the rows are predicted, then lost, instead of the EKF
re-initialising on the neighbouring corridor. The corridor is also reported lost when its confidence
stays below ``low_confidence`` for ``max_low_confidence_m`` travelled; ``RowTracker.lost_reason`` (and
one WARNING) says why.

Bad input (non-finite or implausibly large odometry increments, stamps going backwards, NaN lines)
is rejected with a log line and leaves the state unchanged.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check
from agrinav.msgs.types import CropRowState, Header, RowLine
from agrinav.navigation.rows import (
    LineFit,
    RowDetection,
    RowDetectorParams,
    RowPrior,
    centerline_from_lines,
    corridor_confidence,
    ramp,
)

logger = logging.getLogger("agrinav.navigation.row_tracker")

__all__ = ["RowTrackerParams", "RowEkf", "RowTracker"]


@dataclass
class RowTrackerParams:
    """Parameters of the per-row EKF (units in the comments)."""

    row_noise_d_m: float = 0.02  # row lateral random walk per sqrt(metre) travelled (m / sqrt(m))
    row_noise_phi_rad: float = 0.02  # row direction random walk per sqrt(metre) travelled (rad / sqrt(m))
    odom_translation_noise_frac: float = 0.05  # std of dX, dY as a fraction of the step length (wheel slip)
    odom_rotation_noise_frac: float = 0.05  # std of dpsi as a fraction of |dpsi|
    odom_rotation_noise_per_m_rad: float = 0.005  # std of dpsi per metre travelled (heading drift, rad/m)
    measurement_sigma_d_m: float = 0.03  # std of a RANSAC line's distance (m)
    measurement_sigma_phi_rad: float = 0.02  # std of a RANSAC line's angle (rad)
    use_fit_covariance: bool = True  # add the line fit's own covariance to R
    measurement_end_sigma_m: float = 0.05  # short-segment term: angle variance += (this / inlier extent)^2 (m)
    gate_mahalanobis_sq: float = 13.82  # squared Mahalanobis gate on the innovation (chi2, 2 dof, 99.9 %)
    max_gated_rejections: int = 5  # consecutive gated-out lines after which the row is re-initialised
    max_prediction_s: float = 1.0  # prediction-only limit: no accepted line for longer -> row lost (s)
    max_prediction_m: float = 1.0  # prediction-only limit in distance travelled since the last accepted line (m)
    max_offset_jump_frac: float = 0.25  # a line more than this x the row spacing from its predicted row is refused
    max_angle_jump_rad: float = 0.15  # a line turned more than this from its predicted row is refused (rad)
    max_width_change_frac: float = 0.20  # a line making the corridor wider/narrower than the tracked width by more than this x the row spacing is refused
    max_angle_gap_rad: float = 0.10  # a line at more than this angle to the corridor's other row is refused (rows are parallel) (rad)
    min_init_extent_m: float = 1.0  # a new or lost row is (re)initialised only from a line whose inliers span this much (m)
    low_confidence: float = 0.45  # corridor confidence below this counts as low ...
    max_low_confidence_m: float = 1.0  # ... and low for longer than this distance travelled reports the rows lost (m)
    confidence_sigma_m: float = 0.05  # a tracked row loses confidence once its lateral std exceeds this (0 at twice) (m)
    max_step_m: float = 2.0  # odometry increments longer than this are rejected as bad input (m)
    max_step_rad: float = 1.0  # odometry yaw increments larger than this are rejected (rad)
    default_row_width_m: float = 0.76  # width assumed for the centerline before both rows were seen (m)

    def validate(self) -> None:
        check(self.row_noise_d_m >= 0, "row_noise_d_m", "must be >= 0")
        check(self.row_noise_phi_rad >= 0, "row_noise_phi_rad", "must be >= 0")
        check(self.odom_translation_noise_frac >= 0, "odom_translation_noise_frac", "must be >= 0")
        check(self.odom_rotation_noise_frac >= 0, "odom_rotation_noise_frac", "must be >= 0")
        check(self.odom_rotation_noise_per_m_rad >= 0, "odom_rotation_noise_per_m_rad", "must be >= 0")
        check(self.measurement_sigma_d_m > 0, "measurement_sigma_d_m", "must be > 0")
        check(self.measurement_sigma_phi_rad > 0, "measurement_sigma_phi_rad", "must be > 0")
        check(self.measurement_end_sigma_m >= 0, "measurement_end_sigma_m", "must be >= 0")
        check(self.gate_mahalanobis_sq > 0, "gate_mahalanobis_sq", "must be > 0")
        check(self.max_gated_rejections >= 1, "max_gated_rejections", "must be >= 1")
        check(self.max_prediction_s > 0, "max_prediction_s", "must be > 0")
        check(self.max_prediction_m > 0, "max_prediction_m", "must be > 0")
        check(0 < self.max_offset_jump_frac < 0.5, "max_offset_jump_frac",
              "must be in (0, 0.5): half a row spacing is the neighbouring corridor's row")
        check(0 < self.max_angle_jump_rad < math.pi / 2, "max_angle_jump_rad", "must be in (0, pi/2)")
        check(0 < self.max_width_change_frac < 0.5, "max_width_change_frac", "must be in (0, 0.5)")
        check(0 < self.max_angle_gap_rad < math.pi / 2, "max_angle_gap_rad", "must be in (0, pi/2)")
        check(self.min_init_extent_m >= 0, "min_init_extent_m", "must be >= 0")
        check(0 <= self.low_confidence <= 1, "low_confidence", "must be in [0, 1]")
        check(self.max_low_confidence_m > 0, "max_low_confidence_m", "must be > 0")
        check(self.confidence_sigma_m > 0, "confidence_sigma_m", "must be > 0")
        check(self.max_step_m > 0, "max_step_m", "must be > 0")
        check(self.max_step_rad > 0, "max_step_rad", "must be > 0")
        check(self.default_row_width_m > 0, "default_row_width_m", "must be > 0")


def _symmetrize(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p + p.T)


class RowEkf:
    """EKF over one row line, state ``x = [d, phi]`` (see the module docstring for the equations)."""

    def __init__(self, params: RowTrackerParams | None = None, name: str = "row"):
        self.params = params or RowTrackerParams()
        self.name = name
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(2)
        self.P = np.eye(2)
        self.initialized = False
        self.t_meas = -math.inf  # stamp of the last accepted measurement (s)
        self.t_now = -math.inf  # latest stamp seen (s)
        self.rejections = 0  # consecutive gated-out measurements
        self.accepted = 0
        self.gated = 0
        self.dist_since_meas = 0.0  # distance travelled (odometry) since the last accepted measurement (m)

    # ------------------------------------------------------------ status

    @property
    def time_since_measurement(self) -> float:
        if not self.initialized or not math.isfinite(self.t_meas):
            return math.inf
        return max(0.0, self.t_now - self.t_meas)

    @property
    def tracked(self) -> bool:
        return (self.initialized and self.time_since_measurement <= self.params.max_prediction_s
                and self.dist_since_meas <= self.params.max_prediction_m)

    @property
    def lost(self) -> bool:
        return not self.tracked

    # ------------------------------------------------------------ models

    @staticmethod
    def motion(x: np.ndarray, dx: float, dy: float, dpsi: float) -> np.ndarray:
        """The spec's row motion model ``f(x, u)``: ``[d - dY cos phi + dX sin phi, phi - dpsi]``."""
        d, phi = float(x[0]), float(x[1])
        return np.array([d - dy * math.cos(phi) + dx * math.sin(phi), phi - dpsi])

    @staticmethod
    def jacobian(x: np.ndarray, dx: float, dy: float) -> np.ndarray:
        """``F = [[1, dY sin phi + dX cos phi], [0, 1]]``."""
        phi = float(x[1])
        return np.array([[1.0, dy * math.sin(phi) + dx * math.cos(phi)], [0.0, 1.0]])

    def process_noise(self, dx: float, dy: float, dpsi: float) -> np.ndarray:
        """``G M G^T + Q_row`` for one odometry increment."""
        p = self.params
        ds = math.hypot(dx, dy)
        st = p.odom_translation_noise_frac * ds
        sr = p.odom_rotation_noise_frac * abs(dpsi) + p.odom_rotation_noise_per_m_rad * ds
        # G = [[sin phi, -cos phi, 0], [0, 0, -1]], M = diag(st^2, st^2, sr^2): G M G^T = diag(st^2, sr^2),
        # independent of phi
        return np.diag([st * st + p.row_noise_d_m**2 * ds, sr * sr + p.row_noise_phi_rad**2 * ds])

    def measurement_noise(self, line: LineFit | None = None) -> np.ndarray:
        """R of a RANSAC line: the fixed sigmas, the fit's own covariance, and a short-segment term.

        The fit covariance treats every hit point as independent, but the points come in clumps
        (about ten per rice hill), so a line fitted to a short segment (a weed next to the scanner
        hiding the rest of the row) has a far worse angle than it claims. Its angle variance is
        therefore raised by ``(measurement_end_sigma_m / extent)^2``: the angle error of a segment
        of length ``extent`` whose two ends are each uncertain by ``measurement_end_sigma_m``.
        """
        p = self.params
        r = np.diag([p.measurement_sigma_d_m**2, p.measurement_sigma_phi_rad**2])
        if line is not None:
            if p.use_fit_covariance:
                c = np.asarray(line.covariance, dtype=float)
                if c.shape == (2, 2) and np.isfinite(c).all():
                    r = r + _symmetrize(c)
            extent = float(line.extent[1] - line.extent[0]) if line.extent is not None else 0.0
            if math.isfinite(extent) and p.measurement_end_sigma_m > 0:
                r[1, 1] += (p.measurement_end_sigma_m / max(extent, 0.1)) ** 2
        return r

    # ------------------------------------------------------------ steps

    def initialize(self, z, R: np.ndarray, t: float) -> None:
        self.x = np.array([float(z[0]), float(z[1])])
        self.P = _symmetrize(np.array(R, dtype=float))
        self.initialized = True
        self.t_meas = t
        self.t_now = max(self.t_now, t)
        self.rejections = 0
        self.dist_since_meas = 0.0

    def predict(self, dx: float, dy: float, dpsi: float) -> bool:
        """Propagate through one odometry increment. Returns False (state unchanged) on bad input."""
        try:
            dx, dy, dpsi = float(dx), float(dy), float(dpsi)
        except (TypeError, ValueError):
            logger.warning("%s: non-numeric odometry increment rejected", self.name)
            return False
        if not (math.isfinite(dx) and math.isfinite(dy) and math.isfinite(dpsi)):
            logger.warning("%s: non-finite odometry increment (%r, %r, %r) rejected", self.name, dx, dy, dpsi)
            return False
        if math.hypot(dx, dy) > self.params.max_step_m or abs(dpsi) > self.params.max_step_rad:
            logger.warning("%s: implausible odometry increment (%.3f, %.3f, %.3f) rejected", self.name, dx, dy, dpsi)
            return False
        if not self.initialized:
            return True
        Q = self.process_noise(dx, dy, dpsi)
        d, phi = float(self.x[0]), float(self.x[1])
        c, sn = math.cos(phi), math.sin(phi)
        a = dy * sn + dx * c  # F = [[1, a], [0, 1]] (jacobian())
        (p00, p01), (_p10, p11) = self.P.tolist()
        self.x = np.array([d - dy * c + dx * sn, phi - dpsi])  # motion()
        self.dist_since_meas += math.hypot(dx, dy)
        q01 = p01 + a * p11  # F P F^T + Q, written out for the 2x2 case
        self.P = np.array([[p00 + 2.0 * a * p01 + a * a * p11 + Q[0, 0], q01], [q01, p11 + Q[1, 1]]])
        return True

    def advance_time(self, t: float) -> bool:
        """Note the stamp ``t`` without a measurement (prediction-only). False if t is bad."""
        if not self._check_stamp(t):
            return False
        self.t_now = max(self.t_now, t)
        return True

    def _check_stamp(self, t: float) -> bool:
        try:
            t = float(t)
        except (TypeError, ValueError):
            logger.warning("%s: non-numeric stamp rejected", self.name)
            return False
        if not math.isfinite(t):
            logger.warning("%s: non-finite stamp %r rejected", self.name, t)
            return False
        if t < self.t_now - 1e-9:
            logger.warning("%s: stamp %.6f before the last one %.6f rejected", self.name, t, self.t_now)
            return False
        return True

    def update(self, z, t: float, R: np.ndarray | None = None, line: LineFit | None = None) -> bool:
        """Fuse a measured line ``z = [d, phi]`` at stamp ``t``. Returns whether it was accepted.

        ``R`` defaults to :meth:`measurement_noise` of ``line``. A lost or uninitialised row is
        (re-)initialised from the measurement without gating.
        """
        if not self._check_stamp(t):
            return False
        t = float(t)
        try:
            z = np.array([float(z[0]), float(z[1])])
        except (TypeError, ValueError, IndexError):
            logger.warning("%s: malformed measurement rejected", self.name)
            return False
        if not np.isfinite(z).all() or abs(z[1]) >= math.pi / 2:
            logger.warning("%s: measurement %s rejected (non-finite or |phi| >= pi/2)", self.name, z)
            return False
        R = self.measurement_noise(line) if R is None else np.asarray(R, dtype=float)
        if R.shape != (2, 2) or not np.isfinite(R).all():
            logger.warning("%s: measurement covariance rejected", self.name)
            return False
        if not self.initialized or self.lost_at(t):
            self.initialize(z, R, t)
            self.accepted += 1
            return True
        self.t_now = max(self.t_now, t)
        y = z - self.x
        S = self.P + R
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        if not (det > 0.0 and S[0, 0] > 0.0):
            logger.warning("%s: singular innovation covariance; measurement rejected", self.name)
            return False
        S_inv = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
        m2 = float(y @ S_inv @ y)
        if not m2 <= self.params.gate_mahalanobis_sq:
            self.rejections += 1
            self.gated += 1
            if self.rejections >= self.params.max_gated_rejections:
                logger.warning(
                    "%s: %d consecutive measurements gated out (m2 %.1f); re-initialising", self.name, self.rejections, m2
                )
                self.initialize(z, R, t)
                self.accepted += 1
                return True
            logger.info("%s: measurement gated out (m2 %.1f > %.1f)", self.name, m2, self.params.gate_mahalanobis_sq)
            return False
        K = self.P @ S_inv
        IK = np.eye(2) - K
        self.x = self.x + K @ y
        self.P = _symmetrize(IK @ self.P @ IK.T + K @ R @ K.T)
        self.t_meas = t
        self.rejections = 0
        self.dist_since_meas = 0.0
        self.accepted += 1
        return True

    def lost_at(self, t: float) -> bool:
        """Whether the row counts as lost at stamp ``t``."""
        if not self.initialized or not math.isfinite(self.t_meas):
            return True
        return (t - self.t_meas) > self.params.max_prediction_s or self.dist_since_meas > self.params.max_prediction_m

    def row_line(self, detected: bool = False, inliers: int = 0) -> RowLine:
        """The state as an :class:`agrinav.msgs.RowLine`."""
        return RowLine(
            distance=float(self.x[0]),
            angle=float(self.x[1]),
            covariance=self.P.reshape(4).copy(),
            detected=bool(detected),
            tracked=self.tracked,
            inliers=int(inliers),
            time_since_measurement=self.time_since_measurement,
        )


def _finite_line(line) -> bool:
    """``line.d`` and ``line.phi`` are finite numbers (what the corridor checks can judge)."""
    try:
        return math.isfinite(float(line.d)) and math.isfinite(float(line.phi))
    except (TypeError, ValueError, AttributeError):
        return False


class RowTracker:
    """Left and right :class:`RowEkf` fed by :class:`~agrinav.navigation.rows.RowDetection` s.

    Per scan: ``predict(dX, dY, dpsi)`` with the odometry since the previous scan, then
    ``update(detection, t)``. ``prior()`` gives the detector its expected lines for the next scan.
    """

    def __init__(self, params: RowTrackerParams | None = None, detector: RowDetectorParams | None = None):
        self.params = params or RowTrackerParams()
        self.detector = detector or RowDetectorParams()  # spacing and tolerances of the corridor confidence
        self.left = RowEkf(self.params, "left row")
        self.right = RowEkf(self.params, "right row")
        self.last_detection: RowDetection | None = None
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new row, or an operator's restart after a loss)."""
        self.left.reset()
        self.right.reset()
        self.last_detection = None
        self.row_width = self.params.default_row_width_m  # last measured width (m)
        self.width_measured = False  # row_width comes from an accepted pair (not the default)
        self.t_now = -math.inf
        self._support = {"left": 0.0, "right": 0.0}  # RANSAC support of each row's last accepted line
        self.accepted_now = {"left": False, "right": False}  # line of the last scan accepted by the tracker
        self.refused = {"left": 0, "right": 0}  # lines refused as inconsistent with the tracked corridor
        self.refused_since = {"left": "", "right": ""}  # why, for the last refusal since the side's last accepted line
        self.dist_since_meas = 0.0  # distance travelled since any line was accepted (m)
        self.t_last_meas = -math.inf  # stamp of the last scan with an accepted line (s)
        self.lost_reason = ""  # why the corridor is lost; "" while it is not
        self._was_lost = True
        self._step_m = 0.0  # distance of the odometry increments since the previous update (m)
        self.low_confidence_m = 0.0  # distance travelled with the corridor confidence below low_confidence (m)
        self.low_confidence_lost = False  # latched by max_low_confidence_m, cleared when the confidence recovers
        self._low_threshold = self.params.low_confidence  # this scan's: halved with one row tracked

    def predict(self, dx: float, dy: float, dpsi: float) -> bool:
        """Propagate both rows through one odometry increment (previous body frame)."""
        vals = (dx, dy, dpsi)
        try:
            ok = all(math.isfinite(float(v)) for v in vals)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            logger.warning("row tracker: bad odometry increment %r rejected", vals)
            return False
        a = self.left.predict(dx, dy, dpsi)
        b = self.right.predict(dx, dy, dpsi)
        if a and b and (self.left.initialized or self.right.initialized):
            step = math.hypot(float(dx), float(dy))
            self.dist_since_meas += step
            self._step_m += step
        return a and b

    # ------------------------------------------------------------ corridor consistency

    @property
    def offset_gate_m(self) -> float:
        """Largest accepted jump of a row line from its predicted row (m)."""
        return self.params.max_offset_jump_frac * self.detector.expected_row_spacing_m

    @property
    def width_gate_m(self) -> float:
        """Largest accepted change of the corridor width against the tracked width (m)."""
        return self.params.max_width_change_frac * self.detector.expected_row_spacing_m

    def _jump(self, ekf: RowEkf, line: LineFit) -> str:
        """'' when ``line`` is near its row's prediction, else why not (a jump toward another row). A lost
        row keeps its dead-reckoned prediction: a restart far from it is refused too (tried: a wider gate
        for lost rows let a 3 m gap's stray pair steer the tractor 17 cm off its line)."""
        if not ekf.initialized:
            return ""
        dd, da = float(line.d) - float(ekf.x[0]), float(line.phi) - float(ekf.x[1])
        if not abs(dd) <= self.offset_gate_m:
            return f"offset jump {dd:+.2f} m > {self.offset_gate_m:.2f} m"
        if not abs(da) <= self.params.max_angle_jump_rad:
            return f"angle jump {da:+.2f} rad > {self.params.max_angle_jump_rad:.2f} rad"
        return ""

    def _pair_error(self, dl: float, pl: float, dr: float, pr: float) -> tuple[float, str]:
        """How far a left/right pair is from the tracked corridor, in units of the gates (<= 1: consistent),
        and why it is not: the rows of a corridor are parallel (``max_angle_gap_rad``) and keep their
        width (``max_width_change_frac`` x spacing from the tracked width, once a pair was measured)."""
        dl, pl, dr, pr = float(dl), float(pl), float(dr), float(pr)
        gap = abs(pl - pr)
        e_gap = gap / self.params.max_angle_gap_rad
        e_w = 0.0
        if self.width_measured:
            w = centerline_from_lines(dl, pl, dr, pr)[2]
            e_w = abs(w - self.row_width) / self.width_gate_m if math.isfinite(w) else math.inf
        if not math.isfinite(e_gap):
            e_gap = math.inf
        if e_gap > 1.0:
            return max(e_gap, e_w), f"rows not parallel: {gap:.2f} rad apart > {self.params.max_angle_gap_rad:.2f} rad"
        if e_w > 1.0:
            return e_w, f"corridor width off by {e_w * self.width_gate_m:.2f} m > {self.width_gate_m:.2f} m"
        return max(e_gap, e_w), ""

    def _short_for_init(self, ekf: RowEkf, line: LineFit, t: float) -> str:
        """'' unless ``line`` would (re)initialise its row and its inliers span less than min_init_extent_m.
        A line without an extent (the ``LineFit`` default (0, 0), e.g. built by hand) is not judged."""
        if ekf.initialized and not ekf.lost_at(t):
            return ""
        ext = getattr(line, "extent", None)
        try:
            a, b = float(ext[0]), float(ext[1])
        except (TypeError, ValueError, IndexError):
            return ""
        if (a, b) == (0.0, 0.0) or not (math.isfinite(a) and math.isfinite(b)):
            return ""
        if b - a < self.params.min_init_extent_m:
            return f"{b - a:.2f} m of row is too short to (re)start a row (min {self.params.min_init_extent_m:.2f} m)"
        return ""

    def _consistent_lines(self, lines: dict, t: float) -> dict:
        """The lines of one scan that agree with the tracked corridor (see :meth:`update`). A line whose
        ``d`` or ``phi`` is not a finite number is passed on unjudged: the row EKF rejects and logs it."""
        ekfs = {"left": self.left, "right": self.right}
        cand, malformed = {}, {}
        for side, line in lines.items():
            if line is None:
                continue
            if not _finite_line(line):
                malformed[side] = line
                continue
            why = self._jump(ekfs[side], line) or self._short_for_init(ekfs[side], line, t)
            if why:
                self._refuse(side, why)
            else:
                cand[side] = line
        return {**self._pair_checked(cand, ekfs), **malformed}

    def _pair_checked(self, cand: dict, ekfs: dict) -> dict:
        """``cand`` less the lines that break the corridor's pair checks (parallel rows, width)."""

        def against_tracked(side: str) -> tuple[float, str]:
            line, other = cand[side], ekfs["right" if side == "left" else "left"]
            if not other.tracked:
                # nothing to compare with; a line of a tracked row has passed its own jump gates
                return (0.0 if ekfs[side].tracked else math.nan), ""
            if side == "left":
                return self._pair_error(line.d, line.phi, other.x[0], other.x[1])
            return self._pair_error(other.x[0], other.x[1], line.d, line.phi)

        if "left" in cand and "right" in cand:
            l, r = cand["left"], cand["right"]
            _e, why = self._pair_error(l.d, l.phi, r.d, r.phi)
            if not why:
                return cand
            # the pair disagrees: keep the line that agrees best with the other side's tracked row
            errs = {side: against_tracked(side) for side in cand}
            ok = {side: e for side, (e, w) in errs.items() if not w and math.isfinite(e)}
            # on a tie the tracked row's own line wins (it has passed its jump gates)
            keep = min(ok, key=lambda s: (ok[s], not ekfs[s].tracked)) if ok else None
            for side in list(cand):
                if side != keep:
                    self._refuse(side, why)
                    del cand[side]
            return cand
        for side in list(cand):
            _e, why = against_tracked(side)
            if why:
                self._refuse(side, why)
                del cand[side]
        return cand

    def _refuse(self, side: str, why: str) -> None:
        self.refused[side] += 1
        self.refused_since[side] = why
        logger.info("%s row line refused: %s", side, why)

    def update(self, detection: RowDetection | None, t: float) -> tuple[bool, bool]:
        """Fuse one scan's detection at stamp ``t``: (left accepted, right accepted).

        A side without a line runs prediction-only. A bad stamp (non-finite, or earlier than the
        last one) rejects the whole update and leaves the state unchanged.
        """
        try:
            tf = float(t)
        except (TypeError, ValueError):
            tf = math.nan
        if not math.isfinite(tf) or tf < self.t_now - 1e-9:
            logger.warning("row tracker: stamp %r rejected (last %.6f)", t, self.t_now)
            return False, False
        self.t_now = tf
        self.last_detection = detection
        lines = {side: (getattr(detection, side, None) if detection is not None else None) for side in ("left", "right")}
        cand = self._consistent_lines(lines, tf)
        out = []
        for ekf, side in ((self.left, "left"), (self.right, "right")):
            line = cand.get(side)
            if line is None:
                ekf.advance_time(tf)
                out.append(False)
            else:
                accepted = ekf.update((getattr(line, "d", None), getattr(line, "phi", None)), tf, line=line)
                if not accepted:
                    ekf.advance_time(tf)
                out.append(accepted)
        self.accepted_now = {"left": out[0], "right": out[1]}
        if (
            out[0]
            and out[1]
            and math.isfinite(detection.row_width)
            and detection.row_width > 0
        ):
            self.row_width = float(detection.row_width)
            self.width_measured = True
        if out[0]:
            self._support["left"] = float(detection.support_left)
            self.refused_since["left"] = ""
        if out[1]:
            self._support["right"] = float(detection.support_right)
            self.refused_since["right"] = ""
        if out[0] or out[1]:
            self.dist_since_meas = 0.0
            self.t_last_meas = tf
        conf = self.confidence() if self.centerline() is not None else 0.0
        # one tracked row is rated at most half a pair (0.5 x its support): judged against half the threshold,
        # so that following one row of sparse plants (a field edge, a missing row) is not reported lost
        one_row = self.left.tracked != self.right.tracked
        self._low_threshold = self.params.low_confidence * (0.5 if one_row else 1.0)
        if conf < self._low_threshold:
            self.low_confidence_m += self._step_m
            if self.low_confidence_m > self.params.max_low_confidence_m:
                self.low_confidence_lost = True
        else:
            self.low_confidence_m = 0.0
            self.low_confidence_lost = False
        self._step_m = 0.0
        self._note_loss(tf)
        return out[0], out[1]

    @property
    def corridor_lost(self) -> bool:
        """What ``/crop_row_state`` reports as ``lost``: no row tracked, or the confidence low for too far."""
        return self.lost or self.low_confidence_lost

    def _note_loss(self, t: float) -> None:
        """Name the reason once when the corridor becomes lost (WARNING); clear it when it is not."""
        lost = self.corridor_lost
        if not lost:
            self.lost_reason = ""
        elif not self._was_lost and (self.left.initialized or self.right.initialized):
            if self.lost:
                why = "; ".join(f"{side}: {r}" for side, r in self.refused_since.items() if r)
                self.lost_reason = (f"rows lost: no consistent row line for {self.dist_since_meas:.2f} m "
                                    f"({t - self.t_last_meas:.1f} s)" + (f", last refused {why}" if why else ""))
            else:
                self.lost_reason = (f"rows lost: corridor confidence below {self._low_threshold:.3g} "
                                    f"for {self.low_confidence_m:.2f} m"
                                    + (" (one row tracked: half of low_confidence)"
                                       if self._low_threshold < self.params.low_confidence else ""))
            logger.warning("%s", self.lost_reason)
        self._was_lost = lost

    # ------------------------------------------------------------ outputs

    def _side_line(self, ekf: RowEkf, side: str) -> RowLine:
        """``detected`` (and ``inliers``): this scan's line was ACCEPTED by the tracker; a line refused as
        inconsistent with the tracked corridor, or gated out by the row EKF, counts as not detected."""
        det = self.last_detection
        line = getattr(det, side, None) if det is not None else None
        used = line is not None and self.accepted_now[side]
        return ekf.row_line(detected=used, inliers=line.inliers if used else 0)

    def left_line(self) -> RowLine:
        return self._side_line(self.left, "left")

    def right_line(self) -> RowLine:
        return self._side_line(self.right, "right")

    def centerline(self) -> tuple[float, float, float] | None:
        """(offset, angle, width) of the tracked corridor, or None when neither row is tracked.

        Both rows tracked: the bisector (:func:`~agrinav.navigation.rows.centerline_from_lines`);
        one row: that row shifted by half the last measured width toward the corridor.
        """
        lt, rt = self.left.tracked, self.right.tracked
        if lt and rt:
            return centerline_from_lines(self.left.x[0], self.left.x[1], self.right.x[0], self.right.x[1])
        if lt:
            return float(self.left.x[0]) - 0.5 * self.row_width, float(self.left.x[1]), self.row_width
        if rt:
            return float(self.right.x[0]) + 0.5 * self.row_width, float(self.right.x[1]), self.row_width
        return None

    def prior(self) -> RowPrior | None:
        """The tracked lines as a :class:`~agrinav.navigation.rows.RowPrior` for the next scan."""
        left = (float(self.left.x[0]), float(self.left.x[1])) if self.left.tracked else None
        right = (float(self.right.x[0]), float(self.right.x[1])) if self.right.tracked else None
        if left is None and right is None:
            return None
        return RowPrior(left, right, self.row_width)

    def side_confidence(self, side: str) -> float:
        """Confidence of one tracked row: the RANSAC support of its last accepted line times
        ``ramp(sigma_d, confidence_sigma_m)``, where ``sigma_d = sqrt(P_dd)`` is the row's current
        lateral std (1 while it is below the tolerance, 0 at twice it); 0 once the row is lost.

        So a row that is measured, or predicted through a short occlusion while its predicted
        position is still good to a few centimetres, keeps its confidence; a row predicted for long
        (or after a large odometry step) loses it as its uncertainty grows.
        """
        ekf = self.left if side == "left" else self.right
        if not ekf.tracked:
            return 0.0
        sigma_d = math.sqrt(max(float(ekf.P[0, 0]), 0.0))
        return self._support[side] * ramp(sigma_d, self.params.confidence_sigma_m)

    def confidence(self) -> float:
        """Confidence in [0, 1] of the tracked corridor.

        With c_l, c_r the :meth:`side_confidence` of each row::

            c = max( sqrt(c_l c_r) * ramp(width) * ramp(angle gap),   0.5 max(c_l, c_r) )

        where width and angle gap are those of the TRACKED lines
        (:func:`~agrinav.navigation.rows.corridor_confidence`, the detector's two-row formula), and
        0.5 max(...) is the detector's rating of a corridor seen from one side. A line refused by
        the corridor checks or rejected by the row EKF's gate counts as missing: that row is predicted, and its confidence follows its
        predicted uncertainty instead of the corridor's halving at once.
        """
        c_l, c_r = self.side_confidence("left"), self.side_confidence("right")
        if c_l <= 0.0 and c_r <= 0.0:
            return 0.0
        one_sided = 0.5 * max(c_l, c_r)
        if c_l <= 0.0 or c_r <= 0.0:
            return one_sided
        (dl, pl), (dr, pr) = self.left.x, self.right.x
        _off, _ang, width = centerline_from_lines(float(dl), float(pl), float(dr), float(pr))
        return max(corridor_confidence(c_l, c_r, width, float(pl), float(pr), self.detector), one_sided)

    @property
    def lost(self) -> bool:
        """No usable corridor: neither row is tracked."""
        return not (self.left.tracked or self.right.tracked)

    def crop_row_state(self, stamp: float | None = None, frame_id: str = "base_link") -> CropRowState:
        """The tracker as an :class:`agrinav.msgs.CropRowState`.

        ``confidence`` is the tracked corridor's (:meth:`confidence`), 0 when lost; ``lost``
        (:attr:`corridor_lost`) is True when neither row is tracked or the confidence has stayed below
        ``low_confidence`` for more than ``max_low_confidence_m``; :attr:`lost_reason` says which.
        ``left/right.detected``: the row's line of this scan was accepted.
        """
        cl = self.centerline()  # None iff neither row is tracked (``lost``)
        lost = self.corridor_lost
        conf = self.confidence() if not lost else 0.0
        st = CropRowState(
            header=Header(stamp=float(self.t_now if stamp is None else stamp), frame_id=frame_id),
            left=self.left_line(),
            right=self.right_line(),
            confidence=conf,
            lost=lost,
        )
        if cl is not None:
            st.centerline_offset, st.centerline_angle, st.row_width = (float(v) for v in cl)
        return st
