"""The spray boom: nozzle layout and each nozzle's ground footprint in base_link.

Nozzle k (k = 0 at the boom's left end) sprays the ground patch

    x in [x_m - L/2 - back_k, x_m + L/2 + lead_k],   y in [y_k - s/2, y_k + s/2],
    y_k = ((K - 1) / 2 - k) * s
    T = valve_delay_s + pose_age + 1 / rate_hz
    lead_k = max(v, 0) T + |w| |y_k| T,   back_k = max(-v, 0) T + |w| |y_k| T

with K nozzles at spacing s, along-track patch length L, forward speed v and yaw rate w: a command
placed with a pose ``pose_age`` old holds its valve until the next command (1 / rate_hz) takes
effect a valve delay later, so the patch covers everywhere the nozzle can be over until then, also
at the outer nozzles of a turning boom.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agrinav.config import check

from .geometry import rectangles


@dataclass
class BoomParams:
    """Spray boom geometry and valve timing."""

    nozzle_count: int = 10  # nozzles along the boom (1.0 m swath: inside the camera's 1.15 m view)
    nozzle_spacing_m: float = 0.10  # m between nozzles = each nozzle's swath width
    x_m: float = 0.0  # m, nozzle line ahead of base_link (behind the camera's view or inside it; refused past its far edge)
    footprint_length_m: float = 0.10  # m, along-track length of one nozzle's spray patch
    valve_delay_s: float = 0.05  # s from command to liquid on the ground
    rate_hz: float = 20.0  # Hz, /spray/command rate

    def validate(self) -> None:
        check(1 <= self.nozzle_count <= 256, "nozzle_count", "must be in 1..256")
        check(self.nozzle_spacing_m > 0, "nozzle_spacing_m", "must be > 0 m")
        check(self.footprint_length_m > 0, "footprint_length_m", "must be > 0 m")
        check(self.valve_delay_s >= 0, "valve_delay_s", "must be >= 0 s")
        check(self.rate_hz > 0, "rate_hz", "must be > 0 Hz")

    @property
    def swath_m(self) -> float:
        """Total width sprayed by the boom."""
        return self.nozzle_count * self.nozzle_spacing_m


def nozzle_offsets(p: BoomParams) -> np.ndarray:
    """(K,) lateral positions y_k of the nozzles in base_link (left positive, nozzle 0 leftmost)."""
    k = np.arange(p.nozzle_count, dtype=np.float64)
    return ((p.nozzle_count - 1) / 2.0 - k) * p.nozzle_spacing_m


def nozzle_footprints(p: BoomParams, speed_mps: float = 0.0, pose_age_s: float = 0.0,
                      yaw_rate_rps: float = 0.0) -> np.ndarray:
    """(K, 4, 2) spray patches in base_link, stretched by the motion until the next command lands."""
    y = nozzle_offsets(p)
    T = p.valve_delay_s + max(0.0, float(pose_age_s)) + 1.0 / p.rate_hz
    v = float(speed_mps)
    turn = abs(float(yaw_rate_rps)) * np.abs(y) * T
    half = p.footprint_length_m / 2.0
    return rectangles(p.x_m - half - max(-v, 0.0) * T - turn, p.x_m + half + max(v, 0.0) * T + turn,
                      y - p.nozzle_spacing_m / 2.0, y + p.nozzle_spacing_m / 2.0)
