"""LiDAR-only crop-row detection: LaserScan -> left/right row lines, centerline, width, confidence.

Spec section "LiDAR-Only Crop Row Navigation": each scan is converted to Cartesian points in
base_link, split into left (y > 0) and right (y < 0), filtered by the expected row spacing,
K-means clustered within each side, and each side's row is fitted by RANSAC (100 iterations,
0.05 m inlier threshold). The centerline is the bisector of the two lines.

Line convention (the same as :class:`agrinav.msgs.RowLine`, REP-103 base_link, x forward, y left)::

    n = (-sin(phi), cos(phi)),     row points p satisfy   n . p = d

``d`` is the signed perpendicular distance from base_link to the row (m, + to the left, so the
left row has d > 0 and the right row d < 0); ``phi`` is the row direction relative to the heading
(rad, + counter-clockwise), folded into (-pi/2, pi/2] so that the row direction points forward.
At forward distance x the row lies at ``y(x) = (d + x sin(phi)) / cos(phi)``.

Pipeline (:func:`detect_rows_from_points`), all vectorised numpy:

1. **Scan -> points.** Beam i has bearing ``angle_min + i * angle_increment`` and gives
   ``(r cos a, r sin a)``. NaN, inf, non-positive and out-of-[range_min, range_max] beams are
   dropped and counted (``n_invalid_beams``); points farther than ``max_range_m`` or outside
   ``min_forward_m <= x <= max_forward_m`` are left out of the fit (not counted as invalid).
2. **Reference lines.** From the ``prior`` (e.g. the row tracker's state, or the previous
   detection) when given. Otherwise a prior-free corridor search (:func:`estimate_corridor`):
   for candidate directions ``theta`` (``|theta| <= max_row_angle_rad``, step
   ``angle_search_coarse_step_rad``) the lateral coordinates ``u = n(theta) . p`` are histogrammed
   and the direction and pair of row positions ``v_l > 0 > v_r`` with
   ``|v_l - v_r - expected_row_spacing_m| <= width_tolerance_m`` that put the most points on the two
   row bands win. With ``theta = 0`` and ``v = +-spacing/2`` this reduces to the spec's fixed
   y > 0 / y < 0 split and ``|y|`` band; the search keeps it working at heading errors of tens of
   degrees and off-centre positions (the real TerraSentia frames have up to 39 deg). If a
   prior-guided fit misses a row and ``prior_fallback`` is set, the scan is re-fitted prior-free
   and the result with more rows is kept (a stale prior must not hide rows that are there).
3. **Left/right split and spacing filter.** A point is on the left if it lies left of the reference
   centerline; it is kept for the left row if ``|n_l . p - d_l| <= b`` with
   ``b = min(spacing_tolerance_m, 0.45 expected_row_spacing_m)`` (:func:`band_half_width`; the
   band of the expected row; the adjacent rows one spacing further out fall outside it).
4. **K-means** (Lloyd, ``kmeans_clusters`` centroids, ``kmeans_iters`` iterations) on the lateral
   coordinate ``u = n . p`` of each side's points; the cluster with at least ``min_inliers``
   members whose centroid is nearest the expected ``d`` is the row; clusters whose centroids lie
   within ``kmeans_merge_m`` of it join it (a clean row split in two halves stays whole). The
   default K = 2 separates the row from one other group (weeds in the corridor, a neighbouring row
   leaking into the band); with a single group K-means just halves it and the merge rejoins it.
5. **RANSAC.** ``ransac_iterations`` two-point hypotheses drawn from a fixed table seeded by
   ``seed`` (deterministic: the same scan gives the same lines), scored all at once on an
   (N x iterations) residual matrix (one product of the homogeneous points with the hypotheses'
   line coefficients) with the MSAC cost ``sum_i min(r_i^2, t^2)`` (t = ``ransac_inlier_threshold_m``);
   hypotheses further than ``max_angle_deviation_rad`` from the reference direction are discarded.
   The best hypothesis' inliers (``|r| < t``) are refitted by total least squares up to
   ``refit_iterations`` times. A line needs ``min_inliers`` inliers.
6. **Centerline** = the bisector of the two lines, with ``delta = phi_l - phi_r``::

       centerline_angle  = (phi_l + phi_r) / 2
       centerline_offset = (d_l + d_r) / (2 cos(delta / 2))
       row_width         = (d_l - d_r) / cos(delta / 2)    (measured along the centerline normal)

   With one line only, the centerline is that line shifted by half the assumed width (the prior's
   width, else ``expected_row_spacing_m``) toward the corridor and ``row_width`` is that width.

**Confidence** in [0, 1] (:func:`row_confidence`). Per side, the support
``q = min(1, inliers / full_support_inliers)``. With both lines::

    confidence = sqrt(q_l q_r) * ramp(|row_width - expected_row_spacing_m|, width_tolerance_m)
                               * ramp(|phi_l - phi_r|, angle_tolerance_rad)
    ramp(e, tol) = 1 for e <= tol, falling linearly to 0 at e = 2 tol

With one line ``confidence = 0.5 q`` (a corridor seen from one side is never more than half sure);
with none it is 0.

Bad input never raises: non-finite or out-of-range beams are dropped and counted, and an empty or
unusable scan gives a :class:`RowDetection` with no lines and confidence 0, with a logged warning.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from agrinav.config import check

logger = logging.getLogger("agrinav.navigation.rows")

__all__ = [
    "RowDetectorParams",
    "LineFit",
    "RowPrior",
    "RowDetection",
    "scan_to_points",
    "estimate_corridor",
    "estimate_row_angle",
    "kmeans_1d",
    "fit_line_tls",
    "fit_line_ransac",
    "centerline_from_lines",
    "row_confidence",
    "detect_rows",
    "detect_rows_from_points",
    "detect_rows_from_scan",
]


@dataclass
class RowDetectorParams:
    """Parameters of the LiDAR crop-row detector (units in the comments)."""

    expected_row_spacing_m: float = 0.76  # distance between the two rows of the corridor (m); spec: 0.76
    spacing_tolerance_m: float = 0.30  # half-width of the band around each expected row line (m)
    max_range_m: float = 8.0  # returns farther than this are not used (m)
    min_forward_m: float = -0.5  # keep points with x >= this (m, base_link; negative = behind)
    max_forward_m: float = 4.0  # keep points with x <= this (m, base_link)
    kmeans_clusters: int = 2  # K-means centroids per side (row + one other group)
    kmeans_iters: int = 5  # Lloyd iterations
    kmeans_merge_m: float = 0.10  # clusters with centroids this close to the row's join it (m)
    ransac_iterations: int = 100  # RANSAC hypotheses per side; spec: 100
    ransac_inlier_threshold_m: float = 0.05  # RANSAC inlier distance (m); spec: 0.05
    ransac_score_points: int = 160  # hypotheses are scored on at most this many points (even stride)
    refit_iterations: int = 2  # total-least-squares refits on the inlier set
    min_inliers: int = 10  # a row line needs at least this many inliers
    full_support_inliers: int = 40  # inliers at which a side's support reaches 1 (confidence)
    max_row_angle_rad: float = 0.785  # |phi| limit for the prior-free search and hypotheses (rad, 45 deg)
    angle_search_coarse_step_rad: float = 0.05  # prior-free search, coarse step (rad)
    angle_search_fine_step_rad: float = 0.0  # prior-free search, fine step around the coarse best (rad; 0: none)
    angle_search_max_points: int = 250  # prior-free search uses at most this many points (even stride)
    corridor_bin_m: float = 0.05  # prior-free search: lateral histogram bin (m)
    max_angle_deviation_rad: float = 0.30  # RANSAC hypotheses within this of the reference angle (rad)
    width_tolerance_m: float = 0.15  # confidence: width error with no penalty; 0 at twice this (m)
    angle_tolerance_rad: float = 0.05  # confidence: left/right angle gap with no penalty; 0 at twice (rad)
    prior_fallback: bool = True  # if the prior-guided fit misses a row, retry prior-free and keep the better
    seed: int = 0  # seed of the RANSAC hypothesis table (deterministic results)

    def validate(self) -> None:
        check(self.expected_row_spacing_m > 0, "expected_row_spacing_m", "must be > 0")
        check(self.spacing_tolerance_m > 0, "spacing_tolerance_m", "must be > 0")
        check(self.max_range_m > 0, "max_range_m", "must be > 0")
        check(self.max_forward_m > self.min_forward_m, "max_forward_m", "must be > min_forward_m")
        check(self.kmeans_clusters >= 1, "kmeans_clusters", "must be >= 1")
        check(self.kmeans_iters >= 0, "kmeans_iters", "must be >= 0")
        check(self.kmeans_merge_m >= 0, "kmeans_merge_m", "must be >= 0")
        check(self.ransac_iterations >= 1, "ransac_iterations", "must be >= 1")
        check(self.ransac_inlier_threshold_m > 0, "ransac_inlier_threshold_m", "must be > 0")
        check(self.ransac_score_points >= 2, "ransac_score_points", "must be >= 2")
        check(self.refit_iterations >= 0, "refit_iterations", "must be >= 0")
        check(self.min_inliers >= 2, "min_inliers", "must be >= 2")
        check(self.full_support_inliers >= 1, "full_support_inliers", "must be >= 1")
        check(0 < self.max_row_angle_rad < math.pi / 2, "max_row_angle_rad", "must be in (0, pi/2)")
        check(self.angle_search_coarse_step_rad > 0, "angle_search_coarse_step_rad", "must be > 0")
        check(self.angle_search_fine_step_rad >= 0, "angle_search_fine_step_rad", "must be >= 0 (0: no fine stage)")
        check(self.angle_search_max_points >= 3, "angle_search_max_points", "must be >= 3")
        check(self.corridor_bin_m > 0, "corridor_bin_m", "must be > 0")
        check(self.max_angle_deviation_rad > 0, "max_angle_deviation_rad", "must be > 0")
        check(self.width_tolerance_m > 0, "width_tolerance_m", "must be > 0")
        check(self.angle_tolerance_rad > 0, "angle_tolerance_rad", "must be > 0")
        check(self.seed >= 0, "seed", "must be >= 0")


@dataclass
class LineFit:
    """One fitted row line: ``n . p = d`` with ``n = (-sin phi, cos phi)``."""

    d: float  # signed perpendicular distance base_link -> row (m, + left)
    phi: float  # row direction relative to heading (rad, in (-pi/2, pi/2])
    inliers: int  # RANSAC inliers of the final fit
    rms: float  # RMS perpendicular residual of the inliers (m)
    n_points: int  # points handed to RANSAC (the chosen K-means cluster)
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # fit cov of (d, phi)
    extent: tuple[float, float] = (0.0, 0.0)  # inliers' span along the row direction (m)

    def lateral_at(self, x: float) -> float:
        """y of the row at forward distance x: ``(d + x sin phi) / cos phi``."""
        return (self.d + x * math.sin(self.phi)) / math.cos(self.phi)


@dataclass
class RowPrior:
    """Expected row lines, e.g. from the row tracker. Each side ``(d, phi)`` or None."""

    left: tuple[float, float] | None = None
    right: tuple[float, float] | None = None
    row_width: float | None = None  # assumed width when only one side is given (m)

    @classmethod
    def from_detection(cls, det: "RowDetection") -> "RowPrior":
        left = (det.left.d, det.left.phi) if det.left is not None else None
        right = (det.right.d, det.right.phi) if det.right is not None else None
        width = det.row_width if (left is not None and right is not None) else None
        return cls(left, right, width)


@dataclass
class RowDetection:
    """Result of one scan. Centerline fields are meaningful only when ``confidence > 0``."""

    left: LineFit | None = None
    right: LineFit | None = None
    centerline_offset: float = 0.0  # signed distance base_link -> centerline (m, + centre is left)
    centerline_angle: float = 0.0  # centerline direction relative to heading (rad)
    row_width: float = 0.0  # distance between the lines along the centerline normal (m)
    confidence: float = 0.0  # [0, 1], see module docstring
    n_invalid_beams: int = 0  # NaN / inf / non-positive / out-of-[range_min, range_max] beams
    n_points: int = 0  # points inside the range and forward window
    reference_angle: float = 0.0  # phi0 used for the split (rad): prior or prior-free search
    used_prior: bool = False
    support_left: float = 0.0  # min(1, inliers / full_support_inliers) of each side (0 without a line)
    support_right: float = 0.0
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # the scan's finite points
    # in base_link, in beam order, before the range/forward window (shared, not copied; LiDAR odometry)


# ---------------------------------------------------------------- caches

_TRIG_CACHE: dict[tuple[float, float, int], tuple[np.ndarray, np.ndarray]] = {}
_TABLE_CACHE: dict[tuple[int, int], np.ndarray] = {}
_ANGLE_GRID_CACHE: dict[tuple[float, float], np.ndarray] = {}
_CORRIDOR_CACHE: dict[tuple[float, float, float], tuple] = {}
_PROJ_CACHE: dict[tuple, np.ndarray] = {}
_PAIR_CACHE: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}


def _beam_trig(angle_min: float, angle_increment: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    key = (angle_min, angle_increment, n)
    hit = _TRIG_CACHE.get(key)
    if hit is None:
        a = angle_min + angle_increment * np.arange(n)
        hit = (np.cos(a), np.sin(a))
        if len(_TRIG_CACHE) > 16:
            _TRIG_CACHE.clear()
        _TRIG_CACHE[key] = hit
    return hit


def band_half_width(params: "RowDetectorParams") -> float:
    """Half-width of the band kept around each expected row line (m).

    Never wider than 0.45 x the row spacing, so that on narrow rows (e.g. 0.30 m) the band does not
    reach the neighbouring row one spacing further out.
    """
    return min(params.spacing_tolerance_m, 0.45 * params.expected_row_spacing_m)


def _hypothesis_table(seed: int, iterations: int) -> np.ndarray:
    """(iterations, 2) uniforms in [0, 1) from ``np.random.default_rng(seed)``, cached."""
    key = (seed, iterations)
    tab = _TABLE_CACHE.get(key)
    if tab is None:
        tab = np.random.default_rng(seed).random((iterations, 2))
        if len(_TABLE_CACHE) > 16:
            _TABLE_CACHE.clear()
        _TABLE_CACHE[key] = tab
    return tab


def _fold_angle(phi):
    """Fold a line direction into (-pi/2, pi/2] (a line's direction is defined modulo pi)."""
    return phi - np.pi * np.ceil((phi - np.pi / 2) / np.pi)


# ---------------------------------------------------------------- stages


def scan_to_points(
    ranges,
    angle_min: float,
    angle_increment: float,
    range_min: float = 0.0,
    range_max: float = math.inf,
) -> tuple[np.ndarray, int]:
    """LaserScan ranges -> (N, 2) points in the scan frame and the number of dropped beams.

    Beam i: bearing ``a_i = angle_min + i * angle_increment``, point ``(r_i cos a_i, r_i sin a_i)``.
    A beam is dropped (and counted) if r is NaN/inf, r <= 0, r < range_min or r > range_max.
    """
    try:
        r = np.asarray(ranges, dtype=float).ravel()
    except (TypeError, ValueError):
        logger.warning("scan ranges are not numeric; scan ignored")
        return np.zeros((0, 2)), 0
    n = r.size
    if not (math.isfinite(angle_min) and math.isfinite(angle_increment)):
        logger.warning("scan angle_min/angle_increment not finite; %d beams dropped", n)
        return np.zeros((0, 2)), n
    lo = float(range_min) if (range_min is not None and range_min == range_min and range_min > 0) else 0.0
    hi = float(range_max) if (range_max is not None and range_max == range_max and range_max > 0) else math.inf
    ok = (r > 0.0) & (r >= lo) & (r <= hi) & (r < math.inf)
    c, s = _beam_trig(float(angle_min), float(angle_increment), n)
    rv = r[ok]
    xy = np.empty((rv.size, 2))
    xy[:, 0] = rv * c[ok]
    xy[:, 1] = rv * s[ok]
    return xy, int(n - rv.size)


def estimate_corridor(xy: np.ndarray, params: RowDetectorParams) -> tuple[float, float, float]:
    """Prior-free corridor: ``(phi0, d_left0, d_right0)`` from a projection-profile search.

    For candidate directions ``theta`` the lateral coordinates ``u = -x sin(theta) + y cos(theta)``
    are binned (bin b = ``corridor_bin_m``) into a histogram ``h_theta`` over
    ``|u| <= expected_row_spacing_m + width_tolerance_m``, smoothed with the kernel [1, 2, 1]
    (a row band of +-1.5 b that still peaks on the row's own bin). A corridor hypothesis is a pair of bin centres ``v_l > 0 > v_r`` (base_link between
    the rows) with ``|v_l - v_r - expected_row_spacing_m| <= width_tolerance_m``; its score is
    ``hs_theta(v_l) + hs_theta(v_r)``, the points on the two row bands. The best (theta, pair) is
    taken on a coarse angle grid over ``|theta| <= max_row_angle_rad``, then refined on a fine grid
    around it. Parallel rows at the expected spacing line up only at their true direction.
    At most ``angle_search_max_points`` points (an even stride through the scan) are used.
    With fewer than 3 points: ``(0, +s/2, -s/2)``.
    """
    half = 0.5 * params.expected_row_spacing_m
    if xy.shape[0] < 3:
        return 0.0, half, -half
    m = params.angle_search_max_points
    if xy.shape[0] > m:
        xy = xy[:: int(math.ceil(xy.shape[0] / m))]
    amax = params.max_row_angle_rad
    coarse = _angle_grid(amax, params.angle_search_coarse_step_rad)
    best, vl, vr, score = _corridor_scores(xy, coarse, params)
    if params.angle_search_fine_step_rad <= 0:
        return (best, vl, vr) if score > 0 else (0.0, half, -half)
    fine = best + _angle_grid(params.angle_search_coarse_step_rad, params.angle_search_fine_step_rad)
    fine = fine[np.abs(fine) <= amax]
    if fine.size == 0:
        fine = np.array([best])
    theta, vl, vr, score = _corridor_scores(xy, fine, params)
    if score <= 0:
        return 0.0, half, -half
    return theta, vl, vr


def estimate_row_angle(xy: np.ndarray, params: RowDetectorParams) -> float:
    """The row direction ``phi0`` of :func:`estimate_corridor`."""
    return estimate_corridor(xy, params)[0]


def _angle_grid(half_range: float, step: float) -> np.ndarray:
    key = (half_range, step)
    g = _ANGLE_GRID_CACHE.get(key)
    if g is None:
        k = int(math.floor(half_range / step + 1e-9))
        g = step * np.arange(-k, k + 1)
        if len(_ANGLE_GRID_CACHE) > 16:
            _ANGLE_GRID_CACHE.clear()
        _ANGLE_GRID_CACHE[key] = g
    return g


def _corridor_pairs(params: RowDetectorParams) -> tuple:
    """(nb, half_range, bin, left bins, right bins, bin centres) of the corridor template (cached)."""
    b = params.corridor_bin_m
    s = params.expected_row_spacing_m
    tol = params.width_tolerance_m
    key = (b, s, tol)
    hit = _CORRIDOR_CACHE.get(key)
    if hit is None:
        nb = int(math.ceil(2.0 * (s + tol) / b))
        u0 = nb * b / 2.0
        centres = -u0 + b * (np.arange(nb) + 0.5)
        lb, rb = np.meshgrid(np.arange(nb), np.arange(nb), indexing="ij")
        w = centres[lb] - centres[rb]
        ok = (centres[lb] > 0) & (centres[rb] < 0) & (np.abs(w - s) <= tol + 1e-9)
        # order the pairs by |centre| so that ties go to the most central corridor
        cen = np.abs(centres[lb] + centres[rb])[ok]
        order = np.argsort(cen, kind="stable")
        hit = (nb, u0, b, lb[ok][order], rb[ok][order], centres)
        if len(_CORRIDOR_CACHE) > 16:
            _CORRIDOR_CACHE.clear()
        _CORRIDOR_CACHE[key] = hit
    return hit


def _corridor_scores(xy: np.ndarray, thetas: np.ndarray, params: RowDetectorParams) -> tuple[float, float, float, float]:
    nb, u0, b, lbin, rbin, centres = _corridor_pairs(params)
    na = thetas.size
    inv = 1.0 / b
    # bins 1..nb cover |u| <= u0; 0 and nb + 1 collect everything outside (discarded)
    key = (thetas.size, float(thetas[0]), float(thetas[-1]), b, u0)
    proj = _PROJ_CACHE.get(key)
    if proj is None:
        proj = np.stack((-np.sin(thetas) * inv, np.cos(thetas) * inv, np.full(na, u0 * inv + 1.0)))
        if len(_PROJ_CACHE) > 64:
            _PROJ_CACHE.clear()
        _PROJ_CACHE[key] = proj
    u = xy @ proj[:2]
    u += proj[2]
    np.clip(u, 0.0, nb + 1.0, out=u)
    idx = u.astype(np.intp)
    idx += np.arange(na) * (nb + 2)
    h = np.bincount(idx.ravel(), minlength=na * (nb + 2)).reshape(na, nb + 2)
    hs = h[:, :-2] + 2 * h[:, 1:-1] + h[:, 2:]  # hs[:, k]: [1, 2, 1]-weighted band around bin k + 1
    score = hs[:, lbin] + hs[:, rbin]  # (A, pairs)
    flat = int(np.argmax(score))
    # ties over angles: smallest |theta| (np.argmax takes the first of equal maxima)
    a, k = divmod(flat, lbin.size)
    best = score[a, k]
    ties = np.flatnonzero(score.max(1) == best)
    if ties.size > 1:
        a = int(ties[np.argmin(np.abs(thetas[ties]))])
        k = int(np.argmax(score[a]))
    return float(thetas[a]), float(centres[lbin[k]]), float(centres[rbin[k]]), float(best)


def kmeans_1d(u: np.ndarray, k: int, iters: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lloyd's K-means on scalars. Returns (labels, centroids ascending, counts).

    Centroids start evenly spaced over [min(u), max(u)]; each iteration assigns every value to
    the nearest centroid and moves each non-empty centroid to the mean of its members. In 1-D the
    clusters are contiguous runs of the sorted values split at the midpoints between centroids,
    so one iteration is a ``bisect`` plus prefix sums (O(K log N)); it stops early once the
    centroids no longer move. A value exactly on a midpoint goes to the lower cluster.
    """
    u = np.asarray(u, dtype=float).ravel()
    if u.size == 0:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
    c, mids, cnt = _kmeans_1d_runs(u, k, iters)
    lab = np.searchsorted(np.array(mids), u, side="left") if mids else np.zeros(u.size, np.int64)
    return lab, np.array(c), np.array(cnt, np.int64)


def _kmeans_1d_runs(u: np.ndarray, k: int, iters: int) -> tuple[list[float], list[float], list[int]]:
    """K-means core of :func:`kmeans_1d`: (centroids, midpoints between them, counts) as lists."""
    n = u.size
    k = max(1, min(int(k), n))
    su = np.sort(u)
    lo, hi = float(su[0]), float(su[-1])
    if k == 1 or hi <= lo:
        return [float(su.mean())], [], [n]
    # the iterations touch only K numbers: plain Python on the sorted list and its prefix sums
    sl = su.tolist()
    cs = [0.0]
    cs.extend(itertools.accumulate(sl))
    c = [lo + (hi - lo) * i / (k - 1.0) for i in range(k)]
    edges: list[int] = []
    for _ in range(max(1, iters)):
        edges = [0] + [bisect.bisect_right(sl, 0.5 * (c[i] + c[i + 1])) for i in range(k - 1)] + [n]
        new = [
            (cs[edges[i + 1]] - cs[edges[i]]) / (edges[i + 1] - edges[i]) if edges[i + 1] > edges[i] else c[i]
            for i in range(k)
        ]
        new.sort()
        if new == c:
            break
        c = new
    mids = [0.5 * (c[i] + c[i + 1]) for i in range(k - 1)]
    edges = [0] + [bisect.bisect_right(sl, m) for m in mids] + [n]
    return c, mids, [edges[i + 1] - edges[i] for i in range(k)]


def _tls_from_moments(mom: np.ndarray) -> tuple[float, float, float, float, float]:
    """(d, phi, mean_x, mean_y, n) of the TLS line from the 3x3 moment matrix of [x, y, 1]."""
    k = mom[2, 2]
    mx, my = mom[0, 2] / k, mom[1, 2] / k
    sxx = mom[0, 0] - k * mx * mx
    syy = mom[1, 1] - k * my * my
    sxy = mom[0, 1] - k * mx * my
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    if phi > math.pi / 2:
        phi -= math.pi
    elif phi <= -math.pi / 2:
        phi += math.pi
    d = -mx * math.sin(phi) + my * math.cos(phi)
    return d, phi, mx, my, k


def fit_line_tls(xy: np.ndarray) -> tuple[float, float]:
    """Total-least-squares line through points: returns (d, phi) in the module's convention.

    With centroid m and scatter S, the direction is the major axis:
    ``phi = atan2(2 S_xy, S_xx - S_yy) / 2`` folded into (-pi/2, pi/2]; ``d = n(phi) . m``.
    """
    xyh = np.column_stack((xy[:, 0], xy[:, 1], np.ones(xy.shape[0])))
    d, phi, *_ = _tls_from_moments(xyh.T @ xyh)
    return d, phi


def fit_line_ransac(
    xy: np.ndarray, params: RowDetectorParams, phi_ref: float | None = None
) -> LineFit | None:
    """RANSAC (MSAC score) + TLS refit of one row line; None if under ``min_inliers`` inliers.

    All ``ransac_iterations`` hypotheses are scored at once: for hypothesis h through points
    ``p_i, p_j`` with normal ``n_h`` and offset ``c_h = n_h . p_i`` the residual matrix is
    ``R[k, h] = n_h . p_k - c_h`` (N x iterations, one matrix product of the homogeneous points
    ``[x, y, 1]`` with ``[n_h; -c_h]``); cost_h = ``sum_k min(R[k,h]^2, t^2)``.
    Hypotheses with ``|phi_h| > max_row_angle_rad``, with ``|phi_h - phi_ref| > max_angle_deviation_rad``
    (when a reference direction ``phi_ref`` is given), or through coincident points are discarded,
    and so is a final line outside these limits.
    The fit covariance of (d, phi) is the first-order TLS one: ``var(phi) = s2 / sum (s_k - s_mean)^2``,
    ``var(d) = s2 / k + s_mean^2 var(phi)``, ``cov(d, phi) = -s_mean var(phi)`` with ``s`` the
    inliers' along-row coordinate and ``s2`` their residual variance.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[0] < max(2, params.min_inliers):
        return None
    xyh = np.empty((xy.shape[0], 3))
    xyh[:, :2] = xy[:, :2]
    xyh[:, 2] = 1.0
    return _ransac_h(xyh, params, phi_ref)


def _hypothesis_pairs(seed: int, iterations: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), i != j, of the RANSAC hypotheses for n points (cached)."""
    key = (seed, iterations, n)
    hit = _PAIR_CACHE.get(key)
    if hit is None:
        tab = _hypothesis_table(seed, iterations)
        i = np.minimum((tab[:, 0] * n).astype(np.int64), n - 1)
        j = (i + 1 + np.minimum((tab[:, 1] * (n - 1)).astype(np.int64), n - 2)) % n
        hit = (i, j)
        if len(_PAIR_CACHE) > 512:
            _PAIR_CACHE.clear()
        _PAIR_CACHE[key] = hit
    return hit


def _ransac_h(xyh: np.ndarray, params: RowDetectorParams, phi_ref: float | None = None) -> LineFit | None:
    """:func:`fit_line_ransac` on homogeneous points ``[x, y, 1]`` (N, 3)."""
    n = xyh.shape[0]
    if n < max(2, params.min_inliers):
        return None
    thr = params.ransac_inlier_threshold_m
    i, j = _hypothesis_pairs(params.seed, params.ransac_iterations, n)
    p1 = xyh[i]
    t = xyh[j] - p1
    tx, ty = t[:, 0], t[:, 1]
    norm = np.sqrt(tx * tx + ty * ty)
    # |phi_h| <= amax  <=>  |t_y| <= tan(amax) |t_x|   (direction folded to forward)
    good = (norm > 1e-9) & (np.abs(ty) <= math.tan(params.max_row_angle_rad) * np.abs(tx))
    if phi_ref is not None:
        cr, sr = math.cos(phi_ref), math.sin(phi_ref)
        good &= np.abs(ty * cr - tx * sr) <= math.tan(params.max_angle_deviation_rad) * np.abs(tx * cr + ty * sr)
    if not good.any():
        return None
    norm[~good] = 1.0
    hyp = np.empty((3, tx.size))
    np.divide(-ty, norm, out=hyp[0])
    np.divide(tx, norm, out=hyp[1])
    hyp[2] = -(hyp[0] * p1[:, 0] + hyp[1] * p1[:, 1])
    # (N, H) residual matrix in float32 (scoring only; the refit below is float64). Hypotheses are
    # scored on at most ransac_score_points points (an even stride through the side's points);
    # the inliers of the winner are then taken from all points.
    stride = max(1, -(-n // params.ransac_score_points))
    r = xyh[::stride].astype(np.float32) @ hyp.astype(np.float32)
    np.abs(r, out=r)
    np.minimum(r, np.float32(thr), out=r)
    cost = np.einsum("ij,ij->j", r, r)
    cost[~good] = np.inf
    best = int(np.argmin(cost))
    inl = np.abs(xyh @ hyp[:, best]) < thr
    if int(np.count_nonzero(inl)) < params.min_inliers:
        return None
    sel = xyh[inl]
    d, phi, mx, my, k = _tls_from_moments(sel.T @ sel)
    for _ in range(params.refit_iterations):
        res = xyh @ np.array([-math.sin(phi), math.cos(phi), -d])
        new = np.abs(res) < thr
        if int(np.count_nonzero(new)) < params.min_inliers or np.array_equal(new, inl):
            break
        inl = new
        sel = xyh[inl]
        d, phi, mx, my, k = _tls_from_moments(sel.T @ sel)
    if abs(phi) > params.max_row_angle_rad:
        return None
    if phi_ref is not None and abs(_fold_angle(phi - phi_ref)) > params.max_angle_deviation_rad:
        return None
    mom = sel.T @ sel
    sphi, cphi = math.sin(phi), math.cos(phi)
    h = np.array([-sphi, cphi, -d])
    g = np.array([cphi, sphi, 0.0])
    rss = max(float(h @ mom @ h), 0.0)
    k = int(sel.shape[0])
    s = sel @ g  # along-row coordinate of the inliers
    s_mean = mx * cphi + my * sphi
    ss = max(float(g @ mom @ g) - k * s_mean * s_mean, 1e-9)
    sigma2 = max(rss / max(k - 2, 1), 1e-8)
    var_phi = sigma2 / ss
    cov = np.array(
        [
            [sigma2 / k + s_mean * s_mean * var_phi, -s_mean * var_phi],
            [-s_mean * var_phi, var_phi],
        ]
    )
    return LineFit(
        d=float(d),
        phi=float(phi),
        inliers=k,
        rms=math.sqrt(rss / k),
        n_points=int(n),
        covariance=cov,
        extent=(float(s.min()), float(s.max())),
    )


def centerline_from_lines(d_l: float, phi_l: float, d_r: float, phi_r: float) -> tuple[float, float, float]:
    """Bisector of two row lines: (centerline_offset, centerline_angle, row_width).

    ``delta = phi_l - phi_r``; offset ``(d_l + d_r) / (2 cos(delta/2))``, angle
    ``(phi_l + phi_r) / 2``, width ``(d_l - d_r) / cos(delta/2)``.
    """
    half = 0.5 * (phi_l - phi_r)
    ch = math.cos(half)
    if ch < 1e-6:
        ch = 1e-6
    return (d_l + d_r) / (2.0 * ch), 0.5 * (phi_l + phi_r), (d_l - d_r) / ch


def ramp(err: float, tol: float) -> float:
    """1 for err <= tol, falling linearly to 0 at err = 2 tol (the confidence ramps)."""
    return float(min(1.0, max(0.0, 2.0 - err / tol)))


def row_confidence(
    left: LineFit | None, right: LineFit | None, row_width: float, params: RowDetectorParams
) -> float:
    """Detection confidence in [0, 1] (definition in the module docstring)."""
    if left is None and right is None:
        return 0.0
    full = float(params.full_support_inliers)
    if left is None or right is None:
        one = left if left is not None else right
        return 0.5 * min(1.0, one.inliers / full)
    return corridor_confidence(min(1.0, left.inliers / full), min(1.0, right.inliers / full), row_width,
                               left.phi, right.phi, params)


def corridor_confidence(q_left: float, q_right: float, row_width: float, phi_left: float, phi_right: float,
                        params: RowDetectorParams) -> float:
    """``sqrt(q_l q_r) * ramp(|width - spacing|, width_tol) * ramp(|phi_l - phi_r|, angle_tol)``.

    The two-row confidence of the module docstring, for any pair of lines: the detector applies it
    to this scan's fitted lines, the row tracker to its tracked lines with this scan's support.
    """
    q = math.sqrt(max(q_left, 0.0) * max(q_right, 0.0))
    w = ramp(abs(row_width - params.expected_row_spacing_m), params.width_tolerance_m)
    a = ramp(abs(phi_left - phi_right), params.angle_tolerance_rad)
    return float(q * w * a)


# ---------------------------------------------------------------- pipeline


def _valid_side(side) -> tuple[float, float] | None:
    if side is None:
        return None
    try:
        d, phi = float(side[0]), float(side[1])
    except (TypeError, ValueError, IndexError):
        return None
    if not (math.isfinite(d) and math.isfinite(phi)) or abs(phi) >= math.pi / 2:
        return None
    return d, phi


def _reference_lines(
    pts: np.ndarray, params: RowDetectorParams, prior
) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float], bool]:
    """(left ref, right ref, centre ref) as (d, phi), and whether the prior was used."""
    half = 0.5 * params.expected_row_spacing_m
    if isinstance(prior, RowDetection):
        prior = RowPrior.from_detection(prior)
    left = right = None
    width = 2.0 * half
    if prior is not None:
        left = _valid_side(getattr(prior, "left", None))
        right = _valid_side(getattr(prior, "right", None))
        try:
            w = float(getattr(prior, "row_width", None))
        except (TypeError, ValueError):
            w = math.nan
        if math.isfinite(w) and w > 0:
            width = w
        if left is None and right is None:
            logger.warning("row prior has no usable line; using the prior-free reference")
    if left is not None and right is not None:
        c, a, _ = centerline_from_lines(left[0], left[1], right[0], right[1])
        return left, right, (c, a), True
    if left is not None:
        return left, (left[0] - width, left[1]), (left[0] - 0.5 * width, left[1]), True
    if right is not None:
        return (right[0] + width, right[1]), right, (right[0] + 0.5 * width, right[1]), True
    phi0, dl, dr = estimate_corridor(pts, params)
    return (dl, phi0), (dr, phi0), (0.5 * (dl + dr), phi0), False


def _side_cluster(
    pts: np.ndarray, ref: tuple[float, float], params: RowDetectorParams, u: np.ndarray | None = None
) -> np.ndarray:
    """Spacing filter + K-means on one side's points; returns the row cluster's points.

    ``u``: the points' lateral coordinate ``n(phi_ref) . p`` when already computed.
    """
    d0, phi0 = ref
    if u is None:
        u = pts[:, 1] * math.cos(phi0) - pts[:, 0] * math.sin(phi0)
    band = np.abs(u - d0) <= band_half_width(params)
    ub = u[band]
    if ub.size < params.min_inliers:
        return pts[band]
    c, mids, n = _kmeans_1d_runs(ub, params.kmeans_clusters, params.kmeans_iters)
    big = [m >= params.min_inliers for m in n]
    if not any(big):
        big = [m > 0 for m in n]
    row = min((abs(ci - d0), i) for i, ci in enumerate(c) if big[i])[1]
    keep = [abs(ci - c[row]) <= params.kmeans_merge_m for ci in c]
    if all(keep):
        return pts[band]
    # the kept clusters are a contiguous run a..b of the sorted centroids: (mids[a-1], mids[b]]
    a, b = keep.index(True), len(keep) - 1 - keep[::-1].index(True)
    if a > 0:
        band &= u > mids[a - 1]
    if b < len(c) - 1:
        band &= u <= mids[b]
    return pts[band]


def _fit_sides(pts, xyh, ref_l, ref_r, ref_c, params) -> tuple[LineFit | None, LineFit | None]:
    """Left/right split at the reference centerline, then spacing band + K-means + RANSAC per side."""
    uc = pts[:, 1] * math.cos(ref_c[1]) - pts[:, 0] * math.sin(ref_c[1])
    is_left = uc > ref_c[0]
    is_right = ~is_left
    shared = ref_l[1] == ref_c[1] == ref_r[1]  # one lateral coordinate serves all three lines
    left = _ransac_h(_side_cluster(xyh[is_left], ref_l, params, uc[is_left] if shared else None), params, ref_l[1])
    right = _ransac_h(
        _side_cluster(xyh[is_right], ref_r, params, uc[is_right] if shared else None), params, ref_r[1]
    )
    return left, right


def _empty(n_invalid: int, n_points: int = 0, reason: str = "") -> RowDetection:
    if reason:
        logger.warning("row detection: %s; no rows detected", reason)
    return RowDetection(n_invalid_beams=int(n_invalid), n_points=int(n_points))


def _detect_core(pts: np.ndarray, params: RowDetectorParams, prior, n_invalid: int) -> RowDetection:
    """The pipeline on finite, windowed (N, 2) points."""
    n_pts = pts.shape[0]
    if n_pts < params.min_inliers:
        return _empty(n_invalid, n_pts, reason=f"only {n_pts} usable points")
    xyh = np.empty((n_pts, 3))
    xyh[:, :2] = pts
    xyh[:, 2] = 1.0
    ref_l, ref_r, ref_c, used_prior = _reference_lines(pts, params, prior)
    left, right = _fit_sides(pts, xyh, ref_l, ref_r, ref_c, params)
    if used_prior and params.prior_fallback and (left is None or right is None):
        # the prior may be stale or wrong: retry prior-free and keep whichever sees more rows
        ref2 = _reference_lines(pts, params, None)
        l2, r2 = _fit_sides(pts, xyh, *ref2[:3], params)
        if (l2 is not None) + (r2 is not None) > (left is not None) + (right is not None):
            left, right, ref_c, used_prior = l2, r2, ref2[2], False

    det = RowDetection(
        left=left,
        right=right,
        n_invalid_beams=int(n_invalid),
        n_points=int(n_pts),
        reference_angle=float(ref_c[1]),
        used_prior=used_prior,
    )
    if left is not None and right is not None:
        det.centerline_offset, det.centerline_angle, det.row_width = centerline_from_lines(
            left.d, left.phi, right.d, right.phi
        )
    elif left is not None or right is not None:
        width = params.expected_row_spacing_m
        if isinstance(prior, RowDetection):
            pw = prior.row_width if (prior.left is not None and prior.right is not None) else None
        else:
            pw = getattr(prior, "row_width", None) if prior is not None else None
        try:
            pw = float(pw)
        except (TypeError, ValueError):
            pw = math.nan
        if math.isfinite(pw) and pw > 0:
            width = pw
        one = left if left is not None else right
        sign = -1.0 if left is not None else 1.0
        det.centerline_offset = one.d + sign * 0.5 * width
        det.centerline_angle = one.phi
        det.row_width = width
    else:
        logger.debug("row detection: no line with %d inliers in %d points", params.min_inliers, n_pts)
    det.confidence = row_confidence(left, right, det.row_width, params)
    full = float(params.full_support_inliers)
    det.support_left = min(1.0, left.inliers / full) if left is not None else 0.0
    det.support_right = min(1.0, right.inliers / full) if right is not None else 0.0
    return det


def detect_rows_from_points(
    xy,
    params: RowDetectorParams | None = None,
    prior: RowPrior | RowDetection | None = None,
    n_invalid_beams: int = 0,
) -> RowDetection:
    """Detect the left/right rows in (N, 2) base_link points (x forward, y left, metres).

    Rows of ``xy`` with a non-finite coordinate are dropped and added to ``n_invalid_beams``;
    points outside ``max_range_m`` or the forward window are left out. ``prior``: expected lines
    (e.g. the tracker's state, or the previous :class:`RowDetection`) used for the split and the
    spacing band; without it the row direction is searched (see :func:`estimate_corridor`).
    Use this entry for point clouds on irregular bearings (no LaserScan grid).
    """
    params = params or RowDetectorParams()
    try:
        pts = np.asarray(xy, dtype=float)
    except (TypeError, ValueError):
        return _empty(n_invalid_beams, reason="points are not numeric")
    if pts.size == 0:
        return _empty(n_invalid_beams, reason="empty scan")
    if pts.ndim != 2 or pts.shape[1] < 2:
        return _empty(n_invalid_beams, reason=f"points must be (N, 2), got shape {pts.shape}")
    pts = pts[:, :2]
    fin = np.isfinite(pts).all(1)
    if not fin.all():
        n_invalid_beams += int((~fin).sum())
        pts = pts[fin]
    det = _detect_core(np.ascontiguousarray(pts[_window(pts, params)]), params, prior, n_invalid_beams)
    det.points = pts
    return det


def _window(pts: np.ndarray, params: RowDetectorParams) -> np.ndarray:
    """Mask of the finite points within ``max_range_m`` and the forward window used for the fit."""
    x, y = pts[:, 0], pts[:, 1]
    with np.errstate(over="ignore"):  # absurd ranges overflow to inf, which the window drops
        return (x >= params.min_forward_m) & (x <= params.max_forward_m) & (x * x + y * y <= params.max_range_m**2)


def detect_rows(
    ranges,
    angle_min: float,
    angle_increment: float,
    params: RowDetectorParams | None = None,
    range_min: float = 0.0,
    range_max: float = math.inf,
    prior: RowPrior | RowDetection | None = None,
    origin_x_m: float = 0.0,
) -> RowDetection:
    """Detect the crop rows in one LaserScan's ranges; points, window and lines in base_link.

    Beam i points at ``angle_min + i * angle_increment`` from the scan's origin, which lies
    ``origin_x_m`` ahead of base_link (a LiDAR mounted there, the ``laser`` frame; no lateral offset, no
    rotation): a point is ``(origin_x_m + r cos a_i, r sin a_i)``. Beams that are NaN, inf, <= 0 or
    outside [range_min, range_max] are dropped and counted in ``n_invalid_beams``. See the module
    docstring for the pipeline and :func:`detect_rows_from_points` for ``prior``.
    """
    params = params or RowDetectorParams()
    xy, n_bad = scan_to_points(ranges, angle_min, angle_increment, range_min, range_max)
    if origin_x_m:
        xy[:, 0] += float(origin_x_m)
    if xy.shape[0] == 0:
        return _empty(n_bad, reason="no valid beams in scan")
    det = _detect_core(xy[_window(xy, params)], params, prior, n_bad)  # xy is finite by construction
    det.points = xy
    return det


def detect_rows_from_scan(
    scan, params: RowDetectorParams | None = None, prior: RowPrior | RowDetection | None = None,
    origin_x_m: float = 0.0,
) -> RowDetection:
    """:func:`detect_rows` on an :class:`agrinav.msgs.LaserScan` (uses its range_min/range_max).

    A ``range_max`` of 0 (unset) means no upper limit. If ``angle_max`` disagrees with
    ``angle_min + (len(ranges) - 1) * angle_increment`` by more than one increment a warning is
    logged and the per-beam formula ``angle_min + i * angle_increment`` is trusted.
    """
    try:
        ranges = np.asarray(scan.ranges, dtype=float).ravel()
        amin, inc = float(scan.angle_min), float(scan.angle_increment)
        rmin, rmax = float(scan.range_min), float(scan.range_max)
    except (AttributeError, TypeError, ValueError):
        return _empty(0, reason="malformed LaserScan")
    n = ranges.size
    amax = float(getattr(scan, "angle_max", math.nan))
    if n > 1 and math.isfinite(amax) and math.isfinite(inc) and abs(amin + (n - 1) * inc - amax) > abs(inc) * 1.01:
        logger.warning(
            "LaserScan angle_max %.4f does not match %d beams from %.4f by %.5f", amax, n, amin, inc
        )
    if not rmax > 0:
        rmax = math.inf
    return detect_rows(ranges, amin, inc, params, rmin, rmax, prior, origin_x_m)
