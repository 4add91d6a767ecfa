"""Test helpers: one populated message of every type, and a deep equality that knows float32 arrays."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from agrinav.msgs import types as T


def _h(t: float, frame: str = "base_link") -> T.Header:
    return T.Header(t, frame)


def _rng_cov(rng, n: int) -> np.ndarray:
    return rng.normal(size=n)


def sample_messages(t: float, rng) -> dict[str, object]:
    """One message of each type we record, stamped ``t`` (topic -> message)."""
    scan = T.LaserScan(_h(t, "laser"), -1.5, 1.5, 0.01, 1e-5, 0.1, 0.1, 30.0,
                       rng.uniform(0.1, 30.0, 301), rng.uniform(0, 100, 301))
    imu = T.Imu(_h(t, "imu_link"), T.Quaternion(0.1, -0.2, 0.3, 0.927), _rng_cov(rng, 9), T.Vector3(0.01, -0.02, 0.3),
                _rng_cov(rng, 9), T.Vector3(0.1, 0.2, 9.81), _rng_cov(rng, 9))
    odom = T.Odometry(_h(t, "odom"), "base_link",
                      T.PoseWithCovariance(T.Pose(T.Point(1.0, 2.0, 0.1), T.Quaternion(0, 0, 0.38, 0.925)),
                                           _rng_cov(rng, 36)),
                      T.TwistWithCovariance(T.Twist(T.Vector3(0.9, 0.01, 0), T.Vector3(0, 0, -0.2)),
                                            _rng_cov(rng, 36)))
    fix = T.NavSatFix(_h(t, "gps"), 1, 1, 35.123456789, 139.987654321, 12.5, np.diag([0.5, 0.6, 2.0]).reshape(-1), 2)
    img = T.Image(_h(t, "camera"), 4, 5, "rgb8", rng.integers(0, 256, (4, 5, 3), dtype=np.uint8))
    info = T.CameraInfo(_h(t, "camera"), 480, 640, "plumb_bob", rng.normal(size=5),
                        np.array([500.0, 0, 320, 0, 500, 240, 0, 0, 1]))
    twist = T.Twist(T.Vector3(0.33, 0, 0), T.Vector3(0, 0, 0.05))
    pose = T.PoseWithCovarianceStamped(_h(t, "map"), T.PoseWithCovariance(
        T.Pose(T.Point(3.0, -4.0, 0.0), T.Quaternion(0, 0, 0.1, 0.995)), _rng_cov(rng, 36)))
    dets = T.Detection2DArray(_h(t, "camera"), [
        T.Detection2D(_h(t, "camera"), [T.ObjectHypothesisWithPose("1", 0.9), T.ObjectHypothesisWithPose("2", 0.1)],
                      T.BoundingBox2D(100.5, 50.25, 0.0, 20.0, 30.0), "det-0"),
        T.Detection2D(_h(t, "camera"), [T.ObjectHypothesisWithPose("2", 0.75)],
                      T.BoundingBox2D.from_xyxy(10, 20, 40, 60), ""),
    ])
    rows = T.CropRowState(_h(t), T.RowLine(0.2, 0.01, np.array([1e-3, 1e-5, 1e-5, 1e-4]), True, True, 42, 0.0),
                          T.RowLine(-0.1, -0.02, np.array([2e-3, 0, 0, 2e-4]), False, True, 0, math.inf),
                          0.05, -0.005, 0.3, 0.93, False)
    cl = T.RowCenterline(_h(t), -0.03, 0.01, 0.3, 0.93, True)
    gs = T.GnssStatus(_h(t, "map"), T.GnssStatus.OUTAGE, math.inf, True, 4.5, 12, 3)
    spray = T.SprayCommand(_h(t), [True, False, True], ["weed", "rice", "weed"])
    nav = T.NavigationStatus(_h(t), T.NavigationStatus.STOPPED, "stop: rows lost (no usable row state for 0.62 s)",
                             t - 0.6, 2)
    labels = T.LabelInfo(_h(t, "camera"), [T.VisionClass(1, "rice"), T.VisionClass(2, "weed")], 0.05)
    return {"/scan": scan, "/imu": imu, "/odom": odom, "/fix": fix, "/camera/image": img,
            "/camera/camera_info": info, "/cmd_vel": twist, "/localization/pose": pose,
            "/weeddet/detections": dets, "/crop_row_state": rows, "/row_centerline": cl, "/gnss/status": gs,
            "/spray/command": spray, "/weeddet/label_info": labels, "/navigation/status": nav}


def assert_same(a, b, path: str = "msg") -> None:
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        b = np.asarray(b)
        assert a.shape == b.shape, f"{path}: shape {a.shape} != {b.shape}"
        if a.dtype == np.uint8:
            assert np.array_equal(a, b), path
        else:  # LaserScan ranges travel as float32
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6, err_msg=path)
    elif isinstance(a, float):
        assert (a == b) if math.isinf(a) else math.isclose(a, b, rel_tol=1e-12, abs_tol=2e-9), f"{path}: {a} != {b}"
    elif isinstance(a, list):
        assert len(a) == len(b), f"{path}: len {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def local_pose(t: float, x: float, y: float = 0.0, yaw: float = 0.0, v: float = 0.5, w: float = 0.0,
               frame: str = "odom") -> T.Odometry:
    """An /odometry/local message: pose (x, y, yaw) and forward speed / yaw rate (v, w)."""
    msg = T.Odometry(header=T.Header(t, frame))
    msg.pose.pose.position.x = x
    msg.pose.pose.position.y = y
    msg.pose.pose.orientation = T.quaternion_from_yaw(yaw)
    msg.twist.twist.linear.x = v
    msg.twist.twist.angular.z = w
    return msg


def ground_detections(t: float, camera, items) -> T.Detection2DArray:
    """items: ((x, y) ground point in base_link at time t, label, score) -> a 6 px box around its pixel in
    ``camera`` (CameraParams)."""
    from agrinav.fusion.camera import GroundCamera

    cam = GroundCamera(camera)
    out = T.Detection2DArray(header=T.Header(t, "camera"))
    for (x, y), label, score in items:
        u, v = cam.ground_to_pixel(np.array([[x, y]]))[0]
        out.detections.append(T.Detection2D(bbox=T.BoundingBox2D.from_xyxy(u - 3, v - 3, u + 3, v + 3),
                                            results=[T.ObjectHypothesisWithPose(str(label), score)]))
    return out
