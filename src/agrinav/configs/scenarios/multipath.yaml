# Two 5 m multipath jumps while GNSS is available, and two right after re-acquisition at 35 s.
name: multipath
description: "5 m multipath jumps at 8 s and 12 s, outage 15-35 s, jumps again at 36 s and 37 s"
duration_s: 60.0
seed: 0
vehicle: {speed_mps: 0.3}
field: {row_spacing_m: 0.76}
gnss:
  outages: [[15.0, 35.0]]
  multipath_jumps: [[8.0, 5.0, 0.0], [12.0, 0.0, -5.0], [36.0, 0.0, 5.0], [37.0, -5.0, 0.0]]
