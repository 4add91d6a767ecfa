"""/rows/reset (std_msgs/Empty): the operator's way out of a "rows lost" stop that the row tracker does not
leave by itself - here the vehicle slid sideways without its odometry noticing, so every line it sees
disagrees with the dead-reckoned corridor and is refused (docs/ROWS.md, "Gaps in the rows")."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from agrinav.msgs import Empty, Header, LaserScan, topics
from agrinav.nodes.row_detection import RowDetectionNode
from agrinav.runtime import bag, dds
from agrinav.runtime.node import Recorder
from agrinav.sim.sensors import LidarParams, LidarSensor

ROW_Y = 0.38
SLIDE = 0.3  # m to the left, unseen by the odometry: more than the offset-jump gate (0.25 x 0.76 = 0.19 m)


def _sensor() -> LidarSensor:
    xs = np.arange(-3.0, 9.0, 0.17)
    px = np.concatenate([xs, xs])
    py = np.concatenate([np.full_like(xs, ROW_Y), np.full_like(xs, -ROW_Y)])
    return LidarSensor(LidarParams(range_noise_m=0.0, dropout_prob=0.0), px, py,
                       np.full(len(px), 0.04), np.full(len(px), 0.45))


class _Run:
    def __init__(self):
        self.sensor = _sensor()
        self.node = RowDetectionNode()
        self.rec = Recorder()
        self.node.attach(self.rec)
        self.t = 0.0

    def scans(self, n: int, y: float):
        """``n`` scans at 10 Hz from a vehicle standing at (0, y) heading along the rows; the last state."""
        p = self.sensor.params
        for _ in range(n):
            self.t += 0.1
            self.rec.t = self.t
            self.rec.feed(topics.SCAN, LaserScan(
                header=Header(self.t, "laser"), angle_min=p.angle_min,
                angle_max=p.angle_min + p.angle_increment * (p.beams - 1), angle_increment=p.angle_increment,
                range_min=p.range_min, range_max=p.range_max, ranges=self.sensor.true_ranges(0.0, y, 0.0)))
        return self.rec.last(topics.CROP_ROW_STATE)


def _lost_after_the_slide() -> _Run:
    run = _Run()
    st = run.scans(10, 0.0)
    assert not st.lost and st.centerline_offset == pytest.approx(0.0, abs=0.01)
    st = run.scans(30, SLIDE)  # 3 s: past the tracker's prediction limits
    assert st.lost and st.confidence == 0.0
    return run


def test_without_a_reset_the_slid_corridor_stays_lost():
    run = _lost_after_the_slide()
    st = run.scans(30, SLIDE)
    assert st.lost  # the lines are compared with the dead-reckoned rows, SLIDE away: refused for good
    assert "offset jump" in run.node.tracker.lost_reason


def test_reset_reinitialises_the_rows_from_the_next_scans(caplog):
    run = _lost_after_the_slide()
    with caplog.at_level(logging.WARNING):
        run.rec.feed(topics.ROWS_RESET, Empty())
    assert run.node.resets == 1
    said = [r.getMessage() for r in caplog.records if "row tracker reset" in r.getMessage()]
    assert len(said) == 1 and "/rows/reset" in said[0] and "offset jump" in said[0]  # names what it ended
    st = run.scans(5, SLIDE)
    assert not st.lost and st.left.detected and st.right.detected
    # the corridor where the vehicle now is: its centreline SLIDE to the right of base_link
    assert st.centerline_offset == pytest.approx(-SLIDE, abs=0.02)


def test_reset_while_tracking_keeps_following_the_same_corridor(caplog):
    run = _Run()
    before = run.scans(10, 0.05)
    with caplog.at_level(logging.WARNING):
        run.rec.feed(topics.ROWS_RESET, Empty())
    assert run.node.resets == 1 and not run.node.tracker.left.initialized  # forgotten
    assert any("was: corridor tracked" in r.getMessage() for r in caplog.records)
    after = run.scans(5, 0.05)
    assert not after.lost and run.node.tracker.left.accepted <= 5  # started again from these scans
    assert after.centerline_offset == pytest.approx(before.centerline_offset, abs=0.01)


def test_a_reset_before_any_row_says_so(caplog):
    run = _Run()
    with caplog.at_level(logging.WARNING):
        run.rec.feed(topics.ROWS_RESET, Empty())
    assert any("was: rows not yet found" in r.getMessage() for r in caplog.records)


def test_rows_reset_is_std_msgs_empty_on_bags_and_dds():
    assert topics.TOPICS[topics.ROWS_RESET] is Empty
    ros, name = bag.to_ros(Empty())
    assert name == "std_msgs/msg/Empty" and bag.from_ros(ros, name) == Empty()
    cdr, msgtype = dds.encode(Empty())
    # what rclpy sends for std_msgs/msg/Empty: CDR little-endian header, then its one uint8 placeholder
    assert msgtype == "std_msgs/msg/Empty" and cdr == b"\x00\x01\x00\x00\x00"
    assert dds.decode(cdr, msgtype) == Empty()
