"""Scenario: one closed-loop simulation run, described by a YAML file plus ``--set`` overrides.

A scenario composes the parameter dataclasses of every module (each owns its defaults; see
docs/CONFIG.md for the generated list). Shipped scenarios live in ``agrinav/configs/scenarios``;
``load_scenario("spec")`` finds them by name, or a path is given. Loading is strict (unknown keys,
wrong types, out-of-range values and cross-field errors such as an outage outside the run are
refused with a :class:`~agrinav.config.ConfigError` naming the dotted key).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import field as _field
from importlib import resources
from pathlib import Path

from agrinav import config
from agrinav.config import ConfigError, check
from agrinav.fusion.camera import CameraParams
from agrinav.geo import LocalFrame
from agrinav.navigation.control import ControllerParams
from agrinav.navigation.gnss import GnssMonitorParams
from agrinav.navigation.localization import LocalizationParams
from agrinav.navigation.row_tracker import RowTrackerParams
from agrinav.navigation.rows import RowDetectorParams
from agrinav.nodes.spray import SprayNodeParams
from agrinav.nodes.weed_detection import WeedDetectionParams
from agrinav.sim.camera import CameraSensorParams
from agrinav.sim.field import FieldParams
from agrinav.sim.sensors import GnssParams, ImuParams, LidarParams, OdomParams
from agrinav.sim.vehicle import VehicleParams
from agrinav.sim.world import WorldParams


@dataclass
class Scenario:
    name: str = "spec"  # shown in the report
    description: str = ""  # one line on what the scenario is for (shown in the report and `agrinav scenarios`)
    duration_s: float = 60.0  # simulated time (s)
    seed: int = 0  # seeds the field and every sensor's noise
    map_datum: str = "auto"  # the localization node's map origin: auto = the simulated receiver's gnss.datum_*
    #   when the simulator runs in the same process, else the first valid fix (as robot_localization's
    #   navsat_transform); first_fix; gnss = gnss.datum_* always; or a fixed "LAT,LON[,ALT]" (deg, deg, m);
    #   next to the simulator (agrinav sim, dds run sim) only auto and gnss
    field: FieldParams = _field(default_factory=FieldParams)
    vehicle: VehicleParams = _field(default_factory=VehicleParams)
    lidar: LidarParams = _field(default_factory=LidarParams)
    imu: ImuParams = _field(default_factory=ImuParams)
    odom: OdomParams = _field(default_factory=OdomParams)
    gnss: GnssParams = _field(default_factory=GnssParams)
    rows: RowDetectorParams = _field(default_factory=RowDetectorParams)
    row_tracker: RowTrackerParams = _field(default_factory=RowTrackerParams)
    # the stack estimates wheel slip (7th state, observable through /odom/lidar); the core's own
    # default is the spec's 6-state model
    localization: LocalizationParams = _field(default_factory=lambda: LocalizationParams(estimate_odom_scale=True))
    gnss_monitor: GnssMonitorParams = _field(default_factory=GnssMonitorParams)
    control: ControllerParams = _field(default_factory=ControllerParams)
    # the spraying path: camera (calibration shared by the simulated camera and the boom), detector, boom
    camera: CameraParams = _field(default_factory=CameraParams)
    camera_sim: CameraSensorParams = _field(default_factory=CameraSensorParams)
    detection: WeedDetectionParams = _field(default_factory=WeedDetectionParams)
    spray: SprayNodeParams = _field(default_factory=SprayNodeParams)

    def validate(self) -> None:
        check(math.isfinite(self.duration_s) and self.duration_s > 0, "duration_s", "must be finite and > 0")
        check(self.seed >= 0, "seed", "must be >= 0")
        for i, iv in enumerate(self.gnss.outages):
            key = f"gnss.outages[{i}]"
            check(len(iv) == 2, key, f"expected [start_s, end_s], got {list(iv)!r}")
            start, end = iv
            check(0.0 <= start < end, key, f"expected 0 <= start_s < end_s, got {list(iv)!r}")
            check(end < self.duration_s, key,
                  f"outage [{start}, {end}] does not end before the run does (duration_s = {self.duration_s}): "
                  f"its drift at the outage end could not be measured; end it earlier, lengthen the run, or "
                  f"clear the outages (--set 'gnss.outages=[]')")
        for i, jump in enumerate(self.gnss.multipath_jumps):
            key = f"gnss.multipath_jumps[{i}]"
            check(len(jump) == 3, key, f"expected [t_s, dx_m, dy_m], got {list(jump)!r}")
            check(0.0 <= jump[0] <= self.duration_s, key,
                  f"jump time {jump[0]} is outside the run [0, {self.duration_s}]")
        if self.map_datum.strip() not in DATUM_MODES:
            _parse_datum(self.map_datum)
        check(self.spray.discrimination.rice_margin_m >= MIN_RICE_MARGIN_M, "spray.discrimination.rice_margin_m",
              f"must be >= {MIN_RICE_MARGIN_M} m: the margin absorbs frame placement, odometry drift and camera "
              f"calibration between seeing rice and spraying beside it (SPRAYING.md, margin budget); at 0 m a "
              f"run with true boxes sprayed a rice plant. Configuration may widen it, never narrow it")
        if self.detection.enabled:  # the boom the spray node would refuse when it starts, refused now
            from agrinav.nodes.spray import check_boom_in_view
            from agrinav.spray.boom import nozzle_footprints

            view = check_boom_in_view(self.spray, self.camera)
            # the ground a nozzle sprays left the view (its near edge) this long before the nozzle reaches it:
            # a shorter memory forgets every frame that saw it, and the boom never opens (safe, but silent)
            gap_m = float(view[:, 0].min()) - float(nozzle_footprints(self.spray.boom)[..., 0].max())
            speed = self.vehicle.speed_mps
            if gap_m > 0 and speed > 0:
                need = gap_m / speed
                check(self.spray.ground_map.memory_s >= need, "spray.ground_map.memory_s",
                      f"{self.spray.ground_map.memory_s:g} s is shorter than the {need:.1f} s the ground takes "
                      f"from the camera's view to the boom at {speed:g} m/s: every nozzle would stay closed as "
                      f"unobserved")

    def map_frame(self, simulator_in_process: bool):
        """The localization node's map frame (:class:`agrinav.geo.LocalFrame`), or None for the first fix.

        ``simulator_in_process``: the simulator runs next to the localization node (``auto`` then uses
        its receiver's datum, so that the map frame is the simulation's; anywhere else the first fix).
        Next to the simulator only ``auto`` and ``gnss`` are accepted: its truth, metrics and spray log
        are in its own map frame.
        """
        d = self.map_datum.strip()
        if simulator_in_process and d not in ("auto", "gnss"):
            raise ConfigError("map_datum", f"{self.map_datum!r} with the simulator in the same process: its "
                                           f"truth, metrics and spray log are in the simulator's map frame "
                                           f"(auto or gnss; first_fix and LAT,LON are for a localization node "
                                           f"without the simulator, e.g. `agrinav dds run navigation`)")
        if d == "gnss" or (d == "auto" and simulator_in_process):
            return self.gnss.local_frame()
        if d in ("auto", "first_fix"):
            return None
        return LocalFrame(*_parse_datum(d))

    def world_params(self) -> WorldParams:
        return WorldParams(field=self.field, vehicle=self.vehicle, lidar=self.lidar, imu=self.imu,
                           odom=self.odom, gnss=self.gnss)


MIN_RICE_MARGIN_M = 0.05  # m; the smallest rice margin a scenario may set (the Python core takes less, for analysis)
DATUM_MODES = ("auto", "first_fix", "gnss")  # map_datum's keywords; anything else is "LAT,LON[,ALT]"


def _parse_datum(text: str) -> tuple[float, ...]:
    """``"LAT,LON[,ALT]"`` -> (lat_deg, lon_deg[, alt_m]); a ConfigError on ``map_datum`` otherwise."""
    usage = f"expected auto, first_fix, gnss or \"LAT,LON[,ALT]\" (deg, deg, m), got {text!r}"
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError("map_datum", usage) from None
    check(len(vals) in (2, 3) and all(math.isfinite(v) for v in vals), "map_datum", usage)
    check(-90.0 <= vals[0] <= 90.0, "map_datum", f"latitude {vals[0]} is outside [-90, 90]")
    check(-180.0 <= vals[1] <= 180.0, "map_datum", f"longitude {vals[1]} is outside [-180, 180]")
    return vals


def scenario_dir() -> Path:
    return Path(str(resources.files("agrinav") / "configs" / "scenarios"))


def available_scenarios() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.yaml"))


def resolve_scenario_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ConfigError("", f"{p}: no such scenario file")
        return p
    cand = scenario_dir() / f"{name_or_path}.yaml"
    if not cand.is_file():
        raise ConfigError("", f"unknown scenario {name_or_path!r} (shipped: {', '.join(available_scenarios())})")
    return cand


def _given(data: dict, section: str, key: str) -> bool:
    """Whether the scenario's raw mapping sets ``section.key`` itself."""
    sub = data.get(section)
    return isinstance(sub, dict) and key in sub


def load_scenario(name_or_path: str = "spec", overrides: list[str] | None = None) -> Scenario:
    """Load a shipped scenario by name, or a YAML file, then apply ``key=value`` overrides."""
    data = config.load_yaml(resolve_scenario_path(name_or_path))
    config.apply_overrides(data, overrides or [])
    sc = config.from_dict(Scenario, data, "")
    # Derived settings (documented in docs/CONFIG.md), each unless the scenario gives it:
    # - the run's cruise speed is vehicle.speed_mps; the controller follows it
    if not _given(data, "control", "speed_mps"):
        sc.control.speed_mps = sc.vehicle.speed_mps
    # - the row detector expects the field's row spacing, and the row tracker starts from it
    if not _given(data, "rows", "expected_row_spacing_m"):
        sc.rows.expected_row_spacing_m = sc.field.row_spacing_m
    if not _given(data, "row_tracker", "default_row_width_m"):
        sc.row_tracker.default_row_width_m = sc.rows.expected_row_spacing_m
    config.validate(sc)
    return sc
