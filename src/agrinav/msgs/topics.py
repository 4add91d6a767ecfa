"""Topic names and their message types: the one place they are spelled."""

from agrinav.msgs import types as t

TOPICS: dict[str, type] = {
    "/scan": t.LaserScan,
    "/imu": t.Imu,
    "/odom": t.Odometry,
    "/odom/lidar": t.Odometry,
    "/fix": t.NavSatFix,
    "/camera/image": t.Image,
    "/camera/camera_info": t.CameraInfo,
    "/crop_row_state": t.CropRowState,
    "/row_centerline": t.RowCenterline,
    "/localization/pose": t.PoseWithCovarianceStamped,
    "/odometry/local": t.Odometry,
    "/gnss/status": t.GnssStatus,
    "/cmd_vel": t.Twist,
    "/weeddet/detections": t.Detection2DArray,
    "/weeddet/label_info": t.LabelInfo,
    "/spray/command": t.SprayCommand,
    "/ground_truth/pose": t.PoseWithCovarianceStamped,
    "/rows/reset": t.Empty,
    "/navigation/status": t.NavigationStatus,
}

SCAN = "/scan"
IMU = "/imu"
ODOM = "/odom"
LIDAR_ODOM = "/odom/lidar"  # forward ground speed measured by LiDAR odometry (twist.linear.x, covariance[0])
FIX = "/fix"
CROP_ROW_STATE = "/crop_row_state"
ROW_CENTERLINE = "/row_centerline"
LOCALIZATION_POSE = "/localization/pose"
LOCAL_ODOM = "/odometry/local"  # continuous pose in "odom" (REP-105): the EKF's ground twist integrated
GNSS_STATUS = "/gnss/status"
CMD_VEL = "/cmd_vel"
CAMERA_IMAGE = "/camera/image"
CAMERA_INFO = "/camera/camera_info"
DETECTIONS = "/weeddet/detections"
LABEL_INFO = "/weeddet/label_info"  # class id -> name, once (vision_msgs convention; DDS: transient local)
SPRAY_COMMAND = "/spray/command"
GROUND_TRUTH = "/ground_truth/pose"
NAVIGATION_STATUS = "/navigation/status"  # the row follower: WAITING / FOLLOWING / STOPPED and why
ROWS_RESET = "/rows/reset"  # operator: forget the tracked corridor and start again from the next scans (std_msgs/Empty)
