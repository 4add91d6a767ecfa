# agrinav_msgs/RowCenterline: what the controller tracks (published on /row_centerline).

std_msgs/Header header
# vehicle position relative to the centerline (m, + vehicle left of it)
float64 lateral_offset
# vehicle heading minus centerline direction (rad)
float64 heading_error
# distance between the two row lines (m)
float64 row_width
# corridor confidence in [0, 1]
float64 confidence
bool valid
