"""Slip-proof ground speed from the rice hills a horizontal 2-D LiDAR sees ("LiDAR odometry").

Wheel odometry measures WHEEL speed; in paddy mud the ground speed is ``(1 - s)`` times that
(slip s), so dead reckoning drifts by ``s`` x distance during a GNSS outage. The rice hills of the
two corridor rows are static landmarks (every ~0.15 m along a row, radius ~0.04 m), so their shift
between consecutive scans measures the true displacement over ground, whatever the wheels do.

Method (:class:`LidarOdometry`, vectorised numpy, ~0.2 ms per scan):

1. **Row points.** The points within ``band_m`` of each fitted row line ``n . p = d``
   (``n = (-sin phi, cos phi)``, from :func:`agrinav.navigation.rows.detect_rows_from_scan`) belong
   to that row. Each point has a bearing ``b`` and range ``r`` seen from the LiDAR at
   ``(lidar_x_m, 0)`` in base_link; points are expected in scan (bearing) order (else sorted).
2. **Hills.** In bearing order a row's points split into runs (one hill each) wherever the
   bearing step exceeds ``beam_gap`` beam increments ``inc`` or the range steps by more than
   ``range_jump_m``. A run is kept as a hill if it has ``min_hill_points`` returns, spans at most
   ``max_hill_width_m``, does not touch the edge of the field of view (``half_fov_rad``), and both
   its ends are *silhouette* edges: the neighbouring beam has no return or hits something at least
   ``background_jump_m`` farther (a hill partly hidden behind a nearer plant, or split by range
   noise, is dropped). With the half angular width ``a = (b_last - b_first + inc) / 2`` (each end
   beam lies on average ``inc / 2`` inside its tangent ray) and the mean hit range ``h``::

       b_c = (b_first + b_last) / 2             the two tangent rays are symmetric about the centre
       h   = D (sin a / a - pi a / 4)           mean range to a circle's visible face, beams uniform in angle
       D   = h / (sin a / a - pi a / 4)         centre range;  hill radius = D sin a (kept if in
                                                [min_hill_radius_m, max_hill_radius_m])
       c   = (lidar_x_m, 0) + D (cos b_c, sin b_c)

   Raw hit points are *not* matched: consecutive scans sample different surface points, so
   point-to-point matching on the dense face of a hill carries no information about the shift
   except at the hill's ends (a 1-D ICP on the points converges slowly and stays biased toward the
   odometry prior). The tangent
   midpoint is free of that and of the viewpoint bias of a hit-point centroid, and measuring each
   hill's radius from its width removes the error a nominal radius makes as the view angle
   changes (it grows with speed). Along-row variance of a centre, ``theta`` = bearing - phi::

       sigma_u^2  = D^2 sin^2(theta) inc^2 / 24 + cos^2(theta) sigma_D^2 + hill_sigma_floor_m^2
       sigma_D^2  = range_noise_m^2 / n_returns + (pi D / 4)^2 inc^2 / 24 + hill_radius_sigma_m^2

3. **Motion model.** The reference scan's hills are kept in its base_link. The current hills
   ``q`` are rotated by the predicted heading change ``apsi`` (sum of ``predicted_dpsi`` since the
   reference) into the reference frame; with ``e = (cos phi, sin phi)`` the reference row
   direction (the centerline angle with two rows) the along-row and lateral coordinates are
   ``u = e . R(apsi) q``, ``l = n . R(apsi) q``. A static hill then satisfies, to first order in a
   residual rotation ``eps`` of the prediction::

       u_ref - u_cur = s - eps l          s = e . D   (D: the vehicle's displacement in the reference frame)

   The lateral displacement does not enter ``u``, so curved rows and lateral motion need no model.
4. **Matching.** Coarse: the shift ``s`` on a grid ``s0 +- search_window_m`` (``s0`` = the
   odometry prior ``e . (accumulated predicted_dx)``) minimising the truncated cost
   ``sum_i min(r_i^2, match_gate_m^2)`` of the nearest-neighbour residuals (``np.searchsorted`` on
   the sorted reference ``u``; both rows in one array, the right row offset by 1e4 m). The window
   is below half the hill spacing, so the prior only has to be within ~0.06 m of the truth (40 %
   slip at 1 m/s is 0.04 m per scan). Fine: ``iterations`` rounds of nearest-neighbour matching
   (gates ``match_gate_m`` along, ``lateral_gate_m`` across, then ``trim_sigma`` x sigma_i around
   the fit; one reference hill per current hill) and regularised weighted least squares, with
   ``w_i = 1 / (sigma_u,ref^2 + sigma_u,cur^2)`` and ``sigma_eps^2 = dpsi_sigma_rad^2 x`` (number of
   predictions since the reference)::

       minimise  sum_i w_i (u_ref,i - u_cur,i - s + eps l_i)^2 + eps^2 / sigma_eps^2

   With two rows (``l`` of both signs) ``eps`` is well determined; with one row the prior keeps it
   near 0 and its uncertainty goes into ``var_s``. (``estimate_rotation=False``: eps = 0 and
   ``sigma_eps^2 lbar^2`` is added to ``var_s``, ``lbar`` the weighted mean ``l``.)
5. **Result.** ``dx_along = s`` (m along the reference row direction), and the forward ground
   speed, for a vehicle moving along its heading (chord direction ``apsi / 2``)::

       speed = s / (cos(phi - apsi / 2) dt)

   Variance: ``var_s = [(A^T W A + P)^-1]_ss * max(1, chi^2 / (m - 1))`` (the weighted LS
   covariance, inflated when the m matches scatter more than modelled), then
   ``var_speed = max(var_s / (cos^2(phi - apsi / 2) dt^2), speed_sigma_floor_mps^2)``.

``update`` returns None (and logs the reason at debug level, kept in ``last_reject_reason``) when
there is not enough structure: no row lines, fewer than ``min_matches`` hills or matches, too
small a fraction matched, an out-of-range shift. A scan with enough hills becomes the next
reference even when its match failed; a scan without them leaves the reference in place (the
predicted motion accumulates) until ``max_interval_s``. Errors of consecutive estimates are
negatively correlated (a hill centre's error enters two consecutive differences with opposite
signs), so integrated displacement drifts less than independent errors would.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check

logger = logging.getLogger("agrinav.navigation.lidar_odometry")

__all__ = [
    "LidarOdometryParams",
    "GroundMotion",
    "Hills",
    "LidarOdometry",
    "extract_hills",
    "estimate_beam_increment",
    "QUALITY_TWO_ROWS",
    "QUALITY_ONE_ROW",
]

QUALITY_TWO_ROWS = "two_rows"  # both rows seen in both scans: residual rotation observable
QUALITY_ONE_ROW = "one_row"  # one row only: rotation from its prior (variance inflated accordingly)

_SIDE_OFFSET = 1.0e4  # added to the right row's u so one sorted array serves both rows (m)


@dataclass
class LidarOdometryParams:
    """Parameters of the hill-matching LiDAR odometry (units in the comments)."""

    band_m: float = 0.08  # points within this of a fitted row line belong to that row (m)
    max_shift_m: float = 0.15  # largest plausible |dx_along| between two scans (m); larger: rejected
    search_window_m: float = 0.06  # coarse search covers the prior +- this (m); keep < half the hill spacing
    search_step_m: float = 0.005  # coarse search grid step (m)
    match_gate_m: float = 0.015  # along-row gate of a hill match around the current shift (m)
    lateral_gate_m: float = 0.03  # lateral gate of a hill match (m)
    trim_sigma: float = 3.0  # after the first fit, matches with |residual| > this x their sigma are dropped
    iterations: int = 3  # match + weighted-least-squares rounds after the coarse search
    min_matches: int = 4  # fewer matched hills (both rows together): no estimate
    min_match_fraction: float = 0.4  # matched / hills seen in both scans' common rows below this: no estimate
    min_hill_points: int = 3  # a hill needs at least this many returns
    max_hill_width_m: float = 0.12  # a run longer than this across the beams is not one hill (m)
    beam_gap: float = 2.5  # a bearing step larger than this many beam increments ends a hill
    range_jump_m: float = 0.07  # a range step above this between neighbouring beams ends a hill (m); >= ~5 sqrt(2) range noise
    background_jump_m: float = 0.10  # a hill end is a silhouette if the next beam has no return or hits >= this farther (m)
    beam_increment_rad: float = 0.0  # LiDAR angular step (rad); 0 = the median bearing step of the first usable scan
    half_fov_rad: float = 2.3562  # half the LiDAR field of view (rad, 135 deg); hills touching its edge are dropped
    fov_margin_rad: float = 0.01  # hills with a bearing beyond half_fov_rad - this are dropped (rad)
    lidar_x_m: float = 0.0  # LiDAR position ahead of base_link (m); bearings are taken from there
    radius_from_width: bool = True  # each hill's radius from its angular width (else the nominal hill_radius_m)
    min_hill_radius_m: float = 0.01  # hills whose radius (from the width) is below this are dropped (m)
    max_hill_radius_m: float = 0.08  # ... or above this (m)
    hill_radius_m: float = 0.04  # nominal rice-hill radius at LiDAR height (m), used if not radius_from_width
    hill_radius_sigma_nominal_m: float = 0.006  # spread of the true radii about hill_radius_m (m), ditto
    range_noise_m: float = 0.01  # LiDAR range noise sigma (m)
    hill_radius_sigma_m: float = 0.0005  # sigma of the hill-centre range error not modelled otherwise (m)
    hill_sigma_floor_m: float = 0.0002  # floor on a hill centre's along-row sigma (m)
    estimate_rotation: bool = True  # fit the residual rotation eps (prior sigma dpsi_sigma_rad) jointly with the shift
    dpsi_sigma_rad: float = 0.001  # sigma of predicted_dpsi per update (rad): prior of eps
    speed_sigma_floor_mps: float = 0.002  # floor on the reported speed sigma (m/s)
    max_row_angle_rad: float = 0.5  # rows farther than this from the heading: no estimate (rad)
    max_interval_s: float = 0.5  # a reference older than this is dropped (s)

    def validate(self) -> None:
        check(self.band_m > 0, "band_m", "must be > 0")
        check(self.max_shift_m > 0, "max_shift_m", "must be > 0")
        check(self.search_window_m >= 0, "search_window_m", "must be >= 0")
        check(self.search_step_m > 0, "search_step_m", "must be > 0")
        check(self.match_gate_m > 0, "match_gate_m", "must be > 0")
        check(self.lateral_gate_m > 0, "lateral_gate_m", "must be > 0")
        check(self.trim_sigma > 0, "trim_sigma", "must be > 0")
        check(self.iterations >= 1, "iterations", "must be >= 1")
        check(self.min_matches >= 2, "min_matches", "must be >= 2")
        check(0.0 <= self.min_match_fraction <= 1.0, "min_match_fraction", "must be in [0, 1]")
        check(self.min_hill_points >= 2, "min_hill_points", "must be >= 2")
        check(self.max_hill_width_m > 0, "max_hill_width_m", "must be > 0")
        check(self.beam_gap > 1.0, "beam_gap", "must be > 1 (beam increments)")
        check(self.range_jump_m > 0, "range_jump_m", "must be > 0")
        check(self.background_jump_m > 0, "background_jump_m", "must be > 0")
        check(self.beam_increment_rad >= 0, "beam_increment_rad", "must be >= 0 (0 = estimate)")
        check(0 < self.half_fov_rad <= math.pi, "half_fov_rad", "must be in (0, pi]")
        check(0 <= self.fov_margin_rad < self.half_fov_rad, "fov_margin_rad", "must be in [0, half_fov_rad)")
        check(math.isfinite(self.lidar_x_m), "lidar_x_m", "must be finite")
        check(self.min_hill_radius_m >= 0, "min_hill_radius_m", "must be >= 0")
        check(self.max_hill_radius_m > self.min_hill_radius_m, "max_hill_radius_m", "must be > min_hill_radius_m")
        check(self.hill_radius_m >= 0, "hill_radius_m", "must be >= 0")
        check(self.hill_radius_sigma_nominal_m >= 0, "hill_radius_sigma_nominal_m", "must be >= 0")
        check(self.range_noise_m >= 0, "range_noise_m", "must be >= 0")
        check(self.hill_radius_sigma_m >= 0, "hill_radius_sigma_m", "must be >= 0")
        check(self.hill_sigma_floor_m > 0, "hill_sigma_floor_m", "must be > 0")
        check(self.dpsi_sigma_rad >= 0, "dpsi_sigma_rad", "must be >= 0")
        check(self.speed_sigma_floor_mps > 0, "speed_sigma_floor_mps", "must be > 0")
        check(0 < self.max_row_angle_rad < math.pi / 2, "max_row_angle_rad", "must be in (0, pi/2)")
        check(self.max_interval_s > 0, "max_interval_s", "must be > 0")


@dataclass
class GroundMotion:
    """Ground motion between the reference scan and the current one."""

    t: float  # stamp of the current scan (s)
    dt: float  # time since the reference scan (s)
    dx_along: float  # vehicle displacement along the reference row direction (m, + forward)
    speed: float  # forward ground speed (m/s), see the module docstring
    variance: float  # variance of speed (m^2/s^2)
    n_matches: int  # matched hills (both rows)
    quality: str  # QUALITY_TWO_ROWS or QUALITY_ONE_ROW
    dx_variance: float  # variance of dx_along (m^2)
    dpsi_correction: float  # eps: true heading change ~ sum(predicted_dpsi) + this (rad; 0 if not estimate_rotation)
    rms_residual: float  # weighted RMS of the match residuals (m)


@dataclass
class Hills:
    """Hill centres of one scan in its own base_link (one entry per hill).

    All arrays are sorted by ``key = u + 1e4 * side``, ``u`` and ``l`` being the along-row and
    lateral coordinates along this scan's row direction ``phi`` (what the next scan is matched
    against).
    """

    xy: np.ndarray  # (H, 2) centres in base_link (m)
    side: np.ndarray  # (H,) 0 = left row, 1 = right row
    var_u: np.ndarray  # (H,) along-row variance of each centre (m^2)
    phi: float  # row direction used for u, l (rad; the centerline angle with two rows)
    rows: tuple[bool, bool]  # (left line present, right line present)
    key: np.ndarray  # (H,) sorted u + 1e4 * side (m)
    l: np.ndarray  # (H,) lateral coordinate n . xy (m)
    var_key: np.ndarray  # (H,) the same as var_u (m^2)

    @property
    def count(self) -> int:
        return int(self.side.size)


def _line_ok(line) -> bool:
    if line is None:
        return False
    try:
        return math.isfinite(float(line.d)) and math.isfinite(float(line.phi)) and abs(float(line.phi)) < math.pi
    except (TypeError, ValueError, AttributeError):
        return False


def _empty_hills(phi: float = 0.0, rows=(False, False)) -> Hills:
    z = np.zeros(0)
    return Hills(np.zeros((0, 2)), np.zeros(0, np.int8), z, phi, rows, z, z, z)


def estimate_beam_increment(points_xy: np.ndarray, lidar_x_m: float = 0.0) -> float:
    """LiDAR angular step (rad) from one scan's points: the median positive bearing step.

    0 (unknown) with fewer than 10 positive steps: too little to trust.
    """
    pts = np.asarray(points_xy, dtype=float)
    if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] < 2:
        return 0.0
    ok = np.isfinite(pts[:, :2]).all(1)
    b = np.sort(np.arctan2(pts[ok, 1], pts[ok, 0] - lidar_x_m))
    db = b[1:] - b[:-1]
    db = db[db > 1e-9]
    return float(np.median(db)) if db.size >= 10 else 0.0


def extract_hills(
    points_xy: np.ndarray, detection, params: LidarOdometryParams, beam_increment_rad: float | None = None
) -> Hills:
    """Hill centres (and their along-row variances) of one scan; steps 1-2 of the module docstring.

    ``points_xy``: (N, 2) base_link points in scan (bearing) order, e.g. from
    :func:`agrinav.navigation.rows.scan_to_points`; non-finite rows are dropped, points out of
    bearing order are sorted. ``detection``: a :class:`agrinav.navigation.rows.RowDetection` (only its
    ``left``/``right`` lines are used). ``beam_increment_rad``: the LiDAR's angular step (default:
    ``params.beam_increment_rad``, or estimated from the points if that is 0).
    """
    p = params
    left = getattr(detection, "left", None)
    right = getattr(detection, "right", None)
    left = left if _line_ok(left) else None
    right = right if _line_ok(right) else None
    rows = (left is not None, right is not None)
    if left is not None and right is not None:
        phi = 0.5 * (float(left.phi) + float(right.phi))
    elif left is not None or right is not None:
        phi = float((left or right).phi)
    else:
        return _empty_hills(0.0, rows)
    try:
        pts = np.asarray(points_xy, dtype=float)
    except (TypeError, ValueError):
        return _empty_hills(phi, rows)
    if pts.ndim != 2 or pts.shape[0] < p.min_hill_points or pts.shape[1] < 2:
        return _empty_hills(phi, rows)
    xb = pts[:, 0]
    y = pts[:, 1]
    fin = np.isfinite(xb) & np.isfinite(y)
    if not fin.all():
        xb, y = xb[fin], y[fin]
    x = xb - p.lidar_x_m if p.lidar_x_m != 0.0 else xb
    b = np.arctan2(y, x)
    n_pts = b.size
    if n_pts < p.min_hill_points:
        return _empty_hills(phi, rows)
    if not (b[1:] > b[:-1]).all():
        order = np.argsort(b, kind="stable")
        xb, y, x, b = xb[order], y[order], x[order], b[order]
    inc = p.beam_increment_rad if beam_increment_rad is None else float(beam_increment_rad)
    if not inc > 0:
        inc = estimate_beam_increment(np.column_stack((x, y)))
        if not inc > 0:
            return _empty_hills(phi, rows)
    # points of each row band, left row first
    idx_parts = []
    for line in (left, right):
        if line is None:
            idx_parts.append(np.zeros(0, np.intp))
            continue
        sp, cp = math.sin(float(line.phi)), math.cos(float(line.phi))
        w = cp * y
        w -= sp * xb
        w -= float(line.d)
        idx_parts.append(np.flatnonzero(np.abs(w) < p.band_m))
    n_left = idx_parts[0].size
    idx = np.concatenate(idx_parts) if n_left and idx_parts[1].size else idx_parts[0] if n_left else idx_parts[1]
    m = idx.size
    if m < p.min_hill_points:
        return _empty_hills(phi, rows)
    bs = b[idx]
    xs, ys = x[idx], y[idx]
    rs = np.sqrt(xs * xs + ys * ys)
    gap = p.beam_gap * inc
    jump = p.range_jump_m
    dr = rs[1:] - rs[:-1]
    brk = ((bs[1:] - bs[:-1]) > gap) | (dr > jump) | (dr < -jump)
    if 0 < n_left < m:
        brk[n_left - 1] = True
    starts = np.flatnonzero(np.concatenate(([True], brk)))
    ends = np.empty_like(starts)
    ends[:-1] = starts[1:]
    ends[-1] = m
    cnt = ends - starts
    keep = cnt >= p.min_hill_points
    if not keep.all():
        starts, ends, cnt = starts[keep], ends[keep], cnt[keep]
        if starts.size == 0:
            return _empty_hills(phi, rows)
    last = ends - 1
    i0, i1 = idx[starts], idx[last]
    b0, b1 = bs[starts], bs[last]
    r0, r1 = rs[starts], rs[last]
    # silhouette test at both ends: the neighbouring beam must be missing or far behind
    ip = i0 - 1
    ip[ip < 0] = 0
    inx = i1 + 1
    inx[inx > n_pts - 1] = n_pts - 1
    xp, yp, xn, yn = x[ip], y[ip], x[inx], y[inx]
    near = 1.5 * inc
    bg = p.background_jump_m
    bad0 = (i0 > 0) & (b0 - b[ip] < near) & (xp * xp + yp * yp < (r0 + bg) ** 2)
    bad1 = (i1 < n_pts - 1) & (b[inx] - b1 < near) & (xn * xn + yn * yn < (r1 + bg) ** 2)
    cs = np.concatenate(([0.0], np.cumsum(rs)))
    rmean = (cs[ends] - cs[starts]) / cnt
    lim = p.half_fov_rad - p.fov_margin_rad
    ok = ~(bad0 | bad1) & (rmean * (b1 - b0) <= p.max_hill_width_m) & (b0 > -lim) & (b1 < lim)
    if not ok.any():
        return _empty_hills(phi, rows)
    b0, b1 = b0[ok], b1[ok]
    bc = 0.5 * (b0 + b1)
    rm = rmean[ok]
    cnt = cnt[ok]
    side = (starts[ok] >= n_left).astype(np.int8)
    sb2 = inc * inc / 24.0  # variance of the tangent midpoint / half width (rad^2)
    if p.radius_from_width:
        # half angular width a (each end beam lies on average inc / 2 inside its tangent) and
        # mean hit range  h = D (sin a / a - pi a / 4)  ->  centre range D, hill radius D sin a
        a = 0.5 * (b1 - b0 + inc)
        rc = rm / (np.sin(a) / a - 0.25 * math.pi * a)
        radius = rc * np.sin(a)
        good = (radius >= p.min_hill_radius_m) & (radius <= p.max_hill_radius_m)
        if not good.all():
            b0, b1, bc, rm, cnt, side, rc, a = (v[good] for v in (b0, b1, bc, rm, cnt, side, rc, a))
            if bc.size == 0:
                return _empty_hills(phi, rows)
        var_rc = p.range_noise_m**2 / cnt + (0.25 * math.pi * rc) ** 2 * sb2 + p.hill_radius_sigma_m**2
    else:
        rq = 0.25 * math.pi * p.hill_radius_m
        a = p.hill_radius_m / (rm + rq)
        rc = rm * (1.0 + a * a / 6.0) + rq  # mean hit range -> centre range, nominal radius
        var_rc = p.range_noise_m**2 / cnt + (0.25 * math.pi * p.hill_radius_sigma_nominal_m) ** 2
    cb, sb = np.cos(bc), np.sin(bc)
    cphi, sphi = math.cos(phi), math.sin(phi)
    sin_rel = sb * cphi - cb * sphi  # sin(bearing - phi)
    s2 = sin_rel * sin_rel
    var_u = (rc * rc * s2) * sb2 + (1.0 - s2) * var_rc + p.hill_sigma_floor_m**2
    hx = rc * cb
    if p.lidar_x_m != 0.0:
        hx += p.lidar_x_m
    hy = rc * sb
    u = hx * cphi + hy * sphi
    lat = hy * cphi - hx * sphi
    key = u + _SIDE_OFFSET * side
    order = np.argsort(key)
    xy = np.empty((order.size, 2))
    xy[:, 0] = hx[order]
    xy[:, 1] = hy[order]
    var_u = var_u[order]
    return Hills(xy, side[order], var_u, phi, rows, key[order], lat[order], var_u)


def _nearest(ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Index of the nearest value in the sorted array ``ref`` (size >= 2) for every value of ``q``."""
    j = np.searchsorted(ref, q)
    np.minimum(j, ref.size - 1, out=j)
    np.maximum(j, 1, out=j)
    j -= (q - ref[j - 1]) < (ref[j] - q)
    return j


class LidarOdometry:
    """Ground displacement/speed from matching rice hills between consecutive scans.

    ``update(t, points_xy, detection, predicted_dx, predicted_dpsi)`` once per scan, where the
    predictions are the wheel-odometry (or IMU) motion since the previous *call* (m forward, rad).
    Returns a :class:`GroundMotion` or None. See the module docstring.
    """

    def __init__(self, params: LidarOdometryParams | None = None):
        self.params = params if params is not None else LidarOdometryParams()
        self.params.validate()
        self.last_reject_reason = ""
        self.beam_increment_rad = self.params.beam_increment_rad  # estimated once if 0
        self.reset()

    def reset(self) -> None:
        """Forget the reference scan."""
        self._ref: Hills | None = None
        self._ref_t = math.nan
        self._acc = (0.0, 0.0, 0.0)  # predicted pose of the current scan in the reference frame (x, y, psi)
        self._n_pred = 0  # predictions accumulated in _acc

    def _reject(self, reason: str, *args) -> None:
        self.last_reject_reason = reason % args if args else reason
        logger.debug("lidar odometry: no estimate: %s", self.last_reject_reason)

    def update(
        self,
        t: float,
        points_xy: np.ndarray,
        detection,
        predicted_dx: float = 0.0,
        predicted_dpsi: float = 0.0,
    ) -> GroundMotion | None:
        """Process one scan (stamp ``t``, base_link points, its row detection, predicted motion since the last call)."""
        p = self.params
        try:
            t = float(t)
            pdx = float(predicted_dx)
            pdpsi = float(predicted_dpsi)
        except (TypeError, ValueError):
            self._reject("non-numeric time or prediction")
            return None
        if not math.isfinite(t):
            self._reject("non-finite stamp")
            return None
        if not math.isfinite(pdx):
            pdx = 0.0
        if not math.isfinite(pdpsi):
            pdpsi = 0.0
        if self._ref is not None:
            if not t > self._ref_t:
                self.reset()
                self._reject("stamp %.3f not after the reference: reset", t)
            elif t - self._ref_t > p.max_interval_s:
                self.reset()
                self._reject("reference %.3f s old: reset", t - self._ref_t)
        # predicted pose of this scan in the reference frame (midpoint heading)
        ax, ay, apsi = self._acc
        mid = apsi + 0.5 * pdpsi
        ax += pdx * math.cos(mid)
        ay += pdx * math.sin(mid)
        apsi += pdpsi
        self._acc = (ax, ay, apsi)
        self._n_pred += 1
        n_pred = self._n_pred

        inc = self.beam_increment_rad
        if not inc > 0:
            try:
                inc = estimate_beam_increment(points_xy, p.lidar_x_m)
            except (TypeError, ValueError):
                inc = 0.0
            if inc > 0:
                self.beam_increment_rad = inc
            else:
                self._reject("cannot estimate the beam increment")
                return None
        try:
            cur = extract_hills(points_xy, detection, p, inc)
        except (TypeError, ValueError, AttributeError) as exc:  # malformed detection
            self._reject("bad input: %s", exc)
            return None
        if cur.count < p.min_matches:
            if self._ref is None:
                self._acc = (0.0, 0.0, 0.0)
                self._n_pred = 0
            self._reject("only %d hills in this scan", cur.count)
            return None
        ref, ref_t = self._ref, self._ref_t
        self._ref, self._ref_t, self._acc, self._n_pred = cur, t, (0.0, 0.0, 0.0), 0  # the next reference
        if ref is None:
            self._reject("first scan with hills (reference stored)")
            return None
        return self._estimate(t, t - ref_t, ref, cur, ax, ay, apsi, n_pred)

    def _estimate(self, t, dt, ref: Hills, cur: Hills, ax, ay, apsi, n_pred) -> GroundMotion | None:
        p = self.params
        phi = ref.phi
        if abs(phi) > p.max_row_angle_rad:
            self._reject("row angle %.2f rad beyond max_row_angle_rad", phi)
            return None
        both = ref.rows[0] and ref.rows[1] and cur.rows[0] and cur.rows[1]
        common = [s for s in (0, 1) if ref.rows[s] and cur.rows[s]]
        if not common:
            self._reject("no row seen in both scans")
            return None
        keyr, lr, vr = ref.key, ref.l, ref.var_key
        c_side = cur.side
        if not both:
            # hills of a row the other scan lacks can never match (their key is 1e4 m away): drop them
            sel_c = c_side == common[0]
            n_r = int(np.count_nonzero(ref.side == common[0]))
            if not sel_c.all():
                c_side = c_side[sel_c]
                cxy, vc = cur.xy[sel_c], cur.var_u[sel_c]
            else:
                cxy, vc = cur.xy, cur.var_u
        else:
            n_r = ref.count
            cxy, vc = cur.xy, cur.var_u
        n_c = c_side.size
        if n_c < p.min_matches or n_r < p.min_matches or keyr.size < 2:
            self._reject("too few hills in the common rows (%d, %d)", n_r, n_c)
            return None
        ce, se = math.cos(phi), math.sin(phi)
        ca, sa = math.cos(apsi), math.sin(apsi)
        # current hills rotated by the predicted heading change, along/across the reference row direction
        x, y = cxy[:, 0], cxy[:, 1]
        cu, su = ca * ce + sa * se, ce * sa - ca * se  # e . R(apsi) = (cos(apsi - phi), sin(apsi - phi))
        uc = cu * x - su * y
        lc = su * x + cu * y
        keyc = uc + _SIDE_OFFSET * c_side
        s0 = ax * ce + ay * se  # prior along-row shift
        l0 = ay * ce - ax * se  # prior lateral shift
        # coarse search over s: truncated quadratic cost of the nearest-neighbour residuals
        k = int(math.floor(p.search_window_m / p.search_step_m + 1e-9))
        cand = s0 + p.search_step_m * np.arange(-k, k + 1)
        q = (keyc[None, :] + cand[:, None]).ravel()
        res = keyr[_nearest(keyr, q)] - q
        res *= res
        np.minimum(res, p.match_gate_m**2, out=res)
        s = float(cand[int(np.argmin(res.reshape(cand.size, n_c).sum(1)))])
        eps = 0.0
        var_s0 = math.inf
        sig_eps2 = p.dpsi_sigma_rad**2 * max(1, n_pred)  # prior variance of the residual rotation (rad^2)
        fit_rot = p.estimate_rotation and sig_eps2 > 0
        p_eps = 1.0 / sig_eps2 if fit_rot else 0.0
        g2 = p.match_gate_m**2
        t2 = p.trim_sigma**2
        for it in range(p.iterations):
            pred = keyc + s
            if eps != 0.0:
                pred -= eps * lc
            j = _nearest(keyr, pred)
            res = keyr[j] - pred
            var = vr[j] + vc
            r2 = res * res
            dl = lr[j] - lc - l0
            mm = (r2 < g2) & (dl < p.lateral_gate_m) & (dl > -p.lateral_gate_m)
            if it > 0:
                mm &= r2 < t2 * var
            n_m = int(np.count_nonzero(mm))
            if n_m < p.min_matches:
                self._reject("only %d hill matches", n_m)
                return None
            jm = j[mm]
            dup = jm[1:] == jm[:-1]  # current hills are in key order, so j is (nearly) monotone
            if dup.any():
                # one reference hill takes one current hill: keep the closer of each duplicate pair
                mi = np.flatnonzero(mm)
                a, b = mi[:-1][dup], mi[1:][dup]
                mm[np.where(r2[a] > r2[b], a, b)] = False
                n_m = int(np.count_nonzero(mm))
                if n_m < p.min_matches:
                    self._reject("only %d hill matches", n_m)
                    return None
                jm = j[mm]
            w = 1.0 / var[mm]
            dlt = keyr[jm] - keyc[mm]  # u_ref - u_cur
            lm = lc[mm]
            sw = w.sum()
            swd = float(w @ dlt)
            if fit_rot:
                # minimise sum w (dlt - s + eps l)^2 + eps^2 / sigma_eps^2  (regressors 1, -l)
                wl = w * lm
                swl, swll, swdl = wl.sum(), float(wl @ lm) + p_eps, float(wl @ dlt)
                det = sw * swll - swl * swl
                s = (swll * swd - swl * swdl) / det
                eps = (swl * swd - sw * swdl) / det
                var_s0 = swll / det
            else:
                s = swd / sw
                var_s0 = 1.0 / sw
        # final statistics on the last matched set
        frac = n_m / max(1, min(n_c, n_r))
        if frac < p.min_match_fraction:
            self._reject("matched fraction %.2f below min_match_fraction", frac)
            return None
        if not abs(s) <= p.max_shift_m:
            self._reject("shift %.3f m beyond max_shift_m", s)
            return None
        resid = dlt - s + eps * lm
        chi2 = float(w @ (resid * resid))
        dof = n_m - 1  # the rotation is mostly fixed by its prior
        var_s = var_s0 * max(1.0, chi2 / dof)
        if not fit_rot:
            # eps fixed at 0: its prior spread moves every match by -eps l
            lbar = float(w @ lm) / sw
            var_s += sig_eps2 * lbar * lbar
        cosang = math.cos(phi - 0.5 * apsi)
        speed = s / (cosang * dt)
        var_v = max(var_s / (cosang * dt) ** 2, p.speed_sigma_floor_mps**2)
        return GroundMotion(
            t=t,
            dt=dt,
            dx_along=float(s),
            speed=float(speed),
            variance=float(var_v),
            n_matches=n_m,
            quality=QUALITY_TWO_ROWS if both else QUALITY_ONE_ROW,
            dx_variance=float(var_s),
            dpsi_correction=float(eps),
            rms_residual=float(math.sqrt(chi2 / sw)),
        )
