"""Slip-proof ground speed from the rice hills a horizontal 2-D LiDAR sees ("LiDAR odometry").

Wheel odometry measures WHEEL speed; in paddy mud the ground speed is ``(1 - s)`` times that
(slip s), so dead reckoning drifts by ``s`` x distance during a GNSS outage. The rice hills of the
two corridor rows are static landmarks (every ~0.15 m along a row, radius ~0.04 m), so their shift
between consecutive scans measures the true displacement over ground, whatever the wheels do.

Method (:class:`LidarOdometry`, all vectorised numpy):

1. **Row points.** The points within ``band_m`` of each fitted row line ``n . p = d``
   (``n = (-sin phi, cos phi)``, from :func:`agrinav.navigation.rows.detect_rows_from_scan`) belong
   to that row. Each point has a bearing ``b`` and range ``r`` seen from the LiDAR at
   ``(lidar_x_m, 0)`` in base_link; points must come in scan (bearing) order.
2. **Hills.** In bearing order a row's points split into runs (one hill each) wherever the
   bearing step exceeds ``beam_gap`` beam increments or the range steps by more than
   ``range_jump_m``. A run is kept as a hill if it has ``min_hill_points`` returns, spans at most
   ``max_hill_width_m``, does not touch the edge of the field of view, and both its ends are
   *silhouette* edges: the neighbouring beam has no return or hits something farther than
   ``range_jump_m`` behind (a hill partly hidden behind a nearer plant is dropped). The hill centre::

       b_c = (b_first + b_last) / 2                 (the tangent rays are symmetric about the centre)
       r_c = mean(r) + (pi / 4) hill_radius_m       (mean depth of a circle's visible face)
       c   = (lidar_x_m, 0) + r_c (cos b_c, sin b_c)

   Raw hit points are *not* matched directly: consecutive scans sample different surface points,
   so point-to-point matching on the dense face of a hill carries no information about the shift
   except at the hill's ends (a 1-D ICP on them converges slowly and stays biased toward the
   odometry prior). The tangent-midpoint centre is free of that and of the viewpoint bias of a
   hit-point centroid. Its along-row variance, with ``theta`` = bearing relative to the row::

       sigma_u^2 = (r_c sigma_b sin theta)^2 + (sigma_rc cos theta)^2 + hill_sigma_floor_m^2
       sigma_b^2 = inc^2 / 24      (each end beam lies uniformly within one increment ``inc`` of a tangent)
       sigma_rc^2 = range_noise_m^2 / n_returns + hill_radius_sigma_m^2

3. **Motion model.** The reference scan's hills are kept in its base_link. The current hills
   ``q`` are rotated by the predicted heading change ``apsi`` (sum of ``predicted_dpsi`` since the
   reference) into the reference frame; with ``e = (cos phi, sin phi)`` the reference row
   direction (the centerline angle with two rows) the along-row and lateral coordinates are
   ``u = e . R(apsi) q``, ``l = n . R(apsi) q``. A static hill then satisfies, to first order in a
   residual rotation ``eps`` of the prediction::

       u_ref - u_cur = s - eps l            s = e . D   (D: the vehicle's displacement in the reference frame)

4. **Matching.** Coarse: the shift ``s`` on a grid ``s0 +- search_window_m`` (``s0`` = the
   odometry prior ``e . (accumulated predicted_dx)``) minimising the truncated cost
   ``sum_i min(r_i^2, match_gate_m^2)`` of the nearest-neighbour residuals (``np.searchsorted`` on
   the sorted reference ``u``, per row). The window is below half the hill spacing, so the prior
   only needs to be within ~0.06 m (40 % slip at 0.5 m/s is 0.02 m per scan). Fine: ``iterations``
   rounds of nearest-neighbour matching (gates ``match_gate_m`` along, ``lateral_gate_m`` across,
   then ``trim_sigma`` x sigma_i around the fit) and weighted least squares with
   ``w_i = 1 / (sigma_u,ref^2 + sigma_u,cur^2)``::

       minimise  sum_i w_i (u_ref,i - u_cur,i - s + eps l_i)^2     (both rows: s and eps; one row: s)

5. **Result.** ``dx_along = s`` (m along the reference row direction), and the forward ground
   speed, for a vehicle moving along its heading (chord direction ``apsi / 2``)::

       speed = s / (cos(phi - apsi / 2) dt)

   Variance: ``var_s = (A^T W A)^-1_ss * max(1, chi^2 / (m - p))`` (the weighted LS covariance,
   inflated by the residual spread when the matches scatter more than modelled), plus
   ``(dpsi_sigma_rad * mean l)^2`` with one row (its rotation is not observable), then
   ``var_speed = max(var_s / (cos^2 dt^2), speed_sigma_floor_mps^2)``.

``update`` returns None (and logs the reason at debug level, kept in ``last_reject_reason``) when
there is not enough structure: no row lines, too few hills, too few or too small a fraction of
matches, an ambiguous or out-of-range shift. A scan with usable hills becomes the next reference
even when its match failed; a scan without them leaves the reference in place (the predicted
motion accumulates) until ``max_interval_s``.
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
    "QUALITY_TWO_ROWS",
    "QUALITY_ONE_ROW",
    "bench_lidar_odometry",
]

QUALITY_TWO_ROWS = "two_rows"  # both rows matched; residual rotation estimated
QUALITY_ONE_ROW = "one_row"  # one row only; rotation from the prediction (variance inflated)

_SIDE_OFFSET = 1.0e4  # added to the right row's u so one sorted array serves both rows (m)


@dataclass
class LidarOdometryParams:
    """Parameters of the hill-matching LiDAR odometry (units in the comments)."""

    band_m: float = 0.08  # points within this of a fitted row line belong to that row (m)
    max_shift_m: float = 0.15  # largest plausible |dx_along| between two scans (m); larger: rejected
    search_window_m: float = 0.06  # coarse search covers the prior +- this (m); keep < half the hill spacing
    search_step_m: float = 0.003  # coarse search grid step (m)
    match_gate_m: float = 0.015  # along-row gate of a hill match around the current shift (m)
    lateral_gate_m: float = 0.03  # lateral gate of a hill match (m)
    trim_sigma: float = 3.0  # after the first fit, matches with |residual| > this x their sigma are dropped
    iterations: int = 3  # match + weighted-least-squares rounds after the coarse search
    min_matches: int = 4  # fewer matched hills (both rows together): no estimate
    min_match_fraction: float = 0.4  # matched / hills seen in both scans' common rows below this: no estimate
    min_hill_points: int = 3  # a hill needs at least this many returns
    max_hill_width_m: float = 0.12  # a run longer than this across the beams is not one hill (m)
    beam_gap: float = 2.5  # a bearing step larger than this many beam increments ends a hill
    range_jump_m: float = 0.05  # a range step larger than this between neighbouring beams ends a hill (m)
    beam_increment_rad: float = 0.0  # LiDAR angular step (rad); 0 = estimated per scan from the points
    half_fov_rad: float = 2.3562  # half the LiDAR field of view (rad, 135 deg); hills touching its edge are dropped
    fov_margin_rad: float = 0.01  # hills with a bearing beyond half_fov_rad - this are dropped (rad)
    lidar_x_m: float = 0.0  # LiDAR position ahead of base_link (m); bearings are taken from there
    hill_radius_m: float = 0.04  # nominal rice-hill radius at LiDAR height (m); centre range = mean range + pi/4 x this
    range_noise_m: float = 0.01  # LiDAR range noise sigma (m)
    hill_radius_sigma_m: float = 0.002  # sigma of the hill-centre range error not from noise (m)
    hill_sigma_floor_m: float = 0.0003  # floor on a hill centre's along-row sigma (m)
    estimate_rotation: bool = True  # with two rows, fit the residual rotation eps jointly with the shift
    dpsi_sigma_rad: float = 0.001  # sigma of predicted_dpsi per update (rad): one-row variance term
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
        check(self.beam_increment_rad >= 0, "beam_increment_rad", "must be >= 0 (0 = estimate)")
        check(0 < self.half_fov_rad <= math.pi, "half_fov_rad", "must be in (0, pi]")
        check(0 <= self.fov_margin_rad < self.half_fov_rad, "fov_margin_rad", "must be in [0, half_fov_rad)")
        check(math.isfinite(self.lidar_x_m), "lidar_x_m", "must be finite")
        check(self.hill_radius_m >= 0, "hill_radius_m", "must be >= 0")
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
    dpsi_correction: float  # fitted residual rotation eps of the predicted heading change (rad; 0 with one row)
    rms_residual: float  # weighted RMS of the match residuals (m)


@dataclass
class Hills:
    """Hill centres of one scan in its base_link (one entry per hill)."""

    xy: np.ndarray  # (H, 2) centres (m)
    side: np.ndarray  # (H,) 0 = left row, 1 = right row
    var_u: np.ndarray  # (H,) along-row variance of the centre (m^2)
    phi: float  # reference row direction used for var_u (rad)
    rows: tuple[bool, bool]  # (left line present, right line present)


def _line_ok(line) -> bool:
    if line is None:
        return False
    try:
        return math.isfinite(float(line.d)) and math.isfinite(float(line.phi))
    except (TypeError, ValueError, AttributeError):
        return False


def _empty_hills(phi: float = 0.0, rows=(False, False)) -> Hills:
    return Hills(np.zeros((0, 2)), np.zeros(0, np.int8), np.zeros(0), phi, rows)


def extract_hills(points_xy: np.ndarray, detection, params: LidarOdometryParams) -> Hills:
    """Hill centres (and their along-row variances) of one scan; see steps 1-2 of the module docstring.

    ``points_xy``: (N, 2) base_link points in scan order (e.g. from
    :func:`agrinav.navigation.rows.scan_to_points`); non-finite rows are dropped.
    ``detection``: a :class:`agrinav.navigation.rows.RowDetection` (its ``left``/``right`` lines).
    """
    p = params
    left = detection.left if detection is not None and _line_ok(getattr(detection, "left", None)) else None
    right = detection.right if detection is not None and _line_ok(getattr(detection, "right", None)) else None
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
    x = pts[:, 0] - p.lidar_x_m
    y = pts[:, 1]
    fin = np.isfinite(x) & np.isfinite(y)
    if not fin.all():
        x, y = x[fin], y[fin]
    b = np.arctan2(y, x)
    r = np.hypot(x, y)
    db = np.diff(b)
    if db.size and not (db > 0).all():
        order = np.argsort(b, kind="stable")
        x, y, b, r = x[order], y[order], b[order], r[order]
        db = np.diff(b)
    n_pts = b.size
    if n_pts < p.min_hill_points:
        return _empty_hills(phi, rows)
    inc = p.beam_increment_rad
    if inc <= 0:
        pos = db[db > 0]
        if pos.size == 0:
            return _empty_hills(phi, rows)
        inc = float(np.median(pos))
    gap = p.beam_gap * inc
    jump = p.range_jump_m
    lim = p.half_fov_rad - p.fov_margin_rad
    sb2 = inc * inc / 24.0
    xs, ys, sides, vus = [], [], [], []
    xl = x + p.lidar_x_m  # base_link x
    for side, line in ((0, left), (1, right)):
        if line is None:
            continue
        sp, cp = math.sin(line.phi), math.cos(line.phi)
        idx = np.flatnonzero(np.abs(cp * y - sp * xl - line.d) < p.band_m)
        if idx.size < p.min_hill_points:
            continue
        bs = b[idx]
        rs = r[idx]
        brk = (np.diff(bs) > gap) | (np.abs(np.diff(rs)) > jump)
        starts = np.flatnonzero(np.concatenate(([True], brk)))
        ends = np.concatenate((starts[1:], [idx.size]))  # exclusive
        cnt = ends - starts
        keep = cnt >= p.min_hill_points
        if not keep.any():
            continue
        f, l, cnt = starts[keep], ends[keep] - 1, cnt[keep]
        i0, i1 = idx[f], idx[l]
        # silhouette test at both ends: the neighbouring beam must be missing or far behind
        ip = np.maximum(i0 - 1, 0)
        inx = np.minimum(i1 + 1, n_pts - 1)
        bad0 = (i0 > 0) & (b[i0] - b[ip] < 1.5 * inc) & (r[ip] < r[i0] + jump)
        bad1 = (i1 < n_pts - 1) & (b[inx] - b[i1] < 1.5 * inc) & (r[inx] < r[i1] + jump)
        cs = np.concatenate(([0.0], np.cumsum(rs)))
        rmean = (cs[l + 1] - cs[f]) / cnt
        width = rmean * (bs[l] - bs[f])
        ok = ~bad0 & ~bad1 & (width <= p.max_hill_width_m) & (bs[f] > -lim) & (bs[l] < lim)
        if not ok.any():
            continue
        bc = 0.5 * (bs[f] + bs[l])[ok]
        rc = rmean[ok] + 0.25 * math.pi * p.hill_radius_m
        cb, sbc = np.cos(bc), np.sin(bc)
        th_s = sbc * math.cos(phi) - cb * math.sin(phi)  # sin(bearing - phi)
        var_rc = p.range_noise_m**2 / cnt[ok] + p.hill_radius_sigma_m**2
        vus.append((rc * th_s) ** 2 * sb2 + (1.0 - th_s * th_s) * var_rc + p.hill_sigma_floor_m**2)
        xs.append(p.lidar_x_m + rc * cb)
        ys.append(rc * sbc)
        sides.append(np.full(bc.size, side, np.int8))
    if not xs:
        return _empty_hills(phi, rows)
    return Hills(
        np.column_stack((np.concatenate(xs), np.concatenate(ys))),
        np.concatenate(sides),
        np.concatenate(vus),
        phi,
        rows,
    )


def _nearest(ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Index of the nearest value in the sorted array ``ref`` (size >= 1) for every value of ``q``."""
    j = np.searchsorted(ref, q)
    np.clip(j, 1, ref.size - 1, out=j) if ref.size > 1 else np.clip(j, 0, 0, out=j)
    if ref.size > 1:
        left_closer = (q - ref[j - 1]) < (ref[j] - q)
        j -= left_closer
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
        self.reset()

    def reset(self) -> None:
        """Forget the reference scan."""
        self._ref: Hills | None = None
        self._ref_t = math.nan
        self._acc = [0.0, 0.0, 0.0]  # predicted pose of the current scan in the reference frame (x, y, psi)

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
        """Process one scan; see the class and module docstrings."""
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
        # accumulate the prediction since the reference (midpoint heading)
        ax, ay, apsi = self._acc
        mid = apsi + 0.5 * pdpsi
        ax += pdx * math.cos(mid)
        ay += pdx * math.sin(mid)
        apsi += pdpsi
        self._acc = [ax, ay, apsi]

        if self._ref is not None and not (t > self._ref_t):
            self._reject("stamp %.3f not after the reference %.3f: reset", t, self._ref_t)
            self.reset()
        elif self._ref is not None and t - self._ref_t > p.max_interval_s:
            self._reject("reference %.3f s old: reset", t - self._ref_t)
            self.reset()
            ax = ay = apsi = 0.0

        try:
            cur = extract_hills(points_xy, detection, p)
        except (TypeError, ValueError, AttributeError) as exc:  # malformed detection
            self._reject("bad input: %s", exc)
            return None
        if cur.xy.shape[0] < p.min_matches:
            if self._ref is None:
                self._acc = [0.0, 0.0, 0.0]
            self._reject("only %d hills in this scan", cur.xy.shape[0])
            return None
        ref, ref_t = self._ref, self._ref_t
        # the current scan becomes the reference for the next one
        self._ref, self._ref_t, self._acc = cur, t, [0.0, 0.0, 0.0]
        if ref is None:
            self._reject("first scan (reference stored)")
            return None
        return self._estimate(t, t - ref_t, ref, cur, ax, ay, apsi)

    def _estimate(self, t, dt, ref: Hills, cur: Hills, ax, ay, apsi) -> GroundMotion | None:
        p = self.params
        phi = ref.phi
        if abs(phi) > p.max_row_angle_rad:
            self._reject("row angle %.2f rad beyond max_row_angle_rad", phi)
            return None
        common = [s for s in (0, 1) if ref.rows[s] and cur.rows[s]]
        if not common:
            self._reject("no row seen in both scans")
            return None
        ce, se = math.cos(phi), math.sin(phi)
        # reference hills: u, l in the reference frame
        rm = np.isin(ref.side, common) if len(common) == 1 else np.ones(ref.side.size, bool)
        rxy = ref.xy[rm]
        r_side = ref.side[rm]
        ur = rxy[:, 0] * ce + rxy[:, 1] * se
        lr = rxy[:, 1] * ce - rxy[:, 0] * se
        keyr = ur + _SIDE_OFFSET * r_side
        order = np.argsort(keyr)
        keyr, lr, vr = keyr[order], lr[order], ref.var_u[rm][order]
        # current hills rotated by the predicted heading change
        cm = np.isin(cur.side, common) if len(common) == 1 else np.ones(cur.side.size, bool)
        cxy = cur.xy[cm]
        c_side = cur.side[cm]
        ca, sa = math.cos(apsi), math.sin(apsi)
        qx = ca * cxy[:, 0] - sa * cxy[:, 1]
        qy = sa * cxy[:, 0] + ca * cxy[:, 1]
        uc = qx * ce + qy * se
        lc = qy * ce - qx * se
        keyc = uc + _SIDE_OFFSET * c_side
        vc = cur.var_u[cm]
        n_c = keyc.size
        if n_c < p.min_matches or keyr.size < p.min_matches:
            self._reject("too few hills in the common rows (%d, %d)", keyr.size, n_c)
            return None
        s0 = ax * ce + ay * se  # prior along-row shift
        l0 = ay * ce - ax * se  # prior lateral shift
        # coarse search over s
        k = int(math.floor(p.search_window_m / p.search_step_m + 1e-9))
        cand = s0 + p.search_step_m * np.arange(-k, k + 1)
        q = (keyc[None, :] + cand[:, None]).ravel()
        j = _nearest(keyr, q)
        res = keyr[j] - q
        g2 = p.match_gate_m**2
        cost = np.minimum(res * res, g2).reshape(cand.size, n_c).sum(1)
        s = float(cand[int(np.argmin(cost))])
        eps = 0.0
        two_rows = len(common) == 2 and p.estimate_rotation
        fit_rot = False
        gate = p.match_gate_m
        sel = None
        var_s0 = math.inf
        for it in range(p.iterations):
            pred = keyc + s - eps * lc
            j = _nearest(keyr, pred)
            res = keyr[j] - pred
            var = vr[j] + vc
            m = (np.abs(res) < gate) & (np.abs(lr[j] - lc - l0) < p.lateral_gate_m)
            if it > 0:
                m &= res * res < (p.trim_sigma**2) * var
            # one reference hill may take one current hill only: keep the closest
            if m.sum() < p.min_matches:
                self._reject("only %d hill matches", int(m.sum()))
                return None
            jm = j[m]
            if np.unique(jm).size != jm.size:
                mi = np.flatnonzero(m)
                o = np.lexsort((np.abs(res[mi]), jm))
                first = np.concatenate(([True], jm[o][1:] != jm[o][:-1]))
                m = np.zeros_like(m)
                m[mi[o][first]] = True
            sel = m
            w = 1.0 / var[m]
            dlt = (keyr[j] - keyc)[m]  # u_ref - u_cur
            lm = lc[m]
            fit_rot = two_rows and np.unique(c_side[m]).size == 2
            if fit_rot:
                # minimise sum w (dlt - s + eps l)^2
                sw, swl, swll = w.sum(), (w * lm).sum(), (w * lm * lm).sum()
                swd, swdl = (w * dlt).sum(), (w * dlt * lm).sum()
                det = sw * swll - swl * swl
                if det <= 0:
                    fit_rot = False
                else:
                    s = (swll * swd - swl * swdl) / det
                    eps = (swl * swd - sw * swdl) / det
                    var_s0 = swll / det
            if not fit_rot:
                eps = 0.0
                sw = w.sum()
                s = float((w * dlt).sum() / sw)
                var_s0 = 1.0 / sw
        m = sel
        n_m = int(m.sum())
        # matched fraction of the hills that could have matched
        frac = n_m / max(1, min(n_c, keyr.size))
        if frac < p.min_match_fraction:
            self._reject("matched fraction %.2f below min_match_fraction", frac)
            return None
        if abs(s) > p.max_shift_m:
            self._reject("shift %.3f m beyond max_shift_m", s)
            return None
        w = 1.0 / (vr[j] + vc)[m]
        resid = (keyr[j] - keyc)[m] - s + eps * lc[m]
        chi2 = float((w * resid * resid).sum())
        dof = n_m - (2 if fit_rot else 1)
        if dof < 1:
            self._reject("no residual degrees of freedom")
            return None
        var_s = var_s0 * max(1.0, chi2 / dof)
        if not fit_rot:
            var_s += (p.dpsi_sigma_rad * float(np.mean(np.abs(lc[m])))) ** 2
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
            quality=QUALITY_TWO_ROWS if fit_rot or (len(common) == 2 and not p.estimate_rotation) else QUALITY_ONE_ROW,
            dx_variance=float(var_s),
            dpsi_correction=float(eps),
            rms_residual=float(math.sqrt(chi2 / float(w.sum()))),
        )


def bench_lidar_odometry(duration_s: float = 30.0, seed: int = 0, slip: float = 0.2, **kw):
    """See the bench section (defined below)."""
    raise NotImplementedError
