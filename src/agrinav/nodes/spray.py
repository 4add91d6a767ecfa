"""spray_boom node: detections on the ground -> one valve state per nozzle, rice veto last.

Subscribes ``/weeddet/detections`` (Detection2DArray, header = the image's header) and
``/odometry/local`` (Odometry in ``odom``: the localization's continuous pose, so that a GNSS
correction never moves a target seen seconds ago); publishes ``/spray/command`` (SprayCommand, one
``nozzle_open`` and one reason per nozzle) at ``boom.rate_hz``. With the LiDAR term of the weed gate
on (``lidar_evidence.boost`` or ``.penalty`` > 0, :mod:`agrinav.fusion.lidar_evidence`) it also
subscribes ``/scan`` and ``/crop_row_state``: each usable scan, placed at the pose of its stamp with
the row lines placed at the pose of theirs, gives evidence for or against the weed boxes of the frames
placed later within ``lidar_evidence.window_s`` of it (returns near remembered rice support nothing).
Rice boxes never take part; if the evidence fails, the weed scores stay as they are. With the ROI on
(``roi.enabled``, :mod:`agrinav.fusion.roi`) it subscribes ``/crop_row_state`` too, and a frame's weed
boxes count only where their footprint reaches into the row corridor of the latest row state, if
that is stamped within ``roi.row_max_age_s`` of the frame: without one, none of them does. Rice boxes
always count.

Per detection message: the pose at the image's stamp (interpolated in the pose history, extrapolated
at most ``max_extrapolation_s``) places the frame's ground footprint and its boxes (``GroundCamera``)
in the odom frame. A frame newer than the pose history waits up to ``max_pose_wait_s`` for the pose at
its stamp (as ROS 2's ``tf2_ros::MessageFilter`` waits for a transform: over DDS the image and the
pose come from different processes, in either order); meanwhile its ground counts as unobserved. No
frame is placed across a refused pose or a break of the pose history. Boxes are read rice-first
(:func:`~agrinav.spray.discrimination.sort_boxes`): any rice hypothesis makes a box rice. A malformed frame adds its placeable rice as vetoes and nothing
else: its ground stays unobserved. A frame without a pose is dropped.

Per command: every nozzle is closed when the local pose is missing, stale, from the future or
malformed, when the vehicle reverses, or when the last frame is older than ``max_frame_age_s``;
otherwise :func:`~agrinav.spray.discrimination.spray_command` decides, and it applies the rice veto
last. The ground memory is cleared when the pose history breaks: a gap longer than
``max_pose_age_s``, a position or heading step the twist cannot explain, or time going backwards.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from agrinav.config import ConfigError, check
from agrinav.fusion.camera import CameraParams, GroundCamera
from agrinav.fusion import roi
from agrinav.fusion.lidar_evidence import (CONTRADICTED, SUPPORTED, LidarEvidenceParams, ScanEvidence,
                                           fuse_weed_scores, row_lines_odom, scan_evidence, scan_problem,
                                           weed_evidence)
from agrinav.msgs import CropRowState, Detection2DArray, Header, LaserScan, Odometry, SprayCommand
from agrinav.msgs import topics, yaw_from_quaternion
from agrinav.runtime.node import Node
from agrinav.spray import geometry
from agrinav.spray.boom import BoomParams, nozzle_footprints
from agrinav.spray.discrimination import (NO_WEED, RICE, SPRAY, UNOBSERVED, VETO, WEED, DiscriminationParams,
                                          GroundDetections, sort_boxes, spray_command)
from agrinav.spray.ground_map import GroundMap, GroundMapParams

LOCALIZATION_INVALID = "closed: localization invalid"
PERCEPTION_STALE = "closed: perception stale"
REVERSING = "closed: reversing"
NODE_ERROR = "closed: node error"
# every reason a nozzle-command can carry; a recorder stores its index (``reason_code``)
COMMAND_REASONS = (SPRAY, VETO, NO_WEED, UNOBSERVED, LOCALIZATION_INVALID, PERCEPTION_STALE, REVERSING, NODE_ERROR)
EPS_S = 1e-6  # s; the node's own clock going back by more than this clears its memory


def reason_code(reason: str) -> int:
    """Index of ``reason`` in :data:`COMMAND_REASONS`, -1 for one from another publisher."""
    try:
        return COMMAND_REASONS.index(reason)
    except ValueError:
        return -1


def reason_codes(msg: SprayCommand) -> list[float]:
    """One :func:`reason_code` per nozzle of a command, as floats for a recorder's series; all -1 when
    the message does not carry one reason per nozzle (another publisher)."""
    if len(msg.reasons) != len(msg.nozzle_open):
        return [-1.0] * len(msg.nozzle_open)
    return [float(reason_code(r)) for r in msg.reasons]


@dataclass
class SprayNodeParams:
    """spray_boom node parameters (boom, gate and veto, ground memory, staleness limits)."""

    boom: BoomParams = field(default_factory=BoomParams)
    discrimination: DiscriminationParams = field(default_factory=DiscriminationParams)
    ground_map: GroundMapParams = field(default_factory=GroundMapParams)
    lidar_evidence: LidarEvidenceParams = field(default_factory=LidarEvidenceParams)
    roi: roi.RoiParams = field(default_factory=roi.RoiParams)
    max_pose_age_s: float = 0.2  # s; an older local pose closes every nozzle (and a longer gap clears the map)
    max_extrapolation_s: float = 0.05  # s; a frame stamped this far outside the pose history is still placed
    max_pose_wait_s: float = 0.3  # s; a frame newer than the pose history waits this long for its pose
    max_frame_age_s: float = 1.0  # s; no detection message for this long closes every nozzle
    max_pose_jump_m: float = 0.05  # m; a position step this much beyond the twist's motion clears the map
    max_yaw_jump_rad: float = 0.01  # rad; a heading step this much beyond the yaw rate's clears the map
    reverse_speed_mps: float = -0.01  # m/s; below this forward speed every nozzle is closed
    max_clock_skew_s: float = 1e-6  # s; a pose, scan or detection stamped later than now by more is "from the
    #   future" and refused; on a tractor whose sensor stamps come from another computer: its clock skew

    def validate(self) -> None:
        for k in ("boom", "discrimination", "ground_map", "lidar_evidence", "roi"):
            getattr(self, k).validate()
        check(self.max_pose_age_s > 0, "max_pose_age_s", "must be > 0 s")
        check(0 <= self.max_extrapolation_s <= self.max_pose_age_s, "max_extrapolation_s",
              "must be in [0, max_pose_age_s]")
        check(self.max_frame_age_s > 0, "max_frame_age_s", "must be > 0 s")
        check(0 <= self.max_pose_wait_s < self.max_frame_age_s, "max_pose_wait_s",
              "must be in [0, max_frame_age_s)")
        check(self.max_pose_jump_m > 0, "max_pose_jump_m", "must be > 0 m")
        check(self.max_yaw_jump_rad > 0, "max_yaw_jump_rad", "must be > 0 rad")
        check(self.reverse_speed_mps <= 0, "reverse_speed_mps", "must be <= 0 m/s")
        check(0 < self.max_clock_skew_s <= self.max_pose_age_s, "max_clock_skew_s", "must be in (0, max_pose_age_s]")


def detection_hypotheses(msg: Detection2DArray) -> tuple[np.ndarray, list[list[tuple[str, float]]]]:
    """(boxes (N, 4) xyxy px, every (class id, score) hypothesis of each box) of a Detection2DArray."""
    boxes, hyps = [], []
    for d in msg.detections:
        boxes.append(d.bbox.xyxy())
        hyps.append([(str(h.class_id), _score(h.score)) for h in d.results])
    return np.asarray(boxes, np.float64).reshape(-1, 4), hyps


def _score(v) -> float:
    """A hypothesis score as a float; anything but a real number (None, a string, a bool) is NaN, which
    the frame check refuses as a malformed detection (no weeds, no observed ground; its rice still vetoes)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return math.nan
    return float(v)


def check_boom_in_view(params: SprayNodeParams, camera: CameraParams) -> np.ndarray:
    """The camera's ground footprint (base_link, m), after refusing a boom the veto could not watch:
    a camera that sees the horizon (an unbounded footprint: nothing could count as observed), a boom
    whose swath plus the rice margin on each side is wider than the view (blind at the boom's ends),
    and a boom whose patches reach past the view's far edge (no frame holds the ground it sprays). ConfigError
    naming the key; ``agrinav sim`` / ``config`` check it with the scenario, the node when it starts."""
    view = GroundCamera(camera).image_footprint()
    if not np.isfinite(view).all():
        raise ConfigError("camera.pitch_deg", "the horizon is in the camera's view: its ground footprint is "
                                              "unbounded, so nothing could ever count as observed")
    boom, margin = params.boom, params.discrimination.rice_margin_m
    local = geometry.grow(nozzle_footprints(boom), margin)
    c = view.mean(axis=0)  # slide the boom to the middle of the view: only the lateral fit matters here
    moved = local + np.array([c[0] - boom.x_m, 0.0])
    if not geometry.contains(view[None], moved).all():
        raise ConfigError("spray.boom.nozzle_count",
                          f"the boom's {boom.swath_m:.2f} m swath plus the {margin:.2f} m rice margin "
                          f"on each side does not fit in the camera's view of the ground "
                          f"({np.ptp(view[:, 1]):.2f} m across): the veto would be blind at the boom's ends")
    far = float(view[:, 0].max())
    front = float(local[..., 0].max())
    if front > far:  # behind the view or inside it, the ground under the boom was in some frame first
        raise ConfigError("spray.boom.x_m",
                          f"{boom.x_m:g} m: the boom's patches (with the {margin:.2f} m margin) reach {front:.2f} m "
                          f"ahead of base_link, past the far edge of the camera's view ({far:.2f} m): no frame "
                          f"ever holds the ground it would spray, so it would never open")
    return view


class SprayNode(Node):
    """``camera``: the calibration of the camera whose detections arrive (intrinsics + mounting);
    ``lidar_x_m``: how far ahead of base_link the LiDAR's scan origin is (the ``laser`` frame)."""

    def __init__(self, params: SprayNodeParams | None = None, camera: CameraParams | None = None,
                 lidar_x_m: float = 0.0):
        super().__init__("spray_boom")
        self.params = params or SprayNodeParams()
        self.params.validate()
        self.camera = GroundCamera(camera or CameraParams())
        self.view = check_boom_in_view(self.params, camera or CameraParams())
        self.map = GroundMap(self.params.ground_map)
        self.poses: deque[tuple[float, float, float, float, float, float]] = deque(maxlen=400)  # t x y yaw v w
        self.pending: deque[Detection2DArray] = deque(maxlen=8)  # frames waiting for the pose at their stamp
        # (lo, hi) stamp intervals no frame may be placed across: refused local poses (a pose with an
        # unusable stamp covers everything since the newest accepted pose) and breaks of the history
        self.refusals: deque[tuple[float, float]] = deque(maxlen=64)
        self.pose_valid = False
        self.last_frame_t = -math.inf
        self.last_now = -math.inf
        self.pub = self.create_publisher(SprayCommand, topics.SPRAY_COMMAND)
        self.create_subscription(Detection2DArray, topics.DETECTIONS, self.on_detections)
        self.create_subscription(Odometry, topics.LOCAL_ODOM, self.on_pose)
        self.create_timer(1.0 / self.params.boom.rate_hz, self.on_timer)
        self.lidar_x_m = float(lidar_x_m)
        self.scans: deque[ScanEvidence] = deque(maxlen=64)
        self.rows: CropRowState | None = None
        self.evidence_counts = {"supported": 0, "contradicted": 0, "neutral": 0}
        self.scans_dropped: dict[str, int] = {}
        # (frame stamp, footprint centre x, y in base_link, evidence) per weed box judged (for analysis)
        self.evidence_log: deque[tuple[float, float, float, int]] = deque(maxlen=100_000)
        if self.params.lidar_evidence.enabled:
            self.create_subscription(LaserScan, topics.SCAN, self.on_scan)
        if self.params.lidar_evidence.enabled or self.params.roi.enabled:
            self.create_subscription(CropRowState, topics.CROP_ROW_STATE, self.on_rows)
        # weed boxes kept / dropped by the ROI, and frames whose weeds all went for want of a corridor
        self.roi_counts = {"weeds_kept": 0, "weeds_outside": 0, "frames_without_corridor": 0}
        self.frames_used = 0
        self.frames_dropped: dict[str, int] = {}
        self.reason_counts: dict[str, int] = {}
        self.commands = 0
        self.map_clears = 0

    def _clear(self, why: str, t: float) -> None:
        self.logger.info("spray map cleared at t=%.3f: %s", t, why)
        self.map.clear()
        self.map_clears += 1

    def _now(self) -> float:
        """The transport's clock; if it went backwards, everything remembered is cleared."""
        now = self.now()
        if now < self.last_now - EPS_S:
            self._clear(f"time went backwards ({self.last_now:.3f} -> {now:.3f})", now)
            self.poses.clear()
            self.pending.clear()
            self.refusals.clear()
            self.pose_valid = False
            self.last_frame_t = -math.inf
            self.scans.clear()
            self.rows = None
        self.last_now = now
        return now

    # -- inputs
    def _invalid_pose(self, why: str, t) -> None:
        self.logger.warning("local pose at t=%r refused (%s): nozzles closed", t, why)
        self.pose_valid = False
        # no frame is placed across a refused pose: waiting frames go, and the refusal is remembered
        latest = self.last_now + self.params.max_clock_skew_s  # the latest stamp a pose may carry
        if isinstance(t, (int, float)) and math.isfinite(t) and t <= latest:
            self.refusals.append((t, t))
        else:  # its stamp says nothing: it came after the newest accepted pose, by now (+ skew) at the latest
            last = self.poses[-1][0] if self.poses else -math.inf
            self.refusals.append((last, max(latest, last)))
        while self.pending:
            self._drop("localization invalid", self.pending.popleft().header.stamp)

    def on_pose(self, msg: Odometry) -> None:
        now = self._now()
        t = msg.header.stamp
        p = msg.pose.pose.position
        q = msg.pose.pose.orientation
        qn = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        v, w = float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z)
        if not all(math.isfinite(a) for a in (t, p.x, p.y, qn, v, w)):
            return self._invalid_pose("non-finite", t)
        if abs(qn - 1.0) > 1e-3:
            return self._invalid_pose(f"quaternion norm {qn:.4f}", t)
        if msg.header.frame_id != "odom":
            return self._invalid_pose(f"frame {msg.header.frame_id!r}, need 'odom'", t)
        if t > now + self.params.max_clock_skew_s:
            return self._invalid_pose(f"stamp {t:.3f} is after now {now:.3f}", t)
        if self.poses and t <= self.poses[-1][0]:
            return
        yaw = yaw_from_quaternion(q)
        if self.poses:
            t0, x0, y0, yaw0, v0, w0 = self.poses[-1]
            dt = t - t0
            step = math.hypot(p.x - x0, p.y - y0)
            dyaw = math.atan2(math.sin(yaw - yaw0), math.cos(yaw - yaw0))
            why = None
            if dt > self.params.max_pose_age_s:
                why = f"local pose gap of {dt:.2f} s"
            elif step > max(abs(v), abs(v0)) * dt + self.params.max_pose_jump_m:
                why = f"local pose jumped {step:.3f} m"
            elif abs(dyaw - 0.5 * (w + w0) * dt) > self.params.max_yaw_jump_rad:
                why = f"local heading jumped {math.degrees(dyaw):.2f} deg"
            if why is not None:
                self._clear(why, t)
                self.poses.clear()
                # a barrier: no frame stamped before the break is placed by extrapolating the new history
                self.refusals.append((t0, math.nextafter(t, -math.inf)))
                self.scans.clear()
        self.poses.append((t, p.x, p.y, yaw, v, w))
        self.pose_valid = True
        self._place_pending(now)

    def _stamps(self) -> np.ndarray:
        """Stamps of the pose history (s, increasing)."""
        return np.fromiter((q[0] for q in self.poses), float, len(self.poses))

    def pose_at(self, t: float) -> tuple[float, float, float] | None:
        """Pose (x, y, yaw) at stamp ``t``: interpolated, or extrapolated with the end's twist up to
        ``max_extrapolation_s`` outside the history; None beyond."""
        if not self.poses:
            return None
        ts = self._stamps()
        tol = self.params.max_extrapolation_s
        if t < ts[0] - tol or t > ts[-1] + tol:
            return None
        i = int(np.searchsorted(ts, t))
        if i <= 0 or i >= len(ts):
            t0, x0, y0, h0, v0, w0 = self.poses[0 if i <= 0 else -1]
            dt = t - t0
            hm = h0 + 0.5 * w0 * dt
            return x0 + v0 * math.cos(hm) * dt, y0 + v0 * math.sin(hm) * dt, h0 + w0 * dt
        (ta, xa, ya, ha, *_), (tb, xb, yb, hb, *_) = self.poses[i - 1], self.poses[i]
        a = (t - ta) / (tb - ta)
        dh = math.atan2(math.sin(hb - ha), math.cos(hb - ha))
        return xa + a * (xb - xa), ya + a * (yb - ya), ha + a * dh

    def _refused_near(self, t: float) -> bool:
        """Whether a refused pose lies between the poses that place stamp ``t`` (or between the newest
        pose and ``t`` when extrapolating)."""
        if not self.refusals:
            return False
        ts = self._stamps()
        i = int(np.searchsorted(ts, t))
        lo = ts[i - 1] if i > 0 else t
        hi = ts[i] if i < len(ts) else t
        lo, hi = min(lo, t), max(hi, t)
        return any(a <= hi and lo <= b for a, b in self.refusals)

    def on_rows(self, msg: CropRowState) -> None:
        self.rows = msg

    def _scan_dropped(self, why: str) -> None:
        self.scans_dropped[why] = self.scans_dropped.get(why, 0) + 1

    def _rows_problem(self, rows: CropRowState | None, t: float, max_age_s: float) -> str | None:
        """Why the latest row state cannot place the corridor at stamp ``t`` (None: it can)."""
        if rows is None or rows.lost or not (rows.left.tracked and rows.right.tracked):
            return "no tracked row corridor"
        if rows.header.frame_id not in ("base_link", ""):
            return f"row state in frame {rows.header.frame_id!r}, need 'base_link'"
        ts = rows.header.stamp
        if not (math.isfinite(ts) and abs(ts - t) <= max_age_s):
            return "row state too old or too new"
        vals = (rows.left.distance, rows.left.angle, rows.right.distance, rows.right.angle)
        if not all(math.isfinite(v) for v in vals) or max(abs(rows.left.angle), abs(rows.right.angle)) >= math.pi / 2:
            return "row lines not finite or across the heading"
        if rows.left.distance <= rows.right.distance:
            return "left row not left of the right row"
        return None

    def on_scan(self, msg: LaserScan) -> None:
        """Keep the scan as LiDAR evidence if it is usable and its corridor and pose are known."""
        try:
            self._keep_scan(msg)
        except Exception:  # noqa: BLE001 - evidence is optional: a scan it cannot read is dropped, nothing else
            self.logger.exception("scan at t=%r not usable as LiDAR evidence",
                                  getattr(getattr(msg, "header", None), "stamp", None))
            self._scan_dropped("malformed scan")

    def _keep_scan(self, msg: LaserScan) -> None:
        now = self._now()
        t = msg.header.stamp
        ranges = np.asarray(msg.ranges, np.float64).reshape(-1)
        why = scan_problem(len(ranges), msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max)
        if why is None and not (math.isfinite(t) and t <= now + self.params.max_clock_skew_s):
            why = "stamp not finite or after now"
        why = why or self._rows_problem(self.rows, t, self.params.lidar_evidence.row_max_age_s)
        if why is not None:
            return self._scan_dropped(why)
        rows = self.rows
        pose = self.pose_at(t) if self.pose_valid else None
        row_pose = self.pose_at(rows.header.stamp) if self.pose_valid else None
        if pose is None or row_pose is None or self._refused_near(t) or self._refused_near(rows.header.stamp):
            return self._scan_dropped("no pose at the scan or row-state stamp")
        left, right = row_lines_odom((rows.left.distance, rows.left.angle), (rows.right.distance, rows.right.angle),
                                     row_pose)
        self.scans.append(scan_evidence(t, ranges, msg.angle_min, msg.angle_increment, msg.range_min,
                                        msg.range_max, pose, self.lidar_x_m, left, right, self.params.lidar_evidence))

    def _lidar_term(self, t: float, pose, footprints: np.ndarray, scores: np.ndarray,
                    weed: np.ndarray) -> np.ndarray:
        """Weed scores after the LiDAR term of the gate (unchanged when it is off, or if it fails)."""
        ev = self.params.lidar_evidence
        if not ev.enabled or not weed.any():
            return scores
        try:
            near = [sc for sc in self.scans if abs(sc.stamp - t) <= ev.window_s]
            e = weed_evidence(geometry.transform(footprints[weed], *pose), near, ev, rice=self.map.det.rice(),
                              rice_margin_m=self.params.discrimination.rice_margin_m)
        except Exception:  # noqa: BLE001 - evidence is optional; the frame and its rice must still count
            self.logger.exception("LiDAR evidence failed at t=%.3f: weed scores left unchanged", t)
            self.evidence_counts["failed"] = self.evidence_counts.get("failed", 0) + 1
            return scores
        self.evidence_counts["supported"] += int((e == SUPPORTED).sum())
        self.evidence_counts["contradicted"] += int((e == CONTRADICTED).sum())
        self.evidence_counts["neutral"] += int(((e != SUPPORTED) & (e != CONTRADICTED)).sum())
        centres = footprints[weed].mean(axis=1)
        self.evidence_log.extend((t, float(c[0]), float(c[1]), int(v)) for c, v in zip(centres, e))
        out = scores.copy()
        out[weed] = fuse_weed_scores(scores[weed], e, ev)
        return out

    def _roi_keep(self, t: float, pose, footprints: np.ndarray, rice: np.ndarray) -> np.ndarray:
        """Which boxes of a frame count: every rice box, and the weed boxes that reach into the corridor."""
        keep = rice.copy()
        weed = ~rice
        if not weed.any():
            return keep
        rows, region = self.rows, None
        why = self._rows_problem(rows, t, self.params.roi.row_max_age_s)
        row_pose = self.pose_at(rows.header.stamp) if why is None else None
        if row_pose is not None and not self._refused_near(rows.header.stamp):
            # the row lines, given in base_link at their stamp, in base_link at the image stamp
            lines = [geometry.line_to_child(geometry.line_to_parent(geometry.row_line(r.distance, r.angle), *row_pose),
                                            *pose) for r in (rows.left, rows.right)]
            region = roi.corridor_quad(lines[0], lines[1], float(self.view[:, 0].min()), float(self.view[:, 0].max()),
                                       self.params.roi.margin_m)
        if region is None:
            self.roi_counts["frames_without_corridor"] += 1
            self.roi_counts["weeds_outside"] += int(weed.sum())
            return keep
        inside = roi.in_roi(footprints[weed], region)
        keep[np.flatnonzero(weed)[inside]] = True
        self.roi_counts["weeds_kept"] += int(inside.sum())
        self.roi_counts["weeds_outside"] += int((~inside).sum())
        return keep

    def _drop(self, why: str, t) -> None:
        self.frames_dropped[why] = self.frames_dropped.get(why, 0) + 1
        self.logger.warning("detections at t=%r dropped (ground stays unobserved): %s", t, why)

    def on_detections(self, msg: Detection2DArray) -> None:
        now = self._now()
        t = msg.header.stamp
        if not math.isfinite(t):
            return self._drop("non-finite stamp", t)
        if t > now + self.params.max_clock_skew_s:
            return self._drop("stamp after now", t)
        if not self.pose_valid:
            return self._drop("localization invalid", t)
        if self.poses and t > self.poses[-1][0] + self.params.max_extrapolation_s \
                and now - t <= self.params.max_pose_wait_s:
            if len(self.pending) == self.pending.maxlen:
                self._drop("no pose at the image stamp", self.pending[0].header.stamp)
            self.pending.append(msg)  # its pose has not arrived yet
            return
        self._place(msg)

    def _place_pending(self, now: float) -> None:
        """Place the waiting frames whose pose is now known; drop those that waited too long."""
        while self.pending:
            t = self.pending[0].header.stamp
            if t <= self.poses[-1][0] + self.params.max_extrapolation_s:
                self._place(self.pending.popleft())
            elif now - t > self.params.max_pose_wait_s:
                self.pending.popleft()
                self._drop("no pose at the image stamp", t)
            else:
                break

    def _place(self, msg: Detection2DArray) -> None:
        """Put a frame's observed ground, rice and weeds on the ground map at the pose of its stamp."""
        t = msg.header.stamp
        if not self.pose_valid:
            return self._drop("localization invalid", t)
        pose = self.pose_at(t)
        if pose is None:
            return self._drop("no pose at the image stamp", t)
        if self._refused_near(t):
            return self._drop("localization invalid", t)
        boxes, hyps = detection_hypotheses(msg)
        cam = self.camera.params
        fb = sort_boxes(boxes, hyps, cam.width, cam.height)
        footprints = self.camera.box_footprints(fb.boxes)
        if fb.problem is not None:
            self.map.add_vetoes(t, pose, footprints[fb.rice])
            return self._drop(fb.problem, t)
        if self.params.roi.enabled:
            try:
                keep = self._roi_keep(t, pose, footprints, fb.rice)
            except Exception:  # noqa: BLE001 - the ROI only filters weeds: if it fails, the frame keeps its rice
                self.logger.exception("ROI failed at t=%.3f: the frame's weed boxes dropped, its rice kept", t)
                self.roi_counts["failed"] = self.roi_counts.get("failed", 0) + 1
                keep = fb.rice.copy()
            fb = type(fb)(fb.boxes[keep], fb.rice[keep], fb.weed_score[keep], fb.problem)
            footprints = footprints[keep]
        labels = np.where(fb.rice, RICE, WEED)
        scores = np.where(fb.rice, 1.0, fb.weed_score)
        scores = self._lidar_term(t, pose, footprints, scores, ~fb.rice)
        self.map.add_frame(t, pose, self.view, GroundDetections(footprints, labels, scores))
        self.last_frame_t = max(self.last_frame_t, t)
        self.frames_used += 1

    # -- output
    def on_timer(self) -> None:
        """Publish one command; if deciding it fails, publish every nozzle closed (never hold the last)."""
        try:
            self._command()
        except Exception:  # noqa: BLE001 - whatever went wrong, the valves close
            self.logger.exception("spray command failed: all nozzles closed")
            k = self.params.boom.nozzle_count
            self.reason_counts[NODE_ERROR] = self.reason_counts.get(NODE_ERROR, 0) + k
            self.pub.publish(SprayCommand(header=Header(self.now(), "base_link"), nozzle_open=[False] * k,
                                          reasons=[NODE_ERROR] * k))

    def _command(self) -> None:
        now = self._now()
        k = self.params.boom.nozzle_count
        if self.pending and self.poses:
            self._place_pending(now)
        self.map.prune(now, future_s=self.params.max_clock_skew_s)
        last = self.poses[-1] if self.poses else None
        age = now - last[0] if last is not None else math.inf
        skew = self.params.max_clock_skew_s
        if not self.pose_valid or last is None or not (-skew <= age <= self.params.max_pose_age_s):
            opened, reasons = np.zeros(k, bool), [LOCALIZATION_INVALID] * k
        elif now - self.last_frame_t > self.params.max_frame_age_s:
            opened, reasons = np.zeros(k, bool), [PERCEPTION_STALE] * k
        elif last[4] < self.params.reverse_speed_mps:
            opened, reasons = np.zeros(k, bool), [REVERSING] * k
        else:
            t_pose, x, y, yaw, v, w = last
            local = nozzle_footprints(self.params.boom, v, age, w)
            nozzles = geometry.transform(local, x, y, yaw)
            opened, reasons = spray_command(nozzles, self.map.frames, self.map.det, self.params.discrimination)
        for r in reasons:
            self.reason_counts[r] = self.reason_counts.get(r, 0) + 1
        self.commands += 1
        self.pub.publish(SprayCommand(header=Header(now, "base_link"), nozzle_open=[bool(o) for o in opened],
                                      reasons=list(reasons)))
