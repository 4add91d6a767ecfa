"""Row centerline and pure-pursuit row following (spec: "Row Centerline + Pure Pursuit").

Geometry (base_link, REP-103): the corridor centerline is the line of points p with n . p = c,
n = (-sin a, cos a), where c is the signed distance from base_link to the centerline (+ left) and
a its direction relative to the vehicle heading. The vehicle's lateral offset from the centerline is
therefore e = -c (+ = vehicle left of the centerline) and its heading error is -a.

Pure pursuit (Coulter 1992): the goal point is the point on the centerline at distance L (the
look-ahead) from base_link,

    g = c n + s t,   t = (cos a, sin a),   s = sqrt(L^2 - c^2)   (s = 0 if |c| >= L),

and the commanded path curvature is kappa = 2 g_y / L^2, so omega = v kappa. The look-ahead grows
with speed like Nav2's Regulated Pure Pursuit: L = clip(lookahead_time_s * v, min, max).

Safety: the controller outputs zero velocity when the rows are lost for longer than
``row_lost_timeout_s``, when no row state arrived for that long (stale), or when the localization is
invalid (see :func:`localization_valid`). It never turns a stale input into motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agrinav.config import check


@dataclass
class ControllerParams:
    """Pure pursuit on the row centreline (Nav2 Regulated Pure Pursuit's look-ahead) and the stop rules:
    zero /cmd_vel while the rows are lost or the localization is invalid."""

    speed_mps: float = 0.33  # cruise speed in lane following (the spec's nominal 0.33 m/s)
    lookahead_time_s: float = 3.0  # look-ahead distance = this x speed, clipped below
    min_lookahead_m: float = 0.6  # shortest look-ahead distance (m; Nav2 RPP's default look-ahead)
    max_lookahead_m: float = 2.0  # longest look-ahead distance (m)
    max_yaw_rate_rps: float = 0.4  # |omega| limit
    row_lost_timeout_s: float = 0.5  # stop when rows are lost (or no row state) for longer than this
    min_confidence: float = 0.3  # a row state below this confidence counts as lost
    max_position_std_m: float = 3.0  # localization with a larger 1-sigma position error is invalid
    pose_timeout_s: float = 0.5  # localization older than this is invalid
    require_localization: bool = True  # stop when the localization is invalid
    slow_down_confidence: float = 0.6  # below this confidence the speed is scaled down linearly

    def validate(self) -> None:
        check(self.speed_mps >= 0.0, "speed_mps", "must be >= 0")
        check(self.lookahead_time_s > 0.0, "lookahead_time_s", "must be > 0")
        check(0.0 < self.min_lookahead_m <= self.max_lookahead_m, "min_lookahead_m",
              "must be > 0 and <= max_lookahead_m")
        check(self.max_yaw_rate_rps > 0.0, "max_yaw_rate_rps", "must be > 0")
        check(self.row_lost_timeout_s >= 0.0, "row_lost_timeout_s", "must be >= 0")
        check(0.0 <= self.min_confidence <= 1.0, "min_confidence", "must be in [0, 1]")
        check(self.max_position_std_m > 0.0, "max_position_std_m", "must be > 0")
        check(self.pose_timeout_s > 0.0, "pose_timeout_s", "must be > 0")
        check(self.min_confidence <= self.slow_down_confidence <= 1.0, "slow_down_confidence",
              "must be in [min_confidence, 1]")


def centerline_errors(centerline_offset: float, centerline_angle: float) -> tuple[float, float]:
    """(lateral offset e, heading error) of the vehicle relative to the centerline: (-c, -a)."""
    return -centerline_offset, -centerline_angle


def lookahead_distance(speed: float, p: ControllerParams) -> float:
    return min(max(p.lookahead_time_s * abs(speed), p.min_lookahead_m), p.max_lookahead_m)


def pure_pursuit_curvature(centerline_offset: float, centerline_angle: float, lookahead: float) -> float:
    """Curvature 2 g_y / L^2 towards the look-ahead point on the centerline (see module docstring)."""
    c, a = centerline_offset, centerline_angle
    s = math.sqrt(max(lookahead * lookahead - c * c, 0.0))
    g_y = c * math.cos(a) + s * math.sin(a)
    return 2.0 * g_y / (lookahead * lookahead)


@dataclass(frozen=True)
class Command:
    v: float
    w: float
    reason: str  # "following", "rows lost", "localization invalid", ...


def localization_valid(pose_age_s: float, position_std_m: float, p: ControllerParams) -> tuple[bool, str]:
    """A pose is valid when it is recent and its 1-sigma position error is finite and small."""
    if not math.isfinite(pose_age_s) or pose_age_s > p.pose_timeout_s:
        return False, f"no localization for {pose_age_s:.2f} s"
    if not math.isfinite(position_std_m) or position_std_m > p.max_position_std_m:
        return False, f"position std {position_std_m:.2f} m above {p.max_position_std_m:.2f} m"
    return True, "ok"


def reason_key(reason: str) -> str:
    """A command's reason without its details in parentheses: ``stop: rows lost (no usable ...)`` ->
    ``stop: rows lost`` (what ``safety.stop_reasons`` counts and what a new stop episode is told by)."""
    return reason.split(" (")[0]


def rows_lost_reason(rows_ok_age_s: float, confidence: float | None, p: ControllerParams) -> str:
    """``stop: rows lost (...)``: how long no usable row state came, and the last confidence against
    ``min_confidence`` (the text before " (" is the reason's key in ``safety.stop_reasons``)."""
    age = (f"no usable row state for {rows_ok_age_s:.2f} s > {p.row_lost_timeout_s:g} s"
           if math.isfinite(rows_ok_age_s) else "no usable row state yet")
    conf = (f"; confidence {confidence:.2f}, usable from {p.min_confidence:g}"
            if confidence is not None and math.isfinite(confidence) else "")
    return f"stop: rows lost ({age}{conf})"


def follow_row(
    centerline_offset: float,
    centerline_angle: float,
    confidence: float,
    rows_ok_age_s: float,
    localization_ok: bool,
    localization_reason: str,
    p: ControllerParams,
) -> Command:
    """One control decision.

    ``rows_ok_age_s`` is the time since the last row state that was usable (not lost, confidence
    >= min_confidence); 0 when the current one is usable.
    """
    if p.require_localization and not localization_ok:
        return Command(0.0, 0.0, f"stop: localization invalid ({localization_reason})")
    if not math.isfinite(rows_ok_age_s) or rows_ok_age_s > p.row_lost_timeout_s:
        return Command(0.0, 0.0, rows_lost_reason(rows_ok_age_s, confidence, p))
    if not (math.isfinite(centerline_offset) and math.isfinite(centerline_angle)):
        return Command(0.0, 0.0, "stop: non-finite centerline")
    v = p.speed_mps
    if confidence < p.slow_down_confidence:
        span = max(p.slow_down_confidence - p.min_confidence, 1e-9)
        v *= max(0.0, min(1.0, (confidence - p.min_confidence) / span))
    if not v > 0.0:  # slowed to a standstill (within row_lost_timeout_s of the last usable row state)
        return Command(0.0, 0.0, f"stop: low row confidence ({confidence:.2f}, moving above {p.min_confidence:g})")
    L = lookahead_distance(p.speed_mps, p)
    kappa = pure_pursuit_curvature(centerline_offset, centerline_angle, L)
    w = max(-p.max_yaw_rate_rps, min(p.max_yaw_rate_rps, v * kappa))
    return Command(v, w, "following")
