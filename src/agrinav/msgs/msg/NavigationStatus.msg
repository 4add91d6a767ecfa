# agrinav_msgs/NavigationStatus: the row follower's state (published on /navigation/status when the
# state or its reason changes, and once a second; transient local, so a late subscriber gets the
# latest at once).

uint8 WAITING=0
uint8 FOLLOWING=1
uint8 STOPPED=2

std_msgs/Header header
# WAITING (has not followed the rows yet: waiting for rows and localization, the missing input in the
# reason's details), FOLLOWING (moving along the rows), or STOPPED (zero /cmd_vel: rows lost, low row
# confidence, localization invalid, ...)
uint8 state
# what the controller does and why: "following", or the stop with its current details, e.g.
# "stop: rows lost (no usable row state for 0.62 s > 0.5 s; confidence 0.20, usable from 0.3)"
string reason
# stamp at which this state began (s): a stop whose cause changes (low row confidence, then rows
# lost) keeps the stamp at which the tractor stopped
float64 since
# times the row follower went from FOLLOWING to STOPPED
uint32 stop_episodes
