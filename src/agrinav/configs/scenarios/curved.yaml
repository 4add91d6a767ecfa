# Curved rows: the spec scenario on rows bent to a 30 m radius.
name: curved
description: "Curved rows (radius 30 m), GNSS outage 15-35 s"
duration_s: 60.0
seed: 0
vehicle: {speed_mps: 0.3}
field: {row_spacing_m: 0.76, row_curvature_radius_m: 30.0}
gnss: {outages: [[15.0, 35.0]], multipath_jumps: []}
