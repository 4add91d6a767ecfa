"""`agrinav dds` on inputs and ends it used to get wrong: --map checks and damaged bags of `dds play`, a
duration on /clock, SIGTERM, and the messages of `dds echo` / `dds run`. Loopback only (the defaults),
domains 70-79."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("cyclonedds")

from agrinav import ddsjob  # noqa: E402
from agrinav.cli import main  # noqa: E402
from agrinav.msgs import types as T  # noqa: E402
from agrinav.runtime import bag as B  # noqa: E402
from agrinav.runtime import dds as D  # noqa: E402

_IDS = itertools.count()


@pytest.fixture
def domain(monkeypatch) -> int:
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)  # the loopback default, whatever the machine says
    return 70 + next(_IDS) % 10


def _bag(path: Path, items: dict[str, object]) -> Path:
    """A bag with 5 messages per topic ({topic: message of ours}), 0.1 s apart."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = B.typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for k in range(5):
            for topic, msg in items.items():
                msg.header = T.Header(1.0 + 0.1 * k, "x")
                ros, name = B.to_ros(msg)
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, name, typestore=ts)
                w.write(conns[topic], int(round((1.0 + 0.1 * k) * 1e9)), ts.serialize_cdr(ros, name))
    return path


def _play(capsys, domain, *args) -> tuple[int, str]:
    rc = main(["dds", "play", *[str(a) for a in args], "--domain-id", str(domain)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


# ---------------------------------------------------------------- dds play: --map and damaged bags


def test_play_refuses_a_map_that_cannot_play(domain, tmp_path, capsys):
    bag = _bag(tmp_path / "b", {"/wheel/odometry": T.Odometry(), "/gps": T.NavSatFix()})
    rc, err = _play(capsys, domain, bag, "--map", "/wheel/odom:=/odom")  # a typo'd bag topic
    assert rc == 2 and "/wheel/odom is not in the bag" in err and "/wheel/odometry" in err
    rc, err = _play(capsys, domain, bag, "--map", "/gps:=/fixx")  # a destination nobody reads
    assert rc == 2 and "/gps:=/fixx: /fixx is not one of our topics" in err  # written as --map takes it
    rc, err = _play(capsys, domain, bag, "--map", "/wheel/odometry:=/fix")  # another type
    assert rc == 2 and "nav_msgs/msg/Odometry" in err and "sensor_msgs/msg/NavSatFix" in err
    rc, err = _play(capsys, domain, bag, "--map", "/wheel/odometry:=/odom", "--map", "/gps:=/odom")
    assert rc == 2 and "both mapped onto /odom" in err


def test_play_without_map_refuses_a_topic_named_like_ours_of_another_type(domain, tmp_path, capsys):
    bag = _bag(tmp_path / "b", {"/fix": T.Odometry()})
    rc, err = _play(capsys, domain, bag)
    assert rc == 2 and "bag topic /fix is nav_msgs/msg/Odometry" in err


def test_play_of_a_damaged_bag_is_one_error_line(domain, tmp_path, capsys):
    bag = _bag(tmp_path / "b", {"/fix": T.NavSatFix()})
    f = bag / "b.mcap"
    f.write_bytes(f.read_bytes()[:300])
    rc, err = _play(capsys, domain, bag)
    assert rc == 2 and err.startswith(f"agrinav: error: {bag}: not a readable bag") and len(err.splitlines()) == 1


def test_a_publish_that_fails_stops_the_playback_with_its_cause():
    class Tr:
        stopped = False

        def now(self):
            return 0.0

        def schedule(self, t, cb):
            pass

        def publish(self, topic, msg):
            raise D.DdsError(f"topic {topic!r} is published with type sensor_msgs/msg/NavSatFix, not x")

        def stop(self):
            self.stopped = True

    tr = Tr()
    g = ddsjob._GuardedPublisher(tr)
    g.publish("/fix", T.Odometry())
    g.publish("/fix", T.Odometry())  # once stopped, nothing more goes out
    assert tr.stopped and g.error.startswith("Odometry onto /fix: topic '/fix' is published with type")


# ---------------------------------------------------------------- durations on /clock


def test_a_sim_time_duration_counts_from_the_clock_origin():
    assert D.duration_start(0.0) == 0.0
    assert D.duration_start(0.001) == 0.0  # the simulator's first tick that this follower caught
    assert D.duration_start(1.7e9) == 1.7e9  # a bag's clock: counted from the first /clock


def _fed(tr, clocks, after=None):
    """Make ``tr.spin_once`` deliver the next /clock of ``clocks`` each call (no peer needed)."""
    feed = iter(clocks)

    def spin_once(timeout_s=None):
        t = next(feed, None)
        if t is not None:
            tr._on_clock(t)
        elif after is not None:
            after()
        return 0

    tr.spin_once = spin_once
    return feed


def test_a_ros_clock_duration_ends_when_the_clock_reaches_it(domain):
    with D.DdsTransport(domain, clock="ros") as tr:
        tr.clock_quiet_s = 1e9

        def past_the_end():
            raise AssertionError(f"spin went on past the clock's end (at {tr.now()})")

        feed = _fed(tr, [0.001, 0.5, 1.0, 1.5, 2.0], after=past_the_end)
        tr.spin(duration_s=2.0)
        assert tr.now() == 2.0 and next(feed, None) is None


def test_a_ros_clock_that_goes_quiet_ends_the_spin(domain, caplog):
    with D.DdsTransport(domain, clock="ros", clock_quiet_s=0.2) as tr:
        _fed(tr, [0.0, 0.5, 1.0], after=lambda: time.sleep(0.01))
        tr.spin(duration_s=60.0, wall_timeout_s=60.0)
        assert tr.now() == 1.0 and tr.stats["clock_quiet"] == 1
        assert any("no /clock for" in r.getMessage() for r in caplog.records)


def test_clock_quiet_is_an_option_of_dds_run_and_record(domain, monkeypatch, capsys, tmp_path):
    """--clock-quiet S reaches the transport of `dds run` and `dds record`; 0, negative or not a number is
    refused by the parser, and the transport refuses it too."""
    from agrinav.cli import main

    with pytest.raises(D.DdsError, match="clock_quiet_s must be a number of seconds > 0"):
        D.DdsTransport(domain, clock="ros", clock_quiet_s=0)
    for bad in ("0", "-1", "soon"):
        with pytest.raises(SystemExit):
            main(["dds", "record", "/scan", "--out", str(tmp_path / "b"), "--clock-quiet", bad])
        assert "must be a number of seconds > 0" in capsys.readouterr().err
    got = []

    class Stop(Exception):
        pass

    def fake(*args, **kw):
        got.append(kw.get("clock_quiet_s"))
        raise Stop

    monkeypatch.setattr(D, "DdsTransport", fake)
    for argv in (["dds", "run", "stack", "--use-sim-time", "--clock-quiet", "inf"],
                 ["dds", "record", "/scan", "--out", str(tmp_path / "b"), "--use-sim-time", "--clock-quiet", "12"],
                 ["dds", "record", "/scan", "--out", str(tmp_path / "c")]):
        with pytest.raises(Stop):
            main(argv)
    assert got == [math.inf, 12.0, D.CLOCK_QUIET_S]


# ---------------------------------------------------------------- SIGTERM


def _agrinav(*args, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("CYCLONEDDS_URI", None)
    return subprocess.Popen([sys.executable, "-m", "agrinav.cli", *[str(a) for a in args]], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(cond, proc, what: str, limit_s: float = 60.0) -> None:
    end = time.monotonic() + limit_s
    while not cond():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"{what} never happened (rc {proc.returncode}): {err[-2000:]}")
        time.sleep(0.05)


def _terminate_when(ready, proc, what):
    """SIGTERM ``proc`` once ``ready()``; -> its (stdout, stderr). It is killed if it outlives the test."""
    try:
        _wait_for(ready, proc, what)
        proc.send_signal(signal.SIGTERM)
        return proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sigterm_ends_dds_record_with_its_bag_and_summary(domain, tmp_path):
    out = tmp_path / "bag"
    proc = _agrinav("dds", "record", "/scan", "--out", out, "--domain-id", domain, "--wall-timeout", "120")
    stdout, stderr = _terminate_when(lambda: out.exists(), proc, "the bag directory")
    assert proc.returncode == 0, stderr
    assert "recorded 0 messages" in stdout and "SIGTERM" in stderr
    assert (out / "metadata.yaml").is_file()  # the writer was closed


def test_sigterm_ends_dds_run_with_its_summary_file(domain, tmp_path):
    log_file, summary = tmp_path / "log", tmp_path / "run.json"
    proc = _agrinav("--log-level", "info", "--log-file", log_file, "dds", "run", "navigation", "--domain-id",
                    domain, "--set", "detection.enabled=false", "--wall-timeout", "120", "--out", summary)
    stdout, stderr = _terminate_when(lambda: log_file.exists() and "SIGTERM stops it" in log_file.read_text(),
                                     proc, "the spin")
    assert proc.returncode == 0, stderr
    assert "dds: ran" in stdout
    assert json.loads(summary.read_text())["stopped_by"] == "SIGTERM"


# ---------------------------------------------------------------- messages


def test_echo_that_receives_nothing_says_so(domain, capsys):
    assert main(["dds", "echo", "/scan", "--domain-id", str(domain), "--timeout", "0.2"]) == 1
    assert "nothing arrived on /scan in 0.2 s" in capsys.readouterr().err


def test_the_simulator_waits_for_the_spraying_process_when_its_camera_runs():
    assert ddsjob.default_wait_for(["simulator", "camera"]) == ["/scan", "/cmd_vel", "/camera/image"]
    assert ddsjob.default_wait_for(["simulator"]) == ["/scan", "/cmd_vel"]
    assert ddsjob.default_wait_for(["row_detection"]) == []


def test_a_run_shorter_than_the_warm_up_says_so(domain, capsys):
    assert main(["dds", "run", "sim", "--duration", "2", "--rate", "0", "--wait-for", "", "--domain-id",
                 str(domain), "--set", "detection.enabled=false"]) == 0
    out = capsys.readouterr().out
    assert "cross-track RMS n/a" in out and "warm-up" in out and "nan" not in out


def test_without_a_duration_a_quiet_clock_is_reported_once_and_waited_for(domain, caplog):
    with D.DdsTransport(domain, clock="ros", clock_quiet_s=0.1) as tr:
        feed = _fed(tr, [0.0, 0.5, 1.0], after=lambda: time.sleep(0.01))
        with caplog.at_level("WARNING"):
            tr.spin(wall_timeout_s=0.5)  # no duration: it waits the whole half second
        assert next(feed, None) is None and tr.now() == 1.0
        said = [r.getMessage() for r in caplog.records if "no /clock for" in r.getMessage()]
        assert len(said) == 1 and "no /clock for 0.1 s" in said[0] and "stands still" in said[0]
        assert tr.stats["clock_quiet"] == 1
        _fed(tr, [1.5], after=lambda: time.sleep(0.01))  # it resumes, then stops again: said again
        with caplog.at_level("INFO"):
            tr.spin(wall_timeout_s=0.5)
        msgs = [r.getMessage() for r in caplog.records]
        assert any("/clock resumed at 1.500 s" in m for m in msgs) and tr.stats["clock_quiet"] == 2


def test_dds_options_refuse_values_that_cannot_work(capsys):
    """A zero or negative timeout, a negative count or duration, a domain id out of range: refused by the
    parser, naming the option, before any DDS participant starts."""
    from agrinav.cli import main

    for argv, opt in ((["dds", "echo", "/scan", "--timeout", "0"], "--timeout"),
                      (["dds", "echo", "/scan", "--timeout", "-3"], "--timeout"),
                      (["dds", "echo", "/scan", "--count", "-1"], "--count"),
                      (["dds", "run", "navigation", "--duration", "-1"], "--duration"),
                      (["dds", "run", "navigation", "--wall-timeout", "-1"], "--wall-timeout"),
                      (["dds", "run", "navigation", "--domain-id", "300"], "--domain-id")):
        # (ROS_DOMAIN_ID goes through the same check: see the test below)
        with pytest.raises(SystemExit):
            main(argv)
        err = capsys.readouterr().err
        assert opt in err and "must be" in err, (argv, err)


def test_echo_names_an_enumerated_state():
    from agrinav.ddsjob import _one_line

    line = _one_line("/navigation/status", T.NavigationStatus(T.Header(3.0, "base_link"), T.NavigationStatus.STOPPED,
                                                               "stop: rows lost (...)", 2.5, 1))
    assert "state: STOPPED (2)" in line and "reason: 'stop: rows lost (...)'" in line
    assert "status: OUTAGE (2)" in _one_line("/gnss/status", T.GnssStatus(status=T.GnssStatus.OUTAGE))


def test_ros_domain_id_is_checked_as_domain_id_is(monkeypatch, capsys):
    """$ROS_DOMAIN_ID is the --domain-id default: out of range or not a number, it is refused with the option
    and the variable named, not taken as domain 0."""
    from agrinav import cli

    for bad in ("300", "-5", "abc"):
        monkeypatch.setenv("ROS_DOMAIN_ID", bad)
        with pytest.raises(SystemExit):
            cli.main(["dds", "echo", "/scan", "--timeout", "0.1"])
        err = capsys.readouterr().err
        assert "--domain-id" in err and "ROS_DOMAIN_ID" in err, err
