"""row_centerline node: centerline computation + pure-pursuit lane following.

Subscribes ``/crop_row_state`` and ``/localization/pose``; publishes ``/row_centerline`` and
``/cmd_vel`` for every row state, and a watchdog timer publishes a zero ``/cmd_vel`` whenever row
states stop arriving or the localization becomes invalid (the tractor stops; it never coasts on a
stale command).

``/navigation/status`` (agrinav_msgs/NavigationStatus) says what the follower does and why: WAITING
(it has not followed the rows yet; the missing input in the reason), FOLLOWING, or STOPPED with the
stop's reason and its current details (e.g. ``stop: rows lost (no usable row state for 0.62 s > 0.5 s;
...)``), the stamp the state began at (kept when a stop's cause changes), and how many times it has
stopped. Published at once when the state or the reason (without its details) changes and, as a
heartbeat with the current details, every ``status_period_s`` (1 s): an operator's display or a
supervisor reads it instead of the log.
"""

from __future__ import annotations

import collections
import math

from agrinav.msgs import CropRowState, Header, NavigationStatus, PoseWithCovarianceStamped, RowCenterline, Twist
from agrinav.msgs import topics
from agrinav.navigation import control
from agrinav.navigation.control import ControllerParams
from agrinav.runtime.node import Node


STATUS_LOG_LENGTH = 1000


class CenterlineNode(Node):
    def __init__(self, params: ControllerParams | None = None, watchdog_hz: float = 10.0,
                 status_period_s: float = 1.0):
        super().__init__("row_centerline")
        self.params = params or ControllerParams()
        self.pub_centerline = self.create_publisher(RowCenterline, topics.ROW_CENTERLINE)
        self.pub_cmd = self.create_publisher(Twist, topics.CMD_VEL)
        self.pub_status = self.create_publisher(NavigationStatus, topics.NAVIGATION_STATUS)
        self.status_period_s = float(status_period_s)
        self.status: NavigationStatus | None = None  # the last published (None before the first command)
        self._status_t = -math.inf  # when it was last published
        # the changes of state or reason: (since, state name, reason), the latest STATUS_LOG_LENGTH
        self.status_log: collections.deque = collections.deque(maxlen=STATUS_LOG_LENGTH)
        self.create_subscription(CropRowState, topics.CROP_ROW_STATE, self.on_rows)
        self.create_subscription(PoseWithCovarianceStamped, topics.LOCALIZATION_POSE, self.on_pose)
        self.create_timer(1.0 / watchdog_hz, self.on_watchdog)
        self.last_rows_ok_t = -math.inf  # stamp of the last usable row state
        self.last_confidence: float | None = None  # of the last row state when it was unusable (else None)
        self.last_rows_t = -math.inf
        self.last_pose_t = -math.inf
        self.position_std = math.inf
        self.last_command: control.Command | None = None
        self.started = False  # True once the tractor has followed the rows
        self.stop_reasons: dict[str, int] = {}

    # -- inputs
    def on_pose(self, msg: PoseWithCovarianceStamped) -> None:
        cov = msg.pose.covariance
        var = float(cov[0] + cov[7])
        pos = msg.pose.pose.position
        if not math.isfinite(msg.header.stamp):
            self.logger.warning("pose with a non-finite stamp ignored")
            return
        if not (math.isfinite(var) and var >= 0 and math.isfinite(pos.x) and math.isfinite(pos.y)):
            # a broken pose is not just ignored: it invalidates the localization until a good one comes
            self.logger.warning("pose at t=%.3f is non-finite or has an invalid covariance: localization invalid",
                                msg.header.stamp)
            self.position_std = math.inf
            return
        self.last_pose_t = msg.header.stamp
        self.position_std = math.sqrt(var)

    def _localization(self, t: float) -> tuple[bool, str]:
        return control.localization_valid(t - self.last_pose_t, self.position_std, self.params)

    def on_rows(self, msg: CropRowState) -> None:
        t = msg.header.stamp
        if not math.isfinite(t) or t < self.last_rows_t:
            self.logger.warning("row state stamp %r not after %.3f: ignored", t, self.last_rows_t)
            return
        self.last_rows_t = t
        usable = (not msg.lost) and msg.confidence >= self.params.min_confidence and math.isfinite(
            msg.centerline_offset) and math.isfinite(msg.centerline_angle)
        if usable:
            self.last_rows_ok_t = t
        # the watchdog names the confidence only when the last row state was itself unusable (not when
        # row states stopped coming after a good one)
        self.last_confidence = None if usable else msg.confidence
        lateral, heading = control.centerline_errors(msg.centerline_offset, msg.centerline_angle)
        self.pub_centerline.publish(RowCenterline(
            header=Header(t, "base_link"), lateral_offset=lateral, heading_error=heading,
            row_width=msg.row_width, confidence=msg.confidence, valid=usable))
        loc_ok, loc_reason = self._localization(t)
        cmd = control.follow_row(msg.centerline_offset, msg.centerline_angle, msg.confidence,
                                 t - self.last_rows_ok_t, loc_ok, loc_reason, self.params)
        self._send(cmd, t)

    def on_watchdog(self) -> None:
        t = self.now()
        loc_ok, loc_reason = self._localization(t)
        rows_age = t - self.last_rows_ok_t
        need_loc = self.params.require_localization and not loc_ok
        if need_loc or rows_age > self.params.row_lost_timeout_s:
            reason = (f"stop: localization invalid ({loc_reason})" if need_loc
                      else control.rows_lost_reason(rows_age, self.last_confidence, self.params))
            self._send(control.Command(0.0, 0.0, reason), t)

    def _send(self, cmd: control.Command, t: float) -> None:
        if cmd.reason == "following":
            self.started = True
        elif cmd.v == 0.0 and cmd.w == 0.0:
            if not self.started:  # never followed yet: waiting for inputs is not a fault; the cause as detail
                cmd = control.Command(0.0, 0.0, "stop: waiting for rows and localization "
                                                f"({cmd.reason.removeprefix('stop: ')})")
            key = control.reason_key(cmd.reason)
            self.stop_reasons[key] = self.stop_reasons.get(key, 0) + 1
            # once per stop episode and reason (its details, an age or a std, change with every command)
            if self.last_command is None or control.reason_key(self.last_command.reason) != key:
                (self.logger.warning if self.started else self.logger.info)("%s", cmd.reason)
        self.last_command = cmd
        self._update_status(cmd, t)
        tw = Twist()
        tw.linear.x = cmd.v
        tw.angular.z = cmd.w
        self.pub_cmd.publish(tw)

    def _update_status(self, cmd: control.Command, t: float) -> None:
        """Publish ``/navigation/status`` at once when the state or the reason (before its details) changes,
        else every ``status_period_s`` with the reason's current details (``since`` stays when the state
        began: a stop whose cause changes is still the same stop)."""
        S = NavigationStatus
        t = max(t, self._status_t)  # row-state stamps and the watchdog's clock: never back in time
        state = S.FOLLOWING if cmd.reason == "following" else (S.STOPPED if self.started else S.WAITING)
        st = self.status
        if st is None or st.state != state or control.reason_key(st.reason) != control.reason_key(cmd.reason):
            same_state = st is not None and st.state == state
            episodes = (st.stop_episodes if st is not None else 0) + (
                state == S.STOPPED and st is not None and st.state == S.FOLLOWING)
            self.status = NavigationStatus(Header(t, "base_link"), state, cmd.reason,
                                           st.since if same_state else t, episodes)
            self.status_log.append((t, S.NAMES[state], cmd.reason))
            self._publish_status(self.status, t)
        else:
            st.reason = cmd.reason  # the same reason, its details as they are now
            if t - self._status_t >= self.status_period_s:
                self._publish_status(st, t)

    def _publish_status(self, st: NavigationStatus, t: float) -> None:
        st.header = Header(t, "base_link")
        self._status_t = t
        self.pub_status.publish(NavigationStatus(st.header, st.state, st.reason, st.since, st.stop_episodes))
