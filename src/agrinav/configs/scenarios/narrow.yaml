# Narrow rows: 0.30 m spacing (direct-seeded rice), smaller hills.
name: narrow
description: "Row spacing 0.30 m, GNSS outage 15-35 s"
duration_s: 60.0
seed: 0
vehicle: {speed_mps: 0.3}
field: {row_spacing_m: 0.30, plant_radius_m: 0.025, plant_radius_jitter_m: 0.008, position_jitter_m: 0.01}
gnss: {outages: [[15.0, 35.0]], multipath_jumps: []}
