# A 60 s GNSS outage inside a 90 s run.
name: long_outage
description: "GNSS outage of 60 s (15-75 s)"
duration_s: 90.0
seed: 0
vehicle: {speed_mps: 0.3}
field: {row_spacing_m: 0.76, row_length_m: 40.0}
gnss: {outages: [[15.0, 75.0]], multipath_jumps: []}
