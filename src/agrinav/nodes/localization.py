"""ekf_localization node (with the gnss_outage_bridge core): CVTR EKF over /imu, /odom and /fix.

Subscribes ``/imu`` (absolute yaw + yaw rate), ``/odom`` (body twist), ``/odom/lidar`` (forward
ground speed from LiDAR odometry, slip-free; ``localization.use_ground_speed``) and ``/fix`` (NavSatFix,
converted to the local ENU "map" frame about ``frame``'s datum); publishes
``/localization/pose`` (PoseWithCovarianceStamped in ``map``) after every IMU sample and
``/gnss/status`` at ``status_rate_hz`` and on every change, and ``/odometry/local`` (Odometry in
``odom``, REP-105): the EKF's ground twist integrated from the origin, continuous by construction -
no GNSS correction ever makes it jump, so it is the frame for short-range work such as placing a
spray target seen a few seconds earlier. Every input is validated here and in the
cores: a NaN, an absurd covariance or a stamp going backwards is rejected with a log line and
leaves the filter untouched.
"""

from __future__ import annotations

import math

from agrinav.geo import LocalFrame
from agrinav.msgs import GnssStatus, Header, Imu, NavSatFix, Odometry, PoseWithCovarianceStamped
from agrinav.msgs import quaternion_from_yaw, topics, yaw_from_quaternion
from agrinav.navigation.gnss import GnssMonitorParams, GnssOutageBridge
from agrinav.navigation.localization import CvtrEkf, LocalizationParams, gnss_noise, imu_noise, odom_noise
from agrinav.runtime.node import Node


class LocalizationNode(Node):
    def __init__(self, params: LocalizationParams | None = None, monitor: GnssMonitorParams | None = None,
                 frame: LocalFrame | None = None, status_rate_hz: float = 10.0):
        super().__init__("ekf_localization")
        self.params = params or LocalizationParams()
        self.bridge = GnssOutageBridge(CvtrEkf(self.params), monitor)
        self.frame = frame  # None: the datum is the first valid fix
        if frame is not None:
            self.logger.info("map datum: %.7f, %.7f, %.2f m (configured)", frame.lat0_deg, frame.lon0_deg,
                             frame.alt0_m)
        self._heading_initialised = False  # imu_yaw_mode "rate": set by the first IMU yaw the EKF accepts
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, topics.LOCALIZATION_POSE)
        self.pub_status = self.create_publisher(GnssStatus, topics.GNSS_STATUS)
        self.pub_local = self.create_publisher(Odometry, topics.LOCAL_ODOM)
        self._local: list[float] | None = None  # [t, x, y] of the odom-frame pose
        self.create_subscription(Imu, topics.IMU, self.on_imu)
        self.create_subscription(Odometry, topics.ODOM, self.on_odom)
        self.create_subscription(Odometry, topics.LIDAR_ODOM, self.on_ground_speed)
        self.create_subscription(NavSatFix, topics.FIX, self.on_fix)
        self._status_period = 1.0 / status_rate_hz
        self._last_status_t = -math.inf
        self._last_status = None
        self.fix_log: list[tuple[float, float, float, int]] = []  # (t, east, north, accepted)

    @property
    def ekf(self) -> CvtrEkf:
        return self.bridge.ekf

    # -- inputs
    def on_imu(self, msg: Imu) -> None:
        t = msg.header.stamp
        q = msg.orientation
        yaw = yaw_from_quaternion(q) if msg.orientation_covariance[0] != -1.0 else None
        initialising = False
        if yaw is not None and self.params.imu_yaw_mode == "rate":
            if self._heading_initialised:
                yaw = None  # only the gyro yaw rate from here on
            else:
                initialising = True
        R = imu_noise(self.params, msg.orientation_covariance, msg.angular_velocity_covariance)
        res = self.bridge.imu(t, yaw, msg.angular_velocity.z, R)
        if initialising and res.accepted:  # a refused first yaw leaves the next one to initialise
            self._heading_initialised = True
            self.logger.info("heading initialised from the IMU yaw at t=%.3f (imu_yaw_mode=rate)", t)
        self._publish(t)

    def on_odom(self, msg: Odometry) -> None:
        tw = msg.twist.twist
        R = odom_noise(self.params, msg.twist.covariance, True)
        self.bridge.odom(msg.header.stamp, tw.linear.x, tw.linear.y, tw.angular.z, R)

    def on_ground_speed(self, msg: Odometry) -> None:
        """Forward ground speed from LiDAR odometry (twist.linear.x, variance twist.covariance[0])."""
        if not self.params.use_ground_speed:
            return
        var = float(msg.twist.covariance[0])
        self.bridge.ground_speed(msg.header.stamp, msg.twist.twist.linear.x, var if var > 0 else None)

    def on_fix(self, msg: NavSatFix) -> None:
        t = msg.header.stamp
        if msg.status < NavSatFix.STATUS_FIX:
            self.logger.info("fix at t=%.3f has status NO_FIX: not used", t)
            self.bridge.tick(t)
            return
        if not all(math.isfinite(v) for v in (msg.latitude, msg.longitude)) or abs(msg.latitude) > 90 or abs(
                msg.longitude) > 180:
            self.logger.warning("fix at t=%.3f rejected: latitude/longitude %r/%r invalid", t, msg.latitude,
                                msg.longitude)
            self.bridge.monitor.on_fix(t, False)
            return
        if self.frame is None:
            self.frame = LocalFrame(msg.latitude, msg.longitude, msg.altitude if math.isfinite(msg.altitude) else 0.0)
            self.logger.info("map datum set from the first fix: %.7f, %.7f", msg.latitude, msg.longitude)
        e, n, _u = self.frame.to_enu(msg.latitude, msg.longitude, msg.altitude if math.isfinite(msg.altitude) else 0.0)
        R = gnss_noise(self.params, msg.position_covariance, msg.position_covariance_type)
        res = self.bridge.fix(t, e, n, R)
        self.fix_log.append((t, e, n, int(bool(res.accepted))))
        if not res.accepted:
            self.logger.info("fix at t=%.3f not fused: %s", t, res.reason)

    # -- outputs
    def _publish_local(self, t: float, x) -> None:
        """Integrate the ground twist into the odom-frame pose and publish it.

        Heading too is integrated (from psi_dot, starting at the EKF's first heading), so no yaw or
        position correction of the EKF ever makes this pose jump; positions use the midpoint heading.
        """
        k = self.ekf.odom_scale  # ``x``: the EKF state; ground twist = (k v_x, k v_y, psi_dot)
        yaw = float(x[2])
        tw = (k * float(x[3]), k * float(x[4]), float(x[5]))
        if not (math.isfinite(yaw) and all(math.isfinite(float(v)) for v in tw)):
            return  # a broken state publishes nothing: consumers go stale and stop
        if self._local is None:
            self._local = [t, 0.0, 0.0, yaw]
        t0, lx, ly, yaw0 = self._local
        dt = t - t0
        if dt > 0:
            ym = yaw0 + 0.5 * tw[2] * dt
            c, s = math.cos(ym), math.sin(ym)
            yaw1 = math.atan2(math.sin(yaw0 + tw[2] * dt), math.cos(yaw0 + tw[2] * dt))
            self._local = [t, lx + (c * tw[0] - s * tw[1]) * dt, ly + (s * tw[0] + c * tw[1]) * dt, yaw1]
        out = Odometry(header=Header(t, "odom"), child_frame_id="base_link")
        out.pose.pose.position.x, out.pose.pose.position.y = self._local[1], self._local[2]
        out.pose.pose.orientation = quaternion_from_yaw(self._local[3])
        out.twist.twist.linear.x, out.twist.twist.linear.y = float(tw[0]), float(tw[1])
        out.twist.twist.angular.z = float(tw[2])
        self.pub_local.publish(out)

    def _publish(self, t: float) -> None:
        ekf = self.ekf
        if ekf.t is None:
            return
        x = ekf.state
        msg = PoseWithCovarianceStamped(header=Header(ekf.t, "map"))
        p = msg.pose.pose
        p.position.x, p.position.y = float(x[0]), float(x[1])
        p.orientation = quaternion_from_yaw(float(x[2]))
        msg.pose.covariance = ekf.pose_covariance_ros()
        self.pub_pose.publish(msg)
        self._publish_local(ekf.t, x)
        status = self.bridge.status
        if t - self._last_status_t >= self._status_period - 1e-9 or status != self._last_status:
            self._last_status_t = t
            self._last_status = status
            self.pub_status.publish(self.bridge.monitor.status_message(t, "map"))
