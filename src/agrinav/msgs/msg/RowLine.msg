# agrinav_msgs/RowLine: one crop row as a line in base_link, points p with n . p = distance,
# n = (-sin(angle), cos(angle)). Nested in CropRowState (left, right).

# signed perpendicular distance from base_link to the row (m, + to the left)
float64 distance
# row direction relative to the vehicle heading (rad, + counter-clockwise)
float64 angle
# row-major 2x2 covariance over (distance, angle) (m^2, m rad, rad^2)
float64[4] covariance
# a RANSAC line was fitted on this scan
bool detected
# the row EKF holds a valid estimate (measured or predicted within its occlusion limit)
bool tracked
# number of scan points supporting the fitted line
int32 inliers
# time since the row was last measured (s; inf = never)
float64 time_since_measurement
