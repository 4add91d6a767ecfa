"""Pure pursuit and the centerline node: hand-computed geometry and the safety stops."""

import math

import pytest
from hypothesis import given, strategies as st

from agrinav.msgs import CropRowState, Header, PoseWithCovarianceStamped
from agrinav.msgs import topics
from agrinav.navigation import control
from agrinav.navigation.control import ControllerParams
from agrinav.nodes.centerline import CenterlineNode
from agrinav.runtime.node import Recorder


def test_curvature_hand_computed():
    # centerline 0.1 m to the left, parallel to the heading, look-ahead 1 m:
    # goal g = (sqrt(1 - 0.01), 0.1) -> kappa = 2 * 0.1 / 1 = 0.2
    assert control.pure_pursuit_curvature(0.1, 0.0, 1.0) == pytest.approx(0.2)
    # on the centerline but rotated by a: goal g = (cos a, sin a) -> kappa = 2 sin a
    a = 0.1
    assert control.pure_pursuit_curvature(0.0, a, 1.0) == pytest.approx(2 * math.sin(a))


@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
def test_steers_towards_centerline(c, a):
    k = control.pure_pursuit_curvature(c, a, 1.0)
    g_y = c * math.cos(a) + math.sqrt(1 - c * c) * math.sin(a)
    assert math.copysign(1.0, k) == math.copysign(1.0, g_y) or abs(g_y) < 1e-12


def test_errors_are_vehicle_relative():
    e, h = control.centerline_errors(0.2, -0.1)
    assert (e, h) == (-0.2, 0.1)


def test_follow_row_stops_when_rows_lost_or_localization_invalid():
    p = ControllerParams(speed_mps=0.3)
    ok = control.follow_row(0.0, 0.0, 1.0, 0.0, True, "ok", p)
    assert ok.v == pytest.approx(0.3) and ok.reason == "following"
    lost = control.follow_row(0.0, 0.0, 1.0, p.row_lost_timeout_s + 0.01, True, "ok", p)
    assert (lost.v, lost.w) == (0.0, 0.0) and "rows lost" in lost.reason
    bad = control.follow_row(0.0, 0.0, 1.0, 0.0, False, "no pose", p)
    assert (bad.v, bad.w) == (0.0, 0.0) and "localization" in bad.reason
    nan = control.follow_row(math.nan, 0.0, 1.0, 0.0, True, "ok", p)
    assert (nan.v, nan.w) == (0.0, 0.0)


def test_low_confidence_slows_down():
    p = ControllerParams(speed_mps=0.3, min_confidence=0.3, slow_down_confidence=0.6)
    half = control.follow_row(0.0, 0.0, 0.45, 0.0, True, "ok", p)
    assert half.v == pytest.approx(0.15)


def test_localization_valid():
    p = ControllerParams(max_position_std_m=1.0, pose_timeout_s=0.5)
    assert control.localization_valid(0.1, 0.5, p)[0]
    assert not control.localization_valid(0.6, 0.5, p)[0]
    assert not control.localization_valid(0.1, 1.5, p)[0]
    assert not control.localization_valid(0.1, math.nan, p)[0]


def _pose(t, var=0.01):
    m = PoseWithCovarianceStamped(header=Header(t, "map"))
    m.pose.covariance[0] = m.pose.covariance[7] = var
    return m


def _rows(t, offset=0.05, conf=0.95, lost=False):
    return CropRowState(header=Header(t, "base_link"), centerline_offset=offset, centerline_angle=0.0,
                        row_width=0.76, confidence=conf, lost=lost)


def test_centerline_node_publishes_and_stops():
    node = CenterlineNode(ControllerParams(speed_mps=0.3))
    rec = Recorder()
    node.attach(rec)
    rec.t = 1.0
    rec.feed(topics.LOCALIZATION_POSE, _pose(1.0))
    rec.feed(topics.CROP_ROW_STATE, _rows(1.0, offset=0.05))
    cl = rec.last(topics.ROW_CENTERLINE)
    assert cl.valid and cl.lateral_offset == pytest.approx(-0.05)
    cmd = rec.last(topics.CMD_VEL)
    assert cmd.linear.x == pytest.approx(0.3) and cmd.angular.z > 0  # centre is left -> turn left
    # rows lost: after the timeout the command is zero
    rec.feed(topics.LOCALIZATION_POSE, _pose(1.5))
    rec.t = 1.6
    rec.feed(topics.CROP_ROW_STATE, _rows(1.6, lost=True))
    assert rec.last(topics.CMD_VEL).linear.x == 0.0
    # watchdog: no row state at all for a while -> stop
    rec.t = 3.0
    for _p, cb in rec.timers:
        cb()
    assert rec.last(topics.CMD_VEL).linear.x == 0.0
    assert node.stop_reasons


def test_centerline_node_stops_without_localization():
    node = CenterlineNode(ControllerParams(speed_mps=0.3))
    rec = Recorder()
    node.attach(rec)
    rec.t = 1.0
    rec.feed(topics.CROP_ROW_STATE, _rows(1.0))
    assert rec.last(topics.CMD_VEL).linear.x == 0.0
    # a huge covariance is invalid localization too
    rec.feed(topics.LOCALIZATION_POSE, _pose(1.0, var=100.0))
    rec.feed(topics.CROP_ROW_STATE, _rows(1.05))
    assert rec.last(topics.CMD_VEL).linear.x == 0.0


def test_centerline_node_ignores_backwards_stamps(caplog):
    node = CenterlineNode(ControllerParams(speed_mps=0.3))
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.LOCALIZATION_POSE, _pose(2.0))
    rec.feed(topics.CROP_ROW_STATE, _rows(2.0))
    n = len(rec.published[topics.CMD_VEL])
    with caplog.at_level("WARNING"):
        rec.feed(topics.CROP_ROW_STATE, _rows(1.0))
    assert len(rec.published[topics.CMD_VEL]) == n
    assert "not after" in caplog.text


def test_centerline_node_stops_on_a_nan_pose():
    node = CenterlineNode(ControllerParams(speed_mps=0.3))
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.LOCALIZATION_POSE, _pose(1.0))
    rec.feed(topics.CROP_ROW_STATE, _rows(1.0))
    assert rec.last(topics.CMD_VEL).linear.x > 0
    bad = _pose(1.02)
    bad.pose.pose.position.x = math.nan
    rec.feed(topics.LOCALIZATION_POSE, bad)
    rec.feed(topics.CROP_ROW_STATE, _rows(1.05))
    assert rec.last(topics.CMD_VEL).linear.x == 0.0
    assert "localization invalid" in node.last_command.reason


def test_a_rows_lost_stop_says_why_and_is_logged_once_per_episode(caplog):
    p = ControllerParams(speed_mps=0.3)
    lost = control.follow_row(0.0, 0.0, 0.2, 0.62, True, "ok", p)
    assert lost.reason == "stop: rows lost (no usable row state for 0.62 s > 0.5 s; confidence 0.20, usable from 0.3)"
    assert control.follow_row(0.0, 0.0, 1.0, math.inf, True, "ok", p).reason.startswith(
        "stop: rows lost (no usable row state yet")
    node = CenterlineNode(p)
    rec = Recorder()
    node.attach(rec)
    rec.t = 1.0
    rec.feed(topics.LOCALIZATION_POSE, _pose(1.0))
    rec.feed(topics.CROP_ROW_STATE, _rows(1.0))  # following
    with caplog.at_level("WARNING"):
        for k in range(10):  # ten commands of one stop episode, each with another age in its reason
            rec.t = 1.6 + 0.1 * k
            rec.feed(topics.LOCALIZATION_POSE, _pose(rec.t))
            rec.feed(topics.CROP_ROW_STATE, _rows(rec.t, lost=True))
    assert rec.last(topics.CMD_VEL).linear.x == 0.0
    assert node.stop_reasons == {"stop: rows lost": 10}
    assert sum("stop: rows lost" in r.getMessage() for r in caplog.records) == 1


def test_navigation_status_says_waiting_following_stopped_and_why():
    """/navigation/status: WAITING before the rows were followed, FOLLOWING, STOPPED with the stop's reason
    as it began and its start; a new message on each change of state or reason, a heartbeat every second
    otherwise; each FOLLOWING -> STOPPED counts one stop episode."""
    from agrinav.msgs import NavigationStatus as S

    node = CenterlineNode(ControllerParams(speed_mps=0.3))
    rec = Recorder()
    node.attach(rec)

    def step(t, rows=True, lost=False, pose=True):
        rec.t = t
        if pose:
            rec.feed(topics.LOCALIZATION_POSE, _pose(t))
        if rows:
            rec.feed(topics.CROP_ROW_STATE, _rows(t, lost=lost))
        return rec.published.get(topics.NAVIGATION_STATUS, [])

    out = step(0.5, pose=False)  # rows but no pose yet
    assert [(m.state, m.reason.split(" (")[0]) for m in out] == [(S.WAITING, "stop: waiting for rows and localization")]
    out = step(1.0)
    assert (out[-1].state, out[-1].reason, out[-1].since, out[-1].stop_episodes) == (S.FOLLOWING, "following", 1.0, 0)
    for k in range(1, 26):  # 2.5 s of following at 10 Hz: one heartbeat a second, nothing else
        out = step(1.0 + 0.1 * k)
    assert len(out) == 4 and all(m.state == S.FOLLOWING and m.since == 1.0 for m in out[1:])
    assert [round(m.header.stamp, 1) for m in out[1:]] == [1.0, 2.0, 3.0]
    for k in range(10):  # rows lost: stopped after the 0.5 s timeout, one message for the whole episode
        out = step(3.6 + 0.1 * k, lost=True)
    stopped = [m for m in out if m.state == S.STOPPED]
    assert len(stopped) == 1 and stopped[0].reason.startswith("stop: rows lost (no usable row state for")
    assert stopped[0].since == pytest.approx(4.1) and stopped[0].stop_episodes == 1
    out = step(4.6)  # rows back: following again, then a second stop counts a second episode
    assert out[-1].state == S.FOLLOWING and out[-1].stop_episodes == 1
    rec.t = 6.0
    for _p, cb in rec.timers:  # the watchdog: no row state for 1.4 s
        cb()
    out = rec.published[topics.NAVIGATION_STATUS]
    assert (out[-1].state, out[-1].stop_episodes) == (S.STOPPED, 2) and out[-1].since == 6.0


def _run_status(params, feed):
    """A centerline node fed by ``feed(rec)``; its /navigation/status messages and the node."""
    node = CenterlineNode(params)
    rec = Recorder()
    node.attach(rec)
    feed(rec)
    return rec.published.get(topics.NAVIGATION_STATUS, []), node


def test_a_standstill_at_low_confidence_is_a_named_stop_not_following():
    """Confidence at the controller's floor inside the 0.5 s grace period slows the tractor to 0: that
    is a stop with its own reason (the status used to say FOLLOWING while /cmd_vel was 0)."""
    from agrinav.msgs import NavigationStatus as S

    p = ControllerParams(speed_mps=0.3, min_confidence=0.3, slow_down_confidence=0.6)
    stop = control.follow_row(0.0, 0.0, 0.3, 0.0, True, "ok", p)
    assert (stop.v, stop.w) == (0.0, 0.0) and stop.reason.startswith("stop: low row confidence (0.30")

    def feed(rec):
        for k, conf in enumerate([0.95, 0.95, 0.3, 0.3, 0.95]):
            rec.t = 1.0 + 0.1 * k
            rec.feed(topics.LOCALIZATION_POSE, _pose(rec.t))
            rec.feed(topics.CROP_ROW_STATE, _rows(rec.t, conf=conf))

    out, node = _run_status(p, feed)
    assert [(S.NAMES[m.state], control.reason_key(m.reason)) for m in out] == [
        ("FOLLOWING", "following"), ("STOPPED", "stop: low row confidence"), ("FOLLOWING", "following")]
    assert out[1].stop_episodes == 1 and node.stop_reasons == {"stop: low row confidence": 2}


def test_waiting_says_which_input_is_missing():
    def feed(rec):
        rec.t = 1.0
        rec.feed(topics.CROP_ROW_STATE, _rows(1.0))  # rows, but no pose ever

    out, _node = _run_status(ControllerParams(speed_mps=0.3), feed)
    assert out[-1].reason.startswith("stop: waiting for rows and localization (localization invalid (no localization")


def test_without_required_localization_a_rows_lost_stop_does_not_flap():
    """require_localization false: the watchdog names the rows, as the row callback does; the status used
    to alternate between 'localization invalid' and 'rows lost' every 50 ms."""
    def feed(rec):
        for k in range(40):  # no pose at all; rows lost from 2 s; the watchdog between the scans
            rec.t = 1.0 + 0.05 * k
            if k % 2 == 0:
                rec.feed(topics.CROP_ROW_STATE, _rows(rec.t, lost=rec.t >= 2.0))
            else:
                for _p, cb in rec.timers:
                    cb()

    out, node = _run_status(ControllerParams(speed_mps=0.3, require_localization=False), feed)
    changes = list(node.status_log)
    assert [(s, control.reason_key(r)) for _t, s, r in changes] == [("FOLLOWING", "following"),
                                                                   ("STOPPED", "stop: rows lost")]
    assert "stop: localization invalid" not in node.stop_reasons


def test_a_stop_whose_cause_changes_keeps_its_start_and_the_heartbeat_has_current_details():
    """Low row confidence, then rows lost: one stop; `since` stays when the tractor stopped, the status_log
    has both causes, and the once-a-second repeat carries the reason's current details (with the last
    row state's confidence, also from the watchdog)."""
    from agrinav.msgs import NavigationStatus as S

    def feed(rec):
        rec.t = 1.0
        rec.feed(topics.LOCALIZATION_POSE, _pose(1.0))
        rec.feed(topics.CROP_ROW_STATE, _rows(1.0))
        for k in range(1, 31):  # 3 s of lost row states at confidence 0
            rec.t = 1.0 + 0.1 * k
            rec.feed(topics.LOCALIZATION_POSE, _pose(rec.t))
            rec.feed(topics.CROP_ROW_STATE, _rows(rec.t, conf=0.0, lost=True))
        rec.t = 4.5
        rec.feed(topics.LOCALIZATION_POSE, _pose(4.5))
        for _p, cb in rec.timers:  # the watchdog, no row state for 0.5 s
            cb()

    out, node = _run_status(ControllerParams(speed_mps=0.3), feed)
    log = [(s, control.reason_key(r)) for _t, s, r in node.status_log]
    assert log == [("FOLLOWING", "following"), ("STOPPED", "stop: low row confidence"), ("STOPPED", "stop: rows lost")]
    stopped = [m for m in out if m.state == S.STOPPED]
    assert all(m.since == pytest.approx(1.1) and m.stop_episodes == 1 for m in stopped)
    beats = [m for m in stopped if m.reason.startswith("stop: rows lost")]
    assert len(beats) >= 3 and beats[0].reason != beats[-1].reason  # the age grows in the details
    assert "confidence 0.00, usable from 0.3" in out[-1].reason  # the watchdog's reason too


def test_the_watchdog_does_not_quote_a_good_confidence_when_row_states_stop_coming():
    def feed(rec):
        rec.t = 1.0
        rec.feed(topics.LOCALIZATION_POSE, _pose(1.0))
        rec.feed(topics.CROP_ROW_STATE, _rows(1.0, conf=0.95))  # a good one, then nothing
        rec.t = 2.1
        rec.feed(topics.LOCALIZATION_POSE, _pose(2.1))
        for _p, cb in rec.timers:
            cb()

    out, _node = _run_status(ControllerParams(speed_mps=0.3), feed)
    assert out[-1].reason.startswith("stop: rows lost (no usable row state for 1.10 s") and "confidence" not in out[-1].reason
