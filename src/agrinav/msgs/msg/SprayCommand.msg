# agrinav_msgs/SprayCommand: one decision per nozzle, with the reason for each
# (published on /spray/command).

std_msgs/Header header
bool[] nozzle_open
string[] reasons
