"""ROS 2-shaped messages as plain Python dataclasses.

Field names and nesting follow the ROS 2 message definitions (``sensor_msgs``, ``nav_msgs``,
``geometry_msgs``, ``vision_msgs``) so that a transport (bag replay, Cyclone DDS) can convert them
one to one. Our own message types (``CropRowState``, ``RowCenterline``, ``GnssStatus``,
``NavigationStatus``, ``SprayCommand``) are defined as ``.msg`` text (package ``agrinav_msgs``) in ``agrinav/msgs/msg/*.msg`` as well.

Conventions (REP-103 / REP-105): x forward, y left, z up; metres, radians, seconds.
``Header.stamp`` is the time of measurement in seconds (float), not the time of processing.
Arrays are numpy arrays; covariances are row-major flattened like in ROS.
"""

from agrinav.msgs.types import (  # noqa: F401
    BoundingBox2D,
    CameraInfo,
    CropRowState,
    Detection2D,
    Detection2DArray,
    Empty,
    GnssStatus,
    Header,
    Image,
    Imu,
    LabelInfo,
    NavSatFix,
    NavigationStatus,
    ObjectHypothesisWithPose,
    Odometry,
    Point,
    Pose,
    PoseWithCovariance,
    PoseWithCovarianceStamped,
    Quaternion,
    RowCenterline,
    RowLine,
    SprayCommand,
    Twist,
    TwistWithCovariance,
    Vector3,
    VisionClass,
    LaserScan,
    quaternion_from_yaw,
    yaw_from_quaternion,
)
from agrinav.msgs.topics import TOPICS  # noqa: F401
