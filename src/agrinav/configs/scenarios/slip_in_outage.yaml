# Slip that starts only inside the outage (at 20 s): GNSS cannot teach the filter about it.
name: slip_in_outage
description: "20 % wheel slip from t = 20 s, inside the 15-35 s outage"
duration_s: 60.0
seed: 0
vehicle: {speed_mps: 0.3, wheel_slip: 0.2, slip_start_s: 20.0}
field: {row_spacing_m: 0.76}
gnss: {outages: [[15.0, 35.0]], multipath_jumps: []}
