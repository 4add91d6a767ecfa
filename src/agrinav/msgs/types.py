"""Message dataclasses (see the package docstring for conventions)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np


def _zeros(n: int):
    return field(default_factory=lambda: np.zeros(n))


# ---------------------------------------------------------------- std_msgs / geometry_msgs


@dataclass(slots=True)
class Empty:
    """std_msgs/Empty: a trigger without content (``/rows/reset``)."""


@dataclass(slots=True)
class Header:
    """std_msgs/Header. ``stamp`` in seconds (simulated or recorded time)."""

    stamp: float = 0.0
    frame_id: str = ""


@dataclass(slots=True)
class Vector3:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass(slots=True)
class Point:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass(slots=True)
class Quaternion:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


def quaternion_from_yaw(yaw: float) -> Quaternion:
    """Rotation about +z by ``yaw`` radians."""
    return Quaternion(0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def yaw_from_quaternion(q: Quaternion) -> float:
    """Yaw (rotation about z) of a quaternion, in (-pi, pi]."""
    siny_cosp = 2.0 * (q.w * q.z + q.x * q.y)
    cosy_cosp = 1.0 - 2.0 * (q.y * q.y + q.z * q.z)
    return math.atan2(siny_cosp, cosy_cosp)


@dataclass(slots=True)
class Pose:
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass(slots=True)
class PoseWithCovariance:
    pose: Pose = field(default_factory=Pose)
    covariance: np.ndarray = _zeros(36)  # row-major 6x6 over (x, y, z, roll, pitch, yaw)


@dataclass(slots=True)
class PoseWithCovarianceStamped:
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass(slots=True)
class Twist:
    """geometry_msgs/Twist (the type of /cmd_vel)."""

    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass(slots=True)
class TwistWithCovariance:
    twist: Twist = field(default_factory=Twist)
    covariance: np.ndarray = _zeros(36)


# ---------------------------------------------------------------- sensor_msgs / nav_msgs


@dataclass(slots=True)
class LaserScan:
    """sensor_msgs/LaserScan. Beam i points at ``angle_min + i * angle_increment``."""

    header: Header = field(default_factory=Header)
    angle_min: float = 0.0
    angle_max: float = 0.0
    angle_increment: float = 0.0
    time_increment: float = 0.0
    scan_time: float = 0.0
    range_min: float = 0.0
    range_max: float = 0.0
    ranges: np.ndarray = _zeros(0)
    intensities: np.ndarray = _zeros(0)


@dataclass(slots=True)
class Imu:
    """sensor_msgs/Imu. A covariance whose first element is -1 means "not provided"."""

    header: Header = field(default_factory=Header)
    orientation: Quaternion = field(default_factory=Quaternion)
    orientation_covariance: np.ndarray = _zeros(9)
    angular_velocity: Vector3 = field(default_factory=Vector3)
    angular_velocity_covariance: np.ndarray = _zeros(9)
    linear_acceleration: Vector3 = field(default_factory=Vector3)
    linear_acceleration_covariance: np.ndarray = _zeros(9)


@dataclass(slots=True)
class Odometry:
    """nav_msgs/Odometry. Twist is in ``child_frame_id`` (base_link)."""

    header: Header = field(default_factory=Header)
    child_frame_id: str = "base_link"
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass(slots=True)
class NavSatFix:
    """sensor_msgs/NavSatFix. ``status`` is NavSatStatus.status: -1 no fix, 0 fix, 1 SBAS, 2 GBAS."""

    STATUS_NO_FIX: ClassVar[int] = -1
    STATUS_FIX: ClassVar[int] = 0
    COVARIANCE_TYPE_UNKNOWN: ClassVar[int] = 0
    COVARIANCE_TYPE_APPROXIMATED: ClassVar[int] = 1
    COVARIANCE_TYPE_DIAGONAL_KNOWN: ClassVar[int] = 2
    COVARIANCE_TYPE_KNOWN: ClassVar[int] = 3

    header: Header = field(default_factory=Header)
    status: int = 0
    service: int = 1
    latitude: float = 0.0
    longitude: float = 0.0
    altitude: float = 0.0
    position_covariance: np.ndarray = _zeros(9)  # ENU, m^2, row-major
    position_covariance_type: int = 2


@dataclass(slots=True)
class Image:
    """sensor_msgs/Image with ``data`` as an HxWx3 uint8 array (encoding rgb8)."""

    header: Header = field(default_factory=Header)
    height: int = 0
    width: int = 0
    encoding: str = "rgb8"
    data: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), np.uint8))


@dataclass(slots=True)
class CameraInfo:
    """sensor_msgs/CameraInfo (pinhole, plumb_bob). ``k`` is the row-major 3x3 intrinsic matrix."""

    header: Header = field(default_factory=Header)
    height: int = 0
    width: int = 0
    distortion_model: str = "plumb_bob"
    d: np.ndarray = _zeros(5)
    k: np.ndarray = _zeros(9)


# ---------------------------------------------------------------- vision_msgs


@dataclass(slots=True)
class ObjectHypothesisWithPose:
    """vision_msgs/ObjectHypothesisWithPose (hypothesis part). ``class_id`` "1" rice, "2" weed."""

    class_id: str = ""
    score: float = 0.0


@dataclass(slots=True)
class BoundingBox2D:
    """vision_msgs/BoundingBox2D: centre (pixels) and size."""

    center_x: float = 0.0
    center_y: float = 0.0
    theta: float = 0.0
    size_x: float = 0.0
    size_y: float = 0.0

    def xyxy(self) -> tuple[float, float, float, float]:
        """(x1, y1, x2, y2): the box, or for a rotated one (``theta`` rad, another publisher's) the axis-aligned
        box around it, so that nothing it covers is left out; a non-finite theta gives a non-finite box."""
        hx, hy = self.size_x / 2.0, self.size_y / 2.0
        if not math.isfinite(self.theta):
            return (math.nan,) * 4
        if self.theta != 0.0:
            c, s = abs(math.cos(self.theta)), abs(math.sin(self.theta))
            hx, hy = hx * c + hy * s, hx * s + hy * c
        return (self.center_x - hx, self.center_y - hy, self.center_x + hx, self.center_y + hy)

    @classmethod
    def from_xyxy(cls, x1: float, y1: float, x2: float, y2: float) -> "BoundingBox2D":
        return cls((x1 + x2) / 2.0, (y1 + y2) / 2.0, 0.0, x2 - x1, y2 - y1)


@dataclass(slots=True)
class Detection2D:
    header: Header = field(default_factory=Header)
    results: list[ObjectHypothesisWithPose] = field(default_factory=list)
    bbox: BoundingBox2D = field(default_factory=BoundingBox2D)
    id: str = ""


@dataclass(slots=True)
class Detection2DArray:
    """vision_msgs/Detection2DArray; the header is the image's header."""

    header: Header = field(default_factory=Header)
    detections: list[Detection2D] = field(default_factory=list)


@dataclass(slots=True)
class VisionClass:
    """vision_msgs/VisionClass: one class id and its name."""

    class_id: int = 0
    class_name: str = ""


@dataclass(slots=True)
class LabelInfo:
    """vision_msgs/LabelInfo: the detector's class names (published once, transient local)."""

    header: Header = field(default_factory=Header)
    class_map: list[VisionClass] = field(default_factory=list)
    threshold: float = 0.0  # the lowest score the detector publishes


# ---------------------------------------------------------------- agrinav_msgs


@dataclass(slots=True)
class RowLine:
    """One crop row as a line in base_link: points p with n . p = distance, n = (-sin a, cos a).

    ``distance`` is the signed perpendicular distance from base_link to the row (m, + to the left);
    ``angle`` the row direction relative to the vehicle heading (rad, + counter-clockwise).
    ``detected``: a RANSAC line was fitted on this scan; ``tracked``: the row EKF holds a valid
    estimate (measured or predicted within its occlusion limit).
    """

    distance: float = 0.0
    angle: float = 0.0
    covariance: np.ndarray = _zeros(4)  # 2x2 over (distance, angle)
    detected: bool = False
    tracked: bool = False
    inliers: int = 0
    time_since_measurement: float = math.inf


@dataclass(slots=True)
class CropRowState:
    """agrinav_msgs/CropRowState: the row corridor seen from base_link."""

    header: Header = field(default_factory=Header)
    left: RowLine = field(default_factory=RowLine)
    right: RowLine = field(default_factory=RowLine)
    centerline_offset: float = 0.0  # signed distance base_link -> centerline (m, + centre is left)
    centerline_angle: float = 0.0  # centerline direction relative to heading (rad)
    row_width: float = 0.0  # distance between the two row lines (m)
    confidence: float = 0.0  # [0, 1], see docs/NAVIGATION.md
    lost: bool = True  # no usable corridor: the tractor must stop


@dataclass(slots=True)
class RowCenterline:
    """agrinav_msgs/RowCenterline: what the controller tracks."""

    header: Header = field(default_factory=Header)
    lateral_offset: float = 0.0  # vehicle position relative to the centerline (m, + vehicle left of it)
    heading_error: float = 0.0  # vehicle heading minus centerline direction (rad)
    row_width: float = 0.0
    confidence: float = 0.0
    valid: bool = False


@dataclass(slots=True)
class GnssStatus:
    """agrinav_msgs/GnssStatus."""

    AVAILABLE: ClassVar[int] = 0
    DEGRADED: ClassVar[int] = 1
    OUTAGE: ClassVar[int] = 2
    NAMES: ClassVar[tuple[str, ...]] = ("AVAILABLE", "DEGRADED", "OUTAGE")

    header: Header = field(default_factory=Header)
    status: int = 2
    time_since_last_fix: float = math.inf
    dead_reckoning: bool = False
    q_inflation: float = 1.0  # factor applied to Q_base (1 + 0.5 t_DR during dead reckoning)
    fixes_accepted: int = 0
    fixes_rejected: int = 0


@dataclass(slots=True)
class NavigationStatus:
    """agrinav_msgs/NavigationStatus: the row follower's state, and why."""

    WAITING: ClassVar[int] = 0
    FOLLOWING: ClassVar[int] = 1
    STOPPED: ClassVar[int] = 2
    NAMES: ClassVar[tuple[str, ...]] = ("WAITING", "FOLLOWING", "STOPPED")

    header: Header = field(default_factory=Header)
    state: int = 0
    reason: str = ""
    since: float = 0.0  # stamp at which this state and reason began (s)
    stop_episodes: int = 0


@dataclass(slots=True)
class SprayCommand:
    """agrinav_msgs/SprayCommand: one decision per nozzle, with the reason for each."""

    header: Header = field(default_factory=Header)
    nozzle_open: list[bool] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
