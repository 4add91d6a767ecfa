"""Bad input at the node level: each is rejected with a log line, never a crash or a corrupted state."""

import math

import numpy as np
import pytest

from agrinav.geo import LocalFrame
from agrinav.msgs import Header, Imu, LaserScan, NavSatFix, Odometry, quaternion_from_yaw
from agrinav.msgs import topics
from agrinav.nodes.localization import LocalizationNode
from agrinav.nodes.row_detection import RowDetectionNode
from agrinav.runtime.node import Recorder

FRAME = LocalFrame(10.0, 105.7, 2.0)


def _scan(t, ranges):
    n = len(ranges)
    inc = math.radians(270) / max(n - 1, 1)
    return LaserScan(header=Header(t, "laser"), angle_min=-math.radians(135), angle_max=math.radians(135),
                     angle_increment=inc, range_min=0.05, range_max=8.0, ranges=np.asarray(ranges, float))


def _corridor_ranges(n=1080, half=0.38):
    a = -math.radians(135) + np.arange(n) * math.radians(270) / (n - 1)
    with np.errstate(divide="ignore"):
        r = np.where(np.abs(np.sin(a)) > 1e-3, half / np.abs(np.sin(a)), np.inf)
    return np.where(r <= 8.0, r, np.inf)


@pytest.mark.parametrize("ranges", [
    np.full(1080, np.nan), np.full(1080, np.inf), np.full(1080, -1.0), np.zeros(0), np.full(1080, 1e9),
])
def test_row_node_survives_garbage_scans(ranges, caplog):
    node = RowDetectionNode()
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.SCAN, _scan(0.1, _corridor_ranges()))
    good = rec.last(topics.CROP_ROW_STATE)
    assert not good.lost and good.confidence > 0.5
    with caplog.at_level("WARNING"):
        rec.feed(topics.SCAN, _scan(0.2, ranges))
    assert caplog.records, "a garbage scan must be logged"
    st = rec.last(topics.CROP_ROW_STATE)
    assert st is not None
    assert not st.left.detected and not st.right.detected  # nothing fitted on garbage
    assert st.confidence <= good.confidence
    # the tracker still holds the rows from before (prediction only), state finite
    assert math.isfinite(st.centerline_offset)


def test_row_node_rejects_backwards_scan_stamp(caplog):
    node = RowDetectionNode()
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.SCAN, _scan(1.0, _corridor_ranges()))
    n = len(rec.published[topics.CROP_ROW_STATE])
    with caplog.at_level("WARNING"):
        rec.feed(topics.SCAN, _scan(0.5, _corridor_ranges()))
    assert len(rec.published[topics.CROP_ROW_STATE]) == n
    assert "not after" in caplog.text


def test_row_node_rejects_nan_odometry(caplog):
    node = RowDetectionNode()
    rec = Recorder()
    node.attach(rec)
    o = Odometry(header=Header(0.05, "odom"))
    o.twist.twist.linear.x = math.nan
    with caplog.at_level("WARNING"):
        rec.feed(topics.ODOM, o)
    assert "non-finite" in caplog.text
    rec.feed(topics.SCAN, _scan(0.1, _corridor_ranges()))
    assert math.isfinite(rec.last(topics.CROP_ROW_STATE).centerline_offset)


def _imu(t, yaw=0.0):
    m = Imu(header=Header(t, "imu_link"), orientation=quaternion_from_yaw(yaw))
    m.orientation_covariance[:] = np.diag([1e-4] * 3).ravel()
    m.angular_velocity_covariance[:] = np.diag([2.5e-5] * 3).ravel()
    return m


def _fix(t, e=0.0, n=0.0, var=0.18):
    lat, lon, alt = FRAME.to_geodetic(e, n, 0.0)
    f = NavSatFix(header=Header(t, "gnss_link"), latitude=lat, longitude=lon, altitude=alt)
    f.position_covariance[:] = np.diag([var, var, 4 * var]).ravel()
    return f


def _drive(rec, t_end, fixes=True):
    t = 0.0
    k = 0
    while t < t_end:
        rec.t = t
        rec.feed(topics.IMU, _imu(t))
        if k % 50 == 0 and fixes:
            rec.feed(topics.FIX, _fix(t))
        k += 1
        t = round(t + 0.02, 6)


@pytest.mark.parametrize("bad", ["nan_lat", "inf_lon", "nan_cov", "negative_cov", "huge_cov", "no_fix"])
def test_localization_node_rejects_bad_fixes(bad, caplog):
    node = LocalizationNode(frame=FRAME)
    rec = Recorder()
    node.attach(rec)
    _drive(rec, 3.0)
    before = node.ekf.state.copy(), node.ekf.covariance.copy()
    f = _fix(3.01, 1.0, 1.0)
    if bad == "nan_lat":
        f.latitude = math.nan
    elif bad == "inf_lon":
        f.longitude = math.inf
    elif bad == "nan_cov":
        f.position_covariance[0] = math.nan
    elif bad == "negative_cov":
        f.position_covariance[0] = -1.0
    elif bad == "huge_cov":
        f.position_covariance[0] = f.position_covariance[4] = 1e12
    elif bad == "no_fix":
        f.status = NavSatFix.STATUS_NO_FIX
    with caplog.at_level("INFO"):
        rec.feed(topics.FIX, f)
    after = node.ekf.state, node.ekf.covariance
    assert np.all(np.isfinite(after[0])) and np.all(np.isfinite(after[1]))
    # position unchanged by the bad fix (only predicted, no update towards (1, 1))
    assert abs(after[0][0] - before[0][0]) < 0.05 and abs(after[0][1] - before[0][1]) < 0.05
    assert caplog.records, "a bad fix must be logged"


def test_localization_node_rejects_backwards_stamps(caplog):
    node = LocalizationNode(frame=FRAME)
    rec = Recorder()
    node.attach(rec)
    _drive(rec, 2.0)
    x = node.ekf.state.copy()
    t_filter = node.ekf.t
    with caplog.at_level("WARNING"):
        rec.feed(topics.IMU, _imu(0.5, yaw=1.0))
    assert node.ekf.t == t_filter
    assert np.allclose(node.ekf.state, x)
    assert caplog.records


def test_localization_node_publishes_pose_and_status():
    node = LocalizationNode(frame=FRAME)
    rec = Recorder()
    node.attach(rec)
    _drive(rec, 5.0)
    pose = rec.last(topics.LOCALIZATION_POSE)
    assert pose.header.frame_id == "map"
    assert math.hypot(pose.pose.pose.position.x, pose.pose.pose.position.y) < 1.5
    st = rec.last(topics.GNSS_STATUS)
    assert st.status == 0  # AVAILABLE
    # then no fixes: OUTAGE after the 2 s switch
    for k in range(1, 200):
        t = 5.0 + 0.02 * k
        rec.t = t
        rec.feed(topics.IMU, _imu(t))
    assert rec.last(topics.GNSS_STATUS).status == 2


def test_a_rotated_box_from_another_publisher_is_read_as_the_box_around_it():
    """vision_msgs boxes carry a rotation; ours is always 0. The spray node reads any box through
    ``xyxy``: a rotated rice box must veto all the ground it covers, and a broken rotation makes the
    box non-finite (the frame is then malformed: no spray from it)."""
    from agrinav.msgs import BoundingBox2D, Detection2D, Detection2DArray, ObjectHypothesisWithPose
    from agrinav.nodes.spray import detection_hypotheses

    assert BoundingBox2D(100, 50, 0.0, 40, 4).xyxy() == (80, 48, 120, 52)
    assert np.allclose(BoundingBox2D(100, 50, math.pi / 2, 40, 4).xyxy(), (98, 30, 102, 70))
    d = (20 + 2) * math.sqrt(2) / 2  # half-extent of a 40 x 4 box turned 45 degrees
    assert np.allclose(BoundingBox2D(100, 50, math.pi / 4, 40, 4).xyxy(), (100 - d, 50 - d, 100 + d, 50 + d))
    for bad in (math.nan, math.inf, -math.inf):
        assert not np.isfinite(BoundingBox2D(100, 50, bad, 40, 4).xyxy()).any()
    msg = Detection2DArray(detections=[Detection2D(results=[ObjectHypothesisWithPose("1", 0.9)],
                                                   bbox=BoundingBox2D(100, 50, math.pi / 2, 40, 4))])
    boxes, hyps = detection_hypotheses(msg)
    assert np.allclose(boxes, [[98, 30, 102, 70]]) and hyps == [[("1", 0.9)]]


def test_row_node_logs_a_repeated_detector_warning_once_per_episode(caplog):
    """Past the end of a field every scan is empty: the detector's warning is logged on the first such
    scan, counted on the others, and logged again after a good scan ended the episode."""
    node = RowDetectionNode()
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.SCAN, _scan(0.1, _corridor_ranges()))
    with caplog.at_level("WARNING"):
        for k in range(10):
            rec.feed(topics.SCAN, _scan(0.2 + 0.1 * k, np.full(1080, np.inf)))
        rec.feed(topics.SCAN, _scan(1.3, _corridor_ranges()))
        rec.feed(topics.SCAN, _scan(1.4, np.full(1080, np.inf)))
    said = [r.getMessage() for r in caplog.records if "no rows detected" in r.getMessage()]
    assert len(said) == 2
    assert sum(node.detector_warnings.values()) == 11
