"""lidar_row_detection node: K-means + RANSAC row lines from /scan, tracked by the per-row EKF.

Subscribes ``/scan`` and ``/odom``; publishes ``/crop_row_state`` once per scan. Between scans the
node integrates the wheel odometry twist into the increment [dX, dY, dpsi] (in the body frame of the
previous scan) that drives the row EKF's prediction; the twist of the last odometry message is held
up to the scan's stamp. The tracked rows are the detector's prior for the next scan.
"""

from __future__ import annotations

import math
import time

from agrinav.msgs import CropRowState, LaserScan, Odometry
from agrinav.msgs import topics
from agrinav.navigation.row_tracker import RowTracker, RowTrackerParams
from agrinav.navigation.rows import RowDetectorParams, detect_rows_from_scan
from agrinav.runtime.node import Node


class OdometryIncrement:
    """SE(2) increment accumulated from body twists (v_x, v_y, omega), zero-order hold per interval."""

    def __init__(self):
        self.reset(None)

    def reset(self, t: float | None) -> None:
        self.t = t
        self.dx = self.dy = self.dpsi = 0.0

    def integrate(self, t: float, v_x: float, v_y: float, w: float) -> None:
        if self.t is None:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        mid = self.dpsi + 0.5 * w * dt  # midpoint heading
        c, s = math.cos(mid), math.sin(mid)
        self.dx += (v_x * c - v_y * s) * dt
        self.dy += (v_x * s + v_y * c) * dt
        self.dpsi += w * dt
        self.t = t


class RowDetectionNode(Node):
    def __init__(self, detector: RowDetectorParams | None = None, tracker: RowTrackerParams | None = None):
        super().__init__("lidar_row_detection")
        self.detector_params = detector or RowDetectorParams()
        self.tracker = RowTracker(tracker or RowTrackerParams())
        self.pub = self.create_publisher(CropRowState, topics.CROP_ROW_STATE)
        self.create_subscription(LaserScan, topics.SCAN, self.on_scan)
        self.create_subscription(Odometry, topics.ODOM, self.on_odom)
        self.increment = OdometryIncrement()
        self._twist = (0.0, 0.0, 0.0)
        self._last_scan_t = -math.inf
        self.detect_ms: list[float] = []  # wall time of each detect_rows call (benchmark figure)
        self.last_detection = None

    def on_odom(self, msg: Odometry) -> None:
        tw = msg.twist.twist
        v = (tw.linear.x, tw.linear.y, tw.angular.z)
        if not all(math.isfinite(x) for x in v) or not math.isfinite(msg.header.stamp):
            self.logger.warning("odometry at t=%r with non-finite values ignored", msg.header.stamp)
            return
        if self.increment.t is not None and msg.header.stamp < self.increment.t:
            self.logger.warning("odometry stamp %.3f older than %.3f ignored", msg.header.stamp, self.increment.t)
            return
        self._twist = v
        self.increment.integrate(msg.header.stamp, *v)

    def on_scan(self, scan: LaserScan) -> None:
        t = scan.header.stamp
        if not math.isfinite(t) or t < self._last_scan_t:
            self.logger.warning("scan stamp %r not after the previous %.3f: ignored", t, self._last_scan_t)
            return
        self._last_scan_t = t
        inc = self.increment
        if inc.t is not None and t > inc.t:
            inc.integrate(t, *self._twist)
        self.tracker.predict(inc.dx, inc.dy, inc.dpsi)
        inc.reset(t if inc.t is not None else None)
        t0 = time.perf_counter()
        det = detect_rows_from_scan(scan, self.detector_params, prior=self.tracker.prior())
        self.detect_ms.append((time.perf_counter() - t0) * 1e3)
        self.last_detection = det
        self.tracker.update(det, t)
        self.pub.publish(self.tracker.crop_row_state(t, "base_link"))
