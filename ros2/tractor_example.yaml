# A tractor's parameters for a live ROS 2 graph (docs/DDS.md, "On the tractor"):
#
#   CYCLONEDDS_URI=file://$PWD/tractor_dds.xml .venv/bin/agrinav dds run stack \
#       --scenario ros2/tractor_example.yaml --remap /imu:=/imu/data --remap /odom:=/diff_drive_controller/odom
#
# A live graph has no TF tree and reads no camera_info: the mounting and calibration that a driver's
# frame ids and calibration messages would carry are set here, once. Copy this file and replace every
# value below by your machine's (the values given are the simulator's, so that the file loads as it
# is: they are NOT a tractor's). Every other key keeps its default (docs/CONFIG.md); print the
# result with `agrinav config --scenario my_tractor.yaml`.
name: my_tractor
description: "live graph on a tractor: replace every value with the machine's"

# map origin of the localization node: auto = the first valid fix here (no simulator in the process);
# a fixed "LAT,LON" (deg, WGS84) gives one field the same map frame on every run
map_datum: auto

vehicle:
  speed_mps: 0.3  # cruise speed in lane following (m/s); the controller follows it

rows:
  expected_row_spacing_m: 0.76  # the field's row spacing (m): the LiDAR row detector expects it

lidar:
  mount_x_m: 0.0  # scan origin ahead of base_link (m); the scan plane horizontal, no lateral offset

camera:  # the camera the detector's images come from (pinhole, square pixels, no distortion)
  width: 256  # px: images of another size are refused (no detections, no spray)
  height: 256  # px
  hfov_deg: 60.0  # horizontal field of view (deg)
  x_m: 1.2  # ahead of base_link (m)
  y_m: 0.0  # left of base_link (m)
  z_m: 1.0  # height above the ground (m)
  pitch_deg: 90.0  # below the horizon (deg; 90 = straight down)

spray:
  boom:
    nozzle_count: 10
    nozzle_spacing_m: 0.10  # m between nozzles = each nozzle's swath width
    x_m: 0.0  # nozzle line ahead of base_link (m)
    valve_delay_s: 0.05  # command to liquid on the ground (s): measure it
  max_clock_skew_s: 1.0e-6  # raise to the clock skew when the sensor stamps come from another computer (s)

localization:
  imu_yaw_mode: absolute  # absolute: an AHRS with true heading; rate: a drifting one (first yaw must be true)

detection:
  model: bundled  # or your own trained .pt / exported .onnx (docs/DETECTION.md)
