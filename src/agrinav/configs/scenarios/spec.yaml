# The spec's experiment ("LiDAR-IMU EKF Row Following", Experimental Setup): 60 s at 0.3 m/s between
# rows 0.76 m apart, IMU sigma 0.01 rad, odometry sigma 0.02 m/s, GNSS 0.5 m CEP, and a GNSS outage
# from t = 15 s to t = 35 s. Every other parameter is the module default (docs/CONFIG.md).
name: spec
description: "Spec scenario: 60 s at 0.3 m/s, 0.76 m rows, GNSS outage 15-35 s"
duration_s: 60.0
seed: 0
vehicle:
  speed_mps: 0.3
  wheel_slip: 0.0
field:
  row_spacing_m: 0.76
  row_curvature_radius_m: 0.0
  gap_length_m: 0.0
gnss:
  outages: [[15.0, 35.0]]
  multipath_jumps: []
