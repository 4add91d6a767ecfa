"""LiDAR evidence for weed detections: the LiDAR-camera bridge's ground-plane filter and confidence fusion.

The spec's third and fourth bridge mechanisms: "LiDAR can segment points that rise above the soil
ground plane. Any above-ground cluster within the inter-row zone is a candidate weed" and "if the
detector predicts a weed at a pixel location where the LiDAR point cloud shows no physical return, the
detection is downweighted ...; if both modalities agree ..., confidence is boosted. This fusion operates
as an additional term in the confidence gate".

Our LiDAR scans a horizontal plane ``mount_height_m`` (0.2 m) above the paddy, so it never sees the
ground: "rises above the ground plane" becomes "is taller than the scan plane". What it can say:

**Candidates (mechanism 3).** A return inside the row corridor of ``/crop_row_state`` - between its left
and right row lines, at least ``row_clearance_m`` from both - is a tall object that is not a rice row: a
candidate weed. With the row lines ``n_k . p = d_k`` in base_link (``n = (-sin a, cos a)``, left row
``k = L`` at ``d_L > 0``, right ``k = R``), a point p is in the corridor when

.. math:: n_L \\cdot p \\le d_L - c \\quad\\text{and}\\quad n_R \\cdot p \\ge d_R + c .

**Fusion (mechanism 4)**, for a weed detection with score s and ground footprint F in the corridor,
against the scans of the last ``window_s`` (all in the odom frame):

* *supported*: a candidate return lies in F grown by ``tolerance_m`` (returns within the rice margin of a
  remembered rice box do not count: they may be its leaves): :math:`s' = \\min(1, s + b)`;
* *contradicted*: no candidate in F, and a beam passed over F's centre c unobstructed - its range
  exceeds :math:`|c - o| + ` ``tolerance_m`` (o: the LiDAR) - while c was in that scan's corridor:
  :math:`s' = \\max(0, s - p)`;
* otherwise (outside the corridor, beyond ``max_range_m``, behind a row): :math:`s' = s`.

with b = ``boost`` and p = ``penalty``. Both default to 0: the spec gives no values, and the
penalty has a known price - weeds shorter than the scan plane (half of the simulator's, heights
0.05-0.35 m) always look "contradicted". docs/SPRAYING.md gives the measured consequence of turning
them on. Rice scores are never changed: the rice veto reads every rice box at any score, and this
module never sees them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check
from agrinav.spray import geometry

SUPPORTED = 1
NEUTRAL = 0
CONTRADICTED = -1


@dataclass
class LidarEvidenceParams:
    """The bridge's LiDAR term in the weed confidence gate (off by default: boost = penalty = 0)."""

    boost: float = 0.0  # added to a weed score that a LiDAR candidate return supports (spec: "boosted")
    penalty: float = 0.0  # subtracted from a weed score where the LiDAR saw nothing (spec: "downweighted")
    row_clearance_m: float = 0.08  # m; returns closer than this to a row line belong to the row (rice)
    tolerance_m: float = 0.03  # m; footprints grow by this when looking for returns; beams must clear centres by it
    max_range_m: float = 3.0  # m; evidence only from returns and beams within this range of the LiDAR
    window_s: float = 0.5  # s; scans within this time of a frame's stamp give it evidence
    row_max_age_s: float = 0.15  # s; a row state this much older or newer than a scan does not place it

    def validate(self) -> None:
        check(0.0 <= self.boost <= 0.5, "boost", "must be in [0, 0.5]: more would lift any weed box over the gate")
        check(0.0 <= self.penalty <= 1.0, "penalty", "must be in [0, 1]")
        check(self.row_clearance_m >= 0, "row_clearance_m", "must be >= 0 m")
        check(self.tolerance_m >= 0, "tolerance_m", "must be >= 0 m")
        check(self.max_range_m > 0, "max_range_m", "must be > 0 m")
        check(self.window_s > 0, "window_s", "must be > 0 s")
        check(self.row_max_age_s > 0, "row_max_age_s", "must be > 0 s")

    @property
    def enabled(self) -> bool:
        return self.boost > 0 or self.penalty > 0


@dataclass
class ScanEvidence:
    """One scan in the odom frame: LiDAR origin (2,), the first beam's heading and the increment (beam i
    points at ``heading0 + i * increment``), free ranges (B,), the corridor's row lines as (normal (2,),
    distance) pairs, and the candidate returns (M, 2)."""

    stamp: float
    origin: np.ndarray
    heading0: float
    increment: float
    free: np.ndarray
    left: tuple[np.ndarray, float]
    right: tuple[np.ndarray, float]
    candidates: np.ndarray


def in_corridor(points: np.ndarray, left: tuple[np.ndarray, float], right: tuple[np.ndarray, float],
                clearance: float) -> np.ndarray:
    """(M, 2) points -> (M,) bool: between the row lines, at least ``clearance`` from each."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    (nl, dl), (nr, dr) = left, right
    return (p @ nl <= dl - clearance) & (p @ nr >= dr + clearance)


def row_lines_odom(left: tuple[float, float], right: tuple[float, float],
                   pose: tuple[float, float, float]) -> tuple[tuple[np.ndarray, float], tuple[np.ndarray, float]]:
    """The corridor's row lines, (distance, angle) in base_link at ``pose`` (odom), as odom lines (n, d)."""
    x, y, yaw = pose
    return (geometry.line_to_parent(geometry.row_line(*left), x, y, yaw),
            geometry.line_to_parent(geometry.row_line(*right), x, y, yaw))


def scan_problem(n_beams: int, angle_min: float, angle_increment: float, range_min: float,
                 range_max: float) -> str | None:
    """Why a LaserScan cannot give evidence (None: it can)."""
    if n_beams < 2:
        return "fewer than 2 beams"
    if not (math.isfinite(angle_min) and math.isfinite(angle_increment) and angle_increment > 0):
        return "angle_min / angle_increment not finite, or angle_increment <= 0"
    if angle_increment * (n_beams - 1) > 2 * math.pi + 1e-9:
        return "beams span more than a full turn"
    if not (math.isfinite(range_min) and range_min >= 0 and range_max > range_min):
        return "range_min / range_max invalid"
    return None


def scan_evidence(stamp: float, ranges, angle_min: float, angle_increment: float, range_min: float,
                  range_max: float, pose: tuple[float, float, float], lidar_x_m: float,
                  left: tuple[np.ndarray, float], right: tuple[np.ndarray, float],
                  params: LidarEvidenceParams) -> ScanEvidence:
    """A LaserScan (ranges in the laser frame = base_link shifted ``lidar_x_m`` ahead) taken at ``pose``
    (odom), with the corridor's row lines ``left`` / ``right`` in odom (:func:`row_lines_odom`). Check
    the scan with :func:`scan_problem` first.

    A return is a range in [``range_min``, ``range_max``] (ROS's rule); a beam's free range is its
    return, or ``min(range_max, max_range_m)`` for +inf (nothing within the scanner's range - or a
    dropped beam: a dropout reads as free space); anything else (NaN, -inf, out of limits) frees nothing."""
    x, y, yaw = pose
    r = np.asarray(ranges, np.float64).reshape(-1)
    beam = angle_min + angle_increment * np.arange(len(r))
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(r) & (r >= range_min) & (r <= range_max) & (r > 0)
        near = hit & (r <= params.max_range_m)
    free = np.zeros(len(r))
    free[hit] = np.minimum(r[hit], params.max_range_m)
    free[np.isposinf(r)] = min(float(range_max), params.max_range_m)
    ox, oy = x + lidar_x_m * math.cos(yaw), y + lidar_x_m * math.sin(yaw)
    headings = yaw + beam
    pts = np.stack([ox + r[near] * np.cos(headings[near]), oy + r[near] * np.sin(headings[near])], axis=1)
    cand = pts[in_corridor(pts, left, right, params.row_clearance_m)]
    return ScanEvidence(stamp, np.array([ox, oy]), yaw + angle_min, angle_increment, free, left, right, cand)


def _points_in(quads: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 4, 2) convex quads x (M, 2) points -> (N, M) bool."""
    if len(points) == 0 or len(quads) == 0:
        return np.zeros((len(quads), len(points)), bool)
    return geometry.contains(quads, np.repeat(points[:, None, :], 4, axis=1))


def weed_evidence(footprints: np.ndarray, scans: list[ScanEvidence], params: LidarEvidenceParams,
                  rice: np.ndarray | None = None, rice_margin_m: float = 0.0) -> np.ndarray:
    """(N, 4, 2) weed footprints (odom) -> (N,) SUPPORTED / CONTRADICTED / NEUTRAL (module docstring).

    ``rice``: rice footprints (odom); a candidate return within ``rice_margin_m`` of one may be that rice
    plant's leaves and supports nothing."""
    fp = np.asarray(footprints, np.float64).reshape(-1, 4, 2)
    out = np.full(len(fp), NEUTRAL, np.int64)
    if not len(fp) or not scans:
        return out
    rice_zone = None
    if rice is not None and len(rice):
        r = np.asarray(rice, np.float64).reshape(-1, 4, 2)
        r = r[np.isfinite(r).all(axis=(1, 2))]
        rice_zone = geometry.grow(r, max(0.0, rice_margin_m)) if len(r) else None
    finite = np.isfinite(fp).all(axis=(1, 2))
    grown = geometry.grow(np.where(finite[:, None, None], fp, 0.0), params.tolerance_m)
    centre = fp.mean(axis=1)
    supported = np.zeros(len(fp), bool)
    swept = np.zeros(len(fp), bool)
    for sc in scans:
        cand = sc.candidates
        if rice_zone is not None and len(cand):
            cand = cand[~_points_in(rice_zone, cand).any(axis=0)]
        supported |= _points_in(grown, cand).any(axis=1)
        d = centre - sc.origin
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.arctan2(d[:, 1], d[:, 0])
        # the beam nearest in heading to each centre (increment > 0: scan_problem)
        n, inc = len(sc.free), sc.increment
        rel = np.mod(bearing - sc.heading0 + 0.5 * inc, 2 * math.pi) - 0.5 * inc
        rel = np.where(np.isfinite(rel), rel, -1.0)  # an unplaceable footprint: no beam
        k = np.rint(rel / inc).astype(np.int64)
        if inc * n >= 2 * math.pi - 1e-9:  # a full turn: the last beam's neighbour is the first
            k = np.mod(k, n)
        ok = (k >= 0) & (k < n) & (dist <= params.max_range_m)
        clear = np.zeros(len(fp), bool)
        clear[ok] = sc.free[k[ok]] > dist[ok] + params.tolerance_m
        swept |= clear & in_corridor(centre, sc.left, sc.right, params.row_clearance_m)
    out[supported & finite] = SUPPORTED
    out[~supported & swept & finite] = CONTRADICTED
    return out


def fuse_weed_scores(scores: np.ndarray, evidence: np.ndarray, params: LidarEvidenceParams) -> np.ndarray:
    """Weed scores after the LiDAR term: + boost where SUPPORTED, - penalty where CONTRADICTED, in [0, 1]."""
    s = np.asarray(scores, np.float64).copy()
    e = np.asarray(evidence)
    s[e == SUPPORTED] = np.minimum(1.0, s[e == SUPPORTED] + params.boost)
    s[e == CONTRADICTED] = np.maximum(0.0, s[e == CONTRADICTED] - params.penalty)
    return s
