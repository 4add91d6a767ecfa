"""Bag transport: replay recorded ROS 1 / ROS 2 bags through our nodes, and record runs as ROS 2 bags.

Built on the pure-Python `rosbags <https://gitlab.com/ternaris/rosbags>`_ library:

* **Converters** between rosbags-deserialized messages (ROS 1 ``.bag`` through ``AnyReader``, ROS 2
  CDR) and our dataclasses (:mod:`agrinav.msgs.types`): :func:`from_ros` and :func:`to_ros`.
  Stamps: ``header.stamp`` (sec, nanosec) <-> float seconds (:func:`stamp_to_s`, :func:`s_to_stamp`).
  ``vision_msgs`` (4.x, ROS 2 Humble/Jazzy layout) and our ``agrinav_msgs`` (``agrinav/msgs/msg/*.msg``)
  are registered from ``.msg`` text into a ROS 2 Jazzy type store (:func:`typestore`).
* :class:`BagPlayer` plays a bag into an :class:`~agrinav.runtime.executor.Executor` in recorded time.
  A message is delivered at its header stamp (at its receive time when the stamp is zero or it has no
  header), shifted by ``offset_s`` so that executor time ``t = bag_time - offset_s`` and
  ``offset_s = t0 - executor.now()`` at :meth:`BagPlayer.play` (``t0``: the earliest delivery time in
  the first ``lookahead_s`` of the bag unless given). The message's own stamps are shifted by the same
  offset (``shift_stamps``), so a node sees ``msg.header.stamp == self.now()`` on delivery.
  Messages are read lazily and merged in delivery order through a ``lookahead_s`` window of receive
  time (header stamps of real sensors lead their receive time by a few ms). Within one topic the bag
  order is kept: a stamp going backwards is delivered *as it is*, right after its predecessor
  (``stats["backwards"]``), so our nodes see, and reject, it. Unknown types are skipped and counted.
* Message filters: :meth:`BagPlayer.mask` drops a topic inside time intervals (a programmed GNSS outage
  on real data), :meth:`BagPlayer.transform` rewrites or drops the messages of a topic (e.g.
  :func:`imu_to_base` rotates an IMU from its mounting frame to base_link).
* :class:`BagRecorder` taps executor topics and writes a ROS 2 bag (mcap storage, rosbag2 format 9)
  of our messages converted back to ROS 2 types.

Example::

    ex = Executor()
    ex.add_node(LocalizationNode())
    player = BagPlayer("test1.bag", {"/imu/data": "/imu", "/husky_velocity_controller/odom": "/odom",
                                     "/fix": "/fix"})
    player.mask("/fix", [(100.0, 160.0)]).transform("/imu", imu_to_base(HUSKY_IMU_MOUNT))
    rec = BagRecorder(ex, "out/run_bag", ["/localization/pose", "/gnss/status"], time_offset_s=None)
    player.run(ex)
    rec.close()
"""

from __future__ import annotations

import functools
import heapq
import itertools
import logging
import math
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agrinav.config import ConfigError
from agrinav.msgs import types as T
from agrinav.msgs.topics import TOPICS
from agrinav.runtime.executor import Executor

log = logging.getLogger("agrinav.runtime.bag")

MSG_DIR = Path(__file__).resolve().parent.parent / "msgs" / "msg"  # agrinav_msgs .msg text
AGRINAV_MSGS = ("RowLine", "CropRowState", "RowCenterline", "GnssStatus", "NavigationStatus", "SprayCommand")

# vision_msgs 4.x (ROS 2 Humble / Jazzy), not in rosbags' type stores: (type name, .msg text)
VISION_MSGS: tuple[tuple[str, str], ...] = (
    ("vision_msgs/msg/Point2D", "float64 x\nfloat64 y\n"),
    ("vision_msgs/msg/Pose2D", "vision_msgs/Point2D position\nfloat64 theta\n"),
    ("vision_msgs/msg/BoundingBox2D", "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n"),
    ("vision_msgs/msg/ObjectHypothesis", "string class_id\nfloat64 score\n"),
    ("vision_msgs/msg/ObjectHypothesisWithPose",
     "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"),
    ("vision_msgs/msg/Detection2D",
     "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
     "vision_msgs/BoundingBox2D bbox\nstring id\n"),
    ("vision_msgs/msg/Detection2DArray", "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n"),
    ("vision_msgs/msg/VisionClass", "uint16 class_id\nstring class_name\n"),
    ("vision_msgs/msg/LabelInfo", "std_msgs/Header header\nvision_msgs/VisionClass[] class_map\nfloat32 threshold\n"),
)

# Our message class -> ROS 2 type name (what BagRecorder writes)
ROS_TYPE: dict[type, str] = {
    T.LaserScan: "sensor_msgs/msg/LaserScan",
    T.Imu: "sensor_msgs/msg/Imu",
    T.NavSatFix: "sensor_msgs/msg/NavSatFix",
    T.Image: "sensor_msgs/msg/Image",
    T.CameraInfo: "sensor_msgs/msg/CameraInfo",
    T.Odometry: "nav_msgs/msg/Odometry",
    T.Twist: "geometry_msgs/msg/Twist",
    T.PoseWithCovarianceStamped: "geometry_msgs/msg/PoseWithCovarianceStamped",
    T.Detection2DArray: "vision_msgs/msg/Detection2DArray",
    T.LabelInfo: "vision_msgs/msg/LabelInfo",
    T.CropRowState: "agrinav_msgs/msg/CropRowState",
    T.RowCenterline: "agrinav_msgs/msg/RowCenterline",
    T.GnssStatus: "agrinav_msgs/msg/GnssStatus",
    T.SprayCommand: "agrinav_msgs/msg/SprayCommand",
    T.NavigationStatus: "agrinav_msgs/msg/NavigationStatus",
    T.Empty: "std_msgs/msg/Empty",
}

# Clearpath Husky of robot_localization's test1.bag: base_link -> imu_link rotation
# R = Rz(-90 deg) Rx(+90 deg), quaternion (x, y, z, w) (see data README)
HUSKY_IMU_MOUNT = (0.5, -0.5, -0.5, 0.5)


class UnsupportedMessage(ValueError):
    """A message of a known type that cannot be converted (e.g. an image encoding we do not handle)."""


class BagError(ConfigError):
    """A bag that cannot be read (missing, damaged, truncated, not a bag): one line naming the bag and the
    cause (a :class:`~agrinav.config.ConfigError`, so the CLI reports it without a traceback, exit 2)."""

    def __init__(self, paths, message: str):
        names = [str(p) for p in _as_paths(paths)]
        super().__init__(", ".join(names), message)


def _cause(e: BaseException, paths=()) -> str:
    """An exception as one short line: ``Type: message`` (the bag's own folder left out of the message)."""
    text = " ".join(str(e).split())
    for p in _as_paths(paths):
        for name in dict.fromkeys((str(p), str(p.resolve()))):  # whole path names only, not inside words
            q = re.escape(name)
            text = re.sub(rf"(?<![\w./-]){q}/", "", text)
            text = re.sub(rf"(?<![\w./-]){q}(?![\w.-])", "it", text)
    if len(text) > 240:
        text = text[:237] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _unreadable(paths, e: BaseException) -> BagError:
    """The BagError for a failure of rosbags to open or read ``paths`` (what the reader raised, on one line)."""
    for p in _as_paths(paths):
        if not p.exists():
            return BagError(paths, "no such file or directory")
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            return BagError(paths, "a directory without metadata.yaml: not a ROS 2 bag directory")
    return BagError(paths, f"not a readable bag (damaged, truncated or not a bag): {_cause(e, paths)}")


# ====================================================================== type store


@functools.cache
def typestore():
    """ROS 2 Jazzy type store + vision_msgs 4.x + agrinav_msgs (from ``agrinav/msgs/msg/*.msg``)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, text in VISION_MSGS:
        types.update(get_types_from_msg(text, name))
    for name in AGRINAV_MSGS:
        types.update(get_types_from_msg((MSG_DIR / f"{name}.msg").read_text(), f"agrinav_msgs/msg/{name}"))
    ts.register(types)
    return ts


# ====================================================================== stamps and small helpers


def stamp_to_s(stamp) -> float:
    """builtin_interfaces/Time (sec, nanosec) -> float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def s_to_stamp(t: float) -> tuple[int, int]:
    """Float seconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (sec may be negative)."""
    ns = int(round(float(t) * 1e9))
    sec, nsec = divmod(ns, 1_000_000_000)
    return int(sec), int(nsec)


def _f64(a, n: int | None = None) -> np.ndarray:
    out = np.array(a, dtype=np.float64).reshape(-1)
    if n is not None and out.size != n:
        raise UnsupportedMessage(f"expected {n} values, got {out.size}")
    return out


def _field(msg, *names, default=None):
    """First present attribute of ``names`` (ROS 1 spells some fields in capitals, e.g. CameraInfo.K)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    return default


def _header(h) -> T.Header:
    return T.Header(stamp_to_s(h.stamp), str(h.frame_id))


def _vec(v) -> T.Vector3:
    return T.Vector3(float(v.x), float(v.y), float(v.z))


def _quat(q) -> T.Quaternion:
    return T.Quaternion(float(q.x), float(q.y), float(q.z), float(q.w))


def _pose(p) -> T.Pose:
    return T.Pose(T.Point(float(p.position.x), float(p.position.y), float(p.position.z)), _quat(p.orientation))


def _twist(t) -> T.Twist:
    return T.Twist(_vec(t.linear), _vec(t.angular))


# ====================================================================== ROS -> ours


def _scan_from(m) -> T.LaserScan:
    return T.LaserScan(_header(m.header), float(m.angle_min), float(m.angle_max), float(m.angle_increment),
                       float(m.time_increment), float(m.scan_time), float(m.range_min), float(m.range_max),
                       np.array(m.ranges, dtype=np.float64), np.array(m.intensities, dtype=np.float64))


def _imu_from(m) -> T.Imu:
    return T.Imu(_header(m.header), _quat(m.orientation), _f64(m.orientation_covariance, 9), _vec(m.angular_velocity),
                 _f64(m.angular_velocity_covariance, 9), _vec(m.linear_acceleration),
                 _f64(m.linear_acceleration_covariance, 9))


def _odom_from(m) -> T.Odometry:
    return T.Odometry(_header(m.header), str(m.child_frame_id),
                      T.PoseWithCovariance(_pose(m.pose.pose), _f64(m.pose.covariance, 36)),
                      T.TwistWithCovariance(_twist(m.twist.twist), _f64(m.twist.covariance, 36)))


def _fix_from(m) -> T.NavSatFix:
    return T.NavSatFix(_header(m.header), int(m.status.status), int(m.status.service), float(m.latitude),
                       float(m.longitude), float(m.altitude), _f64(m.position_covariance, 9),
                       int(m.position_covariance_type))


def _image_from(m) -> T.Image:
    h, w, enc, step = int(m.height), int(m.width), str(m.encoding).lower(), int(m.step)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if channels is None:
        raise UnsupportedMessage(f"image encoding {m.encoding!r} not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
    buf = np.asarray(m.data, dtype=np.uint8)
    if step < w * channels or buf.size < h * step:
        raise UnsupportedMessage(f"image data too short: {buf.size} B for {h} x step {step}")
    px = buf[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if channels == 1:
        rgb = np.repeat(px, 3, axis=2)
    elif enc.startswith("bgr"):
        rgb = px[:, :, 2::-1]
    else:
        rgb = px[:, :, :3]
    return T.Image(_header(m.header), h, w, "rgb8", np.ascontiguousarray(rgb))


def _caminfo_from(m) -> T.CameraInfo:
    return T.CameraInfo(_header(m.header), int(m.height), int(m.width), str(m.distortion_model),
                        _f64(_field(m, "d", "D")), _f64(_field(m, "k", "K"), 9))


def _pose_cov_from(m) -> T.PoseWithCovarianceStamped:
    return T.PoseWithCovarianceStamped(_header(m.header), T.PoseWithCovariance(_pose(m.pose.pose),
                                                                               _f64(m.pose.covariance, 36)))


def _hyp_from(r) -> T.ObjectHypothesisWithPose:
    h = _field(r, "hypothesis")
    if h is not None:  # vision_msgs >= 3 (ROS 2)
        return T.ObjectHypothesisWithPose(str(h.class_id), float(h.score))
    return T.ObjectHypothesisWithPose(str(_field(r, "id", "class_id")), float(r.score))  # ROS 1 / vision_msgs 2


def _bbox_from(b) -> T.BoundingBox2D:
    c = b.center
    pos = _field(c, "position")
    x, y = (pos.x, pos.y) if pos is not None else (c.x, c.y)  # ROS 1: geometry_msgs/Pose2D
    return T.BoundingBox2D(float(x), float(y), float(c.theta), float(b.size_x), float(b.size_y))


def _det_array_from(m) -> T.Detection2DArray:
    dets = [T.Detection2D(_header(d.header), [_hyp_from(r) for r in d.results], _bbox_from(d.bbox),
                          str(_field(d, "id", default=""))) for d in m.detections]
    return T.Detection2DArray(_header(m.header), dets)


def _rowline_from(m) -> T.RowLine:
    return T.RowLine(float(m.distance), float(m.angle), _f64(m.covariance, 4), bool(m.detected), bool(m.tracked),
                     int(m.inliers), float(m.time_since_measurement))


def _rows_from(m) -> T.CropRowState:
    return T.CropRowState(_header(m.header), _rowline_from(m.left), _rowline_from(m.right),
                          float(m.centerline_offset), float(m.centerline_angle), float(m.row_width),
                          float(m.confidence), bool(m.lost))


def _centerline_from(m) -> T.RowCenterline:
    return T.RowCenterline(_header(m.header), float(m.lateral_offset), float(m.heading_error), float(m.row_width),
                           float(m.confidence), bool(m.valid))


def _gnss_status_from(m) -> T.GnssStatus:
    return T.GnssStatus(_header(m.header), int(m.status), float(m.time_since_last_fix), bool(m.dead_reckoning),
                        float(m.q_inflation), int(m.fixes_accepted), int(m.fixes_rejected))


def _navigation_status_from(m) -> T.NavigationStatus:
    return T.NavigationStatus(_header(m.header), int(m.state), str(m.reason), float(m.since), int(m.stop_episodes))


def _spray_from(m) -> T.SprayCommand:
    return T.SprayCommand(_header(m.header), [bool(v) for v in m.nozzle_open], [str(s) for s in m.reasons])


FROM_ROS: dict[str, Callable[[Any], Any]] = {
    "sensor_msgs/msg/LaserScan": _scan_from,
    "sensor_msgs/msg/Imu": _imu_from,
    "sensor_msgs/msg/NavSatFix": _fix_from,
    "sensor_msgs/msg/Image": _image_from,
    "sensor_msgs/msg/CameraInfo": _caminfo_from,
    "nav_msgs/msg/Odometry": _odom_from,
    "geometry_msgs/msg/Twist": _twist,
    "geometry_msgs/msg/TwistStamped": lambda m: _twist(m.twist),  # the stamp schedules it, then is dropped
    "geometry_msgs/msg/PoseWithCovarianceStamped": _pose_cov_from,
    "vision_msgs/msg/Detection2DArray": _det_array_from,
    "vision_msgs/msg/LabelInfo": lambda m: T.LabelInfo(_header(m.header), [T.VisionClass(int(c.class_id), str(c.class_name))
                                                                          for c in m.class_map], float(m.threshold)),
    "agrinav_msgs/msg/CropRowState": _rows_from,
    "agrinav_msgs/msg/RowCenterline": _centerline_from,
    "agrinav_msgs/msg/GnssStatus": _gnss_status_from,
    "agrinav_msgs/msg/SprayCommand": _spray_from,
    "agrinav_msgs/msg/NavigationStatus": _navigation_status_from,
    "std_msgs/msg/Empty": lambda m: T.Empty(),
}


#: ROS type -> the class of ours its converter gives (what our topic of that class can carry)
CONVERTS_TO: dict[str, type] = {**{name: cls for cls, name in ROS_TYPE.items()},
                                "geometry_msgs/msg/TwistStamped": T.Twist}


def _normalize_type(msgtype: str) -> str:
    """'sensor_msgs/Imu' (ROS 1 spelling) -> 'sensor_msgs/msg/Imu'."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def from_ros(msg: Any, msgtype: str | None = None) -> Any:
    """Convert a rosbags-deserialized message to our dataclass; KeyError for an unknown type.

    ``msgtype`` defaults to the message's ``__msgtype__`` (ROS 1 and ROS 2 bags read through
    ``AnyReader`` both spell it ``pkg/msg/Name``).
    """
    name = _normalize_type(msgtype or msg.__msgtype__)
    return FROM_ROS[name](msg)


def header_stamp_of(ros_msg: Any) -> float:
    """The header stamp of a rosbags message in seconds (0.0 when it has no header)."""
    h = getattr(ros_msg, "header", None)
    return stamp_to_s(h.stamp) if h is not None else 0.0


# ====================================================================== ours -> ROS 2


class _Builder:
    """Builds rosbags ROS 2 message objects from our dataclasses."""

    def __init__(self, ts):
        self.ts = ts
        self.c = ts.types

    def time(self, t: float):
        sec, nsec = s_to_stamp(t)
        return self.c["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)

    def header(self, h: T.Header):
        return self.c["std_msgs/msg/Header"](stamp=self.time(h.stamp), frame_id=str(h.frame_id))

    def vec(self, v: T.Vector3):
        return self.c["geometry_msgs/msg/Vector3"](x=float(v.x), y=float(v.y), z=float(v.z))

    def quat(self, q: T.Quaternion):
        return self.c["geometry_msgs/msg/Quaternion"](x=float(q.x), y=float(q.y), z=float(q.z), w=float(q.w))

    def pose(self, p: T.Pose):
        pt = self.c["geometry_msgs/msg/Point"](x=float(p.position.x), y=float(p.position.y), z=float(p.position.z))
        return self.c["geometry_msgs/msg/Pose"](position=pt, orientation=self.quat(p.orientation))

    def pose_cov(self, p: T.PoseWithCovariance):
        return self.c["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(p.pose), covariance=_f64(p.covariance, 36))

    def twist(self, t: T.Twist):
        return self.c["geometry_msgs/msg/Twist"](linear=self.vec(t.linear), angular=self.vec(t.angular))

    # -- message types
    def LaserScan(self, m: T.LaserScan):
        return self.c["sensor_msgs/msg/LaserScan"](
            header=self.header(m.header), angle_min=float(m.angle_min), angle_max=float(m.angle_max),
            angle_increment=float(m.angle_increment), time_increment=float(m.time_increment),
            scan_time=float(m.scan_time), range_min=float(m.range_min), range_max=float(m.range_max),
            ranges=np.asarray(m.ranges, dtype=np.float32).reshape(-1),
            intensities=np.asarray(m.intensities, dtype=np.float32).reshape(-1))

    def Imu(self, m: T.Imu):
        return self.c["sensor_msgs/msg/Imu"](
            header=self.header(m.header), orientation=self.quat(m.orientation),
            orientation_covariance=_f64(m.orientation_covariance, 9), angular_velocity=self.vec(m.angular_velocity),
            angular_velocity_covariance=_f64(m.angular_velocity_covariance, 9),
            linear_acceleration=self.vec(m.linear_acceleration),
            linear_acceleration_covariance=_f64(m.linear_acceleration_covariance, 9))

    def NavSatFix(self, m: T.NavSatFix):
        st = self.c["sensor_msgs/msg/NavSatStatus"](status=int(m.status), service=int(m.service))
        return self.c["sensor_msgs/msg/NavSatFix"](
            header=self.header(m.header), status=st, latitude=float(m.latitude), longitude=float(m.longitude),
            altitude=float(m.altitude), position_covariance=_f64(m.position_covariance, 9),
            position_covariance_type=int(m.position_covariance_type))

    def Image(self, m: T.Image):
        data = np.ascontiguousarray(np.asarray(m.data, dtype=np.uint8))
        if data.ndim != 3 or data.shape[2] != 3:
            raise UnsupportedMessage(f"Image.data must be HxWx3 uint8 (rgb8), got shape {data.shape}")
        h, w = data.shape[:2]
        return self.c["sensor_msgs/msg/Image"](header=self.header(m.header), height=h, width=w, encoding="rgb8",
                                               is_bigendian=0, step=3 * w, data=data.reshape(-1))

    def CameraInfo(self, m: T.CameraInfo):
        k = _f64(m.k, 9)
        p = np.zeros(12)
        p[[0, 1, 2, 4, 5, 6, 8, 9, 10]] = k  # P = [K | 0] for a monocular camera
        roi = self.c["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.c["sensor_msgs/msg/CameraInfo"](
            header=self.header(m.header), height=int(m.height), width=int(m.width),
            distortion_model=str(m.distortion_model), d=_f64(m.d), k=k, r=np.eye(3).reshape(-1), p=p,
            binning_x=0, binning_y=0, roi=roi)

    def Odometry(self, m: T.Odometry):
        tw = self.c["geometry_msgs/msg/TwistWithCovariance"](twist=self.twist(m.twist.twist),
                                                             covariance=_f64(m.twist.covariance, 36))
        return self.c["nav_msgs/msg/Odometry"](header=self.header(m.header), child_frame_id=str(m.child_frame_id),
                                               pose=self.pose_cov(m.pose), twist=tw)

    def Twist(self, m: T.Twist):
        return self.twist(m)

    def PoseWithCovarianceStamped(self, m: T.PoseWithCovarianceStamped):
        return self.c["geometry_msgs/msg/PoseWithCovarianceStamped"](header=self.header(m.header),
                                                                     pose=self.pose_cov(m.pose))

    def Detection2DArray(self, m: T.Detection2DArray):
        c = self.c
        zero_pose = T.PoseWithCovariance()
        dets = []
        for d in m.detections:
            results = [c["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=c["vision_msgs/msg/ObjectHypothesis"](class_id=str(r.class_id), score=float(r.score)),
                pose=self.pose_cov(zero_pose)) for r in d.results]
            b = d.bbox
            center = c["vision_msgs/msg/Pose2D"](position=c["vision_msgs/msg/Point2D"](x=float(b.center_x),
                                                                                       y=float(b.center_y)),
                                                 theta=float(b.theta))
            bbox = c["vision_msgs/msg/BoundingBox2D"](center=center, size_x=float(b.size_x), size_y=float(b.size_y))
            dets.append(c["vision_msgs/msg/Detection2D"](header=self.header(d.header), results=results, bbox=bbox,
                                                         id=str(d.id)))
        return c["vision_msgs/msg/Detection2DArray"](header=self.header(m.header), detections=dets)

    def LabelInfo(self, m: T.LabelInfo):
        c = self.c
        return c["vision_msgs/msg/LabelInfo"](
            header=self.header(m.header), threshold=float(m.threshold),
            class_map=[c["vision_msgs/msg/VisionClass"](class_id=int(v.class_id), class_name=str(v.class_name))
                       for v in m.class_map])

    def _rowline(self, r: T.RowLine):
        return self.c["agrinav_msgs/msg/RowLine"](
            distance=float(r.distance), angle=float(r.angle), covariance=_f64(r.covariance, 4),
            detected=bool(r.detected), tracked=bool(r.tracked), inliers=int(r.inliers),
            time_since_measurement=float(r.time_since_measurement))

    def CropRowState(self, m: T.CropRowState):
        return self.c["agrinav_msgs/msg/CropRowState"](
            header=self.header(m.header), left=self._rowline(m.left), right=self._rowline(m.right),
            centerline_offset=float(m.centerline_offset), centerline_angle=float(m.centerline_angle),
            row_width=float(m.row_width), confidence=float(m.confidence), lost=bool(m.lost))

    def RowCenterline(self, m: T.RowCenterline):
        return self.c["agrinav_msgs/msg/RowCenterline"](
            header=self.header(m.header), lateral_offset=float(m.lateral_offset),
            heading_error=float(m.heading_error), row_width=float(m.row_width), confidence=float(m.confidence),
            valid=bool(m.valid))

    def GnssStatus(self, m: T.GnssStatus):
        return self.c["agrinav_msgs/msg/GnssStatus"](
            header=self.header(m.header), status=int(m.status), time_since_last_fix=float(m.time_since_last_fix),
            dead_reckoning=bool(m.dead_reckoning), q_inflation=float(m.q_inflation),
            fixes_accepted=int(m.fixes_accepted), fixes_rejected=int(m.fixes_rejected))

    def NavigationStatus(self, m: T.NavigationStatus):
        return self.c["agrinav_msgs/msg/NavigationStatus"](header=self.header(m.header), state=int(m.state),
                                                           reason=str(m.reason), since=float(m.since),
                                                           stop_episodes=int(m.stop_episodes))

    def SprayCommand(self, m: T.SprayCommand):
        nozzles = np.array([bool(v) for v in m.nozzle_open], dtype=bool)  # bool[] must be a numpy array
        return self.c["agrinav_msgs/msg/SprayCommand"](header=self.header(m.header), nozzle_open=nozzles,
                                                       reasons=[str(s) for s in m.reasons])

    def Empty(self, m: T.Empty):
        return self.c["std_msgs/msg/Empty"](structure_needs_at_least_one_member=0)


def to_ros(msg: Any) -> tuple[Any, str]:
    """Convert our dataclass to a rosbags ROS 2 message object; returns (message, ROS 2 type name)."""
    name = ROS_TYPE.get(type(msg))
    if name is None:
        raise KeyError(f"no ROS 2 type for {type(msg).__name__}")
    return getattr(_Builder(typestore()), type(msg).__name__)(msg), name


# ====================================================================== frame transforms


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product a * b of quaternions given as (x, y, z, w)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def imu_to_base(q_base_imu: Sequence[float], frame_id: str = "base_link") -> Callable[[T.Imu], T.Imu]:
    """A transform hook rotating sensor_msgs/Imu from the IMU's mounting frame to base_link.

    ``q_base_imu`` = (x, y, z, w), the orientation of the IMU frame in base_link (the rotation of
    the static transform base_link -> imu_link, R = R(q_base_imu)). With q_wi the IMU's reported
    orientation (imu frame in its world frame)::

        q_wb = q_wi * conj(q_base_imu)          orientation of base_link in the same world frame
        w_b  = R w_i,   a_b = R a_i             angular velocity, linear acceleration
        C_b  = R C_i R^T                        each covariance (a -1 "not provided" one is kept)

    The lever arm (the IMU is not at base_link) is ignored: for a rigid body the angular velocity
    is the same everywhere, and the acceleration differs by centripetal terms that we do not use.
    """
    R = quat_to_matrix(q_base_imu)
    x, y, z, w = (float(v) for v in q_base_imu)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    q_ib = (-x / n, -y / n, -z / n, w / n)

    def rot_vec(v: T.Vector3) -> T.Vector3:
        r = R @ np.array([v.x, v.y, v.z])
        return T.Vector3(float(r[0]), float(r[1]), float(r[2]))

    def rot_cov(c) -> np.ndarray:
        c = _f64(c, 9)
        if c[0] == -1.0:
            return c
        return (R @ c.reshape(3, 3) @ R.T).reshape(-1)

    def apply(m: T.Imu) -> T.Imu:
        q = m.orientation
        qb = quat_multiply((q.x, q.y, q.z, q.w), q_ib)
        return T.Imu(T.Header(m.header.stamp, frame_id), T.Quaternion(*qb), rot_cov(m.orientation_covariance),
                     rot_vec(m.angular_velocity), rot_cov(m.angular_velocity_covariance),
                     rot_vec(m.linear_acceleration), rot_cov(m.linear_acceleration_covariance))

    return apply


def _shift_stamps(msg: Any, dt: float) -> None:
    """Subtract ``dt`` from every non-zero header stamp of ``msg`` (and of nested detections), in place."""
    h = getattr(msg, "header", None)
    if h is not None and h.stamp != 0.0:
        h.stamp -= dt
    for d in getattr(msg, "detections", ()):
        if d.header.stamp != 0.0:
            d.header.stamp -= dt


# ====================================================================== player


def bag_path(path) -> Path:
    """``path`` as a bag path: a ROS 2 bag's ``metadata.yaml`` stands for its directory."""
    p = Path(path)
    return p.parent if p.name == "metadata.yaml" and p.is_file() else p


def _as_paths(paths) -> list[Path]:
    if isinstance(paths, (str, Path)):
        return [bag_path(paths)]
    return [bag_path(p) for p in paths]


def check_mapping(topic_map: dict[str, str], bag_topics: dict[str, tuple[str, int]], option: str = "--topic-map",
                  destinations=None, sep: str = "=") -> None:
    """Refuse a bag -> our topic map that cannot play: ConfigError naming ``option`` and the culprit.

    * a destination that is not among ``destinations`` (default: every topic of ours);
    * two bag topics mapped onto one of ours;
    * a mapped bag topic whose type we do not convert, or whose converted message is not what our
      topic carries (e.g. nav_msgs/msg/Odometry onto /fix, a sensor_msgs/msg/NavSatFix topic).

    ``bag_topics``: :meth:`BagPlayer.topics`. Bag topics the bag does not hold are left to the caller.
    ``sep``: how the option writes a pair in messages (``--topic-map SRC=DST``; ``dds play --map SRC:=DST``).
    """
    allowed = TOPICS if destinations is None else destinations
    for src, dst in topic_map.items():
        if dst not in allowed:
            raise ConfigError(option, f"{src}{sep}{dst}: {dst} is not one of our topics ({', '.join(sorted(allowed))})")
    by_dst: dict[str, list[str]] = {}
    for src, dst in topic_map.items():
        by_dst.setdefault(dst, []).append(src)
    for dst, srcs in by_dst.items():
        if len(srcs) > 1:
            raise ConfigError(option, f"{' and '.join(srcs)} are both mapped onto {dst}: map one bag topic onto it")
    for src, dst in topic_map.items():
        if src not in bag_topics:
            continue
        have = _normalize_type(bag_topics[src][0])
        want = ROS_TYPE.get(TOPICS.get(dst), "?")
        got = CONVERTS_TO.get(have)
        if got is None:
            raise ConfigError(option, f"bag topic {src} is {have}, a type AgriNav does not convert; {dst} "
                                      f"carries {want}")
        if got is not TOPICS.get(dst):
            raise ConfigError(option, f"bag topic {src} is {have}, but {dst} carries {want}: map it onto a "
                                      f"topic of its type")


class BagPlayer:
    """Plays a ROS 1 (.bag) or ROS 2 (sqlite3 / mcap directory) bag into an Executor in recorded time.

    Args:
        paths: one ROS 2 bag directory, or one or more ROS 1 ``.bag`` files (merged).
        topic_map: bag topic -> our topic name; only mapped topics are played (the others are counted in
            ``stats["unmapped"]``). ``None`` plays every topic of a known type under its own name.
        start_s, end_s: play only messages received in [start_s, end_s) seconds after the bag's first
            message (receive time).
        t0: bag time (s) that maps to the executor's time at :meth:`play`; default the earliest delivery
            time among the messages of the first ``lookahead_s``.
        shift_stamps: shift the messages' header stamps by the same offset as the delivery times (so
            ``msg.header.stamp`` is executor time). Zero stamps stay zero.
        lookahead_s: receive-time window merged before delivery; a message whose delivery time is more
            than this before its receive time may be delivered late (``stats["late"]``).

    ``stats`` counts what happened: read, delivered, unknown_type {msgtype: n}, unmapped {topic: n},
    unsupported {topic: n}, masked {topic: n}, dropped {topic: n} (by a transform), backwards
    {topic: n} (a stamp older than the previous one on that topic: delivered as is), late,
    zero_stamp {topic: n} (scheduled at receive time).
    """

    def __init__(self, paths, topic_map: dict[str, str] | None = None, start_s: float | None = None,
                 end_s: float | None = None, *, t0: float | None = None, shift_stamps: bool = True,
                 lookahead_s: float = 1.0):
        self.paths = _as_paths(paths)
        self.topic_map = dict(topic_map) if topic_map is not None else None
        self.start_s, self.end_s = start_s, end_s
        self.t0 = t0
        self.shift_stamps = shift_stamps
        self.lookahead_s = float(lookahead_s)
        self.offset_s: float | None = None  # executor time = bag time - offset_s (set by play)
        self.bag_start_s: float | None = None  # first receive time of the bag (s)
        self.bag_end_s: float | None = None
        self._masks: dict[str, list[tuple[float, float]]] = {}
        self._transforms: dict[str, list[Callable[[Any], Any]]] = {}
        self._filters: list[Callable[[str, Any, float], bool]] = []
        self._reader = None
        self._it = None
        self._peek = None
        self._heap: list = []
        self._seq = itertools.count()
        self._last_delivery: dict[str, float] = {}
        self._last_stamp: dict[str, float] = {}
        self._ex: Executor | None = None
        self.done = False
        self.error: BagError | None = None  # a read failure that ended the playback (see _advance)
        self._expected: int | None = None  # messages the bag's index lists for the played connections
        self.stats: dict[str, Any] = {"read": 0, "delivered": 0, "late": 0, "unknown_type": {}, "unmapped": {},
                                      "unsupported": {}, "masked": {}, "dropped": {}, "backwards": {},
                                      "zero_stamp": {}}

    # -- filters (on OUR topic names; intervals in seconds relative to t0)
    def mask(self, topic: str, intervals: Iterable[tuple[float, float]]) -> "BagPlayer":
        """Drop messages of ``topic`` whose delivery time relative to t0 lies in any [start, end)."""
        for a, b in intervals:
            if not b > a:
                raise ValueError(f"mask interval must have end > start, got ({a}, {b})")
            self._masks.setdefault(topic, []).append((float(a), float(b)))
        return self

    def transform(self, topic: str, fn: Callable[[Any], Any]) -> "BagPlayer":
        """Apply ``fn(msg) -> msg | None`` to each message of ``topic`` before delivery (None drops it)."""
        self._transforms.setdefault(topic, []).append(fn)
        return self

    def add_filter(self, fn: Callable[[str, Any, float], bool]) -> "BagPlayer":
        """Keep a message only if ``fn(topic, msg, t_rel)`` is true (t_rel: delivery time relative to t0)."""
        self._filters.append(fn)
        return self

    # -- information
    def topics(self) -> dict[str, tuple[str, int]]:
        """Bag topics -> (message type, count), without playing."""
        from rosbags.highlevel import AnyReader

        try:
            with AnyReader(self.paths, default_typestore=typestore()) as r:
                return {name: (info.msgtype, info.msgcount) for name, info in r.topics.items()}
        except Exception as e:  # noqa: BLE001 - whatever rosbags raises on a damaged file: one line naming it
            raise _unreadable(self.paths, e) from None

    # -- playback
    def play(self, executor: Executor) -> None:
        """Open the bag and schedule its messages on ``executor`` (run the executor to deliver them)."""
        from rosbags.highlevel import AnyReader

        if self._reader is not None or self.done:
            raise RuntimeError("a BagPlayer plays once; create a new one to replay")
        self._ex = executor
        r = AnyReader(self.paths, default_typestore=typestore())
        try:
            r.open()
        except Exception as e:  # noqa: BLE001 - whatever rosbags raises on a damaged file: one line naming it
            self.done = True
            raise _unreadable(self.paths, e) from None
        self._reader = r
        self.bag_start_s, self.bag_end_s = r.start_time * 1e-9, r.end_time * 1e-9
        conns = []
        for c in r.connections:
            mt = _normalize_type(c.msgtype)
            if self.topic_map is not None and c.topic not in self.topic_map:
                _inc(self.stats["unmapped"], c.topic, c.msgcount)
            elif mt not in FROM_ROS:
                _inc(self.stats["unknown_type"], mt, c.msgcount)
                log.info("bag topic %s: type %s not supported, %d messages skipped", c.topic, mt, c.msgcount)
            else:
                conns.append(c)
        start_ns = r.start_time + int(round(self.start_s * 1e9)) if self.start_s is not None else None
        stop_ns = r.start_time + int(round(self.end_s * 1e9)) if self.end_s is not None else None
        self._it = r.messages(connections=conns, start=start_ns, stop=stop_ns) if conns else iter(())
        # what the bag's index lists: a damaged bag can end early without an error from the reader
        self._expected = sum(c.msgcount for c in conns) if start_ns is None and stop_ns is None else None
        self._advance()
        if self._peek is None:
            self._finish()
            if self.error is not None:
                raise self.error
            return
        first_recv = self._peek[1] * 1e-9
        pending = []
        while self._peek is not None and self._peek[1] * 1e-9 <= first_recv + self.lookahead_s:
            item = self._convert(self._peek)
            self._advance()
            if item is not None:
                pending.append(item)
        if self.error is not None:
            self._finish()
            raise self.error
        t0 = self.t0 if self.t0 is not None else min((p[0] for p in pending), default=first_recv)
        self.t0 = t0
        self.offset_s = t0 - executor.now()
        for item in pending:
            self._push(*item)
        self._schedule_next()

    def run(self, executor: Executor, until: float | None = None) -> dict:
        """:meth:`play` (if not yet) and run ``executor`` until the bag is exhausted (or executor time ``until``)."""
        if self._reader is None and not self.done:
            self.play(executor)
        if until is not None:
            executor.run_until(until)
        else:
            if self.bag_end_s is not None and self.offset_s is not None:
                executor.run_until(max(executor.now(), self.bag_end_s - self.offset_s))
            while not self.done:  # stamps after the last receive time
                executor.run_until(max(self._heap[0][0] if self._heap else executor.now(), executor.now()) + 0.1)
        if self.error is not None:
            raise self.error
        return self.stats

    def close(self) -> None:
        self._finish()

    def __enter__(self) -> "BagPlayer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals
    def _advance(self) -> None:
        """The next raw message, or None at the end. A read failure (a damaged or truncated bag) ends the
        playback there and is kept in ``error`` (raised by :meth:`play` / :meth:`run` once the messages
        read before it are delivered; a transport's caller checks ``error`` after spinning)."""
        try:
            self._peek = next(self._it)
        except StopIteration:
            self._peek = None
            if self.error is None and self._expected is not None and self.stats["read"] < self._expected:
                self.error = BagError(self.paths, f"damaged or truncated: only {self.stats['read']} of the "
                                                  f"{self._expected} messages its index lists could be read")
                log.info("%s", self.error)
            self._expected = None
        except Exception as e:  # noqa: BLE001 - whatever rosbags raises on a damaged file: one line naming it
            self._peek = None
            if self.error is None:
                self.error = _unreadable(self.paths, e)
                log.info("%s", self.error)

    def _convert(self, raw_item):
        """(connection, recv_ns, raw) -> (delivery bag time, topic, our message) or None."""
        conn, recv_ns, raw = raw_item
        self.stats["read"] += 1
        topic = self.topic_map[conn.topic] if self.topic_map is not None else conn.topic
        try:
            ros = self._reader.deserialize(raw, conn.msgtype)
            msg = from_ros(ros, conn.msgtype)
        except UnsupportedMessage as e:
            _inc(self.stats["unsupported"], topic)
            log.warning("%s message not converted: %s", conn.topic, e)
            return None
        except Exception as e:  # noqa: BLE001 - bytes that are not a message of the topic's type: a damaged bag
            if self.error is None:
                self.error = BagError(self.paths, f"a {conn.msgtype} message on {conn.topic} (receive time "
                                                  f"{recv_ns * 1e-9:.3f} s) cannot be decoded: {_cause(e)}")
                log.info("%s", self.error)
            self._peek = None
            self._it = iter(())
            return None
        stamp = header_stamp_of(ros)
        if stamp == 0.0:
            _inc(self.stats["zero_stamp"], topic)
            d = recv_ns * 1e-9
        else:
            d = stamp
            last = self._last_stamp.get(topic)
            if last is not None and stamp < last:
                _inc(self.stats["backwards"], topic)
                log.info("%s: stamp %.6f goes backwards (previous %.6f); delivered as it is", topic, stamp, last)
            self._last_stamp[topic] = stamp if last is None else max(last, stamp)
        return d, topic, msg

    def _push(self, d_bag: float, topic: str, msg: Any) -> None:
        ex = self._ex
        d = d_bag - self.offset_s  # executor time
        d = max(d, self._last_delivery.get(topic, -math.inf))  # keep the bag order within a topic
        if d < ex.now() - 1e-9:
            self.stats["late"] += 1
            d = ex.now()
        self._last_delivery[topic] = d
        if self.shift_stamps and self.offset_s != 0.0:
            _shift_stamps(msg, self.offset_s)
        heapq.heappush(self._heap, (d, next(self._seq), topic, msg))

    def _fill(self, until_bag_s: float) -> None:
        while self._peek is not None and self._peek[1] * 1e-9 <= until_bag_s:
            item = self._convert(self._peek)
            self._advance()
            if item is not None:
                self._push(*item)

    def _schedule_next(self) -> None:
        if not self._heap:
            self._fill(math.inf if self._peek is None else self._peek[1] * 1e-9 + self.lookahead_s)
        if not self._heap:
            self._finish()
            return
        self._ex.schedule(max(self._heap[0][0], self._ex.now()), self._step)

    def _step(self) -> None:
        d, _, topic, msg = heapq.heappop(self._heap)
        self._fill(d + self.offset_s + self.lookahead_s)
        try:
            msg = self._keep(topic, msg, d - (self.t0 - self.offset_s))
            if msg is not None:
                self._ex.publish(topic, msg)
                self.stats["delivered"] += 1
        finally:  # a failing delivery must not stop the playback (a transport may log and go on)
            self._schedule_next()

    def _keep(self, topic: str, msg: Any, t_rel: float) -> Any:
        """The message to deliver after masks, transforms and filters, or None."""
        for a, b in self._masks.get(topic, ()):
            if a <= t_rel < b:
                _inc(self.stats["masked"], topic)
                return None
        for fn in self._transforms.get(topic, ()):
            msg = fn(msg)
            if msg is None:
                _inc(self.stats["dropped"], topic)
                return None
        for fn in self._filters:
            if not fn(topic, msg, t_rel):
                _inc(self.stats["dropped"], topic)
                return None
        return msg

    def _finish(self) -> None:
        self.done = True
        self._heap.clear()
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # already closed
                pass
            self._reader = None
            self._it = None


def _inc(d: dict, key, n: int = 1) -> None:
    d[key] = d.get(key, 0) + n


# ====================================================================== recorder


class BagRecorder:
    """Taps executor topics and writes a ROS 2 bag of our messages converted to ROS 2 types.

    Args:
        executor: the executor whose topics are recorded (``executor.tap``).
        path: bag directory to create (must not exist).
        topics: our topic names to record; the ROS 2 type of each comes from its first message.
        storage: "mcap" (default) or "sqlite3".
        topic_map: our topic -> topic name in the bag (default: the same name).
        time_offset_s: added to every stamp and receive time written, e.g. ``player.offset_s`` to restore
            the absolute times of a replayed bag (create the recorder after ``player.play(ex)``, then
            ``player.run(ex)``); None or 0: executor time as is.

    The receive (log) time of each message is the executor time at publication; header stamps are
    written as they are. A message whose receive time would be negative is written at 0.
    """

    def __init__(self, executor: Executor, path, topics: Iterable[str], storage: str = "mcap",
                 topic_map: dict[str, str] | None = None, time_offset_s: float | None = None):
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
        if plugin is None:
            raise ValueError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
        self.path = Path(path)
        self.ex = executor
        self.topic_map = dict(topic_map or {})
        self.time_offset_s = float(time_offset_s or 0.0)
        self.ts = typestore()
        self._b = _Builder(self.ts)
        self.writer = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        self.writer.open()
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        for topic in topics:
            executor.tap(topic, functools.partial(self._on_msg, topic))

    def _on_msg(self, topic: str, msg: Any) -> None:
        if self.closed:
            return
        name = ROS_TYPE.get(type(msg))
        if name is None:
            log.warning("topic %s: %s has no ROS 2 type; not recorded", topic, type(msg).__name__)
            return
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self.writer.add_connection(self.topic_map.get(topic, topic), name,
                                                                   typestore=self.ts)
        if self.time_offset_s:
            msg = _copy_shifted(msg, -self.time_offset_s)
        ros = getattr(self._b, type(msg).__name__)(msg)
        t_ns = max(0, int(round((self.ex.now() + self.time_offset_s) * 1e9)))
        self.writer.write(conn, t_ns, self.ts.serialize_cdr(ros, name))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.writer.close()

    def __enter__(self) -> "BagRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _copy_shifted(msg: Any, dt: float) -> Any:
    """A copy of ``msg`` whose non-zero header stamps are shifted by -dt (only the headers are copied)."""
    import copy

    out = copy.copy(msg)
    h = getattr(msg, "header", None)
    if h is not None:
        out.header = T.Header(h.stamp - dt if h.stamp != 0.0 else 0.0, h.frame_id)
    if hasattr(msg, "detections"):
        out.detections = [copy.copy(d) for d in msg.detections]
        for d in out.detections:
            d.header = T.Header(d.header.stamp - dt if d.header.stamp != 0.0 else 0.0, d.header.frame_id)
    return out


def default_topic_types() -> dict[str, str]:
    """Our topics -> the ROS 2 type each is recorded as."""
    return {topic: ROS_TYPE[tp] for topic, tp in TOPICS.items() if tp in ROS_TYPE}
