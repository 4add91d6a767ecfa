# A 1 m gap in all rows: the row EKF predicts through it; the tractor stops if it is too long.
name: gap
description: "1 m gap in the rows at 6 m, GNSS outage 15-35 s"
duration_s: 60.0
seed: 0
vehicle: {speed_mps: 0.3}
field: {row_spacing_m: 0.76, gap_length_m: 1.0, gap_start_m: 6.0}
gnss: {outages: [[15.0, 35.0]], multipath_jumps: []}
