# agrinav_msgs/CropRowState: the row corridor seen from base_link (published on /crop_row_state).

std_msgs/Header header
RowLine left
RowLine right
# signed distance base_link -> centerline (m, + centre is to the left)
float64 centerline_offset
# centerline direction relative to the vehicle heading (rad)
float64 centerline_angle
# distance between the two row lines (m)
float64 row_width
# corridor confidence in [0, 1] (see docs/NAVIGATION.md)
float64 confidence
# no usable corridor: the tractor must stop
bool lost
