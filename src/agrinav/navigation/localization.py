"""Global localization: a constant-velocity-turn-rate (CVTR) EKF fusing IMU, wheel odometry and GNSS.

State (map frame: x east, y north, REP-103/105; velocities in base_link)::

    x = [x, y, psi, v_x, v_y, psi_dot]            (6 states, the spec model)
    x = [x, y, psi, v_x, v_y, psi_dot, k]         (7 states with ``estimate_odom_scale``)

Prediction over dt (velocities and yaw rate constant, k a random walk; k = 1 in the 6-state model)::

    x   += k (v_x cos psi - v_y sin psi) dt
    y   += k (v_x sin psi + v_y cos psi) dt
    psi += psi_dot dt                               (wrapped to [-pi, pi))
    P    = F P F^T + s * Q_base(dt),   Q_base(dt) = diag(q) dt

with the analytic Jacobian F = I + G, whose only non-zero entries are::

    G[x, psi] = -k (v_x sin psi + v_y cos psi) dt  G[x, v_x] = k cos psi dt  G[x, v_y] = -k sin psi dt
    G[y, psi] =  k (v_x cos psi - v_y sin psi) dt  G[y, v_x] = k sin psi dt  G[y, v_y] =  k cos psi dt
    G[psi, psi_dot] = dt
    G[x, k] = (v_x cos psi - v_y sin psi) dt       G[y, k] = (v_x sin psi + v_y cos psi) dt   (7 states)

``s`` is the dead-reckoning inflation factor set by :meth:`CvtrEkf.set_q_scale` (the GNSS outage
bridge supplies ``1 + 0.5 t_DR``, see :mod:`agrinav.navigation.gnss`).

Measurements (z = h(x) + v, v ~ N(0, R)), processed in stamp order, each after a prediction to
its stamp::

    IMU   z = [psi, psi_dot]                       (either part may be missing)
    odom  z = [v_x, v_y(, psi_dot)]                (6 states)
          z = [v_x, v_y(, psi_dot / k)]            (7 states: v is the wheel velocity, psi_dot the ground
                                                    yaw rate; the yaw-rate part only while turning)
    GNSS  z = [x, y]                               (chi-square gated)

Update (Joseph form, valid for any gain, evaluated as a symmetric rank-2m correction)::

    nu = z - h(x)  (yaw part wrapped),  S = H P H^T + R,  K = P H^T S^-1,  x += K nu
    P  = (I - K H) P (I - K H)^T + K R K^T
       = P + K W^T + W K^T,       W = K S / 2 - P H^T

The second line is the first one expanded (no optimality of K assumed); ``a + b`` with ``b = a^T``
summed entrywise keeps P exactly symmetric in floating point.

Wheel slip. Paddy mud makes the wheels turn more than the tractor moves. With longitudinal slip s
the ground twist is (1 - s) times the wheel twist. With ``estimate_odom_scale`` the state carries
the odometry scale ``k = ground / wheel = 1 - s`` (20 % slip: k = 0.8; k > 1 is a skid) and
v_x, v_y become the WHEEL velocities, so the odometry measurement stays linear and the ground
velocity is k v (see :meth:`CvtrEkf.ground_twist`). k is observable from GNSS while moving (GNSS
sees k v, odometry v) and from the gyro while turning (gyro psi_dot, odometry psi_dot / k); during
an outage it is held (a slow random walk), so dead reckoning keeps using the learnt ground speed.
(Writing the model with ground velocities and z = v / k, or z = k' v, makes the odometry update
bilinear in two uncertain states; in development runs the EKF then biased k by a few per cent
while both were uncertain. Likewise the odometry yaw rate is fused with k only while
|psi_dot| >= ``odom_scale_min_yaw_rate_rps``: on a straight drive psi_dot / k against a noisy
psi_dot estimate biases k upwards, errors in variables. And the ground speed z = k v_x updates k only
while the wheel speed |v_x| >= ``odom_scale_min_speed_mps``: standing still, dz/dk = v_x is noise,
and over a long stop the linearised update walked k to its clamp, so that the first metres after it
were dead-reckoned at a fifth of the true speed.)

Everything here is pure: no ROS, no simulator, no wall clock. Time is the measurement stamp.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from agrinav.config import check

log = logging.getLogger("agrinav.navigation.localization")

# state indices
X, Y, PSI, VX, VY, YAW_RATE, ODOM_SCALE = range(7)
STATE_NAMES = ("x", "y", "psi", "v_x", "v_y", "psi_dot", "odom_scale")

CEP_TO_SIGMA = 1.1774  # CEP(50 %) = sqrt(2 ln 2) sigma for a circular Gaussian
UNUSED_VARIANCE = 1e6  # ROS convention for "this axis is not measured"; also the absurd-variance limit


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ====================================================================== parameters


@dataclass
class LocalizationParams:
    """Parameters of the global localization EKF (defaults: the spec's sensors, see docs/LOCALIZATION.md).

    Process noise is given as continuous-time spectral densities q; the discrete covariance over a
    prediction step dt is diag(q) dt. The measurement-noise defaults are used when a measurement
    arrives without a covariance (``R=None``; ROS: a missing covariance).
    """

    # -- process noise Q_base: spectral densities (variance growth per second)
    q_position: float = 1e-5  # x and y (m^2/s): unmodelled position motion (lateral skid, Euler error)
    q_heading: float = 1e-8  # psi (rad^2/s): unmodelled heading motion
    q_velocity_x: float = 2e-3  # v_x random walk (m^2/s^3): longitudinal acceleration
    q_velocity_y: float = 1e-4  # v_y random walk (m^2/s^3): lateral velocity (a unicycle has none)
    q_yaw_rate: float = 2e-3  # psi_dot random walk (rad^2/s^3): yaw acceleration
    q_odom_scale: float = 1e-6  # odometry scale k random walk (1/s): how fast the slip may change
    # -- initial state uncertainty (1 sigma) when no P0 is given
    init_position_std_m: float = 100.0  # x, y (m): unknown until the first GNSS fix
    init_heading_std_rad: float = math.pi  # psi (rad): unknown until the first IMU yaw
    init_velocity_std_mps: float = 1.0  # v_x, v_y (m/s)
    init_yaw_rate_std_rps: float = 0.5  # psi_dot (rad/s)
    init_odom_scale: float = 1.0  # k = ground / wheel speed at start (no slip)
    init_odom_scale_std: float = 0.3  # k (dimensionless): covers slip up to ~60 % and skids
    # -- measurement noise defaults (1 sigma), used when a measurement has no covariance
    imu_yaw_std_rad: float = 0.01  # AHRS yaw (rad): spec IMU sigma 0.01 rad
    imu_yaw_rate_std_rps: float = 0.005  # gyro z (rad/s)
    odom_velocity_std_mps: float = 0.02  # wheel-odometry v_x and v_y (m/s): spec odometry sigma
    odom_yaw_rate_std_rps: float = 0.01  # wheel-odometry yaw rate (rad/s)
    gnss_std_m: float = 0.5 / CEP_TO_SIGMA  # per axis (m): 0.5 m CEP receiver (spec) -> 0.4247 m
    # -- gates and plausibility
    gnss_gate_probability: float = 0.999  # chi-square gate on GNSS fixes (2 dof): 13.8 at 0.999
    imu_gate_probability: float = 0.0  # chi-square gate on IMU updates; 0 = off
    odom_gate_probability: float = 0.0  # chi-square gate on odometry updates; 0 = off
    use_ground_speed: bool = True  # fuse the LiDAR ground speed (/odom/lidar) when it is published
    ground_speed_std_mps: float = 0.01  # LiDAR ground speed (m/s) when the message gives no variance
    ground_speed_gate_probability: float = 0.999  # chi-square gate on ground-speed updates (1 dof); 0 = off
    max_speed_mps: float = 3.0  # plausibility: |odom speed| and fix-to-fix ground speed above this are rejected (m/s)
    max_variance: float = UNUSED_VARIANCE  # a measurement variance above this (or NaN, or <= 0) is absurd: rejected
    # -- odometry scale (wheel slip) state
    estimate_odom_scale: bool = False  # add state k (ground twist = k * wheel twist); False = the 6-state spec model
    odom_scale_min: float = 0.2  # k is clamped to [min, max] (k = 0.2: 80 % slip)
    odom_scale_max: float = 1.5  # (k > 1: the wheels skid, e.g. braking downhill)
    odom_scale_min_yaw_rate_rps: float = 0.02  # with k: odometry yaw rate fused only while |psi_dot| >= this (rad/s)
    odom_scale_min_speed_mps: float = 0.05  # with k: the ground speed updates k only while the wheel speed |v_x| >= this (m/s)
    # -- timing
    max_predict_step_s: float = 0.1  # a longer prediction is split into equal Euler steps of at most this (s)
    lag_buffer_s: float = 0.0  # measurements up to this much older than the filter time are fused by
    #                            rewinding and replaying (s); 0 = an older stamp is rejected
    # -- health (farm-ng style: converged flag + named reasons)
    health_gnss_timeout_s: float = 2.0  # "no GNSS for N s" after this long without an accepted fix (s)
    health_imu_timeout_s: float = 0.5  # "no IMU for N s" (s)
    health_odom_timeout_s: float = 0.5  # "no odometry for N s" (s)
    health_max_position_std_m: float = 1.0  # "covariance too large" above this position std (m)
    health_max_rejected_fixes: int = 3  # "GNSS fixes rejected" after this many rejections in a row
    imu_yaw_mode: str = "absolute"  # the node's use of /imu orientation: absolute = fuse its yaw (an AHRS
    #   with true heading); rate = the first accepted yaw initialises the heading, then only the gyro
    #   yaw rate (an AHRS whose yaw drifts; its first yaw must be true heading)

    def validate(self) -> None:
        check(self.imu_yaw_mode in ("absolute", "rate"), "imu_yaw_mode", "must be absolute or rate")
        check(self.ground_speed_std_mps > 0, "ground_speed_std_mps", "must be > 0")
        check(0.0 <= self.ground_speed_gate_probability < 1.0, "ground_speed_gate_probability", "must be in [0, 1)")
        for k in ("q_position", "q_heading", "q_velocity_x", "q_velocity_y", "q_yaw_rate", "q_odom_scale"):
            v = getattr(self, k)
            check(math.isfinite(v) and v >= 0, k, "must be a finite spectral density >= 0")
        for k in (
            "init_position_std_m",
            "init_heading_std_rad",
            "init_velocity_std_mps",
            "init_yaw_rate_std_rps",
            "init_odom_scale_std",
            "imu_yaw_std_rad",
            "imu_yaw_rate_std_rps",
            "odom_velocity_std_mps",
            "odom_yaw_rate_std_rps",
            "gnss_std_m",
        ):
            v = getattr(self, k)
            check(math.isfinite(v) and v > 0, k, "must be a finite standard deviation > 0")
        check(0.0 < self.gnss_gate_probability < 1.0, "gnss_gate_probability", "must be in (0, 1)")
        for k in ("imu_gate_probability", "odom_gate_probability"):
            check(0.0 <= getattr(self, k) < 1.0, k, "must be in [0, 1) (0 = no gate)")
        check(self.max_speed_mps > 0, "max_speed_mps", "must be > 0")
        check(self.max_variance > 0, "max_variance", "must be > 0")
        check(0.0 < self.odom_scale_min < 1.0 < self.odom_scale_max, "odom_scale_min", "need 0 < min < 1 < max")
        check(
            self.odom_scale_min <= self.init_odom_scale <= self.odom_scale_max,
            "init_odom_scale",
            "must be within [odom_scale_min, odom_scale_max]",
        )
        check(self.odom_scale_min_yaw_rate_rps >= 0, "odom_scale_min_yaw_rate_rps", "must be >= 0")
        check(0 <= self.odom_scale_min_speed_mps < math.inf, "odom_scale_min_speed_mps", "must be finite and >= 0")
        check(self.max_predict_step_s > 0, "max_predict_step_s", "must be > 0")
        check(self.lag_buffer_s >= 0, "lag_buffer_s", "must be >= 0 (0 = no lag buffer)")
        for k in (
            "health_gnss_timeout_s",
            "health_imu_timeout_s",
            "health_odom_timeout_s",
            "health_max_position_std_m",
        ):
            check(getattr(self, k) > 0, k, "must be > 0")
        check(self.health_max_rejected_fixes >= 1, "health_max_rejected_fixes", "must be >= 1")

    @property
    def n_states(self) -> int:
        return 7 if self.estimate_odom_scale else 6

    def q_diag(self) -> list[float]:
        """Spectral densities per state, in state order."""
        q = [self.q_position, self.q_position, self.q_heading, self.q_velocity_x, self.q_velocity_y, self.q_yaw_rate]
        if self.estimate_odom_scale:
            q.append(self.q_odom_scale)
        return q

    def initial_covariance(self) -> np.ndarray:
        s = [
            self.init_position_std_m,
            self.init_position_std_m,
            self.init_heading_std_rad,
            self.init_velocity_std_mps,
            self.init_velocity_std_mps,
            self.init_yaw_rate_std_rps,
        ]
        if self.estimate_odom_scale:
            s.append(self.init_odom_scale_std)
        return np.diag(np.square(s))


# ====================================================================== results


@dataclass(slots=True)
class GateResult:
    """Outcome of one measurement update.

    ``mahalanobis2`` = nu^T S^-1 nu (NaN when the measurement was refused before it was compared
    with the prediction); ``threshold`` the chi-square gate it was tested against (inf = no gate);
    ``reason`` says why a measurement was rejected ("" when accepted).
    """

    accepted: bool
    mahalanobis2: float = math.nan
    threshold: float = math.inf
    reason: str = ""
    innovation: Sequence[float] = ()  # nu = z - h(x) (yaw wrapped)
    innovation_covariance: Sequence[Sequence[float]] = ()  # S = H P H^T + R
    measurement_covariance: Sequence[Sequence[float]] = ()  # R as used (GNSS only)


@dataclass(frozen=True)
class FilterHealth:
    """farm-ng-style status: ``converged`` is True when there is no reason to distrust the estimate."""

    converged: bool
    reasons: tuple[str, ...] = field(default_factory=tuple)


# ====================================================================== pure model functions


def cvtr_transition(x, dt: float) -> np.ndarray:
    """f(x, dt): the CVTR prediction of a 6- or 7-element state (psi wrapped)."""
    out = np.array(x, dtype=float)
    psi, vx, vy = out[PSI], out[VX], out[VY]
    k = out[ODOM_SCALE] if out.size == 7 else 1.0
    c, s = math.cos(psi), math.sin(psi)
    out[X] += k * (vx * c - vy * s) * dt
    out[Y] += k * (vx * s + vy * c) * dt
    out[PSI] = wrap_angle(psi + out[YAW_RATE] * dt)
    return out


def cvtr_jacobian(x, dt: float) -> np.ndarray:
    """F = df/dx at x (analytic), n x n for a 6- or 7-element state."""
    n = len(x)
    psi, vx, vy = float(x[PSI]), float(x[VX]), float(x[VY])
    k = float(x[ODOM_SCALE]) if n == 7 else 1.0
    c, s = math.cos(psi), math.sin(psi)
    F = np.eye(n)
    F[X, PSI] = -k * (vx * s + vy * c) * dt
    F[X, VX] = k * c * dt
    F[X, VY] = -k * s * dt
    F[Y, PSI] = k * (vx * c - vy * s) * dt
    F[Y, VX] = k * s * dt
    F[Y, VY] = k * c * dt
    F[PSI, YAW_RATE] = dt
    if n == 7:
        F[X, ODOM_SCALE] = (vx * c - vy * s) * dt
        F[Y, ODOM_SCALE] = (vx * s + vy * c) * dt
    return F


def _propagate(x: list, P: list, dt: float, qdt: list) -> list:
    """One Euler step in place on ``x`` (list); returns the new P (list of rows) = F P F^T + diag(qdt)
    (reusing, and so overwriting, the old P's rows below psi).

    Only rows/columns x, y, psi of P change: with F = I + G, (F P)_r = P_r + sum_c G[r,c] P_c for
    r in {x, y, psi}; then the same on the columns. The 3x3 block is computed on its upper
    triangle and mirrored, the off-diagonal blocks are mirrored, so the result is exactly symmetric.
    A 7th state k scales the velocity in the position rows (see the module docstring).
    """
    psi, vx, vy = x[2], x[3], x[4]
    c, s = math.cos(psi), math.sin(psi)
    gx = vx * c - vy * s  # wheel/ground velocity in map, per unit k
    gy = vx * s + vy * c
    n = len(P)
    k = x[6] if n == 7 else 1.0
    kdt = k * dt
    x[0] += k * gx * dt
    x[1] += k * gy * dt
    x[2] = wrap_angle(psi + x[5] * dt)
    a02 = -gy * kdt
    a03 = c * kdt
    a04 = -s * kdt
    a12 = gx * kdt
    a13 = s * kdt
    a14 = c * kdt
    P0, P1, P2, P3, P4, P5 = P[0], P[1], P[2], P[3], P[4], P[5]
    # rows x, y, psi of M = F P
    M0 = [p0 + a02 * p2 + a03 * p3 + a04 * p4 for p0, p2, p3, p4 in zip(P0, P2, P3, P4)]
    M1 = [p1 + a12 * p2 + a13 * p3 + a14 * p4 for p1, p2, p3, p4 in zip(P1, P2, P3, P4)]
    M2 = [p2 + dt * p5 for p2, p5 in zip(P2, P5)]
    if n == 7:
        P6 = P[6]
        a06, a16 = gx * dt, gy * dt
        M0 = [m + a06 * p6 for m, p6 in zip(M0, P6)]
        M1 = [m + a16 * p6 for m, p6 in zip(M1, P6)]
    # columns x, y, psi of M F^T (upper triangle of the 3x3 block, then mirror)
    n00 = M0[0] + a02 * M0[2] + a03 * M0[3] + a04 * M0[4]
    n01 = M0[1] + a12 * M0[2] + a13 * M0[3] + a14 * M0[4]
    n11 = M1[1] + a12 * M1[2] + a13 * M1[3] + a14 * M1[4]
    if n == 7:
        n00 += a06 * M0[6]
        n01 += a16 * M0[6]
        n11 += a16 * M1[6]
    n02 = M0[2] + dt * M0[5]
    n12 = M1[2] + dt * M1[5]
    n22 = M2[2] + dt * M2[5]
    M0[0], M0[1], M0[2] = n00 + qdt[0], n01, n02
    M1[0], M1[1], M1[2] = n01, n11 + qdt[1], n12
    M2[0], M2[1], M2[2] = n02, n12, n22 + qdt[2]
    out = [M0, M1, M2]
    for r in range(3, n):  # rows of the velocity states are updated in place (P is not kept)
        row = P[r]
        row[0], row[1], row[2] = M0[r], M1[r], M2[r]
        row[r] += qdt[r]
        out.append(row)
    return out


def _inverse(S: list) -> list | None:
    """Inverse of a symmetric positive-definite 1x1, 2x2 or 3x3 (None if not positive definite)."""
    m = len(S)
    if m == 1:
        s = S[0][0]
        return [[1.0 / s]] if s > 0 else None
    if m == 2:
        a, b, d = S[0][0], S[0][1], S[1][1]
        det = a * d - b * b
        if not (a > 0 and det > 0):
            return None
        return [[d / det, -b / det], [-b / det, a / det]]
    if m == 3:
        (a, b, c), (_, d, e), (_, _, f) = S
        A = d * f - e * e
        B = c * e - b * f
        C = b * e - c * d
        det = a * A + b * B + c * C
        if not (a > 0 and a * d - b * b > 0 and det > 0):
            return None
        D = a * f - c * c
        E = b * c - a * e
        F = a * d - b * b
        return [[A / det, B / det, C / det], [B / det, D / det, E / det], [C / det, E / det, F / det]]
    try:
        np.linalg.cholesky(np.asarray(S))
    except np.linalg.LinAlgError:
        return None
    return np.linalg.inv(np.asarray(S)).tolist()


def _rank_update(P: list, K: list, W: list, in_place: bool = False) -> list:
    """P + K W^T + W K^T for m = len(K) gain/correction columns, exactly symmetric.

    ``in_place`` overwrites ``P`` (K and W must not alias its rows).

    Only the upper triangle is computed and mirrored (explicit loops over 28 instead of 49
    elements for n = 7 measured about 2x faster than full-matrix list comprehensions).
    """
    m = len(K)
    n = len(P)
    out = P if in_place else [r[:] for r in P]
    if m == 1:
        (K0,), (W0,) = K, W
        for i in range(n):
            k0, w0 = K0[i], W0[i]
            Pi, oi = P[i], out[i]
            for j in range(i, n):
                v = Pi[j] + (k0 * W0[j] + K0[j] * w0)
                oi[j] = v
                out[j][i] = v
        return out
    if m == 2:
        K0, K1 = K
        W0, W1 = W
        for i in range(n):
            k0, k1, w0, w1 = K0[i], K1[i], W0[i], W1[i]
            Pi, oi = P[i], out[i]
            for j in range(i, n):
                v = Pi[j] + ((k0 * W0[j] + k1 * W1[j]) + (K0[j] * w0 + K1[j] * w1))
                oi[j] = v
                out[j][i] = v
        return out
    if m == 3:
        K0, K1, K2 = K
        W0, W1, W2 = W
        for i in range(n):
            k0, k1, k2, w0, w1, w2 = K0[i], K1[i], K2[i], W0[i], W1[i], W2[i]
            Pi, oi = P[i], out[i]
            for j in range(i, n):
                v = Pi[j] + ((k0 * W0[j] + k1 * W1[j] + k2 * W2[j]) + (K0[j] * w0 + K1[j] * w1 + K2[j] * w2))
                oi[j] = v
                out[j][i] = v
        return out
    Kn, Wn = np.asarray(K), np.asarray(W)
    T = Kn.T @ Wn
    return (np.asarray(P) + (T + T.T)).tolist()


def _chi2_threshold(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof)) if probability > 0 else math.inf


# ====================================================================== the filter


class CvtrEkf:
    """The 6-state CVTR EKF (7 with the odometry-scale state). See the module docstring for the model.

    Measurements must come in stamp order (``lag_buffer_s`` relaxes this). Every ``update_*``
    returns a :class:`GateResult`; a rejected measurement leaves the filter unchanged except that
    the filter may have been predicted to its stamp. Bad input (NaN/inf values, a covariance that
    is NaN, <= 0, not positive definite or above ``max_variance``, a stamp older than the filter
    time) is rejected with a log line and changes nothing.

    ``t0=None`` starts the filter at the stamp of the first measurement. ``x0``/``P0`` default to
    zeros (k = ``init_odom_scale``) and :meth:`LocalizationParams.initial_covariance`.
    """

    def __init__(
        self,
        params: LocalizationParams | None = None,
        t0: float | None = None,
        x0=None,
        P0=None,
    ):
        self.params = p = params or LocalizationParams()
        p.validate()
        self.n = p.n_states
        self._q = p.q_diag()
        self._gate_gnss = _chi2_threshold(p.gnss_gate_probability, 2)
        self._gate_imu = {m: _chi2_threshold(p.imu_gate_probability, m) for m in (1, 2)}
        self._gate_odom = {m: _chi2_threshold(p.odom_gate_probability, m) for m in (2, 3)}
        self._gate_ground_speed = _chi2_threshold(p.ground_speed_gate_probability, 1)
        r_gnss = p.gnss_std_m**2
        self._R_gnss_default = [[r_gnss, 0.0], [0.0, r_gnss]]
        self._R_imu_default = [[p.imu_yaw_std_rad**2, 0.0], [0.0, p.imu_yaw_rate_std_rps**2]]
        sv, sw = p.odom_velocity_std_mps**2, p.odom_yaw_rate_std_rps**2
        self._R_odom_default = {2: [[sv, 0.0], [0.0, sv]], 3: [[sv, 0.0, 0.0], [0.0, sv, 0.0], [0.0, 0.0, sw]]}
        self._history: deque = deque()
        self._lag = p.lag_buffer_s
        self._noise_cache: dict = {}
        self._noise_last: dict = {}
        self._handlers = {
            "predict": self._predict_only,
            "imu": self._update_imu,
            "odom": self._update_odom,
            "ground_speed": self._update_ground_speed,
            "gnss": self._update_gnss,
            "reset_position": self._reset_position,
        }
        self.reset(t0, x0, P0)

    # ------------------------------------------------------------------ state access
    def reset(self, t: float | None = None, x0=None, P0=None) -> None:
        """(Re)initialise state, covariance, time and bookkeeping."""
        p = self.params
        n = self.n
        if x0 is None:
            x = [0.0] * n
            if n == 7:
                x[ODOM_SCALE] = p.init_odom_scale
        else:
            x = [float(v) for v in np.asarray(x0, dtype=float).reshape(-1)]
            if len(x) != n or not all(math.isfinite(v) for v in x):
                raise ValueError(f"x0 must be {n} finite numbers")
            x[PSI] = wrap_angle(x[PSI])
        P0 = p.initial_covariance() if P0 is None else np.asarray(P0, dtype=float)
        if P0.shape != (n, n) or not np.all(np.isfinite(P0)):
            raise ValueError(f"P0 must be a finite {n}x{n} matrix")
        P0 = 0.5 * (P0 + P0.T)
        if np.min(np.linalg.eigvalsh(P0)) < 0:
            raise ValueError("P0 must be positive semi-definite")
        self._x = x
        self._P = P0.tolist()
        self._t = None if t is None else float(t)
        self._q_scale = 1.0
        self.last_imu_t: float | None = None
        self.last_odom_t: float | None = None
        self.last_gnss_t: float | None = None  # last ACCEPTED fix
        self._last_fix: tuple[float, float, float, float] | None = None  # (t, x, y, trace R) of the last accepted fix
        self.consecutive_rejected_fixes = 0
        self.rejected = {"imu": 0, "odom": 0, "ground_speed": 0, "gnss": 0, "stamp": 0, "input": 0}
        self.accepted = {"imu": 0, "odom": 0, "ground_speed": 0, "gnss": 0}
        self.clamps = 0  # updates after which k was clamped to [odom_scale_min, odom_scale_max]
        self._clamped = False  # k sits at a bound now (its warning is logged once per such episode)
        self._history.clear()

    @property
    def t(self) -> float | None:
        """Filter time (s): the stamp of the last prediction/measurement."""
        return self._t

    @property
    def state(self) -> np.ndarray:
        """Copy of the state vector [x, y, psi, v_x, v_y, psi_dot(, k)]."""
        return np.array(self._x)

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the state covariance P (n x n)."""
        return np.array(self._P)

    @property
    def position_std(self) -> float:
        """1-sigma semi-major axis of the position uncertainty ellipse (m): sqrt(lambda_max(P_xy))."""
        a, b, d = self._P[0][0], self._P[0][1], self._P[1][1]
        return math.sqrt(max(0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0))

    @property
    def odom_scale(self) -> float:
        """Odometry scale k = ground / wheel speed (1.0 without the slip state); slip s = 1 - k."""
        return self._x[ODOM_SCALE] if self.n == 7 else 1.0

    def ground_twist(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground twist (v_x, v_y, psi_dot) in base_link and its 3x3 covariance.

        6 states: the state entries. 7 states: (k v_x, k v_y, psi_dot), covariance J P J^T.
        """
        x, P = self._x, np.array(self._P)
        if self.n == 6:
            idx = [VX, VY, YAW_RATE]
            return np.array([x[VX], x[VY], x[YAW_RATE]]), P[np.ix_(idx, idx)]
        k = x[ODOM_SCALE]
        J = np.zeros((3, 7))
        J[0, VX] = J[1, VY] = k
        J[0, ODOM_SCALE], J[1, ODOM_SCALE] = x[VX], x[VY]
        J[2, YAW_RATE] = 1.0
        return np.array([k * x[VX], k * x[VY], x[YAW_RATE]]), J @ P @ J.T

    @property
    def q_scale(self) -> float:
        return self._q_scale

    def set_q_scale(self, factor: float) -> None:
        """Scale Q_base by ``factor`` (>= 1) for the following predictions (dead-reckoning inflation)."""
        if not (math.isfinite(factor) and factor > 0):
            log.warning("q scale %r refused (must be finite and > 0); keeping %g", factor, self._q_scale)
            return
        self._q_scale = float(factor)

    def pose_covariance_ros(self) -> np.ndarray:
        """36-element row-major covariance over (x, y, z, roll, pitch, yaw); z/roll/pitch = 1e6 (not estimated)."""
        P = self._P
        c = np.zeros((6, 6))
        idx = (0, 1, 5)
        for i, a in enumerate((X, Y, PSI)):
            for j, b in enumerate((X, Y, PSI)):
                c[idx[i], idx[j]] = P[a][b]
        c[2, 2] = c[3, 3] = c[4, 4] = UNUSED_VARIANCE
        return c.ravel()

    def twist_covariance_ros(self) -> np.ndarray:
        """36-element covariance of the GROUND twist over (v_x, v_y, v_z, w_x, w_y, w_z); unestimated axes 1e6."""
        _, C = self.ground_twist()
        c = np.zeros((6, 6))
        idx = (0, 1, 5)
        for i in range(3):
            for j in range(3):
                c[idx[i], idx[j]] = C[i][j]
        c[2, 2] = c[3, 3] = c[4, 4] = UNUSED_VARIANCE
        return c.ravel()

    # ------------------------------------------------------------------ health
    def health(self, t: float | None = None) -> FilterHealth:
        """Converged flag plus named reasons (farm-ng style), evaluated at ``t`` (default: filter time)."""
        p = self.params
        t = self._t if t is None else t
        reasons = []
        if t is None:
            return FilterHealth(False, ("no measurement yet",))
        if self.last_gnss_t is None:
            reasons.append("not initialised: no GNSS fix accepted yet")
        elif t - self.last_gnss_t > p.health_gnss_timeout_s:
            reasons.append(f"no GNSS for {t - self.last_gnss_t:.1f} s")
        if self.last_imu_t is None or t - self.last_imu_t > p.health_imu_timeout_s:
            reasons.append("no IMU" if self.last_imu_t is None else f"no IMU for {t - self.last_imu_t:.1f} s")
        if self.last_odom_t is None or t - self.last_odom_t > p.health_odom_timeout_s:
            reasons.append(
                "no odometry" if self.last_odom_t is None else f"no odometry for {t - self.last_odom_t:.1f} s"
            )
        std = self.position_std
        if std > p.health_max_position_std_m:
            reasons.append(f"covariance too large: position std {std:.2f} m > {p.health_max_position_std_m:g} m")
        if self.consecutive_rejected_fixes >= p.health_max_rejected_fixes:
            reasons.append(f"GNSS fixes rejected: {self.consecutive_rejected_fixes} in a row")
        return FilterHealth(not reasons, tuple(reasons))

    # ------------------------------------------------------------------ time
    def _check_stamp(self, t: float, what: str) -> str:
        """'ok', 'first' (filter has no time yet) or 'late'/'bad' (rejected and logged here)."""
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            self.rejected["input"] += 1
            log.warning("%s rejected: non-finite stamp %r", what, t)
            return "bad"
        if self._t is None:
            return "first"
        if t < self._t:
            return "late"
        return "ok"

    def _predict_to(self, t: float) -> None:
        if self._t is None:
            self._t = t
            return
        dt = t - self._t
        if dt <= 0.0:
            return
        max_step = self.params.max_predict_step_s
        steps = 1 if dt <= max_step else math.ceil(dt / max_step - 1e-9)
        h = dt / steps
        hs = h * self._q_scale
        qdt = [q * hs for q in self._q]
        x, P = self._x, self._P
        for _ in range(steps):
            P = _propagate(x, P, h, qdt)
        self._P = P
        self._t = t

    def predict(self, t: float) -> bool:
        """Predict to stamp ``t``. An older stamp is rejected (logged) and nothing changes."""
        return self._dispatch("predict", t, ()).accepted

    # ------------------------------------------------------------------ dispatch, lag buffer
    def _dispatch(self, kind: str, t: float, args: tuple) -> GateResult:
        try:
            fast = self._t is not None and not self._lag and t >= self._t and math.isfinite(t)
        except TypeError:
            fast = False
        if fast:  # the common case: a new stamp, no lag buffer
            return self._handlers[kind](t, *args)
        status = self._check_stamp(t, kind)
        if status == "bad":
            return GateResult(False, reason="non-finite stamp")
        if status == "late":
            if self._lag and t >= self._t - self._lag and self._can_rewind(t):
                return self._insert_late(kind, t, args)
            self.rejected["stamp"] += 1
            log.warning(
                "%s at t=%.3f rejected: older than the filter time %.3f (by %.3f s)", kind, t, self._t, self._t - t
            )
            return GateResult(False, reason="stamp older than filter time")
        return self._run(kind, t, args, record=True)

    def _snapshot(self) -> tuple:
        return (
            self._t,
            self._x[:],
            [r[:] for r in self._P],
            self._q_scale,
            self.last_imu_t,
            self.last_odom_t,
            self.last_gnss_t,
            self._last_fix,
            self.consecutive_rejected_fixes,
            dict(self.rejected),
            dict(self.accepted),
        )

    def _restore(self, s: tuple) -> None:
        (
            self._t,
            x,
            P,
            self._q_scale,
            self.last_imu_t,
            self.last_odom_t,
            self.last_gnss_t,
            self._last_fix,
            self.consecutive_rejected_fixes,
            rejected,
            accepted,
        ) = s
        self._x = x[:]
        self._P = [r[:] for r in P]
        self.rejected = dict(rejected)
        self.accepted = dict(accepted)

    def _run(self, kind: str, t: float, args: tuple, record: bool) -> GateResult:
        if record and self._lag:
            self._history.append((t, kind, args, self._q_scale, self._snapshot()))
            horizon = t - self._lag
            while len(self._history) > 1 and self._history[1][0] < horizon:
                self._history.popleft()
        return self._handlers[kind](t, *args)

    def _predict_only(self, t: float) -> GateResult:
        self._predict_to(t)
        return GateResult(True)

    def _can_rewind(self, t: float) -> bool:
        return bool(self._history) and self._history[0][0] <= t

    def _insert_late(self, kind: str, t: float, args: tuple) -> GateResult:
        """Rewind to the last snapshot at or before ``t``, fuse the late measurement, replay the rest."""
        hist = list(self._history)
        i = next(k for k in range(len(hist)) if hist[k][0] > t)  # first entry after t (exists: t < filter time)
        later = hist[i:]
        self._restore(later[0][4])
        self._history = deque(hist[:i])
        q_now = self._q_scale
        result = self._run(kind, t, args, record=True)
        for tt, kk, aa, qs, _ in later:
            self._q_scale = qs
            self._run(kk, tt, aa, record=True)
        self._q_scale = q_now if not later else later[-1][3]
        log.debug("%s at t=%.3f fused from the lag buffer (%d replayed)", kind, t, len(later))
        return result

    # ------------------------------------------------------------------ noise checks
    def _noise(self, R, defaults: list, what: str) -> list | None:
        """R as a list of rows (validated, cached by value); see :meth:`_check_noise`."""
        if R is None:
            return defaults
        last = self._noise_last.get(what)
        if last is not None and last[0] is R and type(R) is list and last[1] == R:  # same object, unchanged
            return last[2]
        try:
            key = (what, R.tobytes(), R.shape) if isinstance(R, np.ndarray) else (what, tuple(map(tuple, R)))
        except TypeError:  # a flat vector of variances, or junk
            try:
                key = (what, tuple(R))
            except TypeError:
                key = None
        hit = self._noise_cache.get(key) if key is not None else None
        if hit is not None:
            if type(R) is list:
                self._noise_last[what] = (R, [r[:] if isinstance(r, list) else r for r in R], hit)
            return hit
        out = self._check_noise(R, defaults, what)
        if out is not None and key is not None:
            if len(self._noise_cache) > 256:
                self._noise_cache.clear()
            self._noise_cache[key] = out
            if type(R) is list:
                self._noise_last[what] = (R, [r[:] if isinstance(r, list) else r for r in R], out)
        return out

    def _check_noise(self, R, defaults: list, what: str) -> list | None:
        m = len(defaults)
        if R is None:
            return [row[:] for row in defaults]
        if isinstance(R, np.ndarray):
            R = R.tolist()
        try:
            if len(R) == m and all(not hasattr(v, "__len__") for v in R):  # a vector of variances
                Rl = [[float(R[a]) if a == b else 0.0 for b in range(m)] for a in range(m)]
            else:
                Rl = [[float(v) for v in row] for row in R]
                if len(Rl) != m or any(len(row) != m for row in Rl):
                    raise ValueError
        except (TypeError, ValueError):
            log.warning("%s rejected: covariance %r is not a %dx%d matrix", what, R, m, m)
            return None
        flat = [v for row in Rl for v in row]
        if not all(math.isfinite(v) for v in flat):
            log.warning("%s rejected: covariance has NaN/inf", what)
            return None
        if not any(flat):
            return [row[:] for row in defaults]
        diag = [Rl[a][a] for a in range(m)]
        if any(not (0.0 < v <= self.params.max_variance) for v in diag):
            log.warning("%s rejected: absurd variance %s (must be in (0, %g])", what, diag, self.params.max_variance)
            return None
        for a in range(m):
            for b in range(a + 1, m):
                Rl[a][b] = Rl[b][a] = 0.5 * (Rl[a][b] + Rl[b][a])
        if _inverse(Rl) is None:
            log.warning("%s rejected: covariance is not positive definite", what)
            return None
        return Rl

    def _finite(self, values: tuple, what: str) -> tuple | None:
        """The values as floats, or None (logged) when one is missing, non-numeric, NaN or inf."""
        try:
            out = tuple(map(float, values))
            ok = all(map(math.isfinite, out))
        except (TypeError, ValueError):
            ok = False
        if ok:
            return out
        self.rejected["input"] += 1
        log.warning("%s rejected: non-finite value in %r", what, values)
        return None

    # ------------------------------------------------------------------ generic update
    def _innovation(self, H, nu: list, R: list):
        """(P H^T columns, S, S^-1, d2). ``H``: a tuple of state indices (a selector) or a list of
        sparse rows [(index, coeff), ...]; R is symmetric (checked by :meth:`_noise`)."""
        P = self._P
        m = len(H)
        if isinstance(H, tuple):  # selector: P H^T columns are rows of the symmetric P
            PH = [P[i] for i in H]
            if m == 2:
                i, j = H
                s00 = P[i][i] + R[0][0]
                s01 = P[i][j] + R[0][1]
                s11 = P[j][j] + R[1][1]
                S = [[s00, s01], [s01, s11]]
                det = s00 * s11 - s01 * s01
                if not (s00 > 0 and det > 0):
                    return PH, S, None, math.inf
                Si = [[s11 / det, -s01 / det], [-s01 / det, s00 / det]]
                n0, n1 = nu
                return PH, S, Si, (s11 * n0 * n0 - 2.0 * s01 * n0 * n1 + s00 * n1 * n1) / det
            S = [[P[i][j] + R[a][b] for b, j in enumerate(H)] for a, i in enumerate(H)]
        else:
            PH = []
            for row in H:
                col = [0.0] * self.n
                for i, c in row:
                    col = [u + c * w for u, w in zip(col, P[i])]
                PH.append(col)
            S = [[0.0] * m for _ in range(m)]
            for a in range(m):
                for b in range(a, m):
                    S[a][b] = S[b][a] = sum(c * PH[a][i] for i, c in H[b]) + R[a][b]
        Si = _inverse(S)
        if Si is None:
            return PH, S, None, math.inf
        d2 = sum(nu[a] * Si[a][b] * nu[b] for a in range(m) for b in range(m))
        return PH, S, Si, d2

    def _apply(self, PH: list, S: list, Si: list, nu: list) -> None:
        """x += K nu;  P = P + K W^T + W K^T (Joseph form, see module docstring)."""
        m = len(PH)
        if m == 2:
            (a, b), (_, d) = Si
            P0, P1 = PH
            n0, n1 = nu
            h00, h01, h11 = 0.5 * S[0][0], 0.5 * S[0][1], 0.5 * S[1][1]
            K0, K1, W0, W1 = [], [], [], []
            x = self._x
            for r, (p, q) in enumerate(zip(P0, P1)):  # K = P H^T S^-1, W = K S / 2 - P H^T, x += K nu
                k0 = p * a + q * b
                k1 = p * b + q * d
                K0.append(k0)
                K1.append(k1)
                W0.append(k0 * h00 + k1 * h01 - p)
                W1.append(k0 * h01 + k1 * h11 - q)
                x[r] += k0 * n0 + k1 * n1
            K, W = (K0, K1), (W0, W1)
        elif m == 3:
            P0, P1, P2 = PH
            K = [[p * Si[0][a] + q * Si[1][a] + u * Si[2][a] for p, q, u in zip(P0, P1, P2)] for a in range(3)]
            K0, K1, K2 = K
            n0, n1, n2 = nu
            self._x = [xk + k0 * n0 + k1 * n1 + k2 * n2 for xk, k0, k1, k2 in zip(self._x, K0, K1, K2)]
            W = [
                [0.5 * (k0 * S[0][a] + k1 * S[1][a] + k2 * S[2][a]) - p for k0, k1, k2, p in zip(K0, K1, K2, PH[a])]
                for a in range(3)
            ]
        else:
            K = [[sum(PH[b][r] * Si[b][a] for b in range(m)) for r in range(self.n)] for a in range(m)]
            self._x = [xk + sum(K[a][r] * nu[a] for a in range(m)) for r, xk in enumerate(self._x)]
            W = [
                [0.5 * sum(K[b][r] * S[b][a] for b in range(m)) - PH[a][r] for r in range(self.n)] for a in range(m)
            ]
        self._P = _rank_update(self._P, K, W, in_place=True)  # K, W are fresh lists, not rows of P
        self._x[PSI] = wrap_angle(self._x[PSI])
        if self.n == 7:
            k = self._x[ODOM_SCALE]
            lo, hi = self.params.odom_scale_min, self.params.odom_scale_max
            if not lo <= k <= hi:
                self.clamps += 1
                if not self._clamped:  # once per episode at the bound, not once per update
                    log.warning("odometry scale %.3f clamped to [%g, %g] (logged again once it has left the bound; "
                                "count in .clamps)", k, lo, hi)
                self._clamped = True
                self._x[ODOM_SCALE] = min(max(k, lo), hi)
            else:
                self._clamped = False

    # ------------------------------------------------------------------ IMU
    def update_imu(self, t: float, yaw: float | None, yaw_rate: float | None, R=None) -> GateResult:
        """Fuse an IMU sample: absolute yaw (rad, map/ENU) and/or yaw rate (rad/s).

        ``R``: 2x2 (or 2-vector of variances) over (yaw, yaw_rate); None = defaults. With one part
        None only the other is used (R then still 2x2; its diagonal entry is taken).
        """
        return self._dispatch("imu", t, (yaw, yaw_rate, R))

    def _update_imu(self, t, yaw, yaw_rate, R) -> GateResult:
        if yaw is None and yaw_rate is None:
            return GateResult(False, reason="empty IMU measurement")
        if yaw is not None and yaw_rate is not None:
            keep = (0, 1)
            vals = self._finite((yaw, yaw_rate), "IMU")
        else:
            keep = (0,) if yaw is not None else (1,)
            vals = self._finite((yaw,) if yaw is not None else (yaw_rate,), "IMU")
        if vals is None:
            return GateResult(False, reason="non-finite measurement")
        yaw = vals[0] if yaw is not None else None
        yaw_rate = vals[-1] if yaw_rate is not None else None
        Rl = self._noise(R, self._R_imu_default, "IMU")
        if Rl is None:
            self.rejected["input"] += 1
            return GateResult(False, reason="absurd covariance")
        self._predict_to(t)
        x = self._x
        H, nu = [], []
        if yaw is not None:
            H.append(PSI)
            nu.append(wrap_angle(yaw - x[PSI]))
        if yaw_rate is not None:
            H.append(YAW_RATE)
            nu.append(yaw_rate - x[YAW_RATE])
        Rm = Rl if len(keep) == 2 else [[Rl[keep[0]][keep[0]]]]
        res = self._gated_update(tuple(H), nu, Rm, self._gate_imu[len(H)], "imu")
        if res.accepted:
            self.last_imu_t = t
        return res

    # ------------------------------------------------------------------ odometry
    def update_odom(self, t: float, v_x: float, v_y: float, yaw_rate: float | None = None, R=None) -> GateResult:
        """Fuse a wheel-odometry twist in base_link: v_x, v_y (m/s) and optionally the yaw rate (rad/s).

        ``R``: 2x2 over (v_x, v_y) or 3x3 over (v_x, v_y, yaw_rate); None = defaults. With the
        odometry-scale state v_x, v_y are the wheel velocities (z = v) and z_yaw_rate = psi_dot / k.
        """
        return self._dispatch("odom", t, (v_x, v_y, yaw_rate, R))

    def _update_odom(self, t, v_x, v_y, yaw_rate, R) -> GateResult:
        vals = self._finite((v_x, v_y) if yaw_rate is None else (v_x, v_y, yaw_rate), "odometry")
        if vals is None:
            return GateResult(False, reason="non-finite measurement")
        v_x, v_y = vals[0], vals[1]
        p = self.params
        m = len(vals)
        Rl = self._noise(R, self._R_odom_default[m], "odometry")
        if Rl is None:
            self.rejected["input"] += 1
            return GateResult(False, reason="absurd covariance")
        speed = math.hypot(v_x, v_y)
        if speed > p.max_speed_mps:
            self.rejected["odom"] += 1
            log.warning("odometry at t=%.3f rejected: speed %.2f m/s above max_speed_mps", t, speed)
            return GateResult(False, reason="implausible speed")
        self._predict_to(t)
        x = self._x
        idx = (VX, VY, YAW_RATE)[:m]
        if self.n == 7 and m == 3 and abs(x[YAW_RATE]) < p.odom_scale_min_yaw_rate_rps:
            # not turning: psi_dot / k carries no information on k, and fusing it biases k upwards
            # (errors in variables: a noisy psi_dot estimate against an odometry rate of ~0)
            m, idx, vals = 2, idx[:2], vals[:2]
            Rl = [Rl[0][:2], Rl[1][:2]]
        if self.n == 7 and m == 3:
            # wheel velocities are states (linear); the wheel yaw rate is the ground yaw rate / k
            k = x[ODOM_SCALE]
            H = [[(VX, 1.0)], [(VY, 1.0)], [(YAW_RATE, 1.0 / k), (ODOM_SCALE, -x[YAW_RATE] / (k * k))]]
            nu = [vals[0] - x[VX], vals[1] - x[VY], vals[2] - x[YAW_RATE] / k]
        else:
            H = idx
            nu = [z - x[i] for z, i in zip(vals, idx)]
        res = self._gated_update(H, nu, Rl, self._gate_odom[m], "odom")
        if res.accepted:
            self.last_odom_t = t
        return res

    # ------------------------------------------------------------------ ground speed (LiDAR)
    def update_ground_speed(self, t: float, speed: float, variance: float | None = None) -> GateResult:
        """Fuse a forward GROUND speed (m/s) measured without the wheels, e.g. by LiDAR odometry.

        Unlike wheel odometry it is not affected by slip: with the odometry-scale state the model
        is z = k v_x (v_x is the wheel velocity, k = ground / wheel), so together with the wheels'
        z = v_x it makes k observable without GNSS; in the 6-state model z = v_x.
        ``variance`` (m^2/s^2) defaults to ``ground_speed_std_mps``^2.
        """
        return self._dispatch("ground_speed", t, (speed, variance))

    def _update_ground_speed(self, t, speed, variance) -> GateResult:
        vals = self._finite((speed,), "ground speed")
        if vals is None:
            return GateResult(False, reason="non-finite measurement")
        p = self.params
        var = p.ground_speed_std_mps**2 if variance is None else variance
        Rl = self._noise([[var]], [[p.ground_speed_std_mps**2]], "ground_speed")
        if Rl is None:
            self.rejected["input"] += 1
            return GateResult(False, reason="absurd covariance")
        if abs(vals[0]) > p.max_speed_mps:
            self.rejected["ground_speed"] += 1
            log.warning("ground speed at t=%.3f rejected: %.2f m/s above max_speed_mps", t, vals[0])
            return GateResult(False, reason="implausible speed")
        self._predict_to(t)
        x = self._x
        if self.n == 7:
            k = x[ODOM_SCALE]
            # standing or creeping, z = k v_x says nothing about k (dz/dk = v_x ~ 0), yet the linearised
            # update keeps pulling k towards z / v_x of a v_x that is noise: then it updates v_x alone
            H = ([[(VX, k), (ODOM_SCALE, x[VX])]] if abs(x[VX]) >= p.odom_scale_min_speed_mps else [[(VX, k)]])
            nu = [vals[0] - k * x[VX]]
        else:
            H = [[(VX, 1.0)]]
            nu = [vals[0] - x[VX]]
        return self._gated_update(H, nu, Rl, self._gate_ground_speed, "ground_speed")

    # ------------------------------------------------------------------ GNSS
    def update_gnss(self, t: float, x: float, y: float, R=None, gate: bool = True) -> GateResult:
        """Fuse a GNSS fix already converted to the map frame (x east, y north, m).

        ``R``: 2x2 ENU position covariance (m^2); None = ``gnss_std_m``. With ``gate`` the fix must
        pass the chi-square test nu^T S^-1 nu <= chi2.ppf(gnss_gate_probability, 2) and the
        max-speed plausibility test against the last accepted fix.
        """
        return self._dispatch("gnss", t, (x, y, R, gate, False))

    def check_gnss(self, t: float, x: float, y: float, R=None) -> GateResult:
        """Predict to ``t`` and evaluate a fix exactly as :meth:`update_gnss` would, without fusing it."""
        return self._dispatch("gnss", t, (x, y, R, True, True))

    def _update_gnss(self, t, fx, fy, R, gate, dry_run) -> GateResult:
        vals = self._finite((fx, fy), "GNSS fix")
        if vals is None:
            if not dry_run:
                self._count_fix(False)
            return GateResult(False, reason="non-finite measurement")
        fx, fy = vals
        Rl = self._noise(R, self._R_gnss_default, "GNSS fix")
        if Rl is None:
            self.rejected["input"] += 1
            if not dry_run:
                self._count_fix(False)
            return GateResult(False, reason="absurd covariance")
        self._predict_to(t)
        x = self._x
        H = (X, Y)
        nu = [fx - x[X], fy - x[Y]]
        PH, S, Si, d2 = self._innovation(H, nu, Rl)
        thr = self._gate_gnss if gate else math.inf
        info = dict(
            innovation=tuple(nu),
            innovation_covariance=tuple(tuple(r) for r in S),
            measurement_covariance=tuple(tuple(r) for r in Rl),
        )
        reason = ""
        if Si is None:
            reason = "innovation covariance not positive definite"
        elif d2 > thr:
            reason = f"chi-square gate: d2 {d2:.1f} > {thr:.1f}"
        elif gate and self._last_fix is not None:
            t0, x0, y0, tr0 = self._last_fix
            dt = t - t0
            if dt > 0:
                allowance = 3.0 * math.sqrt(tr0 + Rl[0][0] + Rl[1][1])  # 3 sigma of the fix-to-fix noise
                speed = max(0.0, math.hypot(fx - x0, fy - y0) - allowance) / dt
                if speed > self.params.max_speed_mps:
                    reason = f"implausible speed {speed:.1f} m/s from the last accepted fix"
        if dry_run:
            return GateResult(not reason, d2, thr, reason, **info)
        if reason:
            self.rejected["gnss"] += 1
            self._count_fix(False)
            log.info("GNSS fix at t=%.3f rejected: %s", t, reason)
            return GateResult(False, d2, thr, reason, **info)
        self._apply(PH, S, Si, nu)
        self.accepted["gnss"] += 1
        self._count_fix(True)
        self.last_gnss_t = t
        self._last_fix = (t, fx, fy, Rl[0][0] + Rl[1][1])
        return GateResult(True, d2, thr, "", **info)

    def _count_fix(self, accepted: bool) -> None:
        self.consecutive_rejected_fixes = 0 if accepted else self.consecutive_rejected_fixes + 1

    def reject_fix(self, t: float, reason: str) -> None:
        """Count a fix that a caller (the outage bridge) decided not to fuse after :meth:`check_gnss`."""
        self.rejected["gnss"] += 1
        self._count_fix(False)
        log.info("GNSS fix at t=%.3f not fused: %s", t, reason)

    def reset_position(self, t: float, x: float, y: float, R=None) -> GateResult:
        """Re-initialise the position to a fix (x, y) with covariance R, dropping its correlations.

        Used by the outage bridge when several mutually-consistent fixes are all rejected by the
        gate (the filter, not the receiver, is wrong). Velocity, heading and k are kept.
        """
        return self._dispatch("reset_position", t, (x, y, R))

    def _reset_position(self, t, fx, fy, R) -> GateResult:
        vals = self._finite((fx, fy), "position reset")
        if vals is None:
            return GateResult(False, reason="non-finite measurement")
        fx, fy = vals
        Rl = self._noise(R, self._R_gnss_default, "position reset")
        if Rl is None:
            return GateResult(False, reason="absurd covariance")
        self._predict_to(t)
        P = self._P
        for i in (X, Y):
            for j in range(self.n):
                P[i][j] = 0.0
                P[j][i] = 0.0
        P[X][X], P[X][Y], P[Y][X], P[Y][Y] = Rl[0][0], Rl[0][1], Rl[1][0], Rl[1][1]
        self._x[X], self._x[Y] = float(fx), float(fy)
        self.last_gnss_t = t
        self._last_fix = (t, fx, fy, Rl[0][0] + Rl[1][1])
        self.consecutive_rejected_fixes = 0
        log.warning("position reset to the GNSS fix (%.2f, %.2f) at t=%.3f", fx, fy, t)
        return GateResult(True, reason="position reset")

    # ------------------------------------------------------------------ gated update
    def _gated_update(self, H, nu, R, threshold, sensor: str) -> GateResult:
        PH, S, Si, d2 = self._innovation(H, nu, R)
        if Si is None:
            self.rejected[sensor] += 1
            log.warning("%s update rejected: innovation covariance not positive definite", sensor)
            return GateResult(False, d2, threshold, "innovation covariance not positive definite", nu, S)
        if d2 > threshold:
            self.rejected[sensor] += 1
            log.info("%s update rejected by the gate: d2 %.1f > %.1f", sensor, d2, threshold)
            return GateResult(False, d2, threshold, f"chi-square gate: d2 {d2:.1f} > {threshold:.1f}", nu, S)
        self._apply(PH, S, Si, nu)
        self.accepted[sensor] += 1
        return GateResult(True, d2, threshold, "", nu, S)


# ====================================================================== message covariance helpers


def _diag_or_none(cov, index: int) -> float | None:
    """cov[index] of a flattened ROS covariance, or None when missing (-1 sentinel, zeros, absent)."""
    if cov is None:
        return None
    if getattr(cov, "ndim", 1) != 1:
        cov = np.asarray(cov, dtype=float).reshape(-1)
    if len(cov) <= index:
        return None
    first, value = float(cov[0]), float(cov[index])
    if first == -1.0:
        return None
    if value == 0.0 and not np.any(np.asarray(cov, dtype=float)):  # all zeros: not provided
        return None
    return value


def imu_noise(params: LocalizationParams, orientation_covariance, angular_velocity_covariance) -> list:
    """2x2 R over (yaw, yaw_rate) from sensor_msgs/Imu covariances (9-element, row-major).

    A missing covariance (first element -1, or all zeros) is replaced by the parameter default;
    a present one is passed through unchanged (the filter rejects an absurd one).
    """
    vy = _diag_or_none(orientation_covariance, 8)
    vr = _diag_or_none(angular_velocity_covariance, 8)
    vy = params.imu_yaw_std_rad**2 if vy is None else vy
    vr = params.imu_yaw_rate_std_rps**2 if vr is None else vr
    return [[vy, 0.0], [0.0, vr]]


def odom_noise(params: LocalizationParams, twist_covariance, with_yaw_rate: bool) -> list:
    """2x2 (v_x, v_y) or 3x3 (v_x, v_y, yaw_rate) R from a nav_msgs/Odometry twist covariance (36)."""
    idx = (0, 7, 35) if with_yaw_rate else (0, 7)
    dflt = (params.odom_velocity_std_mps**2, params.odom_velocity_std_mps**2, params.odom_yaw_rate_std_rps**2)
    out = []
    for k, i in enumerate(idx):
        v = _diag_or_none(twist_covariance, i)
        out.append(dflt[k] if v is None else v)
    return np.diag(out).tolist()


def gnss_noise(params: LocalizationParams, position_covariance, covariance_type: int) -> list:
    """2x2 ENU (east, north) R from a sensor_msgs/NavSatFix covariance (9, row-major, ENU).

    COVARIANCE_TYPE_UNKNOWN (0) or an all-zero covariance -> ``gnss_std_m``; DIAGONAL_KNOWN (2)
    uses the diagonal; APPROXIMATED (1) and KNOWN (3) use the full horizontal block.
    """
    c = None if position_covariance is None else np.asarray(position_covariance, dtype=float).reshape(-1)
    if covariance_type == 0 or c is None or c.size < 5 or not np.any(c):
        v = params.gnss_std_m**2
        return [[v, 0.0], [0.0, v]]
    if covariance_type == 2:
        return [[float(c[0]), 0.0], [0.0, float(c[4])]]
    return [[float(c[0]), float(c[1])], [float(c[3]), float(c[4])]]
