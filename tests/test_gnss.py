"""GNSS monitor and outage bridge (agrinav.navigation.gnss): states, Q inflation, re-acquisition."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from agrinav.bench.ekf import StreamParams, synthetic_stream
from agrinav.config import ConfigError
from agrinav.msgs.types import GnssStatus
from agrinav.navigation.gnss import (
    AVAILABLE,
    DEGRADED,
    OUTAGE,
    GnssMonitor,
    GnssMonitorParams,
    GnssOutageBridge,
)
from agrinav.navigation.localization import CvtrEkf, LocalizationParams

SIGMA = 0.5 / 1.1774
R_GNSS = [[SIGMA**2, 0.0], [0.0, SIGMA**2]]


# ---------------------------------------------------------------- monitor state machine


def drive_monitor(mon: GnssMonitor, fixes: list[float], t_end: float, step: float = 0.02) -> None:
    """Accepted fixes at the given stamps plus ticks every ``step`` s up to ``t_end``."""
    events = sorted([(t, "fix") for t in fixes] + [(k * step, "tick") for k in range(int(t_end / step) + 1)])
    for t, kind in events:
        if kind == "fix":
            mon.on_fix(t, True)
        else:
            mon.tick(t)


def test_monitor_available_degraded_outage_and_back():
    mon = GnssMonitor()
    drive_monitor(mon, [float(k) for k in range(11)], 15.0)  # fixes 0..10 s, then nothing
    times = {s: t for t, s in mon.timeline}
    assert mon.timeline[0] == (0.0, AVAILABLE)
    assert times[DEGRADED] == pytest.approx(11.52, abs=1e-9)  # first tick with > 1.5 periods
    assert times[OUTAGE] == pytest.approx(12.02, abs=1e-9)  # first tick with > 2 s (spec)
    assert [s for _, s in mon.timeline] == [AVAILABLE, DEGRADED, OUTAGE]
    assert mon.dead_reckoning
    mon.on_fix(15.3, True)  # automatic re-acquisition
    assert mon.status == AVAILABLE and mon.timeline[-1] == (15.3, AVAILABLE)
    assert not mon.dead_reckoning


def test_monitor_before_first_fix_is_outage_without_dead_reckoning():
    mon = GnssMonitor()
    assert mon.tick(0.0) == OUTAGE
    assert not mon.dead_reckoning and mon.q_inflation(5.0) == 1.0
    assert mon.time_since_last_fix(5.0) == math.inf


def test_q_inflation_is_one_plus_half_t_dr_during_dead_reckoning():
    mon = GnssMonitor()
    drive_monitor(mon, [0.0, 1.0, 2.0], 10.0)
    for t in (4.5, 5.0, 7.25, 10.0):
        assert mon.q_inflation(t) == pytest.approx(1.0 + 0.5 * (t - 2.0))
    assert mon.q_inflation(3.9) == 1.0  # a late fix inside the 2 s switch does not inflate
    mon.on_fix(10.0, True)
    assert mon.q_inflation(10.5) == 1.0
    capped = GnssMonitor(GnssMonitorParams(max_q_inflation=5.0))
    drive_monitor(capped, [0.0], 100.0, step=1.0)
    assert capped.q_inflation(100.0) == 5.0


def test_monitor_degraded_on_rejected_or_inaccurate_fixes():
    mon = GnssMonitor()
    drive_monitor(mon, [0.0, 1.0, 2.0], 2.0)
    assert mon.status == AVAILABLE
    assert mon.on_fix(3.0, False) == DEGRADED  # rejected by the gate
    assert mon.on_fix(4.0, True) == AVAILABLE
    assert mon.on_fix(5.0, True, std_m=3.0) == DEGRADED  # receiver reports a large sigma
    assert mon.on_fix(6.0, True, std_m=0.4) == AVAILABLE
    for t in (7.0, 8.0, 9.0):  # fixes keep coming but all are rejected: no fix used for > 2 s
        mon.on_fix(t, False)
    assert mon.tick(9.0) == OUTAGE
    assert mon.fixes_rejected == 4 and mon.fixes_accepted == 6


def test_status_message_fields():
    mon = GnssMonitor()
    drive_monitor(mon, [0.0, 1.0], 6.0)
    msg = mon.status_message(6.0)
    assert isinstance(msg, GnssStatus)
    assert msg.status == OUTAGE and msg.dead_reckoning
    assert msg.time_since_last_fix == pytest.approx(5.0)
    assert msg.q_inflation == pytest.approx(3.5)
    assert msg.fixes_accepted == 2 and msg.header.stamp == 6.0


def test_monitor_params_validate():
    with pytest.raises(ConfigError) as e:
        GnssMonitorParams(switch_s=1.0).validate()
    assert e.value.key == "switch_s"
    with pytest.raises(ConfigError):
        GnssMonitor(GnssMonitorParams(reacquire_fixes=0))


# ---------------------------------------------------------------- the bridge on a synthetic drive


def run_until(bridge: GnssOutageBridge, stream: dict, t_stop: float, fix_hook=None) -> dict:
    """Feed ``stream`` events with t < t_stop; ``fix_hook(t, x, y)`` may replace a fix (return (x, y))."""
    results = {}
    for t, kind, v in stream["events"]:
        if t >= t_stop:
            break
        if kind == "imu":
            bridge.imu(t, v[0], v[1])
        elif kind == "odom":
            bridge.odom(t, v[0], v[1], v[2], [0.02**2, 0.02**2, 0.01**2])
        else:
            x, y = fix_hook(t, *v) if fix_hook else v
            results[t] = bridge.fix(t, x, y, R_GNSS)
    return results


def test_bridge_spec_outage_timeline_inflation_and_reacquisition():
    stream = synthetic_stream(StreamParams(duration_s=40.0, outages=[(15.0, 35.0)]), 1)
    bridge = GnssOutageBridge(CvtrEkf(LocalizationParams()))
    run_until(bridge, stream, 30.0)
    last_fix = 14.007
    assert bridge.monitor.status == OUTAGE and bridge.monitor.dead_reckoning
    assert bridge.ekf.q_scale == pytest.approx(1.0 + 0.5 * (bridge.ekf.t - last_fix))
    res = run_until(bridge, stream, 40.0)
    res = {t: r for t, r in res.items() if t >= 30.0}
    first = min(res)
    assert first == pytest.approx(35.007) and res[first].accepted  # short outage: the gate alone is tight
    statuses = [s for _, s in bridge.monitor.timeline]
    assert statuses[-3:] == [DEGRADED, OUTAGE, AVAILABLE]
    t_out = [t for t, s in bridge.monitor.timeline if s == OUTAGE][-1]
    assert t_out == pytest.approx(last_fix + 2.0, abs=0.03)
    assert bridge.ekf.q_scale == 1.0


def at(res: dict, t: float):
    """The result of the fix stamped ``t`` (stamps come from np.arange: compare with a tolerance)."""
    (key,) = [k for k in res if abs(k - t) < 1e-6]
    return res[key]


def outlier_hook(t_outlier: float, dx: float = 5.0):
    def hook(t, x, y):
        return (x + dx, y) if abs(t - t_outlier) < 1e-6 else (x, y)

    return hook


def test_short_outage_outlier_at_reacquisition_rejected():
    stream = synthetic_stream(StreamParams(duration_s=40.0, outages=[(15.0, 35.0)]), 2)
    bridge = GnssOutageBridge(CvtrEkf(LocalizationParams()))
    res = run_until(bridge, stream, 40.0, outlier_hook(35.007))
    assert not at(res, 35.007).accepted
    assert at(res, 36.007).accepted and bridge.monitor.status == AVAILABLE


LONG_DR = dict(q_position=5e-3)  # a poor dead-reckoning model: P grows to metres during a 60 s outage


def test_long_dead_reckoning_outlier_rejected_true_fixes_accepted_within_a_few():
    stream = synthetic_stream(StreamParams(duration_s=90.0, outages=[(20.0, 80.0)]), 3)
    truth = stream["truth"]
    bridge = GnssOutageBridge(CvtrEkf(LocalizationParams(**LONG_DR)))
    res = run_until(bridge, stream, 90.0, outlier_hook(80.007))
    out = at(res, 80.007)
    assert not out.accepted
    assert out.mahalanobis2 < out.threshold  # the chi-square gate alone would have let it in
    accepted = sorted(t for t, r in res.items() if t > 80.0 and r.accepted)
    assert accepted and accepted[0] <= 84.1  # true fixes 81, 82, 83 are consistent: fused at the 3rd
    e = bridge.ekf.state
    t_last = max(res)
    assert math.hypot(e[0] - truth[t_last][0], e[1] - truth[t_last][1]) < 1.0
    # control: without the consistency requirement the outlier is fused
    naive = GnssOutageBridge(CvtrEkf(LocalizationParams(**LONG_DR)), GnssMonitorParams(reacquire_fixes=1))
    assert at(run_until(naive, stream, 81.0, outlier_hook(80.007)), 80.007).accepted


def test_long_dead_reckoning_true_fix_accepted_after_consistent_fixes():
    stream = synthetic_stream(StreamParams(duration_s=90.0, outages=[(20.0, 80.0)]), 4)
    bridge = GnssOutageBridge(CvtrEkf(LocalizationParams(**LONG_DR)))
    res = run_until(bridge, stream, 90.0)
    assert not at(res, 80.007).accepted and "re-acquisition: 1 of 3" in at(res, 80.007).reason
    assert not at(res, 81.007).accepted
    assert at(res, 82.007).accepted
    assert bridge.monitor.status == AVAILABLE


def test_lock_up_recovery_resets_position_after_consistent_rejections(caplog):
    stream = synthetic_stream(StreamParams(duration_s=40.0, outages=[]), 5)
    bridge = GnssOutageBridge(CvtrEkf(LocalizationParams()))
    run_until(bridge, stream, 20.0)
    ekf = bridge.ekf
    ekf.reset_position(ekf.t, ekf.state[0] + 10.0, ekf.state[1], [[1e-4, 0], [0, 1e-4]])  # a corrupted filter
    with caplog.at_level(logging.INFO, logger="agrinav.navigation"):
        res = run_until(bridge, stream, 40.0)
    later = sorted(t for t in res if t > 20.0)
    flags = [res[t].accepted for t in later]
    assert flags[:4] == [False] * 4 and flags[4]  # the 5th consistent rejected fix resets
    assert "position reset" in res[later[4]].reason and bridge.position_resets == 1
    assert all(flags[5:])
    truth = stream["truth"][later[-1]]
    assert math.hypot(ekf.state[0] - truth[0], ekf.state[1] - truth[1]) < 0.6
    assert "position reset" in caplog.text


def test_bridge_rejects_bad_fix_and_counts_it(caplog):
    stream = synthetic_stream(StreamParams(duration_s=5.0, outages=[]), 6)
    bridge = GnssOutageBridge(CvtrEkf(LocalizationParams()))
    run_until(bridge, stream, 5.0)
    x, P = bridge.ekf.state, bridge.ekf.covariance
    n_rej = bridge.monitor.fixes_rejected
    with caplog.at_level(logging.INFO, logger="agrinav.navigation"):
        res = bridge.fix(bridge.ekf.t, math.nan, 1.0)
    assert not res.accepted and "non-finite" in caplog.text
    assert bridge.monitor.fixes_rejected == n_rej + 1 and bridge.monitor.status == DEGRADED
    np.testing.assert_array_equal(bridge.ekf.state, x)
    np.testing.assert_array_equal(bridge.ekf.covariance, P)
