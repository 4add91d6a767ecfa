"""lidar_row_detection node: K-means + RANSAC row lines from /scan, tracked by the per-row EKF.

Subscribes ``/scan`` and ``/odom``; publishes ``/crop_row_state`` once per scan. A message on
``/rows/reset`` (std_msgs/Empty, an operator's command) makes the tracker forget the corridor: the
rows are initialised again from the next scans' lines, as at the start of a run (the way out of a
"rows lost" stop that the tracker does not leave by itself, e.g. after odometry drifted in a gap). Between scans the
node integrates the wheel odometry twist into the increment [dX, dY, dpsi] (in the body frame of the
previous scan) that drives the row EKF's prediction; the twist of the last odometry message is held
up to the scan's stamp. The tracked rows are the detector's prior for the next scan.

From the same scan, LiDAR odometry (``navigation/lidar_odometry.py``) measures the along-row shift
of the rice hills and publishes the vehicle's forward GROUND speed on ``/odom/lidar``
(nav_msgs/Odometry: ``twist.twist.linear.x`` and its variance ``twist.covariance[0]``; the other
axes are marked unused with variance 1e6). Wheel slip does not affect it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time

from agrinav.config import check
from agrinav.msgs import CropRowState, Empty, LaserScan, Odometry
from agrinav.msgs import topics
from agrinav.msgs import Header
from agrinav.navigation.lidar_odometry import LidarOdometry, LidarOdometryParams
from agrinav.navigation.row_tracker import RowTracker, RowTrackerParams
from agrinav.navigation.rows import RowDetectorParams, detect_rows_from_scan
from agrinav.runtime.node import Node


ROWS_LOGGER = "agrinav.navigation.rows"  # the row detector's logger (a pure core: it logs what each scan lacks)


class _Keep(logging.Handler):
    """A handler that keeps the records it is given (in ``records``)."""

    def __init__(self, level: int):
        super().__init__(level)
        self.records: list = []

    def emit(self, record) -> None:
        self.records.append(record)


@contextlib.contextmanager
def _held(name: str):
    """Hold back the records logger ``name`` emits inside the block (warnings and above) and yield them,
    for the caller to pass on (single-threaded: the node's callbacks)."""
    lg = logging.getLogger(name)
    h, propagate = _Keep(logging.WARNING), lg.propagate
    records = h.records
    lg.addHandler(h)
    lg.propagate = False
    try:
        yield records
    finally:
        lg.removeHandler(h)
        lg.propagate = propagate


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
    """``lidar_x_m``: how far ahead of base_link the LiDAR's scan origin is (the ``laser`` frame); the
    scan's points are moved into base_link before the rows are fitted, so the published rows are
    base_link's, and the LiDAR odometry takes its bearings from the LiDAR (its ``lidar_x_m`` is this one)."""

    def __init__(self, detector: RowDetectorParams | None = None, tracker: RowTrackerParams | None = None,
                 lidar_odometry: LidarOdometryParams | None = None, publish_ground_speed: bool = True,
                 lidar_x_m: float = 0.0):
        super().__init__("lidar_row_detection")
        check(math.isfinite(float(lidar_x_m)), "lidar.mount_x_m", "must be finite")
        self.lidar_x_m = float(lidar_x_m)
        self.detector_params = detector or RowDetectorParams()
        self.tracker = RowTracker(tracker or RowTrackerParams(), self.detector_params)
        # one LiDAR mount: the odometry's bearings are taken from where the scan's points came from
        lo = dataclasses.replace(lidar_odometry or LidarOdometryParams(), lidar_x_m=self.lidar_x_m)
        self.odometry = LidarOdometry(lo) if publish_ground_speed else None
        self.pub = self.create_publisher(CropRowState, topics.CROP_ROW_STATE)
        self.pub_speed = self.create_publisher(Odometry, topics.LIDAR_ODOM)
        self.create_subscription(LaserScan, topics.SCAN, self.on_scan)
        self.create_subscription(Odometry, topics.ODOM, self.on_odom)
        self.create_subscription(Empty, topics.ROWS_RESET, self.on_reset)
        self.resets = 0  # /rows/reset messages obeyed
        self.increment = OdometryIncrement()
        self._twist = (0.0, 0.0, 0.0)
        self._last_scan_t = -math.inf
        self.detect_ms: list[float] = []  # wall time of each detect_rows call (benchmark figure)
        self.detector_warnings: dict[str, int] = {}  # the detector's warnings, by text, with how many scans gave each
        self._said_last: set[str] = set()  # the warnings of the previous scan (not logged again while they repeat)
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

    def corridor_lost_text(self) -> str:
        """Why the corridor is lost now ("" while it is tracked): the tracker's reason, or "rows not yet
        found" before it found any (at the start, after a reset)."""
        trk = self.tracker
        return trk.lost_reason or ("rows not yet found" if trk.corridor_lost else "")

    def on_reset(self, _msg: Empty) -> None:
        trk = self.tracker
        was = self.corridor_lost_text() or "corridor tracked"
        trk.reset()
        self.resets += 1
        self.logger.warning("row tracker reset on %s (was: %s): rows are initialised again from the next "
                            "scans", topics.ROWS_RESET, was)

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
        t0 = time.perf_counter()
        with _held(ROWS_LOGGER) as said:  # the detector's per-scan warnings, passed on once per episode
            det = detect_rows_from_scan(scan, self.detector_params, prior=self.tracker.prior(),
                                        origin_x_m=self.lidar_x_m)
        self.detect_ms.append((time.perf_counter() - t0) * 1e3)
        self._pass_on(said)
        self.last_detection = det
        self.tracker.update(det, t)
        self.pub.publish(self.tracker.crop_row_state(t, "base_link"))
        if self.odometry is not None:
            self._ground_speed(scan, det, inc.dx, inc.dpsi)
        inc.reset(t if inc.t is not None else None)

    def _pass_on(self, records: list) -> None:
        """Log the detector's warnings of this scan, each once while it repeats scan after scan (past the
        end of a field every scan says "only 0 usable points"); counted in ``detector_warnings``."""
        said = [r.getMessage() for r in records]
        for r, text in zip(records, said):
            self.detector_warnings[text] = self.detector_warnings.get(text, 0) + 1
            if text not in self._said_last:
                logging.getLogger(r.name).handle(r)
        self._said_last = set(said)

    def _ground_speed(self, scan: LaserScan, det, dx: float, dpsi: float) -> None:
        motion = self.odometry.update(scan.header.stamp, det.points, det, dx, dpsi)
        if motion is None:
            return
        c = math.cos(det.centerline_angle) if det.confidence > 0 else 1.0
        msg = Odometry(header=Header(scan.header.stamp, "odom"), child_frame_id="base_link")
        msg.twist.twist.linear.x = motion.speed / max(c, 0.5)  # along-row speed -> forward speed
        cov = msg.twist.covariance
        cov[:] = 0.0
        cov[0] = motion.variance / max(c, 0.5) ** 2
        cov[7] = cov[14] = cov[21] = cov[28] = cov[35] = 1e6  # not measured
        self.pub_speed.publish(msg)
