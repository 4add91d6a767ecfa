# agrinav_msgs/GnssStatus: GNSS health and dead-reckoning state (published on /gnss/status).

uint8 AVAILABLE=0
uint8 DEGRADED=1
uint8 OUTAGE=2

std_msgs/Header header
# AVAILABLE, DEGRADED or OUTAGE
uint8 status
# time since the last accepted fix (s; inf = none yet)
float64 time_since_last_fix
# the EKF runs on IMU + odometry alone
bool dead_reckoning
# factor applied to Q_base (1 + 0.5 t_DR during dead reckoning)
float64 q_inflation
uint32 fixes_accepted
uint32 fixes_rejected
