"""Strict configuration: every bad value is refused with one line naming the key."""

import subprocess
import sys
from dataclasses import dataclass, field

import pytest

from agrinav import config
from agrinav.config import ConfigError, check
from agrinav.scenario import available_scenarios, load_scenario


@dataclass
class Inner:
    a: float = 1.0
    items: list[list[float]] = field(default_factory=list)

    def validate(self):
        check(self.a > 0, "a", "must be > 0")


@dataclass
class Outer:
    name: str = "x"
    n: int = 3
    flag: bool = False
    inner: Inner = field(default_factory=Inner)


def test_from_dict_types_and_nested_keys():
    o = config.from_dict(Outer, {"n": 4, "inner": {"a": 2, "items": [[1, 2]]}})
    assert o.n == 4 and o.inner.a == 2.0 and o.inner.items == [[1.0, 2.0]]
    with pytest.raises(ConfigError) as e:
        config.from_dict(Outer, {"inner": {"b": 1}})
    assert e.value.key == "inner.b" and "unknown key" in str(e.value)
    with pytest.raises(ConfigError) as e:
        config.from_dict(Outer, {"inner": {"a": -1}})
    assert e.value.key == "inner.a"
    with pytest.raises(ConfigError) as e:
        config.from_dict(Outer, {"n": "three"})
    assert e.value.key == "n"
    with pytest.raises(ConfigError) as e:
        config.from_dict(Outer, {"flag": 1})
    assert e.value.key == "flag"
    with pytest.raises(ConfigError) as e:
        config.from_dict(Outer, {"inner": {"items": [[1, "x"]]}})
    assert e.value.key == "inner.items[0][1]"


def test_overrides():
    d = config.apply_overrides({}, ["inner.a=5", "name=abc", "inner.items=[[1, 2], [3, 4]]"])
    assert d == {"inner": {"a": 5, "items": [[1, 2], [3, 4]]}, "name": "abc"}
    with pytest.raises(ConfigError):
        config.apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError):
        config.apply_overrides({}, ["a..b=1"])


def test_shipped_scenarios_load():
    names = available_scenarios()
    assert {"spec", "curved", "narrow", "long_outage", "multipath", "slip"} <= set(names)
    for n in names:
        sc = load_scenario(n)
        assert sc.duration_s > 0
    spec = load_scenario("spec")
    assert [list(o) for o in spec.gnss.outages] == [[15.0, 35.0]] and spec.vehicle.speed_mps == 0.3
    assert spec.field.row_spacing_m == 0.76 and spec.control.speed_mps == 0.3


def test_scenario_overrides_and_derived_values():
    sc = load_scenario("spec", ["field.row_spacing_m=0.3", "seed=7"])
    assert sc.seed == 7 and sc.rows.expected_row_spacing_m == 0.3


@pytest.mark.parametrize("override,key", [
    ("field.row_spacing_m=-0.5", "field.row_spacing_m"),
    ("gnss.outages=[[50, 70]]", "gnss.outages[0]"),
    ("gnss.outages=[[30, 20]]", "gnss.outages[0]"),
    ("gnss.outages=[[10]]", "gnss.outages[0]"),
    ("gnss.multipath_jumps=[[70, 1, 1]]", "gnss.multipath_jumps[0]"),
    ("field.no_such_key=1", "field.no_such_key"),
    ("duration_s=-1", "duration_s"),
    ("vehicle.wheel_slip=1.5", "vehicle.wheel_slip"),
    # found by an audit: each of these crashed deep inside the run or ran silently before
    ("field.row_length_m=.inf", "field.row_length_m"),  # OverflowError building the field
    ("field.row_spacing_m=.inf", "field.row_spacing_m"),  # numpy "lam value too large"
    ("field.weed_density_per_m2=1e9", "field.weed_density_per_m2"),  # asked for 983 GiB
    ("field.row_length_m=1e6", "field.row_length_m"),  # 4e7 hills
    ("gnss.cep_m=.inf", "gnss.cep_m"),  # ran silently
    ("camera.z_m=-.inf", "camera.z_m"),
    ("duration_s=.inf", "duration_s"),
    ("gnss.outages=[[15, 60]]", "gnss.outages[0]"),  # ends with the run: its drift was null
    ("detection.model=no_such_weights.pt", "detection.model"),  # a traceback when the node loaded it
    ("spray.boom.x_m=2.0", "spray.boom.x_m"),  # past the far edge of the camera's view: never opened
    ("spray.boom.nozzle_count=12", "spray.boom.nozzle_count"),  # wider than the view: refused only at start
    ("spray.discrimination.rice_margin_m=0", "spray.discrimination.rice_margin_m"),  # sprayed rice with true boxes
    ("spray.discrimination.rice_margin_m=0.049", "spray.discrimination.rice_margin_m"),
    ("spray.ground_map.memory_s=0.5", "spray.ground_map.memory_s"),  # every nozzle unobserved, silently
])
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ConfigError) as e:
        load_scenario("spec", [override])
    assert e.value.key == key, str(e.value)


def test_cli_refuses_bad_value_with_one_line():
    r = subprocess.run([sys.executable, "-m", "agrinav.cli", "sim", "--set", "field.row_spacing_m=-1", "--quiet",
                        "--out", "/tmp/should-not-exist-agrinav"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and "field.row_spacing_m" in lines[0]
    assert r.stdout == ""


def test_unknown_scenario_is_refused():
    with pytest.raises(ConfigError) as e:
        load_scenario("nope")
    assert "unknown scenario" in str(e.value)


def test_a_boom_ahead_of_the_view_is_fine_without_the_spraying_path():
    sc = load_scenario("spec", ["spray.boom.x_m=2.0", "detection.enabled=false"])
    assert sc.spray.boom.x_m == 2.0


def test_config_refuses_a_map_datum_the_simulator_refuses(capsys):
    from agrinav import cli

    assert cli.main(["config", "--set", "map_datum=first_fix"]) == 2
    assert "map_datum: 'first_fix' with the simulator in the same process" in capsys.readouterr().err
    assert cli.main(["config", "--set", "map_datum=gnss"]) == 0


def test_a_boom_inside_the_view_is_accepted():
    """Inside the view the ground under the boom was in a frame before the boom got there (10 of 14
    weeds sprayed with true boxes at x_m 0.8, 40 s); only a boom past the view's far edge is refused."""
    assert load_scenario("spec", ["spray.boom.x_m=0.8"]).spray.boom.x_m == 0.8


def test_the_rice_margin_may_widen_never_narrow():
    assert load_scenario("spec", ["spray.discrimination.rice_margin_m=0.07"]).spray.discrimination.rice_margin_m == 0.07
