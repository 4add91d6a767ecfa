"""spray_boom node: detections on the ground -> one valve state per nozzle, rice veto last.

Subscribes ``/weeddet/detections`` (Detection2DArray, header = the image's header) and
``/odometry/local`` (the localization's continuous odom-frame pose: a GNSS correction never moves a
target seen seconds ago); publishes ``/spray/command`` (SprayCommand, one ``nozzle_open`` and one reason
per nozzle) at ``boom.rate_hz``.

Per detection message: the pose at the image's stamp (interpolated from the pose history) places the
frame's ground footprint and its detections' footprints (``GroundCamera``) in the world; a frame
without a pose, or with a malformed detection (unknown class, bad score, a weed box off the ground), is
dropped whole - its ground stays unobserved. Per command: every nozzle is closed when the localization
is invalid or stale or the last frame is older than ``max_frame_age_s``; otherwise
:func:`~agrinav.spray.discrimination.spray_command` decides, and it applies the rice veto last. A pose
that jumps (a GNSS correction after an outage) clears the map: targets placed with the old pose could
be off by the jump (the odom frame should never jump; this guards a reset).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from agrinav.config import check
from agrinav.fusion.camera import CameraParams, GroundCamera
from agrinav.msgs import Detection2DArray, Header, Odometry, SprayCommand
from agrinav.msgs import topics, yaw_from_quaternion
from agrinav.runtime.node import Node
from agrinav.spray import geometry
from agrinav.spray.boom import BoomParams, nozzle_footprints
from agrinav.spray.discrimination import (DiscriminationParams, GroundDetections, spray_command,
                                          validate_detections)
from agrinav.spray.ground_map import GroundMap, GroundMapParams

LOCALIZATION_INVALID = "closed: localization invalid"
PERCEPTION_STALE = "closed: perception stale"


@dataclass
class SprayNodeParams:
    """spray_boom node parameters (boom, gate and veto, ground memory, staleness limits)."""

    boom: BoomParams = field(default_factory=BoomParams)
    discrimination: DiscriminationParams = field(default_factory=DiscriminationParams)
    ground_map: GroundMapParams = field(default_factory=GroundMapParams)
    max_pose_age_s: float = 0.2  # s; older localization closes every nozzle
    max_frame_age_s: float = 1.0  # s; no detection message for this long closes every nozzle
    max_pose_jump_m: float = 0.05  # m; a pose step this much beyond the motion since the last pose clears the map

    def validate(self) -> None:
        for k in ("boom", "discrimination", "ground_map"):
            getattr(self, k).validate()
        check(self.max_pose_age_s > 0, "max_pose_age_s", "must be > 0 s")
        check(self.max_frame_age_s > 0, "max_frame_age_s", "must be > 0 s")
        check(self.max_pose_jump_m > 0, "max_pose_jump_m", "must be > 0 m")


def detections_arrays(msg: Detection2DArray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (N, 4) xyxy px, labels (N,), scores (N,)) of a Detection2DArray; best hypothesis per box.

    A class id that is not an integer becomes -1 (malformed: the frame is dropped downstream).
    """
    boxes, labels, scores = [], [], []
    for d in msg.detections:
        if not d.results:
            labels.append(-1)
            scores.append(float("nan"))
        else:
            best = max(d.results, key=lambda h: h.score if math.isfinite(h.score) else -math.inf)
            try:
                labels.append(int(best.class_id))
            except (TypeError, ValueError):
                labels.append(-1)
            scores.append(float(best.score))
        boxes.append(d.bbox.xyxy())
    return (np.asarray(boxes, np.float64).reshape(-1, 4), np.asarray(labels, np.int64),
            np.asarray(scores, np.float64))


class SprayNode(Node):
    """``camera``: the calibration of the camera whose detections arrive (intrinsics + mounting)."""

    def __init__(self, params: SprayNodeParams | None = None, camera: CameraParams | None = None):
        super().__init__("spray_boom")
        self.params = params or SprayNodeParams()
        self.params.validate()
        self.camera = GroundCamera(camera or CameraParams())
        self.view = self.camera.image_footprint()
        self.map = GroundMap(self.params.ground_map)
        self.poses: deque[tuple[float, float, float, float]] = deque(maxlen=400)  # (t, x, y, yaw), valid only
        self.pose_valid = False
        self.last_frame_t = -math.inf
        self.pub = self.create_publisher(SprayCommand, topics.SPRAY_COMMAND)
        self.create_subscription(Detection2DArray, topics.DETECTIONS, self.on_detections)
        self.create_subscription(Odometry, topics.LOCAL_ODOM, self.on_pose)
        self.create_timer(1.0 / self.params.boom.rate_hz, self.on_timer)
        self.frames_used = 0
        self.frames_dropped: dict[str, int] = {}
        self.reason_counts: dict[str, int] = {}
        self.commands = 0
        self.map_clears = 0

    # -- inputs
    def on_pose(self, msg: Odometry) -> None:
        t = msg.header.stamp
        p = msg.pose.pose.position
        yaw = yaw_from_quaternion(msg.pose.pose.orientation)
        if not (math.isfinite(t) and math.isfinite(p.x) and math.isfinite(p.y) and math.isfinite(yaw)):
            self.logger.warning("odometry at t=%r is non-finite: nozzles closed", t)
            self.pose_valid = False
            return
        if self.poses and t <= self.poses[-1][0]:
            return
        if self.poses:
            t0, x0, y0, _ = self.poses[-1]
            v = self._speed()
            step = math.hypot(p.x - x0, p.y - y0)
            if step > abs(v) * (t - t0) + self.params.max_pose_jump_m and t - t0 < 1.0:
                self.logger.info("pose jumped %.3f m at t=%.2f: spray map cleared", step, t)
                self.map.clear()
                self.map_clears += 1
                self.poses.clear()
        self.poses.append((t, p.x, p.y, yaw))
        self.pose_valid = True

    def _speed(self) -> float:
        """Forward speed from the last two poses (m/s; 0 with fewer)."""
        if len(self.poses) < 2:
            return 0.0
        (t0, x0, y0, _), (t1, x1, y1, yaw) = self.poses[-2], self.poses[-1]
        if t1 <= t0:
            return 0.0
        return ((x1 - x0) * math.cos(yaw) + (y1 - y0) * math.sin(yaw)) / (t1 - t0)

    def pose_at(self, t: float) -> tuple[float, float, float] | None:
        """Pose (x, y, yaw) at stamp ``t``, interpolated; None outside the history (+- max_pose_age_s)."""
        if not self.poses:
            return None
        ts = np.fromiter((q[0] for q in self.poses), float, len(self.poses))
        tol = self.params.max_pose_age_s
        if t < ts[0] - tol or t > ts[-1] + tol:
            return None
        i = int(np.searchsorted(ts, t))
        if i <= 0 or i >= len(ts):
            q = self.poses[0 if i <= 0 else -1]
            return q[1], q[2], q[3]
        (ta, xa, ya, ha), (tb, xb, yb, hb) = self.poses[i - 1], self.poses[i]
        w = (t - ta) / (tb - ta)
        dh = math.atan2(math.sin(hb - ha), math.cos(hb - ha))
        return xa + w * (xb - xa), ya + w * (yb - ya), ha + w * dh

    def _drop(self, why: str, t: float) -> None:
        self.frames_dropped[why] = self.frames_dropped.get(why, 0) + 1
        self.logger.warning("detections at t=%r dropped (ground stays unobserved): %s", t, why)

    def on_detections(self, msg: Detection2DArray) -> None:
        t = msg.header.stamp
        if not math.isfinite(t):
            return self._drop("non-finite stamp", t)
        if not self.pose_valid:
            return self._drop("localization invalid", t)
        pose = self.pose_at(t)
        if pose is None:
            return self._drop("no pose at the image stamp", t)
        boxes, labels, scores = detections_arrays(msg)
        if not np.isfinite(boxes).all():
            return self._drop("non-finite box", t)
        footprints = self.camera.box_footprints(boxes)
        why = validate_detections(labels, scores, footprints)
        if why is not None:
            return self._drop(why, t)
        self.map.add_frame(t, pose, self.view, GroundDetections(footprints, labels, scores))
        self.last_frame_t = max(self.last_frame_t, t)
        self.frames_used += 1

    # -- output
    def on_timer(self) -> None:
        now = self.now()
        k = self.params.boom.nozzle_count
        self.map.prune(now)
        last = self.poses[-1] if self.poses else None
        if not self.pose_valid or last is None or now - last[0] > self.params.max_pose_age_s:
            opened, reasons = np.zeros(k, bool), [LOCALIZATION_INVALID] * k
        elif now - self.last_frame_t > self.params.max_frame_age_s:
            opened, reasons = np.zeros(k, bool), [PERCEPTION_STALE] * k
        else:
            t_pose, x, y, yaw = last
            local = nozzle_footprints(self.params.boom, self._speed(), now - t_pose)
            nozzles = geometry.transform(local, x, y, yaw)
            opened, reasons = spray_command(nozzles, self.map.frames, self.map.det, self.params.discrimination)
        for r in reasons:
            self.reason_counts[r] = self.reason_counts.get(r, 0) + 1
        self.commands += 1
        self.pub.publish(SprayCommand(header=Header(now, "base_link"), nozzle_open=[bool(o) for o in opened],
                                      reasons=list(reasons)))
