# Paddy mud: a steady 20 % wheel slip over the whole run (odometry reports wheel speed).
name: slip
description: "Steady 20 % wheel slip, GNSS outage 15-35 s"
duration_s: 60.0
seed: 0
vehicle: {speed_mps: 0.3, wheel_slip: 0.2, slip_start_s: 0.0}
field: {row_spacing_m: 0.76}
gnss: {outages: [[15.0, 35.0]], multipath_jumps: []}
