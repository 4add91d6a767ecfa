"""Kinematic unicycle with acceleration limits and longitudinal wheel slip.

State: pose (x, y, psi) in ``map``, wheel speed v and wheel yaw rate w (what the wheels are driven at).
A command (v_c, w_c) is clipped to the speed limits; v and w then move towards it at the constant
acceleration limits a_max and alpha_max (a trapezoidal profile), so between breakpoints

    v(tau) = v0 + a tau,        w(tau) = w0 + alpha tau,      a in {-a_max, 0, +a_max}, ...

Slip s (fraction, from ``slip_start_s`` on) makes both tracks roll (1 - s) as far as they turn, so
the *ground* speed and yaw rate are

    u(tau) = (1 - s) v(tau),    r(tau) = (1 - s) w(tau)

and the pose follows

    psi(tau) = psi0 + (1 - s) (w0 tau + alpha tau^2 / 2)                    (exact)
    x(tau)   = x0 + integral_0^tau u cos(psi) dtau'                          (Gauss-Legendre, 6 nodes)
    y(tau)   = y0 + integral_0^tau u sin(psi) dtau'

The integration splits time at every breakpoint (a target speed reached, slip onset, command
timeout) and at most every ``_MAX_STEP_S``, so ``advance(t)`` to any later time is accurate to well
below a micrometre, independent of how often it is called.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check

log = logging.getLogger("agrinav.sim.vehicle")

_MAX_STEP_S = 0.5
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)
_GL_X = [(float(x) + 1.0) / 2.0 for x in _GL_X]  # nodes on [0, 1]
_GL_W = [float(w) / 2.0 for w in _GL_W]


@dataclass
class VehicleParams:
    """Tractor kinematics and its starting state."""

    speed_mps: float = 0.3  # initial wheel speed and command until the first /cmd_vel (m/s)
    max_speed_mps: float = 1.0  # commands are clipped to +/- this (m/s)
    max_accel_mps2: float = 0.5  # |dv/dt| limit of the wheel speed (m/s^2)
    max_yaw_rate_rps: float = 0.5  # commands are clipped to +/- this (rad/s)
    max_yaw_accel_rps2: float = 1.0  # |dw/dt| limit of the wheel yaw rate (rad/s^2)
    wheel_slip: float = 0.0  # longitudinal slip s in [0, 1): ground speed = (1 - s) * wheel speed
    slip_start_s: float = 0.0  # simulated time from which the slip applies (s)
    cmd_timeout_s: float = 0.0  # stop (decelerate to 0) if no command for this long (s); 0 = hold last
    initial_x_m: float = 0.0  # initial pose in map (m, east); the corridor starts at (0, 0) heading +x
    initial_y_m: float = 0.0  # (m, north)
    initial_yaw_rad: float = 0.0  # (rad, ENU, 0 = east)
    initial_lateral_offset_m: float = 0.0  # added to the initial pose, to its left (m)
    initial_heading_error_rad: float = 0.0  # added to the initial yaw (rad, + counter-clockwise)

    def validate(self) -> None:
        check(self.max_speed_mps > 0, "max_speed_mps", "must be > 0")
        check(abs(self.speed_mps) <= self.max_speed_mps, "speed_mps", "must be within +/- max_speed_mps")
        check(self.max_accel_mps2 > 0, "max_accel_mps2", "must be > 0")
        check(self.max_yaw_rate_rps > 0, "max_yaw_rate_rps", "must be > 0")
        check(self.max_yaw_accel_rps2 > 0, "max_yaw_accel_rps2", "must be > 0")
        check(0.0 <= self.wheel_slip < 1.0, "wheel_slip", "must be in [0, 1)")
        check(self.slip_start_s >= 0, "slip_start_s", "must be >= 0")
        check(self.cmd_timeout_s >= 0, "cmd_timeout_s", "must be >= 0 (0 = no timeout)")
        for k in ("initial_x_m", "initial_y_m", "initial_yaw_rad", "initial_lateral_offset_m", "initial_heading_error_rad"):
            check(math.isfinite(getattr(self, k)), k, "must be finite")


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _ramp(v: float, target: float, a_max: float) -> tuple[float, float]:
    """(acceleration, time to reach target) of a value moving towards ``target`` at |a| = a_max."""
    dv = target - v
    if dv == 0.0:
        return 0.0, math.inf
    return math.copysign(a_max, dv), abs(dv) / a_max


class Vehicle:
    """The true tractor. ``advance(t)`` integrates to time t; ``set_cmd`` changes the command at ``self.t``."""

    def __init__(self, params: VehicleParams | None = None, t0: float = 0.0):
        self.params = p = params or VehicleParams()
        p.validate()
        yaw0 = p.initial_yaw_rad
        self.t = float(t0)
        self.x = p.initial_x_m - math.sin(yaw0) * p.initial_lateral_offset_m
        self.y = p.initial_y_m + math.cos(yaw0) * p.initial_lateral_offset_m
        self._yaw = yaw0 + p.initial_heading_error_rad  # unwrapped
        self.v = float(p.speed_mps)  # wheel speed
        self.w = 0.0  # wheel yaw rate
        self.v_cmd = float(p.speed_mps)
        self.w_cmd = 0.0
        self.last_cmd_t = self.t

    # -- state
    @property
    def yaw(self) -> float:
        """True heading (rad, ENU, wrapped to (-pi, pi])."""
        return _wrap(self._yaw)

    def slip_at(self, t: float) -> float:
        p = self.params
        return p.wheel_slip if t >= p.slip_start_s else 0.0

    @property
    def wheel_speed(self) -> float:
        """Speed the wheels are driven at (m/s): what wheel odometry measures."""
        return self.v

    @property
    def wheel_yaw_rate(self) -> float:
        """Yaw rate implied by the wheel speeds (rad/s): what wheel odometry measures."""
        return self.w

    @property
    def ground_speed(self) -> float:
        """True speed over ground along the heading (m/s) = (1 - s) * wheel speed."""
        return (1.0 - self.slip_at(self.t)) * self.v

    @property
    def yaw_rate(self) -> float:
        """True yaw rate (rad/s) = (1 - s) * wheel yaw rate: what a gyro measures."""
        return (1.0 - self.slip_at(self.t)) * self.w

    @property
    def ground_velocity(self) -> tuple[float, float]:
        """True velocity over ground in map (m/s, east, north)."""
        u = self.ground_speed
        return u * math.cos(self._yaw), u * math.sin(self._yaw)

    def _targets(self, t: float) -> tuple[float, float]:
        to = self.params.cmd_timeout_s
        if to > 0 and t >= self.last_cmd_t + to:
            return 0.0, 0.0
        return self.v_cmd, self.w_cmd

    def ground_accel(self) -> float:
        """True longitudinal acceleration over ground just after ``self.t`` (m/s^2)."""
        vt, _ = self._targets(self.t)
        a, _ = _ramp(self.v, vt, self.params.max_accel_mps2)
        return (1.0 - self.slip_at(self.t)) * a

    # -- commands and time
    def set_cmd(self, v: float, w: float) -> None:
        """Command wheel speed ``v`` (m/s) and yaw rate ``w`` (rad/s) from now on (clipped to the limits).

        A non-finite command is refused and treated as a stop command (logged).
        """
        p = self.params
        if not (math.isfinite(v) and math.isfinite(w)):
            log.warning("non-finite cmd_vel (v=%r, w=%r) at t=%.3f: stopping", v, w, self.t)
            v, w = 0.0, 0.0
        self.v_cmd = min(max(float(v), -p.max_speed_mps), p.max_speed_mps)
        self.w_cmd = min(max(float(w), -p.max_yaw_rate_rps), p.max_yaw_rate_rps)
        self.last_cmd_t = self.t

    def advance(self, t: float) -> None:
        """Integrate the motion from ``self.t`` to ``t`` (>= self.t)."""
        if t < self.t - 1e-9:
            raise ValueError(f"cannot advance the vehicle backwards: {t} < {self.t}")
        p = self.params
        while self.t < t:
            t0 = self.t
            vt, wt = self._targets(t0)
            av, tv = _ramp(self.v, vt, p.max_accel_mps2)
            aw, tw = _ramp(self.w, wt, p.max_yaw_accel_rps2)
            t1 = min(t, t0 + _MAX_STEP_S, t0 + tv, t0 + tw)
            if t0 < p.slip_start_s < t1:
                t1 = p.slip_start_s
            if p.cmd_timeout_s > 0 and t0 < self.last_cmd_t + p.cmd_timeout_s < t1:
                t1 = self.last_cmd_t + p.cmd_timeout_s
            h = t1 - t0
            k = 1.0 - self.slip_at(t0)
            v0, w0, psi0 = self.v, self.w, self._yaw
            sx = sy = 0.0
            for xn, wn in zip(_GL_X, _GL_W):
                tau = xn * h
                psi = psi0 + k * (w0 * tau + 0.5 * aw * tau * tau)
                u = wn * (v0 + av * tau)
                sx += u * math.cos(psi)
                sy += u * math.sin(psi)
            self.x += k * h * sx
            self.y += k * h * sy
            self._yaw = psi0 + k * (w0 * h + 0.5 * aw * h * h)
            self.v = vt if t1 >= t0 + tv else v0 + av * h
            self.w = wt if t1 >= t0 + tw else w0 + aw * h
            self.t = t1
        self.t = max(self.t, float(t))
