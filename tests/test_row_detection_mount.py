"""A LiDAR mounted ahead of base_link: the row node publishes rows in base_link, not in the laser frame."""

from __future__ import annotations

import numpy as np
import pytest

from agrinav.msgs import Header, LaserScan, topics
from agrinav.nodes.row_detection import RowDetectionNode
from agrinav.runtime.node import Recorder
from agrinav.sim.sensors import LidarParams, LidarSensor

ROW_Y = 0.38


def _rows_sensor(mount_x):
    xs = np.arange(-3.0, 9.0, 0.17)
    px = np.concatenate([xs, xs])
    py = np.concatenate([np.full_like(xs, ROW_Y), np.full_like(xs, -ROW_Y)])
    return LidarSensor(LidarParams(range_noise_m=0.0, dropout_prob=0.0, mount_x_m=mount_x), px, py,
                       np.full(len(px), 0.04), np.full(len(px), 0.45))


def _state(mount_x, node_x, y=0.05, yaw=0.12, scans=8):
    """The row state after ``scans`` scans of a vehicle standing at (0, y, yaw) beside rows along x."""
    sensor = _rows_sensor(mount_x)
    node = RowDetectionNode(lidar_x_m=node_x)
    rec = Recorder()
    node.attach(rec)
    p = sensor.params
    for k in range(scans):
        rec.feed(topics.SCAN, LaserScan(header=Header(0.1 * k, "laser"), angle_min=p.angle_min,
                                        angle_max=p.angle_min + p.angle_increment * (p.beams - 1),
                                        angle_increment=p.angle_increment, range_min=p.range_min,
                                        range_max=p.range_max, ranges=sensor.true_ranges(0.0, y, yaw)))
    return rec.last(topics.CROP_ROW_STATE)


def test_rows_are_published_in_base_link_whatever_the_mount():
    # base_link at y = 0.05, heading 0.12 rad across rows at y = +-0.38: a LiDAR at base_link and one
    # 0.6 m ahead of it must report the same rows (the fitted lines lie on the hills' near faces)
    at_base, ahead = _state(0.0, 0.0), _state(0.6, 0.6)
    assert not at_base.lost and not ahead.lost
    assert at_base.left.distance == pytest.approx(ROW_Y - 0.05 - 0.04, abs=0.03)  # hill radius 0.04 m
    for a, b in ((at_base.left, ahead.left), (at_base.right, ahead.right)):
        assert b.distance == pytest.approx(a.distance, abs=0.005)
        assert b.angle == pytest.approx(a.angle, abs=0.005)
    assert ahead.left.angle == pytest.approx(-0.12, abs=0.01)


def test_ignoring_the_mount_moves_the_rows_by_its_lever_arm():
    # the same scans read as if the LiDAR sat at base_link: off by mount_x * sin(heading) = 0.6 * 0.12
    right, wrong = _state(0.6, 0.6), _state(0.6, 0.0)
    assert right.left.distance - wrong.left.distance == pytest.approx(0.6 * np.sin(0.12), abs=0.006)


@pytest.mark.parametrize("mount_x", [0.0, 0.6])
def test_lidar_ground_speed_with_a_lidar_ahead(mount_x):
    """/odom/lidar from a moving vehicle with 20 % wheel slip: published on (nearly) every scan and
    accurate whatever the mount (its bearings are taken from the LiDAR, its points are base_link's)."""
    import math

    from agrinav.sim.world import World, WorldParams

    wp = WorldParams()
    wp.lidar.mount_x_m = mount_x
    wp.vehicle.wheel_slip = 0.2
    world = World(wp, 0)
    node = RowDetectionNode(lidar_x_m=mount_x)
    rec = Recorder()
    node.attach(rec)
    lp, op, dur = wp.lidar, wp.odom, 6.0
    events = sorted([(op.phase_s + k / op.rate_hz, 0) for k in range(int(dur * op.rate_hz))]
                    + [(lp.phase_s + k / lp.rate_hz, 1) for k in range(int(dur * lp.rate_hz))])
    where, n_scans = {}, 0
    for t, kind in events:
        rec.t = t
        if kind == 0:
            rec.feed(topics.ODOM, world.odom(t))
        else:
            rec.feed(topics.SCAN, world.scan(t))
            where[round(t, 6)] = (world.vehicle.x, world.vehicle.y)
            n_scans += 1
    stamps = sorted(where)
    errors = []
    for msg in rec.published[topics.LIDAR_ODOM]:
        i = stamps.index(round(msg.header.stamp, 6))
        if i:
            (x0, y0), (x1, y1) = where[stamps[i - 1]], where[stamps[i]]
            errors.append(msg.twist.twist.linear.x - math.hypot(x1 - x0, y1 - y0) / (stamps[i] - stamps[i - 1]))
    assert len(errors) >= 0.9 * n_scans - 2
    assert np.std(errors) < 0.01 and abs(np.mean(errors)) < 0.005
